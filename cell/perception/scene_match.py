"""Localising a known part in a cluttered scene: candidates from the whole scene, verified by
rendering, refined by ICP, and an answer only when it is clearly the best.

Pipeline (every number from ``config/perception.yaml``, section ``clutter``; docs/perception.md):

1. Deproject the depth (``pixel_stride``), drop the support plane when there is one (it is
   background, not evidence), voxel-sample at a step that scales with the part, normals towards
   the camera.
2. **Candidates from point-pair-feature votes** over the whole scene (:mod:`cell.perception.ppf`),
   every hypothesis checked at once against the depth image with sparse model points
   (:func:`_prescore`), clustered, the best ``max_hypotheses`` kept. (FPFH + RANSAC on local
   patches was measured first: 1-10 % of the FPFH matches of a T-LESS part were right in clutter.)
3. **Verification by rendering** (:func:`render_depth`, :func:`visible_surface_score`): the model
   is ray-cast at the candidate pose over its image box and compared with the observed depth,
   as BOP's VSD compares visible surfaces: a model pixel whose observed depth is within
   ``tau(z)`` *fits*, one observed farther *violates free space* (the camera sees through where
   the part would be), one observed nearer is *occluded* and counts neither way, one without
   depth is unknown. Pixels just outside the rendered silhouette where the same surface goes on
   (not the table) count against the pose: a small part placed inside a larger one's face fits
   everywhere but its outline. From the coarse ICP pass on, the outline that goes on in the
   part's colour too is counted apart (:func:`colour_continuation`): the part's own surface going
   on, where a neighbour flush with a right pose has another colour.
4. The best ``coarse_top`` candidates get one ICP pass and are ranked again, the best
   ``refine_top`` of them (near-duplicates suppressed) are refined by
   point-to-plane ICP on the scene pixels that the render says belong to the part, against the
   model's camera-facing side, and scored again.
5. Decision: the best refined pose is returned with a calibrated confidence (a logistic of the
   verification's numbers, fitted on tuning scenes), or refused: :class:`PartNotFound`
   (``not_found``) when nothing reaches ``min_confidence`` / ``min_score``, :class:`PoseAmbiguous` (``ambiguous``)
   when a *different* pose (ADD apart by more than ``distinct_diameters`` modulo the equivalents)
   is within ``ambiguous_margin`` in confidence: one at the same place, or one elsewhere that
   fails the answer's tests by its confidence alone (``distant_rivals``); a passing pose
   elsewhere is another instance. A same-place rival is no rival when the depth refutes it where
   the two poses differ (:func:`discriminating_evidence`, :func:`rival_refuted`: free space
   violated where the rival alone puts the part). An answer laid over a depth hole that goes on
   past its outline is refused (``max_unknown_share``, ``max_ring_unknown_share``).
"""

from __future__ import annotations

import copy
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from ..config import load_dataclass
from .errors import InvalidPerceptionInput, PartNotFound, PoseAmbiguous


# --- configuration ---------------------------------------------------------------------------
@dataclass(frozen=True)
class SceneFeatureConfig:
    """Scene cloud: deprojection, support plane, normals."""

    pixel_stride: int
    z_min_m: float
    z_max_m: float
    plane_max_points: int
    plane_distance_m: float
    plane_iterations: int
    plane_min_share: float
    plane_seed: int              # the support plane's RANSAC samples (fit_support_plane: the same plane every run)
    keep_above_m: float
    normal_radius_steps: float


@dataclass(frozen=True)
class CandidateConfig:
    """Point-pair-feature voting (:mod:`cell.perception.ppf`) and pose clustering. The sampling
    step is ``clip(step_diameters * d, step_min_m, step_max_m)`` for model and scene alike."""

    step_diameters: float
    step_min_m: float
    step_max_m: float
    distance_step_ratio: float   # PPF distance quantum = this x the sampling step
    angle_bins: int              # PPF angle quanta over [0, pi]
    alpha_bins: int              # rotation-about-the-normal bins over 2 pi
    reference_stride: int        # one scene point in this many is a reference point
    peaks_per_reference: int
    min_scene_points: int
    cluster_centre_diameters: float
    cluster_angle_rad: float
    max_hypotheses: int          # best-voted pose clusters that go to verification ...
    region_diameters: float      # ... at most region_hypotheses of them with centres within this x d
    region_hypotheses: int       # of a region's first (one neighbour's faces cannot take every slot)
    align_points: int            # model points of the batch ICP of every vote ...
    align_distances_steps: tuple[float, ...]  # ... its correspondence radii, in sampling steps
    align_damping: float         # ... and its Levenberg-Marquardt damping (share of the diagonal)
    cluster_align_steps: tuple[float, ...]  # session 18: the clusters kept for the rendered check (not every vote)
                                 # aligned first by projective ICP at these radii in sampling steps (() = off) ...
    cluster_align_keep_better: bool  # ... each aligned pose kept only where its quick check beats the unaligned one's
    seed: int
    # session 17: a second candidate source, PPF votes within scene segments (ppf.vote_segments)
    segment_link_steps: float    # scene points closer than this x the sampling step are one segment (0 = off) ...
    segment_concave_rad: float   # ... unless they meet in a concave crease sharper than this (two parts touching)
    segment_max_diameters: float  # segments whose box diagonal is at most this x d (the part alone, or part of it) ...
    segment_min_points: int      # ... and that hold at least this many points get references of their own:
    segment_references: int      # up to this many of their points (evenly spread), paired within the segment only
    segment_hypotheses: int      # each such segment's best pose clusters (quick check) added to the rendered check
    segment_starts: int          # at most this many more coarse ICP passes: each segment's best verified candidate left out
    # session 21: the segments also cut where the colour changes (ppf.scene_segments; 0 = off)
    segment_chroma_max: float    # a link is cut where the two points' chromas differ by more than this (L1) ...
    segment_dark_value: float    # ... or where one is darker than this (max RGB: no chroma) and the other is not
    segment_restrict_votes: bool  # the whole scene's references pair only within their segment (ppf.vote partner_labels;
                                 # needs segment_link_steps > 0) ...
    segment_restrict_min_points: int  # ... when it holds at least this many points (else with all, as without)
    # session 19: the quick check's own best clusters, whatever their unrefined render's rank
    quick_check_starts: int      # this many more coarse ICP passes: the best pose clusters of the quick check (its order)
                                 # that the rendered check's ranking left out of the coarse cut (0 = off)


@dataclass(frozen=True)
class VerifyConfig:
    """Render-and-compare."""

    prescore_points: int         # model points of the quick check of every hypothesis
    prescore_mode: str           # 'ratio' or 'share' (see _prescore)
    prescore_violation_weight: float  # 'share' / 'soft': (fit - this x violate) / facing points
    soft_sigma_m: float          # 'soft': fit = sum of exp(-e^2 / 2 sigma^2), sigma = this + ...
    soft_sigma_per_z2: float     # ... this x z^2 [1/m] (the stereo noise grows with z^2)
    prescore_depth_shift: float  # 'soft': each hypothesis's depth error taken about its median over the points
                                 # within this x tau(z) (the vote's offset along the ray; 0 = off)
    # session 20: the quick check counts only what the rendered check could see (0 = off each)
    prescore_views: int          # view directions of the per-view self-visibility table of the check points (set-up)
    prescore_view_tol_m: float   # a check point is self-hidden from a view when the mesh lies more than this in front of it
    prescore_dark_value: int     # a check point without depth on a pixel darker than this (max RGB) is unknown, not missed ...
    prescore_grazing_rad: float  # ... and so is one seen beyond this angle from its normal (the sensor returns no depth there)
    prescore_min_counted: float  # the quick check's denominator is at least this share of the visible check points
    prescore_violation_px: int   # a check point violates free space only when every pixel within this many px is
                                 # farther than tau behind it (a vote off by its quantisation pokes past its outline; 0 = the pixel)
    table_penetration_m: float   # a model point more than this + table_penetration_per_z2 * z**2 below the
    table_penetration_per_z2: float  # support plane is inside the table (the plane is fitted to the same noisy depth) ...
    table_penetration_share: float  # ... and a pose with more than this share of them is impossible
    table_penetration_weight: float  # the quick check subtracts this x the share below the table
    max_rays: int                # stride of the render grid chosen to cast at most this many rays
    tau_m: float                 # fit tolerance tau(z) = tau_m + tau_per_z2 * z**2 [m]
    tau_per_z2: float            # [1/m]
    ring_px: int                 # outline ring width [px at full resolution]
    ring_weight: float           # score = fit / (fit + violate) - ring_weight * continuation
    ring_needs_fit: bool         # the outline continues only next to a model pixel that fits (not across an occluder)
    min_model_pixels: int        # a render this small (px at full res) is no evidence


@dataclass(frozen=True)
class AppearanceConfig:
    """The verification's colour term beside depth (session 12): an outline ring that goes on at
    the part's depth *and in its colour* is the part's surface going on past the pose's outline
    (a pose pasted into a larger face of the same object); one that goes on in another colour is
    a neighbour flush with the part. Colour is compared as chroma, RGB / (R + G + B), which a
    change of the lighting's intensity leaves alone."""

    chroma_continue_max: float   # a ring pixel within this chroma (L1) of the part's pixels beside it continues in colour


@dataclass(frozen=True)
class RefineConfig:
    coarse_top: int                    # candidates given one ICP pass (the first distance) ...
    refine_top: int                    # ... of which this many get the other passes
    duplicate_centre_diameters: float  # candidates whose centres are this close are one
    select_tau_m: float                # scene pixels within this of the render feed ICP
    distances_m: tuple[float, ...]
    twin_distances_m: tuple[float, ...]  # the passes of each near-twin of the answer ...
    twin_screen_margin: float          # ... refined when its unrefined confidence is within this of the answer's
    iterations: int
    voxel_m: float
    min_points: int
    fitness_tau_m: float               # reported ICP fitness: share of points within
    fitness_tau_per_z2: float          # fitness_tau_m + fitness_tau_per_z2 * z**2 of the model


@dataclass(frozen=True)
class DecisionConfig:
    min_score: float
    min_visible_fraction: float
    ambiguous_margin: float
    distinct_diameters: float    # poses whose ADD-S differs by more than this x d are different
    instance_centre_diameters: float  # --all: instances' centres at least this x d apart
    min_confidence: float
    max_unknown_share: float     # an answer with more of its rendered pixels without depth ...
    max_ring_unknown_share: float  # ... is refused when more than this share of its outline ring has no depth either
    distant_rivals: bool         # a pose at another place within the margin that fails only min_confidence is a rival
    refute_rays: int             # a same-place rival within the margin: both rendered on one grid of at most this many rays ...
    refute_violation_share: float  # ... and refuted when at least this share of its render where the two differ (with depth)
    refute_own_violation_share: float  # violates free space while at most this share of the answer's does (0 rays = off)
    twin_tolerance_m: float      # turns mapping the surface onto itself within this mean distance are near-twins
    equivalent_tolerance_m: float  # turns within this mean distance ...
    equivalent_max_deviation_m: float  # ... whose equivalent_quantile of the turned points lies within this of the
    equivalent_quantile: float   # surface are the same answer (the plan stage's grasp.symmetric equivalents)
    equivalent_refine_start_m: float  # session 16: scanned turns with a mean-distance excess below this are refined
    equivalent_refine_iterations: int  # by this many ICP steps and kept when they then pass as equivalents (0 = off)
    equivalent_compose_rounds: int  # session 21: the equivalents closed under composition (each product refined and tested
                                 # as the refined ones), at most this many rounds (0 = off)
    equivalent_orbits: bool      # session 21: two poses are one answer only when each one's equivalents reach the other's
                                 # (the relation "ADD modulo the equivalents" is not transitive: the foam brick's turns compose
                                 # to a pose 3.5-3.9 mm off the surface); False = one equivalent apart suffices (sessions 9-20)
    confidence_weights: tuple[float, ...]  # logistic on confidence_features (N_CONFIDENCE_FEATURES)
    answer_rays: int             # session 15: each refined detection rendered again with at most this many rays (0 = off) ...
    answer_tight_sigmas: float   # ... its depth residuals about their median within this many sigma(z) are a tight fit ...
    answer_weights: tuple[float, ...]  # ... and its confidence recalibrated on the answer features (N_ANSWER_FEATURES)
    outline_crease_deg: float            # session 19: at the answer stage the outline continuation counts only where the observed
                                 # surface keeps the normal of the part's fitting pixels beside it (bent by < this; 0 = off)
    outline_crease_box_px: int           # the observed normals: the depth box-filtered over this many pixels ...
    outline_crease_baseline_px: int      # ... and differenced over +- this many pixels
    claimed_share_max: float     # session 18, localise_exclusive: an answer with more than this share of its fitting pixels
                                 # explained by a more confident accepted answer of another part is refused (1.0 = off)
    # session 21, localise_with_catalogue: the answer refuted by the cell's other known parts, each localised
    # on the answer's own pixels only (a reduced search: few references, few clusters, one fine pass)
    catalogue_references: int    # PPF reference points of each other part, spread over the answer's explained pixels
    catalogue_hypotheses: int    # its best pose clusters rendered (the quick check's order) ...
    catalogue_coarse_top: int    # ... the best of which get the coarse ICP pass, the best one the fine passes
    add_points: int              # model points used for ADD-S between candidates


@dataclass(frozen=True)
class ClutterLocalisationConfig:
    features: SceneFeatureConfig
    candidates: CandidateConfig
    verify: VerifyConfig
    appearance: AppearanceConfig
    refine: RefineConfig
    decision: DecisionConfig

    def __post_init__(self):
        if len(self.decision.answer_weights) != N_ANSWER_FEATURES:
            raise ValueError(f"clutter.decision.answer_weights has {len(self.decision.answer_weights)} "
                             f"weights; the answer calibration has {N_ANSWER_FEATURES} features (answer_features)")
        if len(self.decision.confidence_weights) != N_CONFIDENCE_FEATURES:
            raise ValueError(f"clutter.decision.confidence_weights has {len(self.decision.confidence_weights)} "
                             f"weights; the confidence has {N_CONFIDENCE_FEATURES} features (confidence_features)")


def load_clutter_localisation_config(path: str | Path) -> ClutterLocalisationConfig:
    """Section ``clutter`` of a perception file (``config/perception.yaml``)."""

    return load_dataclass(ClutterLocalisationConfig, path, "clutter")


# --- results ---------------------------------------------------------------------------------
@dataclass
class Detection:
    """One localised instance.

    Attributes
    ----------
    object2camera : ndarray, shape (4, 4)
    score : float
        Visible-surface score: fit / (fit + free-space violations) of the rendered model pixels,
        less ``ring_weight`` x the share of its outline where the observed surface goes on.
    visible_fraction : float
        Rendered model pixels confirmed by the depth (fit) / all rendered model pixels: 1 for an
        unoccluded part with full depth, lower when hidden or without depth.
    confidence : float
        Calibrated probability that the pose is right (ADD(-S) < 0.1 d), from score and visibility;
        for a refined detection recalibrated on its answer features (:func:`answer_confidence`).
    fit, violate, occluded, unknown : int
        Rendered pixel counts (at the render stride).
    continuation : float
        Share of outline pixels where the same surface continues.
    ring_unknown : float
        Share of outline-ring pixels without depth (1 when there is no ring): a depth hole under
        the render that goes on past the outline is not the part's own hole.
    colour_continuation : float
        Share of outline-ring pixels where the surface goes on at the model's depth *and* in the
        colour of the part's pixels beside it (a part pasted into a larger part's face).
    fitness, rmse_m : float
        Of the last ICP pass (share of selected scene points within its distance; their RMSE).
    n_points : int
        Scene points fed to ICP.
    residual, outline_edge, outline_front, tight_fit : float
        The answer features (:func:`answer_features`, session 15; 0 when ``answer_rays`` is 0).
    unbent : float
        Of the outline ring where the surface goes on at the model's depth (at the answer's render),
        the share where it also keeps the normal of the part's fitting pixels beside it (session 19;
        1 when it goes on nowhere or ``outline_crease_deg`` is 0): a neighbour flush with the part meets it
        at a crease, a pose pasted into a larger face does not.
    """

    object2camera: np.ndarray
    score: float
    visible_fraction: float
    confidence: float = 0.0
    fit: int = 0
    violate: int = 0
    occluded: int = 0
    unknown: int = 0
    continuation: float = 0.0
    ring_unknown: float = 1.0
    colour_continuation: float = 0.0
    fitness: float = 0.0
    rmse_m: float = 0.0
    n_points: int = 0
    residual: float = 0.0
    outline_edge: float = 0.0
    outline_front: float = 0.0
    tight_fit: float = 0.0
    unbent: float = 1.0

    def to_dict(self) -> dict:
        d = asdict(self)
        d["object2camera"] = self.object2camera.tolist()
        return d


@dataclass
class SceneLocalisation:
    """The answer of :func:`localise_in_clutter`.

    Attributes
    ----------
    best : Detection
    instances : list of Detection
        Every distinct instance above ``min_score``, best first (``best`` is the first).
    candidates : int
        Pose hypotheses generated (before verification).
    margin : float
        Score of ``best`` minus that of the best different pose (1.0 when there is none).
    time_s : float
    stage_s : dict
    """

    best: Detection
    instances: list
    candidates: int
    margin: float
    time_s: float
    stage_s: dict = field(default_factory=dict)

    # the single-part Localisation's fields, so callers of either read the same names
    @property
    def object2camera(self) -> np.ndarray:
        return self.best.object2camera

    @property
    def fitness(self) -> float:
        return self.best.fitness

    @property
    def rmse_m(self) -> float:
        return self.best.rmse_m

    @property
    def n_points(self) -> int:
        return self.best.n_points

    @property
    def score(self) -> float:
        return self.best.score

    @property
    def visible_fraction(self) -> float:
        return self.best.visible_fraction


# --- the model ------------------------------------------------------------------------------
class ClutterTemplate:
    """A part prepared for :func:`localise_in_clutter`: its mesh in a ray-casting scene, the
    hashed point-pair table at the part's step, the ICP and check clouds; built once per part."""

    def __init__(self, model, cfg: ClutterLocalisationConfig):
        import open3d as o3d

        if model.mesh is None:
            raise InvalidPerceptionInput(f"'{model.name}': clutter localisation renders the model and needs its mesh")
        self.name = model.name
        self.cfg = cfg
        f = cfg.features
        mesh = model.mesh
        v = np.asarray(mesh.vertices, float)
        self.centre = (v.min(axis=0) + v.max(axis=0)) / 2
        self.diameter = float(np.linalg.norm(np.ptp(v, axis=0)))
        self.radius = float(np.linalg.norm(v - self.centre, axis=1).max())
        self.rc = o3d.t.geometry.RaycastingScene()
        self.rc.add_triangles(o3d.core.Tensor(v.astype(np.float32)),
                              o3d.core.Tensor(np.asarray(mesh.faces, np.uint32)))
        pts = np.asarray(model.points, float)
        full = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
        full.normals = o3d.utility.Vector3dVector(np.asarray(model.normals, float))
        c = cfg.candidates
        self.step = float(np.clip(c.step_diameters * self.diameter, c.step_min_m, c.step_max_m))
        ds = full.voxel_down_sample(self.step)
        ds.normalize_normals()
        from scipy.spatial import cKDTree

        from .ppf import PPFModel

        self.ppf = PPFModel(np.asarray(ds.points), np.asarray(ds.normals), self.step * c.distance_step_ratio,
                            c.angle_bins, self.diameter)
        icp = full.voxel_down_sample(cfg.refine.voxel_m)
        icp.normalize_normals()
        self.icp_points, self.icp_normals = np.asarray(icp.points), np.asarray(icp.normals)
        from . import fast_icp

        # the refinement's ICP target bucketed once (cells of the ICP voxel, as the localise
        # stage's fast path), reaching the widest correspondence distance and the reported
        # fitness's tolerance at the far end of the depth range
        rf = cfg.refine
        reach = max(max(rf.distances_m), max(rf.twin_distances_m, default=0.0),
                    rf.fitness_tau_m + rf.fitness_tau_per_z2 * f.z_max_m ** 2)
        self.icp_grid = fast_icp.model_grid(self.icp_points, self.icp_normals, rf.voxel_m, reach)
        pick = np.random.default_rng(1).permutation(len(self.icp_points))[:cfg.verify.prescore_points]
        self.pre_points, self.pre_normals = self.icp_points[pick], self.icp_normals[pick]
        self.below_points = self.icp_points[pick]  # every side, for the table check
        self.below_is_pre = bool(np.array_equal(self.below_points, self.pre_points))
        # which check points the part itself hides, per view direction (session 20): the facing test
        # alone counts a point behind the part's own nearer faces as visible, and its depth then
        # lies in front of it ("occluded"), so a right pose of a concave part scored low
        self.pre_views, self.pre_visible = pre_visibility(self, cfg.verify.prescore_views, cfg.verify.prescore_view_tol_m)
        pick = np.random.default_rng(0).permutation(len(pts))[:cfg.decision.add_points]
        self.add_points = pts[pick]
        self.add_tree = cKDTree(self.add_points)
        from .symmetry import discrete_symmetries

        # the part's discrete symmetries: two poses that differ by one are the same answer; two
        # that differ otherwise are different even when their surfaces nearly coincide (a box
        # turned 180° about an axis where its print, not its shape, differs)
        self.symmetries = discrete_symmetries(model)
        self.symmetries_array = np.asarray(self.symmetries)  # (S, 4, 4): the pose distances' turns, built once
        self.continuous = len(self.symmetries) >= 6
        from .symmetry import refined_equivalent_turns

        # the turns that are the same part for the robot (the plan stage's symmetric equivalents, and
        # since session 16 the near-symmetries about an axis off the scanned ones, refined by ICP: the
        # wood block end over end): two answers that differ by one of them are one answer, not an ambiguity
        dc = cfg.decision
        self.equivalents = self.symmetries if self.continuous else refined_equivalent_turns(
            model, dc.equivalent_tolerance_m, dc.equivalent_max_deviation_m, dc.equivalent_quantile,
            dc.equivalent_refine_start_m, dc.equivalent_refine_iterations, dc.distinct_diameters * self.diameter,
            compose_rounds=dc.equivalent_compose_rounds)
        # near-symmetric twins: turns that map the surface onto itself within the sensor's noise but
        # are not symmetries (a box whose print, or a few mm of shape, differ); each answer is checked
        # against its twins, so the decision sees them and refuses as ambiguous
        twins = [] if self.continuous else [
            t for t in discrete_symmetries(model, tolerance_m=cfg.decision.twin_tolerance_m)
            if not any(np.allclose(t, e, atol=1e-6) for e in self.symmetries)]
        # one twin per answer: turns about the box axes and about the nearly equal principal axes,
        # or a twin and its composition with a symmetry, give the same pose for the robot (one
        # refinement per distinct twin instead of several; T-LESS 19: 30 twins, 20 distinct). One
        # twin next to the identity is kept too: its refinement is a second ICP start at the
        # answer, which found the right pose of T-LESS 12 (seed 1000) when the first settled 0.016 d off.
        _warm_kernels(self)
        self.near_twins = []
        for t in twins:
            if all(_pose_distance(self, t, k) > cfg.refine.duplicate_centre_diameters * self.diameter
                   for k in self.near_twins):
                self.near_twins.append(t)
        # the twins that are an equivalent of the answer (the same part for the plan stage, never a
        # rival in the decision) are not refined, except the one next to the identity (a second ICP
        # start at the answer): their refinement cannot change the answer modulo the equivalents
        eye = np.eye(4)
        self.rival_twins = [t for t in self.near_twins
                            if _pose_distance(self, eye, t) <= cfg.refine.duplicate_centre_diameters * self.diameter
                            or _pose_distance(self, eye, t, self.equivalents) > dc.distinct_diameters * self.diameter]


def fibonacci_directions(n: int) -> np.ndarray:
    """``n`` unit vectors (n, 3) spread evenly over the sphere (the golden-angle spiral)."""
    k = np.arange(n) + 0.5
    z = 1.0 - 2.0 * k / n
    r = np.sqrt(np.maximum(0.0, 1.0 - z * z))
    phi = np.pi * (3.0 - np.sqrt(5.0)) * k
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def pre_visibility(tpl, n_views: int, tol_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Self-visibility of the quick check's points: view directions ``views`` (V, 3), unit, in the
    object frame, pointing from the part towards the camera, and ``visible`` (V, K) bool: check
    point k is not hidden by the part's own mesh (an orthographic ray from the camera side meets
    the mesh no more than ``tol_m`` in front of it; the check points are voxel averages, up to
    half a voxel off the surface) and faces the view. Ray-cast once per part at set-up
    (V x K rays). ``n_views`` 0: (0, 3) and (0, K), the table is off."""
    import open3d as o3d

    k = len(tpl.pre_points)
    if n_views <= 0:
        return np.zeros((0, 3)), np.zeros((0, k), bool)
    views = fibonacci_directions(n_views)
    far = 2.0 * tpl.radius + 1.0
    p = tpl.pre_points[None, :, :]
    origins = p + far * views[:, None, :]
    dirs = np.broadcast_to(-views[:, None, :], origins.shape)
    rays = np.concatenate([origins, dirs], axis=-1).reshape(-1, 6).astype(np.float32)
    hit = tpl.rc.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy().reshape(n_views, k)
    facing = (tpl.pre_normals[None, :, :] * views[:, None, :]).sum(-1) > 0
    return views, facing & (hit >= far - tol_m)


def _warm_kernels(tpl) -> None:
    """Load (or compile) the numba kernels of the voting, the support plane and the pose clustering
    now, when the template is built (at service start), not in the first localisation (~0.15 s from the cache)."""
    from .ppf import vote

    from .surface_kernel import plane_inlier_counts, surface_pass

    p = tpl.ppf.points[:2]
    vote(tpl.ppf, p, tpl.ppf.normals[:2], np.arange(1), tpl.cfg.candidates.alpha_bins, 1)
    r = np.zeros((3, 3), np.float32)  # the ray caster's depth
    surface_pass(np.zeros((3, 3)), r, np.zeros((0, 0), np.bool_), np.zeros((0, 0), np.bool_), r[0, 0], r[0, 0], 1, True)
    cluster_hypotheses(np.eye(4)[None], np.zeros(1), tpl.centre, tpl.diameter, tpl.cfg.candidates)
    plane_inlier_counts(np.zeros((3, 3)), np.zeros((1, 3)), np.zeros(1), 0.01)  # the support plane's count
    from . import fast_icp

    fast_icp.compile_kernels()  # the refinement's voxel sampling and ICP


def prepare_clutter_model(model, cfg: ClutterLocalisationConfig) -> ClutterTemplate:
    return ClutterTemplate(model, cfg)


# --- rendering and the visible-surface score ------------------------------------------------
def render_depth(tpl: ClutterTemplate, object2camera: np.ndarray, intr, max_rays: int):
    """Ray-cast the model at ``object2camera`` over its image box.

    Returns
    -------
    (u0, v0, stride) : tuple of int
        Top-left pixel of the box and the grid step [px].
    depth : ndarray, shape (h, w)
        Model depth [m] on that grid (``depth[i, j]`` is pixel ``(u0 + j*stride, v0 + i*stride)``),
        0 where the model is not hit. ``None`` when the part is behind the camera or outside.
    """
    box = _image_box(tpl, object2camera, intr)
    if box is None:
        return (0, 0, 1), None
    u0, u1, v0, v1 = box
    s = max(1, int(np.ceil(np.sqrt((u1 - u0) * (v1 - v0) / max_rays))))
    return (u0, v0, s), _render_grid(tpl, object2camera, intr, u0, u1, v0, v1, s)


_RAY_GRIDS: dict = {}


def _ray_grid(intr) -> np.ndarray:
    """Camera-frame ray directions (H, W, 3) ``((u - cx) / fx, (v - cy) / fy, 1)`` of every pixel,
    built once per intrinsics (the renders slice it instead of building their grid): the float32
    values held as float64, so a render's ``rays @ rot`` needs no per-call conversion (the float32
    values are exact in float64: the same products as the float32 grid promoted per call)."""
    key = (intr.width, intr.height, intr.fx, intr.fy, intr.cx, intr.cy)
    g = _RAY_GRIDS.get(key)
    if g is None:
        vv, uu = np.mgrid[0:intr.height, 0:intr.width].astype(np.float32)
        g = np.stack([(uu - intr.cx) / intr.fx, (vv - intr.cy) / intr.fy, np.ones_like(uu)], axis=-1)
        g = g.astype(np.float64)
        if len(_RAY_GRIDS) > 8:
            _RAY_GRIDS.clear()
        _RAY_GRIDS[key] = g
    return g


def visible_surface_score(depth: np.ndarray, box, rendered: np.ndarray, cfg: VerifyConfig,
                          plane=None, exclude_mask: np.ndarray | None = None,
                          explained: np.ndarray | None = None, appearance: Appearance | None = None,
                          ac: AppearanceConfig | None = None) -> dict:
    """Compare a render (:func:`render_depth`) with the observed ``depth`` (H, W) [m].

    Returns a dict: ``fit``, ``violate``, ``occluded``, ``unknown`` (pixel counts at the render
    stride), ``model_px`` (full-resolution model pixels), ``continuation`` (share of the outline
    ring where the observed surface continues at the model's depth, table excluded), ``score``
    and ``visible_fraction`` (see :class:`Detection`).

    ``explained`` (H, W) bool marks the pixels an accepted pose of another part already explains
    (:func:`localise_scene`): a model pixel that would fit there claims that part's surface and
    counts as a violation, and the outline ring does not continue onto it.

    With ``appearance`` (:func:`appearance_maps`) and ``ac`` the result's ``colour_continuation``
    is measured (:func:`colour_continuation`); without, it is 0.
    """
    from .surface_kernel import surface_pass

    u0, v0, s = box
    h, w = rendered.shape
    obs = np.asarray(depth[v0:v0 + h * s:s, u0:u0 + w * s:s], float)
    obs = obs[:h, :w]
    h, w = obs.shape
    rendered = np.ascontiguousarray(rendered[:h, :w])
    none = np.zeros((0, 0), np.bool_)
    excl = none if exclude_mask is None else np.ascontiguousarray(exclude_mask[v0:v0 + h * s:s, u0:u0 + w * s:s][:h, :w])
    ex = none if explained is None else np.ascontiguousarray(explained[v0:v0 + h * s:s, u0:u0 + w * s:s][:h, :w])
    # the pixel pass compiled (surface_kernel.surface_pass): per model pixel with the observed D and
    # the rendered R, |D - R| <= tau(R) fits (a fit on a pixel explained by another part is stolen:
    # a violation), D > R + tau violates, D < R - tau is occluded, no depth is unknown; the outline
    # ring: pixels next to the silhouette with the model depth of their nearest silhouette pixel
    # (the render's square maximum), where the observed depth is not table.
    k = max(1, int(round(cfg.ring_px / s)))
    # tau(R) in the render's precision (float32 from the ray caster), as numpy computed
    # tau_m + tau_per_z2 * z * z with z float32 (the Python floats are weak scalars: NEP 50)
    real = rendered.dtype.type
    counts, grown, ring, ring_ok, fitmap = surface_pass(np.ascontiguousarray(obs), rendered, excl, ex, real(cfg.tau_m),
                                                        real(cfg.tau_per_z2), k, cfg.ring_needs_fit)
    fit, violate, occluded, unknown, n_model = (int(c) for c in counts)
    # ring_needs_fit: only where the observed surface crosses the outline, next to a model pixel
    # that fits. Beside a model pixel hidden by an occluder in front, the ring lies on the occluder
    # (the real frame's mustard bottle in front of the cracker box: continuation 0.16 at the truth)
    ro, rz = obs[ring], grown[ring]
    ok = ring_ok[ring]
    if plane is not None and ok.any():
        vv, uu = np.nonzero(ring)
        off_table = np.ones(len(ro), bool)
        off_table[ok] = _plane_distance(plane, ro[ok], u0 + uu[ok] * s, v0 + vv[ok] * s) > plane[2]
        ok &= off_table
    tau_r = cfg.tau_m + cfg.tau_per_z2 * rz * rz
    n_ring = len(ro)
    continues = ok & (np.abs(ro - rz) <= tau_r)
    cont = float(np.count_nonzero(continues) / n_ring) if n_ring else 0.0
    ring_unknown = float(np.count_nonzero(ro <= 0) / n_ring) if n_ring else 1.0
    score = fit / (fit + violate) - cfg.ring_weight * cont if fit + violate else 0.0
    out = {"fit": fit, "violate": violate, "occluded": occluded, "unknown": unknown,
           "model_px": n_model * s * s, "continuation": cont, "ring_unknown": ring_unknown, "score": float(score),
           "visible_fraction": fit / n_model if n_model else 0.0,
           "colour_continuation": 0.0}
    if appearance is not None:
        out["colour_continuation"] = colour_continuation(appearance, box, fitmap, ring, continues, k, ac)
    return out


@dataclass
class Appearance:
    """What the colour term of the verification reads from a frame (:func:`appearance_maps`);
    the chroma is taken at the few ring pixels that need it (a full-image map cost ~30 ms a frame).

    Attributes
    ----------
    color : ndarray, shape (H, W, 3), uint8
        RGB, aligned to the depth.
    """

    color: np.ndarray


def appearance_maps(frame) -> Appearance:
    """The maps of ``frame`` (an RGBDFrame) the colour term reads (no copies)."""
    return Appearance(np.asarray(frame.color))


def _chroma(rgb: np.ndarray) -> np.ndarray:
    """RGB / (R + G + B) of ``rgb`` (..., 3): the colour without the lighting's intensity."""
    rgb = rgb.astype(np.float32)
    return rgb / np.maximum(rgb.sum(axis=-1, keepdims=True), 1.0)


def colour_continuation(app: Appearance, box, fitmap: np.ndarray, ring: np.ndarray, cont: np.ndarray, k: int,
                        ac: AppearanceConfig) -> float:
    """Share of the outline ring where the surface goes on at the model's depth and in the
    part's colour (:class:`Detection`). ``fitmap`` (h, w) marks the fitting model pixels of the
    render grid ``box`` = (u0, v0, stride), ``ring`` (h, w) its outline ring, ``cont`` (ring
    pixels,) where the depth goes on there, ``k`` the ring width in grid steps. Each such ring
    pixel is compared with the mean chroma of the fitting pixels within ``k`` of it (the part's
    colour there: a print changes along the outline)."""
    n_ring = int(ring.sum())
    if not n_ring or not cont.any():
        return 0.0
    u0, v0, s = box
    h, w = fitmap.shape
    rv, ru = np.nonzero(ring)
    rv, ru = rv[cont], ru[cont]
    o = np.arange(-k, k + 1)
    nv = np.clip(rv[:, None, None] + o[None, :, None], 0, h - 1)
    nu = np.clip(ru[:, None, None] + o[None, None, :], 0, w - 1)
    near = fitmap[nv, nu]                                           # (N, 2k+1, 2k+1)
    part = (_chroma(app.color[v0 + nv * s, u0 + nu * s]) * near[..., None]).sum(axis=(1, 2)) \
        / np.maximum(near.sum(axis=(1, 2)), 1)[:, None]
    here = _chroma(app.color[v0 + rv * s, u0 + ru * s])
    return float((np.abs(here - part).sum(axis=-1) <= ac.chroma_continue_max).sum() / n_ring)


def _square_max(a: np.ndarray, k: int) -> np.ndarray:
    """Maximum of ``a`` (h, w), non-negative or bool, over the (2k+1) x (2k+1) square around each
    pixel, the square cut at the border: scipy's ``grey_dilation`` (mode ``reflect``) /
    ``binary_dilation`` (border 0) with a flat square, as two passes of shifted maxima (the
    renders are small and scipy's per-call set-up cost more than the filter)."""
    out = a.copy()
    for i in range(1, k + 1):
        np.maximum(out[i:], a[:-i], out=out[i:])
        np.maximum(out[:-i], a[i:], out=out[:-i])
    rows = out.copy()
    for i in range(1, k + 1):
        np.maximum(out[:, i:], rows[:, :-i], out=out[:, i:])
        np.maximum(out[:, :-i], rows[:, i:], out=out[:, :-i])
    return out


def _plane_distance(plane, z, u, v) -> np.ndarray:
    """Signed distance [m] of the observed points at pixels (u, v) with depth z from the support
    plane ``plane = (normal, offset, keep_above, intrinsics)``."""
    n, off, _, intr = plane
    p = np.column_stack([(u - intr.cx) * z / intr.fx, (v - intr.cy) * z / intr.fy, z])
    return p @ n + off


# --- the pipeline ----------------------------------------------------------------------------
def localise_in_clutter(frame, model, cfg: ClutterLocalisationConfig | None = None,
                        exclude_mask: np.ndarray | None = None,
                        table_in_camera: tuple[np.ndarray, float] | None = None,
                        all_instances: bool = False, extra_starts=(), debug: dict | None = None) -> SceneLocalisation:
    """Find the part ``model`` among others in ``frame``.

    Parameters
    ----------
    frame : drivers.camera.base.RGBDFrame
    model : ObjectModel or ClutterTemplate
    exclude_mask : ndarray, shape (H, W), bool, optional
        Pixels to ignore (a hand, the gripper).
    table_in_camera : (normal (3,), offset), optional
        The support plane when calibrated (normal towards the camera); else it is fitted.
    all_instances : bool
        Return every distinct instance above ``min_score`` (a bin of identical parts); then the
        ambiguity refusal does not apply between instances.

    Raises
    ------
    PartNotFound
        No candidate reaches ``decision.min_score`` with ``min_visible_fraction``.
    PoseAmbiguous
        A different pose scores within ``ambiguous_margin`` of the best (not with ``all_instances``).
    """
    t0 = time.perf_counter()
    cfg = cfg or (model.cfg if isinstance(model, ClutterTemplate) else None)
    if cfg is None:
        raise TypeError("localise_in_clutter: pass cfg (perception.yaml clutter) or a prepared ClutterTemplate")
    tpl = model if isinstance(model, ClutterTemplate) and model.cfg == cfg else ClutterTemplate(model, cfg)
    stage: dict[str, float] = {}
    sv = _SceneView(frame, cfg, exclude_mask, table_in_camera, stage)
    return _localise_on(sv, tpl, cfg.decision, t0, stage, all_instances, extra_starts, debug)


def _localise_on(sv: "_SceneView", tpl, dc: DecisionConfig, t0: float, stage: dict, all_instances: bool = False,
                 extra_starts=(), debug: dict | None = None) -> SceneLocalisation:
    """One part ``tpl`` in the scene view ``sv``: its candidates, their detections, the decision
    (:func:`localise_in_clutter`'s steps after the scene cloud; ``t0`` the call's start for its
    ``time_s``). Raises the decision's :class:`~cell.perception.errors.PerceptionError`."""
    poses, groups = sv.hypotheses(tpl, stage)
    dets = _detections(tpl, poses, sv, None, all_instances, extra_starts, debug, stage, groups)
    return _decide(tpl, dets, len(poses), dc, all_instances, time.perf_counter() - t0, stage, sv.evidence(tpl))


class _SceneView:
    """One frame prepared for localisation: the depth image, the scene cloud above the support
    plane, and per part step its voxel-sampled cloud with normals (shared by the parts of a
    :func:`localise_scene` call)."""

    def __init__(self, frame, cfg: ClutterLocalisationConfig, exclude_mask, table_in_camera, stage: dict):
        from drivers.camera.base import deproject_depth

        t0 = time.perf_counter()
        f = cfg.features
        self.cfg = cfg
        self.intr = frame.intrinsics
        self.depth = np.asarray(frame.depth, float)
        if exclude_mask is not None and exclude_mask.shape != self.depth.shape:
            raise InvalidPerceptionInput("exclude_mask must have the depth image's shape")
        self.exclude_mask = exclude_mask
        keep = None if exclude_mask is None else ~exclude_mask
        pts, _ = deproject_depth(self.depth, self.intr, stride=f.pixel_stride, z_min=f.z_min_m, z_max=f.z_max_m,
                                 mask=keep)
        if len(pts) < cfg.candidates.min_scene_points:
            raise PartNotFound(f"only {len(pts)} valid depth points in the frame", candidates=0)
        plane = _support_plane(pts, f) if table_in_camera is None else tuple(table_in_camera)
        if plane is not None:
            pts = pts[pts @ plane[0] + plane[1] > f.keep_above_m]
            plane = (plane[0], plane[1], f.keep_above_m, self.intr)
        self.pts, self.plane = pts, plane
        # the colour term needs the colour aligned to the depth (a frame without colour has none)
        self.app = (appearance_maps(frame), cfg.appearance) \
            if np.asarray(frame.color).ndim == 3 else None
        # the quick check's dark pixels (session 20): no depth there is no evidence against a pose
        dv = cfg.verify.prescore_dark_value
        self.dark = np.asarray(frame.color).max(axis=-1) < dv \
            if dv > 0 and np.asarray(frame.color).ndim == 3 else None
        vp = cfg.verify.prescore_violation_px
        self.nearest = nearest_depth(self.depth, vp) if vp > 0 else None
        self._clouds: dict[float, tuple[np.ndarray, np.ndarray]] = {}
        self._segments: dict[float, np.ndarray] = {}
        stage["deproject"] = time.perf_counter() - t0

    def cloud(self, step: float, stage: dict):
        """Scene points (N, 3) and camera-facing unit normals (N, 3) voxel-sampled at ``step``."""
        import open3d as o3d

        if step not in self._clouds:
            t = time.perf_counter()
            f, cc = self.cfg.features, self.cfg.candidates
            scene = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(self.pts)).voxel_down_sample(step)
            if len(scene.points) < cc.min_scene_points:
                raise PartNotFound(f"only {len(scene.points)} scene points above the support plane", candidates=0)
            scene.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=f.normal_radius_steps * step, max_nn=30))
            scene.orient_normals_towards_camera_location(np.zeros(3))
            self._clouds[step] = (np.asarray(scene.points), np.asarray(scene.normals))
            stage["features"] = stage.get("features", 0.0) + time.perf_counter() - t
        return self._clouds[step]

    def segments(self, step: float, stage: dict) -> np.ndarray:
        """Segment label (N,) of each scene point of :meth:`cloud` at ``step`` (:func:`ppf.scene_segments`)."""
        from .ppf import scene_segments

        if step not in self._segments:
            spts = self.cloud(step, stage)[0]
            t = time.perf_counter()
            cc = self.cfg.candidates
            colours = self.point_colours(spts) if cc.segment_chroma_max > 0 else None
            self._segments[step] = scene_segments(spts, self.cloud(step, stage)[1], cc.segment_link_steps * step,
                                                  cc.segment_concave_rad, colours, cc.segment_chroma_max,
                                                  cc.segment_dark_value)
            stage["segments"] = stage.get("segments", 0.0) + time.perf_counter() - t
        return self._segments[step]

    def point_colours(self, pts: np.ndarray) -> np.ndarray | None:
        """RGB (N, 3) of the pixel each camera-frame point ``pts`` (N, 3) [m] projects to (the
        voxel averages lie on their surface within a step); None for a frame without colour."""
        if self.app is None:
            return None
        rgb = self.app[0].color
        u, v = self.pixels(pts)
        return rgb[np.clip(v, 0, rgb.shape[0] - 1), np.clip(u, 0, rgb.shape[1] - 1)]

    def pixels(self, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The pixel (u, v) (N,) each, int64, not clipped to the image, that each camera-frame
        point ``pts`` (N, 3) [m] projects to (nearest pixel centre)."""
        z = np.maximum(pts[:, 2], 1e-6)
        u = np.round(self.intr.fx * pts[:, 0] / z + self.intr.cx).astype(np.int64)
        v = np.round(self.intr.fy * pts[:, 1] / z + self.intr.cy).astype(np.int64)
        return u, v

    def hypotheses(self, tpl: "ClutterTemplate", stage: dict) -> tuple[np.ndarray, np.ndarray]:
        """Pose hypotheses (H, 4, 4) of ``tpl`` and the source of each (H,): -1 for the votes over
        the whole scene (:meth:`votes`), k >= 0 for those of the k-th small segment
        (``candidates.segment_*``, :func:`ppf.vote_segments`; none when ``segment_link_steps`` is 0)."""
        from .ppf import vote_segments

        poses = self.votes(tpl, stage)
        groups = np.full(len(poses), -1, np.int64)
        cc = self.cfg.candidates
        if cc.segment_link_steps <= 0 or cc.segment_references <= 0:
            return poses, groups
        labels = self.segments(tpl.step, stage)
        t = time.perf_counter()
        spts, snrm = self.cloud(tpl.step, stage)
        counts = np.bincount(labels)
        small = []
        for k in np.nonzero(counts >= cc.segment_min_points)[0]:
            members = np.nonzero(labels == k)[0]
            if np.linalg.norm(np.ptp(spts[members], axis=0)) <= cc.segment_max_diameters * tpl.diameter:
                small.append(members)
        seg_votes, seg_of = vote_segments(tpl.ppf, spts, snrm, small, cc.segment_references, cc.alpha_bins,
                                          cc.peaks_per_reference)
        if seg_votes:
            poses = np.concatenate([poses, np.stack([v[1] for v in seg_votes])])
            groups = np.concatenate([groups, seg_of])
        stage["candidates"] = stage.get("candidates", 0.0) + time.perf_counter() - t
        return poses, groups

    def evidence(self, tpl: "ClutterTemplate", explained: np.ndarray | None = None):
        """``evidence(a2c, b2c)`` of :func:`_decide` for ``tpl`` on this frame (None when
        ``decision.refute_rays`` is 0: off)."""
        if self.cfg.decision.refute_rays <= 0:
            return None
        vc = self.cfg.verify
        return lambda a, b: (discriminating_evidence(tpl, a, b, self.depth, self.intr, vc, self.cfg.decision.refute_rays,
                                                     self.exclude_mask, explained), vc.min_model_pixels)

    def votes(self, tpl: "ClutterTemplate", stage: dict) -> np.ndarray:
        """Pose hypotheses (H, 4, 4) object2camera of ``tpl``: point-pair-feature votes over the
        whole scene (optionally aligned by :func:`align_hypotheses`)."""
        from .ppf import vote

        spts, snrm = self.cloud(tpl.step, stage)
        t = time.perf_counter()
        cc = self.cfg.candidates
        rng = np.random.default_rng(cc.seed)
        refs = rng.permutation(len(spts))[:max(1, len(spts) // cc.reference_stride)]
        labels = None
        if cc.segment_restrict_votes and cc.segment_link_steps > 0:
            # session 21: each reference pairs within its own segment (one of at least
            # segment_restrict_min_points; in a smaller one with all): a partly hidden part's
            # accumulators are not filled by the pairs with its neighbours' surfaces
            seg = self.segments(tpl.step, stage)
            labels = np.where(np.bincount(seg)[seg] >= cc.segment_restrict_min_points, seg, -1)
        votes = vote(tpl.ppf, spts, snrm, np.sort(refs), cc.alpha_bins, cc.peaks_per_reference, labels)
        if not votes:
            raise PartNotFound(f"'{tpl.name}': no point-pair votes in the scene", candidates=0)
        poses = np.stack([v[1] for v in votes])
        # optionally every vote aligned by a few projective ICP steps at once (the vote is off by its quantisation)
        if cc.align_distances_steps:
            poses = align_hypotheses(poses, tpl.pre_points[:cc.align_points], tpl.pre_normals[:cc.align_points],
                                     tpl.centre, self.depth, self.intr,
                                     [k * tpl.step for k in cc.align_distances_steps], cc.align_damping)
        stage["candidates"] = stage.get("candidates", 0.0) + time.perf_counter() - t
        return poses


def _detections(tpl, poses: np.ndarray, sv: _SceneView, explained, all_instances: bool, extra_starts,
                debug: dict | None, stage: dict, groups: np.ndarray | None = None) -> list:
    """Refined detections of ``tpl`` (best confidence first) from its hypotheses ``poses``: the
    quick check of every hypothesis, pose clustering, the rendered check of the best, one ICP
    pass on the best distinct candidates, the fine passes on the best of those. ``groups`` (H,):
    the source of each hypothesis (:meth:`_SceneView.hypotheses`; -1 the whole scene's votes, k a
    small segment's): the segments' votes only add candidates — each segment's best clusters are
    verified (``segment_hypotheses``) and the best verified candidate of up to ``segment_starts``
    segments gets a coarse ICP pass beside the ``coarse_top`` — so the whole scene's clusters and
    coarse cut are those without them."""
    cfg = sv.cfg
    cc, vc, rf, dc = cfg.candidates, cfg.verify, cfg.refine, cfg.decision
    depth, intr, plane, exclude_mask = sv.depth, sv.intr, sv.plane, sv.exclude_mask
    app = sv.app
    t = time.perf_counter()
    # a quick check of every hypothesis (sparse model points against the depth image) and pose
    # clustering of the best: the votes rank a big flat neighbour's face too high
    pre = _prescore(tpl, poses, depth, intr, vc, dc, explained, plane, sv.dark, sv.nearest)
    if groups is None or not (groups >= 0).any():
        hyps = cluster_hypotheses(poses, pre, tpl.centre, tpl.diameter, cc)
    else:
        # the segments' votes only add candidates: the whole scene's clusters and the coarse cut
        # among them are what they are without them (on the tuning seeds, segment votes in the
        # common pool took a right pose's slots: the bleach cleanser of seed 1014)
        glob = np.nonzero(groups < 0)[0]
        hyps = [int(glob[i]) for i in cluster_hypotheses(poses[glob], pre[glob], tpl.centre, tpl.diameter, cc)]
        if cc.segment_hypotheses > 0:
            hyps += segment_clusters(poses, pre, groups, hyps, tpl.centre, tpl.diameter, cc)
    hyp_poses = [poses[i] for i in hyps]
    if cc.cluster_align_steps and hyp_poses:
        # the kept clusters (tens, not the hundreds of votes) aligned by a few projective ICP steps
        # before they are rendered: a right vote is off by the vote quantisation (6.5 % d, 12 deg)
        # and ranked as low as the poses on the neighbours' faces until it is moved onto its surface
        unaligned = np.stack(hyp_poses)
        aligned = align_hypotheses(unaligned, tpl.pre_points[:cc.align_points], tpl.pre_normals[:cc.align_points],
                                   tpl.centre, depth, intr, [k * tpl.step for k in cc.cluster_align_steps],
                                   cc.align_damping)
        if cc.cluster_align_keep_better:
            # an alignment that slid onto a neighbour or an occluder scores worse in the quick check
            # (200 points per pose, no render): there the cluster stays as it was voted
            better = _prescore(tpl, aligned, depth, intr, vc, dc, explained, plane, sv.dark, sv.nearest) > pre[np.asarray(hyps)]
            aligned = np.where(better[:, None, None], aligned, unaligned)
        hyp_poses = list(aligned)
    hyp_groups = [-1 if groups is None else int(groups[i]) for i in hyps]
    if debug is not None:
        debug["votes"], debug["prescore"], debug["hyps"] = poses, pre, hyp_poses
    stage["prescore"] = stage.get("prescore", 0.0) + time.perf_counter() - t

    # --- verification by rendering ------------------------------------------------------------
    t = time.perf_counter()
    scored = []
    for o2c, g in zip(hyp_poses, hyp_groups):
        # without the colour term (0 for all: the same ranking as by depth alone); it is taken
        # from the coarse ICP pass on, where the candidates are few
        sc = _score(tpl, o2c, depth, intr, vc, plane, exclude_mask, explained)
        if sc is not None:
            sc["group"] = g
            scored.append((_confidence(sc, dc), o2c, sc))
    scored.sort(key=lambda x: -x[0])
    stage["verify"] = stage.get("verify", 0.0) + time.perf_counter() - t

    # --- ICP refinement of the best distinct candidates ----------------------------------------
    t = time.perf_counter()
    # duplicates: within ``duplicate_centre_diameters`` x d by ADD modulo the part's symmetries, so
    # a near-symmetric box's flipped twin at the same centre stays a separate candidate
    chosen, chosen_turned = [], []
    lim = rf.duplicate_centre_diameters * tpl.diameter

    def distinct(o2c) -> bool:
        if tpl.continuous:
            return all(_pose_distance(tpl, o2c, q) > lim for q in chosen)
        # _pose_distance(o2c, q) for every kept q, each pose's points moved once (not once per pair)
        pa = _add_points_at(tpl, o2c)
        return all(_add_between(pa, pb) > lim for pb in chosen_turned)

    def choose(o2c) -> None:
        chosen.append(o2c)
        if not tpl.continuous:
            chosen_turned.append(_add_points_turned(tpl, o2c, tpl.symmetries_array))

    for _, o2c, sc in scored:
        if sc["group"] < 0 and distinct(o2c):
            choose(o2c)
            if len(chosen) >= rf.coarse_top * (2 if all_instances else 1):
                break
    if cc.quick_check_starts > 0:
        # the quick check's best pose clusters that the rendered check ranked below the coarse cut:
        # unrefined, every candidate's confidence is ~0 (the vote is off by its quantisation, its
        # outline ring lies on its own surface), so that ranking hides a right cluster the quick
        # check put first (tuning seeds 1000-1047: the right cluster at quick-check rank <= 3 but
        # rendered rank 21-32 for 4 asks below 50 % occlusion; docs/perception.md "Session 19")
        verified = {id(o2c) for _, o2c, sc in scored if sc["group"] < 0}
        extra = 0
        for o2c in hyp_poses:
            if extra >= cc.quick_check_starts:
                break
            if id(o2c) in verified and distinct(o2c):
                choose(o2c)
                extra += 1
    if cc.segment_starts > 0:
        # the best verified candidate of each small segment the ranking left out, best first, up
        # to segment_starts more coarse ICP passes
        done, extra = set(), 0
        for _, o2c, sc in scored:
            g = sc["group"]
            if g < 0 or g in done:
                continue
            done.add(g)
            if distinct(o2c):
                choose(o2c)
                extra += 1
                if extra >= cc.segment_starts:
                    break
    # one coarse ICP pass on the best few, ranked again, then the fine passes on the best: the
    # unrefined poses are off by the vote quantisation, which hides the truth in the ranking
    coarse = []
    for o2c in chosen:
        det = _refine(tpl, o2c, depth, intr, cfg, plane, exclude_mask, rf.distances_m[:1], explained, app)
        if det is not None:
            coarse.append(det)
    coarse.sort(key=lambda d: -d.confidence)
    starts = [d.object2camera for d in coarse[:rf.refine_top * (3 if all_instances else 1)]] + list(extra_starts)
    if debug is not None:
        debug["scored"], debug["chosen"], debug["coarse"], debug["starts"] = scored, chosen, coarse, starts
    dets = []
    for o2c in starts:
        det = _refine(tpl, o2c, depth, intr, cfg, plane, exclude_mask, rf.distances_m[1:] or rf.distances_m, explained, app)
        if det is not None:
            dets.append(det)
    dets.sort(key=lambda d: -d.confidence)
    if dets and tpl.near_twins:
        # the best answer's near-symmetric twins, refined and scored, so that the decision compares
        # the answer with the poses depth alone can hardly tell from it
        best = dets[0]
        for twin in tpl.rival_twins:
            # a twin maps the answer's surface onto itself within twin_tolerance_m, so it starts
            # near the surface: the fine passes only (each costs an ICP and a render per twin), and
            # only for a twin whose unrefined render, at the answer's ICP fitness, is within
            # twin_screen_margin of the answer's confidence (two fine passes move it a few mm)
            o2c = best.object2camera @ twin
            sc = _score(tpl, o2c, depth, intr, vc, plane, exclude_mask, explained, app)
            if sc is None or _confidence(sc, dc, best.fitness) < best.confidence - rf.twin_screen_margin:
                continue
            det = _refine(tpl, o2c, depth, intr, cfg, plane, exclude_mask, rf.twin_distances_m, explained, app)
            if det is not None:
                dets.append(det)
        dets.sort(key=lambda d: -d.confidence)
    if dc.answer_rays > 0 and dets:
        # the refined detections' confidence recalibrated on a finer render (answer_features)
        dets = [_recalibrated(tpl, d, depth, intr, cfg, exclude_mask, plane) for d in dets]
        dets.sort(key=lambda d: -d.confidence)
    if debug is not None:
        debug["detections"] = dets
    stage["refine"] = stage.get("refine", 0.0) + time.perf_counter() - t
    return dets


def cluster_hypotheses(poses: np.ndarray, pre: np.ndarray, centre: np.ndarray, diameter: float,
                       cc: CandidateConfig) -> list[int]:
    """Indices of the hypotheses kept for the rendered check, best quick check ``pre`` (H,) first:
    one per pose cluster (centre within ``cluster_centre_diameters`` x d and rotation within
    ``cluster_angle_rad`` of a kept one), at most ``max_hypotheses``, and at most
    ``region_hypotheses`` whose centres lie within ``region_diameters`` x d of each other's first:
    a big neighbour's faces give many distinct wrong clusters in one place, which took every slot
    before the truth's (the real YCB-V mustard: the truth at quick-check rank 128, the best 60
    clusters all on the cracker box 1.8 d away).

    Parameters
    ----------
    poses : ndarray, shape (H, 4, 4)
        object2camera hypotheses.
    centre : ndarray, shape (3,)
        The part's box centre in its frame [m].
    """
    centres = poses[:, :3, :3] @ centre + poses[:, :3, 3]
    order = np.argsort(-pre, kind="stable")
    from .ppf import cluster_kernel  # numba: imported with the clutter kernels, not by the service's config

    kept = cluster_kernel(order, np.ascontiguousarray(centres), np.ascontiguousarray(poses[:, :3, :3]),
                          cc.cluster_centre_diameters * diameter, float(np.cos(cc.cluster_angle_rad)),
                          cc.region_diameters * diameter, cc.region_hypotheses, cc.max_hypotheses)
    return [int(i) for i in kept]


def segment_clusters(poses: np.ndarray, pre: np.ndarray, groups: np.ndarray, kept: list, centre: np.ndarray,
                     diameter: float, cc: CandidateConfig) -> list[int]:
    """Indices of the hypotheses added to ``kept`` (:func:`cluster_hypotheses`) for the small
    segments: of each segment's hypotheses (``groups`` (H,) >= 0) its ``segment_hypotheses`` best
    pose clusters by the quick check ``pre`` (H,), those not in a cluster of ``kept`` or of an
    added one. A part hidden but for a small region gets few of the whole scene's references, and
    its right votes rank below hundreds of poses on its neighbours' faces."""
    from .ppf import cluster_kernel

    centres = poses[:, :3, :3] @ centre + poses[:, :3, 3]
    near, cos_max = cc.cluster_centre_diameters * diameter, float(np.cos(cc.cluster_angle_rad))
    have = list(kept)
    added = []
    for g in np.unique(groups[groups >= 0]):
        idx = np.nonzero(groups == g)[0]
        order = idx[np.argsort(-pre[idx], kind="stable")]
        best = cluster_kernel(order, np.ascontiguousarray(centres), np.ascontiguousarray(poses[:, :3, :3]), near,
                              cos_max, np.inf, cc.segment_hypotheses, cc.segment_hypotheses)
        for i in best:
            i = int(i)
            if have:
                h = np.asarray(have)
                close = np.linalg.norm(centres[h] - centres[i], axis=1) < near
                same = close & ((np.einsum("kxy,xy->k", poses[h, :3, :3], poses[i, :3, :3]) - 1) / 2 > cos_max)
                if same.any():
                    continue
            have.append(i)
            added.append(i)
    return added


def _passes(d: Detection, dc: DecisionConfig, min_confidence: float | None = None) -> bool:
    """Whether a refined detection may be an answer: confident (``min_confidence``, by default
    the config's), a good visible-surface score, enough of it seen, and not laid over a depth
    hole that is not its own: more than ``max_unknown_share`` of its rendered pixels without depth
    *and* more than ``max_ring_unknown_share`` of its outline ring without depth either. A dark
    part (the sensor loses its depth) leaves a hole of its own shape, with depth again where the
    table or a neighbour shows around its outline; a pose laid over a larger hole (another dark
    part, a shadow) has the hole going on past its outline. On the tuning seeds 1000-1047 the right
    answers refused by the unknown share alone (session 10's gate) had 2-52 % of their ring without
    depth, the wrong ones over holes 54-85 % (docs/perception.md, session 11)."""
    n = max(1, d.fit + d.violate + d.occluded + d.unknown)
    hole = d.unknown / n > dc.max_unknown_share and d.ring_unknown > dc.max_ring_unknown_share
    return (d.confidence >= (dc.min_confidence if min_confidence is None else min_confidence)
            and d.score >= dc.min_score and d.visible_fraction >= dc.min_visible_fraction and not hole)


def _decide(tpl, dets: list, n_cand: int, dc: DecisionConfig, all_instances: bool, elapsed: float,
            stage: dict, evidence=None) -> SceneLocalisation:
    """The answer from the refined detections: the best above the thresholds, or a named refusal.

    ``evidence(a2c, b2c) -> (ev, min_pixels)`` (:func:`discriminating_evidence` on the call's
    frame, :meth:`_SceneView.evidence`; None = off) lets a same-place rival within the margin be
    refuted by the depth where the two poses differ (:func:`rival_refuted`) instead of making the
    answer ``ambiguous``."""
    good = [d for d in dets if _passes(d, dc)]
    if not good:
        b = dets[0] if dets else None
        raise PartNotFound(
            f"'{tpl.name}' not found: best of {n_cand} candidates scores "
            + (f"{b.score:.2f} (min {dc.min_score}), {b.visible_fraction:.2f} visible "
               f"(min {dc.min_visible_fraction}), confidence {b.confidence:.2f} (min {dc.min_confidence})"
               if b else "nothing"),
            candidates=n_cand, score=b.score if b else 0.0, visible_fraction=b.visible_fraction if b else 0.0)
    best = good[0]
    # a rival is a different pose (not an equivalent turn of the best: a near-cuboid box's 180°
    # twin is the same part for the plan stage) either at the same place (centre within
    # instance_centre_diameters x d: another pose of the same object), or, with distant_rivals, at
    # another place when it fails the answer's thresholds by its confidence alone: a pose elsewhere
    # that passes is another instance (or another object the part's shape explains as well — the
    # real frame's drill box beside the cracker box) and the more confident is the answer, one
    # refused by the depth-hole, score or visibility tests is no evidence, but one as well supported
    # as the answer and just below min_confidence says the part may as well be there (session 10
    # returned a pudding box on the sugar box next to it at 0.85 while the truth scored 0.78)
    cb = best.object2camera[:3, :3] @ tpl.centre + best.object2camera[:3, 3]

    def rival(d: Detection) -> bool:
        if d is best or same_answer(tpl, best.object2camera, d.object2camera, dc):
            return False
        c = d.object2camera[:3, :3] @ tpl.centre + d.object2camera[:3, 3]
        if np.linalg.norm(c - cb) < dc.instance_centre_diameters * tpl.diameter:
            return True
        return dc.distant_rivals and not _passes(d, dc) and _passes(d, dc, min_confidence=0.0)

    def refuted(d: Detection) -> bool:
        # only a rival at the answer's place that would make it ambiguous is put to the test
        if evidence is None or all_instances or best.confidence - d.confidence >= dc.ambiguous_margin:
            return False
        c = d.object2camera[:3, :3] @ tpl.centre + d.object2camera[:3, 3]
        return np.linalg.norm(c - cb) < dc.instance_centre_diameters * tpl.diameter \
            and rival_refuted(*evidence(best.object2camera, d.object2camera), dc=dc)

    others = [d for d in dets if rival(d) and not refuted(d)]
    margin = best.confidence - others[0].confidence if others else 1.0
    instances = [best]
    if all_instances:
        for d in good[1:]:
            c = d.object2camera[:3, :3] @ tpl.centre + d.object2camera[:3, 3]
            if all(np.linalg.norm(c - (e.object2camera[:3, :3] @ tpl.centre + e.object2camera[:3, 3]))
                   > dc.instance_centre_diameters * tpl.diameter for e in instances):
                instances.append(d)
    elif margin < dc.ambiguous_margin:
        raise PoseAmbiguous(
            f"'{tpl.name}': two different poses have confidence {best.confidence:.3f} and "
            f"{others[0].confidence:.3f} "
            f"(margin {margin:.3f} < {dc.ambiguous_margin})", margin=float(margin), candidates=n_cand,
            score=best.score, confidence=best.confidence, second_confidence=others[0].confidence)
    return SceneLocalisation(best, instances, n_cand, float(margin), elapsed, stage)


def _image_box(tpl, o2c: np.ndarray, intr):
    """Pixel box ``(u0, u1, v0, v1)`` of the part's bounding sphere at ``o2c`` (None when behind
    the camera or outside the image), as :func:`render_depth` takes it."""
    c = o2c[:3, :3] @ tpl.centre + o2c[:3, 3]
    r = tpl.radius
    if c[2] <= r + 1e-3:
        return None
    hu, hv = intr.fx * r / (c[2] - r), intr.fy * r / (c[2] - r)
    uc, vc = intr.fx * c[0] / c[2] + intr.cx, intr.fy * c[1] / c[2] + intr.cy
    u0, u1 = int(max(0, np.floor(uc - hu))), int(min(intr.width, np.ceil(uc + hu) + 1))
    v0, v1 = int(max(0, np.floor(vc - hv))), int(min(intr.height, np.ceil(vc + hv) + 1))
    return (u0, u1, v0, v1) if u1 - u0 >= 2 and v1 - v0 >= 2 else None


def _render_grid(tpl, o2c: np.ndarray, intr, u0: int, u1: int, v0: int, v1: int, s: int) -> np.ndarray:
    """Model depth [m] (h, w) at ``o2c`` on the pixel grid ``[v0:v1:s, u0:u1:s]`` (0 = no hit)."""
    import open3d as o3d

    d = _ray_grid(intr)[v0:v1:s, u0:u1:s]
    h, w = d.shape[:2]
    rot, t = o2c[:3, :3], o2c[:3, 3]
    # the rays written straight into one float32 buffer (the float64 products rounded once, as
    # the concatenation's astype did): origin R^T (-t), directions R^T d in the object frame
    rays = np.empty((h * w, 6), np.float32)
    rays[:, :3] = -(rot.T @ t)
    rays[:, 3:] = d.reshape(h * w, 3) @ rot
    th = tpl.rc.cast_rays(o3d.core.Tensor.from_numpy(rays))["t_hit"].numpy().reshape(h, w)
    return np.where(np.isfinite(th), th, 0.0)


def discriminating_evidence(tpl, a2c: np.ndarray, b2c: np.ndarray, depth: np.ndarray, intr, vc: VerifyConfig,
                            max_rays: int, exclude_mask: np.ndarray | None = None,
                            explained: np.ndarray | None = None) -> dict:
    """What the observed depth says about two poses of one part *where they differ*.

    Both poses are rendered on one pixel grid over the union of their image boxes (at most
    ``max_rays`` rays each). A pixel discriminates when exactly one of them covers it, or both do
    at depths more than ``tau(z)`` apart; elsewhere the two say the same and the data cannot tell
    them apart. Over the discriminating pixels with an observed depth (not ``exclude_mask``ed, not
    ``explained`` by another part), each pose's pixels are classed as in
    :func:`visible_surface_score`: fit, free-space violation, occluded.

    Returns
    -------
    dict
        ``a`` and ``b``: each a dict of ``px`` (its discriminating pixels with depth), ``fit``,
        ``violate``, ``occluded``; ``n`` the discriminating pixels (all in full-resolution pixels).
    """
    ba, bb = _image_box(tpl, a2c, intr), _image_box(tpl, b2c, intr)
    empty = {"px": 0, "fit": 0, "violate": 0, "occluded": 0}
    if ba is None or bb is None:
        return {"a": dict(empty), "b": dict(empty), "n": 0}
    u0, u1, v0, v1 = min(ba[0], bb[0]), max(ba[1], bb[1]), min(ba[2], bb[2]), max(ba[3], bb[3])
    s = max(1, int(np.ceil(np.sqrt((u1 - u0) * (v1 - v0) / max_rays))))
    ra, rb = _render_grid(tpl, a2c, intr, u0, u1, v0, v1, s), _render_grid(tpl, b2c, intr, u0, u1, v0, v1, s)
    obs = depth[v0:v1:s, u0:u1:s]
    z = np.maximum(ra, rb)
    tau = vc.tau_m + vc.tau_per_z2 * z * z
    diff = ((ra > 0) != (rb > 0)) | ((ra > 0) & (rb > 0) & (np.abs(ra - rb) > tau))
    known = obs > 0
    for mask in (exclude_mask, explained):
        if mask is not None:
            known &= ~mask[v0:v1:s, u0:u1:s]
    a = s * s  # full-resolution pixels per grid pixel
    out = {"n": int(diff.sum()) * a}
    for key, r in (("a", ra), ("b", rb)):
        m = diff & known & (r > 0)
        e = obs - r
        out[key] = {"px": int(m.sum()) * a, "fit": int((m & (np.abs(e) <= tau)).sum()) * a,
                    "violate": int((m & (e > tau)).sum()) * a, "occluded": int((m & (e < -tau)).sum()) * a}
    return out


def rival_refuted(ev: dict, min_pixels: int, dc: DecisionConfig) -> bool:
    """Whether the depth refutes a rival ``b`` of the answer ``a`` (``ev``: :func:`discriminating_evidence`):
    at least ``refute_violation_share`` of the rival's discriminating pixels violate free space
    (the camera sees through where the rival alone puts the part), they are at least
    ``min_pixels`` (full resolution: the sensor's dropout and flying pixels along an outline are
    no evidence; ``verify.min_model_pixels``, the smallest render taken as evidence at all), and
    at most ``refute_own_violation_share`` of the answer's discriminating pixels violate. Fits are
    not counted: where only one pose covers a pixel that fits, the surface may as well be a
    neighbour flush with the part; a violation is evidence against a pose whatever else is in the
    scene (BOP's VSD)."""
    a, b = ev["a"], ev["b"]
    return b["px"] > 0 and b["violate"] >= max(min_pixels, dc.refute_violation_share * b["px"]) \
        and a["violate"] <= dc.refute_own_violation_share * max(1, a["px"])


def localise_scene(frame, models: dict, cfg: ClutterLocalisationConfig,
                   exclude_mask: np.ndarray | None = None,
                   table_in_camera: tuple[np.ndarray, float] | None = None) -> dict:
    """Localise several known parts of one frame at once, each observed pixel explained by at
    most one accepted pose.

    Every part's detections are computed; the most confident passing answer of any part is
    accepted and the pixels its pose explains (observed depth within ``tau(z)`` of its render)
    are marked; a pose of another part that would fit on marked pixels claims the accepted part's
    surface, and they count as violations (:func:`visible_surface_score`). The parts whose
    candidates touch the marked pixels are then checked again, and the next most confident answer
    is accepted, until none passes. This is what separates a part laid onto a neighbour's faces
    from the part itself: alone, each explains the same pixels.

    Parameters
    ----------
    frame : drivers.camera.base.RGBDFrame
    models : dict
        name -> ClutterTemplate (prepared with ``cfg``) of the parts asked for (BOP's protocol:
        which parts are in view is given, not where).
    cfg : ClutterLocalisationConfig

    Returns
    -------
    dict
        name -> :class:`SceneLocalisation`, or the :class:`~cell.perception.errors.PerceptionError`
        (``not_found`` / ``ambiguous``) that refuses it. ``time_s`` of each is the call's time
        divided by the number of parts.
    """
    from .errors import PerceptionError

    t0 = time.perf_counter()
    stage: dict[str, float] = {}
    sv = _SceneView(frame, cfg, exclude_mask, table_in_camera, stage)
    dc = cfg.decision
    poses, dets, out = {}, {}, {}
    for name, tpl in models.items():
        try:
            poses[name] = sv.hypotheses(tpl, stage)
        except PerceptionError as e:
            out[name] = e
            continue
        dets[name] = _detections(tpl, poses[name][0], sv, None, False, (), None, stage, poses[name][1])
    explained = np.zeros(sv.depth.shape, bool)
    while dets:
        ranked = sorted(((d[0].confidence if d and _passes(d[0], dc) else -1.0, n) for n, d in dets.items()),
                        reverse=True)
        conf, name = ranked[0]
        tpl = models[name]
        try:
            res = _decide(tpl, dets.pop(name), len(poses[name][0]), dc, False, 0.0, stage, sv.evidence(tpl, explained))
        except PerceptionError as e:
            out[name] = e
            if conf < 0:  # nothing passes any more: the rest is refused as well
                for n, d in dets.items():
                    try:
                        _decide(models[n], d, len(poses[n][0]), dc, False, 0.0, stage)
                    except PerceptionError as e2:
                        out[n] = e2
                break
            continue
        out[name] = res
        mask = _explained_pixels(tpl, res.object2camera, sv.depth, sv.intr, cfg.verify)
        explained |= mask
        # the parts whose detections lean on the newly explained pixels are checked again
        for n in list(dets):
            if any(_overlaps(models[n], d.object2camera, mask, sv.intr) for d in dets[n][:cfg.refine.refine_top]):
                dets[n] = _detections(models[n], poses[n][0], sv, explained, False, (), None, stage, poses[n][1])
    elapsed = (time.perf_counter() - t0) / max(1, len(models))
    for r in out.values():
        if isinstance(r, SceneLocalisation):
            r.time_s, r.stage_s = elapsed, stage
    return out


def localise_exclusive(frame, models: dict, cfg: ClutterLocalisationConfig,
                       exclude_mask: np.ndarray | None = None,
                       table_in_camera: tuple[np.ndarray, float] | None = None) -> dict:
    """Localise several known parts of one frame, each alone as :func:`localise_in_clutter` does,
    then let no two answers claim the same surface (session 18).

    Each part gets the answer (or the refusal) it gets alone. The answers are then taken most
    confident first; the pixels each accepted answer explains (observed depth within ``tau(z)`` of
    its render, :func:`_explained_pixels`) are claimed, and an answer with more than
    ``decision.claimed_share_max`` of its own explained pixels already claimed by a more confident
    answer of another part is refused (:class:`PartNotFound`): its evidence is that part's
    surface. Depth alone cannot tell a part 88 % hidden behind a neighbour from the neighbour's
    face its shape also fits (tuning seed 1016: the potted meat can answered at 0.58 on the pudding
    box, 99 % of its fitting pixels those of the pudding box's right answer at 0.88); the
    neighbour's own model can. Unlike :func:`localise_scene` (which re-detects the other parts
    with the claimed pixels as violations, measured worse), no part's detections change, so an
    answer is only ever withdrawn, never moved.

    Parameters
    ----------
    frame : drivers.camera.base.RGBDFrame
    models : dict
        name -> ClutterTemplate (prepared with ``cfg``) of the parts in view (BOP's protocol:
        which parts are in view is given, not where).
    cfg : ClutterLocalisationConfig

    Returns
    -------
    dict
        name -> :class:`SceneLocalisation`, or the :class:`~cell.perception.errors.PerceptionError`
        (``not_found`` / ``ambiguous``) that refuses it. ``time_s`` of each is the call's time
        divided by the number of parts.
    """
    from .errors import PerceptionError

    t0 = time.perf_counter()
    stage: dict[str, float] = {}
    sv = _SceneView(frame, cfg, exclude_mask, table_in_camera, stage)
    dc = cfg.decision
    out: dict = {}
    answers = []
    for name, tpl in models.items():
        try:
            answers.append((name, _localise_on(sv, tpl, dc, time.perf_counter(), stage)))
        except PerceptionError as e:
            out[name] = e
    claimed = np.zeros(sv.depth.shape, bool)
    owner = np.full(sv.depth.shape, -1, np.int64)
    accepted: list[str] = []
    for name, res in sorted(answers, key=lambda a: -a[1].best.confidence):
        mask = _explained_pixels(models[name], res.object2camera, sv.depth, sv.intr, cfg.verify)
        taken = mask & claimed
        share = float(taken.sum() / max(1, mask.sum()))
        if share > dc.claimed_share_max:
            by = accepted[int(np.bincount(owner[taken]).argmax())]
            out[name] = PartNotFound(
                f"'{models[name].name}' not found: {share:.0%} of the pixels its best pose explains (confidence "
                f"{res.best.confidence:.2f}) are explained by the more confident answer of '{models[by].name}' "
                f"(max {dc.claimed_share_max:.0%})", candidates=res.candidates, score=res.score,
                visible_fraction=res.visible_fraction)
            continue
        out[name] = res
        owner[mask & ~claimed] = len(accepted)
        claimed |= mask
        accepted.append(name)
    elapsed = (time.perf_counter() - t0) / max(1, len(models))
    for r in out.values():
        if isinstance(r, SceneLocalisation):
            r.time_s, r.stage_s = elapsed, stage
    return out


def localise_with_catalogue(frame, model, catalogue: dict, cfg: ClutterLocalisationConfig,
                            exclude_mask: np.ndarray | None = None,
                            table_in_camera: tuple[np.ndarray, float] | None = None) -> SceneLocalisation:
    """:func:`localise_in_clutter` of one part, whose answer the cell's *other known parts* may
    then refute (session 21). Part mode knows only the asked part's model, and a part's shape laid
    on a neighbour's face explains that face as well as the neighbour does (the report's two wrong
    answers; ``--mode exclusive`` refutes them with the models of the parts in view). The cell
    knows its catalogue (every part it may be asked for), though not which of them are in view:
    each other catalogue part is localised on the answer's own pixels only
    (:func:`catalogue_refutation`), and the answer is refused when one of them explains more than
    ``claimed_share_max`` of them with a passing, more confident pose — the rule of
    :func:`localise_exclusive`, with the catalogue in place of the parts in view.

    Parameters
    ----------
    frame, model, cfg, exclude_mask, table_in_camera
        As :func:`localise_in_clutter` (``model`` a prepared :class:`ClutterTemplate`).
    catalogue : dict
        name -> ClutterTemplate (prepared with ``cfg``) of the parts the cell knows; the asked
        part's own entry (same ``name``) is skipped.

    Raises
    ------
    PartNotFound, PoseAmbiguous
        As :func:`localise_in_clutter`; ``PartNotFound`` also when a catalogue part refutes the answer.
    """
    t0 = time.perf_counter()
    tpl = model
    stage: dict[str, float] = {}
    sv = _SceneView(frame, cfg, exclude_mask, table_in_camera, stage)
    res = _localise_on(sv, tpl, cfg.decision, t0, stage)
    t = time.perf_counter()
    by = catalogue_refutation(sv, tpl, res.best, catalogue, cfg, stage)
    stage["catalogue"] = time.perf_counter() - t
    if by is not None:
        name, share, conf = by
        raise PartNotFound(
            f"'{tpl.name}' not found: {share:.0%} of the pixels its best pose explains (confidence "
            f"{res.best.confidence:.2f}) are explained by a pose of the catalogue's '{name}' at confidence {conf:.2f} "
            f"(max {cfg.decision.claimed_share_max:.0%})", candidates=res.candidates, score=res.score,
            visible_fraction=res.visible_fraction)
    res.time_s = time.perf_counter() - t0
    return res


def catalogue_refutation(sv: "_SceneView", tpl, best: Detection, catalogue: dict, cfg: ClutterLocalisationConfig,
                         stage: dict | None = None) -> tuple[str, float, float] | None:
    """Whether another part of ``catalogue`` explains the answer ``best`` of ``tpl`` better:
    ``(name, share, confidence)`` of the first that does, else None.

    The pixels the answer explains (:func:`_explained_pixels`) are the only place searched: each
    other part's PPF references are up to ``decision.catalogue_references`` scene points (at its
    own step) on those pixels, evenly spread, paired with the whole scene within its diameter;
    its hypotheses go through the localiser's own steps (:func:`_detections`: quick check, the
    best ``catalogue_hypotheses`` clusters rendered, ``catalogue_coarse_top`` coarse ICP passes,
    one fine start, its twins, the answer recalibration) and are scored against the whole frame.
    A part refutes the answer when its best detection passes the answer's tests (:func:`_passes`),
    is more confident, and explains more than ``claimed_share_max`` of the answer's explained
    pixels."""
    from .ppf import vote

    dc, cc, rf = cfg.decision, cfg.candidates, cfg.refine
    own = _explained_pixels(tpl, best.object2camera, sv.depth, sv.intr, cfg.verify)
    n_own = int(own.sum())
    if n_own == 0 or dc.catalogue_references <= 0:
        return None
    light = replace(cfg, candidates=replace(cc, max_hypotheses=dc.catalogue_hypotheses, quick_check_starts=0,
                                            segment_link_steps=0.0, cluster_align_steps=()),
                    refine=replace(rf, coarse_top=dc.catalogue_coarse_top, refine_top=1))
    view = copy.copy(sv)
    view.cfg = light
    intr = sv.intr
    scratch: dict = {} if stage is None else stage
    for name, q in catalogue.items():
        if name == tpl.name or q is tpl:
            continue
        spts, snrm = sv.cloud(q.step, scratch)
        u, v = sv.pixels(spts)
        inside = (u >= 0) & (u < own.shape[1]) & (v >= 0) & (v < own.shape[0])
        on = np.nonzero(inside)[0]
        on = on[own[v[on], u[on]]]
        if len(on) < 3:
            continue
        refs = on[np.unique(np.linspace(0, len(on) - 1, min(len(on), dc.catalogue_references)).astype(np.int64))]
        votes = vote(q.ppf, spts, snrm, refs, cc.alpha_bins, cc.peaks_per_reference)
        if not votes:
            continue
        dets = _detections(q, np.stack([p for _, p in votes]), view, None, False, (), None, scratch)
        if not dets:
            continue
        d = dets[0]
        if not (_passes(d, dc) and d.confidence > best.confidence):
            continue
        share = float((_explained_pixels(q, d.object2camera, sv.depth, intr, cfg.verify) & own).sum() / n_own)
        if share > dc.claimed_share_max:
            return q.name, share, float(d.confidence)
    return None


def _explained_pixels(tpl, o2c, depth, intr, vc: VerifyConfig) -> np.ndarray:
    """Full-resolution (H, W) bool mask of the pixels the pose explains: rendered, and observed
    within ``tau(z)`` of the render."""
    box, rendered = render_depth(tpl, o2c, intr, 10 ** 9)
    mask = np.zeros(depth.shape, bool)
    if rendered is None:
        return mask
    u0, v0, _ = box
    h, w = rendered.shape
    obs = depth[v0:v0 + h, u0:u0 + w]
    rendered = rendered[:obs.shape[0], :obs.shape[1]]
    tau = vc.tau_m + vc.tau_per_z2 * rendered * rendered
    mask[v0:v0 + obs.shape[0], u0:u0 + obs.shape[1]] = (rendered > 0) & (obs > 0) & (np.abs(obs - rendered) <= tau)
    return mask


def _overlaps(tpl, o2c, mask: np.ndarray, intr) -> bool:
    """Whether the image box of the part at ``o2c`` holds any pixel of ``mask``."""
    c = o2c[:3, :3] @ tpl.centre + o2c[:3, 3]
    if c[2] <= tpl.radius + 1e-3:
        return False
    hu, hv = intr.fx * tpl.radius / (c[2] - tpl.radius), intr.fy * tpl.radius / (c[2] - tpl.radius)
    uc, vc = intr.fx * c[0] / c[2] + intr.cx, intr.fy * c[1] / c[2] + intr.cy
    u0, u1 = int(max(0, np.floor(uc - hu))), int(min(intr.width, np.ceil(uc + hu) + 1))
    v0, v1 = int(max(0, np.floor(vc - hv))), int(min(intr.height, np.ceil(vc + hv) + 1))
    return u1 > u0 and v1 > v0 and bool(mask[v0:v1, u0:u1].any())


def _score(tpl, o2c, depth, intr, vc: VerifyConfig, plane, exclude_mask, explained=None, app=None) -> dict | None:
    """The rendered check of one pose (:func:`visible_surface_score`); ``app`` = (Appearance,
    AppearanceConfig) adds the colour term."""
    box, rendered = render_depth(tpl, o2c, intr, vc.max_rays)
    if rendered is None:
        return None
    sc = visible_surface_score(depth, box, rendered, vc, plane, exclude_mask, explained, *(app or ()))
    if sc["model_px"] < vc.min_model_pixels:
        return None
    sc["box"], sc["rendered"] = box, rendered
    return sc


def _below_table(tpl, poses: np.ndarray, plane, vc: VerifyConfig, x: np.ndarray | None = None) -> np.ndarray:
    """Share (H,) of the model's points (all sides) more than ``table_penetration_m +
    table_penetration_per_z2 z²`` below the support plane at each pose (H, 4, 4), z the point's
    depth: a part cannot be inside the table (0 without a plane). The tolerance grows like the
    sensor's error because the plane is fitted to the same depth: on the real YCB-V frame (1.03 m)
    the true cracker box's hidden bottom lies up to 13.5 mm below the fitted plane. ``x`` (H, P, 3):
    ``below_points`` at the poses when the caller has them (the quick check moves the same points
    by the same matmul)."""
    if plane is None:
        return np.zeros(len(poses))
    if x is None:
        x = tpl.below_points @ poses[:, :3, :3].transpose(0, 2, 1) + poses[:, None, :3, 3]
    tol = vc.table_penetration_m + vc.table_penetration_per_z2 * x[..., 2] ** 2
    return ((x @ plane[0] + plane[1]) < -tol).mean(axis=1)


def _prescore(tpl, poses: np.ndarray, depth: np.ndarray, intr, vc: VerifyConfig, dc: DecisionConfig,
              explained: np.ndarray | None = None, plane=None, dark: np.ndarray | None = None,
              nearest: np.ndarray | None = None) -> np.ndarray:
    """Visible-surface score (H,) of every hypothesis ``poses`` (H, 4, 4) from the template's
    sparse camera-facing points (no render). ``prescore_mode`` ``ratio``: fit / (fit + violate),
    scaled down when fewer than ``min_visible_fraction`` of the facing points fit; ``share``:
    (fit - w violate) / facing points. A ratio ranks a pose that hides behind a neighbour (its
    points occluded, counting neither way) as high as the truth: on the tuning scenes the share
    put the truth in the best 10 of the aligned votes for 50 % of the parts against 35 %.
    ``soft``: as ``share`` with each fit weighted by a Gaussian of its depth error over the
    sensor's sigma(z) (a vote is off by its quantisation; a sharper fit ranks it higher).
    A point that would fit on a pixel ``explained`` by another part's accepted pose violates;
    the share of the model inside the table is subtracted (``table_penetration_weight``): on the
    tuning scenes that put the truth among the best 16 pose clusters for 61 % of the parts
    against 44 %, and no true pose is below the table.

    Session 20 (each off at 0): with the template's self-visibility table (``prescore_views``) a
    check point the part's own nearer faces hide from the camera is not a facing point; a facing
    point inside the image without depth is *unknown* — not counted in the denominator — where the
    colour image ``dark`` (H, W) bool says the surface there is dark (``prescore_dark_value``) or
    the point is seen beyond ``prescore_grazing_rad`` from its normal: the sensor returns no depth
    there for the right pose too, and the rendered check does not count such pixels against it
    either. The denominator stays at least ``prescore_min_counted`` of the facing points (a pose
    laid over a hole is not a perfect fit). ``nearest`` (H, W): :func:`nearest_depth` of the depth
    image at ``prescore_violation_px`` (None: the pixel itself)."""
    r, t = poses[:, :3, :3], poses[:, :3, 3]
    rt = r.transpose(0, 2, 1)
    x = tpl.pre_points @ rt + t[:, None, :]   # (H, K, 3); matmul, several times faster than einsum here
    n = tpl.pre_normals @ rt
    z = x[..., 2]
    nx = (n * x).sum(axis=-1)
    facing = (nx < 0) & (z > 1e-3)
    if len(tpl.pre_views):
        # the view from the part's centre to the camera, in the object frame: -R^T t - centre
        w = -np.einsum("hji,hj->hi", r, t) - tpl.centre
        facing &= tpl.pre_visible[np.argmax(w @ tpl.pre_views.T, axis=1)]
    zs = np.where(z > 1e-3, z, 1.0)
    u = np.round(intr.fx * x[..., 0] / zs + intr.cx).astype(np.int64)
    v = np.round(intr.fy * x[..., 1] / zs + intr.cy).astype(np.int64)
    inside = facing & (u >= 0) & (u < intr.width) & (v >= 0) & (v < intr.height)
    uc, vcl = np.clip(u, 0, intr.width - 1), np.clip(v, 0, intr.height - 1)
    d = np.where(inside, depth[vcl, uc], 0.0)
    tau = vc.tau_m + vc.tau_per_z2 * z * z
    known = inside & (d > 0)
    e = d - z
    if vc.prescore_mode == "soft" and vc.prescore_depth_shift > 0:
        e = e - _depth_offset(e, known & (np.abs(e) <= vc.prescore_depth_shift * tau))[:, None]
    fits = known & (np.abs(e) <= tau)
    violates = known & (e > tau)
    if nearest is not None:
        # the nearest depth within prescore_violation_px (nearest_depth): the camera sees through
        # the point only if it sees past it all around
        violates &= nearest[vcl, uc] - z > tau
    if explained is not None:
        stolen = fits & explained[vcl, uc]
        fits &= ~stolen
        violates |= stolen
    fit, violate = fits.sum(axis=1), violates.sum(axis=1)
    nf = np.maximum(facing.sum(axis=1), 1)
    if vc.prescore_dark_value > 0 or vc.prescore_grazing_rad > 0:
        unknown = inside & (d <= 0)
        excused = np.zeros_like(unknown)
        if vc.prescore_dark_value > 0 and dark is not None:
            excused |= dark[vcl, uc]
        if vc.prescore_grazing_rad > 0:
            # cos of the angle between the point's normal and its ray back to the camera
            excused |= -nx < np.cos(vc.prescore_grazing_rad) * np.linalg.norm(x, axis=-1)
        nf = np.maximum(nf - (unknown & excused).sum(axis=1), np.maximum(vc.prescore_min_counted * nf, 1))
    # below_points are pre_points (the same pick of the ICP cloud): the table check takes x as it is
    pen = vc.table_penetration_weight * _below_table(tpl, poses, plane, vc, x if tpl.below_is_pre else None)
    if vc.prescore_mode == "soft":
        sigma = vc.soft_sigma_m + vc.soft_sigma_per_z2 * z * z
        soft = np.where(fits, np.exp(-0.5 * (e / sigma) ** 2), 0.0).sum(axis=1)
        return (soft - vc.prescore_violation_weight * violate) / nf - pen
    if vc.prescore_mode == "share":
        return (fit - vc.prescore_violation_weight * violate) / nf - pen
    ratio = fit / np.maximum(fit + violate, 1)
    return ratio * np.minimum(1.0, fit / nf / dc.min_visible_fraction) - pen


def nearest_depth(depth: np.ndarray, radius_px: int) -> np.ndarray:
    """The nearest valid depth (H, W) [m] within a (2 radius + 1)² square of each pixel of
    ``depth`` (H, W) [m, 0 = none]; inf where the square has none."""
    from scipy.ndimage import minimum_filter

    return minimum_filter(np.where(depth > 0, depth, np.inf), size=2 * radius_px + 1, mode="nearest")


def _depth_offset(e: np.ndarray, near: np.ndarray) -> np.ndarray:
    """Lower median (H,) of each row of the depth errors ``e`` (H, K) [m] over its points ``near``
    (H, K) (0 for a row without any): a vote is off along the ray by its quantisation and the
    sensor by its bias, and a right vote a few mm too deep or too shallow got a low soft fit
    while a wrong one lying flat on a neighbour's face did not."""
    cnt = near.sum(axis=1)
    srt = np.sort(np.where(near, e, np.inf), axis=1)
    mid = srt[np.arange(len(e)), np.maximum(cnt - 1, 0) // 2]
    return np.where(cnt > 0, mid, 0.0)


def _refine(tpl, o2c, depth, intr, cfg: ClutterLocalisationConfig, plane, exclude_mask,
            distances, explained=None, app=None) -> Detection | None:
    """Point-to-plane ICP of the scene pixels the render attributes to the part (observed depth
    within ``select_tau_m`` of the model's, not explained by another part) against its
    camera-facing side, re-selected after each pass; then the final score.

    The voxel sampling and the ICP are the compiled single-threaded ones of the localise stage's
    fast path (:mod:`cell.perception.fast_icp`: open3d's ``voxel_down_sample`` and point-to-plane
    ``registration_icp`` to rounding), since session 17: open3d summed its normal equations over
    two threads in a varying order, so a refinement was not the same from run to run."""
    from . import fast_icp

    rf = cfg.refine
    n_src = 0
    grid = tpl.icp_grid
    for dist in distances:
        box, rendered = render_depth(tpl, o2c, intr, cfg.verify.max_rays * 4)
        if rendered is None:
            return None
        u0, v0, s = box
        h, w = rendered.shape
        obs = depth[v0:v0 + h * s:s, u0:u0 + w * s:s][:h, :w].astype(float)
        rendered = rendered[:obs.shape[0], :obs.shape[1]]
        sel = (rendered > 0) & (obs > 0) & (np.abs(obs - rendered) <= max(rf.select_tau_m, dist))
        for mask in (exclude_mask, explained):
            if mask is not None:
                sel &= ~mask[v0:v0 + h * s:s, u0:u0 + w * s:s][:obs.shape[0], :obs.shape[1]]
        vv, uu = np.nonzero(sel)
        z = obs[sel]
        if len(z) < rf.min_points:
            return None
        p = np.column_stack([(u0 + uu * s - intr.cx) * z / intr.fx, (v0 + vv * s - intr.cy) * z / intr.fy, z])
        src = fast_icp.voxel_down(p, rf.voxel_m)
        n_src = len(src)
        c2o = np.linalg.inv(o2c)
        facing = fast_icp.facing(grid.points, grid.normals, c2o[:3, 3])
        c2o, _, _, _ = fast_icp.icp(src, c2o, grid, facing, dist, rf.iterations, 1e-6, 1e-6)
        o2c = np.linalg.inv(c2o)
    # the fitness reported and calibrated on is taken at a tolerance that grows with z² like the
    # sensor noise, so a right pose far away is not penalised for the noise of its depth
    zc = float((o2c[:3, :3] @ tpl.centre + o2c[:3, 3])[2])
    _, fitness, rmse, _ = fast_icp.icp(src, np.linalg.inv(o2c), grid, facing,
                                       min(rf.fitness_tau_m + rf.fitness_tau_per_z2 * zc * zc, grid.reach_m), 0, 1e-6, 1e-6)
    if _below_table(tpl, o2c[None], plane, cfg.verify)[0] > cfg.verify.table_penetration_share:
        return None  # inside the table: not a pose a part can have
    sc = _score(tpl, o2c, depth, intr, cfg.verify, plane, exclude_mask, explained, app)
    if sc is None:
        return None
    return Detection(o2c, sc["score"], sc["visible_fraction"], _confidence(sc, cfg.decision, float(fitness)),
                     sc["fit"], sc["violate"], sc["occluded"], sc["unknown"], sc["continuation"], sc["ring_unknown"],
                     sc["colour_continuation"],
                     float(fitness), float(rmse), n_src)


def _angle(a: np.ndarray, b: np.ndarray) -> float:
    """Rotation angle [rad] between rotation matrices a and b (3, 3)."""
    return float(np.arccos(np.clip((np.trace(a.T @ b) - 1) / 2, -1.0, 1.0)))


N_CONFIDENCE_FEATURES = 8


def confidence_features(sc: dict, icp_fitness: float = 0.0) -> np.ndarray:
    """The calibration's inputs (N_CONFIDENCE_FEATURES,) from a :func:`visible_surface_score`
    result: 1, fit / (fit + violate), visible fraction, occluded / model pixels, outline
    continuation, unknown / model pixels, the fine ICP's fitness (0 before refinement: a constant
    shift, so the ranking of unrefined candidates does not depend on it), and the outline
    continuing in the part's colour (session 12, :func:`colour_continuation`)."""
    n = max(1, sc["fit"] + sc["violate"] + sc["occluded"] + sc["unknown"])
    return np.array([1.0, sc["fit"] / max(1, sc["fit"] + sc["violate"]), sc["visible_fraction"],
                     sc["occluded"] / n, sc["continuation"], sc["unknown"] / n, icp_fitness,
                     sc["colour_continuation"]])


def _confidence(sc: dict, dc: DecisionConfig, icp_fitness: float = 0.0) -> float:
    """P(pose right) as a logistic of :func:`confidence_features`, weights fitted on tuning scenes
    (``cell bench perception --clutter --calibrate``)."""
    x = float(np.dot(dc.confidence_weights, confidence_features(sc, icp_fitness)))
    return float(1.0 / (1.0 + np.exp(-x)))


N_ANSWER_FEATURES = 6


def answer_features(tpl, o2c: np.ndarray, depth: np.ndarray, intr, cfg: ClutterLocalisationConfig,
                    exclude_mask: np.ndarray | None = None, plane=None) -> dict:
    """Evidence about one refined pose that the coarse verification (<= ``verify.max_rays`` rays,
    a tolerance ``tau(z)`` wide enough for the sensor's bias) does not see (session 15).

    The model is rendered with at most ``decision.answer_rays`` rays. Over its pixels whose
    observed depth fits within ``tau(z)``, the depth errors are taken about their median (the
    sensor's bias and what ICP left of it) in units of the sensor's ``sigma(z) = soft_sigma_m +
    soft_sigma_per_z2 z^2``:

    - ``residual``: their median; a right pose leaves the sensor noise, a pose laid across a
      neighbour's faces leaves the shape's mismatch;
    - ``tight_fit``: of the rendered pixels with depth that are not occluded (observed not in front
      by more than ``tau``), the share within ``answer_tight_sigmas`` sigma of that median;
    - ``outline_edge``: of the outline ring (``verify.ring_px``) next to fitting pixels, the share
      where the observed depth lies *behind* the model by more than ``tau`` (a depth edge at the
      outline: the table or the background seen past the part) — positive evidence for the
      outline, where the continuation term is negative evidence;
    - ``outline_front``: the share of that ring where the observed depth lies in front of the
      model by more than ``tau`` (the outline runs under another surface);
    - ``unbent`` (session 19, with ``decision.outline_crease_deg`` > 0): of that ring where the observed
      surface goes on at the model's depth within ``tau`` (off the support ``plane`` when given, as
      the verification's continuation), the share where the observed normal is within
      ``outline_crease_deg`` of the mean observed normal of the fitting pixels beside it
      (:func:`observed_normals`; 1 where it goes on nowhere). It scales the outline continuation
      of the first-stage confidence at the answer (:func:`answer_first_stage`).

    Returns a dict with those five values (``residual`` 9, the shares 0 and ``unbent`` 1 when
    fewer than 10 pixels fit)."""
    vc, dc = cfg.verify, cfg.decision
    box, r = render_depth(tpl, o2c, intr, dc.answer_rays)
    out = {"residual": 9.0, "tight_fit": 0.0, "outline_edge": 0.0, "outline_front": 0.0, "unbent": 1.0}
    if r is None:
        return out
    u0, v0, s = box
    h, w = r.shape
    obs = np.asarray(depth[v0:v0 + h * s:s, u0:u0 + w * s:s], float)[:h, :w]
    r = r[:obs.shape[0], :obs.shape[1]]
    m = r > 0
    if exclude_mask is not None:
        m &= ~exclude_mask[v0:v0 + h * s:s, u0:u0 + w * s:s][:obs.shape[0], :obs.shape[1]]
    z, d = r[m], obs[m]
    tau = vc.tau_m + vc.tau_per_z2 * z * z
    sig = vc.soft_sigma_m + vc.soft_sigma_per_z2 * z * z
    known = d > 0
    e = d - z
    fits = known & (np.abs(e) <= tau)
    if fits.sum() < 10:
        return out
    off = float(np.median(e[fits]))
    out["residual"] = float(np.median(np.abs(e[fits] - off) / sig[fits]))
    seen = known & (e >= -tau)
    out["tight_fit"] = float((seen & (np.abs(e - off) <= dc.answer_tight_sigmas * sig)).sum() / max(1, seen.sum()))
    k = max(1, int(round(vc.ring_px / s)))
    grown = _square_max(r, k)
    ring = (grown > 0) & (r == 0)
    fitmap = np.zeros_like(m)
    fitmap[m] = fits
    near = _square_max(fitmap, k)[ring]
    ro, rz = obs[ring], grown[ring]
    tau_r = vc.tau_m + vc.tau_per_z2 * rz * rz
    n = max(1, int(near.sum()))
    out["outline_edge"] = float((near & (ro > rz + tau_r)).sum() / n)
    out["outline_front"] = float((near & (ro > 0) & (ro < rz - tau_r)).sum() / n)
    if dc.outline_crease_deg > 0:
        goes_on = near & (ro > 0) & (np.abs(ro - rz) <= tau_r)
        if plane is not None and goes_on.any():
            vv, uu = np.nonzero(ring)
            i = np.flatnonzero(goes_on)
            goes_on[i] = _plane_distance(plane, ro[i], u0 + uu[i] * s, v0 + vv[i] * s) > plane[2]
        if goes_on.any():
            out["unbent"] = _unbent_share(depth, intr, box, fitmap, ring, goes_on, k, dc)
    return out


def observed_normals(depth: np.ndarray, intr, u: np.ndarray, v: np.ndarray, box_px: int,
                     baseline_px: int) -> np.ndarray:
    """Unit normals (N, 3) of the observed surface at the pixels ``(u, v)`` (N,), facing the camera:
    the depth averaged over a ``box_px`` square (pixels without depth left out) at the four pixels
    +- ``baseline_px`` along each image axis, deprojected, and the cross product of the two
    differences; 0 where one of the four squares has less than 60 % of its pixels with depth or
    lies off the image. Taken only where needed (a few hundred pixels per answer)."""
    H, W = depth.shape
    r = box_px // 2
    dy, dx = np.mgrid[-r:r + 1, -r:r + 1]
    dy, dx = dy.ravel(), dx.ravel()
    d = baseline_px
    pts, ok = [], np.ones(len(u), bool)
    for ou, ov in ((d, 0), (-d, 0), (0, d), (0, -d)):
        uu, vv = u + ou, v + ov
        inside = (uu - r >= 0) & (uu + r < W) & (vv - r >= 0) & (vv + r < H)
        z = depth[np.clip(vv[:, None] + dy, 0, H - 1), np.clip(uu[:, None] + dx, 0, W - 1)]
        known = z > 0
        n = known.sum(axis=1)
        ok &= inside & (n >= 0.6 * len(dy))
        zm = np.where(known, z, 0.0).sum(axis=1) / np.maximum(n, 1)
        pts.append(np.column_stack([(uu - intr.cx) * zm / intr.fx, (vv - intr.cy) * zm / intr.fy, zm]))
    nrm = np.cross(pts[0] - pts[1], pts[2] - pts[3])
    nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-12)
    nrm[nrm[:, 2] > 0] *= -1.0
    nrm[~ok] = 0.0
    return nrm


def _unbent_share(depth, intr, box, fitmap: np.ndarray, ring: np.ndarray, goes_on: np.ndarray, k: int,
                  dc: DecisionConfig) -> float:
    """Of the ring pixels where the surface goes on (``goes_on``, over ``ring``'s pixels of the
    render grid ``box = (u0, v0, s)``), the share whose observed normal (:func:`observed_normals`)
    lies within ``outline_crease_deg`` of the mean observed normal of the fitting pixels (``fitmap``) within
    ``k`` grid steps; a pixel without a normal (too little depth around it) counts as bent (no
    evidence for one surface)."""
    u0, v0, s = box
    vv, uu = np.nonzero(ring)
    i = np.flatnonzero(goes_on)
    gv, gu = vv[i], uu[i]
    at = np.zeros(fitmap.shape, bool)
    at[gv, gu] = True
    beside = fitmap & _square_max(at, k)
    fv, fu = np.nonzero(beside)
    nrm = observed_normals(depth, intr, u0 + np.concatenate([gu, fu]) * s, v0 + np.concatenate([gv, fv]) * s,
                           dc.outline_crease_box_px, dc.outline_crease_baseline_px)
    a, nf = nrm[:len(gv)], nrm[len(gv):]
    # the sum of the fitting pixels' normals within k grid steps of each ring pixel (a square box sum)
    grid = np.zeros(fitmap.shape + (3,))
    grid[fv, fu] = nf
    c = np.cumsum(np.cumsum(np.pad(grid, ((1, 0), (1, 0), (0, 0))), axis=0), axis=1)
    h, w = fitmap.shape
    a0, a1 = np.clip(gv - k, 0, h), np.clip(gv + k + 1, 0, h)
    b0, b1 = np.clip(gu - k, 0, w), np.clip(gu + k + 1, 0, w)
    b = c[a1, b1] - c[a0, b1] - c[a1, b0] + c[a0, b0]
    nb = np.linalg.norm(b, axis=1)
    cos = np.sum(a * b, axis=1) / np.maximum(nb, 1e-12)
    flat = (nb > 1e-6) & (np.linalg.norm(a, axis=1) > 0.5) & (cos >= np.cos(np.radians(dc.outline_crease_deg)))
    return float(flat.sum() / len(i))


def answer_confidence(confidence: float, f: dict, dc: DecisionConfig) -> float:
    """P(pose right) recalibrated (session 15): a logistic of (1, the logit of the first-stage
    ``confidence`` (:func:`_confidence`), ``residual``, ``outline_edge``, ``outline_front``,
    ``tight_fit``) (:func:`answer_features`), ``decision.answer_weights`` fitted on the refined
    detections of the tuning seeds 1000-1047 (docs/perception.md, "Session 15")."""
    x = answer_design(confidence, f)
    return float(1.0 / (1.0 + np.exp(-float(np.dot(dc.answer_weights, x)))))


def answer_design(confidence: float, f: dict) -> np.ndarray:
    """The inputs (N_ANSWER_FEATURES,) of :func:`answer_confidence`: 1, the logit of the
    first-stage ``confidence``, and ``residual``, ``outline_edge``, ``outline_front``, ``tight_fit``
    of ``f`` (:func:`answer_features`; ``cell bench perception --clutter --calibrate-answer`` fits
    their weights)."""
    c = min(max(confidence, 1e-9), 1 - 1e-9)
    return np.array([1.0, np.log(c / (1 - c)), f["residual"], f["outline_edge"], f["outline_front"], f["tight_fit"]])


def _recalibrated(tpl, d: Detection, depth, intr, cfg: ClutterLocalisationConfig, exclude_mask,
                  plane=None) -> Detection:
    """``d`` with its answer features and the recalibrated confidence (:func:`answer_confidence` of
    :func:`answer_first_stage`; ``d.confidence`` is ``_refine``'s first-stage one)."""
    f = answer_features(tpl, d.object2camera, depth, intr, cfg, exclude_mask, plane)
    d = replace(d, **f)
    return replace(d, confidence=answer_confidence(answer_first_stage(d.confidence, d, cfg.decision), f, cfg.decision))


def answer_first_stage(confidence: float, d: Detection, dc: DecisionConfig) -> float:
    """The first-stage ``confidence`` (:func:`_confidence` of ``d``'s counts) with the outline
    continuation (and the part of it in the part's colour) scaled by ``d.unbent`` (session 19): at
    the answer only the outline where the observed surface goes on *without a crease* is evidence
    of a pose pasted into a larger face; where it bends, a neighbour is flush with the part. The
    logit moves by the continuation weights times the change; with ``unbent`` 1 (``outline_crease_deg``
    0) it is ``confidence`` itself."""
    w = dc.confidence_weights
    cont = d.continuation * d.unbent
    shift = w[4] * (cont - d.continuation) + w[7] * (min(d.colour_continuation, cont) - d.colour_continuation)
    if shift == 0.0:
        return confidence
    c = min(max(confidence, 1e-12), 1 - 1e-12)
    return float(1.0 / (1.0 + np.exp(-(np.log(c / (1 - c)) + shift))))


def same_answer(tpl, a: np.ndarray, b: np.ndarray, dc: DecisionConfig) -> bool:
    """Whether poses ``a`` and ``b`` (object2camera (4, 4)) of the part are one answer for the
    decision (so ``b`` is no rival of ``a``): ADD modulo the part's equivalents within
    ``distinct_diameters`` x d, and with ``equivalent_orbits`` also the same *set* of poses reached
    through the equivalents — every ``a @ e`` within that distance of some ``b @ e'`` and back
    (the Hausdorff distance of the two orbits, each member's distance modulo nothing but the exact
    turn). The equivalents are found by a tolerance (2 mm mean, 10 mm at the 98 % quantile), so the
    relation is not transitive: the foam brick's 92.8° turn about its long axis and its refined
    end-over-end turn are equivalents each, their composition lies 3.5-3.9 mm (mean) off the
    surface and is none (tuning seed 1094: the answer one equivalent from a right detection was
    two from the truth). With the orbits compared, two poses are one answer only when whatever
    equivalent the truth is of one, it is one of the other too (up to the tolerance)."""
    lim = dc.distinct_diameters * tpl.diameter
    if tpl.continuous or not dc.equivalent_orbits:
        return _pose_distance(tpl, a, b, tpl.equivalents) <= lim
    if _pose_distance(tpl, a, b, tpl.equivalents) > lim:
        return False
    e = np.asarray(tpl.equivalents)
    pa, pb = _add_points_turned(tpl, a, e), _add_points_turned(tpl, b, e)  # (S, P, 3) each
    d = np.linalg.norm(pa[:, None] - pb[None, :], axis=3).mean(axis=2)    # (S, S) ADD [m]
    return bool(d.min(axis=1).max() <= lim and d.min(axis=0).max() <= lim)


def _pose_distance(tpl, a: np.ndarray, b: np.ndarray, turns: list | None = None) -> float:
    """ADD [m] between two poses of the part modulo its discrete symmetries, or modulo ``turns``
    (4, 4) when given (ADD-S for a part with a continuous symmetry): how far apart two answers are."""
    if tpl.continuous:
        return _add_s(tpl, a, b)
    g = tpl.symmetries_array if turns is None else np.asarray(turns)
    return _add_between(_add_points_at(tpl, a), _add_points_turned(tpl, b, g))


def _add_points_at(tpl, a: np.ndarray) -> np.ndarray:
    """The template's ADD points (P, 3) at pose ``a`` (4, 4)."""
    return tpl.add_points @ a[:3, :3].T + a[:3, 3]


def _add_points_turned(tpl, b: np.ndarray, turns: np.ndarray) -> np.ndarray:
    """The ADD points (S, P, 3) at ``b @ turn`` for each of ``turns`` (S, 4, 4), all turns at once."""
    g = b @ turns
    return tpl.add_points @ g[:, :3, :3].transpose(0, 2, 1) + g[:, None, :3, 3]


def _add_between(pa: np.ndarray, pb: np.ndarray) -> float:
    """ADD [m] of the points ``pa`` (P, 3) to the nearest (by mean distance) of the sets ``pb`` (S, P, 3)."""
    return float(np.linalg.norm(pb - pa, axis=2).mean(axis=1).min())


def _add_s(tpl, a: np.ndarray, b: np.ndarray) -> float:
    """ADD-S [m] between two poses of the part: mean distance of its points at ``a`` to the
    nearest of its points at ``b`` (0 for symmetric twins)."""
    pa = tpl.add_points @ a[:3, :3].T + a[:3, 3]
    # into b's object frame, then nearest model point
    q = (pa - b[:3, 3]) @ b[:3, :3]
    return float(tpl.add_tree.query(q)[0].mean())


def _support_plane(pts: np.ndarray, f: SceneFeatureConfig):
    """The dominant plane (normal (3,) towards the camera, offset) when it holds at least
    ``plane_min_share`` of the points, else None (no table in view): :func:`fit_support_plane`
    on every ``len(pts) // plane_max_points``-th point."""
    step = max(1, len(pts) // f.plane_max_points)
    return fit_support_plane(pts[::step], f.plane_distance_m, f.plane_iterations, f.plane_min_share, f.plane_seed)


def fit_support_plane(pts: np.ndarray, distance_m: float, iterations: int, min_share: float, seed: int):
    """RANSAC plane of the points ``pts`` (N, 3) [m], the same from run to run (session 17).

    ``iterations`` planes through 3 points drawn by ``numpy.random.default_rng(seed)``; the one
    with the most points within ``distance_m`` wins (the first of equals), its inliers are fitted
    by least squares (SVD), and the points within ``distance_m`` of that plane fitted once more.
    open3d's ``segment_plane`` did this before, but with two threads it drew its samples per
    thread: called six times on one frame it gave different planes despite
    ``open3d.utility.random.seed(0)``, and the whole localisation changed with them (the scene
    cloud above the plane, the votes, the answers: ±3-4 answers of 108 between two runs).

    Returns
    -------
    (normal (3,), offset) or None
        ``normal · p + offset`` is the signed distance [m], positive towards the camera (the
        origin); None when fewer than ``min_share`` of the points lie within ``distance_m`` of
        the best sampled plane.
    """
    pts = np.asarray(pts, float)
    n_pts = len(pts)
    if n_pts < 3:
        return None
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, n_pts, size=(iterations, 3))
    a, b, c = pts[idx[:, 0]], pts[idx[:, 1]], pts[idx[:, 2]]
    nrm = np.cross(b - a, c - a)
    norm = np.linalg.norm(nrm, axis=1)
    ok = norm > 1e-12  # three collinear (or repeated) points span no plane
    nrm = nrm[ok] / norm[ok, None]
    off = -(nrm * a[ok]).sum(axis=1)
    if not len(nrm):
        return None
    from .surface_kernel import plane_inlier_counts

    pts = np.ascontiguousarray(pts)
    counts = plane_inlier_counts(pts, np.ascontiguousarray(nrm), np.ascontiguousarray(off), float(distance_m))
    best = int(np.argmax(counts))  # the first of equals
    if counts[best] < min_share * n_pts:
        return None
    inl = np.abs(pts @ nrm[best] + off[best]) < distance_m
    for _ in range(2):  # least squares on the inliers, then on the inliers of that plane
        q = pts[inl]
        ctr = q.mean(axis=0)
        n = np.linalg.svd(q - ctr, full_matrices=False)[2][2]
        d = -float(n @ ctr)
        inl = np.abs(pts @ n + d) < distance_m
        if inl.sum() < 3:
            break
    if d < 0:
        n, d = -n, -d
    return n, d


def _rodrigues(w: np.ndarray) -> np.ndarray:
    """Rotation matrices (H, 3, 3) of the rotation vectors ``w`` (H, 3) [rad]."""
    th = np.linalg.norm(w, axis=1)
    k = w / np.maximum(th, 1e-12)[:, None]
    kx = np.zeros((len(w), 3, 3))
    kx[:, 0, 1], kx[:, 0, 2], kx[:, 1, 2] = -k[:, 2], k[:, 1], -k[:, 0]
    kx[:, 1, 0], kx[:, 2, 0], kx[:, 2, 1] = k[:, 2], -k[:, 1], k[:, 0]
    s, c = np.sin(th)[:, None, None], np.cos(th)[:, None, None]
    return np.eye(3) + s * kx + (1 - c) * kx @ kx


def align_hypotheses(poses: np.ndarray, model_pts: np.ndarray, model_nrm: np.ndarray, centre: np.ndarray,
                     depth: np.ndarray, intr, distances, damping: float) -> np.ndarray:
    """A few projective point-to-plane ICP steps for every hypothesis at once.

    Each camera-facing model point is paired with the observed point on its own pixel (the
    depth image is the correspondence search), kept when the two are within the step's radius
    along the ray: a model point behind an occluder (observed much nearer) or over a hole takes
    no part, so an occluder does not pull the part towards the camera.

    Parameters
    ----------
    poses : ndarray, shape (H, 4, 4)
        object2camera hypotheses (the votes, off by the vote quantisation).
    model_pts, model_nrm : ndarray, shape (K, 3)
        Sparse model points and unit normals (object frame).
    centre : ndarray, shape (3,)
        The model's centre (object frame) [m]: rotations are linearised about it, which keeps
        rotation and translation apart in the normal equations.
    depth : ndarray, shape (H_img, W_img)
        Observed depth [m], 0 = none; ``intr`` its intrinsics.
    distances : sequence of float
        Correspondence radius [m] of each step (one linearised solve per step).
    damping : float
        Levenberg-Marquardt damping, a share of the diagonal of the normal equations: a face
        seen alone leaves directions unconstrained, where an undamped solve jumps away.

    Returns
    -------
    ndarray, shape (H, 4, 4)
        The aligned poses; a hypothesis with fewer than 6 correspondences is left where it is.
    """
    poses = poses.copy()
    h = len(poses)
    for dist in distances:
        r, t = poses[:, :3, :3], poses[:, :3, 3]
        rt = r.transpose(0, 2, 1)
        # matmul rather than einsum: several times faster on these (H, K, 3) batches
        x = model_pts @ rt + t[:, None, :]
        n = model_nrm @ rt
        z = x[..., 2]
        zs = np.where(z > 1e-3, z, 1.0)
        u = np.round(intr.fx * x[..., 0] / zs + intr.cx).astype(np.int64)
        v = np.round(intr.fy * x[..., 1] / zs + intr.cy).astype(np.int64)
        ok = ((n * x).sum(axis=-1) < 0) & (z > 1e-3) & (u >= 0) & (u < intr.width) \
            & (v >= 0) & (v < intr.height)
        d = np.where(ok, depth[np.clip(v, 0, intr.height - 1), np.clip(u, 0, intr.width - 1)], 0.0)
        ok &= (d > 0) & (np.abs(d - z) <= dist)
        q = np.stack([(u - intr.cx) * d / intr.fx, (v - intr.cy) * d / intr.fy, d], axis=-1)
        w = ok.astype(float)
        c = (r @ centre) + t
        res = ((x - q) * n).sum(axis=-1) * w
        jac = np.concatenate([np.cross(x - c[:, None, :], n), n], axis=2) * w[..., None]
        a = jac.transpose(0, 2, 1) @ jac
        diag = np.einsum("hii->hi", a)
        a += (damping * diag + 1e-12)[:, :, None] * np.eye(6)
        b = -(jac.transpose(0, 2, 1) @ res[..., None])[..., 0]
        enough = ok.sum(axis=1) >= 6
        step = np.zeros((h, 6))
        step[enough] = np.linalg.solve(a[enough], b[enough][..., None])[..., 0]
        dr = _rodrigues(step[:, :3])
        # x' = dr (x - c) + c + dt
        poses[:, :3, :3] = dr @ r
        poses[:, :3, 3] = (dr @ (t - c)[..., None])[..., 0] + c + step[:, 3:]
    return poses
