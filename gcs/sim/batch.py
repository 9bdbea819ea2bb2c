"""Batch studies on the compiled closed loop (:mod:`gcs.sim.fastsim`).

* :func:`simulate_batch` runs many :class:`~gcs.sim.offline.SimulationConfig`
  scenarios, one compiled run each, over a pool of worker processes;
* :func:`random_scenarios` draws a Monte-Carlo set: tau, gains (kept
  Lemma 3-stable), mass error, delay mismatch, vehicle origin, noise;
* :func:`markdown_summary`, :func:`write_csv` and :func:`plot_monte_carlo`
  turn the rows into a table, a CSV file and a figure.

``gcs sweep --batch N`` is the command-line front end (:mod:`gcs.sim.sweep`).
"""

from __future__ import annotations

import csv
import math
import multiprocessing
import os
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from gcs.control.backstepping import BacksteppingGains
from gcs.control.controller import SCHEMES, YAW_MODES, ControllerConfig
from gcs.control.stability import LEMMA3_LIMIT, paper_predictor_gain
from gcs.control.trajectory import LemniscateMission
from gcs.sim.offline import SimulationConfig, SimulationResult

#: Columns of one batch row (CSV order).
BATCH_FIELDS = (
    "index",
    "scheme",
    "yaw_mode",
    "tau_s",
    "actual_tau_s",
    "tau_mismatch",
    "downlink_delay_s",
    "mass_error",
    "noise_pos_m",
    "noise_vel_m_s",
    "jitter_s",
    "measure_delay",
    "estimate_bias",
    "seed",
    "origin_x_m",
    "origin_y_m",
    "origin_psi_rad",
    "k",
    "b",
    "c",
    "duration_s",
    "control_rate_hz",
    "rms_position_error_m",
    "max_position_error_m",
    "rms_yaw_error_rad",
    "rms_prediction_error_m",
    "max_tilt_deg",
    "bounded",
    "diverged_at_s",
    "failure",
    "tilt_limited",
    "thrust_limited",
    "assumption5_violations",
    "sim_wall_s",
)

ProgressFn = Callable[[int, int], None]


class ProgressBar:
    """``done/total`` progress on stderr: a redrawn bar on a terminal, a line every 10 % otherwise.

    Parameters
    ----------
    label : str
    stream : file, optional
        Default ``sys.stderr``.
    """

    def __init__(self, label: str, stream: Any = None) -> None:
        self.label = label
        self.stream = stream if stream is not None else sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.t0 = time.perf_counter()
        self._last_decile = -1

    def __call__(self, done: int, total: int) -> None:
        frac = done / total if total else 1.0
        elapsed = time.perf_counter() - self.t0
        eta = elapsed / frac - elapsed if frac > 0 else float("nan")
        text = f"{self.label} [{'#' * int(frac * 30):<30}] {done}/{total} {elapsed:6.1f} s"
        if done < total and math.isfinite(eta):
            text += f" (eta {eta:.0f} s)"
        if self.tty:
            self.stream.write("\r" + text + ("\n" if done >= total else ""))
            self.stream.flush()
        else:
            decile = int(frac * 10)
            if decile != self._last_decile or done >= total:
                self._last_decile = decile
                self.stream.write(text + "\n")
                self.stream.flush()


def _gains_text(values: Sequence[float]) -> str:
    return ";".join(f"{v:.6g}" for v in values)


def result_row(result: SimulationResult, index: int = 0) -> dict[str, Any]:
    """One flat, CSV-ready row (:data:`BATCH_FIELDS`) describing a run and its metrics."""
    cfg = result.config
    ctrl = cfg.controller
    m = result.metrics
    tau = ctrl.tau
    actual = cfg.plant_delay_s
    return {
        "index": index,
        "scheme": ctrl.scheme,
        "yaw_mode": ctrl.yaw_mode,
        "tau_s": tau,
        "actual_tau_s": actual,
        "tau_mismatch": (actual / tau - 1.0) if tau > 0 and ctrl.scheme != "ideal" else 0.0,
        "downlink_delay_s": cfg.downlink_delay_s,
        "mass_error": cfg.mass_error,
        "noise_pos_m": cfg.noise_pos_m,
        "noise_vel_m_s": cfg.noise_vel_m_s,
        "jitter_s": cfg.jitter_s,
        "measure_delay": cfg.measure_delay,
        "estimate_bias": ctrl.estimate_bias,
        "seed": cfg.seed,
        "origin_x_m": cfg.mission.origin[0],
        "origin_y_m": cfg.mission.origin[1],
        "origin_psi_rad": cfg.mission.origin[2],
        "k": _gains_text(ctrl.resolved_predictor_gains),
        "b": _gains_text(ctrl.gains.b),
        "c": _gains_text(ctrl.gains.c),
        "duration_s": cfg.duration_s,
        "control_rate_hz": cfg.control_rate_hz,
        "rms_position_error_m": m.rms_position_error_m,
        "max_position_error_m": m.max_position_error_m,
        "rms_yaw_error_rad": m.rms_yaw_error_rad,
        "rms_prediction_error_m": m.rms_prediction_error_m,
        "max_tilt_deg": m.max_tilt_deg,
        "bounded": m.bounded,
        "diverged_at_s": m.diverged_at_s,
        "failure": m.failure,
        "tilt_limited": result.counters["tilt_limited"],
        "thrust_limited": result.counters["thrust_limited"],
        "assumption5_violations": result.counters["assumption5_violations"],
        "sim_wall_s": result.sim_wall_s,
    }


def _run_chunk(chunk: list[tuple[int, SimulationConfig]], keep_series: bool) -> list[tuple[int, Any]]:
    """Worker: run a few configurations on the compiled path."""
    from gcs.sim import fastsim

    out = []
    for index, config in chunk:
        result = fastsim.simulate(config)
        out.append((index, result if keep_series else result_row(result, index)))
    return out


def _pool_context() -> multiprocessing.context.BaseContext:
    # fork: the workers inherit the compiled kernel (no cache load, no recompilation)
    if "fork" in multiprocessing.get_all_start_methods():
        return multiprocessing.get_context("fork")
    return multiprocessing.get_context()


def simulate_batch(
    configs: Sequence[SimulationConfig],
    progress: ProgressFn | None = None,
    workers: int = 2,
    keep_series: bool = False,
) -> list[dict[str, Any]] | list[SimulationResult]:
    """Run every configuration on the compiled path (:func:`gcs.sim.fastsim.simulate`).

    Parameters
    ----------
    configs : sequence of SimulationConfig
    progress : callable, optional
        Called as ``progress(done, total)`` after each finished chunk (e.g. :class:`ProgressBar`).
    workers : int
        Worker processes (1: everything in this process).  The kernel is
        compiled (or loaded from numba's cache) here first, so that forked
        workers start with it.
    keep_series : bool
        Return full :class:`~gcs.sim.offline.SimulationResult` objects (time series
        included: 50 s at 1 kHz is 8 MB each) instead of metric rows.

    Returns
    -------
    list
        One entry per configuration, in order: a :func:`result_row` dict
        (``index`` = position in ``configs``), or a SimulationResult.
    """
    from gcs.sim import fastsim

    fastsim.warm_up()
    items = list(enumerate(configs))
    total = len(items)
    results: list[Any] = [None] * total
    if progress is not None:
        progress(0, total)
    workers = max(1, min(int(workers), total)) if total else 1
    if workers == 1:
        for n, item in enumerate(items, start=1):
            for index, value in _run_chunk([item], keep_series):
                results[index] = value
            if progress is not None:
                progress(n, total)
        return results
    size = max(1, min(16, total // (workers * 8)))
    chunks = [items[i : i + size] for i in range(0, total, size)]
    done = 0
    with ProcessPoolExecutor(max_workers=workers, mp_context=_pool_context()) as pool:
        pending = {pool.submit(_run_chunk, chunk, keep_series) for chunk in chunks}
        while pending:
            finished, pending = wait(pending, return_when=FIRST_COMPLETED)
            for fut in finished:
                for index, value in fut.result():
                    results[index] = value
                    done += 1
            if progress is not None:
                progress(done, total)
    return results


def random_scenarios(
    n: int,
    seed: int = 0,
    duration_s: float = 50.0,
    schemes: Sequence[str] = ("paper",),
    yaw_mode: str = "paper",
    control_rate_hz: float = 1000.0,
    tau_range: tuple[float, float] = (0.02, 0.5),
    gain_spread: float = 0.25,
    predictor_gain_range: tuple[float, float] = (0.6, 1.6),
    mass_error_max: float = 0.2,
    tau_mismatch_max: float = 0.2,
    origin_max: tuple[float, float, float] = (2.0, 2.0, math.pi / 2),
    noise_pos_max_m: float = 1e-4,
    noise_vel_max_m_s: float = 1e-4,
    estimate_bias: bool = False,
) -> list[SimulationConfig]:
    """A reproducible Monte-Carlo set of scenarios (uniform draws, numpy ``default_rng(seed)``).

    Parameters
    ----------
    n : int
        Number of scenarios.
    seed : int
        Seed of the draws (each scenario also gets its own noise seed).
    duration_s, control_rate_hz : float
        Mission length and ground-loop rate of every scenario.
    schemes : sequence of str
        Scenario i uses ``schemes[i % len(schemes)]``.
    yaw_mode : str
    tau_range : (float, float)
        The known delay tau [s] (the range the project targets: 0.02 to 0.5 s).
    gain_spread : float
        Each b_i, c_i of eq. (15) is the paper's value (2, 5) times U(1 - spread, 1 + spread)
        (positive, so Lemma 6 holds).
    predictor_gain_range : (float, float)
        Each k_i of eq. (7) is e^-1/tau times U(lo, hi); Lemma 3 needs tau k_i < pi/2, i.e.
        hi < e pi / 2 = 4.27 (checked).
    mass_error_max : float
        True mass = nominal (1 + U(-max, max)).
    tau_mismatch_max : float
        Actual (plant) delay = tau (1 + U(-max, max)).
    origin_max : (float, float, float)
        The vehicle's start and the whole mission are shifted by U(-max, max) in x, y [m] and
        heading [rad] (the initial condition).
    noise_pos_max_m, noise_vel_max_m_s : float
        Measurement-noise standard deviations U(0, max).
    estimate_bias : bool
        Use the bias-estimating predictor (beyond the paper; ``paper`` scheme only).

    Returns
    -------
    list of SimulationConfig
    """
    for s in schemes:
        if s not in SCHEMES:
            raise ValueError(f"unknown scheme {s!r}; choose from {', '.join(SCHEMES)}")
    if yaw_mode not in YAW_MODES:
        raise ValueError(f"unknown yaw mode {yaw_mode!r}")
    lo_k, hi_k = predictor_gain_range
    if not (0 < lo_k <= hi_k and hi_k * math.exp(-1.0) < LEMMA3_LIMIT):
        raise ValueError(f"predictor gain factors {predictor_gain_range} break Lemma 3 (need 0 < lo <= hi < e pi/2)")
    if not 0 <= gain_spread < 1:
        raise ValueError(f"gain spread must be in [0, 1), got {gain_spread}")
    if not 0 < tau_range[0] <= tau_range[1]:
        raise ValueError(f"tau range must be positive, got {tau_range}")
    rng = np.random.default_rng(seed)
    base = LemniscateMission()
    out = []
    for i in range(n):
        tau = float(rng.uniform(*tau_range))
        k = tuple(float(v) for v in paper_predictor_gain(tau) * rng.uniform(lo_k, hi_k, 8))
        b = tuple(float(v) for v in 2.0 * rng.uniform(1 - gain_spread, 1 + gain_spread, 8))
        c = tuple(float(v) for v in 5.0 * rng.uniform(1 - gain_spread, 1 + gain_spread, 8))
        mass_error = float(rng.uniform(-mass_error_max, mass_error_max))
        actual = tau * (1.0 + float(rng.uniform(-tau_mismatch_max, tau_mismatch_max)))
        origin = tuple(float(rng.uniform(-m, m)) for m in origin_max)
        noise_pos = float(rng.uniform(0.0, noise_pos_max_m))
        noise_vel = float(rng.uniform(0.0, noise_vel_max_m_s))
        noise_seed = int(rng.integers(0, 2**31 - 1))
        scheme = schemes[i % len(schemes)]
        ctrl = ControllerConfig(
            scheme=scheme,
            tau=tau,
            predictor_gains=k,
            gains=BacksteppingGains(b, c),
            yaw_mode=yaw_mode,
            estimate_bias=estimate_bias,
        )
        out.append(
            SimulationConfig(
                controller=ctrl,
                mission=replace(base, origin=origin),
                duration_s=duration_s,
                control_rate_hz=control_rate_hz,
                uplink_delay_s=actual,
                mass_error=mass_error,
                noise_pos_m=noise_pos,
                noise_vel_m_s=noise_vel,
                seed=noise_seed,
            )
        )
    return out


def write_csv(rows: Sequence[Mapping[str, Any]], path: str | Path, fields: Sequence[str] = BATCH_FIELDS) -> Path:
    """Write rows as CSV with the given columns (missing values empty)."""
    path = Path(path)
    with path.open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(fields), extrasaction="ignore")
        writer.writeheader()
        writer.writerows(rows)
    return path


def _finite(values: Sequence[Any]) -> np.ndarray:
    arr = np.array([np.nan if v is None else float(v) for v in values], dtype=float)
    return arr[np.isfinite(arr)]


def markdown_summary(
    rows: Sequence[Mapping[str, Any]], tau_bins: Sequence[float] = (0.02, 0.1, 0.2, 0.3, 0.4, 0.5)
) -> str:
    """Monte-Carlo summary as Markdown: per scheme, and per tau bin, bounded share and RMS error percentiles."""

    def line(label: str, sel: list[Mapping[str, Any]]) -> str:
        n = len(sel)
        bounded = [r for r in sel if r["bounded"]]
        rms = _finite([r["rms_position_error_m"] for r in bounded]) * 1e3
        pred = _finite([r["rms_prediction_error_m"] for r in bounded]) * 1e3
        wall = _finite([r["sim_wall_s"] for r in sel])
        if rms.size:
            p50, p90, worst = np.percentile(rms, 50), np.percentile(rms, 90), rms.max()
            stats = f"{p50:.3g} | {p90:.3g} | {worst:.3g}"
        else:
            stats = "- | - | -"
        pstat = f"{np.median(pred):.3g}" if pred.size else "-"
        w = f"{np.mean(wall):.3f}" if wall.size else "-"
        share = 100.0 * len(bounded) / n if n else 0.0
        return f"| {label} | {n} | {len(bounded)} ({share:.0f} %) | {stats} | {pstat} | {w} |"

    head = (
        "| scenarios | n | bounded | RMS error p50 [mm] | p90 [mm] | max [mm] | prediction RMS p50 [mm] | "
        "sim wall mean [s] |\n|---|---|---|---|---|---|---|---|"
    )
    lines = ["### By scheme", "", head]
    schemes = list(dict.fromkeys(r["scheme"] for r in rows))
    for s in schemes:
        lines.append(line(s, [r for r in rows if r["scheme"] == s]))
    lines += ["", "### By tau", "", head]
    edges = list(tau_bins)
    for lo, hi in zip(edges[:-1], edges[1:]):
        last = hi == edges[-1]
        sel = [r for r in rows if lo <= r["tau_s"] < hi or (last and r["tau_s"] == hi)]
        if sel:
            for s in schemes:
                sub = [r for r in sel if r["scheme"] == s]
                if sub:
                    lines.append(line(f"{s}, tau {lo:g}-{hi:g} s", sub))
    failures: dict[str, int] = {}
    for r in rows:
        if not r["bounded"]:
            key = str(r["failure"]).split(" at ")[0]
            failures[key] = failures.get(key, 0) + 1
    lines += [""]
    if failures:
        lines.append("Unbounded runs: " + ", ".join(f"{k}: {v}" for k, v in sorted(failures.items())) + ".")
    lines.append(
        "RMS position error over 5-45 s of the bounded runs. Each scenario draws tau, the gains of eqs. (7) and (15) "
        "(Lemma 3-stable), the mass error, the actual-delay mismatch, the vehicle origin and the noise."
    )
    return "\n".join(lines) + "\n"


def plot_monte_carlo(rows: Sequence[Mapping[str, Any]], path: str | Path) -> Path:
    """Monte-Carlo figure: RMS error against tau (scatter, unbounded as x) and its distribution (histogram)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = Path(path)
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4.2))
    schemes = list(dict.fromkeys(r["scheme"] for r in rows))
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    finite_all = _finite([r["rms_position_error_m"] for r in rows if r["bounded"]]) * 1e3
    top = finite_all.max() * 2 if finite_all.size else 1.0
    positive = finite_all[finite_all > 0]
    bins = np.logspace(np.log10(positive.min()), np.log10(positive.max()) + 1e-9, 40) if positive.size else 10
    for i, s in enumerate(schemes):
        color = colors[i % len(colors)]
        sel = [r for r in rows if r["scheme"] == s]
        ok = [r for r in sel if r["bounded"] and r["rms_position_error_m"] is not None]
        ok = [r for r in ok if math.isfinite(float(r["rms_position_error_m"]))]
        bad = [r for r in sel if r not in ok]
        ax1.scatter(
            [r["tau_s"] for r in ok],
            [float(r["rms_position_error_m"]) * 1e3 for r in ok],
            s=8,
            alpha=0.6,
            color=color,
            label=f"{s} ({len(ok)} bounded)",
        )
        if bad:
            ax1.scatter(
                [r["tau_s"] for r in bad],
                [top] * len(bad),
                marker="x",
                color=color,
                label=f"{s} unbounded ({len(bad)})",
            )
        vals = np.array([float(r["rms_position_error_m"]) * 1e3 for r in ok])
        vals = vals[vals > 0]
        if vals.size:
            ax2.hist(vals, bins=bins, alpha=0.5, color=color, label=s)
    ax1.set_yscale("log")
    ax1.set_xlabel("tau [s]")
    ax1.set_ylabel("RMS position error 5-45 s [mm]")
    ax1.set_title("Monte Carlo: RMS error against tau")
    ax1.grid(True, which="both", alpha=0.3)
    ax1.legend(fontsize=8)
    ax2.set_xscale("log")
    ax2.set_xlabel("RMS position error [mm]")
    ax2.set_ylabel("scenarios")
    ax2.set_title(f"Distribution ({len(rows)} scenarios)")
    ax2.grid(True, which="both", alpha=0.3)
    if ax2.get_legend_handles_labels()[0]:
        ax2.legend(fontsize=8)
    else:
        ax2.text(0.5, 0.5, "no bounded run with a metrics window", ha="center", transform=ax2.transAxes)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def default_workers() -> int:
    """Worker processes to use by default: the CPUs this process may run on, at most 2."""
    try:
        n = len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        n = os.cpu_count() or 1
    return max(1, min(2, n))
