"""Offline closed-loop simulator of Section 5 (joins ``gcs`` and ``sitl_vehicle``).

Fig. 2 of the paper: full model (1) integrated by RK4 at 1 ms, the onboard
loop (2)-(3) at the same rate, the ground law (15) whose outputs reach the
vehicle tau seconds later, and the predictor (7) feeding the law.  The
ground side is :class:`gcs.control.controller.GroundController`, the vehicle side
:mod:`sitl_vehicle.dynamics` and :mod:`sitl_vehicle.onboard`: the same
objects the MAVLink processes use.

This module is the only part of ``gcs`` that imports ``sitl_vehicle``.
"""

from __future__ import annotations

import math
import random
import time
from collections import deque
from collections.abc import Callable
from dataclasses import asdict, dataclass, field

import numpy as np

from gcs.control.controller import ControllerConfig, GroundController
from gcs.control.stability import check_sampled_predictor
from gcs.control.trajectory import LemniscateMission
from gcs.report.metrics import COLUMNS, FlightMetrics, compute_metrics
from sitl_vehicle.dynamics import (
    CRASH_IMPACT_SPEED_M_S,
    CRASH_TILT_RAD,
    apply_ground_contact,
    initial_state,
    rk4_step,
    tilt_rad,
)
from sitl_vehicle.onboard import AttitudeReference, AttitudeTarget, FirstOrderShaping, onboard_control
from sitl_vehicle.params import OnboardGains, VehicleParams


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
    measurement_stamps: str = "taken"
    seed: int = 0
    vehicle: VehicleParams = field(default_factory=VehicleParams)
    onboard: OnboardGains = field(default_factory=OnboardGains)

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

    def column(self, name: str) -> np.ndarray:
        """One column of the time series by name."""
        return self.series[:, COLUMNS.index(name)]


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


def measured_reduced_state(state: list[float]) -> list[float]:
    """The paper's measured states (z, psi, dz, dpsi, x, y, dx, dy) from the full state."""
    return [state[2], state[8], state[5], state[11], state[0], state[1], state[3], state[4]]


def simulate(config: SimulationConfig, progress: Callable[[float], None] | None = None) -> SimulationResult:
    """Run one closed-loop simulation (the scalar reference path).

    Parameters
    ----------
    config : SimulationConfig
    progress : callable, optional
        Called with the fraction done, about 100 times per run.
    """
    ctrl = GroundController(config.controller, config.mission)
    plant = config.vehicle.with_mass_error(config.mass_error)
    believed = config.vehicle
    dt = config.dt
    steps = int(round(config.duration_s / dt))
    every = max(1, int(round(1.0 / (config.control_rate_hz * dt))))
    up_delay = config.plant_delay_s
    down_delay = config.downlink_delay_s
    if config.measure_delay and config.controller.scheme in ("paper", "fsa"):
        ctrl.set_horizon(up_delay + down_delay)  # the round trip TIMESYNC measures
    stamp_offset = 0.0 if (config.measure_delay or config.measurement_stamps == "arrival") else down_delay
    rng = random.Random(config.seed)
    jitter_rng = random.Random(config.seed + 1)
    last_release = -math.inf
    origin = config.mission.origin
    state = initial_state(origin[0], origin[1], 0.0, origin[2])
    reference = AttitudeReference(gap_s=config.onboard.derivative_gap_s)
    shaping = FirstOrderShaping(config.attitude_tc_s)
    uplink: deque[tuple[float, AttitudeTarget]] = deque()
    downlink: deque[tuple[float, list[float]]] = deque()
    rows = []
    counters = {"late_commands": 0, "crash": 0}
    diverged_at = None
    reason = None
    report_every = max(1, steps // 100)
    wall0 = time.perf_counter()
    for i in range(steps):
        t = i * dt
        if i % every == 0:
            measured = measured_reduced_state(state)
            if config.noise_pos_m > 0 or config.noise_vel_m_s > 0:
                for j in (0, 4, 5):
                    measured[j] += rng.gauss(0.0, config.noise_pos_m)
                for j in (2, 6, 7):
                    measured[j] += rng.gauss(0.0, config.noise_vel_m_s)
            downlink.append((t + down_delay, measured))
            latest = None
            while downlink and downlink[0][0] <= t + 1e-9:
                latest = downlink.popleft()
            if latest is not None:
                ctrl_input = latest
            elif i == 0:
                ctrl_input = (t, measured)
            step = ctrl.update(t, ctrl_input[1], measured_time=ctrl_input[0] - stamp_offset)
            release = t + up_delay
            if config.jitter_s > 0:
                release = max(t + max(up_delay + jitter_rng.uniform(-config.jitter_s, config.jitter_s), 0.0),
                              last_release)
            last_release = release
            uplink.append((release, target_from_command(step.command)))
            cmd = step.command
            rows.append(
                (
                    t,
                    state[0],
                    state[1],
                    state[2],
                    state[8],
                    *step.desired_now,
                    step.fed_state[4],
                    step.fed_state[5],
                    step.fed_state[0],
                    step.fed_state[1],
                    state[6],
                    state[7],
                    cmd.roll,
                    cmd.pitch,
                    cmd.thrust_accel,
                    step.control.u1[1],
                    math.degrees(tilt_rad(state)),
                )
            )
        while uplink and uplink[0][0] <= t + 1e-9:
            arrive, target = uplink.popleft()
            reference.receive(t, target)
        if reference.target is None:
            thrust, torque = 0.0, (0.0, 0.0, 0.0)  # armed, idle, waiting for setpoints
        else:
            thrust, torque = onboard_control(state, shaping.apply(dt, reference), believed, config.onboard)
        state = rk4_step(state, thrust, torque, plant, dt)
        contact = apply_ground_contact(state, thrust, plant)
        state = contact.state
        if contact.impact_speed_m_s > CRASH_IMPACT_SPEED_M_S:
            reason = f"ground impact at {contact.impact_speed_m_s:.1f} m/s"
        elif not all(math.isfinite(v) for v in state):
            reason = "state is not finite"
        elif tilt_rad(state) > CRASH_TILT_RAD:
            reason = "tilt past 80 deg"
        elif ctrl.assumption5_count > 0:
            reason = "Assumption 5 violated (nu_z >= g)"
        if reason is not None:
            diverged_at = t
            counters["crash"] = 1
            break
        if progress is not None and i % report_every == 0:
            progress(i / steps)
    sim_wall = time.perf_counter() - wall0
    if progress is not None:
        progress(1.0)
    series = np.array(rows, dtype=float)
    counters.update(
        tilt_limited=ctrl.tilt_limit_count,
        thrust_limited=ctrl.thrust_limit_count,
        assumption5_violations=ctrl.assumption5_count,
    )
    metrics = compute_metrics(series, COLUMNS, ctrl.config.horizon, diverged_at, reason)
    return SimulationResult(config, series, metrics, sim_wall, counters)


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
        "measurement_stamps": "arrival" if config.measure_delay else config.measurement_stamps,
        "estimate_bias": ctrl.estimate_bias,
        "attitude_lag_s": ctrl.attitude_lag_s,
        "measurement_filter_hz": ctrl.measurement_filter_hz,
        "horizon_s": ctrl.tau if not config.measure_delay else config.plant_delay_s + config.downlink_delay_s,
        "seed": config.seed,
        "vehicle": asdict(config.vehicle),
        "onboard_gains": asdict(config.onboard),
        "mission": asdict(config.mission),
    }
