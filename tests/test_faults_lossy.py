"""Delayed and lossy links: 5 % loss, +-20 ms jitter, 1 % duplicates; duplicated commands applied once.

* ``gcs demo --loss 0.05 --jitter 0.02 --duplicate 0.01``: the mission stays
  bounded and completes; its tracking error is reported next to the clean
  run's (a shortened mission by default, the full 50 s one in the slow test).
* A link that duplicates every uplink datagram: each command arrives twice,
  the vehicle acknowledges each copy and applies it once (mode change,
  arming, disarming are idempotent), as it must for the ground station's
  retries too.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import pytest

from tests.support import MavClient, free_udp_port, processes, run_demo, start_link, start_sitl, summary_counters

pytestmark = pytest.mark.process

LOSSY = ("--loss", "0.05", "--jitter", "0.02", "--duplicate", "0.01")


def _demo(out: Path, *extra: str, timeout: float = 300.0) -> dict:
    proc = run_demo(out, *extra, timeout=timeout)
    assert "Traceback" not in proc.stderr, proc.stderr[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    summary["returncode"] = proc.returncode
    return summary


@pytest.mark.realtime
def test_lossy_link_short_mission_next_to_the_clean_one(tmp_path: Path) -> None:
    clean = _demo(tmp_path / "clean", "--duration", "14", "--no-offline")
    lossy = _demo(tmp_path / "lossy", "--duration", "14", "--no-offline", *LOSSY)
    up, down = lossy["link_stats"]["uplink"], lossy["link_stats"]["downlink"]
    print(f"\n14 s mission: RMS clean {clean['rms_position_error_m'] * 1000:.3f} mm, lossy "
          f"{lossy['rms_position_error_m'] * 1000:.3f} mm (max {lossy['max_position_error_m'] * 1000:.3f} mm); "
          f"uplink dropped {up['dropped']} duplicated {up['duplicated']} of {up['packets_in']}, downlink dropped "
          f"{down['dropped']} of {down['packets_in']}; late ticks {clean['late_ticks']} / {lossy['late_ticks']}")
    for s in (clean, lossy):
        assert s["returncode"] == 0 and s["bounded"] is True
        assert s["exit_codes"] == {"gcs": 0, "link": 0, "sitl_vehicle": 0}
    assert 0.03 < up["dropped"] / up["packets_in"] < 0.07 and up["duplicated"] > 0
    assert 0.03 < down["dropped"] / down["packets_in"] < 0.07
    assert lossy["rms_position_error_m"] < 0.05
    # the jitter alone costs ~0.35 mm; a derivative spike on board (docs/paper-notes.md C3) cost 1-16 mm
    assert lossy["rms_position_error_m"] < 5 * clean["rms_position_error_m"] + 0.002
    assert lossy["max_tilt_deg"] < 20.0


@pytest.mark.slow
@pytest.mark.realtime
def test_lossy_link_full_mission(tmp_path: Path) -> None:
    lossy = _demo(tmp_path / "lossy", *LOSSY)
    print(f"\n50 s mission through the lossy link: RMS {lossy['rms_position_error_m'] * 1000:.3f} mm, max "
          f"{lossy['max_position_error_m'] * 1000:.3f} mm; offline (no loss, same delay) "
          f"{lossy['offline_rms_position_error_m'] * 1000:.3f} mm; ratio "
          f"{lossy['rms_ratio_realtime_to_offline']:.2f}; "
          f"late ticks {lossy['late_ticks']}")
    assert lossy["returncode"] == 0 and lossy["bounded"] is True and lossy["ended"] == "landed"
    assert lossy["rms_position_error_m"] < 0.05


def test_duplicated_commands_are_acknowledged_each_and_applied_once() -> None:
    vehicle_port, ground_port = free_udp_port(), free_udp_port()
    with processes() as procs:
        sitl = start_sitl(vehicle_port)
        procs.append(sitl)
        procs.append(start_link(ground_port, vehicle_port, "--uplink-delay", "0.02", "--uplink-duplicate", "1.0"))
        gcs = MavClient(ground_port, source_system=255, keepalive=True)  # through the link
        gcs.pump(0.5)

        def twice(command: int, *params: float) -> list[int]:
            sent = time.monotonic()
            gcs.master.mav.command_long_send(1, 1, command, 0, *params, *([0.0] * (7 - len(params))))
            gcs.pump_until(1.0, lambda: len([a for t, a in gcs.acks if t >= sent and a.command == command]) >= 2)
            gcs.pump(0.2)
            return [a.result for t, a in gcs.acks if t >= sent and a.command == command]

        assert twice(176, 1, 20) == [0, 0]  # DO_SET_MODE GUIDED_NOGPS: two copies, two ACKs
        assert twice(176, 1, 20) == [0, 0]  # the ground station's retry: same again
        assert twice(400, 1) == [0, 0]  # arm
        assert twice(400, 1) == [0, 0]
        sent = time.monotonic()
        gcs.master.mav.set_mode_send(1, 1, 20)  # the SET_MODE message, acknowledged as command 11
        gcs.pump_until(1.0, lambda: len([a for t, a in gcs.acks if t >= sent and a.command == 11]) >= 2)
        assert [a.result for t, a in gcs.acks if t >= sent and a.command == 11] == [0, 0]
        assert twice(400, 0) == [0, 0]  # disarm on the ground
        hb = gcs.latest["HEARTBEAT"]
        assert sitl.stop() == 0
        counters = summary_counters(sitl)
    print(f"\nduplicated commands: vehicle counters {counters}")
    assert counters["mode_change"] == 1 and counters["arm"] == 1 and counters["disarm"] == 1
    assert hb.custom_mode == 20
