"""The test helpers themselves: NaN-aware comparison, ports, and the process wrapper's waits and cleanup."""

from __future__ import annotations

import math
import re
import signal

import numpy as np
import pytest

from tests.support import PY, Proc, free_udp_ports, udp_socket, vehicle_counter
from tests.support import procs as support_procs
from tests.support.arrays import max_abs_difference


@pytest.mark.unit
def test_max_abs_difference_lets_no_one_sided_nan_through() -> None:
    a = np.array([1.0, 2.0, np.nan, np.inf])
    assert max_abs_difference(a, a.copy()) == 0.0  # NaN against NaN, inf against inf: equal
    assert max_abs_difference(a, a + np.array([0.0, 0.5, 0.0, 0.0])) == 0.5
    b = a.copy()
    b[0] = np.nan  # NaN on one side only
    assert max_abs_difference(a, b) == math.inf and max_abs_difference(b, a) == math.inf
    c = a.copy()
    c[2] = 3.0  # a number where the other has NaN
    assert max_abs_difference(a, c) == math.inf
    d = a.copy()
    d[3] = -np.inf
    assert max_abs_difference(a, d) == math.inf
    assert max_abs_difference(a, a[:3]) == math.inf
    assert max_abs_difference(np.array([]), np.array([])) == 0.0


@pytest.mark.unit
def test_free_udp_ports_are_consecutive_and_held_when_asked() -> None:
    base, held = free_udp_ports(3, hold=True)
    try:
        assert [s.getsockname() for s in held] == [("127.0.0.1", base + k) for k in range(3)]
        with pytest.raises(OSError):
            udp_socket(base + 1)
    finally:
        for s in held:
            s.close()
    base, held = free_udp_ports(2)
    assert held == []
    udp_socket(base).close()  # free again


SCRIPT = "import sys, time; print('one'); print('ready 42', flush=True); print('two', flush=True); time.sleep(60)"


@pytest.mark.process
def test_proc_waits_for_lines_and_stops() -> None:
    p = Proc([PY, "-c", SCRIPT], name="script")
    try:
        t, line = p.wait_line(re.compile(r"ready (\d+)"), 20.0)
        assert line == "ready 42" and t > 0
        assert p.wait_for("ready", 5.0) == "ready 42"
        assert p.wait_for(lambda ln: ln.startswith("t"), 5.0) == "two"  # after the last one returned
        with pytest.raises(AssertionError, match="no line matching 'never'"):
            p.wait_for("never", 0.3)
        assert p.alive()
    finally:
        rc = p.stop(5.0)
    assert rc == -signal.SIGTERM and not p.alive()
    assert p.lines[:3] == ["one", "ready 42", "two"]


@pytest.mark.process
def test_an_exit_before_the_line_fails_at_once_and_reap_kills_what_is_left() -> None:
    quitter = Proc([PY, "-c", "print('bye')"], name="quitter")
    with pytest.raises(AssertionError, match="quitter exited"):
        quitter.wait_line("never", 20.0)
    sleeper = Proc([PY, "-c", "import time; time.sleep(60)"], name="sleeper")
    assert sleeper.alive()
    assert support_procs.reap() == ["sleeper"]
    assert not sleeper.alive()


@pytest.mark.unit
def test_a_zero_check_on_a_counter_the_vehicle_does_not_have_fails() -> None:
    assert vehicle_counter({}, "setpoint_timeout") == 0  # not printed: zero
    assert vehicle_counter({"crash": 2}, "crash") == 2
    with pytest.raises(AssertionError, match="no counter 'setpoint_timed_out'"):
        vehicle_counter({}, "setpoint_timed_out")
