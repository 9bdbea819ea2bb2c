"""The delay from a sent attitude to the vehicle's attitude, measured in flight (beyond the paper,
docs/paper-notes.md B9).

Eq. (7) needs the delay tau from a command to its effect.  ``--measure-delay`` takes the link's TIMESYNC
round trip and ``--robust`` adds the vehicle's own latency, a prior fitted on a recorded flight.  Both
parts are indirect: the round trip holds the vehicle's time to answer a TIMESYNC, which is not its time to
act on a setpoint, and the prior is another vehicle's.  On ArduPilot's own ArduCopter SITL through a
0.1 s uplink the sum was 130 ms where the attitude followed the sent attitude 107-113 ms later; a
horizon 14-24 ms shorter cut the maximum tracking error from 25.6 to 14.6-17.3 mm (docs/robust.md).

What the predictor needs is measured here directly, on the ground clock: the sent roll and pitch
theta_s(t) (SET_ATTITUDE_TARGET as sent) against the vehicle's roll and pitch theta(t) (ATTITUDE, at the
time the vehicle took the sample), fitted as

    theta(t) = g * L[theta_s](t - D) + c

over a sliding window, where L is the autopilot's modelled attitude lag (the identity where the
autopilot follows its target, a first-order lag T where the predictor models one, B4), g a free gain and c a
constant per axis.
D is the horizon (eq. 7's tau): the command sent at t acts, as the modelled attitude and so as an
acceleration, on the measured state at t + D.

A fit counts when the window moved the sent attitude enough (:data:`MIN_EXCITATION_DEG`), the fit left
little of it (:data:`MAX_RELATIVE_RESIDUAL`) and its gain is plausible; the estimate is the median of
the last :data:`MEDIAN_OF` such fits, once there are :data:`MIN_COUNTED`.  Before that the horizon stays as
given.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np

#: Length of the fitted window [s] and how often a fit is made [s].
WINDOW_S = 4.0
EVERY_S = 0.5
#: The sent attitude's standard deviation in a window below which it says nothing [deg].
MIN_EXCITATION_DEG = 1.5
#: A fit counts when its residual is at most this fraction of the excitation.
MAX_RELATIVE_RESIDUAL = 0.04
#: Plausible gains of the attitude against the sent one.
GAIN_RANGE = (0.7, 1.4)
#: The searched delays [s] and the grid step [s] (refined by a parabola through the best three).
DELAY_RANGE_S = (0.0, 0.6)
GRID_STEP_S = 0.001
#: The coarse grid's step [s], searched first; the fine grid then covers its best point +- one coarse step.
COARSE_STEP_S = 0.01
#: At most this many measured samples enter a fit (a longer window is thinned evenly).
MAX_FIT_SAMPLES = 150
#: The estimate is the median of this many of the latest fits that counted, once there are MIN_COUNTED.
MEDIAN_OF = 5
MIN_COUNTED = 3


@dataclass(frozen=True)
class EchoFit:
    """One window's fit of the measured attitude against the sent attitude.

    Attributes
    ----------
    delay_s : float
        D [s]: the sent attitude (through the modelled lag) reappears in the measurement D later.
    gain : float
        g, the measured attitude over the (lagged) sent one.
    residual_deg : float
        RMS of the fit's residual over roll and pitch [deg].
    excitation_deg : float
        Standard deviation of the sent roll and pitch in the window [deg].
    samples : int
        Measured samples (roll and pitch pairs) in the fit.
    """

    delay_s: float
    gain: float
    residual_deg: float
    excitation_deg: float
    samples: int

    @property
    def counts(self) -> bool:
        """The fit is informative and good (excitation, residual and gain within the module's limits)."""
        return (self.excitation_deg >= MIN_EXCITATION_DEG
                and self.residual_deg <= MAX_RELATIVE_RESIDUAL * self.excitation_deg
                and GAIN_RANGE[0] <= self.gain <= GAIN_RANGE[1])


def lagged(t: np.ndarray, u: np.ndarray, lag_s: float) -> np.ndarray:
    """A first-order lag T of a held input sampled at times t (exact for an input held between samples).

    Parameters
    ----------
    t : ndarray, shape (n,)
        Increasing times [s].
    u : ndarray, shape (n, k)
        The input from each time to the next.
    lag_s : float
        T [s]; 0 returns u.

    Returns
    -------
    ndarray, shape (n, k)
        The lag's output at each time, started at the first input.
    """
    if not lag_s > 0.0:
        return u
    out = np.empty_like(u)
    out[0] = u[0]
    decay = np.exp(-np.diff(t) / lag_s)
    for i in range(1, len(t)):
        out[i] = u[i - 1] + (out[i - 1] - u[i - 1]) * decay[i - 1]
    return out


def fit_echo_delay(t_sent: np.ndarray, sent: np.ndarray, t_meas: np.ndarray, measured: np.ndarray,
                   lag_s: float = 0.0, delay_range_s: tuple[float, float] = DELAY_RANGE_S,
                   step_s: float = GRID_STEP_S) -> EchoFit | None:
    """Fit theta(t) = g L[theta_s](t - D) + c (module docstring) by D on a grid, refined by a parabola.

    Parameters
    ----------
    t_sent : ndarray, shape (n,)
        Times the attitudes were sent [s, ground clock].
    sent : ndarray, shape (n, k)
        Sent angles [rad] (roll and pitch, or one of them).
    t_meas : ndarray, shape (m,)
        Times the measured attitudes were taken [s, ground clock].
    measured : ndarray, shape (m, k)
        Measured angles [rad], the same axes.
    lag_s : float
        The modelled first-order attitude lag T [s] (0: none).
    delay_range_s : (float, float)
        Searched D [s].
    step_s : float
        Grid step [s].

    Returns
    -------
    EchoFit or None
        None when fewer than 20 measured samples have sent attitudes D_max before them.
    """
    if len(t_sent) < 2:
        return None
    lo, hi = delay_range_s
    keep = (t_meas - hi >= t_sent[0]) & (t_meas <= t_sent[-1] + lo)
    if keep.sum() < 20:
        return None
    stride = -(-int(keep.sum()) // MAX_FIT_SAMPLES)  # (every sample beyond that adds time, not information)
    tm, meas = t_meas[keep][::stride], measured[keep][::stride]
    u = lagged(t_sent, sent, lag_s)
    excitation = float(np.degrees(np.sqrt(np.mean(np.var(sent[t_sent >= tm[0] - hi], axis=0)))))
    meas = meas - meas.mean(axis=0)  # a steady offset per axis (an estimator's attitude bias) is no delay
    axes = sent.shape[1]

    def costs(delays: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Mean squared residual and gain per delay (all delays at once)."""
        times = (tm[None, :] - delays[:, None]).ravel()
        pred = np.stack([np.interp(times, t_sent, u[:, j]).reshape(len(delays), len(tm)) for j in range(axes)], 2)
        pred = pred - pred.mean(axis=1, keepdims=True)
        pp = np.sum(pred * pred, axis=(1, 2))
        g = np.where(pp > 0.0, np.sum(pred * meas[None], axis=(1, 2)) / np.where(pp > 0.0, pp, 1.0), 0.0)
        return np.mean((meas[None] - g[:, None, None] * pred) ** 2, axis=(1, 2)), g

    coarse = np.arange(lo, hi + 0.5 * COARSE_STEP_S, COARSE_STEP_S)
    best = float(coarse[int(np.argmin(costs(coarse)[0]))])
    delays = np.arange(max(lo, best - COARSE_STEP_S), min(hi, best + COARSE_STEP_S) + 0.5 * step_s, step_s)
    c, _ = costs(delays)
    i = int(np.argmin(c))
    d = float(delays[i])
    if 0 < i < len(delays) - 1:  # the parabola through the best grid point and its neighbours
        c0, c1, c2 = c[i - 1], c[i], c[i + 1]
        curvature = c0 - 2.0 * c1 + c2
        if curvature > 0.0:
            d += 0.5 * step_s * (c0 - c2) / curvature
    mse_a, gain_a = costs(np.array([d]))
    mse, gain = float(mse_a[0]), float(gain_a[0])
    return EchoFit(d, gain, float(np.degrees(math.sqrt(max(mse, 0.0)))), excitation, len(tm))


@dataclass
class EchoDelayEstimator:
    """The running estimate of one flight (mutable: its buffers).

    Feed it every sent attitude (:meth:`add_sent`) and every measured one with the time the vehicle took
    it (:meth:`add_measured`); :meth:`update` fits the last :data:`WINDOW_S` every :data:`EVERY_S` and
    returns the estimate (the median of the latest fits that counted) or None before there is one.

    Attributes
    ----------
    lag_s : float
        The modelled first-order attitude lag T [s] (0: the autopilot follows its target).
    fits : list of (float, EchoFit)
        Every fit made, with the time it was made [s].
    """

    lag_s: float = 0.0
    window_s: float = WINDOW_S
    fits: list = field(default_factory=list)
    _sent: deque = field(default_factory=deque)
    _measured: deque = field(default_factory=deque)
    _next_fit: float = -math.inf
    _counted: deque = field(default_factory=lambda: deque(maxlen=MEDIAN_OF))
    _estimate: float | None = None

    def add_sent(self, t: float, roll: float, pitch: float) -> None:
        """A setpoint's roll and pitch [rad] sent at ground time t [s]."""
        if self._sent and t <= self._sent[-1][0]:
            return
        self._sent.append((t, roll, pitch))

    def add_measured(self, t: float, roll: float, pitch: float) -> None:
        """The vehicle's roll and pitch [rad] taken at ground time t [s] (a repeated sample is ignored)."""
        if self._measured and t <= self._measured[-1][0]:
            return
        self._measured.append((t, roll, pitch))

    @property
    def estimate_s(self) -> float | None:
        """The median of the latest counted fits' D [s], or None."""
        return self._estimate

    def update(self, t: float) -> float | None:
        """Fit the window ending at t [s] when one is due; the estimate (or None)."""
        if t < self._next_fit:
            return self._estimate
        self._next_fit = t + EVERY_S
        keep_from = t - self.window_s - DELAY_RANGE_S[1] - 0.1
        for buf in (self._sent, self._measured):
            while buf and buf[0][0] < keep_from:
                buf.popleft()
        meas = [m for m in self._measured if m[0] >= t - self.window_s]
        if len(meas) < 20 or len(self._sent) < 20:
            return self._estimate
        s = np.array(self._sent)
        m = np.array(meas)
        fit = fit_echo_delay(s[:, 0], s[:, 1:], m[:, 0], m[:, 1:], self.lag_s)
        if fit is not None:
            self.fits.append((t, fit))
            if fit.counts:
                self._counted.append(fit.delay_s)
                if len(self._counted) >= MIN_COUNTED:
                    self._estimate = float(np.median(self._counted))
        return self._estimate


def echo_summary(estimator: EchoDelayEstimator) -> dict:
    """summary.json's ``echo_delay``: the estimate, when it was first there, and every fit (rounded)."""
    counted = [(t, f) for t, f in estimator.fits if f.counts]
    return {
        "estimate_s": estimator.estimate_s,
        "first_counted_at_s": counted[0][0] if counted else None,
        "fits_counted": len(counted),
        "fits": [{"t_s": round(t, 2), "delay_s": round(f.delay_s, 4), "gain": round(f.gain, 3),
                  "residual_deg": round(f.residual_deg, 3), "excitation_deg": round(f.excitation_deg, 2),
                  "counts": f.counts} for t, f in estimator.fits],
    }
