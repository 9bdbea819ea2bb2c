"""Link loss: setpoints stop (a link blackout) and telemetry stops, with the three real processes.

The link blacks out on SIGUSR1 (``link --blackout-direction``).  An observer
talks straight to the vehicle's port, so the vehicle's side is watched
independently of the link: its failsafe (ArduPilot flavour: level and hold
the altitude GUID_TIMEOUT after the last setpoint) comes on time, it does not
fall, and its telemetry keeps flowing.  The ground station notices the
silence within ``--telemetry-timeout``, says so, and sends no setpoint after
that (summary.json: ``link_lost``, ``setpoints_sent`` unchanged since
``setpoints_sent_at_loss``).
"""

from __future__ import annotations

import json
import math
import signal
import time
from pathlib import Path

import pytest

from tests.support import (
    MavClient,
    free_udp_port,
    processes,
    start_fly,
    start_link,
    start_sitl,
    summary_counters,
    vehicle_counter,
)

pytestmark = pytest.mark.process

GUID_TIMEOUT_S = 1.0
UPLINK_S = 0.1
TELEMETRY_TIMEOUT_S = 1.0


def _level_after(obs: MavClient, t0: float, t1: float) -> float:
    """Largest |roll| or |pitch| [deg] the vehicle reported between t0 and t1."""
    values = [max(abs(m.roll), abs(m.pitch)) for t, m in obs.attitudes if t0 <= t <= t1]
    assert values, "no ATTITUDE in the window"
    return math.degrees(max(values))


@pytest.mark.realtime
def test_blackout_vehicle_fails_safe_and_gcs_stops_streaming(tmp_path: Path) -> None:
    vehicle_port, ground_port = free_udp_port(), free_udp_port()
    out = tmp_path / "fly"
    stats = tmp_path / "link.json"
    with processes() as procs:
        # (the ground-station failsafe, which the GCS turns on, later than this 7 s blackout: GUID_TIMEOUT alone)
        sitl = start_sitl(vehicle_port, "--param", f"GUID_TIMEOUT={GUID_TIMEOUT_S}", "--param", "FS_GCS_TIMEOUT=20")
        procs.append(sitl)
        link = start_link(ground_port, vehicle_port, "--uplink-delay", str(UPLINK_S), "--stats-json", str(stats))
        procs.append(link)
        gcs = start_fly(f"udpout:127.0.0.1:{ground_port}", out, "--duration", "40",
                        "--telemetry-timeout", str(TELEMETRY_TIMEOUT_S))
        procs.append(gcs)
        obs = MavClient(vehicle_port, keepalive=True)
        gcs.wait_line("armed in", 30.0)
        obs.pump(6.5)  # take-off and the lemniscate under way
        z_before = obs.latest["LOCAL_POSITION_NED"].z
        assert z_before < -0.8
        t_black = time.monotonic()
        link.signal(signal.SIGUSR1)  # blackout, both directions
        obs.pump_until(4.0, lambda: obs.text_time("setpoint timeout", t_black) is not None)
        t_failsafe = obs.text_time("setpoint timeout", t_black)
        assert t_failsafe is not None, obs.texts
        i_fs = len(obs.positions)
        obs.pump(t_black + 7.0 - time.monotonic())
        t_end = time.monotonic()
        hb = obs.latest["HEARTBEAT"]
        link.signal(signal.SIGUSR1)  # the link is back
        t_lost, lost_line = gcs.wait_line("telemetry lost", 1.0)
        rc = gcs.wait(30.0)  # the ground station stayed, and lands the vehicle once it answers
        obs.pump(1.0)
        hb_end = obs.latest["HEARTBEAT"]
        z_end = obs.latest["LOCAL_POSITION_NED"].z
        positions = [(t, m) for t, m in obs.positions[i_fs:] if t <= t_end]
        assert sitl.stop() == 0
        assert link.stop() == 0
    summary = json.loads((out / "summary.json").read_text())
    delay_fs = t_failsafe - t_black
    delay_lost = t_lost - t_black
    zs = [m.z for _, m in positions]
    rate = len([1 for t, _ in positions if t <= t_end]) / (t_end - t_failsafe)
    print(f"\nblackout: failsafe {delay_fs:.3f} s after the blackout (expected {UPLINK_S + GUID_TIMEOUT_S:.1f}), "
          f"GCS noticed after {delay_lost:.3f} s (timeout {TELEMETRY_TIMEOUT_S}), z {z_before:.2f} -> "
          f"[{min(zs):.2f}, {max(zs):.2f}] m, telemetry {rate:.0f} Hz, setpoints sent "
          f"{summary['setpoints_sent_at_loss']} at the loss / {summary['setpoints_sent']} in all")
    # the vehicle's failsafe on time: GUID_TIMEOUT after the last setpoint got through (uplink delay later)
    assert UPLINK_S + GUID_TIMEOUT_S - 0.1 < delay_fs < UPLINK_S + GUID_TIMEOUT_S + 0.4, delay_fs
    # level within a second, holds its height, keeps flying (armed, same mode, no crash)
    assert _level_after(obs, t_failsafe + 1.0, t_end) < 1.0
    assert max(abs(z - zs[0]) for z in zs) < 0.3, (zs[0], min(zs), max(zs))
    assert hb.custom_mode == 20 and hb.base_mode & 128 and hb.system_status == 4
    assert not any("Crash" in text for _, text in obs.texts)
    # its telemetry kept flowing (to the observer, the link was dark)
    assert rate > 60.0, rate
    # the ground station: noticed within its timeout, said so, sent nothing after
    assert TELEMETRY_TIMEOUT_S - 0.05 <= delay_lost < TELEMETRY_TIMEOUT_S + 0.6, (delay_lost, lost_line)
    assert rc == 3  # the mission failed; the vehicle is known to be down
    assert summary["link_lost"] is True and summary["failure"].startswith("telemetry lost")
    assert summary["link_loss"]["ended"] == "landed" and 6.0 < summary["link_loss"]["outage_s"] < 8.0
    assert not hb_end.base_mode & 128 and z_end > -0.05, "landed and disarmed after the link came back"
    assert summary["setpoints_sent"] == summary["setpoints_sent_at_loss"] > 500
    doc = json.loads(stats.read_text())
    assert doc["blackout"]["dropped"]["uplink"] > 50 and doc["blackout"]["dropped"]["downlink"] > 500


@pytest.mark.realtime
def test_telemetry_loss_gcs_stops_streaming_and_requests_land(tmp_path: Path) -> None:
    vehicle_port, ground_port = free_udp_port(), free_udp_port()
    out = tmp_path / "fly"
    with processes() as procs:
        sitl = start_sitl(vehicle_port, "--param", f"GUID_TIMEOUT={GUID_TIMEOUT_S}", "--param", "LAND_SPEED=100")
        procs.append(sitl)
        link = start_link(ground_port, vehicle_port, "--uplink-delay", str(UPLINK_S),
                          "--blackout-direction", "downlink")
        procs.append(link)
        gcs = start_fly(f"udpout:127.0.0.1:{ground_port}", out, "--duration", "40",
                        "--telemetry-timeout", str(TELEMETRY_TIMEOUT_S), "--link-loss-wait", "3")
        procs.append(gcs)
        obs = MavClient(vehicle_port, keepalive=True)
        gcs.wait_line("armed in", 30.0)
        obs.pump(6.0)
        assert obs.latest["LOCAL_POSITION_NED"].z < -0.8
        t_black = time.monotonic()
        link.signal(signal.SIGUSR1)  # telemetry stops; commands still get through
        landed = obs.pump_until(12.0, lambda: obs.text_time("isarming", t_black) is not None)
        obs.pump(0.5)
        z_end = obs.latest["LOCAL_POSITION_NED"].z
        t_lost, _ = gcs.wait_line("telemetry lost", 1.0)
        t_land = obs.text_time("Mode LAND", t_black)
        rc = gcs.wait(30.0)
        assert sitl.stop() == 0
        counters = summary_counters(sitl)
        link.stop()
    summary = json.loads((out / "summary.json").read_text())
    print(f"\ndownlink blackout: GCS noticed after {t_lost - t_black:.3f} s, LAND at the vehicle "
          f"{t_land - t_black:.3f} s after the blackout; counters {counters}")
    assert TELEMETRY_TIMEOUT_S - 0.05 <= t_lost - t_black < TELEMETRY_TIMEOUT_S + 0.6
    # LAND requested as soon as the loss was noticed, and it landed and disarmed
    assert t_land is not None and t_land - t_lost < 0.5
    assert landed and z_end > -0.05, (obs.texts, z_end)  # on the ground, disarmed (by the GCS or LAND)
    # no stale setpoint after the loss: none reached the vehicle in LAND, the guided timeout never fired
    assert vehicle_counter(counters, "setpoint_not_guided") == 0
    assert vehicle_counter(counters, "setpoint_timeout") == 0
    assert summary["setpoints_sent"] == summary["setpoints_sent_at_loss"]
    # it never heard from the vehicle again (the downlink stayed dark): exit 4, with its last known state
    assert summary["link_lost"] is True and rc == 4
    assert summary["link_loss"]["ended"] == "gone" and summary["link_loss"]["last_state"]["armed"] is True
    assert "last known state" in gcs.text()
    assert not any("Crash" in text for _, text in obs.texts)


def test_link_blackout_window_drops_everything_then_recovers(tmp_path: Path) -> None:
    import socket

    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sink.bind(("127.0.0.1", 0))
    sink.settimeout(0.01)
    ground_port = free_udp_port()
    stats = tmp_path / "link.json"
    with processes() as procs:
        link = start_link(ground_port, sink.getsockname()[1], "--uplink-delay", "0", "--blackout", "1.0:1.0",
                          "--stats-json", str(stats))
        procs.append(link)
        t_ready = link.ready_time  # the ready line: blackout from 1 to 2 s after start-up
        src = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        got: list[tuple[float, float]] = []  # (sent, received) relative to the ready line
        while time.monotonic() - t_ready < 3.0:
            sent = time.monotonic() - t_ready
            src.sendto(f"{sent:.6f}".encode(), ("127.0.0.1", ground_port))
            try:
                data = sink.recv(100)
                got.append((float(data), time.monotonic() - t_ready))
            except TimeoutError:
                pass
        assert link.stop() == 0
        src.close()
        sink.close()
    sent_times = [s for s, _ in got]
    assert any(s < 0.9 for s in sent_times) and any(s > 2.1 for s in sent_times)
    assert not any(1.05 < s < 1.95 for s in sent_times), "forwarded during the blackout"
    doc = json.loads(stats.read_text())
    assert doc["blackout"]["windows_s"] == [[1.0, 1.0]] and doc["blackout"]["dropped"]["uplink"] > 20
    assert "blackout (both) 1-2 s" in link.text()
