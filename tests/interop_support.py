"""Shared helpers of the interoperability tests (``tests/test_interop_*.py``): real processes on 127.0.0.1.

* :class:`Proc` -- a child process whose output lines are collected by a thread.
* :func:`start_sitl`, :func:`start_link` -- the vehicle (either flavour, UDP or TCP) and the latency link.
* :class:`Client` -- a plain pymavlink ground endpoint with small helpers
  (receive a type, send a COMMAND_LONG and wait for its ACK, stream setpoints).
* :func:`deadline` -- a SIGALRM guard around pymavlink's blocking helpers.

Timing tolerances are generous: the machine is shared and noisy.
"""

from __future__ import annotations

import math
import os
import queue
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

os.environ["MAVLINK20"] = "1"

from pymavlink import mavutil  # noqa: E402

M = mavutil.mavlink
ROOT = Path(__file__).resolve().parents[1]
PY = sys.executable
STARTUP_TIMEOUT_S = 20.0
PX4_OFFBOARD = 6 << 16
PX4_LOITER = (4 << 16) | (3 << 24)
PX4_LAND = (4 << 16) | (6 << 24)


def free_udp_port() -> int:
    """A UDP port on 127.0.0.1 that nobody is bound to right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def free_tcp_port() -> int:
    """A TCP port on 127.0.0.1 that nobody listens on right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def quat_from_euler(roll: float, pitch: float, yaw: float) -> list[float]:
    """(w, x, y, z) of ZYX Euler angles."""
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return [
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    ]


class Proc:
    """A child process (stdout and stderr merged) whose lines a thread collects."""

    def __init__(
        self,
        argv: list[str],
        cwd: Path | None = None,
        env: dict[str, str] | None = None,
        stdin: int | None = subprocess.DEVNULL,
    ) -> None:
        full_env = dict(os.environ, PYTHONUNBUFFERED="1", **(env or {}))
        self.proc = subprocess.Popen(
            argv,
            cwd=cwd or ROOT,
            env=full_env,
            stdin=stdin,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            bufsize=1,
        )
        self.lines: list[str] = []
        self._queue: queue.Queue[str] = queue.Queue()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.append(line.rstrip("\n"))
            self._queue.put(line.rstrip("\n"))

    @property
    def text(self) -> str:
        """Everything printed so far."""
        return "\n".join(self.lines)

    def wait_for(self, needle: str | Callable[[str], bool], timeout: float) -> str:
        """The first new line containing ``needle`` (or satisfying it), else AssertionError."""
        match = (lambda ln: needle in ln) if isinstance(needle, str) else needle
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            try:
                line = self._queue.get(timeout=0.1)
            except queue.Empty:
                if self.proc.poll() is not None and self._queue.empty():
                    break
                continue
            if match(line):
                return line
        raise AssertionError(f"no line matching {needle!r} within {timeout} s; output:\n{self.text[-4000:]}")

    def send_line(self, text: str) -> None:
        """Write one line to the child's stdin."""
        assert self.proc.stdin is not None
        self.proc.stdin.write(text + "\n")
        self.proc.stdin.flush()

    def stop(self, timeout: float = 10.0) -> int:
        """SIGTERM (then SIGKILL) this child; its exit status."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        return self.proc.returncode


def start_sitl(autopilot: str = "ardupilot", url: str | None = None, *extra: str) -> tuple[Proc, str]:
    """``python -m sitl_vehicle --autopilot A --mavlink URL`` ready to talk; (process, url)."""
    url = url or f"udpin:127.0.0.1:{free_udp_port()}"
    proc = Proc(
        [PY, "-m", "sitl_vehicle", "--autopilot", autopilot, "--mavlink", url, "--status-interval", "0", *extra]
    )
    proc.wait_for(f"sitl_vehicle: {autopilot} sysid", STARTUP_TIMEOUT_S)
    return proc, url


def start_link(ground_port: int, vehicle_port: int, uplink_s: float, downlink_s: float) -> Proc:
    """``python -m link`` between a ground udpin port and a vehicle udpin port."""
    proc = Proc(
        [
            PY,
            "-m",
            "link",
            "--ground",
            f"udpin:127.0.0.1:{ground_port}",
            "--vehicle",
            f"udpout:127.0.0.1:{vehicle_port}",
            "--uplink-delay",
            str(uplink_s),
            "--downlink-delay",
            str(downlink_s),
            "--stats-interval",
            "0",
        ]
    )
    proc.wait_for("link: ground", STARTUP_TIMEOUT_S)
    return proc


@contextmanager
def running(*procs: Proc) -> Iterator[None]:
    """Stop the processes at the end of the block (in reverse order)."""
    try:
        yield
    finally:
        for p in reversed(procs):
            p.stop()


@contextmanager
def deadline(seconds: int) -> Iterator[None]:
    """Raise TimeoutError if the block takes longer (guards pymavlink's endless waits)."""

    def _raise(signum: int, frame: Any) -> None:
        raise TimeoutError(f"took longer than {seconds} s")

    old = signal.signal(signal.SIGALRM, _raise)
    signal.alarm(seconds)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)


class Client:
    """A pymavlink ground endpoint (``udpout:`` to a UDP vehicle, ``tcp:`` to a TCP one)."""

    def __init__(self, vehicle_url: str) -> None:
        kind, host, port = vehicle_url.split(":")
        url = f"tcp:{host}:{port}" if kind == "tcpin" else f"udpout:{host}:{port}"
        self.master = mavutil.mavlink_connection(url, source_system=255, source_component=190, dialect="ardupilotmega")
        if kind != "tcpin":  # room for the telemetry that piles up while a test waits on something else
            self.master.port.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
        self.texts: list[str] = []
        self.latest: dict[str, Any] = {}
        self.master.mav.heartbeat_send(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0)

    def close(self) -> None:
        """Close the endpoint."""
        try:
            self.master.close()
        except OSError:
            pass

    def _note(self, msg: Any) -> None:
        self.latest[msg.get_type()] = msg
        if msg.get_type() == "STATUSTEXT":
            self.texts.append(msg.text)

    def recv(self, mtype: str | list[str], timeout: float = 3.0, cond: Callable[[Any], bool] | None = None) -> Any:
        """Next message of a type (optionally satisfying ``cond``), noting all others; None on timeout."""
        types = {mtype} if isinstance(mtype, str) else set(mtype)
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            msg = self.master.recv_match(blocking=True, timeout=min(0.1, max(end - time.monotonic(), 0.01)))
            if msg is None:
                continue
            self._note(msg)
            if msg.get_type() in types and (cond is None or cond(msg)):
                return msg
        return None

    def pump(self, seconds: float) -> None:
        """Receive (and note) everything for ``seconds``."""
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            msg = self.master.recv_match(blocking=True, timeout=min(0.05, max(end - time.monotonic(), 0.001)))
            if msg is not None:
                self._note(msg)

    def heartbeat(self, cond: Callable[[Any], bool] | None = None, timeout: float = 5.0) -> Any:
        """A vehicle HEARTBEAT satisfying ``cond`` (asked for with REQUEST_MESSAGE every 0.3 s)."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            self.master.mav.heartbeat_send(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            self.master.mav.command_long_send(1, 1, M.MAV_CMD_REQUEST_MESSAGE, 0, 0, 0, 0, 0, 0, 0, 0)
            hb = self.recv("HEARTBEAT", 0.3, cond=lambda m: m.get_srcComponent() == 1 and (cond is None or cond(m)))
            if hb is not None:
                return hb
        return None

    def command(self, command: int, *params: float, timeout: float = 3.0, confirmation: int = 0) -> Any:
        """COMMAND_LONG and its COMMAND_ACK (None if none came)."""
        p = list(params) + [0.0] * (7 - len(params))
        self.master.mav.command_long_send(1, 1, command, confirmation, *p)
        return self.recv("COMMAND_ACK", timeout, cond=lambda m: m.command == command)

    def param(self, name: str, timeout: float = 3.0) -> float | None:
        """PARAM_REQUEST_READ by name; the value or None."""
        self.master.mav.param_request_read_send(1, 1, name.encode(), -1)
        msg = self.recv("PARAM_VALUE", timeout, cond=lambda m: m.param_id == name)
        return None if msg is None else msg.param_value

    def setpoint(
        self,
        q: Any = (1.0, 0.0, 0.0, 0.0),
        thrust: float = 0.5,
        type_mask: int = 7,
        rates: tuple[float, float, float] = (0.0, 0.0, 0.0),
    ) -> None:
        """One SET_ATTITUDE_TARGET."""
        self.master.mav.set_attitude_target_send(0, 1, 1, type_mask, list(q), *rates, thrust)

    def stream(
        self,
        seconds: float,
        q: Any = (1.0, 0.0, 0.0, 0.0),
        thrust: float = 0.5,
        rate_hz: float = 50.0,
        type_mask: int = 7,
    ) -> None:
        """Stream one setpoint at ``rate_hz`` for ``seconds``, receiving meanwhile."""
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.setpoint(q, thrust, type_mask)
            self.pump(min(1.0 / rate_hz, max(end - time.monotonic(), 0.0)))

    def position(self) -> Any:
        """A fresh LOCAL_POSITION_NED."""
        return self.recv("LOCAL_POSITION_NED", 2.0)


def run_gcs(*args: str, timeout: float = 120.0) -> subprocess.CompletedProcess:
    """``python -m gcs ARGS`` to completion."""
    return subprocess.run([PY, "-m", "gcs", *args], cwd=ROOT, capture_output=True, text=True, timeout=timeout)
