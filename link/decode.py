"""Optional MAVLink message-type counting, done off the forwarding hot path.

The proxy forwards bytes; decoding only feeds statistics.  Released datagrams are
queued in a bounded backlog and parsed with pymavlink's robust parser when the
scheduler has idle time, so decoding can never delay a release.
"""

from __future__ import annotations

import time
from collections import Counter, deque
from typing import Any

#: Datagrams larger than this are not decoded (a MAVLink 2 frame is at most 280 bytes;
#: a few frames may share a datagram).
MAX_DECODE_BYTES = 2048

#: Backlog capacity; further datagrams are counted as skipped.
BACKLOG = 2000


def _make_parser() -> Any:
    """Return a robust MAVLink 2 parser (also understands MAVLink 1 frames)."""
    try:
        from pymavlink.dialects.v20 import ardupilotmega as dialect
    except ImportError:  # pragma: no cover - depends on the pymavlink build
        from pymavlink import mavutil

        dialect = mavutil.mavlink
    parser = dialect.MAVLink(None, srcSystem=0, srcComponent=0)
    parser.robust_parsing = True
    return parser


class MessageCounter:
    """Counts MAVLink message types of one direction's released datagrams.

    Parameters
    ----------
    counts : collections.Counter
        Where the per-type counts go (owned by the direction's statistics).
    """

    def __init__(self, counts: Counter[str]) -> None:
        self.counts = counts
        self.backlog: deque[bytes] = deque()
        self.skipped = 0
        self._parser = _make_parser()

    def offer(self, data: bytes) -> None:
        """Queue a released datagram for decoding (cheap; never parses)."""
        if len(self.backlog) >= BACKLOG or len(data) > MAX_DECODE_BYTES:
            self.skipped += 1
        else:
            self.backlog.append(data)

    def work(self, deadline: float) -> None:
        """Decode queued datagrams until the backlog is empty or *deadline* passes.

        Parameters
        ----------
        deadline : float
            ``time.monotonic()`` value after which no further datagram is started.
        """
        backlog = self.backlog
        mono = time.monotonic
        while backlog and mono() < deadline:
            data = backlog.popleft()
            try:
                msgs = self._parser.parse_buffer(data)
            except Exception:  # statistics only: never stop forwarding
                self.counts["BAD_DATA"] += 1
                continue
            parser = self._parser
            if parser.buf_len() > 0:  # a datagram holds whole frames: a truncated tail is junk
                parser.buf = bytearray()
                parser.buf_index = 0
                parser.expected_length = 8
                self.counts["BAD_DATA"] += 1
            for msg in msgs or ():
                name = msg.get_type()
                # unknown ids are one bucket: random ids must not grow the table
                self.counts["UNKNOWN" if name.startswith("UNKNOWN_") else name] += 1
