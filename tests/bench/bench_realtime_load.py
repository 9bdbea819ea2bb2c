"""Real-time mode under load: link precision, GCS tick and SITL step lateness, with and without ``--realtime``.

Usage
-----
::

    python -m tests.bench.bench_realtime_load                 # 3 repetitions of every case (about 15 min)
    python -m tests.bench.bench_realtime_load --reps 1 --link-duration 3 --flight-duration 10

Four cases, in one run: quiet or with a CPU hog on every core, each without and with ``--realtime``.
Per case and repetition:

- **link**: :func:`bench_link.run_once` (tests/bench/bench_link.py) sends ``--rate`` datagrams/s each
  way through a real ``python -m link`` (uplink 100 ms, downlink 50 ms); send times are taken just
  before ``sendto``, arrivals are stamped by the kernel (``SO_TIMESTAMPNS``); the error is the measured
  delay minus the configured one (the worse of the two directions is reported).  The traffic generator
  (this process) runs at SCHED_FIFO priority 40 in *every* case, so that its own stamps are not what is
  measured; the link runs with or without ``--realtime``;
- **flight**: ``gcs demo --duration D --no-offline`` (sitl_vehicle, link and gcs fly as three processes,
  with or without ``--realtime`` for all three): the ground station's tick lateness p99/max
  (summary.json ``lateness_ms``) and the SITL's step lateness p99/max (its exit line).

The hog: one process per core, ``os.nice(10)``, spinning; each ends by itself after a time limit, and
the benchmark stops them at the end of the case.  Printed: one JSON line per repetition, then the table
(median over the repetitions, min..max in brackets).  Not collected by pytest (file name bench_*).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import link.rtmode as rtmode
from tests.bench import bench_link

ROOT = Path(__file__).resolve().parents[2]
#: SCHED_FIFO priority of the traffic generator (below the programs').
GENERATOR_PRIORITY = 40
#: One hog: niced, spinning until its time limit.
HOG = ("import os, sys, time\nos.nice(10)\nend = time.monotonic() + float(sys.argv[1])\n"
       "while time.monotonic() < end:\n    pass\n")
CASES = [("quiet", False), ("quiet", True), ("hog", False), ("hog", True)]


def start_hogs(limit_s: float) -> list[subprocess.Popen]:
    """One niced busy loop per core, each ending by itself after ``limit_s`` seconds."""
    return [subprocess.Popen([sys.executable, "-c", HOG, str(limit_s)]) for _ in range(os.cpu_count() or 1)]


def stop_hogs(hogs: list[subprocess.Popen]) -> None:
    """Stop the hogs (they would end by themselves anyway)."""
    for h in hogs:
        h.terminate()
    for h in hogs:
        h.wait(10)


def link_case(args: argparse.Namespace, realtime: bool) -> dict:
    """One link precision run; the worse direction's error p50/p99/max [ms]."""
    ns = argparse.Namespace(rate=args.rate, duration=args.link_duration, uplink_delay=0.1, downlink_delay=0.05,
                            size=40, mavlink=False, verbose=False, link_args=["--realtime"] if realtime else [])
    status = rtmode.enter(GENERATOR_PRIORITY, lock=False, warn=lambda line: print(f"bench: {line}", file=sys.stderr))
    try:
        r = bench_link.run_once(ns, bench_link.Codec(False, 40))
    finally:
        rtmode.leave()
    flows = [r[name] for name in bench_link.NAMES]
    return {
        "generator_fifo": status.active,
        "link_p50": max(f["p50"] for f in flows),
        "link_p99": max(f["p99"] for f in flows),
        "link_max": max(f["max"] for f in flows),
        "lost": sum(f["lost"] for f in flows),
        "link_cpu": r["link_cpu"],
        "spin_denied": r["scheduler"].get("spin_denied", 0),
    }


def flight_case(args: argparse.Namespace, realtime: bool, out: Path) -> dict:
    """One ``gcs demo`` flight; the ground station's tick and the SITL's step lateness [ms]."""
    cmd = [sys.executable, "-m", "gcs", "demo", "--duration", str(args.flight_duration), "--no-offline", "--quiet",
           "--out", str(out), *(["--realtime"] if realtime else [])]
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=args.flight_duration + 240)
    summary = json.loads((out / "summary.json").read_text())
    sitl_p99 = sitl_max = None
    for line in (out / "sitl_vehicle.log").read_text().splitlines():
        m = re.search(r"exit: .*p99=([\d.]+)ms max=([\d.]+)ms", line)
        if m:
            sitl_p99, sitl_max = float(m.group(1)), float(m.group(2))
    rt = summary.get("realtime") or {}
    return {
        "exit": proc.returncode,
        "gcs_rt_active": rt.get("active"),
        "gcs_p99": summary["lateness_ms"]["p99"],
        "gcs_max": summary["lateness_ms"]["max"],
        "sitl_p99": sitl_p99,
        "sitl_max": sitl_max,
        "late_ticks": summary.get("late_ticks"),
    }


def _cell(rows: list[dict], key: str) -> str:
    vals = [r[key] for r in rows if r.get(key) is not None]
    if not vals:
        return "n/a"
    if len(vals) == 1:
        return f"{vals[0]:.3f}"
    return f"{statistics.median(vals):.3f} [{min(vals):.3f}..{max(vals):.3f}]"


def main(argv: list[str] | None = None) -> int:
    """Run every case ``--reps`` times and print the table."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--reps", type=int, default=3)
    p.add_argument("--rate", type=float, default=2000.0, help="link datagrams/s each way (default 2000)")
    p.add_argument("--link-duration", type=float, default=5.0, help="seconds of link traffic per run (default 5)")
    p.add_argument("--flight-duration", type=float, default=12.0, help="gcs demo --duration per run (default 12)")
    args = p.parse_args(argv)
    print(f"real-time load benchmark: {args.reps} reps, link {args.rate:.0f}/s each way x {args.link_duration:g} s, "
          f"flights of {args.flight_duration:g} s; {os.cpu_count()} cpus, load average "
          f"{os.getloadavg()[0]:.2f} at start", flush=True)
    results: dict[tuple[str, bool], list[dict]] = {c: [] for c in CASES}
    with tempfile.TemporaryDirectory() as tmp:
        for rep in range(args.reps):
            for load, realtime in CASES:
                hogs = start_hogs(args.link_duration + args.flight_duration + 300) if load == "hog" else []
                try:
                    time.sleep(0.5 if hogs else 0.0)
                    row = {"rep": rep, "load": load, "realtime": realtime}
                    row.update(link_case(args, realtime))
                    row.update(flight_case(args, realtime, Path(tmp) / f"{load}-{int(realtime)}-{rep}"))
                finally:
                    stop_hogs(hogs)
                results[(load, realtime)].append(row)
                print(json.dumps(row), flush=True)
    print(f"\nload average at end {os.getloadavg()[0]:.2f}\n")
    print("| load | --realtime | link error p50 / p99 / max [ms] | GCS tick lateness p99 / max [ms] "
          "| SITL step lateness p99 / max [ms] |")
    print("|---|---|---|---|---|")
    for load, realtime in CASES:
        rows = results[(load, realtime)]
        print(f"| {'CPU hog on every core' if load == 'hog' else 'quiet'} | {'yes' if realtime else 'no'} "
              f"| {_cell(rows, 'link_p50')} / {_cell(rows, 'link_p99')} / {_cell(rows, 'link_max')} "
              f"| {_cell(rows, 'gcs_p99')} / {_cell(rows, 'gcs_max')} "
              f"| {_cell(rows, 'sitl_p99')} / {_cell(rows, 'sitl_max')} |")
    return 0 if all(r["exit"] == 0 for rows in results.values() for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
