"""The compiled pixel pass of the visible-surface check (:func:`cell.perception.scene_match.visible_surface_score`).

One loop over a render's grid instead of some forty numpy passes over arrays of a few hundred to
a few thousand pixels (session 16: the numpy calls' fixed cost was most of the check's time). The
same arithmetic as the numpy code it replaced, element by element (``tau = tau_m + tau_per_z2 z z``,
``e = D - R``, the comparisons, the square maxima), so every count and map is the same.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, nogil=True)
def _square_max_into(a, k, out):
    """Maximum of ``a`` (h, w) over the (2k+1) x (2k+1) square about each pixel, cut at the border."""
    h, w = a.shape
    rows = np.empty_like(a)
    for i in range(h):
        lo, hi = max(0, i - k), min(h, i + k + 1)
        for j in range(w):
            m = a[lo, j]
            for ii in range(lo + 1, hi):
                if a[ii, j] > m:
                    m = a[ii, j]
            rows[i, j] = m
    for i in range(h):
        for j in range(w):
            lo, hi = max(0, j - k), min(w, j + k + 1)
            m = rows[i, lo]
            for jj in range(lo + 1, hi):
                if rows[i, jj] > m:
                    m = rows[i, jj]
            out[i, j] = m


@njit(cache=True, nogil=True)
def surface_pass(obs, rendered, excl, ex, tau_m, tau_per_z2, k, ring_needs_fit):
    """Counts and maps of a render ``rendered`` (h, w) [m] (0 = no hit) against the observed depth
    ``obs`` (h, w) [m] (0 = none) on the same grid; ``excl`` / ``ex`` (h, w) bool: excluded pixels /
    pixels explained by another part, or shape (0, 0) for none. ``k``: the outline ring's width
    in grid steps. ``tau_m`` and ``tau_per_z2`` in the render's dtype: ``tau(z)`` is computed in
    the render's precision (float32 renders: float32, as numpy does with Python-float factors),
    the depth errors ``D - R`` in float64.

    Returns
    -------
    counts : ndarray, shape (5,), int64
        fit, violate (stolen fits included), occluded, unknown, model pixels.
    grown : ndarray, shape (h, w)
        The render's (2k+1)-square maximum (the ring's model depth).
    ring : ndarray, shape (h, w), bool
        The outline ring: ``grown > 0`` where the render is 0.
    ring_ok : ndarray, shape (h, w), bool
        Ring pixels with depth, next to a fitting model pixel when ``ring_needs_fit``, not explained.
    fits : ndarray, shape (h, w), bool
        Model pixels that fit (not stolen).
    """
    h, w = rendered.shape
    has_excl = excl.shape[0] > 0
    has_ex = ex.shape[0] > 0
    fitmap = np.zeros((h, w), np.bool_)   # fits and stolen fits: where the observed surface crosses
    fits = np.zeros((h, w), np.bool_)
    fit = violate = occluded = unknown = n_model = 0
    for i in range(h):
        for j in range(w):
            z = rendered[i, j]
            if not z > 0:
                continue
            if has_excl and excl[i, j]:
                continue
            n_model += 1
            d = obs[i, j]
            if not d > 0:
                unknown += 1
                continue
            tau = tau_m + tau_per_z2 * z * z
            e = d - z
            if abs(e) <= tau:
                fitmap[i, j] = True
                if has_ex and ex[i, j]:
                    violate += 1
                else:
                    fit += 1
                    fits[i, j] = True
            elif e > tau:
                violate += 1
            elif e < -tau:
                occluded += 1
    grown = np.empty((h, w), rendered.dtype)
    _square_max_into(rendered, k, grown)
    near = np.empty((h, w), np.bool_)
    if ring_needs_fit:
        _square_max_into(fitmap, k, near)
    ring = np.zeros((h, w), np.bool_)
    ring_ok = np.zeros((h, w), np.bool_)
    for i in range(h):
        for j in range(w):
            if grown[i, j] > 0 and rendered[i, j] == 0:
                ring[i, j] = True
                ring_ok[i, j] = obs[i, j] > 0 and (not ring_needs_fit or near[i, j]) and not (has_ex and ex[i, j])
    counts = np.array([fit, violate, occluded, unknown, n_model], np.int64)
    return counts, grown, ring, ring_ok, fits


@njit(cache=True, nogil=True)
def plane_inlier_counts(pts, nrm, off, dist):
    """Per plane ``k`` (``nrm`` (K, 3) unit normals, ``off`` (K,)), the number of the points
    ``pts`` (N, 3) with ``|nrm[k] · p + off[k]| < dist``: the support plane's RANSAC score
    (:func:`cell.perception.scene_match.fit_support_plane`), one pass per plane without the
    (K, N) temporaries of the numpy expression (2 ms at 300 planes and 6000 points)."""
    k_n = nrm.shape[0]
    out = np.zeros(k_n, np.int64)
    # the coordinates as three contiguous arrays and a branch-free count: the inner loop vectorises
    x, y, z = pts[:, 0].copy(), pts[:, 1].copy(), pts[:, 2].copy()
    for k in range(k_n):
        a, b, c, d = nrm[k, 0], nrm[k, 1], nrm[k, 2], off[k]
        cnt = 0
        for i in range(x.shape[0]):
            cnt += abs(a * x[i] + b * y[i] + c * z[i] + d) < dist
        out[k] = cnt
    return out
