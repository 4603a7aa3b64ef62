"""``sim`` backend: RGB-D renders of meshes on a table with a D435-like depth noise model.

Rendering is exact ray casting (open3d ``RaycastingScene``) on the configured pinhole grid, in the
camera frame; the table is the base frame's ``z = 0`` plane, seen through ``camera2base``. The
noise model (:class:`~drivers.camera.config.DepthNoiseConfig`) adds the stereo error that grows
with z², quantises to the depth unit, and drops pixels at depth edges and at random.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from drivers.transforms import invert_transform, make_transform, rotation_from_rotvec

from .base import Camera, Intrinsics, RGBDFrame
from .config import DepthNoiseConfig, SimCameraConfig

TABLE_ID = 0


@dataclass
class SimObject:
    """A rigid mesh in the scene.

    Attributes
    ----------
    mesh : trimesh.Trimesh
        In its own frame [m].
    object2base : ndarray, shape (4, 4)
    color : tuple of 3 int
        RGB albedo.
    """

    mesh: object
    object2base: np.ndarray
    color: tuple = (200, 60, 40)
    name: str = ""


@dataclass
class SimScene:
    """What the sim camera sees: objects standing on the table (base ``z = 0``)."""

    objects: list = field(default_factory=list)
    table_color: tuple = (150, 140, 125)


@dataclass(frozen=True)
class SimRender:
    """A rendered frame with its ground truth.

    Attributes
    ----------
    frame : RGBDFrame
        Noisy, quantised depth as the camera would deliver it.
    depth_true : ndarray, shape (H, W)
        Noise-free depth [m] (0 where a ray hits nothing).
    labels : ndarray, shape (H, W), int
        -1 nothing, 0 table, ``k + 1`` the k-th scene object.
    """

    frame: RGBDFrame
    depth_true: np.ndarray
    labels: np.ndarray


class SimCamera(Camera):
    """Renders a :class:`SimScene` on every ``read()``; each read draws fresh noise."""

    def __init__(self, cfg: SimCameraConfig, camera2base: np.ndarray, scene: SimScene):
        super().__init__(camera2base)
        self.cfg = cfg
        self.scene = scene
        self._rng = np.random.default_rng(cfg.seed)
        self._index = 0
        self._grid: _RayGrid | None = None  # the pixel rays, built on the first render

    @property
    def intrinsics(self) -> Intrinsics:
        return self.cfg.intrinsics

    def _read(self) -> RGBDFrame:
        r = self.render(self.scene, self._rng)
        self._index += 1
        return r.frame

    def render(self, scene: SimScene, rng: np.random.Generator | None = None, noise: bool = True) -> SimRender:
        """Ray-cast ``scene`` and apply the depth noise model (``noise=False``: exact depth)."""
        import open3d as o3d

        intr = self.intrinsics
        base2camera = invert_transform(self.camera2base)
        rc = o3d.t.geometry.RaycastingScene()
        colors = [np.array(scene.table_color, float)]
        s = self.cfg.table_size_m
        table = _box_mesh(np.array([-s / 2, -s / 2, -0.02]), np.array([s / 2, s / 2, 0.0]))
        ids = [_add(rc, table[0], table[1], base2camera)]
        for obj in scene.objects:
            ids.append(_add(rc, np.asarray(obj.mesh.vertices), np.asarray(obj.mesh.faces),
                            base2camera @ np.asarray(obj.object2base, float)))
            colors.append(np.array(obj.color, float))
        grid = self._grid if self._grid is not None and self._grid.intrinsics == intr else _RayGrid.of(intr)
        self._grid = grid
        ans = rc.cast_rays(grid.rays)
        # Directions have unit z, so the ray parameter is the depth along the optical axis.
        t = ans["t_hit"].numpy()
        gid = ans["geometry_ids"].numpy().astype(np.int64)
        hit = np.isfinite(t)
        depth_true = np.where(hit, t, 0.0).astype(np.float32)
        lut = np.full(max(ids) + 2, -1, np.int64)
        lut[ids] = np.arange(len(ids))
        labels = np.where(hit, lut[np.where(hit, gid, len(lut) - 1)], -1)
        nrm = ans["primitive_normals"].numpy()
        shade = np.clip(np.abs(np.sum(nrm * grid.view, axis=-1)), 0.0, 1.0)
        color = _shaded(labels, shade, colors)
        depth = apply_depth_noise(depth_true, self.cfg.noise, self.cfg.intrinsics.depth_scale,
                                  rng if rng is not None else self._rng) if noise else depth_true.copy()
        frame = RGBDFrame(color=color, depth=depth, intrinsics=intr, timestamp_s=self._index / 30.0,
                          index=self._index)
        return SimRender(frame=frame, depth_true=depth_true, labels=labels)

    def object2camera(self, obj: SimObject) -> np.ndarray:
        """Ground-truth pose (4, 4) of a scene object in the camera frame."""
        return invert_transform(self.camera2base) @ np.asarray(obj.object2base, float)


@dataclass(frozen=True)
class _RayGrid:
    """The camera's pixel rays, the same for every render of one set of intrinsics: built once
    per camera instead of per frame (~0.1 s of a 1280x720 render's ~0.8 s CPU).

    Attributes
    ----------
    intrinsics : Intrinsics
    rays : open3d.core.Tensor, shape (H, W, 6), float32
        Origin (the camera centre, 0) and direction of each pixel's ray, unit z.
    view : ndarray, shape (H, W, 3), float32
        The unit viewing direction of each pixel.
    """

    intrinsics: Intrinsics
    rays: object
    view: np.ndarray

    @staticmethod
    def of(intr: Intrinsics) -> "_RayGrid":
        import open3d as o3d

        vv, uu = np.mgrid[0:intr.height, 0:intr.width].astype(np.float32)
        dirs = np.stack([(uu - intr.cx) / intr.fx, (vv - intr.cy) / intr.fy, np.ones_like(uu)], axis=-1)
        rays = np.concatenate([np.zeros_like(dirs), dirs], axis=-1).astype(np.float32)
        view = dirs / np.linalg.norm(dirs, axis=-1, keepdims=True)
        view.flags.writeable = False
        return _RayGrid(intr, o3d.core.Tensor(rays), view)


def _shaded(labels: np.ndarray, shade: np.ndarray, colors: list) -> np.ndarray:
    """The colour image (H, W, 3) uint8: each label's albedo (``colors[label]``, RGB) times
    ``0.35 + 0.65 * shade``, black where nothing was hit (``labels == -1``). Computed label by
    label on its own pixels (the same arithmetic per pixel as on the whole image, ~3x less work:
    most pixels are the table)."""
    color = np.zeros((*labels.shape, 3), np.uint8)
    for k, rgb in enumerate(colors):
        m = labels == k
        if m.any():
            lit = np.asarray(rgb, float) * (0.35 + 0.65 * shade[m][:, None])
            color[m] = np.clip(lit, 0, 255).astype(np.uint8)
    return color


def apply_depth_noise(depth: np.ndarray, cfg: DepthNoiseConfig, depth_scale: float,
                      rng: np.random.Generator) -> np.ndarray:
    """D435-like noise on an exact depth image (H, W) [m]; returns a new image, 0 = invalid."""
    z = depth.astype(np.float64)
    valid = z > 0
    sigma = z**2 * cfg.subpixel_rms_px / (cfg.depth_focal_px * cfg.baseline_m)
    noisy = z + rng.standard_normal(z.shape) * sigma
    noisy = np.round(noisy * depth_scale) / depth_scale
    # a depth edge between two neighbours marks both pixels: each pair's |difference| is taken
    # once (it is the same number seen from either side; an image border has no neighbour)
    zi = np.where(valid, z, np.inf)
    jump = np.zeros(z.shape, bool)
    with np.errstate(invalid="ignore"):  # inf - inf between two invalid pixels: no edge
        across = np.abs(zi[:, 1:] - zi[:, :-1]) > cfg.edge_jump_m
        jump[:, 1:] |= across
        jump[:, :-1] |= across
        down = np.abs(zi[1:, :] - zi[:-1, :]) > cfg.edge_jump_m
        jump[1:, :] |= down
        jump[:-1, :] |= down
    drop = (jump & (rng.random(z.shape) < cfg.edge_dropout_prob)) | (rng.random(z.shape) < cfg.random_dropout)
    keep = valid & ~drop & (noisy >= cfg.min_z_m) & (noisy <= cfg.max_z_m)
    return np.where(keep, noisy, 0.0).astype(np.float32)


def _add(rc, vertices: np.ndarray, faces: np.ndarray, to_camera: np.ndarray) -> int:
    import open3d as o3d

    v = vertices @ to_camera[:3, :3].T + to_camera[:3, 3]
    return rc.add_triangles(o3d.core.Tensor(v.astype(np.float32)), o3d.core.Tensor(faces.astype(np.uint32)))


def _box_mesh(lo: np.ndarray, hi: np.ndarray):
    """Axis-aligned box between corners lo and hi (3,): vertices (8, 3), faces (12, 3)."""
    import trimesh

    box = trimesh.creation.box(bounds=np.stack([lo, hi]))
    return np.asarray(box.vertices), np.asarray(box.faces)


def resting_pose(mesh, yaw: float, xy=(0.0, 0.0), face_down: int = 0) -> np.ndarray:
    """``object2base`` of ``mesh`` resting on the table on one of its stable faces.

    Parameters
    ----------
    face_down : int
        Which support facet of the convex hull lies on the table, largest facet first (wraps
        around after the six largest).
    yaw : float
        Rotation about the table normal [rad].
    """
    t = np.eye(4)
    t[:3, :3] = _rotation_taking(_support_normals(mesh)[face_down % 6], np.array([0.0, 0.0, -1.0]))
    lowest = float((mesh.vertices @ t[:3, :3].T + t[:3, 3])[:, 2].min())
    t[2, 3] -= lowest
    return make_transform(rotation_from_rotvec(np.array([0, 0, yaw])), np.array([xy[0], xy[1], 0.0])) @ t


def _support_normals(mesh) -> np.ndarray:
    """Outward normals (6, 3) of the six largest facets of the convex hull (most stable first).

    Facets are hull faces grouped by a rounded normal: a cheap stand-in for a stable-pose search.
    """
    hull = mesh.convex_hull
    keys = np.round(hull.face_normals / 0.05).astype(np.int64)
    _, inv = np.unique(keys, axis=0, return_inverse=True)
    inv = inv.ravel()
    area = np.bincount(inv, weights=hull.area_faces)
    nsum = np.stack([np.bincount(inv, weights=hull.face_normals[:, k] * hull.area_faces) for k in range(3)], 1)
    order = np.argsort(-area)
    normals = nsum[order] / np.linalg.norm(nsum[order], axis=1, keepdims=True)
    while len(normals) < 6:
        normals = np.concatenate([normals, normals])
    return normals[:6]


def _rotation_taking(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Smallest rotation (3, 3) taking unit vector ``a`` onto unit vector ``b``."""
    axis = np.cross(a, b)
    s, c = np.linalg.norm(axis), float(np.dot(a, b))
    if s < 1e-9:
        if c > 0:
            return np.eye(3)
        perp = np.cross(a, [1.0, 0, 0]) if abs(a[0]) < 0.9 else np.cross(a, [0, 1.0, 0])
        return rotation_from_rotvec(np.pi * perp / np.linalg.norm(perp))
    return rotation_from_rotvec(axis / s * np.arctan2(s, c))
