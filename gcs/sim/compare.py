"""``gcs compare``: the schemes against what real links and real vehicles do (beyond the paper).

Runs the ground-station schemes over a set of conditions and tabulates the
tracking error of the paper's Section 5 mission:

schemes
    ``paper``     eq. (7) + eq. (15) as published (horizon = the configured tau);
    ``extended``  the paper plus every addition of this project: bias
                  estimation (``--estimate-bias``), horizon = measured round
                  trip (``--measure-delay``), the measurement filter
                  (``--measurement-filter 5``) and, where the vehicle has an
                  attitude response, the lag-aware predictor
                  (``--attitude-lag T``);
    ``fsa``       the open-loop (finite-spectrum-assignment style) prediction;
    ``none``      no prediction.

conditions
    see :data:`CONDITIONS` (``gcs compare --help`` lists them).

Offline (default) every (condition, scheme) pair is one run of the offline
closed loop, on the compiled twin :mod:`gcs.sim.fastsim` when it models the
configuration and on the reference :func:`gcs.sim.offline.simulate` otherwise,
over a pool of worker processes.  ``--realtime`` flies a subset through the
three real processes (``gcs demo --no-offline``), one after the other.

The ground station always time-stamps telemetry by its arrival (as
``gcs fly`` does; ``SimulationConfig.measurement_stamps = "arrival"``).
With a downlink delay the offline table reports two errors: against the
desired position at the true time (the plant's clock), and "as seen by the
ground", against the desired position at the time the measurement reached
the ground (the real-time flight's metric).  One-way delays cannot be
observed without a common clock, and a link of 0.1 s up + 0.1 s down is,
for the ground and for the vehicle, the same closed loop as 0.2 s + 0 s:
the vehicle flies the same path, 0.1 s earlier on the ground's clock
(docs/measurements.md, "gcs compare").

Outputs in ``--out``: ``compare.md``, ``compare.csv``, ``compare.json``,
``compare.png`` (``compare_realtime.*`` with ``--realtime``).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from gcs.config import ConfigError
from gcs.control.controller import ControllerConfig

#: Cut-off of the measurement filter in the ``extended`` scheme [Hz].
EXTENDED_FILTER_HZ = 5.0


@dataclass(frozen=True)
class Condition:
    """One plant/link condition.

    Attributes
    ----------
    name, label : str
        Identifier (``--conditions``) and table label.
    tau : float
        The delay the ground is configured with [s].
    uplink : float or None
        The true uplink (input) delay [s]; None = tau.
    downlink : float
        Telemetry delay [s].
    jitter, mass_error, noise_pos : float
        As ``gcs simulate --jitter``, ``--mass-error``, ``--noise-pos``.
    noise_vel : float
        As ``gcs simulate --noise-vel`` [m/s].
    measurement : tuple of (str, float) pairs, or None
        The vehicle's measurement model (``gcs simulate --measurement-model gps``, docs/measurement-model.md)
        with these parameter overrides by SITL name; None: the true state (plus the white noise).
    attitude_response : str
        ``paper``, ``ardupilot`` or ``px4`` (the vehicle's attitude response).
    control_rate_hz : float
        Ground loop rate offline [Hz] (the real-time runs use 100 Hz).
    realtime : bool
        In the default ``--realtime`` subset.
    """

    name: str
    label: str
    tau: float = 0.1
    uplink: float | None = None
    downlink: float = 0.0
    jitter: float = 0.0
    mass_error: float = 0.0
    noise_pos: float = 0.0
    noise_vel: float = 0.0
    measurement: tuple[tuple[str, float], ...] | None = None
    attitude_response: str = "paper"
    control_rate_hz: float = 1000.0
    realtime: bool = False

    @property
    def measurement_params(self):  # noqa: ANN201 - sitl_vehicle.sensors.MeasurementParams or None
        """The measurement model's settings (None: the true state)."""
        if self.measurement is None:
            return None
        from sitl_vehicle.paramtable import measurement_params

        return measurement_params(self.measurement)

    @property
    def true_uplink(self) -> float:
        return self.tau if self.uplink is None else self.uplink

    @property
    def attitude_tc_s(self) -> float:
        from sitl_vehicle.onboard import ATTITUDE_RESPONSES

        return ATTITUDE_RESPONSES[self.attitude_response]


_CONDITION_LIST = (
    Condition("nominal", "nominal (tau = 0.1 s known)", realtime=True),
    Condition("tau-short", "actual delay 0.05 s (tau = 0.1 s configured, -50 %)", uplink=0.05),
    Condition("tau-long", "actual delay 0.15 s (tau = 0.1 s configured, +50 %)", uplink=0.15),
    Condition("updown", "up 0.1 s + down 0.1 s (tau = 0.1 s, the input delay)", uplink=0.1, downlink=0.1,
              realtime=True),
    Condition("oneway", "up 0.2 s one way (tau = 0.2 s)", tau=0.2),
    Condition("jitter", "uplink jitter +-20 ms", jitter=0.02),
    Condition("mass+20", "mass +20 %", mass_error=0.2, realtime=True),
    Condition("mass-20", "mass -20 %", mass_error=-0.2),
    Condition("noise", "position noise 1 cm", noise_pos=0.01),
    Condition("ardupilot", "ArduPilot attitude response (0.15 s), 100 Hz", attitude_response="ardupilot",
              control_rate_hz=100.0, realtime=True),
    Condition("ardupilot-mass8", "ArduPilot response + 8 % hover-thrust error, 100 Hz",
              attitude_response="ardupilot", mass_error=0.08, control_rate_hz=100.0),
)
#: The noise study (``gcs compare --study noise``, docs/measurement-model.md): white position noise, a
#: random walk, velocity noise and the GPS + IMU + estimator model; ``realtime`` marks its real-time subset.
NOISE_STUDY = (
    Condition("pos-0", "no noise", realtime=True),
    Condition("pos-0.5mm", "white position noise 0.5 mm", noise_pos=0.0005, realtime=True),
    Condition("pos-1mm", "white position noise 1 mm", noise_pos=0.001),
    Condition("pos-3mm", "white position noise 3 mm", noise_pos=0.003),
    Condition("pos-10mm", "white position noise 10 mm", noise_pos=0.01),
    Condition("pos-0.5mm-100Hz", "white position noise 0.5 mm, ground loop 100 Hz (as in real time)",
              noise_pos=0.0005, control_rate_hz=100.0),
    Condition("pos-3mm-100Hz", "white position noise 3 mm, ground loop 100 Hz", noise_pos=0.003,
              control_rate_hz=100.0),
    Condition("vel-10mm-s", "white velocity noise 10 mm/s", noise_vel=0.01),
    Condition("walk", "GPS random walk 5 mm/sqrt(s) through the estimator (delay matched), nothing else",
              measurement=(("SIM_GPS1_DRIFT", 0.005), ("SIM_GPS1_QUANT", 0.0), ("SIM_ACC1_RND", 0.0),
                           ("SIM_GYR1_RND", 0.0), ("SIM_ATT_RND", 0.0), ("GPS1_DELAY_MS", 100.0))),
    Condition("estimator", "GPS 5 Hz + IMU + estimator, defaults (as ArduCopter's SITL)",
              measurement=(), realtime=True),
    Condition("estimator-matched", "the same, the estimator's GPS delay matched (GPS1_DELAY_MS = SIM_GPS1_LAG_MS)",
              measurement=(("GPS1_DELAY_MS", 100.0),)),
)
#: Every condition of the robustness comparison by name, in table order.
CONDITIONS: dict[str, Condition] = {c.name: c for c in _CONDITION_LIST}
#: Every condition of every study by name.
ALL_CONDITIONS: dict[str, Condition] = {c.name: c for c in (*_CONDITION_LIST, *NOISE_STUDY)}
#: Studies ``--study`` selects: name -> (conditions, default schemes).
STUDIES: dict[str, tuple[tuple[Condition, ...], tuple[str, ...]]] = {
    "robustness": (_CONDITION_LIST, ("paper", "extended", "fsa", "none")),
    "noise": (NOISE_STUDY, ("paper", "fsa", "robust")),
}
#: Schemes of the robustness comparison, in column order.
COMPARE_SCHEMES = ("paper", "extended", "fsa", "none")
#: Every scheme ``--schemes`` accepts: those, and ``robust`` (the paper's scheme with ``--robust``,
#: docs/robust.md: for the emulated vehicle of the condition's attitude response).
ALL_SCHEMES = (*COMPARE_SCHEMES, "robust")
SCHEME_LABELS = {
    "paper": "paper (as published)",
    "extended": "paper + additions",
    "fsa": "fsa (open loop)",
    "none": "no prediction",
    "robust": "paper --robust",
}

#: Columns of compare.csv.
FIELDS = (
    "mode",
    "condition",
    "scheme",
    "tau_s",
    "uplink_delay_s",
    "downlink_delay_s",
    "jitter_s",
    "mass_error",
    "noise_pos_m",
    "noise_vel_m_s",
    "measurement",
    "attitude_response",
    "control_rate_hz",
    "duration_s",
    "estimate_bias",
    "measure_delay",
    "attitude_lag_s",
    "measurement_filter_hz",
    "horizon_s",
    "rms_position_error_m",
    "max_position_error_m",
    "rms_observed_error_m",
    "ground_clock_shift_s",
    "mean_error_x_m",
    "mean_error_y_m",
    "mean_error_z_m",
    "rms_prediction_error_m",
    "max_tilt_deg",
    "bounded",
    "diverged_at_s",
    "failure",
    "tilt_limited",
    "engine",
    "wall_s",
    "out",
)


# ------------------------------------------------------------------ configurations
def controller_for(condition: Condition, scheme: str, yaw_mode: str = "paper") -> ControllerConfig:
    """The ground's configuration of one scheme under one condition."""
    if scheme not in ALL_SCHEMES:
        raise ConfigError(f"unknown scheme {scheme!r}; choose from {', '.join(ALL_SCHEMES)}")
    if scheme == "robust":
        from gcs.control.robust import robust_controller, vehicle_model_for

        return robust_controller(ControllerConfig(scheme="paper", tau=condition.tau, yaw_mode=yaw_mode),
                                 vehicle_model_for(condition.attitude_response))
    if scheme == "extended":
        return ControllerConfig(
            scheme="paper",
            tau=condition.tau,
            yaw_mode=yaw_mode,
            estimate_bias=True,
            attitude_lag_s=condition.attitude_tc_s,
            measurement_filter_hz=EXTENDED_FILTER_HZ,
        )
    return ControllerConfig(scheme=scheme, tau=condition.tau, yaw_mode=yaw_mode)


def simulation_for(condition: Condition, scheme: str, duration_s: float):  # noqa: ANN201 - SimulationConfig
    """The offline configuration of one (condition, scheme) pair."""
    from gcs.sim.offline import SimulationConfig

    return SimulationConfig(
        controller=controller_for(condition, scheme),
        duration_s=duration_s,
        control_rate_hz=condition.control_rate_hz,
        uplink_delay_s=condition.uplink,
        downlink_delay_s=condition.downlink,
        jitter_s=condition.jitter,
        mass_error=condition.mass_error,
        noise_pos_m=condition.noise_pos,
        noise_vel_m_s=condition.noise_vel,
        measurement=condition.measurement_params,
        measure_delay=scheme in ("extended", "robust"),
        attitude_tc_s=condition.attitude_tc_s,
        # as gcs fly does (only matters with a downlink delay; left at the default otherwise so that
        # the compiled twin, which models the default, can run it)
        measurement_stamps="arrival" if condition.downlink > 0 else "taken",
    )


# ------------------------------------------------------------------ metrics
def observed_error(series: np.ndarray, columns: Sequence[str], mission, downlink_s: float,  # noqa: ANN001
                   window: tuple[float, float]) -> float:
    """RMS of s_d(t + downlink) - s(t) over arrival times t + downlink in the window: the ground's view.

    The sample taken at t reaches the ground at t + downlink; the ground (and
    ``gcs fly``'s metric) compares it with the desired position of that moment.
    """
    col = {n: i for i, n in enumerate(columns)}
    t = series[:, col["t"]]
    arrival = t + downlink_s
    # arrived during the run (at one of its ticks) and in the window; the sum is not exact in floats
    m = (arrival >= window[0] - 1e-9) & (arrival <= min(window[1], t[-1]) + 1e-9)
    if not m.any():
        return float("nan")
    pos = series[m][:, [col["x"], col["y"], col["z"]]]
    des = np.array([mission.derivatives(tk + downlink_s, order=0)[0][:3] for tk in t[m]])
    return float(np.sqrt(np.mean(np.sum((des - pos) ** 2, axis=1))))


def ground_clock_shift(series: np.ndarray, columns: Sequence[str], window: tuple[float, float],
                       span_s: float = 0.4) -> float:
    """The time shift d minimising RMS of s_d(t + d) - s(t): how early (d > 0) the vehicle flies the mission."""
    col = {n: i for i, n in enumerate(columns)}
    t = series[:, col["t"]]
    m = (t >= window[0] + span_s) & (t <= window[1] - span_s)
    if m.sum() < 10:
        return float("nan")
    pos = series[m][:, [col["x"], col["y"], col["z"]]]
    des = series[:, [col["x_d"], col["y_d"], col["z_d"]]]

    def cost(d: float) -> float:
        shifted = np.column_stack([np.interp(t[m] + d, t, des[:, j]) for j in range(3)])
        return float(np.mean(np.sum((shifted - pos) ** 2, axis=1)))

    lo, hi = -span_s, span_s
    grid = np.linspace(lo, hi, 41)
    best = float(grid[int(np.argmin([cost(d) for d in grid]))])
    lo, hi = best - (hi - lo) / 40, best + (hi - lo) / 40
    g = (math.sqrt(5) - 1) / 2
    for _ in range(40):  # golden section on the bracketing cell
        a, b = hi - g * (hi - lo), lo + g * (hi - lo)
        if cost(a) < cost(b):
            hi = b
        else:
            lo = a
    return 0.5 * (lo + hi)


def _mean_error(series: np.ndarray, columns: Sequence[str], window: tuple[float, float]) -> list[float]:
    col = {n: i for i, n in enumerate(columns)}
    t = series[:, col["t"]]
    m = (t >= window[0]) & (t <= window[1])
    if not m.any():
        return [float("nan")] * 3
    err = series[m][:, [col["x"], col["y"], col["z"]]] - series[m][:, [col["x_d"], col["y_d"], col["z_d"]]]
    return [float(v) for v in err.mean(axis=0)]


def _base_row(condition: Condition, scheme: str, duration_s: float, mode: str, ctrl: ControllerConfig,
              measure_delay: bool, control_rate_hz: float) -> dict[str, Any]:
    return {
        "mode": mode,
        "condition": condition.name,
        "scheme": scheme,
        "tau_s": condition.tau,
        "uplink_delay_s": condition.true_uplink,
        "downlink_delay_s": condition.downlink,
        "jitter_s": condition.jitter,
        "mass_error": condition.mass_error,
        "noise_pos_m": condition.noise_pos,
        "noise_vel_m_s": condition.noise_vel,
        "measurement": "" if condition.measurement is None else
        "gps" + "".join(f" {k}={v:g}" for k, v in condition.measurement),
        "attitude_response": condition.attitude_response,
        "control_rate_hz": control_rate_hz,
        "duration_s": duration_s,
        "estimate_bias": ctrl.estimate_bias,
        "measure_delay": measure_delay,
        "attitude_lag_s": ctrl.attitude_lag_s,
        "measurement_filter_hz": ctrl.measurement_filter_hz,
    }


def run_offline(condition_name: str, scheme: str, duration_s: float, engine: str = "auto") -> dict[str, Any]:
    """One offline run; returns its table row (worker function: arguments are plain values)."""
    from gcs.report.metrics import COLUMNS

    condition = ALL_CONDITIONS[condition_name]
    config = simulation_for(condition, scheme, duration_s)
    simulate, used = _engine(config, engine)
    wall0 = time.perf_counter()
    result = simulate(config)
    wall = time.perf_counter() - wall0
    m = result.metrics
    row = _base_row(condition, scheme, duration_s, "offline", config.controller, config.measure_delay,
                    config.control_rate_hz)
    window = (float(m.metrics_window_s[0]), float(m.metrics_window_s[1]))
    horizon = config.controller.tau
    if config.measure_delay and config.controller.scheme in ("paper", "fsa"):
        horizon = config.plant_delay_s + config.downlink_delay_s
    if config.controller.scheme in ("none", "ideal"):
        horizon = 0.0
    bounded = m.bounded
    observed = m.rms_position_error_m
    shift = float("nan")
    if bounded and config.downlink_delay_s > 0:
        observed = observed_error(result.series, COLUMNS, config.mission, config.downlink_delay_s, window)
    if bounded:
        shift = ground_clock_shift(result.series, COLUMNS, window)
    mean_err = _mean_error(result.series, COLUMNS, window) if bounded else [float("nan")] * 3
    row.update(
        horizon_s=horizon,
        rms_position_error_m=m.rms_position_error_m,
        max_position_error_m=m.max_position_error_m,
        rms_observed_error_m=observed,
        ground_clock_shift_s=shift,
        mean_error_x_m=mean_err[0],
        mean_error_y_m=mean_err[1],
        mean_error_z_m=mean_err[2],
        rms_prediction_error_m=m.rms_prediction_error_m,
        max_tilt_deg=m.max_tilt_deg,
        bounded=bounded,
        diverged_at_s=m.diverged_at_s,
        failure=m.failure,
        tilt_limited=result.counters.get("tilt_limited", 0),
        engine=used,
        wall_s=wall,
        out="",
    )
    return row


def _engine(config, engine: str) -> tuple[Callable, str]:  # noqa: ANN001
    """The simulate function to use: the compiled twin when it models ``config`` (``auto``)."""
    if engine in ("auto", "fast"):
        try:
            from gcs.sim import fastsim

            fastsim.check_modelled(config)
        except (ImportError, NotImplementedError):
            if engine == "fast":
                raise
        else:
            return fastsim.simulate, "fast"
    from gcs.sim.offline import simulate

    return simulate, "reference"


# ------------------------------------------------------------------ real time
def demo_argv(condition: Condition, scheme: str, duration_s: float, out: Path) -> list[str]:
    """The ``gcs demo`` command line of one real-time run."""
    ctrl = controller_for(condition, scheme, yaw_mode="desired")
    argv = [
        sys.executable, "-m", "gcs", "demo", "--no-offline", "--quiet",
        "--out", str(out),
        "--scheme", ctrl.scheme,
        "--tau", f"{condition.tau:g}",
        "--duration", f"{duration_s:g}",
        "--uplink-delay", f"{condition.true_uplink:g}",
        "--downlink-delay", f"{condition.downlink:g}",
    ]
    if condition.jitter:
        argv += ["--jitter", f"{condition.jitter:g}"]
    if condition.mass_error:
        argv += ["--mass-error", f"{condition.mass_error:g}"]
    if condition.noise_pos:
        argv += ["--noise-pos", f"{condition.noise_pos:g}"]
    if condition.noise_vel:
        argv += ["--sitl-param", f"SIM_NOISE_VEL={condition.noise_vel:g}"]
    if condition.measurement is not None:
        argv += ["--measurement-model", "gps"]
        for k, v in condition.measurement:
            argv += ["--measurement-param", f"{k}={v:g}"]
    if condition.attitude_response != "paper":
        # the condition's first-order lag (attitude_tc_s), as the offline half models it
        response = condition.attitude_response
        response = "ardupilot-first-order" if response == "ardupilot" else response
        argv += ["--attitude-response", response]
    if scheme == "extended":
        argv += ["--estimate-bias", "--measure-delay", "--measurement-filter", f"{EXTENDED_FILTER_HZ:g}"]
        if ctrl.attitude_lag_s > 0:
            argv += ["--attitude-lag", f"{ctrl.attitude_lag_s:g}"]
    if scheme == "robust":
        argv.append("--robust")
    return argv


def run_realtime(condition_name: str, scheme: str, duration_s: float, out: Path,
                 timeout_s: float | None = None) -> dict[str, Any]:
    """Fly one (condition, scheme) pair through the three processes; returns its table row."""
    condition = ALL_CONDITIONS[condition_name]
    run_dir = out / "realtime" / condition.name / scheme
    run_dir.mkdir(parents=True, exist_ok=True)
    argv = demo_argv(condition, scheme, duration_s, run_dir)
    ctrl = controller_for(condition, scheme, yaw_mode="desired")
    row = _base_row(condition, scheme, duration_s, "realtime", ctrl, scheme in ("extended", "robust"), 100.0)
    wall0 = time.perf_counter()
    timeout = timeout_s if timeout_s is not None else duration_s + 120.0
    try:
        proc = subprocess.run(argv, stdin=subprocess.DEVNULL, capture_output=True, text=True, timeout=timeout)
        code = proc.returncode
        tail = (proc.stderr or proc.stdout or "").strip().splitlines()[-1:] or [""]
    except subprocess.TimeoutExpired:
        code, tail = None, ["timed out"]
    wall = time.perf_counter() - wall0
    summary_path = run_dir / "summary.json"
    summary = json.loads(summary_path.read_text()) if summary_path.exists() else {}
    rms = summary.get("rms_position_error_m")
    bounded = bool(summary.get("bounded", False))
    failure = summary.get("failure")
    if not summary:
        failure = f"gcs demo exit code {code}: {tail[0]}"
    row.update(
        horizon_s=summary.get("horizon_s"),
        rms_position_error_m=rms,
        max_position_error_m=summary.get("max_position_error_m"),
        rms_observed_error_m=rms,  # the flight's metric is the ground's view already
        ground_clock_shift_s=None,
        mean_error_x_m=None,
        mean_error_y_m=None,
        mean_error_z_m=None,
        rms_prediction_error_m=summary.get("rms_prediction_error_m"),
        max_tilt_deg=summary.get("max_tilt_deg"),
        bounded=bounded,
        diverged_at_s=summary.get("diverged_at_s"),
        failure=failure,
        tilt_limited=summary.get("tilt_limited"),
        engine=f"gcs demo (exit {code})",
        wall_s=wall,
        out=str(run_dir),
    )
    return row


# ------------------------------------------------------------------ running
def run_pairs(pairs: Sequence[tuple[str, str]], duration_s: float, jobs: int = 2, engine: str = "auto",
              progress: Callable[[int, int, dict], None] | None = None) -> list[dict[str, Any]]:
    """Every (condition, scheme) pair offline over ``jobs`` worker processes; rows in the order of ``pairs``."""
    rows: list[dict[str, Any] | None] = [None] * len(pairs)
    done = 0
    if jobs <= 1 or len(pairs) <= 1:
        for i, (cond, scheme) in enumerate(pairs):
            rows[i] = run_offline(cond, scheme, duration_s, engine)
            done += 1
            if progress is not None:
                progress(done, len(pairs), rows[i])
        return rows  # type: ignore[return-value]
    import multiprocessing

    ctx = multiprocessing.get_context("spawn")  # fresh interpreters: safe with numba and threads
    with ProcessPoolExecutor(max_workers=jobs, mp_context=ctx) as pool:
        futures = {pool.submit(run_offline, cond, scheme, duration_s, engine): i
                   for i, (cond, scheme) in enumerate(pairs)}
        pending = set(futures)
        while pending:
            finished, pending = wait(pending, return_when=FIRST_COMPLETED)
            for fut in finished:
                i = futures[fut]
                rows[i] = fut.result()
                done += 1
                if progress is not None:
                    progress(done, len(pairs), rows[i])
    return rows  # type: ignore[return-value]


# ------------------------------------------------------------------ output
def _cell(row: dict[str, Any] | None, key: str = "rms_position_error_m") -> str:
    if row is None:
        return ""
    if not row.get("bounded"):
        at = row.get("diverged_at_s")
        return "diverged" if at is None else f"diverged at {at:.1f} s"
    v = row.get(key)
    if v is None or not math.isfinite(v):
        return "n/a"
    tilt = row.get("max_tilt_deg")
    text = f"{v * 1000:.3g}"
    if key == "rms_position_error_m" and tilt is not None:
        text += f" / {tilt:.1f}°"
    return text


def markdown_table(rows: Sequence[dict[str, Any]], mode: str = "offline") -> str:
    """The comparison as Markdown: rows = conditions, columns = schemes."""
    conditions = list(dict.fromkeys(r["condition"] for r in rows))
    schemes = [s for s in ALL_SCHEMES if any(r["scheme"] == s for r in rows)]
    cell = {(r["condition"], r["scheme"]): r for r in rows}
    duration = rows[0]["duration_s"] if rows else 0.0
    window_end = min(45.0, duration)
    lines = [
        f"RMS position error over {5:g}-{window_end:g} s [mm] / largest tilt [deg], "
        f"{'offline simulation' if mode == 'offline' else 'three real processes (gcs demo, ground loop 100 Hz)'}, "
        f"{duration:g} s mission; \"diverged at t\" when the flight was unbounded.",
        "",
        "| condition | " + " | ".join(SCHEME_LABELS[s] for s in schemes) + " |",
        "|---|" + "---|" * len(schemes),
    ]
    for c in conditions:
        label = ALL_CONDITIONS[c].label if c in ALL_CONDITIONS else c
        lines.append(f"| {label} | " + " | ".join(_cell(cell.get((c, s))) for s in schemes) + " |")
    if mode == "offline":
        split = [c for c in conditions if ALL_CONDITIONS[c].downlink > 0]
        if split:
            lines += [
                "",
                "With a downlink delay, as the ground station sees it: desired position at the time the "
                "measurement reached the ground (the real-time flight's metric) [mm]; and the time by which "
                "the vehicle flies the mission early on the ground's clock [s]:",
                "",
                "| condition | " + " | ".join(SCHEME_LABELS[s] for s in schemes) + " |",
                "|---|" + "---|" * len(schemes),
            ]
            for c in split:
                cells = []
                for s in schemes:
                    r = cell.get((c, s))
                    text = _cell(r, "rms_observed_error_m")
                    if r is not None and r.get("bounded") and r.get("ground_clock_shift_s") is not None:
                        text += f" (early {r['ground_clock_shift_s']:.3f} s)"
                    cells.append(text)
                lines.append(f"| {ALL_CONDITIONS[c].label} | " + " | ".join(cells) + " |")
        offsets = [r for r in rows if r["scheme"] == "paper" and r.get("mass_error") and r.get("bounded")]
        if offsets:
            lines += ["", "Steady offset of the paper's scheme (mean error over the window, x / y / z) [mm]:", ""]
            for r in offsets:
                lines.append(
                    f"- {ALL_CONDITIONS[r['condition']].label}: {r['mean_error_x_m'] * 1000:.2f} / "
                    f"{r['mean_error_y_m'] * 1000:.2f} / {r['mean_error_z_m'] * 1000:.2f}"
                )
    noisy = sorted({r["noise_pos_m"] for r in rows if r.get("noise_pos_m")})
    if mode == "realtime" and noisy:
        floor = ", ".join(f"{math.sqrt(3) * n * 1000:.1g} mm" for n in noisy)
        lines += ["", "Real-time errors are computed from the telemetry, noise included: position noise of "
                  f"{', '.join(f'{n * 100:g} cm' for n in noisy)} per axis alone gives {floor} RMS."]
    if "extended" in schemes:
        lines += [
            "",
            f"`paper + additions` = `--estimate-bias --measure-delay --measurement-filter {EXTENDED_FILTER_HZ:g}` "
            "(+ `--attitude-lag 0.15` with the ArduPilot response).  The ground time-stamps telemetry by its "
            "arrival, as `gcs fly` does.",
        ]
    if any(r.get("measurement") for r in rows):
        lines += ["", "With the measurement model the errors are against the vehicle's true position (offline)"
                  if mode == "offline" else "With the measurement model the errors are against what the "
                  "vehicle reported (its estimator's LOCAL_POSITION_NED: the ground station has nothing else)"]
    return "\n".join(lines) + "\n"


def write_csv(rows: Sequence[dict[str, Any]], path: Path) -> None:
    """compare.csv: one row per (condition, scheme), :data:`FIELDS`."""
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=FIELDS, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow({k: ("" if r.get(k) is None else r.get(k)) for k in FIELDS})


def plot(rows: Sequence[dict[str, Any]], path: Path, title: str) -> None:
    """compare.png: grouped bars of RMS error per condition and scheme (log scale); diverged runs marked."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    conditions = list(dict.fromkeys(r["condition"] for r in rows))
    schemes = [s for s in ALL_SCHEMES if any(r["scheme"] == s for r in rows)]
    cell = {(r["condition"], r["scheme"]): r for r in rows}
    finite = [r[k] * 1000 for r in rows for k in ("rms_position_error_m", "rms_observed_error_m")
              if r.get("bounded") and r.get(k) and math.isfinite(r[k])]
    top = max(finite) * 3 if finite else 1.0
    bottom = max(min(finite) / 3, top * 1e-6) if finite else 1e-3
    fig, ax = plt.subplots(figsize=(max(8.0, 1.1 * len(conditions) + 3), 5.5))
    width = 0.8 / max(1, len(schemes))
    x = np.arange(len(conditions))
    labelled: set[str] = set()
    for j, s in enumerate(schemes):
        vals, hatch_x = [], []
        for i, c in enumerate(conditions):
            r = cell.get((c, s))
            v = r["rms_position_error_m"] * 1000 if r and r.get("bounded") and r.get("rms_position_error_m") else None
            if v is None or not math.isfinite(v):
                vals.append(0.0)
                if r is not None:
                    hatch_x.append(i)
            else:
                vals.append(max(v, bottom))
        pos = x - 0.4 + width * (j + 0.5)
        bars = ax.bar(pos, vals, width, label=SCHEME_LABELS[s])
        for i, c in enumerate(conditions):  # with a downlink delay: the error as the ground sees it
            r = cell.get((c, s))
            if (r and r.get("mode") == "offline" and r.get("bounded") and r.get("downlink_delay_s")
                    and r.get("rms_observed_error_m")):
                seen = r["rms_observed_error_m"] * 1000
                if math.isfinite(seen):
                    ax.plot(pos[i], max(seen, bottom), "kD", markersize=5,
                            label="as the ground sees it" if "seen" not in labelled else None)
                    labelled.add("seen")
        for i in hatch_x:
            ax.bar(pos[i], top, width, bottom=bottom, color="none", edgecolor=bars.patches[0].get_facecolor(),
                   hatch="xx", linewidth=0.8)
            ax.text(pos[i], bottom * 1.3, "×", ha="center", va="bottom", fontsize=9)
    ax.set_yscale("log")
    ax.set_ylim(bottom, top)
    ax.set_xticks(x)
    ax.set_xticklabels(conditions, rotation=30, ha="right")
    ax.set_ylabel("RMS position error [mm] (log)")
    ax.set_title(title + "  (hatched: diverged)")
    ax.grid(True, axis="y", which="both", alpha=0.3)
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_outputs(rows: Sequence[dict[str, Any]], out: Path, mode: str, command: str) -> list[str]:
    """compare{,_realtime}.{md,csv,json,png} in ``out``; returns the file names."""
    from gcs.report.results import write_json

    stem = "compare" if mode == "offline" else "compare_realtime"
    out.mkdir(parents=True, exist_ok=True)
    table = markdown_table(rows, mode)
    (out / f"{stem}.md").write_text(f"# gcs compare ({mode})\n\n`{command}`\n\n" + table)
    write_csv(rows, out / f"{stem}.csv")
    write_json(out / f"{stem}.json", {
        "mode": mode,
        "command": command,
        "conditions": {c: asdict(ALL_CONDITIONS[c]) for c in dict.fromkeys(r["condition"] for r in rows)},
        "extended": {"estimate_bias": True, "measure_delay": True, "measurement_filter_hz": EXTENDED_FILTER_HZ,
                     "attitude_lag_s": "the attitude response's time constant"},
        "rows": list(rows),
    })
    files = [f"{stem}.md", f"{stem}.csv", f"{stem}.json"]
    try:
        plot(rows, out / f"{stem}.png", f"gcs compare ({mode})")
        files.append(f"{stem}.png")
    except ImportError:  # pragma: no cover - matplotlib missing
        pass
    return files


# ------------------------------------------------------------------ command line
def _names(text: str | None, known: Sequence[str], what: str) -> list[str]:
    if text is None:
        return list(known)
    names = [v.strip() for v in text.split(",") if v.strip()]
    if not names:
        raise ConfigError(f"--{what} is empty")
    bad = [n for n in names if n not in known]
    if bad:
        raise ConfigError(f"unknown {what} {', '.join(bad)}; choose from {', '.join(known)}")
    return list(dict.fromkeys(names))


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register ``gcs compare``."""
    from gcs.config import positive_float

    p = sub.add_parser(
        "compare",
        help="schemes (paper, paper + additions, fsa, none) against delay mismatch, up/down delays, jitter, "
        "mass error, noise and an autopilot's attitude response: Markdown table and plot",
        description="Runs the paper's mission for every scheme under every condition (offline by default; "
        "--realtime flies a subset through the three real processes) and writes compare.md, compare.csv, "
        "compare.json and compare.png.  Conditions: "
        + "; ".join(f"{c.name}: {c.label}" for c in _CONDITION_LIST) + ".",
    )
    p.add_argument("--study", choices=tuple(STUDIES), default="robustness",
                   help="robustness (the conditions above) or noise (white position noise 0 to 10 mm, velocity "
                   "noise, a GPS random walk and the GPS + IMU + estimator model: "
                   + "; ".join(f"{c.name}: {c.label}" for c in NOISE_STUDY)
                   + "; schemes paper,fsa,robust; docs/measurement-model.md) (default robustness)")
    p.add_argument("--duration", type=positive_float, default=50.0, help="mission length [s] (default 50)")
    p.add_argument("--out", metavar="DIR", default="runs/compare", help="output directory (default runs/compare)")
    p.add_argument("--conditions", default=None,
                   help="comma-separated conditions (default: all offline; nominal,mass+20,updown,ardupilot "
                   "with --realtime)")
    p.add_argument("--schemes", default=None, help=f"comma-separated schemes: {', '.join(ALL_SCHEMES)} "
                   f"(default {','.join(COMPARE_SCHEMES)}; with --study noise paper,fsa,robust)")
    p.add_argument("--jobs", type=int, default=2, help="offline worker processes (default 2)")
    p.add_argument("--engine", choices=("auto", "fast", "reference"), default="auto",
                   help="offline engine: auto (compiled twin where it models the run, else the reference "
                   "path), fast, reference (default auto)")
    p.add_argument("--realtime", action="store_true",
                   help="fly through sitl_vehicle + link + gcs fly (gcs demo), one run after the other")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    return p


def cmd_compare(args: argparse.Namespace) -> int:
    """``gcs compare``."""
    study, study_schemes = STUDIES[getattr(args, "study", "robustness")]
    names = [c.name for c in study]
    default_conditions = [c.name for c in study if c.realtime] if args.realtime else names
    conditions = _names(args.conditions, names, "conditions") if args.conditions else default_conditions
    schemes = _names(args.schemes or ",".join(study_schemes), ALL_SCHEMES, "schemes")
    if args.jobs < 1:
        raise ConfigError(f"--jobs must be >= 1, got {args.jobs}")
    for c in conditions:  # refuse unstable configurations before anything runs
        for s in schemes:
            controller_for(ALL_CONDITIONS[c], s)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    pairs = [(c, s) for c in conditions for s in schemes]
    command = "python -m gcs " + " ".join(sys.argv[1:]) if sys.argv[1:2] == ["compare"] else "python -m gcs compare"

    def report(done: int, total: int, row: dict) -> None:
        if not args.quiet:
            state = _cell(row)
            print(f"compare: {done}/{total} {row['condition']} {row['scheme']}: {state} "
                  f"({row['engine']}, {row['wall_s']:.1f} s)", file=sys.stderr, flush=True)

    wall0 = time.perf_counter()
    if args.realtime:
        rows = []
        for i, (c, s) in enumerate(pairs, start=1):
            rows.append(run_realtime(c, s, args.duration, out))
            report(i, len(pairs), rows[-1])
        mode = "realtime"
    else:
        rows = run_pairs(pairs, args.duration, args.jobs, args.engine, report)
        mode = "offline"
    files = write_outputs(rows, out, mode, command)
    print(markdown_table(rows, mode), end="")
    print(f"compare: {len(rows)} runs in {time.perf_counter() - wall0:.0f} s -> {out}/ ({', '.join(files)})")
    return 0

