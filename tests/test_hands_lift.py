"""Lifting 2-D landmarks to 3-D with depth: a rendered hand, holes, edges, the fallback, the
named error; the frame filter and the grasp-moment detector."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.spatial import cKDTree

from cell.perception.errors import HandDepthMissing
from cell.transforms import invert_transform, transform_points
from cell.perception.hand_lift import GraspMomentDetector, LandmarkFilter, lift_hand, surface_depth
from drivers.hands.synthetic import hand2d_from_camera, hand_mesh, pinch_landmarks
from perception_helpers import sim_camera
from cell.config import CELL_YAML
from cell.configs import load_all

CFG = load_all(CELL_YAML).hands


@pytest.fixture(scope="module")
def rendered_hand():
    """A pinch hand alone above the table; its joints (21, 3) in the camera frame and the frame."""
    base = pinch_landmarks(np.array([-0.03, 0.0, 0.03]), np.array([0.03, 0.0, 0.03]), np.array([0, 0, 1.0]))
    cam = sim_camera([(hand_mesh(base, 0.008), np.eye(4), (230, 180, 150))])
    r = cam.render(cam.scene, np.random.default_rng(0))
    return transform_points(invert_transform(cam.camera2base), base), r.frame


def test_lift_rendered_hand(rendered_hand):
    """Joint centres (skin + finger radius) within 3 mm median; joints hidden behind another
    finger are caught by the hand-shape check and fall back to the relative z."""
    joints, frame = rendered_hand
    hand = hand2d_from_camera(joints, frame.intrinsics)
    lifted = lift_hand(hand, frame.depth, frame.intrinsics, CFG.lift)
    err = np.linalg.norm(lifted.landmarks - joints, axis=1)
    assert lifted.measured.sum() >= 14
    assert np.median(err) < 0.003 and err.max() < 0.012


def test_holes_fall_back_to_relative_z(rendered_hand):
    """Joints over a depth hole use MediaPipe's relative z scaled by the palm prior."""
    joints, frame = rendered_hand
    hand = hand2d_from_camera(joints, frame.intrinsics)
    depth = frame.depth.copy()
    holes = [4, 8, 12]
    for j in holes:
        u, v = np.round(hand.landmarks_px[j]).astype(int)
        depth[v - 6:v + 7, u - 6:u + 7] = 0.0
    lifted = lift_hand(hand, depth, frame.intrinsics, CFG.lift)
    assert not lifted.measured[holes].any()
    err = np.linalg.norm(lifted.landmarks - joints, axis=1)
    # The fallback is as good as the palm-length prior (0.09 m here vs ~0.08 m in the model).
    assert err[holes].max() < 0.015 and np.median(err) < 0.003


def test_too_many_missing_is_named(rendered_hand):
    joints, frame = rendered_hand
    hand = hand2d_from_camera(joints, frame.intrinsics)
    with pytest.raises(HandDepthMissing, match="no usable depth"):
        lift_hand(hand, np.zeros_like(frame.depth), frame.intrinsics, CFG.lift)


def test_front_surface_at_an_edge():
    """A window straddling a finger (0.50 m) and the table (0.60 m) reads the finger; a lone
    flying pixel in front is ignored; a window of background only is not mistaken for it."""
    d = np.full((21, 21), 0.60, np.float32)
    d[:, :10] = 0.50
    d[10, 10] = 0.30  # flying pixel
    assert surface_depth(d, 10, 10, CFG.lift) == pytest.approx(0.50, abs=1e-6)
    d2 = np.zeros((21, 21), np.float32)
    d2[10, 10] = 0.5
    assert np.isnan(surface_depth(d2, 10, 10, CFG.lift))
    assert np.isnan(surface_depth(d, 50, 50, CFG.lift))


def test_filter_rejects_a_single_frame_jump():
    f = LandmarkFilter(CFG.filter)
    rng = np.random.default_rng(0)
    base = rng.random((21, 3))
    for _ in range(3):
        out = f.update(base)
    out = f.update(base + 0.2)  # one wild frame
    np.testing.assert_allclose(out, base)


def test_grasp_moment_after_steady_frames():
    cfg = dataclasses.replace(CFG.grasp_moment, steady_frames=4)
    obj = cKDTree(np.array([[0.0, 0.0, 0.5]]))
    lm = np.zeros((21, 3)) + [0.0, 0.0, 0.5]
    det = GraspMomentDetector(cfg)
    far = lm + [0.0, 0.0, -0.2]
    assert not det.update(far, obj)
    hits = [det.update(lm + [0.0, 0.0, -0.002 * (k == 0)], obj) for k in range(4)]
    assert hits == [False, False, False, True]
    det.reset()
    moving = [det.update(lm + [0.001 * k * k, 0, 0], obj) for k in range(6)]
    assert not any(moving[2:])  # moves more than steady_motion_m per frame from k = 2 on
