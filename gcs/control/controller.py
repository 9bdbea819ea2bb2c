"""The ground-side control loop: predictor + eq. (15) + command shaping.

:class:`GroundController` is the one object that both the offline simulator
and the real-time MAVLink ground station call once per tick with an explicit
time and a measured reduced state; it returns the :class:`AttitudeCommand`
to send.  No clocks, no I/O.

Schemes
-------
``paper``  eq. (7) predictor feeding eq. (15) with a_d = s_d(t + tau).
``fsa``    open-loop prediction over the stored inputs (no error injection).
``none``   eq. (15) fed the measured state with a_d = s_d(t): the delay ignored.
``ideal``  as ``none``; the simulator runs the plant with no delay (lower bound).
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field, replace

from gcs.control.backstepping import (
    ASSUMPTION5_MARGIN_M_S2,
    BacksteppingGains,
    ControlOutput,
    backstepping_control,
)
from gcs.control.predictor import OpenLoopPredictor, StatePredictor, drag_compensated_bias
from gcs.control.reduced_model import GRAVITY_M_S2, attitude_from_inputs, inputs_from_attitude
from gcs.control.stability import (
    check_bias_gains,
    check_innovation_filter,
    check_predictor_gains,
    default_bias_gain,
    default_drag_gain,
    paper_predictor_gain,
)
from gcs.control.trajectory import LemniscateMission
from gcs.control.velocity_offset import VelocityOffsetObserver, trimmed_attitude

SCHEMES = ("paper", "fsa", "none", "ideal")
#: Cut-off of the low-pass on the backward difference's remainder over the analytic rate (blend_rates) [Hz].
RATE_BLEND_HZ = 2.0
YAW_MODES = ("paper", "desired")


#: How fast :meth:`GroundController.steer_horizon` moves the horizon [s per s], and the change of target below
#: which it keeps the one it has [s] (the measured round trip's follow-up uses the same 3 ms).
HORIZON_SLEW_S_PER_S = 0.01
HORIZON_DEADBAND_S = 0.003


@dataclass(frozen=True)
class SafetyLimits:
    """Explicit limits of the ground station (docs/paper-notes.md C6), reported when they act.

    Attributes
    ----------
    max_tilt_rad : float
        Largest commanded |roll| and |pitch| [rad].
    max_up_accel_m_s2 : float
        Largest upward acceleration command, -nu_z [m/s^2].
    """

    max_tilt_rad: float = math.radians(35.0)
    max_up_accel_m_s2: float = 0.8 * GRAVITY_M_S2


@dataclass(frozen=True)
class ControllerConfig:
    """Settings of :class:`GroundController` (paper defaults, Section 5.1).

    Attributes
    ----------
    scheme : str
        One of ``SCHEMES``.
    tau : float
        Known input delay and prediction horizon [s].
    predictor_gains : tuple of 8 floats or None
        k_1..k_8 [1/s]; None means the paper's k_i = e^-1 / tau.
    gains : BacksteppingGains
        b_i, c_i of eq. (15).
    yaw_mode : str
        ``paper``: nu_psi travels as a yaw acceleration (offline only);
        ``desired``: the vehicle gets the heading psi_d(t + tau) and its rate
        (docs/paper-notes.md C7).
    limits : SafetyLimits
    gravity : float
    estimate_bias : bool
        Beyond the paper: estimate a constant acceleration bias per channel in
        the predictor and cancel it in the law (``paper`` scheme only).
    bias_gains : tuple of 4 floats or None
        l for (z, psi, x, y); None means :func:`gcs.control.stability.default_bias_gain`.
    attitude_lag_s : float
        Beyond the paper: the autopilot's first-order roll/pitch lag T [s]
        (ArduCopter: ATC_INPUT_TC = 0.15).  The predictor integrates the lag
        and the commanded angles lead the law's by T d/dt (the lag's inverse),
        so the lagged attitude is the law's (``paper`` scheme only).
    measurement_filter_hz : float
        Beyond the paper: cut-off [Hz] of a critically damped low-pass on the
        predictor's injected measurement error (noise robustness; ``paper``
        scheme only; checked by :func:`gcs.control.stability.check_innovation_filter`).
        0 (default) is the paper's predictor.
    drag_per_s : float
        Beyond the paper (docs/paper-notes.md B6): the vehicle's linear air drag c [1/s], in the
        predictor's acceleration rows and cancelled by the law (``paper`` scheme only); with
        ``estimate_drag`` the estimate's start value.  0 (default): eq. (7) and (15) as published.
    estimate_drag : bool
        Beyond the paper: estimate c online from the predictor's velocity error
        (:func:`gcs.control.predictor.drag_estimate_step`).
    drag_gain : float or None
        gamma [1/m^2] of the drag estimate; None: :func:`default_drag_gain`.
    vehicle_latency_s : float
        Beyond the paper: the vehicle's own delay from a setpoint's arrival to its effect [s];
        where the link's delay is measured (``--measure-delay``) the horizon is the measured
        round trip plus this (:meth:`measured_horizon`).  0 (default): the round trip alone.
    velocity_offset_hz : float
        Beyond the paper (docs/paper-notes.md B7): bandwidth [Hz] of an observer of the measured
        velocity's offset from the measured position's rate, removed before the predictor sees it
        (:mod:`gcs.control.velocity_offset`; ``paper`` scheme only).  0 (default): eq. (7) gets the
        velocity as measured.
    velocity_map : bool
        Beyond the paper (B7): the observer also estimates how the measured position moves against the measured
        horizontal velocity, a scale and a rotation (:func:`gcs.control.velocity_offset.velocity_map_step`), and
        the predictor gets the velocity so mapped.  Without the observer (``velocity_offset_hz`` 0) it does nothing.
    cascade_p_per_s, cascade_delay_s : float
        Beyond the paper (docs/paper-notes.md B8): the autopilot's roll and pitch as a P loop of gain P
        [1/s] around a rate loop that acts d [s] late, theta'(t) = P (theta_sp(t - d) - theta(t - d))
        (PX4's MC_ROLL_P / MC_PITCH_P around its rate controller).  The ground sends
        theta_sp(s) = theta_d(s - d) + theta_d'(s) / P, which makes theta(t) = theta_d(t - d) exactly, and
        the measured horizon gets d (:meth:`measured_horizon`).  Exclusive with ``attitude_lag_s``.
        0 (default): none.
    estimate_horizon : bool
        Beyond the paper (docs/paper-notes.md B9): measure the horizon in flight as the delay from the sent
        attitude to the vehicle's (:mod:`gcs.control.echo_delay`, through the modelled attitude lag), and fly
        with it once the attitude has moved enough to tell; until then the horizon is as given (or
        :meth:`measured_horizon`).  Not with a cascade (``cascade_p_per_s``).  False (default): as given.
    """

    scheme: str = "paper"
    tau: float = 0.1
    predictor_gains: tuple[float, ...] | None = None
    gains: BacksteppingGains = field(default_factory=BacksteppingGains)
    yaw_mode: str = "paper"
    limits: SafetyLimits = field(default_factory=SafetyLimits)
    gravity: float = GRAVITY_M_S2
    estimate_bias: bool = False
    bias_gains: tuple[float, ...] | None = None
    attitude_lag_s: float = 0.0
    measurement_filter_hz: float = 0.0
    drag_per_s: float = 0.0
    estimate_drag: bool = False
    drag_gain: float | None = None
    vehicle_latency_s: float = 0.0
    velocity_offset_hz: float = 0.0
    velocity_map: bool = False
    cascade_p_per_s: float = 0.0
    cascade_delay_s: float = 0.0
    estimate_horizon: bool = False

    def __post_init__(self) -> None:
        if self.scheme not in SCHEMES:
            raise ValueError(f"unknown scheme {self.scheme!r}; choose one of {', '.join(SCHEMES)}")
        if self.yaw_mode not in YAW_MODES:
            raise ValueError(f"unknown yaw mode {self.yaw_mode!r}; choose one of {', '.join(YAW_MODES)}")
        if not (self.tau >= 0.0 and math.isfinite(self.tau)):
            raise ValueError(f"tau must be a finite delay >= 0 s, got {self.tau}")
        if not (0.0 <= self.attitude_lag_s < 2.0):
            raise ValueError(f"attitude lag must be in [0, 2) s, got {self.attitude_lag_s}")
        if not (0.0 <= self.vehicle_latency_s < 1.0):
            raise ValueError(f"vehicle latency must be in [0, 1) s, got {self.vehicle_latency_s}")
        if not (0.0 <= self.drag_per_s < 100.0):
            raise ValueError(f"drag must be in [0, 100) 1/s, got {self.drag_per_s}")
        if self.drag_gain is not None and not (self.drag_gain >= 0.0 and math.isfinite(self.drag_gain)):
            raise ValueError(f"drag gain must be a finite number >= 0, got {self.drag_gain}")
        if not (self.measurement_filter_hz >= 0.0 and math.isfinite(self.measurement_filter_hz)):
            raise ValueError(f"measurement filter cut-off must be >= 0 Hz, got {self.measurement_filter_hz}")
        if not (self.cascade_p_per_s >= 0.0 and math.isfinite(self.cascade_p_per_s)
                and 0.0 <= self.cascade_delay_s < 0.5):
            raise ValueError(f"attitude cascade needs P >= 0 1/s and 0 <= d < 0.5 s, got "
                             f"{self.cascade_p_per_s}, {self.cascade_delay_s}")
        if self.cascade_p_per_s > 0.0 and self.attitude_lag_s > 0.0:
            raise ValueError("an attitude cascade and a first-order attitude lag exclude each other")
        if not (0.0 <= self.velocity_offset_hz <= 2.0):
            raise ValueError(f"velocity offset bandwidth must be in [0, 2] Hz, got {self.velocity_offset_hz}")
        if self.uses_predictor:
            check_predictor_gains(self.tau, self.resolved_predictor_gains)
            if self.estimate_bias:
                k = self.resolved_predictor_gains
                check_bias_gains(self.tau, (k[2], k[3], k[6], k[7]), self.resolved_bias_gains)
            if self.measurement_filter_hz > 0.0:
                check_innovation_filter(
                    self.tau, self.resolved_predictor_gains, self.measurement_filter_hz, self.resolved_bias_gains
                )

    @property
    def resolved_bias_gains(self) -> tuple[float, ...] | None:
        """l for (z, psi, x, y), or None without bias estimation."""
        if not (self.estimate_bias and self.uses_predictor):
            return None
        if self.bias_gains is not None:
            return tuple(self.bias_gains)
        k = self.resolved_predictor_gains
        return tuple(default_bias_gain(v) for v in (k[2], k[3], k[6], k[7]))

    def measured_horizon(self, round_trip_s: float) -> float:
        """The horizon for a measured round trip [s]: it plus the vehicle's own latency and its cascade's delay."""
        return round_trip_s + self.vehicle_latency_s + self.cascade_delay_s

    @property
    def measures_echo_delay(self) -> bool:
        """The horizon is measured in flight from the attitude's echo (``estimate_horizon``, B9)."""
        return self.estimate_horizon and self.uses_predictor and not self.cascade_p_per_s > 0.0

    @property
    def blends_rates(self) -> bool:
        """The rate feed-forward is :func:`blend_rates`'s (the analytic rate plus a low-passed remainder).

        With the eq. (7) predictor, no lead of a modelled attitude lag, and not the bias state without the
        drag model.  Not the analytic rate alone: on ArduPilot's own ArduCopter SITL (it integrates the
        rate it is sent) the paper's scheme tracked at 68.8 mm with it against 62.4 mm with the backward
        difference, and with the bias state the calibrated ArduPilot emulator went to 1.0 m.  With the bias
        state alone even the blend failed on ArduCopter's SITL (198 mm, 54 deg, at 40 s; 19.0 mm with the
        difference), so it keeps the difference, as do ``fsa``, ``none``, ``ideal`` and the lead
        (docs/noise.md).
        """
        return (self.uses_predictor and not (self.attitude_lag_s > 0.0) and not (self.cascade_p_per_s > 0.0)
                and (self.models_drag or not self.estimate_bias))

    @property
    def resolved_drag_gain(self) -> float:
        """gamma of the online drag estimate (0: c fixed, or no predictor)."""
        if not (self.estimate_drag and self.uses_predictor):
            return 0.0
        if self.drag_gain is not None:
            return float(self.drag_gain)
        return default_drag_gain(self.resolved_predictor_gains[6])

    @property
    def models_drag(self) -> bool:
        """True when the predictor and the law carry a drag term (fixed or estimated)."""
        return self.uses_predictor and (self.drag_per_s > 0.0 or self.estimate_drag)

    @property
    def uses_predictor(self) -> bool:
        """True for the eq. (7) predictor scheme."""
        return self.scheme == "paper" and self.tau > 0.0

    @property
    def resolved_predictor_gains(self) -> tuple[float, ...]:
        """k_1..k_8 with the paper's default filled in."""
        if self.predictor_gains is not None:
            return tuple(self.predictor_gains)
        if self.tau <= 0.0:
            return (1.0,) * 8
        return (paper_predictor_gain(self.tau),) * 8

    @property
    def horizon(self) -> float:
        """How far ahead the controller looks (0 for ``none`` and ``ideal``)."""
        return self.tau if self.scheme in ("paper", "fsa") else 0.0


@dataclass(frozen=True)
class AttitudeCommand:
    """What the ground sends for one tick (Euler form; NED; radians).

    Attributes
    ----------
    roll, pitch : float
        phi_d, theta_d from eq. (4) [rad].
    yaw : float
        Heading target [rad].
    roll_rate, pitch_rate, yaw_rate : float
        Euler-rate feed-forward [rad/s].
    thrust_accel : float
        nu_z [m/s^2] (level thrust m (g - nu_z); the vehicle tilt-compensates, eq. 2).
    yaw_accel : float or None
        nu_psi [rad/s^2] in ``paper`` yaw mode, else None.
    """

    roll: float
    pitch: float
    yaw: float
    roll_rate: float
    pitch_rate: float
    yaw_rate: float
    thrust_accel: float
    yaw_accel: float | None


@dataclass(frozen=True)
class ControllerStep:
    """Everything one tick computed (for logs and figures)."""

    t: float
    command: AttitudeCommand
    control: ControlOutput
    fed_state: tuple[float, ...]
    desired_now: tuple[float, float, float, float]
    desired_future: tuple[float, float, float, float]
    tilt_limited: bool
    thrust_limited: bool


@dataclass
class GroundController:
    """Predictor + backstepping + command shaping, one :meth:`update` per tick."""

    config: ControllerConfig
    mission: LemniscateMission = field(default_factory=LemniscateMission)
    predictor: StatePredictor | None = field(default=None, init=False)
    open_loop: OpenLoopPredictor | None = field(default=None, init=False)
    tilt_limit_count: int = field(default=0, init=False)
    thrust_limit_count: int = field(default=0, init=False)
    assumption5_count: int = field(default=0, init=False)
    _last_t: float | None = field(default=None, init=False)
    _last_u: tuple[tuple[float, float], tuple[float, float]] = field(default=((0.0, 0.0), (0.0, 0.0)), init=False)
    _last_angles: tuple[float, float] | None = field(default=None, init=False)
    _rate_remainder: tuple[float, float] = field(default=(0.0, 0.0), init=False)
    _law_history: deque = field(default_factory=deque, init=False)  # (t, nu_x, nu_y, nu_z) for the cascade's delay
    _last_law_angles: tuple[float, float] | None = field(default=None, init=False)  # the cascade lead's difference
    _lead_remainder: tuple[float, float] = field(default=(0.0, 0.0), init=False)
    velocity_offset: VelocityOffsetObserver | None = field(default=None, init=False)
    #: Where :meth:`steer_horizon` moves the horizon, at HORIZON_SLEW_S_PER_S (None: nowhere) [s].
    horizon_target_s: float | None = field(default=None, init=False)

    def __post_init__(self) -> None:
        cfg = self.config
        if cfg.uses_predictor and cfg.velocity_offset_hz > 0.0:
            self.velocity_offset = VelocityOffsetObserver(cfg.velocity_offset_hz, velocity_map=cfg.velocity_map)
        if cfg.uses_predictor:
            self.predictor = StatePredictor(
                cfg.tau,
                cfg.resolved_predictor_gains,
                cfg.gravity,
                bias_gains=cfg.resolved_bias_gains,
                attitude_lag_s=cfg.attitude_lag_s,
                innovation_filter_hz=cfg.measurement_filter_hz,
                drag_per_s=cfg.drag_per_s if cfg.models_drag else 0.0,
                drag_gain=cfg.resolved_drag_gain,
            )
        if cfg.scheme == "fsa":
            self.open_loop = OpenLoopPredictor(cfg.tau, cfg.gravity)

    @property
    def time_offset(self) -> float:
        """Mission time minus the time given to :meth:`update` (0 unless re-seeded)."""
        return 0.0

    def set_horizon(self, tau: float) -> None:
        """Change the delay the ground compensates (e.g. to the measured round trip).

        Predictor gains follow the paper's k = e^-1/tau unless they were set
        explicitly; either way Lemma 3 is checked again.  So do default bias
        gains (l = 0.4 k^2): the gains checked are the gains used.
        """
        cfg = replace(self.config, tau=tau)  # re-validates Lemma 3 (and the bias and filter conditions)
        self.config = cfg
        if self.predictor is not None:
            self.predictor.set_horizon(tau, cfg.resolved_predictor_gains)
            if cfg.resolved_bias_gains is not None:
                self.predictor.bias_gains = cfg.resolved_bias_gains
        if self.open_loop is not None:
            self.open_loop.tau = tau

    def steer_horizon(self, target_s: float) -> bool:
        """Move the horizon to ``target_s`` [s] gradually, at :data:`HORIZON_SLEW_S_PER_S` of the ticks' time.

        A step of the horizon moves the reference (evaluated at t + tau) and the prediction's meaning (the
        state tau ahead) at once; a step of 20 ms cost 10-20 mm on the calibrated ArduPilot emulator where the
        same change at this rate is followed by the predictor's injection.  The target is checked (Lemma 3,
        the bias and filter conditions) here, before the first step; each step is then checked again.
        Returns False (nothing changed) for a target within :data:`HORIZON_DEADBAND_S` of where the horizon is
        going already.
        """
        going = self.config.tau if self.horizon_target_s is None else self.horizon_target_s
        if abs(target_s - going) <= HORIZON_DEADBAND_S:
            return False
        replace(self.config, tau=target_s)  # raises on a horizon the conditions refuse
        self.horizon_target_s = target_s
        return True

    def _slew_horizon(self, dt: float) -> None:
        target, tau = self.horizon_target_s, self.config.tau
        step = HORIZON_SLEW_S_PER_S * dt
        if abs(target - tau) <= step:
            self.set_horizon(target)
            self.horizon_target_s = None
        else:
            self.set_horizon(tau + math.copysign(step, target - tau))

    def set_attitude_lag(self, lag_s: float) -> None:
        """Start modelling the autopilot's first-order attitude lag (e.g. once identified in flight)."""
        self.config = replace(self.config, attitude_lag_s=lag_s)
        if self.predictor is not None:
            self.predictor.attitude_lag_s = lag_s
            if self._last_angles is not None:
                self.predictor.attitude = list(self._last_angles)

    def reset(self, t: float, measured_state: Sequence[float], hover_u1: float = 0.0) -> None:
        """Seed the prediction from a measured state (start, or re-attach mid-flight)."""
        if self.velocity_offset is not None:
            self.velocity_offset.reset()
        if self.predictor is not None:
            self.predictor.reset(t, measured_state)
        self._last_t = t
        self._last_u = ((hover_u1, 0.0), (0.0, 0.0))
        self._last_angles = None
        self._rate_remainder = (0.0, 0.0)
        self._law_history.clear()
        self._last_law_angles = None
        self._lead_remainder = (0.0, 0.0)

    def update(self, t: float, measured_state: Sequence[float], measured_time: float | None = None) -> ControllerStep:
        """Run one tick at ground time t with the latest measurement.

        Parameters
        ----------
        t : float
            Mission time of this tick [s].
        measured_state : sequence of 8 floats
            (z, psi, dz, dpsi, x, y, dx, dy) as measured.
        measured_time : float, optional
            When the measurement was taken (default t).
        """
        cfg = self.config
        if self._last_t is None:
            self.reset(t, measured_state)
        dt = max(t - self._last_t, 0.0)
        t_m = t if measured_time is None else measured_time
        if self.horizon_target_s is not None:
            self._slew_horizon(dt)
        # advance the prediction to now with the input that was held since the last tick
        if self.predictor is not None:
            if dt > 0.0:
                self.predictor.step(dt, *self._last_u)
            if self.velocity_offset is not None:  # beyond the paper (B7): velocity consistent with position
                measured_state = self.velocity_offset.correct(t_m, measured_state)
            self.predictor.measure(t_m, measured_state)
            fed = list(self.predictor.predicted_state)
            corrections = self.predictor.rate_corrections()
        elif self.open_loop is not None:
            fed = self.open_loop.predict(t, measured_state, t_m)  # from the measurement's time
            corrections = ((0.0, 0.0), (0.0, 0.0))
        else:
            fed = list(measured_state)
            corrections = ((0.0, 0.0), (0.0, 0.0))
        horizon = cfg.horizon
        # a_d(t) = s_d(t + tau); the third derivative for the law's own derivative (the rate feed-forward)
        desired = self.mission.derivatives(t + horizon, order=3)
        bias = self.predictor.bias if self.predictor is not None and cfg.estimate_bias else None
        bias_dot = self._bias_rate() if bias is not None else None
        drag = 0.0
        if self.predictor is not None and cfg.models_drag:  # beyond the paper (B6): cancel the drag too
            drag = self.predictor.drag_per_s
            bias = drag_compensated_bias(bias or (0.0,) * 4, fed, drag)
        # with a modelled attitude lag the prediction accelerates as its attitude does (the law's derivative)
        lagged = self.predictor.lagged_horizontal_accel(self._last_u[0][0]) if self.predictor is not None else None
        control = backstepping_control(desired, fed, corrections, cfg.gains, cfg.gravity, bias,
                                       self._accel_corrections(), bias_dot, drag, lagged)
        if control.assumption5_violated:
            self.assumption5_count += 1
        command, u1, u2, tilt_lim, thrust_lim = self._shape(t, dt, control, desired, fed)
        observer = self.velocity_offset
        if observer is not None and observer.velocity_map:  # beyond the paper (B7): the measured position's
            roll, pitch, roll_rate, pitch_rate = trimmed_attitude(  # acceleration as the law's (u2 predicted)
                command.roll, command.pitch, command.roll_rate, command.pitch_rate, observer.scale,
                observer.rotation_rad)
            command = replace(command, roll=roll, pitch=pitch, roll_rate=roll_rate, pitch_rate=pitch_rate)
        if self.open_loop is not None:
            self.open_loop.record(t, u1, u2)
        self._last_u = (u1, u2)
        self._last_t = t
        now = self.mission.derivatives(t, order=0)[0]
        return ControllerStep(
            t=t,
            command=command,
            control=control,
            fed_state=tuple(fed),
            desired_now=tuple(now),
            desired_future=tuple(desired[0]),
            tilt_limited=tilt_lim,
            thrust_limited=thrust_lim,
        )

    def _bias_rate(self) -> tuple[float, float, float, float]:
        """d/dt of the bias estimate: l e_p(t - tau) on the velocity rows (docs/paper-notes.md B2)."""
        predictor = self.predictor
        if predictor is None or predictor.bias_gains is None:
            return (0.0, 0.0, 0.0, 0.0)
        lg, e = predictor.bias_gains, predictor.injection
        return (lg[0] * e[2], lg[1] * e[3], lg[2] * e[6], lg[3] * e[7])

    def _accel_corrections(self) -> tuple[float, float, float]:
        """K2 e_p2(t - tau) on z and K4 e_p4(t - tau) on (x, y): eq. (7)'s terms in a_p2', a_p4' (0 without it)."""
        if self.predictor is None:
            return (0.0, 0.0, 0.0)
        k, e = self.predictor.gains, self.predictor.injection
        return (k[2] * e[2], k[6] * e[6], k[7] * e[7])

    def _shape(self, t: float, dt: float, control: ControlOutput, desired: list[list[float]], fed: list[float]):
        cfg, lim = self.config, self.config.limits
        lead_s = cfg.attitude_lag_s if cfg.attitude_lag_s > 0.0 and cfg.uses_predictor else 0.0
        if cfg.cascade_p_per_s > 0.0 and cfg.uses_predictor:
            return self._shape_cascade(t, dt, control, desired, fed)
        last = self._last_angles
        nu_psi = control.u1[1]
        lead_roll_rate = lead_pitch_rate = 0.0
        if lead_s > 0.0:  # the lead's rate: the law's analytic derivative along the lag-aware prediction
            lead_roll_rate, lead_pitch_rate = attitude_rates_from_inputs(
                control.u2[0], control.u2[1], control.u2_dot[0], control.u2_dot[1])
        (nu_z, roll, pitch, roll_rate, pitch_rate, u2x, u2y, tilt_limited, thrust_limited) = shape_command(
            control.u1[0], control.u2[0], control.u2[1], dt,
            lim.max_up_accel_m_s2, lim.max_tilt_rad, cfg.gravity, lead_s, lead_roll_rate, lead_pitch_rate,
            last is not None, *(last or (0.0, 0.0)))  # the backward difference ...
        if cfg.blends_rates:  # ... and with the predictor, the analytic rate + its low-passed remainder
            roll_rate, pitch_rate, r0, r1 = blend_rates(
                roll_rate, pitch_rate, control.u2[0], control.u2[1], control.u2_dot[0], control.u2_dot[1],
                *self._rate_remainder, dt, RATE_BLEND_HZ, tilt_limited)
            self._rate_remainder = (r0, r1)
        command = self._command(roll, pitch, roll_rate, pitch_rate, nu_z, nu_psi, tilt_limited, thrust_limited,
                                desired, fed)
        return command, (nu_z, nu_psi), (u2x, u2y), tilt_limited, thrust_limited

    def _command(self, roll: float, pitch: float, roll_rate: float, pitch_rate: float, nu_z: float, nu_psi: float,
                 tilt_limited: bool, thrust_limited: bool, desired: list[list[float]],
                 fed: list[float]) -> AttitudeCommand:
        """The tick's AttitudeCommand (yaw by ``yaw_mode``); counts the limits, remembers the angles sent."""
        if tilt_limited:
            self.tilt_limit_count += 1
        if thrust_limited:
            self.thrust_limit_count += 1
        self._last_angles = (roll, pitch)
        if self.config.yaw_mode == "paper":
            yaw, yaw_rate, yaw_accel = fed[1], fed[3], nu_psi
        else:
            yaw, yaw_rate, yaw_accel = desired[0][3], desired[1][3], None
        return AttitudeCommand(roll, pitch, yaw, roll_rate, pitch_rate, yaw_rate, nu_z, yaw_accel)

    def _shape_cascade(self, t: float, dt: float, control: ControlOutput, desired: list[list[float]], fed: list[float]):
        """The command for a cascade autopilot (B8): theta_d(t - d) + theta_d'(t) / P sent, theta_d(t) predicted.

        The thrust goes out d late too: it reaches the vehicle without the rate loop's delay, and the prediction
        has every input act one horizon (round trip + latency + d) after the law computed it.
        """
        cfg, lim = self.config, self.config.limits
        history = self._law_history
        history.append((t, control.u2[0], control.u2[1], control.u1[0]))
        old_x, old_y, old_z = delayed_inputs(history, t, cfg.cascade_delay_s)
        # the lead's rate: the law's analytic derivative (eq. 7, the injection held) plus the low-passed remainder
        # of the law angles' difference (blend_rates): the analytic rate alone misses the injection's motion, a
        # third of the rate when the vehicle is not exactly the cascade, and its lead then diverged (docs/robust.md)
        law_roll, law_pitch = attitude_from_inputs(control.u2[0], control.u2[1])
        before = self._last_law_angles
        rate_roll, rate_pitch = attitude_rates_from_inputs(control.u2[0], control.u2[1], control.u2_dot[0],
                                                           control.u2_dot[1])
        if before is not None and dt > 0.0:
            rate_roll, rate_pitch, r0, r1 = blend_rates(
                (law_roll - before[0]) / dt, (law_pitch - before[1]) / dt, control.u2[0], control.u2[1],
                control.u2_dot[0], control.u2_dot[1], *self._lead_remainder, dt, RATE_BLEND_HZ, False)
            self._lead_remainder = (r0, r1)
        self._last_law_angles = (law_roll, law_pitch)
        last = self._last_angles
        (sent_z, roll, pitch, roll_rate, pitch_rate, _, _, tilt_limited, thrust_limited) = shape_command(
            old_z, old_x, old_y, dt, lim.max_up_accel_m_s2, lim.max_tilt_rad, cfg.gravity,
            1.0 / cfg.cascade_p_per_s, rate_roll, rate_pitch, last is not None, *(last or (0.0, 0.0)))
        nu_z = shape_command(control.u1[0], 0.0, 0.0, dt, lim.max_up_accel_m_s2, lim.max_tilt_rad, cfg.gravity,
                             0.0, 0.0, 0.0, False, 0.0, 0.0)[0]  # the law's thrust now, limited, for the prediction
        # what the prediction gets: the law's angles now (the vehicle flies them d later), within the tilt limit
        u2 = inputs_from_attitude(max(-lim.max_tilt_rad, min(lim.max_tilt_rad, law_roll)),
                                  max(-lim.max_tilt_rad, min(lim.max_tilt_rad, law_pitch)))
        nu_psi = control.u1[1]
        command = self._command(roll, pitch, roll_rate, pitch_rate, sent_z, nu_psi, tilt_limited, thrust_limited,
                                desired, fed)
        return command, (nu_z, nu_psi), u2, tilt_limited, thrust_limited


def attitude_rates_from_inputs(nu_x: float, nu_y: float, nu_x_dot: float, nu_y_dot: float) -> tuple:
    """d/dt of the eq. (4) angles from the inputs and their derivatives (leaf function: numba-compilable).

    theta_d = atan(nu_x), phi_d = atan(r) with r = nu_y / sqrt(1 + nu_x^2)::

        theta_d' = nu_x' / (1 + nu_x^2)
        r'       = (nu_y' - nu_y nu_x nu_x' / (1 + nu_x^2)) / sqrt(1 + nu_x^2),   phi_d' = r' / (1 + r^2)

    Returns
    -------
    tuple
        (phi_d', theta_d') [rad/s].
    """
    q = 1.0 + nu_x * nu_x
    root = math.sqrt(q)
    r = nu_y / root
    r_dot = (nu_y_dot - nu_y * nu_x * nu_x_dot / q) / root
    return r_dot / (1.0 + r * r), nu_x_dot / q


def blend_rates(diff_roll: float, diff_pitch: float, nu_x: float, nu_y: float, nu_x_dot: float, nu_y_dot: float,
                rem_roll: float, rem_pitch: float, dt: float, cutoff_hz: float, tilt_limited: bool) -> tuple:
    """The rate feed-forward sent: the analytic rate plus a low-passed remainder of the difference (leaf function).

    The analytic rate (:func:`attitude_rates_from_inputs` of u2 and u2') is the law's derivative along
    eq. (7) with the injected error held; the backward difference of the angles sent carries what it
    misses (the injected error's own motion, which an autopilot that integrates the rate it is sent,
    ArduCopter's input shaping, needs) and the measurement noise.  Sent: analytic + r, with
    r' = 2 pi f (difference - analytic - r) (first order, exact for the step): the remainder's slow part
    kept, its noise above f attenuated (docs/noise.md).  At the tilt limit the difference is sent and r
    restarts.

    Parameters
    ----------
    diff_roll, diff_pitch : float
        The backward difference of the angles sent [rad/s].
    nu_x, nu_y, nu_x_dot, nu_y_dot : float
        u2 of eq. (15) and its derivative [-, 1/s].
    rem_roll, rem_pitch : float
        r of the last tick [rad/s].
    dt : float
        Time since the last command [s].
    cutoff_hz : float
        f [Hz].
    tilt_limited : bool

    Returns
    -------
    tuple
        (roll rate, pitch rate, r_roll, r_pitch) [rad/s].
    """
    if tilt_limited or dt <= 0.0:
        return diff_roll, diff_pitch, 0.0, 0.0
    a_roll, a_pitch = attitude_rates_from_inputs(nu_x, nu_y, nu_x_dot, nu_y_dot)
    a = 1.0 - math.exp(-2.0 * math.pi * cutoff_hz * dt)
    rem_roll += a * ((diff_roll - a_roll) - rem_roll)
    rem_pitch += a * ((diff_pitch - a_pitch) - rem_pitch)
    return a_roll + rem_roll, a_pitch + rem_pitch, rem_roll, rem_pitch


def delayed_inputs(history: deque, t: float, delay_s: float) -> tuple[float, ...]:
    """The law's inputs at t - delay from its (t, input, ...) history, linearly interpolated (the oldest kept
    before the history starts); drops what is no longer needed."""
    target = t - delay_s
    while len(history) > 2 and history[1][0] <= target:
        history.popleft()
    first = history[0]
    if len(history) > 1 and first[0] < target:
        second = history[1]
        w = min((target - first[0]) / (second[0] - first[0]), 1.0) if second[0] > first[0] else 1.0
        return tuple(a + w * (b - a) for a, b in zip(first[1:], second[1:]))
    return tuple(first[1:])


def shape_command(nu_z: float, nu_x: float, nu_y: float, dt: float,
                  max_up_accel: float, max_tilt: float, gravity: float, lead_s: float, lead_roll_rate: float,
                  lead_pitch_rate: float, has_angles: bool, last_roll: float, last_pitch: float) -> tuple:
    """The law's output turned into the command the vehicle gets (leaf function: plain Python, numba-compilable).

    Thrust limits (the explicit safety limits, docs/paper-notes.md C6, and Assumption 5), eq. (4) angles, the
    lead that cancels a modelled first-order attitude lag (beyond the paper; the rate of the law's angles it
    leads with is given by the caller: :func:`attitude_rates_from_inputs` of u2 and the law's derivative), the
    tilt limit, and the Euler-rate feed-forward as the backward difference of the commanded (led, limited)
    angles.  Where :attr:`ControllerConfig.blends_rates` holds the controller then blends
    that difference with the analytic derivative of the eq. (4) angles (:func:`blend_rates`), the one place
    that decides (the compiled engine reads the same property).  The analytic rate alone is not sent: a
    measured or open-loop-predicted state does not move by eq. (7)'s a_p4' = v + K4 e_p4, nor does the
    lag-aware predictor's a_p4, and a rate that is not the derivative of the angle sent misleads eq. (3)
    and the autopilots' shaping (docs/noise.md).  An axis held at the tilt limit differences to 0.

    Parameters
    ----------
    nu_z : float
        nu_z of eq. (15) [m/s^2, NED].
    nu_x, nu_y : float
        u2 of eq. (15) [-].
    dt : float
        Time since the last command [s] (0 on the first).
    max_up_accel, max_tilt : float
        SafetyLimits [m/s^2, rad].
    gravity : float
    lead_s : float
        Lead time T [s] (0: none): the commanded angle is theta_d + T theta_d'.
    lead_roll_rate, lead_pitch_rate : float
        theta_d' of the law's eq. (4) angles for the lead [rad/s] (unused without a lead).
    has_angles, last_roll, last_pitch :
        The angles commanded last tick [rad] (for the backward-difference rate).

    Returns
    -------
    tuple
        (nu_z, roll, pitch, roll_rate, pitch_rate, nu_x, nu_y of the commanded angles, tilt_limited,
        thrust_limited) [m/s^2, rad, rad/s, -].
    """
    thrust_limited = False
    if nu_z < -max_up_accel:
        nu_z = -max_up_accel
        thrust_limited = True
    cap = gravity - ASSUMPTION5_MARGIN_M_S2
    nu_z = cap if cap < nu_z else nu_z  # min(nu_z, g - margin)
    roll, pitch = attitude_from_inputs(nu_x, nu_y)  # eq. (4)
    if lead_s > 0.0:  # lead: the vehicle's first-order lag T turns theta_d + T theta_d' back into theta_d
        roll, pitch = roll + lead_s * lead_roll_rate, pitch + lead_s * lead_pitch_rate
    tilt_limited = False
    if abs(roll) > max_tilt or abs(pitch) > max_tilt:
        roll = roll if roll < max_tilt else max_tilt  # max(-m, min(m, roll))
        roll = roll if roll > -max_tilt else -max_tilt
        pitch = pitch if pitch < max_tilt else max_tilt
        pitch = pitch if pitch > -max_tilt else -max_tilt
        tilt_limited = True
    roll_rate = 0.0  # the backward difference of the commanded (led, limited) angles
    pitch_rate = 0.0
    if has_angles and dt > 0.0:
        roll_rate = (roll - last_roll) / dt
        pitch_rate = (pitch - last_pitch) / dt
    u2x, u2y = inputs_from_attitude(roll, pitch)  # inverse of eq. (4)
    return nu_z, roll, pitch, roll_rate, pitch_rate, u2x, u2y, tilt_limited, thrust_limited


#: The leaf functions of this module, for the compiled engine (gcs.sim.fastsim compiles them).
LEAVES = (attitude_rates_from_inputs, blend_rates, shape_command)
