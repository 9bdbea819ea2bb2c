"""Flight metrics shared by the offline simulator and the real-time ground station."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, replace

import numpy as np

from gcs.control.controller import SafetyLimits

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
class FailureCriterion:
    """When a flight counts as failed although it did not blow up (docs/paper-notes.md C12).

    A flight fails at the first moment one of these holds (checked on the whole time series, take-off
    and landing included):

    - the position error ||[x, y, z] - [x_d, y_d, z_d]|| has been above ``max_position_error_m`` for
      more than ``position_error_time_s`` in total within the last ``window_s``;
    - the tilt has been above ``max_tilt_deg`` for more than ``tilt_time_s`` in total within the last
      ``window_s``;
    - the vehicle is outside the geofence: the box around the desired path's extent over the flight
      grown by ``geofence_margin_m`` on every side.

    Attributes
    ----------
    max_position_error_m : float
        Position error limit [m] (default 0.5).
    position_error_time_s : float
        Time above it that fails the flight [s] (default 1).
    max_tilt_deg : float or None
        Tilt limit [deg]; None: the ground's own limit, ``SafetyLimits.max_tilt_rad`` (35 deg unless
        ``--max-tilt-deg``), filled in by :meth:`with_tilt_limit`.
    tilt_time_s : float
        Time above it that fails the flight [s] (default 0.5).
    window_s : float
        The sliding window both times are counted in [s] (default 2).
    geofence_margin_m : float
        Geofence margin around the mission's extent [m] (default 2).
    """

    max_position_error_m: float = 0.5
    position_error_time_s: float = 1.0
    max_tilt_deg: float | None = None
    tilt_time_s: float = 0.5
    window_s: float = 2.0
    geofence_margin_m: float = 2.0

    def __post_init__(self) -> None:
        for name in ("max_position_error_m", "position_error_time_s", "tilt_time_s", "window_s",
                     "geofence_margin_m"):
            value = getattr(self, name)
            if not (value > 0 and math.isfinite(value)):
                raise ValueError(f"failure criterion: {name} must be a positive number, got {value}")
        if self.max_tilt_deg is not None and not 0 < self.max_tilt_deg < 180:
            raise ValueError(f"failure criterion: max_tilt_deg must be in (0, 180) deg, got {self.max_tilt_deg}")
        for name in ("position_error_time_s", "tilt_time_s"):
            if getattr(self, name) > self.window_s:
                raise ValueError(f"failure criterion: {name} = {getattr(self, name)} s is longer than its "
                                 f"window_s = {self.window_s} s")

    def with_tilt_limit(self, max_tilt_rad: float) -> FailureCriterion:
        """This criterion with ``max_tilt_deg`` set from the ground's tilt limit [rad] unless already given."""
        return self if self.max_tilt_deg is not None else replace(self, max_tilt_deg=math.degrees(max_tilt_rad))

    @property
    def tilt_limit_deg(self) -> float:
        """The tilt limit in use [deg] (the default safety limit when none was filled in)."""
        return self.max_tilt_deg if self.max_tilt_deg is not None else math.degrees(SafetyLimits().max_tilt_rad)


def time_over_limit(t: np.ndarray, over: np.ndarray, window_s: float) -> np.ndarray:
    """For each sample, the time [s] spent over a limit within the window (t - window_s, t].

    Parameters
    ----------
    t : ndarray
        Sample times, ascending [s].
    over : ndarray of bool
        The quantity is over its limit at each sample; a sample holds until the next one.
    window_s : float
        Window length [s].

    Returns
    -------
    ndarray
        Time over the limit [s] up to each sample.
    """
    if t.size == 0:
        return np.zeros(0)
    held = np.diff(t, prepend=t[0])  # the time from the previous sample to this one
    over_before = np.concatenate([[False], over[:-1]])  # that interval belongs to the previous sample
    accumulated = np.cumsum(np.where(over_before, held, 0.0))
    start = np.searchsorted(t, t - window_s, side="left")
    return accumulated - accumulated[start]


def check_failure(series: np.ndarray, columns: Sequence[str],
                  criterion: FailureCriterion) -> tuple[float, str] | None:
    """The first moment a time series meets the failure criterion, and why.

    Parameters
    ----------
    series : ndarray
        Rows with at least t, x, y, z, x_d, y_d, z_d, tilt_deg (:data:`COLUMNS`) [s, m, deg].
    columns : sequence of str
    criterion : FailureCriterion

    Returns
    -------
    (t, text) or None
        Time of failure [s] and a one-line reason ending in ``at T s``; None if the flight passes.
    """
    if series.size == 0:
        return None
    col = {name: i for i, name in enumerate(columns)}
    t = series[:, col["t"]]
    pos = series[:, [col["x"], col["y"], col["z"]]]
    des = series[:, [col["x_d"], col["y_d"], col["z_d"]]]
    err = np.linalg.norm(des - pos, axis=1)
    tilt = series[:, col["tilt_deg"]]
    found: list[tuple[float, str]] = []
    c = criterion
    checks = (
        (err, c.max_position_error_m, c.position_error_time_s, "position error above {:g} m", "m"),
        (tilt, c.tilt_limit_deg, c.tilt_time_s, "tilt above {:g} deg", "deg"),
    )
    for values, limit, time_s, what, unit in checks:
        over = ~(values <= limit)  # NaN counts as over
        exceeded = np.flatnonzero(time_over_limit(t, over, c.window_s) > time_s)
        if exceeded.size:
            i = int(exceeded[0])
            peak = float(np.nanmax(values[: i + 1]))
            found.append((float(t[i]), f"{what.format(round(limit, 3))} for more than {time_s:g} s within "
                                       f"{c.window_s:g} s at {t[i]:.2f} s (peak {peak:.3g} {unit})"))
    lo = np.nanmin(des, axis=0) - c.geofence_margin_m
    hi = np.nanmax(des, axis=0) + c.geofence_margin_m
    outside = np.flatnonzero(np.any((pos < lo) | (pos > hi), axis=1))
    if outside.size:
        i = int(outside[0])
        axis = int(np.argmax((lo - pos[i]).clip(0) + (pos[i] - hi).clip(0)))
        name = "xyz"[axis]
        found.append((float(t[i]), f"left the geofence ({c.geofence_margin_m:g} m around the mission) at "
                                   f"{t[i]:.2f} s ({name} = {pos[i, axis]:.2f} m, fence "
                                   f"{lo[axis]:.2f} .. {hi[axis]:.2f} m)"))
    return min(found) if found else None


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
        False when the flight failed: it blew up or was stopped (NaN, tilt past 80 deg, ground impact,
        Assumption 5 violated, a real flight ended early), or it met the :class:`FailureCriterion`
        (position error, tilt, geofence).
    diverged_at_s : float or None
        When it failed [s]: the stop or the moment the criterion was met, whichever came first.
    failure : str or None
        Why it was not bounded (the criterion's reason names the limit and the time).
    metrics_window_s : tuple of float
    failure_criterion : FailureCriterion or None
        The limits it was judged by.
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
    failure_criterion: FailureCriterion | None = None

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
    criterion: FailureCriterion | None = None,
) -> FlightMetrics:
    """Metrics and verdict from a time series with at least the columns of :data:`COLUMNS`.

    Parameters
    ----------
    series : ndarray
    columns : sequence of str
    horizon : float
        Prediction horizon [s].
    diverged_at : float or None
        When the run was stopped [s] (None: it ran to its end).
    failure : str or None
        Why it was stopped.
    window : tuple of float
        Metrics window [s].
    criterion : FailureCriterion, optional
        The failure criterion (default :class:`FailureCriterion` with the default tilt limit).

    Returns
    -------
    FlightMetrics
        Bounded only when the run was not stopped, every value is finite and the criterion was not met.
    """
    criterion = criterion if criterion is not None else FailureCriterion()
    col = {name: i for i, name in enumerate(columns)}
    if series.size == 0:
        return FlightMetrics(*(float("nan"),) * 5, False, diverged_at, failure or "no data", window, criterion)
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
    finite = bool(np.isfinite(series).all())
    verdict = check_failure(series, columns, criterion)
    if verdict is not None and (diverged_at is None or verdict[0] <= diverged_at):
        failed_at = verdict[0]
        if diverged_at is not None and failure != verdict[1]:  # then stopped: say both
            failure = f"{verdict[1]}; then {failure or 'stopped'} at {diverged_at:.2f} s"
        elif diverged_at is not None:  # stopped by the criterion itself, in flight (--on-failure land)
            failure = verdict[1]
        else:
            failure = verdict[1]
    else:
        failed_at = diverged_at
        if diverged_at is None and not finite:
            failure = failure or "non-finite values in the time series"
    bounded = diverged_at is None and finite and verdict is None
    return FlightMetrics(
        rms_position_error_m=_nan_if_empty(err, lambda v: np.sqrt(np.mean(v**2))),
        max_position_error_m=_nan_if_empty(err, np.max),
        rms_yaw_error_rad=_nan_if_empty(yaw_err, lambda v: np.sqrt(np.mean(v**2))),
        rms_prediction_error_m=_nan_if_empty(pred_err, lambda v: np.sqrt(np.mean(v**2))),
        max_tilt_deg=float(np.nanmax(series[:, col["tilt_deg"]])),
        bounded=bounded,
        diverged_at_s=failed_at if not bounded else None,
        failure=failure if not bounded else None,
        metrics_window_s=window,
        failure_criterion=criterion,
    )
