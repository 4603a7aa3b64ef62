"""A pick planned by the service's own code and executed in the physics cell.

:class:`ServicePlanner` is :class:`cell.service.pipeline.PipelineCell` (the stages the cell
runs for a job: ``plan`` = LfD-ISF, ``escape`` = the Fig. 1 collision loop with force closure,
``trajectory`` = ``plan_grasp_motion`` + ``check_trajectory``) without a camera: the localised
pose is handed in (the true placement with noise, or a localiser's answer). It only adds a way
to hand in a :class:`~cell.grasp.skill.Skill` that the service's skill records cannot express (an
operator's painted region) and the ISF baseline (no demonstration).

:class:`PhysicsPicker` settles a part, places it, plans on the (noisy) pose and runs the planned
trajectory in physics (:class:`cell.physics.sim.PickSimulator`) on the true pose.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from cell.errors import CellError
from cell.transforms import make_transform, rotation_from_rotvec

from .config import PhysicsConfig, load_physics_config
from .model import build_cell_model, part_spec
from .sim import HeldResult, PickSimulator

UNREACHABLE_CODES = ("unreachable_pose", "cartesian_path_infeasible")


class _Home:
    """The execute-stage robot port as far as planning needs it: the arm's current joints."""

    def __init__(self, q):
        self._q = np.asarray(q, float)

    def joints(self) -> np.ndarray:
        return self._q.copy()


def _ctx():
    from cell.service.stages import StageContext

    return StageContext("bench", lambda f, m: None)


class ServicePlanner:
    """The service's plan / escape / trajectory stages for one part (no camera, no robot).

    Parameters
    ----------
    model : cell.model.object.ObjectModel
    table_z : float
        Table top in the base frame [m].
    q_home : array-like, shape (6,)
        The arm's joints at the start of every job [rad].
    """

    def __init__(self, model, table_z: float, q_home):
        from cell.service.config import load_cell_config
        from cell.service.pipeline import PipelineCell

        ccfg = load_cell_config()

        class _Cell(PipelineCell):
            def skill(self, rec):
                # a prebuilt Skill (painted region of an operator demo) passes through
                return rec["_skill"] if "_skill" in rec else super().skill(rec)

        nominal = make_transform(np.eye(3), [0.0, 0.0, table_z])
        self.cell = _Cell(None, _Home(q_home), [model], np.eye(4), table_z, {model.name: nominal},
                          ccfg.sim.dt, ccfg.localise, ccfg.grasp)
        self.model = model
        self.gripper = self.cell.gripper

    def localisation(self, object2base: np.ndarray):
        from cell.service.stages import Localisation

        return Localisation(self.model.name, np.asarray(object2base, float), 0.0, 0, self.model)

    def plan(self, object2base: np.ndarray, skill_record: dict):
        """plan -> escape -> trajectory as the service runs them. Returns (Grasp, trajectory)."""
        ctx = _ctx()
        loc = self.localisation(object2base)
        grasp = self.cell.plan(loc, skill_record, ctx)
        grasp = self.cell.escape(loc, grasp, ctx)
        traj = self.cell.trajectory(loc, grasp, ctx)
        return grasp, traj

    def plan_isf(self, object2base: np.ndarray):
        """The ISF baseline (no demonstration) through the same collision loop (against the part
        and the table, force closure required) and the same trajectory stage."""
        from cell.collision.minkowski import Floor
        from cell.collision.planner import plan_collision_free
        from cell.grasp.isf import plan_isf
        from cell.service.errors import GraspNotForceClosure
        from cell.service.stages import Grasp

        ctx = _ctx()
        loc = self.localisation(object2base)
        c = self.cell
        scene = c.parts[self.model.name].collision
        o2b = loc.object2base
        scene.floor = Floor(o2b[:3, :3].T @ np.array([0.0, 0.0, 1.0]), c.table_z - float(o2b[2, 3]),
                            scene.cfg.floor.clearance)
        res = plan_isf(self.model, self.gripper, c.planner_cfg)
        safe = plan_collision_free(scene, c.planner_cfg, res.gripper2object, res.opening, internal=False,
                                   skill=None, use_approach=False, method="isf")
        fc = safe.force_closure
        if c.grasp_cfg.require_force_closure and not fc.force_closure:
            raise GraspNotForceClosure(f"the collision-free grasp is not in force closure ({fc.reason})",
                                       reason=fc.reason)
        r = safe.grasp
        grasp = Grasp(r.gripper2object, r.opening, 1.0, extra={"method": "isf", "region_fallback": False},
                      core=(r, None))
        return grasp, c.trajectory(loc, grasp, ctx)


def failure_code(e: Exception) -> str:
    """A planning error as a bench reason: ``unreachable`` or ``plan_refused:<code>``."""
    code = getattr(e, "code", type(e).__name__)
    return "unreachable" if code in UNREACHABLE_CODES else f"plan_refused:{code}"


@dataclass
class PickSample:
    """One (demo, placement) sample: where the part lay, what was planned, what physics said."""

    object: str
    demo: str
    method: str
    placement: int
    object2base_true: list
    object2base_planned: list
    success: bool
    reason: str | None
    held: dict | None = None
    grasp: dict | None = None
    plan_s: float = 0.0
    physics_s: float = 0.0
    extra: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return {"object": self.object, "demo": self.demo, "method": self.method, "placement": self.placement,
                "success": self.success, "reason": self.reason, "held": self.held, "grasp": self.grasp,
                "object2base_true": self.object2base_true, "object2base_planned": self.object2base_planned,
                "plan_s": round(self.plan_s, 3), "physics_s": round(self.physics_s, 3), **self.extra}


class PhysicsPicker:
    """Physics cell + service planner for one part.

    Parameters
    ----------
    name : str
    mesh : trimesh.Trimesh
        The part, object frame [m].
    model : cell.model.object.ObjectModel
        The planner's model of the same mesh.
    table_z : float
    cfg : PhysicsConfig, optional
    """

    def __init__(self, name: str, mesh, model, table_z: float, cfg: PhysicsConfig | None = None):
        from cell.motion.trajectory import load_motion_config

        self.cfg = cfg or load_physics_config()
        self.q_home = np.asarray(load_motion_config().home_joints, float)
        self.planner = ServicePlanner(model, table_z, self.q_home)
        self.gripper = self.planner.gripper
        self.spec = part_spec(name, mesh, self.cfg)
        self.sim = PickSimulator(build_cell_model(self.cfg, self.gripper, table_z, self.spec), self.cfg, self.gripper)
        self.table_z = float(table_z)

    def stable_pose(self, rng: np.random.Generator, xy) -> np.ndarray:
        """A rest pose of the part from a random orientation (settled in physics)."""
        return self.sim.settle(rng, xy, self.q_home)

    @staticmethod
    def placed(rest_object2base: np.ndarray, yaw: float, xy) -> np.ndarray:
        """A rest pose turned by ``yaw`` [rad] about the vertical through its origin and moved to
        ``xy`` (base frame [m]): still at rest on the flat table."""
        out = rest_object2base.copy()
        out[:3, :3] = rotation_from_rotvec([0.0, 0.0, yaw]) @ rest_object2base[:3, :3]
        out[0, 3], out[1, 3] = xy
        return out

    def execute(self, object2base_true: np.ndarray, grasp, traj) -> HeldResult:
        """Place the part at its true rest pose and run the trajectory in physics."""
        self.sim.place(object2base_true, traj.positions[0], self.gripper.d_max / 2)
        internal = bool(grasp.core[1].internal) if grasp.core and grasp.core[1] is not None else False
        return self.sim.run_pick(traj, grasp.width, internal=internal)

    def pick(self, object2base_true: np.ndarray, object2base_planned: np.ndarray, skill_record: dict | None):
        """Plan on ``object2base_planned`` (``skill_record`` None = ISF), execute on the truth.

        Returns
        -------
        (reason or None, HeldResult or None, grasp or None, plan_s, physics_s)
        """
        t0 = time.perf_counter()
        try:
            if skill_record is None:
                grasp, traj = self.planner.plan_isf(object2base_planned)
            else:
                grasp, traj = self.planner.plan(object2base_planned, skill_record)
        except CellError as e:
            return failure_code(e), None, None, time.perf_counter() - t0, 0.0
        t1 = time.perf_counter()
        held = self.execute(object2base_true, grasp, traj)
        return held.reason, held, grasp, t1 - t0, time.perf_counter() - t1
