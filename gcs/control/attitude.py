"""Attitude conversions the ground station needs on the wire (NED, Z-Y-X Euler angles).

These are the H matrix of eq. (1) and the Euler <-> quaternion maps.  They
repeat a few lines of :mod:`sitl_vehicle.dynamics` on purpose: the ground
station must run against a real autopilot with only its own package.
"""

from __future__ import annotations

import math


def euler_rates_to_body_rates(
    roll: float, pitch: float, rates: tuple[float, float, float]
) -> tuple[float, float, float]:
    """omega = H(phi, theta) rho_dot, H as printed under eq. (1) [rad/s]."""
    dphi, dtheta, dpsi = rates
    sphi, cphi = math.sin(roll), math.cos(roll)
    return (
        dphi - math.sin(pitch) * dpsi,
        cphi * dtheta + math.cos(pitch) * sphi * dpsi,
        -sphi * dtheta + math.cos(pitch) * cphi * dpsi,
    )


def euler_yaw_rate(roll: float, pitch: float, q: float, r: float) -> float:
    """psi_dot = (q sin phi + r cos phi) / cos theta from body rates (docs/paper-notes.md C4)."""
    return (q * math.sin(roll) + r * math.cos(roll)) / math.cos(pitch)


def quaternion_from_euler(roll: float, pitch: float, yaw: float) -> tuple[float, float, float, float]:
    """Unit quaternion (w, x, y, z) of the Z-Y-X Euler angles (MAVLink's convention)."""
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return (
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    )


def euler_from_quaternion(q: tuple[float, float, float, float]) -> tuple[float, float, float]:
    """Z-Y-X Euler angles (roll, pitch, yaw) of a unit quaternion (w, x, y, z)."""
    w, x, y, z = q
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return roll, pitch, yaw


def unwrap_to(angle: float, reference: float) -> float:
    """The angle + 2 pi n closest to ``reference`` (continuous heading)."""
    return reference + math.atan2(math.sin(angle - reference), math.cos(angle - reference))
