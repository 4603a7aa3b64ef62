"""Teaching from the camera: teach on one object pose, reuse on another (landmarks stored in the
object frame), from single frames and from a recorded demonstration stream."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from cell.model.object import load_object
from cell.perception.errors import NoGraspMoment
from cell.perception.localise import localise, prepare_model
from cell.perception.teach import teach_from_camera, teach_from_stream
from cell.transforms import invert_transform, transform_points
from drivers.camera.realsense import RealSenseCamera, record_frames
from drivers.camera.sim import SimObject
from drivers.hands.synthetic import hand2d_from_camera, hand_mesh, pinch_landmarks
from perception_helpers import resting_pose, sim_camera
from cell.config import CELL_YAML
from cell.configs import load_all

SKIN = (230, 180, 150)


@pytest.fixture(scope="module")
def drill(shared_data):
    m = load_object(shared_data / "objects" / "ycb" / "035_power_drill.ply", load_all(CELL_YAML).planner.object_sampling)
    return m, prepare_model(m, load_all(CELL_YAML).localisation)


def _grasp_around(mesh, object2base):
    """A pinch across the object at pose ``object2base``: joints (21, 3) in the base frame, the
    finger tips a finger radius off the surface points facing -x and +x at mid height."""
    v = transform_points(object2base, mesh.vertices)
    lo, hi = v.min(axis=0), v.max(axis=0)
    c = (lo + hi) / 2
    band = v[np.abs(v[:, 2] - c[2]) < 0.01]
    left, right = band[np.argmin(band[:, 0])], band[np.argmax(band[:, 0])]
    return pinch_landmarks(left - [0.010, 0, 0], right + [0.010, 0, 0], np.array([0.0, 0.0, 1.0]))


def test_teach_on_pose_a_reuse_on_pose_b(drill):
    """Landmarks taught with the object at A, mapped through the pose localised at B, sit within
    a few mm of where the same grasp is on the object at B."""
    model, tpl = drill
    pose_a = resting_pose(model.mesh, 0.4, (0.0, 0.02), 0)
    hand_base = _grasp_around(model.mesh, pose_a)
    truth_object = transform_points(invert_transform(pose_a), hand_base)
    cam_a = sim_camera([(model.mesh, pose_a), (hand_mesh(hand_base), np.eye(4), SKIN)])
    frame_a = cam_a.render(cam_a.scene, np.random.default_rng(0)).frame
    hand = hand2d_from_camera(transform_points(invert_transform(cam_a.camera2base), hand_base), frame_a.intrinsics)
    demo = teach_from_camera(frame_a, tpl, hand=hand, hands_cfg=load_all(CELL_YAML).hands)  # the hand's points are left out of localisation
    assert demo.handedness == "right"  # MediaPipe's "Left" on an un-mirrored image
    err_a = np.linalg.norm(demo.landmarks_object - truth_object, axis=1)
    assert np.median(err_a) < 0.003

    pose_b = resting_pose(model.mesh, -1.2, (0.05, -0.03), 1)
    cam_b = sim_camera([(model.mesh, pose_b)])
    loc_b = localise(cam_b.render(cam_b.scene, np.random.default_rng(1)).frame, tpl)
    mapped = transform_points(loc_b.object2camera, demo.landmarks_object)
    truth_b = transform_points(cam_b.object2camera(cam_b.scene.objects[0]), truth_object)
    err_b = np.linalg.norm(mapped - truth_b, axis=1)
    assert np.median(err_b) < 0.003 and err_b[[4, 8]].max() < 0.008  # thumb and index tips

    from cell.grasp import skill

    g = load_all(CELL_YAML).gripper
    taught = skill.skill_from_hand(model, demo.landmarks_object, demo.handedness, g.d1, g.d2)
    true = skill.skill_from_hand(model, truth_object, "right", g.d1, g.d2)
    assert np.degrees(np.arccos(np.clip(taught.approach @ true.approach, -1, 1))) < 5.0
    assert len(np.intersect1d(taught.contact_indices, true.contact_indices)) > 0.7 * len(true.contact_indices)


class _KnownHands:
    """Stands in for MediaPipe on sim frames (a capsule hand is no photo): returns the projected
    synthetic hand when it is in view. MediaPipe itself is tested on real photos elsewhere."""

    def __init__(self, hands):
        self.hands = list(hands)

    def detect(self, image_bgr):
        h = self.hands.pop(0)
        return [] if h is None else [h]


def _stream(model, pose, hand_path, tmp_path, name):
    """Render a demonstration (object, then the hand arriving and resting) into a recording."""
    frames, hands = [], []
    cam = sim_camera([(model.mesh, pose)])
    rng = np.random.default_rng(5)
    for hb in hand_path:
        cam.scene.objects[1:] = [] if hb is None else [SimObject(hand_mesh(hb), np.eye(4), SKIN)]
        f = cam.render(cam.scene, rng).frame
        frames.append(f)
        hands.append(None if hb is None else
                     hand2d_from_camera(transform_points(invert_transform(cam.camera2base), hb), f.intrinsics))
    path = record_frames(tmp_path / name, frames)
    rs = dataclasses.replace(load_all(CELL_YAML).camera.realsense, playback=str(path), timeout_s=2.0)
    return RealSenseCamera(rs, cam.camera2base), hands


def test_teach_from_recorded_stream(drill, tmp_path):
    """No hand, the hand approaching, then resting: taught at the grasp moment."""
    model, tpl = drill
    pose = resting_pose(model.mesh, 0.9, (0.0, 0.0), 0)
    grasp = _grasp_around(model.mesh, pose)
    path = [None] + [grasp + [0, 0, 0.06 - 0.02 * k] for k in range(3)] + [grasp] * 4
    cam, hands = _stream(model, pose, path, tmp_path, "demo.db3")

    hcfg = load_all(CELL_YAML).hands
    hcfg = dataclasses.replace(hcfg, grasp_moment=dataclasses.replace(hcfg.grasp_moment, steady_frames=3),
                               filter=dataclasses.replace(hcfg.filter, window=3))
    with cam:
        demo = teach_from_stream(cam, tpl, _KnownHands(hands), hands_cfg=hcfg)
    # Filtered (median of 3) hands: frame 5 is the first at the grasp, 6 and 7 steady after it.
    assert demo.frame_index == 7
    truth = transform_points(invert_transform(pose), grasp)
    assert np.median(np.linalg.norm(demo.landmarks_object - truth, axis=1)) < 0.003


def test_recording_ending_before_the_grasp(drill, tmp_path):
    """A demonstration that stops while the hand is still moving: NoGraspMoment, nothing taught."""
    model, tpl = drill
    pose = resting_pose(model.mesh, 0.9, (0.0, 0.0), 0)
    grasp = _grasp_around(model.mesh, pose)
    cam, hands = _stream(model, pose, [None, grasp + [0, 0, 0.08], grasp + [0, 0, 0.04]], tmp_path, "short.db3")
    with cam, pytest.raises(NoGraspMoment, match="ended before a grasp moment"):
        teach_from_stream(cam, tpl, _KnownHands(hands), hands_cfg=load_all(CELL_YAML).hands)
