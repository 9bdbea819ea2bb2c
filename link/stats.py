"""Per-direction statistics of the link: counters, delay histograms, summaries, JSON.

The forwarding loop records each released datagram into fixed-bin histograms kept as
plain Python lists (:meth:`DirectionStats.record`, about a microsecond), so memory stays
bounded on long runs, nothing needs folding later and percentiles only need a cumulative
sum over a few thousand bins (``itertools.accumulate`` + ``bisect``).
"""

from __future__ import annotations

import json
import math
import os
import tempfile
import threading
from bisect import bisect_left
from collections import Counter, deque
from collections.abc import Callable
from itertools import accumulate
from typing import Any

from link.config import DirectionConfig

#: Late-release thresholds (seconds) that are counted separately.
LATE_THRESHOLDS = (0.0005, 0.001)

#: Histogram resolution (seconds); percentiles are exact to about half of this.
BIN_WIDTH = 10e-6

#: Scheduling error range covered by the bins: [-ERROR_LOW, ERROR_HIGH] seconds; values
#: outside are clipped into the edge bins (min/max stay exact).
ERROR_LOW = 0.002
ERROR_HIGH = 0.05

#: Upper bound on the number of bins of one histogram (wider bins beyond that).
MAX_BINS = 10_000


class Histogram:
    """Fixed-bin histogram of durations with exact count, mean, min and max.

    Values outside ``[lo, hi)`` are clipped into the edge bins; percentiles landing in
    an edge bin return the exact min/max instead of the bin centre.

    Parameters
    ----------
    lo, hi : float
        Range of the bins (seconds).
    width : float
        Desired bin width (seconds); widened if the range would need more than
        :data:`MAX_BINS` bins.
    """

    __slots__ = ("lo", "width", "inv", "last", "counts", "total", "sum", "min", "max")

    def __init__(self, lo: float, hi: float, width: float = BIN_WIDTH) -> None:
        span = max(hi - lo, width)
        self.width = max(width, span / MAX_BINS)
        self.inv = 1.0 / self.width
        self.lo = lo
        self.last = int(math.ceil(span / self.width))
        self.reset()

    def reset(self) -> None:
        """Forget all samples."""
        self.counts = [0] * (self.last + 1)
        self.total = 0
        self.sum = 0.0
        self.min = math.inf
        self.max = -math.inf

    def add(self, value: float) -> None:
        """Add one sample (seconds); hot path."""
        i = int((value - self.lo) * self.inv)
        if i < 0:
            i = 0
        elif i > self.last:
            i = self.last
        self.counts[i] += 1
        self.total += 1
        self.sum += value
        if value > self.max:
            self.max = value
        if value < self.min:
            self.min = value

    def percentiles(self, qs: tuple[float, ...]) -> list[float | None]:
        """Return the *qs*-th percentiles (0..100) in seconds (``None`` if empty)."""
        if self.total == 0:
            return [None] * len(qs)
        # only the bins between min and max can be non-zero
        first = self._index(self.min)
        cum = list(accumulate(self.counts[first : self._index(self.max) + 1]))
        out: list[float | None] = []
        for q in qs:
            idx = first + bisect_left(cum, q / 100.0 * self.total)
            if idx <= 0:
                out.append(self.min)
            elif idx >= self.last:
                out.append(self.max)
            else:
                value = self.lo + (idx + 0.5) * self.width
                out.append(min(max(value, self.min), self.max))
        return out

    def _index(self, value: float) -> int:
        """Bin index of *value* (clipped)."""
        return min(max(int((value - self.lo) * self.inv), 0), self.last)

    def percentile(self, q: float) -> float | None:
        """Return the *q*-th percentile (0..100) in seconds, or ``None`` if empty."""
        return self.percentiles((q,))[0]

    @property
    def mean(self) -> float | None:
        """Mean in seconds, or ``None`` if empty."""
        return self.sum / self.total if self.total else None

    def summary_ms(self, with_mean: bool = True) -> dict[str, float | None]:
        """Return ``{p50, p99, max[, mean, min]}`` in milliseconds (``None`` if empty)."""
        p50, p99 = self.percentiles((50.0, 99.0))
        out = {
            "p50": _ms(p50),
            "p99": _ms(p99),
            "max": _ms(self.max if self.total else None),
        }
        if with_mean:
            out["mean"] = _ms(self.mean)
            out["min"] = _ms(self.min if self.total else None)
        return out


def _ms(value: float | None) -> float | None:
    """Convert seconds to milliseconds rounded to 1 microsecond (``None`` passes)."""
    return None if value is None else round(value * 1e3, 3)


class DirectionStats:
    """Counters and delay statistics of one direction.

    Parameters
    ----------
    name : str
        ``"uplink"`` or ``"downlink"``.
    cfg : DirectionConfig
        The direction's settings (used to size the delay histogram).

    Notes
    -----
    *delay* is the actual send time minus the arrival time of the datagram; *delay
    error* is the actual send time minus the scheduled release time (arrival + base
    delay + jitter sample, pushed back to keep FIFO order), i.e. the scheduler's
    lateness.  With no jitter the error equals ``delay - configured delay``.
    """

    def __init__(self, name: str, cfg: DirectionConfig) -> None:
        self.name = name
        self.packets_in = 0
        self.packets_out = 0
        self.bytes_in = 0
        self.bytes_out = 0
        self.dropped = 0
        self.duplicated = 0
        self.reordered = 0
        self.late = [0] * len(LATE_THRESHOLDS)
        self.no_destination = 0
        self.socket_errors = 0
        self.queue_max = 0
        self.decode_skipped = 0
        self.messages: Counter[str] = Counter()
        low = max(0.0, cfg.delay - cfg.jitter) - ERROR_LOW
        high = cfg.delay + cfg.jitter + ERROR_HIGH
        self.delay = Histogram(low, high)
        self.error = Histogram(-ERROR_LOW, ERROR_HIGH)
        self.interval_error = Histogram(-ERROR_LOW, ERROR_HIGH)
        self._interval_out = 0

    def record(self, delay: float, error: float) -> None:
        """Record one released datagram (hot path, about a microsecond).

        Parameters
        ----------
        delay : float
            Send time minus arrival time (s).
        error : float
            Send time minus scheduled release time (s).
        """
        self.delay.add(delay)
        self.error.add(error)
        self.interval_error.add(error)
        if error > LATE_THRESHOLDS[0]:
            self.late[0] += 1
            if error > LATE_THRESHOLDS[1]:
                self.late[1] += 1

    def interval_line(self, seconds: float) -> str:
        """Summarise the interval since the previous call in one short string."""
        rate = (self.packets_out - self._interval_out) / seconds if seconds > 0 else 0.0
        self._interval_out = self.packets_out
        e = self.interval_error.summary_ms(with_mean=False)
        self.interval_error.reset()
        return (
            f"{self.name} {rate:.0f}/s in {self.packets_in} out {self.packets_out} "
            f"drop {self.dropped} dup {self.duplicated} reord {self.reordered} "
            f"err p50 {_fmt(e['p50'])} p99 {_fmt(e['p99'])} max {_fmt(e['max'])} ms "
            f"late {self.late[0]}"
        )

    def final_line(self) -> str:
        """Summarise the whole run in one line."""
        d = self.delay.summary_ms()
        e = self.error.summary_ms(with_mean=False)
        return (
            f"{self.name}: in {self.packets_in} out {self.packets_out} "
            f"({self.bytes_in} B -> {self.bytes_out} B) dropped {self.dropped} "
            f"duplicated {self.duplicated} reordered {self.reordered}; "
            f"delay p50 {_fmt(d['p50'])} p99 {_fmt(d['p99'])} max {_fmt(d['max'])} ms; "
            f"error p50 {_fmt(e['p50'])} p99 {_fmt(e['p99'])} max {_fmt(e['max'])} ms; "
            f"late>0.5ms {self.late[0]} late>1ms {self.late[1]}"
        )

    def to_dict(self, cfg: DirectionConfig, queued: int) -> dict[str, Any]:
        """Return the JSON representation of this direction.

        Parameters
        ----------
        cfg : DirectionConfig
            The direction's settings (echoed under ``configured``).
        queued : int
            Datagrams currently waiting for release.
        """
        return {
            "packets_in": self.packets_in,
            "packets_out": self.packets_out,
            "bytes_in": self.bytes_in,
            "bytes_out": self.bytes_out,
            "dropped": self.dropped,
            "duplicated": self.duplicated,
            "reordered": self.reordered,
            "delay_ms": self.delay.summary_ms(),
            "delay_error_ms": self.error.summary_ms(),
            "late_over_0_5ms": self.late[0],
            "late_over_1ms": self.late[1],
            "no_destination": self.no_destination,
            "socket_errors": self.socket_errors,
            "queued": queued,
            "queue_max": self.queue_max,
            "configured": {
                "delay_ms": cfg.delay * 1e3,
                "jitter_ms": cfg.jitter * 1e3,
                "loss": cfg.loss,
                "duplicate": cfg.duplicate,
            },
            "messages": dict(sorted(self.messages.items())),
            "decode_skipped": self.decode_skipped,
        }


def _fmt(value: float | None) -> str:
    """Format a millisecond value for the one-line summaries."""
    return "-" if value is None else f"{value:.2f}"


def write_json_atomic(path: str, doc: dict[str, Any]) -> None:
    """Write *doc* to *path* atomically (temporary file in the same folder + replace).

    Raises
    ------
    OSError
        If the folder is not writable.
    """
    folder = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(prefix=".link-stats-", suffix=".tmp", dir=folder)
    try:
        # one-shot dumps without indent uses the C encoder: short GIL hold
        text = json.dumps(doc, allow_nan=False, separators=(",", ":"))
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.write(text + "\n")
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise


class BackgroundWriter:
    """Helper thread for everything that may block: the JSON file and stderr lines.

    The forwarding thread only builds the dictionary / the text; serialisation and the
    file-system calls (which can take milliseconds), and writes to a stderr pipe that
    nobody drains, happen here.  Only the newest pending JSON document is kept.

    Parameters
    ----------
    path : str or None
        Destination of the JSON document (``None``: lines only).
    log : callable
        Writes one line to stderr (called on this thread).
    """

    def __init__(self, path: str | None, log: Callable[[str], None]) -> None:
        self.path = path
        self._log = log
        self._last_error = ""
        self._doc: dict[str, Any] | None = None
        self._lines: deque[str] = deque(maxlen=1000)
        self._closed = False
        self._cond = threading.Condition()
        self._thread = threading.Thread(target=self._run, name="link-writer", daemon=True)
        self._thread.start()

    def json(self, doc: dict[str, Any]) -> None:
        """Queue *doc* for writing (replaces a document not yet written)."""
        with self._cond:
            self._doc = doc
            self._cond.notify()

    def line(self, text: str) -> None:
        """Queue one stderr line."""
        with self._cond:
            self._lines.append(text)
            self._cond.notify()

    def close(self, timeout: float = 5.0) -> None:
        """Write what is pending, then stop the thread."""
        with self._cond:
            self._closed = True
            self._cond.notify()
        self._thread.join(timeout=timeout)

    def _run(self) -> None:
        while True:
            with self._cond:
                while self._doc is None and not self._lines and not self._closed:
                    self._cond.wait()
                doc, self._doc = self._doc, None
                lines = list(self._lines)
                self._lines.clear()
                closed = self._closed
            for text in lines:
                self._log(text)
            if doc is not None and self.path:
                self._write(doc)
            if closed:
                return

    def _write(self, doc: dict[str, Any]) -> None:
        try:
            write_json_atomic(self.path or "", doc)
        except (OSError, ValueError) as exc:
            msg = f"link: warning: cannot write {self.path}: {exc}"
            if msg != self._last_error:
                self._last_error = msg
                self._log(msg)
