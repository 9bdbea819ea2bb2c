"""The reduced and time-advanced quadrotor models, eqs. (4)-(6).

State ordering used throughout the ground station (paper order, docs/paper-notes.md P9)::

    index  0    1    2     3      4    5    6     7
    name   z    psi  dz    dpsi   x    y    dx    dy
    block  a1=[z, psi] a2=[dz, dpsi] a3=[x, y]  a4=[dx, dy]

so that prediction error component i is the paper's e_q(i+1).  Units: m,
rad, m/s, rad/s in the NED frame (+z down).  Inputs: u1 = [nu_z, nu_psi]
[m/s^2, rad/s^2] and u2 = [nu_x, nu_y] [dimensionless, eq. 4].
"""

from __future__ import annotations

import math
from collections.abc import Sequence

GRAVITY_M_S2 = 9.81
REDUCED_STATE_NAMES = ("z", "psi", "dz", "dpsi", "x", "y", "dx", "dy")


def g_matrix(psi: float) -> tuple[tuple[float, float], tuple[float, float]]:
    """G(psi) of eq. (1): [[cos, sin], [sin, -cos]] (a reflection, G G = I; docs/paper-notes.md P8)."""
    c, s = math.cos(psi), math.sin(psi)
    return ((c, s), (s, -c))


def g_times(psi: float, v: Sequence[float]) -> tuple[float, float]:
    """G(psi) v for a 2-vector v."""
    c, s = math.cos(psi), math.sin(psi)
    return (c * v[0] + s * v[1], s * v[0] - c * v[1])


def horizontal_accel(
    nu_z: float, psi: float, u2: Sequence[float], gravity: float = GRAVITY_M_S2
) -> tuple[float, float]:
    """[x'', y''] = (nu_z - g) G(psi) u2, eqs. (5)-(6)."""
    gx, gy = g_times(psi, u2)
    k = nu_z - gravity
    return (k * gx, k * gy)


def reduced_derivative(
    state: Sequence[float], u1: Sequence[float], u2: Sequence[float], gravity: float = GRAVITY_M_S2
) -> list[float]:
    """Right-hand side of the reduced model (5), equivalently the time-advanced model (6)."""
    ax, ay = horizontal_accel(u1[0], state[1], u2, gravity)
    return [state[2], state[3], u1[0], u1[1], state[6], state[7], ax, ay]


def attitude_from_inputs(nu_x: float, nu_y: float) -> tuple[float, float]:
    """Eq. (4): theta_d = atan(nu_x), phi_d = atan(nu_y / sqrt(1 + nu_x^2)).

    Returns
    -------
    (roll_d, pitch_d) : tuple of float
        phi_d, theta_d [rad].
    """
    return math.atan(nu_y / math.sqrt(1.0 + nu_x * nu_x)), math.atan(nu_x)


def inputs_from_attitude(roll: float, pitch: float) -> tuple[float, float]:
    """Inverse of eq. (4): nu_x = tan(theta), nu_y = tan(phi) / cos(theta)."""
    return math.tan(pitch), math.tan(roll) / math.cos(pitch)


#: The leaf functions of this module (plain Python, numba-compilable; gcs.sim.fastsim compiles them).
LEAVES = (g_times, horizontal_accel, attitude_from_inputs, inputs_from_attitude)
