"""Seeded cluttered RGB-D scenes: 3-8 known meshes dropped on a table, seen by a noisy sensor.

A scene is fully determined by its seed and ``config/clutter.yaml``; nothing is stored. Each scene:

- draws ``min_objects``-``max_objects`` distinct meshes from ``scene.objects`` (the shared YCB,
  T-LESS and industrial meshes), each resting on one of its largest hull facets with a random yaw,
  dropped within a disc of the table origin whose radius grows with the count; footprints (circles)
  may overlap by ``1 - footprint_overlap`` so parts touch and hide each other;
- puts a 640x480 camera at a random distance, tilt and azimuth, looking at the table origin;
- ray-casts the exact depth, labels and normals (open3d), the colour from the mesh's vertex
  colours where it has them, else a seeded albedo (a share of them dark);
- applies the sensor model: the stereo error growing with z² and the edge dropout of the sim
  camera (:func:`drivers.camera.sim.apply_depth_noise`), missing depth on dark and on grazing
  surfaces, and a constant depth bias of a few mm.

The ground truth per object is its ``object2camera`` and its *visible fraction*: pixels where it
is seen in the scene / pixels it covers rendered alone (occlusion = 1 - visible fraction).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import numpy as np

from cell.config import load_dataclass
from drivers.camera.base import Intrinsics
from drivers.camera.config import DepthNoiseConfig


@dataclass(frozen=True)
class SceneLayoutConfig:
    objects: tuple[str, ...]
    min_objects: int
    max_objects: int
    table_size_m: float
    region_radius_m: tuple[float, float]
    footprint_cell_m: float
    place_attempts: int
    candidates: int
    positions_per_orientation: int
    stack_share: float
    max_face_down: int


@dataclass(frozen=True)
class ClutterCameraConfig:
    intrinsics: Intrinsics
    distance_m: tuple[float, float]
    tilt_rad: tuple[float, float]
    look_jitter_m: float


@dataclass(frozen=True)
class SensorConfig:
    """Sensor model on top of the sim camera's :class:`~drivers.camera.config.DepthNoiseConfig`."""

    noise: DepthNoiseConfig
    bias_m: float
    dark_value: int
    dark_dropout: float
    grazing_rad: float
    grazing_dropout: float
    dark_share: float


@dataclass(frozen=True)
class ClutterBenchConfig:
    report_seeds: tuple[int, int]
    tune_seeds: tuple[int, int]
    occlusion_bins: tuple[float, ...]
    max_targets_per_scene: int
    min_visible_fraction: float
    add_threshold: float
    mode: str                      # 'scene': the asked parts of a scene at once (localise_scene); 'part': one by one;
                                   # 'exclusive': one by one, then no two answers claiming the same pixels (localise_exclusive)
    sweep_min_confidences: tuple[float, ...]     # --diagnose replays the decision at each of these ...
    sweep_max_unknown_shares: tuple[float, ...]  # ... x each of these (the operating point's choice)


@dataclass(frozen=True)
class ClutterConfig:
    scene: SceneLayoutConfig
    camera: ClutterCameraConfig
    sensor: SensorConfig
    bench: ClutterBenchConfig


def load_clutter_config(path: str | Path) -> ClutterConfig:
    """Load a clutter file (``config/clutter.yaml``)."""

    return load_dataclass(ClutterConfig, path)


@dataclass
class SceneObject:
    """Ground truth of one object of a generated scene.

    Attributes
    ----------
    name : str
        ``set/mesh`` as in ``scene.objects``.
    object2camera : ndarray, shape (4, 4)
    visible_fraction : float
        Seen pixels / pixels covered when rendered alone (0..1).
    pixels : int
        Pixels where the object is seen.
    color : ndarray, shape (3,), uint8
    """

    name: str
    object2camera: np.ndarray
    visible_fraction: float
    pixels: int
    color: np.ndarray

    @property
    def occlusion(self) -> float:
        return 1.0 - self.visible_fraction


@dataclass
class ClutterScene:
    """A generated scene: the frame the sensor delivers and its ground truth.

    Attributes
    ----------
    frame : drivers.camera.base.RGBDFrame
    objects : list of SceneObject
    camera2base : ndarray, shape (4, 4)
        Camera optical frame -> table frame (table top z = 0).
    depth_true : ndarray, shape (H, W)
        Exact depth [m], 0 where nothing is hit.
    labels : ndarray, shape (H, W), int
        -1 nothing, 0 table, ``k + 1`` object k.
    seed : int
    bias_m : float
        The depth bias of this scene [m].
    """

    frame: object
    objects: list
    camera2base: np.ndarray
    depth_true: np.ndarray
    labels: np.ndarray
    seed: int
    bias_m: float
    table_in_camera: tuple = field(default=None)


def objects_root() -> Path:
    """``../shared/data/objects`` (``CELL_SHARED`` overrides ``../shared``)."""
    import os

    return Path(os.environ.get("CELL_SHARED", Path(__file__).resolve().parents[3] / "shared")) / "data" / "objects"


@lru_cache(maxsize=64)
def load_mesh(name: str):
    """The trimesh of ``set/mesh`` under :func:`objects_root` (cached)."""
    import trimesh

    return trimesh.load(objects_root() / f"{name}.ply", force="mesh", process=False)


def _look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """``camera2base`` (4, 4) of an optical frame (z forward, y down) at ``eye`` looking at
    ``target``, its x axis parallel to the table."""
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    t = np.eye(4)
    t[:3, 0], t[:3, 1], t[:3, 2], t[:3, 3] = x, y, z, eye
    return t


def _mesh_colors(mesh, rng: np.random.Generator, dark: bool) -> tuple[np.ndarray | None, np.ndarray]:
    """(per-vertex RGB (V, 3) or None, a flat RGB (3,)): the mesh's own colours when it has them."""
    vc = None
    if getattr(mesh.visual, "kind", None) == "vertex":
        vc = np.asarray(mesh.visual.vertex_colors)[:, :3].astype(float)
    if dark:
        flat = rng.uniform(10, 40, 3)
    else:
        hue = rng.uniform(0, 1)
        flat = 255 * np.clip(np.abs((hue * 6 + np.array([0, 4, 2])) % 6 - 3) - 1, 0, 1) * rng.uniform(0.45, 1.0)
        flat = np.maximum(flat, 50)
    return vc, flat


def _footprint(mesh, object2base: np.ndarray, cell: float) -> tuple[np.ndarray, tuple[int, int]]:
    """The mesh's shadow on the table as a boolean grid of ``cell``-sized squares, and the grid
    index of its first row / column (the grid of the table frame, origin at index 0)."""
    from scipy import ndimage

    v = mesh.vertices @ object2base[:3, :3].T + object2base[:3, 3]
    ij = np.floor(v[:, :2] / cell).astype(int)
    lo = ij.min(axis=0)
    ij -= lo
    grid = np.zeros(ij.max(axis=0) + 1, bool)
    grid[ij[:, 0], ij[:, 1]] = True
    grid = ndimage.binary_fill_holes(ndimage.binary_closing(grid, iterations=2, border_value=0))
    return ndimage.binary_dilation(grid), (int(lo[0]), int(lo[1]))


def generate_scene(seed: int, cfg: ClutterConfig, objects: list[str] | None = None) -> ClutterScene:
    """Generate the scene of ``seed`` (same seed and config: same scene, bit for bit).

    Parameters
    ----------
    objects : list of str, optional
        Meshes to place (``set/mesh``, repeats allowed: a bin of identical parts); default a random
        draw of ``min_objects``-``max_objects`` distinct meshes of ``scene.objects``.
    """
    import open3d as o3d

    from drivers.camera.base import RGBDFrame
    from drivers.camera.sim import apply_depth_noise, resting_pose

    sc, cc, sn = cfg.scene, cfg.camera, cfg.sensor
    rng = np.random.default_rng(seed)
    if objects is None:
        n = int(rng.integers(sc.min_objects, sc.max_objects + 1))
        objects = [sc.objects[i] for i in rng.choice(len(sc.objects), n, replace=False)]
    n = len(objects)
    frac = (n - sc.min_objects) / max(1, sc.max_objects - sc.min_objects)
    region = sc.region_radius_m[0] + np.clip(frac, 0, 1) * (sc.region_radius_m[1] - sc.region_radius_m[0])

    # --- layout: rest each mesh on a facet; footprints rasterised on the table must not overlap,
    # except for a part dropped on top of others (``stack_share``), which rests on the highest
    # point under its footprint. Of ``candidates`` free positions the one nearest the centre wins,
    # which packs the parts so that they hide each other.
    cell = sc.footprint_cell_m
    half = int(np.ceil(sc.table_size_m / 2 / cell))
    height = np.zeros((2 * half, 2 * half))
    placed = []  # (name, mesh, object2base)
    for name in objects:
        mesh = load_mesh(name)
        stack = bool(placed) and rng.uniform() < sc.stack_share
        best = None
        tries = 0
        for attempt in range(sc.place_attempts):
            if attempt % sc.positions_per_orientation == 0:
                pose = resting_pose(mesh, rng.uniform(-np.pi, np.pi), (0.0, 0.0),
                                    face_down=int(rng.integers(0, sc.max_face_down + 1)))
                fp, (i0, j0) = _footprint(mesh, pose, cell)
            ang = rng.uniform(-np.pi, np.pi)
            rad = region * np.sqrt(rng.uniform())
            di, dj = np.round(rad * np.array([np.cos(ang), np.sin(ang)]) / cell).astype(int)
            a, b = i0 + di + half, j0 + dj + half
            if a < 0 or b < 0 or a + fp.shape[0] > height.shape[0] or b + fp.shape[1] > height.shape[1]:
                continue
            under = height[a:a + fp.shape[0], b:b + fp.shape[1]][fp]
            if stack != bool((under > 0).any()):
                continue
            tries += 1
            if best is None or rad < best[0]:
                best = (rad, pose, fp, a, b, di, dj, float(under.max()))
            if tries >= sc.candidates:
                break
        if best is None:
            continue
        _, pose, fp, a, b, di, dj, lift = best
        pose = pose.copy()
        pose[:3, 3] += np.array([di * cell, dj * cell, lift])
        v = mesh.vertices @ pose[:3, :3].T + pose[:3, 3]
        win = height[a:a + fp.shape[0], b:b + fp.shape[1]]
        win[fp] = np.maximum(win[fp], float(v[:, 2].max()))
        placed.append((name, mesh, pose))

    # --- camera ---------------------------------------------------------------------------------
    dist = rng.uniform(*cc.distance_m)
    tilt, azim = rng.uniform(*cc.tilt_rad), rng.uniform(-np.pi, np.pi)
    target = np.r_[rng.uniform(-cc.look_jitter_m, cc.look_jitter_m, 2), 0.0]
    eye = target + dist * np.array([np.sin(tilt) * np.cos(azim), np.sin(tilt) * np.sin(azim), np.cos(tilt)])
    camera2base = _look_at(eye, target)
    base2camera = np.linalg.inv(camera2base)
    intr = cc.intrinsics

    # --- ray casting ------------------------------------------------------------------------------
    h, w = intr.height, intr.width
    vv, uu = np.mgrid[0:h, 0:w].astype(np.float32)
    dirs = np.stack([(uu - intr.cx) / intr.fx, (vv - intr.cy) / intr.fy, np.ones_like(uu)], axis=-1)
    rays = o3d.core.Tensor(np.concatenate([np.zeros_like(dirs), dirs], axis=-1).astype(np.float32))

    def to_cam(vertices, o2b):
        t = base2camera @ o2b
        return (np.asarray(vertices) @ t[:3, :3].T + t[:3, 3]).astype(np.float32)

    import trimesh

    s = sc.table_size_m
    table = trimesh.creation.box(bounds=[[-s / 2, -s / 2, -0.02], [s / 2, s / 2, 0.0]])
    rc = o3d.t.geometry.RaycastingScene()
    ids = [rc.add_triangles(o3d.core.Tensor(to_cam(table.vertices, np.eye(4))),
                            o3d.core.Tensor(np.asarray(table.faces, np.uint32)))]
    for _, mesh, pose in placed:
        ids.append(rc.add_triangles(o3d.core.Tensor(to_cam(mesh.vertices, pose)),
                                    o3d.core.Tensor(np.asarray(mesh.faces, np.uint32))))
    ans = rc.cast_rays(rays)
    t_hit = ans["t_hit"].numpy()
    hit = np.isfinite(t_hit)
    depth_true = np.where(hit, t_hit, 0.0).astype(np.float32)
    lut = np.full(max(ids) + 2, -1, np.int64)
    lut[ids] = np.arange(len(ids))
    gid = ans["geometry_ids"].numpy().astype(np.int64)
    labels = np.where(hit, lut[np.where(hit, gid, len(lut) - 1)], -1)
    prim = ans["primitive_ids"].numpy().astype(np.int64)
    uvw = ans["primitive_uvs"].numpy()
    nrm = ans["primitive_normals"].numpy()
    view = dirs / np.linalg.norm(dirs, axis=-1, keepdims=True)
    cos_view = np.abs(np.sum(nrm * view, axis=-1))

    # --- colour -----------------------------------------------------------------------------------
    albedo = np.zeros((h, w, 3))
    albedo[labels == 0] = (150, 140, 125)
    colors = []
    for k, (_, mesh, _) in enumerate(placed):
        vc, flat = _mesh_colors(mesh, rng, rng.uniform() < sn.dark_share)
        colors.append(flat.astype(np.uint8))
        sel = labels == k + 1
        if vc is not None:
            f = np.asarray(mesh.faces)[prim[sel]]
            a, b = uvw[sel, 0:1], uvw[sel, 1:2]
            albedo[sel] = vc[f[:, 0]] * (1 - a - b) + vc[f[:, 1]] * a + vc[f[:, 2]] * b
        else:
            albedo[sel] = flat
    color = np.clip(albedo * (0.35 + 0.65 * cos_view[..., None]), 0, 255).astype(np.uint8)

    # --- sensor model -----------------------------------------------------------------------------
    depth = apply_depth_noise(depth_true, sn.noise, intr.depth_scale, rng)
    dark = albedo.max(axis=-1) < sn.dark_value
    grazing = np.arccos(np.clip(cos_view, 0, 1)) > sn.grazing_rad
    drop = (dark & (rng.random((h, w)) < sn.dark_dropout)) | (grazing & (rng.random((h, w)) < sn.grazing_dropout))
    bias = float(rng.uniform(-sn.bias_m, sn.bias_m))
    depth = np.where((depth > 0) & ~drop, depth + bias, 0.0).astype(np.float32)
    frame = RGBDFrame(color=color, depth=depth, intrinsics=intr, timestamp_s=0.0, index=seed)

    # --- ground truth: pose and visible fraction (pixels seen / pixels covered alone) -----------
    gt = []
    for k, (name, mesh, pose) in enumerate(placed):
        alone = o3d.t.geometry.RaycastingScene()
        alone.add_triangles(o3d.core.Tensor(to_cam(mesh.vertices, pose)),
                            o3d.core.Tensor(np.asarray(mesh.faces, np.uint32)))
        full = int(np.isfinite(alone.cast_rays(rays)["t_hit"].numpy()).sum())
        seen = int((labels == k + 1).sum())
        gt.append(SceneObject(name, base2camera @ pose, seen / full if full else 0.0, seen, colors[k]))
    # table plane z = 0 in the camera frame, normal towards the camera
    n_cam = base2camera[:3, :3] @ np.array([0.0, 0.0, 1.0])
    off = -float(n_cam @ base2camera[:3, 3])
    return ClutterScene(frame, gt, camera2base, depth_true, labels, seed, bias, (n_cam, off))
