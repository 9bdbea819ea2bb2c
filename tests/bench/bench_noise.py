"""Noise robustness tables of docs/noise.md, offline (paper scheme, Section 5 defaults, 50 s).

Prints, for each onboard reference mode (``--onboard-reference``) and each white position noise sigma, the RMS
and max of the TRUE position error over 5-45 s and the max tilt, over several noise seeds (mean and spread);
the natural-frequency sweep of the command filter; and the RMS of the rate feed-forward the ground sends
against what a backward difference of the same commanded angles would have sent.

With ``--realtime N`` it also flies ``gcs demo --noise-pos SIGMA`` N times per mode through the three processes
and gives the RMS error against the TRUE position: the ground only has the noisy telemetry, so the SITL's
noise is reconstructed from its seed (``random.Random(seed).gauss``, six draws per LOCAL_POSITION_NED,
``sitl_vehicle/server.py``), aligned with the tlog's LOCAL_POSITION_NED sequence by the offset that makes the
de-noised track smoothest, and subtracted; a reconstruction that does not make the track at least 100 times
smoother (a different noise model) is reported as failed instead of giving a number.

    python tests/bench/bench_noise.py [--seeds 0,1,2] [--noises 0,0.0005,0.001,0.003,0.01]
                                      [--omegas 30,40,50,60,80,100] [--no-rates] [--no-offline]
                                      [--realtime N] [--realtime-sigma 0.01]

The closed-loop tables run on the compiled engine (bit-identical to the reference path,
tests/test_fastsim.py); the rate table runs the reference path (it watches every command).
Not collected by pytest (file name bench_*).
"""

from __future__ import annotations

import argparse
import random
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from gcs.sim import fastsim  # noqa: E402
from gcs.sim.offline import SimulationConfig  # noqa: E402
from sitl_vehicle.params import DEFAULT_REFERENCE_OMEGA_RAD_S, REFERENCE_MODES, OnboardGains  # noqa: E402
from tests.support.commands import flight_commands  # noqa: E402


def _floats(text: str) -> list[float]:
    return [float(v) for v in text.split(",") if v]


def run(noise: float, reference: str, omega: float, seed: int):
    """Metrics of one 50 s mission."""
    onboard = OnboardGains(reference=reference, reference_omega_rad_s=omega)
    return fastsim.simulate(SimulationConfig(noise_pos_m=noise, onboard=onboard, seed=seed)).metrics


def _cell(values: list[float]) -> str:
    a = np.array(values) * 1000.0
    return f"{a.mean():.3f} mm (spread {a.min():.3f}-{a.max():.3f})"


def closed_loop_table(noises: list[float], seeds: list[int], omegas: list[float]) -> None:
    print(f"## closed loop, RMS / max of the true position error over 5-45 s, seeds {seeds}")
    for reference in REFERENCE_MODES:
        for noise in noises:
            ms = [run(noise, reference, DEFAULT_REFERENCE_OMEGA_RAD_S, s) for s in (seeds if noise > 0 else seeds[:1])]
            bounded = all(m.bounded for m in ms)
            print(f"{reference:12s} sigma {noise * 1000:5.1f} mm: RMS {_cell([m.rms_position_error_m for m in ms])}, "
                  f"max {_cell([m.max_position_error_m for m in ms])}, tilt {max(m.max_tilt_deg for m in ms):.1f} deg, "
                  f"bounded {bounded}", flush=True)
    print("## command filter natural frequency (filter mode)")
    for omega in omegas:
        clean = run(0.0, "filter", omega, seeds[0])
        noisy = [run(0.01, "filter", omega, s) for s in seeds]
        print(f"omega {omega:5.0f} rad/s: no noise {clean.rms_position_error_m * 1000:.3f} mm, 1 cm noise RMS "
              f"{_cell([m.rms_position_error_m for m in noisy])}, bounded {all(m.bounded for m in noisy)}", flush=True)


def _rms(values: np.ndarray, window: np.ndarray) -> float:
    return float(np.sqrt(np.mean(values[window] ** 2)))


def rate_table(noises: list[float]) -> None:
    print("## rate feed-forward sent (analytic) vs a backward difference of the same angles, RMS over 5-45 s")
    for noise in noises:
        cmd = flight_commands(SimulationConfig(noise_pos_m=noise))
        t = cmd[:, 0]
        window = (t >= 5.0) & (t <= 45.0)
        dt = float(np.median(np.diff(t)))
        cells = []
        for angle, rate, name in ((1, 3, "roll"), (2, 4, "pitch")):
            backward = np.diff(cmd[:, angle], prepend=cmd[0, angle]) / dt
            cells.append(f"{name} rate {_rms(cmd[:, rate], window):.4f} rad/s (backward difference "
                         f"{_rms(backward, window):.4f}), {name} {_rms(cmd[:, angle], window):.4f} rad")
        print(f"sigma {noise * 1000:5.1f} mm: " + "; ".join(cells), flush=True)


def true_error_from_tlog(run: Path, sigma: float, seed: int) -> tuple[float, float, float] | None:
    """(RMS against the measurement, RMS and max against the truth) over 5-45 s of a ``gcs demo`` run [m].

    None when the noise cannot be reconstructed (see the module docstring).
    """
    from pymavlink import mavutil

    log = mavutil.mavlink_connection(str(run / "flight.tlog"))
    rows = []
    while (msg := log.recv_match(type="LOCAL_POSITION_NED")) is not None:
        rows.append((msg.x, msg.y, msg.z))
    measured = np.array(rows, dtype=float)
    n, search = len(measured), 3000
    rng = random.Random(seed)
    draws = np.array([[rng.gauss(0.0, sigma) for _ in range(6)] for _ in range(n + search)])[:, :3]
    rough = [float(np.mean(np.diff(measured - draws[k:k + n], 2, axis=0) ** 2)) for k in range(search)]
    best = int(np.argmin(rough))
    if rough[best] * 100.0 > float(np.mean(np.diff(measured, 2, axis=0) ** 2)):
        return None
    truth = measured - draws[best:best + n]
    index = {(np.float32(x), np.float32(y)): i for i, (x, y, _) in enumerate(measured)}
    series = np.genfromtxt(run / "timeseries.csv", delimiter=",", names=True)
    err_m, err_t = [], []
    for row in series:
        if not 5.0 <= row["t"] <= 45.0:
            continue
        i = index[(np.float32(row["x"]), np.float32(row["y"]))]  # the row's measurement
        desired = np.array([row["x_d"], row["y_d"], row["z_d"]])  # as the ground's own metric compares
        err_m.append(np.linalg.norm(measured[i] - desired))
        err_t.append(np.linalg.norm(truth[i] - desired))
    return (float(np.sqrt(np.mean(np.square(err_m)))), float(np.sqrt(np.mean(np.square(err_t)))),
            float(np.max(err_t)))


def realtime_table(reps: int, sigma: float) -> None:
    print(f"## gcs demo --noise-pos {sigma} (three processes, 100 Hz), RMS over 5-45 s")
    for reference in ("filter", "difference"):
        for rep in range(reps):
            with tempfile.TemporaryDirectory() as tmp:
                out = Path(tmp) / "demo"
                cmd = [sys.executable, "-m", "gcs", "demo", "--noise-pos", str(sigma), "--onboard-reference",
                       reference, "--seed", str(rep), "--no-offline", "--out", str(out)]
                code = subprocess.run(cmd, capture_output=True, text=True).returncode
                got = true_error_from_tlog(out, sigma, rep)
            if got is None:
                print(f"{reference:10s} seed {rep}: exit {code}, noise not reconstructed", flush=True)
                continue
            print(f"{reference:10s} seed {rep}: exit {code}, against the measurement {got[0] * 1000:.2f} mm, "
                  f"against the truth {got[1] * 1000:.2f} mm (max {got[2] * 1000:.2f} mm)", flush=True)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", default="0,1,2")
    p.add_argument("--noises", default="0,0.0005,0.001,0.003,0.01")
    p.add_argument("--omegas", default="30,40,50,60,80,100")
    p.add_argument("--no-rates", action="store_true", help="skip the (slow, reference-path) rate table")
    p.add_argument("--no-offline", action="store_true", help="skip the offline closed-loop tables")
    p.add_argument("--realtime", type=int, default=0, metavar="N", help="gcs demo runs per mode (default 0)")
    p.add_argument("--realtime-sigma", type=float, default=0.01, metavar="M")
    args = p.parse_args()
    if not args.no_offline:
        fastsim.warm_up()
        closed_loop_table(_floats(args.noises), [int(v) for v in args.seeds.split(",")], _floats(args.omegas))
    if not args.no_rates:
        rate_table([0.0, 0.001, 0.01])
    if args.realtime > 0:
        realtime_table(args.realtime, args.realtime_sigma)
    return 0


if __name__ == "__main__":
    sys.exit(main())
