"""The autopilot profiles are data on one class: each table row gives what the per-profile methods gave.

The references below are the formulas of ``gcs/flight/autopilot.py`` before the profiles became tables
(ArduPilot: level thrust, all three body rates, the whole custom_mode in param2; PX4: thrust divided by
the tilt, the yaw rate only, main and sub mode in param2 and param3), and the pre-flight parameter rows
are checked against a vehicle stand-in that answers PARAM_REQUEST_READ and PARAM_SET.
"""

from __future__ import annotations

import dataclasses
import itertools
import math

import pytest

from gcs.control.attitude import euler_rates_to_body_rates, quaternion_from_euler
from gcs.flight.autopilot import (
    GUID_OPTIONS_THRUST,
    PROFILES,
    ArduPilotProfile,
    AutopilotProfile,
    ParamRequirement,
    Px4Profile,
    profile_for,
)
from gcs.flight.mission import FlightAborted, FlightConfig, ensure_param, param_permissions, preflight_requirements
from gcs.protocol.feed_forward import arducopter_flown_rates, arducopter_rates_to_send
from gcs.protocol.modes import px4_custom_mode

pytestmark = pytest.mark.unit

G = 9.80665
ANGLES = (-0.6, -0.2, 0.0, 0.3, 1.2, 1.45)
NU_Z = (-15.0, -3.0, 0.0, 2.5, 9.0, 12.0)


def _ardupilot_thrust(nu_z: float, roll: float, pitch: float, hover: float) -> float:
    return min(max(hover * (G - nu_z) / G, 0.0), 1.0)


def _px4_thrust(nu_z: float, roll: float, pitch: float, hover: float) -> float:
    tilt = max(math.cos(roll) * math.cos(pitch), 0.2)
    return min(max(hover * (G - nu_z) / (G * tilt), 0.0), 1.0)


def test_profiles_are_one_class_with_no_overridden_methods() -> None:
    for cls in (ArduPilotProfile, Px4Profile):
        assert issubclass(cls, AutopilotProfile)
        own = {name for name, value in vars(cls).items() if callable(value) and not name.startswith("__")}
        assert not own, f"{cls.__name__} overrides {own}: the difference should be data"
    assert set(PROFILES) == {"ardupilot", "px4"}
    assert isinstance(PROFILES["ardupilot"], ArduPilotProfile) and isinstance(PROFILES["px4"], Px4Profile)


@pytest.mark.parametrize(("name", "reference"), [("ardupilot", _ardupilot_thrust), ("px4", _px4_thrust)])
def test_thrust_mapping(name: str, reference) -> None:  # noqa: ANN001
    profile = PROFILES[name]
    for nu_z, roll, pitch in itertools.product(NU_Z, ANGLES, ANGLES):
        for hover in (0.3, 0.5, 0.7):
            assert profile.normalised_thrust(nu_z, roll, pitch, hover, G) == pytest.approx(
                reference(nu_z, roll, pitch, hover), abs=1e-12)


def test_rate_feed_forward_and_typemask() -> None:
    for roll, pitch, yaw in itertools.product(ANGLES, ANGLES, (0.0, 0.5, -2.0)):
        rates = (0.3, -0.2, 0.7)
        mask, fields = PROFILES["ardupilot"].setpoint_fields(roll, pitch, yaw, rates)
        assert mask == 0
        # what ArduCopter's input_quaternion flies (it turns the fields by the attitude) is H rho'
        flown = arducopter_flown_rates(quaternion_from_euler(roll, pitch, yaw), fields)
        assert flown == pytest.approx(euler_rates_to_body_rates(roll, pitch, rates), abs=1e-12)
        if roll == pitch == yaw == 0.0:
            assert fields == pytest.approx(euler_rates_to_body_rates(0.0, 0.0, rates), abs=1e-12)
        mask, fields = PROFILES["px4"].setpoint_fields(roll, pitch, yaw, rates)
        assert mask == 3 and tuple(fields) == (0.0, 0.0, 0.7)


def test_arducopter_turns_the_rates_by_the_attitude() -> None:
    """q omega q*: at 90 deg of heading a body roll rate is read as a pitch rate (AC_AttitudeControl)."""
    q = quaternion_from_euler(0.0, 0.0, math.pi / 2)
    assert arducopter_flown_rates(q, (0.1, 0.0, 0.0)) == pytest.approx((0.0, 0.1, 0.0), abs=1e-15)
    q = quaternion_from_euler(0.3, -0.2, 1.1)
    v = (0.1, -0.4, 0.25)
    assert arducopter_rates_to_send(q, arducopter_flown_rates(q, v)) == pytest.approx(v, abs=1e-15)


def test_mode_tables() -> None:
    ap, px4 = PROFILES["ardupilot"], PROFILES["px4"]
    assert ap.set_mode_params(20) == (1.0, 20.0) and ap.set_mode_params(9) == (1.0, 9.0)
    assert px4.set_mode_params(px4_custom_mode(6)) == (1.0, 6.0, 0.0)
    assert px4.set_mode_params(px4.land_mode_number) == (1.0, 4.0, 6.0)
    assert [m for m in range(30) if ap.in_attitude_mode(m)] == [4, 20]
    for main, sub in itertools.product(range(9), range(9)):
        assert px4.in_attitude_mode(px4_custom_mode(main, sub)) == (main == 6)
    assert ap.mode_number("guided_nogps") == 20 and ap.mode_name(9) == "LAND" and ap.mode_name(99) == "MODE99"
    assert px4.mode_number("offboard") == px4.attitude_mode_number and px4.mode_name(px4_custom_mode(4, 3)) == "LOITER"
    with pytest.raises(ValueError, match="no mode"):
        px4.mode_number("GUIDED")


def test_parameter_names_and_profile_choice() -> None:
    ap, px4 = PROFILES["ardupilot"], PROFILES["px4"]
    assert (ap.hover_param, ap.setpoint_timeout_param, ap.default_setpoint_timeout_s) == (
        "MOT_THST_HOVER", "GUID_TIMEOUT", 3.0)
    assert (px4.hover_param, px4.setpoint_timeout_param, px4.default_setpoint_timeout_s) == (
        "MPC_THR_HOVER", "COM_OF_LOSS_T", 1.0)
    assert [r.name for r in ap.preflight_params] == ["GUID_OPTIONS"] and px4.preflight_params == ()
    assert not ap.stream_before_mode and px4.stream_before_mode and px4.stream_before_mode_s == 1.5
    assert profile_for("auto", 3) is ap and profile_for("auto", 12) is px4 and profile_for("px4") is px4
    with pytest.raises(ValueError, match="auto-detect"):
        profile_for("auto", 8)
    with pytest.raises(ValueError, match="unknown rate feed-forward"):
        dataclasses.replace(ap, rate_feed_forward="none")


def test_every_preflight_switch_has_a_permission() -> None:
    config = FlightConfig()
    known = param_permissions(config)
    for profile in PROFILES.values():
        assert preflight_requirements(profile, config) == profile.preflight_params
        for requirement in (*preflight_requirements(profile, config), *profile.failsafe_params):
            assert requirement.switch in known, (profile.name, requirement.name)
    assert param_permissions(FlightConfig(set_thrust_option=False)) == {"thrust_option": False, "failsafe": True}
    assert param_permissions(FlightConfig(set_failsafe=False))["failsafe"] is False


def test_failsafe_rows_land_the_vehicle_and_keep_what_already_does() -> None:
    """ArduCopter FS_GCS_ENABLE: 0 (its default) leaves the vehicle airborne; 5 Land is set; the RTL, SmartRTL and
    brake-or-land choices land too and are kept.  PX4 NAV_DLL_ACT 0 (default) is off, 3 Land set, 2 Return kept;
    COM_OBL_RC_ACT 0 (Position: holds without RC) becomes 4 Land, 3 Return kept."""
    ap, px4 = PROFILES["ardupilot"], PROFILES["px4"]
    (fs_gcs,) = ap.failsafe_params
    assert fs_gcs.name == "FS_GCS_ENABLE" and not fs_gcs.satisfied(0.0) and fs_gcs.wanted(0.0) == 5.0
    assert all(fs_gcs.satisfied(v) for v in (1.0, 3.0, 4.0, 5.0, 6.0, 7.0)) and not fs_gcs.satisfied(2.0)
    dll, obl = px4.failsafe_params
    assert (dll.name, obl.name) == ("NAV_DLL_ACT", "COM_OBL_RC_ACT")
    assert not dll.satisfied(0.0) and not dll.satisfied(1.0) and dll.satisfied(2.0) and dll.wanted(0.0) == 3.0
    assert not obl.satisfied(0.0) and not obl.satisfied(5.0) and obl.satisfied(3.0) and obl.wanted(0.0) == 4.0
    assert ap.failsafe_timeout_params == ("FS_GCS_TIMEOUT",)
    assert px4.failsafe_timeout_params == ("COM_DL_LOSS_T", "COM_OF_LOSS_T")
    assert ap.in_land_mode(9) and not ap.in_land_mode(20)
    assert px4.in_land_mode(px4.land_mode_number) and not px4.in_land_mode(dict(px4.modes)["LOITER"])


def test_param_requirement_bits_and_values() -> None:
    req = GUID_OPTIONS_THRUST
    assert not req.satisfied(0.0) and req.satisfied(8.0) and req.satisfied(9.0) and not req.satisfied(7.0)
    assert req.wanted(5.0) == 13 and req.echo_matches(13.0, 13) and not req.echo_matches(12.0, 13)
    assert req.refusal(0.0) == ("GUID_OPTIONS=0: thrust would mean a climb rate, not eq. (2) thrust; "
                                "set bit 8 or run without --no-set-thrust-option")
    timeout = ParamRequirement("FS_X_TIMEOUT", "failsafe after 5 s", "no failsafe", "x", "--no-x", value=5.0)
    assert timeout.satisfied(5.0) and not timeout.satisfied(3.0) and timeout.wanted(3.0) == 5.0
    assert timeout.show(5.0) == "5" and "set it to 5 or run without --no-x" in timeout.refusal(3.0)
    with pytest.raises(ValueError, match="exactly one"):
        ParamRequirement("P", "", "", "x", "--no-x")
    with pytest.raises(ValueError, match="exactly one"):
        ParamRequirement("P", "", "", "x", "--no-x", bits=1, value=1.0)


class _Params:
    """The parameter side of a VehicleClient: PARAM_REQUEST_READ and PARAM_SET against a dict."""

    def __init__(self, values: dict[str, float], echo_offset: float = 0.0) -> None:
        self.values = dict(values)
        self.echo_offset = echo_offset
        self.sets: list[tuple[str, float]] = []

    def get_param(self, name: str) -> float | None:
        return self.values.get(name)

    def set_param(self, name: str, value: float) -> float | None:
        self.sets.append((name, value))
        self.values[name] = float(value) + self.echo_offset
        return self.values[name]


def test_ensure_param_sets_refuses_or_leaves_alone(capsys) -> None:  # noqa: ANN001 - pytest fixture
    config = FlightConfig(quiet=False)
    vehicle = _Params({"GUID_OPTIONS": 1.0})
    ensure_param(vehicle, GUID_OPTIONS_THRUST, True, config)  # type: ignore[arg-type]
    assert vehicle.sets == [("GUID_OPTIONS", 9)]
    assert "gcs: set GUID_OPTIONS 1 -> 9 (thrust as thrust)" in capsys.readouterr().err
    ensure_param(vehicle, GUID_OPTIONS_THRUST, False, config)  # type: ignore[arg-type] - already set
    assert len(vehicle.sets) == 1
    with pytest.raises(FlightAborted, match=r"GUID_OPTIONS=0: thrust would mean a climb rate"):
        ensure_param(_Params({"GUID_OPTIONS": 0.0}), GUID_OPTIONS_THRUST, False, config)  # type: ignore[arg-type]
    with pytest.raises(FlightAborted, match=r"^vehicle did not answer PARAM_REQUEST_READ GUID_OPTIONS$"):
        ensure_param(_Params({}), GUID_OPTIONS_THRUST, True, config)  # type: ignore[arg-type]
    with pytest.raises(FlightAborted, match=r"^could not set GUID_OPTIONS=8 \(vehicle answered 9.0\)$"):
        ensure_param(_Params({"GUID_OPTIONS": 0.0}, 1.0), GUID_OPTIONS_THRUST, True, config)  # type: ignore[arg-type]

