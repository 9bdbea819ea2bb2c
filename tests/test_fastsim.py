"""The compiled closed loop (gcs.sim.fastsim) against the reference scalar path (gcs.sim.offline).

Same configuration -> same trajectory: every column of the time series within
1e-9 (positions in m; in practice the two paths agree bit for bit), same
metrics, counters and failure.  Short runs (6-8 s: take-off and the start of
eq. 17) keep the reference side cheap; the kernel is compiled once per
checkout and then loaded from numba's cache.
"""

from __future__ import annotations

import json
import math
import random

import numpy as np
import pytest

from gcs.cli import main
from gcs.control.backstepping import BacksteppingGains
from gcs.control.controller import ControllerConfig
from gcs.control.stability import LEMMA3_LIMIT, paper_predictor_gain
from gcs.control.trajectory import LemniscateMission
from gcs.sim import fastsim
from gcs.sim.batch import BATCH_FIELDS, ProgressBar, random_scenarios, simulate_batch
from gcs.sim.offline import SimulationConfig, SimulationResult, simulate
from sitl_vehicle.params import OnboardGains
from tests.support.arrays import max_abs_difference

pytestmark = pytest.mark.sim

#: Agreement asked of every column of the series (m, rad, m/s^2, deg).
ATOL = 1e-9


@pytest.fixture(scope="module", autouse=True)
def compiled():
    fastsim.warm_up()


def assert_same_run(config: SimulationConfig) -> tuple[SimulationResult, SimulationResult]:
    ref = simulate(config)
    fast = fastsim.simulate(config)
    assert fast.series.shape == ref.series.shape
    assert np.isfinite(fast.series).all() == np.isfinite(ref.series).all()
    diff = max_abs_difference(fast.series, ref.series)  # a NaN on one side only is inf
    assert diff <= ATOL, f"fast path differs from the reference by {diff:g}"
    assert fast.counters == ref.counters
    fm, rm = fast.metrics.as_dict(), ref.metrics.as_dict()
    assert fm.keys() == rm.keys()
    for key, value in rm.items():
        if isinstance(value, float):
            assert fm[key] == pytest.approx(value, rel=1e-9, abs=1e-12), key
        else:
            assert fm[key] == value, key
    return ref, fast


@pytest.mark.parametrize("scheme", ["paper", "fsa", "none", "ideal"])
def test_every_scheme_matches_the_reference(scheme):
    ref, fast = assert_same_run(SimulationConfig(controller=ControllerConfig(scheme=scheme), duration_s=6.5))
    assert fast.metrics.bounded and ref.metrics.bounded
    assert fast.sim_wall_s > 0


def test_desired_yaw_mode_and_other_gains_match():
    ctrl = ControllerConfig(
        scheme="paper",
        tau=0.2,
        yaw_mode="desired",
        predictor_gains=tuple(paper_predictor_gain(0.2) * f for f in (0.7, 1.2, 1.0, 1.5, 0.9, 1.1, 1.3, 0.8)),
        gains=BacksteppingGains(tuple(2.0 + 0.1 * i for i in range(8)), tuple(5.0 - 0.2 * i for i in range(8))),
    )
    assert_same_run(SimulationConfig(controller=ctrl, duration_s=7.0))


def test_mass_error_and_delay_mismatch_match():
    ctrl = ControllerConfig(scheme="paper", tau=0.15)
    assert_same_run(
        SimulationConfig(controller=ctrl, duration_s=7.0, mass_error=0.18, uplink_delay_s=0.17, downlink_delay_s=0.02)
    )


def test_noise_matches_the_reference_random_stream():
    ctrl = ControllerConfig(scheme="paper", tau=0.1)
    assert_same_run(SimulationConfig(controller=ctrl, duration_s=6.0, noise_pos_m=1e-4, noise_vel_m_s=2e-4, seed=11))


def test_fsa_with_downlink_delay_noise_and_slower_ground_loop_matches():
    ctrl = ControllerConfig(scheme="fsa", tau=0.3, yaw_mode="desired")
    assert_same_run(
        SimulationConfig(
            controller=ctrl,
            duration_s=6.0,
            control_rate_hz=250.0,
            downlink_delay_s=0.03,
            uplink_delay_s=0.27,
            noise_pos_m=5e-5,
            seed=4,
        )
    )


def test_jitter_measured_delay_and_bias_estimation_match():
    ctrl = ControllerConfig(scheme="paper", tau=0.1, estimate_bias=True)
    assert_same_run(
        SimulationConfig(
            controller=ctrl,
            duration_s=6.0,
            mass_error=-0.12,
            uplink_delay_s=0.11,
            downlink_delay_s=0.02,
            jitter_s=0.005,
            measure_delay=True,
            seed=8,
        )
    )
    assert_same_run(
        SimulationConfig(
            controller=ControllerConfig(scheme="fsa", tau=0.1),
            duration_s=4.0,
            downlink_delay_s=0.02,
            jitter_s=0.01,
            measure_delay=True,
        )
    )


def test_attitude_shaping_and_lag_aware_prediction_match():
    ctrl = ControllerConfig(scheme="paper", tau=0.1, attitude_lag_s=0.15)
    assert_same_run(SimulationConfig(controller=ctrl, duration_s=6.0, attitude_tc_s=0.15))


@pytest.mark.parametrize("reference,omega,tc", [("difference", 50.0, 0.0), ("filter-angle", 80.0, 0.0),
                                                ("filter", 30.0, 0.15)])
def test_onboard_reference_modes_match(reference, omega, tc):
    """Each way eq. (3) gets its references (the command filter, its angle-only form, differencing), with
    noise, a heading target (the filter's wrapped yaw axis) and, for the filter, the first-order shaping."""
    onboard = OnboardGains(reference=reference, reference_omega_rad_s=omega)
    assert_same_run(SimulationConfig(controller=ControllerConfig(yaw_mode="desired"), duration_s=6.0, noise_pos_m=2e-3,
                                     seed=5, onboard=onboard, attitude_tc_s=tc))


def test_measurement_filter_and_arrival_stamps_match():
    ctrl = ControllerConfig(scheme="paper", tau=0.1, measurement_filter_hz=4.0, estimate_bias=True)
    assert_same_run(SimulationConfig(controller=ctrl, duration_s=6.0, noise_pos_m=1e-4, seed=3))
    assert_same_run(SimulationConfig(controller=ControllerConfig(scheme="paper", measurement_filter_hz=8.0),
                                     duration_s=6.0, downlink_delay_s=0.02, measurement_stamps="arrival",
                                     jitter_s=0.003))


def test_settings_the_kernel_does_not_model_are_refused(monkeypatch):
    known = dict(fastsim.MODELLED_FIELDS)
    known["SimulationConfig"] = known["SimulationConfig"] - {"jitter_s"}
    monkeypatch.setattr(fastsim, "MODELLED_FIELDS", known)
    fastsim.check_modelled(SimulationConfig())  # at its default an unmodelled setting is accepted
    with pytest.raises(NotImplementedError, match="jitter_s"):
        fastsim.simulate(SimulationConfig(duration_s=0.01, jitter_s=0.01))


def test_a_crash_stops_both_paths_at_the_same_step_for_the_same_reason():
    ref, fast = assert_same_run(SimulationConfig(controller=ControllerConfig(scheme="none", tau=0.5), duration_s=8.0))
    assert not fast.metrics.bounded
    assert fast.metrics.failure == ref.metrics.failure is not None
    assert fast.metrics.diverged_at_s == ref.metrics.diverged_at_s


def test_uniform_stream_is_python_random():
    rng = random.Random(1234)
    assert list(fastsim.uniform_stream(1234, 1000)) == [rng.random() for _ in range(1000)]


@pytest.mark.parametrize("n", [0, 1, 7, 8, 9, 127, 128, 129, 255, 256, 300, 777, 1025])
def test_pairwise_sum_is_numpy_sum(n):
    rng = np.random.default_rng(n)
    a = rng.standard_normal(n) * 10.0 ** rng.integers(-6, 6, n)
    assert fastsim.np_sum(a) == np.sum(a)


def test_compile_time_is_reported_outside_the_run():
    """warm_up() measured the compile (or cache load) once; a run's sim_wall_s does not include it."""
    assert fastsim.JIT_SECONDS is not None and fastsim.JIT_SECONDS > 0.0
    assert fastsim.warm_up() == 0.0  # already compiled: nothing more to pay
    result = fastsim.simulate(SimulationConfig(duration_s=1.0))
    assert 0.0 < result.sim_wall_s < fastsim.JIT_SECONDS  # (a 1 s mission runs in ms; loading the kernel takes longer)
    assert fastsim.kernel_cached()


# ------------------------------------------------------------------------------------- batch API
def test_batch_returns_one_row_per_config_in_order():
    configs = [
        SimulationConfig(controller=ControllerConfig(scheme=s, tau=tau), duration_s=1.0)
        for s, tau in (("paper", 0.1), ("none", 0.05), ("fsa", 0.2), ("ideal", 0.1), ("paper", 0.3))
    ]
    calls = []
    rows = simulate_batch(configs, progress=lambda done, total: calls.append((done, total)), workers=2)
    assert len(rows) == len(configs)
    assert [r["index"] for r in rows] == list(range(len(configs)))
    assert [(r["scheme"], r["tau_s"]) for r in rows] == [(c.controller.scheme, c.controller.tau) for c in configs]
    assert set(BATCH_FIELDS) <= set(rows[0])
    assert calls[0] == (0, 5) and calls[-1] == (5, 5)
    serial = simulate_batch(configs, workers=1)
    for a, b in zip(rows, serial):
        assert a["max_tilt_deg"] == b["max_tilt_deg"]
        assert a["bounded"] == b["bounded"]
    full = simulate_batch(configs[:2], workers=1, keep_series=True)
    assert all(isinstance(r, SimulationResult) for r in full)
    assert full[0].series.shape == (1000, 20)


def test_random_scenarios_are_reproducible_and_in_range():
    a = random_scenarios(40, seed=3, duration_s=1.0)
    b = random_scenarios(40, seed=3, duration_s=1.0)
    assert a == b
    assert random_scenarios(5, seed=4, duration_s=1.0) != a[:5]
    for cfg in a:
        tau = cfg.controller.tau
        assert 0.02 <= tau <= 0.5
        assert all(tau * k < LEMMA3_LIMIT for k in cfg.controller.resolved_predictor_gains)
        assert abs(cfg.mass_error) <= 0.2
        assert abs(cfg.plant_delay_s / tau - 1.0) <= 0.2 + 1e-12
        assert all(v > 0 for v in cfg.controller.gains.b + cfg.controller.gains.c)
    assert len({cfg.seed for cfg in a}) == len(a)
    mixed = random_scenarios(4, seed=0, duration_s=1.0, schemes=("paper", "none"))
    assert [c.controller.scheme for c in mixed] == ["paper", "none", "paper", "none"]


def test_progress_bar_writes_to_its_stream():
    class Sink:
        def __init__(self) -> None:
            self.text = ""

        def write(self, s: str) -> None:
            self.text += s

        def flush(self) -> None:
            pass

    sink = Sink()
    bar = ProgressBar("batch", stream=sink)
    for i in range(11):
        bar(i, 10)
    assert "10/10" in sink.text


# ------------------------------------------------------------------------------------- command line
def test_sweep_cli_uses_the_fast_path(tmp_path, capsys):
    out = tmp_path / "sweep"
    code = main(
        ["sweep", "--taus", "0.1,0.2", "--schemes", "paper,none", "--duration", "1", "--jobs", "1", "--out", str(out)]
    )
    assert code == 0
    for name in ("sweep.csv", "sweep.md", "sweep.png"):
        assert (out / name).stat().st_size > 0
    assert len((out / "sweep.csv").read_text().splitlines()) == 1 + 4


def test_sweep_cli_batch(tmp_path, capsys):
    out = tmp_path / "batch"
    code = main(["sweep", "--batch", "4", "--seed", "2", "--schemes", "paper", "--duration", "1", "--out", str(out)])
    assert code == 0
    for name in ("batch.csv", "batch.md", "batch.png"):
        assert (out / name).stat().st_size > 0
    assert len((out / "batch.csv").read_text().splitlines()) == 1 + 4
    assert "Monte Carlo: 4 scenarios" in (out / "batch.md").read_text()


def test_simulate_cli_engines(tmp_path, capsys):
    """The default (auto) is the compiled engine where it models the run; reference on request; the same result."""
    out = tmp_path / "sim"
    args = ["simulate", "--duration", "1", "--no-figures", "--quiet", "--out", str(out)]
    assert main(args) == 0
    auto = json.loads((out / "summary.json").read_text())
    assert auto["engine"] == "fast"
    assert main([*args, "--engine", "reference"]) == 0
    ref = json.loads((out / "summary.json").read_text())
    assert ref["engine"] == "reference"
    assert math.isclose(auto["max_tilt_deg"], ref["max_tilt_deg"], rel_tol=1e-12)
    assert auto["rms_position_error_m"] == ref["rms_position_error_m"]


def test_simulate_cli_auto_falls_back_with_a_note_and_fast_refuses(tmp_path, capsys, monkeypatch):
    """A configuration the compiled engine does not model: auto says so in one line and runs the reference."""
    from gcs.sim import fastsim

    def refuse(config):  # noqa: ANN001
        raise NotImplementedError("gcs.sim.fastsim does not model X.y = 1")

    monkeypatch.setattr(fastsim, "check_modelled", refuse)
    out = tmp_path / "sim"
    args = ["simulate", "--duration", "0.5", "--no-figures", "--out", str(out)]
    assert main(args) == 0
    assert json.loads((out / "summary.json").read_text())["engine"] == "reference"
    err = capsys.readouterr().err
    assert "gcs: note: the reference engine runs this configuration (gcs.sim.fastsim does not model X.y = 1)" in err
    assert main([*args, "--engine", "fast"]) == 2
    assert "gcs: error: --engine fast: gcs.sim.fastsim does not model X.y = 1" in capsys.readouterr().err


# ------------------------------------------------------------------------------------- the full mission
#: Every option the compiled path accepts, over the whole 50 s mission (take-off, eq. 17 with its
#: blends, fade-out, landing and touchdown): (id, controller settings, simulation settings).
FULL_MISSION_CASES = [
    ("paper", {"scheme": "paper"}, {}),
    ("fsa", {"scheme": "fsa"}, {}),
    ("none", {"scheme": "none", "tau": 0.05}, {}),
    ("ideal", {"scheme": "ideal"}, {}),
    ("paper-bias-mass", {"scheme": "paper", "estimate_bias": True}, {"mass_error": 0.15}),
    ("paper-lag-shaping", {"scheme": "paper", "attitude_lag_s": 0.15}, {"attitude_tc_s": 0.15}),
    ("paper-px4-shaping", {"scheme": "paper"}, {"attitude_tc_s": 1.0 / 6.5}),
    (
        "paper-noise-jitter-measured-delay",
        {"scheme": "paper", "yaw_mode": "desired"},
        {"noise_pos_m": 1e-4, "noise_vel_m_s": 2e-4, "jitter_s": 0.005, "downlink_delay_s": 0.02,
         "uplink_delay_s": 0.11, "measure_delay": True, "seed": 5},
    ),
    (
        "fsa-delays-noise-250hz",
        {"scheme": "fsa", "tau": 0.2, "yaw_mode": "desired"},
        {"control_rate_hz": 250.0, "downlink_delay_s": 0.03, "uplink_delay_s": 0.17, "noise_pos_m": 5e-5,
         "mass_error": 0.1, "jitter_s": 0.004, "seed": 2},
    ),
    ("none-mass-noise", {"scheme": "none", "tau": 0.05}, {"mass_error": 0.1, "noise_pos_m": 1e-4, "seed": 3}),
    ("ideal-shaping-desired-yaw", {"scheme": "ideal", "yaw_mode": "desired"}, {"attitude_tc_s": 0.15}),
    ("paper-measurement-filter-noise", {"scheme": "paper", "measurement_filter_hz": 5.0},
     {"noise_pos_m": 1e-4, "noise_vel_m_s": 1e-4, "seed": 7}),
    ("paper-arrival-stamps", {"scheme": "paper"}, {"downlink_delay_s": 0.02, "measurement_stamps": "arrival"}),
]


def max_deviation(ref: SimulationResult, fast: SimulationResult) -> float:
    """Largest |fast - ref| over every column and row of the series; a NaN or inf on either side fails."""
    assert fast.series.shape == ref.series.shape
    assert np.isfinite(ref.series).all(), "reference series is not finite"
    assert np.isfinite(fast.series).all(), "fast series is not finite"
    return float(np.max(np.abs(fast.series - ref.series))) if ref.series.size else 0.0


@pytest.mark.slow
@pytest.mark.parametrize(("controller", "simulation"), [c[1:] for c in FULL_MISSION_CASES],
                         ids=[c[0] for c in FULL_MISSION_CASES])
def test_the_full_mission_matches_the_reference(controller, simulation):
    config = SimulationConfig(controller=ControllerConfig(**controller), **simulation)
    assert config.duration_s >= config.mission.duration_s  # every phase, touchdown included
    ref, fast = assert_same_run(config)
    deviation = max_deviation(ref, fast)
    print(f"max |fast - reference| = {deviation:.3g}")
    assert deviation <= ATOL
    # one verdict for both engines (gcs.sim.offline.run_metrics); without prediction the failure criterion
    # may fail the run (docs/paper-notes.md C12), the predicting schemes pass it
    assert (ref.metrics.bounded, ref.metrics.failure) == (fast.metrics.bounded, fast.metrics.failure)
    assert ref.metrics.bounded or controller["scheme"] == "none", ref.metrics.failure
    landing = ref.column("t") >= config.mission.end_s + config.mission.landing_delay_s
    assert (ref.column("z")[landing] == 0.0).any()  # touchdown is part of the comparison


def test_a_compressed_mission_with_its_landing_matches_the_reference():
    """The quick version of the full-mission check: every phase of a compressed mission, touchdown included."""
    mission = LemniscateMission(start_s=2.5, end_s=7.5, blend_s=1.5, takeoff_start_s=0.2, takeoff_s=2.0,
                                landing_delay_s=0.3, landing_s=2.5)
    for scheme in ("paper", "fsa", "none", "ideal"):
        # without prediction the loop fails; with the onboard differencing it still comes down to a touchdown
        # (with the command filter it tips past 80 deg first), so "none" covers the differencing here
        onboard = OnboardGains(reference="difference" if scheme == "none" else "filter")
        config = SimulationConfig(controller=ControllerConfig(scheme=scheme), mission=mission,
                                  duration_s=mission.duration_s + 1.0, onboard=onboard)
        ref, fast = assert_same_run(config)
        assert max_deviation(ref, fast) <= ATOL
        assert ref.column("z")[-1] == 0.0


# ------------------------------------------------------------------------------------- one source
def _compiled(fn):
    """``fn`` compiled by numba the way the kernel compiles it (the leaves are registered by gcs.sim.fastsim)."""
    from numba import njit

    return njit(fn)


def test_the_compiled_leaves_give_the_python_numbers():
    """Each leaf compiled by numba returns what it returns as Python, bit for bit, on random inputs."""
    from gcs.control.backstepping import law_derivative, smooth_backstepping
    from gcs.control.controller import attitude_rates_from_inputs, shape_command
    from gcs.control.predictor import innovation_filter_step, predictor_step
    from gcs.control.trajectory import lemniscate_setpoint
    from sitl_vehicle.dynamics import RigidBody, plant_step
    from sitl_vehicle.onboard import AttitudeGains, OnboardBody, attitude_law, command_filter_step, first_order_lag

    def plant(s, f, t, body):
        return plant_step(s, f, t[0], t[1], t[2], body, 1e-3)

    def law(d, ap, corr, b, c, bias):
        return smooth_backstepping(d[0], d[1], d[2], ap, corr[0], corr[1], corr[2], corr[3], b, c, 9.81, True, bias)

    def law_dot(d, ap, corr, b, c, bias):
        return law_derivative(d[0], d[1], d[2], d[3], ap, corr[0], corr[1], corr[2], corr[3], corr[4], corr[5],
                              corr[6], b, c, 9.81, True, bias, (0.01, 0.0, -0.02, 0.03), 0.3)

    def onboard(s, ang, rat, acc, body, gains, paper):
        return attitude_law(s, ang, rat, acc, -0.3, 0.2, paper, body, gains)

    def mission(t, order, times, out):
        lemniscate_setpoint(t, order, times, out)
        return out

    rng = np.random.default_rng(7)
    tup = lambda n, scale=1.0: tuple(float(v) for v in rng.standard_normal(n) * scale)  # noqa: E731
    body = RigidBody(1.1, 0.008, 0.0085, 0.016, 9.81)
    believed = OnboardBody(1.0, 0.0082, 0.0082, 0.0164, 9.81, 19.6, 2.0, 2.0, 0.5)
    gains = AttitudeGains(40.0, 12.0, 41.0, 12.5, 10.0, 5.0)
    times = LemniscateMission().times
    cplant, claw, conboard, cmission = _compiled(plant), _compiled(law), _compiled(onboard), _compiled(mission)
    cpred, cshape = _compiled(predictor_step), _compiled(shape_command)
    cfilter, clag = _compiled(innovation_filter_step), _compiled(first_order_lag)
    cdot, crates, ccmd = _compiled(law_dot), _compiled(attitude_rates_from_inputs), _compiled(command_filter_step)
    for _ in range(50):
        s = tup(12, 0.3)
        f, t3 = float(10.0 + rng.standard_normal()), tup(3, 0.1)
        assert cplant(s, f, t3, body) == plant(s, f, t3, body)
        d, ap, corr, b, c, bias = (tup(4), tup(4), tup(4)), tup(8), tup(4), tup(8, 0.1), tup(8, 0.1), tup(4, 0.1)
        b, c = tuple(2.0 + v for v in b), tuple(5.0 + v for v in c)
        assert claw(d, ap, corr, b, c, bias) == law(d, ap, corr, b, c, bias)
        d4, corr7 = (*d, tup(4)), tup(7)
        assert cdot(d4, ap, corr7, b, c, bias) == law_dot(d4, ap, corr7, b, c, bias)
        args = tup(4)
        assert crates(*args) == attitude_rates_from_inputs(*args)
        for wrap in (True, False):
            args = (*tup(4, 2.0), 50.0, 1e-3, wrap)
            assert ccmd(*args) == command_filter_step(*args)
        for paper in (True, False):
            args = (s, tup(3, 0.2), tup(3), tup(3), believed, gains, paper)
            assert conboard(*args) == onboard(*args)
        args = (tup(8), tup(8), tup(4, 0.1), -0.2, 0.1, 0.05, -0.03, 0.01, 0.02, tuple(3.7 for _ in range(8)),
                0.15, 9.81, 1e-3, True, (1.0, 2.0, 3.0, 4.0))
        assert cpred(*args) == predictor_step(*args)
        for lead in (0.15, 0.0):
            args = (float(rng.standard_normal() * 3), *tup(2), 1e-3, 7.8, 0.6, 9.81, lead, *tup(2), True, *tup(2))
            assert cshape(*args) == shape_command(*args)
        args = (tup(8), tup(8), tup(8), 5.0, 1e-3)
        assert cfilter(*args) == innovation_filter_step(*args)
        args = (*tup(6), 0.15, 1e-3)
        assert clag(*args) == first_order_lag(*args)
        t = float(rng.uniform(0.0, 52.0))
        for order in range(5):
            py = np.array(mission(t, order, times, [[0.0] * 4 for _ in range(order + 1)]))
            assert np.array_equal(cmission(t, order, times, np.zeros((order + 1, 4))), py)


def test_the_kernel_writes_the_series_row_of_the_reference():
    from gcs.report.metrics import COLUMNS
    from gcs.sim.offline import SeriesRow

    assert SeriesRow._fields == tuple(COLUMNS)
    result = fastsim.simulate(SimulationConfig(duration_s=0.5))
    assert result.series.shape[1] == len(COLUMNS)
