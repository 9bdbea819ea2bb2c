"""The prediction-based smooth-bounded backstepping law, eq. (15).

With the predicted errors (14) e_s1 = a_d1 - a_p1, e_s2 = u_a - a_p2,
e_s3 = a_d3 - a_p3, e_s4 = u_b - a_p4 (componentwise, diagonal gains)::

    u_a = a_d1' + B1 tanh(C1 e_s1)
    u1  = u_a'  + B2 tanh(C2 e_s2)
    u_b = a_d3' + B3 tanh(C3 e_s3)
    u2  = (nu_z - g)^-1 G(psi_p1) (u_b' + B4 tanh(C4 e_s4))

u_a' and u_b' come from the chain rule (docs/paper-notes.md P3, signs corrected)::

    u_a' = a_d1'' + B1 C1 (1 - tanh^2(C1 e_s1)) (a_d1' - a_p2 - K1 e_p1(t - tau))

since d/dt a_p1 = a_p2 + K1 e_p1(t - tau) by eq. (7); likewise for u_b'.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

from gcs.control.reduced_model import GRAVITY_M_S2, g_times

#: Smallest |nu_z - g| the law divides by (Assumption 5 guard) [m/s^2].
ASSUMPTION5_MARGIN_M_S2 = 0.5


@dataclass(frozen=True)
class BacksteppingGains:
    """b_1..b_8 and c_1..c_8 of eq. (15) (B_j = diag(b_2j-1, b_2j), same for C).

    Index order follows the state ordering: (z, psi | dz, dpsi | x, y | dx, dy).
    Paper defaults (Section 5.1): b_i = 2, c_i = 5.
    """

    b: tuple[float, ...] = (2.0,) * 8
    c: tuple[float, ...] = (5.0,) * 8

    def __post_init__(self) -> None:
        if len(self.b) != 8 or len(self.c) != 8:
            raise ValueError("eq. (15) needs 8 values of b and 8 of c")
        for name, values in (("b", self.b), ("c", self.c)):
            for i, v in enumerate(values, start=1):
                if not (v > 0 and math.isfinite(v)):
                    raise ValueError(f"Lemma 6 needs positive gains: {name}_{i} = {v}")

    @classmethod
    def uniform(cls, b: float = 2.0, c: float = 5.0) -> BacksteppingGains:
        """Every b_i = b and every c_i = c."""
        return cls((float(b),) * 8, (float(c),) * 8)


@dataclass(frozen=True)
class ControlOutput:
    """One evaluation of eq. (15).

    Attributes
    ----------
    u1 : tuple of float
        (nu_z [m/s^2], nu_psi [rad/s^2]).
    u2 : tuple of float
        (nu_x, nu_y) [-] (eq. 4 inputs).
    u_a, u_b : tuple of float
        The virtual inputs (desired a_2 and a_4) [m/s, rad/s].
    assumption5_violated : bool
        True when nu_z came within ASSUMPTION5_MARGIN of g and was limited.
    """

    u1: tuple[float, float]
    u2: tuple[float, float]
    u_a: tuple[float, float]
    u_b: tuple[float, float]
    u_a_dot: tuple[float, float]
    u_b_dot: tuple[float, float]
    assumption5_violated: bool


def backstepping_control(
    desired: Sequence[Sequence[float]],
    predicted_state: Sequence[float],
    rate_corrections: tuple[Sequence[float], Sequence[float]],
    gains: BacksteppingGains,
    gravity: float = GRAVITY_M_S2,
    bias: Sequence[float] | None = None,
) -> ControlOutput:
    """Evaluate the control law (15).

    Parameters
    ----------
    desired : sequence
        ``desired[k]`` = k-th derivative of [x_d, y_d, z_d, psi_d] at t + tau
        (the future desired trajectory a_d), k = 0, 1, 2.
    predicted_state : sequence of 8 floats
        a_p = (z, psi, dz, dpsi, x, y, dx, dy) predicted for t + tau.
    rate_corrections : pair of 2-vectors
        K1 e_p1(t - tau) and K3 e_p3(t - tau) from the predictor (zeros
        without one): d/dt a_p1 = a_p2 + K1 e_p1(t - tau).
    gains : BacksteppingGains
    gravity : float
    bias : sequence of 4 floats, optional
        Estimated acceleration bias (z, psi, x, y) from an extended predictor
        (beyond the paper).  On psi, x, y it is subtracted from the
        acceleration commands.  On z it is a thrust-scale error (d_z is the
        bias at hover, the true vertical acceleration is
        nu_z + d_z (g - nu_z)/g): nu_z = (w - d_z)/(1 - d_z/g) realises the
        law's w, and the thrust in the last row is scaled by (1 - d_z/g).

    Returns
    -------
    ControlOutput
    """
    d0, d1, d2 = desired[0], desired[1], desired[2]
    ap = predicted_state
    b, c = gains.b, gains.c
    (k1e_z, k1e_psi), (k3e_x, k3e_y) = rate_corrections
    # --- z, psi: a_d1 = (z_d, psi_d)
    ad1 = (d0[2], d0[3])
    ad1_dot = (d1[2], d1[3])
    ad1_ddot = (d2[2], d2[3])
    ap1_dot = (ap[2] + k1e_z, ap[3] + k1e_psi)  # eq. (7), first row
    u_a, u_a_dot, u1 = [0.0, 0.0], [0.0, 0.0], [0.0, 0.0]
    for i in range(2):
        th = math.tanh(c[i] * (ad1[i] - ap[i]))  # e_s1, eq. (14)
        u_a[i] = ad1_dot[i] + b[i] * th  # eq. (15)
        u_a_dot[i] = ad1_ddot[i] + b[i] * c[i] * (1.0 - th * th) * (ad1_dot[i] - ap1_dot[i])
        e_s2 = u_a[i] - ap[2 + i]  # eq. (14)
        u1[i] = u_a_dot[i] + b[2 + i] * math.tanh(c[2 + i] * e_s2)  # eq. (15)
        if bias is not None:
            if i == 0:
                u1[0] = (u1[0] - bias[0]) / (1.0 - bias[0] / gravity)
            else:
                u1[1] -= bias[1]
    # --- x, y: a_d3 = (x_d, y_d)
    ad3 = (d0[0], d0[1])
    ad3_dot = (d1[0], d1[1])
    ad3_ddot = (d2[0], d2[1])
    ap3_dot = (ap[6] + k3e_x, ap[7] + k3e_y)  # eq. (7), third row
    u_b, u_b_dot, v = [0.0, 0.0], [0.0, 0.0], [0.0, 0.0]
    for i in range(2):
        th = math.tanh(c[4 + i] * (ad3[i] - ap[4 + i]))  # e_s3
        u_b[i] = ad3_dot[i] + b[4 + i] * th
        u_b_dot[i] = ad3_ddot[i] + b[4 + i] * c[4 + i] * (1.0 - th * th) * (ad3_dot[i] - ap3_dot[i])
        e_s4 = u_b[i] - ap[6 + i]
        v[i] = u_b_dot[i] + b[6 + i] * math.tanh(c[6 + i] * e_s4)
        if bias is not None:
            v[i] -= bias[2 + i]
    # Assumption 5: nu_z < g
    violated = False
    nu_z = u1[0]
    if nu_z > gravity - ASSUMPTION5_MARGIN_M_S2:
        nu_z = gravity - ASSUMPTION5_MARGIN_M_S2
        u1[0] = nu_z
        violated = True
    gx, gy = g_times(ap[1], v)  # G(psi_p1)
    scale = 1.0 - bias[0] / gravity if bias is not None else 1.0
    inv = 1.0 / min((nu_z - gravity) * scale, -ASSUMPTION5_MARGIN_M_S2)
    u2 = (inv * gx, inv * gy)  # eq. (15), last row
    return ControlOutput(
        u1=(u1[0], u1[1]),
        u2=u2,
        u_a=(u_a[0], u_a[1]),
        u_b=(u_b[0], u_b[1]),
        u_a_dot=(u_a_dot[0], u_a_dot[1]),
        u_b_dot=(u_b_dot[0], u_b_dot[1]),
        assumption5_violated=violated,
    )
