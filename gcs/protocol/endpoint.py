"""Endpoint URL checks (no pymavlink import, so the command line can validate cheaply)."""

from __future__ import annotations

import ipaddress

SCHEMES = ("udpin", "udpout", "udp", "tcpin")


def split_url(url: str) -> tuple[str, str, int]:
    """Split ``scheme:host:port`` into (``udpin``|``udpout``|``tcpin``, host, port).

    ``udp:`` is pymavlink's alias of ``udpin:``; ``tcpin:`` listens for one
    TCP client (like ArduPilot's SITL on tcp:127.0.0.1:5760).

    Raises
    ------
    ValueError
        With a message naming the problem.
    """
    parts = url.split(":")
    if len(parts) != 3 or parts[0] not in SCHEMES:
        raise ValueError(f"--mavlink must be udpin:HOST:PORT, udpout:HOST:PORT or tcpin:HOST:PORT, got {url!r}")
    scheme, host, port_s = parts
    try:
        port = int(port_s)
    except ValueError:
        raise ValueError(f"bad port in --mavlink {url!r}") from None
    if not 0 < port < 65536:
        raise ValueError(f"port out of range in --mavlink {url!r}")
    if not host:
        raise ValueError(f"missing host in --mavlink {url!r}")
    return ("udpin" if scheme == "udp" else scheme), host, port


def is_loopback(host: str) -> bool:
    """Whether ``host`` names a loopback address (``localhost``, 127.0.0.0/8, ::1)."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False
