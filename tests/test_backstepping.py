"""The smooth-bounded backstepping law (15), with the chain-rule terms of docs/paper-notes.md P3."""

from __future__ import annotations

import math

import numpy as np
import pytest

from gcs.control.backstepping import ASSUMPTION5_MARGIN_M_S2, BacksteppingGains, backstepping_control
from gcs.control.controller import ControllerConfig, GroundController
from gcs.control.reduced_model import inputs_from_attitude
from gcs.control.trajectory import LemniscateMission
from tests.support.plant import G, rk4

pytestmark = pytest.mark.unit

MISSION = LemniscateMission()
#: Distinct gains so that an index mix-up cannot hide.
GAINS = BacksteppingGains(b=(1.1, 1.7, 2.3, 2.9, 1.3, 1.9, 2.6, 3.1), c=(4.1, 3.3, 5.2, 6.1, 2.7, 4.6, 3.8, 5.5))


def g_np(psi: float) -> np.ndarray:
    return np.array([[math.cos(psi), math.sin(psi)], [math.sin(psi), -math.cos(psi)]])


def law15(desired, ap, corrections, gains: BacksteppingGains):
    """Eq. (15) written out from the paper with vectors and diagonal matrices (docs/paper-notes.md P3)."""
    d = np.asarray(desired)
    ap = np.asarray(ap)
    b, c = np.asarray(gains.b), np.asarray(gains.c)
    b1, b2, b3, b4 = b[0:2], b[2:4], b[4:6], b[6:8]
    c1, c2, c3, c4 = c[0:2], c[2:4], c[4:6], c[6:8]
    k1e, k3e = np.asarray(corrections[0]), np.asarray(corrections[1])
    ad1, ad1d, ad1dd = d[0, [2, 3]], d[1, [2, 3]], d[2, [2, 3]]
    ad3, ad3d, ad3dd = d[0, [0, 1]], d[1, [0, 1]], d[2, [0, 1]]
    ap1, ap2, ap3, ap4 = ap[0:2], ap[2:4], ap[4:6], ap[6:8]
    es1 = ad1 - ap1  # eq. (14)
    ua = ad1d + b1 * np.tanh(c1 * es1)
    ua_dot = ad1dd + b1 * c1 * (1 - np.tanh(c1 * es1) ** 2) * (ad1d - ap2 - k1e)
    es2 = ua - ap2
    u1 = ua_dot + b2 * np.tanh(c2 * es2)
    es3 = ad3 - ap3
    ub = ad3d + b3 * np.tanh(c3 * es3)
    ub_dot = ad3dd + b3 * c3 * (1 - np.tanh(c3 * es3) ** 2) * (ad3d - ap4 - k3e)
    es4 = ub - ap4
    u2 = (1.0 / (u1[0] - G)) * g_np(ap[1]) @ (ub_dot + b4 * np.tanh(c4 * es4))
    return u1, u2, ua, ub, ua_dot, ub_dot


def random_case(rng: np.random.Generator, spread: float = 0.5):
    t = float(rng.uniform(0.0, 50.0))
    desired = MISSION.derivatives(t, order=2)
    ad = np.array(desired)
    ap = np.array([ad[0, 2], ad[0, 3], ad[1, 2], ad[1, 3], ad[0, 0], ad[0, 1], ad[1, 0], ad[1, 1]])
    ap = ap + rng.uniform(-spread, spread, 8)
    corrections = (tuple(rng.uniform(-0.3, 0.3, 2)), tuple(rng.uniform(-0.3, 0.3, 2)))
    return desired, ap, corrections


def test_law_matches_eq15_written_out():
    rng = np.random.default_rng(21)
    for _ in range(200):
        desired, ap, corr = random_case(rng)
        out = backstepping_control(desired, list(ap), corr, GAINS)
        u1, u2, ua, ub, ua_dot, ub_dot = law15(desired, ap, corr, GAINS)
        if out.assumption5_violated:
            continue
        np.testing.assert_allclose(out.u1, u1, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(out.u2, u2, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(out.u_a, ua, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(out.u_b, ub, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(out.u_a_dot, ua_dot, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(out.u_b_dot, ub_dot, rtol=1e-12, atol=1e-12)


def test_perfect_prediction_and_zero_errors_give_pure_feed_forward():
    """a_p = (a_d1, a_d1', a_d3, a_d3'), no injection: u_a = a_d1', u1 = a_d1'', u_b = a_d3' and the
    model (6) then produces exactly the desired horizontal acceleration a_d3''."""
    for t in np.linspace(0.0, 50.0, 251):
        desired = MISSION.derivatives(t, order=2)
        d = np.array(desired)
        ap = [d[0, 2], d[0, 3], d[1, 2], d[1, 3], d[0, 0], d[0, 1], d[1, 0], d[1, 1]]
        out = backstepping_control(desired, ap, ((0.0, 0.0), (0.0, 0.0)), GAINS)
        assert not out.assumption5_violated
        np.testing.assert_allclose(out.u_a, d[1, [2, 3]], atol=1e-14)
        np.testing.assert_allclose(out.u1, d[2, [2, 3]], atol=1e-14)
        np.testing.assert_allclose(out.u_b, d[1, [0, 1]], atol=1e-14)
        np.testing.assert_allclose(out.u_b_dot, d[2, [0, 1]], atol=1e-14)
        horizontal = (out.u1[0] - G) * g_np(ap[1]) @ np.asarray(out.u2)  # eq. (6), psi_a = psi_p1
        np.testing.assert_allclose(horizontal, d[2, [0, 1]], atol=1e-12)


def test_error_corrections_are_bounded_by_b():
    """|u_a - a_d1'| < b_1,2 and |u_b - a_d3'| < b_5,6 whatever the error (smooth-bounded), and
    the outer corrections of u1 and the horizontal acceleration are bounded by b_3,4 and b_7,8."""
    rng = np.random.default_rng(22)
    b = np.asarray(GAINS.b)
    for spread in (0.1, 1.0, 10.0, 1e3):
        for _ in range(100):
            desired, ap, corr = random_case(rng, spread)
            ap[2] = desired[1][2] + rng.uniform(-0.5, 0.5)  # keep nu_z < g (Assumption 5)
            out = backstepping_control(desired, list(ap), corr, GAINS)
            d = np.asarray(desired)
            # (<= b up to rounding: for huge errors tanh is 1.0 in floating point)
            assert np.all(np.abs(np.asarray(out.u_a) - d[1, [2, 3]]) <= b[0:2] * (1 + 1e-12))
            assert np.all(np.abs(np.asarray(out.u_b) - d[1, [0, 1]]) <= b[4:6] * (1 + 1e-12))
            if not out.assumption5_violated:
                assert np.all(np.abs(np.asarray(out.u1) - out.u_a_dot) <= b[2:4] + 1e-12)
                acc = (out.u1[0] - G) * g_np(ap[1]) @ np.asarray(out.u2)
                assert np.all(np.abs(acc - np.asarray(out.u_b_dot)) <= b[6:8] + 1e-9)


def test_assumption5_guard_keeps_nu_z_below_g():
    desired = MISSION.derivatives(20.0, order=2)
    d = np.array(desired)
    ap = [d[0, 2] - 50.0, d[0, 3], d[1, 2] - 50.0, d[1, 3], d[0, 0], d[0, 1], d[1, 0], d[1, 1]]
    # far above the target and rising fast: the law asks for a large downward acceleration
    strong = BacksteppingGains.uniform(b=20.0, c=5.0)
    out = backstepping_control(desired, ap, ((0.0, 0.0), (0.0, 0.0)), strong)
    assert out.assumption5_violated
    assert out.u1[0] == pytest.approx(G - ASSUMPTION5_MARGIN_M_S2)
    assert all(math.isfinite(v) for v in out.u2)


def run_reduced_closed_loop(duration: float, dt: float = 1e-3, t0: float = 5.0, prediction_error: float = 0.0):
    """Paper scheme (predictor + law) on the exact reduced plant with the input delay tau.

    The plant starts at rest a few centimetres off the trajectory; the predictor is seeded
    ``prediction_error`` off the true future state, so that the injection K e_p(t - tau) of
    eq. (7) is active too.
    """
    cfg = ControllerConfig(scheme="paper", tau=0.1, gains=GAINS)
    ctrl = GroundController(cfg, MISSION)
    lag = round(cfg.tau / dt)
    d = np.array(MISSION.derivatives(t0, order=1))
    s = np.array([d[0, 2] + 0.04, d[0, 3] - 0.05, 0.0, 0.0, d[0, 0] - 0.06, d[0, 1] + 0.05, 0.0, 0.0])
    ctrl.reset(t0, list(s))
    ctrl.predictor.reset(t0, list(s + prediction_error * np.array([1.0, -0.5, 0.0, 0.0, -1.0, 0.8, 0.0, 0.0])))
    sent = []
    steps = []
    corrections = []
    for i in range(round(duration / dt)):
        t = t0 + i * dt
        step = ctrl.update(t, list(s))
        steps.append(step)
        corrections.append(np.ravel(ctrl.predictor.rate_corrections()))
        cmd = step.command
        sent.append(((cmd.thrust_accel, cmd.yaw_accel), inputs_from_attitude(cmd.roll, cmd.pitch)))
        u = sent[i - lag] if i >= lag else ((0.0, 0.0), (0.0, 0.0))
        s = rk4(s, *u, dt)
    return steps, s, np.array(corrections)


def test_chain_rule_derivatives_match_finite_differences_along_a_run():
    """u_a' and u_b' of the law are the time derivatives of u_a and u_b along the closed loop."""
    dt = 1e-3
    steps, _, corrections = run_reduced_closed_loop(3.0, dt, prediction_error=0.03)
    # the injected-error terms K1 e_p1(t - tau), K3 e_p3(t - tau) take part
    assert np.all(np.max(np.abs(corrections), axis=0) > 0.05)
    assert not any(st.tilt_limited or st.thrust_limited for st in steps)
    ua = np.array([st.control.u_a for st in steps])
    ub = np.array([st.control.u_b for st in steps])
    ua_dot = np.array([st.control.u_a_dot for st in steps])
    ub_dot = np.array([st.control.u_b_dot for st in steps])
    fd_a = (ua[2:] - ua[:-2]) / (2 * dt)
    fd_b = (ub[2:] - ub[:-2]) / (2 * dt)
    for fd, an in ((fd_a, ua_dot[1:-1]), (fd_b, ub_dot[1:-1])):
        scale = np.max(np.abs(an), axis=0)
        assert np.all(scale > 0.05)
        np.testing.assert_allclose(fd, an, rtol=0, atol=1e-3 * np.max(scale))


def test_chain_rule_terms_are_not_just_the_feed_forward():
    """Along the same run the feedback part of u_a' is sizeable, so the previous test checks it."""
    steps, _, _ = run_reduced_closed_loop(1.0)
    ua_dot = np.array([st.control.u_a_dot for st in steps])
    ub_dot = np.array([st.control.u_b_dot for st in steps])
    ff_a = np.array([MISSION.derivatives(st.t + 0.1, order=2)[2][2:4] for st in steps])
    ff_b = np.array([MISSION.derivatives(st.t + 0.1, order=2)[2][0:2] for st in steps])
    assert np.max(np.abs(ua_dot - ff_a)) > 0.05
    assert np.max(np.abs(ub_dot - ff_b)) > 0.05


def test_reduced_closed_loop_converges_to_the_trajectory():
    """Lemmas 3 and 6 on the exact model: the tracking error goes from centimetres to ~0."""
    steps, s, _ = run_reduced_closed_loop(6.0, prediction_error=0.03)
    t_end = steps[-1].t + 1e-3
    d = np.array(MISSION.derivatives(t_end, order=0))[0]
    err = np.array([d[2] - s[0], d[0] - s[4], d[1] - s[5]])
    assert np.linalg.norm(err) < 1e-4
    assert abs(d[3] - s[1]) < 1e-4


def test_lyapunov_function_decreases_with_perfect_prediction():
    """Lemma 6 with a_p = a: V_a = 1/2 sum e_fj B_j^-1 e_fj (j = 1, 2) and its x-y twin never increase."""
    dt = 1e-3
    b = np.asarray(GAINS.b)
    t0 = 8.0
    d = np.array(MISSION.derivatives(t0, order=1))
    a = np.array([d[0, 2] + 0.3, d[0, 3] - 0.4, 0.5, -0.2, d[0, 0] + 0.4, d[0, 1] - 0.3, -0.3, 0.4])
    values = []
    for i in range(4000):
        t = t0 + i * dt
        desired = MISSION.derivatives(t, order=2)  # a_d(t) for the time-advanced model (11)
        out = backstepping_control(desired, list(a), ((0.0, 0.0), (0.0, 0.0)), GAINS)
        dd = np.asarray(desired)
        ef1, ef2 = dd[0, [2, 3]] - a[0:2], np.asarray(out.u_a) - a[2:4]
        ef3, ef4 = dd[0, [0, 1]] - a[4:6], np.asarray(out.u_b) - a[6:8]
        va = 0.5 * (ef1 @ (ef1 / b[0:2]) + ef2 @ (ef2 / b[2:4]))
        vb = 0.5 * (ef3 @ (ef3 / b[4:6]) + ef4 @ (ef4 / b[6:8]))
        values.append((va, vb))
        a = rk4(a, out.u1, out.u2, dt)
    v = np.array(values)
    assert v[0, 0] > 0.1 and v[0, 1] > 0.1
    assert np.all(np.diff(v, axis=0) <= 1e-9 * v[:-1] + 1e-12)
    assert np.all(v[-1] < 1e-6 * v[0])
