"""Lemma 3: e'(t) = -k e(t - tau) is stable iff tau k < pi/2, spectrum W(-tau k)/tau (eq. 10)."""

from __future__ import annotations

import cmath
import math
import re

import numpy as np
import pytest

from gcs.control.controller import ControllerConfig
from gcs.control.stability import (
    LEMMA3_LIMIT,
    UnstablePredictorGains,
    check_predictor_gains,
    decay_rate,
    paper_predictor_gain,
    rightmost_root,
    simulate_error_channel,
    spectrum,
)

pytestmark = pytest.mark.unit


def characteristic(lam: complex, tau: float, k: float) -> complex:
    """One factor of beta(lambda) in the proof of Lemma 3."""
    return lam + k * cmath.exp(-tau * lam)


def envelope_rate(times: list[float], errors: list[float], skip_s: float) -> float:
    """Slope of log|e| through the local maxima of |e| (least squares), after skip_s."""
    t = np.asarray(times)
    a = np.abs(np.asarray(errors))
    peaks = np.flatnonzero((a[1:-1] > a[:-2]) & (a[1:-1] >= a[2:])) + 1
    peaks = peaks[t[peaks] > skip_s]
    assert len(peaks) >= 5, "need several oscillation peaks to fit an envelope"
    slope, _ = np.polyfit(t[peaks], np.log(a[peaks]), 1)
    return float(slope)


@pytest.mark.parametrize("tau", [0.02, 0.1, 0.35, 1.0])
@pytest.mark.parametrize("tau_k", [0.05, 0.2, 1 / math.e, 0.5, 1.0, 1.4, 1.55, 1.6, 1.7, 2.5, 4.0])
def test_rightmost_root_solves_the_characteristic_equation(tau, tau_k):
    k = tau_k / tau
    lam = rightmost_root(tau, k)
    assert math.isfinite(lam.real) and math.isfinite(lam.imag)
    assert abs(characteristic(lam, tau, k)) < 1e-9 * (1.0 + abs(lam))
    # every other computed root lies further left (W0 is the rightmost branch)
    for other in spectrum(tau, k)[1:]:
        assert abs(characteristic(other, tau, k)) < 1e-9 * (1.0 + abs(other))
        assert other.real <= lam.real + 1e-9
    assert decay_rate(tau, k) == lam.real


@pytest.mark.parametrize("tau", [0.01, 0.05, 0.1, 0.2, 0.5, 1.0, 3.0])
def test_papers_gain_gives_a_double_root_at_minus_one_over_tau(tau):
    """k = e^-1 / tau (Section 5.1): W0(-1/e) = -1, the leftmost rightmost root, a double root."""
    k = paper_predictor_gain(tau)
    assert tau * k == pytest.approx(math.exp(-1.0), rel=1e-15)
    lam = rightmost_root(tau, k)
    assert lam == pytest.approx(-1.0 / tau, rel=1e-9)
    assert abs(characteristic(lam, tau, k)) < 1e-9 / tau
    # double: d/dlambda (lambda + k e^{-tau lambda}) = 1 - tau k e^{-tau lambda} = 0 too
    assert abs(1.0 - tau * k * cmath.exp(-tau * lam)) < 1e-9
    # the branches W0 and W-1 meet at the branch point
    s = spectrum(tau, k)
    assert s[0] == pytest.approx(s[1], rel=1e-9)
    # and it is the fastest decay the channel can have: any other gain is slower
    for factor in (0.5, 0.9, 1.1, 2.0):
        assert decay_rate(tau, factor * k) > decay_rate(tau, k)


def test_lemma3_iff_condition_on_the_spectrum():
    for tau_k in np.linspace(0.01, 3.0, 300):
        stable = decay_rate(0.1, tau_k / 0.1) < 0.0
        assert stable == (tau_k < math.pi / 2), tau_k
    # at the limit the rightmost pair is on the imaginary axis: lambda = +- i pi / (2 tau)
    lam = rightmost_root(0.1, LEMMA3_LIMIT / 0.1)
    assert lam.real == pytest.approx(0.0, abs=1e-9)
    assert abs(lam.imag) == pytest.approx(math.pi / 2 / 0.1, rel=1e-9)


def test_zero_delay_is_the_plain_first_order_channel():
    assert rightmost_root(0.0, 3.0) == -3.0


# near the limit the decay is slow against the oscillation (|Im| ~ pi / (2 tau)), and
# forward Euler shifts the rate by ~ Im^2 dt / 2: the step must be small there
@pytest.mark.parametrize(("tau", "tau_k", "steps_per_tau"), [(0.1, 1.4, 100), (0.2, 1.0, 100), (0.05, 1.5, 1000)])
def test_simulated_error_channel_converges_below_the_limit(tau, tau_k, steps_per_tau):
    k = tau_k / tau
    rate = decay_rate(tau, k)
    duration = min(60.0, 12.0 / -rate)
    times, e = simulate_error_channel(tau, k, duration, dt=tau / steps_per_tau)
    assert abs(e[-1]) < 1e-3
    assert max(abs(v) for v in e[-len(e) // 10:]) < 1e-3
    measured = envelope_rate(times, e, skip_s=2 * tau)
    assert measured == pytest.approx(rate, rel=0.10), (measured, rate)


@pytest.mark.parametrize(("tau", "tau_k"), [(0.1, 1.7), (0.2, 2.0)])
def test_simulated_error_channel_diverges_above_the_limit(tau, tau_k):
    k = tau_k / tau
    rate = decay_rate(tau, k)
    assert rate > 0.0
    times, e = simulate_error_channel(tau, k, 12.0 / rate, dt=tau / 100)
    assert max(abs(v) for v in e[-len(e) // 10:]) > 1e3
    measured = envelope_rate(times, e, skip_s=2 * tau)
    assert measured == pytest.approx(rate, rel=0.10), (measured, rate)


def test_simulated_channel_oscillates_at_the_imaginary_part_of_the_root():
    tau, k = 0.1, 14.0
    times, e = simulate_error_channel(tau, k, 10.0, dt=1e-3)
    a = np.asarray(e)
    crossings = np.flatnonzero(np.sign(a[1:]) != np.sign(a[:-1]))
    t = np.asarray(times)[crossings]
    t = t[t > 1.0]
    period = 2.0 * np.mean(np.diff(t))
    assert 2 * math.pi / period == pytest.approx(abs(rightmost_root(tau, k).imag), rel=0.02)


def test_papers_gain_channel_decays_like_t_exp_minus_t_over_tau():
    """Double root at -1/tau: e(t) ~ (A + B t) e^{-t/tau}, so e e^{t/tau} grows at most linearly."""
    tau = 0.1
    times, e = simulate_error_channel(tau, paper_predictor_gain(tau), 3.0, dt=1e-4)
    t, a = np.asarray(times), np.asarray(e)
    assert np.all(a > 0.0)  # real roots only: no oscillation
    scaled = a * np.exp(t / tau)
    late = t > 1.0
    # linear in t: the second difference of the scaled error is ~0 relative to its size
    slope = np.polyfit(t[late], scaled[late], 1)
    fit = np.polyval(slope, t[late])
    assert np.max(np.abs(scaled[late] - fit)) < 0.05 * np.max(np.abs(scaled[late]))
    assert abs(a[-1]) < 1e-10


def test_check_predictor_gains_accepts_the_paper_gains():
    for tau in (0.01, 0.1, 0.3, 1.0):
        check_predictor_gains(tau, [paper_predictor_gain(tau)] * 8)
    check_predictor_gains(0.1, [15.7] * 8)  # tau k = 1.57 < pi/2
    check_predictor_gains(0.0, [1e6] * 8)  # no delay: any positive gain


@pytest.mark.parametrize("index", [1, 4, 8])
def test_check_predictor_gains_names_lemma3_tau_index_and_limit(index):
    gains = [3.0] * 8
    gains[index - 1] = 17.0
    with pytest.raises(UnstablePredictorGains) as info:
        check_predictor_gains(0.1, gains)
    msg = str(info.value)
    assert "Lemma 3" in msg
    assert "0.1" in msg  # tau
    assert f"k_{index}" in msg
    assert re.search(r"pi/2", msg)
    assert "15.71" in msg  # the limit pi / (2 tau) in 1/s
    # the other indices are not blamed
    for other in set(range(1, 9)) - {index}:
        assert f"k_{other}" not in msg


def test_check_predictor_gains_rejects_the_limit_itself_and_bad_values():
    with pytest.raises(UnstablePredictorGains):
        check_predictor_gains(0.1, [LEMMA3_LIMIT / 0.1] * 8)
    for bad in (0.0, -1.0, float("nan"), float("inf")):
        gains = [3.0] * 8
        gains[2] = bad
        with pytest.raises(UnstablePredictorGains, match="k_3"):
            check_predictor_gains(0.1, gains)
    with pytest.raises(UnstablePredictorGains, match="Lemma 3"):
        check_predictor_gains(float("nan"), [3.0] * 8)
    assert issubclass(UnstablePredictorGains, ValueError)


def test_controller_config_refuses_unstable_gains():
    gains = (3.0,) * 5 + (16.0,) + (3.0,) * 2
    with pytest.raises(UnstablePredictorGains, match="k_6"):
        ControllerConfig(scheme="paper", tau=0.1, predictor_gains=gains)
    with pytest.raises(UnstablePredictorGains, match="Lemma 3"):
        ControllerConfig(scheme="paper", tau=0.3, predictor_gains=(6.0,) * 8)  # tau k = 1.8
    # the paper's default gains are accepted, for every delay
    for tau in (0.02, 0.1, 0.5):
        cfg = ControllerConfig(scheme="paper", tau=tau)
        assert cfg.resolved_predictor_gains == pytest.approx((math.exp(-1) / tau,) * 8)


def _sampled_predictor_error(tau: float, k: float, period: float, duration: float) -> float:
    """Run eq. (7) at a ground-loop period on a vehicle at rest, started 0.1 m off in z; |error| at the end."""
    from gcs.control.predictor import StatePredictor

    predictor = StatePredictor(tau=tau, gains=[k] * 8)
    predictor.reset(0.0, [0.1, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    t = 0.0
    for _ in range(int(round(duration / period))):
        predictor.measure(t, [0.0] * 8)  # the true state: at rest at the origin
        predictor.step(period, (0.0, 0.0), (0.0, 0.0))
        t += period
    return max(abs(v) for v in predictor.predicted_state[:4])


def test_sampled_predictor_condition_tends_to_lemma3_for_short_periods() -> None:
    from gcs.control.stability import sampled_error_radius

    tau = 0.1
    limit = math.pi / (2 * tau)
    assert sampled_error_radius(tau, 0.97 * limit, 1e-4) < 1.0 < sampled_error_radius(tau, 1.03 * limit, 1e-4)


def test_sampled_predictor_diverges_where_the_condition_says_although_lemma3_holds() -> None:
    from gcs.control.stability import UnstablePredictorGains, check_sampled_predictor, sampled_error_radius

    tau, period = 0.015, 0.01  # a delay of 1.5 loop periods; Lemma 3 allows k < 104.7 1/s
    stable_k, unstable_k = 80.0, 90.0
    assert tau * unstable_k < math.pi / 2
    assert sampled_error_radius(tau, stable_k, period) < 1.0 < sampled_error_radius(tau, unstable_k, period)
    assert _sampled_predictor_error(tau, stable_k, period, 20.0) < 1e-3  # from 0.1 m
    assert _sampled_predictor_error(tau, unstable_k, period, 20.0) > 1.0
    with pytest.raises(UnstablePredictorGains, match="sampled predictor diverges"):
        check_sampled_predictor(tau, [unstable_k] * 8, period)
    check_sampled_predictor(tau, [stable_k] * 8, period)


def test_flight_and_simulation_refuse_a_sampled_predictor_that_diverges() -> None:
    from gcs.control.controller import ControllerConfig
    from gcs.control.stability import UnstablePredictorGains
    from gcs.flight.mission import FlightConfig
    from gcs.sim.offline import SimulationConfig

    tiny = ControllerConfig(tau=0.0001)  # k = e^-1 / tau = 3679 1/s: Lemma 3 holds, k T = 36.8 at 100 Hz
    with pytest.raises(UnstablePredictorGains):
        FlightConfig(controller=tiny, rate_hz=100.0)
    with pytest.raises(UnstablePredictorGains):
        SimulationConfig(controller=tiny, control_rate_hz=100.0)
    FlightConfig(controller=ControllerConfig(tau=0.1), rate_hz=100.0)


def test_sampled_radius_for_long_delays_matches_all_the_roots() -> None:
    """Beyond 64 periods of delay the radius comes from Newton near Lemma 3's roots: it must equal the largest
    modulus of all the roots of z^(m+2) - z^(m+1) + kT (1 - f) z + kT f (numpy's eigenvalues), the paper's
    double-root gain e^-1/tau and gains on both sides of the limit included."""
    import numpy as np

    from gcs.control.stability import sampled_error_radius

    def all_roots_radius(tau: float, k: float, period: float) -> float:
        d = tau / period
        m = int(math.floor(d + 1e-12))
        f, kt = d - m, k * period
        coeffs = np.zeros(m + 3)
        coeffs[0], coeffs[1] = 1.0, -1.0
        coeffs[m + 1] += kt * (1.0 - f)
        coeffs[m + 2] += kt * f
        return float(np.max(np.abs(np.roots(coeffs))))

    for tau, period in ((0.1, 0.001), (0.1, 0.0013), (0.3, 0.002), (0.07, 0.0005)):
        for k in (math.exp(-1) / tau, *(x * math.pi / (2 * tau) for x in (0.05, 0.6, 0.97, 1.03, 1.45))):
            assert sampled_error_radius(tau, k, period) == pytest.approx(all_roots_radius(tau, k, period), abs=1e-9)
