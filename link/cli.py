"""Command line of the link emulator (``python -m link`` / ``link``)."""

from __future__ import annotations

import argparse
import sys
from typing import NoReturn

from link.config import (
    BLACKOUT_DIRECTIONS,
    MAX_LINKS,
    ConfigError,
    DirectionConfig,
    LinkConfig,
    check_link_count,
    parse_blackout,
    parse_endpoint,
    replicate_links,
)

DEFAULT_GROUND = "udpin:127.0.0.1:14550"
DEFAULT_VEHICLE = "udpout:127.0.0.1:14560"

#: Exit status for invalid input (argparse convention).
EXIT_USAGE = 2


class _Parser(argparse.ArgumentParser):
    """ArgumentParser whose errors are a single ``link: error: ...`` line."""

    def error(self, message: str) -> NoReturn:
        raise ConfigError(f"{message} (see --help)")


def build_parser() -> argparse.ArgumentParser:
    """Return the argument parser."""
    p = _Parser(
        prog="link",
        description="UDP proxy emulating a slow radio link between a MAVLink ground "
        "station and a vehicle (delay, jitter, loss, duplication, reordering).",
    )
    p.add_argument("--ground", default=DEFAULT_GROUND, metavar="udpin:HOST:PORT",
                   help=f"ground-station side (default {DEFAULT_GROUND}; udpout:HOST:PORT "
                   "sends to a fixed ground address)")
    p.add_argument("--vehicle", default=DEFAULT_VEHICLE, metavar="udpout:HOST:PORT",
                   help=f"vehicle side (default {DEFAULT_VEHICLE}; udpin:HOST:PORT binds "
                   "and learns the vehicle address)")
    p.add_argument("--uplink-delay", type=float, default=0.1, metavar="S",
                   help="ground -> vehicle delay in seconds (default 0.1)")
    p.add_argument("--downlink-delay", type=float, default=0.0, metavar="S",
                   help="vehicle -> ground delay in seconds (default 0)")
    for name, meta, what in (
        ("jitter", "S", "uniform delay jitter +-S seconds"),
        ("loss", "P", "drop probability"),
        ("duplicate", "P", "probability of an extra copy"),
    ):
        p.add_argument(f"--{name}", type=float, default=0.0, metavar=meta,
                       help=f"{what}, both directions (default 0)")
        for direction in ("uplink", "downlink"):
            p.add_argument(f"--{direction}-{name}", type=float, default=None, metavar=meta,
                           help=f"{what}, {direction} only (overrides --{name})")
    p.add_argument("--blackout", action="append", default=[], metavar="START:DURATION",
                   help="drop every datagram for DURATION seconds from START seconds after start-up "
                   "(repeatable; SIGUSR1 toggles a blackout by hand)")
    p.add_argument("--blackout-direction", choices=BLACKOUT_DIRECTIONS, default="both",
                   help="which direction a blackout cuts (default both)")
    p.add_argument("--reorder", action="store_true",
                   help="let jittered datagrams overtake (default: keep FIFO order)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--stats-json", metavar="FILE", default=None,
                   help="write statistics JSON here (at exit and every --stats-interval)")
    p.add_argument("--stats-interval", type=float, default=5.0, metavar="S",
                   help="seconds between one-line summaries on stderr (default 5, 0 = off)")
    p.add_argument("--quiet", action="store_true",
                   help="no periodic/final summaries (the startup line is still printed)")
    p.add_argument("--no-decode", dest="decode", action="store_false",
                   help="do not count MAVLink message types")
    p.add_argument("--no-kernel-timestamps", dest="kernel_timestamps", action="store_false",
                   help="stamp arrivals in user space instead of with SO_TIMESTAMPNS")
    p.add_argument("--spin-ms", type=float, default=0.6, metavar="MS",
                   help="upper bound of the adaptive busy-wait before each release "
                   "(default 0.6; 0 = never spin)")
    p.add_argument("--realtime", action="store_true",
                   help="real-time mode: SCHED_FIFO priority 48, memory locked, the busy-wait bounded to 25%% of "
                   "the time, RLIMIT_RTTIME watchdog (where not permitted: one warning line, normal scheduler)")
    p.add_argument("--cpu", type=_cpu, default=None, metavar="N",
                   help="pin the process to CPU N (with or without --realtime)")
    p.add_argument("--monitor", default=None, metavar="udpout:HOST:PORT",
                   help="copy the vehicle's downlink, as released to the ground (delayed, after loss and "
                   "duplication), to a second ground station (QGroundControl, MAVProxy) watching the flight; "
                   "udpin:HOST:PORT binds and answers whoever sends first")
    p.add_argument("--monitor-commands", action="store_true",
                   help="forward what the monitor sends to the vehicle (through the uplink's impairments); "
                   "by default it is dropped and counted in the statistics")
    p.add_argument("--links", type=int, default=1, metavar="N",
                   help=f"run N independent links (1..{MAX_LINKS}, default 1) in this process: link K "
                   "(0-based) uses the --ground and --vehicle ports + K, seed --seed + K and, with "
                   "--stats-json FILE, FILE with -K+1 before the extension (stats-1.json ...)")
    return p


def _cpu(text: str) -> int:
    """argparse type of ``--cpu``: a CPU this process may run on."""
    from link import rtmode

    try:
        return rtmode.parse_cpu(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc).removeprefix("--cpu ")) from None


def _direction(args: argparse.Namespace, name: str, delay: float) -> DirectionConfig:
    """Build one direction's settings; per-direction flags override the plain ones."""

    def pick(key: str) -> float:
        own = getattr(args, f"{name}_{key}")
        return float(getattr(args, key) if own is None else own)

    return DirectionConfig(
        delay=delay, jitter=pick("jitter"), loss=pick("loss"), duplicate=pick("duplicate")
    )


def config_from_args(argv: list[str] | None) -> LinkConfig:
    """Parse and validate the command line.

    Raises
    ------
    ConfigError
        On any invalid input.
    """
    return _config(build_parser().parse_args(argv))


def configs_from_args(argv: list[str] | None) -> list[LinkConfig]:
    """Parse and validate the command line; return one configuration per ``--links``.

    Raises
    ------
    ConfigError
        On any invalid input.
    """
    return _configs(build_parser().parse_args(argv))


def _configs(args: argparse.Namespace) -> list[LinkConfig]:
    check_link_count(args.links)
    return replicate_links(_config(args), args.links)


def _config(args: argparse.Namespace) -> LinkConfig:
    """Build and validate the (first link's) configuration from parsed arguments."""
    cfg = LinkConfig(
        ground=parse_endpoint(args.ground, "ground"),
        vehicle=parse_endpoint(args.vehicle, "vehicle"),
        uplink=_direction(args, "uplink", args.uplink_delay),
        downlink=_direction(args, "downlink", args.downlink_delay),
        reorder=args.reorder,
        seed=args.seed,
        stats_json=args.stats_json,
        stats_interval=args.stats_interval,
        quiet=args.quiet,
        decode=args.decode,
        kernel_timestamps=args.kernel_timestamps,
        spin_ms=args.spin_ms,
        blackouts=tuple(parse_blackout(b) for b in args.blackout),
        blackout_direction=args.blackout_direction,
        monitor=parse_endpoint(args.monitor, "monitor") if args.monitor else None,
        monitor_commands=args.monitor_commands,
    )
    cfg.validate()
    return cfg


def main(argv: list[str] | None = None) -> int:
    """Run the link proxy.

    Parameters
    ----------
    argv : list of str, optional
        Arguments (default ``sys.argv[1:]``).

    Returns
    -------
    int
        0 after a clean stop (SIGINT/SIGTERM), 2 on invalid input or bind failure.
    """
    try:
        args = build_parser().parse_args(argv)
        cfgs = _configs(args)
        from link.multi import LinkGroup  # imported late: fast failure on bad input
        from link.proxy import LinkProxy

        labels = ["link"] if len(cfgs) == 1 else [f"link[{k + 1}]" for k in range(len(cfgs))]
        group = LinkGroup([LinkProxy(cfg, label=label) for cfg, label in zip(cfgs, labels, strict=True)],
                          realtime=args.realtime, cpu=args.cpu)
        group.open()
    except ConfigError as exc:
        sys.stderr.write(f"link: error: {exc}\n")
        sys.stderr.flush()
        return EXIT_USAGE
    except SystemExit as exc:  # --help
        return exc.code if isinstance(exc.code, int) else 0
    except KeyboardInterrupt:
        return 0
    return group.run()


if __name__ == "__main__":
    sys.exit(main())
