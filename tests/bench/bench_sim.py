"""Speed benchmark of the offline closed loop (run it from the repository root; not collected by pytest).

Usage
-----
::

    python -m tests.bench.bench_sim                 # (a) single missions and (b) 1000 random missions
    python -m tests.bench.bench_sim --n 200         # smaller batch
    python -m tests.bench.bench_sim --skip-batch    # only (a)
    python -m tests.bench.bench_sim --skip-reference --reps 10

(``python tests/bench/bench_sim.py`` works too, with the package installed.)

(a) One 50 s paper mission (tau = 0.1 s, 1 ms RK4, controller at 1 kHz) on the
compiled path (:mod:`gcs.sim.fastsim`), ``--reps`` times: min/median/max of
``sim_wall_s`` and of the whole call (metrics included) and the multiple of
real time; the same for the other schemes and the desired yaw mode; then the
reference scalar path once, with the largest difference between the two
trajectories.  The JIT compile (or cache load) time is reported separately.

(b) ``--n`` randomised 50 s missions (:func:`gcs.sim.batch.random_scenarios`)
through :func:`gcs.sim.batch.simulate_batch` on ``--workers`` processes: total
wall, wall per mission, and the peak resident set size of this process and
of its (largest) worker (``ru_maxrss``).
"""

from __future__ import annotations

import argparse
import resource
import statistics
import sys
import time

import numpy as np

from gcs.control.controller import ControllerConfig
from gcs.sim import fastsim
from gcs.sim.batch import ProgressBar, random_scenarios, simulate_batch
from gcs.sim.offline import SimulationConfig, simulate


def _spread(values: list[float]) -> str:
    return f"min {min(values):.4f} s  median {statistics.median(values):.4f} s  max {max(values):.4f} s"


def bench_single(reps: int, duration: float, reference: bool) -> None:
    """Part (a): single missions on the fast path (and the reference once)."""
    jit = fastsim.warm_up()
    print(f"JIT compile or cache load: {jit:.2f} s (not part of sim_wall_s)")
    cases = [
        ("paper", ControllerConfig(scheme="paper", tau=0.1)),
        ("fsa", ControllerConfig(scheme="fsa", tau=0.1)),
        ("none", ControllerConfig(scheme="none", tau=0.1)),
        ("ideal", ControllerConfig(scheme="ideal", tau=0.1)),
        ("paper, desired yaw", ControllerConfig(scheme="paper", tau=0.1, yaw_mode="desired")),
    ]
    paper_config = None
    paper_fast = None
    for label, ctrl in cases:
        config = SimulationConfig(controller=ctrl, duration_s=duration)
        sims, calls = [], []
        for _ in range(reps):
            t0 = time.perf_counter()
            result = fastsim.simulate(config)
            calls.append(time.perf_counter() - t0)
            sims.append(result.sim_wall_s)
        best = duration / min(sims)
        print(
            f"fast {label:18s} {reps} x {duration:g} s: sim_wall_s {_spread(sims)}; "
            f"whole call median {statistics.median(calls):.4f} s; {best:.0f}-{duration / max(sims):.0f} x real time"
            + ("" if result.metrics.bounded else f" [{result.metrics.failure} at {result.metrics.diverged_at_s} s]")
        )
        if paper_config is None:
            paper_config, paper_fast = config, result
    if reference:
        t0 = time.perf_counter()
        ref = simulate(paper_config)
        wall = time.perf_counter() - t0
        diff = np.max(np.abs(ref.series[:, 1:4] - paper_fast.series[:, 1:4]))
        whole = np.nanmax(np.abs(ref.series - paper_fast.series))
        print(
            f"reference paper {duration:g} s: sim_wall_s {ref.sim_wall_s:.3f} s (whole call {wall:.3f} s), "
            f"{duration / ref.sim_wall_s:.1f} x real time; speed-up {ref.sim_wall_s / statistics.median(sims):.0f} x "
            f"(paper median)"
        )
        print(f"max |fast - reference|: positions {diff:.3g} m, any column {whole:.3g}")


def bench_batch(n: int, workers: int, seed: int, duration: float) -> None:
    """Part (b): n randomised missions through the batch API."""
    configs = random_scenarios(n, seed=seed, duration_s=duration)
    fastsim.warm_up()
    t0 = time.perf_counter()
    rows = simulate_batch(configs, progress=ProgressBar(f"batch {n}"), workers=workers)
    wall = time.perf_counter() - t0
    bounded = sum(bool(r["bounded"]) for r in rows)
    sims = [float(r["sim_wall_s"]) for r in rows]
    own = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    children = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024.0
    print(
        f"batch {n} x {duration:g} s missions on {workers} worker(s): total wall {wall:.1f} s, "
        f"{wall / n:.4f} s per mission ({n * duration / wall:.0f} x real time overall); "
        f"per-mission sim_wall_s {_spread(sims)}; {bounded}/{n} bounded"
    )
    print(f"peak RSS: this process {own:.0f} MiB, largest worker {children:.0f} MiB (ru_maxrss)")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--reps", type=int, default=5, help="repetitions of each single mission (default 5)")
    parser.add_argument("--duration", type=float, default=50.0, help="mission length [s] (default 50)")
    parser.add_argument("--n", type=int, default=1000, help="missions in the batch (default 1000)")
    parser.add_argument("--workers", type=int, default=2, help="batch worker processes (default 2)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the random scenarios (default 0)")
    parser.add_argument("--skip-reference", action="store_true", help="do not run the reference path")
    parser.add_argument("--skip-batch", action="store_true", help="only part (a)")
    args = parser.parse_args()
    bench_single(args.reps, args.duration, not args.skip_reference)
    if not args.skip_batch:
        bench_batch(args.n, args.workers, args.seed, args.duration)
    return 0


if __name__ == "__main__":
    sys.exit(main())
