"""Identify the autopilot's attitude response from flight data (beyond the paper).

Model: the measured roll/pitch follow the commanded ones through the round
trip d (uplink, plus downlink since ATTITUDE comes back late) and a
first-order lag T with gain K::

    theta_m[k] = a theta_m[k-1] + b theta_c[k-1-n],   a = exp(-dt/T),  K = b / (1 - a)

fitted by least squares over both axes, n = round(d / dt) ticks.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class LagEstimate:
    """A first-order lag fitted to commanded vs measured attitude.

    Attributes
    ----------
    time_constant_s : float
        T [s] beyond the round trip.
    gain : float
        K (1 = the attitude reaches its target).
    delay_s : float
        The pure delay assumed (the measured round trip) [s].
    residual_rad : float
        RMS one-step prediction residual [rad].
    samples : int
    """

    time_constant_s: float
    gain: float
    delay_s: float
    residual_rad: float
    samples: int

    def as_dict(self) -> dict:
        """JSON-ready."""
        return {"time_constant_s": self.time_constant_s, "gain": self.gain, "delay_s": self.delay_s,
                "residual_rad": self.residual_rad, "samples": self.samples}


def identify_attitude_lag(
    t: np.ndarray, commanded: np.ndarray, measured: np.ndarray, delay_s: float
) -> LagEstimate | None:
    """Fit T and K on uniformly sampled rows.

    Parameters
    ----------
    t : (N,) array
        Tick times [s] (uniform spacing).
    commanded, measured : (N, 2) arrays
        Commanded and measured (roll, pitch) [rad].
    delay_s : float
        Pure delay between command and its effect in the measurements [s].

    Returns
    -------
    LagEstimate or None
        None when the data do not excite the attitude (or the fit is not a stable lag).
    """
    if len(t) < 50:
        return None
    dt = float(np.median(np.diff(t)))
    n = max(0, int(round(delay_s / dt)))
    rows_y, rows_x = [], []
    for axis in range(2):
        y = measured[:, axis]
        u = commanded[:, axis]
        k0 = n + 1
        if len(y) <= k0 + 10:
            return None
        rows_y.append(y[k0:])
        rows_x.append(np.column_stack([y[k0 - 1 : -1], u[: len(y) - k0]]))
    y_all = np.concatenate(rows_y)
    x_all = np.vstack(rows_x)
    if np.std(x_all[:, 1]) < 1e-4:
        return None
    coef, *_ = np.linalg.lstsq(x_all, y_all, rcond=None)
    a, b = float(coef[0]), float(coef[1])
    if not (0.0 < a < 1.0):
        return None
    residual = float(np.sqrt(np.mean((x_all @ coef - y_all) ** 2)))
    return LagEstimate(-dt / math.log(a), b / (1.0 - a), n * dt, residual, len(y_all))
