"""The vehicle's parameter table (what PARAM_* messages and ``--param`` see).

Each autopilot flavour has its own names for what it shares with the real
autopilot.  ArduPilot (:data:`SPECS`): GUID_OPTIONS, GUID_TIMEOUT,
MOT_THST_HOVER, MOT_SPOOL_TIME, WPNAV_SPEED_UP/DN, ANGLE_MAX, LAND_SPEED, DISARM_DELAY,
PSC_POSZ_P, PSC_VELZ_P, WPNAV_ACCEL_Z.  PX4 (:data:`PX4_SPECS`): COM_OF_LOSS_T,
COM_OBL_RC_ACT, COM_FAIL_ACT_T, COM_SPOOLUP_TIME, LNDMC_TRIG_TIME, MPC_THR_MIN, MPC_MANTHR_MIN,
MPC_THR_HOVER, COM_DISARM_LAND, COM_DISARM_PRFLT,
MPC_LAND_SPEED, MPC_Z_P, MPC_Z_VEL_P_ACC, MPC_XY_P, MPC_XY_VEL_P_ACC,
MPC_ACC_HOR, MPC_ACC_UP_MAX.  Both carry the ``SIM_*`` names for the simulated
airframe (:class:`~sitl_vehicle.params.VehicleParams`), its onboard attitude
loop (:class:`~sitl_vehicle.params.OnboardGains`) and the telemetry noise.

Values are floats on the wire (MAVLink PARAM_VALUE); integer-typed
parameters are rounded on set, like ArduPilot's cast.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass

from sitl_vehicle.params import REFERENCE_MODES, OnboardGains, VehicleParams
from sitl_vehicle.sensors import (
    BIAS_PARAMS,
    ENABLE_PARAM,
    PARAM_FIELDS,
    MeasurementParams,
    params_from_values,
    params_to_values,
)

# MAV_PARAM_TYPE values
INT8 = 2
INT16 = 4
INT32 = 6
REAL32 = 9

_INT_LIMITS = {INT8: (-128, 127), INT16: (-32768, 32767), INT32: (-(2**31), 2**31 - 1)}


@dataclass(frozen=True)
class ParamSpec:
    """One parameter: name (<= 16 chars), default, MAV_PARAM_TYPE, closed range, meaning."""

    name: str
    default: float
    ptype: int
    lo: float
    hi: float
    doc: str


_V = VehicleParams()
_G = OnboardGains()
_M = params_to_values(MeasurementParams())

#: Parameter name -> VehicleParams field (torques handled separately).
VEHICLE_FIELDS = {
    "SIM_MASS": "mass_kg",
    "SIM_IXX": "ixx",
    "SIM_IYY": "iyy",
    "SIM_IZZ": "izz",
    "SIM_GRAVITY": "gravity_m_s2",
    "SIM_THRUST_MAX": "max_thrust_n",
    "SIM_DRAG": "drag_per_s",
}
TORQUE_PARAMS = ("SIM_TRQ_MAX_X", "SIM_TRQ_MAX_Y", "SIM_TRQ_MAX_Z")
#: Parameter name -> OnboardGains field.
GAIN_FIELDS = {
    "SIM_ATT_KP_RLL": "kp_roll",
    "SIM_ATT_KD_RLL": "kd_roll",
    "SIM_ATT_KP_PIT": "kp_pitch",
    "SIM_ATT_KD_PIT": "kd_pitch",
    "SIM_ATT_KP_YAW": "kp_yaw",
    "SIM_ATT_KD_YAW": "kd_yaw",
    "SIM_ATT_DGAP": "derivative_gap_s",
    "SIM_ATT_REF": "reference",
    "SIM_ATT_REF_W": "reference_omega_rad_s",
}

_BIG = 1e9

SPECS: tuple[ParamSpec, ...] = (
    ParamSpec("ANGLE_MAX", 3000, INT16, 100, 18000,
              "lean angle limit on SET_ATTITUDE_TARGET [centideg]"),
    ParamSpec("DISARM_DELAY", 10, INT8, 0, 127,
              "auto-disarm after this long landed while armed [s], 0 = never"),
    ParamSpec("MOT_SPOOL_TIME", 0.5, REAL32, 0.05, 2.0,
              "after the 2 s arming delay (ArduCopter's ARMING_DELAY_SEC), the motors spool up this long "
              "before a take-off's thrust is applied [s]"),
    ParamSpec("FS_GCS_ENABLE", 0, INT8, 0, 7,
              "ground-station failsafe: 0 off, 1-4 and 6 RTL/SmartRTL (land here: no return flight), "
              "5 land, 7 brake or land"),
    ParamSpec("FS_GCS_TIMEOUT", 5.0, REAL32, 2.0, 120.0,
              "ground-station failsafe after this long without a MAV_GCS_SYSID HEARTBEAT [s]"),
    ParamSpec("FS_OPTIONS", 16, INT32, 0, 2**31 - 1,
              "failsafe options; bit 3 (8): continue landing; bit 4 (16): continue in pilot modes"),
    ParamSpec("GUID_OPTIONS", 0, INT32, 0, 2**31 - 1,
              "bit 3 (8): SET_ATTITUDE_TARGET thrust is thrust, not climb rate"),
    ParamSpec("GUID_TIMEOUT", 3.0, REAL32, 0.01, 3600.0,
              "setpoint timeout in guided modes [s]; then level and hold altitude"),
    ParamSpec("LAND_SPEED", 50, INT16, 10, 500, "descent speed in LAND [cm/s]"),
    ParamSpec("MAV_GCS_SYSID", 255, INT16, 1, 255,
              "system id whose HEARTBEAT keeps the ground-station failsafe away"),
    ParamSpec("MOT_THST_HOVER", _V.hover_thrust, REAL32, 0.0, 1.0,
              "hover thrust the vehicle believes (m g / f_max of the nominal "
              "airframe); informational, follows SIM_MASS/SIM_THRUST_MAX unless set"),
    ParamSpec("PSC_POSZ_P", 1.0, REAL32, 0.0, 100.0,
              "vertical position gain of the climb-rate loop [1/s]"),
    ParamSpec("PSC_VELZ_P", 5.0, REAL32, 0.01, 100.0,
              "vertical velocity gain of the climb-rate loop [1/s]"),
    ParamSpec("SIM_ATT_DGAP", _G.derivative_gap_s, REAL32, 1e-4, 10.0,
              "setpoints further apart are not differentiated [s]"),
    ParamSpec("SIM_ATT_KD_PIT", _G.kd_pitch, REAL32, 1e-6, _BIG, "onboard pitch k_d [1/s]"),
    ParamSpec("SIM_ATT_KD_RLL", _G.kd_roll, REAL32, 1e-6, _BIG, "onboard roll k_d [1/s]"),
    ParamSpec("SIM_ATT_KD_YAW", _G.kd_yaw, REAL32, 1e-6, _BIG, "onboard yaw k_d [1/s]"),
    ParamSpec("SIM_ATT_KP_PIT", _G.kp_pitch, REAL32, 1e-6, _BIG, "onboard pitch k_p [1/s^2]"),
    ParamSpec("SIM_ATT_KP_RLL", _G.kp_roll, REAL32, 1e-6, _BIG, "onboard roll k_p [1/s^2]"),
    ParamSpec("SIM_ATT_KP_YAW", _G.kp_yaw, REAL32, 1e-6, _BIG, "onboard yaw k_p [1/s^2]"),
    ParamSpec("SIM_ATT_REF", REFERENCE_MODES.index(_G.reference), INT8, 0, len(REFERENCE_MODES) - 1,
              "eq. (3) references: 0 command filter of the target with its rate feed-forward, 1 the filter "
              "on the angles alone, 2 the paper's differencing of the received rates (docs/noise.md)"),
    ParamSpec("SIM_ATT_REF_W", _G.reference_omega_rad_s, REAL32, 1.0, 10000.0,
              "natural frequency of the onboard command filter [rad/s] (docs/noise.md)"),
    ParamSpec("SIM_CLK_DRIFT", 0.0, REAL32, -0.1, 0.1,
              "rate error of the vehicle's clock: time_boot_ms and TIMESYNC run (1 + F) times true time "
              "(PX4's SITL with SIH ran at F = -0.017 in the recorded flights)"),
    ParamSpec("SIM_ARM_DELAY", 0.0, REAL32, 0.0, 10.0,
              "ArduCopter's motor start: no thrust for this long after arming (its ARMING_DELAY_SEC, 2 s), "
              "then MOT_SPOOL_TIME of spool-up on take-off [s]; 0 = thrust at once (the emulator's default; "
              "the ardupilot response preset sets 2)"),
    ParamSpec("SIM_DRAG", _V.drag_per_s, REAL32, 0.0, 99.0,
              "linear air drag of the airframe [1/s] (acceleration -c v; 0 = the paper's eq. 1)"),
    ParamSpec("SIM_GPS1_LCKTIME", 0, INT16, 0, 3600,
              "seconds after boot before the GPS has a 3D fix and the EKF uses it (ArduPilot SITL's name); "
              "until then GPS_RAW_INT, EKF_STATUS_REPORT and SYS_STATUS say so (docs/wire.md)"),
    ParamSpec("SIM_GRAVITY", _V.gravity_m_s2, REAL32, 1e-3, 100.0, "gravity g [m/s^2]"),
    ParamSpec("SIM_IXX", _V.ixx, REAL32, 1e-9, _BIG, "inertia I_xx [kg m^2]"),
    ParamSpec("SIM_IYY", _V.iyy, REAL32, 1e-9, _BIG, "inertia I_yy [kg m^2]"),
    ParamSpec("SIM_IZZ", _V.izz, REAL32, 1e-9, _BIG, "inertia I_zz [kg m^2]"),
    ParamSpec("SIM_MASS", _V.mass_kg, REAL32, 1e-6, _BIG,
              "nominal mass the vehicle believes [kg]"),
    ParamSpec("SIM_MASS_ERR", 0.0, REAL32, -0.99, 10.0,
              "true mass = SIM_MASS * (1 + SIM_MASS_ERR)"),
    ParamSpec("ATC_INPUT_TC", 0.0, REAL32, 0.0, 1.0,
              "attitude input shaping time constant [s] ahead of eq. (3); 0 = the paper's loop "
              "(--attitude-response ardupilot sets the fitted value, docs/identification.md)"),
    ParamSpec("ATC_ACCEL_R_MAX", 0.0, REAL32, 0.0, 180000.0,
              "roll acceleration limit of the square-root input shaping [cdeg/s^2]; 0 = none "
              "(with SIM_ATT_RATE_TC 0: the first-order lag of ATC_INPUT_TC)"),
    ParamSpec("ATC_ACCEL_P_MAX", 0.0, REAL32, 0.0, 180000.0,
              "pitch acceleration limit of the square-root input shaping [cdeg/s^2]; 0 = none"),
    ParamSpec("ATC_ANG_RLL_P", 4.5, REAL32, 0.0, 12.0,
              "roll attitude loop gain of the attitude response model [1/s] (used when SIM_ATT_RATE_TC > 0)"),
    ParamSpec("ATC_ANG_PIT_P", 4.5, REAL32, 0.0, 12.0,
              "pitch attitude loop gain of the attitude response model [1/s] (used when SIM_ATT_RATE_TC > 0)"),
    ParamSpec("SIM_ATT_LATENCY", 0.0, REAL32, 0.0, 0.5,
              "pure delay of the square-root attitude response model [s] (docs/identification.md)"),
    ParamSpec("SIM_ATT_RATE_TC", 0.0, REAL32, 0.0, 1.0,
              "time constant of the modelled rate loop behind the attitude loop [s]; 0 = the attitude "
              "follows the shaped target (docs/identification.md)"),
    ParamSpec("SIM_NOISE_POS", 0.0, REAL32, 0.0, 100.0,
              "std dev of Gaussian noise on LOCAL_POSITION_NED x,y,z [m]"),
    ParamSpec("SIM_NOISE_VEL", 0.0, REAL32, 0.0, 100.0,
              "std dev of Gaussian noise on LOCAL_POSITION_NED vx,vy,vz [m/s]"),
    ParamSpec("SIM_THRUST_MAX", _V.max_thrust_n, REAL32, 1e-6, _BIG,
              "largest total thrust f_max [N]; normalised thrust = f / f_max"),
    ParamSpec("SIM_TRQ_MAX_X", _V.max_torque_nm[0], REAL32, 1e-9, _BIG, "roll torque limit [N m]"),
    ParamSpec("SIM_TRQ_MAX_Y", _V.max_torque_nm[1], REAL32, 1e-9, _BIG, "pitch torque limit [N m]"),
    ParamSpec("SIM_TRQ_MAX_Z", _V.max_torque_nm[2], REAL32, 1e-9, _BIG, "yaw torque limit [N m]"),
    ParamSpec("WPNAV_ACCEL_Z", 100.0, REAL32, 10.0, 2000.0,
              "vertical acceleration of the climb-rate target shaping [cm/s^2]"),
    ParamSpec("WPNAV_SPEED_DN", 150.0, REAL32, 10.0, 2000.0,
              "descent rate at SET_ATTITUDE_TARGET thrust 0 (climb-rate mode) [cm/s]"),
    ParamSpec("WPNAV_SPEED_UP", 250.0, REAL32, 10.0, 2000.0,
              "climb rate at SET_ATTITUDE_TARGET thrust 1 (climb-rate mode) [cm/s]"),
)

#: The measurement model's parameters (sitl_vehicle.sensors, docs/measurement-model.md): names as ArduPilot's
#: SITL (SIM_GPS1_*, SIM_ACC1_*, SIM_GYR1_RND), its GPS driver (GPS1_DELAY_MS) and EKF3 (EK3_*) where they exist.
MEASUREMENT_SPECS: tuple[ParamSpec, ...] = (
    ParamSpec(ENABLE_PARAM, 0, INT8, 0, 1,
              "1: LOCAL_POSITION_NED from a GPS + IMU + EKF model, attitude with noise; 0: the true state"),
    ParamSpec("SIM_GPS1_HZ", _M["SIM_GPS1_HZ"], REAL32, 0.5, 100.0, "GPS sample rate [Hz]"),
    ParamSpec("SIM_GPS1_LAG_MS", _M["SIM_GPS1_LAG_MS"], REAL32, 0.0, 1000.0, "GPS lag [ms]"),
    ParamSpec("SIM_GPS1_RND", _M["SIM_GPS1_RND"], REAL32, 0.0, 100.0, "GPS position white noise std [m]"),
    ParamSpec("SIM_GPS1_DRIFT", _M["SIM_GPS1_DRIFT"], REAL32, 0.0, 10.0,
              "GPS position random walk [m/sqrt(s)]"),
    ParamSpec("SIM_GPS1_VERR", _M["SIM_GPS1_VERR"], REAL32, 0.0, 100.0, "GPS velocity white noise std [m/s]"),
    ParamSpec("SIM_GPS1_QUANT", _M["SIM_GPS1_QUANT"], REAL32, 0.0, 10.0,
              "GPS horizontal resolution [m] (1e-7 deg of latitude = 0.0111 m); 0 = none"),
    ParamSpec("SIM_ACC1_RND", _M["SIM_ACC1_RND"], REAL32, 0.0, 100.0,
              "accelerometer white noise std per IMU sample [m/s^2]"),
    ParamSpec("SIM_ACC1_BIAS_X", 0.0, REAL32, -10.0, 10.0, "accelerometer bias, body x [m/s^2]"),
    ParamSpec("SIM_ACC1_BIAS_Y", 0.0, REAL32, -10.0, 10.0, "accelerometer bias, body y [m/s^2]"),
    ParamSpec("SIM_ACC1_BIAS_Z", 0.0, REAL32, -10.0, 10.0, "accelerometer bias, body z [m/s^2]"),
    ParamSpec("SIM_GYR1_RND", _M["SIM_GYR1_RND"], REAL32, 0.0, 100.0, "reported rate white noise std [deg/s]"),
    ParamSpec("SIM_ATT_RND", _M["SIM_ATT_RND"], REAL32, 0.0, 10.0, "reported attitude white noise std [deg]"),
    ParamSpec("GPS1_DELAY_MS", _M["GPS1_DELAY_MS"], REAL32, 0.0, 1000.0,
              "GPS delay the estimator assumes [ms]"),
    ParamSpec("EK3_POSNE_M_NSE", _M["EK3_POSNE_M_NSE"], REAL32, 0.01, 10.0,
              "estimator: GPS horizontal position noise [m]"),
    ParamSpec("EK3_VELNE_M_NSE", _M["EK3_VELNE_M_NSE"], REAL32, 0.01, 5.0,
              "estimator: GPS horizontal velocity noise [m/s]"),
    ParamSpec("EK3_ALT_M_NSE", _M["EK3_ALT_M_NSE"], REAL32, 0.01, 100.0, "estimator: height noise [m]"),
    ParamSpec("EK3_VELD_M_NSE", _M["EK3_VELD_M_NSE"], REAL32, 0.01, 5.0,
              "estimator: GPS vertical velocity noise [m/s]"),
    ParamSpec("EK3_ACC_P_NSE", _M["EK3_ACC_P_NSE"], REAL32, 0.01, 10.0,
              "estimator: accelerometer process noise [m/s^2]"),
    ParamSpec("EK3_ABIAS_P_NSE", _M["EK3_ABIAS_P_NSE"], REAL32, 0.0, 1.0,
              "estimator: accelerometer bias process noise [m/s^3]"),
    ParamSpec("EK3_TAU_OUTPUT", _M["EK3_TAU_OUTPUT"], REAL32, 1.0, 100.0,
              "estimator: output predictor time constant [cs]"),
)
assert {s.name for s in MEASUREMENT_SPECS} == {ENABLE_PARAM, *PARAM_FIELDS, *BIAS_PARAMS}
SPECS = SPECS + MEASUREMENT_SPECS

SPEC_BY_NAME: dict[str, ParamSpec] = {s.name: s for s in SPECS}
assert all(len(s.name) <= 16 for s in SPECS)

#: The airframe, onboard-loop, noise and measurement-model parameters every flavour carries.
SIM_SPECS: tuple[ParamSpec, ...] = tuple(s for s in SPECS if s.name.startswith("SIM_")) + tuple(
    s for s in MEASUREMENT_SPECS if not s.name.startswith("SIM_"))

#: PX4's own parameters the PX4 flavour honours (names and units as in PX4's
#: commander and mc_pos_control), plus :data:`SIM_SPECS`, in name order.
PX4_SPECS: tuple[ParamSpec, ...] = tuple(sorted((
    ParamSpec("COM_DISARM_LAND", 2.0, REAL32, -1.0, 20.0,
              "auto-disarm this long after landing [s], <= 0 = never"),
    ParamSpec("COM_DISARM_PRFLT", 10.0, REAL32, -1.0, 20.0,
              "auto-disarm this long after arming without take-off [s], <= 0 = never"),
    ParamSpec("COM_FAIL_ACT_T", 5.0, REAL32, 0.0, 25.0,
              "data-link loss: hold this long before NAV_DLL_ACT's return or land [s] (0 = at once)"),
    ParamSpec("COM_OBL_RC_ACT", 0, INT32, 0, 7,
              "offboard loss action: 0 position, 1 altitude, 2 stabilized, 3 return, 4 land, "
              "5 hold, 6 terminate, 7 disarm (0-2 end in return: no manual control)"),
    ParamSpec("COM_SPOOLUP_TIME", 1.0, REAL32, 0.0, 5.0,
              "motor spool-up time [s]; the pre-flight auto-disarm waits it plus COM_DISARM_PRFLT"),
    ParamSpec("COM_DL_LOSS_T", 10, INT32, 5, 300,
              "data-link loss this long after a GCS HEARTBEAT stops counting (2.5 s after it) [s]; then NAV_DLL_ACT"),
    ParamSpec("NAV_DLL_ACT", 0, INT32, 0, 6,
              "data-link loss action: 0 off, 1 hold, 2 return (lands where it is here), 3 land "
              "(2 and 3 after a COM_FAIL_ACT_T hold), 5 terminate, 6 disarm"),
    ParamSpec("COM_OF_LOSS_T", 1.0, REAL32, 0.0, 60.0,
              "offboard setpoint loss timeout [s]; then the COM_OBL_RC_ACT failsafe"),
    ParamSpec("LNDMC_TRIG_TIME", 1.0, REAL32, 0.1, 10.0,
              "land detector: ground contact, maybe-landed and landed each hold a third of this [s]"),
    ParamSpec("MPC_ACC_HOR", 3.0, REAL32, 0.5, 15.0, "horizontal acceleration limit of hold [m/s^2]"),
    ParamSpec("MPC_ACC_UP_MAX", 4.0, REAL32, 1.0, 15.0, "vertical acceleration limit of hold [m/s^2]"),
    ParamSpec("MPC_LAND_SPEED", 0.7, REAL32, 0.2, 10.0, "descent speed in LAND [m/s]"),
    ParamSpec("MPC_MANTHR_MIN", 0.08, REAL32, 0.0, 1.0,
              "minimum thrust without climb-rate control; landed needs thrust <= it + 0.01 (OFFBOARD)"),
    ParamSpec("MPC_THR_MIN", 0.12, REAL32, 0.05, 0.5,
              "minimum thrust with climb-rate control; landed needs thrust <= it + 10 % up to hover"),
    ParamSpec("MPC_THR_HOVER", _V.hover_thrust, REAL32, 0.1, 0.8,
              "hover thrust the vehicle believes (m g / f_max of the nominal airframe); "
              "informational, follows SIM_MASS/SIM_THRUST_MAX unless set"),
    ParamSpec("MPC_XY_P", 0.95, REAL32, 0.0, 2.0, "horizontal position gain of hold [1/s]"),
    ParamSpec("MPC_XY_VEL_P_ACC", 1.8, REAL32, 1.2, 5.0, "horizontal velocity gain of hold [1/s]"),
    ParamSpec("MPC_Z_P", 1.0, REAL32, 0.1, 1.5, "vertical position gain of hold and land [1/s]"),
    ParamSpec("MPC_Z_VEL_P_ACC", 4.0, REAL32, 2.0, 15.0, "vertical velocity gain of hold and land [1/s]"),
    ParamSpec("SIM_ATT_ACCEL", 0.0, REAL32, 0.0, 1000.0,
              "roll and pitch acceleration limit of the square-root attitude response model [rad/s^2]; "
              "0 = none (docs/identification.md)"),
    ParamSpec("SIM_ATT_RATE_DLY", 0.0, REAL32, 0.0, 0.5,
              "> 0: the attitude response is a P loop (1/SIM_ATT_TC) around a rate loop acting this late [s] "
              "(--attitude-response px4-cascade, docs/paper-notes.md B8); 0 = the other models"),
    ParamSpec("SIM_ATT_RATE_FF", 1, INT32, 0, 1,
              "1: the setpoint's body rates feed the attitude response model forward; 0: ignored (PX4)"),
    ParamSpec("SIM_ATT_TC", 0.0, REAL32, 0.0, 1.0,
              "attitude response time constant [s] ahead of eq. (3) (PX4: 1/MC_ROLL_P = 0.154 s with "
              "--attitude-response px4); 0 = the paper's loop"),
) + SIM_SPECS, key=lambda s: s.name))
assert all(len(s.name) <= 16 for s in PX4_SPECS)


class ParamError(ValueError):
    """A parameter value or name was refused (the message says why)."""


def float32(value: float) -> float:
    """Round a float to the nearest IEEE single (what PARAM_VALUE carries)."""
    import struct

    return struct.unpack("<f", struct.pack("<f", value))[0]


class ParamTable:
    """Current parameter values with validation.

    The physical groups are validated by building the dataclasses they feed
    (:meth:`vehicle_params`, :meth:`onboard_gains`), so a set that would make
    them invalid is refused and nothing changes.
    """

    def __init__(self, specs: tuple[ParamSpec, ...] = SPECS, hover_param: str = "MOT_THST_HOVER") -> None:
        self._specs = specs
        self._by_name: dict[str, ParamSpec] = {s.name: s for s in specs}
        self._names = tuple(s.name for s in specs)
        self._index = {n: i for i, n in enumerate(self._names)}
        self.hover_param = hover_param
        self._values: dict[str, float] = {s.name: self._coerce(s, s.default) for s in specs}
        self._hover_explicit = False
        self.version = 0  # bumped on every accepted change

    # -- reading ---------------------------------------------------------
    def names(self) -> tuple[str, ...]:
        """All parameter names in index order."""
        return self._names

    def __len__(self) -> int:
        return len(self._specs)

    def __contains__(self, name: object) -> bool:
        return name in self._by_name

    def get(self, name: str) -> float:
        """Current value (KeyError if unknown)."""
        return self._values[name]

    def index(self, name: str) -> int:
        """Position of ``name`` in the table."""
        return self._index[name]

    def spec(self, name: str) -> ParamSpec:
        """The specification of a parameter (KeyError if unknown)."""
        return self._by_name[name]

    def vehicle_params(self, values: dict[str, float] | None = None) -> VehicleParams:
        """The nominal airframe the vehicle believes (SIM_* values)."""
        v = self._values if values is None else values
        kwargs = {field: float(v[p]) for p, field in VEHICLE_FIELDS.items()}
        return VehicleParams(max_torque_nm=tuple(float(v[p]) for p in TORQUE_PARAMS), **kwargs)

    def plant_params(self) -> VehicleParams:
        """The true airframe (nominal with SIM_MASS_ERR applied)."""
        return self.vehicle_params().with_mass_error(self._values["SIM_MASS_ERR"])

    def measurement_params(self, values: dict[str, float] | None = None) -> MeasurementParams | None:
        """The measurement model's settings (sitl_vehicle.sensors), None while SIM_GPS1_ENABLE is 0."""
        v = self._values if values is None else values
        if ENABLE_PARAM not in v or not v[ENABLE_PARAM]:
            return None
        return params_from_values(v.__getitem__)

    def onboard_gains(self, values: dict[str, float] | None = None) -> OnboardGains:
        """Gains of the onboard attitude loop (SIM_ATT_* values)."""
        v = self._values if values is None else values
        kwargs: dict = {field: float(v[p]) for p, field in GAIN_FIELDS.items() if field != "reference"}
        return OnboardGains(reference=REFERENCE_MODES[int(v["SIM_ATT_REF"])], **kwargs)

    # -- writing ---------------------------------------------------------
    @staticmethod
    def _coerce(spec: ParamSpec, value: float) -> float:
        if spec.ptype == REAL32:
            return float32(float(value))
        lo, hi = _INT_LIMITS[spec.ptype]
        return float(min(max(int(round(value)), lo), hi))

    def set(self, name: str, value: float) -> float:
        """Set a parameter; returns the stored value.

        Raises
        ------
        ParamError
            Unknown name, non-finite value, out of range, or a value that
            makes the airframe or gains invalid.  Nothing changes then.
        """
        spec = self._by_name.get(name)
        if spec is None:
            raise ParamError(f"unknown parameter {name}")
        try:
            value = float(value)
        except (TypeError, ValueError):
            raise ParamError(f"{name}: not a number: {value!r}") from None
        if not math.isfinite(value):
            raise ParamError(f"{name}: value must be finite, got {value}")
        if not (spec.lo <= value <= spec.hi):
            raise ParamError(f"{name}: {value:g} outside [{spec.lo:g}, {spec.hi:g}]")
        stored = self._coerce(spec, value)
        trial = dict(self._values)
        trial[name] = stored
        try:
            if name in VEHICLE_FIELDS or name in TORQUE_PARAMS:
                params = self.vehicle_params(trial)
                if not self._hover_explicit:
                    spec_h = self._by_name[self.hover_param]
                    trial[self.hover_param] = float32(min(max(params.hover_thrust, spec_h.lo), spec_h.hi))
            elif name in GAIN_FIELDS:
                self.onboard_gains(trial)
            elif name == "SIM_MASS_ERR":
                self.vehicle_params(trial).with_mass_error(stored)
            elif name == ENABLE_PARAM or name in PARAM_FIELDS or name in BIAS_PARAMS:
                trial_on = dict(trial, **{ENABLE_PARAM: 1.0})
                self.measurement_params(trial_on)
        except ValueError as exc:
            raise ParamError(f"{name}: {exc}") from None
        if name == self.hover_param:
            self._hover_explicit = True
        self._values = trial
        self.version += 1
        return stored

    def set_many(self, items: Iterable[tuple[str, float]]) -> None:
        """Set several parameters in order (stops at the first error)."""
        for name, value in items:
            self.set(name, value)


def measurement_params(overrides: Iterable[tuple[str, float | str]] = ()) -> MeasurementParams:
    """The measurement model's settings: its defaults with ``overrides`` (SITL parameter name, value).

    Each value is checked as PARAM_SET would check it (name, number, range).

    Raises
    ------
    ParamError
        Unknown name (or SIM_GPS1_ENABLE, which is implied), not a number, out of range.
    """
    table = ParamTable(MEASUREMENT_SPECS, hover_param=ENABLE_PARAM)
    table.set(ENABLE_PARAM, 1)
    for name, value in overrides:
        if name == ENABLE_PARAM or name not in table:
            known = ", ".join(sorted(n for n in table.names() if n != ENABLE_PARAM))
            raise ParamError(f"unknown measurement parameter {name!r} (known: {known})")
        table.set(name, value)
    params = table.measurement_params()
    assert params is not None
    return params
