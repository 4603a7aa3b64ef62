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
