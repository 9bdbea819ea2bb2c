"""``gcs replay FILE.tlog``: a flight's results from its tlog alone (gcs.report.replay, gcs.cli.replay).

The recorded flights in tests/data/ (see its README) are cut from real ArduCopter and PX4 SITL flights;
the demo test flies the three processes and checks that the replay of its tlog gives its own metrics.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from gcs.cli import main
from gcs.report.replay import REPLAY_COLUMNS, TlogError, iter_frames, read_tlog, replay_flight, sample_times
from tests.support import run_demo, run_module

DATA = Path(__file__).resolve().parent / "data"
ARDUPILOT_CUT = DATA / "ardupilot-gcs-paper-defaults-cut.tlog"
PX4_CUT = DATA / "px4-identification-cut.tlog"
#: The ground station's own numbers of that ArduCopter flight over the rows the cut holds (t <= 8.5 s), from its
#: timeseries.csv (tests/data/README.md): RMS and max position error over t in [5, 8.5] s [m], max tilt [deg].
ARDUPILOT_CUT_GCS = {"rms_position_error_m": 0.0574099, "max_position_error_m": 0.0592043, "max_tilt_deg": 7.69942}


@pytest.mark.unit
def test_cut_ardupilot_flight_reproduces_the_ground_stations_numbers(tmp_path: Path) -> None:
    assert main(["replay", str(ARDUPILOT_CUT), "--out", str(tmp_path), "--mission", "paper", "--tau", "0.1"]) == 0
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["mission"] == "paper" and summary["autopilot"] == "ardupilot"
    assert summary["rows"] == "setpoints sent (ground ticks)" and summary["rate_hz"] == pytest.approx(100.0)
    for key, value in ARDUPILOT_CUT_GCS.items():
        assert summary[key] == pytest.approx(value, rel=0.01), key
    assert summary["rms_prediction_error_m"] is None  # a tlog holds no prediction
    data = np.genfromtxt(tmp_path / "timeseries.csv", delimiter=",", names=True)
    assert tuple(data.dtype.names) == REPLAY_COLUMNS
    assert 845 <= len(data) <= 851 and data["t"][-1] == pytest.approx(8.5, abs=0.02)
    assert np.all(data["armed"][data["t"] > 1.0] == 1.0)
    for name in ("fig3.png", "fig4.png", "fig5.png", "flight.png"):
        assert (tmp_path / name).stat().st_size > 10_000, name


@pytest.mark.unit
def test_mission_auto_detects_the_lemniscate_and_its_origin() -> None:
    replay = replay_flight(read_tlog(ARDUPILOT_CUT), "auto", 0.1)
    assert replay.summary["mission"] == "paper"
    assert max(replay.summary["path_correlation_xyz"]) > 0.9
    # the origin is the vehicle's (x, y, heading) when the ground station read its start state: a few mm and
    # -5.1 deg on this flight (its timeseries.csv: x_d, y_d, psi_d before take-off)
    ox, oy, opsi = replay.summary["mission_origin"]
    assert (ox, oy, opsi) == pytest.approx((-0.0090045, 0.0107486, -0.0896668), abs=1e-6)


@pytest.mark.unit
def test_identification_flight_has_no_mission_errors(tmp_path: Path) -> None:
    assert main(["replay", str(PX4_CUT), "--out", str(tmp_path)]) == 0
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["autopilot"] == "px4" and summary["mission"] == "none"
    assert "rms_position_error_m" not in summary
    assert 0.0 <= summary["max_tilt_deg"] < 30.0
    assert summary["files"] == ["summary.json", "timeseries.csv", "flight.png"]
    assert (tmp_path / "flight.png").stat().st_size > 10_000


@pytest.mark.unit
def test_a_truncated_tlog_is_read_up_to_its_last_whole_frame(tmp_path: Path) -> None:
    whole = ARDUPILOT_CUT.read_bytes()
    cut = tmp_path / "cut.tlog"
    cut.write_bytes(whole[: len(whole) // 2 + 7] + b"\x00garbage")
    flight = read_tlog(cut)
    assert 0 < len(flight.position) < len(read_tlog(ARDUPILOT_CUT).position)


@pytest.mark.unit
@pytest.mark.parametrize("content, says", [
    (b"", "empty file"),
    (b"this is not a tlog at all, just text\n" * 10, "not a tlog"),
])
def test_a_bad_tlog_is_one_line_and_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str], content: bytes,
                                           says: str) -> None:
    bad = tmp_path / "bad.tlog"
    bad.write_bytes(content)
    assert main(["replay", str(bad), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and says in err and "Traceback" not in err
    with pytest.raises(TlogError):
        read_tlog(bad)


@pytest.mark.unit
def test_missing_file_is_one_line_and_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["replay", str(tmp_path / "none.tlog")]) == 2
    assert capsys.readouterr().err.count("\n") == 1


@pytest.mark.unit
def test_sample_times_take_the_fastest_transit() -> None:
    stamps = np.arange(10) * 0.01
    transit = np.array([0.05, 0.02, 0.03, 0.02, 0.06, 0.02, 0.02, 0.04, 0.02, 0.03])
    taken = sample_times(1000.0 + stamps + transit, stamps)
    assert taken[1:] == pytest.approx(1000.0 + stamps[1:] + 0.02)


#: The replayed clock lies behind the ground station's by the rest of the poll loop after the newest logged
#: message (the tlog stamps frames after the poll that read them, docs/replay-and-monitor.md: ~17 us seen,
#: more when the VM stalls the loop there); it must stay well inside one 10 ms tick [s] ...
CLOCK_OFFSET_BOUND_S = 2e-3
#: ... plus the resolution of the two clocks' conversion (time.time against time.monotonic) [s] ...
CLOCK_READ_S = 5e-6
#: ... and the lemniscate of eq. (17) moves at most this fast (0.5 (pi/5, 2 pi/5, pi/10) m/s; faster only
#: briefly in its 3 s envelope blends) [m/s],
#: so the replayed tracking error may differ by up to the offset times the speed, whatever the error's size.
MISSION_SPEED_BOUND_M_S = 0.72


@pytest.mark.process
@pytest.mark.realtime
@pytest.mark.parametrize("response", [
    "ardupilot",  # an autopilot's attitude lag: centimetres of error
    "paper",  # eq. (3) itself: a tenth of a millimetre, where the clock offset's 6-30 um show
])
def test_replay_of_a_demo_reproduces_its_metrics(tmp_path: Path, response: str) -> None:
    rel = 0.01
    out = tmp_path / "demo"
    proc = run_demo(out, "--duration", "20", "--no-offline", "--attitude-response", response, timeout=240)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    flown = json.loads((out / "summary.json").read_text())
    replayed_dir = tmp_path / "replay"
    proc = run_module("gcs", "replay", str(out / "flight.tlog"), "--out", str(replayed_dir), "--tau", "0.1")
    assert proc.returncode == 0, proc.stderr
    replayed = json.loads((replayed_dir / "summary.json").read_text())
    assert replayed["mission"] == "paper"  # detected
    assert replayed["horizon_from"].startswith("--tau")  # the setpoints agree with the horizon flown
    # the replay's time zero against the one the flight wrote down: the only clock the metrics may differ by
    clock_offset_s = abs(replayed["mission_time_zero"]["unix_s"] - flown["mission_t0_unix_s"])
    assert clock_offset_s < CLOCK_OFFSET_BOUND_S, clock_offset_s
    offset_m = (clock_offset_s + CLOCK_READ_S) * MISSION_SPEED_BOUND_M_S
    print(f"\n{response}: replay's time zero {clock_offset_s * 1e6:.1f} us off the flight's; RMS "
          f"{flown['rms_position_error_m'] * 1000:.4f} / {replayed['rms_position_error_m'] * 1000:.4f} mm, max "
          f"{flown['max_position_error_m'] * 1000:.4f} / {replayed['max_position_error_m'] * 1000:.4f} mm")
    for key in ("rms_position_error_m", "max_position_error_m"):
        assert replayed[key] == pytest.approx(flown[key], rel=rel, abs=offset_m), (
            key, flown[key], replayed[key], clock_offset_s)
    assert replayed["max_tilt_deg"] == pytest.approx(flown["max_tilt_deg"], rel=1e-6)
    for name in ("fig3.png", "fig4.png", "fig5.png", "flight.png", "timeseries.csv"):
        assert (replayed_dir / name).exists(), name


@pytest.mark.unit
def test_a_second_ground_stations_log_without_setpoints_is_placed_by_its_best_fit(tmp_path: Path) -> None:
    # what a monitor's log holds of the same flight: the downlink only (the setpoints taken out)
    data = ARDUPILOT_CUT.read_bytes()
    kept = bytearray()
    for _stamp, msg_id, frame, offset in iter_frames(data):
        if msg_id != 82:  # SET_ATTITUDE_TARGET
            kept += data[offset:offset + 8 + len(frame)]
    downlink = tmp_path / "monitor.tlog"
    downlink.write_bytes(bytes(kept))
    replay = replay_flight(read_tlog(downlink), "paper", 0.1)
    summary = replay.summary
    assert summary["rows"] == "positions received" and summary["mission_time_zero"]["from"].startswith("arming")
    assert summary["rms_position_error_m"] == pytest.approx(ARDUPILOT_CUT_GCS["rms_position_error_m"], rel=0.1)
    assert summary["max_tilt_deg"] == pytest.approx(ARDUPILOT_CUT_GCS["max_tilt_deg"], rel=0.01)
