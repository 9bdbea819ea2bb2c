"""Lemma 3: stability of the prediction-error dynamics (9a).

Each scalar channel of (9a) obeys e'(t) = -k e(t - tau) (the K0 coupling is
nilpotent and does not move the spectrum), with characteristic function
lambda + k exp(-tau lambda) = 0 and spectrum lambda = W(-tau k) / tau, eq.
(10) (NOTES item 6).  The rightmost root is on the principal branch W0, and
Re W0(n) < 0 iff -pi/2 < n < 0: the predictor converges iff tau k < pi/2.
"""

from __future__ import annotations

import cmath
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


def bias_channel_roots(tau: float, k: float, l: float, n_seeds: int = 24) -> list[complex]:
    """Roots of lambda^2 + (k lambda + l) exp(-tau lambda) near the right half-plane.

    The characteristic function of one velocity channel of the predictor with
    a bias state (README, "bias estimation"): e2' = e_d - k e2(t - tau),
    e_d' = -l e2(t - tau).  Newton's method from a grid of seeds covering
    Re in [-6/tau, 2/tau], Im in [0, 40/tau] (roots of this retarded
    quasi-polynomial recede to Re -> -inf along the chains, so the rightmost
    ones lie in that box).
    """
    tau = max(tau, 1e-9)
    roots: list[complex] = []
    for i in range(n_seeds):
        for j in range(6):
            lam = complex(-6.0 / tau + j * 1.6 / tau, i * 40.0 / (tau * n_seeds))
            for _ in range(60):
                ex = cmath.exp(-tau * lam)
                f = lam * lam + (k * lam + l) * ex
                df = 2 * lam + k * ex - tau * (k * lam + l) * ex
                if df == 0:
                    break
                step = f / df
                lam -= step
                if abs(step) < 1e-12 * (1 + abs(lam)):
                    break
            if abs(lam * lam + (k * lam + l) * cmath.exp(-tau * lam)) < 1e-8 * (1 + abs(lam) ** 2):
                if all(abs(lam - r) > 1e-6 for r in roots):
                    roots.append(lam)
    return sorted(roots, key=lambda r: -r.real)


def default_bias_gain(k: float) -> float:
    """l = 0.4 k^2: the fastest-decaying choice of l / k^2 (the roots scale with 1/tau when k = e^-1/tau).

    At k = e^-1/tau the rightmost root is about (-0.26 +- 0.17j) / tau; the pair
    becomes unstable above l = 2.5 k^2 or so.
    """
    return 0.4 * k * k


def check_bias_gains(tau: float, velocity_gains: Sequence[float], bias_gains: Sequence[float]) -> None:
    """Refuse bias gains whose channel lambda^2 + (k lambda + l) e^(-tau lambda) has a root with Re >= 0.

    This is the analogue of Lemma 3 for the extended predictor: with a
    constant bias the velocity/bias error pair converges iff every root lies
    in the open left half-plane (checked numerically, see :func:`bias_channel_roots`).
    """
    names = ("z", "psi", "x", "y")
    for name, k, l in zip(names, velocity_gains, bias_gains):
        if not (l > 0 and math.isfinite(l)):
            raise UnstablePredictorGains(f"bias gain l_{name} must be positive, got {l}")
        roots = bias_channel_roots(tau, k, l)
        if roots and roots[0].real >= 0.0:
            raise UnstablePredictorGains(
                f"bias estimator unstable on {name}: lambda^2 + (k lambda + l) e^(-tau lambda) has a root at "
                f"{roots[0]:.3g} (tau={tau:g} s, k={k:g}, l={l:g}); lower l"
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
