"""The telemetry-rate watch (gcs.flight.stream_watch) on synthetic message counts."""

from __future__ import annotations

import re

import pytest

from gcs.flight.stream_watch import FAIL, OK, REASSERT, StreamRateWatch

pytestmark = pytest.mark.unit


def run(watch: StreamRateWatch, rate_of, until_s: float, step_s: float = 0.01) -> list[tuple[float, str]]:  # noqa: ANN001
    """Feed the watch counts growing at ``rate_of(t)`` [Hz]; the (t, action) of every action but OK."""
    counts = {"ATTITUDE": 0.0, "LOCAL_POSITION_NED": 0.0}
    actions = []
    t = 0.0
    while t < until_s:
        for name in counts:
            counts[name] += rate_of(t) * step_s
        action = watch.update(t, {k: int(v) for k, v in counts.items()})
        if action != OK:
            actions.append((round(t, 2), action))
            if action == FAIL:
                break
        t += step_s
    return actions


def test_a_steady_stream_needs_nothing() -> None:
    watch = StreamRateWatch(100.0)
    assert run(watch, lambda t: 100.0, 20.0) == []
    assert watch.rates_hz["ATTITUDE"] == pytest.approx(100.0, rel=0.03)
    assert watch.report()["min_hz"] == 50.0 and watch.report()["reasserted"] == 0


def test_a_drop_that_recovers_is_reasserted_once_and_recorded() -> None:
    # a router cuts the streams to 4 Hz at 5 s; the re-assertion brings them back 0.3 s later
    watch = StreamRateWatch(100.0)
    actions = run(watch, lambda t: 4.0 if 5.0 <= t < 5.6 else 100.0, 15.0)
    assert [a for _, a in actions] == [REASSERT]
    assert 5.0 < actions[0][0] < 6.0
    drop = watch.report()["drops"][0]
    assert drop["rates_hz"]["ATTITUDE"] < 50.0 and drop["recovered_at_s"] is not None
    assert watch.low_since is None


def test_streams_that_stay_low_end_the_mission_after_the_grace() -> None:
    watch = StreamRateWatch(100.0, grace_s=3.0)
    actions = run(watch, lambda t: 4.0 if t >= 5.0 else 100.0, 30.0)
    kinds = [a for _, a in actions]
    assert kinds[-1] == FAIL and kinds[:-1] == [REASSERT] * (len(kinds) - 1) and len(kinds) - 1 >= 3
    first, failed = actions[0][0], actions[-1][0]
    assert failed - first == pytest.approx(3.0, abs=0.26)
    assert re.fullmatch(r"ATTITUDE [45]\.\d Hz, LOCAL_POSITION_NED [45]\.\d Hz", watch.describe())  # (whole counts)


def test_the_floor_is_configurable_and_checked() -> None:
    assert StreamRateWatch(100.0, min_hz=20.0).min_hz == 20.0
    assert run(StreamRateWatch(100.0, min_hz=3.0), lambda t: 4.0, 10.0) == []
    with pytest.raises(ValueError, match=r"minimum telemetry rate must be in \(0, 100\] Hz"):
        StreamRateWatch(100.0, min_hz=150.0)
    with pytest.raises(ValueError, match="grace"):
        StreamRateWatch(100.0, grace_s=0.0)


def test_total_silence_is_left_to_the_telemetry_timeout() -> None:
    watch = StreamRateWatch(100.0)
    actions = run(watch, lambda t: 0.0 if t >= 5.0 else 100.0, 15.0)
    assert actions and all(a == REASSERT for _, a in actions)  # re-asserted once a second, never failed
