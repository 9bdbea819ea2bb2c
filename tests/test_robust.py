"""``--robust`` and the drag model (beyond the paper, docs/robust.md).

Checked against the equations (the drag rows of the plant and of the predictor, the estimate's
sign), against the recorded real flights (the drag they show), and in the calibrated emulators
offline (what ``--robust`` gains over the paper's scheme on them).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from gcs.control.controller import ControllerConfig, GroundController
from gcs.control.identification import fit_translational_drag
from gcs.control.predictor import drag_compensated_bias, drag_estimate_step, predictor_step
from gcs.control.robust import VEHICLE_MODELS, robust_controller, vehicle_model_for
from sitl_vehicle import response
from sitl_vehicle.dynamics import RigidBody, state_derivative

DATA = Path(__file__).parent / "data" / "drag_flights.npz"


@pytest.mark.unit
def test_plant_drag_row_is_minus_c_v():
    """Eq. (1) with drag: level, thrust = weight, moving: the acceleration is -c v on each axis."""
    body = RigidBody(1.0, 0.01, 0.01, 0.02, 9.81, 0.5)
    s = (0.0, 0.0, -1.0, 0.8, -0.4, 0.2, 0.0, 0.0, 0.3, 0.0, 0.0, 0.0)
    d = state_derivative(s, 9.81, 0.0, 0.0, 0.0, body)
    assert d[3] == pytest.approx(-0.5 * 0.8)
    assert d[4] == pytest.approx(-0.5 * -0.4)
    assert d[5] == pytest.approx(-0.5 * 0.2)
    d0 = state_derivative(s, 9.81, 0.0, 0.0, 0.0, body._replace(drag_per_s=0.0))
    assert d0[3:6] == (0.0, 0.0, 0.0)


@pytest.mark.unit
def test_predictor_drag_decays_the_velocity_exponentially():
    """Coasting level (u2 = 0, nu_z = 0), no injection: the predicted velocity follows v0 exp(-c t)."""
    c, dt = 0.8, 0.001
    a = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, -0.5)
    zeros8, zeros4 = (0.0,) * 8, (0.0,) * 4
    for _ in range(2000):  # 2 s
        a, _, _ = predictor_step(a, zeros8, zeros4, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, (1.0,) * 8, 0.0, 9.81, dt,
                                 False, zeros4, c)
    assert a[6] == pytest.approx(math.exp(-c * 2.0), rel=2e-3)
    assert a[7] == pytest.approx(-0.5 * math.exp(-c * 2.0), rel=2e-3)
    # the position is the integral of the velocity: (1 - exp(-c t)) / c
    assert a[4] == pytest.approx((1.0 - math.exp(-c * 2.0)) / c, rel=2e-3)


@pytest.mark.unit
def test_law_offsets_add_the_drag_at_the_predicted_velocity():
    """The law cancels bias - c v_p: its commanded acceleration gains + c v_p."""
    ap = (0.0, 0.0, 0.1, 0.0, 0.0, 0.0, 0.6, -0.3)
    assert drag_compensated_bias((0.01, 0.02, 0.03, 0.04), ap, 0.5) == pytest.approx(
        (0.01 - 0.05, 0.02, 0.03 - 0.3, 0.04 + 0.15))


@pytest.mark.unit
def test_drag_estimate_moves_against_the_velocity_error():
    """Vehicle faster than predicted along its velocity (e_v . v > 0): the modelled drag was too high."""
    e = [0.0] * 8
    e[6], e[7] = 0.01, 0.0
    assert drag_estimate_step(0.5, e, 1.0, 0.0, 10.0, 0.01) < 0.5
    e[6] = -0.01
    assert drag_estimate_step(0.5, e, 1.0, 0.0, 10.0, 0.01) > 0.5
    assert drag_estimate_step(0.0, [0.0] * 6 + [1.0, 1.0], 1.0, 1.0, 1e3, 1.0) == 0.0  # kept >= 0
    assert drag_estimate_step(2.9, [0.0] * 6 + [-1.0, -1.0], 1.0, 1.0, 1e3, 1.0) == 3.0  # and <= 3 1/s


@pytest.mark.unit
def test_vehicle_models_are_the_calibrated_emulators_numbers():
    """One set of numbers: the ground's --robust priors are the emulator's fitted constants (ArduPilot's latency
    apart: the recorded flights' attitude echo, tests/test_echo_delay.py, against the identification flight's)."""
    ap, px4 = VEHICLE_MODELS["ardupilot"], VEHICLE_MODELS["px4"]
    assert ap.latency_s < response.ARDUPILOT_LATENCY_S
    assert ap.drag_prior_per_s == response.AIRFRAME_DRAG_PER_S["ardupilot"]
    assert ap.attitude_lag_s == 0.0  # ArduCopter takes the body-rate feed-forward: no lag to predict
    assert px4.latency_s == response.PX4_LATENCY_S
    assert px4.attitude_lag_s == response.PX4_INPUT_TC_S
    assert px4.drag_prior_per_s == response.AIRFRAME_DRAG_PER_S["px4"]
    assert vehicle_model_for("px4-first-order") is px4
    assert vehicle_model_for("paper").drag_prior_per_s == 0.0


@pytest.mark.unit
def test_robust_controller_keeps_the_paper_gains_and_explicit_settings():
    base = ControllerConfig(tau=0.1)
    rob = robust_controller(base, VEHICLE_MODELS["px4"])
    assert rob.estimate_bias and rob.estimate_drag and rob.models_drag
    assert rob.resolved_predictor_gains == base.resolved_predictor_gains
    assert rob.gains == base.gains
    assert rob.measured_horizon(0.1) == pytest.approx(0.1 + VEHICLE_MODELS["px4"].latency_s)
    mine = robust_controller(ControllerConfig(tau=0.1, drag_per_s=0.4, attitude_lag_s=0.1), VEHICLE_MODELS["px4"])
    assert (mine.drag_per_s, mine.attitude_lag_s) == (0.4, 0.1)
    assert robust_controller(ControllerConfig(scheme="none"), VEHICLE_MODELS["px4"]) == ControllerConfig(scheme="none")
    ctl = GroundController(rob)
    assert ctl.predictor.drag_per_s == VEHICLE_MODELS["px4"].drag_prior_per_s
    # the velocity map where the autopilot's filter has a steady one (EKF3), not on PX4; the flag wins
    assert robust_controller(base, VEHICLE_MODELS["ardupilot"]).velocity_map and not rob.velocity_map
    assert robust_controller(ControllerConfig(tau=0.1, velocity_map=True), VEHICLE_MODELS["px4"]).velocity_map
    observer = GroundController(robust_controller(base, VEHICLE_MODELS["ardupilot"])).velocity_offset
    assert observer is not None and observer.velocity_map and (observer.scale, observer.rotation_rad) == (0.0, 0.0)
    # the horizon measured in flight from the attitude's echo, not with a cascade
    assert rob.measures_echo_delay and robust_controller(base, VEHICLE_MODELS["ardupilot"]).measures_echo_delay
    assert not robust_controller(ControllerConfig(tau=0.1, cascade_p_per_s=6.0, cascade_delay_s=0.09),
                                 VEHICLE_MODELS["px4"]).measures_echo_delay
    assert ctl.predictor.drag_gain > 0.0


def _flight(key: str):
    d = np.load(DATA)
    att = {n: d[f"{key}_attitude_{n}"].astype(float) for n in ("t", "roll", "pitch", "yaw")}
    pos = {n: d[f"{key}_position_{n}"].astype(float) for n in ("t", "vx", "vy", "vz")}
    return att, pos


@pytest.mark.unit
@pytest.mark.parametrize("key, window, expected", [
    ("ardupilot", (5.0, 45.0), 0.245),  # ArduPilot's SIM_Motor momentum drag at hover, its formula
    ("px4", (5.0, 20.0), 1.0),  # PX4 SIH: SIH_KDV / SIH_MASS
])
def test_recorded_real_flights_show_the_simulators_drag(key, window, expected):
    """The real vehicles' own flights: a linear drag explains most of what the double integrator misses.

    The expected values come from the autopilots' simulator sources, not from a fit; the fitted
    value is within 10 % of them, and the drag term removes most of the residual of eq. (1) without it.
    """
    att, pos = _flight(key)
    fit = fit_translational_drag(att, pos, *window)
    assert fit is not None and fit.samples > 1000
    assert fit.drag_per_s == pytest.approx(expected, rel=0.10)
    assert fit.residual_m_s2 < 0.55 * fit.residual_without_drag_m_s2
    assert abs(fit.lag_s) <= 0.03  # ATTITUDE and LOCAL_POSITION_NED are on one clock
    # the emulator's preset is the fit (docs/robust.md), to the third decimal
    assert response.AIRFRAME_DRAG_PER_S[key] == pytest.approx(fit.drag_per_s, abs=0.002)


def _emulator_run(response_name: str, robust: bool, plant_drag: float | None = None):
    """The 50 s mission offline in a calibrated emulator at the ground's 100 Hz (as ``gcs simulate``
    --attitude-response NAME [--robust] --control-rate 100 builds it)."""
    from gcs.cli import build_parser
    from gcs.cli.options import simulation_config
    from gcs.sim.offline import simulate

    argv = ["simulate", "--attitude-response", response_name, "--control-rate", "100"]
    argv += ["--robust"] if robust else []
    argv += [] if plant_drag is None else ["--plant-drag", str(plant_drag)]
    return simulate(simulation_config(build_parser().parse_args(argv), {}))


@pytest.mark.sim
@pytest.mark.parametrize("name, robust_rms_mm, robust_tilt_deg, paper_rms_mm", [
    ("ardupilot", 3.0, 10.0, 5.0),
    ("px4", 5.0, 15.0, 20.0),
])
def test_robust_tracks_in_the_calibrated_emulator_where_the_paper_scheme_does_not(
        name, robust_rms_mm, robust_tilt_deg, paper_rms_mm):
    """The targets of --robust in the calibrated emulators (RMS against the true state, 5-45 s), and that the
    emulator is no longer kind to the paper's scheme (its drag and attitude response cost millimetres)."""
    rob = _emulator_run(name, True)
    assert rob.metrics.bounded
    assert rob.metrics.rms_position_error_m < robust_rms_mm * 1e-3
    assert rob.metrics.max_tilt_deg < robust_tilt_deg
    paper = _emulator_run(name, False)
    assert paper.metrics.rms_position_error_m > paper_rms_mm * 1e-3
    assert paper.metrics.rms_position_error_m > 5.0 * rob.metrics.rms_position_error_m


@pytest.mark.sim
@pytest.mark.slow
def test_drag_estimate_moves_from_a_wrong_prior_toward_the_airframe():
    """An airframe with 2.4x the prior's drag: the estimate ends nearer the truth than it started, and bounded."""
    result = _emulator_run("ardupilot", True, plant_drag=0.6)
    assert result.metrics.bounded
    start = VEHICLE_MODELS["ardupilot"].drag_prior_per_s
    end = result.estimates["drag_estimate_per_s"]
    assert abs(end - 0.6) < 0.5 * abs(start - 0.6)
    assert result.metrics.rms_position_error_m < 10e-3


@pytest.mark.process
@pytest.mark.realtime
@pytest.mark.slow
@pytest.mark.parametrize("autopilot, rms_mm, tilt_deg", [("ardupilot", 3.0, 10.0), ("px4", 5.0, 15.0)])
def test_robust_through_the_three_processes(tmp_path: Path, autopilot: str, rms_mm: float, tilt_deg: float):
    """``gcs demo --robust`` against the calibrated emulator of each autopilot, 25 s through the real link.

    The ground station detects the autopilot from HEARTBEAT and takes its model; the summary says so, and the
    drag estimate stays near the emulator's airframe.
    """
    import json

    from tests.support import run_demo

    out = tmp_path / "demo"
    proc = run_demo(out, "--robust", "--autopilot", autopilot, "--attitude-response", autopilot, "--duration", "25",
                    "--no-offline", timeout=240)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["robust"]["autopilot_model"] == autopilot
    assert summary["bounded"]
    assert summary["rms_position_error_m"] < rms_mm * 1e-3, summary["rms_position_error_m"]
    assert summary["max_tilt_deg"] < tilt_deg
    assert summary["drag_estimate_per_s"] == pytest.approx(response.AIRFRAMES[autopilot].drag_per_s, abs=0.3)


@pytest.mark.unit
@pytest.mark.parametrize("t0", [9.0, 23.7])
def test_law_derivative_carries_the_moving_bias_and_drag(t0):
    """With the bias state and the drag model the law's offsets (bias - c v_p) move: law_derivative's
    nu_z', u2' against a central difference of eq. (15) on a_p and the bias moving by eq. (7) with both."""
    from gcs.control.backstepping import BacksteppingGains, law_derivative, smooth_backstepping
    from gcs.control.stability import default_bias_gain, paper_predictor_gain
    from gcs.control.trajectory import LemniscateMission

    mission, tau, drag = LemniscateMission(), 0.1, 0.4
    k = (paper_predictor_gain(tau),) * 8
    lg = tuple(default_bias_gain(v) for v in (k[2], k[3], k[6], k[7]))
    b, c = BacksteppingGains().b, BacksteppingGains().c
    d = mission.derivatives(t0 + tau, order=3)
    ap0 = (d[0][2] + 0.03, d[0][3] + 0.2, 0.0, 0.1, d[0][0] - 0.04, d[0][1] + 0.02, d[1][0] + 0.03, d[1][1] - 0.06)
    inj = (0.002, -0.01, 0.003, 0.004, -0.001, 0.002, -0.005, 0.004)
    bias0 = (0.05, 0.01, -0.03, 0.02)
    kc = (k[0] * inj[0], k[1] * inj[1], k[4] * inj[4], k[5] * inj[5])

    def law(t, ap, bias):
        dd = mission.derivatives(t + tau, order=2)
        return smooth_backstepping(dd[0], dd[1], dd[2], ap, *kc, b, c, 9.81, True,
                                   drag_compensated_bias(bias, ap, drag))

    out = law(t0, ap0, bias0)
    u = (out[0], out[1], out[2], out[3])
    h = 1e-5

    def moved(step):
        ap, bias, _ = predictor_step(ap0, inj, bias0, *u, 0.0, 0.0, k, 0.0, 9.81, step, True, lg, drag)
        return law(t0 + step, ap, bias)

    plus, minus = moved(h), moved(-h)
    bias_dot = (lg[0] * inj[2], lg[1] * inj[3], lg[2] * inj[6], lg[3] * inj[7])
    dot = law_derivative(d[0], d[1], d[2], d[3], ap0, *kc, k[2] * inj[2], k[6] * inj[6], k[7] * inj[7], b, c, 9.81,
                         True, drag_compensated_bias(bias0, ap0, drag), bias_dot, drag)
    for j, idx in ((0, 0), (1, 2), (2, 3)):  # nu_z', u2x', u2y'
        fd = (plus[idx] - minus[idx]) / (2.0 * h)
        assert dot[j] == pytest.approx(fd, rel=1e-5, abs=1e-8), (j, dot[j], fd)


@pytest.mark.sim
def test_robust_survives_white_position_noise_on_the_ardupilot_emulator():
    """3 mm of white position noise per tick at the flight's 100 Hz: --robust's rate feed-forward (the analytic
    rate plus a low-passed remainder of the difference) keeps it bounded and within a few millimetres; with the
    backward difference alone the same flight failed (2.4 m RMS, 69 deg)."""
    from gcs.cli import build_parser
    from gcs.cli.options import simulation_config
    from gcs.sim.offline import simulate

    argv = ["simulate", "--attitude-response", "ardupilot", "--control-rate", "100", "--yaw-mode", "desired",
            "--robust", "--noise-pos", "0.003"]
    result = simulate(simulation_config(build_parser().parse_args(argv), {}))
    assert result.metrics.bounded
    assert result.metrics.rms_position_error_m < 5e-3
    assert result.metrics.max_tilt_deg < 12.0


@pytest.mark.unit
def test_a_vehicle_tuned_otherwise_than_the_models_is_named() -> None:
    """PX4's model was fitted on MC_ROLL_P = MC_PITCH_P = 4 (the recorded identification flight); a PX4 with its
    stock 6.5 of another version has another attitude loop (docs/identification.md), and the ground says so."""
    from gcs.control.robust import VEHICLE_MODELS, model_mismatch

    px4 = VEHICLE_MODELS["px4"]
    assert dict(px4.fitted_on) == {"MC_ROLL_P": 4.0, "MC_PITCH_P": 4.0}
    assert model_mismatch(px4, {"MC_ROLL_P": 4.2, "MC_PITCH_P": 3.7}) == {}  # within 10 %
    assert model_mismatch(px4, {"MC_ROLL_P": 6.5, "MC_PITCH_P": 6.5}) == {"MC_ROLL_P": (4.0, 6.5),
                                                                          "MC_PITCH_P": (4.0, 6.5)}
    assert model_mismatch(px4, {"MC_ROLL_P": None}) == {}  # not reported: nothing to say
    assert model_mismatch(VEHICLE_MODELS["ardupilot"], {"MC_ROLL_P": 6.5}) == {}
