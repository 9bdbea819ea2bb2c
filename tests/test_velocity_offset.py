"""The velocity-offset observer (beyond the paper, docs/paper-notes.md B7; gcs/control/velocity_offset.py).

Checked against its equations (a constant offset is found, consistent measurements are left alone),
against eq. (7)'s steady state (a velocity offset b leaves the predictor a position error b / k, which
the law turns into a tracking offset) and against a recorded flight of ArduPilot's own ArduCopter,
whose EKF3 reports a velocity that is not the rate of its reported position.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from gcs.control.controller import ControllerConfig, GroundController
from gcs.control.reduced_model import horizontal_accel, inputs_from_attitude
from gcs.control.trajectory import LemniscateMission
from gcs.control.velocity_offset import MAX_OFFSET_M_S, VelocityOffsetObserver, velocity_offset_step

RECORDED = Path(__file__).parent / "data" / "ardupilot_local_position.npz"


def _state(z: float, dz: float, x: float, y: float, dx: float, dy: float) -> list[float]:
    return [z, 0.0, dz, 0.0, x, y, dx, dy]


@pytest.mark.unit
def test_a_constant_offset_is_found_and_removed():
    """Moving at 0.3 m/s along x while the velocity reads 0.3 + 0.02: b -> 0.02, the corrected velocity 0.3."""
    obs = VelocityOffsetObserver(0.2)
    for i in range(3001):  # 30 s at 100 Hz
        t = 0.01 * i
        out = obs.correct(t, _state(-1.0, -0.01, 0.3 * t, -0.1 * t, 0.32, -0.1))
    assert obs.offset == pytest.approx([-0.01, 0.02, 0.0], abs=2e-5)
    assert out[6] == pytest.approx(0.3, abs=2e-5) and out[7] == pytest.approx(-0.1, abs=2e-5)
    assert out[2] == pytest.approx(0.0, abs=2e-5)  # z: reads -0.01 while holding height
    assert out[4] == 0.3 * 30.0 and out[0] == -1.0  # positions untouched


@pytest.mark.unit
def test_a_broken_estimate_is_not_corrected_beyond_the_bound():
    """A velocity 6 m/s off a still position (an estimator dead-reckoning): the removed offset stops at 0.5 m/s."""
    obs = VelocityOffsetObserver(0.2)
    for i in range(2001):
        obs.correct(0.01 * i, _state(-1.0, 0.0, 2.0, 0.0, 6.0, 0.0))
    assert obs.offset[1] == MAX_OFFSET_M_S


@pytest.mark.unit
def test_consistent_measurements_are_left_alone():
    """A sinusoid whose velocity is its position's rate: the offset stays below 1 % of the speed."""
    obs = VelocityOffsetObserver(0.5)
    w = 2.0 * math.pi / 5.0
    worst = 0.0
    for i in range(2001):
        t = 0.01 * i
        obs.correct(t, _state(0.0, 0.0, 0.5 * math.sin(w * t), 0.0, 0.5 * w * math.cos(w * t), 0.0))
        worst = max(worst, abs(obs.offset[1]))
    assert worst < 0.01 * 0.5 * w


@pytest.mark.unit
def test_the_same_measurement_twice_does_not_advance_it_and_a_gap_reseeds():
    obs = VelocityOffsetObserver(0.2)
    obs.correct(0.0, _state(0.0, 0.0, 0.0, 0.0, 0.1, 0.0))
    obs.correct(0.01, _state(0.0, 0.0, 0.0, 0.0, 0.1, 0.0))
    after = list(obs.offset)
    obs.correct(0.01, _state(0.0, 0.0, 0.0, 0.0, 0.1, 0.0))
    assert obs.offset == after
    obs.correct(5.0, _state(0.0, 0.0, 7.0, 0.0, 0.1, 0.0))  # 5 s of silence, then 7 m further
    assert obs.offset == after  # the jump is not read as a velocity
    with pytest.raises(ValueError, match="bandwidth"):
        VelocityOffsetObserver(0.0)


@pytest.mark.unit
def test_step_is_the_observer_equations():
    """b' = -w^2 r, p_hat' = v_m - b + 2 w r, r = p_m - p_hat at the step's midpoint."""
    p_hat, b = velocity_offset_step(0.1, 0.02, 0.15, 0.5, 2.0, 0.01)
    r = 0.15 - (0.1 + 0.005 * (0.5 - 0.02))
    assert b == pytest.approx(0.02 - 4.0 * r * 0.01)
    assert p_hat == pytest.approx(0.1 + (0.5 - b + 4.0 * r) * 0.01)
    # moving at its own velocity: nothing to correct
    assert velocity_offset_step(1.0, 0.0, 1.0 + 0.005 * 0.3, 0.3, 2.0, 0.01) == pytest.approx((1.003, 0.0))


def _hover_offset(velocity_offset_hz: float, offset: float) -> tuple[float, float]:
    """Hover on the reduced model (5) for 30 s, its x velocity read ``offset`` too high.

    Returns the x error [m] and eq. (7)'s injected x error e_p(t - tau) [m] at the end.

    The ground loop (eq. 7 + eq. 15 at 100 Hz, bias estimated) with its commands reaching the model
    after tau = 0.1 s; the command's angles and thrust through eqs. (4)-(5).
    """
    tau, dt = 0.1, 0.01
    mission = LemniscateMission(start_s=100.0, end_s=140.0)  # take-off, then hover at 1 m
    ctrl = GroundController(ControllerConfig(tau=tau, yaw_mode="desired", estimate_bias=True,
                                             velocity_offset_hz=velocity_offset_hz), mission)
    s = [0.0] * 6  # z, x, y and their rates (NED)
    queue = [(0.0, (0.0, 0.0))] * round(tau / dt)
    for i in range(3000):
        step = ctrl.update(i * dt, [s[0], 0.0, s[3], 0.0, s[1], s[2], s[4] + offset, s[5]])
        c = step.command
        queue.append((c.thrust_accel, inputs_from_attitude(c.roll, c.pitch)))
        nu_z, u2 = queue.pop(0)
        ax, ay = horizontal_accel(nu_z, 0.0, u2)  # eq. (5)
        for j, a in enumerate((nu_z, ax, ay)):
            s[j], s[3 + j] = s[j] + s[3 + j] * dt + 0.5 * a * dt * dt, s[3 + j] + a * dt
    return s[1], ctrl.predictor.injection[4]


@pytest.mark.sim
def test_the_offset_moves_the_hover_by_offset_over_k_and_the_observer_removes_it():
    """Eq. (7)'s steady state: v_p = v_m and x_p' = v_p + k e_x = 0 leave e_x = -b / k (k = e^-1 / tau).

    The law (15) then holds the prediction where its velocity row balances, so the vehicle sits at
    least b / k from the reference; with the observer both go.
    """
    b = 0.015
    k = math.exp(-1.0) / 0.1
    error, injected = _hover_offset(0.0, b)
    assert injected == pytest.approx(-b / k, rel=0.01)
    assert error < -b / k
    error, injected = _hover_offset(0.2, b)
    assert abs(error) < 0.02 * b / k and abs(injected) < 0.02 * b / k


@pytest.mark.unit
def test_recorded_arducopter_velocity_is_not_its_position_rate():
    """ArduCopter's EKF3 (ArduPilot's SITL): v is 1-2 cm/s off dp/dt all flight; the observer finds it."""
    d = np.load(RECORDED)
    t = d["boot_s"]
    state = np.stack([d["z"], np.zeros_like(t), d["vz"], np.zeros_like(t), d["x"], d["y"], d["vx"], d["vy"]], 1)
    obs = VelocityOffsetObserver(0.2)
    corrected = np.array([obs.correct(float(ti), row.astype(float)) for ti, row in zip(t, state, strict=True)])
    window = (t > 10.0) & (t < t[-1] - 3.0)
    span = t[window][-1] - t[window][0]
    for p, v in ((4, 6), (5, 7)):
        rate = (state[window, p][-1] - state[window, p][0]) / span
        measured = state[window, v].mean() - rate
        assert abs(measured) > 0.01  # the recording: x -15, y +16 mm/s
        assert abs(corrected[window, v].mean() - rate) < 0.1 * abs(measured)


def _similarity_fit(t: np.ndarray, state: np.ndarray, window: np.ndarray) -> tuple[float, float]:
    """Batch least squares of the position's increments over 1 s on the velocity's integral over the same
    second: dp = (1 + s) R(r) int v dt + b dt, the scale s and rotation r [rad] (independent of the observer)."""
    from scipy.integrate import cumulative_trapezoid

    ix = cumulative_trapezoid(state[:, 6], t, initial=0.0)
    iy = cumulative_trapezoid(state[:, 7], t, initial=0.0)
    idx = np.flatnonzero(window)
    ends = np.searchsorted(t, t[idx] + 1.0)
    keep = ends < len(t)
    a, b = idx[keep], ends[keep]
    dx, dy = state[b, 4] - state[a, 4], state[b, 5] - state[a, 5]
    jx, jy, dt = ix[b] - ix[a], iy[b] - iy[a], t[b] - t[a]
    n = len(a)
    rows = np.concatenate([np.c_[jx, -jy, dt, np.zeros(n)], np.c_[jy, jx, np.zeros(n), dt]])
    sol = np.linalg.lstsq(rows, np.concatenate([dx, dy]), rcond=None)[0]
    return float(math.hypot(sol[0], sol[1]) - 1.0), float(math.atan2(sol[1], sol[0]))


@pytest.mark.unit
def test_the_velocity_map_finds_a_scale_and_rotation_it_is_given():
    """A position that moves as 0.985 R(-1.1 deg) v_m - b on the paper's lemniscate: the map and offset found."""
    s_true, r_true, b_true = -0.015, math.radians(-1.1), (0.012, -0.015)
    obs = VelocityOffsetObserver(0.2, velocity_map=True)
    c, s = math.cos(r_true), math.sin(r_true)
    for k in range(5001):  # 50 s at 100 Hz
        t = 0.01 * k
        vx, vy = 0.5 * math.pi / 5 * math.cos(math.pi * t / 5), 0.5 * 2 * math.pi / 5 * math.cos(2 * math.pi * t / 5)
        x, y = 0.5 * math.sin(math.pi * t / 5), 0.5 * math.sin(2 * math.pi * t / 5)
        # v_m such that (1 + s) R v_m - b = (vx, vy)
        ux, uy = (vx + b_true[0]) / (1 + s_true), (vy + b_true[1]) / (1 + s_true)
        vmx, vmy = c * ux + s * uy, -s * ux + c * uy
        out = obs.correct(t, _state(-1.0, 0.0, x, y, vmx, vmy))
    assert obs.scale == pytest.approx(s_true, abs=0.002)
    assert math.degrees(obs.rotation_rad) == pytest.approx(math.degrees(r_true), abs=0.1)
    assert obs.offset[1:] == pytest.approx(list(b_true), abs=2e-3)
    assert out[6] == pytest.approx(vx, abs=3e-3) and out[7] == pytest.approx(vy, abs=3e-3)  # the position's rate


@pytest.mark.unit
def test_recorded_arducopter_position_moves_a_degree_off_its_velocity():
    """ArduCopter's EKF3 (ArduPilot's SITL, the recorded flight): its position moves as its velocity turned by
    about -1 deg and shrunk by about 1.5 % (a batch fit says so); the velocity map finds the same."""
    d = np.load(RECORDED)
    t = d["boot_s"]
    state = np.stack([d["z"], np.zeros_like(t), d["vz"], np.zeros_like(t), d["x"], d["y"], d["vx"], d["vy"]],
                     1).astype(float)
    window = (t > t[0] + 8.0) & (t < t[0] + 46.0)
    s_fit, r_fit = _similarity_fit(t, state, window)
    assert -1.6 < math.degrees(r_fit) < -0.6 and -0.03 < s_fit < -0.005  # the recording, not a model of it
    obs = VelocityOffsetObserver(0.2, velocity_map=True)
    for ti, row in zip(t, state, strict=True):
        obs.correct(float(ti), row)
    assert math.degrees(obs.rotation_rad) == pytest.approx(math.degrees(r_fit), abs=0.25)
    assert obs.scale == pytest.approx(s_fit, abs=0.006)


@pytest.mark.unit
@pytest.mark.parametrize("psi", [0.0, 0.7, -2.5])
def test_the_trimmed_attitude_makes_the_mapped_acceleration_the_laws(psi: float) -> None:
    """Eqs. (4)-(6): the sent attitude's acceleration, mapped by (1 + s) R(r), is the law's own."""
    from gcs.control.velocity_offset import trimmed_attitude

    scale, rot = -0.015, math.radians(-1.1)
    roll, pitch = math.radians(6.0), math.radians(-4.0)
    r2, p2, rr, pr = trimmed_attitude(roll, pitch, 0.3, -0.2, scale, rot)
    law = horizontal_accel(7.0, psi, inputs_from_attitude(roll, pitch))
    sent = horizontal_accel(7.0, psi, inputs_from_attitude(r2, p2))
    c, s = math.cos(rot), math.sin(rot)
    mapped = ((1 + scale) * (c * sent[0] - s * sent[1]), (1 + scale) * (s * sent[0] + c * sent[1]))
    assert mapped == pytest.approx(law, abs=1e-9)
    assert trimmed_attitude(roll, pitch, 0.3, -0.2, 0.0, 0.0) == pytest.approx((roll, pitch, 0.3, -0.2))
    assert math.hypot(rr, pr) == pytest.approx(math.hypot(0.3, -0.2) / (1 + scale))
