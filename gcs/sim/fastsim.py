"""Compiled (numba) engine of the offline closed loop, :func:`gcs.sim.offline.simulate`.

One source
----------
The equations are not written here.  The engine compiles the very leaf
functions the reference path runs as Python (plain functions on floats and
tuples, listed in each module's ``LEAVES``):

* eq. (1), RK4, ground contact and crash checks: :func:`sitl_vehicle.dynamics.plant_step`;
* eqs. (2)-(3), the onboard command filter and the attitude-response shaping:
  :func:`sitl_vehicle.onboard.attitude_law`, :func:`sitl_vehicle.onboard.command_filter_step`,
  :func:`sitl_vehicle.onboard.first_order_lag`;
* the predictor (7): :func:`gcs.control.predictor.predictor_step`;
* the law (15) and its derivative: :func:`gcs.control.backstepping.smooth_backstepping`,
  :func:`gcs.control.backstepping.law_derivative`;
* command shaping with eq. (4), its analytic rates and the safety limits:
  :func:`gcs.control.controller.shape_command`;
* mission (17): :func:`gcs.control.trajectory.lemniscate_setpoint`;
* the time-series row (columns: :data:`gcs.report.metrics.COLUMNS`): :func:`gcs.sim.offline.series_row`.

The setpoint differencing rule is :func:`sitl_vehicle.onboard.differencing_interval`
(the kernel takes the subset of :class:`sitl_vehicle.onboard.AttitudeReference`
the offline loop uses: rates always given, no sender stamps).

What stays here is the loop's bookkeeping, on arrays: the link queues, the
predictor's history (looked up by :func:`gcs.control.predictor.history_position`),
Python's Gaussian noise, and the
open-loop (``fsa``) prediction, which the reference
evaluates with numpy (:class:`gcs.control.predictor.OpenLoopPredictor`) and
this module as a loop with numpy's pairwise summation, bit for bit.

Agreement
---------
Same functions, same floating-point operations: the engine reproduces the
reference bit for bit on the development machine (x86-64, numpy 2.4, numba
0.68), every column of the series, the metrics and the counters, over the
whole mission (``tests/test_fastsim.py``).  The one place where the two
could part on another platform is ``fsa``'s ``np.cos``/``np.sin``, which
numpy may evaluate with its own SIMD code (last-bit differences); the tests
therefore ask for 1e-9 on every column rather than bit equality.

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

Arguments
---------
The kernel takes named records (``typing.NamedTuple``, which numba compiles
as typed tuples): :class:`RunPlan`, :class:`LinkPlan`, :class:`GroundPlan`,
:class:`gcs.control.trajectory.MissionTimes`, :class:`sitl_vehicle.dynamics.RigidBody`,
:class:`sitl_vehicle.onboard.OnboardBody`, :class:`sitl_vehicle.onboard.AttitudeGains`,
plus the random streams and the output array.

Compilation
-----------
The first call compiles the kernel (or loads it from numba's on-disk cache);
:func:`warm_up` does it explicitly and returns the time it took, which is
never part of ``sim_wall_s``.  numba's cache checks only the file of the
cached function, not the modules of the leaves it inlined; this module
therefore keeps a digest of those modules next to the cache and drops the
cached kernel when it changes (:func:`_drop_stale_cache`).
"""

from __future__ import annotations

import hashlib
import math
import random
import sys
import time
from collections.abc import Callable
from dataclasses import MISSING, fields, is_dataclass, replace
from pathlib import Path
from typing import NamedTuple

import numpy as np
from numba import njit
from numba.extending import register_jitable

from gcs.control import backstepping, controller, predictor, reduced_model, trajectory
from gcs.control.backstepping import law_derivative, smooth_backstepping
from gcs.control.controller import RATE_BLEND_HZ, attitude_rates_from_inputs, blend_rates, shape_command
from gcs.control.predictor import (
    MAX_MEASUREMENT_AGE_S,
    history_position,
    innovation_filter_step,
    predicted_horizontal_accel,
    predictor_step,
)
from gcs.control.reduced_model import inputs_from_attitude
from gcs.control.trajectory import MissionTimes, lemniscate_setpoint
from gcs.report.metrics import COLUMNS
from gcs.sim import offline
from gcs.sim.offline import SimulationConfig, SimulationResult, measured_reduced_state, series_row
from sitl_vehicle import dynamics, onboard
from sitl_vehicle.dynamics import CRASH_NONE, RigidBody, crash_reason, plant_step, rigid_body
from sitl_vehicle.onboard import (
    AttitudeGains,
    OnboardBody,
    attitude_gains,
    attitude_law,
    command_filter_step,
    differencing_interval,
    first_order_lag,
    onboard_body,
)

#: The modules whose leaf functions the kernel compiles.
LEAF_MODULES = (reduced_model, trajectory, predictor, backstepping, controller, dynamics, onboard, offline)
for _module in LEAF_MODULES:
    for _leaf in _module.LEAVES:
        register_jitable(_leaf)

#: How the ground feeds the law (15).
FED_PREDICTOR, FED_OPEN_LOOP, FED_MEASURED = 0, 1, 2
#: The kernel's reason code for a stop by the ground (after the dynamics.CRASH_* codes 1-3).
STOP_ASSUMPTION5 = 4
_TWOPI = 2.0 * math.pi  # random.TWOPI
#: Seconds the last :func:`warm_up` took (compile or cache load), None before.
JIT_SECONDS: float | None = None


class RunPlan(NamedTuple):
    """Shape of one run: steps, ground-loop decimation and the switches that pick code paths."""

    steps: int  # integration steps of dt
    every: int  # steps per control tick
    fed_mode: int  # FED_PREDICTOR, FED_OPEN_LOOP or FED_MEASURED
    yaw_paper: bool  # nu_psi travels as a yaw acceleration (yaw_mode "paper")
    noisy: bool  # Gaussian measurement noise on
    has_bias: bool  # the bias-estimating predictor (beyond the paper)
    ref_filter: bool  # eq. (3)'s references from the onboard command filter (OnboardGains.reference != difference)
    ref_rate_input: bool  # the filter takes the received rates as its rate input (reference "filter")


class LinkPlan(NamedTuple):
    """The plant side of the loop: step, link delays, noise, jitter, attitude response."""

    dt: float  # integration step [s]
    up_delay_s: float  # true uplink delay [s]
    down_delay_s: float  # downlink delay [s]
    noise_pos_m: float  # sigma of the position noise [m]
    noise_vel_m_s: float  # sigma of the velocity noise [m/s]
    stamp_offset_s: float  # measured_time = arrival - stamp_offset [s]
    jitter_s: float  # uplink jitter half-width [s]
    attitude_tc_s: float  # first-order attitude response T ahead of eq. (3) [s] (0: none)
    derivative_gap_s: float  # AttitudeReference.gap_s [s]
    reference_omega_rad_s: float  # the onboard command filter's natural frequency [rad/s]


class GroundPlan(NamedTuple):
    """The ground controller's settings in force (after ``measure_delay``)."""

    tau: float  # horizon of the predictor [s]
    horizon: float  # look-ahead of the mission, ControllerConfig.horizon [s]
    gravity: float  # g of the ground [m/s^2]
    max_tilt_rad: float
    max_up_accel_m_s2: float
    predictor_lag_s: float  # attitude lag modelled by the predictor [s] (0: none)
    lead_s: float  # lead in the command shaping [s] (0: none)
    k: tuple  # predictor gains k_1..k_8 [1/s]
    b: tuple  # b_1..b_8 of eq. (15)
    c: tuple  # c_1..c_8 of eq. (15)
    bias_gains: tuple  # l for (z, psi, x, y) (zeros without bias estimation)
    filter_hz: float  # cut-off of the injection's low-pass [Hz] (0: the paper's predictor)
    blends_rates: bool  # the rate feed-forward is blend_rates' (ControllerConfig.blends_rates)


# ----------------------------------------------------------------------------------------------
# scheme fsa: numpy's pairwise summation, bit for bit (the reference sums with np.sum)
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
def _add_python_noise(meas: np.ndarray, sigma_pos: float, sigma_vel: float, uniforms: np.ndarray, n_uniform: int,
                      gauss_next: float, has_gauss_next: bool) -> tuple:
    """What ``offline._ReferenceLoop.measure`` adds: random.Random.gauss (Box-Muller in pairs) on the uniforms.

    Positions (z, x, y) get sigma_pos [m], velocities (dz, dx, dy) sigma_vel [m/s], in that order.
    Returns the stream's new (position, cached second normal, whether it is cached).
    """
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
        sigma = sigma_pos if q < 3 else sigma_vel
        meas[j] += 0.0 + z * sigma  # rng.gauss(0.0, sigma) = 0.0 + z sigma
    return n_uniform, gauss_next, has_gauss_next


@njit(cache=True)
def _downlink(t: float, delay_s: float, meas: np.ndarray, dl_t: np.ndarray, dl_s: np.ndarray, head: int, tail: int,
              received: np.ndarray, received_t: float, first: bool) -> tuple:
    """Queue this tick's measurement (arriving delay_s later) and take the latest that has arrived by t.

    ``received`` (8) and ``received_t`` keep the measurement in use: the latest arrival, on the first
    tick the measurement itself.  Returns (head, tail, received_t).
    """
    dl_t[tail] = t + delay_s
    for j in range(8):
        dl_s[tail, j] = meas[j]
    tail += 1
    latest = -1
    while head < tail and dl_t[head] <= t + 1e-9:
        latest = head
        head += 1
    if latest >= 0:
        received_t = dl_t[latest]
        for j in range(8):
            received[j] = dl_s[latest, j]
    elif first:
        received_t = t
        for j in range(8):
            received[j] = meas[j]
    return head, tail, received_t


@njit(cache=True)
def _deliver(t: float, ul_t: np.ndarray, ul_c: np.ndarray, head: int, tail: int, ref: np.ndarray, ref_has: bool,
             ref_at: float, gap_s: float) -> tuple:
    """The vehicle takes the setpoints that have arrived by t (AttitudeReference.receive, rates given, unstamped).

    ``ul_c`` rows: roll, pitch, yaw, 3 Euler rates, thrust_accel, yaw_accel; ``ref``: angles,
    rates, accels (3 each), thrust_accel, yaw_accel.  Returns (head, ref_has, ref_at).
    """
    while head < tail and ul_t[head] <= t + 1e-9:
        c = ul_c[head]
        head += 1
        dt, fresh, same_instant = differencing_interval(ref_has, t - ref_at, False, 0.0, gap_s)
        for j in range(3):
            if fresh:
                acc = (c[3 + j] - ref[3 + j]) / dt
            elif same_instant:
                acc = ref[6 + j]  # a second setpoint in the same instant keeps the accelerations
            else:
                acc = 0.0
            ref[6 + j] = acc
            ref[j] = c[j]
            ref[3 + j] = c[3 + j]
        ref[9], ref[10] = c[6], c[7]
        ref_at = t
        ref_has = True
    return head, ref_has, ref_at


@njit(cache=True)
def _remember(t: float, ap: tuple, hist_t: np.ndarray, hist_s: np.ndarray, head: int, tail: int,
              keep_from: float) -> tuple:
    """Append the prediction a_p(t) to the history, forgetting what is older than keep_from; (head, tail)."""
    hist_t[tail] = t
    for j in range(8):
        hist_s[tail, j] = ap[j]
    tail += 1
    while tail - head > 2 and hist_t[head + 1] < keep_from:  # StatePredictor keeps a second of slack
        head += 1
    return head, tail


@njit(cache=True)
def _prediction_error(s: np.ndarray, t_query: float, hist_t: np.ndarray, hist_s: np.ndarray, head: int, tail: int,
                      out: np.ndarray) -> None:
    """out = s - a_p(t_query), the prediction interpolated in the history (StatePredictor.prediction_at)."""
    jh, w, exact = history_position(hist_t, head, tail, t_query)
    if exact:
        for j in range(8):
            out[j] = s[j] - hist_s[jh, j]
    else:
        for j in range(8):
            a0 = hist_s[jh - 1, j]
            out[j] = s[j] - (a0 + w * (hist_s[jh, j] - a0))


@njit(cache=True)
def _kernel(run: RunPlan, link: LinkPlan, ground: GroundPlan, mission: MissionTimes, plant: RigidBody,
            believed: OnboardBody, gains: AttitudeGains, uniforms: np.ndarray, jitter_u: np.ndarray,
            rows: np.ndarray) -> tuple:
    """The closed loop of :func:`gcs.sim.offline.simulate`; fills ``rows`` (one per control tick).

    Returns (rows written, diverged step or -1, reason code, impact speed [m/s],
    tilt-limited, thrust-limited and Assumption-5 counts).
    """
    dt = link.dt
    tau, g_c = ground.tau, ground.gravity
    fed_mode = run.fed_mode
    n_ticks = rows.shape[0]
    # vehicle: initial_state(origin x, origin y, 0, origin psi)
    x = (mission.origin_x_m, mission.origin_y_m, 0.0, 0.0, 0.0, 0.0,
         0.0, 0.0, mission.origin_psi_rad, 0.0, 0.0, 0.0)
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
    des = np.empty((4, 4))
    now = np.empty((1, 4))
    has_last_t = False
    last_t = 0.0
    lu0, lu1, lu2, lu3 = 0.0, 0.0, 0.0, 0.0  # last (u1, u2)
    has_angles = False
    last_roll, last_pitch = 0.0, 0.0
    rem_roll, rem_pitch = 0.0, 0.0  # blend_rates' low-passed remainder
    tilt_count, thrust_count, a5_count = 0, 0, 0
    # predictor (7): state, injection e_p(t - tau), and its history
    ap = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    inj = np.zeros(8)
    filtered = ground.filter_hz > 0.0
    raw = np.zeros(8)  # with the low-pass: the unfiltered e_p(t_m - tau) ...
    inj_rate = np.zeros(8)  # ... and the filter's rate state
    bias = (0.0, 0.0, 0.0, 0.0)  # estimated acceleration bias (z, psi, x, y), beyond the paper
    p_att = (0.0, 0.0)  # predicted (roll, pitch) of the lagging vehicle, beyond the paper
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
    # onboard setpoint reference (AttitudeReference): angles, rates, accels, thrust_accel, yaw_accel
    ref = np.zeros(11)
    sh_roll, sh_pitch = 0.0, 0.0  # FirstOrderShaping's state
    # the onboard command filter (AttitudeReference.advance): per axis theta_f, theta_f', theta_r
    f_x = np.zeros(3)
    f_v = np.zeros(3)
    f_u = np.zeros(3)
    f_acc = np.zeros(3)
    w_in = np.zeros(3)
    f_init = False
    f_at = 0.0
    f_key = np.zeros(3)
    ref_has = False
    ref_at = -math.inf
    gap = link.derivative_gap_s
    # noise: random.Random.gauss (Box-Muller in pairs) over the pre-drawn uniforms
    n_uniform = 0
    gauss_next = 0.0
    has_gauss_next = False
    last_release = -math.inf
    row = 0
    diverged = -1
    reason = 0
    impact = 0.0
    for i in range(run.steps):
        t = i * dt
        if i % run.every == 0:
            measured = measured_reduced_state(x)  # (z, psi, dz, dpsi, x, y, dx, dy)
            for j in range(8):
                meas[j] = measured[j]
            if run.noisy:
                n_uniform, gauss_next, has_gauss_next = _add_python_noise(
                    meas, link.noise_pos_m, link.noise_vel_m_s, uniforms, n_uniform, gauss_next, has_gauss_next)
            dl_head, dl_tail, ci_t = _downlink(t, link.down_delay_s, meas, dl_t, dl_s, dl_head, dl_tail, ci_s, ci_t,
                                               i == 0)
            t_m = ci_t - link.stamp_offset_s  # 0 with measure_delay: stamped by arrival
            # ---- GroundController.update(t, ci_s, measured_time=t_m)
            if not has_last_t:  # reset: seed the prediction with the measurement
                p_time = t
                ap = (ci_s[0], ci_s[1], ci_s[2], ci_s[3], ci_s[4], ci_s[5], ci_s[6], ci_s[7])
                for j in range(8):
                    inj[j] = 0.0
                    raw[j] = 0.0
                    inj_rate[j] = 0.0
                    hist_s[0, j] = ci_s[j]
                bias = (0.0, 0.0, 0.0, 0.0)
                p_att = (0.0, 0.0)
                has_angles = False
                rem_roll, rem_pitch = 0.0, 0.0
                hist_t[0] = t
                h_head = 0
                h_tail = 1
                last_t = t
                has_last_t = True
                lu0, lu1, lu2, lu3 = 0.0, 0.0, 0.0, 0.0
            dtc = t - last_t
            dtc = 0.0 if 0.0 > dtc else dtc
            k1e_z, k1e_psi, k3e_x, k3e_y = 0.0, 0.0, 0.0, 0.0
            k2e_z, k4e_x, k4e_y = 0.0, 0.0, 0.0
            if fed_mode == FED_PREDICTOR:
                if dtc > 0.0:
                    ap, bias, p_att = predictor_step(  # eq. (7)
                        ap, inj, bias, lu0, lu1, lu2, lu3, p_att[0], p_att[1], ground.k, ground.predictor_lag_s,
                        g_c, dtc, run.has_bias, ground.bias_gains)
                    if filtered:  # the injection's low-pass (beyond the paper), toward the raw error held
                        inj_f, rate_f = innovation_filter_step(inj, inj_rate, raw, ground.filter_hz, dtc)
                        for j in range(8):
                            inj[j] = inj_f[j]
                            inj_rate[j] = rate_f[j]
                    p_time += dtc
                    h_head, h_tail = _remember(p_time, ap, hist_t, hist_s, h_head, h_tail, p_time - tau - 1.0)
                # e_p(t_m - tau) = s(t_m) - a_p(t_m - tau), the prediction made for the measurement's time
                _prediction_error(ci_s, t_m - tau, hist_t, hist_s, h_head, h_tail, raw if filtered else inj)
                for j in range(8):
                    fed[j] = ap[j]
                k = ground.k
                k1e_z, k1e_psi, k3e_x, k3e_y = k[0] * inj[0], k[1] * inj[1], k[4] * inj[4], k[5] * inj[5]
                k2e_z, k4e_x, k4e_y = k[2] * inj[2], k[6] * inj[6], k[7] * inj[7]
            elif fed_mode == FED_OPEN_LOOP:
                ol_head = _open_loop_predict(t, t_m, tau, g_c, ci_s, ol_t, ol_u, ol_head, ol_tail, sc, fed)
            else:
                for j in range(8):
                    fed[j] = ci_s[j]
            lemniscate_setpoint(t + ground.horizon, 3, mission, des)  # a_d(t) = s_d(t + tau), eq. (17)
            law = smooth_backstepping(des[0], des[1], des[2], fed, k1e_z, k1e_psi, k3e_x, k3e_y,  # eq. (15)
                                      ground.b, ground.c, g_c, run.has_bias, bias)
            nu_psi = law[1]
            if law[12]:
                a5_count += 1
            bl = ground.bias_gains  # d/dt of the bias state, l e_p(t - tau) (as GroundController._bias_rate)
            bias_dot = (bl[0] * inj[2], bl[1] * inj[3], bl[2] * inj[6], bl[3] * inj[7])
            has_acc, acc_x, acc_y = False, 0.0, 0.0
            if fed_mode == FED_PREDICTOR and ground.predictor_lag_s > 0.0:  # (StatePredictor.lagged_horizontal_accel)
                lag_u2 = inputs_from_attitude(p_att[0], p_att[1])
                acc_x, acc_y = predicted_horizontal_accel(ap, inj, bias, lu0, lag_u2[0], lag_u2[1], ground.k, g_c, 0.0)
                has_acc = True
            law_dot = law_derivative(des[0], des[1], des[2], des[3], fed, k1e_z, k1e_psi, k3e_x, k3e_y, k2e_z,
                                     k4e_x, k4e_y, ground.b, ground.c, g_c, run.has_bias, bias, bias_dot, 0.0,
                                     has_acc, acc_x, acc_y)
            lead_roll_rate, lead_pitch_rate = 0.0, 0.0
            if ground.lead_s > 0.0:  # the lead's rate: the law's analytic derivative (as GroundController._shape)
                lead_roll_rate, lead_pitch_rate = attitude_rates_from_inputs(law[2], law[3], law_dot[1], law_dot[2])
            (nu_z_cmd, roll, pitch, roll_rate, pitch_rate, u2x, u2y, tilt_limited,
             thrust_limited) = shape_command(law[0], law[2], law[3], dtc,
                                             ground.max_up_accel_m_s2, ground.max_tilt_rad, g_c, ground.lead_s,
                                             lead_roll_rate, lead_pitch_rate, has_angles, last_roll, last_pitch)
            if ground.blends_rates:  # ... blended with the analytic rate (ControllerConfig.blends_rates)
                roll_rate, pitch_rate, rem_roll, rem_pitch = blend_rates(
                    roll_rate, pitch_rate, law[2], law[3], law_dot[1], law_dot[2], rem_roll, rem_pitch, dtc,
                    RATE_BLEND_HZ, tilt_limited)
            if tilt_limited:
                tilt_count += 1
            if thrust_limited:
                thrust_count += 1
            has_angles = True
            last_roll, last_pitch = roll, pitch
            if run.yaw_paper:
                yaw, yaw_rate, yaw_accel = fed[1], fed[3], nu_psi
            else:
                yaw, yaw_rate, yaw_accel = des[0, 3], des[1, 3], 0.0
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
            release = t + link.up_delay_s
            jitter = link.jitter_s
            if jitter > 0:  # up_delay + U(-jitter, jitter), at least 0, FIFO kept
                jd = link.up_delay_s + (-jitter + (jitter - -jitter) * jitter_u[row])
                jd = 0.0 if 0.0 > jd else jd
                release = t + jd
                release = last_release if last_release > release else release
            last_release = release
            ul_t[ul_tail] = release
            ul_c[ul_tail, 0], ul_c[ul_tail, 1], ul_c[ul_tail, 2] = roll, pitch, yaw
            ul_c[ul_tail, 3], ul_c[ul_tail, 4], ul_c[ul_tail, 5] = roll_rate, pitch_rate, yaw_rate
            ul_c[ul_tail, 6], ul_c[ul_tail, 7] = nu_z_cmd, yaw_accel
            ul_tail += 1
            lemniscate_setpoint(t, 0, mission, now)
            r = series_row(t, x, now[0], fed, roll, pitch, nu_z_cmd, nu_psi)
            for j in range(len(r)):
                rows[row, j] = r[j]
            row += 1
        ul_head, ref_has, ref_at = _deliver(t, ul_t, ul_c, ul_head, ul_tail, ref, ref_has, ref_at, gap)
        if ref_has:
            angles, rates, accels = (ref[0], ref[1], ref[2]), (ref[3], ref[4], ref[5]), (ref[6], ref[7], ref[8])
            if run.ref_filter:  # AttitudeReference.advance: the command filter (beyond the paper)
                for j in range(3):
                    w_in[j] = ref[3 + j] if run.ref_rate_input else 0.0
                if not f_init:  # starts at the first target, at its rate
                    for j in range(3):
                        f_x[j], f_v[j], f_u[j] = ref[j], w_in[j], ref[j]
                    f_init = True
                elif ref_at != f_at or ref[0] != f_key[0] or ref[1] != f_key[1] or ref[2] != f_key[2]:
                    for j in range(3):  # a new setpoint restarts the filter's reference
                        f_u[j] = ref[j]
                f_at = ref_at
                for j in range(3):
                    f_key[j] = ref[j]
                for j in range(3):
                    f_x[j], f_v[j], f_acc[j], f_u[j] = command_filter_step(
                        f_x[j], f_v[j], f_u[j], w_in[j], link.reference_omega_rad_s, dt, j == 2)
                rates, accels = (f_v[0], f_v[1], f_v[2]), (f_acc[0], f_acc[1], f_acc[2])  # angles: the received
            if link.attitude_tc_s > 0.0:  # FirstOrderShaping (beyond the paper) on the received roll, pitch
                sh_roll, sh_pitch, r_rate, p_rate, r_acc, p_acc = first_order_lag(
                    sh_roll, sh_pitch, ref[0], ref[1], ref[3], ref[4], link.attitude_tc_s, dt)
                angles, rates, accels = (sh_roll, sh_pitch, angles[2]), (r_rate, p_rate, rates[2]), (r_acc, p_acc,
                                                                                                     accels[2])
            thrust, tq0, tq1, tq2 = attitude_law(x, angles, rates, accels, ref[9], ref[10], run.yaw_paper,
                                                 believed, gains)  # eqs. (2)-(3)
        else:
            thrust, tq0, tq1, tq2 = 0.0, 0.0, 0.0, 0.0  # armed, idle, waiting for setpoints
        x, _, impact, reason = plant_step(x, thrust, tq0, tq1, tq2, plant, dt)  # eq. (1), contact, crash checks
        if reason == CRASH_NONE and a5_count > 0:
            reason = STOP_ASSUMPTION5
        if reason != CRASH_NONE:
            diverged = i
            break
    return row, diverged, reason, impact, tilt_count, thrust_count, a5_count


# ----------------------------------------------------------------------------------------------
# Python side
# ----------------------------------------------------------------------------------------------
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
        "measurement_stamps",
        "seed",
        "vehicle",
        "onboard",
        "failure_criterion",  # judged on the series after the run, by offline.run_metrics
    },
    "FailureCriterion": {"max_position_error_m", "position_error_time_s", "max_tilt_deg", "tilt_time_s", "window_s",
                         "geofence_margin_m"},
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
        "measurement_filter_hz",
        "vehicle_latency_s",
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
    "VehicleParams": {"mass_kg", "ixx", "iyy", "izz", "gravity_m_s2", "max_thrust_n", "max_torque_nm", "drag_per_s"},
    "OnboardGains": {"kp_roll", "kd_roll", "kp_pitch", "kd_pitch", "kp_yaw", "kd_yaw", "derivative_gap_s",
                     "reference", "reference_omega_rad_s"},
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


class KernelArgs(NamedTuple):
    """Everything :func:`_kernel` takes but the output array, and what :func:`simulate` needs afterwards."""

    run: RunPlan
    link: LinkPlan
    ground: GroundPlan
    mission: MissionTimes
    plant: RigidBody
    believed: OnboardBody
    gains: AttitudeGains
    uniforms: np.ndarray
    jitter_u: np.ndarray
    n_ticks: int
    controller: object  # the ControllerConfig in force (measure_delay changes its tau)


def _floats(values) -> tuple:
    """A tuple of Python floats (one numba type whatever the caller passed)."""
    return tuple(float(v) for v in values)


def pack(config: SimulationConfig) -> KernelArgs:
    """The kernel's arguments for one configuration; also draws the random streams (noise, uplink jitter)."""
    check_modelled(config)
    ctrl0 = config.controller
    ctrl = ctrl0
    lag = ctrl0.attitude_lag_s
    if config.measure_delay and ctrl0.scheme in ("paper", "fsa"):
        # GroundController.set_horizon(up + down): the round trip TIMESYNC measures
        ctrl = replace(ctrl0, tau=ctrl0.measured_horizon(config.plant_delay_s + config.downlink_delay_s))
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
    mission = config.mission.times
    return KernelArgs(
        run=RunPlan(steps, every, fed_mode, ctrl.yaw_mode == "paper", bool(noisy), bool(has_bias),
                    config.onboard.reference != "difference", config.onboard.reference == "filter"),
        link=LinkPlan(*_floats((
            dt, config.plant_delay_s, config.downlink_delay_s, config.noise_pos_m, config.noise_vel_m_s,
            0.0 if config.measure_delay or config.measurement_stamps == "arrival" else config.downlink_delay_s,
            config.jitter_s, config.attitude_tc_s,
            config.onboard.derivative_gap_s, config.onboard.reference_omega_rad_s,
        ))),
        ground=GroundPlan(
            *_floats((ctrl.tau, ctrl.horizon, ctrl.gravity, ctrl.limits.max_tilt_rad, ctrl.limits.max_up_accel_m_s2,
                      lag if fed_mode == FED_PREDICTOR else 0.0,  # the predictor's lag model
                      lag if lag > 0.0 and ctrl.uses_predictor else 0.0)),  # the lead in the command shaping
            k=_floats(ctrl.resolved_predictor_gains),
            b=_floats(ctrl.gains.b),
            c=_floats(ctrl.gains.c),
            bias_gains=_floats(bias_gains if has_bias else (0.0,) * 4),
            filter_hz=float(ctrl.measurement_filter_hz if fed_mode == FED_PREDICTOR else 0.0),
            blends_rates=bool(ctrl.blends_rates),
        ),
        mission=MissionTimes(*_floats(mission)),
        plant=RigidBody(*_floats(rigid_body(config.vehicle.with_mass_error(config.mass_error)))),
        believed=OnboardBody(*_floats(onboard_body(config.vehicle))),
        gains=AttitudeGains(*_floats(attitude_gains(config.onboard))),
        # at most 6 normals per tick, 2 uniforms per pair of normals (random.Random(seed).gauss)
        uniforms=uniform_stream(config.seed, 6 * n_ticks) if noisy else np.zeros(0),
        # one random.Random(seed + 1).uniform per command
        jitter_u=uniform_stream(config.seed + 1, n_ticks) if config.jitter_s > 0 else np.zeros(0),
        n_ticks=n_ticks,
        controller=ctrl,
    )


def _call_kernel(args: KernelArgs, rows: np.ndarray) -> tuple:
    return _kernel(args.run, args.link, args.ground, args.mission, args.plant, args.believed, args.gains,
                   args.uniforms, args.jitter_u, rows)


def _leaf_digest() -> str:
    """SHA-256 of this module and of every module whose leaves the kernel inlines."""
    digest = hashlib.sha256()
    for module in (sys.modules[__name__], *LEAF_MODULES):
        digest.update(Path(module.__file__).read_bytes())
    return digest.hexdigest()


def _drop_stale_cache() -> None:
    """Drop numba's cached kernel when a leaf module changed since it was cached.

    numba invalidates a cached function only when its own source file
    changes; the kernel inlines the leaves of other modules, so their
    digest is kept in a file next to the cache.
    """
    cache = getattr(_kernel, "_cache", None)
    path = getattr(cache, "_cache_path", None)
    if cache is None or path is None:
        return
    stamp = Path(path) / "gcs_sim_fastsim.leaves.sha256"
    digest = _leaf_digest()
    try:
        if stamp.read_text() == digest:
            return
    except OSError:
        pass
    cache.flush()
    try:
        stamp.write_text(digest)
    except OSError:
        pass


def kernel_cached() -> bool:
    """Whether the kernel is compiled in this process or numba's on-disk cache holds it (no compile ahead)."""
    if JIT_SECONDS is not None or _kernel.signatures:
        return True
    try:
        return Path(_kernel._cache._cache_file._index_path).exists()
    except AttributeError:  # another numba's internals: assume a compile
        return False


def warm_up() -> float:
    """Compile the kernel (or load it from numba's cache) for every scheme; return the seconds it took.

    Calling it again costs nothing.  The result is also kept in :data:`JIT_SECONDS`.
    """
    global JIT_SECONDS
    if JIT_SECONDS is not None:
        return 0.0
    from gcs.control.controller import ControllerConfig

    t0 = time.perf_counter()
    _drop_stale_cache()
    config = SimulationConfig(
        controller=ControllerConfig(scheme="fsa"), duration_s=0.002, noise_pos_m=1e-3, jitter_s=1e-3
    )
    args = pack(config)
    _call_kernel(args, np.empty((args.n_ticks, len(COLUMNS))))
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
    warm_up()
    if progress is not None:
        progress(0.0)
    wall0 = time.perf_counter()
    args = pack(config)
    rows = np.empty((args.n_ticks, len(COLUMNS)))
    n_rows, diverged, reason, impact, tilt_count, thrust_count, a5_count = _call_kernel(args, rows)
    sim_wall = time.perf_counter() - wall0
    if progress is not None:
        progress(1.0)
    series = rows[:n_rows]
    diverged_at = None if diverged < 0 else diverged * config.dt
    if reason == STOP_ASSUMPTION5:
        failure = offline.ASSUMPTION5_REASON
    else:
        failure = crash_reason(reason, impact) or None
    counters = {
        "late_commands": 0,
        "crash": int(reason != 0),
        "tilt_limited": int(tilt_count),
        "thrust_limited": int(thrust_count),
        "assumption5_violations": int(a5_count),
    }
    metrics = offline.run_metrics(config, series, args.controller.horizon, diverged_at, failure)
    return SimulationResult(config, series, metrics, sim_wall, counters)
