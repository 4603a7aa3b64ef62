"""Minkowski difference of two sphere unions and the shortest escape vector (paper §3.2.2,
Eq. 10-12, Fig. 6b-d).

Sign convention. With the object ``P = ∪ A_i`` and the gripper ``G = ∪ B_j`` in the object
frame, translating the gripper by ``t`` leaves it free of the object iff
``|c_Ai - (c_Bj + t)| >= r_Ai + r_Bj`` for all pairs, i.e. iff ``t`` lies outside every ball
``A_i ⊖ B_j`` (Eq. 11). The escape vector is the shortest such ``t``: the grid point outside the
union (Eq. 10) nearest the origin, found by evaluating Eq. 12 on a grid. It is the translation to
apply to the gripper, in the object frame (the paper's "vector from this point to the origin"
moves the object instead; it is ``-t``).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
from numba import njit
from scipy.spatial import cKDTree

from .config import EscapeConfig
from .errors import EmptySphereSet, EscapeNotFound
from .spheres import SphereSet, lift_balls


# --- Eq. 11 / Eq. 10 -------------------------------------------------------------------------
def minkowski_sphere_pair(c_a: np.ndarray, r_a: np.ndarray, c_b: np.ndarray, r_b: np.ndarray):
    """Paper Eq. (11): ``A_i ⊖ B_j = Sphere(c_Ai - c_Bj, r_Ai + r_Bj)``.

    Parameters
    ----------
    c_a, c_b : ndarray, shape (..., 3)
        Centres [m] (broadcast against each other).
    r_a, r_b : ndarray, shape (...)
        Radii [m].

    Returns
    -------
    centers : ndarray, shape (..., 3)
    radii : ndarray, shape (...)
    """
    return np.asarray(c_a) - np.asarray(c_b), np.asarray(r_a) + np.asarray(r_b)


class ObjectSphereIndex:
    """An object's spheres indexed once per object: uniform grids of the centres, one per radius
    class (quintiles), for the compiled pair scan of :func:`minkowski_difference`, and the spheres
    ordered by x for :func:`exact_clearance`'s scan.

    Parameters
    ----------
    spheres : SphereSet
        Object spheres (object frame).
    min_cell : float
        [m] smallest grid cell (``escape.object_cell``): a gripper sphere's scan reaches the
        search radius (~16 mm) past its own radius, so much finer cells only add empty visits.
    classes : int
        Radius classes (quantiles of the radii): each gets its own grid with cells at least its
        largest radius, so a few large interior spheres do not widen every gripper sphere's scan.
    """

    def __init__(self, spheres: SphereSet, min_cell: float, classes: int = 5):
        self.spheres = spheres
        r = spheres.radii
        edges = np.quantile(r, np.linspace(0, 1, classes + 1))
        cls = np.clip(np.searchsorted(edges, r, side="right") - 1, 0, classes - 1)
        self.grids = []
        for k in range(classes):
            idx = np.flatnonzero(cls == k)
            if len(idx):
                c = np.ascontiguousarray(spheres.centers[idx], dtype=np.float64)
                rr = np.ascontiguousarray(r[idx], dtype=np.float64)
                rmax = float(rr.max())
                lo, dims, h, start, cs, rs = _grid_build(c, rr, max(rmax, min_cell), 8 * len(rr) + 4096)
                cells, slab = _occupied_cells(start, dims)
                self.grids.append((lo, dims, h, start, cs, rs, rmax, cells, slab))
        self.lo = (spheres.centers - r[:, None]).min(axis=0)
        self.hi = (spheres.centers + r[:, None]).max(axis=0)
        # the spheres ordered by x, for the compiled clearance scan (exact_clearance)
        order = np.argsort(spheres.centers[:, 0], kind="stable")
        self.xs_centers = np.ascontiguousarray(spheres.centers[order], dtype=np.float64)
        self.xs_radii = np.ascontiguousarray(r[order], dtype=np.float64)
        self.xs = np.ascontiguousarray(self.xs_centers[:, 0])
        self.rmax = float(r.max())
        # and counting-sorted into one uniform grid (cell as the radius classes' grids, at least
        # the largest radius): the clearance scan visits the cells within a gripper sphere's reach
        # instead of the whole x-slab (exact_clearance, _min_pair_gap_grid)
        self.grid_cell = max(self.rmax, min_cell)
        self.all_grid = clearance_grid(self.xs_centers, self.xs_radii, self.grid_cell)
        self._cap = 1 << 14  # pair buffer size, grown to the largest union seen


def clearance_grid(centers: np.ndarray, radii: np.ndarray, cell: float) -> tuple:
    """Spheres (centres (N, 3), radii (N,) [m]) counting-sorted into a uniform grid of cell
    ``cell`` [m] (:func:`_grid_build`) for :func:`exact_clearance`'s scan."""
    return _grid_build(np.ascontiguousarray(centers, dtype=np.float64), np.ascontiguousarray(radii, dtype=np.float64),
                       float(cell), 8 * len(radii) + 4096)


def minkowski_difference(obj: ObjectSphereIndex, grip: SphereSet, search_radius: float,
                         margin: float = 0.0) -> SphereSet | None:
    """Paper Eq. (10): ``P ⊖ G = ∪ {A_i ⊖ B_j}``, restricted to the pairs that can matter.

    A pair's ball can contain a translation ``t`` with ``|t| <= search_radius`` only if
    ``|c_Ai - c_Bj| < r_Ai + r_Bj + margin + search_radius``; all other pairs are pruned (a
    compiled scan of the object grid cells near each gripper sphere, :func:`_pair_union`), so the
    |A|·|B| union is never built. Inside the search ball the pruned union is exactly the full one.

    Parameters
    ----------
    obj : ObjectSphereIndex
        Object spheres P (object frame), indexed.
    grip : SphereSet
        Gripper spheres G, already in the object frame.
    search_radius : float
        [m] radius around the origin where the union must be exact.
    margin : float
        [m] clearance added to every pair radius (a free ``t`` then keeps this gap).

    Returns
    -------
    SphereSet or None
        Centres ``c_ij`` (K, 3), radii ``r_ij + margin`` (K,); ``labels`` = gripper sphere index j.
        None when no pair is within reach (nothing to avoid inside the search ball).
    """
    return _pruned_union(obj, grip, search_radius, margin)[0]


def _pruned_union(index: ObjectSphereIndex, grip: SphereSet, search_radius: float,
                  margin: float) -> tuple[SphereSet | None, np.ndarray | None]:
    """:func:`minkowski_difference` and the balls' centre norms ``|c_ij|`` (K,) [m] (the escape
    search needs them; the scan has them for free)."""
    gc = np.ascontiguousarray(grip.centers, dtype=np.float64)
    gr = np.ascontiguousarray(grip.radii, dtype=np.float64)
    slack = float(margin + search_radius)
    while True:
        cap = index._cap
        oc, orad, oj, onorm = np.empty((cap, 3)), np.empty(cap), np.empty(cap, np.int64), np.empty(cap)
        n = 0
        for lo, dims, h, start, cs, rs, rmax, cells, slab in index.grids:
            n = _pair_union(gc, gr, lo, dims, h, start, cs, rs, rmax, cells, slab, slack, float(margin), oc, orad, oj,
                            onorm, n)
        if n <= cap:
            break
        index._cap = 1 << int(np.ceil(np.log2(n)))  # overflowed: count known, rerun with room
    if n == 0:
        return None, None
    # differences and sums of two valid sets' entries: finite, radii > 0 (no re-check per call)
    return SphereSet.trusted(oc[:n], orad[:n], oj[:n]), onorm[:n]


@njit(cache=True, nogil=True, inline="always")
def _cell_range(px, py, pz, reach, lo, dims, h):
    """The grid cells (inclusive index ranges x0, x1, y0, y1, z0, z1) of a grid with origin
    ``lo`` (3,), cell ``h`` [m] and ``dims`` (3,) that the cube of half-side ``reach`` [m] about
    ``(px, py, pz)`` touches, clipped to the grid (a range may be empty)."""
    x0 = max(int(np.floor((px - reach - lo[0]) / h)), 0)
    x1 = min(int(np.floor((px + reach - lo[0]) / h)), dims[0] - 1)
    y0 = max(int(np.floor((py - reach - lo[1]) / h)), 0)
    y1 = min(int(np.floor((py + reach - lo[1]) / h)), dims[1] - 1)
    z0 = max(int(np.floor((pz - reach - lo[2]) / h)), 0)
    z1 = min(int(np.floor((pz + reach - lo[2]) / h)), dims[2] - 1)
    return x0, x1, y0, y1, z0, z1


@njit(cache=True, nogil=True, inline="always")
def _cell_gap2(px, py, pz, ix, iy, iz, lo, h):
    """Squared distance [m²] from the point (px, py, pz) to grid cell (ix, iy, iz) of size ``h``
    with corner ``lo`` (3,): 0 inside the cell. A ball of radius ρ in the cell can reach the point
    only when this is below ρ², so the scans skip whole cells by it."""
    bx = lo[0] + ix * h
    gx = max(bx - px, px - (bx + h), 0.0)
    by = lo[1] + iy * h
    gy = max(by - py, py - (by + h), 0.0)
    bz = lo[2] + iz * h
    gz = max(bz - pz, pz - (bz + h), 0.0)
    return gx * gx + gy * gy + gz * gz


@njit(cache=True, nogil=True)
def _occupied_cells(start, dims):
    """The non-empty cells of a :func:`_grid_build` grid, ascending (K, 4: ix, iy, iz, cell), and
    where each x-slab's run of them begins (``dims[0] + 1``,): the cells of slab ``ix`` are rows
    ``slab[ix]:slab[ix + 1]``. Per-object work (:class:`ObjectSphereIndex`)."""
    ncell = dims[0] * dims[1] * dims[2]
    count = 0
    for k in range(ncell):
        count += start[k + 1] > start[k]
    cells = np.empty((count, 4), np.int64)
    slab = np.zeros(dims[0] + 1, np.int64)
    q = 0
    for k in range(ncell):
        if start[k + 1] > start[k]:
            ix = k // (dims[1] * dims[2])
            cells[q, 0], cells[q, 1], cells[q, 2], cells[q, 3] = ix, (k // dims[2]) % dims[1], k % dims[2], k
            slab[ix + 1] += 1
            q += 1
    for ix in range(dims[0]):
        slab[ix + 1] += slab[ix]
    return cells, slab


@njit(cache=True, nogil=True)
def _pair_union(gc, gr, lo, dims, h, start, cs, rs, rmax, cells, slab, slack, margin, out_c, out_r, out_j, out_n, n):
    """Eq. 11 for every pair of gripper sphere ``(gc[j], gr[j])`` and object sphere of one grid
    (centres ``cs``, radii ``rs`` in grid order, see :func:`_grid_build`) with
    ``|c_A - c_B| < r_A + r_B + slack``: appends ``c_A - c_B``, ``(r_A + r_B) + margin``, ``j`` and
    ``|c_A - c_B|`` to the outputs from entry ``n`` on; returns the new count (it may exceed the buffers: then
    only the count is right, and the caller reruns with larger ones).

    Only the grid's occupied cells are visited (``cells``, ``slab``: :func:`_occupied_cells`): those
    of the x-slabs in reach, ascending, i.e. in the order of the ``ix, iy, iz`` loops over the
    cell range, with the same box test; an object's sphere grid is mostly empty cells."""
    cap = out_r.shape[0]
    for j in range(gc.shape[0]):
        px, py, pz, sj = gc[j, 0], gc[j, 1], gc[j, 2], gr[j]
        reach = sj + slack + rmax
        reach2 = reach * reach
        x0, x1, y0, y1, z0, z1 = _cell_range(px, py, pz, reach, lo, dims, h)
        if x0 > x1 or y0 > y1 or z0 > z1:
            continue
        for q in range(slab[x0], slab[x1 + 1]):
            iy, iz = cells[q, 1], cells[q, 2]
            if iy < y0 or iy > y1 or iz < z0 or iz > z1:
                continue
            if _cell_gap2(px, py, pz, cells[q, 0], iy, iz, lo, h) >= reach2:
                continue
            k = cells[q, 3]
            for b in range(start[k], start[k + 1]):
                dx, dy, dz = cs[b, 0] - px, cs[b, 1] - py, cs[b, 2] - pz
                lim = rs[b] + sj + slack
                d2 = dx * dx + dy * dy + dz * dz
                if d2 < lim * lim:
                    if n < cap:
                        out_c[n, 0], out_c[n, 1], out_c[n, 2] = dx, dy, dz
                        out_r[n] = (rs[b] + sj) + margin
                        out_j[n] = j
                        out_n[n] = np.sqrt(d2)
                    n += 1
    return n


# --- Eq. 12 ---------------------------------------------------------------------------------
def grid_signed_distance(points: np.ndarray, union: SphereSet, chunk: int) -> np.ndarray:
    """Paper Eq. (12): ``d_ij = |p_k - c_ij| - r_ij``, minimised over the union's balls.

    ``d < 0``: grid point inside a ball; ``d = 0``: on a ball surface; ``d > 0``: not occupied.
    Brute force (exact); the escape search uses the sign-equivalent power-distance query of
    :func:`cell.collision.spheres.power_inside` for speed and this function to report ``d``.

    Parameters
    ----------
    points : ndarray, shape (K, 3)
        Grid points p_k [m].
    union : SphereSet
        Balls (c_ij, r_ij) of :func:`minkowski_difference`.
    chunk : int
        Grid points per block (``escape.chunk``): bounds the (chunk, |union|) distance matrix.

    Returns
    -------
    ndarray, shape (K,)
        min over ij of d_ij [m].
    """
    p = np.asarray(points, float)
    out = np.empty(len(p))
    if len(p) <= 8:
        # a few points (the escape's reported value): one compiled pass, no (K, N, 3) temporaries
        return _eq12_min(np.ascontiguousarray(p), np.ascontiguousarray(union.centers), np.ascontiguousarray(union.radii))
    for s in range(0, len(p), chunk):
        q = p[s:s + chunk]
        d = np.linalg.norm(q[:, None, :] - union.centers[None], axis=2) - union.radii[None]
        out[s:s + chunk] = d.min(axis=1)
    return out


@njit(cache=True, nogil=True)
def _eq12_min(pts, centers, radii):
    """:func:`grid_signed_distance` for a few points (K, 3), compiled: min over balls of
    ``|p - c| - r`` [m]."""
    out = np.full(pts.shape[0], np.inf)
    for m in range(pts.shape[0]):
        for i in range(centers.shape[0]):
            dx, dy, dz = pts[m, 0] - centers[i, 0], pts[m, 1] - centers[i, 1], pts[m, 2] - centers[i, 2]
            d = np.sqrt(dx * dx + dy * dy + dz * dz) - radii[i]
            if d < out[m]:
                out[m] = d
    return out


@dataclass(frozen=True)
class Floor:
    """A support plane ``normal · x = offset`` in the object frame; the gripper must stay on the
    ``+normal`` side by ``clearance``. ``normal`` (3,) unit, ``offset`` and ``clearance`` in m."""

    normal: np.ndarray
    offset: float
    clearance: float = 0.0

    def required_lift(self, grip: SphereSet) -> float:
        """Smallest ``normal · t`` that puts every gripper sphere above the plane [m]."""
        h = grip.centers @ self.normal - grip.radii
        return float(self.offset + self.clearance - h.min())


class EscapeGrid:
    """Integer lattice points sorted by distance from the origin, built once and reused.

    Parameters
    ----------
    cfg : EscapeConfig
    """

    def __init__(self, cfg: EscapeConfig):
        self.cfg = cfg
        n = int(np.ceil(cfg.grid_radius / cfg.grid_step))
        ax = np.arange(-n, n + 1, dtype=np.int16)
        g = np.stack(np.meshgrid(ax, ax, ax, indexing="ij"), axis=-1).reshape(-1, 3)
        nn = np.einsum("ij,ij->i", g.astype(np.int32), g.astype(np.int32))
        keep = nn <= n * n
        g, nn = g[keep], nn[keep]
        order = np.argsort(nn, kind="stable")
        self.lattice = g[order].astype(float)
        self.norms = np.sqrt(nn[order].astype(float))
        self.n = n


@dataclass
class EscapeResult:
    """Shortest escape of the gripper from the object (and floor).

    Attributes
    ----------
    vector : ndarray, shape (3,)
        Translation to apply to the gripper, object frame [m]; zeros when already free.
    colliding : bool
        The gripper overlapped the object or the floor before the escape.
    grid_step : float
        Step of the grid that found ``vector`` [m]: the answer is exact up to this.
    n_pairs : int
        Minkowski balls kept after pruning (of ``|A|·|B|``).
    n_points : int
        Grid points evaluated (Eq. 12).
    time_s : float
        Wall time of the call [s]; ``cpu_time_s`` its process CPU time.
    signed_distance : float
        Eq. 12 value at the chosen grid point [m] (>= 0: not occupied).
    """

    vector: np.ndarray
    colliding: bool
    grid_step: float
    n_pairs: int
    n_points: int
    time_s: float
    signed_distance: float = float("inf")
    full_pairs: int = 0
    detail: dict = field(default_factory=dict)
    cpu_time_s: float = 0.0  # process CPU time of the call [s] (steadier than time_s on a shared machine)

    @property
    def length(self) -> float:
        return float(np.linalg.norm(self.vector))


def penetration_lower_bound(union: SphereSet) -> float:
    """Any free ``t`` has ``|t| >= max over balls containing 0 of (r - |c|)`` [m]: all grid
    points nearer than this are inside and are skipped."""
    d = union.radii - np.linalg.norm(union.centers, axis=1)
    return float(max(d.max(), 0.0))


def exact_clearance(obj: ObjectSphereIndex, grip: SphereSet, margin: float = 0.0) -> float:
    """Eq. 12 at ``t = 0`` on the pairs of Eq. 10-11: the smallest
    ``|c_Ai - c_Bj| - (r_Ai + r_Bj + margin)`` over pairs that overlap, or +inf when none does [m].

    One compiled scan (:func:`_min_pair_gap_grid`) over the object's spheres in a uniform grid:
    for each gripper sphere only the cells within ``r_Bj + max r_A + margin`` are read. The same pairs
    and the same arithmetic as the union of :func:`minkowski_difference` at ``search_radius=0``
    (the escape stage's jaw bisection calls this some ten times per job: the union's trees
    cost 3-4 ms a call, docs/collision.md "Speed")."""
    if len(grip) == 0:
        return float("inf")
    if len(obj.xs) == 0:
        return float("inf")
    lo, dims, h, start, cs, rs = obj.all_grid
    d = _min_pair_gap_grid(lo, dims, h, start, cs, rs, obj.rmax,
                           np.ascontiguousarray(grip.centers, dtype=np.float64),
                           np.ascontiguousarray(grip.radii, dtype=np.float64), float(margin))
    return d if d < 0 else float("inf")


@njit(cache=True, nogil=True)
def _min_pair_gap_grid(lo, dims, h, start, cs, rs, rmax, gc, gr, margin):
    """min over pairs with ``|c_i - g_j| < (r_i + s_j) + margin`` of ``|c_i - g_j| - ((r_i + s_j) +
    margin)`` (+inf if none), gripper spheres ``gc`` (M, 3) / ``gr`` (M,) [m], on the object's
    spheres counting-sorted into a uniform grid
    (:func:`_grid_build`: origin ``lo``, ``dims`` cells of side ``h``, cell k's spheres
    ``start[k]:start[k + 1]`` of ``cs`` / ``rs``): for each gripper sphere only the cells that
    can hold a centre within its reach in x, y and z are visited (the box padded by
    ``_REACH_EPS``, far above rounding, so no such centre is missed), and each sphere met is
    put to the tests of the x-slab scan it replaced, in its order (the x window, then y and z,
    the squared and the exact test; the slab scan is the reference in
    tests/test_collision_escape.py). The same pairs, the same arithmetic, so the same minimum to
    the bit; fewer spheres read (an x-slab spans the whole part in y and z)."""
    best = np.inf
    pad = _REACH_EPS
    for j in range(gc.shape[0]):
        gx, gy, gz, sj = gc[j, 0], gc[j, 1], gc[j, 2], gr[j]
        reach = sj + rmax + margin
        xlo = gx - reach
        hi = gx + reach
        ix0 = max(int(np.floor((xlo - pad - lo[0]) / h)), 0)
        ix1 = min(int(np.floor((hi + pad - lo[0]) / h)), dims[0] - 1)
        iy0 = max(int(np.floor((gy - reach - pad - lo[1]) / h)), 0)
        iy1 = min(int(np.floor((gy + reach + pad - lo[1]) / h)), dims[1] - 1)
        iz0 = max(int(np.floor((gz - reach - pad - lo[2]) / h)), 0)
        iz1 = min(int(np.floor((gz + reach + pad - lo[2]) / h)), dims[2] - 1)
        if iz0 > iz1:
            continue
        for ix in range(ix0, ix1 + 1):
            for iy in range(iy0, iy1 + 1):
                row = (ix * dims[1] + iy) * dims[2]
                for i in range(start[row + iz0], start[row + iz1 + 1]):
                    cx = cs[i, 0]
                    if cx < xlo or cx > hi:
                        continue
                    dy, dz = cs[i, 1] - gy, cs[i, 2] - gz
                    if abs(dy) <= reach and abs(dz) <= reach:
                        dx = cx - gx
                        d2 = dx * dx + dy * dy + dz * dz
                        lim = (rs[i] + sj) + margin
                        if d2 <= 1.000001 * lim * lim:
                            dist = np.sqrt(d2)
                            if dist < lim and dist - lim < best:
                                best = dist - lim
    return best


class _UnionIndex:
    """Exact membership in a union of balls and the depth ``max_i (r_i - |t - c_i|)`` of a point in
    it, on compiled uniform grids of the ball centres (:func:`_grid_build`, :func:`_grid_depth`).

    The balls are split into radius classes a factor 2 wide (``[r_min 2^k, r_min 2^(k+1))``); each
    class gets a grid whose cell is ``cell`` (``escape.union_cell``, 0.5) times the class's largest
    radius, so a point's query visits
    only the cells within that radius (a ball holds the point only if its centre is nearer than
    its radius). The grids are counting sorts, O(balls) to build: the KD-trees they replace (a
    nearest-centre tree for a depth certificate plus one tree per radius class for the exact
    test) cost more to build than all the queries of an escape (docs/collision.md, "Speed")."""

    def __init__(self, union: SphereSet, cell: float):
        self.union = union
        r = np.ascontiguousarray(union.radii, dtype=np.float64)
        centers = np.ascontiguousarray(union.centers, dtype=np.float64)
        r_min, r_max = float(r.min()), float(r.max())
        self.grids = []
        if r_max < 2 * r_min:  # one class (gripper-sized balls, the common case)
            classes = [(centers, r)]
        else:
            cls = np.floor(np.log2(r / r_min)).astype(np.int64)
            classes = [(centers[cls == k], r[cls == k]) for k in np.flatnonzero(np.bincount(cls))]
        for c, rr in classes:
            rmax = float(rr.max())
            lo, dims, h, start, cs, rs = _grid_build(c, rr, cell * rmax, 8 * len(rr) + 4096)
            self.grids.append((lo, dims, h, start, cs, rs, rmax, _near_first(int(np.ceil(rmax / h)) + 1)))

    def packed(self) -> tuple:
        """The radius classes' grids as flat arrays for :func:`_lattice_kernel`: per class its
        origin ``lo`` (G, 3), ``dims`` (G, 3), cell ``h`` (G,), ``rmax`` (G,); the classes' cell
        starts (each its own ``ncell + 1`` entries), balls and scan orders concatenated, with
        offsets (``cell_off``, ``ball_off``, ``order_off``, (G + 1,))."""
        g = self.grids
        cell_off = np.cumsum([0] + [len(x[3]) for x in g])
        ball_off = np.cumsum([0] + [len(x[5]) for x in g])
        order_off = np.cumsum([0] + [len(x[7]) for x in g])
        return (np.array([x[0] for x in g]), np.array([x[1] for x in g], dtype=np.int64), np.array([x[2] for x in g]),
                np.concatenate([x[3] for x in g]), cell_off,
                np.concatenate([x[4] for x in g]), np.concatenate([x[5] for x in g]), ball_off,
                np.array([x[6] for x in g]), np.concatenate([x[7] for x in g]), order_off)

    def query(self, pts: np.ndarray, stop: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """(inside (K,) bool, exact: ``|t - c|² < r²`` for some ball; depth (K,) [m]: the largest
        ``r - |t - c|`` over the balls holding the point, -inf when none does). A point's scan
        stops once its depth reaches ``stop`` [m] (the depth is then only known to be >= stop)."""
        pts = np.ascontiguousarray(pts, dtype=np.float64)
        inside = np.zeros(len(pts), np.bool_)
        depth = np.full(len(pts), -np.inf)
        for lo, dims, h, start, c, r, rmax, order in self.grids:
            _grid_depth(pts, inside, depth, float(stop), lo, dims, h, start, c, r, rmax, order)
        return inside, depth


_NEAR_FIRST: dict[int, np.ndarray] = {}


def _near_first(m: int) -> np.ndarray:
    """Cell offsets (K, 3) of the cube ``[-m, m]³`` ordered by the least distance a point of the
    centre cell can have to the offset cell (in cells; ties in ``meshgrid`` order): a scan in this
    order meets the balls centred next to the point first, where a point inside the union usually
    finds the ball that holds it (kept per ``m``)."""
    if m not in _NEAR_FIRST:
        ax = np.arange(-m, m + 1)
        o = np.stack(np.meshgrid(ax, ax, ax, indexing="ij"), axis=-1).reshape(-1, 3)
        gap = np.maximum(np.abs(o) - 1, 0)
        _NEAR_FIRST[m] = np.ascontiguousarray(o[np.argsort((gap * gap).sum(axis=1), kind="stable")], dtype=np.int64)
    return _NEAR_FIRST[m]


@njit(cache=True, nogil=True)
def _grid_build(c, r, h, max_cells):
    """Counting sort of the centres ``c`` (N, 3) [m] into a uniform grid of cell ``h`` [m] (made
    coarser until it has at most ``max_cells`` cells), radii ``r`` (N,) [m]. Returns (lo (3,) [m],
    cells per axis (3,), the cell used [m], start (cells + 1,), centres (N, 3) and radii (N,) in
    grid order): the balls of cell k are entries ``start[k]:start[k + 1]``."""
    n = c.shape[0]
    lo = np.empty(3)
    hi = np.empty(3)
    for a in range(3):
        lo[a] = c[0, a]
        hi[a] = c[0, a]
    for i in range(n):
        for a in range(3):
            lo[a] = min(lo[a], c[i, a])
            hi[a] = max(hi[a], c[i, a])
    dims = np.zeros(3, np.int64)
    while True:
        for a in range(3):
            dims[a] = int((hi[a] - lo[a]) / h) + 1
        if dims[0] * dims[1] * dims[2] <= max_cells:
            break
        h *= 1.25
    ncell = dims[0] * dims[1] * dims[2]
    key = np.empty(n, np.int64)
    for i in range(n):
        ix = min(int((c[i, 0] - lo[0]) / h), dims[0] - 1)
        iy = min(int((c[i, 1] - lo[1]) / h), dims[1] - 1)
        iz = min(int((c[i, 2] - lo[2]) / h), dims[2] - 1)
        key[i] = (ix * dims[1] + iy) * dims[2] + iz
    start = np.zeros(ncell + 1, np.int64)
    for i in range(n):
        start[key[i] + 1] += 1
    for k in range(ncell):
        start[k + 1] += start[k]
    pos = start[:-1].copy()
    cs = np.empty((n, 3))
    rs = np.empty(n)
    for i in range(n):
        q = pos[key[i]]
        cs[q, 0], cs[q, 1], cs[q, 2] = c[i, 0], c[i, 1], c[i, 2]
        rs[q] = r[i]
        pos[key[i]] += 1
    return lo, dims, h, start, cs, rs


@njit(cache=True, nogil=True)
def _grid_depth(pts, inside, depth, stop, lo, dims, h, start, c, r, rmax, order):
    """For each point of ``pts`` (K, 3) [m] whose ``depth`` is below ``stop``: scan the balls (centres
    ``c``, radii ``r``, in grid order) whose cell lies within ``rmax`` of it; set ``inside`` where
    ``|t - c|² < r²`` and raise ``depth`` to ``r - |t - c|``. In place.

    The cells are visited in the order of ``order`` (offsets (K, 3) from the point's cell,
    :func:`_near_first`, covering every cell within ``rmax``), nearest first: a point inside the
    union usually meets a ball that holds it (or certifies it, ``depth >= stop``) in the first
    cells, and stops there. Which cells and balls are tested is the set of the plain
    ``x0..x1 × y0..y1 × z0..z1`` scan, so ``inside`` and whether ``depth >= stop`` do not depend
    on the order."""
    rmax2 = rmax * rmax
    for m in range(pts.shape[0]):
        if depth[m] >= stop:
            continue
        px, py, pz = pts[m, 0], pts[m, 1], pts[m, 2]
        best = depth[m]
        ins = inside[m]
        x0, x1, y0, y1, z0, z1 = _cell_range(px, py, pz, rmax, lo, dims, h)
        cx = int(np.floor((px - lo[0]) / h))
        cy = int(np.floor((py - lo[1]) / h))
        cz = int(np.floor((pz - lo[2]) / h))
        for o in range(order.shape[0]):
            ix, iy, iz = cx + order[o, 0], cy + order[o, 1], cz + order[o, 2]
            if ix < x0 or ix > x1 or iy < y0 or iy > y1 or iz < z0 or iz > z1:
                continue
            if _cell_gap2(px, py, pz, ix, iy, iz, lo, h) >= rmax2:
                continue
            k = (ix * dims[1] + iy) * dims[2] + iz
            done = False
            for b in range(start[k], start[k + 1]):
                dx, dy, dz = c[b, 0] - px, c[b, 1] - py, c[b, 2] - pz
                d2 = dx * dx + dy * dy + dz * dz
                rb = r[b]
                if d2 < rb * rb:
                    ins = True
                    dd = rb - np.sqrt(d2)
                    if dd > best:
                        best = dd
                        if best >= stop:
                            done = True
                            break
            if done:
                break
        inside[m] = ins
        depth[m] = best


@njit(cache=True, nogil=True)
def _grid_certify(pts, inside, cert, stop, lo, dims, h, start, c, r, rmax, order):
    """What :func:`_lattice_kernel` asks of :func:`_grid_depth`, with less scanning: for each point
    of ``pts`` (K, 3) [m] not yet ``cert``: set ``inside`` where ``|t - c|² < r²`` for a ball of
    this class, and ``cert`` where ``r - |t - c| >= stop`` [m] for one (the point's cube is wholly
    inside it). In place; the same arithmetic as :func:`_grid_depth`, so the same two answers.

    Two cuts, each skipping only balls that cannot change an answer:
    * once the point is inside, the scan only looks for a certificate, and a ball of radius
      ``r <= rmax`` certifies only if its centre is within ``rmax - stop`` (cells and balls
      farther by more than ``_REACH_EPS`` are passed over: ``r - |t - c|`` is then below
      ``stop`` by far more than rounding);
    * the offsets of ``order`` (:func:`_near_first`) ascend by a lower bound of the cell's
      distance, ``Σ max(|o| - 1, 0)² h²``: once that exceeds the reach (padded by
      ``_REACH_EPS``) no later cell can hold a ball in reach, and the scan ends (before, it
      range-tested every offset of the cube)."""
    rmax2 = rmax * rmax
    pad = _REACH_EPS
    for m in range(pts.shape[0]):
        if cert[m]:
            continue
        px, py, pz = pts[m, 0], pts[m, 1], pts[m, 2]
        ins = inside[m]
        reach = rmax if not ins else rmax - stop
        if reach + pad < 0.0:
            continue  # inside already, and no ball of this class is large enough to certify
        reach2 = rmax2 if not ins else reach * reach
        x0, x1, y0, y1, z0, z1 = _cell_range(px, py, pz, rmax, lo, dims, h)
        cx = int(np.floor((px - lo[0]) / h))
        cy = int(np.floor((py - lo[1]) / h))
        cz = int(np.floor((pz - lo[2]) / h))
        done = False
        for o in range(order.shape[0]):
            ox, oy, oz = order[o, 0], order[o, 1], order[o, 2]
            gx, gy, gz = max(abs(ox) - 1, 0), max(abs(oy) - 1, 0), max(abs(oz) - 1, 0)
            lbd = np.sqrt(float(gx * gx + gy * gy + gz * gz)) * h
            if lbd > reach + pad:
                break
            ix, iy, iz = cx + ox, cy + oy, cz + oz
            if ix < x0 or ix > x1 or iy < y0 or iy > y1 or iz < z0 or iz > z1:
                continue
            g2 = _cell_gap2(px, py, pz, ix, iy, iz, lo, h)
            if g2 >= rmax2:
                continue
            if ins and np.sqrt(g2) > reach + pad:
                continue
            k = (ix * dims[1] + iy) * dims[2] + iz
            for b in range(start[k], start[k + 1]):
                dx, dy, dz = c[b, 0] - px, c[b, 1] - py, c[b, 2] - pz
                d2 = dx * dx + dy * dy + dz * dz
                rb = r[b]
                if d2 < rb * rb:
                    if not ins:
                        ins = True
                        reach = rmax - stop
                        reach2 = reach * reach
                        if reach + pad < 0.0:
                            done = True
                            break
                    if rb - np.sqrt(d2) >= stop:
                        cert[m] = True
                        done = True
                        break
            if done:
                break
        inside[m] = ins


def _lattice_search(union: SphereSet | None, lb: float, radius: float, step: float, floor: Floor | None,
                    lift: float, union_cell: float) -> tuple[np.ndarray | None, int]:
    """Nearest lattice point (step ``step``) with ``lb <= |t| <= radius`` outside every ball of
    ``union`` and above the floor; coarse-to-fine.

    A coarse lattice point ``c`` (spacing ``s``) stands for the cube of half-width ``s/2`` around
    it. The cube is dropped when it lies wholly inside one ball (``r_k - |c - c_k| >= s·√3/2``
    for some ball, found by :class:`_UnionIndex`'s scan), wholly inside the lower-bound sphere,
    wholly below the floor, or wholly farther than a free point already found; the others are
    split into the 27 finer lattice points around ``2c``. Every point's membership is exact (the
    sign of Eq. 12), and coarse points are fine points, so a free one bounds the answer from
    above; the nearest free point of the finest level (or a coarser one as near) is returned.
    All levels run in one compiled call (:func:`_lattice_kernel`).

    ``union_cell`` : the union grid's cell per largest radius (``escape.union_cell``).

    Returns
    -------
    t : ndarray, shape (3,) or None
        [m]; None when every lattice point in the shell is occupied or below the floor.
    n_points : int
        Lattice points evaluated.
    """
    levels = max(0, int(np.floor(np.log2(max(radius / step / 4.0, 1.0)))))
    n = int(np.ceil(radius / (step * 2**levels)))
    grids = _UnionIndex(union, union_cell).packed() if union is not None else _NO_GRIDS
    normal = _ZERO3 if floor is None else np.ascontiguousarray(floor.normal, dtype=np.float64)
    t, n_points, found = _lattice_kernel(*grids, union is not None, float(lb), float(radius), float(step), levels, n,
                                         normal, floor is not None, float(lift))
    return (t if found else None), int(n_points)


def _search_union(union: SphereSet, norms: np.ndarray, keep_from: float, below: float, union_cell: float):
    """The escape search's union, filtered and gridded in one compiled pass (:func:`_pack_union`):
    the balls of ``union`` (centre norms ``norms`` (K,) [m]) with ``|c| + r >= keep_from`` and
    ``|c| - r < below`` [m], and their radius classes' grids packed as
    :meth:`_UnionIndex.packed` packs them (the scan orders from :func:`_near_first`).

    The same balls as ``union.subset(...)`` of those filters, and grids that answer every
    membership and certificate query as :class:`_UnionIndex`'s do (any partition into classes
    whose grids reach their largest radius does: the answers are per ball, not per grid); it
    skips the subset's copies, the classes' boolean gathers and the concatenation of ``packed``.

    Returns (centres (M, 3), radii (M,), packed grids) or None when no ball is kept; the centres
    and radii are the grids' (the kept balls in grid order, not input order: Eq. 12's minimum over
    them, the reported signed distance, does not depend on the order)."""
    nk, lo, dims, h, start, cell_off, cs, rs, ball_off, rmax = _pack_union(
        union.centers, union.radii, norms, float(keep_from), float(below), float(union_cell))
    if nk == 0:
        return None
    orders = [_near_first(int(np.ceil(rmax[g] / h[g])) + 1) for g in range(len(h))]
    order_off = np.cumsum([0] + [len(o) for o in orders])
    return cs, rs, (lo, dims, h, start, cell_off, cs, rs, ball_off, rmax, np.concatenate(orders), order_off)


@njit(cache=True, nogil=True)
def _pack_union(c, r, nrm, keep_from, below, cell):
    """Compiled body of :func:`_search_union`: keep ball i when ``nrm[i] + r[i] >= keep_from`` and
    ``nrm[i] - r[i] < below`` (the arithmetic of the numpy filters), split the kept balls into
    radius classes as :class:`_UnionIndex` does (one class when ``r_max < 2 r_min``, else
    ``floor(log2(r / r_min))``), and counting-sort each class into its grid straight from the
    input (the cell and grid of :func:`_grid_build`: cell ``cell`` × the class's largest radius,
    coarsened by 1.25 until at most ``8 n + 4096`` cells; within a cell the input order).
    Returns the kept count and the classes' grids concatenated (lo (G, 3), dims (G, 3), h (G,),
    starts, cell offsets, centres, radii, ball offsets, rmax (G,))."""
    n = r.shape[0]
    keep = np.empty(n, np.bool_)
    nk = 0
    r_min, r_max = np.inf, -np.inf
    for i in range(n):
        k = nrm[i] + r[i] >= keep_from and nrm[i] - r[i] < below
        keep[i] = k
        if k:
            nk += 1
            r_min = min(r_min, r[i])
            r_max = max(r_max, r[i])
    if nk == 0:
        return (0, np.zeros((0, 3)), np.zeros((0, 3), np.int64), np.zeros(0), np.zeros(1, np.int64),
                np.zeros(1, np.int64), np.zeros((0, 3)), np.zeros(0), np.zeros(1, np.int64), np.zeros(0))
    one = r_max < 2 * r_min
    cls = np.zeros(n, np.int64)
    ncls = 1
    if not one:
        for i in range(n):
            if keep[i]:
                k = int(np.floor(np.log2(r[i] / r_min)))
                cls[i] = k
                ncls = max(ncls, k + 1)
    cnt = np.zeros(ncls, np.int64)
    blo = np.full((ncls, 3), np.inf)
    bhi = np.full((ncls, 3), -np.inf)
    brm = np.zeros(ncls)
    for i in range(n):
        if keep[i]:
            k = cls[i]
            cnt[k] += 1
            brm[k] = max(brm[k], r[i])
            for a in range(3):
                blo[k, a] = min(blo[k, a], c[i, a])
                bhi[k, a] = max(bhi[k, a], c[i, a])
    g_n = 0
    gid = np.full(ncls, -1, np.int64)
    for k in range(ncls):
        if cnt[k] > 0:
            gid[k] = g_n
            g_n += 1
    lo = np.empty((g_n, 3))
    dims = np.empty((g_n, 3), np.int64)
    h = np.empty(g_n)
    rmax = np.empty(g_n)
    ball_off = np.zeros(g_n + 1, np.int64)
    cell_off = np.zeros(g_n + 1, np.int64)
    for k in range(ncls):
        g = gid[k]
        if g < 0:
            continue
        hh = cell * brm[k]
        while True:
            for a in range(3):
                dims[g, a] = int((bhi[k, a] - blo[k, a]) / hh) + 1
            if dims[g, 0] * dims[g, 1] * dims[g, 2] <= 8 * cnt[k] + 4096:
                break
            hh *= 1.25
        h[g] = hh
        rmax[g] = brm[k]
        for a in range(3):
            lo[g, a] = blo[k, a]
        ball_off[g + 1] = ball_off[g] + cnt[k]
        cell_off[g + 1] = cell_off[g] + dims[g, 0] * dims[g, 1] * dims[g, 2] + 1
    start = np.zeros(cell_off[g_n], np.int64)
    key = np.empty(n, np.int64)
    for i in range(n):
        if keep[i]:
            g = gid[cls[i]]
            hh = h[g]
            ix = min(int((c[i, 0] - lo[g, 0]) / hh), dims[g, 0] - 1)
            iy = min(int((c[i, 1] - lo[g, 1]) / hh), dims[g, 1] - 1)
            iz = min(int((c[i, 2] - lo[g, 2]) / hh), dims[g, 2] - 1)
            kk = (ix * dims[g, 1] + iy) * dims[g, 2] + iz
            key[i] = kk
            start[cell_off[g] + kk + 1] += 1
    for g in range(g_n):
        for kk in range(cell_off[g], cell_off[g + 1] - 1):
            start[kk + 1] += start[kk]
    pos = np.empty(cell_off[g_n], np.int64)
    for kk in range(cell_off[g_n]):
        pos[kk] = start[kk]
    cs = np.empty((nk, 3))
    rs = np.empty(nk)
    for i in range(n):
        if keep[i]:
            g = gid[cls[i]]
            kk = cell_off[g] + key[i]
            q = ball_off[g] + pos[kk]
            cs[q, 0], cs[q, 1], cs[q, 2] = c[i, 0], c[i, 1], c[i, 2]
            rs[q] = r[i]
            pos[kk] += 1
    return nk, lo, dims, h, start, cell_off, cs, rs, ball_off, rmax


def _lattice_search_packed(grids: tuple | None, lb: float, radius: float, step: float, floor: Floor | None,
                           lift: float) -> tuple[np.ndarray | None, int]:
    """:func:`_lattice_search` on a union already gridded (:func:`_search_union`'s packed grids;
    None: nothing to avoid)."""
    levels = max(0, int(np.floor(np.log2(max(radius / step / 4.0, 1.0)))))
    n = int(np.ceil(radius / (step * 2**levels)))
    normal = _ZERO3 if floor is None else np.ascontiguousarray(floor.normal, dtype=np.float64)
    t, n_points, found = _lattice_kernel(*(grids if grids is not None else _NO_GRIDS), grids is not None, float(lb),
                                         float(radius), float(step), levels, n, normal, floor is not None, float(lift))
    return (t if found else None), int(n_points)


_ZERO3 = np.zeros(3)
# the packed grids of an empty union (no class; the types of _UnionIndex.packed)
_NO_GRIDS = (np.zeros((0, 3)), np.zeros((0, 3), np.int64), np.zeros(0), np.zeros(1, np.int64), np.zeros(1, np.int64),
             np.zeros((0, 3)), np.zeros(0), np.zeros(1, np.int64), np.zeros(0), np.zeros((0, 3), np.int64),
             np.zeros(1, np.int64))


@njit(cache=True, nogil=True)
def _lattice_kernel(lo, dims, h, start, cell_off, c, r, ball_off, rmax, order, order_off, has_union, lb, radius, step,
                    levels, n, normal, has_floor, lift):
    """The levels of :func:`_lattice_search`, compiled, with the numpy version's arithmetic: the
    lattice points of a level in lexicographic ``ijk`` order (``meshgrid``'s at the top, then the
    27 children of each surviving cube on a dense mask, as ``np.argwhere`` lists them), norms as
    ``einsum("ij,ij->i")`` summed them there (its order depends on the array's memory layout),
    the first of the nearest free points of a level, a finer one only when strictly nearer. The union's radius classes are packed
    (:meth:`_UnionIndex.packed`). Returns (t (3,), points evaluated, found)."""
    side = 2 * n + 1
    m = side * side * side
    ijk = np.empty((m, 3), np.int64)
    q = 0
    for i in range(-n, n + 1):
        for j in range(-n, n + 1):
            for k in range(-n, n + 1):
                ijk[q, 0], ijk[q, 1], ijk[q, 2] = i, j, k
                q += 1
    best = np.inf
    best_t = np.zeros(3)
    found = False
    n_points = 0
    sqrt3 = np.sqrt(3.0)
    for level in range(levels, -1, -1):
        s_l = step * 2.0**level
        hd = s_l * sqrt3 / 2 if level else 0.0
        # keep: points whose cube can hold a free point nearer than the best in the shell
        cnt = ijk.shape[0]
        kept = np.empty((cnt, 3), np.int64)
        ts = np.empty((cnt, 3))
        nt = np.empty(cnt)
        fl = np.empty(cnt)
        q = 0
        for p in range(cnt):
            x, y, z = ijk[p, 0] * s_l, ijk[p, 1] * s_l, ijk[p, 2] * s_l
            # einsum's order: (x² + z²) + y² over the top level's C-ordered points, (x² + y²) + z²
            # over the children (np.argwhere gives them F-ordered); the same bits decide the ties
            nn = np.sqrt((x * x + z * z) + y * y) if level == levels else np.sqrt((x * x + y * y) + z * z)
            if not (nn - hd < best and nn - hd <= radius + 1e-12 and nn + hd >= lb - 1e-12):
                continue
            f = 0.0
            if has_floor:
                f = (x * normal[0] + y * normal[1]) + z * normal[2]
                if not f + hd >= lift:
                    continue
            kept[q, 0], kept[q, 1], kept[q, 2] = ijk[p, 0], ijk[p, 1], ijk[p, 2]
            ts[q, 0], ts[q, 1], ts[q, 2] = x, y, z
            nt[q] = nn
            fl[q] = f
            q += 1
        if q == 0:
            break
        kept, ts, nt, fl = kept[:q], ts[:q], nt[:q], fl[:q]
        n_points += q
        inside = np.zeros(q, np.bool_)
        cert = np.zeros(q, np.bool_)
        if has_union:
            # exact membership at every level (a free coarse point bounds the answer); a point's
            # scan stops once its cube is certified wholly inside one ball (r - |t - c| >= hd)
            for g in range(h.shape[0]):
                _grid_certify(ts, inside, cert, hd, lo[g], dims[g], h[g], start[cell_off[g]:cell_off[g + 1]],
                              c[ball_off[g]:ball_off[g + 1]], r[ball_off[g]:ball_off[g + 1]], rmax[g],
                              order[order_off[g]:order_off[g + 1]])
        kbest = -1
        for p in range(q):
            if inside[p] or not (nt[p] <= radius + 1e-12 and nt[p] >= lb - 1e-12):
                continue
            if has_floor and not fl[p] >= lift:
                continue
            if kbest < 0 or nt[p] < nt[kbest]:
                kbest = p
        if kbest >= 0 and nt[kbest] < best:
            best = nt[kbest]
            best_t[0], best_t[1], best_t[2] = ts[kbest, 0], ts[kbest, 1], ts[kbest, 2]
            found = True
        if level == 0:
            break
        # children of the cubes not certified inside, on a dense mask
        ns = 0
        mn = np.empty(3, np.int64)
        mx = np.empty(3, np.int64)
        for p in range(q):
            if cert[p]:
                continue
            for a in range(3):
                v = 2 * kept[p, a]
                if ns == 0 or v < mn[a]:
                    mn[a] = v
                if ns == 0 or v > mx[a]:
                    mx[a] = v
            ns += 1
        if ns == 0:
            break
        for a in range(3):
            mn[a] -= 1
        sx, sy, sz = mx[0] - mn[0] + 2, mx[1] - mn[1] + 2, mx[2] - mn[2] + 2
        mask = np.zeros((sx, sy, sz), np.bool_)
        for p in range(q):
            if cert[p]:
                continue
            bx, by, bz = 2 * kept[p, 0] - mn[0], 2 * kept[p, 1] - mn[1], 2 * kept[p, 2] - mn[2]
            for ox in range(-1, 2):
                for oy in range(-1, 2):
                    for oz in range(-1, 2):
                        mask[bx + ox, by + oy, bz + oz] = True
        cnt = 0
        for ix in range(sx):
            for iy in range(sy):
                for iz in range(sz):
                    cnt += mask[ix, iy, iz]
        ijk = np.empty((cnt, 3), np.int64)
        q = 0
        for ix in range(sx):
            for iy in range(sy):
                for iz in range(sz):
                    if mask[ix, iy, iz]:
                        ijk[q, 0], ijk[q, 1], ijk[q, 2] = ix + mn[0], iy + mn[1], iz + mn[2]
                        q += 1
    return best_t, n_points, found


def escape_vector(obj: SphereSet | ObjectSphereIndex, grip: SphereSet, cfg: EscapeConfig,
                  grid: EscapeGrid | None = None, floor: Floor | None = None,
                  margin: float | None = None, field=None) -> EscapeResult:
    """Shortest translation of the gripper that clears the object (and the floor).

    1. Eq. 10-11 on the pairs that overlap at ``t = 0``: collision test and the lower bound
       ``lb = max(r_ij - |c_ij|)`` (no free ``t`` is nearer).
    2. Search radius ``R = max(1.5·lb, lb + 8·grid_step)``; the pruned union (pairs whose ball can
       reach ``|t| <= R``, minus balls wholly inside the lower-bound sphere).
    3. Eq. 12 on a coarse-to-fine lattice over the shell ``lb <= |t| <= R`` only
       (:func:`_lattice_search`); the nearest free lattice point is the escape, exact up to
       ``grid_step``.
    4. Nothing free: ``lb = R``, ``R`` doubled (past ``grid_radius`` the step doubles with it),
       up to ``max_radius`` → :class:`EscapeNotFound`.

    Parameters
    ----------
    obj : SphereSet or ObjectSphereIndex
        Object spheres (object frame).
    grip : SphereSet
        Gripper spheres in the object frame.
    cfg : EscapeConfig
    grid, field :
        Unused; accepted for call compatibility with earlier versions.
    floor : Floor, optional
    margin : float, optional
        Overrides ``cfg.margin``.

    Raises
    ------
    EmptySphereSet
        Either sphere set is empty.
    EscapeNotFound
        Nothing free within ``cfg.max_radius``.
    """
    t0, c0 = time.perf_counter(), time.process_time()
    if grip is None or len(grip) == 0:
        raise EmptySphereSet("gripper sphere set is empty")
    osph = obj.spheres if isinstance(obj, ObjectSphereIndex) else obj
    if osph is None or len(osph) == 0:
        raise EmptySphereSet("object sphere set is empty")
    if not isinstance(obj, ObjectSphereIndex):
        obj = ObjectSphereIndex(obj, cfg.object_cell)
    m = cfg.margin if margin is None else margin
    lift = floor.required_lift(grip) if floor is not None else -np.inf
    full = len(osph) * len(grip)
    step = cfg.grid_step
    # The collision test and the lower bound need only the pairs that overlap at t = 0: a scan of
    # that reach alone (the search's own scan follows once its radius is known).
    r_guess = 16 * step
    big, nb = _pruned_union(obj, grip, _REACH_EPS, m)
    # the balls holding t = 0 (the overlapping pairs) and Eq. 12's lower bound over them
    # (penetration_lower_bound, from the norms the scan returned)
    n0, lb_obj = 0, 0.0
    if big is not None:
        hit = nb < big.radii
        n0 = int(np.count_nonzero(hit))
        if n0:
            lb_obj = float(max((big.radii[hit] - nb[hit]).max(), 0.0))
    if n0 == 0 and lift <= 0:
        return EscapeResult(np.zeros(3), False, cfg.grid_step, n0, 0, time.perf_counter() - t0, full_pairs=full,
                            cpu_time_s=time.process_time() - c0)
    lb = max(lb_obj, max(lift, 0.0))
    radius = max(1.5 * lb, lb + 8 * step)
    n_points = 0
    while True:
        if lb > cfg.max_radius:
            raise EscapeNotFound(f"no collision-free translation within {cfg.max_radius:.3f} m", lower_bound=lb)
        if radius <= r_guess:
            # the pairs a scan reaching r_guess kept under this filter, in the same order: the
            # filter decides, the scan's reach only has to cover it
            union, nc = _pruned_union(obj, grip, radius + _REACH_EPS, m)
            below = radius
        else:
            union, nc = _pruned_union(obj, grip, radius, m)
            below = np.inf
        # Balls wholly inside the lower-bound sphere cannot touch the searched shell: kept are
        # |c| + r >= lb - step (and |c| - r < R after the r_guess scan), filtered and gridded in
        # one compiled pass (_search_union)
        packed = None if union is None else _search_union(union, nc, lb - step, below, cfg.union_cell)
        t, npts = _lattice_search_packed(None if packed is None else packed[2], lb, radius, step, floor, lift)
        n_points += npts
        if t is not None:
            sd = (float(grid_signed_distance(t[None], SphereSet.trusted(packed[0], packed[1]), cfg.chunk)[0])
                  if packed is not None else float("inf"))
            return EscapeResult(t, True, step, 0 if packed is None else len(packed[1]), n_points,
                                time.perf_counter() - t0, signed_distance=sd, full_pairs=full,
                                cpu_time_s=time.process_time() - c0,
                                detail={"overlapping_pairs": n0, "lower_bound_m": lb, "search_radius_m": radius})
        if radius * 2 > cfg.max_radius + 1e-12:
            raise EscapeNotFound(f"no collision-free translation within {cfg.max_radius:.3f} m",
                                 searched_radius=radius)
        # Every lattice point nearer than R is occupied, and the next (same or coarser) lattice
        # is a subset of this one.
        lb = max(lb, radius)
        if radius * 2 > cfg.grid_radius:
            step *= 2
        radius *= 2


# [m] added to a pair scan's reach so that its squared test covers every pair a later filter on
# the rounded distances keeps (rounding is ~1e-18 m here).
_REACH_EPS = 1e-9


# Compile (or load from numba's on-disk cache) at import / service start, never inside a job.
_eq12_min(np.zeros((1, 3)), np.zeros((1, 3)), np.ones(1))
minkowski_difference(ObjectSphereIndex(SphereSet(np.zeros((1, 3)), np.ones(1)), 1.0),
                     SphereSet(np.zeros((1, 3)), np.ones(1)), 0.0)
_UnionIndex(SphereSet(np.zeros((2, 3)), np.array([1.0, 3.0])), 0.5).query(np.zeros((1, 3)), stop=0.5)
_lattice_search(SphereSet(np.zeros((2, 3)), np.array([0.002, 0.006])), 0.006, 0.012, 0.001,
                Floor(np.array([0.0, 0.0, 1.0]), -0.1), -0.05, 0.5)
_lattice_search(None, 0.0, 0.004, 0.001, None, -np.inf, 0.5)
_warm = _search_union(SphereSet(np.zeros((2, 3)), np.array([0.002, 0.006])), np.zeros(2), 0.0, np.inf, 0.5)
_lattice_search_packed(_warm[2], 0.006, 0.012, 0.001, None, -np.inf)
_search_union(SphereSet(np.zeros((1, 3)), np.array([0.002])), np.zeros(1), 1.0, np.inf, 0.5)  # nothing kept
del _warm
exact_clearance(ObjectSphereIndex(SphereSet(np.zeros((1, 3)), np.ones(1)), 1.0), SphereSet(np.zeros((1, 3)), np.ones(1)))
