"""Compiled (numba) twin of the offline closed loop, :func:`gcs.sim.offline.simulate`.

The reference scalar path (:mod:`gcs.sim.offline`, :mod:`gcs.control.controller`,
:mod:`gcs.control.predictor`, :mod:`gcs.control.backstepping`, :mod:`gcs.control.trajectory`,
:mod:`sitl_vehicle.dynamics`, :mod:`sitl_vehicle.onboard`) stays the
definition of the simulation; this module re-implements the same loop as
array code in one ``@njit(cache=True)`` kernel, operation by operation and
in the same floating-point order, so that it gives the same trajectory:

* full model (1) integrated by RK4 at ``dt``, ground contact and the crash
  checks of the reference;
* the onboard loop (2)-(3) with the setpoint differencing of
  :class:`sitl_vehicle.onboard.AttitudeReference`;
* the uplink and downlink delay queues;
* the ground controller: predictor (7) (``paper``), the open-loop FSA
  prediction (``fsa``), or the measured state (``none``, ``ideal``), the
  law (15), the command shaping with the safety limits, both yaw modes;
* mission (17) with its take-off, blends and landing;
* mass error, Gaussian measurement noise, uplink jitter;
* beyond the paper, as in the reference: the measured-delay horizon
  (``SimulationConfig.measure_delay``) and the bias-estimating predictor
  (``ControllerConfig.estimate_bias``).

Agreement
---------
The kernel evaluates every expression in the reference's order, calls the
same C math library (``sin``, ``cos``, ``tanh``, ``atan``, ...), gets every
constant that the reference computes with Python's ``**`` from Python, and
replicates numpy's pairwise summation where the reference uses ``np.sum``
(scheme ``fsa``), so it reproduces the reference bit for bit on the
development machine (x86-64, numpy 2.4, numba 0.68): every column of the
series, the metrics and the counters, for every scheme, both yaw modes, mass
error, noise, and uplink/downlink delays.  The one place where the two could
part on another platform is ``fsa``'s ``np.cos``/``np.sin``, which numpy may
evaluate with its own SIMD code instead of the C library (last-bit
differences); ``tests/test_fastsim.py`` therefore asks for 1e-9 on every
column rather than bit equality.

Noise
-----
The reference draws ``random.Random(seed).gauss`` six times per control
tick (and ``random.Random(seed + 1).uniform`` once per command for the
jitter).  Here the same Mersenne-Twister stream is produced in bulk by numpy
(``RandomState`` seeded with the *state* of ``random.Random(seed)``: both
turn two 32-bit words into a double the same way), and the kernel applies
the Box-Muller transform of :meth:`random.Random.gauss`, pairs and caching
included, so the noise sequence is identical (the jitter uses the same
bulk stream and ``random.uniform``'s formula).

Keeping in step
---------------
Any change of behaviour in the reference modules has to be mirrored in
:func:`_kernel`; ``tests/test_fastsim.py`` runs both paths on short missions
for every scheme and fails on any drift.

Compilation
-----------
The first call compiles the kernel (or loads it from numba's on-disk cache);
:func:`warm_up` does it explicitly and returns the time it took, which is
never part of ``sim_wall_s``.
"""

from __future__ import annotations

import math
import random
import time
from collections.abc import Callable
from dataclasses import MISSING, fields, is_dataclass, replace

import numpy as np
from numba import njit

from gcs.control.backstepping import ASSUMPTION5_MARGIN_M_S2
from gcs.control.predictor import MAX_MEASUREMENT_AGE_S
from gcs.control.trajectory import _SMOOTHSTEP9
from gcs.report.metrics import COLUMNS, compute_metrics
from gcs.sim.offline import CRASH_IMPACT_SPEED_M_S, CRASH_TILT_RAD, SimulationConfig, SimulationResult

#: How the ground feeds the law (15).
FED_PREDICTOR, FED_OPEN_LOOP, FED_MEASURED = 0, 1, 2
#: Why a run stopped early (0: it did not); the messages of the reference.
REASONS = {
    1: "ground impact at {impact:.1f} m/s",
    2: "state is not finite",
    3: "tilt past 80 deg",
    4: "Assumption 5 violated (nu_z >= g)",
}
_TWOPI = 2.0 * math.pi  # random.TWOPI
_RAD_TO_DEG = 180.0 / math.pi  # CPython's math.degrees factor
#: The series columns the kernel writes (checked against gcs.report.metrics.COLUMNS at run time).
KERNEL_COLUMNS = (
    "t",
    "x",
    "y",
    "z",
    "psi",
    "x_d",
    "y_d",
    "z_d",
    "psi_d",
    "x_p",
    "y_p",
    "z_p",
    "psi_p",
    "roll",
    "pitch",
    "roll_cmd",
    "pitch_cmd",
    "nu_z",
    "nu_psi",
    "tilt_deg",
)
#: Seconds the last :func:`warm_up` took (compile or cache load), None before.
JIT_SECONDS: float | None = None


# ----------------------------------------------------------------------------------------------
# mission, eq. (17) (gcs.control.trajectory.LemniscateMission.derivatives, orders 0..2)
# ----------------------------------------------------------------------------------------------
@njit(cache=True)
def _horner(coeffs: np.ndarray, s: float) -> float:
    value = 0.0
    for j in range(coeffs.shape[0] - 1, -1, -1):
        value = value * s + coeffs[j]
    return value


@njit(cache=True)
def _smoothstep(t: float, t0: float, duration: float, dpow: np.ndarray, poly: np.ndarray) -> tuple:
    """C^4 degree-9 smoothstep and its first two time derivatives (dpow[k] = duration**k)."""
    if t <= t0:
        return 0.0, 0.0, 0.0
    if t >= t0 + duration:
        return 1.0, 0.0, 0.0
    s = (t - t0) / duration
    return (
        _horner(poly[0], s) / dpow[0],
        _horner(poly[1], s) / dpow[1],
        _horner(poly[2], s) / dpow[2],
    )


@njit(cache=True)
def _desired(
    t: float,
    mis: np.ndarray,
    amp: np.ndarray,
    omg: np.ndarray,
    phase: np.ndarray,
    poly: np.ndarray,
    dpow: np.ndarray,
    out: np.ndarray,
) -> None:
    """out[k, i]: k-th derivative of [x_d, y_d, z_d, psi_d] at t, k = 0..2 (eq. 17 with blends)."""
    start, end, blend, to_start, to_s = mis[0], mis[1], mis[2], mis[3], mis[4]
    land_t0, land_s, hover_z, dz_land, fall_t0 = mis[5], mis[6], mis[7], mis[8], mis[9]
    for k in range(3):
        for i in range(4):
            out[k, i] = 0.0
    # take-off and landing (z only)
    up0, up1, up2 = _smoothstep(t, to_start, to_s, dpow[0], poly)
    dn0, dn1, dn2 = _smoothstep(t, land_t0, land_s, dpow[1], poly)
    out[0, 2] = hover_z * up0 + dz_land * dn0
    out[1, 2] = hover_z * up1 + dz_land * dn1
    out[2, 2] = hover_z * up2 + dz_land * dn2
    if start < t < end:
        tt = t - start  # eq. (17) evaluated at t - start (docs/paper-notes.md C1)
        r0, r1, r2 = _smoothstep(t, start, blend, dpow[2], poly)
        f0, f1, f2 = _smoothstep(t, fall_t0, blend, dpow[2], poly)
        e0, e1, e2 = r0 - f0, r1 - f1, r2 - f2
        for i in range(4):
            # eq. (17): A w^k sin(w t + k pi/2); z_d = -1 - sin(pi t / 10) / 2
            arg = omg[i] * tt
            l0 = amp[i, 0] * math.sin(arg + phase[0])
            l1 = amp[i, 1] * math.sin(arg + phase[1])
            l2 = amp[i, 2] * math.sin(arg + phase[2])
            if i == 2:
                l0, l1, l2 = -l0, -l1, -l2
            # Leibniz rule for envelope * eq. (17), summed as Python's sum() does
            out[0, i] = out[0, i] + (0.0 + e0 * l0)
            out[1, i] = out[1, i] + ((0.0 + e0 * l1) + e1 * l0)
            out[2, i] = out[2, i] + (((0.0 + e0 * l2) + (2.0 * e1) * l1) + e2 * l0)
    out[0, 0] += mis[10]
    out[0, 1] += mis[11]
    out[0, 3] += mis[12]


# ----------------------------------------------------------------------------------------------
# full model, eq. (1) (sitl_vehicle.dynamics)
# ----------------------------------------------------------------------------------------------
@njit(cache=True)
def _derivative(s: np.ndarray, f: float, t0: float, t1: float, t2: float, veh: np.ndarray, out: np.ndarray) -> None:
    """Right-hand side of eq. (1) into out."""
    m, ixx, iyy, izz, g = veh[0], veh[1], veh[2], veh[3], veh[4]
    phi, theta, psi = s[6], s[7], s[8]
    dphi, dtheta, dpsi = s[9], s[10], s[11]
    sphi, cphi = math.sin(phi), math.cos(phi)
    stheta, ctheta = math.sin(theta), math.cos(theta)
    spsi, cpsi = math.sin(psi), math.cos(psi)
    a = f / m
    # eq. (1), translational, with G(psi) = [[cos, sin], [sin, -cos]]
    s1 = stheta * cphi
    ax = -a * (cpsi * s1 + spsi * sphi)
    ay = -a * (spsi * s1 - cpsi * sphi)
    az = g - a * ctheta * cphi
    # eq. (1), rotational: I w' = (I w) x w + nu, omega = H rho_dot (docs/paper-notes.md P2)
    p = dphi - stheta * dpsi
    q = cphi * dtheta + ctheta * sphi * dpsi
    r = -sphi * dtheta + ctheta * cphi * dpsi
    dp = ((iyy - izz) * q * r + t0) / ixx
    dq = ((izz - ixx) * p * r + t1) / iyy
    dr = ((ixx - iyy) * p * q + t2) / izz
    # H_dot rho_dot
    hd0 = -ctheta * dtheta * dpsi
    hd1 = -sphi * dphi * dtheta + (-stheta * sphi * dtheta + ctheta * cphi * dphi) * dpsi
    hd2 = -cphi * dphi * dtheta + (-stheta * cphi * dtheta - ctheta * sphi * dphi) * dpsi
    w0, w1, w2 = dp - hd0, dq - hd1, dr - hd2
    # rho_ddot = H^-1 (omega_dot - H_dot rho_dot)
    ttheta = stheta / ctheta
    out[0] = s[3]
    out[1] = s[4]
    out[2] = s[5]
    out[3] = ax
    out[4] = ay
    out[5] = az
    out[6] = dphi
    out[7] = dtheta
    out[8] = dpsi
    out[9] = w0 + sphi * ttheta * w1 + cphi * ttheta * w2
    out[10] = cphi * w1 - sphi * w2
    out[11] = (sphi * w1 + cphi * w2) / ctheta


@njit(cache=True)
def _rk4_step(
    s: np.ndarray, f: float, t0: float, t1: float, t2: float, veh: np.ndarray, dt: float, work: np.ndarray
) -> None:
    """One classical RK4 step of eq. (1), in place (work: 5 x 12 scratch)."""
    k1, k2, k3, k4, tmp = work[0], work[1], work[2], work[3], work[4]
    _derivative(s, f, t0, t1, t2, veh, k1)
    for j in range(12):
        tmp[j] = s[j] + 0.5 * dt * k1[j]
    _derivative(tmp, f, t0, t1, t2, veh, k2)
    for j in range(12):
        tmp[j] = s[j] + 0.5 * dt * k2[j]
    _derivative(tmp, f, t0, t1, t2, veh, k3)
    for j in range(12):
        tmp[j] = s[j] + dt * k3[j]
    _derivative(tmp, f, t0, t1, t2, veh, k4)
    h6 = dt / 6.0
    for j in range(12):
        s[j] = s[j] + h6 * (k1[j] + 2.0 * k2[j] + 2.0 * k3[j] + k4[j])


@njit(cache=True)
def _tilt(s: np.ndarray) -> float:
    c = math.cos(s[6]) * math.cos(s[7])
    c = c if c < 1.0 else 1.0  # min(1.0, c)
    c = c if c > -1.0 else -1.0  # max(-1.0, c)
    return math.acos(c)


# ----------------------------------------------------------------------------------------------
# onboard loop, eqs. (2)-(3) (sitl_vehicle.onboard.onboard_control)
# ----------------------------------------------------------------------------------------------
@njit(cache=True)
def _onboard(s: np.ndarray, ref: np.ndarray, yaw_paper: bool, bel: np.ndarray, onb: np.ndarray) -> tuple:
    """Thrust f and torque nu of eq. (2) with the attitude law (3).

    ref = [angles(3), rates(3), accels(3), thrust_accel, yaw_accel, received_at].
    """
    phi, theta, psi = s[6], s[7], s[8]
    dphi, dtheta, dpsi = s[9], s[10], s[11]
    # eq. (3): nu_theta = theta_d'' + kp e + kd e'
    nu_phi = ref[6] + onb[0] * (ref[0] - phi) + onb[1] * (ref[3] - dphi)
    nu_theta = ref[7] + onb[2] * (ref[1] - theta) + onb[3] * (ref[4] - dtheta)
    if yaw_paper:
        nu_psi = ref[10]
    else:  # heading loop of the same form
        e = ref[2] - psi
        nu_psi = ref[8] + onb[4] * math.atan2(math.sin(e), math.cos(e)) + onb[5] * (ref[5] - dpsi)
    # eq. (2), thrust with tilt compensation
    m, ixx, iyy, izz, g, max_thrust = bel[0], bel[1], bel[2], bel[3], bel[4], bel[5]
    ctilt = math.cos(theta) * math.cos(phi)
    den = 0.05 if 0.05 > ctilt else ctilt  # max(ctilt, 0.05)
    thrust = m * (g - ref[9]) / den
    thrust = 0.0 if 0.0 > thrust else thrust
    thrust = max_thrust if max_thrust < thrust else thrust
    # eq. (2), torque: nu = omega x (I omega) + I H_dot rho_dot + I H nu_tilde (docs/paper-notes.md P2)
    sphi, cphi = math.sin(phi), math.cos(phi)
    stheta, ctheta = math.sin(theta), math.cos(theta)
    p = dphi - stheta * dpsi
    q = cphi * dtheta + ctheta * sphi * dpsi
    r = -sphi * dtheta + ctheta * cphi * dpsi
    hd0 = -ctheta * dtheta * dpsi
    hd1 = -sphi * dphi * dtheta + (-stheta * sphi * dtheta + ctheta * cphi * dphi) * dpsi
    hd2 = -cphi * dphi * dtheta + (-stheta * cphi * dtheta - ctheta * sphi * dphi) * dpsi
    hn0 = nu_phi - stheta * nu_psi
    hn1 = cphi * nu_theta + ctheta * sphi * nu_psi
    hn2 = -sphi * nu_theta + ctheta * cphi * nu_psi
    tau0 = (izz - iyy) * q * r + ixx * (hd0 + hn0)
    tau1 = (ixx - izz) * p * r + iyy * (hd1 + hn1)
    tau2 = (iyy - ixx) * p * q + izz * (hd2 + hn2)
    lim0, lim1, lim2 = bel[6], bel[7], bel[8]
    tau0 = tau0 if tau0 > -lim0 else -lim0
    tau0 = lim0 if lim0 < tau0 else tau0
    tau1 = tau1 if tau1 > -lim1 else -lim1
    tau1 = lim1 if lim1 < tau1 else tau1
    tau2 = tau2 if tau2 > -lim2 else -lim2
    tau2 = lim2 if lim2 < tau2 else tau2
    return thrust, tau0, tau1, tau2


# ----------------------------------------------------------------------------------------------
# ground side: predictors (7) / FSA and the law (15)
# ----------------------------------------------------------------------------------------------
@njit(cache=True)
def _block_sum(a: np.ndarray, lo: int, n: int) -> float:
    """The leaves of numpy's pairwise summation (n <= 128): 8 accumulators, then the rest."""
    if n < 8:
        res = -0.0
        for i in range(lo, lo + n):
            res += a[i]
        return res
    r0, r1, r2, r3 = a[lo], a[lo + 1], a[lo + 2], a[lo + 3]
    r4, r5, r6, r7 = a[lo + 4], a[lo + 5], a[lo + 6], a[lo + 7]
    i = 8
    stop = n - (n % 8)
    while i < stop:
        r0 += a[lo + i]
        r1 += a[lo + i + 1]
        r2 += a[lo + i + 2]
        r3 += a[lo + i + 3]
        r4 += a[lo + i + 4]
        r5 += a[lo + i + 5]
        r6 += a[lo + i + 6]
        r7 += a[lo + i + 7]
        i += 8
    res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
    while i < n:
        res += a[lo + i]
        i += 1
    return res


@njit(cache=True)
def _pairwise_sum(a: np.ndarray, lo: int, n: int) -> float:
    """numpy's float64 pairwise summation of a[lo:lo + n] (what np.sum does), bit for bit.

    numpy splits n > 128 into n2 = n/2 rounded down to a multiple of 8 and the
    rest, recursively; the recursion is unrolled onto an explicit stack here
    because numba's on-disk cache cannot hold recursive functions (numba
    issue #6061: loading them segfaults).
    """
    if n <= 128:
        return _block_sum(a, lo, n)
    seg_lo = np.empty(64, np.int64)
    seg_n = np.empty(64, np.int64)
    stage = np.empty(64, np.int64)
    vals = np.empty(64)
    sp, vp = 0, 0
    seg_lo[0], seg_n[0], stage[0] = lo, n, 0
    while sp >= 0:
        start, m = seg_lo[sp], seg_n[sp]
        if m <= 128:
            vals[vp] = _block_sum(a, start, m)
            vp += 1
            sp -= 1
            continue
        n2 = m // 2
        n2 -= n2 % 8
        if stage[sp] == 0:  # first the left half
            stage[sp] = 1
            sp += 1
            seg_lo[sp], seg_n[sp], stage[sp] = start, n2, 0
        elif stage[sp] == 1:  # then the right half
            stage[sp] = 2
            sp += 1
            seg_lo[sp], seg_n[sp], stage[sp] = start + n2, m - n2, 0
        else:  # left + right
            vp -= 2
            vals[vp] = vals[vp] + vals[vp + 1]
            vp += 1
            sp -= 1
    return vals[0]


@njit(cache=True)
def np_sum(a: np.ndarray) -> float:
    """0.0 + pairwise sum: ``np.sum`` of a 1-D float64 array (exposed for the tests)."""
    return 0.0 + _pairwise_sum(a, 0, a.shape[0])


@njit(cache=True)
def _open_loop_predict(
    t: float,
    t_m: float,
    tau: float,
    g: float,
    s: np.ndarray,
    ol_t: np.ndarray,
    ol_u: np.ndarray,
    head: int,
    tail: int,
    sc: np.ndarray,
    out: np.ndarray,
) -> int:
    """Scheme ``fsa`` (gcs.control.predictor.OpenLoopPredictor.predict): model (6) from s(t_m) to t + tau.

    Integrates over the inputs sent during [t_m - tau, t); returns the new
    head of the input record (inputs replaced before t_m - tau are dropped).
    """
    for j in range(8):
        out[j] = s[j]
    if tau <= 0.0 or tail <= head:
        return head
    t_from = t_m - tau  # inputs sent from here on act on the plant after t_m
    while tail - head > 1 and ol_t[head + 1] <= t_from:
        head += 1
    horizon = tau + (t - t_m)  # from the measurement to t + tau
    # the pieces with positive length, compacted (mask = end > start)
    h, mid, rem = sc[0], sc[1], sc[2]
    u0, u1, u2, u3 = sc[3], sc[4], sc[5], sc[6]
    tmp, tmp2 = sc[7], sc[8]
    m = 0
    for j in range(head, tail):
        start = ol_t[j] if not ol_t[j] < t_from else t_from  # np.maximum
        end = ol_t[j + 1] if j + 1 < tail else t
        if end > start:
            h[m] = end - start
            t0 = start - t_from
            mid[m] = t0 + 0.5 * h[m]
            rem[m] = horizon - mid[m]
            u0[m], u1[m], u2[m], u3[m] = ol_u[j, 0], ol_u[j, 1], ol_u[j, 2], ol_u[j, 3]
            m += 1
    if m == 0:
        return head
    # model (6), blocks 1-2: exact double integration of held inputs
    for j in range(m):
        tmp[j] = u0[j] * h[j] * rem[j]
    z = s[0] + s[2] * horizon + (0.0 + _pairwise_sum(tmp, 0, m))
    for j in range(m):
        tmp[j] = u0[j] * h[j]
    dz = s[2] + (0.0 + _pairwise_sum(tmp, 0, m))
    for j in range(m):
        tmp[j] = u1[j] * h[j] * rem[j]
    psi = s[1] + s[3] * horizon + (0.0 + _pairwise_sum(tmp, 0, m))
    for j in range(m):
        tmp[j] = u1[j] * h[j]
    dpsi = s[3] + (0.0 + _pairwise_sum(tmp, 0, m))
    # psi at each piece's mid-point (for G(psi_a) in block 4); model (6), block 4: a4' = (nu_z - g) G(psi_a) u2
    c0 = 0.0
    c1 = 0.0
    for j in range(m):
        w = u1[j] * h[j]
        psi_mid = s[1] + s[3] * mid[j] + mid[j] * c0 - c1 + 0.125 * u1[j] * h[j] * h[j]
        if j == 0:
            c0, c1 = w, w * mid[j]
        else:
            c0, c1 = c0 + w, c1 + w * mid[j]
        k = u0[j] - g
        c, sn = math.cos(psi_mid), math.sin(psi_mid)
        tmp[j] = k * (c * u2[j] + sn * u3[j])  # ax
        tmp2[j] = k * (sn * u2[j] - c * u3[j])  # ay
    for j in range(m):
        h[j], mid[j] = tmp[j] * h[j], tmp2[j] * h[j]  # ax h, ay h (mid no longer needed)
        tmp[j], tmp2[j] = h[j] * rem[j], mid[j] * rem[j]  # ax h rem, ay h rem
    out[0] = z
    out[1] = psi
    out[2] = dz
    out[3] = dpsi
    out[4] = s[4] + s[6] * horizon + (0.0 + _pairwise_sum(tmp, 0, m))
    out[5] = s[5] + s[7] * horizon + (0.0 + _pairwise_sum(tmp2, 0, m))
    out[6] = s[6] + (0.0 + _pairwise_sum(h, 0, m))
    out[7] = s[7] + (0.0 + _pairwise_sum(mid, 0, m))
    return head


@njit(cache=True)
def _backstepping(
    des: np.ndarray,
    ap: np.ndarray,
    corr: np.ndarray,
    b: np.ndarray,
    c: np.ndarray,
    g: float,
    has_bias: bool,
    bias: np.ndarray,
) -> tuple:
    """The law (15) with the predicted errors (14); returns (nu_z, nu_psi, nu_x, nu_y, assumption5_violated).

    With ``has_bias`` the estimated bias (beyond the paper, gcs.control.backstepping) is cancelled:
    on z as a thrust-scale error, on psi, x, y subtracted from the acceleration commands.
    """
    # --- z, psi: a_d1 = (z_d, psi_d); d/dt a_p1 = a_p2 + K1 e_p1(t - tau), eq. (7), first row
    u1_0 = 0.0
    u1_1 = 0.0
    for i in range(2):
        ad1, ad1_dot, ad1_ddot = des[0, 2 + i], des[1, 2 + i], des[2, 2 + i]
        ap1_dot = ap[2 + i] + corr[i]
        th = math.tanh(c[i] * (ad1 - ap[i]))  # e_s1, eq. (14)
        u_a = ad1_dot + b[i] * th  # eq. (15)
        u_a_dot = ad1_ddot + b[i] * c[i] * (1.0 - th * th) * (ad1_dot - ap1_dot)  # docs/paper-notes.md P3
        e_s2 = u_a - ap[2 + i]  # eq. (14)
        u = u_a_dot + b[2 + i] * math.tanh(c[2 + i] * e_s2)  # eq. (15)
        if i == 0:
            u1_0 = (u - bias[0]) / (1.0 - bias[0] / g) if has_bias else u
        else:
            u1_1 = u - bias[1] if has_bias else u
    # --- x, y: a_d3 = (x_d, y_d); eq. (7), third row
    v0 = 0.0
    v1 = 0.0
    for i in range(2):
        ad3, ad3_dot, ad3_ddot = des[0, i], des[1, i], des[2, i]
        ap3_dot = ap[6 + i] + corr[2 + i]
        th = math.tanh(c[4 + i] * (ad3 - ap[4 + i]))  # e_s3, eq. (14)
        u_b = ad3_dot + b[4 + i] * th  # eq. (15)
        u_b_dot = ad3_ddot + b[4 + i] * c[4 + i] * (1.0 - th * th) * (ad3_dot - ap3_dot)
        e_s4 = u_b - ap[6 + i]  # eq. (14)
        v = u_b_dot + b[6 + i] * math.tanh(c[6 + i] * e_s4)  # eq. (15)
        if has_bias:
            v -= bias[2 + i]
        if i == 0:
            v0 = v
        else:
            v1 = v
    # Assumption 5: nu_z < g
    violated = False
    nu_z = u1_0
    if nu_z > g - ASSUMPTION5_MARGIN_M_S2:
        nu_z = g - ASSUMPTION5_MARGIN_M_S2
        violated = True
    cp, sp = math.cos(ap[1]), math.sin(ap[1])  # G(psi_p1)
    gx = cp * v0 + sp * v1
    gy = sp * v0 - cp * v1
    scale = 1.0 - bias[0] / g if has_bias else 1.0
    den = (nu_z - g) * scale
    den = -ASSUMPTION5_MARGIN_M_S2 if -ASSUMPTION5_MARGIN_M_S2 < den else den  # min(den, -margin)
    inv = 1.0 / den
    return nu_z, u1_1, inv * gx, inv * gy, violated  # eq. (15), last row


@njit(cache=True)
def _kernel(
    steps: int,
    every: int,
    fed_mode: int,
    yaw_paper: bool,
    noisy: bool,
    has_bias: bool,
    sim: np.ndarray,
    ctl: np.ndarray,
    kg: np.ndarray,
    bg: np.ndarray,
    cg: np.ndarray,
    lg: np.ndarray,
    mis: np.ndarray,
    amp: np.ndarray,
    omg: np.ndarray,
    phase: np.ndarray,
    poly: np.ndarray,
    dpow: np.ndarray,
    veh: np.ndarray,
    bel: np.ndarray,
    onb: np.ndarray,
    uniforms: np.ndarray,
    jitter_u: np.ndarray,
    rows: np.ndarray,
) -> tuple:
    """The closed loop of :func:`gcs.sim.offline.simulate`; fills ``rows`` (one per control tick).

    Returns (rows written, diverged step or -1, reason code, impact speed,
    tilt-limited, thrust-limited and Assumption-5 counts).
    """
    dt, up_delay, down_delay, noise_pos, noise_vel = sim[0], sim[1], sim[2], sim[3], sim[4]
    stamp_offset, jitter, att_tc = sim[5], sim[6], sim[7]
    att_lag, lead_on = ctl[5], ctl[6] > 0.0  # predictor's attitude lag; lead in the command shaping
    tau, horizon, g_c, max_tilt, max_up = ctl[0], ctl[1], ctl[2], ctl[3], ctl[4]
    gap = onb[6]
    n_ticks = rows.shape[0]
    # vehicle: initial_state(origin x, origin y, 0, origin psi)
    x = np.zeros(12)
    x[0], x[1], x[8] = mis[10], mis[11], mis[12]
    tilt_x = _tilt(x)  # tilt of the current state (the crash check's value is reused by the next row)
    work = np.empty((5, 12))
    # link queues (FIFO: arrival times never decrease)
    dl_t = np.empty(n_ticks)
    dl_s = np.empty((n_ticks, 8))
    dl_head = 0
    dl_tail = 0
    ul_t = np.empty(n_ticks)
    ul_c = np.empty((n_ticks, 8))  # roll, pitch, yaw, 3 euler rates, thrust_accel, yaw_accel
    ul_head = 0
    ul_tail = 0
    # ground controller
    meas = np.empty(8)
    ci_s = np.empty(8)
    ci_t = 0.0
    fed = np.empty(8)
    corr = np.zeros(4)  # K1 e_p1(t - tau), K3 e_p3(t - tau)
    des = np.empty((3, 4))
    now = np.empty((3, 4))
    has_last_t = False
    last_t = 0.0
    lu0, lu1, lu2, lu3 = 0.0, 0.0, 0.0, 0.0  # last (u1, u2)
    has_angles = False
    last_roll, last_pitch = 0.0, 0.0
    has_law_angles = False
    law_roll, law_pitch = 0.0, 0.0
    tilt_count, thrust_count, a5_count = 0, 0, 0
    # predictor (7): state, injection e_p(t - tau), and its history
    ap = np.zeros(8)
    inj = np.zeros(8)
    bias = np.zeros(4)  # estimated acceleration bias (z, psi, x, y), beyond the paper
    p_att = np.zeros(2)  # predicted (roll, pitch) of the lagging vehicle, beyond the paper
    p_time = 0.0
    hist_t = np.empty(n_ticks + 1)
    hist_s = np.empty((n_ticks + 1, 8))
    h_head = 0
    h_tail = 0
    # open-loop (fsa) input record
    ol_t = np.empty(n_ticks)
    ol_u = np.empty((n_ticks, 4))
    ol_head = 0
    ol_tail = 0
    sc = np.empty((9, n_ticks if fed_mode == FED_OPEN_LOOP else 1))
    # onboard setpoint reference (AttitudeReference)
    ref = np.zeros(12)
    ref_sh = np.zeros(12)  # the shaped reference (attitude_tc_s > 0)
    sh_ang = np.zeros(2)
    ref_has = False
    ref_at = -math.inf
    # noise: random.Random.gauss (Box-Muller in pairs) over the pre-drawn uniforms
    n_uniform = 0
    gauss_next = 0.0
    has_gauss_next = False
    last_release = -math.inf
    row = 0
    diverged = -1
    reason = 0
    impact = 0.0
    for i in range(steps):
        t = i * dt
        if i % every == 0:
            # measured_reduced_state: (z, psi, dz, dpsi, x, y, dx, dy)
            meas[0], meas[1], meas[2], meas[3] = x[2], x[8], x[5], x[11]
            meas[4], meas[5], meas[6], meas[7] = x[0], x[1], x[3], x[4]
            if noisy:
                for q in range(6):
                    if has_gauss_next:
                        z = gauss_next
                        has_gauss_next = False
                    else:
                        x2pi = uniforms[n_uniform] * _TWOPI
                        g2rad = math.sqrt(-2.0 * math.log(1.0 - uniforms[n_uniform + 1]))
                        n_uniform += 2
                        z = math.cos(x2pi) * g2rad
                        gauss_next = math.sin(x2pi) * g2rad
                        has_gauss_next = True
                    j = (0, 4, 5, 2, 6, 7)[q]
                    sigma = noise_pos if q < 3 else noise_vel
                    meas[j] += 0.0 + z * sigma
            # downlink
            dl_t[dl_tail] = t + down_delay
            for j in range(8):
                dl_s[dl_tail, j] = meas[j]
            dl_tail += 1
            latest = -1
            while dl_head < dl_tail and dl_t[dl_head] <= t + 1e-9:
                latest = dl_head
                dl_head += 1
            if latest >= 0:
                ci_t = dl_t[latest]
                for j in range(8):
                    ci_s[j] = dl_s[latest, j]
            elif i == 0:
                ci_t = t
                for j in range(8):
                    ci_s[j] = meas[j]
            t_m = ci_t - stamp_offset  # 0 with measure_delay: stamped by arrival
            # ---- GroundController.update(t, ci_s, measured_time=t_m)
            if not has_last_t:  # reset: seed the prediction with the measurement
                p_time = t
                for j in range(8):
                    ap[j] = ci_s[j]
                    inj[j] = 0.0
                    hist_s[0, j] = ci_s[j]
                for j in range(4):
                    bias[j] = 0.0
                p_att[0], p_att[1] = 0.0, 0.0
                has_law_angles = False
                hist_t[0] = t
                h_head = 0
                h_tail = 1
                last_t = t
                has_last_t = True
                lu0, lu1, lu2, lu3 = 0.0, 0.0, 0.0, 0.0
                has_angles = False
            dtc = t - last_t
            dtc = 0.0 if 0.0 > dtc else dtc
            if fed_mode == FED_PREDICTOR:
                if dtc > 0.0:
                    # eq. (7): advance a_p by dtc with (u1, u2) and e_p(t - tau) held (exact double integrators)
                    half_dt2 = 0.5 * dtc * dtc
                    # eq. (7), blocks 1-2: a_p1' = a_p2 + K1 e_p1(t-tau), a_p2' = u1 + K2 e_p2(t-tau)
                    # (+ the bias: on z a thrust-scale error, d_z at hover, scaling with g - nu_z)
                    thrust_scale = 1.0 - bias[0] / g_c
                    acc_z = lu0 + kg[2] * inj[2] + bias[0] * (g_c - lu0) / g_c
                    acc_psi = lu1 + kg[3] * inj[3] + bias[1]
                    pu2, pu3 = lu2, lu3
                    if att_lag > 0.0:  # the autopilot's first-order attitude lag (beyond the paper)
                        pu2 = math.tan(p_att[1])  # inputs_from_attitude(lagged roll, pitch)
                        pu3 = math.tan(p_att[0]) / math.cos(p_att[1])
                        roll_c = math.atan(lu3 / math.sqrt(1.0 + lu2 * lu2))  # eq. (4) of the command
                        pitch_c = math.atan(lu2)
                        decay = math.exp(-dtc / att_lag)
                        p_att[0] = roll_c + (p_att[0] - roll_c) * decay
                        p_att[1] = pitch_c + (p_att[1] - pitch_c) * decay
                    # eq. (7), block 4: a_p4' = (nu_z - g) G(psi_p1) u2 + K4 e_p4(t-tau) (thrust scaled as on z)
                    cpsi, spsi = math.cos(ap[1]), math.sin(ap[1])
                    gx = cpsi * pu2 + spsi * pu3
                    gy = spsi * pu2 - cpsi * pu3
                    kz = (g_c + (lu0 - g_c) * thrust_scale) - g_c
                    acc_x = kz * gx + kg[6] * inj[6] + bias[2]
                    acc_y = kz * gy + kg[7] * inj[7] + bias[3]
                    if has_bias:  # d_hat' = l e_p(t - tau)
                        bias[0] = bias[0] + lg[0] * inj[2] * dtc
                        bias[1] = bias[1] + lg[1] * inj[3] * dtc
                        bias[2] = bias[2] + lg[2] * inj[6] * dtc
                        bias[3] = bias[3] + lg[3] * inj[7] * dtc
                    n0 = ap[0] + (ap[2] + kg[0] * inj[0]) * dtc + acc_z * half_dt2
                    n1 = ap[1] + (ap[3] + kg[1] * inj[1]) * dtc + acc_psi * half_dt2
                    n2 = ap[2] + acc_z * dtc
                    n3 = ap[3] + acc_psi * dtc
                    n4 = ap[4] + (ap[6] + kg[4] * inj[4]) * dtc + acc_x * half_dt2
                    n5 = ap[5] + (ap[7] + kg[5] * inj[5]) * dtc + acc_y * half_dt2
                    n6 = ap[6] + acc_x * dtc
                    n7 = ap[7] + acc_y * dtc
                    ap[0], ap[1], ap[2], ap[3], ap[4], ap[5], ap[6], ap[7] = n0, n1, n2, n3, n4, n5, n6, n7
                    p_time += dtc
                    hist_t[h_tail] = p_time
                    for j in range(8):
                        hist_s[h_tail, j] = ap[j]
                    h_tail += 1
                    keep_from = p_time - tau - 1.0  # a second of slack for late measurements
                    while h_tail - h_head > 2 and hist_t[h_head + 1] < keep_from:
                        h_head += 1
                # e_p(t_m - tau) = s(t_m) - a_p(t_m - tau), the prediction made for the measurement's time
                tq = t_m - tau
                if tq <= hist_t[h_head]:
                    for j in range(8):
                        inj[j] = ci_s[j] - hist_s[h_head, j]
                elif tq >= hist_t[h_tail - 1]:
                    for j in range(8):
                        inj[j] = ci_s[j] - hist_s[h_tail - 1, j]
                else:
                    lo, hi = h_head, h_tail  # bisect_right
                    while lo < hi:
                        mid = (lo + hi) // 2
                        if tq < hist_t[mid]:
                            hi = mid
                        else:
                            lo = mid + 1
                    t0, t1 = hist_t[lo - 1], hist_t[lo]
                    w = (tq - t0) / (t1 - t0) if t1 > t0 else 1.0
                    for j in range(8):
                        a0 = hist_s[lo - 1, j]
                        inj[j] = ci_s[j] - (a0 + w * (hist_s[lo, j] - a0))
                for j in range(8):
                    fed[j] = ap[j]
                corr[0], corr[1] = kg[0] * inj[0], kg[1] * inj[1]
                corr[2], corr[3] = kg[4] * inj[4], kg[5] * inj[5]
            elif fed_mode == FED_OPEN_LOOP:
                ol_head = _open_loop_predict(t, t_m, tau, g_c, ci_s, ol_t, ol_u, ol_head, ol_tail, sc, fed)
            else:
                for j in range(8):
                    fed[j] = ci_s[j]
            _desired(t + horizon, mis, amp, omg, phase, poly, dpow, des)  # a_d(t) = s_d(t + tau)
            nu_z, nu_psi, nu_x, nu_y, violated = _backstepping(des, fed, corr, bg, cg, g_c, has_bias, bias)  # eq. (15)
            if violated:
                a5_count += 1
            # ---- command shaping (GroundController._shape): explicit limits, docs/paper-notes.md C6
            nu_z_cmd = nu_z
            thrust_limited = False
            if nu_z_cmd < -max_up:
                nu_z_cmd = -max_up
                thrust_limited = True
            cap = g_c - ASSUMPTION5_MARGIN_M_S2
            nu_z_cmd = cap if cap < nu_z_cmd else nu_z_cmd
            # eq. (4): theta_d = atan(nu_x), phi_d = atan(nu_y / sqrt(1 + nu_x^2))
            roll = math.atan(nu_y / math.sqrt(1.0 + nu_x * nu_x))
            pitch = math.atan(nu_x)
            if lead_on:  # lead: the vehicle's first-order lag T turns theta_d + T theta_d' back into theta_d
                if has_law_angles and dtc > 0.0:
                    lead_roll = ctl[6] * (roll - law_roll) / dtc
                    lead_pitch = ctl[6] * (pitch - law_pitch) / dtc
                else:
                    lead_roll = 0.0
                    lead_pitch = 0.0
                has_law_angles = True
                law_roll, law_pitch = roll, pitch
                roll, pitch = roll + lead_roll, pitch + lead_pitch
            if abs(roll) > max_tilt or abs(pitch) > max_tilt:
                roll = roll if roll < max_tilt else max_tilt
                roll = roll if roll > -max_tilt else -max_tilt
                pitch = pitch if pitch < max_tilt else max_tilt
                pitch = pitch if pitch > -max_tilt else -max_tilt
                tilt_count += 1
            if thrust_limited:
                thrust_count += 1
            if has_angles and dtc > 0.0:
                roll_rate = (roll - last_roll) / dtc
                pitch_rate = (pitch - last_pitch) / dtc
            else:
                roll_rate = 0.0
                pitch_rate = 0.0
            has_angles = True
            last_roll, last_pitch = roll, pitch
            if yaw_paper:
                yaw, yaw_rate, yaw_accel = fed[1], fed[3], nu_psi
            else:
                yaw, yaw_rate, yaw_accel = des[0, 3], des[1, 3], 0.0
            u2x = math.tan(pitch)  # inverse of eq. (4)
            u2y = math.tan(roll) / math.cos(pitch)
            if fed_mode == FED_OPEN_LOOP:  # OpenLoopPredictor.record
                ol_t[ol_tail] = t
                ol_u[ol_tail, 0], ol_u[ol_tail, 1], ol_u[ol_tail, 2], ol_u[ol_tail, 3] = nu_z_cmd, nu_psi, u2x, u2y
                ol_tail += 1
                drop_from = t - tau - MAX_MEASUREMENT_AGE_S
                while ol_tail - ol_head > 1 and ol_t[ol_head + 1] <= drop_from:
                    ol_head += 1
            lu0, lu1, lu2, lu3 = nu_z_cmd, nu_psi, u2x, u2y
            last_t = t
            # uplink: the command reaches the vehicle up_delay later
            release = t + up_delay
            if jitter > 0:  # up_delay + U(-jitter, jitter), at least 0, FIFO kept
                jd = up_delay + (-jitter + (jitter - -jitter) * jitter_u[row])
                jd = 0.0 if 0.0 > jd else jd
                release = t + jd
                release = last_release if last_release > release else release
            last_release = release
            ul_t[ul_tail] = release
            ul_c[ul_tail, 0], ul_c[ul_tail, 1], ul_c[ul_tail, 2] = roll, pitch, yaw
            ul_c[ul_tail, 3], ul_c[ul_tail, 4], ul_c[ul_tail, 5] = roll_rate, pitch_rate, yaw_rate
            ul_c[ul_tail, 6], ul_c[ul_tail, 7] = nu_z_cmd, yaw_accel
            ul_tail += 1
            _desired(t, mis, amp, omg, phase, poly, dpow, now)
            r = rows[row]
            r[0], r[1], r[2], r[3], r[4] = t, x[0], x[1], x[2], x[8]
            r[5], r[6], r[7], r[8] = now[0, 0], now[0, 1], now[0, 2], now[0, 3]
            r[9], r[10], r[11], r[12] = fed[4], fed[5], fed[0], fed[1]
            r[13], r[14], r[15], r[16] = x[6], x[7], roll, pitch
            r[17], r[18], r[19] = nu_z_cmd, nu_psi, tilt_x * _RAD_TO_DEG
            row += 1
        # the vehicle takes the setpoints that have arrived (AttitudeReference.receive)
        while ul_head < ul_tail and ul_t[ul_head] <= t + 1e-9:
            c = ul_c[ul_head]
            ul_head += 1
            dtr = t - ref_at
            fresh = ref_has and 1e-5 < dtr <= gap
            for j in range(3):
                if fresh:
                    acc = (c[3 + j] - ref[3 + j]) / dtr
                elif ref_has and dtr <= 1e-5:
                    acc = ref[6 + j]  # a second setpoint in the same instant keeps the accelerations
                else:
                    acc = 0.0
                ref[6 + j] = acc
                ref[j] = c[j]
                ref[3 + j] = c[3 + j]
            ref[9], ref[10] = c[6], c[7]
            ref_at = t
            ref_has = True
        if ref_has:
            if att_tc > 0.0:
                # FirstOrderShaping (beyond the paper): roll/pitch targets through a first-order lag T,
                # whose rate and acceleration become the eq. (3) feed-forward
                decay = math.exp(-dt / att_tc)
                for j in range(2):
                    sh_ang[j] = ref[j] + (sh_ang[j] - ref[j]) * decay
                    ref_sh[j] = sh_ang[j]
                    ref_sh[3 + j] = (ref[j] - sh_ang[j]) / att_tc
                    ref_sh[6 + j] = (ref[3 + j] - ref_sh[3 + j]) / att_tc
                for j in (2, 5, 8, 9, 10, 11):
                    ref_sh[j] = ref[j]
                thrust, tq0, tq1, tq2 = _onboard(x, ref_sh, yaw_paper, bel, onb)  # eqs. (2)-(3)
            else:
                thrust, tq0, tq1, tq2 = _onboard(x, ref, yaw_paper, bel, onb)  # eqs. (2)-(3)
        else:
            thrust, tq0, tq1, tq2 = 0.0, 0.0, 0.0, 0.0  # armed, idle, waiting for setpoints
        _rk4_step(x, thrust, tq0, tq1, tq2, veh, dt, work)  # eq. (1)
        # ground contact at z = 0
        impact = 0.0
        if not x[2] < 0.0:
            impact = 0.0 if 0.0 > x[5] else x[5]
            resting = thrust * math.cos(x[6]) * math.cos(x[7]) <= veh[0] * veh[4]
            x[2] = 0.0
            if x[5] > 0.0:
                x[5] = 0.0
            if resting:
                x[3], x[4], x[5], x[6], x[7], x[9], x[10], x[11] = 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
        finite = True
        for j in range(12):
            if not math.isfinite(x[j]):
                finite = False
        if impact > CRASH_IMPACT_SPEED_M_S:
            reason = 1
        elif not finite:
            reason = 2
        else:
            tilt_x = _tilt(x)
            if tilt_x > CRASH_TILT_RAD:
                reason = 3
            elif a5_count > 0:
                reason = 4
        if reason != 0:
            diverged = i
            break
    return row, diverged, reason, impact, tilt_count, thrust_count, a5_count


# ----------------------------------------------------------------------------------------------
# Python side
# ----------------------------------------------------------------------------------------------
def _poly_table() -> np.ndarray:
    """Coefficients of the smoothstep and its first two derivatives, as gcs.control.trajectory builds them."""
    table = np.zeros((3, len(_SMOOTHSTEP9)))
    c = list(_SMOOTHSTEP9)
    for k in range(3):
        table[k, : len(c)] = c
        c = [i * c[i] for i in range(1, len(c))] or [0.0]
    return table


_POLY = _poly_table()


def uniform_stream(seed: int, count: int) -> np.ndarray:
    """The first ``count`` values of ``random.Random(seed).random()``, generated in bulk.

    numpy's legacy Mersenne Twister, given the state of ``random.Random(seed)``,
    yields the same doubles (both use genrand_res53).
    """
    version, internal, _ = random.Random(seed).getstate()
    rs = np.random.RandomState()
    rs.set_state(("MT19937", np.array(internal[:624], dtype=np.uint32), internal[624], 0, 0.0))
    return rs.random_sample(count)


#: The settings the kernel models, per configuration class (anything else must keep its default).
MODELLED_FIELDS = {
    "SimulationConfig": {
        "controller",
        "mission",
        "duration_s",
        "dt",
        "control_rate_hz",
        "uplink_delay_s",
        "downlink_delay_s",
        "mass_error",
        "noise_pos_m",
        "noise_vel_m_s",
        "jitter_s",
        "measure_delay",
        "attitude_tc_s",
        "seed",
        "vehicle",
        "onboard",
    },
    "ControllerConfig": {
        "scheme",
        "tau",
        "predictor_gains",
        "gains",
        "yaw_mode",
        "limits",
        "gravity",
        "estimate_bias",
        "bias_gains",
        "attitude_lag_s",
    },
    "SafetyLimits": {"max_tilt_rad", "max_up_accel_m_s2"},
    "BacksteppingGains": {"b", "c"},
    "LemniscateMission": {
        "start_s",
        "end_s",
        "blend_s",
        "takeoff_start_s",
        "takeoff_s",
        "landing_delay_s",
        "landing_s",
        "hover_z_m",
        "landing_z_m",
        "origin",
    },
    "VehicleParams": {"mass_kg", "ixx", "iyy", "izz", "gravity_m_s2", "max_thrust_n", "max_torque_nm"},
    "OnboardGains": {"kp_roll", "kd_roll", "kp_pitch", "kd_pitch", "kp_yaw", "kd_yaw", "derivative_gap_s"},
}


def check_modelled(config: SimulationConfig) -> None:
    """Refuse a configuration that sets something the kernel does not model.

    A setting added to the reference path later is accepted at its default
    value (``tests/test_fastsim.py`` checks that the defaults still agree),
    refused otherwise, so the fast path never silently differs.

    Raises
    ------
    NotImplementedError
    """
    todo = [config]
    while todo:
        obj = todo.pop()
        known = MODELLED_FIELDS[type(obj).__name__]
        for f in fields(obj):
            value = getattr(obj, f.name)
            if is_dataclass(value):
                todo.append(value)
            if f.name in known:
                continue
            if f.default is not MISSING:
                default = f.default
            elif f.default_factory is not MISSING:
                default = f.default_factory()
            else:
                default = object()
            if value != default:
                raise NotImplementedError(
                    f"gcs.sim.fastsim does not model {type(obj).__name__}.{f.name} = {value!r}; "
                    "use the reference path (gcs.sim.offline.simulate)"
                )


def pack(config: SimulationConfig) -> dict:
    """The kernel's arguments for one configuration (everything Python computes with ``**`` included).

    Also draws the random streams (noise, uplink jitter) and returns the
    controller configuration in force (``measure_delay`` changes its tau).
    """
    check_modelled(config)
    ctrl0 = config.controller
    ctrl = ctrl0
    lag = getattr(ctrl0, "attitude_lag_s", 0.0)
    if config.measure_delay and ctrl0.scheme in ("paper", "fsa"):
        # GroundController.set_horizon(up + down): the round trip TIMESYNC measures
        ctrl = replace(ctrl0, tau=config.plant_delay_s + config.downlink_delay_s)
    mission = config.mission
    dt = config.dt
    steps = int(round(config.duration_s / dt))
    every = max(1, int(round(1.0 / (config.control_rate_hz * dt))))
    n_ticks = (steps + every - 1) // every
    if ctrl0.uses_predictor:  # the predictor exists or not from construction on
        fed_mode = FED_PREDICTOR
    elif ctrl0.scheme == "fsa":
        fed_mode = FED_OPEN_LOOP
    else:
        fed_mode = FED_MEASURED
    noisy = config.noise_pos_m > 0 or config.noise_vel_m_s > 0
    # set_horizon re-derives default bias gains for the new horizon (as GroundController does)
    bias_gains = ctrl.resolved_bias_gains
    has_bias = fed_mode == FED_PREDICTOR and ctrl.estimate_bias and bias_gains is not None
    plant = config.vehicle.with_mass_error(config.mass_error)
    bel = config.vehicle
    onb = config.onboard
    omegas = (math.pi / 5.0, 2.0 * math.pi / 5.0, math.pi / 10.0, math.pi / 20.0)  # eq. (17)
    amp = np.array([[0.5 * w**k for k in range(3)] for w in omegas])
    durations = (mission.takeoff_s, mission.landing_s, mission.blend_s)
    return {
        "steps": steps,
        "every": every,
        "fed_mode": fed_mode,
        "yaw_paper": ctrl.yaw_mode == "paper",
        "noisy": bool(noisy),
        "has_bias": bool(has_bias),
        "sim": np.array(
            [
                dt,
                config.plant_delay_s,
                config.downlink_delay_s,
                config.noise_pos_m,
                config.noise_vel_m_s,
                0.0 if config.measure_delay else config.downlink_delay_s,
                config.jitter_s,
                getattr(config, "attitude_tc_s", 0.0),
            ],
            float,
        ),
        "ctl": np.array(
            [
                ctrl.tau,
                ctrl.horizon,
                ctrl.gravity,
                ctrl.limits.max_tilt_rad,
                ctrl.limits.max_up_accel_m_s2,
                lag if fed_mode == FED_PREDICTOR else 0.0,  # the predictor's lag model
                lag if lag > 0.0 and ctrl.uses_predictor else 0.0,  # the lead in the command shaping
            ],
            float,
        ),
        "kg": np.array(ctrl.resolved_predictor_gains, float),
        "bg": np.array(ctrl.gains.b, float),
        "cg": np.array(ctrl.gains.c, float),
        "lg": np.array(bias_gains if has_bias else (0.0,) * 4, float),
        "mis": np.array(
            [
                mission.start_s,
                mission.end_s,
                mission.blend_s,
                mission.takeoff_start_s,
                mission.takeoff_s,
                mission.end_s + mission.landing_delay_s,
                mission.landing_s,
                mission.hover_z_m,
                mission.landing_z_m - mission.hover_z_m,
                mission.end_s - mission.blend_s,
                *mission.origin,
            ],
            float,
        ),
        "amp": amp,
        "omg": np.array(omegas),
        "phase": np.array([k * math.pi / 2 for k in range(3)]),
        "poly": _POLY,
        "dpow": np.array([[d**k for k in range(3)] for d in durations]),
        "veh": np.array([plant.mass_kg, plant.ixx, plant.iyy, plant.izz, plant.gravity_m_s2], float),
        "bel": np.array(
            [bel.mass_kg, bel.ixx, bel.iyy, bel.izz, bel.gravity_m_s2, bel.max_thrust_n, *bel.max_torque_nm], float
        ),
        "onb": np.array(
            [onb.kp_roll, onb.kd_roll, onb.kp_pitch, onb.kd_pitch, onb.kp_yaw, onb.kd_yaw, onb.derivative_gap_s],
            float,
        ),
        "n_ticks": n_ticks,
        "controller": ctrl,
        # at most 6 normals per tick, 2 uniforms per pair of normals (random.Random(seed).gauss)
        "uniforms": uniform_stream(config.seed, 6 * n_ticks) if noisy else np.zeros(0),
        # one random.Random(seed + 1).uniform per command
        "jitter_u": uniform_stream(config.seed + 1, n_ticks) if config.jitter_s > 0 else np.zeros(0),
    }


def _call_kernel(args: dict, rows: np.ndarray) -> tuple:
    return _kernel(
        args["steps"],
        args["every"],
        args["fed_mode"],
        args["yaw_paper"],
        args["noisy"],
        args["has_bias"],
        args["sim"],
        args["ctl"],
        args["kg"],
        args["bg"],
        args["cg"],
        args["lg"],
        args["mis"],
        args["amp"],
        args["omg"],
        args["phase"],
        args["poly"],
        args["dpow"],
        args["veh"],
        args["bel"],
        args["onb"],
        args["uniforms"],
        args["jitter_u"],
        rows,
    )


def warm_up() -> float:
    """Compile the kernel (or load it from numba's cache) for every scheme; return the seconds it took.

    Calling it again costs nothing.  The result is also kept in :data:`JIT_SECONDS`.
    """
    global JIT_SECONDS
    if JIT_SECONDS is not None:
        return 0.0
    from gcs.control.controller import ControllerConfig

    t0 = time.perf_counter()
    config = SimulationConfig(
        controller=ControllerConfig(scheme="fsa"), duration_s=0.002, noise_pos_m=1e-3, jitter_s=1e-3
    )
    args = pack(config)
    _call_kernel(args, np.empty((args["n_ticks"], len(COLUMNS))))
    np_sum(np.zeros(3))
    JIT_SECONDS = time.perf_counter() - t0
    return JIT_SECONDS


def simulate(config: SimulationConfig, progress: Callable[[float], None] | None = None) -> SimulationResult:
    """Run one closed-loop simulation on the compiled path; same result as :func:`gcs.sim.offline.simulate`.

    Parameters
    ----------
    config : SimulationConfig
    progress : callable, optional
        Called with 0.0 before and 1.0 after the run (the compiled loop does
        not call back into Python).

    Returns
    -------
    SimulationResult
        ``sim_wall_s`` covers packing, noise generation and the compiled loop,
        not the JIT compilation (see :func:`warm_up`).
    """
    if tuple(COLUMNS) != KERNEL_COLUMNS:
        raise RuntimeError("gcs.report.metrics.COLUMNS changed: update the rows written by gcs.sim.fastsim._kernel")
    warm_up()
    if progress is not None:
        progress(0.0)
    wall0 = time.perf_counter()
    args = pack(config)
    rows = np.empty((args["n_ticks"], len(COLUMNS)))
    n_rows, diverged, reason, impact, tilt_count, thrust_count, a5_count = _call_kernel(args, rows)
    sim_wall = time.perf_counter() - wall0
    if progress is not None:
        progress(1.0)
    series = rows[:n_rows]
    diverged_at = None if diverged < 0 else diverged * config.dt
    failure = REASONS[reason].format(impact=impact) if reason else None
    counters = {
        "late_commands": 0,
        "crash": int(reason != 0),
        "tilt_limited": int(tilt_count),
        "thrust_limited": int(thrust_count),
        "assumption5_violations": int(a5_count),
    }
    metrics = compute_metrics(series, COLUMNS, args["controller"].horizon, diverged_at, failure)
    return SimulationResult(config, series, metrics, sim_wall, counters)
