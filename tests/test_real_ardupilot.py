"""The paper's mission against ArduPilot's own ArduCopter SITL: ``gcs demo --ardupilot-sitl $ARDUPILOT_SITL``.

Needs a build of ArduCopter for ArduPilot's SITL board named by ``ARDUPILOT_SITL`` (its copter defaults
are found in the tree it was built in, or named by ``ARDUPILOT_DEFAULTS``); skipped, saying why, without
one.  Each test flies the 50 s mission once (about two minutes with ArduCopter's boot) and checks it
against the recorded flights of a real ArduCopter with the same ground-station options
(``tests/data/ardupilot-real-flights.json``): bounded, and tracking within :data:`TRACKING_FACTOR` times
the recorded RMS and maximum position error (the recorded flights ran on another day's load of this shared
machine; a real-time flight against a full autopilot does not repeat to the millimetre).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from tests.support import PY, ROOT, Proc

pytestmark = [pytest.mark.autopilot, pytest.mark.slow]

RECORDED = json.loads((ROOT / "tests" / "data" / "ardupilot-real-flights.json").read_text())["flights"]
#: How far from the recorded flight's RMS and maximum position error a flight may be.
TRACKING_FACTOR = 1.5


def _fly(tmp_path: Path, *options: str) -> dict:
    """``gcs demo --ardupilot-sitl`` (path from ARDUPILOT_SITL) with ``options``; its summary.json."""
    if not os.environ.get("ARDUPILOT_SITL"):
        pytest.skip("no ArduCopter SITL: set ARDUPILOT_SITL to a build's arducopter executable")
    extra = ["--ardupilot-defaults", os.environ["ARDUPILOT_DEFAULTS"]] if os.environ.get("ARDUPILOT_DEFAULTS") \
        else []
    out = tmp_path / "out"
    proc = Proc([PY, "-m", "gcs", "demo", "--ardupilot-sitl", *extra, "--duration", "50", "--out", str(out),
                 "--quiet", *options], name="gcs demo")
    rc = proc.wait(400.0)
    assert rc == 0, proc.text()[-6000:]
    summary = json.loads((out / "summary.json").read_text())
    ready = summary["ardupilot_sitl"]["ready"]
    # it waited for ArduCopter's EKF to navigate on GPS (EKF_STATUS_FLAGS pos_horiz_abs and pred_pos_horiz_abs)
    assert ready["ekf_flags"] & 16 and ready["ekf_flags"] & 512 and not ready["ekf_flags"] & 128
    assert ready["gps_fix_type"] >= 3
    assert summary["exit_codes"]["gcs"] == 0 and summary["exit_codes"]["link"] == 0
    return summary


def _check(summary: dict, recorded: dict) -> None:
    assert summary["bounded"] is True, summary.get("failure")
    assert summary["autopilot"] == "ardupilot" and summary["setpoints_sent"] > 4500
    assert summary["rms_position_error_m"] < TRACKING_FACTOR * recorded["rms_position_error_m"]
    assert summary["max_position_error_m"] < TRACKING_FACTOR * recorded["max_position_error_m"]
    assert summary["max_tilt_deg"] < 15.0  # the lemniscate needs about 8 deg; the recorded flights 8.2-8.3
    assert summary["measured_rtt_s"] == pytest.approx(recorded["measured_rtt_s"], abs=0.01)


def test_the_paper_scheme_flies_a_real_arducopter_as_recorded(tmp_path: Path) -> None:
    recorded = RECORDED["gcs-paper-defaults"]
    summary = _fly(tmp_path, *recorded["gcs_fly_options"])
    _check(summary, recorded)


def test_bias_estimate_and_measured_delay_track_a_real_arducopter_as_recorded(tmp_path: Path) -> None:
    recorded = RECORDED["gcs-estimate-bias-measure-delay"]
    summary = _fly(tmp_path, *recorded["gcs_fly_options"])
    assert summary["estimate_bias"] is True and summary["measure_delay"] is True
    _check(summary, recorded)
    # the additions' claim on a real autopilot: well below the paper scheme's recorded error (62.5 mm)
    assert summary["rms_position_error_m"] < 0.5 * RECORDED["gcs-paper-defaults"]["rms_position_error_m"]


def test_robust_beats_the_recorded_additions_on_a_real_arducopter(tmp_path: Path) -> None:
    """``--robust``: bounded, within the 10 deg the lemniscate allows, and clearly better than the recorded
    ``--estimate-bias --measure-delay`` flight (19.2 mm); its 5 mm goal is not met yet (README)."""
    recorded = RECORDED["gcs-estimate-bias-measure-delay"]
    summary = _fly(tmp_path, "--tau", "0.1", "--robust")
    assert summary["bounded"] is True, summary.get("failure")
    assert summary["robust"]["autopilot_model"] == "ardupilot" and summary["velocity_offset_hz"] > 0.0
    assert summary["max_tilt_deg"] < 10.0
    assert summary["rms_position_error_m"] < 0.75 * recorded["rms_position_error_m"]
    assert summary["max_position_error_m"] < recorded["max_position_error_m"]
    # the EKF's velocity offset from its position's rate, as in the recorded flights (15-18 mm/s horizontally)
    assert max(abs(v) for v in summary["velocity_offset_m_s"][1:]) > 0.005
