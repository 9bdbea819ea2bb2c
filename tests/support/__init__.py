"""Shared helpers of the tests: processes, one MAVLink client, ports, datagrams, the reference plant.

Import them from here (``from tests.support import MavClient, start_sitl``) or from
the submodules; ``tests/conftest.py`` adds the fixtures and the markers' checks.
"""

from __future__ import annotations

import os

os.environ["MAVLINK20"] = "1"  # before anything imports pymavlink.mavutil

from tests.support.mavlink import (  # noqa: E402
    ALL_RATES_IGNORED,
    HOVER_ATTITUDE,
    PX4_LAND,
    PX4_LOITER,
    PX4_OFFBOARD,
    M,
    MavClient,
    deadline,
    quat_from_euler,
    tlog_messages,
    vehicle,
)
from tests.support.ports import free_tcp_port, free_udp_port, free_udp_ports, udp_socket  # noqa: E402
from tests.support.procs import (  # noqa: E402
    PY,
    ROOT,
    STARTUP_TIMEOUT_S,
    LinkProc,
    Proc,
    no_stray_processes,
    processes,
    rss_kb,
    run_demo,
    run_module,
    running,
    start_fly,
    start_link,
    start_sitl,
    summary_counters,
    vehicle_counter,
)

__all__ = [
    "ALL_RATES_IGNORED", "HOVER_ATTITUDE", "M", "PX4_LAND", "PX4_LOITER", "PX4_OFFBOARD", "PY", "ROOT",
    "STARTUP_TIMEOUT_S", "LinkProc", "MavClient", "Proc", "deadline", "free_tcp_port", "free_udp_port",
    "free_udp_ports", "no_stray_processes", "processes", "quat_from_euler", "rss_kb", "run_demo", "run_module",
    "running", "start_fly", "start_link", "start_sitl", "summary_counters", "tlog_messages", "udp_socket", "vehicle",
    "vehicle_counter",
]
