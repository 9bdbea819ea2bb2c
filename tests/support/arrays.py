"""Array comparisons that a NaN cannot slip through."""

from __future__ import annotations

import math

import numpy as np


def max_abs_difference(a: np.ndarray, b: np.ndarray) -> float:
    """The largest ``|a - b|``; a NaN in both at the same place counts as equal.

    A NaN on one side only, an infinity against anything but the same infinity, or
    arrays of different shapes give ``inf``, so a tolerance check on the result
    fails (``np.nanmax`` would skip such places and let them pass).
    """
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    if a.shape != b.shape:
        return math.inf
    nan_a, nan_b = np.isnan(a), np.isnan(b)
    if np.any(nan_a != nan_b):
        return math.inf
    both = ~nan_a
    x, y = a[both], b[both]
    if x.size == 0:
        return 0.0
    same_inf = np.isinf(x) & (x == y)
    if np.any(np.isinf(x[~same_inf]) | np.isinf(y[~same_inf])):
        return math.inf
    return float(np.max(np.abs(x[~same_inf] - y[~same_inf]), initial=0.0))
