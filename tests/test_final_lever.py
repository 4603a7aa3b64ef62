"""The final grasp's lever about the part's centre of mass (issue 13, session 21;
``config/cell.yaml`` ``grasp.final_lever``, :func:`cell.grasp.variants.final_lever_shift`,
``PipelineCell._lever_checked``).

The slide toward the centre of mass of ``approach_tilt.mass_shift`` is decided at the
demonstrated grasp point, before the fit and the escape; these tests pin the check made on the
grasp the pipeline's escape stage returns: gravity's torque against the pads' torsional friction.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from cell.config import CELL_YAML
from cell.configs import load_all
from cell.transforms import make_transform

from physics_helpers import BOX_AT, TABLE_Z, builtin_box


@pytest.fixture(scope="module")
def configs():
    return load_all(CELL_YAML)


@pytest.fixture(scope="module")
def box(configs):
    return builtin_box(configs)


def _pinch_at(x_m: float) -> np.ndarray:
    """A gripper2object (4, 4) pinching the built-in box across its 45 mm faces (closing axis =
    object y) from straight above, its pads' width along the box's x, pad midpoint at ``x_m``."""
    rot = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])  # x, y, z = approach down
    return make_transform(rot, [x_m, 0.0, 0.06])


def test_the_bound_is_the_torsion_capacity_over_the_weight(configs, box):
    """``lever_bound_m`` = 2 mu F r / (safety m g), m = density x the watertight mesh's volume:
    doubling the density or the safety factor halves it, doubling the grip force doubles it."""
    from cell.grasp.variants import lever_bound_m, part_volume_m3

    mesh, model = box
    cfg = configs.cell.grasp.final_lever
    mu, force = configs.collision.force_closure.mu, configs.physics.gripper.grip_force
    assert part_volume_m3(model) == pytest.approx(0.060 * 0.045 * 0.080, rel=1e-6)
    m = cfg.density_kg_m3 * 0.060 * 0.045 * 0.080
    want = 2 * mu * force * cfg.torsion_lever_m / (cfg.safety_factor * m * 9.81)
    b = lever_bound_m(model, cfg, mu, force)
    assert b == pytest.approx(want, rel=1e-6)
    assert lever_bound_m(model, dataclasses.replace(cfg, density_kg_m3=2 * cfg.density_kg_m3), mu, force) == pytest.approx(b / 2)
    assert lever_bound_m(model, dataclasses.replace(cfg, safety_factor=2 * cfg.safety_factor), mu, force) == pytest.approx(b / 2)
    assert lever_bound_m(model, cfg, mu, 2 * force) == pytest.approx(2 * b)


def test_a_pinch_near_the_end_is_slid_one_near_the_centre_is_not(configs, box):
    """With the bound at ~6 mm (a dense box, 8000 kg/m^3): a pinch 22 mm from the centre of mass
    along the pads' width is slid along x toward it, within the region's extent less the margin;
    one 2 mm off and an internal grasp are left where they are; so is the 22 mm pinch of the box
    at the default density (216 g: its torque within the pads' torsion)."""
    from cell.grasp.skill import Skill, region_indices
    from cell.grasp.variants import final_lever_m, final_lever_shift, lever_bound_m, mass_centre

    _, model = box
    cfg = dataclasses.replace(configs.cell.grasp.final_lever, density_kg_m3=8000.0)
    mu, force = configs.collision.force_closure.mu, configs.physics.gripper.grip_force
    margin = configs.cell.grasp.approach_tilt.mass_shift.region_margin_m
    bound = lever_bound_m(model, cfg, mu, force)
    assert 0.004 < bound < 0.008
    com = mass_centre(model)
    region = region_indices(model, [0.0, 0.0, 0.06], 0.04)
    sk = Skill.from_region(model, region, [0.0, 0.0, -1.0], closing_axis=[0.0, 1.0, 0.0])
    end = _pinch_at(0.022)
    shift, d = final_lever_shift(model, sk, end, bound, margin)
    assert d == pytest.approx(final_lever_m(model, end)) and d == pytest.approx(com[0] - 0.022, abs=1e-3)
    assert abs(d) > bound
    assert abs(shift[1]) < 1e-12 and abs(shift[2]) < 1e-12  # along the pads' width only
    assert shift[0] * d > 0 and abs(shift[0]) <= abs(d) + 1e-12  # toward the centre, not past it
    e = (model.points[region] - (end[:3, 3] + shift)) @ end[:3, 0]
    assert e.min() <= -margin + 1e-9 and e.max() >= margin - 1e-9
    mid = _pinch_at(com[0] + 0.002)
    s_mid, d_mid = final_lever_shift(model, sk, mid, bound, margin)
    assert abs(d_mid) < bound and not np.any(s_mid)
    s_int, _ = final_lever_shift(model, dataclasses.replace(sk, internal=True), end, bound, margin)
    assert not np.any(s_int)
    # the default part density (1000 kg/m^3): this 216 g box holds the 22 mm lever
    s_light, _ = final_lever_shift(model, sk, end, lever_bound_m(model, configs.cell.grasp.final_lever, mu, force), margin)
    assert not np.any(s_light)


def _plan(configs, box, centre_x: float, lever):
    from cell.physics.pick import PhysicsPicker, _ctx

    mesh, model = box
    grasp_cfg = configs.cell.grasp
    tilt = grasp_cfg.approach_tilt
    # the slide before the fit off: the final check alone decides where the pads go
    grasp_cfg = dataclasses.replace(grasp_cfg, final_lever=lever, approach_tilt=dataclasses.replace(
        tilt, mass_shift=dataclasses.replace(tilt.mass_shift, enabled=False)))
    cfgs = dataclasses.replace(configs, cell=dataclasses.replace(configs.cell, grasp=grasp_cfg))
    picker = PhysicsPicker("builtin_box", mesh, model, TABLE_Z, cfgs)
    demo = {"kind": "contact", "object": "builtin_box", "id": f"at-{centre_x:g}",
            "contact": {"center": [centre_x, 0.0, 0.06], "radius": 0.03},
            "approach": [0.0, 0.0, -1.0], "closing_axis": [0.0, 1.0, 0.0]}
    rec = picker.planner.cell.teach(demo, _ctx())
    grasp, _ = picker.planner.plan(BOX_AT, rec)
    return grasp


def test_the_pipeline_replans_a_final_grasp_far_off_the_centre_of_mass(configs, box):
    """Through the service's plan and escape stages (``PipelineCell``): a box demonstrated near one
    end, the bound ~6 mm (8000 kg/m^3), is re-planned nearer its centre of mass, still on the
    region and in force closure; a demo at its middle is not re-planned and its grasp is the one
    planned with the check off, to the bit."""
    from cell.grasp.variants import final_lever_m, mass_centre

    _, model = box
    lever = dataclasses.replace(configs.cell.grasp.final_lever, density_kg_m3=8000.0)
    com = mass_centre(model)
    end = _plan(configs, box, 0.022, lever)
    rec = end.extra["final_lever"]
    assert abs(rec["offset_mm"]) > rec["bound_mm"]
    assert rec["replans"] == 1
    assert abs(final_lever_m(model, end.gripper2object)) < abs(rec["offset_mm"]) / 1000.0 - 0.005
    assert end.extra["force_closure"] and not end.extra["region_fallback"]
    end_off = _plan(configs, box, 0.022, dataclasses.replace(lever, enabled=False))
    assert "final_lever" not in end_off.extra
    assert abs(final_lever_m(model, end_off.gripper2object)) == pytest.approx(abs(rec["offset_mm"]) / 1000.0)
    mid = _plan(configs, box, float(com[0]), lever)
    assert mid.extra["final_lever"]["replans"] == 0
    assert abs(mid.extra["final_lever"]["offset_mm"]) < mid.extra["final_lever"]["bound_mm"]
    mid_off = _plan(configs, box, float(com[0]), dataclasses.replace(lever, enabled=False))
    assert np.array_equal(mid.gripper2object, mid_off.gripper2object) and mid.width == mid_off.width
