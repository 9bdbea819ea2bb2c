"""The public API (``gcs.__all__``) and its runnable example ``docs/examples/paper_loop.py``."""

from __future__ import annotations

import importlib.util
import inspect
import math
from pathlib import Path

import pytest

import gcs

pytestmark = pytest.mark.unit

EXAMPLE = Path(__file__).resolve().parents[1] / "docs" / "examples" / "paper_loop.py"


def load_example():
    spec = importlib.util.spec_from_file_location("paper_loop", EXAMPLE)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_every_public_name_exists_and_is_documented():
    assert len(gcs.__all__) == len(set(gcs.__all__))
    for name in gcs.__all__:
        obj = getattr(gcs, name)
        doc = inspect.getdoc(obj) or ""
        assert len(doc) > 20, f"gcs.{name} has no docstring"
        assert obj.__module__.startswith("gcs.control."), f"gcs.{name} is not from the pure control layer"


def test_example_flies_the_paper_mission_close_to_zero_and_prediction_is_what_does_it():
    """The paper (Section 5, Fig. 5): with prediction the tracking error stays close to zero at tau = 0.1 s.

    The example's own plant (a point mass with eq. 3's attitude loop, RK4) against the truth: sub-millimetre
    with the eq. (7) predictor; the same law fed the measured state does at least 100 times worse.
    """
    example = load_example()
    paper = example.fly("paper")
    none = example.fly("none", duration_s=20.0)
    assert math.isfinite(paper) and paper < 1e-4, f"paper scheme: {paper * 1e3:.4f} mm RMS"
    assert none > 100.0 * paper, f"no prediction {none * 1e3:.3f} mm vs paper {paper * 1e3:.4f} mm"
