"""How ArduCopter reads the body-rate feed-forward of SET_ATTITUDE_TARGET (docs/wire.md, docs/robust.md).

ArduCopter's GUIDED_NOGPS passes the attitude quaternion q and the body rates omega of a
SET_ATTITUDE_TARGET to ``AC_AttitudeControl::input_quaternion``, which first turns the rates by the
desired attitude, ``ang_vel_target = attitude_desired_quat * ang_vel_body`` (q omega q*, the body-frame
vector expressed in the earth frame), and then uses that vector as a *body-frame* rate: as the
feed-forward of each axis's input shaping and to advance the desired attitude between setpoints.
Flown as sent, a roll rate therefore leaks into pitch in proportion to the heading (at 0.5 rad of yaw,
half of it): on ArduPilot's own ArduCopter SITL the pitch then trails the target by an error that
follows yaw times roll rate with a gain of 0.12-0.13 s (about its ATC_INPUT_TC).

The ground station that wants body rates omega flown sends ``q* omega q`` instead
(:func:`arducopter_rates_to_send`); the emulated vehicle's ArduPilot flavour applies
:func:`arducopter_flown_rates` to what it receives, as ArduCopter does.  Pure functions on tuples;
quaternions (w, x, y, z), unit, body to NED.
"""

from __future__ import annotations

from collections.abc import Sequence


def rotate_by_quaternion(q: Sequence[float], v: Sequence[float]) -> tuple[float, float, float]:
    """q v q* for a unit quaternion q = (w, x, y, z): body-frame v in the earth frame."""
    w, x, y, z = q
    vx, vy, vz = v
    # t = 2 (q_vec x v); v' = v + w t + q_vec x t
    tx = 2.0 * (y * vz - z * vy)
    ty = 2.0 * (z * vx - x * vz)
    tz = 2.0 * (x * vy - y * vx)
    return (vx + w * tx + (y * tz - z * ty),
            vy + w * ty + (z * tx - x * tz),
            vz + w * tz + (x * ty - y * tx))


def rotate_by_inverse(q: Sequence[float], v: Sequence[float]) -> tuple[float, float, float]:
    """q* v q: an earth-frame v in the body frame of unit quaternion q."""
    return rotate_by_quaternion((q[0], -q[1], -q[2], -q[3]), v)


def arducopter_flown_rates(q: Sequence[float], sent: Sequence[float]) -> tuple[float, float, float]:
    """The body-frame rates ArduCopter's input_quaternion feeds forward for the sent ones [rad/s]."""
    return rotate_by_quaternion(q, sent)


def arducopter_rates_to_send(q: Sequence[float], body_rates: Sequence[float]) -> tuple[float, float, float]:
    """The body-rate fields that make ArduCopter feed ``body_rates`` [rad/s] forward with attitude q."""
    return rotate_by_inverse(q, body_rates)
