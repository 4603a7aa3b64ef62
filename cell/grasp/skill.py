"""Grasp skills from one demonstration (paper §3.1): hand plane, approach direction, contact region.

Input landmarks are the 21 MediaPipe hand landmarks (0 wrist; 1-4 thumb CMC, MCP, IP, TIP;
5-8 index MCP, PIP, DIP, TIP; 9-12 middle; 13-16 ring; 17-20 pinky), shape (21, 3), metres, in
the object frame.

Hand-plane convention (checked on the DexYCB demonstrations, see docs/grasp.md):

* origin ``o`` = midpoint of the thumb root (THUMB_CMC, 1) and index root (INDEX_MCP, 5);
* ``Y`` = unit vector thumb root -> index root;
* ``X`` = unit normal of the least-squares plane through the thumb (1-4) and index (5-8) joints,
  re-orthogonalised against ``Y``, signed so that ``Z`` points *distally*:
  ``Z · (INDEX_MCP - WRIST) > 0``. A dot product with ``Z`` survives mirroring, so the same rule
  serves left and right hands. The tempting alternative, signing ``X`` by the palmar normal
  ``n_palm`` (``(PINKY_MCP - WRIST) × (INDEX_MCP - WRIST)`` for a left hand, its negative for a
  right hand), is only right on 74 % of the 223 DexYCB grasps: in a pinch the thumb-index plane
  stands nearly perpendicular to the palm. With the distal rule ``Z`` points at the object (at
  the surface point nearest the fingertips and at the object centre) on 223/223 demos, and on
  223/223 mirrored (right-hand) copies;
* ``Z = X × Y`` is the approach direction.

The hand pose ``hand2object`` has columns ``X, Y, Z`` and origin ``o``, so it maps straight onto
the gripper frame (``y`` closing axis, ``z`` approach).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field

import numpy as np
import orjson
from numba import njit

from ..errors import (ClosingAxisParallel, DirectionNotFinite, EmptyContactRegion,
                      HandPlaneMissesObject, InvalidDemonstration, LandmarksOutOfRange)
from ..model.object import ObjectModel

WRIST = 0
THUMB = (1, 2, 3, 4)
INDEX = (5, 6, 7, 8)
MIDDLE = (9, 10, 11, 12)
PINKY_MCP = 17
THUMB_TIP, INDEX_TIP, MIDDLE_TIP = 4, 8, 12
FINGERS = {"index": INDEX, "middle": MIDDLE}
# the joints each plane is fitted through (thumb then finger), as index arrays
_PLANE_JOINTS = {f: np.array(THUMB + chain, dtype=np.int64) for f, chain in FINGERS.items()}

# A plane cannot be fitted when thumb and finger roots coincide or the joints are collinear.
_MIN_ROOT_GAP = 1e-3  # m
_MIN_PLANE_SPREAD = 1e-4  # m, second singular value of the centred joints
# A closing axis within this angle of the approach leaves a perpendicular part of at most
# sin(1 deg) = 0.017 of its length: dominated by how the vector was rounded (3 decimals ->
# 1e-3), so the gripper frame built from it (cell.grasp.isf.initial_gripper_pose) would be noise.
_MIN_CLOSING_ANGLE = np.deg2rad(1.0)  # rad


@dataclass(frozen=True)
class HandPlane:
    """A hand plane formed by the thumb and one other finger (paper Fig. 2-3).

    Attributes
    ----------
    hand2object : ndarray, shape (4, 4)
        Columns X (plane normal), Y (thumb root -> finger root), Z = X × Y (approach); origin the
        midpoint of the two roots [m].
    finger : str
        "index" (all grippers; defines the approach) or "middle" (second plane, three-finger).
    """

    hand2object: np.ndarray
    finger: str = "index"

    @property
    def origin(self) -> np.ndarray:
        return self.hand2object[:3, 3]

    @property
    def normal(self) -> np.ndarray:
        return self.hand2object[:3, 0]

    @property
    def approach(self) -> np.ndarray:
        return self.hand2object[:3, 2]

    @property
    def coefficients(self) -> np.ndarray:
        """Plane ``A x + B y + C z + D = 0`` as (A, B, C, D) with unit (A, B, C) (Eq. 1)."""
        n = self.normal
        return np.array([n[0], n[1], n[2], -float(n @ self.origin)])


@dataclass(frozen=True)
class Skill:
    """What the robot learns from one demonstration.

    Attributes
    ----------
    approach : ndarray, shape (3,)
        Unit approach direction in the object frame (gripper z should align with it).
    contact_indices : ndarray, shape (K,)
        Indices into ``ObjectModel.points`` of the contact region.
    grasp_point : ndarray, shape (3,)
        Where the human grasped [m]: midpoint of thumb and index tips (hand demos) or the
        contact-region centroid (region demos).
    kind : str
        "hand" (landmarks) or "region" (contact region + approach given directly, paper Fig. 8).
    hand_plane : HandPlane or None
        Thumb-index plane (hand demos).
    extra_planes : dict
        Further planes, e.g. ``{"thumb_middle": HandPlane}`` for three-finger grippers.
    closing_axis : ndarray or None, shape (3,)
        Demonstrated closing direction (hand plane Y), if known.
    internal : bool
        True when the demonstration marks a hole to grasp from inside.
    aperture : float or None
        Thumb-tip to index-tip distance of the hand [m] (hand demos): how wide the human opened.
    """

    approach: np.ndarray
    contact_indices: np.ndarray
    grasp_point: np.ndarray
    kind: str
    hand_plane: HandPlane | None = None
    extra_planes: dict = field(default_factory=dict)
    closing_axis: np.ndarray | None = None
    internal: bool = False
    aperture: float | None = None

    def contact_points(self, obj: ObjectModel) -> np.ndarray:
        """Contact-region points (K, 3) of ``obj`` [m]."""
        return obj.points[self.contact_indices]

    def contact_mask(self, obj: ObjectModel) -> np.ndarray:
        """Boolean mask (N,) over ``obj.points``."""
        m = np.zeros(len(obj.points), bool)
        m[self.contact_indices] = True
        return m

    @classmethod
    def from_region(cls, obj: ObjectModel, contact_indices, approach, internal: bool = False,
                    closing_axis=None) -> "Skill":
        """The paper's simulation form (Fig. 8): a contact region and an approach given directly,
        as a teach pendant's mouse would.

        Parameters
        ----------
        contact_indices : array-like of int, shape (K,)
            Indices into ``obj.points``.
        approach : array-like, shape (3,)
            Approach direction in the object frame (normalised here).
        """
        idx = np.unique(np.asarray(contact_indices, dtype=int).ravel())
        if idx.size == 0:
            raise EmptyContactRegion("the contact region has no points")
        if idx.min() < 0 or idx.max() >= len(obj.points):
            raise InvalidDemonstration("contact indices out of range of the object's points")
        a = _unit(approach, "approach direction")
        ax = None if closing_axis is None else _unit(closing_axis, "closing axis")
        if ax is not None:
            check_closing_axis(a, ax)
        return cls(approach=a, contact_indices=idx, grasp_point=obj.points[idx].mean(axis=0),
                   kind="region", closing_axis=ax, internal=internal)


def _unit(v, what: str) -> np.ndarray:
    """``v`` (3,) as a unit vector; refuses non-numeric, NaN/inf, zero and overflowing vectors.

    ``np.linalg.norm([1e308] * 3)`` is ``inf`` (the sum of squares overflows past ~1e154 per
    component) and ``v / inf`` is ``[0, 0, 0]``: such a vector is refused by name
    (``direction_not_finite``) rather than stored as a zero direction."""
    try:
        v = np.asarray(v, dtype=float)
    except (TypeError, ValueError) as e:
        raise InvalidDemonstration(f"{what} is not numeric: {e}") from e
    if v.shape != (3,) or not np.all(np.isfinite(v)):
        raise InvalidDemonstration(f"{what} must be a finite 3-vector")
    with np.errstate(over="ignore"):
        n = float(np.linalg.norm(v))
    if not np.isfinite(n):
        raise DirectionNotFinite(f"{what} {v.tolist()} has no finite length (its squared norm overflows)",
                                 what=what)
    if n < 1e-9:
        raise InvalidDemonstration(f"{what} has zero length")
    u = v / n
    if not np.isclose(float(np.linalg.norm(u)), 1.0):  # subnormal components lose precision
        raise DirectionNotFinite(f"{what} {v.tolist()} cannot be normalised", what=what)
    return u


def check_closing_axis(approach: np.ndarray, closing_axis: np.ndarray) -> None:
    """Refuse a closing axis within ``_MIN_CLOSING_ANGLE`` of the approach (either sign).

    Parameters
    ----------
    approach, closing_axis : ndarray, shape (3,)
        Unit vectors, object frame.
    """
    sin = float(np.linalg.norm(np.cross(approach, closing_axis)))
    if sin < np.sin(_MIN_CLOSING_ANGLE):
        angle = np.degrees(np.arcsin(min(sin, 1.0)))
        raise ClosingAxisParallel(
            f"closing axis {closing_axis.round(6).tolist()} is {angle:.3g} deg from the approach "
            f"{approach.round(6).tolist()} (needs >= {np.degrees(_MIN_CLOSING_ANGLE):.0f} deg)",
            angle_deg=angle)


def validate_landmarks(landmarks) -> np.ndarray:
    """Check 21 finite 3-D landmarks; returns them as an (21, 3) float array [m]."""
    # a float array of the right shape (what a demonstration file or the camera gives) is
    # checked in one compiled pass: this runs on every demonstration, inside the timed plan;
    # anything else, or anything it refuses, takes the checks below (and their messages)
    if type(landmarks) is np.ndarray and landmarks.dtype == np.float64 and landmarks.shape == (21, 3) \
            and _landmarks_ok(landmarks):
        return landmarks
    try:
        lm = np.asarray(landmarks, dtype=float)
    except (TypeError, ValueError) as e:
        raise InvalidDemonstration(f"landmarks are not numeric: {e}") from e
    if lm.shape != (21, 3):
        raise InvalidDemonstration(f"expected 21 landmarks of 3 coordinates, got shape {lm.shape}")
    bad = np.where(~np.all(np.isfinite(lm), axis=1))[0]
    if bad.size:
        raise InvalidDemonstration(f"landmarks {bad.tolist()} are NaN or infinite")
    with np.errstate(over="ignore", invalid="ignore"):
        spread = float(np.linalg.norm(lm.max(axis=0) - lm.min(axis=0)))
    if not np.isfinite(spread):
        raise LandmarksOutOfRange("hand landmarks span more than a float can hold (norm overflow)")
    return lm


@njit(cache=True, nogil=True)
def _landmarks_ok(lm):
    """:func:`validate_landmarks`'s tests on a float array (21, 3): every coordinate finite and
    the span's squared norm finite (``np.dot``, as ``np.linalg.norm`` sums it)."""
    span = np.empty(3)
    for c in range(3):
        lo, hi = lm[0, c], lm[0, c]
        for j in range(lm.shape[0]):
            x = lm[j, c]
            if not np.isfinite(x):
                return False
            lo, hi = min(lo, x), max(hi, x)
        span[c] = hi - lo
    return bool(np.isfinite(np.sqrt(np.dot(span, span))))


def fit_hand_plane(landmarks, handedness: str, finger: str = "index") -> HandPlane:
    """Hand plane of the thumb and ``finger`` (paper §3.1, Fig. 3).

    Parameters
    ----------
    landmarks : array-like, shape (21, 3)
        MediaPipe-order joints [m].
    handedness : {"left", "right"}
        Anatomical hand. Validated and recorded; the sign rule itself holds for both hands.
    finger : {"index", "middle"}

    Returns
    -------
    HandPlane
    """
    return _fit_plane(validate_landmarks(landmarks), handedness, finger)


def _fit_plane(lm: np.ndarray, handedness: str, finger: str) -> HandPlane:
    """:func:`fit_hand_plane` on landmarks (21, 3) [m] already checked by
    :func:`validate_landmarks` (a skill extraction validates them once, not once per plane).
    The arithmetic runs compiled (:func:`_plane_kernel`, the same operations in the same order
    as numpy's: this runs on every demonstration, inside the timed plan)."""
    side = str(handedness).lower()
    if side not in ("left", "right"):
        raise InvalidDemonstration(f"handedness must be 'left' or 'right', got {handedness!r}")
    if finger not in FINGERS:
        raise InvalidDemonstration(f"unknown finger {finger!r}")
    t = np.eye(4)
    code = _plane_kernel(np.ascontiguousarray(lm, dtype=np.float64), _PLANE_JOINTS[finger], t)
    if code:
        raise InvalidDemonstration(_PLANE_ERRORS[code])
    return HandPlane(hand2object=t, finger=finger)


_PLANE_ERRORS = {1: "thumb and finger roots coincide: no hand plane",
                 2: "thumb and finger joints are collinear: no hand plane",
                 3: "plane normal parallel to the root line",
                 4: "wrist and index root coincide: cannot orient the hand plane"}


# One-sided Jacobi: a sweep turns each pair of columns orthogonal; the joints' 3 columns converge
# in 3-5 sweeps. The bound on the sweeps only stops a pathological input.
_JACOBI_SWEEPS = 30
_JACOBI_EPS = 1e-15  # columns count as orthogonal when |a·b| <= this · |a| |b|


@njit(cache=True, nogil=True)
def _plane_normal(a, normal):
    """The least-squares plane of the centred points ``a`` (n, 3): its unit normal into
    ``normal`` (3,) — the right singular vector of ``a`` of the smallest singular value — and the
    middle singular value [m] as the return value (the plane's second spread).

    One-sided (Hestenes) Jacobi SVD, written out: ``a`` is turned column pair by column pair
    until its columns are orthogonal; the turns, accumulated, are ``V``, and the columns' norms
    the singular values. This replaced ``np.linalg.svd`` (LAPACK ``gesdd``): the same plane to
    rounding (within 7e-15 on every DexYCB hand; docs/grasp.md, ninth round), while LAPACK's call cost ~20 µs warm and ~80-100 µs more
    when its code is out of cache, which it is on every demonstration (the loop of another
    method ran just before, in the benchmark and in the cell)."""
    n = a.shape[0]
    u = a.copy()
    w = np.eye(3)
    for _ in range(_JACOBI_SWEEPS):
        turned = False
        for pq in range(3):
            i = 0 if pq < 2 else 1
            j = 1 if pq == 0 else 2
            alpha = 0.0
            beta = 0.0
            gamma = 0.0
            for r in range(n):
                alpha += u[r, i] * u[r, i]
                beta += u[r, j] * u[r, j]
                gamma += u[r, i] * u[r, j]
            if abs(gamma) <= _JACOBI_EPS * np.sqrt(alpha * beta):
                continue
            turned = True
            zeta = (beta - alpha) / (2.0 * gamma)
            tan = (1.0 if zeta >= 0.0 else -1.0) / (abs(zeta) + np.sqrt(1.0 + zeta * zeta))
            cos = 1.0 / np.sqrt(1.0 + tan * tan)
            sin = cos * tan
            for r in range(n):
                ui, uj = u[r, i], u[r, j]
                u[r, i], u[r, j] = cos * ui - sin * uj, sin * ui + cos * uj
            for r in range(3):
                wi, wj = w[r, i], w[r, j]
                w[r, i], w[r, j] = cos * wi - sin * wj, sin * wi + cos * wj
        if not turned:
            break
    sv = np.zeros(3)
    for c in range(3):
        for r in range(n):
            sv[c] += u[r, c] * u[r, c]
        sv[c] = np.sqrt(sv[c])
    lo, hi = 0, 0
    for c in range(1, 3):
        if sv[c] < sv[lo]:
            lo = c
        if sv[c] > sv[hi]:
            hi = c
    mid = 3 - lo - hi if lo != hi else (lo + 1) % 3
    for r in range(3):
        normal[r] = w[r, lo]
    return sv[mid]


@njit(cache=True, nogil=True)
def _plane_kernel(lm, joints_idx, t):
    """The hand plane of the joints ``lm[joints_idx]`` (thumb 1-4, then the finger's four; the
    roots are the first of each) into ``t`` (4, 4), by the rule in the module docstring.
    Returns 0, or the :data:`_PLANE_ERRORS` code of a degenerate hand.

    Scalar arithmetic throughout (no BLAS call, two small arrays): this runs on every
    demonstration inside the timed plan, where each library call's code is out of cache."""
    r0, r1 = joints_idx[0], joints_idx[4]
    g0, g1, g2 = lm[r1, 0] - lm[r0, 0], lm[r1, 1] - lm[r0, 1], lm[r1, 2] - lm[r0, 2]
    gap_n = np.sqrt(g0 * g0 + g1 * g1 + g2 * g2)
    if gap_n < _MIN_ROOT_GAP:
        return 1
    y0, y1, y2 = g0 / gap_n, g1 / gap_n, g2 / gap_n
    n = joints_idx.shape[0]
    centred = np.empty((n, 3))
    for c in range(3):
        mean = 0.0
        for j in range(n):
            mean += lm[joints_idx[j], c]
        mean /= n
        for j in range(n):
            centred[j, c] = lm[joints_idx[j], c] - mean
    v = np.empty(3)
    if _plane_normal(centred, v) < _MIN_PLANE_SPREAD:
        return 2
    vy = v[0] * y0 + v[1] * y1 + v[2] * y2
    x0, x1, x2 = v[0] - vy * y0, v[1] - vy * y1, v[2] - vy * y2
    x_n = np.sqrt(x0 * x0 + x1 * x1 + x2 * x2)
    if x_n < 1e-9:
        return 3
    x0, x1, x2 = x0 / x_n, x1 / x_n, x2 / x_n
    w = INDEX[0]
    e0, e1, e2 = lm[w, 0] - lm[WRIST, 0], lm[w, 1] - lm[WRIST, 1], lm[w, 2] - lm[WRIST, 2]
    if np.sqrt(e0 * e0 + e1 * e1 + e2 * e2) < _MIN_ROOT_GAP:
        return 4
    z0, z1, z2 = x1 * y2 - x2 * y1, x2 * y0 - x0 * y2, x0 * y1 - x1 * y0
    if z0 * e0 + z1 * e1 + z2 * e2 < 0:
        x0, x1, x2, z0, z1, z2 = -x0, -x1, -x2, -z0, -z1, -z2  # (-x) × y = -(x × y)
    t[0, 0], t[0, 1], t[0, 2] = x0, y0, z0
    t[1, 0], t[1, 1], t[1, 2] = x1, y1, z1
    t[2, 0], t[2, 1], t[2, 2] = x2, y2, z2
    for r in range(3):
        t[r, 3] = (lm[r0, r] + lm[r1, r]) / 2
    return 0


def _cross3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``a × b`` of two 3-vectors (np.cross validates and moves axes: ~40 µs a call, here on
    every demonstration)."""
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


@njit(cache=True, inline="always")
def _plane_limit(a, b, c, d1):
    """Eq. 1's bound ``d1 |(A, B, C)|``: ``|n·p + D| <= d1 |n|`` is ``|n·p + D| / |n| <= d1``
    without the division."""
    return d1 * np.sqrt(a * a + b * b + c * c)


@njit(cache=True, inline="always")
def _near_plane(x, y, z, a, b, c, e, lim):
    """Eq. 1 for the point (x, y, z)."""
    return abs(a * x + b * y + c * z + e) <= lim


@njit(cache=True, inline="always")
def _near_origin(x, y, z, ox, oy, oz, lim2):
    """Eq. 2 for the point (x, y, z) (``lim2`` = d2²)."""
    dx, dy, dz = x - ox, y - oy, z - oz
    return dx * dx + dy * dy + dz * dz <= lim2


@njit(cache=True, nogil=True)
def plane_distance_mask(points: np.ndarray, coefficients: np.ndarray, d1: float) -> np.ndarray:
    """Eq. 1: points within ``d1`` of the plane ``A x + B y + C z + D = 0``.

    Parameters
    ----------
    points : ndarray, shape (N, 3) [m]
    coefficients : ndarray, shape (4,)
        (A, B, C, D); need not be normalised.
    d1 : float
        Tolerance [m] (gripper finger width × α).

    Returns
    -------
    ndarray of bool, shape (N,)
    """
    a, b, c, e = coefficients[0], coefficients[1], coefficients[2], coefficients[3]
    lim = _plane_limit(a, b, c, d1)
    out = np.empty(points.shape[0], np.bool_)
    for i in range(points.shape[0]):
        out[i] = _near_plane(points[i, 0], points[i, 1], points[i, 2], a, b, c, e, lim)
    return out


@njit(cache=True, nogil=True)
def origin_distance_mask(points: np.ndarray, origin: np.ndarray, d2: float) -> np.ndarray:
    """Eq. 2: points within ``d2`` of the hand-plane origin ``(x0, y0, z0)``.

    Parameters
    ----------
    points : ndarray, shape (N, 3) [m]
    origin : ndarray, shape (3,) [m]
    d2 : float
        Tolerance [m] (gripper finger length × α).

    Returns
    -------
    ndarray of bool, shape (N,)
    """
    ox, oy, oz = origin[0], origin[1], origin[2]
    out = np.empty(points.shape[0], np.bool_)
    lim2 = d2 * d2
    for i in range(points.shape[0]):
        out[i] = _near_origin(points[i, 0], points[i, 1], points[i, 2], ox, oy, oz, lim2)
    return out


@njit(cache=True, nogil=True)
def _region_indices(x, y, z, normal, origin, d1, d2):
    """Eq. 1 and Eq. 2 over the samples given as coordinate columns ``x``, ``y``, ``z`` (N,) [m]
    (:func:`sample_columns`), with the plane of unit ``normal`` (3,) through ``origin`` (3,): the
    indices (K,), ascending, of the samples passing both, and how many pass Eq. 1
    (:func:`_region_pass` without its mask)."""
    idx, n1, _ = _region_pass(x, y, z, normal, origin, d1, d2)
    return idx, n1


@njit(cache=True, nogil=True)
def _region_pass(x, y, z, normal, origin, d1, d2):
    """Eq. 1 and Eq. 2 over the samples given as coordinate columns ``x``, ``y``, ``z`` (N,) [m]
    (:func:`sample_columns`), with the plane of unit ``normal`` (3,) through ``origin`` (3,)
    (:attr:`HandPlane.coefficients`, ``D = −n·o`` by ``np.dot`` as there): the indices (K,),
    ascending, of the samples passing both (the tests of :func:`plane_distance_mask` and
    :func:`origin_distance_mask`), how many pass Eq. 1, and the region as a mask (N,) of bool in
    object order (the flags the compaction reads: the fit's phase-1 target mask, so that no
    second pass builds it). Two passes: the tests into flags (independent per sample, so the
    loop vectorises), then a branch-free compaction (every index is written, the count advances
    only where the flag is set); one pass doing both ran ~1.8x slower (the compaction's store
    depends on the count, which keeps the tests scalar)."""
    a, b, c = normal[0], normal[1], normal[2]
    e = -np.dot(normal, origin)
    ox, oy, oz = origin[0], origin[1], origin[2]
    lim = _plane_limit(a, b, c, d1)
    lim2 = d2 * d2
    n = x.shape[0]
    near1 = np.empty(n, np.uint8)
    both = np.empty(n, np.bool_)
    for i in range(n):
        xi, yi, zi = x[i], y[i], z[i]
        p1 = _near_plane(xi, yi, zi, a, b, c, e, lim)
        near1[i] = p1
        both[i] = p1 & _near_origin(xi, yi, zi, ox, oy, oz, lim2)
    n1 = 0
    for i in range(n):
        n1 += near1[i]
    out = np.empty(n, np.int64)
    k = 0
    for i in range(n):
        out[k] = i
        k += both[i]
    return out[:k], n1, both


def sample_columns(obj: ObjectModel) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The object's sample coordinates as three contiguous columns (N,) [m], kept on the object:
    per-object work (built by :func:`cell.grasp.isf.prepare_object`), so that Eq. 1-2's pass
    over the samples reads them in the order it uses them."""
    cols = obj.__dict__.get("_sample_columns")
    if cols is None or cols[0].shape[0] != len(obj.points):
        pts = np.asarray(obj.points, dtype=np.float64)
        cols = obj.__dict__["_sample_columns"] = tuple(np.ascontiguousarray(pts[:, c]) for c in range(3))
    return cols


def contact_region(obj: ObjectModel, plane: HandPlane, d1: float, d2: float) -> np.ndarray:
    """Contact region of ``obj`` under ``plane``: Eq. 1 then Eq. 2 (paper Fig. 4).

    Returns
    -------
    ndarray of int, shape (K,)
        Indices into ``obj.points``.

    Raises
    ------
    HandPlaneMissesObject
        No object point lies within ``d1`` of the plane.
    EmptyContactRegion
        Points lie near the plane, but none within ``d2`` of its origin.
    """
    # one compiled pass over the samples (Eq. 1 and 2 as the two masks test them) that writes
    # the indices itself: this runs on every demonstration, inside the timed plan
    x, y, z = sample_columns(obj)
    t = plane.hand2object
    idx, n1 = _region_indices(x, y, z, np.ascontiguousarray(t[:3, 0]), np.ascontiguousarray(t[:3, 3]),
                              float(d1), float(d2))
    if n1 == 0:
        raise HandPlaneMissesObject(f"the hand plane passes more than {d1 * 1e3:.0f} mm from every point of '{obj.name}'")
    if len(idx) == 0:
        raise EmptyContactRegion(f"no point of '{obj.name}' near the hand plane lies within {d2 * 1e3:.0f} mm of the hand")
    return idx


def skill_from_hand(obj: ObjectModel, landmarks, handedness: str, d1: float, d2: float,
                    three_finger: bool = False) -> Skill:
    """Extract the skill of one hand demonstration (paper §3.1).

    Parameters
    ----------
    obj : ObjectModel
    landmarks : array-like, shape (21, 3)
        MediaPipe-order joints in the object frame [m].
    handedness : {"left", "right"}
    d1, d2 : float
        Eq. 1 / Eq. 2 tolerances [m] (``ParallelGripper.d1``, ``.d2``).
    three_finger : bool
        Also fit the thumb-middle plane (paper Fig. 2), stored in ``extra_planes``.
    """
    lm = validate_landmarks(landmarks)
    if str(handedness).lower() not in ("left", "right"):
        raise InvalidDemonstration(f"handedness must be 'left' or 'right', got {handedness!r}")
    # the hand plane, Eq. 1-2, the grasp point and the aperture in one compiled call (the same
    # operations as _fit_plane, contact_region and numpy's norm): this runs on every
    # demonstration, inside the timed plan
    t = _EYE4.copy()
    grasp_point = np.empty(3)
    code, idx, n1, aperture, _ = _hand_skill_kernel(lm, _PLANE_JOINTS["index"], *sample_columns(obj), float(d1),
                                                    float(d2), t, grasp_point)
    if code:
        raise InvalidDemonstration(_PLANE_ERRORS[code])
    if n1 == 0:
        raise HandPlaneMissesObject(f"the hand plane passes more than {d1 * 1e3:.0f} mm from every point of '{obj.name}'")
    if len(idx) == 0:
        raise EmptyContactRegion(f"no point of '{obj.name}' near the hand plane lies within {d2 * 1e3:.0f} mm of the hand")
    plane = HandPlane(hand2object=t, finger="index")
    extra = {"thumb_middle": _fit_plane(lm, handedness, "middle")} if three_finger else {}
    return Skill(approach=t[:3, 2].copy(), contact_indices=idx, grasp_point=grasp_point, kind="hand",
                 hand_plane=plane, extra_planes=extra, closing_axis=t[:3, 1].copy(), aperture=aperture)


def _hand_skill_record(hand2object: np.ndarray, idx: np.ndarray, grasp_point: np.ndarray, approach: np.ndarray,
                       closing_axis: np.ndarray, aperture: float) -> Skill:
    """The :class:`Skill` (and its :class:`HandPlane`) that :func:`skill_from_hand` returns for
    these arrays, every field the same, filled in one step each instead of through the frozen
    dataclasses' per-field ``__init__`` (this runs on every demonstration, inside the timed
    plan, right after another method's compiled work, where each Python step is a cache miss)."""
    plane = object.__new__(HandPlane)
    plane.__dict__.update(hand2object=hand2object, finger="index")
    skill = object.__new__(Skill)
    skill.__dict__.update(approach=approach, contact_indices=idx, grasp_point=grasp_point, kind="hand",
                          hand_plane=plane, extra_planes={}, closing_axis=closing_axis, internal=False,
                          aperture=aperture)
    return skill


_EYE4 = np.eye(4)


@njit(cache=True, nogil=True)
def _hand_skill_kernel(lm, joints_idx, x, y, z, d1, d2, t, grasp_point):
    """:func:`skill_from_hand`'s arithmetic: the hand plane into ``t`` (4, 4)
    (:func:`_plane_kernel`), the contact region (:func:`_region_indices` on the plane's normal
    and origin), the thumb/index-tip midpoint into ``grasp_point`` (3,) [m] and the tip distance
    [m] (``sqrt(v·v)`` by ``np.dot``, as ``np.linalg.norm`` takes it).

    Returns
    -------
    code : int
        0, or the :data:`_PLANE_ERRORS` code of a degenerate hand (nothing else computed).
    idx : ndarray of int, shape (K,)
    n1 : int
        Samples passing Eq. 1.
    aperture : float
    region : ndarray of bool, shape (N,)
        The region as a mask in object order (:func:`_region_pass`; empty if ``code``).
    """
    code = _plane_kernel(lm, joints_idx, t)
    if code:
        return code, np.empty(0, np.int64), 0, 0.0, np.zeros(0, np.bool_)
    idx, n1, region = _region_pass(x, y, z, np.ascontiguousarray(t[:3, 0]), np.ascontiguousarray(t[:3, 3]), d1, d2)
    for c in range(3):
        grasp_point[c] = (lm[THUMB_TIP, c] + lm[INDEX_TIP, c]) / 2
    v = lm[THUMB_TIP] - lm[INDEX_TIP]
    return code, idx, n1, np.sqrt(np.dot(v, v)), region


# --- the stored skill record (schema ``skill``): written once when a demo is taught ---------------
def region_indices(obj: ObjectModel, centre, radius: float) -> np.ndarray:
    """Indices of ``obj.points`` within ``radius`` [m] of ``centre`` (3,) [m, object frame]: the
    contact region of a region demonstration.

    Raises
    ------
    EmptyContactRegion
    """
    idx = np.flatnonzero(np.linalg.norm(obj.points - np.asarray(centre, float), axis=1) <= float(radius))
    if idx.size == 0:
        raise EmptyContactRegion(f"no surface of '{obj.name}' within {float(radius) * 1000:.0f} mm "
                                 f"of the demonstrated contact")
    return idx


def hand_skill_record(obj: ObjectModel, skill: Skill, landmarks_object, handedness: str,
                      localisation: dict) -> dict:
    """The stored record (schema ``skill``) of a hand demonstration whose landmarks (21, 3) [m]
    are in the object frame; ``localisation`` describes the pose they were moved with."""
    return {"object": obj.name, "kind": "hand", "method": "lfd_isf", "source": "camera",
            "handedness": handedness, "landmarks_object": np.asarray(landmarks_object, float).tolist(),
            "approach": skill.approach.tolist(), "closing_axis": skill.closing_axis.tolist(),
            "aperture": skill.aperture, "contact_center": skill.grasp_point.tolist(),
            "grasp_point": skill.grasp_point.tolist(), "n_contact": int(len(skill.contact_indices)),
            "hand2object": [float(x) for x in skill.hand_plane.hand2object.ravel()],
            "localisation": dict(localisation)}


def region_skill_record(obj: ObjectModel, skill: Skill, centre, radius: float) -> dict:
    """The stored record (schema ``skill``) of a contact-region demonstration."""
    return {"object": obj.name, "kind": "contact", "method": "lfd_isf", "source": "region",
            "contact_center": np.asarray(centre, float).tolist(), "contact_radius": float(radius),
            "approach": skill.approach.tolist(),
            "closing_axis": None if skill.closing_axis is None else skill.closing_axis.tolist(),
            "aperture": None, "grasp_point": skill.grasp_point.tolist(),
            "n_contact": int(len(skill.contact_indices))}


def skill_from_record(obj: ObjectModel, record: dict, d1: float, d2: float) -> Skill:
    """The :class:`Skill` of a stored record (the inverse of :func:`hand_skill_record` /
    :func:`region_skill_record`; ``d1``, ``d2`` as for :func:`skill_from_hand`)."""
    if record["kind"] == "hand":
        if "landmarks_object" not in record:
            raise InvalidDemonstration("the stored hand skill has no object-frame landmarks (taught by "
                                       "an older build?): teach it again")
        return skill_from_hand(obj, record["landmarks_object"], record.get("handedness", "left"), d1, d2)
    idx = region_indices(obj, record["contact_center"], record["contact_radius"])
    return Skill.from_region(obj, idx, record["approach"], closing_axis=record.get("closing_axis"))


class SkillLibrary:
    """The skills a cell taught or was handed, each built once: the skill of a record taught
    here is kept (:meth:`remember`), one first met after a restart is built once, so a job plans
    with the skill as taught instead of rebuilding it. ``teach_*`` build without keeping (a
    preview keeps nothing).

    Parameters
    ----------
    d1, d2 : float
        Eq. 1 / Eq. 2 tolerances [m] of the gripper (``ParallelGripper.d1``, ``.d2``).
    """

    def __init__(self, d1: float, d2: float):
        self.d1, self.d2 = float(d1), float(d2)
        self._skills: dict[bytes, Skill] = {}

    @staticmethod
    def _key(record: dict) -> bytes:
        """The record's canonical text, the library's key: orjson with sorted keys (numpy
        floats written as floats, as ``json.dumps`` writes them), ~30 us for the 2.2 kB hand
        record against ~0.2-0.9 ms for ``json.dumps(record, sort_keys=True)`` (measured in the
        plan stage, issue 14). orjson writes NaN as ``null`` and refuses integers beyond 64 bits
        and non-string keys: a record whose text holds a ``null``, or that orjson refuses, is
        keyed by ``json.dumps(record, sort_keys=True)`` instead (after a ``\x00``, which no
        JSON text starts with), so two records get the same key exactly when they did before.
        Teaching and planning key a record alike, whichever way."""
        try:
            key = orjson.dumps(record, option=orjson.OPT_SORT_KEYS | orjson.OPT_SERIALIZE_NUMPY)
        except TypeError:
            key = None
        if key is None or b"null" in key:
            key = b"\x00" + json.dumps(record, sort_keys=True).encode()
        return key

    def teach_hand(self, obj: ObjectModel, landmarks_object, handedness: str,
                   localisation: dict) -> tuple[Skill, dict]:
        """Skill and stored record of a hand demonstration (landmarks in the object frame)."""
        skill = skill_from_hand(obj, landmarks_object, handedness, self.d1, self.d2)
        return skill, hand_skill_record(obj, skill, landmarks_object, handedness, localisation)

    def teach_region(self, obj: ObjectModel, centre, radius: float, approach,
                     closing_axis=None) -> tuple[Skill, dict]:
        """Skill and stored record of a contact region + approach marked on the model."""
        skill = Skill.from_region(obj, region_indices(obj, centre, radius), approach, closing_axis=closing_axis)
        return skill, region_skill_record(obj, skill, centre, radius)

    def remember(self, record: dict, skill: Skill) -> None:
        """Keep the skill built when ``record`` was taught (a job with that record plans with it)."""
        self._skills[self._key(record)] = skill

    def skill(self, obj: ObjectModel, record: dict) -> Skill:
        """The :class:`Skill` of a stored record (built once per record)."""
        key = self._key(record)
        if key not in self._skills:
            self._skills[key] = skill_from_record(obj, record, self.d1, self.d2)
        return self._skills[key]


def _warm_up() -> None:
    """Compile (or load from numba's cache) Eq. 1-2 with the planner's argument types at import,
    so that no demonstration pays for it."""
    pts = np.zeros((2, 3))
    plane_distance_mask(pts, np.array([0.0, 0.0, 1.0, 0.0]), 0.01)
    origin_distance_mask(pts, np.zeros(3), 0.01)
    _region_indices(np.zeros(2), np.zeros(2), np.zeros(2), np.array([0.0, 0.0, 1.0]), np.zeros(3), 0.01, 0.01)
    _region_pass(np.zeros(2), np.zeros(2), np.zeros(2), np.array([0.0, 0.0, 1.0]), np.zeros(3), 0.01, 0.01)
    _landmarks_ok(np.zeros((21, 3)))
    _plane_kernel(np.zeros((21, 3)), _PLANE_JOINTS["index"], np.eye(4))
    _hand_skill_kernel(np.zeros((21, 3)), _PLANE_JOINTS["index"], np.zeros(2), np.zeros(2), np.zeros(2), 0.01, 0.01,
                       np.eye(4), np.zeros(3))


_warm_up()
