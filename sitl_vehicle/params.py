"""Vehicle and onboard-loop parameters (frozen dataclasses).

The paper gives neither the vehicle's mass and inertia nor the inner-loop
gains (docs/paper-notes.md C2 and C3); these are plausible
defaults for a 1 kg quadrotor, all of them user-settable.
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace
from typing import Any

GRAVITY_M_S2 = 9.81
#: How eq. (3) gets its references (``OnboardGains.reference``, docs/noise.md): a command filter of the
#: received target with its rate feed-forward as the filter's rate input, the same filter on the angles
#: alone, or the paper's differencing of the received rates (docs/paper-notes.md C3).
REFERENCE_MODES = ("filter", "filter-angle", "difference")
#: Default natural frequency of the onboard command filter [rad/s] (chosen by measurement, docs/noise.md).
DEFAULT_REFERENCE_OMEGA_RAD_S = 50.0


@dataclass(frozen=True)
class VehicleParams:
    """Physical parameters of the quadrotor of eq. (1).

    Attributes
    ----------
    mass_kg : float
        Mass m [kg].
    ixx, iyy, izz : float
        Principal moments of inertia I = diag(Ixx, Iyy, Izz) [kg m^2].
    gravity_m_s2 : float
        Gravitational acceleration g [m/s^2] (NED: +z is down).
    max_thrust_n : float
        Largest total rotor thrust f [N]; thrust is clamped to [0, max].
        Normalised thrust on the wire is f / max_thrust_n.
    max_torque_nm : tuple of float
        Largest |torque| about body x, y, z [N m].
    drag_per_s : float
        Linear translational drag c [1/s]: an air force -m c v on the velocity v (NED, all three
        axes).  Beyond the paper's eq. (1), which has none (docs/paper-notes.md B6): both real
        autopilot simulators have it (ArduPilot's momentum drag, PX4 SIH's SIH_KDV / SIH_MASS).
        0 (default) is eq. (1).
    """

    mass_kg: float = 1.0
    ixx: float = 0.0082
    iyy: float = 0.0082
    izz: float = 0.0164
    gravity_m_s2: float = GRAVITY_M_S2
    max_thrust_n: float = 2.0 * 1.0 * GRAVITY_M_S2
    max_torque_nm: tuple[float, float, float] = (2.0, 2.0, 0.5)
    drag_per_s: float = 0.0

    def __post_init__(self) -> None:
        for name in ("mass_kg", "ixx", "iyy", "izz", "gravity_m_s2", "max_thrust_n"):
            value = getattr(self, name)
            if not (value > 0 and value < float("inf")):
                raise ValueError(f"vehicle parameter {name} must be positive and finite, got {value}")
        if len(self.max_torque_nm) != 3 or not all(t > 0 for t in self.max_torque_nm):
            raise ValueError(f"max_torque_nm must be three positive numbers, got {self.max_torque_nm}")
        if not (0.0 <= self.drag_per_s < 100.0):
            raise ValueError(f"drag_per_s must be in [0, 100) 1/s, got {self.drag_per_s}")

    @property
    def hover_thrust(self) -> float:
        """Normalised thrust that holds a level hover, m g / f_max."""
        return self.mass_kg * self.gravity_m_s2 / self.max_thrust_n

    def with_mass_error(self, fraction: float) -> VehicleParams:
        """Return a copy whose true mass is ``mass_kg * (1 + fraction)``."""
        return replace(self, mass_kg=self.mass_kg * (1.0 + fraction))


@dataclass(frozen=True)
class OnboardGains:
    """Gains of the onboard attitude loop, eq. (3), plus the yaw heading loop.

    The defaults put each channel's error dynamics
    ``e'' + kd e' + kp e = 0`` at a critically damped double root at
    -sqrt(kp) rad/s (docs/paper-notes.md C3: fast and well damped).

    Attributes
    ----------
    kp_roll, kd_roll, kp_pitch, kd_pitch : float
        k_p and k_d of eq. (3) for phi and theta [1/s^2, 1/s].
    kp_yaw, kd_yaw : float
        Gains of the yaw heading loop used when yaw travels as a heading
        target (docs/paper-notes.md C7) [1/s^2, 1/s].
    derivative_gap_s : float
        Setpoints further apart than this are not differentiated (the
        feed-forward derivatives reset to zero) [s].
    reference : str
        How eq. (3) gets theta_d, theta_d', theta_d'' (one of ``REFERENCE_MODES``):
        ``filter`` (default), ``filter-angle`` or ``difference`` (the paper's
        reading); see :mod:`sitl_vehicle.onboard` and docs/noise.md.
    reference_omega_rad_s : float
        Natural frequency w of the critically damped command filter [rad/s].
    """

    kp_roll: float = 900.0
    kd_roll: float = 60.0
    kp_pitch: float = 900.0
    kd_pitch: float = 60.0
    kp_yaw: float = 400.0
    kd_yaw: float = 40.0
    derivative_gap_s: float = 0.1
    reference: str = "filter"
    reference_omega_rad_s: float = DEFAULT_REFERENCE_OMEGA_RAD_S

    def __post_init__(self) -> None:
        if self.reference not in REFERENCE_MODES:
            raise ValueError(f"onboard reference must be one of {', '.join(REFERENCE_MODES)}, got {self.reference!r}")
        for f in fields(self):
            if f.name == "reference":
                continue
            value = getattr(self, f.name)
            if not (value > 0 and value < float("inf")):
                raise ValueError(f"onboard gain {f.name} must be positive and finite, got {value}")


def dataclass_from_mapping(cls: Any, mapping: dict[str, Any]) -> Any:
    """Build a frozen dataclass from a mapping, refusing unknown keys."""
    known = {f.name for f in fields(cls)}
    unknown = set(mapping) - known
    if unknown:
        raise ValueError(f"unknown {cls.__name__} keys: {sorted(unknown)} (known: {sorted(known)})")
    values = dict(mapping)
    if "max_torque_nm" in values:
        values["max_torque_nm"] = tuple(float(v) for v in values["max_torque_nm"])
    return cls(**values)
