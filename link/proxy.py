"""The link proxy engine: a single-threaded, precisely timed UDP delay line.

Design
------
One thread runs a ``select`` loop over the ground socket, the vehicle socket and a
signal wake-up socket.  Every datagram is stamped on arrival (with the kernel's receive
timestamp, ``SO_TIMESTAMPNS``, converted to the ``time.monotonic()`` clock; or with
``time.monotonic()`` right after ``recvmsg``), gets its release time
``arrival + delay + jitter`` (pushed back to the previous release of the same direction
unless reordering is allowed) and is pushed on that direction's heap (:mod:`link.lane`).

The loop sleeps in ``select`` until a *spin margin* before the earliest release, then
busy-polls (``select`` with a zero timeout, so arrivals are still served) until the
release time and sends.  The margin adapts to the measured ``select`` wake-up lateness
(it tracks its 95th percentile, capped by ``--spin-ms``), which keeps both the error and
the CPU use low.  Statistics folding, the periodic report and MAVLink decoding are cut
into small tasks that run in idle gaps of the schedule (or, if none come, forced one at a
time); the JSON file is serialised and written by a helper thread.

The loop itself lives in :class:`link.multi.LinkGroup`, which drives one or several
independent links (``--links N``) with a single ``select``: each :class:`LinkProxy`
contributes its sockets and per-iteration work (:meth:`LinkProxy.service`,
:meth:`LinkProxy.run_idle_task`, :meth:`LinkProxy.decode_some`), the group applies one
spin margin policy (:class:`SpinMargin`) to the earliest release of all links.
"""

from __future__ import annotations

import ctypes
import os
import socket
import struct
import sys
import time
from collections import deque
from collections.abc import Callable
from datetime import datetime, timezone
from functools import partial
from typing import Any

from link.config import ConfigError, Endpoint, LinkConfig
from link.decode import MessageCounter
from link.lane import INF, Address, Lane
from link.stats import BackgroundWriter, write_json_atomic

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
#: Free time (s) before the next release (beyond the spin margin) needed to run a task.
TASK_SLACK = 0.0005
#: Free time (s) before the next release needed to decode MAVLink.
DECODE_SLACK = 0.001
#: Longest decoding burst (s) before the sockets are polled again.
DECODE_BUDGET = 0.0002
#: Seconds between housekeeping rounds (clock re-sync, due reports).
HOUSEKEEPING_PERIOD = 1.0
#: A queued task runs even without idle time once it has waited this long (s).
FORCE_AFTER = 0.5
#: Longest single ``select`` sleep (s).
MAX_WAIT = 0.5
#: Arrival stamps older than this (s) are considered bogus and replaced by "now".
MAX_STAMP_AGE = 5.0
#: The spin margin tracks this quantile of the measured ``select`` wake-up lateness.
SPIN_QUANTILE = 0.95
#: Step (s) of the margin's quantile tracker.
MARGIN_STEP = 5e-6
#: Smallest and initial spin margin (s).
MIN_MARGIN = 20e-6
INITIAL_MARGIN = 0.2e-3

#: In real-time mode (SCHED_FIFO) the busy-wait before releases may use at most this share of the wall
#: time (a token bucket of :data:`RT_SPIN_BURST` s filled at this rate): a spin at FIFO priority keeps every
#: other program off its CPU, so it must stay bounded; once the budget is spent the loop sleeps until the
#: release itself (FIFO wake-ups are precise, see docs/measurements.md).
RT_SPIN_DUTY = 0.25
#: Size of the real-time spin budget (s): the longest run of busy-waiting with a full budget.
RT_SPIN_BURST = 0.005

#: GIL switch interval (s); the default 5 ms would let the writer thread hold the GIL
#: that long when the loop wakes up.
SWITCH_INTERVAL = 0.0002

_TIMESPEC = struct.Struct("@qq")


class SpinMargin:
    """Adaptive busy-wait margin of one ``select`` loop and its wake-up counters.

    One instance is shared by every link driven by the same loop.

    Parameters
    ----------
    spin_ms : float
        Upper bound of the margin (milliseconds, ``--spin-ms``).

    Attributes
    ----------
    value : float
        Current margin (s): the loop sleeps until this long before the next release.
    limit : float
        Upper bound (s).
    sleeps, spin_polls : int
        Number of ``select`` sleeps and of zero-timeout polls within the margin.
    """

    __slots__ = ("value", "limit", "sleeps", "spin_polls")

    def __init__(self, spin_ms: float) -> None:
        self.limit = spin_ms / 1e3
        self.value = min(self.limit, INITIAL_MARGIN)
        self.sleeps = 0
        self.spin_polls = 0

    def adapt(self, overshoot: float) -> None:
        """Track the :data:`SPIN_QUANTILE` quantile of the ``select`` wake-up lateness.

        Stochastic quantile estimation: the margin moves up by ``q * step`` when a wake-up
        was later than the margin and down by ``(1 - q) * step`` otherwise; it is clamped
        to ``[MIN_MARGIN, spin_ms]``.

        Parameters
        ----------
        overshoot : float
            How much later than requested ``select`` returned (s).
        """
        m = self.value
        if overshoot > m:
            m += SPIN_QUANTILE * MARGIN_STEP
        else:
            m -= (1.0 - SPIN_QUANTILE) * MARGIN_STEP
        self.value = min(max(m, MIN_MARGIN), self.limit)


class SpinBudget:
    """The bound of the busy-wait in real-time mode: a token bucket of spin time.

    Parameters
    ----------
    duty : float
        Largest long-run share of the wall time spent spinning (:data:`RT_SPIN_DUTY`).
    burst : float
        Bucket size (s) (:data:`RT_SPIN_BURST`).

    Attributes
    ----------
    level : float
        Spin time (s) still allowed now.
    denied : int
        Spins refused (the loop slept until the release instead).
    """

    __slots__ = ("level", "duty", "burst", "denied")

    def __init__(self, duty: float = RT_SPIN_DUTY, burst: float = RT_SPIN_BURST) -> None:
        self.duty = duty
        self.burst = burst
        self.level = burst
        self.denied = 0

    def account(self, elapsed: float, spinning: bool) -> None:
        """Book ``elapsed`` seconds of the loop: refilled at ``duty``, spent too if it was spinning."""
        level = self.level + elapsed * self.duty - (elapsed if spinning else 0.0)
        self.level = level if level < self.burst else self.burst

    def allows(self) -> bool:
        """Whether the loop may busy-wait now (counts a refusal)."""
        if self.level > 0.0:
            return True
        self.denied += 1
        return False


class LinkProxy:
    """UDP proxy between a ground station and a vehicle with emulated link impairments.

    Parameters
    ----------
    config : LinkConfig
        Validated configuration.
    log : callable, optional
        Receives each stderr line (default: write to ``sys.stderr`` and flush).
    label : str, optional
        Prefix of this link's stderr lines (default ``"link"``; ``"link[K]"`` in a group).

    Examples
    --------
    >>> proxy = LinkProxy(config)   # doctest: +SKIP
    >>> proxy.open()                # binds; raises ConfigError on failure
    >>> proxy.run()                 # until SIGINT/SIGTERM or proxy.stop()
    0
    """

    def __init__(
        self, config: LinkConfig, log: Callable[[str], None] | None = None, label: str = "link"
    ) -> None:
        self.config = config
        self.label = label
        self._log = log or _stderr_line
        #: the loop's margin; a :class:`link.multi.LinkGroup` shares one among its links
        self.margin = SpinMargin(config.spin_ms)
        self.group: Any = None  # the link.multi.LinkGroup driving this link, once it runs
        #: the process's real-time mode (an ``rtmode.RealtimeStatus``, set by the group), None: off
        self.realtime: Any = None
        #: set by :meth:`stop` (a group created afterwards does not start forwarding)
        self.stop_requested = False
        #: the loop's next release (monotonic s): a drain stops reading once it is due (set by the group)
        self.drain_until = INF
        self._offset = 0.0
        self._counters = {"stamp_fallbacks": 0, "tasks": 0, "forced_tasks": 0}
        self._task_max = 0.0
        self._tasks: deque[Callable[[], None]] = deque()
        self._task_since = INF
        self._next_housekeeping = INF
        self._next_report = INF
        self._period = HOUSEKEEPING_PERIOD
        self._last_report = 0.0
        self.ground_address: Endpoint = config.ground
        self.vehicle_address: Endpoint = config.vehicle
        self._socks: list[socket.socket] = []
        self._writer: BackgroundWriter | None = None
        self._parts: dict[str, dict[str, Any]] = {}
        self.up: Lane | None = None
        self.down: Lane | None = None
        # blackouts (--blackout windows, SIGUSR1): datagrams arriving meanwhile are dropped
        self._blackout_manual = False
        self._blackout_windows: list[tuple[float, float]] = []
        self._blackout_dropped = {"uplink": 0, "downlink": 0}
        self._blackout_possible = bool(config.blackouts)
        self.monitor_address: Endpoint | None = config.monitor
        self._monitor_in = {"dropped": 0, "forwarded": 0, "socket_errors": 0}

    # ------------------------------------------------------------------ setup
    @property
    def is_open(self) -> bool:
        """Whether :meth:`bind` has run (and :meth:`close` has not)."""
        return bool(self._socks)

    def open(self) -> None:
        """Create and bind the sockets and write the initial JSON document.

        Raises
        ------
        ConfigError
            If an address cannot be bound (e.g. port in use) or the stats file is not
            writable.
        """
        self.bind()
        self.write_initial()

    def bind(self) -> None:
        """Create and bind the sockets, create the lanes and start the clocks.

        Raises
        ------
        ConfigError
            If an address cannot be bound (e.g. port in use); nothing stays open then.
        """
        cfg = self.config
        try:
            gsock, self.ground_address = self._open_side(cfg.ground, "ground")
            vsock, self.vehicle_address = self._open_side(cfg.vehicle, "vehicle")
        except ConfigError:
            self.close()
            raise
        msock = None
        if cfg.monitor is not None:
            try:
                msock, self.monitor_address = self._open_side(cfg.monitor, "monitor")
            except ConfigError:
                self.close()
                raise
        fifo = not cfg.reorder
        self.up = Lane("uplink", cfg.uplink, cfg.seed, fifo, vsock, _peer(cfg.vehicle))
        self.down = Lane("downlink", cfg.downlink, cfg.seed, fifo, gsock, _peer(cfg.ground))
        if msock is not None:
            self.down.mirror_sock = msock
            self.down.mirror_dest = _peer(cfg.monitor)
        if cfg.decode:
            for lane in (self.up, self.down):
                lane.decoder = MessageCounter(lane.stats.messages)
        self._t0 = time.monotonic()
        self._blackout_windows = [(self._t0 + s, self._t0 + s + d) for s, d in cfg.blackouts]
        self._cpu0 = os.times()
        self._started_at = datetime.now(timezone.utc).isoformat(timespec="seconds")

    def write_initial(self) -> None:
        """Write the initial (``final: false``) JSON document if ``--stats-json`` is set.

        Raises
        ------
        ConfigError
            If the file is not writable (the sockets are closed then).
        """
        cfg = self.config
        if cfg.stats_json:
            try:
                write_json_atomic(cfg.stats_json, self.stats_doc(final=False))
            except OSError as exc:
                self.close()
                raise ConfigError(
                    f"cannot write --stats-json {cfg.stats_json}: {exc.strerror or exc}"
                ) from None

    def _open_side(self, ep: Endpoint, what: str) -> tuple[socket.socket, Endpoint]:
        """Open the socket of one side; return it and the effective endpoint."""
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._socks.append(sock)
        if ep.mode == "udpin":
            bind_addr: Address = (ep.ip, ep.port)
            if not ep.is_loopback:
                self._warn(f"binding to {ep.ip}: reachable from the network")
        else:
            bind_addr = ("127.0.0.1" if ep.is_loopback else "0.0.0.0", 0)
            if not ep.is_loopback:
                self._warn(f"{what} {ep} is not a loopback address: binding 0.0.0.0, "
                           "reachable from the network")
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
        monitor = "" if self.monitor_address is None else (
            f", monitor {self.monitor_address} (commands {'forwarded' if self.config.monitor_commands else 'dropped'})")
        return (f"link: ground {self.ground_address} <-> vehicle {self.vehicle_address}, "
                f"{self.settings_text()}{monitor}")

    def settings_text(self, seed: str | None = None) -> str:
        """The impairment part of the startup line (delays, then any extras and the seed).

        Parameters
        ----------
        seed : str, optional
            Text shown for the seed (default: this link's seed).
        """
        cfg = self.config
        line = f"uplink {cfg.uplink.delay * 1e3:.1f} ms, downlink {cfg.downlink.delay * 1e3:.1f} ms"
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
        for start, length in cfg.blackouts:
            extras.append(f"blackout ({cfg.blackout_direction}) {start:g}-{start + length:g} s")
        if extras:
            line += ", " + ", ".join(extras) + f", seed {cfg.seed if seed is None else seed}"
        return line

    # ------------------------------------------------------------------ running
    def stop(self) -> None:
        """Ask the loop to stop (safe from signal handlers and other threads)."""
        self.stop_requested = True
        if self.group is not None:
            self.group.stop()

    def start_running(self) -> None:
        """Prepare to forward: writer thread, clock offset (called once, before the loop)."""
        self._writer = BackgroundWriter(self.config.stats_json, self._log)
        self._sync_clock()

    def start_schedule(self, now: float) -> None:
        """Arm the housekeeping and report timers (the loop starts at *now*, monotonic s)."""
        interval = self.config.stats_interval
        self._period = min(HOUSEKEEPING_PERIOD, interval) if interval > 0 else HOUSEKEEPING_PERIOD
        self._next_housekeeping = now + self._period
        self._next_report = now + interval if interval > 0 else INF
        self._last_report = now

    @property
    def next_housekeeping(self) -> float:
        """Time (monotonic s) of the next housekeeping round."""
        return self._next_housekeeping

    def readers(self) -> list[tuple[socket.socket, Callable[[], None]]]:
        """This link's sockets, each with the call that drains it into its lane."""
        assert self.up is not None and self.down is not None
        gsock, vsock = self._socks[:2]
        learn_ground = self.config.ground.mode == "udpin"
        learn_vehicle = self.config.vehicle.mode == "udpin"
        out = [
            (gsock, partial(self._drain, gsock, self.up, self.down if learn_ground else None)),
            (vsock, partial(self._drain, vsock, self.down, self.up if learn_vehicle else None)),
        ]
        if len(self._socks) > 2:
            out.append((self._socks[2], partial(self._drain_monitor, self._socks[2])))
        return out

    def service(self, now: float) -> float:
        """Release what is due on both lanes and queue housekeeping if its time has come.

        Parameters
        ----------
        now : float
            Current time (monotonic s).

        Returns
        -------
        float
            Release time (monotonic s) of this link's next queued datagram, ``inf`` if none.
        """
        assert self.up is not None and self.down is not None
        nxt = min(self.up.release_due(now), self.down.release_due(now))
        if now >= self._next_housekeeping:
            self._queue_housekeeping(now)
        return nxt

    def run_idle_task(self, now: float, idle: bool) -> bool:
        """Run this link's oldest queued task if there is idle time or it waited too long.

        Parameters
        ----------
        now : float
            Time (monotonic s) the loop iteration started.
        idle : bool
            Whether the next release (of any link) leaves time for a task.

        Returns
        -------
        bool
            Whether a task ran.
        """
        if not self._tasks or not (idle or now - self._task_since > FORCE_AFTER):
            return False
        self._run_task(forced=not idle)
        return True

    def set_blackout(self, on: bool) -> None:
        """Start or end a blackout by hand (SIGUSR1 toggles it)."""
        self._blackout_manual = on
        self._blackout_possible = on or bool(self._blackout_windows)
        dropped = self._blackout_dropped
        self._log(f"{self.label}: blackout {'on' if on else 'off'} ({self.config.blackout_direction}); dropped so far "
                  f"uplink {dropped['uplink']}, downlink {dropped['downlink']}")

    def toggle_blackout(self) -> None:
        """Start a blackout by hand, or end it if one is on (SIGUSR1)."""
        self.set_blackout(not self._blackout_manual)

    def _blacked_out(self, lane: Lane, now: float) -> bool:
        """Whether a datagram of *lane* arriving at *now* falls into a blackout."""
        direction = self.config.blackout_direction
        if direction != "both" and direction != lane.name:
            return False
        if self._blackout_manual:
            return True
        return any(start <= now < end for start, end in self._blackout_windows)

    def _drain(self, sock: socket.socket, lane: Lane, learner: Lane | None) -> None:
        """Read up to :data:`RECV_BATCH` datagrams from *sock* into *lane*, stopping early once the
        loop's next release is due (:attr:`drain_until`), so that a release never waits for a whole batch.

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
                    if now - MAX_STAMP_AGE < kernel < now:
                        stamp = kernel
                    elif kernel > now + 0.001 or kernel <= now - MAX_STAMP_AGE:
                        self._counters["stamp_fallbacks"] += 1  # wall clock stepped?
                    break
            if self._blackout_possible and self._blacked_out(lane, now):
                self._blackout_dropped[lane.name] += 1
                continue
            if learner is not None:
                learner.dest = addr
            lane.ingest(data, stamp)
            if now >= self.drain_until:
                return

    def _drain_monitor(self, sock: socket.socket) -> None:
        """Read up to :data:`RECV_BATCH` datagrams from the monitor: forward them up the uplink
        (``--monitor-commands``) or drop and count them; a ``udpin`` monitor is answered at its address."""
        assert self.up is not None and self.down is not None
        learn = self.config.monitor is not None and self.config.monitor.mode == "udpin"
        forward = self.config.monitor_commands
        counts = self._monitor_in
        for _ in range(RECV_BATCH):
            try:
                data, addr = sock.recvfrom(RECV_BUFSIZE)
            except BlockingIOError:
                return
            except OSError:  # e.g. ICMP port unreachable: nobody listens at the monitor's address yet
                counts["socket_errors"] += 1
                continue
            if learn:
                self.down.mirror_dest = addr
            now = time.monotonic()
            if not forward:
                counts["dropped"] += 1
                continue
            if self._blackout_possible and self._blacked_out(self.up, now):
                self._blackout_dropped["uplink"] += 1
                continue
            counts["forwarded"] += 1
            self.up.ingest(data, now)

    def monitor_stats(self) -> dict[str, Any] | None:
        """The monitor's counters (None without ``--monitor``)."""
        if self.config.monitor is None or self.down is None:
            return None
        return {
            "endpoint": str(self.monitor_address),
            "commands": "forwarded" if self.config.monitor_commands else "dropped",
            "packets_out": self.down.mirror_out,
            "send_errors": self.down.mirror_errors,
            "packets_in": self._monitor_in["dropped"] + self._monitor_in["forwarded"],
            "commands_dropped": self._monitor_in["dropped"],
            "commands_forwarded": self._monitor_in["forwarded"],
            "receive_errors": self._monitor_in["socket_errors"],
        }

    # ------------------------------------------------------------------ idle work
    def _queue_housekeeping(self, now: float) -> None:
        """Queue the periodic tasks (each is short; they run in idle gaps)."""
        self._next_housekeeping = now + self._period
        if self._tasks:  # the previous round has not finished: skip this one
            return
        self._task_since = now
        self._tasks.append(self._sync_clock)
        if now >= self._next_report:
            self._next_report = now + self.config.stats_interval
            if not self.config.quiet:
                self._tasks.append(self._report_line)
            if self.config.stats_json:
                self._tasks.extend((
                    lambda: self._snapshot_lane("uplink"),
                    lambda: self._snapshot_lane("downlink"),
                    self._submit_json,
                ))

    def _run_task(self, forced: bool) -> None:
        """Run the oldest queued task and account for its duration."""
        t = time.monotonic()
        self._tasks.popleft()()
        done = time.monotonic()
        self._task_max = max(self._task_max, done - t)
        self._counters["tasks"] += 1
        self._counters["forced_tasks"] += forced
        self._task_since = done if self._tasks else INF

    def decode_some(self) -> bool:
        """Decode MAVLink for at most :data:`DECODE_BUDGET`; return whether work was done."""
        assert self.up is not None and self.down is not None
        worked = False
        for lane in (self.up, self.down):
            if lane.decoder is not None and lane.decoder.backlog:
                lane.decoder.work(time.monotonic() + DECODE_BUDGET)
                worked = True
        return worked

    def _report_line(self) -> None:
        """Print the periodic one-line summary."""
        assert self.up is not None and self.down is not None
        now = time.monotonic()
        elapsed, self._last_report = now - self._last_report, now
        line = (
            f"{self.label}: {now - self._t0:.0f}s {self.up.stats.interval_line(elapsed)} | "
            f"{self.down.stats.interval_line(elapsed)} | cpu {self._cpu_percent():.0f}%"
        )
        if self._writer is not None:
            self._writer.line(line)

    def _snapshot_lane(self, name: str) -> None:
        """Summarise one direction for the next JSON document (one short task)."""
        lane = self.up if name == "uplink" else self.down
        assert lane is not None
        self._parts[name] = lane.stats.to_dict(lane.cfg, len(lane.heap))

    def _submit_json(self) -> None:
        """Hand the statistics document (from the snapshots) to the writer thread."""
        if self._writer is not None:
            self._writer.json(self._assemble(final=False))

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

    def _warn(self, message: str) -> None:
        """Print a warning line."""
        self._log(f"{self.label}: warning: {message}")

    # ------------------------------------------------------------------ results
    def _cpu_percent(self) -> float:
        """CPU time of this process since start, in % of one core."""
        cpu = os.times()
        used = (cpu.user - self._cpu0.user) + (cpu.system - self._cpu0.system)
        wall = time.monotonic() - self._t0
        return 100.0 * used / wall if wall > 0 else 0.0

    def stats_doc(self, final: bool = True) -> dict[str, Any]:
        """Return the statistics document (``config``, ``uplink``, ``downlink``, ...).

        Parameters
        ----------
        final : bool
            Mark the document as the final one (written at exit).
        """
        assert self.up is not None and self.down is not None
        for lane in (self.up, self.down):
            if lane.decoder is not None:
                pending = len(lane.decoder.backlog) if final else 0
                lane.stats.decode_skipped = lane.decoder.skipped + pending
            self._parts[lane.name] = lane.stats.to_dict(lane.cfg, len(lane.heap))
        return self._assemble(final)

    def _assemble(self, final: bool) -> dict[str, Any]:
        """Build the document around the latest per-direction snapshots."""
        cfg = self.config.to_dict()
        cfg["ground"] = str(self.ground_address)
        cfg["vehicle"] = str(self.vehicle_address)
        cpu = os.times()
        return {
            "config": cfg,
            "started_at": self._started_at,
            "duration_s": round(time.monotonic() - self._t0, 3),
            "final": final,
            "uplink": self._parts["uplink"],
            "downlink": self._parts["downlink"],
            "blackout": {
                "windows_s": [list(w) for w in self.config.blackouts],
                "direction": self.config.blackout_direction,
                "active_by_signal": self._blackout_manual,
                "dropped": dict(self._blackout_dropped),
            },
            "monitor": self.monitor_stats(),
            "cpu": {
                "user_s": round(cpu.user - self._cpu0.user, 3),
                "system_s": round(cpu.system - self._cpu0.system, 3),
                "percent_of_one_core": round(self._cpu_percent(), 1),
            },
            "realtime": (self.realtime.to_dict() if self.realtime is not None
                         else {"requested": False, "active": False, "reason_if_not": "not requested"}),
            "scheduler": {
                "spin_ms": self.config.spin_ms,
                "spin_margin_ms": round(self.margin.value * 1e3, 3),
                "kernel_timestamps": self.config.kernel_timestamps,
                "task_max_ms": round(self._task_max * 1e3, 3),
                "stamp_fallbacks": self._counters["stamp_fallbacks"],
                "sleeps": self.margin.sleeps,  # of the whole loop (shared in a group)
                "spin_polls": self.margin.spin_polls,
                "spin_denied": self.group.spin_budget.denied if getattr(self.group, "spin_budget", None) else 0,
                "tasks": self._counters["tasks"],
                "forced_tasks": self._counters["forced_tasks"],
            },
        }

    def finish(self) -> None:
        """Final summary, final JSON, close sockets."""
        if self._writer is not None:
            self._writer.close()  # before the final write, so it cannot overwrite it
            self._writer = None
        if self.up is not None and self.down is not None:
            if self.up.decoder is not None and self.down.decoder is not None:
                self.up.decoder.work(time.monotonic() + 0.2)
                self.down.decoder.work(time.monotonic() + 0.2)
            if not self.config.quiet:
                wall = time.monotonic() - self._t0
                self._log(
                    f"{self.label}: stopped after {wall:.1f} s, cpu {self._cpu_percent():.1f}% "
                    "of one core"
                )
                self._log(f"{self.label}: {self.up.stats.final_line()}")
                self._log(f"{self.label}: {self.down.stats.final_line()}")
                monitor = self.monitor_stats()
                if monitor is not None:
                    self._log(f"{self.label}: monitor {monitor['endpoint']}: {monitor['packets_out']} datagrams out, "
                              f"{monitor['packets_in']} in ({monitor['commands_dropped']} dropped, "
                              f"{monitor['commands_forwarded']} forwarded)")
            if self.config.stats_json:
                try:
                    write_json_atomic(self.config.stats_json, self.stats_doc(final=True))
                except (OSError, ValueError) as exc:
                    self._warn(f"cannot write {self.config.stats_json}: {exc}")
        self.close()

    def close(self) -> None:
        """Close all sockets (idempotent)."""
        for s in self._socks:
            s.close()
        self._socks = []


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
