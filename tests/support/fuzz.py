"""Hostile datagrams for the fault tests, and a relay that can inject them.

* :func:`fuzz_datagrams` -- hostile datagrams of every kind, seeded.
* :func:`send_paced` -- send them at a rate.
* :class:`Relay` -- a fake endpoint in front of the ground station.
"""

from __future__ import annotations

import math
import random
import socket
import struct
import threading
import time
from collections.abc import Iterator
from typing import Any

from pymavlink.dialects.v10 import ardupilotmega as mav1
from pymavlink.dialects.v20 import ardupilotmega as mav2

from tests.support.mavlink import M, quat_from_euler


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
