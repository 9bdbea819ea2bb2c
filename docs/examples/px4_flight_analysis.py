"""Compare flights of the paper's mission from their time series: real PX4 against the emulator.

Reads the ``timeseries.csv`` that ``gcs fly``, ``gcs demo`` and ``gcs replay`` write (one row per control
tick, mission time ``t``; ``t_meas`` is when the row's measurement was taken) and prints, per flight, what
docs/identification.md (PX4 section) quotes:

* RMS tracking error per axis over 5-45 s (against the truth for the emulator, the autopilot's estimate
  for a real flight);
* the attitude's response to the sent attitude as the ground sees it (commands at ``t``, attitude at
  ``t_meas``): gain and phase at 0.3-1.5 Hz from cross spectra, and how often a command sat at the
  ground's 35 deg limit;
* the recorded setpoints replayed through ``sitl_vehicle.response`` models (``simulate_axis``): the
  fitted PX4 model and a linear first order, residual in % of the attitude's RMS;
* a least-squares fit of the measured acceleration (second derivative of the position, Savitzky-Golay
  over 0.4 s) against the thrust the vehicle applies along its body z axis (the sent thrust 0.1 s
  earlier, the uplink, scaled by g / MPC_THR_HOVER 0.5) and the velocity: ``a = s f b_z + c v + e``;
  ``s`` is 1 and ``c`` is 0 for eq. (1), ``c`` = -SIH_KDV / SIH_MASS with a linear drag.

``figure OUT CAPTION=flight.png ...`` puts ``gcs replay``'s ``flight.png`` of several flights side by side,
each under its caption (the README's figures).

Usage::

    python docs/examples/px4_flight_analysis.py stats A/timeseries.csv B/timeseries.csv
    python docs/examples/px4_flight_analysis.py figure OUT.png "real PX4=A/flight.png" "emulator=B/flight.png"
"""

from __future__ import annotations

import sys

import numpy as np
from scipy.signal import csd, savgol_filter, welch

from sitl_vehicle.response import PX4_RESPONSE, ResponseParams, simulate_axis

G = 9.80665
UPLINK_S = 0.1
HOVER = 0.5  # MPC_THR_HOVER


def load(path: str) -> np.ndarray:
    """The time series as a structured array (columns by name)."""
    return np.genfromtxt(path, delimiter=",", names=True)


def rms_errors(a: np.ndarray, w: np.ndarray) -> tuple[float, float, float]:
    """RMS of x, y, z minus the desired path [m] over the rows ``w``."""
    return tuple(float(np.sqrt(np.mean((a[k][w] - a[k + "_d"][w]) ** 2))) for k in "xyz")


def attitude_response(a: np.ndarray, w: np.ndarray) -> list[tuple[float, float, float]]:
    """(frequency [Hz], gain, phase [deg]) of sent -> measured roll and pitch, averaged over both axes."""
    fs = 1.0 / np.median(np.diff(a["t"]))
    h = 0.0
    for ax in ("roll", "pitch"):
        f, pcm = csd(a[ax + "_cmd"][w], a[ax][w], fs=fs, nperseg=1024)
        _, pcc = welch(a[ax + "_cmd"][w], fs=fs, nperseg=1024)
        h = h + 0.5 * pcm / pcc
    out = []
    for fq in (0.3, 0.5, 0.7, 1.0, 1.5):
        i = int(np.argmin(abs(f - fq)))
        out.append((float(f[i]), float(abs(h[i])), float(np.degrees(np.angle(h[i])))))
    return out


def replay_residual(a: np.ndarray, w: np.ndarray, model: ResponseParams, latency_s: float) -> float:
    """RMS of (model fed with the sent attitude - measured attitude) / RMS of the attitude, roll and pitch."""
    num = den = 0.0
    for ax in ("roll", "pitch"):
        sim = simulate_axis(model, a["t"], a[ax + "_cmd"], np.zeros(len(a)), a["t_meas"][w], UPLINK_S + latency_s,
                            dt=0.004)
        num += float(np.mean((sim - a[ax][w]) ** 2))
        den += float(np.mean(a[ax][w] ** 2))
    return float(np.sqrt(num / den))


def acceleration_fit(a: np.ndarray, w: np.ndarray) -> list[tuple[float, float]]:
    """Per axis (x, y, z) the thrust scale ``s`` and velocity coefficient ``c`` [1/s] of ``a = s f b_z + c v + e``."""
    dt = float(np.median(np.diff(a["t"])))
    pos = np.vstack([a["x"], a["y"], a["z"]])
    vel = savgol_filter(pos, 41, 3, deriv=1, delta=dt, axis=1)
    acc = savgol_filter(pos, 41, 3, deriv=2, delta=dt, axis=1)
    thrust = np.interp(a["t_meas"] - UPLINK_S, a["t"], a["thrust"]) * G / HOVER
    ph, th, ps = a["roll"], a["pitch"], a["psi"]
    bz = np.vstack([-(np.cos(ph) * np.sin(th) * np.cos(ps) + np.sin(ph) * np.sin(ps)),
                    -(np.cos(ph) * np.sin(th) * np.sin(ps) - np.sin(ph) * np.cos(ps)),
                    -np.cos(ph) * np.cos(th)])
    out = []
    for i in range(3):
        design = np.column_stack([thrust[w] * bz[i][w], vel[i][w], np.ones(int(w.sum()))])
        coef, *_ = np.linalg.lstsq(design, acc[i][w] - (G if i == 2 else 0.0), rcond=None)
        out.append((float(coef[0]), float(coef[1])))
    return out


def stats(path: str) -> None:
    """Print the comparison figures of one flight."""
    a = load(path)
    w = (a["t"] >= 5.0) & (a["t"] <= 45.0)
    ex, ey, ez = rms_errors(a, w)
    sat = np.mean((np.abs(np.degrees(a["roll_cmd"][w])) >= 34.5) | (np.abs(np.degrees(a["pitch_cmd"][w])) >= 34.5))
    print(f"{path}\n  RMS error x {1000 * ex:.0f} mm, y {1000 * ey:.0f} mm, z {1000 * ez:.0f} mm; "
          f"command at the 35 deg limit {100 * sat:.1f} % of the time; thrust mean {a['thrust'][w].mean():.3f}")
    resp = ", ".join(f"{f:.2f} Hz {g:.2f} / {p:.0f} deg" for f, g, p in attitude_response(a, w))
    print(f"  attitude sent -> measured (gain / phase): {resp}")
    fitted = replay_residual(a, w, PX4_RESPONSE, 0.0)
    linear = replay_residual(a, w, ResponseParams(PX4_RESPONSE.input_tc_s, rate_feedforward=False),
                             PX4_RESPONSE.latency_s)
    print(f"  replayed through the fitted px4 model {100 * fitted:.1f} %, through its linear first order "
          f"{100 * linear:.1f} %")
    fit = acceleration_fit(a, w)
    print("  acceleration fit (thrust scale, velocity coefficient): "
          + ", ".join(f"{k} {s:.2f}, {c:+.2f} 1/s" for k, (s, c) in zip("xyz", fit)))


def figure(out: str, pairs: list[str]) -> None:
    """``flight.png`` files side by side under their captions, written as a small palette PNG."""
    from PIL import Image, ImageDraw, ImageFont

    width, head = 560, 28
    tiles = []
    for pair in pairs:
        caption, path = pair.split("=", 1)
        im = Image.open(path).convert("RGB")
        im = im.crop((0, 60, im.width, im.height))  # gcs replay's own title line
        tiles.append((caption, im.resize((width, round(im.height * width / im.width)), Image.LANCZOS)))
    canvas = Image.new("RGB", (width * len(tiles), head + max(t.height for _, t in tiles)), "white")
    draw = ImageDraw.Draw(canvas)
    try:
        font = ImageFont.truetype("DejaVuSans.ttf", 13)
    except OSError:
        font = ImageFont.load_default()
    for i, (caption, im) in enumerate(tiles):
        canvas.paste(im, (i * width, head))
        draw.text((i * width + 10, 7), caption, fill="black", font=font)
    canvas.quantize(colors=40, method=Image.Quantize.MEDIANCUT).save(out, optimize=True)


if __name__ == "__main__":
    if len(sys.argv) >= 3 and sys.argv[1] == "stats":
        for p in sys.argv[2:]:
            stats(p)
    elif len(sys.argv) >= 4 and sys.argv[1] == "figure":
        figure(sys.argv[2], sys.argv[3:])
    else:
        print(__doc__.split("Usage::")[1].strip(), file=sys.stderr)
        sys.exit(2)
