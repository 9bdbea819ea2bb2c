"""Never abandon an airborne vehicle: link losses through the three real processes, both autopilot flavours.

``sitl_vehicle`` (ArduPilot or PX4 flavour) <- ``link`` (0.1 s uplink; SIGUSR1 toggles a blackout of both
directions) <- ``gcs fly``.  An observer talks straight to the vehicle's port (its HEARTBEATs are an
onboard computer's, which neither autopilot counts as a ground station), so the vehicle is watched while
the link is dark.  Whatever the loss, the vehicle ends on the ground and disarmed, the ground station's
exit code and last line say what happened (docs/link-loss.md), and its files hold the flight up to the
loss.
"""

from __future__ import annotations

import json
import signal
import time
from pathlib import Path

import pytest

from tests.support import M, MavClient, free_udp_port, processes, start_fly, start_link, start_sitl

pytestmark = [pytest.mark.process, pytest.mark.realtime, pytest.mark.slow]

UPLINK_S = 0.1
TELEMETRY_TIMEOUT_S = 1.0
FLAVOURS = ("ardupilot", "px4")


class Watcher(MavClient):
    """An observer with an onboard computer's HEARTBEAT (MAV_TYPE_ONBOARD_CONTROLLER, system 250): not a ground
    station for either autopilot, so it does not hold off their link-loss failsafes."""

    def __init__(self, port: int) -> None:
        super().__init__(port, source_system=250, keepalive=True)

    def announce(self) -> None:
        self.master.mav.heartbeat_send(M.MAV_TYPE_ONBOARD_CONTROLLER, M.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        self._next_hb = time.monotonic() + 1.0

    def armed(self) -> bool:
        hb = self.latest.get("HEARTBEAT")
        return hb is not None and bool(hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)

    def down_and_disarmed(self) -> bool:
        pos = self.latest.get("LOCAL_POSITION_NED")
        return not self.armed() and pos is not None and pos.z > -0.05 and abs(pos.vz) < 0.1


def _fly_until_airborne(tmp_path: Path, flavour: str, *fly_args: str):  # noqa: ANN202 - (procs..., watcher)
    vehicle_port, ground_port = free_udp_port(), free_udp_port()
    out = tmp_path / "fly"
    sitl = start_sitl(vehicle_port, autopilot=flavour)
    link = start_link(ground_port, vehicle_port, "--uplink-delay", str(UPLINK_S))
    gcs = start_fly(f"udpout:127.0.0.1:{ground_port}", out, "--duration", "40", "--autopilot", flavour,
                    "--telemetry-timeout", str(TELEMETRY_TIMEOUT_S), *fly_args)
    watcher = Watcher(vehicle_port)
    gcs.wait_line("armed", 40.0)
    watcher.pump(7.0)  # take-off done (PX4: OFFBOARD 1.5 s after arming), on the lemniscate
    assert watcher.pump_until(5.0, lambda: watcher.latest["LOCAL_POSITION_NED"].z < -0.8)
    return sitl, link, gcs, watcher, out


def _landing_time_bound(flavour: str, height_m: float) -> float:
    """Failsafe timeout + descent + the disarm delay, with a margin [s] (the autopilots' defaults)."""
    if flavour == "ardupilot":
        return 5.0 + height_m / 0.5 + 1.0 + 4.0  # FS_GCS_TIMEOUT, LAND_SPEED 50 cm/s, disarm 1 s after touch-down
    return 1.0 + height_m / 0.7 + 2.0 + 4.0  # COM_OF_LOSS_T -> COM_OBL_RC_ACT Land, MPC_LAND_SPEED, COM_DISARM_LAND


def _check_logs(out: Path) -> dict:
    """summary.json, and a time series with every 100 Hz row up to where the setpoints stopped."""
    summary = json.loads((out / "summary.json").read_text())
    rows = (out / "timeseries.csv").read_text().splitlines()[1:]
    t_stop = summary["setpoints_stopped_at_s"]
    assert float(rows[-1].split(",")[0]) >= t_stop - 0.05
    assert len(rows) >= 0.95 * 100 * t_stop, "the time series up to the loss is there"
    assert (out / "flight.tlog").stat().st_size > 50_000
    return summary


@pytest.mark.parametrize("flavour", FLAVOURS)
def test_five_second_blackout_the_ground_station_lands_it_when_the_link_returns(tmp_path: Path, flavour: str):
    with processes() as procs:
        sitl, link, gcs, watcher, out = _fly_until_airborne(tmp_path, flavour)
        procs += [sitl, link, gcs]
        t_black = time.monotonic()
        link.signal(signal.SIGUSR1)
        watcher.pump(5.0)
        link.signal(signal.SIGUSR1)  # the link is back
        rc = gcs.wait(60.0)
        watcher.pump(1.0)
        assert watcher.down_and_disarmed(), watcher.texts
    summary = _check_logs(out)
    loss = summary["link_loss"]
    print(f"\n{flavour}: 5 s blackout -> {loss['message']}; exit {rc}")
    assert rc == 3 and loss["ended"] == "landed" and 4.0 < loss["outage_s"] < 7.5
    assert "landed and disarmed" in gcs.text()
    assert summary["failsafe"]["params"], "the autopilot's own failsafe was checked before take-off"
    assert not any("Crash" in text for _, text in watcher.texts)
    assert time.monotonic() - t_black < 60.0


@pytest.mark.parametrize("flavour", FLAVOURS)
def test_sixty_second_blackout_the_vehicle_lands_itself_and_the_ground_station_sees_it(tmp_path: Path,
                                                                                      flavour: str):
    with processes() as procs:
        sitl, link, gcs, watcher, out = _fly_until_airborne(tmp_path, flavour)
        procs += [sitl, link, gcs]
        height = -watcher.latest["LOCAL_POSITION_NED"].z
        t_black = time.monotonic()
        link.signal(signal.SIGUSR1)
        landed = watcher.pump_until(60.0, watcher.down_and_disarmed)
        t_landed = time.monotonic()
        watcher.pump(max(0.0, t_black + 60.0 - time.monotonic()))
        assert gcs.alive(), "the ground station is still there, waiting"
        link.signal(signal.SIGUSR1)
        rc = gcs.wait(30.0)
    summary = _check_logs(out)
    print(f"\n{flavour}: 60 s blackout: landed by its own failsafe {t_landed - t_black:.1f} s into it; "
          f"{summary['link_loss']['message']}; exit {rc}")
    assert landed and t_landed - t_black < _landing_time_bound(flavour, height)
    assert rc == 3 and summary["link_loss"]["ended"] == "landed"
    assert not any("Crash" in text for _, text in watcher.texts)


@pytest.mark.parametrize("flavour", FLAVOURS)
def test_permanent_loss_the_vehicle_lands_itself_and_the_ground_station_says_what_it_last_saw(tmp_path: Path,
                                                                                              flavour: str):
    with processes() as procs:
        sitl, link, gcs, watcher, out = _fly_until_airborne(tmp_path, flavour, "--link-loss-wait", "20")
        procs += [sitl, link, gcs]
        height = -watcher.latest["LOCAL_POSITION_NED"].z
        t_black = time.monotonic()
        link.signal(signal.SIGUSR1)  # and never back
        landed = watcher.pump_until(40.0, watcher.down_and_disarmed)
        t_landed = time.monotonic()
        rc = gcs.wait(40.0)
    summary = _check_logs(out)
    text = gcs.text()
    print(f"\n{flavour}: permanent loss: landed by its own failsafe {t_landed - t_black:.1f} s after it; "
          f"ground station exit {rc}: {summary['link_loss']['message']}")
    assert landed and t_landed - t_black < _landing_time_bound(flavour, height)
    assert rc == 4 and summary["link_loss"]["ended"] == "gone"
    assert "last known state" in text and "armed" in text and "altitude" in text
    assert summary["link_loss"]["last_state"]["armed"] is True  # what it last saw: airborne, armed


@pytest.mark.parametrize("flavour", FLAVOURS)
def test_ground_station_killed_the_vehicle_lands_itself(tmp_path: Path, flavour: str):
    with processes() as procs:
        sitl, link, gcs, watcher, out = _fly_until_airborne(tmp_path, flavour)
        procs += [sitl, link]
        height = -watcher.latest["LOCAL_POSITION_NED"].z
        t_kill = time.monotonic()
        gcs.signal(signal.SIGKILL)
        gcs.wait(5.0)
        landed = watcher.pump_until(40.0, watcher.down_and_disarmed)
        t_landed = time.monotonic()
    rows = (out / "timeseries.csv").read_text().splitlines()
    print(f"\n{flavour}: ground station killed: landed by its own failsafe {t_landed - t_kill:.1f} s later; "
          f"{len(rows) - 1} rows in its time series")
    assert landed and t_landed - t_kill < _landing_time_bound(flavour, height)
    assert len(rows) - 1 >= 300  # line-buffered: the rows up to the kill are on disk
    assert not any("Crash" in text for _, text in watcher.texts)


def test_resume_after_a_short_blackout_re_attaches_and_lands_at_the_end(tmp_path: Path):
    """``--on-link-loss hold`` on ArduPilot, blackout shorter than FS_GCS_TIMEOUT: still in GUIDED_NOGPS when the
    link returns, the ground station re-attaches, holds for --duration and lands."""
    with processes() as procs:
        sitl, link, gcs, watcher, out = _fly_until_airborne(
            tmp_path, "ardupilot", "--on-link-loss", "hold", "--link-loss-wait", "30", "--duration", "20")
        procs += [sitl, link, gcs]
        link.signal(signal.SIGUSR1)
        watcher.pump(3.0)
        link.signal(signal.SIGUSR1)
        rc = gcs.wait(90.0)
        watcher.pump(1.0)
        assert watcher.down_and_disarmed(), watcher.texts
    summary = json.loads((out / "summary.json").read_text())
    (after,) = summary["after_link_loss"]
    print(f"\nhold after a 3 s blackout: {summary['link_loss']['message']}; then {after['ended']}, exit {rc}")
    assert summary["link_loss"]["ended"] == "reattach"
    assert after["ended"] in ("landed", "LAND mode", "landed, disarmed by the vehicle")
    assert (Path(after["out"]) / "summary.json").exists()
    assert rc in (0, 3)
