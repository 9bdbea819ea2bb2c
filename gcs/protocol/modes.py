"""Flight-mode numbers and their HEARTBEAT encoding, shared by the ground station and the emulated vehicle.

ArduCopter puts its mode number (``mode.h``) straight into ``custom_mode``.
PX4 packs a main mode and a sub mode (``px4_custom_mode.h``): the main mode in
bits 16-23, the sub mode in bits 24-31 (``get_mavlink_navigation_mode`` in
PX4's ``commander``).  Both sides import these numbers from here, so the
ground and the emulator can never disagree on them.
"""

from __future__ import annotations

#: MAV_AUTOPILOT (common.xml)
MAV_AUTOPILOT_ARDUPILOTMEGA = 3
MAV_AUTOPILOT_PX4 = 12
#: MAV_MODE_FLAG (common.xml)
MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1

# PX4 main modes (px4_custom_mode.h)
PX4_MAIN_MANUAL = 1
PX4_MAIN_ALTCTL = 2
PX4_MAIN_POSCTL = 3
PX4_MAIN_AUTO = 4
PX4_MAIN_ACRO = 5
PX4_MAIN_OFFBOARD = 6
PX4_MAIN_STABILIZED = 7
PX4_MAIN_TERMINATION = 10
# PX4 sub modes of AUTO
PX4_SUB_AUTO_TAKEOFF = 2
PX4_SUB_AUTO_LOITER = 3
PX4_SUB_AUTO_MISSION = 4
PX4_SUB_AUTO_RTL = 5
PX4_SUB_AUTO_LAND = 6
PX4_SUB_AUTO_FOLLOW_TARGET = 8
PX4_SUB_AUTO_PRECLAND = 9
PX4_SUB_AUTO_EXTERNAL1 = 11
PX4_SUB_AUTO_EXTERNAL8 = 18
#: The AUTO sub modes PX4's commander accepts in DO_SET_MODE (``Commander::handle_command``); any other
#: non-zero sub mode is refused ("Unsupported auto mode"), sub mode 0 means AUTO_MISSION.
PX4_AUTO_SUB_MODES = frozenset({PX4_SUB_AUTO_TAKEOFF, PX4_SUB_AUTO_LOITER, PX4_SUB_AUTO_MISSION, PX4_SUB_AUTO_RTL,
                                PX4_SUB_AUTO_LAND, PX4_SUB_AUTO_FOLLOW_TARGET, PX4_SUB_AUTO_PRECLAND,
                                *range(PX4_SUB_AUTO_EXTERNAL1, PX4_SUB_AUTO_EXTERNAL8 + 1)})


def px4_custom_mode(main_mode: int, sub_mode: int = 0) -> int:
    """HEARTBEAT ``custom_mode`` of a PX4 main/sub mode (main in bits 16-23, sub in bits 24-31)."""
    return ((int(main_mode) & 0xFF) << 16) | ((int(sub_mode) & 0xFF) << 24)


def px4_split_mode(custom_mode: int) -> tuple[int, int]:
    """``(main_mode, sub_mode)`` of a PX4 HEARTBEAT ``custom_mode``."""
    return (int(custom_mode) >> 16) & 0xFF, (int(custom_mode) >> 24) & 0xFF
