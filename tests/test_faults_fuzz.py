"""Bad datagrams: each program's UDP port fuzzed with >= 100,000 hostile datagrams while it works.

Kinds (see :func:`tests.support.fuzz.fuzz_datagrams`): random bytes, truncated and
concatenated frames, bad CRCs, MAVLink 1 frames, unknown message ids,
oversized datagrams, refused setpoints (NaN and +-inf anywhere, non-unit
quaternions, thrust outside [0, 1], tilt >= 90 deg), commands with NaN/inf,
messages for another system, hostile telemetry.  No process dies or hangs,
the vehicle never acts on an invalid setpoint, every rejection is counted and
reported (rate-limited), and memory does not grow.
"""

from __future__ import annotations

import json
import math
import select
import socket
import threading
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
    vehicle_counter,
)
from tests.support.fuzz import FUZZ_KINDS, Relay, fuzz_datagrams, send_paced

N_FUZZ = 100_000
M_TIMESYNC_TIMEOUT = 1.0
#: Growth of the resident set allowed between warm-up (15,000 datagrams) and the end of a fuzz run ...
RSS_MARGIN_KB = 4096
#: ... and over its second half (a leak grows with the count; allocator noise does not).
RSS_SECOND_HALF_KB = 1024
RSS_MID = 0.5

pytestmark = [pytest.mark.process, pytest.mark.slow]


def _timesync_rtt(obs: MavClient, tag: int, timeout: float = M_TIMESYNC_TIMEOUT) -> float | None:
    """Round trip of one TIMESYNC to the vehicle [s], or None if unanswered."""
    sent = time.monotonic()
    obs.master.mav.timesync_send(0, tag)
    got = obs.pump_until(timeout, lambda: getattr(obs.latest.get("TIMESYNC"), "ts1", None) == tag)
    return time.monotonic() - sent if got else None


def _hover(obs: MavClient, thrust: float) -> None:
    obs.master.mav.set_attitude_target_send(0, 1, 1, 7, [1.0, 0.0, 0.0, 0.0], 0, 0, 0, thrust)


def _fly(obs: MavClient, seconds: float, thrust: float) -> None:
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        _hover(obs, thrust)
        obs.pump(0.02)


@pytest.mark.realtime
def test_fuzz_vehicle_port_while_hovering() -> None:
    port = free_udp_port()
    with processes() as procs:
        sitl = start_sitl(port)
        procs.append(sitl)
        obs = MavClient(port, source_system=255, keepalive=True)
        obs.pump(0.3)
        assert obs.command(176, 1, 20).result == 0  # DO_SET_MODE GUIDED_NOGPS
        assert obs.command(400, 1).result == 0  # arm
        _fly(obs, 2.0, 0.75)  # climb-rate mode: up at 1.25 m/s, then hold
        _fly(obs, 1.5, 0.5)
        z0 = obs.latest["LOCAL_POSITION_NED"].z
        assert z0 < -1.0
        counts: dict[str, int] = {}
        fuzz = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        fuzz.bind(("127.0.0.1", 0))
        sender = threading.Thread(
            target=send_paced, args=(fuzz, ("127.0.0.1", port), fuzz_datagrams(N_FUZZ, seed=11), 7000.0, counts),
            daemon=True)
        t_start = time.monotonic()
        sender.start()
        rss_warm = rss_mid = None
        rtts: list[float | None] = []
        first_pos = len(obs.positions)
        first_att = len(obs.attitudes)
        next_sync = t_start + 1.0
        while sender.is_alive():
            _hover(obs, 0.5)  # the legitimate ground station keeps commanding a level hover
            obs.pump(0.02)
            now = time.monotonic()
            if rss_warm is None and sum(counts.values()) > 15_000:
                rss_warm = sitl.rss_kb()
            if rss_mid is None and sum(counts.values()) > RSS_MID * N_FUZZ:
                rss_mid = sitl.rss_kb()
            if now >= next_sync:
                rtts.append(_timesync_rtt(obs, int(now * 1e6)))
                next_sync = now + 1.0
            assert now - t_start < 100, "fuzzing took too long"
        fuzz_s = time.monotonic() - t_start
        rss_end = sitl.rss_kb()
        _fly(obs, 1.0, 0.5)
        after = _timesync_rtt(obs, 4242)
        hb = obs.latest["HEARTBEAT"]
        assert sitl.alive()
        assert sitl.stop() == 0
        obs.close()
        fuzz.close()
    sent = sum(v for k, v in counts.items() if k in FUZZ_KINDS)
    c = summary_counters(sitl)
    print(f"\nsitl fuzz: {sent} datagrams in {fuzz_s:.1f} s, RSS {rss_warm} -> {rss_mid} -> {rss_end} kB, "
          f"counters {c}")
    assert sent >= N_FUZZ, counts
    # it kept answering (no hang) and still answers
    assert after is not None and after < 0.5
    answered = [r for r in rtts if r is not None]
    assert len(answered) >= 0.8 * len(rtts) and max(answered) < M_TIMESYNC_TIMEOUT, rtts
    # never acted on an invalid setpoint: level, same height, armed, in GUIDED_NOGPS
    atts = [m for _, m in obs.attitudes[first_att:]]
    zs = [m.z for _, m in obs.positions[first_pos:]]
    assert len(atts) > 50 * fuzz_s and len(zs) > 50 * fuzz_s, "telemetry stopped flowing"
    max_tilt = max(max(abs(a.roll), abs(a.pitch)) for a in atts)
    assert max_tilt < math.radians(2.0), math.degrees(max_tilt)
    assert max(abs(z - z0) for z in zs) < 0.25, (z0, min(zs), max(zs))
    assert hb.custom_mode == 20 and hb.base_mode & 128
    # every rejection is counted ...
    rejected = {k: v for k, v in c.items() if k not in (
        "arm", "mode_change", "setpoint_accepted", "gcs_heartbeat", "mavlink1_frame", "lean_limited")}
    assert sum(rejected.values()) >= 0.95 * sent, (rejected, counts)
    for kind in ("bad_packet", "setpoint_non_finite", "setpoint_bad_quaternion", "setpoint_thrust_range",
                 "setpoint_tilt_assumption1", "other_target", "unhandled_message"):
        assert c.get(kind, 0) > 0, (kind, c)
    assert vehicle_counter(c, "crash") == 0 and vehicle_counter(c, "disarm") == 0
    assert c["arm"] == 1 and c["mode_change"] == 1
    # ... and visible, rate-limited: STATUSTEXTs at most about once a second per kind, a stderr line
    texts = [t for t, _ in obs.texts if "rejected" in _ or "Bad packet" in _]
    assert any("Bad packet" in text for _, text in obs.texts)
    assert any("rejected: tilt beyond 90 deg" in text for _, text in obs.texts), obs.texts[-20:]
    assert len(texts) < 12 * (fuzz_s + 5), len(texts)
    assert any("sitl_vehicle: rejected:" in line and "bad_packet=+" in line for line in sitl.lines)
    # memory does not grow
    assert rss_warm is not None and rss_end - rss_warm < RSS_MARGIN_KB, (rss_warm, rss_end)
    assert rss_mid is not None and rss_end - rss_mid < RSS_SECOND_HALF_KB, (rss_mid, rss_end)  # flat: no leak


def test_fuzz_link_both_ports(tmp_path: Path) -> None:
    ground_port = free_udp_port()
    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sink.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
    sink.bind(("127.0.0.1", 0))
    sink.setblocking(False)
    stats = tmp_path / "link.json"
    received = {"n": 0, "bytes": 0, "from": None}
    stop = threading.Event()

    def drain() -> None:  # the "vehicle": reads everything the link forwards
        while not stop.is_set():
            if not select.select([sink], [], [], 0.05)[0]:
                continue
            while True:
                try:
                    data, addr = sink.recvfrom(65535)
                except BlockingIOError:
                    break
                received["n"] += 1
                received["bytes"] += len(data)
                received["from"] = addr

    with processes() as procs:
        link = start_link(ground_port, sink.getsockname()[1], "--uplink-delay", "0.02", "--downlink-delay", "0",
                          "--stats-json", str(stats))
        procs.append(link)
        drainer = threading.Thread(target=drain, daemon=True)
        drainer.start()
        fuzz = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        fuzz.bind(("127.0.0.1", 0))
        fuzz.sendto(b"hello", ("127.0.0.1", ground_port))
        deadline = time.monotonic() + 5
        while received["from"] is None and time.monotonic() < deadline:
            time.sleep(0.01)
        vehicle_side = received["from"]
        assert vehicle_side is not None, "the link forwards nothing"
        counts_up: dict[str, int] = {}
        counts_down: dict[str, int] = {}
        up = threading.Thread(target=send_paced, daemon=True, args=(
            fuzz, ("127.0.0.1", ground_port), fuzz_datagrams(80_000, seed=21), 6000.0, counts_up))
        down = threading.Thread(target=send_paced, daemon=True, args=(
            sink, vehicle_side, fuzz_datagrams(20_000, seed=22), 1500.0, counts_down))
        t0 = time.monotonic()
        up.start()
        down.start()
        rss_warm = rss_mid = None
        while up.is_alive() or down.is_alive():
            if rss_warm is None and sum(counts_up.values()) > 15_000:
                rss_warm = link.rss_kb()
            if rss_mid is None and sum(counts_up.values()) > RSS_MID * 80_000:
                rss_mid = link.rss_kb()
            time.sleep(0.05)
            assert time.monotonic() - t0 < 100, "fuzzing took too long"
        fuzz_s = time.monotonic() - t0
        time.sleep(0.3)
        rss_end = link.rss_kb()
        # still forwarding, with its delay
        before = received["n"]
        sent_at = time.monotonic()
        fuzz.sendto(b"probe", ("127.0.0.1", ground_port))
        while received["n"] == before and time.monotonic() - sent_at < 2.0:
            time.sleep(0.001)
        probe_s = time.monotonic() - sent_at
        assert link.alive()
        assert link.stop() == 0
        stop.set()
        drainer.join(2.0)
        fuzz.close()
        sink.close()
    doc = json.loads(stats.read_text())
    sent_up, sent_down = sum(counts_up.values()), sum(counts_down.values())
    print(f"\nlink fuzz: {sent_up} up + {sent_down} down datagrams in {fuzz_s:.1f} s, RSS {rss_warm} -> {rss_mid} -> "
          f"{rss_end} kB, uplink in/out {doc['uplink']['packets_in']}/{doc['uplink']['packets_out']}, "
          f"downlink in {doc['downlink']['packets_in']}, messages {doc['uplink'].get('messages')}")
    assert sent_up >= 80_000 and sent_down >= 20_000 and counts_up.get("send_error", 0) == 0
    assert doc["final"] is True
    assert doc["uplink"]["packets_in"] >= 0.97 * sent_up
    assert doc["uplink"]["packets_out"] >= 0.97 * sent_up
    assert doc["downlink"]["packets_in"] >= 0.97 * sent_down
    assert received["n"] >= 0.97 * sent_up
    assert 0.015 < probe_s < 0.5
    # the message-type table does not grow with random message ids
    messages = doc["uplink"]["messages"]
    assert messages.get("SET_ATTITUDE_TARGET", 0) > 1000, sorted(messages)[:10]  # the table is kept at all
    assert not any(name.startswith("UNKNOWN_") for name in messages), sorted(messages)[:10]
    assert rss_warm is not None and rss_end - rss_warm < RSS_MARGIN_KB, (rss_warm, rss_end)
    assert rss_mid is not None and rss_end - rss_mid < RSS_SECOND_HALF_KB, (rss_mid, rss_end)  # flat: no leak


@pytest.mark.realtime
def test_fuzz_ground_station_port_while_flying(tmp_path: Path) -> None:
    vehicle_port, ground_port = free_udp_port(), free_udp_port()
    out = tmp_path / "fly"
    with processes() as procs:
        sitl = start_sitl(vehicle_port)
        procs.append(sitl)
        procs.append(start_link(ground_port, vehicle_port, "--uplink-delay", "0.1"))
        relay = Relay(("127.0.0.1", ground_port))
        gcs = start_fly(f"udpout:127.0.0.1:{relay.port}", out, "--duration", "32")
        procs.append(gcs)
        gcs.wait_line("armed in", 30.0)
        time.sleep(13.5)  # past the in-flight attitude-lag fit at 12 s (its one-off imports and arrays)
        assert relay.gcs is not None
        counts: dict[str, int] = {}
        sender = threading.Thread(target=send_paced, daemon=True, args=(
            relay.sock, relay.gcs, fuzz_datagrams(N_FUZZ, seed=31), 7000.0, counts))
        t0 = time.monotonic()
        sender.start()
        rss_warm = rss_mid = None
        while sender.is_alive():
            if rss_warm is None and sum(counts.values()) > 15_000:
                rss_warm = gcs.rss_kb()
            if rss_mid is None and sum(counts.values()) > RSS_MID * N_FUZZ:
                rss_mid = gcs.rss_kb()
            time.sleep(0.05)
            assert time.monotonic() - t0 < 100, "fuzzing took too long"
        fuzz_s = time.monotonic() - t0
        rss_end = gcs.rss_kb()
        rc = gcs.wait(60.0)
        relay.close()
        sitl.stop()
        print(sitl.text()[-1500:])
    summary = json.loads((out / "summary.json").read_text())
    sent = sum(v for k, v in counts.items() if k in FUZZ_KINDS)
    rejected = summary["rejected"]
    print(f"\ngcs fuzz: {sent} datagrams in {fuzz_s:.1f} s, RSS {rss_warm} -> {rss_mid} -> {rss_end} kB, "
          f"RMS {summary['rms_position_error_m'] * 100:.2f} cm, late ticks {summary['late_ticks']}, "
          f"rejected {rejected}")
    assert rc == 0, gcs.text()[-3000:]
    assert sent >= N_FUZZ and counts.get("send_error", 0) == 0
    # it flew on undisturbed: bounded, centimetre tracking, on time
    assert summary["bounded"] is True and summary["ended"] == "LAND mode"  # the 32 s cut: LAND hands over
    assert summary["rms_position_error_m"] < 0.03
    assert summary["late_ticks"] < 0.10 * 32 * 100  # (under the fuzzing load of two extra busy threads)
    # the hostile telemetry was refused and counted
    assert rejected["rejected_bad_data"] > 0.3 * sent
    assert rejected["rejected_unknown_message"] > 0.5 * counts["unknown_id"]
    assert rejected.get("rejected_implausible_position", 0) + rejected.get("rejected_implausible_attitude", 0) > 0
    assert rejected.get("rejected_other_system", 0) > 0 and rejected.get("rejected_timesync", 0) > 0
    # the measured round trip was not polluted by forged TIMESYNC answers
    assert summary["measured_rtt_s"] == pytest.approx(0.1, abs=0.01)
    data = np.genfromtxt(out / "timeseries.csv", delimiter=",", names=True)
    assert np.isfinite(data["x"]).all() and np.isfinite(data["roll"]).all()
    assert rss_warm is not None and rss_end - rss_warm < RSS_MARGIN_KB, (rss_warm, rss_end)
    assert rss_mid is not None and rss_end - rss_mid < RSS_SECOND_HALF_KB, (rss_mid, rss_end)  # flat: no leak
