"""Arm-path collision check of a whole planned grasp trajectory on the physics model.

Kinematic, before any motion: at every ``path_check.stride``-th sample the model is posed (arm
joints, fingers, the part) and MuJoCo's collision detection lists the contacts:

- before the close the part is where it was localised and the fingers are open as the physics
  gripper opens them (the planned opening + ``gripper.open_margin``); a robot geom (arm link,
  palm, flange, finger) on the table or a cell obstacle (``physics.obstacles``), or an arm link /
  the palm / the flange on the part, is a collision (the fingers may touch the part: that is the
  grasp);
- from the close on the part rides with the gripper at the planned ``gripper2object``; any robot
  geom on the table or an obstacle, the held part in an obstacle, or the held part more than
  ``path_check.part_table_tolerance`` into the table, is a collision (the part starts on the
  table, so touching it is not).

:func:`checked_grasp_motion` runs ``plan_grasp_motion`` with this check as its ``accept``: every
arm branch (pre-grasp IK solution, nearest first) x post-rotation sense is planned until one is
collision-free; none = the job is refused by name (:class:`ArmPathCollision`) before anything
moves.
"""

from __future__ import annotations

import numpy as np

from cell.transforms import invert_transform

from .sim import PhysicsError


class ArmPathCollision(PhysicsError):
    """Every planned trajectory sweeps the arm, the gripper or the held part through the table
    or the part."""

    code = "arm_path_collision"


def first_collision(sim, traj, object2base: np.ndarray, gripper2object: np.ndarray, opening: float,
                    stride: int, part_table_tolerance: float, internal: bool = False) -> dict | None:
    """The first colliding sample of ``traj`` on ``sim``'s model (kinematic poses only), or None.

    Parameters
    ----------
    sim : cell.physics.sim.PickSimulator
        Its model is used with a scratch ``MjData`` (the simulation state is not touched).
    traj : JointTrajectory
    object2base : ndarray (4, 4)
        The localised part pose [m].
    gripper2object : ndarray (4, 4)
        The planned grasp.
    opening : float
        Planned opening [m].
    internal : bool
        Internal grasp (the fingers open against a bore).
    stride : int
        Check every ``stride``-th sample (and the last).

    Returns
    -------
    dict or None
        ``{"index", "segment", "time_s", "pair": [geom, geom], "depth_mm"}``.
    """
    mj, m, c = sim.mj, sim.model, sim.cell
    d = mj.MjData(m)
    close = min((e.index for e in traj.gripper_events if e.action == "close"), default=len(traj.positions))
    g = sim.gripper
    lo, hi = g.d_min / 2, g.d_max / 2
    # open as the physics gripper opens before the close; at the planned opening once closed
    open_half, closed_half = sim.open_half(opening, internal), float(np.clip(opening / 2, lo, hi))
    robot = sim._robot
    arm_or_palm = sim._arm_or_palm
    table, part, obstacle = sim._table, sim._part, sim.cell.geoms["obstacle"]
    env = table | obstacle
    object2gripper = invert_transform(gripper2object)
    seg_of = np.empty(len(traj.positions), dtype=object)
    for name, a, b in traj.segments:
        seg_of[a:b] = name
    idx = list(range(0, len(traj.positions), max(1, stride)))
    if idx[-1] != len(traj.positions) - 1:
        idx.append(len(traj.positions) - 1)
    q = np.zeros(4)
    for k in idx:
        d.qpos[:] = m.qpos0
        d.qpos[c.arm_qpos] = traj.positions[k]
        held = k >= close
        d.qpos[c.finger_qpos] = closed_half if held else open_half
        if held:
            # the part's pose follows the TCP: forward kinematics first, then place the part
            mj.mj_kinematics(m, d)
            s = c.tcp_site
            tcp2base = np.eye(4)
            tcp2base[:3, :3] = d.site_xmat[s].reshape(3, 3)
            tcp2base[:3, 3] = d.site_xpos[s]
            o2b = tcp2base @ object2gripper
        else:
            o2b = object2base
        a = c.part_qpos
        mj.mju_mat2Quat(q, np.ascontiguousarray(o2b[:3, :3]).ravel())
        d.qpos[a:a + 3], d.qpos[a + 3:a + 7] = o2b[:3, 3], q
        mj.mj_kinematics(m, d)
        mj.mj_collision(m, d)
        for i in range(d.ncon):
            g1, g2, dist = int(d.contact.geom1[i]), int(d.contact.geom2[i]), float(d.contact.dist[i])
            pair = {g1, g2}
            hit = False
            if pair & env and pair & robot:
                hit = dist < 0.0
            elif pair & table and pair & part:
                hit = held and dist < -part_table_tolerance
            elif pair & obstacle and pair & part:
                hit = held and dist < 0.0  # the part rests on the table, never in an obstacle
            elif pair & part and pair & arm_or_palm:
                hit = dist < 0.0
            if hit:
                names = [mj.mj_id2name(m, mj.mjtObj.mjOBJ_GEOM, x) for x in (g1, g2)]
                return {"index": int(k), "segment": seg_of[k], "time_s": k * traj.dt, "pair": names,
                        "depth_mm": -1000.0 * dist}
    return None


def checked_grasp_motion(planner, sim, loc, grasp, stride: int, part_table_tolerance: float):
    """The service's trajectory stage (``plan_grasp_motion`` + ``check_trajectory`` at the cell's
    speed) with :func:`first_collision` as the motion planner's ``accept``: the first arm branch x
    rotation sense whose whole trajectory is clear wins.

    Parameters
    ----------
    planner : cell.physics.pick.ServicePlanner
    sim : PickSimulator
    loc : Localisation
    grasp : Grasp

    Returns
    -------
    (JointTrajectory, list of dict)
        The trajectory and the rejected candidates before it (``branch``, ``rotation``, the hit).

    Raises
    ------
    ArmPathCollision
        Every plannable candidate collides (the job is refused before any motion).
    CartesianPathInfeasible, UnreachablePose
        The motion stage's own refusals (nothing plannable at all).
    """
    from cell.motion.errors import CartesianPathInfeasible
    from cell.motion.trajectory import check_trajectory, plan_grasp_motion

    cell = planner.cell
    internal = bool(grasp.core[1].internal) if grasp.core and grasp.core[1] is not None else False
    rejected: list = []

    def accept(traj):
        hit = first_collision(sim, traj, loc.object2base, grasp.gripper2object, grasp.width, stride,
                              part_table_tolerance, internal)
        if hit is not None:
            rejected.append(hit)
        return hit

    speed = float(np.clip(cell.motion_cfg.speed_override, 1e-3, 1.0))
    try:
        traj = plan_grasp_motion(loc.object2base @ grasp.gripper2object, cell.robot.joints(),
                                 cell.gripper.gripper2flange, kin=cell.kin, config=cell.motion_cfg,
                                 limits=cell.limits, dt=cell.dt, speed_override=speed, accept=accept)
    except CartesianPathInfeasible as e:
        cands = e.detail.get("rejected") or []
        if not cands:
            raise
        raise ArmPathCollision("every planned trajectory collides: "
                               + "; ".join(f"branch {h['branch']} rotation {h['rotation']}: {h['pair']} in {h['segment']}"
                                           for h in cands), candidates=cands) from e
    check_trajectory(traj, cell.limits, cell.motion_cfg.check_tolerance)
    return traj, rejected
