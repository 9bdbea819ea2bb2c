"""Nothing lost: a SIGKILLed ground station leaves readable logs; ``gcs demo`` reports a dead process.

* ``gcs fly`` is killed with SIGKILL in mid-flight: flight.tlog reads back with
  pymavlink and timeseries.csv with numpy, both up to the kill minus about a
  second (the tlog is flushed every 0.5 s, the CSV is line-buffered).  The
  vehicle, left without setpoints, applies its failsafe GUID_TIMEOUT after the
  last one and keeps flying level at its height.
* ``gcs demo``: the vehicle process is killed mid-flight; the demo stops the
  others, exits non-zero and names the dead process and the signal.
"""

from __future__ import annotations

import json
import math
import os
import signal
import time
from pathlib import Path

import numpy as np
import pytest

from gcs.protocol.setpoints import SPOOL_THRUST
from tests.support import (
    PY,
    MavClient,
    Proc,
    free_udp_port,
    processes,
    start_fly,
    start_link,
    start_sitl,
    tlog_messages,
)

pytestmark = [pytest.mark.process, pytest.mark.realtime]

GUID_TIMEOUT_S = 1.5
UPLINK_S = 0.1


def test_sigkill_mid_flight_leaves_readable_logs_and_the_vehicle_fails_safe(tmp_path: Path) -> None:
    vehicle_port, ground_port = free_udp_port(), free_udp_port()
    out = tmp_path / "fly"
    with processes() as procs:
        sitl = start_sitl(vehicle_port, "--param", f"GUID_TIMEOUT={GUID_TIMEOUT_S}")
        procs.append(sitl)
        procs.append(start_link(ground_port, vehicle_port, "--uplink-delay", str(UPLINK_S)))
        gcs = start_fly(f"udpout:127.0.0.1:{ground_port}", out, "--duration", "40")
        procs.append(gcs)
        obs = MavClient(vehicle_port, keepalive=True)
        gcs.wait_line("armed in", 30.0)
        obs.pump(6.3)
        kill_wall = time.time()
        t_kill = time.monotonic()
        os.kill(gcs.pid, signal.SIGKILL)
        assert gcs.wait(5.0) == -signal.SIGKILL
        obs.pump(GUID_TIMEOUT_S + 3.0)
        t_fs = obs.text_time("setpoint timeout", t_kill)
        hb = obs.latest["HEARTBEAT"]
        after = [(t, m) for t, m in obs.positions if t_fs is not None and t >= t_fs]
        atts = [m for t, m in obs.attitudes if t_fs is not None and t >= t_fs + 1.0]
        assert sitl.stop() == 0
    # the logs, read as they were left
    tlog = tlog_messages(out / "flight.tlog")
    setpoints = [t for t, m in tlog if m.get_type() == "SET_ATTITUDE_TARGET"]
    telemetry = [t for t, m in tlog if m.get_type() == "LOCAL_POSITION_NED"]
    data = np.genfromtxt(out / "timeseries.csv", delimiter=",", names=True)
    # the mission's first setpoint: after the idle ones and those of the motor start (thrust SPOOL_THRUST)
    flight_start = next(t for t, m in tlog if m.get_type() == "SET_ATTITUDE_TARGET"
                        and m.thrust not in (0.0, float(np.float32(SPOOL_THRUST))))
    csv_end_wall = flight_start + data["t"][-1]
    print(f"\nSIGKILL: tlog {len(tlog)} frames up to {kill_wall - max(setpoints):.3f} s before the kill, "
          f"CSV {len(data)} rows up to {kill_wall - csv_end_wall:.3f} s before it; failsafe "
          f"{(t_fs or math.nan) - t_kill:.3f} s after the kill")
    assert len(setpoints) > 500 and len(telemetry) > 500
    assert 0 <= kill_wall - max(setpoints) < 1.0
    assert 0 <= kill_wall - max(telemetry) < 1.0
    assert len(data) > 500 and np.isfinite(data["x"]).all()
    assert -0.3 < kill_wall - csv_end_wall < 1.0
    assert not (out / "summary.json").exists()  # killed: no summary, but the records are whole
    # the vehicle: failsafe GUID_TIMEOUT after the last setpoint (which left up to a tick before the kill)
    assert t_fs is not None, obs.texts
    assert UPLINK_S + GUID_TIMEOUT_S - 0.15 < t_fs - t_kill < UPLINK_S + GUID_TIMEOUT_S + 0.4, t_fs - t_kill
    assert max(max(abs(m.roll), abs(m.pitch)) for m in atts) < math.radians(1.0)
    z0 = after[0][1].z
    assert max(abs(m.z - z0) for _, m in after) < 0.3
    assert hb.custom_mode == 20 and hb.base_mode & 128


def _children(pid: int) -> dict[int, str]:
    """Child processes of ``pid`` and their command lines."""
    out = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
            ppid = int(stat.rsplit(")", 1)[1].split()[1])
            if ppid == pid:
                out[int(entry.name)] = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode()
        except (OSError, ValueError, IndexError):
            continue
    return out


def test_demo_stops_everything_when_the_vehicle_dies(tmp_path: Path) -> None:
    out = tmp_path / "demo"
    demo = Proc([PY, "-m", "gcs", "demo", "--duration", "40", "--no-offline", "--quiet", "--out", str(out)],
                name="gcs demo")
    try:
        deadline = time.monotonic() + 40
        series = out / "timeseries.csv"
        while time.monotonic() < deadline:  # 4 s into the mission (one CSV row per tick)
            if series.exists() and series.read_text().count("\n") > 400:
                break
            time.sleep(0.2)
        else:
            raise AssertionError("the demo never got airborne")
        kids = _children(demo.pid)
        vehicle = [pid for pid, cmd in kids.items() if "sitl_vehicle" in cmd]
        assert len(vehicle) == 1, kids
        t_kill = time.monotonic()
        os.kill(vehicle[0], signal.SIGKILL)
        demo.wait(30)
        took = time.monotonic() - t_kill
    finally:
        demo.kill()
    stderr = demo.text()  # (stdout merged)
    print(f"\ndemo exited {demo.returncode} {took:.1f} s after the kill: "
          f"{[ln for ln in stderr.splitlines() if 'demo:' in ln]}")
    assert demo.returncode == 4
    assert "sitl_vehicle was killed by SIGKILL" in stderr and "stopping the others" in stderr
    assert "Traceback" not in stderr
    assert took < 15.0
    # the ground station was stopped (SIGTERM), not killed: it handed over to LAND and wrote its summary
    summary = json.loads((out / "summary.json").read_text())
    assert summary["failure"] == "interrupted by SIGTERM" and summary["ended"].startswith("LAND requested")
    assert not any(os.path.exists(f"/proc/{pid}") and "zombie" not in Path(f"/proc/{pid}/status").read_text()
                   for pid in kids), "a child outlived the demo"
