"""Method 3 on the part as it lies (issue 13): a steep mapped demonstration is tilted toward the
table normal about its closing axis, and a symmetric part's demonstration is planned on the
symmetric equivalent of the localised pose whose approach points down (``cell.grasp.variants``,
``config/cell.yaml`` ``grasp.approach_tilt`` / ``grasp.symmetric``).

The physics test runs each plan in MuJoCo: with the tilt switched off the same demonstration is
refused or fails, with it on it is planned and held.
"""

from __future__ import annotations

import contextlib
import dataclasses

import numpy as np
import pytest

from cell.config import CELL_YAML
from cell.configs import load_all
from cell.transforms import make_transform, rotation_from_rotvec

from physics_helpers import BOX_AT, TABLE_Z, builtin_box

DOWN = np.array([0.0, 0.0, -1.0])


def _deg(a, b) -> float:
    return float(np.degrees(np.arccos(np.clip(float(a @ b), -1.0, 1.0))))


def _steep_demo(angle_deg: float) -> dict:
    """The built-in box demo (region across the 45 mm faces near the top, closing along y) with
    its approach turned ``angle_deg`` about the closing axis away from straight down."""
    app = rotation_from_rotvec([0.0, np.radians(angle_deg), 0.0]) @ DOWN
    return {"kind": "contact", "object": "builtin_box", "id": f"steep-{angle_deg:g}",
            "contact": {"center": [0.0, 0.0, 0.06], "radius": 0.03},
            "approach": app.tolist(), "closing_axis": [0.0, 1.0, 0.0]}


@pytest.fixture(scope="module")
def configs():
    return load_all(CELL_YAML)


@pytest.fixture(scope="module")
def box(configs):
    return builtin_box(configs)


def _turns_only(tilt):
    """``grasp.approach_tilt`` without the grasp point's slide toward the centre of mass
    (``mass_shift``, its own test): the tests of the turns pin the grasp point they keep."""
    return dataclasses.replace(tilt, mass_shift=dataclasses.replace(tilt.mass_shift, enabled=False))


def _first_only(tilt):
    """``grasp.approach_tilt`` without the upright second candidate (``upright``, its own test):
    the tests of one turn compare the first candidate with and without it."""
    return dataclasses.replace(tilt, upright=dataclasses.replace(tilt.upright, enabled=False))


def _skill(model, demo):
    from cell.grasp.skill import Skill, region_indices

    return Skill.from_region(model, region_indices(model, demo["contact"]["center"], demo["contact"]["radius"]),
                             demo["approach"], closing_axis=demo["closing_axis"])


def test_steep_demo_is_tilted_into_the_cone_about_its_closing_axis(configs, box):
    from cell.grasp.variants import demo_frame, plan_variant

    _, model = box
    g = configs.cell.grasp
    off = dataclasses.replace(g.symmetric, enabled=False)
    for angle in (40.0, 65.0, 89.0):
        sk = _skill(model, _steep_demo(angle))
        out, info = plan_variant(model, sk, DOWN, _turns_only(g.approach_tilt), off, None)
        f0, f1 = demo_frame(model, sk), demo_frame(model, out)
        # the smallest tilt into the threshold cone, never more than max_deg
        want = min(angle - g.approach_tilt.threshold_deg, g.approach_tilt.max_deg)
        assert abs(abs(info["tilt_deg"]) - want) < 1e-6, info
        assert abs(_deg(out.approach, DOWN) - max(g.approach_tilt.threshold_deg, angle - g.approach_tilt.max_deg)) < 1e-6
        assert abs(info["planned_off_down_deg"] - _deg(out.approach, DOWN)) < 1e-9
        # the closing axis, the grasp point and the contact region are what the human showed
        assert _deg(f0[:, 1], f1[:, 1]) < 1e-6
        assert np.allclose(out.grasp_point, sk.grasp_point)
        assert np.array_equal(out.contact_indices, sk.contact_indices)
        # the tilt is a turn about the closing axis: the approach stays normal to it
        assert abs(float(out.approach @ f0[:, 1])) < 1e-9


def test_no_tilt_inside_the_cone_for_a_vertical_closing_axis_or_an_internal_grasp(configs, box):
    from cell.grasp.variants import plan_variant

    _, model = box
    g = configs.cell.grasp
    off = dataclasses.replace(g.symmetric, enabled=False)
    sk = _skill(model, _steep_demo(20.0))
    out, info = plan_variant(model, sk, DOWN, _turns_only(g.approach_tilt), off, None)
    assert info["tilt_deg"] == 0.0 and out is sk
    # closing axis vertical in the base: no turn about it brings the approach down
    side_down = np.array([0.0, -1.0, 0.0])  # the box lies so that its y (the closing axis) is down
    out, info = plan_variant(model, _skill(model, _steep_demo(0.0)), side_down, g.approach_tilt, off, None)
    assert info["tilt_deg"] == 0.0
    internal = dataclasses.replace(_skill(model, _steep_demo(65.0)), internal=True)
    out, info = plan_variant(model, internal, DOWN, g.approach_tilt, off, None)
    assert info["tilt_deg"] == 0.0 and out is internal
    # and the switch is honoured
    out, info = plan_variant(model, sk := _skill(model, _steep_demo(65.0)), DOWN,
                             dataclasses.replace(g.approach_tilt, enabled=False), off, None)
    assert info["tilt_deg"] == 0.0 and out is sk


def test_symmetric_twin_puts_the_demo_on_the_face_seen_from_above(configs, box):
    """The box localised as its 180 deg twin (upside down about its centre): the demo from above
    maps to straight up; planned on the equivalent whose approach is down, the contact region is
    again the box's top in the base frame."""
    from cell.grasp.variants import plan_variant, planning_symmetries

    _, model = box
    g = configs.cell.grasp
    sym = planning_symmetries(model, g.symmetric)
    centre = model.mesh.bounds.mean(axis=0)
    flip = make_transform(rotation_from_rotvec([np.pi, 0.0, 0.0]), centre - rotation_from_rotvec([np.pi, 0, 0]) @ centre)
    twin = BOX_AT @ flip  # the same box for the camera
    sk = _skill(model, _steep_demo(0.0))
    down = twin[:3, :3].T @ DOWN
    assert _deg(sk.approach, down) > 179.0  # as localised, the demo points straight up
    no_tilt = dataclasses.replace(g.approach_tilt, enabled=False)
    out, info = plan_variant(model, sk, down, no_tilt, g.symmetric, sym)
    assert info["symmetry"] > 0 and info["planned_off_down_deg"] < 1.0, info
    region_true = model.points[sk.contact_indices] @ BOX_AT[:3, :3].T + BOX_AT[:3, 3]
    region_twin = model.points[out.contact_indices] @ twin[:3, :3].T + twin[:3, 3]
    # the remapped region lies where the demonstrated one lies on the real box (its top, 6 cm up)
    assert abs(region_twin[:, 2].mean() - region_true[:, 2].mean()) < 0.002
    assert np.linalg.norm(region_twin.mean(axis=0) - region_true.mean(axis=0)) < 0.003
    # switched off: the localised pose as it is
    out, info = plan_variant(model, sk, down, no_tilt, dataclasses.replace(g.symmetric, enabled=False), sym)
    assert info["symmetry"] == 0 and info["planned_off_down_deg"] > 179.0


@pytest.fixture(scope="module")
def picker(configs, box):
    from cell.physics.pick import PhysicsPicker

    mesh, model = box
    return PhysicsPicker("builtin_box", mesh, model, TABLE_Z, configs, arm_check=True)


def _pick(picker, object2base_true, object2base_planned, rec, tilt: bool, symmetric: bool = True):
    cell = picker.planner.cell
    g = cell.grasp_cfg
    cell.grasp_cfg = dataclasses.replace(g, approach_tilt=dataclasses.replace(g.approach_tilt, enabled=tilt),
                                         symmetric=dataclasses.replace(g.symmetric, enabled=symmetric))
    try:
        return picker.pick(object2base_true, object2base_planned, rec)
    finally:
        cell.grasp_cfg = g


def test_steep_demo_refused_untilted_is_planned_tilted_and_held(picker):
    from cell.physics.pick import _ctx

    tcfg = picker.planner.cell.grasp_cfg.approach_tilt
    rec = picker.planner.cell.teach(_steep_demo(65.0), _ctx())
    before = _pick(picker, BOX_AT, BOX_AT, rec, tilt=False)
    assert before.reason is not None, "the untilted 65 deg demo was expected to fail (it did on main)"
    after = _pick(picker, BOX_AT, BOX_AT, rec, tilt=True)
    assert after.reason is None, (after.reason, after.refusal, after.held and after.held.to_dict())
    g = after.grasp
    v = g.extra["demo_variant"]
    assert 0.0 < abs(v["tilt_deg"]) <= tcfg.max_deg
    # the executed approach is inside the cone (the fit may move it a little from the start)
    z = (BOX_AT @ g.gripper2object)[:3, 2]
    assert _deg(z, DOWN) <= tcfg.threshold_deg + 5.0
    # the pads are on the demonstrated region (no region fallback), the closing axis kept
    assert not g.extra["region_fallback"]
    y = (BOX_AT @ g.gripper2object)[:3, 1]
    assert _deg(np.abs(y), np.abs(BOX_AT[:3, 1])) < 10.0
    assert after.held.held and after.held.slip_m <= 0.010


def test_twin_localisation_is_picked_like_the_truth(picker):
    """Planned on the box's 180 deg twin (what a localiser may return), the grasp in the base frame
    is the one planned on the true pose; without the symmetric plan the demo points up and is
    refused."""
    from cell.physics.pick import _ctx
    from cell.pipeline.sim import builtin_demo

    model = picker.planner.model
    centre = model.mesh.bounds.mean(axis=0)
    r = rotation_from_rotvec([np.pi, 0.0, 0.0])
    twin = BOX_AT @ make_transform(r, centre - r @ centre)
    rec = picker.planner.cell.teach(builtin_demo("builtin_box", np.eye(4)), _ctx())
    truth = _pick(picker, BOX_AT, BOX_AT, rec, tilt=True)
    flipped = _pick(picker, BOX_AT, twin, rec, tilt=True)
    assert truth.reason is None and flipped.reason is None, (flipped.reason, flipped.refusal)
    a = BOX_AT @ truth.grasp.gripper2object
    b = twin @ flipped.grasp.gripper2object
    assert np.linalg.norm(a[:3, 3] - b[:3, 3]) < 0.005
    assert _deg(a[:3, 2], b[:3, 2]) < 5.0
    plain = _pick(picker, BOX_AT, twin, rec, tilt=True, symmetric=False)
    assert plain.reason is not None


def test_planning_symmetries_keep_a_box_flip_and_refuse_a_mug_turned_off_its_handle(configs, box):
    """A mean-distance symmetry test admits the built-in mug turned about its axis (the handle is
    a few % of the surface); planning on that twin would plan around a handle that is not there."""
    from cell.builtin import make_mug_mesh
    from cell.grasp.variants import planning_symmetries
    from cell.model.object import ObjectModel
    from cell.perception.symmetry import discrete_symmetries

    cfg = configs.cell.grasp.symmetric
    mug = ObjectModel.from_trimesh(make_mug_mesh(), "builtin_mug", configs.planner.object_sampling)
    assert len(discrete_symmetries(mug, tolerance_m=cfg.tolerance_m)) > 1  # the mean test alone admits turns
    kept = planning_symmetries(mug, cfg)
    assert len(kept) == 1 and np.allclose(kept[0], np.eye(4))
    _, model = box
    flips = planning_symmetries(model, cfg)
    assert len(flips) >= 4  # identity + the three 180 deg turns
    for s in flips[1:]:
        assert abs(np.degrees(np.arccos(np.clip((np.trace(s[:3, :3]) - 1) / 2, -1, 1))) - 180.0) < 1.0



def test_method_2_gets_the_same_mapping_to_the_part_as_it_lies(picker, box):
    """Method 2 (approach only) is mapped as Method 3 is: its starts are tilted toward the table
    normal about their own closing axes by the same rule, and on the box's 180 deg twin its
    approach is taken on the symmetric equivalent; both switched off, neither happens."""
    from cell.grasp.skill import Skill

    planner = picker.planner
    cell = planner.cell
    g = cell.grasp_cfg
    tcfg = g.approach_tilt
    down = BOX_AT[:3, :3].T @ DOWN
    steep = _steep_demo(65.0)
    z = np.asarray(steep["approach"], float)
    y = np.array([0.0, 1.0, 0.0])
    frame = np.column_stack([np.cross(y, z), y, z])
    mid = planner.model.mesh.bounds.mean(axis=0)
    tilted = planner._m2_tilted(frame, down, mid)
    assert _deg(tilted[:, 2], down) <= tcfg.threshold_deg + 1e-6
    assert np.allclose(tilted[:, 1], y)  # turned about its closing axis
    try:
        cell.grasp_cfg = dataclasses.replace(g, approach_tilt=dataclasses.replace(tcfg, enabled=False))
        assert np.allclose(planner._m2_tilted(frame, down, mid), frame)
    finally:
        cell.grasp_cfg = g
    # the twin: the demonstrated straight-down approach seen from the flipped pose points up
    model = planner.model
    centre = model.mesh.bounds.mean(axis=0)
    r = rotation_from_rotvec([np.pi, 0.0, 0.0])
    twin = BOX_AT @ make_transform(r, centre - r @ centre)
    down_in_twin = twin[:3, :3].T @ DOWN  # straight down in the twin's object frame ...
    demo_in_twin = -down_in_twin  # ... and the box-top demo's approach, as the twin maps it: straight up
    assert _deg(planner._m2_approach(demo_in_twin, twin), down_in_twin) < 1.0
    # the starts Method 2 refines from the steep demo: each with its own approach penalty (its
    # tilted approach), none farther from down than the demo, those with a horizontal closing
    # axis inside the cone; untilted, every start keeps the demonstrated approach
    sk = _skill(model, steep)
    starts, skills = planner.m2_starts(sk, BOX_AT)
    assert len(starts) == len(skills) > 0
    off_demo = _deg(sk.approach, down)
    for pose, s in zip(starts, skills):
        assert isinstance(s, Skill) and s.kind == "approach" and np.allclose(s.approach, pose[:3, 2])
        assert len(s.contact_indices) == len(model.points)  # the whole part: no region
        assert _deg(pose[:3, 2], down) <= off_demo + 1e-6
        if abs(pose[:3, 1] @ down) < 0.05:
            assert _deg(pose[:3, 2], down) <= tcfg.threshold_deg + 1e-6
    assert any(_deg(p[:3, 2], down) <= tcfg.threshold_deg + 1e-6 for p in starts)
    try:
        cell.grasp_cfg = dataclasses.replace(g, approach_tilt=dataclasses.replace(tcfg, enabled=False))
        plain, _ = planner.m2_starts(sk, BOX_AT)
    finally:
        cell.grasp_cfg = g
    assert all(np.allclose(p[:3, 2], sk.approach) for p in plain)


def test_the_ablated_methods_run_through_the_arm_path_check(picker):
    """Methods 1, 2 and ISF are planned outside the plan stage and pass the service's trajectory
    stage with the arm-path check (their grasps carry the same core as Method 3's)."""
    from cell.pipeline.stages import GraspCore

    planner = picker.planner
    assert planner.path_check is not None
    sk = _skill(planner.model, {"contact": {"center": [0.0, 0.0, 0.06], "radius": 0.03},
                                "approach": DOWN.tolist(), "closing_axis": [0.0, 1.0, 0.0]})
    for method in ("m1", "m2", "isf"):
        planner.cell._traj_info = {}
        out = picker.pick_method(method, BOX_AT, BOX_AT, sk)
        assert out.reason is None, (method, out.reason, out.refusal)
        assert isinstance(out.grasp.core, GraspCore)
        assert planner.cell._traj_info["path_check"]["passed"] is True


def _steep_axis_demo(elev_deg: float) -> dict:
    """The built-in box demo with the hand frame rolled ``elev_deg`` about the box's x: the
    closing axis ``elev_deg`` above the table, the approach as far off straight down (a turn about
    the closing axis cannot bring it down)."""
    r = rotation_from_rotvec([np.radians(elev_deg), 0.0, 0.0])
    return {"kind": "contact", "object": "builtin_box", "id": f"steep-axis-{elev_deg:g}",
            "contact": {"center": [0.0, 0.0, 0.06], "radius": 0.03},
            "approach": (r @ DOWN).tolist(), "closing_axis": (r @ np.array([0.0, 1.0, 0.0])).tolist()}


def test_a_steep_closing_axis_is_levelled_toward_the_table(configs, box):
    """A closing axis 50 deg above the table is turned to ``level_threshold_deg`` about the grasp
    point (the approach turns with it, into the cone); the grasp point and the contact region are
    the demonstrated ones; ``level_threshold_deg: null`` leaves it steep. (The face alignment,
    which would then square the levelled axis to the box's faces, is off here: its own test.)"""
    from cell.grasp.variants import demo_frame, plan_variant

    _, model = box
    g = configs.cell.grasp
    t = dataclasses.replace(_turns_only(g.approach_tilt),
                            face_align=dataclasses.replace(g.approach_tilt.face_align, enabled=False))
    off = dataclasses.replace(g.symmetric, enabled=False)
    sk = _skill(model, _steep_axis_demo(50.0))
    out, info = plan_variant(model, sk, DOWN, t, off, None)
    y = demo_frame(model, out)[:, 1]
    elev = 90.0 - _deg(y, -DOWN)
    assert abs(abs(elev) - t.level_threshold_deg) < 1e-6, info
    assert abs(info["level_deg"] - (50.0 - t.level_threshold_deg)) < 1e-6
    assert _deg(out.approach, DOWN) <= t.threshold_deg + 1e-6
    assert np.allclose(out.grasp_point, sk.grasp_point)
    assert np.array_equal(out.contact_indices, sk.contact_indices)
    plain, info0 = plan_variant(model, sk, DOWN, dataclasses.replace(t, level_threshold_deg=None), off, None)
    assert "level_deg" not in info0
    assert abs(90.0 - _deg(demo_frame(model, plain)[:, 1], -DOWN) - 50.0) < 1e-6
    # an axis within the threshold is not touched
    mild, info1 = plan_variant(model, _skill(model, _steep_axis_demo(15.0)), DOWN, t, off, None)
    assert "level_deg" not in info1


# tune seed 7, 009_gelatin_box, DexYCB subject-01_20200709_144608, placement 0 (cell bench pick
# --seed 7 --samples 10 --pose-noise-mm 2 --pose-noise-deg 2): the true rest pose and the noisy
# planning pose; the demo's closing axis lies ~45 deg above the table on it
GELATIN_TRUE = [[0.994463, 0.101223, 0.02824, 0.401385], [0.101188, -0.994864, 0.00268, -0.049916],
                [0.028366, 0.000193, -0.999598, -0.31939], [0.0, 0.0, 0.0, 1.0]]
GELATIN_PLANNED = [[0.994566, 0.087678, 0.056131, 0.402473], [0.088586, -0.995971, -0.0139, -0.049255],
                   [0.054686, 0.018797, -0.998327, -0.317848], [0.0, 0.0, 0.0, 1.0]]


def _pose(rows) -> np.ndarray:
    t = np.array(rows, float)
    u, _, vt = np.linalg.svd(t[:3, :3])
    t[:3, :3] = u @ vt  # the rounded rotation made orthonormal again
    return t


@contextlib.contextmanager
def _approach_tilt(cell, tilt):
    """``cell``'s plan stage with ``grasp.approach_tilt`` replaced by ``tilt`` inside the block."""
    g = cell.grasp_cfg
    cell.grasp_cfg = dataclasses.replace(g, approach_tilt=tilt)
    try:
        yield
    finally:
        cell.grasp_cfg = g


def _real_picker(configs, shared_data, name: str, demo_name: str):
    """The physics picker of the real YCB part ``name`` (arm-path check on) and the skill record
    of the real DexYCB demo ``demo_name`` on it, as `cell bench pick` builds them."""
    import trimesh

    from cell.bench.pick import _skill_record
    from cell.grasp.demos import load_demo
    from cell.model.object import load_object
    from cell.physics.pick import PhysicsPicker

    path = shared_data / "objects" / "ycb" / f"{name}.ply"
    mesh = trimesh.load(path, force="mesh")
    model = load_object(path, configs.planner.object_sampling, name=name)
    demo = load_demo(shared_data / "demos" / "dexycb" / f"{demo_name}.json")
    rec = _skill_record(demo, demo.skill(model, configs.gripper.d1, configs.gripper.d2))
    return PhysicsPicker(name, mesh, model, TABLE_Z, configs, arm_check=True), rec


def test_steep_closing_axis_refused_and_dropped_unlevelled_held_levelled(configs, shared_data):
    """A real tune-seed refusal (the gelatin box, a DexYCB demo whose closing axis stays ~45 deg
    above the table on this rest pose): unlevelled, the planner refuses it
    (``grasp_not_force_closure``, one pad touching nothing) and, run in physics anyway
    (``execute_refused``), it is dropped on the lift: the refusal is right. Levelled
    (``level_threshold_deg``), it is planned on the demonstrated region and held."""
    pk, rec = _real_picker(configs, shared_data, "009_gelatin_box", "subject-01_20200709_144608")
    true, planned = _pose(GELATIN_TRUE), _pose(GELATIN_PLANNED)
    cell = pk.planner.cell
    pk.execute_refused(True)
    try:
        with _approach_tilt(cell, dataclasses.replace(_first_only(cell.grasp_cfg.approach_tilt), level_threshold_deg=None)):
            before = pk.pick(true, planned, rec)
    finally:
        pk.execute_refused(False)
    assert cell.grasp_cfg.require_force_closure
    assert before.reason == "plan_refused:grasp_not_force_closure", (before.reason, before.refusal)
    assert min(before.refused["contacts"]) < configs.collision.force_closure.min_contacts
    assert before.refused["reason"] in ("dropped_on_lift", "dropped_on_rotate", "slipped"), before.refused["reason"]
    after = pk.pick(true, planned, rec)
    assert after.reason is None, (after.reason, after.refusal, after.held and after.held.to_dict())
    assert after.grasp.extra["demo_variant"]["level_deg"] > 0.0
    assert not after.grasp.extra["region_fallback"]
    assert after.held.held and after.held.slip_m <= 0.010


def test_a_near_vertical_closing_axis_is_not_levelled():
    """Near vertical the levelling turn's axis (closing axis x up) is undefined: the built-in mug's
    side pinch (axis ~88 deg up) was turned one way for the pendant's localisation and the other
    way for the job's, 0.02 deg apart. Above ``level_max_elevation_deg`` nothing is turned; below
    it, two frames 0.02 deg apart give turns 0.02 deg apart."""
    from cell.grasp.variants import level_rotvec

    g = load_all(CELL_YAML).cell.grasp.approach_tilt
    thr, mx, vert = (np.radians(v) for v in (g.level_threshold_deg, g.level_max_deg, g.level_max_elevation_deg))

    def frame(elev_deg, swing_deg):
        e, s = np.radians(elev_deg), np.radians(swing_deg)
        y = np.array([np.cos(e) * np.cos(s), np.cos(e) * np.sin(s), np.sin(e)])
        z = np.cross(y, [0.0, 0.0, 1.0]) if abs(elev_deg) < 89.99 else np.array([1.0, 0.0, 0.0])
        z /= np.linalg.norm(z)
        return np.column_stack([np.cross(y, z), y, z])

    for elev in (g.level_max_elevation_deg + 1.0, 88.0, 89.99):
        assert np.allclose(level_rotvec(frame(elev, 0.0), DOWN, thr, mx, vert), 0.0)
    a = level_rotvec(frame(60.0, 0.0), DOWN, thr, mx, vert)
    b = level_rotvec(frame(60.0, 0.02), DOWN, thr, mx, vert)
    assert np.linalg.norm(a) > np.radians(30) and np.degrees(np.linalg.norm(a - b)) < 0.05


def _off_face_demo(angle_deg: float) -> dict:
    """The built-in box demo (region across the 45 mm faces near the top, closing along y, from
    straight down) with its whole hand frame turned ``angle_deg`` about x: the closing axis meets
    the faces ``angle_deg`` off their normal, as a human hand's thumb-index plane does."""
    r = rotation_from_rotvec([np.radians(angle_deg), 0.0, 0.0])
    return {"kind": "contact", "object": "builtin_box", "id": f"off-face-{angle_deg:g}",
            "contact": {"center": [0.0, 0.0, 0.06], "radius": 0.03},
            "approach": (r @ DOWN).tolist(), "closing_axis": (r @ np.array([0.0, 1.0, 0.0])).tolist()}


def test_a_pinch_off_the_faces_is_squared_to_them(configs, box):
    """A closing axis 18 deg off the box's face normal (the approach 18 deg off square with it) is
    turned onto the normal about the grasp point (``align_deg`` ~18), the demonstrated grasp point
    and region kept; one 40 deg off is squared most of the way (inside ``face_align.max_turn_deg``), but left as
    demonstrated beyond a 35 deg cap, and with the switch off; a wedge's two faces are not a pair
    (no axis)."""
    import trimesh

    from cell.grasp.variants import demo_frame, face_axis, plan_variant
    from cell.model.object import ObjectModel

    _, model = box
    g = configs.cell.grasp
    t = _turns_only(g.approach_tilt)
    off = dataclasses.replace(g.symmetric, enabled=False)
    sk = _skill(model, _off_face_demo(18.0))
    assert abs(_deg(demo_frame(model, sk)[:, 1], np.array([0.0, 1.0, 0.0])) - 18.0) < 1e-6
    out, info = plan_variant(model, sk, DOWN, t, off, None)
    y = demo_frame(model, out)[:, 1]
    assert abs(info["align_deg"] - 18.0) < 1.0, info
    assert _deg(y, np.array([0.0, 1.0, 0.0])) < 1.0  # across the faces
    assert abs(float(out.approach @ y)) < 1e-9
    assert _deg(out.approach, DOWN) < 1.0  # squared, the approach is straight down again
    assert np.allclose(out.grasp_point, sk.grasp_point)
    assert np.array_equal(out.contact_indices, sk.contact_indices)
    # 40 deg about the approach (nothing levels or tilts it): inside the configured cap it is
    # squared by 40 deg; beyond a cap of 35 deg it is not the pinch the human showed, left alone
    far = _skill(model, {**_off_face_demo(0.0), "closing_axis": [np.sin(np.radians(40.0)), np.cos(np.radians(40.0)), 0.0]})
    assert t.face_align.max_turn_deg > 40.0
    out40, info40 = plan_variant(model, far, DOWN, t, off, None)
    # most of the way (session 17): at 40 deg the box's next face, 50 deg off the closing axis,
    # lies in the facing cone's soft tail (face_align.soft_deg) and weighs a little against the
    # face share, so the squaring stops ~5 deg short
    assert 34.0 < info40["align_deg"] <= 40.0, info40
    assert _deg(demo_frame(model, out40)[:, 1], np.array([0.0, 1.0, 0.0])) < 40.0 - info40["align_deg"] + 1.0
    t35 = dataclasses.replace(t, face_align=dataclasses.replace(t.face_align, max_turn_deg=35.0))
    _, info35 = plan_variant(model, far, DOWN, t35, off, None)
    assert "align_deg" not in info35
    plain, info0 = plan_variant(model, sk, DOWN, dataclasses.replace(
        t, face_align=dataclasses.replace(t.face_align, enabled=False)), off, None)
    assert "align_deg" not in info0 and plain is sk
    # a wedge (faces 50 deg from antiparallel) is no pair of faces
    h = np.tan(np.radians(25.0)) * 0.08
    verts = np.array([[x, y, z] for x in (-0.03, 0.03) for y, z in ((-h, 0.0), (h, 0.0), (0.0, 0.08))])
    wedge = trimesh.convex.convex_hull(verts)
    wm = ObjectModel.from_trimesh(wedge, "wedge", configs.planner.object_sampling)
    assert face_axis(wm, np.array([0.0, 0.0, 0.03]), np.array([0.0, 1.0, 0.0]), t.face_align) is None
    assert face_axis(model, np.array([0.0, 0.0, 0.06]), np.array([0.0, 1.0, 0.0]), t.face_align) is not None


# tune seed 7, 004_sugar_box, DexYCB subject-05_20200908_144034, placement 0 (cell bench pick
# --seed 7 --samples 10 --pose-noise-mm 2 --pose-noise-deg 2): the box on its side; the demo's
# closing axis meets the 92 mm faces ~20 deg off their normal after the tilt and levelling
SUGAR_TRUE = [[0.032268, 0.513659, -0.857388, 0.460254], [0.01645, 0.857445, 0.514312, -0.050887],
              [0.999344, -0.0307, 0.019218, -0.309011], [0.0, 0.0, 0.0, 1.0]]
SUGAR_PLANNED = [[0.023482, 0.511361, -0.859045, 0.458583], [-0.01712, 0.859362, 0.511082, -0.049926],
                 [0.999578, 0.002706, 0.028934, -0.309544], [0.0, 0.0, 0.0, 1.0]]


def test_a_pinch_off_the_faces_drops_the_box_and_squared_is_held(configs, shared_data):
    """A real tune-seed loss (the sugar box, a DexYCB demo whose closing axis the fit leaves ~20 deg
    off the faces it pinches: the pads meet them with an edge): without the face alignment it is
    planned and dropped in physics; squared to the faces (``face_align``) it is planned on the
    demonstrated region and held through lift, rotation and hold."""
    pk, rec = _real_picker(configs, shared_data, "004_sugar_box", "subject-05_20200908_144034")
    true, planned = _pose(SUGAR_TRUE), _pose(SUGAR_PLANNED)
    cell = pk.planner.cell
    t = cell.grasp_cfg.approach_tilt
    with _approach_tilt(cell, dataclasses.replace(_first_only(t), face_align=dataclasses.replace(t.face_align, enabled=False))):
        before = pk.pick(true, planned, rec)
    assert before.reason in ("dropped_on_lift", "dropped_on_rotate", "slipped"), (before.reason, before.refusal)
    assert "align_deg" not in before.grasp.extra["demo_variant"]
    after = pk.pick(true, planned, rec)
    assert after.reason is None, (after.reason, after.refusal, after.held and after.held.to_dict())
    assert after.grasp.extra["demo_variant"]["align_deg"] > 10.0
    assert not after.grasp.extra["region_fallback"]
    assert after.held.held and after.held.slip_m <= 0.010


# tune seed 7, 004_sugar_box, DexYCB subject-03_20200820_140116, placement 1 (cell bench pick
# --seed 7 --samples 20 --pose-noise-mm 2 --pose-noise-deg 2): the box on its side; after the
# levelling (45 deg) the closing axis meets the 45 mm faces ~44 deg off their normal
SUGAR45_TRUE = [[0.692654, -0.041738, 0.720062, 0.49184], [-0.717761, 0.058471, 0.69383, -0.013151],
                [-0.071062, -0.997416, 0.010543, -0.285533], [0.0, 0.0, 0.0, 1.0]]
SUGAR45_PLANNED = [[0.672283, -0.040297, 0.739196, 0.491878], [-0.735216, 0.080414, 0.673046, -0.013551],
                   [-0.086563, -0.995947, 0.024434, -0.287492], [0.0, 0.0, 0.0, 1.0]]


def test_a_pinch_44_deg_off_the_faces_slips_under_a_30_deg_cap_and_is_held_squared(configs, shared_data):
    """A real tune-seed loss beyond session 11's 30 deg squaring cap (the sugar box, a DexYCB demo
    whose levelled closing axis is ~44 deg off the faces it pinches): with the cap at 30 deg and
    the 40 deg facing cone it is not squared and the box turns out of the grip (``slipped``);
    with the configured cap and cone (``face_align.max_turn_deg`` / ``facing_deg``) it is squared
    by ~44 deg on the demonstrated region and held through lift, rotation and hold."""
    pk, rec = _real_picker(configs, shared_data, "004_sugar_box", "subject-03_20200820_140116")
    true, planned = _pose(SUGAR45_TRUE), _pose(SUGAR45_PLANNED)
    cell = pk.planner.cell
    t = cell.grasp_cfg.approach_tilt
    assert t.face_align.max_turn_deg > 44.0 and t.face_align.facing_deg > 44.0
    capped = dataclasses.replace(t.face_align, max_turn_deg=30.0, facing_deg=40.0)
    with _approach_tilt(cell, dataclasses.replace(_first_only(t), face_align=capped)):
        before = pk.pick(true, planned, rec)
    assert before.reason in ("dropped_on_lift", "dropped_on_rotate", "slipped"), (before.reason, before.refusal)
    assert "align_deg" not in before.grasp.extra["demo_variant"]
    after = pk.pick(true, planned, rec)
    assert after.reason is None, (after.reason, after.refusal, after.held and after.held.to_dict())
    assert 40.0 < after.grasp.extra["demo_variant"]["align_deg"] <= t.face_align.max_turn_deg
    assert not after.grasp.extra["region_fallback"]
    assert after.held.held and after.held.slip_m <= 0.010


def test_the_grasp_point_slides_toward_the_centre_of_mass_on_the_region(configs, box):
    """A pinch whose region lies off the box's middle along the pads' width (x) is slid along x
    toward the centre of mass (``mass_shift``): nearer it, never past it, no more than
    ``max_shift_m``, the pad centre kept ``region_margin_m`` inside the region's extent along x;
    the closing axis, the approach, the grasp point's other coordinates and the region unchanged.
    A region that does not reach toward the centre (the margin leaves no room) and the switch off
    leave the grasp point where it was."""
    from cell.grasp.variants import demo_frame, mass_centre, plan_variant

    _, model = box
    g = configs.cell.grasp
    t = g.approach_tilt
    ms = t.mass_shift
    off = dataclasses.replace(g.symmetric, enabled=False)
    com = mass_centre(model)
    assert np.allclose(com[:2], 0.0, atol=1e-3)  # the built-in box is centred in x, y
    demo = {**_off_face_demo(0.0), "contact": {"center": [0.025, 0.0, 0.06], "radius": 0.03}}
    sk = _skill(model, demo)
    x = demo_frame(model, sk)[:, 0]
    assert abs(abs(x[0]) - 1.0) < 1e-9  # the pads' width is the box's x
    d0 = float((com - sk.grasp_point) @ x)
    assert abs(d0) > 0.01
    out, info = plan_variant(model, sk, DOWN, t, off, None)
    step = out.grasp_point - sk.grasp_point
    assert np.allclose(step - (step @ x) * x, 0.0, atol=1e-12)  # along x only
    s = float(step @ x)
    assert s * d0 > 0 and abs(s) <= abs(d0) + 1e-12 and abs(s) <= ms.max_shift_m + 1e-12
    assert abs(info["mass_shift_mm"] - 1000.0 * abs(s)) < 1e-9
    e = (model.points[sk.contact_indices] - out.grasp_point) @ x
    assert e.min() <= -ms.region_margin_m + 1e-9 and e.max() >= ms.region_margin_m - 1e-9
    # here the region, not the centre of mass, stops the slide: the pad centre at the margin
    assert abs(min(abs(d0), ms.max_shift_m) - abs(s)) > 1e-3
    assert min(abs(e.min()), e.max()) == pytest.approx(ms.region_margin_m, abs=1e-9)
    assert np.allclose(demo_frame(model, out), demo_frame(model, sk))
    assert np.array_equal(out.contact_indices, sk.contact_indices)
    # a small region at the box's end: the margin leaves no room to slide toward the middle
    edge = _skill(model, {**demo, "contact": {"center": [0.03, 0.0, 0.06], "radius": 0.008}})
    e_edge = (model.points[edge.contact_indices] - edge.grasp_point) @ x
    assert float(np.ptp(e_edge)) < 2 * ms.region_margin_m  # the end face only
    out_e, info_e = plan_variant(model, edge, DOWN, t, off, None)
    assert "mass_shift_mm" not in info_e and np.allclose(out_e.grasp_point, edge.grasp_point)
    plain, info0 = plan_variant(model, sk, DOWN, dataclasses.replace(
        t, mass_shift=dataclasses.replace(ms, enabled=False)), off, None)
    assert "mass_shift_mm" not in info0 and np.allclose(plain.grasp_point, sk.grasp_point)


# tune seed 7, 009_gelatin_box, DexYCB subject-03_20200820_141522, placement 3 (cell bench pick
# --seed 7 --samples 20 --pose-noise-mm 2 --pose-noise-deg 2): the grasp point lies >= 20 mm off
# the centre of mass along the pads' width; slid 25 mm toward it, the grasp has a pad off the part
GELATIN_SLID_TRUE = [[-0.865391, -0.501053, 0.006585, 0.397029], [0.500981, -0.865399, -0.010121, -0.017008],
                     [0.01077, -0.00546, 0.999927, -0.311631], [0.0, 0.0, 0.0, 1.0]]
GELATIN_SLID_PLANNED = [[-0.868426, -0.494543, 0.035538, 0.396733], [0.495091, -0.868803, 0.00815, -0.018514],
                        [0.026845, 0.024672, 0.999335, -0.312913], [0.0, 0.0, 0.0, 1.0]]


def test_a_slid_grasp_the_escape_refuses_falls_back_to_the_demonstrated_point_and_is_held(configs, shared_data):
    """A real tune-seed sample where the grasp point slid toward the centre of mass
    (``mass_shift``) cannot be planned: the escape stage refuses the slid grasp
    (``grasp_not_force_closure``). The plan stage also fitted the demo at its demonstrated grasp
    point (``GraspCore.unslid``), and escape takes that one instead (``mass_shift_dropped``): it is
    planned on the region and held in physics."""
    from cell.pipeline.errors import GraspNotForceClosure
    from cell.physics.pick import _ctx

    pk, rec = _real_picker(configs, shared_data, "009_gelatin_box", "subject-03_20200820_141522")
    true, planned = _pose(GELATIN_SLID_TRUE), _pose(GELATIN_SLID_PLANNED)
    cell = pk.planner.cell
    loc = pk.planner.localisation(planned)
    slid = cell.plan(loc, rec, _ctx())
    assert slid.extra["demo_variant"]["mass_shift_mm"] >= 20.0
    assert slid.core.unslid is not None and "mass_shift_mm" not in slid.core.unslid.extra["demo_variant"]
    with pytest.raises(GraspNotForceClosure):
        cell._escape(loc, slid, _ctx())
    out = pk.pick(true, planned, rec)
    assert out.reason is None, (out.reason, out.refusal, out.held and out.held.to_dict())
    v = out.grasp.extra["demo_variant"]
    assert v["mass_shift_dropped"] == "grasp_not_force_closure" and "mass_shift_mm" not in v
    assert not out.grasp.extra["region_fallback"]
    assert out.held.held and out.held.slip_m <= 0.010


def test_line_sides_kernel_gives_the_numpy_neighbourhood(configs, box):
    """The compiled pass behind :func:`face_axis` picks the same samples, side by side, as the
    plain definition (distance to the line <= radius; sign of the coordinate along it) on 300
    random lines through the box."""
    from cell.grasp.skill import sample_columns
    from cell.grasp.variants import _line_sides

    _, model = box
    r = configs.cell.grasp.approach_tilt.face_align.radius_m
    rng = np.random.default_rng(5)
    hits = 0
    for _ in range(300):
        point = model.points[rng.integers(len(model.points))] * 0.5 + model.points.mean(axis=0) * 0.5
        y = rng.normal(size=3)
        y /= np.linalg.norm(y)
        p = model.points - point
        t = p @ y
        near = np.linalg.norm(p - np.outer(t, y), axis=1) <= r
        pos, neg = _line_sides(*sample_columns(model), point, y, r)
        assert np.array_equal(pos, np.flatnonzero(near & (t > 0)))
        assert np.array_equal(neg, np.flatnonzero(near & (t < 0)))
        hits += len(pos) > 0 and len(neg) > 0
    assert hits > 100  # the lines do pass through the part


# tune seed 7, 010_potted_meat_can, DexYCB subject-02_20200813_152431, placement 0 (cell bench pick
# --seed 7 --samples 20 --pose-noise-mm 2 --pose-noise-deg 2): the demo as mapped approaches 32 deg
# off straight down with its closing axis 20 deg above the table; refused at every placement
MEAT_TRUE = [[0.761777, 0.054815, 0.645516, 0.498451], [-0.645976, -0.011255, 0.763275, 0.004951],
             [0.049104, -0.998433, 0.026835, -0.302991], [0.0, 0.0, 0.0, 1.0]]
MEAT_PLANNED = [[0.757692, 0.02098, 0.652275, 0.498902], [-0.652266, -0.008212, 0.757946, 0.006884],
                [0.021259, -0.999746, 0.007462, -0.302748], [0.0, 0.0, 0.0, 1.0]]


def test_a_refused_demo_is_taken_upright_and_held(configs, shared_data):
    """A real tune-seed refusal: the demo as mapped (approach ~32 deg off straight down, closing
    axis ~20 deg up) leaves the escape stage only grasps with a pad touching nothing
    (``grasp_not_force_closure``), and with the upright candidate switched off the job is
    refused. The plan stage's upright candidate (``grasp.approach_tilt.upright``: the same demo,
    grasp point and region, its approach tilted near straight down and its closing axis
    levelled) is taken instead (``demo_variant.upright``), on the region, and held in physics."""
    from cell.pipeline.errors import GraspNotForceClosure
    from cell.physics.pick import _ctx

    pk, rec = _real_picker(configs, shared_data, "010_potted_meat_can", "subject-02_20200813_152431")
    true, planned = _pose(MEAT_TRUE), _pose(MEAT_PLANNED)
    cell = pk.planner.cell
    tilt = cell.grasp_cfg.approach_tilt
    assert tilt.upright.enabled
    loc = pk.planner.localisation(planned)
    first = cell.plan(loc, rec, _ctx())
    assert first.extra["demo_variant"]["planned_off_down_deg"] > 25.0
    assert first.core.upright is not None
    with pytest.raises(GraspNotForceClosure):
        cell._escape(loc, first, _ctx())
    with _approach_tilt(cell, _first_only(tilt)):
        off = pk.pick(true, planned, rec)
    assert off.reason == "plan_refused:grasp_not_force_closure", off.reason
    out = pk.pick(true, planned, rec)
    assert out.reason is None, (out.reason, out.refusal, out.held and out.held.to_dict())
    v = out.grasp.extra["demo_variant"]
    assert v["upright"] == "grasp_not_force_closure"
    assert v["planned_off_down_deg"] <= tilt.upright.down_within_deg + 1e-6
    assert not out.grasp.extra["region_fallback"]
    assert out.held.held and out.held.slip_m <= 0.010


def test_the_upright_candidate_turns_toward_down_and_level_keeping_point_and_region(configs, box):
    """:func:`upright_tilt`: the same turns with the tilt aiming within ``upright.down_within_deg``
    of straight down and the closing axis levelled within ``upright.level_within_deg``; the
    grasp point and the contact region stay the demonstrated ones, the caps stay the first
    candidate's. A demo already within those bounds gives the same frame (no second candidate)."""
    from cell.grasp.variants import demo_frame, frame_change_deg, plan_variant, upright_tilt

    _, model = box
    g = configs.cell.grasp
    t = _turns_only(g.approach_tilt)
    u = upright_tilt(t)
    assert u.max_deg == t.max_deg and u.level_max_deg == t.level_max_deg
    off = dataclasses.replace(g.symmetric, enabled=False)
    up = -DOWN
    # a demo 28 deg off down, inside the first candidate's 30 deg cone: the first keeps it
    sk = _skill(model, _steep_demo(28.0))
    first, i1 = plan_variant(model, sk, DOWN, t, off, None)
    second, i2 = plan_variant(model, sk, DOWN, u, off, None)
    f1, f2 = demo_frame(model, first), demo_frame(model, second)
    assert _deg(f1[:, 2], DOWN) > 25.0
    assert _deg(f2[:, 2], DOWN) <= u.threshold_deg + 1e-6 < _deg(f1[:, 2], DOWN)
    elev = lambda f: abs(90.0 - _deg(f[:, 1], up))
    assert elev(f2) <= u.level_threshold_deg + 1e-6
    assert np.allclose(second.grasp_point, sk.grasp_point) and np.array_equal(second.contact_indices, sk.contact_indices)
    assert frame_change_deg(model, first, second) >= g.approach_tilt.upright.min_change_deg
    # straight down already, closing axis level: the upright candidate is the same grasp
    flat = _skill(model, _steep_demo(0.0))
    a, _ = plan_variant(model, flat, DOWN, t, off, None)
    b, _ = plan_variant(model, flat, DOWN, u, off, None)
    assert frame_change_deg(model, a, b) < 1e-6
