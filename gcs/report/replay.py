"""A flight's results from its tlog alone: the time series, summary.json and figures (``gcs replay``).

A tlog is what MAVProxy, QGroundControl and ``gcs fly`` (``OUT/flight.tlog``) write: each MAVLink frame
preceded by the 8-byte big-endian time it was received or sent [µs since 1970].  From it this module
rebuilds what the ground station saw: the vehicle's LOCAL_POSITION_NED and ATTITUDE as they arrived,
the SET_ATTITUDE_TARGET setpoints as they were sent (if the ground station that wrote it sent any), the
HEARTBEAT's mode and arming.

The rows of the series are the ground's ticks (one per setpoint sent, as ``gcs fly`` writes them), or,
when the tlog holds no setpoint stream, one per LOCAL_POSITION_NED received.  Each row holds the
newest measurement received before it, the time that measurement was taken on the ground clock (the
vehicle's ``time_boot_ms`` plus the fastest transit seen, as :class:`gcs.flight.mavlink_client.SampleClock`
maps it) and, when the flight is the Section 5 mission, the desired state at that time.

How the mission is placed (as :meth:`gcs.flight.mission.MissionFlight.prepare` places it): its origin
is the vehicle's (x, y, heading) when it was armed and the ground station started the mission; its
time 0 is that of the tick grid of the setpoints with thrust, refined to microseconds by their yaw
(``gcs fly`` sends the heading psi_d(t + h)) and the telemetry each tick read.  Without setpoints (a
second ground station's log) time 0 is searched within 3 s after arming for the smallest tracking error.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from gcs.control.attitude import euler_from_quaternion, unwrap_to
from gcs.control.trajectory import LemniscateMission
from gcs.protocol.setpoints import IDLE_THRUST, SPOOL_THRUST
from gcs.report.metrics import compute_metrics
from gcs.report.results import write_figures, write_json, write_series

#: Columns of the replayed time series (``t_meas``: when the row's measurement was taken, mission time).
REPLAY_COLUMNS = ("t", "x", "y", "z", "psi", "x_d", "y_d", "z_d", "psi_d", "roll", "pitch", "roll_cmd",
                  "pitch_cmd", "thrust", "tilt_deg", "t_meas", "telemetry_age_ms", "armed", "custom_mode")
MISSIONS = ("auto", "paper", "none")
#: Messages decoded (the others are skipped by their id without decoding).
_WANTED = {mavlink.MAVLINK_MSG_ID_HEARTBEAT, mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
           mavlink.MAVLINK_MSG_ID_ATTITUDE, mavlink.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET,
           mavlink.MAVLINK_MSG_ID_STATUSTEXT, mavlink.MAVLINK_MSG_ID_TIMESYNC}
#: Plausible tlog stamps: 2001 .. 2100 [µs].
_STAMP_RANGE = (978_307_200 * 10**6, 4_102_444_800 * 10**6)
#: A flight is the paper's mission (``--mission auto``) when, on one axis at least, its displacement from the
#: mission's hover point over the metrics window correlates with the lemniscate's at least this much (the
#: recorded flights: 0.91-1.0 for this ground station's, at most 0.16 for hover-and-excite identifications).
PAPER_CORRELATION = 0.5
#: SampleClock's window [samples].
CLOCK_WINDOW = 500


class TlogError(ValueError):
    """The file is not a usable tlog; the message says why in one line."""


@dataclass
class TlogFlight:
    """What a tlog holds of one vehicle, as arrays in arrival order (times: wall clock [s]).

    Attributes
    ----------
    sysid : int
        The vehicle's system id (the first HEARTBEAT that is not a ground station's).
    autopilot : int
        Its HEARTBEAT autopilot (3 ArduPilot, 12 PX4).
    position : numpy.ndarray
        (n, 8): arrival, time_boot [s], x, y, z, vx, vy, vz [m, m/s] (NED).
    attitude : numpy.ndarray
        (n, 7): arrival, roll, pitch, yaw, p, q, r [rad, rad/s].
    setpoints : numpy.ndarray
        (n, 6): sent, roll, pitch, yaw [rad], thrust (normalised), type_mask: SET_ATTITUDE_TARGET to the vehicle.
    heartbeats : numpy.ndarray
        (n, 3): arrival, custom_mode, armed (0/1).
    statustexts : list of (float, str)
    frames : int
        Frames read; ``skipped_bytes`` bytes were not frames.
    round_trip_s : float or None
        Median round trip of the TIMESYNC requests the ground station logged and the answers it logged [s].
    """

    sysid: int
    autopilot: int
    position: np.ndarray
    attitude: np.ndarray
    setpoints: np.ndarray
    heartbeats: np.ndarray
    statustexts: list = field(default_factory=list)
    frames: int = 0
    skipped_bytes: int = 0
    round_trip_s: float | None = None


def _frame_length(buf: bytes, i: int) -> int | None:
    """Length of the MAVLink frame starting at ``buf[i]`` (None: no frame starts there)."""
    if i + 2 > len(buf):
        return None
    magic = buf[i]
    if magic == 0xFD:  # MAVLink 2: header 10, crc 2, signature 13 when incompat flag 1
        if i + 3 > len(buf):
            return None
        return 12 + buf[i + 1] + (13 if buf[i + 2] & 0x01 else 0)
    if magic == 0xFE:
        return 8 + buf[i + 1]
    return None


def _msg_id(buf: bytes, i: int) -> int:
    if buf[i] == 0xFD:
        return buf[i + 7] | buf[i + 8] << 8 | buf[i + 9] << 16
    return buf[i + 5]


def _plausible_stamp(buf: bytes, i: int) -> bool:
    if i + 9 > len(buf):
        return False
    stamp = struct.unpack_from(">Q", buf, i)[0]
    return _STAMP_RANGE[0] <= stamp <= _STAMP_RANGE[1] and buf[i + 8] in (0xFD, 0xFE)


def iter_frames(data: bytes):  # noqa: ANN201 - yields (stamp_s, msg_id, frame bytes)
    """The frames of a tlog's bytes: (stamp [s], message id, frame); garbage is skipped up to the next frame.

    Raises
    ------
    TlogError
        The file does not start like a tlog (an 8-byte plausible time stamp, then a MAVLink magic byte).
    """
    if not data:
        raise TlogError("empty file")
    if not _plausible_stamp(data, 0):
        raise TlogError("not a tlog: it does not start with an 8-byte big-endian µs time stamp and a MAVLink frame")
    i, n = 0, len(data)
    while i + 9 <= n:
        if not _plausible_stamp(data, i):
            j = data.find(b"\xfd", i + 1)
            k = data.find(b"\xfe", i + 1)
            candidates = [c - 8 for c in (j, k) if c >= 8]
            i = min([c for c in candidates if c > i] or [n])
            continue
        length = _frame_length(data, i + 8)
        if length is None or i + 8 + length > n:
            break  # a truncated last frame
        stamp = struct.unpack_from(">Q", data, i)[0] / 1e6
        yield stamp, _msg_id(data, i + 8), data[i + 8:i + 8 + length], i
        i += 8 + length


def read_tlog(path: str | Path) -> TlogFlight:
    """Read one vehicle's flight from a tlog.

    Parameters
    ----------
    path : str or Path

    Returns
    -------
    TlogFlight

    Raises
    ------
    TlogError
        Unreadable, not a tlog, no vehicle HEARTBEAT, or no LOCAL_POSITION_NED and ATTITUDE from it.
    """
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise TlogError(f"cannot read {path}: {exc.strerror or exc}") from None
    mav = mavlink.MAVLink(None)
    mav.robust_parsing = True
    sysid: int | None = None
    autopilot = 0
    pos, att, sp, hb, texts = [], [], [], [], []
    frames, covered, last_end = 0, 0, 0
    pending: list[tuple[float, object]] = []  # vehicle messages seen before its first HEARTBEAT
    timesync: dict[int, float] = {}  # ts1 of a request -> when it was logged
    rtts: list[float] = []
    for stamp, msg_id, frame, offset in iter_frames(data):
        frames += 1
        covered += 8 + len(frame)
        last_end = offset + 8 + len(frame)
        if msg_id not in _WANTED:
            continue
        try:
            msgs = mav.parse_buffer(frame) or []
        except Exception:  # noqa: BLE001 - a corrupt frame is skipped
            msgs = []
        for msg in msgs:
            if msg.get_type() == "BAD_DATA":
                continue
            if msg.get_type() == "TIMESYNC":
                if msg.tc1 == 0:
                    timesync[msg.ts1] = stamp
                elif msg.ts1 in timesync and sysid is not None and msg.get_srcSystem() == sysid:
                    rtts.append(stamp - timesync[msg.ts1])
                continue
            if sysid is None and msg.get_type() == "HEARTBEAT" and msg.type != mavlink.MAV_TYPE_GCS \
                    and msg.autopilot != mavlink.MAV_AUTOPILOT_INVALID:
                sysid, autopilot = msg.get_srcSystem(), msg.autopilot
                for s, m in pending:
                    _take(m, s, sysid, pos, att, sp, hb, texts)
                pending = []
            if sysid is None:
                pending.append((stamp, msg))
            else:
                _take(msg, stamp, sysid, pos, att, sp, hb, texts)
    if frames == 0:
        raise TlogError("not a tlog: no MAVLink frame found")
    if sysid is None:
        raise TlogError(f"no vehicle HEARTBEAT in {frames} frames (only ground stations, or not MAVLink)")
    if not pos or not att:
        raise TlogError(f"vehicle {sysid} sent no LOCAL_POSITION_NED or no ATTITUDE: nothing to replay")
    return TlogFlight(sysid, autopilot, np.array(pos, float), np.array(att, float),
                      np.array(sp, float).reshape(-1, 6), np.array(hb, float), texts, frames,
                      max(0, last_end - covered), float(np.median(rtts)) if rtts else None)


def _take(msg, stamp: float, sysid: int, pos: list, att: list, sp: list, hb: list, texts: list) -> None:  # noqa: ANN001
    """File one decoded message (from the vehicle, or a setpoint to it)."""
    mtype, src = msg.get_type(), msg.get_srcSystem()
    if mtype == "SET_ATTITUDE_TARGET":
        if src != sysid and msg.target_system in (sysid, 0):
            roll, pitch, yaw = euler_from_quaternion(tuple(msg.q))
            sp.append((stamp, roll, pitch, yaw, msg.thrust, msg.type_mask))
        return
    if src != sysid:
        return
    if mtype == "LOCAL_POSITION_NED":
        values = (msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz)
        if all(math.isfinite(v) for v in values):
            pos.append((stamp, msg.time_boot_ms / 1000.0, *values))
    elif mtype == "ATTITUDE":
        values = (msg.roll, msg.pitch, msg.yaw, msg.rollspeed, msg.pitchspeed, msg.yawspeed)
        if all(math.isfinite(v) for v in values):
            att.append((stamp, *values))
    elif mtype == "HEARTBEAT":
        if msg.type != mavlink.MAV_TYPE_GCS and msg.autopilot != mavlink.MAV_AUTOPILOT_INVALID:
            hb.append((stamp, msg.custom_mode, 1.0 if msg.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED else 0.0))
    elif mtype == "STATUSTEXT":
        text = msg.text if isinstance(msg.text, str) else msg.text.decode(errors="replace")
        texts.append((stamp, text.rstrip("\x00")))


def sample_times(arrival: np.ndarray, stamp: np.ndarray, window: int = CLOCK_WINDOW) -> np.ndarray:
    """When each sample was taken on the ground clock: its stamp plus the fastest transit of the last ``window``.

    The same rule as :class:`gcs.flight.mavlink_client.SampleClock` (a stamp of 0 keeps the arrival; a stamp
    going back by more than 1 s, a reboot, starts afresh).
    """
    out = np.array(arrival, dtype=float)
    offsets: list[tuple[int, float]] = []
    start, last = 0, -math.inf
    for k, (a, s) in enumerate(zip(arrival, stamp)):
        if s <= 0.0 or not math.isfinite(s):
            continue
        if s < last - 1.0:
            offsets = []
            start = 0
        last = s
        off = a - s
        while len(offsets) > start and offsets[-1][1] >= off:
            offsets.pop()
        offsets.append((k, off))
        while offsets[start][0] <= k - window:
            start += 1
        out[k] = min(s + offsets[start][1], a)
    return out


def _latest(times: np.ndarray, at: np.ndarray, strict: bool = True) -> np.ndarray:
    """Index of the newest sample of ``times`` before each of ``at`` (-1: none yet)."""
    return np.searchsorted(times, at, side="left" if strict else "right") - 1


@dataclass(frozen=True)
class Replay:
    """A replayed flight: its series (REPLAY_COLUMNS) and summary.

    Attributes
    ----------
    series : numpy.ndarray
    summary : dict
    mission : LemniscateMission or None
    """

    series: np.ndarray
    summary: dict
    mission: LemniscateMission | None


def _mission_start(flight: TlogFlight) -> tuple[int | None, int | None]:
    """(first, last) index of the mission's setpoint stream: from the first after the idle (zero-thrust) and
    motor-start (:data:`SPOOL_THRUST`) ones, if any, to the last with thrust before the closing run of idle
    ones (on the ground after landing)."""
    sp = flight.setpoints
    if len(sp) == 0:
        return None, None
    thrust = sp[:, 4]
    waiting = (thrust == IDLE_THRUST) | (thrust == np.float32(SPOOL_THRUST))  # (sent as float32)
    begun = np.flatnonzero(~waiting)  # (every one of these has thrust: it is neither idle nor spooling)
    if len(begun) == 0:
        return None, None
    return int(begun[0]), int(np.flatnonzero(thrust > 0.0)[-1])


def _tick_period(sent: np.ndarray) -> float:
    """The ground loop's period [s]: the median spacing of its setpoints, as a whole number of Hz when near one."""
    if len(sent) < 2:
        return 0.01
    period = float(np.median(np.diff(sent)))
    rate = 1.0 / period if period > 0 else 100.0
    return 1.0 / round(rate) if abs(rate - round(rate)) < 0.02 * rate else period


def _phase_edge(values: np.ndarray, period: float, bins: int = 200, floor: float = 0.02) -> float:
    """The lower edge, modulo ``period``, of the crowd of ``values`` just after one phase.

    Ticks leave just after their slot: the phases of their times crowd just after the slots' phase, and
    the few very late ones spread over the rest of the period.  The edge is the lowest phase below the
    densest bin whose bins all hold at least ``floor`` of that bin's count; the earliest value there.
    """
    phase = np.mod(values, period)
    counts, edges = np.histogram(phase, bins=bins, range=(0.0, period))
    mode = int(np.argmax(counts))
    k = mode
    for _ in range(bins - 1):
        below = (k - 1) % bins
        if counts[below] < floor * counts[mode]:
            break
        k = below
    rel = np.mod(phase - edges[k], period)  # from the edge bin's start, wrapping
    span = np.mod(edges[mode + 1] - edges[k], period) or period
    inside = rel[rel <= span]
    return float(np.mod(edges[k] + (np.min(inside) if len(inside) else 0.0), period))


def _grid_start(sent: np.ndarray, period: float) -> float:
    """Time 0 of a fixed-rate loop (tick n due at t0 + n period; a tick later than a period skips slots)
    from its send times [s], to within the loop's shortest lateness: the newest instant at the lower
    edge of the send phases (:func:`_phase_edge`) not after the first send."""
    edge = _phase_edge(sent - sent[0], period)
    return float(sent[0] - np.mod(-edge, period))


def _yaw_ticks(cmd: np.ndarray, t_rough: np.ndarray, mission: LemniscateMission, horizon: float,
               min_rate: float = 0.02) -> tuple[np.ndarray, np.ndarray]:
    """The exact mission times of the ticks whose yaw setpoint is the heading psi_d(t + horizon) of eq. (17).

    ``gcs fly`` sends the desired heading ``horizon`` ahead (``yaw_mode`` desired); where psi_d changes
    faster than ``min_rate`` [rad/s] its inverse gives the tick's own time to the float32 precision of the
    quaternion (about a microsecond).

    Returns
    -------
    index : numpy.ndarray
        Rows of ``cmd`` solved.
    t : numpy.ndarray
        Their mission times [s].
    """
    idx, out = [], []
    lo, hi = mission.start_s + 0.2, mission.end_s - 0.2
    for k in np.flatnonzero((t_rough + horizon > lo) & (t_rough + horizon < hi)):
        s = float(t_rough[k] + horizon)
        d = mission.derivatives(s, order=1)
        if abs(d[1][3]) < min_rate:
            continue
        yaw = unwrap_to(float(cmd[k, 3]), d[0][3])
        for _ in range(4):
            d = mission.derivatives(s, order=1)
            if abs(d[1][3]) < min_rate:
                break
            step = (d[0][3] - yaw) / d[1][3]
            s -= step
            if abs(step) < 1e-9:
                break
        if abs(s - (t_rough[k] + horizon)) < 0.02:  # (a yaw the law did not send: left out)
            idx.append(int(k))
            out.append(s - horizon)
    return np.array(idx, dtype=int), np.array(out, dtype=float)


def _before_gap(flight: TlogFlight, first_wall: float, look_back_s: float = 0.5) -> float:
    """When the ground station read the vehicle's start state: just before the quiet gap that precedes its
    first mission setpoint (``prepare()`` ends, the controller is built and the heap collected, then the loop
    reads the telemetry queued meanwhile and sends).  Without a gap, the first setpoint's time."""
    stamps = np.concatenate([flight.position[:, 0], flight.attitude[:, 0], flight.setpoints[:, 0]])
    stamps = np.sort(stamps[(stamps > first_wall - look_back_s) & (stamps < first_wall)])
    stamps = np.append(stamps, first_wall)
    if len(stamps) < 2:
        return first_wall
    gaps = np.diff(stamps)
    k = int(np.argmax(gaps))
    return float(stamps[k]) if gaps[k] > 0.02 else first_wall


def _state_at(flight: TlogFlight, wall: float, yaw_unwrapped: np.ndarray) -> tuple[float, float, float] | None:
    """(x, y, heading) of the newest position and attitude received by ``wall`` [s]."""
    ip = _latest(flight.position[:, 0], np.array([wall]), strict=False)[0]
    ia = _latest(flight.attitude[:, 0], np.array([wall]), strict=False)[0]
    if ip < 0 or ia < 0:
        return None
    return float(flight.position[ip, 2]), float(flight.position[ip, 3]), float(yaw_unwrapped[ia])


def _unwrapped_yaw(yaw: np.ndarray) -> np.ndarray:
    out = np.empty_like(yaw)
    ref = None
    for k, v in enumerate(yaw):
        ref = v if ref is None else unwrap_to(float(v), ref)
        out[k] = ref
    return out


def _desired(mission: LemniscateMission, t: np.ndarray) -> np.ndarray:
    return np.array([mission.derivatives(float(v), order=0)[0] for v in t]).reshape(-1, 4)


def _correlation(flown: np.ndarray, desired: np.ndarray, hover: np.ndarray) -> list[float]:
    """Per axis (x, y, z): cosine of the flown and the desired displacements from the hover point (1: same)."""
    m = flown - hover
    d = desired - hover
    out = []
    for j in range(flown.shape[1]):
        den = math.sqrt(float(np.sum(m[:, j] ** 2)) * float(np.sum(d[:, j] ** 2)))
        out.append(float(np.sum(m[:, j] * d[:, j]) / den) if den > 0 else 0.0)
    return out


def replay_flight(flight: TlogFlight, mission_mode: str = "auto", tau: float = 0.0,
                  base_mission: LemniscateMission | None = None) -> Replay:
    """Rebuild a flight's series and summary from what its tlog holds.

    Parameters
    ----------
    flight : TlogFlight
    mission_mode : str
        ``auto`` (the paper's mission when the flown path follows it on one axis, :data:`PAPER_CORRELATION`),
        ``paper`` or ``none`` (no tracking errors).
    tau : float
        The horizon the ground station flew with [s] (0: unknown): taken when its yaw setpoints agree with
        it, else the one they show (:func:`_clock_from_yaw`); reported, and the figures' horizon (a tlog
        holds no prediction).
    base_mission : LemniscateMission or None
        The mission's timing (default: the paper's); its origin is found in the tlog.

    Returns
    -------
    Replay
    """
    if mission_mode not in MISSIONS:
        raise ValueError(f"unknown mission {mission_mode!r}; choose one of {', '.join(MISSIONS)}")
    base_mission = base_mission or LemniscateMission()
    pos, att, hb = flight.position, flight.attitude, flight.heartbeats
    yaw_u = _unwrapped_yaw(att[:, 3])
    taken = sample_times(pos[:, 0], pos[:, 1])
    first, last = _mission_start(flight)
    if first is not None:  # a ground station's setpoint stream: its ticks are the rows
        rows_wall = flight.setpoints[first:last + 1, 0]
        cmd = flight.setpoints[first:last + 1]
        period = _tick_period(rows_wall)
        t0 = _grid_start(rows_wall, period)
        origin_wall = _before_gap(flight, float(rows_wall[0]))
        time_from = "the tick grid of the setpoints with thrust"
    else:
        rows_wall = pos[:, 0]
        cmd = None
        armed = hb[hb[:, 2] > 0] if len(hb) else hb
        t0 = float(armed[0, 0]) if len(armed) else float(pos[0, 0])
        origin_wall = t0
        time_from = "arming" if len(armed) else "first position"
        period = float(np.median(np.diff(rows_wall))) if len(rows_wall) > 1 else 0.01
    ip = _latest(pos[:, 0], rows_wall)
    ia = _latest(att[:, 0], rows_wall)
    ok = (ip >= 0) & (ia >= 0)
    rows_wall, ip, ia = rows_wall[ok], ip[ok], ia[ok]
    if cmd is not None:
        cmd = cmd[ok]
    if len(rows_wall) == 0:
        raise TlogError("no setpoint or position with both a position and an attitude received before it")
    ih = _latest(hb[:, 0], rows_wall, strict=False) if len(hb) else np.full(len(rows_wall), -1)

    def build(t0_wall: float, origin: tuple[float, float, float] | None) -> np.ndarray:
        t = rows_wall - t0_wall if tick_t is None else tick_t
        t_meas = taken[ip] - t0_wall
        if origin is not None:
            desired = _desired(replace(base_mission, origin=origin), t_meas)
        else:
            desired = np.full((len(t), 4), np.nan)
        roll, pitch = att[ia, 1], att[ia, 2]
        tilt = np.degrees(np.arccos(np.clip(np.cos(roll) * np.cos(pitch), -1.0, 1.0)))
        nan = np.full(len(t), np.nan)
        hb_mode = np.where(ih >= 0, hb[np.maximum(ih, 0), 1], np.nan) if len(hb) else nan
        hb_armed = np.where(ih >= 0, hb[np.maximum(ih, 0), 2], np.nan) if len(hb) else nan
        return np.column_stack([
            t, pos[ip, 2], pos[ip, 3], pos[ip, 4], yaw_u[ia], desired,
            roll, pitch, cmd[:, 1] if cmd is not None else nan, cmd[:, 2] if cmd is not None else nan,
            cmd[:, 4] if cmd is not None else nan, tilt, t_meas, (rows_wall - taken[ip]) * 1000.0,
            hb_armed, hb_mode,
        ])

    origin = _state_at(flight, origin_wall, yaw_u)
    mission = replace(base_mission, origin=origin) if origin is not None else None
    tick_t = None
    horizon_from = "--tau" if tau > 0 else "none given"
    if cmd is not None and mission is not None and mission_mode != "none":
        t0, tick_t, horizon, how = _clock_from_yaw(flight, rows_wall, cmd, ip, ia, t0, mission, tau, period)
        if horizon is not None:
            time_from = "the ticks' yaw setpoints psi_d(t + h) and the telemetry each tick read"
            tau, horizon_from = horizon, how
    elif cmd is None and mission is not None and mission_mode != "none":
        t0 = _search_start(flight, taken, ip, t0, mission)
        time_from += " + the best-fitting start within 3 s"
    series = build(t0, origin if mission_mode != "none" else None)
    col = {n: i for i, n in enumerate(REPLAY_COLUMNS)}
    correlation = None
    if mission is not None and mission_mode != "none":
        window = _in_window(series[:, col["t"]], base_mission)
        flown = series[window][:, [col["x"], col["y"], col["z"]]]
        wanted = series[window][:, [col["x_d"], col["y_d"], col["z_d"]]]
        hover = np.array([origin[0], origin[1], base_mission.hover_z_m])
        correlation = _correlation(flown, wanted, hover) if len(flown) else [0.0, 0.0, 0.0]
    is_paper = mission_mode == "paper" or (mission_mode == "auto" and correlation is not None
                                           and max(correlation) >= PAPER_CORRELATION)
    if not is_paper:
        series[:, [col["x_d"], col["y_d"], col["z_d"], col["psi_d"]]] = np.nan
    summary = _summary(flight, series, mission if is_paper else None, tau, correlation, mission_mode,
                       time_from, t0, period, cmd is not None)
    summary["horizon_from"] = horizon_from
    return Replay(series, summary, mission if is_paper else None)


def _clock_from_yaw(flight: TlogFlight, rows_wall: np.ndarray, cmd: np.ndarray, ip: np.ndarray, ia: np.ndarray,
                    t0: float, mission: LemniscateMission, tau: float,
                    period: float) -> tuple[float, np.ndarray, float | None, str]:
    """Mission time 0 on the tlog's clock, each tick's mission time and the horizon, from the yaw setpoints.

    A tick sends psi_d(t_k + h): solving gives t_k + h.  Ticks are due every period and run late by
    less than one, so ``(t_k + h) - n_k period`` is h plus the tick's lateness: its minimum over the
    flight is h to within the shortest lateness (tens of microseconds).  ``tau`` (``--tau``) is taken
    for h when it agrees with that to 0.3 ms (a ``--measure-delay`` flight flies its measured
    round trip instead).  A tick at t_k read all the telemetry logged before it and none after, so t0
    is at least ``logged - t_k`` for the newest position and attitude each tick read; the largest of
    these is t0 to within the shortest gap between a message and a tick (microseconds).

    Returns
    -------
    t0 : float
        [s, tlog clock] (the one given when the yaw setpoints do not solve: another yaw mode).
    t : numpy.ndarray
        Every tick's mission time [s] (the solved ones exact, the others their send time less the median
        send delay of the solved ones).
    horizon : float or None
        h [s], None when not solved.
    how : str
        Where h came from.
    """
    t_rough = rows_wall - t0
    k, s_plus = _yaw_ticks(cmd, t_rough, mission, tau or 0.1)
    if len(k) < 20:
        return t0, t_rough, None, "not solved"
    s_plus = s_plus + (tau or 0.1)  # t_k + h
    # t_k = n_k period + lateness: the phases of t_k + h crowd just after h's phase; its whole periods are
    # those of the guess (--tau, else the TIMESYNC round trip, which --measure-delay flies)
    guess = tau or _round_trip(flight) or 0.1
    edge = _phase_edge(s_plus, period)
    h_grid = edge + period * round((guess - edge) / period)
    if tau > 0 and -2e-4 <= h_grid - tau <= 3e-4:
        horizon, how = tau, "--tau, as the yaw setpoints show"
    else:
        horizon, how = h_grid, "the yaw setpoints against the tick grid"
    t_exact = s_plus - horizon
    read = np.maximum(flight.position[ip[k], 0], flight.attitude[ia[k], 0])
    t0_new = float(np.max(read - t_exact))
    send_delay = rows_wall[k] - t0_new - t_exact
    if np.min(send_delay) < -1e-4 or abs(t0_new - t0) > 0.05:  # not this ground station's clock: keep the grid
        return t0, t_rough, None, "not solved"
    t = rows_wall - t0_new - float(np.median(send_delay))
    t[k] = t_exact
    return t0_new, t, horizon, how


def _round_trip(flight: TlogFlight) -> float | None:
    """Median TIMESYNC round trip of the ground station that wrote the tlog [s] (None without answers)."""
    return flight.round_trip_s


def _in_window(t: np.ndarray, mission: LemniscateMission) -> np.ndarray:
    return (t >= mission.start_s) & (t <= mission.end_s)


def _search_start(flight: TlogFlight, taken: np.ndarray, ip: np.ndarray, t0: float,
                  mission: LemniscateMission) -> float:
    """Mission time 0 within 3 s after ``t0`` [s] that makes the tracking error in the window smallest
    (10 ms, then 0.2 ms, then 10 us steps)."""
    grid = np.arange(-1.0, mission.duration_s + 4.0, 0.002)
    desired = _desired(mission, grid)
    pos = flight.position[ip][:, 2:5]
    def cost(start: float) -> float:
        tm = taken[ip] - start
        m = (tm >= mission.start_s) & (tm <= mission.end_s)
        if not m.any():
            return math.inf
        d = np.column_stack([np.interp(tm[m], grid, desired[:, j]) for j in range(3)])
        return float(np.mean(np.sum((d - pos[m]) ** 2, axis=1)))

    best_t0 = t0
    for lo, hi, step in ((0.0, 3.0, 0.01), (-0.01, 0.01, 2e-4), (-2e-4, 2e-4, 1e-5)):  # coarse to fine
        centre = best_t0
        shifts = np.arange(lo, hi + step / 2, step)
        costs = [cost(centre + sh) for sh in shifts]
        best_t0 = centre + float(shifts[int(np.argmin(costs))])
    return best_t0


def _summary(flight: TlogFlight, series: np.ndarray, mission: LemniscateMission | None, tau: float,
             correlation: float | None, mission_mode: str, time_from: str, t0: float, period: float,
             ticks: bool) -> dict:
    col = {n: i for i, n in enumerate(REPLAY_COLUMNS)}
    t = series[:, col["t"]]
    summary: dict = {
        "source": "tlog replay",
        "vehicle_sysid": flight.sysid,
        "autopilot": {3: "ardupilot", 12: "px4"}.get(flight.autopilot, f"autopilot {flight.autopilot}"),
        "frames": flight.frames,
        "counts": {"LOCAL_POSITION_NED": len(flight.position), "ATTITUDE": len(flight.attitude),
                   "SET_ATTITUDE_TARGET": len(flight.setpoints), "HEARTBEAT": len(flight.heartbeats)},
        "rows": "setpoints sent (ground ticks)" if ticks else "positions received",
        "rate_hz": 1.0 / period if period > 0 else None,
        "mission_time_zero": {"from": time_from, "unix_s": t0},
        "mission": "paper" if mission is not None else "none",
        "mission_asked": mission_mode,
        "path_correlation_xyz": correlation,
        "horizon_s": tau,
        "duration_s": float(t[-1] - t[0]) if len(t) > 1 else 0.0,
        "max_tilt_deg": float(np.nanmax(series[:, col["tilt_deg"]])),
        "telemetry_age_ms": {"p50": float(np.percentile(series[:, col["telemetry_age_ms"]], 50)),
                             "max": float(np.max(series[:, col["telemetry_age_ms"]]))},
        "max_altitude_m": float(-np.min(series[:, col["z"]])),
        "statustexts": [text for _, text in flight.statustexts][-20:],
    }
    if mission is not None:
        summary["mission_origin"] = list(mission.origin)
        placeholder = series.copy()  # compute_metrics wants prediction columns; a tlog holds none
        cols = list(REPLAY_COLUMNS) + ["x_p", "y_p", "z_p", "psi_p", "nu_z", "nu_psi"]
        extra = np.column_stack([series[:, col[a]] for a in ("x", "y", "z", "psi")] + [np.zeros(len(t))] * 2)
        placeholder = np.column_stack([placeholder, extra])
        finite = np.nan_to_num(placeholder, nan=0.0)  # NaN command columns (no setpoints) are not divergence
        metrics = compute_metrics(finite, cols, 0.0, None, None, window=(mission.start_s, mission.end_s))
        summary.update(metrics.as_dict())
        summary["rms_prediction_error_m"] = None  # not in a tlog
        in_w = _in_window(t, mission)
        err = series[in_w][:, [col["x_d"], col["y_d"], col["z_d"]]] - series[in_w][:, [col["x"], col["y"], col["z"]]]
        summary["rms_axis_error_m"] = dict(zip("xyz", np.sqrt(np.mean(err**2, axis=0)).tolist())) if len(err) else None
        summary["covers_window"] = bool(len(t) and t[0] <= mission.start_s and t[-1] >= mission.end_s)
    return summary


def write_replay(replay: Replay, out: Path, figures: bool = True) -> list[str]:
    """Write summary.json, timeseries.csv and the figures (Figs. 3-5 for the mission, flight.png always).

    Returns
    -------
    list of str
        The files written.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    write_series(out / "timeseries.csv", replay.series, REPLAY_COLUMNS)
    written = ["summary.json", "timeseries.csv"]
    if figures and len(replay.series) > 10:
        if replay.mission is not None:
            written += write_figures(out, replay.series, REPLAY_COLUMNS, replay.summary["horizon_s"])
        plot_flight(replay.series, out / "flight.png", replay.summary)
        written.append("flight.png")
    summary = dict(replay.summary, files=written)
    write_json(out / "summary.json", summary)
    return written


def plot_flight(series: np.ndarray, path: Path, summary: dict) -> Path:
    """Any flight: path from above, altitude, attitude (measured and commanded) and tilt against time."""
    from gcs.report import figures  # matplotlib only when needed

    plt = figures.plt
    col = {n: i for i, n in enumerate(REPLAY_COLUMNS)}
    t = series[:, col["t"]]
    fig, axes = plt.subplots(2, 2, figsize=figures.FIGSIZE)
    ax = axes[0, 0]
    if summary.get("mission") == "paper":
        ax.plot(series[:, col["y_d"]], series[:, col["x_d"]], **figures.STYLE["desired"])
    ax.plot(series[:, col["y"]], series[:, col["x"]], **figures.STYLE["flown"])
    ax.set_xlabel("East y [m]")
    ax.set_ylabel("North x [m]")
    ax.set_title("path from above", fontsize=10)
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend(fontsize=8)
    ax = axes[0, 1]
    if summary.get("mission") == "paper":
        ax.plot(t, -series[:, col["z_d"]], **figures.STYLE["desired"])
    ax.plot(t, -series[:, col["z"]], **figures.STYLE["flown"])
    ax.set_xlabel("mission time t [s]")
    ax.set_ylabel("altitude \u2212z [m]")
    ax.set_title("altitude", fontsize=10)
    ax = axes[1, 0]
    for name, color in (("roll", "tab:blue"), ("pitch", "tab:red")):
        ax.plot(t, np.degrees(series[:, col[name]]), color=color, linewidth=1.0, label=f"{name} measured")
        if np.isfinite(series[:, col[name + "_cmd"]]).any():
            ax.plot(t, np.degrees(series[:, col[name + "_cmd"]]), color=color, linewidth=0.8, linestyle=":",
                    label=f"{name} sent")
    ax.set_xlabel("mission time t [s]")
    ax.set_ylabel("[deg]")
    ax.set_title("attitude", fontsize=10)
    ax.legend(fontsize=8, ncol=2)
    ax = axes[1, 1]
    ax.plot(t, series[:, col["tilt_deg"]], color="tab:green", linewidth=1.0)
    ax.set_xlabel("mission time t [s]")
    ax.set_ylabel("tilt [deg]")
    ax.set_title("tilt", fontsize=10)
    for a in axes.flat:
        a.grid(True, alpha=0.3)
    fig.suptitle(f"replayed from the tlog: vehicle {summary.get('vehicle_sysid')} ({summary.get('autopilot')}), "
                 f"mission {summary.get('mission')}")
    fig.tight_layout(rect=(0, 0, 1, 0.95))
    return figures._save(fig, path)
