"""Measurement model: a GPS, an IMU and a small navigation filter, as an autopilot reports its state.

Without it (``SIM_GPS1_ENABLE = 0``) the vehicle reports its true state, plus
the optional white noise of ``SIM_NOISE_POS`` / ``SIM_NOISE_VEL``.  With it,
LOCAL_POSITION_NED is what an autopilot's EKF makes of its sensors
(docs/measurement-model.md):

* an IMU at every physics step: the true NED acceleration (from the
  dynamics, eq. 1) plus the accelerometer bias ``SIM_ACC1_BIAS_X/Y/Z``
  (body frame, rotated by the true attitude) plus white noise ``SIM_ACC1_RND``;
* a GPS at ``SIM_GPS1_HZ``: the true position and velocity at its sampling
  instant plus white noise (``SIM_GPS1_RND``, ``SIM_GPS1_VERR``) and a random
  walk (``SIM_GPS1_DRIFT``), delivered ``SIM_GPS1_LAG_MS`` after it was taken;
* an estimator per axis (north, east, down), the structure of ArduPilot's
  EKF3: a three-state Kalman filter (position, velocity, accelerometer bias)
  at the *delayed horizon* (the time the autopilot believes the GPS sample was
  taken, ``GPS1_DELAY_MS`` ago), propagated by the buffered IMU samples and
  corrected by each GPS sample (noise assumed ``EK3_POSNE_M_NSE``,
  ``EK3_VELNE_M_NSE``, ``EK3_ALT_M_NSE``, ``EK3_VELD_M_NSE``, process noise
  ``EK3_ACC_P_NSE``, ``EK3_ABIAS_P_NSE``), and an *output predictor* at the
  current time, propagated by the IMU at every step, onto which each
  correction of the delayed state is carried forward (exactly, the model being
  linear) and blended in with the time constant ``EK3_TAU_OUTPUT``.

The reported attitude and Euler rates get white noise ``SIM_ATT_RND`` [deg]
and ``SIM_GYR1_RND`` [deg/s].

The same class runs in the emulated vehicle (:mod:`sitl_vehicle.server`, its
telemetry) and in the offline simulator (``gcs.sim.offline``).
"""

from __future__ import annotations

import math
import random
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, fields

import numpy as np


@dataclass(frozen=True)
class MeasurementParams:
    """Settings of :class:`MeasurementModel` (SI units; the parameter names are in :data:`PARAM_FIELDS`).

    Attributes
    ----------
    gps_hz : float
        GPS sample rate [Hz] (``SIM_GPS1_HZ``).
    gps_lag_s : float
        Age of a GPS sample when the autopilot gets it [s] (``SIM_GPS1_LAG_MS``).
    gps_noise_m : float
        Std of the white noise on each GPS position axis [m] (``SIM_GPS1_RND``).
    gps_drift_m_rt_s : float
        Random walk of the GPS position error [m/sqrt(s)] per axis (``SIM_GPS1_DRIFT``).
    gps_vel_noise_m_s : float
        Std of the white noise on each GPS velocity axis [m/s] (``SIM_GPS1_VERR``).
    gps_quant_m : float
        Resolution of the GPS's horizontal position [m] (``SIM_GPS1_QUANT``): north and east are
        rounded to multiples of it (a GPS reports latitude and longitude as integers of 1e-7 deg,
        1.1 cm; 0: not rounded).
    acc_noise_m_s2 : float
        Std of the accelerometer's white noise per axis, per IMU sample [m/s^2] (``SIM_ACC1_RND``).
    acc_bias_m_s2 : tuple of 3 floats
        Accelerometer bias, body frame [m/s^2] (``SIM_ACC1_BIAS_X/Y/Z``).
    gyro_noise_deg_s : float
        Std of the white noise on the reported Euler rates [deg/s] (``SIM_GYR1_RND``).
    att_noise_deg : float
        Std of the white noise on the reported roll, pitch, yaw [deg] (``SIM_ATT_RND``).
    est_delay_s : float
        The delay the estimator assumes for the GPS [s] (``GPS1_DELAY_MS``; ArduPilot's
        u-blox driver assumes 0.12 s for an M8 when it is 0; the default 0.13 s reproduces the lead of the
        recorded ArduCopter's LOCAL_POSITION_NED over its truth, docs/measurement-model.md).
    est_pos_noise_m, est_vel_noise_m_s : float
        Horizontal GPS position and velocity noise the estimator assumes [m, m/s]
        (``EK3_POSNE_M_NSE``, ``EK3_VELNE_M_NSE``).
    est_alt_noise_m, est_veld_noise_m_s : float
        Vertical ones (``EK3_ALT_M_NSE``, ``EK3_VELD_M_NSE``).
    est_acc_noise_m_s2 : float
        Accelerometer process noise the estimator assumes [m/s^2] (``EK3_ACC_P_NSE``).
    est_abias_noise : float
        Process noise of the accelerometer bias state [m/s^3] (``EK3_ABIAS_P_NSE``).
    output_tc_s : float
        Time constant with which the output predictor takes each correction [s] (``EK3_TAU_OUTPUT``).
    """

    gps_hz: float = 5.0
    gps_lag_s: float = 0.1
    gps_noise_m: float = 0.0
    gps_drift_m_rt_s: float = 0.0
    gps_vel_noise_m_s: float = 0.0
    gps_quant_m: float = 0.0111
    acc_noise_m_s2: float = 0.01
    acc_bias_m_s2: tuple[float, float, float] = (0.0, 0.0, 0.0)
    gyro_noise_deg_s: float = 0.05
    att_noise_deg: float = 0.007
    est_delay_s: float = 0.13
    est_pos_noise_m: float = 0.5
    est_vel_noise_m_s: float = 0.3
    est_alt_noise_m: float = 2.0
    est_veld_noise_m_s: float = 0.5
    est_acc_noise_m_s2: float = 0.35
    est_abias_noise: float = 0.02
    output_tc_s: float = 0.25

    def __post_init__(self) -> None:
        if not (0.5 <= self.gps_hz <= 100.0):
            raise ValueError(f"GPS rate must be in [0.5, 100] Hz, got {self.gps_hz}")
        for f in fields(self):
            value = getattr(self, f.name)
            values = value if isinstance(value, tuple) else (value,)
            if not all(math.isfinite(v) for v in values):
                raise ValueError(f"measurement parameter {f.name} must be finite, got {value}")
            if f.name != "acc_bias_m_s2" and value < 0:
                raise ValueError(f"measurement parameter {f.name} must be >= 0, got {value}")
        for name in ("est_pos_noise_m", "est_vel_noise_m_s", "est_alt_noise_m", "est_veld_noise_m_s",
                     "est_acc_noise_m_s2", "output_tc_s"):
            if getattr(self, name) <= 0:
                raise ValueError(f"measurement parameter {name} must be positive, got {getattr(self, name)}")
        if self.gps_lag_s > 1.0 or self.est_delay_s > 1.0:
            raise ValueError("GPS lag and assumed delay must be at most 1 s")


#: Parameter name -> (MeasurementParams field, scale from the parameter's unit to the field's).
PARAM_FIELDS: dict[str, tuple[str, float]] = {
    "SIM_GPS1_HZ": ("gps_hz", 1.0),
    "SIM_GPS1_LAG_MS": ("gps_lag_s", 1e-3),
    "SIM_GPS1_RND": ("gps_noise_m", 1.0),
    "SIM_GPS1_DRIFT": ("gps_drift_m_rt_s", 1.0),
    "SIM_GPS1_VERR": ("gps_vel_noise_m_s", 1.0),
    "SIM_GPS1_QUANT": ("gps_quant_m", 1.0),
    "SIM_ACC1_RND": ("acc_noise_m_s2", 1.0),
    "SIM_GYR1_RND": ("gyro_noise_deg_s", 1.0),
    "SIM_ATT_RND": ("att_noise_deg", 1.0),
    "GPS1_DELAY_MS": ("est_delay_s", 1e-3),
    "EK3_POSNE_M_NSE": ("est_pos_noise_m", 1.0),
    "EK3_VELNE_M_NSE": ("est_vel_noise_m_s", 1.0),
    "EK3_ALT_M_NSE": ("est_alt_noise_m", 1.0),
    "EK3_VELD_M_NSE": ("est_veld_noise_m_s", 1.0),
    "EK3_ACC_P_NSE": ("est_acc_noise_m_s2", 1.0),
    "EK3_ABIAS_P_NSE": ("est_abias_noise", 1.0),
    "EK3_TAU_OUTPUT": ("output_tc_s", 1e-2),
}
#: The accelerometer bias parameters (body x, y, z) [m/s^2].
BIAS_PARAMS = ("SIM_ACC1_BIAS_X", "SIM_ACC1_BIAS_Y", "SIM_ACC1_BIAS_Z")
#: 1: LOCAL_POSITION_NED and the attitude come from this model; 0: the true state.
ENABLE_PARAM = "SIM_GPS1_ENABLE"


def params_from_values(get) -> MeasurementParams:  # noqa: ANN001 - callable name -> float
    """The :class:`MeasurementParams` of a parameter table's values (``get(name)`` returns a float)."""
    kwargs = {f: float(get(name)) * scale for name, (f, scale) in PARAM_FIELDS.items()}
    return MeasurementParams(acc_bias_m_s2=tuple(float(get(n)) for n in BIAS_PARAMS), **kwargs)


def params_to_values(params: MeasurementParams) -> dict[str, float]:
    """The parameter values of a :class:`MeasurementParams` (the inverse of :func:`params_from_values`)."""
    out = {name: getattr(params, f) / scale for name, (f, scale) in PARAM_FIELDS.items()}
    out.update(zip(BIAS_PARAMS, params.acc_bias_m_s2, strict=True))
    return out


def body_to_ned(phi: float, theta: float, psi: float, v: Sequence[float]) -> tuple[float, float, float]:
    """Rotate a body-frame vector into NED, R(phi, theta, psi) v (ZYX Euler angles) [same unit as v]."""
    cf, sf = math.cos(phi), math.sin(phi)
    ct, st = math.cos(theta), math.sin(theta)
    cp, sp = math.cos(psi), math.sin(psi)
    x, y, z = v
    return (
        ct * cp * x + (sf * st * cp - cf * sp) * y + (cf * st * cp + sf * sp) * z,
        ct * sp * x + (sf * st * sp + cf * cp) * y + (cf * st * sp - sf * cp) * z,
        -st * x + sf * ct * y + cf * ct * z,
    )


class _AxisFilter:
    """One axis of the delayed-horizon Kalman filter: state (position, velocity, accelerometer bias).

    The covariance is propagated in one go from one GPS sample to the next
    (the IMU rate does not change it: the process noise is white), the state
    at every IMU sample.
    """

    def __init__(self, p: float, v: float, pos_noise: float, vel_noise: float, acc_noise: float,
                 bias_noise: float) -> None:
        self.x = np.array([p, v, 0.0])
        self.P = np.diag([pos_noise**2, vel_noise**2, 0.1**2])
        self.R = np.diag([pos_noise**2, vel_noise**2])
        self.qa = acc_noise**2
        self.qb = bias_noise**2

    def predict_cov(self, T: float) -> None:
        """P <- F P F' + Q over T [s] of white acceleration and bias-rate noise."""
        F = np.array([[1.0, T, -0.5 * T * T], [0.0, 1.0, -T], [0.0, 0.0, 1.0]])
        Q = self.qa * np.array([[T**3 / 3.0, T**2 / 2.0, 0.0], [T**2 / 2.0, T, 0.0], [0.0, 0.0, 0.0]])
        Q[2, 2] = self.qb * T
        self.P = F @ self.P @ F.T + Q

    def update(self, p_meas: float, v_meas: float) -> np.ndarray:
        """Kalman update with a GPS position and velocity; returns the change of the state."""
        H = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
        S = H @ self.P @ H.T + self.R
        K = self.P @ H.T @ np.linalg.inv(S)
        innovation = np.array([p_meas - self.x[0], v_meas - self.x[1]])
        dx = K @ innovation
        self.x = self.x + dx
        self.P = (np.eye(3) - K @ H) @ self.P
        return dx


class MeasurementModel:
    """GPS + IMU + estimator of one vehicle (see the module's docstring).

    Parameters
    ----------
    params : MeasurementParams
    dt : float
        Physics (IMU) step [s].
    state : sequence of 12 floats
        The true state at start (see :mod:`sitl_vehicle.dynamics`); the
        estimator starts on it, at rest.
    seed : int
        Seed of the sensor noise (its own ``random.Random``).
    t : float
        Vehicle time at start [s].
    """

    def __init__(self, params: MeasurementParams, dt: float, state: Sequence[float], seed: int = 0,
                 t: float = 0.0) -> None:
        self.params = params
        self.dt = dt
        self.rng = random.Random(seed)
        self.t = t
        pr = params
        self.filters = [
            _AxisFilter(state[i], state[3 + i], pr.est_pos_noise_m if i < 2 else pr.est_alt_noise_m,
                        pr.est_vel_noise_m_s if i < 2 else pr.est_veld_noise_m_s, pr.est_acc_noise_m_s2,
                        pr.est_abias_noise)
            for i in range(3)
        ]
        self.out_p = [float(state[i]) for i in range(3)]
        self.out_v = [float(state[3 + i]) for i in range(3)]
        self.pend_p = [0.0, 0.0, 0.0]
        self.pend_v = [0.0, 0.0, 0.0]
        self.delay_steps = max(0, int(round(pr.est_delay_s / dt)))
        self.imu: deque[tuple[float, float, float]] = deque()
        self.gps_period = 1.0 / pr.gps_hz
        self.next_gps = t + self.gps_period
        self.last_update = t
        self.in_flight: deque[tuple[float, tuple[float, ...]]] = deque()  # (arrival, p and v measured)
        self.walk = [0.0, 0.0, 0.0]
        self.gps_samples = 0

    # -- sensors ---------------------------------------------------------
    def _imu(self, prev: Sequence[float], state: Sequence[float]) -> tuple[float, float, float]:
        """The accelerometer as the estimator reads it, in NED [m/s^2]: true acceleration + bias + noise."""
        pr, g = self.params, self.rng.gauss
        bias = body_to_ned(state[6], state[7], state[8], pr.acc_bias_m_s2)
        s = pr.acc_noise_m_s2
        inv = 1.0 / self.dt
        return tuple((state[3 + i] - prev[3 + i]) * inv + bias[i] + (g(0.0, s) if s > 0 else 0.0)
                     for i in range(3))

    def _sample_gps(self, t: float, state: Sequence[float]) -> None:
        pr, g = self.params, self.rng.gauss
        if pr.gps_drift_m_rt_s > 0:
            step = pr.gps_drift_m_rt_s * math.sqrt(self.gps_period)
            self.walk = [w + g(0.0, step) for w in self.walk]
        sp, sv = pr.gps_noise_m, pr.gps_vel_noise_m_s
        meas = tuple(state[i] + self.walk[i] + (g(0.0, sp) if sp > 0 else 0.0) for i in range(3)) + tuple(
            state[3 + i] + (g(0.0, sv) if sv > 0 else 0.0) for i in range(3))
        q = pr.gps_quant_m
        if q > 0:
            meas = (round(meas[0] / q) * q, round(meas[1] / q) * q) + meas[2:]
        self.in_flight.append((t + pr.gps_lag_s, meas))

    # -- the estimator ---------------------------------------------------
    def _fuse(self, t: float, meas: tuple[float, ...]) -> None:
        T = max(t - self.last_update, 1e-6)
        self.last_update = t
        D = self.delay_steps * self.dt
        for i, f in enumerate(self.filters):
            f.predict_cov(T)
            dp, dv, db = f.update(meas[i], meas[3 + i])
            # carry the correction of the delayed state forward over D (eq. of a double integrator)
            self.pend_p[i] += dp + dv * D - 0.5 * db * D * D
            self.pend_v[i] += dv - db * D

    def step(self, t_end: float, prev: Sequence[float], state: Sequence[float]) -> None:
        """Advance the sensors and the estimator over one physics step that ended at ``t_end`` [s].

        Parameters
        ----------
        t_end : float
            Vehicle time at the end of the step [s].
        prev, state : sequence of 12 floats
            The true state before and after the step.
        """
        dt = self.dt
        a = self._imu(prev, state)
        # output predictor at the current time
        blend = min(1.0, dt / self.params.output_tc_s)
        for i in range(3):
            b = self.filters[i].x[2]
            acc = a[i] - b
            self.out_p[i] += self.out_v[i] * dt + 0.5 * acc * dt * dt
            self.out_v[i] += acc * dt
            self.pend_p[i] += self.pend_v[i] * dt
            cp, cv = blend * self.pend_p[i], blend * self.pend_v[i]
            self.out_p[i] += cp
            self.out_v[i] += cv
            self.pend_p[i] -= cp
            self.pend_v[i] -= cv
        # the delayed horizon: the IMU sample of delay_steps ago
        self.imu.append(a)
        if len(self.imu) > self.delay_steps:
            ad = self.imu.popleft()
            for i, f in enumerate(self.filters):
                x = f.x
                acc = ad[i] - x[2]
                x[0] += x[1] * dt + 0.5 * acc * dt * dt
                x[1] += acc * dt
        # the GPS: sample, deliver, fuse
        if t_end + 1e-9 >= self.next_gps:
            self._sample_gps(t_end, state)
            self.next_gps += self.gps_period
            self.gps_samples += 1
        while self.in_flight and self.in_flight[0][0] <= t_end + 1e-9:
            _, meas = self.in_flight.popleft()
            self._fuse(t_end, meas)
        self.t = t_end

    # -- what the vehicle reports ---------------------------------------
    def position(self) -> tuple[float, float, float, float, float, float]:
        """LOCAL_POSITION_NED now: the output predictor's x, y, z, vx, vy, vz [m, m/s, NED]."""
        p, v = self.out_p, self.out_v
        return (p[0], p[1], p[2], v[0], v[1], v[2])

    def attitude(self, state: Sequence[float]) -> tuple[float, float, float, float, float, float]:
        """Roll, pitch, yaw [rad] and their Euler rates [rad/s] as reported: the truth plus white noise."""
        pr, g = self.params, self.rng.gauss
        sa, sr = math.radians(pr.att_noise_deg), math.radians(pr.gyro_noise_deg_s)
        angles = tuple(state[6 + i] + (g(0.0, sa) if sa > 0 else 0.0) for i in range(3))
        rates = tuple(state[9 + i] + (g(0.0, sr) if sr > 0 else 0.0) for i in range(3))
        return angles + rates
