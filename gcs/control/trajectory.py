"""The desired trajectory, eq. (17), with take-off, blends and landing.

Eq. (17) (Section 5.2)::

    x_d = sin(pi t / 5) / 2,   y_d = sin(2 pi t / 5) / 2,
    z_d = -1 - sin(pi t / 10) / 2,   psi_d = sin(pi t / 20) / 2

docs/paper-notes.md C1: evaluated literally at t it does not start at a hover, so it
is evaluated at t - start_s (whole periods between 5 and 45 s: hover to
hover) and multiplied by a C^4 envelope that rises from 0 to 1 over
``blend_s`` after the start and falls back before the end.  Before the start
the vehicle takes off from the ground to z = -1 m; after the end it lands.
All blends use the degree-9 smoothstep (zero 1st..4th derivatives at both
ends), so the whole reference is C^4 and every derivative up to the fourth
is analytic.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from math import comb

#: Coefficients of the degree-9 smoothstep S(s) = s^5 (126 - 420 s + 540 s^2 - 315 s^3 + 70 s^4).
_SMOOTHSTEP9 = (0.0, 0.0, 0.0, 0.0, 0.0, 126.0, -420.0, 540.0, -315.0, 70.0)
MAX_ORDER = 4


def _poly_derivs(coeffs: tuple[float, ...], s: float, order: int) -> list[float]:
    """Value and derivatives 1..order of a polynomial at s."""
    out = []
    c = list(coeffs)
    for _ in range(order + 1):
        value = 0.0
        for a in reversed(c):
            value = value * s + a
        out.append(value)
        c = [i * c[i] for i in range(1, len(c))] or [0.0]
    return out


def smoothstep(t: float, t0: float, duration: float, order: int = MAX_ORDER) -> list[float]:
    """C^4 step from 0 (t <= t0) to 1 (t >= t0 + duration) and its time derivatives."""
    if t <= t0:
        return [0.0] * (order + 1)
    if t >= t0 + duration:
        return [1.0] + [0.0] * order
    s = (t - t0) / duration
    d = _poly_derivs(_SMOOTHSTEP9, s, order)
    return [d[k] / duration**k for k in range(order + 1)]


def _sine_derivs(amplitude: float, omega: float, t: float, order: int) -> list[float]:
    """A sin(w t) and its derivatives: A w^k sin(w t + k pi/2)."""
    return [amplitude * omega**k * math.sin(omega * t + k * math.pi / 2) for k in range(order + 1)]


@dataclass(frozen=True)
class LemniscateMission:
    """The Section 5 mission: take-off, eq. (17) from start_s to end_s, landing.

    Attributes
    ----------
    start_s, end_s : float
        Eq. (17) runs between these times [s] (paper: 5 and 45).
    blend_s : float
        Length of the C^4 envelope ramps after start_s and before end_s [s].
    takeoff_start_s, takeoff_s : float
        Take-off from the ground begins at takeoff_start_s and lasts takeoff_s [s].
    landing_delay_s, landing_s : float
        Landing begins landing_delay_s after end_s and lasts landing_s [s].
    hover_z_m : float
        Hover height of eq. (17) (z = -1 m, NED).
    landing_z_m : float
        Final height target; slightly below the floor (+z) so that the vehicle
        settles on it with thrust below its weight.
    origin : tuple of float
        (x, y, psi) offset of the whole mission [m, m, rad].
    """

    start_s: float = 5.0
    end_s: float = 45.0
    blend_s: float = 3.0
    takeoff_start_s: float = 0.5
    takeoff_s: float = 4.0
    landing_delay_s: float = 0.5
    landing_s: float = 4.0
    hover_z_m: float = -1.0
    landing_z_m: float = 0.1
    origin: tuple[float, float, float] = (0.0, 0.0, 0.0)

    @property
    def duration_s(self) -> float:
        """Time at which the landing is over [s]."""
        return self.end_s + self.landing_delay_s + self.landing_s + 0.5

    def derivatives(self, t: float, order: int = MAX_ORDER) -> list[list[float]]:
        """Desired [x, y, z, psi] and their time derivatives at time t.

        Returns
        -------
        list of list of float
            ``out[k][i]`` is the k-th derivative of component i of
            [x_d, y_d, z_d, psi_d] [m, rad, per s^k].
        """
        out = [[0.0] * 4 for _ in range(order + 1)]
        # take-off and landing (z only)
        up = smoothstep(t, self.takeoff_start_s, self.takeoff_s, order)
        land_t0 = self.end_s + self.landing_delay_s
        down = smoothstep(t, land_t0, self.landing_s, order)
        for k in range(order + 1):
            out[k][2] = self.hover_z_m * up[k] + (self.landing_z_m - self.hover_z_m) * down[k]
        if self.start_s < t < self.end_s:
            tau = t - self.start_s  # eq. (17) evaluated at t - start (docs/paper-notes.md C1)
            lem = (
                _sine_derivs(0.5, math.pi / 5.0, tau, order),
                _sine_derivs(0.5, 2.0 * math.pi / 5.0, tau, order),
                [-v for v in _sine_derivs(0.5, math.pi / 10.0, tau, order)],
                _sine_derivs(0.5, math.pi / 20.0, tau, order),
            )
            rise = smoothstep(t, self.start_s, self.blend_s, order)
            fall = smoothstep(t, self.end_s - self.blend_s, self.blend_s, order)
            env = [rise[k] - fall[k] for k in range(order + 1)]
            for i in range(4):
                for k in range(order + 1):
                    out[k][i] += sum(comb(k, j) * env[j] * lem[i][k - j] for j in range(k + 1))
        ox, oy, opsi = self.origin
        out[0][0] += ox
        out[0][1] += oy
        out[0][3] += opsi
        return out

    def future_desired(self, t: float, tau: float) -> list[list[float]]:
        """The future desired trajectory a_d(t) = s_d(t + tau) (Section 4), orders 0..2."""
        return self.derivatives(t + tau, order=2)
