"""Refusal lines (app.refusals): a client flooding bad messages cannot flood the log, or fill it with its text."""

from __future__ import annotations

import logging

from app.refusals import RefusalLog, clip


def test_a_flood_of_refusals_writes_a_few_clipped_lines_and_counts_the_rest(caplog):
    now = [0.0]
    refusals = RefusalLog(logging.getLogger("test.refusals"), burst=5, window_s=10.0, max_chars=200,
                          clock=lambda: now[0])  # fmt: skip
    huge = "x" * 8_000_000  # an 8 MB uuid, say
    with caplog.at_level(logging.WARNING, logger="test.refusals"):
        for _ in range(1000):
            refusals.warning(f"refused from client 3: GUI update to {huge}")
        assert len(caplog.records) == 5
        assert all(len(r.getMessage()) < 300 for r in caplog.records)
        assert "(8000037 characters)" in caplog.records[0].getMessage()
        now[0] = 10.5  # the next window: one line says how many were held back
        refusals.warning("refused from client 3: a click's ray must be two finite 3-vectors")
    assert len(caplog.records) == 6
    assert "995 more refused before this, not logged" in caplog.records[-1].getMessage()


def test_clip_keeps_short_text_and_says_how_long_a_cut_one_was():
    assert clip("short") == "short"
    assert clip("y" * 100, 10) == "yyyyyyyyyy... (100 characters)"


def test_visers_annotation_warnings_leave_nothing_behind():
    """viser warns with the client's value in the text; once the gate has quieted them, 1000 distinct wrong values
    leave no warning texts kept in memory."""
    from typing import Tuple  # noqa: UP035 -- the annotation viser checks against

    from viser.infra import _messages

    from app.gate import quiet_viser_annotations

    quiet_viser_annotations()
    registry = vars(_messages).setdefault("__warningregistry__", {})
    before = len(registry)
    for k in range(1000):
        _messages._prepare_for_deserialization([float(k), 0.0, 0.0, 0.0], Tuple[float, float, float])  # noqa: UP006
    assert len(registry) - before < 5
