"""Checks every trajectory passes before a driver moves the robot.

Order: shape and finiteness (NaN -> :class:`NonFiniteJoints`), the cycle, the planner's own
limit check (``RobotLimits.check_trajectory``, i.e. ``cell.motion.trajectory.check_trajectory``
with the joint limits, handed in by whoever built the driver; its named error propagates), then
the start state against the current joints (:class:`StartMismatch`). The
wire-side per-cycle check against the controller's limits runs in the backend, after the
J2/J3 coupling (:func:`drivers.robot.wire.first_violation`).
"""

from __future__ import annotations

import numpy as np

from drivers.robot.types import JointTrajectory

from .errors import CycleMismatch, NonFiniteJoints, StartMismatch, TargetOutOfLimits
from .limits import RobotLimits


def check_joints(q, what: str = "joints") -> np.ndarray:
    """``q`` as a float array of shape (6,); NaN/inf -> NonFiniteJoints."""
    a = np.asarray(q, dtype=float)
    if a.shape != (6,):
        raise NonFiniteJoints(f"{what}: expected shape (6,), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise NonFiniteJoints(f"{what}: non-finite joint values {a.tolist()}")
    return a


def check_target(q_goal, limits: RobotLimits, what: str = "target") -> np.ndarray:
    """A joint target, shape (6,) [rad] URDF: finite and inside the position limits."""
    q = check_joints(q_goal, what)
    lo, hi = limits.lower, limits.upper
    bad = np.flatnonzero((q < lo - 1e-9) | (q > hi + 1e-9))
    if bad.size:
        i = int(bad[0])
        raise TargetOutOfLimits(
            f"{what}: joint_{i + 1} = {np.degrees(q[i]):.3f} deg outside "
            f"[{np.degrees(lo[i]):.1f}, {np.degrees(hi[i]):.1f}] deg (URDF convention)",
            joint=i + 1, value=float(q[i]))
    return q


def validate_trajectory(traj: JointTrajectory, q_now: np.ndarray, cycle_s: float,
                        start_tolerance: float, limits: RobotLimits) -> None:
    """Raise a named error unless ``traj`` may be streamed from joints ``q_now`` [rad].

    Parameters
    ----------
    traj : JointTrajectory
        Positions (N, 6) [rad] URDF, sampled at ``traj.dt``.
    q_now : ndarray, shape (6,)
        Current joints [rad] URDF.
    cycle_s : float
        The controller cycle [s]; ``traj.dt`` must equal it.
    start_tolerance : float
        Max |positions[0] - q_now| per joint [rad].
    limits : RobotLimits
        The robot's joint limits and the planner's check of a sampled trajectory.
    """
    for name in ("positions", "velocities", "accelerations"):
        a = np.asarray(getattr(traj, name), dtype=float)
        if a.ndim != 2 or a.shape[1] != 6 or len(a) == 0:
            raise NonFiniteJoints(f"trajectory {name}: expected shape (N, 6), got {a.shape}")
        if not np.all(np.isfinite(a)):
            raise NonFiniteJoints(f"trajectory {name} contain NaN or inf")
    if len(traj.velocities) != len(traj.positions):
        raise NonFiniteJoints("trajectory velocities and positions differ in length")
    if abs(traj.dt - cycle_s) > 1e-9:
        raise CycleMismatch(f"trajectory dt {traj.dt * 1e3:.3f} ms != controller cycle "
                            f"{cycle_s * 1e3:.3f} ms", dt=traj.dt, cycle=cycle_s)
    limits.check_trajectory(traj, limits.joints)
    q_now = check_joints(q_now, "current joints")
    err = np.abs(np.asarray(traj.positions[0]) - q_now)
    if np.any(err > start_tolerance):
        i = int(np.argmax(err))
        raise StartMismatch(
            f"trajectory starts {np.degrees(err[i]):.4f} deg away from the current joint_{i + 1} "
            f"(tolerance {np.degrees(start_tolerance):.4f} deg)", joint=i + 1,
            error_rad=float(err[i]))

