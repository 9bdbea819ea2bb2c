"""Delay-compensating ground station for quadrotors: the paper's predictor (eq. 7) and law (eq. 15).

The public API is the control mathematics, for use in your own loop or
simulator (``docs/api.md``, runnable example ``docs/examples/paper_loop.py``).
Everything is pure: explicit times, no clocks, no I/O.

Reduced state (every ``measured_state``): ``(z, psi, dz, dpsi, x, y, dx, dy)``
in NED (+z down) [m, rad, m/s, rad/s]; inputs ``u1 = (nu_z, nu_psi)``
[m/s^2, rad/s^2], ``u2 = (nu_x, nu_y)`` [-] (eq. 4).

Controller
    GroundController, ControllerConfig, ControllerStep, AttitudeCommand, SafetyLimits
Pieces
    StatePredictor (eq. 7), backstepping_control, BacksteppingGains, ControlOutput (eq. 15),
    LemniscateMission (eq. 17), reduced_derivative (eqs. 5-6), attitude_from_inputs,
    inputs_from_attitude (eq. 4)
Stability
    check_predictor_gains, paper_predictor_gain, rightmost_root (Lemma 3, eq. 10),
    check_sampled_predictor, UnstablePredictorGains
"""

from gcs.control.backstepping import BacksteppingGains, ControlOutput, backstepping_control
from gcs.control.controller import (
    AttitudeCommand,
    ControllerConfig,
    ControllerStep,
    GroundController,
    SafetyLimits,
)
from gcs.control.predictor import StatePredictor
from gcs.control.reduced_model import attitude_from_inputs, inputs_from_attitude, reduced_derivative
from gcs.control.stability import (
    UnstablePredictorGains,
    check_predictor_gains,
    check_sampled_predictor,
    paper_predictor_gain,
    rightmost_root,
)
from gcs.control.trajectory import LemniscateMission

__all__ = [
    "AttitudeCommand",
    "BacksteppingGains",
    "ControlOutput",
    "ControllerConfig",
    "ControllerStep",
    "GroundController",
    "LemniscateMission",
    "SafetyLimits",
    "StatePredictor",
    "UnstablePredictorGains",
    "attitude_from_inputs",
    "backstepping_control",
    "check_predictor_gains",
    "check_sampled_predictor",
    "inputs_from_attitude",
    "paper_predictor_gain",
    "reduced_derivative",
    "rightmost_root",
]
