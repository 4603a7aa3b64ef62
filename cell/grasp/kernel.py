"""Compiled kernels of the surface fit: an exact k-nearest-neighbour tree over the object's
surface samples and Algorithm 1's iteration loop fused into one numba call.

Why: one iteration works on 50 pad samples and a 6x6 system, so in numpy it is bound by the
cost of ~140 Python-level calls, not by arithmetic (docs/grasp.md, "Speed"). Here match,
normal equations (Eq. 3), approach rows (Eq. 7), solve (Eq. 8), opening step (Eq. 9) and the
metric (Eq. 3) run in one compiled loop; the equation functions themselves live in
:mod:`cell.grasp.isf` (numba-compiled, callable from Python too).

The tree is per-object work: built once (:func:`object_tree`, cached on the object) outside any
timed region. The kernels release the GIL (``nogil=True``): a plan running beside the service's
motion streaming must not hold it for a whole compiled call. Compilation is cached on disk
(``cache=True``) and triggered by :func:`warm_up`,
which :mod:`cell.grasp.isf` calls at import, so a planning job never compiles.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit

from .equations import (approach_penalty_rows, finger_displacement, fitting_error_terms, rotation_from_rotvec,
                        solve_pose_step, surface_normal_equations)

# Leaf size of the k-NN tree. Queries near the surface are answered from the neighbour lists
# (knn1_warm); the tree serves the pad samples far from it, whose search ball covers many
# samples: there fewer, larger leaves (brute force over contiguous samples) beat a deeper
# descent. Chosen by a same-process A/B on the tune split (docs/grasp.md, fifth round): LfD CPU
# against 8: 16 → 0.95, 32 → 0.90, 64 → 0.92.
_LEAF = 32


class KnnTree(NamedTuple):
    """A k-d tree over surface samples, in tree order.

    Attributes
    ----------
    points, normals : ndarray, shape (N, 3)
        The object's samples [m] and unit normals, reordered so that every node is a slice.
    perm : ndarray of int, shape (N,)
        ``points[i] == obj.points[perm[i]]``.
    inv : ndarray of int, shape (N,)
        Inverse of ``perm``.
    lo, hi : ndarray, shape (nodes, 3)
        Bounding boxes of the nodes [m].
    start, end, left, right : ndarray of int, shape (nodes,)
        Slice of each node; children (-1 for leaves).
    nb : ndarray of int32, shape (N, NEIGHBOURS)
        The ``NEIGHBOURS`` nearest other samples of each sample (tree order).
    nb_r : ndarray, shape (N,)
        Distance R [m] from sample ``j`` to the farthest of ``nb[j]``, shrunk by 1e-9 (relative):
        every sample outside the list is at least R from ``j`` (see :func:`knn1_warm`).
    """

    points: np.ndarray
    normals: np.ndarray
    perm: np.ndarray
    inv: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    start: np.ndarray
    end: np.ndarray
    left: np.ndarray
    right: np.ndarray
    nb: np.ndarray
    nb_r: np.ndarray

    def arrays(self) -> tuple:
        """The arrays the kernels take, in their order."""
        return (self.points, self.normals, self.lo, self.hi, self.start, self.end, self.left, self.right, self.nb,
                self.nb_r)


@njit(cache=True, nogil=True)
def _build(points, leaf):
    n = points.shape[0]
    perm = np.arange(n)
    cap = 4 * (n // leaf + 2)
    lo = np.empty((cap, 3))
    hi = np.empty((cap, 3))
    start = np.empty(cap, np.int64)
    end = np.empty(cap, np.int64)
    left = np.full(cap, -1, np.int64)
    right = np.full(cap, -1, np.int64)
    start[0], end[0] = 0, n
    count = 1
    stack = np.empty(cap, np.int64)
    stack[0] = 0
    sp = 1
    while sp > 0:
        sp -= 1
        node = stack[sp]
        s, e = start[node], end[node]
        for c in range(3):
            lo[node, c] = np.inf
            hi[node, c] = -np.inf
        for j in range(s, e):
            for c in range(3):
                x = points[perm[j], c]
                if x < lo[node, c]:
                    lo[node, c] = x
                if x > hi[node, c]:
                    hi[node, c] = x
        if e - s <= leaf:
            continue
        dim = 0
        ext = hi[node, 0] - lo[node, 0]
        for c in range(1, 3):
            if hi[node, c] - lo[node, c] > ext:
                dim, ext = c, hi[node, c] - lo[node, c]
        sub = perm[s:e].copy()
        order = np.argsort(points[sub, dim])
        for j in range(e - s):
            perm[s + j] = sub[order[j]]
        mid = (s + e) // 2
        left[node], right[node] = count, count + 1
        start[count], end[count] = s, mid
        start[count + 1], end[count + 1] = mid, e
        stack[sp], stack[sp + 1] = count, count + 1
        sp += 2
        count += 2
    return perm, lo[:count].copy(), hi[:count].copy(), start[:count].copy(), end[:count].copy(), \
        left[:count].copy(), right[:count].copy()


def build_tree(points: np.ndarray, normals: np.ndarray) -> KnnTree:
    """k-d tree over ``points`` (N, 3) [m] with their ``normals`` (N, 3), and each sample's
    :data:`NEIGHBOURS` nearest other samples (the warm query's shortcut, :func:`knn1_warm`)."""
    pts = np.ascontiguousarray(points, dtype=np.float64)
    perm, lo, hi, start, end, left, right = _build(pts, _LEAF)
    inv = np.empty_like(perm)
    inv[perm] = np.arange(len(perm))
    tp = np.ascontiguousarray(pts[perm])
    k = min(NEIGHBOURS, len(tp) - 1)
    nb = np.zeros((len(tp), max(k, 0)), np.int32)
    nb_r = np.full(len(tp), -1.0)  # no shortcut unless a list exists
    if k > 0:
        nb_d = np.empty((len(tp), k + 1))
        nb_i = np.empty((len(tp), k + 1), np.int64)
        knn(tp, lo, hi, start, end, left, right, nb, nb_r, tp, k + 1, nb_d, nb_i)
        _neighbour_lists(nb_d, nb_i, nb, nb_r)
    return KnnTree(tp, np.ascontiguousarray(normals[perm], dtype=np.float64),
                   perm, inv, lo, hi, start, end, left, right, nb, nb_r)


# Nearest other samples kept per sample (per-object memory: 4 bytes each, 7.7 MB at the
# 60 000-sample cap). With the ~2 mm sampling the 32nd is 5-6 mm away, so the shortcut of
# knn1_warm covers pad samples up to ~2.5-3 mm from their nearest sample: pads in contact.
NEIGHBOURS = 32


@njit(cache=True, nogil=True)
def _neighbour_lists(nb_d, nb_i, nb, nb_r):
    """From each sample's k + 1 nearest samples (itself among them, ascending) keep the k
    others in ``nb`` and set ``nb_r`` to the (k + 1)-th distance R shrunk by 1e-9 (relative, so
    that rounding cannot make the bound claim more): every sample outside the list is at least
    R from the sample."""
    n, k1 = nb_i.shape
    for j in range(n):
        c = 0
        for t in range(k1):
            if nb_i[j, t] != j and c < k1 - 1:
                nb[j, c] = nb_i[j, t]
                c += 1
        nb_r[j] = nb_d[j, k1 - 1] * (1.0 - 1e-9)


def object_tree(obj) -> KnnTree:
    """The tree of ``obj`` (an :class:`cell.model.object.ObjectModel`), built once and kept on it:
    per-object work, like the object's KD-trees."""
    t = obj.__dict__.get("_knn_tree")
    if t is None:
        t = obj.__dict__["_knn_tree"] = build_tree(obj.points, obj.normals)
    return t


@njit(cache=True, inline="always")
def _box_d2(lo, hi, node, x, y, z):
    """Squared distance [m²] from (x, y, z) to the bounding box of ``node``."""
    a = lo[node, 0] - x
    b = x - hi[node, 0]
    d2 = a * a if a > 0.0 else (b * b if b > 0.0 else 0.0)
    a = lo[node, 1] - y
    b = y - hi[node, 1]
    d2 += a * a if a > 0.0 else (b * b if b > 0.0 else 0.0)
    a = lo[node, 2] - z
    b = z - hi[node, 2]
    d2 += a * a if a > 0.0 else (b * b if b > 0.0 else 0.0)
    return d2


@njit(cache=True, nogil=True)
def _tree_one(pts, lo, hi, start, end, left, right, x, y, z, k, d2b, oi, stack, sd):
    """Exact k-NN of one point by the tree, into ``d2b`` (k,) [m²] ascending and ``oi`` (k,)."""
    for j in range(k):
        d2b[j] = np.inf
        oi[j] = -1
    _tree_descend(pts, lo, hi, start, end, left, right, x, y, z, k, d2b, oi, stack, sd)


@njit(cache=True, nogil=True)
def _tree_descend(pts, lo, hi, start, end, left, right, x, y, z, k, d2b, oi, stack, sd):
    """The tree search of :func:`_tree_one` from the bound already in ``d2b``/``oi`` (k,): a
    sample strictly nearer than ``d2b[k - 1]`` is inserted in order, so seeding the bound with a
    known nearby sample (a warm start) prunes the descent and still gives the exact answer."""
    stack[0] = 0
    sd[0] = _box_d2(lo, hi, 0, x, y, z)
    sp = 1
    while sp > 0:
        sp -= 1
        node = stack[sp]
        if sd[sp] >= d2b[k - 1]:
            continue
        if left[node] < 0:
            for j in range(start[node], end[node]):
                dx, dy, dz = pts[j, 0] - x, pts[j, 1] - y, pts[j, 2] - z
                dd = dx * dx + dy * dy + dz * dz
                if dd < d2b[k - 1]:
                    s = k - 1
                    while s > 0 and d2b[s - 1] > dd:
                        d2b[s] = d2b[s - 1]
                        oi[s] = oi[s - 1]
                        s -= 1
                    d2b[s] = dd
                    oi[s] = j
        else:
            a, b = left[node], right[node]
            da, db = _box_d2(lo, hi, a, x, y, z), _box_d2(lo, hi, b, x, y, z)
            # the nearer child goes on top of the stack: it is searched first
            if da <= db:
                stack[sp], sd[sp], stack[sp + 1], sd[sp + 1] = b, db, a, da
            else:
                stack[sp], sd[sp], stack[sp + 1], sd[sp + 1] = a, da, b, db
            sp += 2


@njit(cache=True, nogil=True)
def knn(pts, lo, hi, start, end, left, right, nb, nb_r, queries, k, out_d, out_i):
    """Exact ``k`` nearest samples of each query point (M, 3): distances ``out_d`` (M, k) [m],
    ascending, and tree-order indices ``out_i`` (M, k). No distance cut-off."""
    stack = np.empty(128, np.int64)
    sd = np.empty(128)
    d2b = np.empty(k)
    oi = np.empty(k, np.int64)
    for m in range(queries.shape[0]):
        x, y, z = queries[m, 0], queries[m, 1], queries[m, 2]
        _tree_one(pts, lo, hi, start, end, left, right, x, y, z, k, d2b, oi, stack, sd)
        for j in range(k):
            out_d[m, j] = math.sqrt(d2b[j])
            out_i[m, j] = oi[j]


@njit(cache=True, nogil=True)
def _knn_from_list(pts, nb, nb_r, j, r, x, y, z, k, d2b, oi):
    """The ``k`` nearest samples of (x, y, z) into ``d2b`` (k,) [m²] ascending and ``oi``, taken
    from sample ``j`` (its nearest, at distance ``r`` [m]) and ``j``'s neighbour list, if that
    is provably exact: every sample outside the list is at least ``nb_r[j] − r`` away, so the
    answer holds when the k-th distance found is no more than that. Returns False otherwise
    (then ``d2b``/``oi`` are scratch)."""
    for t in range(k):
        d2b[t] = np.inf
        oi[t] = -1
    d2b[0], oi[0] = r * r, j
    for t in range(nb.shape[1]):
        c = nb[j, t]
        dx, dy, dz = pts[c, 0] - x, pts[c, 1] - y, pts[c, 2] - z
        dd = dx * dx + dy * dy + dz * dz
        if dd < d2b[k - 1]:
            s = k - 1
            while s > 0 and d2b[s - 1] > dd:
                d2b[s] = d2b[s - 1]
                oi[s] = oi[s - 1]
                s -= 1
            d2b[s] = dd
            oi[s] = c
    lim = nb_r[j] - r
    return lim > 0.0 and d2b[k - 1] <= lim * lim


@njit(cache=True, inline="always")
def _nearest_from(pts, lo, hi, start, end, left, right, nb, nb_r, seed, x, y, z, d2b, oi, stack, sd):
    """Exact nearest sample of (x, y, z), searched from sample ``seed``: its squared distance
    [m²] into ``d2b[0]`` and its index into ``oi[0]``. Within half the seed's list radius the
    nearest is the seed or one of its listed neighbours (every other sample is farther by the
    triangle inequality); otherwise the tree is descended with the seed's distance as bound."""
    dx, dy, dz = pts[seed, 0] - x, pts[seed, 1] - y, pts[seed, 2] - z
    d2 = dx * dx + dy * dy + dz * dz
    if 4.0 * d2 <= nb_r[seed] * nb_r[seed]:
        bi = seed
        for t in range(nb.shape[1]):
            j = nb[seed, t]
            dx, dy, dz = pts[j, 0] - x, pts[j, 1] - y, pts[j, 2] - z
            dd = dx * dx + dy * dy + dz * dz
            if dd < d2:
                d2, bi = dd, j
        d2b[0] = d2
        oi[0] = bi
        return
    d2b[0] = d2
    oi[0] = seed
    _tree_descend(pts, lo, hi, start, end, left, right, x, y, z, 1, d2b, oi, stack, sd)


@njit(cache=True, nogil=True)
def knn1_warm(pts, lo, hi, start, end, left, right, nb, nb_r, queries, prev, out_d, out_i):
    """Exact nearest sample of each query point (M, 3), as :func:`knn` with ``k = 1``, searched
    from ``prev[m, 0]`` (a sample near the query: the same pad sample's nearest one iteration
    earlier).

    Shortcut: if the query lies within half the radius R of ``prev``'s neighbour list
    (``nb_r``, r ≤ R/2), every sample outside the list is at least ``R − r ≥ r`` away (triangle
    inequality, r the distance to ``prev``), so the nearest is ``prev`` or a list member: those
    ``NEIGHBOURS`` distances decide. Otherwise the tree is searched with the distance to
    ``prev`` as the starting bound, so that the descent prunes most of the tree at once. Either
    way a sample strictly nearer than ``prev`` replaces it, so the answer is the nearest sample
    (with the same tie rule as :func:`knn` unless two samples are exactly equidistant)."""
    stack = np.empty(128, np.int64)
    sd = np.empty(128)
    d2b = np.empty(1)
    oi = np.empty(1, np.int64)
    for m in range(queries.shape[0]):
        _nearest_from(pts, lo, hi, start, end, left, right, nb, nb_r, prev[m, 0],
                      queries[m, 0], queries[m, 1], queries[m, 2], d2b, oi, stack, sd)
        out_d[m, 0] = math.sqrt(d2b[0])
        out_i[m, 0] = oi[0]


@njit(cache=True, nogil=True)
def knn1_chain(pts, lo, hi, start, end, left, right, nb, nb_r, queries, out_d, out_i):
    """Exact nearest sample of each query point (M, 3), as :func:`knn` with ``k = 1``, for
    queries in an order where each lies near the one before (a pad's sample grid, row by row):
    the first is searched cold, every later one as :func:`knn1_warm` from its predecessor's
    nearest sample (any seed gives the exact answer; a near one prunes the search)."""
    stack = np.empty(128, np.int64)
    sd = np.empty(128)
    d2b = np.empty(1)
    oi = np.empty(1, np.int64)
    for m in range(queries.shape[0]):
        x, y, z = queries[m, 0], queries[m, 1], queries[m, 2]
        if m == 0:
            _tree_one(pts, lo, hi, start, end, left, right, x, y, z, 1, d2b, oi, stack, sd)
        else:
            _nearest_from(pts, lo, hi, start, end, left, right, nb, nb_r, out_i[m - 1, 0], x, y, z, d2b, oi,
                          stack, sd)
        out_d[m, 0] = math.sqrt(d2b[0])
        out_i[m, 0] = oi[0]


def query(tree: KnnTree, points: np.ndarray, k: int = 1):
    """Exact nearest samples of ``points`` (M, 3) [m]: distances (M, k) [m] and indices (M, k)
    into the object's original ``points``."""
    q = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3)
    d = np.empty((len(q), k))
    i = np.empty((len(q), k), np.int64)
    a = tree.arrays()
    knn(*a[:1], *a[2:], q, k, d, i)
    return d, tree.perm[i]


# ----------------------------------------------------------------------------------------
# Algorithm 1, fused
# ----------------------------------------------------------------------------------------

# Slots of the float / int parameter vectors of :func:`refine_loop` (one array each instead of
# twenty scalar arguments: numba's dispatch cost grows with the argument count).
F_NORMAL_WEIGHT, F_MAX_STEP_M, F_MAX_STEP_RAD, F_DELTA_ERR, F_MATCH_RADIUS, F_OPPOSING_COS, \
    F_OMEGA, F_LAMBDA, F_ANCHOR_W2, F_LOCK_W2, F_CONTACT_TOL, F_D_LO, F_D_HI, F_D0 = range(14)
N_FLOAT = 14
I_MAX_ITER, I_PATIENCE, I_POLISH, I_NEIGHBOURS, I_HAS_MASK, I_USE_APPROACH, I_USE_ANCHOR, I_USE_LOCK, \
    I_REUSE_TAIL = range(9)
N_INT = 9


@njit(cache=True, nogil=True)
def _pads(grid, pnorm, side, v, pose, d, p, n_p):
    """Pad samples (M, 3) and normals in the object frame at ``pose`` and opening ``d``."""
    rv0 = pose[0, 0] * v[0] + pose[0, 1] * v[1] + pose[0, 2] * v[2]
    rv1 = pose[1, 0] * v[0] + pose[1, 1] * v[1] + pose[1, 2] * v[2]
    rv2 = pose[2, 0] * v[0] + pose[2, 1] * v[1] + pose[2, 2] * v[2]
    for i in range(grid.shape[0]):
        s = side[i] * d
        for r in range(3):
            p[i, r] = (pose[r, 0] * grid[i, 0] + pose[r, 1] * grid[i, 1] + pose[r, 2] * grid[i, 2] + pose[r, 3]
                       + s * (rv0 if r == 0 else (rv1 if r == 1 else rv2)))
            n_p[i, r] = pose[r, 0] * pnorm[i, 0] + pose[r, 1] * pnorm[i, 1] + pose[r, 2] * pnorm[i, 2]


@njit(cache=True, nogil=True)
def _metric(tp, tn, p, n_p, idx, lam, q, n_q):
    for i in range(p.shape[0]):
        j = idx[i, 0]
        for c in range(3):
            q[i, c] = tp[j, c]
            n_q[i, c] = tn[j, c]
    return fitting_error_terms(p, n_p, q, n_q, lam)


@njit(cache=True, nogil=True)
def _anchor_terms(pose, anchor, w2, h, g):
    """Soft prior keeping the pad midpoint near the demonstrated grasp point across the pad faces
    (gripper x and z); along the closing axis the surfaces alone decide. Adds ``w2 (I − y yᵀ)``
    and its right-hand side to the translation block of ``h`` (6, 6), ``g`` (6,)."""
    y0, y1, y2 = pose[0, 1], pose[1, 1], pose[2, 1]
    y = (y0, y1, y2)
    e = (anchor[0] - pose[0, 3], anchor[1] - pose[1, 3], anchor[2] - pose[2, 3])
    for r in range(3):
        acc = 0.0
        for c in range(3):
            pr = (1.0 if r == c else 0.0) - y[r] * y[c]
            h[3 + r, 3 + c] += w2 * pr
            acc += pr * e[c]
        g[3 + r] += w2 * acc


@njit(cache=True, nogil=True)
def _depth_lock_terms(pose, origin, w2, h, g):
    """Terms holding the gripper origin at ``origin``'s depth along gripper z."""
    z = (pose[0, 2], pose[1, 2], pose[2, 2])
    dz = z[0] * (origin[0] - pose[0, 3]) + z[1] * (origin[1] - pose[1, 3]) + z[2] * (origin[2] - pose[2, 3])
    for r in range(3):
        for c in range(3):
            h[3 + r, 3 + c] += w2 * z[r] * z[c]
        g[3 + r] += w2 * z[r] * dz


@njit(cache=True, nogil=True)
def _clip_norm(x, a, limit):
    """Slice ``x[a:a+3]`` scaled down to norm ``limit``: Eq. 6 only holds for small steps."""
    n = math.sqrt(x[a] ** 2 + x[a + 1] ** 2 + x[a + 2] ** 2)
    out = np.empty(3)
    s = 1.0 if n <= limit else limit / n
    for c in range(3):
        out[c] = x[a + c] * s
    return out


@njit(cache=True, nogil=True)
def refine_loop(tp, tn, lo, hi, start, end, left, right, nb, nb_r, mask, perm, grid, pnorm, side, finger, v, pose0,
                damping, n_app, anchor, origin, fp, ip):
    """Algorithm 1 from one start, both phases, in one compiled call (see
    :func:`cell.grasp.isf.refine` for the method; this is its loop, unchanged).

    Parameters
    ----------
    tp, tn, lo, hi, start, end, left, right, nb, nb_r
        The object's :class:`KnnTree` (:meth:`KnnTree.arrays`, tree order).
    mask : ndarray of bool, shape (N,)
        Phase-1 targets in object order (used when ``ip[I_HAS_MASK]``): sample ``c`` of the tree
        is a target when ``mask[perm[c]]``. Object order, so that a hand demonstration's mask is
        the flags Eq. 1-2's pass writes anyway (no scatter into tree order per call).
    perm : ndarray of int, shape (N,)
        :attr:`KnnTree.perm` (tree order to object order).
    grid, pnorm : ndarray, shape (M, 3); side : (M,); finger : (M,) int; v : (3,)
        :class:`cell.grasp.isf.PadLayout`.
    pose0 : ndarray, shape (4, 4)
    damping : (6,);  n_app, anchor, origin : (3,)
    fp, ip : float and int parameter vectors (slots ``F_*``, ``I_*``).

    Returns
    -------
    pose (4, 4), opening [m], (E_p_mm, E_n, E_total_mm), (share finger 1, share finger 2),
    (target share finger 1, finger 2), history (H,) of E_total [mm], iterations, converged
        A share is the fraction of the finger's pad samples within ``contact_tol`` of their
        nearest sample; the target share counts only those whose nearest sample is a target
        (0 without a mask).
    """
    m = grid.shape[0]
    k = ip[I_NEIGHBOURS]
    max_it, patience = ip[I_MAX_ITER], ip[I_PATIENCE]
    radius, opp = fp[F_MATCH_RADIUS], fp[F_OPPOSING_COS]
    lam, nw = fp[F_LAMBDA], fp[F_NORMAL_WEIGHT]
    d_lo, d_hi = fp[F_D_LO], fp[F_D_HI]
    pose = pose0.copy()
    d = fp[F_D0]
    p = np.empty((m, 3))
    n_p = np.empty((m, 3))
    q = np.empty((m, 3))
    n_q = np.empty((m, 3))
    dist = np.empty((m, k))
    idx = np.empty((m, k), np.int64)
    pm = np.empty((m, 3))
    npm = np.empty((m, 3))
    qm = np.empty((m, 3))
    nqm = np.empty((m, 3))
    sm = np.empty(m)
    okm = np.empty(m, np.bool_)
    hk = np.empty(m)
    kk = np.empty(m)
    zeros_g = np.zeros((3, 6))
    zeros_f = np.zeros(3)
    history = np.empty(1 + 2 * max_it)
    d2k = np.empty(k)
    ik = np.empty(k, np.int64)
    stack = np.empty(128, np.int64)
    sd = np.empty(128)

    _pads(grid, pnorm, side, v, pose, d, p, n_p)
    knn1_chain(tp, lo, hi, start, end, left, right, nb, nb_r, p, dist, idx)
    best_err = _metric(tp, tn, p, n_p, idx, lam, q, n_q)[2]
    best_pose, best_d, best_dist, best_idx, best_p, best_np = pose.copy(), d, dist.copy(), idx.copy(), p.copy(), n_p.copy()
    history[0] = best_err
    nh = 1
    total_it = 0
    converged = False
    n_phases = 2 if ip[I_POLISH] else 1
    # Phase 1's iterates after its best one (its "tail", at most patience of them), kept for
    # phase 2, which restarts from that best iterate: where phase 1's match at an iterate was
    # the one phase 2 makes (every pad sample within the radius matched to its nearest sample,
    # which is a target facing it), phase 2's iteration from it is phase 1's, operation for
    # operation, so its result is taken instead of recomputed (exact: the same bits).
    reuse = n_phases == 2 and ip[I_REUSE_TAIL] != 0
    n_tail_max = patience if reuse else 0
    t_pose = np.empty((n_tail_max, 4, 4))
    t_d = np.empty(n_tail_max)
    t_dist = np.empty((n_tail_max, m, k))
    t_idx = np.empty((n_tail_max, m, k), np.int64)
    t_p = np.empty((n_tail_max, m, 3))
    t_np = np.empty((n_tail_max, m, 3))
    t_err = np.empty(n_tail_max)
    t_same = np.zeros(n_tail_max, np.bool_)  # phase 1's match at tail iterate j was phase 2's
    best_same = False  # ... and at the best iterate
    n_tail = 0
    for phase in range(n_phases):
        polish = phase == 1
        since_best = 0
        budget = max_it
        if polish and best_same:
            # phase 2's first iterations are phase 1's tail while its matches were phase 2's
            done = False
            for j in range(n_tail):
                if budget == 0:
                    break
                total_it += 1
                budget -= 1
                pose[:, :] = t_pose[j]
                d = t_d[j]
                dist[:, :] = t_dist[j]
                idx[:, :] = t_idx[j]
                p[:, :] = t_p[j]
                n_p[:, :] = t_np[j]
                history[nh] = t_err[j]
                nh += 1
                since_best += 1  # a tail iterate did not improve on the (unchanged) best
                if since_best >= patience:
                    converged = True
                    done = True
                    break
                if not t_same[j]:
                    break
            if done:
                budget = 0
        for _ in range(budget):
            total_it += 1
            # -- correspondences (see cell.grasp.isf._match for the rule)
            K = 0
            same = True  # this match is the one phase 2 would make
            for i in range(m):
                sel = -1
                ok_n = True
                if polish:
                    if dist[i, 0] <= radius:
                        sel = idx[i, 0]
                        ok_n = (tn[sel, 0] * n_p[i, 0] + tn[sel, 1] * n_p[i, 1] + tn[sel, 2] * n_p[i, 2]) < opp
                elif dist[i, 0] <= radius:
                    # the nearest sample usually qualifies; only otherwise are the k nearest
                    # fetched (the same rule as scanning all k: the first that qualifies wins)
                    c = idx[i, 0]
                    if (not ip[I_HAS_MASK] or mask[perm[c]]) and \
                            tn[c, 0] * n_p[i, 0] + tn[c, 1] * n_p[i, 1] + tn[c, 2] * n_p[i, 2] < opp:
                        sel = c
                    else:
                        same = False
                    if sel < 0 and k > 1:
                        # the k nearest: from the nearest sample's neighbour list when that is
                        # provably exact, else by the tree
                        if not _knn_from_list(tp, nb, nb_r, c, dist[i, 0], p[i, 0], p[i, 1], p[i, 2], k, d2k, ik):
                            _tree_one(tp, lo, hi, start, end, left, right, p[i, 0], p[i, 1], p[i, 2], k, d2k,
                                      ik, stack, sd)
                        for j in range(1, k):
                            c = ik[j]
                            if d2k[j] > radius * radius or (ip[I_HAS_MASK] and not mask[perm[c]]):
                                continue
                            if tn[c, 0] * n_p[i, 0] + tn[c, 1] * n_p[i, 1] + tn[c, 2] * n_p[i, 2] < opp:
                                sel = c
                                break
                if sel < 0:
                    continue
                for c3 in range(3):
                    pm[K, c3] = p[i, c3]
                    npm[K, c3] = n_p[i, c3]
                    qm[K, c3] = tp[sel, c3]
                    nqm[K, c3] = tn[sel, c3]
                sm[K] = side[i]
                okm[K] = ok_n
                K += 1
            if reuse and not polish:
                if n_tail == 0:
                    best_same = same
                else:
                    t_same[n_tail - 1] = same
            if K < 3:
                break
            # -- Algorithm 1 line 5: pose step (Eq. 8) with the opening fixed
            c_old = pose[:3, 3].copy()
            hh, gg = surface_normal_equations(pm[:K], npm[:K], qm[:K], nqm[:K], c_old, nw, okm[:K])
            if ip[I_USE_ANCHOR]:
                _anchor_terms(pose, anchor, fp[F_ANCHOR_W2], hh, gg)
            if ip[I_USE_LOCK]:
                _depth_lock_terms(pose, origin, fp[F_LOCK_W2], hh, gg)
            if ip[I_USE_APPROACH]:
                ge, fe = approach_penalty_rows(pose[:3, 2].copy(), n_app)
                x = solve_pose_step(hh, gg, ge, fe, fp[F_OMEGA], damping)
            else:
                x = solve_pose_step(hh, gg, zeros_g, zeros_f, 0.0, damping)
            dr = _clip_norm(x, 0, fp[F_MAX_STEP_RAD])
            dt = _clip_norm(x, 3, fp[F_MAX_STEP_M])
            r_step = rotation_from_rotvec(dr)
            rot = pose[:3, :3].copy()
            for r3 in range(3):
                for c3 in range(3):
                    pose[r3, c3] = r_step[r3, 0] * rot[0, c3] + r_step[r3, 1] * rot[1, c3] + r_step[r3, 2] * rot[2, c3]
            for c3 in range(3):
                pose[c3, 3] = c_old[c3] + dt[c3]
            # -- line 6: opening step (Eq. 9) with the pose fixed, on the same correspondences
            rv = np.empty(3)
            for c3 in range(3):
                rv[c3] = pose[c3, 0] * v[0] + pose[c3, 1] * v[1] + pose[c3, 2] * v[2]
            for i in range(K):
                e0 = 0.0
                for c3 in range(3):
                    pn = (r_step[c3, 0] * (pm[i, 0] - c_old[0]) + r_step[c3, 1] * (pm[i, 1] - c_old[1])
                          + r_step[c3, 2] * (pm[i, 2] - c_old[2]) + c_old[c3] + dt[c3])
                    e0 += (pn - qm[i, c3]) * nqm[i, c3]
                hk[i] = e0
                kk[i] = sm[i] * (nqm[i, 0] * rv[0] + nqm[i, 1] * rv[1] + nqm[i, 2] * rv[2])
            d += finger_displacement(hk[:K], kk[:K], d, d_lo, d_hi)
            # -- line 7: err <- E(R*, t*, δd*) by Eq. 3 over all pad samples
            _pads(grid, pnorm, side, v, pose, d, p, n_p)
            # the metric and the next match need the nearest sample only (see the match); the
            # pads moved by one trust-region step at most, so last iteration's nearest samples
            # bound the search
            knn1_warm(tp, lo, hi, start, end, left, right, nb, nb_r, p, idx, dist, idx)
            err = _metric(tp, tn, p, n_p, idx, lam, q, n_q)[2]
            history[nh] = err
            nh += 1
            # line 4: stop once the error no longer falls by Δerr (with patience; keep the best)
            if err < best_err - fp[F_DELTA_ERR]:
                best_err, since_best = err, 0
                best_pose, best_d = pose.copy(), d
                best_dist, best_idx, best_p, best_np = dist.copy(), idx.copy(), p.copy(), n_p.copy()
                n_tail = 0
            else:
                if reuse and not polish and n_tail < n_tail_max:
                    t_pose[n_tail] = pose
                    t_d[n_tail] = d
                    t_dist[n_tail] = dist
                    t_idx[n_tail] = idx
                    t_p[n_tail] = p
                    t_np[n_tail] = n_p
                    t_err[n_tail] = err
                    t_same[n_tail] = False
                    n_tail += 1
                since_best += 1
                if since_best >= patience:
                    converged = True
                    break
        pose, d = best_pose.copy(), best_d
        dist, idx, p, n_p = best_dist.copy(), best_idx.copy(), best_p.copy(), best_np.copy()
    e = _metric(tp, tn, best_p, best_np, best_idx, lam, q, n_q)
    n1 = 0
    c1 = 0
    t1 = 0
    n2 = 0
    c2 = 0
    t2 = 0
    has_mask = ip[I_HAS_MASK] != 0
    for i in range(m):
        near = best_dist[i, 0] <= fp[F_CONTACT_TOL]
        on_target = near and has_mask and mask[perm[best_idx[i, 0]]]
        if finger[i] == 1:
            n1 += 1
            c1 += near
            t1 += on_target
        else:
            n2 += 1
            c2 += near
            t2 += on_target
    share = (c1 / max(n1, 1), c2 / max(n2, 1))
    target_share = (t1 / max(n1, 1), t2 / max(n2, 1))
    return best_pose, best_d, e, share, target_share, history[:nh].copy(), total_it, converged


def warm_up() -> None:
    """Compile (or load from the on-disk cache) every kernel with the argument types the planner
    passes, on a small synthetic object: called once at import so no job compiles."""
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(64, 3)) * 0.02
    nrm = pts / np.linalg.norm(pts, axis=1)[:, None]
    tree = build_tree(pts, nrm)
    query(tree, pts[:2], 2)
    g = np.zeros((2, 3))
    g[1, 1] = 0.01
    fp = np.zeros(N_FLOAT)
    ip = np.zeros(N_INT, np.int64)
    fp[F_MATCH_RADIUS], fp[F_D_HI], fp[F_D0], fp[F_OPPOSING_COS] = 0.04, 0.1, 0.05, 0.0
    ip[I_MAX_ITER], ip[I_PATIENCE], ip[I_NEIGHBOURS], ip[I_POLISH] = 2, 1, 1, 1
    ip[I_USE_APPROACH] = ip[I_USE_ANCHOR] = ip[I_USE_LOCK] = ip[I_HAS_MASK] = 1
    refine_loop(*tree.arrays(), np.ones(len(pts), np.bool_), tree.perm, g, -g, np.array([0.5, -0.5]), np.array([1, 2]),
                np.array([0.0, 1.0, 0.0]), np.eye(4), np.ones(6), np.array([0.0, 0.0, 1.0]), np.zeros(3),
                np.zeros(3), fp, ip)
