"""The simulated autopilot: modes, arming, guided setpoints, failsafes and physics.

Everything here takes the vehicle time ``now`` [s since boot] explicitly; it
never reads a clock and never touches a socket.  The real-time loop
(:mod:`sitl_vehicle.server`) calls :meth:`Autopilot.step` once per 1 ms
simulation step, hands it decoded messages, and sends what it leaves in
:attr:`Autopilot.outbox` (STATUSTEXTs).

Behaviour (ArduCopter conventions, see ``mode_guided.cpp``):

* Boots landed, disarmed, in the flavour's start mode (STABILIZE).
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
    CRASH_IMPACT_SPEED_M_S,
    CRASH_TILT_RAD,
    apply_ground_contact,
    body_rates_to_euler_rates,
    initial_state,
    rk4_step,
)
from sitl_vehicle.flavour import Flavour
from sitl_vehicle.onboard import (
    AttitudeReference,
    AttitudeTarget,
    FirstOrderShaping,
    onboard_control,
    wrap_angle,
)
from sitl_vehicle.paramtable import ParamTable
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
#: Time landed in LAND before the automatic disarm [s].
LAND_DISARM_DELAY_S = 1.0
_COS_CRASH_TILT = math.cos(CRASH_TILT_RAD)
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
        self.refresh_params()
        self.reference = AttitudeReference(gap_s=self.gains.derivative_gap_s)
        self.shaping.reset()

    # ------------------------------------------------------------------ params
    def refresh_params(self) -> None:
        """Re-read the parameter table into the cached values the 1 kHz step uses."""
        p = self.params
        self.believed = p.vehicle_params()
        self.plant = p.plant_params()
        self.gains = p.onboard_gains()
        self.guid_options = int(p.get("GUID_OPTIONS"))
        self.guid_timeout = p.get("GUID_TIMEOUT")
        self.angle_max = math.radians(p.get("ANGLE_MAX") / 100.0)
        self.speed_up = p.get("WPNAV_SPEED_UP")
        self.speed_dn = p.get("WPNAV_SPEED_DN")
        self.land_speed = p.get("LAND_SPEED") / 100.0
        self.disarm_delay = p.get("DISARM_DELAY")
        self.kpos = p.get("PSC_POSZ_P")
        self.kvel = p.get("PSC_VELZ_P")
        self.shape_accel = p.get("WPNAV_ACCEL_Z") / 100.0
        tc = p.get("ATC_INPUT_TC")
        if not hasattr(self, "shaping") or self.shaping.time_constant_s != tc:
            self.shaping = FirstOrderShaping(tc)
        self.accel_limit = 0.5 * self.believed.gravity_m_s2
        if hasattr(self, "reference"):
            self.reference.gap_s = self.gains.derivative_gap_s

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
        if demand.body_rates is not None:
            rates = body_rates_to_euler_rates(demand.roll, demand.pitch, demand.body_rates)
        else:
            rates = _ZERO3 if not demand.external else None
        if demand.rate_only:
            rates = rates or _ZERO3
        target = AttitudeTarget(demand.roll, demand.pitch, demand.yaw, rates, 0.0)
        self.reference.receive(now, target)

    def _hold_demand(self, climb_rate: float = 0.0) -> Demand:
        """Level at the attitude target's yaw, zero rates, the given climb rate."""
        return Demand(0.0, 0.0, self._target_yaw(), None, False, False, 0.0, climb_rate, False)

    def _mode_demand(self) -> Demand:
        """The demand a mode starts with."""
        if self.mode == self.flavour.land_mode:
            return self._hold_demand(-self.land_speed)
        if self.in_guided:
            return self._hold_demand(0.0)
        # STABILIZE without a pilot: throttle at minimum, attitude level
        return Demand(0.0, 0.0, self._target_yaw(), None, False, True, 0.0, 0.0, False)

    def handle_setpoint(self, now: float, setpoint: GuidedSetpoint | SetpointRejected) -> bool:
        """Take one decoded SET_ATTITUDE_TARGET (already addressed to us).

        Returns True if it became the active demand.  Ignored (and counted)
        unless armed in a guided mode; an invalid one in that state stops the
        vehicle like ArduPilot's ``mode_guided.init(true)`` (level, hold).
        """
        if not self.in_guided:
            self.count("setpoint_not_guided", now,
                       f"SET_ATTITUDE_TARGET ignored: mode {self.mode_name}")
            return False
        if not self.armed:
            self.count("setpoint_not_armed", now, "SET_ATTITUDE_TARGET ignored: disarmed")
            return False
        if isinstance(setpoint, SetpointRejected):
            self.count(f"setpoint_{setpoint.kind}", now, f"SET_ATTITUDE_TARGET rejected: {setpoint}")
            if self.demand is None or self.demand.external:
                self._install(now, self._hold_demand(0.0))
            return False
        if setpoint.attitude is None:
            if self.reference.target is not None:
                roll, pitch, yaw = self.reference.angles
            else:
                roll, pitch, yaw = self.state[6], self.state[7], wrap_angle(self.state[8])
            rate_only = True
        else:
            roll, pitch, yaw = setpoint.attitude
            rate_only = False
            roll, pitch, limited = limit_lean(roll, pitch, self.angle_max)
            if limited:
                self.counters["lean_limited"] += 1
        demand = Demand(roll, pitch, yaw, setpoint.body_rates, rate_only, setpoint.use_thrust,
                        setpoint.thrust, setpoint.climb_rate, True)
        self._install(now, demand)
        self.timed_out = False
        self.counters["setpoint_accepted"] += 1
        return True

    # ------------------------------------------------------------------ commands
    def arm(self, now: float, force: bool = False) -> int:
        """MAV_CMD_COMPONENT_ARM_DISARM param1 = 1; returns a MAV_RESULT."""
        if self.armed:
            return MAV_RESULT_ACCEPTED
        if self.mode == self.flavour.land_mode and not force:
            self.say(SEV_WARNING, f"Arm: Mode not armable ({self.mode_name})")
            return MAV_RESULT_FAILED
        self.armed = True
        self.crashed = False
        self.reference = AttitudeReference(gap_s=self.gains.derivative_gap_s)
        self.shaping.reset()
        self.vertical.reset()
        self.demand = None
        self.timed_out = False
        self._install(now, self._mode_demand())
        self.landed_since = now if self.landed else None
        self.counters["arm"] += 1
        self.say(SEV_INFO, "Arming motors")
        return MAV_RESULT_ACCEPTED

    def disarm(self, now: float, force: bool = False, reason: str = "Disarming motors") -> int:
        """MAV_CMD_COMPONENT_ARM_DISARM param1 = 0; refused in flight unless forced."""
        if not self.armed:
            return MAV_RESULT_ACCEPTED
        if not self.landed and not force:
            self.say(SEV_WARNING, "Disarm refused: in flight (use force)")
            return MAV_RESULT_FAILED
        self._motors_off()
        self.counters["disarm"] += 1
        self.say(SEV_INFO, reason)
        return MAV_RESULT_ACCEPTED

    def _motors_off(self) -> None:
        self.armed = False
        self.demand = None
        self.reference = AttitudeReference(gap_s=self.gains.derivative_gap_s)
        self.shaping.reset()
        self.vertical.reset()
        self.thrust_n = 0.0
        self.throttle_in = 0.0

    def set_mode(self, now: float, mode: int) -> int:
        """Switch flight mode; a repeat of the current mode changes nothing."""
        if mode == self.mode:
            return MAV_RESULT_ACCEPTED
        if not self.flavour.supports_mode(mode):
            self.count("mode_unsupported", now, f"Mode change to {mode} failed: unsupported")
            return MAV_RESULT_FAILED
        self.mode = mode
        self.counters["mode_change"] += 1
        self.timed_out = False
        if self.armed:
            self._install(now, self._mode_demand())
        self.say(SEV_INFO, f"Mode {self.mode_name}")
        return MAV_RESULT_ACCEPTED

    # ------------------------------------------------------------------ the 1 kHz step
    def _control(self, now: float) -> tuple[float, tuple[float, float, float]]:
        """Thrust [N] and torque [N m] for the step starting at ``now``."""
        demand = self.demand
        if not self.armed or demand is None:
            self.throttle_in = 0.0
            return 0.0, _ZERO3
        if self.in_guided and not self.timed_out and now - self.demand_time > self.guid_timeout:
            was_external = demand.external
            self._install(now, self._hold_demand(0.0))
            demand = self.demand
            self.timed_out = True
            self.counters["setpoint_timeout"] += 1
            if was_external:
                self.say(SEV_WARNING, "Guided: setpoint timeout, level and hold")
        assert demand is not None
        if self.landed and not demand.positive:
            self.vertical.reset()
            self.throttle_in = 0.0
            return 0.0, _ZERO3
        ref = self.reference
        if demand.rate_only:
            r, p, y = ref.angles
            er = body_rates_to_euler_rates(r, p, demand.body_rates or _ZERO3)
            dt = self.dt
            ref.angles = (r + er[0] * dt, p + er[1] * dt, wrap_angle(y + er[2] * dt))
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
                climb = min(max(climb, -self.speed_dn / 100.0), self.speed_up / 100.0)
            nu_z = self.vertical.update(self.dt, s[2], s[5], climb, self.kpos, self.kvel,
                                        self.accel_limit, self.shape_accel)
            t = b.mass_kg * (b.gravity_m_s2 - nu_z) / b.max_thrust_n
            self.throttle_in = 0.0 if t < 0.0 else 1.0 if t > 1.0 else t
        a, pt, yw = ref.angles
        ref.target = AttitudeTarget(a, pt, yw, None, nu_z)
        # the autopilot's own attitude response ahead of eq. (3) (ATC_INPUT_TC; 0 = the paper's loop)
        shaped = self.shaping.apply(self.dt, ref)
        return onboard_control(s, shaped, b, self.gains)

    def step(self, now: float) -> None:
        """Advance the airframe by one step ``dt`` starting at vehicle time ``now``."""
        thrust, torque = self._control(now)
        self.thrust_n = thrust
        prev = self.state
        if thrust == 0.0 and self.landed:
            state = prev  # resting on the ground with the motors off: nothing moves
            on_ground, impact = True, 0.0
        else:
            state = rk4_step(prev, thrust, torque, self.plant, self.dt)
            contact = apply_ground_contact(state, thrust, self.plant)
            state, on_ground, impact = contact.state, contact.on_ground, contact.impact_speed_m_s
        t_end = now + self.dt
        total = sum(state)
        if total - total != 0.0:  # NaN or inf somewhere
            self._reset_nonfinite(t_end, prev)
            return
        self.state = state
        if on_ground and not self.landed:
            self.landed_since = t_end
        elif not on_ground:
            self.landed_since = None
        self.landed = on_ground
        if not self.armed:
            return
        if impact > CRASH_IMPACT_SPEED_M_S:
            self._crash(t_end, f"ground impact at {impact:.1f} m/s")
        elif math.cos(state[6]) * math.cos(state[7]) < _COS_CRASH_TILT:
            self._crash(t_end, f"tilt past {math.degrees(CRASH_TILT_RAD):.0f} deg")
        elif self.landed and self.landed_since is not None:
            landed_for = t_end - self.landed_since
            if self.mode == self.flavour.land_mode and landed_for >= LAND_DISARM_DELAY_S:
                self.disarm(t_end, reason="Land complete, disarming")
            elif self.disarm_delay > 0 and landed_for >= self.disarm_delay:
                self.disarm(t_end, reason="Auto disarm: landed")

    def _crash(self, now: float, reason: str) -> None:
        self._motors_off()
        self.crashed = True
        self.counters["crash"] += 1
        self.say(SEV_CRITICAL, f"Crash: {reason}")

    def _reset_nonfinite(self, now: float, prev: list[float]) -> None:
        x, y, yaw = prev[0], prev[1], prev[8]
        if not all(math.isfinite(v) for v in (x, y, yaw)):
            x = y = yaw = 0.0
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
