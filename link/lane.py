"""One direction of the link: impairments, release queue and the hot-path code.

Everything here runs on the forwarding thread; it only does integer/float arithmetic,
heap operations and ``sendto`` so that a release is never delayed by bookkeeping.
"""

from __future__ import annotations

import heapq
import math
import random
import socket
import time

from link.config import DirectionConfig
from link.decode import MessageCounter
from link.stats import DirectionStats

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
        "decoder", "mirror_sock", "mirror_dest", "mirror_out", "mirror_errors",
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
        #: a second ground station's copy of every release (``link --monitor``): socket and address
        self.mirror_sock: socket.socket | None = None
        self.mirror_dest: Address | None = None
        self.mirror_out = 0
        self.mirror_errors = 0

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
            if self.mirror_dest is not None:  # the monitor sees what the ground is sent, when it is sent
                try:
                    self.mirror_sock.sendto(data, self.mirror_dest)
                    self.mirror_out += 1
                except OSError:
                    self.mirror_errors += 1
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
