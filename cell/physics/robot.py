"""The simulated cell's robot backend in physics: :class:`PhysicsRobot` has the execute-stage
robot port of :class:`cell.pipeline.robot.SimDriverRobot` (``joints()``,
``run(traj, ctx)``, ``close()``, ``model``) but executes the streamed setpoints on the MuJoCo cell
(:mod:`cell.physics.model`): position-controlled at the trajectory's cycle, gripper open/close
events acting on the force-limited physics gripper, the part on the table as its convex pieces.

The pipeline streams a job in two parts (``cell.pipeline.pipeline``: ``to_pregrasp .. lift`` in
``execute``, ``rotate, return`` in ``post_rotate``); the physics state carries over between them.
The part of a job that contains ``rotate`` reports the ``held`` block at the end of the rotation
(``HeldResult.to_dict()`` keys, slip measured from the end of the close dwell).

Selecting it (``config/cell.yaml`` ``sim.robot: physics``) and making the feeder present settled
parts (:meth:`PhysicsRobot.settle_part`) are changes of ``cell/service`` (see docs/physics.md).
"""

from __future__ import annotations

import time

import numpy as np

from cell.transforms import invert_transform

from .config import PhysicsConfig
from .model import build_cell_model, part_spec
from .sim import PickSimulator, _rot_angle_deg


class PhysicsRobot:
    """Execute-stage robot on the physics cell.

    Parameters
    ----------
    sim : PickSimulator
        The physics cell with the part.
    q_start : array-like, shape (6,)
        The arm's joints at start-up [rad] (the cell comes up at rest there).
    realtime : bool
        Pace the stepping to the wall clock (``sim.time_scale >= 1``); else as fast as it runs.
    """

    backend = "physics"

    def __init__(self, sim: PickSimulator, q_start, realtime: bool = False):
        self.sim = sim
        self.model = sim  # what the arm was driven by (the simulated robots expose their model here)
        self.realtime = bool(realtime)
        self._grip2tcp = None
        self._half = sim.gripper.d_max / 2
        sim.reset(np.asarray(q_start, float), self._half)

    @classmethod
    def start(cls, sim_cfg, mesh, name: str, table_z: float, q_start, cfg: PhysicsConfig, gripper):
        """The physics robot for the simulated cell's part (``mesh`` in the object frame), with
        the physics settings ``cfg`` and the gripper model ``gripper`` (``Configs.physics``,
        ``Configs.gripper``)."""
        g = gripper
        sim = PickSimulator(build_cell_model(cfg, g, table_z, part_spec(name, mesh, cfg)), cfg, g)
        return cls(sim, q_start, realtime=sim_cfg.time_scale >= 1.0)

    # --- the robot port -----------------------------------------------------------------------
    def joints(self) -> np.ndarray:
        return np.asarray(self.sim.data.qpos[self.sim.cell.arm_qpos], float).copy()

    def settle_part(self, rng: np.random.Generator, xy) -> np.ndarray:
        """A new part dropped from a random orientation at ``xy`` [m] (base), at rest; the arm
        stays where it is. Returns object2base (4, 4)."""
        q = self.joints()
        pose = self.sim.settle(rng, xy, q)
        self.sim.place(pose, q, self._half)
        return pose

    def present(self, object2base: np.ndarray) -> np.ndarray:
        """Put a part at the rest pose ``object2base`` (the arm stays); returns its pose after a
        short settle."""
        return self.sim.place(object2base, self.joints(), self._half)

    def part_pose(self) -> np.ndarray:
        return self.sim.object2base()

    def run(self, traj, ctx) -> dict:
        """Track ``traj`` (starts at the arm's joints); gripper events act on the fingers;
        ``ctx`` cancel/abort end the motion at the current cycle (the arm holds there)."""
        from cell.pipeline.errors import JobCancelled

        from .sim import PhysicsError

        s, m, d, c = self.sim, self.sim.model, self.sim.data, self.sim.cell
        cfg, g = s.cfg, s.gripper
        q_now = self.joints()
        if np.max(np.abs(np.asarray(traj.positions[0]) - q_now)) > 1e-3:
            raise PhysicsError("trajectory does not start at the arm's joints "
                               f"(off by {np.degrees(np.max(np.abs(traj.positions[0] - q_now))):.2f} deg)")
        lo, hi = g.d_min / 2, g.d_max / 2
        events = {e.index: e.action for e in traj.gripper_events}
        seg = {name: (a, b) for name, a, b in traj.segments}
        nsub = max(1, int(round(traj.dt / m.opt.timestep)))
        pos, vel = np.asarray(traj.positions), np.asarray(traj.velocities)
        t0 = time.perf_counter()
        held = None
        for k in range(len(pos) - 1):
            if ctx.abort_event.is_set() or ctx.cancel_event.is_set():
                d.ctrl[c.arm_pos_act] = self.joints()
                d.ctrl[c.arm_vel_act] = 0.0
                how = "abort" if ctx.abort_event.is_set() else "cancel"
                raise JobCancelled(f"{'aborted' if how == 'abort' else 'stopped'} during motion", how=how,
                                   commands_sent=k)
            act = events.get(k)
            if act == "open":
                d.ctrl[c.finger_act] = hi  # the pneumatic gripper opens to its stroke end
            elif act == "close":
                d.ctrl[c.finger_act] = lo - cfg.gripper.close_overtravel
            for j in range(nsub):
                a = j / nsub
                d.ctrl[c.arm_pos_act] = pos[k] + a * (pos[k + 1] - pos[k])
                d.ctrl[c.arm_vel_act] = vel[k] + a * (vel[k + 1] - vel[k])
                s.mj.mj_step(m, d)
            if "grasp" in seg and k + 1 == seg["grasp"][1] - 1:
                self._grip2tcp = invert_transform(s.tcp2base()) @ s.object2base()
            if "rotate" in seg and k + 1 == seg["rotate"][1] - 1:
                held = self._held()
            if self.realtime:
                wait = t0 + (k + 1) * traj.dt - time.perf_counter()
                if wait > 0:
                    time.sleep(wait)
            ctx.progress((k + 1) / max(len(pos) - 1, 1), f"physics {(k + 1) * traj.dt:.1f}/{traj.duration:.1f} s")
        rep = {"cycles": len(pos) - 1, "duration_s": time.perf_counter() - t0, "late_statuses": 0,
               "backend": self.backend}
        if held is not None:
            rep["held"] = held
        return rep

    def _held(self) -> dict:
        s, ev = self.sim, self.sim.cfg.evaluate
        cf = s._contacts()
        held = bool(cf["f1"] and cf["f2"] and not cf["part_table"])
        out = {"held": held, "fingers_on_part": [bool(cf["f1"]), bool(cf["f2"])],
               "part_on_table": bool(cf["part_table"]), "penetration_mm": 1000.0 * cf["depth"],
               "penetration": bool(cf["depth"] > ev.penetration_m), "slip_mm": None, "slip_deg": None}
        if self._grip2tcp is not None:
            now = invert_transform(s.tcp2base()) @ s.object2base()
            delta = invert_transform(self._grip2tcp) @ now
            out["slip_mm"] = float(1000.0 * np.linalg.norm(now[:3, 3] - self._grip2tcp[:3, 3]))
            out["slip_deg"] = _rot_angle_deg(delta[:3, :3])
        out["within_slip_limits"] = bool(held and out["slip_mm"] is not None and out["slip_mm"] <= 1000 * ev.slip_max_m
                                         and out["slip_deg"] <= ev.slip_max_deg)
        return out

    def close(self) -> None:
        """Nothing to release (no sockets, no threads)."""
