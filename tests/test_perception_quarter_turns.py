"""The single-part localiser's quarter turns (localisation.global_registration.quarter_turns).

On a box-like part seen on two or three faces, the FPFH + RANSAC pose and its coarse ICP land a
quarter turn off the truth with fitness 1.0; none of the six 180° flips of that pose is the truth,
one of the 12 quarter turns is (session 21: T-LESS 08 poses 1 and 2, T-LESS 12 pose 0 of
`cell bench perception`).
"""

from __future__ import annotations

import numpy as np
import pytest

from cell.config import CELL_YAML
from cell.configs import load_all
from cell.model.object import load_object
from cell.perception.localise import (_best_twin, _object_clusters, _remove_support_plane, depth_agreement,
                                      prepare_model)
from cell.perception.symmetry import discrete_symmetries, pose_error
from cell.transforms import invert_transform
from drivers.camera.base import deproject_depth
from perception_helpers import resting_pose, sim_camera


@pytest.fixture(scope="module")
def tless08(shared_data):
    m = load_object(shared_data / "objects" / "tless" / "tless_obj_08.ply", load_all(CELL_YAML).planner.object_sampling)
    return m, prepare_model(m, load_all(CELL_YAML).localisation)


def test_quarter_turns_square_to_the_flips(tless08):
    """Each quarter turn is a 90° rigid turn; the two of one axis undo each other and either one
    twice is that axis' 180° flip (same centre)."""
    _, tpl = tless08
    assert len(tpl.quarter_turns) == 2 * len(tpl.flips) == 12
    for i, flip in enumerate(tpl.flips):
        plus, minus = tpl.quarter_turns[2 * i], tpl.quarter_turns[2 * i + 1]
        for q in (plus, minus):
            r = q[:3, :3]
            assert np.allclose(r @ r.T, np.eye(3), atol=1e-9) and np.isclose(np.linalg.det(r), 1.0)
            assert np.isclose(np.degrees(np.arccos(np.clip((np.trace(r) - 1) / 2, -1, 1))), 90.0)
        assert np.allclose(plus @ minus, np.eye(4), atol=1e-9)
        assert np.allclose(plus @ plus, flip, atol=1e-9)


def test_a_quarter_turned_coarse_pose_is_recovered_by_the_quarter_turns_only(tless08):
    """From the truth turned by 90° about the part's long principal axis, the coarse ICP stays a quarter
    turn off (fitness x depth agreement below the early acceptance); the 180° flips of that pose do
    not reach the truth, the quarter turns do (within 1 mm / 1°, modulo the part's symmetries)."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    model, tpl = tless08
    cfg = load_all(CELL_YAML).localisation
    pose = resting_pose(model.mesh, 0.7, (0.02, -0.03), 1)
    cam = sim_camera([(model.mesh, pose)])
    frame = cam.render(cam.scene, np.random.default_rng(3)).frame
    gt = cam.object2camera(cam.scene.objects[0])
    pts, _ = deproject_depth(frame.depth, frame.intrinsics, stride=cfg.pixel_stride, z_min=cfg.z_min_m,
                             z_max=cfg.z_max_m, mask=None)
    above = _remove_support_plane(o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts)), cfg.plane)
    src = _object_clusters(above, tpl.diameter, cfg.cluster)[0].voxel_down_sample(tpl.voxel)
    syms, centre = discrete_symmetries(model), model.mesh.bounds.mean(axis=0)

    def icp_coarse(start, iterations):
        return reg.registration_icp(src, tpl.icp_coarse, cfg.icp.coarse_distance_m, start,
                                    reg.TransformationEstimationPointToPlane(),
                                    reg.ICPConvergenceCriteria(max_iteration=iterations))

    def agreement(camera2object):
        return depth_agreement(frame.depth, frame.intrinsics, tpl, invert_transform(camera2object), cfg.accept)

    def error(camera2object):
        te, re = pose_error(invert_transform(np.asarray(camera2object)), gt, syms, centre)
        return te * 1000, np.degrees(re)

    a = cfg.accept
    off = tpl.quarter_turns[6] @ invert_transform(gt)  # +90° about the first principal axis
    r1 = icp_coarse(off, cfg.icp.coarse_iterations)
    score = r1.fitness * agreement(r1.transformation)
    assert error(r1.transformation)[1] > 45 and score < a.early_fitness * a.early_agreement
    flipped, s_flip = _best_twin(r1.transformation, r1.transformation, score, tpl.flips, icp_coarse, agreement,
                                 cfg.icp.flip_iterations)
    assert error(flipped)[1] > 45
    turned, s_turn = _best_twin(r1.transformation, flipped, s_flip, tpl.quarter_turns, icp_coarse, agreement,
                                cfg.icp.flip_iterations)
    te, re = error(turned)
    assert te < 1.0 and re < 1.0 and s_turn >= a.early_fitness * a.early_agreement
