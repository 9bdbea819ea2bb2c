"""Noise and lag statistics of a reported position against the true one, and the recorded extract they come from.

The same functions measure ArduCopter's own LOCAL_POSITION_NED against its
simulator's SIMSTATE (tests/data/ardupilot_navigation.npz) and this project's
measurement model (:mod:`sitl_vehicle.sensors`) against its truth, so the two
are compared like for like (docs/measurement-model.md).

``python -m tests.support.navstats FLIGHT.tlog SCHEDULE.json OUT.npz`` writes the extract.
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import numpy as np

#: Metres per 1e-7 degree of latitude (ArduPilot's LATLON_TO_M).
LATLON_TO_M = 0.011131884502145034
#: The span of the identification flight the extract keeps [s after the take-off block's start].
SPAN_S = (12.0, 50.0)
#: The hover block within it [s].
HOVER_S = (13.0, 18.0)
#: Where the vehicle moves (doublets and the first chirp) [s].
MOVING_S = (18.0, 50.0)


def extract(tlog: str | Path, schedule: str | Path, out: str | Path) -> None:
    """Cut a recorded flight to :data:`SPAN_S`: LOCAL_POSITION_NED, SIMSTATE (as north/east), ATTITUDE.

    Keys (float32, times in seconds after the take-off block's start, by receive time):
    ``lpn_t, lpn_x, lpn_y, lpn_z, lpn_vx, lpn_vy, lpn_vz`` [m, m/s, NED]; ``sim_t, sim_n, sim_e``
    (SIMSTATE's lat/lng in metres from GPS_GLOBAL_ORIGIN), ``sim_roll, sim_pitch`` [rad];
    ``att_t, att_roll, att_pitch, att_rollspeed`` [rad, rad/s].
    """
    from pymavlink import mavutil

    t0 = json.loads(Path(schedule).read_text())["schedule"][0]["t_unix"]
    conn = mavutil.mavlink_connection(str(tlog), dialect="ardupilotmega")
    lpn, sim, att, origin = [], [], [], None
    while (msg := conn.recv_match()) is not None:
        kind, ts = msg.get_type(), msg._timestamp - t0
        if msg.get_srcSystem() != 1:
            continue
        if kind == "GPS_GLOBAL_ORIGIN":
            origin = (msg.latitude, msg.longitude)
        if not (SPAN_S[0] <= ts < SPAN_S[1]):
            continue
        if kind == "LOCAL_POSITION_NED":
            lpn.append((ts, msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz))
        elif kind == "SIMSTATE":
            sim.append((ts, msg.lat, msg.lng, msg.roll, msg.pitch))
        elif kind == "ATTITUDE":
            att.append((ts, msg.roll, msg.pitch, msg.rollspeed))
    lpn_a, sim_a, att_a = np.array(lpn), np.array(sim, dtype=float), np.array(att)
    lat0, lon0 = origin
    north = (sim_a[:, 1] - lat0) * LATLON_TO_M
    east = (sim_a[:, 2] - lon0) * LATLON_TO_M * math.cos(math.radians(lat0 * 1e-7))
    f = np.float32
    np.savez_compressed(
        out,
        **{f"lpn_{k}": lpn_a[:, i].astype(f) for i, k in enumerate(("t", "x", "y", "z", "vx", "vy", "vz"))},
        sim_t=sim_a[:, 0].astype(f), sim_n=north.astype(f), sim_e=east.astype(f),
        sim_roll=sim_a[:, 3].astype(f), sim_pitch=sim_a[:, 4].astype(f),
        **{f"att_{k}": att_a[:, i].astype(f) for i, k in enumerate(("t", "roll", "pitch", "rollspeed"))},
    )


def smooth_truth(t: np.ndarray, v: np.ndarray, window_s: float = 0.3, step_s: float = 0.01) -> tuple:
    """A centred moving average of a quantised truth on a regular grid (no lag); returns (grid, values)."""
    grid = np.arange(t[0], t[-1], step_s)
    values = np.interp(grid, t, v)
    k = max(1, int(round(window_s / step_s)))
    kernel = np.ones(k) / k
    padded = np.pad(values, (k // 2, k - 1 - k // 2), mode="edge")
    return grid, np.convolve(padded, kernel, mode="valid")


def lag_s(t_ref: np.ndarray, ref: np.ndarray, t: np.ndarray, sig: np.ndarray,
          lags: np.ndarray | None = None) -> float:
    """The delay d that best explains ``sig(t) = ref(t - d)`` (least squares, offset removed) [s].

    The cross-correlation of the two, done as a search over d on a 1 ms grid;
    negative d: ``sig`` leads ``ref``.
    """
    lags = np.arange(-0.15, 0.25, 0.001) if lags is None else lags
    costs = []
    for d in lags:
        r = sig - np.interp(t - d, t_ref, ref)
        costs.append(np.mean((r - r.mean()) ** 2))
    return float(lags[int(np.argmin(costs))])


def position_stats(t_ref: np.ndarray, ref_n: np.ndarray, ref_e: np.ndarray, t: np.ndarray, x: np.ndarray,
                   y: np.ndarray, hover: tuple[float, float], moving: tuple[float, float]) -> dict[str, float]:
    """Lag, error and noise statistics of a reported horizontal position against the truth.

    Returns
    -------
    dict
        ``lag_s`` (mean of north and east, over ``moving``), ``err_std_m`` (RMS over north and
        east of the error's std after the lag is removed, over ``moving``), ``drift_2s_m`` (std
        of the 0.5 s-averaged error's change over 2 s: the random-walk part), ``hover_std_m``
        (RMS of north and east std, linear trend removed, over ``hover``), ``white_m`` (white
        part: std of the second difference / sqrt 6 at the report rate, over ``hover``).
    """
    mv = (t >= moving[0]) & (t < moving[1])
    lags = [lag_s(t_ref, ref_n, t[mv], x[mv]), lag_s(t_ref, ref_e, t[mv], y[mv])]
    lag = float(np.mean(lags))
    errs, drifts = [], []
    for ref, sig in ((ref_n, x), (ref_e, y)):
        e = sig[mv] - np.interp(t[mv] - lag, t_ref, ref)
        errs.append(np.var(e))
        step = float(np.median(np.diff(t)))
        k = max(1, int(round(0.5 / step)))
        avg = np.convolve(e, np.ones(k) / k, mode="valid")
        j = int(round(2.0 / step))
        drifts.append(np.var(avg[j:] - avg[:-j]))
    hv = (t >= hover[0]) & (t < hover[1])
    hstd, white = [], []
    for sig in (x, y):
        s = sig[hv]
        r = s - np.polyval(np.polyfit(t[hv], s, 1), t[hv])
        hstd.append(np.var(r))
        white.append(np.var(np.diff(s, 2)) / 6.0)
    return {"lag_s": lag, "err_std_m": float(np.sqrt(np.mean(errs))), "drift_2s_m": float(np.sqrt(np.mean(drifts))),
            "hover_std_m": float(np.sqrt(np.mean(hstd))), "white_m": float(np.sqrt(np.mean(white)))}


def load(path: str | Path) -> dict[str, np.ndarray]:
    """The extract's arrays as float64."""
    with np.load(path) as data:
        return {k: data[k].astype(float) for k in data.files}


def recorded_stats(data: dict[str, np.ndarray]) -> dict[str, float]:
    """:func:`position_stats` of the recorded LOCAL_POSITION_NED against the smoothed SIMSTATE."""
    grid, n = smooth_truth(data["sim_t"], data["sim_n"])
    _, e = smooth_truth(data["sim_t"], data["sim_e"])
    return position_stats(grid, n, e, data["lpn_t"], data["lpn_x"], data["lpn_y"], HOVER_S, MOVING_S)


if __name__ == "__main__":
    if len(sys.argv) != 4:
        print("usage: python -m tests.support.navstats FLIGHT.tlog SCHEDULE.json OUT.npz", file=sys.stderr)
        raise SystemExit(2)
    extract(*sys.argv[1:])
