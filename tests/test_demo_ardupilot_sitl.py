"""``gcs demo --ardupilot-sitl PATH``: the plumbing, with a stand-in for ArduCopter's SITL executable.

``tests/support/fake_arducopter`` takes ArduCopter's SITL command line and runs the project's SITL in
ArduPilot flavour behind it, sending to the ``--serial0 udpclient:`` address; the project's SITL reports
no GPS fix and its EKF in constant-position mode until ``SIM_GPS1_LCKTIME`` (set in the defaults file,
as a user would set ArduPilot's own parameter of that name), so the demo's wait for the EKF has
something to wait for.  The flags checked are the ones ArduPilot's EKF3 sets
(``NavEKF3_core::updateFilterStatus``): what a real ArduCopter reports is flown in
``tests/test_real_ardupilot.py``.
"""

from __future__ import annotations

import json
import os
import sys
import tempfile
from pathlib import Path

import pytest

from gcs.cli import ardupilot_sitl
from gcs.config import ConfigError
from tests.support import PY, ROOT, Proc, run_module

FAKE = ROOT / "tests" / "support" / "fake_arducopter"
#: The GPS fix (and the EKF's use of it) comes this long after the stand-in's vehicle boots [s].
LOCK_TIME_S = 7
#: The flags of the wait (EKF_STATUS_FLAGS) as ArduPilot's EKF3 sets them and a real ArduCopter V4.7.0-dev SITL
#: reported them to the demo's wait (2026-12-18, README "Flying a real ArduPilot"): first uninitialised, then
#: without GPS (AID_NONE: constant-position mode, no horizontal position), then navigating on GPS (AID_ABSOLUTE).
EKF_UNINITIALISED = 0x0400
EKF_NO_GPS = 0x00A7
EKF_ON_GPS = 0x033F


def _defaults(tmp_path: Path, lock_time_s: int) -> Path:
    """A defaults file in ArduPilot's format: some of its stock SITL copter defaults and the GPS lock time."""
    path = tmp_path / "copter.parm"
    path.write_text("FRAME_CLASS     1\nFRAME_TYPE\t0\n# comments as in ArduPilot's files\n"
                    f"MOT_THST_HOVER  0.39\nSIM_GPS1_LCKTIME {lock_time_s}\n")
    return path


def _run(tmp_path: Path, *extra: str, lock_time_s: int = LOCK_TIME_S, timeout: float = 150.0) -> tuple[Proc, dict]:
    """``python -m gcs demo --ardupilot-sitl FAKE`` to its end; the process and the stand-in's record."""
    record = tmp_path / "record.json"
    env = {"FAKE_ARDUCOPTER_RECORD": str(record), "PATH": os.pathsep.join((str(Path(PY).parent),
                                                                          os.environ.get("PATH", "")))}
    proc = Proc([PY, "-m", "gcs", "demo", "--ardupilot-sitl", str(FAKE), "--ardupilot-defaults",
                 str(_defaults(tmp_path, lock_time_s)), "--out", str(tmp_path / "out"), "--quiet", *extra],
                name="gcs demo", env=env)
    proc.wait(timeout)
    return proc, json.loads(record.read_text())


@pytest.mark.process
@pytest.mark.realtime
def test_the_demo_waits_for_the_ekf_flies_and_stops_the_stand_in(tmp_path: Path) -> None:
    proc, record = _run(tmp_path, "--duration", "10", "--robust")
    text = proc.text()
    assert proc.returncode == 0, text
    out = tmp_path / "out"
    summary = json.loads((out / "summary.json").read_text())
    # ArduCopter's command line: + model, real time, wiped EEPROM, the defaults, MAVLink to the link on 127.0.0.1
    argv = record["argv"][1:]
    pairs = dict(zip(argv[::1], argv[1::1]))
    assert pairs["--model"] == "+" and pairs["--speedup"] == "1" and "-w" in argv
    assert pairs["--defaults"] == str(tmp_path / "copter.parm")
    assert pairs["--serial0"].startswith("udpclient:127.0.0.1:")
    for n in ardupilot_sitl.TCP_SERIALS:  # no TCP listener on every interface
        assert pairs[f"--serial{n}"] == "none"
    assert int(pairs["--rc-in-port"]) != 5501
    assert record["params"] == {"SIM_GPS1_LCKTIME": LOCK_TIME_S}  # the simulator parameter of the defaults file
    # it stayed the demo's child, ran in its own temporary directory, and got SIGTERM at the end
    assert record["ppid"] == proc.pid
    workdir = Path(record["cwd"])
    assert workdir == Path(summary["ardupilot_sitl"]["workdir"])
    assert workdir.parent == Path(tempfile.gettempdir()) and workdir.name.startswith("gcs-demo-arducopter-")
    assert not workdir.exists()  # removed afterwards, its logs kept
    assert (out / "ardupilot-logs" / "00000001.BIN").read_text().endswith(f"pid {record['pid']}\n")
    assert record["signal"] == "SIGTERM" and record["exit_code"] == 0
    assert summary["exit_codes"] == {"gcs": 0, "arducopter": 0, "link": 0}
    # it waited until the EKF used GPS, said so, and only then started the ground station
    ready = summary["ardupilot_sitl"]["ready"]
    assert ready["waited_s"] >= LOCK_TIME_S
    assert ready["ekf_flags"] == EKF_ON_GPS and ready["gps_fix_type"] == 3
    lines = proc.lines
    wait_line = next(i for i, line in enumerate(lines) if "waiting up to 90 s for ArduCopter's EKF to use GPS" in line)
    assert any("EKF in const_pos_mode" in line and "GPS fix_type 1" in line for line in lines[wait_line:])
    ready_line = next(i for i, line in enumerate(lines) if "ArduCopter ready after" in line)
    first_gcs = next(i for i, line in enumerate(lines) if line.startswith("[gcs]"))
    assert wait_line < ready_line < first_gcs
    # and flew the mission through the link (uplink = tau), with the gcs fly option it was given (--robust: the
    # ArduPilot model from HEARTBEAT, which implies the measured delay)
    assert summary["bounded"] is True and summary["ended"].startswith(("landed", "LAND mode"))
    assert summary["setpoints_sent"] > 900 and summary["measure_delay"] is True
    assert summary["robust"]["autopilot_model"] == "ardupilot"
    assert summary["measured_rtt_s"] == pytest.approx(0.1, abs=0.01)
    assert summary["link_stats"]["uplink"]["delay_ms"]["p50"] == pytest.approx(100.0, abs=2.0)
    # nothing left running
    for pid in (record["pid"], proc.pid):
        with pytest.raises(ProcessLookupError):
            os.kill(pid, 0)


@pytest.mark.process
def test_a_vehicle_whose_ekf_never_uses_gps_ends_with_a_message(tmp_path: Path) -> None:
    proc, record = _run(tmp_path, "--duration", "10", "--ardupilot-ready-timeout", "12", lock_time_s=600,
                        timeout=60.0)
    text = proc.text()
    assert proc.returncode == 4, text
    line = next(line for line in proc.lines if "did not use GPS within 12 s" in line)
    assert "EKF lacks pos_horiz_rel" in line and "GPS fix_type 1 (< 3D)" in line and "pre-arm checks failing" in line
    assert not any(line.startswith("[gcs]") for line in proc.lines)  # the ground station never started
    assert record["signal"] == "SIGTERM"
    assert not Path(record["cwd"]).exists()


@pytest.mark.unit
def test_without_a_path_it_reads_the_environment_or_says_how(tmp_path: Path,
                                                             monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("ARDUPILOT_SITL", raising=False)
    with pytest.raises(ConfigError, match="give its path .* or set ARDUPILOT_SITL"):
        ardupilot_sitl.resolve_executable("")
    monkeypatch.setenv("ARDUPILOT_SITL", str(FAKE))
    assert ardupilot_sitl.resolve_executable("") == FAKE.resolve()
    assert ardupilot_sitl.resolve_executable(None) == FAKE.resolve()
    not_executable = tmp_path / "arducopter"
    not_executable.write_text("")
    with pytest.raises(ConfigError, match="not executable"):
        ardupilot_sitl.resolve_executable(str(not_executable))


@pytest.mark.process
def test_the_command_line_says_in_one_line_how_to_point_it_at_a_build(tmp_path: Path) -> None:
    env = {k: v for k, v in os.environ.items() if k != "ARDUPILOT_SITL"}
    proc = run_module("gcs", "demo", "--ardupilot-sitl", "--out", str(tmp_path), env=env, timeout=60.0)
    assert proc.returncode == 2
    assert proc.stderr.count("\n") == 1 and "ARDUPILOT_SITL" in proc.stderr and "Traceback" not in proc.stderr
    refused = run_module("gcs", "demo", "--ardupilot-sitl", str(FAKE), "--ardupilot-defaults",
                         str(_defaults(tmp_path, 0)), "--vehicles", "2", "--out", str(tmp_path), timeout=60.0)
    assert refused.returncode == 2 and refused.stderr.count("\n") == 1 and "--vehicles" in refused.stderr


@pytest.mark.unit
def test_the_defaults_are_found_in_the_tree_the_build_sits_in(tmp_path: Path) -> None:
    tree = tmp_path / "ardupilot"
    exe = tree / "build" / "sitl" / "bin" / "arducopter"
    exe.parent.mkdir(parents=True)
    exe.write_text("")
    with pytest.raises(ConfigError, match="--ardupilot-defaults FILE is needed"):
        ardupilot_sitl.resolve_defaults(None, exe)
    parm = tree / ardupilot_sitl.DEFAULTS_IN_TREE
    parm.parent.mkdir(parents=True)
    parm.write_text("FRAME_CLASS 1\n")
    assert ardupilot_sitl.resolve_defaults(None, exe) == parm
    with pytest.raises(ConfigError, match="no such file"):
        ardupilot_sitl.resolve_defaults(str(tmp_path / "missing.parm"), exe)


@pytest.mark.unit
def test_ready_means_the_ekf_navigates_on_gps_with_a_fix_and_pre_arm_passing() -> None:
    state = ardupilot_sitl.ReadyState(ekf_flags=EKF_UNINITIALISED, gps_fix_type=0, satellites=0,
                                      prearm_healthy=False)
    assert state.missing()[1:] == ["EKF in uninitialized", "GPS fix_type 0 (< 3D)", "pre-arm checks failing"]
    state = ardupilot_sitl.ReadyState(ekf_flags=EKF_NO_GPS, gps_fix_type=1, satellites=0, prearm_healthy=False)
    missing = state.missing()
    assert missing == ["EKF lacks pos_horiz_rel, pos_horiz_abs, pred_pos_horiz_rel, pred_pos_horiz_abs",
                       "EKF in const_pos_mode", "GPS fix_type 1 (< 3D)", "pre-arm checks failing"]
    state = ardupilot_sitl.ReadyState(ekf_flags=EKF_ON_GPS, gps_fix_type=3, satellites=10, prearm_healthy=True)
    assert state.missing() == []
    # a relative position alone (optical flow, dead reckoning) is not GPS
    state.ekf_flags = EKF_ON_GPS & ~0x10 & ~0x200
    assert state.missing() == ["EKF lacks pos_horiz_abs, pred_pos_horiz_abs"]
    state.ekf_flags = EKF_ON_GPS | 0x8000  # glitching GPS
    assert state.missing() == ["EKF in gps_glitching"]
    assert ardupilot_sitl.ReadyState().missing() == ["no EKF_STATUS_REPORT yet", "no GPS_RAW_INT yet",
                                                     "no SYS_STATUS yet"]


@pytest.mark.unit
def test_the_project_sitl_reports_what_arducopters_ekf3_reports() -> None:
    from sitl_vehicle import globalpos

    assert globalpos.EKF_FLAGS_NO_GPS == EKF_NO_GPS and globalpos.EKF_FLAGS_GPS == EKF_ON_GPS
    assert sys.modules["gcs.cli.ardupilot_sitl"].EKF_FLAGS["pos_horiz_abs"] == globalpos.EKF_POS_HORIZ_ABS
