"""Command line of the simulated vehicle (``python -m sitl_vehicle`` / ``sitl_vehicle``).

Precedence, lowest first: built-in defaults, ``--config`` file, command-line
options, ``--param NAME=VALUE`` (applied last, in order).  Every airframe and
onboard-loop setting is a parameter (``SIM_*``) that can also be changed at
run time with PARAM_SET.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any, NoReturn

from sitl_vehicle.params import REFERENCE_MODES
from sitl_vehicle.paramtable import GAIN_FIELDS, SPEC_BY_NAME, TORQUE_PARAMS, VEHICLE_FIELDS
from sitl_vehicle.response import AIRFRAMES, ATTITUDE_RESPONSE_MODELS

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

EXIT_USAGE = 2
PROG = "sitl_vehicle"
DEFAULT_URL = "udpin:127.0.0.1:14560"


class UsageError(Exception):
    """Invalid command line or configuration (one line, exit status 2)."""


class _Parser(argparse.ArgumentParser):
    """ArgumentParser whose errors raise :class:`UsageError` instead of exiting."""

    def error(self, message: str) -> NoReturn:
        raise UsageError(f"{message} (see --help)")


#: CLI option -> parameter name (airframe and onboard loop).
VEHICLE_OPTIONS = {
    "mass": "SIM_MASS",
    "ixx": "SIM_IXX",
    "iyy": "SIM_IYY",
    "izz": "SIM_IZZ",
    "gravity": "SIM_GRAVITY",
    "max_thrust": "SIM_THRUST_MAX",
    "drag": "SIM_DRAG",
}
GAIN_OPTIONS = {
    "kp_roll": "SIM_ATT_KP_RLL",
    "kd_roll": "SIM_ATT_KD_RLL",
    "kp_pitch": "SIM_ATT_KP_PIT",
    "kd_pitch": "SIM_ATT_KD_PIT",
    "kp_yaw": "SIM_ATT_KP_YAW",
    "kd_yaw": "SIM_ATT_KD_YAW",
    "derivative_gap": "SIM_ATT_DGAP",
    "reference_omega": "SIM_ATT_REF_W",
}
#: Top-level keys a --config file may hold (besides the [vehicle], [onboard], [params] tables).
CONFIG_KEYS = ("mavlink", "autopilot", "sysid", "stream_rate_hz", "mass_error", "noise_pos",
               "noise_vel", "seed", "quiet", "status_interval", "attitude_response", "vehicles", "spacing",
               "measurement_model")
#: Most vehicles one process flies (--vehicles).
MAX_VEHICLES = 64
#: Largest --spacing [m] (the fleet's east extent stays a local flat-Earth frame).
MAX_SPACING_M = 1000.0


def _param_list() -> str:
    from sitl_vehicle.paramtable import PX4_SPECS

    own = [s.name for s in PX4_SPECS if s.name not in SPEC_BY_NAME]
    return ", ".join(SPEC_BY_NAME) + "; with --autopilot px4 instead of the ArduPilot names: " + ", ".join(own)


def build_parser() -> argparse.ArgumentParser:
    """Return the argument parser."""
    p = _Parser(
        prog=PROG,
        description="Simulated quadrotor speaking MAVLink 2 like ArduCopter (GUIDED_NOGPS, "
        "SET_ATTITUDE_TARGET) or like PX4 (--autopilot px4: OFFBOARD), full model eq. (1) at 1 kHz "
        "in real time.",
        epilog=f"Parameters (--param / PARAM_SET): {_param_list()}. "
        "Config file (TOML): top-level keys " + ", ".join(CONFIG_KEYS)
        + "; tables [vehicle] (VehicleParams fields), [onboard] (OnboardGains fields), "
        "[params] (NAME = value).",
    )
    p.add_argument("--mavlink", default=None, metavar="URL",
                   help=f"endpoint, udpin:HOST:PORT, udpout:HOST:PORT or tcpin:HOST:PORT (listen for one "
                   f"TCP client, like ArduPilot's SITL on 5760) (default {DEFAULT_URL})")
    p.add_argument("--autopilot", default=None, choices=["ardupilot", "px4"],
                   help="autopilot flavour on the wire: HEARTBEAT, modes, arming, thrust meaning, "
                   "failsafes, parameter names (default ardupilot)")
    p.add_argument("--sysid", type=int, default=None, help="MAVLink system id 1..255 (default 1)")
    p.add_argument("--stream-rate-hz", type=float, default=None, metavar="HZ",
                   help="rate of ATTITUDE, ATTITUDE_QUATERNION, LOCAL_POSITION_NED "
                   "(default 100; 0 = off); ATTITUDE_TARGET min(50, HZ), SYS_STATUS 2, HEARTBEAT 1")
    p.add_argument("--mass-error", type=float, default=None, metavar="F",
                   help="true mass = nominal * (1 + F); the vehicle believes the nominal "
                   "(SIM_MASS_ERR, default 0)")
    p.add_argument("--noise-pos", type=float, default=None, metavar="M",
                   help="std dev of Gaussian noise on reported position [m] (SIM_NOISE_POS)")
    p.add_argument("--noise-vel", type=float, default=None, metavar="M",
                   help="std dev of Gaussian noise on reported velocity [m/s] (SIM_NOISE_VEL)")
    p.add_argument("--seed", type=int, default=None, help="telemetry noise seed (default 0)")
    p.add_argument("--vehicles", type=int, default=None, metavar="N",
                   help=f"fly N vehicles (1..{MAX_VEHICLES}) in this process on one 1 kHz loop; vehicle i "
                   "(from 0) listens on the --mavlink port + i (udpin only when N > 1), has system id "
                   "--sysid + i and noise seed --seed + i, and starts on the ground at north 0, east "
                   "i * --spacing in one shared local frame (default 1)")
    p.add_argument("--spacing", type=float, default=None, metavar="M",
                   help=f"east distance between neighbouring vehicles of --vehicles [m] (0..{MAX_SPACING_M:g}, "
                   "default 3)")
    p.add_argument("--attitude-response", default=None, choices=sorted(ATTITUDE_RESPONSE_MODELS),
                   help="attitude response ahead of eq. (3): paper (none), ardupilot (ArduCopter's "
                   "square-root input shaping and attitude loop, fitted on a recorded flight: sets "
                   "ATC_INPUT_TC, ATC_ACCEL_R_MAX/P_MAX, ATC_ANG_RLL_P/PIT_P, SIM_ATT_RATE_TC), px4 "
                   "(first-order, T = 1/MC_ROLL_P = 0.154 s: SIM_ATT_TC) (default paper)")
    p.add_argument("--measurement-model", default=None, choices=("truth", "gps"),
                   help="what LOCAL_POSITION_NED and ATTITUDE report: truth (the true state, plus --noise-pos/"
                   "--noise-vel) or gps (a SIM_GPS1_HZ GPS with SIM_GPS1_LAG_MS lag fused with the 1 kHz IMU by "
                   "an EKF-like estimator: SIM_GPS1_ENABLE 1; its parameters by --param, docs/measurement-model.md) "
                   "(default truth)")
    p.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                   help="set a parameter at start (repeatable, applied last)")
    p.add_argument("--config", default=None, metavar="FILE.toml", help="configuration file")
    p.add_argument("--quiet", action="store_true", default=None,
                   help="no periodic or exit summaries (the startup line is still printed)")
    p.add_argument("--status-interval", type=float, default=None, metavar="S",
                   help="seconds between status lines on stderr (default 10, 0 = off)")
    p.add_argument("--signing-key-file", default=None, metavar="FILE",
                   help="MAVLink 2 signing: FILE holds the key as 64 hex digits or a passphrase "
                   "(SHA-256, as MAVProxy); the MAVLINK_SIGNING_KEY environment variable is the "
                   "alternative.  Unsigned and badly signed commands and setpoints are then refused "
                   "(HEARTBEAT and RADIO_STATUS may be unsigned), and so are replays")
    p.add_argument("--realtime", action="store_true",
                   help="real-time mode: SCHED_FIFO priority 46, memory locked, RLIMIT_RTTIME watchdog (where not "
                   "permitted: one warning line, normal scheduler); the exit summary says what was in force")
    p.add_argument("--cpu", default=None, metavar="N", help="pin the process to CPU N (with or without --realtime)")
    v = p.add_argument_group("airframe (nominal; also SIM_* parameters)")
    v.add_argument("--mass", type=float, default=None, metavar="KG", help="mass (SIM_MASS, 1.0)")
    for axis, default in (("ixx", 0.0082), ("iyy", 0.0082), ("izz", 0.0164)):
        v.add_argument(f"--{axis}", type=float, default=None, metavar="KGM2",
                       help=f"inertia (SIM_{axis.upper()}, {default})")
    v.add_argument("--gravity", type=float, default=None, metavar="M_S2", help="g (SIM_GRAVITY, 9.81)")
    v.add_argument("--max-thrust", type=float, default=None, metavar="N",
                   help="largest total thrust; normalised thrust = f / this (SIM_THRUST_MAX, 19.62)")
    v.add_argument("--drag", type=float, default=None, metavar="PER_S",
                   help="linear air drag c [1/s], acceleration -c v (SIM_DRAG; default 0, or the "
                   "--attitude-response preset's airframe: ardupilot 0.255, px4 0.957)")
    v.add_argument("--max-torque", default=None, metavar="X,Y,Z",
                   help="torque limits [N m] (SIM_TRQ_MAX_X/Y/Z, 2,2,0.5)")
    g = p.add_argument_group("onboard attitude loop, eq. (3) (also SIM_ATT_* parameters)")
    for opt, name in GAIN_OPTIONS.items():
        spec = SPEC_BY_NAME[name]
        g.add_argument(f"--{opt.replace('_', '-')}", type=float, default=None, metavar="V",
                       help=f"{spec.doc} ({name}, {spec.default:g})")
    g.add_argument("--onboard-reference", default=None, choices=REFERENCE_MODES,
                   help="how eq. (3) gets theta_d' and theta_d'': filter (a critically damped command filter of "
                   "the received target, its rate feed-forward as the filter's rate input, natural frequency "
                   "--reference-omega), filter-angle (the filter on the angles alone) or difference (the paper's "
                   "differencing of the received rates) (SIM_ATT_REF, default filter; docs/noise.md)")
    return p


@dataclass(frozen=True)
class Settings:
    """Everything :func:`main` needs, after merging defaults, config file and CLI."""

    mavlink: str = DEFAULT_URL
    autopilot: str = "ardupilot"
    sysid: int = 1
    stream_rate_hz: float = 100.0
    seed: int = 0
    quiet: bool = False
    status_interval: float = 10.0
    params: tuple[tuple[str, float], ...] = ()
    signing_key_file: str | None = None
    vehicles: int = 1
    spacing_m: float = 3.0
    realtime: bool = False
    cpu: int | None = None


def _parse_assignment(text: str) -> tuple[str, float]:
    name, sep, value = text.partition("=")
    name = name.strip()
    if not sep or not name:
        raise UsageError(f"--param wants NAME=VALUE, got {text!r}")
    try:
        return name, float(value)
    except ValueError:
        raise UsageError(f"--param {name}: not a number: {value.strip()!r}") from None


def _load_config(path: str) -> dict[str, Any]:
    try:
        with Path(path).open("rb") as fh:
            data = tomllib.load(fh)
    except OSError as exc:
        raise UsageError(f"cannot read --config {path}: {exc.strerror or exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise UsageError(f"--config {path}: {exc}") from None
    except UnicodeDecodeError:
        raise UsageError(f"--config {path}: not a UTF-8 text file") from None
    unknown = set(data) - set(CONFIG_KEYS) - {"vehicle", "onboard", "params"}
    if unknown:
        raise UsageError(f"--config {path}: unknown keys {sorted(unknown)}")
    return data


def _config_params(data: dict[str, Any], path: str) -> list[tuple[str, float]]:
    """Parameter assignments from a config file's tables."""
    from sitl_vehicle.params import OnboardGains, VehicleParams

    out: list[tuple[str, float]] = []
    by_field = {f: n for n, f in VEHICLE_FIELDS.items()}
    vehicle = data.get("vehicle", {})
    known_v = {f.name for f in fields(VehicleParams)}
    for key, value in vehicle.items():
        if key not in known_v:
            raise UsageError(f"--config {path}: unknown [vehicle] key {key!r} (known: {sorted(known_v)})")
        if key == "max_torque_nm":
            if not isinstance(value, list) or len(value) != 3:
                raise UsageError(f"--config {path}: max_torque_nm must be a list of 3 numbers")
            out.extend(zip(TORQUE_PARAMS, (float(v) for v in value)))
        else:
            out.append((by_field[key], value))
    by_gain = {f: n for n, f in GAIN_FIELDS.items()}
    known_g = {f.name for f in fields(OnboardGains)}
    for key, value in data.get("onboard", {}).items():
        if key not in known_g:
            raise UsageError(f"--config {path}: unknown [onboard] key {key!r} (known: {sorted(known_g)})")
        if key == "reference":
            if value not in REFERENCE_MODES:
                raise UsageError(f"--config {path}: [onboard] reference must be one of {', '.join(REFERENCE_MODES)}, "
                                 f"got {value!r}")
            value = REFERENCE_MODES.index(value)
        out.append((by_gain[key], value))
    for key, value in data.get("params", {}).items():
        out.append((str(key), value))
    for key, name in (("mass_error", "SIM_MASS_ERR"), ("noise_pos", "SIM_NOISE_POS"),
                      ("noise_vel", "SIM_NOISE_VEL")):
        if key in data:
            out.append((name, data[key]))
    return out


def settings_from_args(argv: list[str] | None) -> Settings:
    """Parse and merge the command line and config file.

    Raises
    ------
    UsageError
        On any invalid input (the parameter values are validated too).
    """
    args = build_parser().parse_args(argv)
    data: dict[str, Any] = _load_config(args.config) if args.config else {}
    params: list[tuple[str, float]] = _config_params(data, args.config) if data else []

    def pick(name: str, default: Any) -> Any:
        value = getattr(args, name)
        if value is not None:
            return value
        return data.get(name, default)

    for opt, name in (("mass_error", "SIM_MASS_ERR"), ("noise_pos", "SIM_NOISE_POS"),
                      ("noise_vel", "SIM_NOISE_VEL")):
        if getattr(args, opt) is not None:
            params.append((name, getattr(args, opt)))
    response = args.attitude_response or data.get("attitude_response")
    if response is not None:
        if response not in ATTITUDE_RESPONSE_MODELS:
            raise UsageError(f"unknown attitude_response {response!r} (known: {sorted(ATTITUDE_RESPONSE_MODELS)})")
        from sitl_vehicle.flavour import FLAVOURS

        flavour = FLAVOURS.get(str(pick("autopilot", "ardupilot")), FLAVOURS["ardupilot"])
        try:
            params[:0] = flavour.response_params(ATTITUDE_RESPONSE_MODELS[response])
            if response in AIRFRAMES:  # the preset's airframe (an explicit --drag / --mass-error comes later and wins)
                params[:0] = [("SIM_DRAG", AIRFRAMES[response].drag_per_s),
                              ("SIM_MASS_ERR", AIRFRAMES[response].mass_error),
                              ("SIM_CLK_DRIFT", AIRFRAMES[response].clock_drift),
                              ("SIM_ARM_DELAY", AIRFRAMES[response].arming_delay_s)]
        except ValueError as exc:
            raise UsageError(f"--attitude-response {response}: {exc}") from None
    model = args.measurement_model or data.get("measurement_model")
    if model is not None:
        if model not in ("truth", "gps"):
            raise UsageError(f"unknown measurement_model {model!r} (known: truth, gps)")
        params.append(("SIM_GPS1_ENABLE", 1.0 if model == "gps" else 0.0))
    for opt, name in {**VEHICLE_OPTIONS, **GAIN_OPTIONS}.items():
        if getattr(args, opt) is not None:
            params.append((name, getattr(args, opt)))
    if args.onboard_reference is not None:
        params.append(("SIM_ATT_REF", REFERENCE_MODES.index(args.onboard_reference)))
    if args.max_torque is not None:
        try:
            torques = [float(v) for v in args.max_torque.split(",")]
        except ValueError:
            raise UsageError(f"--max-torque wants X,Y,Z numbers, got {args.max_torque!r}") from None
        if len(torques) != 3:
            raise UsageError(f"--max-torque wants three numbers X,Y,Z, got {args.max_torque!r}")
        params.extend(zip(TORQUE_PARAMS, torques))
    params.extend(_parse_assignment(a) for a in args.param)
    cpu = None
    if args.cpu is not None:
        import link.rtmode as rtmode

        try:
            cpu = rtmode.parse_cpu(args.cpu)
        except ValueError as exc:
            raise UsageError(str(exc)) from None

    settings = Settings(
        mavlink=str(pick("mavlink", DEFAULT_URL)),
        autopilot=str(pick("autopilot", "ardupilot")),
        sysid=pick("sysid", 1),
        stream_rate_hz=pick("stream_rate_hz", 100.0),
        seed=pick("seed", 0),
        quiet=bool(pick("quiet", False)),
        status_interval=pick("status_interval", 10.0),
        params=tuple(params),
        signing_key_file=args.signing_key_file,
        vehicles=pick("vehicles", 1),
        spacing_m=pick("spacing", 3.0),
        realtime=args.realtime,
        cpu=cpu,
    )
    _validate(settings)
    return settings


def _validate(s: Settings) -> None:
    from gcs.protocol.endpoint import split_url
    from sitl_vehicle.flavour import FLAVOURS
    from sitl_vehicle.paramtable import ParamError

    if s.autopilot not in FLAVOURS:
        raise UsageError(f"--autopilot {s.autopilot!r} not supported (choose from {sorted(FLAVOURS)})")
    if not isinstance(s.sysid, int) or not 1 <= s.sysid <= 255:
        raise UsageError(f"--sysid must be 1..255, got {s.sysid!r}")
    if not isinstance(s.seed, int):
        raise UsageError(f"--seed must be an integer, got {s.seed!r}")
    rate = s.stream_rate_hz
    if not isinstance(rate, (int, float)) or not 0 <= rate <= 1000:
        raise UsageError(f"--stream-rate-hz must be in [0, 1000], got {rate!r}")
    interval = s.status_interval
    if not isinstance(interval, (int, float)) or not 0 <= interval < 1e6:
        raise UsageError(f"--status-interval must be >= 0, got {interval!r}")
    try:
        split_url(s.mavlink)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    _validate_fleet(s)
    table = FLAVOURS[s.autopilot].new_param_table()
    try:
        table.set_many(s.params)
    except ParamError as exc:
        raise UsageError(f"parameter: {exc}") from None


def _validate_fleet(s: Settings) -> None:
    """Check --vehicles and --spacing against the endpoint and the system id (``s.mavlink`` is valid)."""
    from gcs.protocol.endpoint import split_url

    n = s.vehicles
    if isinstance(n, bool) or not isinstance(n, int) or not 1 <= n <= MAX_VEHICLES:
        raise UsageError(f"--vehicles must be 1..{MAX_VEHICLES}, got {n!r}")
    spacing = s.spacing_m
    if isinstance(spacing, bool) or not isinstance(spacing, (int, float)) or not 0.0 <= spacing <= MAX_SPACING_M:
        raise UsageError(f"--spacing must be a finite number of metres in [0, {MAX_SPACING_M:g}], got {spacing!r}")
    if n == 1:
        return
    if s.sysid + n - 1 > 255:
        raise UsageError(f"--vehicles {n} with --sysid {s.sysid} needs system ids up to {s.sysid + n - 1} (max 255)")
    scheme, _, port = split_url(s.mavlink)
    if scheme != "udpin":
        raise UsageError(f"--vehicles {n} needs a udpin:HOST:PORT --mavlink endpoint, got {s.mavlink!r}")
    if port + n - 1 > 65535:
        raise UsageError(f"--vehicles {n} from port {port} needs ports up to {port + n - 1} (max 65535)")


def vehicle_urls(settings: Settings) -> list[str]:
    """The endpoint of each vehicle: the --mavlink URL itself for one, else its port + i."""
    from gcs.protocol.endpoint import split_url

    if settings.vehicles == 1:
        return [settings.mavlink]
    scheme, host, port = split_url(settings.mavlink)
    return [f"{scheme}:{host}:{port + i}" for i in range(settings.vehicles)]


def _startup_line(settings: Settings) -> str:
    """The one line printed when the vehicles are up (the single-vehicle form is unchanged)."""
    n = settings.vehicles
    if n == 1:
        return f"{PROG}: {settings.autopilot} sysid {settings.sysid} on {settings.mavlink}"
    urls = vehicle_urls(settings)
    last_port = urls[-1].rsplit(":", 1)[1]
    return (f"{PROG}: {settings.autopilot} sysid {settings.sysid}..{settings.sysid + n - 1} on "
            f"{urls[0]}..{last_port} ({n} vehicles, {settings.spacing_m:g} m apart east)")


def _close_all(conns: list[Any]) -> None:
    for conn in conns:
        try:
            conn.close()
        except OSError:
            pass


def _open_all(settings: Settings) -> list[Any]:
    """Open every vehicle's endpoint; on failure close the ones already open and re-raise StartupError."""
    from sitl_vehicle.server import open_connection

    conns: list[Any] = []
    try:
        for i, url in enumerate(vehicle_urls(settings)):
            conns.append(open_connection(url, settings.sysid + i))
    except BaseException:
        _close_all(conns)
        raise
    return conns


def _build_servers(settings: Settings, conns: list[Any], signing_key: bytes | None) -> list[Any]:
    """One Autopilot and SitlServer per open endpoint; vehicle i at east i * spacing, all booting together."""
    import time

    from sitl_vehicle.autopilot import Autopilot
    from sitl_vehicle.flavour import FLAVOURS
    from sitl_vehicle.server import ServerConfig, SitlServer

    flavour = FLAVOURS[settings.autopilot]
    fleet = len(conns) > 1
    autopilots = []
    for i in range(len(conns)):
        table = flavour.new_param_table()
        table.set_many(settings.params)
        autopilot = Autopilot(flavour, table)
        autopilot.place(0.0, i * float(settings.spacing_m))
        autopilots.append(autopilot)
    origin = time.monotonic()  # one boot instant: every vehicle's steps fall due together
    servers = []
    for i, (url, conn, autopilot) in enumerate(zip(vehicle_urls(settings), conns, autopilots)):
        sysid = settings.sysid + i
        config = ServerConfig(url=url, sysid=sysid,
                              stream_rate_hz=float(settings.stream_rate_hz), seed=settings.seed + i,
                              status_interval_s=float(settings.status_interval), quiet=settings.quiet,
                              signing_key=signing_key, label=f"{PROG}[{sysid}]" if fleet else PROG)
        servers.append(SitlServer(config, autopilot, conn, origin=origin))
    return servers


def main(argv: list[str] | None = None) -> int:
    """Run the simulated vehicle until SIGINT/SIGTERM.

    Returns
    -------
    int
        0 after a clean stop, 2 on invalid input or when the endpoint cannot
        be opened (port in use).
    """
    from sitl_vehicle.signing import SigningKeyError, key_file_warning, load_key

    try:
        settings = settings_from_args(argv)
        signing_key, key_source = load_key(settings.signing_key_file)
    except (UsageError, SigningKeyError) as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr, flush=True)
        return EXIT_USAGE

    # clean stop on SIGINT/SIGTERM from here on, even during start-up
    holder: dict[str, Any] = {"stop": False, "runner": None}

    def _stop(signum: int, frame: Any) -> None:
        holder["stop"] = True
        if holder["runner"] is not None:
            holder["runner"].stop_requested = True

    signal.signal(signal.SIGINT, _stop)
    signal.signal(signal.SIGTERM, _stop)

    from gcs.protocol.endpoint import is_loopback, split_url
    from sitl_vehicle.fleet import SitlFleet
    from sitl_vehicle.server import StartupError

    _, host, _ = split_url(settings.mavlink)
    if not is_loopback(host):
        print(f"{PROG}: warning: {settings.mavlink} is not a loopback address; the simulated "
              "vehicle will accept commands from the network", file=sys.stderr, flush=True)
    try:
        conns = _open_all(settings)
    except StartupError as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr, flush=True)
        return EXIT_USAGE

    warning = key_file_warning(settings.signing_key_file)
    if warning:
        print(f"{PROG}: warning: {warning}", file=sys.stderr, flush=True)
    if signing_key is not None:
        print(f"{PROG}: MAVLink 2 signing on (key from {key_source}); unsigned commands and setpoints "
              "are refused", file=sys.stderr, flush=True)
    realtime = _enter_realtime(settings)  # before the boot instant: locking the memory takes a while
    from sitl_vehicle.realtime import freeze_heap

    freeze_heap()  # the full collection before the boot instant too (the loop's own freeze_heap is then short)
    try:
        servers = _build_servers(settings, conns, signing_key)
    except BaseException:
        _close_all(conns)
        raise
    runner = servers[0] if len(servers) == 1 else SitlFleet(servers)  # one vehicle: its own loop, as ever
    holder["runner"] = runner
    runner.stop_requested = holder["stop"]
    print(_startup_line(settings), file=sys.stderr, flush=True)
    if realtime is not None and realtime.active and not settings.quiet:
        print(f"{PROG}: {realtime.describe()}", file=sys.stderr, flush=True)
    try:
        runner.run()
    finally:
        _close_all(conns)
    if not settings.quiet:
        for server in servers:
            print(server.summary(), file=sys.stderr, flush=True)
        if realtime is not None:
            print(f"{PROG}: exit: realtime {json.dumps(realtime.to_dict())}", file=sys.stderr, flush=True)
    return 0


def _enter_realtime(settings: Settings) -> Any:
    """``--realtime`` / ``--cpu``: enter the mode (:mod:`link.rtmode`) before the loop; None if neither is given."""
    if not settings.realtime and settings.cpu is None:
        return None
    import link.rtmode as rtmode

    def warn(line: str) -> None:
        print(f"{PROG}: {line}", file=sys.stderr, flush=True)

    return rtmode.enter(rtmode.PRIORITY["sitl_vehicle"], requested=settings.realtime, cpu=settings.cpu, warn=warn)
