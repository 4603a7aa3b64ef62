"""Convex decomposition of a part for the physics model (CoACD), cached per mesh.

MuJoCo collides meshes as their convex hulls, so a non-convex part (a mug, a bowl, a clamp) is
handed to it as the union of convex pieces. A nearly convex part (mesh volume at least
``decomposition.convex_ratio`` of its hull's) is one hull and skips CoACD. The pieces of a mesh
are cached under ``decomposition.cache_dir`` keyed by the mesh's vertex/face bytes and the
decomposition settings, so a part is decomposed once per machine.

The pieces must be the part: MuJoCo's part is their union, and a union fatter than the mesh puts
surfaces where the real part has none. Measured (issue 13, session 9): the YCB mustard bottle as
one CoACD piece at threshold 0.1 lies up to 8.7 mm outside its mesh (99th percentile 7.8 mm); the
open fingers, 3 mm per side wider than the planned pads, touched that phantom surface 6.5-7.5 mm
from the real one on the way down and pushed the bottle (3 of 5 tune picks
``knocked_before_close``, also with the true pose). So :func:`decompose` measures how far the
pieces reach outside the mesh (:func:`outward_deviation`) and refines CoACD's threshold until it
is within ``decomposition.max_outward_m``.
"""

from __future__ import annotations

import hashlib
import json
import os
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
    threshold : float
        CoACD threshold of these pieces (after refinement; the configured one for "hull").
    outward_m : float
        The ``outward_quantile`` distance of the pieces' surface outside the mesh [m] (nan: the
        mesh is not watertight, inside and outside are not defined).
    """

    hulls: list
    volume: float
    mesh_volume: float
    method: str
    threshold: float = float("nan")
    outward_m: float = float("nan")


def _key(mesh, cfg: DecompositionConfig) -> str:
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(mesh.vertices, dtype=np.float64).tobytes())
    h.update(np.ascontiguousarray(mesh.faces, dtype=np.int64).tobytes())
    # the settings that shape the pieces (not the cache place, not the per-family table: a
    # family's override is applied before, by DecompositionConfig.for_part)
    # (nor the refinement rule: each CoACD run is cached by the settings it ran with)
    skip = ("overrides", "max_outward_m", "outward_quantile", "outward_samples", "refine_factor", "max_refinements")
    settings = {k: v for k, v in asdict(cfg).items() if k not in skip} | {"cache_dir": None}
    h.update(json.dumps(settings, sort_keys=True).encode())
    return h.hexdigest()[:24]


def outward_deviation(mesh, hulls: list, quantile: float, samples: int) -> float:
    """How far the union of ``hulls`` reaches outside ``mesh`` [m]: the ``quantile`` of the
    signed distances (positive outside, clipped at 0) to the mesh of ``samples`` points spread
    over the pieces' surfaces by area (seeded). A point on a piece's face inside the mesh (a cut
    between two pieces) counts 0. nan when the mesh is not watertight.
    """
    import trimesh

    sdf = signed_distance(mesh)
    if sdf is None:
        return float("nan")
    union = trimesh.util.concatenate([trimesh.Trimesh(v, f, process=False) for v, f in hulls])
    pts, _ = trimesh.sample.sample_surface(union, samples, seed=0)
    return float(np.quantile(np.clip(sdf(pts), 0.0, None), quantile))


def signed_distance(mesh):
    """points (K, 3) -> their signed distances to ``mesh`` [m] (positive outside; open3d), or None
    when the mesh is not watertight (inside and outside are not defined)."""
    import open3d as o3d

    if not mesh.is_watertight:
        return None
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(np.asarray(mesh.vertices, float)),
        o3d.utility.Vector3iVector(np.asarray(mesh.faces, np.int32)))))
    return lambda pts: scene.compute_signed_distance(o3d.core.Tensor(np.asarray(pts, np.float32))).numpy()


def decompose(mesh, cfg: DecompositionConfig) -> PartHulls:
    """Convex pieces of ``mesh`` (trimesh, object frame [m]) within ``cfg.max_outward_m`` of it.

    :func:`decompose_once` at ``cfg.threshold``; while the pieces reach farther than
    ``max_outward_m`` outside the mesh (:func:`outward_deviation`), again with the threshold x
    ``refine_factor`` (CoACD forced: a single hull cannot be refined), at most
    ``max_refinements`` times; the last result is returned (its ``outward_m`` says how far it
    is). Each run is cached.
    """
    import dataclasses

    run = cfg
    for i in range(cfg.max_refinements + 1):
        h = decompose_once(mesh, run)
        dev = _cached_deviation(mesh, h, run, cfg.outward_quantile, cfg.outward_samples)
        h = dataclasses.replace(h, threshold=run.threshold, outward_m=dev)
        if not dev > cfg.max_outward_m or i == cfg.max_refinements:
            return h
        run = dataclasses.replace(run, threshold=run.threshold * cfg.refine_factor, convex_ratio=float("inf"))
    return h


def _cached_deviation(mesh, hulls: PartHulls, cfg: DecompositionConfig, quantile: float, samples: int) -> float:
    """:func:`outward_deviation` of the pieces :func:`decompose_once` gave for ``cfg``, kept beside
    them in the cache (the pieces are a function of the cache key, and the sampling is seeded, so
    the deviation is too: a cell's start-up does not re-measure a part it measured before)."""
    cache = resolve(cfg.cache_dir) if cfg.cache_dir else None
    if cache is None:
        return outward_deviation(mesh, hulls.hulls, quantile, samples)
    f = cache / f"{_key(mesh, cfg)}.outward-q{quantile!r}-n{int(samples)}.json"
    if f.is_file():
        return float(json.loads(f.read_text())["outward_m"])
    dev = outward_deviation(mesh, hulls.hulls, quantile, samples)
    cache.mkdir(parents=True, exist_ok=True)
    tmp = f.with_name(f"{f.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps({"outward_m": dev}))  # nan is written as NaN and read back as nan
    tmp.replace(f)
    return dev


def decompose_once(mesh, cfg: DecompositionConfig) -> PartHulls:
    """Convex pieces of ``mesh`` (trimesh, object frame [m]) at ``cfg``'s settings, from the
    cache when present.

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
        tmp = f.with_name(f"{key}.{os.getpid()}.tmp.npz")  # one per process: two may decompose a part at once
        np.savez(tmp, **arrays)
        tmp.replace(f)
    return out


# --- bores carved out of the pieces (session 15) ------------------------------------------------
@dataclass(frozen=True)
class Bore:
    """A hole of the part, object frame [m]: ``axis`` (3,) unit, pointing out of the mouth;
    ``mouth`` (3,) the mouth's centre on the axis; ``depth`` how far below the mouth the hole's
    wall is carved. The carved radius is measured on the mesh (:func:`bore_radius`)."""

    axis: np.ndarray
    mouth: np.ndarray
    depth: float


def surface_points(mesh, samples: int) -> np.ndarray:
    """The mesh's vertices and ``samples`` points on its surface (seeded), (K, 3) [m]."""
    import trimesh

    pts, _ = trimesh.sample.sample_surface(mesh, samples, seed=0)
    return np.vstack([np.asarray(mesh.vertices, float), np.asarray(pts, float)])


def bore_radius(mesh, bore: Bore, samples: int, points: np.ndarray | None = None) -> float:
    """The radius [m] of the empty cylinder about ``bore``'s axis from its mouth to ``depth``
    below it: the smallest distance from the axis of the mesh's vertices and ``samples`` surface
    points (seeded) in that span. Nothing of the mesh lies inside it. ``points``: those points,
    :func:`surface_points` ``(mesh, samples)``, when the caller has them already."""
    pts = surface_points(mesh, samples) if points is None else points
    a = np.asarray(bore.axis, float) / np.linalg.norm(bore.axis)
    rel = pts - np.asarray(bore.mouth, float)
    s = rel @ a
    span = (s <= 0.0) & (s >= -bore.depth)
    if not span.any():
        return float("inf")
    return float(np.linalg.norm(rel[span] - np.outer(s[span], a), axis=1).min())


def _clip(points: np.ndarray, n: np.ndarray, d: float, eps: float = 1e-9) -> np.ndarray:
    """The vertices of the convex polytope conv(``points``) cut by the half-space n·p >= d: the
    points on the kept side and every segment between a kept and a dropped point met with the
    plane (a superset of the cut polytope's vertices, all inside it), reduced to their convex
    hull's vertices; none when the cut leaves no volume."""
    s = points @ n - d
    keep, drop = s >= -eps, s < -eps
    if not drop.any():
        return points
    if not keep.any():
        return points[:0]
    from scipy.spatial import ConvexHull, QhullError

    pk, pd, sk, sd = points[keep], points[drop], s[keep], s[drop]
    t = sk[:, None] / (sk[:, None] - sd[None, :])
    cut = pk[:, None, :] + t[..., None] * (pd[None, :, :] - pk[:, None, :])
    pts = np.vstack([pk, cut.reshape(-1, 3)])
    try:  # the cut polytope's vertices only (the next cut pairs them again)
        return pts[ConvexHull(pts).vertices]
    except (QhullError, ValueError):  # flat or empty: no volume left
        return points[:0]


def _piece(points: np.ndarray, min_volume: float):
    """(vertices, faces) of conv(``points``), or None when it is flat or smaller than
    ``min_volume`` [m^3]."""
    from scipy.spatial import ConvexHull, QhullError

    if len(points) < 4:
        return None
    try:
        h = ConvexHull(points)
    except QhullError:
        return None
    if h.volume < min_volume:
        return None
    import trimesh

    t = trimesh.Trimesh(points[h.vertices], process=False).convex_hull  # outward-wound faces
    return np.asarray(t.vertices, float), np.asarray(t.faces, int)


def carve_bores(hulls: list, radii: list[float], bores: list[Bore], sag: float, min_sectors: int,
                min_volume: float, merge_slab_m: float | None = None, merge_max_outward_m: float = 0.0,
                outward=None, merge_samples: int = 2000) -> list:
    """The convex ``hulls`` with each bore's empty cylinder (radius ``radii[i]``, from the mouth
    to ``depth`` below it) cut out of the pieces that reach into it.

    CoACD cuts a ring about a bore into a few sectors whose inner faces are chords: session 12
    measured the water valve's 34 mm bore 1.6 mm narrower per side in the model, session 15
    ``itodd_obj_27``'s 27 mm bore 2.7 mm, ``abc_obj_28``'s 26.1 mm 4 mm (narrower than the
    closed finger pair: it could not enter the model's bore at all) and ``abc_obj_03``'s 30.2 mm
    1.6 mm (0.6 mm per side left at the closed pair's corners, where the true part leaves 2.2).
    A piece that reaches inside the cylinder's inscribed N-gon prism is split at the span's ends
    along the axis; its middle is split into the N sectors about the axis, and each sector is cut
    at its chord of the cylinder. Everything removed lies inside the N-gon, so inside the
    cylinder, where the mesh has nothing: the pieces stay outside nothing of the part, and the
    bore in the model is at most ``sag`` narrower than the mesh's (N = the least number of
    sectors, >= ``min_sectors``, whose chords lie within ``sag`` of the circle).

    ``merge_slab_m`` (None: off; session 19): the CoACD pieces stacked along the bore give one
    chord-faced sector each at the same angle, their chord faces coplanar, so a pad on the wall
    meets several pieces per sector. Each chord-cut sector is split at ``merge_slab_m`` behind its
    chord into a wall slab and the rest (:func:`_merge_wall_slabs`), and the stacked slabs of one
    sector are merged where the merged piece (their convex hull) reaches at most
    ``merge_max_outward_m`` farther outside the mesh than the farther of the two slabs does
    (``outward``: points -> signed distance to the mesh, positive outside; ``merge_samples``
    surface points of the hull and its vertices; None: no merge). The merged
    slab lies between its sector's chord plane and ``merge_slab_m`` behind it, never inside the
    chord: the bore stays within the carve's ``sag`` of the mesh's. The slabs' own chord faces
    cover only patches of a sector's face (the wall between them lies up to ``sag`` behind the
    chord; on abc_obj_03 each slab already reaches 0.13-0.55 mm outside the mesh, the chord of a
    bore 0.1-0.3 mm off its axis); a merge fills those patches to the chord and reaches no
    farther outside than its slabs (the same chord plane). Where the wall has a groove (or a
    chamfer, a step) between two pieces the hull would bridge it, reaching that much farther
    outside: the two stay apart."""
    return [p for p, _ in carve_bores_split(hulls, radii, bores, sag, min_sectors, min_volume, merge_slab_m,
                                            merge_max_outward_m, outward, merge_samples)]


@dataclass(frozen=True)
class WallPrism:
    """The exact wall prisms of :func:`carve_bores_split` (session 20), all lengths [m]: per bore
    sector one convex prism ``thickness`` deep, its face ``margin`` in front of the mesh's nearest
    wall point in the sector (``points``: the mesh's vertices and surface points, (K, 3)), kept
    only where every point of a ``grid``-spaced lattice over its volume lies at most
    ``max_outward`` outside the mesh (``outward``: points -> signed distance, positive outside)."""

    thickness: float
    max_outward: float
    grid: float
    margin: float
    points: np.ndarray
    outward: object
    box: bool = True  # the wall a box with the prism's face (else the prism itself, "robot")
    min_run: float = 0.0  # [m] the shortest solid run along the bore a prism is made for
    # session 21: a run over the whole carved span is made even when shorter than min_run (a
    # bore shallower than the pad: the prism is all of the wall the carve cut)
    whole_span: bool = False


def carve_bores_split(hulls: list, radii: list[float], bores: list[Bore], sag: float, min_sectors: int,
                      min_volume: float, merge_slab_m: float | None = None, merge_max_outward_m: float = 0.0,
                      outward=None, merge_samples: int = 2000, prism: WallPrism | None = None) -> list:
    """:func:`carve_bores` with each piece tagged by what it collides with: ``[((vertices,
    faces), tag)]``, tag ``"both"`` (the table and the robot), ``"table"`` or ``"robot"``.
    Without ``prism`` every tag is ``"both"`` and the pieces are :func:`carve_bores`'.

    ``prism`` (:class:`WallPrism`; session 20): the CoACD pieces stacked along a bore give one
    chord-cut sector each at the same angle, so a pad tile on the wall meets several pieces per
    sector (abc_obj_03: 16-23 pieces at the pads, 24-32 touching (tile, piece) pairs per held
    step). Per sector, one convex prism (the sector's wedge over the carved span, from a face
    ``prism.margin`` in front of the mesh's nearest wall point in the sector to
    ``prism.thickness`` behind that face) stands in **for the robot's contacts** for the
    sector's chord-cut pieces in front of its back face: those pieces are tagged ``"table"``,
    each of those pieces clipped behind the back face (and above and below the prism) ``"robot"``,
    and the wall itself ``"robot_box"``: a box ``(centre (3,), axes (3, 3) as columns, half
    sizes (3,))`` with the prism's front face, ``prism.thickness`` deep (inside the prism). The table's
    contacts, and with them the settling, and the mass and inertia (the robot-only pieces carry
    none, :func:`cell.physics.model.build_xml`) stay the plain carve's. The prism is made only
    where the mesh is solid behind it: every point of a lattice over its volume lies at most
    ``prism.max_outward`` outside the mesh. Its face is a plane across the sector, within the
    sector's sag of the wall, so a groove, slot, cross hole or step in the wall deeper than that
    fails the test and the sector keeps its plain pieces for both (as with a non-watertight mesh:
    no ``outward``). What the fingers meet in the sector is then the mesh's wall to within the
    sag, where the plain pieces' faces lie anywhere from the carve's chord to the CoACD facets
    behind it. Pieces are returned ``"both"`` / ``"table"`` in the plain carve's order (the same
    arrays), then the ``"robot"`` ones, then the ``"robot_box"`` ones. The prism spans the
    longest run of the carved span over which it is solid behind (a chamfer at the mouth stays
    the plain pieces')."""
    out = [(np.asarray(v, float), "both") for v, _ in hulls]
    robot: list = []
    boxes: list = []
    for bore, r in zip(bores, radii):
        if not np.isfinite(r) or r <= sag:
            continue
        a = np.asarray(bore.axis, float) / np.linalg.norm(bore.axis)
        c = np.asarray(bore.mouth, float)
        e1 = np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0])
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(a, e1)
        n = max(int(min_sectors), int(np.ceil(np.pi / np.arccos(1.0 - sag / r))))
        th = 2.0 * np.pi * np.arange(n + 1) / n
        u = np.cos(th)[:, None] * e1 + np.sin(th)[:, None] * e2  # sector edges (n + 1, 3)
        mid = 0.5 * (th[:-1] + th[1:])
        m = np.cos(mid)[:, None] * e1 + np.sin(mid)[:, None] * e2  # sector middles (n, 3)
        chord = r * np.cos(np.pi / n)
        walls = [(np.cross(a, u[k]), -np.cross(a, u[k + 1])) for k in range(n)]
        nxt = []
        walled = [[] for _ in range(n)]  # per sector: the chord-cut sectors of every piece (merge)
        wall_of = [[] for _ in range(n)]  # per sector: indices into nxt of its chord-cut pieces (prism)
        for v, tag in out:
            mid_pts = _clip(v, a, c @ a - bore.depth)
            mid_pts = _clip(mid_pts, -a, -(c @ a))
            if len(mid_pts) == 0:
                nxt.append((v, tag))
                continue
            # per sector k (between the half-planes through the axis at th[k] and th[k + 1]):
            # the piece's middle there, and whether it reaches inside the sector's chord
            cut = []
            for k, (lo, hi) in enumerate(walls):
                w = _clip(_clip(mid_pts, lo, float(lo @ c)), hi, float(hi @ c))
                cut.append(len(w) > 0 and ((w - c) @ m[k]).min() < chord - 1e-9)
            if not any(cut):
                nxt.append((v, tag))
                continue
            sectors = []  # (vertices, sector or None)
            k = 0
            while k < n:
                if cut[k]:
                    lo, hi = walls[k]
                    w = _clip(_clip(mid_pts, lo, float(lo @ c)), hi, float(hi @ c))
                    w = _clip(w, m[k], float(m[k] @ c) + chord)
                    if merge_slab_m is not None:
                        walled[k].append(w)
                    else:
                        sectors.append((w, k))
                    k += 1
                    continue
                # a run of sectors the piece does not reach into: one piece (under 180 deg)
                j = k
                while j + 1 < n and not cut[j + 1] and j + 1 - k < n // 2 - 1:
                    j += 1
                lo, hi = walls[k][0], walls[j][1]
                sectors.append((_clip(_clip(mid_pts, lo, float(lo @ c)), hi, float(hi @ c)), None))
                k = j + 1
            below = _clip(v, -a, -(c @ a - bore.depth))
            above = _clip(v, a, c @ a)
            for p, sk in [(below, None), (above, None)] + sectors:
                if len(p):
                    if sk is not None and tag == "both":
                        wall_of[sk].append(len(nxt))
                    nxt.append((p, tag))
        if merge_slab_m is not None:
            for k in range(n):
                nxt += [(p, "both") for p in _merge_wall_slabs(
                    walled[k], m[k], float(m[k] @ c) + chord, a, merge_slab_m,
                    lambda q: _reach_outside(q, outward, merge_samples), merge_max_outward_m)]
        if prism is not None and prism.outward is not None:
            for k in range(n):
                if not wall_of[k]:
                    continue
                face = _wall_face(prism.points, c, a, m[k], walls[k], bore.depth, chord) - prism.margin
                box = _wedge_prism(c, a, u[k], u[k + 1], m[k], bore.depth, face, face + prism.thickness)
                # the prism over the longest run of the span where it is solid behind (a chamfer
                # at the mouth, a groove: the plain pieces there)
                run = _solid_run(_prism_reach(box, prism.outward, prism.grid) <= prism.max_outward)
                whole = run is not None and prism.whole_span and run == (0.0, 1.0)
                if run is None or ((run[1] - run[0]) * bore.depth < prism.min_run and not whole):
                    continue  # not solid behind over a pad's length: the plain pieces stay for both
                top, bot = -bore.depth * run[0], -bore.depth * run[1]  # along a from the mouth (<= 0)
                # the wall itself as a box (MuJoCo's box-box collider, not a mesh pair): the
                # prism's front face, prism.thickness deep; inside the prism (the wedge widens
                # behind the face)
                half_w = face * np.tan(np.pi / n)
                if prism.box:
                    boxes.append((c + 0.5 * (top + bot) * a + (face + 0.5 * prism.thickness) * m[k],
                                  np.column_stack([m[k], np.cross(a, m[k]), a]),
                                  np.array([0.5 * prism.thickness, half_w, 0.5 * (top - bot)])))
                else:
                    robot.append(_wedge_prism(c + top * a, a, u[k], u[k + 1], m[k], top - bot, face, face + prism.thickness))
                back = float(m[k] @ c) + face + prism.thickness
                for i in wall_of[k]:
                    p, _ = nxt[i]
                    nxt[i] = (p, "table")
                    # the robot's side of p: above and below the prism as it is, behind the prism's back face
                    inside = _clip(_clip(p, -a, -(c @ a + top)), a, c @ a + bot)
                    robot += [q for q in (_clip(p, a, c @ a + top), _clip(p, -a, -(c @ a + bot)), _clip(inside, m[k], back))
                              if len(q)]
        out = nxt
    tagged = [(_piece(p, min_volume), tag) for p, tag in out] + [(_piece(p, min_volume), "robot") for p in robot]
    return [(p, tag) for p, tag in tagged if p is not None] + [(b, "robot_box") for b in boxes]


def _wall_face(points: np.ndarray, c: np.ndarray, a: np.ndarray, m: np.ndarray, wall: tuple, depth: float,
               chord: float) -> float:
    """The distance from the axis along the sector's middle ``m`` of the nearest of ``points`` in
    the sector (between the half-planes ``wall``, from the mouth ``c`` to ``depth`` below it
    along ``a``): the mesh's own wall there; at least ``chord``."""
    rel = points - c
    s = rel @ a
    lo, hi = wall
    sel = (s <= 0.0) & (s >= -depth) & (rel @ lo >= 0.0) & (rel @ hi >= 0.0)
    if not sel.any():
        return float(chord)
    return float(max(chord, (rel[sel] @ m).min()))


def _wedge_prism(c: np.ndarray, a: np.ndarray, u0: np.ndarray, u1: np.ndarray, m: np.ndarray, depth: float,
                 d0: float, d1: float) -> np.ndarray:
    """The 8 vertices (8, 3) of the convex prism between the half-planes through the axis (``c``,
    ``a``) along ``u0`` and ``u1``, from the mouth to ``depth`` below it, and between the planes
    at ``d0`` and ``d1`` from the axis along the sector's middle ``m``."""
    out = []
    for s in (0.0, -depth):
        for uu in (u0, u1):
            cos = float(uu @ m)
            for d in (d0, d1):
                out.append(c + s * a + (d / cos) * uu)
    return np.array(out)


def _solid_run(ok: np.ndarray) -> tuple[float, float] | None:
    """The longest run of consecutive True in ``ok`` (L,) (L >= 2 lattice layers evenly spaced
    from 0 to 1) as its ends (t0, t1) in 0 .. 1, or None when no run spans two layers."""
    best, start = None, None
    for i, v in enumerate(list(ok) + [False]):
        if v and start is None:
            start = i
        elif not v and start is not None:
            if i - 1 > start and (best is None or i - 1 - start > best[1] - best[0]):
                best = (start, i - 1)
            start = None
    if best is None:
        return None
    return best[0] / (len(ok) - 1), best[1] / (len(ok) - 1)


def _prism_reach(box: np.ndarray, outward, grid: float) -> np.ndarray:
    """How far the convex prism ``box`` (its 8 vertices, :func:`_wedge_prism`'s order) reaches
    outside the mesh [m] per layer along its axis, mouth first (L,): the largest of ``outward``
    over each layer of a lattice of at most ``grid`` spacing through its volume, its faces and
    vertices included (trilinear in the prism's vertices)."""
    v = box.reshape(2, 2, 2, 3)  # axial, edge, depth
    ext = [np.linalg.norm(v[1, 0, 0] - v[0, 0, 0]), np.linalg.norm(v[0, 1, 0] - v[0, 0, 0]),
           np.linalg.norm(v[0, 0, 1] - v[0, 0, 0])]
    ts = [np.linspace(0.0, 1.0, max(2, int(np.ceil(e / grid)) + 1)) for e in ext]
    i, j, k = np.meshgrid(*ts, indexing="ij")
    i, j, k = i.ravel()[:, None], j.ravel()[:, None], k.ravel()[:, None]
    pts = ((1 - i) * ((1 - j) * ((1 - k) * v[0, 0, 0] + k * v[0, 0, 1]) + j * ((1 - k) * v[0, 1, 0] + k * v[0, 1, 1]))
           + i * ((1 - j) * ((1 - k) * v[1, 0, 0] + k * v[1, 0, 1]) + j * ((1 - k) * v[1, 1, 0] + k * v[1, 1, 1])))
    return np.asarray(outward(pts), float).reshape(len(ts[0]), -1).max(axis=1)


def _reach_outside(points: np.ndarray, outward, samples: int) -> float:
    """How far conv(``points``) reaches outside the mesh [m]: the largest of ``outward`` (points ->
    signed distances, positive outside) over the hull's vertices and ``samples`` points spread
    over its surface by area (seeded); inf without ``outward`` (no mesh to check against)."""
    if outward is None:
        return float("inf")
    return float(np.max(outward(_hull_samples(points, samples))))


def _hull_samples(points: np.ndarray, samples: int) -> np.ndarray:
    """The vertices of conv(``points``) and ``samples`` points spread over its surface by area
    (seeded), stacked (V + samples, 3) [m]."""
    import trimesh

    t = trimesh.Trimesh(points, process=False).convex_hull
    pts, _ = trimesh.sample.sample_surface(t, samples, seed=0)
    return np.vstack([np.asarray(t.vertices), np.asarray(pts)])


def _merge_wall_slabs(walls: list, normal: np.ndarray, chord: float, axis: np.ndarray, slab: float,
                      reach, added: float) -> list:
    """One bore sector's chord-cut pieces (vertex arrays; ``normal`` . p >= ``chord`` on each, the
    chord plane their face toward the axis), each split at ``chord + slab`` into the wall slab and
    the rest behind it; the slabs, ordered along ``axis``, merged into their neighbour's convex
    hull while that hull reaches (``reach``: vertices -> distance outside the mesh) at most
    ``added`` farther outside the mesh than the farther of the two. Returns the merged slabs and
    the rests."""
    from scipy.spatial import ConvexHull, QhullError

    slabs, rests = [], []
    for w in walls:
        s = _clip(w, -normal, -(chord + slab))
        r = _clip(w, normal, chord + slab)
        if len(s):
            slabs.append(s)
        if len(r):
            rests.append(r)
    slabs.sort(key=lambda s: float((s @ axis).min()))
    merged, reaches = [], []
    for s in slabs:
        rs = reach(s)
        if merged and np.isfinite(rs):
            both = np.vstack([merged[-1], s])
            try:
                both = both[ConvexHull(both).vertices]
            except QhullError:
                both = None
            rb = reach(both) if both is not None else float("inf")
            if rb <= max(reaches[-1], rs) + added:
                merged[-1], reaches[-1] = both, rb
                continue
        merged.append(s)
        reaches.append(rs)
    return merged + rests


# --- flat faces split into coplanar pieces (session 21) -------------------------------------------
def _facets(v: np.ndarray, f: np.ndarray) -> list:
    """The flat faces of a convex piece: (unit outward normal (3,), offset n·p [m], area [m^2],
    points (K, 3): the centroid then the corners) per facet (coplanar triangles joined; a lone
    triangle is a facet of its own)."""
    import trimesh

    t = trimesh.Trimesh(v, f, process=False)
    joined = [np.asarray(fa, int) for fa in t.facets]
    used = set(np.concatenate(joined).tolist()) if joined else set()
    out = []
    for fa in joined + [np.array([k]) for k in range(len(f)) if k not in used]:
        a = t.area_faces[fa]
        n = t.face_normals[fa[0]]
        c = (t.triangles_center[fa] * a[:, None]).sum(axis=0) / a.sum()
        corners = t.vertices[np.unique(t.faces[fa])]
        out.append((n, float(n @ c), float(a.sum()), np.vstack([c, corners])))
    return out


def _merge_adds_nothing(members: list, merged: np.ndarray, n: np.ndarray, d: float, reach: float, outward,
                        samples: int, tol: float) -> bool:
    """Whether conv(``merged``), the merge of the face slabs ``members`` (convex point sets) of the
    face n·p = d, puts no new surface outside the mesh (``outward``: points -> signed distance,
    positive outside): of its vertices and ``samples`` surface points (seeded), every one on the
    face (within 1 µm of the plane) farther than ``tol`` outside the mesh lies within ``tol`` of a
    member (a groove, slot or step between two faces is not bridged), and no point lies farther
    outside than the farthest member reaches (``reach``) plus ``tol`` (the slabs' sides keep the
    pieces' own reach, CoACD's: T-LESS pieces lie up to 2-6 mm outside the mesh)."""
    from scipy.spatial import ConvexHull

    pts = _hull_samples(merged, samples)
    out = np.asarray(outward(pts), float)
    if out.max() > reach + tol:
        return False
    q = pts[(out > tol) & (pts @ n >= d - 1e-6)]
    if not len(q):
        return True
    inside = np.zeros(len(q), bool)
    for p in members:
        eq = ConvexHull(p).equations  # outward unit normals: n·x + e <= 0 inside
        inside |= (q @ eq[:, :3].T + eq[:, 3] <= tol).all(axis=1)
    return bool(inside.all())


def face_slabs(hulls: list, outward, slab_m: float, min_face_area_m2: float, on_surface_m: float,
               coplanar_deg: float, coplanar_offset_m: float, max_outward_m: float, max_vertices: int,
               samples: int, min_volume: float) -> tuple[tuple, list]:
    """The robot's pieces where CoACD cut one flat face of the mesh into several coplanar pieces.

    A pad tile pressed on such a face meets every piece under it, and MuJoCo's multi-point convex
    contacts give it up to 4 points from each: 8-12 points for one tile across a seam where one
    piece would give 4 (session 20: T-LESS ``op2`` pinches 120-136 pad contacts per held step, the
    physics CPU tails). Here the flat faces of the pieces (facets of at least ``min_face_area_m2``
    whose centroid and corners lie within ``on_surface_m`` of the mesh's surface) are grouped into planes
    (normals within ``coplanar_deg``, offsets within ``coplanar_offset_m``), the largest plane
    first. Every piece of a plane is cut ``slab_m`` behind it into a face slab and the rest (a
    piece on two split faces is cut for both), and the slabs are merged greedily into
    their convex hulls wherever the hull puts no new surface outside the mesh
    (:func:`_merge_adds_nothing` with ``max_outward_m``: a groove, step or gap between two faces
    keeps them apart) and it and the rests behind it have at most ``max_vertices`` vertices
    (MuJoCo's hull cap: above it MuJoCo would collide a smaller polytope). The robot then
    meets one slab per merged face and the pieces' rests behind it: the same surface, the seams
    gone from the face.

    Parameters
    ----------
    hulls : list of (vertices (V, 3), faces (F, 3))
        The part's convex pieces, object frame [m].
    outward : callable
        points (K, 3) -> signed distance to the mesh [m], positive outside.

    Returns
    -------
    table_only : tuple of int
        Indices into ``hulls`` of the pieces the robot stops meeting (their slabs were merged);
        they keep every table contact, the mass and the inertia.
    robot_only : list of (vertices, faces)
        What the robot meets instead: the merged slabs and the rests of those pieces.
    """
    cos = np.cos(np.radians(coplanar_deg))
    faces = []  # (piece, normal, offset, area)
    for i, (v, f) in enumerate(hulls):
        fs = [x for x in _facets(np.asarray(v, float), np.asarray(f, int)) if x[2] >= min_face_area_m2]
        for n, d, a, pts in fs:
            # a face of the mesh: the facet's centroid and every corner on the mesh's surface (a
            # chord facet across a curved surface, e.g. a bottle's, touches it at most in places)
            if np.abs(np.asarray(outward(pts), float)).max() <= on_surface_m:
                faces.append((i, n, d, a))
    planes = []  # [normal, offset, {piece: area}]
    for i, n, d, a in faces:
        for p in planes:
            if n @ p[0] >= cos and abs(d - p[1]) <= coplanar_offset_m:
                p[2][i] = p[2].get(i, 0.0) + a
                break
        else:
            planes.append([n, d, {i: a}])
    planes = sorted((p for p in planes if len(p[2]) > 1), key=lambda p: -sum(p[2].values()))
    # per piece what the robot meets of it besides merged slabs: the piece, less each slab cut off
    # it for a merged face (a corner piece with two split faces is cut for both, larger first)
    core = {}
    merged_slabs = []
    for n, d, area in planes:
        slabs, rests = {}, {}
        for i in sorted(area, key=lambda i: -area[i]):
            pts = core.get(i, np.asarray(hulls[i][0], float))
            s = _clip(pts, n, d - slab_m)
            if len(s) and _piece(s, min_volume) is not None:
                slabs[i] = s
                rests[i] = _clip(pts, -n, -(d - slab_m))
        reaches = {i: _reach_outside(slabs[i], outward, samples) for i in slabs}
        groups = [[i] for i in slabs]
        changed = True
        while changed:
            changed = False
            for a in range(len(groups)):
                for b in range(a + 1, len(groups)):
                    both = groups[a] + groups[b]
                    pts = np.vstack([slabs[i] for i in both])
                    hull = _piece(pts, 0.0)
                    # MuJoCo collides a mesh as the hull of at most max_vertices of its vertices:
                    # a merged slab or a rest above the cap would lose part of the surface there
                    # (a scanned mustard bottle's cut rests reached 79-174 vertices)
                    if hull is None or len(hull[0]) > max_vertices or any(len(rests[i]) > max_vertices for i in both):
                        continue
                    reach = max(reaches[i] for i in both)
                    if _merge_adds_nothing([slabs[i] for i in both], pts, n, d, reach, outward, samples,
                                           max_outward_m):
                        groups[a] = both
                        del groups[b]
                        changed = True
                        break
                if changed:
                    break
        for g in groups:
            if len(g) < 2:
                continue  # a slab merged with nothing stays in its piece
            merged_slabs.append(_piece(np.vstack([slabs[i] for i in g]), 0.0))
            for i in g:
                core[i] = rests[i]
    table_only = tuple(sorted(core))
    robot_only = merged_slabs + [p for p in (_piece(core[i], min_volume) if len(core[i]) else None
                                             for i in table_only) if p is not None]
    return tuple(sorted(table_only)), robot_only
