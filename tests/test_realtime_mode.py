"""Real-time mode (``--realtime``, :mod:`link.rtmode`): the report, the bounded busy-wait, and the watchdog.

The watchdog tests start a child that enters the same real-time mode (SCHED_FIFO, pinned to one CPU so
the other stays free, RLIMIT_RTTIME 0.2 s soft / 0.4 s hard) and then spins without ever blocking: the
kernel must stop it within a bounded time.  The child's own spin ends after a few seconds anyway and the
test has a hard timeout, so a missing watchdog fails the test instead of freezing the machine.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

import link.rtmode as rtmode
from link.proxy import SpinBudget

pytestmark = pytest.mark.realtime

ROOT = Path(__file__).resolve().parents[1]
ENV = dict(os.environ, PYTHONPATH=str(ROOT))


def _fifo_permitted() -> bool:
    code = "import os; os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))"
    return subprocess.run([sys.executable, "-c", code], capture_output=True, timeout=30).returncode == 0


needs_fifo = pytest.mark.skipif(
    not sys.platform.startswith("linux") or len(os.sched_getaffinity(0)) < 2 or not _fifo_permitted(),
    reason="needs Linux, two CPUs and permission for SCHED_FIFO",
)

#: The runaway child: real-time mode as the programs enter it, then a spin that never blocks.
RUNAWAY = textwrap.dedent("""
    import os, signal, sys, time
    import link.rtmode as rtmode
    cpu = max(os.sched_getaffinity(0))
    status = rtmode.enter(10, cpu=cpu, rttime_s=(0.2, 0.4), lock=False, warn=lambda line: None)
    assert status.active, status.reason_if_not
    if sys.argv[1] == "blocked":  # the handler cannot run (as in a stuck C loop): only SIGKILL stops it
        signal.pthread_sigmask(signal.SIG_BLOCK, [signal.SIGXCPU])
    t0 = time.monotonic()
    while time.monotonic() - t0 < 4.0:  # never blocks; ends by itself after 4 s (the test's safety net)
        if status.demoted:
            break
    print(f"{time.monotonic() - t0:.3f} {int(status.demoted)} {os.sched_getscheduler(0) & 0xff}", flush=True)
""")


def _runaway(mode: str) -> tuple[subprocess.CompletedProcess, float]:
    t0 = time.monotonic()
    run = subprocess.run([sys.executable, "-c", RUNAWAY, mode], capture_output=True, text=True, env=ENV,
                         timeout=20)
    return run, time.monotonic() - t0


@needs_fifo
def test_a_runaway_loop_is_demoted_at_the_soft_limit():
    """SIGXCPU at 0.2 s of CPU without blocking: the handler puts the process back on the normal scheduler."""
    run, _ = _runaway("handled")
    assert run.returncode == 0, run.stderr
    spun, demoted, policy = run.stdout.split()
    assert demoted == "1" and int(policy) == os.SCHED_OTHER
    assert 0.15 <= float(spun) <= 1.0, f"spun {spun} s at SCHED_FIFO"


@needs_fifo
def test_a_runaway_loop_that_ignores_the_warning_is_killed_at_the_hard_limit():
    """With SIGXCPU blocked (a stuck C loop never runs the Python handler) the kernel kills it at 0.4 s."""
    run, wall = _runaway("blocked")
    assert run.returncode == -signal.SIGKILL, (run.returncode, run.stdout, run.stderr)
    assert run.stdout == ""
    assert wall < 5.0


@needs_fifo
def test_link_realtime_is_reported(tmp_path: Path):
    """``link --realtime``: one line says what is in force; the stats JSON records it."""
    stats = tmp_path / "stats.json"
    proc = subprocess.Popen([sys.executable, "-m", "link", "--ground", "udpin:127.0.0.1:0", "--vehicle",
                             "udpout:127.0.0.1:9", "--stats-json", str(stats), "--realtime", "--cpu", "0",
                             "--stats-interval", "0"], stderr=subprocess.PIPE, text=True, env=ENV)
    try:
        first = proc.stderr.readline()
        assert "<->" in first  # the ready line stays the first line
        second = proc.stderr.readline()
        assert "real-time mode: SCHED_FIFO 48, memory locked" in second and "cpu 0" in second
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=10) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
    doc = json.loads(stats.read_text())
    assert doc["realtime"]["requested"] and doc["realtime"]["active"]
    assert doc["realtime"]["priority"] == rtmode.PRIORITY["link"] and doc["realtime"]["cpu"] == 0
    assert doc["realtime"]["locked"] and not doc["realtime"]["demoted"]


def test_refused_real_time_is_one_warning_line():
    """Without the permission (an unprivileged user, or RLIMIT_RTPRIO 0): one line, normal scheduler."""
    code = textwrap.dedent("""
        import os, resource
        import link.rtmode as rtmode
        if os.geteuid() == 0:
            os.setgroups([]); os.setgid(65534); os.setuid(65534)  # nobody: no CAP_SYS_NICE
        resource.setrlimit(resource.RLIMIT_RTPRIO, (0, 0))
        lines = []
        status = rtmode.enter(10, lock=False, warn=lines.append)
        print(len(lines), int(status.active), os.sched_getscheduler(0) & 0xff)
        print(lines[0] if lines else "")
    """)
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=ENV, timeout=30)
    assert run.returncode == 0, run.stderr
    counts, line = run.stdout.splitlines()
    assert counts.split() == ["1", "0", str(os.SCHED_OTHER)]
    assert line.startswith("warning: real-time mode: SCHED_FIFO 10 not permitted") and "normal scheduler" in line


def test_report_and_cpu_option():
    status = rtmode.RealtimeStatus()
    assert set(status.to_dict()) == {"requested", "active", "priority", "locked", "cpu", "reason_if_not",
                                     "rttime_limit_s", "demoted"}
    with pytest.raises(ValueError, match="not one of this process's CPUs"):
        rtmode.parse_cpu("4096")
    with pytest.raises(ValueError, match="wants a CPU number"):
        rtmode.parse_cpu("one")
    assert rtmode.parse_cpu(str(min(os.sched_getaffinity(0)))) == min(os.sched_getaffinity(0))
    assert rtmode.PRIORITY["link"] > rtmode.PRIORITY["sitl_vehicle"] > rtmode.PRIORITY["gcs"]
    assert max(rtmode.PRIORITY.values()) < 50  # below the kernel's threaded interrupt handlers


def test_spin_budget_bounds_the_busy_wait():
    """Spinning whenever allowed for 10 s of loop iterations of 50 us uses at most duty + burst of the time."""
    budget = SpinBudget(duty=0.25, burst=0.005)
    spun = 0.0
    step = 50e-6
    for _ in range(200_000):
        spinning = budget.allows()
        budget.account(step, spinning)
        spun += step if spinning else 0.0
    assert spun <= 0.25 * 10.0 + 0.005 + step
    assert spun >= 0.2 * 10.0  # and it does spin when it may
    assert budget.denied > 0
