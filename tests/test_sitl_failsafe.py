"""The emulated vehicle's ground-station failsafe and the parameter encodings, against the autopilots' rules.

ArduCopter (``events.cpp`` ``failsafe_gcs_check``): only HEARTBEATs from
MAV_GCS_SYSID count; after FS_GCS_TIMEOUT without one, FS_GCS_ENABLE acts
(5 = LAND); landed it disarms instead.  PX4 (``Commander`` / ``failsafe.cpp``):
any HEARTBEAT of MAV_TYPE_GCS counts; after COM_DL_LOSS_T, NAV_DLL_ACT acts
(3 = Land, after a Hold of COM_FAIL_ACT_T).  Defaults as in the autopilots' parameter tables.
"""

from __future__ import annotations

import struct

import pytest

from gcs.protocol.params import (
    MAV_PARAM_TYPE_INT8,
    MAV_PARAM_TYPE_INT32,
    MAV_PARAM_TYPE_REAL32,
    decode_param_value,
    encode_param_value,
)
from sitl_vehicle.autopilot import Autopilot, GuidedSetpoint
from sitl_vehicle.flavour import ARDUPILOT, PX4

pytestmark = pytest.mark.unit

DT = 1e-3
MAV_TYPE_GCS = 6
MAV_TYPE_QUADROTOR = 2


def _climb(value: float = 0.6) -> GuidedSetpoint:
    return GuidedSetpoint((0.0, 0.0, 0.0), None, True, thrust=value)


def _run(ap: Autopilot, t: float, seconds: float, heartbeat: tuple[int, int] | None = None,
         setpoint: GuidedSetpoint | None = None) -> float:
    """Step the vehicle; a HEARTBEAT (sysid, type) every second and a setpoint every 20 ms when given."""
    for i in range(int(round(seconds / DT))):
        if heartbeat is not None and i % 1000 == 0:
            ap.gcs_heartbeat(t, *heartbeat)
        if setpoint is not None and i % 20 == 0:
            ap.handle_setpoint(t, setpoint)
        ap.step(t)
        t += DT
    return t


def _airborne_ardupilot(**params: float) -> tuple[Autopilot, float]:
    table = ARDUPILOT.new_param_table()
    table.set("GUID_OPTIONS", 8)
    for k, v in params.items():
        table.set(k, v)
    ap = Autopilot(ARDUPILOT, table)
    assert ap.set_mode(0.0, 20) == 0 and ap.arm(0.0) == 0
    t = _run(ap, 0.0, 1.0, heartbeat=(255, MAV_TYPE_GCS), setpoint=_climb(0.6))
    t = _run(ap, t, 1.0, heartbeat=(255, MAV_TYPE_GCS), setpoint=_climb(0.5))
    assert not ap.landed and ap.state[2] < -0.5
    return ap, t


def test_ardupilot_defaults_are_ardupilots():
    table = ARDUPILOT.new_param_table()
    assert table.get("FS_GCS_ENABLE") == 0  # off unless the ground sets it
    assert table.get("FS_GCS_TIMEOUT") == 5.0
    assert table.get("MAV_GCS_SYSID") == 255
    assert table.get("FS_OPTIONS") == 16


def test_ardupilot_gcs_failsafe_lands_after_the_timeout_and_disarms_on_the_ground():
    ap, t = _airborne_ardupilot(FS_GCS_ENABLE=5, FS_GCS_TIMEOUT=3.0)
    last_heartbeat = t - 1.0 + DT * 1  # _run sent its last one a second before it ended
    # setpoints keep coming (a companion could send them) but no HEARTBEAT from system 255
    t = _run(ap, t, 1.5, heartbeat=(1, MAV_TYPE_GCS), setpoint=_climb(0.5))
    assert ap.mode == 20 and not ap.gcs_failsafe  # a HEARTBEAT from another system does not count
    t = _run(ap, t, 1.0)
    assert ap.gcs_failsafe and ap.mode == ARDUPILOT.land_mode
    assert t - last_heartbeat == pytest.approx(3.5, abs=0.01)
    height, climb, t_land = -ap.state[2], -ap.state[5], t
    while ap.armed and t - t_land < 60.0:
        t = _run(ap, t, 0.1)
    assert ap.landed and not ap.armed, "landed and disarmed by its own failsafe"
    # LAND stops the climb at WPNAV_ACCEL_Z, descends at LAND_SPEED and disarms 1 s after touch-down
    accel = ap.cfg.accel_z_m_s2
    bound = (height + climb**2 / (2 * accel)) / ap.cfg.land_speed_m_s + 2 * climb / accel + 1.0 + 2.0
    assert t - t_land < bound
    ap.gcs_heartbeat(t, 255, MAV_TYPE_GCS)
    assert not ap.gcs_failsafe  # cleared when the ground is back; the landing is not undone


def test_ardupilot_failsafe_off_keeps_flying_and_never_before_the_first_heartbeat():
    ap, t = _airborne_ardupilot()  # FS_GCS_ENABLE = 0 (ArduPilot's default)
    t = _run(ap, t, 8.0)
    assert ap.armed and ap.mode == 20 and not ap.landed  # hovering alone: what the ground must prevent
    table = ARDUPILOT.new_param_table()
    table.set("FS_GCS_ENABLE", 5)
    silent = Autopilot(ARDUPILOT, table)
    silent.set_mode(0.0, 20)
    silent.arm(0.0)
    _run(silent, 0.0, 7.0)
    assert not silent.gcs_failsafe  # no HEARTBEAT ever seen: ArduPilot does not start the failsafe


def test_ardupilot_failsafe_on_the_ground_disarms():
    table = ARDUPILOT.new_param_table()
    table.set("FS_GCS_ENABLE", 5)
    table.set("DISARM_DELAY", 0)
    ap = Autopilot(ARDUPILOT, table)
    ap.set_mode(0.0, 20)
    ap.arm(0.0)
    ap.gcs_heartbeat(0.0, 255, MAV_TYPE_GCS)
    _run(ap, 0.0, 5.5)
    assert ap.gcs_failsafe and not ap.armed


def _airborne_px4(**params: float) -> tuple[Autopilot, float]:
    table = PX4.new_param_table()
    for k, v in params.items():
        table.set(k, v)
    ap = Autopilot(PX4, table)
    t = _run(ap, 0.0, 1.2, heartbeat=(255, MAV_TYPE_GCS), setpoint=_climb(0.6))
    assert ap.set_mode(t, PX4.modes["OFFBOARD"]) == 0 and ap.arm(t) == 0
    t = _run(ap, t, 1.0, heartbeat=(255, MAV_TYPE_GCS), setpoint=_climb(0.6))
    t = _run(ap, t, 1.0, heartbeat=(255, MAV_TYPE_GCS), setpoint=_climb(0.5))
    assert not ap.landed and ap.mode == PX4.modes["OFFBOARD"]
    return ap, t


def test_px4_defaults_are_px4s():
    table = PX4.new_param_table()
    assert table.get("NAV_DLL_ACT") == 0
    assert table.get("COM_DL_LOSS_T") == 10
    assert table.spec("NAV_DLL_ACT").ptype == MAV_PARAM_TYPE_INT32
    assert table.spec("COM_DL_LOSS_T").ptype == MAV_PARAM_TYPE_INT32


def test_px4_data_link_loss_lands_while_setpoints_still_stream():
    """NAV_DLL_ACT 3 after COM_DL_LOSS_T, first a Hold of COM_FAIL_ACT_T (5 s: ``framework.cpp`` checkFailsafe)."""
    ap, t = _airborne_px4(NAV_DLL_ACT=3, COM_DL_LOSS_T=5)
    assert ap.cfg.failsafe_hold_s == 5.0
    # offboard setpoints go on (so no offboard loss), a quadrotor's HEARTBEAT is not a GCS's
    t = _run(ap, t, 3.5, heartbeat=(255, MAV_TYPE_QUADROTOR), setpoint=_climb(0.5))
    assert ap.mode == PX4.modes["OFFBOARD"] and not ap.gcs_failsafe
    while not ap.gcs_failsafe and t < 30.0:
        t = _run(ap, t, DT, setpoint=_climb(0.5) if round(t / DT) % 20 == 0 else None)
    t_fail = t
    assert ap.mode == PX4.modes["LOITER"] and ap.in_failsafe  # "entering Hold for 5 seconds"
    t = _run(ap, t, 4.9, setpoint=_climb(0.5))
    assert ap.mode == PX4.modes["LOITER"]
    t = _run(ap, t, 0.2, setpoint=_climb(0.5))
    assert t - t_fail == pytest.approx(5.1, abs=0.01)
    assert ap.mode == PX4.modes["LAND"] and ap.intended_mode == PX4.modes["OFFBOARD"]
    height, t_land = -ap.state[2], t
    while ap.armed and t - t_land < 60.0:
        t = _run(ap, t, 0.1)
    assert ap.landed and not ap.armed
    # MPC_LAND_SPEED descent, then the land detector (LNDMC_TRIG_TIME) and COM_DISARM_LAND
    assert t - t_land < height / ap.cfg.land_speed_m_s + ap.cfg.land_detect_s + ap.cfg.land_disarm_s + 2.0
    # disarmed, PX4 shows the mode the user asked for again (UserModeIntention::onDisarm)
    assert ap.mode == PX4.modes["OFFBOARD"] and not ap.in_failsafe


def test_px4_offboard_loss_land_when_asked():
    ap, t = _airborne_px4(COM_OBL_RC_ACT=4)
    t = _run(ap, t, 1.2, heartbeat=(255, MAV_TYPE_GCS))
    assert ap.mode == PX4.modes["LAND"]


def test_integer_parameters_travel_bytewise_on_px4_and_cast_on_ardupilot():
    one_bytewise = struct.unpack("<f", struct.pack("<i", 1))[0]  # the smallest positive denormal
    assert encode_param_value(1, MAV_PARAM_TYPE_INT32, True) == one_bytewise
    assert encode_param_value(1, MAV_PARAM_TYPE_INT32, False) == 1.0
    assert decode_param_value(4.0, MAV_PARAM_TYPE_INT32, True) == 1082130432  # 4.0f's bits read as an int
    assert decode_param_value(4.0, MAV_PARAM_TYPE_INT32, False) == 4
    assert decode_param_value(0.25, MAV_PARAM_TYPE_REAL32, True) == 0.25
    for value in (-7, 0, 3, 2**31 - 1):
        assert decode_param_value(encode_param_value(value, MAV_PARAM_TYPE_INT32, True),
                                  MAV_PARAM_TYPE_INT32, True) == value
    assert decode_param_value(encode_param_value(-5, MAV_PARAM_TYPE_INT8, True), MAV_PARAM_TYPE_INT8, True) == -5
    with pytest.raises(ValueError):
        encode_param_value(2**31, MAV_PARAM_TYPE_INT32, True)
    with pytest.raises(ValueError):
        encode_param_value(1.5, MAV_PARAM_TYPE_INT32, False)
