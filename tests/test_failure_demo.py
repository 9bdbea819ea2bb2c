"""The failure criterion through the three processes: without prediction the flight is reported as failed."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytestmark = [pytest.mark.process, pytest.mark.realtime]

ROOT = Path(__file__).resolve().parents[1]


def test_no_prediction_through_the_three_processes_is_reported_failed(tmp_path: Path) -> None:
    """``gcs demo --scheme none``: the vehicle oscillates beyond the ground's 35 deg tilt limit (its own lean
    limit keeps it in the air); summary.json says not bounded, why and when, and the demo exits 3."""
    out = tmp_path / "none"
    proc = subprocess.run(
        [sys.executable, "-m", "gcs", "demo", "--scheme", "none", "--no-offline", "--duration", "20",
         "--out", str(out), "--quiet"],
        cwd=ROOT, capture_output=True, text=True, timeout=240,
    )
    summary = json.loads((out / "summary.json").read_text())
    print(proc.stdout[-1500:], summary["failure"])
    assert summary["bounded"] is False
    assert summary["failure"].startswith("tilt above 35 deg for more than 0.5 s within 2 s at "), summary["failure"]
    assert 5.0 < summary["diverged_at_s"] < 20.0
    assert summary["failure_criterion"]["max_tilt_deg"] == pytest.approx(35.0)
    assert summary["max_tilt_deg"] > 35.0
    assert proc.returncode == 3 and summary["exit_codes"] == {"gcs": 3, "link": 0, "sitl_vehicle": 0}
    assert "NOT bounded: tilt above 35 deg" in proc.stdout + proc.stderr
    # --on-failure land (the default): the mission ended where the criterion was met, the vehicle in LAND
    assert summary["ended"] == "LAND mode"
    series = np.genfromtxt(out / "timeseries.csv", delimiter=",", names=True)
    assert series["t"][-1] < summary["diverged_at_s"] + 0.2


def test_on_failure_continue_flies_the_mission_on(tmp_path: Path) -> None:
    """``--on-failure continue``: the same failed flight flies on past the criterion and is still reported failed."""
    out = tmp_path / "none"
    proc = subprocess.run(
        [sys.executable, "-m", "gcs", "demo", "--scheme", "none", "--no-offline", "--duration", "20",
         "--on-failure", "continue", "--out", str(out), "--quiet"],
        cwd=ROOT, capture_output=True, text=True, timeout=240,
    )
    summary = json.loads((out / "summary.json").read_text())
    assert summary["bounded"] is False and proc.returncode == 3
    series = np.genfromtxt(out / "timeseries.csv", delimiter=",", names=True)
    end, failed_at = series["t"][-1], summary["diverged_at_s"]
    # flown on past the criterion's time (where ``land`` would have ended it): to the mission's end, or until
    # the vehicle tipped past 80 deg -- the hard stop that ``continue`` keeps; a diverging flight reaches
    # 60-80 deg of tilt, so which of the two comes first is the VM's timing.  Either way reported failed
    # at the criterion's time, with the later stop named after it.
    assert failed_at < 19.5 and end > failed_at + 0.5, (end, summary["failure"])
    assert end > 19.5 or "then tilt past 80 deg" in summary["failure"], (end, summary["failure"])
