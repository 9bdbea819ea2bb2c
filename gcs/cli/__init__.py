"""Command line of the ground station: ``python -m gcs {simulate,sweep,compare,identify,fly,demo,replay}``.

Every configuration problem ends in one line on stderr and exit code 2,
never a traceback.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from gcs.cli.options import add_controller_options, add_measurement_options, add_vehicle_options
from gcs.config import ConfigError, finite_float, nonnegative_float, positive_float
from gcs.control.controller import YAW_MODES
from gcs.control.stability import UnstablePredictorGains

EXIT_CONFIG = 2


def build_parser() -> argparse.ArgumentParser:
    """The argparse parser of ``gcs``."""
    parser = argparse.ArgumentParser(
        prog="gcs",
        description="Delay-compensating ground station: eq. (7) predictor + eq. (15) backstepping.",
    )
    sub = parser.add_subparsers(dest="command", required=True)

    sim = sub.add_parser("simulate", help="offline closed-loop simulation of Section 5 (figures 3-5)")
    add_controller_options(sim)
    sim.add_argument(
        "--yaw-mode",
        choices=YAW_MODES,
        default=None,
        help="paper: nu_psi sent directly; desired: heading psi_d(t+tau) as on a real link (default paper)",
    )
    sim.add_argument("--dt", type=positive_float, default=None, help="RK4 step [s] (default 0.001)")
    sim.add_argument("--control-rate", type=positive_float, default=None, help="ground loop rate [Hz] (default 1000)")
    sim.add_argument(
        "--actual-tau", type=nonnegative_float, default=None, help="the plant's true input delay [s] (default = --tau)"
    )
    sim.add_argument(
        "--uplink-delay", type=nonnegative_float, default=None, help="true command delay [s] (= --actual-tau)"
    )
    sim.add_argument("--downlink-delay", type=nonnegative_float, default=None, help="telemetry age [s] (default 0)")
    sim.add_argument("--mass-error", type=finite_float, default=None,
                     help="true mass = nominal x (1 + F) (default 0, or the --attitude-response preset's "
                     "airframe: ardupilot -0.054, px4 -0.008, its hover thrust against the one it reports)")
    sim.add_argument("--noise-pos", type=nonnegative_float, default=None, help="position noise std [m] (default 0)")
    sim.add_argument("--noise-vel", type=nonnegative_float, default=None, help="velocity noise std [m/s] (default 0)")
    sim.add_argument("--seed", type=int, default=None, help="noise and jitter seed (default 0)")
    sim.add_argument("--jitter", type=nonnegative_float, default=None,
                     help="uplink delay jitter, uniform +-S, FIFO kept [s] (default 0)")
    sim.add_argument("--attitude-response", choices=("paper", "ardupilot", "ardupilot-first-order", "px4",
                                                           "px4-first-order", "px4-cascade"),
                     default=None,
                     help="the plant's attitude response ahead of eq. (3): paper (none), ardupilot (ArduCopter's "
                     "square-root input shaping and attitude loop fitted on a recorded flight, "
                     "docs/identification.md; reference engine only), ardupilot-first-order (first-order 0.15 s, "
                     "ArduCopter's default ATC_INPUT_TC), px4 (the same structure fitted on a recorded PX4 flight), "
                     "px4-first-order (first-order 1/6.5 s), px4-cascade (P 6 1/s around a rate loop acting 90 ms "
                     "late, fitted on PX4's own SITL, docs/paper-notes.md B8) (default paper)")
    sim.add_argument("--measure-delay", action="store_true", default=None,
                     help="beyond the paper: horizon = measured round trip (uplink + downlink)")
    sim.add_argument("--no-figures", action="store_true", help="skip fig3-5")
    sim.add_argument("--quiet", action="store_true", help="no progress display")
    sim.add_argument(
        "--engine",
        choices=("auto", "reference", "fast"),
        default="auto",
        help="auto: the compiled engine (gcs.sim.fastsim, the same results to the bit) whenever it models the "
        "configuration, else the reference path with a one-line note; reference: the scalar Python path; "
        "fast: the compiled engine or an error (default auto)",
    )
    add_vehicle_options(sim)
    add_measurement_options(sim)

    sweep = sub.add_parser("sweep", help="tau sweep of all schemes: table (Markdown, CSV) and RMS-vs-tau plot")
    sweep.add_argument("--taus", default="0.02,0.05,0.1,0.2,0.3,0.5,0.75,1.0", help="comma-separated delays [s]")
    sweep.add_argument("--schemes", default="paper,fsa,none,ideal", help="comma-separated schemes")
    sweep.add_argument("--duration", type=positive_float, default=50.0, help="mission length [s] (default 50)")
    sweep.add_argument("--control-rate", type=positive_float, default=1000.0, help="ground loop rate [Hz]")
    sweep.add_argument("--jobs", type=int, default=2, help="parallel worker processes (default 2)")
    sweep.add_argument("--out", metavar="DIR", default="runs/sweep", help="output directory (default runs/sweep)")
    sweep.add_argument(
        "--batch",
        type=int,
        default=None,
        metavar="N",
        help="instead of the tau sweep: N randomised Monte-Carlo scenarios cycling through --schemes "
        "(batch.csv, batch.md, batch.png)",
    )
    sweep.add_argument("--seed", type=int, default=0, help="seed of the --batch scenarios (default 0)")
    sweep.add_argument("--scheduler", metavar="tcp://HOST:PORT", default=None,
                       help="run the --batch scenarios on this Dask distributed scheduler (pip install '.[cluster]'; "
                       "its workers need this project installed); default: local worker processes (--jobs)")
    sweep.add_argument("--resume", action="store_true",
                       help="--batch: keep the scenarios already in OUT/batch-progress.csv (same plan), "
                       "run the rest")

    from gcs.sim import compare  # the robustness comparison (beyond the paper)

    compare.add_parser(sub)

    from gcs.cli import identify as identify_cli  # identification from flight logs (beyond the paper)

    identify_cli.add_parser(sub)

    from gcs.cli import flight as flight_cli  # the MAVLink commands (fly, demo)

    flight_cli.add_parsers(sub, add_controller_options)
    from gcs.cli import replay as replay_cli  # gcs replay FILE.tlog

    replay_cli.add_parser(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``gcs`` console script."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        if args.command == "simulate":
            from gcs.cli.simulate import cmd_simulate

            return cmd_simulate(args)
        if args.command == "sweep":
            from gcs.sim.sweep import cmd_sweep

            return cmd_sweep(args)
        if args.command == "identify":
            from gcs.cli.identify import cmd_identify

            return cmd_identify(args)
        if args.command == "compare":
            from gcs.sim.compare import cmd_compare

            return cmd_compare(args)
        if args.command == "replay":
            from gcs.cli.replay import cmd_replay

            return cmd_replay(args)
        from gcs.cli import flight as flight_cli

        return flight_cli.run(args)
    except (UnstablePredictorGains, ConfigError, ValueError) as exc:
        print(f"gcs: error: {exc}", file=sys.stderr)
        return EXIT_CONFIG
    except KeyboardInterrupt:
        print("gcs: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
