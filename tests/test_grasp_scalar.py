"""``cell.grasp.scalar``: numpy's results for one float / one 3-vector to the bit (the plan
stage's Method 3 and the fit's start call them in place of np.clip / np.cross)."""

from __future__ import annotations

import numpy as np

from cell.grasp.scalar import clip1, clip_unit, cross3


def _same(a, b) -> bool:
    """Equal to the bit (the sign of a zero and NaN included)."""
    return np.asarray(a, np.float64).tobytes() == np.asarray(b, np.float64).tobytes()


def test_clip1_is_np_clip_to_the_bit():
    """On random floats, the bounds themselves, zeros of both signs against zero bounds of
    both signs, infinities and NaN: the same float64 as np.clip (a tie keeps ``x``: a rule that
    took the bound on a tie would turn -0.0 at a +0.0 bound into +0.0, and fails here)."""
    rng = np.random.default_rng(5)
    bounds = [(-1.0, 1.0), (0.0, 1.0), (-0.02, 0.02), (-0.0, 0.0), (0.0, -0.0), (0.0, 0.0), (-0.0, 1.0),
              (-1.0, 0.0), (-1.0, -0.0), (0.3, 0.3)]
    xs = list(rng.normal(size=400) * 2) + [0.0, -0.0, 1.0, -1.0, np.inf, -np.inf, np.nan, 0.3, 0.02, -0.02]
    n = 0
    for lo, hi in bounds:
        for x in xs:
            want = np.clip(np.float64(x), lo, hi)
            got = clip1(x, lo, hi)
            assert isinstance(got, float)
            assert _same(got, want), (x, lo, hi, got, want)
            n += 1
    assert n == len(bounds) * len(xs)


def test_cross3_is_np_cross_to_the_bit():
    """Random 3-vectors over many magnitudes, columns of a matrix (strided views), exact
    multiples and unit axes: the same bits as np.cross."""
    rng = np.random.default_rng(6)
    for _ in range(3000):
        a = rng.normal(size=3) * 10.0 ** rng.integers(-8, 8)
        b = rng.normal(size=3) * 10.0 ** rng.integers(-8, 8)
        assert _same(cross3(a, b), np.cross(a, b)), (a, b)
    m = rng.normal(size=(3, 3))
    for i in range(3):
        for j in range(3):
            assert _same(cross3(m[:, i], m[:, j]), np.cross(m[:, i], m[:, j]))
    e = np.eye(3)
    for i in range(3):
        for j in range(3):
            assert _same(cross3(e[i], e[j]), np.cross(e[i], e[j])), (i, j)
            assert _same(cross3(-e[i], e[j]), np.cross(-e[i], e[j])), (i, j)


def test_clip_unit_is_np_clip_to_the_bit():
    """Arrays of cosines a little outside [-1, 1] (as dot products of unit vectors come out),
    the bounds, zeros of both signs and NaN: the same bits as np.clip(x, -1, 1)."""
    rng = np.random.default_rng(7)
    x = np.concatenate([rng.uniform(-1.0 - 1e-12, 1.0 + 1e-12, 5000), [1.0, -1.0, 0.0, -0.0, np.nan, 2.0, -2.0]])
    assert _same(clip_unit(x), np.clip(x, -1.0, 1.0))
    assert _same(clip_unit(np.float64(-0.0)), np.clip(np.float64(-0.0), -1.0, 1.0))


def test_face_pair_ramp_is_the_np_clip_smoothstep():
    """``variants._ramp`` (np.minimum / np.maximum) gives the smoothstep of np.clip's value to the
    bit, arrays and scalars, zeros of both signs at the lower edge included."""
    from cell.grasp.variants import _ramp

    rng = np.random.default_rng(8)
    x = np.concatenate([rng.uniform(-0.5, 1.5, 4000), [0.0, -0.0, 0.2, 0.7, np.nan]])
    for lo, hi in ((0.0, 1.0), (0.2, 0.7), (-0.0, 0.01)):
        t = np.clip((x - lo) / (hi - lo), 0.0, 1.0)
        assert _same(_ramp(x, lo, hi), t * t * (3.0 - 2.0 * t)), (lo, hi)
        for v in x[-5:]:
            t1 = np.clip((np.float64(v) - lo) / (hi - lo), 0.0, 1.0)
            assert _same(_ramp(v, lo, hi), t1 * t1 * (3.0 - 2.0 * t1)), (v, lo, hi)
