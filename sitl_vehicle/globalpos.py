"""GLOBAL_POSITION_INT, HOME_POSITION and EXTENDED_SYS_STATE: what ground stations expect besides NED.

MAVSDK's position telemetry, MAVProxy's and QGroundControl's maps read
GLOBAL_POSITION_INT and HOME_POSITION, and MAVSDK's landed state comes from
EXTENDED_SYS_STATE.  The simulated vehicle lives in a local NED frame whose
origin is the flavour's fake home (ArduPilot SITL's CMAC, PX4 SITL's Zurich
field); the local offsets become latitude/longitude on a spherical Earth
(flat-Earth conversion, exact enough for a flight of some metres).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

#: Mean Earth radius [m].
EARTH_RADIUS_M = 6371000.0
MAV_VTOL_STATE_UNDEFINED = 0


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
    else:
        return False
    return True


def _cm(v: float) -> int:
    """m/s -> cm/s clamped to int16."""
    return max(-32768, min(32767, int(round(v * 100.0))))
