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
