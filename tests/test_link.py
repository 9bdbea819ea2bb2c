"""Tests of the link proxy: unit tests plus real ``python -m link`` processes on 127.0.0.1.

Every integration test starts the proxy with ``--ground udpin:127.0.0.1:0`` (the kernel
picks a free port, which the startup line reports) and a test "vehicle" socket bound to
a free port, and stops it with SIGTERM.  Margins are generous: the machine is shared.
"""

from __future__ import annotations

import json
import os
import re
import select
import signal
import socket
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest

from link.config import ConfigError, DirectionConfig, parse_endpoint
from link.lane import Lane
from link.stats import Histogram
from tests.support import LinkProc, free_udp_port, run_module, udp_socket
from tests.support.datagrams import SEQ, median, recv_all, round_trip, send_seqs

JSON_DIRECTION_KEYS = {
    "packets_in", "packets_out", "bytes_in", "bytes_out", "dropped", "duplicated",
    "reordered", "delay_ms", "delay_error_ms",
}


# --------------------------------------------------------------------------- helpers
@contextmanager
def link(
    tmp_path: Path, *args: str, vehicle_port: int | None = None, ground: str | None = None
) -> Iterator[LinkProc]:
    """Run a link whose vehicle side sends to *vehicle_port*."""
    argv = [
        "--ground", ground or "udpin:127.0.0.1:0",
        "--stats-interval", "0",
        *args,
    ]
    if vehicle_port is not None:
        argv = ["--vehicle", f"udpout:127.0.0.1:{vehicle_port}", *argv]
    proc = LinkProc(argv, tmp_path / "stats.json")
    try:
        yield proc
    finally:
        proc.kill()


# --------------------------------------------------------------------------- unit tests
@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("udpin:127.0.0.1:14550", ("udpin", "127.0.0.1", 14550)),
        ("udpout:localhost:14560", ("udpout", "127.0.0.1", 14560)),
        ("udp:0.0.0.0:0", ("udpin", "0.0.0.0", 0)),
    ],
)
@pytest.mark.unit
def test_parse_endpoint_valid(text: str, expected: tuple[str, str, int]) -> None:
    ep = parse_endpoint(text, "ground")
    assert (ep.mode, ep.ip, ep.port) == expected


@pytest.mark.parametrize(
    "text",
    ["tcp:127.0.0.1:1", "udpin:127.0.0.1", "udpin::14550", "udpout:127.0.0.1:0",
     "udpin:127.0.0.1:65536", "udpin:127.0.0.1:x", "udpout:no-such-host.invalid:1"],
)
@pytest.mark.unit
def test_parse_endpoint_invalid(text: str) -> None:
    with pytest.raises(ConfigError):
        parse_endpoint(text, "vehicle")


@pytest.mark.unit
def test_histogram_percentiles() -> None:
    h = Histogram(-0.002, 0.05)
    values = [i * 1e-5 for i in range(1000)]  # 0 .. 9.99 ms
    for v in values:
        h.add(v)
    assert h.percentile(50) == pytest.approx(5e-3, abs=2e-5)
    assert h.percentile(99) == pytest.approx(9.9e-3, abs=2e-5)
    assert h.max == values[-1] and h.min == 0.0
    summary = h.summary_ms()
    assert summary["max"] == pytest.approx(9.99) and summary["mean"] == pytest.approx(4.995)
    h.add(1.0)  # beyond the range: clipped, the max stays exact
    assert h.percentile(100) == 1.0


def _lane(cfg: DirectionConfig, fifo: bool, seed: int = 1) -> Lane:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    lane = Lane("uplink", cfg, seed, fifo, sock, None)
    sock.close()
    return lane


@pytest.mark.unit
def test_lane_fifo_and_seeded_randomness() -> None:
    cfg = DirectionConfig(delay=0.05, jitter=0.02, loss=0.2, duplicate=0.1)
    a, b, c = _lane(cfg, True), _lane(cfg, True), _lane(cfg, False)
    for i in range(2000):
        for lane in (a, b, c):
            lane.ingest(b"x", i * 1e-3)
    assert a.heap == b.heap  # same seed: same drops, jitter and duplicates
    assert 0.15 < a.stats.dropped / 2000 < 0.25
    assert 0.05 < a.stats.duplicated / 1600 < 0.15
    fifo = [item[2] for item in sorted(a.heap)]  # release order -> sequence numbers
    assert fifo == sorted(fifo)
    free = [item[2] for item in sorted(c.heap)]
    assert free != sorted(free)  # jitter 20 ms at 1 ms spacing: overtaking happens
    assert all(0.03 - 1e-9 <= r - s <= 0.07 + 1e-9 for r, _o, _q, s, _d in c.heap)


# --------------------------------------------------------------------------- CLI errors
@pytest.mark.parametrize(
    "args",
    [
        ["--ground", "tcp:127.0.0.1:14550"],
        ["--vehicle", "udpout:127.0.0.1"],
        ["--uplink-delay", "-0.1"],
        ["--downlink-delay", "inf"],
        ["--loss", "1.5"],
        ["--downlink-duplicate", "-0.1"],
        ["--jitter", "abc"],
        ["--stats-interval", "-1"],
        ["--no-such-flag"],
        ["--ground", "udpin:127.0.0.1:0", "--stats-json", "/nonexistent-dir/x/stats.json"],
    ],
)
@pytest.mark.process
def test_bad_arguments_exit_2_with_one_line(args: list[str]) -> None:
    res = run_module("link", *args, timeout=30)
    assert res.returncode == 2
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("link: error:"), res.stderr
    assert "Traceback" not in res.stderr


@pytest.mark.process
def test_port_in_use_exit_2() -> None:
    with udp_socket() as busy:
        port = busy.getsockname()[1]
        res = run_module("link", "--ground", f"udpin:127.0.0.1:{port}", timeout=30)
    assert res.returncode == 2
    assert res.stderr.count("\n") == 1 and "in use" in res.stderr, res.stderr
    assert "Traceback" not in res.stderr


# --------------------------------------------------------------------------- integration
@pytest.mark.process
def test_delays_match_settings_and_json(tmp_path: Path) -> None:
    with udp_socket() as vehicle, udp_socket() as ground:
        with link(tmp_path, "--uplink-delay", "0.1", "--downlink-delay", "0.05",
                  vehicle_port=vehicle.getsockname()[1]) as lk:
            up, down = round_trip(ground, lk.ground_addr, vehicle, rate=300, seconds=1.5)
            doc = lk.stop_clean()
    assert len(up) >= 400 and len(down) >= 400
    assert abs(median(up) - 0.100) < 0.002
    assert abs(median(down) - 0.050) < 0.002
    assert doc is not None and doc["final"] is True
    assert {"config", "uplink", "downlink", "duration_s"} <= doc.keys()
    for name, delay_ms in (("uplink", 100.0), ("downlink", 50.0)):
        d = doc[name]
        assert JSON_DIRECTION_KEYS <= d.keys()
        assert {"p50", "p99", "max", "mean"} <= d["delay_ms"].keys()
        assert {"p50", "p99", "max"} <= d["delay_error_ms"].keys()
        assert d["packets_in"] == d["packets_out"] >= 400
        assert abs(d["delay_ms"]["p50"] - delay_ms) < 0.5
        # spec: p99 < 1 ms at 300/s (see tests/bench); loose here for a shared, noisy host
        assert d["delay_error_ms"]["p99"] < 5.0
        assert d["delay_error_ms"]["p50"] < 0.5
    assert doc["config"]["uplink"]["delay"] == 0.1


def _loss_run(tmp_path: Path, seed: str) -> tuple[list[int], dict[str, Any]]:
    with udp_socket() as vehicle, udp_socket() as ground:
        with link(tmp_path, "--uplink-delay", "0", "--loss", "0.25", "--seed", seed,
                  vehicle_port=vehicle.getsockname()[1]) as lk:
            got = send_seqs(ground, lk.ground_addr, vehicle, 2000)
            doc = lk.stop_clean()
    assert doc is not None
    return got, doc


@pytest.mark.process
def test_loss_fraction_and_repeatable_with_seed(tmp_path: Path) -> None:
    first, doc = _loss_run(tmp_path, "7")
    second, _ = _loss_run(tmp_path, "7")
    other, _ = _loss_run(tmp_path, "8")
    assert 0.21 < 1 - len(first) / 2000 < 0.29
    assert doc["uplink"]["dropped"] == 2000 - len(first)
    assert doc["uplink"]["packets_in"] == 2000
    assert first == second  # same seed, same drop pattern
    assert first != other


@pytest.mark.process
def test_duplicates(tmp_path: Path) -> None:
    with udp_socket() as vehicle, udp_socket() as ground:
        with link(tmp_path, "--uplink-delay", "0", "--duplicate", "0.3",
                  vehicle_port=vehicle.getsockname()[1]) as lk:
            got = send_seqs(ground, lk.ground_addr, vehicle, 1000)
            doc = lk.stop_clean()
    assert doc is not None
    assert set(got) == set(range(1000))
    extra = len(got) - 1000
    assert 0.24 < extra / 1000 < 0.36
    assert doc["uplink"]["duplicated"] == extra
    assert doc["uplink"]["packets_out"] == len(got)


@pytest.mark.parametrize("reorder", [False, True])
@pytest.mark.process
def test_fifo_kept_with_jitter_unless_reorder(tmp_path: Path, reorder: bool) -> None:
    extra = ["--reorder"] if reorder else []
    with udp_socket() as vehicle, udp_socket() as ground:
        with link(tmp_path, "--uplink-delay", "0.02", "--jitter", "0.01", *extra,
                  vehicle_port=vehicle.getsockname()[1]) as lk:
            got = send_seqs(ground, lk.ground_addr, vehicle, 300, burst=2, pause=0.001)
            doc = lk.stop_clean()
    assert doc is not None
    assert sorted(got) == list(range(300))
    if reorder:
        assert got != sorted(got)
        assert doc["uplink"]["reordered"] > 0
    else:
        assert got == sorted(got)
        assert doc["uplink"]["reordered"] == 0


@pytest.mark.process
def test_sigint_also_clean(tmp_path: Path) -> None:
    with udp_socket() as vehicle:
        with link(tmp_path, vehicle_port=vehicle.getsockname()[1]) as lk:
            doc = lk.stop_clean(signal.SIGINT)
    assert doc is not None and doc["final"] is True
    assert any("uplink:" in line for line in lk.lines)  # final summary printed


@pytest.mark.process
def test_garbage_oversized_and_empty_datagrams_are_forwarded(tmp_path: Path) -> None:
    payloads = [b"", os.urandom(65507), b"\xfd\xff" + os.urandom(30), b"\xfe" * 300]
    payloads += [os.urandom(n) for n in range(1, 200, 7)]
    with udp_socket() as vehicle, udp_socket() as ground:
        with link(tmp_path, "--uplink-delay", "0.01",
                  vehicle_port=vehicle.getsockname()[1]) as lk:
            for p in payloads:
                ground.sendto(p, lk.ground_addr)
                time.sleep(0.001)
            got = recv_all(vehicle)
            assert lk.proc.poll() is None
            doc = lk.stop_clean()
    assert got == payloads
    assert doc is not None and doc["uplink"]["bytes_out"] == sum(map(len, payloads))


@pytest.mark.process
def test_vehicle_not_up_yet(tmp_path: Path) -> None:
    port = free_udp_port()
    with udp_socket() as ground:
        with link(tmp_path, "--uplink-delay", "0", vehicle_port=port) as lk:
            for i in range(50):  # nobody listens: ICMP port unreachable
                ground.sendto(SEQ.pack(i, 0.0), lk.ground_addr)
            time.sleep(0.2)
            assert lk.proc.poll() is None
            with udp_socket(port) as vehicle:
                got = send_seqs(ground, lk.ground_addr, vehicle, 50)
            doc = lk.stop_clean()
    assert sorted(got) == list(range(50))
    assert doc is not None and doc["uplink"]["packets_in"] == 100


@pytest.mark.process
def test_ground_udpout_vehicle_udpin(tmp_path: Path) -> None:
    with udp_socket() as ground, udp_socket() as vehicle:
        gport = ground.getsockname()[1]
        with link(tmp_path, "--vehicle", "udpin:127.0.0.1:0", "--uplink-delay", "0",
                  ground=f"udpout:127.0.0.1:{gport}") as lk:
            assert lk.ready.group(1) == "udpout" and lk.ready.group(4) == "udpin"
            vehicle.sendto(b"telemetry", lk.vehicle_addr)  # downlink to the fixed ground
            assert select.select([ground], [], [], 2.0)[0]
            data, link_ground_side = ground.recvfrom(65536)
            assert data == b"telemetry"
            ground.sendto(b"command", link_ground_side)  # uplink to the learned vehicle
            assert select.select([vehicle], [], [], 2.0)[0]
            assert vehicle.recv(65536) == b"command"
            lk.stop_clean()


@pytest.mark.process
def test_non_loopback_bind_warns(tmp_path: Path) -> None:
    with udp_socket() as vehicle:
        with link(tmp_path, vehicle_port=vehicle.getsockname()[1],
                  ground="udpin:0.0.0.0:0") as lk:
            lk.stop_clean()
    assert any("binding to 0.0.0.0: reachable from the network" in line for line in lk.lines)


@pytest.mark.process
def test_periodic_summary_and_json_refresh(tmp_path: Path) -> None:
    with udp_socket() as vehicle, udp_socket() as ground:
        with link(tmp_path, "--stats-interval", "0.2", "--uplink-delay", "0.01",
                  vehicle_port=vehicle.getsockname()[1]) as lk:
            send_seqs(ground, lk.ground_addr, vehicle, 100, burst=10, pause=0.01)
            time.sleep(1.3)
            live = json.loads((tmp_path / "stats.json").read_text())
            doc = lk.stop_clean()
    assert live["final"] is False and live["uplink"]["packets_out"] == 100
    periodic = [line for line in lk.lines if re.match(r"link: \d+s uplink", line)]
    assert len(periodic) >= 2
    assert doc is not None and doc["final"] is True


@pytest.mark.process
def test_mavlink_message_counts(tmp_path: Path) -> None:
    from pymavlink.dialects.v20 import ardupilotmega as dialect

    mav = dialect.MAVLink(None, srcSystem=255, srcComponent=190)
    frames = [dialect.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3).pack(mav) for _ in range(20)]
    frames += [dialect.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)
               .pack(mav) for _ in range(5)]
    with udp_socket() as vehicle, udp_socket() as ground:
        with link(tmp_path, "--uplink-delay", "0.005",
                  vehicle_port=vehicle.getsockname()[1]) as lk:
            for f in frames:
                ground.sendto(f, lk.ground_addr)
                time.sleep(0.002)
            assert recv_all(vehicle) == frames
            doc = lk.stop_clean()
    assert doc is not None
    assert doc["uplink"]["messages"] == {"COMMAND_LONG": 5, "HEARTBEAT": 20}
