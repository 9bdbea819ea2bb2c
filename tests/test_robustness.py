"""Beyond the paper: bias estimation, measured delay, up/down delay split, measurement noise.

The claims of docs/paper-notes.md B1-B3, each on a short offline mission (the
lemniscate starts at 5 s; the metrics window is 5 s to the end of the run):

* the bias estimator's stability condition, the analogue of Lemma 3, and the
  linear error system it describes (simulated as a delay-differential equation);
* with 20 % mass error the paper's scheme has a steady offset and the extended
  scheme is within 2x of the nominal run;
* with the configured tau off by 50 %, the measured delay brings the error back;
* 0.1 s up + 0.1 s down is, for the ground, the same loop as 0.2 s one way;
* with 1 cm position noise the measurement filter keeps the loop bounded.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from gcs.control.controller import ControllerConfig
from gcs.control.stability import (
    UnstablePredictorGains,
    bias_channel_roots,
    check_bias_gains,
    check_innovation_filter,
    default_bias_gain,
    filtered_channel_roots,
    paper_predictor_gain,
    rightmost_root,
)
from gcs.report.metrics import COLUMNS
from gcs.sim.compare import CONDITIONS, ground_clock_shift, observed_error, run_offline, simulation_for
from gcs.sim.offline import SimulationConfig, simulate
from sitl_vehicle.params import OnboardGains

TAU = 0.1
K = paper_predictor_gain(TAU)
SHORT = 15.0  # s: take-off, 10 s of lemniscate


def run(duration: float = SHORT, **kw) -> SimulationConfig:  # noqa: ANN003
    ctrl = kw.pop("controller", ControllerConfig(tau=TAU))
    return simulate(SimulationConfig(controller=ctrl, duration_s=duration, **kw))


@pytest.fixture(scope="module")
def nominal():
    return run()


# ------------------------------------------------------------------ Lemma 3 analogue for the bias state
def _characteristic(tau: float, k: float, l: float, lam: complex) -> complex:
    return lam * lam + (k * lam + l) * np.exp(-tau * lam)


@pytest.mark.parametrize("tau", [0.02, 0.1, 0.5])
@pytest.mark.unit
def test_bias_channel_roots_are_roots_and_default_gain_is_stable(tau: float) -> None:
    k = paper_predictor_gain(tau)
    l = default_bias_gain(k)
    assert l == pytest.approx(0.4 * k * k)
    roots = bias_channel_roots(tau, k, l)
    assert len(roots) >= 3
    for r in roots:
        assert abs(_characteristic(tau, k, l, r)) < 1e-8 * (1 + abs(r) ** 2)
    # rightmost pair about (-0.26 +- 0.17j)/tau: stable, and the roots scale with 1/tau
    assert roots[0].real < 0
    assert roots[0].real * tau == pytest.approx(-0.2641, abs=2e-3)
    assert abs(roots[0].imag) * tau == pytest.approx(0.1665, abs=2e-3)
    check_bias_gains(tau, (k,) * 4, (l,) * 4)  # accepted


@pytest.mark.unit
def test_bias_channel_roots_survive_seeds_that_newton_sends_far_left() -> None:
    # measured horizons about a real PX4 flight's, k below the default: Newton from some seeds ran to Re(lambda)
    # where exp(-tau lambda) overflows, and gcs fly died of the OverflowError before take-off
    for tau, k in ((0.252, 1.4), (0.2635, 1.63)):
        _check_roots(tau, k)


def _check_roots(tau: float, k: float) -> None:
    l = default_bias_gain(k)
    roots = bias_channel_roots(tau, k, l)
    assert roots and roots[0].real < 0
    for r in roots:
        assert abs(_characteristic(tau, k, l, r)) < 1e-8 * (1 + abs(r) ** 2)
    check_bias_gains(tau, (k,) * 4, (l,) * 4)  # accepted, no exception


@pytest.mark.unit
def test_bias_gain_above_the_limit_is_refused_with_a_clear_message() -> None:
    l = 3.0 * K * K
    roots = bias_channel_roots(TAU, K, l)
    assert roots[0].real > 0  # the pair has crossed (near l = 2.4 k^2)
    with pytest.raises(UnstablePredictorGains, match=r"bias estimator unstable on z: .* lower l"):
        check_bias_gains(TAU, (K,) * 4, (l,) * 4)
    with pytest.raises(UnstablePredictorGains, match="bias estimator unstable"):
        ControllerConfig(tau=TAU, estimate_bias=True, bias_gains=(l,) * 4)
    with pytest.raises(UnstablePredictorGains, match="must be positive"):
        ControllerConfig(tau=TAU, estimate_bias=True, bias_gains=(0.0,) * 4)
    # the boundary: stable at 2 k^2, unstable at 2.5 k^2
    assert bias_channel_roots(TAU, K, 2.0 * K * K)[0].real < 0 < bias_channel_roots(TAU, K, 2.5 * K * K)[0].real


def simulate_bias_error_system(tau: float, k: float, l: float, duration: float, dt: float = 1e-4):
    """e2' = e_d - k e2(t - tau), e_d' = -l e2(t - tau); e2 = 1, e_d = 0 for t <= 0 (Heun, exact delay)."""
    lag = round(tau / dt)
    n = round(duration / dt)
    e2 = np.empty(n + lag + 1)
    ed = np.empty(n + lag + 1)
    e2[: lag + 1] = 1.0
    ed[: lag + 1] = 0.0
    for i in range(lag, n + lag):
        d0, d1 = e2[i - lag], e2[i + 1 - lag]
        f2 = ed[i] - k * d0
        fd = -l * d0
        pd = ed[i] + dt * fd  # Euler predictor of e_d (e2 enters only delayed)
        e2[i + 1] = e2[i] + 0.5 * dt * (f2 + pd - k * d1)
        ed[i + 1] = ed[i] + 0.5 * dt * (fd - l * d1)
    t = np.arange(n + 1) * dt
    return t, e2[lag:], ed[lag:]


def envelope_rate(t: np.ndarray, e: np.ndarray, period: float, t_from: float, t_to: float) -> float:
    """Exponential rate of the energy of e over sliding windows of one period (= Re of the dominant root)."""
    dt = t[1] - t[0]
    w = max(1, int(round(period / dt)))
    energy = np.convolve(e * e, np.ones(w), mode="valid") * dt
    tc = t[: len(energy)] + 0.5 * period
    m = (tc >= t_from) & (tc <= t_to)
    slope = np.polyfit(tc[m], np.log(energy[m]), 1)[0]
    return 0.5 * slope


@pytest.mark.sim
def test_error_system_converges_for_the_default_and_diverges_for_a_large_gain() -> None:
    l_ok = default_bias_gain(K)
    root = bias_channel_roots(TAU, K, l_ok)[0]
    t, e2, ed = simulate_bias_error_system(TAU, K, l_ok, 8.0)
    assert abs(e2[-1]) < 1e-6 and abs(ed[-1]) < 1e-5
    rate = envelope_rate(t, e2, 2 * math.pi / abs(root.imag), 1.0, 6.0)
    assert rate == pytest.approx(root.real, rel=0.08), (rate, root)
    l_bad = 3.0 * K * K
    root = bias_channel_roots(TAU, K, l_bad)[0]
    t, e2, ed = simulate_bias_error_system(TAU, K, l_bad, 8.0)
    assert np.max(np.abs(e2[t > 6.0])) > 10.0
    rate = envelope_rate(t, e2, 2 * math.pi / abs(root.imag), 2.0, 8.0)
    assert rate == pytest.approx(root.real, rel=0.08), (rate, root)


# ------------------------------------------------------------------ measurement filter: its stability condition
@pytest.mark.unit
def test_innovation_filter_condition() -> None:
    # a fast filter leaves the unfiltered spectrum (eq. 10) in place
    k = 0.2 / TAU
    fast = filtered_channel_roots(TAU, k, 1e4)[0]
    assert fast == pytest.approx(rightmost_root(TAU, k), rel=1e-2)
    for l in (0.0, default_bias_gain(K)):
        roots = filtered_channel_roots(TAU, K, 5.0, l)
        w = 2 * math.pi * 5.0
        p = 2 if l else 1
        for r in roots[:6]:
            c = K * r + l if l else K
            f = r**p * (r + w) ** 2 + c * w * w * np.exp(-TAU * r)
            assert abs(f) < 1e-8 * (1 + abs(r) ** (p + 2))
        assert roots[0].real < 0
    check_innovation_filter(TAU, (K,) * 8, 5.0, (default_bias_gain(K),) * 4)
    # too slow a filter against 1/tau is refused (Lemma 3 with the filter's phase lag)
    k02 = paper_predictor_gain(0.02)
    with pytest.raises(UnstablePredictorGains, match="raise the cut-off"):
        check_innovation_filter(0.02, (k02,) * 8, 5.0, (default_bias_gain(k02),) * 4)
    with pytest.raises(UnstablePredictorGains, match="measurement filter 5 Hz destabilises"):
        ControllerConfig(tau=0.02, estimate_bias=True, measurement_filter_hz=5.0)
    with pytest.raises(ValueError, match="cut-off must be >= 0"):
        ControllerConfig(measurement_filter_hz=-1.0)


# ------------------------------------------------------------------ mass (hover-thrust) error
@pytest.mark.sim
def test_mass_error_offset_of_the_paper_and_bias_estimation(nominal) -> None:  # noqa: ANN001
    ref = nominal.metrics.rms_position_error_m
    for err in (0.2, -0.2):
        paper = run(mass_error=err)
        m = paper.metrics
        t = paper.column("t")
        w = t >= 5.0
        offset_z = float(np.mean(paper.column("z")[w] - paper.column("z_d")[w]))
        # heavier: sags (NED z > desired); lighter: floats; about g * err / (b2 c2 ...) = 0.25 m
        assert np.sign(offset_z) == np.sign(err) and 0.2 < abs(offset_z) < 0.3, offset_z
        assert m.rms_position_error_m > 1000 * ref
        bias = run(controller=ControllerConfig(tau=TAU, estimate_bias=True), mass_error=err)
        assert bias.metrics.bounded
        assert bias.metrics.rms_position_error_m < 2.0 * ref, (bias.metrics.rms_position_error_m, ref)
        print(f"mass error {err:+.0%}: paper offset z {offset_z * 1000:.1f} mm, "
              f"RMS {m.rms_position_error_m * 1000:.1f} mm; "
              f"bias estimation {bias.metrics.rms_position_error_m * 1000:.4f} mm; nominal {ref * 1000:.4f} mm")


@pytest.mark.sim
def test_extended_scheme_with_mass_error_within_2x_of_nominal(nominal) -> None:  # noqa: ANN001
    row = run_offline("mass+20", "extended", SHORT, engine="reference")
    assert row["bounded"] and row["estimate_bias"] and row["measure_delay"]
    assert row["rms_position_error_m"] < 2.0 * nominal.metrics.rms_position_error_m


# ------------------------------------------------------------------ configured vs actual delay
@pytest.mark.parametrize("actual", [0.05, 0.15])
@pytest.mark.sim
def test_measured_delay_recovers_a_50_percent_mismatch(nominal, actual: float) -> None:  # noqa: ANN001
    ref = nominal.metrics.rms_position_error_m
    wrong = run(uplink_delay_s=actual).metrics.rms_position_error_m
    measured = run(uplink_delay_s=actual, measure_delay=True)
    fixed = measured.metrics.rms_position_error_m
    assert wrong > 50 * ref  # mm against hundredths of a mm
    assert measured.metrics.bounded and fixed < 3.0 * ref, (fixed, ref)
    print(f"actual delay {actual} s with tau 0.1 s: {wrong * 1000:.3f} mm; measured delay {fixed * 1000:.4f} mm; "
          f"nominal {ref * 1000:.4f} mm")


# ------------------------------------------------------------------ up/down split
@pytest.mark.sim
def test_up_down_split_is_the_same_loop_as_one_way() -> None:
    """0.1 s up + 0.1 s down vs 0.2 s up: with the horizon = measured round trip and telemetry stamped
    by arrival (what a ground station can do), the vehicle flies the same path, 0.1 s earlier on the
    ground's clock, and the ground sees the same tracking error."""
    ctrl = ControllerConfig(tau=TAU, estimate_bias=True)
    split = run(controller=ctrl, uplink_delay_s=0.1, downlink_delay_s=0.1, measure_delay=True)
    oneway = run(controller=ctrl, uplink_delay_s=0.2, measure_delay=True)
    shift = round(0.1 / 1e-3)
    xs, xo = split.series[:, 1:5], oneway.series[:, 1:5]  # x, y, z, psi
    assert np.max(np.abs(xs[:-shift] - xo[shift:])) < 1e-9
    window = (5.0, SHORT)
    seen = observed_error(split.series, COLUMNS, split.config.mission, 0.1, window)
    assert seen == pytest.approx(oneway.metrics.rms_position_error_m, rel=1e-6)
    assert ground_clock_shift(split.series, COLUMNS, window) == pytest.approx(0.1, abs=2e-3)
    assert abs(ground_clock_shift(oneway.series, COLUMNS, window)) < 2e-3
    # on the plant's clock the split run is 0.1 s early: ~ speed x 0.1 s of error
    assert split.metrics.rms_position_error_m > 100 * seen


@pytest.mark.sim
def test_up_down_split_in_the_compare_rows() -> None:
    split = run_offline("updown", "extended", SHORT)
    oneway = run_offline("oneway", "extended", SHORT)
    assert split["rms_observed_error_m"] == pytest.approx(oneway["rms_position_error_m"], rel=1e-6)
    paper = run_offline("updown", "paper", SHORT)  # horizon = the input delay only: the downlink is ignored
    assert paper["rms_observed_error_m"] > 20 * split["rms_observed_error_m"]


@pytest.mark.unit
def test_arrival_stamps_option() -> None:
    cfg = simulation_for(CONDITIONS["updown"], "paper", 6.0)
    assert cfg.measurement_stamps == "arrival" and not cfg.measure_delay
    assert simulation_for(CONDITIONS["nominal"], "paper", 6.0).measurement_stamps == "taken"
    with pytest.raises(ValueError, match="measurement stamps"):
        SimulationConfig(measurement_stamps="guess")


# ------------------------------------------------------------------ noise
@pytest.mark.sim
def test_position_noise_is_amplified_by_differencing_and_bounded_with_the_measurement_filter(nominal) -> None:  # noqa: ANN001
    # the vehicle differencing the received rates (the paper's reading, docs/noise.md): 1 cm of noise costs
    # millimetres (centimetres before the ground's rate became the analytic one blended with a low-passed
    # difference, 2.8 mm since); the measurement filter takes the noise out before it reaches the commands
    differencing = OnboardGains(reference="difference")
    raw = run(noise_pos_m=0.01, onboard=differencing)
    filt = run(controller=ControllerConfig(tau=TAU, measurement_filter_hz=5.0), noise_pos_m=0.01, onboard=differencing)
    m = filt.metrics
    assert m.bounded and m.rms_position_error_m < 0.002 and m.max_tilt_deg < 9.0, m  # 1 cm noise -> < 2 mm
    assert raw.metrics.rms_position_error_m > 2.0 * m.rms_position_error_m
    # without noise the filter costs little, and off (the default) it changes nothing
    quiet = run(controller=ControllerConfig(tau=TAU, measurement_filter_hz=5.0))
    assert quiet.metrics.rms_position_error_m < 2.0 * nominal.metrics.rms_position_error_m
    off = run(controller=ControllerConfig(tau=TAU, measurement_filter_hz=0.0))
    assert np.array_equal(off.series, nominal.series)
