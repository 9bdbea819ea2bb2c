"""``python -m gcs compare``: runs, writes its files, refuses bad options; the real-time command lines."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from gcs.cli import build_parser, main
from gcs.control.trajectory import LemniscateMission
from gcs.report.metrics import COLUMNS
from gcs.sim.compare import (
    COMPARE_SCHEMES,
    CONDITIONS,
    controller_for,
    demo_argv,
    ground_clock_shift,
    markdown_table,
    observed_error,
    simulation_for,
)
from tests.support import run_module


@pytest.mark.sim
def test_compare_tiny_run_writes_table_csv_json_and_plot(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "cmp"
    code = main(["compare", "--duration", "7", "--conditions", "nominal,mass+20", "--schemes", "paper,extended",
                 "--out", str(out), "--jobs", "2", "--quiet"])
    assert code == 0
    printed = capsys.readouterr().out
    for name in ("compare.md", "compare.csv", "compare.json", "compare.png"):
        assert (out / name).stat().st_size > 100, name
    assert (out / "compare.png").read_bytes()[:4] == b"\x89PNG"
    md = (out / "compare.md").read_text()
    assert "| condition | paper (as published) | paper + additions |" in md
    assert CONDITIONS["mass+20"].label in md and CONDITIONS["nominal"].label in md
    assert "Steady offset of the paper's scheme" in md
    assert "| condition |" in printed  # the table is printed too
    with (out / "compare.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert [(r["condition"], r["scheme"]) for r in rows] == [
        ("nominal", "paper"), ("nominal", "extended"), ("mass+20", "paper"), ("mass+20", "extended")]
    data = json.loads((out / "compare.json").read_text())
    assert data["mode"] == "offline" and len(data["rows"]) == 4
    by = {(r["condition"], r["scheme"]): r for r in data["rows"]}
    assert all(r["bounded"] for r in data["rows"])
    # the paper sags ~25 cm with 20 % more mass; the extended scheme does not
    assert by[("mass+20", "paper")]["mean_error_z_m"] > 0.2
    assert by[("mass+20", "extended")]["rms_position_error_m"] < 1e-3
    assert by[("nominal", "paper")]["engine"] in ("fast", "reference")
    assert by[("mass+20", "extended")]["estimate_bias"] and by[("mass+20", "extended")]["measure_delay"]


@pytest.mark.unit
def test_markdown_marks_diverged_runs() -> None:
    rows = [
        {"condition": "noise", "scheme": "paper", "bounded": False, "diverged_at_s": 1.21, "duration_s": 50.0,
         "rms_position_error_m": float("nan"), "max_tilt_deg": 80.0, "mass_error": 0.0},
        {"condition": "noise", "scheme": "extended", "bounded": True, "diverged_at_s": None, "duration_s": 50.0,
         "rms_position_error_m": 8.4e-4, "max_tilt_deg": 8.3, "mass_error": 0.0},
    ]
    md = markdown_table(rows)
    assert "diverged at 1.2 s" in md and "0.84 / 8.3°" in md


@pytest.mark.parametrize("args, message", [
    (["--conditions", "nominal,moon"], "unknown conditions moon"),
    (["--schemes", "paper,magic"], "unknown schemes magic"),
    (["--jobs", "0"], "--jobs must be >= 1"),
    (["--duration", "-1"], None),
])
@pytest.mark.process
def test_bad_options_exit_2_with_one_line(args: list[str], message: str | None, tmp_path: Path) -> None:
    proc = run_module("gcs", "compare", "--out", str(tmp_path / "x"), *args, timeout=60)
    assert proc.returncode == 2
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert "Traceback" not in proc.stderr
    if message is not None:
        assert len(lines) == 1 and message in lines[0], proc.stderr


@pytest.mark.unit
def test_configurations_of_the_schemes() -> None:
    ardu = CONDITIONS["ardupilot"]
    ext = controller_for(ardu, "extended")
    assert ext.scheme == "paper" and ext.estimate_bias and ext.attitude_lag_s == 0.15
    assert ext.measurement_filter_hz > 0
    assert controller_for(CONDITIONS["nominal"], "extended").attitude_lag_s == 0.0
    paper = controller_for(ardu, "paper")
    assert (paper.estimate_bias, paper.attitude_lag_s, paper.measurement_filter_hz) == (False, 0.0, 0.0)
    sim = simulation_for(ardu, "extended", 10.0)
    assert sim.measure_delay and sim.attitude_tc_s == 0.15 and sim.control_rate_hz == 100.0
    assert not simulation_for(ardu, "paper", 10.0).measure_delay
    tl = simulation_for(CONDITIONS["tau-long"], "paper", 10.0)
    assert tl.controller.tau == 0.1 and tl.plant_delay_s == 0.15
    assert set(COMPARE_SCHEMES) == {"paper", "extended", "fsa", "none"}
    assert [c for c, v in CONDITIONS.items() if v.realtime] == ["nominal", "updown", "mass+20", "ardupilot"]


@pytest.mark.unit
def test_realtime_command_lines_are_valid_demo_invocations(tmp_path: Path) -> None:
    parser = build_parser()
    for cond in ("nominal", "updown", "mass+20", "ardupilot", "noise"):
        for scheme in COMPARE_SCHEMES:
            argv = demo_argv(CONDITIONS[cond], scheme, 12.0, tmp_path)
            assert argv[1:4] == ["-m", "gcs", "demo"]
            args = parser.parse_args(argv[3:])
            assert args.no_offline and args.quiet and args.duration == 12.0
            assert args.uplink_delay == CONDITIONS[cond].true_uplink
            assert args.downlink_delay == CONDITIONS[cond].downlink
            assert bool(args.estimate_bias) == (scheme == "extended")
            assert bool(args.measure_delay) == (scheme == "extended")
    args = parser.parse_args(demo_argv(CONDITIONS["ardupilot"], "extended", 12.0, tmp_path)[3:])
    assert args.attitude_response == "ardupilot-first-order"  # the condition's first-order lag, as offline
    assert args.attitude_lag == 0.15 and args.measurement_filter == 5.0
    args = parser.parse_args(demo_argv(CONDITIONS["mass+20"], "paper", 12.0, tmp_path)[3:])
    assert args.mass_error == 0.2 and not args.attitude_lag


@pytest.mark.unit
def test_observed_error_and_clock_shift_on_a_synthetic_flight() -> None:
    """A vehicle exactly on the mission, 0.1 s early: zero error as seen 0.1 s late, shift 0.1 s."""
    mission = LemniscateMission()
    t = np.arange(0.0, 15.0, 1e-3)
    series = np.zeros((len(t), len(COLUMNS)))
    col = {n: i for i, n in enumerate(COLUMNS)}
    series[:, col["t"]] = t
    for i, tk in enumerate(t):
        early = mission.derivatives(tk + 0.1, order=0)[0]
        now = mission.derivatives(tk, order=0)[0]
        series[i, [col["x"], col["y"], col["z"]]] = early[:3]
        series[i, [col["x_d"], col["y_d"], col["z_d"]]] = now[:3]
    window = (5.0, 15.0)
    assert observed_error(series, COLUMNS, mission, 0.1, window) < 1e-12
    assert observed_error(series, COLUMNS, mission, 0.0, window) > 0.01
    assert ground_clock_shift(series, COLUMNS, window) == pytest.approx(0.1, abs=1e-3)


@pytest.mark.slow
@pytest.mark.process
@pytest.mark.realtime
def test_compare_realtime_one_flight(tmp_path: Path) -> None:
    """One short flight through the three processes (gcs demo)."""
    out = tmp_path / "rt"
    proc = run_module("gcs", "compare", "--realtime", "--duration", "8", "--conditions", "nominal",
                      "--schemes", "extended", "--out", str(out), "--quiet", timeout=180)
    assert proc.returncode == 0, proc.stderr
    data = json.loads((out / "compare_realtime.json").read_text())
    row = data["rows"][0]
    assert data["mode"] == "realtime" and row["bounded"], row
    assert row["rms_position_error_m"] < 0.02
    assert (out / "compare_realtime.md").exists() and (out / "compare_realtime.png").exists()
    assert (Path(row["out"]) / "summary.json").exists()
