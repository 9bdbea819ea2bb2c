"""Real-time budget of the three processes during the paper's 50 s flight (docs/measurements.md, performance).

Runs ``gcs demo`` (sitl_vehicle + link + gcs fly as separate processes) several
times at each ground-loop rate and prints, per run: the GCS loop's CPU share,
tick lateness p99/max, late ticks, achieved rate, the SITL's CPU and step
lateness, the link's CPU, and each program's peak RSS.

    python tests/bench/bench_realtime.py [--rates 100,250] [--reps 2] [--duration 50]

Not collected by pytest (file name bench_*).
"""

from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def one_run(rate: float, duration: float, out: Path) -> dict:
    """Fly once; return the figures of interest."""
    proc = subprocess.run(
        [sys.executable, "-m", "gcs", "demo", "--rate", str(rate), "--duration", str(duration), "--no-offline",
         "--quiet", "--out", str(out)],
        cwd=ROOT, capture_output=True, text=True, timeout=duration + 180,
    )
    summary = json.loads((out / "summary.json").read_text())
    sitl_log = (out / "sitl_vehicle.log").read_text()
    exit_line = [ln for ln in sitl_log.splitlines() if "exit:" in ln]
    sitl_cpu = sitl_p99 = sitl_max = None
    if exit_line:
        m = re.search(r"p99=([\d.]+)ms max=([\d.]+)ms .*cpu=([\d.]+)%", exit_line[-1])
        if m:
            sitl_p99, sitl_max, sitl_cpu = (float(v) for v in m.groups())
    link_cpu = None
    link_log = (out / "link.log").read_text()
    m = re.search(r"cpu ([\d.]+)% of one core", link_log)
    if m:
        link_cpu = float(m.group(1))
    return {
        "rate": rate,
        "exit": proc.returncode,
        "bounded": summary.get("bounded"),
        "rms_mm": (summary.get("rms_position_error_m") or float("nan")) * 1000,
        "gcs_cpu": summary.get("loop_cpu_percent"),
        "achieved": summary.get("achieved_rate_hz"),
        "late": summary.get("late_ticks"),
        "p99": summary["lateness_ms"]["p99"],
        "max": summary["lateness_ms"]["max"],
        "sitl_cpu": sitl_cpu,
        "sitl_p99": sitl_p99,
        "sitl_max": sitl_max,
        "link_cpu": link_cpu,
        "rss": summary.get("peak_rss_mib", {}),
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rates", default="100,250")
    parser.add_argument("--reps", type=int, default=2)
    parser.add_argument("--duration", type=float, default=50.0)
    args = parser.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for rate in (float(r) for r in args.rates.split(",")):
            for rep in range(args.reps):
                row = one_run(rate, args.duration, Path(tmp) / f"r{rate:g}_{rep}")
                rows.append(row)
                print(json.dumps(row), flush=True)
    print()
    print("| GCS rate | achieved | GCS CPU % | tick late p99 / max ms | late ticks | SITL CPU % "
          "| SITL step p99 / max ms | link CPU % | peak RSS gcs / sitl / link MiB | RMS mm |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        rss = r["rss"]
        print(f"| {r['rate']:g} Hz | {r['achieved']:.1f} | {r['gcs_cpu']:.1f} | {r['p99']:.2f} / {r['max']:.1f} | "
              f"{r['late']} | {r['sitl_cpu']} | {r['sitl_p99']} / {r['sitl_max']} | {r['link_cpu']} | "
              f"{rss.get('gcs', 0):.0f} / {rss.get('sitl_vehicle', 0):.0f} / {rss.get('link', 0):.0f} | "
              f"{r['rms_mm']:.3f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
