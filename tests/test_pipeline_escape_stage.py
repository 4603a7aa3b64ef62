"""The escape stage's collision loop (``cell.collision.planner.plan_collision_free``, as the
service calls it) computes each jaw shape's force closure once: the jaw centring, the loop's
``good`` test and the final record ask about the same grasp, and the test is a pure function of
the pose, the opening and the side."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import trimesh

from cell.config import CELL_YAML
from cell.configs import load_all
from cell.model.object import ObjectModel


def test_force_closure_is_computed_once_per_jaw_shape(monkeypatch):
    import cell.collision.planner as planner
    from cell.collision.planner import CollisionScene, floor_under, plan_collision_free
    from cell.collision.quality import force_closure
    from cell.grasp.isf import plan_lfd
    from cell.grasp.skill import Skill

    configs = load_all(CELL_YAML)
    sampling = replace(configs.planner.object_sampling, spacing=0.002, max_points=20000, seed=0)
    bar = ObjectModel.from_trimesh(trimesh.creation.box((0.03, 0.16, 0.03)), "bar", sampling)
    p, n = bar.points, bar.normals
    region = np.flatnonzero((np.abs(n[:, 0]) > 0.9) & (np.abs(p[:, 1]) < 0.015) & (np.abs(p[:, 2]) < 0.012))
    ccfg = replace(configs.collision, decomposition=replace(configs.collision.decomposition, cache_dir="",
                                                            coverage_samples=4000))
    scene = CollisionScene(bar, configs.gripper, ccfg, floor_under(bar, np.array([0.0, 0.0, 1.0]), ccfg.floor.clearance))
    skill = Skill.from_region(bar, region, [0.0, 0.0, -1.0], closing_axis=[1.0, 0.0, 0.0])
    res = plan_lfd(bar, configs.gripper, skill, configs.planner)
    computed = []

    def counting(obj, gripper, pose, opening, internal, cfg):
        computed.append((pose.tobytes(), float(opening), bool(internal)))
        return force_closure(obj, gripper, pose, opening, internal, cfg)

    monkeypatch.setattr(planner, "force_closure", counting)
    safe = plan_collision_free(scene, configs.planner, res.gripper2object, res.opening, internal=False,
                               skill=skill, target_indices=skill.contact_indices, use_approach=True, method="lfd")
    assert computed  # the loop tested closure ...
    assert len(set(computed)) == len(computed)  # ... and never the same jaw shape twice
    assert safe.collision_free and safe.force_closure.force_closure
    # the recorded closure is the final grasp's own
    want = force_closure(bar, configs.gripper, safe.grasp.gripper2object, safe.grasp.opening, False,
                         ccfg.force_closure)
    assert safe.force_closure == want


def test_fingers_at_are_the_fingers_of_at():
    """``GripperSpheres.fingers_at`` (the jaw bisection's per-opening spheres) gives the centres
    and radii of ``GripperSpheres.at`` for the same parts, to the bit, for either side and either
    finger, and refuses a non-finger part and a non-finite opening."""
    import pytest

    from cell.collision.planner import CollisionScene
    from cell.errors import CellError

    configs = load_all(CELL_YAML)
    sampling = replace(configs.planner.object_sampling, spacing=0.004, max_points=4000, seed=0)
    obj = ObjectModel.from_trimesh(trimesh.creation.box((0.03, 0.05, 0.03)), "box", sampling)
    ccfg = replace(configs.collision, decomposition=replace(configs.collision.decomposition, cache_dir="",
                                                            coverage_samples=2000))
    gm = CollisionScene(obj, configs.gripper, ccfg).gripper_model
    for internal in (False, True):
        for parts in (("finger1", "finger2"), ("finger1",), ("finger2",)):
            at = gm.fingers_at(internal, parts)
            for o in (0.0, 0.0123456789, 0.05, 0.14):
                want = gm.at(o, internal, parts=parts)
                c, r = at(o)
                np.testing.assert_array_equal(c, want.centers)
                np.testing.assert_array_equal(r, want.radii)
    with pytest.raises(ValueError):
        gm.fingers_at(False, ("finger1", "palm"))
    with pytest.raises(CellError):
        gm.fingers_at(False)(float("nan"))
