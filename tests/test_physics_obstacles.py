"""Cell obstacles (issue 13): boxes of ``physics.obstacles`` (base frame) are in the physics model
and in the arm-path check. An obstacle on the default path makes the check choose another
rotation, or refuse the job by name before any motion."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from cell.config import CELL_YAML
from cell.configs import load_all
from cell.transforms import make_transform

TABLE_Z = -0.33
BLOCK = (0.060, 0.030, 0.030)  # [m]


def _picker(obstacles=()):
    import trimesh

    from cell.model.object import ObjectModel
    from cell.physics.config import ObstacleConfig
    from cell.physics.pick import PhysicsPicker

    cfg = load_all(CELL_YAML)
    boxes = [ObstacleConfig(n, tuple(c), tuple(s), (0.0, 0.0, 0.0)) for n, c, s in obstacles]
    cfg = dataclasses.replace(cfg, physics=dataclasses.replace(cfg.physics, obstacles=boxes))
    mesh = trimesh.creation.box(BLOCK)
    mesh.apply_translation([0.0, 0.0, BLOCK[2] / 2])
    model = ObjectModel.from_trimesh(mesh, "block", cfg.planner.object_sampling)
    return PhysicsPicker("block", mesh, model, TABLE_Z, cfg)


AT = make_transform(np.eye(3), [0.45, 0.0, TABLE_Z])
# pinch across the block's 30 mm from above, its long side along the gripper x
G2O = make_transform(np.column_stack([[1.0, 0, 0], [0, -1.0, 0], [0, 0, -1.0]]), [0.0, 0.0, 0.020])


def _grasp():
    from cell.pipeline.stages import Grasp

    return Grasp(G2O, BLOCK[1], 1.0)


def _palm_at(sim, traj, k: int) -> np.ndarray:
    """Where the gripper's palm box is at sample ``k`` of ``traj`` (kinematics only) [m]."""
    mj, m = sim.mj, sim.model
    d = mj.MjData(m)
    d.qpos[sim.cell.arm_qpos] = traj.positions[k]
    mj.mj_kinematics(m, d)
    return d.geom_xpos[mj.mj_name2id(m, mj.mjtObj.mjOBJ_GEOM, "robot/palm")].copy()


@pytest.fixture(scope="module")
def default_path():
    """The unchecked trajectory (first arm branch, first rotation sense) and where it takes the
    palm at the end of the rotation (the 90 deg turn swings the palm down beside the part) and at
    the top of the lift."""
    from cell.physics.pick import _ctx

    picker = _picker()
    traj = picker.planner.cell.trajectory(picker.planner.localisation(AT), _grasp(), _ctx())
    seg = {n: (a, b) for n, a, b in traj.segments}
    return traj, _palm_at(picker.sim, traj, seg["rotate"][1] - 1), _palm_at(picker.sim, traj, seg["lift"][1] - 1)


def test_obstacles_are_in_the_model():
    p = _picker([("post", (0.6, 0.3, -0.2), (0.05, 0.05, 0.26))])
    assert len(p.sim.cell.geoms["obstacle"]) == 1
    assert "obstacle/post" in p.sim.cell.xml
    assert len(_picker().sim.cell.geoms["obstacle"]) == 0


def test_obstacle_where_the_default_rotation_takes_the_part_is_avoided(default_path):
    """A 40 mm cube where the default rotation sense swings the palm: the check rejects the
    default, names the obstacle, and plans a rotation that stays clear of it."""
    from cell.physics.pathcheck import checked_grasp_motion, first_collision

    traj0, after_rotate, _ = default_path
    picker = _picker([("fixture", tuple(after_rotate), (0.04, 0.04, 0.04))])
    planner, pc = picker.planner, picker.cfg.path_check
    hit0 = first_collision(picker.sim, traj0, AT, G2O, BLOCK[1], pc.stride, pc.part_table_tolerance)
    assert hit0 is not None and "obstacle/fixture" in hit0["pair"], hit0
    loc = planner.localisation(AT)
    traj, rejected = checked_grasp_motion(planner, picker.sim, loc, _grasp(), pc.stride, pc.part_table_tolerance)
    assert rejected and "obstacle/fixture" in rejected[0]["pair"]
    assert first_collision(picker.sim, traj, AT, G2O, BLOCK[1], pc.stride, pc.part_table_tolerance) is None
    end = {n: b - 1 for n, a, b in traj.segments}["rotate"]
    end0 = {n: b - 1 for n, a, b in traj0.segments}["rotate"]
    assert not np.allclose(traj.positions[end], traj0.positions[end0], atol=1e-3)
    # without the obstacle the default is clear: the obstacle made the difference
    free = _picker()
    assert first_collision(free.sim, traj0, AT, G2O, BLOCK[1], pc.stride, pc.part_table_tolerance) is None


def test_obstacle_over_the_lift_is_refused_by_name_and_hits_in_physics(default_path):
    """A slab right above the palm at the top of the lift: every branch and rotation lifts into it, so the job
    is refused (arm_path_collision) before it moves; executed anyway, the physics sees the robot
    press on the obstacle."""
    from cell.physics.pathcheck import ArmPathCollision, checked_grasp_motion

    traj0, _, top = default_path
    picker = _picker([("shelf", (top[0], top[1], top[2] + 0.03), (0.20, 0.20, 0.01))])
    planner, pc = picker.planner, picker.cfg.path_check
    with pytest.raises(ArmPathCollision) as e:
        checked_grasp_motion(planner, picker.sim, planner.localisation(AT), _grasp(), pc.stride, pc.part_table_tolerance)
    assert e.value.code == "arm_path_collision"
    cands = e.value.detail["candidates"]
    assert cands and all(any(n.startswith("obstacle/shelf") for n in c["pair"] if n) for c in cands)
    picker.sim.place(AT, traj0.positions[0], picker.gripper.d_max / 2)
    r = picker.sim.run_pick(traj0, BLOCK[1])
    assert not r.success and r.contacts["robot_table"], r.to_dict()
