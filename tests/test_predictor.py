"""The predictors: eq. (7) (Luenberger type) with its error dynamics (8), and the open-loop one.

The plant is the exact reduced model (5), integrated here (RK4) with the
inputs delayed by tau; the predictor must then give a_p(t) -> a(t) = s(t + tau).
"""

from __future__ import annotations

import cmath
import math

import numpy as np
import pytest
from scipy.special import lambertw

import gcs.control.predictor as predictor_module
from gcs.control.predictor import OpenLoopPredictor, StatePredictor
from gcs.control.reduced_model import g_matrix
from gcs.control.stability import UnstablePredictorGains, decay_rate, paper_predictor_gain, simulate_error_channel
from tests.support.plant import G, rk4

pytestmark = pytest.mark.unit

HOVER = ((0.0, 0.0), (0.0, 0.0))


# ---------------------------------------------------------------- inputs for the exact reduced plant (5)
def inputs(t: float):
    """Smooth bounded open-loop inputs (Assumption 2), all channels active."""
    return (0.8 * math.sin(1.3 * t), 0.5 * math.cos(0.9 * t)), (0.1 * math.sin(0.7 * t), 0.08 * math.cos(1.1 * t))


S0 = np.array([-1.0, 0.2, 0.1, -0.05, 0.3, -0.2, 0.15, 0.1])
#: The initial prediction error e_p(0) = a(0) - a_p(0) (a wrong initial prediction).
OFFSET = np.array([0.2, 0.1, -0.3, 0.05, -0.25, 0.15, 0.2, -0.1])


def run_closed_predictor(tau: float, gains, duration: float, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Drive the exact delayed plant and the predictor; return (times, e_p(t) = a(t) - a_p(t)).

    The plant gets nothing (hover inputs) until the first command arrives at tau.
    """
    lag = round(tau / dt)
    n = round(duration / dt)
    sent = []
    s = S0.copy()
    states = [s.copy()]
    # a(0) = s(tau): under hover inputs the plant coasts for the first tau
    a0 = S0 + np.array([S0[2], S0[3], 0, 0, S0[6], S0[7], 0, 0]) * tau
    pred = StatePredictor(tau, gains)
    pred.reset(0.0, list(a0 - OFFSET))
    predictions = []
    for i in range(n + lag):
        t = i * dt
        pred.measure(t, list(s))  # e_p(t - tau) = s(t) - a_p(t - tau), eq. (7)
        predictions.append(np.array(pred.predicted_state))
        u = inputs(t)
        sent.append(u)
        pred.step(dt, *u)
        u_plant = sent[i - lag] if i >= lag else HOVER  # the input delay
        s = rk4(s, *u_plant, dt)
        states.append(s.copy())
    states_arr = np.array(states)
    pred_arr = np.array(predictions)
    errors = states_arr[lag: lag + n] - pred_arr[:n]  # a(t_i) = s(t_i + tau)
    return np.arange(n) * dt, errors


def test_predicted_error_starts_at_the_offset():
    _, e = run_closed_predictor(0.1, [paper_predictor_gain(0.1)] * 8, 0.01, 1e-3)
    np.testing.assert_allclose(e[0], OFFSET, atol=1e-12)


def test_prediction_error_converges_with_the_papers_gains():
    """k_i = e^-1 / tau: e_p -> 0 like t e^{-t/tau} (Lemma 3), from a wrong initial prediction.

    z and psi (and their rates) are integrated exactly by the predictor and converge to
    rounding level.  x and y keep a floor of first order in the step: the predictor holds
    G(psi_p1) over a step while psi moves; halving the step halves it (-> 0 in eq. 7's
    continuous time).
    """
    tau = 0.1
    floors = []
    for dt in (2e-3, 1e-3):
        t, e = run_closed_predictor(tau, [paper_predictor_gain(tau)] * 8, 4.0, dt)
        assert np.linalg.norm(e[0]) > 0.4
        late = np.max(np.abs(e[t > 3.0]), axis=0)
        assert np.max(late[0:4]) < 1e-9, late
        assert np.max(late[4:8]) < 2e-4, late
        floors.append(np.max(late[4:8]))
    assert 1.6 < floors[0] / floors[1] < 2.5, floors


def euler_delay_rate(k: float, dt: float, lag: int) -> float:
    """ln|z| / dt of the dominant root of z^(lag+1) - z^lag + k dt = 0 [1/s].

    The characteristic equation of e[n+1] = e[n] - k dt e[n-lag]: eq. (7)'s scalar error
    channel e' = -k e(t - tau) stepped by Euler with tau = lag dt.
    """
    coeffs = np.zeros(lag + 2)
    coeffs[0], coeffs[1], coeffs[-1] = 1.0, -1.0, k * dt
    return math.log(np.max(np.abs(np.roots(coeffs)))) / dt


def test_prediction_error_converges_for_tau_k_below_the_limit():
    """tau k = 1.4 < pi/2: slow, oscillatory, but convergent at Re lambda, lambda = W0(-tau k) / tau (eq. 10)."""
    tau, dt = 0.1, 1e-3
    k = 1.4 / tau
    t, e = run_closed_predictor(tau, [k] * 8, 16.0, dt)
    norm = np.linalg.norm(e, axis=1)
    early, late = np.max(norm[t < 1.0]), np.max(norm[t > 15.0])
    assert late < 1e-3 * early
    # Lemma 3 / eq. (10): the rightmost root, from scipy's Lambert W directly
    lam = complex(lambertw(-tau * k, 0)) / tau
    assert abs(lam + k * cmath.exp(-tau * lam)) < 1e-9 * k  # it is a root of lambda + k e^(-tau lambda)
    assert decay_rate(tau, k) == pytest.approx(lam.real, rel=1e-12)
    # the run steps eq. (7) by Euler: its rate is the sampled equation's, which tends to Re lambda with dt
    sampled = euler_delay_rate(k, dt, round(tau / dt))
    assert sampled == pytest.approx(lam.real, rel=0.08)
    # the velocity errors (dz, dpsi) are single channels of eq. (7): their envelope shrinks exactly so fast,
    # from the first peaks (0.5-1.5 s) to the last (after 14 s)
    for ch in (2, 3):
        a = np.abs(e[:, ch])
        measured = math.log(np.max(a[t > 14.0]) / np.max(a[(t > 0.5) & (t < 1.5)])) / 13.5
        assert measured == pytest.approx(sampled, rel=0.03), (ch, measured, sampled, lam)


def test_prediction_error_grows_for_tau_k_above_the_limit(monkeypatch):
    """tau k = 1.7 > pi/2: Lemma 3 says the predictor diverges (checked by bypassing the refusal)."""
    tau = 0.1
    k = 1.7 / tau
    with pytest.raises(UnstablePredictorGains):
        StatePredictor(tau, [k] * 8)
    monkeypatch.setattr(predictor_module, "check_predictor_gains", lambda tau, gains: None)
    t, e = run_closed_predictor(tau, [k] * 8, 10.0, 1e-3)
    norm = np.linalg.norm(e, axis=1)
    assert np.max(norm[t > 9.0]) > 50.0 * norm[0]
    assert np.all(np.isfinite(e))


@pytest.mark.parametrize("tau_k", [math.exp(-1), 1.4, 1.7])
def test_velocity_channels_follow_the_error_dynamics_9a_exactly(tau_k, monkeypatch):
    """e_q3, e_q4 (the a_p2 block) obey e'(t) = -k e(t - tau): the same discrete sequence as
    :func:`simulate_error_channel` with the same step (the predictor holds inputs and the
    injected error over a step, and the delayed plant integrates the same held inputs)."""
    monkeypatch.setattr(predictor_module, "check_predictor_gains", lambda tau, gains: None)
    tau, dt = 0.1, 1e-3
    k = tau_k / tau
    t, e = run_closed_predictor(tau, [k] * 8, 3.0, dt)
    for col in (2, 3):
        _, ref = simulate_error_channel(tau, k, 3.0 - dt, dt=dt, e0=OFFSET[col])
        np.testing.assert_allclose(e[:, col], ref, rtol=0, atol=1e-9 * max(1.0, np.max(np.abs(ref))))


def test_predictor_with_exact_initial_prediction_stays_exact():
    """A plant at rest when the predictor is seeded (e_p = 0 on [-tau, 0]): the prediction is the
    future state throughout, to the O(dt) floor of the horizontal channels."""
    tau, dt = 0.1, 1e-3
    lag = round(tau / dt)
    s = np.array([-1.0, 0.2, 0.0, 0.0, 0.3, -0.2, 0.0, 0.0])
    pred = StatePredictor(tau, [paper_predictor_gain(tau)] * 8)
    pred.reset(0.0, list(s))  # at rest, with hover inputs until tau: a(t) = s(0) for t <= 0
    sent, states, predictions = [], [s.copy()], []
    for i in range(2000):
        pred.measure(i * dt, list(s))
        predictions.append(np.array(pred.predicted_state))
        u = inputs(i * dt)
        sent.append(u)
        pred.step(dt, *u)
        s = rk4(s, *(sent[i - lag] if i >= lag else HOVER), dt)
        states.append(s.copy())
    err = np.abs(np.array(states)[lag: lag + 1900] - np.array(predictions)[:1900])
    assert np.max(err[:, 0:4]) < 1e-9
    assert np.max(err[:, 4:8]) < 1e-4
    # and the predictor really predicts: the state moves by far more than that over tau
    moved = np.abs(np.array(states)[lag: lag + 1900] - np.array(states)[:1900])
    assert np.max(moved[:, 4:8]) > 100 * np.max(err[:, 4:8])


def test_rate_corrections_are_k1_and_k3_times_the_injected_error():
    gains = [1.0, 2.0, 3.0, 3.5, 2.5, 1.5, 0.5, 3.1]
    pred = StatePredictor(0.1, gains)
    pred.reset(0.0, [0.0] * 8)
    pred.measure(0.0, [0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8])
    (kz, kpsi), (kx, ky) = pred.rate_corrections()
    assert (kz, kpsi, kx, ky) == pytest.approx((0.1 * 1.0, 0.2 * 2.0, 0.5 * 2.5, 0.6 * 1.5))


# ---------------------------------------------------------------- the alpha identity of (8)
def upsilon(psi_p1: float, e_q2: float) -> np.ndarray:
    """Upsilon as printed after eq. (7)."""
    m = psi_p1 + e_q2 / 2
    return np.array([[-math.sin(m), math.cos(m)], [math.cos(m), math.sin(m)]])


def test_alpha_identity_and_its_bound():
    """alpha = G(psi_a) - G(psi_p1) = 2 sin(e_q2 / 2) Upsilon, ||Upsilon|| = 1, ||alpha|| <= |e_q2|."""
    rng = np.random.default_rng(11)
    for _ in range(200):
        psi_p1 = rng.uniform(-4.0, 4.0)
        e_q2 = rng.uniform(-3.0, 3.0)
        psi_a = psi_p1 + e_q2  # e_q2 = psi_a - psi_p1
        alpha = np.array(g_matrix(psi_a)) - np.array(g_matrix(psi_p1))
        ups = upsilon(psi_p1, e_q2)
        np.testing.assert_allclose(alpha, 2 * math.sin(e_q2 / 2) * ups, atol=1e-14)
        assert np.linalg.norm(ups, 2) == pytest.approx(1.0, abs=1e-14)
        np.testing.assert_allclose(ups @ ups.T, np.eye(2), atol=1e-14)  # orthogonal
        assert np.linalg.det(ups) == pytest.approx(-1.0, abs=1e-14)  # a reflection (docs/paper-notes.md P8)
        assert np.linalg.norm(alpha, 2) <= abs(e_q2) + 1e-14


def test_horizontal_prediction_error_dynamics_match_eq8_perturbation():
    """e_p4' = -K4 e_p4(t - tau) + alpha q with q = (nu_z - g) u2 (docs/paper-notes.md P1): one step of (7)
    against one exact step of (6), from states with a yaw prediction error."""
    rng = np.random.default_rng(12)
    dt = 1e-6
    for _ in range(20):
        a = rng.uniform(-1, 1, 8)
        ap = a - rng.uniform(-0.3, 0.3, 8)
        u1, u2 = rng.uniform(-2, 2, 2), rng.uniform(-0.4, 0.4, 2)
        pred = StatePredictor(0.1, [3.0] * 8)
        pred.reset(0.0, list(ap))  # no injection yet: the K terms are zero
        ap_next = np.array(pred.step(dt, u1, u2))
        a_next = rk4(a, u1, u2, dt)
        de = ((a_next - ap_next) - (a - ap)) / dt
        alpha = np.array(g_matrix(a[1])) - np.array(g_matrix(ap[1]))
        q = (u1[0] - G) * u2
        np.testing.assert_allclose(de[6:8], alpha @ q, atol=1e-4)
        np.testing.assert_allclose(de[0:2], (a - ap)[2:4], atol=1e-4)  # e_p1' = e_p2
        np.testing.assert_allclose(de[2:4], 0.0, atol=1e-9)  # e_p2' = 0 (no K2 term yet)
        np.testing.assert_allclose(de[4:6], (a - ap)[6:8], atol=1e-4)  # e_p3' = e_p4


# ---------------------------------------------------------------- the open-loop (fsa) predictor
def integrate_future(s0: np.ndarray, pieces: list[tuple[float, float, tuple, tuple]], substeps: int) -> np.ndarray:
    """Integrate (6) from s0 over consecutive (duration, ..., u1, u2) pieces with fine RK4."""
    s = s0.copy()
    for h, _, u1, u2 in pieces:
        for _ in range(substeps):
            s = rk4(s, u1, u2, h / substeps)
    return s


def open_loop_case(rng: np.random.Generator, tau: float, t: float, mean_step: float, yaw_accel: bool):
    """Random irregular send times covering [t - tau - extra, t) and the pieces acting on the plant."""
    times = [t - tau - rng.uniform(0.0, mean_step)]
    while True:
        nxt = times[-1] + rng.uniform(0.3, 1.7) * mean_step
        if nxt >= t:
            break
        times.append(nxt)
    us = []
    for _ in times:
        u1 = (float(rng.uniform(-3, 3)), float(rng.uniform(-2, 2)) if yaw_accel else 0.0)
        u2 = (float(rng.uniform(-0.3, 0.3)), float(rng.uniform(-0.3, 0.3)))
        us.append((u1, u2))
    # plant time t + x is driven by the input sent at the latest send time <= t + x - tau
    pieces = []
    for j, ts in enumerate(times):
        start = max(ts, t - tau)
        end = times[j + 1] if j + 1 < len(times) else t
        if end > start:
            pieces.append((end - start, start, *us[j]))
    return times, us, pieces


@pytest.mark.parametrize("seed", range(5))
def test_open_loop_prediction_is_exact_for_piecewise_constant_inputs(seed):
    """With no yaw acceleration and no yaw rate, model (6) is polynomial in t and the
    open-loop prediction must equal the exact future state s(t + tau)."""
    rng = np.random.default_rng(seed)
    tau, t = 0.1, 7.3
    times, us, pieces = open_loop_case(rng, tau, t, mean_step=0.013, yaw_accel=False)
    olp = OpenLoopPredictor(tau)
    for ts, (u1, u2) in zip(times, us):
        olp.record(ts, u1, u2)
    s_now = rng.uniform(-1, 1, 8)
    s_now[3] = 0.0  # no yaw rate: psi constant over the horizon
    got = np.array(olp.predict(t, list(s_now)))
    want = integrate_future(s_now, pieces, substeps=4)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)


@pytest.mark.parametrize("t", [1.0, 3.0, 7.7])
def test_open_loop_prediction_converges_to_the_future_state_with_yaw_motion(t):
    """With yaw moving, G(psi_a) varies inside each piece: the prediction stays exact in z, psi
    and their rates, and is second-order accurate in x, y (error ~h^2: /16 over two halvings)."""
    s_now = np.array([-1.0, 0.4, 0.3, 0.8, 0.2, -0.1, 0.5, -0.4])
    tau = 0.1
    errors = []
    for step in (0.01, 0.005, 0.0025):
        # regular sends of the smooth inputs(), the first one before t - tau
        times = [t - tau - 0.3 * step + j * step for j in range(round(tau / step) + 1)]
        us = [inputs(ts) for ts in times]
        olp = OpenLoopPredictor(tau)
        for ts, (u1, u2) in zip(times, us):
            olp.record(ts, u1, u2)
        pieces = []
        for j, ts in enumerate(times):
            lo, hi = max(ts, t - tau), (times[j + 1] if j + 1 < len(times) else t)
            if hi > lo:
                pieces.append((hi - lo, lo, *us[j]))
        assert sum(p[0] for p in pieces) == pytest.approx(tau)
        got = np.array(olp.predict(t, list(s_now)))
        want = integrate_future(s_now, pieces, substeps=20)
        np.testing.assert_allclose(got[:4], want[:4], rtol=0, atol=1e-12)
        errors.append(np.max(np.abs(got[4:] - want[4:])))
    assert errors[-1] < 1e-6
    assert 8.0 < errors[0] / errors[-1] < 32.0, errors


@pytest.mark.parametrize("age", [0.0, 0.013, 0.05, 0.3])
def test_open_loop_prediction_from_an_old_measurement(age):
    """A measurement taken at t_m = t - age (downlink delay): the prediction for t + tau runs
    from s(t_m) through every input acting on the plant in [t_m, t + tau), i.e. those sent
    during [t_m - tau, t)."""
    rng = np.random.default_rng(31)
    tau, t = 0.1, 7.3
    t_m = t - age
    times, us, _ = open_loop_case(rng, tau + age, t, mean_step=0.011, yaw_accel=False)
    pieces = []
    for j, ts in enumerate(times):
        lo, hi = max(ts, t_m - tau), (times[j + 1] if j + 1 < len(times) else t)
        if hi > lo:
            pieces.append((hi - lo, lo, *us[j]))
    assert sum(p[0] for p in pieces) == pytest.approx(tau + age)
    olp = OpenLoopPredictor(tau)
    for ts, (u1, u2) in zip(times, us):
        olp.record(ts, u1, u2)
    s_then = rng.uniform(-1, 1, 8)
    s_then[3] = 0.0
    got = np.array(olp.predict(t, list(s_then), measured_time=t_m))
    want = integrate_future(s_then, pieces, substeps=4)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)
    if age == 0.0:
        assert olp.predict(t, list(s_then)) == list(got)  # measured_time defaults to t


def test_open_loop_prediction_without_inputs_is_the_coasting_state():
    s = np.array([-1.0, 0.3, 0.2, 0.1, 1.0, 2.0, -0.5, 0.25])
    olp = OpenLoopPredictor(0.2)
    assert olp.predict(1.0, list(s)) == list(s)  # nothing recorded: no prediction possible
    olp.record(0.5, (0.0, 0.0), (0.0, 0.0))  # hover inputs for the whole horizon
    got = np.array(olp.predict(1.0, list(s)))
    want = s + 0.2 * np.array([s[2], s[3], 0, 0, s[6], s[7], 0, 0])
    np.testing.assert_allclose(got, want, atol=1e-14)
