"""Every command the ground sends in an offline run (the rate feed-forward is not in the time series)."""

from __future__ import annotations

import numpy as np

from gcs.sim import offline
from gcs.sim.offline import SimulationConfig


def flight_commands(config: SimulationConfig) -> np.ndarray:
    """Run ``config`` on the reference path; rows (t, roll, pitch, roll_rate, pitch_rate) [s, rad, rad/s].

    The loop is :func:`gcs.sim.offline.simulate`'s own (``_ReferenceLoop``), with its uplink watched:
    what is recorded is what the vehicle receives, ``up_delay`` later.
    """
    loop = offline._ReferenceLoop(config)
    sent = []
    send = loop.send

    def record(t, target):  # noqa: ANN001
        sent.append((t, target.roll, target.pitch, target.euler_rates[0], target.euler_rates[1]))
        send(t, target)

    loop.send = record
    for i in range(loop.steps):
        t = i * loop.dt
        if i % loop.every == 0:
            loop.ground_tick(t)
        loop.deliver(t)
        loop.vehicle_step(t)
    return np.array(sent)
