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


def onboard_control(
    state: Sequence[float],
    reference: AttitudeReference,
    params: VehicleParams,
    gains: OnboardGains,
) -> tuple[float, tuple[float, float, float]]:
    """Thrust and torque from eqs. (2)-(3).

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
    phi, theta, psi = state[6], state[7], state[8]
    dphi, dtheta, dpsi = state[9], state[10], state[11]
    (phi_d, theta_d, psi_d), (dphi_d, dtheta_d, dpsi_d), (ddphi_d, ddtheta_d, ddpsi_d) = (
        reference.angles,
        reference.rates,
        reference.accels,
    )
    # eq. (3): nu_theta = theta_d'' + kp e + kd e'
    nu_phi = ddphi_d + gains.kp_roll * (phi_d - phi) + gains.kd_roll * (dphi_d - dphi)
    nu_theta = ddtheta_d + gains.kp_pitch * (theta_d - theta) + gains.kd_pitch * (dtheta_d - dtheta)
    if target.yaw_accel is not None:
        nu_psi = target.yaw_accel
    else:  # heading loop of the same form (deviation: docs/paper-notes.md C7)
        nu_psi = ddpsi_d + gains.kp_yaw * wrap_angle(psi_d - psi) + gains.kd_yaw * (dpsi_d - dpsi)
    # eq. (2), thrust with tilt compensation
    ctilt = math.cos(theta) * math.cos(phi)
    thrust = params.mass_kg * (params.gravity_m_s2 - target.thrust_accel) / max(ctilt, 0.05)
    thrust = min(max(thrust, 0.0), params.max_thrust_n)
    # eq. (2), torque: nu = omega x (I omega) + I H_dot rho_dot + I H nu_tilde (docs/paper-notes.md P2)
    sphi, cphi = math.sin(phi), math.cos(phi)
    stheta, ctheta = math.sin(theta), math.cos(theta)
    p = dphi - stheta * dpsi
    q = cphi * dtheta + ctheta * sphi * dpsi
    r = -sphi * dtheta + ctheta * cphi * dpsi
    ixx, iyy, izz = params.ixx, params.iyy, params.izz
    hd0, hd1, hd2 = h_dot_times_rates(phi, theta, dphi, dtheta, dpsi)
    hn0 = nu_phi - stheta * nu_psi
    hn1 = cphi * nu_theta + ctheta * sphi * nu_psi
    hn2 = -sphi * nu_theta + ctheta * cphi * nu_psi
    # omega x (I omega) = (q r (Izz - Iyy), p r (Ixx - Izz), p q (Iyy - Ixx))
    tau0 = (izz - iyy) * q * r + ixx * (hd0 + hn0)
    tau1 = (ixx - izz) * p * r + iyy * (hd1 + hn1)
    tau2 = (iyy - ixx) * p * q + izz * (hd2 + hn2)
    lim = params.max_torque_nm
    torque = (
        min(max(tau0, -lim[0]), lim[0]),
        min(max(tau1, -lim[1]), lim[1]),
        min(max(tau2, -lim[2]), lim[2]),
    )
    return thrust, torque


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
        decay = math.exp(-dt / tc)
        targets = reference.angles[:2]
        new = tuple(t + (f - t) * decay for f, t in zip(self.angles, targets))
        rates = tuple((t - f) / tc for f, t in zip(new, targets))
        accels = tuple((tr - r) / tc for r, tr in zip(rates, reference.rates[:2]))
        self.angles, self.rates = new, rates  # type: ignore[assignment]
        return AttitudeReference(
            gap_s=reference.gap_s,
            target=reference.target,
            received_at=reference.received_at,
            angles=(new[0], new[1], reference.angles[2]),
            rates=(rates[0], rates[1], reference.rates[2]),
            accels=(accels[0], accels[1], reference.accels[2]),
        )


#: Attitude-response presets: ``--attitude-response NAME`` -> first-order time constant [s].
ATTITUDE_RESPONSES = {"paper": 0.0, "ardupilot": 0.15, "px4": 1.0 / 6.5}
