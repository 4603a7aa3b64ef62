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
    """KD-trees over an object's spheres, one per radius class, built once per object so the pair
    pruning of :func:`minkowski_difference` is one tree-against-tree query per class."""

    def __init__(self, spheres: SphereSet, classes: int = 5):
        self.spheres = spheres
        r = spheres.radii
        edges = np.quantile(r, np.linspace(0, 1, classes + 1))
        cls = np.clip(np.searchsorted(edges, r, side="right") - 1, 0, classes - 1)
        self.groups = []
        for k in range(classes):
            idx = np.flatnonzero(cls == k)
            if len(idx):
                self.groups.append((idx, cKDTree(spheres.centers[idx]), float(r[idx].max())))
        self.lo = (spheres.centers - r[:, None]).min(axis=0)
        self.hi = (spheres.centers + r[:, None]).max(axis=0)
        # the spheres ordered by x, for the compiled clearance scan (exact_clearance)
        order = np.argsort(spheres.centers[:, 0], kind="stable")
        self.xs_centers = np.ascontiguousarray(spheres.centers[order], dtype=np.float64)
        self.xs_radii = np.ascontiguousarray(r[order], dtype=np.float64)
        self.xs = np.ascontiguousarray(self.xs_centers[:, 0])
        self.rmax = float(r.max())


def _close_pairs(index: ObjectSphereIndex, grip: SphereSet, slack: float) -> tuple[np.ndarray, np.ndarray]:
    """(object index i, gripper index j) of every pair with ``|c_Ai - c_Bj| < r_Ai + r_Bj + slack``.

    One sparse tree-against-tree query per object radius class (no Python lists), then the exact
    per-pair test."""
    oc, orad = index.spheres.centers, index.spheres.radii
    # Gripper spheres farther than reach from the object's bounding box have no pair.
    gap = np.linalg.norm(np.maximum(np.maximum(index.lo - grip.centers, grip.centers - index.hi), 0.0), axis=1)
    near = np.flatnonzero(gap < grip.radii + slack)
    if len(near) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    gc, gr = grip.centers[near], grip.radii[near]
    gtree = cKDTree(gc)
    rg = float(gr.max())
    oi_all, gi_all = [], []
    for idx, tree, rmax in index.groups:
        sdm = tree.sparse_distance_matrix(gtree, rmax + rg + slack, output_type="ndarray")
        if len(sdm) == 0:
            continue
        oi = idx[sdm["i"]]
        gi = near[sdm["j"]]
        ok = sdm["v"] < orad[oi] + grip.radii[gi] + slack
        oi_all.append(oi[ok])
        gi_all.append(gi[ok])
    if not oi_all:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    return np.concatenate(oi_all), np.concatenate(gi_all)


def minkowski_difference(obj: SphereSet | ObjectSphereIndex, grip: SphereSet, search_radius: float,
                         margin: float = 0.0) -> SphereSet | None:
    """Paper Eq. (10): ``P ⊖ G = ∪ {A_i ⊖ B_j}``, restricted to the pairs that can matter.

    A pair's ball can contain a translation ``t`` with ``|t| <= search_radius`` only if
    ``|c_Ai - c_Bj| < r_Ai + r_Bj + margin + search_radius``; all other pairs are pruned by KD-tree
    queries, so the |A|·|B| union is never built. Inside the search ball the pruned union is
    exactly the full one.

    Parameters
    ----------
    obj : SphereSet or ObjectSphereIndex
        Object spheres P (object frame).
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
    index = obj if isinstance(obj, ObjectSphereIndex) else ObjectSphereIndex(obj)
    oi, gi = _close_pairs(index, grip, margin + search_radius)
    if len(oi) == 0:
        return None
    c, r = minkowski_sphere_pair(index.spheres.centers[oi], index.spheres.radii[oi], grip.centers[gi], grip.radii[gi])
    return SphereSet(c, r + margin, gi)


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
    for s in range(0, len(p), chunk):
        q = p[s:s + chunk]
        d = np.linalg.norm(q[:, None, :] - union.centers[None], axis=2) - union.radii[None]
        out[s:s + chunk] = d.min(axis=1)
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

    One compiled scan (:func:`_min_pair_gap`) over the object's spheres ordered by x: for each
    gripper sphere only those within ``r_Bj + max r_A + margin`` in x are tested. The same pairs
    and the same arithmetic as the union of :func:`minkowski_difference` at ``search_radius=0``
    (the escape stage's jaw bisection calls this some ten times per job: the union's trees
    cost 3-4 ms a call, docs/collision.md "Speed")."""
    if len(grip) == 0:
        return float("inf")
    d = _min_pair_gap(obj.xs, obj.xs_centers, obj.xs_radii, obj.rmax,
                      np.ascontiguousarray(grip.centers, dtype=np.float64),
                      np.ascontiguousarray(grip.radii, dtype=np.float64), float(margin))
    return d if d < 0 else float("inf")


@njit(cache=True, nogil=True)
def _min_pair_gap(xs, centers, radii, rmax, gc, gr, margin):
    """min over pairs with ``|c_i - g_j| < (r_i + s_j) + margin`` of ``|c_i - g_j| - ((r_i + s_j) +
    margin)`` (+inf if none): object spheres ``centers`` (N, 3) / ``radii`` (N,) sorted by x
    (``xs`` their x, ``rmax`` the largest radius), gripper spheres ``gc`` (M, 3) / ``gr`` (M,) [m]."""
    best = np.inf
    n = xs.shape[0]
    for j in range(gc.shape[0]):
        gx, gy, gz, sj = gc[j, 0], gc[j, 1], gc[j, 2], gr[j]
        reach = sj + rmax + margin
        i = np.searchsorted(xs, gx - reach)
        hi = gx + reach
        while i < n and xs[i] <= hi:
            dy, dz = centers[i, 1] - gy, centers[i, 2] - gz
            if abs(dy) <= reach and abs(dz) <= reach:
                dx = centers[i, 0] - gx
                d2 = dx * dx + dy * dy + dz * dz
                lim = (radii[i] + sj) + margin
                # the square test only skips pairs surely apart; the kept ones get the exact one
                if d2 <= 1.000001 * lim * lim:
                    dist = np.sqrt(d2)
                    if dist < lim and dist - lim < best:
                        best = dist - lim
            i += 1
    return best


class _UnionIndex:
    """Exact membership in a union of balls, cheap for the common case of a point deep inside.

    A 3-D nearest-centre query gives a ball that contains the point for most occupied points
    (``r_nn - |t - c_nn| > 0``, also a lower bound of the depth used to drop whole cells); only
    the remaining points (about a hundred per escape) get the exact test, a compiled scan of the
    balls (:func:`_inside_any`, ``|t - c|² < r²``, the power-distance test of
    :func:`cell.collision.spheres.power_inside` written out). Building a 4-D power-distance tree
    for those few points cost more than the scan (docs/collision.md, "Speed")."""

    def __init__(self, union: SphereSet):
        self.union = union
        self.tree3 = cKDTree(union.centers, balanced_tree=False, compact_nodes=False)
        self._c = np.ascontiguousarray(union.centers, dtype=np.float64)
        self._r2 = np.ascontiguousarray(union.radii, dtype=np.float64) ** 2
        self._classes = None  # radius classes for the exact test, built on its first use

    def query(self, pts: np.ndarray, k: int = 1, exact: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """(inside (K,) bool; depth (K,) [m]: a lower bound of how deep the point lies in one
        ball, <= 0 when no ball was certified). ``exact=False`` skips the exact test: ``inside``
        is then only the certified part (a point reported outside may be inside)."""
        u = self.union
        kk = min(k, len(u))
        d, j = self.tree3.query(pts, k=kk)
        if kk == 1:
            d, j = d[:, None], j[:, None]
        depth = (u.radii[j] - d).max(axis=1)
        inside = depth > 0
        rest = np.flatnonzero(~inside)
        if exact and len(rest):
            inside[rest] = self._inside(np.ascontiguousarray(pts[rest], dtype=np.float64))
        return inside, depth

    def _radius_classes(self) -> list:
        """The balls split into radius classes ``[r_min 2^k, r_min 2^(k+1))``, each with its own
        KD-tree and largest radius: (ball indices, tree, r_max) per class."""
        if self._classes is None:
            r = self.union.radii
            cls = np.floor(np.log2(r / r.min())).astype(np.int64)
            self._classes = []
            for k in np.unique(cls):
                idx = np.flatnonzero(cls == k)
                self._classes.append((idx, cKDTree(self.union.centers[idx], balanced_tree=False,
                                                   compact_nodes=False), float(r[idx].max())))
        return self._classes

    def _inside(self, pts: np.ndarray) -> np.ndarray:
        """Exact membership of ``pts`` (K, 3): a ball holds a point only if its centre lies within
        the ball's radius of it, so only the (point, ball) pairs closer than the largest radius
        of the ball's radius class (one sparse tree-against-tree query per class, classes a
        factor 2 in radius wide) get :func:`_inside_any`'s test. One query at the union's largest
        radius instead listed, on a YCB box with 50 mm interior spheres, ~10^3 times more pairs
        than balls that can hold the point (1.5 s per call against 6 ms; docs/physics.md)."""
        out = np.zeros(len(pts), bool)
        for idx, tree, rmax in self._radius_classes():
            rest = np.flatnonzero(~out)
            if len(rest) == 0:
                break
            sub = np.ascontiguousarray(pts[rest])
            pairs = cKDTree(sub).sparse_distance_matrix(tree, rmax, output_type="ndarray")
            if len(pairs):
                out[rest] |= _inside_pairs(self._c, self._r2, sub, pairs["i"].astype(np.int64),
                                           idx[pairs["j"]].astype(np.int64))
        return out


@njit(cache=True, nogil=True)
def _inside_pairs(centers, r2, pts, qi, bj):
    """:func:`_inside_any` over candidate pairs: point ``qi[k]`` against ball ``bj[k]`` only
    (every ball that can hold a point appears among its pairs)."""
    out = np.zeros(pts.shape[0], np.bool_)
    for k in range(qi.shape[0]):
        m = qi[k]
        if out[m]:
            continue
        i = bj[k]
        dx, dy, dz = centers[i, 0] - pts[m, 0], centers[i, 1] - pts[m, 1], centers[i, 2] - pts[m, 2]
        if dx * dx + dy * dy + dz * dz < r2[i]:
            out[m] = True
    return out


@njit(cache=True, nogil=True)
def _inside_any(centers, r2, pts):
    """For each point (K, 3) [m]: whether it lies strictly inside one of the balls (centres
    (N, 3), squared radii (N,)): ``|p - c|² < r²`` for some ball. Exact, no cut-off."""
    out = np.zeros(pts.shape[0], np.bool_)
    for m in range(pts.shape[0]):
        x, y, z = pts[m, 0], pts[m, 1], pts[m, 2]
        for i in range(centers.shape[0]):
            dx, dy, dz = centers[i, 0] - x, centers[i, 1] - y, centers[i, 2] - z
            if dx * dx + dy * dy + dz * dz < r2[i]:
                out[m] = True
                break
    return out


_OFF27 = np.stack(np.meshgrid([-1, 0, 1], [-1, 0, 1], [-1, 0, 1], indexing="ij"), axis=-1).reshape(-1, 3)


def _lattice_search(union: SphereSet | None, lb: float, radius: float, step: float, floor: Floor | None,
                    lift: float, k_depth: int = 2) -> tuple[np.ndarray | None, int]:
    """Nearest lattice point (step ``step``) with ``lb <= |t| <= radius`` outside every ball of
    ``union`` and above the floor; coarse-to-fine.

    A coarse lattice point ``c`` (spacing ``s``) stands for the cube of half-width ``s/2`` around
    it. The cube is dropped when it lies wholly inside one ball (``r_k - |c - c_k| >= s·√3/2``,
    tested on the ``k_depth`` balls of smallest power distance), wholly inside the lower-bound
    sphere, wholly below the floor, or wholly farther than a free point already found; the others
    are split into the 27 finer lattice points around ``2c``. Coarse points are fine points, so a
    free one bounds the answer from above. At the finest level every surviving point is tested
    exactly (the sign of Eq. 12, :class:`_UnionIndex`) and the nearest free one is returned.

    Returns
    -------
    t : ndarray, shape (3,) or None
        [m]; None when every lattice point in the shell is occupied or below the floor.
    n_points : int
        Lattice points evaluated.
    """
    levels = max(0, int(np.floor(np.log2(max(radius / step / 4.0, 1.0)))))
    n = int(np.ceil(radius / (step * 2**levels)))
    ax = np.arange(-n, n + 1)
    ijk = np.stack(np.meshgrid(ax, ax, ax, indexing="ij"), axis=-1).reshape(-1, 3)
    if union is not None:
        uidx = _UnionIndex(union)
    normal = None if floor is None else np.asarray(floor.normal, float)
    best, best_t, n_points = np.inf, None, 0
    for level in range(levels, -1, -1):
        s_l = step * 2**level
        hd = s_l * np.sqrt(3) / 2 if level else 0.0
        ts = ijk * s_l
        nt = np.sqrt(np.einsum("ij,ij->i", ts, ts))
        keep = (nt - hd < best) & (nt - hd <= radius + 1e-12) & (nt + hd >= lb - 1e-12)
        if normal is not None:
            keep &= ts @ normal + hd >= lift
        ijk, ts, nt = ijk[keep], ts[keep], nt[keep]
        if len(ts) == 0:
            break
        n_points += len(ts)
        if union is None:
            inside = np.zeros(len(ts), bool)
            depth = np.full(len(ts), -np.inf)
        else:
            # Coarse levels: certified depth for pruning, and the exact test only on the nearest
            # uncertified points (a free one bounds the answer); the finest level is all exact.
            inside, depth = uidx.query(ts, k=k_depth if level else 1, exact=level == 0)
            if level:
                un = np.flatnonzero(~inside)
                near = un[np.argsort(nt[un], kind="stable")[:64]]
                inside[:] = True
                if len(near):
                    inside[near] = uidx.query(ts[near], k=1)[0]
        free = ~inside & (nt <= radius + 1e-12) & (nt >= lb - 1e-12)
        if normal is not None:
            free &= ts @ normal >= lift
        if free.any():
            f = np.flatnonzero(free)
            k = f[np.argmin(nt[f])]
            if nt[k] < best:
                best, best_t = float(nt[k]), ts[k].copy()
        if level == 0:
            break
        surv = ijk[~(depth >= hd)]
        if len(surv) == 0:
            break
        # Children on a dense mask (cheaper than np.unique over 27 copies).
        ch = surv * 2
        lo = ch.min(axis=0) - 1
        shape = ch.max(axis=0) - lo + 2
        mask = np.zeros(tuple(shape), bool)
        base = ch - lo
        for o in _OFF27:
            q = base + o
            mask[q[:, 0], q[:, 1], q[:, 2]] = True
        ijk = np.argwhere(mask) + lo
    return best_t, n_points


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
        obj = ObjectSphereIndex(obj)
    m = cfg.margin if margin is None else margin
    lift = floor.required_lift(grip) if floor is not None else -np.inf
    full = len(osph) * len(grip)
    step = cfg.grid_step
    # One pair query serves the collision test, the lower bound and (usually) the first search
    # radius: pairs within reach of |t| <= r_guess.
    r_guess = 16 * step
    big = minkowski_difference(obj, grip, search_radius=r_guess, margin=m)
    if big is not None:
        nb = np.linalg.norm(big.centers, axis=1)
        hit = nb < big.radii
        union0 = SphereSet(big.centers[hit], big.radii[hit], big.labels[hit]) if hit.any() else None
    else:
        union0 = None
    colliding_obj = union0 is not None
    n0 = 0 if union0 is None else len(union0)
    if not colliding_obj and lift <= 0:
        return EscapeResult(np.zeros(3), False, cfg.grid_step, n0, 0, time.perf_counter() - t0, full_pairs=full,
                            cpu_time_s=time.process_time() - c0)
    lb = max(penetration_lower_bound(union0) if union0 is not None else 0.0, max(lift, 0.0))
    radius = max(1.5 * lb, lb + 8 * step)
    n_points = 0
    while True:
        if lb > cfg.max_radius:
            raise EscapeNotFound(f"no collision-free translation within {cfg.max_radius:.3f} m", lower_bound=lb)
        if radius <= r_guess:
            union = None
            if big is not None:
                sel = nb - big.radii < radius
                union = SphereSet(big.centers[sel], big.radii[sel], big.labels[sel]) if sel.any() else None
        else:
            union = minkowski_difference(obj, grip, search_radius=radius, margin=m)
        if union is not None:
            nc = np.linalg.norm(union.centers, axis=1)
            # Balls wholly inside the lower-bound sphere cannot touch the searched shell.
            keep = nc + union.radii >= lb - step
            union = SphereSet(union.centers[keep], union.radii[keep], union.labels[keep]) if keep.any() else None
        t, npts = _lattice_search(union, lb, radius, step, floor, lift)
        n_points += npts
        if t is not None:
            sd = float(grid_signed_distance(t[None], union, cfg.chunk)[0]) if union is not None else float("inf")
            return EscapeResult(t, True, step, 0 if union is None else len(union), n_points,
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


# Compile (or load from numba's on-disk cache) at import / service start, never inside a job.
_inside_any(np.zeros((1, 3)), np.ones(1), np.zeros((1, 3)))
_inside_pairs(np.zeros((1, 3)), np.ones(1), np.zeros((1, 3)), np.zeros(1, np.int64), np.zeros(1, np.int64))
_min_pair_gap(np.zeros(1), np.zeros((1, 3)), np.ones(1), 1.0, np.zeros((1, 3)), np.ones(1), 0.0)
