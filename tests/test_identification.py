"""Identification from flight logs and the emulator calibrated on them (docs/identification.md).

The data are recordings of real autopilots (tests/data/README.md): ArduCopter's own flight code in
its SITL, and PX4's.  Nothing here compares against numbers of our own output:

* the fitted ArduPilot model (:mod:`sitl_vehicle.response`, its constants) against the recorded
  ATTITUDE, and against a first-order fit made here on the same data;
* the replay: the recorded SET_ATTITUDE_TARGET sequence fed, with explicit time, through the
  emulator's attitude response, its eq. (2)-(3) onboard loop and its eq. (1) plant; the emulated
  attitude against the recorded ATTITUDE, block by block (ArduCopter with ``ardupilot``, PX4 with
  ``px4``, each against the former first-order preset too);
* ``gcs identify`` on the recording, ``gcs simulate --engine fast`` refusing the model it lacks.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from gcs.control.identification import (
    FIRST_ORDER,
    ResponseModel,
    attitude_blocks,
    block_residuals,
    fit_model,
    telemetry_age,
)
from gcs.report.tlog import quaternion_to_euler, read_compact
from sitl_vehicle.dynamics import body_rates_to_euler_rates, initial_state, plant_step, rigid_body
from sitl_vehicle.onboard import (
    AttitudeReference,
    AttitudeTarget,
    FirstOrderShaping,
    attitude_gains,
    attitude_law,
    onboard_body,
)
from sitl_vehicle.params import OnboardGains, VehicleParams
from sitl_vehicle.response import (
    ARDUPILOT_RESPONSE,
    ATTITUDE_RESPONSE_MODELS,
    ResponseParams,
    SqrtShaping,
    make_shaping,
    simulate_axis,
    sqrt_controller,
)

pytestmark = pytest.mark.sim

DATA = Path(__file__).parent / "data"
ARDUPILOT = DATA / "ardupilot_identification.npz"
PX4 = DATA / "px4_identification.npz"
#: The replay's limit: RMS(emulated - recorded) / RMS(excitation) on every block.
REPLAY_LIMIT = 0.15


def _ardupilot_model() -> ResponseModel:
    return ResponseModel("ardupilot", (), (), lambda p, tc, c, f, to, d: simulate_axis(
        ResponseParams(*p), tc, c, f, to, d))


@pytest.fixture(scope="module")
def ardupilot():
    log, schedule = read_compact(ARDUPILOT)
    return log, schedule, attitude_blocks(schedule, log.setpoints, log.attitude)


# ------------------------------------------------------------------ pieces
@pytest.mark.unit
def test_sqrt_controller_is_continuous_and_linear_near_zero() -> None:
    p, a = 1.0 / 0.15, 19.0
    ld = a / p**2
    for e in (0.5 * ld, -0.5 * ld):
        assert sqrt_controller(e, p, a, 0.0) == pytest.approx(e * p)
    # the two branches meet at the linear distance (value and slope)
    assert sqrt_controller(ld * (1 + 1e-9), p, a, 0.0) == pytest.approx(ld * p, rel=1e-6)
    big = 0.5
    assert sqrt_controller(big, p, a, 0.0) == pytest.approx(math.sqrt(2 * a * (big - ld / 2)))
    assert sqrt_controller(-big, p, a, 0.0) == -sqrt_controller(big, p, a, 0.0)
    # one step never overshoots the error
    assert sqrt_controller(1e-4, p, a, 0.01) <= 1e-4 / 0.01
    assert sqrt_controller(0.3, p, 0.0, 0.0) == pytest.approx(0.3 * p)


@pytest.mark.unit
def test_model_without_limits_is_the_first_order_lag() -> None:
    """A = 0, T_r = 0: ArduPilot's shaping is the first-order lag of ATC_INPUT_TC (Euler-stepped)."""
    tc, dt = 0.15, 1e-4
    t = np.arange(0.0, 1.0, 0.01)
    y = simulate_axis(ResponseParams(tc), np.array([0.0, 1e-6]), np.array([0.0, 0.1]), np.zeros(2), t, 0.0, dt=dt)
    assert np.max(np.abs(y - 0.1 * (1 - np.exp(-t / tc)))) < 2e-4
    assert isinstance(make_shaping(ResponseParams(tc)), FirstOrderShaping)
    assert isinstance(make_shaping(ARDUPILOT_RESPONSE), SqrtShaping)
    assert ATTITUDE_RESPONSE_MODELS["paper"].input_tc_s == 0.0


@pytest.mark.unit
def test_sqrt_shaping_step_is_acceleration_limited() -> None:
    """A 10 deg step: the shaped target's rate grows no faster than A, and it settles on the step."""
    params = ResponseParams(0.15, 19.0, 4.5, 0.0)
    shaping = SqrtShaping(params)
    ref = AttitudeReference()
    ref.receive(0.0, AttitudeTarget(math.radians(10.0), 0.0, 0.0, None, 0.0))
    dt, rates = 1e-3, []
    for _ in range(1500):
        out = shaping.apply(dt, ref)
        rates.append(out.rates[0])
    assert np.max(np.abs(np.diff(rates))) <= 19.0 * dt + 1e-9
    assert out.angles[0] == pytest.approx(math.radians(10.0), abs=1e-3)
    assert out.angles[1] == 0.0 and out.angles[2] == 0.0


@pytest.mark.unit
def test_sqrt_shaping_latency_and_in_place_setpoints() -> None:
    """The model sees a setpoint latency_s late; angles rewritten in place (the SITL's hold) count as new."""
    shaping = SqrtShaping(ResponseParams(0.15, 19.0, 0.0, 0.0, 0.025))
    assert not ATTITUDE_RESPONSE_MODELS["px4"].rate_feedforward
    assert ATTITUDE_RESPONSE_MODELS["ardupilot"].rate_feedforward
    ref = AttitudeReference()
    ref.receive(0.0, AttitudeTarget(0.0, 0.0, 0.0, None, 0.0))
    dt = 1e-3
    for _ in range(10):
        shaping.apply(dt, ref)
    ref.angles = (0.1, 0.0, 0.0)  # no receive(): in place
    moved = []
    for _ in range(60):
        moved.append(shaping.apply(dt, ref).angles[0] != 0.0)
    assert moved.index(True) == 25  # 25 steps of 1 ms in the line, then the first step toward 0.1


@pytest.mark.unit
@pytest.mark.parametrize("flavour_name, response", [("ardupilot", "ardupilot"), ("ardupilot", "ardupilot-first-order"),
                                                    ("px4", "px4"), ("px4", "px4-first-order"), ("px4", "paper")])
def test_sitl_parameters_carry_the_preset(flavour_name: str, response: str) -> None:
    """``sitl_vehicle --attitude-response NAME`` sets parameters from which the SITL builds that very model."""
    from sitl_vehicle.flavour import FLAVOURS
    from sitl_vehicle.paramtable import ParamTable
    from sitl_vehicle.response import roll_pitch_shaping

    flavour = FLAVOURS[flavour_name]
    model = ATTITUDE_RESPONSE_MODELS[response]
    table = ParamTable(flavour.param_specs, flavour.hover_param)
    for name, value in flavour.response_params(model):
        table.set(name, value)
    cfg = flavour.settings(table)
    stage = roll_pitch_shaping(cfg.attitude_tc_s, cfg.attitude_accel_max_rad_s2, cfg.attitude_angle_p,
                               cfg.attitude_rate_tc_s, cfg.attitude_latency_s, cfg.attitude_rate_ff)
    if model.first_order or model.input_tc_s <= 0.0:
        assert isinstance(stage, FirstOrderShaping)
        assert stage.time_constant_s == pytest.approx(model.input_tc_s, rel=1e-6)
    else:
        assert isinstance(stage, SqrtShaping)
        got = stage.params
        assert got.input_tc_s == pytest.approx(model.input_tc_s, rel=1e-6)
        assert got.accel_max_rad_s2 == pytest.approx(model.accel_max_rad_s2, rel=1e-5)
        assert got.latency_s == pytest.approx(model.latency_s, rel=1e-6)
        assert got.rate_tc_s == model.rate_tc_s and got.rate_feedforward == model.rate_feedforward
    if flavour_name == "px4" and response == "px4":
        with pytest.raises(ValueError):
            FLAVOURS["ardupilot"].response_params(model)  # ArduCopter always uses the rates


@pytest.mark.unit
def test_quaternion_to_euler_round_trip() -> None:
    r, p, y = 0.2, -0.3, 2.5
    cr, sr, cp, sp, cy, sy = (math.cos(r / 2), math.sin(r / 2), math.cos(p / 2), math.sin(p / 2), math.cos(y / 2),
                              math.sin(y / 2))
    q = (cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy, cr * sp * cy + sr * cp * sy,
         cr * cp * sy - sr * sp * cy)
    assert quaternion_to_euler(*q) == pytest.approx((r, p, y))


@pytest.mark.unit
def test_telemetry_age_is_measured_from_the_freshest_sample() -> None:
    rng = np.random.default_rng(1)
    vehicle = np.arange(0.0, 60.0, 0.01)
    age = rng.exponential(0.005, vehicle.size)
    recv = 1000.0 + vehicle * (1 + 2e-5) + 0.003 + age  # offset, drift, 3 ms floor, random age
    est = telemetry_age(recv, vehicle)
    assert est.drift == pytest.approx(2e-5, abs=1e-5)
    assert est.median_s == pytest.approx(np.median(age), abs=1e-3)


# ------------------------------------------------------------------ the fitted model on the recording
def test_ardupilot_model_halves_the_first_order_residual(ardupilot) -> None:
    """The named constants, against the recorded ArduCopter ATTITUDE: under half a fresh first-order fit."""
    _, _, blocks = ardupilot
    assert len(blocks) == 8
    ours = block_residuals(_ardupilot_model(), tuple(ARDUPILOT_RESPONSE), 0.0, blocks)  # latency in the model
    n = {b.label: len(b.meas) for b in blocks}
    overall = math.sqrt(sum(ours[k] ** 2 * n[k] for k in ours) / sum(n.values()))
    first = fit_model(FIRST_ORDER, blocks, max_evals=150)
    print(f"\nardupilot model {overall:.1%} vs first-order {first.residual:.1%} (all blocks)")
    for k in ours:
        print(f"  {k:28s} {ours[k]:6.1%} {first.per_block[k]:6.1%}")
    assert overall <= 0.5 * first.residual
    assert all(ours[k] <= 0.5 * first.per_block[k] for k in ours)
    assert overall < 0.07


# ------------------------------------------------------------------ the replay through the emulator
def replay(log, t0: float, t1: float, out_t: np.ndarray, response: ResponseParams, delay_s: float,
           lead_in_s: float = 1.0, dt: float = 1e-3) -> tuple[np.ndarray, np.ndarray]:
    """Feed the recorded setpoints of [t0 - lead_in, t1) into the emulated vehicle; its attitude at ``out_t``.

    The vehicle starts at rest, hovering 1.5 m up, at the recorded attitude; each setpoint arrives
    ``delay_s`` after its recorded send time (the recording's fitted round trip).  Thrust is the
    hover (nu_z = 0: altitude does not enter the attitude loop).  Rates are used when the
    setpoint's type_mask says so (body rates turned into Euler rates).

    Returns
    -------
    (roll, pitch) at the times ``out_t`` (increasing, within [t0, t1)) [rad].
    """
    sp, att = log.setpoints, log.attitude
    i0 = int(np.searchsorted(sp["t"], t0 - lead_in_s))
    i1 = int(np.searchsorted(sp["t"], t1))
    params, gains = VehicleParams(), OnboardGains()
    body, believed, law_gains = rigid_body(params), onboard_body(params), attitude_gains(gains)
    a0 = int(np.searchsorted(att["t"], t0 - lead_in_s))
    state = list(initial_state(0.0, 0.0, -1.5, float(att["yaw"][a0])))
    state[6], state[7] = float(att["roll"][a0]), float(att["pitch"][a0])
    reference = AttitudeReference(gap_s=gains.derivative_gap_s)
    shaping = make_shaping(response)
    shaping.reset(state[6], state[7])
    out = np.empty((len(out_t), 2))
    t, k, j = float(sp["t"][i0]) + delay_s, i0, 0
    while j < len(out_t):
        while k < i1 and sp["t"][k] + delay_s <= t:
            rates = None
            roll, pitch, yaw = float(sp["roll"][k]), float(sp["pitch"][k]), float(sp["yaw"][k])
            if int(sp["type_mask"][k]) & 3 == 0:
                rates = body_rates_to_euler_rates(roll, pitch, (float(sp["roll_rate"][k]), float(sp["pitch_rate"][k]),
                                                                float(sp["yaw_rate"][k])))
            reference.receive(float(sp["t"][k]) + delay_s, AttitudeTarget(roll, pitch, yaw, rates, 0.0),
                              sent_s=float(sp["t"][k]))
            k += 1
        ref = shaping.apply(dt, reference)
        f, tq0, tq1, tq2 = attitude_law(state, ref.angles, ref.rates, ref.accels, 0.0, 0.0, False, believed, law_gains)
        prev = state
        state, *_ = plant_step(state, f, tq0, tq1, tq2, body, dt)
        t += dt
        while j < len(out_t) and out_t[j] <= t:
            w = (out_t[j] - (t - dt)) / dt
            out[j] = ((1 - w) * prev[6] + w * state[6], (1 - w) * prev[7] + w * state[7])
            j += 1
    return out[:, 0], out[:, 1]


def replay_table(log, schedule, response: ResponseParams, delay_s: float) -> dict:
    """Block label -> RMS(emulated - recorded) / RMS(excitation) on the block's axis."""
    blocks = attitude_blocks(schedule, log.setpoints, log.attitude)
    starts = dict(schedule)
    ends = {a: schedule[i + 1][1] for i, (a, _) in enumerate(schedule[:-1])}
    table = {}
    for b in blocks:  # sampled where the block's measurements were taken (their vehicle stamps)
        roll, pitch = replay(log, starts[b.label], ends[b.label], b.t_meas, response, delay_s)
        emulated = roll if b.axis == "roll" else pitch
        table[b.label] = float(np.sqrt(np.mean((emulated - b.meas) ** 2)) / b.excitation_rms)
    return table


def test_replay_of_the_recorded_ardupilot_flight(ardupilot) -> None:
    """``--attitude-response ardupilot``: the emulator's attitude within 15 % of ArduCopter's on every block."""
    log, schedule, _ = ardupilot
    table = replay_table(log, schedule, ATTITUDE_RESPONSE_MODELS["ardupilot"], 0.0)
    old = replay_table(log, schedule, ATTITUDE_RESPONSE_MODELS["ardupilot-first-order"], 0.0)  # the former preset
    print("\nreplay of the ArduCopter identification flight, RMS(emulated - recorded) / RMS(excitation):")
    for k in table:
        print(f"  {k:28s} ardupilot {table[k]:6.1%}   first-order 0.15 s {old[k]:6.1%}")
    assert all(v <= REPLAY_LIMIT for v in table.values()), table
    assert all(table[k] < old[k] for k in table)


def test_replay_of_the_recorded_px4_flight() -> None:
    """``--attitude-response px4`` (fitted on PX4's recording): within 15 % of PX4's attitude on every block."""
    log, schedule = read_compact(PX4)
    table = replay_table(log, schedule, ATTITUDE_RESPONSE_MODELS["px4"], 0.0)
    old = replay_table(log, schedule, ATTITUDE_RESPONSE_MODELS["px4-first-order"], 0.0)  # the former preset
    print("\nreplay of the PX4 identification flight, RMS(emulated - recorded) / RMS(excitation):")
    for k in table:
        print(f"  {k:28s} px4 {table[k]:6.1%}   first-order 1/6.5 s {old[k]:6.1%}")
    assert len(table) == 8
    assert all(v <= REPLAY_LIMIT for v in table.values()), table
    assert all(table[k] < old[k] for k in table)


# ------------------------------------------------------------------ the commands
def test_gcs_identify_on_the_recording(tmp_path: Path, capsys) -> None:
    from gcs.cli import main

    toml = tmp_path / "fit.toml"
    assert main(["identify", str(ARDUPILOT), "--models", "first-order", "--max-evals", "80", "--out", str(tmp_path),
                 "--config-out", str(toml)]) == 0
    doc = json.loads((tmp_path / "identify.json").read_text())
    assert doc["best"] == "first-order" and len(doc["blocks"]) == 8
    assert 0.3 < doc["thrust"]["hover_thrust"] < 0.45  # ArduCopter learnt MOT_THST_HOVER 0.39 in this flight
    assert doc["telemetry_age"]["ATTITUDE"]["median_s"] < 0.05
    assert "attitude_lag =" in toml.read_text()
    assert "first-order" in capsys.readouterr().out


def test_fast_engine_refuses_the_ardupilot_model(tmp_path: Path, capsys) -> None:
    from gcs.cli import main

    code = main(["simulate", "--engine", "fast", "--attitude-response", "ardupilot", "--out", str(tmp_path),
                 "--duration", "1", "--quiet", "--no-figures"])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and "attitude_model" in err, err
