"""The paper's loop in your own simulator: eq. (7) predictor + eq. (15) law, tau = 0.1 s, the eq. (17) mission.

Your plant here is a point-mass quadrotor whose attitude follows the commanded
angles through a critically damped loop (eq. 3's form, k_p = 900, k_d = 60,
with the commanded rates as feed-forward); its inputs arrive tau late.  Swap
``plant_step`` for your own vehicle.  Run: ``python docs/examples/paper_loop.py``.
"""

import math
from collections import deque

from gcs import ControllerConfig, GroundController, LemniscateMission, inputs_from_attitude, reduced_derivative

TAU, DT, G = 0.1, 1e-3, 9.81


def plant_derivative(x, cmd, ff):
    """x = (z, psi, dz, dpsi, x, y, dx, dy) NED + (roll, pitch, droll, dpitch); cmd: the delayed command."""
    acc = [ff[i] + 900.0 * (ang - x[8 + i]) + 60.0 * (rate - x[10 + i])  # eq. (3): PD + feed-forward
           for i, (ang, rate) in enumerate(((cmd.roll, cmd.roll_rate), (cmd.pitch, cmd.pitch_rate)))]
    u1, u2 = (cmd.thrust_accel, cmd.yaw_accel), inputs_from_attitude(x[8], x[9])  # eq. (4) inverted
    return reduced_derivative(x[:8], u1, u2, G) + [x[10], x[11], *acc]  # eq. (5)


def plant_step(x, cmd, prev, dt):
    """One RK4 step with the command held; theta_dd_d from successive received rates."""
    ff = ((cmd.roll_rate - prev.roll_rate) / dt, (cmd.pitch_rate - prev.pitch_rate) / dt)
    k1 = plant_derivative(x, cmd, ff)
    k2 = plant_derivative([a + 0.5 * dt * b for a, b in zip(x, k1)], cmd, ff)
    k3 = plant_derivative([a + 0.5 * dt * b for a, b in zip(x, k2)], cmd, ff)
    k4 = plant_derivative([a + dt * b for a, b in zip(x, k3)], cmd, ff)
    return [a + dt / 6.0 * (b + 2.0 * c + 2.0 * d + e) for a, b, c, d, e in zip(x, k1, k2, k3, k4)]


def fly(scheme="paper", duration_s=50.0):
    """Fly the mission; returns the RMS position error over 5-45 s [m] (against the truth)."""
    controller = GroundController(ControllerConfig(scheme=scheme, tau=TAU), LemniscateMission())
    s, sq, n = [0.0] * 12, 0.0, 0
    pipe = deque()  # the link: commands wait tau before the plant sees them
    prev = hover = controller.update(0.0, s[:8]).command
    for k in range(round(duration_s / DT)):
        t = k * DT
        pipe.append((t + TAU, controller.update(t, s[:8]).command))  # one tick, explicit time, no I/O
        while len(pipe) > 1 and pipe[1][0] <= t + 1e-12:
            pipe.popleft()
        cmd = pipe[0][1] if pipe[0][0] <= t + 1e-12 else hover
        s, prev = plant_step(s, cmd, prev, DT), cmd
        if 5.0 <= t <= 45.0:
            x_d, y_d, z_d, _ = controller.mission.derivatives(t + DT, order=0)[0]
            sq, n = sq + (s[0] - z_d) ** 2 + (s[4] - x_d) ** 2 + (s[5] - y_d) ** 2, n + 1
        if abs(s[8]) > 1.4 or abs(s[9]) > 1.4:  # past 80 degrees of tilt: diverged
            return math.inf
    return math.sqrt(sq / n)


if __name__ == "__main__":
    for name in ("paper", "none"):
        print(f"{name}: RMS position error 5-45 s: {fly(name) * 1e3:.3f} mm")
