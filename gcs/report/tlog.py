"""Reading a flight's telemetry log (tlog) into arrays: the I/O edge of ``gcs identify``.

A tlog is the format MAVProxy and QGroundControl write (and ``gcs fly`` with ``--tlog``): each
MAVLink frame preceded by an 8-byte big-endian Unix time in microseconds, stamped by the ground at
send or at receive.  pymavlink parses it; this module only sorts the messages the identification
needs into plain numpy columns (the fitting itself, :mod:`gcs.control.identification`, sees no
files).

Frames: angles are Euler roll, pitch, yaw (ZYX, NED body) [rad], positions and velocities
LOCAL_POSITION_NED [m, m/s, NED].  ``t`` is the tlog's own stamp [s, Unix]; ``boot_s`` the
vehicle's ``time_boot_ms`` / 1000 where the message has one [s, vehicle clock].
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np


def quaternion_to_euler(w: float, x: float, y: float, z: float) -> tuple[float, float, float]:
    """(roll, pitch, yaw) [rad] of a unit quaternion (ZYX Euler angles, as MAVLink's ATTITUDE)."""
    roll = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2.0 * (w * y - z * x))))
    yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return roll, pitch, yaw


@dataclass
class FlightLog:
    """The identification's columns of one tlog (each a dict of equal-length numpy arrays).

    Attributes
    ----------
    setpoints : dict
        SET_ATTITUDE_TARGET as sent by the ground: ``t`` [s, Unix], ``boot_s`` (the sender's
        time_boot_ms / 1000) [s], ``roll``, ``pitch``, ``yaw`` [rad], ``roll_rate``, ``pitch_rate``,
        ``yaw_rate`` (body rates) [rad/s], ``thrust`` [normalised 0..1], ``type_mask``.
    attitude : dict
        ATTITUDE: ``t``, ``boot_s``, ``roll``, ``pitch``, ``yaw`` [rad], ``rollspeed``,
        ``pitchspeed``, ``yawspeed`` [rad/s].
    target : dict
        ATTITUDE_TARGET (the autopilot's own shaped target, when it sends one): ``t``, ``boot_s``,
        ``roll``, ``pitch``, ``yaw`` [rad], ``thrust``.
    position : dict
        LOCAL_POSITION_NED: ``t``, ``boot_s``, ``x``, ``y``, ``z`` [m], ``vx``, ``vy``, ``vz`` [m/s].
    """

    setpoints: dict = field(default_factory=dict)
    attitude: dict = field(default_factory=dict)
    target: dict = field(default_factory=dict)
    position: dict = field(default_factory=dict)


def read_tlog(path: str | Path, vehicle_system: int | None = None) -> FlightLog:
    """Read the identification's messages from a tlog.

    Parameters
    ----------
    path : str or Path
        The tlog.
    vehicle_system : int or None
        MAVLink system id of the vehicle (telemetry is kept from it only); None: the system of the
        first ATTITUDE.

    Returns
    -------
    FlightLog
        Empty dicts for messages the log does not hold.
    """
    from pymavlink import mavutil

    conn = mavutil.mavlink_connection(str(path), robust_parsing=True)
    rows: dict[str, list] = {"SET_ATTITUDE_TARGET": [], "ATTITUDE": [], "ATTITUDE_TARGET": [],
                             "LOCAL_POSITION_NED": []}
    try:
        while True:
            msg = conn.recv_match(type=list(rows))
            if msg is None:
                break
            kind = msg.get_type()
            t = float(msg._timestamp)
            if kind == "SET_ATTITUDE_TARGET":
                r, p, y = quaternion_to_euler(*msg.q)
                rows[kind].append((t, msg.time_boot_ms / 1000.0, r, p, y, msg.body_roll_rate, msg.body_pitch_rate,
                                   msg.body_yaw_rate, msg.thrust, msg.type_mask))
                continue
            if vehicle_system is None and kind == "ATTITUDE":
                vehicle_system = msg.get_srcSystem()
            if msg.get_srcSystem() != vehicle_system:
                continue
            if kind == "ATTITUDE":
                rows[kind].append((t, msg.time_boot_ms / 1000.0, msg.roll, msg.pitch, msg.yaw, msg.rollspeed,
                                   msg.pitchspeed, msg.yawspeed))
            elif kind == "ATTITUDE_TARGET":
                r, p, y = quaternion_to_euler(*msg.q)
                rows[kind].append((t, msg.time_boot_ms / 1000.0, r, p, y, msg.thrust))
            else:
                rows[kind].append((t, msg.time_boot_ms / 1000.0, msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz))
    finally:
        conn.close()
    names = {
        "SET_ATTITUDE_TARGET": ("t", "boot_s", "roll", "pitch", "yaw", "roll_rate", "pitch_rate", "yaw_rate",
                                "thrust", "type_mask"),
        "ATTITUDE": ("t", "boot_s", "roll", "pitch", "yaw", "rollspeed", "pitchspeed", "yawspeed"),
        "ATTITUDE_TARGET": ("t", "boot_s", "roll", "pitch", "yaw", "thrust"),
        "LOCAL_POSITION_NED": ("t", "boot_s", "x", "y", "z", "vx", "vy", "vz"),
    }

    def columns(kind: str) -> dict:
        data = rows[kind]
        if not data:
            return {}
        arr = np.asarray(data, dtype=float)
        return {name: arr[:, i] for i, name in enumerate(names[kind])}

    return FlightLog(columns("SET_ATTITUDE_TARGET"), columns("ATTITUDE"), columns("ATTITUDE_TARGET"),
                     columns("LOCAL_POSITION_NED"))


def read_schedule(path: str | Path) -> list[tuple[str, float]]:
    """The blocks of an identification flight's ``schedule.json``: [(label, start [s, Unix]), ...].

    Each block ends where the next one starts (the last entry only closes the one before it).
    """
    data = json.loads(Path(path).read_text())
    return [(str(b["label"]), float(b["t_unix"])) for b in data["schedule"]]


#: The columns :func:`write_compact` keeps of each message.
COMPACT_COLUMNS = {
    "setpoints": ("t", "roll", "pitch", "yaw", "roll_rate", "pitch_rate", "yaw_rate", "thrust", "type_mask"),
    "attitude": ("t", "boot_s", "roll", "pitch", "yaw"),
    "target": ("t", "roll", "pitch"),
    "position": ("t", "boot_s", "z", "vz"),
}


def write_compact(log: FlightLog, schedule: list[tuple[str, float]], path: str | Path) -> None:
    """Write the identification's columns over the schedule's span as a small compressed npz.

    Times become float32 seconds after the schedule's first entry (``t0``, stored as float64), so
    a 100 Hz flight of a few minutes fits in a few hundred kB.  Keys: ``<message>_<column>``,
    ``schedule_labels``, ``schedule_t`` (relative), ``t0``.
    """
    t0, t1 = schedule[0][1], schedule[-1][1]
    out: dict = {"t0": np.float64(t0), "schedule_labels": np.array([label for label, _ in schedule]),
                 "schedule_t": np.array([t - t0 for _, t in schedule], dtype=np.float64)}
    for kind, cols in COMPACT_COLUMNS.items():
        data = getattr(log, kind)
        if not data:
            continue
        m = (data["t"] >= t0 - 2.0) & (data["t"] <= t1)
        for c in cols:
            v = data[c][m]
            if c == "t":
                v = v - t0
            elif c == "boot_s":
                v = v - data["boot_s"][m][0]
            out[f"{kind}_{c}"] = v.astype(np.float32)
    np.savez_compressed(path, **out)


def read_compact(path: str | Path) -> tuple[FlightLog, list[tuple[str, float]]]:
    """Read :func:`write_compact`'s file back: the log (times relative to ``t0``) and its schedule."""
    with np.load(path) as z:
        log = FlightLog()
        for kind, cols in COMPACT_COLUMNS.items():
            if f"{kind}_t" in z:
                setattr(log, kind, {c: z[f"{kind}_{c}"].astype(float) for c in cols})
        schedule = [(str(label), float(t)) for label, t in zip(z["schedule_labels"], z["schedule_t"])]
    return log, schedule
