"""The real-time ground station: fly the Section 5 mission over MAVLink.

Sequence: wait for the vehicle, pick the autopilot profile (from the
HEARTBEAT or ``--autopilot``), request the telemetry streams, make thrust
mean eq. (2) (ArduPilot: GUID_OPTIONS bit 3), read the hover thrust, switch
to the attitude mode and arm (PX4: arm, stream idle setpoints for more than
a second, then OFFBOARD, streaming while waiting for it), then run
:class:`gcs.control.controller.GroundController` in a fixed-rate loop locked to the
monotonic clock (late ticks are counted, missed slots skipped, the schedule
never drifts), send SET_ATTITUDE_TARGET each tick, land, disarm, and write
summary.json, timeseries.csv, flight.tlog and the figures.
"""

from __future__ import annotations

import gc
import math
import signal
import sys
import threading
import time
from collections import deque
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

import link.rtmode as rtmode
from gcs.control.attitude import quaternion_from_euler
from gcs.control.controller import (
    HORIZON_DEADBAND_S,
    AttitudeCommand,
    ControllerConfig,
    ControllerStep,
    GroundController,
)
from gcs.control.echo_delay import EchoDelayEstimator, echo_summary
from gcs.control.robust import VehicleModel, model_mismatch, robust_controller, vehicle_model_for
from gcs.control.stability import check_sampled_predictor
from gcs.control.trajectory import LemniscateMission
from gcs.flight.attach import AttachMission, attach_mission, coast, is_airborne, metrics_window
from gcs.flight.autopilot import AutopilotProfile, ParamRequirement, profile_for
from gcs.flight.link_loss import LINK_LOSS_ACTIONS, after_link_loss, autopilot_on_ground, resting_on_ground
from gcs.flight.live import start_live
from gcs.flight.mavlink_client import ConnectionFailed, VehicleClient, mavlink, wait_any_readable
from gcs.flight.stream_watch import FAIL, REASSERT, WATCHED_STREAMS, StreamRateWatch
from gcs.protocol.setpoints import IDLE_THRUST, SPOOL_THRUST
from gcs.report.metrics import COLUMNS, FailureCriterion, check_failure, compute_metrics
from gcs.report.results import write_figures, write_json, write_series

FLIGHT_COLUMNS = (*COLUMNS, "lateness_ms", "telemetry_age_ms", "thrust", "t_meas")
#: Fast streams the controller does not read (switched off with ``stop_unused_streams``).
UNUSED_FAST_STREAMS = (mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION, mavlink.MAVLINK_MSG_ID_ATTITUDE_TARGET)
CRASH_TILT_DEG = 80.0
#: How often the failure criterion is checked in flight [s] (with --on-failure land).
FAILURE_CHECK_S = 0.1
#: The columns of the in-flight failure check's rows (:func:`gcs.report.metrics.check_failure`).
FAILURE_WATCH_COLUMNS = ("t", "x", "y", "z", "x_d", "y_d", "z_d", "tilt_deg")


class FlightAborted(RuntimeError):
    """Pre-flight check failed or the vehicle refused; the message says why."""


@dataclass(frozen=True)
class FlightConfig:
    """Settings of one real-time flight.

    Attributes
    ----------
    connect : str
        pymavlink connection string of the vehicle (or of the link in front of it).
    autopilot : str
        ``auto`` (from HEARTBEAT: 3 ArduPilot, 12 PX4), ``ardupilot``, ``px4``.
    controller : ControllerConfig
        Scheme, tau, gains; yaw travels as the heading psi_d(t + tau).
    duration_s : float
        Mission length [s].
    rate_hz : float
        Ground loop rate [Hz].
    stream_rate_hz : float
        Requested ATTITUDE and LOCAL_POSITION_NED rate [Hz].
    telemetry_timeout_s : float
        Telemetry older than this ends the flight ("link lost") [s].
    connect_timeout_s : float
        How long to wait for the vehicle's first HEARTBEAT [s].
    hover_thrust : float or None
        Normalised hover thrust; None reads the autopilot's parameter.
    set_thrust_option : bool
        Set GUID_OPTIONS bit 3 when missing (else refuse to fly).
    measure_delay : bool
        Beyond the paper: set the predictor horizon to the TIMESYNC round trip
        (uplink + downlink) and follow it during the flight.
    robust : bool
        Beyond the paper (``--robust``, docs/robust.md): the controller becomes
        :func:`gcs.control.robust.robust_controller` of the detected autopilot's model (bias and
        drag estimated, its attitude lag predicted, horizon = measured round trip + its latency);
        implies ``measure_delay``.
    identify_attitude_lag : bool
        Beyond the paper: fit the autopilot's first-order roll/pitch lag to
        ATTITUDE against the commands over ``identify_window_s`` (mission
        time) and from then on predict and lead it.  The fit is reported
        in any case.
    out : Path
    quiet : bool
    on_attach : str
        What to do when the vehicle is already armed in the attitude mode and
        airborne (a restarted ground station): ``hold`` the current position
        or ``resume`` the lemniscate from it (:mod:`gcs.flight.attach`); neither arms
        nor takes off again.
    laps : int
        Lemniscate laps of the mission (``mission.end_s = 5 + 40 laps``).
    signing_key : bytes or None
        MAVLink 2 signing key; never written anywhere.
    label : str
        Prefix of this vehicle's progress messages (a fleet: ``"vehicle 3: "``); with one, the live
        progress line is shown only when it is empty.
    stop_unused_streams : bool
        Switch off ATTITUDE_QUATERNION and ATTITUDE_TARGET (SET_MESSAGE_INTERVAL -1), which the controller
        does not read; a fleet does, to save the one ground loop their decoding.
    link_loss_wait_s : float
        After the telemetry timeout, how long the ground station stays, keeping the link alive, for the
        vehicle to answer again [s] (:mod:`gcs.flight.link_loss`).
    on_link_loss : str
        When it answers: ``land`` (default) it, ``hold`` position or ``resume`` the lemniscate (re-attach).
    on_failure : str
        When the flight meets ``failure_criterion`` in flight (checked every 0.1 s on the last seconds;
        the geofence part only after the flight): ``land`` (default) ends the mission there and hands the
        vehicle to LAND, ``continue`` flies on and only reports it.
    landing_timeout_s : float
        How long a landing after a link loss may take before the ground station gives up watching [s].
    set_failsafe : bool
        Set the autopilot's own link-loss failsafe to land before take-off (else refuse to fly without it).
    restore_failsafe : bool
        Put the failsafe parameters back to their previous values after landing.
    min_stream_rate_hz : float or None
        Floor of the ATTITUDE and LOCAL_POSITION_NED rates in flight [Hz]; None: half ``stream_rate_hz``.
        Below it the ground re-asserts SET_MESSAGE_INTERVAL; still below it ``stream_rate_grace_s`` later
        it ends the mission and lands (:mod:`gcs.flight.stream_watch`).
    stream_rate_grace_s : float
        How long the rates may stay below the floor after the first re-assertion [s].
    failure_criterion : FailureCriterion
        When the flight counts as failed (docs/paper-notes.md C12), judged on the time series after the
        flight exactly as the offline simulator judges its runs; its tilt limit defaults to the
        controller's ``limits.max_tilt_rad``.
    live_port : int or None
        Serve the read-only live page on 127.0.0.1:PORT (0: any free port) during the flight
        (:mod:`gcs.flight.live`); None: no page.
    """

    connect: str = "udpout:127.0.0.1:14550"
    autopilot: str = "auto"
    controller: ControllerConfig = field(default_factory=lambda: ControllerConfig(yaw_mode="desired"))
    mission: LemniscateMission = field(default_factory=LemniscateMission)
    duration_s: float = 50.0
    rate_hz: float = 100.0
    stream_rate_hz: float = 100.0
    telemetry_timeout_s: float = 1.5
    connect_timeout_s: float = 15.0
    hover_thrust: float | None = None
    set_thrust_option: bool = True
    measure_delay: bool = False
    robust: bool = False
    identify_attitude_lag: bool = False
    identify_window_s: tuple[float, float] = (5.0, 12.0)
    out: Path = Path("runs/fly")
    quiet: bool = False
    on_attach: str = "hold"
    laps: int = 1
    signing_key: bytes | None = field(default=None, repr=False)
    label: str = ""
    stop_unused_streams: bool = False
    link_loss_wait_s: float = 120.0
    on_link_loss: str = "land"
    on_failure: str = "land"
    landing_timeout_s: float = 90.0
    set_failsafe: bool = True
    restore_failsafe: bool = False
    min_stream_rate_hz: float | None = None
    stream_rate_grace_s: float = 3.0
    failure_criterion: FailureCriterion = field(default_factory=FailureCriterion)
    live_port: int | None = None

    def __post_init__(self) -> None:
        StreamRateWatch(self.stream_rate_hz, self.min_stream_rate_hz, self.stream_rate_grace_s)  # (checks them)
        if self.on_failure not in ("land", "continue"):
            raise ValueError(f"unknown --on-failure {self.on_failure!r}; choose land or continue")
        if self.on_link_loss not in LINK_LOSS_ACTIONS:
            raise ValueError(f"unknown --on-link-loss {self.on_link_loss!r}; "
                             f"choose one of {', '.join(LINK_LOSS_ACTIONS)}")
        if not (self.link_loss_wait_s >= 0 and math.isfinite(self.link_loss_wait_s)):
            raise ValueError(f"--link-loss-wait must be a finite number of seconds >= 0, "
                             f"got {self.link_loss_wait_s}")
        if not (self.rate_hz > 0 and math.isfinite(self.rate_hz)):
            raise ValueError(f"loop rate must be a positive number of Hz, got {self.rate_hz}")
        if self.controller.uses_predictor:  # Lemma 3 holds (ControllerConfig); now at this loop's period
            check_sampled_predictor(self.controller.tau, self.controller.resolved_predictor_gains, 1.0 / self.rate_hz)


def _say(config: FlightConfig, text: str) -> None:
    if not config.quiet:
        print(f"gcs: {config.label}{text}", file=sys.stderr, flush=True)


def preflight(client: VehicleClient, config: FlightConfig):  # noqa: ANN201 - returns (profile, hover)
    """Connect, identify, configure and check the vehicle before take-off.

    Parameters
    ----------
    client : VehicleClient
        The vehicle's connection (not yet waited on).
    config : FlightConfig

    Returns
    -------
    profile : AutopilotProfile
        The autopilot's profile (from ``--autopilot`` or its HEARTBEAT).
    hover : float
        Normalised hover thrust (0..1).

    Raises
    ------
    FlightAborted
        A check failed; the message says which and why.
    """
    profile = identify_autopilot(client, config)
    request_streams(client, config)
    may_set = param_permissions(config)
    for requirement in preflight_requirements(profile, config):
        ensure_param(client, requirement, may_set[requirement.switch], config)
    hover = hover_thrust(client, profile, config)
    check_setpoint_timeout(client, profile, config)
    wait_position_estimate(client)
    refuse_flying_in_another_mode(client, profile)
    measure_round_trip(client, config)
    return profile, hover


def identify_autopilot(client: VehicleClient, config: FlightConfig) -> AutopilotProfile:
    """Wait for the first HEARTBEAT and pick the profile; refuse a profile the HEARTBEAT contradicts.

    Parameters
    ----------
    client : VehicleClient
    config : FlightConfig
        ``autopilot`` and ``connect_timeout_s`` [s] are read.

    Returns
    -------
    AutopilotProfile
    """
    client.wait_vehicle(config.connect_timeout_s)
    tel = client.telemetry
    try:
        profile = profile_for(config.autopilot, tel.autopilot)
    except ValueError as exc:
        raise FlightAborted(str(exc)) from None
    if tel.autopilot != profile.autopilot_id:
        raise FlightAborted(
            f"--autopilot {profile.name} but the vehicle's HEARTBEAT says autopilot {tel.autopilot} "
            f"({profile.name} is {profile.autopilot_id}): its modes and thrust would mean something else"
        )
    _say(
        config,
        f"vehicle sysid {client.target_system} autopilot {profile.name} mode "
        f"{profile.mode_name(tel.custom_mode or 0)} {'armed' if tel.armed else 'disarmed'}",
    )
    return profile


#: EXTENDED_SYS_STATE's rate asked for [Hz] (touchdown is read from its landed state).
LANDED_STATE_RATE_HZ = 4.0
#: Message ids of the watched streams.
STREAM_IDS = {"ATTITUDE": mavlink.MAVLINK_MSG_ID_ATTITUDE,
              "LOCAL_POSITION_NED": mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED}


def request_streams(client: VehicleClient, config: FlightConfig) -> None:
    """ATTITUDE and LOCAL_POSITION_NED at ``stream_rate_hz`` [Hz]; the unused fast streams off for a fleet.

    A refusal is a warning, not an abort (the streams may already run at a usable rate).
    """
    for msg_id in (STREAM_IDS[name] for name in WATCHED_STREAMS):
        result = client.set_message_interval(msg_id, config.stream_rate_hz)
        if result != mavlink.MAV_RESULT_ACCEPTED:
            _say(config, f"warning: SET_MESSAGE_INTERVAL({msg_id}) answered {result}")
    # the autopilot's land detector (landed state), for touchdown: its height estimate alone may not show it
    result = client.set_message_interval(mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, LANDED_STATE_RATE_HZ)
    if result != mavlink.MAV_RESULT_ACCEPTED:
        _say(config, f"warning: SET_MESSAGE_INTERVAL(EXTENDED_SYS_STATE) answered {result}")
    if config.stop_unused_streams:  # a fleet: every decoded message costs the one ground loop time
        for msg_id in UNUSED_FAST_STREAMS:
            result = client.command_long(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, (msg_id, -1.0))
            if result != mavlink.MAV_RESULT_ACCEPTED:
                _say(config, f"warning: SET_MESSAGE_INTERVAL({msg_id}, off) answered {result}")


def preflight_requirements(profile: AutopilotProfile, config: FlightConfig) -> tuple[ParamRequirement, ...]:
    """The parameter rows checked (and set if allowed) before arming.

    Today the profile's ``preflight_params`` table; rows whose value depends on the flight's settings
    (a failsafe timeout, say) are derived from the profile's rows here, e.g. with ``dataclasses.replace``.

    Parameters
    ----------
    profile : AutopilotProfile
    config : FlightConfig

    Returns
    -------
    tuple of ParamRequirement
    """
    return profile.preflight_params


def param_permissions(config: FlightConfig) -> dict[str, bool]:
    """Which :class:`ParamRequirement` switches allow the ground station to set a parameter itself.

    Parameters
    ----------
    config : FlightConfig

    Returns
    -------
    dict of str to bool
        ``ParamRequirement.switch`` -> may set it (``thrust_option``: ``set_thrust_option``;
        ``failsafe``: ``set_failsafe``).
    """
    return {"thrust_option": config.set_thrust_option, "failsafe": config.set_failsafe}


def ensure_param(client: VehicleClient, requirement: ParamRequirement, may_set: bool,
                 config: FlightConfig) -> tuple[float, float]:
    """Read one pre-flight parameter; set it if it misses the requirement and ``may_set``, else refuse.

    Parameters
    ----------
    client : VehicleClient
    requirement : ParamRequirement
        One row of the profile's ``preflight_params``.
    may_set : bool
        The ground station may write the parameter.
    config : FlightConfig
        (progress lines only)

    Returns
    -------
    (before, after) : tuple of float
        The value found and the value the vehicle holds now.

    Raises
    ------
    FlightAborted
        No answer to the read, the requirement unmet and not to be set, or the write not echoed.
    """
    name = requirement.name
    current = client.get_param(name)
    if current is None:
        raise FlightAborted(f"vehicle did not answer PARAM_REQUEST_READ {name}")
    if requirement.satisfied(current):
        return current, current
    if not may_set:
        raise FlightAborted(requirement.refusal(current))
    new = requirement.wanted(current)
    echoed = client.set_param(name, new)
    if echoed is None or not requirement.echo_matches(echoed, new):
        raise FlightAborted(f"could not set {name}={requirement.show(new)} (vehicle answered {echoed})")
    _say(config, f"set {name} {requirement.show(current)} -> {requirement.show(new)} ({requirement.purpose})")
    return current, echoed


def configure_failsafe(client: VehicleClient, profile: AutopilotProfile, config: FlightConfig) -> dict:
    """Make sure the autopilot lands by itself if this ground station goes silent; what it found and left.

    Every row of the profile's ``failsafe_params`` is read, set if it would not land and
    ``set_failsafe`` allows it (else the flight is refused, naming ``--no-set-failsafe``), and read back
    (the PARAM_VALUE echo); the failsafes' timeouts are read and reported.

    Returns
    -------
    dict
        ``{"params": {name: {"before": v, "after": v}}, "timeouts_s": {name: v}, "set_by_gcs": bool}``
        for summary.json (``failsafe``).
    """
    may_set = param_permissions(config)
    params: dict[str, dict[str, float]] = {}
    for requirement in profile.failsafe_params:
        before, after = ensure_param(client, requirement, may_set[requirement.switch], config)
        params[requirement.name] = {"before": before, "after": after}
    timeouts = {name: client.get_param(name) for name in profile.failsafe_timeout_params}
    shown = ", ".join(f"{n}={v['after']:g}" for n, v in params.items())
    waits = ", ".join(f"{n}={v:g} s" if v is not None else f"{n}=?" for n, v in timeouts.items())
    _say(config, f"link-loss failsafe: {shown} ({waits})")
    return {"params": params, "timeouts_s": timeouts,
            "set_by_gcs": any(v["before"] != v["after"] for v in params.values())}


def restore_failsafe(client: VehicleClient, failsafe: dict, config: FlightConfig) -> dict:
    """Put back the failsafe parameters this ground station changed; name -> the value the vehicle echoed."""
    restored = {}
    for name, values in failsafe.get("params", {}).items():
        if values["before"] != values["after"]:
            restored[name] = client.set_param(name, values["before"])
            _say(config, f"restored {name} {values['after']:g} -> {values['before']:g} (answered {restored[name]})")
    return restored


def hover_thrust(client: VehicleClient, profile: AutopilotProfile, config: FlightConfig) -> float:
    """The normalised hover thrust: ``config.hover_thrust``, else the autopilot's hover parameter.

    Returns
    -------
    float
        Hover thrust (0..1); a parameter outside (0.05, 0.95) or unanswered aborts the flight.
    """
    hover = config.hover_thrust
    if hover is None:
        hover = client.get_param(profile.hover_param)
        if hover is None or not (0.05 < hover < 0.95):
            raise FlightAborted(f"no usable {profile.hover_param} from the vehicle (got {hover}); pass --hover-thrust")
    return float(hover)


def check_setpoint_timeout(client: VehicleClient, profile: AutopilotProfile, config: FlightConfig) -> None:
    """Refuse a loop period longer than half the autopilot's setpoint timeout [s] (its default if unanswered)."""
    timeout_s = client.get_param(profile.setpoint_timeout_param) or profile.default_setpoint_timeout_s
    if 1.0 / config.rate_hz > 0.5 * timeout_s:
        raise FlightAborted(
            f"loop rate {config.rate_hz} Hz is too slow for the vehicle's setpoint timeout {timeout_s} s"
        )


def wait_position_estimate(client: VehicleClient, timeout_s: float = 5.0) -> None:
    """Read telemetry until ATTITUDE and LOCAL_POSITION_NED give a reduced state, at most ``timeout_s`` [s]."""
    tel = client.telemetry
    end = time.monotonic() + timeout_s
    while time.monotonic() < end and tel.reduced_state() is None:
        client.pump(0.05)
    if tel.reduced_state() is None:
        raise FlightAborted("no ATTITUDE and LOCAL_POSITION_NED telemetry within 5 s: no position estimate")


def refuse_flying_in_another_mode(client: VehicleClient, profile: AutopilotProfile) -> None:
    """Refuse a vehicle armed and airborne in a mode other than the attitude mode (someone else flies it)."""
    tel = client.telemetry
    if tel.armed and not profile.in_attitude_mode(tel.custom_mode or 0) and is_airborne(tel.position):
        raise FlightAborted(
            f"wrong mode: the vehicle is flying in {profile.mode_name(tel.custom_mode or 0)}; the ground station "
            f"takes over only in {profile.attitude_mode} (switch it there or land it first)"
        )


def measure_round_trip(client: VehicleClient, config: FlightConfig) -> None:
    """Ten TIMESYNCs through the link; say the round trip and warn if it is not the configured tau [s]."""
    for _ in range(10):  # round trip through the link before flying
        client.send_timesync()
        client.pump(0.1)
    rtt = client.measured_rtt()
    if rtt is None:
        _say(config, "warning: no TIMESYNC answers: the round trip is not measured")
        return
    tau = config.controller.tau
    if abs(rtt - tau) > max(0.005, 0.1 * tau):
        _say(
            config,
            f"warning: configured tau {tau * 1000:.1f} ms but the measured round trip is "
            f"{rtt * 1000:.1f} ms"
            + ("; using the measurement" if config.measure_delay else " (--measure-delay uses it)"),
        )
    else:
        _say(config, f"round trip {rtt * 1000:.1f} ms (tau {tau * 1000:.1f} ms)")


def _last_text(client: VehicleClient) -> str:
    """"; vehicle says: ..." with the vehicle's last STATUSTEXT, or ""."""
    texts = client.telemetry.statustexts
    return f"; vehicle says: {texts[-1][2]!r}" if texts else ""


def _idle_setpoint(client: VehicleClient, profile, thrust: float = IDLE_THRUST) -> None:  # noqa: ANN001
    """Level at the current heading, idle (zero) thrust or ``thrust``: what streams before the mission starts."""
    yaw = client.telemetry.attitude[2] if client.telemetry.attitude is not None else 0.0
    type_mask, rates = profile.setpoint_fields(0.0, 0.0, yaw, (0.0, 0.0, 0.0))
    client.send_attitude_target(quaternion_from_euler(0.0, 0.0, yaw), rates, thrust, type_mask)


def _stream_idle(client: VehicleClient, profile, config: FlightConfig, seconds: float,  # noqa: ANN001
                 until=None, thrust: float = IDLE_THRUST) -> bool:  # noqa: ANN001
    """Send level setpoints (idle thrust, or ``thrust``) at the loop rate for ``seconds`` or until ``until()``;
    True if it became true."""
    period = 1.0 / config.rate_hz
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        _idle_setpoint(client, profile, thrust)
        client.pump(period)
        if until is not None and until():
            return True
    return until is not None and until()


def _command_streaming(client: VehicleClient, profile, config: FlightConfig, command: int,  # noqa: ANN001
                       params: tuple[float, ...], timeout: float = 0.6, retries: int = 3) -> int:
    """COMMAND_LONG with MAVSDK's retries, streaming idle setpoints while the ACK travels (PX4 offboard)."""
    p = tuple(params) + (0.0,) * (7 - len(params))
    for attempt in range(retries + 1):
        sent = time.monotonic()
        client.send(client.conn.mav.command_long_encode(client.target_system or 1, client.target_component,
                                                        command, attempt, *p))
        while time.monotonic() - sent < timeout:
            _stream_idle(client, profile, config, 1.0 / config.rate_hz)
            result = client.ack_result(command, sent)
            if result is not None:
                return result
    raise ConnectionFailed(f"no COMMAND_ACK for command {command} after {retries + 1} tries")


def _arm_then_offboard(client: VehicleClient, profile, config: FlightConfig) -> None:  # noqa: ANN001
    """PX4: arm (in Hold), stream idle setpoints for more than a second, then OFFBOARD.

    Disarmed in OFFBOARD (PX4 returns to the last armable mode asked for when it disarms, so after a landing
    it shows OFFBOARD) PX4 refuses to arm without setpoints: switch to Hold first.
    """
    tel = client.telemetry
    mode = profile.attitude_mode_number
    if not tel.armed and tel.custom_mode is not None and profile.in_attitude_mode(tel.custom_mode):
        client.command_long(mavlink.MAV_CMD_DO_SET_MODE, profile.set_mode_params(profile.mode_number("LOITER")))
    result = client.command_long(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, (1.0,))
    if result != mavlink.MAV_RESULT_ACCEPTED:
        raise FlightAborted(
            f"vehicle refused to arm in {profile.mode_name(tel.custom_mode or 0)} (MAV_RESULT {result}): not armable"
            + _last_text(client)
        )
    _stream_idle(client, profile, config, profile.stream_before_mode_s)
    result = _command_streaming(client, profile, config, mavlink.MAV_CMD_DO_SET_MODE, profile.set_mode_params(mode))
    if result != mavlink.MAV_RESULT_ACCEPTED:
        raise FlightAborted(
            f"vehicle refused {profile.attitude_mode} (MAV_RESULT {result}) although setpoints streamed for "
            f"{profile.stream_before_mode_s:g} s at {config.rate_hz:g} Hz" + _last_text(client)
        )
    if not _stream_idle(client, profile, config, 3.0, until=lambda: tel.armed and profile.in_attitude_mode(
            tel.custom_mode or 0)):
        raise FlightAborted(
            f"HEARTBEAT does not show armed in {profile.attitude_mode} after the ACKs (mode "
            f"{profile.mode_name(tel.custom_mode or 0)}, {'armed' if tel.armed else 'disarmed'})"
        )
    _say(config, f"armed, then {profile.attitude_mode} after {profile.stream_before_mode_s:g} s of setpoints")


def set_mode_and_arm(client: VehicleClient, profile, config: FlightConfig) -> None:  # noqa: ANN001
    """Switch to the attitude mode and arm; wait until the HEARTBEAT shows both.

    ArduPilot: mode, then arm.  PX4: arm, stream, then OFFBOARD (:func:`_arm_then_offboard`).
    """
    if profile.stream_before_mode:
        _arm_then_offboard(client, profile, config)
        return
    tel = client.telemetry
    mode = profile.attitude_mode_number
    result = client.command_long(mavlink.MAV_CMD_DO_SET_MODE, profile.set_mode_params(mode))
    if result != mavlink.MAV_RESULT_ACCEPTED:
        raise FlightAborted(f"vehicle refused mode {profile.attitude_mode} (MAV_RESULT {result})" + _last_text(client))
    result = client.command_long(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, (1.0,))
    if result != mavlink.MAV_RESULT_ACCEPTED:
        raise FlightAborted(f"vehicle refused to arm (MAV_RESULT {result}): not armable" + _last_text(client))
    # armed from the ACK on, its setpoint timeout runs: idle setpoints until the (1 Hz) HEARTBEAT shows it,
    # so that a short GUID_TIMEOUT does not fire before the mission's first setpoint
    _stream_idle(client, profile, config, 3.0, until=lambda: tel.armed and tel.custom_mode == mode)
    if not (tel.armed and tel.custom_mode == mode):
        raise FlightAborted(f"HEARTBEAT does not show armed in {profile.attitude_mode} after the ACKs")
    _say(config, f"armed in {profile.attitude_mode}")


#: How long past the autopilot's own motor start (delay + spool-up) a landed-state report may take [s]
#: (EXTENDED_SYS_STATE at LANDED_STATE_RATE_HZ, plus the downlink).
MOTOR_START_SLACK_S = 1.0


def wait_for_motors(client: VehicleClient, profile, config: FlightConfig, spool_s: float) -> dict | None:  # noqa: ANN001
    """After arming, stream level setpoints at :data:`SPOOL_THRUST` until the motors give thrust.

    ArduCopter keeps its motors stopped for ARMING_DELAY_SEC after arming and then spools up for
    MOT_SPOOL_TIME before it applies any thrust (``profile.motor_start_delay_s``); a mission clock
    started at arming climbs its reference 2.5 s ahead of a vehicle held on the ground, and the thrust
    that error builds up throws it 0.3-0.4 m past the take-off (recorded flights and ArduPilot's own
    SITL).  Done when the autopilot's land detector reports the vehicle no longer landed
    (EXTENDED_SYS_STATE, ArduCopter clears land_complete once spooled up), or after the delay, the
    spool-up and :data:`MOTOR_START_SLACK_S` without such a report.

    Parameters
    ----------
    spool_s : float
        The spool-up time read from the vehicle (``profile.spool_param``) [s].

    Returns
    -------
    dict or None
        What was waited for (``summary.json`` ``motor_start``); None when the profile has no delay.
    """
    if profile.motor_start_delay_s <= 0.0:
        return None
    tel = client.telemetry
    start = time.monotonic()
    limit = profile.motor_start_delay_s + spool_s + MOTOR_START_SLACK_S
    # a report since the wait began that no longer says ON_GROUND (before any, its time is -inf)
    cleared = _stream_idle(client, profile, config, limit, thrust=SPOOL_THRUST, until=lambda: (
        tel.landed_state_time > start and tel.landed_state != mavlink.MAV_LANDED_STATE_ON_GROUND))
    waited = time.monotonic() - start
    how = ("the autopilot's land detector cleared" if cleared
           else "no landed-state report left ON_GROUND; starting after the autopilot's own delay")
    _say(config, f"motors running after {waited:.2f} s ({how}; motor start {profile.motor_start_delay_s:g} s "
                 f"+ {profile.spool_param} {spool_s:g} s)")
    return {"waited_s": round(waited, 3), "land_detector_cleared": cleared,
            "motor_start_delay_s": profile.motor_start_delay_s, "spool_s": spool_s}


def _spool_time(client: VehicleClient, profile) -> float:  # noqa: ANN001
    """The motors' spool-up time [s] the vehicle reports (``profile.spool_param``), else the profile's default
    (no such parameter, no answer, or a value outside 0-5 s)."""
    read = client.get_param(profile.spool_param, timeout=0.5, retries=1) if profile.spool_param else None
    return read if read is not None and math.isfinite(read) and 0.0 <= read <= 5.0 else profile.default_spool_s


def _loop_cpu_percent(start: tuple[float, float] | None, elapsed: float) -> float | None:
    """CPU used by this process during the mission loop, in % of one core."""
    if start is None or elapsed <= 0:
        return None
    return 100.0 * (time.process_time() - start[1]) / max(time.monotonic() - start[0], elapsed)


def _identify(rows: list[tuple], window: tuple[float, float], delay_s: float) -> dict | None:
    """Fit the attitude lag on the rows whose time lies in ``window`` (None if not excited)."""
    from gcs.control.identification import identify_attitude_lag

    if not rows:
        return None
    data = np.array(rows, dtype=float)
    data = data[np.all(np.isfinite(data), axis=1)]
    col = {n: i for i, n in enumerate(FLIGHT_COLUMNS)}
    t = data[:, col["t"]]
    m = (t >= window[0]) & (t <= window[1])
    try:
        est = identify_attitude_lag(
            t[m], data[m][:, [col["roll_cmd"], col["pitch_cmd"]]], data[m][:, [col["roll"], col["pitch"]]], delay_s
        )
    except (np.linalg.LinAlgError, ValueError):  # degenerate data: nothing to identify
        return None
    return None if est is None else est.as_dict()


def finish(client: VehicleClient, profile, config: FlightConfig, summary: dict) -> None:  # noqa: ANN001
    """After the mission: idle on the ground, or hand over to the autopilot's LAND mode if airborne."""
    tel = client.telemetry
    client.poll()
    on_ground = resting_on_ground(tel.position) or autopilot_on_ground(tel)
    if on_ground:  # (idle thrust in the air would drop the vehicle, whatever the HEARTBEAT says)
        for _ in range(5):
            client.send_attitude_target(quaternion_from_euler(0.0, 0.0, tel.attitude[2]), (0.0, 0.0, 0.0), 0.0)
            client.pump(0.02)
        summary["ended"] = "landed"
        return
    stale = time.monotonic() - tel.position_time > config.telemetry_timeout_s
    if stale and not summary.get("interrupted"):
        # the link is gone: stay, keep it alive, and see the vehicle onto the ground (gcs.flight.link_loss)
        outcome = after_link_loss(client, profile, config.on_link_loss, config.link_loss_wait_s,
                                  config.landing_timeout_s, say=lambda text: _say(config, text))
        _say(config, outcome.message)
        summary["link_loss"] = {"ended": outcome.ended, "message": outcome.message, "outage_s": outcome.outage_s,
                                "last_state": outcome.last_state, "on_link_loss": config.on_link_loss,
                                "wait_s": config.link_loss_wait_s}
        summary["ended"] = {"landed": "landed after link loss", "reattach": "back after link loss: re-attach",
                            "gone": "LAND requested (no telemetry)",
                            "airborne": "airborne after link loss"}[outcome.ended]
        return
    if stale or summary.get("interrupted"):
        # told to stop: ask for LAND a few times, wait for nothing
        why = "no telemetry" if stale else f"interrupted by {summary['interrupted']}"
        _say(config, f"{why}: requesting LAND without waiting for an answer")
        for _ in range(3):
            client.send_command(mavlink.MAV_CMD_DO_SET_MODE, profile.set_mode_params(profile.land_mode_number))
            client.pump(0.2)
        summary["ended"] = f"LAND requested ({why})"
        return
    _say(config, "mission over while airborne: switching to LAND")
    try:
        client.command_long(mavlink.MAV_CMD_DO_SET_MODE, profile.set_mode_params(profile.land_mode_number))
    except ConnectionFailed as exc:
        _say(config, f"warning: LAND not acknowledged: {exc}")
    end = time.monotonic() + 15.0
    while time.monotonic() < end and tel.armed:
        if time.monotonic() - tel.position_time > config.telemetry_timeout_s:
            break  # no telemetry: nothing to wait for
        client.pump(0.1)
        if tel.position is not None and tel.position[2] > -0.02 and abs(tel.position[5]) < 0.05:
            break
    summary["ended"] = "LAND mode"


class _StopRequest:
    """SIGINT/SIGTERM during a flight end the mission loop (then land or hand over), not the process."""

    def __init__(self) -> None:
        self.requested: str | None = None
        self._old: dict[int, object] = {}
        if threading.current_thread() is not threading.main_thread():
            return
        for signum in (signal.SIGINT, signal.SIGTERM):
            self._old[signum] = signal.signal(signum, self._handler)

    def _handler(self, signum: int, frame: object) -> None:
        if self.requested is not None:  # a second signal: stop now
            raise KeyboardInterrupt
        self.requested = signal.Signals(signum).name

    def restore(self) -> None:
        """Put the previous handlers back."""
        for signum, handler in self._old.items():
            signal.signal(signum, handler)
        self._old = {}


def read_series(path: Path) -> np.ndarray:
    """The time series written row by row during the flight (whole rows only)."""
    width = len(FLIGHT_COLUMNS)
    try:
        data = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
    except (OSError, ValueError):
        return np.empty((0, width))
    return data if data.shape[1:] == (width,) else np.empty((0, width))


def lap_rms(series: np.ndarray, mission: LemniscateMission, lap_s: float = 40.0) -> list[float]:
    """RMS position error of each whole lemniscate lap (``lap_s`` of eq. (17)) [m]."""
    if len(series) == 0 or mission.end_s <= mission.start_s:
        return []
    col = {n: i for i, n in enumerate(FLIGHT_COLUMNS)}
    t = series[:, col["t"]]
    err = np.linalg.norm(series[:, [col["x_d"], col["y_d"], col["z_d"]]] - series[:, [col["x"], col["y"], col["z"]]],
                         axis=1)
    out = []
    start = mission.start_s
    while start + lap_s <= mission.end_s + 1e-9 and start + lap_s <= t[-1]:
        m = (t >= start) & (t < start + lap_s)
        if m.any():
            out.append(float(np.sqrt(np.mean(err[m] ** 2))))
        start += lap_s
    return out


@contextmanager
def frozen_heap() -> Iterator[None]:
    """Around a mission loop: collect once and freeze what survives (``gc.freeze``).

    The cyclic garbage collector then scans only the objects the loop itself creates; without this its
    full passes over everything imported and set up before (matplotlib, pymavlink, numpy) took 10-25 ms
    and showed as late and skipped ticks (measured in a 10-vehicle fleet).
    """
    gc.collect()
    gc.freeze()
    try:
        yield
    finally:
        gc.unfreeze()


class TickClock:
    """A fixed-rate schedule on the monotonic clock: missed slots skipped (and counted), no drift.

    Parameters
    ----------
    rate_hz : float
        Loop rate [Hz]; tick n is due at ``t0 + n / rate_hz``.
    t0 : float
        Monotonic time of tick 0 [s].
    """

    def __init__(self, rate_hz: float, t0: float) -> None:
        self.period = 1.0 / rate_hz
        self.t0 = t0
        self.tick = 0
        self.skipped = 0

    def wait(self, clients: list[VehicleClient]) -> tuple[float, float]:
        """Read telemetry from every client until the next tick is due; return (now, scheduled)."""
        period = self.period
        scheduled = self.t0 + self.tick * period
        while True:
            for client in clients:
                client.poll()
            left = scheduled - time.monotonic()
            if left <= 0:
                break
            wait_any_readable(clients, left)
        now = time.monotonic()
        late = now - scheduled
        if late > period:  # missed slots: skip them, keep the grid
            missed = int(late / period)
            self.skipped += missed
            self.tick += missed
            scheduled = self.t0 + self.tick * period
        return now, scheduled  # (a tick later than half a period is counted by the vehicle it is for)

    def advance(self) -> None:
        """Done with this tick."""
        self.tick += 1


class MissionFlight:
    """One vehicle flying the mission from a ground loop: prepare, tick, wind down, write the results.

    :func:`run_flight` drives one of these; :mod:`gcs.flight.fleet` drives many from one loop.

    Parameters
    ----------
    config : FlightConfig
    """

    def __init__(self, config: FlightConfig) -> None:
        self.config = config
        self.label = config.label
        self.out = Path(config.out)
        self.out.mkdir(parents=True, exist_ok=True)
        self.client = VehicleClient(config.connect, tlog_path=str(self.out / "flight.tlog"),
                                    signing_key=config.signing_key)
        self.rows: list[tuple] = []  # only the identification window (the whole series is read back from the CSV)
        # line-buffered: a SIGKILL leaves whole rows up to the moment it struck
        self.series_file = (self.out / "timeseries.csv").open("w", buffering=1)
        self.series_file.write(",".join(FLIGHT_COLUMNS) + "\n")
        self.summary: dict = {
            "connect": config.connect,
            "scheme": config.controller.scheme,
            "tau_s": config.controller.tau,
            "duration_s": config.duration_s,
            "rate_hz": config.rate_hz,
        }
        self.failure: str | None = None
        #: (t, x, y, z, x_d, y_d, z_d, tilt) of the last window and a half, for the in-flight failure check.
        self._recent: deque = deque()
        self._next_failure_check = 0.0
        self._last_over = -math.inf  # the last time a sample was over the position or tilt limit [s]
        criterion = config.failure_criterion.with_tilt_limit(config.controller.limits.max_tilt_rad)
        self._in_flight_criterion = replace(criterion, geofence_margin_m=1e9)  # the fence: after the flight
        self.diverged_at: float | None = None
        self.mission = config.mission
        self.duration = config.duration_s
        self.profile = None
        self.hover = 0.0
        self.controller: GroundController | None = None
        self.identified: dict | None = None
        self.horizons: list[tuple[float, float]] = []
        self.echo: EchoDelayEstimator | None = None  # the attitude's echo delay (B9), with estimate_horizon
        self.armed_by_us = False
        self.attached = False
        self.t0 = 0.0
        self.next_sync = 0.0
        self.next_report = 1.0
        self.late_ticks = 0
        self.rtt: float | None = None
        self.closed = False
        self.rate_watch = StreamRateWatch(config.stream_rate_hz, config.min_stream_rate_hz,
                                          config.stream_rate_grace_s)
        #: The whole time series (FLIGHT_COLUMNS), read back by :meth:`results`.
        self.series = np.empty((0, len(FLIGHT_COLUMNS)))
        #: The live page's feed (gcs.flight.live.start_live sets it): one append per tick, never waits.
        self.live = None
        self.live_label = ""
        self._live_next = 0.0

    def say(self, text: str) -> None:
        """A progress line (unless quiet), prefixed with the vehicle's label."""
        _say(self.config, text)

    def prepare(self) -> None:
        """Pre-flight checks, mode and arming (or re-attach), controller; raises FlightAborted on refusal."""
        config, client = self.config, self.client
        profile, hover = preflight(client, config)
        self.profile, self.hover = profile, hover
        self.summary.update(autopilot=profile.name, hover_thrust=hover, signing=config.signing_key is not None)
        self.summary["failsafe"] = configure_failsafe(client, profile, config)
        tel = client.telemetry
        airborne = tel.armed and is_airborne(tel.position)
        attached = airborne and profile.in_attitude_mode(tel.custom_mode or 0)
        if airborne and not attached:  # a take-off from here would first pull it down to the ground
            raise FlightAborted(
                f"the vehicle is armed and airborne in {profile.mode_name(tel.custom_mode or 0)}: switch it to "
                f"{profile.attitude_mode} to re-attach (--on-attach), or land it first"
            )
        if not attached:
            spool_s = _spool_time(client, profile)  # read before arming: the wait must not block on it
            set_mode_and_arm(client, profile, config)
            self.armed_by_us = True
            self.summary["motor_start"] = wait_for_motors(client, profile, config, spool_s)
        start_state = tel.reduced_state()
        self.attached = attached
        if attached:  # a restarted ground station: no arming, no take-off, start where the vehicle is
            self.mission = self._attach_mission(start_state)
            self.duration = min(self.duration, self.mission.duration_s)  # resume: the laps, unless --duration
            self.say(
                f"vehicle already armed in {profile.attitude_mode} and airborne (z={start_state[0]:.2f} m): "
                f"re-attaching without arming, predictor seeded from the current state, on-attach "
                f"{config.on_attach}",
            )
        else:
            # the mission starts where the vehicle stands, the ground's height included (an EKF's need not be 0)
            self.mission = replace(config.mission, origin=(start_state[4], start_state[5], start_state[1]),
                                   ground_z_m=start_state[0])
        self.summary.update(attached=bool(attached), on_attach=config.on_attach if attached else None,
                            laps=config.laps)
        ctrl_config = config.controller
        if config.robust:  # the detected autopilot's model (docs/robust.md)
            ctrl_config = robust_controller(ctrl_config, vehicle_model_for(profile.name))
            self.config = config = replace(config, controller=ctrl_config, measure_delay=True)
            attitude = (f"attitude cascade P {ctrl_config.cascade_p_per_s:g} 1/s, d "
                        f"{ctrl_config.cascade_delay_s * 1000:.0f} ms" if ctrl_config.cascade_p_per_s > 0.0
                        else f"attitude lag {ctrl_config.attitude_lag_s * 1000:.0f} ms")
            self.say(f"--robust: {profile.name} model: {attitude}, latency "
                     f"{ctrl_config.vehicle_latency_s * 1000:.0f} ms, drag estimate from "
                     f"{ctrl_config.drag_per_s:.2f} 1/s, "
                     f"bias estimated, velocity offset observed at {ctrl_config.velocity_offset_hz:g} Hz, "
                     "horizon = measured round trip + latency"
                     + (", then the attitude's measured echo delay" if ctrl_config.measures_echo_delay else ""))
            self.summary["robust"] = {"autopilot_model": profile.name, "attitude_lag_s": ctrl_config.attitude_lag_s,
                                      "attitude_cascade": [ctrl_config.cascade_p_per_s, ctrl_config.cascade_delay_s],
                                      "vehicle_latency_s": ctrl_config.vehicle_latency_s,
                                      "drag_prior_per_s": ctrl_config.drag_per_s}
            if ctrl_config.cascade_p_per_s <= 0.0:  # the built-in model: was it fitted on such a vehicle?
                self._check_robust_model(vehicle_model_for(profile.name))
        controller = GroundController(ctrl_config, self.mission)
        rtt0 = client.measured_rtt()
        if config.measure_delay and rtt0 is not None:
            horizon = config.controller.measured_horizon(rtt0)  # + the vehicle's own latency (--robust)
            controller.set_horizon(horizon)
            self.horizons.append((0.0, horizon))
        if not attached:  # (re-attached: seeded in begin(), where the vehicle is at t0)
            controller.reset(0.0, start_state)
        self.controller = controller
        if ctrl_config.measures_echo_delay:
            self.echo = EchoDelayEstimator(lag_s=ctrl_config.attitude_lag_s)

    def _check_robust_model(self, model: VehicleModel) -> None:
        """Say in one line (and in summary.json) when the vehicle's attitude-loop parameters are not those the
        ``--robust`` model was fitted on: its prediction is then another vehicle's (docs/robust.md)."""
        if not model.fitted_on:
            return
        reported = {name: self.client.get_param(name, timeout=0.5, retries=1) for name, _ in model.fitted_on}
        mismatch = model_mismatch(model, reported)
        self.summary["robust"]["vehicle_params"] = reported
        self.summary["robust"]["model_fitted_on"] = dict(model.fitted_on)
        self.summary["robust"]["model_mismatch"] = sorted(mismatch)
        if mismatch:
            differs = ", ".join(f"{name} {mine:g} (model: {fitted:g})" for name, (fitted, mine) in mismatch.items())
            self.say(f"warning: --robust's attitude model was fitted on another tuning than this vehicle's: {differs}; "
                     "fit this vehicle (gcs identify FLIGHT.tlog --models cascade) and pass --attitude-cascade P,D "
                     "or --config")

    def _attach_mission(self, start_state: list[float]) -> AttachMission:
        config = self.config
        return attach_mission(config.mission, start_state, config.on_attach, config.duration_s, config.laps)

    def begin(self, t0: float) -> None:
        """Mission time 0 is the monotonic time ``t0``.

        Re-attached to a moving vehicle, the reference and the prediction are
        seeded again from the last measurement carried forward to ``t0`` at
        its velocity: between :meth:`prepare` and here (controller set-up,
        the heap's one full collection) a vehicle coasting at 1 m/s moved
        5 cm, and a reference that starts 5 cm behind it is a 9 deg first
        command instead of a level one.
        """
        self.t0 = t0
        # the mission's time zero on the wall clock the tlog's stamps use (what gcs replay estimates) [s]
        self.summary["mission_t0_unix_s"] = round(time.time() - (time.monotonic() - t0), 6)
        if self.attached:
            tel = self.client.telemetry
            start_state = coast(tel.reduced_state(), t0 - tel.position_time)
            self.mission = self._attach_mission(start_state)
            self.controller.mission = self.mission
            # the prediction seeded tau in the past with the measured state, so that the first tick predicts
            # it tau ahead along its velocity (hover input) with no injected error: no jump
            self.controller.reset(-self.controller.config.horizon, start_state)

    def hover_idle(self) -> None:
        """Before the mission starts (other vehicles still preparing): idle setpoint, keep the stream alive."""
        _idle_setpoint(self.client, self.profile)

    def tick(self, now: float, scheduled: float) -> bool:
        """Compute and send this tick's setpoint for the time ``now``; False once the mission has ended here.

        Parameters
        ----------
        now : float
            Monotonic time of this tick [s].
        scheduled : float
            Monotonic time it was due [s].

        Returns
        -------
        bool
            True to go on; False when the mission ended at this tick (``failure`` / ``summary`` say why).
        """
        late = self._count_late(now, scheduled)
        t = now - self.t0  # the actual time of this tick: a late tick is computed for when it runs
        tel = self.client.telemetry
        measured = tel.reduced_state()
        age = now - tel.position_time
        if self._on_telemetry_loss(t, age) or self._vehicle_ended_mission(t):
            return False
        t_meas = tel.position_time - self.t0
        step = self._control_step(t, measured, t_meas)
        if step is None:
            return False
        thrust = self._send_setpoint(step.command)
        if self.echo is not None:
            self._follow_echo(t, step.command)
        tilt, desired_meas = self._record(t, measured, step, late, age, thrust, t_meas)
        if self._tilted_over(t, tilt) or self._failed_in_flight(t, measured, desired_meas, tilt):
            return False
        self._identify_in_flight(t)
        self._keep_link_alive(t)
        if self._watch_telemetry_rate(t, now):
            return False
        self._report_progress(t, measured, desired_meas, tilt)
        return True

    def _end(self, t: float, failure: str) -> None:
        """Record why the mission ended at mission time ``t`` [s]."""
        self.failure = failure
        self.diverged_at = t

    def _count_late(self, now: float, scheduled: float) -> float:
        """Lateness of this tick [s]; more than half a period counts as a late tick."""
        late = now - scheduled
        if late > 0.5 / self.config.rate_hz:
            self.late_ticks += 1
        return late

    def _on_telemetry_loss(self, t: float, age: float) -> bool:
        """The link-loss step: True (mission over) when the newest telemetry is older than the timeout.

        Today's policy: stop sending setpoints and leave the vehicle to its own failsafe (the
        setpoint timeout); :func:`finish` then asks for LAND without waiting.

        Parameters
        ----------
        t : float
            Mission time [s].
        age : float
            Age of the newest LOCAL_POSITION_NED [s].
        """
        config = self.config
        if age <= config.telemetry_timeout_s:
            return False
        self._end(t, f"telemetry lost: nothing for {age:.1f} s")
        self.summary.update(link_lost=True, setpoints_stopped_at_s=t,
                            setpoints_sent_at_loss=self.client.sent_counts.get("SET_ATTITUDE_TARGET", 0))
        if not config.quiet:
            sys.stderr.write("\n")
        self.say(f"{self.failure} (timeout {config.telemetry_timeout_s:g} s): no more setpoints; "
                 "the vehicle's failsafe takes over")
        return True

    def _vehicle_ended_mission(self, t: float) -> bool:
        """True when the vehicle ended it: a crash report, CRITICAL status, or disarmed (landed or not)."""
        tel = self.client.telemetry
        if tel.crash_reported or (tel.system_status == mavlink.MAV_STATE_CRITICAL):
            self._end(t, f"vehicle reports a crash: {tel.crash_reported or 'system status CRITICAL'}")
            return True
        landing = t >= self.mission.end_s
        if not tel.armed and t > 1.0 and landing and (
                (tel.position is not None and tel.position[2] > -0.05) or autopilot_on_ground(tel)):
            self.summary["ended"] = "landed, disarmed by the vehicle"  # e.g. PX4's COM_DISARM_LAND
            return True
        if landing and tel.armed and autopilot_on_ground(tel, self.t0 + self.mission.end_s):
            # touchdown by the autopilot's land detector: its height estimate may still say otherwise
            height = (self.mission.derivatives(t, order=0)[0][2] - tel.position[2]) if tel.position else math.nan
            self.summary["ended"] = "landed: the autopilot reports its vehicle on the ground (EXTENDED_SYS_STATE)"
            self.summary["touchdown"] = {"t_s": round(t, 3), "estimate_above_desired_m": round(height, 3)}
            self.say(f"touchdown at {t:.2f} s: the autopilot reports its vehicle on the ground (its estimate "
                     f"{height:+.2f} m above the mission's height); the mission ends")
            return True
        if not tel.armed and t > 1.0:
            self._end(t, "vehicle disarmed during the mission")
            return True
        return False

    def _control_step(self, t: float, measured: list[float], t_meas: float) -> ControllerStep | None:
        """The controller's step at mission time ``t`` [s] from the state measured at ``t_meas`` [s].

        Returns
        -------
        ControllerStep or None
            None (and the mission over, nothing sent) when the command is not finite.
        """
        step = self.controller.update(t, measured, measured_time=t_meas)
        cmd = step.command
        if not all(math.isfinite(v) for v in (cmd.roll, cmd.pitch, cmd.yaw, cmd.thrust_accel)):
            self._end(t, "controller output not finite (predictor or law diverged)")  # nothing sent
            return None
        return step

    def _send_setpoint(self, cmd: AttitudeCommand) -> float:
        """SET_ATTITUDE_TARGET for a command, as the profile encodes it; returns the normalised thrust sent."""
        profile = self.profile
        q = quaternion_from_euler(cmd.roll, cmd.pitch, cmd.yaw)
        # ArduPilot: body-rate feed-forward H rho' (turned so that its input_quaternion turns it back);
        # PX4: yaw rate only (it ignores roll/pitch rates)
        type_mask, rates = profile.setpoint_fields(cmd.roll, cmd.pitch, cmd.yaw,
                                                   (cmd.roll_rate, cmd.pitch_rate, cmd.yaw_rate), q)
        thrust = profile.normalised_thrust(cmd.thrust_accel, cmd.roll, cmd.pitch, self.hover)
        self.client.send_attitude_target(q, rates, thrust, type_mask)
        return thrust

    def _record(self, t: float, measured: list[float], step: ControllerStep, late: float, age: float,
                thrust: float, t_meas: float) -> tuple[float, list[float]]:
        """Write this tick's FLIGHT_COLUMNS row (kept in memory too while it may serve the identification).

        Returns
        -------
        tilt : float
            Measured tilt [deg].
        desired_meas : list of float
            Desired [x, y, z, psi] [m, rad] at the time the measurement was taken.
        """
        tel, cmd, fed = self.client.telemetry, step.command, step.fed_state
        roll, pitch = tel.attitude[0], tel.attitude[1]
        tilt = math.degrees(math.acos(max(-1.0, min(1.0, math.cos(roll) * math.cos(pitch)))))
        # tracking error is measured against the desired state at the moment the sample was taken
        desired_meas = self.mission.derivatives(t_meas, order=0)[0]
        row = (
            t,
            measured[4],
            measured[5],
            measured[0],
            measured[1],
            *desired_meas,
            fed[4],
            fed[5],
            fed[0],
            fed[1],
            roll,
            pitch,
            cmd.roll,
            cmd.pitch,
            cmd.thrust_accel,
            step.control.u1[1],
            tilt,
            late * 1000,
            age * 1000,
            thrust,
            t_meas,
        )
        if t <= self.config.identify_window_s[1] + 1.0:
            self.rows.append(row)
        self.series_file.write(",".join(f"{v:.9g}" for v in row) + "\n")
        if self.live is not None:
            self._feed_live(t, row, tilt, age)
        return tilt, desired_meas

    def _feed_live(self, t: float, row: tuple, tilt: float, age: float) -> None:
        """The live page's sample of this tick (and, ten times a second, the vehicle's status)."""
        err = math.dist(row[1:4], row[5:8])
        self.live.append(self.live_label, (t, *row[1:4], *row[5:8], *row[9:12], err, tilt))
        if t >= self._live_next:
            tel, rtts = self.client.telemetry, self.client.rtt_samples
            mode = self.profile.mode_name(tel.custom_mode or 0) if self.profile is not None else tel.custom_mode
            self.live.set_status(self.live_label, {"mode": mode, "armed": tel.armed, "late_ticks": self.late_ticks,
                                                   "rtt_ms": rtts[-1] * 1000 if rtts else None,
                                                   "telemetry_age_ms": age * 1000})
            self._live_next = t + 0.1

    def _failed_in_flight(self, t: float, measured: list[float], desired_meas: list[float], tilt: float) -> bool:
        """True (mission over) when the flight meets the failure criterion (``on_failure`` land).

        The criterion's own check (:func:`gcs.report.metrics.check_failure`) on the last window and a
        half of (t, position, desired position, tilt), every :data:`FAILURE_CHECK_S` while a sample
        within the window was over a limit; the geofence, which needs the whole mission's extent, is
        judged after the flight only.
        """
        config = self.config
        if config.on_failure != "land":
            return False  # (continue: nothing is kept for a check that never runs)
        recent = self._recent
        row = (t, measured[4], measured[5], measured[0], *desired_meas[:3], tilt)
        recent.append(row)
        criterion = self._in_flight_criterion
        while recent and recent[0][0] < t - 1.5 * criterion.window_s:
            recent.popleft()
        error = math.dist(row[1:4], row[4:7])
        if not (error <= criterion.max_position_error_m and tilt <= criterion.tilt_limit_deg):  # NaN: over
            self._last_over = t
        # the check only while something was over a limit within the window (a fleet's loop pays nothing else)
        if t < self._next_failure_check or t - self._last_over > criterion.window_s:
            return False
        self._next_failure_check = t + FAILURE_CHECK_S
        found = check_failure(np.array(recent), FAILURE_WATCH_COLUMNS, criterion)
        if found is None:
            return False
        self._end(found[0], found[1])
        if not config.quiet:
            sys.stderr.write("\n")
        self.say(f"failure criterion met in flight: {found[1]}: ending the mission (--on-failure land)")
        return True

    def _tilted_over(self, t: float, tilt: float) -> bool:
        """True (mission over) past :data:`CRASH_TILT_DEG` of measured tilt [deg]."""
        if tilt > CRASH_TILT_DEG:
            self._end(t, "tilt past 80 deg")
            return True
        return False

    def _identify_in_flight(self, t: float) -> None:
        """Once past the identification window: fit the attitude lag, and lead it if asked to."""
        config, controller = self.config, self.controller
        if self.identified is None and t >= config.identify_window_s[1]:
            identified = _identify(self.rows, config.identify_window_s,
                                   self.client.measured_rtt() or config.controller.tau)
            self.summary["identified_attitude_lag_in_flight"] = identified
            if (identified and config.identify_attitude_lag and config.controller.uses_predictor
                    and not config.controller.cascade_p_per_s > 0.0):  # (a cascade model stays: B8)
                controller.set_attitude_lag(identified["time_constant_s"])
                self.say(f"\nidentified attitude lag {identified['time_constant_s'] * 1000:.0f} ms "
                         f"(gain {identified['gain']:.2f}): predicting and leading it from t={t:.1f} s")
            self.identified = identified or {}

    def _follow_echo(self, t: float, cmd: AttitudeCommand) -> None:
        """The sent and the vehicle's attitude on the ground clock to the echo estimator; its estimate, once
        there and until the lemniscate ends, is where the horizon is steered (B9)."""
        echo, tel, controller = self.echo, self.client.telemetry, self.controller
        echo.add_sent(t, cmd.roll, cmd.pitch)
        if tel.attitude is not None:
            echo.add_measured(tel.attitude_sample_time - self.t0, tel.attitude[0], tel.attitude[1])
        if t > self.mission.end_s:
            return
        before = echo.estimate_s
        estimate = echo.update(t)
        if estimate is None:
            return
        if controller.steer_horizon(estimate):
            self.horizons.append((t, estimate))
        if before is None and not self.config.quiet:
            self.say(f"\nattitude echo delay {estimate * 1000:.1f} ms measured at t={t:.1f} s: steering the horizon "
                     f"there from {controller.config.tau * 1000:.1f} ms")

    def _keep_link_alive(self, t: float) -> None:
        """Once a second: follow the measured round trip (``measure_delay``), TIMESYNC, HEARTBEAT, flush."""
        config, client, controller = self.config, self.client, self.controller
        if t >= self.next_sync:
            rtt_now = client.measured_rtt()
            horizon = None if rtt_now is None else config.controller.measured_horizon(rtt_now)
            if self.echo is not None and self.echo.estimate_s is not None:
                horizon = None  # the attitude's measured echo delay has replaced round trip + latency (B9)
            if (config.measure_delay and horizon is not None
                    and abs(horizon - controller.config.tau) > HORIZON_DEADBAND_S):
                controller.set_horizon(horizon)
                self.horizons.append((t, horizon))
            client.send_timesync()
            client.send_heartbeat()
            self.series_file.flush()
            self.next_sync += 1.0

    def _watch_telemetry_rate(self, t: float, now: float) -> bool:
        """The telemetry-rate step: True (mission over, the vehicle lands) when the streams stay too slow.

        Every 0.25 s the rates of ATTITUDE and LOCAL_POSITION_NED over the last second are compared with the
        floor (``min_stream_rate_hz``, default half the requested rate); below it the message intervals
        are re-asserted (SET_MESSAGE_INTERVAL, as :func:`request_streams`, without waiting for the ACK),
        once a second while they stay low; still low ``stream_rate_grace_s`` after the first re-assertion,
        the mission ends naming the rates (a router such as MAVProxy keeps overriding them).

        Parameters
        ----------
        t : float
            Mission time [s].
        now : float
            Monotonic time [s] (for the ages of the newest samples).
        """
        watch, client = self.rate_watch, self.client
        action = watch.update(t, client.telemetry.counts)
        if action == REASSERT:
            for name in WATCHED_STREAMS:
                client.send_command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL,
                                    (STREAM_IDS[name], 1e6 / self.config.stream_rate_hz))
            if watch.last_reassert == watch.drops[-1]["at_s"]:  # the first re-assertion of this drop
                self.say(f"\ntelemetry rate dropped at t={t:.1f} s: {watch.describe()} (requested "
                         f"{watch.requested_hz:g} Hz, floor {watch.min_hz:g} Hz): re-asserting SET_MESSAGE_INTERVAL")
            return False
        if action != FAIL:
            return False
        tel = client.telemetry
        ages = f"newest ATTITUDE {(now - tel.attitude_time) * 1000:.0f} ms old, LOCAL_POSITION_NED " \
               f"{(now - tel.position_time) * 1000:.0f} ms"
        self._end(t, f"telemetry rate too low: {watch.describe()} over the last {watch.window_s:g} s, below "
                     f"{watch.min_hz:g} Hz (requested {watch.requested_hz:g} Hz) for {t - watch.low_since:.1f} s "
                     f"after re-asserting SET_MESSAGE_INTERVAL {watch.reasserted} times ({ages})")
        if not self.config.quiet:
            sys.stderr.write("\n")
        self.say(f"{self.failure}: ending the mission")
        return True

    def _report_progress(self, t: float, measured: list[float], desired_meas: list[float],
                         tilt: float) -> None:
        """Once a second, one vehicle, not quiet: the live line (error [cm], tilt [deg], late ticks, rtt [ms])."""
        config = self.config
        if t >= self.next_report and not config.quiet and not self.label:
            err = math.dist((measured[4], measured[5], measured[0]), desired_meas[:3])
            rtt = self.client.measured_rtt()
            sys.stderr.write(
                f"\rgcs: t={t:5.1f}/{self.duration:g} s  error {err * 100:6.2f} cm  "
                f"tilt {tilt:4.1f} deg  late {self.late_ticks}  rtt "
                f"{'-' if rtt is None else f'{rtt * 1000:.1f} ms'}   "
            )
            sys.stderr.flush()
            self.next_report += 1.0

    def stop(self, reason: str, t: float) -> None:
        """End the mission here for an outside reason (signal)."""
        self.failure = f"interrupted by {reason}"
        self.summary["interrupted"] = reason
        self.diverged_at = t

    def wind_down(self) -> None:
        """After the loop: land or hand over (:func:`finish`), disarm, collect the counters."""
        client, summary, controller = self.client, self.summary, self.controller
        finish(client, self.profile, self.config, summary)
        try:
            if summary["ended"].startswith(("LAND requested", "airborne", "back after link loss")):
                raise ConnectionFailed("not sent (airborne or not known to be on the ground)")
            result = client.command_long(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, (0.0,))
            summary["disarm_result"] = int(result)
        except ConnectionFailed as exc:
            summary["disarm_result"] = str(exc)
        if self.config.restore_failsafe and summary["ended"] in ("landed", "LAND mode", "landed after link loss",
                                                                  "landed, disarmed by the vehicle"):
            summary["failsafe_restored"] = restore_failsafe(client, summary.get("failsafe", {}), self.config)
        summary["counts"] = dict(client.telemetry.counts)
        summary["rejected"] = client.rejection_counts()
        summary["setpoints_sent"] = client.sent_counts.get("SET_ATTITUDE_TARGET", 0)
        summary["horizon_changes"] = self.horizons
        if self.echo is not None:
            summary["echo_delay"] = echo_summary(self.echo)
        summary["horizon_s"] = controller.config.tau
        summary["tilt_limited"] = controller.tilt_limit_count
        summary["thrust_limited"] = controller.thrust_limit_count
        summary["assumption5_violations"] = controller.assumption5_count
        summary["telemetry_rate"] = self.rate_watch.report()

    def close(self) -> None:
        """Close the series file and the connection (idempotent)."""
        if self.closed:
            return
        self.closed = True
        self.series_file.close()
        self.rtt = self.client.measured_rtt()
        self.client.close()

    def results(self, skipped: int, cpu0: tuple[float, float] | None, figures: bool = True) -> dict:
        """Metrics, summary.json, timeseries.csv and (unless ``figures`` is False) the figures."""
        config, out, summary, mission = self.config, self.out, self.summary, self.mission
        rtt = self.rtt
        series = self.series = read_series(out / "timeseries.csv")
        horizon = summary.get("horizon_s", config.controller.tau) if config.controller.horizon > 0 else 0.0
        window = metrics_window(mission)
        criterion = config.failure_criterion.with_tilt_limit(config.controller.limits.max_tilt_rad)
        metrics = compute_metrics(series, FLIGHT_COLUMNS, horizon, self.diverged_at, self.failure, window=window,
                                  criterion=criterion)
        lat = series[:, FLIGHT_COLUMNS.index("lateness_ms")] if len(series) else np.zeros(1)
        summary["lap_rms_position_error_m"] = lap_rms(series, mission)
        elapsed = series[-1, 0] - series[0, 0] if len(series) > 1 else 0.0
        summary.update(metrics.as_dict())
        summary.update(
            achieved_rate_hz=(len(series) - 1) / elapsed if elapsed > 0 else 0.0,
            loop_cpu_percent=_loop_cpu_percent(cpu0, elapsed),
            late_ticks=self.late_ticks,
            skipped_ticks=skipped,
            lateness_ms={
                "p50": float(np.percentile(lat, 50)),
                "p99": float(np.percentile(lat, 99)),
                "max": float(lat.max()),
            },
            measured_rtt_s=rtt,
            yaw_mode=config.controller.yaw_mode,
            estimate_bias=config.controller.estimate_bias,
            measurement_filter_hz=config.controller.measurement_filter_hz,
            measure_delay=config.measure_delay,
            predictor_gains=list(config.controller.resolved_predictor_gains),
            b=list(config.controller.gains.b),
            c=list(config.controller.gains.c),
        )
        summary["identified_attitude_lag"] = _identify(list(series), (5.0, 45.0), rtt or config.controller.tau)
        summary["attitude_lag_s"] = config.controller.attitude_lag_s
        summary["drag_per_s"] = config.controller.drag_per_s  # the model's (the estimate's start with estimate_drag)
        summary["estimate_drag"] = config.controller.estimate_drag
        predictor = self.controller.predictor if self.controller is not None else None
        summary["drag_estimate_per_s"] = None if predictor is None else predictor.drag_per_s
        summary["velocity_offset_hz"] = config.controller.velocity_offset_hz
        observer = self.controller.velocity_offset if self.controller is not None else None
        # the measured velocity's last estimated offset from the measured position's rate (z, x, y) [m/s]
        summary["velocity_offset_m_s"] = None if observer is None else list(observer.offset)
        if observer is not None and observer.velocity_map:
            summary["velocity_map"] = {"scale": observer.scale, "rotation_deg": math.degrees(observer.rotation_rad)}
        write_series(out / "timeseries.csv", series, FLIGHT_COLUMNS)
        written = write_figures(out, series, FLIGHT_COLUMNS, horizon) if figures and len(series) > 10 else []
        summary["files"] = ["summary.json", "timeseries.csv", "flight.tlog", *written]
        write_json(out / "summary.json", summary)
        return summary


#: How many times one ``gcs fly`` re-attaches after link losses (``--on-link-loss hold|resume``).
MAX_REATTACHES = 3


def run_flight(config: FlightConfig) -> dict:
    """Fly the mission; return the summary (also written to out/summary.json).

    After a link loss with ``--on-link-loss hold|resume`` and the vehicle back, still armed in the
    attitude mode and airborne, the ground station re-attaches as a restarted one would (``on_attach`` =
    the link-loss action) and flies on; that flight's results go to ``OUT/after-link-loss-K/`` and its
    summary into this one's ``after_link_loss`` list.
    """
    summary = _fly_once(config)
    outer, chained = summary, []
    for k in range(1, MAX_REATTACHES + 1):
        if summary.get("link_loss", {}).get("ended") != "reattach":
            break
        again = replace(config, on_attach=config.on_link_loss, out=Path(config.out) / f"after-link-loss-{k}")
        try:
            summary = _fly_once(again)
        except (FlightAborted, ConnectionFailed) as exc:
            summary = {"ended": f"re-attach failed: {exc}", "bounded": False, "failure": str(exc)}
        chained.append({"out": str(again.out), **{key: summary.get(key) for key in (
            "ended", "bounded", "failure", "rms_position_error_m", "max_tilt_deg", "link_loss")}})
    if chained:
        outer["after_link_loss"] = chained
        outer["ended_finally"] = chained[-1]["ended"]
        write_json(Path(config.out) / "summary.json", outer)
    return outer


def _fly_once(config: FlightConfig) -> dict:
    """One connection's flight: prepare, the mission loop, wind down, results."""
    flight = MissionFlight(config)
    stop: _StopRequest | None = None
    clock: TickClock | None = None
    cpu0 = None
    live = None
    try:
        live = start_live([flight], config.live_port)
        flight.prepare()
        with frozen_heap():  # (its one full collection before the clock starts)
            t0 = time.monotonic()
            cpu0 = (t0, time.process_time())
            flight.begin(t0)
            clock = TickClock(config.rate_hz, t0)
            n_ticks = int(round(flight.duration * config.rate_hz))
            stop = _StopRequest()  # from here on SIGINT/SIGTERM end the mission loop (land or hand over)
            clients = [flight.client]
            while clock.tick < n_ticks:
                now, scheduled = clock.wait(clients)
                if stop.requested is not None:
                    flight.stop(stop.requested, now - t0)
                    break
                if not flight.tick(now, scheduled):
                    break
                clock.advance()
        if not config.quiet:
            sys.stderr.write("\n")
        flight.wind_down()
    finally:
        if stop is not None:
            stop.restore()
        if live is not None:
            live.stop()
        flight.close()
        rtmode.leave()  # --realtime: the results are no real-time work
    return flight.results(clock.skipped if clock is not None else 0, cpu0)
