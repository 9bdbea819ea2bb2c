"""The attitude's echo delay, measured in flight (beyond the paper, docs/paper-notes.md B9).

Checked on signals with a known delay, on the recorded real ArduCopter flight (what the ArduPilot prior is
calibrated on), in the calibrated ArduPilot emulator offline (the delay it emulates, from a wrong prior), and
the horizon's slew in the controller.
"""

from __future__ import annotations

import math
import random
from pathlib import Path

import numpy as np
import pytest

from gcs.control.controller import HORIZON_SLEW_S_PER_S, ControllerConfig, GroundController
from gcs.control.echo_delay import EchoDelayEstimator, fit_echo_delay, lagged
from gcs.control.robust import VEHICLE_MODELS
from gcs.flight.mavlink_client import SampleClock
from gcs.report.metrics import COLUMNS
from sitl_vehicle import response

RECORDED = Path(__file__).parent / "data" / "ardupilot_echo.npz"


def _lemniscate_attitude(t: np.ndarray) -> np.ndarray:
    """Roll and pitch like the paper's lemniscate (0.2 and 0.1 Hz, 4 and 2.5 deg) [rad]."""
    return np.column_stack([np.radians(4.0) * np.sin(2 * math.pi * 0.2 * t),
                            np.radians(2.5) * np.cos(2 * math.pi * 0.1 * t)])


@pytest.mark.unit
@pytest.mark.parametrize(("delay", "gain", "lag"), [(0.113, 1.02, 0.0), (0.05, 0.95, 0.0), (0.16, 1.0, 0.187)])
def test_the_fit_finds_the_delay_and_gain_it_is_given(delay: float, gain: float, lag: float) -> None:
    """theta(t) = g L[theta_s](t - D) + c with 0.05 deg of noise: D within 1 ms, g within 1 %."""
    rng = np.random.default_rng(1)
    t_sent = np.arange(0.0, 6.0, 0.01)
    sent = _lemniscate_attitude(t_sent) + np.radians(rng.normal(0.0, 0.3, (len(t_sent), 2)))  # a rough command
    t_meas = np.arange(0.7, 6.0, 0.01) + 0.003
    truth = lagged(t_sent, sent, lag)
    meas = gain * np.column_stack([np.interp(t_meas - delay, t_sent, truth[:, j]) for j in range(2)])
    meas += np.radians([0.3, -0.2]) + np.radians(rng.normal(0.0, 0.05, meas.shape))
    fit = fit_echo_delay(t_sent, sent, t_meas, meas, lag_s=lag)
    assert fit is not None and fit.counts
    assert fit.delay_s == pytest.approx(delay, abs=0.001)
    assert fit.gain == pytest.approx(gain, rel=0.01)


@pytest.mark.unit
def test_a_hover_tells_nothing_and_a_flight_gives_the_median_of_its_fits() -> None:
    """Below the excitation floor no estimate; with motion, one once MIN_COUNTED fits count."""
    est = EchoDelayEstimator()
    for k in range(600):  # 6 s of hover: a tenth of a degree of wobble
        t = 0.01 * k
        est.add_sent(t, 0.001 * math.sin(3 * t), 0.0)
        est.add_measured(t, 0.001 * math.sin(3 * (t - 0.1)), 0.0)
        assert est.update(t) is None
    assert est.fits and not any(f.counts for _, f in est.fits)
    for k in range(600, 1600):  # then 10 s of the lemniscate's attitude, 110 ms late
        t = 0.01 * k
        est.add_sent(t, *_lemniscate_attitude(np.array([t]))[0])
        est.add_measured(t + 0.002, *_lemniscate_attitude(np.array([t + 0.002 - 0.110]))[0])
        est.update(t + 0.002)
    assert est.estimate_s == pytest.approx(0.110, abs=0.001)


@pytest.mark.unit
def test_the_recorded_arducopter_attitude_follows_the_sent_one_round_trip_plus_the_prior_later() -> None:
    """The recorded real ArduCopter flight (--estimate-bias --measure-delay, 8-45 s, roll): its attitude
    reappears a TIMESYNC round trip plus ArduPilot's latency prior after it was sent, and far less than the
    identification flight's 24.8 ms (the emulator's) would say."""
    d = np.load(RECORDED)
    t_sent, t_att = d["sent_t"].astype(float), d["att_t"].astype(float)
    window = (t_att > 8.0) & (t_att < 45.0)
    fit = fit_echo_delay(t_sent, d["sent_roll"].astype(float)[:, None], t_att[window],
                         d["att_roll"].astype(float)[window, None])
    assert fit is not None and fit.residual_deg < 0.1 * fit.excitation_deg and fit.gain == pytest.approx(1.0, abs=0.05)
    rtt = float(d["round_trip_s"])
    assert fit.delay_s == pytest.approx(rtt + VEHICLE_MODELS["ardupilot"].latency_s, abs=0.002)
    assert fit.delay_s < rtt + response.ARDUPILOT_LATENCY_S - 0.01


@pytest.mark.sim
def test_in_the_ardupilot_emulator_the_echo_is_its_delay_and_the_horizon_goes_there() -> None:
    """Offline, the calibrated ArduPilot emulator behind a 0.1 s uplink, the ground told a latency 35 ms too long:
    the echo is the emulated delay (uplink + SIM_ATT_LATENCY, within 3 ms), the horizon ends there, and the
    lemniscate's second half tracks better than with the wrong horizon kept."""
    from gcs.cli import build_parser
    from gcs.cli.options import simulation_config
    from gcs.sim.offline import simulate

    argv = ["simulate", "--attitude-response", "ardupilot", "--control-rate", "100", "--yaw-mode", "desired",
            "--estimate-bias", "--estimate-drag", "--drag", "0.255", "--velocity-offset", "0.2", "--measure-delay",
            "--vehicle-latency", "0.06", "--duration", "30"]
    results = {echo: simulate(simulation_config(build_parser().parse_args(argv + ["--estimate-horizon"] * echo), {}))
               for echo in (True, False)}
    truth = 0.1 + response.ARDUPILOT_LATENCY_S
    with_echo = results[True]
    assert with_echo.estimates["echo_delay"]["estimate_s"] == pytest.approx(truth, abs=0.003)
    assert with_echo.estimates["horizon_final_s"] == pytest.approx(truth, abs=0.004)
    assert "echo_delay" not in results[False].estimates
    late = {echo: _rms_after(r, 15.0) for echo, r in results.items()}
    assert late[True] < 0.6 * late[False]


def _rms_after(result, t0: float) -> float:  # noqa: ANN001
    """RMS position error against the truth after t0 [s] (up to the lemniscate's end)."""
    c = {n: i for i, n in enumerate(COLUMNS)}
    s = result.series
    w = (s[:, c["t"]] > t0) & (s[:, c["t"]] < 45.0)
    d = s[w][:, [c["x"], c["y"], c["z"]]] - s[w][:, [c["x_d"], c["y_d"], c["z_d"]]]
    return float(np.sqrt(np.mean(np.sum(d * d, axis=1))))


@pytest.mark.unit
def test_the_horizon_is_steered_at_its_slew_rate_and_lands_on_the_target() -> None:
    ctl = GroundController(ControllerConfig(tau=0.13, estimate_bias=True))
    ctl.reset(0.0, [0.0] * 8)
    assert ctl.steer_horizon(0.11) and not ctl.steer_horizon(0.112)  # within the deadband: the same target
    taus = []
    for k in range(1, 400):
        ctl.update(0.01 * k, [0.0] * 8)
        taus.append(ctl.config.tau)
    steps = np.abs(np.diff([0.13, *taus]))
    assert steps.max() <= HORIZON_SLEW_S_PER_S * 0.01 + 1e-12
    assert taus[-1] == pytest.approx(0.11) and ctl.horizon_target_s is None
    assert taus[205] == pytest.approx(0.11)  # 20 ms at 10 ms/s: there after 2 s
    with pytest.raises(ValueError):  # a target Lemma 3 refuses is refused before the first step
        GroundController(ControllerConfig(tau=0.1, predictor_gains=(10.0,) * 8)).steer_horizon(0.2)


@pytest.mark.unit
def test_another_stream_is_mapped_on_the_sample_clock_without_teaching_it() -> None:
    """ATTITUDE's stamps are mapped by the offset LOCAL_POSITION_NED's taught the clock; they teach it nothing."""
    clock = SampleClock()
    rng = random.Random(3)
    for k in range(200):
        clock.ground_time(0.01 * k, 100.0 + 0.01 * k + 0.004 + rng.uniform(0.0, 0.003))
    offset = clock.map_time(1.0, 1e9) - 1.0
    assert offset == pytest.approx(100.004, abs=2e-4)
    assert clock.map_time(2.5, 102.51) == pytest.approx(2.5 + offset)  # and not after its arrival:
    assert clock.map_time(2.5, 102.0) == 102.0
    assert clock.map_time(2.5, 102.0) == 102.0 and clock.map_time(0.0, 7.0) == 7.0
    assert clock.map_time(1.0, 1e9) - 1.0 == offset  # unchanged by the mapping
