"""A driver enforces the limits and the check it is handed (drivers import nothing from cell:
``cell.hardware`` builds the :class:`RobotLimits` from ``config/``)."""

import dataclasses

import numpy as np
import pytest

from cell.errors import CellError
from cell.config import CELL_YAML
from cell.configs import load_all
from cell.hardware import build_driver, robot_limits
from cell.motion.trajectory import check_trajectory, plan_joint_move
from drivers.robot.errors import TargetOutOfLimits
from drivers.robot.moves import move_to

from driver_helpers import move_traj


class Refused(CellError):
    code = "test_refused"


def test_robot_limits_are_the_configured_limits_and_the_planners_check():
    """robot_limits(configs) carries robot.yaml/motion.yaml's joint limits and the motion area's own
    check and planner (not copies of them)."""
    lim = robot_limits(load_all(CELL_YAML))
    assert lim.joints == load_all(CELL_YAML).joint_limits
    assert lim.check_trajectory is check_trajectory and lim.plan_joint_move is plan_joint_move
    np.testing.assert_array_equal(lim.lower, load_all(CELL_YAML).joint_limits.lower)


def test_the_handed_check_runs_before_anything_moves():
    """A driver built with a check that refuses everything streams nothing."""
    calls = []

    def refuse(traj, joints):
        calls.append((len(traj.positions), joints))
        raise Refused("refused by the handed check")

    lim = dataclasses.replace(robot_limits(load_all(CELL_YAML)), check_trajectory=refuse)
    d = build_driver(load_all(CELL_YAML).driver, lim)
    d.connect()
    try:
        traj = move_traj(d, [10, 0, 0, 0, 0, 0])
        with pytest.raises(Refused, match="handed check"):
            d.execute(traj)
        assert calls and calls[0][1] is lim.joints
        assert d.controller.stats.commands == 0
    finally:
        d.disconnect()


def test_target_limits_come_from_the_handed_limits():
    """move_to refuses a target outside the handed position limits, even one the configured
    robot could reach."""
    base = robot_limits(load_all(CELL_YAML))
    upper = list(base.joints.upper)
    upper[0] = np.radians(5.0)  # joint_1 may not pass +5 deg
    lim = dataclasses.replace(base, joints=dataclasses.replace(base.joints, upper=tuple(upper)))
    d = build_driver(load_all(CELL_YAML).driver, lim)
    d.connect()
    try:
        with pytest.raises(TargetOutOfLimits, match="joint_1"):
            move_to(d, [10, 0, 0, 0, -90, 0])
        assert d.controller.stats.commands == 0
    finally:
        d.disconnect()


def test_a_bad_speed_override_is_refused():
    with pytest.raises(CellError, match="speed_override"):
        dataclasses.replace(robot_limits(load_all(CELL_YAML)), speed_override=1.5)
