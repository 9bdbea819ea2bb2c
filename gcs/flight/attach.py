"""Re-attaching to a vehicle that is already flying (a restarted ground station).

A ground station that starts while the vehicle is armed in the attitude mode
and airborne must not arm, switch modes or take off again, and its first
commands must continue from where the vehicle is: the predictor is seeded
from the current measured state and the reference starts at the current
position, so nothing jumps.  What follows is chosen with ``gcs fly
--on-attach``:

``hold`` (default)
    Hover at the position and heading measured at the attach, for the
    flight's ``--duration``, then land there.
``resume``
    Fly the lemniscate again from the current position (its centre moves to
    the attach point; eq. (17) restarts at its phase 0 after
    :data:`RESUME_LEAD_S` with the usual 3 s envelope), for the flight's
    ``--laps``, then land.  The previous ground station's mission clock is
    not known to a fresh process, so "resume" restarts the lemniscate part
    rather than continuing it at the old mission time; restarting it where
    the vehicle is keeps the reference continuous.

Both start with the vehicle's measured velocity: a C^4 braking term brings
the reference from that velocity to rest (peak deceleration
:data:`BRAKE_ACCEL_M_S2`, at least :data:`MIN_BRAKE_S`), so the first
command is the level attitude of an unaccelerated vehicle, not a full-tilt
stop.  The rest is a :class:`~gcs.control.trajectory.LemniscateMission` whose take-off
lies entirely in the past (the height is already the hover height), centred
on the attach point.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace

from gcs.control.trajectory import MAX_ORDER, LemniscateMission, smoothstep

#: Higher than this above the ground (NED z below it) counts as airborne [m].
AIRBORNE_Z_M = -0.2
#: Seconds of hover at the attach point before the lemniscate restarts (``resume``).
RESUME_LEAD_S = 2.0
#: One lap of the lemniscate: the heading's period, eq. (17) [s].
LAP_S = 40.0
ON_ATTACH = ("hold", "resume")
#: Peak deceleration of the braking term [m/s^2] (about 7 deg of tilt).
BRAKE_ACCEL_M_S2 = 1.2
#: Shortest braking [s].
MIN_BRAKE_S = 2.0
#: Largest slope of the degree-9 smoothstep (the braking's peak deceleration is v0 * this / duration).
_SMOOTHSTEP9_MAX_SLOPE = 2.4609375
#: Coefficients of the degree-9 smoothstep (gcs.control.trajectory) and of its integral.
_S9 = (0.0, 0.0, 0.0, 0.0, 0.0, 126.0, -420.0, 540.0, -315.0, 70.0)
_S9_INTEGRAL = (0.0,) + tuple(c / (k + 1) for k, c in enumerate(_S9))
#: Take-off blend placed in the past so that the reference starts at hover height.
_PAST_TAKEOFF = {"takeoff_start_s": -20.0, "takeoff_s": 1.0}


def _poly(coeffs: Sequence[float], s: float) -> float:
    value = 0.0
    for c in reversed(coeffs):
        value = value * s + c
    return value


def braking(t: float, duration: float, order: int = MAX_ORDER) -> list[float]:
    """B(t) and its derivatives: B(0) = 0, B'(0) = 1, B' falls to 0 by ``duration`` (C^4), B = duration/2 after.

    ``v0 * B(t)`` takes a reference moving at ``v0`` to rest; B'' = 0 at both
    ends, so it starts and ends without acceleration.
    """
    if t <= 0.0:
        return [t, 1.0] + [0.0] * (order - 1) if order >= 1 else [t]
    if t >= duration:
        return [0.5 * duration] + [0.0] * order
    s = t / duration
    out = [duration * (s - _poly(_S9_INTEGRAL, s))]
    step = smoothstep(t, 0.0, duration, max(order - 1, 0))
    if order >= 1:
        out.append(1.0 - step[0])
    out.extend(-d for d in step[1:order])
    return out


@dataclass(frozen=True)
class AttachMission:
    """A mission flown after re-attaching: ``base`` plus a braking term from the measured velocity.

    ``velocity`` is (vx, vy, vz, psi_rate) at the attach [m/s, rad/s]; the
    reference is ``base(t) + velocity * B(t)`` (:func:`braking`).  It has the
    interface the controller and the flight loop use: :meth:`derivatives`,
    :meth:`future_desired`, ``start_s``, ``end_s``, ``duration_s``.
    """

    base: LemniscateMission
    velocity: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    brake_s: float = MIN_BRAKE_S

    @property
    def start_s(self) -> float:
        return self.base.start_s

    @property
    def end_s(self) -> float:
        return self.base.end_s

    @property
    def duration_s(self) -> float:
        return self.base.duration_s

    @property
    def origin(self) -> tuple[float, float, float]:
        return self.base.origin

    def derivatives(self, t: float, order: int = MAX_ORDER) -> list[list[float]]:
        """Desired [x, y, z, psi] and their derivatives up to ``order`` at t (as LemniscateMission)."""
        out = self.base.derivatives(t, order)
        b = braking(t, self.brake_s, order)
        for k in range(order + 1):
            for i in range(4):
                out[k][i] += self.velocity[i] * b[k]
        return out

    def future_desired(self, t: float, tau: float) -> list[list[float]]:
        """a_d(t) = s_d(t + tau), orders 0..2."""
        return self.derivatives(t + tau, order=2)


def brake_time(velocity: Sequence[float]) -> float:
    """Braking time for a horizontal-and-vertical speed: peak deceleration :data:`BRAKE_ACCEL_M_S2`."""
    speed = math.sqrt(sum(v * v for v in velocity[:3]))
    return max(MIN_BRAKE_S, _SMOOTHSTEP9_MAX_SLOPE * speed / BRAKE_ACCEL_M_S2)


def coast(state: Sequence[float], dt: float) -> list[float]:
    """A reduced state (z, psi, dz, dpsi, x, y, dx, dy) carried ``dt`` [s] forward at constant velocity."""
    z, psi, dz, dpsi, x, y, dx, dy = state
    dt = max(dt, 0.0)
    return [z + dz * dt, psi + dpsi * dt, dz, dpsi, x + dx * dt, y + dy * dt, dx, dy]


def is_airborne(position: Sequence[float] | None) -> bool:
    """Whether a LOCAL_POSITION_NED (x, y, z, vx, vy, vz) is clearly off the ground."""
    return position is not None and position[2] < AIRBORNE_Z_M


def landing_time_s(mission: LemniscateMission) -> float:
    """Time from the end of eq. (17) to the end of the mission [s]."""
    return mission.duration_s - mission.end_s


def attach_mission(base: LemniscateMission, state: Sequence[float], on_attach: str, duration_s: float,
                   laps: int = 1) -> AttachMission:
    """The mission flown after re-attaching, starting at the measured state.

    Parameters
    ----------
    base : LemniscateMission
        The configured mission (its blends and landing are kept).
    state : sequence of 8 float
        Measured (z, psi, dz, dpsi, x, y, dx, dy) at the attach.
    on_attach : str
        ``hold`` or ``resume``.
    duration_s : float
        Flight length for ``hold`` [s] (the landing included).
    laps : int
        Lemniscate laps for ``resume``.
    """
    if on_attach not in ON_ATTACH:
        raise ValueError(f"--on-attach must be one of {ON_ATTACH}, got {on_attach!r}")
    z, psi, x, y = state[0], state[1], state[4], state[5]
    velocity = (state[6], state[7], state[2], state[3])
    brake_s = brake_time(velocity)
    common = dict(_PAST_TAKEOFF, hover_z_m=z, origin=(x, y, psi))
    if on_attach == "hold":
        end = max(duration_s - landing_time_s(base), brake_s)
        mission = replace(base, start_s=end, end_s=end, **common)
    else:
        start = max(RESUME_LEAD_S, brake_s - base.blend_s)  # the lemniscate's envelope rises as the brake ends
        mission = replace(base, start_s=start, end_s=start + LAP_S * max(int(laps), 1), **common)
    return AttachMission(mission, velocity, brake_s)


def metrics_window(mission: LemniscateMission | AttachMission) -> tuple[float, float]:
    """Where tracking is scored: eq. (17)'s span, or the hover before landing when there is none."""
    if mission.end_s > mission.start_s:
        return (mission.start_s, mission.end_s)
    return (0.0, mission.end_s)
