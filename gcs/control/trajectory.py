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
from typing import NamedTuple

#: Coefficients of the degree-9 smoothstep S(s) = s^5 (126 - 420 s + 540 s^2 - 315 s^3 + 70 s^4).
_SMOOTHSTEP9 = (0.0, 0.0, 0.0, 0.0, 0.0, 126.0, -420.0, 540.0, -315.0, 70.0)
MAX_ORDER = 4


def _derivative_table(coeffs: tuple[float, ...], orders: int) -> tuple[tuple[float, ...], ...]:
    """Coefficients (ascending powers, zero-padded) of a polynomial and its derivatives 1..orders-1."""
    table = []
    c = list(coeffs)
    for _ in range(orders):
        table.append(tuple(c) + (0.0,) * (len(coeffs) - len(c)))
        c = [i * c[i] for i in range(1, len(c))] or [0.0]
    return tuple(table)


#: _SMOOTHSTEP9 and its derivatives 1..9, zero-padded to 10 coefficients each.
_SMOOTHSTEP9_DERIVS = _derivative_table(_SMOOTHSTEP9, len(_SMOOTHSTEP9))
#: comb(k, j) for k, j <= MAX_ORDER (the Leibniz rule), as floats.
_BINOMIAL = tuple(tuple(float(comb(k, j)) for j in range(MAX_ORDER + 1)) for k in range(MAX_ORDER + 1))


# --------------------------------------------------------------------------------------------------
# Leaf functions: plain Python on floats and tuples, numba-compilable as they stand (gcs.sim.fastsim
# compiles these very functions; LemniscateMission.derivatives runs them as Python).
# --------------------------------------------------------------------------------------------------
def smoothstep_derivative(t: float, t0: float, duration: float, k: int) -> float:
    """The k-th time derivative of the C^4 step from 0 (t <= t0) to 1 (t >= t0 + duration) [1/s^k]."""
    if t <= t0:
        return 0.0
    if t >= t0 + duration:
        return 1.0 if k == 0 else 0.0
    if k >= len(_SMOOTHSTEP9_DERIVS):
        return 0.0
    s = (t - t0) / duration
    c = _SMOOTHSTEP9_DERIVS[k]
    value = 0.0
    for j in range(len(c) - 1, -1, -1):
        value = value * s + c[j]
    return value / math.pow(duration, k)


def _step_derivatives(t: float, t0: float, duration: float, order: int) -> tuple:
    """Orders 0..MAX_ORDER of :func:`smoothstep_derivative` (zeros above ``order``)."""
    return (
        smoothstep_derivative(t, t0, duration, 0),
        smoothstep_derivative(t, t0, duration, 1) if order >= 1 else 0.0,
        smoothstep_derivative(t, t0, duration, 2) if order >= 2 else 0.0,
        smoothstep_derivative(t, t0, duration, 3) if order >= 3 else 0.0,
        smoothstep_derivative(t, t0, duration, 4) if order >= 4 else 0.0,
    )


def _sine_derivative(amplitude: float, omega: float, t: float, k: int) -> float:
    """The k-th derivative of A sin(w t): A w^k sin(w t + k pi/2)."""
    return amplitude * math.pow(omega, k) * math.sin(omega * t + k * math.pi / 2)


def _sine_derivatives(amplitude: float, omega: float, t: float, order: int) -> tuple:
    """Orders 0..MAX_ORDER of :func:`_sine_derivative` (zeros above ``order``)."""
    return (
        _sine_derivative(amplitude, omega, t, 0),
        _sine_derivative(amplitude, omega, t, 1) if order >= 1 else 0.0,
        _sine_derivative(amplitude, omega, t, 2) if order >= 2 else 0.0,
        _sine_derivative(amplitude, omega, t, 3) if order >= 3 else 0.0,
        _sine_derivative(amplitude, omega, t, 4) if order >= 4 else 0.0,
    )


def lemniscate_setpoint(t: float, order: int, m, out) -> None:
    """The desired [x, y, z, psi] of the mission and its derivatives at t, eq. (17) with blends (leaf).

    Parameters
    ----------
    t : float
        Mission time [s].
    order : int
        Highest derivative, 0..MAX_ORDER.
    m : MissionTimes
        The mission's times and heights (see :meth:`LemniscateMission.times`).
    out : 2-D indexable, at least (order + 1) x 4, written
        ``out[k][i]`` = k-th derivative of component i of [x_d, y_d, z_d, psi_d] [m, rad, per s^k] (NED).
    """
    # take-off and landing (z only)
    up = _step_derivatives(t, m.takeoff_start_s, m.takeoff_s, order)
    down = _step_derivatives(t, m.landing_start_s, m.landing_s, order)
    for k in range(order + 1):
        out[k][0] = 0.0
        out[k][1] = 0.0
        out[k][2] = m.hover_z_m * up[k] + (m.landing_z_m - m.hover_z_m) * down[k]
        out[k][3] = 0.0
    if m.start_s < t < m.end_s:
        tau = t - m.start_s  # eq. (17) evaluated at t - start (docs/paper-notes.md C1)
        rise = _step_derivatives(t, m.start_s, m.blend_s, order)
        fall = _step_derivatives(t, m.end_s - m.blend_s, m.blend_s, order)
        env = (rise[0] - fall[0], rise[1] - fall[1], rise[2] - fall[2], rise[3] - fall[3], rise[4] - fall[4])
        for i in range(4):
            # eq. (17): x_d = sin(pi t / 5) / 2, y_d = sin(2 pi t / 5) / 2, z_d = -1 - sin(pi t / 10) / 2,
            # psi_d = sin(pi t / 20) / 2 (the -1 of z_d is the hover height above)
            if i == 0:
                lem = _sine_derivatives(0.5, math.pi / 5.0, tau, order)
            elif i == 1:
                lem = _sine_derivatives(0.5, 2.0 * math.pi / 5.0, tau, order)
            elif i == 2:
                pos = _sine_derivatives(0.5, math.pi / 10.0, tau, order)
                lem = (-pos[0], -pos[1], -pos[2], -pos[3], -pos[4])
            else:
                lem = _sine_derivatives(0.5, math.pi / 20.0, tau, order)
            for k in range(order + 1):
                # Leibniz rule: (env * eq. 17)^(k) = sum_j C(k, j) env^(j) lem^(k - j), summed left to right
                acc = 0.0
                for j in range(k + 1):
                    acc += _BINOMIAL[k][j] * env[j] * lem[k - j]
                out[k][i] = out[k][i] + acc
    out[0][0] = out[0][0] + m.origin_x_m
    out[0][1] = out[0][1] + m.origin_y_m
    out[0][2] = out[0][2] + m.ground_z_m
    out[0][3] = out[0][3] + m.origin_psi_rad


#: The leaf functions of this module, for the compiled engine (gcs.sim.fastsim compiles them).
LEAVES = (smoothstep_derivative, _step_derivatives, _sine_derivative, _sine_derivatives, lemniscate_setpoint)


def smoothstep(t: float, t0: float, duration: float, order: int = MAX_ORDER) -> list[float]:
    """C^4 step from 0 (t <= t0) to 1 (t >= t0 + duration) and its time derivatives 0..order."""
    return [smoothstep_derivative(t, t0, duration, k) for k in range(order + 1)]


class MissionTimes(NamedTuple):
    """The numbers :func:`lemniscate_setpoint` needs (a plain record the compiled engine can take).

    Times in s, heights in m (NED, +z down), origin in m, m, rad.
    """

    start_s: float
    end_s: float
    blend_s: float
    takeoff_start_s: float
    takeoff_s: float
    landing_start_s: float
    landing_s: float
    hover_z_m: float
    landing_z_m: float
    origin_x_m: float
    origin_y_m: float
    origin_psi_rad: float
    ground_z_m: float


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
    ground_z_m : float
        The local z of the ground the vehicle takes off from [m, NED]; ``hover_z_m`` and ``landing_z_m`` are
        heights above it (a real autopilot's estimate need not put the ground at z = 0: PX4's EKF2 on its
        GPS height had the grounded vehicle at z = -0.55 m, and the mission's first second then failed).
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
    ground_z_m: float = 0.0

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
        if not 0 <= order <= MAX_ORDER:
            raise ValueError(f"derivative order must be in 0..{MAX_ORDER}, got {order}")
        out = [[0.0] * 4 for _ in range(order + 1)]
        lemniscate_setpoint(t, order, self.times, out)
        return out

    @property
    def times(self) -> MissionTimes:
        """This mission as the record :func:`lemniscate_setpoint` takes."""
        ox, oy, opsi = self.origin
        return MissionTimes(self.start_s, self.end_s, self.blend_s, self.takeoff_start_s, self.takeoff_s,
                            self.end_s + self.landing_delay_s, self.landing_s, self.hover_z_m, self.landing_z_m,
                            ox, oy, opsi, self.ground_z_m)

    def future_desired(self, t: float, tau: float) -> list[list[float]]:
        """The future desired trajectory a_d(t) = s_d(t + tau) (Section 4), orders 0..2."""
        return self.derivatives(t + tau, order=2)
