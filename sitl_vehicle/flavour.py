"""Autopilot flavours: what the vehicle looks like on the wire.

A flavour holds the parts that differ between autopilot families, so that
:class:`~sitl_vehicle.autopilot.Autopilot` and the MAVLink side ask it
instead of branching on the autopilot's name:

* HEARTBEAT identity and flags (``mav_autopilot``, :meth:`Flavour.base_mode`);
* flight-mode numbers and their encoding (``custom_mode``), how
  MAV_CMD_DO_SET_MODE names a mode (:meth:`Flavour.mode_from_command`) and
  which message number acknowledges SET_MODE;
* mode-change and arming rules (:meth:`Flavour.mode_change_refusal`,
  :meth:`Flavour.arm_refusal`) with the MAV_RESULT each refusal gets;
* which modes take SET_ATTITUDE_TARGET, how it is decoded
  (:meth:`Flavour.decode_setpoint`) and what the ``thrust`` field means;
* what happens when setpoints stop (:attr:`Flavour.timeout_changes_mode`,
  :meth:`Flavour.loss_action`);
* parameter names (:attr:`Flavour.param_specs`, :meth:`Flavour.settings`)
  and the fake home position of the global-position messages.

Sources (checked in the autopilots' code):

ArduPilot Copter -- ``GCS_MAVLINK_Copter::handle_message_set_attitude_target``
and ``mode_guided.cpp``: SET_ATTITUDE_TARGET only in GUIDED/GUIDED_NOGPS;
``thrust`` is a climb rate unless GUID_OPTIONS bit 3; angle boost; after
GUID_TIMEOUT level at the current yaw and hold altitude, mode unchanged.

PX4 (main; each rule and its file in :class:`Px4Flavour` and docs/wire.md) --
``mavlink_receiver.cpp`` (``handle_message_set_attitude_target``, ``fill_thrust``),
``Commander.cpp`` (DO_SET_MODE, arming, ``handleAutoDisarm``, the data-link loss),
``UserModeIntention.cpp``, ``ModeUtil/mode_requirements.cpp`` and ``control_mode.cpp``,
``HealthAndArmingChecks/checks/offboardCheck.cpp`` (OFFBOARD needs the latest offboard
setpoint younger than COM_OF_LOSS_T -- the "> 2 Hz for a second" of PX4's documentation
is advice, not a check) and ``modeCheck.cpp``, ``failsafe/failsafe.cpp`` and
``failsafe/framework.cpp``, ``land_detector/MulticopterLandDetector.cpp``,
``mc_att_control/AttitudeControl/AttitudeControl.cpp``, ``mavlink/streams/HEARTBEAT.hpp``
and ``px4_custom_mode.h`` (custom_mode = main << 16 | sub << 24).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

from gcs.protocol.modes import (  # noqa: F401 - re-exported for the server
    MAV_AUTOPILOT_ARDUPILOTMEGA,
    MAV_AUTOPILOT_PX4,
    MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
    PX4_AUTO_SUB_MODES,
    PX4_MAIN_ACRO,
    PX4_MAIN_ALTCTL,
    PX4_MAIN_AUTO,
    PX4_MAIN_MANUAL,
    PX4_MAIN_OFFBOARD,
    PX4_MAIN_POSCTL,
    PX4_MAIN_STABILIZED,
    PX4_MAIN_TERMINATION,
    PX4_SUB_AUTO_LAND,
    PX4_SUB_AUTO_LOITER,
    PX4_SUB_AUTO_MISSION,
    PX4_SUB_AUTO_RTL,
    px4_custom_mode,
    px4_split_mode,
)
from sitl_vehicle.paramtable import PX4_SPECS, SPECS, ParamSpec, ParamTable
from sitl_vehicle.wire import (
    GUID_OPTION_THRUST_AS_THRUST,
    GuidedSetpoint,
    SetpointRejected,
    decode_set_attitude_target,
    decode_set_attitude_target_px4,
)

if TYPE_CHECKING:  # pragma: no cover
    from collections.abc import Sequence

# MAVLink enum values used here (common.xml)
MAV_TYPE_QUADROTOR = 2
MAV_TYPE_GCS = 6
#: ArduCopter FS_OPTIONS bit 3: continue landing on any failsafe
FS_OPTION_CONTINUE_IF_LANDING = 8
MAV_MODE_FLAG_AUTO_ENABLED = 4
MAV_MODE_FLAG_GUIDED_ENABLED = 8
MAV_MODE_FLAG_STABILIZE_ENABLED = 16
MAV_MODE_FLAG_MANUAL_INPUT_ENABLED = 64
MAV_MODE_FLAG_SAFETY_ARMED = 128
MAV_STATE_STANDBY = 3
MAV_STATE_ACTIVE = 4
MAV_STATE_CRITICAL = 5
MAV_STATE_FLIGHT_TERMINATION = 7
MAV_CMD_DO_SET_MODE = 176
MSG_ID_SET_MODE = 11
# MAV_RESULT
MAV_RESULT_ACCEPTED = 0
MAV_RESULT_TEMPORARILY_REJECTED = 1
MAV_RESULT_DENIED = 2
MAV_RESULT_FAILED = 4
#: PX4 ``TelemetryStatus.msg`` HEARTBEAT_TIMEOUT_US: a GCS HEARTBEAT counts this long [s].
PX4_HEARTBEAT_TIMEOUT_S = 2.5

@dataclass(frozen=True)
class FlavourSettings:
    """The parameter values the 1 kHz loop uses, in SI units, whatever their names.

    Attributes
    ----------
    thrust_as_thrust : bool
        SET_ATTITUDE_TARGET ``thrust`` is normalised thrust (else a climb rate).
    setpoint_timeout_s : float
        Setpoints older than this count as lost (GUID_TIMEOUT, COM_OF_LOSS_T).
    lean_max_rad : float or None
        Lean limit applied to attitude setpoints (ANGLE_MAX), None for none.
    speed_up_m_s, speed_dn_m_s : float
        Climb-rate limits (and ArduPilot's climb-rate reading of ``thrust``).
    land_speed_m_s : float
        Descent speed in the land modes.
    disarm_preflight_s : float
        Auto-disarm when armed on the ground without having flown (<= 0: never).
    disarm_landed_s : float
        Auto-disarm after a landing in a mode other than a land mode (<= 0: never).
    land_disarm_s : float
        Disarm this long after touching down in a land mode.
    pos_z_kp, vel_z_kp : float
        Gains of the vertical loop [1/s].
    accel_z_m_s2 : float
        Acceleration of the climb-rate target shaping.
    pos_xy_kp, vel_xy_kp, accel_xy_m_s2 : float
        Horizontal position-hold loop (PX4 Hold failsafe).
    loss_action : int
        PX4 COM_OBL_RC_ACT (unused by ArduPilot).
    attitude_tc_s : float
        First-order attitude response ahead of eq. (3) (ATC_INPUT_TC, PX4
        flavour SIM_ATT_TC); 0 = the paper's loop.
    attitude_accel_max_rad_s2, attitude_angle_p : tuple of float
        (roll, pitch) acceleration limit [rad/s^2] and attitude loop gain [1/s] of the square-root
        shaping (ATC_ACCEL_R_MAX/P_MAX, ATC_ANG_RLL_P/PIT_P; :mod:`sitl_vehicle.response`).
    attitude_rate_tc_s, attitude_latency_s : float
        SIM_ATT_RATE_TC, the modelled rate loop, and SIM_ATT_LATENCY, the model's pure delay [s];
        with zero acceleration limits and 0 here the response is the first-order lag of
        ``attitude_tc_s``.
    attitude_rate_ff : bool
        Whether the setpoint's body rates feed that model forward (PX4 flavour SIM_ATT_RATE_FF).
    attitude_rate_delay_s : float
        > 0: the cascade model instead, a P loop of 1 / ``attitude_tc_s`` around a rate loop acting this
        late [s] (PX4 flavour SIM_ATT_RATE_DLY; :class:`sitl_vehicle.response.CascadeShaping`).
    gcs_loss_action : int
        The ground-station (data-link) loss failsafe: ArduPilot FS_GCS_ENABLE,
        PX4 NAV_DLL_ACT; 0 = off.
    gcs_loss_timeout_s : float
        After this long without the ground's HEARTBEAT (FS_GCS_TIMEOUT, COM_DL_LOSS_T) [s].
    gcs_sysid : int
        ArduPilot MAV_GCS_SYSID: only this system's HEARTBEAT counts (PX4: any MAV_TYPE_GCS).
    failsafe_options : int
        ArduPilot FS_OPTIONS bits.
    failsafe_hold_s : float
        PX4 COM_FAIL_ACT_T: a failsafe that returns or lands holds this long first [s] (0: at once).
    land_detect_s : float
        PX4 LNDMC_TRIG_TIME: the landed conditions must hold this long before the vehicle counts as
        landed for the auto-disarm [s] (ArduPilot: 0, contact is enough).
    landed_thrust_max_climb, landed_thrust_max_attitude : float
        PX4's land detector also needs the thrust setpoint at or below this, in a mode with climb-rate
        control (MPC_THR_MIN + 10 % of the way to MPC_THR_HOVER) and without (OFFBOARD attitude:
        MPC_MANTHR_MIN + 0.01); ArduPilot: no limit.
    arming_delay_s, spool_up_s : float
        ArduCopter: no motor output for ARMING_DELAY_SEC (``config.h``, 2 s) after arming, then, when a
        take-off is asked for on the ground, MOT_SPOOL_TIME of spool-up before land_complete clears and
        the thrust is applied (``motors.cpp``, ``mode_guided.cpp`` angle_control_run); emulated when
        SIM_ARM_DELAY > 0 (the ``ardupilot`` response preset: 2 s); 0: thrust at once (PX4 always).
    """

    thrust_as_thrust: bool
    setpoint_timeout_s: float
    lean_max_rad: float | None
    speed_up_m_s: float
    speed_dn_m_s: float
    land_speed_m_s: float
    disarm_preflight_s: float
    disarm_landed_s: float
    land_disarm_s: float
    pos_z_kp: float
    vel_z_kp: float
    accel_z_m_s2: float
    pos_xy_kp: float = 0.95
    vel_xy_kp: float = 1.8
    accel_xy_m_s2: float = 3.0
    loss_action: int = 0
    attitude_tc_s: float = 0.0
    attitude_accel_max_rad_s2: tuple[float, float] = (0.0, 0.0)
    attitude_angle_p: tuple[float, float] = (4.5, 4.5)
    attitude_rate_tc_s: float = 0.0
    attitude_latency_s: float = 0.0
    attitude_rate_ff: bool = True
    attitude_rate_delay_s: float = 0.0
    gcs_loss_action: int = 0
    gcs_loss_timeout_s: float = math.inf
    gcs_sysid: int = 255
    failsafe_options: int = 0
    failsafe_hold_s: float = 0.0
    land_detect_s: float = 0.0
    landed_thrust_max_climb: float = math.inf
    landed_thrust_max_attitude: float = math.inf
    arming_delay_s: float = 0.0
    spool_up_s: float = 0.0


def _get(p, name: str, default: float) -> float:
    """A parameter's value, or ``default`` when the table has no such parameter."""
    return p.get(name) if name in p else default


@dataclass(frozen=True)
class LossAction:
    """What the vehicle does when its setpoints stop (PX4 offboard loss).

    ``behaviour`` is ``hold_position`` (hold x, y, z), ``land`` (descend and
    disarm) or ``motors_off`` (terminate / disarm).  ``mode`` is the custom
    mode the HEARTBEAT then shows (None: unchanged).
    """

    behaviour: str
    mode: int | None
    text: str
    #: PX4: how long the vehicle first holds (COM_FAIL_ACT_T) before this action [s].
    hold_first_s: float = 0.0
    #: PX4 failsafe precedence (``failsafe/framework.h`` Action: Hold 5 < RTL 6 < Land 7 < Disarm 9 < Terminate 10).
    severity: int = 0


class Flavour:
    """Wire identity and mode semantics of one autopilot family (base: ArduCopter).

    Attributes
    ----------
    name : str
        Command-line name (``--autopilot``).
    mav_type, mav_autopilot : int
        HEARTBEAT type and autopilot.
    modes : dict
        Mode name -> custom mode number (the supported ones).
    start_mode : int
        Mode after boot.
    guided_modes : frozenset of int
        Modes that accept SET_ATTITUDE_TARGET.
    land_mode : int
        The mode that descends and disarms.
    angle_boost : bool
        True if normalised thrust setpoints get the onboard tilt compensation
        (ArduPilot's angle boost, = eq. 2); PX4 applies none.
    """

    name = "ardupilot"
    mav_type = MAV_TYPE_QUADROTOR
    mav_autopilot = MAV_AUTOPILOT_ARDUPILOTMEGA
    modes: dict[str, int] = {"STABILIZE": 0, "GUIDED": 4, "LAND": 9, "GUIDED_NOGPS": 20}
    start_mode = 0
    guided_modes: frozenset[int] = frozenset({4, 20})
    land_mode = 9
    land_modes: frozenset[int] = frozenset({9})
    angle_boost = True
    #: The mode a setpoint timeout or loss switches to is not a mode change (ArduPilot).
    timeout_changes_mode = False
    #: Any SET_ATTITUDE_TARGET counts as a setpoint stream, whatever the mode (PX4's proof of life).
    stream_outside_guided = False
    #: COMMAND_ACK.command for a SET_MODE message (ArduPilot: the message id 11).
    set_mode_ack_command = MSG_ID_SET_MODE
    #: MAV_RESULT of a refused arm or mode change.
    refusal_result = MAV_RESULT_FAILED
    param_specs: tuple[ParamSpec, ...] = SPECS
    #: Integer parameters travel bytewise in PARAM_VALUE's float (PX4), else cast (ArduPilot).
    param_bytewise = False
    hover_param = "MOT_THST_HOVER"
    #: Fake home (lat deg, lon deg, alt m AMSL) for GLOBAL_POSITION_INT/HOME_POSITION (ArduPilot SITL's CMAC).
    home = (-35.363261, 149.165230, 584.0)
    #: Parameter that holds the attitude-response time constant (``--attitude-response``).
    attitude_tc_param = "ATC_INPUT_TC"
    #: Whether ARM_DISARM's force magic skips the arming checks for a command from the ground
    #: (ArduPilot: yes; PX4 runs them for every external command, ``Commander::handle_command``).
    force_arm_skips_checks = True
    #: Whether SYS_STATUS reports a GPS (present, enabled, healthy): ArduPilot's GUIDED_NOGPS flies without.
    has_gps = False
    #: STATUSTEXT of a refused in-flight disarm.
    disarm_refusal_text = "Disarm refused: in flight (use force)"
    #: PX4's failsafe state machine (``failsafe/framework.cpp``): the failsafe action, not the mode the
    #: user asked for, decides the mode shown; see :class:`~sitl_vehicle.autopilot.Autopilot`.
    failsafe_framework = False
    #: ArduCopter's land detector: land_complete (EXTENDED_SYS_STATE ON_GROUND) from arming until a take-off
    #: is asked for and the motors give thrust, then cleared though the vehicle still stands (PX4: landed
    #: while on the ground)
    land_complete_until_takeoff = True

    def response_params(self, model) -> list[tuple[str, float]]:
        """The parameters that set an attitude-response model (:class:`sitl_vehicle.response.ResponseParams`).

        ArduPilot's names (ATC_ACCEL_R_MAX in cdeg/s^2) for the square-root shaping; a flavour
        without them takes the first-order time constant only.
        """
        out = [(self.attitude_tc_param, model.input_tc_s)]
        names = {s.name for s in self.param_specs}
        if model.rate_delay_s > 0.0:  # the cascade (B8): its P as the time constant, the rate loop's delay
            if "SIM_ATT_RATE_DLY" not in names:
                raise ValueError(f"{self.name} flavour has no attitude cascade parameter")
            return out + [("SIM_ATT_RATE_DLY", model.rate_delay_s), ("SIM_ATT_LATENCY", model.latency_s),
                          ("SIM_ATT_RATE_FF", int(model.rate_feedforward))]
        if {"ATC_ACCEL_R_MAX", "ATC_ACCEL_P_MAX", "ATC_ANG_RLL_P", "ATC_ANG_PIT_P"} <= names:
            accel_cd = math.degrees(model.accel_max_rad_s2) * 100.0
            out += [("ATC_ACCEL_R_MAX", accel_cd), ("ATC_ACCEL_P_MAX", accel_cd),
                    ("ATC_ANG_RLL_P", model.angle_p), ("ATC_ANG_PIT_P", model.angle_p)]
            if not model.rate_feedforward:
                raise ValueError(f"{self.name} flavour always feeds the body rates forward")
        elif {"SIM_ATT_ACCEL", "SIM_ATT_RATE_FF"} <= names:
            if model.angle_p > 0.0 and model.rate_tc_s > 0.0:
                raise ValueError(f"{self.name} flavour has no attitude-loop gain parameter")
            out += [("SIM_ATT_ACCEL", model.accel_max_rad_s2), ("SIM_ATT_RATE_FF", int(model.rate_feedforward))]
        elif not model.first_order:
            raise ValueError(f"{self.name} flavour has no square-root shaping parameters")
        if not model.first_order:
            out += [("SIM_ATT_RATE_TC", model.rate_tc_s), ("SIM_ATT_LATENCY", model.latency_s)]
        return out

    def __init__(self) -> None:
        self._names = {v: k for k, v in self.modes.items()}

    def __repr__(self) -> str:
        return f"<Flavour {self.name}>"

    # ------------------------------------------------------------------ identity
    def new_param_table(self) -> ParamTable:
        """A parameter table with this flavour's names and defaults."""
        return ParamTable(self.param_specs, self.hover_param)

    def mode_name(self, mode: int) -> str:
        """Name of a mode number (``MODE<n>`` if unknown)."""
        return self._names.get(mode, f"MODE{mode}")

    def supports_mode(self, mode: int) -> bool:
        """Whether the vehicle knows this custom mode."""
        return mode in self._names

    def base_mode(self, mode: int, armed: bool) -> int:
        """HEARTBEAT base_mode flags.

        ArduCopter (GCS_MAVLINK_Copter::base_mode): STABILIZE_ENABLED and
        MANUAL_INPUT_ENABLED always, GUIDED_ENABLED while position control
        runs (GUIDED here), SAFETY_ARMED when armed, CUSTOM_MODE_ENABLED.
        """
        flags = (
            MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
            | MAV_MODE_FLAG_STABILIZE_ENABLED
            | MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
        )
        if mode == self.modes.get("GUIDED"):
            flags |= MAV_MODE_FLAG_GUIDED_ENABLED
        if armed:
            flags |= MAV_MODE_FLAG_SAFETY_ARMED
        return flags

    def system_status(self, armed: bool, crashed: bool, failsafe: bool = False, mode: int | None = None) -> int:
        """HEARTBEAT system_status: CRITICAL after a crash, ACTIVE armed, else STANDBY."""
        if crashed:
            return MAV_STATE_CRITICAL
        return MAV_STATE_ACTIVE if armed else MAV_STATE_STANDBY

    # ------------------------------------------------------------------ parameters
    def thrust_is_thrust(self, guid_options: int) -> bool:
        """Whether SET_ATTITUDE_TARGET thrust means thrust (else climb rate).

        ArduCopter: GUID_OPTIONS bit 3 (8) "SetAttitudeTarget_ThrustAsThrust".
        """
        return bool(guid_options & GUID_OPTION_THRUST_AS_THRUST)

    def settings(self, p: ParamTable) -> FlavourSettings:
        """The loop's settings from this flavour's parameter names."""
        disarm = p.get("DISARM_DELAY")
        return FlavourSettings(
            thrust_as_thrust=self.thrust_is_thrust(int(p.get("GUID_OPTIONS"))),
            setpoint_timeout_s=p.get("GUID_TIMEOUT"),
            lean_max_rad=math.radians(p.get("ANGLE_MAX") / 100.0),
            speed_up_m_s=p.get("WPNAV_SPEED_UP") / 100.0,
            speed_dn_m_s=p.get("WPNAV_SPEED_DN") / 100.0,
            land_speed_m_s=p.get("LAND_SPEED") / 100.0,
            disarm_preflight_s=disarm,
            disarm_landed_s=disarm,
            land_disarm_s=1.0,
            pos_z_kp=p.get("PSC_POSZ_P"),
            vel_z_kp=p.get("PSC_VELZ_P"),
            accel_z_m_s2=p.get("WPNAV_ACCEL_Z") / 100.0,
            attitude_tc_s=p.get("ATC_INPUT_TC") if "ATC_INPUT_TC" in p else 0.0,
            attitude_accel_max_rad_s2=(math.radians(_get(p, "ATC_ACCEL_R_MAX", 0.0) / 100.0),
                                       math.radians(_get(p, "ATC_ACCEL_P_MAX", 0.0) / 100.0)),
            attitude_angle_p=(_get(p, "ATC_ANG_RLL_P", 4.5), _get(p, "ATC_ANG_PIT_P", 4.5)),
            attitude_rate_tc_s=_get(p, "SIM_ATT_RATE_TC", 0.0),
            attitude_latency_s=_get(p, "SIM_ATT_LATENCY", 0.0),
            gcs_loss_action=int(p.get("FS_GCS_ENABLE")),
            gcs_loss_timeout_s=p.get("FS_GCS_TIMEOUT"),
            gcs_sysid=int(p.get("MAV_GCS_SYSID")),
            failsafe_options=int(p.get("FS_OPTIONS")),
            arming_delay_s=_get(p, "SIM_ARM_DELAY", 0.0),
            spool_up_s=_get(p, "MOT_SPOOL_TIME", 0.5),
        )

    # ------------------------------------------------------------------ commands
    def mode_from_command(self, params: Sequence[float]) -> int | None:
        """Custom mode named by MAV_CMD_DO_SET_MODE params, or None (DENIED).

        ArduPilot: param1 must have CUSTOM_MODE_ENABLED, param2 is the mode number.
        """
        if not math.isfinite(params[0]) or not int(params[0]) & MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return None
        if not math.isfinite(params[1]):
            return None
        return int(params[1])

    def mode_from_set_mode(self, base_mode: int, custom_mode: int) -> int | None:
        """Custom mode named by a SET_MODE message, or None (DENIED): needs CUSTOM_MODE_ENABLED."""
        if not int(base_mode) & MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return None
        return int(custom_mode)

    def ignores_mode(self, mode: int) -> bool:
        """Whether a request for ``mode`` is acknowledged ACCEPTED and changes nothing (PX4's unknown main modes)."""
        return False

    def mode_change_refusal(self, mode: int, stream_ok: bool, armed: bool, current: int | None = None) -> str | None:
        """Why a switch to ``mode`` is refused now (None: allowed).

        ``stream_ok`` tells whether a setpoint stream is present (PX4 offboard), ``current`` is the
        mode shown now.  ArduPilot refuses only modes it does not know.
        """
        if not self.supports_mode(mode):
            return f"Mode change to {mode} failed: unsupported"
        return None

    def arm_refusal(self, mode: int, stream_ok: bool, gcs_connected: bool = True,
                    settings: FlavourSettings | None = None) -> str | None:
        """Why arming in ``mode`` is refused (None: allowed); ArduPilot: not in LAND.

        ``gcs_connected`` tells whether the ground's HEARTBEAT is current (PX4 asks it).
        """
        if mode in self.land_modes:
            return f"Arm: Mode not armable ({self.mode_name(mode)})"
        return None

    def disarm_refusal_result(self) -> int:
        """MAV_RESULT of a refused in-flight disarm."""
        return self.refusal_result

    # ------------------------------------------------------------------ setpoints
    def decode_setpoint(
        self, type_mask: int, q: Sequence[float], rates: Sequence[float], thrust: float,
        thrust_body: Sequence[float] | None, settings: FlavourSettings,
    ) -> GuidedSetpoint:
        """Validate and convert one SET_ATTITUDE_TARGET (raises SetpointRejected)."""
        return decode_set_attitude_target(
            type_mask, q, rates, thrust, settings.thrust_as_thrust,
            settings.speed_up_m_s * 100.0, settings.speed_dn_m_s * 100.0,
        )

    def loss_action(self, settings: FlavourSettings) -> LossAction | None:
        """What a setpoint loss does beyond ArduPilot's level-and-hold (None: nothing else)."""
        return None

    def counts_as_gcs(self, sysid: int, mav_type: int, settings: FlavourSettings) -> bool:
        """Whether a HEARTBEAT keeps the ground-station failsafe away.

        ArduPilot (``GCS_MAVLINK::handle_heartbeat``): only one from system MAV_GCS_SYSID.
        """
        return sysid == settings.gcs_sysid

    def gcs_loss_action(self, settings: FlavourSettings, mode: int) -> LossAction | None:
        """FS_GCS_ENABLE when the ground's HEARTBEAT stopped for FS_GCS_TIMEOUT (``events.cpp``).

        Called armed and airborne (on the ground ArduCopter disarms instead).
        0: nothing.  5 Land; 7 Brake-or-Land and every RTL/SmartRTL choice (1-4,
        6) land here: this vehicle has no position estimate to return with, as
        ArduCopter in GUIDED_NOGPS without GPS, which then falls back to LAND.
        FS_OPTIONS bit 3 (8) lets a landing in progress continue (no change).
        """
        if settings.gcs_loss_action == 0:
            return None
        if mode in self.land_modes and settings.failsafe_options & FS_OPTION_CONTINUE_IF_LANDING:
            return None
        return LossAction("land", self.land_mode, "GCS Failsafe: landing")


class ArduPilotFlavour(Flavour):
    """ArduCopter: GUIDED / GUIDED_NOGPS take SET_ATTITUDE_TARGET (see :class:`Flavour`)."""


class Px4Flavour(Flavour):
    """PX4 multicopter: OFFBOARD takes SET_ATTITUDE_TARGET.

    Each rule names the PX4 source it follows (PX4 main; docs/wire.md has the table):

    * Modes (``px4_custom_mode.h``, ``Commander::handle_command`` DO_SET_MODE): custom_mode = main << 16 |
      sub << 24; boots in AUTO_LOITER (Hold).  A main mode the commander has no branch for is
      acknowledged and changes nothing; an AUTO sub mode outside its list is refused ("Unsupported auto
      mode").  MISSION, TAKEOFF, FOLLOW_TARGET, PRECLAND and the external modes are valid but not
      emulated: acknowledged, nothing changes.
    * Mode changes (``UserModeIntention::change``): always allowed while disarmed; armed, only into a
      mode that can run (``ModeUtil/mode_requirements.cpp``): the manual modes (MANUAL, ALTCTL, POSCTL,
      STABILIZED, ACRO) need manual control, which this vehicle never has; OFFBOARD needs the latest
      offboard setpoint younger than COM_OF_LOSS_T (``offboardCheck.cpp``); LAND is always allowed.
      Refused: TEMPORARILY_REJECTED, "Switching to X is currently not available" (``printRejectMode``).
    * Arming (``Commander::arm``, ``checks/modeCheck.cpp``): refused in a mode that cannot run or
      prevents arming (LAND, RTL, TERMINATION) with TEMPORARILY_REJECTED and "Arming denied: Resolve
      system health failures first"; the force magic does not skip the checks of an external command.
    * ``thrust``: normalised collective thrust along body z, no tilt compensation
      (``MavlinkReceiver::fill_thrust``).  With attitude: roll/pitch body rates are not flown
      (the attitude controller's rate setpoint replaces them), the body yaw rate is the yaw-rate
      feed-forward about the world z axis (``AttitudeControl::update``).
    * Failsafes (``failsafe/failsafe.cpp``, ``failsafe/framework.cpp``): offboard loss (COM_OF_LOSS_T)
      -> COM_OBL_RC_ACT at once, cleared when setpoints return (back to OFFBOARD); data-link loss
      (COM_DL_LOSS_T) -> NAV_DLL_ACT after a Hold of COM_FAIL_ACT_T, kept until a mode change or disarm.
    * Auto-disarm (``Commander::handleAutoDisarm``, ``land_detector``): COM_SPOOLUP_TIME +
      COM_DISARM_PRFLT after arming without take-off; after a flight COM_DISARM_LAND once landed, which
      needs LNDMC_TRIG_TIME with low thrust on the ground.
    """

    name = "px4"
    mav_autopilot = MAV_AUTOPILOT_PX4
    modes = {
        "MANUAL": px4_custom_mode(PX4_MAIN_MANUAL),
        "ALTCTL": px4_custom_mode(PX4_MAIN_ALTCTL),
        "POSCTL": px4_custom_mode(PX4_MAIN_POSCTL),
        "LOITER": px4_custom_mode(PX4_MAIN_AUTO, PX4_SUB_AUTO_LOITER),
        "RTL": px4_custom_mode(PX4_MAIN_AUTO, PX4_SUB_AUTO_RTL),
        "LAND": px4_custom_mode(PX4_MAIN_AUTO, PX4_SUB_AUTO_LAND),
        "ACRO": px4_custom_mode(PX4_MAIN_ACRO),
        "OFFBOARD": px4_custom_mode(PX4_MAIN_OFFBOARD),
        "STABILIZED": px4_custom_mode(PX4_MAIN_STABILIZED),
        "TERMINATION": px4_custom_mode(PX4_MAIN_TERMINATION),
    }
    start_mode = px4_custom_mode(PX4_MAIN_AUTO, PX4_SUB_AUTO_LOITER)
    guided_modes = frozenset({px4_custom_mode(PX4_MAIN_OFFBOARD)})
    land_mode = px4_custom_mode(PX4_MAIN_AUTO, PX4_SUB_AUTO_LAND)
    land_modes = frozenset({px4_custom_mode(PX4_MAIN_AUTO, PX4_SUB_AUTO_LAND),
                            px4_custom_mode(PX4_MAIN_AUTO, PX4_SUB_AUTO_RTL)})
    #: Modes whose mode requirements include ``mode_req_prevent_arming`` (``mode_requirements.cpp``).
    no_arm_modes = land_modes | {px4_custom_mode(PX4_MAIN_TERMINATION)}
    termination_mode = px4_custom_mode(PX4_MAIN_TERMINATION)
    angle_boost = False
    timeout_changes_mode = True
    stream_outside_guided = True
    failsafe_framework = True
    land_complete_until_takeoff = False
    force_arm_skips_checks = False
    has_gps = True  # PX4's SITL simulates one (SIH: SENS_EN_GPSSIM)
    disarm_refusal_text = "Disarming denied: not landed"
    set_mode_ack_command = MAV_CMD_DO_SET_MODE  # PX4 turns SET_MODE into a DO_SET_MODE command
    refusal_result = MAV_RESULT_TEMPORARILY_REJECTED
    param_specs = PX4_SPECS
    param_bytewise = True
    hover_param = "MPC_THR_HOVER"
    attitude_tc_param = "SIM_ATT_TC"
    home = (47.397742, 8.545594, 488.0)  # PX4 SITL's default home (Zurich)
    #: Modes that need a pilot (manual control), which this vehicle never has.
    manual_modes = frozenset({px4_custom_mode(m) for m in (PX4_MAIN_MANUAL, PX4_MAIN_ALTCTL, PX4_MAIN_POSCTL,
                                                           PX4_MAIN_STABILIZED, PX4_MAIN_ACRO)})
    #: ``nav_state_names`` of PX4's ``lib/modes/ui.hpp``.
    _LONG_NAMES = {"LOITER": "Hold", "RTL": "Return", "LAND": "Land", "OFFBOARD": "Offboard",
                   "POSCTL": "Position", "ALTCTL": "Altitude", "MANUAL": "Manual",
                   "STABILIZED": "Stabilized", "ACRO": "Acro", "TERMINATION": "Termination"}

    def base_mode(self, mode: int, armed: bool) -> int:
        """HEARTBEAT base_mode as PX4's HEARTBEAT stream builds it (``streams/HEARTBEAT.hpp``).

        From the mode's control flags (``ModeUtil/control_mode.cpp``): MANUAL_INPUT with manual control,
        STABILIZE with attitude control, AUTO | STABILIZE | GUIDED in the AUTO modes.  OFFBOARD (attitude
        setpoints) has attitude control but neither manual nor auto: STABILIZE only; ACRO: MANUAL_INPUT only.
        """
        flags = MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if armed:
            flags |= MAV_MODE_FLAG_SAFETY_ARMED
        main, _ = px4_split_mode(mode)
        if main == PX4_MAIN_AUTO:
            flags |= MAV_MODE_FLAG_AUTO_ENABLED | MAV_MODE_FLAG_STABILIZE_ENABLED | MAV_MODE_FLAG_GUIDED_ENABLED
        elif main == PX4_MAIN_OFFBOARD:
            flags |= MAV_MODE_FLAG_STABILIZE_ENABLED
        elif main == PX4_MAIN_ACRO:
            flags |= MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
        elif main in (PX4_MAIN_MANUAL, PX4_MAIN_ALTCTL, PX4_MAIN_POSCTL, PX4_MAIN_STABILIZED):
            flags |= MAV_MODE_FLAG_MANUAL_INPUT_ENABLED | MAV_MODE_FLAG_STABILIZE_ENABLED
        return flags

    def system_status(self, armed: bool, crashed: bool, failsafe: bool = False, mode: int | None = None) -> int:
        """PX4's HEARTBEAT system_status: FLIGHT_TERMINATION in TERMINATION; armed, CRITICAL while a failsafe
        action runs (``vehicle_status.failsafe``) else ACTIVE; STANDBY disarmed.  CRITICAL after a crash
        is the emulator's own (PX4 has no crash state)."""
        if mode == self.termination_mode:
            return MAV_STATE_FLIGHT_TERMINATION
        if crashed:
            return MAV_STATE_CRITICAL
        if armed:
            return MAV_STATE_CRITICAL if failsafe else MAV_STATE_ACTIVE
        return MAV_STATE_STANDBY

    def thrust_is_thrust(self, guid_options: int) -> bool:
        """PX4's thrust field is always normalised thrust."""
        return True

    def settings(self, p: ParamTable) -> FlavourSettings:
        """The loop's settings from PX4's parameter names."""
        prflt = p.get("COM_DISARM_PRFLT")
        hover = p.get("MPC_THR_HOVER")
        thr_min = p.get("MPC_THR_MIN")
        fail_hold = p.get("COM_FAIL_ACT_T")
        return FlavourSettings(
            thrust_as_thrust=True,
            setpoint_timeout_s=max(p.get("COM_OF_LOSS_T"), 1e-3),
            lean_max_rad=None,  # offboard attitude setpoints are not tilt-limited
            speed_up_m_s=3.0,
            speed_dn_m_s=1.5,
            land_speed_m_s=p.get("MPC_LAND_SPEED"),
            # Commander::handleAutoDisarm: the pre-flight timer is COM_SPOOLUP_TIME + COM_DISARM_PRFLT
            disarm_preflight_s=p.get("COM_SPOOLUP_TIME") + prflt if prflt > 0 else -1.0,
            disarm_landed_s=p.get("COM_DISARM_LAND"),
            land_disarm_s=p.get("COM_DISARM_LAND") if p.get("COM_DISARM_LAND") > 0 else math.inf,
            pos_z_kp=p.get("MPC_Z_P"),
            vel_z_kp=p.get("MPC_Z_VEL_P_ACC"),
            accel_z_m_s2=p.get("MPC_ACC_UP_MAX"),
            pos_xy_kp=p.get("MPC_XY_P"),
            vel_xy_kp=p.get("MPC_XY_VEL_P_ACC"),
            accel_xy_m_s2=p.get("MPC_ACC_HOR"),
            loss_action=int(p.get("COM_OBL_RC_ACT")),
            attitude_tc_s=p.get("SIM_ATT_TC"),
            attitude_accel_max_rad_s2=(_get(p, "SIM_ATT_ACCEL", 0.0),) * 2,
            attitude_rate_tc_s=_get(p, "SIM_ATT_RATE_TC", 0.0),
            attitude_latency_s=_get(p, "SIM_ATT_LATENCY", 0.0),
            attitude_rate_ff=bool(_get(p, "SIM_ATT_RATE_FF", 1)),
            attitude_rate_delay_s=_get(p, "SIM_ATT_RATE_DLY", 0.0),
            gcs_loss_action=int(p.get("NAV_DLL_ACT")),
            # Commander: COM_DL_LOSS_T after the last telemetry_status that still counted a GCS HEARTBEAT,
            # which mavlink_receiver keeps for HEARTBEAT_TIMEOUT_US (2.5 s) after the HEARTBEAT itself
            gcs_loss_timeout_s=float(p.get("COM_DL_LOSS_T")) + PX4_HEARTBEAT_TIMEOUT_S,
            # framework.cpp checkFailsafe: the Hold first only when COM_FAIL_ACT_T > 0.1 s
            failsafe_hold_s=fail_hold if fail_hold > 0.1 else 0.0,
            land_detect_s=p.get("LNDMC_TRIG_TIME"),
            # MulticopterLandDetector::_get_maybe_landed_state
            landed_thrust_max_climb=thr_min + (hover - thr_min) * 0.1,
            landed_thrust_max_attitude=p.get("MPC_MANTHR_MIN") + 0.01,
        )

    def long_name(self, mode: int) -> str:
        """PX4's user-facing mode name (Hold, Offboard, ...)."""
        short = self.mode_name(mode)
        return self._LONG_NAMES.get(short, short)

    def mode_from_command(self, params: Sequence[float]) -> int | None:
        """PX4 commander: param1 base mode (CUSTOM_MODE_ENABLED), param2 main mode, param3 sub mode.

        The sub mode counts for AUTO only (POSCTL's sub modes are POSCTL here); AUTO with sub mode 0
        is AUTO_MISSION.  The uint8 casts keep the low byte, as PX4's ``(uint8_t)cmd.param2`` does.
        """
        if not all(math.isfinite(v) for v in params[:3]):
            return None
        if not int(params[0]) & MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return None
        main, sub = int(params[1]) & 0xFF, int(params[2]) & 0xFF
        if main != PX4_MAIN_AUTO:
            sub = 0
        elif sub == 0:
            sub = PX4_SUB_AUTO_MISSION
        return px4_custom_mode(main, sub)

    def mode_from_set_mode(self, base_mode: int, custom_mode: int) -> int | None:
        """PX4's SET_MODE: the packed custom_mode, handled as DO_SET_MODE (sub mode kept for AUTO only)."""
        if not int(base_mode) & MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return None
        main, sub = px4_split_mode(int(custom_mode))
        return self.mode_from_command((float(base_mode), float(main), float(sub)))

    def ignores_mode(self, mode: int) -> bool:
        """Acknowledged, nothing changes: a main mode ``Commander::handle_command`` has no branch for
        (0, 8, 9, 10, ...), or a valid AUTO sub mode this vehicle does not fly (MISSION, TAKEOFF, ...)."""
        main, sub = px4_split_mode(mode)
        if main not in (PX4_MAIN_MANUAL, PX4_MAIN_ALTCTL, PX4_MAIN_POSCTL, PX4_MAIN_AUTO, PX4_MAIN_ACRO,
                        PX4_MAIN_OFFBOARD, PX4_MAIN_STABILIZED):
            return True
        return main == PX4_MAIN_AUTO and sub in PX4_AUTO_SUB_MODES and not self.supports_mode(mode)

    def mode_change_refusal(self, mode: int, stream_ok: bool, armed: bool, current: int | None = None) -> str | None:
        """PX4's ``UserModeIntention::change``: disarmed anything goes; armed only a mode that can run.

        Never out of TERMINATION; an AUTO sub mode outside the commander's list is refused first.
        LAND is always allowed (the commander forces it).
        """
        main, sub = px4_split_mode(mode)
        if main == PX4_MAIN_AUTO and sub not in PX4_AUTO_SUB_MODES:
            return "Unsupported auto mode"
        if not self.supports_mode(mode):
            return f"Mode change to {mode:#x} failed: unsupported"
        reject = f"Switching to {self.long_name(mode)} is currently not available"
        if current == self.termination_mode:
            return reject
        if not armed or mode == self.land_mode:
            return None
        if mode in self.manual_modes or (mode in self.guided_modes and not stream_ok):
            return reject
        return None

    def arm_refusal(self, mode: int, stream_ok: bool, gcs_connected: bool = True,
                    settings: FlavourSettings | None = None) -> str | None:
        """PX4 (``Commander::arm`` -> ``canArm``): not in a mode that prevents arming or cannot run.

        LAND, RTL and TERMINATION prevent arming (``checkArmingRequirement``); the manual modes cannot run
        without manual control, OFFBOARD not without the offboard signal (``checks/modeCheck.cpp``).  With
        NAV_DLL_ACT set, not without a ground station (``checks/rcAndDataLinkCheck.cpp``: the connection
        counts as lost until the first GCS HEARTBEAT).
        """
        no_gcs = settings is not None and settings.gcs_loss_action > 0 and not gcs_connected
        if no_gcs or mode in self.no_arm_modes or mode in self.manual_modes or (
                mode in self.guided_modes and not stream_ok):
            return "Arming denied: Resolve system health failures first"
        return None

    def decode_setpoint(
        self, type_mask: int, q: Sequence[float], rates: Sequence[float], thrust: float,
        thrust_body: Sequence[float] | None, settings: FlavourSettings,
    ) -> GuidedSetpoint:
        """PX4's reading of SET_ATTITUDE_TARGET (see :func:`~sitl_vehicle.wire.decode_set_attitude_target_px4`)."""
        return decode_set_attitude_target_px4(type_mask, q, rates, thrust, thrust_body)

    def counts_as_gcs(self, sysid: int, mav_type: int, settings: FlavourSettings) -> bool:
        """PX4 (``Commander``, ``heartbeat_type_gcs``): any HEARTBEAT of MAV_TYPE_GCS."""
        return mav_type == MAV_TYPE_GCS

    def _action(self, kind: str, hold_first_s: float = 0.0) -> LossAction:
        """One of PX4's failsafe actions (``failsafe/framework.h`` Action, with its precedence)."""
        if kind == "hold":
            return LossAction("hold_position", self.modes["LOITER"], "Failsafe activated", 0.0, 5)
        if kind == "rtl":  # Return: shown as RTL, descends where it is (no return flight here)
            return LossAction("land", self.modes["RTL"], "Failsafe activated", hold_first_s, 6)
        if kind == "land":
            return LossAction("land", self.modes["LAND"], "Failsafe activated", hold_first_s, 7)
        if kind == "disarm":
            return LossAction("motors_off", None, "Failsafe activated", 0.0, 9)
        return LossAction("motors_off", self.termination_mode, "Failsafe activated", 0.0, 10)  # terminate

    def hold_action(self) -> LossAction:
        """The Hold a delayed failsafe flies first (``getSelectedAction``: "entering Hold for N seconds")."""
        return self._action("hold")

    def gcs_loss_action(self, settings: FlavourSettings, mode: int) -> LossAction | None:
        """NAV_DLL_ACT (``failsafe.cpp`` ``fromNavDllOrRclActParam``) once COM_DL_LOSS_T passed without a GCS HEARTBEAT.

        ``mode`` is the mode the user asked for: none in LAND (``dll_loss_ignored_land``).  0 Disabled;
        1 Hold; 2 Return, 3 Land, each after a Hold of COM_FAIL_ACT_T (their user takeover is Auto);
        5 Terminate, 6 Disarm at once.
        """
        action = settings.gcs_loss_action
        if action == 0 or mode == self.land_mode:
            return None
        delay = settings.failsafe_hold_s
        return {1: self._action("hold"), 2: self._action("rtl", delay), 3: self._action("land", delay),
                5: self._action("terminate"), 6: self._action("disarm")}.get(action)

    def loss_action(self, settings: FlavourSettings) -> LossAction:
        """COM_OBL_RC_ACT (``fromOffboardLossActParam`` and ``checkModeFallback``), without manual control.

        0 Position, 1 Altitude, 2 Stabilized: those modes cannot run without manual control, so the
        fallback chain ends in Return (``checkModeFallback``: "Last, check can_run for intended mode").
        3 Return; 4 Land; 5 Hold; 6 Terminate; 7 Disarm.  At once (user takeover Always: no Hold first).
        """
        action = settings.loss_action
        kind = {3: "rtl", 4: "land", 5: "hold", 6: "terminate", 7: "disarm"}.get(action, "rtl")
        return self._action(kind)


ARDUPILOT = ArduPilotFlavour()
PX4 = Px4Flavour()

FLAVOURS: dict[str, Flavour] = {ARDUPILOT.name: ARDUPILOT, PX4.name: PX4}

__all__ = [
    "ARDUPILOT",
    "FLAVOURS",
    "PX4",
    "ArduPilotFlavour",
    "Flavour",
    "FlavourSettings",
    "LossAction",
    "Px4Flavour",
    "SetpointRejected",
    "px4_custom_mode",
    "px4_split_mode",
]
