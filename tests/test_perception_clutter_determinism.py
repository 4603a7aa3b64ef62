"""Clutter localisation, issue 16 session 17: the same frame gives the same answer every run.

open3d's threaded ``segment_plane`` (the support plane) and ``registration_icp`` (the refinement)
were not reproducible with two threads; the support plane is now our own seeded RANSAC
(:func:`fit_support_plane`) and the refinement the compiled single-threaded ICP of the localise
stage's fast path (:mod:`cell.perception.fast_icp`)."""

import numpy as np

from clutter_helpers import cfgs, clutter_part as _part  # noqa: F401  (cfgs is a fixture)


def _cloud(seed, cfgs):
    from drivers.camera.base import deproject_depth

    from cell.perception.clutter import generate_scene

    scene = generate_scene(seed, cfgs[0])
    f = cfgs[1].features
    pts, _ = deproject_depth(np.asarray(scene.frame.depth, float), scene.frame.intrinsics, stride=f.pixel_stride,
                             z_min=f.z_min_m, z_max=f.z_max_m)
    return scene, pts


def test_the_support_plane_is_the_same_every_run_and_fits_the_table(cfgs):
    """Six fits of one frame's plane are bit-identical (open3d's ``segment_plane`` at its default
    two threads gave six different planes on this frame, seed 1001), whatever the thread count of
    open3d; and the plane is the table's: its normal within 0.5° of the scene's true table normal
    and nearly every table point within the RANSAC distance."""
    import open3d as o3d

    from cell.perception.scene_match import _support_plane

    scene, pts = _cloud(1001, cfgs)
    f = cfgs[1].features
    planes = [_support_plane(pts, f) for _ in range(3)]
    threads = o3d.utility.get_max_threads()
    try:
        o3d.utility.set_max_threads(1)
        planes += [_support_plane(pts, f) for _ in range(3)]
    finally:
        o3d.utility.set_max_threads(threads)
    n0, d0 = planes[0]
    for n, d in planes[1:]:
        assert np.array_equal(n, n0) and d == d0
    # the table top is z = 0 of the base frame: its normal in the camera frame is base2camera's z axis
    up = scene.camera2base[2, :3]
    assert np.degrees(np.arccos(abs(float(up @ n0)))) < 0.5
    assert d0 > 0 and abs(np.linalg.norm(n0) - 1) < 1e-12
    near = np.abs(pts @ n0 + d0) < f.plane_distance_m
    assert near.mean() >= f.plane_min_share


def test_fit_support_plane_recovers_a_noisy_plane_under_clutter():
    """A plane with 2 mm noise under a box of points (40 % of the cloud): the fitted normal is the
    plane's within 0.3°, its offset within 1 mm, the sign towards the origin, and the same seed
    gives the same plane; too few plane points (under min_share) give None."""
    from cell.perception.scene_match import fit_support_plane

    rng = np.random.default_rng(3)
    n_true = np.array([0.0, -0.6, -0.8])
    u, v = np.array([1.0, 0.0, 0.0]), np.cross(n_true, [1.0, 0.0, 0.0])
    ab = rng.uniform(-0.3, 0.3, (3000, 2))
    table = 0.7 * -n_true + ab[:, :1] * u + ab[:, 1:] * v + rng.normal(0, 0.002, (3000, 1)) * n_true
    box = rng.uniform([-0.1, -0.1, 0.5], [0.1, 0.1, 0.6], (2000, 3))
    pts = np.vstack([table, box])[rng.permutation(5000)]
    a = fit_support_plane(pts, 0.006, 300, 0.25, 0)
    b = fit_support_plane(pts, 0.006, 300, 0.25, 0)
    assert np.array_equal(a[0], b[0]) and a[1] == b[1]
    n, d = a
    assert np.degrees(np.arccos(abs(float(n @ n_true)))) < 0.3
    assert n @ n_true > 0 and abs(d - 0.7) < 1e-3  # the origin (camera) on the positive side
    assert fit_support_plane(pts, 0.006, 300, 0.7, 0) is None


def test_a_localisation_in_clutter_is_the_same_every_run(cfgs):
    """Two localisations of the same part in the same frame give the same refined detections to
    the bit: poses, confidences, ICP fitness (with open3d's threaded plane fit and ICP the three
    first asks of seed 1001 each differed between two calls, session 17)."""
    from cell.bench.clutter import _targets
    from cell.perception.clutter import generate_scene
    from cell.perception.scene_match import localise_in_clutter

    scene = generate_scene(1001, cfgs[0])
    o = _targets(scene, cfgs[0].bench)[0]
    tpl = _part(o.name, cfgs[1])
    runs = []
    for _ in range(2):
        dbg: dict = {}
        res = localise_in_clutter(scene.frame, tpl, cfgs[1], debug=dbg)
        runs.append((res, dbg["detections"]))
    (ra, da), (rb, db) = runs
    assert np.array_equal(ra.object2camera, rb.object2camera) and ra.best.confidence == rb.best.confidence
    assert len(da) == len(db) >= 1
    for x, y in zip(da, db):
        assert np.array_equal(x.object2camera, y.object2camera)
        assert (x.confidence, x.fitness, x.rmse_m, x.n_points) == (y.confidence, y.fitness, y.rmse_m, y.n_points)
    # and the answer is the part's pose (ADD < 0.1 d), as open3d's ICP found it
    from cell.perception.scene_match import _pose_distance

    assert _pose_distance(tpl, ra.object2camera, o.object2camera, tpl.equivalents) < 0.1 * tpl.diameter


def _ask(seed, name, cfgs):
    from cell.bench.clutter import _targets
    from cell.perception.clutter import generate_scene

    scene = generate_scene(seed, cfgs[0])
    o = next(t for t in _targets(scene, cfgs[0].bench) if t.name == name)
    return scene, o, _part(name, cfgs[1])


def test_the_operating_point_answers_a_right_pose_just_above_it_and_refuses_a_wrong_one_below(cfgs):
    """Session 17's min_confidence (0.62, chosen on the tuning seeds 1000-1023 replayed with this
    reproducible code): T-LESS 19 of tuning seed 1001, 60 % hidden, is found at 0.02 d with
    confidence 0.63 (refused under session 15-16's 0.65), and T-LESS 19 of seed 1007, whose best
    refined pose is 0.4 d off at 0.59, is still refused (``not_found``)."""
    import pytest

    from cell.perception.errors import PartNotFound
    from cell.perception.scene_match import _pose_distance, localise_in_clutter

    dc = cfgs[1].decision
    scene, o, tpl = _ask(1001, "tless/tless_obj_19", cfgs)
    res = localise_in_clutter(scene.frame, tpl, cfgs[1])
    assert _pose_distance(tpl, res.object2camera, o.object2camera, tpl.equivalents) < 0.1 * tpl.diameter
    assert dc.min_confidence <= res.best.confidence < 0.65
    scene, o, tpl = _ask(1007, "tless/tless_obj_19", cfgs)
    dbg: dict = {}
    with pytest.raises(PartNotFound, match="not found"):
        localise_in_clutter(scene.frame, tpl, cfgs[1], debug=dbg)
    best = dbg["detections"][0]
    assert _pose_distance(tpl, best.object2camera, o.object2camera, tpl.equivalents) > 0.1 * tpl.diameter
    assert 0.55 <= best.confidence < dc.min_confidence
