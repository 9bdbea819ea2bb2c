"""``gcs demo``'s launcher steps with stand-in processes: argv, the order of start and stop, exit codes.

No process is started: :class:`gcs.cli.demo.Child` is replaced by a stand-in that is ready at once,
runs for a few polls and writes what the ground station would (summary.json), so the exit-code rules
(130 interrupted, 4 a death or no summary, else the ground station's code) are checked in milliseconds.
"""

from __future__ import annotations

import json
import threading
from pathlib import Path

import pytest

import gcs.cli.demo as demo
from gcs.cli import build_parser
from gcs.cli.flight import flight_config

pytestmark = pytest.mark.unit


class _Proc:
    def __init__(self) -> None:
        self.returncode: int | None = None


def _stand_in(scenario: str, log: list) -> type:
    """A Child class whose processes behave as ``scenario`` says."""

    class StandIn:
        def __init__(self, name: str, argv: list[str], ready_marker: str | None, log_path: Path) -> None:
            self.name, self.argv, self.ready_marker, self.log_path = name, argv, ready_marker, log_path
            self.proc: _Proc | None = None
            self.ready = threading.Event()
            self.lines = ["starting", "its last words"]
            self.peak_rss_mib, self.cpu_percent = 12.5, 40.0
            self.polls = 0

        def start(self, echo: bool) -> None:
            log.append(("start", self.name))
            self.proc = _Proc()
            if scenario == "vehicle dies" and self.name == "sitl_vehicle":
                self.proc.returncode = -9
                return
            self.ready.set()
            if self.name == "gcs" and scenario != "no summary":
                out = Path(self.argv[self.argv.index("--out") + 1])
                (out / "summary.json").write_text(json.dumps({"rms_position_error_m": 0.004}))

        def alive(self) -> bool:
            if self.name == "sitl_vehicle":
                return scenario != "vehicle dies"
            if self.name == "gcs":
                self.polls += 1
                if scenario == "ctrl-c" and self.polls > 1:
                    raise KeyboardInterrupt
                return self.polls < 3
            return True

        def stop(self, timeout: float = 5.0) -> int | None:
            log.append(("stop", self.name, timeout))
            return 3 if (self.name == "gcs" and scenario == "gcs exits 3") else 0

    return StandIn


def _demo(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, scenario: str, *extra: str) -> tuple[int, list]:
    log: list = []
    monkeypatch.setattr(demo, "Child", _stand_in(scenario, log))
    args = build_parser().parse_args(["demo", "--duration", "3", "--no-offline", "--out", str(tmp_path), *extra])
    return demo.run_demo(args, flight_config(args)), log


def test_a_flight_returns_the_ground_stations_code_and_stops_it_first(tmp_path, monkeypatch, capsys) -> None:  # noqa: ANN001
    code, log = _demo(tmp_path, monkeypatch, "flies")
    assert code == 0
    assert log == [("start", "sitl_vehicle"), ("start", "link"), ("start", "gcs"),
                   ("stop", "gcs", 15.0), ("stop", "link", 5.0), ("stop", "sitl_vehicle", 5.0)]
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["exit_codes"] == {"gcs": 0, "link": 0, "sitl_vehicle": 0}
    assert summary["peak_rss_mib"] == {"sitl_vehicle": 12.5, "link": 12.5, "gcs": 12.5}
    captured = capsys.readouterr()
    assert "demo: sitl_vehicle on udpin:127.0.0.1:" in captured.err and "(uplink 100 ms, downlink 0 ms)" in captured.err
    assert captured.out.startswith("demo: real-time RMS 4.00 mm; exit codes")
    code, _ = _demo(tmp_path, monkeypatch, "gcs exits 3")
    assert code == 3


def test_deaths_interruptions_and_a_missing_summary(tmp_path, monkeypatch, capsys) -> None:  # noqa: ANN001
    code, log = _demo(tmp_path / "dies", monkeypatch, "vehicle dies")
    assert code == 4 and ("start", "gcs") not in log
    assert "demo: sitl_vehicle was killed by SIGKILL; its last line: its last words; stopping the others" \
        in capsys.readouterr().err
    code, _ = _demo(tmp_path / "ctrl-c", monkeypatch, "ctrl-c")
    assert code == 130 and "demo: interrupted, stopping the processes" in capsys.readouterr().err
    code, _ = _demo(tmp_path / "none", monkeypatch, "no summary")
    assert code == 4 and "demo: the ground station wrote no summary" in capsys.readouterr().err


def test_a_fleet_is_three_processes_with_a_connect_per_vehicle(tmp_path, monkeypatch) -> None:  # noqa: ANN001
    monkeypatch.setattr("gcs.flight.fleet.fleet_line", lambda summary, out: "fleet")
    vehicle_port, ground_ports = demo.allocate_ports(3)
    assert len(ground_ports) == 3 and not set(ground_ports) & set(range(vehicle_port, vehicle_port + 3))
    args = build_parser().parse_args(["demo", "--vehicles", "3", "--out", str(tmp_path), "--quiet"])
    ground = demo._ground_child(args, flight_config(args), ground_ports, "px4", None)
    assert [ground.argv[i + 1] for i, a in enumerate(ground.argv) if a == "--connect"] == [
        f"udpout:127.0.0.1:{p}" for p in ground_ports]
    assert ground.argv[ground.argv.index("--autopilot") + 1] == "px4" and "--quiet" in ground.argv
    code, log = _demo(tmp_path, monkeypatch, "flies", "--vehicles", "3")
    assert code == 0 and [entry[1] for entry in log if entry[0] == "start"] == ["sitl_vehicle", "link", "gcs"]
