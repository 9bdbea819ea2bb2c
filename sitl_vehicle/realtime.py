"""Real-time scheduling of the 1 kHz simulation loop (explicit time, no hidden clocks).

:class:`StepClock` decides how many fixed simulation steps are due at a given
wall time.  Step ``k`` is scheduled at ``origin + k * dt``: the loop sleeps
until then, and when it woke up late it runs the missed steps back to back,
so simulated time never drifts from wall time.  A gap longer than
``resync_after_s`` (machine suspended, process stopped) is not replayed: the
schedule jumps forward and the jump is counted.

:class:`LatenessStats` keeps a histogram of step lateness for the p99/max
report, :class:`CpuMeter` the process CPU use.  All of them take the time as
an argument, so they are unit-testable without sleeping.
"""

from __future__ import annotations

import gc
import math
from dataclasses import dataclass, field

#: Histogram bin width for lateness [s] (0.1 ms).
_BIN_S = 1e-4
#: Number of bins; lateness beyond the last bin lands in it (0.1 s).
_BINS = 1000


@dataclass
class LatenessStats:
    """Histogram of how late steps ran relative to their schedule.

    Attributes
    ----------
    late_threshold_s : float
        A step that ran more than this after its scheduled time is "late".
    """

    late_threshold_s: float = 0.002
    count: int = 0
    late: int = 0
    max_s: float = 0.0
    bins: list[int] = field(default_factory=lambda: [0] * _BINS)

    def record(self, lateness_s: float) -> None:
        """Add one step's lateness [s] (negative values count as 0)."""
        if lateness_s < 0.0:
            lateness_s = 0.0
        self.count += 1
        if lateness_s > self.late_threshold_s:
            self.late += 1
        if lateness_s > self.max_s:
            self.max_s = lateness_s
        i = int(lateness_s / _BIN_S)
        self.bins[i if i < _BINS else _BINS - 1] += 1

    def percentile(self, q: float) -> float:
        """Upper edge of the histogram bin holding the ``q`` quantile [s] (0 if empty)."""
        if self.count == 0:
            return 0.0
        need = math.ceil(q * self.count)
        seen = 0
        for i, n in enumerate(self.bins):
            seen += n
            if seen >= need:
                return min((i + 1) * _BIN_S, self.max_s)
        return self.max_s

    def merge(self, other: LatenessStats) -> None:
        """Add another histogram's counts to this one."""
        self.count += other.count
        self.late += other.late
        self.max_s = max(self.max_s, other.max_s)
        self.bins = [a + b for a, b in zip(self.bins, other.bins)]


@dataclass
class StepClock:
    """Fixed-step schedule locked to a monotonic wall clock.

    Parameters
    ----------
    origin : float
        Wall time [s] at which step 0 is due (also the vehicle's boot time).
    dt : float
        Simulated time per step [s].
    resync_after_s : float
        Lateness beyond which missed steps are skipped instead of replayed.

    Attributes
    ----------
    step : int
        Index of the next step to run (counts skipped steps too, so that
        ``origin + step * dt`` stays the schedule).
    steps_run : int
        Steps actually executed.
    resyncs : int
        Number of times the schedule jumped.
    skipped_steps : int
        Steps dropped by resynchronisation.
    """

    origin: float
    dt: float = 1e-3
    resync_after_s: float = 0.5
    step: int = 0
    steps_run: int = 0
    resyncs: int = 0
    skipped_steps: int = 0

    def due_time(self) -> float:
        """Wall time at which the next step is scheduled [s]."""
        return self.origin + self.step * self.dt

    def sim_time(self) -> float:
        """Vehicle time of the next step [s since boot]: its scheduled offset from origin."""
        return self.step * self.dt

    def steps_due(self, now: float) -> int:
        """Number of steps to execute now, resynchronising after a long stall.

        Returns 0 while the next step is still in the future.  After a stall
        longer than ``resync_after_s`` the schedule jumps so that exactly one
        step (the one due now) is run; the skipped steps are counted.
        """
        late = now - self.due_time()
        if late < 0.0:
            return 0
        if late > self.resync_after_s:
            skip = int(late / self.dt)
            self.step += skip
            self.skipped_steps += skip
            self.resyncs += 1
            return 1
        return int(late / self.dt) + 1

    def advance(self) -> None:
        """Mark the next step as executed."""
        self.step += 1
        self.steps_run += 1


@dataclass
class CpuMeter:
    """Process CPU use as a fraction of one core between two readings.

    Call :meth:`sample` with the wall time and :func:`time.process_time`.
    """

    wall0: float
    cpu0: float
    last_wall: float = 0.0
    last_cpu: float = 0.0

    def __post_init__(self) -> None:
        self.last_wall, self.last_cpu = self.wall0, self.cpu0

    def sample(self, wall: float, cpu: float) -> float:
        """Fraction of one core used since the previous sample (0..n_cores)."""
        dw = wall - self.last_wall
        frac = (cpu - self.last_cpu) / dw if dw > 0 else 0.0
        self.last_wall, self.last_cpu = wall, cpu
        return frac

    def overall(self, wall: float, cpu: float) -> float:
        """Fraction of one core used since construction."""
        dw = wall - self.wall0
        return (cpu - self.cpu0) / dw if dw > 0 else 0.0


def freeze_heap() -> None:
    """Before a real-time loop: collect once and freeze what survives (``gc.freeze``).

    The cyclic collector then scans only objects created by the loop; its full passes over everything
    set up before cost 10-25 ms stalls (measured in the ground station) that would show as late steps.
    """
    gc.collect()
    gc.freeze()
