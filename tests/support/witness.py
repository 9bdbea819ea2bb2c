"""A witness of the machine's own timing: a 100 Hz sleeper beside a real-time flight.

The machine is virtual and shared: now and then it stalls every process on it for a second or more.  A
real-time test that finds its loop late in some window asks the witness whether the machine was late
there too; a storm the witness did not see is the loop's own.
"""

from __future__ import annotations

import threading
import time

import numpy as np


class SleepWitness:
    """A thread that sleeps to absolute 100 Hz deadlines, as the ground station's loop does, and records
    each wake-up's lateness.

    Use as a context manager; :meth:`late_fraction` then says which share of its ticks woke more than
    ``late_s`` past their deadline in an interval of ``time.monotonic()`` [s].
    """

    def __init__(self, period_s: float = 0.01, late_s: float = 0.005) -> None:
        self.period_s, self.late_s = period_s, late_s
        #: time.time() - time.monotonic() when made: turns a wall-clock stamp (summary.json's
        #: ``mission_t0_unix_s``) into this witness's clock
        self.wall_offset_s = time.time() - time.monotonic()
        self._times: list[float] = []
        self._late: list[float] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="sleep-witness", daemon=True)

    def _run(self) -> None:
        deadline = time.monotonic()
        while not self._stop.is_set():
            deadline += self.period_s
            delay = deadline - time.monotonic()
            if delay > 0.0:
                time.sleep(delay)
            now = time.monotonic()
            self._times.append(deadline)
            self._late.append(now - deadline)
            if now - deadline > self.period_s:  # a whole period late: skip ahead, as the loop does
                deadline += self.period_s * int((now - deadline) / self.period_s)

    def __enter__(self) -> SleepWitness:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(1.0)

    def late_fraction(self, start: float, end: float) -> float:
        """Share of the witness's ticks in [start, end) (``time.monotonic()`` [s]) woken > ``late_s`` late."""
        times, late = np.array(self._times), np.array(self._late)
        inside = (times >= start) & (times < end)
        return float((late[inside] > self.late_s).mean()) if inside.any() else 0.0

    def late_fraction_wall(self, start_unix: float, seconds: float) -> float:
        """:meth:`late_fraction` over ``seconds`` [s] from the wall-clock time ``start_unix`` [s since the epoch]."""
        start = start_unix - self.wall_offset_s
        return self.late_fraction(start, start + seconds)

    @property
    def ticks(self) -> int:
        """Ticks recorded so far."""
        return len(self._times)
