"""Offline closed-loop simulator of Section 5 (joins ``gcs`` and ``sitl_vehicle``).

Fig. 2 of the paper: full model (1) integrated by RK4 at 1 ms, the onboard
loop (2)-(3) at the same rate, the ground law (15) whose outputs reach the
vehicle tau seconds later, and the predictor (7) feeding the law.  The
ground side is :class:`gcs.control.controller.GroundController`, the vehicle side
:mod:`sitl_vehicle.dynamics` and :mod:`sitl_vehicle.onboard`: the same
objects the MAVLink processes use.  The vehicle's step is
:func:`sitl_vehicle.dynamics.plant_step` (eq. 1 by RK4, ground contact, crash
checks), the one the emulated vehicle and the compiled engine
(:mod:`gcs.sim.fastsim`) take too; each control tick's row of the time
series is :func:`series_row` (columns: :data:`gcs.report.metrics.COLUMNS`).

Together with :mod:`gcs.sim.fastsim`, the only part of ``gcs`` that imports ``sitl_vehicle``.
"""

from __future__ import annotations

import math
import random
import time
from collections import deque, namedtuple
from collections.abc import Callable
from dataclasses import asdict, dataclass, field

import numpy as np

from gcs.control.controller import ControllerConfig, GroundController
from gcs.control.echo_delay import EchoDelayEstimator, echo_summary
from gcs.control.stability import check_sampled_predictor
from gcs.control.trajectory import LemniscateMission
from gcs.report.metrics import COLUMNS, FailureCriterion, FlightMetrics, compute_metrics
from sitl_vehicle.dynamics import (
    CRASH_NONE,
    crash_reason,
    initial_state,
    plant_step,
    rigid_body,
    tilt_rad,
)
from sitl_vehicle.onboard import (
    AttitudeReference,
    AttitudeTarget,
    FirstOrderShaping,
    attitude_gains,
    attitude_law,
    eq3_reference,
    onboard_body,
)
from sitl_vehicle.params import OnboardGains, VehicleParams
from sitl_vehicle.response import ResponseParams, make_shaping
from sitl_vehicle.sensors import MeasurementModel, MeasurementParams


@dataclass(frozen=True)
class SimulationConfig:
    """Everything one offline run needs.

    Attributes
    ----------
    controller : ControllerConfig
        Scheme, tau (the horizon the ground *believes*), gains.
    duration_s : float
        Simulated time [s].
    dt : float
        Integration step of eq. (1) and the onboard loop [s] (paper: 1 ms).
    control_rate_hz : float
        Rate of the ground law and predictor (paper: every step, 1000 Hz).
    uplink_delay_s : float or None
        The plant's true input delay (default: controller.tau; 0 for ``ideal``).
    downlink_delay_s : float
        Age of the measurements when the ground gets them [s].
    mass_error : float
        True mass = nominal (1 + mass_error); vehicle and ground believe nominal.
    noise_pos_m, noise_vel_m_s : float
        Standard deviation of Gaussian measurement noise (seeded).
    jitter_s : float
        Uplink delay jitter: each command's delay is uplink + U(-jitter, +jitter),
        FIFO order kept (as the link does) [s].
    measure_delay : bool
        Beyond the paper: the ground sets its horizon to the measured round trip
        (uplink + downlink, what TIMESYNC gives) and time-stamps measurements by
        their arrival (it cannot know the downlink delay alone).  Without it the
        horizon is controller.tau and measurement times are exact.
    attitude_tc_s : float
        The vehicle's attitude response ahead of eq. (3): first-order shaping
        time constant (0 = the paper's loop; 0.15 = ArduCopter's ATC_INPUT_TC) [s].
    attitude_model : ResponseParams or None
        Instead of the first-order shaping: ArduCopter's square-root input shaping and attitude
        loop (:mod:`sitl_vehicle.response`, fitted on a recorded flight; ``--attitude-response
        ardupilot``).  None: ``attitude_tc_s`` decides.
    measurement : MeasurementParams or None
        The vehicle's measurement model (:mod:`sitl_vehicle.sensors`: GPS, IMU and an EKF-like
        estimator; ``gcs simulate --measurement-model gps``), the one the emulated vehicle runs
        with SIM_GPS1_ENABLE = 1: the ground gets the estimator's position and velocity and a
        noisy yaw and yaw rate instead of the true state.  None: the true state (plus
        ``noise_pos_m`` / ``noise_vel_m_s``).
    measurement_stamps : str
        How the ground time-stamps measurements when ``measure_delay`` is off:
        ``taken`` (default: the exact time the sample was taken, an offline
        oracle) or ``arrival`` (its arrival at the ground, what ``gcs fly``
        does: it cannot know the downlink delay alone).  Only matters with a
        downlink delay.
    seed : int
    vehicle : VehicleParams
        Nominal vehicle parameters.
    onboard : OnboardGains
    failure_criterion : FailureCriterion
        When the run counts as failed (docs/paper-notes.md C12); its tilt limit defaults to the
        controller's ``limits.max_tilt_rad``.
    """

    controller: ControllerConfig = field(default_factory=ControllerConfig)
    mission: LemniscateMission = field(default_factory=LemniscateMission)
    duration_s: float = 50.0
    dt: float = 1e-3
    control_rate_hz: float = 1000.0
    uplink_delay_s: float | None = None
    downlink_delay_s: float = 0.0
    mass_error: float = 0.0
    noise_pos_m: float = 0.0
    noise_vel_m_s: float = 0.0
    jitter_s: float = 0.0
    measure_delay: bool = False
    attitude_tc_s: float = 0.0
    attitude_model: ResponseParams | None = None
    measurement: MeasurementParams | None = None
    measurement_stamps: str = "taken"
    seed: int = 0
    vehicle: VehicleParams = field(default_factory=VehicleParams)
    onboard: OnboardGains = field(default_factory=OnboardGains)
    failure_criterion: FailureCriterion = field(default_factory=FailureCriterion)

    def __post_init__(self) -> None:
        if not (self.duration_s > 0 and math.isfinite(self.duration_s)):
            raise ValueError(f"duration must be positive, got {self.duration_s}")
        if not (0 < self.dt <= 0.01):
            raise ValueError(f"dt must be in (0, 0.01] s, got {self.dt}")
        if not (0 < self.control_rate_hz <= 1.0 / self.dt + 1e-9):
            raise ValueError(f"control rate must be in (0, {1.0 / self.dt:g}] Hz, got {self.control_rate_hz}")
        if self.controller.uses_predictor:  # Lemma 3 holds (ControllerConfig); now at this loop's period
            check_sampled_predictor(self.controller.tau, self.controller.resolved_predictor_gains,
                                    1.0 / self.control_rate_hz)
        if self.mass_error <= -1.0:
            raise ValueError(f"mass error must be > -1, got {self.mass_error}")
        if self.measurement_stamps not in ("taken", "arrival"):
            raise ValueError(f"measurement stamps must be 'taken' or 'arrival', got {self.measurement_stamps!r}")

    @property
    def plant_delay_s(self) -> float:
        """The true uplink delay applied to the commands [s]."""
        if self.controller.scheme == "ideal":
            return 0.0
        return self.controller.tau if self.uplink_delay_s is None else self.uplink_delay_s


@dataclass
class SimulationResult:
    """Time series (rows at control ticks) and metrics of one run."""

    config: SimulationConfig
    series: np.ndarray
    metrics: FlightMetrics
    sim_wall_s: float
    counters: dict[str, int]
    #: The ground's estimates at the end of the run (beyond the paper: bias, drag), when it has them.
    estimates: dict[str, object] = field(default_factory=dict)

    def column(self, name: str) -> np.ndarray:
        """One column of the time series by name."""
        return self.series[:, COLUMNS.index(name)]


#: One row of the time series, fields named by gcs.report.metrics.COLUMNS (the one list of the columns).
SeriesRow = namedtuple("SeriesRow", COLUMNS)
_RAD_TO_DEG = 180.0 / math.pi  # what math.degrees multiplies by


def series_row(t: float, state, desired_now, fed, roll_cmd: float, pitch_cmd: float, nu_z: float,
               nu_psi: float) -> SeriesRow:
    """The time-series row of one control tick (leaf function: plain Python, numba-compilable).

    Parameters
    ----------
    t : float
        Mission time [s].
    state : indexable of 12 floats
        The vehicle's full state (see :mod:`sitl_vehicle.dynamics`).
    desired_now : indexable of 4 floats
        [x_d, y_d, z_d, psi_d] at t [m, rad] (NED).
    fed : indexable of 8 floats
        The reduced state fed to the law (15) (z, psi, dz, dpsi, x, y, dx, dy).
    roll_cmd, pitch_cmd : float
        The commanded attitude [rad].
    nu_z, nu_psi : float
        The commanded thrust acceleration [m/s^2] and nu_psi of the law [rad/s^2].
    """
    return SeriesRow(
        t=t, x=state[0], y=state[1], z=state[2], psi=state[8],
        x_d=desired_now[0], y_d=desired_now[1], z_d=desired_now[2], psi_d=desired_now[3],
        x_p=fed[4], y_p=fed[5], z_p=fed[0], psi_p=fed[1],
        roll=state[6], pitch=state[7], roll_cmd=roll_cmd, pitch_cmd=pitch_cmd,
        nu_z=nu_z, nu_psi=nu_psi, tilt_deg=tilt_rad(state) * _RAD_TO_DEG,
    )


def target_from_command(cmd) -> AttitudeTarget:  # noqa: ANN001 - gcs.control.controller.AttitudeCommand
    """The vehicle-side view of a ground command (the wire, without MAVLink)."""
    return AttitudeTarget(
        roll=cmd.roll,
        pitch=cmd.pitch,
        yaw=cmd.yaw,
        euler_rates=(cmd.roll_rate, cmd.pitch_rate, cmd.yaw_rate),
        thrust_accel=cmd.thrust_accel,
        yaw_accel=cmd.yaw_accel,
    )


def measured_reduced_state(state) -> tuple:
    """The paper's measured states (z, psi, dz, dpsi, x, y, dx, dy) from the full state (leaf function)."""
    return (state[2], state[8], state[5], state[11], state[0], state[1], state[3], state[4])


#: The leaf functions of this module, for the compiled engine (gcs.sim.fastsim compiles them).
LEAVES = (series_row, measured_reduced_state)


#: The failure text when the ground's law hits Assumption 5 (the vehicle's own reasons: dynamics.crash_reason).
ASSUMPTION5_REASON = "Assumption 5 violated (nu_z >= g)"


class _ReferenceLoop:
    """The state of one reference run and its steps: ground tick, setpoint delivery, vehicle step.

    Fig. 2 of the paper: the ground (predictor 7, law 15) ticks every
    ``every`` plant steps; its commands reach the vehicle through the uplink
    queue, its measurements come through the downlink queue; the vehicle runs
    eqs. (2)-(3) and eq. (1) every step.
    """

    def __init__(self, config: SimulationConfig) -> None:
        self.config = config
        self.ctrl = GroundController(config.controller, config.mission)
        self.plant = rigid_body(config.vehicle.with_mass_error(config.mass_error))
        self.believed = onboard_body(config.vehicle)  # the vehicle believes its nominal parameters
        self.gains = attitude_gains(config.onboard)
        self.dt = config.dt
        self.steps = int(round(config.duration_s / self.dt))
        self.every = max(1, int(round(1.0 / (config.control_rate_hz * self.dt))))
        self.up_delay = config.plant_delay_s
        self.down_delay = config.downlink_delay_s
        if config.measure_delay and config.controller.scheme in ("paper", "fsa"):
            # the round trip TIMESYNC measures (plus the vehicle's own latency, --robust)
            self.ctrl.set_horizon(config.controller.measured_horizon(self.up_delay + self.down_delay))
        # measured_time = arrival - stamp_offset: the exact sample time, or its arrival
        self.stamp_offset = 0.0 if (config.measure_delay or config.measurement_stamps == "arrival") \
            else self.down_delay
        self.noisy = config.noise_pos_m > 0 or config.noise_vel_m_s > 0
        self.rng = random.Random(config.seed)
        self.jitter_rng = random.Random(config.seed + 1)
        self.last_release = -math.inf
        origin = config.mission.origin
        self.state: tuple[float, ...] | list[float] = initial_state(origin[0], origin[1], 0.0, origin[2])
        self.reference = AttitudeReference.for_gains(config.onboard)
        self.shaping = FirstOrderShaping(config.attitude_tc_s) if config.attitude_model is None \
            else make_shaping(config.attitude_model)
        # the vehicle's own sensors and estimator (its seed apart from the white noise's)
        self.sensors = None if config.measurement is None else \
            MeasurementModel(config.measurement, self.dt, self.state, seed=config.seed + 2)
        self.uplink: deque[tuple[float, AttitudeTarget]] = deque()
        self.downlink: deque[tuple[float, list[float], tuple[float, float]]] = deque()
        # the attitude's echo delay (B9): the sent roll and pitch against the vehicle's, as in flight
        self.echo = EchoDelayEstimator(lag_s=config.controller.attitude_lag_s) \
            if config.controller.measures_echo_delay else None
        self.ctrl_input: tuple[float, list[float]] | None = None
        self.rows: list[SeriesRow] = []

    def measure(self) -> list[float]:
        """The reduced state as the vehicle reports it (with the configured Gaussian noise)."""
        measured = list(measured_reduced_state(self.state))
        if self.sensors is not None:  # LOCAL_POSITION_NED and ATTITUDE as the vehicle reports them
            x, y, z, vx, vy, vz = self.sensors.position()
            att = self.sensors.attitude(self.state)
            measured = [z, att[2], vz, att[5], x, y, vx, vy]
        if self.noisy:
            cfg, rng = self.config, self.rng
            for j in (0, 4, 5):
                measured[j] += rng.gauss(0.0, cfg.noise_pos_m)
            for j in (2, 6, 7):
                measured[j] += rng.gauss(0.0, cfg.noise_vel_m_s)
        return measured

    def ground_tick(self, t: float) -> None:
        """One tick of the ground: downlink arrivals, GroundController.update, the command on the uplink."""
        measured = self.measure()
        self.downlink.append((t + self.down_delay, measured, (self.state[6], self.state[7])))
        latest = None
        while self.downlink and self.downlink[0][0] <= t + 1e-9:
            latest = self.downlink.popleft()
            if self.echo is not None:
                self.echo.add_measured(latest[0] - self.stamp_offset, *latest[2])  # as the position's time
        if latest is not None:
            self.ctrl_input = latest[:2]
        elif self.ctrl_input is None:
            self.ctrl_input = (t, measured)  # the first tick, before anything arrived
        arrival, received = self.ctrl_input
        step = self.ctrl.update(t, received, measured_time=arrival - self.stamp_offset)
        self.send(t, target_from_command(step.command))
        cmd = step.command
        if self.echo is not None:
            self._follow_echo(t, cmd.roll, cmd.pitch)
        self.rows.append(series_row(t, self.state, step.desired_now, step.fed_state, cmd.roll, cmd.pitch,
                                    cmd.thrust_accel, step.control.u1[1]))

    def _follow_echo(self, t: float, roll: float, pitch: float) -> None:
        """The sent attitude to the echo estimator; its estimate, once there, as the horizon (B9)."""
        echo = self.echo
        echo.add_sent(t, roll, pitch)
        if t > self.config.mission.end_s:
            return
        estimate = echo.update(t)
        if estimate is not None:
            self.ctrl.steer_horizon(estimate)

    def send(self, t: float, target: AttitudeTarget) -> None:
        """Put a command on the uplink: it arrives up_delay (+ jitter, FIFO kept) later."""
        release = t + self.up_delay
        jitter = self.config.jitter_s
        if jitter > 0:
            release = max(t + max(self.up_delay + self.jitter_rng.uniform(-jitter, jitter), 0.0), self.last_release)
        self.last_release = release
        self.uplink.append((release, target))

    def deliver(self, t: float) -> None:
        """The vehicle takes the setpoints that have arrived by t."""
        while self.uplink and self.uplink[0][0] <= t + 1e-9:
            _, target = self.uplink.popleft()
            self.reference.receive(t, target)

    def vehicle_step(self, t: float = 0.0) -> tuple[int, float]:
        """Eqs. (2)-(3) on board, then :func:`sitl_vehicle.dynamics.plant_step`; returns (crash code, impact)."""
        reference = self.reference
        if reference.target is None:
            thrust, tq0, tq1, tq2 = 0.0, 0.0, 0.0, 0.0  # armed, idle, waiting for setpoints
        else:
            ref = eq3_reference(reference, self.shaping, self.dt)  # command filter, attitude-response stage
            yaw_accel = ref.target.yaw_accel
            thrust, tq0, tq1, tq2 = attitude_law(
                self.state, ref.angles, ref.rates, ref.accels, ref.target.thrust_accel,
                0.0 if yaw_accel is None else yaw_accel, yaw_accel is not None, self.believed, self.gains)
        prev = self.state
        self.state, _, impact, crash = plant_step(self.state, thrust, tq0, tq1, tq2, self.plant, self.dt)
        if self.sensors is not None:
            self.sensors.step(t + self.dt, prev, self.state)
        return crash, impact

    def result(self, sim_wall: float, diverged_at: float | None, reason: str | None) -> SimulationResult:
        """The series, counters and metrics of the run."""
        ctrl = self.ctrl
        series = np.array(self.rows, dtype=float)
        counters = {
            "late_commands": 0,
            "crash": int(reason is not None),
            "tilt_limited": ctrl.tilt_limit_count,
            "thrust_limited": ctrl.thrust_limit_count,
            "assumption5_violations": ctrl.assumption5_count,
        }
        metrics = run_metrics(self.config, series, ctrl.config.horizon, diverged_at, reason)
        estimates: dict[str, object] = {}
        if ctrl.predictor is not None:
            if ctrl.config.estimate_bias:
                estimates["bias_estimate"] = list(ctrl.predictor.bias)
            if ctrl.config.models_drag:
                estimates["drag_estimate_per_s"] = ctrl.predictor.drag_per_s
        if self.echo is not None:  # B9: the horizon flown at the end is the estimate (once there is one)
            estimates["echo_delay"] = echo_summary(self.echo)
            estimates["horizon_final_s"] = ctrl.config.tau
        if ctrl.velocity_offset is not None:
            estimates["velocity_offset_m_s"] = list(ctrl.velocity_offset.offset)
            if ctrl.velocity_offset.velocity_map:
                estimates["velocity_map"] = {"scale": ctrl.velocity_offset.scale,
                                             "rotation_deg": math.degrees(ctrl.velocity_offset.rotation_rad)}
        return SimulationResult(self.config, series, metrics, sim_wall, counters, estimates)


def run_metrics(config: SimulationConfig, series: np.ndarray, horizon: float, diverged_at: float | None,
                failure: str | None) -> FlightMetrics:
    """The metrics and verdict of a run's series: the one place both engines (and ``gcs fly``) judge a flight.

    Parameters
    ----------
    config : SimulationConfig
    series : ndarray
        Rows of :data:`COLUMNS`.
    horizon : float
        Prediction horizon the ground used [s].
    diverged_at : float or None
        When the run was stopped [s].
    failure : str or None
        Why.
    """
    criterion = config.failure_criterion.with_tilt_limit(config.controller.limits.max_tilt_rad)
    return compute_metrics(series, COLUMNS, horizon, diverged_at, failure, criterion=criterion)


def simulate(config: SimulationConfig, progress: Callable[[float], None] | None = None) -> SimulationResult:
    """Run one closed-loop simulation (the scalar reference path).

    Parameters
    ----------
    config : SimulationConfig
    progress : callable, optional
        Called with the fraction done, about 100 times per run.
    """
    loop = _ReferenceLoop(config)
    steps, every, dt = loop.steps, loop.every, loop.dt
    report_every = max(1, steps // 100)
    diverged_at = reason = None
    wall0 = time.perf_counter()
    for i in range(steps):
        t = i * dt
        if i % every == 0:
            loop.ground_tick(t)
        loop.deliver(t)
        crash, impact = loop.vehicle_step(t)
        if crash != CRASH_NONE:
            reason = crash_reason(crash, impact)
        elif loop.ctrl.assumption5_count > 0:
            reason = ASSUMPTION5_REASON
        if reason is not None:
            diverged_at = t
            break
        if progress is not None and i % report_every == 0:
            progress(i / steps)
    sim_wall = time.perf_counter() - wall0
    if progress is not None:
        progress(1.0)
    return loop.result(sim_wall, diverged_at, reason)


def config_summary(config: SimulationConfig) -> dict:
    """JSON-ready description of a simulation configuration."""
    ctrl = config.controller
    return {
        "scheme": ctrl.scheme,
        "tau_s": ctrl.tau,
        "duration_s": config.duration_s,
        "dt_s": config.dt,
        "control_rate_hz": config.control_rate_hz,
        "predictor_gains": list(ctrl.resolved_predictor_gains),
        "b": list(ctrl.gains.b),
        "c": list(ctrl.gains.c),
        "yaw_mode": ctrl.yaw_mode,
        "actual_tau_s": config.plant_delay_s,
        "uplink_delay_s": config.plant_delay_s,
        "downlink_delay_s": config.downlink_delay_s,
        "mass_error": config.mass_error,
        "noise_pos_m": config.noise_pos_m,
        "noise_vel_m_s": config.noise_vel_m_s,
        "jitter_s": config.jitter_s,
        "measure_delay": config.measure_delay,
        "attitude_tc_s": config.attitude_tc_s,
        "attitude_model": None if config.attitude_model is None else config.attitude_model._asdict(),
        "measurement": None if config.measurement is None else asdict(config.measurement),
        "measurement_stamps": "arrival" if config.measure_delay else config.measurement_stamps,
        "estimate_bias": ctrl.estimate_bias,
        "attitude_lag_s": ctrl.attitude_lag_s,
        "drag_per_s": ctrl.drag_per_s,
        "estimate_drag": ctrl.estimate_drag,
        "vehicle_latency_s": ctrl.vehicle_latency_s,
        "measurement_filter_hz": ctrl.measurement_filter_hz,
        "velocity_offset_hz": ctrl.velocity_offset_hz,
        "velocity_map": ctrl.velocity_map,
        "horizon_s": ctrl.tau if not config.measure_delay
        else ctrl.measured_horizon(config.plant_delay_s + config.downlink_delay_s),
        "seed": config.seed,
        "vehicle": asdict(config.vehicle),
        "onboard_gains": asdict(config.onboard),
        "mission": asdict(config.mission),
    }
