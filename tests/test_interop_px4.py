"""The SITL in PX4 flavour on the wire (pymavlink), and the GCS flying the mission against it through the link.

PX4 semantics checked (``mavlink_receiver.cpp``, ``commander``, ``failsafe.cpp``; the rule-by-rule unit
tests are tests/test_px4_flavour.py): HEARTBEAT autopilot 12 with custom_mode = main << 16 | sub << 24;
DO_SET_MODE as param2 main / param3 sub (a packed word in param2 is acknowledged and does nothing, as
PX4's uint8 cast makes it); disarmed, any mode change is taken (``UserModeIntention::change``) but arming
in OFFBOARD needs the setpoints; armed, OFFBOARD refused (TEMPORARILY_REJECTED) unless the latest setpoint
is younger than COM_OF_LOSS_T (``offboardCheck.cpp``), accepted right after a single one; normalised
thrust with no tilt compensation; COMMAND_LONG copies (MAVSDK's retries) each acknowledged; SET_MODE
acknowledged as DO_SET_MODE; setpoint loss for COM_OF_LOSS_T -> COM_OBL_RC_ACT (5: Hold, holding
position; system_status CRITICAL), and back to OFFBOARD when setpoints return; AUTO_LAND and the
auto-disarm, after which PX4 shows the mode asked for before LAND; PX4 parameter names; Zurich home.
"""

from __future__ import annotations

import json
import math
import os
import sys
import time

import numpy as np
import pytest
from pymavlink import mavutil

from gcs.protocol.params import MAV_PARAM_TYPE_INT32, decode_param_value
from tests.support import (
    PX4_LAND,
    PX4_LOITER,
    PX4_OFFBOARD,
    M,
    MavClient,
    deadline,
    quat_from_euler,
    run_module,
    running,
    start_sitl,
)

pytestmark = [pytest.mark.process, pytest.mark.realtime]

ZURICH = (47.397742, 8.545594, 488.0)
TEMPORARILY_REJECTED = 1


def settle(client: MavClient, seconds: float, z_ref: float) -> None:
    """Stream level setpoints with a small vertical PD on the reported position (stop drifting up or down)."""
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        pos = client.latest.get("LOCAL_POSITION_NED")
        thrust = 0.5
        if pos is not None:
            thrust = min(max(0.5 + 0.08 * pos.vz + 0.04 * (pos.z - z_ref), 0.3), 0.7)
        client.setpoint(thrust=thrust)
        client.pump(0.02)


def test_px4_modes_offboard_precondition_thrust_and_failsafe(tmp_path) -> None:  # noqa: ANN001 - pytest fixture
    sitl = start_sitl(None, "--param", "COM_DISARM_LAND=0.5", "--param", "COM_OBL_RC_ACT=5", autopilot="px4")
    url = sitl.url
    client = MavClient(url)
    with running(sitl):
        with deadline(15):
            hb = client.master.wait_heartbeat(timeout=5)
        assert hb.autopilot == M.MAV_AUTOPILOT_PX4 and hb.type == M.MAV_TYPE_QUADROTOR
        assert hb.custom_mode == PX4_LOITER and client.master.flightmode == "LOITER"  # pymavlink's PX4 decoding
        assert hb.base_mode & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED and hb.base_mode & M.MAV_MODE_FLAG_AUTO_ENABLED
        assert not hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
        # PX4 parameter names, and the vehicle's own SIM_* ones
        assert client.param("COM_OF_LOSS_T") == pytest.approx(1.0)
        assert decode_param_value(client.param("COM_OBL_RC_ACT"), MAV_PARAM_TYPE_INT32, True) == 5  # bytewise
        assert client.param("MPC_THR_HOVER") == pytest.approx(0.5)
        assert client.param("SIM_MASS") == pytest.approx(1.0)
        assert client.param("GUID_OPTIONS", timeout=1.0) is None
        # disarmed, PX4 takes any mode change (UserModeIntention::change), even OFFBOARD without setpoints,
        # but refuses to arm there ("No offboard signal")
        assert client.command(M.MAV_CMD_DO_SET_MODE, 1, 6, 0).result == M.MAV_RESULT_ACCEPTED
        assert client.heartbeat(lambda m: m.custom_mode == PX4_OFFBOARD) is not None
        assert client.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == TEMPORARILY_REJECTED
        assert client.command(M.MAV_CMD_DO_SET_MODE, 1, 4, 3).result == M.MAV_RESULT_ACCEPTED  # back to Hold
        # the packed custom_mode in param2 is not PX4's encoding: acknowledged, nothing changes
        assert client.command(M.MAV_CMD_DO_SET_MODE, 1, PX4_OFFBOARD).result == M.MAV_RESULT_ACCEPTED
        assert client.heartbeat().custom_mode == PX4_LOITER
        # arm in Hold; three copies of the command (MAVSDK's retries): an ACK for each, one arming
        for attempt in range(3):
            assert client.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1, confirmation=attempt).result == 0
        hb = client.heartbeat(lambda m: m.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)
        assert hb is not None and hb.system_status == M.MAV_STATE_ACTIVE
        # armed: OFFBOARD without a setpoint stream refused, with PX4's message; POSCTL needs a pilot
        ack = client.command(M.MAV_CMD_DO_SET_MODE, 1, 6, 0)
        assert ack.result == TEMPORARILY_REJECTED
        assert client.recv("STATUSTEXT", cond=lambda m: "Offboard is currently not available" in m.text)
        assert client.command(M.MAV_CMD_DO_SET_MODE, 1, 3, 0).result == TEMPORARILY_REJECTED
        # one setpoint, then older than COM_OF_LOSS_T (1 s): refused again
        client.setpoint(thrust=0.0)
        time.sleep(1.2)
        ack = client.command(M.MAV_CMD_DO_SET_MODE, 1, 6, 0)
        assert ack.result == TEMPORARILY_REJECTED
        # one fresh level idle setpoint (MAVSDK's type_mask 7), then OFFBOARD at once, with pymavlink's PX4
        # set_mode (param2 main, param3 sub): accepted, as PX4's offboardCheck.cpp asks no more
        client.setpoint(thrust=0.0)
        client.master.set_mode("OFFBOARD")
        ack = client.recv("COMMAND_ACK", cond=lambda m: m.command == M.MAV_CMD_DO_SET_MODE)
        assert ack.result == M.MAV_RESULT_ACCEPTED
        client.stream(0.3, thrust=0.0)
        assert client.heartbeat(lambda m: m.custom_mode == PX4_OFFBOARD) is not None
        # thrust above hover climbs
        client.stream(1.0, thrust=0.65)
        z_climb = client.position().z
        assert z_climb < -0.4
        settle(client, 1.5, z_climb - 0.5)
        # no tilt compensation: hover thrust at 25 deg roll sinks, hover / cos(25 deg) holds
        tilt = math.radians(25.0)
        q = quat_from_euler(tilt, 0.0, 0.0)
        client.stream(0.2, q=q, thrust=0.5 / math.cos(tilt))
        vz0 = client.position().vz
        client.stream(0.4, q=q, thrust=0.5 / math.cos(tilt))
        vz_comp = client.position().vz
        client.stream(0.4, q=q, thrust=0.5)
        vz_plain = client.position().vz
        assert abs(vz_comp - vz0) < 0.15
        assert vz_plain - vz_comp > 0.2  # ~ g (1 - cos 25 deg) = 0.9 m/s^2 for 0.4 s, sinking
        client.stream(1.0, q=quat_from_euler(-tilt, 0.0, 0.0), thrust=0.5 / math.cos(tilt))  # undo the drift
        settle(client, 2.0, client.position().z)
        # setpoints stop: after COM_OF_LOSS_T the failsafe leaves OFFBOARD for Hold and holds position
        before = client.position()
        hb = client.heartbeat(lambda m: m.custom_mode == PX4_LOITER, timeout=4.0)
        assert hb is not None and hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
        assert hb.system_status == M.MAV_STATE_CRITICAL  # vehicle_status.failsafe
        assert "Failsafe activated" in [text for _, text in client.texts]
        client.pump(3.0)
        held = client.position()
        client.pump(1.0)
        later = client.position()
        assert abs(held.z - before.z) < 0.5, (before, held)
        assert math.hypot(later.x - held.x, later.y - held.y) < 0.2 and abs(later.z - held.z) < 0.05
        assert math.hypot(later.vx, later.vy) < 0.2 and abs(later.vz) < 0.1
        ext = client.recv("EXTENDED_SYS_STATE", 3.0)
        assert ext.landed_state == M.MAV_LANDED_STATE_IN_AIR
        gpi = client.recv("GLOBAL_POSITION_INT", 2.0)
        assert gpi.lat == pytest.approx(ZURICH[0] * 1e7, abs=2e3)
        assert gpi.relative_alt == pytest.approx(-held.z * 1000, abs=150)
        # a ground station started now refuses to take over a vehicle flying in another mode
        connect = url.replace("udpin:", "udpout:")
        refused = run_module("gcs", "fly", "--connect", connect, "--duration", "3", "--out", str(tmp_path / "fly"),
                             "--quiet")
        assert refused.returncode == 1
        assert "wrong mode: the vehicle is flying in LOITER" in refused.stderr
        client.pump(1.0)  # what arrived meanwhile
        # setpoints again: the offboard-loss fallback clears with its condition, PX4 flies OFFBOARD again
        client.stream(0.3, thrust=0.5)
        hb = client.heartbeat(lambda m: m.custom_mode == PX4_OFFBOARD, timeout=2.0)
        assert hb is not None and hb.system_status == M.MAV_STATE_ACTIVE
        assert client.heartbeat(lambda m: m.custom_mode == PX4_LOITER, timeout=4.0) is not None  # and stop again
        # SET_MODE message: PX4 acknowledges it as DO_SET_MODE; AUTO_LAND descends and disarms
        client.master.mav.set_mode_send(1, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, PX4_LAND)
        ack = client.recv("COMMAND_ACK", cond=lambda m: m.command == M.MAV_CMD_DO_SET_MODE)
        assert ack.result == M.MAV_RESULT_ACCEPTED
        assert client.heartbeat(lambda m: m.custom_mode == PX4_LAND) is not None
        hb = client.heartbeat(lambda m: not m.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED, timeout=15.0)
        # disarmed, PX4 shows the last armable mode asked for again (UserModeIntention::onDisarm): OFFBOARD
        assert hb is not None and hb.custom_mode == PX4_OFFBOARD
        assert client.position().z == 0.0
        client.close()
    assert sitl.returncode == 0, sitl.text()


def test_gcs_flies_the_mission_against_px4_through_the_link(tmp_path) -> None:  # noqa: ANN001 - pytest fixture
    out = tmp_path / "demo"
    proc = run_module(
        "gcs",
        "demo", "--autopilot", "px4", "--duration", "14", "--no-offline", "--out", str(out), "--quiet", timeout=150.0
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["autopilot"] == "px4" and summary["bounded"] is True
    assert summary["exit_codes"] == {"gcs": 0, "link": 0, "sitl_vehicle": 0}
    # millimetres, like the ArduPilot-flavoured native run (tests/test_system.py: < 2 cm)
    assert summary["rms_position_error_m"] < 0.01
    assert summary["rms_yaw_error_rad"] < 0.05
    assert summary["measured_rtt_s"] == pytest.approx(0.1, abs=0.01)
    # on the wire: OFFBOARD asked for as PX4 wants it, setpoints with roll/pitch rates ignored
    log = mavutil.mavlink_connection(str(out / "flight.tlog"))
    masks, thrusts, set_modes = set(), [], []
    while True:
        msg = log.recv_match(type=["SET_ATTITUDE_TARGET", "COMMAND_LONG"])
        if msg is None:
            break
        if msg.get_type() == "SET_ATTITUDE_TARGET":
            masks.add(msg.type_mask)
            thrusts.append(msg.thrust)
        elif msg.command == M.MAV_CMD_DO_SET_MODE:
            set_modes.append((msg.param2, msg.param3))
    assert masks == {3}
    assert set_modes[0] == (6.0, 0.0)  # OFFBOARD: main mode 6
    assert (4.0, 6.0) in set_modes  # AUTO_LAND when the shortened mission ends airborne
    assert 0.45 < float(np.median(thrusts[-600:])) < 0.6  # hover thrust (MPC_THR_HOVER 0.5), tilt-divided


def test_a_second_flight_on_the_same_px4_after_it_landed(tmp_path) -> None:  # noqa: ANN001 - pytest fixture
    """Disarmed after the landing PX4 shows OFFBOARD again (``UserModeIntention::onDisarm``) and refuses to arm
    there without setpoints; the ground station switches to Hold first and flies again."""
    sitl = start_sitl(None, autopilot="px4")
    connect = sitl.url.replace("udpin:", "udpout:")
    with running(sitl):
        for k in (1, 2):
            out = tmp_path / f"fly{k}"
            proc = run_module("gcs", "fly", "--connect", connect, "--duration", "10", "--out", str(out), "--quiet",
                              timeout=120.0)
            assert proc.returncode == 0, proc.stdout + proc.stderr
            summary = json.loads((out / "summary.json").read_text())
            assert summary["bounded"] and summary["disarm_result"] == 0
    log = mavutil.mavlink_connection(str(tmp_path / "fly2" / "flight.tlog"))
    first = log.recv_match(type="HEARTBEAT", condition="HEARTBEAT.autopilot == 12")
    assert first.custom_mode == PX4_OFFBOARD and not first.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
    assert sitl.returncode == 0, sitl.text()


# ---------------------------------------------------------------------------- MAVSDK's own example
def _mavsdk_offboard_attitude_example(connection_url: str) -> dict:
    """MAVSDK-Python's documented offboard attitude example (examples/offboard_attitude.py), step for step.

    Its sequence unmodified, the same calls with the same values and waits, in the native binding's
    synchronous API (``mavsdk`` >= 4): wait for a global position and home; arm; one initial setpoint
    Attitude(0, 0, 0, 0); offboard start (disarm and stop if refused); 0.7 thrust for 2 s; roll 30 deg at
    0.6 for 2 s; roll -30 deg at 0.6 for 2 s; level at 0.6 for 2 s; offboard stop; land.  What is recorded
    in between (``out``) only reads telemetry.  Runs in a child process (as tests/test_interop_clients.py).
    """
    from mavsdk import ComponentType, Configuration, Mavsdk
    from mavsdk.plugins.action import Action
    from mavsdk.plugins.offboard import Attitude, Offboard, OffboardError
    from mavsdk.plugins.telemetry import FlightMode, Telemetry

    out: dict = {}

    def wait(pred, timeout: float) -> bool:  # noqa: ANN001
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if pred():
                return True
            time.sleep(0.05)
        return False

    m = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    try:
        m.add_any_connection(connection_url)
        system = m.first_autopilot(15.0)
        out["discovered"] = system is not None
        if system is None:
            return out
        tel, action, offboard = Telemetry(system), Action(system), Offboard(system)
        # "Waiting for drone to have a global position estimate..."
        out["health_ok"] = wait(lambda: tel.health().is_global_position_ok and tel.health().is_home_position_ok,
                                15.0)
        action.arm()
        offboard.set_attitude(Attitude(0.0, 0.0, 0.0, 0.0))
        try:
            offboard.start()
        except OffboardError as error:
            out["start_error"] = str(error)
            action.disarm()
            return out
        alt0 = tel.position().relative_altitude_m
        offboard.set_attitude(Attitude(0.0, 0.0, 0.0, 0.7))
        time.sleep(2)
        out["offboard"] = FlightMode(tel.flight_mode()).name
        out["climb_after_0_7_m"] = tel.position().relative_altitude_m - alt0
        offboard.set_attitude(Attitude(30.0, 0.0, 0.0, 0.6))
        time.sleep(2)
        out["roll_after_30_deg"] = tel.attitude_euler().roll_deg
        offboard.set_attitude(Attitude(-30.0, 0.0, 0.0, 0.6))
        time.sleep(2)
        out["roll_after_minus_30_deg"] = tel.attitude_euler().roll_deg
        offboard.set_attitude(Attitude(0.0, 0.0, 0.0, 0.6))
        time.sleep(2)
        try:
            offboard.stop()
        except OffboardError as error:
            out["stop_error"] = str(error)
        action.land()
        out["land_mode"] = wait(lambda: FlightMode(tel.flight_mode()) == FlightMode.LAND, 5.0)
        out["disarmed"] = wait(lambda: not tel.armed(), 150.0)
    finally:
        m.destroy()
    return out


@pytest.mark.slow
def test_mavsdk_documented_offboard_attitude_example_against_the_px4_flavour() -> None:
    """PX4 accepts the example's one setpoint before start (offboardCheck.cpp): the same here, and what follows
    is PX4's arithmetic: 0.7 against hover 0.5 is 0.4 g up; at 30 deg and 0.6, 0.6 cos 30 / 0.5 = 1.04 g."""
    pytest.importorskip("mavsdk", reason="mavsdk not installed (pip install '.[test]')")
    from tests.test_interop_clients import _mavsdk_runs

    reason = _mavsdk_runs()
    if reason:
        pytest.skip(reason)
    sitl = start_sitl(None, "--param", "MPC_LAND_SPEED=3", autopilot="px4")
    with running(sitl):
        proc = run_module("tests.test_interop_px4", "mavsdk-example", sitl.url.replace("udpin:", "udpout://"),
                          timeout=200.0)
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
    assert proc.returncode == 0 and lines, proc.stdout[-3000:] + proc.stderr[-3000:]
    result = json.loads(lines[-1][len("RESULT "):])
    print("\nMAVSDK example:", result)
    assert result["discovered"] and result["health_ok"], result
    assert "start_error" not in result and result["offboard"] == "OFFBOARD", result
    # 2 s at 0.4 g from rest: 7.8 m (less the motors' spin-up from the idle setpoint and telemetry age)
    assert 4.0 < result["climb_after_0_7_m"] < 9.0, result
    assert result["roll_after_30_deg"] == pytest.approx(30.0, abs=3.0), result
    assert result["roll_after_minus_30_deg"] == pytest.approx(-30.0, abs=3.0), result
    assert "stop_error" not in result, result  # Hold acknowledged (the 1 Hz HEARTBEAT may never show it before LAND)
    assert result["land_mode"] and result["disarmed"], result
    assert sitl.returncode == 0, sitl.text()


if __name__ == "__main__" and len(sys.argv) == 3 and sys.argv[1] == "mavsdk-example":
    os.environ.setdefault("MAVLINK20", "1")
    print("RESULT " + json.dumps(_mavsdk_offboard_attitude_example(sys.argv[2])), flush=True)
