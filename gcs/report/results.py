"""Writing a run's results: summary.json, the time series, the paper's figures."""

from __future__ import annotations

import json
import math
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np


def _clean(value: Any) -> Any:
    """Make a value JSON-safe (NaN/inf -> None, numpy -> Python)."""
    if isinstance(value, dict):
        return {k: _clean(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_clean(v) for v in value]
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def write_json(path: Path, data: dict[str, Any]) -> None:
    """Write JSON atomically (temp file + rename)."""
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(_clean(data), indent=2, sort_keys=False) + "\n")
    os.replace(tmp, path)


def write_series(path: Path, series: np.ndarray, columns: Sequence[str]) -> None:
    """Write the time series as CSV with a header (``numpy.genfromtxt(path, delimiter=',', names=True)``
    or ``pandas.read_csv(path)`` load it in one call)."""
    np.savetxt(path, series, delimiter=",", header=",".join(columns), comments="", fmt="%.9g")


def write_figures(out: Path, series: np.ndarray, columns: Sequence[str], horizon: float) -> list[str]:
    """Render fig3.png, fig4.png and fig5.png (Section 5) into ``out``; return their names."""
    if series.size == 0:
        return []
    from gcs.report import figures  # matplotlib is slow to import: only when needed

    figures.plot_fig3(series, columns, out / "fig3.png")
    figures.plot_fig4(series, columns, horizon, out / "fig4.png")
    figures.plot_fig5(series, columns, horizon, out / "fig5.png")
    return ["fig3.png", "fig4.png", "fig5.png"]
