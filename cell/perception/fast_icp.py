"""The localise stage's fast path, compiled: voxel down-sampling and point-to-plane ICP of a
depth crop against the part's camera-facing model points, single-threaded (numba, ``nogil``).

These are the same computations as open3d's ``voxel_down_sample`` and ``registration_icp``
with ``TransformationEstimationPointToPlane`` (open3d 0.20), which the fast path called before
(:meth:`cell.perception.part_localiser.PartLocaliser.refine`):

- **voxel down-sampling** (:func:`voxel_down`): voxel indices ``floor((p - min + v/2) / v)``
  from the cloud's minimum bound, every voxel's points summed in input order and divided by
  their count; the voxels come out in index order (open3d's come in hash-map order: only the
  order of the source points differs, which changes nothing but the order of sums);
- **correspondences**: each transformed source point's nearest target point, kept when its
  squared distance is strictly below ``max_distance²`` (open3d's ``SearchHybrid`` with one
  neighbour); ``fitness`` = kept / source points, ``inlier_rmse`` = RMS of the kept distances;
- **one ICP step**: ``JᵀJ x = -Jᵀr`` over the correspondences, ``r = (s - t)·n_t``,
  ``J = [s × n_t, n_t]``; the update is ``Rz(x₂) Ry(x₁) Rx(x₀)`` and translation ``x₃..₅``,
  applied to the pose (left-multiplied) and to the moved source cloud;
- **stopping**: after at most ``max_iteration`` steps, or when fitness and RMSE both change by
  less than ``relative_fitness`` / ``relative_rmse`` in one step; the result is the last
  correspondence set's.

The nearest neighbour is exact (not approximate): the target points are the model's ICP cloud
in the object frame, bucketed once per part in a uniform grid (:class:`ModelGrid`), and a query
searches the block of cells around its own, grown until no point outside it can be nearer than
the best found. The
camera-facing subset of a pose is a mask over the same points, so the grid is never rebuilt.
Results agree with open3d's to rounding (open3d sums over OpenMP threads in a
thread-dependent order), which ``tests/test_pipeline_fast_icp.py`` checks on rendered frames.
Compiled once at start (:func:`compile_kernels`, numba's on-disk cache), never inside a job.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class ModelGrid:
    """Model points (N, 3) [m] (object frame) bucketed in cubic cells of side ``cell_m``, the
    grid reaching ``reach_m`` beyond the points on every side (a query farther than that from
    every point has no correspondence).

    ``points`` and ``normals`` are stored cell by cell (row-major over ``dims``, the last axis
    fastest): the points of cell ``c`` are ``points[start[c]:start[c + 1]]``, so a run of cells
    along the last axis is one contiguous slice. ``source_index`` (N,) maps them back to the
    rows of the points given; ``lo`` (3,) is the grid's corner [m]. ``cell_nearest`` (cells,)
    is the point (a row of ``points``) nearest each cell's centre: a query's first candidate
    when it has no earlier correspondence (:func:`_correspond_hinted_py`). ``cell_opposite``
    (cells,) is the point nearest the cell's centre among those whose normal points against
    the normal of ``cell_nearest`` (negative dot product), within ``OPPOSITE_CELLS`` cells of
    the point's own cell, -1 where there is none: the candidate when ``cell_nearest`` is not
    among the matched points (:func:`_cell_opposite_py`)."""

    points: np.ndarray
    normals: np.ndarray
    source_index: np.ndarray
    lo: np.ndarray
    cell_m: float
    reach_m: float
    dims: np.ndarray
    start: np.ndarray
    cell_nearest: np.ndarray
    cell_opposite: np.ndarray


# How far (in cells) from a model point its cell_opposite entries reach. Not a tunable: any value
# gives the same correspondences (a candidate only bounds the exact search); 2 cells give a
# candidate to ~97 % of the first pass's queries on the mug at ~30 ms per part at start-up.
OPPOSITE_CELLS = 2


def model_grid(points: np.ndarray, normals: np.ndarray, cell_m: float, reach_m: float) -> ModelGrid:
    """Bucket ``points`` (N, 3) with ``normals`` (N, 3) [m] in cells of ``cell_m`` [m] for
    correspondences up to ``reach_m`` [m] away (:class:`ModelGrid`)."""
    pts = np.asarray(points, float)
    lo = pts.min(axis=0) - reach_m
    dims = np.floor((pts.max(axis=0) + reach_m - lo) / cell_m).astype(np.int64) + 1
    ijk = np.minimum(np.floor((pts - lo) / cell_m).astype(np.int64), dims - 1)
    cell = (ijk[:, 0] * dims[1] + ijk[:, 1]) * dims[2] + ijk[:, 2]
    order = np.argsort(cell, kind="stable").astype(np.int64)
    start = np.searchsorted(cell[order], np.arange(int(np.prod(dims)) + 1)).astype(np.int64)
    from scipy.spatial import cKDTree

    # every cell centre's nearest point (row-major cells, as ``start``), as a row of the sorted points
    axes = [lo[a] + (np.arange(dims[a]) + 0.5) * cell_m for a in range(3)]
    centres = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    rank = np.empty(len(order), np.int64)
    rank[order] = np.arange(len(order))
    nearest = rank[cKDTree(pts).query(centres)[1]] if len(pts) else np.full(len(centres), -1, np.int64)
    spts = np.ascontiguousarray(pts[order])
    snrm = np.ascontiguousarray(np.asarray(normals, float)[order])
    nearest = np.ascontiguousarray(nearest, np.int64)
    opposite = _opposite_kernel()(spts, snrm, lo, float(cell_m), dims, nearest, OPPOSITE_CELLS)
    return ModelGrid(spts, snrm, order, lo, float(cell_m), float(reach_m), dims, start, nearest, opposite)


def _cell_opposite_py(points, normals, lo, h, dims, cnear, reach_cells):
    """:attr:`ModelGrid.cell_opposite`: for every cell, the point of ``points`` (N, 3) nearest
    its centre among those within ``reach_cells`` cells of the point's own cell whose normal
    (``normals`` (N, 3)) has a negative dot product with the normal of the cell's nearest point
    ``cnear`` (cells,); -1 where there is none.

    Why: on a thin wall (the mug's) a scene point near the outer, camera-facing wall often has
    a cell whose nearest model point lies on the inner wall, which faces away and is not
    matched; with no candidate its search grows block by block (~60 % of the first pass's
    first queries). The other wall's point is a matched candidate there."""
    n = dims[0] * dims[1] * dims[2]
    best = np.full(n, np.inf)
    out = np.full(n, -1, np.int32)  # half the cache footprint of int64: read at random in a search
    for p in range(points.shape[0]):
        ci = min(np.int64(np.floor((points[p, 0] - lo[0]) / h)), dims[0] - 1)
        cj = min(np.int64(np.floor((points[p, 1] - lo[1]) / h)), dims[1] - 1)
        ck = min(np.int64(np.floor((points[p, 2] - lo[2]) / h)), dims[2] - 1)
        for i in range(max(ci - reach_cells, 0), min(ci + reach_cells, dims[0] - 1) + 1):
            for j in range(max(cj - reach_cells, 0), min(cj + reach_cells, dims[1] - 1) + 1):
                for k in range(max(ck - reach_cells, 0), min(ck + reach_cells, dims[2] - 1) + 1):
                    c = (i * dims[1] + j) * dims[2] + k
                    q = cnear[c]
                    if q < 0 or (normals[p, 0] * normals[q, 0] + normals[p, 1] * normals[q, 1]
                                 + normals[p, 2] * normals[q, 2]) >= 0:
                        continue
                    dx = points[p, 0] - (lo[0] + (i + 0.5) * h)
                    dy = points[p, 1] - (lo[1] + (j + 0.5) * h)
                    dz = points[p, 2] - (lo[2] + (k + 0.5) * h)
                    d2 = dx * dx + dy * dy + dz * dz
                    if d2 < best[c]:
                        best[c] = d2
                        out[c] = np.int32(p)
    return out


def _voxel_down_py(points, voxel):
    """Voxel down-sampling (M, 3) of ``points`` (N, 3) [m] with voxel side ``voxel`` [m]: the
    mean of each occupied voxel's points (open3d's rule, module doc), the voxels in the order
    of their first point. The voxels are found by open addressing on their index triple."""
    n = points.shape[0]
    if n == 0:
        return np.empty((0, 3))
    lo = np.empty(3)
    for a in range(3):
        lo[a] = points[0, a]
    for i in range(1, n):
        for a in range(3):
            if points[i, a] < lo[a]:
                lo[a] = points[i, a]
    half = voxel * 0.5
    size = 1
    while size < 2 * n:
        size *= 2
    keys = np.empty((size, 3), np.int64)
    slot_of = np.full(size, -1, np.int64)  # table slot -> output row
    acc = np.zeros((n, 3))
    count = np.zeros(n, np.int64)
    m = 0
    for i in range(n):
        ix = np.int64(np.floor((points[i, 0] - (lo[0] - half)) / voxel))
        iy = np.int64(np.floor((points[i, 1] - (lo[1] - half)) / voxel))
        iz = np.int64(np.floor((points[i, 2] - (lo[2] - half)) / voxel))
        hsh = (ix * 73856093) ^ (iy * 19349663) ^ (iz * 83492791)
        slot = hsh & (size - 1)
        while True:
            row = slot_of[slot]
            if row < 0:
                keys[slot, 0], keys[slot, 1], keys[slot, 2] = ix, iy, iz
                slot_of[slot] = m
                row = m
                m += 1
                break
            if keys[slot, 0] == ix and keys[slot, 1] == iy and keys[slot, 2] == iz:
                break
            slot = (slot + 1) & (size - 1)
        acc[row, 0] += points[i, 0]  # in input order, as open3d sums them
        acc[row, 1] += points[i, 1]
        acc[row, 2] += points[i, 2]
        count[row] += 1
    out = np.empty((m, 3))
    for r in range(m):
        for a in range(3):
            out[r, a] = acc[r, a] / count[r]
    return out


def _within_py(points, ctr, r2):
    """The rows of ``points`` (N, 3) within squared distance ``r2`` of ``ctr`` (3,), in order."""
    n = points.shape[0]
    out = np.empty((n, 3))  # one pass: the kept rows written as they are found, then cut
    k = 0
    for i in range(n):
        dx = points[i, 0] - ctr[0]
        dy = points[i, 1] - ctr[1]
        dz = points[i, 2] - ctr[2]
        if dx * dx + dy * dy + dz * dz <= r2:
            out[k, 0], out[k, 1], out[k, 2] = points[i, 0], points[i, 1], points[i, 2]
            k += 1
    return out[:k]  # the first k rows: C-contiguous


def _facing_py(points, normals, cam):
    """Mask (N,): the points whose normal faces ``cam`` (3,), ``n · (cam - p) > 0``."""
    n = points.shape[0]
    out = np.empty(n, np.bool_)
    for i in range(n):
        out[i] = (normals[i, 0] * (cam[0] - points[i, 0]) + normals[i, 1] * (cam[1] - points[i, 1])
                  + normals[i, 2] * (cam[2] - points[i, 2])) > 0
    return out


def _nearest_py(px, py, pz, tpts, mask, lo, h, dims, start, r2max):
    """Index of the nearest ``mask``-ed grid point to ``(px, py, pz)`` with squared distance
    strictly below ``r2max``, and that squared distance; (-1, inf) when none.

    The block of cells within ``w`` cells of the query's is searched, ``w`` = 1, 2, ..., until
    every point outside the block is provably farther than the best found, or than the
    correspondence distance (the block's nearest face beyond the query, sides at the grid's
    edge excluded)."""
    ci = np.int64(np.floor((px - lo[0]) / h))
    cj = np.int64(np.floor((py - lo[1]) / h))
    ck = np.int64(np.floor((pz - lo[2]) / h))
    if ci < 0 or cj < 0 or ck < 0 or ci >= dims[0] or cj >= dims[1] or ck >= dims[2]:
        return -1, np.inf  # beyond the grid's reach: no model point within r2max
    best = np.inf
    bi = -1
    w = 1
    while True:
        i0, i1 = max(ci - w, 0), min(ci + w, dims[0] - 1)
        j0, j1 = max(cj - w, 0), min(cj + w, dims[1] - 1)
        k0, k1 = max(ck - w, 0), min(ck + w, dims[2] - 1)
        for i in range(i0, i1 + 1):
            for j in range(j0, j1 + 1):
                row = (i * dims[1] + j) * dims[2]
                for t in range(start[row + k0], start[row + k1 + 1]):  # one run of cells along z
                    if not mask[t]:
                        continue
                    dx = tpts[t, 0] - px
                    dy = tpts[t, 1] - py
                    dz = tpts[t, 2] - pz
                    d2 = dx * dx + dy * dy + dz * dz
                    if d2 < best:
                        best = d2
                        bi = t
        bound = np.inf
        if i0 > 0:
            bound = min(bound, px - (lo[0] + i0 * h))
        if i1 < dims[0] - 1:
            bound = min(bound, lo[0] + (i1 + 1) * h - px)
        if j0 > 0:
            bound = min(bound, py - (lo[1] + j0 * h))
        if j1 < dims[1] - 1:
            bound = min(bound, lo[1] + (j1 + 1) * h - py)
        if k0 > 0:
            bound = min(bound, pz - (lo[2] + k0 * h))
        if k1 < dims[2] - 1:
            bound = min(bound, lo[2] + (k1 + 1) * h - pz)
        if bound == np.inf or best <= bound * bound or bound * bound >= r2max:
            break
        w += 1
    if best < r2max:
        return bi, best
    return -1, np.inf


def _opposite_kernel():
    """:func:`_cell_opposite_py` compiled (numba's on-disk cache), once, by the first
    :func:`model_grid`: a part's grid is built when its localiser is, never in a job."""
    global _cell_opposite
    if _cell_opposite is _cell_opposite_py:
        from numba import njit

        _cell_opposite = njit(cache=True, nogil=True)(_cell_opposite_py)
    return _cell_opposite


def _correspond_hinted_py(src, tpts, mask, lo, h, dims, start, r2max, idx, cnear, copp):
    """:func:`_correspond_py` given candidates: ``idx`` (M,) holds each source point's last
    correspondence on entry (-1: none), ``cnear`` the model point nearest each cell's centre
    and ``copp`` the nearest one with an opposite normal (:class:`ModelGrid`; read only when
    ``cnear``'s point is not ``mask``-ed). The nearest ``mask``-ed point is no farther than a ``mask``-ed
    candidate, so when the nearer candidate is within the correspondence distance only the cells
    meeting the box of its distance around the query are scanned, in the same cell and point
    order as :func:`_nearest_py`'s blocks (so the same point wins a tie); otherwise
    :func:`_nearest_py`. The same correspondences, found faster: in an ICP step the pose moves
    little and the last correspondence bounds the search to a cell or a few instead of the 27
    of the smallest block, and a first query far off the surface would otherwise grow its block
    up to the correspondence distance. (Written out in one loop: a call per point cost ~40 %.)"""
    count = 0
    err2 = 0.0
    d0, d1, d2 = dims[0], dims[1], dims[2]
    h2 = h * h
    for i in range(src.shape[0]):
        px, py, pz = src[i, 0], src[i, 1], src[i, 2]
        fx, fy, fz = (px - lo[0]) / h, (py - lo[1]) / h, (pz - lo[2]) / h
        ci, cj, ck = np.int64(np.floor(fx)), np.int64(np.floor(fy)), np.int64(np.floor(fz))
        if ci < 0 or cj < 0 or ck < 0 or ci >= d0 or cj >= d1 or ck >= d2:
            idx[i] = -1  # beyond the grid's reach: no model point within r2max
            continue
        bound = np.inf
        c = idx[i]
        if c >= 0 and mask[c]:
            dx, dy, dz = tpts[c, 0] - px, tpts[c, 1] - py, tpts[c, 2] - pz
            bound = dx * dx + dy * dy + dz * dz
        if not bound <= h2:
            # no last correspondence within a cell side: the cell's own nearest point may bound
            # the box tighter (a last one this near already keeps it to a few cells; skipping
            # the lookup saves a read of the large cnear table per point)
            cell = (ci * d1 + cj) * d2 + ck
            c = cnear[cell]
            if c >= 0 and not mask[c]:
                c = np.int64(copp[cell])  # the other wall's point, when the nearest one faces away
            if c >= 0 and mask[c]:
                dx, dy, dz = tpts[c, 0] - px, tpts[c, 1] - py, tpts[c, 2] - pz
                bound = min(bound, dx * dx + dy * dy + dz * dz)
        if not bound < r2max:
            t, best = _nearest(px, py, pz, tpts, mask, lo, h, dims, start, r2max)
        else:
            # the box's half side in cells: the candidate's distance, padded against the
            # rounding of the square root
            rh = (np.sqrt(bound) * (1.0 + 1e-9) + 1e-12) / h
            i0, i1 = max(np.int64(np.floor(fx - rh)), 0), min(np.int64(np.floor(fx + rh)), d0 - 1)
            j0, j1 = max(np.int64(np.floor(fy - rh)), 0), min(np.int64(np.floor(fy + rh)), d1 - 1)
            k0, k1 = max(np.int64(np.floor(fz - rh)), 0), min(np.int64(np.floor(fz + rh)), d2 - 1)
            best = np.inf
            t = -1
            for a in range(i0, i1 + 1):
                for b in range(j0, j1 + 1):
                    row = (a * d1 + b) * d2
                    for q in range(start[row + k0], start[row + k1 + 1]):  # one run of cells along z
                        if mask[q]:
                            ex, ey, ez = tpts[q, 0] - px, tpts[q, 1] - py, tpts[q, 2] - pz
                            e2 = ex * ex + ey * ey + ez * ez
                            if e2 < best:
                                best = e2
                                t = q
            if not best < r2max:
                t, best = -1, np.inf
        idx[i] = t
        if t >= 0:
            count += 1
            err2 += best
    return count, err2


def _correspond_py(src, tpts, mask, lo, h, dims, start, r2max, idx):
    """Nearest target of every source point (``idx``: its index or -1); returns
    ``(count, sum of squared distances)``."""
    count = 0
    err2 = 0.0
    for i in range(src.shape[0]):
        t, d2 = _nearest(src[i, 0], src[i, 1], src[i, 2], tpts, mask, lo, h, dims, start, r2max)
        idx[i] = t
        if t >= 0:
            count += 1
            err2 += d2
    return count, err2


def _solve6_py(a, b):
    """``a x = b`` for the symmetric positive semi-definite (6, 6) ``a`` (LDLᵀ; a zero pivot
    gives a zero component, as Eigen's LDLT solve does)."""
    n = 6
    L = np.zeros((n, n))
    d = np.zeros(n)
    for j in range(n):
        s = a[j, j]
        for k in range(j):
            s -= L[j, k] * L[j, k] * d[k]
        d[j] = s
        L[j, j] = 1.0
        for i in range(j + 1, n):
            s = a[i, j]
            for k in range(j):
                s -= L[i, k] * L[j, k] * d[k]
            L[i, j] = s / d[j] if d[j] != 0.0 else 0.0
    y = np.zeros(n)
    for i in range(n):
        s = b[i]
        for k in range(i):
            s -= L[i, k] * y[k]
        y[i] = s
    for i in range(n):
        y[i] = y[i] / d[i] if d[i] > 1e-300 else 0.0
    x = np.zeros(n)
    for i in range(n - 1, -1, -1):
        s = y[i]
        for k in range(i + 1, n):
            s -= L[k, i] * x[k]
        x[i] = s
    return x


def _icp_py(source, init, tpts, tnrm, mask, lo, h, dims, start, cnear, copp, max_distance, max_iteration,
            relative_fitness, relative_rmse, idx):
    """Point-to-plane ICP of ``source`` (M, 3) onto the ``mask``-ed target points (module doc).

    ``idx`` (M,): each source point's candidate target on entry (-1: none), its last
    correspondence on return (:func:`_correspond_hinted_py`; the candidates change how fast the
    correspondences are found, never which).

    Returns ``(transformation (4, 4), fitness, inlier_rmse [m], steps)``: ``transformation``
    maps source to target, starting from ``init`` (4, 4)."""
    m = source.shape[0]
    T = init.copy()
    pcd = np.empty((m, 3))
    for i in range(m):
        for a in range(3):
            pcd[i, a] = T[a, 0] * source[i, 0] + T[a, 1] * source[i, 1] + T[a, 2] * source[i, 2] + T[a, 3]
    r2max = max_distance * max_distance
    count, err2 = _correspond_hinted(pcd, tpts, mask, lo, h, dims, start, r2max, idx, cnear, copp)
    fitness = count / m if m > 0 else 0.0
    rmse = np.sqrt(err2 / count) if count > 0 else 0.0
    steps = 0
    jac = np.empty((m, 6))
    res = np.empty(m)
    for _ in range(max_iteration):
        # the correspondences' rows of J and r (a source point without one: a zero row)
        for i in range(m):
            t = idx[i]
            if t < 0:
                for u in range(6):
                    jac[i, u] = 0.0
                res[i] = 0.0
                continue
            sx, sy, sz = pcd[i, 0], pcd[i, 1], pcd[i, 2]
            nx, ny, nz = tnrm[t, 0], tnrm[t, 1], tnrm[t, 2]
            res[i] = (sx - tpts[t, 0]) * nx + (sy - tpts[t, 1]) * ny + (sz - tpts[t, 2]) * nz
            jac[i, 0] = sy * nz - sz * ny
            jac[i, 1] = sz * nx - sx * nz
            jac[i, 2] = sx * ny - sy * nx
            jac[i, 3] = nx
            jac[i, 4] = ny
            jac[i, 5] = nz
        jtj = jac.T @ jac
        jtr = jac.T @ res
        x = _solve6(jtj, -jtr)
        ca, sa = np.cos(x[0]), np.sin(x[0])
        cb, sb = np.cos(x[1]), np.sin(x[1])
        cg, sg = np.cos(x[2]), np.sin(x[2])
        U = np.eye(4)  # Rz(gamma) @ Ry(beta) @ Rx(alpha), then the translation
        U[0, 0], U[0, 1], U[0, 2] = cg * cb, cg * sb * sa - sg * ca, cg * sb * ca + sg * sa
        U[1, 0], U[1, 1], U[1, 2] = sg * cb, sg * sb * sa + cg * ca, sg * sb * ca - cg * sa
        U[2, 0], U[2, 1], U[2, 2] = -sb, cb * sa, cb * ca
        U[0, 3], U[1, 3], U[2, 3] = x[3], x[4], x[5]
        T = U @ T
        for i in range(m):
            px, py, pz = pcd[i, 0], pcd[i, 1], pcd[i, 2]
            for a in range(3):
                pcd[i, a] = U[a, 0] * px + U[a, 1] * py + U[a, 2] * pz + U[a, 3]
        steps += 1
        prev_fitness, prev_rmse = fitness, rmse
        count, err2 = _correspond_hinted(pcd, tpts, mask, lo, h, dims, start, r2max, idx, cnear, copp)
        fitness = count / m if m > 0 else 0.0
        rmse = np.sqrt(err2 / count) if count > 0 else 0.0
        if abs(prev_fitness - fitness) < relative_fitness and abs(prev_rmse - rmse) < relative_rmse:
            break
    return T, fitness, rmse, steps


_voxel_down = None  # the kernels, compiled by compile_kernels
_within = None
_facing = None
_icp = None


def voxel_down(points: np.ndarray, voxel: float) -> np.ndarray:
    """Voxel down-sampling (M, 3) of ``points`` (N, 3) [m], voxel side ``voxel`` [m] (open3d's
    ``voxel_down_sample``: each occupied voxel's mean, module doc)."""
    compile_kernels()
    return _voxel_down(np.ascontiguousarray(points, float), float(voxel))


def within(points: np.ndarray, centre: np.ndarray, radius: float) -> np.ndarray:
    """The rows of ``points`` (N, 3) [m] within ``radius`` [m] of ``centre`` (3,), in order."""
    compile_kernels()
    return _within(np.ascontiguousarray(points, float), np.ascontiguousarray(centre, float), float(radius) ** 2)


def facing(points: np.ndarray, normals: np.ndarray, camera: np.ndarray) -> np.ndarray:
    """Mask (N,) of the ``points`` (N, 3) whose ``normals`` (N, 3) face ``camera`` (3,) [m]:
    ``n · (camera - p) > 0``."""
    compile_kernels()
    return _facing(np.ascontiguousarray(points, float), np.ascontiguousarray(normals, float),
                   np.ascontiguousarray(camera, float))


def icp(source: np.ndarray, init: np.ndarray, grid: ModelGrid, mask: np.ndarray, max_distance: float,
        max_iteration: int, relative_fitness: float, relative_rmse: float, hint: np.ndarray | None = None):
    """Point-to-plane ICP of ``source`` (M, 3) [m] onto the grid's points where ``mask`` (N,)
    holds, from ``init`` (4, 4) (source -> target frame).

    ``hint``: optional int64 (M,) array of candidate grid targets per source point (-1: none),
    e.g. the correspondences of an ICP of the same source just before; it is overwritten with
    this ICP's last correspondences. It only speeds up the exact nearest-neighbour search: the
    result is the same with any hint or none.

    Returns
    -------
    transformation : ndarray, shape (4, 4)
    fitness : float
        Share of the source points with a target within ``max_distance``.
    inlier_rmse : float
        RMS distance of those correspondences [m].
    steps : int
        ICP steps taken (at most ``max_iteration``).
    """
    if max_distance > grid.reach_m:
        raise ValueError(f"correspondence distance {max_distance} m beyond the grid's reach {grid.reach_m} m")
    compile_kernels()
    source = np.ascontiguousarray(source, float)
    if hint is None:
        hint = np.full(len(source), -1, np.int64)
    elif hint.dtype != np.int64 or hint.shape != (len(source),) or not hint.flags.c_contiguous:
        raise ValueError(f"hint must be a contiguous int64 array of shape ({len(source)},)")
    elif len(hint) and (hint.min() < -1 or hint.max() >= len(grid.points)):
        raise ValueError("hint holds an index outside the grid's points")
    return _icp(source, np.ascontiguousarray(init, float), grid.points,
                grid.normals, np.ascontiguousarray(mask, np.bool_), grid.lo, grid.cell_m, grid.dims, grid.start,
                grid.cell_nearest, grid.cell_opposite, float(max_distance), int(max_iteration), float(relative_fitness),
                float(relative_rmse), hint)


def compile_kernels() -> None:
    """Compile (or load from numba's on-disk cache) the kernels, once, when a localiser is built
    (the service's start-up), never in a job; not at import, so that importing the localiser
    loads no numba before the service's bus serves."""
    global _voxel_down, _within, _facing, _icp
    if _icp is None:
        from numba import njit

        opts = dict(cache=True, nogil=True)
        # the compiled helpers take the plain functions' names, which the ICP kernel calls
        g = globals()
        for name in ("_nearest", "_correspond", "_correspond_hinted", "_solve6"):
            g[name] = njit(**opts)(g[name + "_py"])
        vd = njit(**opts)(_voxel_down_py)
        vd(np.zeros((2, 3)), 1.0)
        wi = njit(**opts)(_within_py)
        wi(np.zeros((2, 3)), np.zeros(3), 1.0)
        fa = njit(**opts)(_facing_py)
        fa(np.zeros((2, 3)), np.zeros((2, 3)), np.zeros(3))
        kern = njit(**opts)(_icp_py)
        grid = model_grid(np.eye(3), np.eye(3), 1.0, 1.0)
        kern(np.eye(3), np.eye(4), grid.points, grid.normals, np.ones(3, np.bool_), grid.lo, grid.cell_m, grid.dims,
             grid.start, grid.cell_nearest, grid.cell_opposite, 1.0, 1, 1e-6, 1e-6, np.full(3, -1, np.int64))
        _voxel_down, _within, _facing, _icp = vd, wi, fa, kern


_nearest = _nearest_py  # compiled in place by compile_kernels
_correspond = _correspond_py
_correspond_hinted = _correspond_hinted_py
_solve6 = _solve6_py
_cell_opposite = _cell_opposite_py
