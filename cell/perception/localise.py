"""Object localisation in one RGB-D frame (paper §4.2: "ICP for object localisation").

Pipeline, every number from ``config/perception.yaml`` (section ``localisation``):

1. deproject the depth (every ``pixel_stride``-th pixel, ``z_min_m < z < z_max_m``), dropping
   pixels of ``exclude_mask`` (e.g. the demonstrator's hand);
2. fit the support plane by RANSAC and keep what stands above it (camera side);
3. cluster the rest with DBSCAN and keep clusters whose size fits the object;
4. per candidate cluster: global registration of the cluster to the model, FPFH features +
   RANSAC on feature matches, then point-to-plane ICP coarse and fine;
5. accept only when the fine fit explains ``min_fitness`` of the cluster's points with an RMSE
   below ``max_rmse_m``. Otherwise a named error: :class:`ObjectNotFound` when no cluster fits
   the object's size, :class:`LocalisationFailed` when none registers well enough.

Registration runs scene -> model (every visible point has a counterpart on the full model, the
reverse is not true), and the result is inverted to ``object2camera``.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass

import numpy as np

from ..transforms import invert_transform
from .errors import InvalidPerceptionInput, LocalisationFailed, ObjectNotFound


@dataclass(frozen=True)
class PlaneConfig:
    voxel_m: float
    distance_m: float
    iterations: int
    keep_above_m: float


@dataclass(frozen=True)
class ClusterConfig:
    voxel_m: float
    eps_m: float
    min_points: int
    min_cluster_points: int
    max_extent_ratio: float
    min_extent_ratio: float
    max_candidates: int


@dataclass(frozen=True)
class GlobalRegistrationConfig:
    """Sizes scale with the object: ``voxel = clip(voxel_per_diameter * diameter, voxel_min_m,
    voxel_max_m)``; radii and the correspondence distance are multiples of that voxel."""

    voxel_per_diameter: float
    voxel_min_m: float
    voxel_max_m: float
    normal_radius_voxels: float
    fpfh_radius_voxels: float
    fpfh_max_nn: int
    max_correspondence_voxels: float
    ransac_n: int
    mutual_filter: bool
    iterations: int
    confidence: float
    edge_length_ratio: float
    attempts: int
    flip_hypotheses: bool
    seed: int


@dataclass(frozen=True)
class IcpConfig:
    coarse_voxel_m: float
    coarse_distance_m: float
    coarse_iterations: int
    fine_voxel_m: float
    fine_distance_m: float
    fine_iterations: int


@dataclass(frozen=True)
class AcceptConfig:
    min_fitness: float
    max_rmse_m: float
    min_points: int


@dataclass(frozen=True)
class LocalisationConfig:
    z_min_m: float
    z_max_m: float
    pixel_stride: int
    plane: PlaneConfig
    cluster: ClusterConfig
    global_registration: GlobalRegistrationConfig
    icp: IcpConfig
    accept: AcceptConfig


def load_localisation_config(path: str = "perception.yaml") -> LocalisationConfig:
    from ..config import load_dataclass

    return load_dataclass(LocalisationConfig, path, "localisation")


@dataclass(frozen=True)
class Localisation:
    """A localised object.

    Attributes
    ----------
    object2camera : ndarray, shape (4, 4)
        Object frame -> camera optical frame [m].
    fitness : float
        Share of the cluster's points within ``icp.fine_distance_m`` of the model after ICP.
    rmse_m : float
        RMS distance of those inlier correspondences [m].
    time_s : float
        Wall time of :func:`localise` [s].
    n_points : int
        Scene points of the accepted cluster (at ``icp.fine_voxel_m``).
    stage_s : dict
        Wall time per stage [s].
    """

    object2camera: np.ndarray
    fitness: float
    rmse_m: float
    time_s: float
    n_points: int
    stage_s: dict

    def to_dict(self) -> dict:
        d = asdict(self)
        d["object2camera"] = self.object2camera.tolist()
        return d


class ModelTemplate:
    """An object model prepared for registration (down-sampled clouds, normals, FPFH), built once
    per object and reused for every frame."""

    def __init__(self, model, cfg: LocalisationConfig):
        import open3d as o3d

        self.name = model.name
        self.cfg = cfg
        pts = np.asarray(model.points, float)
        self.diameter = float(np.linalg.norm(np.ptp(pts, axis=0)))
        full = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
        full.normals = o3d.utility.Vector3dVector(np.asarray(model.normals, float))
        g = cfg.global_registration
        self.voxel = float(np.clip(g.voxel_per_diameter * self.diameter, g.voxel_min_m, g.voxel_max_m))
        self.coarse = full.voxel_down_sample(self.voxel)
        self.coarse.normalize_normals()
        self.fpfh = o3d.pipelines.registration.compute_fpfh_feature(
            self.coarse, o3d.geometry.KDTreeSearchParamHybrid(radius=g.fpfh_radius_voxels * self.voxel,
                                                              max_nn=g.fpfh_max_nn))
        # 180° turns about the principal axes through the centre: the poses a near-symmetric part
        # (a bottle, a clamp) is most often registered in by mistake; each is tried after ICP.
        centre = pts.mean(axis=0)
        _, _, axes = np.linalg.svd(pts - centre, full_matrices=False)
        self.flips = []
        for a in axes:
            r = 2.0 * np.outer(a, a) - np.eye(3)
            f = np.eye(4)
            f[:3, :3] = r
            f[:3, 3] = centre - r @ centre
            self.flips.append(f)
        self.icp_coarse = full.voxel_down_sample(cfg.icp.coarse_voxel_m)
        self.icp_coarse.normalize_normals()
        self.icp_fine = full.voxel_down_sample(cfg.icp.fine_voxel_m)
        self.icp_fine.normalize_normals()


def prepare_model(model, cfg: LocalisationConfig | None = None) -> ModelTemplate:
    """Build the :class:`ModelTemplate` of an :class:`~cell.model.object.ObjectModel`."""
    return ModelTemplate(model, cfg or load_localisation_config())


def localise(frame, model, cfg: LocalisationConfig | None = None,
             exclude_mask: np.ndarray | None = None) -> Localisation:
    """Find ``model`` in ``frame`` and return its pose.

    Parameters
    ----------
    frame : drivers.camera.base.RGBDFrame
        Depth [m] aligned to colour, with intrinsics.
    model : ObjectModel or ModelTemplate
        The object, in its own frame [m]. Pass a :class:`ModelTemplate` to reuse the features.
    exclude_mask : ndarray, shape (H, W), bool, optional
        Pixels to ignore (the demonstrator's hand, the gripper).

    Raises
    ------
    ObjectNotFound
        No support plane, or no cluster above it whose size fits the object.
    LocalisationFailed
        Clusters fit by size, but none registers with ``fitness >= accept.min_fitness`` and
        ``rmse <= accept.max_rmse_m``.
    """
    import open3d as o3d

    t0 = time.perf_counter()
    cfg = cfg or (model.cfg if isinstance(model, ModelTemplate) else load_localisation_config())
    tpl = model if isinstance(model, ModelTemplate) and model.cfg == cfg else ModelTemplate(model, cfg)
    stage: dict[str, float] = {}

    from drivers.camera.base import deproject_depth

    if exclude_mask is not None and exclude_mask.shape != frame.depth.shape:
        raise InvalidPerceptionInput("exclude_mask must have the depth image's shape")
    keep = None if exclude_mask is None else ~exclude_mask
    pts, _ = deproject_depth(frame.depth, frame.intrinsics, stride=cfg.pixel_stride,
                             z_min=cfg.z_min_m, z_max=cfg.z_max_m, mask=keep)
    if len(pts) < cfg.accept.min_points:
        raise ObjectNotFound(f"only {len(pts)} valid depth points in the frame")
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    stage["deproject"] = time.perf_counter() - t0

    t = time.perf_counter()
    above = _remove_support_plane(cloud, cfg.plane)
    stage["plane"] = time.perf_counter() - t

    t = time.perf_counter()
    candidates = _object_clusters(above, tpl.diameter, cfg.cluster)
    stage["cluster"] = time.perf_counter() - t
    if not candidates:
        raise ObjectNotFound(f"no cluster above the support plane fits the size of '{tpl.name}' "
                             f"(diameter {tpl.diameter * 1000:.0f} mm)", diameter_m=tpl.diameter)

    best = None
    for cluster in candidates:
        res = _register(cluster, tpl, cfg, stage)
        if best is None or _better(res, best):
            best = res
        if res[1] >= cfg.accept.min_fitness and res[2] <= cfg.accept.max_rmse_m:
            break
    camera2object, fitness, rmse, n = best
    elapsed = time.perf_counter() - t0
    if fitness < cfg.accept.min_fitness or rmse > cfg.accept.max_rmse_m or n < cfg.accept.min_points:
        raise LocalisationFailed(
            f"'{tpl.name}': best fit has fitness {fitness:.2f} (min {cfg.accept.min_fitness}) and RMSE "
            f"{rmse * 1000:.2f} mm (max {cfg.accept.max_rmse_m * 1000:.2f}) over {n} points",
            fitness=fitness, rmse_m=rmse, n_points=n)
    return Localisation(object2camera=invert_transform(camera2object), fitness=float(fitness),
                        rmse_m=float(rmse), time_s=elapsed, n_points=int(n), stage_s=stage)


def _remove_support_plane(cloud, cfg: PlaneConfig):
    """Points (open3d cloud) more than ``keep_above_m`` above the dominant plane, camera side."""
    import open3d as o3d

    down = cloud.voxel_down_sample(cfg.voxel_m)
    if len(down.points) < 3:
        raise ObjectNotFound("too few points to find a support plane")
    o3d.utility.random.seed(0)
    _, inliers = down.segment_plane(cfg.distance_m, 3, cfg.iterations)
    # Least-squares refit on the inliers: the RANSAC plane through 3 samples tilts by a few mm
    # across a table-sized view, enough to leave table around the object's foot.
    q = np.asarray(down.points)[inliers]
    c = q.mean(axis=0)
    n = np.linalg.svd(q - c, full_matrices=False)[2][2]
    d = -float(n @ c)
    if d < 0:  # orient the normal towards the camera (origin): signed distance of origin is d
        n, d = -n, -d
    p = np.asarray(cloud.points)
    dist = p @ n + d
    return cloud.select_by_index(np.flatnonzero(dist > cfg.keep_above_m))


def _object_clusters(cloud, diameter: float, cfg: ClusterConfig) -> list:
    """DBSCAN clusters whose extent fits an object of ``diameter``, best size match first."""
    down = cloud.voxel_down_sample(cfg.voxel_m)
    if len(down.points) < cfg.min_cluster_points:
        return []
    labels = np.asarray(down.cluster_dbscan(cfg.eps_m, cfg.min_points, print_progress=False))
    pts = np.asarray(cloud.points)
    dpts = np.asarray(down.points)
    out = []
    for k in range(labels.max() + 1 if labels.size else 0):
        cp = dpts[labels == k]
        if len(cp) < cfg.min_cluster_points:
            continue
        ext = float(np.linalg.norm(np.ptp(cp, axis=0)))
        if not (cfg.min_extent_ratio * diameter <= ext <= cfg.max_extent_ratio * diameter):
            continue
        # Take the full-resolution points inside the cluster's padded box, so ICP sees every point.
        lo, hi = cp.min(axis=0) - cfg.eps_m / 2, cp.max(axis=0) + cfg.eps_m / 2
        sel = np.flatnonzero(np.all((pts >= lo) & (pts <= hi), axis=1))
        out.append((abs(np.log(ext / diameter)), len(cp), cloud.select_by_index(sel)))
    out.sort(key=lambda c: (c[0], -c[1]))
    return [c[2] for c in out[:cfg.max_candidates]]


def _register(cluster, tpl: ModelTemplate, cfg: LocalisationConfig, stage: dict):
    """Global + ICP registration of a scene cluster to the model.

    Returns ``(camera2object (4, 4), fitness, rmse_m, n_points)``.
    """
    import open3d as o3d

    reg = o3d.pipelines.registration
    g, icp = cfg.global_registration, cfg.icp
    t = time.perf_counter()
    v = tpl.voxel
    src = cluster.voxel_down_sample(v)
    src.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=g.normal_radius_voxels * v, max_nn=30))
    src.orient_normals_towards_camera_location(np.zeros(3))
    fpfh = reg.compute_fpfh_feature(src, o3d.geometry.KDTreeSearchParamHybrid(radius=g.fpfh_radius_voxels * v,
                                                                              max_nn=g.fpfh_max_nn))
    # Point-to-plane ICP uses the target's normals only (the model's, which are exact).
    fine = cluster.voxel_down_sample(icp.fine_voxel_m)
    coarse = cluster.voxel_down_sample(icp.coarse_voxel_m)
    stage["features"] = stage.get("features", 0.0) + time.perf_counter() - t

    max_corr = g.max_correspondence_voxels * v
    checkers = [reg.CorrespondenceCheckerBasedOnEdgeLength(g.edge_length_ratio),
                reg.CorrespondenceCheckerBasedOnDistance(max_corr)]
    best = None
    for attempt in range(g.attempts):
        t = time.perf_counter()
        o3d.utility.random.seed(g.seed + attempt)
        ransac = reg.registration_ransac_based_on_feature_matching(
            src, tpl.coarse, fpfh, tpl.fpfh, g.mutual_filter, max_corr,
            reg.TransformationEstimationPointToPoint(False), g.ransac_n, checkers,
            reg.RANSACConvergenceCriteria(g.iterations, g.confidence))
        stage["ransac"] = stage.get("ransac", 0.0) + time.perf_counter() - t
        t = time.perf_counter()
        r1 = reg.registration_icp(coarse, tpl.icp_coarse, icp.coarse_distance_m, ransac.transformation,
                                  reg.TransformationEstimationPointToPlane(),
                                  reg.ICPConvergenceCriteria(max_iteration=icp.coarse_iterations))
        start = r1.transformation
        if g.flip_hypotheses:
            # The flipped twins of this pose (camera2object composed with a model flip), scored
            # by a coarse ICP each; the fine ICP refines the winner only.
            for f in tpl.flips:
                rf = reg.registration_icp(coarse, tpl.icp_coarse, icp.coarse_distance_m, f @ r1.transformation,
                                          reg.TransformationEstimationPointToPlane(),
                                          reg.ICPConvergenceCriteria(max_iteration=icp.coarse_iterations))
                if _better((None, rf.fitness, rf.inlier_rmse), (None, r1.fitness, r1.inlier_rmse)):
                    r1, start = rf, rf.transformation
        r2 = reg.registration_icp(fine, tpl.icp_fine, icp.fine_distance_m, start,
                                  reg.TransformationEstimationPointToPlane(),
                                  reg.ICPConvergenceCriteria(relative_fitness=1e-7, relative_rmse=1e-7,
                                                             max_iteration=icp.fine_iterations))
        res = (np.asarray(r2.transformation), float(r2.fitness), float(r2.inlier_rmse), len(fine.points))
        if best is None or _better(res, best):
            best = res
        stage["icp"] = stage.get("icp", 0.0) + time.perf_counter() - t
        if best[1] >= cfg.accept.min_fitness and best[2] <= cfg.accept.max_rmse_m:
            break
    return best


def _better(a, b) -> bool:
    """Is fit ``a`` = (T, fitness, rmse, n) better than ``b``? Fitness first; fitnesses within
    0.002 (a symmetric twin) are decided by the RMSE."""
    if abs(a[1] - b[1]) > 0.002:
        return a[1] > b[1]
    return a[2] < b[2]
