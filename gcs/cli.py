"""Command line of the ground station: ``python -m gcs {simulate,sweep,compare,fly,demo}``.

Every configuration problem ends in one line on stderr and exit code 2,
never a traceback.
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Sequence
from pathlib import Path

from gcs.backstepping import BacksteppingGains
from gcs.config import (
    ConfigError,
    dataclass_overrides,
    finite_float,
    load_toml,
    nonnegative_float,
    pick,
    positive_float,
)
from gcs.controller import SCHEMES, YAW_MODES, ControllerConfig, SafetyLimits
from gcs.stability import UnstablePredictorGains

EXIT_CONFIG = 2


class Progress:
    """A one-line progress display on stderr (quiet when not a terminal, except at the end)."""

    def __init__(self, label: str, enabled: bool = True) -> None:
        self.label = label
        self.enabled = enabled
        self.tty = sys.stderr.isatty()
        self._last = -1

    def __call__(self, fraction: float) -> None:
        if not self.enabled:
            return
        pct = int(fraction * 100)
        if pct == self._last:
            return
        self._last = pct
        if self.tty:
            bar = "#" * (pct // 4)
            sys.stderr.write(f"\r{self.label} [{bar:<25}] {pct:3d}%")
            if pct >= 100:
                sys.stderr.write("\n")
            sys.stderr.flush()
        elif pct % 25 == 0:
            sys.stderr.write(f"{self.label}: {pct}%\n")
            sys.stderr.flush()


def _gain_list(value: float | Sequence[float] | None, name: str) -> tuple[float, ...] | None:
    if value is None:
        return None
    if isinstance(value, int | float):
        return (float(value),) * 8
    values = tuple(float(v) for v in value)
    if len(values) != 8:
        raise ConfigError(f"{name} needs one value or 8 values, got {len(values)}")
    return values


def add_controller_options(p: argparse.ArgumentParser, flight: bool = False) -> None:
    """Options shared by simulate, fly and demo."""
    p.add_argument(
        "--config", metavar="FILE", help="TOML config file (tables controller, simulation, vehicle, onboard)"
    )
    p.add_argument(
        "--scheme",
        choices=SCHEMES if not flight else ("paper", "fsa", "none"),
        default=None,
        help="paper: eq. (7) predictor; fsa: open-loop prediction; none: no prediction"
        + ("" if flight else "; ideal: no delay at all")
        + " (default paper)",
    )
    p.add_argument("--tau", type=nonnegative_float, default=None, help="known input delay tau [s] (default 0.1)")
    p.add_argument("--duration", type=positive_float, default=None, help="mission length [s] (default 50)")
    p.add_argument(
        "--k",
        type=positive_float,
        default=None,
        help="every predictor gain k_i [1/s] (default e^-1/tau; Lemma 3 needs tau*k < pi/2)",
    )
    p.add_argument("--b", type=positive_float, default=None, help="every b_i of eq. (15) (default 2)")
    p.add_argument("--c", type=positive_float, default=None, help="every c_i of eq. (15) (default 5)")
    p.add_argument("--max-tilt-deg", type=positive_float, default=None, help="ground safety limit on tilt (default 35)")
    p.add_argument("--attitude-lag", type=nonnegative_float, default=None,
                   help="beyond the paper: the autopilot's first-order roll/pitch lag T [s] to predict and lead "
                   "(ArduCopter ATC_INPUT_TC: 0.15; default 0 = the paper's theta = theta_d)")
    p.add_argument("--estimate-bias", action="store_true", default=None,
                   help="beyond the paper: estimate and cancel a constant acceleration bias (mass/hover-thrust error)")
    p.add_argument("--measurement-filter", type=nonnegative_float, default=None, metavar="HZ",
                   help="beyond the paper: low-pass the predictor's measurement correction (critically damped, "
                   "cut-off HZ, e.g. 5) so that position noise is not differentiated into the commands; "
                   "stability checked like Lemma 3 (default 0 = off, the paper's predictor)")
    p.add_argument("--out", metavar="DIR", default=None, help="output directory (default runs/<command>)")


def add_vehicle_options(p: argparse.ArgumentParser) -> None:
    """Vehicle parameter and onboard-gain options (offline simulator)."""
    g = p.add_argument_group("vehicle and onboard loop (offline plant)")
    g.add_argument("--mass", type=positive_float, default=None, help="nominal mass m [kg] (default 1.0)")
    g.add_argument("--ixx", type=positive_float, default=None, help="Ixx [kg m^2] (default 0.0082)")
    g.add_argument("--iyy", type=positive_float, default=None, help="Iyy [kg m^2] (default 0.0082)")
    g.add_argument("--izz", type=positive_float, default=None, help="Izz [kg m^2] (default 0.0164)")
    g.add_argument("--max-thrust", type=positive_float, default=None, help="largest thrust [N] (default 2 m g)")
    g.add_argument("--kp-att", type=positive_float, default=None, help="k_p of eq. (3), roll and pitch (default 900)")
    g.add_argument("--kd-att", type=positive_float, default=None, help="k_d of eq. (3), roll and pitch (default 60)")
    g.add_argument("--kp-yaw", type=positive_float, default=None, help="heading loop k_p (default 400)")
    g.add_argument("--kd-yaw", type=positive_float, default=None, help="heading loop k_d (default 40)")


def controller_config(args: argparse.Namespace, toml: dict) -> ControllerConfig:
    """Build the ControllerConfig from CLI options and the config file."""
    table = dict(toml.get("controller", {}))
    tau = float(pick(args.tau, table, "tau", 0.1))
    scheme = pick(args.scheme, table, "scheme", "paper")
    k = _gain_list(pick(args.k, table, "k", None), "k")
    b = _gain_list(pick(args.b, table, "b", 2.0), "b")
    c = _gain_list(pick(args.c, table, "c", 5.0), "c")
    yaw_mode = pick(getattr(args, "yaw_mode", None), table, "yaw_mode", "paper")
    max_tilt = float(pick(args.max_tilt_deg, table, "max_tilt_deg", 35.0))
    estimate_bias = bool(pick(args.estimate_bias, table, "estimate_bias", False))
    attitude_lag = float(pick(args.attitude_lag, table, "attitude_lag", 0.0))
    measurement_filter = float(pick(getattr(args, "measurement_filter", None), table, "measurement_filter", 0.0))
    unknown = set(table) - {"tau", "scheme", "k", "b", "c", "yaw_mode", "max_tilt_deg", "estimate_bias",
                            "attitude_lag", "measurement_filter"}
    if unknown:
        raise ConfigError(f"unknown controller settings {sorted(unknown)}")
    return ControllerConfig(
        scheme=scheme,
        tau=tau,
        predictor_gains=k,
        gains=BacksteppingGains(b, c),
        yaw_mode=yaw_mode,
        limits=SafetyLimits(max_tilt_rad=math.radians(max_tilt)),
        estimate_bias=estimate_bias,
        attitude_lag_s=attitude_lag,
        measurement_filter_hz=measurement_filter,
    )


def simulation_config(args: argparse.Namespace, toml: dict):  # noqa: ANN201
    """Build the SimulationConfig (imports the offline simulator, which joins sitl_vehicle)."""
    from gcs.offline import SimulationConfig
    from sitl_vehicle.onboard import ATTITUDE_RESPONSES
    from sitl_vehicle.params import OnboardGains, VehicleParams, dataclass_from_mapping

    sim = dict(toml.get("simulation", {}))
    vehicle = dataclass_overrides(
        VehicleParams,
        toml.get("vehicle", {}),
        {"mass_kg": args.mass, "ixx": args.ixx, "iyy": args.iyy, "izz": args.izz, "max_thrust_n": args.max_thrust},
    )
    onboard = dataclass_overrides(
        OnboardGains,
        toml.get("onboard", {}),
        {
            "kp_roll": args.kp_att,
            "kp_pitch": args.kp_att,
            "kd_roll": args.kd_att,
            "kd_pitch": args.kd_att,
            "kp_yaw": args.kp_yaw,
            "kd_yaw": args.kd_yaw,
        },
    )
    if args.mass is not None and args.max_thrust is None and "max_thrust_n" not in toml.get("vehicle", {}):
        vehicle["max_thrust_n"] = 2.0 * args.mass * vehicle.get("gravity_m_s2", 9.81)
    known = {
        "duration",
        "dt",
        "control_rate_hz",
        "actual_tau",
        "uplink_delay",
        "downlink_delay",
        "mass_error",
        "noise_pos",
        "noise_vel",
        "seed",
        "jitter",
        "measure_delay",
        "attitude_response",
    }
    unknown = set(sim) - known
    if unknown:
        raise ConfigError(f"unknown simulation settings {sorted(unknown)} (known: {sorted(known)})")
    ctrl = controller_config(args, toml)
    uplink = pick(args.uplink_delay, sim, "uplink_delay", None)
    actual = pick(args.actual_tau, sim, "actual_tau", None)
    if uplink is None:
        uplink = actual
    return SimulationConfig(
        controller=ctrl,
        duration_s=float(pick(args.duration, sim, "duration", 50.0)),
        dt=float(pick(args.dt, sim, "dt", 1e-3)),
        control_rate_hz=float(pick(args.control_rate, sim, "control_rate_hz", 1000.0)),
        uplink_delay_s=None if uplink is None else float(uplink),
        downlink_delay_s=float(pick(args.downlink_delay, sim, "downlink_delay", 0.0)),
        mass_error=float(pick(args.mass_error, sim, "mass_error", 0.0)),
        noise_pos_m=float(pick(args.noise_pos, sim, "noise_pos", 0.0)),
        noise_vel_m_s=float(pick(args.noise_vel, sim, "noise_vel", 0.0)),
        seed=int(pick(args.seed, sim, "seed", 0)),
        jitter_s=float(pick(args.jitter, sim, "jitter", 0.0)),
        measure_delay=bool(pick(args.measure_delay, sim, "measure_delay", False)),
        attitude_tc_s=ATTITUDE_RESPONSES[pick(args.attitude_response, sim, "attitude_response", "paper")],
        vehicle=dataclass_from_mapping(VehicleParams, vehicle),
        onboard=dataclass_from_mapping(OnboardGains, onboard),
    )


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
    sim.add_argument("--mass-error", type=finite_float, default=None, help="true mass = nominal x (1 + F) (default 0)")
    sim.add_argument("--noise-pos", type=nonnegative_float, default=None, help="position noise std [m] (default 0)")
    sim.add_argument("--noise-vel", type=nonnegative_float, default=None, help="velocity noise std [m/s] (default 0)")
    sim.add_argument("--seed", type=int, default=None, help="noise and jitter seed (default 0)")
    sim.add_argument("--jitter", type=nonnegative_float, default=None,
                     help="uplink delay jitter, uniform +-S, FIFO kept [s] (default 0)")
    sim.add_argument("--attitude-response", choices=("paper", "ardupilot", "px4"), default=None,
                     help="the plant's attitude response ahead of eq. (3): paper (none), ardupilot (first-order "
                     "0.15 s, ATC_INPUT_TC), px4 (first-order 1/6.5 s) (default paper)")
    sim.add_argument("--measure-delay", action="store_true", default=None,
                     help="beyond the paper: horizon = measured round trip (uplink + downlink)")
    sim.add_argument("--no-figures", action="store_true", help="skip fig3-5")
    sim.add_argument("--quiet", action="store_true", help="no progress display")
    sim.add_argument(
        "--engine",
        choices=("reference", "fast"),
        default="reference",
        help="reference: the scalar Python path; fast: the compiled twin (gcs.fastsim, same results) "
        "(default reference)",
    )
    add_vehicle_options(sim)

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

    from gcs import compare  # the robustness comparison (beyond the paper)

    compare.add_parser(sub)

    from gcs import flight_cli  # the MAVLink commands (fly, demo)

    flight_cli.add_parsers(sub, add_controller_options)
    return parser


def identified_lag(series, columns, delay_s: float, window: tuple[float, float] = (5.0, 45.0)) -> dict | None:  # noqa: ANN001
    """The first-order attitude lag identified from commanded vs flown roll/pitch (or None)."""

    from gcs.identification import identify_attitude_lag

    if series.size == 0:
        return None
    col = {n: i for i, n in enumerate(columns)}
    t = series[:, col["t"]]
    m = (t >= window[0]) & (t <= window[1])
    est = identify_attitude_lag(
        t[m], series[m][:, [col["roll_cmd"], col["pitch_cmd"]]], series[m][:, [col["roll"], col["pitch"]]], delay_s
    )
    return None if est is None else est.as_dict()


def cmd_simulate(args: argparse.Namespace) -> int:
    """``gcs simulate``: one offline run, results into --out."""
    from gcs.offline import COLUMNS, config_summary

    if args.engine == "fast":
        from gcs.fastsim import simulate
    else:
        from gcs.offline import simulate
    from gcs.results import write_figures, write_json, write_series

    toml = load_toml(args.config)
    config = simulation_config(args, toml)
    out = Path(args.out or "runs/simulate")
    out.mkdir(parents=True, exist_ok=True)
    label = f"simulate {config.controller.scheme} tau={config.controller.tau:g}s"
    result = simulate(config, Progress(label, enabled=not args.quiet))
    summary = config_summary(config)
    summary.update(result.metrics.as_dict())
    summary["sim_wall_s"] = result.sim_wall_s
    summary["identified_attitude_lag"] = identified_lag(result.series, COLUMNS, config.plant_delay_s)
    summary["engine"] = args.engine
    summary["realtime_factor"] = result.series[-1, 0] / result.sim_wall_s if result.series.size else None
    summary.update(result.counters)
    write_series(out / "timeseries.csv", result.series, COLUMNS)
    figures = [] if args.no_figures else write_figures(out, result.series, COLUMNS, config.controller.horizon)
    summary["files"] = ["summary.json", "timeseries.csv", *figures]
    write_json(out / "summary.json", summary)
    m = result.metrics
    state = "bounded" if m.bounded else f"NOT bounded ({m.failure} at {m.diverged_at_s:.2f} s)"
    print(
        f"{config.controller.scheme}: tau={config.controller.tau:g} s, RMS position error "
        f"{m.rms_position_error_m * 1000:.3f} mm, max {m.max_position_error_m * 1000:.3f} mm over 5-45 s, "
        f"max tilt {m.max_tilt_deg:.1f} deg, {state}; sim {result.sim_wall_s:.2f} s wall -> {out}/"
    )
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``gcs`` console script."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        if args.command == "simulate":
            return cmd_simulate(args)
        if args.command == "sweep":
            from gcs.sweep import cmd_sweep

            return cmd_sweep(args)
        if args.command == "compare":
            from gcs.compare import cmd_compare

            return cmd_compare(args)
        from gcs import flight_cli

        return flight_cli.run(args)
    except (UnstablePredictorGains, ConfigError, ValueError) as exc:
        print(f"gcs: error: {exc}", file=sys.stderr)
        return EXIT_CONFIG
    except KeyboardInterrupt:
        print("gcs: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
