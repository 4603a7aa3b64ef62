"""Convex decomposition of a part for the physics model (CoACD), cached per mesh.

MuJoCo collides meshes as their convex hulls, so a non-convex part (a mug, a bowl, a clamp) is
handed to it as the union of convex pieces. A nearly convex part (mesh volume at least
``decomposition.convex_ratio`` of its hull's) is one hull and skips CoACD. The pieces of a mesh
are cached under ``decomposition.cache_dir`` keyed by the mesh's vertex/face bytes and the
decomposition settings, so a part is decomposed once per machine.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass

import numpy as np

from .config import DecompositionConfig, resolve


@dataclass(frozen=True)
class PartHulls:
    """The convex pieces of one part, object frame [m].

    Attributes
    ----------
    hulls : list of (vertices (V, 3), faces (F, 3))
        Convex pieces.
    volume : float
        Sum of the pieces' volumes [m^3] (the physics body's volume).
    mesh_volume : float
        The mesh's own volume [m^3] (nan if it is not watertight).
    method : str
        "hull" (one convex hull) or "coacd".
    """

    hulls: list
    volume: float
    mesh_volume: float
    method: str


def _key(mesh, cfg: DecompositionConfig) -> str:
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(mesh.vertices, dtype=np.float64).tobytes())
    h.update(np.ascontiguousarray(mesh.faces, dtype=np.int64).tobytes())
    # the settings that shape the pieces (not the cache place, not the per-family table: a
    # family's override is applied before, by DecompositionConfig.for_part)
    settings = {k: v for k, v in asdict(cfg).items() if k != "overrides"} | {"cache_dir": None}
    h.update(json.dumps(settings, sort_keys=True).encode())
    return h.hexdigest()[:24]


def decompose(mesh, cfg: DecompositionConfig) -> PartHulls:
    """Convex pieces of ``mesh`` (trimesh, object frame [m]), from the cache when present.

    Parameters
    ----------
    mesh : trimesh.Trimesh
    cfg : DecompositionConfig

    Returns
    -------
    PartHulls
    """
    import trimesh

    cache = resolve(cfg.cache_dir) if cfg.cache_dir else None
    key = _key(mesh, cfg)
    f = cache / f"{key}.npz" if cache is not None else None
    if f is not None and f.is_file():
        z = np.load(f, allow_pickle=False)
        n = int(z["n"])
        hulls = [(z[f"v{i}"], z[f"f{i}"]) for i in range(n)]
        return PartHulls(hulls, float(z["volume"]), float(z["mesh_volume"]), str(z["method"]))
    hull = mesh.convex_hull
    mesh_volume = float(mesh.volume) if mesh.is_watertight else float("nan")
    if np.isfinite(mesh_volume) and mesh_volume >= cfg.convex_ratio * hull.volume:
        pieces, method = [(np.asarray(hull.vertices), np.asarray(hull.faces))], "hull"
    else:
        import coacd

        v, fc = np.asarray(mesh.vertices, float), np.asarray(mesh.faces, int)
        if len(fc) > cfg.max_faces:
            # CoACD's time grows with the face count; the 16k-face scans decimate with little loss
            import open3d as o3d

            om = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(v), o3d.utility.Vector3iVector(fc))
            om = om.simplify_quadric_decimation(cfg.max_faces)
            v, fc = np.asarray(om.vertices, float), np.asarray(om.triangles, int)
        coacd.set_log_level("error")
        parts = coacd.run_coacd(coacd.Mesh(v, fc), threshold=cfg.threshold,
                                max_convex_hull=cfg.max_convex_hull, preprocess_mode=cfg.preprocess_mode,
                                preprocess_resolution=cfg.preprocess_resolution, resolution=cfg.resolution,
                                mcts_nodes=cfg.mcts_nodes, mcts_iterations=cfg.mcts_iterations,
                                mcts_max_depth=cfg.mcts_max_depth, merge=cfg.max_convex_hull > 0, seed=cfg.seed)
        pieces = []
        for v, fc in parts:
            h = trimesh.Trimesh(np.asarray(v, float), np.asarray(fc, int), process=True).convex_hull
            if h.volume > 1e-10:
                pieces.append((np.asarray(h.vertices), np.asarray(h.faces)))
        if not pieces:
            pieces = [(np.asarray(hull.vertices), np.asarray(hull.faces))]
        method = "coacd"
    volume = float(sum(trimesh.Trimesh(v, fc, process=False).volume for v, fc in pieces))
    out = PartHulls(pieces, volume, mesh_volume, method)
    if f is not None:
        cache.mkdir(parents=True, exist_ok=True)
        arrays = {"n": len(pieces), "volume": volume, "mesh_volume": mesh_volume, "method": method}
        for i, (v, fc) in enumerate(pieces):
            arrays[f"v{i}"], arrays[f"f{i}"] = v, fc
        tmp = f.with_suffix(".tmp.npz")
        np.savez(tmp, **arrays)
        tmp.replace(f)
    return out
