"""The simulated cell's robot backend in physics: :class:`PhysicsRobot` has the execute-stage
robot port of :class:`cell.pipeline.robot.SimDriverRobot` (``joints()``,
``run(traj, ctx)``, ``close()``, ``model``) but executes the streamed setpoints on the MuJoCo cell
(:mod:`cell.physics.model`): position-controlled at the trajectory's cycle, gripper open/close
events acting on the force-limited physics gripper, the part on the table as its convex pieces.

The pipeline streams a job in two parts (``cell.pipeline.pipeline``: ``to_pregrasp .. lift`` in
``execute``, ``rotate, return`` in ``post_rotate``); the physics state carries over between them.
The part of a job that contains ``rotate`` reports the ``held`` block at the end of the rotation
(``HeldResult.to_dict()`` keys, slip measured from the end of the close dwell).

The simulated cell runs the physics behind its J519 controller instead (``config/cell.yaml``
``sim.arm: physics``): :class:`PhysicsDriverRobot` is the ``sim`` / ``stream_motion`` driver
robot of :mod:`cell.pipeline.robot` whose controller model's servo (:class:`PhysicsServo`) is
the physics cell. Every setpoint still goes through the J519 driver and the controller model
(their checks, stop, abort, e-stop); the physics arm tracks what the controller consumed, cycle
by cycle, and the gripper follows the controller's digital outputs. :class:`PhysicsRobot` runs a
trajectory on the physics directly (no driver), for tests of the physics alone.
"""

from __future__ import annotations

import threading
import time

import numpy as np

from cell.pipeline.robot import J519SimRobot, SimDriverRobot
from cell.transforms import invert_transform
from drivers.robot.wire import wire_to_urdf

from .config import PhysicsConfig
from .model import build_cell_model, part_spec
from .pathcheck import first_collision
from .pathcheck import prepare as prepare_path_check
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
                s.held_wall(False)
            elif act == "close":
                d.ctrl[c.finger_act] = lo - cfg.gripper.close_overtravel
                s.held_wall(True)  # the robot's pieces from the close on, as PickSimulator.run_pick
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
        return held_report(self.sim, self._grip2tcp)

    def close(self) -> None:
        """Nothing to release (no sockets, no threads)."""


def held_report(sim: PickSimulator, grip2tcp) -> dict:
    """The job result's ``held`` block now: both fingers on the part and the part off the table,
    its slip relative to the TCP since ``grip2tcp`` (object pose in the TCP frame (4, 4) at the
    end of the close dwell; None: never gripped) [mm], [deg], penetration, and whether the slip is
    within ``evaluate.slip_max_m`` / ``slip_max_deg``."""
    ev = sim.cfg.evaluate
    cf = sim._contacts()
    held = bool(cf["f1"] and cf["f2"] and not cf["part_table"])
    out = {"held": held, "fingers_on_part": [bool(cf["f1"]), bool(cf["f2"])],
           "part_on_table": bool(cf["part_table"]), "penetration_mm": 1000.0 * cf["depth"],
           "penetration": bool(cf["depth"] > ev.penetration_m), "slip_mm": None, "slip_deg": None}
    if grip2tcp is not None:
        now = invert_transform(sim.tcp2base()) @ sim.object2base()
        delta = invert_transform(grip2tcp) @ now
        out["slip_mm"] = float(1000.0 * np.linalg.norm(now[:3, 3] - grip2tcp[:3, 3]))
        out["slip_deg"] = _rot_angle_deg(delta[:3, :3])
    out["within_slip_limits"] = bool(held and out["slip_mm"] is not None and out["slip_mm"] <= 1000 * ev.slip_max_m
                                     and out["slip_deg"] <= ev.slip_max_deg)
    return out


class PhysicsServo:
    """The arm behind the simulated J519 controller (``ControllerModel.servo``): the physics cell.

    Once per controller cycle of a started session :meth:`follow` gets the commanded joints and
    steps the physics one cycle toward them (position and velocity setpoints interpolated over the
    cycle's physics steps, as a servo between two interpolator points); the gripper follows the
    controller's digital outputs. ``marks`` (:meth:`begin`) run when the n-th command of a stream
    has been tracked, in the controller's thread, with the physics lock held.

    Parameters
    ----------
    sim : PickSimulator
    cycle_s : float
        The controller cycle [s].
    j23_factor : float
        FANUC J2/J3 coupling of the wire convention (``driver.yaml``).
    do_open, do_close : int
        The gripper's digital outputs (``driver.yaml`` ``gripper``).
    """

    def __init__(self, sim: PickSimulator, cycle_s: float, j23_factor: float, do_open: int, do_close: int):
        self.sim = sim
        self.cycle_s = float(cycle_s)
        self.j23_factor = float(j23_factor)
        self.do_open, self.do_close = int(do_open), int(do_close)
        # the physics state is touched by the controller's thread (follow) and the feeder's
        # (settle_part): one lock, never held across anything but MuJoCo calls
        self.lock = threading.Lock()
        self.nsub = max(1, int(round(cycle_s / sim.model.opt.timestep)))
        self.count = 0
        self.cycles = 0
        self._marks: dict = {}
        self._q_prev: np.ndarray | None = None

    def begin(self, marks: dict) -> None:
        """A new stream: command counting from 0, ``marks`` {command count: callable()}."""
        with self.lock:
            self.count = 0
            self._marks = dict(marks)
            self._q_prev = None

    def follow(self, joints_deg, do_bits: dict, new_command: bool) -> None:
        s, m, d, c = self.sim, self.sim.model, self.sim.data, self.sim.cell
        q = wire_to_urdf(np.asarray(joints_deg, float), self.j23_factor)
        with self.lock:
            if do_bits.get(self.do_close):
                d.ctrl[c.finger_act] = s.gripper.d_min / 2 - s.cfg.gripper.close_overtravel
                s.held_wall(True)  # the robot's pieces from the close on, as PickSimulator.run_pick
            elif do_bits.get(self.do_open):
                d.ctrl[c.finger_act] = s.gripper.d_max / 2  # the pneumatic gripper opens to its stroke end
                s.held_wall(False)
            q_prev = q if self._q_prev is None else self._q_prev
            vel = (q - q_prev) / self.cycle_s
            for j in range(self.nsub):
                a = (j + 1) / self.nsub
                d.ctrl[c.arm_pos_act] = q_prev + a * (q - q_prev)
                d.ctrl[c.arm_vel_act] = vel
                s.mj.mj_step(m, d)
            self._q_prev = q
            self.cycles += 1
            if new_command:
                self.count += 1
                mark = self._marks.pop(self.count, None)
                if mark is not None:
                    mark()


class _PhysicsArm:
    """The physics cell behind a simulated J519 driver robot (mixed into its class)."""

    backend_arm = "physics"

    def _attach_physics(self, sim: PickSimulator, dcfg, cycle_s: float) -> None:
        self.sim = sim
        self.servo = PhysicsServo(sim, cycle_s, dcfg.j23_factor, dcfg.gripper.do_open, dcfg.gripper.do_close)
        self._half = sim.gripper.d_max / 2
        sim.reset(self.joints(), self._half)
        self._grip2tcp = None
        self._held_now = None
        self.model.servo = self.servo

    @staticmethod
    def _physics(cfg: PhysicsConfig, gripper, mesh, name: str, table_z: float) -> PickSimulator:
        # the cell obstacles of physics.yaml are in the cell (and so in the arm-path check)
        sim = PickSimulator(build_cell_model(cfg, gripper, table_z, part_spec(name, mesh, cfg), cfg.obstacles),
                            cfg, gripper)
        prepare_path_check(sim)  # the arm-path check's model copies, at start rather than in the first job
        return sim

    # --- the feeder's side ----------------------------------------------------------------
    def settle_part(self, rng: np.random.Generator, xy, rotation=None) -> np.ndarray:
        """A new part dropped at ``xy`` [m] (base) from ``rotation`` (3, 3; None: random) comes
        to rest on the table; the arm stays where it is, the gripper opens. Returns object2base."""
        with self.servo.lock:
            q = np.asarray(self.sim.data.qpos[self.sim.cell.arm_qpos], float).copy()
            pose = self.sim.settle(rng, xy, q, rotation)
            self.sim.place(pose, q, self._half)
            return self.sim.object2base()

    def part_pose(self) -> np.ndarray:
        """The part's pose in physics, object2base (4, 4) [m]."""
        with self.servo.lock:
            return self.sim.object2base()

    # --- the robot port -------------------------------------------------------------------
    def run(self, traj, ctx) -> dict:
        """The driver streams ``traj``; the physics tracks it. The part of a job that holds the
        ``rotate`` segment reports ``held`` at the rotation's end (slip since the close dwell's end)."""
        seg = {name: (a, b) for name, a, b in traj.segments}
        marks = {}
        if "grasp" in seg:
            marks[seg["grasp"][1] - 1] = self._mark_grasp
        self._held_now = None
        if "rotate" in seg:
            marks[seg["rotate"][1] - 1] = self._mark_held
        self.servo.begin(marks)
        rep = super().run(traj, ctx)
        rep["arm"] = self.backend_arm
        if self._held_now is not None:
            rep["held"] = self._held_now
        return rep

    def path_collision(self, traj, object2base: np.ndarray, gripper2object: np.ndarray, opening: float,
                       internal: bool = False) -> dict | None:
        """The arm-path check of ``traj`` on this cell's model (kinematic, on a scratch state:
        the running physics is not touched): the first colliding sample, or None
        (:func:`cell.physics.pathcheck.first_collision`, ``path_check`` settings)."""
        pc = self.sim.cfg.path_check
        return first_collision(self.sim, traj, object2base, gripper2object, opening, pc.stride,
                               pc.part_table_tolerance, internal, pc.screen_clearance_m)

    def _mark_grasp(self) -> None:
        self._grip2tcp = invert_transform(self.sim.tcp2base()) @ self.sim.object2base()

    def _mark_held(self) -> None:
        self._held_now = held_report(self.sim, self._grip2tcp)

    def health(self) -> dict:
        return {**super().health(), "arm": self.backend_arm, "physics_cycles": self.servo.cycles}


class PhysicsDriverRobot(_PhysicsArm, SimDriverRobot):
    """The ``sim`` driver robot (in-process J519 controller) with the physics cell as its arm."""

    @classmethod
    def start(cls, sim_cfg, dcfg, limits, *, physics: PhysicsConfig, gripper, mesh, name: str,
              table_z: float) -> "PhysicsDriverRobot":
        """``SimDriverRobot.start`` plus the physics cell of the part ``mesh`` (object frame,
        ``name`` for its published mass) on the table at ``table_z`` [m] (base)."""
        sim = cls._physics(physics, gripper, mesh, name, table_z)
        robot = super().start(sim_cfg, dcfg, limits)
        robot._attach_physics(sim, dcfg, sim_cfg.dt)
        return robot


class PhysicsJ519Robot(_PhysicsArm, J519SimRobot):
    """The ``stream_motion`` driver robot (UDP J519 simulator) with the physics cell as its arm."""

    @classmethod
    def start(cls, sim_cfg, dcfg, limits, *, physics: PhysicsConfig, gripper, mesh, name: str,
              table_z: float) -> "PhysicsJ519Robot":
        sim = cls._physics(physics, gripper, mesh, name, table_z)
        robot = super().start(sim_cfg, dcfg, limits)
        try:
            robot._attach_physics(sim, dcfg, sim_cfg.dt)
        except BaseException:
            robot.close()
            raise
        return robot
