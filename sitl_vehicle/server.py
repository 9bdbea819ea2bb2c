"""The MAVLink side of the SITL vehicle and its real-time loop.

:class:`SitlServer` owns the pymavlink endpoint, decodes what arrives,
hands it to the :class:`~sitl_vehicle.autopilot.Autopilot`, sends telemetry
on the :class:`~sitl_vehicle.telemetry.StreamScheduler` schedule, and runs
the 1 kHz loop on a :class:`~sitl_vehicle.realtime.StepClock`:

* wait (``select`` on the socket) until the next step is due, answering any
  datagram that arrives meanwhile at once (TIMESYNC before the next step);
* run every due step back to back (catch-up), polling the socket before each;
* after the last step of a burst send the due telemetry (freshest sample).

The step part (:meth:`SitlServer.step_due`), the wait (:func:`wait_for_datagrams`)
and the periodic chores (:meth:`SitlServer.housekeeping`) are separate so that
:class:`~sitl_vehicle.fleet.SitlFleet` runs many vehicles on one loop with the
same code.

Every datagram is parsed on its own inside try/except: a bad packet is
counted, never fatal.
"""

from __future__ import annotations

import errno
import math
import os
import random
import select
import socket
import struct
import sys
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from typing import Any, TextIO

os.environ["MAVLINK20"] = "1"

from pymavlink import mavutil  # noqa: E402  (MAVLINK20 must be set first)

from gcs.protocol.endpoint import split_url  # noqa: E402
from gcs.protocol.params import decode_param_value, encode_param_value  # noqa: E402
from sitl_vehicle import ftp, globalpos  # noqa: E402
from sitl_vehicle.autopilot import (  # noqa: E402
    FORCE_ARM_MAGIC,
    FORCE_DISARM_MAGIC,
    MAV_RESULT_ACCEPTED,
    MAV_RESULT_DENIED,
    MAV_RESULT_UNSUPPORTED,
    SEV_WARNING,
    Autopilot,
)
from sitl_vehicle.dynamics import euler_rates_to_body_rates  # noqa: E402
from sitl_vehicle.onboard import wrap_angle  # noqa: E402
from sitl_vehicle.paramtable import ParamError  # noqa: E402
from sitl_vehicle.realtime import CpuMeter, LatenessStats, StepClock, freeze_heap  # noqa: E402
from sitl_vehicle.sensors import MeasurementModel  # noqa: E402
from sitl_vehicle.signing import SigningGuard, install  # noqa: E402
from sitl_vehicle.telemetry import (  # noqa: E402
    DATA_STREAM_GROUPS,
    NAMES_BY_ID,
    StreamScheduler,
    default_intervals,
)
from sitl_vehicle.wire import (  # noqa: E402
    SetpointRejected,
    euler_to_quaternion,
)

DIALECT = "ardupilotmega"
COMPONENT_ID = 1
#: At most this many datagrams are handled per poll (the physics must go on).
MAX_DATAGRAMS_PER_POLL = 200
_SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)
_SCM_TIMESTAMPNS = getattr(socket, "SCM_TIMESTAMPNS", _SO_TIMESTAMPNS)
MSG_ID_AUTOPILOT_VERSION = 148
MSG_ID_SET_MODE = 11
#: Sentinel result of :meth:`SitlServer.handle_command`: the COMMAND_ACK was already sent.
_ALREADY_ACKED = -1
#: Largest datagram read (the UDP maximum).
RECV_BUFSIZE = 65535
#: Counters that are not rejections (the rest appear in the rate-limited "rejected" log line).
NOT_REJECTIONS = frozenset({
    "arm", "disarm", "mode_change", "param_set", "setpoint_accepted", "setpoint_timeout", "lean_limited",
    "gcs_heartbeat", "gcs_failsafe", "gcs_failsafe_cleared", "crash", "nonfinite_state", "signing_ok",
    "signing_unsigned_allowed", "mavlink1_frame",
})
#: The roll and pitch of Assumption 1 must stay inside (-pi/2, pi/2); the float32 quaternion on the wire
#: resolves a pitch near 90 deg only to about 5e-4 rad, so the last milliradian counts as beyond.
ASSUMPTION1_LIMIT_RAD = 0.5 * math.pi - 1e-3
#: Largest body-rate feed-forward taken [rad/s] (far beyond any airframe; a finite 1e38 must not spin it).
MAX_BODY_RATE_RAD_S = 100.0

_m = mavutil.mavlink
_SENSORS = (
    _m.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | _m.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | _m.MAV_SYS_STATUS_SENSOR_3D_MAG
    | _m.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | _m.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
    | _m.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
    | _m.MAV_SYS_STATUS_SENSOR_YAW_POSITION
    | _m.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
    | _m.MAV_SYS_STATUS_AHRS
    | _m.MAV_SYS_STATUS_PREARM_CHECK
)
_CAPABILITIES = (
    _m.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
    | _m.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | _m.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
    | _m.MAV_PROTOCOL_CAPABILITY_MAVLINK2
)


def _hostile_setpoint(setpoint: Any, thrust_field: float) -> SetpointRejected | None:
    """Checks beyond ArduCopter's on a decoded SET_ATTITUDE_TARGET (None: acceptable).

    ArduCopter clamps an out-of-range thrust and accepts any attitude; this
    vehicle refuses both, so that a corrupt or hostile frame is never acted
    on: thrust outside [0, 1] (``thrust_range``), body rates beyond
    :data:`MAX_BODY_RATE_RAD_S` (``rate_range``) and roll or pitch outside
    Assumption 1's (-pi/2, pi/2) (``tilt_assumption1``).
    """
    if not 0.0 <= thrust_field <= 1.0:
        return SetpointRejected("thrust_range", f"thrust {thrust_field:.3g} outside [0, 1]")
    rates = setpoint.body_rates
    if rates is not None and not all(abs(r) <= MAX_BODY_RATE_RAD_S for r in rates):
        return SetpointRejected("rate_range", f"body rate beyond {MAX_BODY_RATE_RAD_S:g} rad/s")
    if setpoint.attitude is not None:
        roll, pitch, _ = setpoint.attitude
        if abs(roll) >= ASSUMPTION1_LIMIT_RAD or abs(pitch) >= ASSUMPTION1_LIMIT_RAD:
            return SetpointRejected(
                "tilt_assumption1",
                f"tilt beyond 90 deg (roll {math.degrees(roll):.0f}, pitch {math.degrees(pitch):.0f})")
    return None


class StartupError(RuntimeError):
    """The endpoint could not be opened (bad URL, port in use, ...)."""


@dataclass(frozen=True)
class ServerConfig:
    """Settings of the MAVLink side.

    Attributes
    ----------
    url : str
        pymavlink endpoint: ``udpin:HOST:PORT`` (default), ``udp:HOST:PORT``
        (same) or ``udpout:HOST:PORT``.
    sysid : int
        MAVLink system id (component id is 1).
    stream_rate_hz : float
        Default rate of ATTITUDE, ATTITUDE_QUATERNION, LOCAL_POSITION_NED.
    seed : int
        Seed of the telemetry noise.
    status_interval_s : float
        Seconds between periodic status lines (0: none).
    quiet : bool
        No periodic or exit summaries (the startup line is still printed).
    resync_after_s : float
        Lateness after which the schedule jumps instead of catching up.
    reject_log_interval_s : float
        Shortest time between two "rejected" lines on stderr (counts of every
        refused datagram, message and setpoint since the previous line).
    signing_key : bytes or None
        MAVLink 2 signing key (32 bytes); None: no signing.  Never printed.
    label : str
        Prefix of this vehicle's stderr lines (``sitl_vehicle``; in a fleet
        ``sitl_vehicle[SYSID]``, so that the vehicles can be told apart).
    """

    url: str = "udpin:127.0.0.1:14560"
    sysid: int = 1
    stream_rate_hz: float = 100.0
    seed: int = 0
    status_interval_s: float = 10.0
    quiet: bool = False
    resync_after_s: float = 0.5
    reject_log_interval_s: float = 5.0
    signing_key: bytes | None = field(default=None, repr=False)
    label: str = "sitl_vehicle"


def open_connection(url: str, sysid: int) -> Any:
    """Open the pymavlink endpoint (MAVLink 2, ardupilotmega).

    pymavlink binds udpin sockets with SO_REUSEADDR, which on Linux would let
    a second process share the port silently; the address is therefore probed
    with a plain bind first so that "port in use" is reported.

    Raises
    ------
    StartupError
        Bad URL, unresolvable host or port in use.
    """
    try:
        scheme, host, port = split_url(url)
    except ValueError as exc:
        raise StartupError(str(exc)) from None
    if scheme == "tcpin":
        from sitl_vehicle.tcp import TcpServerConnection

        mavutil.set_dialect(DIALECT)
        try:
            conn = TcpServerConnection(f"{host}:{port}", source_system=sysid, source_component=COMPONENT_ID)
        except OSError as exc:
            in_use = " (port in use)" if exc.errno == errno.EADDRINUSE else ""
            raise StartupError(f"cannot listen on {host}:{port}: {exc.strerror or exc}{in_use}") from None
        conn.mav.robust_parsing = True
        return conn
    if scheme == "udpin":
        probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            probe.bind((host, port))
        except OSError as exc:
            in_use = " (port in use)" if exc.errno == errno.EADDRINUSE else ""
            raise StartupError(f"cannot bind {host}:{port}: {exc.strerror or exc}{in_use}") from None
        finally:
            probe.close()
    try:
        conn = mavutil.mavlink_connection(
            f"{scheme}:{host}:{port}", source_system=sysid, source_component=COMPONENT_ID,
            dialect=DIALECT, udp_timeout=10,
        )
    except (OSError, ValueError) as exc:
        raise StartupError(f"cannot open {url}: {exc}") from None
    conn.mav.robust_parsing = True
    return conn


def wait_for_datagrams(servers: Sequence[SitlServer], timeout: float) -> None:
    """Wait up to ``timeout`` [s] with one ``select`` over the servers' sockets; poll the readable ones.

    Returns at once if ``timeout <= 0``; sleeps the whole ``timeout`` if no
    server has anything to wait on (or ``select`` fails).  A datagram that
    arrives meanwhile is answered at once (TIMESYNC before the next step).
    """
    if timeout <= 0.0:
        return
    by_handle: dict[Any, SitlServer] = {}
    for server in servers:
        handle = server.selectable()
        if handle is not None:
            by_handle[handle] = server
    if not by_handle:
        time.sleep(timeout)
        return
    try:
        readable, _, _ = select.select(list(by_handle), [], [], timeout)
    except (OSError, ValueError):
        time.sleep(timeout)
        return
    for handle in readable:
        by_handle[handle].poll()


class SitlServer:
    """One simulated vehicle on one MAVLink endpoint.

    Parameters
    ----------
    config : ServerConfig
    autopilot : Autopilot
    conn : pymavlink mavfile
        From :func:`open_connection`.
    log : text stream
        Where status lines go (stderr).
    clock : callable
        Monotonic wall clock [s] (``time.monotonic``).
    origin : float or None
        Wall time of boot, when physics step 0 is due [s on ``clock``]; None:
        now.  A fleet gives all its vehicles one origin, so that their steps
        fall due together and one wake-up serves them all.
    """

    def __init__(self, config: ServerConfig, autopilot: Autopilot, conn: Any,
                 log: TextIO = sys.stderr, clock: Callable[[], float] = time.monotonic,
                 origin: float | None = None) -> None:
        self.config = config
        self.ap = autopilot
        self.conn = conn
        self.mav = conn.mav
        self.log = log
        self.clock_fn = clock
        if origin is None:
            self.boot_wall = clock()
            self.boot_ns = time.monotonic_ns()
        else:  # the monotonic-ns instant of that origin (TIMESYNC answers count from it)
            self.boot_wall = origin
            self.boot_ns = time.monotonic_ns() - int((clock() - origin) * 1e9)
        self.step_clock = StepClock(origin=self.boot_wall, dt=autopilot.dt,
                                    resync_after_s=config.resync_after_s)
        self.streams = StreamScheduler(default_intervals(config.stream_rate_hz))
        self.rng = random.Random(config.seed)
        self.sensors: MeasurementModel | None = None  # SIM_GPS1_ENABLE: GPS + IMU + EKF (sitl_vehicle.sensors)
        self._sensors_version = -1
        self.lateness = LatenessStats()
        self.period_lateness = LatenessStats()
        self.cpu = CpuMeter(self.boot_wall, time.process_time())
        self.load_meter = CpuMeter(self.boot_wall, time.process_time())
        self._times0 = os.times()
        self.cpu_frac = 0.0
        self.rx_datagrams = 0
        self.rx_messages = 0
        self.tx_messages = 0
        self.stop_requested = False
        self._sock = getattr(conn, "port", None)
        self._handlers: dict[str, Callable[[Any, int], None]] = {
            "HEARTBEAT": self._on_heartbeat,
            "TIMESYNC": self._on_timesync,
            "COMMAND_LONG": self._on_command_long,
            "COMMAND_INT": self._on_command_int,
            "SET_MODE": self._on_set_mode,
            "PARAM_REQUEST_LIST": self._on_param_request_list,
            "PARAM_REQUEST_READ": self._on_param_request_read,
            "PARAM_SET": self._on_param_set,
            "SET_ATTITUDE_TARGET": self._on_set_attitude_target,
            "REQUEST_DATA_STREAM": self._on_request_data_stream,
            "FILE_TRANSFER_PROTOCOL": self._on_file_transfer_protocol,
        }
        self._stream = bool(getattr(conn, "is_stream", False))  # TCP: frames may span reads
        self._next_status = self.boot_wall + config.status_interval_s
        self._next_load = self.boot_wall + 1.0
        self._udp_server = bool(getattr(conn, "udp_server", False)) and self._sock is not None
        self._arrivals: deque[tuple[int, bytes, Any]] = deque()
        # arrival stamps are on the monotonic clock: deferral only when the schedule runs on it too
        self._stamped_arrivals = clock is time.monotonic
        if self._udp_server:
            try:
                self._sock.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)
            except OSError:
                pass
        self._rejects_reported: dict[str, int] = {}
        self._next_reject_log = self.boot_wall
        self.signing: SigningGuard | None = None
        if config.signing_key is not None:
            self.signing = install(conn, config.signing_key, self.ap.counters)

    # ------------------------------------------------------------------ time
    def vehicle_time(self) -> float:
        """Vehicle time of the next physics step [s since boot]."""
        return self.step_clock.sim_time()

    def _time_boot_ms(self, t: float) -> int:
        """The vehicle clock's stamp of vehicle time ``t`` [s] (SIM_CLK_DRIFT: a clock at another rate)."""
        return int(t * (1.0 + self._clock_drift()) * 1000.0 + 0.5) & 0xFFFFFFFF

    def _clock_drift(self) -> float:
        params = self.ap.params
        return float(params.get("SIM_CLK_DRIFT")) if "SIM_CLK_DRIFT" in params else 0.0

    # ------------------------------------------------------------------ receive
    def _read_socket(self) -> None:
        """Queue every datagram waiting in the socket with its arrival time.

        On UDP the arrival time is the kernel's receive stamp (SO_TIMESTAMPNS,
        converted to the monotonic clock), so datagrams that arrived while
        this process was descheduled are still applied at the physics step of
        their arrival when :meth:`run_once` catches up: a late wake-up of the
        vehicle process does not turn into extra link delay.
        """
        conn, counters = self.conn, self.ap.counters
        for _ in range(MAX_DATAGRAMS_PER_POLL):
            addr = None
            stamp = None
            try:
                if self._udp_server:
                    data, ancdata, _flags, addr = self._sock.recvmsg(RECV_BUFSIZE, 64)
                    for level, kind, payload in ancdata:
                        if level == socket.SOL_SOCKET and kind == _SCM_TIMESTAMPNS and len(payload) >= 16:
                            sec, nsec = struct.unpack("qq", payload[:16])
                            stamp = sec * 1_000_000_000 + nsec - (time.time_ns() - time.monotonic_ns())
                else:
                    data = conn.recv()
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                counters["socket_error"] += 1
                return
            if not data:
                return
            now_ns = time.monotonic_ns()
            if stamp is None or stamp > now_ns:
                stamp = now_ns
            self._arrivals.append((stamp, data, addr))

    def poll(self, until: float | None = None, read: bool = True) -> int:
        """Handle the queued datagrams that arrived by monotonic time ``until`` [s] (all if None).

        ``read=False`` handles what is queued already without reading the socket first.
        Returns how many datagrams were handled.
        """
        n = 0
        mav = self.mav
        if read:
            self._read_socket()
        limit = None if (until is None or not self._stamped_arrivals) else int(until * 1e9)
        while self._arrivals:
            if limit is not None and self._arrivals[0][0] > limit:
                break
            recv_ns, data, addr = self._arrivals.popleft()
            n += 1
            try:
                msgs = mav.parse_buffer(data)
            except Exception:  # noqa: BLE001 - a bad packet must never kill the vehicle
                msgs = None
                self._bad("bad_packet", "undecodable datagram")
            if mav.buf_len() > 0 and not self._stream:  # a datagram carries whole frames: drop a truncated tail
                mav.buf = bytearray()
                mav.buf_index = 0
                mav.expected_length = _m.HEADER_LEN_V1 + 2
                self._bad("bad_packet", "truncated MAVLink frame")
            if not msgs:
                continue
            good = False
            for msg in msgs:
                good = self._dispatch(msg, recv_ns) or good
            if good and addr is not None:
                self._learn_peer(addr)
        self.rx_datagrams += n
        return n

    def _learn_peer(self, addr: tuple[str, int]) -> None:
        """Send telemetry to ``addr`` too: it sent a valid (with signing: authenticated) frame.

        pymavlink's udpin learns every source address, so any stranger's junk
        would make it a telemetry destination; here only a sender of good
        frames becomes one (pymavlink forgets clients silent for 10 s).
        """
        conn = self.conn
        clients = getattr(conn, "clients", None)
        if clients is not None:
            clients.add(addr)
            conn.clients_last_alive[addr] = time.time()
        conn.last_address = addr  # older pymavlink: the single peer

    def _bad(self, kind: str, what: str) -> None:
        self.ap.count(kind, self.vehicle_time(), f"Bad packet: {what}", SEV_WARNING)

    def _dispatch(self, msg: Any, recv_ns: int) -> bool:
        """Handle one parsed message; True if it was a valid frame from a legitimate peer.

        Valid means: a known message with a good CRC, not an echo of our own
        frames and, with signing on, carrying a good signature (unsigned
        HEARTBEAT and RADIO_STATUS are handled but teach no peer).
        """
        good = False
        try:
            mtype = msg.get_type()
            if mtype == "BAD_DATA":
                if self.signing is not None and getattr(msg, "reason", "") == "Invalid signature":
                    reason = self.signing.last_reason or "unsigned"
                    self.ap.count("signing_rejected", self.vehicle_time(), f"Signing: rejected, {reason}")
                else:
                    self._bad("bad_packet", "bad CRC or framing")
                return False
            if msg.get_srcSystem() == self.config.sysid and msg.get_srcComponent() == COMPONENT_ID:
                self.ap.counters["own_echo"] += 1  # our own frame sent back (a loop or a replay)
                return False
            if msg.get_msgbuf()[:1] == b"\xfe":
                self.ap.counters["mavlink1_frame"] += 1
            self.rx_messages += 1
            handler = self._handlers.get(mtype)
            if handler is None:
                self.ap.counters["unhandled_message"] += 1
                return False
            good = self.signing is None or msg.get_signed()
            handler(msg, recv_ns)
        except Exception as exc:  # noqa: BLE001 - never die of one message
            self.ap.count("handler_error", self.vehicle_time(), "Internal error handling message")
            if self.ap.limiter.allow("handler_error_log", self.vehicle_time()):
                print(f"{self.config.label}: error handling {msg!r:.120}: {exc!r}", file=self.log, flush=True)
        self.flush_outbox()
        return good

    def _for_us(self, msg: Any, component: bool = True) -> bool:
        ts = getattr(msg, "target_system", 0)
        if ts not in (0, self.config.sysid):
            self.ap.counters["other_target"] += 1
            return False
        if component:
            tc = getattr(msg, "target_component", 0)
            if tc not in (0, COMPONENT_ID):
                self.ap.counters["other_target"] += 1
                return False
        return True

    # ------------------------------------------------------------------ handlers
    def _on_heartbeat(self, msg: Any, recv_ns: int) -> None:
        self.ap.counters["gcs_heartbeat"] += 1
        self.ap.gcs_heartbeat(self.vehicle_time(), msg.get_srcSystem(), msg.type)

    def _on_timesync(self, msg: Any, recv_ns: int) -> None:
        if msg.tc1 != 0:
            return  # an answer to a request we never send
        self.mav.timesync_send(int((recv_ns - self.boot_ns) * (1.0 + self._clock_drift())), msg.ts1)
        self.tx_messages += 1

    def _ack(self, msg: Any, command: int, result: int) -> None:
        if result == _ALREADY_ACKED:
            return
        self.mav.command_ack_send(command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent())
        self.tx_messages += 1

    def _on_command_long(self, msg: Any, recv_ns: int) -> None:
        if not self._for_us(msg):
            return
        params = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7)
        self._ack(msg, msg.command, self.handle_command(msg.command, params, msg))

    def _on_command_int(self, msg: Any, recv_ns: int) -> None:
        if not self._for_us(msg):
            return
        params = (msg.param1, msg.param2, msg.param3, msg.param4, float(msg.x), float(msg.y), msg.z)
        self._ack(msg, msg.command, self.handle_command(msg.command, params, msg))

    def handle_command(self, command: int, p: tuple[float, ...], msg: Any) -> int:
        """Execute one MAV_CMD; returns the MAV_RESULT for the COMMAND_ACK."""
        now = self.vehicle_time()
        ap = self.ap
        if command == _m.MAV_CMD_COMPONENT_ARM_DISARM:
            if p[0] == 1.0:
                return ap.arm(now, force=p[1] == FORCE_ARM_MAGIC)
            if p[0] == 0.0:
                return ap.disarm(now, force=p[1] == FORCE_DISARM_MAGIC)
            ap.count("command_bad_param", now, "ARM_DISARM refused: param1 not 0 or 1")
            return MAV_RESULT_UNSUPPORTED
        if command == _m.MAV_CMD_DO_SET_MODE:
            mode = ap.flavour.mode_from_command(p)  # ArduPilot: param2; PX4: param2 main, param3 sub
            if mode is None:
                ap.count("command_bad_param", now, "DO_SET_MODE refused: bad parameters")
                return MAV_RESULT_DENIED
            return ap.set_mode(now, mode)
        if command == _m.MAV_CMD_NAV_LAND:  # both autopilots: switch to their land mode (MAVSDK Action.land)
            return ap.set_mode(now, ap.flavour.land_mode)
        if command == _m.MAV_CMD_GET_HOME_POSITION:
            self._ack(msg, command, MAV_RESULT_ACCEPTED)
            self._send_stream("HOME_POSITION", now)
            return _ALREADY_ACKED
        if command == _m.MAV_CMD_SET_MESSAGE_INTERVAL:
            return self._set_message_interval(p[0], p[1], now)
        if command == _m.MAV_CMD_GET_MESSAGE_INTERVAL:
            name = NAMES_BY_ID.get(int(p[0])) if math.isfinite(p[0]) else None
            if name is None:
                return MAV_RESULT_DENIED
            interval = self.streams.interval(name)
            self.mav.message_interval_send(int(p[0]), -1 if interval is None else int(interval * 1e6))
            return MAV_RESULT_ACCEPTED
        if command == _m.MAV_CMD_REQUEST_MESSAGE:
            msg_id = int(p[0]) if math.isfinite(p[0]) else -1
            if msg_id != MSG_ID_AUTOPILOT_VERSION and msg_id not in NAMES_BY_ID:
                ap.count("request_unsupported", now, f"No ap_message for mavlink id ({msg_id})")
                return MAV_RESULT_DENIED
            self._ack(msg, command, MAV_RESULT_ACCEPTED)
            self._send_by_id(msg_id, now)
            return _ALREADY_ACKED
        if command == _m.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            if p[0] != 1.0:
                return MAV_RESULT_ACCEPTED
            self._ack(msg, command, MAV_RESULT_ACCEPTED)
            self._send_autopilot_version()
            return _ALREADY_ACKED
        ap.counters["command_unsupported"] += 1
        return MAV_RESULT_UNSUPPORTED

    def _set_message_interval(self, msg_id_f: float, interval_us: float, now: float) -> int:
        if not (math.isfinite(msg_id_f) and math.isfinite(interval_us)):
            return MAV_RESULT_DENIED
        name = NAMES_BY_ID.get(int(msg_id_f))
        if name is None:
            self.ap.count("interval_unsupported", now, f"No ap_message for mavlink id ({int(msg_id_f)})")
            return MAV_RESULT_DENIED
        us = int(interval_us)
        if us == 0:
            self.streams.reset(name, now)
        elif us == -1:
            self.streams.set_interval(name, None, now)
        elif us > 0:
            self.streams.set_interval(name, us * 1e-6, now)
        else:
            return MAV_RESULT_DENIED
        return MAV_RESULT_ACCEPTED

    def _on_set_mode(self, msg: Any, recv_ns: int) -> None:
        if not self._for_us(msg, component=False):
            return
        flavour = self.ap.flavour
        mode = flavour.mode_from_set_mode(msg.base_mode, msg.custom_mode)
        result = MAV_RESULT_DENIED if mode is None else self.ap.set_mode(self.vehicle_time(), mode)
        # ArduPilot acks SET_MODE with command = the message id (11); PX4 with DO_SET_MODE (176)
        self._ack(msg, flavour.set_mode_ack_command, result)

    def _on_file_transfer_protocol(self, msg: Any, recv_ns: int) -> None:
        if not self._for_us(msg):
            return
        answer = ftp.reply(msg.payload)  # no file system: NAK at once (clients fall back to PARAM_*)
        if answer is not None:
            self.mav.file_transfer_protocol_send(0, msg.get_srcSystem(), msg.get_srcComponent(), answer)
            self.tx_messages += 1

    def _on_request_data_stream(self, msg: Any, recv_ns: int) -> None:
        if not self._for_us(msg):
            return
        names = DATA_STREAM_GROUPS.get(msg.req_stream_id)
        if names is None:
            self.ap.counters["data_stream_unknown"] += 1
            return
        now = self.vehicle_time()
        off = msg.start_stop == 0 or msg.req_message_rate == 0
        for name in names:
            self.streams.set_interval(name, None if off else 1.0 / msg.req_message_rate, now)

    # -- parameters
    def _send_param(self, name: str) -> None:
        table = self.ap.params
        ptype = table.spec(name).ptype
        wire = encode_param_value(table.get(name), ptype, self.ap.flavour.param_bytewise)
        self.mav.param_value_send(name.encode("ascii"), wire, ptype, len(table), table.index(name))
        self.tx_messages += 1

    def _on_param_request_list(self, msg: Any, recv_ns: int) -> None:
        if self._for_us(msg):
            for name in self.ap.params.names():
                self._send_param(name)

    def _on_param_request_read(self, msg: Any, recv_ns: int) -> None:
        if not self._for_us(msg):
            return
        names = self.ap.params.names()
        if msg.param_index >= 0:
            if msg.param_index < len(names):
                self._send_param(names[msg.param_index])
                return
            name = f"#{msg.param_index}"
        else:
            name = msg.param_id
            if name in self.ap.params:
                self._send_param(name)
                return
        self.ap.count("param_unknown", self.vehicle_time(), f"Unknown parameter {name}")

    def _on_param_set(self, msg: Any, recv_ns: int) -> None:
        if not self._for_us(msg):
            return
        name = msg.param_id
        now = self.vehicle_time()
        flavour = self.ap.flavour
        value = msg.param_value
        if name in self.ap.params and flavour.param_bytewise:
            # PX4 (mavlink_parameters.cpp): the message's type must be the parameter's own, else
            # "param types mismatch" and no answer; the four bytes are then the value
            ptype = self.ap.params.spec(name).ptype
            if int(msg.param_type) != ptype:
                self.ap.count("param_type_mismatch", now, f"param types mismatch param: {name}")
                return
            value = decode_param_value(value, ptype, True)
        try:
            self.ap.set_param(name, value)
        except ParamError as exc:
            kind = "param_unknown" if name not in self.ap.params else "param_rejected"
            self.ap.count(kind, now, f"PARAM_SET refused: {exc}")
            if name in self.ap.params:
                self._send_param(name)  # the unchanged value
            return
        self.ap.counters["param_set"] += 1
        self._send_param(name)

    # -- setpoints
    def _on_set_attitude_target(self, msg: Any, recv_ns: int) -> None:
        if not self._for_us(msg):
            return
        ap = self.ap
        try:
            result: Any = ap.flavour.decode_setpoint(
                msg.type_mask, msg.q, (msg.body_roll_rate, msg.body_pitch_rate, msg.body_yaw_rate),
                msg.thrust, getattr(msg, "thrust_body", None), ap.cfg,
            )
        except SetpointRejected as exc:
            result = exc
        if not isinstance(result, SetpointRejected):
            result = _hostile_setpoint(result, msg.thrust) or result
        if not isinstance(result, SetpointRejected) and msg.time_boot_ms:
            result = replace(result, sent_s=msg.time_boot_ms / 1000.0)  # derivatives over the sender's clock
        ap.handle_setpoint(self.vehicle_time(), result)

    # ------------------------------------------------------------------ send
    def flush_outbox(self) -> None:
        """Send the queued STATUSTEXTs."""
        out = self.ap.outbox
        while out:
            severity, text = out.pop(0)
            self.mav.statustext_send(severity, text.encode("ascii", "replace")[:50])
            self.tx_messages += 1

    def _sense(self, t_end: float, prev: Any) -> None:
        """Step the measurement model (if SIM_GPS1_ENABLE) over the physics step that ended at ``t_end``."""
        ap = self.ap
        if ap.params.version != self._sensors_version:  # PARAM_SET: rebuild on the current state
            self._sensors_version = ap.params.version
            mp = ap.params.measurement_params()
            if mp is None:
                self.sensors = None
            elif self.sensors is None or self.sensors.params != mp:
                self.sensors = MeasurementModel(mp, ap.dt, ap.state, seed=self.config.seed + 1, t=t_end)
                return
        if self.sensors is not None:
            self.sensors.step(t_end, prev, ap.state)

    def send_telemetry(self, t_state: float) -> None:
        """Send the streams due at vehicle time ``t_state`` (the state's time)."""
        due = self.streams.due(t_state)
        for name in due:
            self._send_stream(name, t_state)

    def _send_by_id(self, msg_id: int, t: float) -> None:
        if msg_id == MSG_ID_AUTOPILOT_VERSION:
            self._send_autopilot_version()
        else:
            self._send_stream(NAMES_BY_ID[msg_id], t)

    def _send_stream(self, name: str, t: float) -> None:
        ap, mav = self.ap, self.mav
        s = ap.state
        ms = self._time_boot_ms(t)
        if name == "ATTITUDE" or name == "ATTITUDE_QUATERNION":
            a = s[6:12] if self.sensors is None else self.sensors.attitude(s)
            p, q, r = euler_rates_to_body_rates(a[0], a[1], (a[3], a[4], a[5]))
            yaw = wrap_angle(a[2])
            if name == "ATTITUDE":
                mav.attitude_send(ms, a[0], a[1], yaw, p, q, r)
            else:
                w, x, y, z = euler_to_quaternion(a[0], a[1], yaw)
                mav.attitude_quaternion_send(ms, w, x, y, z, p, q, r)
        elif name == "LOCAL_POSITION_NED" and self.sensors is not None:
            mav.local_position_ned_send(ms, *self.sensors.position())
        elif name == "LOCAL_POSITION_NED":
            sp, sv = ap.params.get("SIM_NOISE_POS"), ap.params.get("SIM_NOISE_VEL")
            g = self.rng.gauss
            if sp > 0.0 or sv > 0.0:
                mav.local_position_ned_send(
                    ms, s[0] + g(0.0, sp), s[1] + g(0.0, sp), s[2] + g(0.0, sp),
                    s[3] + g(0.0, sv), s[4] + g(0.0, sv), s[5] + g(0.0, sv))
            else:
                mav.local_position_ned_send(ms, s[0], s[1], s[2], s[3], s[4], s[5])
        elif name == "ATTITUDE_TARGET":
            ref = ap.reference
            if ref.target is not None:
                roll, pitch, yaw = ref.angles
                rates = euler_rates_to_body_rates(roll, pitch, ref.rates)
            else:
                roll, pitch, yaw = s[6], s[7], wrap_angle(s[8])
                rates = (0.0, 0.0, 0.0)
            mav.attitude_target_send(ms, 0, euler_to_quaternion(roll, pitch, wrap_angle(yaw)),
                                     rates[0], rates[1], rates[2], ap.throttle_in)
        elif name == "HEARTBEAT":
            f = ap.flavour
            mav.heartbeat_send(f.mav_type, f.mav_autopilot, f.base_mode(ap.mode, ap.armed), ap.mode,
                               f.system_status(ap.armed, ap.crashed, ap.in_failsafe, ap.mode), 3)
        elif name == "SYS_STATUS":
            c = ap.counters
            rejected = sum(v for k, v in c.items() if k.startswith("setpoint_") and k not in
                           ("setpoint_accepted", "setpoint_timeout"))
            # the PX4 flavour stands for PX4's SITL, which has a (simulated) GPS: MAVSDK's global-position
            # health is this bit (TelemetryImpl::process_sys_status)
            sensors = _SENSORS | (_m.MAV_SYS_STATUS_SENSOR_GPS if ap.flavour.has_gps else 0)
            enabled = sensors | (_m.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS if ap.armed else 0)
            # ArduPilot reports GEOFENCE healthy while no fence has failed (MAVProxy reads it)
            health = 0 if ap.crashed else sensors | _m.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS | _m.MAV_SYS_STATUS_GEOFENCE
            if not globalpos.gps_locked(ap, t):  # no fix yet: GPS and the pre-arm checks unhealthy (ArduCopter)
                health &= ~(_m.MAV_SYS_STATUS_SENSOR_GPS | _m.MAV_SYS_STATUS_PREARM_CHECK)
            mav.sys_status_send(
                sensors | _m.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS, enabled, health,
                min(int(self.cpu_frac * 1000), 1000), 12600, -1, -1, 0,
                min(c["bad_packet"], 65535), min(rejected, 65535),
                min(self.lateness.late, 65535), min(self.step_clock.resyncs, 65535), 0)
        elif not globalpos.send(mav, name, ap, ms):
            return
        self.tx_messages += 1

    def _send_autopilot_version(self) -> None:
        version = (4 << 24) | (6 << 16) | (0 << 8) | 255  # "4.6.0 official"-shaped
        self.mav.autopilot_version_send(
            _CAPABILITIES, version, 0, 0, 0, b"sitlpy\0\0", bytes(8), bytes(8), 0, 0,
            self.config.sysid)
        self.tx_messages += 1

    # ------------------------------------------------------------------ loop
    def report_rejections(self, wall: float, force: bool = False) -> str | None:
        """The "rejected" line (counts since the last one), at most every ``reject_log_interval_s``."""
        if not force and wall < self._next_reject_log:
            return None
        self._next_reject_log = wall + self.config.reject_log_interval_s
        grown = []
        for kind, value in sorted(self.ap.counters.items()):
            if kind in NOT_REJECTIONS:
                continue
            before = self._rejects_reported.get(kind, 0)
            if value > before:
                grown.append(f"{kind}=+{value - before}")
                self._rejects_reported[kind] = value
        if not grown:
            return None
        return f"{self.config.label}: rejected: " + " ".join(grown)

    @property
    def udp_socket(self) -> socket.socket | None:
        """The UDP socket this vehicle listens on (udpin), or None (TCP, serial, udpout)."""
        return self._sock if self._udp_server else None

    def selectable(self) -> Any | None:
        """What ``select`` waits on for this vehicle: the UDP socket, else the TCP client or listener (or None)."""
        return self._sock if self._sock is not None else getattr(self.conn, "fd", None)

    def _wait(self, timeout: float) -> None:
        wait_for_datagrams([self], timeout)

    def step_due(self, now: float | None = None, read: bool = True) -> int:
        """Run every physics step due at wall time ``now`` [s] (None: read the clock), back to back.

        The socket is read once (``read=False``: not at all, the caller knows it is empty): every step due
        was due by ``now``, so whatever arrives while they run belongs to a later step.  Before each step
        the datagrams that arrived by its scheduled time are handled (catching up: each at the step of
        its arrival, by its kernel receive stamp); each step's lateness is recorded; after the last step
        the due telemetry is sent (the freshest sample).

        Returns
        -------
        int
            Steps run; 0 while the next step is still in the future (it is due
            at ``step_clock.due_time()``).
        """
        clock = self.step_clock
        n = clock.steps_due(self.clock_fn() if now is None else now)
        ap = self.ap
        status_lines = self.config.status_interval_s > 0
        if n and read:
            self._read_socket()
        for i in range(n):
            self.poll(until=clock.due_time(), read=False)  # catching up: each datagram at its arrival's step
            t = clock.sim_time()
            late = self.clock_fn() - clock.due_time()
            self.lateness.record(late)
            if status_lines:  # (a fleet has no per-period status line: 1 µs per vehicle and step saved)
                self.period_lateness.record(late)
            prev = ap.state
            ap.step(t)
            self._sense(t + ap.dt, prev)
            clock.advance()
            if ap.outbox:
                self.flush_outbox()
            if i == n - 1:
                self.send_telemetry(t + ap.dt)
        return n

    def run_once(self) -> None:
        """Wait for the next step (answering datagrams meanwhile) and run what is due."""
        now = self.clock_fn()
        if self.step_due(now) == 0:
            self._wait(self.step_clock.due_time() - now)

    def housekeeping(self, wall: float) -> None:
        """The periodic chores at wall time ``wall`` [s]: SYS_STATUS load, "rejected" line, status line."""
        if wall >= self._next_load:  # SYS_STATUS.load: CPU over the last second
            self._next_load = wall + 1.0
            self.cpu_frac = self.load_meter.sample(wall, time.process_time())
        if wall >= self._next_reject_log and self.config.reject_log_interval_s > 0:
            line = self.report_rejections(wall)
            if line is not None and not self.config.quiet:
                print(line, file=self.log, flush=True)
        if self.config.status_interval_s > 0 and wall >= self._next_status:
            self._next_status = wall + self.config.status_interval_s
            cpu = self.cpu.sample(wall, time.process_time())
            if not self.config.quiet:
                print(self.status_line(self.period_lateness, cpu), file=self.log, flush=True)
            self.period_lateness = LatenessStats()

    def run(self) -> None:
        """Run until :attr:`stop_requested` is set (signal handler)."""
        freeze_heap()
        while not self.stop_requested:
            self.run_once()
            self.housekeeping(self.clock_fn())

    # ------------------------------------------------------------------ reports
    def status_line(self, stats: LatenessStats, cpu_frac: float) -> str:
        """One line: time, mode, arming, height, lateness, CPU, packets."""
        ap = self.ap
        c = ap.counters
        return (
            f"{self.config.label}: t={self.vehicle_time():.1f}s {ap.mode_name} "
            f"{'ARMED' if ap.armed else 'disarmed'}{' CRASHED' if ap.crashed else ''} "
            f"z={ap.state[2]:.2f}m steps={stats.count} late={stats.late} "
            f"p99={stats.percentile(0.99) * 1e3:.2f}ms max={stats.max_s * 1e3:.2f}ms "
            f"resyncs={self.step_clock.resyncs} cpu={cpu_frac * 100:.1f}% "
            f"rx={self.rx_messages} tx={self.tx_messages} bad={c['bad_packet']}"
        )

    def summary(self) -> str:
        """Exit summary: overall status line plus every non-zero counter."""
        wall = self.clock_fn()
        cpu = self.cpu.overall(wall, time.process_time())
        label = self.config.label
        line = self.status_line(self.lateness, cpu).replace(f"{label}:", f"{label}: exit:", 1)
        t1 = os.times()
        elapsed = max(wall - self.boot_wall, 1e-9)
        user = (t1.user - self._times0.user) / elapsed * 100.0
        system = (t1.system - self._times0.system) / elapsed * 100.0
        counters = " ".join(f"{k}={v}" for k, v in sorted(self.ap.counters.items()) if v)
        return (f"{line} (user {user:.1f}% sys {system:.1f}%) "
                f"skipped_steps={self.step_clock.skipped_steps}\n"
                f"{label}: counters: {counters or 'none'}")

