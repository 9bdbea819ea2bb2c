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
                                                                failsafe (default: Return; set to Land),
                                                                back to OFFBOARD when setpoints return
land mode          LAND (9)                                     AUTO_LAND (main 4, sub 6)
=================  ===========================================  ==========================================
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from gcs.control.attitude import euler_rates_to_body_rates, quaternion_from_euler
from gcs.control.reduced_model import GRAVITY_M_S2
from gcs.protocol.feed_forward import arducopter_rates_to_send
from gcs.protocol.modes import (
    MAV_AUTOPILOT_ARDUPILOTMEGA,
    MAV_AUTOPILOT_PX4,
    MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
    PX4_MAIN_OFFBOARD,
    px4_custom_mode,
)

#: ATTITUDE_TARGET_TYPEMASK: roll and pitch body rates ignored.
TYPEMASK_ROLL_PITCH_RATES_IGNORED = 1 | 2
#: Cosine of the largest tilt the PX4 thrust division accepts (the ground's tilt guard stays far below).
MIN_TILT_COSINE = 0.2
#: ``custom_mode`` bits that name a mode: all of them (ArduPilot), or PX4's main-mode byte (bits 16-23).
ALL_MODE_BITS = 0xFFFFFFFF
PX4_MAIN_MODE_BITS = 0xFF << 16
#: MAV_CMD_DO_SET_MODE fields after param1 (base mode), as (shift, mask) of ``custom_mode``: ArduPilot puts the
#: whole number in param2; PX4's commander reads param2 as the main mode and param3 as the sub mode.
SET_MODE_WHOLE = ((0, ALL_MODE_BITS),)
SET_MODE_PX4_MAIN_SUB = ((16, 0xFF), (24, 0xFF))


def body_rate_feed_forward(q: tuple[float, float, float, float], roll: float, pitch: float,
                           euler_rates: tuple[float, float, float]) -> tuple[float, ...]:
    """All three body rates omega = H(phi, theta) rho' [rad/s] from the Euler rates rho' [rad/s]."""
    return euler_rates_to_body_rates(roll, pitch, euler_rates)


def arducopter_rate_feed_forward(q: tuple[float, float, float, float], roll: float, pitch: float,
                                 euler_rates: tuple[float, float, float]) -> tuple[float, ...]:
    """The fields that make ArduCopter fly omega = H rho': q* omega q (gcs.protocol.feed_forward) [rad/s]."""
    return arducopter_rates_to_send(q, euler_rates_to_body_rates(roll, pitch, euler_rates))


def yaw_rate_feed_forward(q: tuple[float, float, float, float], roll: float, pitch: float,
                          euler_rates: tuple[float, float, float]) -> tuple[float, ...]:
    """Zero roll and pitch rates and psi_d' as the body yaw rate [rad/s] (PX4's yaw_sp_move_rate)."""
    return 0.0, 0.0, float(euler_rates[2])


#: Rate feed-forward rules by name: how the Euler-rate feed-forward fills the body-rate fields; each takes the
#: commanded attitude as its quaternion q (w, x, y, z) and its roll and pitch [rad], and the Euler rates [rad/s].
RATE_FEED_FORWARD = {"body_rates": body_rate_feed_forward, "arducopter_body_rates": arducopter_rate_feed_forward,
                     "yaw_rate": yaw_rate_feed_forward}


@dataclass(frozen=True)
class ParamRequirement:
    """A parameter the vehicle must hold before take-off, and how the ground station may set it.

    Exactly one of ``bits`` and ``value`` is given: the bits that must be set (the others are kept)
    or the value the parameter must hold.

    Attributes
    ----------
    name : str
        Parameter name (at most 16 characters).
    purpose : str
        What holding it means, for the progress line (``"thrust as thrust"``).
    otherwise : str
        What flying without it would mean, for the refusal.
    switch : str
        Key of the permission to set it (:func:`gcs.flight.mission.param_permissions` maps the
        flight's settings to them; ``"thrust_option"`` is ``FlightConfig.set_thrust_option``).
    forbidding_flag : str
        Command-line flag that withholds that permission (named in the refusal).
    bits : int or None
        Bits that must be set.
    value : float or None
        Value the parameter must hold (in the parameter's own unit), and the one set when it does not.
    accepted : tuple of float
        Other values that meet the requirement as well (kept when found).
    """

    name: str
    purpose: str
    otherwise: str
    switch: str
    forbidding_flag: str
    bits: int | None = None
    value: float | None = None
    accepted: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        if (self.bits is None) == (self.value is None):
            raise ValueError(f"{self.name}: give exactly one of bits and value")

    def satisfied(self, current: float) -> bool:
        """True when the current value already meets the requirement (``value`` or one of ``accepted``)."""
        if self.bits is not None:
            return int(current) & self.bits == self.bits
        return any(math.isclose(float(current), v, rel_tol=1e-6, abs_tol=1e-6) for v in (self.value, *self.accepted))

    def wanted(self, current: float) -> float:
        """The value to set: the current one with the bits added, or the required value."""
        return int(current) | self.bits if self.bits is not None else float(self.value)

    def echo_matches(self, echoed: float, wanted: float) -> bool:
        """True when the PARAM_VALUE echoed after PARAM_SET is the value that was set."""
        if self.bits is not None:
            return int(echoed) == int(wanted)
        return math.isclose(float(echoed), float(wanted), rel_tol=1e-6, abs_tol=1e-6)

    def show(self, value: float) -> str:
        """A value as the messages print it (bit fields as integers)."""
        return str(int(value)) if self.bits is not None else f"{float(value):g}"

    def refusal(self, current: float) -> str:
        """Why the flight stops when the requirement is unmet and may not be set."""
        how = f"set bit {self.bits}" if self.bits is not None else f"set it to {self.value:g}"
        return f"{self.name}={self.show(current)}: {self.otherwise}; {how} or run without {self.forbidding_flag}"


#: ArduCopter's ground-station failsafe must end on the ground: 5 Land (set), or RTL / SmartRTL / Auto-land /
#: Brake-or-Land (1, 3, 4, 6, 7: each lands in the end; without a position estimate ArduCopter falls back to LAND).
#: 0 (ArduPilot's default) leaves an airborne vehicle hovering alone; 2 is removed since ArduCopter 4.0.
FS_GCS_LAND = ParamRequirement(
    name="FS_GCS_ENABLE",
    purpose="the vehicle lands by itself if this ground station goes silent",
    otherwise="after a link loss the vehicle would hover alone until its battery dies",
    switch="failsafe",
    forbidding_flag="--no-set-failsafe",
    value=5.0,
    accepted=(1.0, 3.0, 4.0, 6.0, 7.0),
)
#: PX4's data-link-loss action: 3 Land (set) or 2 Return; 0 (PX4's default) disables it.
NAV_DLL_LAND = ParamRequirement(
    name="NAV_DLL_ACT",
    purpose="the vehicle lands by itself if this ground station goes silent",
    otherwise="after a link loss the vehicle would stay in Hold until its battery dies",
    switch="failsafe",
    forbidding_flag="--no-set-failsafe",
    value=3.0,
    accepted=(2.0,),
)
#: PX4's offboard-loss action: 4 Land (set) or 3 Return; 0 (default) is Position mode, which without RC holds.
COM_OBL_LAND = ParamRequirement(
    name="COM_OBL_RC_ACT",
    purpose="offboard loss lands instead of holding",
    otherwise="after offboard setpoints stop the vehicle would hold position with nobody to end it",
    switch="failsafe",
    forbidding_flag="--no-set-failsafe",
    value=4.0,
    accepted=(3.0,),
)

#: ArduPilot's GUID_OPTIONS bit 3: the ``thrust`` field is thrust, not a climb rate.
GUID_OPTIONS_THRUST = ParamRequirement(
    name="GUID_OPTIONS",
    purpose="thrust as thrust",
    otherwise="thrust would mean a climb rate, not eq. (2) thrust",
    switch="thrust_option",
    forbidding_flag="--no-set-thrust-option",
    bits=8,
)


@dataclass(frozen=True)
class AutopilotProfile:
    """What the ground station sends to one kind of autopilot, as data.

    One class serves every autopilot: the methods read the fields below
    and hold no per-autopilot branches.  :class:`ArduPilotProfile` and
    :class:`Px4Profile` fill them in.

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
        Mode table: names and HEARTBEAT custom_mode numbers.
    attitude_mode_numbers : tuple of int
        custom_modes in which attitude targets are flown (compared under ``mode_bits``).
    mode_bits : int
        The custom_mode bits that name a mode (PX4: the main-mode byte, whatever the sub mode).
    set_mode_fields : tuple of (shift, mask)
        How DO_SET_MODE param2, param3, ... are cut out of a custom_mode (param1 is the base mode).
    preflight_params : tuple of ParamRequirement
        Parameters checked (and set if allowed) before take-off.
    failsafe_params : tuple of ParamRequirement
        The autopilot's own link-loss failsafe, checked (and set unless ``--no-set-failsafe``) before
        take-off so that the vehicle lands by itself if the ground never comes back (docs/link-loss.md).
    failsafe_timeout_params : tuple of str
        The failsafes' timeouts, read and reported (ArduPilot FS_GCS_TIMEOUT; PX4 COM_DL_LOSS_T,
        COM_OF_LOSS_T) [s].
    hover_param : str
        Parameter holding the hover thrust (normalised, 0..1).
    setpoint_timeout_param, default_setpoint_timeout_s : str, float
        Setpoint timeout of the autopilot and its default [s].
    tilt_compensated : bool
        True if the autopilot divides normalised thrust by the tilt itself; False: the ground does.
    typemask : int
        ATTITUDE_TARGET_TYPEMASK sent with every setpoint.
    rate_feed_forward : str
        Key of :data:`RATE_FEED_FORWARD`: ``body_rates`` (all three, H rho'), ``arducopter_body_rates``
        (H rho' turned by the inverse attitude, which ArduCopter turns back) or ``yaw_rate`` (psi' only).
    stream_before_mode : bool
        True if the attitude mode can only be entered while setpoints stream (PX4 offboard): arm first,
        stream, then switch.
    stream_before_mode_s : float
        How long to stream before asking for the mode [s] (PX4 wants more than 1 s).
    motor_start_delay_s : float
        After arming, how long the autopilot keeps its motors stopped whatever the setpoints say [s]
        (ArduCopter's ARMING_DELAY_SEC, 2 s; 0: none).  With ``spool_param``'s spool-up after it, the
        vehicle cannot leave the ground before; the mission starts once it could
        (:func:`gcs.flight.mission.wait_for_motors`).
    spool_param, default_spool_s : str, float
        Parameter holding the motors' spool-up time after that delay, and its default [s] ("": none).
    """

    name: str
    autopilot_id: int
    attitude_mode: str
    attitude_mode_number: int
    land_mode_number: int
    modes: tuple[tuple[str, int], ...]
    attitude_mode_numbers: tuple[int, ...]
    mode_bits: int
    set_mode_fields: tuple[tuple[int, int], ...]
    preflight_params: tuple[ParamRequirement, ...]
    failsafe_params: tuple[ParamRequirement, ...]
    failsafe_timeout_params: tuple[str, ...]
    hover_param: str
    setpoint_timeout_param: str
    default_setpoint_timeout_s: float
    tilt_compensated: bool
    typemask: int
    rate_feed_forward: str
    stream_before_mode: bool
    stream_before_mode_s: float
    motor_start_delay_s: float
    spool_param: str
    default_spool_s: float

    def __post_init__(self) -> None:
        if self.rate_feed_forward not in RATE_FEED_FORWARD:
            raise ValueError(f"unknown rate feed-forward {self.rate_feed_forward!r}; known: "
                             f"{', '.join(RATE_FEED_FORWARD)}")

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
        """True when a HEARTBEAT's custom_mode is one of the attitude-target modes."""
        bits = self.mode_bits
        return custom_mode & bits in {m & bits for m in self.attitude_mode_numbers}

    def in_land_mode(self, custom_mode: int) -> bool:
        """True when a HEARTBEAT's custom_mode is the land mode (exact: PX4's Hold shares LAND's main mode)."""
        return custom_mode == self.land_mode_number

    def set_mode_params(self, custom_mode: int) -> tuple[float, ...]:
        """MAV_CMD_DO_SET_MODE params for a custom mode: the base mode, then the ``set_mode_fields``."""
        fields = tuple(float((custom_mode >> shift) & mask) for shift, mask in self.set_mode_fields)
        return (float(MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), *fields)

    def setpoint_fields(
        self, roll: float, pitch: float, yaw: float, euler_rates: tuple[float, float, float],
        q: tuple[float, float, float, float] | None = None,
    ) -> tuple[int, tuple[float, float, float]]:
        """(type_mask, body-rate fields [rad/s]) of SET_ATTITUDE_TARGET for the Euler-rate feed-forward.

        Parameters
        ----------
        roll, pitch, yaw : float
            The commanded attitude [rad] (the body-rate map H depends on roll and pitch; ArduCopter's
            reading of the rates on the whole attitude).
        euler_rates : tuple of float
            Feed-forward (phi', theta', psi') [rad/s].
        q : tuple of float, optional
            The same attitude as a quaternion (w, x, y, z), body to NED, when the caller has built it already.
        """
        if q is None:
            q = quaternion_from_euler(roll, pitch, yaw)
        return self.typemask, RATE_FEED_FORWARD[self.rate_feed_forward](q, roll, pitch, euler_rates)

    def normalised_thrust(
        self, thrust_accel: float, roll: float, pitch: float, hover_thrust: float, gravity: float = GRAVITY_M_S2
    ) -> float:
        """``thrust`` field for nu_z, clamped to [0, 1].

        Level thrust hover (g - nu_z)/g; divided by cos(theta_d) cos(phi_d) (at least
        :data:`MIN_TILT_COSINE`) when the autopilot does not compensate the tilt itself.

        Parameters
        ----------
        thrust_accel : float
            nu_z [m/s^2] (down positive, 0 at hover).
        roll, pitch : float
            Commanded roll and pitch [rad].
        hover_thrust : float
            Normalised hover thrust (0..1).
        gravity : float
            g [m/s^2].
        """
        tilt = 1.0 if self.tilt_compensated else max(math.cos(roll) * math.cos(pitch), MIN_TILT_COSINE)
        value = hover_thrust * (gravity - thrust_accel) / (gravity * tilt)
        return min(max(value, 0.0), 1.0)


@dataclass(frozen=True)
class ArduPilotProfile(AutopilotProfile):
    """ArduPilot Copter (GUIDED_NOGPS, GUID_OPTIONS bit 3 "thrust as thrust").

    With GUID_OPTIONS & 8 the ``thrust`` field is normalised collective
    thrust and ArduCopter applies its angle boost (divides by cos tilt):
    exactly eq. (2)'s tilt compensation, so the ground sends the *level*
    thrust hover * (g - nu_z) / g.  Without the bit, thrust would mean a
    climb rate (docs/wire.md): the ground sets the bit or refuses.
    The attitude target also flies in GUIDED (4).  ArduCopter turns the body-rate feed-forward by the
    desired attitude before it uses it as a body-frame rate (:mod:`gcs.protocol.feed_forward`): the
    ground sends H rho' turned back by the inverse.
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
    attitude_mode_numbers: tuple[int, ...] = (20, 4)
    mode_bits: int = ALL_MODE_BITS
    set_mode_fields: tuple[tuple[int, int], ...] = SET_MODE_WHOLE
    preflight_params: tuple[ParamRequirement, ...] = (GUID_OPTIONS_THRUST,)
    failsafe_params: tuple[ParamRequirement, ...] = (FS_GCS_LAND,)
    failsafe_timeout_params: tuple[str, ...] = ("FS_GCS_TIMEOUT",)
    hover_param: str = "MOT_THST_HOVER"
    setpoint_timeout_param: str = "GUID_TIMEOUT"
    default_setpoint_timeout_s: float = 3.0
    tilt_compensated: bool = True
    typemask: int = 0
    rate_feed_forward: str = "arducopter_body_rates"
    stream_before_mode: bool = False
    stream_before_mode_s: float = 0.0
    # ArduCopter motors.cpp: no motor interlock for ARMING_DELAY_SEC (config.h, 2 s) after arming; then
    # GUIDED's take-off branch (mode_guided.cpp angle_control_run) spools up for MOT_SPOOL_TIME before
    # it clears land_complete and applies the thrust
    motor_start_delay_s: float = 2.0
    spool_param: str = "MOT_SPOOL_TIME"
    default_spool_s: float = 0.5


@dataclass(frozen=True)
class Px4Profile(AutopilotProfile):
    """PX4 multicopter in OFFBOARD attitude control.

    PX4 takes ``thrust`` as normalised collective thrust along body z with no
    tilt compensation, so the ground divides the level thrust by
    cos(theta_d) cos(phi_d) itself (eq. 2 done on the ground).  With an
    attitude target PX4 ignores the roll and pitch body rates and takes the
    body yaw rate as the yaw-rate feed-forward.  OFFBOARD is refused unless
    an offboard setpoint younger than COM_OF_LOSS_T is there (the ground streams 1.5 s first, as PX4's
    documentation advises), and when they stop
    for COM_OF_LOSS_T the vehicle leaves OFFBOARD for its COM_OBL_RC_ACT
    failsafe.
    """

    name: str = "px4"
    autopilot_id: int = MAV_AUTOPILOT_PX4
    attitude_mode: str = "OFFBOARD"
    attitude_mode_number: int = px4_custom_mode(PX4_MAIN_OFFBOARD)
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
    attitude_mode_numbers: tuple[int, ...] = (px4_custom_mode(PX4_MAIN_OFFBOARD),)
    mode_bits: int = PX4_MAIN_MODE_BITS
    set_mode_fields: tuple[tuple[int, int], ...] = SET_MODE_PX4_MAIN_SUB
    preflight_params: tuple[ParamRequirement, ...] = ()
    failsafe_params: tuple[ParamRequirement, ...] = (NAV_DLL_LAND, COM_OBL_LAND)
    failsafe_timeout_params: tuple[str, ...] = ("COM_DL_LOSS_T", "COM_OF_LOSS_T")
    hover_param: str = "MPC_THR_HOVER"
    setpoint_timeout_param: str = "COM_OF_LOSS_T"
    default_setpoint_timeout_s: float = 1.0
    tilt_compensated: bool = False
    typemask: int = TYPEMASK_ROLL_PITCH_RATES_IGNORED
    rate_feed_forward: str = "yaw_rate"
    stream_before_mode: bool = True
    stream_before_mode_s: float = 1.5
    motor_start_delay_s: float = 0.0  # OFFBOARD attitude applies the thrust from the first setpoint on
    spool_param: str = ""
    default_spool_s: float = 0.0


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
