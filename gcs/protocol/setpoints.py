"""What the ground station streams outside its control law, as the wire carries it.

Before the mission's first setpoint the ground sends level setpoints at fixed thrusts: zero (idle) while
the arming is acknowledged, then :data:`SPOOL_THRUST` while an ArduCopter starts its motors
(``gcs.flight.mission.wait_for_motors``).  ``gcs replay`` finds the mission's start after both.
"""

#: Normalised thrust of the idle setpoints.
IDLE_THRUST = 0.0
#: Normalised thrust streamed, level, while the ground waits for the motors after arming: positive, so
#: that ArduCopter's GUIDED takes it as a take-off and spools up, and far below any hover thrust.
SPOOL_THRUST = 0.05
