"""Full quadrotor model, eq. (1), in NED with Z-Y-X Euler angles.

State vector (12 floats, SI units, NED inertial frame, +z down)::

    [x, y, z, vx, vy, vz, phi, theta, psi, dphi, dtheta, dpsi]

``phi, theta, psi`` are roll, pitch, yaw [rad] and ``dphi, dtheta, dpsi``
their time derivatives (Euler rates, not body rates).  Inputs are the total
thrust f [N] and the generalised torque nu = [nu_phi, nu_theta, nu_psi]
[N m] about the body axes.

Everything here is a pure function of its arguments (plain floats and
tuples: a 1 kHz real-time loop in Python cannot afford numpy's per-call
overhead on 3-vectors).  The leaf functions (:data:`LEAVES`) are also what
the compiled engine :mod:`gcs.sim.fastsim` runs: one source for eq. (1),
the ground contact and the crash checks.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

from sitl_vehicle.params import VehicleParams

State = list[float]
STATE_SIZE = 12
#: Tilt beyond which the flight counts as crashed [rad] (80 deg).
CRASH_TILT_RAD = math.radians(80.0)
#: Vertical speed at ground contact above which the landing is a crash [m/s].
CRASH_IMPACT_SPEED_M_S = 3.0
#: cos(CRASH_TILT_RAD): the crash check compares cos(phi) cos(theta) with it (no acos per step).
COS_CRASH_TILT = math.cos(CRASH_TILT_RAD)
#: Crash codes of :func:`crash_check` (0: none), in the order they are checked.
CRASH_NONE, CRASH_NONFINITE, CRASH_IMPACT, CRASH_TILT = 0, 1, 2, 3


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


class RigidBody(NamedTuple):
    """The constants of eq. (1) as a plain record (what the compiled engine can take).

    Attributes
    ----------
    mass_kg : float
        m [kg].
    ixx, iyy, izz : float
        Principal moments of inertia [kg m^2] (body frame).
    gravity_m_s2 : float
        g [m/s^2] (NED: +z down).
    drag_per_s : float
        Linear air drag c [1/s] (beyond eq. 1: acceleration -c v; 0 = eq. 1).
    """

    mass_kg: float
    ixx: float
    iyy: float
    izz: float
    gravity_m_s2: float
    drag_per_s: float = 0.0


def rigid_body(params: VehicleParams) -> RigidBody:
    """The eq. (1) constants of a :class:`~sitl_vehicle.params.VehicleParams`."""
    return RigidBody(params.mass_kg, params.ixx, params.iyy, params.izz, params.gravity_m_s2, params.drag_per_s)


# --------------------------------------------------------------------------------------------------
# Leaf functions.  Plain Python on floats and tuples, and numba-compilable as they stand: the
# reference path (gcs.sim.offline, the emulated vehicle) calls them as they are, the compiled
# engine (gcs.sim.fastsim) compiles these very functions.  They must stay numba's subset of Python:
# scalars, tuples and indexing, no lists or dataclasses.
# --------------------------------------------------------------------------------------------------
def state_derivative(s, thrust_n: float, tq0: float, tq1: float, tq2: float, body: RigidBody) -> tuple:
    """Right-hand side of eq. (1) for a state ``s`` (12 floats, any indexable).

    Parameters
    ----------
    s : indexable of 12 floats
        [x, y, z, vx, vy, vz, phi, theta, psi, dphi, dtheta, dpsi] (NED [m, m/s], Z-Y-X Euler [rad, rad/s]).
    thrust_n : float
        f [N] along -body z.
    tq0, tq1, tq2 : float
        nu [N m] about the body axes.
    body : RigidBody

    Returns
    -------
    tuple of 12 floats
        ds/dt.
    """
    vx, vy, vz = s[3], s[4], s[5]
    phi, theta, psi = s[6], s[7], s[8]
    dphi, dtheta, dpsi = s[9], s[10], s[11]
    sphi, cphi = math.sin(phi), math.cos(phi)
    stheta, ctheta = math.sin(theta), math.cos(theta)
    spsi, cpsi = math.sin(psi), math.cos(psi)
    a = thrust_n / body.mass_kg
    # eq. (1), translational, with G(psi) = [[cos, sin], [sin, -cos]]
    s1 = stheta * cphi
    ax = -a * (cpsi * s1 + spsi * sphi)
    ay = -a * (spsi * s1 - cpsi * sphi)
    az = body.gravity_m_s2 - a * ctheta * cphi
    if body.drag_per_s > 0.0:  # beyond eq. (1): linear air drag (docs/paper-notes.md B6)
        ax -= body.drag_per_s * vx
        ay -= body.drag_per_s * vy
        az -= body.drag_per_s * vz
    # eq. (1), rotational: I w' = (I w) x w + nu, omega = H rho_dot
    p = dphi - stheta * dpsi
    q = cphi * dtheta + ctheta * sphi * dpsi
    r = -sphi * dtheta + ctheta * cphi * dpsi
    ixx, iyy, izz = body.ixx, body.iyy, body.izz
    dp = ((iyy - izz) * q * r + tq0) / ixx
    dq = ((izz - ixx) * p * r + tq1) / iyy
    dr = ((ixx - iyy) * p * q + tq2) / izz
    hd0, hd1, hd2 = h_dot_times_rates(phi, theta, dphi, dtheta, dpsi)
    w0, w1, w2 = dp - hd0, dq - hd1, dr - hd2
    # rho_ddot = H^-1 (omega_dot - H_dot rho_dot)
    ttheta = stheta / ctheta
    ddphi = w0 + sphi * ttheta * w1 + cphi * ttheta * w2
    ddtheta = cphi * w1 - sphi * w2
    ddpsi = (sphi * w1 + cphi * w2) / ctheta
    return (vx, vy, vz, ax, ay, az, dphi, dtheta, dpsi, ddphi, ddtheta, ddpsi)


def _shifted(s, h: float, k) -> tuple:
    """s + h k for 12-vectors (the RK4 stage states)."""
    return (
        s[0] + h * k[0], s[1] + h * k[1], s[2] + h * k[2], s[3] + h * k[3],
        s[4] + h * k[4], s[5] + h * k[5], s[6] + h * k[6], s[7] + h * k[7],
        s[8] + h * k[8], s[9] + h * k[9], s[10] + h * k[10], s[11] + h * k[11],
    )


def _rk4_combined(s, h6: float, k1, k2, k3, k4) -> tuple:
    """s + h/6 (k1 + 2 k2 + 2 k3 + k4) for 12-vectors."""
    out = (
        s[0] + h6 * (k1[0] + 2.0 * k2[0] + 2.0 * k3[0] + k4[0]),
        s[1] + h6 * (k1[1] + 2.0 * k2[1] + 2.0 * k3[1] + k4[1]),
        s[2] + h6 * (k1[2] + 2.0 * k2[2] + 2.0 * k3[2] + k4[2]),
        s[3] + h6 * (k1[3] + 2.0 * k2[3] + 2.0 * k3[3] + k4[3]),
        s[4] + h6 * (k1[4] + 2.0 * k2[4] + 2.0 * k3[4] + k4[4]),
        s[5] + h6 * (k1[5] + 2.0 * k2[5] + 2.0 * k3[5] + k4[5]),
        s[6] + h6 * (k1[6] + 2.0 * k2[6] + 2.0 * k3[6] + k4[6]),
        s[7] + h6 * (k1[7] + 2.0 * k2[7] + 2.0 * k3[7] + k4[7]),
        s[8] + h6 * (k1[8] + 2.0 * k2[8] + 2.0 * k3[8] + k4[8]),
        s[9] + h6 * (k1[9] + 2.0 * k2[9] + 2.0 * k3[9] + k4[9]),
        s[10] + h6 * (k1[10] + 2.0 * k2[10] + 2.0 * k3[10] + k4[10]),
        s[11] + h6 * (k1[11] + 2.0 * k2[11] + 2.0 * k3[11] + k4[11]),
    )
    return out


def rk4(s, thrust_n: float, tq0: float, tq1: float, tq2: float, body: RigidBody, dt: float) -> tuple:
    """One classical Runge-Kutta 4 step of eq. (1) over ``dt`` [s], inputs held; a 12-tuple."""
    k1 = state_derivative(s, thrust_n, tq0, tq1, tq2, body)
    k2 = state_derivative(_shifted(s, 0.5 * dt, k1), thrust_n, tq0, tq1, tq2, body)
    k3 = state_derivative(_shifted(s, 0.5 * dt, k2), thrust_n, tq0, tq1, tq2, body)
    k4 = state_derivative(_shifted(s, dt, k3), thrust_n, tq0, tq1, tq2, body)
    return _rk4_combined(s, dt / 6.0, k1, k2, k3, k4)


def ground_contact(s, thrust_n: float, body: RigidBody) -> tuple:
    """Ground contact at z = 0 (NED, the floor is z >= 0): (state 12-tuple, resting, impact speed [m/s]).

    The vehicle cannot pass through the floor.  Touching it stops vertical
    motion; while the thrust is below the weight it rests there, level and
    still (legs on the ground), keeping only its position and heading.
    ``resting`` is False in the air; the impact speed is the downward speed
    at contact (0 in the air).
    """
    if s[2] < 0.0:
        return (s[0], s[1], s[2], s[3], s[4], s[5], s[6], s[7], s[8], s[9], s[10], s[11]), False, 0.0
    impact = 0.0 if 0.0 > s[5] else s[5]  # max(vz, 0)
    if thrust_n * math.cos(s[6]) * math.cos(s[7]) <= body.mass_kg * body.gravity_m_s2:
        return (s[0], s[1], 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, s[8], 0.0, 0.0, 0.0), True, impact
    vz = 0.0 if s[5] > 0.0 else s[5]
    return (s[0], s[1], 0.0, s[3], s[4], vz, s[6], s[7], s[8], s[9], s[10], s[11]), False, impact


def crash_check(s, impact_m_s: float) -> int:
    """Why the state ``s`` counts as crashed: one of the ``CRASH_*`` codes (``CRASH_NONE`` if it does not).

    In this order: a non-finite state (the emulated vehicle resets it, armed or
    not), ground impact faster than :data:`CRASH_IMPACT_SPEED_M_S`, tilt past
    :data:`CRASH_TILT_RAD`.
    """
    total = 0.0
    for j in range(STATE_SIZE):
        total += s[j]
    if total - total != 0.0:  # NaN or inf somewhere
        return CRASH_NONFINITE
    if impact_m_s > CRASH_IMPACT_SPEED_M_S:
        return CRASH_IMPACT
    if math.cos(s[6]) * math.cos(s[7]) < COS_CRASH_TILT:
        return CRASH_TILT
    return CRASH_NONE


def plant_step(s, thrust_n: float, tq0: float, tq1: float, tq2: float, body: RigidBody, dt: float) -> tuple:
    """The vehicle's physics for one step: eq. (1) by RK4, ground contact, crash checks.

    Returns
    -------
    state : tuple of 12 floats
    resting : bool
        On the ground with thrust below the weight (see :func:`ground_contact`).
    impact_m_s : float
        Downward speed at ground contact [m/s] (0 in the air).
    crash : int
        A ``CRASH_*`` code (:func:`crash_check`).
    """
    state, resting, impact = ground_contact(rk4(s, thrust_n, tq0, tq1, tq2, body, dt), thrust_n, body)
    return state, resting, impact, crash_check(state, impact)


def crash_reason(crash: int, impact_m_s: float) -> str:
    """The text of a ``CRASH_*`` code ("" for ``CRASH_NONE``)."""
    if crash == CRASH_IMPACT:
        return f"ground impact at {impact_m_s:.1f} m/s"
    if crash == CRASH_NONFINITE:
        return "state is not finite"
    if crash == CRASH_TILT:
        return f"tilt past {math.degrees(CRASH_TILT_RAD):.0f} deg"
    return ""


def tilt_rad(state) -> float:
    """Angle between body z and the vertical [rad] (leaf function)."""
    c = math.cos(state[6]) * math.cos(state[7])
    c = c if c < 1.0 else 1.0  # max(-1, min(1, c))
    return math.acos(c if c > -1.0 else -1.0)


#: The leaf functions of this module, for the compiled engine (gcs.sim.fastsim compiles them).
LEAVES = (h_dot_times_rates, tilt_rad, state_derivative, _shifted, _rk4_combined, rk4, ground_contact, crash_check,
          plant_step)


# --------------------------------------------------------------------------------------------------
# List/dataclass front ends of the leaves.
# --------------------------------------------------------------------------------------------------
def derivative(state: Sequence[float], thrust_n: float, torque_nm: Sequence[float], params: VehicleParams) -> State:
    """Right-hand side of eq. (1): the time derivative of the state (see :func:`state_derivative`).

    Translational part: [x'', y''] = -(f/m) G(psi) [sin(theta)cos(phi), sin(phi)],
    z'' = g - (f/m) cos(theta) cos(phi).  Rotational part, with omega = H rho_dot:
    I omega_dot = -omega x (I omega) + nu, hence rho_ddot = H^-1 (omega_dot - H_dot rho_dot).
    """
    return list(state_derivative(state, thrust_n, torque_nm[0], torque_nm[1], torque_nm[2], rigid_body(params)))


def rk4_step(
    state: Sequence[float], thrust_n: float, torque_nm: Sequence[float], params: VehicleParams, dt: float
) -> State:
    """One classical Runge-Kutta 4 step of eq. (1) with inputs held over ``dt`` (see :func:`rk4`)."""
    return list(rk4(state, thrust_n, torque_nm[0], torque_nm[1], torque_nm[2], rigid_body(params), dt))


@dataclass(frozen=True)
class ContactResult:
    """Outcome of :func:`apply_ground_contact`."""

    state: State
    on_ground: bool
    impact_speed_m_s: float


def apply_ground_contact(state: Sequence[float], thrust_n: float, params: VehicleParams) -> ContactResult:
    """Ground contact at z = 0 (see :func:`ground_contact`)."""
    new, resting, impact = ground_contact(state, thrust_n, rigid_body(params))
    return ContactResult(list(new), resting, impact)


def initial_state(x: float = 0.0, y: float = 0.0, z: float = 0.0, yaw: float = 0.0) -> State:
    """A vehicle at rest at the given position and heading."""
    s = [0.0] * STATE_SIZE
    s[0], s[1], s[2], s[8] = x, y, z, yaw
    return s
