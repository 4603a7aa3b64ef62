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


def hand_mask(landmarks_px: np.ndarray, shape: tuple[int, int], margin_px: int = 12) -> np.ndarray:
    """Pixels (H, W) bool covered by a hand: its bones drawn thick plus the palm's hull, grown by
    ``margin_px``. Used to keep the hand out of the object's point cloud."""
    import cv2

    uv = np.round(np.asarray(landmarks_px, float)).astype(np.int32)
    m = np.zeros(shape, np.uint8)
    bones = [(0, 1), (1, 2), (2, 3), (3, 4), (0, 5), (5, 6), (6, 7), (7, 8), (9, 10), (10, 11), (11, 12),
             (13, 14), (14, 15), (15, 16), (0, 17), (17, 18), (18, 19), (19, 20), (5, 9), (9, 13), (13, 17)]
    for a, b in bones:
        cv2.line(m, tuple(map(int, uv[a])), tuple(map(int, uv[b])), 1, thickness=2 * margin_px)
    cv2.fillConvexPoly(m, cv2.convexHull(uv[[0, 1, 5, 9, 13, 17]]), 1)
    m = cv2.dilate(m, np.ones((2 * margin_px + 1, 2 * margin_px + 1), np.uint8))
    return m.astype(bool)


def teach_from_camera(frame, model, *, hand=None, tracker=None, object_frame=None,
                      localisation: Localisation | None = None, loc_cfg: LocalisationConfig | None = None,
                      hands_cfg=None) -> TaughtDemo:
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
        In ``frame`` itself the hand's pixels are masked out first.
    localisation : Localisation, optional
        An object pose found already (same camera pose); skips localisation.

    Returns
    -------
    TaughtDemo

    Raises
    ------
    NoHandFound, HandDepthMissing, ObjectNotFound, LocalisationFailed
    """
    from drivers.hands.config import load_hands_config
    from drivers.hands.lift import lift_hand
    from drivers.hands.tracker import best_hand

    hcfg = hands_cfg or load_hands_config()
    if hand is None:
        if tracker is None:
            raise NoHandFound("teach_from_camera needs a detected hand or a tracker")
        hand = best_hand(tracker.detect(frame.color_bgr), "demonstration frame")
    lifted = lift_hand(hand, frame.depth, frame.intrinsics, hcfg.lift)
    if localisation is None:
        if object_frame is not None:
            localisation = localise(object_frame, model, loc_cfg)
        else:
            mask = hand_mask(hand.landmarks_px, frame.depth.shape)
            localisation = localise(frame, model, loc_cfg, exclude_mask=mask)
    o2c = localisation.object2camera
    lm_obj = transform_points(invert_transform(o2c), lifted.landmarks)
    return TaughtDemo(landmarks_object=lm_obj, handedness=hand.anatomical_handedness(hcfg.tracker.image_is_mirrored),
                      object2camera=o2c, landmarks_camera=lifted.landmarks, measured=lifted.measured,
                      localisation=localisation, frame_index=frame.index)


def teach_from_stream(camera, model, tracker, *, max_frames: int = 600,
                      loc_cfg: LocalisationConfig | None = None, hands_cfg=None) -> TaughtDemo:
    """Watch a demonstration until the grasp moment and teach from it.

    The object is localised in the first frame (hand pixels masked out); every later frame's
    hand is lifted to 3-D, median-filtered, and fed to the grasp-moment detector (steady near
    the object for ``hands.grasp_moment.steady_frames`` frames). Frames without a hand reset it.

    Parameters
    ----------
    camera : drivers.camera.camera.Camera
        Started.
    model : ObjectModel or ModelTemplate
    tracker : drivers.hands.tracker.MediaPipeHands

    Raises
    ------
    NoGraspMoment
        The stream ended (or ``max_frames`` passed) before a grasp moment.
    """
    from drivers.hands.config import load_hands_config
    from drivers.hands.lift import GraspMomentDetector, LandmarkFilter, lift_hand
    from scipy.spatial import cKDTree

    from .errors import CameraStreamEnded, HandDepthMissing

    hcfg = hands_cfg or load_hands_config()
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
        if loc is None:
            mask = hand_mask(hand.landmarks_px, frame.depth.shape) if hand is not None else None
            loc = localise(frame, model, loc_cfg, exclude_mask=mask)
            tree = cKDTree(transform_points(loc.object2camera, points))
        if hand is None:
            filt.reset()
            detector.reset()
            continue
        try:
            lifted = lift_hand(hand, frame.depth, frame.intrinsics, hcfg.lift)
        except HandDepthMissing:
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
