"""``--robust``: what the ground station adds to the paper's scheme for a real autopilot (beyond the paper).

The paper's predictor (eq. 7) assumes the vehicle is the reduced model (5): a double integrator
whose attitude *is* the commanded eq. (4) attitude, after exactly tau.  A real ArduCopter or PX4
differs in three ways that the recorded flights measure (docs/robust.md):

* its airframe has air drag, an acceleration -c v (fitted on the recorded flights: ArduPilot's SITL
  0.255 1/s, PX4 SIH 0.957 1/s) that the double integrator does not have: the prediction error follows the
  velocity, the paper's scheme tracks at tens of millimetres;
* its attitude follows the target through its own shaping: ArduCopter, fed the body-rate
  feed-forward, follows after a short latency; PX4 ignores the rates next to an attitude and
  follows through a first-order lag of about 0.19 s;
* its thrust is not exactly the hover thrust the ground believes, and the link's delay is not
  exactly the tau it was given;
* its navigation filter's velocity is not exactly its position's rate (ArduCopter's EKF3: 15-18 mm/s).

:func:`robust_controller` turns these into one :class:`~gcs.control.controller.ControllerConfig`:
bias estimation, drag in the predictor and the law with an online estimate started from the
autopilot's prior, the autopilot's attitude lag in the predictor, the velocity-offset observer (with the
velocity map where the autopilot's filter has a steady one), and a
horizon of the measured round trip plus the vehicle's own latency (``vehicle_latency_s``, used where the
delay is measured).
Everything else, gains included, stays the paper's.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

from gcs.control.controller import ControllerConfig

#: The velocity-offset observer's bandwidth under ``--robust`` [Hz] (docs/robust.md): slow next to the
#: loop (the law's 2-5 rad/s), fast enough to follow an EKF's offset that wanders over tens of seconds.
ROBUST_VELOCITY_OFFSET_HZ = 0.2


@dataclass(frozen=True)
class VehicleModel:
    """What ``--robust`` assumes of an autopilot before the flight corrects it.

    Attributes
    ----------
    attitude_lag_s : float
        First-order roll/pitch lag of the attitude behind the commanded target [s], with the
        ground's body-rate feed-forward as sent (0: it follows, as ArduCopter does with the rates).
    latency_s : float
        The vehicle's own delay from a setpoint's arrival to its effect on the attitude [s]; added
        to the measured round trip to make the prediction horizon.
    drag_prior_per_s : float
        Where the online drag estimate starts [1/s] (the autopilot simulator's airframe; a real
        airframe differs, and the estimate moves to it in flight).
    velocity_map : bool
        Whether the navigation filter has a steady velocity map, so that ``--velocity-map`` is on (ArduCopter's
        EKF3: -1.5 %, -1.1 deg in both recorded flights; PX4's EKF2 gave -17 % to +4 % and -3 to +1.5 deg over
        parts of its two, no steady map).  The estimate starts at zero in flight (a prior would be wrong for
        the emulator, whose position is its velocity's integral).
    """

    attitude_lag_s: float
    latency_s: float
    drag_prior_per_s: float
    velocity_map: bool = False
    #: The autopilot parameters of the vehicle the model was fitted on (name -> value): a vehicle whose
    #: parameters differ by more than :data:`MODEL_PARAM_TOLERANCE` has another attitude loop, and the
    #: ground says so before flight.
    fitted_on: tuple[tuple[str, float], ...] = ()


#: Relative difference of a ``fitted_on`` parameter beyond which the model is not this vehicle's.
MODEL_PARAM_TOLERANCE = 0.1


def model_mismatch(model: VehicleModel, vehicle_params: dict[str, float | None]) -> dict[str, tuple[float, float]]:
    """The ``fitted_on`` parameters the vehicle reports with another value: name -> (fitted, vehicle's).

    Parameters the vehicle did not report (None or absent) are not counted.
    """
    out = {}
    for name, fitted in model.fitted_on:
        value = vehicle_params.get(name)
        if value is not None and abs(value - fitted) > MODEL_PARAM_TOLERANCE * abs(fitted):
            out[name] = (fitted, float(value))
    return out


#: ArduCopter's latency for the horizon (round trip + this): the recorded ground-station flights' attitude echo
#: (roll against the sent roll, 8-45 s: 112 and 113 ms, :mod:`gcs.control.echo_delay`) less their TIMESYNC
#: round trip (103.5 ms).  The identification flight's 24.8 ms (the emulator's SIM_ATT_LATENCY) is the delay
#: of its chirps and doublets, which move faster than the lemniscate; the echo in flight corrects either.
ARDUPILOT_ECHO_LATENCY_S = 0.009

#: Fitted on the recorded identification flights (``gcs identify``, docs/identification.md) and the
#: recorded ground-station flights (drag, docs/robust.md).  ``paper``: the reduced model itself.
#: The same numbers are the calibrated emulator's (sitl_vehicle.response), but ArduPilot's latency (above);
#: tests/test_robust.py checks that they agree.
VEHICLE_MODELS = {
    "paper": VehicleModel(0.0, 0.0, 0.0),
    "ardupilot": VehicleModel(0.0, ARDUPILOT_ECHO_LATENCY_S, 0.255, velocity_map=True),  # EKF3's map: B7
    "px4": VehicleModel(0.1868, 0.0309, 0.957, fitted_on=(("MC_ROLL_P", 4.0), ("MC_PITCH_P", 4.0))),
}


def vehicle_model_for(name: str) -> VehicleModel:
    """The model of an autopilot profile or an emulator preset (``ardupilot*`` / ``px4*``; else ``paper``)."""
    for key in ("ardupilot", "px4"):
        if name.startswith(key):
            return VEHICLE_MODELS[key]
    return VEHICLE_MODELS["paper"]


def robust_controller(config: ControllerConfig, model: VehicleModel) -> ControllerConfig:
    """The ``--robust`` version of ``config`` for a vehicle described by ``model``.

    Bias and drag estimation on, the drag estimate starting at the model's prior unless ``config``
    already gives a drag, the attitude lag unless ``config`` gives one or models a cascade
    (``--attitude-cascade``), the vehicle's latency for the measured horizon unless ``config``
    gives one (``--vehicle-latency``), and the horizon then measured in flight from the attitude's echo
    (``estimate_horizon``, not with a cascade).  Only the ``paper`` scheme has a predictor to extend; the others are
    returned unchanged.
    """
    if config.scheme != "paper":
        return config
    return replace(
        config,
        estimate_bias=True,
        estimate_drag=True,
        drag_per_s=config.drag_per_s if config.drag_per_s > 0.0 else model.drag_prior_per_s,
        attitude_lag_s=(config.attitude_lag_s if config.attitude_lag_s > 0.0
                    else 0.0 if config.cascade_p_per_s > 0.0 else model.attitude_lag_s),
        vehicle_latency_s=config.vehicle_latency_s if config.vehicle_latency_s > 0.0 else model.latency_s,
        velocity_offset_hz=config.velocity_offset_hz if config.velocity_offset_hz > 0.0 else ROBUST_VELOCITY_OFFSET_HZ,
        velocity_map=config.velocity_map or model.velocity_map,
        estimate_horizon=True,
    )
