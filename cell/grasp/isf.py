"""Iterative surface fitting: the ISF baseline and LfD-ISF (paper §3.2.1, Eq. 3-9, Algorithm 1).

The unknowns are the gripper pose ``gripper2object`` (R, t) and the pad opening ``d``. Each
iteration re-matches the pad samples to the object (only to the contact region for LfD-ISF),
solves the linearised pose step (Eq. 6-8) with the opening fixed, then the closed-form opening
step (Eq. 9) with the pose fixed, and stops when the error change drops below Δerr.

Units: metres and radians inside; errors are reported in mm as in Table 1.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numba import njit
from scipy.cluster.vq import kmeans2

from ..config import load_dataclass
from ..errors import InvalidDemonstration, PlanningFailed
from ..model.gripper import ParallelGripper
from ..model.object import ObjectModel, ObjectSamplingConfig
from ..transforms import check_transform, rotation_from_rotvec, angle_between
from . import kernel
from .equations import rotation_from_rotvec as rotation_from_rotvec_nb
from .equations import (approach_penalty_rows, finger_displacement, fitting_error_terms,  # noqa: F401 (re-exported)
                        linearised_rotation, solve_pose_step, surface_normal_equations)
from .kernel import F_D0, F_D_HI, F_D_LO, object_tree
from .scalar import cross3
from .kernel import refine_loop as refine_loop_kernel
from .skill import (_PLANE_JOINTS, Skill, _hand_skill_kernel, _hand_skill_record, _landmarks_ok, sample_columns,
                    skill_from_hand)

_INDEX_JOINTS = _PLANE_JOINTS["index"]

# ----------------------------------------------------------------------------------------
# configuration and result records
# ----------------------------------------------------------------------------------------


@dataclass(frozen=True)
class MetricConfig:
    lambda_mm: float


@dataclass(frozen=True)
class LfdConfig:
    omega: float
    normal_weight: float
    damping: float
    max_step_m: float
    max_step_rad: float
    max_iterations: int
    delta_err: float
    patience: int
    polish: bool
    match_radius: float
    open_clearance: float
    anchor_weight: float
    match_neighbours: int
    opposing_cos: float


@dataclass(frozen=True)
class IsfConfig:
    clusters: int
    max_restarts: int
    accept_E_total_mm: float
    min_contact_share: float
    contact_tol: float
    seed: int


@dataclass(frozen=True)
class LfdResampleConfig:
    """LfD-ISF's way out of a local optimum (see :func:`plan_lfd`)."""

    accept_E_total_mm: float
    spins_deg: tuple[float, ...]
    max_approach_deg: float
    max_offset_m: float


@dataclass(frozen=True)
class PlannerConfig:
    object_sampling: ObjectSamplingConfig
    metric: MetricConfig
    lfd: LfdConfig
    lfd_resample: LfdResampleConfig
    isf: IsfConfig


def load_planner_config(path: str | Path) -> PlannerConfig:
    """Planner parameters of a planner file (``config/planner.yaml``)."""
    return load_dataclass(PlannerConfig, path)


@dataclass
class GraspResult:
    """A planned grasp.

    Attributes
    ----------
    gripper2object : ndarray, shape (4, 4)
    opening : float
        Distance between the pad faces [m].
    E_p_mm, E_n, E_total_mm : float
        Table 1 metric (:func:`surface_fitting_error`).
    iterations : int
        Algorithm 1 iterations (summed over restarts for ISF).
    time_s : float
        Wall time of the whole plan [s].
    method : str
        "lfd" or "isf".
    internal : bool
    restarts : int
        Initial poses tried (ISF guided sampling; 1 for LfD).
    converged : bool
        Error change fell below Δerr within the iteration budget.
    contact_share : tuple of float
        Share of each finger's pad samples within ``contact_tol`` of the surface.
    target_share : tuple of float, optional
        The same share counting only samples whose nearest surface sample lies in the fit's
        phase-1 target set (the contact region for LfD-ISF; :func:`region_share` at the result,
        from the loop's own last match); None when the fit had no target set.
    """

    gripper2object: np.ndarray
    opening: float
    E_p_mm: float
    E_n: float
    E_total_mm: float
    iterations: int
    time_s: float
    method: str
    internal: bool = False
    restarts: int = 1
    converged: bool = True
    contact_share: tuple[float, float] = (0.0, 0.0)
    history: list = field(default_factory=list)
    target_share: tuple[float, float] | None = None

    def pads(self, gripper: ParallelGripper) -> list[dict]:
        """The two pad centres in the object frame with their face normals (m, unit)."""
        r, t = self.gripper2object[:3, :3], self.gripper2object[:3, 3]
        c = gripper.pad_centers(self.opening) @ r.T + t
        n_local = np.array([[0.0, -1.0, 0.0], [0.0, 1.0, 0.0]]) * (-1.0 if self.internal else 1.0)
        n = n_local @ r.T
        return [{"center": c[i].tolist(), "normal": n[i].tolist()} for i in range(2)]

    def to_dict(self, gripper: ParallelGripper) -> dict:
        return {
            "method": self.method,
            "gripper2object": self.gripper2object.tolist(),
            "opening_m": self.opening,
            "E_p_mm": self.E_p_mm,
            "E_n": self.E_n,
            "E_total_mm": self.E_total_mm,
            "iterations": self.iterations,
            "time_s": self.time_s,
            "restarts": self.restarts,
            "converged": self.converged,
            "internal": self.internal,
            "pads": self.pads(gripper),
        }


# ----------------------------------------------------------------------------------------
# the equations
# ----------------------------------------------------------------------------------------


class PadLayout:
    """Pad samples of both fingers in the gripper frame, arranged so that their object-frame
    positions at any pose and opening cost one small matrix product (the hot loop of refine).

    Attributes
    ----------
    grid : ndarray, shape (2M, 3)
        Pad-face samples at zero opening (finger 1 first) [m].
    side : ndarray, shape (2M,)
        +0.5 for finger 1, -0.5 for finger 2: a sample sits at ``grid + side * d * v``.
    normals : ndarray, shape (2M, 3)
        Pad-face normals in the gripper frame.
    finger : ndarray of int, shape (2M,)
    """

    def __init__(self, gripper: ParallelGripper, internal: bool = False):
        p, n, j = gripper.pad_points(0.0, internal)
        self.grid, self.normals, self.finger = p, n, j
        self.side = np.where(j == 1, 0.5, -0.5)
        self.v = gripper.closing_axis

    def in_object(self, gripper2object: np.ndarray, opening: float):
        """Points (2M, 3) [m] and normals (2M, 3) in the object frame."""
        r, t = gripper2object[:3, :3], gripper2object[:3, 3]
        # local = grid + side·d·v, folded into the translation per finger: one product
        return self.grid @ r.T + (t + (self.side * opening)[:, None] * (r @ self.v)), self.normals @ r.T


def pad_samples_in_object(gripper: ParallelGripper, gripper2object: np.ndarray, opening: float,
                          internal: bool = False):
    """Pad samples of both fingers in the object frame.

    Returns points (2M, 3) [m], normals (2M, 3), finger index (2M,) in {1, 2}.
    """
    p, n, j = gripper.pad_points(opening, internal)
    r, t = gripper2object[:3, :3], gripper2object[:3, 3]
    return p @ r.T + t, n @ r.T, j


def fitting_error_at(obj: ObjectModel, p: np.ndarray, n_p: np.ndarray, lambda_mm: float):
    """Eq. 3 as the Table 1 metric for pad samples ``p`` (M, 3) [m] with normals ``n_p``.

    Each sample is matched to its nearest object surface point over the whole object with no
    distance cut-off: ``E_p = mean |(p − q)·n_q|`` [mm], ``E_n = mean (1 + n_p·n_q)``,
    ``E_total = E_p + λ E_n`` [mm] (:func:`cell.grasp.equations.fitting_error_terms`).
    """
    _, idx = obj.query(p)
    p = np.ascontiguousarray(p, dtype=np.float64)
    return fitting_error_terms(p, np.ascontiguousarray(n_p, dtype=np.float64), obj.points[idx], obj.normals[idx],
                               float(lambda_mm))


def surface_fitting_error(obj: ObjectModel, gripper: ParallelGripper, gripper2object: np.ndarray,
                          opening: float, lambda_mm: float, internal: bool = False):
    """Eq. 3 as the Table 1 metric, the same for every method (see :func:`fitting_error_at`),
    over all pad samples of both fingers of ``gripper`` at ``gripper2object`` and ``opening``.

    Returns
    -------
    (E_p_mm, E_n, E_total_mm) : tuple of float
    """
    p, n_p, _ = pad_samples_in_object(gripper, gripper2object, opening, internal)
    return fitting_error_at(obj, p, n_p, lambda_mm)


# ----------------------------------------------------------------------------------------
# Algorithm 1
# ----------------------------------------------------------------------------------------


def prepare_object(obj: ObjectModel, cfg: PlannerConfig, clusters: bool = True,
                   gripper: ParallelGripper | None = None) -> None:
    """Per-object work of every planner, done once per object and outside any timed region:
    the nearest-sample index of the fused loop (:func:`cell.grasp.kernel.object_tree`), the
    phase-1 mask of a fit without targets (:func:`_no_targets`: ISF's), the object's KD-trees
    (:meth:`ObjectModel.query`: metric, region share, painting) and ISF's guided-sampling
    clusters (:func:`isf_clusters`; ``clusters=False`` skips them, for a cell that plans LfD-ISF
    only). With ``gripper``, also the references :func:`plan_lfd_hand` hands its compiled call
    for this (gripper, config) (:func:`_lfd_hand_args`); without it the first hand plan on the
    object builds them, inside its call (~25-80 µs right after another method's call)."""
    object_tree(obj)
    sample_columns(obj)
    _no_targets(obj)
    if clusters:
        isf_clusters(obj, cfg)
    if gripper is not None:
        _lfd_hand_args(obj, gripper, cfg)
    obj.kdtree
    obj.query(obj.points[:1])


def _no_targets(obj: ObjectModel) -> np.ndarray:
    """The phase-1 mask (N,) of a fit without a target set (ISF): all False, the same for every
    call on ``obj``, so kept on it (per-object work, :func:`prepare_object`). The loop only reads
    it."""
    m = obj.__dict__.get("_no_targets")
    if m is None or m.shape[0] != len(obj.points):
        m = obj.__dict__["_no_targets"] = np.zeros(len(obj.points), np.bool_)
    return m


def refine(obj: ObjectModel, gripper: ParallelGripper, gripper2object_init: np.ndarray,
           opening_init: float, cfg: PlannerConfig, skill: Skill | None = None,
           internal: bool = False, target_indices: np.ndarray | None = None,
           use_approach: bool = True, method: str = "lfd", lock_depth: bool = False) -> GraspResult:
    """Algorithm 1 from one initial pose.

    Each iteration re-matches the pad samples (phase 1: the nearest of ``match_neighbours``
    candidates within ``match_radius`` that lies in the target region and whose normal opposes
    the pad's, ``n_pad · n_obj < opposing_cos``), takes the pose step of Eq. 8 (the point and
    normal rows of Eq. 3, the approach rows of Eq. 7, the anchor and a Levenberg damping) inside a
    trust region, the opening step of Eq. 9 on the same correspondences, and evaluates Eq. 3
    over all pad samples; it stops when the error has not fallen by ``delta_err`` for
    ``patience`` iterations and keeps the best iterate. Phase 2 ("polish") matches every pad
    sample to its nearest surface point as the Table 1 metric does, so samples hanging over an
    edge pull the pad back onto the face; pairs whose normals do not oppose keep their point
    row but get no normal row. The loop runs compiled (:func:`cell.grasp.kernel.refine_loop`).

    Parameters
    ----------
    gripper2object_init : ndarray, shape (4, 4)
    opening_init : float [m]
    skill : Skill, optional
        Gives the approach penalty (Eq. 5), the grasp-point anchor and, unless
        ``target_indices`` is given, the contact region the pads are matched to. Without it (ISF)
        pads match the whole object.
    internal : bool
        Pads face outward and open against an inner wall.
    target_indices : ndarray of int, optional
        Restrict phase-1 correspondences to these object points.
    use_approach : bool
        Apply the approach penalty (Table 3's method 1 turns it off).
    lock_depth : bool
        Hold the gripper origin at its initial depth along the approach (e.g. after a collision
        escape into a shallow hole, so the fit does not pull the pads back onto its floor).
    """
    t0 = time.perf_counter()
    pose = check_transform(gripper2object_init, "gripper2object_init").copy()
    if not np.isfinite(opening_init):
        raise InvalidDemonstration("initial opening is not finite")
    fit = _Fit(obj, gripper, cfg, skill, internal, target_indices, use_approach, lock_depth)
    return fit.run(pose, opening_init, method, t0)


class _Fit:
    """Everything :func:`refine` hands the compiled loop that does not depend on the start: the
    object's tree, the phase-1 target mask (object order), the pad layout, the damping and the
    parameter vectors. A planner that tries several starts on one call (LfD-ISF's turned
    starts, ISF's guided samples) builds it once per call and runs it per start: the same
    numbers reach the kernel, without re-deriving them for every start."""

    def __init__(self, obj: ObjectModel, gripper: ParallelGripper, cfg: PlannerConfig, skill: Skill | None,
                 internal: bool, target_indices: np.ndarray | None, use_approach: bool, lock_depth: bool,
                 mask: np.ndarray | None = None):
        # mask: the (object-order) mask of ``target_indices`` when the caller has it already
        lcfg = cfg.lfd
        self.internal = internal
        self.d_lo, self.d_hi = gripper.opening_range(internal)
        tree = object_tree(obj)
        self.tree_arrays = tree.arrays()
        self.perm = tree.perm
        if target_indices is None and skill is not None:
            target_indices = skill.contact_indices
        if target_indices is not None and mask is not None:
            self.mask = mask
        elif target_indices is not None:
            self.mask = _index_mask(len(obj.points), np.asarray(target_indices, dtype=np.int64))
        else:
            self.mask = _no_targets(obj)
        self.layout = _layout(gripper, internal)
        use_app = skill is not None and use_approach
        use_anchor = skill is not None and lcfg.anchor_weight > 0
        self.damping, fp, self.ip = _fit_params(gripper, cfg, internal, use_app, use_anchor,
                                                target_indices is not None, lock_depth)
        self.fp = fp.copy()  # run() writes the start opening into it
        self.n_app = np.asarray(skill.approach, np.float64) if use_app else _ZERO3
        self.anchor = np.asarray(skill.grasp_point, np.float64) if use_anchor else _ZERO3

    def run(self, pose: np.ndarray, opening_init: float, method: str, t0: float | None = None) -> GraspResult:
        """Algorithm 1 from ``pose`` (4, 4), a valid rigid transform the caller owns, and
        ``opening_init`` [m] (finite; clipped to the stroke)."""
        if t0 is None:
            t0 = time.perf_counter()
        layout, fp = self.layout, self.fp
        # min/max: the same value as np.clip for a finite float, without its call cost
        fp[kernel.F_D0] = min(max(float(opening_init), self.d_lo), self.d_hi)
        origin = pose[:3, 3].copy()
        return self.result(kernel.refine_loop(
            *self.tree_arrays, self.mask, self.perm, layout.grid, layout.normals, layout.side, layout.finger, layout.v,
            pose,
            self.damping, self.n_app, self.anchor, origin, fp, self.ip), method, t0)

    def result(self, out: tuple, method: str, t0: float) -> GraspResult:
        """The :class:`GraspResult` of one :func:`cell.grasp.kernel.refine_loop` return ``out``."""
        return _loop_result(out, method, t0, self.internal, bool(self.ip[kernel.I_HAS_MASK]))


def _loop_result(out: tuple, method: str, t0: float, internal: bool, has_mask: bool) -> GraspResult:
    """The :class:`GraspResult` of one :func:`cell.grasp.kernel.refine_loop` return ``out``
    (``has_mask``: the fit had a target set, so the target share is kept)."""
    pose, d, (e_p, e_n, e_tot), share, tshare, history, total_it, converged = out
    return GraspResult(pose, float(d), float(e_p), float(e_n), float(e_tot), int(total_it),
                       time.perf_counter() - t0, method, internal=internal, converged=bool(converged),
                       contact_share=(float(share[0]), float(share[1])), history=history.tolist(),
                       target_share=(float(tshare[0]), float(tshare[1])) if has_mask else None)


# The parameter vectors of one (planner config, gripper, kind of fit): the same for every call of
# a planner, so built once and kept on the gripper (like its pad layout) instead of filled slot by
# slot on every call of both planners; bounded, and keyed by the config object itself (held, so
# its id cannot be reused while cached). The arrays kept are read only; _Fit copies the float one.
_FIT_PARAMS_KEPT = 16


def _fit_params(gripper: ParallelGripper, cfg: PlannerConfig, internal: bool, use_app: bool, use_anchor: bool,
                has_mask: bool, lock_depth: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Damping (6,), float parameters (``kernel.N_FLOAT``,) and int parameters
    (``kernel.N_INT``,) of the compiled loop for this fit (:class:`_Fit`). The float vector is
    shared: copy it before writing a start's opening."""
    cache = gripper.__dict__.setdefault("_fit_params", {})
    key = (id(cfg), internal, use_app, use_anchor, has_mask, lock_depth)
    hit = cache.get(key)
    if hit is not None and hit[0] is cfg:
        return hit[1], hit[2], hit[3]
    lcfg = cfg.lfd
    d_lo, d_hi = gripper.opening_range(internal)
    # ω weighs a rotation residual against point residuals in metres: m pad samples with a
    # lever arm of one pad length give the two comparable weight at ω = 1.
    m_pad = len(_layout(gripper, internal).grid)
    lever2 = gripper.config.pad.length ** 2
    damping = lcfg.damping * m_pad * np.array([lever2] * 3 + [1.0] * 3)
    fp = np.empty(kernel.N_FLOAT)
    fp[kernel.F_NORMAL_WEIGHT] = lcfg.normal_weight
    fp[kernel.F_MAX_STEP_M], fp[kernel.F_MAX_STEP_RAD] = lcfg.max_step_m, lcfg.max_step_rad
    fp[kernel.F_DELTA_ERR] = lcfg.delta_err
    fp[kernel.F_MATCH_RADIUS], fp[kernel.F_OPPOSING_COS] = lcfg.match_radius, lcfg.opposing_cos
    fp[kernel.F_OMEGA] = lcfg.omega * m_pad * lever2
    fp[kernel.F_LAMBDA] = cfg.metric.lambda_mm
    fp[kernel.F_ANCHOR_W2] = lcfg.anchor_weight * m_pad
    fp[kernel.F_LOCK_W2] = 1e3 * m_pad  # stiff: the depth is a constraint, not a preference
    fp[kernel.F_CONTACT_TOL] = cfg.isf.contact_tol
    fp[kernel.F_D_LO], fp[kernel.F_D_HI] = d_lo, d_hi
    fp[kernel.F_D0] = np.nan  # written by every run
    ip = np.empty(kernel.N_INT, np.int64)
    ip[kernel.I_MAX_ITER], ip[kernel.I_PATIENCE] = lcfg.max_iterations, lcfg.patience
    ip[kernel.I_REUSE_TAIL] = 1  # exact (refine_loop); 0 only to test that it is
    ip[kernel.I_POLISH], ip[kernel.I_NEIGHBOURS] = lcfg.polish, lcfg.match_neighbours
    ip[kernel.I_HAS_MASK] = has_mask
    ip[kernel.I_USE_APPROACH], ip[kernel.I_USE_ANCHOR], ip[kernel.I_USE_LOCK] = use_app, use_anchor, lock_depth
    if len(cache) >= _FIT_PARAMS_KEPT:
        cache.clear()  # one atomic step (planners may run in several threads); rebuilt in µs
    cache[key] = (cfg, damping, fp, ip)
    return damping, fp, ip


@njit(cache=True, nogil=True)
def _index_mask(n, idx):
    """Boolean mask (n,) in object order that is True at the object indices ``idx``: the loop's
    phase-1 target mask (:func:`cell.grasp.kernel.refine_loop` reads it through the tree's
    ``perm``)."""
    out = np.zeros(n, np.bool_)
    for i in idx:
        out[i] = True
    return out


_ZERO3 = np.zeros(3)


def _layout(gripper: ParallelGripper, internal: bool) -> PadLayout:
    """The gripper's :class:`PadLayout` (kept on the gripper: it depends only on its geometry)."""
    cache = gripper.__dict__.setdefault("_pad_layouts", {})
    if internal not in cache:
        cache[internal] = PadLayout(gripper, internal)
    return cache[internal]


def _region_straddles(points: np.ndarray, normals: np.ndarray, idx: np.ndarray, gripper2object: np.ndarray,
                      gripper: ParallelGripper, opposing_cos: float, min_share: float) -> bool:
    """Whether the contact region (``points[idx]`` with outward ``normals[idx]``) offers both
    pads of a jaw at ``gripper2object`` surface that faces them (the match rule ``n_pad · n_obj
    < opposing_cos``) under at least ``min_share`` of their sample cells: a cheap test that a fit
    started there can end with both pads on the region."""
    pad = gripper.config.pad
    return bool(_straddles(points, normals, idx, np.ascontiguousarray(gripper2object, dtype=np.float64),
                           float(pad.width), float(pad.length), int(pad.samples_x), int(pad.samples_z),
                           float(opposing_cos), float(min_share)))


# How far past the pad's half length a region point is kept by :func:`_pad_band` [m]: far more
# than the rounding between a start's approach and its turned copies' (~1e-16 of the lever).
_BAND_SLACK = 1e-6


def _pad_band(points: np.ndarray, idx: np.ndarray, gripper2object: np.ndarray, gripper: ParallelGripper) -> np.ndarray:
    """The region points ``points[idx]`` (in ``idx``'s order) within half a pad length (plus
    :data:`_BAND_SLACK`) of the jaw origin along its approach (gripper z): the only ones that
    :func:`_region_straddles` can place under a pad cell at this pose or at any pose turned
    about its approach with the same origin, so the test gives the same answer on them."""
    half = 0.5 * float(gripper.config.pad.length) + _BAND_SLACK
    return _band(points, idx, np.ascontiguousarray(gripper2object[:3, 3]), np.ascontiguousarray(gripper2object[:3, 2]),
                 half)


@njit(cache=True, nogil=True)
def _band(points, idx, origin, axis, half):
    out = np.empty(idx.shape[0], np.int64)
    k = 0
    for i in idx:
        s = ((points[i, 0] - origin[0]) * axis[0] + (points[i, 1] - origin[1]) * axis[1]
             + (points[i, 2] - origin[2]) * axis[2])
        out[k] = i
        k += np.int64(abs(s) <= half)
    return out[:k]


@njit(cache=True, nogil=True)
def _straddles(points, normals, idx, pose, width, length, sx, sz, opposing_cos, min_share):
    # the pad face as its sx × sz cells, in the jaw's x and z; finger 1 sits on +y and looks
    # along -y: it needs surface on +y whose normal has +y
    hit = np.zeros((2, sx * sz), np.bool_)
    count = np.zeros(2, np.int64)
    need = min_share * sx * sz
    for i in idx:
        dx, dy, dz = points[i, 0] - pose[0, 3], points[i, 1] - pose[1, 3], points[i, 2] - pose[2, 3]
        lx = dx * pose[0, 0] + dy * pose[1, 0] + dz * pose[2, 0]
        ly = dx * pose[0, 1] + dy * pose[1, 1] + dz * pose[2, 1]
        lz = dx * pose[0, 2] + dy * pose[1, 2] + dz * pose[2, 2]
        cx = int(np.floor((lx / width + 0.5) * sx))
        cz = int(np.floor((lz / length + 0.5) * sz))
        if cx < 0 or cx >= sx or cz < 0 or cz >= sz:
            continue
        ny = normals[i, 0] * pose[0, 1] + normals[i, 1] * pose[1, 1] + normals[i, 2] * pose[2, 1]
        side = -1
        if ly > 0.0 and ny > -opposing_cos:
            side = 0
        elif ly < 0.0 and ny < opposing_cos:
            side = 1
        if side >= 0 and not hit[side, cx * sz + cz]:
            hit[side, cx * sz + cz] = True
            count[side] += 1
            # both pads covered enough: the rest of the region cannot change the answer
            if count[0] >= need and count[1] >= need:
                return True
    return count[0] >= need and count[1] >= need


def region_share(obj: ObjectModel, gripper: ParallelGripper, gripper2object: np.ndarray, opening: float,
                 region: np.ndarray, tol: float, internal: bool = False) -> tuple[float, float]:
    """Share of each finger's pad samples within ``tol`` [m] of the surface whose nearest surface
    sample lies in ``region`` (boolean mask over the object's samples)."""
    p, _, j = pad_samples_in_object(gripper, gripper2object, opening, internal)
    dist, idx = obj.query(p)
    hit = (dist <= tol) & region[np.minimum(idx, len(region) - 1)]
    return float(np.mean(hit[j == 1])), float(np.mean(hit[j == 2]))


# ----------------------------------------------------------------------------------------
# the two planners
# ----------------------------------------------------------------------------------------


def initial_pose_from_skill(obj: ObjectModel, skill: Skill) -> np.ndarray:
    """Algorithm 1 line 3: start at the hand-plane pose.

    The rotation is the hand plane's (X, Y, Z). The hand-plane origin sits at the thumb and index
    roots, a few cm behind the fingertips, so it is slid within the plane to the grasp point
    (between the fingertips): the pads then start where the human pinched, not behind it.
    For region demonstrations the frame is built from the approach and the region's own plane.
    """
    z = skill.approach
    if skill.hand_plane is not None:
        # the grasp point (between the fingertips) projected onto the hand plane, in one
        # compiled call (this runs on every demonstration, inside the timed plan)
        pose = _EYE4.copy()
        _hand_start(skill.hand_plane.hand2object, np.ascontiguousarray(skill.grasp_point, dtype=np.float64), pose)
        return pose
    else:
        if skill.closing_axis is not None:
            y = skill.closing_axis - (skill.closing_axis @ z) * z
        else:
            # The fingers close along the direction the painted faces look: the dominant
            # eigenvector of Σ n nᵀ of the region's normals, perpendicular to the approach.
            n = obj.normals[skill.contact_indices]
            n = n - np.outer(n @ z, z)
            w, vec = np.linalg.eigh(n.T @ n)
            y = vec[:, -1]
        if np.linalg.norm(y) < 1e-9:
            raise InvalidDemonstration("cannot infer a closing axis perpendicular to the approach")
        y /= np.linalg.norm(y)
        x = cross3(y, z)
        rot = np.column_stack([x, y, z])
        t = skill.grasp_point.copy()
    pose = np.eye(4)
    pose[:3, :3], pose[:3, 3] = rot, t
    return pose


_EYE4 = np.eye(4)


@njit(cache=True, nogil=True)
def _hand_start(hand2object, grasp_point, pose):
    """The start of :func:`initial_pose_from_skill` for a hand demonstration into ``pose``
    (4, 4, identity on entry): the hand plane's rotation, and the grasp point ``g`` moved along
    the plane normal ``x`` onto the plane, ``g − x ((g − o)·x)`` (``np.dot``, as numpy's ``@``
    takes it)."""
    x = np.ascontiguousarray(hand2object[:3, 0])
    dg = np.empty(3)
    for r in range(3):
        dg[r] = grasp_point[r] - hand2object[r, 3]
    s = np.dot(dg, x)
    for r in range(3):
        for c in range(3):
            pose[r, c] = hand2object[r, c]
        pose[r, 3] = grasp_point[r] - x[r] * s


def initial_opening(obj: ObjectModel, gripper: ParallelGripper, skill: Skill, gripper2object: np.ndarray,
                    cfg: PlannerConfig) -> float:
    """Initial opening: the demonstrated hand aperture (thumb tip to index tip) plus a clearance
    on each side, so the pads start around what the human pinched (a bowl's rim, not the whole
    bowl). Region demonstrations use the region's width along the closing axis instead; an
    internal grasp starts inside the region. Clipped to the stroke."""
    c = cfg.lfd.open_clearance
    if skill.internal:
        lo, _ = _offset_range(obj.points, skill.contact_indices, gripper2object[:3, 3].copy(), gripper2object[:3, 1].copy())
        width = 2.0 * lo - 2.0 * c
    elif skill.aperture is not None:
        width = skill.aperture + 2.0 * c
    else:
        _, hi = _offset_range(obj.points, skill.contact_indices, gripper2object[:3, 3].copy(), gripper2object[:3, 1].copy())
        width = 2.0 * hi + 2.0 * c
    lo, hi = gripper.opening_range(skill.internal)
    # min/max: np.clip's value for a float, without its call cost (a turned start pays it)
    return float(min(max(width, lo), hi))


@njit(cache=True, nogil=True)
def _offset_range(points, idx, origin, axis):
    """Smallest and largest ``|(p − origin) · axis|`` [m] over ``points[idx]``."""
    lo, hi = np.inf, 0.0
    for i in idx:
        s = abs((points[i, 0] - origin[0]) * axis[0] + (points[i, 1] - origin[1]) * axis[1]
                + (points[i, 2] - origin[2]) * axis[2])
        lo, hi = min(lo, s), max(hi, s)
    return lo, hi


def plan_lfd(obj: ObjectModel, gripper: ParallelGripper, skill: Skill, cfg: PlannerConfig,
             use_region: bool = True, use_approach: bool = True) -> GraspResult:
    """LfD-ISF (Algorithm 1) from the hand-plane pose, matched to the contact region, with the
    approach penalty. ``use_region`` / ``use_approach`` give Table 3's methods 2 / 1.

    Resampling (``cfg.lfd_resample``): when the first run ends in a local optimum (a pad out of
    contact, or E_total above ``accept_E_total_mm``) the fit is restarted with the start turned
    about the demonstrated approach by each of ``spins_deg`` — the approach and the grasp point
    are what the human showed; the turn of the fingers about the approach is what a pinch across
    a box edge gets wrong. A restart counts only if both pads touch the contact region (a share
    ``isf.min_contact_share`` of each pad's samples on it: the region is what the human showed
    too), its approach stays within ``max_approach_deg`` of the demonstration (or no farther than
    the first run's) and its pad midpoint within ``max_offset_m`` of the demonstrated grasp point
    (likewise); the lowest E_total wins, and the first accepted restart ends the search.
    """
    t0 = time.perf_counter()
    init = initial_pose_from_skill(obj, skill)
    opening0 = initial_opening(obj, gripper, skill, init, cfg)
    # one set-up for every start of this call (the region, the tree mask, the parameters)
    fit = _Fit(obj, gripper, cfg, skill, skill.internal,
               skill.contact_indices if use_region else np.arange(len(obj.points)), use_approach, False)
    return _lfd_search(obj, gripper, skill, cfg, fit, init, fit.run(init, opening0, "lfd"), use_region, t0)


def _lfd_search(obj: ObjectModel, gripper: ParallelGripper, skill: Skill, cfg: PlannerConfig, fit,
                init: np.ndarray, best: GraspResult, use_region: bool, t0: float) -> GraspResult:
    """:func:`plan_lfd` after its first run ``best`` from ``init``: the turned starts when that run
    is not accepted, then the call's totals. ``fit`` is the call's :class:`_Fit`, or (only with
    ``use_region`` and the approach on) the region's (object-order) mask, from which it is built when
    a turned start needs it."""
    rcfg = cfg.lfd_resample
    min_share = cfg.isf.min_contact_share

    def in_contact(r):
        return min(r.contact_share) >= min_share

    def accepted(r):
        return r.converged and in_contact(r) and r.E_total_mm <= rcfg.accept_E_total_mm

    if accepted(best):  # accepted at once: the median call ends here
        best.restarts = 1
        best.time_s = time.perf_counter() - t0
        return best
    if not isinstance(fit, _Fit):
        fit = _Fit(obj, gripper, cfg, skill, skill.internal, skill.contact_indices, True, False, mask=fit)

    def offset(r):
        return float(np.linalg.norm(r.gripper2object[:3, 3] - skill.grasp_point))

    region_mask = None

    def on_region(r):
        # each pad touches the demonstrated contact region, not only some other face nearby
        nonlocal region_mask
        if use_region and r.target_share is not None:
            # the fit's targets are the region: the loop counted it on its last match
            return min(r.target_share) >= min_share
        if region_mask is None:
            region_mask = np.zeros(len(obj.points), bool)
            region_mask[skill.contact_indices] = True
        return min(region_share(obj, gripper, r.gripper2object, r.opening, region_mask, cfg.isf.contact_tol,
                                skill.internal)) >= min_share

    first = best
    tried, total_it = 1, best.iterations
    if not accepted(best) and not skill.internal:
        max_app = max(rcfg.max_approach_deg, approach_error_deg(first, skill))
        max_off = max(rcfg.max_offset_m, offset(first))
        # the turned starts, their straddle tests and their openings in one compiled call
        starts, fits_region, openings = _turned_starts(obj, gripper, skill, init, rcfg.spins_deg, cfg)
        if use_region:
            # the fit's targets are the region, so the loop's own target share is the on-region
            # test: the whole search (fits, tests, choice) runs compiled, as the loop below
            layout = fit.layout
            found, out, n_runs, n_it = _turned_search(
                *fit.tree_arrays, fit.mask, fit.perm, layout.grid, layout.normals, layout.side, layout.finger, layout.v,
                fit.damping, fit.n_app, fit.anchor, fit.fp, fit.ip, starts, fits_region, openings,
                np.ascontiguousarray(skill.approach, np.float64), np.ascontiguousarray(skill.grasp_point, np.float64),
                np.array([min_share, max_app, max_off, rcfg.accept_E_total_mm, best.E_total_mm]), in_contact(best))
            if found:
                best = fit.result(out, "lfd", t0)
            tried, total_it = tried + n_runs, total_it + n_it
            starts = starts[:0]  # searched
        for s in range(len(starts)):
            if not fits_region[s]:
                continue  # no region on one side of this jaw: its fit cannot count, skip it
            r = fit.run(starts[s], float(openings[s]), "lfd")
            tried, total_it = tried + 1, total_it + r.iterations
            if not (in_contact(r) and approach_error_deg(r, skill) <= max_app and offset(r) <= max_off
                    and on_region(r)):
                continue
            if not in_contact(best) or r.E_total_mm < best.E_total_mm:
                best = r
            if accepted(r):
                break
    best.iterations, best.restarts = total_it, tried
    best.time_s = time.perf_counter() - t0
    return best


_HANDS = ("left", "right")
_F8 = np.dtype(np.float64)


def plan_lfd_hand(obj: ObjectModel, gripper: ParallelGripper, landmarks, handedness: str,
                  cfg: PlannerConfig) -> tuple[GraspResult, Skill]:
    """The skill of one hand demonstration and its LfD-ISF grasp: ``skill_from_hand(obj,
    landmarks, handedness, gripper.d1, gripper.d2)`` (Eq. 1-2) then :func:`plan_lfd`, the same
    skill and the same grasp to the bit, with everything up to the end of the first run in one
    compiled call (:func:`_lfd_hand_kernel`: the landmark checks, the hand plane, Eq. 1-2 (with
    the region's mask, the loop's phase-1 targets), the start pose and opening, the loop and the
    acceptance test). This
    runs on every demonstration, inside the timed plan: on the median call the first run is
    accepted, and the Python around the compiled call is the records only (Python run right
    after another method's compiled work costs ~10-40 µs a few lines, its code and data out of
    cache; docs/grasp.md). Anything the compiled checks do not pass (other input types, a
    degenerate hand, an empty region) takes the two calls, and so gets their named errors.

    Returns
    -------
    (GraspResult, Skill)
    """
    t0 = time.perf_counter()
    args = obj.__dict__.get("_lfd_hand_args")
    if args is None or args[0] is not gripper or args[1] is not cfg:
        args = _lfd_hand_args(obj, gripper, cfg)
    # the one layout the kernel is compiled for (a float64 array's dtype is numpy's singleton)
    if type(landmarks) is np.ndarray and handedness in _HANDS and landmarks.dtype is _F8 \
            and landmarks.shape == (21, 3) and (flags := landmarks.flags).c_contiguous and flags.writeable:
        code, idx, mask, aperture, hand2object, approach, closing, grasp_point, pose, accepted, out = \
            _lfd_hand_kernel(landmarks, *args[2])
        if not code:
            skill = _hand_skill_record(hand2object, idx, grasp_point, approach, closing, aperture)
            best = _loop_result(out, "lfd", t0, False, True)
            if accepted:  # _lfd_search's first test, taken in the kernel
                return best, skill
            return _lfd_search(obj, gripper, skill, cfg, mask, pose, best, True, t0), skill
    skill = skill_from_hand(obj, landmarks, handedness, gripper.d1, gripper.d2)  # raises the named error
    return plan_lfd(obj, gripper, skill, cfg), skill


def _lfd_hand_args(obj: ObjectModel, gripper: ParallelGripper, cfg: PlannerConfig) -> tuple:
    """``(gripper, cfg, arguments)``: what :func:`plan_lfd_hand` hands its kernel after the
    landmarks — references to the object's tree and sample columns (per-object, built by
    :func:`prepare_object`) and to the gripper's pad layout and loop parameters
    (:func:`_fit_params`) — kept on the object for the last (gripper, config) it planned with."""
    lcfg = cfg.lfd
    tree = object_tree(obj)
    layout = _layout(gripper, False)
    damping, fp, ip = _fit_params(gripper, cfg, False, True, lcfg.anchor_weight > 0, True, False)
    d_lo, d_hi = gripper.opening_range(False)
    limits = np.array([float(gripper.d1), float(gripper.d2), float(lcfg.open_clearance), float(d_lo), float(d_hi),
                       float(cfg.isf.min_contact_share), float(cfg.lfd_resample.accept_E_total_mm)])
    args = (gripper, cfg, (_INDEX_JOINTS, *sample_columns(obj), tree.perm, *tree.arrays(), layout.grid, layout.normals,
                           layout.side, layout.finger, layout.v, damping, fp, ip, limits))
    obj.__dict__["_lfd_hand_args"] = args
    return args


@njit(cache=True, nogil=True)
def _lfd_hand_kernel(lm, joints_idx, x, y, z, perm, tp, tn, lo, hi, start, end, left, right, nb, nb_r, grid, pnorm,
                     side, finger, v, damping, fp, ip, limits):
    """:func:`plan_lfd_hand` up to the end of the first run, the operations of the calls it
    replaces in their order: :func:`cell.grasp.skill.validate_landmarks`'s compiled test
    (``_landmarks_ok``), ``_hand_skill_kernel`` (the hand plane, Eq. 1-2 on the sample columns
    ``x``, ``y``, ``z``, the grasp point, the aperture, and the region's object-order mask that
    :func:`_index_mask` would build), :func:`_hand_start`, :func:`initial_opening` for an aperture
    (``aperture + 2 clearance`` clipped to the stroke), :meth:`_Fit.run`'s
    :func:`cell.grasp.kernel.refine_loop` (``fp`` copied, the opening clipped into it; ``perm``
    the tree's) and :func:`_lfd_search`'s acceptance test.
    ``limits``: d1, d2 [m] (Eq. 1-2), ``lfd.open_clearance`` [m], the stroke ``d_lo``, ``d_hi``
    [m], ``isf.min_contact_share``, ``lfd_resample.accept_E_total_mm``.

    Returns
    -------
    code : int
        0, or non-zero when a check failed (nothing after it computed): the caller re-runs the
        Python path for its named error.
    idx : ndarray of int, shape (K,)
        The contact region (object order, ascending).
    mask : ndarray of bool, shape (N,)
        The region as a mask in object order.
    aperture : float [m]
    hand2object : ndarray, shape (4, 4)
    approach, closing_axis : ndarray, shape (3,)
        Copies of the hand plane's z and y columns (the Skill's own arrays).
    grasp_point : ndarray, shape (3,) [m]
    pose : ndarray, shape (4, 4)
        The start.
    accepted : bool
        The first run is accepted (converged, both pads in contact, E_total at most the bound).
    out : tuple
        The ``refine_loop`` return (typed placeholders unless ``code`` is 0).
    """
    none = (np.empty((4, 4)), 0.0, (0.0, 0.0, 0.0), (0.0, 0.0), (0.0, 0.0), np.empty(0), 0, False)
    hand2object = np.eye(4)
    grasp_point = np.zeros(3)
    pose = np.eye(4)
    if not _landmarks_ok(lm):
        return (1, np.empty(0, np.int64), np.zeros(0, np.bool_), 0.0, hand2object, np.empty(3), np.empty(3),
                grasp_point, pose, False, none)
    code, idx, n1, aperture, mask = _hand_skill_kernel(lm, joints_idx, x, y, z, limits[0], limits[1], hand2object,
                                                       grasp_point)
    if code != 0 or n1 == 0 or idx.shape[0] == 0:
        return (2, idx, np.zeros(0, np.bool_), 0.0, hand2object, np.empty(3), np.empty(3), grasp_point, pose, False,
                none)
    approach = np.ascontiguousarray(hand2object[:3, 2])
    closing = np.ascontiguousarray(hand2object[:3, 1])
    _hand_start(hand2object, grasp_point, pose)
    opening = min(max(aperture + 2.0 * limits[2], limits[3]), limits[4])
    fpc = fp.copy()
    fpc[F_D0] = min(max(opening, fpc[F_D_LO]), fpc[F_D_HI])
    out = refine_loop_kernel(tp, tn, lo, hi, start, end, left, right, nb, nb_r, mask, perm, grid, pnorm, side, finger,
                             v, pose, damping, approach.copy(), grasp_point.copy(), pose[:3, 3].copy(), fpc, ip)
    share = out[3]
    accepted = out[7] and min(share[0], share[1]) >= limits[5] and out[2][2] <= limits[6]
    return 0, idx, mask, aperture, hand2object, approach, closing, grasp_point, pose, accepted, out


def _turned_starts(obj: ObjectModel, gripper: ParallelGripper, skill: Skill, init: np.ndarray, spins_deg,
                   cfg: PlannerConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """LfD-ISF's turned starts (:func:`plan_lfd`) in one compiled call (:func:`_turns`): ``init``
    (4, 4) turned about its approach by each of ``spins_deg`` [deg], whether the contact region
    straddles each (:func:`_region_straddles` on :func:`_pad_band`'s points) and, where it does,
    the start opening :func:`initial_opening` gives it without the demonstrated aperture.

    Returns
    -------
    starts : ndarray, shape (S, 4, 4)
    straddles : ndarray of bool, shape (S,)
    openings : ndarray, shape (S,) [m]
        Meaningful where ``straddles``.
    """
    pad = gripper.config.pad
    d_lo, d_hi = gripper.opening_range(skill.internal)
    return _turns(obj.points, obj.normals, np.asarray(skill.contact_indices, dtype=np.int64),
                  np.ascontiguousarray(init, dtype=np.float64), np.radians(np.asarray(spins_deg, dtype=np.float64)),
                  0.5 * float(pad.length) + _BAND_SLACK, float(pad.width), float(pad.length), int(pad.samples_x),
                  int(pad.samples_z), float(cfg.lfd.opposing_cos), float(cfg.isf.min_contact_share),
                  float(cfg.lfd.open_clearance), float(d_lo), float(d_hi))


@njit(cache=True, nogil=True)
def _turns(points, normals, idx, init, spins, half, width, length, sx, sz, opposing_cos, min_share, clearance,
           d_lo, d_hi):
    """:func:`_turned_starts`' arithmetic, the same operations as the Python it replaces: the
    turn ``rotation_from_rotvec(z · spin) @ R`` (Rodrigues, then ``np.dot`` as numpy's ``@``),
    :func:`_band` and :func:`_straddles`, and :func:`initial_opening`'s region width
    ``2 max|(p − o)·y| + 2 clearance`` clipped to ``[d_lo, d_hi]``."""
    origin = np.ascontiguousarray(init[:3, 3])
    axis = np.ascontiguousarray(init[:3, 2])
    rot0 = np.ascontiguousarray(init[:3, :3])
    band = _band(points, idx, origin, axis, half)
    n = spins.shape[0]
    starts = np.empty((n, 4, 4))
    ok = np.zeros(n, np.bool_)
    openings = np.zeros(n)
    for s in range(n):
        start = init.copy()
        start[:3, :3] = np.dot(rotation_from_rotvec_nb(axis * spins[s]), rot0)
        starts[s] = start
        if _straddles(points, normals, band, start, width, length, sx, sz, opposing_cos, min_share):
            ok[s] = True
            _, hi = _offset_range(points, idx, origin, np.ascontiguousarray(start[:3, 1]))
            openings[s] = min(max(2.0 * hi + 2.0 * clearance, d_lo), d_hi)
    return starts, ok, openings


@njit(cache=True, nogil=True)
def _turned_search(tp, tn, lo, hi, start, end, left, right, nb, nb_r, mask, perm, grid, pnorm, side, finger, v, damping,
                   n_app, anchor, fp, ip, starts, straddles, openings, approach, grasp_point, limits, best_in_contact):
    """:func:`plan_lfd`'s search over its turned starts, compiled, with the rules of its Python
    loop (used when the fit's targets are the contact region): each start that ``straddles`` is
    fitted (:func:`cell.grasp.kernel.refine_loop`, the opening clipped as :meth:`_Fit.run` does);
    a fit counts when both pads are in contact (``min share >= limits[0]``), its approach is
    within ``limits[1]`` deg of ``approach`` (:func:`approach_error_deg`'s arithmetic: ``np.dot``
    as numpy's dot and norm take it), its origin within ``limits[2]`` m of ``grasp_point`` and
    both pads on the region (the loop's target share); the lowest E_total wins against the
    first run's ``limits[4]`` (any counting fit wins if the first run was not
    ``best_in_contact``), and an accepted fit (converged, E_total <= ``limits[3]``) ends it.

    Returns
    -------
    found : bool
        A turned start won.
    out : tuple
        Its ``refine_loop`` return (meaningless unless ``found``).
    runs, iterations : int
        Fits made and their iterations summed.
    """
    min_share, max_app, max_off, accept_e = limits[0], limits[1], limits[2], limits[3]
    best_e = limits[4]
    fp = fp.copy()
    # the winner's refine_loop return, piece by piece (typed placeholders until one wins)
    w_pose, w_d, w_e, w_share, w_tshare = np.empty((4, 4)), 0.0, (0.0, 0.0, 0.0), (0.0, 0.0), (0.0, 0.0)
    w_hist, w_it, w_conv = np.empty(0), 0, False
    found = False
    runs = 0
    iterations = 0
    for s in range(starts.shape[0]):
        if not straddles[s]:
            continue
        pose0 = starts[s]
        fp[F_D0] = min(max(openings[s], fp[F_D_LO]), fp[F_D_HI])
        r = refine_loop_kernel(tp, tn, lo, hi, start, end, left, right, nb, nb_r, mask, perm, grid, pnorm, side,
                               finger, v, pose0, damping, n_app, anchor, pose0[:3, 3].copy(), fp, ip)
        runs += 1
        iterations += r[6]
        share, tshare = r[3], r[4]
        if min(share[0], share[1]) < min_share:
            continue
        z = np.ascontiguousarray(r[0][:3, 2])
        c = np.dot(z, approach) / (np.sqrt(np.dot(z, z)) * np.sqrt(np.dot(approach, approach)))
        if np.degrees(np.arccos(min(max(c, -1.0), 1.0))) > max_app:
            continue
        off = r[0][:3, 3] - grasp_point
        if np.sqrt(np.dot(off, off)) > max_off or min(tshare[0], tshare[1]) < min_share:
            continue
        e_tot = r[2][2]
        if not best_in_contact or e_tot < best_e:
            w_pose, w_d, w_e, w_share, w_tshare, w_hist, w_it, w_conv = r
            found, best_e, best_in_contact = True, e_tot, True
        if r[7] and e_tot <= accept_e:
            break
    return found, (w_pose, w_d, w_e, w_share, w_tshare, w_hist, w_it, w_conv), runs, iterations


def isf_clusters(obj: ObjectModel, cfg: PlannerConfig) -> list[np.ndarray]:
    """ISF's guided-sampling starts of ``obj`` before ordering: k-means centres of the object cloud
    (C ← k-means, seeded by ``isf.seed``) with six orientations each (closing axis along each
    principal axis of the object, approach along each of the other two, pointing inward).

    Per-object work (k-means and an SVD of the cloud): computed once per object and parameter
    set and kept on the object, like its KD-trees, so it stays outside a timed plan.
    """
    icfg = cfg.isf
    key = (icfg.clusters, icfg.seed)
    cache = obj.__dict__.setdefault("_isf_clusters", {})
    if key in cache:
        return cache[key]
    rng = np.random.default_rng(icfg.seed)
    pts = obj.points
    k = min(icfg.clusters, len(pts))
    centres, _ = kmeans2(pts, k, seed=rng, minit="++")
    mu = pts.mean(axis=0)
    _, _, vt = np.linalg.svd(pts - mu, full_matrices=False)
    poses = []
    for c in centres:
        for iy in range(3):
            for iz in range(3):
                if iz == iy:
                    continue
                y = vt[iy]
                z = vt[iz] * (1.0 if vt[iz] @ (mu - c) >= 0 else -1.0)
                x = np.cross(y, z)
                pose = np.eye(4)
                pose[:3, :3] = np.column_stack([x, y, z])
                pose[:3, 3] = c
                poses.append(pose)
    cache[key] = poses
    return poses


def isf_initial_poses(obj: ObjectModel, gripper: ParallelGripper, cfg: PlannerConfig,
                      order_seed: int | None = None) -> list[np.ndarray]:
    """Guided sampling of initial poses for ISF: the starts of :func:`isf_clusters` in a random
    order (seeded by ``order_seed``, default ``isf.seed``): the per-call part of the sampling."""
    poses = isf_clusters(obj, cfg)
    rng = np.random.default_rng(cfg.isf.seed if order_seed is None else order_seed)
    order = rng.permutation(len(poses))
    return [poses[i] for i in order]


def plan_isf(obj: ObjectModel, gripper: ParallelGripper, cfg: PlannerConfig,
             order_seed: int | None = None) -> GraspResult:
    """The ISF baseline: no demonstration; guided sampling and resampling out of local optima.

    Acceptance: a run is accepted at once when it converged, both fingers have at least
    ``min_contact_share`` of their pad samples in contact, the opening is strictly inside the
    stroke, and E_total ≤ ``accept_E_total_mm``. Otherwise it counts as a local optimum and the
    next initial pose is tried, up to ``max_restarts``; the best run (lowest E_total among those
    with both fingers in contact, else lowest overall) is returned. ``order_seed`` orders the
    starts (independent trials on one object share its clusters, :func:`isf_clusters`).
    """
    t0 = time.perf_counter()
    icfg = cfg.isf
    best: GraspResult | None = None
    best_key = None
    total_iter = 0
    tried = 0
    # one set-up for every start of this call, as for LfD-ISF (plan_lfd)
    fit = _Fit(obj, gripper, cfg, None, False, None, True, False)
    for pose in isf_initial_poses(obj, gripper, cfg, order_seed)[: icfg.max_restarts]:
        tried += 1
        r = fit.run(pose, gripper.d_max, "isf")
        total_iter += r.iterations
        in_contact = min(r.contact_share) >= icfg.min_contact_share
        in_stroke = gripper.d_min + 1e-6 < r.opening < gripper.d_max - 1e-6
        key = (not in_contact, r.E_total_mm)
        if best is None or key < best_key:
            best, best_key = r, key
        if r.converged and in_contact and in_stroke and r.E_total_mm <= icfg.accept_E_total_mm:
            break
    if best is None:
        raise PlanningFailed("ISF had no initial pose to try")
    best.iterations = total_iter
    best.restarts = tried
    best.time_s = time.perf_counter() - t0
    return best


def approach_error_deg(result: GraspResult, skill: Skill) -> float:
    """Angle [deg] between the planned gripper z and the demonstrated approach."""
    return float(np.degrees(angle_between(result.gripper2object[:3, 2], skill.approach)))


# Compile (or load from numba's on-disk cache) the fused loop now, at import / service start,
# so that no planning job pays for it.
kernel.warm_up()
_offset_range(np.zeros((1, 3)), np.zeros(1, np.int64), np.zeros(3), np.ones(3))
_straddles(np.zeros((1, 3)), np.zeros((1, 3)), np.zeros(1, np.int64), np.eye(4), 0.02, 0.02, 2, 2, 0.0, 0.5)
_index_mask(2, np.zeros(1, np.int64))
_band(np.zeros((1, 3)), np.zeros(1, np.int64), np.zeros(3), np.ones(3), 0.01)
_hand_start(np.eye(4), np.zeros(3), np.eye(4))
_warm_tree = kernel.build_tree(np.random.default_rng(0).normal(size=(64, 3)) * 0.02, np.tile([0.0, 0.0, 1.0], (64, 1)))
_warm_ip = np.zeros(kernel.N_INT, np.int64)
_warm_ip[kernel.I_MAX_ITER], _warm_ip[kernel.I_PATIENCE], _warm_ip[kernel.I_NEIGHBOURS] = 1, 1, 1
_warm_fp = np.zeros(kernel.N_FLOAT)
_warm_fp[kernel.F_MATCH_RADIUS], _warm_fp[kernel.F_D_HI] = 0.04, 0.1
_turned_search(*_warm_tree.arrays(), np.ones(64, np.bool_), _warm_tree.perm, np.array([[0.0, 0.01, 0.0], [0.0, -0.01, 0.0]]),
               np.array([[0.0, -1.0, 0.0], [0.0, 1.0, 0.0]]), np.array([0.5, -0.5]), np.array([1, 2]),
               np.array([0.0, 1.0, 0.0]), np.ones(6), np.array([0.0, 0.0, 1.0]), np.zeros(3), _warm_fp, _warm_ip,
               np.eye(4)[None].copy(), np.ones(1, np.bool_), np.full(1, 0.05), np.array([0.0, 0.0, 1.0]), np.zeros(3),
               np.array([0.5, 5.0, 0.025, 4.0, 10.0]), False)
_turns(np.zeros((1, 3)), np.zeros((1, 3)), np.zeros(1, np.int64), np.eye(4), np.zeros(1), 0.01, 0.02, 0.02, 2, 2, 0.0,
       0.5, 0.008, 0.004, 0.14)
_warm_lm = np.random.default_rng(1).normal(size=(21, 3)) * 0.03
_lfd_hand_kernel(_warm_lm, _INDEX_JOINTS, *(np.ascontiguousarray(_warm_tree.points[:, c]) for c in range(3)),
                 _warm_tree.perm, *_warm_tree.arrays(), np.array([[0.0, 0.01, 0.0], [0.0, -0.01, 0.0]]),
                 np.array([[0.0, -1.0, 0.0], [0.0, 1.0, 0.0]]), np.array([0.5, -0.5]), np.array([1, 2]),
                 np.array([0.0, 1.0, 0.0]), np.ones(6), _warm_fp, _warm_ip,
                 np.array([1.0, 1.0, 0.008, 0.004, 0.14, 0.5, 4.0]))
del _warm_tree, _warm_ip, _warm_fp, _warm_lm
# the Table 1 metric called from Python (fitting_error_at: the collision loop, the benches)
fitting_error_terms(np.zeros((1, 3)), np.zeros((1, 3)), np.zeros((1, 3)), np.zeros((1, 3)), 10.0)
