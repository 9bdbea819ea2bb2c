"""End-to-end tests of ``python -m sitl_vehicle``: a real subprocess and a pymavlink client.

Each test starts its own vehicle on a free UDP port on 127.0.0.1 and talks
to it like a ground station would (udpout).  Timing tolerances are generous:
the machine is shared and noisy.
"""

from __future__ import annotations

import math
import os
import signal
import socket
import time
from typing import Any

import pytest

from tests.support import (
    ALL_RATES_IGNORED,
    M,
    MavClient,
    deadline,
    free_udp_port,
    quat_from_euler,
    run_module,
    start_sitl,
)
from tests.support import vehicle as sitl

pytestmark = pytest.mark.process


# ---------------------------------------------------------------------------- identity & commands
def test_startup_heartbeat_modes_and_arming() -> None:
    with sitl() as (p, v):
        assert p.ready_line == f"sitl_vehicle: ardupilot sysid 1 on udpin:127.0.0.1:{p.port}"
        hb = v.first_heartbeat
        assert hb.get_srcSystem() == 1 and hb.get_srcComponent() == 1
        assert hb.type == M.MAV_TYPE_QUADROTOR and hb.autopilot == M.MAV_AUTOPILOT_ARDUPILOTMEGA
        assert hb.custom_mode == 0  # STABILIZE
        assert hb.base_mode & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        assert not hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
        assert hb.system_status == M.MAV_STATE_STANDBY
        master = v.master
        assert master.mode_mapping()["GUIDED_NOGPS"] == 20
        with deadline(15):
            master.set_mode("GUIDED_NOGPS")
            ack = v.recv("COMMAND_ACK", cond=lambda m: m.command == M.MAV_CMD_DO_SET_MODE)
            assert ack.result == M.MAV_RESULT_ACCEPTED
            assert ack.target_system == 255 and ack.target_component == 190
            assert v.set_mode(20).result == M.MAV_RESULT_ACCEPTED  # idempotent
            master.arducopter_arm()
            ack = v.recv("COMMAND_ACK", cond=lambda m: m.command == M.MAV_CMD_COMPONENT_ARM_DISARM)
            assert ack.result == M.MAV_RESULT_ACCEPTED
            assert v.arm().result == M.MAV_RESULT_ACCEPTED  # idempotent
            master.motors_armed_wait()
        hb = v.heartbeat()
        assert hb.custom_mode == 20 and hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
        assert hb.system_status == M.MAV_STATE_ACTIVE
        # unsupported mode, commands for another system, unknown command
        assert v.set_mode(3).result == M.MAV_RESULT_FAILED
        assert v.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 0, target=42, timeout=0.5) is None
        assert v.command(M.MAV_CMD_NAV_TAKEOFF, 0).result == M.MAV_RESULT_UNSUPPORTED
        # disarm on the ground; repeated
        disarm = v.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 0)
        assert disarm.result == M.MAV_RESULT_ACCEPTED
        assert v.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 0).result == M.MAV_RESULT_ACCEPTED
        hb = v.heartbeat(cond=lambda m: not m.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)
        assert hb is not None
        # the SET_MODE message (ArduPilot acks it with command = 11)
        master.mav.set_mode_send(1, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 9)
        ack = v.recv("COMMAND_ACK", cond=lambda m: m.command == 11)
        assert ack.result == M.MAV_RESULT_ACCEPTED
        assert v.heartbeat(cond=lambda m: m.custom_mode == 9) is not None
        assert v.arm().result == M.MAV_RESULT_FAILED  # LAND is not armable
        # REQUEST_MESSAGE
        ack = v.command(M.MAV_CMD_REQUEST_MESSAGE, 148)
        assert ack.result == M.MAV_RESULT_ACCEPTED
        ver = v.recv("AUTOPILOT_VERSION")
        assert ver.capabilities & M.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
        assert v.command(M.MAV_CMD_REQUEST_MESSAGE, 30).result == M.MAV_RESULT_ACCEPTED


def test_streams_message_interval_and_timesync() -> None:
    with sitl() as (p, v):
        msgs = v.pump(2.0)
        counts: dict[str, int] = {}
        for m in msgs:
            counts[m.get_type()] = counts.get(m.get_type(), 0) + 1
        assert 150 <= counts.get("ATTITUDE", 0) <= 230, counts
        assert 150 <= counts.get("LOCAL_POSITION_NED", 0) <= 230, counts
        assert 150 <= counts.get("ATTITUDE_QUATERNION", 0) <= 230, counts
        assert 70 <= counts.get("ATTITUDE_TARGET", 0) <= 115, counts
        assert 2 <= counts.get("SYS_STATUS", 0) <= 6, counts
        assert 1 <= counts.get("HEARTBEAT", 0) <= 3, counts
        stamps = [m.time_boot_ms for m in msgs if m.get_type() == "ATTITUDE"]
        assert stamps == sorted(stamps) and stamps[-1] - stamps[0] > 1500
        att = v.latest["ATTITUDE"]
        assert att.roll == 0.0 and att.pitch == 0.0
        # slow ATTITUDE down to 25 Hz
        ack = v.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, 30, 40000)
        assert ack.result == M.MAV_RESULT_ACCEPTED
        v.pump(0.1)
        n = sum(1 for m in v.pump(1.0) if m.get_type() == "ATTITUDE")
        assert 15 <= n <= 32, n
        ack = v.command(M.MAV_CMD_GET_MESSAGE_INTERVAL, 30)
        assert ack.result == M.MAV_RESULT_ACCEPTED
        assert v.latest["MESSAGE_INTERVAL"].interval_us == 40000
        # off, then back to the default
        assert v.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, 30, -1).result == M.MAV_RESULT_ACCEPTED
        v.pump(0.1)
        assert not [m for m in v.pump(0.5) if m.get_type() == "ATTITUDE"]
        assert v.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, 30, 0).result == M.MAV_RESULT_ACCEPTED
        v.pump(0.1)
        n = sum(1 for m in v.pump(0.5) if m.get_type() == "ATTITUDE")
        assert 30 <= n <= 60, n
        assert v.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, 12345, 1000).result == M.MAV_RESULT_DENIED
        # REQUEST_DATA_STREAM is taken gracefully (EXTRA1 at 10 Hz)
        v.master.mav.request_data_stream_send(1, 1, 10, 10, 1)
        v.pump(0.15)
        n = sum(1 for m in v.pump(1.0) if m.get_type() == "ATTITUDE")
        assert 6 <= n <= 14, n
        # TIMESYNC: answered with our ts1 and the vehicle's clock in ns
        v.pump(0.05)
        sent = time.monotonic()
        v.master.mav.timesync_send(0, 123456789)
        reply = v.recv("TIMESYNC", 2.0, cond=lambda m: m.ts1 == 123456789)
        rtt = time.monotonic() - sent
        assert reply is not None and rtt < 0.5
        boot_ms = v.recv("LOCAL_POSITION_NED").time_boot_ms
        assert abs(reply.tc1 / 1e6 - boot_ms) < 500


def test_parameters() -> None:
    with sitl("--param", "WPNAV_SPEED_UP=300", "--mass-error", "0.1") as (p, v):
        v.master.param_fetch_all()
        values: dict[str, Any] = {}
        deadline_t = time.monotonic() + 5
        count = None
        while time.monotonic() < deadline_t and (count is None or len(values) < count):
            m = v.recv("PARAM_VALUE", 1.0)
            if m is not None:
                values[m.param_id] = m
                count = m.param_count
        assert count is not None and len(values) == count
        assert sorted(m.param_index for m in values.values()) == list(range(count))
        assert values["GUID_OPTIONS"].param_value == 0
        assert values["GUID_TIMEOUT"].param_value == pytest.approx(3.0)
        assert values["MOT_THST_HOVER"].param_value == pytest.approx(0.5)
        assert values["WPNAV_SPEED_UP"].param_value == pytest.approx(300)
        assert values["WPNAV_SPEED_DN"].param_value == pytest.approx(150)
        assert values["ANGLE_MAX"].param_value == 3000
        assert values["SIM_MASS_ERR"].param_value == pytest.approx(0.1)
        assert v.master.params["GUID_TIMEOUT"] == pytest.approx(3.0)  # pymavlink's own table
        # set and read back by name and by index
        assert v.set_param("GUID_TIMEOUT", 1.5).param_value == pytest.approx(1.5)
        v.master.param_fetch_one("GUID_TIMEOUT")
        assert v.recv("PARAM_VALUE", cond=lambda m: m.param_id == "GUID_TIMEOUT").param_value == 1.5
        idx = values["ANGLE_MAX"].param_index
        v.master.param_fetch_one(idx)
        assert v.recv("PARAM_VALUE", cond=lambda m: m.param_index == idx).param_id == "ANGLE_MAX"
        # integer parameters are rounded
        assert v.set_param("GUID_OPTIONS", 8.2).param_value == 8
        # NaN and out-of-range values are refused: STATUSTEXT and the unchanged value
        assert v.set_param("GUID_TIMEOUT", float("nan")).param_value == pytest.approx(1.5)
        assert v.text_matching("PARAM_SET refused: GUID_TIMEOUT") is not None
        assert v.set_param("SIM_MASS", -1.0).param_value == pytest.approx(1.0)
        # unknown names: STATUSTEXT only
        v.master.param_set_send("NO_SUCH_PARAM", 1.0)
        assert v.text_matching("unknown parameter NO_SUCH_PARAM") is not None


# ---------------------------------------------------------------------------- setpoints
def _send_raw(port: int, data: bytes) -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.sendto(data, ("127.0.0.1", port))


def test_setpoint_rejections_and_garbage() -> None:
    with sitl() as (p, v):
        v.setpoint()  # STABILIZE: ignored
        assert v.text_matching("ignored: mode STABILIZE") is not None
        assert v.set_mode(20).result == M.MAV_RESULT_ACCEPTED
        v.setpoint()  # disarmed: ignored
        assert v.text_matching("ignored: disarmed") is not None
        assert v.arm().result == M.MAV_RESULT_ACCEPTED
        v.setpoint(q=(0.9, 0.0, 0.0, 0.0))
        assert v.text_matching("rejected: quaternion not unit") is not None
        v.setpoint(type_mask=ALL_RATES_IGNORED | 64)
        assert v.text_matching("rejected: THROTTLE_IGNORE") is not None
        v.setpoint(type_mask=1)
        assert v.text_matching("rejected: body rates partly") is not None
        v.setpoint(thrust=float("nan"))
        assert v.text_matching("rejected: thrust not finite") is not None
        v.setpoint(type_mask=0, rates=(0.0, float("inf"), 0.0))  # counted; text rate-limited
        v.setpoint(target=7, thrust=1.0)  # another vehicle's: silently ignored
        # garbage from a stranger and from the ground station's own socket
        good = v.master.mav.timesync_encode(0, 42).pack(v.master.mav)
        bad_crc = bytearray(good)
        bad_crc[-1] ^= 0xFF
        for junk in (b"\x00" * 7, os.urandom(300), good[:9], bytes(bad_crc), b"\xfd\xff" + b"\x01" * 20):
            _send_raw(p.port, junk)
            v.master.port.sendto(junk, ("127.0.0.1", p.port))
        v.master.mav.timesync_send(0, 77)
        assert v.recv("TIMESYNC", cond=lambda m: m.ts1 == 77) is not None
        status = v.recv("SYS_STATUS", 2.0, cond=lambda m: m.errors_comm > 0)
        assert status is not None and status.errors_count1 >= 7
        assert v.text_matching("Bad packet") is not None
        pos = v.position()
        assert pos.z == 0.0 and pos.vz == 0.0  # never left the ground
        assert v.heartbeat().base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED


@pytest.mark.realtime
def test_thrust_as_thrust_climbs_and_holds() -> None:
    with sitl("--param", "GUID_OPTIONS=8") as (p, v):
        v.master.param_fetch_one("MOT_THST_HOVER")
        hover = v.recv("PARAM_VALUE", cond=lambda m: m.param_id == "MOT_THST_HOVER").param_value
        assert hover == pytest.approx(0.5)
        v.guided_armed()
        v.fly(0.5, thrust=hover)  # hover thrust on the ground: stays there
        assert v.position().z == pytest.approx(0.0, abs=1e-3)
        v.fly(1.0, thrust=hover + 0.1)  # 0.2 g up for 1 s
        pos = v.position()
        assert pos.z < -0.5 and pos.vz < -1.0, pos
        v.fly(0.3, thrust=hover)
        vz0 = v.position().vz
        v.fly(1.0, thrust=hover)  # no vertical acceleration at hover thrust
        p1 = v.position()
        assert p1.vz == pytest.approx(vz0, abs=0.1), (vz0, p1)
        att = v.latest["ATTITUDE"]
        assert abs(att.roll) < 0.01 and abs(att.pitch) < 0.01
        target = v.recv("ATTITUDE_TARGET")
        assert target.thrust == pytest.approx(hover, abs=1e-3)


@pytest.mark.realtime
def test_climb_rate_mode_holds_and_climbs() -> None:
    with sitl() as (p, v):
        v.guided_armed()
        v.fly(0.3, thrust=0.5)  # climb rate 0 on the ground: motors idle
        pos = v.position()
        assert pos.z == 0.0
        assert v.recv("ATTITUDE_TARGET").thrust == 0.0
        v.fly(2.5, thrust=0.75)  # (0.75 - 0.5) * 2 * 2.5 m/s = 1.25 m/s up (1 m/s^2 ramp)
        pos = v.position()
        assert pos.vz == pytest.approx(-1.25, abs=0.15), pos
        v.fly(1.8, thrust=0.5)  # hold
        p0 = v.position()
        v.fly(0.4, thrust=0.5)
        p1 = v.position()
        assert abs(p1.vz) < 0.1 and abs(p1.z - p0.z) < 0.05, (p0, p1)
        assert p1.z < -1.5


@pytest.mark.realtime
def test_failsafe_levels_and_holds_altitude() -> None:
    with sitl("--param", "GUID_TIMEOUT=1", "--param", "WPNAV_ACCEL_Z=250") as (p, v):
        v.guided_armed()
        v.fly(1.5, q=quat_from_euler(math.radians(10), 0.0, 0.0), thrust=0.75)
        pos = v.position()
        assert pos.z < -0.5 and v.latest["ATTITUDE"].roll > math.radians(8)
        text = v.text_matching("setpoint timeout", timeout=3.0)
        assert text is not None
        v.pump(1.2)
        att = v.recv("ATTITUDE")
        assert abs(att.roll) < math.radians(1) and abs(att.pitch) < math.radians(1)
        p0 = v.position()
        v.pump(0.4)
        p1 = v.position()
        assert abs(p1.vz) < 0.15 and abs(p1.z - p0.z) < 0.1, (p0, p1)
        hb = v.heartbeat()
        assert hb.custom_mode == 20 and hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED


@pytest.mark.realtime
def test_crash_detection_tilt_and_impact() -> None:
    with sitl("--param", "ANGLE_MAX=9000") as (p, v):
        v.guided_armed()
        v.fly(1.2, thrust=0.75)
        assert v.position().z < -0.5
        v.fly(0.5, q=quat_from_euler(math.radians(88), 0.0, 0.0), thrust=0.75)  # inside Assumption 1
        crash = v.text_matching("Crash:", timeout=2.0)
        assert crash is not None and crash.severity == M.MAV_SEVERITY_CRITICAL
        assert "tilt" in crash.text
        hb = v.heartbeat(cond=lambda m: m.system_status == M.MAV_STATE_CRITICAL)
        assert hb is not None and not hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
        v.master.mav.timesync_send(0, 5)  # still answering
        assert v.recv("TIMESYNC", cond=lambda m: m.ts1 == 5) is not None
        # it falls, lands disarmed; re-arm, climb, cut the thrust: impact crash
        assert v.recv("LOCAL_POSITION_NED", 5.0, cond=lambda m: m.z == 0.0) is not None
        v.forget_texts()
        v.guided_armed(("GUID_OPTIONS", 8))
        assert v.heartbeat().system_status == M.MAV_STATE_ACTIVE
        v.fly(1.0, thrust=0.65)
        assert v.position().z < -1.0
        v.setpoint(thrust=0.0)  # free fall from about 1.5 m (GUID_TIMEOUT is 3 s)
        crash = v.text_matching("Crash:", timeout=3.0)
        assert crash is not None and "impact" in crash.text, [text for _, text in v.texts]


@pytest.mark.realtime
def test_land_mode_descends_and_disarms() -> None:
    with sitl("--param", "LAND_SPEED=100", "--param", "WPNAV_ACCEL_Z=400") as (p, v):
        v.guided_armed()
        v.fly(1.5, thrust=0.75)
        assert v.set_mode(9).result == M.MAV_RESULT_ACCEPTED
        v.pump(1.0)
        pos = v.position()
        assert pos.vz == pytest.approx(1.0, abs=0.15), pos
        hb = v.heartbeat(cond=lambda m: not m.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED, timeout=8.0)
        assert hb is not None and hb.custom_mode == 9
        assert v.text_matching("Land complete") is not None
        assert v.position().z == 0.0


# ---------------------------------------------------------------------------- process behaviour
def _run(*args: str, timeout: float = 20) -> Any:
    return run_module("sitl_vehicle", *args, timeout=timeout)


@pytest.mark.parametrize("args", [
    ["--sysid", "300"],
    ["--autopilot", "inav"],  # ardupilot and px4 exist
    ["--param", "NOPE=1"],
    ["--param", "GUID_TIMEOUT=abc"],
    ["--mavlink", "tcp:127.0.0.1:5760"],
    ["--mass", "-1"],
    ["--config", "/nonexistent.toml"],
    ["--no-such-option"],
])
def test_bad_options_exit_2_with_one_line(args: list[str]) -> None:
    r = _run(*args)
    assert r.returncode == 2, r
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("sitl_vehicle: error:"), r.stderr
    assert "Traceback" not in r.stderr


def test_port_in_use_and_sigint(tmp_path: Any) -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
        r = _run("--mavlink", f"udpin:127.0.0.1:{port}")
        assert r.returncode == 2 and "port in use" in r.stderr, r.stderr
        assert "Traceback" not in r.stderr
    # a non-loopback bind works but warns
    v = start_sitl(url=f"udpin:0.0.0.0:{free_udp_port()}")
    assert any("warning" in line and "not a loopback" in line for line in v.lines)
    assert v.stop() == 0
    config = tmp_path / "v.toml"
    config.write_text('sysid = 7\nstream_rate_hz = 20\n[vehicle]\nmass_kg = 1.5\n'
                      '[params]\nGUID_OPTIONS = 8\n')
    v = start_sitl(None, "--config", str(config))
    client = MavClient(v.port)
    try:
        assert client.heartbeat(target=0).get_srcSystem() == 7
        client.master.mav.param_request_read_send(7, 1, b"GUID_OPTIONS", -1)
        assert client.recv("PARAM_VALUE").param_value == 8
        client.master.mav.param_request_read_send(7, 1, b"MOT_THST_HOVER", -1)
        hover = client.recv("PARAM_VALUE", cond=lambda m: m.param_id == "MOT_THST_HOVER").param_value
        assert hover == pytest.approx(0.75)
        # a stopped process resynchronises instead of replaying the missed steps
        v.signal(signal.SIGSTOP)
        time.sleep(0.8)
        v.signal(signal.SIGCONT)
        client.pump(0.3)
        v.signal(signal.SIGINT)
        assert v.wait(10) == 0
        _, summary = v.wait_line("sitl_vehicle: exit:", 5)
        assert "resyncs=1 " in summary, summary
    finally:
        client.close()
        v.stop()
