"""Restarts in mid-flight: the link proxy, then the ground station (twice), one vehicle throughout.

1. ``gcs fly`` (A) flies; the link is stopped and started again on the same
   ports: both ends recover by themselves (the GCS keeps sending to the same
   port, the vehicle's udpin learns the new peer), the vehicle never times out.
2. A is SIGKILLed; B starts with ``--on-attach hold``: it sees the vehicle armed
   in GUIDED_NOGPS and airborne, re-attaches without arming or switching mode,
   seeds the predictor from the measured state (no jump in the commands) and
   holds the position.  B is SIGKILLed in turn.
3. C starts with ``--on-attach resume``: the lemniscate restarts from where the
   vehicle is; at the end of its ``--duration`` C hands over to LAND.

The vehicle is armed once and changes mode twice (GUIDED_NOGPS, LAND) in all.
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

from tests.support import (
    MavClient,
    free_udp_port,
    processes,
    start_fly,
    start_link,
    start_sitl,
    summary_counters,
    tlog_messages,
)

pytestmark = [pytest.mark.process, pytest.mark.realtime]

GUID_TIMEOUT_S = 1.0


def _series(path: Path) -> np.ndarray:
    return np.genfromtxt(path, delimiter=",", names=True)


def _commands_sent(tlog: Path) -> list[tuple[int, float]]:
    """(command, param1) of every COMMAND_LONG the ground station sent."""
    return [(m.command, m.param1) for _, m in tlog_messages(tlog)
            if m.get_type() == "COMMAND_LONG" and m.get_srcSystem() == 255]


def _assert_smooth_attach(data: np.ndarray, label: str) -> dict[str, float]:
    """The first commands continue from the measured state: small tilt, near-hover thrust, seeded predictor."""
    first = data[data["t"] < 0.5]
    assert len(first) > 30, label
    tilt_cmd = np.degrees(np.maximum(np.abs(first["roll_cmd"]), np.abs(first["pitch_cmd"])))
    seed_err = math.dist((data["x_p"][0], data["y_p"][0], data["z_p"][0]), (data["x"][0], data["y"][0], data["z"][0]))
    thrust = first["thrust"]
    out = {"max_tilt_cmd_deg": float(tilt_cmd.max()), "seed_error_m": seed_err,
           "thrust": (float(thrust.min()), float(thrust.max())),
           "z_span_m": float(np.ptp(data["z"][data["t"] < 3.0]))}
    assert tilt_cmd.max() < 8.0, (label, out)
    assert seed_err < 0.15, (label, out)  # (the prediction is tau ahead along the measured velocity)
    assert 0.3 < thrust.min() and thrust.max() < 0.7, (label, out)
    assert out["z_span_m"] < 0.3, (label, out)
    return out


def test_link_restart_then_gcs_restarts_hold_and_resume(tmp_path: Path) -> None:
    vehicle_port, ground_port = free_udp_port(), free_udp_port()
    link_args = ("--uplink-delay", "0.1")
    connect = f"udpout:127.0.0.1:{ground_port}"
    with processes() as procs:
        sitl = start_sitl(vehicle_port, "--param", f"GUID_TIMEOUT={GUID_TIMEOUT_S}")
        procs.append(sitl)
        link = start_link(ground_port, vehicle_port, *link_args)
        procs.append(link)
        a = start_fly(connect, tmp_path / "a", "--duration", "60")
        procs.append(a)
        obs = MavClient(vehicle_port, keepalive=True)
        a.wait_line("armed in", 30.0)
        obs.pump(6.0)
        # --- 1. the link restarts under a flying vehicle
        t_stop = time.monotonic()
        assert link.stop() == 0
        link2 = start_link(ground_port, vehicle_port, *link_args)
        procs.append(link2)
        gap = time.monotonic() - t_stop
        obs.pump(3.0)
        assert a.alive(), a.text()
        assert obs.text_time("setpoint timeout", t_stop) is None, obs.texts
        # --- 2. the ground station dies; a new one re-attaches and holds
        os.kill(a.pid, signal.SIGKILL)
        a.wait(5.0)
        t_kill_a = time.monotonic()
        b = start_fly(connect, tmp_path / "b", "--on-attach", "hold", "--duration", "40")
        procs.append(b)
        t_attach_b, line_b = b.wait_line("re-attaching", 30.0)
        b.wait_line("gcs: t=", 10.0)
        obs.pump(5.0)
        os.kill(b.pid, signal.SIGKILL)
        b.wait(5.0)
        # --- 3. and another resumes the lemniscate from where the vehicle is
        c = start_fly(connect, tmp_path / "c", "--on-attach", "resume", "--duration", "12")
        procs.append(c)
        c.wait_line("re-attaching", 30.0)
        rc_c = c.wait(60.0)
        obs.pump(1.5)  # (the observer was silent meanwhile: it is a client again after its HEARTBEAT)
        z_end = obs.latest["LOCAL_POSITION_NED"].z
        armed_end = bool(obs.latest["HEARTBEAT"].base_mode & 128)
        assert sitl.stop() == 0
        counters = summary_counters(sitl)
        link2.stop()
    # the link restart: A flew on, its telemetry never went stale
    data_a = _series(tmp_path / "a" / "timeseries.csv")
    age_max = float(data_a["telemetry_age_ms"].max())
    print(f"\nlink restart: {gap:.2f} s without a link, the GCS's telemetry at most {age_max:.0f} ms old")
    assert age_max < 1500.0
    assert np.all(np.diff(data_a["t"]) < 0.05)  # no hole in the ground loop
    # B: re-attached, no arming, no mode change, smooth, held the position
    assert "GUIDED_NOGPS and airborne" in line_b and "on-attach hold" in line_b
    assert not [c for c in _commands_sent(tmp_path / "b" / "flight.tlog") if c[0] in (176, 400, 11)]
    data_b = _series(tmp_path / "b" / "timeseries.csv")
    smooth_b = _assert_smooth_attach(data_b, "hold")
    hold_err = np.sqrt((data_b["x"] - data_b["x_d"]) ** 2 + (data_b["y"] - data_b["y_d"]) ** 2
                       + (data_b["z"] - data_b["z_d"]) ** 2)
    late = data_b["t"] > 4.0  # braked from the attach velocity to rest, then a hold: the reference stands still
    assert np.ptp(data_b["x_d"][late]) < 0.01 and np.ptp(data_b["y_d"][late]) < 0.01
    assert hold_err.max() < 0.25, hold_err.max()
    # C: re-attached, resumed the lemniscate from there, bounded, handed over to LAND at the end
    summary_c = json.loads((tmp_path / "c" / "summary.json").read_text())
    data_c = _series(tmp_path / "c" / "timeseries.csv")
    smooth_c = _assert_smooth_attach(data_c, "resume")
    print(f"re-attach after {t_attach_b - t_kill_a:.1f} s: hold {smooth_b}, hold error max {hold_err.max():.3f} m; "
          f"resume {smooth_c}, RMS {summary_c['rms_position_error_m']:.4f} m; vehicle counters {counters}")
    assert not [c for c in _commands_sent(tmp_path / "c" / "flight.tlog") if c[0] == 400 and c[1] == 1.0]
    assert summary_c["attached"] is True and summary_c["on_attach"] == "resume"
    assert summary_c["bounded"] is True and rc_c == 0
    assert np.ptp(data_c["x_d"]) > 0.8 and np.ptp(data_c["y_d"]) > 0.5  # the lemniscate is flown again
    assert summary_c["rms_position_error_m"] < 0.05
    assert summary_c["ended"] == "LAND mode"
    # the vehicle: armed once, GUIDED_NOGPS then LAND, never crashed, landed in the end
    assert counters["arm"] == 1 and counters["mode_change"] == 2 and "crash" not in counters
    assert counters["disarm"] == 1 and not armed_end and z_end > -0.05, (z_end, armed_end)


