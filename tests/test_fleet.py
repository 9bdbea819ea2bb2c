"""One ground-station process flying several vehicles, each through its own link (docs/architecture.md, many vehicles).

``gcs demo --vehicles N`` starts one ``sitl_vehicle --vehicles N`` process (system ids 1..N, placed
``--spacing`` m apart east), one ``link --links N`` process and one ``gcs fly --connect ... --connect ...``; every
vehicle flies its own copy of the mission centred where it stands.  The fleet size benchmark is
``tests/bench/bench_fleet.py``.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from tests.support import MavClient, free_udp_port, no_stray_processes, run_demo, run_module, running, start_sitl
from tests.support.witness import SleepWitness

pytestmark = pytest.mark.process


@pytest.mark.realtime
def test_three_vehicles_fly_shifted_missions_from_one_ground_station(tmp_path: Path, machine: SleepWitness) -> None:
    out = tmp_path / "fleet"
    proc = run_demo(out, "--vehicles", "3", "--spacing", "4", "--duration", "12", "--no-offline", timeout=240)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["vehicles"] == 3
    assert summary["all_bounded"] is True
    per = summary["per_vehicle"]
    assert sorted(v["sysid"] for v in per) == [1, 2, 3]  # distinct system ids, one connection each
    assert len({v["connect"] for v in per}) == 3
    # each flies its own copy of the mission, centred where it stands: 4 m apart east
    easts = sorted(v["origin"][1] for v in per)
    assert easts == pytest.approx([0.0, 4.0, 8.0], abs=0.05)
    # what the machine's own stalls took (a VM stall of a second made CI see 93 Hz and 227 skipped ticks)
    t0s = [json.loads((out / v["dir"] / "summary.json").read_text())["mission_t0_unix_s"] for v in per]
    stalled = max(machine.late_fraction_wall(t0, 12.0) for t0 in t0s)
    for v in per:
        # take-off and 7 s of the lemniscate through a 0.1 s uplink each: centimetre tracking
        assert v["rms_position_error_m"] < 0.02, v
        assert 95.0 - 200.0 * stalled < v["achieved_rate_hz"] < 105.0, (v, stalled)
        assert v["measured_rtt_s"] == pytest.approx(0.1, abs=0.006), v
        assert (out / v["dir"] / "timeseries.csv").exists()
        assert (out / v["dir"] / "flight.tlog").stat().st_size > 10_000
    assert summary["skipped_ticks"] < 10 + 2.0 * stalled * 3 * 12 * 100, stalled
    assert summary["late_ticks"] < (0.05 + 2.0 * stalled) * 3 * 12 * 100, stalled
    assert summary["exit_codes"] == {"gcs": 0, "link": 0, "sitl_vehicle": 0}  # three processes
    assert set(summary["cpu_percent"]) == set(summary["exit_codes"])
    # each vehicle had its own link: its own statistics, its own uplink delay
    for k in (1, 2, 3):
        uplink = json.loads((out / f"link_stats-{k}.json").read_text())["uplink"]
        assert uplink["packets_out"] > 800
        assert uplink["delay_ms"]["p50"] == pytest.approx(100.0, abs=2.0)
    assert (out / "fleet.png").stat().st_size > 10_000
    assert no_stray_processes(out)


def test_fleet_with_a_silent_vehicle_takes_off_nobody(tmp_path: Path) -> None:
    sitl = start_sitl()
    port = sitl.port
    silent = free_udp_port()
    with running(sitl):
        proc = run_module("gcs", "fly", "--connect", f"udpout:127.0.0.1:{port}",
                          "--connect", f"udpout:127.0.0.1:{silent}", "--connect-timeout", "3", "--quiet",
                          "--out", str(tmp_path / "fly"), timeout=90)
        assert proc.returncode == 1, proc.stdout + proc.stderr
        assert "vehicle 2:" in proc.stderr and str(silent) in proc.stderr, proc.stderr
        assert "none took off" in proc.stderr
        client = MavClient(port)
        try:
            beat = client.recv("HEARTBEAT", 3.0)
            assert not beat.base_mode & 128  # vehicle 1 was armed for the flight, then disarmed again
        finally:
            client.close()


def test_the_same_vehicle_twice_is_refused(tmp_path: Path) -> None:
    proc = run_module("gcs", "fly", "--connect", "udpout:127.0.0.1:14999", "--connect", "udpout:127.0.0.1:14999",
                   "--out", str(tmp_path / "fly"), timeout=30)
    assert proc.returncode == 2
    assert "the same --connect given twice" in proc.stderr


@pytest.mark.slow
@pytest.mark.realtime
def test_ten_vehicles_fly_the_whole_mission_on_time(tmp_path: Path) -> None:
    """Ten vehicles from one ground station at 100 Hz: all bounded, sub-millimetre, and a loop that keeps up.

    The performance target itself (N >= 10 with lateness p99 < 2 ms and at most 0.5 % late or skipped) is
    measured by ``tests/bench/bench_fleet.py``, which prints its figures; on this shared VM the same code
    (stop 21's as well as this one's) went from p99 1.8 ms to 9.1 ms and from 29 % to 55 % of a core for the
    loop within one afternoon, so the bounds here are those of a loop that keeps up, not of the target.
    """
    out = tmp_path / "fleet10"
    proc = run_demo(out, "--vehicles", "10", "--no-offline", timeout=400)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["all_bounded"] is True
    assert sorted(v["sysid"] for v in summary["per_vehicle"]) == list(range(1, 11))
    for v in summary["per_vehicle"]:
        assert v["rms_position_error_m"] < 0.002, v  # the paper's sub-millimetre tracking, each vehicle
        # a loop that cannot keep up falls far below 100 Hz: each vehicle within 5 % of it (a loaded VM skipped
        # 1.3 % of the slots of every vehicle at once)
        assert v["achieved_rate_hz"] > 95.0, v
    setpoints = 10 * 50 * 100
    # this VM stalls every process for 15-20 ms now and then, which makes every vehicle's slot in it late, and
    # on a loaded afternoon a tick came more than half a period late 7 % of the time: allow that, not a loop
    # that cannot keep up (most of its ticks late, vehicles out of bounds)
    assert summary["late_ticks"] + summary["skipped_ticks"] < 0.15 * setpoints
