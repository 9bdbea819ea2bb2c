"""The time_boot_ms -> ground clock mapping: stamp + the smallest transit over a sliding window."""

from __future__ import annotations

import random
from collections import deque

import pytest

from gcs.flight.mavlink_client import SampleClock

pytestmark = pytest.mark.unit


def test_offset_is_the_minimum_transit_over_the_window_and_resets_on_reboot() -> None:
    rng = random.Random(1)
    clock = SampleClock(window=50)
    recent: deque[float] = deque(maxlen=50)
    stamp = 1.0
    for i in range(5000):
        stamp += 0.01
        if i == 2500:  # the vehicle rebooted: its stamps start again
            stamp = 0.5
            recent.clear()
        arrival = stamp + 3.0 + rng.expovariate(200.0)  # clock offset 3 s plus a random transit
        recent.append(arrival - stamp)
        assert abs(clock.ground_time(stamp, arrival) - min(stamp + min(recent), arrival)) < 1e-12


def test_unstamped_sample_keeps_its_arrival_time() -> None:
    assert SampleClock().ground_time(0.0, 12.5) == 12.5
    assert SampleClock().ground_time(float("nan"), 12.5) == 12.5


@pytest.mark.parametrize("rate", [-0.0173, 0.01])
def test_a_vehicle_clock_at_another_rate_still_maps_to_the_sample_time(rate: float) -> None:
    """PX4's SITL clock ran 1.7 % slow in the recorded flights: the window's minimum alone made samples look 90 ms old.

    The vehicle's stamps run at (1 + rate) times the ground's rate, so arrival - stamp changes by about -rate per
    second.  With the rate estimated the mapped time stays within 4 ms of when the sample was really taken, once 4 s
    of stamps are in.  A slow clock is what defeats the window's minimum alone (its oldest sample is then the
    minimum); a fast one it survives.
    """
    rng = random.Random(2)
    clock = SampleClock()
    worst_late, worst_naive = 0.0, 0.0
    naive = SampleClock(rate_threshold=1e9)  # the window's minimum alone
    for i in range(6000):  # 60 s at 100 Hz
        taken = 10.0 + 0.01 * i  # ground time the sample was taken
        stamp = taken * (1.0 + rate) - 9.5  # the vehicle's clock
        arrival = taken + 0.002 + rng.expovariate(300.0)
        mapped = clock.ground_time(stamp, arrival)
        old = naive.ground_time(stamp, arrival)
        if i > 400:
            worst_late = max(worst_late, abs(mapped - taken))
            worst_naive = max(worst_naive, abs(old - taken))
    assert worst_late < 0.004, worst_late
    if rate < 0.0:
        assert worst_naive > 0.04  # what the window's minimum alone gave


@pytest.mark.parametrize("key, naive_at_least_ms", [("px4", 50.0), ("ardupilot", 0.0)])
def test_recorded_flights_samples_are_mapped_to_when_they_were_taken(key: str, naive_at_least_ms: float) -> None:
    """The recorded real flights' ATTITUDE (arrival times and time_boot_ms, tests/data/drag_flights.npz).

    PX4's SITL clock ran 1.7 % slow: with the window's minimum alone its samples looked 88 ms old (what made
    the paper's scheme oscillate on the real PX4, docs/robust.md); the rate-aware mapping gives the few
    milliseconds of transit the identification flight measured without a link.  ArduCopter's clock keeps the
    ground's rate and both mappings agree.
    """
    from pathlib import Path

    import numpy as np

    d = np.load(Path(__file__).parent / "data" / "drag_flights.npz")
    t, boot = d[f"{key}_attitude_t"].astype(float), d[f"{key}_attitude_boot_s"]
    for clock, bound_ms in ((SampleClock(), 10.0), (SampleClock(rate_threshold=1e9), None)):
        ages = np.array([ta - clock.ground_time(b, ta) for b, ta in zip(boot, t)])[400:] * 1e3
        if bound_ms is not None:
            assert np.median(ages) < bound_ms and np.percentile(ages, 99) < 2 * bound_ms
        else:
            assert np.median(ages) >= naive_at_least_ms
