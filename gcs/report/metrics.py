"""Flight metrics shared by the offline simulator and the real-time ground station."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np

#: Columns of the time series (one row per control tick).
COLUMNS = (
    "t",
    "x",
    "y",
    "z",
    "psi",
    "x_d",
    "y_d",
    "z_d",
    "psi_d",
    "x_p",
    "y_p",
    "z_p",
    "psi_p",
    "roll",
    "pitch",
    "roll_cmd",
    "pitch_cmd",
    "nu_z",
    "nu_psi",
    "tilt_deg",
)

#: The paper's evaluation window, eq. (17) active [s].
METRICS_WINDOW_S = (5.0, 45.0)


@dataclass(frozen=True)
class FlightMetrics:
    """Tracking and prediction quality over the metrics window.

    Attributes
    ----------
    rms_position_error_m, max_position_error_m : float
        Of e_xi1 = ||[e_x1, e_y1, e_z1]|| (Fig. 5) [m].
    rms_yaw_error_rad : float
    rms_prediction_error_m : float
        Of e_q_xi = ||[e_q5, e_q6, e_q1]||: predicted position (made tau earlier
        for now) minus actual position [m].
    max_tilt_deg : float
        Largest tilt over the whole flight [deg].
    bounded : bool
        False when the flight blew up (NaN, tilt past 80 deg, ground impact,
        Assumption 5 violated).
    diverged_at_s : float or None
    failure : str or None
        Why it was not bounded.
    metrics_window_s : tuple of float
    """

    rms_position_error_m: float
    max_position_error_m: float
    rms_yaw_error_rad: float
    rms_prediction_error_m: float
    max_tilt_deg: float
    bounded: bool
    diverged_at_s: float | None
    failure: str | None
    metrics_window_s: tuple[float, float] = METRICS_WINDOW_S

    def as_dict(self) -> dict:
        """JSON-ready dict (NaN becomes None)."""
        out = asdict(self)
        for k, v in out.items():
            if isinstance(v, float) and not np.isfinite(v):
                out[k] = None
        out["metrics_window_s"] = list(self.metrics_window_s)
        return out


def _nan_if_empty(values: np.ndarray, fn) -> float:  # noqa: ANN001
    return float(fn(values)) if values.size else float("nan")


def compute_metrics(
    series: np.ndarray,
    columns: Sequence[str],
    horizon: float,
    diverged_at: float | None,
    failure: str | None,
    window: tuple[float, float] = METRICS_WINDOW_S,
) -> FlightMetrics:
    """Metrics from a time series with at least the columns of :data:`COLUMNS`.

    A flight that ended before the window closed counts as unbounded unless
    it is marked otherwise by the caller (``diverged_at``).
    """
    col = {name: i for i, name in enumerate(columns)}
    if series.size == 0:
        return FlightMetrics(*(float("nan"),) * 5, False, diverged_at, failure or "no data", window)
    t = series[:, col["t"]]
    # rows of a real flight carry the time the measurement was taken (desired is evaluated then too)
    t_meas = series[:, col["t_meas"]] if "t_meas" in col else t
    pos = series[:, [col["x"], col["y"], col["z"]]]
    des = series[:, [col["x_d"], col["y_d"], col["z_d"]]]
    in_window = (t >= window[0]) & (t <= window[1])
    err = np.linalg.norm(des - pos, axis=1)[in_window]
    yaw_err = np.angle(np.exp(1j * (series[:, col["psi_d"]] - series[:, col["psi"]])))[in_window]
    # prediction error: prediction made at t - horizon for t, against the actual position at t
    pred = series[:, [col["x_p"], col["y_p"], col["z_p"]]]
    pred_at = np.column_stack([np.interp(t_meas - horizon, t, pred[:, j]) for j in range(3)])
    valid = in_window & (t_meas - horizon >= t[0])
    pred_err = np.linalg.norm(pred_at - pos, axis=1)[valid]
    finite = np.isfinite(series).all()
    bounded = diverged_at is None and bool(finite)
    return FlightMetrics(
        rms_position_error_m=_nan_if_empty(err, lambda v: np.sqrt(np.mean(v**2))),
        max_position_error_m=_nan_if_empty(err, np.max),
        rms_yaw_error_rad=_nan_if_empty(yaw_err, lambda v: np.sqrt(np.mean(v**2))),
        rms_prediction_error_m=_nan_if_empty(pred_err, lambda v: np.sqrt(np.mean(v**2))),
        max_tilt_deg=float(np.nanmax(series[:, col["tilt_deg"]])),
        bounded=bounded,
        diverged_at_s=diverged_at,
        failure=failure if not bounded else None,
        metrics_window_s=window,
    )
