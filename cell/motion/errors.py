"""Named errors of the motion area (kinematics and trajectories).

Each class has a stable ``code`` (part of the CLI/MES interface); ``detail`` carries the
machine-readable facts (joint, limit, time, pose, ...).
"""

from __future__ import annotations

from cell.errors import CellError


class MotionError(CellError):
    """Base class of the motion area's errors."""

    code = "motion_error"


class InvalidJoints(MotionError):
    """Joint vector with NaN/inf or the wrong shape."""

    code = "invalid_joints"


class InvalidPose(MotionError):
    """Pose that is not a finite rigid 4x4 transform (NaN, inf, non-orthonormal rotation)."""

    code = "invalid_pose"


class UnreachablePose(MotionError):
    """No inverse-kinematics solution inside the joint limits."""

    code = "unreachable_pose"


class CartesianPathInfeasible(MotionError):
    """A straight-line Cartesian segment cannot be followed on one configuration branch within
    the joint position/velocity/acceleration/jerk limits (singularity, limit, branch switch)."""

    code = "cartesian_path_infeasible"


class ArmPathCollision(MotionError):
    """Every planned trajectory (each arm branch x post-rotation sense) sweeps the arm, the
    gripper or the held part through the table, a cell obstacle or the part: the job is refused
    before any motion. ``candidates``: each candidate's branch, rotation, segment and geom pair."""

    code = "arm_path_collision"


class TrajectoryGenerationFailed(MotionError):
    """Ruckig returned an error result for a segment."""

    code = "trajectory_generation_failed"


class TrajectoryLimitViolation(MotionError):
    """A sampled trajectory exceeds a joint position, velocity, acceleration or jerk limit."""

    code = "trajectory_limit_violation"
