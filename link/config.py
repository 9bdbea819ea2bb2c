"""Configuration of the link emulator: connection strings and impairment settings.

Everything here is pure (no sockets are opened); invalid input raises
:class:`ConfigError` with a one-line, user-facing message.
"""

from __future__ import annotations

import ipaddress
import math
import os
import socket
from dataclasses import asdict, dataclass, field, replace
from typing import Any

#: Connection-string modes understood by :func:`parse_endpoint` (``udp`` is an alias of
#: ``udpin``, as in pymavlink's ``mavutil``).
MODES = ("udpin", "udpout")

#: Largest payload of a single IPv4 UDP datagram.
MAX_DATAGRAM = 65507


#: Directions a blackout can cut.
BLACKOUT_DIRECTIONS = ("both", "uplink", "downlink")


def parse_blackout(text: str) -> tuple[float, float]:
    """Parse ``START:DURATION`` (seconds after start-up) of ``--blackout``.

    Raises
    ------
    ConfigError
        If it is not two finite numbers >= 0.
    """
    start, sep, length = text.partition(":")
    try:
        if not sep:
            raise ValueError
        window = (float(start), float(length))
    except ValueError:
        raise ConfigError(f"invalid --blackout {text!r}: expected START:DURATION in seconds") from None
    check_seconds(window[0], "--blackout start")
    check_seconds(window[1], "--blackout duration")
    return window


class ConfigError(ValueError):
    """Invalid command-line input; the message is shown to the user as one line."""


@dataclass(frozen=True)
class Endpoint:
    """One side of the proxy, parsed from ``udpin:HOST:PORT`` or ``udpout:HOST:PORT``.

    Attributes
    ----------
    mode : str
        ``"udpin"`` (the proxy binds ``ip:port`` and learns the peer from incoming
        datagrams) or ``"udpout"`` (the proxy sends to ``ip:port`` from an ephemeral port).
    host : str
        Host as written by the user.
    ip : str
        Resolved IPv4 address.
    port : int
        UDP port (``0`` is allowed for ``udpin`` and means "any free port").
    """

    mode: str
    host: str
    ip: str
    port: int

    @property
    def is_loopback(self) -> bool:
        """Whether :attr:`ip` is a loopback address."""
        return ipaddress.ip_address(self.ip).is_loopback

    def with_port(self, port: int) -> Endpoint:
        """Return a copy with another port (used once an ephemeral port is bound)."""
        return Endpoint(self.mode, self.host, self.ip, port)

    def __str__(self) -> str:
        return f"{self.mode}:{self.ip}:{self.port}"


def parse_endpoint(text: str, what: str) -> Endpoint:
    """Parse a connection string such as ``udpin:127.0.0.1:14550``.

    Parameters
    ----------
    text : str
        The connection string.
    what : str
        Name of the option for error messages (``"ground"`` or ``"vehicle"``).

    Returns
    -------
    Endpoint
        The parsed and resolved endpoint.

    Raises
    ------
    ConfigError
        If the string is malformed, the port is out of range or the host cannot be
        resolved to an IPv4 address.
    """
    parts = text.strip().split(":")
    if len(parts) != 3:
        raise ConfigError(
            f"invalid --{what} {text!r}: expected udpin:HOST:PORT or udpout:HOST:PORT"
        )
    mode, host, port_text = (p.strip() for p in parts)
    mode = mode.lower()
    if mode == "udp":
        mode = "udpin"
    if mode not in MODES:
        raise ConfigError(f"invalid --{what} {text!r}: mode must be udpin or udpout")
    if not host:
        raise ConfigError(f"invalid --{what} {text!r}: empty host")
    try:
        port = int(port_text)
    except ValueError:
        raise ConfigError(f"invalid --{what} {text!r}: port must be an integer") from None
    low = 0 if mode == "udpin" else 1
    if not low <= port <= 65535:
        raise ConfigError(f"invalid --{what} {text!r}: port must be in {low}..65535")
    return Endpoint(mode, host, _resolve_ipv4(host, text, what), port)


def _resolve_ipv4(host: str, text: str, what: str) -> str:
    """Resolve *host* to a dotted-quad IPv4 address or raise :class:`ConfigError`."""
    try:
        return str(ipaddress.IPv4Address(host))
    except ValueError:
        pass
    try:
        infos = socket.getaddrinfo(host, None, socket.AF_INET, socket.SOCK_DGRAM)
    except (OSError, UnicodeError):
        infos = []
    if not infos:
        raise ConfigError(f"invalid --{what} {text!r}: cannot resolve host {host!r} (IPv4)")
    return str(infos[0][4][0])


@dataclass(frozen=True)
class DirectionConfig:
    """Impairments of one direction.

    Attributes
    ----------
    delay : float
        Base one-way delay in seconds.
    jitter : float
        Half-width in seconds of the uniform delay perturbation.
    loss : float
        Probability of dropping a datagram.
    duplicate : float
        Probability of sending an extra copy (with the same delay).
    """

    delay: float = 0.0
    jitter: float = 0.0
    loss: float = 0.0
    duplicate: float = 0.0

    def validate(self, name: str) -> None:
        """Raise :class:`ConfigError` if a value is out of range.

        Parameters
        ----------
        name : str
            Direction name for the message (``"uplink"`` / ``"downlink"``).
        """
        for label, value in (("delay", self.delay), ("jitter", self.jitter)):
            check_seconds(value, f"{name} {label}")
        for label, value in (("loss", self.loss), ("duplicate", self.duplicate)):
            check_probability(value, f"{name} {label}")


def check_seconds(value: float, label: str) -> None:
    """Raise :class:`ConfigError` unless *value* is a finite, non-negative duration."""
    if not math.isfinite(value) or value < 0:
        raise ConfigError(f"invalid {label} {value!r}: must be a finite number >= 0 (seconds)")
    if value > 3600:
        raise ConfigError(f"invalid {label} {value!r}: must be <= 3600 s")


def check_probability(value: float, label: str) -> None:
    """Raise :class:`ConfigError` unless *value* is a probability in [0, 1]."""
    if not (math.isfinite(value) and 0.0 <= value <= 1.0):
        raise ConfigError(f"invalid {label} {value!r}: must be a probability in [0, 1]")


@dataclass(frozen=True)
class LinkConfig:
    """Complete configuration of a link process.

    Attributes
    ----------
    ground, vehicle : Endpoint
        The two sides.
    uplink, downlink : DirectionConfig
        Impairments of ground -> vehicle and vehicle -> ground.
    reorder : bool
        Let jittered datagrams overtake each other (default: keep FIFO order).
    seed : int
        Seed of the per-direction random generators.
    stats_json : str or None
        Path of the statistics JSON document.
    stats_interval : float
        Seconds between periodic summaries (0 = off).
    quiet : bool
        Suppress the periodic and final summaries on stderr.
    decode : bool
        Count MAVLink message types (decoded off the hot path, in idle time).
    kernel_timestamps : bool
        Stamp arrivals with the kernel's receive time (``SO_TIMESTAMPNS``).
    spin_ms : float
        Upper bound of the adaptive busy-wait before each release (milliseconds).
    blackouts : tuple of (start, duration)
        Windows [s after start-up] during which every arriving datagram of the
        ``blackout_direction`` is dropped (a radio blackout); SIGUSR1 toggles
        a blackout by hand as well.
    blackout_direction : str
        ``both``, ``uplink`` or ``downlink``.
    monitor : Endpoint or None
        A second ground station (QGroundControl, MAVProxy) that gets a copy of every downlink
        datagram as it is released to the ground (delayed, after loss and duplication: what the
        ground sees); ``udpout`` sends to a fixed address, ``udpin`` binds and learns it.
    monitor_commands : bool
        Forward what the monitor sends to the vehicle (through the uplink's impairments, like the
        ground's); by default it is dropped and counted.
    """

    ground: Endpoint
    vehicle: Endpoint
    uplink: DirectionConfig = field(default_factory=lambda: DirectionConfig(delay=0.1))
    downlink: DirectionConfig = field(default_factory=DirectionConfig)
    reorder: bool = False
    seed: int = 0
    stats_json: str | None = None
    stats_interval: float = 5.0
    quiet: bool = False
    decode: bool = True
    kernel_timestamps: bool = True
    spin_ms: float = 0.6
    blackouts: tuple[tuple[float, float], ...] = ()
    blackout_direction: str = "both"
    monitor: Endpoint | None = None
    monitor_commands: bool = False

    def validate(self) -> None:
        """Raise :class:`ConfigError` if any setting is out of range."""
        for start, length in self.blackouts:
            check_seconds(start, "--blackout start")
            check_seconds(length, "--blackout duration")
        if self.blackout_direction not in BLACKOUT_DIRECTIONS:
            raise ConfigError(f"invalid --blackout-direction {self.blackout_direction!r}: "
                              f"choose from {', '.join(BLACKOUT_DIRECTIONS)}")
        self.uplink.validate("uplink")
        self.downlink.validate("downlink")
        check_seconds(self.stats_interval, "--stats-interval")
        if not (math.isfinite(self.spin_ms) and 0.0 <= self.spin_ms <= 20.0):
            raise ConfigError(f"invalid --spin-ms {self.spin_ms!r}: must be in [0, 20]")
        if self.vehicle.mode == "udpin" and self.ground.mode == "udpin":
            same = (self.vehicle.ip, self.vehicle.port) == (self.ground.ip, self.ground.port)
            if same and self.ground.port != 0:
                raise ConfigError("--ground and --vehicle cannot bind the same address")
        if self.monitor is not None:
            for ep, what in ((self.ground, "--ground"), (self.vehicle, "--vehicle")):
                if (ep.ip, ep.port) == (self.monitor.ip, self.monitor.port) and ep.port != 0:
                    raise ConfigError(f"--monitor {self.monitor} is the address of {what}")
        elif self.monitor_commands:
            raise ConfigError("--monitor-commands needs --monitor")

    def to_dict(self) -> dict[str, Any]:
        """Return all settings as a JSON-serialisable dictionary."""
        out = asdict(self)
        out["ground"] = str(self.ground)
        out["vehicle"] = str(self.vehicle)
        out["monitor"] = str(self.monitor) if self.monitor is not None else None
        return out


#: Largest ``--links`` count.
MAX_LINKS = 64


def check_link_count(count: int) -> None:
    """Raise :class:`ConfigError` unless *count* is a valid ``--links`` value (1..MAX_LINKS)."""
    if not 1 <= count <= MAX_LINKS:
        raise ConfigError(f"invalid --links {count}: must be in 1..{MAX_LINKS}")


def numbered_path(path: str, number: int) -> str:
    """Insert ``-NUMBER`` before the extension: ``stats.json`` -> ``stats-3.json``."""
    root, ext = os.path.splitext(path)
    return f"{root}-{number}{ext}"


def replicate_links(cfg: LinkConfig, count: int) -> list[LinkConfig]:
    """Configurations of ``--links count`` independent links derived from *cfg*.

    Link ``k`` (0-based) uses the ground, vehicle (and monitor) ports ``+ k`` (a ``udpin`` port 0
    stays 0: every link gets its own free port), seed ``cfg.seed + k`` and, for
    ``count > 1``, the stats file :func:`numbered_path` ``(cfg.stats_json, k + 1)``.
    ``count == 1`` returns ``[cfg]`` unchanged.

    Raises
    ------
    ConfigError
        If *count* is out of range, a port would exceed 65535, or the ground ports of
        some link are the vehicle ports of another (datagrams would cross links).
    """
    check_link_count(count)
    if count == 1:
        return [cfg]
    for ep, what in ((cfg.ground, "ground"), (cfg.vehicle, "vehicle"), (cfg.monitor, "monitor")):
        if ep is not None and ep.port and ep.port + count - 1 > 65535:
            raise ConfigError(f"invalid --{what} {ep}: port {ep.port} + {count - 1} exceeds 65535 "
                              f"with --links {count}")
    if _ranges_overlap(cfg.ground, cfg.vehicle, count):
        raise ConfigError(f"--ground {cfg.ground} and --vehicle {cfg.vehicle}: the port ranges of "
                          f"--links {count} overlap")
    return [
        replace(
            cfg,
            ground=_shifted(cfg.ground, k),
            vehicle=_shifted(cfg.vehicle, k),
            monitor=_shifted(cfg.monitor, k) if cfg.monitor is not None else None,
            seed=cfg.seed + k,
            stats_json=numbered_path(cfg.stats_json, k + 1) if cfg.stats_json else None,
        )
        for k in range(count)
    ]


def _shifted(ep: Endpoint, k: int) -> Endpoint:
    """*ep* with its port + *k* (port 0, "any free port", is kept)."""
    return ep.with_port(ep.port + k) if ep.port else ep


def _ranges_overlap(a: Endpoint, b: Endpoint, count: int) -> bool:
    """Whether the port ranges ``port .. port + count - 1`` of *a* and *b* on one IP overlap."""
    if not a.port or not b.port or a.ip != b.ip:
        return False
    return abs(a.port - b.port) < count
