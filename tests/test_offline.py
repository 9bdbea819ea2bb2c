"""The closed loop of Section 5 (Fig. 2): full model (1), onboard loop (2)-(4), delayed law (15)
fed by the predictor (7).  The paper claims tracking and prediction errors "close to zero" at
tau = 0.1 s; ignoring the delay should fail.

One full 50 s paper-scheme run (marked slow, shared by the tests that need the whole
[5, 45] s window); the scheme comparisons use a shortened mission (eq. 17 from 5 to 15 s).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from gcs.control.controller import ControllerConfig
from gcs.control.stability import UnstablePredictorGains
from gcs.control.trajectory import LemniscateMission
from gcs.report.metrics import compute_metrics
from gcs.sim.offline import COLUMNS, SimulationConfig, simulate

TAU = 0.1
SHORT = LemniscateMission(end_s=15.0)
SHORT_WINDOW = (5.0, 15.0)


def col(series: np.ndarray, name: str) -> np.ndarray:
    return series[:, COLUMNS.index(name)]


def position_error(series: np.ndarray) -> np.ndarray:
    """e_xi1 = ||[e_x1, e_y1, e_z1]|| of Fig. 5, per row."""
    return np.linalg.norm(
        np.column_stack([col(series, f"{a}_d") - col(series, a) for a in "xyz"]), axis=1
    )


@pytest.fixture(scope="module")
def paper_full():
    return simulate(SimulationConfig(controller=ControllerConfig(scheme="paper", tau=TAU)))


@pytest.fixture(scope="module")
def short_runs():
    runs = {}
    for scheme in ("paper", "none", "ideal"):
        cfg = SimulationConfig(controller=ControllerConfig(scheme=scheme, tau=TAU), mission=SHORT, duration_s=15.0)
        result = simulate(cfg)
        metrics = compute_metrics(
            result.series, COLUMNS, cfg.controller.horizon, result.metrics.diverged_at_s,
            result.metrics.failure, window=SHORT_WINDOW,
        )
        runs[scheme] = (result, metrics)
    return runs


# ---------------------------------------------------------------- the full paper run
@pytest.mark.slow
@pytest.mark.sim
def test_paper_scheme_tracks_in_the_millimetre_range(paper_full):
    """Section 5.2: tracking errors stay close to zero over [5, 45] s (assert RMS < 5 mm)."""
    m = paper_full.metrics
    assert m.bounded and m.failure is None and m.diverged_at_s is None
    assert m.metrics_window_s == (5.0, 45.0)
    assert m.rms_position_error_m < 5e-3
    assert m.max_position_error_m < 2e-2
    assert m.rms_yaw_error_rad < math.radians(0.5)
    # the metric is what Fig. 5 plots: recompute it from the series over the window
    t = col(paper_full.series, "t")
    window = (t >= 5.0) & (t <= 45.0)
    rms = float(np.sqrt(np.mean(position_error(paper_full.series)[window] ** 2)))
    assert rms == pytest.approx(m.rms_position_error_m, rel=1e-9)


@pytest.mark.slow
@pytest.mark.sim
def test_paper_scheme_prediction_error_is_small(paper_full):
    """e_q_xi: prediction made at t - tau for t against the actual position at t."""
    m = paper_full.metrics
    assert m.rms_prediction_error_m < 5e-3
    s = paper_full.series
    t = col(s, "t")
    lag = round(TAU / (t[1] - t[0]))
    pred_then = np.column_stack([col(s, f"{a}_p")[:-lag] for a in "xyz"])
    actual_now = np.column_stack([col(s, a)[lag:] for a in "xyz"])
    window = (t[lag:] >= 5.0) & (t[lag:] <= 45.0)
    err = np.linalg.norm(pred_then - actual_now, axis=1)[window]
    assert float(np.sqrt(np.mean(err**2))) == pytest.approx(m.rms_prediction_error_m, rel=1e-3)


@pytest.mark.slow
@pytest.mark.sim
def test_paper_run_takes_off_flies_the_mission_and_lands(paper_full):
    s = paper_full.series
    t, z = col(s, "t"), col(s, "z")
    assert t[-1] == pytest.approx(50.0 - 1e-3)
    assert np.all(z <= 1e-12)  # never below the floor
    assert z[np.searchsorted(t, 5.0)] == pytest.approx(-1.0, abs=0.01)  # hovering at 1 m
    assert z[-1] == pytest.approx(0.0, abs=1e-6)  # landed
    assert paper_full.counters["tilt_limited"] == 0
    assert paper_full.counters["thrust_limited"] == 0
    assert paper_full.counters["assumption5_violations"] == 0
    # the lemniscate really was flown: x spans about +-0.5 m
    assert np.ptp(col(s, "x")) == pytest.approx(1.0, abs=0.02)


# ---------------------------------------------------------------- scheme comparison (short mission)
@pytest.mark.sim
def test_short_paper_run_tracks(short_runs):
    _, m = short_runs["paper"]
    assert m.bounded
    assert m.rms_position_error_m < 5e-3


@pytest.mark.sim
def test_ignoring_the_delay_fails(short_runs):
    """Scheme ``none`` at tau = 0.1: unbounded, or an error at least 20x the paper scheme's."""
    _, paper = short_runs["paper"]
    _, none = short_runs["none"]
    assert (not none.bounded) or none.rms_position_error_m >= 20.0 * paper.rms_position_error_m


@pytest.mark.sim
def test_delay_free_lower_bound_is_no_worse_than_the_paper_scheme(short_runs):
    _, paper = short_runs["paper"]
    result, ideal = short_runs["ideal"]
    assert result.config.plant_delay_s == 0.0
    assert ideal.bounded
    assert ideal.rms_position_error_m <= paper.rms_position_error_m


@pytest.mark.sim
def test_predicted_column_is_the_state_tau_ahead(short_runs):
    """Row t of x_p, y_p, z_p, psi_p is the prediction for t + tau (what Fig. 4 shifts by tau)."""
    result, _ = short_runs["paper"]
    s = result.series
    t = col(s, "t")
    lag = round(TAU / (t[1] - t[0]))
    window = (t[:-lag] >= 5.0) & (t[:-lag] <= 14.0)
    for name in ("x", "y", "z", "psi"):
        pred = col(s, f"{name}_p")[:-lag][window]
        ahead = col(s, name)[lag:][window]
        now = col(s, name)[:-lag][window]
        assert np.max(np.abs(pred - ahead)) < 0.05 * np.max(np.abs(ahead - now)), name


@pytest.mark.sim
def test_series_layout(short_runs):
    result, _ = short_runs["ideal"]
    s = result.series
    assert s.shape[1] == len(COLUMNS)
    assert np.allclose(np.diff(col(s, "t")), 1e-3)
    assert np.all(np.isfinite(s))
    np.testing.assert_array_equal(result.column("x"), col(s, "x"))
    # desired columns are the mission now (not tau ahead)
    for row in s[:: len(s) // 7]:
        d = SHORT.derivatives(row[0], order=0)[0]
        np.testing.assert_allclose(row[[COLUMNS.index(c) for c in ("x_d", "y_d", "z_d", "psi_d")]], d, atol=1e-12)


@pytest.mark.parametrize("scheme", ["paper", "fsa"])
@pytest.mark.sim
def test_predicting_schemes_compensate_a_downlink_delay_too(scheme):
    """Measurements 30 ms old on arrival: both predictors start from the measurement's time, so
    the tracking stays sub-millimetre (the fsa prediction used to start from 'now': ~15 mm)."""
    mission = LemniscateMission(end_s=9.0)
    cfg = SimulationConfig(controller=ControllerConfig(scheme=scheme, tau=TAU), mission=mission, duration_s=9.0,
                           downlink_delay_s=0.03)
    result = simulate(cfg)
    m = compute_metrics(result.series, COLUMNS, TAU, result.metrics.diverged_at_s, result.metrics.failure,
                        window=(5.0, 9.0))
    assert m.bounded
    assert m.rms_position_error_m < 1e-3


# ---------------------------------------------------------------- refusals
@pytest.mark.unit
def test_unstable_predictor_gains_are_refused():
    with pytest.raises(UnstablePredictorGains, match="Lemma 3"):
        SimulationConfig(controller=ControllerConfig(scheme="paper", tau=TAU, predictor_gains=(20.0,) * 8))
    with pytest.raises(UnstablePredictorGains, match="k_8"):
        ControllerConfig(scheme="paper", tau=0.2, predictor_gains=(1.0,) * 7 + (8.0,))


@pytest.mark.unit
def test_bad_simulation_settings_are_refused():
    with pytest.raises(ValueError):
        SimulationConfig(duration_s=0.0)
    with pytest.raises(ValueError):
        SimulationConfig(dt=0.05)
    with pytest.raises(ValueError):
        ControllerConfig(scheme="smith")
    with pytest.raises(ValueError):
        ControllerConfig(tau=-0.1)


@pytest.mark.unit
def test_the_row_builder_names_every_column():
    from gcs.sim.offline import SeriesRow, series_row

    assert SeriesRow._fields == tuple(COLUMNS)
    state = [0.1 * i for i in range(12)]
    row = series_row(1.5, state, (1.0, 2.0, 3.0, 4.0), tuple(10.0 + i for i in range(8)), 0.01, 0.02, -0.3, 0.4)
    assert row.t == 1.5 and (row.x, row.y, row.z, row.psi) == (state[0], state[1], state[2], state[8])
    assert (row.x_p, row.y_p, row.z_p, row.psi_p) == (14.0, 15.0, 10.0, 11.0)
    assert (row.roll, row.pitch) == (state[6], state[7])
    assert (row.roll_cmd, row.pitch_cmd, row.nu_z, row.nu_psi) == (0.01, 0.02, -0.3, 0.4)
    assert row.tilt_deg == pytest.approx(math.degrees(math.acos(math.cos(state[6]) * math.cos(state[7]))), rel=1e-14)


@pytest.mark.sim
def test_a_crash_is_reported_with_the_vehicle_reason():
    result = simulate(SimulationConfig(controller=ControllerConfig(scheme="none", tau=0.5), duration_s=8.0))
    assert result.metrics.failure is not None and result.counters["crash"] == 1
    assert result.metrics.diverged_at_s is not None
