"""The cell's pipeline on any camera and robot: :class:`PipelineCell` implements
:class:`~cell.pipeline.stages.CellStages` with the product's own code, given

- a started camera (``read() -> RGBDFrame``; ``drivers.camera.open_camera``) and its
  ``camera2base`` extrinsic,
- an execute-stage robot (``joints()``, ``run(traj, ctx)``, optional ``wire_violation``, ``close``;
  :class:`cell.pipeline.robot.DriverRobot` over a ``drivers.robot`` driver),
- the object models it may handle (meshes in metres, object frame standing on z = 0),
- the table plane (base ``z = table_z``) and each part's nominal placement on it (the guess of the
  ICP fast path).

Stages (the same for the simulated and the hardware cell):

- teach: hand landmarks in the camera frame -> object frame through the localised pose (the
  demonstrator's hand masked out of the depth, ``cell.perception.teach.hand_mask``) ->
  ``cell.grasp.skill.skill_from_hand``; or a contact region on the model -> ``Skill.from_region``;
- localise: :class:`cell.perception.part_localiser.PartLocaliser` (ICP from the last / expected pose,
  the perception area's FPFH + RANSAC + ICP as fallback);
- plan: LfD-ISF, ``cell.grasp.isf.plan_lfd``;
- escape: the collision area's Fig. 1 loop, ``cell.collision.planner.plan_collision_free``,
  against the part and the table plane, with its force-closure test; then the final grasp's
  lever about the part's centre of mass (``grasp.final_lever``: re-planned slid toward it when
  gravity's torque is over the pads' torsional friction);
- trajectory: ``cell.motion.trajectory.plan_grasp_motion`` + ``check_trajectory`` (and the
  driver's wire-side limit check, re-planned slower if the J2/J3 coupling exceeds it);
- execute / post_rotate: the trajectory's ``to_pregrasp .. lift`` and ``rotate, return`` parts
  streamed by the driver.

The time the camera needs to deliver a frame is booked as device time
(:class:`~cell.pipeline.stages.DeviceTime`), not as localisation compute.
:class:`cell.pipeline.sim.SimCell` specialises it with the sim camera, a simulated feeder and
a simulated robot; :func:`build_hardware_cell` with ``config/camera.yaml``,
``config/driver.yaml`` and a folder of meshes (``config/cell.yaml`` ``hardware``).

Nothing here reads a configuration file by a default name: the composition root
(:func:`cell.service.app.build_stages`) loads :class:`StageParts` once (:func:`load_stage_parts`,
explicit paths) and hands it, with the camera and the robot, to the cell.
"""

from __future__ import annotations

import dataclasses
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from cell.collision.config import CollisionConfig
from cell.collision.minkowski import Floor
from cell.collision.planner import CollisionScene, plan_collision_free
from cell.errors import ConfigError, InvalidDemonstration, PlanningFailed
from cell.grasp.isf import PlannerConfig, approach_error_deg, plan_lfd, prepare_object
from cell.grasp.skill import Skill, SkillLibrary, fit_hand_plane, validate_landmarks
from cell.grasp.variants import (demo_pose, final_lever_m, final_lever_shift, frame_change_deg, internal_entry, lever_bound_m,
                                 plan_variant, planning_symmetries, planning_turns, transformed_skill, upright_tilt)
from cell.hardware import build_driver, load_camera_config, load_driver_config, robot_limits
from cell.model.gripper import ParallelGripper
from cell.model.object import ObjectModel, ObjectSamplingConfig
from cell.motion.errors import ArmPathCollision, CartesianPathInfeasible, UnreachablePose
from cell.motion.kinematics import Kinematics
from cell.motion.trajectory import (MotionConfig, check_trajectory, joint_limits_from, 
                                    plan_grasp_motion)
from cell.perception.localise import LocalisationConfig
from cell.perception.part_localiser import FastPathConfig, PartLocaliser
from cell.perception.scene_match import ClutterLocalisationConfig
from cell.perception.teach import hand_mask
from cell.transforms import invert_transform, make_transform, rotation_from_rotvec, transform_points
from drivers.camera import open_camera
from drivers.robot.limits import RobotLimits
from drivers.robot.types import GripperEvent, JointTrajectory

from .config import GraspStageConfig
from .errors import GraspNotForceClosure, StageFault, UnknownObject
from .robot import DriverRobot
from .stages import Grasp, GraspCore, Localisation, StageContext

EXECUTE_SEGMENTS = ("to_pregrasp", "approach", "grasp", "lift")
POST_SEGMENTS = ("rotate", "return")
MESH_SUFFIXES = (".ply", ".obj", ".stl", ".off", ".glb")
REPO = Path(__file__).resolve().parents[2]  # hardware.objects_dir is relative to the repository root


@dataclass(frozen=True)
class StageParts:
    """What the stages compute with, taken once by the composition root from the cell's
    :class:`~cell.configs.Configs` and handed to the cell.

    ``planner`` is LfD-ISF's configuration, ``kin`` the arm's kinematics, ``motion`` the
    trajectory planner's, ``collision`` the collision loop's, ``sampling`` how object meshes are
    sampled into models, ``localisation``/``clutter_localisation`` the localiser's registration
    settings, ``robot_limits`` what a robot driver of the cell is handed.
    """

    gripper: ParallelGripper
    planner: PlannerConfig
    kin: Kinematics
    motion: MotionConfig
    collision: CollisionConfig
    sampling: ObjectSamplingConfig
    localisation: LocalisationConfig
    clutter_localisation: ClutterLocalisationConfig
    robot_limits: RobotLimits
    grip_force_n: float  # the finger actuators' force per pad [N] (physics.yaml gripper.grip_force): the final lever check's torsion capacity


def stage_parts(configs) -> StageParts:
    """:class:`StageParts` of a loaded cell configuration (:class:`cell.configs.Configs`)."""
    return StageParts(gripper=configs.gripper, planner=configs.planner, kin=Kinematics(configs.robot),
                      motion=configs.motion, collision=configs.collision,
                      sampling=configs.planner.object_sampling, localisation=configs.localisation,
                      clutter_localisation=configs.clutter_localisation,
                      robot_limits=robot_limits(configs), grip_force_n=configs.physics.gripper.grip_force)


def load_stage_parts(cell_yaml: str | Path) -> StageParts:
    """:class:`StageParts` of the cell configuration ``cell_yaml`` (:func:`cell.configs.load_all`)."""
    from cell.configs import load_all

    return stage_parts(load_all(cell_yaml))


@dataclass
class CellPart:
    """One part the cell handles: its model, its localiser, its collision scene, and the
    expected placement (object2base) the fast path starts from."""

    model: ObjectModel
    localiser: PartLocaliser
    collision: CollisionScene
    nominal_object2base: np.ndarray
    last_object2camera: np.ndarray | None = field(default=None)


def _dropped_shift(grasp: Grasp, why: str) -> Grasp:
    """``grasp`` (planned at the demonstrated grasp point) marked as taken instead of the one slid
    toward the centre of mass, and ``why`` (``demo_variant.mass_shift_dropped``)."""
    grasp.extra["demo_variant"] = {**grasp.extra.get("demo_variant", {}), "mass_shift_dropped": why}
    return grasp


def _taken_upright(grasp: Grasp, why: str) -> Grasp:
    """``grasp`` (the demo's upright candidate) marked as taken instead of the demo as mapped,
    and ``why`` (``demo_variant.upright``: the first candidate's refusal or ``region_fallback``)."""
    grasp.extra["demo_variant"] = {**grasp.extra.get("demo_variant", {}), "upright": why}
    return grasp


class PipelineCell:
    """The real pipeline on a camera and a robot (:class:`~cell.pipeline.stages.CellStages`).

    Parameters
    ----------
    camera : drivers.camera.Camera
        Started; ``read()`` gives the next aligned RGB-D frame.
    robot
        Execute-stage robot (``joints()``, ``run(traj, ctx)``; optional ``wire_violation``).
    models : list of ObjectModel
        Parts the cell may handle (object frame standing on z = 0) [m].
    camera2base : ndarray, shape (4, 4)
        Camera optical frame -> robot base [m].
    table_z : float
        Table top height in the base frame [m] (its normal = base +z).
    nominal_object2base : dict of str to ndarray (4, 4)
        Expected placement of each part (guess of the ICP fast path).
    dt : float
        Controller cycle = trajectory sample time [s].
    localise : FastPathConfig
        ``config/cell.yaml`` ``localise``.
    grasp : GraspStageConfig
        ``config/cell.yaml`` ``grasp``.
    parts : StageParts
        Gripper, planner, kinematics, motion and collision configuration (:func:`load_stage_parts`).
    """

    name = "pipeline"

    def __init__(self, camera, robot, models, camera2base: np.ndarray, table_z: float,
                 nominal_object2base: dict, dt: float, localise: FastPathConfig,
                 grasp: GraspStageConfig, parts: StageParts):
        if not models:
            raise ConfigError("the cell has no object models")
        self.grasp_cfg = grasp
        self.gripper = parts.gripper
        self.grip_force_n = float(parts.grip_force_n)
        self.force_closure_mu = float(parts.collision.force_closure.mu)
        self.planner_cfg = parts.planner
        self.kin = parts.kin
        self.motion_cfg = parts.motion
        self.limits = joint_limits_from(self.kin.robot, self.motion_cfg)
        self.dt = float(dt)
        self.table_z = float(table_z)
        self.camera2base = np.asarray(camera2base, float)
        self.skills = SkillLibrary(self.gripper.d1, self.gripper.d2)
        self.parts: dict[str, CellPart] = {}
        for m in models:
            # sphere decomposition of the part (cached on disk by the collision area) + the gripper
            self.parts[m.name] = CellPart(m, PartLocaliser(m, localise, parts.localisation, parts.clutter_localisation),
                                          CollisionScene(m, self.gripper, parts.collision),
                                          np.asarray(nominal_object2base[m.name], float))
        # Per-object work and first imports at start, never inside a job: the planner's trees
        # (cell.grasp.isf.prepare_object) and the trajectory stage's solver.
        self._symmetry_cache: dict = {}  # name -> equivalents; ("turns", name) -> revolute turns
        for part in self.parts.values():
            prepare_object(part.model, self.planner_cfg, clusters=False)
            self._symmetries(part.model)  # the plan stage's symmetric equivalents (a surface scan per part)
            self._turns(part.model)  # ... and a revolute part's turns about its axis (another scan)
        import ruckig  # noqa: F401
        first = self.parts[models[0].name]
        # the part the pendant shows (stages.model); the only one on the simulated cell
        self.model, self.localiser, self.collision = first.model, first.localiser, first.collision
        self._camera = camera
        # The camera, the part state and the last poses are shared by the executor thread and
        # other callers (the pendant's camera picture and teach preview): one at a time.
        self._lock = threading.RLock()
        # The collision scenes' table plane is set per plan: a job and a pendant preview plan one
        # at a time (never taken on the stop path).
        self._plan_lock = threading.Lock()
        self._post = None  # the rotate/return part of the trajectory being executed
        self.last_trajectory = None  # the last planned JointTrajectory (checked)
        self._traj_info: dict = {}
        self.robot = robot
        # the arm-path check of the trajectory stage: path_check(object_id, traj, object2base,
        # gripper2object, opening, internal) -> first collision or None; set by the cell's builder
        self.path_check = None

    # --- hardware hooks (the simulated cell overrides them) --------------------------------
    def _before_capture(self) -> None:
        """Called before a frame is taken for localisation or teaching."""

    def _feed(self, ctx: StageContext) -> None:
        """:meth:`_before_capture`, booked as device time (the feeder is hardware)."""
        t0 = time.perf_counter()
        self._before_capture()
        ctx.add_device_time(time.perf_counter() - t0)

    def _after_lift(self) -> None:
        """Called once the part was lifted off the table."""

    def _grab(self, hand_landmarks_camera: np.ndarray | None):
        """One frame of the camera (the demonstrator's hand is really in front of it)."""
        return self._camera.read()

    def capture(self, ctx: StageContext, hand_landmarks_camera: np.ndarray | None = None):
        """One RGB-D frame of the camera; the wait for it is booked as device time."""
        t0 = time.perf_counter()
        with self._lock:
            frame = self._grab(hand_landmarks_camera)
        ctx.add_device_time(time.perf_counter() - t0)
        return frame

    def _table_in_camera(self) -> tuple[np.ndarray, float]:
        """The table top ``n · x + d = 0`` in the camera frame, ``n`` towards the camera."""
        r, t = self.camera2base[:3, :3], self.camera2base[:3, 3]
        n = r.T @ np.array([0.0, 0.0, 1.0])
        return n, float(t[2] - self.table_z)

    def _expected_object2camera(self, part: CellPart) -> np.ndarray:
        return invert_transform(self.camera2base) @ part.nominal_object2base

    def _reachable(self, part: CellPart, object2camera: np.ndarray) -> bool:
        """Whether the arm can reach over an instance of ``part`` at ``object2camera`` (4, 4):
        a TCP pointing straight down at the top of the part above its centre has an IK solution
        within the joint limits for one of ``grasp.reach_yaws_deg``. Among several instances in
        clutter the localiser takes the most visible reachable one."""
        object2base = self.camera2base @ np.asarray(object2camera, float)
        pts = transform_points(object2base, part.model.points)
        top = np.array([*pts[:, :2].mean(axis=0), pts[:, 2].max()])
        for yaw in np.radians(self.grasp_cfg.reach_yaws_deg):
            c, s = np.cos(yaw), np.sin(yaw)
            down = np.array([[c, s, 0.0], [s, -c, 0.0], [0.0, 0.0, -1.0]])  # z down, x at yaw
            try:
                self.kin.ik_tcp(make_transform(down, top), self.gripper.gripper2flange)
                return True
            except UnreachablePose:
                continue
        return False

    def _find(self, frame, ctx: StageContext, part: CellPart | None = None, exclude_mask=None):
        part = part or self.parts[self.model.name]
        with self._lock:
            pose = part.localiser.localise(frame, [part.last_object2camera, self._expected_object2camera(part)],
                                           self._table_in_camera(), exclude_mask,
                                           reachable=lambda o2c: self._reachable(part, o2c))
            part.last_object2camera = pose.object2camera
        ctx.progress(1.0, f"{pose.method} registration: fitness {pose.fitness:.3f}, "
                          f"RMSE {pose.rmse_m * 1000:.2f} mm")
        return pose

    # --- CellStages ------------------------------------------------------------------------
    def objects(self) -> list[str]:
        return list(self.parts)

    def builtin_demos(self) -> list[dict]:
        return []

    def _part_of(self, object_id: str) -> CellPart:
        if object_id not in self.parts:
            raise UnknownObject(f"object '{object_id}' is not in the cell (it holds {sorted(self.parts)})",
                                object=object_id)
        return self.parts[object_id]

    def localise(self, object_id: str, ctx: StageContext) -> Localisation:
        """A camera frame; ICP from the last / expected pose, global registration fallback."""
        part = self._part_of(object_id)
        self._feed(ctx)
        frame = self.capture(ctx)
        ctx.progress(0.2, "frame captured")
        ctx.check()
        pose = self._find(frame, ctx, part)
        detail = {"stage_ms": {k: round(v, 2) for k, v in pose.stage_ms.items()}}
        if pose.fast is not None:
            detail["fast_attempts"] = pose.fast["attempts"]
            detail["fast_rejected"] = pose.fast["rejected"]
        # the localiser's own result, placed: which part, its model, the camera it was seen with
        return dataclasses.replace(pose, object_id=object_id, camera2base=self.camera2base, model=part.model,
                                   detail=detail)

    def teach(self, demo: dict, ctx: StageContext) -> dict:
        """Skill from a demonstration: hand landmarks (camera frame) or a contact region. The
        grasp area builds the skill and its stored record once (:class:`SkillLibrary`)."""
        skill, record = self._teach(demo, ctx)
        self.skills.remember(record, skill)  # the job plans with this skill, not a rebuild
        return record

    def _teach(self, demo: dict, ctx: StageContext) -> tuple[Skill, dict]:
        part = self._part_of(demo["object"])
        model = part.model
        if demo["kind"] == "hand":
            lm_cam = validate_landmarks(demo["landmarks"])
            handedness = demo.get("handedness", "left")
            fit_hand_plane(lm_cam, handedness)  # a degenerate hand fails before any capture
            if np.any(lm_cam[:, 2] <= 0.05):
                raise InvalidDemonstration("hand landmarks must lie in front of the camera (z > 0.05 m)")
            self._feed(ctx)
            frame = self.capture(ctx, lm_cam)
            mask = hand_mask(lm_cam, frame.depth, frame.intrinsics)  # the hand's own depth points
            pose = self._find(frame, ctx, part, exclude_mask=mask)
            lm_obj = transform_points(invert_transform(pose.object2camera), lm_cam)
            skill, record = self.skills.teach_hand(model, lm_obj, handedness,
                                                   {"method": pose.method, "fitness": pose.fitness,
                                                    "rmse_m": pose.rmse_m})
        else:
            skill, record = self.skills.teach_region(model, demo["contact"]["center"], demo["contact"]["radius"],
                                                     demo["approach"], closing_axis=demo.get("closing_axis"))
        ctx.progress(1.0, f"skill: {len(skill.contact_indices)} contact points")
        return skill, record

    def skill(self, skill: dict) -> Skill:
        """The grasp core's :class:`~cell.grasp.skill.Skill` of a stored skill record (built once
        per record by the grasp area's :class:`~cell.grasp.skill.SkillLibrary`)."""
        if skill.get("object") not in self.parts:
            raise UnknownObject(f"the skill is of '{skill.get('object')}', the cell holds {sorted(self.parts)}")
        return self.skills.skill(self.parts[skill["object"]].model, skill)

    def plan(self, loc: Localisation, skill: dict, ctx: StageContext) -> Grasp:
        """LfD-ISF (Algorithm 1) from the demonstrated hand plane / contact region."""
        return self._plan(loc, self.skill(skill), ctx)

    def _plan(self, loc: Localisation, sk: Skill, ctx: StageContext) -> Grasp:
        model = self._part_of(loc.object_id).model
        ctx.progress(0.1, f"skill: {len(sk.contact_indices)} contact points")
        # Method 3 on the part as it lies: the demo on the pose's best symmetric equivalent,
        # tilted toward the table normal about its closing axis (cell.grasp.variants)
        down = loc.object2base[:3, :3].T @ np.array([0.0, 0.0, -1.0])
        sym = self._symmetries(model)
        tilt = self.grasp_cfg.approach_tilt
        # the reach fallback (grasp.symmetric.reach_fallback): the arm reaches the planned demo?
        reach, turns = (lambda s: self._reaches(loc.object2base, model, s)), self._turns(model)
        tilted, variant = plan_variant(model, sk, down, tilt, self.grasp_cfg.symmetric, sym, reach, turns)
        tilted, raised = internal_entry(model, tilted, self.gripper.config.pad.length, self.grasp_cfg.internal_entry)
        if raised:
            variant["internal_raise_mm"] = 1000.0 * raised
        grasp = self._fit(model, tilted, variant, ctx)
        if "mass_shift_mm" in variant:
            # the demo at its demonstrated grasp point too: escape takes it when the slid grasp
            # cannot be planned on the region (docs/physics.md session 12)
            flat = dataclasses.replace(tilt, mass_shift=dataclasses.replace(tilt.mass_shift, enabled=False))
            sk0, v0 = plan_variant(model, sk, down, flat, self.grasp_cfg.symmetric, sym, reach, turns)
            grasp.core = grasp.core._replace(unslid=self._fit(model, sk0, v0, ctx))
        if tilt.enabled and tilt.upright.enabled and not sk.internal:
            # the same demo from straight above, its closing axis level: mapped and fitted only
            # when escape cannot place the grasp above on the region (docs/physics.md session 13),
            # so a job whose first grasp is placed pays nothing for it
            def upright(c: StageContext) -> Grasp | None:
                sk1, v1 = plan_variant(model, sk, down, upright_tilt(tilt), self.grasp_cfg.symmetric, sym, reach, turns)
                if frame_change_deg(model, tilted, sk1) < tilt.upright.min_change_deg:
                    return None  # the same grasp as the one planned
                return self._fit(model, sk1, v1, c)

            grasp.core = grasp.core._replace(upright=upright)
        return grasp

    def _fit(self, model: ObjectModel, sk: Skill, variant: dict, ctx: StageContext) -> Grasp:
        res = plan_lfd(model, self.gripper, sk, self.planner_cfg)
        if not np.isfinite(res.E_total_mm):
            raise PlanningFailed("LfD-ISF did not produce a finite fit")
        ctx.progress(1.0, f"LfD-ISF: opening {res.opening * 1000:.1f} mm, E_total {res.E_total_mm:.2f} mm, "
                          f"{res.iterations} iterations")
        extra = {"method": "lfd_isf", "E_total_mm": res.E_total_mm, "E_p_mm": res.E_p_mm, "E_n": res.E_n,
                 "iterations": res.iterations, "converged": res.converged,
                 "approach_error_deg": approach_error_deg(res, sk), "demo_variant": variant}
        return Grasp(res.gripper2object, res.opening, _score(res.E_total_mm), extra=extra,
                     core=GraspCore(res, sk))

    def _symmetries(self, model: ObjectModel) -> list | None:
        """The part's symmetries the plan stage may plan on (``cell.grasp.variants.planning_symmetries``,
        identity first), found once per part at start; None when planning over equivalents is off."""
        cfg = self.grasp_cfg.symmetric
        if not cfg.enabled:
            return None
        cache = self._symmetry_cache
        if model.name not in cache:
            cache[model.name] = planning_symmetries(model, cfg)
        return cache[model.name]

    def _turns(self, model: ObjectModel) -> list | None:
        """A fully revolute part's turns about its axis the plan stage may plan on
        (``cell.grasp.variants.planning_turns``), found once per part at start; None when the part
        has none or the reach fallback is off."""
        cfg = self.grasp_cfg.symmetric
        if not (cfg.enabled and cfg.reach_fallback):
            return None
        cache = self._symmetry_cache
        key = ("turns", model.name)
        if key not in cache:
            cache[key] = planning_turns(model, cfg) or None
        return cache[key]

    def _reaches(self, object2base: np.ndarray, model: ObjectModel, skill: Skill) -> bool:
        """Whether the arm reaches the demo ``skill`` as planned on the part at ``object2base``
        (4, 4): the TCP at its demo frame and grasp point (``cell.grasp.variants.demo_pose``, where
        the fit starts), backed off by ``grasp.pregrasp_distance`` along the approach, and lifted
        by ``grasp.lift_distance``, each has an IK solution within the joint limits (the first
        checks of ``plan_grasp_motion``)."""
        tcp = np.asarray(object2base, float) @ demo_pose(model, skill)
        g = self.motion_cfg.grasp
        pre, lift = tcp.copy(), tcp.copy()
        pre[:3, 3] -= g.pregrasp_distance * tcp[:3, 2]
        lift[2, 3] += g.lift_distance
        try:
            for pose in (tcp, pre, lift):
                self.kin.ik_tcp(pose, self.gripper.gripper2flange)
        except UnreachablePose:
            return False
        return True

    def escape(self, loc: Localisation, grasp: Grasp, ctx: StageContext) -> Grasp:
        """:meth:`_escape_candidates`, then the final grasp's lever about the part's centre of mass
        judged (:meth:`_lever_checked`, ``grasp.final_lever``)."""
        return self._lever_checked(loc, self._escape_candidates(loc, grasp, ctx), ctx)

    def _lever_checked(self, loc: Localisation, out: Grasp, ctx: StageContext) -> Grasp:
        """The final grasp ``out`` (placed by escape) when its pad midpoint lies within the lever
        bound of the part's centre of mass along the pads' width (:func:`lever_bound_m`: gravity's
        torque against the pads' torsional friction over ``grasp.final_lever.safety_factor``);
        otherwise the same demo re-planned (fit + escape) with its grasp point slid toward the
        centre of mass by the final grasp's offset (as far as the region reaches,
        :func:`cell.grasp.variants.final_lever_shift`), that shift times each of
        ``shift_fractions`` in turn. The first re-plan placed on the region in force closure and
        nearer the centre of mass is taken; when none is, the grasp before them stands. ``extra["final_lever"]``: the offsets [mm] and rounds.
        The slide of ``approach_tilt.mass_shift`` is decided before the fit, at the demonstrated
        grasp point; the fit and the escape can move the pads 20-30 mm further off
        (docs/physics.md session 21)."""
        cfg = self.grasp_cfg.final_lever
        sk = out.core.skill if out.core is not None else None
        if not cfg.enabled or sk is None or sk.internal:
            return out
        model = self._part_of(loc.object_id).model
        first = final_lever_m(model, out.gripper2object)
        bound = lever_bound_m(model, cfg, self.force_closure_mu, self.grip_force_n)
        rec = {"offset_mm": 1000.0 * first, "bound_mm": 1000.0 * bound, "replans": 0}
        best = out
        margin = self.grasp_cfg.approach_tilt.mass_shift.region_margin_m
        shift, d = final_lever_shift(model, sk, out.gripper2object, bound, margin)
        # the whole way to the centre of mass first; when the fit or the escape cannot place that
        # on the region (a curved side's region ends nearer than the fit's pads reach), part way
        for frac in (cfg.shift_fractions if np.any(shift) else ()):
            t = np.eye(4)
            t[:3, 3] = frac * shift
            sk1 = transformed_skill(model, sk, t, remap_region=False)
            try:
                g = self._escape(loc, self._fit(model, sk1, {**out.extra.get("demo_variant", {})}, ctx), ctx)
            except (GraspNotForceClosure, PlanningFailed):
                rec.setdefault("tried", []).append([frac, "refused"])
                continue
            d1 = final_lever_m(model, g.gripper2object)
            if not (g.extra.get("force_closure", True) and not g.extra.get("region_fallback")) or abs(d1) >= abs(d):
                rec.setdefault("tried", []).append([frac, "off the region" if g.extra.get("region_fallback") else
                                                    "no nearer" if abs(d1) >= abs(d) else "no force closure"])
                continue
            rec["replans"] += 1
            rec["shift_mm"] = 1000.0 * frac * float(np.linalg.norm(shift))
            best = g
            break
        rec["final_offset_mm"] = 1000.0 * final_lever_m(model, best.gripper2object)
        best.extra["final_lever"] = rec
        best.extra["demo_variant"] = {**best.extra.get("demo_variant", {}), "final_lever": rec}  # recorded with the grasp (bench JSON)
        return best

    def _escape_candidates(self, loc: Localisation, grasp: Grasp, ctx: StageContext) -> Grasp:
        """The collision area's plan -> check -> escape -> re-plan loop (paper Fig. 1) against the
        part and the table plane, then its force-closure test. When this refuses the planned
        grasp, or only a region fallback could place it, the plan stage's other candidates from
        the same demonstration are tried in turn: the demo at its demonstrated grasp point when
        the plan stage slid it toward the centre of mass (``GraspCore.unslid``;
        ``demo_variant.mass_shift_dropped`` says why), then the demo from straight above
        (``GraspCore.upright``; ``demo_variant.upright`` says why). The first placed on the
        region wins; when none is, the first candidate's outcome stands (its refusal, or its
        region-fallback grasp)."""
        core = grasp.core
        later = []  # (candidate, how a taken one is marked), in order
        if core is not None and core.unslid is not None:
            later.append((core.unslid, _dropped_shift))
        if core is not None and core.upright is not None:
            later.append((core.upright, _taken_upright))
        try:
            first, error = self._escape(loc, grasp, ctx), None
        except GraspNotForceClosure as e:
            if not later:
                raise
            first, error = None, e
        # (with grasp.require_force_closure off, as `cell bench pick --execute-refused` runs it,
        # a refused grasp comes back flagged instead of raised: the same candidates follow)
        def on_region(g: Grasp) -> bool:
            return g.extra.get("force_closure", True) and not g.extra.get("region_fallback")

        if first is not None and on_region(first):
            return first
        why = error.code if first is None else (GraspNotForceClosure.code if not first.extra.get("force_closure", True)
                                                 else "region_fallback")
        placed = []  # later candidates placed only by a region fallback, in order
        for cand, mark in later:
            try:
                g = cand(ctx) if callable(cand) else cand
                if g is None:  # the upright candidate is the grasp already tried
                    continue
                out = self._escape(loc, g, ctx)
            except (GraspNotForceClosure, PlanningFailed):
                continue
            if on_region(out):
                return mark(out, why)
            if out.extra.get("force_closure", True):
                placed.append((out, mark))
        if first is not None and first.extra.get("force_closure", True):
            return first
        if placed:
            out, mark = placed[0]
            return mark(out, why)
        if first is not None:
            return first
        raise error

    def _escape(self, loc: Localisation, grasp: Grasp, ctx: StageContext) -> Grasp:
        """:meth:`escape` for one planned grasp."""
        res, sk = grasp.core.result, grasp.core.skill
        scene = self._part_of(loc.object_id).collision
        o2b = loc.object2base
        with self._plan_lock:
            # table top (base z = table_z) in the object frame: n · x = offset, n = base +z
            scene.floor = Floor(o2b[:3, :3].T @ np.array([0.0, 0.0, 1.0]), self.table_z - float(o2b[2, 3]),
                                scene.cfg.floor.clearance)
            safe = plan_collision_free(scene, self.planner_cfg, res.gripper2object, res.opening,
                                       internal=sk.internal, skill=sk, target_indices=sk.contact_indices,
                                       use_approach=True, method="lfd", check=ctx.check)
        rec = safe.record(self.gripper)
        fc = safe.force_closure
        if self.grasp_cfg.require_force_closure and not fc.force_closure:
            raise GraspNotForceClosure(f"the collision-free grasp is not in force closure ({fc.reason})",
                                       reason=fc.reason, contacts=list(fc.contacts))
        r = safe.grasp
        extra = {**grasp.extra, "E_total_mm": r.E_total_mm, "E_p_mm": r.E_p_mm, "E_n": r.E_n,
                 "approach_error_deg": approach_error_deg(r, sk), "pads": rec["pads"],
                 "collision_free": rec["collision_free"], "force_closure": rec["force_closure"],
                 "force_closure_detail": rec["force_closure_detail"],
                 "collision": {"rounds": rec["iterations"], "escape_lengths_m": rec["escape_lengths_m"],
                               "optimal": rec["optimal"], "reason": rec["reason"],
                               "object_clearance_m": rec["object_clearance_m"]},
                 "region_fallback": rec["region_fallback"], "off_region_m": rec["off_region_m"],
                 "planned_E_total_mm": grasp.extra.get("E_total_mm")}
        ctx.progress(1.0, ("collision-free" if not safe.escapes else f"escaped {len(safe.escapes)}x")
                     + f", force closure {fc.force_closure}"
                     + (f"; off the taught region by {1000 * safe.off_region_m:.0f} mm (region fallback)"
                        if safe.region_fallback else ""))
        return Grasp(r.gripper2object, r.opening, _score(r.E_total_mm), escaped=bool(safe.escapes),
                     extra=extra, core=GraspCore(r, sk))

    def trajectory(self, loc: Localisation, grasp: Grasp, ctx: StageContext):
        """``plan_grasp_motion`` from the arm's joints to the grasp (TCP = gripper frame), checked
        with ``check_trajectory``; re-planned at 0.8x speed while the driver's wire-side check
        (the controller's limit table, J2/J3 coupling) reports a violation."""
        speed = float(np.clip(self.motion_cfg.speed_override * float(ctx.options.get("speed", 1.0)), 1e-3, 1.0))
        q0 = self.robot.joints()
        tcp2base = loc.object2base @ grasp.gripper2object
        wire = getattr(self.robot, "wire_violation", None)
        accept, rejected = self._path_accept(loc, grasp)
        for attempt in range(6):
            rejected.clear()
            try:
                traj = plan_grasp_motion(tcp2base, q0, self.gripper.gripper2flange, kin=self.kin,
                                         config=self.motion_cfg, limits=self.limits, dt=self.dt,
                                         speed_override=speed, accept=accept)
            except CartesianPathInfeasible as e:
                hits = e.detail.get("rejected") or []
                if not hits:
                    raise
                raise ArmPathCollision(
                    "every planned trajectory collides: " + "; ".join(
                        f"branch {h['branch']} rotation {h['rotation']}: {h['pair']} in {h['segment']}"
                        for h in hits), candidates=hits) from e
            check_trajectory(traj, self.limits, self.motion_cfg.check_tolerance)
            # the whole chain from the arm's current joints, as the controller will see it
            violation = None if wire is None else wire(traj)
            if violation is None:
                break
            speed *= 0.8
            ctx.progress(0.5, f"controller limits exceeded on the wire ({violation}); re-planning at speed {speed:.2f}")
        else:
            raise PlanningFailed("no trajectory within the controller's limit table", speed=speed)
        self.last_trajectory = traj
        self._traj_info = {"samples": len(traj.positions), "duration_s": traj.duration, "dt": traj.dt,
                           "speed_override": speed, "segments": [s[0] for s in traj.segments],
                           "check_trajectory": "passed", "wire_check": "passed" if wire is not None else "n/a",
                           "path_check": "n/a" if accept is None else {"passed": True, "rejected": list(rejected)}}
        ctx.progress(1.0, f"{len(traj.positions)} samples, {traj.duration:.2f} s, checked")
        return traj

    def _path_accept(self, loc: Localisation, grasp: Grasp):
        """The cell's arm-path check (``path_check``: the physics arm's model on the simulated
        cell, :class:`cell.physics.pathcheck.CellPathChecker` on the hardware cell), as the
        motion planner's ``accept`` (every arm branch x rotation sense until one whole trajectory
        is clear), and the list the rejected candidates collect in; ``(None, [])`` without one."""
        check = self.path_check
        rejected: list = []
        if check is None:
            return None, rejected
        internal = bool(grasp.core.skill.internal) if grasp.core and grasp.core.skill is not None else False

        def accept(traj):
            hit = check(loc.object_id, traj, loc.object2base, grasp.gripper2object, grasp.width, internal)
            if hit is not None:
                rejected.append(hit)
            return hit

        return accept, rejected

    def execute(self, traj, ctx: StageContext) -> dict:
        """Stream approach, grasp and lift; rotate and return wait for ``post_rotate``."""
        self._post = None
        rep = self.robot.run(_part(traj, EXECUTE_SEGMENTS), ctx)
        self._after_lift()
        self._post = _part(traj, POST_SEGMENTS)
        return {**rep, "trajectory": dict(self._traj_info)}

    def post_rotate(self, loc: Localisation, grasp: Grasp, ctx: StageContext) -> dict:
        """The trajectory's 90 deg turn about a horizontal axis through the TCP, then the return."""
        if self._post is None:
            raise StageFault("post_rotate without an executed grasp trajectory")
        post, self._post = self._post, None
        rep = self.robot.run(post, ctx)
        return {**rep, "angle": self.motion_cfg.grasp.post_rotation_angle,
                "segments": [s[0] for s in post.segments]}

    # --- outside a job: the pendant's picture, its localisation and its preview -------------
    def snapshot(self, hand_landmarks_camera: np.ndarray | None = None):
        """One camera frame outside any job (the pendant's picture), with the demonstrator's
        hand in front of the camera on the simulated cell."""
        return self.capture(_quiet_context("snapshot"), hand_landmarks_camera)

    def locate(self, object_id: str) -> Localisation:
        """The localise stage outside any job (the pendant's demonstrator view)."""
        return self.localise(object_id, _quiet_context("locate"))

    def preview(self, ctx: StageContext, *, demo: dict | None = None, skill: dict | None = None,
                object2base: np.ndarray | None = None) -> dict:
        """What a job would plan, without moving anything: the skill of ``demo`` (schema
        ``teach_request``; not stored) or the stored ``skill`` record, LfD-ISF and the collision
        loop (the plan and escape stages, as a job runs them) at ``object2base`` (4, 4) [m], or
        where the localise stage finds the part now.

        Returns
        -------
        dict
            ``object``, ``skill`` (the record), ``grasp`` (as in the job result),
            ``object2base`` (16 floats, row-major) and ``localise`` (how the pose was found).
        """
        if (demo is None) == (skill is None):
            raise InvalidDemonstration("a preview needs a demonstration or a stored skill (one of them)")
        if demo is not None:
            sk, record = self._teach(demo, ctx.sub(0.0, 0.3))
        else:
            record, sk = skill, self.skill(skill)
        object_id = record["object"]
        part = self._part_of(object_id)
        if object2base is None:
            loc = self.localise(object_id, ctx.sub(0.3, 0.5))
        else:
            loc = Localisation.in_base(object_id, object2base, float("nan"), 0, part.model, self.camera2base)
        grasp = self.escape(loc, self._plan(loc, sk, ctx.sub(0.5, 0.7)), ctx.sub(0.7, 1.0))
        return {"object": object_id, "skill": record, "grasp": grasp.to_json(loc.object2base),
                "object2base": [float(x) for x in loc.object2base.ravel()],
                "localise": {"method": loc.method, "fit_rmse": loc.fit_rmse, "n_points": loc.n_points}}

    # --- the stop path (lock-free; see docs/safety.md) -------------------------------------
    def stop_motion(self, how: str) -> None:
        """Halt the arm now: ``"abort"`` -> the driver's abort, else its controlled stop."""
        fn = getattr(self.robot, "stop_motion", None)
        if fn is not None:
            fn(how)

    def at_rest(self) -> bool:
        fn = getattr(self.robot, "at_rest", None)
        return True if fn is None else bool(fn())

    def recover(self) -> None:
        fn = getattr(self.robot, "recover", None)
        if fn is not None:
            fn()

    def robot_health(self) -> dict:
        fn = getattr(self.robot, "health", None)
        return {"at_rest": self.at_rest(), "setpoints": None} if fn is None else fn()

    def close(self) -> None:
        try:
            self._camera.stop()
        finally:
            close = getattr(self.robot, "close", None)
            if close is not None:
                close()


def load_object_models(objects_dir: str | Path, names, sampling: ObjectSamplingConfig) -> list[ObjectModel]:
    """The object models of a folder of meshes [m] (object id = file stem).

    Parameters
    ----------
    objects_dir : str or Path
        Relative paths are relative to the repository root.
    names : sequence of str
        Stems to load; empty: every mesh (``MESH_SUFFIXES``) in the folder, in name order.
    sampling : ObjectSamplingConfig
        How the meshes are sampled (``config/planner.yaml`` ``object_sampling``).
    """
    d = Path(objects_dir)
    d = d if d.is_absolute() else REPO / d
    if not d.is_dir():
        raise ConfigError(f"hardware.objects_dir: folder not found: {d}")
    meshes = {p.stem: p for p in sorted(d.iterdir()) if p.suffix.lower() in MESH_SUFFIXES}
    wanted = list(names) or list(meshes)
    missing = [n for n in wanted if n not in meshes]
    if missing or not wanted:
        raise ConfigError(f"hardware.objects: no mesh for {missing or 'any object'} in {d} "
                          f"(found {sorted(meshes)})")
    return [ObjectModel.from_mesh(meshes[n], sampling, n) for n in wanted]


def build_hardware_cell(hw, localise: FastPathConfig, grasp: GraspStageConfig, parts: StageParts) -> PipelineCell:
    """The hardware cell of ``config/cell.yaml`` ``hardware``: the camera backend of
    ``hw.camera`` (``config/camera.yaml``), the robot driver of ``hw.driver``
    (``config/driver.yaml``) and the meshes of ``hw.objects_dir``.

    The camera is opened and started first: an unavailable camera fails by name
    (``camera_error``) before the robot is connected. Parts the cell cannot load fail before
    either is opened.
    """
    models = load_object_models(hw.objects_dir, hw.objects, parts.sampling)
    px, py, yaw = hw.part_pose
    nominal = make_transform(rotation_from_rotvec([0.0, 0.0, yaw]), [px, py, hw.table_z])
    cam_cfg = load_camera_config(hw.camera)
    if cam_cfg.backend == "sim":
        raise ConfigError("camera backend 'sim' renders the simulated cell: run `cell serve --sim`")
    dcfg = load_driver_config(hw.driver)
    camera = open_camera(cam_cfg).start()
    robot = None
    try:
        driver = build_driver(dcfg, parts.robot_limits)
        driver.connect()
        robot = DriverRobot(driver)
        return PipelineCell(camera, robot, models, cam_cfg.camera2base_matrix, hw.table_z,
                            {m.name: nominal for m in models}, dcfg.cycle_ms / 1000.0, localise, grasp, parts)
    except BaseException:
        camera.stop()
        if robot is not None:
            robot.close()
        raise


def _quiet_context(job: str) -> StageContext:
    """A stage context whose progress goes nowhere (calls outside a job)."""
    return StageContext(job, lambda fraction, message: None)


def _score(e_total_mm: float) -> float:
    """Grasp score in (0, 1]: 1 / (1 + E_total [mm]); 1 = pads fit the surface exactly."""
    return float(1.0 / (1.0 + max(e_total_mm, 0.0)))


def _part(traj, names: tuple[str, ...]):
    """The consecutive segments ``names`` of ``traj`` as their own trajectory, gripper events
    re-indexed. Segments are rest-to-rest and a segment's last (rest) sample is the next one's
    first (``cell.motion.trajectory.concatenate``), so each part starts and ends at rest."""
    segs = [s for s in traj.segments if s[0] in names]
    if [s[0] for s in segs] != list(names):
        raise StageFault(f"trajectory has segments {[s[0] for s in traj.segments]}, expected {list(names)}")
    n = len(traj.positions)
    a = segs[0][1]
    b = min(segs[-1][2] + 1, n)  # + the shared rest sample that starts the following segment
    events = [GripperEvent(e.index - a, e.action) for e in traj.gripper_events if a <= e.index < b]
    parts = [(name, s - a, e - a) for name, s, e in segs]
    parts[-1] = (parts[-1][0], parts[-1][1], b - a)
    return JointTrajectory(traj.dt, traj.positions[a:b], traj.velocities[a:b], traj.accelerations[a:b],
                           parts, events)
