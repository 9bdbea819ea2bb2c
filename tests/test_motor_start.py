"""The take-off waits for ArduCopter's motors (``gcs.flight.mission.wait_for_motors``).

ArduCopter gives no thrust for 2 s after arming (ARMING_DELAY_SEC) and then spools up for
MOT_SPOOL_TIME; its recorded flights and ArduPilot's own SITL left the ground 1.6-2.2 s into a mission
started at arming, and the thrust the climbing reference had built up by then threw the vehicle
0.3 m (τ = 0.1 s) to 0.4 m (τ = 0.2 s) past it.  The emulator reproduces that motor start
(SIM_ARM_DELAY); the ground station, through the link, must start its mission only once the motors
run and take off without the jump.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from tests.support import free_udp_port, processes, start_fly, start_link, start_sitl

pytestmark = [pytest.mark.process, pytest.mark.realtime]


def test_take_off_starts_when_arducopters_motors_run(tmp_path: Path) -> None:
    vehicle_port, ground_port = free_udp_port(), free_udp_port()
    out = tmp_path / "takeoff"
    with processes() as procs:
        sitl = start_sitl(vehicle_port, "--param", "SIM_ARM_DELAY=2", "--param", "MOT_SPOOL_TIME=0.5")
        link = start_link(ground_port, vehicle_port, "--uplink-delay", "0.2")
        gcs = start_fly(f"udpout:127.0.0.1:{ground_port}", out, "--tau", "0.2", "--duration", "7", "--quiet")
        procs.extend([sitl, link, gcs])
        assert gcs.wait(90.0) == 0, gcs.text()[-2000:]
        assert sitl.stop() == 0 and link.stop() == 0
    summary = json.loads((out / "summary.json").read_text())
    start = summary["motor_start"]
    # the land detector's report, not the fallback: 2 s + 0.5 s after the arm ACK, seen at 4 Hz
    assert start["land_detector_cleared"] is True, start
    assert 1.9 < start["waited_s"] < 3.0, start
    data = np.genfromtxt(out / "timeseries.csv", delimiter=",", names=True)
    t, above = data["t"], data["z_d"] - data["z"]  # NED: > 0 is the vehicle above its reference
    take_off = t < 6.0
    # the take-off (0.5-4.5 s, 1 m): no jump past the reference, no lag behind it
    assert above[take_off].max() < 0.05, above[take_off].max()
    assert above[take_off].min() > -0.10, above[take_off].min()
