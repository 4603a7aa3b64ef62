"""The cell side of ``drivers/``: loads the drivers' YAML into their dataclasses and builds the
drivers with the data they need.

``drivers/`` depends on nothing in ``cell/``: its ``config.py`` files hold only the dataclasses
(and their checks), and a driver receives the robot's limits as data. This module is where the
cell does the loading (through the one typed loader, :func:`cell.config.load_dataclass`, with
explicit paths: no default file names) and hands the motion area's limits, trajectory check and
joint-move planner to the robot driver.
"""

from __future__ import annotations

from pathlib import Path

from cell.config import load_dataclass, read_config
from cell.errors import ConfigError
from drivers.camera.config import CameraConfig
from drivers.hands.config import HandsConfig
from drivers.robot.base import RobotDriver
from drivers.robot.config import DriverConfig, override
from drivers.robot.factory import make_driver
from drivers.robot.limits import RobotLimits


def load_driver_config(path: str | Path, **overrides) -> DriverConfig:
    """Load a ``driver.yaml``; keyword overrides replace top-level fields.

    The J519 simulator's cycle is the driver's (``cycle_s``, one key): it is passed in as
    ``j519_sim.cycle_ms``. Nested sections can be overridden with ``section={"key": value}``
    (:func:`drivers.robot.config.override`).
    """
    cfg = load_dataclass(DriverConfig, path, given={"j519_sim.cycle_ms": 1000.0 * _cycle_s_of(path)})
    return override(cfg, **overrides)


def _cycle_s_of(path: str | Path) -> float:
    """``cycle_s`` of driver file ``path`` (``extends`` followed)."""
    value = read_config(path)[0].get("cycle_s")
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(f"{path}: cycle_s must be a number, got {value!r}")
    return float(value)


def load_camera_config(path: str | Path) -> CameraConfig:
    """Load and check a ``camera.yaml`` (the checks are ``CameraConfig.__post_init__``)."""
    return load_dataclass(CameraConfig, path)


def load_hands_config(path: str | Path) -> HandsConfig:
    """Load the ``hands`` section of a ``perception.yaml``."""
    return load_dataclass(HandsConfig, path, "hands")


def robot_limits(configs) -> RobotLimits:
    """What a robot driver is handed: the hard joint limits of ``configs`` (a
    :class:`cell.configs.Configs`, not imported here since ``cell.configs`` loads through this
    module: ``robot.yaml`` positions and velocities, ``motion.yaml`` accelerations and jerks),
    the default speed override (``motion.yaml``), the planner's trajectory check and its
    joint-move planner."""
    # the motion planner (numba IK kernel) loads with the stages, not with the config loaders
    from cell.motion.trajectory import check_trajectory, plan_joint_move

    return RobotLimits(joints=configs.joint_limits, speed_override=configs.motion.speed_override,
                       check_trajectory=check_trajectory, plan_joint_move=plan_joint_move)


def build_driver(config: DriverConfig, limits: RobotLimits, **kwargs) -> RobotDriver:
    """:func:`drivers.robot.make_driver` for ``config.backend`` with the robot's limits
    (:func:`robot_limits`); ``kwargs`` go to the backend."""
    return make_driver(config, limits, **kwargs)
