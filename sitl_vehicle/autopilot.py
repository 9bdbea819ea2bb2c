"""The simulated autopilot: modes, arming, guided setpoints, failsafes and physics.

Everything here takes the vehicle time ``now`` [s since boot] explicitly; it
never reads a clock and never touches a socket.  The real-time loop
(:mod:`sitl_vehicle.server`) calls :meth:`Autopilot.step` once per 1 ms
simulation step, hands it decoded messages, and sends what it leaves in
:attr:`Autopilot.outbox` (STATUSTEXTs).

Behaviour (ArduCopter conventions, see ``mode_guided.cpp``; what differs
between autopilots is asked of the :class:`~sitl_vehicle.flavour.Flavour`):

* Boots landed, disarmed, in the flavour's start mode (STABILIZE; PX4: Hold).
* Guided modes (GUIDED, GUIDED_NOGPS) take SET_ATTITUDE_TARGET.  Entering
  one, after a setpoint timeout (GUID_TIMEOUT) and after an invalid setpoint
  the demand becomes "level at the attitude target's yaw, zero rates, climb
  rate 0" (ArduPilot's ``angle_control_start`` / timeout branch and, for an
  invalid message, ``init(true)`` which stops the vehicle).
* While landed and the demand is not a positive climb rate or thrust the
  motors idle (thrust 0); this is also the state after arming until the
  first setpoint asks for more.
* Climb-rate demands run a vertical loop (:class:`VerticalLoop`): the
  velocity target ramps to the demand at WPNAV_ACCEL_Z, a position target
  integrates it, ``nu_z = a_ff + PSC_VELZ_P (vz_t + PSC_POSZ_P (z_t - z) - vz)``
  (NED), leash 1 m, |nu_z| <= g/2.
* LAND: level, descend at LAND_SPEED, disarm 1 s after touching down.
* STABILIZE has no pilot: throttle at minimum (the attitude is held level,
  the motors give no lift).
* PX4 flavour: every valid SET_ATTITUDE_TARGET, in any mode, counts as the
  offboard "proof of life"; OFFBOARD (and arming in it) needs the latest
  one younger than COM_OF_LOSS_T (``offboardCheck.cpp``); entering OFFBOARD flies the last
  streamed setpoint.  PX4's failsafe state machine (``failsafe/framework.cpp``): the
  mode the user asked for (:attr:`Autopilot.intended_mode`) is kept apart from the
  mode flown; the worst active failsafe action decides the latter.  Offboard loss
  (COM_OBL_RC_ACT) holds while the setpoints are missing and ends when they return
  (back to OFFBOARD); the data-link loss action (NAV_DLL_ACT) is latched until a
  mode change or disarm and, for Return and Land, first holds COM_FAIL_ACT_T.
  Disarming returns to the last armable mode asked for (``UserModeIntention::onDisarm``).
  Auto-disarm as ``Commander::handleAutoDisarm`` and the land detector.  Hold on the
  ground idles.
* Crash (armed only): ground impact faster than CRASH_IMPACT_SPEED_M_S or
  tilt beyond CRASH_TILT_RAD -> STATUSTEXT CRITICAL "Crash: ...", disarm,
  motors off, ``crashed`` (system_status CRITICAL) until the next arming.
  A non-finite state is reset to rest on the ground (any time).
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass

from sitl_vehicle.dynamics import (
    CRASH_NONE,
    CRASH_NONFINITE,
    body_rates_to_euler_rates,
    crash_check,
    crash_reason,
    euler_rates_to_body_rates,
    initial_state,
    plant_step,
    rigid_body,
)
from sitl_vehicle.flavour import Flavour, LossAction
from sitl_vehicle.onboard import (
    AttitudeReference,
    AttitudeTarget,
    attitude_from_reduced_inputs,
    eq3_reference,
    onboard_control,
    wrap_angle,
)
from sitl_vehicle.paramtable import ParamTable
from sitl_vehicle.response import roll_pitch_shaping
from sitl_vehicle.wire import GuidedSetpoint, SetpointRejected, limit_lean

# MAV_RESULT
MAV_RESULT_ACCEPTED = 0
MAV_RESULT_DENIED = 2
MAV_RESULT_UNSUPPORTED = 3
MAV_RESULT_FAILED = 4
# MAV_SEVERITY
SEV_CRITICAL = 2
SEV_WARNING = 4
SEV_NOTICE = 5
SEV_INFO = 6

#: param2 of MAV_CMD_COMPONENT_ARM_DISARM that forces a disarm in flight.
FORCE_DISARM_MAGIC = 21196.0
#: param2 that forces arming (skips the arming checks).
FORCE_ARM_MAGIC = 2989.0
#: Position-error leash of the vertical loop [m].
VERTICAL_LEASH_M = 1.0
#: Time landed in LAND before the automatic disarm [s] (ArduPilot; PX4: COM_DISARM_LAND).
LAND_DISARM_DELAY_S = 1.0
#: Tilt limit of the position-hold loop [rad].
HOLD_TILT_MAX_RAD = math.radians(35.0)
# MAV_LANDED_STATE
LANDED_STATE_ON_GROUND = 1
LANDED_STATE_IN_AIR = 2
LANDED_STATE_LANDING = 4
_ZERO3 = (0.0, 0.0, 0.0)


class RateLimiter:
    """At most one event per ``interval_s`` per key (explicit time)."""

    def __init__(self, interval_s: float = 1.0) -> None:
        self.interval_s = interval_s
        self._last: dict[str, float] = {}

    def allow(self, key: str, now: float) -> bool:
        """True if an event of this kind may be emitted now (and note it)."""
        last = self._last.get(key)
        if last is not None and now - last < self.interval_s:
            return False
        self._last[key] = now
        return True


@dataclass
class Demand:
    """The active attitude/vertical demand of the onboard loops.

    ``roll, pitch, yaw`` are the (lean-limited) attitude targets [rad];
    ``body_rates`` the body-rate feed-forward or None; ``rate_only`` means
    the attitude was ignored on the wire and the targets integrate the rates.
    Vertical: normalised ``thrust`` if ``use_thrust`` else ``climb_rate``
    [m/s, up].  ``external`` tells a wire setpoint from an internal hold.
    ``yaw_rate`` is a yaw-rate-only feed-forward (PX4); ``hold_xy`` a
    horizontal position (x, y) held by the position loop (PX4 Hold);
    ``sent_s`` the wire setpoint's own stamp [s] (see :meth:`AttitudeReference.receive`).
    """

    roll: float
    pitch: float
    yaw: float
    body_rates: tuple[float, float, float] | None
    rate_only: bool
    use_thrust: bool
    thrust: float
    climb_rate: float
    external: bool
    yaw_rate: float | None = None
    hold_xy: tuple[float, float] | None = None
    sent_s: float | None = None

    @property
    def positive(self) -> bool:
        """A positive thrust or climb rate (ArduPilot's take-off trigger)."""
        return self.thrust > 0.0 if self.use_thrust else self.climb_rate > 0.0


class VerticalLoop:
    """Climb-rate loop (NED), shaped like ArduPilot's ``D_set_pos_target_from_climb_rate``.

    The velocity target moves toward the demanded climb rate at most at
    ``shape_accel`` (WPNAV_ACCEL_Z), the position target integrates it, and

        nu_z = a_ff + PSC_VELZ_P (vz_t + PSC_POSZ_P (z_t - z) - vz)

    with the position error leashed to +-1 m and nu_z clamped to +-accel_limit.
    On (re)initialisation the targets start at the current height and velocity.
    """

    def __init__(self) -> None:
        self.z_target: float | None = None
        self.vz_target = 0.0

    def reset(self) -> None:
        """Forget the targets (re-initialised from the state at the next update)."""
        self.z_target = None

    def update(self, dt: float, z: float, vz: float, climb_rate: float, kpos: float,
               kvel: float, accel_limit: float, shape_accel: float) -> float:
        """Return nu_z [m/s^2, NED] for a climb-rate demand [m/s, up]."""
        if self.z_target is None:
            self.z_target = z
            self.vz_target = vz
        want = -climb_rate
        old = self.vz_target
        step = shape_accel * dt
        if want > old + step:
            vt = old + step
        elif want < old - step:
            vt = old - step
        else:
            vt = want
        self.vz_target = vt
        err = self.z_target + vt * dt - z
        if err > VERTICAL_LEASH_M:
            err = VERTICAL_LEASH_M
        elif err < -VERTICAL_LEASH_M:
            err = -VERTICAL_LEASH_M
        self.z_target = z + err
        nu = (vt - old) / dt + kvel * (vt + kpos * err - vz)
        if nu > accel_limit:
            return accel_limit
        if nu < -accel_limit:
            return -accel_limit
        return nu


class Autopilot:
    """Mode/arming/failsafe state machine plus the simulated airframe.

    Parameters
    ----------
    flavour : Flavour
        Wire identity and mode numbers.
    params : ParamTable
        Parameters (shared with the MAVLink side).
    dt : float
        Simulation step [s].
    """

    def __init__(self, flavour: Flavour, params: ParamTable, dt: float = 1e-3) -> None:
        self.flavour = flavour
        self.params = params
        self.dt = dt
        self.mode = flavour.start_mode
        self.armed = False
        self.crashed = False
        #: Where the vehicle boots and where a non-finite state with no usable position is reset to
        #: (north, east) [m, local NED]; see :meth:`place`.
        self.start_xy: tuple[float, float] = (0.0, 0.0)
        self.state: list[float] = initial_state()
        self.landed = True
        self.counters: Counter[str] = Counter()
        self.outbox: list[tuple[int, str]] = []
        self.limiter = RateLimiter(1.0)
        self.demand: Demand | None = None
        self.demand_time = -math.inf
        self.timed_out = False
        self.vertical = VerticalLoop()
        self.thrust_n = 0.0
        self.throttle_in = 0.0
        self.landed_since: float | None = 0.0
        self.has_flown = False
        self.stream_last = -math.inf
        self.last_setpoint: GuidedSetpoint | None = None
        #: vehicle time of the ground's last HEARTBEAT (None: never seen) and whether its failsafe is on
        self.gcs_last_seen: float | None = None
        self.gcs_failsafe = False
        #: PX4: the mode the user asked for (``nav_state_user_intention``), the one disarming returns to,
        #: the failsafe action flown now, the latched data-link loss action and when it fired
        self.intended_mode = self.mode
        self.mode_after_disarm = self.mode
        self.failsafe_action: LossAction | None = None
        self.dll_action: tuple[LossAction, float] | None = None
        #: vehicle time of arming, and since when PX4's land detector's conditions have held (None: not)
        self.armed_at = -math.inf
        self.landed_conditions_since: float | None = None
        #: ArduCopter: when the take-off's spool-up began (None: not yet), whether it is done
        #: (``FlavourSettings.arming_delay_s``), and its land detector's land_complete: set at arming,
        #: cleared when a take-off's thrust is first applied
        self.spool_started: float | None = None
        self.spooled = False
        self.land_complete = True
        self.refresh_params()
        self.reference = AttitudeReference.for_gains(self.gains)
        self.shaping.reset()

    def place(self, north_m: float, east_m: float) -> None:
        """Put the vehicle at rest on the ground at (north, east) [m] of the local NED frame, heading 0.

        Meant before the first step (a fleet shares one local frame: each
        vehicle starts at its own spot).  The spot also becomes
        :attr:`start_xy`, where a non-finite state without a finite position
        is reset to.
        """
        if not (math.isfinite(north_m) and math.isfinite(east_m)):
            raise ValueError(f"start position must be finite, got ({north_m!r}, {east_m!r})")
        self.start_xy = (float(north_m), float(east_m))
        self.state = initial_state(self.start_xy[0], self.start_xy[1], 0.0, 0.0)

    # ------------------------------------------------------------------ params
    def refresh_params(self) -> None:
        """Re-read the parameter table into the cached values the 1 kHz step uses."""
        p = self.params
        self.believed = p.vehicle_params()
        self.plant = p.plant_params()
        self.body = rigid_body(self.plant)  # what plant_step takes
        self.gains = p.onboard_gains()
        cfg = self.flavour.settings(p)  # the flavour's parameter names, in SI units
        self.cfg = cfg
        self.guid_timeout = cfg.setpoint_timeout_s
        self.angle_max = cfg.lean_max_rad
        self.speed_up = cfg.speed_up_m_s * 100.0  # cm/s, ArduPilot's unit
        self.speed_dn = cfg.speed_dn_m_s * 100.0
        self.land_speed = cfg.land_speed_m_s
        self.disarm_delay = cfg.disarm_preflight_s
        self.kpos = cfg.pos_z_kp
        self.kvel = cfg.vel_z_kp
        self.shape_accel = cfg.accel_z_m_s2
        response = (cfg.attitude_tc_s, cfg.attitude_accel_max_rad_s2, cfg.attitude_angle_p, cfg.attitude_rate_tc_s,
                    cfg.attitude_latency_s, cfg.attitude_rate_ff, cfg.attitude_rate_delay_s)
        if getattr(self, "response_key", None) != response:
            self.response_key = response
            self.shaping = roll_pitch_shaping(*response)
        self.accel_limit = 0.5 * self.believed.gravity_m_s2
        if hasattr(self, "reference"):
            self.reference.configure(self.gains)

    def set_param(self, name: str, value: float) -> float:
        """Set a parameter (see :meth:`ParamTable.set`, raises ParamError) and apply it."""
        stored = self.params.set(name, value)
        self.refresh_params()
        return stored

    # ------------------------------------------------------------------ events
    def say(self, severity: int, text: str) -> None:
        """Queue a STATUSTEXT."""
        self.outbox.append((severity, text[:50]))

    def count(self, kind: str, now: float, text: str | None = None,
              severity: int = SEV_WARNING) -> None:
        """Count an event; emit ``text`` as STATUSTEXT at most once a second per kind."""
        self.counters[kind] += 1
        if text is not None and self.limiter.allow(kind, now):
            self.say(severity, text)

    @property
    def mode_name(self) -> str:
        """Name of the current mode."""
        return self.flavour.mode_name(self.mode)

    @property
    def in_guided(self) -> bool:
        """Whether the current mode accepts SET_ATTITUDE_TARGET."""
        return self.mode in self.flavour.guided_modes

    @property
    def landed_state(self) -> int:
        """MAV_LANDED_STATE for EXTENDED_SYS_STATE: ON_GROUND, LANDING (land modes) or IN_AIR.

        On the ground ON_GROUND, but for ArduCopter's take-off from the first thrust applied (after the
        spool-up, if SIM_ARM_DELAY emulates one: land_complete cleared) to the lift-off."""
        if self.landed:
            # ArduCopter clears land_complete once its take-off has spooled up, still on the ground
            taking_off = (self.flavour.land_complete_until_takeoff and self.armed and not self.land_complete
                          and not self.has_flown)
            if not taking_off:
                return LANDED_STATE_ON_GROUND
        if self.mode in self.flavour.land_modes:
            return LANDED_STATE_LANDING
        return LANDED_STATE_IN_AIR

    @property
    def in_failsafe(self) -> bool:
        """PX4 ``vehicle_status.failsafe``: a failsafe action (Hold or worse) runs now."""
        return self.failsafe_action is not None

    def stream_ok(self, now: float) -> bool:
        """Whether offboard control is available (PX4): the latest setpoint is younger than COM_OF_LOSS_T.

        PX4's ``offboardCheck.cpp`` asks exactly this (``data_is_recent``); the "stream at > 2 Hz for a
        second" of PX4's documentation is advice, not a check.
        """
        return now - self.stream_last < self.cfg.setpoint_timeout_s

    def _note_stream(self, now: float) -> None:
        self.stream_last = now

    # ------------------------------------------------------------------ demands
    def _target_yaw(self) -> float:
        if self.reference.target is not None:
            return self.reference.angles[2]
        return wrap_angle(self.state[8])

    def _install(self, now: float, demand: Demand) -> None:
        """Make ``demand`` active and feed its attitude to the onboard reference."""
        if self.demand is not None and not demand.use_thrust and self.demand.use_thrust:
            self.vertical.reset()  # thrust -> climb rate: re-initialise (D_init_controller)
        self.demand = demand
        self.demand_time = now
        rates: tuple[float | None, float | None, float | None] | None
        if demand.body_rates is not None:
            rates = body_rates_to_euler_rates(demand.roll, demand.pitch, self._held_rates(demand.body_rates))
        elif demand.yaw_rate is not None:
            rates = (None, None, demand.yaw_rate)
        else:
            rates = _ZERO3 if not demand.external else None
        if demand.rate_only:
            rates = rates or _ZERO3
        target = AttitudeTarget(demand.roll, demand.pitch, demand.yaw, rates, 0.0)
        self.reference.receive(now, target, demand.sent_s)

    def _held_rates(self, body_rates: tuple[float, float, float]) -> tuple[float, float, float]:
        """Body rates with a NaN (PX4: an ignored rate) replaced by the vehicle's current body rate.

        PX4's rate controller holds the measured rate on an axis whose setpoint is not finite
        (``MulticopterRateControl::Run``).
        """
        if all(v == v for v in body_rates):
            return body_rates
        s = self.state
        now = euler_rates_to_body_rates(s[6], s[7], (s[9], s[10], s[11]))
        return tuple(now[i] if body_rates[i] != body_rates[i] else body_rates[i] for i in range(3))  # type: ignore

    def _hold_demand(self, climb_rate: float = 0.0) -> Demand:
        """Level at the attitude target's yaw, zero rates, the given climb rate."""
        return Demand(0.0, 0.0, self._target_yaw(), None, False, False, 0.0, climb_rate, False)

    def _hold_position_demand(self) -> Demand:
        """Level, hold the current height and horizontal position (PX4 Hold)."""
        demand = self._hold_demand(0.0)
        demand.hold_xy = (self.state[0], self.state[1])
        return demand

    def _mode_demand(self, now: float | None = None) -> Demand:
        """The demand a mode starts with."""
        if self.mode in self.flavour.land_modes:
            return self._hold_demand(-self.land_speed)
        if self.in_guided:
            if self.flavour.stream_outside_guided and self.last_setpoint is not None and now is not None \
                    and now - self.stream_last <= self.cfg.setpoint_timeout_s:
                # PX4: OFFBOARD flies the setpoint that was being streamed
                return self._setpoint_demand(self.last_setpoint)
            return self._hold_demand(0.0)
        if self.flavour.stream_outside_guided:  # PX4 Hold (AUTO_LOITER)
            return self._hold_position_demand()
        # STABILIZE without a pilot: throttle at minimum, attitude level
        return Demand(0.0, 0.0, self._target_yaw(), None, False, True, 0.0, 0.0, False)

    def handle_setpoint(self, now: float, setpoint: GuidedSetpoint | SetpointRejected) -> bool:
        """Take one decoded SET_ATTITUDE_TARGET (already addressed to us).

        Returns True if it became the active demand.  Ignored (and counted)
        unless armed in a guided mode; an invalid one in that state stops the
        vehicle like ArduPilot's ``mode_guided.init(true)`` (level, hold).
        PX4 flavour: a valid one counts toward the offboard stream in any mode
        and is ignored silently outside OFFBOARD (that is how PX4 is used).
        """
        quiet = self.flavour.stream_outside_guided
        if not isinstance(setpoint, SetpointRejected):
            self._note_stream(now)
            self.last_setpoint = setpoint
        if not self.in_guided:
            self.count("setpoint_not_guided", now,
                       None if quiet else f"SET_ATTITUDE_TARGET ignored: mode {self.mode_name}")
            if quiet and isinstance(setpoint, SetpointRejected):
                self.count(f"setpoint_{setpoint.kind}", now, f"SET_ATTITUDE_TARGET rejected: {setpoint}")
            return False
        if not self.armed:
            self.count("setpoint_not_armed", now, None if quiet else "SET_ATTITUDE_TARGET ignored: disarmed")
            return False
        if isinstance(setpoint, SetpointRejected):
            self.count(f"setpoint_{setpoint.kind}", now, f"SET_ATTITUDE_TARGET rejected: {setpoint}")
            if not quiet and (self.demand is None or self.demand.external):
                self._install(now, self._hold_demand(0.0))  # ArduPilot: mode_guided.init(true)
            return False
        self._install(now, self._setpoint_demand(setpoint))
        self.timed_out = False
        self.counters["setpoint_accepted"] += 1
        return True

    def _setpoint_demand(self, setpoint: GuidedSetpoint) -> Demand:
        """The demand of one valid setpoint (lean-limited)."""
        if setpoint.attitude is None:
            if self.reference.target is not None:
                roll, pitch, yaw = self.reference.angles
            else:
                roll, pitch, yaw = self.state[6], self.state[7], wrap_angle(self.state[8])
            rate_only = True
        else:
            roll, pitch, yaw = setpoint.attitude
            rate_only = False
            if self.angle_max is not None:
                roll, pitch, limited = limit_lean(roll, pitch, self.angle_max)
                if limited:
                    self.counters["lean_limited"] += 1
        return Demand(roll, pitch, yaw, setpoint.body_rates, rate_only, setpoint.use_thrust,
                      setpoint.thrust, setpoint.climb_rate, True, yaw_rate=setpoint.yaw_rate,
                      sent_s=setpoint.sent_s)

    # ------------------------------------------------------------------ commands
    def arm(self, now: float, force: bool = False) -> int:
        """MAV_CMD_COMPONENT_ARM_DISARM param1 = 1; returns a MAV_RESULT."""
        if self.armed:
            return MAV_RESULT_ACCEPTED
        gcs_connected = self.gcs_last_seen is not None and not self.gcs_failsafe
        refusal = self.flavour.arm_refusal(self.mode, self.stream_ok(now), gcs_connected, self.cfg)
        if refusal is not None and not (force and self.flavour.force_arm_skips_checks):
            self.counters["arm_refused"] += 1
            self.say(SEV_WARNING, refusal)
            return self.flavour.refusal_result
        self.armed = True
        self.has_flown = False
        self.crashed = False
        self.reference = AttitudeReference.for_gains(self.gains)
        self.shaping.reset()
        self.vertical.reset()
        self.demand = None
        self.timed_out = False
        self._install(now, self._mode_demand(now))
        self.landed_since = now if self.landed else None
        self.armed_at = now
        self.landed_conditions_since = None
        self.spool_started, self.spooled, self.land_complete = None, self.cfg.arming_delay_s <= 0.0, True
        self.counters["arm"] += 1
        self.say(SEV_INFO, "Arming motors")
        return MAV_RESULT_ACCEPTED

    def disarm(self, now: float, force: bool = False, reason: str = "Disarming motors") -> int:
        """MAV_CMD_COMPONENT_ARM_DISARM param1 = 0; refused in flight unless forced."""
        if not self.armed:
            return MAV_RESULT_ACCEPTED
        if not self.landed and not force:
            self.say(SEV_WARNING, self.flavour.disarm_refusal_text)
            return self.flavour.refusal_result
        self._motors_off()
        self.counters["disarm"] += 1
        self.say(SEV_INFO, reason)
        return MAV_RESULT_ACCEPTED

    def _motors_off(self) -> None:
        if self.armed and self.flavour.failsafe_framework:
            # PX4: the failsafe actions end with the disarm (OnDisarm), the mode returns to the last armable
            # one the user asked for (UserModeIntention::onDisarm); TERMINATION stays
            self.failsafe_action = None
            self.dll_action = None
            if self.mode != getattr(self.flavour, "termination_mode", None):
                self.intended_mode = self.mode_after_disarm
                self.mode = self.intended_mode
        self.armed = False
        self.demand = None
        self.reference = AttitudeReference.for_gains(self.gains)
        self.shaping.reset()
        self.vertical.reset()
        self.thrust_n = 0.0
        self.throttle_in = 0.0

    def set_mode(self, now: float, mode: int) -> int:
        """Switch flight mode; a repeat of the current mode changes nothing.

        The flavour decides what is refused and with which MAV_RESULT.  PX4
        acknowledges an unknown main mode without changing anything (its
        commander matches no branch), so the HEARTBEAT is what tells.  PX4: a
        mode change is the user's intention; it ends the failsafe actions that
        clear on a mode change (``framework.cpp`` ``removeActions``).
        """
        f = self.flavour
        if mode == self.mode and (not f.failsafe_framework or mode == self.intended_mode):
            return MAV_RESULT_ACCEPTED
        if f.ignores_mode(mode):
            self.counters["mode_unknown_ignored"] += 1
            return MAV_RESULT_ACCEPTED
        refusal = f.mode_change_refusal(mode, self.stream_ok(now), self.armed, self.mode)
        if refusal is not None:
            kind = "mode_unsupported" if not f.supports_mode(mode) else "mode_refused"
            self.count(kind, now, refusal)
            return f.refusal_result
        if f.failsafe_framework:
            self.intended_mode = mode
            if mode not in getattr(f, "no_arm_modes", ()):
                self.mode_after_disarm = mode
            self.dll_action = None
            self.failsafe_action = None
        self._enter_mode(now, mode)
        return MAV_RESULT_ACCEPTED

    def _enter_mode(self, now: float, mode: int, demand: Demand | None = None) -> None:
        self.mode = mode
        self.counters["mode_change"] += 1
        self.timed_out = False
        if self.armed:
            self._install(now, demand if demand is not None else self._mode_demand(now))
        self.say(SEV_INFO, f"Mode {self.mode_name}")

    def gcs_heartbeat(self, now: float, sysid: int, mav_type: int) -> None:
        """A HEARTBEAT arrived; the ground's one keeps (or ends) the ground-station failsafe."""
        if not self.flavour.counts_as_gcs(sysid, mav_type, self.cfg):
            return
        self.gcs_last_seen = now
        if self.gcs_failsafe:
            self.gcs_failsafe = False
            self.counters["gcs_failsafe_cleared"] += 1
            self.say(SEV_WARNING, "GCS Failsafe Cleared")

    def _check_gcs_link(self, now: float) -> None:
        """The ground-station failsafe (ArduPilot FS_GCS_*, PX4 NAV_DLL_ACT / COM_DL_LOSS_T).

        Heartbeat-based, as both autopilots: nothing before the ground's first
        HEARTBEAT; once it has been silent for the timeout, the failsafe fires
        once (disarm if landed, else the flavour's action) and stays on until
        the ground's HEARTBEAT returns.  Coming back does not undo the action.
        """
        last = self.gcs_last_seen
        if last is None or self.gcs_failsafe or now - last <= self.cfg.gcs_loss_timeout_s:
            return
        if self.cfg.gcs_loss_action == 0:
            return
        self.gcs_failsafe = True
        self.counters["gcs_failsafe"] += 1
        if not self.armed:
            return
        if self.landed:
            self.disarm(now, force=True, reason="GCS Failsafe: disarming (landed)")
            return
        if self.flavour.failsafe_framework:  # PX4: latched, flown by _px4_failsafe
            action = self.flavour.gcs_loss_action(self.cfg, self.intended_mode)
            if action is not None:
                self.dll_action = (action, now)
            return
        action = self.flavour.gcs_loss_action(self.cfg, self.mode)
        if action is not None:
            self._apply_loss_action(now, action)

    def _px4_failsafe(self, now: float) -> None:
        """PX4's failsafe state machine, once per step (``FailsafeBase::update``, ``getSelectedAction``).

        Active actions: the offboard-loss fallback while the user asked for OFFBOARD and the latest
        setpoint is older than COM_OF_LOSS_T (``checkModeFallback``; clears when setpoints return), and the
        latched data-link loss action (a Hold of COM_FAIL_ACT_T first when it has one).  The worst one
        is flown; none: the user's mode again.  Disarmed: none (``getSelectedAction``).
        """
        if not self.armed:
            return
        active: list[LossAction] = []
        if self.intended_mode in self.flavour.guided_modes and not self.stream_ok(now):
            active.append(self.flavour.loss_action(self.cfg))
        if self.dll_action is not None:
            action, since = self.dll_action
            if now - since < action.hold_first_s:
                hold = self.flavour.hold_action()
                active.append(LossAction(hold.behaviour, hold.mode,
                                         f"Failsafe activated: entering Hold for {round(action.hold_first_s)} seconds",
                                         0.0, hold.severity))
            else:
                active.append(action)
        selected = max(active, key=lambda a: a.severity) if active else None
        current = self.failsafe_action
        if (selected is None and current is None) or (
                selected is not None and current is not None and (selected.behaviour, selected.mode)
                == (current.behaviour, current.mode)):
            return
        self.failsafe_action = selected
        if selected is None:  # cleared: back to what the user asked for
            self.timed_out = False
            self._enter_mode(now, self.intended_mode)
            return
        if self.intended_mode in self.flavour.guided_modes and not self.stream_ok(now) and not self.timed_out:
            self.counters["setpoint_timeout"] += 1
            self.timed_out = True
        self._apply_loss_action(now, selected)

    def _apply_loss_action(self, now: float, action: LossAction) -> None:
        """Carry out a failsafe: hold position, land, or motors off (with the flavour's mode)."""
        self.say(SEV_WARNING, action.text)
        if action.behaviour == "motors_off":
            if self.armed:
                self._motors_off()
                self.counters["disarm"] += 1
            if action.mode is not None:
                self.mode = action.mode
            return
        mode = action.mode if action.mode is not None else self.mode
        demand = self._hold_position_demand() if action.behaviour == "hold_position" else None
        self._enter_mode(now, mode, demand)

    # ------------------------------------------------------------------ the 1 kHz step
    def _control(self, now: float) -> tuple[float, tuple[float, float, float]]:
        """Thrust [N] and torque [N m] for the step starting at ``now``."""
        demand = self.demand
        if not self.armed or demand is None:
            self.throttle_in = 0.0
            return 0.0, _ZERO3
        if self.in_guided and not self.timed_out and not self.flavour.timeout_changes_mode \
                and now - self.demand_time > self.guid_timeout:
            was_external = demand.external
            self._install(now, self._hold_demand(0.0))
            demand = self.demand
            self.timed_out = True
            self.counters["setpoint_timeout"] += 1
            if was_external:
                self.say(SEV_WARNING, "Guided: setpoint timeout, level and hold")
        assert demand is not None
        # idle on the ground until a take-off is asked for, and through ArduCopter's motor start after it
        if (self.landed and not demand.positive) or (not self.spooled and self._spooling(now)):
            self.vertical.reset()
            self.throttle_in = 0.0
            return 0.0, _ZERO3
        self.land_complete = False  # a take-off's (or a flight's) thrust is applied
        ref = self.reference
        if demand.rate_only:
            r, p, y = ref.angles
            er = body_rates_to_euler_rates(r, p, self._held_rates(demand.body_rates or _ZERO3))
            dt = self.dt
            yaw_next = wrap_angle(y + er[2] * dt)
            if demand.body_rates is not None and demand.body_rates[2] != demand.body_rates[2]:
                # PX4, yaw rate not finite: the rate loop holds the measured rate, no yaw torque; the
                # eq. (3) angle loop does the same when its yaw reference is the heading and its rate now
                er = (er[0], er[1], self.state[11])
                yaw_next = wrap_angle(self.state[8])
            ref.angles = (r + er[0] * dt, p + er[1] * dt, yaw_next)
            ref.rates = er
            ref.accels = _ZERO3
        b = self.believed
        s = self.state
        if demand.use_thrust:
            # onboard_control divides by cos(tilt) (ArduPilot's angle boost); a flavour
            # without it gets the thrust as is: pre-multiply by the cosine
            lift = demand.thrust * b.max_thrust_n / b.mass_kg
            if not self.flavour.angle_boost:
                lift *= max(math.cos(s[6]) * math.cos(s[7]), 0.05)
            nu_z = b.gravity_m_s2 - lift
            self.throttle_in = demand.thrust
        else:
            climb = demand.climb_rate
            if demand.external:
                climb = min(max(climb, -self.cfg.speed_dn_m_s), self.cfg.speed_up_m_s)
            nu_z = self.vertical.update(self.dt, s[2], s[5], climb, self.kpos, self.kvel,
                                        self.accel_limit, self.shape_accel)
            t = b.mass_kg * (b.gravity_m_s2 - nu_z) / b.max_thrust_n
            self.throttle_in = 0.0 if t < 0.0 else 1.0 if t > 1.0 else t
        if demand.hold_xy is not None:
            self._hold_attitude(demand.hold_xy, nu_z)
        a, pt, yw = ref.angles
        # the setpoint's own rate feed-forward travels on to the attitude response (ArduCopter's input
        # shaping adds it to its shaped rate); a hold or a rate-only demand has none
        ff = ref.rates if demand.body_rates is not None and demand.hold_xy is None and not demand.rate_only else None
        ref.target = AttitudeTarget(a, pt, yw, ff, nu_z)
        # the autopilot's own attitude response ahead of eq. (3) (ATC_INPUT_TC; 0 = the paper's loop)
        if demand.rate_only:  # the rates are the demand's own and the angles their integral: nothing to filter
            shaped = self.shaping.apply(self.dt, ref)
        else:
            shaped = eq3_reference(ref, self.shaping, self.dt)  # command filter (docs/noise.md), response stage
        return onboard_control(s, shaped, b, self.gains)

    def _spooling(self, now: float) -> bool:
        """ArduCopter's motor start, landed with a take-off asked for: True while no thrust is applied yet.

        No motor interlock for ``arming_delay_s`` after arming (``motors.cpp``), then GUIDED's take-off
        branch spools up for ``spool_up_s`` before it clears land_complete (``mode_guided.cpp``).
        """
        cfg = self.cfg
        if now < self.armed_at + cfg.arming_delay_s:
            return True
        if self.spool_started is None:
            self.spool_started = now
        if now - self.spool_started < cfg.spool_up_s:
            return True
        self.spooled = True
        return False

    def _hold_attitude(self, hold_xy: tuple[float, float], nu_z: float) -> None:
        """Position hold: PD on (x, y) -> accelerations -> eq. (4) angles at the current yaw target."""
        s, cfg, ref = self.state, self.cfg, self.reference
        ax = cfg.vel_xy_kp * (cfg.pos_xy_kp * (hold_xy[0] - s[0]) - s[3])
        ay = cfg.vel_xy_kp * (cfg.pos_xy_kp * (hold_xy[1] - s[1]) - s[4])
        norm = math.hypot(ax, ay)
        if norm > cfg.accel_xy_m_s2:
            ax, ay = ax * cfg.accel_xy_m_s2 / norm, ay * cfg.accel_xy_m_s2 / norm
        yaw = ref.angles[2]
        c, sn = math.cos(yaw), math.sin(yaw)
        k = nu_z - self.believed.gravity_m_s2  # [x'', y''] = (nu_z - g) G(psi) u2 and G = G^-1
        roll, pitch = attitude_from_reduced_inputs((c * ax + sn * ay) / k, (sn * ax - c * ay) / k)
        roll, pitch, _ = limit_lean(roll, pitch, HOLD_TILT_MAX_RAD)
        ref.angles = (roll, pitch, yaw)
        ref.rates = _ZERO3
        ref.accels = _ZERO3

    def step(self, now: float) -> None:
        """Advance the airframe by one step ``dt`` starting at vehicle time ``now``."""
        self._check_gcs_link(now)
        if self.flavour.failsafe_framework:
            self._px4_failsafe(now)
        thrust, torque = self._control(now)
        self.thrust_n = thrust
        prev = self.state
        if thrust == 0.0 and self.landed:
            state = prev  # resting on the ground with the motors off: nothing moves
            on_ground, impact, crash = True, 0.0, crash_check(prev, 0.0)
        else:
            # eq. (1) by RK4, ground contact and the crash checks: the step the offline simulators take
            new, on_ground, impact, crash = plant_step(prev, thrust, torque[0], torque[1], torque[2],
                                                       self.body, self.dt)
            state = list(new)
        t_end = now + self.dt
        if crash == CRASH_NONFINITE:  # NaN or inf somewhere
            self._reset_nonfinite(t_end, prev)
            return
        self.state = state
        if on_ground and not self.landed:
            self.landed_since = t_end
        elif not on_ground:
            self.landed_since = None
            if self.armed:
                self.has_flown = True
        self.landed = on_ground
        if not self.armed:
            return
        if crash != CRASH_NONE:  # ground impact or tilt
            self._crash(t_end, crash_reason(crash, impact))
        elif self.flavour.failsafe_framework:
            self._px4_auto_disarm(t_end)
        elif self.landed and self.landed_since is not None:
            landed_for = t_end - self.landed_since
            delay = self.cfg.disarm_landed_s if self.has_flown else self.cfg.disarm_preflight_s
            if self.mode in self.flavour.land_modes and landed_for >= self.cfg.land_disarm_s:
                self.disarm(t_end, reason="Land complete, disarming")
            elif delay > 0 and landed_for >= delay:
                self.disarm(t_end, reason="Auto disarm: landed")

    def _px4_auto_disarm(self, now: float) -> None:
        """PX4's auto-disarm (``Commander::handleAutoDisarm``) with its land detector (``MulticopterLandDetector``).

        Not yet flown: COM_SPOOLUP_TIME + COM_DISARM_PRFLT after arming, wherever it stands.  After a
        flight, in any mode: landed, i.e. on the ground with the thrust setpoint at or below the
        detector's minimum (MPC_MANTHR_MIN + 0.01 without climb-rate control, as OFFBOARD attitude;
        MPC_THR_MIN + 10 % of the way to hover with it) for LNDMC_TRIG_TIME (its three stages of a
        third each), then COM_DISARM_LAND.
        """
        cfg = self.cfg
        if not self.has_flown:
            if cfg.disarm_preflight_s > 0 and now - self.armed_at >= cfg.disarm_preflight_s:
                self.disarm(now, reason="Disarmed by auto preflight disarming")
            return
        limit = cfg.landed_thrust_max_attitude if self.in_guided else cfg.landed_thrust_max_climb
        if not (self.landed and self.throttle_in <= limit):
            self.landed_conditions_since = None
            return
        if self.landed_conditions_since is None:
            self.landed_conditions_since = now
        if cfg.disarm_landed_s > 0 and now - self.landed_conditions_since >= cfg.land_detect_s + cfg.disarm_landed_s:
            self.disarm(now, reason="Disarmed by landing")

    def _crash(self, now: float, reason: str) -> None:
        self._motors_off()
        self.crashed = True
        self.counters["crash"] += 1
        self.say(SEV_CRITICAL, f"Crash: {reason}")

    def _reset_nonfinite(self, now: float, prev: list[float]) -> None:
        x, y, yaw = prev[0], prev[1], prev[8]
        if not all(math.isfinite(v) for v in (x, y, yaw)):
            (x, y), yaw = self.start_xy, 0.0
        was_armed = self.armed
        self._motors_off()
        self.state = initial_state(x, y, 0.0, yaw)
        self.landed = True
        self.landed_since = now
        self.counters["nonfinite_state"] += 1
        if was_armed:
            self.crashed = True
            self.counters["crash"] += 1
        self.say(SEV_CRITICAL, "Crash: state not finite, reset on ground")
