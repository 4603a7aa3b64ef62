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


def test_swept_index_keeps_the_fingers_answer_at_every_opening():
    """The jaw bisection's predicate on the object spheres the fingers can reach over a span of
    openings (``_fingers_free(..., span=...)``) answers as the full index does, at every opening
    of the span and outside it, for external and internal grasps; and it scans fewer spheres."""
    from cell.builtin import make_mug_mesh
    from cell.collision.planner import CollisionScene, _fingers_free, _swept_index
    from cell.model.object import ObjectModel

    configs = load_all(CELL_YAML)
    model = ObjectModel.from_trimesh(make_mug_mesh(), "builtin_mug", configs.planner.object_sampling,
                                     source="cell.builtin")
    scene = CollisionScene(model, configs.gripper, configs.collision)
    rng = np.random.default_rng(5)
    pts, nrm = model.points, model.normals
    changes = smaller = 0
    for k in range(40):
        internal = k % 4 == 3
        i = rng.integers(len(pts))
        # gripper z against the surface normal, closing axis (y) tangent-ish, near the surface
        z = -nrm[i] + rng.normal(0, 0.3, 3)
        z /= np.linalg.norm(z)
        y = np.cross(z, rng.normal(size=3))
        y /= np.linalg.norm(y)
        g2o = make_transform(np.column_stack([np.cross(y, z), y, z]), pts[i] + rng.normal(0, 0.01, 3))
        lo_lim, hi_lim = scene.gripper.opening_range(internal)
        a, b = np.sort(rng.uniform(lo_lim, hi_lim, 2))
        full = _fingers_free(scene, g2o, internal)
        swept = _fingers_free(scene, g2o, internal, span=(b, a))
        answers = [full(o) for o in np.linspace(lo_lim, hi_lim, 25)] + [full(a), full(b)]
        assert [swept(o) for o in np.linspace(lo_lim, hi_lim, 25)] + [swept(a), swept(b)] == answers
        changes += len(set(answers)) > 1
        smaller += len(_swept_index(scene, g2o, internal, ("finger1", "finger2"), (a, b)).xs) < len(scene.index.xs)
    assert changes >= 5 and smaller >= 30  # contact changes along the span; the subset is smaller


def test_model_queries_run_on_one_thread_in_every_calling_thread():
    """The model's KD-tree (pykdtree, OpenMP) is built in one thread (the service's start-up
    worker) and queried in another (the executor): OpenMP's thread count is per thread, so the
    querying thread must be held to one too, else each query runs a parallel region whose worker
    spins beside the executor. The answers are those of the tree queried from its own thread."""
    import os
    import threading

    from cell.builtin import make_mug_mesh
    from cell.model.object import ObjectModel

    if (os.cpu_count() or 1) < 2 or os.environ.get("OMP_NUM_THREADS") == "1":
        pytest.skip("OpenMP's default is one thread here: nothing to hold")
    model = ObjectModel.from_trimesh(make_mug_mesh(), "builtin_mug", load_all(CELL_YAML).planner.object_sampling,
                                     source="cell.builtin")
    rng = np.random.default_rng(6)
    q = rng.uniform(-0.06, 0.06, (200, 3))
    want = model.query(q)  # builds the tree in this thread
    seen = {}

    def other():
        tree = model._fast_tree
        seen["before"] = tree.threads()  # a new thread starts at OpenMP's default
        seen["answer"] = model.query(q)
        seen["after"] = tree.threads()

    t = threading.Thread(target=other)
    t.start()
    t.join()
    assert seen["before"] >= 2
    assert seen["after"] == 1
    assert np.array_equal(seen["answer"][0], want[0]) and np.array_equal(seen["answer"][1], want[1])
