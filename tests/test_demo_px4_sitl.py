"""``gcs demo --px4-sitl DIR``: the plumbing, with a stand-in for PX4's SITL executable.

``tests/support/fake_px4`` takes PX4's daemon command line and the environment that picks PX4's SIH
quadrotor, and runs the project's SITL in PX4 flavour behind it, sending to UDP 14550 as PX4's
ground-station MAVLink instance does.  What a real PX4 does is flown in ``tests/test_real_px4.py``.
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest

from gcs.cli import px4_sitl
from gcs.cli.ardupilot_sitl import ReadyState
from gcs.config import ConfigError
from tests.support import PY, ROOT, Proc, run_module

FAKE = ROOT / "tests" / "support" / "fake_px4"


def _build(tmp_path: Path) -> Path:
    """A PX4 SITL build directory whose bin/px4 is the stand-in."""
    build = tmp_path / "px4_sitl_default"
    (build / "bin").mkdir(parents=True)
    (build / "etc" / "init.d-posix").mkdir(parents=True)
    (build / "etc" / "init.d-posix" / "rcS").write_text("# PX4's start-up script\n")
    (build / "bin" / "px4").symlink_to(FAKE)
    return build


@pytest.mark.process
@pytest.mark.realtime
def test_the_demo_starts_px4_without_realtime_priority_waits_flies_and_stops_it(tmp_path: Path) -> None:
    build = _build(tmp_path)
    record_path = tmp_path / "record.json"
    out = tmp_path / "out"
    env = {"FAKE_PX4_RECORD": str(record_path)}
    proc = Proc([PY, "-m", "gcs", "demo", "--px4-sitl", str(build), "--duration", "10", "--out", str(out),
                 "--quiet"], name="gcs demo", env=env)
    proc.wait(150.0)
    text = proc.text()
    assert proc.returncode == 0, text
    record = json.loads(record_path.read_text())
    assert record["argv"][1:] == ["-d", "-i", "0", "-w", record["cwd"], str(build.resolve() / "etc")]
    assert record["env"] == px4_sitl.PX4_ENV  # the SIH quadrotor, airframe 10040
    assert record["realtime_allowed"] is False  # as root too: CAP_SYS_NICE dropped, RLIMIT_RTPRIO 0
    workdir = Path(record["cwd"])
    assert workdir.parent == Path(tempfile.gettempdir()) and workdir.name.startswith("gcs-demo-px4-")
    assert not workdir.exists() and (out / "px4-logs" / "00_00_00.ulg").exists()  # removed, its logs kept
    assert record["signal"] == "SIGTERM" and record["exit_code"] == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["exit_codes"] == {"gcs": 0, "px4": 0, "link": 0}
    assert summary["autopilot"] == "px4" and summary["bounded"] is True
    ready = summary["px4_sitl"]["ready"]
    assert ready["gps_fix_type"] >= 3 and "LOCAL_POSITION_NED" in ready["conditions"]
    assert "binds its MAVLink UDP ports" in text and "on every interface" in text  # said once
    lines = proc.lines
    ready_line = next(i for i, line in enumerate(lines) if "PX4 ready after" in line)
    first_gcs = next(i for i, line in enumerate(lines) if line.startswith("[gcs]"))
    assert ready_line < first_gcs  # the ground station started only once PX4 was ready


@pytest.mark.unit
def test_a_build_directory_is_checked_and_found_from_the_environment(tmp_path: Path, monkeypatch) -> None:  # noqa: ANN001
    monkeypatch.delenv(px4_sitl.ENV_VAR, raising=False)
    with pytest.raises(ConfigError, match="PX4_SITL_DIR"):
        px4_sitl.resolve_build("")
    with pytest.raises(ConfigError, match="no such directory"):
        px4_sitl.resolve_build(str(tmp_path / "missing"))
    with pytest.raises(ConfigError, match="no executable bin/px4"):
        px4_sitl.resolve_build(str(tmp_path))
    build = _build(tmp_path)
    monkeypatch.setenv(px4_sitl.ENV_VAR, str(build))
    assert px4_sitl.resolve_build(None) == build.resolve()
    (build / "etc" / "init.d-posix" / "rcS").unlink()
    with pytest.raises(ConfigError, match="rcS"):
        px4_sitl.resolve_build(str(build))


@pytest.mark.unit
def test_emulator_options_are_refused_in_one_line(tmp_path: Path) -> None:
    build = _build(tmp_path)
    proc = run_module("gcs", "demo", "--px4-sitl", str(build), "--attitude-response", "px4", "--out",
                      str(tmp_path / "out"))
    assert proc.returncode == 2 and proc.stderr.count("\n") == 1 and "--attitude-response" in proc.stderr


@pytest.mark.unit
def test_a_child_started_without_realtime_priority_cannot_take_sched_fifo() -> None:
    """What PX4 would do at start (SCHED_FIFO for its threads) is refused, also when the demo runs as root."""
    probe = ("import os\ntry:\n    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))\n"
             "    print('allowed')\nexcept PermissionError:\n    print('refused')\n")
    result = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=30,
                            preexec_fn=px4_sitl.without_realtime_priority)  # noqa: PLW1509
    assert result.stdout.strip() == "refused", result.stderr


@pytest.mark.unit
def test_px4_is_ready_with_a_local_position_a_fix_and_its_pre_arm_bit() -> None:
    state = ReadyState(autopilot="px4")
    assert state.missing() == ["no LOCAL_POSITION_NED yet (no local position estimate)", "no GPS_RAW_INT yet",
                               "no SYS_STATUS yet"]
    state = ReadyState(autopilot="px4", position_seen=True, gps_fix_type=3, satellites=10, prearm_healthy=False)
    assert state.missing() == ["pre-arm checks failing"]
    state.prearm_healthy = True
    assert state.missing() == [] and "local position valid" in state.describe()
