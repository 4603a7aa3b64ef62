"""The service's per-job compute kernels give the answers of the code they replaced (issue 14,
service speed): the arm-path check's bound on the held part against the palm and flange, in one
compiled call, is the smallest box gap of the per-pair loop it replaced."""

from __future__ import annotations

import numpy as np
import pytest

from cell.config import CELL_YAML
from cell.configs import load_all
from cell.transforms import make_transform, rotation_from_rotvec


@pytest.fixture(scope="module")
def bar_sim():
    import trimesh

    from cell.model.object import ObjectModel
    from cell.physics.pick import PhysicsPicker

    mesh = trimesh.creation.box((0.300, 0.030, 0.030))
    mesh.apply_translation([0.0, 0.0, 0.015])
    model = ObjectModel.from_trimesh(mesh, "bar", load_all(CELL_YAML).planner.object_sampling)
    return PhysicsPicker("bar", mesh, model, -0.33, load_all(CELL_YAML)).sim


def test_rigid_bound_is_the_per_pair_loops_smallest_gap(bar_sim):
    from cell.physics.pathcheck import _rigid_worst, _screen_model, box_gap

    sim = bar_sim
    sc = _screen_model(sim)
    k = sc["kernel"]
    assert len(k["rigid"]) > 0 and len(sim._part) > 0
    rng = np.random.default_rng(4)
    for _ in range(50):
        o2tcp = make_transform(rotation_from_rotvec(rng.normal(size=3)), rng.uniform(-0.05, 0.05, 3))
        want = np.inf
        for g in sorted(sim._part):
            _, c_, r_, h_ = sc["local"][g]
            for rc, rr, rh in k["rigid_local"]:
                want = min(want, float(box_gap(rc, rr, rh, o2tcp[:3, :3] @ c_ + o2tcp[:3, 3], o2tcp[:3, :3] @ r_, h_)))
        got = _rigid_worst(o2tcp, *k["part_boxes"], *k["rigid_boxes"])
        assert got == pytest.approx(want, abs=1e-12)
