"""``gcs fly`` and ``gcs demo`` command lines."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from pathlib import Path

from gcs.config import load_toml, nonnegative_float, positive_float


def probability(text: str) -> float:
    """argparse type: a probability in [0, 1]."""
    value = nonnegative_float(text)
    if value > 1:
        raise argparse.ArgumentTypeError(f"must be in [0, 1], got {text}")
    return value


AUTOPILOTS = ("auto", "ardupilot", "px4")
DEFAULT_CONNECT = "udpout:127.0.0.1:14550"


class _AppendOverDefault(argparse.Action):
    """A repeatable option whose default list is replaced (not extended) by the first value given."""

    def __call__(self, parser: argparse.ArgumentParser, namespace: argparse.Namespace, values: object,
                 option_string: str | None = None) -> None:
        given = getattr(namespace, "_given_" + self.dest, False)
        current = list(getattr(namespace, self.dest)) if given else []
        setattr(namespace, self.dest, [*current, values])
        setattr(namespace, "_given_" + self.dest, True)
MAX_VEHICLES = 64


def _vehicle_count(text: str) -> int:
    """argparse type: a vehicle count 1..MAX_VEHICLES."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be an integer, got {text!r}") from None
    if not 1 <= value <= MAX_VEHICLES:
        raise argparse.ArgumentTypeError(f"must be 1..{MAX_VEHICLES}, got {value}")
    return value


def add_parsers(sub: argparse._SubParsersAction, add_controller_options: Callable) -> None:
    """Register ``fly`` and ``demo``."""
    fly = sub.add_parser("fly", help="fly the mission against a MAVLink vehicle (SITL, link, or a real autopilot)")
    fly.add_argument(
        "--connect",
        action=_AppendOverDefault,
        default=[DEFAULT_CONNECT],
        help="pymavlink connection string (udpout:/udpin:/tcp:HOST:PORT or serial; "
        "default udpout:127.0.0.1:14550, the link's ground port); repeat it to fly several vehicles from this "
        "one process (results in OUT/vehicle-K/, the fleet's in OUT/summary.json)",
    )
    fly.add_argument(
        "--autopilot",
        choices=AUTOPILOTS,
        default="auto",
        help="autopilot profile: ardupilot (GUIDED_NOGPS, GUID_OPTIONS bit 3) or px4 (OFFBOARD, thrust divided by "
        "the tilt on the ground) (default auto: from the HEARTBEAT's autopilot, 3 or 12)",
    )
    _add_flight_options(fly, add_controller_options)
    fly.add_argument("--cpu", type=_cpu, default=None, metavar="N",
                     help="pin the ground station to CPU N (with or without --realtime)")

    demo = sub.add_parser("demo", help="start SITL, link and GCS as three processes, fly, compare with offline")
    _add_flight_options(demo, add_controller_options)
    demo.add_argument(
        "--uplink-delay",
        type=nonnegative_float,
        default=None,
        help="the link's true uplink delay [s] (default = --tau; alias --actual-tau)",
    )
    demo.add_argument("--actual-tau", type=nonnegative_float, default=None, dest="uplink_delay", help=argparse.SUPPRESS)
    demo.add_argument(
        "--downlink-delay", type=nonnegative_float, default=0.0, help="link downlink delay [s] (default 0)"
    )
    demo.add_argument("--jitter", type=nonnegative_float, default=0.0, help="link jitter +-S, both directions [s]")
    demo.add_argument("--loss", type=probability, default=0.0, help="link loss probability, both directions")
    demo.add_argument("--duplicate", type=probability, default=0.0, help="link duplication probability")
    demo.add_argument("--mass-error", type=float, default=None,
                      help="the SITL's true mass = nominal x (1 + F) (default 0, or the --attitude-response preset's "
                      "airframe: ardupilot -0.054, px4 -0.008)")
    demo.add_argument("--noise-pos", type=nonnegative_float, default=0.0, help="SITL position noise std [m]")
    from gcs.cli.options import add_measurement_options

    add_measurement_options(demo)
    demo.add_argument("--seed", type=int, default=0, help="seed of the link's and the SITL's randomness")
    from gcs.cli.options import add_onboard_reference_options

    add_onboard_reference_options(demo)  # the SITL's eq. (3) references (docs/noise.md)
    demo.add_argument(
        "--attitude-response",
        choices=("paper", "ardupilot", "ardupilot-first-order", "px4", "px4-first-order", "px4-cascade"),
        default="paper",
        help="the SITL's attitude response ahead of eq. (3): paper (none), ardupilot (fitted square-root "
        "shaping, docs/identification.md), ardupilot-first-order (first-order 0.15 s), px4 (fitted on PX4), "
        "px4-first-order (first-order 1/6.5 s), px4-cascade (P around a delayed rate loop, fitted on PX4's own "
        "SITL, B8) (default paper)",
    )
    demo.add_argument("--plant-drag", type=nonnegative_float, default=None, metavar="C",
                      help="the SITL airframe's linear air drag c [1/s] (beyond eq. 1; default: the "
                      "--attitude-response preset's airframe, ardupilot 0.255, px4 0.957, otherwise 0)")
    demo.add_argument(
        "--autopilot",
        choices=("ardupilot", "px4"),
        default="ardupilot",
        help="flavour of the SITL and profile of the ground station (default ardupilot)",
    )
    demo.add_argument("--no-offline", action="store_true", help="skip the offline side-by-side")
    demo.add_argument(
        "--vehicles",
        type=_vehicle_count,
        default=1,
        help="fly N vehicles: one sitl_vehicle process with N vehicles (sysids 1..N, SPACING m apart east), "
        "one link process with N links, one ground station flying all of them (default 1)",
    )
    demo.add_argument(
        "--link-spin-ms",
        type=nonnegative_float,
        default=None,
        help="the links' --spin-ms (busy-wait before each release; default the link's 0.6 ms, 0 = sleep only)",
    )
    demo.add_argument(
        "--spacing", type=nonnegative_float, default=3.0, help="east spacing of the vehicles [m] (default 3)"
    )
    demo.add_argument(
        "--sitl-param",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="a sitl_vehicle parameter at start (repeatable), e.g. ANGLE_MAX=8000",
    )
    from gcs.cli.options import add_ardupilot_sitl_options, add_px4_sitl_options

    add_ardupilot_sitl_options(demo)
    add_px4_sitl_options(demo)


def _cpu(text: str) -> int:
    """argparse type of ``--cpu``: a CPU this process may run on."""
    import link.rtmode as rtmode

    try:
        return rtmode.parse_cpu(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc).removeprefix("--cpu ")) from None


def _add_flight_options(p: argparse.ArgumentParser, add_controller_options: Callable) -> None:
    add_controller_options(p, flight=True)
    p.add_argument(
        "--realtime",
        action="store_true",
        help="real-time mode (gcs demo: of all three processes): SCHED_FIFO (link 48, sitl_vehicle 46, gcs 44), "
        "memory locked, RLIMIT_RTTIME watchdog; where not permitted one warning line and the normal scheduler "
        "(summary.json: realtime)",
    )
    p.add_argument("--rate", type=positive_float, default=100.0, help="ground loop rate [Hz] (default 100)")
    p.add_argument("--stream-rate", type=positive_float, default=100.0, help="telemetry rate to request [Hz]")
    p.add_argument(
        "--min-stream-rate",
        type=positive_float,
        default=None,
        metavar="HZ",
        help="in flight, ATTITUDE or LOCAL_POSITION_NED slower than HZ over a second makes the ground station "
        "re-assert its SET_MESSAGE_INTERVAL, and still slower --stream-rate-grace later end the mission and land "
        "(a router such as MAVProxy overrides the rates) (default half --stream-rate)",
    )
    p.add_argument(
        "--stream-rate-grace",
        type=positive_float,
        default=3.0,
        metavar="S",
        help="how long the telemetry may stay below --min-stream-rate after re-asserting (default 3 s)",
    )
    p.add_argument(
        "--hover-thrust",
        type=positive_float,
        default=None,
        help="normalised hover thrust (default: the autopilot's MOT_THST_HOVER, PX4: MPC_THR_HOVER)",
    )
    p.add_argument(
        "--no-set-thrust-option",
        action="store_true",
        help="refuse to fly instead of setting GUID_OPTIONS bit 3 when it is missing",
    )
    p.add_argument("--connect-timeout", type=positive_float, default=15.0, help="wait for HEARTBEAT [s] (default 15)")
    p.add_argument(
        "--identify-attitude-lag",
        action="store_true",
        help="beyond the paper: fit the autopilot's attitude lag in flight (5-12 s) and predict it from then on",
    )
    p.add_argument(
        "--measure-delay",
        action="store_true",
        help="beyond the paper: horizon = measured TIMESYNC round trip (uplink + downlink)",
    )
    p.add_argument("--quiet", action="store_true", help="no live progress")
    p.add_argument("--live", type=int, nargs="?", const=8765, default=None, metavar="PORT",
                   help="serve a read-only live page of the flight on http://127.0.0.1:PORT/ (default port 8765; "
                   "0 = any free port, printed)")
    p.add_argument(
        "--laps",
        type=positive_int,
        default=None,
        help="lemniscate laps of 40 s (mission 5 .. 5 + 40 N s, then landing; default 1 = the paper's 50 s "
        "mission; sets --duration to 10 + 40 N unless given)",
    )
    p.add_argument(
        "--on-attach",
        choices=("hold", "resume"),
        default="hold",
        help="when the vehicle is already armed in the attitude mode and airborne (a restarted ground "
        "station): hold its position for --duration, or resume the lemniscate (--laps) from where it is; "
        "neither re-arms nor takes off (default hold)",
    )
    p.add_argument(
        "--telemetry-timeout",
        type=positive_float,
        default=1.5,
        help="no position telemetry for this long ends the mission: setpoints stop and the ground station "
        "waits for the vehicle (--link-loss-wait) (default 1.5 s)",
    )
    p.add_argument(
        "--link-loss-wait",
        type=nonnegative_float,
        default=120.0,
        metavar="S",
        help="after the telemetry is lost, stay this long keeping the link alive (HEARTBEAT and, with "
        "--on-link-loss land, a LAND request every second) for the vehicle to answer (default 120 s)",
    )
    p.add_argument(
        "--on-link-loss",
        choices=("land", "hold", "resume"),
        default="land",
        help="when the vehicle answers again after a link loss: land it and wait until it is disarmed on the "
        "ground, or (still armed in the attitude mode and airborne) re-attach and hold its position or resume "
        "the lemniscate (default land)",
    )
    p.add_argument(
        "--on-failure",
        choices=("land", "continue"),
        default="land",
        help="when the flight meets the failure criterion in flight (position error or tilt over its limit for "
        "too long, the --fail-* options): end the mission and hand the vehicle to its LAND mode, or fly the "
        "mission on and only report it (default land)",
    )
    p.add_argument(
        "--landing-timeout",
        type=positive_float,
        default=90.0,
        metavar="S",
        help="after a link loss, how long the landing may take before the ground station stops watching "
        "(exit 4) (default 90 s)",
    )
    p.add_argument(
        "--no-set-failsafe",
        action="store_true",
        help="refuse to fly instead of setting the autopilot's own link-loss failsafe to land when it would not "
        "(ArduPilot FS_GCS_ENABLE; PX4 NAV_DLL_ACT, COM_OBL_RC_ACT)",
    )
    p.add_argument(
        "--restore-failsafe",
        action="store_true",
        help="after landing, put back the failsafe parameters this ground station changed",
    )
    p.add_argument(
        "--signing-key-file",
        metavar="FILE",
        default=None,
        help="MAVLink 2 signing: FILE holds the key as 64 hex digits or a passphrase (SHA-256, as MAVProxy); "
        "the MAVLINK_SIGNING_KEY environment variable is the alternative",
    )


def positive_int(text: str) -> int:
    """argparse type: an integer >= 1."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {text}")
    return value


def flight_config(args: argparse.Namespace):  # noqa: ANN201
    """FlightConfig from the parsed options."""
    from dataclasses import replace

    from gcs.cli.options import controller_config, failure_criterion, wants_robust
    from gcs.control.trajectory import LemniscateMission
    from gcs.flight.mission import FlightConfig
    from gcs.protocol.signing import key_file_warning, load_key

    toml = load_toml(args.config)
    controller = controller_config(args, toml)
    if controller.yaw_mode == "paper":
        controller = replace(controller, yaw_mode="desired")  # nu_psi cannot travel on the wire
    duration = args.duration if args.duration is not None else toml.get("simulation", {}).get("duration", 50.0)
    laps = args.laps or 1
    mission = LemniscateMission()
    if args.laps is not None:
        mission = replace(mission, end_s=mission.start_s + 40.0 * laps)
        if args.duration is None:
            duration = mission.duration_s
    signing_key, _ = load_key(args.signing_key_file)
    warning = key_file_warning(args.signing_key_file)
    if warning:
        print(f"gcs: warning: {warning}", file=sys.stderr)
    return FlightConfig(
        mission=mission,
        laps=laps,
        on_attach=args.on_attach,
        telemetry_timeout_s=args.telemetry_timeout,
        link_loss_wait_s=args.link_loss_wait,
        on_link_loss=args.on_link_loss,
        on_failure=args.on_failure,
        landing_timeout_s=args.landing_timeout,
        set_failsafe=not args.no_set_failsafe,
        restore_failsafe=args.restore_failsafe,
        signing_key=signing_key,
        connect=(getattr(args, "connect", None) or [DEFAULT_CONNECT])[0],
        autopilot=getattr(args, "autopilot", "auto"),
        controller=controller,
        duration_s=float(duration),
        rate_hz=args.rate,
        stream_rate_hz=args.stream_rate,
        min_stream_rate_hz=args.min_stream_rate,
        stream_rate_grace_s=args.stream_rate_grace,
        hover_thrust=args.hover_thrust,
        set_thrust_option=not args.no_set_thrust_option,
        measure_delay=args.measure_delay or wants_robust(args, toml),
        robust=wants_robust(args, toml),
        identify_attitude_lag=args.identify_attitude_lag,
        connect_timeout_s=args.connect_timeout,
        out=Path(args.out or f"runs/{args.command}"),
        quiet=args.quiet,
        failure_criterion=failure_criterion(args, controller),
        live_port=args.live,
    )


def run(args: argparse.Namespace) -> int:
    """Dispatch ``fly`` or ``demo``."""
    from gcs.flight.mavlink_client import ConnectionFailed
    from gcs.flight.mission import FlightAborted, run_flight

    if args.command == "demo":
        from gcs.cli.demo import run_demo

        return run_demo(args, flight_config(args))
    config = flight_config(args)
    from gcs.flight.mavlink_client import exposure_warning

    connects = args.connect or [config.connect]
    for url in connects:
        warning = exposure_warning(url)
        if warning:
            print(f"gcs: warning: {warning}", file=sys.stderr)
    realtime = _enter_realtime(args)
    if len(connects) > 1:
        return _run_fleet(config, connects, realtime)
    try:
        summary = run_flight(config)
    except (FlightAborted, ConnectionFailed) as exc:
        print(f"gcs: error: {exc}", file=sys.stderr)
        return 1
    _record_realtime(summary, config.out, realtime)
    refused = {k.removeprefix("rejected_"): v for k, v in summary.get("rejected", {}).items() if v}
    if refused:  # every datagram or message the ground station refused, by reason
        print("gcs: refused " + ", ".join(f"{k}={v}" for k, v in sorted(refused.items())), file=sys.stderr)
    ok = summary.get("bounded", False)
    link_loss = summary.get("link_loss")
    if link_loss is not None:  # the flight ended in a link loss: say how it ended for the vehicle
        print(f"gcs: link loss: {link_loss['message']}", file=sys.stderr)
    rms = summary.get("rms_position_error_m")
    rtt = summary.get("measured_rtt_s")
    rms_text = "n/a" if rms is None else f"{rms * 100:.2f} cm"
    rtt_text = "n/a" if rtt is None else f"{rtt * 1000:.1f} ms"
    state = "bounded" if ok else f"NOT bounded: {summary.get('failure')}"
    print(
        f"fly {config.controller.scheme}: tau={config.controller.tau:g} s, RMS position error {rms_text}, "
        f"max tilt {summary.get('max_tilt_deg') or 0:.1f} deg, rate {summary['achieved_rate_hz']:.1f} Hz, "
        f"late ticks {summary['late_ticks']}, rtt {rtt_text}, {state} -> {config.out}/"
    )
    return exit_code(summary)


#: ``gcs fly``'s exit codes (README, docs/link-loss.md).
EXIT_OK, EXIT_REFUSED, EXIT_USAGE, EXIT_FAILED, EXIT_VEHICLE_NOT_SECURED = 0, 1, 2, 3, 4


def exit_code(summary: dict) -> int:
    """0 flown and bounded (after a re-attach: the re-attached flight, landed); 3 the mission failed and the vehicle
    is known to be down; 4 after a link loss the vehicle was last seen airborne or never answered
    (docs/link-loss.md)."""
    chain = summary.get("after_link_loss") or []
    last = chain[-1] if chain else summary
    link_loss = last.get("link_loss")
    if link_loss is not None and link_loss.get("ended") in ("gone", "airborne"):
        return EXIT_VEHICLE_NOT_SECURED
    if chain:
        return EXIT_OK if last.get("bounded") and last.get("ended", "").startswith(("landed", "LAND mode")) \
            else EXIT_FAILED
    return EXIT_OK if summary.get("bounded", False) else EXIT_FAILED


def _enter_realtime(args: argparse.Namespace):  # noqa: ANN202 - rtmode.RealtimeStatus
    """``--realtime`` / ``--cpu``: enter the mode (:mod:`link.rtmode`) for the whole flight (its threads inherit it)."""
    import link.rtmode as rtmode

    def warn(line: str) -> None:
        print(f"gcs: {line}", file=sys.stderr, flush=True)

    status = rtmode.enter(rtmode.PRIORITY["gcs"], requested=args.realtime, cpu=args.cpu, warn=warn)
    if status.active and not args.quiet:
        warn(status.describe())
    return status


def _record_realtime(summary: dict, out: Path, realtime) -> None:  # noqa: ANN001 - rtmode.RealtimeStatus
    """Add ``realtime`` (what was asked for, what was in force) to summary.json, written by the flight."""
    from gcs.report.results import write_json

    summary["realtime"] = realtime.to_dict()
    path = Path(out) / "summary.json"
    if path.exists():
        write_json(path, summary)


def _run_fleet(config, connects: list[str], realtime) -> int:  # noqa: ANN001 - FlightConfig, RealtimeStatus
    """``gcs fly --connect A --connect B ...``: every vehicle from this one process."""
    from gcs.flight.fleet import fleet_configs, fleet_line, run_fleet
    from gcs.flight.mavlink_client import ConnectionFailed
    from gcs.flight.mission import FlightAborted

    if len(set(connects)) < len(connects):
        print("gcs: error: the same --connect given twice", file=sys.stderr)
        return 2
    try:
        summary = run_fleet(fleet_configs(config, connects, config.out), config.out)
    except (FlightAborted, ConnectionFailed) as exc:
        print(f"gcs: error: {exc}", file=sys.stderr)
        return 1
    _record_realtime(summary, config.out, realtime)
    print(fleet_line(summary, config.out))
    return 0 if summary["all_bounded"] else 3
