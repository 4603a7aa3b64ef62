"""The pick loop's trimmed Python (session 19) runs the same physics bit for bit (issue 13).

``PickSimulator.run_pick`` binds mjData's views and the step function once, classifies a cycle's
contacts through the role-class tables and reads the part's speed after the run. Its result must
be the step-by-step reference's (``tests/physics_pick_reference.py``: main's loop before the
change, the contacts classified one at a time from the geoms' roles) to the bit: every field of
the held result, the event log and the final mjData state (positions, velocities, the solver's
warm start, controls). Two picks of the built-in box: the planner's pinch (held) and the grasp
turned so one pad misses (dropped on the lift). Run without MuJoCo's contacts, the held pick
must not be held: the verdict compared is the contact dynamics', not a pass-through.
"""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from cell.config import CELL_YAML
from cell.configs import load_all
from cell.motion.kinematics import Kinematics
from cell.transforms import make_transform, rotation_from_rotvec
from physics_pick_reference import run_pick_stepwise

TABLE_Z = -0.33
BOX_AT = make_transform(rotation_from_rotvec([0.0, 0.0, 0.3]), [0.42, 0.02, TABLE_Z])  # upright: a rest pose
STATE = ("qpos", "qvel", "act", "ctrl", "qacc_warmstart", "time")


@pytest.fixture(scope="module")
def box():
    from cell.builtin import make_box_part_mesh
    from cell.model.object import ObjectModel
    from cell.physics.pick import PhysicsPicker, _ctx
    from cell.pipeline.sim import builtin_demo

    mesh = make_box_part_mesh()
    configs = load_all(CELL_YAML)
    picker = PhysicsPicker("builtin_box", mesh, ObjectModel.from_trimesh(mesh, "builtin_box", configs.planner.object_sampling),
                           TABLE_Z, configs)
    rec = picker.planner.cell.teach(builtin_demo("builtin_box", np.eye(4)), _ctx())
    grasp, traj = picker.planner.plan(BOX_AT, rec)
    return picker, grasp, traj


def _one_pad_off(picker, grasp):
    """The planned grasp turned 15 deg about the approach through pad 2 and slid 30 mm along the
    box: pad 1 hangs past the box's end (as tests/test_physics_held.py)."""
    from cell.motion.trajectory import plan_grasp_motion

    g2b = BOX_AT @ grasp.gripper2object
    pivot = g2b[:3, :3] @ np.array([0.0, -grasp.width / 2, 0.0]) + g2b[:3, 3]
    turn = rotation_from_rotvec(g2b[:3, 2] * np.radians(15.0))
    bad = g2b.copy()
    bad[:3, :3] = turn @ g2b[:3, :3]
    bad[:3, 3] = turn @ (g2b[:3, 3] - pivot) + pivot + 0.030 * BOX_AT[:3, 0]
    configs = load_all(CELL_YAML)
    return plan_grasp_motion(bad, picker.q_home, picker.gripper.gripper2flange, kin=Kinematics(configs.robot),
                             config=configs.motion)


def _pick(sim, run, traj, width):
    sim.place(BOX_AT, traj.positions[0], sim.gripper.d_max / 2, sleep=sim.cfg.solver.pick_sleep)
    r = run(traj, width)
    fields = {k: v for k, v in dataclasses.asdict(r).items() if k not in ("wall_time_s", "cpu_time_s", "timing")}
    return r, fields, {k: np.array(getattr(sim.data, k), copy=True) for k in STATE}


@pytest.mark.parametrize("case", ["planned", "one_pad_off"])
def test_lean_pick_loop_is_the_stepwise_loop_bit_for_bit(box, case):
    picker, grasp, traj = box
    if case == "one_pad_off":
        traj = _one_pad_off(picker, grasp)
    sim = picker.sim
    lean, lean_fields, lean_state = _pick(sim, sim.run_pick, traj, grasp.width)
    ref, ref_fields, ref_state = _pick(sim, lambda t, w: run_pick_stepwise(sim, t, w), traj, grasp.width)
    assert lean_fields == ref_fields
    for k in STATE:
        assert np.array_equal(lean_state[k], ref_state[k]), k
    # the per-phase steps are the reference's too (their clocks differ)
    assert [(k, v["steps"]) for k, v in lean.timing.items()] == [(k, v["steps"]) for k, v in ref.timing.items()]
    if case == "planned":
        assert lean.success and lean.held and picker.sim.object2base()[2, 3] > BOX_AT[2, 3] + 0.08
        off = _no_contact(picker)
        assert not _pick(off, off.run_pick, traj, grasp.width)[0].held
    else:
        assert lean.reason == "dropped_on_lift"


def _no_contact(picker):
    from cell.physics.model import build_cell_model
    from cell.physics.sim import PickSimulator

    cfg = picker.cfg
    off = dataclasses.replace(cfg, solver=dataclasses.replace(cfg.solver, disable=("contact",)))
    return PickSimulator(build_cell_model(off, picker.gripper, TABLE_Z, picker.spec), off, picker.gripper)
