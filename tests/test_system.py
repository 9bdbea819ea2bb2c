"""The three programs as real processes on 127.0.0.1: vehicle, link, ground station.

``gcs demo`` starts ``sitl_vehicle``, ``link`` and ``gcs fly`` as separate OS
processes, flies, shuts them down and compares with the offline simulation.
The default run flies a shortened mission (take-off and the first seconds
of the lemniscate); the full 50 s missions are marked slow (CI runs them).
"""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from tests.support import no_stray_processes, run_demo, run_module, tlog_messages
from tests.support.witness import SleepWitness

pytestmark = pytest.mark.process


def tlog_message_types(path: Path) -> dict[str, int]:
    """Count the messages pymavlink reads back from a .tlog."""
    return dict(Counter(msg.get_type() for _, msg in tlog_messages(path)))


@pytest.mark.realtime
def test_short_demo_flies_through_three_processes(tmp_path: Path, machine: SleepWitness) -> None:
    out = tmp_path / "demo"
    proc = run_demo(out, "--duration", "14")
    assert proc.returncode == 0, proc.stdout + proc.stderr
    summary = json.loads((out / "summary.json").read_text())
    # the offline keys plus the real-time ones
    for key in ("scheme", "tau_s", "duration_s", "metrics_window_s", "rms_position_error_m", "max_position_error_m",
                "rms_yaw_error_rad", "rms_prediction_error_m", "max_tilt_deg", "bounded", "diverged_at_s",
                "achieved_rate_hz", "late_ticks", "measured_rtt_s"):
        assert key in summary, key
    assert summary["bounded"] is True
    # take-off and 9 s of the lemniscate: centimetre tracking through a 0.1 s uplink delay
    assert summary["rms_position_error_m"] < 0.02
    assert summary["rms_yaw_error_rad"] < 0.05
    # real time: the loop ran at its rate without a storm of late ticks, beyond what the machine's own
    # stalls took (the witness beside it)
    stalled = machine.late_fraction_wall(summary["mission_t0_unix_s"], 14.0)
    assert 95.0 - 200.0 * stalled < summary["achieved_rate_hz"] < 105.0, stalled
    assert summary["late_ticks"] < (0.05 + 2.0 * stalled) * 14 * 100, stalled
    # TIMESYNC through the link: uplink 0.1 s + downlink 0 s, within a few ms
    assert summary["measured_rtt_s"] == pytest.approx(0.1, abs=0.006)
    # every process ended cleanly
    assert summary["exit_codes"] == {"gcs": 0, "link": 0, "sitl_vehicle": 0}
    assert no_stray_processes(out)
    # the link's own statistics: the uplink delay it applied
    link = summary["link_stats"]["uplink"]
    assert link["packets_out"] > 1000
    assert link["delay_ms"]["p50"] == pytest.approx(100.0, abs=2.0)
    # the tlog is readable and holds both directions
    counts = tlog_message_types(out / "flight.tlog")
    assert counts.get("SET_ATTITUDE_TARGET", 0) > 1000
    assert counts.get("LOCAL_POSITION_NED", 0) > 1000
    assert counts.get("ATTITUDE", 0) > 1000
    # the time series loads in one call and the figures exist
    data = np.genfromtxt(out / "timeseries.csv", delimiter=",", names=True)
    assert data["t"][-1] > 13.0
    for name in ("fig3.png", "fig4.png", "fig5.png", "comparison.png"):
        assert (out / name).stat().st_size > 10_000, name
    # and the side-by-side with the offline simulation of the same settings
    assert summary["offline_bounded"] is True
    assert summary["rms_ratio_realtime_to_offline"] is not None


def test_fly_refuses_unstable_gains_before_connecting(tmp_path: Path) -> None:
    proc = run_module(
        "gcs", "fly", "--tau", "0.1", "--k", "16", "--out", str(tmp_path), timeout=30,
    )
    assert proc.returncode == 2
    assert "Lemma 3" in proc.stderr and "Traceback" not in proc.stderr


def test_fly_times_out_on_a_silent_endpoint(tmp_path: Path) -> None:
    proc = run_module(
        "gcs", "fly", "--connect", "udpout:127.0.0.1:9", "--connect-timeout", "2",
         "--out", str(tmp_path), timeout=30,
    )
    assert proc.returncode != 0
    assert "udpout:127.0.0.1:9" in proc.stderr and "Traceback" not in proc.stderr


def test_fly_rejects_an_unknown_connection_string(tmp_path: Path) -> None:
    proc = run_module(
        "gcs", "fly", "--connect", "carrier-pigeon:1", "--out", str(tmp_path), timeout=30,
    )
    assert proc.returncode != 0
    assert "connection string" in proc.stderr and "Traceback" not in proc.stderr


@pytest.mark.slow
@pytest.mark.realtime
def test_full_mission_real_time_within_twice_offline(tmp_path: Path) -> None:
    out = tmp_path / "full"
    proc = run_demo(out, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["bounded"] is True
    assert summary["rms_ratio_realtime_to_offline"] <= 2.0, summary
    assert summary["late_ticks"] < 0.02 * 5000


@pytest.mark.slow
@pytest.mark.realtime
def test_no_prediction_visibly_fails(tmp_path: Path) -> None:
    """tau = 0.1 s without prediction: the vehicle's lean limit keeps it in the air, but it does not track."""
    out = tmp_path / "none"
    run_demo(out, "--scheme", "none", "--no-offline", timeout=300)
    summary = json.loads((out / "summary.json").read_text())
    # either it blew up, or it oscillates with errors an order of magnitude above the paper scheme's
    assert summary["bounded"] is False or summary["rms_position_error_m"] > 0.03, summary
    assert summary["max_tilt_deg"] > 30.0
    assert no_stray_processes(out)


@pytest.mark.slow
@pytest.mark.realtime
def test_a_flight_that_blows_up_ends_cleanly(tmp_path: Path) -> None:
    """Without prediction and without the autopilot's lean limit (the paper's model has none) the flight
    diverges: the SITL reports the crash, the GCS stops and writes its files, nothing is left running."""
    out = tmp_path / "crash"
    proc = run_demo(out, "--scheme", "none", "--sitl-param", "ANGLE_MAX=8000", "--max-tilt-deg", "80",
                    "--duration", "30", "--no-offline", timeout=300)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["bounded"] is False, summary
    assert "crash" in summary["failure"].lower() or "tilt" in summary["failure"].lower(), summary["failure"]
    assert proc.returncode != 0
    assert summary["exit_codes"]["link"] == 0 and summary["exit_codes"]["sitl_vehicle"] == 0
    assert no_stray_processes(out)
    for name in ("fig5.png", "timeseries.csv", "flight.tlog"):
        assert (out / name).exists(), name
