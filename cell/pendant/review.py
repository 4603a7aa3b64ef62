"""What the worker reviews before accepting a demonstration: the grasp core's reading of it and
the cell's own plan.

A preview reads the demonstration with the grasp core (``cell.grasp.skill``: ``skill_from_hand``
/ ``Skill.from_region``) on the object model the cell serves, and turns it into a small JSON
scene for the page's 3-D view. The planned grasp is not computed here: the pendant asks the cell
(``cell/<id>/preview``, its own plan and escape stages) and draws the answer with
:func:`grasp_scene`.

``contact``  (K, 3) contact-region points, drawn red;
``approach`` ``{"tail", "tip"}``: an arrow 12 cm long ending at the grasp point, drawn yellow;
``hand_plane`` four corners of the thumb-index plane patch (hand demonstrations);
``hand``     bone segments of the demonstrating hand (``None`` rows separate segments);
``grasp``    ``{"segments", "opening", "label", ...}``: the gripper's finger and palm boxes as a
             wireframe at the planned pose.

All coordinates are in the object frame [m]. Nothing is stored: the service stores a
demonstration only when the worker accepts it (``cell/<id>/teach``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cell.grasp.skill import Skill, skill_from_hand
from cell.model.gripper import ParallelGripper
from cell.model.object import ObjectModel

from .config import TeachSettings
from .errors import ApproachAlongSurface, BadRequest, NothingSelected

BONES = [(0, 1), (1, 2), (2, 3), (3, 4), (0, 5), (5, 6), (6, 7), (7, 8), (5, 9), (9, 10), (10, 11), (11, 12),
         (9, 13), (13, 14), (14, 15), (15, 16), (13, 17), (0, 17), (17, 18), (18, 19), (19, 20)]
_EDGES = [(0, 1), (1, 3), (3, 2), (2, 0), (4, 5), (5, 7), (7, 6), (6, 4), (0, 4), (1, 5), (2, 6), (3, 7)]
ARROW_LENGTH = 0.12  # m, drawing only
PLANE_HALF = 0.05  # m, half side of the drawn hand-plane patch


@dataclass
class Preview:
    """A reviewed, not yet stored demonstration: the ``teach_request`` the service will get on
    accept, and the scene the page draws."""

    object: str
    request: dict
    scene: dict


def model_from_json(m: dict) -> ObjectModel:
    """The object model served on ``cell/<id>/objects/<id>/model`` as an :class:`ObjectModel`."""
    return ObjectModel(m["object"], np.asarray(m["points"], float), np.asarray(m["normals"], float),
                       watertight=True, normals_verified=True, source=m.get("source"))


def _vec(v, what: str) -> np.ndarray:
    try:
        a = np.asarray(v, dtype=float)
    except (TypeError, ValueError):
        raise BadRequest(f"{what} must be three numbers") from None
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise BadRequest(f"{what} must be three finite numbers")
    return a


def _unit(v: np.ndarray, what: str) -> np.ndarray:
    n = float(np.linalg.norm(v))
    if n < 1e-9:
        raise BadRequest(f"{what} has zero length")
    return v / n


def box_segments(gripper, gripper2object: np.ndarray, opening: float) -> list:
    """Wireframe of the gripper's finger and palm boxes at ``gripper2object`` (4, 4) and
    ``opening`` [m]: a list of [x, y, z] with ``None`` between edges (plotly line gaps)."""
    out: list = []
    for box in gripper.boxes(opening):
        s = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], float)
        corners = box.center + s * box.size / 2
        c = corners @ gripper2object[:3, :3].T + gripper2object[:3, 3]
        for a, b in _EDGES:
            out += [np.round(c[a], 5).tolist(), np.round(c[b], 5).tolist(), None]
    return out


def grasp_scene(gripper, gripper2object: np.ndarray, opening: float, label: str, **extra) -> dict:
    return {"segments": box_segments(gripper, gripper2object, opening), "opening": float(opening),
            "label": label, "gripper2object": gripper2object.ravel().tolist(), **extra}


def _arrow(point: np.ndarray, approach: np.ndarray) -> dict:
    return {"tail": np.round(point - ARROW_LENGTH * approach, 5).tolist(),
            "tip": np.round(point, 5).tolist(), "direction": np.round(approach, 5).tolist()}


def _plane(origin: np.ndarray, y: np.ndarray, z: np.ndarray) -> list:
    return [np.round(origin + PLANE_HALF * (sy * y + sz * z), 5).tolist()
            for sy, sz in ((-1, -1), (1, -1), (1, 1), (-1, 1))]


def hand_preview(obj: ObjectModel, capture: dict, gripper: ParallelGripper) -> Preview:
    """Review of a hand demonstration captured from the camera (``camera/hand`` reply); the
    scene's ``grasp`` is left to the cell's plan."""
    lm = np.asarray(capture["landmarks_object"], float)
    skill = skill_from_hand(obj, lm, capture.get("handedness", "left"), gripper.d1, gripper.d2)
    plane = skill.hand_plane
    hand: list = []
    for a, b in BONES:
        hand += [np.round(lm[a], 5).tolist(), np.round(lm[b], 5).tolist(), None]
    scene = {"object": obj.name, "kind": "hand", "contact": np.round(obj.points[skill.contact_indices], 5).tolist(),
             "approach": _arrow(skill.grasp_point, skill.approach),
             "hand_plane": _plane(plane.origin, plane.hand2object[:3, 1], plane.approach),
             "hand": hand, "grasp": None,
             "summary": {"contact_points": int(len(skill.contact_indices)),
                         "aperture_mm": round(1e3 * float(skill.aperture), 1),
                         "approach": np.round(skill.approach, 3).tolist(),
                         "localisation_rmse_mm": round(1e3 * float(capture.get("fit_rmse", 0.0)), 2)}}
    request = {"kind": "hand", "object": obj.name, "landmarks": capture["landmarks_camera"],
               "frame": "camera", "handedness": capture.get("handedness", "left")}
    return Preview(obj.name, request, scene)


def surface_normal(obj: ObjectModel, point, reach: float = 0.005) -> np.ndarray:
    """Outward surface normal of ``obj`` at the model point nearest ``point`` (3,) [m]: the mean of
    the normals within ``reach`` [m] on the same side of the surface. Only that side counts: across
    a thin wall (the mug's is 5 mm) the other face's normals point the opposite way and would
    cancel the sum.

    Returns
    -------
    ndarray, shape (3,)
        Unit vector, object frame.
    """
    _, i = obj.kdtree.query(np.asarray(point, float))
    n0 = obj.normals[i]
    near = (np.linalg.norm(obj.points - obj.points[i], axis=1) <= reach) & (obj.normals @ n0 > 0.5)
    return _unit(obj.normals[near].sum(axis=0), "surface normal")


def contact_preview(obj: ObjectModel, center, radius, approach, settings: TeachSettings) -> Preview:
    """Review of a contact region and approach marked on the model (paper Fig. 8); the scene's
    ``grasp`` is left to the cell's plan.

    Raises
    ------
    NothingSelected
        No contact point, or no model point within ``radius`` of it.
    ApproachAlongSurface
        The approach is within ``settings.min_approach_angle`` of the surface's tangent plane at
        the contact, or points away from the surface.
    """
    if center is None:
        raise NothingSelected("No contact point is marked. Click on the object where the fingers should touch.")
    c = _vec(center, "contact point")
    try:
        r = float(radius)
    except (TypeError, ValueError):
        raise BadRequest("the contact radius must be a number") from None
    if not (0 < r <= settings.max_radius):
        raise BadRequest(f"The contact radius must be between 0 and {settings.max_radius * 1e3:.0f} mm.")
    a = _unit(_vec(approach, "approach"), "approach")
    dist, nearest = obj.kdtree.query(c)
    if dist > 0.01:
        raise NothingSelected(f"The marked point is {dist * 1e3:.0f} mm off the object's surface. "
                              "Click on the object itself.")
    p = obj.points[nearest]
    idx = np.flatnonzero(np.linalg.norm(obj.points - p, axis=1) <= r)
    if idx.size == 0:
        raise NothingSelected("The contact region is empty. Make the radius larger.")
    n = surface_normal(obj, c)
    into = float(-a @ n)  # sin of the approach's elevation over the tangent plane
    elev = float(np.degrees(np.arcsin(np.clip(into, -1, 1))))
    lim = float(np.degrees(settings.min_approach_angle))
    if into < np.sin(settings.min_approach_angle):
        what = ("points away from the surface" if into < -np.sin(settings.min_approach_angle)
                else "runs along the surface")
        raise ApproachAlongSurface(
            f"The approach {what} at the marked point ({elev:.0f}° to it; at least {lim:.0f}° towards "
            "the object is needed). Choose another approach, e.g. 'against the surface'.",
            elevation_deg=round(elev, 1))
    # closing axis: the direction the region's faces look, across the approach (cf. isf's
    # initial_pose_from_skill), or any axis across the approach when the region is flat
    nn = obj.normals[idx] - np.outer(obj.normals[idx] @ a, a)
    w, vec = np.linalg.eigh(nn.T @ nn)
    y = vec[:, -1] if w[-1] > 0.05 * len(idx) else np.cross(a, [1.0, 0, 0] if abs(a[0]) < 0.9 else [0, 1.0, 0])
    y = _unit(y - (y @ a) * a, "closing axis")
    skill = Skill.from_region(obj, idx, a, closing_axis=y)
    scene = {"object": obj.name, "kind": "contact", "contact": np.round(obj.points[idx], 5).tolist(),
             "approach": _arrow(p, a), "hand_plane": None, "hand": None,
             "grasp": None,
             "summary": {"contact_points": int(idx.size), "radius_mm": round(r * 1e3, 1),
                         "approach": np.round(a, 3).tolist(), "elevation_deg": round(elev, 1)}}
    request = {"kind": "contact", "object": obj.name,
               "contact": {"center": np.round(p, 6).tolist(), "radius": r},
               "approach": np.round(a, 6).tolist(), "closing_axis": np.round(y, 6).tolist()}
    return Preview(obj.name, request, scene)


def stored_scene(obj: ObjectModel, demo: dict) -> dict:
    """Scene of a stored demo (``cell/<id>/demos/<id>`` reply) from the skill the service
    extracted: the region within ``contact_radius`` of ``contact_center``, the approach, and for
    hand demos the plane spanned by the closing axis and the approach."""
    sk = demo["skill"]
    c = np.asarray(sk["contact_center"], float)
    a = np.asarray(sk["approach"], float)
    dist, nearest = obj.kdtree.query(c)
    reach = max(float(sk.get("contact_radius") or 0.02), dist + 0.005)  # as the sim cell's teach does
    idx = np.flatnonzero(np.linalg.norm(obj.points - c, axis=1) <= reach)
    plane = None
    if sk.get("closing_axis") is not None and demo.get("kind") == "hand":
        plane = _plane(c, np.asarray(sk["closing_axis"], float), a)
    return {"object": obj.name, "kind": demo.get("kind"), "contact": np.round(obj.points[idx], 5).tolist(),
            "approach": _arrow(c, a), "hand_plane": plane, "hand": None, "grasp": None,
            "summary": {"contact_points": int(idx.size), "approach": np.round(a, 3).tolist(),
                        **({"aperture_mm": round(1e3 * sk["aperture"], 1)} if sk.get("aperture") else {})}}
