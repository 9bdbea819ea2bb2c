"""Lemma 3: stability of the prediction-error dynamics (9a).

Each scalar channel of (9a) obeys e'(t) = -k e(t - tau) (the K0 coupling is
nilpotent and does not move the spectrum), with characteristic function
lambda + k exp(-tau lambda) = 0 and spectrum lambda = W(-tau k) / tau, eq.
(10) (docs/paper-notes.md P6).  The rightmost root is on the principal branch W0, and
Re W0(n) < 0 iff -pi/2 < n < 0: the predictor converges iff tau k < pi/2.
"""

from __future__ import annotations

import cmath
import functools
import math
import sys
from collections.abc import Callable, Sequence

import numpy as np
from scipy.special import lambertw

LEMMA3_LIMIT = math.pi / 2.0
#: Up to this degree the sampled error polynomial's roots are all computed (eigenvalues); beyond, the
#: dominant ones are refined from Lemma 3's (:func:`sampled_error_radius`).
_EXACT_MAX_DEGREE = 64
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


def sampled_error_radius(tau: float, k: float, period: float) -> float:
    """Spectral radius of one error channel of eq. (7) as the ground loop runs it, sampled every ``period``.

    The loop holds the injected error over each period and reads a_p(t - tau) from the prediction history by
    linear interpolation (docs/paper-notes.md C10), so with d = tau / period = m + f (m whole, 0 <= f < 1) the
    error x of a channel x' = -k x(t - tau) obeys, tick to tick,
    x[n+1] = x[n] - k T ((1 - f) x[n-m] + f x[n-m-1]): the sampled counterpart of Lemma 3's scalar
    equation.  It is stable iff the radius is < 1.  For a period much shorter than tau it tends to Lemma 3;
    with tau of the order of the period or shorter, a large k (the paper's e^-1 / tau) breaks it even
    though tau k < pi/2.

    Parameters
    ----------
    tau : float
        Predictor horizon [s].
    k : float
        Predictor gain [1/s].
    period : float
        Ground loop period T [s].
    """
    d = tau / period
    m = int(math.floor(d + 1e-12))
    f = max(0.0, d - m)
    kt = k * period
    if m + 2 <= _EXACT_MAX_DEGREE:
        # characteristic polynomial z^(m+2) - z^(m+1) + kT (1 - f) z + kT f, highest power first
        coeffs = np.zeros(m + 3)
        coeffs[0], coeffs[1] = 1.0, -1.0
        coeffs[m + 1] += kt * (1.0 - f)
        coeffs[m + 2] += kt * f
        return float(np.max(np.abs(np.roots(coeffs))))

    # many periods of delay: all m + 2 roots by eigenvalues would cost O(m^3) (9 s at tau = 1 s, 1 kHz); the
    # largest ones lie next to z = exp(lambda T) of Lemma 3's rightmost roots, eq. (10): refine those.  Seeds
    # are also moved off them a little, since the paper's gain makes a double root (Newton from a real seed
    # never reaches a complex pair)
    def p_dp(z: complex) -> tuple[complex, complex]:
        zm = z**m
        return (zm * z * z - zm * z + kt * (1.0 - f) * z + kt * f,
                (m + 2) * zm * z - (m + 1) * zm + kt * (1.0 - f))

    radius = 0.0
    for lam in spectrum(tau, k, (0, -1, 1)):
        for offset in (0.0, 0.1j, -0.1j, 0.1, -0.1):
            try:
                z = _newton(p_dp, cmath.exp((lam + offset / tau) * period), 100)
            except (OverflowError, ZeroDivisionError):
                continue
            if abs(p_dp(z)[0]) < 1e-9 * (1.0 + kt):  # converged to a root
                radius = max(radius, abs(z))
    return radius


def check_sampled_predictor(tau: float, gains: Sequence[float], period: float) -> None:
    """Refuse predictor gains whose sampled error recurrence (:func:`sampled_error_radius`) diverges.

    Raises
    ------
    UnstablePredictorGains
        The message names the gain, tau, the loop period and the radius.
    """
    if not (period > 0.0 and math.isfinite(period)) or tau <= 0.0:
        return
    first_index: dict[float, int] = {}
    for i, k in enumerate(gains, start=1):
        first_index.setdefault(k, i)  # each distinct gain once (usually all eight are the same)
    for k, i in first_index.items():
        radius = sampled_error_radius(tau, k, period)
        if radius >= 1.0:
            raise UnstablePredictorGains(
                f"the sampled predictor diverges: k_{i} = {k:g} 1/s with tau = {tau:g} s at a {1.0 / period:g} Hz "
                f"loop (k T = {k * period:.3g}) gives an error radius {radius:.3g} >= 1 although tau*k < pi/2; "
                "lower --k or raise the loop rate"
            )


def _newton(f_df: Callable[[complex], tuple[complex, complex]], lam: complex, iterations: int) -> complex:
    """Newton's method on a characteristic function from the seed ``lam`` (f_df returns f and f')."""
    for _ in range(iterations):
        f, df = f_df(lam)
        if df == 0:
            break
        step = f / df
        lam -= step
        if abs(step) < 1e-12 * (1 + abs(lam)):
            break
    return lam


def bias_channel_roots(tau: float, k: float, l: float, n_seeds: int = 24) -> list[complex]:
    """Roots of lambda^2 + (k lambda + l) exp(-tau lambda) near the right half-plane.

    The characteristic function of one velocity channel of the predictor with
    a bias state (docs/stability.md): e2' = e_d - k e2(t - tau),
    e_d' = -l e2(t - tau).  Newton's method from a grid of seeds covering
    Re in [-6/tau, 2/tau], Im in [0, 40/tau] (roots of this retarded
    quasi-polynomial recede to Re -> -inf along the chains, so the rightmost
    ones lie in that box).
    """
    tau = max(tau, 1e-9)

    def f_df(lam: complex) -> tuple[complex, complex]:
        ex = cmath.exp(-tau * lam)
        return lam * lam + (k * lam + l) * ex, 2 * lam + k * ex - tau * (k * lam + l) * ex

    roots: list[complex] = []
    for i in range(n_seeds):
        for j in range(6):
            try:
                lam = _newton(f_df, complex(-6.0 / tau + j * 1.6 / tau, i * 40.0 / (tau * n_seeds)), 60)
                residual = abs(f_df(lam)[0])
            except OverflowError:  # Newton wandered far into the left half-plane: no root of interest
                continue
            if residual < 1e-8 * (1 + abs(lam) ** 2):
                if all(abs(lam - r) > 1e-6 for r in roots):
                    roots.append(lam)
    return sorted(roots, key=lambda r: -r.real)


def default_bias_gain(k: float) -> float:
    """l = 0.4 k^2: the fastest-decaying choice of l / k^2 (the roots scale with 1/tau when k = e^-1/tau).

    At k = e^-1/tau the rightmost root is about (-0.26 +- 0.17j) / tau; the pair
    becomes unstable above l = 2.35 k^2 (docs/stability.md).
    """
    return 0.4 * k * k


#: Reference speed of the drag estimate's default gain [m/s] (about the lemniscate's RMS speed).
DRAG_REFERENCE_SPEED_M_S = 0.5


def default_drag_gain(k: float) -> float:
    """gamma = 0.5 l / v_ref^2 with l = :func:`default_bias_gain` (beyond the paper, docs/paper-notes.md B6).

    The drag estimate acts on the velocity error like a second bias state whose gain is
    gamma |v|^2: at the reference speed half the bias gain, so the bias settles first and the drag
    estimate follows its residual.  A heuristic, not a proof (the estimate is nonlinear: its gain
    moves with the speed).  Measured on the calibrated emulators offline (docs/robust.md): 4x this
    gain still tracks, 14x diverges; at this gain a prior 2.5x off costs 2-5 mm RMS over the mission.
    """
    return 0.5 * default_bias_gain(k) / (DRAG_REFERENCE_SPEED_M_S * DRAG_REFERENCE_SPEED_M_S)


@functools.lru_cache(maxsize=512)
def _rightmost_bias_root_scaled(k_tau: float, l_tau2: float) -> complex | None:
    """The rightmost root of mu^2 + (k tau mu + l tau^2) e^-mu (lambda = mu / tau): the channel depends on
    k tau and l tau^2 alone, so a horizon that changes with the gains' defaults (k = e^-1/tau, l = 0.4 k^2)
    is checked once."""
    roots = bias_channel_roots(1.0, k_tau, l_tau2)
    return roots[0] if roots else None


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
        t = max(tau, 1e-9)
        scaled = _rightmost_bias_root_scaled(float(f"{k * t:.12g}"), float(f"{l * t * t:.12g}"))
        if scaled is not None and scaled.real >= 0.0:
            raise UnstablePredictorGains(
                f"bias estimator unstable on {name}: lambda^2 + (k lambda + l) e^(-tau lambda) has a root at "
                f"{scaled / t:.3g} (tau={tau:g} s, k={k:g}, l={l:g}); lower l"
            )


def filtered_channel_roots(tau: float, k: float, cutoff_hz: float, l: float = 0.0) -> list[complex]:
    """Roots near the right half-plane of one predictor-error channel whose injection is low-passed.

    Beyond the paper (``--measurement-filter``): the injected error e_p(t - tau)
    passes through F(s) = w^2 / (s + w)^2, w = 2 pi cutoff_hz, before it enters
    eq. (7).  One channel then has the characteristic function

    * l = 0 (position, or velocity without bias): lambda (lambda + w)^2 + k w^2 e^(-tau lambda);
    * l > 0 (velocity with a bias state, :func:`bias_channel_roots` filtered):
      lambda^2 (lambda + w)^2 + (k lambda + l) w^2 e^(-tau lambda).

    Newton's method from a grid of seeds over Re in [-max(6/tau, 3w), 2/tau + w/2],
    Im in [0, max(40/tau, 6w)] (a retarded quasi-polynomial: the root chains recede
    to Re -> -inf).  Sorted rightmost first.
    """
    tau = max(tau, 1e-9)
    w = 2.0 * math.pi * cutoff_hz
    p = 2 if l > 0 else 1
    w2 = w * w

    def f_df(lam: complex) -> tuple[complex, complex]:
        ex = cmath.exp(-tau * lam)
        c, dc = (k * lam + l, k) if l > 0 else (k, 0.0)
        f = lam**p * (lam + w) ** 2 + c * w2 * ex
        df = p * lam ** (p - 1) * (lam + w) ** 2 + 2 * lam**p * (lam + w) + (dc - tau * c) * w2 * ex
        return f, df

    re_lo, re_hi = max(-max(6.0 / tau, 3.0 * w), -300.0 / tau), 2.0 / tau + 0.5 * w  # e^(300) still a float
    im_hi = max(40.0 / tau, 6.0 * w)
    n_im, n_re = 40, 10
    roots: list[complex] = []
    for i in range(n_im):
        for j in range(n_re):
            lam = complex(re_lo + j * (re_hi - re_lo) / (n_re - 1), i * im_hi / n_im)
            try:
                lam = _newton(f_df, lam, 80)
                residual = abs(f_df(lam)[0])
            except OverflowError:  # Newton wandered far into the left half-plane: no root of interest
                continue
            if residual < 1e-8 * (1 + abs(lam) ** (p + 2)) and all(abs(lam - r) > 1e-6 for r in roots):
                roots.append(lam)
    return sorted(roots, key=lambda r: -r.real)


def check_innovation_filter(
    tau: float, gains: Sequence[float], cutoff_hz: float, bias_gains: Sequence[float] | None = None
) -> None:
    """Refuse a measurement-filter cut-off that destabilises the predictor (Lemma 3 with the filter).

    Every channel k_1..k_8 must have all roots of lambda (lambda + w)^2 + k w^2 e^(-tau lambda)
    in the open left half-plane; with bias estimation the velocity channels (k_3, k_4, k_7, k_8)
    must satisfy it for lambda^2 (lambda + w)^2 + (k lambda + l) w^2 e^(-tau lambda)
    (:func:`filtered_channel_roots`).  A low cut-off adds phase lag 2 atan(k / w) at the
    loop's crossover: the filter has to be fast against 1/tau.
    """
    if not (cutoff_hz > 0 and math.isfinite(cutoff_hz)):
        raise UnstablePredictorGains(f"measurement filter cut-off must be a positive frequency, got {cutoff_hz}")
    channels = [(f"k_{i}", k, 0.0) for i, k in enumerate(gains, start=1)]
    if bias_gains is not None:
        velocity = (gains[2], gains[3], gains[6], gains[7])
        channels += [(f"bias {n}", k, l) for n, k, l in zip(("z", "psi", "x", "y"), velocity, bias_gains)]
    checked: dict[tuple[float, float], list[complex]] = {}
    for name, k, l in channels:
        key = (k, l)
        if key not in checked:
            checked[key] = filtered_channel_roots(tau, k, cutoff_hz, l)
        roots = checked[key]
        if roots and roots[0].real >= 0.0:
            raise UnstablePredictorGains(
                f"measurement filter {cutoff_hz:g} Hz destabilises the predictor on {name}: a root at "
                f"{roots[0]:.3g} (tau={tau:g} s, k={k:g}" + (f", l={l:g}" if l else "") + "); raise the cut-off"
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
