"""Full quadrotor model, eq. (1), in NED with Z-Y-X Euler angles.

State vector (12 floats, SI units, NED inertial frame, +z down)::

    [x, y, z, vx, vy, vz, phi, theta, psi, dphi, dtheta, dpsi]

``phi, theta, psi`` are roll, pitch, yaw [rad] and ``dphi, dtheta, dpsi``
their time derivatives (Euler rates, not body rates).  Inputs are the total
thrust f [N] and the generalised torque nu = [nu_phi, nu_theta, nu_psi]
[N m] about the body axes.

Everything here is a pure function of its arguments (plain floats: a 1 kHz
real-time loop in Python cannot afford numpy's per-call overhead on
3-vectors).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

from sitl_vehicle.params import VehicleParams

State = list[float]
STATE_SIZE = 12
#: Tilt beyond which the flight counts as crashed [rad] (80 deg).
CRASH_TILT_RAD = math.radians(80.0)
#: Vertical speed at ground contact above which the landing is a crash [m/s].
CRASH_IMPACT_SPEED_M_S = 3.0


def euler_rates_to_body_rates(phi: float, theta: float, rates: Sequence[float]) -> tuple[float, float, float]:
    """Body rates omega = H(phi, theta) rho_dot (the matrix H under eq. 1)."""
    dphi, dtheta, dpsi = rates
    sphi, cphi = math.sin(phi), math.cos(phi)
    stheta, ctheta = math.sin(theta), math.cos(theta)
    return (
        dphi - stheta * dpsi,
        cphi * dtheta + ctheta * sphi * dpsi,
        -sphi * dtheta + ctheta * cphi * dpsi,
    )


def body_rates_to_euler_rates(phi: float, theta: float, omega: Sequence[float]) -> tuple[float, float, float]:
    """Euler rates rho_dot = H^-1 omega (inverse of H under eq. 1; Assumption 1)."""
    p, q, r = omega
    sphi, cphi = math.sin(phi), math.cos(phi)
    ctheta = math.cos(theta)
    ttheta = math.tan(theta)
    return (
        p + sphi * ttheta * q + cphi * ttheta * r,
        cphi * q - sphi * r,
        (sphi * q + cphi * r) / ctheta,
    )


def h_dot_times_rates(phi: float, theta: float, dphi: float, dtheta: float, dpsi: float) -> tuple[float, float, float]:
    """The product H_dot rho_dot that appears in eqs. (1) and (2)."""
    sphi, cphi = math.sin(phi), math.cos(phi)
    stheta, ctheta = math.sin(theta), math.cos(theta)
    return (
        -ctheta * dtheta * dpsi,
        -sphi * dphi * dtheta + (-stheta * sphi * dtheta + ctheta * cphi * dphi) * dpsi,
        -cphi * dphi * dtheta + (-stheta * cphi * dtheta - ctheta * sphi * dphi) * dpsi,
    )


def derivative(state: Sequence[float], thrust_n: float, torque_nm: Sequence[float], params: VehicleParams) -> State:
    """Right-hand side of eq. (1): the time derivative of the state.

    Translational part: [x'', y''] = -(f/m) G(psi) [sin(theta)cos(phi), sin(phi)],
    z'' = g - (f/m) cos(theta) cos(phi).  Rotational part, with omega = H rho_dot
    (docs/paper-notes.md P2): I omega_dot = -omega x (I omega) + nu, hence
    rho_ddot = H^-1 (omega_dot - H_dot rho_dot).
    """
    _, _, _, vx, vy, vz, phi, theta, psi, dphi, dtheta, dpsi = state
    m = params.mass_kg
    sphi, cphi = math.sin(phi), math.cos(phi)
    stheta, ctheta = math.sin(theta), math.cos(theta)
    spsi, cpsi = math.sin(psi), math.cos(psi)
    a = thrust_n / m
    # eq. (1), translational, with G(psi) = [[cos, sin], [sin, -cos]]
    s1 = stheta * cphi
    ax = -a * (cpsi * s1 + spsi * sphi)
    ay = -a * (spsi * s1 - cpsi * sphi)
    az = params.gravity_m_s2 - a * ctheta * cphi
    # eq. (1), rotational: I w' = (I w) x w + nu
    p = dphi - stheta * dpsi
    q = cphi * dtheta + ctheta * sphi * dpsi
    r = -sphi * dtheta + ctheta * cphi * dpsi
    ixx, iyy, izz = params.ixx, params.iyy, params.izz
    dp = ((iyy - izz) * q * r + torque_nm[0]) / ixx
    dq = ((izz - ixx) * p * r + torque_nm[1]) / iyy
    dr = ((ixx - iyy) * p * q + torque_nm[2]) / izz
    hd0, hd1, hd2 = h_dot_times_rates(phi, theta, dphi, dtheta, dpsi)
    w0, w1, w2 = dp - hd0, dq - hd1, dr - hd2
    ttheta = stheta / ctheta
    ddphi = w0 + sphi * ttheta * w1 + cphi * ttheta * w2
    ddtheta = cphi * w1 - sphi * w2
    ddpsi = (sphi * w1 + cphi * w2) / ctheta
    return [vx, vy, vz, ax, ay, az, dphi, dtheta, dpsi, ddphi, ddtheta, ddpsi]


def rk4_step(
    state: Sequence[float], thrust_n: float, torque_nm: Sequence[float], params: VehicleParams, dt: float
) -> State:
    """One classical Runge-Kutta 4 step of eq. (1) with inputs held over ``dt``."""
    k1 = derivative(state, thrust_n, torque_nm, params)
    s2 = [s + 0.5 * dt * k for s, k in zip(state, k1)]
    k2 = derivative(s2, thrust_n, torque_nm, params)
    s3 = [s + 0.5 * dt * k for s, k in zip(state, k2)]
    k3 = derivative(s3, thrust_n, torque_nm, params)
    s4 = [s + dt * k for s, k in zip(state, k3)]
    k4 = derivative(s4, thrust_n, torque_nm, params)
    h6 = dt / 6.0
    return [s + h6 * (a + 2.0 * b + 2.0 * c + d) for s, a, b, c, d in zip(state, k1, k2, k3, k4)]


@dataclass(frozen=True)
class ContactResult:
    """Outcome of :func:`apply_ground_contact`."""

    state: State
    on_ground: bool
    impact_speed_m_s: float


def apply_ground_contact(state: Sequence[float], thrust_n: float, params: VehicleParams) -> ContactResult:
    """Ground contact at z = 0 (NED, the floor is z >= 0).

    The vehicle cannot pass through the floor.  Touching it stops vertical
    motion; while the thrust is below the weight it rests there, level and
    still (legs on the ground), keeping only its heading.
    """
    if state[2] < 0.0:
        return ContactResult(list(state), False, 0.0)
    impact = max(state[5], 0.0)
    resting = thrust_n * math.cos(state[6]) * math.cos(state[7]) <= params.mass_kg * params.gravity_m_s2
    new = list(state)
    new[2] = 0.0
    if new[5] > 0.0:
        new[5] = 0.0
    if resting:
        new[3] = new[4] = new[5] = 0.0
        new[6] = new[7] = 0.0
        new[9] = new[10] = new[11] = 0.0
    return ContactResult(new, resting, impact)


def tilt_rad(state: Sequence[float]) -> float:
    """Angle between body z and the vertical [rad]."""
    c = math.cos(state[6]) * math.cos(state[7])
    return math.acos(max(-1.0, min(1.0, c)))


def initial_state(x: float = 0.0, y: float = 0.0, z: float = 0.0, yaw: float = 0.0) -> State:
    """A vehicle at rest at the given position and heading."""
    s = [0.0] * STATE_SIZE
    s[0], s[1], s[2], s[8] = x, y, z, yaw
    return s
