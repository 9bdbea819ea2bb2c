"""Figures of Section 5 (Figs. 3-5), run comparisons and the tau sweep (matplotlib, Agg).

Every function takes the time series as a 2-D array and the names of its
columns (``columns``), so that the offline simulator (:data:`gcs.sim.offline.COLUMNS`)
and the real-time ground station, with its own series, share them.  The
columns used are ``t``, ``x, y, z, psi`` (flown), ``x_d, y_d, z_d, psi_d``
(desired at t) and ``x_p, y_p, z_p, psi_p`` (the prediction made at t for
t + horizon); the predicted ones are optional.  Positions are NED [m], yaw
[rad], time [s].
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import matplotlib
import numpy as np

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402

from gcs.report.metrics import METRICS_WINDOW_S  # noqa: E402

FIGSIZE = (10.0, 8.0)
DPI = 120
#: On log axes the y range spans at most this many decades below the largest error;
#: smaller errors (and exact zeros) are drawn at the bottom edge.
LOG_DECADES = 5.0
#: Drawn in this order; the wide pale desired line stays visible under the others.
STYLE = {
    "desired": {"color": "0.65", "linestyle": "-", "linewidth": 4.0, "label": "desired"},
    "predicted": {"color": "tab:orange", "linestyle": "-", "linewidth": 1.6, "label": "predicted"},
    "flown": {"color": "tab:blue", "linestyle": "--", "linewidth": 1.1, "label": "flown"},
}


# ---------------------------------------------------------------- helpers
def _index(columns: Sequence[str]) -> dict[str, int]:
    return {name: i for i, name in enumerate(columns)}


def _get(series: np.ndarray, columns: Sequence[str], name: str) -> np.ndarray | None:
    """One column by name, or None when the series does not have it."""
    idx = _index(columns)
    if name not in idx:
        return None
    return np.asarray(series, dtype=float)[:, idx[name]]


def _need(series: np.ndarray, columns: Sequence[str], name: str) -> np.ndarray:
    values = _get(series, columns, name)
    if values is None:
        raise KeyError(f"the series has no column {name!r} (columns: {', '.join(columns)})")
    return values


def _has_prediction(columns: Sequence[str]) -> bool:
    return all(c in columns for c in ("x_p", "y_p", "z_p", "psi_p"))


def _save(fig: Figure, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path


def _shade_window(ax, window: tuple[float, float] = METRICS_WINDOW_S, label: bool = False) -> None:  # noqa: ANN001
    ax.axvspan(*window, color="0.5", alpha=0.08, zorder=0,
               label=f"metrics window {window[0]:g}-{window[1]:g} s" if label else None)


def _wrap(angle: np.ndarray) -> np.ndarray:
    return np.angle(np.exp(1j * angle))


def _log_floor(*arrays: np.ndarray) -> float:
    """Bottom of a log axis: the 5th percentile of the positive errors, at most LOG_DECADES
    below the largest one, rounded down to a decade."""
    values = np.concatenate([np.abs(np.asarray(a, dtype=float)).ravel() for a in arrays])
    values = values[np.isfinite(values) & (values > 0)]
    if values.size == 0:
        return 1e-6
    low = max(float(np.percentile(values, 5)), float(values.max()) * 10.0 ** -LOG_DECADES)
    return 10.0 ** np.floor(np.log10(low))


def _log_values(values: np.ndarray, floor: float) -> np.ndarray:
    """|values| lifted to ``floor`` (NaN stays NaN) for log axes."""
    out = np.abs(np.asarray(values, dtype=float))
    with np.errstate(invalid="ignore"):
        return np.where(out < floor, floor, out)


def tracking_error_norm(series: np.ndarray, columns: Sequence[str]) -> np.ndarray:
    """e_xi1 = ||[e_x1, e_y1, e_z1]|| (Fig. 5, docs/paper-notes.md P7) per row [m]."""
    return np.linalg.norm(
        np.column_stack([_need(series, columns, f"{a}_d") - _need(series, columns, a) for a in "xyz"]), axis=1
    )


def prediction_errors(
    series: np.ndarray, columns: Sequence[str], horizon: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Prediction errors at time t of the prediction made at t - horizon.

    Returns
    -------
    t : ndarray
        Times where a prediction for them exists (t - horizon >= first time) [s].
    e_q_xi : ndarray
        ||[e_q5, e_q6, e_q1]||, position prediction error norm [m].
    e_q2 : ndarray
        Yaw prediction error, wrapped [rad].
    """
    t = _need(series, columns, "t")
    pred_at = {
        a: np.interp(t - horizon, t, _need(series, columns, f"{a}_p")) for a in ("x", "y", "z")
    }
    # psi: interpolate the unwrapped prediction, then compare wrapped
    psi_p = np.interp(t - horizon, t, np.unwrap(_need(series, columns, "psi_p")))
    valid = t - horizon >= t[0] - 1e-12
    e_pos = np.linalg.norm(np.column_stack([pred_at[a] - _need(series, columns, a) for a in "xyz"]), axis=1)
    e_psi = _wrap(_need(series, columns, "psi") - psi_p)
    return t[valid], e_pos[valid], e_psi[valid]


# ---------------------------------------------------------------- Fig. 3
def plot_fig3(series: np.ndarray, columns: Sequence[str], path: str | Path, title: str | None = None) -> Path:
    """Fig. 3: desired, predicted and flown paths in 3-D (NED, drawn with up = -z) and their
    NE, ND and ED plane projections (2 x 2 layout)."""
    x, y, z = (_need(series, columns, a) for a in "xyz")
    paths = {"desired": tuple(_need(series, columns, f"{a}_d") for a in "xyz"), "flown": (x, y, z)}
    if _has_prediction(columns):
        paths = {"desired": paths["desired"],
                 "predicted": tuple(_need(series, columns, f"{a}_p") for a in "xyz"),
                 "flown": paths["flown"]}
    order = ("desired", "predicted", "flown")
    fig = plt.figure(figsize=FIGSIZE)
    ax3 = fig.add_subplot(2, 2, 1, projection="3d")
    for key in order:
        if key in paths:
            px, py, pz = paths[key]
            ax3.plot(px, py, -pz, **STYLE[key])
    ax3.set_xlabel("North x [m]")
    ax3.set_ylabel("East y [m]")
    ax3.set_zlabel("Up \u2212z [m]")
    ax3.set_title("NED trace (drawn with up = \u2212z)", fontsize=10)
    projections = (
        (2, "NE plane (top view)", lambda p: (p[1], p[0]), "East y [m]", "North x [m]"),
        (3, "ND plane (side view)", lambda p: (p[0], -p[2]), "North x [m]", "Up \u2212z [m]"),
        (4, "ED plane (front view)", lambda p: (p[1], -p[2]), "East y [m]", "Up \u2212z [m]"),
    )
    for pos, name, pick, xlabel, ylabel in projections:
        ax = fig.add_subplot(2, 2, pos)
        for key in order:
            if key in paths:
                h, v = pick(paths[key])
                ax.plot(h, v, **STYLE[key])
        ax.set_xlabel(xlabel)
        ax.set_ylabel(ylabel)
        ax.set_title(name, fontsize=10)
        ax.grid(True, alpha=0.3)
        if pos == 2:
            ax.set_aspect("equal", adjustable="datalim")
    handles, labels = fig.axes[1].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=len(labels), frameon=False)
    fig.suptitle(title or "Fig. 3: desired, predicted and flown trajectories (NED)")
    fig.text(0.5, 0.935, "where the paths coincide the errors are below a line width: see Fig. 5",
             ha="center", fontsize=9, color="0.3")
    fig.tight_layout(rect=(0, 0.04, 1, 0.93))
    return _save(fig, path)


# ---------------------------------------------------------------- Fig. 4
def plot_fig4(series: np.ndarray, columns: Sequence[str], horizon: float, path: str | Path,
              title: str | None = None) -> Path:
    """Fig. 4: x, y, z and psi against time: desired, predicted and flown.

    The predicted columns hold at row t the prediction made at t for t + horizon,
    so they are drawn at time t + horizon (on top of what was then flown).
    """
    t = _need(series, columns, "t")
    rows = (("x", "x [m] (North)"), ("y", "y [m] (East)"), ("z", "z [m] (Down)"), ("psi", "\u03c8 [rad] (yaw)"))
    fig, axes = plt.subplots(4, 1, figsize=FIGSIZE, sharex=True)
    predicted = _has_prediction(columns)
    for ax, (name, label) in zip(axes, rows):
        _shade_window(ax)
        ax.plot(t, _need(series, columns, f"{name}_d"), **STYLE["desired"])
        if predicted:
            ax.plot(t + horizon, _need(series, columns, f"{name}_p"),
                    **{**STYLE["predicted"], "label": f"predicted (made at t \u2212 {horizon:g} s)"})
        ax.plot(t, _need(series, columns, name), **STYLE["flown"])
        ax.set_ylabel(label)
        ax.grid(True, alpha=0.3)
    axes[2].invert_yaxis()  # NED: down is positive; draw up as up
    axes[2].text(0.005, 0.06, "axis inverted: up is up", transform=axes[2].transAxes, fontsize=8, color="0.3")
    axes[-1].set_xlabel("time t [s]")
    axes[0].legend(loc="upper right", ncol=3, fontsize=9)
    fig.suptitle(title or f"Fig. 4: position and yaw against time (horizon {horizon:g} s; "
                          f"shaded: metrics window)")
    fig.tight_layout(rect=(0, 0, 1, 0.96))
    return _save(fig, path)


# ---------------------------------------------------------------- Fig. 5
def plot_fig5(series: np.ndarray, columns: Sequence[str], horizon: float, path: str | Path,
              log: bool = True, title: str | None = None) -> Path:
    """Fig. 5: position tracking error norm e_xi1 and prediction error norm e_q_xi [mm],
    yaw tracking error e_psi1 and yaw prediction error e_q2 [mrad].

    Prediction errors compare the prediction made at t - horizon for t with the
    state flown at t.  ``log`` draws |error| on log axes (errors are mm-level).
    """
    t = _need(series, columns, "t")
    e_track = tracking_error_norm(series, columns)
    e_yaw = _wrap(_need(series, columns, "psi_d") - _need(series, columns, "psi"))
    show_pred = _has_prediction(columns) and horizon > 0.0
    fig, (ax_pos, ax_yaw) = plt.subplots(2, 1, figsize=FIGSIZE, sharex=True)
    for ax in (ax_pos, ax_yaw):
        _shade_window(ax, label=ax is ax_pos)

    curves = {ax_pos: [(t, e_track * 1e3, {"color": "tab:blue", "label": "tracking  e$_{\\xi 1}$"})],
              ax_yaw: [(t, e_yaw * 1e3, {"color": "tab:blue", "label": "tracking  e$_{\\psi 1}$"})]}
    if show_pred:
        tp, e_qxi, e_q2 = prediction_errors(series, columns, horizon)
        curves[ax_pos].append((tp, e_qxi * 1e3, {"color": "tab:orange", "label": "prediction  e$_{q\\xi}$"}))
        curves[ax_yaw].append((tp, e_q2 * 1e3, {"color": "tab:orange", "label": "prediction  e$_{q2}$"}))
    for ax, items in curves.items():
        floor = _log_floor(*(v for _, v, _ in items)) if log else 0.0
        for tt, v, style in items:
            ax.plot(tt, _log_values(v, floor) if log else v, linewidth=1.1, **style)
        if log:
            ax.set_yscale("log")
            ax.set_ylim(bottom=floor)
    ax_pos.set_ylabel("position error norm [mm]" + (" (log)" if log else ""))
    ax_yaw.set_ylabel("|yaw error| [mrad]" if log else "yaw error [mrad]")
    ax_yaw.set_xlabel("time t [s]")
    for ax in (ax_pos, ax_yaw):
        ax.grid(True, which="major", alpha=0.3)
        ax.legend(loc="upper right", fontsize=9)
    ax_pos.set_title("position: e$_{\\xi 1}$ = \u2016[e$_{x1}$, e$_{y1}$, e$_{z1}$]\u2016, "
                     "e$_{q\\xi}$ = \u2016[e$_{q5}$, e$_{q6}$, e$_{q1}$]\u2016", fontsize=10)
    ax_yaw.set_title("yaw", fontsize=10)
    fig.suptitle(title or f"Fig. 5: tracking and prediction errors (horizon {horizon:g} s)")
    fig.tight_layout(rect=(0, 0, 1, 0.96))
    return _save(fig, path)


# ---------------------------------------------------------------- comparisons
def plot_comparison(series_by_label: Mapping[str, np.ndarray], columns: Sequence[str] | Mapping[str, Sequence[str]],
                    path: str | Path, log: bool = True, title: str | None = None) -> Path:
    """Position tracking error norm e_xi1 against time for several runs on one axis.

    ``columns`` is one column list for all series, or a mapping label -> columns
    when the runs come from different sources (offline vs real-time).
    """
    fig, ax = plt.subplots(figsize=FIGSIZE)
    _shade_window(ax, label=True)
    runs = []
    for label, series in series_by_label.items():
        cols = columns[label] if isinstance(columns, Mapping) else columns
        runs.append((label, _need(series, cols, "t"), tracking_error_norm(series, cols) * 1e3))
    floor = _log_floor(*(e for _, _, e in runs)) if log else 0.0
    for label, t, e in runs:
        window = (t >= METRICS_WINDOW_S[0]) & (t <= METRICS_WINDOW_S[1]) & np.isfinite(e)
        rms = float(np.sqrt(np.mean(e[window] ** 2))) if window.any() else float("nan")
        ax.plot(t, _log_values(e, floor) if log else e, linewidth=1.1,
                label=f"{label} (RMS {rms:.3g} mm over the window)")
    if log:
        ax.set_yscale("log")
        ax.set_ylim(bottom=floor)
    ax.set_xlabel("time t [s]")
    ax.set_ylabel("position tracking error e$_{\\xi 1}$ [mm]" + (" (log)" if log else ""))
    ax.grid(True, which="major", alpha=0.3)
    ax.legend(loc="upper right", fontsize=9)
    ax.set_title(title or "Position tracking error, run comparison")
    fig.tight_layout()
    return _save(fig, path)


def plot_sweep(rows: Sequence[Mapping], path: str | Path, title: str | None = None) -> Path:
    """RMS position error against tau, one line per scheme, log y; unbounded runs as x.

    Each row needs ``scheme``, ``tau_s``, ``rms_position_error_m`` and ``bounded``
    (as written by ``gcs sweep``).  An unbounded run with no finite error is
    drawn as x at the top of the axis.
    """
    fig, ax = plt.subplots(figsize=FIGSIZE)
    schemes = list(dict.fromkeys(str(r["scheme"]) for r in rows))
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    top_marks = []
    finite_all = []
    for i, scheme in enumerate(schemes):
        color = colors[i % len(colors)]
        sel = sorted((r for r in rows if str(r["scheme"]) == scheme), key=lambda r: float(r["tau_s"]))
        tau = np.array([float(r["tau_s"]) for r in sel])
        rms = np.array([_as_float(r.get("rms_position_error_m")) * 1e3 for r in sel])
        bounded = np.array([_as_bool(r.get("bounded", True)) for r in sel])
        ok = bounded & np.isfinite(rms) & (rms > 0)
        finite_all.extend(rms[np.isfinite(rms) & (rms > 0)])
        ax.plot(tau[ok], rms[ok], marker="o", color=color, linewidth=1.4, label=scheme)
        bad = ~bounded
        marked = bad & np.isfinite(rms) & (rms > 0)
        if marked.any():
            ax.plot(tau[marked], rms[marked], linestyle="none", marker="x", markersize=10, markeredgewidth=2,
                    color=color)
        top_marks.extend((t, color) for t in tau[bad & ~marked])
    ax.set_yscale("log")
    if finite_all:
        lo, hi = min(finite_all), max(finite_all)
        ax.set_ylim(lo / 3.0, hi * 5.0)
    for t, color in top_marks:
        ax.plot([t], [0.97], transform=ax.get_xaxis_transform(), linestyle="none", marker="x", markersize=10,
                markeredgewidth=2, color=color, clip_on=False)
        ax.annotate("no error measured", (t, 0.97), xycoords=ax.get_xaxis_transform(), xytext=(0, -16),
                    textcoords="offset points", ha="center", fontsize=8, color=color)
    ax.plot([], [], linestyle="none", marker="x", color="0.3", markersize=10, markeredgewidth=2,
            label="unbounded (diverged; at the top if no error was measured)")
    ax.set_xlabel("input delay \u03c4 [s]")
    ax.set_ylabel("RMS position tracking error over 5\u201345 s [mm] (log)")
    ax.grid(True, which="major", alpha=0.3)
    ax.legend(loc="upper left", fontsize=9)
    ax.set_title(title or "RMS position error against the input delay")
    fig.tight_layout()
    return _save(fig, path)


def _as_float(value) -> float:  # noqa: ANN001
    try:
        return float(value)
    except (TypeError, ValueError):
        return float("nan")


def _as_bool(value) -> bool:  # noqa: ANN001
    if isinstance(value, str):
        return value.strip().lower() in ("true", "1", "yes")
    return bool(value)
