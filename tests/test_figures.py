"""The figure module renders every figure from a short simulation (PNG exists, non-trivial)."""

from __future__ import annotations

import numpy as np
import pytest

from gcs.control.controller import ControllerConfig
from gcs.control.trajectory import LemniscateMission
from gcs.report import figures
from gcs.sim.offline import COLUMNS, SimulationConfig, simulate

pytestmark = pytest.mark.sim

MIN_BYTES = 20_000  # a blank 1200 x 960 PNG is a few kB


@pytest.fixture(scope="module")
def short_run():
    mission = LemniscateMission(end_s=9.0)
    return simulate(SimulationConfig(controller=ControllerConfig(scheme="paper", tau=0.1), mission=mission,
                                     duration_s=9.0))


def check_png(path, min_bytes: int = MIN_BYTES) -> None:
    assert path.exists()
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    assert len(data) > min_bytes, len(data)
    # readable size: about 10 x 8 in at 120 dpi
    width, height = int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
    assert (width, height) == (1200, 960)


def test_fig3(short_run, tmp_path):
    out = figures.plot_fig3(short_run.series, COLUMNS, tmp_path / "fig3.png")
    check_png(out)


def test_fig4(short_run, tmp_path):
    out = figures.plot_fig4(short_run.series, COLUMNS, 0.1, tmp_path / "fig4.png")
    check_png(out)


@pytest.mark.parametrize("log", [True, False])
def test_fig5(short_run, tmp_path, log):
    out = figures.plot_fig5(short_run.series, COLUMNS, 0.1, tmp_path / "sub" / "fig5.png", log=log)
    check_png(out)


def test_comparison(short_run, tmp_path):
    shifted = short_run.series.copy()
    shifted[:, COLUMNS.index("x")] += 0.002  # a second run 2 mm off in x
    out = figures.plot_comparison({"offline": short_run.series, "real-time": shifted}, COLUMNS,
                                  tmp_path / "comparison.png")
    check_png(out)


def test_comparison_with_own_columns_per_run(short_run, tmp_path):
    """A real-time series with fewer columns in another order, no prediction columns."""
    own = ("t", "z", "y", "x", "x_d", "y_d", "z_d")
    s = short_run.series
    other = np.column_stack([s[:, COLUMNS.index(c)] for c in own])
    out = figures.plot_comparison({"offline": s, "gcs": other}, {"offline": COLUMNS, "gcs": own},
                                  tmp_path / "comparison2.png", log=False)
    check_png(out)


def test_figures_without_prediction_columns(short_run, tmp_path):
    keep = [c for c in COLUMNS if not c.endswith("_p")]
    s = short_run.series[:, [COLUMNS.index(c) for c in keep]]
    check_png(figures.plot_fig3(s, keep, tmp_path / "f3.png"))
    check_png(figures.plot_fig4(s, keep, 0.0, tmp_path / "f4.png"))
    check_png(figures.plot_fig5(s, keep, 0.0, tmp_path / "f5.png"))


def test_sweep(tmp_path):
    rows = []
    for tau in (0.02, 0.05, 0.1, 0.2, 0.3):
        rows.append({"scheme": "paper", "tau_s": tau, "rms_position_error_m": 5e-5 * tau / 0.1, "bounded": True})
        rows.append({"scheme": "ideal", "tau_s": tau, "rms_position_error_m": 2.3e-6, "bounded": True})
        unstable = tau >= 0.1
        rows.append({"scheme": "none", "tau_s": tau, "rms_position_error_m": float("nan") if tau > 0.2 else 0.1 * tau,
                     "bounded": "False" if unstable else "True"})  # as read back from sweep.csv
    out = figures.plot_sweep(rows, tmp_path / "sweep.png")
    check_png(out, min_bytes=15_000)


def test_prediction_errors_compare_the_prediction_made_tau_earlier():
    """The Fig. 5 prediction error uses the row t - horizon of the predicted columns."""
    t = np.arange(0.0, 2.0, 0.01)
    cols = ("t", "x", "y", "z", "psi", "x_p", "y_p", "z_p", "psi_p")
    x = np.sin(t)
    # a perfect predictor: the prediction made at t is the state at t + 0.1
    s = np.column_stack([t, x, 0 * t, 0 * t, 0 * t, np.sin(t + 0.1), 0 * t, 0 * t, 0 * t])
    tp, e_pos, e_psi = figures.prediction_errors(s, cols, 0.1)
    assert tp[0] == pytest.approx(0.1)
    assert np.max(e_pos) < 1e-12 and np.max(np.abs(e_psi)) < 1e-12
