"""The PX4 flavour's rules against PX4's own code (PX4 main, the files named in each test).

Each test drives :class:`~sitl_vehicle.autopilot.Autopilot` (the 1 kHz state machine the SITL runs) or the
SET_ATTITUDE_TARGET decoder and checks what PX4's code does in the same situation; the numbers are PX4's
parameter defaults (``commander_params.c``, ``land_detector_params_mc.c``, ``mc_pos_control`` params).
The wire-level counterpart (real frames through a real socket) is tests/test_interop_px4.py.
"""

from __future__ import annotations

import math

import pytest

from gcs.protocol.modes import px4_custom_mode
from sitl_vehicle.autopilot import Autopilot, GuidedSetpoint
from sitl_vehicle.flavour import PX4
from sitl_vehicle.wire import (
    ATTITUDE_IGNORE,
    BODY_PITCH_RATE_IGNORE,
    BODY_ROLL_RATE_IGNORE,
    BODY_YAW_RATE_IGNORE,
    THROTTLE_IGNORE,
    THRUST_BODY_SET,
    decode_set_attitude_target_px4,
)

pytestmark = pytest.mark.unit

DT = 1e-3
MAV_TYPE_GCS = 6
ACCEPTED, TEMPORARILY_REJECTED = 0, 1
M = PX4.modes
LEVEL_Q = (1.0, 0.0, 0.0, 0.0)
# MAV_MODE_FLAG
CUSTOM, MANUAL, STABILIZE, GUIDED, AUTO, ARMED = 1, 64, 16, 8, 4, 128
# MAV_STATE
STANDBY, ACTIVE, CRITICAL, FLIGHT_TERMINATION = 3, 4, 5, 7


def _sp(thrust: float) -> GuidedSetpoint:
    return GuidedSetpoint((0.0, 0.0, 0.0), None, True, thrust=thrust)


def _run(ap: Autopilot, t: float, seconds: float, thrust: float | None = None, gcs: bool = True) -> float:
    """Step ``seconds``; a level setpoint every 10 ms when ``thrust`` is given, a GCS HEARTBEAT every second."""
    for i in range(int(round(seconds / DT))):
        if gcs and i % 1000 == 0:
            ap.gcs_heartbeat(t, 255, MAV_TYPE_GCS)
        if thrust is not None and i % 10 == 0:
            ap.handle_setpoint(t, _sp(thrust))
        ap.step(t)
        t += DT
    return t


def _vehicle(**params: float) -> Autopilot:
    table = PX4.new_param_table()
    for name, value in params.items():
        table.set(name, value)
    return Autopilot(PX4, table)


def _airborne(**params: float) -> tuple[Autopilot, float]:
    """Armed in Hold, setpoints streamed, OFFBOARD, climbed to about 1 m: the ground station's sequence."""
    ap = _vehicle(**params)
    ap.gcs_heartbeat(0.0, 255, MAV_TYPE_GCS)  # with NAV_DLL_ACT set PX4 arms only with a ground station
    assert ap.arm(0.0) == ACCEPTED
    t = _run(ap, 0.0, 0.5, thrust=0.0)
    assert ap.set_mode(t, M["OFFBOARD"]) == ACCEPTED
    t = _run(ap, t, 0.6, thrust=0.6)
    t = _run(ap, t, 1.0, thrust=0.5)
    assert not ap.landed and ap.mode == M["OFFBOARD"] and ap.state[2] < -0.5
    return ap, t


def test_defaults_are_px4s():
    """``commander_params.c``, ``land_detector_params_mc.c``, ``mc_pos_control/*_params.c``."""
    table = PX4.new_param_table()
    expected = {"COM_OF_LOSS_T": 1.0, "COM_OBL_RC_ACT": 0, "NAV_DLL_ACT": 0, "COM_DL_LOSS_T": 10,
                "COM_FAIL_ACT_T": 5.0, "COM_DISARM_LAND": 2.0, "COM_DISARM_PRFLT": 10.0, "COM_SPOOLUP_TIME": 1.0,
                "LNDMC_TRIG_TIME": 1.0, "MPC_THR_HOVER": 0.5, "MPC_THR_MIN": 0.12, "MPC_MANTHR_MIN": 0.08,
                "MPC_LAND_SPEED": 0.7}
    for name, value in expected.items():
        assert table.get(name) == pytest.approx(value), name


def test_mode_changes_disarmed_always_allowed_armed_only_into_a_mode_that_can_run():
    """``UserModeIntention::change``: "Always allow mode change while disarmed"; armed, ``canRun``."""
    ap = _vehicle()
    # disarmed: OFFBOARD without any setpoint and POSCTL without a pilot are both taken (and shown)
    assert ap.set_mode(0.0, M["OFFBOARD"]) == ACCEPTED and ap.mode == M["OFFBOARD"]
    assert ap.arm(0.0) == TEMPORARILY_REJECTED  # but OFFBOARD cannot run: "No offboard signal"
    assert "Arming denied: Resolve system health failures first".startswith(ap.outbox[-1][1])  # 50 chars
    assert ap.set_mode(0.0, M["POSCTL"]) == ACCEPTED and ap.mode == M["POSCTL"]
    assert ap.arm(0.0) == TEMPORARILY_REJECTED  # "No manual control input"
    assert ap.arm(0.0, force=True) == TEMPORARILY_REJECTED  # an external command always runs the checks
    assert ap.set_mode(0.0, M["RTL"]) == ACCEPTED and ap.arm(0.0) == TEMPORARILY_REJECTED  # prevents arming
    assert ap.set_mode(0.0, M["LOITER"]) == ACCEPTED and ap.arm(0.0) == ACCEPTED
    # armed: modes that cannot run are refused, LAND is always allowed (the commander forces it)
    for name in ("POSCTL", "ALTCTL", "STABILIZED", "MANUAL", "ACRO", "OFFBOARD"):
        assert ap.set_mode(0.1, M[name]) == TEMPORARILY_REJECTED, name
        assert ap.mode == M["LOITER"]
    # printRejectMode, at most once a second
    assert [text for _, text in ap.outbox if text.startswith("Switching")] == [
        "Switching to Position is currently not available"]
    ap.handle_setpoint(0.2, _sp(0.0))
    assert ap.set_mode(0.2, M["OFFBOARD"]) == ACCEPTED  # one fresh setpoint is enough (offboardCheck.cpp)
    assert ap.set_mode(0.3, M["LAND"]) == ACCEPTED


def test_do_set_mode_numbers_as_the_commander_reads_them():
    """``Commander::handle_command`` DO_SET_MODE, ``px4_custom_mode.h``: uint8 main/sub; AUTO's sub mode list."""
    ap = _vehicle()
    assert PX4.mode_from_command((1, 6, 0, 0)) == M["OFFBOARD"] == 6 << 16
    assert PX4.mode_from_command((1, 4, 6, 0)) == M["LAND"] == (4 << 16) | (6 << 24)
    assert PX4.mode_from_command((1, 3, 1, 0)) == M["POSCTL"]  # POSCTL's sub modes are not flown here
    assert PX4.mode_from_command((0, 6, 0, 0)) is None  # without CUSTOM_MODE_ENABLED
    assert PX4.mode_from_command((1, 4, 0, 0)) == px4_custom_mode(4, 4)  # AUTO sub 0 = AUTO_MISSION
    # valid but not emulated (MISSION, TAKEOFF), and main modes with no branch (0, 8, 9, 10): ACK, nothing changes
    for main, sub in ((4, 0), (4, 2), (0, 0), (8, 0), (9, 0), (10, 0)):
        mode = PX4.mode_from_command((1, main, sub, 0))
        assert ap.set_mode(0.0, mode) == ACCEPTED and ap.mode == M["LOITER"], (main, sub)
    # AUTO sub modes outside the commander's switch: READY 1, the reserved 7, VTOL_TAKEOFF 10, 19
    for sub in (1, 7, 10, 19):
        assert ap.set_mode(0.0, px4_custom_mode(4, sub)) == TEMPORARILY_REJECTED, sub
        assert ap.outbox[-1][1] == "Unsupported auto mode"
    # the packed custom_mode in param2 is not PX4's encoding: (uint8_t)393216 = 0, no branch
    assert PX4.mode_from_command((1, 393216.0, 0, 0)) == 0 and PX4.ignores_mode(0)
    # SET_MODE is handled as DO_SET_MODE with the packed word split
    assert PX4.mode_from_set_mode(1, M["LAND"]) == M["LAND"] and PX4.mode_from_set_mode(1, 6 << 16) == M["OFFBOARD"]


def test_heartbeat_base_mode_and_system_status():
    """``streams/HEARTBEAT.hpp`` from the control flags of ``ModeUtil/control_mode.cpp``."""
    assert PX4.base_mode(M["OFFBOARD"], True) == CUSTOM | ARMED | STABILIZE  # attitude control, not auto
    assert PX4.base_mode(M["LOITER"], False) == CUSTOM | AUTO | STABILIZE | GUIDED
    assert PX4.base_mode(M["LAND"], True) == CUSTOM | ARMED | AUTO | STABILIZE | GUIDED
    assert PX4.base_mode(M["POSCTL"], False) == CUSTOM | MANUAL | STABILIZE
    assert PX4.base_mode(M["ACRO"], False) == CUSTOM | MANUAL  # rates only
    assert PX4.system_status(False, False) == STANDBY and PX4.system_status(True, False) == ACTIVE
    assert PX4.system_status(True, False, failsafe=True) == CRITICAL  # vehicle_status.failsafe
    assert PX4.system_status(False, False, mode=M["TERMINATION"]) == FLIGHT_TERMINATION


def test_offboard_loss_default_returns_and_setpoints_coming_back_resume_offboard():
    """COM_OBL_RC_ACT 0 (Position) cannot run without manual control: ``checkModeFallback`` ends in Return.

    The fallback is a mode-fallback action (user takeover Always: no Hold first) that clears with its
    condition, so PX4 flies OFFBOARD again as soon as setpoints return.
    """
    ap, t = _airborne()
    last = t - DT * ((round(t / DT) - 1) % 10 + 1)  # the last setpoint _run sent
    t_lost = None
    for _ in range(3000):
        ap.step(t)
        t += DT
        if t_lost is None and ap.mode != M["OFFBOARD"]:
            t_lost = t
    assert ap.mode == M["RTL"] and ap.in_failsafe and ap.intended_mode == M["OFFBOARD"]
    assert t_lost - last == pytest.approx(1.0, abs=0.02)  # COM_OF_LOSS_T, at once
    assert ap.state[5] > 0.1  # Return descends here (no return flight)
    ap.handle_setpoint(t, _sp(0.55))
    t = _run(ap, t, 0.01, thrust=0.55)
    assert ap.mode == M["OFFBOARD"] and not ap.in_failsafe and ap.demand.thrust == 0.55


@pytest.mark.parametrize(("action", "mode", "armed"), [(1, "RTL", True), (2, "RTL", True), (3, "RTL", True),
                                                      (4, "LAND", True), (5, "LOITER", True),
                                                      (6, "TERMINATION", False), (7, "OFFBOARD", False)])
def test_offboard_loss_actions(action: int, mode: str, armed: bool):
    """``fromOffboardLossActParam``: 1 Altitude, 2 Stabilized -> Return as 0; 6 Terminate; 7 Disarm."""
    ap, t = _airborne(COM_OBL_RC_ACT=action)
    t = _run(ap, t, 1.1)
    assert ap.mode == M[mode] and ap.armed == armed
    if mode == "TERMINATION":  # never left, no arming (mode_req_prevent_arming)
        assert ap.set_mode(t, M["LAND"]) == TEMPORARILY_REJECTED and ap.arm(t) == TEMPORARILY_REJECTED


def test_data_link_loss_is_latched_ignored_in_land_and_cleared_by_a_mode_change():
    """NAV_DLL_ACT: ``dll_loss_ignored_land`` (LAND only, not RTL); ClearCondition OnModeChangeOrDisarm."""
    ap, t = _airborne(NAV_DLL_ACT=3, COM_DL_LOSS_T=5, COM_FAIL_ACT_T=0)
    t = _run(ap, t, 8.0, thrust=0.5, gcs=False)  # COM_DL_LOSS_T + the 2.5 s HEARTBEAT timeout
    assert ap.mode == M["LAND"]  # COM_FAIL_ACT_T 0: no Hold first
    t = _run(ap, t, 1.0, thrust=0.5)  # the ground is back: the action stays
    assert ap.mode == M["LAND"] and ap.in_failsafe
    assert ap.set_mode(t, M["LOITER"]) == ACCEPTED and not ap.in_failsafe  # a mode change ends it
    t = _run(ap, t, 0.5)
    assert ap.mode == M["LOITER"]
    # already landing (LAND asked for): ignored; in RTL: not ignored, Land takes over
    for asked, after in (("LAND", "LAND"), ("RTL", "LAND")):
        ap, t = _airborne(NAV_DLL_ACT=3, COM_DL_LOSS_T=5, COM_FAIL_ACT_T=0, MPC_LAND_SPEED=0.2)
        t = _run(ap, t, 1.0, thrust=0.6)  # higher: the landing at 0.2 m/s must outlast the 7.5 s
        t = _run(ap, t, 0.5, thrust=0.5, gcs=False)
        assert ap.set_mode(t, M[asked]) == ACCEPTED
        t = _run(ap, t, 7.5, gcs=False)
        assert ap.armed and not ap.landed, asked
        assert ap.mode == M[after] and ap.in_failsafe == (asked == "RTL"), asked


def test_preflight_auto_disarm_is_spoolup_plus_prflt_after_arming():
    """``Commander::handleAutoDisarm``: not taken off -> COM_SPOOLUP_TIME + COM_DISARM_PRFLT (1 + 10 s)."""
    ap = _vehicle()
    assert ap.arm(0.0) == ACCEPTED
    t = _run(ap, 0.0, 10.95)
    assert ap.armed
    t = _run(ap, t, 0.1)
    assert not ap.armed and ap.outbox[-1][1] == "Disarmed by auto preflight disarming"


def test_landing_auto_disarm_needs_the_land_detector_with_low_thrust():
    """After a flight: landed (``MulticopterLandDetector``: thrust <= MPC_MANTHR_MIN + 0.01 in OFFBOARD attitude,
    three stages of LNDMC_TRIG_TIME / 3) for COM_DISARM_LAND: 1 + 2 s on the ground with thrust 0.05."""
    ap, t = _airborne()
    while not ap.landed:  # down at about 0.3 m/s, then on the ground at thrust 0.4 (below hover)
        t = _run(ap, t, 0.01, thrust=min(max(0.5 + 0.2 * (ap.state[5] - 0.3), 0.4), 0.6))
    t = _run(ap, t, 8.0, thrust=0.4)
    assert ap.armed, "thrust 0.4 on the ground: PX4 does not detect a landing"
    t = _run(ap, t, 0.01, thrust=0.05)
    t_low = t - 0.01
    while ap.armed and t - t_low < 10.0:
        t = _run(ap, t, 0.01, thrust=0.05)
    assert t - t_low == pytest.approx(1.0 + 2.0, abs=0.03)
    assert ap.outbox[-1][1] == "Disarmed by landing" and ap.mode == M["OFFBOARD"]


def test_set_attitude_target_as_mavlink_receiver_reads_it():
    """``MavlinkReceiver::handle_message_set_attitude_target``, ``fill_thrust``, ``MulticopterRateControl``."""
    rates = (0.1, 0.2, 0.3)
    # attitude + all rates (type_mask 0): the attitude is flown, the yaw rate is the feed-forward
    sp = decode_set_attitude_target_px4(0, LEVEL_Q, rates, 0.6)
    assert sp.attitude == (0.0, 0.0, 0.0) and sp.body_rates is None and sp.yaw_rate == 0.3 and sp.thrust == 0.6
    sp = decode_set_attitude_target_px4(BODY_YAW_RATE_IGNORE, LEVEL_Q, rates, 0.6)
    assert sp.yaw_rate is None  # NaN yaw_sp_move_rate: no feed-forward
    # thrust: THRUST_BODY_SET with an attitude takes -thrust_body[2]; the rate branch ignores the bit
    assert decode_set_attitude_target_px4(THRUST_BODY_SET, LEVEL_Q, rates, 0.6, (0, 0, -0.4)).thrust == 0.4
    rate_mask = ATTITUDE_IGNORE | THRUST_BODY_SET
    assert decode_set_attitude_target_px4(rate_mask, LEVEL_Q, rates, 0.6, (0, 0, -0.4)).thrust == 0.6
    assert decode_set_attitude_target_px4(THROTTLE_IGNORE, LEVEL_Q, rates, 0.6).thrust == 0.0
    # rates only, yaw rate ignored: NaN, the rate controller holds the current yaw rate
    sp = decode_set_attitude_target_px4(ATTITUDE_IGNORE | BODY_YAW_RATE_IGNORE, LEVEL_Q, rates, 0.5)
    assert sp.attitude is None and sp.body_rates[:2] == (0.1, 0.2) and math.isnan(sp.body_rates[2])
    ap = _vehicle()
    ap.state[11] = 0.7  # yawing at 0.7 rad/s, level
    assert ap._held_rates(sp.body_rates) == pytest.approx((0.1, 0.2, 0.7))
    # neither an attitude nor roll and pitch rates: nothing published
    with pytest.raises(ValueError, match="neither"):
        decode_set_attitude_target_px4(ATTITUDE_IGNORE | BODY_ROLL_RATE_IGNORE, LEVEL_Q, rates, 0.5)
    with pytest.raises(ValueError, match="neither"):
        decode_set_attitude_target_px4(ATTITUDE_IGNORE | BODY_PITCH_RATE_IGNORE, LEVEL_Q, rates, 0.5)


def test_data_link_loss_timing_and_arming_without_a_ground_station():
    """``Commander``: gcs_connection_lost COM_DL_LOSS_T after the last telemetry_status counting a GCS HEARTBEAT,
    which ``MavlinkReceiver::CheckHeartbeats`` keeps HEARTBEAT_TIMEOUT_US (2.5 s) after it; with NAV_DLL_ACT set,
    arming needs the connection (``rcAndDataLinkCheck.cpp``), lost until the first GCS HEARTBEAT."""
    ap = _vehicle(NAV_DLL_ACT=1, COM_DL_LOSS_T=5)
    assert ap.arm(0.0) == TEMPORARILY_REJECTED  # no ground station seen yet
    ap.gcs_heartbeat(0.0, 255, MAV_TYPE_GCS)
    assert ap.arm(0.0) == ACCEPTED
    t = _run(ap, 0.0, 0.5, thrust=0.0, gcs=False)
    assert ap.set_mode(t, M["OFFBOARD"]) == ACCEPTED
    t = _run(ap, t, 0.6, thrust=0.6, gcs=False)
    t = _run(ap, t, 1.0, thrust=0.5, gcs=False)
    while not ap.gcs_failsafe and t < 20.0:
        t = _run(ap, t, DT, thrust=0.5 if round(t / DT) % 10 == 0 else None, gcs=False)
    assert t == pytest.approx(5.0 + 2.5, abs=0.01) and ap.mode == M["LOITER"]  # NAV_DLL_ACT 1: Hold at once


def test_sim_drag_is_sihs_linear_drag():
    """SIM_DRAG [1/s] is the drag of PX4's SIH simulator (``sih.cpp`` ``generate_force_and_torques``:
    F = -SIH_KDV v, so SIM_DRAG = SIH_KDV / SIH_MASS = 1 1/s for ``sihsim_quadx``): level at hover thrust, a
    horizontal velocity decays as exp(-t SIM_DRAG); without it eq. (1) keeps it."""
    for drag, expected in ((1.0, 2.0 * math.exp(-1.0)), (0.0, 2.0)):
        ap, t = _airborne(SIM_DRAG=drag)
        hover = ap.believed.mass_kg * ap.believed.gravity_m_s2 / ap.believed.max_thrust_n
        t = _run(ap, t, 1.0, thrust=hover)
        ap.state[3], ap.state[4] = 2.0, 0.0
        t = _run(ap, t, 1.0, thrust=hover)
        assert ap.state[3] == pytest.approx(expected, rel=0.02), drag


@pytest.mark.parametrize(("yaw_ignored", "rate_after"), [(True, 0.5), (False, 0.0)])
def test_rates_only_with_the_yaw_rate_ignored_holds_the_current_yaw_rate(yaw_ignored: bool, rate_after: float):
    """``MulticopterRateControl::Run``: a NaN yaw rate setpoint (PX4's reading of BODY_YAW_RATE_IGNORE,
    ``handle_message_set_attitude_target``) is replaced by the measured rate: the yaw rate stays; 0 stops it."""
    from sitl_vehicle.wire import euler_to_quaternion

    ap, t = _airborne()
    yaw = ap.state[8]
    for i in range(2000):  # spin up: attitude setpoints turning at 0.5 rad/s with that yaw-rate feed-forward
        if i % 10 == 0:
            ap.handle_setpoint(t, decode_set_attitude_target_px4(
                BODY_ROLL_RATE_IGNORE | BODY_PITCH_RATE_IGNORE,
                euler_to_quaternion(0.0, 0.0, yaw), (0.0, 0.0, 0.5), 0.5))
        yaw += 0.5 * DT
        ap.step(t)
        t += DT
    assert ap.state[11] == pytest.approx(0.5, abs=0.02)
    mask = ATTITUDE_IGNORE | (BODY_YAW_RATE_IGNORE if yaw_ignored else 0)
    sp = decode_set_attitude_target_px4(mask, LEVEL_Q, (0.0, 0.0, 0.0), 0.5)
    for i in range(1000):
        if i % 10 == 0:
            ap.handle_setpoint(t, sp)
        ap.step(t)
        t += DT
    assert ap.state[11] == pytest.approx(rate_after, abs=0.02) and ap.mode == M["OFFBOARD"]
