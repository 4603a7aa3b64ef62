"""Sphere decomposition of object meshes and of the gripper (paper §3.2.2, Fig. 6a and Fig. 7).

Method (details and measured numbers in ``docs/collision.md``):

1. A voxel grid of step ``h`` covers the mesh. Each cell centre gets its exact unsigned distance
   ``u`` to the triangles (open3d ``RaycastingScene``) and an inside/outside label:

   * watertight mesh: the sign of the signed distance (ray parity is exact for a closed mesh);
   * open mesh: cells farther than ``h·√3/2`` from the surface are flood-filled from the grid
     border; cells the fill cannot reach are *enclosed*. Cells that touch the surface next to an
     enclosed cell are decided by a vote of ``occupancy_rays`` rays. The solid of an open mesh is
     therefore "the region the surface closes at voxel resolution" plus a skin of half-thickness
     ``protrusion`` around the whole surface, so open sheets and rims still have a volume. That
     definition is reported as ``volume_kind`` = ``"filled"`` (something enclosed) or
     ``"shell"`` (skin only).

2. Every inside cell centre is a candidate sphere of radius ``depth + protrusion`` (``depth`` =
   distance to the surface), so no sphere reaches more than ``protrusion`` past the surface.
   Skin-only centres get ``protrusion - u``.

3. A greedy cover keeps the largest candidates first and drops every candidate whose centre is
   already well inside a kept sphere, giving few large interior spheres and small ones along the
   surface (a simple medial-axis approximation).

Coverage (share of the solid inside the union) is measured by Monte-Carlo samples of the solid;
protrusion (how far the union reaches past the surface) by samples on every sphere's boundary.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from .config import DecompositionConfig
from .errors import EmptySphereSet, InvalidPose, InvalidSphereSet, NoVolume

_CACHE_VERSION = 7  # bump when the decomposition algorithm changes, so old cache files are ignored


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


@dataclass(frozen=True)
class SphereSet:
    """A union of spheres in one frame.

    Attributes
    ----------
    centers : ndarray, shape (N, 3)
        Sphere centres [m].
    radii : ndarray, shape (N,)
        Radii [m], > 0.
    labels : ndarray or None, shape (N,)
        Optional small-integer part label per sphere (gripper: see :data:`GRIPPER_PARTS`).
    """

    centers: np.ndarray
    radii: np.ndarray
    labels: np.ndarray | None = None

    def __post_init__(self):
        c = np.asarray(self.centers, dtype=float)
        r = np.asarray(self.radii, dtype=float)
        if c.ndim != 2 or c.shape[1] != 3 or r.shape != (len(c),):
            raise InvalidSphereSet(f"sphere set needs centers (N, 3) and radii (N,), got {c.shape} and {r.shape}")
        if len(c) == 0:
            raise EmptySphereSet("sphere set has no spheres")
        if not (np.all(np.isfinite(c)) and np.all(np.isfinite(r))):
            raise InvalidSphereSet("sphere set has non-finite centres or radii")
        if np.any(r <= 0):
            raise InvalidSphereSet("sphere radii must be positive")
        object.__setattr__(self, "centers", c)
        object.__setattr__(self, "radii", r)

    def __len__(self) -> int:
        return len(self.radii)

    def transformed(self, a2b: np.ndarray) -> "SphereSet":
        """The same spheres expressed in frame b, given the 4x4 rigid transform ``a2b``."""
        m = check_pose(a2b, "a2b")
        # a valid set moved by a checked finite rigid transform is valid: no re-check
        return SphereSet.trusted(self.centers @ m[:3, :3].T + m[:3, 3], self.radii, self.labels)

    @classmethod
    def trusted(cls, centers: np.ndarray, radii: np.ndarray, labels: np.ndarray | None = None) -> "SphereSet":
        """A set from arrays already known valid (float (N, 3) / (N,), N > 0, finite, radii > 0),
        without re-checking them: for the escape search's per-call unions and their subsets,
        where the O(N) checks on 10^4-10^5 balls cost more than the work they guard."""
        out = object.__new__(cls)
        object.__setattr__(out, "centers", centers)
        object.__setattr__(out, "radii", radii)
        object.__setattr__(out, "labels", labels)
        return out

    def subset(self, sel: np.ndarray) -> "SphereSet | None":
        """The spheres selected by ``sel`` (bool mask (N,) or indices), None when none is."""
        c = self.centers[sel]
        if len(c) == 0:
            return None
        return SphereSet.trusted(c, self.radii[sel], None if self.labels is None else self.labels[sel])

    def translated(self, t: np.ndarray) -> "SphereSet":
        return SphereSet(self.centers + np.asarray(t, float), self.radii, self.labels)

    @staticmethod
    def concatenate(sets: list["SphereSet"]) -> "SphereSet":
        if not sets:
            raise EmptySphereSet("sphere set has no spheres")
        labels = None
        if all(s.labels is not None for s in sets):
            labels = np.concatenate([s.labels for s in sets])
        # valid sets joined are valid: no re-check
        return SphereSet.trusted(np.concatenate([s.centers for s in sets]), np.concatenate([s.radii for s in sets]),
                                 labels)

    def contains(self, points: np.ndarray) -> np.ndarray:
        """Boolean (K,): points (K, 3) inside the union (power-distance KD-tree, exact)."""
        return power_inside(self.centers, self.radii, np.asarray(points, float))


@dataclass(frozen=True)
class DecompositionReport:
    """What a decomposition achieved (lengths in m, volume in m³)."""

    name: str
    n_spheres: int
    volume_kind: str        # "watertight" | "filled" | "shell" | "analytic"
    volume_m3: float        # volume of the solid as defined for this kind
    coverage: float         # share of the solid inside the union of spheres
    protrusion_max_m: float  # largest distance of the union past the surface
    protrusion_p99_m: float
    voxel_m: float
    time_s: float
    cached: bool = False

    def to_dict(self) -> dict:
        return asdict(self)


# --- power-distance membership ---------------------------------------------------------------
def power_inside(centers: np.ndarray, radii: np.ndarray, points: np.ndarray, tree=None) -> np.ndarray:
    """Exact union-of-balls membership by one nearest-neighbour query in 4-D.

    ``|p - c|² - r² < 0`` ⇔ ``|p - c| - r < 0``, and with ``ĉ = (c, sqrt(R² - r²))``,
    ``p̂ = (p, 0)`` one has ``|p̂ - ĉ|² = |p - c|² - r² + R²``: the nearest lifted centre gives the
    smallest power distance, so a point is inside some ball iff that distance is below ``R``.

    Parameters
    ----------
    centers : ndarray, shape (N, 3)
    radii : ndarray, shape (N,)
    points : ndarray, shape (K, 3)
    tree : cKDTree, optional
        Pre-built tree of :func:`lift_balls` (saves the build when querying repeatedly).
    """
    if tree is None:
        tree, big = lift_balls(centers, radii)
    else:
        big = tree.big_r
    p4 = np.concatenate([points, np.zeros((len(points), 1))], axis=1)
    d, _ = tree.query(p4, k=1)
    return d**2 < big**2


class _LiftedTree(cKDTree):
    big_r: float


def lift_balls(centers: np.ndarray, radii: np.ndarray) -> tuple[cKDTree, float]:
    """KD-tree of balls lifted to 4-D for :func:`power_inside`; returns (tree, R)."""
    big = float(radii.max()) * 1.0001 + 1e-9
    lifted = np.concatenate([centers, np.sqrt(big**2 - radii**2)[:, None]], axis=1)
    tree = _LiftedTree(lifted)
    tree.big_r = big
    return tree, big


# --- greedy cover -----------------------------------------------------------------------------
def greedy_cover(centers: np.ndarray, radii: np.ndarray, shrink: float) -> np.ndarray:
    """Indices of kept candidates: largest first, skip a candidate whose centre lies deeper than
    ``shrink`` inside an already kept sphere.

    Parameters
    ----------
    centers : ndarray, shape (N, 3)
    radii : ndarray, shape (N,)
    shrink : float
        [m]; a candidate is covered when within ``r_kept - shrink`` of a kept centre.
    """
    order = np.argsort(-radii, kind="stable")
    tree = cKDTree(centers)
    covered = np.zeros(len(centers), bool)
    keep = []
    for i in order:
        if covered[i]:
            continue
        keep.append(i)
        covered[i] = True
        r = radii[i] - shrink
        if r > 0:
            covered[tree.query_ball_point(centers[i], r)] = True
    return np.asarray(keep, dtype=int)


# --- meshes -----------------------------------------------------------------------------------
def _scene(mesh):
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(mesh.vertices, np.float32)),
                        o3d.core.Tensor(np.asarray(mesh.faces, np.uint32)))
    return scene


def _o3d(points: np.ndarray):
    import open3d as o3d

    return o3d.core.Tensor(np.ascontiguousarray(points, np.float32))


class _Solid:
    """Inside test and surface distance of a mesh's solid (see module docstring)."""

    def __init__(self, mesh, h: float, skin: float, rays: int):
        self.scene = _scene(mesh)
        self.face_normals = np.asarray(mesh.face_normals, float)
        self.watertight = bool(mesh.is_watertight)
        self.h = h
        self.skin = skin
        self.rays = rays
        lo = mesh.bounds[0] - 2 * h
        hi = mesh.bounds[1] + 2 * h
        self.origin = lo
        self.shape = np.maximum(np.ceil((hi - lo) / h).astype(int), 1)
        gx, gy, gz = (lo[k] + h * (np.arange(self.shape[k]) + 0.5) for k in range(3))
        self.cells = np.stack(np.meshgrid(gx, gy, gz, indexing="ij"), axis=-1).reshape(-1, 3)
        # Cells farther than h·√3/2 from the surface cannot be on both sides of it within one
        # cell, so they are labelled per connected component of such cells: the components
        # reached from the grid border are outside; for a watertight mesh each other component is
        # inside iff the majority of its cells' ray-parity tests say so (open3d's signed distance
        # takes its sign from one ray, wrong where it grazes an edge: T-LESS obj_10 got a 21 mm
        # sphere outside the bounding box, 37.9 mm protrusion); for an open mesh every component
        # the border fill cannot reach is inside (*enclosed*), so the cavity of a lidless cup
        # stays free even where a vote is fooled by the opening. Cells touching the surface are
        # decided by the ray vote AND the side of the closest triangle.
        self.cell_u = self.distance(self.cells)
        shell = (self.cell_u < h * np.sqrt(3) / 2).reshape(self.shape)
        lab, n_lab = ndimage.label(~shell)
        border = np.unique(np.concatenate([lab[0].ravel(), lab[-1].ravel(), lab[:, 0].ravel(),
                                           lab[:, -1].ravel(), lab[:, :, 0].ravel(), lab[:, :, -1].ravel()]))
        if self.watertight:
            far = ~shell.ravel()
            lab_far = lab.ravel()[far]
            par = self.parity(self.cells[far]).astype(float)
            cnt = np.bincount(lab_far, minlength=n_lab + 1)
            frac = np.bincount(lab_far, weights=par, minlength=n_lab + 1) / np.maximum(cnt, 1)
            comp_in = frac > 0.5
            comp_in[border] = False
            comp_in[0] = False
            enclosed = comp_in[lab] & ~shell
        else:
            enclosed = (~shell) & ~np.isin(lab, border)
        self.enclosed = enclosed
        self.shell = shell.ravel()
        cell_in = enclosed.copy()
        if shell.any():
            cell_in[shell] = self.vote(self.cells[self.shell])
        self.cell_in = cell_in.ravel()
        self.kind = "watertight" if self.watertight else ("filled" if self.enclosed.any() else "shell")

    def distance(self, pts: np.ndarray) -> np.ndarray:
        return self.scene.compute_distance(_o3d(pts)).numpy().astype(float)

    def parity(self, pts: np.ndarray) -> np.ndarray:
        """Majority of ``rays`` ray-parity tests (exact for a closed mesh up to grazing rays)."""
        return self.scene.compute_occupancy(_o3d(pts), nsamples=self.rays).numpy() > 0.5

    def vote(self, pts: np.ndarray) -> np.ndarray:
        """Inside test for points near the surface of an open mesh: a ray-parity majority vote
        AND the side of the closest triangle (its normal); each alone is fooled by cracks,
        overlapping bodies or non-manifold edges, both together rarely. A watertight mesh uses
        the parity majority alone (exact for a closed surface; the closest-triangle side is
        ambiguous at edges)."""
        par = self.parity(pts)
        if self.watertight:
            return par
        ans = self.scene.compute_closest_points(_o3d(pts))
        q = ans["points"].numpy().astype(float)
        fid = ans["primitive_ids"].numpy().astype(np.int64)
        side = np.einsum("ij,ij->i", pts - q, self.face_normals[fid]) < 0
        return par & side

    def inside(self, pts: np.ndarray) -> np.ndarray:
        """Boolean (K,): points in the solid."""
        idx = np.floor((pts - self.origin) / self.h).astype(int)
        ok = np.all((idx >= 0) & (idx < self.shape), axis=1)
        out = np.zeros(len(pts), bool)
        flat = np.ravel_multi_index(idx[ok].T, self.shape)
        enc = self.enclosed.ravel()[flat]
        res = enc.copy()
        near = self.shell[flat]
        if near.any():
            sub = np.flatnonzero(ok)[near]
            res[near] = self.vote(pts[sub])
        out[ok] = res
        if self.kind == "shell":
            out |= self.distance(pts) <= self.skin / 2
        return out

    def outside_distance(self, pts: np.ndarray) -> np.ndarray:
        """Distance (K,) past the surface for points outside the solid, 0 inside [m]."""
        u = self.distance(pts)
        ins = self.inside(pts)
        return np.where(ins, 0.0, u)


def _mesh_key(mesh, cfg: DecompositionConfig, extra: str = "") -> str:
    h = hashlib.sha1()
    h.update(np.ascontiguousarray(mesh.vertices, np.float64).tobytes())
    h.update(np.ascontiguousarray(mesh.faces, np.int64).tobytes())
    params = {k: v for k, v in asdict(cfg).items() if k != "cache_dir"}
    h.update(json.dumps({"v": _CACHE_VERSION, "p": params, "x": extra}, sort_keys=True).encode())
    return h.hexdigest()


def _check_mesh_volume(mesh, name: str) -> None:
    import trimesh

    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise NoVolume(f"mesh '{name}' has no triangles")
    v = np.asarray(mesh.vertices, float)
    if not np.all(np.isfinite(v)):
        raise NoVolume(f"mesh '{name}' has non-finite vertices")
    if float(mesh.area) <= 1e-12:
        raise NoVolume(f"mesh '{name}' has zero surface area")
    sv = np.linalg.svd(v - v.mean(axis=0), compute_uv=False)
    if sv[-1] / max(sv[0], 1e-12) < 1e-6:
        raise NoVolume(f"mesh '{name}' is flat (all vertices on one plane): it encloses no volume")
    if mesh.is_watertight and abs(float(mesh.volume)) < 1e-12:
        raise NoVolume(f"mesh '{name}' is closed but encloses zero volume")


def decompose_mesh(mesh, cfg: DecompositionConfig, name: str = "mesh",
                   cache_dir: Path | None = None) -> tuple[SphereSet, DecompositionReport]:
    """Sphere decomposition of a (possibly non-convex, possibly open) triangle mesh.

    Parameters
    ----------
    mesh : trimesh.Trimesh
        Vertices in metres, object frame. A watertight mesh wound inside-out is flipped.
    cfg : DecompositionConfig
    cache_dir : Path, optional
        Results are stored as ``<cache_dir>/<sha1 of mesh bytes + params>.npz``.

    Returns
    -------
    spheres : SphereSet
        In the mesh frame.
    report : DecompositionReport

    Raises
    ------
    NoVolume
        No triangles, zero area, non-finite or coplanar vertices.
    """
    _check_mesh_volume(mesh, name)
    key = _mesh_key(mesh, cfg)
    if cache_dir is not None:
        f = Path(cache_dir) / f"{key}.npz"
        if f.is_file():
            try:
                z = np.load(f, allow_pickle=False)
                rep = json.loads(str(z["report"]))
                rep.update(cached=True, name=name)
                return SphereSet(z["centers"], z["radii"]), DecompositionReport(**rep)
            except Exception:  # a truncated or foreign file: recompute and overwrite it
                pass
    t0 = time.perf_counter()
    mesh = mesh.copy()
    if mesh.is_watertight and mesh.volume < 0:
        mesh.invert()
    h = cfg.voxel
    ext = mesh.extents + 4 * h
    while np.prod(np.ceil(ext / h)) > cfg.max_candidates:
        h *= 1.1
    p = cfg.protrusion
    solid = _Solid(mesh, h, p, cfg.occupancy_rays)
    u, cin = solid.cell_u, solid.cell_in
    centers = solid.cells[cin]
    radii = clamp_to_exterior(centers, u[cin] + p, u[cin], solid.cells[~cin], u[~cin], p, h)
    ok = radii > 0
    centers, radii = centers[ok], radii[ok]
    if solid.kind == "shell" or len(centers) == 0:
        # Nothing enclosed (an open sheet, or thinner than the grid): the solid is the skin of
        # half-thickness p/2 and the spheres sit on the surface with radius p.
        pts, _ = _surface_samples(mesh, p / 2, 400000, cfg.seed)
        centers, radii = pts, np.full(len(pts), p)
    # A cell whose centre lies inside a kept sphere is skipped (shrink 0): measured coverage
    # stays >= 98 % while the count is about half that of the strict h·√3/2 rule.
    shell = solid.kind == "shell" or not cin.any()
    # Surface spheres must overlap more (centres p/2 apart) to fill the p/2 skin.
    keep = greedy_cover(centers, radii, shrink=0.5 * p if shell else 0.0)
    spheres = SphereSet(centers[keep], radii[keep])
    cov, pmax, p99, vol = measure_decomposition(spheres, solid, mesh, cfg)
    if not shell and cov < cfg.min_coverage:
        # Walls thinner than the grid (the bowl): add surface-centred spheres where the surface
        # is uncovered. Only then, since they triple the count of a thick part for < 2 % coverage.
        spheres = _cover_thin_walls(spheres, mesh, p, cfg.seed)
        cov, pmax, p99, vol = measure_decomposition(spheres, solid, mesh, cfg)
    rep = DecompositionReport(name=name, n_spheres=len(spheres), volume_kind=solid.kind, volume_m3=vol,
                              coverage=cov, protrusion_max_m=pmax, protrusion_p99_m=p99, voxel_m=h,
                              time_s=time.perf_counter() - t0)
    if cache_dir is not None:
        d = Path(cache_dir)
        d.mkdir(parents=True, exist_ok=True)
        tmp = d / f"{key}.{os.getpid()}.tmp.npz"  # one per process: two may decompose a part at once
        np.savez(tmp, centers=spheres.centers, radii=spheres.radii, report=json.dumps(rep.to_dict()))
        tmp.replace(d / f"{key}.npz")
    return spheres, rep


def clamp_to_exterior(centers: np.ndarray, radii: np.ndarray, u: np.ndarray, ext: np.ndarray,
                      ext_u: np.ndarray, protrusion: float, h: float, k: int = 27) -> np.ndarray:
    """Radii clamped so a sphere that an inconsistent label put on the wrong side of the surface
    cannot reach more than ``protrusion`` into the exterior.

    For an exterior point ``e`` at distance ``u_e`` from the triangles every point within
    ``u_e - protrusion`` of it lies more than ``protrusion`` outside (1-Lipschitz distance), so a
    sphere must keep ``r <= |c - e| - u_e + protrusion``. When the surface really separates ``c``
    from ``e`` the segment crosses it and ``|c - e| >= u_c + u_e``, so a correctly labelled sphere
    (``r = u_c + protrusion``) is never cut; only a centre that a crack or a grazing ray labelled
    inside, while nothing separates it from the exterior, is shrunk (to ``protrusion - u_c`` at
    worst, which is safe on either side). Only centres within ``2 h`` of the surface are tested
    against their ``k`` nearest exterior cells: deeper centres are labelled by the fill/parity,
    which cannot be fooled by a crack narrower than the grid.

    Parameters
    ----------
    centers : ndarray, shape (N, 3)
    radii, u : ndarray, shape (N,)
        Radii and surface distances of the centres [m].
    ext : ndarray, shape (M, 3)
        Exterior cell centres [m]; ``ext_u`` (M,) their surface distances.
    """
    out = radii.copy()
    near = np.flatnonzero(u < 2 * h)
    if len(ext) == 0 or len(near) == 0:
        return out
    tree = cKDTree(ext)
    kk = min(k, len(ext))
    d, j = tree.query(centers[near], k=kk)
    d, j = d.reshape(len(near), kk), j.reshape(len(near), kk)
    bound = np.min(d - ext_u[j], axis=1) + protrusion
    out[near] = np.minimum(out[near], bound)
    return out


def _cover_thin_walls(spheres: SphereSet, mesh, p: float, seed: int) -> SphereSet:
    """Add spheres of radius ``p`` centred on the surface where the surface is not yet covered.

    A wall thinner than the voxel (YCB bowl: ~1 mm against a 1.65 mm grid) holds almost no cell
    centre, so the grid spheres miss it (81 % coverage). A sphere centred on the surface with
    radius ``p`` reaches at most ``p`` past it on either side (1-Lipschitz distance), so these
    spheres keep the protrusion bound; they are spaced ``p/2`` (greedy cover with shrink
    ``p/2``, as for a skin) and only placed where surface samples lie outside the union.
    """
    pts, _ = _surface_samples(mesh, p / 2, 400000, seed + 1)
    miss = ~power_inside(spheres.centers, spheres.radii, pts)
    if not miss.any():
        return spheres
    c = pts[miss]
    r = np.full(len(c), p)
    keep = greedy_cover(c, r, shrink=0.5 * p)
    return SphereSet(np.concatenate([spheres.centers, c[keep]]), np.concatenate([spheres.radii, r[keep]]))


def _surface_samples(mesh, spacing: float, cap: int, seed: int):
    n = int(np.clip(mesh.area / spacing**2, 100, cap))
    rng = np.random.default_rng(seed)
    w = mesh.area_faces / mesh.area_faces.sum()
    fi = rng.choice(len(mesh.faces), size=n, p=w)
    uv = rng.random((n, 2))
    flip = uv.sum(1) > 1
    uv[flip] = 1 - uv[flip]
    tri = mesh.triangles[fi]
    pts = tri[:, 0] + uv[:, :1] * (tri[:, 1] - tri[:, 0]) + uv[:, 1:] * (tri[:, 2] - tri[:, 0])
    return pts, fi


def fibonacci_sphere(n: int) -> np.ndarray:
    """``n`` nearly uniform unit vectors (n, 3)."""
    i = np.arange(n) + 0.5
    phi = np.arccos(1 - 2 * i / n)
    th = np.pi * (1 + 5**0.5) * i
    return np.stack([np.cos(th) * np.sin(phi), np.sin(th) * np.sin(phi), np.cos(phi)], axis=1)


def measure_decomposition(spheres: SphereSet, solid: _Solid, mesh, cfg: DecompositionConfig):
    """Coverage, protrusion (max, p99) and solid volume of a decomposition.

    Coverage: uniform samples of the solid (rejection from the bounding box), share inside the
    union. Protrusion: 32 boundary points per sphere that are not inside another sphere (so on
    the union's boundary), their distance past the surface.
    """
    rng = np.random.default_rng(cfg.seed)
    lo, hi = mesh.bounds[0] - cfg.protrusion, mesh.bounds[1] + cfg.protrusion
    box_vol = float(np.prod(hi - lo))
    inside_pts = []
    n_in = n_tot = 0
    while n_in < cfg.coverage_samples and n_tot < 200 * cfg.coverage_samples:
        q = lo + rng.random((max(cfg.coverage_samples, 20000), 3)) * (hi - lo)
        ins = solid.inside(q)
        inside_pts.append(q[ins])
        n_in += int(ins.sum())
        n_tot += len(q)
    pts = np.concatenate(inside_pts)[: cfg.coverage_samples]
    vol = box_vol * n_in / max(n_tot, 1)
    if len(pts) == 0:
        raise NoVolume("solid has no measurable volume")
    tree, _ = lift_balls(spheres.centers, spheres.radii)
    cov = float(power_inside(spheres.centers, spheres.radii, pts, tree).mean())
    dirs = fibonacci_sphere(32)
    budget = max(1, 600000 // (32 * len(spheres)))
    sel = np.arange(0, len(spheres), budget) if budget > 1 else np.arange(len(spheres))
    sel = np.unique(np.concatenate([sel, np.argsort(-spheres.radii)[:2000]]))
    bp = (spheres.centers[sel, None, :] + spheres.radii[sel, None, None] * dirs[None]).reshape(-1, 3)
    # Shrink towards the centre by 1e-6 m so the point's own sphere does not hide it, then drop
    # points inside any other sphere: they are not on the union's boundary.
    on_bnd = ~power_inside(spheres.centers, spheres.radii * (1 - 1e-6) - 1e-7, bp)
    od = solid.outside_distance(bp[on_bnd]) if on_bnd.any() else np.zeros(1)
    return cov, float(od.max()), float(np.percentile(od, 99)), vol


def decompose_object(obj, cfg: DecompositionConfig, cache_dir: Path | None = None):
    """Decomposition of an :class:`cell.model.object.ObjectModel` (its ``mesh``); see
    :func:`decompose_mesh`."""
    if getattr(obj, "mesh", None) is None:
        raise NoVolume(f"object '{obj.name}' has no mesh to decompose")
    return decompose_mesh(obj.mesh, cfg, name=obj.name, cache_dir=cache_dir)


# --- analytic shapes (gripper) -------------------------------------------------------------
def _grid_in(lo: np.ndarray, hi: np.ndarray, h: float) -> np.ndarray:
    """Cell centres of a grid of step <= h exactly tiling the box [lo, hi]."""
    axes = []
    for k in range(3):
        n = max(1, int(np.ceil((hi[k] - lo[k]) / h)))
        s = (hi[k] - lo[k]) / n
        axes.append(lo[k] + s * (np.arange(n) + 0.5))
    return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)


def decompose_box(size, protrusion: float, voxel: float, center=(0.0, 0.0, 0.0)) -> SphereSet:
    """Spheres covering an axis-aligned box of full ``size`` (3,) [m] centred at ``center``;
    radius = depth + protrusion, so no sphere reaches more than ``protrusion`` past a face."""
    size = np.asarray(size, float)
    half = size / 2
    h = min(voxel, float(size.min()) / 2)
    pts = _grid_in(-half, half, h)
    depth = np.min(half - np.abs(pts), axis=1)
    radii = depth + protrusion
    keep = greedy_cover(pts, radii, shrink=0.0)
    return SphereSet(pts[keep] + np.asarray(center, float), radii[keep])


def decompose_cylinder(radius: float, length: float, protrusion: float, voxel: float,
                       center=(0.0, 0.0, 0.0)) -> SphereSet:
    """Spheres covering a z-axis cylinder (radius, full length) [m]; radius = depth + protrusion."""
    h = min(voxel, length / 2, radius / 2)
    pts = _grid_in(np.array([-radius, -radius, -length / 2]), np.array([radius, radius, length / 2]), h)
    rho = np.linalg.norm(pts[:, :2], axis=1)
    pts = pts[rho < radius]
    rho = rho[rho < radius]
    depth = np.minimum(radius - rho, length / 2 - np.abs(pts[:, 2]))
    radii = depth + protrusion
    keep = greedy_cover(pts, radii, shrink=0.0)
    return SphereSet(pts[keep] + np.asarray(center, float), radii[keep])


def decompose_section(inside_depth, bbox_lo, bbox_hi, length: float, protrusion: float, voxel: float,
                      center=(0.0, 0.0, 0.0)) -> SphereSet:
    """Spheres covering a prism along z: a convex cross-section given by ``inside_depth``
    (``(N, 2) -> (N,)``, the distance of in-plane points to the section's boundary, negative
    outside) within ``bbox_lo`` .. ``bbox_hi`` (2,), of full ``length`` along z [m]; radius =
    depth + protrusion, as :func:`decompose_box` (which it equals for a rectangle)."""
    lo = np.array([bbox_lo[0], bbox_lo[1], -length / 2])
    hi = np.array([bbox_hi[0], bbox_hi[1], length / 2])
    h = min(voxel, float((hi - lo).min()) / 2)
    pts = _grid_in(lo, hi, h)
    d_in = inside_depth(pts[:, :2])
    keep = d_in > 0
    pts = pts[keep]
    depth = np.minimum(d_in[keep], length / 2 - np.abs(pts[:, 2]))
    radii = depth + protrusion
    sel = greedy_cover(pts, radii, shrink=0.0)
    return SphereSet(pts[sel] + np.asarray(center, float), radii[sel])


def _polygon_depth(poly: np.ndarray):
    """``(N, 2) -> (N,)`` distance inside a convex counter-clockwise polygon (K, 2) to its edges
    (negative outside)."""
    a = poly
    e = np.roll(poly, -1, axis=0) - a
    n = np.column_stack([-e[:, 1], e[:, 0]]) / np.linalg.norm(e, axis=1)[:, None]  # inward normals

    def depth(p):
        return np.min(np.einsum("nkj,kj->nk", p[:, None, :] - a[None], n), axis=1)
    return depth


GRIPPER_PARTS = {"finger1": 0, "finger2": 1, "palm": 2, "flange": 3}


class GripperSpheres:
    """The whole gripper (two fingers, palm, flange) as spheres, at any opening.

    The fingers are decomposed once in their own frame and shifted with the opening. On the pad
    side the finger box is cut back by ``pad_setback`` (object-sphere protrusion + clearance), so a
    pad lying on the true surface does not count as a collision with the object's spheres, which
    stick out up to ``protrusion``; everywhere else (tip, back, sides) the spheres stick out up to
    ``protrusion``.

    Parameters
    ----------
    gripper : cell.model.gripper.ParallelGripper
    protrusion, voxel : float
        [m], as for objects.
    pad_setback : float
        [m] removed from each finger on its pad face before decomposing.
    """

    def __init__(self, gripper, protrusion: float, voxel: float, pad_setback: float,
                 body_protrusion: float | None = None):
        self.gripper = gripper
        self.protrusion = protrusion
        # Palm and flange rarely come near the object; a coarser cover (larger protrusion) only
        # makes them more conservative and keeps the escape search small.
        bp = protrusion if body_protrusion is None else body_protrusion
        self.pad_setback = pad_setback
        boxes = {b.name: b for b in gripper.boxes(0.05)}
        f = boxes["finger1"]
        fsize = f.size.copy()
        fsize[1] -= pad_setback
        if fsize[1] <= 0:
            raise InvalidSphereSet("finger thickness is smaller than the pad set-back")
        # Finger in a frame whose y = 0 is the pad face, finger body on +y.
        self._finger = decompose_box(fsize, protrusion, voxel, center=(0.0, pad_setback + fsize[1] / 2, 0.0))
        # the internal grasp's finger (y = 0 its outer face's apex, the body on +y): the same box
        # for a flat outer face; for a rounded one (gripper finger.outer_radius) the spheres follow
        # the finger's cross-section, cut back by pad_setback under the outer arc. The external
        # grasp keeps the box cover (session 14): it contains the rounded finger (conservative at
        # the back corners only), and external plans stay those of the flat finger, bit for bit
        self._finger_in = self._finger
        r = gripper.config.finger.outer_radius
        if r is not None:
            t = gripper.config.finger.thickness
            sec = gripper.finger_section()
            poly = _polygon_depth(sec)
            arc_c = np.array([0.0, t - r])

            def inner(p):  # inside the section and pad_setback inside the outer arc
                return np.minimum(poly(p), (r - pad_setback) - np.linalg.norm(p - arc_c, axis=1))
            lo, hi = sec.min(axis=0), sec.max(axis=0)
            fin = decompose_section(inner, lo, hi, f.size[2], protrusion, voxel)
            # finger coordinates (y from the inner face) -> from the outer apex inward
            self._finger_in = SphereSet(np.column_stack([fin.centers[:, 0], t - fin.centers[:, 1], fin.centers[:, 2]]),
                                        fin.radii)
        self._finger_z = f.center[2]
        palm = boxes["palm"]
        self._palm = decompose_box(palm.size, bp, 2 * voxel, center=palm.center)
        c, r, length = gripper.flange_cylinder()
        self._flange = decompose_cylinder(r, length, bp, 2 * voxel, center=c)

    def at(self, opening: float, internal: bool = False, parts=("finger1", "finger2", "palm", "flange")) -> SphereSet:
        """All spheres (gripper frame) at ``opening`` [m] (distance between the pad faces).

        External grasp: finger 1's body lies on +y beyond its pad face at ``+opening/2``;
        internal grasp: the pads face outward and the body lies on the inner side.
        """
        if not np.isfinite(opening):
            raise InvalidSphereSet("opening must be finite")
        fs = self._finger_in if internal else self._finger
        fc, fr = fs.centers, fs.radii
        out = []
        for name in parts:
            if name in ("finger1", "finger2"):
                s = 1.0 if name == "finger1" else -1.0
                body = -1.0 if internal else 1.0
                c = np.column_stack([fc[:, 0], s * (opening / 2 + body * fc[:, 1]), fc[:, 2] + self._finger_z])
                r = fr
            else:
                ss = self._palm if name == "palm" else self._flange
                c, r = ss.centers, ss.radii
            # the decomposition's valid spheres at a finite opening: no re-check per pose
            out.append(SphereSet.trusted(c, r, np.full(len(r), GRIPPER_PARTS[name])))
        return SphereSet.concatenate(out)

    def fingers_at(self, internal: bool, parts=("finger1", "finger2")):
        """``opening -> (centres (N, 3), radii (N,))`` of the fingers ``parts`` (gripper frame):
        the centres and radii of :meth:`at` with these parts, value for value, without its
        labels and per-call set-up (the jaw bisection asks some ten openings of one pose)."""
        fs = self._finger_in if internal else self._finger
        fc, fr = fs.centers, fs.radii
        body = -1.0 if internal else 1.0
        x, y, z = fc[:, 0], body * fc[:, 1], fc[:, 2] + self._finger_z
        signs = [1.0 if name == "finger1" else -1.0 for name in parts]
        if not signs or any(name not in ("finger1", "finger2") for name in parts):
            raise ValueError(f"fingers_at takes finger parts only, got {parts}")
        n = len(fr)
        radii = np.concatenate([fr] * len(signs))
        base = np.empty((n * len(signs), 3))
        for k in range(len(signs)):
            base[k * n:(k + 1) * n, 0] = x
            base[k * n:(k + 1) * n, 2] = z

        def centres(opening: float):
            if not np.isfinite(opening):
                raise InvalidSphereSet("opening must be finite")
            c = base.copy()
            for k, sgn in enumerate(signs):
                c[k * n:(k + 1) * n, 1] = sgn * (opening / 2 + y)
            return c, radii
        return centres
