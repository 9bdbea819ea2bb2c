"""Precision benchmark of the link proxy (run it directly; not collected by pytest).

Usage
-----
::

    python tests/bench/bench_link.py                      # 3 runs x 10 s, 2000/s each way
    python tests/bench/bench_link.py --runs 1 --duration 5 --rate 300
    python tests/bench/bench_link.py --mavlink            # MAVLink payloads (decoded)
    python tests/bench/bench_link.py -- --spin-ms 0.3     # extra arguments for link

One process plays both the ground station and the vehicle: it sends ``--rate``
datagrams/s in each direction through a real ``python -m link`` subprocess.  Each
payload carries a sequence number and the wall-clock send time taken just before
``sendto``; arrivals are stamped by the kernel (``SO_TIMESTAMPNS``, the same clock), so
the benchmark's own scheduling latency does not pollute the measurement.  Reported per
direction: added-delay error (measured delay minus the configured delay) p50/p99/max and
the count above 0.5 ms, reordered, lost and duplicated datagrams, plus the proxy's own
view (``delay_error_ms`` of its JSON), its CPU use (``/proc/PID/stat`` utime+stime over
the sending window, % of one core), how long it waited on a run queue and how often it
was preempted (``/proc/PID/schedstat``, ``/proc/PID/status``): on a shared host the tail
of the error follows the run-queue wait, not the proxy's own timing.
"""

from __future__ import annotations

import argparse
import json
import os
import select
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)
PAYLOAD = struct.Struct("!Bqd")  # direction, seq, send time (time.time())
UP, DOWN = 0, 1
NAMES = ("uplink", "downlink")
CLK_TCK = os.sysconf("SC_CLK_TCK")


@dataclass
class Flow:
    """Datagrams of one direction: what was sent and what arrived."""

    sent: int = 0
    seqs: list[int] = field(default_factory=list)
    t_send: list[float] = field(default_factory=list)
    t_recv: list[float] = field(default_factory=list)


class Codec:
    """Payload encoder/decoder: raw struct, or a MAVLink SYSTEM_TIME via pymavlink."""

    def __init__(self, mavlink: bool, size: int) -> None:
        self.size = size
        self.mav = None
        if mavlink:
            from pymavlink.dialects.v20 import ardupilotmega as dialect

            self.dialect = dialect
            self.mav = dialect.MAVLink(None, srcSystem=1, srcComponent=1)
            self.parsers = [dialect.MAVLink(None) for _ in NAMES]

    def encode(self, direction: int, seq: int, t_send: float) -> bytes:
        """Build a payload."""
        if self.mav is None:
            raw = PAYLOAD.pack(direction, seq, t_send)
            return raw + b"\x00" * max(0, self.size - len(raw))
        # time_unix_usec carries the send time in ns, time_boot_ms direction and seq
        msg = self.dialect.MAVLink_system_time_message(
            int(t_send * 1e9), ((seq if seq >= 0 else 0x7FFFFFFF) << 1) | direction
        )
        return msg.pack(self.mav)

    def decode(self, data: bytes, direction: int) -> tuple[int, float] | None:
        """Return ``(seq, send_time)`` or ``None`` for a foreign datagram."""
        if self.mav is None:
            if len(data) < PAYLOAD.size:
                return None
            d, seq, t_send = PAYLOAD.unpack_from(data)
            return (seq, t_send) if d == direction else None
        msgs = self.parsers[direction].parse_buffer(data) or []
        for m in msgs:
            if m.get_type() == "SYSTEM_TIME" and (m.time_boot_ms & 1) == direction:
                return m.time_boot_ms >> 1, m.time_unix_usec * 1e-9
        return None


def _socket(bind_port: int = 0) -> socket.socket:
    """UDP socket on 127.0.0.1 with kernel receive timestamps and big buffers."""
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", bind_port))
    s.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
    for opt in (socket.SO_RCVBUF, socket.SO_SNDBUF):
        s.setsockopt(socket.SOL_SOCKET, opt, 4 * 1024 * 1024)
    s.setblocking(False)
    return s


def _recv_all(sock: socket.socket, flow: Flow, codec: Codec, direction: int) -> socket.socket:
    """Read every pending datagram of *sock* into *flow*; return the last source."""
    src = None
    while True:
        try:
            data, anc, _flags, src = sock.recvmsg(65536, 64)
        except BlockingIOError:
            return src
        t_recv = time.time()
        for level, kind, payload in anc:
            if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS:
                sec, nsec = struct.unpack_from("@qq", payload)
                t_recv = sec + nsec * 1e-9
        item = codec.decode(data, direction)
        if item is not None:
            flow.seqs.append(item[0])
            flow.t_send.append(item[1])
            flow.t_recv.append(t_recv)


def _cpu_ticks(pid: int) -> int:
    """utime + stime of *pid* in clock ticks."""
    with open(f"/proc/{pid}/stat", encoding="ascii") as fh:
        fields = fh.read().rsplit(")", 1)[1].split()
    return int(fields[11]) + int(fields[12])


def _sched(pid: int) -> tuple[float, int]:
    """Time (s) *pid* waited on a run queue, and its involuntary context switches."""
    with open(f"/proc/{pid}/schedstat", encoding="ascii") as fh:
        run_delay = int(fh.read().split()[1]) * 1e-9
    nvcsw = 0
    with open(f"/proc/{pid}/status", encoding="ascii") as fh:
        for line in fh:
            if line.startswith("nonvoluntary_ctxt_switches"):
                nvcsw = int(line.split()[1])
    return run_delay, nvcsw


def _start_link(args: argparse.Namespace, vport: int, stats: str) -> tuple[subprocess.Popen, int]:
    """Start the link subprocess; return it and its ground port."""
    cmd = [
        sys.executable, "-m", "link",
        "--ground", "udpin:127.0.0.1:0", "--vehicle", f"udpout:127.0.0.1:{vport}",
        "--uplink-delay", str(args.uplink_delay), "--downlink-delay", str(args.downlink_delay),
        "--stats-json", stats, "--stats-interval", "0",
        *([] if args.verbose else ["--quiet"]), *args.link_args,
    ]
    proc = subprocess.Popen(cmd, stderr=subprocess.PIPE, text=True)
    line = proc.stderr.readline()
    if "<->" not in line:
        proc.kill()
        raise SystemExit(f"link did not start: {line!r} {proc.stderr.read()}")
    echo = sys.stderr if args.verbose else None
    threading.Thread(target=_copy_lines, args=(proc.stderr, echo), daemon=True).start()
    ground = line.split()[2]  # "udpin:127.0.0.1:PORT"
    return proc, int(ground.split(":")[2])


def _copy_lines(src: Any, dst: Any) -> None:
    """Drain the link's stderr (so it never blocks), echoing it if *dst* is given."""
    for line in src:
        if dst is not None:
            dst.write(line)


def _handshake(g: socket.socket, v: socket.socket, gport: int, codec: Codec) -> Any:
    """Send uplink datagrams until the vehicle side has learned the link's address."""
    deadline = time.monotonic() + 5.0
    while time.monotonic() < deadline:
        g.sendto(codec.encode(UP, -1, time.time()), ("127.0.0.1", gport))
        if select.select([v], [], [], 0.3)[0]:
            _data, src = v.recvfrom(65536)
            while select.select([v], [], [], 0.2)[0]:  # flush the rest of the warm-up
                v.recvfrom(65536)
            return src
    raise SystemExit("no datagram made it through the link")


def run_once(args: argparse.Namespace, codec: Codec) -> dict[str, Any]:
    """One benchmark run; returns its figures."""
    v = _socket()
    g = _socket()
    fd, stats_path = tempfile.mkstemp(prefix="bench-link-", suffix=".json")
    os.close(fd)
    proc, gport = _start_link(args, v.getsockname()[1], stats_path)
    try:
        link_v = _handshake(g, v, gport, codec)
        flows = (Flow(), Flow())
        ticks0, t0, cpu0 = _cpu_ticks(proc.pid), time.monotonic(), os.times()
        sched0 = _sched(proc.pid)
        _pump(args, codec, g, v, ("127.0.0.1", gport), link_v, flows)
        ticks1, t1, cpu1 = _cpu_ticks(proc.pid), time.monotonic(), os.times()
        sched1 = _sched(proc.pid)
        _drain(args, codec, g, v, flows)
        proc.send_signal(signal.SIGTERM)
        rc = proc.wait(timeout=10)
        with open(stats_path, encoding="utf-8") as fh:
            link_stats = json.load(fh)
    finally:
        if proc.poll() is None:
            proc.kill()
        os.unlink(stats_path)
        g.close()
        v.close()
    wall = t1 - t0
    out: dict[str, Any] = {
        "rc": rc,
        "link_cpu": 100.0 * (ticks1 - ticks0) / CLK_TCK / wall,
        "bench_cpu": 100.0 * (cpu1.user - cpu0.user + cpu1.system - cpu0.system) / wall,
        "runq_ms": (sched1[0] - sched0[0]) * 1e3,
        "preempted": sched1[1] - sched0[1],
    }
    delays = (args.uplink_delay, args.downlink_delay)
    for d, name in enumerate(NAMES):
        out[name] = _flow_figures(flows[d], delays[d])
        out[name]["link"] = link_stats[name]
    out["scheduler"] = link_stats["scheduler"]
    return out


def _pump(
    args: argparse.Namespace, codec: Codec, g: socket.socket, v: socket.socket,
    g_dest: Any, v_dest: Any, flows: tuple[Flow, Flow],
) -> None:
    """Send at the configured rate in both directions for the duration; receive."""
    period = 1.0 / args.rate
    start = time.monotonic()
    end = start + args.duration
    next_send = start
    senders = ((g, g_dest, flows[UP]), (v, v_dest, flows[DOWN]))
    while True:
        now = time.monotonic()
        if now >= end:
            return
        while next_send <= now:
            for d, (sock, dest, flow) in enumerate(senders):
                sock.sendto(codec.encode(d, flow.sent, time.time()), dest)
                flow.sent += 1
            next_send += period
        timeout = max(0.0, min(next_send, end) - time.monotonic())
        for s in select.select([g, v], [], [], timeout)[0]:
            if s is v:
                _recv_all(v, flows[UP], codec, UP)
            else:
                _recv_all(g, flows[DOWN], codec, DOWN)


def _drain(
    args: argparse.Namespace, codec: Codec, g: socket.socket, v: socket.socket,
    flows: tuple[Flow, Flow],
) -> None:
    """Receive the datagrams still in flight."""
    end = time.monotonic() + max(args.uplink_delay, args.downlink_delay) + 0.5
    while time.monotonic() < end:
        for s in select.select([g, v], [], [], 0.05)[0]:
            if s is v:
                _recv_all(v, flows[UP], codec, UP)
            else:
                _recv_all(g, flows[DOWN], codec, DOWN)


def _flow_figures(flow: Flow, delay: float) -> dict[str, float]:
    """Error percentiles (ms), reorders, losses and duplicates of one direction."""
    seqs = np.asarray(flow.seqs, dtype=np.int64)
    err = (np.asarray(flow.t_recv) - np.asarray(flow.t_send) - delay) * 1e3
    unique = np.unique(seqs[seqs >= 0]).size if seqs.size else 0
    reordered = int(np.sum(seqs[1:] < np.maximum.accumulate(seqs)[:-1])) if seqs.size else 0
    return {
        "sent": flow.sent,
        "received": int(seqs.size),
        "lost": flow.sent - unique,
        "duplicates": int(seqs.size) - unique,
        "reordered": reordered,
        "p50": float(np.percentile(err, 50)) if err.size else float("nan"),
        "p99": float(np.percentile(err, 99)) if err.size else float("nan"),
        "max": float(err.max()) if err.size else float("nan"),
        "late_0_5": int(np.sum(err > 0.5)),
    }


HEADER = (
    "run dir        sent   recv lost  dup reord |  e2e error ms: p50    p99    max >0.5ms "
    "| link error ms: p50    p99    max | link cpu% runq-ms preempt | bench cpu%"
)


def _print_run(i: int, r: dict[str, Any]) -> None:
    """Print one run's table rows."""
    for name in NAMES:
        f = r[name]
        lk = r[name]["link"]["delay_error_ms"]
        print(
            f"{i:>3} {name:<8} {f['sent']:>6} {f['received']:>6} {f['lost']:>4} "
            f"{f['duplicates']:>4} {f['reordered']:>5} | {f['p50']:>19.3f} {f['p99']:>6.3f} "
            f"{f['max']:>6.2f} {f['late_0_5']:>6} | {lk['p50']:>19.3f} {lk['p99']:>6.3f} "
            f"{lk['max']:>6.2f} | {r['link_cpu']:>9.1f} {r['runq_ms']:>7.1f} "
            f"{r['preempted']:>7} | {r['bench_cpu']:>10.1f}"
        )


def _print_spread(results: list[dict[str, Any]]) -> None:
    """Print min..max over the runs of the key figures."""
    print("\nspread over runs (min .. max):")
    for name in NAMES:
        for key in ("p50", "p99", "max"):
            vals = [r[name][key] for r in results]
            print(f"  {name:<8} e2e error {key:<3} {min(vals):7.3f} .. {max(vals):7.3f} ms")
        vals = [r[name]["link"]["delay_error_ms"]["p99"] for r in results]
        print(f"  {name:<8} link-internal p99 {min(vals):7.3f} .. {max(vals):7.3f} ms")
    cpu = [r["link_cpu"] for r in results]
    print(f"  link cpu {min(cpu):.1f} .. {max(cpu):.1f} % of one core")
    margin = [r["scheduler"]["spin_margin_ms"] for r in results]
    print(f"  adapted spin margin {min(margin):.3f} .. {max(margin):.3f} ms")


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    """Command line of the benchmark (arguments after ``--`` go to link)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    link_args: list[str] = []
    if "--" in argv:
        cut = argv.index("--")
        argv, link_args = argv[:cut], argv[cut + 1:]
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--rate", type=float, default=2000.0, help="datagrams/s each way")
    p.add_argument("--duration", type=float, default=10.0, help="seconds of sending per run")
    p.add_argument("--runs", type=int, default=3)
    p.add_argument("--uplink-delay", type=float, default=0.1)
    p.add_argument("--downlink-delay", type=float, default=0.05)
    p.add_argument("--size", type=int, default=40, help="payload bytes (raw mode)")
    p.add_argument("--mavlink", action="store_true", help="MAVLink SYSTEM_TIME payloads")
    p.add_argument("--verbose", action="store_true", help="show the link's stderr")
    args = p.parse_args(argv)
    args.link_args = link_args
    return args


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark and print the table."""
    args = parse_args(argv)
    codec = Codec(args.mavlink, args.size)
    print(
        f"link benchmark: {args.rate:.0f} datagrams/s each way, {args.duration:.0f} s x "
        f"{args.runs} runs, uplink {args.uplink_delay * 1e3:.0f} ms, downlink "
        f"{args.downlink_delay * 1e3:.0f} ms, payload "
        f"{'MAVLink SYSTEM_TIME' if args.mavlink else f'{args.size} B raw'}, "
        f"link args {args.link_args}"
    )
    print(f"host load average at start: {os.getloadavg()[0]:.2f} ({os.cpu_count()} cpus)")
    print(HEADER)
    results = []
    for i in range(1, args.runs + 1):
        r = run_once(args, codec)
        results.append(r)
        _print_run(i, r)
    _print_spread(results)
    print(f"host load average at end: {os.getloadavg()[0]:.2f}")
    return 0 if all(r["rc"] == 0 for r in results) else 1


if __name__ == "__main__":
    sys.exit(main())
