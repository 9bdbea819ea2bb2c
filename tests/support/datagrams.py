"""Numbered datagrams through a link under test (plain UDP sockets on 127.0.0.1)."""

from __future__ import annotations

import select
import socket
import struct
import time

#: A test datagram: sequence number, send time (time.monotonic).
SEQ = struct.Struct("!Id")


def recv_all(sock: socket.socket, idle: float = 0.3, limit: float = 10.0) -> list[bytes]:
    """Receive datagrams until none arrived for ``idle`` seconds."""
    out: list[bytes] = []
    deadline = time.monotonic() + limit
    while time.monotonic() < deadline and select.select([sock], [], [], idle)[0]:
        out.append(sock.recv(65536))
    return out


def send_seqs(ground: socket.socket, dest: tuple[str, int], vehicle: socket.socket,
              count: int, burst: int = 50, pause: float = 0.003) -> list[int]:
    """Send ``count`` numbered datagrams in bursts; the sequence numbers the vehicle got, in arrival order."""
    got: list[int] = []
    for start in range(0, count, burst):
        for seq in range(start, min(start + burst, count)):
            ground.sendto(SEQ.pack(seq, time.monotonic()), dest)
        time.sleep(pause)
        while select.select([vehicle], [], [], 0)[0]:
            got.append(SEQ.unpack(vehicle.recv(65536)[: SEQ.size])[0])
    got += [SEQ.unpack(d[: SEQ.size])[0] for d in recv_all(vehicle)]
    return got


def round_trip(ground: socket.socket, dest: tuple[str, int], vehicle: socket.socket,
               rate: float, seconds: float) -> tuple[list[float], list[float]]:
    """The ground sends at ``rate``/s, the vehicle echoes; the uplink and downlink delays [s]."""
    up: list[float] = []
    down: list[float] = []
    period = 1.0 / rate
    start = time.monotonic()
    end = start + seconds
    next_send, seq = start, 0
    while True:
        now = time.monotonic()
        if now >= end + 0.5:
            break
        while now < end and next_send <= now:
            ground.sendto(SEQ.pack(seq, time.monotonic()), dest)
            seq += 1
            next_send += period
        for s in select.select([ground, vehicle], [], [], 0.002)[0]:
            data, src = s.recvfrom(65536)
            t = time.monotonic()
            if s is vehicle:
                _seq, t0 = SEQ.unpack(data[: SEQ.size])
                up.append(t - t0)
                vehicle.sendto(data[: SEQ.size] + struct.pack("!d", t), src)
            else:
                down.append(t - struct.unpack_from("!d", data, SEQ.size)[0])
    return up, down


def median(values: list[float]) -> float:
    """Median (the upper one of an even count) of a non-empty list."""
    v = sorted(values)
    return v[len(v) // 2]
