"""One ``select`` loop driving one or several independent links (``link --links N``).

Each :class:`~link.proxy.LinkProxy` keeps its own sockets, lanes, peer learning, counters,
statistics and JSON file; the :class:`LinkGroup` only owns what a process has once: the
loop, the signal wake-up socket, the signal handlers and the adaptive spin margin.  Every
iteration releases what is due on every link, runs at most one idle task or one decoding
burst, then sleeps in one ``select`` over all sockets until a spin margin before the
earliest release of any link.  A readable socket is drained by the link that owns it, so
no datagram can cross from one link to another.  A group of one link behaves exactly as
the single-link proxy always did.
"""

from __future__ import annotations

import gc
import select
import signal
import socket
import sys
import time
from collections.abc import Callable, Sequence
from types import FrameType

from link import rtmode
from link.config import ConfigError, Endpoint
from link.lane import INF
from link.proxy import (
    DECODE_SLACK,
    MAX_WAIT,
    SWITCH_INTERVAL,
    TASK_SLACK,
    LinkProxy,
    SpinBudget,
    _reduce_timer_slack,
    _stderr_line,
)


class LinkGroup:
    """Run several :class:`LinkProxy` instances in one thread with one ``select`` loop.

    Parameters
    ----------
    links : sequence of LinkProxy
        The links (not yet bound, or bound with :meth:`LinkProxy.bind`); they should share
        ``--spin-ms`` (the first link's margin is the group's).
    log : callable, optional
        Receives the group's own stderr lines (default: write to ``sys.stderr``).
    realtime : bool
        ``--realtime``: run the loop at SCHED_FIFO with locked memory (:mod:`link.rtmode`); the busy-wait
        is then bounded by a :class:`~link.proxy.SpinBudget`.
    cpu : int, optional
        ``--cpu``: pin the process to this CPU.

    Examples
    --------
    >>> group = LinkGroup([LinkProxy(c, label=f"link[{k + 1}]") for k, c in enumerate(cfgs)])  # doctest: +SKIP
    >>> group.open()   # binds every link; raises ConfigError (all closed) on failure
    >>> group.run()    # until SIGINT/SIGTERM or group.stop()
    0
    """

    def __init__(self, links: Sequence[LinkProxy], log: Callable[[str], None] | None = None,
                 realtime: bool = False, cpu: int | None = None) -> None:
        if not links:
            raise ValueError("a LinkGroup needs at least one link")
        self.links = list(links)
        self._log = log or _stderr_line
        self.margin = self.links[0].margin
        for lk in self.links:
            lk.margin = self.margin
            lk.group = self
        self._stopping = any(lk.stop_requested for lk in self.links)
        self._decode_turn = 0
        self._wake_r: socket.socket | None = None
        self._wake_w: socket.socket | None = None
        self.realtime_requested = realtime
        self.cpu = cpu
        #: the real-time status once :meth:`run` entered it
        self.realtime: rtmode.RealtimeStatus | None = None
        #: bound of the busy-wait, in force while SCHED_FIFO is (None otherwise)
        self.spin_budget: SpinBudget | None = None

    # ------------------------------------------------------------------ setup
    def open(self) -> None:
        """Bind every link not yet open, write the initial JSON files, create the wake-up socket.

        Raises
        ------
        ConfigError
            If an address cannot be bound or a stats file is not writable; every socket
            opened so far is closed then.
        """
        try:
            fresh = [lk for lk in self.links if not lk.is_open]
            for lk in fresh:
                lk.bind()
            for lk in fresh:
                lk.write_initial()
        except ConfigError:
            self.close()
            raise
        if self._wake_r is None:
            self._wake_r, self._wake_w = socket.socketpair()
            for s in (self._wake_r, self._wake_w):
                s.setblocking(False)

    def ready_line(self) -> str:
        """The startup line: the single link's own, or the count and port ranges."""
        first = self.links[0]
        if len(self.links) == 1:
            return first.ready_line()
        grounds = _endpoint_range([lk.ground_address for lk in self.links])
        vehicles = _endpoint_range([lk.vehicle_address for lk in self.links])
        seeds = f"{first.config.seed}..{self.links[-1].config.seed}"
        return (f"link: {len(self.links)} links, ground {grounds} <-> vehicle {vehicles}, "
                f"{first.settings_text(seed=seeds)}")

    # ------------------------------------------------------------------ running
    def run(self) -> int:
        """Forward until stopped; print the final summaries and write the JSON files.

        Returns
        -------
        int
            Exit status (0).
        """
        if self._wake_r is None or not all(lk.is_open for lk in self.links):
            self.open()
        restore = self._install_signals()
        _reduce_timer_slack()
        # the writer threads must not hold the GIL for long when the loop wakes up
        sys.setswitchinterval(SWITCH_INTERVAL)
        warnings: list[str] = []  # said after the ready line (the first line is the ready line)
        if self.realtime_requested or self.cpu is not None:
            # before the writer threads start: they inherit the policy (no priority inversion on the GIL)
            self.realtime = rtmode.enter(rtmode.PRIORITY["link"], requested=self.realtime_requested, cpu=self.cpu,
                                         warn=lambda line: warnings.append(f"link: {line}"))
            if self.realtime.active:
                self.spin_budget = SpinBudget()
            for lk in self.links:
                lk.realtime = self.realtime
        for lk in self.links:
            lk.start_running()
        gc.collect()
        gc.freeze()
        self._log(self.ready_line())
        for line in warnings:
            self._log(line)
        if self.realtime is not None and self.realtime.requested and self.realtime.active:
            self._log(f"link: {self.realtime.describe()}")
        if self.realtime is not None:  # a later demotion (SIGXCPU) is logged as it happens
            self.realtime._warn = lambda line: self._log(f"link: {line}")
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
        """Install SIGINT/SIGTERM (stop) and SIGUSR1 (blackout toggle on every link).

        Returns
        -------
        callable
            Restores the previous handlers and wake-up fd.
        """

        def handler(_signum: int, _frame: FrameType | None) -> None:
            self._stopping = True

        def toggle(_signum: int, _frame: FrameType | None) -> None:
            for lk in self.links:
                lk.toggle_blackout()

        assert self._wake_w is not None
        try:
            old_fd = signal.set_wakeup_fd(self._wake_w.fileno(), warn_on_full_buffer=False)
        except ValueError:  # not the main thread: rely on stop()
            return lambda: None
        old = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
        old[signal.SIGUSR1] = signal.signal(signal.SIGUSR1, toggle)

        def restore() -> None:
            signal.set_wakeup_fd(old_fd)
            for s, h in old.items():
                signal.signal(s, h)

        return restore

    def _loop(self) -> None:
        """The forwarding loop (see the module docstrings of this module and link.proxy)."""
        assert self._wake_r is not None
        links = self.links
        margin = self.margin
        handlers: dict[socket.socket, Callable[[], None]] = {}
        for lk in links:
            handlers.update(lk.readers())
        handlers[self._wake_r] = self._drain_wake
        rlist = list(handlers)
        mono = time.monotonic
        sel = select.select
        now = mono()
        for lk in links:
            lk.start_schedule(now)
        budget = self.spin_budget
        last, spun = now, False
        while not self._stopping:
            now = mono()
            if budget is not None:  # real time: book the previous iteration (spinning or not)
                budget.account(now - last, spun)
                last, spun = now, False
            nxt = INF
            for lk in links:
                due = lk.service(now)
                if due < nxt:
                    nxt = due
            wait = nxt - mono()
            if self._run_one_task(now, wait > margin.value + TASK_SLACK):
                continue
            if wait > DECODE_SLACK and self._decode_one():
                timeout = 0.0  # poll the sockets between decoding bursts
            elif wait > margin.value:  # sleep until the spin margin, a datagram or
                timeout = min(  # the next housekeeping round
                    wait - margin.value, MAX_WAIT, self._next_housekeeping() - now + 1e-4
                )
                margin.sleeps += 1
            elif budget is None or wait <= 0.0 or budget.allows():  # within the spin margin: poll until
                timeout = 0.0  # the release time
                margin.spin_polls += 1
                spun = wait > 0.0
            else:  # real time, spin budget spent: sleep until the release itself
                timeout = wait
                margin.sleeps += 1
            t_sel = mono()
            ready = sel(rlist, [], [], timeout)[0]
            if timeout > 0.0 and not ready:
                margin.adapt(mono() - t_sel - timeout)
            if ready:
                for lk in links:  # a drain stops reading when the next release falls due
                    lk.drain_until = nxt
                for s in ready:
                    handlers[s]()

    def _run_one_task(self, now: float, idle: bool) -> bool:
        """Run one queued idle task of the first link that has one due; return whether one ran."""
        for lk in self.links:
            if lk.run_idle_task(now, idle):
                return True
        return False

    def _decode_one(self) -> bool:
        """One decoding burst of the next link (round robin) with a backlog; return whether work was done."""
        links = self.links
        count = len(links)
        for i in range(count):
            k = (self._decode_turn + i) % count
            if links[k].decode_some():
                self._decode_turn = (k + 1) % count
                return True
        return False

    def _next_housekeeping(self) -> float:
        """Earliest housekeeping time (monotonic s) of all links."""
        return min(lk.next_housekeeping for lk in self.links)

    def _drain_wake(self) -> None:
        """Empty the signal wake-up socket."""
        assert self._wake_r is not None
        try:
            while self._wake_r.recv(512):
                pass
        except OSError:
            pass

    # ------------------------------------------------------------------ results
    def _finish(self) -> None:
        """Final summaries and JSON of every link, then close everything."""
        try:
            for lk in self.links:
                lk.finish()
        finally:
            self.close()

    def close(self) -> None:
        """Close every link's sockets and the wake-up socket (idempotent)."""
        for lk in self.links:
            lk.close()
        for s in (self._wake_r, self._wake_w):
            if s is not None:
                s.close()
        self._wake_r = self._wake_w = None


def _endpoint_range(endpoints: list[Endpoint]) -> str:
    """Describe the endpoints of several links: ``mode:ip:P..Q`` if the ports run on, else a list.

    Parameters
    ----------
    endpoints : list of Endpoint
        One side of every link, in link order (same mode and address).
    """
    first = endpoints[0]
    ports = [ep.port for ep in endpoints]
    if ports == list(range(ports[0], ports[0] + len(ports))):
        return f"{first.mode}:{first.ip}:{ports[0]}..{ports[-1]}"
    return f"{first.mode}:{first.ip}:{','.join(map(str, ports))}"
