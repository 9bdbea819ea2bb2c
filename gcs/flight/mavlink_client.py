"""The ground station's MAVLink endpoint (pymavlink does all framing).

:class:`VehicleClient` wraps a pymavlink connection: it waits for the
vehicle, keeps the latest telemetry with the ground-clock time it arrived,
sends commands and waits for their COMMAND_ACK (retrying, as MAVSDK does),
reads and sets parameters, measures the round trip with TIMESYNC, and
writes every frame it receives or sends to a ``.tlog`` (8-byte big-endian
microsecond timestamp + frame, the format ``mavlogdump.py`` reads).
"""

from __future__ import annotations

import errno
import math
import os
import select
import socket
import struct
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

from gcs.control.attitude import euler_yaw_rate, unwrap_to  # noqa: E402
from gcs.protocol.endpoint import is_loopback  # noqa: E402
from gcs.protocol.params import MAV_PARAM_TYPE_REAL32, decode_param_value, encode_param_value  # noqa: E402

mavlink = mavutil.mavlink
GCS_SYSTEM_ID = 255
GCS_COMPONENT_ID = 190  # MAV_COMP_ID_MISSIONPLANNER, as ground stations use
#: How often the ground station sends its HEARTBEAT [s] (1 Hz, as MAVLink ground stations do).
GCS_HEARTBEAT_INTERVAL_S = 1.0
#: Datagrams read by one :meth:`VehicleClient.poll` at most (a flood must not starve the control loop).
MAX_DATAGRAMS_PER_POLL = 500
#: Plausibility bounds of telemetry (beyond them a value is corrupt, not a state).
MAX_POSITION_M = 1e4
MAX_SPEED_M_S = 1e3
MAX_ANGLE_RAD = 3.2  # ATTITUDE angles are in [-pi, pi]
MAX_RATE_RAD_S = 100.0


class ConnectionFailed(RuntimeError):
    """The endpoint is malformed, unreachable or silent."""


@dataclass
class SampleClock:
    """Maps the vehicle's time_boot_ms stamps to the ground clock.

    The offset is the smallest (arrival - stamp) seen over the last
    ``window`` samples: the stamp plus the fastest observed transit.  A
    sample's ground time is then its own stamp plus that offset, so a
    ground station that was descheduled for a few milliseconds still knows
    when the vehicle took the sample (the predictor's injection compares
    the measurement with the prediction for that moment).  A reboot of the
    vehicle (stamps jumping back) resets it.

    A vehicle clock that runs at another rate than the ground's (PX4's SITL with SIH: 1.7 % slow)
    makes (arrival - stamp) grow steadily, and the window's minimum is then its oldest sample: the
    samples would look ``rate x window`` old (90 ms at 100 Hz).  So the rate is estimated too: a
    least-squares line through the minima of 0.5 s buckets over the last 20 s of stamps; beyond
    ``rate_threshold`` (below it a line through transit jitter) the window's minimum is taken of
    the offsets with the line's slope removed, and the ground time is stamp (1 + rate) + that
    minimum.
    """

    window: int = 500
    rate_threshold: float = 1e-3
    bucket_s: float = 0.5
    buckets: int = 40
    #: (sample number, offset) with increasing offsets: the sliding-window minimum is the first
    _offsets: deque = field(default_factory=deque)
    _samples: int = 0
    _last_stamp: float = -math.inf
    #: The last ``window`` samples' (number, stamp, arrival - stamp), to rebuild the minimum when the rate changes.
    _raw: deque = field(default_factory=deque)
    #: Closed buckets' (stamp at the minimum, minimum offset).
    _minima: deque = field(default_factory=deque)
    _bucket: list | None = None  # [start stamp, stamp at min, min offset]
    #: The estimated rate of (arrival - stamp) per second of stamp (0 below ``rate_threshold``).
    rate: float = 0.0

    def ground_time(self, stamp_s: float, arrival: float) -> float:
        """Ground-clock time of a sample stamped ``stamp_s`` on the vehicle that arrived at ``arrival``."""
        if stamp_s <= 0.0 or not math.isfinite(stamp_s):
            return arrival
        if stamp_s < self._last_stamp - 1.0:  # vehicle clock restarted
            self._offsets.clear()
            self._raw.clear()
            self._minima.clear()
            self._bucket = None
            self.rate = 0.0
        self._last_stamp = stamp_s
        raw = arrival - stamp_s
        self._samples += 1
        self._raw.append((self._samples, stamp_s, raw))
        if len(self._raw) > self.window:
            self._raw.popleft()
        if self._track_rate(stamp_s, raw):
            self._rebuild()
        else:
            self._push(self._samples, raw - self.rate * stamp_s)
        return min(stamp_s * (1.0 + self.rate) + self._offsets[0][1], arrival)

    def map_time(self, stamp_s: float, arrival: float) -> float:
        """Like :meth:`ground_time`, for another stream of the same vehicle clock: maps without learning."""
        if stamp_s <= 0.0 or not math.isfinite(stamp_s) or not self._offsets:
            return arrival
        return min(stamp_s * (1.0 + self.rate) + self._offsets[0][1], arrival)

    def _push(self, number: int, offset: float) -> None:
        offsets = self._offsets
        while offsets and offsets[-1][1] >= offset:  # never the minimum again while this one is in the window
            offsets.pop()
        offsets.append((number, offset))
        if offsets[0][0] <= number - self.window:
            offsets.popleft()

    def _rebuild(self) -> None:
        self._offsets.clear()
        for number, stamp, raw in self._raw:
            self._push(number, raw - self.rate * stamp)

    def _track_rate(self, stamp_s: float, raw: float) -> bool:
        """Update the buckets; True when the rate estimate changed."""
        b = self._bucket
        if b is None:
            self._bucket = [stamp_s, stamp_s, raw]
            return False
        if raw < b[2]:
            b[1], b[2] = stamp_s, raw
        if stamp_s - b[0] < self.bucket_s:
            return False
        self._minima.append((b[1], b[2]))
        if len(self._minima) > self.buckets:
            self._minima.popleft()
        self._bucket = [stamp_s, stamp_s, raw]
        if len(self._minima) < 6:  # 3 s of stamps before a rate is believed
            return False
        n = len(self._minima)
        ms = sum(m[0] for m in self._minima) / n
        mo = sum(m[1] for m in self._minima) / n
        sxx = sum((m[0] - ms) ** 2 for m in self._minima)
        slope = sum((m[0] - ms) * (m[1] - mo) for m in self._minima) / sxx if sxx > 0.0 else 0.0
        rate = slope if abs(slope) > self.rate_threshold else 0.0
        if rate == self.rate or (rate != 0.0 and abs(rate - self.rate) < 0.05 * self.rate_threshold):
            return False
        self.rate = rate
        return True


@dataclass
class Telemetry:
    """Latest telemetry with its ground-clock arrival time [s, time.monotonic()]."""

    position: tuple[float, float, float, float, float, float] | None = None  # x y z vx vy vz
    position_time: float = -math.inf
    sample_clock: SampleClock = field(default_factory=lambda: SampleClock())
    attitude: tuple[float, float, float, float, float, float] | None = None  # roll pitch yaw p q r
    attitude_time: float = -math.inf
    #: When the vehicle took the latest ATTITUDE, on the ground clock (its stamp mapped as LOCAL_POSITION_NED's)
    attitude_sample_time: float = -math.inf
    yaw_unwrapped: float | None = None
    heartbeat_time: float = -math.inf
    custom_mode: int | None = None
    armed: bool = False
    system_status: int | None = None
    autopilot: int | None = None
    statustexts: deque = field(default_factory=lambda: deque(maxlen=50))
    crash_reported: str | None = None
    #: MAV_LANDED_STATE of the latest EXTENDED_SYS_STATE (the autopilot's own land detector), None before one
    landed_state: int | None = None
    landed_state_time: float = -math.inf
    counts: dict[str, int] = field(default_factory=dict)

    def reduced_state(self) -> list[float] | None:
        """(z, psi, dz, dpsi, x, y, dx, dy) from LOCAL_POSITION_NED and ATTITUDE, or None.

        ATTITUDE's rates are body rates; psi_dot comes from H^-1 (docs/paper-notes.md C4).
        """
        if self.position is None or self.attitude is None or self.yaw_unwrapped is None:
            return None
        x, y, z, vx, vy, vz = self.position
        roll, pitch, _, _, q, r = self.attitude
        return [z, self.yaw_unwrapped, vz, euler_yaw_rate(roll, pitch, q, r), x, y, vx, vy]


def _plausible(values: tuple[float, ...], limits: tuple[float, ...]) -> bool:
    """All finite and within their bounds."""
    return all(math.isfinite(v) and abs(v) <= lim for v, lim in zip(values, limits))


_POSITION_LIMITS = (MAX_POSITION_M,) * 3 + (MAX_SPEED_M_S,) * 3
_ATTITUDE_LIMITS = (MAX_ANGLE_RAD,) * 3 + (MAX_RATE_RAD_S,) * 3


def exposure_warning(url: str) -> str | None:
    """A warning when the connection leaves the loopback interface (None for 127.0.0.1)."""
    if not url.startswith(("udpin:", "udpout:", "udp:", "udpbcast:", "tcp:", "tcpin:")):
        return None
    kind, rest = url.split(":", 1)
    host = rest.rpartition(":")[0]
    if is_loopback(host):
        return None
    if kind in ("udpin", "udp", "tcpin"):
        return f"{url} binds a non-loopback address: anyone on that network can send to the ground station"
    return f"{url} is not a loopback address: commands travel over the network"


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


def probe_bind(url: str) -> None:
    """Fail clearly (ConnectionFailed) if a udpin address is taken (pymavlink's SO_REUSEADDR would share it
    silently)."""
    rest = url.split(":", 1)[1]
    host, _, port = rest.rpartition(":")
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        probe.bind((host, int(port)))
    except OSError as exc:
        in_use = " (port in use)" if exc.errno == errno.EADDRINUSE else ""
        raise ConnectionFailed(f"cannot bind {url}: {exc.strerror or exc}{in_use}") from None
    finally:
        probe.close()


class VehicleClient:
    """One vehicle behind one pymavlink connection.

    Over UDP it accepts datagrams only from its peer (udpout: the socket is
    connected; udpin: telemetry goes back only to senders of good frames),
    rejects corrupt and implausible telemetry (counted in ``telemetry.counts``
    under ``rejected_*``) and, with ``signing_key``, signs what it sends and
    refuses unsigned or badly signed frames (see :mod:`gcs.protocol.signing`).
    """

    def __init__(
        self,
        url: str,
        tlog_path: str | None = None,
        target_system: int | None = None,
        source_system: int = GCS_SYSTEM_ID,
        signing_key: bytes | None = None,
    ) -> None:
        self.url = parse_connection(url)
        if self.url.startswith(("udpin:", "udp:")):
            probe_bind(self.url)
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
        self._udp = isinstance(self.conn, mavutil.mavudp)
        self._udp_server = self._udp and bool(getattr(self.conn, "udp_server", False))
        if self._udp and not self._udp_server:
            self._connect_udpout()
        self.target_system = target_system
        self.target_component = 1
        self.telemetry = Telemetry()
        self.tlog = open(tlog_path, "wb") if tlog_path else None  # noqa: SIM115 - closed in close()
        self._tlog_flushed = 0.0
        self.rtt_samples: deque[float] = deque(maxlen=200)
        self._timesync_sent: deque[int] = deque(maxlen=64)
        self.acks: deque = deque(maxlen=50)
        self.params: dict[str, float] = {}
        #: MAV_PARAM_TYPE of every parameter the vehicle has reported
        self.param_types: dict[str, int] = {}
        self.bad_messages = 0
        self.sent_counts: dict[str, int] = {}
        self.start = time.monotonic()
        #: the ground's HEARTBEAT period while the vehicle is heard [s] (None: only when asked to send one)
        self.heartbeat_interval_s: float | None = GCS_HEARTBEAT_INTERVAL_S
        self._next_heartbeat = -math.inf
        self.signing = None
        if signing_key is not None:
            from gcs.protocol.signing import install

            self.signing = install(self.conn, signing_key)

    def _connect_udpout(self) -> None:
        """Connect the udpout socket to its peer: the kernel then drops datagrams from anyone else."""
        host, port = self.conn.destination_addr
        try:
            addr = (socket.gethostbyname(host), port)
            self.conn.port.connect(addr)
        except OSError as exc:
            raise ConnectionFailed(f"cannot reach {self.url}: {exc.strerror or exc}") from None
        self.conn.destination_addr = addr
        self.conn.resolved_destination_addr = addr[0]

    def rejection_counts(self) -> dict[str, int]:
        """Every refused datagram or message by reason (signing, corrupt, foreign, ...)."""
        counts = {k: v for k, v in self.telemetry.counts.items() if k.startswith("rejected_")}
        counts["rejected_bad_data"] = self.bad_messages
        if self.signing is not None:
            for k, v in self.signing.counters.items():
                if k not in ("signing_ok", "signing_unsigned_allowed"):
                    counts[f"rejected_{k}"] = v
        return counts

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
        name = msg.get_type()
        self.sent_counts[name] = self.sent_counts.get(name, 0) + 1
        self._log(msg)

    def time_boot_ms(self) -> int:
        """Ground-station ms since start (for time_boot_ms fields)."""
        return int((time.monotonic() - self.start) * 1000) & 0xFFFFFFFF

    def wait_readable(self, timeout: float) -> None:
        """Block until data may be available or ``timeout`` [s] passes."""
        wait_any_readable((self,), timeout)

    def poll(self) -> int:
        """Read every frame waiting; update telemetry; return how many were read.

        Over UDP each datagram is parsed on its own (a truncated frame at its
        end is dropped, it never swallows the next datagram) and at most
        :data:`MAX_DATAGRAMS_PER_POLL` are read per call.
        """
        self._keep_heartbeat()
        if self._udp:
            return self._poll_datagrams()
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

    def _poll_datagrams(self) -> int:
        conn = self.conn
        mav = conn.mav
        sock = conn.port
        n = 0
        for _ in range(MAX_DATAGRAMS_PER_POLL):
            addr = None
            try:
                if self._udp_server:
                    data, addr = sock.recvfrom(65535)
                else:
                    data = sock.recv(65535)
            except (BlockingIOError, InterruptedError):
                return n
            except OSError as exc:
                if exc.errno != errno.ECONNREFUSED:  # the peer is not up (yet): nothing to read
                    self.bad_messages += 1
                return n
            if not data:
                continue
            try:
                msgs = mav.parse_buffer(data) or []
            except Exception:  # noqa: BLE001 - a bad datagram must never stop the flight
                msgs = []
                self.bad_messages += 1
            if mav.buf_len() > 0:  # a datagram carries whole frames: drop a truncated tail
                mav.buf = bytearray()
                mav.buf_index = 0
                mav.expected_length = mavlink.HEADER_LEN_V1 + 2
                self.bad_messages += 1
            now = time.monotonic()
            good = False
            for msg in msgs:
                n += 1
                good = self._handle(msg, now) or good
            if good and addr is not None:  # udpin: answer only senders of good frames
                clients = getattr(conn, "clients", None)
                if clients is not None:
                    clients.add(addr)
                    conn.clients_last_alive[addr] = time.time()
                conn.last_address = addr
        return n

    def _count(self, key: str) -> None:
        counts = self.telemetry.counts
        counts[key] = counts.get(key, 0) + 1

    def _handle(self, msg: Any, now: float) -> bool:
        """Take one message; True if it came from the vehicle and was accepted."""
        mtype = msg.get_type()
        if mtype == "BAD_DATA":
            if self.signing is None or getattr(msg, "reason", "") != "Invalid signature":
                self.bad_messages += 1  # (signing refusals are counted by the guard)
            return False
        if mtype.startswith("UNKNOWN_"):
            self._count("rejected_unknown_message")
            return False
        self._log(msg)
        tel = self.telemetry
        tel.counts[mtype] = tel.counts.get(mtype, 0) + 1
        src = msg.get_srcSystem()
        if self.target_system is not None and src != self.target_system and mtype != "TIMESYNC":
            self._count("rejected_other_system")
            return False
        if self._udp and (self.target_system is None or src == self.target_system):
            try:
                self.conn.post_message(msg)  # keep pymavlink's per-vehicle state (not for strangers)
            except Exception:  # noqa: BLE001 - bookkeeping only
                pass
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
            if not _plausible(values, _POSITION_LIMITS):
                self._count("rejected_implausible_position")
                return False
            tel.position = values
            tel.position_time = tel.sample_clock.ground_time(msg.time_boot_ms / 1000.0, now)
        elif mtype == "ATTITUDE":
            values = (msg.roll, msg.pitch, msg.yaw, msg.rollspeed, msg.pitchspeed, msg.yawspeed)
            if not _plausible(values, _ATTITUDE_LIMITS):
                self._count("rejected_implausible_attitude")
                return False
            tel.attitude = values
            tel.attitude_time = now
            tel.attitude_sample_time = tel.sample_clock.map_time(msg.time_boot_ms / 1000.0, now)
            tel.yaw_unwrapped = msg.yaw if tel.yaw_unwrapped is None else unwrap_to(msg.yaw, tel.yaw_unwrapped)
        elif mtype == "TIMESYNC":
            if msg.tc1 != 0 and msg.ts1 > 0:
                if msg.ts1 not in self._timesync_sent:  # an answer to a request we never made
                    self._count("rejected_timesync")
                    return False
                rtt = time.monotonic_ns() - msg.ts1
                if 0 < rtt < 10e9:
                    self.rtt_samples.append(rtt / 1e9)
        elif mtype == "COMMAND_ACK":
            # MAVLink 2 names the requester: an answer to another ground station on the same vehicle is not ours
            if getattr(msg, "target_system", 0) not in (0, self.conn.mav.srcSystem):
                self._count("ignored_ack_for_another_gcs")
                return True
            self.acks.append((msg.command, msg.result, now))
        elif mtype == "PARAM_VALUE":
            name = msg.param_id if isinstance(msg.param_id, str) else msg.param_id.decode(errors="replace")
            name = name.rstrip("\x00")
            ptype = int(getattr(msg, "param_type", MAV_PARAM_TYPE_REAL32) or MAV_PARAM_TYPE_REAL32)
            self.param_types[name] = ptype
            self.params[name] = decode_param_value(msg.param_value, ptype, self.param_bytewise)
        elif mtype == "EXTENDED_SYS_STATE":
            state = int(msg.landed_state)
            if not 0 <= state <= mavlink.MAV_LANDED_STATE_LANDING:
                self._count("rejected_landed_state")
                return False
            tel.landed_state = state
            tel.landed_state_time = now
        elif mtype == "STATUSTEXT":
            text = msg.text if isinstance(msg.text, str) else msg.text.decode(errors="replace")
            tel.statustexts.append((now, msg.severity, text))
            if "crash" in text.lower():
                tel.crash_reported = text
        return True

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
        if self.heartbeat_interval_s is not None:
            self._next_heartbeat = time.monotonic() + self.heartbeat_interval_s
        self.send(self.conn.mav.heartbeat_encode(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0))

    def _keep_heartbeat(self) -> None:
        """Our HEARTBEAT once per ``heartbeat_interval_s`` once the vehicle has been heard, whatever else runs.

        The autopilot's ground-station failsafe (ArduPilot's FS_GCS_TIMEOUT, PX4's COM_DL_LOSS_T) counts from
        the ground's last HEARTBEAT: pre-flight (parameters, mode, arming, each with its retries over a
        lossy link) can take longer than that timeout, and a vehicle armed on the ground then disarms.
        """
        if (self.heartbeat_interval_s is not None and self.telemetry.heartbeat_time > -math.inf
                and time.monotonic() >= self._next_heartbeat):
            self.send_heartbeat()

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

    def ack_result(self, command: int, since: float) -> int | None:
        """The MAV_RESULT of the first final COMMAND_ACK for ``command`` received at or after ``since``, or None.

        Only ACKs addressed to this ground station (or to nobody, MAVLink 1)
        are kept; MAV_RESULT_IN_PROGRESS is not final (the vehicle answers
        again when the command completes).
        """
        for cmd, result, when in self.acks:
            if cmd == command and when >= since and result != mavlink.MAV_RESULT_IN_PROGRESS:
                return int(result)
        return None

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
                result = self.ack_result(command, sent)
                if result is not None:
                    return result
                self.wait_readable(0.01)
        raise ConnectionFailed(f"no COMMAND_ACK for command {command} from {self.url} after {retries + 1} tries")

    def send_command(self, command: int, params: tuple[float, ...]) -> None:
        """Send one COMMAND_LONG without waiting for its COMMAND_ACK (best effort)."""
        p = tuple(params) + (0.0,) * (7 - len(params))
        self.send(self.conn.mav.command_long_encode(self.target_system or 1, self.target_component, command, 0, *p))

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

    @property
    def param_bytewise(self) -> bool:
        """Whether integer parameters travel bytewise (PX4) rather than cast to float (ArduPilot)."""
        return self.telemetry.autopilot == mavlink.MAV_AUTOPILOT_PX4

    def set_param(self, name: str, value: float, timeout: float = 1.0, retries: int = 3) -> float | None:
        """PARAM_SET and wait for the PARAM_VALUE echo; the value the vehicle reports.

        The value is encoded for the parameter's own MAV_PARAM_TYPE (read first
        if the vehicle has not reported it yet): PX4 takes integer parameters
        bytewise, ArduPilot as a cast (:mod:`gcs.protocol.params`).  A
        PARAM_VALUE with another value may be a late or duplicated answer to an
        earlier read (lossy, delaying links do that): it is not taken as the echo
        until the last try, when the vehicle's latest answer is returned.
        """
        if name not in self.param_types and self.get_param(name, timeout=timeout, retries=retries) is None:
            return None
        ptype = self.param_types.get(name, MAV_PARAM_TYPE_REAL32)
        wire = encode_param_value(value, ptype, self.param_bytewise)
        last = None
        for _ in range(retries + 2):
            self.params.pop(name, None)
            self.send(
                self.conn.mav.param_set_encode(
                    self.target_system or 1,
                    self.target_component,
                    name.encode(),
                    wire,
                    ptype,
                )
            )
            end = time.monotonic() + timeout
            while time.monotonic() < end:
                self.poll()
                if name in self.params:
                    last = self.params.pop(name)
                    if abs(last - float(value)) <= 1e-6 * max(1.0, abs(float(value))):
                        return last
                self.wait_readable(0.01)
        return last

    def send_timesync(self) -> None:
        """TIMESYNC request; the reply's ts1 gives the round trip."""
        ts1 = time.monotonic_ns()
        self._timesync_sent.append(ts1)
        self.send(self.conn.mav.timesync_encode(0, ts1))

    def measured_rtt(self) -> float | None:
        """Median TIMESYNC round trip [s], or None without samples."""
        if not self.rtt_samples:
            return None
        values = sorted(self.rtt_samples)
        return values[len(values) // 2]

    def send_attitude_target(
        self,
        quaternion: tuple[float, float, float, float],
        body_rates: tuple[float, float, float],
        thrust: float,
        type_mask: int = 0,
    ) -> None:
        """SET_ATTITUDE_TARGET with attitude, body-rate feed-forward and thrust (type_mask 0 by default)."""
        self.send(
            self.conn.mav.set_attitude_target_encode(
                self.time_boot_ms(),
                self.target_system or 1,
                self.target_component,
                int(type_mask),
                [float(v) for v in quaternion],
                float(body_rates[0]),
                float(body_rates[1]),
                float(body_rates[2]),
                float(thrust),
            )
        )


def readable_clients(clients: list[VehicleClient] | tuple[VehicleClient, ...], timeout: float) -> list[VehicleClient]:
    """The clients with data waiting, after at most ``timeout`` [s] (one select over all of them).

    A client without a pollable descriptor (some serial ports) always counts as readable, and then the
    wait is at most 1 ms, so that it is read often without spinning.
    """
    by_fd: dict[int, VehicleClient] = {}
    always = []
    for client in clients:
        fd = getattr(client.conn, "fd", None)
        if fd is None:
            always.append(client)
        else:
            by_fd[fd] = client
    timeout = max(timeout, 0.0)
    if always:
        timeout = min(timeout, 0.001)
    try:
        ready, _, _ = select.select(list(by_fd), [], [], timeout)
    except (OSError, ValueError):
        time.sleep(min(timeout, 0.001))
        return list(clients)
    return always + [by_fd[fd] for fd in ready]


def wait_any_readable(clients: list[VehicleClient] | tuple[VehicleClient, ...], timeout: float) -> None:
    """Block until one of the clients may have data or ``timeout`` [s] passes."""
    if timeout > 0:
        readable_clients(clients, timeout)
