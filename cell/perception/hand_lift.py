"""2-D hand landmarks -> 3-D camera-frame points with the aligned depth image; filtering over
frames; detection of the grasp moment.

Depth at a landmark is read robustly: the valid depths of a small window are split at depth
discontinuities and the front-most surface with enough support is taken (a fingertip's window
often straddles the finger and the table behind it). The joint centre lies a finger radius
behind that skin surface. A joint without such a surface, or whose depth disagrees with the
hand's shape, falls back to MediaPipe's relative z, converted to metres by a hand-size prior
(the WRIST -> MIDDLE_MCP length) and anchored on the joints that were measured. Too many such
joints: :class:`HandDepthMissing`.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from cell.perception.errors import HandDepthMissing, InvalidPerceptionInput
from drivers.camera.base import deproject_pixels

from drivers.hands.config import FilterConfig, GraspMomentConfig, LiftConfig
from drivers.hands.tracker import Hand2D

WRIST, MIDDLE_MCP, THUMB_TIP, INDEX_TIP = 0, 9, 4, 8


@dataclass(frozen=True)
class Hand3D:
    """A hand lifted to 3-D.

    Attributes
    ----------
    landmarks : ndarray, shape (21, 3)
        Joint centres in the camera optical frame [m], MediaPipe order.
    measured : ndarray, shape (21,), bool
        True where the depth came from the depth image, False where from the fallback.
    handedness : str
        MediaPipe's label (see :meth:`Hand2D.anatomical_handedness`).
    score : float
    """

    landmarks: np.ndarray
    measured: np.ndarray
    handedness: str
    score: float


def surface_depth(depth: np.ndarray, u: float, v: float, cfg: LiftConfig) -> float:
    """Depth [m] of the front-most surface with support in the window around pixel (u, v);
    NaN when there is none."""
    h, w = depth.shape
    ui, vi = int(round(u)), int(round(v))
    r = cfg.window_half_px
    if not (0 <= ui < w and 0 <= vi < h):
        return float("nan")
    win = depth[max(vi - r, 0):vi + r + 1, max(ui - r, 0):ui + r + 1].ravel()
    z = np.sort(win[(win > cfg.z_min_m) & (win < cfg.z_max_m)])
    if len(z) < cfg.min_valid_px:
        return float("nan")
    # For each candidate front depth z[i], count the depths within one discontinuity behind it;
    # the first with enough support is the front surface (a lone flying pixel is skipped).
    ends = np.searchsorted(z, z + cfg.discontinuity_m, side="right")
    ok = np.flatnonzero(ends - np.arange(len(z)) >= cfg.min_valid_px)
    if ok.size == 0:
        return float("nan")
    i = ok[0]
    return float(np.median(z[i:ends[i]]))


def lift_hand(hand: Hand2D, depth: np.ndarray, intrinsics, cfg: LiftConfig) -> Hand3D:
    """Lift a detected hand to 3-D.

    Parameters
    ----------
    hand : Hand2D
        Landmarks on the colour image.
    depth : ndarray, shape (H, W)
        Depth aligned to that colour image [m], 0 = no measurement.
    intrinsics : drivers.camera.base.Intrinsics

    Raises
    ------
    HandDepthMissing
        More than ``cfg.max_missing`` joints have no usable depth.
    """
    if depth.shape != (intrinsics.height, intrinsics.width):
        raise InvalidPerceptionInput("depth image and intrinsics disagree on the image size")
    if (hand.width, hand.height) != (intrinsics.width, intrinsics.height):
        raise InvalidPerceptionInput(f"landmarks refer to a {hand.width}x{hand.height} image, depth is "
                                     f"{intrinsics.width}x{intrinsics.height}")
    uv = np.asarray(hand.landmarks_px, float)
    z_surf = np.array([surface_depth(depth, u, v, cfg) for u, v in uv])
    z_meas = z_surf + cfg.surface_to_joint_m
    # MediaPipe's (x, y, z) are in image-width units (y rescaled by H/W): the palm's length in
    # those units against the prior palm length gives metres per unit of relative z.
    norm = np.column_stack([uv[:, 0] / hand.width, uv[:, 1] / hand.width, hand.relative_z])
    palm_units = float(np.linalg.norm(norm[MIDDLE_MCP] - norm[WRIST]))
    if not np.isfinite(palm_units) or palm_units < 1e-6:
        raise InvalidPerceptionInput("degenerate hand landmarks (wrist on the middle MCP)")
    k = cfg.palm_length_m / palm_units
    rel = k * np.asarray(hand.relative_z, float)
    measured = np.isfinite(z_meas)
    # Reject depths off the hand's shape (a joint hidden behind another finger or the object,
    # or whose window saw only what lies behind it): residual against the relative-z model
    # anchored on the median.
    for _ in range(2):
        if measured.sum() == 0:
            break
        anchor = float(np.median(z_meas[measured] - rel[measured]))
        measured &= np.abs(z_meas - (anchor + rel)) <= cfg.outlier_m
    missing = int((~measured).sum())
    if missing > cfg.max_missing:
        raise HandDepthMissing(f"{missing} of 21 hand landmarks have no usable depth (max {cfg.max_missing})",
                               missing=missing)
    anchor = float(np.median(z_meas[measured] - rel[measured]))
    z = np.where(measured, z_meas, anchor + rel)
    pts = deproject_pixels(uv, z, intrinsics)
    return Hand3D(landmarks=pts, measured=measured, handedness=hand.handedness, score=hand.score)


class LandmarkFilter:
    """Per-joint median of the last ``window`` hands: removes single-frame jumps without the lag
    of a long average."""

    def __init__(self, cfg: FilterConfig):
        self.cfg = cfg
        self._buf: deque = deque(maxlen=max(1, cfg.window))

    def update(self, landmarks: np.ndarray) -> np.ndarray:
        """Add landmarks (21, 3) [m]; returns the filtered landmarks (21, 3)."""
        self._buf.append(np.asarray(landmarks, float))
        return np.median(np.stack(self._buf), axis=0)

    def reset(self) -> None:
        self._buf.clear()


class GraspMomentDetector:
    """The grasp moment: the hand has been steady near the object for ``steady_frames`` frames.

    Steady: every joint moved less than ``steady_motion_m`` since the previous frame. Near: the
    thumb tip and the index tip are both within ``near_object_m`` of the object surface.
    """

    def __init__(self, cfg: GraspMomentConfig):
        self.cfg = cfg
        self._prev: np.ndarray | None = None
        self._run = 0

    def update(self, landmarks: np.ndarray, object_tree) -> bool:
        """Feed one frame.

        Parameters
        ----------
        landmarks : ndarray, shape (21, 3)
            Filtered hand landmarks [m], in the frame of ``object_tree``'s points.
        object_tree : scipy.spatial.cKDTree
            Of the object's surface points in the same frame.

        Returns
        -------
        bool
            True on the frame that completes ``steady_frames`` steady, near frames.
        """
        lm = np.asarray(landmarks, float)
        steady = self._prev is not None and float(np.linalg.norm(lm - self._prev, axis=1).max()) < self.cfg.steady_motion_m
        d, _ = object_tree.query(lm[[THUMB_TIP, INDEX_TIP]])
        near = bool(np.all(d <= self.cfg.near_object_m))
        self._prev = lm
        self._run = self._run + 1 if (steady and near) else (1 if near else 0)
        return self._run >= self.cfg.steady_frames

    def reset(self) -> None:
        self._prev = None
        self._run = 0
