"""The measured velocity's offset from the measured position's rate (beyond the paper, docs/paper-notes.md B7).

An autopilot's navigation filter reports a position and a velocity that need not agree: ArduCopter's EKF3
(ArduPilot's own SITL, every recorded flight) reports a horizontal velocity about 15 mm/s off the rate of
its own reported position, for the whole flight.  Eq. (7) injects both errors, so at rest its prediction
settles where its velocity row agrees with the measured velocity and its position row then keeps an error
of offset / k on every axis (about 6 mm at the paper's k = e^-1 / tau): the law tracks the prediction, and
the vehicle sits that far from the reference.

The observer here (per axis, critically damped, bandwidth w)::

    p_hat' = (v_m - b) + 2 w (p_m - p_hat)
    b'     = -w^2 (p_m - p_hat)

estimates the offset b of the measured velocity v_m from the rate of the measured position p_m; the
predictor is given v_m - b.  Above w the velocity is the measured one (no position noise is
differentiated); below w it is the measured position's rate.  With consistent measurements b stays
at zero and eq. (7) is unchanged.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

#: (position, velocity) indices of the reduced state (z, psi, dz, dpsi, x, y, dx, dy) the observer corrects.
AXES = ((0, 2), (4, 6), (5, 7))
#: The longest step integrated in one go [s]; longer gaps between measurements are split.
MAX_STEP_S = 0.02
#: A gap between measurements [s] after which the position estimate restarts at the measurement.
RESEED_GAP_S = 0.5
#: The largest offset the observer removes [m/s]: an estimator whose velocity and position part by more is
#: broken (a PX4 SITL whose GPS had stopped showed 5-7 m/s), and is not to be "corrected".
MAX_OFFSET_M_S = 0.5


def velocity_offset_step(p_hat: float, b: float, p_m: float, v_m: float, omega: float, dt: float) -> tuple:
    """One step ``dt`` [s] of the observer (leaf; the residual taken at the step's midpoint).

    Parameters
    ----------
    p_hat : float
        The observer's position at the start of the step [m].
    b : float
        The estimated velocity offset [m/s].
    p_m, v_m : float
        The measured position [m] and velocity [m/s] at the step's midpoint (same frame, NED).
    omega : float
        w [rad/s]; ``omega * dt`` must stay below 1.
    dt : float
        [s].

    Returns
    -------
    tuple
        (p_hat, b) at the end of the step.  A measurement moving at its own velocity leaves the
        residual, and so b, at zero.
    """
    r = p_m - (p_hat + 0.5 * dt * (v_m - b))
    b = b - omega * omega * r * dt
    p_hat = p_hat + (v_m - b + 2.0 * omega * r) * dt
    return p_hat, b


@dataclass
class VelocityOffsetObserver:
    """The observer of the module docstring on the z, x and y channels of the reduced state.

    Parameters
    ----------
    bandwidth_hz : float
        w / 2 pi [Hz]; > 0 and at most 2 Hz.

    The offsets are kept within +-:data:`MAX_OFFSET_M_S`.
    """

    bandwidth_hz: float
    #: Estimated offsets (z, x, y) of the measured velocity from the measured position's rate [m/s].
    offset: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    _position: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0], repr=False)
    _last: tuple[float, list[float]] | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        if not (0.0 < self.bandwidth_hz <= 2.0):
            raise ValueError(f"velocity offset bandwidth must be in (0, 2] Hz, got {self.bandwidth_hz}")

    def reset(self) -> None:
        """Forget everything (a new flight)."""
        self.offset = [0.0, 0.0, 0.0]
        self._last = None

    def correct(self, measured_time: float, measured_state: Sequence[float]) -> list[float]:
        """The measured state with its z, x, y velocities corrected by the estimated offsets.

        Advances the observer over the time since the previous measurement with that measurement held
        (the same measurement given twice does not advance it).

        Parameters
        ----------
        measured_time : float
            When the measurement was taken [s] (ground clock).
        measured_state : sequence of 8 floats
            (z, psi, dz, dpsi, x, y, dx, dy) as measured (NED).
        """
        s = list(measured_state)
        last = self._last
        if last is None or measured_time - last[0] > RESEED_GAP_S or measured_time < last[0]:
            self._position = [s[p] for p, _ in AXES]
        elif measured_time > last[0]:
            omega = 2.0 * math.pi * self.bandwidth_hz
            prev = last[1]
            span = measured_time - last[0]
            n = max(1, math.ceil(span / MAX_STEP_S))
            h = span / n
            for i, (p, v) in enumerate(AXES):
                p_hat, b = self._position[i], self.offset[i]
                for j in range(n):  # the measurement linear between the two samples
                    w = (j + 0.5) / n
                    p_m = prev[p] + w * (s[p] - prev[p])
                    v_m = prev[v] + w * (s[v] - prev[v])
                    p_hat, b = velocity_offset_step(p_hat, b, p_m, v_m, omega, h)
                    b = MAX_OFFSET_M_S if b > MAX_OFFSET_M_S else (-MAX_OFFSET_M_S if b < -MAX_OFFSET_M_S else b)
                self._position[i], self.offset[i] = p_hat, b
        self._last = (measured_time, list(s))  # as measured (s is corrected below)
        for i, (_, v) in enumerate(AXES):
            s[v] -= self.offset[i]
        return s
