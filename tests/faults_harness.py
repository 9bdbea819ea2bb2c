"""Shared helpers of the fault tests (``tests/test_faults_*.py``): real processes on 127.0.0.1.

* :class:`Proc` -- a child process whose stderr lines are collected (with their
  arrival time) by a thread; RSS from ``/proc/PID/status``.
* :func:`start_sitl`, :func:`start_link`, :func:`start_fly` -- the three programs.
* :class:`Observer` -- a pymavlink endpoint talking straight to the vehicle
  (udpout to its port), independent of the link and the ground station.
* :func:`fuzz_datagrams` -- hostile datagrams of every kind, seeded.

Margins are generous: the machine is shared and noisy.
"""

from __future__ import annotations

import math
import os
import random
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

os.environ["MAVLINK20"] = "1"

from interop_support import free_udp_port, quat_from_euler  # noqa: E402, F401 - one copy, re-exported
from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v10 import ardupilotmega as mav1  # noqa: E402
from pymavlink.dialects.v20 import ardupilotmega as mav2  # noqa: E402

M = mavutil.mavlink
ROOT = Path(__file__).resolve().parents[1]
PY = sys.executable


def rss_kb(pid: int) -> int:
    """Resident set size of a process [kB] (``VmRSS`` in /proc/PID/status)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    raise RuntimeError(f"no VmRSS for {pid}")


class Proc:
    """A child process; its stderr (stdout merged) is read line by line into :attr:`lines`."""

    def __init__(self, name: str, argv: list[str], env: dict[str, str] | None = None) -> None:
        self.name = name
        self.argv = argv
        self.lines: list[tuple[float, str]] = []
        self.proc = subprocess.Popen(argv, cwd=ROOT, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                                     stderr=subprocess.STDOUT, text=True, env=env, bufsize=1)
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for raw in self.proc.stdout:
            for part in raw.replace("\r", "\n").splitlines():
                if part.strip():
                    self.lines.append((time.monotonic(), part))

    @property
    def pid(self) -> int:
        return self.proc.pid

    def text(self) -> str:
        """Everything printed so far."""
        return "\n".join(line for _, line in self.lines)

    def wait_line(self, needle: str, timeout: float) -> tuple[float, str]:
        """The first line containing ``needle`` (with its arrival time); AssertionError on time-out."""
        deadline = time.monotonic() + timeout
        seen = 0
        while True:
            lines = self.lines
            for item in lines[seen:]:
                if needle in item[1]:
                    return item
            seen = len(lines)
            if time.monotonic() > deadline:
                raise AssertionError(f"{self.name}: no line with {needle!r} within {timeout} s:\n{self.text()}")
            if self.proc.poll() is not None:
                self._reader.join(1.0)
                if len(self.lines) == seen:
                    raise AssertionError(f"{self.name} exited ({self.proc.returncode}) before {needle!r}:\n"
                                         f"{self.text()}")
            time.sleep(0.02)

    def alive(self) -> bool:
        return self.proc.poll() is None

    def rss_kb(self) -> int:
        return rss_kb(self.pid)

    def wait(self, timeout: float) -> int:
        rc = self.proc.wait(timeout)
        self._reader.join(2.0)
        return rc

    def signal(self, signum: int) -> None:
        if self.alive():
            self.proc.send_signal(signum)

    def stop(self, timeout: float = 10.0) -> int | None:
        """SIGTERM, then SIGKILL after ``timeout``; returns the exit status."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5.0)
        self._reader.join(2.0)
        return self.proc.returncode


def start_sitl(port: int, *args: str, env: dict[str, str] | None = None) -> Proc:
    """``python -m sitl_vehicle`` on udpin:127.0.0.1:PORT; waits for its start-up line."""
    p = Proc("sitl_vehicle", [PY, "-m", "sitl_vehicle", "--mavlink", f"udpin:127.0.0.1:{port}",
                              "--status-interval", "0", *args], env=env)
    p.wait_line("sitl_vehicle: ardupilot", 20.0)
    return p


def start_link(ground_port: int, vehicle_port: int, *args: str) -> Proc:
    """``python -m link`` from udpin:127.0.0.1:GROUND to udpout:127.0.0.1:VEHICLE; waits until ready."""
    p = Proc("link", [PY, "-m", "link", "--ground", f"udpin:127.0.0.1:{ground_port}",
                      "--vehicle", f"udpout:127.0.0.1:{vehicle_port}", "--stats-interval", "0", *args])
    p.wait_line("link: ground", 20.0)
    return p


def start_fly(connect: str, out: Path, *args: str, env: dict[str, str] | None = None) -> Proc:
    """``python -m gcs fly`` (not yet waited for)."""
    return Proc("gcs", [PY, "-m", "gcs", "fly", "--connect", connect, "--out", str(out), *args], env=env)


@contextmanager
def processes() -> Iterator[list[Proc]]:
    """A list to put processes in; every one still running is stopped afterwards."""
    procs: list[Proc] = []
    try:
        yield procs
    finally:
        for p in reversed(procs):
            if p.alive():
                p.stop(5.0)


class Observer:
    """A pymavlink endpoint talking straight to the vehicle's port (a second ground station).

    It keeps the vehicle's latest messages, every STATUSTEXT with its arrival
    time, and samples of position and attitude; :meth:`pump` reads for a while.
    """

    def __init__(self, port: int, source_system: int = 250, key: bytes | None = None) -> None:
        self.conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=source_system,
                                               source_component=190, dialect="ardupilotmega")
        self.conn.port.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
        if key is not None:
            self.conn.setup_signing(key, sign_outgoing=True)
        self.latest: dict[str, Any] = {}
        self.texts: list[tuple[float, str]] = []
        self.positions: list[tuple[float, Any]] = []
        self.attitudes: list[tuple[float, Any]] = []
        self.acks: list[tuple[float, Any]] = []
        self.heartbeats: list[tuple[float, Any]] = []
        self._next_hb = 0.0

    def heartbeat(self) -> None:
        self.conn.mav.heartbeat_send(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0)

    def pump(self, seconds: float, until: Callable[[], bool] | None = None) -> bool:
        """Read for ``seconds`` (a HEARTBEAT every second keeps us a client); True if ``until`` came true."""
        end = time.monotonic() + seconds
        while True:
            now = time.monotonic()
            if now >= self._next_hb:
                self.heartbeat()
                self._next_hb = now + 1.0
            if until is not None and until():
                return True
            if now >= end:
                return False
            msg = self.conn.recv_match(blocking=True, timeout=min(0.05, max(end - now, 0.001)))
            if msg is not None:
                self._note(msg)

    def _note(self, msg: Any) -> None:
        now = time.monotonic()
        mtype = msg.get_type()
        if mtype == "BAD_DATA":
            return
        self.latest[mtype] = msg
        if mtype == "STATUSTEXT":
            self.texts.append((now, msg.text))
        elif mtype == "LOCAL_POSITION_NED":
            self.positions.append((now, msg))
        elif mtype == "ATTITUDE":
            self.attitudes.append((now, msg))
        elif mtype == "COMMAND_ACK":
            self.acks.append((now, msg))
        elif mtype == "HEARTBEAT" and msg.get_srcSystem() == 1:
            self.heartbeats.append((now, msg))

    def text_time(self, needle: str, after: float = -math.inf) -> float | None:
        """Arrival time of the first STATUSTEXT containing ``needle`` after ``after``."""
        for t, text in self.texts:
            if t > after and needle in text:
                return t
        return None

    def command(self, command: int, *params: float, timeout: float = 3.0) -> Any:
        p = list(params) + [0.0] * (7 - len(params))
        sent = time.monotonic()
        self.conn.mav.command_long_send(1, 1, command, 0, *p)
        self.pump(timeout, until=lambda: any(t >= sent and a.command == command for t, a in self.acks))
        for t, a in self.acks:
            if t >= sent and a.command == command:
                return a
        return None

    def close(self) -> None:
        try:
            self.conn.close()
        except OSError:
            pass


def tlog_messages(path: Path) -> list[tuple[float, Any]]:
    """(wall-clock time, message) of every frame pymavlink reads back from a .tlog."""
    log = mavutil.mavlink_connection(str(path), dialect="ardupilotmega")
    out = []
    while True:
        msg = log.recv_match()
        if msg is None:
            return out
        if msg.get_type() != "BAD_DATA":
            out.append((msg._timestamp, msg))


def summary_counters(sitl: Proc) -> dict[str, int]:
    """The ``sitl_vehicle: counters:`` line of the exit summary as a dict."""
    for _, line in reversed(sitl.lines):
        if line.startswith("sitl_vehicle: counters:"):
            items = line.split(":", 2)[2].split()
            return {k: int(v) for k, v in (item.split("=") for item in items if "=" in item)}
    raise AssertionError(f"no counters line:\n{sitl.text()}")


# ---------------------------------------------------------------------------- fuzzing
def _encoder(version: int, sysid: int = 255, compid: int = 190) -> Any:
    mod = mav2 if version == 2 else mav1
    m = mod.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    m.robust_parsing = True
    return m


def _hostile_float(rng: random.Random) -> float:
    return rng.choice((math.nan, math.inf, -math.inf, 1e38, -1e38, 3.4e38))


def _frame(mav: Any, msg: Any) -> bytes:
    return bytes(msg.pack(mav))


def _raw_v2(msg_id: int, payload: bytes, sysid: int, compid: int, crc_extra: int, seq: int = 0) -> bytes:
    """A MAVLink 2 frame with a correct CRC for any message id."""
    from pymavlink.generator.mavcrc import x25crc

    header = struct.pack("<BBBBBBB", 0xFD, len(payload), 0, 0, seq & 0xFF, sysid, compid)
    header += struct.pack("<I", msg_id)[:3]
    crc = x25crc(header[1:] + payload)
    crc.accumulate(bytes([crc_extra]))
    return header + payload + struct.pack("<H", crc.crc)


#: Kinds of hostile datagrams and their share of a fuzz run.
FUZZ_KINDS = {
    "random": 0.18,
    "truncated": 0.12,
    "concatenated": 0.06,
    "bad_crc": 0.12,
    "mavlink1": 0.08,
    "unknown_id": 0.08,
    "oversized": 0.002,
    "hostile_setpoint": 0.26,
    "hostile_command": 0.05,
    "wrong_target": 0.05,
    "hostile_telemetry": 0.028,
}


def _hostile_setpoint(mav: Any, rng: random.Random, target: int = 1) -> Any:
    """A SET_ATTITUDE_TARGET that must be refused: NaN/inf, non-unit q, thrust out of range, tilt >= 90 deg."""
    q = [1.0, 0.0, 0.0, 0.0]
    rates = [0.0, 0.0, 0.0]
    thrust = 0.5
    mask = 7
    what = rng.randrange(6)
    if what == 0:
        q[rng.randrange(4)] = _hostile_float(rng)
    elif what == 1:
        scale = rng.choice((0.0, 0.5, 0.97, 1.03, 2.0, 1e6))
        q = [v * scale for v in quat_from_euler(rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5), rng.uniform(-3, 3))]
    elif what == 2:
        thrust = rng.choice((math.nan, math.inf, -math.inf, -0.5, 1.5, 100.0, -1e9))
    elif what == 3:
        roll = rng.choice((1.0, -1.0)) * rng.uniform(math.pi / 2 + 0.01, math.pi)
        q = quat_from_euler(roll, rng.uniform(-0.3, 0.3), 0.0)
    elif what == 4:
        pitch = rng.choice((1.0, -1.0)) * math.pi / 2
        q = quat_from_euler(0.0, pitch, 0.0)
    else:
        mask = 0
        rates[rng.randrange(3)] = _hostile_float(rng)
    return mav.set_attitude_target_encode(0, target, 1, mask, q, *rates, thrust)


def _hostile_command(mav: Any, rng: random.Random) -> Any:
    """Commands with NaN/inf parameters, or a force-disarm / mode change addressed to another system."""
    what = rng.randrange(4)
    if what == 0:
        return mav.command_long_encode(1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, _hostile_float(rng),
                                       _hostile_float(rng), 0, 0, 0, 0, 0)
    if what == 1:
        return mav.command_long_encode(1, 1, M.MAV_CMD_DO_SET_MODE, 0, _hostile_float(rng), _hostile_float(rng),
                                       0, 0, 0, 0, 0)
    if what == 2:
        return mav.param_set_encode(1, 1, b"GUID_TIMEOUT", _hostile_float(rng), M.MAV_PARAM_TYPE_REAL32)
    return mav.command_long_encode(1, 1, M.MAV_CMD_SET_MESSAGE_INTERVAL, 0, _hostile_float(rng),
                                   _hostile_float(rng), 0, 0, 0, 0, 0)


def _wrong_target(mav: Any, rng: random.Random) -> Any:
    target = rng.choice((2, 7, 42, 254))
    what = rng.randrange(3)
    if what == 0:
        return mav.command_long_encode(target, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 21196, 0, 0, 0, 0, 0)
    if what == 1:
        return mav.set_mode_encode(target, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 9)
    return mav.set_attitude_target_encode(0, target, 1, 7, quat_from_euler(0.5, 0.3, 0.0), 0, 0, 0, 0.0)


def _hostile_telemetry(rng: random.Random) -> bytes:
    """Vehicle telemetry (system 1 or a stranger) with NaN/inf or absurd values."""
    sysid = rng.choice((1, 1, 1, 42))
    mav = _encoder(2, sysid, 1)
    vals = [rng.uniform(-1, 1) for _ in range(6)]
    vals[rng.randrange(6)] = _hostile_float(rng)
    what = rng.randrange(3)
    if what == 0:
        msg = mav.local_position_ned_encode(rng.randrange(1 << 31), *vals)
    elif what == 1:
        msg = mav.attitude_encode(rng.randrange(1 << 31), *vals)
    else:
        msg = mav.timesync_encode(rng.randrange(1, 1 << 62), rng.randrange(1, 1 << 62))
    return _frame(mav, msg)


def fuzz_datagrams(n: int, seed: int = 1, pool: int = 20000) -> Iterator[tuple[str, bytes]]:
    """``n`` hostile datagrams (kind, bytes): a seeded pool of ``pool`` distinct ones, sent in random order.

    Kinds (:data:`FUZZ_KINDS`): random bytes, truncated and concatenated frames,
    bad CRCs, MAVLink 1 frames, unknown message ids (good CRC), oversized
    datagrams (64 kB), refused setpoints (NaN and +-inf, non-unit
    quaternions, thrust outside [0, 1], tilt >= 90 deg), commands with
    NaN/inf parameters, messages for another system, hostile telemetry.
    """
    rng = random.Random(seed)
    v2 = _encoder(2)
    v1 = _encoder(1)
    kinds = list(FUZZ_KINDS)
    weights = [FUZZ_KINDS[k] for k in kinds]
    items: list[tuple[str, bytes]] = []
    for _ in range(pool):
        kind = rng.choices(kinds, weights)[0]
        good = _frame(v2, _hostile_setpoint(v2, rng)) if rng.random() < 0.5 else _frame(
            v2, v2.timesync_encode(0, rng.randrange(1, 1 << 62)))
        if kind == "random":
            data = rng.randbytes(rng.randrange(1, 300))
            if rng.random() < 0.3:
                data = bytes([0xFD]) + data  # starts like a frame
        elif kind == "truncated":
            data = good[: rng.randrange(1, len(good))]
        elif kind == "concatenated":
            parts = [good, _frame(v2, _hostile_setpoint(v2, rng)), good[: rng.randrange(1, len(good))]]
            rng.shuffle(parts)
            data = b"".join(parts)
        elif kind == "bad_crc":
            b = bytearray(good)
            i = rng.randrange(1, len(b))
            b[i] ^= 1 << rng.randrange(8)
            data = bytes(b)
        elif kind == "mavlink1":
            msg = _hostile_setpoint(v1, rng) if rng.random() < 0.7 else v1.heartbeat_encode(6, 8, 0, 0, 0)
            data = _frame(v1, msg)
            if rng.random() < 0.3:
                b = bytearray(data)
                b[-1] ^= 0x55
                data = bytes(b)
        elif kind == "unknown_id":
            data = _raw_v2(rng.randrange(60000, 1 << 24), rng.randbytes(rng.randrange(0, 60)), 255, 190,
                           rng.randrange(256))
        elif kind == "oversized":
            data = rng.randbytes(65507)
        elif kind == "hostile_setpoint":
            data = _frame(v2, _hostile_setpoint(v2, rng))
        elif kind == "hostile_command":
            data = _frame(v2, _hostile_command(v2, rng))
        elif kind == "wrong_target":
            data = _frame(v2, _wrong_target(v2, rng))
        else:
            data = _hostile_telemetry(rng)
        items.append((kind, data))
    for _ in range(n):
        yield items[rng.randrange(pool)]


def send_paced(sock: socket.socket, addr: tuple[str, int], datagrams: Iterator[tuple[str, bytes]],
               rate_hz: float, counts: dict[str, int], stop: threading.Event | None = None) -> int:
    """Send datagrams at about ``rate_hz`` (bursts of 50); count them by kind; returns how many were sent."""
    sent = 0
    t0 = time.monotonic()
    for kind, data in datagrams:
        if stop is not None and stop.is_set():
            break
        ok = False
        for _attempt in range(100):
            try:
                sock.sendto(data, addr)
                ok = True
                break
            except BlockingIOError:  # our own send buffer is full: wait a little
                time.sleep(0.001)
            except OSError:
                break
        if not ok:
            counts["send_error"] = counts.get("send_error", 0) + 1
            continue
        counts[kind] = counts.get(kind, 0) + 1
        sent += 1
        if sent % 50 == 0:
            ahead = t0 + sent / rate_hz - time.monotonic()
            if ahead > 0:
                time.sleep(ahead)
    return sent


class Relay:
    """A fake endpoint in front of the ground station: forwards GCS <-> link and can inject datagrams.

    The ground station connects (udpout) to :attr:`port`; whatever it sends goes
    on to ``upstream`` and whatever comes back is returned to it, from the same
    socket, so injected datagrams come from the address the GCS talks to.
    """

    def __init__(self, upstream: tuple[str, int]) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.port = self.sock.getsockname()[1]
        self.upstream = upstream
        self.gcs: tuple[str, int] | None = None
        self.forwarded = {"up": 0, "down": 0}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        import select

        while not self._stop.is_set():
            if not select.select([self.sock], [], [], 0.1)[0]:
                continue
            for _ in range(64):
                try:
                    data, addr = self.sock.recvfrom(65535)
                except (BlockingIOError, OSError):
                    break
                try:
                    if addr == self.upstream:
                        if self.gcs is not None:
                            self.sock.sendto(data, self.gcs)
                            self.forwarded["down"] += 1
                    else:
                        self.gcs = addr
                        self.sock.sendto(data, self.upstream)
                        self.forwarded["up"] += 1
                except OSError:
                    pass

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.sock.close()
