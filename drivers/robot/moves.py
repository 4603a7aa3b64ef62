"""Point-to-point joint moves for the CLI and the benchmark.

:func:`plan_wire_move` plans with Ruckig directly in the FANUC wire space (deg), against the
limits the controller reported, and returns a URDF :class:`JointTrajectory`. Because the J2/J3
coupling is linear, a joint-space move is the same path in either convention, and planning on
the wire side means the controller's per-axis limits hold by construction.
"""

from __future__ import annotations

import numpy as np

from cell.motion.types import JointTrajectory

from .errors import DriverError
from .wire import AxisLimits, wire_to_urdf


class PlanningError(DriverError):
    """Ruckig could not plan the move."""

    code = "move_planning_failed"


def plan_wire_move(q_start_deg, q_goal_deg, limits: AxisLimits, dt: float, j23_factor: float
                   ) -> JointTrajectory:
    """Time-optimal, jerk-limited joint move between two wire poses.

    Parameters
    ----------
    q_start_deg, q_goal_deg : array-like, shape (6,)
        [deg] FANUC convention.
    limits : AxisLimits
        [deg/s], [deg/s^2], [deg/s^3] per axis (already including any margin).
    dt : float
        Controller cycle [s].
    j23_factor : float
        Coupling of the backend, to express the result in URDF convention.

    Returns
    -------
    JointTrajectory
        positions/velocities/accelerations (N, 6) [rad, rad/s, rad/s^2], URDF convention.
    """
    from ruckig import InputParameter, OutputParameter, Result, Ruckig

    otg = Ruckig(6, dt)
    inp, out = InputParameter(6), OutputParameter(6)
    inp.current_position = [float(x) for x in q_start_deg]
    inp.current_velocity = [0.0] * 6
    inp.current_acceleration = [0.0] * 6
    inp.target_position = [float(x) for x in q_goal_deg]
    inp.target_velocity = [0.0] * 6
    inp.target_acceleration = [0.0] * 6
    inp.max_velocity = list(limits.vel)
    inp.max_acceleration = list(limits.acc)
    inp.max_jerk = list(limits.jerk)
    p, v, a = [list(inp.current_position)], [[0.0] * 6], [[0.0] * 6]
    while True:
        res = otg.update(inp, out)
        if res not in (Result.Working, Result.Finished):
            raise PlanningError(f"Ruckig failed with {res}")
        p.append(list(out.new_position))
        v.append(list(out.new_velocity))
        a.append(list(out.new_acceleration))
        if res == Result.Finished:
            break
        out.pass_to_input(inp)
    # Velocities/accelerations map like positions (the coupling is linear), minus nothing.
    return JointTrajectory(dt=dt, positions=wire_to_urdf(np.array(p), j23_factor),
                           velocities=wire_to_urdf(np.array(v), j23_factor),
                           accelerations=wire_to_urdf(np.array(a), j23_factor),
                           segments=[("move", 0, len(p))])


def plan_move(driver, q_start_deg, q_goal_deg, speed: float | None = None,
              retries: int = 6, slowdown: float = 0.8) -> JointTrajectory:
    """Plan a joint move for a J519-family ``driver`` between wire poses [deg].

    Uses the planner (``cell.motion.trajectory.plan_joint_move`` with the joint limits that
    ``check_trajectory`` enforces, URDF convention) and then the driver's wire-side check
    against the controller's limits; when the J2/J3 coupling pushes FANUC J3 over them, the
    move is re-planned at ``slowdown`` x the speed override, up to ``retries`` times. Without
    the planner module, :func:`plan_wire_move` plans on the wire side directly.

    ``speed`` in (0, 1]: the speed override (default ``motion.yaml`` ``speed_override``).
    """
    from .errors import ControllerLimitsExceeded

    try:
        from cell.config import CELL_YAML
        from cell.configs import load_all
        from cell.motion.trajectory import plan_joint_move
    except ImportError:
        s = 1.0 if speed is None else speed
        m = driver.config.plan_margin
        lim = driver.limits
        lim = AxisLimits(lim.vel * m * s, lim.acc * m * s ** 2, lim.jerk * m * s ** 3,
                         lim.pos_ulp)
        return plan_wire_move(q_start_deg, q_goal_deg, lim, driver.cycle_s, driver.j23_factor)
    s = load_all(CELL_YAML).motion.speed_override if speed is None else float(speed)
    q0 = wire_to_urdf(np.asarray(q_start_deg, float), driver.j23_factor)
    q1 = wire_to_urdf(np.asarray(q_goal_deg, float), driver.j23_factor)
    limits = driver.planner_limits()
    violation = None
    for _ in range(retries + 1):
        traj = plan_joint_move(q0, q1, limits, driver.cycle_s, s)
        violation = driver.wire_violation(traj)
        if violation is None:
            return traj
        s *= slowdown
    raise ControllerLimitsExceeded(f"no plan within the controller limits: {violation.describe()}")


def move_to(driver, target_deg, speed: float | None = None) -> dict:
    """Move a connected J519-family driver to ``target_deg`` (6,) [deg] FANUC convention.

    Raises the named error of whatever went wrong (target out of limits, controller alarm,
    lost controller, ...). Returns a JSON-able summary once the controller reports the target
    at standstill.
    """
    from .errors import MotionAborted, MotionTimeout, NotSupported
    from .stream_motion import J519Driver
    from .validation import check_joints, check_target

    if not isinstance(driver, J519Driver):
        raise NotSupported(f"backend {driver.backend} cannot stream trajectories")
    target = check_joints(target_deg, "target")
    check_target(wire_to_urdf(target, driver.j23_factor), "target")
    start = driver.wire_joints()
    traj = plan_move(driver, start, target, speed)
    result = driver.execute(traj)
    if result.outcome != "completed":
        raise MotionAborted(f"motion {result.outcome} before the target")
    final = driver.wire_joints()
    err = float(np.max(np.abs(final - target)))
    if err > driver.config.standstill_tolerance_deg:
        raise MotionTimeout(f"controller reports {err:.4f} deg from the target")
    return {"reached": True, "backend": driver.backend, "start_deg": np.round(start, 4).tolist(),
            "final_deg": np.round(final, 4).tolist(), "duration_s": round(traj.duration, 4),
            "commands": result.commands_sent, "late_statuses": result.late_statuses}
