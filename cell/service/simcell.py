"""The built-in SIMULATED CELL: the real pipeline on simulated hardware.

Only the hardware is simulated: a feeder presents one of the project's procedural parts
(``cell/builtin.py``: the mug or the box part) on a table, the perception area's sim RGB-D camera
(``drivers/camera/sim.py``) ray-casts it with a D435-like depth noise, and the robot area's J519
controller model (in-process, or the UDP simulator) plays the arm. Every stage is the product's
own code:

- teach: hand landmarks in the camera frame -> object frame through the localised pose
  (the demonstrator's hand is rendered into the depth image and masked out, as in
  ``cell.perception.teach``) -> ``cell.grasp.skill.skill_from_hand``; or a contact region on the
  model -> ``Skill.from_region``;
- localise: :class:`cell.service.localiser.PartLocaliser` (ICP from the expected pose, the
  perception area's FPFH + RANSAC + ICP as fallback);
- plan: LfD-ISF, ``cell.grasp.isf.plan_lfd``;
- escape: the collision area's Fig. 1 loop, ``cell.collision.planner.plan_collision_free``,
  against the part and the table plane, with its force-closure test;
- trajectory: ``cell.motion.trajectory.plan_grasp_motion`` + ``check_trajectory`` (and the
  driver's wire-side limit check, re-planned slower if the J2/J3 coupling exceeds it);
- execute / post_rotate: the trajectory's ``to_pregrasp .. lift`` and ``rotate, return`` parts
  streamed by the driver (``sim`` or ``stream_motion``).

Time the camera needs to deliver a frame (here: the render) is booked as device time
(:class:`~cell.service.stages.DeviceTime`), not as localisation compute.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass

import numpy as np

from cell.errors import EmptyContactRegion, InvalidDemonstration, PlanningFailed
from cell.transforms import invert_transform, make_transform, rotation_from_rotvec, transform_points

from .config import GraspStageConfig, SimConfig
from .errors import GraspNotForceClosure, StageFault, UnknownObject
from .localiser import FastPathConfig, PartLocaliser
from .stages import Grasp, Localisation, StageContext


def _mug():
    from cell.builtin import make_mug_mesh

    return make_mug_mesh()


def _box():
    from cell.builtin import make_box_part_mesh

    return make_box_part_mesh()


# procedural parts of cell/builtin.py (object frame: standing on z = 0, z up)
PARTS = {"builtin_mug": _mug, "builtin_box": _box}

EXECUTE_SEGMENTS = ("to_pregrasp", "approach", "grasp", "lift")
POST_SEGMENTS = ("rotate", "return")


def part_mesh(object_id: str):
    """The trimesh of a built-in part, or :class:`UnknownObject`."""
    if object_id not in PARTS:
        raise UnknownObject(f"the simulated cell has no part '{object_id}' (known: {sorted(PARTS)})",
                            object=object_id)
    return PARTS[object_id]()


def demo_hand_landmarks(object_id: str) -> tuple[np.ndarray, str]:
    """The built-in hand demonstration on the mug, in the mug frame: a left-hand pinch across the
    body at 60 % of its height, the hand coming from the side opposite the handle (mug -x).

    Returns
    -------
    landmarks : ndarray, shape (21, 3)
        MediaPipe-order joints, object frame [m].
    handedness : str
    """
    from cell.builtin import MUG, synthetic_hand

    if object_id != "builtin_mug":
        raise UnknownObject(f"no built-in hand demonstration for '{object_id}'", object=object_id)
    hand = synthetic_hand(2 * MUG["radius"] + 0.012)
    # synthetic_hand's frame: z distal, y thumb -> index, x toward the palm; fingertips at z = 0.16
    z, y = np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0])
    rot = np.column_stack([np.cross(y, z), y, z])
    tips = np.array([0.004, 0.0, 0.16])
    hand2object = make_transform(rot, np.array([0.0, 0.0, 0.6 * MUG["height"]]) - rot @ tips)
    return transform_points(hand2object, hand), "left"


def builtin_demo(object_id: str, object2camera: np.ndarray) -> dict:
    """The stored demonstration of a built-in part (schema ``teach_request``).

    The mug's is a hand demonstration as the camera saw it (landmarks in the camera frame, the
    part at ``object2camera``); the box part's a contact region painted across its two 45 mm
    faces near the top, approached from above.
    """
    if object_id == "builtin_mug":
        lm, hand = demo_hand_landmarks(object_id)
        return {"kind": "hand", "object": object_id, "id": f"demo-{object_id}", "handedness": hand,
                "landmarks": transform_points(object2camera, lm).tolist()}
    if object_id == "builtin_box":
        return {"kind": "contact", "object": object_id, "id": f"demo-{object_id}",
                "contact": {"center": [0.0, 0.0, 0.06], "radius": 0.03},
                "approach": [0.0, 0.0, -1.0], "closing_axis": [0.0, 1.0, 0.0]}
    raise UnknownObject(f"no built-in demonstration for '{object_id}'", object=object_id)


@dataclass(frozen=True)
class CellScene:
    """Ground truth of the simulated cell (base frame): the part on the table and the camera."""

    object_id: str
    object2base: np.ndarray
    camera2base: np.ndarray


class SimCell:
    """SIMULATED CELL implementing :class:`~cell.service.stages.CellStages` with the real pipeline.

    Parameters
    ----------
    config : SimConfig
    robot : optional
        The execute-stage robot (``joints()``, ``run(traj, ctx)``, optional ``wire_violation``);
        default the ``sim`` driver backend (:class:`~cell.service.robot_adapter.SimDriverRobot`).
    localise : FastPathConfig, optional
    grasp : GraspStageConfig, optional
    """

    name = "sim"

    def __init__(self, config: SimConfig, robot=None, localise: FastPathConfig | None = None,
                 grasp: GraspStageConfig | None = None):
        from cell.collision import load_collision_config
        from cell.collision.planner import CollisionScene
        from cell.config import load_dataclass
        from cell.grasp.isf import load_planner_config
        from cell.model.gripper import load_gripper
        from cell.model.object import ObjectModel, ObjectSamplingConfig
        from cell.motion.kinematics import Kinematics
        from cell.motion.trajectory import joint_limits_from, load_motion_config
        from drivers.camera.config import load_camera_config
        from drivers.camera.sim import SimCamera, SimObject
        from drivers.camera.sim import SimScene as CameraScene

        self.cfg = config
        self.grasp_cfg = grasp or GraspStageConfig()
        self.gripper = load_gripper()
        self.planner_cfg = load_planner_config()
        self.kin = Kinematics.from_config()
        self.motion_cfg = load_motion_config()
        self.limits = joint_limits_from(self.kin.robot, self.motion_cfg)
        object_id = config.object
        self._mesh = part_mesh(object_id)
        sampling = load_dataclass(ObjectSamplingConfig, "planner.yaml", "object_sampling")
        self.model = ObjectModel.from_trimesh(self._mesh, object_id, sampling, source="cell.builtin")
        self.localiser = PartLocaliser(self.model, localise or FastPathConfig())
        # Sphere decomposition of the part (cached on disk by the collision area) and the gripper.
        self.collision = CollisionScene(self.model, self.gripper, load_collision_config())

        cam_cfg = load_camera_config(config.camera)
        px, py, _ = config.part_pose
        self.table2base = make_transform(np.eye(3), [px, py, config.table_z])
        self.camera2table = cam_cfg.camera2base_matrix
        self.camera2base = self.table2base @ self.camera2table
        self._camera = SimCamera(cam_cfg.sim, self.camera2table,
                                 CameraScene([SimObject(self._mesh, np.eye(4), name=object_id)])).start()
        # The camera, the feeder and the localiser's last pose are shared by the executor thread
        # and other callers (the pendant's camera picture and teach preview): one at a time.
        self._lock = threading.RLock()
        self._rng = np.random.default_rng(config.seed)
        self._noise_rng = np.random.default_rng((config.seed, 1))
        self.scene: CellScene | None = None
        self._present_part()
        self._part_taken = False
        self._last_object2camera: np.ndarray | None = None
        self._post = None  # the rotate/return part of the trajectory being executed
        self.last_trajectory = None  # the last planned JointTrajectory (checked)
        self._traj_info: dict = {}
        if robot is None:
            from .robot_adapter import SimDriverRobot

            robot = SimDriverRobot.start(config)
        self.robot = robot

    # --- the simulated feeder and camera ---------------------------------------------------
    def _present_part(self) -> None:
        """A new part lands near the feeder's nominal pose."""
        jx, jy, jyaw = self.cfg.part_jitter
        d = self._rng.uniform(-1.0, 1.0, 3) * np.array([jx, jy, jyaw])
        object2table = make_transform(rotation_from_rotvec([0.0, 0.0, self.cfg.part_pose[2] + d[2]]),
                                      [d[0], d[1], 0.0])
        self._camera.scene.objects[0].object2base = object2table
        self.scene = CellScene(self.model.name, self.table2base @ object2table, self.camera2base)

    def _present_if_taken(self) -> None:
        with self._lock:
            if self._part_taken:
                self._present_part()
                self._part_taken = False

    def capture(self, ctx: StageContext, hand_landmarks_camera: np.ndarray | None = None):
        """One RGB-D frame of the sim camera (with the demonstrator's hand if given); the render
        is booked as device time."""
        from drivers.camera.sim import SimObject
        from drivers.camera.sim import SimScene as CameraScene

        t0 = time.perf_counter()
        with self._lock:
            scene = self._camera.scene
            if hand_landmarks_camera is not None:
                from drivers.hands.synthetic import hand_mesh

                lm_table = transform_points(self.camera2table, np.asarray(hand_landmarks_camera, float))
                scene = CameraScene(list(scene.objects) + [SimObject(hand_mesh(lm_table), np.eye(4), name="hand")])
            frame = self._camera.render(scene, self._noise_rng).frame
        ctx.add_device_time(time.perf_counter() - t0)
        return frame

    def _table_in_camera(self) -> tuple[np.ndarray, float]:
        """The table top ``n · x + d = 0`` in the camera frame, ``n`` towards the camera."""
        table2camera = invert_transform(self.camera2table)
        n = table2camera[:3, 2]
        return n, -float(n @ table2camera[:3, 3])

    def _expected_object2camera(self) -> np.ndarray:
        nominal = make_transform(rotation_from_rotvec([0.0, 0.0, self.cfg.part_pose[2]]), np.zeros(3))
        return invert_transform(self.camera2table) @ nominal

    def _find(self, frame, ctx: StageContext, exclude_mask=None):
        with self._lock:
            pose = self.localiser.localise(frame, [self._last_object2camera, self._expected_object2camera()],
                                           self._table_in_camera(), exclude_mask)
            self._last_object2camera = pose.object2camera
        ctx.progress(1.0, f"{pose.method} registration: fitness {pose.fitness:.3f}, "
                          f"RMSE {pose.rmse_m * 1000:.2f} mm")
        return pose

    # --- CellStages ------------------------------------------------------------------------
    def objects(self) -> list[str]:
        return [self.model.name]

    def builtin_demos(self) -> list[dict]:
        """The stored demo of the part in the cell (inserted at start-up if missing)."""
        object2camera = invert_transform(self.camera2base) @ self.scene.object2base
        return [builtin_demo(self.model.name, object2camera)]

    def _check_object(self, object_id: str) -> None:
        if object_id != self.model.name:
            raise UnknownObject(f"object '{object_id}' is not in the simulated cell "
                                f"(it holds '{self.model.name}')", object=object_id)

    def localise(self, object_id: str, ctx: StageContext) -> Localisation:
        """A frame of the sim camera; ICP from the expected pose, global registration fallback."""
        self._check_object(object_id)
        self._present_if_taken()
        frame = self.capture(ctx)
        ctx.progress(0.2, "frame captured")
        ctx.check()
        pose = self._find(frame, ctx)
        detail = {"stage_ms": {k: round(v, 2) for k, v in pose.stage_ms.items()}}
        if pose.fast is not None:
            detail["fast_attempts"] = pose.fast["attempts"]
            detail["fast_rejected"] = pose.fast["rejected"]
        return Localisation(object_id, self.camera2base @ pose.object2camera, pose.rmse_m, pose.n_points,
                            self.model, self.camera2base, fitness=pose.fitness, method=pose.method,
                            detail=detail)

    def teach(self, demo: dict, ctx: StageContext) -> dict:
        """Skill from a demonstration: hand landmarks (camera frame) or a contact region."""
        from cell.grasp.skill import Skill, fit_hand_plane, skill_from_hand, validate_landmarks

        self._check_object(demo["object"])
        model, g = self.model, self.gripper
        if demo["kind"] == "hand":
            from cell.perception.teach import hand_mask

            lm_cam = validate_landmarks(demo["landmarks"])
            handedness = demo.get("handedness", "left")
            fit_hand_plane(lm_cam, handedness)  # a degenerate hand fails before any capture
            if np.any(lm_cam[:, 2] <= 0.05):
                raise InvalidDemonstration("hand landmarks must lie in front of the camera (z > 0.05 m)")
            self._present_if_taken()
            frame = self.capture(ctx, lm_cam)
            mask = hand_mask(lm_cam, frame.depth, frame.intrinsics)  # the hand's own depth points
            pose = self._find(frame, ctx, exclude_mask=mask)
            lm_obj = transform_points(invert_transform(pose.object2camera), lm_cam)
            skill = skill_from_hand(model, lm_obj, handedness, g.d1, g.d2)
            ctx.progress(1.0, f"skill: {len(skill.contact_indices)} contact points")
            return {"object": model.name, "kind": "hand", "method": "lfd_isf", "source": "camera",
                    "handedness": handedness, "landmarks_object": lm_obj.tolist(),
                    "approach": skill.approach.tolist(), "closing_axis": skill.closing_axis.tolist(),
                    "aperture": skill.aperture, "contact_center": skill.grasp_point.tolist(),
                    "grasp_point": skill.grasp_point.tolist(), "n_contact": int(len(skill.contact_indices)),
                    "hand2object": [float(x) for x in skill.hand_plane.hand2object.ravel()],
                    "localisation": {"method": pose.method, "fitness": pose.fitness, "rmse_m": pose.rmse_m}}
        centre = np.asarray(demo["contact"]["center"], float)
        radius = float(demo["contact"]["radius"])
        closing = demo.get("closing_axis")
        idx = self._region(centre, radius)
        skill = Skill.from_region(model, idx, demo["approach"], closing_axis=closing)
        ctx.progress(1.0, f"skill: {len(idx)} contact points")
        return {"object": model.name, "kind": "contact", "method": "lfd_isf", "source": "region",
                "contact_center": centre.tolist(), "contact_radius": radius,
                "approach": skill.approach.tolist(),
                "closing_axis": None if skill.closing_axis is None else skill.closing_axis.tolist(),
                "aperture": None, "grasp_point": skill.grasp_point.tolist(), "n_contact": int(len(idx))}

    def _region(self, centre: np.ndarray, radius: float) -> np.ndarray:
        idx = np.flatnonzero(np.linalg.norm(self.model.points - centre, axis=1) <= radius)
        if idx.size == 0:
            raise EmptyContactRegion(f"no surface of '{self.model.name}' within {radius * 1000:.0f} mm "
                                     f"of the demonstrated contact")
        return idx

    def skill(self, skill: dict):
        """The grasp core's :class:`~cell.grasp.skill.Skill` of a stored skill record."""
        from cell.grasp.skill import Skill, skill_from_hand

        if skill.get("object") != self.model.name:
            raise UnknownObject(f"the skill is of '{skill.get('object')}', the cell holds '{self.model.name}'")
        if skill["kind"] == "hand":
            if "landmarks_object" not in skill:
                raise InvalidDemonstration("the stored hand skill has no object-frame landmarks (taught by "
                                           "an older build?): teach it again")
            return skill_from_hand(self.model, skill["landmarks_object"], skill.get("handedness", "left"),
                                   self.gripper.d1, self.gripper.d2)
        idx = self._region(np.asarray(skill["contact_center"], float), float(skill["contact_radius"]))
        return Skill.from_region(self.model, idx, skill["approach"], closing_axis=skill.get("closing_axis"))

    def plan(self, loc: Localisation, skill: dict, ctx: StageContext) -> Grasp:
        """LfD-ISF (Algorithm 1) from the demonstrated hand plane / contact region."""
        from cell.grasp.isf import approach_error_deg, plan_lfd

        sk = self.skill(skill)
        ctx.progress(0.1, f"skill: {len(sk.contact_indices)} contact points")
        res = plan_lfd(self.model, self.gripper, sk, self.planner_cfg)
        if not np.isfinite(res.E_total_mm):
            raise PlanningFailed("LfD-ISF did not produce a finite fit")
        ctx.progress(1.0, f"LfD-ISF: opening {res.opening * 1000:.1f} mm, E_total {res.E_total_mm:.2f} mm, "
                          f"{res.iterations} iterations")
        extra = {"method": "lfd_isf", "E_total_mm": res.E_total_mm, "E_p_mm": res.E_p_mm, "E_n": res.E_n,
                 "iterations": res.iterations, "converged": res.converged,
                 "approach_error_deg": approach_error_deg(res, sk)}
        return Grasp(res.gripper2object, res.opening, _score(res.E_total_mm), extra=extra, core=(res, sk))

    def escape(self, loc: Localisation, grasp: Grasp, ctx: StageContext) -> Grasp:
        """The collision area's plan -> check -> escape -> re-plan loop (paper Fig. 1) against the
        part and the table plane, then its force-closure test."""
        from cell.collision.minkowski import Floor
        from cell.collision.planner import plan_collision_free
        from cell.grasp.isf import approach_error_deg

        res, sk = grasp.core
        o2b = loc.object2base
        # table top (base z = table_z) in the object frame: n · x = offset, n = base +z
        self.collision.floor = Floor(o2b[:3, :3].T @ np.array([0.0, 0.0, 1.0]), self.cfg.table_z - float(o2b[2, 3]),
                                     self.collision.cfg.floor.clearance)
        safe = plan_collision_free(self.collision, self.planner_cfg, res.gripper2object, res.opening,
                                   internal=sk.internal, skill=sk, target_indices=sk.contact_indices,
                                   use_approach=True, method="lfd")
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
                 "planned_E_total_mm": grasp.extra.get("E_total_mm")}
        ctx.progress(1.0, ("collision-free" if not safe.escapes else f"escaped {len(safe.escapes)}x")
                     + f", force closure {fc.force_closure}")
        return Grasp(r.gripper2object, r.opening, _score(r.E_total_mm), escaped=bool(safe.escapes),
                     extra=extra, core=(r, sk))

    def trajectory(self, loc: Localisation, grasp: Grasp, ctx: StageContext):
        """``plan_grasp_motion`` from the arm's joints to the grasp (TCP = gripper frame), checked
        with ``check_trajectory``; re-planned at 0.8x speed while the driver's wire-side check
        (the controller's limit table, J2/J3 coupling) reports a violation."""
        from cell.motion.trajectory import check_trajectory, plan_grasp_motion

        speed = float(np.clip(self.motion_cfg.speed_override * float(ctx.options.get("speed", 1.0)), 1e-3, 1.0))
        q0 = self.robot.joints()
        tcp2base = loc.object2base @ grasp.gripper2object
        wire = getattr(self.robot, "wire_violation", None)
        for attempt in range(6):
            traj = plan_grasp_motion(tcp2base, q0, self.gripper.gripper2flange, kin=self.kin,
                                     config=self.motion_cfg, limits=self.limits, dt=self.cfg.dt,
                                     speed_override=speed)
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
                           "check_trajectory": "passed", "wire_check": "passed" if wire is not None else "n/a"}
        ctx.progress(1.0, f"{len(traj.positions)} samples, {traj.duration:.2f} s, checked")
        return traj

    def execute(self, traj, ctx: StageContext) -> dict:
        """Stream approach, grasp and lift; rotate and return wait for ``post_rotate``."""
        self._post = None
        rep = self.robot.run(_part(traj, EXECUTE_SEGMENTS), ctx)
        self._part_taken = True  # lifted off the table: the feeder will present the next one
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

    def close(self) -> None:
        self._camera.stop()
        close = getattr(self.robot, "close", None)
        if close is not None:
            close()


def _score(e_total_mm: float) -> float:
    """Grasp score in (0, 1]: 1 / (1 + E_total [mm]); 1 = pads fit the surface exactly."""
    return float(1.0 / (1.0 + max(e_total_mm, 0.0)))


def _part(traj, names: tuple[str, ...]):
    """The consecutive segments ``names`` of ``traj`` as their own trajectory, gripper events
    re-indexed. Segments are rest-to-rest and a segment's last (rest) sample is the next one's
    first (``cell.motion.trajectory.concatenate``), so each part starts and ends at rest."""
    from cell.motion.types import GripperEvent, JointTrajectory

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
