"""Options and configuration shared by ``gcs simulate``, ``fly`` and ``demo``: controller, vehicle, simulation."""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Sequence

from gcs.config import (
    ConfigError,
    dataclass_overrides,
    nonnegative_float,
    pick,
    positive_float,
)
from gcs.control.backstepping import BacksteppingGains
from gcs.control.controller import SCHEMES, ControllerConfig, SafetyLimits
from gcs.control.robust import robust_controller, vehicle_model_for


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


def _cascade(text: str) -> tuple[float, float]:
    """``P,D`` of --attitude-cascade: P > 0 [1/s], 0 <= D < 0.5 [s]."""
    parts = text.split(",")
    try:
        p_gain, delay = (float(v) for v in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected P,D (e.g. 6.5,0.094), got {text!r}") from None
    if not (p_gain > 0.0 and math.isfinite(p_gain) and 0.0 <= delay < 0.5):
        raise argparse.ArgumentTypeError(f"needs P > 0 1/s and 0 <= D < 0.5 s, got {text!r}")
    return p_gain, delay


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
    p.add_argument("--attitude-cascade", type=_cascade, default=None, metavar="P,D",
                   help="beyond the paper: the autopilot's roll/pitch as a P loop (P [1/s], PX4's MC_ROLL_P) around a "
                   "rate loop acting D [s] late; the ground sends theta_d(t - D) + theta_d'/P and predicts D further "
                   "(with --robust in place of its first-order lag; docs/robust.md; default none)")
    p.add_argument("--vehicle-latency", type=nonnegative_float, default=None, metavar="S",
                   help="beyond the paper: the vehicle's own delay from a setpoint's arrival to its effect [s], added "
                   "to the measured round trip (--measure-delay); --robust otherwise takes its autopilot model's "
                   "(ArduCopter 25 ms, PX4 31 ms; default 0)")
    p.add_argument("--estimate-bias", action="store_true", default=None,
                   help="beyond the paper: estimate and cancel a constant acceleration bias (mass/hover-thrust error)")
    p.add_argument("--measurement-filter", type=nonnegative_float, default=None, metavar="HZ",
                   help="beyond the paper: low-pass the predictor's measurement correction (critically damped, "
                   "cut-off HZ, e.g. 5) so that position noise is not differentiated into the commands; "
                   "stability checked like Lemma 3 (default 0 = off, the paper's predictor)")
    p.add_argument("--drag", type=nonnegative_float, default=None, metavar="C",
                   help="beyond the paper: the vehicle's linear air drag c [1/s] in the predictor, cancelled by the "
                   "law (ArduPilot's SITL quad about 0.25, PX4's SIH quad 1.0; `gcs identify` measures it; with "
                   "--estimate-drag the estimate's start; default 0 = eqs. (7) and (15) as published)")
    p.add_argument("--estimate-drag", action="store_true", default=None,
                   help="beyond the paper: estimate the linear drag online from the predictor's velocity error")
    p.add_argument("--velocity-offset", type=nonnegative_float, default=None, metavar="HZ",
                   help="beyond the paper: estimate the measured velocity's offset from the measured position's "
                   "rate (an observer of bandwidth HZ, e.g. 0.2) and remove it before the predictor (an EKF's "
                   "velocity need not match its position; default 0 = off)")
    p.add_argument("--velocity-map", action="store_true", default=None,
                   help="beyond the paper: with the velocity-offset observer, also estimate the scale and rotation "
                   "between the measured horizontal velocity and the measured position's rate (ArduCopter's EKF3: "
                   "1.5 %%, 1.1 deg) and map the velocity by them (with --velocity-offset or --robust; default off)")
    p.add_argument("--estimate-horizon", action="store_true", default=None,
                   help="beyond the paper: measure the horizon in flight as the delay from the sent attitude to "
                   "the vehicle's ATTITUDE (4 s fits) and steer the horizon there at 10 ms/s once three fits count; "
                   "not with --attitude-cascade (docs/paper-notes.md B9; default off)")
    p.add_argument("--robust", action="store_true", default=None,
                   help="everything a real vehicle needs (docs/robust.md): --estimate-bias --estimate-drag "
                   "--velocity-offset 0.2 --estimate-horizon --measure-delay (default off: the paper's scheme as "
                   "published)")
    add_failure_options(p)
    p.add_argument("--out", metavar="DIR", default=None, help="output directory (default runs/<command>)")


def add_failure_options(p: argparse.ArgumentParser) -> None:
    """The failure criterion's limits (docs/paper-notes.md C12); the tilt limit is ``--max-tilt-deg``."""
    g = p.add_argument_group("failure criterion", "when a flight counts as failed (bounded: false, exit 3); "
                             "the tilt limit is --max-tilt-deg (default 35)")
    g.add_argument("--fail-position-error", type=positive_float, default=0.5, metavar="M",
                   help="position error limit [m] (default 0.5)")
    g.add_argument("--fail-position-time", type=positive_float, default=1.0, metavar="S",
                   help="fail when the position error is above its limit for more than S in total within "
                   "--fail-window (default 1 s)")
    g.add_argument("--fail-tilt-time", type=positive_float, default=0.5, metavar="S",
                   help="fail when the tilt is above --max-tilt-deg for more than S in total within --fail-window "
                   "(default 0.5 s)")
    g.add_argument("--fail-window", type=positive_float, default=2.0, metavar="S",
                   help="sliding window of the two times above [s] (default 2)")
    g.add_argument("--geofence-margin", type=positive_float, default=2.0, metavar="M",
                   help="fail when the vehicle leaves the box around the mission's extent grown by M [m] "
                   "(default 2)")


def failure_criterion(args: argparse.Namespace, controller: ControllerConfig):  # noqa: ANN201
    """The FailureCriterion from the parsed options; its tilt limit is the controller's."""
    from gcs.report.metrics import FailureCriterion

    try:
        criterion = FailureCriterion(
            max_position_error_m=args.fail_position_error,
            position_error_time_s=args.fail_position_time,
            tilt_time_s=args.fail_tilt_time,
            window_s=args.fail_window,
            geofence_margin_m=args.geofence_margin,
        )
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    return criterion.with_tilt_limit(controller.limits.max_tilt_rad)


def add_vehicle_options(p: argparse.ArgumentParser) -> None:
    """Vehicle parameter and onboard-gain options (offline simulator)."""
    g = p.add_argument_group("vehicle and onboard loop (offline plant)")
    g.add_argument("--mass", type=positive_float, default=None, help="nominal mass m [kg] (default 1.0)")
    g.add_argument("--ixx", type=positive_float, default=None, help="Ixx [kg m^2] (default 0.0082)")
    g.add_argument("--iyy", type=positive_float, default=None, help="Iyy [kg m^2] (default 0.0082)")
    g.add_argument("--izz", type=positive_float, default=None, help="Izz [kg m^2] (default 0.0164)")
    g.add_argument("--max-thrust", type=positive_float, default=None, help="largest thrust [N] (default 2 m g)")
    g.add_argument("--plant-drag", type=nonnegative_float, default=None, metavar="C",
                   help="the airframe's linear air drag c [1/s] (beyond eq. 1; default: the --attitude-response "
                   "preset's airframe, ardupilot 0.255, px4 0.957, otherwise 0)")
    g.add_argument("--kp-att", type=positive_float, default=None, help="k_p of eq. (3), roll and pitch (default 900)")
    g.add_argument("--kd-att", type=positive_float, default=None, help="k_d of eq. (3), roll and pitch (default 60)")
    g.add_argument("--kp-yaw", type=positive_float, default=None, help="heading loop k_p (default 400)")
    g.add_argument("--kd-yaw", type=positive_float, default=None, help="heading loop k_d (default 40)")
    add_onboard_reference_options(g)


#: --onboard-reference choices (sitl_vehicle.params.REFERENCE_MODES; gcs fly must not import sitl_vehicle).
ONBOARD_REFERENCES = ("filter", "filter-angle", "difference")


def add_onboard_reference_options(g) -> None:  # noqa: ANN001 - an argparse group or parser
    """``--onboard-reference`` and ``--reference-omega``: how eq. (3) gets theta_d', theta_d'' (docs/noise.md)."""
    g.add_argument("--onboard-reference", choices=ONBOARD_REFERENCES, default=None,
                   help="how the vehicle's eq. (3) gets theta_d' and theta_d'': filter (a critically damped command "
                   "filter of the received target with its rate feed-forward as the filter's rate input), "
                   "filter-angle (the filter on the angles alone) or difference (the paper's reading: differences "
                   "of the received rates) (default filter; docs/noise.md)")
    g.add_argument("--reference-omega", type=positive_float, default=None, metavar="RAD_S",
                   help="natural frequency of that command filter [rad/s] (default 50, chosen by measurement: "
                   "docs/noise.md)")


MEASUREMENT_MODELS = ("truth", "gps")


def add_measurement_options(p: argparse.ArgumentParser) -> None:
    """``--measurement-model`` and ``--measurement-param`` (simulate, demo; docs/measurement-model.md)."""
    p.add_argument("--measurement-model", choices=MEASUREMENT_MODELS, default=None,
                   help="what the vehicle reports: truth (its true state, plus --noise-pos/--noise-vel) or gps "
                   "(a 5 Hz GPS with 100 ms lag fused with a 1 kHz IMU by an EKF-like estimator, the SITL's "
                   "SIM_GPS1_ENABLE 1; reference engine only) (default truth)")
    p.add_argument("--measurement-param", action="append", default=None, metavar="NAME=VALUE",
                   help="override one measurement-model parameter by its SITL name (SIM_GPS1_HZ, SIM_GPS1_LAG_MS, "
                   "SIM_GPS1_RND, SIM_GPS1_DRIFT, SIM_GPS1_VERR, SIM_GPS1_QUANT, SIM_ACC1_RND, SIM_ACC1_BIAS_X/Y/Z, "
                   "SIM_GYR1_RND, SIM_ATT_RND, GPS1_DELAY_MS, EK3_*); repeatable; implies --measurement-model gps")


def measurement_config(model: str | None, assignments: Sequence[str] | dict | None):  # noqa: ANN201
    """The :class:`sitl_vehicle.sensors.MeasurementParams` of ``--measurement-model`` and its overrides.

    Parameters
    ----------
    model : str or None
        ``truth`` / None (no model unless there are overrides) or ``gps``.
    assignments : list of "NAME=VALUE", or dict NAME -> value, or None
        Overrides by SITL parameter name, checked against the SITL's parameter table (range, name).

    Returns
    -------
    MeasurementParams or None

    Raises
    ------
    ConfigError
        Unknown model, malformed assignment, unknown name or a value out of range.
    """
    from sitl_vehicle.paramtable import ParamError, measurement_params

    if model not in (None, *MEASUREMENT_MODELS):
        raise ConfigError(f"unknown measurement model {model!r} (known: {', '.join(MEASUREMENT_MODELS)})")
    items: list[tuple[str, str]] = []
    if isinstance(assignments, dict):
        items = [(str(k), str(v)) for k, v in assignments.items()]
    else:
        for text in assignments or ():
            name, sep, value = str(text).partition("=")
            if not sep or not name.strip():
                raise ConfigError(f"--measurement-param wants NAME=VALUE, got {text!r}")
            items.append((name.strip(), value.strip()))
    if model == "truth" and items:
        raise ConfigError("--measurement-param needs --measurement-model gps")
    if model != "gps" and not items:
        return None
    try:
        return measurement_params(items)
    except ParamError as exc:
        raise ConfigError(str(exc)) from None


def wants_robust(args: argparse.Namespace, toml: dict) -> bool:
    """``--robust`` given, or ``robust = true`` in the config file's [controller] table."""
    return bool(pick(getattr(args, "robust", None), toml.get("controller", {}), "robust", False))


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
    drag = float(pick(getattr(args, "drag", None), table, "drag", 0.0))
    estimate_drag = bool(pick(getattr(args, "estimate_drag", None), table, "estimate_drag", False))
    drag_gain = table.get("drag_gain")
    velocity_offset = float(pick(getattr(args, "velocity_offset", None), table, "velocity_offset", 0.0))
    vehicle_latency = float(pick(getattr(args, "vehicle_latency", None), table, "vehicle_latency", 0.0))
    velocity_map = bool(pick(getattr(args, "velocity_map", None), table, "velocity_map", False))
    estimate_horizon = bool(pick(getattr(args, "estimate_horizon", None), table, "estimate_horizon", False))
    cascade = pick(getattr(args, "attitude_cascade", None), table, "attitude_cascade", (0.0, 0.0))
    if isinstance(cascade, str):
        try:
            cascade = _cascade(cascade)
        except argparse.ArgumentTypeError as exc:
            raise ConfigError(f"attitude_cascade: {exc}") from None
    if len(cascade) != 2:
        raise ConfigError(f"attitude_cascade needs [P, D], got {cascade!r}")
    unknown = set(table) - {"tau", "scheme", "k", "b", "c", "yaw_mode", "max_tilt_deg", "estimate_bias",
                            "attitude_lag", "measurement_filter", "drag", "estimate_drag", "drag_gain", "robust",
                            "velocity_offset", "attitude_cascade", "vehicle_latency", "velocity_map",
                            "estimate_horizon"}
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
        drag_per_s=drag,
        estimate_drag=estimate_drag,
        drag_gain=None if drag_gain is None else float(drag_gain),
        velocity_offset_hz=velocity_offset,
        velocity_map=velocity_map,
        vehicle_latency_s=vehicle_latency,
        cascade_p_per_s=float(cascade[0]),
        cascade_delay_s=float(cascade[1]),
        estimate_horizon=estimate_horizon,
    )


def simulation_config(args: argparse.Namespace, toml: dict):  # noqa: ANN201
    """Build the SimulationConfig (imports the offline simulator, which joins sitl_vehicle)."""
    from gcs.sim.offline import SimulationConfig
    from sitl_vehicle.params import OnboardGains, VehicleParams, dataclass_from_mapping
    from sitl_vehicle.response import AIRFRAMES, ATTITUDE_RESPONSE_MODELS, Airframe

    sim = dict(toml.get("simulation", {}))
    vehicle = dataclass_overrides(
        VehicleParams,
        toml.get("vehicle", {}),
        {"mass_kg": args.mass, "ixx": args.ixx, "iyy": args.iyy, "izz": args.izz, "max_thrust_n": args.max_thrust,
         "drag_per_s": args.plant_drag},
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
            "reference": args.onboard_reference,
            "reference_omega_rad_s": args.reference_omega,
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
        "measurement_model",
    }
    unknown = set(sim) - known
    if unknown:
        raise ConfigError(f"unknown simulation settings {sorted(unknown)} (known: {sorted(known)})")
    ctrl = controller_config(args, toml)
    uplink = pick(args.uplink_delay, sim, "uplink_delay", None)
    actual = pick(args.actual_tau, sim, "actual_tau", None)
    if uplink is None:
        uplink = actual
    response = pick(args.attitude_response, sim, "attitude_response", "paper")
    if response not in ATTITUDE_RESPONSE_MODELS:
        raise ConfigError(f"unknown attitude_response {response!r} (known: {sorted(ATTITUDE_RESPONSE_MODELS)})")
    model = ATTITUDE_RESPONSE_MODELS[response]
    airframe = AIRFRAMES.get(response, Airframe(0.0, 0.0))  # the preset's airframe (docs/robust.md)
    if "drag_per_s" not in vehicle:
        vehicle["drag_per_s"] = airframe.drag_per_s
    measure_delay = bool(pick(args.measure_delay, sim, "measure_delay", False))
    if wants_robust(args, toml):  # the emulated autopilot's model (docs/robust.md)
        ctrl = robust_controller(ctrl, vehicle_model_for(response))
        measure_delay = True
    return SimulationConfig(
        controller=ctrl,
        duration_s=float(pick(args.duration, sim, "duration", 50.0)),
        dt=float(pick(args.dt, sim, "dt", 1e-3)),
        control_rate_hz=float(pick(args.control_rate, sim, "control_rate_hz", 1000.0)),
        uplink_delay_s=None if uplink is None else float(uplink),
        downlink_delay_s=float(pick(args.downlink_delay, sim, "downlink_delay", 0.0)),
        mass_error=float(pick(args.mass_error, sim, "mass_error", airframe.mass_error)),
        noise_pos_m=float(pick(args.noise_pos, sim, "noise_pos", 0.0)),
        noise_vel_m_s=float(pick(args.noise_vel, sim, "noise_vel", 0.0)),
        seed=int(pick(args.seed, sim, "seed", 0)),
        jitter_s=float(pick(args.jitter, sim, "jitter", 0.0)),
        measure_delay=measure_delay,
        attitude_tc_s=model.input_tc_s if model.first_order else 0.0,
        attitude_model=None if model.first_order else model,
        vehicle=dataclass_from_mapping(VehicleParams, vehicle),
        onboard=dataclass_from_mapping(OnboardGains, onboard),
        failure_criterion=failure_criterion(args, ctrl),
        measurement=measurement_config(
            pick(getattr(args, "measurement_model", None), sim, "measurement_model", None),
            getattr(args, "measurement_param", None) or toml.get("measurement", {})),
    )


def add_ardupilot_sitl_options(p: argparse.ArgumentParser) -> None:
    """``gcs demo``'s options for flying a user's ArduCopter SITL build (:mod:`gcs.cli.ardupilot_sitl`)."""
    g = p.add_argument_group("a real ArduPilot", "fly ArduPilot's own ArduCopter SITL in place of sitl_vehicle "
                             "(README: Flying a real ArduPilot)")
    g.add_argument("--ardupilot-sitl", nargs="?", const="", default=None, metavar="PATH",
                   help="run this ArduCopter SITL executable (ARDUPILOT/build/sitl/bin/arducopter) behind the link "
                   "instead of sitl_vehicle; without PATH the ARDUPILOT_SITL environment variable names it")
    g.add_argument("--ardupilot-defaults", default=None, metavar="FILE",
                   help="ArduCopter's defaults file (--defaults; default: Tools/autotest/default_params/copter.parm "
                   "of the ArduPilot tree the executable was built in)")
    g.add_argument("--ardupilot-ready-timeout", type=positive_float, default=90.0, metavar="S",
                   help="how long to wait for ArduCopter's EKF to use GPS before giving up (default 90 s)")


def add_px4_sitl_options(p: argparse.ArgumentParser) -> None:
    """``gcs demo``'s options for flying a user's PX4 SITL build (:mod:`gcs.cli.px4_sitl`)."""
    g = p.add_argument_group("a real PX4", "fly PX4's own flight stack with its SIH quadrotor in place of "
                             "sitl_vehicle (README: Flying a real PX4)")
    g.add_argument("--px4-sitl", nargs="?", const="", default=None, metavar="DIR",
                   help="run the PX4 SITL of this build directory (PX4-Autopilot/build/px4_sitl_default) behind the "
                   "link instead of sitl_vehicle; without DIR the PX4_SITL_DIR environment variable names it")
    g.add_argument("--px4-ready-timeout", type=positive_float, default=90.0, metavar="S",
                   help="how long to wait for PX4's position estimate and pre-arm checks before giving up "
                   "(default 90 s)")
