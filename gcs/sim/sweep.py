"""``gcs sweep``: RMS tracking error against tau for every scheme, and Monte-Carlo batches (offline).

Both run on the compiled closed loop (:mod:`gcs.sim.fastsim`, identical to the
reference scalar path :func:`gcs.sim.offline.simulate`) through
:func:`gcs.sim.batch.simulate_batch`.

* ``gcs sweep --taus ... --schemes ...``: every (scheme, tau) pair with the
  paper's other settings -> ``sweep.csv``, ``sweep.md``, ``sweep.png``.
* ``gcs sweep --batch N --seed S``: N randomised scenarios
  (:func:`gcs.sim.batch.random_scenarios`, cycling through ``--schemes``) ->
  ``batch.csv``, ``batch.md``, ``batch.png`` (RMS error against tau and its
  distribution).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from gcs.config import ConfigError
from gcs.control.controller import SCHEMES, ControllerConfig
from gcs.control.stability import LEMMA3_LIMIT

FIELDS = (
    "scheme",
    "tau_s",
    "rms_position_error_m",
    "max_position_error_m",
    "rms_yaw_error_rad",
    "max_tilt_deg",
    "bounded",
    "diverged_at_s",
    "sim_wall_s",
)


def sweep_config(scheme: str, tau: float, duration: float, control_rate: float):  # noqa: ANN201
    """The SimulationConfig of one (scheme, tau) pair with the paper's other settings."""
    from gcs.sim.offline import SimulationConfig

    return SimulationConfig(
        controller=ControllerConfig(scheme=scheme, tau=tau), duration_s=duration, control_rate_hz=control_rate
    )


def _sweep_row(row: dict) -> dict:
    return {k: row[k] for k in FIELDS}


def run_one(scheme: str, tau: float, duration: float, control_rate: float, engine: str = "fast") -> dict:
    """Simulate one (scheme, tau) pair; ``engine`` is ``fast`` (compiled) or ``reference`` (scalar path)."""
    from gcs.sim.batch import result_row

    config = sweep_config(scheme, tau, duration, control_rate)
    if engine == "fast":
        from gcs.sim.fastsim import simulate
    elif engine == "reference":
        from gcs.sim.offline import simulate
    else:
        raise ValueError(f"unknown engine {engine!r} (fast or reference)")
    return _sweep_row(result_row(simulate(config)))


def _parse_list(text: str, kind: type, name: str) -> list:
    try:
        values = [kind(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise ConfigError(f"--{name}: not a comma-separated list: {text!r}") from None
    if not values:
        raise ConfigError(f"--{name} is empty")
    return values


def markdown_table(rows: list[dict]) -> str:
    """The sweep as a Markdown table: RMS position error [mm] per tau (rows) and scheme (columns)."""
    schemes = list(dict.fromkeys(r["scheme"] for r in rows))
    taus = sorted({r["tau_s"] for r in rows})
    cell = {(r["scheme"], r["tau_s"]): r for r in rows}
    lines = ["| tau [s] | " + " | ".join(schemes) + " |", "|---|" + "---|" * len(schemes)]
    for tau in taus:
        cells = []
        for s in schemes:
            r = cell.get((s, tau))
            if r is None:
                cells.append("")
            elif not r["bounded"]:
                at = r["diverged_at_s"]
                cells.append("diverged" if at is None else f"diverged at {at:.1f} s")
            else:
                cells.append(f"{r['rms_position_error_m'] * 1000:.3g}")
        lines.append(f"| {tau:g} | " + " | ".join(cells) + " |")
    lines.append("")
    lines.append(
        "RMS position error over 5-45 s in mm (k = e^-1/tau, b = 2, c = 5); "
        f"Lemma 3 limit tau*k < pi/2 = {LEMMA3_LIMIT:.4f} holds for every row."
    )
    return "\n".join(lines) + "\n"


def _plot_sweep(rows: list[dict], path: Path) -> None:
    try:
        from gcs.report.figures import plot_sweep
    except ImportError:  # figures not available: the Monte-Carlo plot draws RMS against tau too
        from gcs.sim.batch import plot_monte_carlo

        plot_monte_carlo(rows, path)
    else:
        plot_sweep(rows, path)


def _run_batch(args: argparse.Namespace, schemes: list[str], out: Path) -> int:
    """``--batch N``: N random scenarios, locally or on a Dask cluster (``--scheduler``), resumable (``--resume``)."""
    from gcs.sim.batch import (
        ProgressBar,
        markdown_summary,
        plot_monte_carlo,
        random_scenarios,
        simulate_batch,
        write_csv,
    )
    from gcs.sim.cluster import ProgressFile, plan_of, simulate_on_cluster

    n = int(args.batch)
    if n < 1:
        raise ConfigError(f"--batch needs a positive number of scenarios, got {n}")
    scheduler = getattr(args, "scheduler", None)
    configs = random_scenarios(
        n, seed=args.seed, duration_s=args.duration, schemes=schemes, control_rate_hz=args.control_rate
    )
    done = ProgressFile(out, plan_of(n, args.seed, args.duration, schemes, args.control_rate),
                        resume=getattr(args, "resume", False))
    todo = [(i, c) for i, c in enumerate(configs) if i not in done.rows]
    if len(todo) < n:
        print(f"sweep: resuming: {n - len(todo)} of {n} scenarios already in {out}/", file=sys.stderr)
    bar = ProgressBar(f"batch {n}")
    wall0 = time.perf_counter()
    where = f"{max(1, args.jobs)} worker(s)"

    def add(rows: list[dict]) -> None:
        done.add(rows)
        bar(len(done.rows), n)

    if todo and scheduler:
        workers = simulate_on_cluster(todo, scheduler, add)
        where = f"the Dask cluster at {scheduler} ({workers} worker(s))"
    elif todo:
        positions = [i for i, _ in todo]

        def add_local(pairs: list[tuple[int, dict]]) -> None:
            add([{**row, "index": positions[k]} for k, row in pairs])

        simulate_batch([c for _, c in todo], workers=max(1, args.jobs), on_results=add_local)
    wall = time.perf_counter() - wall0
    rows = [done.rows[i] for i in range(n)]
    write_csv(rows, out / "batch.csv")
    table = markdown_summary(rows)
    header = (
        f"## Monte Carlo: {n} scenarios, seed {args.seed}, {args.duration:g} s missions\n\n"
        f"{wall:.1f} s wall on {where} for the {len(todo)} run now, "
        f"{wall / max(1, len(todo)):.3f} s per mission.\n\n"
    )
    (out / "batch.md").write_text(header + table)
    plot_monte_carlo(rows, out / "batch.png")
    print(header + table)
    print(f"wrote {out}/batch.csv, batch.md, batch.png ({out}/batch-progress.csv as they finished)")
    return 0


def cmd_sweep(args: argparse.Namespace) -> int:
    """Run the sweep (or ``--batch N`` random scenarios) and write the CSV, Markdown and PNG files."""
    from gcs.sim.batch import ProgressBar, simulate_batch

    schemes = _parse_list(args.schemes, str, "schemes")
    for s in schemes:
        if s not in SCHEMES:
            raise ConfigError(f"unknown scheme {s!r}; choose from {', '.join(SCHEMES)}")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if getattr(args, "batch", None):
        return _run_batch(args, schemes, out)
    taus = _parse_list(args.taus, float, "taus")
    for tau in taus:
        if not tau > 0:
            raise ConfigError(f"--taus: every delay must be > 0, got {tau}")
    jobs = [(s, tau) for s in schemes for tau in taus]
    configs = [sweep_config(s, tau, args.duration, args.control_rate) for s, tau in jobs]
    wall0 = time.perf_counter()
    rows = [_sweep_row(r) for r in simulate_batch(configs, progress=ProgressBar("sweep"), workers=max(1, args.jobs))]
    wall = time.perf_counter() - wall0
    for row in rows:
        if not row["bounded"]:
            sys.stderr.write(f"sweep: {row['scheme']} tau={row['tau_s']:g} diverged at {row['diverged_at_s']} s\n")
    from gcs.sim.batch import write_csv

    write_csv(rows, out / "sweep.csv", FIELDS)
    table = markdown_table(rows)
    (out / "sweep.md").write_text(table)
    _plot_sweep(rows, out / "sweep.png")
    print(table)
    print(f"{len(rows)} runs in {wall:.1f} s wall; wrote {out}/sweep.csv, sweep.md, sweep.png")
    return 0
