"""Several simulated vehicles in one process, on one 1 kHz loop (``sitl_vehicle --vehicles N``).

One process per vehicle costs a 1 kHz wake-up loop each; a :class:`SitlFleet`
runs any number of :class:`~sitl_vehicle.server.SitlServer` (each with its own
socket, peer, autopilot, counters and step schedule) on a single loop:

* run every server's due physics steps (:meth:`SitlServer.step_due`: the same
  catch-up, lateness and arrival-deferral code as a lone vehicle);
* wait with one ``select`` over all the sockets until the earliest next step
  (:func:`~sitl_vehicle.server.wait_for_datagrams`), answering whatever
  arrives meanwhile;
* each server's periodic chores (:meth:`SitlServer.housekeeping`).

The servers should share one boot ``origin`` so that their steps fall due
together (one wake-up per millisecond for the whole fleet).
"""

from __future__ import annotations

import select
import time
from collections.abc import Callable, Sequence

from sitl_vehicle.realtime import freeze_heap
from sitl_vehicle.server import SitlServer, wait_for_datagrams


class SitlFleet:
    """The vehicles of one process and their common real-time loop.

    Parameters
    ----------
    servers : sequence of SitlServer
        The vehicles (at least one), each on its own endpoint.
    clock : callable
        Monotonic wall clock [s]; the servers' own clock (``time.monotonic``).
    """

    def __init__(self, servers: Sequence[SitlServer], clock: Callable[[], float] = time.monotonic) -> None:
        if not servers:
            raise ValueError("a fleet needs at least one vehicle")
        self.servers = list(servers)
        self.clock_fn = clock
        self.stop_requested = False
        # the vehicles that listen on a UDP socket of their own, by socket (fixed from here on): their socket
        # is read only when select says it holds datagrams; the others (TCP, serial, udpout) every time
        self._by_socket = {server.udp_socket: server for server in self.servers if server.udp_socket is not None}
        self._sockets = list(self._by_socket)
        self._always_read = frozenset(server for server in self.servers if server.udp_socket is None)

    def next_due(self) -> float:
        """Wall time at which the earliest next physics step of any vehicle is due [s]."""
        return min(server.step_clock.due_time() for server in self.servers)

    def step_due(self) -> int:
        """Run every vehicle's due steps; returns the number of steps run in all.

        One ``select`` says which sockets hold datagrams; only those are read (a fleet of N would
        otherwise make N empty reads per millisecond).
        """
        try:
            readable = select.select(self._sockets, [], [], 0.0)[0] if self._sockets else []
        except (OSError, ValueError):  # (cannot tell: read them all)
            readable = self._sockets
        holding = self._always_read.union(self._by_socket[sock] for sock in readable)
        return sum(server.step_due(read=server in holding) for server in self.servers)

    def run_once(self) -> None:
        """Run what is due, then wait (one ``select``, answering datagrams) until the next step is due."""
        self.step_due()
        wait_for_datagrams(self.servers, self.next_due() - self.clock_fn())

    def housekeeping(self) -> None:
        """Every vehicle's periodic chores (SYS_STATUS load, "rejected" and status lines)."""
        wall = self.clock_fn()
        for server in self.servers:
            server.housekeeping(wall)

    def run(self) -> None:
        """Run until :attr:`stop_requested` is set (signal handler)."""
        freeze_heap()
        while not self.stop_requested:
            self.run_once()
            self.housekeeping()

    def summaries(self) -> list[str]:
        """The exit summary of each vehicle, in fleet order."""
        return [server.summary() for server in self.servers]
