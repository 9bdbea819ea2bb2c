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
