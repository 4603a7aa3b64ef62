"""Iterative surface fitting: the ISF baseline and LfD-ISF (paper §3.2.1, Eq. 3-9, Algorithm 1).

The unknowns are the gripper pose ``gripper2object`` (R, t) and the pad opening ``d``. Each
iteration re-matches the pad samples to the object (only to the contact region for LfD-ISF),
solves the linearised pose step (Eq. 6-8) with the opening fixed, then the closed-form opening
step (Eq. 9) with the pose fixed, and stops when the error change drops below Δerr.

Units: metres and radians inside; errors are reported in mm as in Table 1.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
from scipy.cluster.vq import kmeans2
from scipy.linalg.lapack import dposv as _dposv
from scipy.spatial import cKDTree

from ..config import load_dataclass
from ..errors import InvalidDemonstration, PlanningFailed
from ..model.gripper import ParallelGripper
from ..model.object import ObjectModel, ObjectSamplingConfig
from ..transforms import check_transform, rotation_from_rotvec, skew, angle_between
from .skill import Skill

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


def load_planner_config(path: str | Path = "planner.yaml") -> PlannerConfig:
    """Planner parameters of ``config/planner.yaml``."""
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
    ``E_total = E_p + λ E_n`` [mm].
    """
    _, idx = obj.query(p)
    return _metric_parts(obj, p, n_p, idx, lambda_mm)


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


def _rowdot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.einsum("ij,ij->i", a, b)


def _rowcross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    # np.cross validates and moves axes on every call; this is the hot loop.
    out = np.empty_like(a)
    out[:, 0] = a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1]
    out[:, 1] = a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2]
    out[:, 2] = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    return out


def linearised_rotation(delta_r: np.ndarray) -> np.ndarray:
    """Eq. 6: ``R ≈ I + [δr]x`` for a small rotation vector ``δr = (δφ, δθ, δψ)`` [rad]."""
    return np.eye(3) + skew(delta_r)


def approach_penalty_rows(n_z: np.ndarray, n_app: np.ndarray):
    """Eq. 7: the approach term ``‖(R n_z) × n_app‖²`` linearised as ``‖E δr − f‖²``.

    With ``R n_z ≈ n_z + δr × n_z`` (Eq. 6): ``E = [n_app]x [n_z]x`` and ``f = −[n_z]x n_app``.

    Parameters
    ----------
    n_z : ndarray, shape (3,)
        Current gripper z axis in the object frame.
    n_app : ndarray, shape (3,)
        Demonstrated approach direction.

    Returns
    -------
    G : ndarray, shape (3, 6)
        ``[E, 0]`` over the unknowns ``[δr, t]``.
    F : ndarray, shape (3,)
    """
    # [a]x [b]x = b aᵀ − (a·b) I; scalar arithmetic because np.cross/np.outer cost more than the
    # maths on 3-vectors, and this runs every iteration
    zx, zy, zz = float(n_z[0]), float(n_z[1]), float(n_z[2])
    ax, ay, az = float(n_app[0]), float(n_app[1]), float(n_app[2])
    dot = zx * ax + zy * ay + zz * az
    g = np.array([[zx * ax - dot, zx * ay, zx * az, 0.0, 0.0, 0.0],
                  [zy * ax, zy * ay - dot, zy * az, 0.0, 0.0, 0.0],
                  [zz * ax, zz * ay, zz * az - dot, 0.0, 0.0, 0.0]])
    f = np.array([-(zy * az - zz * ay), -(zz * ax - zx * az), -(zx * ay - zy * ax)])
    return g, f


def surface_normal_equations(p: np.ndarray, n_p: np.ndarray, q: np.ndarray, n_q: np.ndarray,
                             center: np.ndarray, normal_weight: float, normal_ok: np.ndarray | None = None):
    """``AᵀA`` and ``Aᵀb`` of Eq. 3 linearised about the current pose (the ISF least squares [32]).

    Unknowns ``x = [δr, δt]``: a small rotation (Eq. 6) about ``center`` (the gripper origin),
    then a translation. Point rows: ``((p − c) × n_q) · δr + n_q · δt = (q − p) · n_q``.
    Normal rows use the vector residual ``n_p + n_q`` (``‖n_p + n_q‖² = 2 (1 + n_p · n_q)``, the
    E_n summand): ``−[n_p]x δr = −(n_p + n_q)``, which stays well conditioned near the optimum
    where the scalar form's gradient vanishes. Their normal-equation terms are closed form:
    ``Σ (I − n_p n_pᵀ)`` and ``−Σ n_p × n_q``, weighted by ``normal_weight²`` [m²].

    Parameters
    ----------
    p, n_p, q, n_q : ndarray, shape (K, 3)
        Matched pad samples and object points [m] with their unit normals.
    center : ndarray, shape (3,)
    normal_weight : float [m]
    normal_ok : ndarray of bool, shape (K,), optional
        Pairs that get normal rows (default all).

    Returns
    -------
    H : ndarray, shape (6, 6);  g : ndarray, shape (6,)
    """
    a = np.empty((len(p), 6))
    a[:, :3] = _rowcross(p - center, n_q)
    a[:, 3:] = n_q
    b = _rowdot(q - p, n_q)
    h = a.T @ a
    g = a.T @ b
    npn = n_p if normal_ok is None else n_p[normal_ok]
    nqn = n_q if normal_ok is None else n_q[normal_ok]
    w2 = normal_weight**2
    h[:3, :3] -= w2 * (npn.T @ npn)
    h[0, 0] += w2 * len(npn)
    h[1, 1] += w2 * len(npn)
    h[2, 2] += w2 * len(npn)
    # Σ n_p × n_q from the 3x3 moment Σ n_p n_qᵀ (one product instead of K cross products)
    m = npn.T @ nqn
    g[:3] -= w2 * np.array([m[1, 2] - m[2, 1], m[2, 0] - m[0, 2], m[0, 1] - m[1, 0]])
    return h, g


def solve_pose_step(h: np.ndarray, rhs: np.ndarray, g: np.ndarray | None, f: np.ndarray | None,
                    omega: float, damping: np.ndarray) -> np.ndarray:
    """Eq. 8: ``[δr, t] = (AᵀA + ω GᵀG)⁻¹ (Aᵀb + ω GᵀF)``, given ``h = AᵀA`` and ``rhs = Aᵀb``.

    A Levenberg damping ``diag(damping)`` (6,) keeps directions the surfaces leave free (sliding
    along a flat face) at their current value instead of drifting on noise: the grasp stays
    where it was demonstrated.

    Returns
    -------
    ndarray, shape (6,)
        ``[δr (rad), δt (m)]``.
    """
    h = h.copy()
    h[_DIAG6] += damping
    rhs = rhs.copy()
    if g is not None:
        # G = [E, 0]: only the rotation block of the normal equations changes
        e = g[:, :3]
        h[:3, :3] += omega * (e.T @ e)
        rhs[:3] += omega * (e.T @ f)
    # H is symmetric positive definite (normal equations plus a positive damping): Cholesky via
    # LAPACK's posv, an order of magnitude cheaper than np.linalg.solve's overhead at 6x6
    _, x, info = _dposv(h, rhs)
    return x if info == 0 else np.linalg.solve(h, rhs)


_DIAG6 = np.diag_indices(6)


def _anchor_terms(pose: np.ndarray, anchor: np.ndarray, weight2: float):
    """Soft prior keeping the pad midpoint near the demonstrated grasp point across the pad faces
    (gripper x and z); along the closing axis the surfaces alone decide. Without it the pads may
    slide anywhere over the (deliberately generous, α = 1.5) contact region.

    Returns the (6, 6) and (6,) normal-equation terms.
    """
    # projector onto span(x, z) = I − y yᵀ (the gripper axes are orthonormal)
    y = pose[:3, 1]
    proj = _EYE3 - y[:, None] * y[None, :]
    h = np.zeros((6, 6))
    g = np.zeros(6)
    h[3:, 3:] = weight2 * proj
    g[3:] = weight2 * (proj @ (anchor - pose[:3, 3]))
    return h, g


_EYE3 = np.eye(3)


def _depth_lock_terms(pose: np.ndarray, origin: np.ndarray, weight2: float):
    """Normal-equation terms holding the gripper origin at ``origin``'s depth along gripper z."""
    z = pose[:3, 2]
    h = np.zeros((6, 6))
    g = np.zeros(6)
    h[3:, 3:] = weight2 * np.outer(z, z)
    g[3:] = weight2 * z * float(z @ (origin - pose[:3, 3]))
    return h, g


def _trust_region(v: np.ndarray, limit: float) -> np.ndarray:
    """Scale ``v`` down to norm ``limit``: the linearisation (Eq. 6) only holds for small steps."""
    n = float(np.linalg.norm(v))
    return v if n <= limit else v * (limit / n)


def finger_displacement(h: np.ndarray, k: np.ndarray, opening: float, d_min: float, d_max: float) -> float:
    """Eq. 9: the optimal change of opening with the pose fixed, clamped to the stroke.

    The residual of pad sample i of finger j after the fingers move by ``δd`` is ``H_ij + K_ij δd``
    with ``H_ij = (R p_ij + t − q_ij) · n_q`` and ``K_ij = 0.5 (−1)^(j−1) (R v) · n_q``; its least
    squares minimum is ``δd* = −Σ K H / Σ K²`` (the paper writes H with the opposite sign).

    Returns
    -------
    float
        ``δd`` [m] such that ``opening + δd`` lies in ``[d_min, d_max]``.
    """
    kk = float(k @ k)
    dd = 0.0 if kk < 1e-12 else -float(k @ h) / kk
    return float(np.clip(opening + dd, d_min, d_max) - opening)


# ----------------------------------------------------------------------------------------
# Algorithm 1
# ----------------------------------------------------------------------------------------


@dataclass
class _Matches:
    p: np.ndarray
    n_p: np.ndarray
    q: np.ndarray
    n_q: np.ndarray
    side: np.ndarray
    normal_ok: np.ndarray | None


def _nearest(obj: ObjectModel, p: np.ndarray, cfg: LfdConfig):
    """One KD query per iteration serves both the metric (column 0, no cut-off) and the next
    iteration's correspondences (all columns, within the match radius)."""
    dist, idx = obj.query(p, k=cfg.match_neighbours)
    if cfg.match_neighbours == 1:
        dist, idx = dist[:, None], idx[:, None]
    return dist, idx


def _metric_parts(obj: ObjectModel, p, n_p, idx0, lambda_mm: float):
    """(E_p [mm], E_n, E_total [mm]) of Eq. 3 in its Table 1 form (:func:`fitting_error_at`)
    from precomputed nearest neighbours ``idx0`` (M,) of the pad samples ``p``."""
    q, n_q = obj.points[idx0], obj.normals[idx0]
    m = len(p)
    e_p = float(np.abs(_rowdot(p - q, n_q)).sum()) * 1e3 / m
    # Σ n_p·n_q is the trace of the 3x3 moment, one small product instead of an einsum
    e_n = float(np.einsum("ij,ij->", n_p, n_q)) / m + 1.0
    return e_p, e_n, e_p + lambda_mm * e_n


def _metric_from(obj: ObjectModel, p, n_p, idx0, lambda_mm: float) -> float:
    """E_total (Eq. 3, Table 1 form) from precomputed nearest neighbours ``idx0`` (M,)."""
    return _metric_parts(obj, p, n_p, idx0, lambda_mm)[2]


def _match(obj: ObjectModel, dist, idx, mask: np.ndarray | None, p, n_p, side, cfg: LfdConfig,
           polish: bool = False) -> _Matches:
    """Correspondences for the pad samples ``p`` (M, 3) with normals ``n_p``, from their
    ``match_neighbours`` nearest object points ``idx`` (M, k) at distances ``dist``.

    Normal mode: the nearest candidate within ``match_radius`` that lies in ``mask`` (the
    contact region, or anywhere if None) and whose normal opposes the pad normal. Polish mode:
    the nearest surface point (within the radius), as in the metric; pairs whose normals do not
    oppose keep their point row but get no normal row.
    """
    if polish:
        has = dist[:, 0] <= cfg.match_radius
        sel = idx[has, 0]
        n_q = obj.normals[sel]
        ok_n = _rowdot(n_q, n_p[has]) < cfg.opposing_cos
        return _Matches(p[has], n_p[has], obj.points[sel], n_q, side[has], ok_n)
    valid = dist <= cfg.match_radius
    if mask is not None:
        valid &= mask[idx]
    dots = np.einsum("mkj,mj->mk", obj.normals[idx], n_p)
    ok = valid & (dots < cfg.opposing_cos)
    has = ok.any(axis=1)
    first = np.argmax(ok, axis=1)
    sel = idx[np.arange(len(p)), first][has]
    return _Matches(p[has], n_p[has], obj.points[sel], obj.normals[sel], side[has], None)


def refine(obj: ObjectModel, gripper: ParallelGripper, gripper2object_init: np.ndarray,
           opening_init: float, cfg: PlannerConfig, skill: Skill | None = None,
           internal: bool = False, target_indices: np.ndarray | None = None,
           use_approach: bool = True, method: str = "lfd", lock_depth: bool = False) -> GraspResult:
    """Algorithm 1 from one initial pose.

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
    lcfg = cfg.lfd
    lam = cfg.metric.lambda_mm
    pose = check_transform(gripper2object_init, "gripper2object_init").copy()
    if not np.isfinite(opening_init):
        raise InvalidDemonstration("initial opening is not finite")
    d_lo, d_hi = gripper.opening_range(internal)
    d = float(np.clip(opening_init, d_lo, d_hi))
    depth_origin = pose[:3, 3].copy() if lock_depth else None
    if target_indices is None and skill is not None:
        target_indices = skill.contact_indices
    mask = None
    if target_indices is not None:
        mask = np.zeros(len(obj.points), bool)
        mask[target_indices] = True
    n_app = skill.approach if (skill is not None and use_approach) else None
    layout = PadLayout(gripper, internal)
    # ω weighs a rotation residual against point residuals in metres: m pad samples with a
    # lever arm of one pad length give the two comparable weight at ω = 1.
    m_pad = len(layout.grid)
    lever2 = gripper.config.pad.length ** 2
    omega_eff = lcfg.omega * m_pad * lever2
    damping = lcfg.damping * m_pad * np.array([lever2] * 3 + [1.0] * 3)
    anchor = skill.grasp_point if (skill is not None and lcfg.anchor_weight > 0) else None
    anchor_w2 = lcfg.anchor_weight * m_pad
    lock_w2 = 1e3 * m_pad  # stiff: the depth is a constraint, not a preference
    v = gripper.closing_axis

    p, n_p = layout.in_object(pose, d)
    dist, idx = _nearest(obj, p, lcfg)
    best_err = _metric_from(obj, p, n_p, idx[:, 0], lam)
    best = (pose.copy(), d, p, n_p, dist, idx)
    history = [best_err]
    total_it = 0
    converged = False
    # Phase 1 matches the pads to the contact region with opposing normals (the demonstration's
    # correspondences). Phase 2 ("polish") matches every pad sample to its nearest surface point
    # as the Table 1 metric does, so samples hanging over an edge pull the pad back onto the
    # face; the approach penalty and the anchor keep it where it was demonstrated.
    phases = [(mask, False)] + ([(None, True)] if lcfg.polish else [])
    for phase_mask, polish in phases:
        since_best = 0
        for _ in range(lcfg.max_iterations):
            total_it += 1
            mt = _match(obj, dist, idx, phase_mask, p, n_p, layout.side, lcfg, polish)
            if len(mt.p) < 3:
                break
            # -- Algorithm 1 line 5: pose step (Eq. 8) with the opening fixed
            hh, gg = surface_normal_equations(mt.p, mt.n_p, mt.q, mt.n_q, pose[:3, 3], lcfg.normal_weight,
                                              mt.normal_ok)
            if anchor is not None:
                ha, ga = _anchor_terms(pose, anchor, anchor_w2)
                hh, gg = hh + ha, gg + ga
            if depth_origin is not None:
                hl, gl = _depth_lock_terms(pose, depth_origin, lock_w2)
                hh, gg = hh + hl, gg + gl
            g = f = None
            if n_app is not None:
                g, f = approach_penalty_rows(pose[:3, 2], n_app)
            x = solve_pose_step(hh, gg, g, f, omega_eff, damping)
            dr, dt = _trust_region(x[:3], lcfg.max_step_rad), _trust_region(x[3:], lcfg.max_step_m)
            r_step = rotation_from_rotvec(dr)
            c_old = pose[:3, 3].copy()
            pose[:3, :3] = r_step @ pose[:3, :3]
            pose[:3, 3] = c_old + dt
            # -- line 6: opening step (Eq. 9) with the pose fixed, on the same correspondences
            p_new = (mt.p - c_old) @ r_step.T + c_old + dt
            h = _rowdot(p_new - mt.q, mt.n_q)
            k = mt.side * (mt.n_q @ (pose[:3, :3] @ v))
            d += finger_displacement(h, k, d, d_lo, d_hi)
            # -- line 7: err <- E(R*, t*, δd*) by Eq. 3 over all pad samples
            p, n_p = layout.in_object(pose, d)
            dist, idx = _nearest(obj, p, lcfg)
            err = _metric_from(obj, p, n_p, idx[:, 0], lam)
            history.append(err)
            # line 4: stop once the error no longer falls by Δerr. Re-matching makes it jitter,
            # so a few iterations of patience are allowed and the best iterate is kept.
            if err < best_err - lcfg.delta_err:
                best_err, since_best = err, 0
                best = (pose.copy(), d, p, n_p, dist, idx)
            else:
                since_best += 1
                if since_best >= lcfg.patience:
                    converged = True
                    break
        pose, d, p, n_p, dist, idx = best
        pose = pose.copy()
    pose, d, p, n_p, dist, idx = best
    # the best iterate's own nearest neighbours give the metric and the contact share
    e_p, e_n, e_tot = _metric_parts(obj, p, n_p, idx[:, 0], lam)
    near = dist[:, 0] <= cfg.isf.contact_tol
    share = (float(near[layout.finger == 1].mean()), float(near[layout.finger == 2].mean()))
    return GraspResult(pose, d, e_p, e_n, e_tot, total_it, time.perf_counter() - t0, method,
                       internal=internal, converged=converged, contact_share=share, history=history)


def _region_straddles(region_pts: np.ndarray, region_normals: np.ndarray, gripper2object: np.ndarray,
                      gripper: ParallelGripper, opposing_cos: float, min_share: float) -> bool:
    """Whether the contact region (points and outward normals, (N, 3)) offers both pads of a jaw
    at ``gripper2object`` surface that faces them (the match rule ``n_pad · n_obj <
    opposing_cos``) under at least ``min_share`` of their sample cells: a cheap test that a fit
    started there can end with both pads on the region."""
    r = gripper2object[:3, :3]
    local = (region_pts - gripper2object[:3, 3]) @ r
    pad = gripper.config.pad
    # the pad face as its samples_x × samples_z cells, in the jaw's x and z
    cx = np.floor((local[:, 0] / pad.width + 0.5) * pad.samples_x).astype(int)
    cz = np.floor((local[:, 2] / pad.length + 0.5) * pad.samples_z).astype(int)
    foot = (cx >= 0) & (cx < pad.samples_x) & (cz >= 0) & (cz < pad.samples_z)
    ny = region_normals @ r[:, 1]
    cells = pad.samples_x * pad.samples_z
    # finger 1 sits on +y and looks along -y: it needs surface on +y whose normal has +y
    for side in (foot & (local[:, 1] > 0.0) & (ny > -opposing_cos), foot & (local[:, 1] < 0.0) & (ny < opposing_cos)):
        if np.unique(cx[side] * pad.samples_z + cz[side]).size < min_share * cells:
            return False
    return True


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
        rot = skill.hand_plane.hand2object[:3, :3].copy()
        # the grasp point (between the fingertips) projected onto the hand plane
        x = rot[:, 0]
        g = skill.grasp_point
        t = g - x * float((g - skill.hand_plane.origin) @ x)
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
        x = np.cross(y, z)
        rot = np.column_stack([x, y, z])
        t = skill.grasp_point.copy()
    pose = np.eye(4)
    pose[:3, :3], pose[:3, 3] = rot, t
    return pose


def initial_opening(obj: ObjectModel, gripper: ParallelGripper, skill: Skill, gripper2object: np.ndarray,
                    cfg: PlannerConfig) -> float:
    """Initial opening: the demonstrated hand aperture (thumb tip to index tip) plus a clearance
    on each side, so the pads start around what the human pinched (a bowl's rim, not the whole
    bowl). Region demonstrations use the region's width along the closing axis instead; an
    internal grasp starts inside the region. Clipped to the stroke."""
    c = cfg.lfd.open_clearance
    y = gripper2object[:3, 1]
    s = (skill.contact_points(obj) - gripper2object[:3, 3]) @ y
    if skill.internal:
        width = 2.0 * float(np.min(np.abs(s))) - 2.0 * c
    elif skill.aperture is not None:
        width = skill.aperture + 2.0 * c
    else:
        width = 2.0 * float(np.max(np.abs(s))) + 2.0 * c
    lo, hi = gripper.opening_range(skill.internal)
    return float(np.clip(width, lo, hi))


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
    rcfg = cfg.lfd_resample
    init = initial_pose_from_skill(obj, skill)
    opening0 = initial_opening(obj, gripper, skill, init, cfg)
    target = skill.contact_indices if use_region else np.arange(len(obj.points))
    mask = np.zeros(len(obj.points), bool)
    mask[skill.contact_indices] = True

    def run(pose, opening):
        return refine(obj, gripper, pose, opening, cfg, skill=skill, internal=skill.internal,
                      target_indices=target, use_approach=use_approach, method="lfd")

    def in_contact(r):
        return min(r.contact_share) >= cfg.isf.min_contact_share

    def accepted(r):
        return r.converged and in_contact(r) and r.E_total_mm <= rcfg.accept_E_total_mm

    def offset(r):
        return float(np.linalg.norm(r.gripper2object[:3, 3] - skill.grasp_point))

    def on_region(r):
        # each pad touches the demonstrated contact region, not only some other face nearby
        return min(region_share(obj, gripper, r.gripper2object, r.opening, mask, cfg.isf.contact_tol,
                                skill.internal)) >= cfg.isf.min_contact_share

    best = run(init, opening0)
    first = best
    tried, total_it = 1, best.iterations
    if not accepted(best) and not skill.internal:
        max_app = max(rcfg.max_approach_deg, approach_error_deg(first, skill))
        max_off = max(rcfg.max_offset_m, offset(first))
        region_pts, region_nrm = obj.points[skill.contact_indices], obj.normals[skill.contact_indices]
        for spin in np.radians(rcfg.spins_deg):
            start = init.copy()
            start[:3, :3] = rotation_from_rotvec(init[:3, 2] * spin) @ init[:3, :3]
            if not _region_straddles(region_pts, region_nrm, start, gripper, cfg.lfd.opposing_cos,
                                     cfg.isf.min_contact_share):
                continue  # no region on one side of this jaw: its fit cannot count, skip it
            r = run(start, initial_opening(obj, gripper, replace(skill, aperture=None), start, cfg))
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


def isf_initial_poses(obj: ObjectModel, gripper: ParallelGripper, cfg: PlannerConfig) -> list[np.ndarray]:
    """Guided sampling of initial poses for ISF: k-means centres of the object cloud (C ← k-means)
    with six orientations each (closing axis along each principal axis of the object, approach
    along each of the other two, pointing inward)."""
    icfg = cfg.isf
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
    order = rng.permutation(len(poses))
    return [poses[i] for i in order]


def plan_isf(obj: ObjectModel, gripper: ParallelGripper, cfg: PlannerConfig) -> GraspResult:
    """The ISF baseline: no demonstration; guided sampling and resampling out of local optima.

    Acceptance: a run is accepted at once when it converged, both fingers have at least
    ``min_contact_share`` of their pad samples in contact, the opening is strictly inside the
    stroke, and E_total ≤ ``accept_E_total_mm``. Otherwise it counts as a local optimum and the
    next initial pose is tried, up to ``max_restarts``; the best run (lowest E_total among those
    with both fingers in contact, else lowest overall) is returned.
    """
    t0 = time.perf_counter()
    icfg = cfg.isf
    best: GraspResult | None = None
    best_key = None
    total_iter = 0
    tried = 0
    for pose in isf_initial_poses(obj, gripper, cfg)[: icfg.max_restarts]:
        tried += 1
        r = refine(obj, gripper, pose, gripper.d_max, cfg, skill=None, method="isf")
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
