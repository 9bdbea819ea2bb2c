"""Identify the autopilot's attitude response from flight data (beyond the paper).

Model: the measured roll/pitch follow the commanded ones through the round
trip d (uplink, plus downlink since ATTITUDE comes back late) and a
first-order lag T with gain K::

    theta_m[k] = a theta_m[k-1] + b theta_c[k-1-n],   a = exp(-dt/T),  K = b / (1 - a)

fitted by least squares over both axes, n = round(d / dt) ticks.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class LagEstimate:
    """A first-order lag fitted to commanded vs measured attitude.

    Attributes
    ----------
    time_constant_s : float
        T [s] beyond the round trip.
    gain : float
        K (1 = the attitude reaches its target).
    delay_s : float
        The pure delay assumed (the measured round trip) [s].
    residual_rad : float
        RMS one-step prediction residual [rad].
    samples : int
    """

    time_constant_s: float
    gain: float
    delay_s: float
    residual_rad: float
    samples: int

    def as_dict(self) -> dict:
        """JSON-ready."""
        return {"time_constant_s": self.time_constant_s, "gain": self.gain, "delay_s": self.delay_s,
                "residual_rad": self.residual_rad, "samples": self.samples}


def identify_attitude_lag(
    t: np.ndarray, commanded: np.ndarray, measured: np.ndarray, delay_s: float
) -> LagEstimate | None:
    """Fit T and K on uniformly sampled rows.

    Parameters
    ----------
    t : (N,) array
        Tick times [s] (uniform spacing).
    commanded, measured : (N, 2) arrays
        Commanded and measured (roll, pitch) [rad].
    delay_s : float
        Pure delay between command and its effect in the measurements [s].

    Returns
    -------
    LagEstimate or None
        None when the data do not excite the attitude (or the fit is not a stable lag).
    """
    if len(t) < 50:
        return None
    dt = float(np.median(np.diff(t)))
    n = max(0, int(round(delay_s / dt)))
    rows_y, rows_x = [], []
    for axis in range(2):
        y = measured[:, axis]
        u = commanded[:, axis]
        k0 = n + 1
        if len(y) <= k0 + 10:
            return None
        rows_y.append(y[k0:])
        rows_x.append(np.column_stack([y[k0 - 1 : -1], u[: len(y) - k0]]))
    y_all = np.concatenate(rows_y)
    x_all = np.vstack(rows_x)
    if np.std(x_all[:, 1]) < 1e-4:
        return None
    coef, *_ = np.linalg.lstsq(x_all, y_all, rcond=None)
    a, b = float(coef[0]), float(coef[1])
    if not (0.0 < a < 1.0):
        return None
    residual = float(np.sqrt(np.mean((x_all @ coef - y_all) ** 2)))
    return LagEstimate(-dt / math.log(a), b / (1.0 - a), n * dt, residual, len(y_all))


# ---------------------------------------------------------------------------------------------
# Identification from flight logs (docs/identification.md): blocks of a recorded flight, models
# fitted by output error, the thrust map and the telemetry's age.


@dataclass(frozen=True)
class ExcitationBlock:
    """One block of an identification flight on one axis.

    Attributes
    ----------
    label : str
        The block's name (its schedule entry).
    axis : str
        ``roll`` or ``pitch``.
    t_cmd, cmd, ff : arrays
        Setpoints as sent, from a lead-in before the block to its end: send time [s], angle [rad],
        rate feed-forward [rad/s] (0 where the setpoint asks the vehicle to ignore its rates).
    t_meas, meas : arrays
        The vehicle's measured angle over the block: its time on the ground clock (see
        :func:`attitude_blocks`) [s], angle [rad].
    excitation_rms : float
        RMS of the sent angle about its mean over the block [rad]: the scale of the residuals.
    """

    label: str
    axis: str
    t_cmd: np.ndarray
    cmd: np.ndarray
    ff: np.ndarray
    t_meas: np.ndarray
    meas: np.ndarray
    excitation_rms: float


def attitude_blocks(schedule: list[tuple[str, float]], setpoints: dict, measured: dict,
                    lead_in_s: float = 1.0, rates_used=None, time_base: str = "vehicle") -> list[ExcitationBlock]:
    """Cut a flight into its roll and pitch blocks (labels starting ``roll`` or ``pitch``).

    Parameters
    ----------
    schedule : list of (label, start [s])
        Each block ends where the next starts.
    setpoints : dict of arrays
        ``t`` [s], ``roll``, ``pitch`` [rad], ``roll_rate``, ``pitch_rate`` [rad/s], ``type_mask``.
    measured : dict of arrays
        ``t`` [s], ``roll``, ``pitch`` [rad] (ATTITUDE, or ATTITUDE_TARGET), optionally ``boot_s``
        (the vehicle's stamps) [s].
    time_base : str
        ``vehicle``: measurements sit at their vehicle stamp on the ground clock
        (:func:`vehicle_time_on_ground_clock`) when ``boot_s`` is there; ``receive``: at their arrival.
    lead_in_s : float
        Setpoints kept before the block's start so that the models start in their steady state [s].
    rates_used : callable or None
        type_mask -> bool array, True where the body rates are used; default: bits 0-1 clear
        (SET_ATTITUDE_TARGET's roll/pitch rate ignore bits).
    """
    blocks = []
    st, mt = setpoints["t"], measured["t"]
    if time_base == "vehicle" and "boot_s" in measured:
        mt = vehicle_time_on_ground_clock(mt, measured["boot_s"])
    mask = setpoints["type_mask"].astype(int)
    used = rates_used(mask) if rates_used is not None else (mask & 3) == 0
    for (label, t0), (_, t1) in zip(schedule[:-1], schedule[1:]):
        axis = "roll" if label.startswith("roll") else "pitch" if label.startswith("pitch") else None
        if axis is None:
            continue
        m = (st >= t0 - lead_in_s) & (st < t1)
        mm = (mt >= t0) & (mt < t1)
        inside = (st >= t0) & (st < t1)
        cmd = setpoints[axis]
        if m.sum() < 10 or mm.sum() < 10:
            continue
        excitation = float(np.sqrt(np.mean((cmd[inside] - cmd[inside].mean()) ** 2)))
        ff = np.where(used, setpoints[f"{axis}_rate"], 0.0)
        blocks.append(ExcitationBlock(label, axis, st[m], cmd[m], ff[m], mt[mm], measured[axis][mm], excitation))
    return blocks


@dataclass(frozen=True)
class ResponseModel:
    """An attitude-response model to fit: its parameters and its simulation.

    Attributes
    ----------
    name : str
    param_names : tuple of str
        The model's parameters (the delay is fitted alongside and not listed).
    initial : tuple of float
        Where the search starts.
    simulate : callable
        ``simulate(params, t_cmd, cmd, ff, t_out, delay_s) -> (M,) array`` [rad].
    """

    name: str
    param_names: tuple[str, ...]
    initial: tuple[float, ...]
    simulate: object


def _first_order(params, t_cmd, cmd, ff, t_out, delay_s, dt=0.0025):
    """T theta' = K theta_c(t - d) - theta, exact discretisation of the zero-order-held input."""
    tc, gain = params
    grid = np.arange(t_cmd[0] + delay_s, t_out[-1] + 2.0 * dt, dt)
    u = gain * cmd[np.clip(np.searchsorted(t_cmd + delay_s, grid, side="right") - 1, 0, len(cmd) - 1)]
    a = math.exp(-dt / tc)
    y = np.empty(len(grid))
    th = u[0]
    for k in range(len(grid)):
        th = u[k] + (th - u[k]) * a
        y[k] = th
    return np.interp(t_out, grid, y)


def _second_order(params, t_cmd, cmd, ff, t_out, delay_s, dt=0.0025):
    """theta'' = wn^2 (K theta_c(t - d) - theta) - 2 zeta wn theta' (semi-implicit Euler)."""
    wn, zeta, gain = params
    grid = np.arange(t_cmd[0] + delay_s, t_out[-1] + 2.0 * dt, dt)
    u = gain * cmd[np.clip(np.searchsorted(t_cmd + delay_s, grid, side="right") - 1, 0, len(cmd) - 1)]
    y = np.empty(len(grid))
    th, w = u[0], 0.0
    for k in range(len(grid)):
        w += (wn * wn * (u[k] - th) - 2.0 * zeta * wn * w) * dt
        th += w * dt
        y[k] = th
    return np.interp(t_out, grid, y)


FIRST_ORDER = ResponseModel("first-order + delay", ("time_constant_s", "gain"), (0.06, 1.0), _first_order)
SECOND_ORDER = ResponseModel("second-order + delay", ("natural_freq_rad_s", "damping", "gain"), (20.0, 0.7, 1.0),
                             _second_order)


@dataclass(frozen=True)
class ModelFit:
    """A model fitted to a set of blocks.

    Attributes
    ----------
    model : str
    params : dict
        Parameter name -> value (units in the name).
    delay_s : float
        Fitted pure delay from send to measurement [s].
    residual : float
        RMS of (model - measured) over all blocks' samples, each block's samples divided by its
        excitation RMS (so a block counts by its length, not by its amplitude).
    per_block : dict
        Block label -> RMS(model - measured) / excitation RMS of that block.
    """

    model: str
    params: dict
    delay_s: float
    residual: float
    per_block: dict

    def as_dict(self) -> dict:
        """JSON-ready."""
        return {"model": self.model, "params": self.params, "delay_s": self.delay_s,
                "residual": self.residual, "per_block": self.per_block}


def block_residuals(model: ResponseModel, params, delay_s: float, blocks: list[ExcitationBlock]) -> dict:
    """Block label -> RMS(model - measured) / excitation RMS."""
    out = {}
    for b in blocks:
        y = model.simulate(params, b.t_cmd, b.cmd, b.ff, b.t_meas, delay_s)
        out[b.label] = float(np.sqrt(np.mean((y - b.meas) ** 2)) / b.excitation_rms)
    return out


def fit_model(model: ResponseModel, blocks: list[ExcitationBlock], delay0_s: float = 0.02,
              max_evals: int = 600) -> ModelFit:
    """Fit one parameter set (and one delay) to all ``blocks`` by output error (Nelder-Mead).

    The model is simulated from the setpoints alone (not a one-step prediction from the measured
    attitude), so the residual is what an emulator with these parameters would miss.
    """
    from scipy.optimize import minimize

    n = sum(len(b.meas) for b in blocks)

    def cost(q):
        params, delay = q[:-1], q[-1]
        if delay < 0.0 or delay > 0.5 or any(p <= 0.0 for p in params):
            return 1e9
        total = 0.0
        with np.errstate(over="ignore", invalid="ignore"):  # an unstable trial step diverges: refused below
            for b in blocks:
                y = model.simulate(tuple(params), b.t_cmd, b.cmd, b.ff, b.t_meas, delay)
                total += float(np.sum(((y - b.meas) / b.excitation_rms) ** 2))
        return total if math.isfinite(total) else 1e9

    x0 = np.array(list(model.initial) + [delay0_s])
    res = minimize(cost, x0, method="Nelder-Mead",
                   options={"maxfev": max_evals, "xatol": 1e-5, "fatol": 1e-9, "adaptive": True})
    params, delay = tuple(float(v) for v in res.x[:-1]), float(res.x[-1])
    return ModelFit(model.name, dict(zip(model.param_names, params)), delay, math.sqrt(res.fun / n),
                    block_residuals(model, params, delay, blocks))


@dataclass(frozen=True)
class ThrustFit:
    """Vertical acceleration against the sent thrust: a_up = slope * thrust_tilted + intercept.

    Attributes
    ----------
    slope_m_s2 : float
        d(upward acceleration)/d(normalised thrust) [m/s^2].
    intercept_m_s2 : float
        [m/s^2].
    hover_thrust : float
        The thrust at which the upward acceleration is zero (-intercept / slope).
    delay_s : float
        Lag between the sent thrust and the acceleration that fits best [s].
    residual_m_s2 : float
        RMS residual [m/s^2].
    samples : int
    """

    slope_m_s2: float
    intercept_m_s2: float
    hover_thrust: float
    delay_s: float
    residual_m_s2: float
    samples: int

    def as_dict(self) -> dict:
        """JSON-ready."""
        return {"slope_m_s2": self.slope_m_s2, "intercept_m_s2": self.intercept_m_s2,
                "hover_thrust": self.hover_thrust, "delay_s": self.delay_s,
                "residual_m_s2": self.residual_m_s2, "samples": self.samples}


def fit_thrust_map(t_cmd: np.ndarray, thrust: np.ndarray, t_pos: np.ndarray, vz_ned: np.ndarray,
                   t0: float, t1: float, delays_s=None, smooth_s: float = 0.1,
                   tilt=None) -> ThrustFit | None:
    """Fit the upward acceleration (from LOCAL_POSITION_NED vz, NED) against the sent thrust over [t0, t1).

    Parameters
    ----------
    t_cmd, thrust : arrays
        Setpoint send times [s] and normalised thrust (0..1).
    t_pos, vz_ned : arrays
        LOCAL_POSITION_NED receive times [s] and vz [m/s, NED: positive down].
    t0, t1 : float
        The window [s] (a thrust doublet and the hover around it).
    delays_s : array or None
        Candidate lags [s]; the best is kept (default 0 to 0.3 s by 10 ms).
    smooth_s : float
        The acceleration is the slope of vz over this window [s] (a centred difference).
    tilt : (t, cos_tilt) or None
        When given, the thrust is multiplied by cos(roll) cos(pitch) at each time (the vertical part).
    """
    m = (t_pos >= t0) & (t_pos < t1)
    if m.sum() < 50:
        return None
    tp = t_pos[m]
    half = 0.5 * smooth_s
    a_up = -(np.interp(tp + half, t_pos, vz_ned) - np.interp(tp - half, t_pos, vz_ned)) / smooth_s
    best = None
    for d in np.arange(0.0, 0.305, 0.01) if delays_s is None else delays_s:
        u = np.interp(tp - half - d, t_cmd, thrust)  # the thrust held over the difference's window
        u = 0.5 * (u + np.interp(tp + half - d, t_cmd, thrust)) if smooth_s > 0 else u
        if tilt is not None:
            u = u * np.interp(tp, tilt[0], tilt[1])
        x = np.column_stack([u, np.ones_like(u)])
        coef, *_ = np.linalg.lstsq(x, a_up, rcond=None)
        r = float(np.sqrt(np.mean((x @ coef - a_up) ** 2)))
        if best is None or r < best[0]:
            best = (r, float(d), float(coef[0]), float(coef[1]))
    r, d, slope, intercept = best
    return ThrustFit(slope, intercept, -intercept / slope if slope != 0 else math.nan, d, r, int(m.sum()))


@dataclass(frozen=True)
class DragFit:
    """Horizontal acceleration against the attitude and the velocity: a = gain a_tilt - c v + b (beyond eq. 1).

    Attributes
    ----------
    drag_per_s : float
        c [1/s]: the linear air drag (docs/robust.md).
    gain : float
        Scale of the attitude-implied acceleration a_tilt (1: the attitude and the vertical
        acceleration explain the thrust exactly).
    bias_m_s2 : tuple of float
        (b_x, b_y) [m/s^2, NED].
    lag_s : float
        The acceleration's lag behind the attitude that fits best [s].
    residual_m_s2 : float
        RMS residual [m/s^2].
    residual_without_drag_m_s2 : float
        The same fit with c = 0 [m/s^2]: how much the drag term explains.
    speed_rms_m_s : float
        RMS horizontal speed over the window [m/s] (the excitation).
    samples : int
    """

    drag_per_s: float
    gain: float
    bias_m_s2: tuple[float, float]
    lag_s: float
    residual_m_s2: float
    residual_without_drag_m_s2: float
    speed_rms_m_s: float
    samples: int

    def as_dict(self) -> dict:
        """JSON-ready."""
        return {"drag_per_s": self.drag_per_s, "gain": self.gain, "bias_m_s2": list(self.bias_m_s2),
                "lag_s": self.lag_s, "residual_m_s2": self.residual_m_s2,
                "residual_without_drag_m_s2": self.residual_without_drag_m_s2,
                "speed_rms_m_s": self.speed_rms_m_s, "samples": self.samples}


def fit_translational_drag(attitude: dict, position: dict, t0: float, t1: float, smooth_s: float = 0.2,
                           gravity: float = 9.81, lags_s=None) -> DragFit | None:
    """Fit a linear air drag to a flight: LOCAL_POSITION_NED's acceleration against ATTITUDE and its velocity.

    Eq. (1)'s translational rows with a drag term, the thrust per mass taken from the vertical
    row: f/m = (g - z'') / (cos phi cos theta), and then (NED)::

        x'' = -(f/m) (cos psi sin theta cos phi + sin psi sin phi) - c x' + b_x
        y'' = -(f/m) (sin psi sin theta cos phi - cos psi sin phi) - c y' + b_y

    fitted by least squares in (gain, c, b_x, b_y) over both axes together, the attitude shifted by
    each candidate lag (the best kept).

    Parameters
    ----------
    attitude : dict
        ATTITUDE columns ``t``, ``roll``, ``pitch``, ``yaw`` [s, rad].
    position : dict
        LOCAL_POSITION_NED columns ``t``, ``vx``, ``vy``, ``vz`` [s, m/s, NED].
    t0, t1 : float
        The window [s] (in flight, moving).
    smooth_s : float
        Accelerations are centred differences of the velocity over this window [s].
    gravity : float
    lags_s : array or None
        Candidate lags of the acceleration behind the attitude [s] (default -0.05 to 0.15 s by 10 ms).

    Returns
    -------
    DragFit or None
        None when the window holds fewer than 100 samples.
    """
    tp = position["t"]
    m = (tp >= t0 + smooth_s) & (tp < t1 - smooth_s)
    if m.sum() < 100:
        return None
    t = tp[m]
    half = 0.5 * smooth_s

    def accel(v):
        return (np.interp(t + half, tp, v) - np.interp(t - half, tp, v)) / smooth_s

    def mean_over(v):  # the velocity averaged over the difference's window (its mid-point value)
        return 0.5 * (np.interp(t + half, tp, v) + np.interp(t - half, tp, v))

    ax, ay, az = accel(position["vx"]), accel(position["vy"]), accel(position["vz"])
    vx, vy = mean_over(position["vx"]), mean_over(position["vy"])
    ta = attitude["t"]
    yaw = np.unwrap(attitude["yaw"])
    best = None
    for lag in (np.arange(-0.05, 0.155, 0.01) if lags_s is None else lags_s):
        phi = np.interp(t - lag, ta, attitude["roll"])
        theta = np.interp(t - lag, ta, attitude["pitch"])
        psi = np.interp(t - lag, ta, yaw)
        f_m = (gravity - az) / (np.cos(phi) * np.cos(theta))
        tx = -f_m * (np.cos(psi) * np.sin(theta) * np.cos(phi) + np.sin(psi) * np.sin(phi))
        ty = -f_m * (np.sin(psi) * np.sin(theta) * np.cos(phi) - np.cos(psi) * np.sin(phi))
        n = len(t)
        zeros, ones = np.zeros(n), np.ones(n)
        a = np.concatenate([ax, ay])
        x = np.column_stack([np.concatenate([tx, ty]), -np.concatenate([vx, vy]),
                             np.concatenate([ones, zeros]), np.concatenate([zeros, ones])])
        coef, *_ = np.linalg.lstsq(x, a, rcond=None)
        r = float(np.sqrt(np.mean((x @ coef - a) ** 2)))
        x0 = x[:, [0, 2, 3]]
        coef0, *_ = np.linalg.lstsq(x0, a, rcond=None)
        r0 = float(np.sqrt(np.mean((x0 @ coef0 - a) ** 2)))
        if best is None or r < best[0]:
            best = (r, r0, float(lag), coef)
    r, r0, lag, coef = best
    speed = float(np.sqrt(np.mean(vx * vx + vy * vy)))
    return DragFit(float(coef[1]), float(coef[0]), (float(coef[2]), float(coef[3])), lag, r, r0, speed, int(m.sum()))


@dataclass(frozen=True)
class TelemetryAge:
    """How late telemetry arrives, from its receive stamps against the vehicle's own stamps.

    The clock offset between vehicle and ground is unknown, so the age is measured from the
    freshest sample: ``age = (t_recv - t_vehicle) - lower envelope``, the envelope a line (the two
    clocks may drift, :func:`clock_line`).  The absolute age adds the (unobservable here) age of
    the freshest sample.

    Attributes
    ----------
    median_s, p90_s, p99_s, max_s : float
        Quantiles of the age beyond the freshest sample [s].
    drift : float
        The envelope's slope: how fast the ground clock gains on the vehicle's (dimensionless).
    samples : int
    """

    median_s: float
    p90_s: float
    p99_s: float
    max_s: float
    drift: float
    samples: int

    def as_dict(self) -> dict:
        """JSON-ready."""
        return {"median_s": self.median_s, "p90_s": self.p90_s, "p99_s": self.p99_s, "max_s": self.max_s,
                "drift": self.drift, "samples": self.samples}


def clock_line(t_recv: np.ndarray, t_vehicle: np.ndarray, window_s: float = 2.0) -> tuple[float, float]:
    """The freshest-arrival line: t_recv - t_vehicle ~= intercept + slope (t_vehicle - t_vehicle[0]).

    A least-squares line through the smallest offset of each ``window_s`` window: it follows the
    clocks' drift, and a single unusually fresh sample moves it little (a few samples then have a
    slightly negative age).

    Returns
    -------
    (slope, intercept) : (float, float)
        Dimensionless, [s].
    """
    x = t_vehicle - t_vehicle[0]
    off = t_recv - t_vehicle
    edges = np.arange(0.0, x[-1] + window_s, window_s)
    idx = np.searchsorted(x, edges)
    xs, ys = [], []
    for a, b in zip(idx[:-1], idx[1:]):
        if b > a:
            k = a + int(np.argmin(off[a:b]))
            xs.append(x[k])
            ys.append(off[k])
    if len(xs) < 2:
        return 0.0, float(np.min(off))
    slope, intercept = np.polyfit(xs, ys, 1)
    return float(slope), float(intercept)


def vehicle_time_on_ground_clock(t_recv: np.ndarray, t_vehicle: np.ndarray) -> np.ndarray:
    """Each sample's vehicle stamp on the ground's clock, at its freshest arrival (:func:`clock_line`) [s].

    The measurements then sit at the time they were taken (plus the constant age of the freshest
    sample, which a fitted delay absorbs), not at their jittered arrival.
    """
    slope, intercept = clock_line(t_recv, t_vehicle)
    return t_vehicle + intercept + slope * (t_vehicle - t_vehicle[0])


def telemetry_age(t_recv: np.ndarray, t_vehicle: np.ndarray) -> TelemetryAge | None:
    """Age of telemetry beyond its freshest sample (see :class:`TelemetryAge`).

    Parameters
    ----------
    t_recv : array
        Receive times on the ground [s].
    t_vehicle : array
        The vehicle's stamps of the same messages (time_boot_ms / 1000) [s].
    """
    if len(t_recv) < 10:
        return None
    age = t_recv - vehicle_time_on_ground_clock(t_recv, t_vehicle)
    q = np.quantile(age, [0.5, 0.9, 0.99])
    slope, _ = clock_line(t_recv, t_vehicle)
    return TelemetryAge(float(q[0]), float(q[1]), float(q[2]), float(age.max()), slope, len(age))
