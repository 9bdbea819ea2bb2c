"""SET_ATTITUDE_TARGET decoding and validation (ArduCopter rules), quaternion helpers.

The checks follow ``GCS_MAVLINK_Copter::handle_message_set_attitude_target``
(ArduCopter/GCS_MAVLink_Copter.cpp):

* THROTTLE_IGNORE (bit 6) set -> rejected;
* attitude used and ``| |q|^2 - 1 | >= 1e-3`` -> rejected (ArduPilot's
  ``Quaternion::is_unit_length`` tests the squared norm);
* body rates: all three used or all three ignored; a mix is rejected;
* climb-rate meaning (GUID_OPTIONS bit 3 clear): thrust clamped to [0, 1],
  0.5 -> hold, above -> (t - 0.5) * 2 * WPNAV_SPEED_UP, below ->
  -(0.5 - t) * 2 * WPNAV_SPEED_DN;
* thrust meaning (bit 3 set): ArduPilot clamps to [-1, 1] and the motors
  floor it at 0; here it is clamped to [0, 1] directly (same effect).

One addition: NaN or infinite values in any *used* field are rejected
(ArduPilot passes NaN rates through to its rate controller).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

from gcs.protocol.feed_forward import arducopter_flown_rates

# ATTITUDE_TARGET_TYPEMASK bits
BODY_ROLL_RATE_IGNORE = 1
BODY_PITCH_RATE_IGNORE = 2
BODY_YAW_RATE_IGNORE = 4
THRUST_BODY_SET = 32
THROTTLE_IGNORE = 64
ATTITUDE_IGNORE = 128
RATES_IGNORE = BODY_ROLL_RATE_IGNORE | BODY_PITCH_RATE_IGNORE | BODY_YAW_RATE_IGNORE

#: GUID_OPTIONS bit: SET_ATTITUDE_TARGET thrust is thrust (not climb rate).
GUID_OPTION_THRUST_AS_THRUST = 8


@dataclass(frozen=True)
class GuidedSetpoint:
    """A validated SET_ATTITUDE_TARGET in the vehicle's terms.

    Attributes
    ----------
    attitude : tuple of float or None
        Target (roll, pitch, yaw) [rad] (ZYX Euler of the quaternion), or
        None when the attitude is ignored (rate-only control).
    body_rates : tuple of float or None
        Body-rate feed-forward (p, q, r) [rad/s], or None when ignored.
    use_thrust : bool
        True: ``thrust`` is normalised collective thrust in [0, 1].
        False: ``climb_rate`` is the demand.
    thrust : float
        Normalised thrust (used when ``use_thrust``).
    climb_rate : float
        Climb rate [m/s, positive up] (used when not ``use_thrust``).
    yaw_rate : float or None
        Yaw-rate feed-forward d(psi)/dt [rad/s] that comes with an attitude
        whose roll/pitch rates are not used (PX4's ``yaw_sp_move_rate``), or None.
    sent_s : float or None
        The sender's stamp (``time_boot_ms`` / 1000) [s], or None when it sent 0.
    """

    attitude: tuple[float, float, float] | None
    body_rates: tuple[float, float, float] | None
    use_thrust: bool
    thrust: float = 0.0
    climb_rate: float = 0.0
    yaw_rate: float | None = None
    sent_s: float | None = None


class SetpointRejected(ValueError):
    """A SET_ATTITUDE_TARGET was refused; ``kind`` is a short counter key."""

    def __init__(self, kind: str, message: str) -> None:
        super().__init__(message)
        self.kind = kind


def quaternion_to_euler(w: float, x: float, y: float, z: float) -> tuple[float, float, float]:
    """ZYX Euler angles (roll, pitch, yaw) [rad] of a unit quaternion (w, x, y, z)."""
    roll = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    s = 2.0 * (w * y - z * x)
    pitch = math.asin(1.0 if s > 1.0 else -1.0 if s < -1.0 else s)
    yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return roll, pitch, yaw


def euler_to_quaternion(roll: float, pitch: float, yaw: float) -> tuple[float, float, float, float]:
    """Unit quaternion (w, x, y, z) of ZYX Euler angles [rad]."""
    cr, sr = math.cos(0.5 * roll), math.sin(0.5 * roll)
    cp, sp = math.cos(0.5 * pitch), math.sin(0.5 * pitch)
    cy, sy = math.cos(0.5 * yaw), math.sin(0.5 * yaw)
    return (
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    )


def climb_rate_from_thrust(thrust: float, speed_up_cm_s: float, speed_dn_cm_s: float) -> float:
    """ArduCopter's climb-rate reading of the thrust field [m/s, positive up]."""
    t = min(max(thrust, 0.0), 1.0)
    if t == 0.5:
        return 0.0
    if t > 0.5:
        return (t - 0.5) * 2.0 * speed_up_cm_s / 100.0
    return -(0.5 - t) * 2.0 * speed_dn_cm_s / 100.0


def _finite(values: Sequence[float]) -> bool:
    return all(math.isfinite(v) for v in values)


def decode_set_attitude_target(
    type_mask: int,
    q: Sequence[float],
    body_rates: Sequence[float],
    thrust: float,
    thrust_as_thrust: bool,
    speed_up_cm_s: float,
    speed_dn_cm_s: float,
) -> GuidedSetpoint:
    """Validate one SET_ATTITUDE_TARGET's fields and convert them.

    Parameters
    ----------
    type_mask : int
        ATTITUDE_TARGET_TYPEMASK bits.
    q : sequence of 4 float
        Attitude quaternion (w, x, y, z).
    body_rates : sequence of 3 float
        body_roll_rate, body_pitch_rate, body_yaw_rate [rad/s].  With an attitude they are turned by
        it, as ArduCopter's ``AC_AttitudeControl::input_quaternion`` does
        (:func:`gcs.protocol.feed_forward.arducopter_flown_rates`).
    thrust : float
        The thrust field.
    thrust_as_thrust : bool
        True: the thrust field is normalised thrust (ArduPilot: GUID_OPTIONS
        bit 3, see :meth:`Flavour.thrust_is_thrust`); False: a climb rate.
    speed_up_cm_s, speed_dn_cm_s : float
        WPNAV_SPEED_UP, WPNAV_SPEED_DN [cm/s].

    Raises
    ------
    SetpointRejected
        With ``kind`` one of ``throttle_ignore``, ``bad_quaternion``,
        ``mixed_rates``, ``non_finite``.
    """
    if type_mask & THROTTLE_IGNORE:
        raise SetpointRejected("throttle_ignore", "THROTTLE_IGNORE set")
    attitude = None
    if not type_mask & ATTITUDE_IGNORE:
        if not _finite(q):
            raise SetpointRejected("non_finite", "quaternion not finite")
        w, x, y, z = (float(v) for v in q)
        norm2 = w * w + x * x + y * y + z * z
        if not abs(norm2 - 1.0) < 1e-3:
            raise SetpointRejected("bad_quaternion", f"quaternion not unit (|q|^2={norm2:.4g})")
        n = math.sqrt(norm2)
        attitude = quaternion_to_euler(w / n, x / n, y / n, z / n)
    ignored = type_mask & RATES_IGNORE
    rates = None
    if ignored == 0:
        if not _finite(body_rates):
            raise SetpointRejected("non_finite", "body rates not finite")
        rates = (float(body_rates[0]), float(body_rates[1]), float(body_rates[2]))
        if attitude is not None:  # ArduCopter's input_quaternion turns them by the attitude first
            rates = arducopter_flown_rates((w / n, x / n, y / n, z / n), rates)
    elif ignored != RATES_IGNORE:
        raise SetpointRejected("mixed_rates", "body rates partly ignored")
    if not math.isfinite(thrust):
        raise SetpointRejected("non_finite", "thrust not finite")
    if thrust_as_thrust:
        return GuidedSetpoint(attitude, rates, True, thrust=min(max(float(thrust), 0.0), 1.0))
    climb = climb_rate_from_thrust(float(thrust), speed_up_cm_s, speed_dn_cm_s)
    return GuidedSetpoint(attitude, rates, False, climb_rate=climb)


def decode_set_attitude_target_px4(
    type_mask: int,
    q: Sequence[float],
    body_rates: Sequence[float],
    thrust: float,
    thrust_body: Sequence[float] | None = None,
) -> GuidedSetpoint:
    """PX4's reading of one SET_ATTITUDE_TARGET (``MavlinkReceiver::handle_message_set_attitude_target``).

    * Attitude used (ATTITUDE_IGNORE clear): the quaternion is the target (PX4 normalises it,
      ``AttitudeControl::setAttitudeSetpoint``); the body yaw rate, unless ignored, is the yaw-rate
      feed-forward ``yaw_sp_move_rate``, a rate about the world z axis (``AttitudeControl::update``).
      Roll and pitch body rates are not flown: with both roll and pitch rates used PX4 also publishes
      them as a rate setpoint, but the attitude control mode wins (``ModeUtil/control_mode.cpp``) and the
      attitude controller's next rate setpoint replaces them within one attitude-loop step.
    * Attitude ignored, roll and pitch rates used: body-rate control; an ignored yaw rate is NaN in
      PX4, and the rate controller then holds the current yaw rate (``MulticopterRateControl``:
      ``PX4_ISFINITE(yaw) ? yaw : rates(2)``): NaN here too, read by the autopilot as "hold".
    * Neither: PX4 publishes nothing, not even the offboard "proof of life" (``kind`` ``no_setpoint``).
    * ``thrust`` is normalised collective thrust along body z (``fill_thrust``: thrust_body[2] =
      -thrust), clamped to [0, 1] here as the motors do, with no tilt compensation.  THRUST_BODY_SET
      takes ``-thrust_body[2]`` instead, with an attitude only (the rate branch ignores the bit);
      THROTTLE_IGNORE leaves PX4's zero-initialised thrust setpoint: thrust 0.
    * Refused here, beyond PX4 (which checks nothing and would fly a NaN or a zero quaternion's NaN):
      non-finite values in any used field, and a zero quaternion.

    Raises
    ------
    SetpointRejected
        ``kind`` ``non_finite``, ``bad_quaternion`` or ``no_setpoint``.
    """
    attitude = None
    yaw_rate = None
    rates = None
    use_attitude = not type_mask & ATTITUDE_IGNORE
    if use_attitude:
        if not _finite(q):
            raise SetpointRejected("non_finite", "quaternion not finite")
        w, x, y, z = (float(v) for v in q)
        norm = math.sqrt(w * w + x * x + y * y + z * z)
        if not norm > 1e-6:
            raise SetpointRejected("bad_quaternion", "zero quaternion")
        attitude = quaternion_to_euler(w / norm, x / norm, y / norm, z / norm)
        if not type_mask & BODY_YAW_RATE_IGNORE:
            if not math.isfinite(body_rates[2]):
                raise SetpointRejected("non_finite", "body yaw rate not finite")
            yaw_rate = float(body_rates[2])
    elif not type_mask & (BODY_ROLL_RATE_IGNORE | BODY_PITCH_RATE_IGNORE):
        yaw_ignored = bool(type_mask & BODY_YAW_RATE_IGNORE)
        used = (float(body_rates[0]), float(body_rates[1])) + (() if yaw_ignored else (float(body_rates[2]),))
        if not _finite(used):
            raise SetpointRejected("non_finite", "body rates not finite")
        rates = (used[0], used[1], math.nan if yaw_ignored else used[2])
    else:
        raise SetpointRejected("no_setpoint", "neither attitude nor roll/pitch rates used")
    if type_mask & THRUST_BODY_SET and use_attitude:
        value = -float(thrust_body[2]) if thrust_body is not None and len(thrust_body) == 3 else 0.0
    elif type_mask & THROTTLE_IGNORE:
        value = 0.0
    else:
        value = float(thrust)
    if not math.isfinite(value):
        raise SetpointRejected("non_finite", "thrust not finite")
    return GuidedSetpoint(attitude, rates, True, thrust=min(max(value, 0.0), 1.0), yaw_rate=yaw_rate)


def limit_lean(roll: float, pitch: float, angle_max_rad: float) -> tuple[float, float, bool]:
    """Scale (roll, pitch) so that their norm is at most ``angle_max_rad``.

    ArduCopter's guided angle controller constrains the lean the same way
    (``norm(roll, pitch) > ANGLE_MAX`` -> both scaled).  Returns the angles
    and whether they were limited.
    """
    total = math.hypot(roll, pitch)
    if total > angle_max_rad > 0.0:
        k = angle_max_rad / total
        return roll * k, pitch * k, True
    return roll, pitch, False
