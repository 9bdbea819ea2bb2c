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

Beyond the paper (docs/noise.md): the time derivative of the law's outputs, (nu_z', u2'), by the
same chain rule one order further (:func:`law_derivative`), with eq. (7)'s own state derivatives
a_p2' = nu_z + K2 e_p2(t - tau), a_p4' = (nu_z - g) G(psi_p1) u2 + K4 e_p4(t - tau) and the
injection held (e_p(t - tau) is piecewise constant between measurements).  The ground turns it
into the body-rate feed-forward through eq. (4) instead of differencing noisy commands.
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
    u2_dot : tuple of float
        d/dt u2 [1/s] along eq. (7) (:func:`law_derivative`; zeros unless asked for).
    nu_z_dot : float
        d/dt nu_z [m/s^3] (likewise).
    """

    u1: tuple[float, float]
    u2: tuple[float, float]
    u_a: tuple[float, float]
    u_b: tuple[float, float]
    u_a_dot: tuple[float, float]
    u_b_dot: tuple[float, float]
    assumption5_violated: bool
    u2_dot: tuple[float, float] = (0.0, 0.0)
    nu_z_dot: float = 0.0


def smooth_backstepping(d0, d1, d2, ap, k1e_z: float, k1e_psi: float, k3e_x: float, k3e_y: float,
                        b, c, gravity: float, has_bias: bool, bias) -> tuple:
    """The law (15) on plain numbers (leaf function: plain Python, numba-compilable).

    Parameters
    ----------
    d0, d1, d2 : indexable of 4 floats
        [x_d, y_d, z_d, psi_d] at t + tau and its first two time derivatives [m, rad, per s^k].
    ap : indexable of 8 floats
        a_p = (z, psi, dz, dpsi, x, y, dx, dy) predicted for t + tau (NED).
    k1e_z, k1e_psi, k3e_x, k3e_y : float
        K1 e_p1(t - tau) and K3 e_p3(t - tau) (the eq. (7) rate corrections; 0 without a predictor).
    b, c : indexable of 8 floats
        b_i, c_i of eq. (15).
    gravity : float
        g [m/s^2].
    has_bias : bool
        Cancel the estimated acceleration bias ``bias`` (z, psi, x, y) (beyond the paper).
    bias : indexable of 4 floats

    Returns
    -------
    tuple
        (nu_z, nu_psi, nu_x, nu_y, u_a_z, u_a_psi, u_b_x, u_b_y, u_a_dot_z, u_a_dot_psi,
        u_b_dot_x, u_b_dot_y, assumption5_violated).
    """
    # --- z, psi: a_d1 = (z_d, psi_d); d/dt a_p1 = a_p2 + K1 e_p1(t - tau), eq. (7), first row
    th = math.tanh(c[0] * (d0[2] - ap[0]))  # e_s1, eq. (14)
    u_a0 = d1[2] + b[0] * th  # eq. (15)
    u_a_dot0 = d2[2] + b[0] * c[0] * (1.0 - th * th) * (d1[2] - (ap[2] + k1e_z))
    nu_z = u_a_dot0 + b[2] * math.tanh(c[2] * (u_a0 - ap[2]))  # e_s2 = u_a - a_p2, eq. (14); eq. (15)
    th = math.tanh(c[1] * (d0[3] - ap[1]))
    u_a1 = d1[3] + b[1] * th
    u_a_dot1 = d2[3] + b[1] * c[1] * (1.0 - th * th) * (d1[3] - (ap[3] + k1e_psi))
    nu_psi = u_a_dot1 + b[3] * math.tanh(c[3] * (u_a1 - ap[3]))
    if has_bias:
        nu_z = (nu_z - bias[0]) / (1.0 - bias[0] / gravity)
        nu_psi = nu_psi - bias[1]
    # --- x, y: a_d3 = (x_d, y_d); eq. (7), third row
    th = math.tanh(c[4] * (d0[0] - ap[4]))  # e_s3
    u_b0 = d1[0] + b[4] * th
    u_b_dot0 = d2[0] + b[4] * c[4] * (1.0 - th * th) * (d1[0] - (ap[6] + k3e_x))
    v0 = u_b_dot0 + b[6] * math.tanh(c[6] * (u_b0 - ap[6]))  # e_s4 = u_b - a_p4
    th = math.tanh(c[5] * (d0[1] - ap[5]))
    u_b1 = d1[1] + b[5] * th
    u_b_dot1 = d2[1] + b[5] * c[5] * (1.0 - th * th) * (d1[1] - (ap[7] + k3e_y))
    v1 = u_b_dot1 + b[7] * math.tanh(c[7] * (u_b1 - ap[7]))
    if has_bias:
        v0 = v0 - bias[2]
        v1 = v1 - bias[3]
    # Assumption 5: nu_z < g
    violated = False
    if nu_z > gravity - ASSUMPTION5_MARGIN_M_S2:
        nu_z = gravity - ASSUMPTION5_MARGIN_M_S2
        violated = True
    gx, gy = g_times(ap[1], (v0, v1))  # G(psi_p1)
    scale = 1.0 - bias[0] / gravity if has_bias else 1.0
    den = (nu_z - gravity) * scale
    inv = 1.0 / (-ASSUMPTION5_MARGIN_M_S2 if -ASSUMPTION5_MARGIN_M_S2 < den else den)  # min(den, -margin)
    return (nu_z, nu_psi, inv * gx, inv * gy, u_a0, u_a1, u_b0, u_b1, u_a_dot0, u_a_dot1, u_b_dot0, u_b_dot1,
            violated)  # eq. (15), last row: u2 = (nu_z - g)^-1 G(psi_p1) v


def law_derivative(d0, d1, d2, d3, ap, k1e_z: float, k1e_psi: float, k3e_x: float, k3e_y: float,
                   k2e_z: float, k4e_x: float, k4e_y: float, b, c, gravity: float, has_bias: bool, bias,
                   bias_dot, drag_per_s: float, has_accel: bool = False, accel_x: float = 0.0,
                   accel_y: float = 0.0) -> tuple:
    """d/dt of the law (15)'s nu_z and u2 along eq. (7), injection held (leaf function: numba-compilable).

    The chain rule through eq. (15), one order beyond u_a', u_b' (per channel, th = tanh(c e),
    s = 1 - th^2; the primes on a_d are its time derivatives)::

        e_s1' = a_d1' - a_p2 - K1 e_p1        e_s1'' = a_d1'' - a_p2'        a_p2' = w + K2 e_p2
        u_a'' = a_d1^(3) + B1 C1 (s1 e_s1'' - 2 C1 th1 s1 e_s1'^2)
        w'    = u_a'' + B2 C2 s2 (u_a' - a_p2')      (w: nu_z of eq. 15 before the bias transform)

    and likewise u_b'', v' for (x, y) with a_p4' = v + K4 e_p4 (v = u_b' + B4 tanh(C4 e_s4), the
    horizontal acceleration eq. (15) asks for, which eq. (7) integrates).  Then, from the last row
    of eq. (15), u2 = (nu_z - g)^-1 G(psi_p1) (v - d) with psi_p1' = a_p2(psi) + K1 e_p1(psi)::

        u2' = -(nu_z - g)^-2 nu_z' G v + (nu_z - g)^-1 (dG/dpsi psi_p1' v + G v')

    At a limit (Assumption 5's margin on nu_z or on nu_z - g) the limited quantity's derivative is 0.

    Parameters
    ----------
    d0, d1, d2, d3 : indexable of 4 floats
        [x_d, y_d, z_d, psi_d] at t + tau and its first three time derivatives [m, rad, per s^k].
    ap : indexable of 8 floats
        a_p (z, psi, dz, dpsi, x, y, dx, dy) predicted for t + tau.
    k1e_z, k1e_psi, k3e_x, k3e_y : float
        K1 e_p1(t - tau), K3 e_p3(t - tau) (as in :func:`smooth_backstepping`).
    k2e_z, k4e_x, k4e_y : float
        K2 e_p2(t - tau) on z and K4 e_p4(t - tau) on (x, y), the correction terms of a_p2', a_p4'.
    b, c : indexable of 8 floats
    gravity : float
    has_bias, bias :
        As in :func:`smooth_backstepping`: the offsets the law cancels (the estimated bias, and with the
        drag model of docs/paper-notes.md B6 the drag at a_p, bias - c v_p).
    bias_dot : indexable of 4 floats
        d/dt of the estimated bias (l e_p(t - tau) of the bias state; zeros for a constant bias).
    drag_per_s : float
        c of the drag model (0: none); the offsets' derivative is then bias_dot - c a_p' on the
        velocity rows, with a_p' = w + K2 e_p2 on z and v + K4 e_p4 on (x, y).
    has_accel, accel_x, accel_y :
        The predictor's own a_p4' [m/s^2] where it is not v + K4 e_p4: with a modelled attitude lag it is
        the acceleration of the predicted attitude (:meth:`gcs.control.predictor.StatePredictor.
        lagged_horizontal_accel`); without it the lead's rate missed a fifth of the law's (docs/robust.md).

    Returns
    -------
    tuple
        (nu_z' [m/s^3], u2x', u2y' [1/s], psi_p1' [rad/s]).
    """
    # --- z: u_a, u_a', w as in smooth_backstepping, then one order more
    th1 = math.tanh(c[0] * (d0[2] - ap[0]))
    s1 = 1.0 - th1 * th1
    de1 = d1[2] - (ap[2] + k1e_z)  # e_s1'
    u_a = d1[2] + b[0] * th1
    u_a_dot = d2[2] + b[0] * c[0] * s1 * de1
    th2 = math.tanh(c[2] * (u_a - ap[2]))
    w = u_a_dot + b[2] * th2
    dz_dot = w + k2e_z  # a_p2' by eq. (7)
    u_a_ddot = d3[2] + b[0] * c[0] * (s1 * (d2[2] - dz_dot) - 2.0 * c[0] * th1 * s1 * de1 * de1)
    w_dot = u_a_ddot + b[2] * c[2] * (1.0 - th2 * th2) * (u_a_dot - dz_dot)
    scale = 1.0 - bias[0] / gravity if has_bias else 1.0
    nu_z = (w - bias[0]) / scale if has_bias else w
    nu_z_dot = w_dot / scale
    if has_bias:  # the offsets move too: the bias state's rate and the drag on the moving a_p (B6)
        off_dot = bias_dot[0] - drag_per_s * dz_dot
        nu_z_dot = (w_dot - off_dot) / scale + (w - bias[0]) * off_dot / (gravity * scale * scale)
    else:
        off_dot = 0.0
    if nu_z > gravity - ASSUMPTION5_MARGIN_M_S2:  # limited: constant
        nu_z = gravity - ASSUMPTION5_MARGIN_M_S2
        nu_z_dot = 0.0
    # --- x, y: the same one order further, eq. (7) third and fourth rows
    v0, v0_dot = _horizontal_derivative(d0[0], d1[0], d2[0], d3[0], ap[4], ap[6], k3e_x, k4e_x, b[4], c[4], b[6],
                                        c[6], has_accel, accel_x)
    v1, v1_dot = _horizontal_derivative(d0[1], d1[1], d2[1], d3[1], ap[5], ap[7], k3e_y, k4e_y, b[5], c[5], b[7],
                                        c[7], has_accel, accel_y)
    if has_bias:
        acc_x = accel_x if has_accel else v0 + k4e_x  # a_p4' (v + K4 e_p4 before the offset, eq. 7)
        acc_y = accel_y if has_accel else v1 + k4e_y
        v0_dot = v0_dot - (bias_dot[2] - drag_per_s * acc_x)
        v1_dot = v1_dot - (bias_dot[3] - drag_per_s * acc_y)
        v0 = v0 - bias[2]
        v1 = v1 - bias[3]
    # --- u2 = (nu_z - g)^-1 G(psi_p1) v, eq. (15) last row
    psi = ap[1]
    psi_dot = ap[3] + k1e_psi
    cs, sn = math.cos(psi), math.sin(psi)
    gx, gy = cs * v0 + sn * v1, sn * v0 - cs * v1  # G(psi) v
    dgx = (-sn * v0 + cs * v1) * psi_dot + cs * v0_dot + sn * v1_dot  # d/dt (G(psi) v)
    dgy = (cs * v0 + sn * v1) * psi_dot + sn * v0_dot - cs * v1_dot
    den = (nu_z - gravity) * scale
    den_dot = nu_z_dot * scale - (nu_z - gravity) * off_dot / gravity
    if den > -ASSUMPTION5_MARGIN_M_S2:  # limited to -margin: constant
        den = -ASSUMPTION5_MARGIN_M_S2
        den_dot = 0.0
    inv = 1.0 / den
    return nu_z_dot, inv * (dgx - inv * den_dot * gx), inv * (dgy - inv * den_dot * gy), psi_dot


def _horizontal_derivative(xd0: float, xd1: float, xd2: float, xd3: float, pos: float, vel: float, k3e: float,
                           k4e: float, b3: float, c3: float, b4: float, c4: float, has_accel: bool,
                           accel: float) -> tuple:
    """(v, v') of one horizontal axis of eq. (15): v = u_b' + B4 tanh(C4 e_s4) and its derivative (leaf).

    a_p4' is v + K4 e_p4 (eq. 7), or ``accel`` when ``has_accel`` (the predictor's own, :func:`law_derivative`).
    """
    th3 = math.tanh(c3 * (xd0 - pos))
    s3 = 1.0 - th3 * th3
    de3 = xd1 - (vel + k3e)  # e_s3'
    u_b = xd1 + b3 * th3
    u_b_dot = xd2 + b3 * c3 * s3 * de3
    th4 = math.tanh(c4 * (u_b - vel))
    v = u_b_dot + b4 * th4
    vel_dot = accel if has_accel else v + k4e  # a_p4' by eq. (7): the law's acceleration plus the correction
    u_b_ddot = xd3 + b3 * c3 * (s3 * (xd2 - vel_dot) - 2.0 * c3 * th3 * s3 * de3 * de3)
    return v, u_b_ddot + b4 * c4 * (1.0 - th4 * th4) * (u_b_dot - vel_dot)


#: The leaf functions of this module, for the compiled engine (gcs.sim.fastsim compiles them).
LEAVES = (smooth_backstepping, law_derivative, _horizontal_derivative)


def backstepping_control(
    desired: Sequence[Sequence[float]],
    predicted_state: Sequence[float],
    rate_corrections: tuple[Sequence[float], Sequence[float]],
    gains: BacksteppingGains,
    gravity: float = GRAVITY_M_S2,
    bias: Sequence[float] | None = None,
    accel_corrections: Sequence[float] | None = None,
    bias_dot: Sequence[float] | None = None,
    drag_per_s: float = 0.0,
    predicted_accel: Sequence[float] | None = None,
) -> ControlOutput:
    """Evaluate the control law (15) (:func:`smooth_backstepping` with dataclasses).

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
    accel_corrections : 3 floats, optional
        K2 e_p2(t - tau) on z and K4 e_p4(t - tau) on (x, y) (zeros without a predictor).  When
        ``desired`` holds a third derivative (four rows), ``u2_dot`` and ``nu_z_dot`` are
        :func:`law_derivative`'s; otherwise zeros.
    bias_dot : sequence of 4 floats, optional
        d/dt of the estimated bias (for ``u2_dot``; zeros: constant).
    drag_per_s : float
        c of the drag model whose drag at a_p is in ``bias`` (docs/paper-notes.md B6; for ``u2_dot``).
    predicted_accel : 2 floats, optional
        The predictor's a_p4' [m/s^2] where it is not the law's (a modelled attitude lag; for ``u2_dot``).

    Returns
    -------
    ControlOutput
    """
    (k1e_z, k1e_psi), (k3e_x, k3e_y) = rate_corrections
    out = smooth_backstepping(desired[0], desired[1], desired[2], predicted_state, k1e_z, k1e_psi, k3e_x, k3e_y,
                              gains.b, gains.c, gravity, bias is not None, _NO_BIAS if bias is None else bias)
    if len(desired) > 3:
        acc = (0.0, 0.0, 0.0) if accel_corrections is None else accel_corrections
        dot = law_derivative(desired[0], desired[1], desired[2], desired[3], predicted_state, k1e_z, k1e_psi,
                             k3e_x, k3e_y, acc[0], acc[1], acc[2], gains.b, gains.c, gravity, bias is not None,
                             _NO_BIAS if bias is None else bias, _NO_BIAS if bias_dot is None else bias_dot,
                             drag_per_s, predicted_accel is not None,
                             *((0.0, 0.0) if predicted_accel is None else predicted_accel))
    else:
        dot = (0.0, 0.0, 0.0, 0.0)
    return ControlOutput(
        u1=(out[0], out[1]),
        u2=(out[2], out[3]),
        u_a=(out[4], out[5]),
        u_b=(out[6], out[7]),
        u_a_dot=(out[8], out[9]),
        u_b_dot=(out[10], out[11]),
        assumption5_violated=out[12],
        u2_dot=(dot[1], dot[2]),
        nu_z_dot=dot[0],
    )


_NO_BIAS = (0.0, 0.0, 0.0, 0.0)
