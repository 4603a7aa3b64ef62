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
from scipy.spatial import cKDTree

from .config import EscapeConfig
from .errors import EmptySphereSet, EscapeNotFound, InvalidPose
from .spheres import SphereSet, lift_balls


def check_pose(a2b, name: str = "pose") -> np.ndarray:
    """A finite rigid 4x4 transform as float array, else :class:`InvalidPose`."""
    m = np.asarray(a2b, dtype=float)
    if m.shape != (4, 4) or not np.all(np.isfinite(m)):
        raise InvalidPose(f"{name} must be a finite 4x4 matrix")
    r = m[:3, :3]
    if np.abs(r @ r.T - np.eye(3)).max() > 1e-6 or abs(np.linalg.det(r) - 1.0) > 1e-6:
        raise InvalidPose(f"{name} has a non-orthonormal rotation")
    if np.abs(m[3] - [0, 0, 0, 1]).max() > 1e-9:
        raise InvalidPose(f"{name} bottom row must be [0, 0, 0, 1]")
    return m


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
    pruning of :func:`minkowski_difference` costs one ball query per gripper sphere and class."""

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


def minkowski_difference(obj: SphereSet | ObjectSphereIndex, grip: SphereSet, search_radius: float,
                         margin: float = 0.0) -> SphereSet:
    """Paper Eq. (10): ``P ⊖ G = ∪ {A_i ⊖ B_j}``, restricted to the pairs that can matter.

    A pair's ball can contain a translation ``t`` with ``|t| <= search_radius`` only if
    ``|c_Ai - c_Bj| < r_Ai + r_Bj + margin + search_radius``; all other pairs are pruned by KD-tree
    ball queries, so the |A|·|B| union is never built. Inside the search ball the pruned union is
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
    SphereSet
        Centres ``c_ij`` (K, 3), radii ``r_ij + margin`` (K,); ``labels`` = gripper sphere index j.

    Raises
    ------
    EmptySphereSet
        Either set is empty; or no pair is within reach (returned as a set with zero spheres is
        impossible, so the caller gets ``None`` instead — see :func:`escape_vector`).
    """
    index = obj if isinstance(obj, ObjectSphereIndex) else ObjectSphereIndex(obj)
    oc, orad = index.spheres.centers, index.spheres.radii
    gi_all, oi_all = [], []
    for idx, tree, rmax in index.groups:
        reach = grip.radii + rmax + margin + search_radius
        lists = tree.query_ball_point(grip.centers, reach)
        lens = np.fromiter((len(x) for x in lists), int, len(lists))
        if lens.sum() == 0:
            continue
        gi = np.repeat(np.arange(len(grip)), lens)
        oi = idx[np.concatenate([np.asarray(x, int) for x in lists if len(x)])]
        gi_all.append(gi)
        oi_all.append(oi)
    if not gi_all:
        return None
    gi = np.concatenate(gi_all)
    oi = np.concatenate(oi_all)
    c, r = minkowski_sphere_pair(oc[oi], orad[oi], grip.centers[gi], grip.radii[gi])
    r = r + margin
    keep = np.linalg.norm(c, axis=1) < r + search_radius
    if not keep.any():
        return None
    return SphereSet(c[keep], r[keep], gi[keep])


# --- Eq. 12 ---------------------------------------------------------------------------------
def grid_signed_distance(points: np.ndarray, union: SphereSet, chunk: int = 2048) -> np.ndarray:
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

    @property
    def length(self) -> float:
        return float(np.linalg.norm(self.vector))


def penetration_lower_bound(union: SphereSet) -> float:
    """Any free ``t`` has ``|t| >= max over balls containing 0 of (r - |c|)`` [m]: all grid
    points nearer than this are inside and are skipped."""
    d = union.radii - np.linalg.norm(union.centers, axis=1)
    return float(max(d.max(), 0.0))


class ObjectField:
    """Eq. 12 factorised for speed: ``min_ij(|t - (c_Ai - c_Bj)| - r_ij) = min_j(φ(c_Bj + t) - r_Bj)``
    with ``φ(x) = min_i(|x - c_Ai| - r_Ai)`` the signed distance of the object's sphere union.
    ``φ`` is sampled once per object on a grid (a lower bound from the k nearest spheres of each
    radius class) and read by trilinear interpolation; every escape candidate is then verified
    exactly on the pruned pairs of Eq. 10-11, so the field only steers the search.

    Parameters
    ----------
    index : ObjectSphereIndex
    step : float
        Field grid step [m].
    pad : float
        Margin around the object [m]; beyond it ``φ`` is taken as the distance to the padded box
        plus ``pad``, a valid lower bound.
    max_cells : int
        The step is enlarged until the grid fits.
    """

    def __init__(self, index: ObjectSphereIndex, step: float, pad: float, max_cells: int = 3_000_000):
        sp = index.spheres
        lo = (sp.centers - sp.radii[:, None]).min(axis=0) - pad
        hi = (sp.centers + sp.radii[:, None]).max(axis=0) + pad
        while np.prod(np.ceil((hi - lo) / step) + 1) > max_cells:
            step *= 1.25
        shape = (np.ceil((hi - lo) / step) + 1).astype(int)
        axes = [lo[k] + step * np.arange(shape[k]) for k in range(3)]
        pts = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
        phi = np.full(len(pts), np.inf)
        for idx, tree, rmax in index.groups:
            kk = min(4, len(idx))
            d, j = tree.query(pts, k=kk)
            if kk == 1:
                d, j = d[:, None], j[:, None]
            r = sp.radii[idx][j]
            # Min over the k nearest of each class: an upper bound of φ (a min over a subset),
            # which is what the search needs to drop only cells that are surely occupied.
            phi = np.minimum(phi, (d - r).min(axis=1))
        self.index = index
        self.origin = lo
        self.step = step
        self.shape = shape
        self.pad = pad
        self.phi = phi.reshape(shape).astype(np.float32)

    def nearest(self, x: np.ndarray) -> np.ndarray:
        """φ (K,) at the grid node nearest each point x (K, 3) [m]; off by at most step·√3/2."""
        i = np.rint((x - self.origin) / self.step).astype(np.int64)
        inside = np.all((i >= 0) & (i < self.shape), axis=1)
        out = np.full(len(x), self.pad)
        ii = i[inside]
        out[inside] = self.phi[ii[:, 0], ii[:, 1], ii[:, 2]]
        return out

    def __call__(self, x: np.ndarray) -> np.ndarray:
        """Lower bound of φ (K,) at points x (K, 3) [m] (trilinear inside the grid)."""
        g = (x - self.origin) / self.step
        i0 = np.floor(g).astype(np.int64)
        inside = np.all((i0 >= 0) & (i0 < self.shape - 1), axis=1)
        out = np.empty(len(x))
        if inside.any():
            gi, ii = g[inside], i0[inside]
            f = gi - ii
            acc = np.zeros(len(gi))
            for dx in (0, 1):
                wx = f[:, 0] if dx else 1 - f[:, 0]
                for dy in (0, 1):
                    wy = f[:, 1] if dy else 1 - f[:, 1]
                    for dz in (0, 1):
                        wz = f[:, 2] if dz else 1 - f[:, 2]
                        acc += wx * wy * wz * self.phi[ii[:, 0] + dx, ii[:, 1] + dy, ii[:, 2] + dz]
            out[inside] = acc
        if (~inside).any():
            lo, hi = self.origin, self.origin + self.step * (self.shape - 1)
            q = x[~inside]
            out[~inside] = np.linalg.norm(np.maximum(np.maximum(lo - q, q - hi), 0), axis=1) + self.pad
        return out


def exact_clearance(obj: ObjectSphereIndex, grip: SphereSet, margin: float = 0.0) -> float:
    """Eq. 12 at ``t = 0`` on the pruned pairs of Eq. 10-11: the smallest
    ``|c_Bj - c_Ai| - r_Ai - r_Bj - margin`` over pairs that overlap, or +inf when none does [m]."""
    union = minkowski_difference(obj, grip, search_radius=0.0, margin=margin)
    if union is None:
        return float("inf")
    d = float((np.linalg.norm(union.centers, axis=1) - union.radii).min())
    return d if d < 0 else float("inf")


def escape_vector(obj: SphereSet | ObjectSphereIndex, grip: SphereSet, cfg: EscapeConfig,
                  grid: EscapeGrid | None = None, floor: Floor | None = None,
                  margin: float | None = None, field: ObjectField | None = None) -> EscapeResult:
    """Shortest translation of the gripper that clears the object (and the floor).

    Coarse-to-fine search on the Eq. 12 grid (final step ``grid_step``, coarse step
    ``grid_step · 2^levels``): a coarse cell is dropped when it is wholly occupied (Eq. 12 value at
    its centre below minus its half-diagonal, the value being 1-Lipschitz), lies wholly nearer
    than the penetration lower bound, wholly below the floor, or farther than a verified free
    point. Surviving fine grid points are visited by distance from the origin; the first one
    that is free under the exact pairwise test (Eq. 10-12 on pruned pairs) is the escape. If
    nothing is free within ``grid_radius`` the search repeats with step and radius doubled, up
    to ``max_radius``.

    Parameters
    ----------
    obj : SphereSet or ObjectSphereIndex
        Object spheres (object frame).
    grip : SphereSet
        Gripper spheres in the object frame.
    cfg : EscapeConfig
    grid : EscapeGrid, optional
        Unused by the coarse-to-fine search; accepted for call compatibility.
    floor : Floor, optional
    margin : float, optional
        Overrides ``cfg.margin``.
    field : ObjectField, optional
        Re-use the object's field between calls (built on first use otherwise).

    Raises
    ------
    EmptySphereSet
        Either sphere set is empty.
    EscapeNotFound
        Nothing free within ``cfg.max_radius``.
    """
    t0 = time.perf_counter()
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
    union0 = minkowski_difference(obj, grip, search_radius=0.0, margin=m)
    colliding_obj = union0 is not None and bool(np.any(np.linalg.norm(union0.centers, axis=1) < union0.radii))
    n0 = 0 if union0 is None else len(union0)
    if not colliding_obj and lift <= 0:
        return EscapeResult(np.zeros(3), False, cfg.grid_step, n0, 0, time.perf_counter() - t0, full_pairs=full)
    if field is None:
        field = ObjectField(obj, cfg.grid_step, pad=float(grip.radii.max()) + m + cfg.grid_step)
    lb = max(penetration_lower_bound(union0) if union0 is not None else 0.0, max(lift, 0.0))
    slack = 0.5 * field.step * np.sqrt(3)   # error bound of the nearest-node field lookup
    rad = grip.radii + m
    step = cfg.grid_step
    # Search radius: a few mm past the lower bound first, doubled while nothing is found; past
    # grid_radius the step doubles with it, so the point count stays bounded.
    radius = max(2.0 * lb, lb + 8 * step)
    n_points = n_verified = 0

    def d_approx(ts: np.ndarray, sel: np.ndarray) -> np.ndarray:
        out = np.full(len(ts), np.inf)
        bj, rj = grip.centers[sel], rad[sel]
        cs = max(1, 200000 // max(len(sel), 1))
        for s in range(0, len(ts), cs):
            x = (ts[s:s + cs, None, :] + bj[None]).reshape(-1, 3)
            v = field.nearest(x).reshape(-1, len(sel)) - rj[None]
            out[s:s + cs] = v.min(axis=1)
        return out

    def floor_ok(ts: np.ndarray, hd: float) -> np.ndarray:
        if floor is None:
            return np.ones(len(ts), bool)
        return ts @ floor.normal + hd >= lift

    while True:
        if lb > cfg.max_radius:
            raise EscapeNotFound(f"no collision-free translation within {cfg.max_radius:.3f} m", lower_bound=lb)
        # Spheres that can touch the object for some |t| <= radius.
        sel = np.flatnonzero(field.nearest(grip.centers) < rad + radius + slack)
        if len(sel) == 0:
            sel = np.arange(len(grip))
        levels = max(0, int(np.floor(np.log2(max(radius / step / 6.0, 1.0)))))
        s_c = step * 2**levels
        n = int(np.ceil(radius / s_c))
        ax = np.arange(-n, n + 1)
        ijk = np.stack(np.meshgrid(ax, ax, ax, indexing="ij"), axis=-1).reshape(-1, 3)
        best = np.inf
        best_t = None
        gsel = SphereSet(grip.centers[sel], grip.radii[sel])
        union = minkowski_difference(obj, gsel, search_radius=radius, margin=m)
        if union is not None:
            far = np.linalg.norm(union.centers, axis=1) + union.radii >= lb - step
            union = SphereSet(union.centers[far], union.radii[far])

        def first_free(ts: np.ndarray, order: np.ndarray, limit: int | None):
            """Exact Eq. 12 on the pruned union, in the given order; index of the first free."""
            if union is None:
                return order[0] if len(order) else None
            todo = order if limit is None else order[:limit]
            for s0 in range(0, len(todo), 64):
                blk = todo[s0:s0 + 64]
                free = grid_signed_distance(ts[blk], union) > 0
                if free.any():
                    return blk[int(np.argmax(free))]
            return None

        for level in range(levels, -1, -1):
            s_l = step * 2**level
            ts = ijk * s_l
            nt = np.linalg.norm(ts, axis=1)
            hd = 0.0 if level == 0 else s_l * np.sqrt(3) / 2
            keep = (nt - hd <= min(best, radius)) & (nt + hd >= lb - 1e-12) & floor_ok(ts, hd)
            ijk, ts, nt = ijk[keep], ts[keep], nt[keep]
            if len(ts) == 0:
                break
            d = d_approx(ts, sel)   # upper bound of Eq. 12 (within slack)
            n_points += len(ts)
            maybe = np.flatnonzero((d + slack > 0) & floor_ok(ts, 0.0) & (nt < best))
            order = maybe[np.argsort(nt[maybe], kind="stable")]
            # Coarse lattice points are fine lattice points too: a verified free one bounds the
            # answer from above; on the finest level every nearer candidate is checked.
            k = first_free(ts, order, None if level == 0 else 64)
            if k is not None:
                best, best_t = nt[k], ts[k].copy()
            if level == 0:
                break
            occupied = d + slack <= -hd
            ijk = ijk[~occupied]
            # Children: the 27 finer lattice points around each surviving cell centre.
            off = np.stack(np.meshgrid([-1, 0, 1], [-1, 0, 1], [-1, 0, 1], indexing="ij"), axis=-1).reshape(-1, 3)
            ijk = np.unique((ijk[:, None, :] * 2 + off[None]).reshape(-1, 3), axis=0)
        if best_t is not None:
            sd = float(grid_signed_distance(best_t[None], union)[0]) if union is not None else float("inf")
            return EscapeResult(best_t, True, step, 0 if union is None else len(union), n_points,
                                time.perf_counter() - t0, signed_distance=sd, full_pairs=full,
                                detail={"field_step": field.step, "overlapping_pairs": n0})
        if radius * 2 > cfg.max_radius + 1e-12:
            raise EscapeNotFound(f"no collision-free translation within {cfg.max_radius:.3f} m",
                                 searched_radius=radius)
        lb = max(lb, radius)
        if radius * 2 > cfg.grid_radius:
            step *= 2
        radius *= 2
