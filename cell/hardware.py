"""The cell side of ``drivers/``: loads the drivers' YAML into their dataclasses and builds the
drivers with the data they need.

``drivers/`` depends on nothing in ``cell/``: its ``config.py`` files hold only the dataclasses
(and their checks), and a driver receives the robot's limits as data. This module is where the
cell does the loading (through the one typed loader, :func:`cell.config.load_dataclass`) and
hands the motion area's limits, trajectory check and joint-move planner to the robot driver.
"""

from __future__ import annotations

from pathlib import Path

from cell.config import load_dataclass
from cell.motion.trajectory import check_trajectory, load_joint_limits, load_motion_config, plan_joint_move
from drivers.camera.config import CameraConfig
from drivers.hands.config import HandsConfig
from drivers.robot.base import RobotDriver
from drivers.robot.config import DriverConfig, override
from drivers.robot.factory import make_driver
from drivers.robot.limits import RobotLimits


def load_driver_config(path: str | Path = "driver.yaml", **overrides) -> DriverConfig:
    """Load ``config/driver.yaml`` (or ``path``); keyword overrides replace top-level fields.

    Nested sections can be overridden with ``section={"key": value}``
    (:func:`drivers.robot.config.override`).
    """
    return override(load_dataclass(DriverConfig, path), **overrides)


def load_camera_config(path: str | Path = "camera.yaml") -> CameraConfig:
    """Load and check ``config/camera.yaml`` (or another file of that form)."""
    return load_dataclass(CameraConfig, path)


def load_hands_config(path: str | Path = "perception.yaml") -> HandsConfig:
    """Load the ``hands`` section of ``config/perception.yaml`` (or ``path``)."""
    return load_dataclass(HandsConfig, path, "hands")


def robot_limits(robot_path: str | Path = "robot.yaml", motion_path: str | Path = "motion.yaml"
                 ) -> RobotLimits:
    """What a robot driver is handed: the hard joint limits (``robot.yaml`` positions and
    velocities, ``motion.yaml`` accelerations and jerks), the default speed override
    (``motion.yaml``), the planner's trajectory check and its joint-move planner."""
    return RobotLimits(joints=load_joint_limits(robot_path, motion_path),
                       speed_override=load_motion_config(motion_path).speed_override,
                       check_trajectory=check_trajectory, plan_joint_move=plan_joint_move)


def build_driver(config: DriverConfig, limits: RobotLimits | None = None, **kwargs) -> RobotDriver:
    """:func:`drivers.robot.make_driver` for ``config.backend`` with the robot's limits
    (``limits``, default :func:`robot_limits` from ``config/``); ``kwargs`` go to the backend."""
    return make_driver(config, limits if limits is not None else robot_limits(), **kwargs)
