"""Resampling within the contact region (``cell.collision.planner.resample_starts``), the
Fig. 1 loop's restart from those starts when its first pass ends without force closure, and
the bounded, flagged region fallback (``loop.region_fallback``) when nothing on the region works."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import trimesh
from cell.model.object import ObjectModel
from cell.config import CELL_YAML
from cell.configs import load_all

SAMPLING = replace(load_all(CELL_YAML).planner.object_sampling,
                   spacing=0.002, max_points=20000, seed=0)

# Gripper frame of a top grasp: approach straight down (object -z), closing axis along object y.
TOP_ALONG_Y = np.column_stack([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])


@pytest.fixture(scope="module")
def bar():
    """A 30 x 160 x 30 mm bar (x, y, z): 160 mm along y is more than the 140 mm stroke."""
    return ObjectModel.from_trimesh(trimesh.creation.box((0.03, 0.16, 0.03)), "bar", SAMPLING)


def _side_patch(obj: ObjectModel) -> np.ndarray:
    """The region an operator paints for this bar: both 30 mm-apart x faces near the middle."""
    p, n = obj.points, obj.normals
    return np.flatnonzero((np.abs(n[:, 0]) > 0.9) & (np.abs(p[:, 1]) < 0.015) & (np.abs(p[:, 2]) < 0.012))


def _start(z: float = 0.0) -> np.ndarray:
    pose = np.eye(4)
    pose[:3, :3] = TOP_ALONG_Y
    pose[:3, 3] = [0.0, 0.0, z]
    return pose


def _bar_setup(bar: ObjectModel, region: np.ndarray):
    """Gripper, collision config (no cache), planner config, a skill demonstrating ``region``
    from straight above with the closing axis along the bar, and the scene on the floor under it."""
    from cell.collision.planner import CollisionScene, floor_under
    from cell.grasp.skill import Skill

    g = load_all(CELL_YAML).gripper
    ccfg = load_all(CELL_YAML).collision
    ccfg = replace(ccfg, decomposition=replace(ccfg.decomposition, cache_dir="", coverage_samples=4000))
    skill = Skill.from_region(bar, region, [0.0, 0.0, -1.0], closing_axis=[0.0, 1.0, 0.0])
    scene = CollisionScene(bar, g, ccfg, floor_under(bar, np.array([0.0, 0.0, 1.0]), ccfg.floor.clearance))
    return g, ccfg, load_all(CELL_YAML).planner, skill, scene


def test_resample_starts_stay_within_the_region(bar):
    """Turns about the approach are kept only while both pads' footprints cover region points:
    with the x faces painted, the start closing along y (pads over the bar's ends, far from the
    paint) and its 10-degree turn are dropped, the 90-degree turn (pads on the paint) is kept;
    a method without a region (the whole object) keeps every turn, up to the budget."""
    from cell.collision.planner import resample_starts

    g = load_all(CELL_YAML).gripper
    rcfg = replace(load_all(CELL_YAML).collision.loop.resample, spins_deg=(0.0, 10.0, 90.0), max_starts=8)
    region = _side_patch(bar)
    kept = resample_starts(bar, g, _start(), region, rcfg)
    assert [s for _, s in kept] == [90.0]
    pose = kept[0][0]
    assert abs(pose[:3, 1] @ [1.0, 0.0, 0.0]) > 0.999          # closing axis onto the painted faces
    assert np.allclose(pose[:3, 2], [0.0, 0.0, -1.0])          # the approach is kept
    assert np.allclose(pose[:3, 3], 0.0)                       # and the grasp point
    everywhere = resample_starts(bar, g, _start(), None, rcfg)
    assert [s for _, s in everywhere] == [0.0, 10.0, 90.0]
    assert len(resample_starts(bar, g, _start(), None, replace(rcfg, max_starts=2))) == 2


def test_loop_restarts_within_the_region_when_the_first_pass_has_no_force_closure(bar):
    """The demonstration gives the x faces but a closing axis along the bar (160 mm, wider than
    the stroke): the first pass cannot close on it. Without resampling the loop ends without
    force closure; with it, the restart turned onto the painted faces ends collision-free, in
    force closure, pads on the x faces, approach unchanged."""
    from cell.collision.planner import plan_collision_free

    g, ccfg, pc, skill, scene = _bar_setup(bar, _side_patch(bar))
    start = _start(z=0.0)

    off = replace(ccfg, loop=replace(ccfg.loop, resample=replace(ccfg.loop.resample, max_starts=0),
                                     region_fallback=replace(ccfg.loop.region_fallback, enabled=False)))
    scene.cfg = off
    first = plan_collision_free(scene, pc, start, g.d_max, skill=skill, strict=False)
    assert first.resampled == 0
    assert not (first.collision_free and first.force_closure.force_closure)

    scene.cfg = ccfg
    sg = plan_collision_free(scene, pc, start, g.d_max, skill=skill, strict=False)
    assert sg.resampled >= 1
    assert sg.collision_free and sg.force_closure.force_closure
    pose = sg.grasp.gripper2object
    assert abs(pose[:3, 1] @ [1.0, 0.0, 0.0]) > np.cos(np.radians(15))   # closing across the painted faces
    assert pose[:3, 2] @ [0.0, 0.0, -1.0] > np.cos(np.radians(10))       # still from above
    rec = sg.record(g)
    assert rec["resampled_starts"] == sg.resampled and rec["resample_spin_deg"] == sg.resample_spin_deg
    assert not sg.region_fallback and rec["region_fallback"] is False      # found on the region itself
    assert sg.off_region_m is not None and sg.off_region_m < 0.005


def _end_faces(obj: ObjectModel) -> np.ndarray:
    """A region no parallel jaw can close on: the bar's two y end faces, 160 mm apart (stroke 140)."""
    return np.flatnonzero(np.abs(obj.normals[:, 1]) > 0.9)


def test_region_fallback_is_bounded_and_flagged(bar):
    """Region = the bar's end faces, wider apart than the stroke: nothing on the region is a
    force-closed grasp. The fallback (pads matched to the whole bar, same approach) finds the
    grasp across the x faces at the middle, about 80 mm from the end faces: rejected under the
    30 mm default bound (the plan keeps its failure), accepted and flagged under a 0.2 m bound."""
    from cell.collision.planner import plan_collision_free

    g, ccfg, pc, skill, scene = _bar_setup(bar, _end_faces(bar))
    start = _start(z=0.0)

    assert ccfg.loop.region_fallback.enabled and ccfg.loop.region_fallback.max_off_region_m == pytest.approx(0.03)
    strict = plan_collision_free(scene, pc, start, g.d_max, skill=skill, strict=False)
    assert not (strict.collision_free and strict.force_closure.force_closure)
    assert not strict.region_fallback and strict.reason != "ok"

    wide = replace(ccfg, loop=replace(ccfg.loop, region_fallback=replace(ccfg.loop.region_fallback,
                                                                         max_off_region_m=0.2)))
    scene.cfg = wide
    sg = plan_collision_free(scene, pc, start, g.d_max, skill=skill, strict=False)
    assert sg.collision_free and sg.force_closure.force_closure and sg.region_fallback
    pose = sg.grasp.gripper2object
    assert abs(pose[:3, 1] @ [1.0, 0.0, 0.0]) > np.cos(np.radians(15))   # across the x faces
    assert pose[:3, 2] @ [0.0, 0.0, -1.0] > np.cos(np.radians(10))       # the demonstrated approach
    assert 0.06 < sg.off_region_m < 0.1                                    # ~80 mm off the end faces
    rec = sg.record(g)
    assert rec["region_fallback"] is True and rec["off_region_m"] == pytest.approx(sg.off_region_m)
    assert rec["time_s"] == sg.time_s and sg.time_s > 0.0


def test_region_fallback_on_a_real_tless_demonstration(shared_data):
    """T-LESS obj_10 with operator demonstration 1 (the support plane under the part, normal to
    the demonstrated approach, as in ``cell bench ablation``): every fit on the painted strokes
    ends with a pad off the part, so without the fallback there is no force-closed grasp; with
    it the grasp is collision-free, force-closed, flagged, within 30 mm of the strokes and still
    along the demonstrated approach."""
    from cell.collision.planner import CollisionScene, floor_under, plan_collision_free
    from cell.grasp.demos import load_demo
    from cell.grasp.isf import initial_opening, initial_pose_from_skill
    from cell.model.object import load_object

    obj = load_object(shared_data / "objects" / "tless" / "tless_obj_10.ply", load_all(CELL_YAML).planner.object_sampling)
    g = load_all(CELL_YAML).gripper
    pc = load_all(CELL_YAML).planner
    ccfg = load_all(CELL_YAML).collision
    demo = Path(__file__).parent / "data" / "demos" / "tless" / "tless_obj_10_op1.json"
    skill = load_demo(demo).skill(obj, g.d1, g.d2)
    init = initial_pose_from_skill(obj, skill)
    opening = initial_opening(obj, g, skill, init, pc)
    scene = CollisionScene(obj, g, ccfg, floor_under(obj, -skill.approach, ccfg.floor.clearance))

    off = replace(ccfg, loop=replace(ccfg.loop, region_fallback=replace(ccfg.loop.region_fallback, enabled=False)))
    scene.cfg = off
    strict = plan_collision_free(scene, pc, init, opening, skill=skill, strict=False)
    assert not (strict.collision_free and strict.force_closure.force_closure)

    scene.cfg = ccfg
    sg = plan_collision_free(scene, pc, init, opening, skill=skill, strict=False)
    assert sg.collision_free and sg.force_closure.force_closure and sg.region_fallback
    assert sg.off_region_m <= ccfg.loop.region_fallback.max_off_region_m
    assert sg.grasp.gripper2object[:3, 2] @ skill.approach > np.cos(np.radians(10))


def test_loop_stops_within_one_round_when_check_raises(bar):
    """The ``check`` callback (the service's cancel/abort test) runs before every re-plan: the
    bar's end-face region needs dozens of re-plans before it fails, and a check that raises on
    its third call stops the loop there, with the caller's exception."""
    from cell.collision.planner import plan_collision_free

    g, ccfg, pc, skill, scene = _bar_setup(bar, _end_faces(bar))
    calls = []

    class Stop(Exception):
        pass

    def check():
        calls.append(1)
        if len(calls) == 3:
            raise Stop()

    with pytest.raises(Stop):
        plan_collision_free(scene, pc, _start(z=0.0), g.d_max, skill=skill, strict=False, check=check)
    assert len(calls) == 3
    counted = []
    plan_collision_free(scene, pc, _start(z=0.0), g.d_max, skill=skill, strict=False,
                        check=lambda: counted.append(1))
    assert len(counted) > 10        # without a stop the same plan runs many more rounds


def test_off_region_distance_is_the_farther_pad_centres_nearest_region_point():
    """``off_region_distance`` (a direct scan of the region) = the larger of the two pad centres'
    nearest-region-point distances, as a KD-tree query gives it; 0 with both centres on samples."""
    from types import SimpleNamespace

    import numpy as np
    from scipy.spatial import cKDTree

    from cell.collision.planner import off_region_distance

    rng = np.random.default_rng(2)
    obj = SimpleNamespace(points=rng.uniform(-0.05, 0.05, (4000, 3)))
    for _ in range(20):
        region = rng.choice(4000, size=int(rng.integers(1, 800)), replace=False)
        centres = rng.uniform(-0.06, 0.06, (2, 3))
        grasp = SimpleNamespace(pads=lambda g, c=centres: [{"center": c[0]}, {"center": c[1]}])
        want = float(cKDTree(obj.points[region]).query(centres)[0].max())
        assert off_region_distance(obj, None, grasp, region) == pytest.approx(want, abs=1e-15)
    on = SimpleNamespace(pads=lambda g: [{"center": obj.points[region[0]]}, {"center": obj.points[region[-1]]}])
    assert off_region_distance(obj, None, on, region) == 0.0


def test_off_region_distance_scan_is_numpys_to_the_bit():
    """The compiled region scan gives the numpy formula's value exactly (the same squared
    distances; the root of the smallest), on random regions and on the index forms the planner
    passes (int64, int32 and a plain list); an empty region still raises as numpy's min does."""
    from types import SimpleNamespace

    from cell.collision.planner import off_region_distance

    rng = np.random.default_rng(5)
    obj = SimpleNamespace(points=rng.uniform(-0.05, 0.05, (3000, 3)))
    for i in range(200):
        region = rng.choice(3000, size=int(rng.integers(1, 600)), replace=False)
        centres = rng.uniform(-0.06, 0.06, (2, 3))
        grasp = SimpleNamespace(pads=lambda g, c=centres: [{"center": c[0]}, {"center": c[1]}])
        diff = obj.points[region][None, :, :] - centres[:, None, :]
        want = float(np.sqrt(np.einsum("ijk,ijk->ij", diff, diff)).min(axis=1).max())
        form = (region, region.astype(np.int32), list(region))[i % 3]
        assert off_region_distance(obj, None, grasp, form) == want
    with pytest.raises(ValueError):
        off_region_distance(obj, None, grasp, np.array([], np.int64))
