"""numpy's results for one float or one 3-vector, to the bit, without numpy's per-call dispatch:
the plan stage (Method 3's demo mapping, the fit's start) calls these ~40 times a job on single
values, where ``np.clip`` costs ~10 us and ``np.cross`` ~15-50 us of axis handling for a few
flops (issue 14, docs/service.md session 19)."""

from __future__ import annotations

import numpy as np


def clip1(x, lo: float, hi: float) -> float:
    """``np.clip(x, lo, hi)`` of one float, to the bit: numpy's rule, ``x`` raised to ``lo`` only
    when ``lo > x``, then lowered to ``hi`` only when ``hi <`` it (a tie keeps ``x``, so a zero
    keeps its sign; NaN stays NaN)."""
    x = float(x)
    if lo > x:
        x = float(lo)
    if hi < x:
        x = float(hi)
    return x


def cross3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``np.cross(a, b)`` of two 3-vectors (3,), to the bit: numpy's products and differences in
    its order (``a1 b2 - a2 b1``, ``a2 b0 - a0 b2``, ``a0 b1 - a1 b0``), as float64."""
    a0, a1, a2 = float(a[0]), float(a[1]), float(a[2])
    b0, b1, b2 = float(b[0]), float(b[1]), float(b[2])
    return np.array([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0])


def clip_unit(x: np.ndarray) -> np.ndarray:
    """``np.clip(x, -1.0, 1.0)`` of an array, to the bit: the bounds are not zero, so
    ``np.minimum`` / ``np.maximum`` keep every value np.clip keeps (NaN stays NaN), without
    np.clip's Python-level dispatch."""
    return np.minimum(np.maximum(x, -1.0), 1.0)
