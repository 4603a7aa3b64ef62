"""Collision-free grasp planning: the loop of paper Fig. 1.

plan (ISF / LfD-ISF of ``cell.grasp.isf``) → check the whole gripper (fingers, palm, flange) as
spheres against the object's spheres and the support plane → if it collides, translate the
gripper by the escape vector (Eq. 10-12; the margin is built into the Minkowski radii) and
re-plan from there → at most ``loop.max_iterations`` rounds. An external grasp that ends that
pass without a collision-free, force-closed plan is restarted from starts resampled within the
contact region (:func:`resample_starts`). A plan that cannot be made collision-free raises
:class:`CollisionUnresolved` with its reason; it is never returned as if it were fine. Every
returned plan carries its force-closure result.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

import numpy as np
from numba import njit

from .config import CollisionConfig
from .errors import BoreTooTight, CollisionUnresolved, EscapeNotFound
from .minkowski import EscapeResult, Floor, ObjectSphereIndex, clearance_grid, escape_vector, exact_clearance
from .quality import ForceClosure, force_closure
from .spheres import DecompositionReport, GripperSpheres, SphereSet, check_pose, decompose_object


@dataclass
class CollisionCheck:
    """Whole-gripper check at one pose.

    ``object_clearance``: smallest sphere-pair gap to the object [m] (negative = penetration,
    +inf = no pair within reach); ``floor_clearance``: lowest gripper sphere above the plane [m].
    """

    colliding: bool
    object_clearance: float
    floor_clearance: float


class CollisionScene:
    """An object (spheres, KD-trees, Eq. 12 field), the gripper's spheres and the floor.

    Parameters
    ----------
    obj : ObjectModel
    gripper : ParallelGripper
    cfg : CollisionConfig
    floor : Floor, optional
        Support plane in the object frame.
    """

    def __init__(self, obj, gripper, cfg: CollisionConfig, floor: Floor | None = None):
        self.cfg = cfg
        self.obj = obj
        self.gripper = gripper
        dc = self.cfg.decomposition
        self.object_spheres, self.report = decompose_object(obj, dc, cache_dir=self.cfg.cache_path)
        self.index = ObjectSphereIndex(self.object_spheres, self.cfg.escape.object_cell)
        setback = dc.protrusion + self.cfg.loop.pad_clearance
        self.gripper_model = GripperSpheres(gripper, protrusion=dc.protrusion, voxel=max(dc.voxel, 0.002),
                                            pad_setback=setback, body_protrusion=2.5 * dc.protrusion)
        self.floor = floor

    @property
    def closed_pair_reach(self) -> float:
        """[m] the farthest any finger sphere of the closed pair (internal stroke end) reaches from
        the gripper's z axis: the radius of the smallest bore, in the sphere model, the closed
        pair fits without touching a wall whose own spheres did not protrude."""
        if not hasattr(self, "_closed_reach"):
            lo = self.gripper.opening_range(True)[0]
            f = self.gripper_model.at(lo, True, parts=("finger1", "finger2"))
            self._closed_reach = float((np.hypot(f.centers[:, 0], f.centers[:, 1]) + f.radii).max())
        return self._closed_reach

    def gripper_spheres(self, gripper2object: np.ndarray, opening: float, internal: bool) -> SphereSet:
        """The whole gripper's spheres in the object frame."""
        pose = check_pose(gripper2object, "gripper2object")
        return self.gripper_model.at(opening, internal).transformed(pose)

    def check(self, gripper2object: np.ndarray, opening: float, internal: bool = False) -> CollisionCheck:
        g = self.gripper_spheres(gripper2object, opening, internal)
        oc = exact_clearance(self.index, g, 0.0)
        fc = np.inf
        if self.floor is not None:
            fc = float((g.centers @ self.floor.normal - g.radii).min() - self.floor.offset)
        return CollisionCheck(bool(oc < 0 or fc < 0), oc, fc)

    def escape(self, gripper2object: np.ndarray, opening: float, internal: bool = False) -> EscapeResult:
        g = self.gripper_spheres(gripper2object, opening, internal)
        return escape_vector(self.index, g, self.cfg.escape, floor=self.floor)


@dataclass
class SafeGrasp:
    """A plan after the collision loop.

    Attributes
    ----------
    grasp : cell.grasp.isf.GraspResult
        The final plan (pose, opening, fitting error).
    collision_free : bool
    check : CollisionCheck
    force_closure : ForceClosure
    iterations : int
        Loop rounds over all passes (1 = the first plan was already free).
    escapes : list of EscapeResult
    optimal : bool
        The final pose is a converged re-plan (not only an escaped pose).
    reason : str
    time_s : float
        Wall time of the whole loop [s].
    resampled : int
        Resampled starts tried after the first pass (:func:`resample_starts`; 0 = none needed).
    resample_spin_deg : float
        Turn of the accepted resampled start about the approach [deg].
    region_fallback : bool
        No good grasp on the demonstrated contact region: this one was planned with the pads
        matched to the whole part near it (``loop.region_fallback``).
    off_region_m : float or None
        Farther pad centre's distance to the nearest contact-region point [m] (None: no region).
    """

    grasp: object
    collision_free: bool
    check: CollisionCheck
    force_closure: ForceClosure
    iterations: int
    escapes: list = field(default_factory=list)
    optimal: bool = True
    reason: str = "ok"
    time_s: float = 0.0
    resampled: int = 0
    resample_spin_deg: float = 0.0
    region_fallback: bool = False
    off_region_m: float | None = None

    def record(self, gripper) -> dict:
        """JSON record: pose, opening, pads (centre + normal, object frame), flags."""
        g = self.grasp
        return {
            "gripper2object": np.asarray(g.gripper2object).tolist(),
            "opening_m": float(g.opening),
            "pads": g.pads(gripper),
            "collision_free": bool(self.collision_free),
            "force_closure": bool(self.force_closure.force_closure),
            "force_closure_detail": {"reason": self.force_closure.reason,
                                     "angles_deg": [float(np.degrees(a)) for a in self.force_closure.angles],
                                     "contacts": list(self.force_closure.contacts)},
            "optimal": bool(self.optimal),
            "E_total_mm": float(g.E_total_mm),
            "iterations": int(self.iterations),
            "escape_lengths_m": [e.length for e in self.escapes],
            "escape_times_s": [e.time_s for e in self.escapes],
            "escape_cpu_times_s": [e.cpu_time_s for e in self.escapes],
            "object_clearance_m": None if not np.isfinite(self.check.object_clearance) else float(self.check.object_clearance),
            "resampled_starts": int(self.resampled),
            "resample_spin_deg": float(self.resample_spin_deg),
            "time_s": float(self.time_s),
            "region_fallback": bool(self.region_fallback),
            "off_region_m": None if self.off_region_m is None else float(self.off_region_m),
            "reason": self.reason,
        }


def contact_opening(scene: CollisionScene, gripper2object: np.ndarray, opening: float, internal: bool,
                    search: float = 0.012, tol: float = 2.5e-4) -> float | None:
    """The opening at which the fingers, moving along the closing axis from the free side, first
    touch: the jaw stops at contact instead of at the least-squares opening (a flat pad in a
    round bore touches with its edges while its centre line stays off the wall).

    Returns the opening [m] (bisection to ``tol``), or None when even ``search`` of extra travel
    towards the free side (closing for internal grasps, opening for external) does not free the
    fingers, or the stroke ends first.
    """
    lo_lim, hi_lim = scene.gripper.opening_range(internal)
    sign = -1.0 if internal else 1.0   # direction that moves the pads away from the walls
    far = float(np.clip(opening + sign * search, lo_lim, hi_lim))
    fingers_free = _fingers_free(scene, gripper2object, internal, span=(opening, far))
    if fingers_free(opening):
        return opening
    if not fingers_free(far):
        return None
    return _bisect_first_contact(fingers_free, far, opening, tol)


def open_to_contact(scene: CollisionScene, gripper2object: np.ndarray, free_opening: float, internal: bool,
                    tol: float = 2.5e-4) -> float | None:
    """From a free jaw shape, move the fingers towards the walls (open for internal grasps,
    close for external) until they first touch; None when they reach the stroke end untouched."""
    lo, hi = scene.gripper.opening_range(internal)
    end = hi if internal else lo
    fingers_free = _fingers_free(scene, gripper2object, internal, span=(free_opening, end))
    if not fingers_free(free_opening) or fingers_free(end):
        return None
    return _bisect_first_contact(fingers_free, free_opening, end, tol)


def _fingers_free(scene: CollisionScene, gripper2object: np.ndarray, internal: bool,
                  parts: tuple[str, ...] = ("finger1", "finger2"), span: tuple[float, float] | None = None):
    """Predicate: at this opening the fingers ``parts`` clear the object's spheres.

    ``span``: the openings [m] the caller will ask about (either order). The fingers only slide
    along the closing axis, so between two openings each finger's spheres stay inside the box
    (gripper frame) around both ends' centres: object spheres farther than any sphere pair's
    reach from every finger's box touch no finger at any opening of the span, and the predicate
    scans only the others (the same answer; the jaw bisection asks some ten times per escape
    stage, and the part between the fingers is most of what the full scan visits)."""
    index = scene.index if span is None else _swept_index(scene, gripper2object, internal, parts, span)
    lo, hi = (-np.inf, np.inf) if span is None else (min(span), max(span))
    # the pose checked once, the fingers' spheres at each opening as GripperSpheres.at builds
    # them, moved as SphereSet.transformed moves them: the same centres, value for value
    pose = check_pose(gripper2object, "gripper2object")
    rot_t, shift = pose[:3, :3].T, pose[:3, 3]
    fingers = scene.gripper_model.fingers_at(internal, parts)

    def free(o: float) -> bool:
        c, r = fingers(o)
        sp = SphereSet.trusted(c @ rot_t + shift, r)
        return exact_clearance(index if lo <= o <= hi else scene.index, sp, 0.0) == float("inf")
    return free


class _SweptIndex(NamedTuple):
    """The x-ordered object spheres that :func:`exact_clearance` scans, a subset of an index's."""

    xs: np.ndarray
    xs_centers: np.ndarray
    xs_radii: np.ndarray
    rmax: float
    all_grid: tuple  # the same spheres in a uniform grid (minkowski.clearance_grid)


def _swept_index(scene: CollisionScene, gripper2object: np.ndarray, internal: bool, parts, span) -> _SweptIndex:
    """The object spheres (in x order) that can touch one of the fingers ``parts`` at some
    opening of ``span``: in the gripper frame, centres within the largest pair reach of a
    finger's box around its spheres' centres at both ends of the span (a finger slides along
    the closing axis, so each sphere's centre moves on a straight line between them)."""
    full = scene.index
    # the object's sphere centres in the gripper frame (x order kept)
    rot, t = gripper2object[:3, :3], gripper2object[:3, 3]
    x = (full.xs_centers - t) @ rot
    keep = np.zeros(len(x), dtype=bool)
    for part in parts:
        ends = [scene.gripper_model.at(o, internal, parts=(part,)) for o in span]
        c = np.concatenate([e.centers for e in ends])
        reach = (float(max(e.radii.max() for e in ends)) + full.rmax) * (1.0 + 1e-6) + 1e-9
        keep |= ((x >= c.min(axis=0) - reach) & (x <= c.max(axis=0) + reach)).all(axis=1)
    i = np.flatnonzero(keep)  # ascending: the x order stays
    centers, radii = np.ascontiguousarray(full.xs_centers[i]), np.ascontiguousarray(full.xs_radii[i])
    grid = clearance_grid(centers, radii, full.grid_cell) if len(i) else ()
    return _SweptIndex(np.ascontiguousarray(full.xs[i]), centers, radii, full.rmax, grid)


def _bisect_first_contact(fingers_free, free: float, colliding: float, tol: float) -> float:
    """The last free opening between a free and a colliding one, to ``tol`` [m]."""
    a, b = free, colliding
    while abs(b - a) > tol:
        mid = 0.5 * (a + b)
        if fingers_free(mid):
            a = mid
        else:
            b = mid
    return a


def centre_jaw(scene: CollisionScene, gripper2object: np.ndarray, opening: float, step: float = 0.004,
               tol: float = 2.5e-4) -> tuple[np.ndarray, float] | None:
    """External grasp: close each finger on its own from its free side until it first touches and
    centre the gripper between the two contacts (shift along the closing axis).

    A parallel jaw closing on a part resting on a table pushes it with the first finger until the
    second one touches; relative to the part the gripper then sits centred between the two
    contacts, with both pads on the surface. The symmetric jaw of :func:`contact_opening` instead
    stops when the first finger touches and leaves the other pad off the surface.

    Returns (pose, opening) or None when a finger is not free fully retracted or never touches.
    """
    g = scene.gripper
    lo, hi = g.d_min, g.d_max
    half = []
    for name in ("finger1", "finger2"):
        free = _fingers_free(scene, gripper2object, False, parts=(name,), span=(lo, hi))
        if not free(hi):
            return None
        a = hi
        b = None
        o = hi - step
        while o > lo - 1e-12:
            if not free(max(o, lo)):
                b = max(o, lo)
                break
            a = max(o, lo)
            o -= step
        if b is None:
            return None
        a = _bisect_first_contact(free, a, b, tol)
        half.append(a / 2)          # this finger's pad face at +-a/2 along the closing axis
    h1, h2 = half
    pose = gripper2object.copy()
    pose[:3, 3] += 0.5 * (h1 - h2) * gripper2object[:3, 1]
    return pose, float(h1 + h2)


@dataclass
class _Attempt:
    """One run of the loop with one match set: the first pass, its escaped-pose fallback and the
    resampled restarts. ``ok`` = collision-free and force-closed."""

    res: object
    chk: CollisionCheck
    ok: bool
    optimal: bool
    reason: str
    rounds: int
    escapes: list
    resampled: int
    spin: float


def resample_starts(obj, gripper, start: np.ndarray, region: np.ndarray | None, rcfg) -> list[tuple[np.ndarray, float]]:
    """Resampled start poses within the contact region, for a pass of the loop that ended
    without a collision-free, force-closed grasp (paper: resampling out of a local optimum).

    ``start`` turned about its own approach (gripper z) through its origin by each of
    ``rcfg.spins_deg``: the approach and the grasp point are what the demonstration showed, the
    turn of the fingers about the approach is what a pinch across an edge gets wrong. A turned
    start is kept only while it stays within the region: under each pad — the pad's footprint
    (pad width along x by pad length along z) swept along the closing axis, on its own side of
    the origin — lie at least ``rcfg.min_region_points`` region points. For a method without a
    region the region is the whole object. At most ``rcfg.max_starts`` starts, in the order of
    ``spins_deg``.

    Parameters
    ----------
    obj : ObjectModel
    gripper : ParallelGripper
    start : ndarray, shape (4, 4)
        gripper2object of the first pass's start.
    region : ndarray of int, shape (K,), optional
        Object point indices the pads are matched to (None: the whole object).
    rcfg : ResampleConfig

    Returns
    -------
    list of (gripper2object (4, 4), spin [deg])
    """
    from ..transforms import rotation_from_rotvec

    pts = obj.points if region is None else obj.points[np.asarray(region)]
    half_w, half_l = gripper.config.pad.width / 2, gripper.config.pad.length / 2
    out = []
    for spin in rcfg.spins_deg:
        if len(out) >= rcfg.max_starts:
            break
        pose = start.copy()
        pose[:3, :3] = rotation_from_rotvec(start[:3, 2] * np.radians(spin)) @ start[:3, :3]
        q = (pts - pose[:3, 3]) @ pose[:3, :3]       # region in the turned start's frame
        under = (np.abs(q[:, 0]) <= half_w) & (np.abs(q[:, 2]) <= half_l)
        if min(int((under & (q[:, 1] > 0)).sum()), int((under & (q[:, 1] < 0)).sum())) >= rcfg.min_region_points:
            out.append((pose, float(spin)))
    return out


def _match_set(refine_kw: dict) -> np.ndarray | None:
    """The object point indices ``refine`` matches the pads to with these keywords (None: the
    whole object)."""
    region = refine_kw.get("target_indices")
    sk = refine_kw.get("skill")
    if region is None and sk is not None:
        region = sk.contact_indices
    return None if region is None else np.asarray(region)


def off_region_distance(obj, gripper, grasp, region: np.ndarray) -> float:
    """How far a grasp's pads are from the contact region: the larger of the two pad centres'
    distances to the nearest region point [m] (0 when both pad centres lie on the region's
    samples).

    Parameters
    ----------
    obj : ObjectModel
    gripper : ParallelGripper
    grasp : cell.grasp.isf.GraspResult
    region : ndarray of int, shape (K,)
        Object point indices of the contact region.
    """
    region = np.asarray(region)
    centres = np.array([pd["center"] for pd in grasp.pads(gripper)], float)
    if (not len(region) or region.dtype.kind not in "iu" or region.min() < 0
            or region.max() >= len(obj.points)):
        pts = obj.points[region]  # the general case (an empty region raises as numpy's min does)
        diff = pts[None, :, :] - centres[:, None, :]
        return float(np.sqrt(np.einsum("ijk,ijk->ij", diff, diff)).min(axis=1).max())
    # two query points: a direct scan of the region (O(K)) instead of a KD-tree built per call
    # (the tree's build was ~8 ms of the service's escape stage on the mug), in one compiled
    # pass over the region's rows (numpy's squared distances to the bit; sqrt is monotonic, so
    # the root of the smallest is the smallest root)
    pts = np.ascontiguousarray(obj.points, float)
    return float(np.sqrt(_nearest_sq(pts, np.ascontiguousarray(region, np.int64), centres)).max())


@njit(cache=True, nogil=True)
def _nearest_sq(points, rows, centres):
    """Per centre (C, 3) the smallest squared distance (C,) to ``points[rows]`` (K rows of (N, 3)),
    each summed as numpy's ``einsum("ijk,ijk->ij")`` sums it, ``(x² + z²) + y²`` (numpy 2's
    three-term loop; tests/test_collision_resample.py pins it to the bit); NaN if one is."""
    out = np.empty(centres.shape[0])
    for i in range(centres.shape[0]):
        cx, cy, cz = centres[i, 0], centres[i, 1], centres[i, 2]
        best = np.inf
        for r in range(rows.shape[0]):
            k = rows[r]
            dx, dy, dz = points[k, 0] - cx, points[k, 1] - cy, points[k, 2] - cz
            d2 = (dx * dx + dz * dz) + dy * dy  # the order numpy's einsum sums the three in
            if d2 < best:
                best = d2
            elif d2 != d2:
                best = d2
                break
        out[i] = best
    return out


_nearest_sq(np.zeros((1, 3)), np.zeros(1, np.int64), np.zeros((2, 3)))  # compiled at import, never in a job


def _as_result(grasp, pose: np.ndarray, opening: float, obj, gripper, plan_cfg, internal: bool,
               converged: bool = False):
    """The GraspResult of an escaped (not re-planned) pose, with its fitting error."""
    from dataclasses import replace

    from ..grasp.isf import surface_fitting_error

    ep, en, et = surface_fitting_error(obj, gripper, pose, opening, plan_cfg.metric.lambda_mm, internal)
    return replace(grasp, gripper2object=pose, opening=opening, E_p_mm=ep, E_n=en, E_total_mm=et, converged=converged)


@dataclass(frozen=True)
class BoreEntry:
    """Whether the closed finger pair's spheres fit an internal grasp's bore (:func:`bore_entry`).

    ``diameter_m``: circle fitted to the wall region across the approach; ``needed_m``: the
    closed pair's sphere reach plus the object spheres' protrusion, times two (the model's own
    entry diameter); ``clearance_per_side_m`` = (diameter - needed) / 2; ``ok``: clearance at
    least ``internal.entry_clearance``; ``fit_rms_m``: RMS radial residual of the fit."""

    diameter_m: float
    needed_m: float
    clearance_per_side_m: float
    ok: bool
    fit_rms_m: float

    def record(self) -> dict:
        return {"bore_diameter_mm": 1e3 * self.diameter_m, "needed_mm": 1e3 * self.needed_m,
                "clearance_per_side_mm": 1e3 * self.clearance_per_side_m, "ok": bool(self.ok),
                "fit_rms_mm": 1e3 * self.fit_rms_m}


def fit_bore(points: np.ndarray, approach: np.ndarray) -> tuple[float, float]:
    """Diameter [m] of the circle fitted (algebraic least squares, Kåsa) to ``points`` (K, 3)
    [m] projected on the plane normal to ``approach`` (3,), and the fit's RMS radial residual
    [m]. The axis is taken along the approach (the demonstration's); the centre is fitted, so a
    region on part of the wall (an arc) gives the bore too."""
    a = np.asarray(approach, float)
    a = a / np.linalg.norm(a)
    tmp = np.array([1.0, 0.0, 0.0]) if abs(a[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = np.cross(a, tmp)
    u /= np.linalg.norm(u)
    v = np.cross(a, u)
    p = np.asarray(points, float)
    p = p - p.mean(axis=0)  # conditioning: the fit in coordinates about the region's centroid
    x, y = p @ u, p @ v
    m = np.column_stack([2.0 * x, 2.0 * y, np.ones(len(x))])
    (cx, cy, c), *_ = np.linalg.lstsq(m, x * x + y * y, rcond=None)
    r = float(np.sqrt(max(c + cx * cx + cy * cy, 0.0)))
    res = np.hypot(x - cx, y - cy) - r
    return 2.0 * r, float(np.sqrt(np.mean(res * res)))


def bore_entry(scene: CollisionScene, region: np.ndarray, approach: np.ndarray) -> BoreEntry:
    """The bore gate of an internal grasp: the wall region ``region`` (indices into the object's
    points) fitted with a circle across ``approach`` (:func:`fit_bore`) against the diameter the
    closed finger pair needs in the collision model, ``2 (closed_pair_reach + protrusion)``: the
    object's spheres stick out of the wall by up to ``decomposition.protrusion``, so a narrower
    bore has no pose inside it where the closed pair's spheres are free, and every escape of the
    loop leaves the bore (abc_obj_28, 26.1 mm: 110 escapes of 23-28 mm in 20 samples, none
    successful; docs/collision.md, session 21)."""
    d, rms = fit_bore(scene.obj.points[np.asarray(region)], approach)
    needed = 2.0 * (scene.closed_pair_reach + scene.cfg.decomposition.protrusion)
    side = 0.5 * (d - needed)
    return BoreEntry(d, needed, side, bool(side >= scene.cfg.internal.entry_clearance), rms)


def plan_collision_free(scene: CollisionScene, plan_cfg, gripper2object_init: np.ndarray, opening_init: float,
                        internal: bool = False, avoid: bool = True, strict: bool = True, check=None,
                        **refine_kw) -> SafeGrasp:
    """Fig. 1 loop around ``cell.grasp.isf.refine``.

    Parameters
    ----------
    scene : CollisionScene
    plan_cfg : cell.grasp.isf.PlannerConfig
    gripper2object_init : ndarray, shape (4, 4)
    opening_init : float [m]
    internal : bool
        Pads face outward and open against an inner wall.
    avoid : bool
        False: plan once and only report the collision (Table 2's "without").
    strict : bool
        Raise :class:`CollisionUnresolved` when no collision-free plan is found (else return it
        flagged ``collision_free=False`` with the reason, for benchmarks).
    check : callable, optional
        Called with no arguments before every re-plan round; it raises to stop the loop (the
        service passes its job's cancel/abort check, so a stop is honoured within one round
        instead of at the end of the stage).
    **refine_kw
        Passed to ``refine`` (``skill``, ``target_indices``, ``use_approach``). The pads' match
        set (``target_indices``, else ``skill.contact_indices``, else the whole object) is also
        the region the resampled starts must stay over.

    Raises
    ------
    CollisionUnresolved
        ``strict`` and the loop ended colliding (reason: iterations exhausted / no escape).
    BoreTooTight
        Internal grasp with avoidance, ``internal.refuse_tight_bore`` on, and the closed finger
        pair's spheres do not fit the bore fitted to the match set (:func:`bore_entry`); raised
        before any planning, ``strict`` or not (it is a refusal of the request, not a result).
    """
    from ..grasp.isf import refine

    t0 = time.perf_counter()
    obj, gripper, cfg = scene.obj, scene.gripper, scene.cfg
    check_pose(gripper2object_init, "gripper2object_init")
    sk0 = refine_kw.get("skill")
    if internal and avoid and cfg.internal.refuse_tight_bore and sk0 is not None:
        wall = _match_set(refine_kw)
        if wall is not None and len(wall) >= 3:
            be = bore_entry(scene, wall, sk0.approach)
            if not be.ok:
                raise BoreTooTight(
                    f"bore {be.diameter_m * 1e3:.2f} mm: the closed finger pair needs {be.needed_m * 1e3:.2f} mm in "
                    f"the collision model ({be.clearance_per_side_m * 1e3:+.2f} mm per side, "
                    f"internal.entry_clearance {cfg.internal.entry_clearance * 1e3:.2f} mm)", **be.record())
    g = scene.gripper
    # The jaw's most retracted shape (closed for internal grasps, fully open for external).
    o_retract = g.opening_range(internal)[0] if internal else g.d_max
    fc_seen: dict = {}

    def closure(pose: np.ndarray, opening: float, inner: bool):
        """``force_closure`` of one jaw shape, computed once per call of the loop: the jaw's
        centring, ``good`` and the final record ask about the same grasp (a pure function of
        the pose, the opening and the side; ~1 ms each on the service's mug)."""
        key = (pose.tobytes(), float(opening), bool(inner))
        fc = fc_seen.get(key)
        if fc is None:
            fc = fc_seen[key] = force_closure(obj, gripper, pose, opening, inner, cfg.force_closure)
        return fc

    def jaw_to_contact(r):
        """The fit's pose with the jaw stopped where the fingers first touch."""
        o = contact_opening(scene, r.gripper2object, r.opening, internal)
        if o == r.opening:
            # Not touching at the fitted opening: a parallel jaw keeps moving until it touches
            # (a stroke end without contact leaves the fitted opening).
            o = open_to_contact(scene, r.gripper2object, r.opening, internal) or r.opening
        if o is None:
            # Pressed in deeper than the search window: come from the retracted jaw instead.
            o = open_to_contact(scene, r.gripper2object, o_retract, internal)
        if o is not None and o != r.opening:
            r = _as_result(r, r.gripper2object, o, obj, gripper, plan_cfg, internal, converged=r.converged)
        if not internal and cfg.loop.centre_jaw and not closure(r.gripper2object, r.opening, False).force_closure:
            cj = centre_jaw(scene, r.gripper2object, r.opening)
            if cj is not None:
                c = _as_result(r, cj[0], cj[1], obj, gripper, plan_cfg, False, converged=r.converged)
                if closure(c.gripper2object, c.opening, False).force_closure:
                    r = c
        return r

    def replan(pose, opening, kw, lock_depth=False):
        if check is not None:
            check()
        kw = dict(kw)
        if lock_depth:
            kw["lock_depth"] = True
        r = refine(obj, gripper, pose, opening, plan_cfg, internal=internal, **kw)
        return jaw_to_contact(r) if avoid else r

    def good(r, c) -> bool:
        if c.colliding:
            return False
        return closure(r.gripper2object, r.opening, internal).force_closure

    def fig1(pose_init, opening0, first: bool, kw: dict):
        """One pass of the loop from ``pose_init``: (result, check, rounds, escapes, last escaped
        pose, reason). ``first``: the pass from the given start, which runs the along-approach
        search when the free plan is not in force closure; a resampled start gets the rest of
        the loop only (the search costs up to 13 re-plans; the next restart is the cheaper try).
        ``kw``: passed to ``refine`` (what the pads are matched to).
        """
        res = replan(pose_init, opening0, kw)
        escapes: list[EscapeResult] = []
        chk = scene.check(res.gripper2object, res.opening, internal)
        it = 1
        reason = "ok"
        last_free = None
        while chk.colliding and avoid:
            if it > cfg.loop.max_iterations:
                reason = "iterations_exhausted"
                break
            # Escape with the jaw retracted: a translation alone cannot free two fingers pressed
            # into opposite walls, the jaw motion can.
            try:
                e = scene.escape(res.gripper2object, o_retract, internal)
            except EscapeNotFound as err:
                reason = f"escape_not_found: {err.message}"
                break
            escapes.append(e)
            pose = res.gripper2object.copy()
            pose[:3, 3] += e.vector
            last_free = _as_result(res, pose, o_retract, obj, gripper, plan_cfg, internal)
            if e.length == 0.0:
                # The retracted gripper is already free here: only the jaw collided. Open it to
                # contact at this pose (the fit's converged pose) instead of re-planning.
                o = open_to_contact(scene, pose, o_retract, internal)
                if o is not None:
                    cand = _as_result(res, pose, o, obj, gripper, plan_cfg, internal, converged=res.converged)
                    c = scene.check(pose, o, internal)
                    if not c.colliding:
                        res, chk = cand, c
                        it += 1
                        break
            # Re-plan from the escaped pose; if the fit pulls back into collision (or out of force
            # closure), re-plan again with the escaped depth along the approach held (a shallow
            # hole, or the support plane under a through hole).
            nxt = replan(pose, res.opening, kw)
            c = scene.check(nxt.gripper2object, nxt.opening, internal)
            if not good(nxt, c):
                alt = replan(pose, res.opening, kw, lock_depth=True)
                ca = scene.check(alt.gripper2object, alt.opening, internal)
                if good(alt, ca) or (c.colliding and not ca.colliding):
                    nxt, c = alt, ca
            res, chk = nxt, c
            it += 1
        if avoid and not chk.colliding and it <= cfg.loop.max_iterations and not good(res, chk):
            # Free but not in force closure (the fit stopped with the pads on a chord, touching
            # with their corners): one more re-plan from the same pose with the jaw retracted, so
            # the opening step starts clear of the walls.
            start = res.gripper2object.copy()
            sk = kw.get("skill")
            if sk is not None:
                # ... and with the pad midpoint moved across the approach onto the demonstrated
                # grasp point (the depth along the approach is kept).
                z = start[:3, 2]
                off = sk.grasp_point - start[:3, 3]
                start[:3, 3] += off - (off @ z) * z
            tries = [(start, False), (start, True)] + ([(res.gripper2object, True)] if sk is not None else [])
            found = False
            for pose0, lock in tries:
                alt = replan(pose0, o_retract, kw, lock_depth=lock)
                ca = scene.check(alt.gripper2object, alt.opening, internal)
                if good(alt, ca):
                    res, chk = alt, ca
                    it += 1
                    found = True
                    break
            if not found and not internal and first:
                # Still no force closure: the jaw stopped on a wider section of the part along
                # the finger length (the 100 mm fingers touch with their bodies, the pads hang
                # clear), or the pads hang past an edge. Move the gripper along its approach
                # (back off first, then advance, alternating, ``loop.backoff_steps``) so the pads
                # come level with a graspable section, and re-plan there with the depth held;
                # the first collision-free, force-closed result wins. The same search runs for
                # every method.
                base = res.gripper2object.copy()
                base_res = res
                for back in cfg.loop.backoff_steps:
                    pose0 = base.copy()
                    pose0[:3, 3] -= back * base[:3, 2]
                    if scene.check(pose0, o_retract, internal).colliding:
                        continue
                    alt = replan(pose0, o_retract, kw, lock_depth=True)
                    ca = scene.check(alt.gripper2object, alt.opening, internal)
                    if good(alt, ca):
                        res, chk = alt, ca
                        it += 1
                        break
                    if cfg.loop.backoff_close_jaw:
                        # The re-plan at the held depth slides the pads back onto the section the
                        # fit preferred (often the narrow one the finger bodies overhang), undoing
                        # the shift. The jaw closed at the shifted pose itself is a grasp in its
                        # own right (not a converged fit: counted as not optimal).
                        sh = jaw_to_contact(_as_result(base_res, pose0, o_retract, obj, gripper, plan_cfg, internal))
                        cs = scene.check(sh.gripper2object, sh.opening, internal)
                        if good(sh, cs):
                            res, chk = sh, cs
                            it += 1
                            break
        return res, chk, it, escapes, last_free, reason

    def attempt(kw) -> _Attempt:
        """The first pass from the given start, its escaped-pose fallback and the resampled
        restarts, with the pads matched as ``kw`` says."""
        res, chk, it, escapes, last_free, reason = fig1(gripper2object_init, opening_init, True, kw)
        optimal = True
        if chk.colliding and avoid and last_free is not None:
            # The re-plan keeps pulling the gripper back into contact: fall back to the last escaped
            # pose, which is collision-free by construction but not a converged fit.
            o = open_to_contact(scene, last_free.gripper2object, last_free.opening, internal)
            if o is not None:
                last_free = _as_result(last_free, last_free.gripper2object, o, obj, gripper, plan_cfg, internal)
            c2 = scene.check(last_free.gripper2object, last_free.opening, internal)
            if not c2.colliding:
                res, chk, optimal = last_free, c2, False
                reason = "escaped_pose_not_replanned"
        resampled, spin = 0, 0.0
        ok = good(res, chk)
        if avoid and not internal and not ok:
            # Still not collision-free and force-closed: the fit from the given start ended in a
            # local optimum the loop cannot leave (a pad out of contact, the jaw stopped by a finger
            # body). Restart the loop, jaw retracted, from start poses within the contact region the
            # pads are matched to (the demonstrated region; the whole object for a method without
            # one), turned about the approach (:func:`resample_starts`); the first collision-free,
            # force-closed result wins. The same rule and budget for every method. Internal grasps
            # are not resampled: in a bore the turn about the axis is the same grasp again.
            for start, s_deg in resample_starts(obj, gripper, gripper2object_init, _match_set(kw), cfg.loop.resample):
                resampled += 1
                r2, c2, it2, e2, _, _ = fig1(start, o_retract, False, kw)
                it += it2
                escapes += e2
                if good(r2, c2):
                    res, chk, optimal, reason, ok = r2, c2, True, "ok", True
                    spin = s_deg
                    break
        return _Attempt(res, chk, ok, optimal, reason, it, escapes, resampled, spin)

    given = attempt(refine_kw)
    region = _match_set(refine_kw)
    if region is not None and len(region) >= len(obj.points):
        region = None   # matched to the whole part: there is no region to be off
    fb = cfg.loop.region_fallback
    best, fallback, off_region = given, False, None
    # rounds, escapes and restarts count over every attempt made
    it, escapes, resampled = given.rounds, list(given.escapes), given.resampled
    if region is not None:
        off_region = off_region_distance(obj, gripper, given.res, region)
    if fb.enabled and avoid and not internal and region is not None and not given.ok:
        # No collision-free, force-closed grasp on the demonstrated region (the region's faces are
        # blocked by the table, or the fit there keeps ending with a pad off the part). Plan once
        # more along the demonstrated approach with the pads matched to the whole part near it, as
        # a planner without the region would, and accept it only within
        # ``loop.region_fallback.max_off_region_m`` of the region. The grasp is flagged
        # ``region_fallback`` so the operator and the MES see it is not where it was taught.
        alt = attempt({**refine_kw, "target_indices": np.arange(len(obj.points))})
        it, escapes, resampled = it + alt.rounds, escapes + alt.escapes, resampled + alt.resampled
        d_off = off_region_distance(obj, gripper, alt.res, region)
        if alt.ok and d_off <= fb.max_off_region_m:
            best, fallback, off_region = alt, True, d_off
    res, chk, optimal, reason, spin = best.res, best.chk, best.optimal, best.reason, best.spin
    fc = closure(res.gripper2object, res.opening, internal)
    # Optimal = a converged fit with both pads in contact (not only an escaped pose).
    optimal = bool(optimal and res.converged and min(fc.contacts) >= cfg.force_closure.min_contacts)
    if not optimal and reason == "ok":
        reason = "fit_not_converged" if not res.converged else "pads_not_in_contact"
    out = SafeGrasp(res, not chk.colliding, chk, fc, it, escapes, optimal, reason if chk.colliding or not optimal else "ok",
                    time.perf_counter() - t0, resampled, spin, fallback, off_region)
    if chk.colliding and avoid and strict:
        raise CollisionUnresolved(f"no collision-free grasp after {it} rounds ({reason})",
                                  reason=reason, object_clearance=chk.object_clearance,
                                  floor_clearance=chk.floor_clearance)
    return out


def floor_under(obj, up: np.ndarray, clearance: float) -> Floor:
    """The support plane the object rests on: normal ``up`` (object frame, unit), through the
    object's lowest surface point along ``up``."""
    up = np.asarray(up, float)
    up = up / np.linalg.norm(up)
    return Floor(up, float((obj.points @ up).min()), clearance)
