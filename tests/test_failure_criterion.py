"""The failure criterion (docs/paper-notes.md C12) on synthetic time series: what fails a flight and when."""

from __future__ import annotations

import math

import numpy as np
import pytest

from gcs.control.controller import ControllerConfig, SafetyLimits
from gcs.report.metrics import COLUMNS, FailureCriterion, check_failure, compute_metrics, time_over_limit

pytestmark = pytest.mark.unit

RATE_HZ = 100.0


def series(duration_s: float = 20.0, error_m=None, tilt_deg=None) -> np.ndarray:  # noqa: ANN001
    """A lemniscate-like flight at 1.5 m height; ``error_m(t)`` east of the path, ``tilt_deg(t)`` measured."""
    t = np.arange(0.0, duration_s, 1.0 / RATE_HZ)
    rows = np.zeros((t.size, len(COLUMNS)))
    col = {n: i for i, n in enumerate(COLUMNS)}
    rows[:, col["t"]] = t
    rows[:, col["x_d"]] = 0.5 * np.sin(2 * np.pi * t / 20.0)
    rows[:, col["y_d"]] = 0.5 * np.sin(4 * np.pi * t / 20.0)
    rows[:, col["z_d"]] = -1.5
    err = np.zeros_like(t) if error_m is None else error_m(t)
    rows[:, col["x"]] = rows[:, col["x_d"]]
    rows[:, col["y"]] = rows[:, col["y_d"]] + err
    rows[:, col["z"]] = rows[:, col["z_d"]]
    rows[:, col["tilt_deg"]] = 8.0 * np.abs(np.sin(t)) if tilt_deg is None else tilt_deg(t)
    return rows


CRITERION = FailureCriterion().with_tilt_limit(SafetyLimits().max_tilt_rad)


def test_defaults_are_the_documented_ones() -> None:
    c = CRITERION
    assert (c.max_position_error_m, c.position_error_time_s, c.tilt_time_s, c.window_s, c.geofence_margin_m) == (
        0.5, 1.0, 0.5, 2.0, 2.0)
    assert c.max_tilt_deg == pytest.approx(35.0)
    limited = ControllerConfig(limits=SafetyLimits(max_tilt_rad=math.radians(80.0)))
    assert FailureCriterion().with_tilt_limit(limited.limits.max_tilt_rad).max_tilt_deg == pytest.approx(80.0)
    assert FailureCriterion(max_tilt_deg=40.0).with_tilt_limit(0.1).max_tilt_deg == 40.0  # given: kept


def test_a_clean_flight_passes() -> None:
    m = compute_metrics(series(), COLUMNS, 0.1, None, None, criterion=CRITERION)
    assert m.bounded and m.failure is None and m.diverged_at_s is None
    assert m.failure_criterion == CRITERION
    assert m.as_dict()["failure_criterion"]["max_position_error_m"] == 0.5


def test_time_over_limit_counts_the_time_in_the_window() -> None:
    t = np.arange(0.0, 5.0, 0.01)
    over = (t >= 1.0) & (t < 1.5)
    spent = time_over_limit(t, over, 2.0)
    assert spent.max() == pytest.approx(0.5, abs=0.011)
    assert spent[np.searchsorted(t, 4.0)] == pytest.approx(0.0)  # the window has moved past it


def test_position_error_for_less_than_the_time_passes_longer_fails() -> None:
    short = series(error_m=lambda t: np.where((t >= 8.0) & (t < 8.9), 0.6, 0.0))
    assert check_failure(short, COLUMNS, CRITERION) is None
    long = series(error_m=lambda t: np.where((t >= 8.0) & (t < 9.5), 0.6, 0.0))
    at, text = check_failure(long, COLUMNS, CRITERION)
    assert at == pytest.approx(9.0, abs=0.02)
    assert text.startswith("position error above 0.5 m for more than 1 s within 2 s at 9.0")
    m = compute_metrics(long, COLUMNS, 0.1, None, None, criterion=CRITERION)
    assert not m.bounded and m.diverged_at_s == pytest.approx(at) and m.failure == text


def test_an_oscillating_tilt_fails_an_isolated_overshoot_passes() -> None:
    # 1 Hz swings to 60 deg: above 35 deg about 40 % of the time, never for 0.5 s in a row
    swinging = series(tilt_deg=lambda t: np.where(t > 6.0, 60.0 * np.abs(np.sin(np.pi * t)), 5.0))
    at, text = check_failure(swinging, COLUMNS, CRITERION)
    assert 6.5 < at < 8.0
    assert "tilt above 35 deg for more than 0.5 s within 2 s" in text and "peak 60" in text
    spike = series(tilt_deg=lambda t: np.where((t > 6.0) & (t < 6.3), 50.0, 5.0))
    assert check_failure(spike, COLUMNS, CRITERION) is None


def test_leaving_the_geofence_fails_at_once() -> None:
    # the path spans y in [-0.5, 0.5]: the fence is [-2.5, 2.5]; one 0.2 s excursion to 2.6 m
    out = series(error_m=lambda t: np.where((t >= 12.0) & (t < 12.2), 2.6 - 0.5 * np.sin(4 * np.pi * t / 20.0), 0.0))
    at, text = check_failure(out, COLUMNS, CRITERION)
    assert at == pytest.approx(12.0, abs=0.011)
    assert text.startswith("left the geofence (2 m around the mission) at 12.00 s (y = 2.60 m")


def test_the_first_failure_is_reported_with_a_later_stop() -> None:
    swinging = series(tilt_deg=lambda t: np.where(t > 6.0, 60.0 * np.abs(np.sin(np.pi * t)), 5.0))
    m = compute_metrics(swinging, COLUMNS, 0.1, 15.0, "tilt past 80 deg", criterion=CRITERION)
    assert not m.bounded and m.diverged_at_s < 8.0
    assert m.failure.endswith("; then tilt past 80 deg at 15.00 s")
    early_stop = compute_metrics(swinging, COLUMNS, 0.1, 3.0, "vehicle disarmed during the mission",
                                 criterion=CRITERION)
    assert early_stop.failure == "vehicle disarmed during the mission" and early_stop.diverged_at_s == 3.0


def test_non_finite_values_fail() -> None:
    rows = series()
    rows[500, COLUMNS.index("roll")] = np.nan
    m = compute_metrics(rows, COLUMNS, 0.1, None, None, criterion=CRITERION)
    assert not m.bounded and m.failure == "non-finite values in the time series"


@pytest.mark.parametrize(("field", "value"), [("max_position_error_m", 0.0), ("tilt_time_s", 3.0),
                                              ("window_s", float("inf")), ("max_tilt_deg", 200.0)])
def test_bad_limits_are_refused_in_one_line(field: str, value: float) -> None:
    with pytest.raises(ValueError, match=f"failure criterion: {field}") as exc:
        FailureCriterion(**{field: value})
    assert "\n" not in str(exc.value)


def test_a_flight_ended_by_the_criterion_itself_names_the_failure_once() -> None:
    # --on-failure land ends the mission at the criterion's own verdict: the summary says it once, not "x; then x"
    swinging = series(tilt_deg=lambda t: np.where(t > 6.0, 60.0 * np.abs(np.sin(np.pi * t)), 5.0))
    at, text = check_failure(swinging, COLUMNS, CRITERION)
    m = compute_metrics(swinging, COLUMNS, 0.1, at, text, criterion=CRITERION)
    assert not m.bounded and m.failure == text and m.diverged_at_s == at
