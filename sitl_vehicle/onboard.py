"""The onboard (embedded) attitude loop, eqs. (2)-(3), and its setpoint handling.

The ground sends attitude targets (the eq. 4 angles), Euler-rate
feed-forward and a thrust acceleration nu_z.  Eq. (3) also needs the first
and second derivatives of the targets, which no wire format carries fully.
Three ways to get them (``OnboardGains.reference``, ``--onboard-reference``):

``filter`` (default)
    a critically damped second-order command filter of the received target
    (natural frequency ``OnboardGains.reference_omega_rad_s``), whose rate
    input is the received rate feed-forward: theta_f'' = w^2 (theta_d - theta_f)
    + 2 w (theta_d' - theta_f'), integrated exactly (:func:`command_filter_step`).
    (theta_d, theta_f', theta_f'') is eq. (3)'s reference.  Nothing is
    differenced, so measurement noise that reaches the commands is not
    amplified by 1/dt^2 (docs/noise.md);
``filter-angle``
    the same filter without the rate input (theta_d' taken as 0);
``difference``
    the paper's reading: the received angles and rates, and theta_d'' by
    differencing successive received rate feed-forwards (backward
    difference over the senders' stamps, docs/paper-notes.md C3).  When a
    setpoint carries no rates, the rates too come from differencing the angles.

Yaw: the paper's reduced model takes nu_psi directly.  A real autopilot takes
a heading, so yaw is tracked by a PD heading loop of the same form as eq. (3)
unless the setpoint carries ``yaw_accel`` (the paper's nu_psi, offline only).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

from sitl_vehicle.dynamics import h_dot_times_rates
from sitl_vehicle.params import DEFAULT_REFERENCE_OMEGA_RAD_S, REFERENCE_MODES, OnboardGains, VehicleParams


def wrap_angle(angle: float) -> float:
    """Wrap an angle to (-pi, pi]."""
    return math.atan2(math.sin(angle), math.cos(angle))


@dataclass(frozen=True)
class AttitudeTarget:
    """One setpoint as the vehicle receives it (Euler form, NED, radians).

    Attributes
    ----------
    roll, pitch, yaw : float
        Target attitude phi_d, theta_d, psi_d [rad].
    euler_rates : tuple of float or None
        Feed-forward d/dt (phi_d, theta_d, psi_d) [rad/s], or None.  A single
        entry may be None: that rate comes from differencing (e.g. PX4's
        yaw-rate-only feed-forward).
    thrust_accel : float
        nu_z of eq. (2) [m/s^2, NED]; the thrust is m (g - nu_z)/(cos theta cos phi).
    yaw_accel : float or None
        nu_psi of the reduced model [rad/s^2]; when given it is applied
        directly (paper mode) instead of the heading loop.
    """

    roll: float
    pitch: float
    yaw: float
    euler_rates: tuple[float | None, float | None, float | None] | None
    thrust_accel: float
    yaw_accel: float | None = None


def differencing_interval(has_previous: bool, arrival_dt: float, has_sender_dt: bool, sender_dt: float,
                          gap_s: float) -> tuple:
    """How a new setpoint is differenced against the last one (leaf function: plain Python, numba-compilable).

    Parameters
    ----------
    has_previous : bool
        A setpoint was received before.
    arrival_dt : float
        Time between the two arrivals [s].
    has_sender_dt, sender_dt : bool, float
        Whether both carry the sender's stamp, and the interval between the stamps [s].
    gap_s : float
        Longest interval still differenced [s].

    Returns
    -------
    tuple
        (dt [s]: the sender interval when positive, else the arrival interval; fresh: difference
        over dt; same_instant: equal stamps, or equal arrival times when unstamped, so the new
        setpoint replaces the last one and keeps its derivatives).
    """
    dt = sender_dt if has_sender_dt and sender_dt > 0.0 else arrival_dt
    same_instant = has_previous and (sender_dt == 0.0 if has_sender_dt else arrival_dt <= 1e-5)
    fresh = has_previous and not same_instant and 1e-5 < dt <= gap_s and arrival_dt <= gap_s
    return dt, fresh, same_instant


def command_filter_step(x: float, v: float, u: float, w_in: float, omega: float, dt: float, wrap: bool) -> tuple:
    """One exact step ``dt`` [s] of the critically damped command filter of one axis (leaf function).

    The filter is theta_f'' = w^2 (theta_r - theta_f) + 2 w (w_in - theta_f'), driven by the
    reference theta_r(t) = u + w_in (t - t0), the received target advanced by its rate feed-forward
    w_in (0 without the rate input).  Over one step the error e = theta_f - theta_r obeys
    e'' + 2 w e' + w^2 e = 0 (theta_r'' = 0), whose solution is exact:
    e(t) = (e0 + (e0' + w e0) t) exp(-w t).  For a step of the target the output is the step
    response 1 - (1 + w t) exp(-w t); for a ramp with w_in its slope, no lag at all.

    Parameters
    ----------
    x, v : float
        The filter's angle theta_f [rad] and rate theta_f' [rad/s] at the start of the step.
    u : float
        The reference angle theta_r at the start of the step [rad].
    w_in : float
        The reference's rate over the step [rad/s] (the received rate feed-forward, or 0).
    omega : float
        Natural frequency w [rad/s].
    dt : float
        Step [s].
    wrap : bool
        Angles on a circle (yaw): the error is wrapped to (-pi, pi] and so are the angles returned.

    Returns
    -------
    tuple
        (theta_f, theta_f', theta_f'' at the end of the step, theta_r at the end of the step)
        [rad, rad/s, rad/s^2, rad].
    """
    e0 = x - u
    if wrap:
        e0 = wrap_angle(e0)
    b = (v - w_in) + omega * e0
    decay = math.exp(-omega * dt)
    e_lin = e0 + b * dt
    e = e_lin * decay
    de = (b - omega * e_lin) * decay
    dde = (omega * omega * e_lin - 2.0 * omega * b) * decay
    u1 = u + w_in * dt
    if wrap:
        u1 = wrap_angle(u1)
        return wrap_angle(u1 + e), w_in + de, dde, u1
    return u1 + e, w_in + de, dde, u1


@dataclass
class AttitudeReference:
    """Turns received setpoints into (angle, rate, acceleration) references.

    Explicit time only: :meth:`receive` takes the arrival time.  ``angles``,
    ``rates`` and ``accels`` are the received setpoint with its differenced
    derivatives, held until the next setpoint (zero-order hold): eq. (3)'s
    reference in ``difference`` mode.  :meth:`advance` gives eq. (3)'s
    reference for one vehicle step in every mode (the command filter's in
    ``filter`` and ``filter-angle``).

    Attributes
    ----------
    mode : str
        One of :data:`sitl_vehicle.params.REFERENCE_MODES`.
    omega_rad_s : float
        The command filter's natural frequency [rad/s].
    """

    gap_s: float = 0.1
    target: AttitudeTarget | None = None
    received_at: float = -math.inf
    angles: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rates: tuple[float, float, float] = (0.0, 0.0, 0.0)
    accels: tuple[float, float, float] = (0.0, 0.0, 0.0)
    sent_s: float | None = None
    mode: str = "filter"
    omega_rad_s: float = DEFAULT_REFERENCE_OMEGA_RAD_S
    #: Per axis, whether the last setpoint carried its rate (else ``rates`` holds a difference of the angles).
    rates_given: tuple[bool, bool, bool] = (False, False, False)
    #: The command filter's state per axis, (theta_f, theta_f', theta_r), None before the first step.
    filter_state: tuple | None = None
    _filter_key: tuple | None = None

    @classmethod
    def for_gains(cls, gains: OnboardGains) -> AttitudeReference:
        """An empty reference with the gap, mode and filter frequency of ``gains``."""
        return cls(gap_s=gains.derivative_gap_s, mode=gains.reference, omega_rad_s=gains.reference_omega_rad_s)

    def configure(self, gains: OnboardGains) -> None:
        """Take the gap, mode and filter frequency of ``gains`` (a parameter changed in flight)."""
        self.gap_s = gains.derivative_gap_s
        if gains.reference != self.mode:
            self.filter_state = None  # restart the filter from the current target
            self._filter_key = None
        self.mode = gains.reference
        self.omega_rad_s = gains.reference_omega_rad_s

    def advance(self, dt: float) -> AttitudeReference:
        """Eq. (3)'s reference for the next vehicle step of ``dt`` [s].

        ``difference``: this reference itself.  ``filter`` / ``filter-angle``: one step of
        :func:`command_filter_step` per axis toward the received target, with the received rate
        feed-forward of the axes that carry one as the rate input in ``filter`` mode (a new setpoint, i.e. a new
        arrival time or new angles, restarts the filter's reference at the received angles; between
        setpoints it advances by the received rate in ``filter`` mode), returned as a new reference
        with the received angles and the filter's rate and acceleration (theta_f', theta_f'') as
        theta_d', theta_d''.  The angle stays the received one: the filter's own angle lags it
        (by theta_d'' / w^2 with the rate input, 2 / w without), a lag eq. (7) does not model,
        which cost a factor 3 in the noise-free tracking error (docs/noise.md).  The filter starts
        at the first target, at its rate.
        """
        if self.mode == "difference" or self.target is None:
            return self
        if self.mode not in REFERENCE_MODES:
            raise ValueError(f"unknown onboard reference mode {self.mode!r}")
        rate_input = self.mode == "filter"
        # the rate input is the received feed-forward only: a rate differenced from the angles would feed the
        # filter noise / dt (the PX4 profile sends the yaw rate alone)
        w_in = tuple(r if rate_input and g else 0.0 for r, g in zip(self.rates, self.rates_given))
        key = (self.received_at, self.angles)
        state = self.filter_state
        if state is None:
            state = tuple((self.angles[j], w_in[j], self.angles[j]) for j in range(3))
        elif key != self._filter_key:
            state = tuple((state[j][0], state[j][1], self.angles[j]) for j in range(3))
        self._filter_key = key
        out = [command_filter_step(state[j][0], state[j][1], state[j][2], w_in[j], self.omega_rad_s, dt, j == 2)
               for j in range(3)]
        self.filter_state = tuple((o[0], o[1], o[3]) for o in out)
        return AttitudeReference(
            gap_s=self.gap_s, target=self.target, received_at=self.received_at,
            angles=self.angles,
            rates=(out[0][1], out[1][1], out[2][1]),
            accels=(out[0][2], out[1][2], out[2][2]),
            sent_s=self.sent_s, mode="difference", omega_rad_s=self.omega_rad_s,
        )

    def receive(self, t: float, target: AttitudeTarget, sent_s: float | None = None) -> None:
        """Take a new setpoint that arrived at time ``t`` [s].

        ``sent_s`` is the sender's own stamp of the setpoint [s] (the
        SET_ATTITUDE_TARGET's ``time_boot_ms``), or None.  Derivatives are
        backward differences over the interval between the setpoints' stamps
        when both carry one and it is positive, else over their arrival
        times: a link with delay jitter delivers setpoints in bunches (a FIFO
        releases a held one right behind its late predecessor), and dividing
        a 10 ms change by a 1 ms arrival gap made a tenfold acceleration
        spike.  Equal stamps (a duplicated datagram) or equal arrival times
        replace the setpoint and keep the derivatives it had.
        """
        angles = (target.roll, target.pitch, target.yaw)
        arrival_dt = t - self.received_at
        sender_dt = sent_s - self.sent_s if sent_s is not None and self.sent_s is not None else None
        dt, fresh, same_instant = differencing_interval(
            self.target is not None, arrival_dt, sender_dt is not None, 0.0 if sender_dt is None else sender_dt,
            self.gap_s)
        given = target.euler_rates
        if given is not None and None not in given:
            rates = tuple(given)
        else:
            if fresh:
                rates = tuple(wrap_angle(a - b) / dt for a, b in zip(angles, self.angles))
            elif same_instant:
                rates = self.rates
            else:
                rates = (0.0, 0.0, 0.0)
            if given is not None:
                rates = tuple(d if g is None else g for g, d in zip(given, rates))
        if fresh:
            accels = tuple((a - b) / dt for a, b in zip(rates, self.rates))
        else:
            accels = (0.0, 0.0, 0.0)
        if same_instant:
            # a second setpoint in the same instant (or a copy of the last one)
            # replaces the first one without differencing over a zero interval
            accels = self.accels
        self.rates_given = (False, False, False) if given is None else tuple(g is not None for g in given)
        self.sent_s = sent_s
        self.target = target
        self.received_at = t
        self.angles = angles
        self.rates = rates  # type: ignore[assignment]
        self.accels = accels  # type: ignore[assignment]


class OnboardBody(NamedTuple):
    """What the vehicle believes of itself for eq. (2) (a plain record the compiled engine can take).

    Attributes
    ----------
    mass_kg : float
    ixx, iyy, izz : float
        [kg m^2], body frame.
    gravity_m_s2 : float
    max_thrust_n : float
    max_torque_x, max_torque_y, max_torque_z : float
        Torque limits about the body axes [N m].
    """

    mass_kg: float
    ixx: float
    iyy: float
    izz: float
    gravity_m_s2: float
    max_thrust_n: float
    max_torque_x: float
    max_torque_y: float
    max_torque_z: float


class AttitudeGains(NamedTuple):
    """k_p, k_d of eq. (3) per axis (and of the heading loop) [1/s^2, 1/s]."""

    kp_roll: float
    kd_roll: float
    kp_pitch: float
    kd_pitch: float
    kp_yaw: float
    kd_yaw: float


def onboard_body(params: VehicleParams) -> OnboardBody:
    """The eq. (2) constants of a :class:`~sitl_vehicle.params.VehicleParams`."""
    lim = params.max_torque_nm
    return OnboardBody(params.mass_kg, params.ixx, params.iyy, params.izz, params.gravity_m_s2,
                       params.max_thrust_n, lim[0], lim[1], lim[2])


def attitude_gains(gains: OnboardGains) -> AttitudeGains:
    """The eq. (3) gains of an :class:`~sitl_vehicle.params.OnboardGains`."""
    return AttitudeGains(gains.kp_roll, gains.kd_roll, gains.kp_pitch, gains.kd_pitch, gains.kp_yaw, gains.kd_yaw)


def attitude_law(s, angles, rates, accels, thrust_accel: float, yaw_accel: float, use_yaw_accel: bool,
                 body: OnboardBody, gains: AttitudeGains) -> tuple:
    """Thrust and torque of eqs. (2)-(3) (leaf function: plain Python, numba-compilable).

    Parameters
    ----------
    s : indexable of 12 floats
        Full state (see :mod:`sitl_vehicle.dynamics`).
    angles, rates, accels : indexable of 3 floats
        Target (phi_d, theta_d, psi_d) [rad] and its first two time derivatives [rad/s, rad/s^2].
    thrust_accel : float
        nu_z of eq. (2) [m/s^2, NED].
    yaw_accel : float
        nu_psi [rad/s^2], used as is when ``use_yaw_accel`` (the paper's reduced model);
        otherwise yaw follows psi_d through the heading loop.
    body : OnboardBody
        The parameters the vehicle *believes*.
    gains : AttitudeGains

    Returns
    -------
    tuple
        (f [N] clamped to [0, max thrust], nu_x, nu_y, nu_z [N m] each clamped to its limit).
    """
    phi, theta, psi = s[6], s[7], s[8]
    dphi, dtheta, dpsi = s[9], s[10], s[11]
    # eq. (3): nu_theta = theta_d'' + kp e + kd e'
    nu_phi = accels[0] + gains.kp_roll * (angles[0] - phi) + gains.kd_roll * (rates[0] - dphi)
    nu_theta = accels[1] + gains.kp_pitch * (angles[1] - theta) + gains.kd_pitch * (rates[1] - dtheta)
    if use_yaw_accel:
        nu_psi = yaw_accel
    else:  # heading loop of the same form (deviation: docs/paper-notes.md C7)
        nu_psi = accels[2] + gains.kp_yaw * wrap_angle(angles[2] - psi) + gains.kd_yaw * (rates[2] - dpsi)
    # eq. (2), thrust with tilt compensation
    ctilt = math.cos(theta) * math.cos(phi)
    thrust = body.mass_kg * (body.gravity_m_s2 - thrust_accel) / (0.05 if 0.05 > ctilt else ctilt)
    thrust = 0.0 if 0.0 > thrust else thrust
    thrust = body.max_thrust_n if body.max_thrust_n < thrust else thrust
    # eq. (2), torque: nu = omega x (I omega) + I H_dot rho_dot + I H nu_tilde
    sphi, cphi = math.sin(phi), math.cos(phi)
    stheta, ctheta = math.sin(theta), math.cos(theta)
    p = dphi - stheta * dpsi
    q = cphi * dtheta + ctheta * sphi * dpsi
    r = -sphi * dtheta + ctheta * cphi * dpsi
    ixx, iyy, izz = body.ixx, body.iyy, body.izz
    hd0, hd1, hd2 = h_dot_times_rates(phi, theta, dphi, dtheta, dpsi)
    hn0 = nu_phi - stheta * nu_psi
    hn1 = cphi * nu_theta + ctheta * sphi * nu_psi
    hn2 = -sphi * nu_theta + ctheta * cphi * nu_psi
    # omega x (I omega) = (q r (Izz - Iyy), p r (Ixx - Izz), p q (Iyy - Ixx))
    tau0 = (izz - iyy) * q * r + ixx * (hd0 + hn0)
    tau1 = (ixx - izz) * p * r + iyy * (hd1 + hn1)
    tau2 = (iyy - ixx) * p * q + izz * (hd2 + hn2)
    return thrust, _clamp(tau0, body.max_torque_x), _clamp(tau1, body.max_torque_y), _clamp(tau2, body.max_torque_z)


def _clamp(value: float, limit: float) -> float:
    """min(max(value, -limit), limit), NaN kept."""
    value = -limit if -limit > value else value
    return limit if limit < value else value


def first_order_lag(angle_roll: float, angle_pitch: float, target_roll: float, target_pitch: float,
                    target_roll_rate: float, target_pitch_rate: float, tc: float, dt: float) -> tuple:
    """One step ``dt`` [s] of the first-order attitude response theta_f' = (theta_d - theta_f) / T (leaf).

    Returns the shaped (roll, pitch) [rad], their rates [rad/s] and accelerations [rad/s^2] (the
    eq. (3) feed-forward): (roll_f, pitch_f, roll_rate, pitch_rate, roll_accel, pitch_accel).
    """
    decay = math.exp(-dt / tc)
    roll = target_roll + (angle_roll - target_roll) * decay
    pitch = target_pitch + (angle_pitch - target_pitch) * decay
    roll_rate = (target_roll - roll) / tc
    pitch_rate = (target_pitch - pitch) / tc
    roll_accel = (target_roll_rate - roll_rate) / tc
    pitch_accel = (target_pitch_rate - pitch_rate) / tc
    return roll, pitch, roll_rate, pitch_rate, roll_accel, pitch_accel


def onboard_control(
    state: Sequence[float],
    reference: AttitudeReference,
    params: VehicleParams,
    gains: OnboardGains,
) -> tuple[float, tuple[float, float, float]]:
    """Thrust and torque from eqs. (2)-(3) (:func:`attitude_law` for a reference and dataclasses).

    Parameters
    ----------
    state : sequence of float
        Full state (see :mod:`sitl_vehicle.dynamics`).
    reference : AttitudeReference
        The current target with its derivatives.
    params : VehicleParams
        The parameters the vehicle *believes* (nominal mass and inertia).
    gains : OnboardGains
        k_p, k_d of eq. (3) and the heading loop.

    Returns
    -------
    thrust_n : float
        f of eq. (2), clamped to [0, max_thrust_n] [N].
    torque_nm : tuple of float
        nu of eq. (2), clamped to +-max_torque_nm [N m].
    """
    target = reference.target
    assert target is not None, "onboard_control needs a target"
    yaw_accel = target.yaw_accel
    thrust, t0, t1, t2 = attitude_law(
        state, reference.angles, reference.rates, reference.accels, target.thrust_accel,
        0.0 if yaw_accel is None else yaw_accel, yaw_accel is not None, onboard_body(params), attitude_gains(gains),
    )
    return thrust, (t0, t1, t2)


def reduced_inputs_from_attitude(roll: float, pitch: float) -> tuple[float, float]:
    """Inverse of eq. (4): (nu_x, nu_y) = (tan theta_d, tan phi_d / cos theta_d)."""
    return math.tan(pitch), math.tan(roll) / math.cos(pitch)


def attitude_from_reduced_inputs(nu_x: float, nu_y: float) -> tuple[float, float]:
    """Eq. (4): theta_d = atan(nu_x), phi_d = atan(nu_y / sqrt(1 + nu_x^2)); returns (roll, pitch)."""
    return math.atan(nu_y / math.sqrt(1.0 + nu_x * nu_x)), math.atan(nu_x)


@dataclass
class FirstOrderShaping:
    """Attitude-response model of a real autopilot, ahead of the paper's eq. (3) loop.

    Beyond the paper (docs/paper-notes.md B4: real autopilots steer slower than eq. 3):
    ArduCopter shapes the attitude target with its input time constant
    ATC_INPUT_TC (0.15 s by default) before its attitude controller; PX4's
    attitude P loop (MC_ROLL_P = 6.5) gives a first-order response with
    T = 1 / 6.5 s.  Both are modelled as a first-order lag of roll and pitch
    targets, theta_f' = (theta_d - theta_f) / T, whose rate and acceleration
    become the eq. (3) feed-forward.  Yaw is not shaped.

    Attributes
    ----------
    time_constant_s : float
        T [s]; 0 disables the stage (the paper's pure eq. 3).
    """

    time_constant_s: float
    angles: tuple[float, float] = (0.0, 0.0)
    rates: tuple[float, float] = (0.0, 0.0)

    def reset(self, roll: float = 0.0, pitch: float = 0.0) -> None:
        """Start from a level (or given) attitude at rest."""
        self.angles = (roll, pitch)
        self.rates = (0.0, 0.0)

    def apply(self, dt: float, reference: AttitudeReference) -> AttitudeReference:
        """Advance the lag by ``dt`` toward ``reference`` and return the shaped reference."""
        tc = self.time_constant_s
        if tc <= 0.0 or reference.target is None:
            return reference
        roll, pitch, roll_rate, pitch_rate, roll_acc, pitch_acc = first_order_lag(
            self.angles[0], self.angles[1], reference.angles[0], reference.angles[1],
            reference.rates[0], reference.rates[1], tc, dt)
        self.angles, self.rates = (roll, pitch), (roll_rate, pitch_rate)
        return AttitudeReference(
            gap_s=reference.gap_s,
            target=reference.target,
            received_at=reference.received_at,
            angles=(roll, pitch, reference.angles[2]),
            rates=(roll_rate, pitch_rate, reference.rates[2]),
            accels=(roll_acc, pitch_acc, reference.accels[2]),
        )


def eq3_reference(reference: AttitudeReference, shaping, dt: float) -> AttitudeReference:  # noqa: ANN001
    """The reference eq. (3) tracks over the next step ``dt`` [s]: the onboard reference and the response stage.

    Without an attitude-response stage (``FirstOrderShaping`` with T = 0, the paper's loop) it is
    :meth:`AttitudeReference.advance`.  With one (``--attitude-response``: ``FirstOrderShaping``
    or :class:`sitl_vehicle.response.SqrtShaping`), the stage is the autopilot's own shaping of
    its target: it takes the *received* roll and pitch (as before the command filter existed) and
    its output replaces the filter's on those axes; yaw, which no stage shapes, is the filter's.
    The filter is advanced either way, so it stays current.

    Parameters
    ----------
    reference : AttitudeReference
    shaping : FirstOrderShaping or SqrtShaping
        Anything with ``apply(dt, reference) -> AttitudeReference``.
    dt : float
    """
    filtered = reference.advance(dt)
    if isinstance(shaping, FirstOrderShaping) and shaping.time_constant_s <= 0.0:
        return filtered
    shaped = shaping.apply(dt, reference)
    if filtered is reference:
        return shaped
    return AttitudeReference(
        gap_s=shaped.gap_s, target=shaped.target, received_at=shaped.received_at,
        angles=(shaped.angles[0], shaped.angles[1], filtered.angles[2]),
        rates=(shaped.rates[0], shaped.rates[1], filtered.rates[2]),
        accels=(shaped.accels[0], shaped.accels[1], filtered.accels[2]),
        mode="difference",
    )


#: The leaf functions of this module, for the compiled engine (gcs.sim.fastsim compiles them).
LEAVES = (wrap_angle, differencing_interval, command_filter_step, attitude_law, _clamp, first_order_lag)

#: Attitude-response presets: ``--attitude-response NAME`` -> first-order time constant [s].
ATTITUDE_RESPONSES = {"paper": 0.0, "ardupilot": 0.15, "px4": 1.0 / 6.5}
