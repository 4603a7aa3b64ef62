"""Session 21: settle accepts only stable rests (``settle.stable_*``, PickSimulator._rest_stable).

A box on its face is stable at once (its centre of mass inside the table contacts' hull); a box
on an edge or a cylinder on its rim, off balance, falls when released there and is rejected; a
cylinder lying on its side (a line of contacts: no area) stays put when released and is
accepted; and the key switches the check off (settle then returns the first pose it finds at rest)."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from cell.config import CELL_YAML
from cell.configs import load_all
from cell.transforms import make_transform, rotation_from_rotvec

TABLE_Z = -0.33
XY = (0.45, 0.0)


def _sim(name, mesh):
    from cell.physics.model import build_cell_model, part_spec
    from cell.physics.sim import PickSimulator

    c = load_all(CELL_YAML)
    g = c.gripper if hasattr(c, "gripper") else None
    from cell.physics.pick import PhysicsPicker
    from cell.model.object import ObjectModel

    p = PhysicsPicker(name, mesh, ObjectModel.from_trimesh(mesh, name, c.planner.object_sampling), TABLE_Z, c)
    return p.sim, np.asarray(p.q_home, float)


@pytest.fixture(scope="module")
def box():
    from cell.builtin import make_box_part_mesh

    return _sim("builtin_box", make_box_part_mesh())


@pytest.fixture(scope="module")
def cylinder():
    import trimesh

    # 30 mm radius, 120 mm tall: tall enough that on its rim it is far from balanced
    return _sim("test_cylinder", trimesh.creation.cylinder(radius=0.03, height=0.12, sections=48))


def _on_table(sim, r):
    """The part turned by ``r`` (3, 3), its lowest hull point 0.2 mm into the table, at XY."""
    verts = np.concatenate([v for v, _ in sim.cell.part.hulls])
    low = float(np.min((verts @ r.T)[:, 2]))
    pose = make_transform(r, [XY[0], XY[1], sim.cell.table_z - low - 0.0002])
    return pose


def _check(sim, q, pose):
    sim.reset(q, sim.gripper.d_max / 2)
    sim.set_part(pose)
    for _ in range(5):  # the contacts established
        sim.mj.mj_step(sim.model, sim.data)
    return sim._rest_stable(sim.object2base(), q)


def test_a_box_on_its_face_is_stable_at_once(box):
    sim, q = box
    out = _check(sim, q, _on_table(sim, rotation_from_rotvec([0.0, 0.0, 0.3])))
    assert out["stable"] and out["steps"] == 0, out
    assert out["table_contacts"] >= 3 and out["support_margin_m"] >= sim.cfg.settle.stable_support_margin_m


def test_a_box_on_an_edge_off_balance_is_rejected(box):
    sim, q = box
    # on an edge, 15 deg off the balance point: the edge contacts span no area
    out = _check(sim, q, _on_table(sim, rotation_from_rotvec([np.radians(60.0), 0.0, 0.0])))
    assert not out["stable"], out
    assert out["support_margin_m"] < sim.cfg.settle.stable_support_margin_m
    assert out["moved_m"] >= sim.cfg.settle.stable_max_m or out["turned_deg"] >= sim.cfg.settle.stable_max_deg


def test_a_cylinder_on_its_rim_is_rejected_on_its_side_accepted(cylinder):
    sim, q = cylinder
    # on its rim, tilted 30 deg from upright (the centre of mass well inside the rim's reach
    # would stand it back up; 60 deg from upright it is past the rim: it falls onto its side)
    rim = _check(sim, q, _on_table(sim, rotation_from_rotvec([np.radians(60.0), 0.0, 0.0])))
    assert not rim["stable"], rim
    assert rim["table_contacts"] <= 2 or rim["support_margin_m"] < 0.0
    side = _check(sim, q, _on_table(sim, rotation_from_rotvec([np.pi / 2, 0.0, 0.0])))
    # a line of contacts: the hull cannot tell, the release does, and it stays put
    assert side["steps"] > 0 and side["support_margin_m"] < sim.cfg.settle.stable_support_margin_m, side
    assert side["stable"], side


def test_settle_rejects_an_unstable_rest_and_the_key_switches_it(box):
    """With a rest test that any window passes (rest_speed huge), settle stops at the first window
    after the drop from an edge: off the check, that pose is returned (mid-fall); on, it is
    rejected and the part settles on to a face."""
    sim, q = box
    cfg0 = sim.cfg
    edge = rotation_from_rotvec([np.radians(60.0), 0.0, 0.0])
    try:
        loose = dataclasses.replace(cfg0.settle, rest_speed=1e3, drop_height=0.0, rest_time=0.02)
        sim.cfg = dataclasses.replace(cfg0, settle=dataclasses.replace(loose, stable_check=False))
        off = sim.settle(np.random.default_rng(0), XY, q, rotation=edge)
        assert sim.rests_rejected == []
        sim.cfg = dataclasses.replace(cfg0, settle=dataclasses.replace(loose, stable_check=True))
        on = sim.settle(np.random.default_rng(0), XY, q, rotation=edge)
        assert len(sim.rests_rejected) >= 1
        # off: still close to the edge pose; on: turned onto a face, a stable rest
        assert np.allclose(off[:3, :3], on[:3, :3], atol=1e-3) is False
        sim.mj.mj_forward(sim.model, sim.data)
        final = _check(sim, q, on)
        assert final["stable"], final
        tilt_on = np.degrees(np.arccos(np.clip(np.abs(on[:3, :3].T @ [0, 0, 1.0]).max(), -1, 1)))
        assert tilt_on < 2.0  # a face down: one of the box's axes vertical
        tilt_off = np.degrees(np.arccos(np.clip(np.abs(off[:3, :3].T @ [0, 0, 1.0]).max(), -1, 1)))
        assert tilt_off > 10.0
    finally:
        sim.cfg = cfg0


def test_the_stability_keys_are_typed_and_on():
    s = load_all(CELL_YAML).physics.settle
    assert s.stable_check is True
    assert isinstance(s.stable_time, float) and s.stable_time > 0
    assert 0 < s.stable_max_m < load_all(CELL_YAML).physics.evaluate.knock_m


class _FakePicker:
    """A picker whose settle draws 4 normals (one orientation) and returns ``rest``; with
    ``rejected``, it reports that unstable rest turned down first (as settle does)."""

    def __init__(self, rest, rejected=None):
        from types import SimpleNamespace

        from cell.physics.pick import PhysicsPicker

        self.rest, self.placed = rest, PhysicsPicker.placed
        self.sim = SimpleNamespace(rests_rejected=[] if rejected is None else [{"pose": rejected}])

    def stable_pose_timed(self, rng, xy):
        rng.normal(size=4)
        t = {"wall_s": 0.0, "cpu_s": 0.0}
        if self.sim.rests_rejected:
            t["rests_rejected"] = 1
        return self.rest, t, None


@pytest.mark.parametrize("unstable_runs", [True, False])
@pytest.mark.parametrize("stable_runs", [True, False])
def test_a_rejected_rest_leaves_the_parts_stream_as_it_was(unstable_runs, stable_runs):
    """bench draw_placement: a draw whose unstable rest was turned down leaves the part's stream
    where the draw of that rest left it (the old code's), whether either placement runs or is
    skipped for its approach, so every later draw is the same; its own noise is drawn when it runs."""
    from types import SimpleNamespace

    from cell.bench.pick import draw_placement

    b = SimpleNamespace(region_x=(0.4, 0.5), region_y=(-0.1, 0.1), max_approach_deg=30.0)
    skill = SimpleNamespace(approach=np.array([0.0, 0.0, -1.0]))  # straight down in the part frame
    up, side = np.eye(4), make_transform(rotation_from_rotvec([np.pi / 2, 0.0, 0.0]), [0.0, 0.0, 0.0])
    unstable, stable = (up if unstable_runs else side), (up if stable_runs else side)
    old, new = np.random.default_rng(5), np.random.default_rng(5)
    o = draw_placement(_FakePicker(unstable), old, skill, b, 0.002, 0.03)
    n = draw_placement(_FakePicker(stable, rejected=unstable), new, skill, b, 0.002, 0.03)
    assert (o[5] is not None) == unstable_runs and (n[5] is not None) == stable_runs
    assert old.bit_generator.state == new.bit_generator.state
    assert old.normal() == new.normal()


def test_side_stream_draws_nothing_from_its_source():
    from cell.physics.sim import side_stream

    a, b = np.random.default_rng(3), np.random.default_rng(3)
    s = side_stream(a)
    x = s.normal(size=8)
    assert a.bit_generator.state == b.bit_generator.state
    assert not np.allclose(x, b.normal(size=8))
