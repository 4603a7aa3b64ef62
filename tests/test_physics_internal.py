"""Internal grasps in the physics cell: the ``open`` command before the fingers enter a bore
(``PickSimulator.open_half``, session 13): the fingers enter at the closed stroke end whatever
the bore; an external grasp still opens ``open_margin`` wider than planned."""

from __future__ import annotations

import pytest

from cell.config import CELL_YAML
from cell.configs import load_all

TABLE_Z = -0.33


@pytest.fixture(scope="module")
def sim():
    from cell.builtin import make_box_part_mesh
    from cell.physics.model import build_cell_model, part_spec
    from cell.physics.sim import PickSimulator

    configs = load_all(CELL_YAML)
    cfg, gripper = configs.physics, configs.gripper
    return PickSimulator(build_cell_model(cfg, gripper, TABLE_Z, part_spec("builtin_box", make_box_part_mesh(), cfg)),
                         cfg, gripper)


def test_internal_open_enters_closed_external_opens_wider(sim):
    gc = sim.cfg.gripper
    lo = sim.gripper.d_min / 2
    # internal: the closed stroke end for every bore (the ring housing's 79 mm, the pulley's 51,
    # the gear, valve and pipe); the grip spreads the fingers to the wall
    for opening in (0.0776, 0.050, 0.0327, 0.034, 0.0277):
        assert sim.open_half(opening, internal=True) == pytest.approx(lo)
    # the closed pair's farthest point is its entry radius, well inside the valve's 17 mm
    assert sim.gripper.internal_reach(lo) == pytest.approx(sim.gripper.entry_diameter / 2)
    assert sim.gripper.entry_diameter / 2 < 0.017 - 0.004
    # external grasps are unchanged: the pads open_margin wider than planned
    assert sim.open_half(0.05) == pytest.approx(0.025 + gc.open_margin / 2)


def test_internal_grasp_point_raised_to_just_past_the_pad_in_a_deep_bore_only():
    """``grasp.internal_entry`` (session 15): the water pipe's 80 mm bore, demonstrated as its
    whole wall, is gripped with the pad centre pad/2 + margin below the mouth, not at the wall's
    centroid 40 mm in; the pulley-like shallow bore of the jig (20 mm) and an external skill keep
    their grasp point."""
    import dataclasses

    import numpy as np

    from cell.bench.escape import hole_frame, hole_region
    from cell.collision.parametric import PARTS
    from cell.grasp.skill import Skill
    from cell.grasp.variants import internal_entry
    from cell.model.object import ObjectModel

    configs = load_all(CELL_YAML)
    cfg, pad = configs.cell.grasp.internal_entry, configs.gripper.config.pad.length
    assert cfg.enabled
    for name, deep in (("param_water_pipe", True), ("param_jig", False)):
        build, hole = PARTS[name]
        obj = ObjectModel.from_trimesh(build(), name, configs.planner.object_sampling)
        a, mouth, diam, usable = hole_frame(obj, hole)
        sk = Skill.from_region(obj, hole_region(obj, a, mouth, diam, usable), -a, internal=True)
        out, raised = internal_entry(obj, sk, pad, cfg)
        depth = lambda s: float((mouth - s.grasp_point) @ a)  # below the mouth along the bore
        if deep:
            assert depth(sk) > 0.035  # the wall's centroid, half the 80 mm bore in
            assert depth(out) == pytest.approx(pad / 2 + cfg.pad_margin_m, abs=1.5e-3)
            assert raised == pytest.approx(depth(sk) - depth(out))
            # only along the bore's axis; the region and the approach are the demonstration's
            off = sk.grasp_point - out.grasp_point
            assert np.linalg.norm(np.cross(off, a)) < 1e-9
            assert np.array_equal(out.contact_indices, sk.contact_indices) and np.allclose(out.approach, sk.approach)
        else:
            assert depth(sk) <= pad / 2 + cfg.pad_margin_m and raised == 0.0 and out is sk
        ext = dataclasses.replace(sk, internal=False)
        assert internal_entry(obj, ext, pad, cfg) == (ext, 0.0)
        off = dataclasses.replace(cfg, enabled=False)
        assert internal_entry(obj, sk, pad, off) == (sk, 0.0)


def test_bench_gate_refuses_a_bore_the_closed_pair_clears_by_less_than_the_entry_clearance():
    """``cell bench pick --internal``: a part whose bore the closed finger pair clears by less than
    ``bench.internal_entry_clearance_m`` per side is not benched (``demo_refused:hole_too_tight``,
    with its clearance); the others are, each with its hole to carve."""
    import dataclasses
    import types

    from cell.bench.pick import _cases

    configs = load_all(CELL_YAML)
    g = configs.gripper
    side = {"param_water_valve": (0.034 - g.entry_diameter) / 2, "param_gear": (0.040 - g.entry_diameter) / 2}
    assert side["param_water_valve"] < 0.005 < side["param_gear"]
    args = types.SimpleNamespace(objects=None, demos=None, internal=True, internal_objects=None,
                                 only="param_water_valve,param_gear", max_objects=0, max_demos=0)
    for clearance, admitted in ((configs.physics.bench.internal_entry_clearance_m, {"param_water_valve", "param_gear"}),
                                (0.005, {"param_gear"})):
        phys = dataclasses.replace(configs.physics, bench=dataclasses.replace(configs.physics.bench,
                                                                              internal_entry_clearance_m=clearance))
        errors = []
        cases = _cases(args, dataclasses.replace(configs, physics=phys), errors)
        assert {c["name"] for c in cases} == admitted
        assert all(len(c["bores"]) == 1 for c in cases)
        refused = {e["object"]: e for e in errors}
        assert set(refused) == {"param_water_valve", "param_gear"} - admitted
        for name, e in refused.items():
            assert e["reason"] == "demo_refused:hole_too_tight"
            assert e["clearance_per_side_mm"] == pytest.approx(1000 * side[name], abs=0.01)
