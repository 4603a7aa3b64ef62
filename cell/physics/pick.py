"""A pick planned by the service's own code and executed in the physics cell.

:class:`ServicePlanner` is :class:`cell.pipeline.pipeline.PipelineCell` (the stages the cell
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
from dataclasses import dataclass

import numpy as np

from cell.configs import Configs
from cell.errors import CellError
from cell.transforms import invert_transform, make_transform, rotation_from_rotvec

from .model import build_cell_model, part_spec
from .sim import HeldResult, PickSimulator

UNREACHABLE_CODES = ("unreachable_pose", "cartesian_path_infeasible")


class RefusedGrasp(CellError):
    """A grasp the force-closure test refuses, with what the diagnostic mode planned for it
    (``grasp``, ``trajectory`` or ``trajectory_error``): the same code as the service's refusal."""

    code = "grasp_not_force_closure"

    def __init__(self, message: str, grasp=None, trajectory=None, trajectory_error=None, **detail):
        super().__init__(message, **detail)
        self.grasp, self.trajectory, self.trajectory_error = grasp, trajectory, trajectory_error


class _Home:
    """The execute-stage robot port as far as planning needs it: the arm's current joints."""

    def __init__(self, q):
        self._q = np.asarray(q, float)

    def joints(self) -> np.ndarray:
        return self._q.copy()


def _ctx():
    from cell.pipeline.stages import StageContext

    return StageContext("bench", lambda f, m: None)


class StageClock:
    """Wall and this thread's CPU time per named stage, summed over the calls since
    :meth:`reset` (``cell bench pick``'s per-sample ``timing``)."""

    def __init__(self):
        self.times: dict = {}

    def reset(self) -> None:
        self.times = {}

    def add(self, name: str, wall_s: float, cpu_s: float) -> None:
        t = self.times.setdefault(name, {"wall_s": 0.0, "cpu_s": 0.0, "calls": 0})
        t["wall_s"] += wall_s
        t["cpu_s"] += cpu_s
        t["calls"] += 1

    def timed(self, name: str, fn, *args, **kwargs):
        """``fn(*args, **kwargs)``, its time booked under ``name`` (also when it raises)."""
        w, c = time.perf_counter(), time.thread_time()
        try:
            return fn(*args, **kwargs)
        finally:
            self.add(name, time.perf_counter() - w, time.thread_time() - c)

    def rounded(self) -> dict:
        return {k: {"wall_s": round(v["wall_s"], 4), "cpu_s": round(v["cpu_s"], 4), "calls": v["calls"]}
                for k, v in self.times.items()}


class ServicePlanner:
    """The service's plan / escape / trajectory stages for one part (no camera, no robot).

    Parameters
    ----------
    model : cell.model.object.ObjectModel
    table_z : float
        Table top in the base frame [m].
    q_home : array-like, shape (6,)
        The arm's joints at the start of every job [rad].
    configs : cell.configs.Configs
        The cell's configuration: the control cycle, the localiser and grasp-stage settings
        (``configs.cell``) and the stages' parts (:func:`cell.pipeline.pipeline.stage_parts`).
    """

    def __init__(self, model, table_z: float, q_home, configs):
        from cell.pipeline.pipeline import PipelineCell, stage_parts

        class _Cell(PipelineCell):
            def skill(self, rec):
                # a prebuilt Skill (painted region of an operator demo) passes through
                return rec["_skill"] if "_skill" in rec else super().skill(rec)

        ccfg = configs.cell
        nominal = make_transform(np.eye(3), [0.0, 0.0, table_z])
        self.cell = _Cell(None, _Home(q_home), [model], np.eye(4), table_z, {model.name: nominal},
                          ccfg.sim.dt, ccfg.localise, ccfg.grasp, stage_parts(configs))
        self.model = model
        self.gripper = self.cell.gripper
        # (PickSimulator, PathCheckConfig): plan the trajectory with the arm-path check
        # (cell.physics.pathcheck); None: the service's trajectory stage as it is
        self.path_check = None
        self.table2base: np.ndarray | None = None  # set by use_camera
        # diagnostic (cell bench pick --execute-refused): a grasp the force-closure test refuses
        # is still refused, but its trajectory is planned and handed out with the refusal
        # (RefusedGrasp) so the bench can run it in physics; the headline verdicts are unchanged
        self.diagnose_refused = False
        # time per stage (plan, escape, trajectory = the motion plan with the arm-path check)
        self.clock = StageClock()

    def execute_refused(self, on: bool) -> None:
        """Diagnostic mode (:attr:`diagnose_refused`): the stages plan on past the force-closure
        test (``grasp.require_force_closure`` off inside), and :meth:`plan` / :meth:`plan_method`
        raise :class:`RefusedGrasp` (a ``grasp_not_force_closure`` refusal) carrying the refused
        grasp and its trajectory."""
        import dataclasses

        self.diagnose_refused = bool(on)
        self._require_fc = getattr(self, "_require_fc", self.cell.grasp_cfg.require_force_closure)
        self.cell.grasp_cfg = dataclasses.replace(self.cell.grasp_cfg,
                                                  require_force_closure=self._require_fc and not on)

    def _refuse_or_move(self, loc, grasp, fc_ok: bool, fc_reason: str):
        """The trajectory of ``grasp``; in the diagnostic mode a grasp out of force closure is
        refused as the service refuses it, with its trajectory (or the trajectory's own refusal)
        attached."""
        if not self.diagnose_refused or fc_ok or not self._require_fc:
            return self._trajectory(loc, grasp)
        try:
            traj, err = self._trajectory(loc, grasp), None
        except CellError as e:
            traj, err = None, e
        raise RefusedGrasp(f"the collision-free grasp is not in force closure ({fc_reason})", grasp=grasp,
                           trajectory=traj, trajectory_error=err, reason=fc_reason)

    def use_camera(self, camera_cfg, table2base: np.ndarray, mesh) -> None:
        """Localise through the service's localise stage on frames of the sim camera
        (``drivers.camera.sim``, its depth-noise model on) instead of being handed the pose.

        Parameters
        ----------
        camera_cfg : drivers.camera.config.CameraConfig
            ``config/camera.yaml``: its ``sim`` section and ``camera2base`` (= camera -> table
            frame, as the simulated cell reads it).
        table2base : ndarray (4, 4)
            The table frame (its top, z up) in the robot base [m]: where the camera looks. Also
            the part's expected pose (upright, yaw 0), the localiser's second guess after the
            previous part's pose, as in the service.
        mesh : trimesh.Trimesh
            The part as rendered (object frame [m]).
        """
        from drivers.camera.sim import SimCamera, SimObject, SimScene

        c = self.cell
        camera2table = camera_cfg.camera2base_matrix
        self.table2base = np.asarray(table2base, float)
        c.camera2base = self.table2base @ camera2table
        c._camera = SimCamera(camera_cfg.sim, camera2table, SimScene([SimObject(mesh, np.eye(4), name=self.model.name)])).start()
        c.parts[self.model.name].nominal_object2base = self.table2base.copy()

    def localise(self, object2base_true: np.ndarray):
        """The part placed at ``object2base_true`` (4, 4) [m], rendered by the sim camera (fresh
        depth noise) and found by the pipeline's localise stage (the part localiser: ICP from the
        last / expected pose, the global registration fallback). Returns its ``Localisation``
        (``object2base`` in the base frame). Needs :meth:`use_camera`.

        Raises
        ------
        cell.perception.errors.LocalisationFailed
            The localiser found no acceptable pose (the job would be refused).
        """
        if self.table2base is None:
            raise RuntimeError("ServicePlanner.localise needs use_camera first")
        c = self.cell
        c._camera.scene.objects[0].object2base = invert_transform(self.table2base) @ np.asarray(object2base_true, float)
        return c.localise(self.model.name, _ctx())

    @staticmethod
    def context():
        """The stage context the bench runs the stages in (no progress reporting); also what
        :func:`cell.physics.pathcheck.checked_grasp_motion` hands the trajectory stage."""
        return _ctx()

    def _trajectory(self, loc, grasp):
        if self.path_check is None:
            return self.clock.timed("trajectory", self.cell.trajectory, loc, grasp, _ctx())
        from .pathcheck import checked_grasp_motion

        sim, pc = self.path_check
        traj, _ = self.clock.timed("trajectory", checked_grasp_motion, self, sim, loc, grasp, pc.stride,
                                   pc.part_table_tolerance)
        return traj

    def localisation(self, object2base: np.ndarray):
        from cell.pipeline.stages import Localisation

        return Localisation.in_base(self.model.name, np.asarray(object2base, float), 0.0, 0, self.model)

    def plan(self, object2base: np.ndarray, skill_record: dict):
        """plan -> escape -> trajectory as the service runs them. Returns (Grasp, trajectory)."""
        ctx = _ctx()
        loc = self.localisation(object2base)
        grasp = self.clock.timed("plan", self.cell.plan, loc, skill_record, ctx)
        grasp = self.clock.timed("escape", self.cell.escape, loc, grasp, ctx)
        fc = grasp.extra.get("force_closure_detail", {})
        return grasp, self._refuse_or_move(loc, grasp, bool(grasp.extra.get("force_closure", True)),
                                           str(fc.get("reason", "")))

    # --- Table 3's methods (cell bench pick --methods isf,m1,m2) ------------------------------
    def _down_in_object(self, object2base: np.ndarray) -> np.ndarray:
        """Straight down (base -z) in the object frame of the localised pose."""
        return object2base[:3, :3].T @ np.array([0.0, 0.0, -1.0])

    def guided_starts(self, points: np.ndarray, object2base: np.ndarray, max_approach_deg: float) -> list:
        """ISF guided sampling (``cell.grasp.isf.isf_initial_poses``' scheme) over ``points``
        (N, 3), knowing the table: k-means centres of the points, each with the six
        principal-axis orientations plus straight down with the closing axis along each principal
        axis; only the starts whose approach is within ``max_approach_deg`` of straight down are
        kept (every method knows the table normal equally)."""
        from scipy.cluster.vq import kmeans2

        icfg = self.cell.planner_cfg.isf
        rng = np.random.default_rng(icfg.seed)
        k = min(icfg.clusters, len(points))
        centres, _ = kmeans2(points, k, seed=rng, minit="++")
        mu = points.mean(axis=0)
        _, _, vt = np.linalg.svd(points - mu, full_matrices=False)
        down = self._down_in_object(object2base)
        cos_max = np.cos(np.radians(max_approach_deg))
        poses = []
        for c in centres:
            frames = []
            for iy in range(3):
                for iz in range(3):
                    if iz != iy:
                        frames.append((vt[iy], vt[iz] * (1.0 if vt[iz] @ (mu - c) >= 0 else -1.0)))
                y = vt[iy] - (vt[iy] @ down) * down
                if np.linalg.norm(y) > 1e-6:
                    frames.append((y / np.linalg.norm(y), down))
            for y, z in frames:
                if z @ down < cos_max:
                    continue
                pose = np.eye(4)
                pose[:3, :3] = np.column_stack([np.cross(y, z), y, z])
                pose[:3, 3] = c
                poses.append(pose)
        return [poses[i] for i in rng.permutation(len(poses))]

    def _best_of(self, starts: list, skill, target, use_approach: bool, cfg, method: str, skills=None):
        """Refine from each start (``plan_isf``'s acceptance: converged, both pads in contact, in
        the stroke, E_total <= accept) and return the first accepted or the best run.
        ``skills``: one skill per start instead of ``skill`` (Method 2's tilted approaches);
        then ``(result, its skill)`` is returned."""
        from cell.errors import PlanningFailed
        from cell.grasp.isf import refine

        from cell.grasp.isf import initial_opening

        g, icfg = self.gripper, cfg.isf
        internal = bool(skill is not None and skill.internal)
        best, best_key, best_skill = None, None, skill
        for i, pose in enumerate(starts[: icfg.max_restarts]):
            sk = skill if skills is None else skills[i]
            # an internal grasp starts closed inside the region (as plan_lfd starts it), an
            # external one wide open
            opening = initial_opening(self.model, g, sk, pose, cfg) if internal else g.d_max
            r = refine(self.model, g, pose, opening, cfg, skill=sk, internal=internal, target_indices=target,
                       use_approach=use_approach, method=method)
            in_contact = min(r.contact_share) >= icfg.min_contact_share
            key = (not in_contact, r.E_total_mm)
            if best is None or key < best_key:
                best, best_key, best_skill = r, key, sk
            lo, hi = g.opening_range(internal)
            if r.converged and in_contact and lo + 1e-6 < r.opening < hi - 1e-6 \
                    and r.E_total_mm <= icfg.accept_E_total_mm:
                break
        if best is None:
            raise PlanningFailed(f"{method}: no start within reach of a top-mounted gripper")
        return best if skills is None else (best, best_skill)

    def _escape_and_move(self, object2base: np.ndarray, res, skill, target, use_approach: bool, cfg,
                         method: str):
        """The service's collision loop (part + table, force closure required) and trajectory
        stage for a grasp planned outside ``PipelineCell.plan``."""
        from cell.collision.minkowski import Floor
        from cell.collision.planner import plan_collision_free
        from cell.pipeline.errors import GraspNotForceClosure
        from cell.pipeline.stages import Grasp, GraspCore

        c = self.cell
        loc = self.localisation(object2base)
        scene = c.parts[self.model.name].collision
        scene.floor = Floor(object2base[:3, :3].T @ np.array([0.0, 0.0, 1.0]), c.table_z - float(object2base[2, 3]),
                            scene.cfg.floor.clearance)
        kw = {} if target is None else {"target_indices": target}
        internal = bool(skill is not None and skill.internal)
        safe = self.clock.timed("escape", plan_collision_free, scene, cfg, res.gripper2object, res.opening,
                                internal=internal, skill=skill, use_approach=use_approach, method=method, **kw)
        fc = safe.force_closure
        if c.grasp_cfg.require_force_closure and not fc.force_closure:
            raise GraspNotForceClosure(f"the collision-free grasp is not in force closure ({fc.reason})",
                                       reason=fc.reason)
        r = safe.grasp
        grasp = Grasp(r.gripper2object, r.opening, 1.0,
                      extra={"method": method, "region_fallback": bool(safe.region_fallback),
                             "force_closure": bool(fc.force_closure),
                             "force_closure_detail": {"reason": fc.reason, "contacts": list(fc.contacts)}},
                      core=GraspCore(r, skill))
        return grasp, self._refuse_or_move(loc, grasp, bool(fc.force_closure), fc.reason)

    def plan_method(self, method: str, object2base: np.ndarray, skill, max_approach_deg: float):
        """Table 3's honest methods on the localised pose (module docstring of cell.bench.pick):

        - ``isf``: no demonstration; guided starts over the whole part, pads matched to it;
        - ``m1``: region only; guided starts over the contact region, pads matched to it, no
          approach penalty (the approach comes from the sampling);
        - ``m2``: approach only; starts at the part's k-means centres with the demonstrated
          approach, the closing axis along each principal direction across it; pads matched to
          the whole part, approach penalty on, no grasp-point anchor, no region axis or width.
          The approach is mapped to the part as it lies as Method 3's is
          (:mod:`cell.grasp.variants`, the same ``grasp`` settings): the symmetric equivalent of
          the localised pose whose approach points nearest down, then each start tilted toward
          the table normal about its own closing axis (its penalty pulls toward that tilted
          approach), so the two methods differ only in what the region gives.
        """
        import dataclasses

        from cell.grasp.skill import Skill
        from cell.pipeline.errors import GraspNotForceClosure

        cfg = self.cell.planner_cfg
        pts = self.model.points
        every = np.arange(len(pts))
        if method == "isf":
            res = self._best_of(self.guided_starts(pts, object2base, max_approach_deg), None, None, False, cfg, "isf")
            return self._escape_and_move(object2base, res, None, None, False, cfg, "isf")
        if method == "m1":
            region = pts[skill.contact_indices]
            res = self._best_of(self.guided_starts(region, object2base, max_approach_deg), skill,
                                skill.contact_indices, False, cfg, "lfd")
            return self._escape_and_move(object2base, res, skill, None, False, cfg, "lfd")
        if method == "m2":
            from scipy.cluster.vq import kmeans2

            cfg2 = dataclasses.replace(cfg, lfd=dataclasses.replace(cfg.lfd, anchor_weight=0.0))
            starts, skills = self.m2_starts(skill, object2base)
            res, sk = self._best_of(starts, None, every, True, cfg2, "lfd", skills=skills)
            try:
                return self._escape_and_move(object2base, res, sk, every, True, cfg2, "lfd")
            except (GraspNotForceClosure, RefusedGrasp) as e:
                # Method 3's upright candidate, by the same rule (grasp.approach_tilt.upright):
                # the starts tilted near straight down, closing axes levelled; Method 2 has no
                # region, so only a refusal calls it
                tilt = self.cell.grasp_cfg.approach_tilt
                if not (tilt.enabled and tilt.upright.enabled):
                    raise
                first = e
            from cell.grasp.variants import upright_tilt

            starts, skills = self.m2_starts(skill, object2base, upright_tilt(tilt))
            res, sk = self._best_of(starts, None, every, True, cfg2, "lfd", skills=skills)
            try:
                return self._escape_and_move(object2base, res, sk, every, True, cfg2, "lfd")
            except (GraspNotForceClosure, RefusedGrasp):
                raise first from None
        raise ValueError(f"unknown method {method!r}")

    def m2_starts(self, skill, object2base: np.ndarray, tilt=None) -> tuple[list, list]:
        """Method 2's starts (4, 4 each) and the skill of each (approach only: the start's own
        approach, the whole part as its region, no anchor): the part's k-means centres, the
        demonstrated approach mapped to the part as it lies (:meth:`_m2_approach`), the closing
        axis along each principal direction across it, each start tilted (:meth:`_m2_tilted`;
        ``tilt``: those settings instead of ``grasp.approach_tilt``, e.g. the upright
        candidate's)."""
        import dataclasses

        from scipy.cluster.vq import kmeans2

        from cell.grasp.skill import Skill

        cfg = self.cell.planner_cfg
        pts = self.model.points
        only = Skill(approach=skill.approach, contact_indices=np.arange(len(pts)), grasp_point=pts.mean(axis=0),
                     kind="approach")
        z = self._m2_approach(skill.approach, object2base)
        down = self._down_in_object(object2base)
        rng = np.random.default_rng(cfg.isf.seed)
        centres, _ = kmeans2(pts, min(cfg.isf.clusters, len(pts)), seed=rng, minit="++")
        _, _, vt = np.linalg.svd(pts - pts.mean(axis=0), full_matrices=False)
        starts, skills = [], []
        for c in centres:
            for v in vt:
                y = v - (v @ z) * z
                if np.linalg.norm(y) < 1e-6:
                    continue
                y /= np.linalg.norm(y)
                pose = np.eye(4)
                pose[:3, :3] = self._m2_tilted(np.column_stack([np.cross(y, z), y, z]), down, c, tilt)
                pose[:3, 3] = c
                starts.append(pose)
                skills.append(dataclasses.replace(only, approach=pose[:3, 2].copy()))
        order = rng.permutation(len(starts))
        return [starts[i] for i in order], [skills[i] for i in order]

    def _m2_approach(self, approach: np.ndarray, object2base: np.ndarray) -> np.ndarray:
        """Method 2's approach (3,) on the part as it lies: the demonstrated ``approach`` turned
        by the symmetry of the part (``PipelineCell._symmetries``) that brings it nearest straight
        down, when that gains ``grasp.symmetric.min_twin_gain_deg`` (as Method 3's plan stage)."""
        from cell.grasp.variants import off_down_deg

        sym_cfg = self.cell.grasp_cfg.symmetric
        syms = self.cell._symmetries(self.model)
        down = self._down_in_object(object2base)
        if not syms:
            return approach
        offs = [off_down_deg(s[:3, :3] @ approach, down) for s in syms]
        k = int(np.argmin(offs))
        return syms[k][:3, :3] @ approach if offs[k] <= offs[0] - sym_cfg.min_twin_gain_deg else approach

    def _m2_tilted(self, frame: np.ndarray, down: np.ndarray, centre: np.ndarray, tilt=None) -> np.ndarray:
        """A Method 2 start's frame (3, 3; columns X, Y closing axis, Z approach) at ``centre`` (3,)
        [m] tilted toward ``down`` about its Y by Method 3's rule (``grasp.approach_tilt``), its
        closing axis levelled and tilted again (:func:`cell.grasp.variants.tilt_level_turns`), then
        squared to the faces it pinches through ``centre`` and tilted again
        (:func:`cell.grasp.variants.align_tilt_turns`): the same rule as Method 3's."""
        from cell.grasp.variants import align_tilt_turns, tilt_level_turns

        tilt = self.cell.grasp_cfg.approach_tilt if tilt is None else tilt
        if not tilt.enabled:
            return frame
        for _, _, rot in tilt_level_turns(frame, down, tilt):
            frame = rot @ frame
        for _, _, rot in align_tilt_turns(self.model, centre, frame, down, tilt):
            frame = rot @ frame
        return frame

    def plan_isf(self, object2base: np.ndarray):
        """The ISF baseline (no demonstration) through the same collision loop (against the part
        and the table, force closure required) and the same trajectory stage."""
        from cell.collision.minkowski import Floor
        from cell.collision.planner import plan_collision_free
        from cell.grasp.isf import plan_isf
        from cell.pipeline.errors import GraspNotForceClosure
        from cell.pipeline.stages import Grasp, GraspCore

        ctx = _ctx()
        loc = self.localisation(object2base)
        c = self.cell
        scene = c.parts[self.model.name].collision
        o2b = loc.object2base
        scene.floor = Floor(o2b[:3, :3].T @ np.array([0.0, 0.0, 1.0]), c.table_z - float(o2b[2, 3]),
                            scene.cfg.floor.clearance)
        res = self.clock.timed("plan", plan_isf, self.model, self.gripper, c.planner_cfg)
        safe = self.clock.timed("escape", plan_collision_free, scene, c.planner_cfg, res.gripper2object, res.opening,
                                internal=False, skill=None, use_approach=False, method="isf")
        fc = safe.force_closure
        if c.grasp_cfg.require_force_closure and not fc.force_closure:
            raise GraspNotForceClosure(f"the collision-free grasp is not in force closure ({fc.reason})",
                                       reason=fc.reason)
        r = safe.grasp
        grasp = Grasp(r.gripper2object, r.opening, 1.0, extra={"method": "isf", "region_fallback": False,
                                                               "force_closure": bool(fc.force_closure),
                                                               "force_closure_detail": {"reason": fc.reason,
                                                                                        "contacts": list(fc.contacts)}},
                      core=GraspCore(r, None))
        return grasp, self._refuse_or_move(loc, grasp, bool(fc.force_closure), fc.reason)


@dataclass
class PickOutcome:
    """One planned and executed pick.

    Attributes
    ----------
    reason : str or None
        Failure reason (``cell.physics.sim``, ``unreachable``, ``plan_refused:<code>``); None =
        success.
    held : HeldResult or None
        The physics evaluation (None: planning refused, nothing ran).
    grasp : Grasp or None
    plan_s, plan_cpu_s : float
        Planning wall time and this process's CPU time [s].
    physics_s : float
        Physics wall time [s] (``held.cpu_time_s`` its CPU time).
    refusal : str
        The planning error's message when planning refused ("" otherwise).
    timing : dict or None
        Where the sample's time went: the planning stages (``plan``: Method 3's plan stage or
        ISF's ``plan_isf``, Methods 1 and 2's refinement is in ``plan_s`` only; ``escape``: the
        collision loop; ``trajectory``: the motion plan with the arm-path check;
        each ``{"wall_s", "cpu_s", "calls"}``, this thread's CPU) and ``place`` (putting the part
        at its rest pose and settling its contacts, ``settle.place_time``); the physics run's
        own phases are ``held.timing``.
    refused : dict or None
        Diagnostic mode only (``ServicePlanner.execute_refused``): a force-closure refusal's grasp
        run in physics anyway: ``{"reason"`` (its physics verdict, None = it would have been
        held; ``unreachable`` / ``plan_refused:<code>`` when its trajectory was refused),
        ``"held"`` (the HeldResult's dict or None), ``"grasp"``, ``"contacts"`` (pad samples in
        contact per finger, the test's count)``}``. The headline ``reason`` stays the refusal.
    """

    reason: str | None
    held: HeldResult | None
    grasp: object
    plan_s: float
    plan_cpu_s: float
    physics_s: float
    refusal: str = ""
    refused: dict | None = None
    timing: dict | None = None


def failure_code(e: Exception) -> str:
    """A planning error as a bench reason: ``unreachable`` or ``plan_refused:<code>``."""
    code = getattr(e, "code", type(e).__name__)
    return "unreachable" if code in UNREACHABLE_CODES else f"plan_refused:{code}"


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
    configs : cell.configs.Configs
        The cell's configuration (physics, motion home joints, the cell's stage settings).
    arm_check : bool
        Plan the trajectory with the arm-path check (:mod:`cell.physics.pathcheck`).
    obstacles : bool
        Put ``physics.obstacles`` into the model.
    bores : sequence of cell.physics.hulls.Bore
        The part's known holes, cut out of its convex pieces (:func:`cell.physics.model.part_spec`).
    """

    def __init__(self, name: str, mesh, model, table_z: float, configs: Configs, arm_check: bool = False,
                 obstacles: bool = True, bores=()):
        self.cfg = configs.physics
        self.q_home = np.asarray(configs.motion.home_joints, float)
        self.planner = ServicePlanner(model, table_z, self.q_home, configs)
        self.gripper = self.planner.gripper
        # the per-part set-up, once per part (build_s: wall and this thread's CPU [s])
        clock = StageClock()
        self.spec = clock.timed("hulls", part_spec, name, mesh, self.cfg, tuple(bores))
        # the cell obstacles of physics.yaml in the model (and so in the arm-path check)
        cell = clock.timed("model", build_cell_model, self.cfg, self.gripper, table_z, self.spec,
                           self.cfg.obstacles if obstacles else ())
        self.sim = clock.timed("simulator", PickSimulator, cell, self.cfg, self.gripper)
        self.build_s = clock.rounded()
        self.table_z = float(table_z)
        if arm_check:
            self.planner.path_check = (self.sim, self.cfg.path_check)

    def stable_pose(self, rng: np.random.Generator, xy) -> np.ndarray:
        """A rest pose of the part from a random orientation (settled in physics)."""
        return self.sim.settle(rng, xy, self.q_home)

    def stable_pose_timed(self, rng: np.random.Generator, xy) -> tuple[np.ndarray | None, dict, Exception | None]:
        """:meth:`stable_pose` with its time (``{"wall_s", "cpu_s"}``, this thread's CPU; with
        ``"rests_rejected"``: how many unstable rests settle turned down, when any):
        ``(pose, time, None)``, or ``(None, time, PartNotAtRest)`` when it never came to rest."""
        from .sim import PartNotAtRest

        w, c = time.perf_counter(), time.thread_time()
        try:
            pose, err = self.stable_pose(rng, xy), None
        except PartNotAtRest as e:
            pose, err = None, e
        out = {"wall_s": round(time.perf_counter() - w, 4), "cpu_s": round(time.thread_time() - c, 4)}
        if self.sim.rests_rejected:
            out["rests_rejected"] = len(self.sim.rests_rejected)
        return pose, out, err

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
        self.planner.clock.timed("place", self.sim.place, object2base_true, traj.positions[0], self.gripper.d_max / 2,
                                 sleep=self.cfg.solver.pick_sleep)
        internal = bool(grasp.core.skill.internal) if grasp.core and grasp.core.skill is not None else False
        return self.sim.run_pick(traj, grasp.width, internal=internal)

    def pick_method(self, method: str, object2base_true: np.ndarray, object2base_planned: np.ndarray,
                    skill) -> PickOutcome:
        """:meth:`ServicePlanner.plan_method` on the planned pose, executed on the truth."""
        return self._run(lambda: self.planner.plan_method(method, object2base_planned, skill,
                                                          self.cfg.bench.max_approach_deg), object2base_true)

    def pick(self, object2base_true: np.ndarray, object2base_planned: np.ndarray,
             skill_record: dict | None) -> PickOutcome:
        """Plan on ``object2base_planned`` (``skill_record`` None = ISF), execute on the truth."""
        if skill_record is None:
            return self._run(lambda: self.planner.plan_isf(object2base_planned), object2base_true)
        return self._run(lambda: self.planner.plan(object2base_planned, skill_record), object2base_true)

    def execute_refused(self, on: bool = True) -> None:
        """Diagnostic mode: force-closure refusals stay refusals, and their grasps are also run
        in physics (:attr:`PickOutcome.refused`)."""
        self.planner.execute_refused(on)

    def _run_refused(self, e: "RefusedGrasp", object2base_true: np.ndarray) -> dict:
        g = e.grasp
        out = {"grasp": {"gripper2object": np.asarray(g.gripper2object).tolist(), "width": g.width,
                         "region_fallback": bool(g.extra.get("region_fallback", False))},
               "contacts": (g.extra.get("force_closure_detail") or {}).get("contacts"), "held": None}
        if e.trajectory is None:
            out["reason"] = failure_code(e.trajectory_error)
            return out
        held = self.execute(object2base_true, g, e.trajectory)
        out["reason"], out["held"] = held.reason, held.to_dict()
        return out

    def _run(self, plan, object2base_true: np.ndarray) -> PickOutcome:
        clock = self.planner.clock
        clock.reset()
        t0, c0 = time.perf_counter(), time.process_time()
        try:
            grasp, traj = plan()
        except RefusedGrasp as e:
            plan_s, plan_cpu = time.perf_counter() - t0, time.process_time() - c0
            refused = self._run_refused(e, object2base_true)
            return PickOutcome(failure_code(e), None, None, plan_s, plan_cpu, 0.0, refusal=str(e)[:400],
                               refused=refused, timing=clock.rounded())
        except CellError as e:
            return PickOutcome(failure_code(e), None, None, time.perf_counter() - t0, time.process_time() - c0, 0.0,
                               refusal=str(e)[:400], timing=clock.rounded())
        t1, c1 = time.perf_counter(), time.process_time()
        held = self.execute(object2base_true, grasp, traj)
        return PickOutcome(held.reason, held, grasp, t1 - t0, c1 - c0, time.perf_counter() - t1,
                           timing=clock.rounded())
