"""After the telemetry stops: stay, keep the link alive, and see the vehicle onto the ground.

A ground station that exits while its vehicle is airborne abandons it: the
autopilot's setpoint timeout levels it and it hovers alone (docs/link-loss.md).
What the ground does instead, from the moment its telemetry timeout fires:

1. **Wait** up to ``link_loss_wait_s`` for the vehicle, sending a HEARTBEAT
   and (``on_link_loss`` = ``land``) a LAND request every second, so that the
   first datagram that gets through again asks the right thing.
2. **The vehicle answers** (any HEARTBEAT or position newer than the loss):
   ``land`` asks for the land mode until the vehicle is in it, then watches
   until it is on the ground and disarmed; ``hold`` and ``resume`` hand back
   to :func:`gcs.flight.mission.run_flight`, which re-attaches (as a
   restarted ground station does) if the vehicle is still armed in the
   attitude mode and airborne; otherwise the vehicle's own failsafe has taken
   it (LAND, say) and the ground watches it land.
3. **It never answers**: after the wait, a message with the vehicle's last
   known state (mode, armed, altitude, time since its last message); the
   vehicle is left to its own failsafe, which the pre-flight set to land
   (``FS_GCS_ENABLE``, ``NAV_DLL_ACT``, ``COM_OBL_RC_ACT``).

Everything takes the client and the profile explicitly; the clock is
``time.monotonic``.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

from gcs.flight.autopilot import AutopilotProfile
from gcs.flight.mavlink_client import VehicleClient, mavlink

#: What ``--on-link-loss`` accepts.
LINK_LOSS_ACTIONS = ("land", "hold", "resume")
#: Lower than this above the ground (NED z above it) with |vz| below LANDED_SPEED_M_S counts as landed [m].
LANDED_Z_M = -0.05
LANDED_SPEED_M_S = 0.1


@dataclass(frozen=True)
class LinkLossOutcome:
    """How the wait after a telemetry loss ended.

    Attributes
    ----------
    ended : str
        ``landed`` (on the ground and disarmed, seen), ``reattach`` (back, armed in the attitude mode and
        airborne: ``hold``/``resume`` fly on), ``gone`` (no answer within the wait), ``airborne`` (back, but
        not on the ground and disarmed within the landing time).
    message : str
        One line for the operator.
    outage_s : float or None
        From the loss to the vehicle's first answer [s] (None if it never answered).
    last_state : dict
        The vehicle's last known state: mode, armed, altitude [m, up], seconds since its last message.
    """

    ended: str
    message: str
    outage_s: float | None
    last_state: dict


def last_known_state(client: VehicleClient, profile: AutopilotProfile, now: float | None = None) -> dict:
    """Mode, armed, altitude (up, m) and the age of the newest message [s] as last seen."""
    tel = client.telemetry
    now = time.monotonic() if now is None else now
    newest = max(tel.heartbeat_time, tel.position_time)
    return {
        "mode": profile.mode_name(tel.custom_mode or 0) if tel.custom_mode is not None else None,
        "armed": bool(tel.armed),
        "altitude_m": None if tel.position is None else round(-tel.position[2], 3),
        "since_last_message_s": None if not math.isfinite(newest) else round(now - newest, 2),
    }


def describe(state: dict) -> str:
    """``mode GUIDED_NOGPS, armed, altitude 1.02 m, last message 25.3 s ago``."""
    alt = "unknown" if state["altitude_m"] is None else f"{state['altitude_m']:.2f} m"
    age = "never" if state["since_last_message_s"] is None else f"{state['since_last_message_s']:.1f} s ago"
    return (f"mode {state['mode'] or 'unknown'}, {'armed' if state['armed'] else 'disarmed'}, "
            f"altitude {alt}, last message {age}")


def resting_on_ground(position: tuple[float, ...] | None) -> bool:
    """True when LOCAL_POSITION_NED (x, y, z, vx, vy, vz) [m, m/s, NED] shows the vehicle resting on the ground."""
    return position is not None and position[2] > LANDED_Z_M and abs(position[5]) < LANDED_SPEED_M_S


#: A landed-state report older than this no longer tells where the vehicle is [s] (EXTENDED_SYS_STATE comes at 1-4 Hz).
LANDED_STATE_MAX_AGE_S = 3.0


def autopilot_on_ground(telemetry, since: float | None = None) -> bool:  # noqa: ANN001
    """True when the autopilot's own land detector says ON_GROUND (EXTENDED_SYS_STATE) in a report that
    arrived at or after ``since`` [s, time.monotonic(); None: within LANDED_STATE_MAX_AGE_S of now].

    Its navigation filter's height can be off by the better part of a metre near the ground (PX4's EKF2
    held a vehicle standing on the ground 0.6-1.0 m up, docs/robust.md), so the height alone does not say
    whether the vehicle has landed; the land detector works from thrust and motion and does.
    """
    if since is None:
        since = time.monotonic() - LANDED_STATE_MAX_AGE_S
    return telemetry.landed_state == mavlink.MAV_LANDED_STATE_ON_GROUND and telemetry.landed_state_time >= since


def on_ground_disarmed(client: VehicleClient) -> bool:
    """True when the newest telemetry shows the vehicle disarmed and resting on the ground."""
    tel = client.telemetry
    return not tel.armed and (resting_on_ground(tel.position) or autopilot_on_ground(tel))


def _heard_since(client: VehicleClient, t: float) -> bool:
    tel = client.telemetry
    return tel.heartbeat_time > t or tel.position_time > t


def _request_land(client: VehicleClient, profile: AutopilotProfile) -> None:
    client.send_command(mavlink.MAV_CMD_DO_SET_MODE, profile.set_mode_params(profile.land_mode_number))


def wait_for_vehicle(client: VehicleClient, profile: AutopilotProfile, lost_at: float, wait_s: float,
                     request_land: bool, say=print) -> float | None:  # noqa: ANN001 - a print-like callable
    """Keep the link alive until the vehicle answers again; the time it did, or None after ``wait_s``.

    Parameters
    ----------
    client : VehicleClient
    profile : AutopilotProfile
    lost_at : float
        ``time.monotonic()`` of the newest telemetry before the loss [s].
    wait_s : float
        How long to wait from now [s].
    request_land : bool
        Send a LAND request with every HEARTBEAT (``--on-link-loss land``).
    say : callable
        Progress lines.
    """
    end = time.monotonic() + wait_s
    next_beat = 0.0
    next_note = time.monotonic() + 10.0
    while True:
        now = time.monotonic()
        if _heard_since(client, lost_at):
            return now
        if now >= end:
            return None
        if now >= next_beat:
            client.send_heartbeat()
            if request_land:
                _request_land(client, profile)
            next_beat = now + 1.0
        if now >= next_note:
            say(f"still no vehicle after {now - lost_at:.0f} s (waiting up to {wait_s:.0f} s; "
                f"last seen: {describe(last_known_state(client, profile, now))})")
            next_note = now + 10.0
        client.pump(0.05)


def land_and_watch(client: VehicleClient, profile: AutopilotProfile, timeout_s: float) -> bool:
    """Ask for the land mode until the vehicle is in it, then watch until it is on the ground and disarmed.

    HEARTBEATs continue every second; the LAND request is repeated every second while the vehicle is
    not yet in a land mode (a lost request or acknowledgement is not the end).  Returns True once landed
    and disarmed, False if ``timeout_s`` [s] passes first.
    """
    end = time.monotonic() + timeout_s
    next_beat = 0.0
    while time.monotonic() < end:
        if on_ground_disarmed(client):
            return True
        now = time.monotonic()
        if now >= next_beat:
            client.send_heartbeat()
            tel = client.telemetry
            landing = tel.custom_mode is not None and profile.in_land_mode(tel.custom_mode)
            if tel.armed and not landing:
                _request_land(client, profile)
            next_beat = now + 1.0
        client.pump(0.05)
    return on_ground_disarmed(client)


def after_link_loss(client: VehicleClient, profile: AutopilotProfile, action: str, wait_s: float,
                    landing_timeout_s: float, say=print) -> LinkLossOutcome:  # noqa: ANN001
    """The whole policy after the telemetry timeout fired (module docstring).

    Parameters
    ----------
    client : VehicleClient
    profile : AutopilotProfile
    action : str
        One of :data:`LINK_LOSS_ACTIONS`.
    wait_s : float
        ``--link-loss-wait`` [s].
    landing_timeout_s : float
        How long a landing may take once asked for [s].
    say : callable
        Progress lines.
    """
    if action not in LINK_LOSS_ACTIONS:
        raise ValueError(f"unknown link-loss action {action!r}; choose one of {', '.join(LINK_LOSS_ACTIONS)}")
    tel = client.telemetry
    lost_at = max(tel.heartbeat_time, tel.position_time)
    if not math.isfinite(lost_at):
        lost_at = time.monotonic()
    say(f"telemetry lost: staying, heartbeats{' and LAND requests' if action == 'land' else ''} every second, "
        f"waiting up to {wait_s:g} s for the vehicle (--link-loss-wait)")
    back = wait_for_vehicle(client, profile, lost_at, wait_s, request_land=action == "land", say=say)
    if back is None:
        state = last_known_state(client, profile)
        return LinkLossOutcome("gone", f"no answer from the vehicle for {wait_s:g} s after the loss; last known "
                               f"state: {describe(state)}; it is left to its own failsafe", None, state)
    outage = back - lost_at
    client.pump(0.3)  # a few messages to know its mode and state
    if on_ground_disarmed(client):
        state = last_known_state(client, profile)
        return LinkLossOutcome("landed", f"vehicle back after {outage:.1f} s, already landed and disarmed "
                               "(its own failsafe)", outage, state)
    airborne_in_attitude = tel.armed and tel.custom_mode is not None and profile.in_attitude_mode(tel.custom_mode)
    if action in ("hold", "resume") and airborne_in_attitude:
        state = last_known_state(client, profile)
        return LinkLossOutcome("reattach", f"vehicle back after {outage:.1f} s in {state['mode']}: re-attaching "
                               f"({action})", outage, state)
    why = "landing it" if action == "land" else f"it left {profile.attitude_mode} (its own failsafe): landing it"
    say(f"vehicle back after {outage:.1f} s ({describe(last_known_state(client, profile))}): {why}")
    landed = land_and_watch(client, profile, landing_timeout_s)
    state = last_known_state(client, profile)
    if landed:
        return LinkLossOutcome("landed", f"vehicle back after {outage:.1f} s, landed and disarmed", outage, state)
    return LinkLossOutcome("airborne", f"vehicle back after {outage:.1f} s but not landed and disarmed within "
                           f"{landing_timeout_s:g} s: {describe(state)}", outage, state)


__all__ = [
    "LINK_LOSS_ACTIONS",
    "LinkLossOutcome",
    "after_link_loss",
    "describe",
    "land_and_watch",
    "last_known_state",
    "autopilot_on_ground",
    "on_ground_disarmed",
    "resting_on_ground",
    "wait_for_vehicle",
]
