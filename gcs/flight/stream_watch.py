"""The rate of the telemetry the predictor needs, watched in flight (README "Behind MAVProxy or mavlink-router").

A router between the autopilot and the ground (MAVProxy, mavlink-router, a companion computer) may send
its own stream requests: MAVProxy asks for every stream at 4 Hz (REQUEST_DATA_STREAM, ``--streamrate``)
when it connects and again every 15 s, which overrides the ground's SET_MESSAGE_INTERVAL. The predictor
of eq. (7) is then corrected four times a second instead of a hundred. :class:`StreamRateWatch` measures
ATTITUDE's and LOCAL_POSITION_NED's rates over a sliding window and says when to re-assert the intervals
and when to give up (``MissionFlight._watch_telemetry_rate`` acts on it).
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Mapping

#: The streams eq. (7) is corrected from (docs/paper-notes.md C4).
WATCHED_STREAMS = ("ATTITUDE", "LOCAL_POSITION_NED")

OK, REASSERT, FAIL = "ok", "reassert", "fail"


class StreamRateWatch:
    """Sliding-window rates of :data:`WATCHED_STREAMS` and the decision taken on them.

    A stream is *low* when its rate over the last ``window_s`` is below ``min_hz``. On the first low check
    the caller re-asserts the message intervals (:data:`REASSERT`), again every ``reassert_every_s`` while
    they stay low; still low ``grace_s`` after the first re-assertion, the mission ends (:data:`FAIL`).
    Total silence never fails here: that is a link loss, left to the telemetry timeout.

    Parameters
    ----------
    requested_hz : float
        The rate the ground asked for [Hz].
    min_hz : float or None
        The floor [Hz]; None: half of ``requested_hz``.
    grace_s : float
        How long the streams may stay below the floor after the first re-assertion [s] (default 3).
    window_s : float
        Rate window [s] (default 1).
    check_every_s : float
        How often the rates are computed [s] (default 0.25).
    reassert_every_s : float
        Re-assertion period while low [s] (default 1).
    """

    def __init__(self, requested_hz: float, min_hz: float | None = None, grace_s: float = 3.0,
                 window_s: float = 1.0, check_every_s: float = 0.25, reassert_every_s: float = 1.0) -> None:
        if not (requested_hz > 0 and math.isfinite(requested_hz)):
            raise ValueError(f"requested telemetry rate must be a positive number of Hz, got {requested_hz}")
        floor = 0.5 * requested_hz if min_hz is None else min_hz
        if not 0 < floor <= requested_hz:
            raise ValueError(f"minimum telemetry rate must be in (0, {requested_hz:g}] Hz (the requested rate), "
                             f"got {floor}")
        if not (grace_s > 0 and math.isfinite(grace_s)):
            raise ValueError(f"telemetry rate grace must be a positive number of seconds, got {grace_s}")
        self.requested_hz = float(requested_hz)
        self.min_hz = float(floor)
        self.grace_s = float(grace_s)
        self.window_s = float(window_s)
        self.check_every_s = float(check_every_s)
        self.reassert_every_s = float(reassert_every_s)
        self.history: deque[tuple[float, tuple[int, ...]]] = deque()
        self.next_check = -math.inf
        self.rates_hz: dict[str, float] | None = None
        self.lowest_hz: dict[str, float] = {}
        self.low_since: float | None = None
        self.last_reassert = -math.inf
        self.reasserted = 0
        self.drops: list[dict] = []

    def update(self, t: float, counts: Mapping[str, int]) -> str:
        """Take the message counts at mission time ``t`` [s]; what to do now.

        Parameters
        ----------
        t : float
            Mission time [s].
        counts : mapping of str to int
            Messages received so far by type (``Telemetry.counts``).

        Returns
        -------
        str
            :data:`OK`, :data:`REASSERT` (send SET_MESSAGE_INTERVAL again) or :data:`FAIL` (end the mission).
        """
        if t < self.next_check:
            return OK
        self.next_check = t + self.check_every_s
        now = tuple(int(counts.get(name, 0)) for name in WATCHED_STREAMS)
        history = self.history
        history.append((t, now))
        while len(history) > 2 and history[1][0] <= t - self.window_s:
            history.popleft()
        t0, base = history[0]
        if t - t0 < self.window_s - 1e-9:
            return OK  # not a whole window yet
        rates = {name: (n - b) / (t - t0) for name, n, b in zip(WATCHED_STREAMS, now, base, strict=True)}
        self.rates_hz = rates
        for name, rate in rates.items():
            self.lowest_hz[name] = min(rate, self.lowest_hz.get(name, math.inf))
        low = any(rate < self.min_hz for rate in rates.values())
        if not low:
            if self.low_since is not None:
                self.drops[-1]["recovered_at_s"] = t
                self.low_since = None
            return OK
        if self.low_since is None:
            self.low_since = t
            self.drops.append({"at_s": t, "rates_hz": dict(rates), "recovered_at_s": None})
            return self._reassert(t)
        if t - self.low_since >= self.grace_s and any(rate > 0 for rate in rates.values()):
            return FAIL  # (total silence is a link loss: the telemetry timeout's, not the rate's)
        if t - self.last_reassert >= self.reassert_every_s:
            return self._reassert(t)
        return OK

    def _reassert(self, t: float) -> str:
        self.last_reassert = t
        self.reasserted += 1
        return REASSERT

    def describe(self) -> str:
        """The rates of the last window against the floor, e.g. ``ATTITUDE 4.0 Hz, LOCAL_POSITION_NED 4.0 Hz``."""
        rates = self.rates_hz or {}
        return ", ".join(f"{name} {rates.get(name, math.nan):.1f} Hz" for name in WATCHED_STREAMS)

    def report(self) -> dict:
        """For summary.json (``telemetry_rate``): the limits, the re-assertions, every drop, the lowest rates."""
        return {
            "streams": list(WATCHED_STREAMS),
            "requested_hz": self.requested_hz,
            "min_hz": self.min_hz,
            "grace_s": self.grace_s,
            "window_s": self.window_s,
            "reasserted": self.reasserted,
            "drops": self.drops,
            "lowest_hz": self.lowest_hz,
            "last_hz": self.rates_hz,
        }
