"""The robot's limits as a driver receives them: data (and the motion area's checks), passed
in by whoever builds the driver (:func:`cell.hardware.robot_limits`), never loaded here.

:class:`JointLimits` is also the type the planner (``cell.motion.trajectory``) plans and checks
against, so the limits a driver enforces are the very object the plan was made for.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from drivers.errors import ConfigError

from .types import JointTrajectory

Vec6 = tuple[float, float, float, float, float, float]


@dataclass(frozen=True)
class JointLimits:
    """Per-joint limits J1..J6 in URDF convention: positions [rad], velocity [rad/s],
    acceleration [rad/s^2], jerk [rad/s^3]."""

    lower: Vec6
    upper: Vec6
    velocity: Vec6
    acceleration: Vec6
    jerk: Vec6

    def __post_init__(self):
        for name in ("lower", "upper", "velocity", "acceleration", "jerk"):
            v = getattr(self, name)
            if len(v) != 6 or not all(math.isfinite(x) for x in v):
                raise ConfigError(f"JointLimits.{name} must hold 6 finite numbers")
        if any(lo >= hi for lo, hi in zip(self.lower, self.upper)):
            raise ConfigError("JointLimits: lower must be < upper")
        if any(x <= 0 for x in (*self.velocity, *self.acceleration, *self.jerk)):
            raise ConfigError("JointLimits: velocity, acceleration and jerk limits must be > 0")

    def scaled(self, speed_override: float) -> "JointLimits":
        """Limits for planning at ``speed_override`` s (v x s, a x s^2, jerk x s^3)."""
        s = check_speed_override(speed_override)
        return JointLimits(
            self.lower,
            self.upper,
            tuple(v * s for v in self.velocity),
            tuple(a * s * s for a in self.acceleration),
            tuple(j * s**3 for j in self.jerk),
        )


def check_speed_override(s: float) -> float:
    """``s`` as a float in (0, 1]; ConfigError otherwise."""
    s = float(s)
    if not (0.0 < s <= 1.0):
        raise ConfigError(f"speed_override must be in (0, 1], got {s}")
    return s


class TrajectoryCheck(Protocol):
    """Raise a named error unless every sample of ``traj`` respects ``limits`` (the planner's
    ``cell.motion.trajectory.check_trajectory``)."""

    def __call__(self, traj: JointTrajectory, limits: JointLimits) -> None: ...


class JointMovePlanner(Protocol):
    """A rest-to-rest joint move ``q_start`` -> ``q_goal`` (6,) [rad] URDF, sampled at ``dt``
    [s], planned at ``speed_override`` (``cell.motion.trajectory.plan_joint_move``)."""

    def __call__(self, q_start: np.ndarray, q_goal: np.ndarray, limits: JointLimits, dt: float,
                 speed_override: float) -> JointTrajectory: ...


@dataclass(frozen=True)
class RobotLimits:
    """What a driver needs to know of the robot to refuse a bad trajectory and plan a move.

    Attributes
    ----------
    joints : JointLimits
        Hard joint limits, URDF convention [rad, rad/s, rad/s^2, rad/s^3] (not speed-scaled).
    speed_override : float
        Default speed override in (0, 1] of :func:`drivers.robot.moves.plan_move`.
    check_trajectory : TrajectoryCheck
        Run on every trajectory before it streams.
    plan_joint_move : JointMovePlanner
        Plans the joint moves of :mod:`drivers.robot.moves`.
    """

    joints: JointLimits
    speed_override: float
    check_trajectory: TrajectoryCheck
    plan_joint_move: JointMovePlanner

    def __post_init__(self) -> None:
        check_speed_override(self.speed_override)

    @property
    def lower(self) -> np.ndarray:
        """Joint position lower limits (6,) [rad], URDF."""
        return np.asarray(self.joints.lower, dtype=float)

    @property
    def upper(self) -> np.ndarray:
        """Joint position upper limits (6,) [rad], URDF."""
        return np.asarray(self.joints.upper, dtype=float)
