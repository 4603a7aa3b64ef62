"""The fingers' rounded outer faces (``gripper.yaml`` ``finger.outer_radius``, session 13): the
closed pair's cross-section, the planner's collision spheres and the physics model's finger
geoms all follow the same profile (the pad samples stay on the pad plane); a flat outer face
keeps the box."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from cell.config import CELL_YAML
from cell.configs import load_all
from cell.model.gripper import ParallelGripper

TABLE_Z = -0.33


@pytest.fixture(scope="module")
def configs():
    return load_all(CELL_YAML)


def _flat(g: ParallelGripper) -> ParallelGripper:
    c = g.config
    return ParallelGripper(dataclasses.replace(c, finger=dataclasses.replace(c.finger, outer_radius=None)))


def test_the_closed_pair_is_round_and_narrower_than_the_flat_one(configs):
    g = configs.gripper
    f = g.config.finger
    assert f.outer_radius is not None
    flat = _flat(g)
    # flat: the outer corners (24 mm across the faces, 20 mm wide) need a 31.2 mm bore
    assert flat.entry_diameter == pytest.approx(np.hypot(g.d_min + 2 * f.thickness, f.width), abs=1e-9)
    # rounded: every point of the outer face on the arc about its centre, the apex at the
    # thickness; closed, the pair's farthest points are the arc's ends at the finger's edges
    sec = g.finger_section()
    outer = sec[2:]
    centre = np.array([0.0, f.thickness - f.outer_radius])
    assert np.allclose(np.linalg.norm(outer - centre, axis=1), f.outer_radius, atol=1e-9)
    assert outer[:, 1].max() == pytest.approx(f.thickness)
    edge_y = f.thickness - (f.outer_radius - np.sqrt(f.outer_radius ** 2 - (f.width / 2) ** 2))
    assert g.entry_diameter == pytest.approx(2 * np.hypot(f.width / 2, g.d_min / 2 + edge_y), abs=1e-9)
    assert g.entry_diameter < flat.entry_diameter - 0.005
    # opened wide, the apex is the farthest point (the arc turns away from the bore wall)
    assert g.internal_reach(0.03) == pytest.approx(0.03 + f.thickness, abs=1e-9)
    # the section is convex (counter-clockwise turns only) and keeps side walls
    e = np.roll(sec, -1, axis=0) - sec
    cross = e[:, 0] * np.roll(e, -1, axis=0)[:, 1] - e[:, 1] * np.roll(e, -1, axis=0)[:, 0]
    assert np.all(cross >= -1e-12)
    assert outer[:, 1].min() > 0.004


def test_the_pad_samples_stay_on_the_pad_plane(configs):
    """The planner's pad samples (fit, force closure) are the flat gripper's for both grasp
    kinds: on the plane through the rounded face's apex (on the arc they refused every tray
    sample); the rounded face lies behind that plane by outer_setback, at most at the edges."""
    g = configs.gripper
    f = g.config.finger
    flat = _flat(g)
    for internal in (False, True):
        for a, b in zip(g.pad_points(0.034, internal), flat.pad_points(0.034, internal)):
            assert np.array_equal(a, b)
    p, _, j = g.pad_points(0.034, True)
    assert np.allclose(p[j == 1, 1], 0.017)
    back = g.outer_setback(p[j == 1, 0])
    assert back.max() == pytest.approx(f.outer_radius - np.sqrt(f.outer_radius ** 2 - (f.width / 2) ** 2))
    assert back.min() == 0.0


def test_the_planner_spheres_follow_the_rounded_finger_inside_and_the_box_outside(configs):
    """Internal grasps: the finger's spheres follow the rounded outer face. External grasps keep
    the flat finger's box cover exactly (it contains the rounded finger), so an external plan is
    the flat gripper's, bit for bit (session 14)."""
    from cell.collision.spheres import GripperSpheres, decompose_box

    g = configs.gripper
    f = g.config.finger
    prot, setback = 0.0015, 0.002
    gs, gf = GripperSpheres(g, prot, 0.002, setback), GripperSpheres(_flat(g), prot, 0.002, setback)
    opening = 0.034
    s = gs.at(opening, True, parts=("finger1",))
    # finger 1's arc centre (internal: the apex at opening / 2)
    q = opening / 2 - f.thickness
    c = np.array([0.0, q + f.thickness - f.outer_radius])
    far = np.linalg.norm(s.centers[:, :2] - c, axis=1) + s.radii
    # no sphere reaches past the arc less the pad set-back by more than the protrusion: the
    # box's corners are gone; the flat finger's cover reaches past it
    assert far.max() <= f.outer_radius - setback + prot + 1e-9
    flat = gf.at(opening, True, parts=("finger1",))
    far_flat = np.linalg.norm(flat.centers[:, :2] - c, axis=1) + flat.radii
    assert far_flat.max() > f.outer_radius + prot + 0.0008
    # and it still covers the finger: points of the section (cut back under the arc) are inside
    # as much as the box cover's points are inside the box (a greedy cover of grid spheres
    # leaves slivers at the surface: the flat finger's own cover takes 95-99 % of its box)
    rng = np.random.default_rng(0)
    pts = np.column_stack([rng.uniform(-f.width / 2, f.width / 2, 20000), rng.uniform(0, f.thickness, 20000)])
    pts = pts[pts[:, 1] <= f.thickness - g.outer_setback(pts[:, 0]) - setback]
    for z in (s.centers[:, 2].mean(), s.centers[:, 2].min() + 0.003):
        probe = np.column_stack([pts[:, 0], q + pts[:, 1], np.full(len(pts), z)])
        assert s.contains(probe).mean() >= 0.9
    # external grasps, and both kinds with a flat outer face: the box cover, value for value
    box = decompose_box([f.width, f.thickness - setback, f.length], prot, 0.002,
                        center=(0.0, setback + (f.thickness - setback) / 2, 0.0))
    for gset, internal in ((gs, False), (gf, False), (gf, True)):
        s = gset.at(0.03, internal, parts=("finger1",))
        body = -1.0 if internal else 1.0
        assert np.allclose(s.centers[:, [0, 1]], np.column_stack([box.centers[:, 0], 0.015 + body * box.centers[:, 1]]))
        assert np.array_equal(s.radii, box.radii)
    ext, ext_flat = gs.at(0.05, False), gf.at(0.05, False)
    assert np.array_equal(ext.centers, ext_flat.centers) and np.array_equal(ext.radii, ext_flat.radii)


def test_the_physics_fingers_have_the_same_profile(configs):
    import mujoco

    from cell.builtin import make_box_part_mesh
    from cell.physics.model import build_cell_model, part_spec
    from cell.physics.sim import PickSimulator

    cfg = configs.physics
    reach = {}
    for name, g in (("round", configs.gripper), ("flat", _flat(configs.gripper))):
        sim = PickSimulator(build_cell_model(cfg, g, TABLE_Z, part_spec("builtin_box", make_box_part_mesh(), cfg)),
                            cfg, g)
        m, d = sim.model, sim.data
        sim.reset(np.zeros(6), g.d_min / 2)
        site = sim.cell.tcp_site
        r, o = d.site_xmat[site].reshape(3, 3), d.site_xpos[site]
        far = 0.0
        for i in sorted(sim.cell.geoms["finger1"]):
            if m.geom_type[i] == mujoco.mjtGeom.mjGEOM_MESH:
                mid = m.geom_dataid[i]
                a, n = m.mesh_vertadr[mid], m.mesh_vertnum[mid]
                v = m.mesh_vert[a:a + n] @ d.geom_xmat[i].reshape(3, 3).T + d.geom_xpos[i]
            else:
                h = m.geom_size[i]
                corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * h
                v = corners @ d.geom_xmat[i].reshape(3, 3).T + d.geom_xpos[i]
            local = (v - o) @ r  # gripper frame
            far = max(far, float(np.hypot(local[:, 0], local[:, 1]).max()))
        reach[name] = far
    f = configs.gripper.config.finger
    assert reach["round"] == pytest.approx(configs.gripper.entry_diameter / 2, abs=2e-4)
    assert reach["flat"] == pytest.approx(np.hypot(configs.gripper.d_min / 2 + f.thickness, f.width / 2), abs=2e-4)


def test_force_closure_counts_only_surface_that_faces_the_pad(configs):
    """collision force_closure.surface_facing_deg / surface_facing_scope: a pad sample near a surface parallel to
    the pad's push (or facing away from it) is no contact; external grasps keep every sample
    within contact_tol when the scope is internal."""
    import dataclasses

    from cell.collision.quality import facing_contacts

    fc = configs.collision.force_closure
    assert fc.surface_facing_scope == "internal"
    pad = np.tile([0.0, 1.0, 0.0], (4, 1))  # outward pad normals (finger 1 of an internal grasp)
    ang = np.radians([0.0, fc.surface_facing_deg - 1.0, fc.surface_facing_deg + 1.0, 90.0])
    surf = np.column_stack([np.zeros(4), -np.cos(ang), np.sin(ang)])  # rotated away from facing the pad
    assert facing_contacts(surf, pad, fc, True).tolist() == [True, True, False, False]
    assert facing_contacts(surf, pad, fc, False).all()
    every = dataclasses.replace(fc, surface_facing_scope="all")
    assert facing_contacts(surf, pad, every, False).tolist() == [True, True, False, False]
    assert facing_contacts(surf, pad, dataclasses.replace(fc, surface_facing_scope="none"), True).all()
    from cell.errors import ConfigError

    with pytest.raises(ConfigError, match="surface_facing_scope"):
        dataclasses.replace(fc, surface_facing_scope="some")


def test_the_pulley_bore_grasp_is_in_force_closure(configs, shared_data):
    """The pulley (itodd_obj_08, 51 mm bore 11 mm deep): the planned bore grasp hangs its pads
    past the mouth, next to the rim's end face, and (off the bore's axis by its fit) its pad
    plane past the wall at the pad's edges. Counted as contacts, those samples tilted the contact
    normals 18 / 32 deg (refused; the grasp held in physics at every tune-seed placement); only
    the surface facing the pads counts now."""
    import dataclasses
    from types import SimpleNamespace

    from cell.bench.pick import _cases
    from cell.collision.quality import force_closure
    from cell.physics.pick import ServicePlanner

    args = SimpleNamespace(internal=True, internal_objects=str(shared_data / "objects" / "industrial"),
                           objects=None, only="itodd_obj_08")
    case = next(c for c in _cases(args, configs, []) if c["name"] == "itodd_obj_08")
    sp = ServicePlanner(case["model"], configs.cell.workspace.table_z, configs.motion.home_joints, configs)
    ctx, loc = sp.context(), sp.localisation(np.eye(4))
    grasp = sp.cell.escape(loc, sp.cell.plan(loc, case["demos"][0][2], ctx), ctx)
    assert grasp.extra["force_closure"] is True
    pose, fc = np.asarray(grasp.gripper2object), configs.collision.force_closure
    now = force_closure(case["model"], configs.gripper, pose, grasp.width, True, fc)
    assert now.force_closure and max(now.angles) < np.radians(10.0)
    before = force_closure(case["model"], configs.gripper, pose, grasp.width, True,
                           dataclasses.replace(fc, surface_facing_scope="none"))
    assert before.reason == "outside_friction_cone" and max(before.angles) > np.radians(30.0)
    assert min(before.contacts) > min(now.contacts)


def test_outer_pad_rows_tile_the_same_outer_face_in_fewer_rows(configs):
    """physics.gripper.outer_pad_rows (session 16): the outer (internal-grasp) pad is
    outer_pad_grid columns x outer_pad_rows rows of tiles over the same face; the inner pad and the
    columns (the chords of the rounded face) stay as they are."""
    import mujoco

    from cell.physics.model import build_cell_model

    cfg = configs.physics
    faces = {}
    for rows in (3, 2):
        c = dataclasses.replace(cfg, gripper=dataclasses.replace(cfg.gripper, outer_pad_rows=rows))
        m = build_cell_model(c, configs.gripper, TABLE_Z).model
        tiles = {}
        for side in ("in", "out"):
            ids = [i for i in range(m.ngeom)
                   if (mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, i) or "").startswith(f"robot/finger1_pad_{side}_")]
            # tile extents in the finger body frame: across the width (x) and along the length (z)
            x = sorted({round(float(m.geom_pos[i][0]), 6) for i in ids})
            z = [float(m.geom_pos[i][2]) for i in ids]
            hz = [float(m.geom_size[i][2]) for i in ids]
            tiles[side] = (len(ids), len(x), min(a - h for a, h in zip(z, hz)), max(a + h for a, h in zip(z, hz)),
                           float(m.body_mass[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "finger1")]))
        faces[rows] = tiles
    base, two = faces[3], faces[2]
    assert two["in"] == pytest.approx(base["in"], abs=1e-12)  # the inner pad as configured
    n_cols = cfg.gripper.outer_pad_grid
    assert two["out"][:2] == (2 * n_cols, n_cols)       # 2 rows of the same columns
    assert base["out"][:2] == (3 * n_cols, n_cols)
    assert two["out"][2:] == pytest.approx(base["out"][2:], abs=1e-9)  # same length span, same finger mass


def test_pad_rows_tile_the_same_inner_face_in_fewer_rows(configs):
    """physics.gripper.pad_rows (session 18): the inner (external-grasp) pad is pad_grid columns
    x pad_rows rows of tiles over the same 20 x 20 mm face, each tile pad.length / rows long, the
    tiles' mass summing to the same share of the finger; the outer pad stays as configured."""
    import mujoco

    from cell.physics.model import build_cell_model

    cfg = configs.physics
    pad = configs.gripper.config.pad
    faces = {}
    for rows in (3, 2):
        c = dataclasses.replace(cfg, gripper=dataclasses.replace(cfg.gripper, pad_grid=3, pad_rows=rows))
        m = build_cell_model(c, configs.gripper, TABLE_Z).model
        tiles = {}
        for side in ("in", "out"):
            ids = [i for i in range(m.ngeom)
                   if (mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, i) or "").startswith(f"robot/finger1_pad_{side}_")]
            x = [float(m.geom_pos[i][0]) for i in ids]
            hx = [float(m.geom_size[i][0]) for i in ids]
            z = [float(m.geom_pos[i][2]) for i in ids]
            hz = [float(m.geom_size[i][2]) for i in ids]
            tiles[side] = {"n": len(ids), "cols": len({round(a, 6) for a in x}), "rows": len({round(a, 6) for a in z}),
                           "span": (min(a - h for a, h in zip(x, hx)), max(a + h for a, h in zip(x, hx)),
                                    min(a - h for a, h in zip(z, hz)), max(a + h for a, h in zip(z, hz))),
                           "lengths": sorted({round(2 * h, 9) for h in hz}),
                           "mass": sum(float(m.geom_size[i][0] * m.geom_size[i][1] * m.geom_size[i][2]) for i in ids),
                           "finger": float(m.body_mass[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "finger1")])}
        faces[rows] = tiles
    three, two = faces[3], faces[2]
    assert (three["in"]["n"], three["in"]["cols"], three["in"]["rows"]) == (9, 3, 3)
    assert (two["in"]["n"], two["in"]["cols"], two["in"]["rows"]) == (6, 3, 2)
    assert two["in"]["lengths"] == pytest.approx([pad.length / 2])
    assert two["in"]["span"] == pytest.approx(three["in"]["span"], abs=1e-9)  # the same face covered
    assert two["in"]["span"] == pytest.approx((-pad.width / 2, pad.width / 2, -pad.length / 2, pad.length / 2), abs=1e-9)
    assert two["in"]["mass"] == pytest.approx(three["in"]["mass"], rel=1e-9)  # the same slab volume
    assert two["in"]["finger"] == pytest.approx(three["in"]["finger"], rel=1e-9)
    out2, out3 = dict(two["out"]), dict(three["out"])
    assert out2.pop("finger") == pytest.approx(out3.pop("finger"), rel=1e-9)
    assert out2 == out3  # the outer pad as configured


def test_the_pad_grids_must_be_at_least_one(configs):
    from cell.errors import ConfigError

    cfg = configs.physics
    with pytest.raises(ConfigError):
        dataclasses.replace(cfg, gripper=dataclasses.replace(cfg.gripper, outer_pad_rows=0))
    with pytest.raises(ConfigError, match="pad_rows"):
        dataclasses.replace(cfg, gripper=dataclasses.replace(cfg.gripper, pad_rows=0))
