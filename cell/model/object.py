"""Object model from a mesh file: surface samples with outward normals, a KD-tree, extents."""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ..errors import DegenerateMesh, MeshLoadError

if TYPE_CHECKING:  # scipy loads with the first tree: the service's shell imports this module's config
    from scipy.spatial import cKDTree


@dataclass(frozen=True)
class ObjectSamplingConfig:
    """``config/planner.yaml`` ``object_sampling``: surface samples of an object model."""

    spacing: float
    max_points: int
    seed: int
    crease_deg: float


class ObjectModel:
    """A rigid object in its own frame (metres).

    Attributes
    ----------
    name : str
    points : ndarray, shape (N, 3)
        Surface samples [m], object frame.
    normals : ndarray, shape (N, 3)
        Unit outward normals at ``points``.
    watertight : bool
        True when the mesh encloses a volume; then normals are verified outward. For open meshes
        the winding of the file is kept and ``normals_verified`` is False.
    """

    def __init__(self, name: str, points: np.ndarray, normals: np.ndarray, mesh=None,
                 watertight: bool = False, normals_verified: bool = False, source: str | None = None):
        points = np.asarray(points, dtype=float)
        normals = np.asarray(normals, dtype=float)
        if points.ndim != 2 or points.shape[1] != 3 or len(points) < 4:
            raise DegenerateMesh(f"object '{name}' has too few surface points ({len(points)})")
        if points.shape != normals.shape or not np.all(np.isfinite(points)) or not np.all(np.isfinite(normals)):
            raise DegenerateMesh(f"object '{name}' has non-finite points or normals")
        n = np.linalg.norm(normals, axis=1)
        if np.any(n < 1e-9):
            raise DegenerateMesh(f"object '{name}' has zero-length normals")
        self.name = name
        self.points = points
        self.normals = normals / n[:, None]
        self.mesh = mesh
        self.watertight = watertight
        self.normals_verified = normals_verified
        self.source = source
        if float(np.ptp(points, axis=0).max()) < 1e-6:
            raise DegenerateMesh(f"object '{name}' has no extent")

    @cached_property
    def kdtree(self) -> cKDTree:
        from scipy.spatial import cKDTree

        return cKDTree(self.points)

    @cached_property
    def _fast_tree(self):
        return _pykdtree(self.points)

    def query(self, points: np.ndarray, k: int = 1, distance_upper_bound: float = np.inf):
        """Nearest surface samples of ``points`` (M, 3) [m], as ``scipy.spatial.cKDTree.query``.

        Uses pykdtree (about 3x faster than scipy for the planner's small queries).

        Returns
        -------
        dist : ndarray, shape (M,) or (M, k)
            [m]; ``inf`` where no sample lies within ``distance_upper_bound``.
        idx : ndarray of int, shape (M,) or (M, k)
            Indices into ``points``; ``len(points)`` where none was found.
        """
        q = np.ascontiguousarray(points, dtype=np.float64)
        dist, idx = self._fast_tree.query(q, k=k, distance_upper_bound=distance_upper_bound)
        return dist, idx.astype(np.intp)

    @property
    def extents(self) -> np.ndarray:
        """Axis-aligned size (3,) of the surface samples [m]."""
        return np.ptp(self.points, axis=0)

    @property
    def center(self) -> np.ndarray:
        """Centre of the axis-aligned bounding box (3,) [m]."""
        return (self.points.min(axis=0) + self.points.max(axis=0)) / 2

    @classmethod
    def from_trimesh(cls, mesh, name: str, sampling: ObjectSamplingConfig, source: str | None = None) -> "ObjectModel":
        """Sample a trimesh.Trimesh into an object model (see :meth:`from_mesh`)."""
        import trimesh

        if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
            raise DegenerateMesh(f"mesh '{name}' has no triangles")
        if not np.all(np.isfinite(mesh.vertices)):
            raise DegenerateMesh(f"mesh '{name}' has non-finite vertices")
        mesh = mesh.copy()
        mesh.remove_unreferenced_vertices()
        nondeg = mesh.area_faces > 1e-14
        if not nondeg.any():
            raise DegenerateMesh(f"mesh '{name}' has zero surface area")
        mesh.update_faces(nondeg)
        area = float(mesh.area)
        watertight = bool(mesh.is_watertight)
        verified = False
        if watertight:
            # A closed mesh wound inside-out has negative volume; flip it so normals point out.
            if mesh.volume < 0:
                mesh.invert()
            verified = True
        count = int(np.clip(area / sampling.spacing**2, 200, sampling.max_points))
        rng = np.random.default_rng(sampling.seed)
        pts, fidx, bary = _sample_surface(mesh, count, rng)
        # Smooth normals interpolated over the triangle: scanned meshes (YCB) have noisy per-face
        # normals, which would bias the E_n term. Each corner's normal averages only the faces
        # around its vertex within the crease angle of this face (auto-smooth), so CAD edges and
        # a mug's rim stay sharp while curved surfaces stay smooth.
        corner = _corner_normals(mesh, np.cos(np.radians(sampling.crease_deg)))
        nrm = np.einsum("nk,nkj->nj", bary, corner[fidx])
        fn = mesh.face_normals[fidx]
        bad = np.linalg.norm(nrm, axis=1) < 1e-6
        nrm[bad] = fn[bad]
        return cls(name, pts, nrm, mesh=mesh, watertight=watertight, normals_verified=verified, source=source)

    @classmethod
    def from_mesh(cls, path: str | Path, sampling: ObjectSamplingConfig, name: str | None = None) -> "ObjectModel":
        """Load a PLY, STL or OBJ mesh (metres, object frame) and sample its surface.

        Raises
        ------
        MeshLoadError
            The file is missing or unreadable.
        DegenerateMesh
            No triangles, no area, or non-finite vertices.
        """
        import trimesh

        p = Path(path)
        if not p.is_file():
            raise MeshLoadError(f"mesh file not found: {p}")
        try:
            mesh = trimesh.load(p, force="mesh", process=True)
        except Exception as e:  # trimesh raises many types for malformed files
            raise MeshLoadError(f"cannot read mesh {p}: {e}") from e
        return cls.from_trimesh(mesh, name or p.stem, sampling, source=str(p))


def _corner_normals(mesh, cos_crease: float) -> np.ndarray:
    """Per-corner normals (F, 3, 3): area-weighted normals of the faces around each corner's
    vertex whose normal is within the crease angle of the corner's own face."""
    fn = mesh.face_normals
    w = mesh.area_faces[:, None] * fn  # area-weighted
    vf = mesh.vertex_faces  # (V, maxdeg), -1 padded
    out = np.empty((len(mesh.faces), 3, 3))
    for k in range(3):
        nb = vf[mesh.faces[:, k]]  # (F, maxdeg)
        valid = nb >= 0
        nbc = np.where(valid, nb, 0)
        close = valid & (np.einsum("fdj,fj->fd", fn[nbc], fn) >= cos_crease)
        acc = np.einsum("fd,fdj->fj", close.astype(float), w[nbc])
        out[:, k] = acc / np.maximum(np.linalg.norm(acc, axis=1, keepdims=True), 1e-300)
    return out


def _pykdtree(points: np.ndarray) -> "_SerialTree":
    """A pykdtree over ``points`` whose queries run on the calling thread alone (:class:`_SerialTree`)."""
    return _SerialTree(points)


class _SerialTree:
    """A pykdtree whose private OpenMP runtime runs every query on one thread: the planner's
    queries are tens of points, where a second thread costs more than it saves.

    OpenMP's thread count (``nthreads-var``) is per calling thread: ``omp_set_num_threads`` in
    the thread that built the tree (the service's start-up worker) leaves every other thread
    at the default, and the executor's queries then ran a parallel region of two threads whose
    worker spun in the barrier after each one (~3 ms of CPU per escape stage beside the
    executor's ~9, competing with it for the two cores; waited for when descheduled). So each
    thread sets it to 1 the first time it queries this tree. The result is the same: each
    query point's search is independent of how the points are shared out."""

    def __init__(self, points: np.ndarray):
        import threading

        from pykdtree.kdtree import KDTree
        from threadpoolctl import ThreadpoolController

        self._libs = [lib for lib in ThreadpoolController().lib_controllers if "pykdtree" in lib.filepath]
        self._serial = threading.local()  # .done: this thread's OpenMP thread count is 1
        self._tree = KDTree(np.ascontiguousarray(points, dtype=np.float64))

    def query(self, points: np.ndarray, k: int = 1, distance_upper_bound: float = np.inf):
        """``pykdtree.kdtree.KDTree.query`` on the calling thread alone."""
        if not getattr(self._serial, "done", False):
            self.serialise_this_thread()
        return self._tree.query(points, k=k, distance_upper_bound=distance_upper_bound)

    def serialise_this_thread(self) -> None:
        """Set pykdtree's OpenMP thread count to 1 for the calling thread."""
        for lib in self._libs:
            lib.set_num_threads(1)
        self._serial.done = True

    def threads(self) -> int:
        """The OpenMP thread count a query from the calling thread would use (1 once it queried)."""
        return max((lib.num_threads for lib in self._libs), default=1)


def _sample_surface(mesh, count: int, rng: np.random.Generator):
    """Area-weighted uniform samples on a triangle mesh.

    Returns points (count, 3), face indices (count,), barycentric weights (count, 3).
    """
    tri = mesh.triangles
    w = mesh.area_faces / mesh.area_faces.sum()
    fidx = rng.choice(len(tri), size=count, p=w)
    u = rng.random((count, 2))
    flip = u.sum(axis=1) > 1.0
    u[flip] = 1.0 - u[flip]
    bary = np.column_stack([1.0 - u[:, 0] - u[:, 1], u[:, 0], u[:, 1]])
    pts = np.einsum("nk,nkj->nj", bary, tri[fidx])
    return pts, fidx, bary


def load_object(path: str | Path, sampling: ObjectSamplingConfig, name: str | None = None) -> ObjectModel:
    """Load an object mesh, sampled with ``sampling`` (``planner.yaml`` ``object_sampling``)."""
    return ObjectModel.from_mesh(path, sampling, name)
