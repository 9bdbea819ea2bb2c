"""``sitl_vehicle --vehicles N``: several vehicles in one process on one 1 kHz loop.

In-process tests of the shared step code (explicit fake clock) and of the
fleet's construction, then one real process with three vehicles on
consecutive UDP ports of 127.0.0.1 talked to by pymavlink, and the bad
command lines.
"""

from __future__ import annotations

import math
import signal
import socket
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import pytest

from sitl_vehicle.autopilot import Autopilot
from sitl_vehicle.cli import _build_servers, _open_all, settings_from_args, vehicle_urls
from sitl_vehicle.flavour import ARDUPILOT
from sitl_vehicle.fleet import SitlFleet
from sitl_vehicle.paramtable import ParamTable
from sitl_vehicle.server import StartupError
from tests.support import M, MavClient, deadline, free_udp_ports, run_module, start_sitl

GUIDED_NOGPS = 20
#: Tolerance on the reported start positions [m].
POSITION_TOL_M = 0.05


class FakeClock:
    """A wall clock [s] the test moves by hand."""

    def __init__(self, now: float) -> None:
        self.now = now

    def __call__(self) -> float:
        return self.now


@contextmanager
def fleet_servers(*args: str) -> Iterator[list[Any]]:
    """The servers ``main`` would build for ``--vehicles ...`` (real sockets, no loop), closed afterwards."""
    settings = settings_from_args(list(args))
    conns = _open_all(settings)
    try:
        yield _build_servers(settings, conns, None)
    finally:
        for conn in conns:
            conn.close()


# ---------------------------------------------------------------------------- in process
@pytest.mark.unit
def test_step_due_runs_what_is_due_and_the_fleet_shares_it() -> None:
    base, _ = free_udp_ports(2)
    with fleet_servers("--vehicles", "2", "--mavlink", f"udpin:127.0.0.1:{base}") as servers:
        clock = FakeClock(0.0)
        for server in servers:  # drive both by hand from one origin
            server.clock_fn = clock
            server.step_clock.origin = server.boot_wall = 100.0
        a, b = servers
        clock.now = 99.9995
        assert a.step_due() == 0
        clock.now = 100.0
        assert a.step_due() == 1 and a.step_clock.steps_run == 1
        clock.now = 100.0034  # steps 1, 2, 3 are due: run back to back
        assert a.step_due() == 3 and a.step_clock.sim_time() == pytest.approx(0.004)
        assert a.lateness.count == 4 and a.lateness.max_s == pytest.approx(0.0024)
        fleet = SitlFleet(servers, clock=clock)
        assert fleet.next_due() == pytest.approx(100.0)  # b has not run yet
        assert fleet.step_due() == 4 and b.step_clock.steps_run == 4  # a is up to date: b catches up
        assert fleet.next_due() == pytest.approx(100.004)
        assert fleet.step_due() == 0


@pytest.mark.unit
def test_fleet_vehicles_get_ports_sysids_seeds_positions_and_one_origin() -> None:
    base, _ = free_udp_ports(3)
    args = ("--vehicles", "3", "--mavlink", f"udpin:127.0.0.1:{base}", "--sysid", "5", "--seed", "2",
            "--spacing", "4", "--param", "GUID_TIMEOUT=2")
    assert vehicle_urls(settings_from_args(list(args))) == [f"udpin:127.0.0.1:{base + i}" for i in range(3)]
    with fleet_servers(*args) as servers:
        assert [s.config.sysid for s in servers] == [5, 6, 7]
        assert [s.config.seed for s in servers] == [2, 3, 4]
        assert [s.config.label for s in servers] == ["sitl_vehicle[5]", "sitl_vehicle[6]", "sitl_vehicle[7]"]
        assert [s.ap.state[:3] for s in servers] == [[0.0, 0.0, 0.0], [0.0, 4.0, 0.0], [0.0, 8.0, 0.0]]
        assert len({s.boot_wall for s in servers}) == 1
        assert len({id(s.ap.params) for s in servers}) == 3  # own parameters, same values
        assert all(s.ap.params.get("GUID_TIMEOUT") == 2.0 for s in servers)
    with fleet_servers("--mavlink", f"udpin:127.0.0.1:{base}") as (single,):
        assert single.config.label == "sitl_vehicle" and single.ap.state[1] == 0.0


@pytest.mark.unit
def test_port_in_use_closes_the_ports_already_opened() -> None:
    base, _ = free_udp_ports(3)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as blocker:
        blocker.bind(("127.0.0.1", base + 2))
        settings = settings_from_args(["--vehicles", "3", "--mavlink", f"udpin:127.0.0.1:{base}"])
        with pytest.raises(StartupError, match=f"127.0.0.1:{base + 2}.*port in use"):
            _open_all(settings)
    for i in range(2):  # a plain bind fails while pymavlink's (SO_REUSEADDR) socket is still open
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as again:
            again.bind(("127.0.0.1", base + i))


@pytest.mark.unit
def test_place_sets_the_start_and_a_nonfinite_reset_returns_there() -> None:
    ap = Autopilot(ARDUPILOT, ParamTable())
    ap.place(0.0, 8.0)
    assert ap.state[:3] == [0.0, 8.0, 0.0] and ap.start_xy == (0.0, 8.0)
    ap.state[1] = math.nan  # no usable position: back to the start spot
    ap.step(0.0)
    assert ap.state[:3] == [0.0, 8.0, 0.0] and ap.counters["nonfinite_state"] == 1
    ap.state[0], ap.state[1], ap.state[5] = 1.5, 9.0, math.inf  # finite position: reset where it is
    ap.step(0.001)
    assert ap.state[:3] == [1.5, 9.0, 0.0] and ap.counters["nonfinite_state"] == 2
    with pytest.raises(ValueError):
        ap.place(0.0, math.nan)


@pytest.mark.unit
def test_home_position_is_each_vehicles_own_start_spot() -> None:
    from sitl_vehicle import globalpos

    sent: dict[str, Any] = {}

    class Recorder:
        def home_position_send(self, lat: int, lon: int, alt: int, x: float, y: float, *rest: Any) -> None:
            sent.update(lat=lat, lon=lon, alt=alt, x=x, y=y)

    ap = Autopilot(ARDUPILOT, ParamTable())
    assert globalpos.send(Recorder(), "HOME_POSITION", ap, 0)
    lon_at_origin = sent["lon"]
    ap.place(0.0, 8.0)
    assert globalpos.send(Recorder(), "HOME_POSITION", ap, 0)
    assert (sent["x"], sent["y"]) == (0.0, 8.0)
    lat0 = ARDUPILOT.home[0]
    metres_per_deg_lon = math.radians(1.0) * globalpos.EARTH_RADIUS_M * math.cos(math.radians(lat0))
    assert (sent["lon"] - lon_at_origin) * 1e-7 * metres_per_deg_lon == pytest.approx(8.0, abs=0.02)


# ---------------------------------------------------------------------------- a real process
def _armed(hb: Any) -> bool:
    return bool(hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)


@pytest.mark.process
def test_three_vehicles_in_one_process() -> None:
    base, _ = free_udp_ports(3)
    proc = start_sitl(base, "--vehicles", "3", "--sysid", "5", "--spacing", "4", "--quiet")
    clients: list[MavClient] = []
    try:
        line = proc.ready_line
        assert line == (f"sitl_vehicle: ardupilot sysid 5..7 on udpin:127.0.0.1:{base}..{base + 2} "
                        "(3 vehicles, 4 m apart east)")
        clients = [MavClient(f"udpin:127.0.0.1:{base + i}") for i in range(3)]
        with deadline(15):
            for i, client in enumerate(clients):
                hb = client.heartbeat(target=5 + i, timeout=3.0)
                assert hb is not None and hb.get_srcComponent() == 1 and not _armed(hb)
                pos = client.recv("LOCAL_POSITION_NED", 2.0)
                assert pos is not None and pos.get_srcSystem() == 5 + i
                assert abs(pos.x) < POSITION_TOL_M and abs(pos.y - 4.0 * i) < POSITION_TOL_M, pos
            middle = clients[1]
            ack = middle.command(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, GUIDED_NOGPS, target=6)
            assert ack is not None and ack.result == M.MAV_RESULT_ACCEPTED
            ack = middle.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1, target=6)
            assert ack is not None and ack.result == M.MAV_RESULT_ACCEPTED
            hb = middle.heartbeat(_armed, timeout=3.0, target=6)
            assert hb is not None and hb.custom_mode == GUIDED_NOGPS
            for i in (0, 2):
                hb = clients[i].heartbeat(target=5 + i, timeout=3.0)
                assert hb is not None and not _armed(hb) and hb.custom_mode == 0, hb
        assert proc.stop(10.0, signal.SIGINT) == 0, proc.text()
        assert "Traceback" not in proc.text(), proc.text()
    finally:
        for client in clients:
            client.close()
        proc.stop()


@pytest.mark.parametrize("args", [
    ["--vehicles", "0"],
    ["--vehicles", "3", "--sysid", "254"],
    ["--vehicles", "2", "--mavlink", "tcpin:127.0.0.1:5760"],
    ["--spacing", "nan"],
])
@pytest.mark.process
def test_bad_fleet_options_exit_2_with_one_line(args: list[str]) -> None:
    r = run_module("sitl_vehicle", *args, timeout=30)
    assert r.returncode == 2, r
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("sitl_vehicle: error:"), r.stderr
    assert "Traceback" not in r.stderr
