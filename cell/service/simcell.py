"""The built-in SIMULATED CELL: a sim camera looking at a YCB-like object on a table, a sim robot
streaming at the controller cycle, and simple but honest stage implementations (RANSAC table
removal + ICP localisation, antipodal grasp search around the demonstrated contact, box-collision
escape, Ruckig joint trajectories through the motion area's analytic IK).

Nothing here is the product's grasp core, collision escape or motion planner: each stage is a
stand-in behind the :class:`~cell.service.stages.CellStages` interface until the real one is
wired in (see :func:`cell.service.app.build_stages`). Objects are procedural (no dataset files),
so the simulated cell runs anywhere.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass

import numpy as np

from cell.errors import EmptyContactRegion, HandPlaneMissesObject, InvalidDemonstration, PlanningFailed
from cell.transforms import invert_transform, make_transform, rotation_from_rotvec, transform_points

from .config import SimConfig
from .errors import JobCancelled, StageFault, UnknownObject
from .stages import Grasp, Localisation, StageContext

# --- procedural YCB-like objects (object frame at the centre, z up) -------------------------
SIM_OBJECTS = {
    # 005_tomato_soup_can-like cylinder: radius, height [m]
    "sim_soup_can": ("cylinder", (0.0335, 0.102)),
    # 004_sugar_box-like box: x, y, z size [m]
    "sim_sugar_box": ("box", (0.092, 0.045, 0.176)),
}


def sample_object(object_id: str, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Area-uniform surface samples of a sim object.

    Returns
    -------
    points, normals : ndarray, shape (n, 3)
        Object frame [m], unit outward normals.
    """
    if object_id not in SIM_OBJECTS:
        raise UnknownObject(f"the simulated cell has no object '{object_id}'", object=object_id)
    kind, dims = SIM_OBJECTS[object_id]
    if kind == "cylinder":
        r, h = dims
        a_side, a_cap = 2 * np.pi * r * h, np.pi * r * r
        k = rng.choice(3, size=n, p=np.array([a_side, a_cap, a_cap]) / (a_side + 2 * a_cap))
        th = rng.uniform(0, 2 * np.pi, n)
        z = rng.uniform(-h / 2, h / 2, n)
        rr = r * np.sqrt(rng.uniform(0, 1, n))
        side = np.stack([r * np.cos(th), r * np.sin(th), z], 1)
        cap = np.stack([rr * np.cos(th), rr * np.sin(th), np.where(k == 1, h / 2, -h / 2)], 1)
        pts = np.where((k == 0)[:, None], side, cap)
        nrm = np.where((k == 0)[:, None], np.stack([np.cos(th), np.sin(th), 0 * th], 1),
                       np.stack([0 * th, 0 * th, np.where(k == 1, 1.0, -1.0)], 1))
        return pts, nrm
    size = np.asarray(dims)
    areas = np.array([size[1] * size[2], size[0] * size[2], size[0] * size[1]])
    face = rng.choice(6, size=n, p=np.repeat(areas, 2) / (2 * areas.sum()))
    axis, sign = face // 2, np.where(face % 2 == 0, 1.0, -1.0)
    pts = rng.uniform(-0.5, 0.5, (n, 3)) * size
    pts[np.arange(n), axis] = sign * size[axis] / 2
    nrm = np.zeros((n, 3))
    nrm[np.arange(n), axis] = sign
    return pts, nrm


def object_height(object_id: str) -> float:
    kind, dims = SIM_OBJECTS[object_id]
    return dims[1] if kind == "cylinder" else dims[2]


def builtin_demo(object_id: str) -> dict:
    """The stored demonstration of the simulated cell: a top-down grasp across the object, the
    finger pads 2 cm below the top face (a contact-region demo on the object model)."""
    h = object_height(object_id)
    return {"kind": "contact", "object": object_id, "id": f"demo-{object_id}",
            "contact": {"center": [0.0, 0.0, h / 2 - 0.02], "radius": 0.02},
            "approach": [0.0, 0.0, -1.0], "closing_axis": [0.0, 1.0, 0.0]}


def _unit(v: np.ndarray, what: str) -> np.ndarray:
    n = float(np.linalg.norm(v))
    if not np.isfinite(n) or n < 1e-9:
        raise InvalidDemonstration(f"{what} has zero length")
    return np.asarray(v, float) / n


# joint speed limits [rad/s] (FANUC B-83494EN/03, shared/reference/fanuc.md) for sim trajectories
_VMAX = np.radians([450, 380, 520, 550, 545, 1000])
HOME = np.array([0.0, 0.0, 0.0, 0.0, -np.pi / 2, 0.0])  # URDF joints: flange z pointing down


# --- sim robot --------------------------------------------------------------------------------
class SimRobot:
    """An ideal position-controlled arm: commanded = measured, one setpoint per cycle.

    ``log`` keeps (t_wall, cycle, q) of every cycle of the last stream, so tests can count how many
    cycles the arm kept moving after an abort.
    """

    def __init__(self, dt: float, time_scale: float):
        self.dt = dt
        self.time_scale = time_scale
        self.q = HOME.copy()
        self.gripper = "open"
        self.log: list[tuple[float, int, np.ndarray]] = []
        self._lock = threading.Lock()

    def joints(self) -> np.ndarray:
        with self._lock:
            return self.q.copy()

    def run(self, traj, ctx: StageContext) -> dict:
        """Execute a :class:`~cell.motion.types.JointTrajectory` (see :meth:`stream`)."""
        return self.stream(traj.positions, ctx, traj.gripper_events)

    def stream(self, positions: np.ndarray, ctx: StageContext, gripper_events=(),
               stage_from: float = 0.0, stage_to: float = 1.0) -> dict:
        """Send ``positions`` (N, 6) one per cycle. Abort: hold the last setpoint at once (the arm
        stops within one cycle). Cancel/stop: decelerate to rest with bounded acceleration."""
        if not np.all(np.isfinite(positions)) or np.abs(positions[0] - self.joints()).max() > 1e-3:
            raise StageFault("trajectory does not start at the robot's position")
        events = {e.index: e.action for e in gripper_events}
        wall_dt = self.dt * self.time_scale
        t0 = time.perf_counter()
        n = len(positions)
        self.log = []
        vel = np.zeros(6)
        for k in range(n):
            if ctx.abort_event.is_set():
                # hold: no further setpoint differs from the current one
                self.log.append((time.perf_counter(), k, self.joints()))
                t_req = ctx.control.requested_at
                raise JobCancelled("aborted during motion", how="abort", cycle=k,
                                   moving_cycles_after_abort=self.moving_cycles_after(t_req))
            if ctx.cancel_event.is_set():
                self._decelerate(vel, ctx)
                raise JobCancelled("stopped during motion", how="cancel", cycle=k)
            with self._lock:
                vel = (positions[k] - self.q) / self.dt
                self.q = positions[k].copy()
            self.log.append((time.perf_counter(), k, self.q.copy()))
            if k in events:
                self.gripper = events[k]
            if k % 25 == 0:
                ctx.progress(stage_from + (stage_to - stage_from) * k / max(1, n - 1), f"cycle {k}/{n}")
            delay = t0 + (k + 1) * wall_dt - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
        return {"cycles": n, "gripper": self.gripper}

    def moving_cycles_after(self, t: float | None) -> int:
        """Cycles of the last stream, after perf_counter time ``t``, whose setpoint moved."""
        if t is None:
            return 0
        moved, prev = 0, None
        for tw, _, q in self.log:
            if prev is not None and tw > t and np.abs(q - prev).max() > 1e-12:
                moved += 1
            prev = q
        return moved

    def _decelerate(self, vel: np.ndarray, ctx: StageContext, a_max: float = 10.0) -> None:
        """Controlled stop: v -> 0 at ``a_max`` [rad/s^2] per joint, one setpoint per cycle."""
        v = vel.copy()
        while np.abs(v).max() > 1e-9 and not ctx.abort_event.is_set():
            dv = np.clip(-v, -a_max * self.dt, a_max * self.dt)
            v = v + dv
            with self._lock:
                self.q = self.q + v * self.dt
            self.log.append((time.perf_counter(), -1, self.q.copy()))
            time.sleep(self.dt * self.time_scale)


# --- the simulated cell's stages -----------------------------------------------------------------
@dataclass(frozen=True)
class SimScene:
    object_id: str
    object2base: np.ndarray
    camera2base: np.ndarray


class SimCell:
    """SIMULATED CELL implementing :class:`~cell.service.stages.CellStages`.

    Parameters
    ----------
    config : SimConfig
    robot : optional
        The execute-stage robot; default a :class:`SimRobot` (a J519-driver adapter plugs in here).
    """

    name = "sim"

    def __init__(self, config: SimConfig, robot=None):
        from cell.model.gripper import load_gripper
        from cell.model.object import ObjectModel

        import ruckig  # noqa: F401  (imported here so the first job does not pay for it)
        import scipy.spatial  # noqa: F401

        from cell.motion.kinematics import Kinematics

        self.cfg = config
        self.kin = Kinematics.from_config()  # the motion area's analytic IK
        self.gripper = load_gripper()
        self.robot = robot if robot is not None else SimRobot(config.dt, config.time_scale)
        rng = np.random.default_rng(config.seed)
        self._models = {}
        for oid in SIM_OBJECTS:
            pts, nrm = sample_object(oid, 3000, rng)
            self._models[oid] = ObjectModel(oid, pts, nrm, watertight=True, normals_verified=True,
                                            source="sim")
        self._frame = 0
        self.scene = self._make_scene(config.object, rng)

    # --- scene and camera ----------------------------------------------------------------
    def _make_scene(self, object_id: str, rng: np.random.Generator) -> SimScene:
        c = self.cfg
        yaw = rng.uniform(-np.pi / 4, np.pi / 4)
        xy = [rng.uniform(*c.pose_x), rng.uniform(*c.pose_y)]
        object2base = make_transform(rotation_from_rotvec([0, 0, yaw]),
                                     [xy[0], xy[1], c.table_z + object_height(object_id) / 2])
        # camera above the workspace looking straight down (z_cam = -z_base)
        cam_r = np.array([[0, -1.0, 0], [-1.0, 0, 0], [0, 0, -1.0]])
        camera2base = make_transform(cam_r, [np.mean(c.pose_x), 0.0, c.table_z + c.camera_height])
        return SimScene(object_id, object2base, camera2base)

    def objects(self) -> list[str]:
        return [self.scene.object_id]

    def builtin_demos(self) -> list[dict]:
        """The stored demo of the simulated cell (inserted at start-up if missing)."""
        return [builtin_demo(self.scene.object_id)]

    def capture(self) -> np.ndarray:
        """One simulated depth frame as a point cloud (N, 3) in the camera frame [m]."""
        c = self.cfg
        self._frame += 1
        rng = np.random.default_rng((c.seed, self._frame))
        s = self.scene
        n_obj = c.camera_points // 2
        pts, nrm = sample_object(s.object_id, n_obj * 2, rng)
        pb = transform_points(s.object2base, pts)
        nb = nrm @ s.object2base[:3, :3].T
        cam = s.camera2base[:3, 3]
        pb = pb[np.einsum("ij,ij->i", nb, cam - pb) > 0][:n_obj]  # faces the camera (convex object)
        table = np.column_stack([rng.uniform(-0.25, 0.25, c.camera_points) + cam[0],
                                 rng.uniform(-0.25, 0.25, c.camera_points), np.full(c.camera_points, c.table_z)])
        local = transform_points(invert_transform(s.object2base), table)
        half = np.asarray(self._models[s.object_id].extents) / 2 + 0.002
        hidden = np.all(np.abs(local[:, :2]) < half[:2], axis=1)  # the object's footprint is occluded
        table = table[~hidden][: c.camera_points - len(pb)]
        cloud_b = np.vstack([pb, table])
        cloud_c = transform_points(invert_transform(s.camera2base), cloud_b)
        cloud_c[:, 2] += rng.normal(0, c.camera_noise, len(cloud_c))
        return cloud_c

    # --- stages ---------------------------------------------------------------------------
    def localise(self, object_id: str, ctx: StageContext) -> Localisation:
        """RANSAC table plane, cluster above it, ICP of the object model (sim perception)."""
        from scipy.spatial import cKDTree

        if object_id != self.scene.object_id:
            raise UnknownObject(f"object '{object_id}' is not in the simulated cell "
                                f"(it holds '{self.scene.object_id}')", object=object_id)
        cloud = transform_points(self.scene.camera2base, self.capture())
        ctx.progress(0.2, f"captured {len(cloud)} points")
        rng = np.random.default_rng(0)
        best, best_n = None, -1
        for _ in range(40):
            p = cloud[rng.choice(len(cloud), 3, replace=False)]
            nrm = np.cross(p[1] - p[0], p[2] - p[0])
            if np.linalg.norm(nrm) < 1e-9:
                continue
            nrm /= np.linalg.norm(nrm)
            d = np.abs((cloud - p[0]) @ nrm)
            k = int((d < 0.004).sum())
            if k > best_n:
                best, best_n = (p[0], nrm if nrm[2] > 0 else -nrm), k
        p0, n_t = best
        height = (cloud - p0) @ n_t
        obj = cloud[height > 0.006]
        ctx.progress(0.5, f"table plane: {best_n} inliers, {len(obj)} object points")
        if len(obj) < 50:
            raise PlanningFailed("no object above the table")
        ctx.check()
        model = self._models[object_id]
        # initial guess: footprint centre, resting on the table, yaw from the top-face points
        h = object_height(object_id)
        top = obj[height[height > 0.006] > h - 0.006]
        xy = top[:, :2].mean(0) if len(top) > 10 else obj[:, :2].mean(0)
        yaw = 0.0
        if len(top) > 10:
            ev = np.linalg.eigh(np.cov((top[:, :2] - xy).T))[1][:, -1]
            yaw = float(np.arctan2(ev[1], ev[0]))
            kind, dims = SIM_OBJECTS[object_id]
            if kind == "box" and dims[1] > dims[0]:
                yaw += np.pi / 2
        object2base = make_transform(rotation_from_rotvec([0, 0, yaw]),
                                     [xy[0], xy[1], float(p0 @ n_t) / n_t[2] + h / 2])
        tree = cKDTree(obj)
        rmse = np.inf
        for _ in range(15):  # point-to-point ICP (Kabsch), model -> cloud, visible side only
            mp = transform_points(object2base, model.points)
            mn = model.normals @ object2base[:3, :3].T
            vis = np.einsum("ij,ij->i", mn, self.scene.camera2base[:3, 3] - mp) > 0
            d, idx = tree.query(mp[vis])
            keep = d < 0.02
            a, b = mp[vis][keep], obj[idx[keep]]
            ca, cb = a.mean(0), b.mean(0)
            u, _, vt = np.linalg.svd((a - ca).T @ (b - cb))
            r = vt.T @ np.diag([1, 1, np.sign(np.linalg.det(vt.T @ u.T))]) @ u.T
            object2base = make_transform(r, cb - r @ ca) @ object2base
            rmse = float(np.sqrt(np.mean(d[keep] ** 2)))
        ctx.progress(1.0, f"ICP rmse {rmse * 1000:.2f} mm")
        return Localisation(object_id, object2base, rmse, len(obj), model, self.scene.camera2base)

    def teach(self, demo: dict, ctx: StageContext) -> dict:
        """Skill from a demonstration: hand landmarks (camera frame) or a contact region."""
        oid = demo["object"]
        if oid not in self._models:
            raise UnknownObject(f"the simulated cell has no object model '{oid}'", object=oid)
        model = self._models[oid]
        if demo["kind"] == "hand":
            lm = np.asarray(demo["landmarks"], dtype=float)
            if not np.all(np.isfinite(lm)):
                raise InvalidDemonstration("landmarks must be finite")
            loc = self.localise(oid, ctx) if oid == self.scene.object_id else None
            if loc is None:
                raise UnknownObject(f"object '{oid}' is not in view of the sim camera", object=oid)
            camera2object = invert_transform(loc.object2base) @ loc.camera2base
            p = transform_points(camera2object, lm)
            thumb, index, wrist = p[4], p[8], p[0]  # MediaPipe landmark order
            aperture = float(np.linalg.norm(index - thumb))
            if aperture < 0.005:
                raise InvalidDemonstration("thumb and index tips coincide")
            closing = _unit(index - thumb, "closing axis")
            centre = (thumb + index) / 2
            approach = centre - (wrist + p[5] + p[17]) / 3  # palm centre -> fingertips
            approach = _unit(approach - (approach @ closing) * closing, "approach")
            radius = 0.02
        else:
            centre = np.asarray(demo["contact"]["center"], float)
            radius = float(demo["contact"]["radius"])
            approach = _unit(np.asarray(demo["approach"], float), "approach")
            closing = demo.get("closing_axis")
            closing = None if closing is None else _unit(np.asarray(closing, float), "closing axis")
            aperture = None
        dist, _ = model.kdtree.query(centre)
        if demo["kind"] == "hand" and dist > 0.05:
            raise HandPlaneMissesObject(f"the demonstrated grasp is {dist * 1000:.0f} mm from the object")
        if (np.linalg.norm(model.points - centre, axis=1) < max(radius, dist + 0.005)).sum() < 5:
            raise EmptyContactRegion("no object surface within the contact region")
        ctx.progress(1.0, "skill extracted")
        return {"object": oid, "kind": demo["kind"], "contact_center": centre.tolist(),
                "contact_radius": radius, "approach": approach.tolist(),
                "closing_axis": None if closing is None else closing.tolist(),
                "aperture": aperture, "source": "sim"}

    def plan(self, loc: Localisation, skill: dict, ctx: StageContext) -> Grasp:
        """Antipodal search about the demonstrated approach: rotate the closing axis about it,
        slide along it, score pad-normal alignment and closeness to the demonstration."""
        model = loc.model
        z = _unit(np.asarray(skill["approach"], float), "approach")
        c = np.asarray(skill["contact_center"], float)
        demo_y = skill.get("closing_axis")
        ref = np.asarray(demo_y, float) if demo_y is not None else np.array([0, 1.0, 0])
        ref = ref - (ref @ z) * z
        if np.linalg.norm(ref) < 1e-6:
            ref = np.cross(z, [1.0, 0, 0]) if abs(z[0]) < 0.9 else np.cross(z, [0, 1.0, 0])
        ref /= np.linalg.norm(ref)
        pad = self.gripper.config.pad
        best = None
        angles = np.radians(np.arange(-90, 90, 7.5))
        for i, phi in enumerate(angles):
            y = rotation_from_rotvec(z * phi) @ ref
            x = np.cross(y, z)
            rot = np.column_stack([x, y, z])
            for dz in (-0.01, 0.0, 0.01):
                centre = c + dz * z
                local = (model.points - centre) @ rot  # model in the candidate gripper frame
                slab = (np.abs(local[:, 0]) < pad.width / 2) & (np.abs(local[:, 2]) < pad.length / 2)
                if slab.sum() < 10:
                    continue
                ys = local[slab, 1]
                width = float(ys.max() - ys.min())
                if not (self.gripper.d_min < width < self.gripper.d_max - 0.01):
                    continue
                ny = (model.normals[slab] @ rot)[:, 1]
                outer = (ys > ys.max() - 0.003) | (ys < ys.min() + 0.003)
                antipodal = float(np.mean(np.abs(ny[outer])))
                score = antipodal + 0.3 * abs(float(y @ ref)) - 2.0 * abs(dz)
                if best is None or score > best[0]:
                    mid = centre + rot[:, 1] * (ys.max() + ys.min()) / 2
                    best = (score, make_transform(rot, mid), width)
            if i % 6 == 0:
                ctx.progress(i / len(angles), f"{i}/{len(angles)} closing directions")
                ctx.check()
        if best is None:
            raise PlanningFailed("no antipodal grasp within the gripper stroke at the demonstrated contact")
        ctx.progress(1.0, f"grasp width {best[2] * 1000:.1f} mm, score {best[0]:.2f}")
        return Grasp(best[1], best[2], best[0])

    def _collides(self, loc: Localisation, g2o: np.ndarray, opening: float) -> bool:
        model_g = transform_points(invert_transform(g2o), loc.model.points)
        for box in self.gripper.boxes(opening):
            if np.any(np.all(np.abs(model_g - box.center) < box.size / 2, axis=1)):
                return True
            corners = box.center + box.size / 2 * np.array(
                [[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
            if transform_points(loc.object2base @ g2o, corners)[:, 2].min() < self.cfg.table_z + 0.002:
                return True
        return False

    def escape(self, loc: Localisation, grasp: Grasp, ctx: StageContext) -> Grasp:
        """Finger/palm boxes at the pre-close opening against the object and the table; if they
        collide, back off along the approach and turn about it until free."""
        opening = min(grasp.width + 0.02, self.gripper.d_max)
        g2o = grasp.gripper2object
        tries = [(0.0, 0.0)] + [(dz, da) for dz in (0.0, -0.005, -0.01, -0.015)
                                for da in (0.0, 0.17, -0.17, 0.35, -0.35)][1:]
        for i, (dz, da) in enumerate(tries):
            cand = g2o @ make_transform(rotation_from_rotvec([0, 0, da]), [0, 0, dz])
            if not self._collides(loc, cand, opening):
                ctx.progress(1.0, "collision-free" if i == 0 else f"escaped: dz {dz * 1000:.0f} mm, turn {np.degrees(da):.0f} deg")
                return Grasp(cand, grasp.width, grasp.score - abs(dz) - 0.1 * abs(da), escaped=i > 0,
                             extra=grasp.extra)
            ctx.check()
        raise PlanningFailed("no collision-free grasp near the planned one")

    def _segment(self, q0: np.ndarray, q1: np.ndarray, speed: float) -> np.ndarray:
        """Time-optimal jerk-limited joint motion q0 -> q1 sampled at dt (Ruckig, offline)."""
        from ruckig import InputParameter, Result, Ruckig, Trajectory

        inp = InputParameter(6)
        inp.current_position, inp.target_position = list(q0), list(q1)
        inp.current_velocity = inp.current_acceleration = [0.0] * 6
        inp.target_velocity = inp.target_acceleration = [0.0] * 6
        v = _VMAX * self.cfg.vel_scale * speed
        inp.max_velocity, inp.max_acceleration, inp.max_jerk = list(v), list(4 * v), list(40 * v)
        traj = Trajectory(6)
        if Ruckig(6).calculate(inp, traj) not in (Result.Working, Result.Finished):
            raise PlanningFailed("Ruckig could not plan a segment")
        n = max(2, int(np.ceil(traj.duration / self.cfg.dt)) + 1)
        return np.array([traj.at_time(min(k * self.cfg.dt, traj.duration))[0] for k in range(n)])

    def trajectory(self, loc: Localisation, grasp: Grasp, ctx: StageContext):
        """Home/current -> pre-grasp -> grasp (close) -> lift, IK per waypoint, Ruckig between."""
        from cell.motion.types import GripperEvent, JointTrajectory

        speed = float(ctx.options.get("speed", 1.0))
        g2b = loc.object2base @ grasp.gripper2object
        approach = g2b[:3, 2]
        pre = g2b.copy()
        pre[:3, 3] -= approach * self.cfg.pregrasp_offset
        lift = g2b.copy()
        lift[2, 3] += self.cfg.lift_height
        q_start = self.robot.joints()
        tcp2flange = self.gripper.gripper2flange
        q_pre = self.kin.ik_tcp(pre, tcp2flange, q_start)[0]
        q_grasp = self.kin.ik_tcp(g2b, tcp2flange, q_pre)[0]
        q_lift = self.kin.ik_tcp(lift, tcp2flange, q_grasp)[0]
        ctx.progress(0.5, "IK solved")
        segs, names, parts = [], ["approach", "grasp", "lift"], []
        start = 0
        for name, (a, b) in zip(names, [(q_start, q_pre), (q_pre, q_grasp), (q_grasp, q_lift)]):
            s = self._segment(a, b, speed)
            s = s if not segs else s[1:]
            segs.append(s)
            parts.append((name, start, start + len(s)))
            start += len(s)
        pos = np.vstack(segs)
        vel = np.gradient(pos, self.cfg.dt, axis=0)
        acc = np.gradient(vel, self.cfg.dt, axis=0)
        close_at = parts[1][2] - 1
        ctx.progress(1.0, f"{len(pos)} samples, {(len(pos) - 1) * self.cfg.dt:.2f} s")
        return JointTrajectory(self.cfg.dt, pos, vel, acc, parts, [GripperEvent(close_at, "close")])

    def execute(self, traj, ctx: StageContext) -> dict:
        return self.robot.run(traj, ctx)

    def post_rotate(self, loc: Localisation, grasp: Grasp, ctx: StageContext) -> dict:
        """Turn the grasped object about the wrist (J6) and back, e.g. for a side inspection."""
        q0 = self.robot.joints()
        q1 = q0.copy()
        q1[5] += self.cfg.post_rotate_angle
        speed = float(ctx.options.get("speed", 1.0))
        from cell.motion.types import JointTrajectory

        pos = np.vstack([self._segment(q0, q1, speed), self._segment(q1, q0, speed)[1:]])
        vel = np.gradient(pos, self.cfg.dt, axis=0)
        traj = JointTrajectory(self.cfg.dt, pos, vel, np.gradient(vel, self.cfg.dt, axis=0),
                               [("post_rotate", 0, len(pos))])
        rep = self.robot.run(traj, ctx)
        return {**rep, "angle": self.cfg.post_rotate_angle}

    def close(self) -> None:
        close = getattr(self.robot, "close", None)
        if close is not None:
            close()
