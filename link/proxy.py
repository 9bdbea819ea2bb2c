"""The link proxy engine: a single-threaded, precisely timed UDP delay line.

Design
------
One thread runs a ``select`` loop over the ground socket, the vehicle socket and a
signal wake-up socket.  Every datagram is stamped on arrival (with the kernel's receive
timestamp, ``SO_TIMESTAMPNS``, converted to ``time.monotonic()``; or with
``time.monotonic()`` right after ``recvmsg``), gets its release time
``arrival + delay + jitter`` (pushed back to the previous release of the same direction
unless reordering is allowed) and is pushed on that direction's heap.  The loop sleeps in
``select`` until ``spin_ms`` before the earliest release, then busy-polls (``select`` with
a zero timeout, so arrivals are still served) until the release time and sends.
Statistics folding, periodic reports, the JSON refresh and MAVLink decoding run only in
idle gaps of the schedule, so they do not delay releases.
"""

from __future__ import annotations

import ctypes
import gc
import heapq
import math
import os
import random
import select
import signal
import socket
import struct
import sys
import time
from collections.abc import Callable
from datetime import datetime, timezone
from types import FrameType
from typing import Any

from link.config import ConfigError, DirectionConfig, Endpoint, LinkConfig
from link.decode import MessageCounter
from link.stats import DirectionStats, write_json_atomic

#: Linux values (the ``socket`` module does not export them on every Python).
SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)
SCM_TIMESTAMPNS = getattr(socket, "SCM_TIMESTAMPNS", SO_TIMESTAMPNS)
PR_SET_TIMERSLACK = 29

#: Receive buffer size: one maximal UDP datagram fits.
RECV_BUFSIZE = 65536
#: Kernel socket buffers requested (the kernel caps them at rmem_max / wmem_max).
SOCKET_BUFFER = 4 * 1024 * 1024
#: Datagrams read from one socket before the loop checks the schedule again.
RECV_BATCH = 8
#: Idle time (s) before the next release needed to do housekeeping or decoding.
IDLE_SLACK = 0.002
#: Seconds between folds of the delay samples into the histograms.
FLUSH_PERIOD = 1.0
#: Housekeeping is forced (even without idle time) when overdue by this much (s).
FORCE_AFTER = 1.0
#: The spin margin tracks this quantile of the measured select() wake-up lateness.
SPIN_QUANTILE = 0.95
#: Step (s) of the margin's quantile tracker.
MARGIN_STEP = 5e-6
#: Smallest spin margin (s).
MIN_MARGIN = 20e-6
#: Longest single ``select`` sleep (s).
MAX_WAIT = 0.5
#: Arrival stamps older than this (s) are considered bogus and replaced by "now".
MAX_STAMP_AGE = 5.0

_TIMESPEC = struct.Struct("@qq")
INF = math.inf

Address = tuple[str, int]


class Lane:
    """State of one direction: impairments, randomness, release queue, counters.

    Parameters
    ----------
    name : str
        ``"uplink"`` or ``"downlink"``.
    cfg : DirectionConfig
        The impairments.
    seed : int
        User seed; the generator is ``random.Random(f"{seed}/{name}")``.
    fifo : bool
        Keep the arrival order (no overtaking with jitter).
    sock : socket.socket
        Socket used to send this direction's datagrams.
    dest : tuple or None
        Fixed destination (``udpout`` peer) or ``None`` until learned (``udpin`` peer).
    """

    __slots__ = (
        "name", "cfg", "random", "fifo", "sock", "dest", "stats", "heap", "delay",
        "jitter", "loss", "duplicate", "last_release", "seq_in", "order", "max_seq_out",
        "decoder",
    )

    def __init__(
        self,
        name: str,
        cfg: DirectionConfig,
        seed: int,
        fifo: bool,
        sock: socket.socket,
        dest: Address | None,
    ) -> None:
        self.name = name
        self.cfg = cfg
        self.random = random.Random(f"{seed}/{name}").random
        self.fifo = fifo
        self.sock = sock
        self.dest = dest
        self.stats = DirectionStats(name, cfg)
        self.heap: list[tuple[float, int, int, float, bytes]] = []
        self.delay = cfg.delay
        self.jitter = cfg.jitter
        self.loss = cfg.loss
        self.duplicate = cfg.duplicate
        self.last_release = -INF
        self.seq_in = 0
        self.order = 0
        self.max_seq_out = -1
        self.decoder: MessageCounter | None = None

    def ingest(self, data: bytes, stamp: float) -> None:
        """Apply loss/jitter/duplication to one arrived datagram and queue it.

        Three random numbers are drawn per datagram whatever the settings, so the drop
        pattern for a given seed only depends on the arrival order.

        Parameters
        ----------
        data : bytes
            The datagram.
        stamp : float
            Arrival time (``time.monotonic()`` clock).
        """
        st = self.stats
        st.packets_in += 1
        st.bytes_in += len(data)
        rnd = self.random
        u_loss = rnd()
        u_jitter = rnd()
        u_dup = rnd()
        if u_loss < self.loss:
            st.dropped += 1
            return
        delay = self.delay
        if self.jitter:
            delay += (2.0 * u_jitter - 1.0) * self.jitter
            if delay < 0.0:
                delay = 0.0
        release = stamp + delay
        if self.fifo:
            if release < self.last_release:
                release = self.last_release
            else:
                self.last_release = release
        seq = self.seq_in
        self.seq_in = seq + 1
        heap = self.heap
        order = self.order
        heapq.heappush(heap, (release, order, seq, stamp, data))
        if u_dup < self.duplicate:
            heapq.heappush(heap, (release, order + 1, seq, stamp, data))
            st.duplicated += 1
            order += 1
        self.order = order + 1
        if len(heap) > st.queue_max:
            st.queue_max = len(heap)

    def release_due(self, now: float) -> float:
        """Send every queued datagram whose release time is <= *now*.

        Returns
        -------
        float
            Release time of the next queued datagram, ``inf`` if the queue is empty.
        """
        heap = self.heap
        if not heap or heap[0][0] > now:
            return heap[0][0] if heap else INF
        st = self.stats
        mono = time.monotonic
        sendto = self.sock.sendto
        while heap and heap[0][0] <= now:
            release, _order, seq, stamp, data = heapq.heappop(heap)
            dest = self.dest
            if dest is None:
                st.no_destination += 1
                continue
            sent = mono()
            try:
                sendto(data, dest)
            except OSError:  # includes ConnectionRefused and a full send buffer
                st.socket_errors += 1
                continue
            st.packets_out += 1
            st.bytes_out += len(data)
            if seq < self.max_seq_out:
                st.reordered += 1
            else:
                self.max_seq_out = seq
            st.record(sent - stamp, sent - release)
            if self.decoder is not None:
                self.decoder.offer(data)
        return heap[0][0] if heap else INF


class LinkProxy:
    """UDP proxy between a ground station and a vehicle with emulated link impairments.

    Parameters
    ----------
    config : LinkConfig
        Validated configuration.
    log : callable, optional
        Receives each stderr line (default: write to ``sys.stderr`` and flush).

    Examples
    --------
    >>> proxy = LinkProxy(config)   # doctest: +SKIP
    >>> proxy.open()                # binds; raises ConfigError on failure
    >>> proxy.run()                 # until SIGINT/SIGTERM or proxy.stop()
    0
    """

    def __init__(self, config: LinkConfig, log: Callable[[str], None] | None = None) -> None:
        self.config = config
        self._log = log or _stderr_line
        self._stopping = False
        self._max_margin = config.spin_ms / 1e3
        self._margin = min(self._max_margin, 0.2e-3)
        self._offset = 0.0
        self._stamp_fallbacks = 0
        self._spins = 0
        self._housekeeping_max = 0.0
        self._sleeps = 0
        self.ground_address: Endpoint = config.ground
        self.vehicle_address: Endpoint = config.vehicle
        self._socks: list[socket.socket] = []
        self._wake_r: socket.socket | None = None
        self._wake_w: socket.socket | None = None
        self.up: Lane | None = None
        self.down: Lane | None = None

    # ------------------------------------------------------------------ setup
    def open(self) -> None:
        """Create and bind the sockets.

        Raises
        ------
        ConfigError
            If an address cannot be bound (e.g. port in use) or the stats file is not
            writable.
        """
        cfg = self.config
        try:
            gsock, self.ground_address = self._open_side(cfg.ground, "ground")
            vsock, self.vehicle_address = self._open_side(cfg.vehicle, "vehicle")
        except ConfigError:
            self.close()
            raise
        fifo = not cfg.reorder
        g_dest = _peer(cfg.ground)
        v_dest = _peer(cfg.vehicle)
        self.up = Lane("uplink", cfg.uplink, cfg.seed, fifo, vsock, v_dest)
        self.down = Lane("downlink", cfg.downlink, cfg.seed, fifo, gsock, g_dest)
        if cfg.decode:
            for lane in (self.up, self.down):
                lane.decoder = MessageCounter(lane.stats.messages)
        self._wake_r, self._wake_w = socket.socketpair()
        for s in (self._wake_r, self._wake_w):
            s.setblocking(False)
        self._t0 = time.monotonic()
        self._cpu0 = os.times()
        self._started_at = datetime.now(timezone.utc).isoformat(timespec="seconds")
        if cfg.stats_json:
            try:
                write_json_atomic(cfg.stats_json, self.stats_doc(final=False))
            except OSError as exc:
                self.close()
                raise ConfigError(f"cannot write --stats-json {cfg.stats_json}: {exc}") from None

    def _open_side(self, ep: Endpoint, what: str) -> tuple[socket.socket, Endpoint]:
        """Open the socket of one side; return it and the effective endpoint."""
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._socks.append(sock)
        if ep.mode == "udpin":
            bind_addr: Address = (ep.ip, ep.port)
            if not ep.is_loopback:
                self._log(f"link: warning: binding to {ep.ip}: reachable from the network")
        else:
            bind_addr = ("127.0.0.1" if ep.is_loopback else "0.0.0.0", 0)
        try:
            sock.bind(bind_addr)
        except OSError as exc:
            raise ConfigError(
                f"cannot bind {what} {ep.mode}:{bind_addr[0]}:{bind_addr[1]}: "
                f"{exc.strerror or exc}"
            ) from None
        sock.setblocking(False)
        for opt in (socket.SO_RCVBUF, socket.SO_SNDBUF):
            try:
                sock.setsockopt(socket.SOL_SOCKET, opt, SOCKET_BUFFER)
            except OSError:
                pass
        if self.config.kernel_timestamps:
            try:
                sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
            except OSError:
                pass
        if ep.mode == "udpin":
            ep = ep.with_port(sock.getsockname()[1])
        return sock, ep

    def ready_line(self) -> str:
        """The startup line (printed once the sockets are bound)."""
        cfg = self.config
        line = (
            f"link: ground {self.ground_address} <-> vehicle {self.vehicle_address}, "
            f"uplink {cfg.uplink.delay * 1e3:.1f} ms, downlink {cfg.downlink.delay * 1e3:.1f} ms"
        )
        extras = []
        for name, d in (("uplink", cfg.uplink), ("downlink", cfg.downlink)):
            if d.jitter:
                extras.append(f"{name} jitter {d.jitter * 1e3:.1f} ms")
            if d.loss:
                extras.append(f"{name} loss {d.loss:g}")
            if d.duplicate:
                extras.append(f"{name} duplicate {d.duplicate:g}")
        if cfg.reorder:
            extras.append("reorder")
        if extras:
            line += ", " + ", ".join(extras) + f", seed {cfg.seed}"
        return line

    # ------------------------------------------------------------------ running
    def run(self) -> int:
        """Forward until stopped; print the final summary and write the JSON.

        Returns
        -------
        int
            Exit status (0).
        """
        if self.up is None:
            self.open()
        restore = self._install_signals()
        _reduce_timer_slack()
        gc.collect()
        gc.freeze()
        self._sync_clock()
        self._log(self.ready_line())
        try:
            self._loop()
        finally:
            restore()
            self._finish()
        return 0

    def stop(self) -> None:
        """Ask the loop to stop (safe from signal handlers and other threads)."""
        self._stopping = True
        if self._wake_w is not None:
            try:
                self._wake_w.send(b"\0")
            except OSError:
                pass

    def _install_signals(self) -> Callable[[], None]:
        """Install SIGINT/SIGTERM handlers; return a function restoring the old ones."""

        def handler(_signum: int, _frame: FrameType | None) -> None:
            self._stopping = True

        try:
            old = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
            old_fd = signal.set_wakeup_fd(self._wake_w.fileno(), warn_on_full_buffer=False)
        except ValueError:  # not the main thread: rely on stop()
            return lambda: None

        def restore() -> None:
            signal.set_wakeup_fd(old_fd)
            for s, h in old.items():
                signal.signal(s, h)

        return restore

    def _loop(self) -> None:
        """The forwarding loop (see the module docstring)."""
        assert self.up is not None and self.down is not None
        up, down = self.up, self.down
        gsock, vsock = self._socks
        wake = self._wake_r
        rlist = [gsock, vsock, wake]
        mono = time.monotonic
        sel = select.select
        learn_ground = self.config.ground.mode == "udpin"
        learn_vehicle = self.config.vehicle.mode == "udpin"
        now = mono()
        self._next_flush = now + FLUSH_PERIOD
        interval = self.config.stats_interval
        self._next_report = now + interval if interval > 0 else INF
        while not self._stopping:
            now = mono()
            nxt = min(up.release_due(now), down.release_due(now))
            wait = nxt - mono()
            if wait > IDLE_SLACK:
                self._idle(nxt)
                wait = nxt - mono()
            elif now - self._next_flush > FORCE_AFTER:
                self._housekeeping(mono())
            if nxt == INF:  # nothing queued: sleep until a datagram or housekeeping
                timeout = min(MAX_WAIT, max(0.0, self._next_flush - mono()) + 1e-4)
                self._sleeps += 1
            elif wait > self._margin:
                timeout = min(wait - self._margin, MAX_WAIT)
                self._sleeps += 1
            else:  # within the spin margin: poll until the release time
                timeout = 0.0
                self._spins += 1
            t_sel = mono()
            ready = sel(rlist, [], [], timeout)[0]
            if timeout > 0.0 and not ready:
                self._adapt_margin(mono() - t_sel - timeout)
            for s in ready:
                if s is gsock:
                    self._drain(gsock, up, down if learn_ground else None)
                elif s is vsock:
                    self._drain(vsock, down, up if learn_vehicle else None)
                else:
                    self._drain_wake()

    def _adapt_margin(self, overshoot: float) -> None:
        """Track the :data:`SPIN_QUANTILE` quantile of the ``select`` wake-up lateness.

        Stochastic quantile estimation: the margin moves up by ``q * step`` when a wake-up
        was later than the margin and down by ``(1 - q) * step`` otherwise; it is clamped
        to ``[MIN_MARGIN, spin_ms]``.
        """
        m = self._margin
        if overshoot > m:
            m += SPIN_QUANTILE * MARGIN_STEP
        else:
            m -= (1.0 - SPIN_QUANTILE) * MARGIN_STEP
        self._margin = min(max(m, MIN_MARGIN), self._max_margin)

    def _drain(self, sock: socket.socket, lane: Lane, learner: Lane | None) -> None:
        """Read up to :data:`RECV_BATCH` datagrams from *sock* into *lane*.

        Parameters
        ----------
        sock : socket.socket
            Readable socket.
        lane : Lane
            Direction the datagrams travel in.
        learner : Lane or None
            Direction whose destination is the source of these datagrams (``udpin``).
        """
        mono = time.monotonic
        recvmsg = sock.recvmsg
        offset = self._offset
        for _ in range(RECV_BATCH):
            try:
                data, anc, _flags, addr = recvmsg(RECV_BUFSIZE, 64)
            except BlockingIOError:
                return
            except OSError:  # e.g. ConnectionRefused from an ICMP port unreachable
                lane.stats.socket_errors += 1
                continue
            now = mono()
            stamp = now
            for level, kind, payload in anc:
                if level == socket.SOL_SOCKET and kind == SCM_TIMESTAMPNS:
                    sec, nsec = _TIMESPEC.unpack_from(payload)
                    kernel = sec + nsec * 1e-9 - offset
                    if kernel < now:
                        if now - kernel < MAX_STAMP_AGE:
                            stamp = kernel
                        else:
                            self._stamp_fallbacks += 1
                    break
            if learner is not None:
                learner.dest = addr
            lane.ingest(data, stamp)

    def _drain_wake(self) -> None:
        """Empty the signal wake-up socket."""
        assert self._wake_r is not None
        try:
            while self._wake_r.recv(512):
                pass
        except OSError:
            pass

    # ------------------------------------------------------------------ idle work
    def _idle(self, nxt: float) -> None:
        """Use an idle gap before *nxt*: housekeeping, then MAVLink decoding."""
        now = time.monotonic()
        if now >= self._next_flush:
            self._housekeeping(now)
        assert self.up is not None and self.down is not None
        deadline = min(nxt - self._margin - IDLE_SLACK / 2, time.monotonic() + 0.005)
        for lane in (self.up, self.down):
            if lane.decoder is not None and lane.decoder.backlog:
                lane.decoder.work(deadline)

    def _housekeeping(self, now: float) -> None:
        """Fold statistics, re-sync the clock offset, report when due."""
        assert self.up is not None and self.down is not None
        self._next_flush = now + FLUSH_PERIOD
        self.up.stats.flush()
        self.down.stats.flush()
        self._sync_clock()
        if now >= self._next_report:
            interval = self.config.stats_interval
            elapsed = now - self._next_report + interval
            self._next_report = now + interval
            self._report(elapsed)
        self._housekeeping_max = max(self._housekeeping_max, time.monotonic() - now)

    def _report(self, elapsed: float) -> None:
        """Print the periodic line and refresh the JSON document."""
        assert self.up is not None and self.down is not None
        if not self.config.quiet:
            self._log(
                f"link: {time.monotonic() - self._t0:.0f}s "
                f"{self.up.stats.interval_line(elapsed)} | "
                f"{self.down.stats.interval_line(elapsed)} | cpu {self._cpu_percent():.0f}%"
            )
        self._write_json(final=False)

    def _sync_clock(self) -> None:
        """Measure ``time.time() - time.monotonic()`` to convert kernel stamps."""
        best = INF
        for _ in range(3):
            t1 = time.monotonic()
            real = time.time()
            t2 = time.monotonic()
            if t2 - t1 < best:
                best = t2 - t1
                self._offset = real - (t1 + t2) / 2

    # ------------------------------------------------------------------ results
    def _cpu_percent(self) -> float:
        """CPU time of this process since start, in % of one core."""
        cpu = os.times()
        used = (cpu.user - self._cpu0.user) + (cpu.system - self._cpu0.system)
        wall = time.monotonic() - self._t0
        return 100.0 * used / wall if wall > 0 else 0.0

    def stats_doc(self, final: bool = True) -> dict[str, Any]:
        """Return the statistics document (see the README section of the link)."""
        assert self.up is not None and self.down is not None
        cfg = self.config.to_dict()
        cfg["ground"] = str(self.ground_address)
        cfg["vehicle"] = str(self.vehicle_address)
        cpu = os.times()
        for lane in (self.up, self.down):
            if lane.decoder is not None:
                lane.stats.decode_skipped = lane.decoder.skipped + len(lane.decoder.backlog)
        return {
            "config": cfg,
            "started_at": self._started_at,
            "duration_s": round(time.monotonic() - self._t0, 3),
            "final": final,
            "uplink": self.up.stats.to_dict(self.config.uplink, len(self.up.heap)),
            "downlink": self.down.stats.to_dict(self.config.downlink, len(self.down.heap)),
            "cpu": {
                "user_s": round(cpu.user - self._cpu0.user, 3),
                "system_s": round(cpu.system - self._cpu0.system, 3),
                "percent_of_one_core": round(self._cpu_percent(), 1),
            },
            "scheduler": {
                "spin_ms": self.config.spin_ms,
                "spin_margin_ms": round(self._margin * 1e3, 3),
                "kernel_timestamps": self.config.kernel_timestamps,
                "stamp_fallbacks": self._stamp_fallbacks,
                "sleeps": self._sleeps,
                "spin_polls": self._spins,
                "housekeeping_max_ms": round(self._housekeeping_max * 1e3, 3),
            },
        }

    def _write_json(self, final: bool) -> None:
        """Write the JSON document if requested; report (not raise) I/O errors."""
        path = self.config.stats_json
        if not path:
            return
        try:
            write_json_atomic(path, self.stats_doc(final=final))
        except (OSError, ValueError) as exc:
            self._log(f"link: warning: cannot write {path}: {exc}")

    def _finish(self) -> None:
        """Final summary, final JSON, close sockets."""
        if self.up is not None and self.down is not None:
            if not self.config.quiet:
                wall = time.monotonic() - self._t0
                self._log(
                    f"link: stopped after {wall:.1f} s, cpu {self._cpu_percent():.1f}% "
                    "of one core"
                )
                self._log(f"link: {self.up.stats.final_line()}")
                self._log(f"link: {self.down.stats.final_line()}")
            self._write_json(final=True)
        self.close()

    def close(self) -> None:
        """Close all sockets (idempotent)."""
        for s in [*self._socks, self._wake_r, self._wake_w]:
            if s is not None:
                s.close()
        self._socks = []
        self._wake_r = self._wake_w = None


def _peer(ep: Endpoint) -> Address | None:
    """Fixed destination of a side: its address for ``udpout``, unknown for ``udpin``."""
    return (ep.ip, ep.port) if ep.mode == "udpout" else None


def _reduce_timer_slack() -> None:
    """Ask Linux for 1 us timer slack (default 50 us) so ``select`` wakes on time."""
    if not sys.platform.startswith("linux"):
        return
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(PR_SET_TIMERSLACK, 1, 0, 0, 0)
    except (OSError, AttributeError):
        pass


def _stderr_line(line: str) -> None:
    """Write one line to stderr and flush; never raise (stderr may be closed)."""
    try:
        sys.stderr.write(line + "\n")
        sys.stderr.flush()
    except (OSError, ValueError):
        pass
