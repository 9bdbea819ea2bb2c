"""GLOBAL_POSITION_INT, HOME_POSITION, EXTENDED_SYS_STATE, GPS_RAW_INT, EKF_STATUS_REPORT: what ground stations
expect besides NED.

MAVSDK's position telemetry, MAVProxy's and QGroundControl's maps read
GLOBAL_POSITION_INT and HOME_POSITION, and MAVSDK's landed state comes from
EXTENDED_SYS_STATE.  The simulated vehicle lives in a local NED frame whose
origin is the flavour's fake home (ArduPilot SITL's CMAC, PX4 SITL's Zurich
field); the local offsets become latitude/longitude on a spherical Earth
(flat-Earth conversion, exact enough for a flight of some metres).

GPS_RAW_INT and EKF_STATUS_REPORT say whether the (simulated) GPS has a fix
and the EKF uses it, as ArduCopter reports them: before ``SIM_GPS1_LCKTIME``
seconds after boot no fix and the EKF in constant-position mode, afterwards a
3D fix and the flags a ground station waits for before arming (what
``gcs demo --ardupilot-sitl`` waits for; docs/wire.md).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

#: Mean Earth radius [m].
EARTH_RADIUS_M = 6371000.0
MAV_VTOL_STATE_UNDEFINED = 0

# EKF_STATUS_FLAGS (MAVLink ardupilotmega), as ArduPilot's EKF3 sets them (NavEKF3_core::send_status_report)
EKF_ATTITUDE = 1
EKF_VELOCITY_HORIZ = 2
EKF_VELOCITY_VERT = 4
EKF_POS_HORIZ_REL = 8
EKF_POS_HORIZ_ABS = 16
EKF_POS_VERT_ABS = 32
EKF_CONST_POS_MODE = 128
EKF_PRED_POS_HORIZ_REL = 256
EKF_PRED_POS_HORIZ_ABS = 512
#: No GPS yet: attitude, velocities and height, horizontal position held constant (AID_NONE).
EKF_FLAGS_NO_GPS = EKF_ATTITUDE | EKF_VELOCITY_HORIZ | EKF_VELOCITY_VERT | EKF_POS_VERT_ABS | EKF_CONST_POS_MODE
#: Navigating on GPS (AID_ABSOLUTE): relative and absolute horizontal position, and their predictions.
EKF_FLAGS_GPS = (EKF_ATTITUDE | EKF_VELOCITY_HORIZ | EKF_VELOCITY_VERT | EKF_POS_HORIZ_REL | EKF_POS_HORIZ_ABS
                 | EKF_POS_VERT_ABS | EKF_PRED_POS_HORIZ_REL | EKF_PRED_POS_HORIZ_ABS)
GPS_FIX_TYPE_NO_FIX = 1
GPS_FIX_TYPE_3D_FIX = 3


def gps_locked(ap: Any, now: float) -> bool:
    """Whether the GPS has its fix (and the EKF uses it) at vehicle time ``now`` [s since boot]."""
    try:
        lock_time = ap.params.get("SIM_GPS1_LCKTIME")
    except KeyError:  # a flavour without the parameter: locked from boot
        return True
    return now >= lock_time


def ned_to_global(home: Sequence[float], x: float, y: float, z: float) -> tuple[float, float, float]:
    """(lat deg, lon deg, alt m AMSL) of the NED offset (x north, y east, z down) from ``home``."""
    lat0, lon0, alt0 = home
    lat = lat0 + math.degrees(x / EARTH_RADIUS_M)
    lon = lon0 + math.degrees(y / (EARTH_RADIUS_M * math.cos(math.radians(lat0))))
    return lat, lon, alt0 - z


def send(mav: Any, name: str, ap: Any, time_boot_ms: int) -> bool:
    """Send one of the extra streams for the autopilot ``ap``; False if ``name`` is not one."""
    s = ap.state
    home = ap.flavour.home
    if name == "GLOBAL_POSITION_INT":
        lat, lon, alt = ned_to_global(home, s[0], s[1], s[2])
        hdg = int(round(math.degrees(s[8]) * 100.0)) % 36000
        mav.global_position_int_send(
            time_boot_ms,
            int(round(lat * 1e7)),
            int(round(lon * 1e7)),
            int(round(alt * 1000.0)),
            int(round(-s[2] * 1000.0)),
            _cm(s[3]),
            _cm(s[4]),
            _cm(s[5]),
            hdg,
        )
    elif name == "HOME_POSITION":  # where this vehicle started (a fleet: each its own spot of the shared frame)
        north, east = getattr(ap, "start_xy", (0.0, 0.0))
        lat0, lon0, alt0 = ned_to_global(home, north, east, 0.0)
        mav.home_position_send(
            int(round(lat0 * 1e7)),
            int(round(lon0 * 1e7)),
            int(round(alt0 * 1000.0)),
            north,
            east,
            0.0,
            [1.0, 0.0, 0.0, 0.0],
            0.0,
            0.0,
            0.0,
            time_boot_ms * 1000,
        )
    elif name == "EXTENDED_SYS_STATE":
        mav.extended_sys_state_send(MAV_VTOL_STATE_UNDEFINED, ap.landed_state)
    elif name == "GPS_RAW_INT":
        if gps_locked(ap, time_boot_ms / 1000.0):
            lat, lon, alt = ned_to_global(home, s[0], s[1], s[2])
            speed = math.hypot(s[3], s[4])
            course = int(round(math.degrees(math.atan2(s[4], s[3])) * 100.0)) % 36000 if speed > 0.1 else 0
            mav.gps_raw_int_send(time_boot_ms * 1000, GPS_FIX_TYPE_3D_FIX, int(round(lat * 1e7)),
                                 int(round(lon * 1e7)), int(round(alt * 1000.0)), 121, 200,
                                 min(int(round(speed * 100.0)), 65534), course, 10)
        else:
            mav.gps_raw_int_send(time_boot_ms * 1000, GPS_FIX_TYPE_NO_FIX, 0, 0, 0, 65535, 65535, 65535, 65535, 0)
    elif name == "EKF_STATUS_REPORT":
        flags = EKF_FLAGS_GPS if gps_locked(ap, time_boot_ms / 1000.0) else EKF_FLAGS_NO_GPS
        mav.ekf_status_report_send(flags, 0.0, 0.0, 0.0, 0.0, 0.0)
    else:
        return False
    return True


def _cm(v: float) -> int:
    """m/s -> cm/s clamped to int16."""
    return max(-32768, min(32767, int(round(v * 100.0))))
