"""The measured velocity's offset from the measured position's rate (beyond the paper, docs/paper-notes.md B7).

An autopilot's navigation filter reports a position and a velocity that need not agree: ArduCopter's EKF3
(ArduPilot's own SITL, every recorded flight) reports a horizontal velocity about 15 mm/s off the rate of
its own reported position, for the whole flight.  Eq. (7) injects both errors, so at rest its prediction
settles where its velocity row agrees with the measured velocity and its position row then keeps an error
of offset / k on every axis (about 6 mm at the paper's k = e^-1 / tau): the law tracks the prediction, and
the vehicle sits that far from the reference.

The observer here (per axis, critically damped, bandwidth w)::

    p_hat' = (v_m - b) + 2 w (p_m - p_hat)
    b'     = -w^2 (p_m - p_hat)

estimates the offset b of the measured velocity v_m from the rate of the measured position p_m; the
predictor is given v_m - b.  Above w the velocity is the measured one (no position noise is
differentiated); below w it is the measured position's rate.  With consistent measurements b stays
at zero and eq. (7) is unchanged.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

from gcs.control.reduced_model import attitude_from_inputs, inputs_from_attitude

#: (position, velocity) indices of the reduced state (z, psi, dz, dpsi, x, y, dx, dy) the observer corrects.
AXES = ((0, 2), (4, 6), (5, 7))
#: The longest step integrated in one go [s]; longer gaps between measurements are split.
MAX_STEP_S = 0.02
#: A gap between measurements [s] after which the position estimate restarts at the measurement.
RESEED_GAP_S = 0.5
#: The largest offset the observer removes [m/s]: an estimator whose velocity and position part by more is
#: broken (a PX4 SITL whose GPS had stopped showed 5-7 m/s), and is not to be "corrected".
MAX_OFFSET_M_S = 0.5


def velocity_offset_step(p_hat: float, b: float, p_m: float, v_m: float, omega: float, dt: float) -> tuple:
    """One step ``dt`` [s] of the observer (leaf; the residual taken at the step's midpoint).

    Parameters
    ----------
    p_hat : float
        The observer's position at the start of the step [m].
    b : float
        The estimated velocity offset [m/s].
    p_m, v_m : float
        The measured position [m] and velocity [m/s] at the step's midpoint (same frame, NED).
    omega : float
        w [rad/s]; ``omega * dt`` must stay below 1.
    dt : float
        [s].

    Returns
    -------
    tuple
        (p_hat, b) at the end of the step.  A measurement moving at its own velocity leaves the
        residual, and so b, at zero.
    """
    r = p_m - (p_hat + 0.5 * dt * (v_m - b))
    b = b - omega * omega * r * dt
    p_hat = p_hat + (v_m - b + 2.0 * omega * r) * dt
    return p_hat, b


#: The velocity map's adaptation time [s] at the reference speed (``map`` on): slow next to the observer.
MAP_ADAPT_S = 5.0
#: The reference speed [m/s] of the map's gain (the scale of the paper's lemniscate, 0.3-0.6 m/s).
MAP_REFERENCE_SPEED_M_S = 0.5
#: Bounds of the map: |scale| and |rotation| [-, rad].
MAX_MAP_SCALE = 0.5
MAX_MAP_ROTATION_RAD = math.radians(10.0)


def map_gain(omega: float) -> float:
    """gamma of the velocity map's adaptation [1/m^2]: the residual of a velocity error at w is 1/(2 w) of it,
    so gamma = 2 w / (MAP_ADAPT_S v_ref^2) gives MAP_ADAPT_S at the reference speed."""
    return 2.0 * omega / (MAP_ADAPT_S * MAP_REFERENCE_SPEED_M_S ** 2)


def velocity_map_step(p_hat, b, scale: float, rotation: float, p_m, v_m, omega: float, gain: float,
                      dt: float) -> tuple:
    """One step ``dt`` [s] of the horizontal observer with the velocity map (leaf; beyond the paper, B7).

    The measured position's rate is modelled as ``(1 + scale) R(rotation) v_m - b``: a navigation filter
    whose position does not move with its own velocity's direction and size (ArduCopter's EKF3: 1.1 deg and
    1.5 %, docs/paper-notes.md B7) besides an offset.  The residual r = p_m - p_hat drives the offset as on one
    axis and the map by the gradient: scale' = gamma r . R v, rotation' = gamma (1 + scale) r . J R v.

    Parameters
    ----------
    p_hat, b : 2-sequences
        The observer's (x, y) position [m] and offset [m/s] at the start of the step.
    scale, rotation : float
        The map [-, rad].
    p_m, v_m : 2-sequences
        Measured (x, y) position [m] and velocity [m/s] at the step's midpoint (NED).
    omega, gain : float
        w [rad/s] and gamma [1/m^2] (:func:`map_gain`).
    dt : float
        [s].

    Returns
    -------
    tuple
        (p_hat, b, scale, rotation) at the end of the step, the map within its bounds.
    """
    rvx, rvy = mapped_velocity(v_m[0], v_m[1], 0.0, rotation)  # R v
    mvx, mvy = (1.0 + scale) * rvx, (1.0 + scale) * rvy
    rx = p_m[0] - (p_hat[0] + 0.5 * dt * (mvx - b[0]))
    ry = p_m[1] - (p_hat[1] + 0.5 * dt * (mvy - b[1]))
    bx, by = b[0] - omega * omega * rx * dt, b[1] - omega * omega * ry * dt
    scale = scale + gain * (rx * rvx + ry * rvy) * dt
    rotation = rotation + gain * (1.0 + scale) * (-rx * rvy + ry * rvx) * dt
    scale, rotation = _clamp(scale, MAX_MAP_SCALE), _clamp(rotation, MAX_MAP_ROTATION_RAD)
    p_hat = (p_hat[0] + (mvx - bx + 2.0 * omega * rx) * dt, p_hat[1] + (mvy - by + 2.0 * omega * ry) * dt)
    return p_hat, (bx, by), scale, rotation


def _clamp(value: float, limit: float) -> float:
    """``value`` kept within +-``limit`` (leaf)."""
    return limit if value > limit else (-limit if value < -limit else value)


def mapped_velocity(v_x: float, v_y: float, scale: float, rotation: float) -> tuple:
    """(1 + scale) R(rotation) (v_x, v_y) [m/s] (leaf)."""
    c, s = math.cos(rotation), math.sin(rotation)
    return (1.0 + scale) * (c * v_x - s * v_y), (1.0 + scale) * (s * v_x + c * v_y)


def trimmed_attitude(roll: float, pitch: float, roll_rate: float, pitch_rate: float, scale: float,
                     rotation: float) -> tuple:
    """The law's roll and pitch turned so that the measured position accelerates as the law asked (leaf; B7).

    With the velocity map the measured position's acceleration is (1 + scale) R(rotation) times the
    vehicle's, so the ground sends the inputs u2' = R(rotation) u2 / (1 + scale) of eq. (4) (R(rotation), not
    R(-rotation): G(psi) is a reflection, G R(-r) G = R(r)); the horizontal acceleration of eqs. (5)-(6) is
    linear in u2, so this is exact at a given thrust.  The rates are turned by the same matrix (small angles).

    Parameters
    ----------
    roll, pitch : float
        phi_d, theta_d of eq. (4) [rad].
    roll_rate, pitch_rate : float
        Their rates [rad/s].
    scale, rotation : float
        The map [-, rad].

    Returns
    -------
    tuple
        (roll, pitch, roll_rate, pitch_rate) to send [rad, rad/s].
    """
    k = 1.0 / (1.0 + scale) - 1.0  # the inverse scale, as a map's "scale"
    new_roll, new_pitch = attitude_from_inputs(*mapped_velocity(*inputs_from_attitude(roll, pitch), k, rotation))
    new_pitch_rate, new_roll_rate = mapped_velocity(pitch_rate, roll_rate, k, rotation)  # (theta', phi') ~ u2'
    return new_roll, new_pitch, new_roll_rate, new_pitch_rate


@dataclass
class VelocityOffsetObserver:
    """The observer of the module docstring on the z, x and y channels of the reduced state.

    Parameters
    ----------
    bandwidth_hz : float
        w / 2 pi [Hz]; > 0 and at most 2 Hz.

    The offsets are kept within +-:data:`MAX_OFFSET_M_S`.
    """

    bandwidth_hz: float
    #: Also estimate the horizontal velocity map (scale and rotation, :func:`velocity_map_step`).
    velocity_map: bool = False
    #: Estimated offsets (z, x, y) of the measured velocity from the measured position's rate [m/s].
    offset: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    #: The horizontal velocity map: the position moves as (1 + scale) R(rotation) v [-, rad].
    scale: float = 0.0
    rotation_rad: float = 0.0
    _position: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0], repr=False)
    _last: tuple[float, list[float]] | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        if not (0.0 < self.bandwidth_hz <= 2.0):
            raise ValueError(f"velocity offset bandwidth must be in (0, 2] Hz, got {self.bandwidth_hz}")

    def reset(self) -> None:
        """Forget everything (a new flight)."""
        self.offset = [0.0, 0.0, 0.0]
        self.scale = 0.0
        self.rotation_rad = 0.0
        self._last = None

    def correct(self, measured_time: float, measured_state: Sequence[float]) -> list[float]:
        """The measured state with its z, x, y velocities corrected by the estimated offsets.

        Advances the observer over the time since the previous measurement with that measurement held
        (the same measurement given twice does not advance it).

        Parameters
        ----------
        measured_time : float
            When the measurement was taken [s] (ground clock).
        measured_state : sequence of 8 floats
            (z, psi, dz, dpsi, x, y, dx, dy) as measured (NED).
        """
        s = list(measured_state)
        last = self._last
        if last is None or measured_time - last[0] > RESEED_GAP_S or measured_time < last[0]:
            self._position = [s[p] for p, _ in AXES]
        elif measured_time > last[0]:
            omega = 2.0 * math.pi * self.bandwidth_hz
            prev = last[1]
            span = measured_time - last[0]
            n = max(1, math.ceil(span / MAX_STEP_S))
            h = span / n
            if self.velocity_map:
                self._advance_map(prev, s, omega, n, h)
            for i, (p, v) in enumerate(AXES[:1] if self.velocity_map else AXES):
                p_hat, b = self._position[i], self.offset[i]
                for j in range(n):  # the measurement linear between the two samples
                    w = (j + 0.5) / n
                    p_m = prev[p] + w * (s[p] - prev[p])
                    v_m = prev[v] + w * (s[v] - prev[v])
                    p_hat, b = velocity_offset_step(p_hat, b, p_m, v_m, omega, h)
                    b = MAX_OFFSET_M_S if b > MAX_OFFSET_M_S else (-MAX_OFFSET_M_S if b < -MAX_OFFSET_M_S else b)
                self._position[i], self.offset[i] = p_hat, b
        self._last = (measured_time, list(s))  # as measured (s is corrected below)
        if self.velocity_map:
            s[6], s[7] = mapped_velocity(s[6], s[7], self.scale, self.rotation_rad)
        for i, (_, v) in enumerate(AXES):
            s[v] -= self.offset[i]
        return s

    def _advance_map(self, prev: Sequence[float], s: Sequence[float], omega: float, n: int, h: float) -> None:
        """The x, y observer with the velocity map over ``n`` steps of ``h`` [s], the measurement linear."""
        gain = map_gain(omega)
        p_hat = (self._position[1], self._position[2])
        b = (self.offset[1], self.offset[2])
        scale, rotation = self.scale, self.rotation_rad
        for j in range(n):
            w = (j + 0.5) / n
            p_m = (prev[4] + w * (s[4] - prev[4]), prev[5] + w * (s[5] - prev[5]))
            v_m = (prev[6] + w * (s[6] - prev[6]), prev[7] + w * (s[7] - prev[7]))
            p_hat, b, scale, rotation = velocity_map_step(p_hat, b, scale, rotation, p_m, v_m, omega, gain, h)
            b = (_clamp(b[0], MAX_OFFSET_M_S), _clamp(b[1], MAX_OFFSET_M_S))
        self._position[1], self._position[2] = p_hat
        self.offset[1], self.offset[2] = b
        self.scale, self.rotation_rad = scale, rotation
