"""Checks every trajectory passes before a driver moves the robot.

Order: shape and finiteness (NaN -> :class:`NonFiniteJoints`), the cycle, the planner's own
limit check (``cell.motion.trajectory.check_trajectory`` with the joint limits; its named error
propagates), then the start state against the current joints (:class:`StartMismatch`). The
wire-side per-cycle check against the controller's limits runs in the backend, after the
J2/J3 coupling (:func:`drivers.robot.wire.first_violation`).
"""

from __future__ import annotations

import numpy as np

from cell.motion.types import JointTrajectory

from .errors import CycleMismatch, NonFiniteJoints, StartMismatch, TargetOutOfLimits


def default_joint_limits():
    """The planner's joint limits object for ``check_trajectory`` (from ``config/``)."""
    # issue 15: until the limits are passed in as data (helper drv), the repository's cell config
    from cell.config import CELL_YAML
    from cell.configs import load_all

    return load_all(CELL_YAML).joint_limits


def check_joints(q, what: str = "joints") -> np.ndarray:
    """``q`` as a float array of shape (6,); NaN/inf -> NonFiniteJoints."""
    a = np.asarray(q, dtype=float)
    if a.shape != (6,):
        raise NonFiniteJoints(f"{what}: expected shape (6,), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise NonFiniteJoints(f"{what}: non-finite joint values {a.tolist()}")
    return a


def position_limits() -> tuple[np.ndarray, np.ndarray]:
    """URDF joint position limits (lower, upper), shape (6,) each [rad], from robot.yaml."""
    from cell.config import CELL_YAML
    from cell.configs import load_all

    joints = load_all(CELL_YAML).robot.joints
    return (np.array([j.lower for j in joints]), np.array([j.upper for j in joints]))


def check_target(q_goal, what: str = "target") -> np.ndarray:
    """A joint target, shape (6,) [rad] URDF: finite and inside the position limits."""
    q = check_joints(q_goal, what)
    lo, hi = position_limits()
    bad = np.flatnonzero((q < lo - 1e-9) | (q > hi + 1e-9))
    if bad.size:
        i = int(bad[0])
        raise TargetOutOfLimits(
            f"{what}: joint_{i + 1} = {np.degrees(q[i]):.3f} deg outside "
            f"[{np.degrees(lo[i]):.1f}, {np.degrees(hi[i]):.1f}] deg (URDF convention)",
            joint=i + 1, value=float(q[i]))
    return q


def validate_trajectory(traj: JointTrajectory, q_now: np.ndarray, cycle_s: float,
                        start_tolerance: float, joint_limits=None) -> None:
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
    joint_limits : optional
        Limits for ``check_trajectory``; default :func:`default_joint_limits`.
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
    _planner_check(traj, joint_limits)
    q_now = check_joints(q_now, "current joints")
    err = np.abs(np.asarray(traj.positions[0]) - q_now)
    if np.any(err > start_tolerance):
        i = int(np.argmax(err))
        raise StartMismatch(
            f"trajectory starts {np.degrees(err[i]):.4f} deg away from the current joint_{i + 1} "
            f"(tolerance {np.degrees(start_tolerance):.4f} deg)", joint=i + 1,
            error_rad=float(err[i]))


def _planner_check(traj: JointTrajectory, joint_limits) -> None:
    try:
        from cell.motion.trajectory import check_trajectory
    except ImportError:
        # The planner's module is not in this build: keep the position-limit part of the check.
        lo, hi = position_limits()
        p = np.asarray(traj.positions)
        if np.any(p < lo - 1e-9) or np.any(p > hi + 1e-9):
            raise TargetOutOfLimits("trajectory leaves the joint position limits")
        return
    if joint_limits is None:
        joint_limits = default_joint_limits()
    check_trajectory(traj, joint_limits)
