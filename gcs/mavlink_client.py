"""The ground station's MAVLink endpoint (pymavlink does all framing).

:class:`VehicleClient` wraps a pymavlink connection: it waits for the
vehicle, keeps the latest telemetry with the ground-clock time it arrived,
sends commands and waits for their COMMAND_ACK (retrying, as MAVSDK does),
reads and sets parameters, measures the round trip with TIMESYNC, and
writes every frame it receives or sends to a ``.tlog`` (8-byte big-endian
microsecond timestamp + frame, the format ``mavlogdump.py`` reads).
"""

from __future__ import annotations

import math
import os
import select
import struct
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

from gcs.attitude import euler_yaw_rate, unwrap_to  # noqa: E402

mavlink = mavutil.mavlink
GCS_SYSTEM_ID = 255
GCS_COMPONENT_ID = 190  # MAV_COMP_ID_MISSIONPLANNER, as ground stations use


class ConnectionFailed(RuntimeError):
    """The endpoint is malformed, unreachable or silent."""


@dataclass
class Telemetry:
    """Latest telemetry with its ground-clock arrival time [s, time.monotonic()]."""

    position: tuple[float, float, float, float, float, float] | None = None  # x y z vx vy vz
    position_time: float = -math.inf
    attitude: tuple[float, float, float, float, float, float] | None = None  # roll pitch yaw p q r
    attitude_time: float = -math.inf
    yaw_unwrapped: float | None = None
    heartbeat_time: float = -math.inf
    custom_mode: int | None = None
    armed: bool = False
    system_status: int | None = None
    autopilot: int | None = None
    statustexts: deque = field(default_factory=lambda: deque(maxlen=50))
    crash_reported: str | None = None
    counts: dict[str, int] = field(default_factory=dict)

    def reduced_state(self) -> list[float] | None:
        """(z, psi, dz, dpsi, x, y, dx, dy) from LOCAL_POSITION_NED and ATTITUDE, or None.

        ATTITUDE's rates are body rates; psi_dot comes from H^-1 (issue 3 note).
        """
        if self.position is None or self.attitude is None or self.yaw_unwrapped is None:
            return None
        x, y, z, vx, vy, vz = self.position
        roll, pitch, _, _, q, r = self.attitude
        return [z, self.yaw_unwrapped, vz, euler_yaw_rate(roll, pitch, q, r), x, y, vx, vy]


def parse_connection(url: str) -> str:
    """Validate a pymavlink connection string; return it or raise ConnectionFailed."""
    url = url.strip()
    kinds = ("udpin:", "udpout:", "udp:", "udpbcast:", "tcp:", "tcpin:")
    if url.startswith(kinds):
        rest = url.split(":", 1)[1]
        host, _, port = rest.rpartition(":")
        if not host or not port.isdigit() or not (0 < int(port) < 65536):
            raise ConnectionFailed(
                f"bad connection string {url!r}: expected KIND:HOST:PORT, e.g. udpout:127.0.0.1:14550"
            )
        return url
    if url.startswith("/dev/") or url.upper().startswith("COM"):
        return url
    raise ConnectionFailed(
        f"unknown connection string {url!r}: use udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT or a serial device"
    )


class VehicleClient:
    """One vehicle behind one pymavlink connection."""

    def __init__(
        self,
        url: str,
        tlog_path: str | None = None,
        target_system: int | None = None,
        source_system: int = GCS_SYSTEM_ID,
    ) -> None:
        self.url = parse_connection(url)
        try:
            self.conn = mavutil.mavlink_connection(
                self.url,
                source_system=source_system,
                source_component=GCS_COMPONENT_ID,
                dialect="ardupilotmega",
                autoreconnect=True,
            )
        except OSError as exc:
            raise ConnectionFailed(f"cannot open {url}: {exc.strerror or exc}") from None
        except Exception as exc:  # pymavlink raises plain Exceptions for bad endpoints
            raise ConnectionFailed(f"cannot open {url}: {exc}") from None
        self.conn.mav.robust_parsing = True
        self.target_system = target_system
        self.target_component = 1
        self.telemetry = Telemetry()
        self.tlog = open(tlog_path, "wb") if tlog_path else None  # noqa: SIM115 - closed in close()
        self._tlog_flushed = 0.0
        self.rtt_samples: deque[float] = deque(maxlen=200)
        self.acks: deque = deque(maxlen=50)
        self.params: dict[str, float] = {}
        self.bad_messages = 0
        self.start = time.monotonic()

    # ------------------------------------------------------------------ I/O
    def close(self) -> None:
        """Flush the tlog and close the connection."""
        if self.tlog is not None:
            self.tlog.flush()
            self.tlog.close()
            self.tlog = None
        try:
            self.conn.close()
        except Exception:  # noqa: BLE001 - closing must not fail
            pass

    def _log(self, msg: Any, now_wall: float | None = None) -> None:
        if self.tlog is None:
            return
        usec = int((now_wall if now_wall is not None else time.time()) * 1e6)
        self.tlog.write(struct.pack(">Q", usec) + msg.get_msgbuf())
        mono = time.monotonic()
        if mono - self._tlog_flushed > 0.5:
            self.tlog.flush()
            self._tlog_flushed = mono

    def send(self, msg: Any) -> None:
        """Send a pymavlink message object and log it."""
        try:
            self.conn.mav.send(msg)
        except OSError:
            self.telemetry.counts["send_errors"] = self.telemetry.counts.get("send_errors", 0) + 1
            return
        self._log(msg)

    def time_boot_ms(self) -> int:
        """Ground-station ms since start (for time_boot_ms fields)."""
        return int((time.monotonic() - self.start) * 1000) & 0xFFFFFFFF

    def wait_readable(self, timeout: float) -> None:
        """Block until data may be available or ``timeout`` [s] passes."""
        fd = getattr(self.conn, "fd", None)
        if timeout <= 0:
            return
        if fd is None:
            time.sleep(min(timeout, 0.001))
            return
        try:
            select.select([fd], [], [], timeout)
        except (OSError, ValueError):
            time.sleep(min(timeout, 0.001))

    def poll(self) -> int:
        """Read every frame waiting; update telemetry; return how many were read."""
        n = 0
        while True:
            try:
                msg = self.conn.recv_msg()
            except (OSError, ValueError, struct.error, TypeError, IndexError) as exc:
                self.bad_messages += 1
                if isinstance(exc, ConnectionRefusedError):
                    return n
                continue
            if msg is None:
                return n
            n += 1
            self._handle(msg, time.monotonic())

    def _handle(self, msg: Any, now: float) -> None:
        mtype = msg.get_type()
        if mtype == "BAD_DATA":
            self.bad_messages += 1
            return
        self._log(msg)
        tel = self.telemetry
        tel.counts[mtype] = tel.counts.get(mtype, 0) + 1
        src = msg.get_srcSystem()
        if self.target_system is not None and src != self.target_system and mtype != "TIMESYNC":
            return
        if mtype == "HEARTBEAT":
            if msg.type == mavlink.MAV_TYPE_GCS or msg.autopilot == mavlink.MAV_AUTOPILOT_INVALID:
                return
            if self.target_system is None:
                self.target_system = src
                self.target_component = msg.get_srcComponent()
            tel.heartbeat_time = now
            tel.custom_mode = msg.custom_mode
            tel.armed = bool(msg.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
            tel.system_status = msg.system_status
            tel.autopilot = msg.autopilot
        elif mtype == "LOCAL_POSITION_NED":
            values = (msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz)
            if all(math.isfinite(v) for v in values):
                tel.position = values
                tel.position_time = now
        elif mtype == "ATTITUDE":
            values = (msg.roll, msg.pitch, msg.yaw, msg.rollspeed, msg.pitchspeed, msg.yawspeed)
            if all(math.isfinite(v) for v in values):
                tel.attitude = values
                tel.attitude_time = now
                tel.yaw_unwrapped = msg.yaw if tel.yaw_unwrapped is None else unwrap_to(msg.yaw, tel.yaw_unwrapped)
        elif mtype == "TIMESYNC":
            if msg.tc1 != 0 and msg.ts1 > 0:
                rtt = time.monotonic_ns() - msg.ts1
                if 0 < rtt < 10e9:
                    self.rtt_samples.append(rtt / 1e9)
        elif mtype == "COMMAND_ACK":
            self.acks.append((msg.command, msg.result, now))
        elif mtype == "PARAM_VALUE":
            name = msg.param_id if isinstance(msg.param_id, str) else msg.param_id.decode(errors="replace")
            self.params[name.rstrip("\x00")] = msg.param_value
        elif mtype == "STATUSTEXT":
            text = msg.text if isinstance(msg.text, str) else msg.text.decode(errors="replace")
            tel.statustexts.append((now, msg.severity, text))
            if "crash" in text.lower():
                tel.crash_reported = text

    def pump(self, seconds: float) -> None:
        """Keep reading telemetry for ``seconds``."""
        end = time.monotonic() + seconds
        while True:
            self.poll()
            left = end - time.monotonic()
            if left <= 0:
                return
            self.wait_readable(min(left, 0.05))

    # ------------------------------------------------------------- protocol
    def send_heartbeat(self) -> None:
        """A GCS HEARTBEAT (lets udpin endpoints learn our address)."""
        self.send(self.conn.mav.heartbeat_encode(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0))

    def wait_vehicle(self, timeout: float) -> None:
        """Wait for a vehicle HEARTBEAT, sending ours meanwhile; raise ConnectionFailed on time-out."""
        end = time.monotonic() + timeout
        next_hb = 0.0
        while time.monotonic() < end:
            if time.monotonic() >= next_hb:
                self.send_heartbeat()
                next_hb = time.monotonic() + 0.5
            self.poll()
            if self.telemetry.heartbeat_time > -math.inf:
                return
            self.wait_readable(0.05)
        raise ConnectionFailed(f"no vehicle HEARTBEAT on {self.url} within {timeout:g} s (is the vehicle running?)")

    def command_long(self, command: int, params: tuple[float, ...], timeout: float = 0.6, retries: int = 3) -> int:
        """Send COMMAND_LONG and wait for its COMMAND_ACK; return the MAV_RESULT.

        Retried ``retries`` times after ``timeout`` [s] each (as MAVSDK does);
        the vehicle must handle the copies idempotently.
        """
        p = tuple(params) + (0.0,) * (7 - len(params))
        for attempt in range(retries + 1):
            sent = time.monotonic()
            self.send(
                self.conn.mav.command_long_encode(self.target_system or 1, self.target_component, command, attempt, *p)
            )
            while time.monotonic() - sent < timeout:
                self.poll()
                for cmd, result, when in list(self.acks):
                    if cmd == command and when >= sent:
                        return int(result)
                self.wait_readable(0.01)
        raise ConnectionFailed(f"no COMMAND_ACK for command {command} from {self.url} after {retries + 1} tries")

    def set_message_interval(self, message_id: int, rate_hz: float) -> int:
        """MAV_CMD_SET_MESSAGE_INTERVAL for one message."""
        return self.command_long(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, (message_id, 1e6 / rate_hz))

    def get_param(self, name: str, timeout: float = 1.0, retries: int = 3) -> float | None:
        """PARAM_REQUEST_READ; the value or None if the vehicle never answers."""
        for _ in range(retries):
            self.params.pop(name, None)
            self.send(
                self.conn.mav.param_request_read_encode(
                    self.target_system or 1, self.target_component, name.encode(), -1
                )
            )
            end = time.monotonic() + timeout
            while time.monotonic() < end:
                self.poll()
                if name in self.params:
                    return self.params[name]
                self.wait_readable(0.01)
        return None

    def set_param(self, name: str, value: float, timeout: float = 1.0, retries: int = 3) -> float | None:
        """PARAM_SET and wait for the PARAM_VALUE echo; the value the vehicle reports."""
        for _ in range(retries):
            self.params.pop(name, None)
            self.send(
                self.conn.mav.param_set_encode(
                    self.target_system or 1,
                    self.target_component,
                    name.encode(),
                    float(value),
                    mavlink.MAV_PARAM_TYPE_REAL32,
                )
            )
            end = time.monotonic() + timeout
            while time.monotonic() < end:
                self.poll()
                if name in self.params:
                    return self.params[name]
                self.wait_readable(0.01)
        return None

    def send_timesync(self) -> None:
        """TIMESYNC request; the reply's ts1 gives the round trip."""
        self.send(self.conn.mav.timesync_encode(0, time.monotonic_ns()))

    def measured_rtt(self) -> float | None:
        """Median TIMESYNC round trip [s], or None without samples."""
        if not self.rtt_samples:
            return None
        values = sorted(self.rtt_samples)
        return values[len(values) // 2]

    def send_attitude_target(
        self, quaternion: tuple[float, float, float, float], body_rates: tuple[float, float, float], thrust: float
    ) -> None:
        """SET_ATTITUDE_TARGET with attitude, body-rate feed-forward and thrust (type_mask 0)."""
        self.send(
            self.conn.mav.set_attitude_target_encode(
                self.time_boot_ms(),
                self.target_system or 1,
                self.target_component,
                0,
                [float(v) for v in quaternion],
                float(body_rates[0]),
                float(body_rates[1]),
                float(body_rates[2]),
                float(thrust),
            )
        )
