"""Real ground-station software against the SITL: MAVProxy (ArduPilot flavour) and MAVSDK (PX4 flavour).

* MAVProxy (PyPI ``MAVProxy``) runs as a subprocess with its commands on
  stdin (its ``--daemon``/``--non-interactive`` modes read no stdin, so it
  runs interactively on a pipe).  It connects on HEARTBEAT, asks for streams,
  tries MAVFTP first (the vehicle NAKs) and falls back to PARAM_REQUEST_LIST;
  its ``mode``, ``arm throttle`` and ``param set`` commands are checked from
  the vehicle's side with a separate pymavlink endpoint.
* MAVSDK-Python (PyPI ``mavsdk`` >= 4: the native MAVSDK library, no
  separate mavsdk_server) runs in a child process (this file as a script),
  so a crash or a hang of the native library cannot take pytest with it:
  connect, position and attitude telemetry, arm, ``set_attitude`` then
  ``Offboard.start()``, climb with thrust above hover, attitude following,
  ``Offboard.stop()`` (Hold) and ``Action.land()`` -- directly and through
  the link with 0.1 s each way.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.support import (
    PY,
    M,
    MavClient,
    Proc,
    free_udp_port,
    run_module,
    running,
    start_link,
    start_sitl,
)

pytestmark = pytest.mark.process

MAVSDK_TIMEOUT_S = 60.0


# ---------------------------------------------------------------------------- MAVProxy
def test_mavproxy_connects_fetches_parameters_and_commands_take_effect(tmp_path: Path) -> None:
    pytest.importorskip("MAVProxy", reason="MAVProxy not installed (pip install '.[test]')")
    sitl = start_sitl(autopilot="ardupilot")
    url, port = sitl.url, sitl.port
    mavproxy = Proc(
        [
            PY,
            "-m",
            "MAVProxy.mavproxy",
            "--master",
            f"udpout:127.0.0.1:{port}",
            "--no-state",
            "--default-modules",
            "ftp,param,mode,arm,cmdlong,misc",
        ],
        cwd=tmp_path,
        env={"HOME": str(tmp_path)},
        stdin=subprocess.PIPE,
    )
    with running(sitl, mavproxy):
        mavproxy.wait_for("online system 1", 40.0)
        mavproxy.wait_for(lambda ln: "Received" in ln and "parameters" in ln, 30.0)
        received = [ln for ln in mavproxy.lines if "Received" in ln and "parameters" in ln][-1]
        assert "(ftp)" not in received  # the FTP NAK made it fall back to PARAM_REQUEST_LIST
        observer = MavClient(url)
        count = None
        observer.master.mav.param_request_list_send(1, 1)
        msg = observer.recv("PARAM_VALUE", 3.0)
        count = msg.param_count
        assert f"Received {count} parameters" in received
        assert any("STABILIZE" in ln for ln in mavproxy.lines)  # the mode it shows
        mavproxy.send_line("param show GUID_TIMEOUT")
        mavproxy.wait_for(lambda ln: "GUID_TIMEOUT" in ln and "3.0" in ln, 10.0)
        mavproxy.send_line("mode GUIDED_NOGPS")
        mavproxy.wait_for("Mode GUIDED_NOGPS", 10.0)
        hb = observer.heartbeat(lambda m: m.custom_mode == 20)
        assert hb is not None and not hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
        mavproxy.send_line("arm throttle")
        mavproxy.wait_for("ARMED", 10.0)
        assert observer.heartbeat(lambda m: m.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED) is not None
        mavproxy.send_line("param set GUID_TIMEOUT 2.5")
        end = time.monotonic() + 10.0
        value = None
        while time.monotonic() < end and value != pytest.approx(2.5):
            value = observer.param("GUID_TIMEOUT", 1.0)
        assert value == pytest.approx(2.5)
        mavproxy.send_line("disarm")
        mavproxy.wait_for("DISARMED", 10.0)
        observer.close()
    assert sitl.returncode == 0, sitl.text()


# ---------------------------------------------------------------------------- MAVSDK
def _mavsdk_scenario(connection_url: str) -> dict:
    """Run in a child process: MAVSDK against a PX4-flavoured vehicle; returns what it saw."""
    from mavsdk import ComponentType, Configuration, Mavsdk
    from mavsdk.plugins.action import Action
    from mavsdk.plugins.offboard import Attitude, Offboard
    from mavsdk.plugins.telemetry import FlightMode, Telemetry

    out: dict = {"version": None}

    def wait(pred, timeout: float) -> bool:  # noqa: ANN001
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if pred():
                return True
            time.sleep(0.05)
        return False

    m = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    try:
        out["version"] = m.version()
        out["connection"] = int(m.add_any_connection(connection_url))
        system = m.first_autopilot(15.0)
        out["discovered"] = system is not None
        if system is None:
            return out
        tel, action, offboard = Telemetry(system), Action(system), Offboard(system)
        out["position_ok"] = wait(lambda: abs(tel.position().latitude_deg - 47.397742) < 1e-4, 10.0)
        pos = tel.position()
        out["position"] = [pos.latitude_deg, pos.longitude_deg, pos.absolute_altitude_m, pos.relative_altitude_m]
        att = tel.attitude_euler()
        out["attitude"] = [att.roll_deg, att.pitch_deg, att.yaw_deg]
        out["mode_before"] = FlightMode(tel.flight_mode()).name
        action.arm()
        out["armed"] = wait(tel.armed, 5.0)
        # MAVSDK's documented sequence (its offboard_attitude example): one initial setpoint, then start() at once
        offboard.set_attitude(Attitude(0.0, 0.0, 0.0, 0.0))
        offboard.start()
        out["offboard"] = wait(lambda: FlightMode(tel.flight_mode()) == FlightMode.OFFBOARD, 5.0)
        alt0 = tel.position().relative_altitude_m
        offboard.set_attitude(Attitude(0.0, 0.0, 0.0, 0.62))  # above hover (MPC_THR_HOVER 0.5): climbs
        time.sleep(1.0)
        out["climb_m"] = tel.position().relative_altitude_m - alt0
        offboard.set_attitude(Attitude(0.0, 0.0, 0.0, 0.38))  # as far below: the climb stops
        time.sleep(1.0)
        offboard.set_attitude(Attitude(0.0, 0.0, 0.0, 0.5))
        roll = 10.0
        offboard.set_attitude(Attitude(roll, 0.0, 0.0, 0.5 / math.cos(math.radians(roll))))
        time.sleep(0.8)
        out["roll_followed_deg"] = tel.attitude_euler().roll_deg
        offboard.set_attitude(Attitude(-roll, 0.0, 0.0, 0.5 / math.cos(math.radians(roll))))
        time.sleep(0.8)
        offboard.set_attitude(Attitude(0.0, 0.0, 0.0, 0.5))
        time.sleep(0.3)
        offboard.stop()  # MAVSDK: Hold mode
        out["hold"] = wait(lambda: FlightMode(tel.flight_mode()) == FlightMode.HOLD, 5.0)
        action.land()
        out["land_mode"] = wait(lambda: FlightMode(tel.flight_mode()) == FlightMode.LAND, 5.0)
        out["disarmed_after_landing"] = wait(lambda: not tel.armed(), 20.0)
        out["landed_state"] = int(tel.landed_state())
    finally:
        m.destroy()
    return out


def _run_mavsdk(connection_url: str) -> dict:
    proc = run_module("tests.test_interop_clients", "mavsdk", connection_url, timeout=MAVSDK_TIMEOUT_S)
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
    assert proc.returncode == 0 and lines, proc.stdout[-3000:] + proc.stderr[-3000:]
    return json.loads(lines[-1][len("RESULT ") :])


def _mavsdk_runs() -> str | None:
    """None if MAVSDK's native library loads here, else the reason it cannot."""
    try:
        proc = subprocess.run(
            [
                PY,
                "-c",
                "from mavsdk import Mavsdk, Configuration, ComponentType; "
                "Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))"
                ".destroy()",
            ],
            capture_output=True,
            text=True,
            timeout=30,
        )
    except subprocess.TimeoutExpired:
        return "MAVSDK's native library hangs on this machine"
    if proc.returncode != 0:
        return f"MAVSDK cannot run on this machine: {(proc.stderr.strip().splitlines() or ['?'])[-1]}"
    return None


def _check_mavsdk(result: dict) -> None:
    assert result["discovered"], result
    assert result["position_ok"], result
    lat, lon, alt, rel = result["position"]
    assert lat == pytest.approx(47.397742, abs=1e-5) and lon == pytest.approx(8.545594, abs=1e-5)
    assert alt == pytest.approx(488.0, abs=0.1) and rel == pytest.approx(0.0, abs=0.05)
    assert result["attitude"] == pytest.approx([0.0, 0.0, 0.0], abs=0.5)
    assert result["mode_before"] == "HOLD"
    assert result["armed"] and result["offboard"], result
    assert result["climb_m"] > 0.6, result  # 0.62 vs hover 0.5: 0.24 g for 1 s, ~1.2 m
    assert result["roll_followed_deg"] == pytest.approx(10.0, abs=2.5), result
    assert result["hold"] and result["land_mode"] and result["disarmed_after_landing"], result
    assert result["landed_state"] == 1  # ON_GROUND (EXTENDED_SYS_STATE)


@pytest.mark.realtime
def test_mavsdk_offboard_attitude_against_px4_flavour() -> None:
    pytest.importorskip("mavsdk", reason="mavsdk not installed (pip install '.[test]')")
    reason = _mavsdk_runs()
    if reason:
        pytest.skip(reason)
    sitl = start_sitl(None, "--param", "COM_DISARM_LAND=0.5", "--param", "MPC_LAND_SPEED=1.5", autopilot="px4")
    url = sitl.url
    with running(sitl):
        result = _run_mavsdk(url.replace("udpin:", "udpout://"))
    _check_mavsdk(result)
    assert sitl.returncode == 0, sitl.text()


@pytest.mark.realtime
def test_mavsdk_through_the_link_with_0_1_s_each_way() -> None:
    pytest.importorskip("mavsdk", reason="mavsdk not installed (pip install '.[test]')")
    reason = _mavsdk_runs()
    if reason:
        pytest.skip(reason)
    vehicle_port, ground_port = free_udp_port(), free_udp_port()
    sitl = start_sitl(
        vehicle_port, "--param", "COM_DISARM_LAND=0.5", "--param", "MPC_LAND_SPEED=1.5", autopilot="px4"
    )
    link = start_link(ground_port, vehicle_port, "--uplink-delay", "0.1", "--downlink-delay", "0.1")
    with running(sitl, link):
        result = _run_mavsdk(f"udpout://127.0.0.1:{ground_port}")
    _check_mavsdk(result)
    assert sitl.returncode == 0 and link.returncode == 0, sitl.text() + link.text()


if __name__ == "__main__" and len(sys.argv) == 3 and sys.argv[1] == "mavsdk":
    os.environ.setdefault("MAVLINK20", "1")
    print("RESULT " + json.dumps(_mavsdk_scenario(sys.argv[2])), flush=True)
