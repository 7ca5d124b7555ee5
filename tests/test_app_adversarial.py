"""bench.adversarial's cases that run in seconds, as tests: each says what must happen and checks it on the real
operator app, spoken to over its websocket (the slow ones -- trials, the soak -- run in the bench)."""

import pytest

from bench import adversarial as adv


@pytest.fixture(scope="module")
def harness(tmp_path_factory):
    h = adv.Harness(tmp_path_factory.mktemp("runs"), real_time=False)
    try:
        yield h
    finally:
        h.close()


def _held(case: adv.Case) -> None:
    assert case.held, f"{case.name}: must: {case.must}; seen: {case.seen}"


def test_crafted_updates_to_stop_seed_and_hold(harness):
    _held(adv.case_crafted_updates(harness))


def test_out_of_range_and_wrong_type_values(harness):
    _held(adv.case_bad_values(harness))


def test_malformed_clicks(harness):
    _held(adv.case_malformed_clicks(harness, n=300))


def test_a_share_request_and_a_foreign_origin(harness):
    _held(adv.case_share_and_origin(harness))


def test_floods_of_resets_and_replays(harness):
    _held(adv.case_floods(harness, resets=100, replays=20, seconds=2.0))


def test_the_stop_latency_is_read_from_the_joint_commands():
    log = adv.CommandLog()
    q = [0.0] * 7
    log.entries.extend([(1.0, [0.1] * 7, True), (1.01, [0.2] * 7, True), (1.02, q, False), (1.03, q, False)])
    assert log.halt_after(1.005) == pytest.approx(0.015)  # the first command of the hold that followed
    assert log.halt_after(2.0) == 0.0  # nothing after the press: it already held
    log.entries.append((1.04, [0.3] * 7, True))
    assert log.halt_after(1.005) is None  # still moving


@pytest.mark.parametrize(
    "case",
    [adv.case_security_headers, adv.case_malformed_frames, adv.case_rebinding_on_a_wildcard_bind,
     adv.case_port_taken_and_token_file, adv.case_foreign_model_cache, adv.case_disk_floor, adv.case_pusher_exception,
     adv.case_fifo_and_dev_zero_in_runs, adv.case_watchers_fill_the_slots],
    ids=lambda case: case.__name__.removeprefix("case_"),
)  # fmt: skip
def test_the_fast_hostile_client_cases(harness, case):
    _held(case(harness))
