"""Autopilot profiles: what the ground station sends to each kind of autopilot.

The control law produces the eq. (4) angles, Euler-rate feed-forward and the
thrust acceleration nu_z.  A profile knows the autopilot's mode numbers, the
setup it needs before attitude targets mean what eq. (2) means, and how
nu_z becomes the normalised ``thrust`` field of SET_ATTITUDE_TARGET.
"""

from __future__ import annotations

from dataclasses import dataclass

from gcs.reduced_model import GRAVITY_M_S2

MAV_AUTOPILOT_ARDUPILOTMEGA = 3
MAV_AUTOPILOT_PX4 = 12


@dataclass(frozen=True)
class ArduPilotProfile:
    """ArduPilot Copter (GUIDED_NOGPS, GUID_OPTIONS bit 3 "thrust as thrust").

    With GUID_OPTIONS & 8 the ``thrust`` field is normalised collective
    thrust and ArduCopter applies its angle boost (divides by cos tilt):
    exactly eq. (2)'s tilt compensation, so the ground sends the *level*
    thrust hover * (g - nu_z) / g.  Without the bit, thrust would mean a
    climb rate (autopilots.md item 5): the ground sets the bit or refuses.
    """

    name: str = "ardupilot"
    autopilot_id: int = MAV_AUTOPILOT_ARDUPILOTMEGA
    attitude_mode: str = "GUIDED_NOGPS"
    attitude_mode_number: int = 20
    land_mode_number: int = 9
    modes: tuple[tuple[str, int], ...] = (
        ("STABILIZE", 0),
        ("ALT_HOLD", 2),
        ("GUIDED", 4),
        ("LOITER", 5),
        ("RTL", 6),
        ("LAND", 9),
        ("GUIDED_NOGPS", 20),
    )
    thrust_option_param: str = "GUID_OPTIONS"
    thrust_option_bit: int = 8
    hover_param: str = "MOT_THST_HOVER"
    setpoint_timeout_param: str = "GUID_TIMEOUT"
    default_setpoint_timeout_s: float = 3.0
    tilt_compensated: bool = True

    def mode_number(self, name: str) -> int:
        """Custom-mode number of a mode name."""
        for mode, number in self.modes:
            if mode == name.upper():
                return number
        raise ValueError(f"{self.name} has no mode {name!r}; known: {', '.join(m for m, _ in self.modes)}")

    def mode_name(self, number: int) -> str:
        """Mode name of a custom-mode number (or 'MODE<n>')."""
        for mode, n in self.modes:
            if n == number:
                return mode
        return f"MODE{number}"

    def in_attitude_mode(self, custom_mode: int) -> bool:
        """True when a HEARTBEAT's custom_mode is the attitude-target mode."""
        return custom_mode in (self.attitude_mode_number, 4)

    def normalised_thrust(
        self, thrust_accel: float, roll: float, pitch: float, hover_thrust: float, gravity: float = GRAVITY_M_S2
    ) -> float:
        """``thrust`` field for nu_z: level thrust hover (g - nu_z)/g, clamped to [0, 1]."""
        value = hover_thrust * (gravity - thrust_accel) / gravity
        return min(max(value, 0.0), 1.0)


PROFILES = {"ardupilot": ArduPilotProfile()}


def profile_for(name: str, heartbeat_autopilot: int | None = None) -> ArduPilotProfile:
    """Pick a profile by name, or by the HEARTBEAT's autopilot field for ``auto``."""
    if name == "auto":
        if heartbeat_autopilot == MAV_AUTOPILOT_ARDUPILOTMEGA:
            return PROFILES["ardupilot"]
        raise ValueError(
            f"cannot auto-detect the autopilot from HEARTBEAT autopilot={heartbeat_autopilot}; supported: ardupilot (3)"
        )
    if name not in PROFILES:
        raise ValueError(f"unknown autopilot {name!r}; supported: {', '.join(PROFILES)}")
    return PROFILES[name]
