"""The full model (1), the onboard inputs (2) and (4), and the reduced model (5).

Every check is against the printed equations (with the readings of docs/paper-notes.md),
implemented independently here with numpy matrices, never against values
copied from the project's own output.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from gcs.control.reduced_model import (
    attitude_from_inputs,
    g_matrix,
    horizontal_accel,
    inputs_from_attitude,
    reduced_derivative,
)
from sitl_vehicle.dynamics import (
    apply_ground_contact,
    body_rates_to_euler_rates,
    derivative,
    euler_rates_to_body_rates,
    h_dot_times_rates,
    initial_state,
    rk4_step,
)
from sitl_vehicle.onboard import (
    AttitudeReference,
    AttitudeTarget,
    attitude_from_reduced_inputs,
    onboard_control,
    reduced_inputs_from_attitude,
)
from sitl_vehicle.params import OnboardGains, VehicleParams

pytestmark = pytest.mark.unit

G = 9.81
#: Distinct principal moments so that swapped axes cannot cancel out.
ASYMMETRIC = VehicleParams(ixx=0.011, iyy=0.017, izz=0.029)
#: Thrust and torque limits so large that the clamps of eq. (2) never act.
UNLIMITED = VehicleParams(
    ixx=0.011, iyy=0.017, izz=0.029, max_thrust_n=1e12, max_torque_nm=(1e12, 1e12, 1e12)
)


#: Onboard gains: irrelevant where the PD terms of eq. (3) vanish, but must be valid.
GAINS = OnboardGains()


# ---------------------------------------------------------------- helpers
def h_matrix(phi: float, theta: float) -> np.ndarray:
    """H of eq. (1) as printed."""
    sf, cf, st, ct = math.sin(phi), math.cos(phi), math.sin(theta), math.cos(theta)
    return np.array([[1.0, 0.0, -st], [0.0, cf, ct * sf], [0.0, -sf, ct * cf]])


def g_np(psi: float) -> np.ndarray:
    """G(psi) of eq. (1) as printed."""
    return np.array([[math.cos(psi), math.sin(psi)], [math.sin(psi), -math.cos(psi)]])


def inertia(params: VehicleParams) -> np.ndarray:
    return np.diag([params.ixx, params.iyy, params.izz])


def h_dot(rho: np.ndarray, rho_dot: np.ndarray, eps: float = 1e-6) -> np.ndarray:
    """dH/dt along rho_dot by a central difference (independent of h_dot_times_rates)."""
    plus = rho + eps * rho_dot
    minus = rho - eps * rho_dot
    return (h_matrix(plus[0], plus[1]) - h_matrix(minus[0], minus[1])) / (2.0 * eps)


def rotation_body_to_ned(phi: float, theta: float, psi: float) -> np.ndarray:
    """Z-Y-X Euler rotation R = Rz(psi) Ry(theta) Rx(phi)."""
    cf, sf = math.cos(phi), math.sin(phi)
    ct, st = math.cos(theta), math.sin(theta)
    cp, sp = math.cos(psi), math.sin(psi)
    rx = np.array([[1, 0, 0], [0, cf, -sf], [0, sf, cf]])
    ry = np.array([[ct, 0, st], [0, 1, 0], [-st, 0, ct]])
    rz = np.array([[cp, -sp, 0], [sp, cp, 0], [0, 0, 1]])
    return rz @ ry @ rx


def eq1_numpy(state, thrust, torque, params: VehicleParams) -> np.ndarray:
    """Eq. (1) as printed (docs/paper-notes.md P2 for the cross term), solved for rho''."""
    phi, theta, psi = state[6:9]
    rho = np.array(state[6:9])
    rho_dot = np.array(state[9:12])
    m = params.mass_kg
    acc_xy = -(thrust / m) * g_np(psi) @ np.array([math.sin(theta) * math.cos(phi), math.sin(phi)])
    acc_z = params.gravity_m_s2 - (thrust / m) * math.cos(theta) * math.cos(phi)
    h = h_matrix(phi, theta)
    i_mat = inertia(params)
    lhs = h.T @ i_mat @ h
    rhs = h.T @ np.cross(i_mat @ h @ rho_dot, h @ rho_dot) - h.T @ i_mat @ h_dot(rho, rho_dot) @ rho_dot
    rhs = rhs + h.T @ np.asarray(torque)
    rho_ddot = np.linalg.solve(lhs, rhs)
    return np.concatenate([state[3:6], acc_xy, [acc_z], rho_dot, rho_ddot])


def random_state(rng: np.random.Generator, tilt: float = 1.2) -> list[float]:
    """A state inside Assumption 1 (|phi|, |theta| < pi/2), with brisk rates."""
    s = [0.0] * 12
    s[0:3] = rng.uniform(-3.0, 3.0, 3)
    s[3:6] = rng.uniform(-2.0, 2.0, 3)
    s[6] = rng.uniform(-tilt, tilt)
    s[7] = rng.uniform(-tilt, tilt)
    s[8] = rng.uniform(-math.pi, math.pi)
    s[9:12] = rng.uniform(-3.0, 3.0, 3)
    return [float(v) for v in s]


def reference_for(state, nu_tilde, nu_z) -> AttitudeReference:
    """An onboard reference whose eq. (3) output is exactly nu_tilde.

    The targets equal the current angles and rates, so the proportional and
    derivative terms of eq. (3) vanish and nu_phi, nu_theta are the
    feed-forward accelerations; nu_psi is sent directly (paper yaw mode).
    """
    ref = AttitudeReference()
    ref.target = AttitudeTarget(
        roll=state[6], pitch=state[7], yaw=state[8],
        euler_rates=(state[9], state[10], state[11]),
        thrust_accel=nu_z, yaw_accel=nu_tilde[2],
    )
    ref.angles = (state[6], state[7], state[8])
    ref.rates = (state[9], state[10], state[11])
    ref.accels = (nu_tilde[0], nu_tilde[1], 0.0)
    return ref


# ---------------------------------------------------------------- eq. (1)
def test_eq1_matches_printed_equation_at_random_states():
    rng = np.random.default_rng(1)
    for _ in range(50):
        state = random_state(rng)
        thrust = float(rng.uniform(0.0, 25.0))
        torque = rng.uniform(-0.5, 0.5, 3)
        got = np.array(derivative(state, thrust, tuple(torque), ASYMMETRIC))
        want = eq1_numpy(state, thrust, torque, ASYMMETRIC)
        np.testing.assert_allclose(got, want, rtol=1e-7, atol=1e-7)


def test_translational_eq1_is_thrust_along_minus_body_z_rotated_to_ned():
    rng = np.random.default_rng(2)
    for _ in range(30):
        state = random_state(rng)
        thrust = float(rng.uniform(0.0, 25.0))
        acc = np.array(derivative(state, thrust, (0.0, 0.0, 0.0), ASYMMETRIC)[3:6])
        r = rotation_body_to_ned(*state[6:9])
        want = np.array([0.0, 0.0, G]) + r @ np.array([0.0, 0.0, -thrust / ASYMMETRIC.mass_kg])
        np.testing.assert_allclose(acc, want, atol=1e-12)


def test_h_dot_times_rates_is_the_time_derivative_of_h():
    rng = np.random.default_rng(3)
    for _ in range(30):
        s = random_state(rng)
        rho, rho_dot = np.array(s[6:9]), np.array(s[9:12])
        got = np.array(h_dot_times_rates(*s[6:8], *s[9:12]))
        np.testing.assert_allclose(got, h_dot(rho, rho_dot) @ rho_dot, atol=1e-8)


def test_h_and_its_inverse_are_consistent():
    rng = np.random.default_rng(4)
    for _ in range(100):
        phi, theta = rng.uniform(-1.4, 1.4, 2)
        v = rng.uniform(-5.0, 5.0, 3)
        omega = euler_rates_to_body_rates(phi, theta, v)
        np.testing.assert_allclose(omega, h_matrix(phi, theta) @ v, atol=1e-12)
        np.testing.assert_allclose(body_rates_to_euler_rates(phi, theta, omega), v, atol=1e-9)
        np.testing.assert_allclose(
            euler_rates_to_body_rates(phi, theta, body_rates_to_euler_rates(phi, theta, v)), v, atol=1e-9
        )


def test_h_matches_euler_kinematics_of_the_rotation():
    """omega = H rho_dot is the body angular velocity of R = Rz Ry Rx: skew(omega) = R^T R'."""
    rng = np.random.default_rng(5)
    for _ in range(20):
        s = random_state(rng)
        rho, rho_dot = np.array(s[6:9]), np.array(s[9:12])
        eps = 1e-6
        r = rotation_body_to_ned(*rho)
        r_dot = (rotation_body_to_ned(*(rho + eps * rho_dot)) - rotation_body_to_ned(*(rho - eps * rho_dot))) / (
            2 * eps
        )
        w = r.T @ r_dot
        omega = np.array([w[2, 1], w[0, 2], w[1, 0]])
        np.testing.assert_allclose(euler_rates_to_body_rates(s[6], s[7], s[9:12]), omega, atol=1e-7)


def test_torque_free_rigid_body_conserves_energy_and_angular_momentum():
    """Zero torque: 1/2 w^T I w and the inertial angular momentum R I w are constant (RK4, 1 ms)."""
    params = ASYMMETRIC
    i_mat = inertia(params)
    state = initial_state(z=-10.0)
    state[6], state[7], state[8] = 0.1, -0.05, 0.3
    omega0 = np.array([0.4, -0.3, 3.0])  # spin near the major axis: tumbles, no singularity
    state[9:12] = body_rates_to_euler_rates(state[6], state[7], omega0)

    def invariants(s):
        w = np.array(euler_rates_to_body_rates(s[6], s[7], s[9:12]))
        return 0.5 * w @ i_mat @ w, rotation_body_to_ned(*s[6:9]) @ (i_mat @ w)

    e0, l0 = invariants(state)
    tilts = []
    for _ in range(3000):
        state = rk4_step(state, 0.0, (0.0, 0.0, 0.0), params, 1e-3)
        tilts.append(abs(state[7]))
    e1, l1 = invariants(state)
    assert max(tilts) < 1.0  # stayed inside Assumption 1
    assert max(tilts) > 0.06  # ...and really tumbled
    assert abs(e1 - e0) / e0 < 1e-8
    np.testing.assert_allclose(l1, l0, rtol=0, atol=1e-8 * np.linalg.norm(l0))
    # body-frame magnitude of the angular momentum is conserved too
    w1 = np.array(euler_rates_to_body_rates(state[6], state[7], state[9:12]))
    assert abs(np.linalg.norm(i_mat @ w1) - np.linalg.norm(l0)) < 1e-8 * np.linalg.norm(l0)


def test_rk4_converges_with_order_four():
    params = ASYMMETRIC
    s0 = [0.1, -0.2, -1.0, 0.5, -0.3, 0.2, 0.3, -0.2, 0.5, 1.0, -0.8, 0.6]
    thrust, torque = 12.0, (0.003, -0.002, 0.001)
    duration = 0.4

    def run(dt):
        s = list(s0)
        for _ in range(round(duration / dt)):
            s = rk4_step(s, thrust, torque, params, dt)
        return np.array(s)

    reference = run(duration / 3200)
    errors = [np.max(np.abs(run(duration / n) - reference)) for n in (25, 50, 100)]
    ratios = [errors[0] / errors[1], errors[1] / errors[2]]
    orders = [math.log2(r) for r in ratios]
    assert all(3.6 < p < 4.4 for p in orders), (errors, orders)


# ---------------------------------------------------------------- eq. (2) into eq. (1)
def test_eq2_substituted_into_eq1_gives_the_reduced_model():
    """rho'' = nu_tilde, z'' = nu_z and [x'', y''] = (nu_z - g) G(psi) [tan th, tan ph / cos th]."""
    rng = np.random.default_rng(6)
    for _ in range(100):
        state = random_state(rng)
        nu_tilde = rng.uniform(-20.0, 20.0, 3)
        nu_z = float(rng.uniform(-8.0, 8.0))
        ref = reference_for(state, nu_tilde, nu_z)
        thrust, torque = onboard_control(state, ref, UNLIMITED, GAINS)
        d = derivative(state, thrust, torque, UNLIMITED)
        np.testing.assert_allclose(d[9:12], nu_tilde, rtol=1e-9, atol=1e-9)
        assert d[5] == pytest.approx(nu_z, abs=1e-9)
        phi, theta, psi = state[6:9]
        want_xy = (nu_z - G) * g_np(psi) @ np.array([math.tan(theta), math.tan(phi) / math.cos(theta)])
        np.testing.assert_allclose(d[3:5], want_xy, rtol=1e-9, atol=1e-9)
        # eq. (2) is eq. (1) inverted: the same answer with the independent numpy eq. (1)
        np.testing.assert_allclose(eq1_numpy(state, thrust, torque, UNLIMITED)[9:12], nu_tilde, atol=1e-6)


def test_eq4_attitude_gives_horizontal_accel_of_reduced_model():
    """With theta, phi from eq. (4): [x'', y''] = (nu_z - g) G(psi) u2 (eq. 5)."""
    rng = np.random.default_rng(7)
    for _ in range(100):
        state = random_state(rng)
        u2 = rng.uniform(-1.5, 1.5, 2)
        nu_z = float(rng.uniform(-8.0, 8.0))
        roll, pitch = attitude_from_reduced_inputs(*u2)
        assert (roll, pitch) == pytest.approx(attitude_from_inputs(*u2), abs=1e-15)
        assert abs(roll) < math.pi / 2 and abs(pitch) < math.pi / 2  # Assumption 1 by construction
        state[6], state[7] = roll, pitch
        ref = reference_for(state, (0.0, 0.0, 0.0), nu_z)
        thrust, torque = onboard_control(state, ref, UNLIMITED, GAINS)
        d = derivative(state, thrust, torque, UNLIMITED)
        want = (nu_z - G) * g_np(state[8]) @ u2
        np.testing.assert_allclose(d[3:5], want, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(horizontal_accel(nu_z, state[8], u2), want, rtol=1e-12, atol=1e-12)
        # the inverse of eq. (4) in both packages
        np.testing.assert_allclose(reduced_inputs_from_attitude(roll, pitch), u2, atol=1e-12)
        np.testing.assert_allclose(inputs_from_attitude(roll, pitch), u2, atol=1e-12)


def test_reduced_derivative_is_eq5():
    rng = np.random.default_rng(8)
    for _ in range(20):
        s = rng.uniform(-2, 2, 8)
        u1, u2 = rng.uniform(-3, 3, 2), rng.uniform(-1, 1, 2)
        d = reduced_derivative(s, u1, u2)
        np.testing.assert_allclose(d[0:2], s[2:4])
        np.testing.assert_allclose(d[2:4], u1)
        np.testing.assert_allclose(d[4:6], s[6:8])
        np.testing.assert_allclose(d[6:8], (u1[0] - G) * g_np(s[1]) @ u2, atol=1e-12)


# ---------------------------------------------------------------- G(psi)
@pytest.mark.parametrize("psi", np.linspace(-4.0, 4.0, 17))
def test_g_is_an_involutive_reflection(psi):
    g = np.array(g_matrix(psi))
    np.testing.assert_allclose(g, g_np(psi), atol=0)
    np.testing.assert_allclose(g @ g, np.eye(2), atol=1e-15)
    assert np.linalg.det(g) == pytest.approx(-1.0, abs=1e-15)
    np.testing.assert_allclose(g, g.T)


# ---------------------------------------------------------------- ground contact
def test_free_fall_cannot_pass_through_the_floor_and_comes_to_rest():
    params = VehicleParams()
    state = initial_state(z=-1.0)
    impacts = []
    zs = []
    for _ in range(1500):
        state = rk4_step(state, 0.0, (0.0, 0.0, 0.0), params, 1e-3)
        contact = apply_ground_contact(state, 0.0, params)
        state = contact.state
        zs.append(state[2])
        impacts.append(contact.impact_speed_m_s)
    assert max(zs) <= 0.0
    assert state[2] == 0.0 and state[5] == 0.0
    # the first touch reports the free-fall speed sqrt(2 g h)
    first = next(v for v in impacts if v > 0.0)
    assert first == pytest.approx(math.sqrt(2 * G * 1.0), rel=0.01)


def test_rests_on_the_ground_while_thrust_is_below_weight():
    params = VehicleParams()
    weight = params.mass_kg * params.gravity_m_s2
    state = initial_state(x=1.0, y=2.0, z=0.0, yaw=0.7)
    for _ in range(500):
        state = rk4_step(state, 0.9 * weight, (0.0, 0.0, 0.0), params, 1e-3)
        contact = apply_ground_contact(state, 0.9 * weight, params)
        assert contact.on_ground
        state = contact.state
    assert state[0:6] == pytest.approx([1.0, 2.0, 0.0, 0.0, 0.0, 0.0], abs=1e-12)
    assert state[8] == pytest.approx(0.7)


def test_lifts_off_when_thrust_exceeds_weight():
    params = VehicleParams()
    thrust = 1.2 * params.mass_kg * params.gravity_m_s2
    state = initial_state()
    for _ in range(500):
        state = rk4_step(state, thrust, (0.0, 0.0, 0.0), params, 1e-3)
        state = apply_ground_contact(state, thrust, params).state
    # z'' = g - f/m = -0.2 g for 0.5 s (NED: up is negative)
    assert state[2] == pytest.approx(-0.5 * 0.2 * G * 0.5**2, rel=0.02)
