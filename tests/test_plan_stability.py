"""The plan stage's choices do not hinge on what a camera cannot tell (issue 13, ``--perception``
within 3 points of the noise-only figure; session 17, ``cell.grasp.variants``):

- the squaring of the pinch to a box's faces (``grasp.approach_tilt.face_align``) changes by as
  little as the localised pose: two poses 0.07 deg apart are planned alike, and a sweep of the
  pose in 0.1 deg steps never makes it jump (a count threshold flipped on one sample of 14);
- a fully revolute part's turn about its axis is the plan's to choose
  (``grasp.symmetric.reach_fallback``, ``revolute_*``): a can whose localised turn puts the demo
  out of the arm's reach is planned at the nearest turn the arm reaches.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from cell.config import CELL_YAML
from cell.configs import load_all
from cell.transforms import rotation_from_rotvec

DOWN = np.array([0.0, 0.0, -1.0])

# tune seed 7, 004_sugar_box, DexYCB subject-02_20200813_150150, placement 0 (cell bench pick
# --seed 7 --samples 20 --pose-noise-mm 2 --pose-noise-deg 2 [--perception]): the truth and the
# localiser's pose, 0.07 deg / 0.05 mm apart. Until session 16 the face share of the closing
# line's side was 9/13 = 0.692 at the truth (squared 29.4 deg: held) and 9/14 = 0.643 at the
# perception pose (not squared: slipped 54 mm), about the threshold 0.65
SUGAR_TRUE = [[0.037944, -0.632161, -0.773907, 0.479268], [-0.040905, -0.774798, 0.630884, 0.085767],
              [-0.998442, 0.007719, -0.055258, -0.307753], [0.0, 0.0, 0.0, 1.0]]
SUGAR_PERCEPTION = [[0.037685, -0.632289, -0.773815, 0.479254], [-0.041948, -0.774684, 0.630956, 0.085802],
                    [-0.998409, 0.008683, -0.055717, -0.307757], [0.0, 0.0, 0.0, 1.0]]


@pytest.fixture(scope="module")
def configs():
    return load_all(CELL_YAML)


def _pose(rows) -> np.ndarray:
    t = np.array(rows, float)
    u, _, vt = np.linalg.svd(t[:3, :3])
    t[:3, :3] = u @ vt  # the rounded rotation made orthonormal again
    return t


def _deg(a, b) -> float:
    return float(np.degrees(np.arccos(np.clip(float(a @ b), -1.0, 1.0))))


@pytest.fixture(scope="module")
def sugar(configs, shared_data):
    from cell.grasp.demos import load_demo
    from cell.grasp.variants import planning_symmetries
    from cell.model.object import load_object

    name = "004_sugar_box"
    model = load_object(shared_data / "objects" / "ycb" / f"{name}.ply", configs.planner.object_sampling, name=name)
    demo = load_demo(shared_data / "demos" / "dexycb" / "subject-02_20200813_150150.json")
    skill = demo.skill(model, configs.gripper.d1, configs.gripper.d2)
    return model, skill, planning_symmetries(model, configs.cell.grasp.symmetric)


def _plan(configs, sugar, object2base, symmetric: bool = True):
    from cell.grasp.variants import demo_frame, plan_variant

    model, skill, sym = sugar
    g = configs.cell.grasp
    down = object2base[:3, :3].T @ DOWN
    out, info = plan_variant(model, skill, down, g.approach_tilt,
                             g.symmetric if symmetric else dataclasses.replace(g.symmetric, enabled=False), sym)
    return demo_frame(model, out), info


def test_two_poses_0_07_deg_apart_square_the_pinch_alike(configs, sugar):
    """The sugar box's demo at the truth and at the localiser's pose 0.07 deg away: both squared to
    the faces (~29 deg), their planned hand frames within 1 deg of each other. With the count
    threshold one was squared 29.4 deg and the other not at all (a 29 deg different grasp)."""
    f_true, i_true = _plan(configs, sugar, _pose(SUGAR_TRUE))
    f_perc, i_perc = _plan(configs, sugar, _pose(SUGAR_PERCEPTION))
    assert i_true.get("align_deg", 0.0) > 20.0 and i_perc.get("align_deg", 0.0) > 20.0, (i_true, i_perc)
    assert abs(i_true["align_deg"] - i_perc["align_deg"]) < 1.0
    assert _deg(f_true[:, 1], f_perc[:, 1]) < 1.0 and _deg(f_true[:, 2], f_perc[:, 2]) < 1.0


def test_a_sweep_of_the_pose_in_0_1_deg_steps_never_jumps_the_squaring(configs, sugar):
    """The perception pose turned about the base's horizontal axes by -1.5 ... +1.5 deg in 0.1 deg
    steps (the closing line slides across the rim of the box's face, the face share about the old
    threshold): each step changes the squaring turn by less than 3 deg and the planned closing
    axis by less than 3 deg (a threshold on a count jumped by the whole turn, ~29 deg). On the
    pose as localised (no symmetric twin: which of the box's faces the demo lands on is a choice
    between discrete equivalents, ``grasp.symmetric``, and a sweep may cross it)."""
    base = _pose(SUGAR_PERCEPTION)
    for axis in (np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0])):
        prev = None
        aligns = []
        for step in range(-15, 16):
            p = base.copy()
            p[:3, :3] = rotation_from_rotvec(axis * np.radians(0.1 * step)) @ base[:3, :3]
            f, info = _plan(configs, sugar, p, symmetric=False)
            aligns.append(info.get("align_deg", 0.0))
            if prev is not None:
                assert abs(aligns[-1] - aligns[-2]) < 3.0, (axis, step, aligns[-2:])
                assert _deg(prev[:, 1], f[:, 1]) < 3.0, (axis, step)
            prev = f
        assert max(aligns) > 20.0  # the sweep is of a squared pinch, not of an unsquared one


def test_the_face_weight_ramps_between_share_none_and_share_full(configs, sugar):
    """:func:`cell.grasp.variants.face_pair`'s weight is 0 at a face share of ``share_none``, 1 at
    ``share_full`` and in between rises with it; ``face_align_rotvec`` turns by that share of the
    turn onto the axis (partly a face: partly squared)."""
    from cell.grasp.variants import demo_frame, face_align_rotvec, face_pair

    model, skill, _ = sugar
    fa = configs.cell.grasp.approach_tilt.face_align
    frame = demo_frame(model, skill)
    point = skill.grasp_point
    d = {}
    axis, w = face_pair(model, point, frame[:, 1], fa, d)
    assert axis is not None and 0.0 <= w <= 1.0
    share = min(d["shares"])
    for none, full, want in ((share - 0.2, share - 0.1, 1.0), (share + 0.1, share + 0.2, 0.0)):
        _, w2 = face_pair(model, point, frame[:, 1], dataclasses.replace(fa, share_none=none, share_full=full))
        assert w2 == pytest.approx(want)
    mid = dataclasses.replace(fa, share_none=share - 0.05, share_full=share + 0.05, max_turn_deg=90.0, min_turn_deg=0.0)
    full = dataclasses.replace(mid, share_none=share - 0.2, share_full=share - 0.1)
    _, w_mid = face_pair(model, point, frame[:, 1], mid)
    assert w_mid == pytest.approx(0.5, abs=1e-6)  # the smoothstep's middle
    half = np.linalg.norm(face_align_rotvec(model, point, frame, mid))
    whole = np.linalg.norm(face_align_rotvec(model, point, frame, full))
    assert whole > np.radians(1.0)
    assert half == pytest.approx(0.5 * whole, rel=1e-6)


# --- a fully revolute part's turn ----------------------------------------------------------------

def _model(mesh, name, configs):
    from cell.model.object import ObjectModel

    return ObjectModel.from_trimesh(mesh, name, configs.planner.object_sampling)


@pytest.fixture(scope="module")
def can(configs):
    import trimesh

    mesh = trimesh.creation.cylinder(radius=0.034, height=0.10, sections=96)
    mesh.apply_translation([0.0, 0.0, 0.05])  # standing on z = 0, its axis the object z
    return mesh, _model(mesh, "test_can", configs)


def test_a_can_is_revolute_a_box_and_a_mug_are_not(configs, can):
    """:func:`cell.grasp.variants.planning_turns`: the can's turns about its axis, ``revolute_step_deg``
    apart (identity left out, nearest first); none for a box (discrete turns only) nor for the can
    with a handle (the turn moves it)."""
    import trimesh

    from cell.builtin import make_box_part_mesh
    from cell.grasp.variants import planning_turns
    from cell.perception.symmetry import revolute_turns

    sym = configs.cell.grasp.symmetric
    mesh, model = can
    turns = planning_turns(model, sym)
    n = int(round(360.0 / sym.revolute_step_deg))
    assert len(turns) == n - 1
    angles = [np.degrees(np.arccos(np.clip((np.trace(t[:3, :3]) - 1) / 2, -1, 1))) for t in turns]
    assert angles[:2] == pytest.approx([sym.revolute_step_deg] * 2)
    assert angles == sorted(angles)
    for t in turns:
        assert np.allclose(t[:3, :3] @ [0.0, 0.0, 1.0], [0.0, 0.0, 1.0], atol=1e-3)  # about the can's axis
    assert planning_turns(_model(make_box_part_mesh(), "box", configs), sym) == []
    handle = trimesh.creation.box([0.03, 0.012, 0.06])
    handle.apply_translation([0.046, 0.0, 0.05])
    mug = trimesh.util.concatenate([mesh, handle])
    assert planning_turns(_model(mug, "mug", configs), sym) == []
    # the test turns must all pass: the can with only a 30 deg turn tested passes, a box does not
    assert revolute_turns(model, sym.tolerance_m, sym.max_deviation_m, sym.deviation_quantile, [30.0], 90.0)


def _side_skill(model):
    """A pinch across the can's side, approached 30 deg off straight down from the object's -x side."""
    from cell.grasp.skill import Skill, region_indices

    app = rotation_from_rotvec([0.0, np.radians(-30.0), 0.0]) @ DOWN  # tipped toward +x: comes from -x
    return Skill.from_region(model, region_indices(model, [0.0, 0.0, 0.08], 0.03), app, closing_axis=[0.0, 1.0, 0.0])


def test_the_plan_takes_the_nearest_turn_of_a_revolute_part_the_arm_reaches(configs, can):
    """The can standing (straight down = object -z): every turn about its axis is as near straight
    down, so the localised turn is planned while the arm reaches it. When it does not (here: the
    approach must come from the object's +x half), the nearest turn it reaches is planned, no
    farther from straight down; with ``reach_fallback`` off, or nothing reachable, the localised
    turn stays."""
    from cell.grasp.variants import demo_frame, plan_variant, planning_symmetries, planning_turns

    _, model = can
    g = configs.cell.grasp
    sk = _side_skill(model)
    sym, turns = planning_symmetries(model, g.symmetric), planning_turns(model, g.symmetric)
    tilt = g.approach_tilt
    first, info0 = plan_variant(model, sk, DOWN, tilt, g.symmetric, sym, lambda s: True, turns)
    assert "reach_fallback" not in info0
    assert demo_frame(model, first)[0, 2] > 0.3  # as demonstrated: approach heading +x (from -x)

    def reach(s):  # the arm reaches the pinch only from the +x half
        return float(demo_frame(model, s)[0, 2]) < -0.1

    out, info = plan_variant(model, sk, DOWN, tilt, g.symmetric, sym, reach, turns)
    assert reach(out)
    assert info["reach_fallback"] >= 90.0 and info["reach_fallback"] <= 180.0
    assert info["planned_off_down_deg"] <= info0["planned_off_down_deg"] + g.symmetric.min_twin_gain_deg
    # the nearest: no smaller turn of the part about its axis is reached
    a = np.arctan2(*demo_frame(model, first)[[1, 0], 2])
    b = np.arctan2(*demo_frame(model, out)[[1, 0], 2])
    turned = abs((np.degrees(b - a) + 180.0) % 360.0 - 180.0)
    assert turned == pytest.approx(info["reach_fallback"], abs=3.0)  # (the squaring after the turn moves it a little)
    for k in range(1, int(turned // g.symmetric.revolute_step_deg)):
        for sgn in (1.0, -1.0):
            r = rotation_from_rotvec([0.0, 0.0, sgn * np.radians(k * g.symmetric.revolute_step_deg)])
            assert demo_frame(model, first)[:, 2] @ r.T @ [1.0, 0.0, 0.0] >= -0.1 - 1e-6
    # off, or nothing reached: the localised turn stays
    off = dataclasses.replace(g.symmetric, reach_fallback=False)
    same, info_off = plan_variant(model, sk, DOWN, tilt, off, sym, reach, turns)
    assert "reach_fallback" not in info_off and np.allclose(same.approach, first.approach)
    same2, info_none = plan_variant(model, sk, DOWN, tilt, g.symmetric, sym, lambda s: False, turns)
    assert "reach_fallback" not in info_none and np.allclose(same2.approach, first.approach)


def test_a_can_out_of_reach_at_its_localised_turn_is_planned_at_one_the_arm_reaches(configs, can):
    """The service's plan, escape and trajectory stages (``cell.physics.pick.ServicePlanner``, real
    IK and motion planning) on the can standing 0.30 m in front of the robot, localised at a turn
    that puts the demonstrated pinch's pre-grasp out of the arm's reach: with the reach fallback
    the plan takes the can turned 15 deg further about its axis, and the whole trajectory is
    planned; without it the trajectory stage refuses the job (``unreachable_pose``)."""
    from cell.motion.errors import UnreachablePose
    from cell.physics.pick import ServicePlanner
    from cell.transforms import make_transform

    _, model = can
    table_z = configs.cell.workspace.table_z
    sp = ServicePlanner(model, table_z, configs.motion.home_joints, configs)
    rec = {"object": model.name, "kind": "contact", "_skill": _side_skill(model)}
    object2base = make_transform(rotation_from_rotvec([0.0, 0.0, np.radians(30.0)]), [0.30, 0.0, table_z])
    grasp, traj = sp.plan(object2base, rec)
    v = grasp.extra["demo_variant"]
    assert v["reach_fallback"] == pytest.approx(configs.cell.grasp.symmetric.revolute_step_deg)
    assert "revolute_turn_deg" in v
    assert len(traj.positions) > 0
    assert v["planned_off_down_deg"] < 31.0  # as near straight down as demonstrated (30 deg)
    cell = sp.cell
    g = cell.grasp_cfg
    cell.grasp_cfg = dataclasses.replace(g, symmetric=dataclasses.replace(g.symmetric, reach_fallback=False))
    try:
        with pytest.raises(UnreachablePose, match="unreachable"):
            sp.plan(object2base, rec)
    finally:
        cell.grasp_cfg = g
