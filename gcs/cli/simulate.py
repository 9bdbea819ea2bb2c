"""``gcs simulate``: one offline run of the paper's Section 5 mission."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from gcs.cli.options import Progress, simulation_config
from gcs.config import load_toml


def identified_lag(series, columns, delay_s: float, window: tuple[float, float] = (5.0, 45.0)) -> dict | None:  # noqa: ANN001
    """The first-order attitude lag identified from commanded vs flown roll/pitch (or None)."""

    from gcs.control.identification import identify_attitude_lag

    if series.size == 0:
        return None
    col = {n: i for i, n in enumerate(columns)}
    t = series[:, col["t"]]
    m = (t >= window[0]) & (t <= window[1])
    est = identify_attitude_lag(
        t[m], series[m][:, [col["roll_cmd"], col["pitch_cmd"]]], series[m][:, [col["roll"], col["pitch"]]], delay_s
    )
    return None if est is None else est.as_dict()


def choose_engine(config, requested: str, quiet: bool = False):  # noqa: ANN001, ANN201 - (simulate, name)
    """The simulate function for ``--engine`` and its name (``fast`` or ``reference``).

    ``auto`` takes the compiled engine whenever it models the configuration and says in one line why not
    otherwise; the first use on a machine compiles it (a progress line says so), later runs load numba's
    cache.  ``fast`` raises ``ValueError`` (one line) for a configuration it does not model.
    """
    if requested == "reference":
        from gcs.sim.offline import simulate

        return simulate, "reference"
    try:
        from gcs.sim import fastsim

        fastsim.check_modelled(config)
    except (ImportError, NotImplementedError) as exc:
        if requested == "fast":
            raise ValueError(f"--engine fast: {exc}") from None
        if not quiet:
            print(f"gcs: note: the reference engine runs this configuration ({exc})", file=sys.stderr)
        from gcs.sim.offline import simulate

        return simulate, "reference"
    if not quiet and not fastsim.kernel_cached():
        print("gcs: compiling the fast engine (first run on this machine, ~10-20 s; cached for later runs)",
              file=sys.stderr, flush=True)
    return fastsim.simulate, "fast"


#: ``gcs simulate``'s exit code for a run that failed (not bounded), as ``gcs fly``'s.
EXIT_FAILED = 3


def cmd_simulate(args: argparse.Namespace) -> int:
    """``gcs simulate``: one offline run, results into --out; 0 if bounded, 3 if it failed (docs/paper-notes.md C12)."""
    from gcs.report.results import write_figures, write_json, write_series
    from gcs.sim.offline import COLUMNS, config_summary

    toml = load_toml(args.config)
    config = simulation_config(args, toml)
    simulate, engine = choose_engine(config, args.engine, args.quiet)
    out = Path(args.out or "runs/simulate")
    out.mkdir(parents=True, exist_ok=True)
    label = f"simulate {config.controller.scheme} tau={config.controller.tau:g}s"
    result = simulate(config, Progress(label, enabled=not args.quiet))
    summary = config_summary(config)
    summary.update(result.metrics.as_dict())
    summary["sim_wall_s"] = result.sim_wall_s
    summary["identified_attitude_lag"] = identified_lag(result.series, COLUMNS, config.plant_delay_s)
    summary["engine"] = engine
    summary["realtime_factor"] = result.series[-1, 0] / result.sim_wall_s if result.series.size else None
    summary.update(result.counters)
    summary.update(result.estimates)
    write_series(out / "timeseries.csv", result.series, COLUMNS)
    figures = [] if args.no_figures else write_figures(out, result.series, COLUMNS, config.controller.horizon)
    summary["files"] = ["summary.json", "timeseries.csv", *figures]
    write_json(out / "summary.json", summary)
    m = result.metrics
    state = "bounded" if m.bounded else f"NOT bounded: {m.failure}"
    print(
        f"{config.controller.scheme}: tau={config.controller.tau:g} s, RMS position error "
        f"{m.rms_position_error_m * 1000:.3f} mm, max {m.max_position_error_m * 1000:.3f} mm over 5-45 s, "
        f"max tilt {m.max_tilt_deg:.1f} deg, {state}; sim {result.sim_wall_s:.2f} s wall -> {out}/"
    )
    return 0 if m.bounded else EXIT_FAILED
