"""``gcs fly`` behind a real MAVProxy: the router's own stream requests do not go unnoticed.

sitl_vehicle -> MAVProxy (its default ``--streamrate 4``: REQUEST_DATA_STREAM for every stream at 4 Hz when
it connects and every 15 s) -> link (0.1 s uplink) -> ``gcs fly``. The ground station must keep its 100 Hz
ATTITUDE and LOCAL_POSITION_NED by re-asserting SET_MESSAGE_INTERVAL and fly as without MAVProxy, or end
the mission naming the rate; never report a flight on cut streams as fine.
"""

from __future__ import annotations

import importlib.util
import json
import os
import socket
import subprocess
import threading
from pathlib import Path

import pytest

from tests.support import PY, ROOT, Proc, free_udp_port, running, start_link, start_sitl

pytestmark = [
    pytest.mark.process,
    pytest.mark.realtime,
    pytest.mark.skipif(importlib.util.find_spec("MAVProxy") is None,
                       reason="MAVProxy not installed (pip install MAVProxy): mavproxy.py is the router under test"),
]

MISSION_S = 20.0  # covers one of MAVProxy's 15 s stream requests after the ground's own (at mission time 7-11 s)


def start_mavproxy(tmp_path: Path, master_port: int, out_port: int, interactive: bool = False) -> Proc:
    """MAVProxy between a udpout vehicle and a udpin output, both on 127.0.0.1, its files in ``tmp_path``.

    ``interactive``: commands on stdin (its ``--daemon``/``--non-interactive`` modes read none).
    """
    argv = [PY, "-m", "MAVProxy.mavproxy", "--master", f"udpin:127.0.0.1:{master_port}",
            "--out", f"udpin:127.0.0.1:{out_port}", "--state-basedir", str(tmp_path),
            "--logfile", str(tmp_path / "mavproxy.tlog")]
    if not interactive:
        argv += ["--daemon", "--non-interactive"]
    return Proc(argv, cwd=tmp_path, env={"HOME": str(tmp_path)},
                stdin=subprocess.PIPE if interactive else subprocess.DEVNULL)


def fly(ground_port: int, out: Path, *extra: str) -> subprocess.CompletedProcess:
    """``gcs fly`` through the link's ground port, results into ``out``."""
    return subprocess.run(
        [PY, "-m", "gcs", "fly", "--connect", f"udpout:127.0.0.1:{ground_port}", "--duration", str(MISSION_S),
         "--out", str(out), "--quiet", *extra],
        cwd=ROOT, capture_output=True, text=True, timeout=MISSION_S + 120,
    )


def bound_addresses(pid: int) -> list[tuple[str, int]]:
    """(address, port) of every UDP and TCP socket the process has bound (Linux /proc)."""
    inodes = set()
    for fd in Path(f"/proc/{pid}/fd").iterdir():
        try:
            target = os.readlink(fd)
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(target[8:-1])
    found = []
    for table in ("udp", "tcp", "udp6", "tcp6"):
        path = Path(f"/proc/net/{table}")
        if not path.exists():
            continue
        for line in path.read_text().splitlines()[1:]:
            fields = line.split()
            if fields[9] not in inodes:
                continue
            hex_addr, hex_port = fields[1].split(":")
            if len(hex_addr) == 8:
                addr = socket.inet_ntoa(bytes.fromhex(hex_addr)[::-1])
            else:
                addr = "ipv6:" + hex_addr
            found.append((addr, int(hex_port, 16)))
    return found


@pytest.mark.skipif(not Path("/proc/self/fd").exists(), reason="needs Linux /proc to check MAVProxy's sockets")
def test_gcs_keeps_its_streams_behind_mavproxy(tmp_path: Path) -> None:
    router_in, router_out, ground = free_udp_port(), free_udp_port(), free_udp_port()
    sitl = start_sitl(url=f"udpout:127.0.0.1:{router_in}")
    mavproxy = start_mavproxy(tmp_path, router_in, router_out)
    link = start_link(ground, router_out, "--uplink-delay", "0.1", "--downlink-delay", "0")
    out = tmp_path / "fly"
    with running(sitl, mavproxy, link):
        mavproxy.wait_for("online system 1", 40.0)
        # the router listens on loopback only: its master and its output, nothing else
        addresses = bound_addresses(mavproxy.proc.pid)
        assert addresses and all(a == "127.0.0.1" for a, _ in addresses), addresses
        assert {("127.0.0.1", router_in), ("127.0.0.1", router_out)} <= set(addresses), addresses
        flown = fly(ground, out)
    summary = json.loads((out / "summary.json").read_text())
    watch = summary["telemetry_rate"]
    print(flown.stderr[-2000:], json.dumps(watch), summary["failure"])
    # MAVProxy's requests reached the vehicle during the mission and the ground answered every one of them
    assert watch["reasserted"] >= 1 and watch["drops"], watch
    assert watch["min_hz"] == 50.0 and watch["requested_hz"] == 100.0
    if flown.returncode == 0:  # kept its streams: every drop recovered within the grace, and the flight bounded
        assert summary["bounded"] is True, summary["failure"]
        assert all(d["recovered_at_s"] - d["at_s"] < watch["grace_s"] if d["recovered_at_s"] is not None
                   else d["at_s"] > MISSION_S - watch["grace_s"]  # (a drop in the last seconds may end with it)
                   for d in watch["drops"]), watch
        if watch["drops"][-1]["recovered_at_s"] is not None:  # (else MAVProxy's last request came at the end)
            assert watch["last_hz"]["ATTITUDE"] >= 50.0 and watch["last_hz"]["LOCAL_POSITION_NED"] >= 50.0
        assert summary["counts"]["LOCAL_POSITION_NED"] >= 0.8 * 100.0 * MISSION_S  # not 4 Hz
        assert summary["ended"] in ("landed", "LAND mode")
    else:  # or it gave up on the rate, said so and landed
        assert not summary["failure"].startswith("telemetry lost"), (
            f"the telemetry stopped altogether ({summary['failure']}; the machine was overloaded?): reported as "
            "failed, but not the router case this test is about")
        assert flown.returncode == 3, flown.stderr[-2000:]
        assert summary["bounded"] is False and "telemetry rate too low" in summary["failure"], summary["failure"]
        assert " Hz" in summary["failure"] and summary["ended"] in ("landed", "LAND mode")
    # MAVProxy wrote its files into tmp_path only
    assert (tmp_path / "mavproxy.tlog").exists()


def test_a_router_that_keeps_cutting_the_streams_ends_the_mission(tmp_path: Path) -> None:
    """MAVProxy told twice a second to change its stream rate (4 or 5 Hz) sends REQUEST_DATA_STREAM each time:
    the ground's re-assertions do not hold, and 3 s after the first it ends the mission naming the rate
    and lands, exit 3."""
    router_in, router_out, ground = free_udp_port(), free_udp_port(), free_udp_port()
    sitl = start_sitl(url=f"udpout:127.0.0.1:{router_in}")
    mavproxy = start_mavproxy(tmp_path, router_in, router_out, interactive=True)
    link = start_link(ground, router_out, "--uplink-delay", "0.1", "--downlink-delay", "0")
    out = tmp_path / "fly"
    done = threading.Event()

    def keep_cutting() -> None:
        rate = 4
        while not done.wait(0.5):
            rate = 9 - rate  # 4, 5, 4, ...: a new setting is sent at once
            mavproxy.send_line(f"set streamrate {rate}")

    with running(sitl, mavproxy, link):
        mavproxy.wait_for("online system 1", 40.0)
        cutter = threading.Thread(target=keep_cutting, daemon=True)
        cutter.start()
        try:
            flown = fly(ground, out)
        finally:
            done.set()
            cutter.join(5)
    summary = json.loads((out / "summary.json").read_text())
    watch = summary["telemetry_rate"]
    print(flown.stderr[-2000:], json.dumps(watch), summary["failure"], summary["ended"])
    assert flown.returncode == 3, flown.stderr[-2000:]
    assert summary["bounded"] is False
    failure = summary["failure"]
    assert failure.startswith("telemetry rate too low: ATTITUDE "), failure
    assert "LOCAL_POSITION_NED" in failure and "below 50 Hz (requested 100 Hz)" in failure, failure
    assert watch["reasserted"] >= 3 and summary["diverged_at_s"] < MISSION_S - 3.0
    assert summary["ended"] in ("landed", "LAND mode"), summary["ended"]
    assert "telemetry rate too low" in flown.stdout + flown.stderr
