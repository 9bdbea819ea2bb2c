"""Autopilot flavours: what the vehicle looks like on the wire.

A flavour holds the parts that differ between autopilot families: the
HEARTBEAT identity and flags, the flight-mode numbers, which modes take
external attitude setpoints, and how the SET_ATTITUDE_TARGET thrust is read.
Only ArduPilot (ArduCopter) exists for now; a PX4 flavour would add its own
modes (OFFBOARD), base/custom mode encoding and a thrust without tilt
compensation (NOTES.md, "How yaw and thrust travel on a real link").
"""

from __future__ import annotations

from dataclasses import dataclass, field

from sitl_vehicle.wire import GUID_OPTION_THRUST_AS_THRUST

# MAVLink enum values used here (common.xml)
MAV_TYPE_QUADROTOR = 2
MAV_AUTOPILOT_ARDUPILOTMEGA = 3
MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1
MAV_MODE_FLAG_GUIDED_ENABLED = 8
MAV_MODE_FLAG_STABILIZE_ENABLED = 16
MAV_MODE_FLAG_MANUAL_INPUT_ENABLED = 64
MAV_MODE_FLAG_SAFETY_ARMED = 128
MAV_STATE_STANDBY = 3
MAV_STATE_ACTIVE = 4
MAV_STATE_CRITICAL = 5


@dataclass(frozen=True)
class Flavour:
    """Wire identity and mode semantics of one autopilot family.

    Attributes
    ----------
    name : str
        Command-line name (``--autopilot``).
    mav_type, mav_autopilot : int
        HEARTBEAT type and autopilot.
    modes : dict
        Mode name -> custom mode number (the supported ones).
    start_mode : int
        Mode after boot.
    guided_modes : frozenset of int
        Modes that accept SET_ATTITUDE_TARGET.
    land_mode : int
        The mode that descends and disarms.
    angle_boost : bool
        True if normalised thrust setpoints get the onboard tilt compensation
        (ArduPilot's angle boost); PX4 does not.
    """

    name: str
    mav_type: int
    mav_autopilot: int
    modes: dict[str, int]
    start_mode: int
    guided_modes: frozenset[int]
    land_mode: int
    angle_boost: bool = True
    _names: dict[int, str] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "_names", {v: k for k, v in self.modes.items()})

    def mode_name(self, mode: int) -> str:
        """Name of a mode number (``MODE<n>`` if unknown)."""
        return self._names.get(mode, f"MODE{mode}")

    def supports_mode(self, mode: int) -> bool:
        """Whether the vehicle can switch to this custom mode."""
        return mode in self._names

    def base_mode(self, mode: int, armed: bool) -> int:
        """HEARTBEAT base_mode flags.

        ArduCopter (GCS_MAVLINK_Copter::base_mode): STABILIZE_ENABLED and
        MANUAL_INPUT_ENABLED always, GUIDED_ENABLED while position control
        runs (GUIDED here), SAFETY_ARMED when armed, CUSTOM_MODE_ENABLED.
        """
        flags = (
            MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
            | MAV_MODE_FLAG_STABILIZE_ENABLED
            | MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
        )
        if mode == self.modes.get("GUIDED"):
            flags |= MAV_MODE_FLAG_GUIDED_ENABLED
        if armed:
            flags |= MAV_MODE_FLAG_SAFETY_ARMED
        return flags

    def system_status(self, armed: bool, crashed: bool) -> int:
        """HEARTBEAT system_status: CRITICAL after a crash, ACTIVE armed, else STANDBY."""
        if crashed:
            return MAV_STATE_CRITICAL
        return MAV_STATE_ACTIVE if armed else MAV_STATE_STANDBY

    def thrust_is_thrust(self, guid_options: int) -> bool:
        """Whether SET_ATTITUDE_TARGET thrust means thrust (else climb rate).

        ArduCopter: GUID_OPTIONS bit 3 (8) "SetAttitudeTarget_ThrustAsThrust".
        """
        return bool(guid_options & GUID_OPTION_THRUST_AS_THRUST)


ARDUPILOT = Flavour(
    name="ardupilot",
    mav_type=MAV_TYPE_QUADROTOR,
    mav_autopilot=MAV_AUTOPILOT_ARDUPILOTMEGA,
    modes={"STABILIZE": 0, "GUIDED": 4, "LAND": 9, "GUIDED_NOGPS": 20},
    start_mode=0,
    guided_modes=frozenset({4, 20}),
    land_mode=9,
)

FLAVOURS: dict[str, Flavour] = {ARDUPILOT.name: ARDUPILOT}
