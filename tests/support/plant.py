"""The exact reduced plant of eq. (5)/(6), written again independently of ``gcs`` for the tests to check it.

State order (z, psi, dz, dpsi, x, y, dx, dy), NED; u1 = (nu_z, nu_psi), u2 = the horizontal inputs of eq. (4).
"""

from __future__ import annotations

import math

import numpy as np

G = 9.81


def reduced_rhs(s: np.ndarray, u1, u2) -> np.ndarray:  # noqa: ANN001 - (2,) sequences
    """Eq. (5)/(6): the time derivative of the reduced state."""
    c, sn = math.cos(s[1]), math.sin(s[1])
    k = u1[0] - G
    return np.array([s[2], s[3], u1[0], u1[1], s[6], s[7], k * (c * u2[0] + sn * u2[1]), k * (sn * u2[0] - c * u2[1])])


def rk4(s: np.ndarray, u1, u2, dt: float) -> np.ndarray:  # noqa: ANN001
    """One classical RK4 step of :func:`reduced_rhs` with the inputs held."""
    k1 = reduced_rhs(s, u1, u2)
    k2 = reduced_rhs(s + 0.5 * dt * k1, u1, u2)
    k3 = reduced_rhs(s + 0.5 * dt * k2, u1, u2)
    k4 = reduced_rhs(s + dt * k3, u1, u2)
    return s + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
