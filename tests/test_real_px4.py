"""The paper's mission against PX4's own flight stack: ``gcs demo --px4-sitl $PX4_SITL_DIR``.

Needs a PX4 SITL build directory (``PX4-Autopilot/build/px4_sitl_default``) named by ``PX4_SITL_DIR``;
skipped, saying why, without one.  Each test flies the 50 s mission once with PX4's SIH quadrotor and
compares with the recorded flights of a real PX4 (``tests/data/px4-real-flights.json``).  PX4 binds its
MAVLink ports on every interface: run these inside a network namespace of their own (``unshare -rn``
with the loopback up) on a machine on a network.

What the tests hold to is what a PX4 user can rely on today (README, "Flying a real PX4"): the demo
brings PX4 up, waits for its position estimate, flies and lands it, and reports honestly; the paper's
scheme is as far off as on the recorded PX4; ``--robust`` with a rate-loop cascade and PX4's latency
flies it bounded within 15° of tilt and clearly better than the recorded paper-scheme flight.  The
10 mm goal for ``--robust`` on PX4 is not reached.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from tests.support import PY, ROOT, Proc

pytestmark = [pytest.mark.autopilot, pytest.mark.slow]

RECORDED = json.loads((ROOT / "tests" / "data" / "px4-real-flights.json").read_text())["flights"]


def _fly(tmp_path: Path, *options: str) -> tuple[int, dict]:
    """``gcs demo --px4-sitl`` (build from PX4_SITL_DIR) with ``options``; its exit code and summary.json."""
    if not os.environ.get("PX4_SITL_DIR"):
        pytest.skip("no PX4 SITL: set PX4_SITL_DIR to a build directory (PX4-Autopilot/build/px4_sitl_default)")
    out = tmp_path / "out"
    proc = Proc([PY, "-m", "gcs", "demo", "--px4-sitl", "--duration", "50", "--out", str(out), "--quiet",
                 *options], name="gcs demo")
    rc = proc.wait(400.0)
    assert rc in (0, 3), proc.text()[-6000:]  # 3: flown to its end or its failure criterion, PX4 stopped cleanly
    summary = json.loads((out / "summary.json").read_text())
    print(f"\n{' '.join(options)}: RMS {summary['rms_position_error_m'] * 1000:.1f} mm, max "
          f"{summary['max_position_error_m'] * 1000:.1f} mm, tilt {summary['max_tilt_deg']:.1f} deg, bounded "
          f"{summary['bounded']} ({summary.get('failure')}); PX4 ready after "
          f"{summary['px4_sitl']['ready']['waited_s']:.1f} s")
    ready = summary["px4_sitl"]["ready"]
    assert ready["gps_fix_type"] >= 3 and ready["waited_s"] < 90.0
    assert summary["exit_codes"]["px4"] == 0 and summary["exit_codes"]["link"] == 0
    assert summary["autopilot"] == "px4"
    assert summary["measured_rtt_s"] == pytest.approx(RECORDED["gcs-paper-defaults"]["measured_rtt_s"], abs=0.01)
    return rc, summary


def test_the_paper_scheme_is_as_far_off_on_a_real_px4_as_recorded(tmp_path: Path) -> None:
    """Recorded: 380 mm RMS, 37° of tilt.  The failure criterion now calls such a flight what it is."""
    recorded = RECORDED["gcs-paper-defaults"]
    rc, summary = _fly(tmp_path, *recorded["gcs_fly_options"])
    far_off = summary["rms_position_error_m"] > 0.1 or summary["max_tilt_deg"] > 25.0
    assert far_off, (summary["rms_position_error_m"], summary["max_tilt_deg"])
    assert summary["rms_position_error_m"] < 2.0 * recorded["rms_position_error_m"]
    assert (rc == 0) == (summary["bounded"] is True)


def test_robust_with_the_rate_loop_cascade_flies_a_real_px4_bounded(tmp_path: Path) -> None:
    recorded = RECORDED["gcs-paper-defaults"]
    rc, summary = _fly(tmp_path, "--tau", "0.1", "--robust", "--attitude-cascade", "6,0.09",
                       "--vehicle-latency", "0.087")
    assert rc == 0 and summary["bounded"] is True, summary.get("failure")
    assert summary["max_tilt_deg"] < 15.0
    assert summary["rms_position_error_m"] < 0.75 * recorded["rms_position_error_m"]
    assert summary["setpoints_sent"] > 4500
