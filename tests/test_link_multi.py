"""Tests of ``link --links N``: N independent links driven by one process and one loop.

Real ``python -m link`` processes on 127.0.0.1 with blocks of consecutive free ports; the
helpers (sockets, the process wrapper, datagram format) come from ``test_link``.
"""

from __future__ import annotations

import json
import re
import select
import signal
import socket
import struct
import subprocess
import time
from pathlib import Path

import pytest

from link.config import ConfigError, LinkConfig, numbered_path, parse_endpoint, replicate_links
from link.multi import LinkGroup
from link.proxy import LinkProxy
from tests.support import LinkProc, free_udp_port, free_udp_ports, run_module, udp_socket
from tests.support.datagrams import median, recv_all, send_seqs
from tests.support.procs import MULTI_LINK_READY

#: Datagram of these tests: link index, sequence number, send time (time.monotonic, s).
TAGGED = struct.Struct("!IId")
LINKS = 3
PER_LINK = 40
UPLINK_S = 0.05
DOWNLINK_S = 0.02
#: Allowed deviation (s) of the median measured delay from the configured one.
DELAY_TOLERANCE = 0.005


# --------------------------------------------------------------------------- helpers
def exchange(grounds: list[socket.socket], vehicles: list[socket.socket], gport: int,
             count: int) -> tuple[list[list[float]], list[list[float]]]:
    """Every link's ground sends *count* tagged datagrams, its vehicle echoes each one.

    Asserts that every datagram arrives on the sockets of its own link only.

    Returns
    -------
    tuple
        Per link, the uplink and the downlink delays (s).
    """
    up: list[list[float]] = [[] for _ in grounds]
    down: list[list[float]] = [[] for _ in grounds]
    owner = {s: ("vehicle", k) for k, s in enumerate(vehicles)}
    owner.update({s: ("ground", k) for k, s in enumerate(grounds)})
    sent = 0
    next_send = time.monotonic()
    end = None
    while end is None or time.monotonic() < end:
        if sent < count and time.monotonic() >= next_send:
            for k, g in enumerate(grounds):
                g.sendto(TAGGED.pack(k, sent, time.monotonic()), ("127.0.0.1", gport + k))
            sent += 1
            next_send += 0.005
            if sent == count:
                end = time.monotonic() + UPLINK_S + DOWNLINK_S + 0.5
        for s in select.select(list(owner), [], [], 0.001)[0]:
            data, src = s.recvfrom(65536)
            t = time.monotonic()
            side, k = owner[s]
            link_index, _seq, t0 = TAGGED.unpack(data[: TAGGED.size])
            assert link_index == k, f"datagram of link {link_index} arrived on the {side} of link {k}"
            if side == "vehicle":
                up[k].append(t - t0)
                s.sendto(TAGGED.pack(k, _seq, t), src)  # reply to the link's vehicle side
            else:
                down[k].append(t - t0)
    return up, down


def run_link(*args: str) -> subprocess.CompletedProcess[str]:
    """Run ``python -m link ARGS`` to completion (for the bad-input cases)."""
    return run_module("link", *args, timeout=30)


def assert_usage_error(res: subprocess.CompletedProcess[str], fragment: str) -> None:
    """Exit 2 with a single ``link: error:`` line containing *fragment*."""
    assert res.returncode == 2, res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("link: error:"), res.stderr
    assert fragment in lines[0], res.stderr
    assert "Traceback" not in res.stderr


# --------------------------------------------------------------------------- unit tests
@pytest.mark.unit
def test_replicate_links_ports_seeds_and_files() -> None:
    base = LinkConfig(ground=parse_endpoint("udpin:127.0.0.1:14550", "ground"),
                      vehicle=parse_endpoint("udpout:127.0.0.1:14600", "vehicle"),
                      seed=7, stats_json="out/stats.json")
    assert replicate_links(base, 1) == [base]
    cfgs = replicate_links(base, 3)
    assert [c.ground.port for c in cfgs] == [14550, 14551, 14552]
    assert [c.vehicle.port for c in cfgs] == [14600, 14601, 14602]
    assert [c.seed for c in cfgs] == [7, 8, 9]
    assert [c.stats_json for c in cfgs] == ["out/stats-1.json", "out/stats-2.json", "out/stats-3.json"]
    assert all(c.uplink == base.uplink and c.downlink == base.downlink for c in cfgs)
    assert numbered_path("stats", 2) == "stats-2"
    with pytest.raises(ConfigError, match="overlap"):
        replicate_links(base, 51)  # ground 14550..14600 reaches the vehicle port 14600


@pytest.mark.unit
def test_failed_open_closes_the_links_already_bound() -> None:
    base, held = free_udp_ports(3, hold=True)
    held[0].close()
    held[1].close()  # the third port stays busy
    try:
        cfg = LinkConfig(ground=parse_endpoint(f"udpin:127.0.0.1:{base}", "ground"),
                         vehicle=parse_endpoint(f"udpout:127.0.0.1:{free_udp_port()}", "vehicle"))
        links = [LinkProxy(c, log=lambda _line: None) for c in replicate_links(cfg, 3)]
        group = LinkGroup(links)
        with pytest.raises(ConfigError, match="in use"):
            group.open()
        assert not any(lk.is_open for lk in links)
        with udp_socket(base), udp_socket(base + 1):  # released again
            pass
    finally:
        held[2].close()


# --------------------------------------------------------------------------- bad input
@pytest.mark.parametrize(
    ("args", "fragment"),
    [
        (["--links", "0"], "--links"),
        (["--links", "65"], "--links"),
        (["--links", "3", "--ground", "udpin:127.0.0.1:65534"], "65535"),
        (["--links", "2", "--vehicle", "udpout:127.0.0.1:65535"], "65535"),
    ],
)
@pytest.mark.process
def test_bad_link_count_or_port_overflow_exit_2(args: list[str], fragment: str) -> None:
    assert_usage_error(run_link(*args), fragment)


@pytest.mark.process
def test_port_in_use_in_a_later_link_exit_2() -> None:
    base, held = free_udp_ports(3, hold=True)
    held[0].close()
    held[1].close()
    try:
        res = run_link("--links", "3", "--ground", f"udpin:127.0.0.1:{base}")
    finally:
        held[2].close()
    assert_usage_error(res, "in use")
    assert str(base + 2) in res.stderr


# --------------------------------------------------------------------------- integration
@pytest.mark.process
def test_three_links_isolated_delays_and_stats(tmp_path: Path) -> None:
    gport, _ = free_udp_ports(LINKS, hold=False)
    vport, vehicles = free_udp_ports(LINKS, hold=True)
    grounds = [udp_socket() for _ in range(LINKS)]
    stats = tmp_path / "stats.json"
    lk = LinkProc(
        ["--links", str(LINKS), "--ground", f"udpin:127.0.0.1:{gport}",
         "--vehicle", f"udpout:127.0.0.1:{vport}", "--uplink-delay", str(UPLINK_S),
         "--downlink-delay", str(DOWNLINK_S), "--stats-json", str(stats), "--stats-interval", "0.3"],
        None, ready_pattern=MULTI_LINK_READY,
    )
    try:
        assert lk.ready.group(1) == str(LINKS)
        assert lk.ready.group(2) == f"udpin:127.0.0.1:{gport}..{gport + LINKS - 1}"
        assert lk.ready.group(3) == f"udpout:127.0.0.1:{vport}..{vport + LINKS - 1}"
        up, down = exchange(grounds, vehicles, gport, PER_LINK)
        time.sleep(0.4)  # one periodic report
        lk.proc.send_signal(signal.SIGUSR1)  # blackout on, on every link
        time.sleep(0.2)
        lk.stop_clean(signal.SIGINT)
    finally:
        lk.kill()
        for s in [*grounds, *vehicles]:
            s.close()
    for k in range(LINKS):
        assert len(up[k]) == PER_LINK and len(down[k]) == PER_LINK, (k, len(up[k]), len(down[k]))
        assert abs(median(up[k]) - UPLINK_S) < DELAY_TOLERANCE, (k, median(up[k]))
        assert abs(median(down[k]) - DOWNLINK_S) < DELAY_TOLERANCE, (k, median(down[k]))
    assert not stats.exists()
    for k in range(LINKS):
        doc = json.loads(Path(numbered_path(str(stats), k + 1)).read_text())
        assert doc["final"] is True
        assert doc["config"]["ground"] == f"udpin:127.0.0.1:{gport + k}"
        assert doc["config"]["vehicle"] == f"udpout:127.0.0.1:{vport + k}"
        assert doc["config"]["seed"] == k
        for name, delay_ms in (("uplink", UPLINK_S * 1e3), ("downlink", DOWNLINK_S * 1e3)):
            d = doc[name]
            assert d["packets_in"] == d["packets_out"] == PER_LINK, (k, name, d)
            assert abs(d["delay_ms"]["p50"] - delay_ms) < 1.0
        label = f"link[{k + 1}]:"
        assert any(line.startswith(f"{label} uplink: in {PER_LINK} out {PER_LINK}") for line in lk.lines)
        assert any(line.startswith(f"{label} downlink: in {PER_LINK} out {PER_LINK}") for line in lk.lines)
        assert any(re.match(rf"{re.escape(label)} \d+s uplink", line) for line in lk.lines)
        assert any(line.startswith(f"{label} blackout on") for line in lk.lines)


@pytest.mark.process
def test_link_k_uses_seed_plus_k() -> None:
    """Link 2 of ``--seed 5 --links 2`` drops exactly what a single link with seed 6 drops."""
    args = ["--uplink-delay", "0", "--loss", "0.3", "--stats-interval", "0"]
    gport, _ = free_udp_ports(2, hold=False)
    vport, vehicles = free_udp_ports(2, hold=True)
    with udp_socket() as ground:
        multi = LinkProc(["--links", "2", "--seed", "5", "--ground", f"udpin:127.0.0.1:{gport}",
                          "--vehicle", f"udpout:127.0.0.1:{vport}", *args], None, ready_pattern=MULTI_LINK_READY)
        try:
            got_multi = send_seqs(ground, ("127.0.0.1", gport + 1), vehicles[1], 300)
            assert recv_all(vehicles[0], idle=0.1) == []  # nothing crossed to link 1
            multi.stop_clean()
        finally:
            multi.kill()
        single = LinkProc(["--seed", "6", "--ground", "udpin:127.0.0.1:0",
                           "--vehicle", f"udpout:127.0.0.1:{vport + 1}", *args], None)
        try:
            got_single = send_seqs(ground, single.ground_addr, vehicles[1], 300)
            single.stop_clean()
        finally:
            single.kill()
            for s in vehicles:
                s.close()
    assert 0.2 < 1 - len(got_single) / 300 < 0.4
    assert got_multi == got_single


@pytest.mark.unit
def test_a_drain_stops_reading_once_the_next_release_is_due() -> None:
    """A receive batch is cut short when a release falls due, so the release does not wait for the batch."""
    cfg = LinkConfig(ground=parse_endpoint(f"udpin:127.0.0.1:{free_udp_port()}", "ground"),
                     vehicle=parse_endpoint(f"udpout:127.0.0.1:{free_udp_port()}", "vehicle"))
    lk = LinkProxy(cfg, log=lambda _line: None)
    lk.bind()
    try:
        gsock, drain_ground = lk.readers()[0]
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
            for k in range(6):
                tx.sendto(bytes([k]), gsock.getsockname())
            time.sleep(0.05)
            assert lk.up is not None
            lk.drain_until = time.monotonic() - 1.0  # a release is already due
            drain_ground()
            assert lk.up.stats.packets_in == 1
            lk.drain_until = float("inf")  # nothing due: the batch goes on
            drain_ground()
            assert lk.up.stats.packets_in == 6
    finally:
        lk.close()
