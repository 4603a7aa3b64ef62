"""Object localisation in one RGB-D frame (paper §4.2: "ICP for object localisation").

Pipeline, every number from ``config/perception.yaml`` (section ``localisation``):

1. deproject the depth (every ``pixel_stride``-th pixel, ``z_min_m < z < z_max_m``), dropping
   pixels of ``exclude_mask`` (e.g. the demonstrator's hand);
2. fit the support plane by RANSAC and keep what stands above it (camera side);
3. cluster the rest with DBSCAN and keep clusters (or groups of neighbouring fragments) whose
   size fits the object;
4. per candidate: global registration of the cluster to the model, FPFH features + RANSAC on
   feature matches, point-to-plane ICP coarse, the pose's flipped twins, ICP fine;
5. accept only when the fine fit explains ``min_fitness`` of the cluster's points with an RMSE
   below ``max_rmse_m`` and the depth image agrees with the model at that pose
   (:func:`depth_agreement`). Otherwise a named error: :class:`ObjectNotFound` when no cluster
   fits the object's size, :class:`LocalisationFailed` when none registers well enough.

Registration runs scene -> model (every visible point has a counterpart on the full model, the
reverse is not true), and the result is inverted to ``object2camera``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..config import ConfigPath, load_dataclass
from ..model.object import ObjectModel
from ..transforms import invert_transform, make_transform, skew
from .errors import InvalidPerceptionInput, LocalisationFailed, ObjectNotFound


@dataclass(frozen=True)
class PlaneConfig:
    max_points: int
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
    voxel_max_m)``; radii and the correspondence distance are multiples of that voxel.

    ``flip_hypotheses``: after the coarse ICP, the pose's flipped twins (180° turns, see
    :class:`ModelTemplate` ``flips``) are each scored after a short ICP; ``quarter_turns`` adds the
    ±90° turns about the same six axes (``ModelTemplate.quarter_turns``): a box-like part seen on
    two or three faces registers as often a quarter turn off as a half turn (session 21).
    The quarter turns are tried only when the best of the pose and its flips scores below
    ``accept.early_fitness * accept.early_agreement``; the best turn is refined by the fine ICP
    beside the flips' winner, the better fine fit is kept, and a kept turn does not end the
    RANSAC attempts early.
    """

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
    quarter_turns: bool
    seed: int


@dataclass(frozen=True)
class IcpConfig:
    coarse_voxel_m: float       # model cloud of the coarse stages (scene: the FPFH cloud)
    coarse_distance_m: float
    coarse_iterations: int
    flip_iterations: int
    fine_voxel_m: float
    fine_distance_m: float
    fine_iterations: int
    fine_max_points: int


@dataclass(frozen=True)
class AcceptConfig:
    min_fitness: float
    max_rmse_m: float
    min_points: int
    min_agreement: float
    early_fitness: float
    early_agreement: float
    agreement_tolerance_m: float
    agreement_bin_px: int
    agreement_points: int


@dataclass(frozen=True)
class AxisTurnConfig:
    """``localisation.axis_turns``: the turn search about a near-revolute axis (a mug's body).

    A part rotationally symmetric about an axis except for a feature (a handle) fits the visible
    body equally well at any turn about that axis; ICP from a guess turned away from the truth
    stays there with a high fitness. After a fit that is not convincing (rejected, or fitness
    below ``search_below_fitness`` or depth agreement below ``search_below_agreement``), the
    part localiser (:class:`cell.perception.part_localiser.PartLocaliser`) scores the pose
    turned by each of ``turns_deg`` about the axis without moving it (fitness of the fit's own
    scene points x depth agreement), re-runs its ICP from the ``refine_best`` best turns and
    keeps the fit whose fitness x agreement is best (the feature's visible points and the free
    space around it decide).

    Attributes
    ----------
    enabled : bool
    turns_deg : list of float
        Turns tried about the axis [deg].
    fit_turns_deg : list of float
        Turns the axis is fitted with (:func:`cell.perception.symmetry.near_revolute_axis`) [deg].
    inlier_m : float
        A turned model point within this of the surface is on the revolute body [m].
    min_share : float
        The axis is searched when at least this share of the model is revolute about it (worst
        of ``turns_deg``) ...
    max_share : float
        ... and less than this share lies within ``3 * inlier_m`` (a feature stands off: a can,
        fully revolute, is not searched: its turns cannot be told apart).
    samples : int
        Model points of the axis fit.
    fit_iterations : int
        Simplex steps per start of the axis fit.
    refine_starts : int
        Starts of the axis fit refined (of the 3 frame axes + 3 principal axes).
    min_gain : float
        A turn replaces the fit only when its fitness x agreement is higher by this.
    search_below_fitness : float
        An accepted fit with at least this fast-path fitness ...
    search_below_agreement : float
        ... and at least this depth agreement is kept as it is (no turn is tried).
    search_min_fitness : float
        A fit below this fast-path fitness is not on the part's body: no turn is tried (the
        global fallback decides).
    refine_best : int
        Turns re-fitted by ICP, the best by their unmoved score.
    screen_distance_m : float
        Correspondence distance of the unmoved score's fitness [m].
    screen_points : int
        Scene points and depth-agreement check points of the unmoved score (even subsamples).
    cache_dir : str
        The axis fit's on-disk cache, one file per model ("" disables it).
    """

    enabled: bool
    turns_deg: list[float]
    fit_turns_deg: list[float]
    inlier_m: float
    min_share: float
    max_share: float
    samples: int
    fit_iterations: int
    refine_starts: int
    min_gain: float
    search_below_fitness: float
    search_below_agreement: float
    search_min_fitness: float
    refine_best: int
    screen_distance_m: float
    screen_points: int
    cache_dir: ConfigPath

    @property
    def cache_path(self) -> Path | None:
        """Absolute cache directory, or None when caching is off."""
        return Path(self.cache_dir) if self.cache_dir else None


@dataclass(frozen=True)
class FlipSearchConfig:
    """``localisation.flip_search``: a rejected fit on the part's body, retried from its flipped
    twins (the template's 180° turns about the object axes through the box centre and the
    principal axes through the centroid, :class:`ModelTemplate` ``flips``).

    ICP from a guess (the fast path's, or the global registration's pose it confirms) can settle
    in a near-twin of the part's pose, a few mm off the surface in places: fitness 0.90-0.96, below
    the fast path's acceptance, while a flipped twin of that pose fits with fitness ~1 (pick bench
    tune seed 7, ``010_potted_meat_can``: the global pose accepted at fitness 0.933, its fast-path
    confirmation 0.949, refused; two of its six flips refined to 0.998 / 0.1 mm of the truth). The
    part localiser (:class:`cell.perception.part_localiser.PartLocaliser`) refines each flip of such
    a fit by the fast path's ICP and keeps the one that passes the fast path's acceptance with the
    highest fitness x depth agreement.

    Attributes
    ----------
    enabled : bool
    min_fitness : float
        Only a rejected fit with at least this fast-path fitness is retried (it lies on the
        part's body; a fit far off it is left to the global fallback).
    """

    enabled: bool
    min_fitness: float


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
    axis_turns: AxisTurnConfig
    flip_search: FlipSearchConfig


def load_localisation_config(path: str | Path) -> LocalisationConfig:
    """Section ``localisation`` of a perception file (``config/perception.yaml``)."""

    return load_dataclass(LocalisationConfig, path, "localisation")


@dataclass
class Localisation:
    """A localised object: the one pose result of the cell, from :func:`localise`, the part
    localiser (``method``, ``fast``, the clutter fields) and the pipeline's localise stage (the
    part's ``object_id``, ``model`` and the ``camera2base`` it was seen with).

    Attributes
    ----------
    object2camera : ndarray, shape (4, 4)
        Object frame -> camera optical frame [m].
    fitness : float
        Share of the cluster's points within ``icp.fine_distance_m`` of the model after ICP.
    rmse_m : float
        RMS distance of those inlier correspondences [m].
    n_points : int
        Scene points of the accepted cluster (at ``icp.fine_voxel_m``).
    agreement : float
        Render-and-compare check: of the model points the camera should see at this pose (facing
        it, in front of the rest of the model) where the depth image has a measurement that is
        not in front of them (an occluder), the share whose measured depth matches. A pose that
        puts surface where the camera sees through scores low. NaN when not checked.
    stage_ms : dict
        Wall time per stage [ms].
    time_s : float
        Wall time of the whole localisation [s] (NaN when not measured).
    method : str
        How it was found: "fast" (ICP from a guess), "global" (registration), "given" (a pose
        handed in, not measured), "" for :func:`localise` itself.
    fast : dict or None
        The part localiser's fast-path attempts and the fits it rejected.
    score, visible_fraction, confidence : float
        The clutter fallback's match quality (NaN otherwise).
    instances : int
        Instances of the part the clutter fallback saw (1 otherwise).
    object_id : str
        The part (the pipeline's stage result).
    camera2base : ndarray, shape (4, 4), or None
        Camera optical frame -> robot base [m] the pose was seen with.
    model : ObjectModel or None
        The part's model (stage-private).
    detail : dict
        Further JSON-ready facts for the job result.
    """

    object2camera: np.ndarray
    fitness: float
    rmse_m: float
    n_points: int
    agreement: float = float("nan")
    stage_ms: dict = field(default_factory=dict)
    time_s: float = float("nan")
    method: str = ""
    fast: dict | None = None
    score: float = float("nan")
    visible_fraction: float = float("nan")
    confidence: float = float("nan")
    instances: int = 1
    object_id: str = ""
    camera2base: np.ndarray | None = None
    model: ObjectModel | None = field(default=None, repr=False)
    detail: dict = field(default_factory=dict)

    @classmethod
    def in_base(cls, object_id: str, object2base: np.ndarray, rmse_m: float, n_points: int,
                model: ObjectModel | None = None, camera2base: np.ndarray | None = None,
                fitness: float = float("nan"), method: str = "given") -> "Localisation":
        """A pose given in the robot base frame (``camera2base`` default identity) [m]."""
        c2b = np.eye(4) if camera2base is None else np.asarray(camera2base, float)
        # solve, not the rigid inverse: a camera2base rounded in YAML is not exactly orthonormal,
        # and object2base must come back as given
        return cls(np.linalg.solve(c2b, np.asarray(object2base, float)), fitness, rmse_m, n_points,
                   method=method, object_id=object_id, camera2base=c2b, model=model)

    @property
    def object2base(self) -> np.ndarray:
        """Object frame -> robot base (4, 4) [m]; needs ``camera2base``."""
        if self.camera2base is None:
            raise ValueError("this localisation carries no camera2base")
        return self.camera2base @ self.object2camera

    @property
    def fit_rmse(self) -> float:
        """``rmse_m`` under the job result's name [m]."""
        return self.rmse_m

    def info(self) -> dict:
        """The job result's ``stages.localise`` record (``object2base`` row-major, 16 floats [m])."""
        out = {"fit_rmse": self.rmse_m, "n_points": self.n_points,
               "object2base": [float(x) for x in self.object2base.ravel()]}
        if self.method:
            out.update(method=self.method, fitness=self.fitness, **self.detail)
        return out

    def to_dict(self) -> dict:
        """The measured fields, JSON-ready (no model, no camera extrinsic)."""
        return {"object2camera": self.object2camera.tolist(), "fitness": self.fitness, "rmse_m": self.rmse_m,
                "n_points": self.n_points, "agreement": self.agreement, "stage_ms": dict(self.stage_ms),
                "time_s": self.time_s, "method": self.method}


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
        # 180° turns about the object frame's axes through the box centre and about the principal
        # axes through the centroid: the poses a (near-)symmetric part is most often registered
        # in by mistake; each is tried after the coarse ICP.
        centroid = pts.mean(axis=0)
        _, _, pca = np.linalg.svd(pts - centroid, full_matrices=False)
        box_centre = (pts.min(axis=0) + pts.max(axis=0)) / 2
        axes = [(box_centre, e) for e in np.eye(3)] + [(centroid, e) for e in pca]

        def _about(r, c):  # the model-frame turn by r (3, 3) about the point c (3,)
            return make_transform(r, c - r @ c)

        self.flips = [_about(2.0 * np.outer(a, a) - np.eye(3), c) for c, a in axes]
        # ±90° turns about the same axes: on a box-like part (T-LESS 08/11/12) the FPFH + RANSAC
        # pose and its coarse ICP land a quarter turn off with fitness 1.0 (the visible faces fit
        # the turned model's faces) and only the depth agreement tells them apart; no 180° flip
        # of such a pose is the truth. Rodrigues at 90°: a a^T + sin [a]x (cos = 0).
        self.quarter_turns = [_about(np.outer(a, a) + sign * skew(a), c) for c, a in axes for sign in (1.0, -1.0)]
        self.icp_coarse = full.voxel_down_sample(cfg.icp.coarse_voxel_m)
        self.icp_coarse.normalize_normals()
        self.icp_fine = full.voxel_down_sample(cfg.icp.fine_voxel_m)
        self.icp_fine.normalize_normals()
        # A fixed subset of the model for the depth-agreement check, evaluated many times.
        cp, cn = np.asarray(self.icp_coarse.points), np.asarray(self.icp_coarse.normals)
        pick = np.random.default_rng(0).permutation(len(cp))[:cfg.accept.agreement_points]
        self.check_points, self.check_normals = cp[pick], cn[pick]


def prepare_model(model, cfg: LocalisationConfig) -> ModelTemplate:
    """Build the :class:`ModelTemplate` of an :class:`~cell.model.object.ObjectModel`."""
    return ModelTemplate(model, cfg)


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
    cfg = cfg or (model.cfg if isinstance(model, ModelTemplate) else None)
    if cfg is None:
        raise TypeError("localise: pass cfg (perception.yaml localisation) or a prepared ModelTemplate")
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
        res = _register(cluster, tpl, cfg, stage, frame, exclude_mask)
        if best is None or _better(res, best):
            best = res
        if _accepted(best, cfg.accept, early=True):
            break
    camera2object, fitness, rmse, n, agreement = best
    object2camera = invert_transform(camera2object)
    elapsed = time.perf_counter() - t0
    a = cfg.accept
    if not _accepted(best, a):
        raise LocalisationFailed(
            f"'{tpl.name}': best fit has fitness {fitness:.2f} (min {a.min_fitness}), RMSE "
            f"{rmse * 1000:.2f} mm (max {a.max_rmse_m * 1000:.2f}), depth agreement {agreement:.2f} "
            f"(min {a.min_agreement}) over {n} points",
            fitness=fitness, rmse_m=rmse, n_points=n, agreement=agreement, best_object2camera=object2camera.tolist())
    return Localisation(object2camera=object2camera, fitness=float(fitness), rmse_m=float(rmse), time_s=elapsed,
                        n_points=int(n), agreement=float(agreement),
                        stage_ms={k: 1000.0 * v for k, v in stage.items()})


def depth_agreement(depth: np.ndarray, intr, tpl: ModelTemplate, object2camera: np.ndarray,
                    cfg: AcceptConfig, exclude_mask: np.ndarray | None = None) -> float:
    """Share of the model's expected-visible points that the depth image confirms (see
    :attr:`Localisation.agreement`). Returns 0 when no model point is checkable."""
    pts = tpl.check_points @ object2camera[:3, :3].T + object2camera[:3, 3]
    nrm = tpl.check_normals @ object2camera[:3, :3].T
    front = np.einsum("ij,ij->i", nrm, -pts) > 0
    pts = pts[front & (pts[:, 2] > 1e-3)]
    if len(pts) == 0:
        return 0.0
    u = np.round(intr.fx * pts[:, 0] / pts[:, 2] + intr.cx).astype(np.int64)
    v = np.round(intr.fy * pts[:, 1] / pts[:, 2] + intr.cy).astype(np.int64)
    inside = (u >= 0) & (u < intr.width) & (v >= 0) & (v < intr.height)
    u, v, z = u[inside], v[inside], pts[inside, 2]
    # Self-occlusion: in bins of agreement_bin_px, only points near the nearest one are visible.
    b = cfg.agreement_bin_px
    key = (v // b) * (intr.width // b + 1) + u // b
    order = np.lexsort((z, key))
    ks = key[order]
    first = np.r_[True, ks[1:] != ks[:-1]]
    zmin_sorted = np.maximum.accumulate(np.where(first, np.arange(len(ks)), 0))  # index of group start
    zmin = np.empty_like(z)
    zmin[order] = z[order][zmin_sorted]
    vis = z <= zmin + cfg.agreement_tolerance_m
    u, v, z = u[vis], v[vis], z[vis]
    d = depth[v, u].astype(float)
    checkable = d > 0
    if exclude_mask is not None:
        checkable &= ~exclude_mask[v, u]
    occluded = d < z - cfg.agreement_tolerance_m  # something in front of the object: no evidence
    checkable &= ~occluded
    if not checkable.any():
        return 0.0
    agree = np.abs(d - z) <= cfg.agreement_tolerance_m
    return float((agree & checkable).sum() / checkable.sum())


def _remove_support_plane(cloud, cfg: PlaneConfig):
    """Points (open3d cloud) more than ``keep_above_m`` above the dominant plane, camera side.

    RANSAC runs on an even subsample of at most ``max_points`` points (the table dominates any
    subsample), the plane is refitted by least squares on its inliers, and the distance test
    then runs on every point.
    """
    import open3d as o3d

    p = np.asarray(cloud.points)
    step = max(1, len(p) // cfg.max_points)
    sample = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p[::step]))
    if len(sample.points) < 3:
        raise ObjectNotFound("too few points to find a support plane")
    o3d.utility.random.seed(0)
    _, inliers = sample.segment_plane(cfg.distance_m, 3, cfg.iterations)
    # Least-squares refit on the inliers: the RANSAC plane through 3 samples tilts by a few mm
    # across a table-sized view, enough to leave table around the object's foot.
    q = np.asarray(sample.points)[inliers]
    c = q.mean(axis=0)
    n = np.linalg.svd(q - c, full_matrices=False)[2][2]
    d = -float(n @ c)
    if d < 0:  # orient the normal towards the camera (origin): signed distance of origin is d
        n, d = -n, -d
    dist = p @ n + d
    return cloud.select_by_index(np.flatnonzero(dist > cfg.keep_above_m))


def _object_clusters(cloud, diameter: float, cfg: ClusterConfig) -> list:
    """DBSCAN clusters that could be the object of ``diameter``, best size match first.

    Besides single clusters, each of the largest clusters is grown by its neighbours while the
    union still fits the object: a hand reaching over the part (masked out) or a thin occluder
    cuts one object into fragments.
    """
    down = cloud.voxel_down_sample(cfg.voxel_m)
    if len(down.points) < cfg.min_cluster_points:
        return []
    labels = np.asarray(down.cluster_dbscan(cfg.eps_m, cfg.min_points, print_progress=False))
    dpts = np.asarray(down.points)
    clusters = [dpts[labels == k] for k in range(labels.max() + 1 if labels.size else 0)]
    clusters = sorted((c for c in clusters if len(c) >= cfg.min_points), key=len, reverse=True)
    lo_ok, hi_ok = cfg.min_extent_ratio * diameter, cfg.max_extent_ratio * diameter

    def extent(lo, hi) -> float:
        return float(np.linalg.norm(hi - lo))

    groups = []
    for i, seed in enumerate(clusters[:cfg.max_candidates]):
        lo, hi, members = seed.min(axis=0), seed.max(axis=0), [i]
        centre = seed.mean(axis=0)
        for j in sorted(range(len(clusters)), key=lambda j: np.linalg.norm(clusters[j].mean(axis=0) - centre)):
            if j in members:
                continue
            nlo, nhi = np.minimum(lo, clusters[j].min(axis=0)), np.maximum(hi, clusters[j].max(axis=0))
            if extent(nlo, nhi) <= hi_ok:
                lo, hi = nlo, nhi
                members.append(j)
        groups.append((tuple(sorted(members)), lo, hi))
    groups += [((i,), c.min(axis=0), c.max(axis=0)) for i, c in enumerate(clusters)]
    pts = np.asarray(cloud.points)
    out, seen = [], set()
    for members, lo, hi in groups:
        n = sum(len(clusters[m]) for m in members)
        ext = extent(lo, hi)
        if n < cfg.min_cluster_points or not lo_ok <= ext <= hi_ok:
            continue
        # Take the full-resolution points of the members (inside their padded boxes), so ICP
        # sees every point.
        sel = np.zeros(len(pts), bool)
        for m in members:
            c = clusters[m]
            sel |= np.all((pts >= c.min(axis=0) - cfg.eps_m / 2) & (pts <= c.max(axis=0) + cfg.eps_m / 2), axis=1)
        idx = np.flatnonzero(sel)
        key = (len(idx), int(idx.sum()))  # a group can select the same points as a single cluster
        if key in seen:
            continue
        seen.add(key)
        out.append((abs(np.log(ext / diameter)), -n, cloud.select_by_index(idx)))
    out.sort(key=lambda c: (c[0], c[1]))
    return [c[2] for c in out[:cfg.max_candidates]]


def _register(cluster, tpl: ModelTemplate, cfg: LocalisationConfig, stage: dict, frame, exclude_mask):
    """Global + ICP registration of a scene cluster to the model.

    Returns ``(camera2object (4, 4), fitness, rmse_m, n_points, agreement)`` of the best fit.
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
    # Point-to-plane ICP uses the target's normals only (the model's, which are exact). The
    # coarse stages run on the global-registration cloud: ICP time is per source point.
    fine = cluster.voxel_down_sample(icp.fine_voxel_m)
    if len(fine.points) > icp.fine_max_points:
        keep = np.random.default_rng(0).choice(len(fine.points), icp.fine_max_points, replace=False)
        fine = fine.select_by_index(np.sort(keep))
    coarse = src
    stage["features"] = stage.get("features", 0.0) + time.perf_counter() - t

    def agreement(camera2object) -> float:
        return depth_agreement(frame.depth, frame.intrinsics, tpl, invert_transform(camera2object),
                               cfg.accept, exclude_mask)

    def icp_coarse(start, iterations):
        return reg.registration_icp(coarse, tpl.icp_coarse, icp.coarse_distance_m, start,
                                    reg.TransformationEstimationPointToPlane(),
                                    reg.ICPConvergenceCriteria(max_iteration=iterations))

    def fine_fit(start):
        r2 = reg.registration_icp(fine, tpl.icp_fine, icp.fine_distance_m, start,
                                  reg.TransformationEstimationPointToPlane(),
                                  reg.ICPConvergenceCriteria(relative_fitness=1e-7, relative_rmse=1e-7,
                                                             max_iteration=icp.fine_iterations))
        return (np.asarray(r2.transformation), float(r2.fitness), float(r2.inlier_rmse), len(fine.points),
                agreement(r2.transformation))

    max_corr = g.max_correspondence_voxels * v
    checkers = [reg.CorrespondenceCheckerBasedOnEdgeLength(g.edge_length_ratio),
                reg.CorrespondenceCheckerBasedOnDistance(max_corr)]
    best, best_turned = None, False
    for attempt in range(g.attempts):
        turned = False
        t = time.perf_counter()
        o3d.utility.random.seed(g.seed + attempt)
        hyp = reg.registration_ransac_based_on_feature_matching(
            src, tpl.coarse, fpfh, tpl.fpfh, g.mutual_filter, max_corr,
            reg.TransformationEstimationPointToPoint(False), g.ransac_n, checkers,
            reg.RANSACConvergenceCriteria(g.iterations, g.confidence))
        stage["ransac"] = stage.get("ransac", 0.0) + time.perf_counter() - t
        t = time.perf_counter()
        r1 = icp_coarse(hyp.transformation, icp.coarse_iterations)
        start, score = r1.transformation, r1.fitness * agreement(r1.transformation)
        if g.flip_hypotheses:
            # The flipped twins of this pose (a model flip composed with camera2object), each
            # scored after a short ICP by fitness x depth agreement; only the winner is refined.
            start, score = _best_twin(r1.transformation, start, score, tpl.flips, icp_coarse, agreement,
                                      icp.flip_iterations)
            # The quarter turns only when neither the pose nor a flip would end the search (a
            # pose that passes the early acceptance is not a quarter turn off: its depth agrees).
            a = cfg.accept
            if g.quarter_turns and score < a.early_fitness * a.early_agreement:
                turn, _ = _best_twin(r1.transformation, start, score, tpl.quarter_turns, icp_coarse,
                                     agreement, icp.flip_iterations)
                turned = turn is not start
        res = fine_fit(start)
        if turned:
            # The quarter turn is one more hypothesis, not a replacement: the 8-iteration score
            # can rank a turn above a near-right pose that the fine ICP would have fixed (a
            # pre-acceptance run, seed 1, T-LESS 11 pose 0), so both are refined and the better
            # fine fit is kept. A kept turn does not end the search early: it comes from a pose
            # in a wrong basin and can be a near-twin of the truth (seed 0, the sugar box turned
            # 178° at fitness 0.989 / agreement 0.987, where the next attempt found the truth at
            # 0.998 / 0.999); the remaining attempts run and the best fit is kept.
            res_turn = fine_fit(turn)
            turned = _better(res_turn, res)
            if turned:
                res = res_turn
        stage["icp"] = stage.get("icp", 0.0) + time.perf_counter() - t
        if best is None or _better(res, best):
            best, best_turned = res, turned
        if _accepted(best, cfg.accept, early=True) and not best_turned:
            break
    return best


def _best_twin(camera2object, start, score: float, turns, icp_coarse, agreement, iterations: int):
    """The best of ``start`` (scored ``score``) and the twins ``f @ camera2object`` of ``turns``
    (model-frame turns (4, 4)), each after ``icp_coarse(pose, iterations)`` and scored by fitness x
    depth agreement; a twin replaces the best only when it scores higher by 1e-3.

    Returns ``(camera2object (4, 4), score)``.
    """
    for f in turns:
        rf = icp_coarse(f @ camera2object, iterations)
        sf = rf.fitness * agreement(rf.transformation)
        if sf > score + 1e-3:
            start, score = rf.transformation, sf
    return start, score


def _accepted(res, a: AcceptConfig, early: bool = False) -> bool:
    """Does fit ``res`` pass the acceptance thresholds? ``early``: the stricter ones that end the
    search before all attempts are spent (a marginal fit may be a near-twin of the right pose)."""
    _, fitness, rmse, n, agreement = res
    f, g = (a.early_fitness, a.early_agreement) if early else (a.min_fitness, a.min_agreement)
    return fitness >= f and rmse <= a.max_rmse_m and n >= a.min_points and agreement >= g


def _better(a, b) -> bool:
    """Is fit ``a`` = (T, fitness, rmse, n, agreement) better than ``b``? By fitness x agreement;
    scores within 0.002 (a symmetric twin) are decided by the RMSE."""
    sa, sb = a[1] * a[4], b[1] * b[4]
    if abs(sa - sb) > 0.002:
        return sa > sb
    return a[2] < b[2]
