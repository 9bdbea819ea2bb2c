"""Autopilot profiles: what the ground station sends to each kind of autopilot.

The control law produces the eq. (4) angles, Euler-rate feed-forward and the
thrust acceleration nu_z.  A profile knows the autopilot's mode numbers and
how MAV_CMD_DO_SET_MODE names them, the setup it needs before attitude
targets mean what eq. (2) means, how the feed-forward travels (type_mask and
rate fields) and how nu_z becomes the normalised ``thrust`` field of
SET_ATTITUDE_TARGET, and the setpoint timeout the ground must respect.

=================  ===========================================  ==========================================
                   ArduPilot Copter (:class:`ArduPilotProfile`)  PX4 (:class:`Px4Profile`)
=================  ===========================================  ==========================================
HEARTBEAT          autopilot 3                                  autopilot 12
attitude mode      GUIDED_NOGPS (20); DO_SET_MODE p2 = 20       OFFBOARD (main 6, custom_mode 393216);
                                                                DO_SET_MODE p2 = 6, p3 = 0
set-up             GUID_OPTIONS |= 8 (thrust is thrust)         stream setpoints >= 1 s before OFFBOARD
hover thrust       MOT_THST_HOVER                               MPC_THR_HOVER
thrust             hover (g - nu_z)/g: the angle boost divides  hover (g - nu_z)/(g cos th_d cos ph_d):
                   by the tilt (eq. 2)                          no tilt compensation on board
type_mask / rates  0: body rates (p, q, r) = H (phi', th', psi')  3: roll/pitch rates ignored, body_yaw_rate
                   feed-forward                                 = psi_d' (PX4's yaw_sp_move_rate)
timeout            GUID_TIMEOUT (3 s): level, hold altitude     COM_OF_LOSS_T (1 s): COM_OBL_RC_ACT
                                                                failsafe (Hold), leaves OFFBOARD
land mode          LAND (9)                                     AUTO_LAND (main 4, sub 6)
=================  ===========================================  ==========================================
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from gcs.control.attitude import euler_rates_to_body_rates
from gcs.control.reduced_model import GRAVITY_M_S2
from gcs.protocol.modes import (
    MAV_AUTOPILOT_ARDUPILOTMEGA,
    MAV_AUTOPILOT_PX4,
    MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
    px4_custom_mode,
)

#: ATTITUDE_TARGET_TYPEMASK: roll and pitch body rates ignored.
TYPEMASK_ROLL_PITCH_RATES_IGNORED = 1 | 2
#: Cosine of the largest tilt the PX4 thrust division accepts (the ground's tilt guard stays far below).
MIN_TILT_COSINE = 0.2


@dataclass(frozen=True)
class AutopilotProfile:
    """What every profile provides (the ArduPilot values are the defaults).

    Attributes
    ----------
    name : str
        ``--autopilot`` name.
    autopilot_id : int
        HEARTBEAT autopilot of this family.
    attitude_mode, attitude_mode_number : str, int
        The mode that takes SET_ATTITUDE_TARGET and its HEARTBEAT custom_mode.
    land_mode_number : int
        custom_mode of the land mode (handed over to when the mission ends airborne).
    modes : tuple of (name, custom_mode)
    thrust_option_param, thrust_option_bit : str or None, int
        Parameter bit that makes ``thrust`` mean thrust (None: nothing to set).
    hover_param : str
        Parameter holding the hover thrust.
    setpoint_timeout_param, default_setpoint_timeout_s : str, float
        Setpoint timeout of the autopilot and its default [s].
    tilt_compensated : bool
        True if the autopilot divides normalised thrust by the tilt itself.
    stream_before_mode : bool
        True if the attitude mode can only be entered while setpoints stream (PX4 offboard).
    stream_before_mode_s : float
        How long to stream before asking for the mode [s] (PX4 wants more than 1 s).
    """

    name: str = "ardupilot"
    autopilot_id: int = MAV_AUTOPILOT_ARDUPILOTMEGA
    attitude_mode: str = "GUIDED_NOGPS"
    attitude_mode_number: int = 20
    land_mode_number: int = 9
    modes: tuple[tuple[str, int], ...] = (
        ("STABILIZE", 0),
        ("ALT_HOLD", 2),
        ("GUIDED", 4),
        ("LOITER", 5),
        ("RTL", 6),
        ("LAND", 9),
        ("GUIDED_NOGPS", 20),
    )
    thrust_option_param: str | None = "GUID_OPTIONS"
    thrust_option_bit: int = 8
    hover_param: str = "MOT_THST_HOVER"
    setpoint_timeout_param: str = "GUID_TIMEOUT"
    default_setpoint_timeout_s: float = 3.0
    tilt_compensated: bool = True
    stream_before_mode: bool = False
    stream_before_mode_s: float = 0.0

    def mode_number(self, name: str) -> int:
        """Custom-mode number of a mode name."""
        for mode, number in self.modes:
            if mode == name.upper():
                return number
        raise ValueError(f"{self.name} has no mode {name!r}; known: {', '.join(m for m, _ in self.modes)}")

    def mode_name(self, number: int) -> str:
        """Mode name of a custom-mode number (or 'MODE<n>')."""
        for mode, n in self.modes:
            if n == number:
                return mode
        return f"MODE{number}"

    def in_attitude_mode(self, custom_mode: int) -> bool:
        """True when a HEARTBEAT's custom_mode is the attitude-target mode."""
        return custom_mode in (self.attitude_mode_number, 4)

    def set_mode_params(self, custom_mode: int) -> tuple[float, ...]:
        """MAV_CMD_DO_SET_MODE params for a custom mode (ArduPilot: param2 = the mode number)."""
        return (float(MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(custom_mode))

    def setpoint_fields(
        self, roll: float, pitch: float, euler_rates: tuple[float, float, float]
    ) -> tuple[int, tuple[float, float, float]]:
        """(type_mask, body-rate fields) of SET_ATTITUDE_TARGET for the Euler-rate feed-forward.

        ArduPilot: all three body rates, omega = H(phi, theta) rho', as
        feed-forward to the attitude target (type_mask 0).
        """
        return 0, euler_rates_to_body_rates(roll, pitch, euler_rates)

    def normalised_thrust(
        self, thrust_accel: float, roll: float, pitch: float, hover_thrust: float, gravity: float = GRAVITY_M_S2
    ) -> float:
        """``thrust`` field for nu_z: level thrust hover (g - nu_z)/g, clamped to [0, 1]."""
        value = hover_thrust * (gravity - thrust_accel) / gravity
        return min(max(value, 0.0), 1.0)


@dataclass(frozen=True)
class ArduPilotProfile(AutopilotProfile):
    """ArduPilot Copter (GUIDED_NOGPS, GUID_OPTIONS bit 3 "thrust as thrust").

    With GUID_OPTIONS & 8 the ``thrust`` field is normalised collective
    thrust and ArduCopter applies its angle boost (divides by cos tilt):
    exactly eq. (2)'s tilt compensation, so the ground sends the *level*
    thrust hover * (g - nu_z) / g.  Without the bit, thrust would mean a
    climb rate (docs/wire.md): the ground sets the bit or refuses.
    """


@dataclass(frozen=True)
class Px4Profile(AutopilotProfile):
    """PX4 multicopter in OFFBOARD attitude control.

    PX4 takes ``thrust`` as normalised collective thrust along body z with no
    tilt compensation, so the ground divides the level thrust by
    cos(theta_d) cos(phi_d) itself (eq. 2 done on the ground).  With an
    attitude target PX4 ignores the roll and pitch body rates and takes the
    body yaw rate as the yaw-rate feed-forward.  OFFBOARD is refused unless
    setpoints already stream (> 2 Hz for more than 1 s), and when they stop
    for COM_OF_LOSS_T the vehicle leaves OFFBOARD for its COM_OBL_RC_ACT
    failsafe.
    """

    name: str = "px4"
    autopilot_id: int = MAV_AUTOPILOT_PX4
    attitude_mode: str = "OFFBOARD"
    attitude_mode_number: int = px4_custom_mode(6)
    land_mode_number: int = px4_custom_mode(4, 6)
    modes: tuple[tuple[str, int], ...] = (
        ("MANUAL", px4_custom_mode(1)),
        ("ALTCTL", px4_custom_mode(2)),
        ("POSCTL", px4_custom_mode(3)),
        ("LOITER", px4_custom_mode(4, 3)),
        ("RTL", px4_custom_mode(4, 5)),
        ("LAND", px4_custom_mode(4, 6)),
        ("OFFBOARD", px4_custom_mode(6)),
        ("STABILIZED", px4_custom_mode(7)),
    )
    thrust_option_param: str | None = None
    hover_param: str = "MPC_THR_HOVER"
    setpoint_timeout_param: str = "COM_OF_LOSS_T"
    default_setpoint_timeout_s: float = 1.0
    tilt_compensated: bool = False
    stream_before_mode: bool = True
    stream_before_mode_s: float = 1.5

    def in_attitude_mode(self, custom_mode: int) -> bool:
        """True in OFFBOARD (main mode 6, whatever the sub mode bits)."""
        return (custom_mode >> 16) & 0xFF == 6

    def set_mode_params(self, custom_mode: int) -> tuple[float, ...]:
        """PX4 commander reads DO_SET_MODE as param1 base mode, param2 main mode, param3 sub mode."""
        main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
        return (float(MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(main), float(sub))

    def setpoint_fields(
        self, roll: float, pitch: float, euler_rates: tuple[float, float, float]
    ) -> tuple[int, tuple[float, float, float]]:
        """type_mask 3 (roll/pitch rates ignored, PX4 ignores them anyway) and psi_d' as the yaw rate."""
        return TYPEMASK_ROLL_PITCH_RATES_IGNORED, (0.0, 0.0, float(euler_rates[2]))

    def normalised_thrust(
        self, thrust_accel: float, roll: float, pitch: float, hover_thrust: float, gravity: float = GRAVITY_M_S2
    ) -> float:
        """``thrust`` = hover (g - nu_z) / (g cos theta_d cos phi_d), clamped to [0, 1]."""
        tilt = max(math.cos(roll) * math.cos(pitch), MIN_TILT_COSINE)
        value = hover_thrust * (gravity - thrust_accel) / (gravity * tilt)
        return min(max(value, 0.0), 1.0)


PROFILES: dict[str, AutopilotProfile] = {"ardupilot": ArduPilotProfile(), "px4": Px4Profile()}
_BY_HEARTBEAT = {p.autopilot_id: p for p in PROFILES.values()}


def profile_for(name: str, heartbeat_autopilot: int | None = None) -> AutopilotProfile:
    """Pick a profile by name, or by the HEARTBEAT's autopilot field for ``auto`` (3 ArduPilot, 12 PX4)."""
    if name == "auto":
        profile = _BY_HEARTBEAT.get(heartbeat_autopilot)  # type: ignore[arg-type]
        if profile is not None:
            return profile
        raise ValueError(
            f"cannot auto-detect the autopilot from HEARTBEAT autopilot={heartbeat_autopilot}; "
            "supported: ardupilot (3), px4 (12); pass --autopilot"
        )
    if name not in PROFILES:
        raise ValueError(f"unknown autopilot {name!r}; supported: {', '.join(PROFILES)}")
    return PROFILES[name]
