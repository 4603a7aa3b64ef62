"""The physics gripper holds what a real parallel gripper holds (issue 13: the causes found).

A 514 g box (the YCB sugar box's published mass) lies flat; the gripper comes straight down and
pinches it across its 94 mm faces, lifts it 10 cm and turns it by 90 deg. The grip is 40 N per
finger at mu = 1: a real pad holds 0.6 N m about the closing axis, so a pinch a few centimetres
off the centre of mass must stay in the pads.

The gripper model before this fix (one pad slab = one contact point per pad, point torsion,
stiff pad contacts, no finger-drive armature, impratio 10) let such parts pivot or chatter out:
the YCB sugar box pinched dead centre fell out during the turn. Each test runs both models.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from cell.config import CELL_YAML
from cell.configs import load_all
from cell.motion.kinematics import Kinematics
from cell.transforms import make_transform, rotation_from_rotvec

TABLE_Z = -0.33
SIZE = (0.050, 0.094, 0.176)  # [m] box x (up), y (closing), z (along the gripper x)
MASS = 0.514                  # [kg] the YCB sugar box's published mass
ERROR = np.radians(2.0)       # yaw of the box and roll of the gripper: the bench's pose noise


def _previous_model(cfg):
    """The physics config with the gripper model as it was before the fix."""
    ph = cfg.physics
    pf = ph.gripper.pad_friction
    g = dataclasses.replace(ph.gripper, pad_grid=1, pad_rows=1, pad_friction=(pf[0], 0.0005, pf[2]), finger_armature=0.0,
                            pad_solimp=tuple(ph.solver.solimp), pad_solref=tuple(ph.solver.solref))
    return dataclasses.replace(ph, gripper=g, solver=dataclasses.replace(ph.solver, impratio=10.0))


def _pick(cfg, phys, spec, at, grip_centre, width, roll=0.0):
    """Straight-down pinch at ``grip_centre`` (base [m]), pads centred 12 mm below the part's top,
    closing along base y; lift, turn about the gripper x, hold."""
    from cell.motion.trajectory import plan_grasp_motion
    from cell.physics.model import build_cell_model
    from cell.physics.sim import PickSimulator

    g = cfg.gripper
    # straight down, the turn about the closing axis is singular: turn about the gripper x
    mc = dataclasses.replace(cfg.motion, grasp=dataclasses.replace(cfg.motion.grasp, post_rotation_candidates=("+x", "-x")))
    down = np.column_stack([[-1.0, 0, 0], [0, 1.0, 0], [0, 0, -1.0]])
    tcp = make_transform(rotation_from_rotvec([roll, 0.0, 0.0]) @ down, grip_centre)
    traj = plan_grasp_motion(tcp, np.asarray(mc.home_joints, float), g.gripper2flange, kin=Kinematics(cfg.robot), config=mc)
    sim = PickSimulator(build_cell_model(phys, g, TABLE_Z, spec), phys, g)
    sim.place(at, traj.positions[0], g.d_max / 2)
    return sim.run_pick(traj, width)


@pytest.fixture(scope="module")
def cfg():
    return load_all(CELL_YAML)


def test_box_pinched_off_centre_is_held_and_pivoted_out_before(cfg):
    """A box turned 2 deg against the pads, the gripper rolled 2 deg: the pads meet the faces at
    a corner. Pinched 50 mm from the centre of mass (0.25 N m)."""
    import trimesh

    from cell.physics.model import PartSpec

    box = trimesh.creation.box(extents=SIZE)
    spec = PartSpec("box", [(np.asarray(box.vertices), np.asarray(box.faces))], MASS, float(box.volume), "test scene")
    r = rotation_from_rotvec([0.0, 0.0, ERROR]) @ np.column_stack([[0, 0, 1.0], [0, 1.0, 0], [-1.0, 0, 0]])
    at = make_transform(r, [0.45, 0.0, TABLE_Z + SIZE[0] / 2])
    centre = at[:3, :3] @ np.array([0.0, 0.0, 0.050]) + at[:3, 3]
    centre[2] = TABLE_Z + SIZE[0] - 0.012
    now = _pick(cfg, cfg.physics, spec, at, centre, SIZE[1], roll=ERROR)
    assert now.success and now.slip_m < 0.008 and now.slip_deg < 8.0, now.to_dict()
    before = _pick(cfg, _previous_model(cfg), spec, at, centre, SIZE[1], roll=ERROR)
    assert before.reason == "slipped" and before.slip_m > now.slip_m + 0.005, before.to_dict()


def test_ycb_sugar_box_pinched_flat_is_held(cfg, shared_data):
    """The real mesh (its faces scanned, not flat), lying on its broad face, pinched dead centre
    across its 94 mm: held with < 2 mm slip; the previous model dropped it in the turn."""
    import trimesh

    from cell.physics.model import part_spec

    mesh = trimesh.load(shared_data / "objects" / "ycb" / "004_sugar_box.ply", force="mesh")
    spec = part_spec("004_sugar_box", mesh, cfg.physics)
    b = mesh.bounds
    at = make_transform(np.column_stack([[0, 0, 1.0], [0, 1.0, 0], [-1.0, 0, 0]]), [0.45, 0.0, TABLE_Z - b[0, 0]])
    mid = at[:3, :3] @ np.array([0.0, (b[0, 1] + b[1, 1]) / 2, (b[0, 2] + b[1, 2]) / 2]) + at[:3, 3]
    centre = [mid[0], mid[1], TABLE_Z + (b[1, 0] - b[0, 0]) - 0.012]
    now = _pick(cfg, cfg.physics, spec, at, centre, b[1, 1] - b[0, 1])
    assert now.success and now.slip_m < 0.002 and now.slip_deg < 2.0, now.to_dict()
    before = _pick(cfg, _previous_model(cfg), spec, at, centre, b[1, 1] - b[0, 1])
    assert not before.success and before.reason in ("dropped_on_rotate", "slipped"), before.to_dict()
