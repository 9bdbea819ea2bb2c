"""Telemetry stream scheduling (which message is due when), explicit time.

Each stream has an interval; :meth:`StreamScheduler.due` returns the streams
whose next send time has come.  A stream that fell behind (the loop was late)
sends once and re-phases, it does not burst to catch up: fresh samples matter
more to a delay-compensating ground station than an exact count.
"""

from __future__ import annotations

from dataclasses import dataclass

#: MAVLink message ids of the streams the vehicle can send.
MSG_IDS: dict[str, int] = {
    "HEARTBEAT": 0,
    "SYS_STATUS": 1,
    "GPS_RAW_INT": 24,
    "ATTITUDE": 30,
    "ATTITUDE_QUATERNION": 31,
    "LOCAL_POSITION_NED": 32,
    "GLOBAL_POSITION_INT": 33,
    "ATTITUDE_TARGET": 83,
    "EKF_STATUS_REPORT": 193,
    "HOME_POSITION": 242,
    "EXTENDED_SYS_STATE": 245,
}
NAMES_BY_ID: dict[int, str] = {v: k for k, v in MSG_IDS.items()}

#: REQUEST_DATA_STREAM groups (MAV_DATA_STREAM ids) -> streams, like ArduPilot's SRx_ groups.
DATA_STREAM_GROUPS: dict[int, tuple[str, ...]] = {
    0: ("SYS_STATUS", "ATTITUDE", "ATTITUDE_QUATERNION", "LOCAL_POSITION_NED", "ATTITUDE_TARGET",
        "GLOBAL_POSITION_INT", "EXTENDED_SYS_STATE"),
    2: ("SYS_STATUS", "EXTENDED_SYS_STATE"),  # EXTENDED_STATUS
    6: ("LOCAL_POSITION_NED", "GLOBAL_POSITION_INT"),  # POSITION
    10: ("ATTITUDE", "ATTITUDE_QUATERNION", "ATTITUDE_TARGET"),  # EXTRA1
}

#: Shortest interval a stream may have [s] (the physics step).
MIN_INTERVAL_S = 1e-3


def default_intervals(stream_rate_hz: float) -> dict[str, float | None]:
    """Default interval of each stream [s]; None means off.

    HEARTBEAT 1 Hz, SYS_STATUS 2 Hz, ATTITUDE_TARGET min(50 Hz, rate),
    GLOBAL_POSITION_INT min(10 Hz, rate), EXTENDED_SYS_STATE 1 Hz, HOME_POSITION
    0.5 Hz (PX4 streams it; ArduPilot sends it on request), GPS_RAW_INT and
    EKF_STATUS_REPORT off until asked for (MAV_CMD_SET_MESSAGE_INTERVAL), the
    others ``stream_rate_hz`` (0 turns those off, and GLOBAL_POSITION_INT).
    """
    fast = None if stream_rate_hz <= 0 else max(1.0 / stream_rate_hz, MIN_INTERVAL_S)
    target = None if fast is None else max(fast, 1.0 / 50.0)
    return {
        "HEARTBEAT": 1.0,
        "SYS_STATUS": 0.5,
        "ATTITUDE": fast,
        "ATTITUDE_QUATERNION": fast,
        "LOCAL_POSITION_NED": fast,
        "ATTITUDE_TARGET": target,
        "GLOBAL_POSITION_INT": None if fast is None else max(fast, 0.1),
        "EXTENDED_SYS_STATE": 1.0,
        "HOME_POSITION": 2.0,
        "GPS_RAW_INT": None,
        "EKF_STATUS_REPORT": None,
    }


@dataclass
class _Stream:
    interval: float | None
    next_due: float


class StreamScheduler:
    """Per-stream intervals and next-send times.

    Parameters
    ----------
    defaults : dict
        Stream name -> default interval [s] or None (off).
    now : float
        Current vehicle time [s]; the streams start staggered by 1 ms each so
        they do not all fall on the same step.
    """

    def __init__(self, defaults: dict[str, float | None], now: float = 0.0) -> None:
        self.defaults = dict(defaults)
        self._streams: dict[str, _Stream] = {}
        for i, (name, interval) in enumerate(self.defaults.items()):
            self._streams[name] = _Stream(interval, now + 1e-3 * (i + 1))

    def names(self) -> tuple[str, ...]:
        """Names of all streams."""
        return tuple(self._streams)

    def interval(self, name: str) -> float | None:
        """Current interval of a stream [s] (None: off)."""
        return self._streams[name].interval

    def set_interval(self, name: str, interval_s: float | None, now: float) -> None:
        """Change a stream's interval (None: off); the next send is one interval from now.

        Raises
        ------
        KeyError
            If the stream is unknown.
        """
        stream = self._streams[name]
        if interval_s is not None:
            interval_s = max(float(interval_s), MIN_INTERVAL_S)
            stream.next_due = min(stream.next_due, now + interval_s) if stream.interval else now + interval_s
        stream.interval = interval_s

    def reset(self, name: str, now: float) -> None:
        """Return a stream to its default interval."""
        self.set_interval(name, self.defaults[name], now)

    def due(self, now: float) -> list[str]:
        """Streams to send at ``now``; advances their schedule."""
        out = []
        eps = 1e-9
        for name, s in self._streams.items():
            if s.interval is None or now + eps < s.next_due:
                continue
            out.append(name)
            s.next_due += s.interval
            if s.next_due <= now + eps:  # fell behind: re-phase instead of bursting
                s.next_due = now + s.interval
        return out
