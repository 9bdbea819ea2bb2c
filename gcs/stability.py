"""Lemma 3: stability of the prediction-error dynamics (9a).

Each scalar channel of (9a) obeys e'(t) = -k e(t - tau) (the K0 coupling is
nilpotent and does not move the spectrum), with characteristic function
lambda + k exp(-tau lambda) = 0 and spectrum lambda = W(-tau k) / tau, eq.
(10) (NOTES item 6).  The rightmost root is on the principal branch W0, and
Re W0(n) < 0 iff -pi/2 < n < 0: the predictor converges iff tau k < pi/2.
"""

from __future__ import annotations

import math
import sys
from collections.abc import Sequence

from scipy.special import lambertw

LEMMA3_LIMIT = math.pi / 2.0
#: The branch point of the Lambert W function, W(-1/e) = -1 on W0 and W-1.
_BRANCH_POINT = -math.exp(-1.0)


class UnstablePredictorGains(ValueError):
    """Raised when predictor gains violate Lemma 3 (tau k_i < pi/2)."""


def _lambert_w(n: float, branch: int) -> complex:
    """scipy's lambertw on one branch, with the branch point handled.

    ``scipy.special.lambertw(-1/e)`` returns NaN, yet -1/e is exactly the
    argument of the paper's gain choice (tau k = e^-1): there W0 = W-1 = -1.
    """
    if branch in (0, -1) and abs(n - _BRANCH_POINT) <= 4.0 * sys.float_info.epsilon * -_BRANCH_POINT:
        return complex(-1.0)
    return complex(lambertw(n, branch))


def paper_predictor_gain(tau: float) -> float:
    """The paper's choice k = e^-1 / tau (Section 5.1): a double root at -1/tau."""
    return math.exp(-1.0) / tau


def rightmost_root(tau: float, k: float) -> complex:
    """Rightmost root of lambda + k exp(-tau lambda), eq. (10) on branch W0 [1/s].

    For tau = 0 the channel is e' = -k e and the root is -k.
    """
    if tau <= 0.0:
        return complex(-k)
    return _lambert_w(-tau * k, 0) / tau


def spectrum(tau: float, k: float, branches: Sequence[int] = (0, -1, 1, -2, 2)) -> list[complex]:
    """Roots lambda = W_b(-tau k) / tau on the given Lambert-W branches, eq. (10) [1/s]."""
    return [_lambert_w(-tau * k, b) / tau for b in branches]


def decay_rate(tau: float, k: float) -> float:
    """Re W0(-tau k) / tau: the exponential rate of the slowest error mode [1/s]."""
    return rightmost_root(tau, k).real


def check_predictor_gains(tau: float, gains: Sequence[float]) -> None:
    """Refuse predictor gains that Lemma 3 says are unstable.

    Parameters
    ----------
    tau : float
        Predictor horizon (the input delay) [s].
    gains : sequence of float
        k_1 .. k_8 of eq. (7) [1/s].

    Raises
    ------
    UnstablePredictorGains
        If some k_i <= 0 or tau k_i >= pi/2; the message names Lemma 3, tau,
        the offending gain and the limit.
    """
    if not (tau >= 0.0 and math.isfinite(tau)):
        raise UnstablePredictorGains(f"Lemma 3 needs a finite delay tau >= 0, got tau={tau}")
    for i, k in enumerate(gains, start=1):
        if not (k > 0.0 and math.isfinite(k)):
            raise UnstablePredictorGains(f"Lemma 3 needs positive predictor gains, got k_{i}={k}")
        if tau > 0.0 and tau * k >= LEMMA3_LIMIT:
            raise UnstablePredictorGains(
                f"Lemma 3 violated: tau*k_{i} = {tau:g} s * {k:g} 1/s = {tau * k:.4g} >= pi/2; "
                f"the predictor diverges (need k_{i} < pi/(2 tau) = {LEMMA3_LIMIT / tau:.4g} 1/s)"
            )


def simulate_error_channel(
    tau: float, k: float, duration: float, dt: float = 1e-3, e0: float = 1.0
) -> tuple[list[float], list[float]]:
    """Integrate one channel of (9a), e'(t) = -k e(t - tau), with e = e0 for t <= 0.

    Forward Euler with the delay an exact number of steps; used to check
    Lemma 3 numerically.  Returns (times, errors).
    """
    lag = round(tau / dt)
    n = round(duration / dt)
    e = [e0] * (lag + 1)
    times = [0.0]
    for i in range(n):
        e.append(e[-1] - dt * k * e[-1 - lag])
        times.append((i + 1) * dt)
    return times, e[lag:]
