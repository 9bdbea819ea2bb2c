"""The one MAVLink test client, and small MAVLink helpers.

* :class:`MavClient` -- a pymavlink ground endpoint talking to a vehicle (or to a
  link's ground side): it notes the latest message of every type, every
  STATUSTEXT, COMMAND_ACK, position and attitude with its arrival time, and has
  helpers to receive a type, send a command and wait for its ACK, set modes and
  parameters and stream attitude setpoints.
* :func:`vehicle` -- a ``sitl_vehicle`` process and a client talking to it, for one test.
* :func:`quat_from_euler`, :func:`deadline`, :func:`tlog_messages`.
"""

from __future__ import annotations

import math
import os
import signal
import socket
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

os.environ["MAVLINK20"] = "1"

from pymavlink import mavutil  # noqa: E402

from tests.support.procs import Proc, start_sitl  # noqa: E402

M = mavutil.mavlink
HOVER_ATTITUDE = (1.0, 0.0, 0.0, 0.0)
#: SET_ATTITUDE_TARGET type_mask: the body rates are ignored.
ALL_RATES_IGNORED = 7
PX4_OFFBOARD = 6 << 16
PX4_LOITER = (4 << 16) | (3 << 24)
PX4_LAND = (4 << 16) | (6 << 24)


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


class MavClient:
    """A pymavlink ground endpoint: ``udpout:`` to a UDP vehicle (a port or its ``udpin:`` url), ``tcp:`` to a TCP one.

    ``keepalive``: send a GCS HEARTBEAT every second while receiving (stay a client
    of the vehicle).  ``key``: sign what we send.  One HEARTBEAT goes out at once,
    so the vehicle learns our address.
    """

    def __init__(self, vehicle: int | str, source_system: int = 255, source_component: int = 190,
                 key: bytes | None = None, keepalive: bool = False) -> None:
        if isinstance(vehicle, int):
            vehicle = f"udpin:127.0.0.1:{vehicle}"
        kind, host, port = vehicle.split(":")
        url = f"tcp:{host}:{port}" if kind == "tcpin" else f"udpout:{host}:{port}"
        self.master = mavutil.mavlink_connection(url, source_system=source_system,
                                                 source_component=source_component, dialect="ardupilotmega")
        if kind != "tcpin":  # room for the telemetry that piles up while a test waits on something else
            self.master.port.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
        if key is not None:
            self.master.setup_signing(key, sign_outgoing=True)
        self.keepalive = keepalive
        self.latest: dict[str, Any] = {}
        #: (arrival time, text) of every STATUSTEXT; :attr:`statustexts` holds the messages.
        self.texts: list[tuple[float, str]] = []
        self.statustexts: list[Any] = []
        self.positions: list[tuple[float, Any]] = []
        self.attitudes: list[tuple[float, Any]] = []
        self.acks: list[tuple[float, Any]] = []
        self.heartbeats: list[tuple[float, Any]] = []
        self._next_hb = 0.0
        self.announce()

    def close(self) -> None:
        try:
            self.master.close()
        except OSError:
            pass

    # -- receiving
    def announce(self) -> None:
        """One GCS HEARTBEAT."""
        self.master.mav.heartbeat_send(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        self._next_hb = time.monotonic() + 1.0

    def _note(self, msg: Any) -> None:
        now = time.monotonic()
        mtype = msg.get_type()
        if mtype == "BAD_DATA":
            return
        self.latest[mtype] = msg
        if mtype == "STATUSTEXT":
            self.texts.append((now, msg.text))
            self.statustexts.append(msg)
        elif mtype == "LOCAL_POSITION_NED":
            self.positions.append((now, msg))
        elif mtype == "ATTITUDE":
            self.attitudes.append((now, msg))
        elif mtype == "COMMAND_ACK":
            self.acks.append((now, msg))
        elif mtype == "HEARTBEAT" and msg.get_srcComponent() == 1:
            self.heartbeats.append((now, msg))

    def _recv_one(self, timeout: float) -> Any:
        if self.keepalive and time.monotonic() >= self._next_hb:
            self.announce()
        msg = self.master.recv_match(blocking=True, timeout=max(timeout, 0.001))
        if msg is not None:
            self._note(msg)
            if msg.get_type() == "BAD_DATA":
                return None
        return msg

    def recv(self, mtype: str | list[str], timeout: float = 3.0, cond: Callable[[Any], Any] | None = None) -> Any:
        """The next message of a type (optionally satisfying ``cond``), noting all others; None on time-out."""
        types = {mtype} if isinstance(mtype, str) else set(mtype)
        end = time.monotonic() + timeout
        while True:
            left = end - time.monotonic()
            if left <= 0:
                return None
            msg = self._recv_one(min(left, 0.1))
            if msg is not None and msg.get_type() in types and (cond is None or cond(msg)):
                return msg

    def pump(self, seconds: float) -> list[Any]:
        """Receive (and note) everything for ``seconds``; the messages."""
        out = []
        end = time.monotonic() + seconds
        while True:
            left = end - time.monotonic()
            if left <= 0:
                return out
            msg = self._recv_one(min(left, 0.05))
            if msg is not None:
                out.append(msg)

    def pump_until(self, seconds: float, until: Callable[[], Any]) -> bool:
        """Receive for up to ``seconds``; True as soon as ``until()`` is true."""
        end = time.monotonic() + seconds
        while True:
            if until():
                return True
            left = end - time.monotonic()
            if left <= 0:
                return False
            self._recv_one(min(left, 0.05))

    def text_time(self, needle: str, after: float = -math.inf) -> float | None:
        """Arrival time of the first STATUSTEXT containing ``needle`` after ``after``."""
        for t, text in self.texts:
            if t > after and needle in text:
                return t
        return None

    def text_matching(self, needle: str, timeout: float = 3.0) -> Any:
        """A STATUSTEXT message containing ``needle`` (already seen or arriving within ``timeout``)."""
        for msg in self.statustexts:
            if needle in msg.text:
                return msg
        return self.recv("STATUSTEXT", timeout, cond=lambda m: needle in m.text)

    def forget_texts(self) -> None:
        self.texts.clear()
        self.statustexts.clear()

    def heartbeat(self, cond: Callable[[Any], Any] | None = None, timeout: float = 5.0, target: int = 1) -> Any:
        """A vehicle HEARTBEAT (of system ``target``; 0: any) satisfying ``cond``, asked for every 0.2 s."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            self.announce()
            self.master.mav.command_long_send(target, 0 if target == 0 else 1, M.MAV_CMD_REQUEST_MESSAGE, 0,
                                              0, 0, 0, 0, 0, 0, 0)
            hb = self.recv("HEARTBEAT", min(0.2, max(end - time.monotonic(), 0.01)),
                           cond=lambda m: m.get_srcComponent() == 1 and (target == 0 or m.get_srcSystem() == target)
                           and (cond is None or cond(m)))
            if hb is not None:
                return hb
        return None

    def position(self) -> Any:
        """A fresh LOCAL_POSITION_NED."""
        return self.recv("LOCAL_POSITION_NED", 2.0)

    # -- sending
    def command(self, command: int, *params: float, target: int = 1, timeout: float = 3.0,
                confirmation: int = 0) -> Any:
        """COMMAND_LONG to system ``target`` and its COMMAND_ACK from there (None if none came)."""
        p = list(params) + [0.0] * (7 - len(params))
        self.master.mav.command_long_send(target, 1, command, confirmation, *p)
        return self.recv("COMMAND_ACK", timeout,
                         cond=lambda m: m.command == command and (target == 0 or m.get_srcSystem() == target))

    def set_mode(self, mode: int, target: int = 1) -> Any:
        return self.command(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, mode, target=target)

    def arm(self, target: int = 1) -> Any:
        return self.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1, target=target)

    def param(self, name: str, timeout: float = 3.0) -> float | None:
        """PARAM_REQUEST_READ by name; the value or None."""
        self.master.mav.param_request_read_send(1, 1, name.encode(), -1)
        msg = self.recv("PARAM_VALUE", timeout, cond=lambda m: m.param_id == name)
        return None if msg is None else msg.param_value

    def set_param(self, name: str, value: float) -> Any:
        """PARAM_SET and the PARAM_VALUE that answers it (None if none came)."""
        self.master.param_set_send(name, value)
        return self.recv("PARAM_VALUE", 3.0, cond=lambda m: m.param_id == name)

    def guided_armed(self, *params: tuple[str, float]) -> None:
        """Set ``params``, then GUIDED_NOGPS and arm; asserts every step was accepted."""
        for name, value in params:
            reply = self.set_param(name, value)
            assert reply is not None and math.isclose(reply.param_value, value, rel_tol=1e-6), (name, reply)
        assert self.set_mode(20).result == M.MAV_RESULT_ACCEPTED
        assert self.arm().result == M.MAV_RESULT_ACCEPTED

    def setpoint(self, q: Any = HOVER_ATTITUDE, thrust: float = 0.5, type_mask: int = ALL_RATES_IGNORED,
                 rates: tuple[float, float, float] = (0.0, 0.0, 0.0), target: int = 1) -> None:
        """One SET_ATTITUDE_TARGET."""
        self.master.mav.set_attitude_target_send(0, target, 1, type_mask, list(q), *rates, thrust)

    def stream(self, seconds: float, q: Any = HOVER_ATTITUDE, thrust: float = 0.5, rate_hz: float = 50.0,
               type_mask: int = ALL_RATES_IGNORED) -> None:
        """Send one setpoint at ``rate_hz`` for ``seconds``, receiving meanwhile."""
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.setpoint(q, thrust, type_mask)
            self.pump(min(1.0 / rate_hz, max(end - time.monotonic(), 0.0)))

    fly = stream


@contextmanager
def vehicle(*args: str, port: int | None = None) -> Iterator[tuple[Proc, MavClient]]:
    """A ``sitl_vehicle`` and a client that has had its first HEARTBEAT (``client.first_heartbeat``).

    On leaving without an error the vehicle must exit 0 on SIGTERM, without a traceback.
    """
    proc = start_sitl(port, *args)
    client = None
    ok = False
    try:
        client = MavClient(proc.port)  # type: ignore[attr-defined]
        hb = client.heartbeat(target=0)
        assert hb is not None, "no HEARTBEAT from the vehicle"
        client.first_heartbeat = hb  # type: ignore[attr-defined]
        yield proc, client
        ok = True
    finally:
        if client is not None:
            client.close()
        rc = proc.stop()
        if ok:
            assert rc == 0, proc.text()
            assert "Traceback" not in proc.text(), proc.text()
