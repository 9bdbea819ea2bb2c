"""The onboard (embedded) attitude loop, eqs. (2)-(3), and its setpoint handling.

The ground sends attitude targets (the eq. 4 angles), Euler-rate
feed-forward and a thrust acceleration nu_z.  Eq. (3) also needs the second
derivatives of the targets, which no wire format carries: the vehicle gets
them by differencing successive received rate feed-forwards (backward
difference over the senders' stamps, docs/paper-notes.md C3).  When a setpoint carries
no rates, the rates too come from differencing the angles.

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
from sitl_vehicle.params import OnboardGains, VehicleParams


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


@dataclass
class AttitudeReference:
    """Turns received setpoints into (angle, rate, acceleration) references.

    Explicit time only: :meth:`receive` takes the arrival time.  The result
    is held until the next setpoint (zero-order hold).
    """

    gap_s: float = 0.1
    target: AttitudeTarget | None = None
    received_at: float = -math.inf
    angles: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rates: tuple[float, float, float] = (0.0, 0.0, 0.0)
    accels: tuple[float, float, float] = (0.0, 0.0, 0.0)
    sent_s: float | None = None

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
        dt = sender_dt if sender_dt is not None and sender_dt > 0.0 else arrival_dt
        # same instant: equal stamps (a duplicated datagram), or equal arrival times when unstamped
        same_instant = self.target is not None and (arrival_dt <= 1e-5 if sender_dt is None else sender_dt == 0.0)
        fresh = self.target is not None and not same_instant and 1e-5 < dt <= self.gap_s and arrival_dt <= self.gap_s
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
    else:  # heading loop of the same form (deviation: README, "how yaw travels")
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


#: The leaf functions of this module, for the compiled engine (gcs.sim.fastsim compiles them).
LEAVES = (wrap_angle, attitude_law, _clamp, first_order_lag)

#: Attitude-response presets: ``--attitude-response NAME`` -> first-order time constant [s].
ATTITUDE_RESPONSES = {"paper": 0.0, "ardupilot": 0.15, "px4": 1.0 / 6.5}
