"""The demonstration as the plan stage uses it on a placed part: its symmetric equivalent and its
approach tilted toward the table normal (issue 13, Method 3's definition).

A demonstration is stored in the object frame. Mapped to a random rest pose its approach can
point steeply sideways, and a top-mounted gripper on a 6-axis arm then either cannot reach it or
escapes the table until the pads lose the part (measured: mapped approach < 30 deg from straight
down held 6/6, 65-75 deg held 0/5). Two remedies an experienced grasp engineer uses, both
keeping what the human showed:

- **Symmetric equivalent.** A part whose shape maps onto itself under a turn (a box turned
  180 deg) cannot be told apart from its twin by the camera. The demonstration is mapped to every
  such equivalent of the localised pose and the one whose approach points closest to straight
  down is planned: the demonstrated face is the one the human saw from above, not whichever twin
  the localiser returned.
- **Tilt about the closing axis.** The demonstrated hand frame (approach Z, closing axis Y) is
  turned about Y, through the grasp point, toward straight down: the pads stay on the same contact
  region, the closing axis is kept, only the approach changes. The tilt is the smallest that
  brings the approach within ``threshold_deg`` of straight down, at most ``max_deg``.
- **Level the closing axis** (session 10). A closing axis that stays steep above the table after
  the tilt (no turn about it brings it down) puts one pad under the part: on the tune seed none
  of the 14 grasps the force-closure test refused was held when run in physics anyway (each had
  a pad touching nothing; ``cell bench pick --execute-refused``). The hand frame is turned about the grasp point, about the
  horizontal axis normal to the closing axis, until the axis is within ``level_threshold_deg`` of
  the table plane (at most ``level_max_deg``), then tilted again; the fit still matches the pads
  to the demonstrated region.
- **Square the pinch to the faces** (session 11). A human hand's thumb-index plane meets a box's
  faces 20-30 deg off square (DexYCB demos, the tune seed); the fit keeps the demonstrated
  approach (its penalty), so the closing axis, normal to it, stays 15-20 deg off the faces' normal
  and the pads touch them with an edge: the box turned in the grip (``slipped``). When the
  closing axis's line through the grasp point meets two faces whose normals are antiparallel,
  the hand frame is turned about the grasp point by the smallest turn that puts the closing axis
  across them (at most ``face_align.max_turn_deg``), then tilted again about it. Session 12: the
  cap was 30 deg with a 40 deg facing cone; the sugar box's demos whose pinch is 31-45 deg off its
  faces slipped or were refused unsquared (tune seed 7), so both are 45 / 50 deg now.
- **The upright candidate** (session 13). When the demo as mapped cannot be placed on its region
  (the escape refuses it, or places it only by the region fallback), the same demo is planned
  again with the tilt aiming at straight down and the closing axis levelled
  (``upright.down_within_deg`` / ``level_within_deg``, the same caps): the same grasp point and
  region, the pads taken from above (:func:`upright_tilt`).
- **Slide the grasp point toward the centre of mass** (session 12). Once the part hangs after the
  rotation, gravity's torque about the closing axis grows with the grasp point's offset from the
  centre of mass along the pads' width, and only the pads' friction patch resists it: the mustard
  bottle's curved sides, pinched 25-50 mm off it, turned out of the grip (tune seed 7). The grasp
  point is slid along the pads' width toward the centre of mass, at most
  ``mass_shift.max_shift_m`` and only as far as the demonstrated region reaches.

Internal grasps (fingers into a bore) are never tilted: their approach is the bore's axis.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
from numba import njit

from ..model.object import ObjectModel
from ..transforms import rotation_from_rotvec
from .scalar import clip1, clip_unit, cross3
from .skill import HandPlane, Skill, sample_columns
from .variant_config import ApproachTiltConfig, FaceAlignConfig, FinalLeverConfig, MassShiftConfig, SymmetricPlanConfig

STANDARD_GRAVITY_M_S2 = 9.81  # [m/s^2] g to three digits (the lever bound's own precision is ~10 %)


def demo_frame(obj: ObjectModel, skill: Skill) -> np.ndarray:
    """The demonstrated hand frame (3, 3) in the object frame: columns X, Y (closing axis), Z
    (approach), as LfD-ISF starts from it: the rotation of :func:`demo_pose`."""
    return demo_pose(obj, skill)[:3, :3]


def demo_pose(obj: ObjectModel, skill: Skill) -> np.ndarray:
    """The demonstrated hand pose (4, 4) in the object frame: :func:`demo_frame` at the grasp point
    (where the fit starts, :func:`cell.grasp.isf.initial_pose_from_skill`)."""
    from .isf import initial_pose_from_skill

    return initial_pose_from_skill(obj, skill)


def off_down_deg(approach: np.ndarray, down: np.ndarray) -> float:
    """Angle [deg] between an approach (3,) and straight down (3,), both unit, same frame."""
    return float(np.degrees(np.arccos(clip1(float(approach @ down), -1.0, 1.0))))


def tilt_angle(frame: np.ndarray, down: np.ndarray, threshold_rad: float, max_rad: float,
               min_gain_rad: float = 0.0) -> float:
    """Signed tilt [rad] about the frame's Y (closing axis) that turns its Z (approach) toward
    ``down`` (3,): the smallest that brings Z within ``threshold_rad`` of ``down``, clipped to
    ``max_rad``. When no turn about Y reaches the threshold (Y itself steep), the turn that
    comes closest (clipped). 0 when Z is already within the threshold, or when the turn brings
    it less than ``min_gain_rad`` nearer ``down`` (a closing axis near vertical: turning about it
    swings the approach sideways, not down).

    Turning Z about Y by t gives ``Z_t . down = cos(phi - t) * s``, with ``phi`` the angle from Z
    to ``down`` projected onto the plane normal to Y and ``s`` the length of that projection."""
    y, z = frame[:, 1], frame[:, 2]
    if float(z @ down) >= np.cos(threshold_rad):
        return 0.0
    dp = down - float(down @ y) * y
    s = float(np.linalg.norm(dp))
    if s < 1e-9:
        return 0.0  # the closing axis is vertical: no turn about it brings Z down
    dp /= s
    phi = float(np.arctan2(float(cross3(z, dp) @ y), float(z @ dp)))
    c = np.cos(threshold_rad) / s
    rest = float(np.arccos(c)) if c <= 1.0 else 0.0
    t = clip1(np.sign(phi) * max(0.0, abs(phi) - rest), -max_rad, max_rad)
    before = float(np.arccos(clip1(float(z @ down), -1.0, 1.0)))
    after = float(np.arccos(clip1(np.cos(phi - t) * s, -1.0, 1.0)))
    return t if before - after >= min_gain_rad else 0.0


def level_rotvec(frame: np.ndarray, down: np.ndarray, threshold_rad: float, max_rad: float,
                 max_elevation_rad: float) -> np.ndarray:
    """The rotation vector (3,) [rad] that levels the frame's Y (closing axis) toward the plane
    normal to ``down`` (3,): the smallest turn, about the horizontal axis normal to Y, that brings
    Y within ``threshold_rad`` of that plane, clipped to ``max_rad``; zero when Y is already
    within it, or steeper than ``max_elevation_rad`` (near vertical the turn's axis Y x up is
    undefined: a tiny change of the localised pose would swing it, and the grasp with it). The
    turn moves the approach with it (the tilt is then applied again)."""
    y = frame[:, 1]
    up = -np.asarray(down, float) / np.linalg.norm(down)
    elev = float(np.arcsin(clip1(float(y @ up), -1.0, 1.0)))
    if abs(elev) <= threshold_rad or abs(elev) > max_elevation_rad:
        return np.zeros(3)
    k = cross3(y, up)
    n = float(np.linalg.norm(k))
    # turning about k by -a lowers Y's elevation by a (k = Y x up is horizontal and normal to Y)
    a = min(abs(elev) - threshold_rad, max_rad)
    return -np.sign(elev) * a * k / n


def tilt_level_turns(frame: np.ndarray, down: np.ndarray, tilt: ApproachTiltConfig) -> list[tuple[str, float, np.ndarray]]:
    """Method 3's turns of a demo frame (3, 3; columns X, Y closing axis, Z approach) whose straight
    down is the unit ``down`` (3,): the tilt about Y (:func:`tilt_angle`), then, with
    ``tilt.level_threshold_deg`` set and the closing axis still steep, its levelling
    (:func:`level_rotvec`) and the tilt again. In order, each as (``demo_variant`` key, angle
    [deg], rotation (3, 3)); zero turns are left out. The plan stage applies them to the skill
    about its grasp point, Method 2's sampled starts to their frames."""
    turns = _tilt_turn("tilt_deg", frame, down, tilt)
    for _, _, rot in turns:
        frame = rot @ frame
    if tilt.level_threshold_deg is not None:
        # a closing axis steep above the table (no tilt about it helps): one pad would have to
        # go under the part; turn it toward level, then tilt again
        rv = level_rotvec(frame, down, np.radians(tilt.level_threshold_deg), np.radians(tilt.level_max_deg),
                          np.radians(tilt.level_max_elevation_deg))
        if np.linalg.norm(rv) > 1e-9:
            rot = rotation_from_rotvec(rv)
            turns.append(("level_deg", float(np.degrees(np.linalg.norm(rv))), rot))
            turns += _tilt_turn("tilt2_deg", rot @ frame, down, tilt)
    return turns


def _tilt_turn(key: str, frame: np.ndarray, down: np.ndarray, tilt: ApproachTiltConfig) -> list[tuple[str, float, np.ndarray]]:
    """The tilt of ``frame`` (3, 3) about its closing axis toward ``down`` (:func:`tilt_angle` with
    ``tilt``'s settings) as a turn list of :func:`tilt_level_turns`'s form under ``key``: one
    (key, angle [deg], rotation (3, 3)), or none when there is no tilt."""
    t = tilt_angle(frame, down, np.radians(tilt.threshold_deg), np.radians(tilt.max_deg),
                   np.radians(tilt.min_tilt_gain_deg))
    return [(key, float(np.degrees(t)), rotation_from_rotvec(frame[:, 1] * t))] if abs(t) > 1e-6 else []


def face_axis(obj: ObjectModel, point: np.ndarray, y: np.ndarray, cfg: FaceAlignConfig) -> np.ndarray | None:
    """The axis (3,) across the two faces that a closing axis ``y`` (3, unit) through ``point``
    (3,) [m] meets (object frame), or None: :func:`face_pair`'s axis when its weight is above 0."""
    a, w = face_pair(obj, point, y, cfg)
    return a if w > 0.0 else None


def _ramp(x, lo: float, hi: float):
    """0 at or below ``lo``, 1 at or above ``hi``, a smoothstep (C1) between: the soft edge of every
    test of :func:`face_pair` (a sample, or the decision, fades in instead of switching)."""
    # np.minimum / np.maximum instead of np.clip (its Python-level dispatch, ~10 us a call, 11
    # calls a squaring): the same values but for the sign of a zero clipped at 0, which
    # t * t * (3 - 2 t) turns into +0 either way
    t = np.minimum(np.maximum((np.asarray(x, float) - lo) / (hi - lo), 0.0), 1.0)
    return t * t * (3.0 - 2.0 * t)


def face_pair(obj: ObjectModel, point: np.ndarray, y: np.ndarray, cfg: FaceAlignConfig,
              detail: dict | None = None) -> tuple[np.ndarray | None, float]:
    """The axis (3,) across the two faces that a closing axis ``y`` (3, unit) through ``point``
    (3,) [m] meets (object frame), and how fully to square the pinch to it (a weight in [0, 1]).

    On each side of ``point``: the model's points within ``cfg.radius_m`` of the line whose
    outward normal faces that way (within ``cfg.facing_deg`` of ``±y``), and the face among them:
    their mean normal; the side's face share is the share of its facing normals within
    ``cfg.cluster_deg`` of that normal (a box's side: most; a bottle's curved side: fewer).

    Every test is soft (session 17): a sample has full weight inside the bounds and fades to 0
    over ``cfg.soft_radius_m`` beyond the radius and ``cfg.soft_deg`` beyond the facing cone, its
    membership of the face over ``cfg.soft_deg`` beyond ``cfg.cluster_deg``; the weight of the
    pair rises (a smoothstep) from 0 at a face share of ``cfg.share_none`` to 1 at
    ``cfg.share_full`` (the smaller side's share counts), times the rise of the smaller face's
    weight (its samples, weighted) from 0 to ``cfg.min_face_samples`` and the fall of the faces'
    opposition from ``cfg.max_opposition_deg`` to ``cfg.max_opposition_deg + cfg.soft_deg``. Until
    session 16 a side was a face when a count of the samples inside hard bounds reached
    ``min_face_share`` 0.65, and the mean was re-taken twice over its members: the count moved by
    one sample of ~14 for a pose 0.06 deg away (the sugar box, DexYCB 150150 on tune seed 7: 9/13
    = 0.692 at the truth, squared and held; 9/14 = 0.643 at the perception pose, not squared,
    slipped 54 mm). Now the share, the axis and the weight move with the pose, not by steps. The
    axis is ``(n+ - n-)`` normalised, pointing along ``y``; (None, 0) when a side has no facing
    normal. ``detail``, when given, receives each side's ``shares`` and face ``sizes`` (weighted
    samples) and the faces' ``opposition_deg``."""
    y = np.ascontiguousarray(y, dtype=np.float64)
    point = np.ascontiguousarray(point, dtype=np.float64)
    r, soft_r, soft = float(cfg.radius_m), float(cfg.soft_radius_m), float(cfg.soft_deg)
    # full weight inside the bounds, a soft tail beyond each: radius_m + soft_radius_m, facing_deg + soft_deg
    pos, neg = _line_sides(*sample_columns(obj), point, y, r + soft_r)
    cos_face = np.cos(np.radians(cfg.facing_deg + soft))
    normals, shares, sizes = [], [], []
    for sgn, side in ((1.0, pos), (-1.0, neg)):
        nrm = obj.normals[side]
        facing = nrm @ (sgn * y)
        keep = facing > cos_face
        if not np.any(keep):
            return None, 0.0
        nrm = nrm[keep]
        rel = obj.points[side[keep]] - point
        dist = np.linalg.norm(rel - np.outer(rel @ y, y), axis=1)
        ang = np.degrees(np.arccos(clip_unit(facing[keep])))
        w = _ramp(r + soft_r - dist, 0.0, soft_r) * _ramp(cfg.facing_deg + soft - ang, 0.0, soft)
        total = float(w.sum())
        if total <= 0.0:
            return None, 0.0
        # the face: the weighted mean of the facing normals, its share the weight of those within
        # cluster_deg of it (softly). Not re-taken over its own members: a re-take feeds back (the
        # mean moves toward the samples it keeps), and near a rounded edge it swung the face by
        # ~1.5 deg for 0.1 deg of pose; the soft facing cone already gives the rim's normals
        # little weight
        n = w @ nrm
        n /= np.linalg.norm(n)
        member = w * (1.0 - _ramp(np.degrees(np.arccos(clip_unit(nrm @ n))),
                                  cfg.cluster_deg, cfg.cluster_deg + soft))
        normals.append(n)
        shares.append(float(member.sum()) / total)
        sizes.append(float(member.sum()))
    n_pos, n_neg = normals
    opp = float(np.degrees(np.arccos(clip1(-float(n_pos @ n_neg), -1.0, 1.0))))
    if detail is not None:
        detail.update(shares=shares, sizes=sizes, opposition_deg=opp)
    if opp >= cfg.max_opposition_deg + soft:
        return None, 0.0
    a = n_pos - n_neg
    a /= np.linalg.norm(a)
    weight = float(_ramp(min(shares), cfg.share_none, cfg.share_full) * _ramp(min(sizes), 0.0, cfg.min_face_samples)
                   * _ramp(cfg.max_opposition_deg + soft - opp, 0.0, soft))
    return (a if float(a @ y) >= 0.0 else -a), weight


@njit(cache=True, nogil=True)
def _line_sides(x, y, z, point, axis, radius):
    """The samples (columns ``x``, ``y``, ``z`` (N,) [m]) within ``radius`` [m] of the line
    through ``point`` (3,) along the unit ``axis`` (3,), split by the side of ``point`` they lie
    on: (indices with a positive, indices with a negative coordinate along ``axis``), each
    ascending. One pass: this runs in every Method 3 plan, inside the timed job."""
    n = x.shape[0]
    pos = np.empty(n, np.int64)
    neg = np.empty(n, np.int64)
    n_pos = n_neg = 0
    r2 = radius * radius
    for i in range(n):
        dx, dy, dz = x[i] - point[0], y[i] - point[1], z[i] - point[2]
        t = dx * axis[0] + dy * axis[1] + dz * axis[2]
        ex, ey, ez = dx - t * axis[0], dy - t * axis[1], dz - t * axis[2]
        if ex * ex + ey * ey + ez * ez <= r2:
            if t > 0.0:
                pos[n_pos] = i
                n_pos += 1
            elif t < 0.0:
                neg[n_neg] = i
                n_neg += 1
    return pos[:n_pos].copy(), neg[:n_neg].copy()


def _warm_up() -> None:
    """Compile (or load from numba's on-disk cache) at import: no job compiles."""
    c = np.zeros(2)
    _line_sides(c, c, c, np.zeros(3), np.array([0.0, 1.0, 0.0]), 0.01)


_warm_up()


def face_align_rotvec(obj: ObjectModel, point: np.ndarray, frame: np.ndarray, cfg: FaceAlignConfig) -> np.ndarray:
    """The rotation vector (3,) [rad] of the smallest turn that takes the frame's Y (closing axis;
    ``frame`` (3, 3) columns X, Y, Z in the object frame) onto :func:`face_axis` through ``point``
    (3,) [m]; zero when there is no such axis, ``cfg`` is off, or the turn is outside
    [``cfg.min_turn_deg``, ``cfg.max_turn_deg``]; a pair of faces of weight below 1
    (:func:`face_pair`) turns it that share of the way. The approach turns with it."""
    if not cfg.enabled:
        return np.zeros(3)
    y = frame[:, 1]
    a, weight = face_pair(obj, point, y, cfg)
    if a is None or weight <= 0.0:
        return np.zeros(3)
    k = cross3(y, a)
    s = float(np.linalg.norm(k))
    ang = float(np.arctan2(s, float(y @ a)))
    # (the turn's bounds stay hard: the turn moves one for one with the pose, so they flip only
    # for a pinch within a pose error of them, not on one surface sample)
    if s < 1e-9 or not np.radians(cfg.min_turn_deg) <= ang <= np.radians(cfg.max_turn_deg):
        return np.zeros(3)
    # a pair of faces that is only partly one (its share between share_none and share_full) is
    # squared only partly: the grasp moves as little as the share when the pose moves a little
    return weight * ang * k / s


def align_tilt_turns(obj: ObjectModel, point: np.ndarray, frame: np.ndarray, down: np.ndarray,
                     tilt: ApproachTiltConfig) -> list[tuple[str, float, np.ndarray]]:
    """After :func:`tilt_level_turns`: the closing axis of ``frame`` (3, 3) squared to the faces
    it pinches through ``point`` (3,) [m] (:func:`face_align_rotvec`), then the tilt about the
    squared axis again (it keeps the axis). Same form as :func:`tilt_level_turns`: (key, angle
    [deg], rotation (3, 3)) in order, zero turns left out."""
    rv = face_align_rotvec(obj, point, frame, tilt.face_align)
    if np.linalg.norm(rv) < 1e-9:
        return []
    rot = rotation_from_rotvec(rv)
    return [("align_deg", float(np.degrees(np.linalg.norm(rv))), rot)] + _tilt_turn("tilt3_deg", rot @ frame, down, tilt)


def mass_centre(obj: ObjectModel) -> np.ndarray:
    """The part's centre of mass (3,) [m, object frame] at uniform density: the mesh's volume
    centroid when the mesh is watertight, else the mean of the surface samples."""
    mesh = obj.mesh
    if mesh is not None and getattr(mesh, "is_watertight", False):
        return np.asarray(mesh.center_mass, float)
    return obj.points.mean(axis=0)


def mass_shift(obj: ObjectModel, skill: Skill, frame: np.ndarray, cfg: MassShiftConfig) -> np.ndarray:
    """The translation (3,) [m, object frame] that slides ``skill``'s grasp point along the pads'
    width (``frame`` (3, 3): its X, normal to the closing axis Y and the approach Z) toward the
    part's centre of mass (:func:`mass_centre`): gravity's torque about the closing axis, which
    only the pads' friction patch resists once the part hangs after the rotation, grows with that
    offset (a curved part's pads touch along a line: little torsional grip). At most
    ``cfg.max_shift_m``, never away from the centre of mass, and only as far as the demonstrated
    region reaches along X (the pad centre ``cfg.region_margin_m`` inside its extent): the pads
    stay on the region. Zero when off, when the region does not reach toward the centre, or when
    the grasp point is nearer the centre than ``cfg.min_offset_m`` along X (the pads' friction
    patch holds that torque)."""
    if not cfg.enabled:
        return np.zeros(3)
    x = frame[:, 0]
    p = skill.grasp_point
    d = float((mass_centre(obj) - p) @ x)
    # np.take: the same rows as fancy indexing, ~5x faster on a region of thousands of points
    e = (np.take(obj.points, skill.contact_indices, axis=0) - p) @ x
    if not len(e):
        return np.zeros(3)
    lo, hi = float(e.min()) + cfg.region_margin_m, float(e.max()) - cfg.region_margin_m
    s = clip1(d, -cfg.max_shift_m, cfg.max_shift_m)
    s = min(max(s, lo), hi) if lo <= hi else 0.0
    if s * d <= 0.0 or abs(d) < cfg.min_offset_m:
        return np.zeros(3)
    return s * x


def final_lever_m(obj: ObjectModel, gripper2object: np.ndarray) -> float:
    """The signed offset [m] of the centre of mass (:func:`mass_centre`) from a grasp's pad
    midpoint (the gripper frame's origin, ``gripper2object`` (4, 4)) along the pads' width (the
    gripper's X, normal to the closing axis Y and the approach Z): gravity's lever about the
    closing axis once the part hangs, whichever way the post rotation turns it about Y."""
    g = np.asarray(gripper2object, float)
    return float((mass_centre(obj) - g[:3, 3]) @ g[:3, 0])


def part_volume_m3(obj: ObjectModel) -> float:
    """The part's volume [m^3]: the mesh's when watertight, else its convex hull's (an upper
    bound: a hollow part's mass is over-estimated, so its grasp is judged stricter, never less)."""
    mesh = obj.mesh
    if mesh is None:
        from scipy.spatial import ConvexHull

        return float(ConvexHull(obj.points).volume)
    if getattr(mesh, "is_watertight", False):
        return abs(float(mesh.volume))
    return float(mesh.convex_hull.volume)


def lever_bound_m(obj: ObjectModel, cfg: FinalLeverConfig, mu: float, grip_force_n: float) -> float:
    """The largest offset [m] of the centre of mass from the pad midpoint along the pads' width
    whose gravity torque ``m g d`` the two pads' torsional friction holds with
    ``cfg.safety_factor``: ``d = 2 mu F r / (safety m g)``, ``m = density x volume``
    (:func:`part_volume_m3`); ``mu`` the pad friction coefficient, ``F = grip_force_n`` the normal
    force per pad [N], ``r = cfg.torsion_lever_m`` the friction's mean lever about the pad centre."""
    mass = cfg.density_kg_m3 * part_volume_m3(obj)
    capacity = 2.0 * mu * grip_force_n * cfg.torsion_lever_m / cfg.safety_factor
    return capacity / max(mass * STANDARD_GRAVITY_M_S2, 1e-12)


def final_lever_shift(obj: ObjectModel, skill: Skill, gripper2object: np.ndarray, bound_m: float,
                      region_margin_m: float) -> tuple[np.ndarray, float]:
    """The translation (3,) [m, object frame] of ``skill``'s grasp point that would bring the
    *final* grasp ``gripper2object`` (4, 4; after the fit and the escape) toward the centre of
    mass along its pads' width, and the final grasp's lever [m] (:func:`final_lever_m`).

    Gravity's torque about the closing axis, ``m g d``, is resisted only by the two pads'
    torsional friction, ``2 mu F r`` (``r`` the patch's mean lever: ~5 mm for the line contact of a
    curved side across a 20 mm pad); ``bound_m`` is that balance with a margin for the lift and
    rotate accelerations (:func:`lever_bound_m`, config/cell.yaml ``grasp.final_lever``). Zero for
    an internal grasp (the bore's wall bears it all round), when ``|d| <= bound_m``, or when the
    demonstrated region does not reach toward the centre (the pad centre kept
    ``region_margin_m`` inside its extent along X, measured from the final pad midpoint): the
    pads stay on the region. The shift goes the whole way to the centre of mass where the region
    reaches, so the re-planned grasp lands well inside the bound even when the fit moves it again."""
    d = final_lever_m(obj, gripper2object)
    if skill.internal or abs(d) <= bound_m:
        return np.zeros(3), d
    g = np.asarray(gripper2object, float)
    x, p = g[:3, 0], g[:3, 3]
    e = (np.take(obj.points, skill.contact_indices, axis=0) - p) @ x
    if not len(e):
        return np.zeros(3), d
    lo, hi = float(e.min()) + region_margin_m, float(e.max()) - region_margin_m
    s = min(max(d, lo), hi) if lo <= hi else 0.0
    if s * d <= 0.0:
        return np.zeros(3), d
    return s * x, d


def upright_tilt(tilt: ApproachTiltConfig) -> ApproachTiltConfig:
    """The settings of the demo's upright candidate (``tilt.upright``): the same turns as
    ``tilt`` (tilt, levelling, squaring, the slide), with the tilt aiming within
    ``upright.down_within_deg`` of straight down and the levelling within
    ``upright.level_within_deg`` of the table plane; the caps (``max_deg``, ``level_max_deg``,
    ``level_max_elevation_deg``) are the first candidate's. Session 13: a DexYCB pinch kept 30 deg
    off down with its closing axis 20 deg above the table put the lower pad near the table at
    every placement, and the escape could only leave it with a pad in the air; the same pads
    taken from straight above held."""
    u = tilt.upright
    return replace(tilt, threshold_deg=u.down_within_deg, level_threshold_deg=u.level_within_deg)


def frame_change_deg(obj: ObjectModel, a: Skill, b: Skill) -> float:
    """The larger of the angles [deg] between the approaches and between the closing axes of two
    planned skills' demo frames (:func:`demo_frame`): how different a grasp the two ask for."""
    fa, fb = demo_frame(obj, a), demo_frame(obj, b)
    return max(off_down_deg(fa[:, 2], fb[:, 2]), off_down_deg(fa[:, 1], fb[:, 1]))


def _rigid(rot: np.ndarray, about: np.ndarray) -> np.ndarray:
    t = np.eye(4)
    t[:3, :3] = rot
    t[:3, 3] = about - rot @ about
    return t


def transformed_skill(obj: ObjectModel, skill: Skill, t: np.ndarray, remap_region: bool) -> Skill:
    """``skill`` moved by the rigid transform ``t`` (4, 4) of the object frame: approach, closing
    axis, grasp point and hand planes. ``remap_region``: the contact region moves too (a
    symmetry: each region point goes to the model point nearest its image); otherwise it stays
    (a tilt: the pads stay on the demonstrated region)."""
    r = t[:3, :3]
    frame = demo_frame(obj, skill)
    kw = {"approach": r @ skill.approach, "grasp_point": r @ skill.grasp_point + t[:3, 3],
          # the closing axis the start was built from, carried explicitly: a region demo's axis
          # is recomputed from the region's normals and the approach otherwise
          "closing_axis": r @ frame[:, 1]}
    if skill.hand_plane is not None:
        kw["hand_plane"] = HandPlane(t @ skill.hand_plane.hand2object, skill.hand_plane.finger)
    if skill.extra_planes:
        kw["extra_planes"] = {k: HandPlane(t @ p.hand2object, p.finger) for k, p in skill.extra_planes.items()}
    if remap_region:
        pts = obj.points[skill.contact_indices] @ r.T + t[:3, 3]
        kw["contact_indices"] = np.unique(obj.kdtree.query(pts)[1]).astype(int)
    return replace(skill, **kw)


def planning_symmetries(obj: ObjectModel, cfg: SymmetricPlanConfig) -> list[np.ndarray]:
    """The part's symmetries the plan stage may swap the localised pose for (identity first), by
    :func:`cell.perception.symmetry.equivalent_turns`: the discrete symmetries within ``cfg.tolerance_m`` (mean
    distance), kept only when the ``cfg.deviation_quantile`` quantile of the model's points,
    turned, lies within ``cfg.max_deviation_m`` of the model's points: a small feature such as a
    mug's handle must come back where it was, or the collision loop would plan around a handle
    that is not there."""
    from ..perception.symmetry import equivalent_turns

    return equivalent_turns(obj, cfg.tolerance_m, cfg.max_deviation_m, cfg.deviation_quantile)


def planning_turns(obj: ObjectModel, cfg: SymmetricPlanConfig) -> list[np.ndarray]:
    """A fully revolute part's turns about its axis, ``cfg.revolute_step_deg`` apart, nearest first
    (:func:`cell.perception.symmetry.revolute_turns` with the tests of :func:`planning_symmetries`
    at ``cfg.revolute_test_turns_deg``); [] for any other part."""
    from ..perception.symmetry import revolute_turns

    return revolute_turns(obj, cfg.tolerance_m, cfg.max_deviation_m, cfg.deviation_quantile,
                          cfg.revolute_test_turns_deg, cfg.revolute_step_deg)


def plan_variant(obj: ObjectModel, skill: Skill, down: np.ndarray, tilt: ApproachTiltConfig,
                 sym: SymmetricPlanConfig, symmetries: list[np.ndarray] | None, reach=None,
                 turns: list[np.ndarray] | None = None) -> tuple[Skill, dict]:
    """The demonstration as planned on a part whose straight down (base -z) is ``down`` (3,) in the
    object frame (module docstring): the symmetric equivalent whose approach, after its tilt, is
    closest to straight down (ties within ``sym.min_twin_gain_deg``: the localised pose itself), then
    that tilt about its closing axis.

    Parameters
    ----------
    symmetries : list of ndarray (4, 4) or None
        The part's symmetries (object frame -> object frame, identity first), e.g.
        :func:`cell.perception.symmetry.discrete_symmetries`; None or ``sym.enabled`` false: the
        localised pose only.
    reach : callable, optional
        ``reach(skill) -> bool``: whether the arm reaches the planned skill's grasp (its demo
        frame at its grasp point). With ``sym.reach_fallback``, when it does not, the nearest other
        equivalent (by its turn from the chosen one: the other ``symmetries``, and the chosen one
        turned by each of ``turns``) whose planned approach is as near straight down (within
        ``sym.min_twin_gain_deg``) and that the arm reaches is planned instead (session 17); none:
        the chosen one stays (the trajectory stage refuses it by name).
    turns : list of ndarray (4, 4), optional
        A fully revolute part's turns about its axis (:func:`cell.perception.symmetry.revolute_turns`):
        its turn is not observable, so any of them is the demo as well.

    Returns
    -------
    (Skill, dict)
        The skill to plan and what was done: ``symmetry`` (index into ``symmetries``, 0 = as
        localised), ``approach_off_down_deg`` (mapped, before the tilt), ``tilt_deg`` (signed),
        and when they were applied ``level_deg``, ``tilt2_deg`` (:func:`tilt_level_turns`),
        ``align_deg``, ``tilt3_deg`` (:func:`align_tilt_turns`), ``mass_shift_mm`` (the grasp
        point slid toward the centre of mass, :func:`mass_shift`); ``planned_off_down_deg`` (after
        all of them); with the reach fallback taken, ``reach_fallback`` (the turn [deg] from the
        equivalent first chosen) and, for a revolute turn, ``revolute_turn_deg``.
    """
    down = np.asarray(down, float) / np.linalg.norm(down)
    thr, tmax, gain = np.radians(tilt.threshold_deg), np.radians(tilt.max_deg), np.radians(tilt.min_tilt_gain_deg)
    tilting = tilt.enabled and not skill.internal
    frame = demo_frame(obj, skill)

    def planned_off(f: np.ndarray) -> float:
        # where the approach of the demo frame ``f`` ends up after its tilt [deg]
        t = tilt_angle(f, down, thr, tmax, gain) if tilting else 0.0
        return off_down_deg(rotation_from_rotvec(f[:, 1] * t) @ f[:, 2], down)

    k_best = 0
    equivalent = sym.enabled and bool(symmetries) and not skill.internal
    if equivalent:
        # judged after the tilt: a turn of a can about its axis brings both the approach and the
        # closing axis round, so the equivalent whose tilted approach is nearest down wins
        offs = [planned_off(s[:3, :3] @ frame) for s in symmetries]
        k_best = int(np.argmin(offs))
        # a twin wins only when it is clearly nearer straight down: the symmetry search finds
        # some turns twice, about an exact axis and about a principal axis a degree or two off
        if offs[k_best] > offs[0] - sym.min_twin_gain_deg:
            k_best = 0
    best, info = _planned_on(obj, skill, symmetries[k_best] if k_best else None, frame, down, tilt, tilting)
    info["symmetry"] = k_best
    if not (equivalent and sym.reach_fallback and reach is not None) or reach(best):
        return best, info
    # the arm cannot reach the grasp on the equivalent chosen: the nearest other one it reaches
    # (a revolute part's turn about its axis cannot be seen, so the localised one is no better)
    chosen = symmetries[k_best]
    cands = [(_turn_deg(s @ np.linalg.inv(chosen)), j, s, None) for j, s in enumerate(symmetries) if j != k_best]
    cands += [(_turn_deg(t), k_best, t @ chosen, _turn_deg(t) * np.sign(_axis_sign(t))) for t in (turns or [])]
    limit = info["planned_off_down_deg"] + sym.min_twin_gain_deg
    for ang, j, s, rev in sorted(cands, key=lambda c: c[0]):
        cand, cinfo = _planned_on(obj, skill, s, frame, down, tilt, tilting)
        if cinfo["planned_off_down_deg"] > limit or not reach(cand):
            continue
        cinfo["symmetry"] = j
        cinfo["reach_fallback"] = ang
        if rev is not None:
            cinfo["revolute_turn_deg"] = float(rev)
        return cand, cinfo
    return best, info


def _turn_deg(t: np.ndarray) -> float:
    """The angle [deg] of the rotation part of ``t`` (4, 4)."""
    return float(np.degrees(np.arccos(clip1((np.trace(t[:3, :3]) - 1.0) / 2.0, -1.0, 1.0))))


def _axis_sign(t: np.ndarray) -> float:
    """+1 or -1: the sense of the rotation of ``t`` (4, 4) about its axis, taken so that the axis's
    largest component is positive (a signed label for a revolute turn)."""
    r = t[:3, :3]
    v = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    return float(np.sign(v[int(np.argmax(np.abs(v)))]) or 1.0)


def _planned_on(obj: ObjectModel, skill: Skill, s: np.ndarray | None, frame: np.ndarray, down: np.ndarray,
                tilt: ApproachTiltConfig, tilting: bool) -> tuple[Skill, dict]:
    """The demo (its demo frame ``frame`` (3, 3)) on the equivalent ``s`` (4, 4; None = as
    localised), then Method 3's turns (tilt, levelling, squaring) and the slide toward the centre
    of mass: :func:`plan_variant`'s skill and record (without ``symmetry``)."""
    best = skill if s is None else transformed_skill(obj, skill, s, remap_region=True)
    if s is not None:
        frame = s[:3, :3] @ frame
    info = {"approach_off_down_deg": off_down_deg(best.approach, down), "tilt_deg": 0.0}
    if tilting:
        for key, angle_deg, rot in tilt_level_turns(frame, down, tilt):
            best = transformed_skill(obj, best, _rigid(rot, best.grasp_point), remap_region=False)
            info[key] = angle_deg
        for key, angle_deg, rot in align_tilt_turns(obj, best.grasp_point, demo_frame(obj, best), down, tilt):
            best = transformed_skill(obj, best, _rigid(rot, best.grasp_point), remap_region=False)
            info[key] = angle_deg
        shift = mass_shift(obj, best, demo_frame(obj, best), tilt.mass_shift)
        if np.any(shift):
            t = np.eye(4)
            t[:3, 3] = shift
            best = transformed_skill(obj, best, t, remap_region=False)
            info["mass_shift_mm"] = 1000.0 * float(np.linalg.norm(shift))
    info["planned_off_down_deg"] = off_down_deg(best.approach, down)
    return best, info


def internal_entry(obj: ObjectModel, skill: Skill, pad_length: float, cfg) -> tuple[Skill, float]:
    """An internal grasp's skill with its grasp point raised along the approach until the pad's
    centre lies ``pad_length / 2 + cfg.pad_margin_m`` below the mouth of the demonstrated region
    (its shallowest point along the approach), when it is deeper than that; and the raise [m].

    The region's centroid is the grasp point of a demonstrated bore wall, half its depth in: the
    30.2 mm pocket of ``abc_obj_03`` (57 mm deep) was gripped 29 mm in, the fingertips 39 mm in,
    so the 2 deg tilt error added 1.4 mm at the tips to the ~2 mm error at the mouth, against
    2.2 mm of clearance per side at the closed pair's corners: the tips struck the wall and tipped
    the part (tune seed 7: 9 of 20 knocked, every one with >= 1.8 mm error at the mouth). A bore's
    wall bears the pads alike at any depth once the whole pad is in; shallower, the fingers need
    less clearance for the same pose error (docs/physics.md, session 15)."""
    if not (cfg.enabled and skill.internal):
        return skill, 0.0
    a = np.asarray(skill.approach, float)
    s = obj.points[skill.contact_indices] @ a
    depth = float(np.asarray(skill.grasp_point) @ a - s.min())
    target = pad_length / 2 + cfg.pad_margin_m
    if depth <= target:
        return skill, 0.0
    raise_m = depth - target
    return replace(skill, grasp_point=np.asarray(skill.grasp_point, float) - a * raise_m), raise_m
