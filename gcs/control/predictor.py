"""State predictors for the time-advanced model (6).

* :class:`StatePredictor` is the paper's Luenberger-type predictor, eq. (7):
  it integrates model (6) with the current inputs and corrects itself with
  the *delayed* prediction error e_p(t - tau) = s(t) - a_p(t - tau).
* :class:`OpenLoopPredictor` is the classical finite-spectrum-assignment
  style prediction (scheme ``fsa``): from the current measurement it
  integrates model (6) over the inputs sent during the last tau.

State vectors use the ordering of :mod:`gcs.control.reduced_model`.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from gcs.control.reduced_model import GRAVITY_M_S2, attitude_from_inputs, horizontal_accel, inputs_from_attitude
from gcs.control.stability import check_predictor_gains

#: Oldest measurement (relative to the ground's clock) the open-loop predictor can use [s].
MAX_MEASUREMENT_AGE_S = 1.0


def history_position(times, lo: int, hi: int, t: float) -> tuple:
    """Where t falls in the ascending ``times[lo:hi]`` (leaf function: plain Python, numba-compilable).

    Returns
    -------
    tuple
        (j, w, exact): with ``exact`` the value is row j itself (t at or beyond an end: the
        history is clamped); otherwise it is row j - 1 + w (row j - row j - 1), t_{j-1} <= t < t_j.
    """
    if t <= times[lo]:
        return lo, 0.0, True
    if t >= times[hi - 1]:
        return hi - 1, 0.0, True
    a, b = lo, hi  # bisect_right
    while a < b:
        mid = (a + b) // 2
        if t < times[mid]:
            b = mid
        else:
            a = mid + 1
    t0, t1 = times[a - 1], times[a]
    return a, ((t - t0) / (t1 - t0) if t1 > t0 else 1.0), False


def _interpolate(times: deque[float], states: deque[list[float]], t: float) -> list[float]:
    """Linear interpolation in a time-ordered history (clamped at its ends)."""
    j, w, exact = history_position(times, 0, len(times), t)
    if exact:
        return states[j]
    return [a + w * (b - a) for a, b in zip(states[j - 1], states[j])]


def predictor_step(a, e, d, u1_z: float, u1_psi: float, u2_x: float, u2_y: float,
                   attitude_roll: float, attitude_pitch: float, k, attitude_lag_s: float, gravity: float,
                   dt: float, has_bias: bool, bias_gains, drag_per_s: float = 0.0) -> tuple:
    """One step ``dt`` [s] of the predictor (7), inputs and injected error held (leaf function).

    Plain Python on floats and tuples, numba-compilable: :class:`StatePredictor` and the compiled
    engine (gcs.sim.fastsim) both run it.  The double-integrator blocks are integrated exactly.

    Parameters
    ----------
    a : indexable of 8 floats
        a_p = (z, psi, dz, dpsi, x, y, dx, dy) now (NED [m, rad, m/s, rad/s]).
    e : indexable of 8 floats
        The injected error e_p(t - tau).
    d : indexable of 4 floats
        Estimated acceleration bias (z, psi, x, y) (beyond the paper; zeros otherwise).
    u1_z, u1_psi : float
        u1 = (nu_z [m/s^2], nu_psi [rad/s^2]) held over the step.
    u2_x, u2_y : float
        u2 = (nu_x, nu_y) [-] held over the step (the commanded eq. (4) inputs).
    attitude_roll, attitude_pitch : float
        Predicted attitude of a vehicle lagging its target (used when ``attitude_lag_s`` > 0) [rad].
    k : indexable of 8 floats
        k_1..k_8 [1/s].
    attitude_lag_s : float
        The vehicle's first-order roll/pitch lag T [s] (0: the paper's theta = theta_d).
    gravity : float
    dt : float
    has_bias : bool
        Integrate the bias states d' = l e_p(t - tau).
    bias_gains : indexable of 4 floats
        l for (z, psi, x, y).
    drag_per_s : float
        The vehicle's linear air drag c [1/s] (beyond the paper, docs/paper-notes.md B6): the
        acceleration rows of z, x, y get -c times the predicted velocity.  0: eq. (7).

    Returns
    -------
    tuple
        (a_p(t + dt) as an 8-tuple, the new bias as a 4-tuple, the new (roll, pitch) as a 2-tuple).
    """
    half_dt2 = 0.5 * dt * dt
    g = gravity
    # eq. (7), blocks 1-2: a_p1' = a_p2 + K1 e_p1(t-tau), a_p2' = u1 + K2 e_p2(t-tau)
    # (+ the bias: on z it is a thrust-scale error, d_z at hover, scaling with g - nu_z)
    acc_z = u1_z + k[2] * e[2] + d[0] * (g - u1_z) / g
    acc_psi = u1_psi + k[3] * e[3] + d[1]
    u2 = (u2_x, u2_y)
    attitude = (attitude_roll, attitude_pitch)
    if attitude_lag_s > 0.0:  # the autopilot's first-order attitude lag (beyond the paper)
        u2 = inputs_from_attitude(attitude_roll, attitude_pitch)
        roll_cmd, pitch_cmd = attitude_from_inputs(u2_x, u2_y)  # eq. (4) of the command
        decay = math.exp(-dt / attitude_lag_s)
        attitude = (roll_cmd + (attitude_roll - roll_cmd) * decay, pitch_cmd + (attitude_pitch - pitch_cmd) * decay)
    acc_x, acc_y = predicted_horizontal_accel(a, e, d, u1_z, u2[0], u2[1], k, g, drag_per_s)  # eq. (7), block 4
    if drag_per_s > 0.0:  # linear air drag on the predicted velocity (beyond the paper, B6)
        acc_z -= drag_per_s * a[2]
    bias = (d[0], d[1], d[2], d[3])
    if has_bias:
        bias = (d[0] + bias_gains[0] * e[2] * dt, d[1] + bias_gains[1] * e[3] * dt,
                d[2] + bias_gains[2] * e[6] * dt, d[3] + bias_gains[3] * e[7] * dt)
    new = (
        a[0] + (a[2] + k[0] * e[0]) * dt + acc_z * half_dt2,
        a[1] + (a[3] + k[1] * e[1]) * dt + acc_psi * half_dt2,
        a[2] + acc_z * dt,
        a[3] + acc_psi * dt,
        a[4] + (a[6] + k[4] * e[4]) * dt + acc_x * half_dt2,
        a[5] + (a[7] + k[5] * e[5]) * dt + acc_y * half_dt2,
        a[6] + acc_x * dt,
        a[7] + acc_y * dt,
    )
    return new, bias, attitude


def predicted_horizontal_accel(a, e, d, u1_z: float, u2_x: float, u2_y: float, k, gravity: float,
                               drag_per_s: float) -> tuple:
    """a_p4' of eq. (7), block 4, at a_p with inputs u2 (leaf function, shared by :func:`predictor_step`).

    a_p4' = (nu_z - g) G(psi_p1) u2 + K4 e_p4(t - tau), with the bias and drag beyond the paper: the thrust
    scaled by (1 - d_z / g) as on z, + d_(x, y), - c v_p (B2, B6).  With a modelled attitude lag u2 is that of
    the predicted attitude, not of the command.

    Parameters
    ----------
    a, e : indexable of 8 floats
        a_p and the injected error e_p(t - tau) (as in :func:`predictor_step`).
    d : indexable of 4 floats
        Estimated bias (z, psi, x, y).
    u1_z : float
        nu_z [m/s^2] held.
    u2_x, u2_y : float
        u2 [-].
    k : indexable of 8 floats
    gravity : float
    drag_per_s : float

    Returns
    -------
    tuple
        (x_p'', y_p'') [m/s^2, NED].
    """
    g = gravity
    hx, hy = horizontal_accel(g + (u1_z - g) * (1.0 - d[0] / g), a[1], (u2_x, u2_y), g)
    acc_x = hx + k[6] * e[6] + d[2]
    acc_y = hy + k[7] * e[7] + d[3]
    if drag_per_s > 0.0:
        acc_x -= drag_per_s * a[6]
        acc_y -= drag_per_s * a[7]
    return acc_x, acc_y


def drag_compensated_bias(bias, ap, drag_per_s: float) -> tuple:
    """The acceleration offsets the law (15) cancels: the estimated bias plus the drag on a_p (leaf).

    Beyond the paper (docs/paper-notes.md B6).  The drag -c v at the predicted velocity is an
    offset of the same kind as the bias, so the law cancels ``bias - c v_p``: its commanded
    acceleration gains + c v_p (on z through the law's thrust-scale form, exact to c v_z / g).

    Parameters
    ----------
    bias : indexable of 4 floats
        Estimated bias (z, psi, x, y) [m/s^2, rad/s^2, m/s^2, m/s^2] (zeros without estimation).
    ap : indexable of 8 floats
        a_p (z, psi, dz, dpsi, x, y, dx, dy) fed to the law (NED).
    drag_per_s : float
        c [1/s].

    Returns
    -------
    tuple
        The 4 offsets.
    """
    return (bias[0] - drag_per_s * ap[2], bias[1], bias[2] - drag_per_s * ap[6], bias[3] - drag_per_s * ap[7])


def drag_estimate_step(drag_per_s: float, e, v_x: float, v_y: float, gain: float, dt: float) -> float:
    """One step of the online drag estimate c' = -gamma (e_dx v_x + e_dy v_y) (leaf; beyond the paper, B6).

    A gradient law on the horizontal velocity rows of the injected error e_p(t - tau): with the
    predictor's c above the vehicle's, the vehicle outruns the prediction along its velocity
    (e_v . v > 0) and c is lowered.  Kept in [0, 3] 1/s (three times the stiffest airframe measured).

    Parameters
    ----------
    drag_per_s : float
        The current estimate c [1/s].
    e : indexable of 8 floats
        e_p(t - tau); rows 6, 7 are (dx, dy) [m/s].
    v_x, v_y : float
        The predicted horizontal velocity the error was made at [m/s].
    gain : float
        gamma [1/m^2].
    dt : float
        [s].
    """
    c = drag_per_s - gain * (e[6] * v_x + e[7] * v_y) * dt
    c = 0.0 if c < 0.0 else c
    return 3.0 if c > 3.0 else c


def _low_pass(y: float, v: float, u: float, w: float, dt: float, decay: float) -> tuple:
    """One exact step dt of y'' = w^2 (u - y) - 2 w y' (u held) from (y, v = y'); decay = exp(-w dt)."""
    d = y - u
    return u + decay * ((1.0 + w * dt) * d + dt * v), decay * (-w * w * dt * d + (1.0 - w * dt) * v)


def innovation_filter_step(y, v, u, cutoff_hz: float, dt: float) -> tuple:
    """One step ``dt`` [s] of the injection's low-pass w^2 / (s + w)^2, w = 2 pi f (leaf; beyond the paper).

    Parameters
    ----------
    y, v : indexable of 8 floats
        The filtered injection and its rate.
    u : indexable of 8 floats
        The raw e_p(t_m - tau), held over the step.
    cutoff_hz : float
        f [Hz].
    dt : float

    Returns
    -------
    tuple
        (filtered injection, its rate), 8-tuples.
    """
    w = 2.0 * math.pi * cutoff_hz
    decay = math.exp(-w * dt)
    y0, v0 = _low_pass(y[0], v[0], u[0], w, dt, decay)
    y1, v1 = _low_pass(y[1], v[1], u[1], w, dt, decay)
    y2, v2 = _low_pass(y[2], v[2], u[2], w, dt, decay)
    y3, v3 = _low_pass(y[3], v[3], u[3], w, dt, decay)
    y4, v4 = _low_pass(y[4], v[4], u[4], w, dt, decay)
    y5, v5 = _low_pass(y[5], v[5], u[5], w, dt, decay)
    y6, v6 = _low_pass(y[6], v[6], u[6], w, dt, decay)
    y7, v7 = _low_pass(y[7], v[7], u[7], w, dt, decay)
    return (y0, y1, y2, y3, y4, y5, y6, y7), (v0, v1, v2, v3, v4, v5, v6, v7)


#: The leaf functions of this module, for the compiled engine (gcs.sim.fastsim compiles them).
LEAVES = (history_position, predicted_horizontal_accel, predictor_step, drag_compensated_bias, drag_estimate_step,
          _low_pass, innovation_filter_step)
_NO_BIAS = (0.0, 0.0, 0.0, 0.0)


@dataclass
class StatePredictor:
    """Luenberger-type state predictor, eq. (7).

    Parameters
    ----------
    tau : float
        Prediction horizon, the input delay [s].
    gains : sequence of 8 floats
        k_1 .. k_8 (K_j = diag(k_2j-1, k_2j)) [1/s]; checked against Lemma 3.
    gravity : float
        g [m/s^2].
    bias_gains : sequence of 4 floats or None
        Beyond the paper (docs/paper-notes.md B2): gains l of a constant
        acceleration-bias state per velocity channel (z, psi, x, y),
        d_hat' = l e_p(t - tau), added to the acceleration rows of eq. (7).
        None (default) is the paper's predictor.
    attitude_lag_s : float
        Beyond the paper (docs/paper-notes.md B4): the vehicle's
        roll/pitch follow the commanded eq. (4) angles through a first-order
        lag with this time constant [s]; the predictor integrates that lag
        and uses the lagged angles in the a_p4 row of eq. (7).  0 (default)
        is the paper's assumption theta = theta_d.
    innovation_filter_hz : float
        Beyond the paper (``--measurement-filter``): the injected error
        e_p(t_m - tau) is low-passed by w^2 / (s + w)^2, w = 2 pi f, before it
        enters eq. (7) and the law's rate corrections, so that measurement
        noise is not differentiated into the commands; the stability
        condition is :func:`gcs.control.stability.check_innovation_filter`.  0
        (default) is the paper's predictor.
    drag_per_s : float
        Beyond the paper (docs/paper-notes.md B6): the vehicle's linear air drag c [1/s] in the
        acceleration rows (the estimate's start when ``drag_gain`` > 0).  0 (default): eq. (7).
    drag_gain : float
        gamma [1/m^2] of :func:`drag_estimate_step`; 0 (default) keeps c fixed.

    Notes
    -----
    Between calls the inputs and the injected error are held (zero-order
    hold) and the double-integrator blocks are integrated exactly.
    """

    tau: float
    gains: Sequence[float]
    gravity: float = GRAVITY_M_S2
    bias_gains: Sequence[float] | None = None
    attitude_lag_s: float = 0.0
    innovation_filter_hz: float = 0.0
    drag_per_s: float = 0.0
    drag_gain: float = 0.0
    #: Predicted (roll, pitch) of a vehicle whose attitude lags its target (first order) [rad].
    attitude: list[float] = field(default_factory=lambda: [0.0, 0.0])
    #: Estimated acceleration bias (z, psi, x, y) [m/s^2, rad/s^2, m/s^2, m/s^2].
    bias: list[float] = field(default_factory=lambda: [0.0] * 4)
    predicted_state: list[float] = field(default_factory=lambda: [0.0] * 8)
    #: The error e_p(t - tau) injected in the last step, eq. (7).
    injection: list[float] = field(default_factory=lambda: [0.0] * 8)
    time: float = 0.0
    _times: deque = field(default_factory=deque, repr=False)
    _history: deque = field(default_factory=deque, repr=False)
    _last_measurement: tuple[float, list[float]] | None = field(default=None, repr=False)
    #: With the innovation filter: the unfiltered e_p(t_m - tau) and the filter's rate state.
    _raw_injection: list[float] = field(default_factory=lambda: [0.0] * 8, repr=False)
    _injection_rate: list[float] = field(default_factory=lambda: [0.0] * 8, repr=False)
    #: The predicted horizontal velocity the injected error was made at (the drag estimate's regressor).
    _injection_velocity: tuple[float, float] = field(default=(0.0, 0.0), repr=False)
    _drag_start: float = field(default=0.0, init=False, repr=False)

    def __post_init__(self) -> None:
        self.gains = tuple(float(k) for k in self.gains)
        if len(self.gains) != 8:
            raise ValueError(f"eq. (7) needs 8 predictor gains, got {len(self.gains)}")
        check_predictor_gains(self.tau, self.gains)
        if not (0.0 <= self.drag_per_s < 100.0 and self.drag_gain >= 0.0):
            raise ValueError(f"drag must be in [0, 100) 1/s and its gain >= 0, got {self.drag_per_s}, {self.drag_gain}")
        self._drag_start = self.drag_per_s
        if self.bias_gains is not None:
            from gcs.control.stability import check_bias_gains

            self.bias_gains = tuple(float(v) for v in self.bias_gains)
            check_bias_gains(self.tau, (self.gains[2], self.gains[3], self.gains[6], self.gains[7]), self.bias_gains)
        if self.innovation_filter_hz > 0.0:
            from gcs.control.stability import check_innovation_filter

            check_innovation_filter(self.tau, self.gains, self.innovation_filter_hz, self.bias_gains)

    def set_horizon(self, tau: float, gains: Sequence[float]) -> None:
        """Change the horizon (e.g. to a measured delay) keeping the prediction history."""
        gains = tuple(float(k) for k in gains)
        check_predictor_gains(tau, gains)
        self.tau = tau
        self.gains = gains
        self._update_injection()

    def reset(self, t: float, measured_state: Sequence[float]) -> None:
        """Seed the prediction with a measured state (as if it had been steady)."""
        self.time = t
        self.predicted_state = list(measured_state)
        self.injection = [0.0] * 8
        self._raw_injection = [0.0] * 8
        self._injection_rate = [0.0] * 8
        self.bias = [0.0] * 4
        self.drag_per_s = self._drag_start
        self._injection_velocity = (0.0, 0.0)
        self.attitude = [0.0, 0.0]
        self._times = deque([t])
        self._history = deque([list(measured_state)])
        self._last_measurement = (t, list(measured_state))

    def prediction_at(self, t: float) -> list[float]:
        """The prediction a_p made at (past) time t, from the history."""
        return _interpolate(self._times, self._history, t)

    def measure(self, measured_time: float, measured_state: Sequence[float]) -> None:
        """Give the predictor a measurement s(t_m) taken at t_m (ground clock).

        The injected error becomes e_p(t_m - tau) = s(t_m) - a_p(t_m - tau),
        compared with the prediction made for the moment the measurement was
        taken; it is held until the next measurement.
        """
        self._last_measurement = (measured_time, list(measured_state))
        self._update_injection()

    def _update_injection(self) -> None:
        if self._last_measurement is None:
            return
        t_m, s = self._last_measurement
        old = self.prediction_at(t_m - self.tau)
        self._injection_velocity = (old[6], old[7])
        # e_p(t_m - tau) = a(t_m - tau) - a_p(t_m - tau) = s(t_m) - a_p(t_m - tau)
        if self.innovation_filter_hz > 0.0:
            self._raw_injection = [a - b for a, b in zip(s, old)]  # filtered in step()
            return
        self.injection = [a - b for a, b in zip(s, old)]

    def rate_corrections(self) -> tuple[tuple[float, float], tuple[float, float]]:
        """K_1 e_p1(t - tau) and K_3 e_p3(t - tau): the extra terms of da_p1/dt and da_p3/dt."""
        k, e = self.gains, self.injection
        return (k[0] * e[0], k[1] * e[1]), (k[4] * e[4], k[5] * e[5])

    def lagged_horizontal_accel(self, u1_z: float) -> tuple[float, float] | None:
        """a_p4' now, of the predicted attitude (with a modelled attitude lag; None without one) [m/s^2].

        With a lag the prediction's acceleration is that of the attitude the vehicle is predicted to
        have, not the law's: the law's derivative (:func:`gcs.control.backstepping.law_derivative`) needs it.
        """
        if not self.attitude_lag_s > 0.0:
            return None
        u2 = inputs_from_attitude(self.attitude[0], self.attitude[1])
        return predicted_horizontal_accel(self.predicted_state, self.injection, self.bias, u1_z, u2[0], u2[1],
                                          self.gains, self.gravity, self.drag_per_s)

    def step(self, dt: float, u1: Sequence[float], u2: Sequence[float]) -> list[float]:
        """Advance eq. (7) by dt [s] with inputs u1, u2 held; return a_p(t + dt) (see :func:`predictor_step`)."""
        has_bias = self.bias_gains is not None
        new, self.bias, self.attitude = predictor_step(
            self.predicted_state, self.injection, self.bias, u1[0], u1[1], u2[0], u2[1],
            self.attitude[0], self.attitude[1], self.gains, self.attitude_lag_s, self.gravity, dt,
            has_bias, self.bias_gains if has_bias else _NO_BIAS, self.drag_per_s,
        )
        new = list(new)
        if self.drag_gain > 0.0:
            self.drag_per_s = drag_estimate_step(self.drag_per_s, self.injection, *self._injection_velocity,
                                                 self.drag_gain, dt)
        if self.innovation_filter_hz > 0.0:
            self._filter_injection(dt)
        self.time += dt
        self.predicted_state = new
        self._times.append(self.time)
        self._history.append(new)
        keep_from = self.time - self.tau - 1.0  # a second of slack for late measurements
        while len(self._times) > 2 and self._times[1] < keep_from:
            self._times.popleft()
            self._history.popleft()
        return new

    def _filter_injection(self, dt: float) -> None:
        """Advance the critically damped low-pass of the injection by dt (raw error held; exact)."""
        self.injection, self._injection_rate = innovation_filter_step(
            self.injection, self._injection_rate, self._raw_injection, self.innovation_filter_hz, dt)


@dataclass
class OpenLoopPredictor:
    """Open-loop (FSA-style) prediction over the stored inputs of the last tau.

    Keeps the inputs sent during the last ``tau`` seconds and, given the
    current measurement, integrates model (6) over them (each held for the
    interval it was active; double integrators integrated exactly).
    """

    tau: float
    gravity: float = GRAVITY_M_S2
    _times: deque = field(default_factory=deque, repr=False)
    _inputs: deque = field(default_factory=deque, repr=False)

    def record(self, t: float, u1: Sequence[float], u2: Sequence[float]) -> None:
        """Store the input sent at ground time t (it acts on the plant at t + tau)."""
        self._times.append(t)
        self._inputs.append((u1[0], u1[1], u2[0], u2[1]))
        # inputs older than the oldest measurement can need are dropped in predict(); this
        # only bounds the memory when predict() is not called
        self._drop_before(t - self.tau - MAX_MEASUREMENT_AGE_S)

    def _drop_before(self, t_from: float) -> None:
        """Forget inputs replaced before t_from (keep the one active at t_from)."""
        while len(self._times) > 1 and self._times[1] <= t_from:
            self._times.popleft()
            self._inputs.popleft()

    def predict(self, t: float, measured_state: Sequence[float], measured_time: float | None = None) -> list[float]:
        """Predict the state at t + tau from s(t_m) and the inputs sent during [t_m - tau, t).

        ``measured_time`` t_m (default t) is when the measurement was taken: with a
        downlink delay the prediction integrates model (6) over t + tau - t_m, from the
        measured state through every input that acts on the plant in [t_m, t + tau).
        """
        s = list(measured_state)
        if self.tau <= 0.0 or not self._times:
            return s
        t_m = t if measured_time is None else measured_time
        t_from = t_m - self.tau  # inputs sent from here on act on the plant after t_m
        self._drop_before(t_from)
        times = np.fromiter(self._times, float)
        inputs = np.array(self._inputs)
        start = np.maximum(times, t_from)
        end = np.append(times[1:], t)
        mask = end > start
        if not mask.any():
            return s
        h = (end - start)[mask]
        u = inputs[mask]
        # piece i acts on the plant from offset t0_i (0 = t_m) for h_i seconds
        t0 = start[mask] - t_from
        mid = t0 + 0.5 * h
        horizon = self.tau + (t - t_m)  # from the measurement to t + tau
        remaining = horizon - mid  # mid-point of the piece to the horizon
        # model (6), blocks 1-2: exact double integration of held inputs
        z = s[0] + s[2] * horizon + np.sum(u[:, 0] * h * remaining)
        dz = s[2] + np.sum(u[:, 0] * h)
        psi = s[1] + s[3] * horizon + np.sum(u[:, 1] * h * remaining)
        dpsi = s[3] + np.sum(u[:, 1] * h)
        # psi at each piece's mid-point (for G(psi_a) in block 4)
        w = u[:, 1] * h
        c0 = np.concatenate(([0.0], np.cumsum(w)))[:-1]
        c1 = np.concatenate(([0.0], np.cumsum(w * mid)))[:-1]
        psi_mid = s[1] + s[3] * mid + mid * c0 - c1 + 0.125 * u[:, 1] * h * h
        # model (6), block 4: a4' = (nu_z - g) G(psi_a) u2
        k = u[:, 0] - self.gravity
        c, sn = np.cos(psi_mid), np.sin(psi_mid)
        ax = k * (c * u[:, 2] + sn * u[:, 3])
        ay = k * (sn * u[:, 2] - c * u[:, 3])
        x = s[4] + s[6] * horizon + np.sum(ax * h * remaining)
        y = s[5] + s[7] * horizon + np.sum(ay * h * remaining)
        dx = s[6] + np.sum(ax * h)
        dy = s[7] + np.sum(ay * h)
        return [float(v) for v in (z, psi, dz, dpsi, x, y, dx, dy)]


def measured_is_finite(state: Sequence[float]) -> bool:
    """True when every component of a state vector is a finite number."""
    return all(math.isfinite(v) for v in state)
