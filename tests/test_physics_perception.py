"""``cell bench pick --perception`` (issue 13): the planning pose comes from a sim-camera frame of
the placed part (depth-noise model on) through the pipeline's localise stage, not from the
true pose."""

from __future__ import annotations

import numpy as np
import pytest

from cell.config import CELL_YAML
from cell.configs import load_all
from cell.transforms import make_transform, rotation_from_rotvec

TABLE_Z = -0.33


@pytest.fixture(scope="module")
def seen():
    from cell.builtin import make_box_part_mesh
    from cell.model.object import ObjectModel
    from cell.physics.pick import PhysicsPicker

    cfg = load_all(CELL_YAML)
    mesh = make_box_part_mesh()
    model = ObjectModel.from_trimesh(mesh, "builtin_box", cfg.planner.object_sampling)
    picker = PhysicsPicker("builtin_box", mesh, model, TABLE_Z, cfg)
    picker.planner.use_camera(cfg.camera, make_transform(np.eye(3), [0.44, 0.0, TABLE_Z]), mesh)
    return picker


def _adds_mm(points, a, b):
    """ADD-S [mm]: mean distance of the model points at pose ``b`` to the nearest model point at
    ``a`` (a box's symmetric poses are the same box on the table)."""
    from scipy.spatial import cKDTree

    pa = points @ a[:3, :3].T + a[:3, 3]
    pb = points @ b[:3, :3].T + b[:3, 3]
    return 1000.0 * float(cKDTree(pa).query(pb)[0].mean())


@pytest.mark.parametrize("xy,yaw", [((0.40, 0.07), 0.7), ((0.50, -0.09), -2.0)])
def test_the_localised_pose_follows_the_rendered_part(seen, xy, yaw):
    true = make_transform(rotation_from_rotvec([0.0, 0.0, yaw]), [xy[0], xy[1], TABLE_Z])
    loc = seen.planner.localise(true)
    pts = seen.planner.model.points
    err = _adds_mm(pts, true, loc.object2base)
    assert err < 3.0, (err, loc.method)
    # the estimate is measured, not handed through: it is not the exact truth, and it tracks the
    # part (the other placement is far from this one)
    assert not np.allclose(loc.object2base, true, atol=1e-6)
    other = make_transform(rotation_from_rotvec([0.0, 0.0, yaw + 1.0]), [xy[0] - 0.05, xy[1], TABLE_Z])
    assert _adds_mm(pts, other, loc.object2base) > 20.0


def test_a_part_the_camera_cannot_see_is_not_localised(seen):
    from cell.errors import CellError

    # 1.5 m to the side, off the rendered table and out of view
    with pytest.raises(CellError):
        seen.planner.localise(make_transform(np.eye(3), [0.44, 1.5, TABLE_Z]))
