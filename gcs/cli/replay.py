"""``gcs replay FILE.tlog``: a flight's summary.json, timeseries.csv and figures from its tlog alone."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from gcs.config import nonnegative_float


def add_parser(sub: argparse._SubParsersAction) -> None:
    """Register ``replay``."""
    replay = sub.add_parser(
        "replay",
        help="summary.json, timeseries.csv and figures of a flight from its tlog (gcs fly's, MAVProxy's, QGC's)",
    )
    replay.add_argument("tlog", metavar="FILE.tlog", help="the flight's tlog (8-byte big-endian µs stamp + frame)")
    replay.add_argument("--out", metavar="DIR", default=None, help="output directory (default FILE's name + -replay)")
    replay.add_argument(
        "--mission",
        choices=("auto", "paper", "none"),
        default="auto",
        help="paper: score the tracking against the Section 5 mission; none: no tracking errors; auto: paper when "
        "the flown path follows it (default auto)",
    )
    replay.add_argument("--tau", type=nonnegative_float, default=0.0, metavar="S",
                        help="the horizon the ground station flew with [s] (its summary's horizon_s): taken when "
                        "its yaw setpoints agree with it, else the one they show; reported and used by the figures")
    replay.add_argument("--no-figures", action="store_true", help="skip the figures")


def cmd_replay(args: argparse.Namespace) -> int:
    """Run ``gcs replay``; a file that is not a usable tlog is one line and exit code 2."""
    from gcs.report.replay import TlogError, read_tlog, replay_flight, write_replay

    path = Path(args.tlog)
    out = Path(args.out) if args.out else path.with_name(path.stem + "-replay")
    try:
        flight = read_tlog(path)
        replay = replay_flight(flight, args.mission, args.tau)
    except TlogError as exc:
        print(f"gcs: error: {path}: {exc}", file=sys.stderr)
        return 2
    written = write_replay(replay, out, figures=not args.no_figures)
    s = replay.summary
    line = f"gcs: replayed {path.name}: vehicle {s['vehicle_sysid']} ({s['autopilot']}), {len(replay.series)} rows"
    if s["mission"] == "paper":
        line += (f", paper mission: RMS {s['rms_position_error_m'] * 1000:.1f} mm, "
                 f"max {s['max_position_error_m'] * 1000:.1f} mm")
    line += f", max tilt {s['max_tilt_deg']:.1f} deg -> {out}/ ({', '.join(written)})"
    print(line, file=sys.stderr)
    return 0
