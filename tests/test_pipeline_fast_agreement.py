"""The fast path's acceptance reads the depth agreement through one compiled pass
(``cell.perception.part_localiser.agreement``): it must be the perception area's
``depth_agreement`` to the bit, on rendered frames of the built-in mug, at the true pose and at
poses off it (where the value drops and the self-occlusion bins, the occlusion and the image
border decide), with and without a mask of excluded pixels, and for a subsample of the check
points (the turn screen's)."""

from __future__ import annotations

import numpy as np
import pytest

from cell.builtin import make_mug_mesh
from cell.config import CELL_YAML
from cell.configs import load_all
from cell.model.object import ObjectModel
from cell.perception.localise import depth_agreement
from cell.perception.part_localiser import PartLocaliser, _Checks, agreement
from cell.transforms import make_transform, rotation_from_rotvec
from drivers.camera.sim import SimCamera, SimObject, SimScene


@pytest.fixture(scope="module")
def setup():
    configs = load_all(CELL_YAML)
    model = ObjectModel.from_trimesh(make_mug_mesh(), "builtin_mug", configs.planner.object_sampling,
                                     source="cell.builtin")
    loc = PartLocaliser(model, configs.cell.localise, configs.localisation, configs.clutter_localisation)
    return configs, model, loc


def test_compiled_agreement_is_depth_agreement_to_the_bit(setup):
    configs, model, loc = setup
    cam_cfg = configs.camera
    acc = configs.localisation.accept
    tpl = loc.template
    sub = _Checks(tpl.check_points[::7], tpl.check_normals[::7])
    rng = np.random.default_rng(5)
    values = []
    for k in range(3):
        object2base = make_transform(rotation_from_rotvec([0.0, 0.0, rng.uniform(-np.pi, np.pi)]),
                                     [*rng.uniform(-0.03, 0.03, 2), 0.0])
        cam = SimCamera(cam_cfg.sim, cam_cfg.camera2base_matrix, SimScene([SimObject(model.mesh, object2base)]))
        frame = cam.render(cam.scene, rng).frame
        truth = cam.object2camera(cam.scene.objects[0])
        h, w = frame.depth.shape
        mask = np.zeros((h, w), bool)
        mask[:, w // 2:] = rng.uniform(size=(h, w - w // 2)) < 0.3  # some of the part's pixels excluded
        for off_mm, off_deg in ((0.0, 0.0), (3.0, 2.0), (8.0, 5.0), (20.0, 30.0), (60.0, 90.0)):
            d = rng.normal(size=3)
            off = make_transform(rotation_from_rotvec(np.radians(off_deg) * rng.normal(size=3) / np.sqrt(3)),
                                 0.001 * off_mm * d / np.linalg.norm(d))
            pose = truth @ off
            for checks in (tpl, sub):
                for m in (None, mask):
                    want = depth_agreement(frame.depth, frame.intrinsics, checks, pose, acc, m)
                    got = agreement(frame, checks, pose, acc, m)
                    assert got == want  # the same value, not a close one
                    values.append(want)
    # the cases span the range: a right fit, poor ones, and none checkable or agreeing
    assert max(values) > 0.9 and min(values) < 0.5
    assert len(set(values)) > 20


def test_compiled_agreement_of_a_pose_out_of_view_is_zero(setup):
    configs, model, loc = setup
    cam_cfg = configs.camera
    cam = SimCamera(cam_cfg.sim, cam_cfg.camera2base_matrix, SimScene([SimObject(model.mesh, np.eye(4))]))
    frame = cam.render(cam.scene, np.random.default_rng(0)).frame
    behind = make_transform(np.eye(3), [0.0, 0.0, -0.5])  # behind the camera: nothing in front of it
    aside = make_transform(np.eye(3), [5.0, 0.0, 0.5])  # in front, far outside the image
    for pose in (behind, aside):
        assert depth_agreement(frame.depth, frame.intrinsics, loc.template, pose, configs.localisation.accept) == 0.0
        assert agreement(frame, loc.template, pose, configs.localisation.accept) == 0.0
