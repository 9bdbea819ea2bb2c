"""``link --monitor``: a second ground station watches the downlink; its commands are dropped unless allowed.

A datagram test with plain sockets checks the copy (each release to the ground, delayed, also goes to the
monitor) and the command rule; a flight test connects MAVProxy to ``link --monitor`` while ``gcs fly``
flies ``sitl_vehicle`` through the same link, and reads the vehicle's mode and position from MAVProxy.
"""

from __future__ import annotations

import re
import socket
import subprocess
import time
from pathlib import Path

import pytest

from tests.support import PY, Proc, free_udp_port, running, start_fly, start_link, start_sitl, udp_socket

pytestmark = pytest.mark.process


def _recv(sock: socket.socket, timeout: float) -> bytes | None:
    sock.settimeout(timeout)
    try:
        return sock.recvfrom(65535)[0]
    except TimeoutError:
        return None


@pytest.mark.parametrize("commands", [False, True])
def test_monitor_gets_the_delayed_downlink_and_commands_follow_the_rule(tmp_path: Path, commands: bool) -> None:
    vehicle, monitor = udp_socket(), udp_socket()
    ground = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    ground.bind(("127.0.0.1", 0))
    ground_port = free_udp_port()
    stats = tmp_path / "stats.json"
    link = start_link(ground_port, vehicle.getsockname()[1], "--downlink-delay", "0.2",
                      "--monitor", f"udpout:127.0.0.1:{monitor.getsockname()[1]}", "--stats-json", str(stats),
                      *(["--monitor-commands"] if commands else []))
    link.stats_json = stats
    with running(link):
        assert "monitor udpout:127.0.0.1:" in link.lines[0]
        ground.sendto(b"hello vehicle", ("127.0.0.1", ground_port))  # the ground's first datagram: learned
        vehicle.settimeout(2.0)
        data, link_vehicle_side = vehicle.recvfrom(65535)
        assert data == b"hello vehicle"
        vehicle.sendto(b"telemetry", link_vehicle_side)
        sent = time.monotonic()
        assert _recv(ground, 2.0) == b"telemetry"
        monitor.settimeout(2.0)
        got, link_monitor_side = monitor.recvfrom(65535)
        arrived = time.monotonic() - sent
        assert got == b"telemetry"
        assert 0.18 < arrived < 1.0  # delayed like the ground's copy
        # the monitor answers the address its copies come from
        monitor.sendto(b"monitor command", link_monitor_side)
        assert _recv(vehicle, 1.0) == (b"monitor command" if commands else None)
        doc = link.stop_clean()
    mon = doc["monitor"]
    assert mon["packets_out"] == 1 and mon["send_errors"] == 0
    assert mon["commands_forwarded" if commands else "commands_dropped"] == 1
    assert mon["commands_dropped" if commands else "commands_forwarded"] == 0
    assert doc["config"]["monitor"].startswith("udpout:127.0.0.1:")
    for s in (vehicle, monitor, ground):
        s.close()


def test_monitor_without_monitor_is_an_error() -> None:
    out = subprocess.run([PY, "-m", "link", "--monitor-commands"], capture_output=True, text=True, timeout=30)
    assert out.returncode == 2 and out.stderr.count("\n") == 1 and "--monitor-commands needs --monitor" in out.stderr


@pytest.mark.realtime
def test_mavproxy_on_the_monitor_shows_mode_and_position_during_a_flight(tmp_path: Path) -> None:
    pytest.importorskip("MAVProxy", reason="MAVProxy not installed (pip install '.[test]')")
    sitl = start_sitl(autopilot="ardupilot")
    ground_port, monitor_port = free_udp_port(), free_udp_port()
    stats = tmp_path / "link.json"
    link = start_link(ground_port, sitl.port, "--uplink-delay", "0.1", "--stats-json", str(stats),
                      "--monitor", f"udpout:127.0.0.1:{monitor_port}")
    link.stats_json = stats
    mavproxy = Proc(
        [PY, "-m", "MAVProxy.mavproxy", "--master", f"udpin:127.0.0.1:{monitor_port}", "--no-state",
         "--default-modules", "mode,misc", "--state-basedir", str(tmp_path), "--logfile", str(tmp_path / "mav.tlog")],
        cwd=tmp_path, env={"HOME": str(tmp_path)}, stdin=subprocess.PIPE,
    )
    out = tmp_path / "fly"
    with running(sitl, link, mavproxy):
        # (the vehicle talks once the ground station has: the link's vehicle side sends first)
        fly = start_fly(f"udpout:127.0.0.1:{ground_port}", out, "--duration", "14", "--quiet")
        with running(fly):
            mavproxy.wait_for("online system 1", 40.0)  # it hears the vehicle through the monitor copy
            mavproxy.wait_for(lambda ln: "GUIDED_NOGPS" in ln, 40.0)  # the mode the ground station set
            mavproxy.wait_for(lambda ln: "ARMED" in ln, 20.0)
            z = _poll_altitude(mavproxy, lambda z: z < -0.7, 30.0)  # airborne: eq. (17) hovers at z = -1 m
            assert z < -0.7
            assert fly.wait(120.0) == 0, fly.text()
        mavproxy.send_line("status HEARTBEAT")
        doc = link.stop_clean()
        mavproxy.send_line("exit")
        mavproxy.stop(10.0)
    mon = doc["monitor"]
    # every downlink release went to the monitor too; what MAVProxy sent was dropped, never reached the vehicle
    assert mon["packets_out"] >= doc["downlink"]["packets_out"] > 1000
    assert mon["commands_dropped"] > 0 and mon["commands_forwarded"] == 0
    assert sitl.returncode == 0, sitl.text()


def _poll_altitude(mavproxy: Proc, ok, timeout: float) -> float:  # noqa: ANN001
    """Ask MAVProxy for its last LOCAL_POSITION_NED until ``ok(z)``; return z [m] (NED)."""
    pattern = re.compile(r"LOCAL_POSITION_NED.*?\bz\s*:\s*(-?[\d.]+)")
    end = time.monotonic() + timeout
    z = 0.0
    while time.monotonic() < end:
        mavproxy.send_line("status LOCAL_POSITION_NED")
        time.sleep(0.5)
        found = [pattern.search(ln) for ln in mavproxy.lines if "LOCAL_POSITION_NED" in ln]
        found = [m for m in found if m]
        if found:
            z = float(found[-1].group(1))
            if ok(z):
                return z
    return z
