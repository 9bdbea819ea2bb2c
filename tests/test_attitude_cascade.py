"""The attitude cascade of docs/paper-notes.md B8: a P loop around a rate loop that acts d late.

theta'(t) = P (theta_sp(t - d) - theta(t - d)) (PX4: MC_ROLL_P around its rate controller).  Sending
theta_sp(s) = theta_d(s - d) + theta_d'(s) / P makes theta(t) = theta_d(t - d) exactly; the ground then predicts
d further (``ControllerConfig.measured_horizon``) and feeds the prediction the law's angles undelayed.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np
import pytest

from gcs.control.controller import ControllerConfig, GroundController, delayed_inputs
from gcs.control.reduced_model import attitude_from_inputs
from gcs.control.trajectory import LemniscateMission

P_PER_S, DELAY_S = 6.5, 0.094


def _cascade_response(t: np.ndarray, setpoint: np.ndarray, p_gain: float, delay_s: float) -> np.ndarray:
    """theta of theta'(t) = P (theta_sp(t - d) - theta(t - d)) from rest (explicit Euler on the grid of t)."""
    dt = t[1] - t[0]
    n = int(round(delay_s / dt))
    theta = np.zeros_like(t)
    for i in range(len(t) - 1):
        j = max(i - n, 0)
        theta[i + 1] = theta[i] + dt * p_gain * (setpoint[j] - theta[j])
    return theta


@pytest.mark.unit
def test_the_cascade_lead_makes_the_attitude_the_law_angle_delayed() -> None:
    # a law angle that starts at rest (C^1) and then moves at 0.2 and 0.75 Hz, as the lemniscate and a correction
    dt = 1e-4
    t = np.arange(0.0, 12.0, dt)
    ramp = np.clip((t - 1.0) / 2.0, 0.0, 1.0) ** 2 * (3.0 - 2.0 * np.clip((t - 1.0) / 2.0, 0.0, 1.0))
    law = ramp * (0.1 * np.sin(2 * np.pi * 0.2 * t) + 0.03 * np.sin(2 * np.pi * 0.75 * t))
    law_rate = np.gradient(law, dt)
    n = int(round(DELAY_S / dt))
    led = np.concatenate([np.zeros(n), law[:-n]]) + law_rate / P_PER_S  # theta_d(s - d) + theta_d'(s) / P
    theta = _cascade_response(t, led, P_PER_S, DELAY_S)
    want = np.concatenate([np.zeros(n), law[:-n]])
    assert np.max(np.abs(theta - want)) < 2e-3 * np.max(np.abs(law))  # (Euler's error at dt = 0.1 ms)
    # the plain angle sent (no lead) trails by about 1/P and overshoots: the cascade is lightly damped
    plain = _cascade_response(t, law, P_PER_S, DELAY_S)
    assert np.max(np.abs(plain - want)) > 50 * np.max(np.abs(theta - want))


@pytest.mark.unit
def test_delayed_inputs_interpolates_and_forgets() -> None:
    history = deque((0.01 * i, 0.1 * i, -0.2 * i) for i in range(20))
    assert delayed_inputs(history, 0.19, 0.094) == pytest.approx((0.96, -1.92))
    assert history[0][0] <= 0.19 - 0.094 < history[1][0]
    assert delayed_inputs(deque([(0.0, 0.3, 0.4)]), 5.0, 0.1) == (0.3, 0.4)


@pytest.mark.unit
def test_the_ground_sends_the_delayed_law_angle_plus_the_lead_and_predicts_the_law_angle() -> None:
    mission = LemniscateMission()
    config = ControllerConfig(tau=0.13, cascade_p_per_s=P_PER_S, cascade_delay_s=DELAY_S)
    assert config.measured_horizon(0.1) == pytest.approx(0.1 + DELAY_S)
    assert not config.blends_rates
    controller = GroundController(config, mission)
    state = [-1.0, 0.0, 0.0, 0.0, 0.02, -0.01, 0.0, 0.0]
    laws, sent = [], []
    for i in range(60):
        t = 6.0 + 0.01 * i
        step = controller.update(t, state)
        laws.append((t, *step.control.u2, *step.control.u2_dot))
        sent.append((step.command.roll, step.command.pitch))
    t_now = laws[-1][0]
    # the law's u2 at t - d, interpolated between ticks, then its eq. (4) angles ...
    ts = np.array([r[0] for r in laws])
    old = attitude_from_inputs(np.interp(t_now - DELAY_S, ts, [r[1] for r in laws]),
                               np.interp(t_now - DELAY_S, ts, [r[2] for r in laws]))
    # ... plus the rate of the law's angles / P: the analytic one, its difference's remainder low-passed at 2 Hz
    rem, rate = (0.0, 0.0), (0.0, 0.0)
    for (t0, x0, y0, _, _), (t1, x1, y1, xd, yd) in zip(laws, laws[1:]):
        a0, a1 = attitude_from_inputs(x0, y0), attitude_from_inputs(x1, y1)
        q = 1.0 + x1 * x1
        r = y1 / math.sqrt(q)
        analytic = ((yd - y1 * x1 * xd / q) / math.sqrt(q) / (1.0 + r * r), xd / q)
        w = 1.0 - math.exp(-2.0 * math.pi * 2.0 * (t1 - t0))
        rem = tuple(rem[j] + w * ((a1[j] - a0[j]) / (t1 - t0) - analytic[j] - rem[j]) for j in range(2))
        rate = (analytic[0] + rem[0], analytic[1] + rem[1])
    assert sent[-1][0] == pytest.approx(old[0] + rate[0] / P_PER_S, abs=1e-9)
    assert sent[-1][1] == pytest.approx(old[1] + rate[1] / P_PER_S, abs=1e-9)


@pytest.mark.unit
def test_a_cascade_excludes_a_first_order_lag_and_bad_values_are_refused() -> None:
    with pytest.raises(ValueError, match="exclude"):
        ControllerConfig(attitude_lag_s=0.15, cascade_p_per_s=P_PER_S)
    with pytest.raises(ValueError, match="cascade"):
        ControllerConfig(cascade_p_per_s=P_PER_S, cascade_delay_s=0.6)


@pytest.mark.unit
def test_the_cli_takes_the_cascade_from_a_flag_or_a_config_file_and_refuses_a_bad_one(tmp_path, capsys) -> None:
    import argparse

    from gcs.cli import main
    from gcs.cli.options import add_controller_options, controller_config

    p = argparse.ArgumentParser()
    add_controller_options(p, flight=True)
    config = controller_config(p.parse_args(["--attitude-cascade", "6.5,0.094"]), {})
    assert (config.cascade_p_per_s, config.cascade_delay_s) == (6.5, 0.094)
    config = controller_config(p.parse_args([]), {"controller": {"attitude_cascade": [4.0, 0.05]}})
    assert (config.cascade_p_per_s, config.cascade_delay_s) == (4.0, 0.05)
    with pytest.raises(SystemExit):
        p.parse_args(["--attitude-cascade", "6.5"])
    assert "expected P,D" in capsys.readouterr().err
    bad = tmp_path / "bad.toml"
    bad.write_text('[controller]\nattitude_cascade = "6.5,x"\n')
    assert main(["simulate", "--config", str(bad), "--out", str(tmp_path / "bad")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "attitude_cascade" in err[0]


@pytest.mark.sim
def test_on_a_cascade_vehicle_the_cascade_lead_tracks_and_the_plain_command_does_not() -> None:
    """The emulator's cascade stage (sitl_vehicle.response.CascadeShaping: P 6 1/s, d 90 ms), the paper's
    mission through 0.1 s of uplink, the horizon 0.1 s + d: --attitude-cascade 6,0.09 tracks to a few
    millimetres (true state), the paper's command (no lead, the same horizon) is an order of magnitude worse."""
    from gcs.sim.offline import SimulationConfig, simulate
    from sitl_vehicle.response import ResponseParams

    model = ResponseParams(1.0 / 6.0, rate_feedforward=False, rate_delay_s=0.09)
    results = {}
    for cascade in (True, False):
        ctrl = ControllerConfig(tau=0.19, yaw_mode="desired", cascade_p_per_s=6.0 if cascade else 0.0,
                                cascade_delay_s=0.09 if cascade else 0.0)
        results[cascade] = simulate(SimulationConfig(controller=ctrl, uplink_delay_s=0.1, attitude_model=model,
                                                     control_rate_hz=100.0)).metrics
    assert results[True].bounded and results[True].rms_position_error_m < 3e-3, results[True]
    assert results[True].max_tilt_deg < 10.0
    assert results[False].rms_position_error_m > 10 * results[True].rms_position_error_m, results[False]


@pytest.mark.unit
def test_robust_keeps_a_given_cascade_and_latency() -> None:
    from gcs.control.robust import robust_controller, vehicle_model_for

    px4 = vehicle_model_for("px4")
    given = robust_controller(ControllerConfig(cascade_p_per_s=6.0, cascade_delay_s=0.09, vehicle_latency_s=0.087),
                              px4)
    assert given.attitude_lag_s == 0.0 and given.cascade_p_per_s == 6.0
    assert given.measured_horizon(0.1) == pytest.approx(0.1 + 0.087 + 0.09)
    default = robust_controller(ControllerConfig(), px4)
    assert default.attitude_lag_s == px4.attitude_lag_s and default.vehicle_latency_s == px4.latency_s


@pytest.mark.unit
def test_the_fits_cascade_is_the_emulators_recurrence() -> None:
    """``cascade_axis`` (what ``gcs identify --models cascade`` fits) is CascadeShaping's recurrence on one axis
    for a whole-step delay, and with no rate delay it is the first-order lag of T = 1/P (B8)."""
    from sitl_vehicle.onboard import AttitudeReference
    from sitl_vehicle.response import CascadeShaping, cascade_axis

    dt, p_gain, d = 0.0025, 6.0, 0.09
    t_cmd = np.arange(0.0, 3.0, 0.01)
    cmd = np.where(t_cmd >= 0.5, math.radians(5.0), 0.0) + math.radians(2.0) * np.sin(3.0 * t_cmd) * (t_cmd > 1.5)
    t_out = np.arange(0.1, 2.9, 0.01)
    fast = cascade_axis(p_gain, d, t_cmd, cmd, t_out, 0.0, dt)
    stage = CascadeShaping(p_gain, d)
    stage.reset(float(cmd[0]), 0.0)
    grid = np.arange(0.0, 3.0, dt)
    roll = []
    for tk in grid:
        sp = float(cmd[np.searchsorted(t_cmd, tk, side="right") - 1])
        ref = AttitudeReference(gap_s=0.01, target=object(), angles=(sp, 0.0, 0.0))
        roll.append(stage.apply(dt, ref).angles[0])
    assert np.max(np.abs(fast - np.interp(t_out, grid, roll))) < 1e-9
    lag = cascade_axis(p_gain, 0.0, t_cmd, cmd, t_out, 0.0, 1e-4)
    step = math.radians(5.0) * (1.0 - np.exp(-p_gain * (t_out - 0.5)))
    m = (t_out > 0.5) & (t_out < 1.5)
    assert np.max(np.abs(lag[m] - step[m])) < math.radians(0.01)
