"""The autopilot's attitude response (docs/paper-notes.md B4: real autopilots steer slower than eq. 3).

* :class:`sitl_vehicle.onboard.FirstOrderShaping` is the first-order lag it claims to be,
  offline and in the real SITL process (``--param ATC_INPUT_TC=0.15``, a pymavlink client), and
  ``--attitude-response ardupilot`` steps as :mod:`sitl_vehicle.response` says;
* the lag-aware predictor (``attitude_lag_s``) converges on a plant that is the reduced model
  plus a first-order attitude lag, and the paper's predictor does not;
* :func:`gcs.control.identification.identify_attitude_lag` recovers the lag from offline flight data.
"""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from gcs.control.controller import ControllerConfig
from gcs.control.identification import identify_attitude_lag
from gcs.control.predictor import StatePredictor
from gcs.control.reduced_model import attitude_from_inputs, horizontal_accel, inputs_from_attitude
from gcs.control.stability import paper_predictor_gain
from gcs.report.metrics import COLUMNS
from gcs.sim.offline import SimulationConfig, simulate
from sitl_vehicle.onboard import ATTITUDE_RESPONSES, AttitudeReference, AttitudeTarget, FirstOrderShaping
from tests.support import deadline, quat_from_euler, vehicle

G = 9.81


# ------------------------------------------------------------------ the shaping stage itself
@pytest.mark.parametrize("tc", [ATTITUDE_RESPONSES["ardupilot"], ATTITUDE_RESPONSES["px4"]])
@pytest.mark.unit
def test_first_order_shaping_step_response(tc: float) -> None:
    ref = AttitudeReference()
    ref.receive(0.0, AttitudeTarget(0.1, -0.2, 0.3, (0.0, 0.0, 0.0), 0.0))
    shaping = FirstOrderShaping(tc)
    dt = 1e-3
    for i in range(1, 1001):
        out = shaping.apply(dt, ref)
        t = i * dt
        step = 1.0 - math.exp(-t / tc)
        assert out.angles[0] == pytest.approx(0.1 * step, abs=1e-12)
        assert out.angles[1] == pytest.approx(-0.2 * step, abs=1e-12)
        assert out.rates[0] == pytest.approx(0.1 / tc * math.exp(-t / tc), abs=1e-9)
        assert out.accels[1] == pytest.approx(0.2 / tc**2 * math.exp(-t / tc), abs=1e-6)  # (0 - rate) / T
        assert out.angles[2] == 0.3  # yaw is not shaped
    assert ATTITUDE_RESPONSES["ardupilot"] == 0.15 and ATTITUDE_RESPONSES["paper"] == 0.0
    # T = 0: the paper's pure eq. (3) loop, the reference passes through untouched
    assert FirstOrderShaping(0.0).apply(dt, ref) is ref


# ------------------------------------------------------------------ in the SITL process
def _step_response(*options: str) -> tuple[np.ndarray, np.ndarray]:
    """Hover, then a 10 deg pitch step by SET_ATTITUDE_TARGET; ATTITUDE (time_boot_ms, pitch) after it."""
    with deadline(40), vehicle(*options, "--param", "GUID_OPTIONS=8") as (_, v):
        v.guided_armed()
        v.stream(2.6, thrust=0.05)  # ArduCopter's motor start (the ardupilot preset's SIM_ARM_DELAY 2 + spool-up)
        v.stream(1.0, thrust=0.6)  # off the ground
        v.stream(0.5, thrust=0.5)  # hover thrust
        q = quat_from_euler(0.0, math.radians(10.0), 0.0)
        samples = []
        end = time.monotonic() + 1.5
        while time.monotonic() < end:
            # rates given (zero) rather than differenced: the step carries no rate spike
            v.setpoint(q, 0.5, type_mask=0, rates=(0.0, 0.0, 0.0))
            for m in v.pump(0.02):
                if m.get_type() == "ATTITUDE":
                    samples.append((m.time_boot_ms * 1e-3, math.degrees(m.pitch)))
        v.stream(0.2, thrust=0.5)
    data = np.array(samples)
    return data[:, 0], data[:, 1]


def _first_order_fit(t: np.ndarray, pitch: np.ndarray, final: float, lo: float = 0.3, hi: float = 0.95) -> float:
    """T from log(1 - pitch / final) against t over the lo..hi part of the rise."""
    frac = pitch / final
    m = (frac > lo) & (frac < hi)
    slope = np.polyfit(t[m], np.log(1.0 - frac[m]), 1)[0]
    return -1.0 / slope


@pytest.mark.process
@pytest.mark.realtime
def test_sitl_attitude_step_follows_the_first_order_shaping() -> None:
    # ATC_INPUT_TC alone (no acceleration limit, no rate loop): the first-order lag
    t, pitch = _step_response("--param", "ATC_INPUT_TC=0.15")
    assert pitch[-1] == pytest.approx(10.0, abs=0.3)
    tc = _first_order_fit(t, pitch, 10.0)
    assert tc == pytest.approx(0.15, abs=0.025), tc
    # the whole rise after the first samples: within 0.8 deg of 10 (1 - e^-(t - t0)/0.15)
    t0 = t[np.argmax(pitch > 0.5)] + 0.15 * math.log(1.0 - pitch[np.argmax(pitch > 0.5)] / 10.0)
    model = 10.0 * (1.0 - np.exp(-np.clip(t - t0, 0.0, None) / 0.15))
    assert np.max(np.abs(pitch - model)[t > t0]) < 0.8
    # the paper's eq. (3) loop alone is much faster
    t_p, pitch_p = _step_response("--attitude-response", "paper")
    assert _first_order_fit(t_p, pitch_p, 10.0) < 0.08


def _rise_time(t: np.ndarray, y: np.ndarray, final: float) -> float:
    """10 % to 90 % rise time [s] (linear interpolation between samples)."""
    def cross(level: float) -> float:
        i = int(np.argmax(y >= level))
        return float(t[i - 1] + (level - y[i - 1]) * (t[i] - t[i - 1]) / (y[i] - y[i - 1]))
    return cross(0.9 * final) - cross(0.1 * final)


@pytest.mark.process
@pytest.mark.realtime
def test_sitl_attitude_step_follows_the_fitted_ardupilot_model() -> None:
    """``--attitude-response ardupilot`` in the SITL process: the 10 deg step rises as the fitted model does."""
    from sitl_vehicle.response import ARDUPILOT_RESPONSE, simulate_axis

    t, pitch = _step_response("--attitude-response", "ardupilot")
    assert pitch[-1] == pytest.approx(10.0, abs=0.3)
    tm = np.arange(0.0, 1.5, 0.001)
    model = np.degrees(simulate_axis(ARDUPILOT_RESPONSE, np.array([0.0, 1e-3]), np.radians([0.0, 10.0]),
                                     np.zeros(2), tm, 0.0, dt=0.001))
    assert _rise_time(t, pitch, 10.0) == pytest.approx(_rise_time(tm, model, 10.0), abs=0.03)


# ------------------------------------------------------------------ the lag-aware predictor
def _commands(t: float) -> tuple[tuple[float, float], tuple[float, float]]:
    """An exciting open-loop input: thrust, yaw acceleration, roll and pitch targets."""
    u1 = (0.3 * math.sin(1.1 * t), 0.1 * math.cos(0.9 * t))
    return u1, inputs_from_attitude(0.15 * math.sin(2.0 * t), 0.1 * math.sin(3.0 * t + 0.5))


def _plant_derivative(x: np.ndarray, u1, u2_cmd, lag_s: float) -> np.ndarray:  # noqa: ANN001
    """Reduced model (5) whose roll/pitch follow the commanded eq. (4) angles through a first-order lag."""
    roll_c, pitch_c = attitude_from_inputs(*u2_cmd)
    ax, ay = horizontal_accel(u1[0], x[1], inputs_from_attitude(x[8], x[9]), G)
    return np.array([x[2], x[3], u1[0], u1[1], x[6], x[7], ax, ay, (roll_c - x[8]) / lag_s, (pitch_c - x[9]) / lag_s])


def prediction_error(model_lag_s: float, plant_lag_s: float = 0.15, tau: float = 0.1, duration: float = 8.0,
                     dt: float = 1e-3, substeps: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """Run eq. (7) (with the lag model T = model_lag_s) against the lagged plant; (t, e_p(t - tau)) rows.

    The plant is integrated by RK4 (``substeps`` per tick), its input delayed by tau; the
    predictor starts 0.3 m and 0.2 m/s off.
    """
    x = np.zeros(10)
    pred = StatePredictor(tau, (paper_predictor_gain(tau),) * 8, G, attitude_lag_s=model_lag_s)
    start = list(x[:8])
    start[4] += 0.3
    start[7] -= 0.2
    pred.reset(0.0, start)
    sent = []
    lag_ticks = round(tau / dt)
    last = ((0.0, 0.0), (0.0, 0.0))
    times, errors = [], []
    h = dt / substeps
    for i in range(int(round(duration / dt))):
        t = i * dt
        if i > 0:
            pred.step(dt, *last)
        pred.measure(t, list(x[:8]))
        times.append(t)
        errors.append(list(pred.injection))  # e_p(t - tau) = s(t) - a_p(t - tau)
        last = _commands(t)
        sent.append(last)
        u1, u2 = sent[i - lag_ticks] if i >= lag_ticks else ((0.0, 0.0), (0.0, 0.0))
        for _ in range(substeps):
            k1 = _plant_derivative(x, u1, u2, plant_lag_s)
            k2 = _plant_derivative(x + 0.5 * h * k1, u1, u2, plant_lag_s)
            k3 = _plant_derivative(x + 0.5 * h * k2, u1, u2, plant_lag_s)
            k4 = _plant_derivative(x + h * k3, u1, u2, plant_lag_s)
            x = x + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
    return np.array(times), np.array(errors)


@pytest.mark.sim
def test_lag_aware_predictor_converges_and_the_paper_predictor_does_not() -> None:
    t, aware = prediction_error(model_lag_s=0.15)
    _, paper = prediction_error(model_lag_s=0.0)
    late = t > 6.0
    early = (t > 0.2) & (t < 0.6)
    pos = [4, 5]  # x, y
    assert np.max(np.abs(aware[early][:, pos])) > 0.05  # the initial 0.3 m error ...
    aware_late = np.max(np.abs(aware[late][:, pos]))
    paper_late = np.max(np.abs(paper[late][:, pos]))
    assert aware_late < 3e-4  # ... converges (the residual is the predictor's zero-order hold, O(dt))
    assert paper_late > 0.01  # the paper's theta = theta_d leaves a persistent ~3 cm prediction error
    assert paper_late > 50 * aware_late
    vel = [6, 7]
    assert np.max(np.abs(aware[late][:, vel])) < 1e-3 < np.max(np.abs(paper[late][:, vel]))
    # z and psi do not see the lag: both converge
    for e in (aware, paper):
        assert np.max(np.abs(e[late][:, :4])) < 1e-9


@pytest.mark.sim
def test_lag_aware_prediction_error_shrinks_with_the_tick() -> None:
    _, coarse = prediction_error(model_lag_s=0.15, duration=4.0, dt=2e-3, substeps=4)
    _, fine = prediction_error(model_lag_s=0.15, duration=4.0, dt=1e-3, substeps=4)
    e_coarse = np.max(np.abs(coarse[-500:, 4:6]))
    e_fine = np.max(np.abs(fine[-1000:, 4:6]))
    assert e_fine == pytest.approx(e_coarse / 2, rel=0.3)  # first order in dt: converges to 0


# ------------------------------------------------------------------ identification
def _flight(tc: float, duration: float = 15.0, **ctrl) -> object:  # noqa: ANN003
    cfg = SimulationConfig(controller=ControllerConfig(**ctrl), duration_s=duration, attitude_tc_s=tc,
                           control_rate_hz=100.0)
    return simulate(cfg)


def _identify(result, window: tuple[float, float]):  # noqa: ANN001, ANN202
    col = {n: i for i, n in enumerate(COLUMNS)}
    s = result.series
    m = (s[:, 0] >= window[0]) & (s[:, 0] <= window[1])
    return identify_attitude_lag(s[m, 0], s[m][:, [col["roll_cmd"], col["pitch_cmd"]]],
                                 s[m][:, [col["roll"], col["pitch"]]], result.config.plant_delay_s)


@pytest.mark.parametrize("response", ["ardupilot", "px4"])
@pytest.mark.parametrize("lag_aware", [False, True])
@pytest.mark.sim
def test_identify_attitude_lag_recovers_the_time_constant(response: str, lag_aware: bool) -> None:
    tc = ATTITUDE_RESPONSES[response]
    result = _flight(tc, attitude_lag_s=tc if lag_aware else 0.0)
    est = _identify(result, (5.0, 15.0))
    assert est is not None
    assert est.time_constant_s == pytest.approx(tc, abs=0.02)
    assert est.gain == pytest.approx(1.0, abs=0.05)
    assert est.delay_s == pytest.approx(0.1, abs=1e-9)
    assert est.samples > 1000


@pytest.mark.unit
def test_identify_attitude_lag_refuses_unexcited_data() -> None:
    result = _flight(0.15, duration=4.5)  # take-off only: level commands
    assert _identify(result, (0.0, 4.5)) is None
    t = np.arange(300) * 0.01
    zeros = np.zeros((300, 2))
    assert identify_attitude_lag(t, zeros, zeros, 0.1) is None
    assert identify_attitude_lag(t[:20], zeros[:20], zeros[:20], 0.1) is None  # too short
    rng = np.random.default_rng(1)
    unrelated = identify_attitude_lag(t, rng.normal(0, 0.1, (300, 2)), rng.normal(0, 0.1, (300, 2)), 0.1)
    assert unrelated is None or unrelated.gain < 0.5  # no lag to be found in uncorrelated data
