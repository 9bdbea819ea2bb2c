"""Fast in-process tests of the SITL vehicle's parts (explicit time, no sockets, no sleeping)."""

from __future__ import annotations

import math
import random

import pytest

from gcs.protocol.feed_forward import arducopter_flown_rates
from sitl_vehicle.autopilot import (
    FORCE_DISARM_MAGIC,
    LANDED_STATE_IN_AIR,
    LANDED_STATE_ON_GROUND,
    MAV_RESULT_ACCEPTED,
    MAV_RESULT_FAILED,
    SEV_CRITICAL,
    Autopilot,
    RateLimiter,
)
from sitl_vehicle.cli import UsageError, settings_from_args
from sitl_vehicle.flavour import ARDUPILOT, MAV_MODE_FLAG_GUIDED_ENABLED, MAV_MODE_FLAG_SAFETY_ARMED
from sitl_vehicle.onboard import AttitudeReference, AttitudeTarget
from sitl_vehicle.paramtable import ParamError, ParamTable
from sitl_vehicle.realtime import LatenessStats, StepClock
from sitl_vehicle.telemetry import StreamScheduler, default_intervals
from sitl_vehicle.wire import (
    GuidedSetpoint,
    SetpointRejected,
    climb_rate_from_thrust,
    decode_set_attitude_target,
    euler_to_quaternion,
    limit_lean,
    quaternion_to_euler,
)

pytestmark = pytest.mark.unit

DT = 1e-3


# ---------------------------------------------------------------------------- real-time scheduler
def test_step_clock_runs_missed_steps_back_to_back() -> None:
    c = StepClock(origin=100.0, dt=DT)
    assert c.steps_due(99.9995) == 0
    assert c.steps_due(100.0) == 1
    c.advance()
    # woke 4.5 ms after step 1 was due: steps 1..5 are due now
    assert c.steps_due(100.0055) == 5
    for _ in range(5):
        c.advance()
    assert c.steps_due(100.0055) == 0
    assert c.due_time() == pytest.approx(100.006)
    assert c.sim_time() == pytest.approx(0.006)
    assert c.resyncs == 0 and c.steps_run == 6


def test_step_clock_resynchronises_after_a_stall() -> None:
    c = StepClock(origin=0.0, dt=DT, resync_after_s=0.5)
    c.advance()
    assert c.steps_due(2.0) == 1  # 2 s stall: not replayed
    assert c.resyncs == 1 and c.skipped_steps == 1999
    assert c.due_time() == pytest.approx(2.0)
    c.advance()
    assert c.steps_due(2.0005) == 0
    assert c.sim_time() == pytest.approx(2.001)  # the vehicle clock follows the wall clock
    assert c.steps_run == 2


def test_step_clock_never_drifts_under_random_lateness() -> None:
    rng = random.Random(1)
    c = StepClock(origin=0.0, dt=DT)
    stats = LatenessStats()
    now = 0.0
    while now < 5.0:
        for _ in range(c.steps_due(now)):
            stats.record(now - c.due_time())
            c.advance()
        # sleep until the next step, waking 0-20 ms late now and then
        now = max(now, c.due_time()) + (rng.uniform(0.0, 0.02) if rng.random() < 0.02 else 1e-4)
    assert abs(c.steps_run - round(now / DT)) <= 21
    assert c.resyncs == 0
    assert stats.late > 0 and stats.max_s <= 0.021
    assert stats.percentile(0.5) <= 2e-4


def test_lateness_percentiles() -> None:
    s = LatenessStats()
    for _ in range(990):
        s.record(0.00005)
    for _ in range(10):
        s.record(0.010)
    assert s.count == 1000 and s.late == 10
    assert s.percentile(0.99) == pytest.approx(1e-4)
    assert s.percentile(0.995) == pytest.approx(0.0101, abs=1e-4)
    assert s.max_s == pytest.approx(0.010)
    s.record(-1.0)
    assert s.count == 1001


# ---------------------------------------------------------------------------- telemetry schedule
def test_stream_scheduler_rates_and_no_bursts() -> None:
    sched = StreamScheduler(default_intervals(100.0))
    counts: dict[str, int] = {}
    for k in range(1, 1001):
        for name in sched.due(k * DT):
            counts[name] = counts.get(name, 0) + 1
    assert counts["ATTITUDE"] == 100 and counts["LOCAL_POSITION_NED"] == 100
    assert counts["ATTITUDE_TARGET"] == 50 and counts["SYS_STATUS"] == 2
    assert counts["HEARTBEAT"] == 1
    # a loop that only manages every 25 ms sends each stream once per call, no catch-up burst
    sched = StreamScheduler(default_intervals(100.0))
    for k in range(1, 41):
        due = sched.due(k * 0.025)
        assert due.count("ATTITUDE") <= 1
    sched.set_interval("ATTITUDE", None, 1.0)
    assert "ATTITUDE" not in sched.due(5.0)
    sched.reset("ATTITUDE", 5.0)
    assert sched.interval("ATTITUDE") == pytest.approx(0.01)
    assert default_intervals(20.0)["ATTITUDE_TARGET"] == pytest.approx(0.05)
    assert default_intervals(0.0)["ATTITUDE"] is None


# ---------------------------------------------------------------------------- wire rules
def _decode(mask: int = 7, q: tuple[float, ...] = (1.0, 0.0, 0.0, 0.0),
            rates: tuple[float, ...] = (0.0, 0.0, 0.0), thrust: float = 0.5,
            options: int = 0) -> GuidedSetpoint:
    return decode_set_attitude_target(mask, q, rates, thrust, ARDUPILOT.thrust_is_thrust(options),
                                      250.0, 150.0)


@pytest.mark.parametrize("kwargs, kind", [
    ({"mask": 7 | 64}, "throttle_ignore"),
    ({"q": (0.99, 0.0, 0.0, 0.0)}, "bad_quaternion"),
    ({"q": (1.0, 0.0, 0.0, 0.04)}, "bad_quaternion"),
    ({"mask": 1}, "mixed_rates"),
    ({"mask": 6}, "mixed_rates"),
    ({"thrust": math.nan}, "non_finite"),
    ({"q": (math.nan, 0.0, 0.0, 0.0)}, "non_finite"),
    ({"mask": 0, "rates": (0.0, math.inf, 0.0)}, "non_finite"),
])
def test_set_attitude_target_rejections(kwargs: dict, kind: str) -> None:
    with pytest.raises(SetpointRejected) as info:
        _decode(**kwargs)
    assert info.value.kind == kind


def test_set_attitude_target_accepted_forms() -> None:
    q = euler_to_quaternion(0.1, -0.2, 2.5)
    sp = _decode(mask=0, q=q, rates=(0.1, 0.2, 0.3), thrust=0.7, options=8)
    assert sp.use_thrust and sp.thrust == pytest.approx(0.7)
    assert sp.attitude == pytest.approx((0.1, -0.2, 2.5))
    # with an attitude the rates are read turned by it (ArduCopter's input_quaternion: q omega q*)
    assert sp.body_rates == pytest.approx(arducopter_flown_rates(q, (0.1, 0.2, 0.3)))
    level = _decode(mask=0, q=euler_to_quaternion(0.0, 0.0, math.pi / 2), rates=(0.1, 0.0, 0.0))
    assert level.body_rates == pytest.approx((0.0, 0.1, 0.0), abs=1e-9)  # roll rate read as pitch rate
    assert _decode(thrust=1.7, options=8).thrust == 1.0
    assert _decode(thrust=-0.3, options=8).thrust == 0.0
    # attitude ignored: NaN quaternion is fine, rates carry the demand
    sp = _decode(mask=128, q=(math.nan,) * 4, rates=(0.0, 0.0, 0.5))
    assert sp.attitude is None and sp.body_rates == (0.0, 0.0, 0.5)
    # NaN rates that are ignored do not matter; |q|^2 within 1e-3 passes
    sp = _decode(rates=(math.nan,) * 3, q=(1.0004, 0.0, 0.0, 0.0))
    assert sp.body_rates is None and not sp.use_thrust and sp.climb_rate == 0.0


def test_climb_rate_mapping_and_helpers() -> None:
    assert climb_rate_from_thrust(0.5, 250, 150) == 0.0
    assert climb_rate_from_thrust(0.75, 250, 150) == pytest.approx(1.25)
    assert climb_rate_from_thrust(1.0, 250, 150) == pytest.approx(2.5)
    assert climb_rate_from_thrust(0.0, 250, 150) == pytest.approx(-1.5)
    assert climb_rate_from_thrust(2.0, 250, 150) == pytest.approx(2.5)
    for angles in ((0.3, -0.4, 3.0), (-1.2, 0.7, -2.0), (0.0, 0.0, 0.0)):
        assert quaternion_to_euler(*euler_to_quaternion(*angles)) == pytest.approx(angles)
    r, p, limited = limit_lean(math.radians(40), math.radians(30), math.radians(30))
    assert limited and math.hypot(r, p) == pytest.approx(math.radians(30))
    assert r / p == pytest.approx(4 / 3)
    assert limit_lean(0.1, 0.1, 1.0) == (0.1, 0.1, False)


# ---------------------------------------------------------------------------- parameters
def test_param_table_validation_and_hover() -> None:
    t = ParamTable()
    assert t.get("MOT_THST_HOVER") == pytest.approx(0.5)
    t.set("SIM_MASS", 1.2)
    assert t.get("MOT_THST_HOVER") == pytest.approx(0.6)  # follows the nominal airframe
    assert t.vehicle_params().mass_kg == pytest.approx(1.2)
    t.set("SIM_MASS_ERR", 0.1)
    assert t.plant_params().mass_kg == pytest.approx(1.32)
    assert t.set("GUID_OPTIONS", 8.4) == 8
    for name, value in (("NOPE", 1.0), ("GUID_TIMEOUT", math.nan), ("GUID_TIMEOUT", math.inf),
                        ("SIM_MASS", 0.0), ("ANGLE_MAX", 99999)):
        with pytest.raises(ParamError):
            t.set(name, value)
    assert t.get("SIM_MASS") == pytest.approx(1.2)
    t.set("MOT_THST_HOVER", 0.39)  # explicit: no longer follows the airframe
    t.set("SIM_MASS", 1.0)
    assert t.get("MOT_THST_HOVER") == pytest.approx(0.39)
    assert t.onboard_gains().kp_roll == 900.0


# ---------------------------------------------------------------------------- autopilot (explicit time)
def _run(ap: Autopilot, t: float, seconds: float) -> float:
    for _ in range(int(round(seconds / DT))):
        ap.step(t)
        t += DT
    return t


def _guided_armed(**params: float) -> tuple[Autopilot, float]:
    table = ParamTable()
    for k, v in params.items():
        table.set(k, v)
    ap = Autopilot(ARDUPILOT, table)
    assert ap.set_mode(0.0, 20) == MAV_RESULT_ACCEPTED
    assert ap.arm(0.0) == MAV_RESULT_ACCEPTED
    return ap, 0.0


def _thrust(value: float, attitude: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> GuidedSetpoint:
    return GuidedSetpoint(attitude, None, True, thrust=value)


def test_autopilot_modes_arming_and_heartbeat_flags() -> None:
    ap = Autopilot(ARDUPILOT, ParamTable())
    assert ap.mode == 0 and not ap.armed and ap.landed
    assert ap.set_mode(0.0, 3) == MAV_RESULT_FAILED
    assert ap.set_mode(0.0, 4) == MAV_RESULT_ACCEPTED
    assert ARDUPILOT.base_mode(ap.mode, ap.armed) & MAV_MODE_FLAG_GUIDED_ENABLED
    assert ap.arm(0.0) == MAV_RESULT_ACCEPTED and ap.arm(0.1) == MAV_RESULT_ACCEPTED
    assert ap.counters["arm"] == 1
    assert ARDUPILOT.base_mode(ap.mode, ap.armed) & MAV_MODE_FLAG_SAFETY_ARMED
    assert ap.disarm(0.2) == MAV_RESULT_ACCEPTED and ap.disarm(0.3) == MAV_RESULT_ACCEPTED
    assert ap.set_mode(0.4, 9) == MAV_RESULT_ACCEPTED
    assert ap.arm(0.5) == MAV_RESULT_FAILED  # LAND is not armable


def test_autopilot_idle_until_positive_thrust_then_climbs() -> None:
    ap, t = _guided_armed(GUID_OPTIONS=8)
    t = _run(ap, t, 0.2)
    assert ap.thrust_n == 0.0 and ap.state[2] == 0.0  # idle before the first setpoint
    assert ap.handle_setpoint(t, _thrust(0.5))
    t = _run(ap, t, 0.5)
    assert ap.state[2] == 0.0  # hover thrust on the ground: no lift-off
    assert ap.handle_setpoint(t, _thrust(0.6))
    t = _run(ap, t, 1.0)
    assert ap.state[2] == pytest.approx(-0.5 * 0.2 * 9.81, abs=0.02)  # 0.2 g for 1 s
    vz = ap.state[5]
    ap.handle_setpoint(t, _thrust(0.5))
    t = _run(ap, t, 0.5)
    assert ap.state[5] == pytest.approx(vz, abs=1e-3)  # no vertical acceleration at hover
    assert ap.throttle_in == pytest.approx(0.5)


def test_autopilot_arducopter_motor_start_holds_the_thrust_then_clears_land_complete() -> None:
    """SIM_ARM_DELAY (ArduCopter's ARMING_DELAY_SEC) and MOT_SPOOL_TIME: no thrust for the delay after
    arming, then the take-off's spool-up; the land detector reports ON_GROUND until the spool-up ends
    and then IN_AIR while the vehicle still stands (land_complete cleared), as ArduCopter's does."""
    ap, t = _guided_armed(GUID_OPTIONS=8, SIM_ARM_DELAY=2.0, MOT_SPOOL_TIME=0.5)
    assert ap.handle_setpoint(t, _thrust(0.6))
    while t < 2.49:
        t = _run(ap, t, 0.01)
        ap.handle_setpoint(t, _thrust(0.6))
        assert ap.state[2] == 0.0 and ap.thrust_n == 0.0, t  # 0.2 g asked for, nothing given
        assert ap.landed_state == LANDED_STATE_ON_GROUND
    t = _run(ap, t, 0.02)
    assert ap.landed_state == LANDED_STATE_IN_AIR and ap.thrust_n > 0.0
    ap.handle_setpoint(t, _thrust(0.6))
    t = _run(ap, t, 1.0)
    # 0.2 g from the spool-up's end on: 2 s of delay and 0.5 s of spool-up after arming at 0
    assert ap.state[2] == pytest.approx(-0.5 * 0.2 * 9.81 * (t - 2.5) ** 2, abs=0.01)
    # not emulated by default (SIM_ARM_DELAY 0): thrust from the first setpoint
    ap, t = _guided_armed(GUID_OPTIONS=8)
    ap.handle_setpoint(t, _thrust(0.6))
    t = _run(ap, t, 0.1)
    assert ap.thrust_n > 0.0 and ap.state[2] < 0.0


def test_autopilot_disarm_refused_in_flight_and_timeout_levels() -> None:
    ap, t = _guided_armed(GUID_OPTIONS=8, GUID_TIMEOUT=1.0)
    ap.handle_setpoint(t, _thrust(0.6, (0.1, 0.0, 0.0)))
    t = _run(ap, t, 0.8)
    assert not ap.landed and ap.state[6] == pytest.approx(0.1, abs=0.01)
    assert ap.disarm(t) == MAV_RESULT_FAILED and ap.armed
    t = _run(ap, t, 0.25)  # past GUID_TIMEOUT since the setpoint
    assert ap.timed_out and ap.counters["setpoint_timeout"] == 1
    assert any("timeout" in text for _, text in ap.outbox)
    assert ap.demand is not None and not ap.demand.use_thrust and ap.demand.climb_rate == 0.0
    t = _run(ap, t, 3.0)
    assert abs(ap.state[6]) < 1e-3 and abs(ap.state[5]) < 0.05  # level, holding height
    assert ap.mode == 20 and ap.armed
    assert ap.disarm(t, force=True) == MAV_RESULT_ACCEPTED
    ap2, t2 = _guided_armed()
    ap2.handle_setpoint(t2, GuidedSetpoint((0.0, 0.0, 0.0), None, False, climb_rate=1.0))
    t2 = _run(ap2, t2, 0.5)
    assert ap2.disarm(t2, force=FORCE_DISARM_MAGIC == 21196.0) == MAV_RESULT_ACCEPTED


def test_autopilot_rejected_setpoints_are_counted_and_stop() -> None:
    ap = Autopilot(ARDUPILOT, ParamTable())
    assert not ap.handle_setpoint(0.0, _thrust(0.9))
    assert ap.counters["setpoint_not_guided"] == 1
    ap.set_mode(0.0, 20)
    assert not ap.handle_setpoint(0.0, _thrust(0.9))
    assert ap.counters["setpoint_not_armed"] == 1
    ap.arm(0.0)
    ap.handle_setpoint(0.0, GuidedSetpoint((0.2, 0.0, 0.0), None, False, climb_rate=1.0))
    ap.outbox.clear()
    for i in range(3):
        ap.handle_setpoint(0.1 + i * 0.1, SetpointRejected("bad_quaternion", "q"))
    assert ap.counters["setpoint_bad_quaternion"] == 3
    assert len(ap.outbox) == 1  # STATUSTEXT at most once a second per kind
    assert ap.demand is not None and not ap.demand.external and ap.demand.roll == 0.0
    limiter = RateLimiter(1.0)
    assert limiter.allow("a", 0.0) and not limiter.allow("a", 0.5) and limiter.allow("a", 1.0)


def test_autopilot_lean_limit_and_tilt_crash() -> None:
    ap, t = _guided_armed(GUID_OPTIONS=8)
    ap.handle_setpoint(t, _thrust(0.6, (math.radians(60), 0.0, 0.0)))
    assert ap.demand is not None and ap.demand.roll == pytest.approx(math.radians(30))
    assert ap.counters["lean_limited"] == 1
    ap.set_param("ANGLE_MAX", 12000)
    ap.handle_setpoint(t, _thrust(0.6, (math.radians(100), 0.0, 0.0)))
    t = _run(ap, t, 0.5)
    assert ap.crashed and not ap.armed and ap.counters["crash"] == 1
    assert (SEV_CRITICAL, "Crash: tilt past 80 deg") in ap.outbox
    assert ARDUPILOT.system_status(ap.armed, ap.crashed) == 5
    t = _run(ap, t, 2.0)
    assert ap.landed and ap.state[2] == 0.0  # fell and lies on the ground
    assert ap.arm(t) == MAV_RESULT_ACCEPTED and not ap.crashed


def test_autopilot_impact_crash_and_nonfinite_reset() -> None:
    ap, t = _guided_armed(GUID_OPTIONS=8)
    ap.handle_setpoint(t, _thrust(0.7))
    t = _run(ap, t, 1.0)
    ap.handle_setpoint(t, _thrust(0.0))
    t = _run(ap, t, 2.0)
    assert ap.crashed and "impact" in " ".join(text for _, text in ap.outbox)
    ap.state = [math.nan] * 12
    ap.landed = False
    t = _run(ap, t, 0.01)
    assert ap.counters["nonfinite_state"] == 1
    assert all(math.isfinite(v) for v in ap.state) and ap.state[2] == 0.0


def test_autopilot_climb_rate_loop_and_land() -> None:
    ap, t = _guided_armed(WPNAV_ACCEL_Z=250)
    ap.handle_setpoint(t, GuidedSetpoint((0.0, 0.0, 0.0), None, False, climb_rate=1.25))
    t = _run(ap, t, 2.0)
    assert ap.state[5] == pytest.approx(-1.25, abs=0.05)
    ap.handle_setpoint(t, GuidedSetpoint((0.0, 0.0, 0.0), None, False, climb_rate=0.0))
    t = _run(ap, t, 2.0)
    z = ap.state[2]
    t = _run(ap, t, 1.0)
    assert abs(ap.state[2] - z) < 0.01 and abs(ap.state[5]) < 0.01
    ap.set_mode(t, 9)
    t = _run(ap, t, 2.0)
    assert ap.state[5] == pytest.approx(0.5, abs=0.05)
    t = _run(ap, t, 6.0)
    assert ap.landed and not ap.armed and ap.counters["disarm"] == 1


def test_autopilot_auto_disarm_when_landed() -> None:
    ap, t = _guided_armed(DISARM_DELAY=2)
    t = _run(ap, t, 1.9)
    assert ap.armed
    t = _run(ap, t, 0.2)
    assert not ap.armed


def test_autopilot_rate_only_setpoint_integrates_rates() -> None:
    ap, t = _guided_armed(GUID_OPTIONS=8)
    ap.handle_setpoint(t, _thrust(0.55))
    t = _run(ap, t, 0.5)
    ap.handle_setpoint(t, GuidedSetpoint(None, (0.0, 0.0, 1.0), True, thrust=0.5))
    t = _run(ap, t, 1.0)
    assert ap.state[8] == pytest.approx(1.0, abs=0.1)  # yawed at about 1 rad/s


# ---------------------------------------------------------------------------- command line
def test_settings_precedence(tmp_path) -> None:  # noqa: ANN001 - pytest fixture
    cfg = tmp_path / "c.toml"
    cfg.write_text('sysid = 3\nstream_rate_hz = 50\nmass_error = 0.2\n'
                   '[vehicle]\nmass_kg = 1.5\nmax_torque_nm = [1, 1, 0.2]\n'
                   '[onboard]\nkp_roll = 400\n[params]\nGUID_OPTIONS = 8\n')
    s = settings_from_args(["--config", str(cfg), "--sysid", "4", "--mass", "2.0",
                            "--param", "GUID_OPTIONS=0"])
    assert s.sysid == 4 and s.stream_rate_hz == 50
    table = ParamTable()
    table.set_many(s.params)
    assert table.get("SIM_MASS") == 2.0 and table.get("SIM_MASS_ERR") == pytest.approx(0.2)
    assert table.get("SIM_TRQ_MAX_Z") == pytest.approx(0.2)
    assert table.get("SIM_ATT_KP_RLL") == 400 and table.get("GUID_OPTIONS") == 0
    cfg.write_text("bogus = 1\n")
    with pytest.raises(UsageError):
        settings_from_args(["--config", str(cfg)])
    with pytest.raises(UsageError):
        settings_from_args(["--max-torque", "1,2"])


def _bunched_stream(stamped: bool) -> tuple[list[float], list[float]]:
    """Feed rates r(t) = sin(2 pi t) sent every 10 ms through a FIFO link with +-20 ms jitter.

    Arrival times are quantised to the 1 ms physics step, as the vehicle sees
    them; a setpoint drawn a shorter delay than its predecessor leaves right
    behind it (FIFO), so arrivals bunch.  Returns the vehicle's accelerations
    and the true ones, dr/dt = 2 pi cos(2 pi t), at each accepted setpoint.
    """
    rng = random.Random(3)
    reference = AttitudeReference()
    released = -math.inf
    got, true = [], []
    for n in range(300):
        sent = 1.0 + 0.01 * n
        released = max(released + 1e-4, sent + 0.1 + rng.uniform(-0.02, 0.02))
        arrival = math.ceil(released * 1000.0) / 1000.0
        rate = math.sin(2.0 * math.pi * sent)
        reference.receive(arrival, AttitudeTarget(0.0, 0.0, 0.0, (rate, 0.0, 0.0), 0.0), sent if stamped else None)
        if n > 1:
            got.append(reference.accels[0])
            true.append(2.0 * math.pi * math.cos(2.0 * math.pi * sent))
    return got, true


def test_attitude_reference_differences_over_the_senders_stamps() -> None:
    """docs/paper-notes.md C3: theta_dd of eq. (3) from jittered, bunched arrivals.

    Over the senders' stamps the backward difference of a 1 Hz sine's rate
    stays within its truncation error of the true derivative (h/2 max|r''|
    = 2 pi^2 * 10 ms ≈ 0.197 rad/s^2 on a peak of 2 pi); over the arrival
    times alone the bunched setpoints give spikes many times the peak.
    """
    got, true = _bunched_stream(stamped=True)
    assert max(abs(g - t) for g, t in zip(got, true)) < 0.21
    by_arrival, _ = _bunched_stream(stamped=False)
    assert max(abs(a) for a in by_arrival) > 5 * 2.0 * math.pi


def test_attitude_reference_copy_and_unstamped_sender() -> None:
    """A duplicated setpoint (same stamp) keeps the derivatives; a sender that stamps 0 falls back to arrivals."""
    reference = AttitudeReference()
    for k, (t, pitch) in enumerate(((0.0, 0.0), (0.01, 0.001), (0.02, 0.003))):
        reference.receive(t, AttitudeTarget(0.0, pitch, 0.0, None, 0.0), 5.0 + 0.01 * k)
    rates, accels = reference.rates, reference.accels
    assert rates[1] == pytest.approx(0.2) and accels[1] == pytest.approx(10.0)
    reference.receive(0.021, AttitudeTarget(0.0, 0.003, 0.0, None, 0.0), 5.02)  # the link's duplicate, 1 ms later
    assert reference.rates == rates and reference.accels == accels
    plain = AttitudeReference()
    for t, pitch in ((0.0, 0.0), (0.01, 0.001), (0.02, 0.003)):
        plain.receive(t, AttitudeTarget(0.0, pitch, 0.0, None, 0.0))
    assert plain.rates[1] == pytest.approx(0.2) and plain.accels[1] == pytest.approx(10.0)
