"""The measurement model (sitl_vehicle.sensors, docs/measurement-model.md): GPS + IMU + estimator.

* the estimator against its specification: with the delay it assumes equal to the GPS's lag its
  output follows the truth without lag, a larger assumed delay makes it lead by about the
  difference; white GPS noise comes out smoothed (smaller, and no longer white at the report
  rate); an accelerometer bias is estimated away; a random walk of the GPS shows in the output;
* the defaults against ArduCopter's own LOCAL_POSITION_NED in a recorded SITL flight
  (tests/data/ardupilot_navigation.npz): the model, fed the recorded truth (SIMSTATE), reproduces
  the recorded lag, error, drift and smoothness within the stated tolerances;
* the parameters (ParamTable, PARAM_SET names), the command-line options and the engine choice;
* the emulated vehicle's telemetry path: a real ``sitl_vehicle`` process streaming the model's
  LOCAL_POSITION_NED at 100 Hz, switched off again by PARAM_SET.
"""

from __future__ import annotations

import math
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from sitl_vehicle.paramtable import PX4_SPECS, ParamError, ParamTable
from sitl_vehicle.sensors import MeasurementModel, MeasurementParams, params_to_values
from tests.support import navstats

DATA = Path(__file__).parent / "data" / "ardupilot_navigation.npz"
#: Everything off but the GPS and the estimator (the specification tests add one effect at a time).
QUIET = MeasurementParams(gps_quant_m=0.0, acc_noise_m_s2=0.0, gyro_noise_deg_s=0.0, att_noise_deg=0.0)


def _fly(params: MeasurementParams, truth, duration_s: float, seed: int = 0, dt: float = 1e-3):  # noqa: ANN001
    """Drive the model with a true trajectory ``truth(t) -> (p[3], v[3])``; the 100 Hz reports and truth."""
    def state(t: float) -> list[float]:
        p, v = truth(t)
        return [*p, *v, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]

    prev = state(0.0)
    model = MeasurementModel(params, dt, prev, seed)
    times, out, true = [], [], []
    for k in range(1, int(round(duration_s / dt)) + 1):
        t = k * dt
        s = state(t)
        model.step(t, prev, s)
        prev = s
        if k % 10 == 0:
            times.append(t)
            out.append(model.position())
            true.append(s[:6])
    return np.array(times), np.array(out), np.array(true)


def _sine(amplitude: float = 0.3, freq: float = 0.3):  # noqa: ANN202
    w = 2 * math.pi * freq

    def truth(t: float):  # noqa: ANN202
        return (amplitude * math.sin(w * t), 0.0, -1.5), (amplitude * w * math.cos(w * t), 0.0, 0.0)

    return truth


def _still(t: float):  # noqa: ANN202
    return (0.0, 0.0, -1.5), (0.0, 0.0, 0.0)


# ---------------------------------------------------------------------------- the estimator's specification
@pytest.mark.sim
def test_matched_delay_no_lag_and_mismatch_leads() -> None:
    for assumed, lo, hi in ((0.1, -0.003, 0.003), (0.14, -0.045, -0.015)):
        t, out, true = _fly(replace(QUIET, est_delay_s=assumed), _sine(), 30.0)
        m = t > 10.0
        lag = navstats.lag_s(t, true[:, 0], t[m], out[m, 0])
        assert lo <= lag <= hi, (assumed, lag)  # lag 0.1 s: output late by lag - assumed
        if assumed == 0.1:  # matched: the output is the truth to a fraction of a millimetre
            assert np.max(np.abs(out[m, 0] - true[m, 0])) < 5e-4


@pytest.mark.sim
def test_white_gps_noise_comes_out_smoothed() -> None:
    sigma = 0.01
    t, out, _ = _fly(replace(QUIET, gps_noise_m=sigma), _still, 40.0, seed=3)
    e = out[t > 10.0, :3] - np.array([0.0, 0.0, -1.5])
    std = e[:, :2].std(axis=0)
    # the filter trusts its IMU: the horizontal error is a fraction of the GPS noise, but not nothing
    assert np.all((std > 0.03 * sigma) & (std < 0.7 * sigma)), std
    # 100 Hz reports, no 5 Hz steps: the white part (second difference / sqrt 6) is < 2 % of sigma
    white = np.diff(e[:, 0], 2).std() / math.sqrt(6.0)
    assert white < 0.02 * sigma, white
    # and the report changes every 10 ms (it is not a held 5 Hz sample)
    assert np.count_nonzero(np.diff(e[:, 0])) > 0.95 * (len(e) - 1)


@pytest.mark.sim
def test_accelerometer_bias_is_estimated() -> None:
    bias = (0.2, -0.1, 0.15)
    t, out, _ = _fly(replace(QUIET, acc_bias_m_s2=bias), _still, 40.0)
    late = t > 30.0
    err = np.abs(out[late, :3] - np.array([0.0, 0.0, -1.5])).max(axis=0)
    # dead reckoning on a 0.2 m/s^2 bias would be 90 m off after 30 s; the bias state holds it to cm
    assert np.all(err < 0.03), err
    free = _fly(replace(QUIET, acc_bias_m_s2=bias, est_abias_noise=0.0), _still, 40.0)[1][-1000:, 0]
    assert np.abs(free).max() > np.abs(out[late, 0]).max()  # without the bias state it is worse


@pytest.mark.sim
def test_gps_random_walk_shows_in_the_output() -> None:
    drift = 0.01  # m/sqrt(s)
    finals = []
    for seed in range(6):
        t, out, _ = _fly(replace(QUIET, gps_drift_m_rt_s=drift), _still, 20.0, seed=seed)
        finals.append(out[-1, 0])
    # a random walk after ~20 s: std drift sqrt(20) = 4.5 cm; six seeds, generous bounds
    spread = float(np.sqrt(np.mean(np.square(finals))))
    assert 0.015 < spread < 0.15, finals


# ---------------------------------------------------------------------------- against the recorded flight
def _model_on_recorded_truth(params: MeasurementParams, data: dict, seed: int = 0) -> dict[str, float]:
    """The model fed ArduCopter's recorded truth (smoothed SIMSTATE), measured as the recording is."""
    grid, north = navstats.smooth_truth(data["sim_t"], data["sim_n"])
    _, east = navstats.smooth_truth(data["sim_t"], data["sim_e"])
    dt = 1e-3
    tt = np.arange(grid[0], grid[-1], dt)
    n, e = np.interp(tt, grid, north), np.interp(tt, grid, east)
    vn, ve = np.gradient(n, dt), np.gradient(e, dt)
    prev = [n[0], e[0], -1.5, vn[0], ve[0], 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
    model = MeasurementModel(params, dt, prev, seed=seed, t=tt[0])
    times, out = [], []
    for k in range(1, len(tt)):
        s = [n[k], e[k], -1.5, vn[k], ve[k], 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
        model.step(tt[k], prev, s)
        prev = s
        if k % 10 == 0:
            times.append(tt[k])
            out.append(model.position())
    o = np.array(out)
    return navstats.position_stats(grid, north, east, np.array(times), o[:, 0], o[:, 1], navstats.HOVER_S,
                                   navstats.MOVING_S)


@pytest.mark.sim
def test_defaults_reproduce_the_recorded_arducopter() -> None:
    data = navstats.load(DATA)
    real = navstats.recorded_stats(data)
    # the recording itself (facts of ArduCopter's EKF3 at 100 Hz): a few mm off, ~30 ms early, smooth
    assert -0.045 < real["lag_s"] < -0.015, real
    assert 0.003 < real["err_std_m"] < 0.01, real
    assert real["white_m"] < 2e-4, real
    model = _model_on_recorded_truth(MeasurementParams(), data)
    assert model["lag_s"] == pytest.approx(real["lag_s"], abs=0.010), (model, real)
    assert model["err_std_m"] == pytest.approx(real["err_std_m"], rel=0.35), (model, real)
    assert model["drift_2s_m"] == pytest.approx(real["drift_2s_m"], rel=0.35), (model, real)
    assert model["white_m"] < 2e-4, model  # as smooth as the real one at the report rate
    # the attitude noise default against ATTITUDE - SIMSTATE at hover (0.12 mrad = 0.007 deg)
    hv = (data["att_t"] >= navstats.HOVER_S[0]) & (data["att_t"] < navstats.HOVER_S[1])
    roll_err = data["att_roll"][hv] - np.interp(data["att_t"][hv], data["sim_t"], data["sim_roll"])
    assert math.degrees(roll_err.std()) == pytest.approx(MeasurementParams().att_noise_deg, rel=0.5)


# ---------------------------------------------------------------------------- parameters and options
@pytest.mark.unit
def test_parameters_round_trip_and_validation() -> None:
    for table in (ParamTable(), ParamTable(PX4_SPECS, "MPC_THR_HOVER")):
        assert table.measurement_params() is None  # off by default: the true state
        table.set("SIM_GPS1_ENABLE", 1)
        assert params_to_values(table.measurement_params()) == pytest.approx(params_to_values(MeasurementParams()))
        table.set("SIM_GPS1_LAG_MS", 200)
        table.set("SIM_ACC1_BIAS_Y", -0.5)
        mp = table.measurement_params()
        assert mp.gps_lag_s == pytest.approx(0.2) and mp.acc_bias_m_s2[1] == pytest.approx(-0.5)
        for name, bad in (("SIM_GPS1_HZ", 0.0), ("SIM_GPS1_RND", -1.0), ("EK3_TAU_OUTPUT", 0.0),
                          ("GPS1_DELAY_MS", 5000.0)):
            with pytest.raises(ParamError):
                table.set(name, bad)
        assert table.measurement_params() == mp  # refused sets change nothing


@pytest.mark.unit
def test_gcs_options_and_engine_fallback(capsys: pytest.CaptureFixture[str]) -> None:
    from gcs.cli import main
    from gcs.cli.options import measurement_config
    from gcs.config import ConfigError
    from gcs.sim import fastsim
    from gcs.sim.offline import SimulationConfig

    assert measurement_config(None, None) is None and measurement_config("truth", []) is None
    mp = measurement_config(None, ["SIM_GPS1_HZ=10", "GPS1_DELAY_MS=100"])
    assert mp.gps_hz == 10 and mp.est_delay_s == pytest.approx(0.1)
    for bad in (["SIM_GPS1_HZ"], ["NO_SUCH=1"], ["SIM_GPS1_HZ=1000"]):
        with pytest.raises(ConfigError):
            measurement_config("gps", bad)
    with pytest.raises(NotImplementedError, match="measurement"):
        fastsim.check_modelled(SimulationConfig(measurement=MeasurementParams()))
    assert main(["simulate", "--measurement-param", "SIM_GPS1_HZ=x", "--duration", "1"]) == 2
    assert "SIM_GPS1_HZ" in capsys.readouterr().err
    assert main(["simulate", "--measurement-model", "gps", "--engine", "fast", "--duration", "1",
                 "--no-figures", "--quiet"]) == 2
    # gcs demo refuses before it starts a process
    assert main(["demo", "--measurement-param", "SIM_GPS1_LAG_MS=-5", "--duration", "1",
                 "--out", "/nonexistent/x"]) == 2
    assert "SIM_GPS1_LAG_MS" in capsys.readouterr().err


@pytest.mark.sim
def test_config_file_sets_the_model(tmp_path: Path) -> None:
    import json

    from gcs.cli import main

    cfg = tmp_path / "m.toml"
    cfg.write_text('[simulation]\nmeasurement_model = "gps"\n[measurement]\nSIM_GPS1_HZ = 10\n')
    out = tmp_path / "run"
    assert main(["simulate", "--config", str(cfg), "--scheme", "fsa", "--duration", "0.5", "--no-figures",
                 "--quiet", "--out", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["measurement"]["gps_hz"] == 10 and summary["measurement"]["gps_lag_s"] == pytest.approx(0.1)
    cfg.write_text('[measurement]\nSIM_GPS1_HZ = 1000\n')
    assert main(["simulate", "--config", str(cfg), "--duration", "0.5", "--out", str(out)]) == 2


@pytest.mark.sim
def test_offline_with_the_model_flies_and_reports_the_estimate() -> None:
    from gcs.control.controller import ControllerConfig
    from gcs.sim.offline import SimulationConfig, _ReferenceLoop, simulate

    config = SimulationConfig(controller=ControllerConfig(scheme="fsa", tau=0.1), duration_s=12.0,
                              control_rate_hz=100.0, measurement=MeasurementParams())
    result = simulate(config)
    assert result.metrics.bounded
    # the ground was fed the estimate, not the truth: what it got differs from the truth by mm, not 0
    loop = _ReferenceLoop(config)
    for i in range(8000):
        t = i * loop.dt
        if i % loop.every == 0:
            loop.ground_tick(t)
        loop.deliver(t)
        loop.vehicle_step(t)
    measured = loop.measure()
    truth = loop.state
    diff = [measured[4] - truth[0], measured[5] - truth[1], measured[0] - truth[2]]
    assert 0 < max(abs(d) for d in diff) < 0.05, diff


# ---------------------------------------------------------------------------- the emulated vehicle
@pytest.mark.process
def test_sitl_streams_the_estimate_and_param_set_turns_it_off() -> None:
    from tests.support import vehicle as sitl

    with sitl("--measurement-model", "gps", "--param", "SIM_GPS1_RND=0.02") as (_, v):
        v.pump(0.5)
        xs, stamps = [], []
        end = time.monotonic() + 2.0
        while time.monotonic() < end:
            m = v.recv("LOCAL_POSITION_NED", 1.0)
            if m is not None:
                xs.append(m.x)
                stamps.append(m.time_boot_ms)
        xs_a = np.array(xs)
        # on the ground at rest (the truth is 0): a noisy, smooth estimate at the stream rate
        assert len(xs_a) > 150, len(xs_a)
        assert 1e-4 < np.abs(xs_a).max() < 0.05, xs_a.max()
        assert np.count_nonzero(np.diff(xs_a)) > 0.9 * (len(xs_a) - 1)
        assert np.abs(np.diff(xs_a, 2)).max() < np.abs(xs_a).max()
        rolls = [m.roll for m in (v.recv("ATTITUDE", 1.0) for _ in range(100)) if m is not None]
        # SIM_ATT_RND 0.007 deg of white noise on the reported attitude (the true one is level)
        assert 0.003 < math.degrees(float(np.std(rolls))) < 0.015, np.std(rolls)
        assert v.set_param("SIM_GPS1_ENABLE", 0).param_value == 0
        v.pump(0.3)
        assert v.recv("LOCAL_POSITION_NED").x == 0.0  # the true state again


# ---------------------------------------------------------------- the noise study (gcs compare --study noise)
@pytest.mark.sim
def test_noise_study_runs_and_writes_its_table(tmp_path: Path) -> None:
    import json

    from gcs.cli import main

    code = main(["compare", "--study", "noise", "--conditions", "pos-0,estimator", "--schemes", "fsa",
                 "--duration", "4", "--jobs", "1", "--quiet", "--out", str(tmp_path)])
    assert code == 0
    md = (tmp_path / "compare.md").read_text()
    assert "| no noise |" in md and "GPS 5 Hz + IMU + estimator" in md and "true position" in md
    rows = {r["condition"]: r for r in json.loads((tmp_path / "compare.json").read_text())["rows"]}
    assert rows["estimator"]["engine"] == "reference"  # the compiled engine does not model it
    assert rows["estimator"]["measurement"] == "gps"
    assert main(["compare", "--study", "noise", "--conditions", "nominal", "--out", str(tmp_path)]) == 2


@pytest.mark.unit
def test_noise_study_realtime_command_lines(tmp_path: Path) -> None:
    from gcs.cli import build_parser
    from gcs.sim.compare import ALL_CONDITIONS, NOISE_STUDY, demo_argv

    for condition in NOISE_STUDY:
        argv = demo_argv(condition, "robust", 10.0, tmp_path)
        args = build_parser().parse_args(argv[3:])  # gcs demo accepts every one of them
        if condition.measurement is not None:
            assert args.measurement_model == "gps"
    argv = demo_argv(ALL_CONDITIONS["estimator-matched"], "fsa", 10.0, tmp_path)
    assert argv[argv.index("--measurement-param") + 1] == "GPS1_DELAY_MS=100"
    argv = demo_argv(ALL_CONDITIONS["vel-10mm-s"], "fsa", 10.0, tmp_path)
    assert argv[argv.index("--sitl-param") + 1] == "SIM_NOISE_VEL=0.01"
    argv = demo_argv(ALL_CONDITIONS["estimator"], "robust", 10.0, tmp_path)
    args = build_parser().parse_args(argv[3:])
    assert args.robust and args.scheme == "paper" and args.measurement_model == "gps"
