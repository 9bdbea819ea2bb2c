"""Fixtures and marker rules of the whole suite.

Every test carries a layer marker (registered in ``pyproject.toml``):
``unit`` (pure, in-process, fast), ``sim`` (in-process offline simulations,
seconds each), ``process`` (starts the project's programs as real processes),
``realtime`` (real-time flights through sockets; with ``process`` when it starts
them) or ``autopilot`` (a real ArduPilot/PX4 SITL, skipped without one);
``slow`` may be added to any.  A test without a layer marker is a collection
error, so a selection such as ``-m unit`` or ``-m "not slow"`` leaves no test out
by accident.

After each test every process started through :class:`tests.support.Proc` that
is still running is killed; if the test had passed, it then fails in teardown:
a test must not leave a process behind.
"""

from __future__ import annotations

import os
from collections.abc import Iterator

import pytest

from tests.support import procs as _procs
from tests.support.witness import SleepWitness

LAYERS = ("unit", "sim", "process", "realtime", "autopilot")


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    missing = [item.nodeid for item in items if not any(item.get_closest_marker(m) for m in LAYERS)]
    if missing:
        raise pytest.UsageError(f"tests without a layer marker ({', '.join(LAYERS)}): {missing}")


def pytest_runtest_setup(item: pytest.Item) -> None:
    found = os.environ.get("ARDUPILOT_SITL") or os.environ.get("PX4_SITL_DIR")
    if item.get_closest_marker("autopilot") and not found:
        pytest.skip("no real autopilot SITL: set ARDUPILOT_SITL or PX4_SITL_DIR")


@pytest.fixture
def machine() -> Iterator[SleepWitness]:
    """A 100 Hz sleeper beside a real-time test (:class:`tests.support.witness.SleepWitness`): how late the
    machine itself woke up, so that a VM stall is not read as the loop's own lateness."""
    with SleepWitness() as witness:
        yield witness


@pytest.fixture(autouse=True)
def _no_process_left(request: pytest.FixtureRequest) -> Iterator[None]:
    yield
    left = _procs.reap()
    report = getattr(request.node, "rep_call", None)
    if left and report is not None and report.passed:
        pytest.fail(f"the test left processes running (killed now): {left}")


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item: pytest.Item, call: pytest.CallInfo[None]) -> Iterator[None]:
    outcome = yield
    report = outcome.get_result()
    if report.when == "call":
        item.rep_call = report  # type: ignore[attr-defined]
