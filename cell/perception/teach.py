"""Teaching from the camera (paper §4.2): the demonstrator's hand and the object are both seen by
the cell's D435; the hand landmarks are moved into the object frame with the localised pose,

    landmarks_object = inv(object2camera) @ landmarks_camera,

so the skill is stored relative to the object and reused wherever the object lies later.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..transforms import invert_transform, transform_points
from .errors import NoGraspMoment, NoHandFound
from .localise import Localisation, LocalisationConfig, ModelTemplate, localise


@dataclass(frozen=True)
class TaughtDemo:
    """A demonstration seen by the camera, in the object frame.

    Attributes
    ----------
    landmarks_object : ndarray, shape (21, 3)
        MediaPipe-order hand joints in the object frame [m] (input of ``cell.grasp.skill``).
    handedness : str
        Anatomical "left" / "right".
    object2camera : ndarray, shape (4, 4)
        The localised object pose used for the transform.
    landmarks_camera : ndarray, shape (21, 3)
        The same joints in the camera optical frame [m].
    measured : ndarray, shape (21,), bool
        Joints whose depth came from the depth image (others from the relative-z fallback).
    localisation : Localisation
    frame_index : int
        Frame of the demonstration used.
    """

    landmarks_object: np.ndarray
    handedness: str
    object2camera: np.ndarray
    landmarks_camera: np.ndarray
    measured: np.ndarray
    localisation: Localisation
    frame_index: int = 0

    def to_dict(self) -> dict:
        return {"landmarks_object": self.landmarks_object.tolist(), "handedness": self.handedness,
                "object2camera": self.object2camera.tolist(), "landmarks_camera": self.landmarks_camera.tolist(),
                "measured": self.measured.tolist(), "fitness": self.localisation.fitness,
                "rmse_m": self.localisation.rmse_m, "frame_index": self.frame_index}


def hand_mask(landmarks_camera: np.ndarray, depth: np.ndarray, intrinsics, radius_m: float = 0.02) -> np.ndarray:
    """Pixels (H, W) bool whose depth point lies within ``radius_m`` of the hand's bones.

    Done in 3-D rather than on the image, so the object seen between the fingers or behind the
    open hand stays in the cloud; only the hand's own surface (and the object within
    ``radius_m`` of it) is left out of localisation.

    Parameters
    ----------
    landmarks_camera : ndarray, shape (21, 3)
        Lifted hand joints in the camera frame [m].
    depth : ndarray, shape (H, W)
        Depth [m], 0 = none.
    """
    from drivers.camera.base import deproject_depth, project_points
    from drivers.hands.synthetic import BONES

    lm = np.asarray(landmarks_camera, float)
    h, w = depth.shape
    # Only pixels in the hand's image box (grown by the radius at the nearest joint) can be hand.
    uv = project_points(lm, intrinsics)
    pad = radius_m * intrinsics.fx / max(float(lm[:, 2].min()), 1e-3)
    u0, v0 = np.clip(np.floor(uv.min(axis=0) - pad), 0, [w - 1, h - 1]).astype(int)
    u1, v1 = np.clip(np.ceil(uv.max(axis=0) + pad), 0, [w - 1, h - 1]).astype(int)
    mask = np.zeros((h, w), bool)
    sub = np.zeros_like(depth)
    sub[v0:v1 + 1, u0:u1 + 1] = depth[v0:v1 + 1, u0:u1 + 1]
    pts, px = deproject_depth(sub, intrinsics)
    if len(pts) == 0:
        return mask
    near = np.zeros(len(pts), bool)
    for a, b in BONES:
        # only the points in the bone's box grown by the radius can be within it: the distance
        # is computed for those (the same arithmetic per point, on a few % of the box's points)
        lo, hi = np.minimum(lm[a], lm[b]) - radius_m, np.maximum(lm[a], lm[b]) + radius_m
        box = np.flatnonzero(np.all((pts >= lo) & (pts <= hi), axis=1))
        if len(box) == 0:
            continue
        q = pts[box]
        ab = lm[b] - lm[a]
        t = np.clip(((q - lm[a]) @ ab) / max(float(ab @ ab), 1e-12), 0.0, 1.0)
        near[box[np.linalg.norm(q - (lm[a] + t[:, None] * ab), axis=1) <= radius_m]] = True
    mask[px[near, 1], px[near, 0]] = True
    return mask


def teach_from_camera(frame, model, *, hand=None, tracker=None, object_frame=None,
                      localisation: Localisation | None = None, loc_cfg: LocalisationConfig | None = None,
                      hands_cfg) -> TaughtDemo:
    """Landmarks of the demonstrating hand in the object frame, from one RGB-D frame.

    Parameters
    ----------
    frame : drivers.camera.base.RGBDFrame
        The grasp moment: the hand on the object, depth aligned to colour.
    model : ObjectModel or ModelTemplate
    hand : drivers.hands.tracker.Hand2D, optional
        Landmarks already detected on ``frame.color``; otherwise ``tracker`` detects them.
    tracker : drivers.hands.tracker.MediaPipeHands, optional
    object_frame : RGBDFrame, optional
        Localise the object here (e.g. a frame before the hand came in) instead of in ``frame``.
        In ``frame`` itself the hand's points are left out first (:func:`hand_mask`).
    localisation : Localisation, optional
        An object pose found already (same camera pose); skips localisation.

    Returns
    -------
    TaughtDemo

    Raises
    ------
    NoHandFound, HandDepthMissing, ObjectNotFound, LocalisationFailed
    """
    from cell.perception.hand_lift import lift_hand
    from drivers.hands.tracker import best_hand

    hcfg = hands_cfg
    if hand is None:
        if tracker is None:
            raise NoHandFound("teach_from_camera needs a detected hand or a tracker")
        hand = best_hand(tracker.detect(frame.color_bgr), "demonstration frame")
    lifted = lift_hand(hand, frame.depth, frame.intrinsics, hcfg.lift)
    if localisation is None:
        if object_frame is not None:
            localisation = localise(object_frame, model, loc_cfg)
        else:
            mask = hand_mask(lifted.landmarks, frame.depth, frame.intrinsics, hcfg.lift.mask_radius_m)
            localisation = localise(frame, model, loc_cfg, exclude_mask=mask)
    o2c = localisation.object2camera
    lm_obj = transform_points(invert_transform(o2c), lifted.landmarks)
    return TaughtDemo(landmarks_object=lm_obj, handedness=hand.anatomical_handedness(hcfg.tracker.image_is_mirrored),
                      object2camera=o2c, landmarks_camera=lifted.landmarks, measured=lifted.measured,
                      localisation=localisation, frame_index=frame.index)


def teach_from_stream(camera, model, tracker, *, max_frames: int = 600,
                      loc_cfg: LocalisationConfig | None = None, hands_cfg) -> TaughtDemo:
    """Watch a demonstration until the grasp moment and teach from it.

    The object is localised in the first frame (the hand's points left out, if one is in view);
    every frame's hand is lifted to 3-D, median-filtered, and fed to the grasp-moment detector
    (steady near the object for ``hands.grasp_moment.steady_frames`` frames). Frames without a
    hand, or with too little depth on it, reset the filter and the detector.

    Parameters
    ----------
    camera : drivers.camera.base.Camera
        Started.
    model : ObjectModel or ModelTemplate
    tracker : drivers.hands.tracker.MediaPipeHands

    Raises
    ------
    NoGraspMoment
        The stream ended (or ``max_frames`` passed) before a grasp moment.
    """
    from cell.perception.hand_lift import GraspMomentDetector, LandmarkFilter, lift_hand
    from scipy.spatial import cKDTree

    from .errors import CameraStreamEnded, HandDepthMissing

    hcfg = hands_cfg
    tpl = model if isinstance(model, ModelTemplate) else None
    points = np.asarray(model.points if tpl is None else model.icp_fine.points)
    filt, detector = LandmarkFilter(hcfg.filter), GraspMomentDetector(hcfg.grasp_moment)
    loc, tree = None, None
    for _ in range(max_frames):
        try:
            frame = camera.read()
        except CameraStreamEnded as e:
            raise NoGraspMoment(f"the demonstration ended before a grasp moment: {e.message}") from e
        hands = tracker.detect(frame.color_bgr)
        hand = max(hands, key=lambda h: h.score) if hands else None
        lifted = None
        if hand is not None:
            try:
                lifted = lift_hand(hand, frame.depth, frame.intrinsics, hcfg.lift)
            except HandDepthMissing:
                lifted = None
        if loc is None:
            mask = (hand_mask(lifted.landmarks, frame.depth, frame.intrinsics, hcfg.lift.mask_radius_m)
                    if lifted is not None else None)
            loc = localise(frame, model, loc_cfg, exclude_mask=mask)
            tree = cKDTree(transform_points(loc.object2camera, points))
        if lifted is None:
            filt.reset()
            detector.reset()
            continue
        smooth = filt.update(lifted.landmarks)
        if detector.update(smooth, tree):
            lm_obj = transform_points(invert_transform(loc.object2camera), smooth)
            return TaughtDemo(landmarks_object=lm_obj,
                              handedness=hand.anatomical_handedness(hcfg.tracker.image_is_mirrored),
                              object2camera=loc.object2camera, landmarks_camera=smooth,
                              measured=lifted.measured, localisation=loc, frame_index=frame.index)
    raise NoGraspMoment(f"no grasp moment within {max_frames} frames")
