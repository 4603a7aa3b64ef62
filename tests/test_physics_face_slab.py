"""Flat faces split into coplanar convex pieces, met by the robot as one slab per face from the
close on (``face_slab``; session 21, :func:`cell.physics.hulls.face_slabs`).

CoACD cuts a flat face of a part into several pieces whose faces are coplanar; a pad tile pressed
on it met every piece under it, and MuJoCo's multi-point contacts gave it up to 4 points from
each. The tests split boxes into pieces by hand (so CoACD does not run) and check that the
pieces' face slabs merge where the face is one flat face, stay apart across a slot, that the
robot's pieces are exactly the part, that the key switches it, and, on a real pick of the
built-in box cut through the pads' height, that a pad tile meets one piece from the close on
where it met two, while the approach is the same physics and both picks hold.
"""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import trimesh

from cell.config import CELL_YAML
from cell.configs import load_all


def _box(lo, hi):
    b = trimesh.creation.box(bounds=np.array([lo, hi], float))
    return np.asarray(b.vertices, float), np.asarray(b.faces, int)


def _slabs(hulls, mesh, cfg):
    from cell.physics.hulls import face_slabs, signed_distance

    fs = cfg.face_slab
    return face_slabs(hulls, signed_distance(mesh), fs.slab_m, fs.min_face_area_m2, fs.on_surface_m,
                      fs.coplanar_deg, fs.coplanar_offset_m, fs.max_outward_m, cfg.solver.max_hull_vertices,
                      fs.samples, cfg.bore_carve.carve_min_piece_m3)


def _u_prism():
    """A U (a 60 x 20 mm base, two 20 mm wide towers 40 mm high, a 20 mm slot) 40 mm deep in y."""
    xz = [(-0.03, 0.0), (0.03, 0.0), (0.03, 0.02), (0.03, 0.06), (0.01, 0.06), (0.01, 0.02), (-0.01, 0.02),
          (-0.01, 0.06), (-0.03, 0.06), (-0.03, 0.02)]
    n = len(xz)
    v = [(x, y, z) for y in (-0.02, 0.02) for x, z in xz]
    cap = [(0, 1, 2), (0, 2, 5), (0, 5, 6), (0, 6, 9), (5, 2, 3), (5, 3, 4), (9, 6, 7), (9, 7, 8)]
    f = [(a, c, b) for a, b, c in cap] + [(a + n, b + n, c + n) for a, b, c in cap]
    for i in range(n):
        j = (i + 1) % n
        f += [(i, j, j + n), (i, j + n, i + n)]
    mesh = trimesh.Trimesh(np.array(v), np.array(f), process=True)
    trimesh.repair.fix_normals(mesh)
    return mesh


def _volume(pieces):
    return sum(trimesh.Trimesh(v, f, process=False).volume for v, f in pieces)


def test_a_box_cut_in_two_meets_the_robot_as_one_slab_per_side_face():
    cfg = load_all(CELL_YAML).physics
    lo, hi, cut = np.array([-0.03, -0.0225, 0.0]), np.array([0.03, 0.0225, 0.08]), 0.035
    mesh = trimesh.creation.box(bounds=np.array([lo, hi]))
    hulls = [_box(lo, [hi[0], hi[1], cut]), _box([lo[0], lo[1], cut], hi)]
    table_only, robot = _slabs(hulls, mesh, cfg)
    assert table_only == (0, 1)
    # the robot's pieces are the part: inside the box and filling it
    assert all((v >= lo - 1e-9).all() and (v <= hi + 1e-9).all() for v, _ in robot)
    assert _volume(robot) == pytest.approx(mesh.volume, rel=1e-6)
    assert all(len(v) <= cfg.solver.max_hull_vertices for v, _ in robot)
    # each of the 4 side faces (split at the cut) is one slab spanning the whole height; the top
    # and the bottom, one piece each, are not cut
    full = [v for v, _ in robot if np.ptp(v[:, 2]) > 0.08 - 1e-9]
    assert len(full) == 4
    for v in full:
        thin = np.ptp(v, axis=0).min()
        assert thin == pytest.approx(cfg.face_slab.slab_m, abs=1e-9)


def test_coplanar_faces_across_a_slot_stay_apart():
    cfg = load_all(CELL_YAML).physics
    # a U: a base and two towers, their tops coplanar with a 20 mm slot between them
    base, left, right = ([-0.03, -0.02, 0.0], [0.03, 0.02, 0.02]), ([-0.03, -0.02, 0.02], [-0.01, 0.02, 0.06]), \
        ([0.01, -0.02, 0.02], [0.03, 0.02, 0.06])
    mesh = _u_prism()
    assert mesh.is_watertight
    hulls = [_box(*b) for b in (base, left, right)]
    table_only, robot = _slabs(hulls, mesh, cfg)
    # the outer faces x = +-0.03 and y = +-0.02 are flat across base and tower: merged
    assert set(table_only) == {0, 1, 2}
    # but nothing bridges the slot: no robot piece reaches into it above the base
    for v, _ in robot:
        top = v[:, 2] > 0.02 + 1e-6
        if top.any():
            assert (v[:, 0].max() <= -0.01 + 1e-9) or (v[:, 0].min() >= 0.01 - 1e-9), "a slab bridged the slot"
    assert _volume(robot) == pytest.approx(mesh.volume, rel=1e-6)


def test_the_key_switches_the_robot_pieces(monkeypatch):
    import cell.physics.hulls as hulls_mod
    from cell.physics.model import part_spec

    cfg = load_all(CELL_YAML).physics
    lo, hi = np.array([-0.03, -0.0225, 0.0]), np.array([0.03, 0.0225, 0.08])
    mesh = trimesh.creation.box(bounds=np.array([lo, hi]))
    pieces = [_box(lo, [hi[0], hi[1], 0.04]), _box([lo[0], lo[1], 0.04], hi)]
    monkeypatch.setattr(hulls_mod, "decompose", lambda m, c: hulls_mod.PartHulls(pieces, _volume(pieces),
                                                                                 float(m.volume), "coacd"))
    on = part_spec("split_box", mesh, cfg)
    off = part_spec("split_box", mesh, dataclasses.replace(cfg, face_slab=dataclasses.replace(cfg.face_slab,
                                                                                              slab_m=None)))
    assert off.table_only == () and off.robot_only == []
    assert on.table_only == (0, 1) and len(on.robot_only) == 6
    # the table's pieces, the mass and the volume (so the inertia) are the same
    assert on.mass == off.mass and on.volume == off.volume
    assert all((a[0] == b[0]).all() for a, b in zip(on.hulls, off.hulls))


@pytest.fixture(scope="module")
def split_box():
    """The built-in box's planned pinch, the box cut in two at the pads' height (a seam under
    every pad tile row through the middle), as two simulators: face slabs on and off."""
    import cell.physics.hulls as hulls_mod
    from cell.physics.model import build_cell_model, part_spec
    from cell.physics.sim import PickSimulator
    from physics_helpers import TABLE_Z, plan_builtin_box

    picker, grasp, traj, configs = plan_builtin_box()
    from cell.builtin import make_box_part_mesh

    mesh = make_box_part_mesh()
    pads = (grasp.gripper2object @ np.c_[configs.gripper.pad_centers(grasp.width), np.ones(2)].T).T[:, :3]
    cut = float(pads[:, 2].mean())
    lo, hi = mesh.bounds
    assert lo[2] + 0.01 < cut < hi[2] - 0.01, "the pinch is not across a side face"
    pieces = [_box(lo, [hi[0], hi[1], cut]), _box([lo[0], lo[1], cut], hi)]
    real = hulls_mod.decompose
    hulls_mod.decompose = lambda m, c: hulls_mod.PartHulls(pieces, _volume(pieces), float(m.volume), "coacd")
    try:
        sims = {}
        for on in (True, False):
            cfg = configs.physics
            if not on:
                cfg = dataclasses.replace(cfg, face_slab=dataclasses.replace(cfg.face_slab, slab_m=None))
            spec = part_spec("builtin_box", mesh, cfg)
            sims[on] = PickSimulator(build_cell_model(cfg, configs.gripper, TABLE_Z, spec, cfg.obstacles),
                                     cfg, configs.gripper)
    finally:
        hulls_mod.decompose = real
    return sims, grasp, traj, configs


def _pick_pairs(sim, grasp, traj):
    """Run the pick; per step after the close, the most part geoms any inner pad tile touches and
    the pad contacts."""
    from physics_helpers import BOX_AT

    mj, m = sim.mj, sim.model
    names = [mj.mj_id2name(m, mj.mjtObj.mjOBJ_GEOM, i) or "" for i in range(m.ngeom)]
    tile = np.array(["_pad_in" in n for n in names])
    part = np.zeros(m.ngeom, bool)
    part[list(sim._part)] = True
    rows = []

    class Rec:
        def __getattr__(self, name):
            return getattr(mj, name)

        def mj_step(self, m, d, nstep=1):
            mj.mj_step(m, d, nstep)
            g = d.contact.geom[:d.ncon]
            on = (tile[g[:, 0]] & part[g[:, 1]]) | (tile[g[:, 1]] & part[g[:, 0]])
            pairs = {(min(a, b), max(a, b)) for a, b in g[on].tolist()}
            per_tile = {}
            for a, b in pairs:
                t = a if tile[a] else b
                per_tile[t] = per_tile.get(t, 0) + 1
            rows.append((float(d.time), max(per_tile.values(), default=0), int(on.sum())))

    sim.mj = Rec()
    try:
        sim.place(BOX_AT, traj.positions[0], sim.gripper.d_max / 2, sleep=sim.cfg.solver.pick_sleep)
        t0 = float(sim.data.time)
        rows.clear()
        held = sim.run_pick(traj, grasp.width)
    finally:
        sim.mj = mj
    close_t = t0 + min(e.index for e in traj.gripper_events if e.action == "close") * traj.dt
    r = np.array(rows)
    return held, r[r[:, 0] > close_t + 0.3]  # from 0.3 s after the close: the pads pressed on


def test_a_pad_on_a_split_face_meets_one_piece_from_the_close(split_box):
    sims, grasp, traj, configs = split_box
    held_on, on = _pick_pairs(sims[True], grasp, traj)
    held_off, off = _pick_pairs(sims[False], grasp, traj)
    assert held_on.success and held_off.success, (held_on.reason, held_off.reason)
    # the seam under the pads: main's pieces give a tile two pieces, the slabs one
    assert off[:, 1].max() == 2
    assert on[:, 1].max() == 1
    assert on[:, 2].mean() < off[:, 2].mean()
    # the approach is the same physics: the close found the box where main's pieces left it
    assert held_on.knock_m == held_off.knock_m and held_on.knock_deg == held_off.knock_deg
    # the grip is the same face: the held box moves alike (within 0.5 mm / 1 deg)
    assert abs(held_on.slip_m - held_off.slip_m) < 5e-4 and abs(held_on.slip_deg - held_off.slip_deg) < 1.0
    # and the model is back as compiled after the pick: the robot meets the pieces again
    from cell.physics.model import ROBOT

    s = sims[True]
    assert (s.model.geom_conaffinity[s._wall_robot] == 0).all()
    assert (s.model.geom_conaffinity[s._wall_table] & ROBOT).all()


def test_the_service_backend_switches_at_the_close_as_the_bench(split_box):
    """``PhysicsServo`` (the service's physics arm) meets the slabs from the close bit on and the
    pieces again from the open bit on, as ``run_pick``."""
    from cell.physics.model import ROBOT
    from cell.physics.robot import PhysicsServo

    sims, grasp, traj, configs = split_box
    s = sims[True]
    s.reset(np.asarray(traj.positions[0]), s.gripper.d_max / 2)
    servo = PhysicsServo(s, traj.dt, 1.0, 1, 2)
    q = np.degrees(np.asarray(traj.positions[0]))
    from cell.physics.robot import wire_to_urdf

    q_wire = q.copy()
    # wire joints whose conversion gives the arm's joints back (J2/J3 coupling factor 1)
    for _ in range(3):
        q_wire = q_wire + (q - np.degrees(wire_to_urdf(q_wire, 1.0)))
    assert (s.model.geom_conaffinity[s._wall_robot] == 0).all()
    servo.follow(q_wire, {2: True}, False)
    assert (s.model.geom_conaffinity[s._wall_robot] == ROBOT).all()
    assert not (s.model.geom_conaffinity[s._wall_table] & ROBOT).any()
    servo.follow(q_wire, {1: True}, False)
    assert (s.model.geom_conaffinity[s._wall_robot] == 0).all()
    assert (s.model.geom_conaffinity[s._wall_table] & ROBOT).all()


def test_the_key_is_in_the_configuration():
    fs = load_all(CELL_YAML).physics.face_slab
    assert fs.slab_m is None or fs.slab_m > 0
