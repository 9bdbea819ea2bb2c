"""Free ports and plain UDP sockets on 127.0.0.1."""

from __future__ import annotations

import socket


def udp_socket(port: int = 0) -> socket.socket:
    """A UDP socket bound to 127.0.0.1 (``port`` 0: the kernel picks) with a 4 MiB receive buffer."""
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 * 1024 * 1024)
    try:
        s.bind(("127.0.0.1", port))
    except OSError:
        s.close()
        raise
    return s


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


def free_udp_ports(count: int, hold: bool = False) -> tuple[int, list[socket.socket]]:
    """The first of ``count`` consecutive free UDP ports on 127.0.0.1, and their sockets if ``hold``.

    With ``hold`` the ports stay bound (by the returned sockets, which the caller
    closes); otherwise they are free again when this returns.
    """
    for _ in range(200):
        base = free_udp_port()
        if base + count > 65536:
            continue
        socks: list[socket.socket] = []
        try:
            for k in range(count):
                socks.append(udp_socket(base + k))
        except OSError:
            for s in socks:
                s.close()
            continue
        if not hold:
            for s in socks:
                s.close()
            socks = []
        return base, socks
    raise RuntimeError(f"no {count} consecutive free UDP ports")
