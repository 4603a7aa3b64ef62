"""Resampling within the contact region (``cell.collision.planner.resample_starts``) and the
Fig. 1 loop's restart from those starts when its first pass ends without force closure."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import trimesh

from cell.collision import load_collision_config
from cell.config import load_dataclass
from cell.model.gripper import load_gripper
from cell.model.object import ObjectModel, ObjectSamplingConfig

SAMPLING = replace(load_dataclass(ObjectSamplingConfig, "planner.yaml", "object_sampling"),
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


def test_resample_starts_stay_within_the_region(bar):
    """Turns about the approach are kept only while both pads' footprints cover region points:
    with the x faces painted, the start closing along y (pads over the bar's ends, far from the
    paint) and its 10-degree turn are dropped, the 90-degree turn (pads on the paint) is kept;
    a method without a region (the whole object) keeps every turn, up to the budget."""
    from cell.collision.planner import resample_starts

    g = load_gripper()
    rcfg = replace(load_collision_config().loop.resample, spins_deg=(0.0, 10.0, 90.0), max_starts=8)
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
    from cell.collision.planner import CollisionScene, floor_under, plan_collision_free
    from cell.grasp.isf import load_planner_config
    from cell.grasp.skill import Skill

    g = load_gripper()
    ccfg = load_collision_config()
    ccfg = replace(ccfg, decomposition=replace(ccfg.decomposition, cache_dir="", coverage_samples=4000))
    region = _side_patch(bar)
    skill = Skill.from_region(bar, region, [0.0, 0.0, -1.0], closing_axis=[0.0, 1.0, 0.0])
    scene = CollisionScene(bar, g, ccfg, floor_under(bar, np.array([0.0, 0.0, 1.0]), ccfg.floor.clearance))
    pc = load_planner_config()
    start = _start(z=0.0)

    off = replace(ccfg, loop=replace(ccfg.loop, resample=replace(ccfg.loop.resample, max_starts=0)))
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
