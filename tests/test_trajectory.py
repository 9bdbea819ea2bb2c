"""The mission: eq. (17) between 5 and 45 s, C^4 blends, take-off and landing (docs/paper-notes.md C1)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from gcs.control.trajectory import MAX_ORDER, LemniscateMission, smoothstep

pytestmark = pytest.mark.unit

MISSION = LemniscateMission()


def eq17(t: float) -> np.ndarray:
    """Eq. (17) as printed: x_d, y_d, z_d, psi_d."""
    return np.array(
        [
            math.sin(t * math.pi / 5) / 2,
            math.sin(2 * t * math.pi / 5) / 2,
            -1 - math.sin(t * math.pi / 10) / 2,
            math.sin(t * math.pi / 20) / 2,
        ]
    )


def deriv(t: float, mission: LemniscateMission = MISSION) -> np.ndarray:
    """derivatives(t) as an array [order, component]."""
    return np.array(mission.derivatives(t, order=MAX_ORDER))


def boundaries(m: LemniscateMission) -> list[float]:
    land0 = m.end_s + m.landing_delay_s
    return [
        m.takeoff_start_s,
        m.takeoff_start_s + m.takeoff_s,
        m.start_s,
        m.start_s + m.blend_s,
        m.end_s - m.blend_s,
        m.end_s,
        land0,
        land0 + m.landing_s,
    ]


def test_mission_timeline_is_the_papers():
    assert MAX_ORDER >= 4
    assert MISSION.start_s == 5.0 and MISSION.end_s == 45.0
    assert MISSION.takeoff_start_s + MISSION.takeoff_s <= MISSION.start_s
    assert MISSION.duration_s >= MISSION.end_s + MISSION.landing_delay_s + MISSION.landing_s


@pytest.mark.parametrize("order", [1, 2, 3, 4])
def test_derivatives_match_central_finite_differences(order):
    """d^k/dt^k by a central difference of the (k-1)-th derivative, at points all along the mission."""
    h = 1e-5
    times = np.concatenate([np.linspace(0.1, 49.9, 137), [0.6, 4.4, 5.3, 6.9, 7.2, 43.1, 44.7, 45.6, 49.4]])
    for t in times:
        lo = np.array(MISSION.derivatives(t - h, order=MAX_ORDER))[order - 1]
        hi = np.array(MISSION.derivatives(t + h, order=MAX_ORDER))[order - 1]
        fd = (hi - lo) / (2 * h)
        got = deriv(t)[order]
        scale = 1.0 + np.max(np.abs(got))
        np.testing.assert_allclose(got, fd, rtol=0, atol=1e-5 * scale, err_msg=f"t={t}, order={order}")


def test_derivatives_match_finite_differences_of_the_position_itself():
    """Orders 1..4 from central difference stencils applied to the value only."""
    h = 1e-2
    stencils = {
        1: ([-1, 0, 1], 2 * h),
        2: ([1, -2, 1], h**2),
        3: ([-1, 2, 0, -2, 1], 2 * h**3),
        4: ([1, -4, 6, -4, 1], h**4),
    }
    for t in (6.3, 12.0, 20.7, 33.3, 43.6, 2.5, 47.5):
        for order, (weights, denom) in stencils.items():
            n = len(weights) // 2
            values = [np.array(MISSION.derivatives(t + (j - n) * h, order=0))[0] for j in range(len(weights))]
            fd = sum(w * v for w, v in zip(weights, values)) / denom
            got = deriv(t)[order]
            np.testing.assert_allclose(got, fd, rtol=0, atol=2e-3 * (1.0 + np.max(np.abs(got))),
                                       err_msg=f"t={t}, order={order}")


def assert_c4_at(b: float, mission: LemniscateMission) -> None:
    """Derivatives 0..4 continuous at b: the left-right gap shrinks in proportion to the gap width.

    A jump in the k-th derivative leaves a gap that does not shrink; a
    continuous k-th derivative with a bounded (k+1)-th one gives a gap of
    at most 2 eps sup|d^(k+1)|, so dividing eps by 100 divides the gap by ~100 (tolerance: 20).
    """
    wide, narrow = 1e-6, 1e-8
    gap_wide = np.abs(deriv(b + wide, mission) - deriv(b - wide, mission))
    gap_narrow = np.abs(deriv(b + narrow, mission) - deriv(b - narrow, mission))
    at = deriv(b, mission)
    for k in range(MAX_ORDER + 1):
        floor = 1e-8 * (1.0 + np.max(np.abs(at[k])))
        assert np.all(gap_narrow[k] <= 0.05 * gap_wide[k] + floor), (b, k, gap_wide[k], gap_narrow[k])
        # and the value at b itself is the common limit
        np.testing.assert_allclose(at[k], deriv(b + narrow, mission)[k], rtol=0,
                                   atol=2 * gap_narrow[k].max() + floor, err_msg=f"order {k} at t={b}")


@pytest.mark.parametrize("index", range(8))
def test_c4_continuity_at_every_blend_boundary(index):
    """Take-off start/end, eq. (17) start, start + blend, end - blend, end, landing start/end."""
    assert_c4_at(boundaries(MISSION)[index], MISSION)


def test_c4_continuity_with_other_blend_lengths():
    m = LemniscateMission(start_s=6.0, end_s=26.0, blend_s=0.7, takeoff_start_s=1.0, takeoff_s=2.5,
                          landing_delay_s=1.0, landing_s=3.0)
    for b in boundaries(m):
        assert_c4_at(b, m)


def test_c4_check_detects_a_jump():
    """The continuity check above is not vacuous: the 5th derivative of the blend does jump."""
    wide, narrow = 1e-6, 1e-8
    b = MISSION.start_s
    jump5 = [abs(smoothstep(b + e, b, MISSION.blend_s, order=5)[5] - smoothstep(b - e, b, MISSION.blend_s, order=5)[5])
             for e in (wide, narrow)]
    assert jump5[1] > 0.5 * jump5[0] > 0.0


def test_eq17_reproduced_exactly_at_t_minus_5_between_the_blends():
    for t in np.linspace(MISSION.start_s + MISSION.blend_s, MISSION.end_s - MISSION.blend_s, 301):
        np.testing.assert_allclose(deriv(t)[0], eq17(t - 5.0), rtol=0, atol=1e-12)
        # and its first derivative, analytically
        tau = t - 5.0
        w = np.array([math.pi / 5, 2 * math.pi / 5, math.pi / 10, math.pi / 20])
        want = 0.5 * w * np.cos(w * tau) * np.array([1, 1, -1, 1])
        np.testing.assert_allclose(deriv(t)[1], want, rtol=0, atol=1e-12)


@pytest.mark.parametrize("t", [5.0, 45.0])
def test_hover_at_one_metre_when_eq17_starts_and_ends(t):
    d = deriv(t)
    np.testing.assert_allclose(d[0], [0.0, 0.0, -1.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(d[1:], 0.0, atol=1e-12)
    # eq. (17) at t - 5 is itself a hover point there (whole periods), so the blend does not jump
    np.testing.assert_allclose(eq17(t - 5.0), [0.0, 0.0, -1.0, 0.0], atol=1e-12)


def test_starts_and_ends_on_the_ground():
    np.testing.assert_allclose(deriv(0.0)[0], [0.0, 0.0, 0.0, 0.0], atol=0)
    np.testing.assert_allclose(deriv(0.0)[1:], 0.0, atol=0)
    end = deriv(MISSION.duration_s)
    assert end[0][2] == pytest.approx(MISSION.landing_z_m)
    assert end[0][2] >= 0.0  # at or below the floor: it settles with thrust below weight
    np.testing.assert_allclose(end[1:], 0.0, atol=1e-12)


def test_hover_plateaus_before_and_after_eq17():
    for t in np.linspace(MISSION.takeoff_start_s + MISSION.takeoff_s, MISSION.start_s, 11):
        np.testing.assert_allclose(deriv(t)[0], [0, 0, -1, 0], atol=1e-12)
    for t in np.linspace(MISSION.end_s, MISSION.end_s + MISSION.landing_delay_s, 11):
        np.testing.assert_allclose(deriv(t)[0], [0, 0, -1, 0], atol=1e-12)


def test_future_desired_is_the_trajectory_shifted_by_tau():
    for t in (3.0, 5.0, 17.3, 44.95):
        np.testing.assert_allclose(MISSION.future_desired(t, 0.1), MISSION.derivatives(t + 0.1, order=2))


def test_origin_offsets_position_and_heading():
    m = LemniscateMission(origin=(1.5, -2.0, 0.4))
    for t in (0.0, 3.0, 12.5, 40.0):
        np.testing.assert_allclose(deriv(t, m)[0], deriv(t)[0] + [1.5, -2.0, 0.0, 0.4], atol=1e-12)
        np.testing.assert_allclose(deriv(t, m)[1:], deriv(t)[1:], atol=1e-12)


def test_smoothstep_is_monotone_and_c4():
    s = np.linspace(-0.1, 1.1, 241)
    v = np.array([smoothstep(x, 0.0, 1.0) for x in s])
    assert np.all(np.diff(v[:, 0]) >= -1e-15)
    assert v[0, 0] == 0.0 and v[-1, 0] == 1.0
    for edge in (0.0, 1.0):
        # C^4: derivatives 0..4 continuous (the 4th one within 2 eps sup|d^5| = 2e-9 * 15120)
        np.testing.assert_allclose(smoothstep(edge - 1e-9, 0.0, 1.0), smoothstep(edge + 1e-9, 0.0, 1.0),
                                   atol=1e-4)
    # the middle of the step is the 1/2 point and symmetric
    assert smoothstep(0.5, 0.0, 1.0)[0] == pytest.approx(0.5)


def test_reference_stays_within_assumption_8_bounds():
    """Bounded first and second derivatives (Assumption 8) and nu_z < g (Assumption 5) for feed-forward."""
    t = np.linspace(0.0, MISSION.duration_s, 2001)
    d = np.array([MISSION.derivatives(x, order=2) for x in t])
    assert np.max(np.abs(d[:, 1])) < 2.0
    assert np.max(np.abs(d[:, 2])) < 3.0
    assert np.max(d[:, 2, 2]) < 9.81
