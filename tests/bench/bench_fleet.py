"""Many vehicles from one ground station (docs/measurements.md, performance, many vehicles).

For each fleet size N runs ``gcs demo --vehicles N`` (one sitl_vehicle process holding N vehicles, N link
processes with tau = 0.1 s uplink, one ``gcs fly`` process flying all N at 100 Hz, each vehicle on its own
copy of the mission shifted east) and prints, per run: vehicles bounded, worst RMS position error, the
ground loop's CPU, setpoint lateness p50/p99/max, late setpoints (computed more than half a period after
their tick) and skipped ticks, the CPU of every process, and peak RSS.

A size "holds" when every vehicle is bounded and flew at >= 99 Hz, the lateness p99 over all setpoints is
under 2 ms (the single-vehicle target), and at most 0.5 % of the setpoints were late (computed more than half
a period after their slot) or skipped (a whole period late).  Zero is not a usable bar on this shared VM: its
15-20 ms stalls stop every process at once and hit every vehicle's slot in them, so the late ticks of a run
come in a few "episodes" (distinct 100 ms windows with any late or skipped tick, also printed) whose number
does not grow with N when the fleet is not the cause.  The largest N that holds in every repetition is
printed last; N = 1 shows the machine's own baseline.

``--realtime`` passes ``--realtime`` to ``gcs demo``, which gives it to all three programs (SCHED_FIFO,
locked memory: link/rtmode.py); the ``rt`` column says which of them ran at SCHED_FIFO to the end (from
summary.json, the SITL's exit line and link_stats.json; ``off`` when none, ``demoted`` when the watchdog
put one back on the normal scheduler).  The load average (1 min) is printed before every run.

    python tests/bench/bench_fleet.py [--sizes 1,4,8,10,12] [--reps 1] [--duration 50] [--realtime]

Not collected by pytest (file name bench_*).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
LATE_FRACTION_LIMIT = 5e-3
P99_LIMIT_MS = 2.0


def stall_episodes(out: Path, rate: float, window_s: float = 0.1) -> int:
    """Distinct ``window_s`` windows in which any vehicle had a late (> half a period) or skipped tick."""
    import numpy as np

    from gcs.flight.mission import FLIGHT_COLUMNS

    late_col = FLIGHT_COLUMNS.index("lateness_ms")
    period = 1.0 / rate
    times = []
    for path in sorted(out.glob("vehicle-*/timeseries.csv")) or [out / "timeseries.csv"]:  # a fleet / one
        data = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
        if len(data) < 2:
            continue
        t = data[:, 0]
        times.append(t[data[:, late_col] > 500.0 * period])
        gaps = np.flatnonzero(np.diff(t) > 1.5 * period)  # a skipped tick leaves a gap in the series
        times.append(t[gaps])
    if not times:
        return 0
    return len(np.unique(np.floor(np.concatenate(times) / window_s)))


def realtime_in_force(summary: dict, out: Path) -> str:
    """Which programs ran at SCHED_FIFO to the end: ``gcs+sitl+link``, ``off``, or with ``demoted``."""
    statuses = {"gcs": summary.get("realtime") or {}}
    for line in (out / "sitl_vehicle.log").read_text().splitlines():
        m = re.search(r"exit: realtime (\{.*\})", line)
        if m:
            statuses["sitl"] = json.loads(m.group(1))
    for stats in sorted(out.glob("link_stats*.json"))[:1]:  # (one link process: its links share the status)
        statuses["link"] = json.loads(stats.read_text()).get("realtime") or {}
    active = [name for name, st in statuses.items() if st.get("active")]
    demoted = [name for name, st in statuses.items() if st.get("demoted")]
    text = "+".join(active) or "off"
    return text + (f" (demoted: {'+'.join(demoted)})" if demoted else "")


def one_run(vehicles: int, duration: float, rate: float, out: Path, realtime: bool = False) -> dict:
    """Fly one fleet (``realtime``: ``gcs demo --realtime``); return its figures."""
    proc = subprocess.run(
        [sys.executable, "-m", "gcs", "demo", "--vehicles", str(vehicles), "--duration", str(duration),
         "--rate", str(rate), "--no-offline", "--quiet", "--out", str(out), *(["--realtime"] if realtime else [])],
        cwd=ROOT, capture_output=True, text=True, timeout=duration + 120 + 10 * vehicles,
    )
    path = out / "summary.json"
    if not path.exists():
        return {"vehicles": vehicles, "exit": proc.returncode, "error": (proc.stderr or proc.stdout)[-400:]}
    summary = json.loads(path.read_text())
    cpu = summary.get("cpu_percent", {})
    links = [v for k, v in cpu.items() if k.startswith("link") and v is not None]
    sitl_late = []
    for line in (out / "sitl_vehicle.log").read_text().splitlines():
        m = re.search(r"exit: .*p99=([\d.]+)ms max=([\d.]+)ms", line)
        if m:
            sitl_late.append((float(m.group(1)), float(m.group(2))))
    per = summary.get("per_vehicle") or [summary]  # one vehicle: the demo's single-flight summary
    setpoints = sum((v.get("achieved_rate_hz") or 0) * duration for v in per) or 1.0
    late_fraction = (summary.get("late_ticks", 0) + summary.get("skipped_ticks", 0)) / setpoints
    rss = summary.get("peak_rss_mib", {})
    result = {
        "vehicles": vehicles,
        "rt": realtime_in_force(summary, out).replace(" ", "_"),
        "exit": proc.returncode,
        "bounded": sum(1 for v in per if v.get("bounded")),
        "worst_rms_mm": max((v.get("rms_position_error_m") or float("nan")) for v in per) * 1000,
        "min_rate_hz": min((v.get("achieved_rate_hz") or 0 for v in per), default=0.0),
        "gcs_loop_cpu": summary.get("loop_cpu_percent"),
        "p50": summary["lateness_ms"]["p50"],
        "p99": summary["lateness_ms"]["p99"],
        "max": summary["lateness_ms"]["max"],
        "late": summary.get("late_ticks"),
        "late_fraction": late_fraction,
        "skipped": summary.get("skipped_ticks"),
        "episodes": stall_episodes(out, rate),
        "sitl_cpu": cpu.get("sitl_vehicle"),
        "sitl_step_p99_max": max((p for p, _ in sitl_late), default=None),
        "sitl_step_max": max((m for _, m in sitl_late), default=None),
        "links_cpu_total": sum(links),
        "gcs_cpu": cpu.get("gcs"),
        "rss_gcs": rss.get("gcs"),
        "rss_sitl": rss.get("sitl_vehicle"),
    }
    result["holds"] = (
        proc.returncode == 0 and result["bounded"] == vehicles and result["min_rate_hz"] >= 0.99 * rate
        and late_fraction <= LATE_FRACTION_LIMIT and result["p99"] < P99_LIMIT_MS
    )
    return result


def _fmt(v: object) -> str:
    if isinstance(v, float):
        return f"{v:.2f}" if abs(v) >= 0.01 or v == 0 else f"{v:.1e}"
    return "-" if v is None else str(v)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="1,4,8,10,12", help="fleet sizes, comma-separated")
    parser.add_argument("--reps", type=int, default=1)
    parser.add_argument("--duration", type=float, default=50.0)
    parser.add_argument("--rate", type=float, default=100.0)
    parser.add_argument("--keep", type=Path, default=None, help="keep the run directories here")
    parser.add_argument("--realtime", action="store_true",
                        help="gcs demo --realtime: the three programs at SCHED_FIFO with locked memory")
    args = parser.parse_args()
    sizes = [int(s) for s in args.sizes.split(",") if s]
    keys = ("vehicles", "rt", "holds", "bounded", "worst_rms_mm", "min_rate_hz", "gcs_loop_cpu", "p50", "p99", "max",
            "late", "skipped", "late_fraction", "episodes", "sitl_cpu", "sitl_step_p99_max", "sitl_step_max",
            "links_cpu_total", "gcs_cpu", "rss_gcs", "rss_sitl", "exit")
    print(" ".join(keys), flush=True)
    held: dict[int, bool] = {}
    with tempfile.TemporaryDirectory() as tmp:
        base = args.keep or Path(tmp)
        for n in sizes:
            for rep in range(args.reps):
                print(f"# load average {os.getloadavg()[0]:.2f} before N = {n}, run {rep + 1}", flush=True)
                result = one_run(n, args.duration, args.rate, base / f"fleet{n}-{rep}", args.realtime)
                if "error" in result:
                    print(f"{n} failed (exit {result['exit']}): {result['error']}", flush=True)
                    held[n] = False
                    continue
                print(" ".join(_fmt(result[k]) for k in keys), flush=True)
                held[n] = held.get(n, True) and result["holds"]
    holding = [n for n in sizes if held.get(n)]
    print(f"largest fleet that holds at {args.rate:g} Hz{' with --realtime' if args.realtime else ''}: "
          f"{max(holding) if holding else 'none'} (sizes tried {sizes}, {args.reps} run(s) each, "
          f"{args.duration:g} s; load average {os.getloadavg()[0]:.2f} at the end)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
