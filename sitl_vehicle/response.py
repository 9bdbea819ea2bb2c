"""ArduCopter's attitude response ahead of eq. (3): square-root input shaping and the attitude loop.

Beyond the paper (docs/identification.md).  The structure is ArduPilot's own, read from
``libraries/AC_AttitudeControl/AC_AttitudeControl.cpp`` (``input_quaternion``,
``input_shaping_angle``, ``input_shaping_ang_vel``, ``update_ang_vel_target_from_att_error``) and
``libraries/AP_Math/control.cpp`` (``sqrt_controller``); the numbers are fitted on a recorded
flight of a real ArduCopter SITL (``gcs identify``).  Per axis (roll and pitch, each on its own, a
small-angle reading of the quaternion code), every step ``dt``:

1. input shaping (the target ArduCopter publishes as ATTITUDE_TARGET)::

       w_des = w_ff + sqrt_controller(theta_d - theta_t, 1 / ATC_INPUT_TC, A, dt)
       w_t   = clamp(w_des, w_t - A dt, w_t + A dt)        A = ATC_ACCEL_R_MAX (ATC_ACCEL_P_MAX)
       theta_t += w_t dt,   theta_d += w_ff dt              (the setpoint advances by its own rate)

2. attitude loop and rate loop (what ATTITUDE shows)::

       w_cmd = w_t + sqrt_controller(theta_t - theta, P, clamp(A / 2, 40, 720 deg/s^2), dt)
       w'    = (w_cmd - w) / T_r,   theta' = w             P = ATC_ANG_RLL_P (ATC_ANG_PIT_P)

   T_r stands for the rate PID, motors and airframe together (no single ArduPilot parameter).

3. a pure latency: the model sees each setpoint ``latency_s`` after it arrived.

The model's (theta, w, w') is the reference of the eq. (3) loop, which then tracks it closely.
With A = 0, T_r = 0 and no latency it is a first-order lag of time constant ATC_INPUT_TC (the
:class:`sitl_vehicle.onboard.FirstOrderShaping` of the first-order presets).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from typing import NamedTuple

from sitl_vehicle.onboard import AttitudeReference, FirstOrderShaping

#: ArduPilot's AC_ATTITUDE_ACCEL_RP_CONTROLLER_MIN/MAX_RADSS: the attitude loop's acceleration bounds.
_ACCEL_LOOP_MIN = math.radians(40.0)
_ACCEL_LOOP_MAX = math.radians(720.0)
#: ArduCopter's main loop step (400 Hz) [s]: the step the fit runs at.
ARDUCOPTER_LOOP_DT_S = 0.0025


class ResponseParams(NamedTuple):
    """The attitude-response model's parameters (one set for roll and pitch).

    Attributes
    ----------
    input_tc_s : float
        ATC_INPUT_TC [s]; 0 disables the model (the paper's eq. 3 alone).
    accel_max_rad_s2 : float
        ATC_ACCEL_R_MAX = ATC_ACCEL_P_MAX [rad/s^2]; 0 = no acceleration limit.
    angle_p : float
        ATC_ANG_RLL_P = ATC_ANG_PIT_P, the attitude loop's gain [1/s].
    rate_tc_s : float
        Time constant of the rate loop and airframe together [s]; 0 = the attitude follows the
        shaped target exactly.
    latency_s : float
        The vehicle's pure delay from a setpoint's arrival to its effect on the attitude [s].
    rate_feedforward : bool
        Whether the setpoint's body rates feed the shaping forward (ArduCopter: yes; PX4 takes
        the attitude and ignores the rates when both are given).
    rate_delay_s : float
        > 0: the cascade instead (:class:`CascadeShaping`): a P loop of gain 1 / ``input_tc_s`` around a
        rate loop that acts this late [s], theta'(t) = P (theta_sp(t - d) - theta(t - d)), after
        ``latency_s``; the acceleration limit, ``angle_p`` and ``rate_tc_s`` are unused.
    """

    input_tc_s: float
    accel_max_rad_s2: float = 0.0
    angle_p: float = 0.0
    rate_tc_s: float = 0.0
    latency_s: float = 0.0
    rate_feedforward: bool = True
    rate_delay_s: float = 0.0

    @property
    def first_order(self) -> bool:
        """True when the model is a plain first-order lag (no acceleration limit, rate loop or latency)."""
        return (self.accel_max_rad_s2 <= 0.0 and self.rate_tc_s <= 0.0 and self.latency_s <= 0.0
                and self.rate_delay_s <= 0.0)


# Fitted on the recorded ArduCopter V4.7.0-dev SITL identification flight (doublets 5 and 10 deg,
# chirps 0.2-3 Hz with and without body-rate feed-forward; tests/data/README.md) by
# ``gcs identify tests/data/ardupilot_identification.npz``: one parameter set for all eight
# roll/pitch blocks, output error of the recorded ATTITUDE (at its vehicle stamps) against the
# model fed with the sent SET_ATTITUDE_TARGET sequence at ArduCopter's 400 Hz, starting from
# ArduCopter's defaults.  RMS residual 4.5 % of the excitation's RMS over all blocks (2.7-3.2 % on
# the doublets, 4.6-5.2 % on the chirps), against 31.6 % for the best single first-order-plus-delay
# fit (docs/identification.md).  The shaping constants came out at ArduCopter's defaults
# (ATC_INPUT_TC 0.15 s, ATC_ACCEL_R_MAX 1100 deg/s^2 = 19.2 rad/s^2); the attitude-loop stage
# fitted to nothing (P 3e-5, T_r 0.1 ms: the attitude follows the shaped target after a pure
# latency), so it is off here.
ARDUPILOT_INPUT_TC_S = 0.1516
ARDUPILOT_ACCEL_MAX_RAD_S2 = 18.97
ARDUPILOT_ANGLE_P = 0.0
ARDUPILOT_RATE_TC_S = 0.0
#: The fitted delay from a setpoint's send to the attitude's sample time [s], put into the
#: vehicle: on one machine the uplink is well under a millisecond, so it is ArduCopter's own
#: (setpoint handling, rate loop, motors, airframe, and the age of its freshest ATTITUDE).
ARDUPILOT_LATENCY_S = 0.0248

#: Where ``gcs identify`` starts the fit: ArduCopter's defaults (ATC_INPUT_TC 0.15 s, ATC_ACCEL_R_MAX
#: 110000 cdeg/s^2, ATC_ANG_RLL_P 4.5; AC_AttitudeControl.h) and a 20 ms rate loop (a guess).
ARDUCOPTER_DEFAULTS = ResponseParams(0.15, math.radians(1100.0), 4.5, 0.02)

ARDUPILOT_RESPONSE = ResponseParams(ARDUPILOT_INPUT_TC_S, ARDUPILOT_ACCEL_MAX_RAD_S2, ARDUPILOT_ANGLE_P,
                                    ARDUPILOT_RATE_TC_S, ARDUPILOT_LATENCY_S)

# Fitted on the recorded PX4 SITL identification flight (PX4 main of 2025-07-24, SIH, stock
# parameters, MC_ROLL_P 4; tests/data/README.md) by ``gcs identify
# tests/data/px4_identification.npz --models first-order,sqrt-no-ff``: PX4 has no square-root
# shaping, but the same structure without the rate feed-forward (PX4 takes the attitude and
# ignores the body rates when both are given) fits its recorded ATTITUDE best of the models tried:
# 11.3 % over all blocks (12-13 % on the doublets, 10-12 % on the chirps) against 13.5 % for the
# best first order (0.200 s, 34 ms) (docs/identification.md).  Its attitude-loop stage fitted to
# nothing (T_r 1.5e-9 s; its P 5.7 then acts on nothing), so it is off.
PX4_INPUT_TC_S = 0.1868
PX4_ACCEL_MAX_RAD_S2 = 8.881
PX4_LATENCY_S = 0.0309
PX4_RESPONSE = ResponseParams(PX4_INPUT_TC_S, PX4_ACCEL_MAX_RAD_S2, 0.0, 0.0, PX4_LATENCY_S, rate_feedforward=False)
#: Where ``gcs identify`` starts the fit without feed-forward (a PX4-like guess: T 0.2 s, MC_ROLL_P 4).
PX4_GUESS = ResponseParams(0.2, 10.0, 4.0, 0.03, 0.0, rate_feedforward=False)

# PX4's attitude as its P loop around a delayed rate loop (docs/paper-notes.md B8), fitted on the received
# setpoints and ATTITUDE of two flights of PX4's own SITL (main of 2025-06-10, SIH, stock MC_ROLL_P 6.5) through
# link --uplink-delay 0.1: P 5.5-6.5 1/s, d 0.08-0.10 s, 0.19-0.21 s from the ground's send to the attitude it
# sees; the roll and pitch left 0.13-0.26 deg RMS of 4.5-7 deg (docs/robust.md).  The latency here is that
# total less the link's 0.1 s and the ATTITUDE stream's 13 ms.
PX4_CASCADE_P_PER_S = 6.0
PX4_CASCADE_RATE_DELAY_S = 0.09
PX4_CASCADE_LATENCY_S = 0.087
PX4_CASCADE_RESPONSE = ResponseParams(1.0 / PX4_CASCADE_P_PER_S, latency_s=PX4_CASCADE_LATENCY_S,
                                      rate_feedforward=False, rate_delay_s=PX4_CASCADE_RATE_DELAY_S)

#: ``--attitude-response NAME`` -> the model.  ``paper``: none; ``ardupilot`` and ``px4``: the
#: models fitted above; ``ardupilot-first-order`` and ``px4-first-order``: the former presets,
#: first-order lags of ArduCopter's default ATC_INPUT_TC = 0.15 s and of 1/MC_ROLL_P = 1/6.5 s
#: (what ``gcs compare``'s ardupilot conditions and the compiled engine model).
ATTITUDE_RESPONSE_MODELS = {
    "paper": ResponseParams(0.0),
    "ardupilot": ARDUPILOT_RESPONSE,
    "ardupilot-first-order": ResponseParams(0.15),
    "px4": PX4_RESPONSE,
    "px4-first-order": ResponseParams(1.0 / 6.5),
    "px4-cascade": PX4_CASCADE_RESPONSE,
}


def sqrt_controller(error: float, p: float, second_ord_lim: float, dt: float) -> float:
    """ArduPilot's ``sqrt_controller`` (AP_Math/control.cpp): P near zero, sqrt(2 a e) beyond (leaf).

    Parameters
    ----------
    error : float
        Error [rad] (any unit; the output is that unit per second).
    p : float
        Linear gain [1/s].
    second_ord_lim : float
        Acceleration limit [rad/s^2]; <= 0: the linear law alone.
    dt : float
        Step [s]; the output is clamped so that one step does not overshoot the error.
    """
    if second_ord_lim <= 0.0:
        rate = error * p
    elif p == 0.0:
        rate = math.copysign(math.sqrt(2.0 * second_ord_lim * abs(error)), error)
    else:
        linear_dist = second_ord_lim / (p * p)
        if error > linear_dist:
            rate = math.sqrt(2.0 * second_ord_lim * (error - 0.5 * linear_dist))
        elif error < -linear_dist:
            rate = -math.sqrt(2.0 * second_ord_lim * (-error - 0.5 * linear_dist))
        else:
            rate = error * p
    if dt > 0.0:
        lim = abs(error) / dt
        rate = -lim if rate < -lim else lim if rate > lim else rate
    return rate


def response_step(axis_state: tuple, desired: float, ff_rate: float, new_setpoint: bool,
                  params: ResponseParams, dt: float) -> tuple:
    """One step of one axis of the model (leaf).

    Parameters
    ----------
    axis_state : tuple
        (theta_d, theta_t, w_t, theta, w): the setpoint advanced by its rate, the shaped target and
        its rate, the modelled attitude and its rate [rad, rad/s].
    desired : float
        The latest received setpoint angle [rad].
    ff_rate : float
        Its rate feed-forward [rad/s] (0 when the setpoint carries none).
    new_setpoint : bool
        True on the first step after ``desired`` arrived (it replaces theta_d).
    params : ResponseParams
    dt : float
        Step [s].

    Returns
    -------
    tuple
        (new axis_state, angle, rate, acceleration) of the modelled attitude [rad, rad/s, rad/s^2].
    """
    th_d, th_t, w_t, th, w = axis_state
    if new_setpoint:
        th_d = desired
    accel_max = params.accel_max_rad_s2
    err = math.atan2(math.sin(th_d - th_t), math.cos(th_d - th_t))
    w_des = ff_rate + sqrt_controller(err, 1.0 / max(params.input_tc_s, 0.01), accel_max, dt)
    if accel_max > 0.0:
        step = accel_max * dt
        w_des = w_t - step if w_des < w_t - step else w_t + step if w_des > w_t + step else w_des
    w_t_old = w_t
    w_t = w_des
    th_t += w_t * dt
    th_d += ff_rate * dt
    if params.rate_tc_s <= 0.0:
        return (th_d, th_t, w_t, th_t, w_t), th_t, w_t, (w_t - w_t_old) / dt
    loop_accel = min(max(0.5 * accel_max, _ACCEL_LOOP_MIN), _ACCEL_LOOP_MAX) if accel_max > 0.0 else 0.0
    w_cmd = w_t + sqrt_controller(th_t - th, params.angle_p, loop_accel, dt)
    acc = (w_cmd - w) / params.rate_tc_s
    if dt >= params.rate_tc_s:  # the step is slower than the rate loop: it follows at once
        acc = (w_cmd - w) / dt
    w += acc * dt
    th += w * dt
    return (th_d, th_t, w_t, th, w), th, w, acc


@dataclass
class SqrtShaping:
    """:func:`response_step` on roll and pitch ahead of the eq. (3) loop (the ``apply`` of FirstOrderShaping).

    The model sees each setpoint ``latency_s`` late (a delay line of whole steps): the recorded
    vehicle's own latency from setpoint to attitude.  Yaw passes through unshaped and undelayed.

    Attributes
    ----------
    params : ResponseParams
        Roll's (and pitch's unless ``pitch_params`` is given); its ``latency_s`` is the line's.
    pitch_params : ResponseParams or None
    """

    params: ResponseParams
    pitch_params: ResponseParams | None = None
    axes: list = field(default_factory=lambda: [(0.0,) * 5, (0.0,) * 5])
    shaped_target: tuple[float, float] = (0.0, 0.0)
    _line: deque = field(default_factory=deque)
    _last_input: tuple | None = None

    def reset(self, roll: float = 0.0, pitch: float = 0.0) -> None:
        """Start from a level (or given) attitude at rest, nothing in the delay line."""
        self.axes = [(roll, roll, 0.0, roll, 0.0), (pitch, pitch, 0.0, pitch, 0.0)]
        self.shaped_target = (roll, pitch)
        self._line.clear()
        self._last_input = None

    def apply(self, dt: float, reference: AttitudeReference) -> AttitudeReference:
        """Advance the model by ``dt`` [s] toward ``reference`` and return the reference for eq. (3)."""
        target = reference.target
        if target is None:
            return reference
        given = target.euler_rates if self.params.rate_feedforward else None
        ff = tuple(0.0 if given is None or given[i] is None else float(given[i]) for i in range(2))  # type: ignore
        # a new setpoint: a new arrival, or new angles (the SITL's own hold rewrites them in place)
        inp = (reference.received_at, reference.angles[0], reference.angles[1], ff)
        steps = int(round(self.params.latency_s / dt)) if dt > 0.0 else 0
        if steps > 0:
            self._line.append(inp)
            inp = self._line.popleft() if len(self._line) > steps else self._line[0]
        new = self._last_input is None or inp[:3] != self._last_input[:3]
        self._last_input = inp
        out_a, out_r, out_c = [0.0, 0.0], [0.0, 0.0], [0.0, 0.0]
        axis_params = (self.params, self.params if self.pitch_params is None else self.pitch_params)
        for i in range(2):
            self.axes[i], out_a[i], out_r[i], out_c[i] = response_step(
                self.axes[i], inp[1 + i], inp[3][i], new, axis_params[i], dt)
        self.shaped_target = (self.axes[0][1], self.axes[1][1])
        return AttitudeReference(
            gap_s=reference.gap_s, target=target, received_at=reference.received_at,
            angles=(out_a[0], out_a[1], reference.angles[2]),
            rates=(out_r[0], out_r[1], reference.rates[2]),
            accels=(out_c[0], out_c[1], reference.accels[2]),
        )


@dataclass
class CascadeShaping:
    """PX4's attitude as a P loop around a delayed rate loop, ahead of the eq. (3) loop (docs/paper-notes.md B8).

    Per axis theta'(t) = P (theta_sp(t - d) - theta(t - d)): the rate the P loop asks at t - d is the rate
    flown at t.  The setpoints reach the loop ``latency_s`` late (a delay line of whole steps, as in
    :class:`SqrtShaping`); the body-rate feed-forward is not used (PX4 ignores it next to an attitude).  Yaw
    passes through.  Explicit Euler at the vehicle's step; ``d`` and the latency are rounded to whole steps.

    Attributes
    ----------
    p_per_s : float
        P [1/s] (MC_ROLL_P = MC_PITCH_P).
    rate_delay_s : float
        d [s].
    latency_s : float
    """

    p_per_s: float
    rate_delay_s: float
    latency_s: float = 0.0
    angles: tuple[float, float] = (0.0, 0.0)
    rates: tuple[float, float] = (0.0, 0.0)
    _line: deque = field(default_factory=deque)  # setpoints (roll, pitch) on their way to the P loop
    _asked: deque = field(default_factory=deque)  # the rates the P loop asked, on their way to the rate loop

    def reset(self, roll: float = 0.0, pitch: float = 0.0) -> None:
        """Start from a level (or given) attitude at rest, nothing in the delay lines."""
        self.angles = (roll, pitch)
        self.rates = (0.0, 0.0)
        self._line.clear()
        self._asked.clear()

    def apply(self, dt: float, reference: AttitudeReference) -> AttitudeReference:
        """Advance the cascade by ``dt`` [s] toward ``reference`` and return the reference for eq. (3)."""
        if reference.target is None or dt <= 0.0:
            return reference
        setpoint = (reference.angles[0], reference.angles[1])
        steps = int(round(self.latency_s / dt))
        if steps > 0:
            self._line.append(setpoint)
            setpoint = self._line.popleft() if len(self._line) > steps else self._line[0]
        p = self.p_per_s
        self._asked.append((p * (setpoint[0] - self.angles[0]), p * (setpoint[1] - self.angles[1])))
        n = int(round(self.rate_delay_s / dt))
        rates = self._asked.popleft() if len(self._asked) > n else (0.0, 0.0)
        accels = ((rates[0] - self.rates[0]) / dt, (rates[1] - self.rates[1]) / dt)
        self.angles = (self.angles[0] + rates[0] * dt, self.angles[1] + rates[1] * dt)
        self.rates = rates
        return AttitudeReference(
            gap_s=reference.gap_s, target=reference.target, received_at=reference.received_at,
            angles=(self.angles[0], self.angles[1], reference.angles[2]),
            rates=(rates[0], rates[1], reference.rates[2]),
            accels=(accels[0], accels[1], reference.accels[2]),
        )


def make_shaping(params: ResponseParams) -> FirstOrderShaping | SqrtShaping | CascadeShaping:
    """The attitude-response stage of ``params``: the first-order lag when it is one, the cascade when it has a
    rate delay, else :class:`SqrtShaping`."""
    if params.rate_delay_s > 0.0 and params.input_tc_s > 0.0:
        return CascadeShaping(1.0 / params.input_tc_s, params.rate_delay_s, params.latency_s)
    if params.input_tc_s <= 0.0 or params.first_order:
        return FirstOrderShaping(params.input_tc_s)
    return SqrtShaping(params)


def roll_pitch_shaping(input_tc_s: float, accel_max_rad_s2: tuple[float, float], angle_p: tuple[float, float],
                       rate_tc_s: float, latency_s: float = 0.0, rate_feedforward: bool = True,
                       rate_delay_s: float = 0.0) -> FirstOrderShaping | SqrtShaping | CascadeShaping:
    """The stage of the SITL's parameters (ATC_INPUT_TC, ATC_ACCEL_R/P_MAX, ATC_ANG_RLL/PIT_P, SIM_ATT_RATE_TC,
    SIM_ATT_LATENCY, SIM_ATT_RATE_DLY).

    Zero acceleration limits, rate time constant and latency: the first-order lag of ``input_tc_s`` (0: none);
    a rate delay: :class:`CascadeShaping` with P = 1 / ``input_tc_s``.
    """
    if rate_delay_s > 0.0 and input_tc_s > 0.0:
        return CascadeShaping(1.0 / input_tc_s, rate_delay_s, latency_s)
    roll = ResponseParams(input_tc_s, accel_max_rad_s2[0], angle_p[0], rate_tc_s, latency_s, rate_feedforward)
    pitch = ResponseParams(input_tc_s, accel_max_rad_s2[1], angle_p[1], rate_tc_s, latency_s, rate_feedforward)
    if input_tc_s <= 0.0 or (roll.first_order and pitch.first_order):
        return FirstOrderShaping(input_tc_s)
    return SqrtShaping(roll, pitch)


def simulate_axis(params: ResponseParams, t_cmd, cmd, ff, t_out, delay_s: float,
                  dt: float = ARDUCOPTER_LOOP_DT_S, target: bool = False):
    """The model's attitude (or shaped target) on one axis for a recorded setpoint sequence.

    Parameters
    ----------
    params : ResponseParams
    t_cmd : (N,) array
        Send times of the setpoints [s] (increasing).
    cmd, ff : (N,) arrays
        Their angle [rad] and rate feed-forward [rad/s] on this axis.
    t_out : (M,) array
        Times at which to return the model [s], within [t_cmd[0], t_cmd[-1] + delay_s + 1].
    delay_s : float
        Setpoints arrive this long after their send time [s] (the model's own ``latency_s`` adds to it).
    dt : float
        The model's step [s] (ArduCopter's 400 Hz by default).
    target : bool
        Return the shaped target theta_t (ATTITUDE_TARGET) instead of the attitude theta.

    Returns
    -------
    (M,) array
        Linearly interpolated between steps [rad].  The model starts at rest at ``cmd[0]``.
    """
    import numpy as np  # offline use only: the 1 kHz loop does without numpy

    delay_s = delay_s + params.latency_s
    if params.rate_delay_s > 0.0 and params.input_tc_s > 0.0:
        return cascade_axis(1.0 / params.input_tc_s, params.rate_delay_s, t_cmd, cmd, t_out, delay_s, dt)
    if not params.rate_feedforward:
        ff = np.zeros(len(cmd))
    grid = np.arange(t_cmd[0] + delay_s, max(t_out[-1], t_cmd[0] + delay_s) + 2.0 * dt, dt)
    idx = np.clip(np.searchsorted(t_cmd + delay_s, grid, side="right") - 1, 0, len(t_cmd) - 1)
    state = (float(cmd[0]),) * 2 + (0.0, float(cmd[0]), 0.0)
    out = np.empty(len(grid))
    last = -1
    which = 1 if target else 3
    for k, i in enumerate(idx):
        state, *_ = response_step(state, float(cmd[i]), float(ff[i]), i != last, params, dt)
        last = i
        out[k] = state[which]
    return np.interp(t_out, grid, out)


def cascade_axis(p_per_s: float, rate_delay_s: float, t_cmd, cmd, t_out, delay_s: float,
                 dt: float = ARDUCOPTER_LOOP_DT_S):
    """:class:`CascadeShaping` on one axis for a recorded setpoint sequence (the fit's fast path).

    theta[k+1] = theta[k] + dt * P (sp[k - n] - theta[k - n]) with n = ``rate_delay_s / dt``: the same
    recurrence as :meth:`CascadeShaping.apply`, the delay interpolated between whole steps so that a fit
    sees a smooth cost.  Setpoints take effect ``delay_s`` after their send time ``t_cmd`` [s]; the model
    starts at rest at ``cmd[0]`` [rad]; returned at ``t_out`` [s], linearly interpolated [rad].
    """
    import numpy as np

    grid = np.arange(t_cmd[0] + delay_s, max(t_out[-1], t_cmd[0] + delay_s) + 2.0 * dt, dt)
    sp = np.asarray(cmd, dtype=float)[np.clip(np.searchsorted(t_cmd + delay_s, grid, side="right") - 1, 0,
                                              len(t_cmd) - 1)].tolist()
    steps = rate_delay_s / dt
    n = int(steps)
    w = steps - n  # weight of the older of the two asked rates
    th = sp[0]
    out = [0.0] * len(grid)
    asked = [0.0] * len(grid)
    step = dt * p_per_s
    for k in range(len(grid)):
        asked[k] = sp[k] - th
        j = k - n
        rate = ((1.0 - w) * asked[j] + (w * asked[j - 1] if j >= 1 else 0.0)) if j >= 0 else 0.0
        th += step * rate
        out[k] = th
    return np.interp(t_out, grid, np.asarray(out))


class Airframe(NamedTuple):
    """The airframe that goes with an attitude-response preset (beyond eq. 1; docs/robust.md).

    Attributes
    ----------
    drag_per_s : float
        Linear air drag c [1/s] (docs/paper-notes.md B6).
    mass_error : float
        True mass = nominal x (1 + F) (SIM_MASS_ERR): the vehicle reports the nominal hover thrust
        (MOT_THST_HOVER, MPC_THR_HOVER) but needs nominal x (1 + F).
    clock_drift : float
        The vehicle clock's rate error (SIM_CLK_DRIFT): its stamps run (1 + F) times true time.
    arming_delay_s : float
        No thrust this long after arming, then the spool-up (SIM_ARM_DELAY; ArduCopter's 2 s) [s].
    """

    drag_per_s: float
    mass_error: float
    clock_drift: float = 0.0
    arming_delay_s: float = 0.0


#: The airframe of each preset (``--plant-drag`` and ``--mass-error`` defaults), fitted on the recorded
#: real flights (docs/robust.md).  Drag by :func:`gcs.control.identification.fit_translational_drag` on the
#: recorded ground-station flights (tests/data/drag_flights.npz): ardupilot 0.255 1/s (ArduPilot's SITL
#: multicopter frame has momentum drag, libraries/SITL/SIM_Motor.cpp, linear in the airspeed: 0.245 1/s at
#: hover from its formula), px4 0.957 1/s (PX4 SIH's D = -SIH_KDV v, SIH_KDV = 1 N s/m on SIH_MASS = 1 kg:
#: 1.0 1/s; src/modules/simulation/simulator_sih/sih.cpp).  Hover: the identification flights' thrust fit
#: (docs/identification.md) against the hover thrust the vehicle reported: ArduCopter hovered at 0.369 while
#: its MOT_THST_HOVER said 0.39 (0.369 / 0.39 - 1 = -0.054), PX4 at 0.496 with MPC_THR_HOVER 0.5 (-0.008).
#: Clock: PX4's SITL stamps ran 1.7 % slow against the ground's clock in every recorded PX4 flight (a line
#: through time_boot_ms against the arrival times: slope 1.0173 of arrival per stamp, tests/data/drag_flights.npz);
#: ArduCopter's kept the ground's rate (1.0001).  Motor start: ArduCopter gives no thrust for ARMING_DELAY_SEC
#: (2 s, ArduCopter/config.h) after arming and spools up for MOT_SPOOL_TIME after it; its recorded flights,
#: whose missions began at arming, left the ground 1.6 s in, at 0.48 thrust (hover 0.37).
AIRFRAMES = {"ardupilot": Airframe(0.255, -0.054, 0.0, 2.0), "px4": Airframe(0.957, -0.008, 1.0 / 1.0173 - 1.0)}
AIRFRAMES["px4-cascade"] = AIRFRAMES["px4"]  # the same SIH airframe, the cascade's attitude
#: The presets' drag alone (what the ground's --robust prior must equal; tests/test_robust.py).
AIRFRAME_DRAG_PER_S = {name: a.drag_per_s for name, a in AIRFRAMES.items()}
