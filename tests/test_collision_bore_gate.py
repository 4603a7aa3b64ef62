"""The planner's bore gate for internal grasps (``collision.yaml`` ``internal.refuse_tight_bore``,
``BoreTooTight``): the bore fitted to the wall region, the closed finger pair's need in the
collision model, and the refusal before the loop (docs/collision.md, session 21)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from cell.bench.escape import hole_frame, hole_region, random_pose
from cell.collision import BoreTooTight
from cell.collision.parametric import _hole, pipe
from cell.collision.planner import CollisionScene, bore_entry, fit_bore, floor_under, plan_collision_free
from cell.config import CELL_YAML
from cell.configs import load_all
from cell.grasp.skill import Skill
from cell.model.object import ObjectModel


@pytest.fixture(scope="module")
def configs():
    return load_all(CELL_YAML)


@pytest.mark.parametrize("arc_deg", [360.0, 90.0])
def test_fit_bore_recovers_the_diameter_of_a_tilted_wall(arc_deg):
    """Points on a 30.4 mm cylinder about a tilted axis (the whole wall, or a 90° arc of it, as
    a region painted on one side), with the axis as approach: the fitted diameter is the
    cylinder's, wherever the centre is."""
    rng = np.random.default_rng(3)
    a = np.array([0.2, -0.3, 0.93])
    a /= np.linalg.norm(a)
    u = np.cross(a, [1.0, 0.0, 0.0])
    u /= np.linalg.norm(u)
    v = np.cross(a, u)
    th = rng.uniform(0.0, np.radians(arc_deg), 400)
    s = rng.uniform(-0.01, 0.01, 400)
    centre = np.array([0.031, -0.012, 0.2])
    pts = centre + 0.0152 * (np.cos(th)[:, None] * u + np.sin(th)[:, None] * v) + s[:, None] * a
    d, rms = fit_bore(pts, a)
    assert d == pytest.approx(0.0304, abs=1e-9)
    assert rms < 1e-9


def _pipe_scene(configs, inner):
    sampling = configs.planner.object_sampling
    obj = ObjectModel.from_trimesh(pipe(inner=inner, outer=inner + 0.010), f"pipe_{inner * 1e3:.1f}", sampling)
    hole = _hole(inner, 0.080, 0.080)
    a, mouth, diam, usable = hole_frame(obj, hole)
    idx = hole_region(obj, a, mouth, diam, usable)
    scene = CollisionScene(obj, configs.gripper, configs.collision,
                           floor_under(obj, a, configs.collision.floor.clearance))
    return scene, obj, a, mouth, diam, usable, idx


def test_needed_diameter_is_the_closed_pairs_sphere_reach_plus_the_protrusion(configs):
    """The model's entry diameter comes from the gripper's spheres, not a constant: twice the
    closed pair's farthest finger sphere from the axis plus the object spheres' protrusion; it
    lies above the true closed pair's cross-section (the spheres protrude past the fingers'
    rounded faces less than the wall's spheres protrude into the bore)."""
    scene, *_ , idx = _pipe_scene(configs, 0.036)
    e = bore_entry(scene, idx, np.array([0.0, 0.0, -1.0]))
    lo = configs.gripper.opening_range(True)[0]
    f = scene.gripper_model.at(lo, True, parts=("finger1", "finger2"))
    reach = (np.hypot(f.centers[:, 0], f.centers[:, 1]) + f.radii).max()
    assert e.needed_m == pytest.approx(2 * (reach + configs.collision.decomposition.protrusion), abs=1e-12)
    assert configs.gripper.entry_diameter < e.needed_m
    assert e.ok and e.diameter_m == pytest.approx(0.036, abs=2e-4)


def test_a_bore_the_closed_pair_cannot_enter_in_the_model_is_refused_by_name(configs):
    """A pipe 1 mm narrower than the model's entry diameter (but wider than the real closed
    pair): the planner refuses it before the loop with ``bore_too_tight`` and the numbers; with
    the gate off the same request is planned (and escapes out of the bore); 1.5 mm wider than
    the need, the gate admits it."""
    base, *_ = _pipe_scene(configs, 0.036)
    need = bore_entry(base, _pipe_scene(configs, 0.036)[-1], np.array([0.0, 0.0, -1.0])).needed_m
    assert configs.gripper.entry_diameter < need - 0.001
    scene, obj, a, mouth, diam, usable, idx = _pipe_scene(configs, round(need - 0.001, 4))
    skill = Skill.from_region(obj, idx, -a, internal=True)
    pose = random_pose(np.random.default_rng(0), a, mouth, diam, min(configs.collision.internal.depth, usable),
                       np.radians(15), 0.25 * diam)
    lo = configs.gripper.opening_range(True)[0]
    with pytest.raises(BoreTooTight) as err:
        plan_collision_free(scene, configs.planner, pose, lo, internal=True, avoid=True, strict=False, skill=skill)
    assert err.value.code == "bore_too_tight"
    assert err.value.detail["clearance_per_side_mm"] == pytest.approx(-0.5, abs=0.1)
    assert not err.value.detail["ok"]
    # the gate is the planner's, behind its key: off, the same request runs the loop
    scene.cfg = replace(configs.collision, internal=replace(configs.collision.internal, refuse_tight_bore=False))
    sg = plan_collision_free(scene, configs.planner, pose, lo, internal=True, avoid=True, strict=False, skill=skill)
    assert sg.escapes and all(e.length > 0.01 for e in sg.escapes)  # every escape leaves the bore
    # ... and an entry clearance asks for more: a bore wide enough for the model is refused
    wide, obj2, a2, *_r, idx2 = _pipe_scene(configs, round(need + 0.0015, 4))
    assert bore_entry(wide, idx2, -a2).ok
    wide.cfg = replace(configs.collision, internal=replace(configs.collision.internal, entry_clearance=0.001))
    assert not bore_entry(wide, idx2, -a2).ok
