"""Running a pick in the physics cell: the part settles on the table, the arm tracks the planned
joint setpoints at the controller cycle, the gripper closes with its force limit, and the
``held`` evaluation after the lift, the 90 deg rotation and the hold.

The arm is position-controlled: every controller cycle (``traj.dt``, 8 ms) gives a setpoint
(positions and velocities), linearly interpolated over the physics steps of the cycle, tracked by
the joint servos of :mod:`cell.physics.model`. Gripper events of the trajectory switch the finger
actuators' target: ``open`` = the planned opening + ``gripper.open_margin``, ``close`` = past the
stroke end, so the finger force saturates at ``gripper.grip_force``.

Failure reasons (first one in time wins; see :func:`PickSimulator.run_pick`):
``arm_collision`` (a robot geom pressed on the table or a cell obstacle), ``knocked_before_close`` (the part moved
before the close), ``dropped_on_lift``, ``dropped_on_rotate``, ``joint_limit`` (the measured joints
left the URDF limits), ``slipped`` (held but moved in the gripper beyond the slip limits), and
``physics_unstable`` (the part moved faster than ``evaluate.unstable_speed``: the simulation, not
the pick, failed).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from cell.errors import CellError
from cell.transforms import invert_transform, make_transform

from .config import PhysicsConfig
from .model import CellModel

POST_SEGMENTS_RUN = ("to_pregrasp", "approach", "grasp", "lift", "rotate")

# geom role bits (PickSimulator._role)
_PART, _F1, _F2, _TABLE, _ARM_PALM, _ENV, _ROBOT = 1, 2, 4, 8, 16, 32, 64
# what a contact of a geom pair flags (PickSimulator._pair): part-finger 1 / 2, part-table,
# part-arm/palm, a robot geom on the table or an obstacle
_PAIR_F1, _PAIR_F2, _PAIR_PART_TABLE, _PAIR_ARM_PART, _PAIR_HIT = 1, 2, 4, 8, 16


def _pair_flags(r1: np.ndarray, r2: np.ndarray) -> np.ndarray:
    """What a contact between geoms of roles ``r1`` and ``r2`` (``_PART`` ... bit sets,
    broadcast) flags: ``_PAIR_F1`` / ``_F2`` / ``_PART_TABLE`` / ``_ARM_PART`` (the part
    against a finger, the table, the arm or palm) and ``_PAIR_HIT`` (the robot against the
    table or an obstacle, the part not involved), as int8 bits."""
    other = np.where(r1 & _PART, r2, np.where(r2 & _PART, r1, 0))
    hit = (((r1 | r2) & _PART) == 0) & ((((r1 & _ENV) != 0) & ((r2 & _ROBOT) != 0))
                                        | (((r2 & _ENV) != 0) & ((r1 & _ROBOT) != 0)))
    return (np.where(other & _F1, _PAIR_F1, 0) | np.where(other & _F2, _PAIR_F2, 0)
            | np.where(other & _TABLE, _PAIR_PART_TABLE, 0) | np.where(other & _ARM_PALM, _PAIR_ARM_PART, 0)
            | np.where(hit, _PAIR_HIT, 0)).astype(np.int8)


def _one_range(ids: np.ndarray, what: str) -> slice:
    """``ids`` (sorted indices) as the slice they fill; a :class:`PhysicsError` naming ``what``
    when they do not fill one range."""
    lo = int(ids[0])
    if not np.array_equal(ids, np.arange(lo, lo + len(ids))):
        raise PhysicsError(f"{what} do not fill one range ({ids.tolist()}): the cell model's layout changed")
    return slice(lo, lo + len(ids))


class PhysicsError(CellError):
    """The physics cell could not run the request."""

    code = "physics_error"


class PartNotAtRest(PhysicsError):
    """The part never came to rest on the table from any of the tried orientations."""

    code = "part_not_at_rest"


def _rot_angle_deg(r: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(r) - 1.0) / 2.0, -1.0, 1.0))))


def support_margin(points: np.ndarray, centre: np.ndarray) -> float:
    """How far ``centre`` (2,) lies inside the convex hull of ``points`` (N, 2) [m]: the smallest
    distance to the hull's edges, negative outside, -inf when the points span no area (fewer
    than 3, or on one line)."""
    from scipy.spatial import ConvexHull, QhullError

    if len(points) < 3:
        return float("-inf")
    try:
        h = ConvexHull(points)
    except (QhullError, ValueError):
        return float("-inf")
    # scipy's facet equations: unit outward normal n and offset c, n . x + c <= 0 inside
    return float(np.min(-(h.equations[:, :2] @ centre + h.equations[:, 2])))


def side_stream(rng: np.random.Generator) -> np.random.Generator:
    """A stream of its own for the draws that replace rejected ones, taken from ``rng`` without
    drawing from it (``rng`` goes on exactly as if nothing was taken: common random numbers, so a
    changed draw changes no other). The bit generator's jump where it has one (PCG64, numpy's
    default), else one seeded from its state."""
    bg = rng.bit_generator
    if hasattr(bg, "jumped"):
        return np.random.Generator(bg.jumped())
    st = repr(bg.state).encode()
    return np.random.default_rng(np.frombuffer(st[: len(st) // 4 * 4], np.uint32))


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """A uniformly random rotation (3, 3) (unit quaternion from a 4-D Gaussian)."""
    q = rng.normal(size=4)
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


@dataclass
class HeldResult:
    """The ``held`` block of one pick in physics.

    Attributes
    ----------
    success : bool
        Held after the rotation and the hold, slip within limits, no hit, no knock, no joint limit.
    reason : str or None
        Failure reason code (module docstring); None on success.
    held : bool
        Part in contact with both fingers and off the table at the end.
    held_after_lift : bool
    slip_m, slip_deg : float
        Part motion relative to the gripper from the end of the close to the end of the hold
        [m], [deg] (nan when it was never gripped).
    knock_m, knock_deg : float
        Part motion before the close [m], [deg].
    contacts : dict
        Flags: ``robot_table`` (a robot geom pressed on the table), ``arm_part_before_close``
        (an arm link or the palm touched the part before the close), ``fingers_on_part``
        (finger 1, finger 2 touching the part at the end).
    penetration_m : float
        Deepest contact penetration seen [m]; ``penetration`` flags it above the limit.
    joint_limit_exceeded : bool
    tracking_error_rad : float
        Largest joint tracking error seen [rad].
    sim_time_s, wall_time_s, cpu_time_s : float
        Simulated time, wall time and this process's CPU time of the run [s].
    events : list of (time [s], text)
    timing : dict
        Where the run's time went, per phase (the trajectory's segments ``to_pregrasp``,
        ``approach``, ``grasp`` (with the close dwell), ``lift``, ``rotate``, then ``hold``):
        ``{phase: {"sim_s", "steps", "wall_s", "cpu_s"}}`` (simulated time, physics steps, wall
        and this thread's CPU time [s]).
    """

    success: bool
    reason: str | None
    held: bool
    held_after_lift: bool
    slip_m: float
    slip_deg: float
    knock_m: float
    knock_deg: float
    contacts: dict
    penetration_m: float
    penetration: bool
    joint_limit_exceeded: bool
    tracking_error_rad: float
    sim_time_s: float
    wall_time_s: float
    cpu_time_s: float
    events: list = field(default_factory=list)
    timing: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        """JSON-ready (mm and deg for slip, as in reports)."""
        def num(x):
            return None if x is None or not np.isfinite(x) else float(x)
        return {"success": self.success, "reason": self.reason, "held": self.held,
                "held_after_lift": self.held_after_lift,
                "slip_mm": num(self.slip_m * 1000.0), "slip_deg": num(self.slip_deg),
                "knock_mm": num(self.knock_m * 1000.0), "knock_deg": num(self.knock_deg),
                "contacts": dict(self.contacts), "penetration": self.penetration,
                "penetration_mm": num(self.penetration_m * 1000.0),
                "joint_limit_exceeded": self.joint_limit_exceeded,
                "tracking_error_deg": num(np.degrees(self.tracking_error_rad)),
                "sim_time_s": self.sim_time_s, "wall_time_s": self.wall_time_s, "cpu_time_s": self.cpu_time_s,
                "events": [[round(t, 3), e] for t, e in self.events],
                "timing": {k: dict(v) for k, v in self.timing.items()}}


class PickSimulator:
    """One physics cell (one part) that runs picks.

    Parameters
    ----------
    cell : CellModel
        From :func:`cell.physics.model.build_cell_model` (with a part for picks).
    cfg : PhysicsConfig
    gripper : cell.model.gripper.ParallelGripper
    """

    def __init__(self, cell: CellModel, cfg: PhysicsConfig, gripper):
        import mujoco

        self.mj = mujoco
        self.cell = cell
        self.cfg = cfg
        self.gripper = gripper
        self.model = cell.model
        self.data = mujoco.MjData(self.model)
        self._tables = np.array(sorted(cell.geoms["table"]), int)
        g = cell.geoms
        self._part = g["part"]
        self._f1, self._f2 = g["finger1"], g["finger2"]
        self._robot = g["finger1"] | g["finger2"] | g["gripper"] | g["arm"]
        self._arm_or_palm = g["gripper"] | g["arm"]
        self._table = g["table"]
        # what the robot must not press on: the table and the cell obstacles
        self._env = g["table"] | g["obstacle"]
        # per geom id, its role as a bit set, so a step's contacts are classified in one numpy
        # pass (the Python loop over the contacts cost as much CPU as the physics step itself)
        self._role = np.zeros(self.model.ngeom, np.int16)
        for bit, ids in ((_PART, self._part), (_F1, self._f1), (_F2, self._f2), (_TABLE, self._table),
                         (_ARM_PALM, self._arm_or_palm), (_ENV, self._env), (_ROBOT, self._robot)):
            self._role[list(ids)] |= bit
        # per geom pair, what a contact between them flags (_PAIR_* bits), so a step's contacts
        # are classified by one table look-up and one reduction (a dozen numpy calls on a
        # handful of contacts had cost a quarter of the physics step's own CPU)
        self._pair = _pair_flags(self._role[:, None], self._role[None, :])
        # run_pick writes the arm's position and velocity servos through one view of ctrl and
        # reads its joints through one view of qpos: the cell's MJCF gives each one range (ctrl:
        # J1 position, J1 velocity, J2 ...), so the setpoints are put in ctrl's order once per pick
        arm_act = np.concatenate([cell.arm_pos_act, cell.arm_vel_act])
        self._arm_act_order = np.argsort(arm_act)
        self._arm_ctrl = _one_range(arm_act[self._arm_act_order], "the arm's actuators in ctrl")
        self._arm_qpos = _one_range(np.asarray(cell.arm_qpos), "the arm's joints in qpos")
        # the wake guard of a sleeping part (_robot_near_part): bounding boxes in the body frames,
        # fixed: one per robot body around its geoms, one per part piece and one around the part
        self._robot_bodies, self._robot_box = self._body_boxes(self._robot, merge=True)
        # squared farthest distance of a body's box from the body origin [m^2]
        self._robot_reach2 = ((np.abs(self._robot_box[:, :3]) + self._robot_box[:, 3:]) ** 2).sum(axis=1)
        # the bore's wall for the held phases (session 20, held_wall): off until the close, so not
        # in the guard's boxes (the guard wakes the part at the close at the latest)
        self._wall_table = np.array(sorted(g.get("part_table_only", ())), int)
        self._wall_robot = np.array(sorted(g.get("part_robot_only", ())), int)
        _, self._piece_box = self._body_boxes(self._part - set(self._wall_robot.tolist()), merge=False)
        lo = (self._piece_box[:, :3] - self._piece_box[:, 3:]).min(axis=0)
        hi = (self._piece_box[:, :3] + self._piece_box[:, 3:]).max(axis=0)
        self._part_box = np.concatenate([(lo + hi) / 2, (hi - lo) / 2])
        # the compiled disable flags (solver.disable), restored by place and run_pick: run_pick
        # turns multiccd off from an external grasp's close on (solver.external_grip_multiccd)
        self._disable0 = int(self.model.opt.disableflags)
        self._multiccd_bit = int(mujoco.mjtDisableBit.mjDSBL_MULTICCD)
        self.rest_object2base: np.ndarray | None = None
        self.rests_rejected: list[dict] = []  # settle's rests that _rest_stable turned down (last call)
        self.sleep_gate: dict | None = None  # place's _sleep_gate answer, logged by the next run_pick
        self.path_models = None  # the arm-path check's filtered model copies (cell.physics.pathcheck)

    # --- state ------------------------------------------------------------------------------
    def reset(self, q_arm: np.ndarray, half_opening: float) -> None:
        """Arm at ``q_arm`` [rad] at rest, fingers at ``half_opening`` [m], servos holding there."""
        m, d, c = self.model, self.data, self.cell
        self.held_wall(False)
        self.mj.mj_resetData(m, d)
        d.qpos[c.arm_qpos] = q_arm
        d.qpos[c.finger_qpos] = half_opening
        d.ctrl[c.arm_pos_act] = q_arm
        d.ctrl[c.arm_vel_act] = 0.0
        d.ctrl[c.finger_act] = half_opening
        self.mj.mj_forward(m, d)

    def held_wall(self, on: bool) -> None:
        """The bore's wall as the robot meets it (``bore_carve.wall_prism_m``, session 20): on,
        the robot collides with the wall prisms (``part/r*``) instead of the stacked pieces they
        stand in for, which keep their table contacts; off (the compiled model, every
        :meth:`reset`), the robot meets the pieces, exactly as without the prisms. :meth:`run_pick`
        switches it on at the close: the entry into the bore, and with it every verdict up to the
        close (the knock), is the plain carve's; the grip, lift, rotation and hold are on the
        prisms. No-op for a part without them."""
        if not len(self._wall_robot):
            return
        from .model import ENV, PART, PART_ROBOT_ONLY, PART_TABLE_ONLY, ROBOT

        m = self.model
        m.geom_contype[self._wall_table] = PART_TABLE_ONLY if on else PART
        m.geom_conaffinity[self._wall_table] = ENV if on else ENV | ROBOT
        m.geom_contype[self._wall_robot] = PART_ROBOT_ONLY
        m.geom_conaffinity[self._wall_robot] = ROBOT if on else 0

    def object2base(self) -> np.ndarray:
        """The part's pose now (4, 4) [m]."""
        d, b = self.data, self.cell.part_body
        return make_transform(d.xmat[b].reshape(3, 3).copy(), d.xpos[b].copy())

    def tcp2base(self) -> np.ndarray:
        d, s = self.data, self.cell.tcp_site
        return make_transform(d.site_xmat[s].reshape(3, 3).copy(), d.site_xpos[s].copy())

    def set_part(self, object2base: np.ndarray) -> None:
        """Put the part at ``object2base`` at rest."""
        d, a = self.data, self.cell.part_qpos
        q = np.zeros(4)
        self.mj.mju_mat2Quat(q, np.ascontiguousarray(object2base[:3, :3]).ravel())
        d.qpos[a:a + 3] = object2base[:3, 3]
        d.qpos[a + 3:a + 7] = q
        d.qvel[self.cell.part_dof:self.cell.part_dof + 6] = 0.0
        self.mj.mj_forward(self.model, d)

    def _part_speed(self) -> tuple[float, float]:
        v = self.data.qvel[self.cell.part_dof:self.cell.part_dof + 6]
        return float(np.linalg.norm(v[:3])), float(np.linalg.norm(v[3:]))

    def _steps(self, seconds: float) -> int:
        return max(1, int(round(seconds / self.model.opt.timestep)))

    # --- settling ---------------------------------------------------------------------------
    def settle(self, rng: np.random.Generator, xy, q_arm: np.ndarray, rotation=None) -> np.ndarray:
        """Drop the part from a random orientation above ``xy`` (base frame [m]) with the arm
        parked at ``q_arm`` and let it come to rest. Returns the rest pose object2base (4, 4).
        ``rotation`` (3, 3): drop it from this orientation instead (a feeder that presents the
        part the right way up); a drop that does not come to rest is retried from random ones.
        With ``settle.stable_check`` a rest must pass :meth:`_rest_stable`; an unstable one is
        logged in ``rests_rejected`` (with its ``"pose"``) and the part settles on from where the
        check left it. ``rng`` is drawn from exactly as without the check: up to the first
        rejection it is the same stream, after it any further orientation comes from a side
        stream (:func:`side_stream`), so the caller's next draws are the ones it had without the
        check, and every rest that is accepted where it was before is the same, bit for bit.

        Raises
        ------
        PartNotAtRest
            No rest within ``settle.max_time`` from ``settle.attempts`` orientations.
        """
        s = self.cfg.settle
        self.rests_rejected = []  # _rest_stable's answers for the rests this call turned down
        self._sleep(False)  # a rest pose is found by the part's own motion, never by sleeping
        draw = rng  # the side stream after a rejection: the draws main made stay the caller's
        for attempt in range(s.attempts):
            self.reset(q_arm, self.gripper.d_max / 2)
            r = np.asarray(rotation, float) if (rotation is not None and attempt == 0) else random_rotation(draw)
            verts = np.concatenate([v for v, _ in self.cell.part.hulls])
            low = float(np.min((verts @ r.T)[:, 2]))
            self.set_part(make_transform(r, [xy[0], xy[1], self.cell.table_z - low + s.drop_height]))
            # At rest = the pose moved less than rest_speed x rest_time over a rest_time window.
            # Not the instantaneous speed: a part on several contact hulls keeps micro-jitter
            # (measured: an upright mug on 18 CoACD pieces spikes to 6 mrad/s every ~0.2 s while
            # its pose turns 0.02 mrad in 1.2 s), so a speed test never sees it at rest.
            n_rest, n_max = self._steps(s.rest_time), self._steps(s.max_time)
            ref = self.object2base()
            i = k = 0  # steps in this attempt (the stability check's count too), in this window
            while i < n_max:
                self.mj.mj_step(self.model, self.data)
                i, k = i + 1, k + 1
                if k < n_rest:
                    continue
                k = 0
                pose = self.object2base()
                moved = float(np.linalg.norm(pose[:3, 3] - ref[:3, 3]))
                turned = np.radians(_rot_angle_deg(ref[:3, :3].T @ pose[:3, :3]))
                ref = pose
                if moved < s.rest_speed * s.rest_time and turned < s.rest_speed * s.rest_time:
                    if not self._on_table():  # at rest on the floor beside the table
                        break
                    check = self._rest_stable(pose, q_arm) if s.stable_check else None
                    if check is None or check["stable"]:
                        self.rest_object2base = pose
                        return pose
                    # balanced, not at rest: it goes on from where the check released it
                    self.rests_rejected.append({**check, "pose": pose})
                    if draw is rng:
                        draw = side_stream(rng)
                    i += check["steps"]
                    ref = self.object2base()
        raise PartNotAtRest(f"part '{self.cell.part.name}' did not come to rest on the table within "
                            f"{s.max_time} s from {s.attempts} random orientations")

    def _table_support(self) -> tuple[np.ndarray, float]:
        """The part's table contacts now (indices into ``data.contact``) and how far its centre of
        mass, projected along gravity, lies inside their convex hull [m] (:func:`support_margin`;
        -inf with fewer than 3 contacts or contacts on one line). Reads the last step's contacts."""
        d = self.data
        g = d.contact.geom[:d.ncon]
        on = np.flatnonzero(self._pair[g[:, 0], g[:, 1]] & _PAIR_PART_TABLE) if d.ncon else np.zeros(0, int)
        if len(on) < 3:
            return on, float("-inf")
        down = np.asarray(self.model.opt.gravity, float)
        down = down / np.linalg.norm(down)
        e1 = np.cross(down, [1.0, 0.0, 0.0] if abs(down[0]) < 0.9 else [0.0, 1.0, 0.0])
        e1 /= np.linalg.norm(e1)
        plane = np.stack([e1, np.cross(down, e1)], axis=1)  # (3, 2): the plane normal to gravity
        pts = np.asarray(d.contact.pos[:d.ncon], float)[on] @ plane
        return on, support_margin(pts, np.asarray(d.xipos[self.cell.part_body], float) @ plane)

    def _rest_stable(self, pose: np.ndarray, q_arm: np.ndarray) -> dict:
        """Whether the part, found at rest at ``pose`` (4, 4) by :meth:`settle`, rests stably
        there (``settle.stable_*``, session 21). Settling stops when the pose moved less than
        ``rest_speed`` over a window; a part balanced on an edge, a rim or one point (held there
        by soft rolling friction, or at the top of a slow rock) passes that and falls over later
        with nothing near: ``param_water_pipe`` #45 (internal, seed 11) rested on one table
        contact, was placed there and tipped 0.9 s later, charged as knocked_before_close.

        - stable at once when its centre of mass, along gravity, lies at least
          ``stable_support_margin_m`` inside the convex hull of its table contacts (a box on a
          face); nothing is stepped;
        - else (an edge, a rim, a line or one point: a part balanced, but also a cylinder on its
          side or a ball, which the hull cannot tell apart) released at ``pose`` at rest, as
          :meth:`place` puts it, and run awake for ``stable_time``: stable if it moved less than
          ``stable_max_m`` and turned less than ``stable_max_deg``. The run stops as soon as it
          moved more, and the model is left there (the part in motion) for settle to go on.

        Returns ``{"table_contacts", "support_margin_m", "moved_m", "turned_deg"`` (None when not
        run)``, "steps"`` (stepped here)``, "stable"}``."""
        s = self.cfg.settle
        on, margin = self._table_support()
        out = {"table_contacts": int(len(on)), "support_margin_m": margin, "moved_m": None,
               "turned_deg": None, "steps": 0, "stable": bool(margin >= s.stable_support_margin_m)}
        if out["stable"]:
            return out
        self.reset(q_arm, self.gripper.d_max / 2)
        self.set_part(pose)
        n, every = self._steps(s.stable_time), self._steps(0.05)
        moved = turned = 0.0
        for i in range(1, n + 1):
            self.mj.mj_step(self.model, self.data)
            if i % every and i < n:
                continue
            now = self.object2base()
            moved = float(np.linalg.norm(now[:3, 3] - pose[:3, 3]))
            turned = _rot_angle_deg(pose[:3, :3].T @ now[:3, :3])
            if moved >= s.stable_max_m or turned >= s.stable_max_deg:
                break
        out.update(moved_m=moved, turned_deg=turned, steps=i,
                   stable=bool(moved < s.stable_max_m and turned < s.stable_max_deg))
        return out

    def _on_table(self) -> bool:
        """The part touches the table (not fallen past its edge)."""
        self.mj.mj_forward(self.model, self.data)
        return bool(self._contacts()["part_table"])

    def place(self, object2base: np.ndarray, q_arm: np.ndarray, half_opening: float,
              sleep: bool = False) -> np.ndarray:
        """Arm at ``q_arm``, the part at a rest pose ``object2base``, ``settle.place_time`` of
        settling so the contacts with the table are established. Returns the part's pose after it.
        ``sleep``: MuJoCo's sleeping on from here if the placed part passes :meth:`_sleep_gate`
        (``solver.pick_sleep``; only for a :meth:`run_pick` next, whose wake guard switches it off
        before a robot body comes near; off for anything else that steps the model, e.g. the
        physics robot backend). The settling itself is always awake."""
        self.model.opt.disableflags = self._disable0
        self.reset(q_arm, half_opening)
        self._sleep(False)
        self.set_part(object2base)
        for _ in range(self._steps(self.cfg.settle.place_time)):
            self.mj.mj_step(self.model, self.data)
        # sleeping only for a part that rests on its support polygon and is dear to solve at rest
        # (_sleep_gate); awake otherwise, as main, for the whole pick
        self.sleep_gate = self._sleep_gate() if sleep else None
        if self.sleep_gate is not None and self.sleep_gate["allowed"]:
            self._sleep(True)
        self.rest_object2base = self.object2base()
        return self.rest_object2base

    def _sleep_gate(self) -> dict:
        """Whether the part just placed may sleep (``solver.pick_sleep``; session 18). Both must hold:

        - **dear at rest**: at least ``solver.sleep_min_table_contacts`` part-table contacts. Only
          then does sleeping pay: the pulley ``itodd_obj_08`` lying on its face (356 pieces) rests
          on 97-179 contacts at ~1 ms per step; every other benched part on <= 28, where the solve
          of the resting part costs about what the wake guard does;
        - **statically supported**: its centre of mass, projected along gravity, lies at least
          ``solver.sleep_support_margin_m`` inside the convex hull of those contacts. A part on
          fewer points (an edge, a rim, one point held by rolling friction) is balanced by soft
          friction and can creep with nothing near: the placed ``abc_obj_03`` #47 (seed 3) rests
          on one contact and moved 0.55 mm / 0.5 deg 1.0-1.5 s after placement, and a part frozen
          before that creep is not the part a finger meets (session 17).

        Returns ``{"table_contacts", "support_margin_m"`` (None when not computed, -inf when the
        contacts span no area)``, "allowed"}``."""
        s = self.cfg.solver
        on, margin = self._table_support()
        out = {"table_contacts": int(len(on)), "support_margin_m": None, "allowed": False}
        if len(on) < s.sleep_min_table_contacts:
            return out
        out["support_margin_m"] = margin
        out["allowed"] = bool(margin >= s.sleep_support_margin_m)
        return out

    def _sleep(self, on: bool) -> None:
        """MuJoCo's island sleeping on or off (``solver.pick_sleep``: on from :meth:`place` until
        :meth:`run_pick`'s wake guard switches it off; :meth:`settle` turns it off). A part at rest
        that nothing touches sleeps: its table contacts are not solved (``itodd_obj_08``, 356
        pieces: ~1 ms per step before the grasp, session 16). Switched off, MuJoCo wakes every
        sleeping tree at the start of the next step (``mj_wake``)."""
        bit = int(self.mj.mjtEnableBit.mjENBL_SLEEP)
        if on:
            self.model.opt.enableflags |= bit
            self.model.opt.sleep_tolerance = self.cfg.solver.sleep_tolerance
        else:
            self.model.opt.enableflags &= ~bit

    def _sleeping_allowed(self) -> bool:
        return bool(self.model.opt.enableflags & int(self.mj.mjtEnableBit.mjENBL_SLEEP))

    def _body_boxes(self, geoms, merge: bool) -> tuple[np.ndarray, np.ndarray]:
        """Boxes in their bodies' frames around ``geoms`` (MuJoCo's geom-frame boxes,
        ``geom_aabb``, turned into the body frame): ``(body ids (B,), boxes (B, 6) = centre, half
        size [m])``, one per body (``merge``) or one per geom."""
        m = self.model
        corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float)
        per_body: dict = {}
        for g in sorted(geoms):
            r = np.zeros(9)
            self.mj.mju_quat2Mat(r, m.geom_quat[g])
            box = m.geom_aabb[g]
            pts = (box[:3] + corners * box[3:]) @ r.reshape(3, 3).T + m.geom_pos[g]
            key = int(m.geom_bodyid[g]) if merge else g
            per_body.setdefault(key, []).append(pts)
        bodies, boxes = [], []
        for key, pts in per_body.items():
            pts = np.concatenate(pts)
            lo, hi = pts.min(axis=0), pts.max(axis=0)
            bodies.append(key)
            boxes.append(np.concatenate([(lo + hi) / 2, (hi - lo) / 2]))
        return np.array(bodies, int), np.array(boxes)

    def _robot_near_part(self, distance: float, last=None) -> tuple[bool, tuple]:
        """Whether a robot body (arm link, palm, finger with its pad tiles) may reach a part piece
        before the next check: its bounding box (world-aligned, around the body-frame box of its
        geoms; a lower bound of the true distance) is within ``distance`` [m] plus twice the most
        the box can have moved since the check ``last`` (origin shift + rotation change x the
        box's farthest point from the origin) of a piece's box. Returns ``(near, this check's
        state)``. The wake guard of a sleeping part (:meth:`run_pick`), run once per controller
        cycle: a body cannot cover more than twice the last cycle's travel in the next one (its
        joints would have to double their speed within 8 ms), and ``distance`` is the clearance
        left on top (the arm starts the trajectory at rest: no travel before the first check)."""
        d, b, sel, box = self.data, self.cell.part_body, self._robot_bodies, self._robot_box
        x = d.xpos[sel]
        rot = d.xmat[sel].reshape(-1, 3, 3)
        state = (x, rot)
        reach = distance
        if last is not None:
            # |shift + dR p| <= |shift| + ||dR||_F |p|, and (a + b)^2 <= 2 a^2 + 2 b^2
            dx, dr = x - last[0], rot - last[1]
            reach = distance + 2.0 * np.sqrt(2.0 * ((dx * dx).sum(axis=1)
                                                    + (dr * dr).sum(axis=(1, 2)) * self._robot_reach2))
        rc = x + (rot @ box[:, :3, None])[..., 0]
        rh = (np.abs(rot) @ box[:, 3:, None])[..., 0]
        pr = d.xmat[b].reshape(3, 3)
        pa = np.abs(pr)

        def gap2(c1, h1, c2, h2):
            g = np.maximum(0.0, np.abs(c1 - c2) - (h1 + h2))
            return (g * g).sum(axis=-1)

        # the whole part's box first: a body that far from it is that far from every piece
        close = gap2(rc, rh, d.xpos[b] + pr @ self._part_box[:3], pa @ self._part_box[3:]) < reach * reach
        if not close.any():
            return False, state
        pc = d.xpos[b] + self._piece_box[:, :3] @ pr.T
        ph = self._piece_box[:, 3:] @ pa.T
        r = np.broadcast_to(reach, close.shape)[close]
        return bool((gap2(rc[close][:, None], rh[close][:, None], pc[None], ph[None]) < (r * r)[:, None]).any()), state

    # --- contacts ---------------------------------------------------------------------------
    def _contact_bits(self) -> tuple[int, float, np.ndarray | None]:
        """The current contacts classified: their ``_PAIR_*`` flags OR-ed, the deepest
        penetration [m] (0 with no contact) and the per-contact flags (None with no contact).
        The per-cycle read of :meth:`run_pick` (and of :meth:`_contacts`): one look-up in the
        geom-pair table and two reductions."""
        d = self.data
        if d.ncon == 0:
            return 0, 0.0, None
        con = d.contact
        g = con.geom
        fl = self._pair[g[:, 0], g[:, 1]]
        return int(np.bitwise_or.reduce(fl)), max(0.0, -float(con.dist.min())), fl

    def _robot_env_force(self, fl: np.ndarray) -> tuple[float, str | None, str | None]:
        """The largest normal force [N] of a robot geom on the table or an obstacle among the
        current contacts flagged ``fl`` (:meth:`_contact_bits`) and the two geoms' names (robot,
        environment; None with no such contact)."""
        d, g = self.data, self.data.contact.geom
        f6 = np.zeros(6)
        best, robot, env = 0.0, None, None
        for i in np.flatnonzero(fl & _PAIR_HIT):
            a, b = int(g[i, 0]), int(g[i, 1])
            self.mj.mj_contactForce(self.model, d, int(i), f6)
            if abs(float(f6[0])) > best:
                best = abs(float(f6[0]))
                env_a = bool(self._role[a] & _ENV)
                robot = self.mj.mj_id2name(self.model, self.mj.mjtObj.mjOBJ_GEOM, b if env_a else a)
                env = self.mj.mj_id2name(self.model, self.mj.mjtObj.mjOBJ_GEOM, a if env_a else b)
        return best, robot, env

    def _contacts(self) -> dict:
        """Flags of the current contacts: part-finger1/2, part-table, robot-table force [N],
        arm/palm-part, deepest penetration [m]."""
        bits, depth, fl = self._contact_bits()
        out = {"f1": bool(bits & _PAIR_F1), "f2": bool(bits & _PAIR_F2), "part_table": bool(bits & _PAIR_PART_TABLE),
               "robot_table_n": 0.0, "arm_part": bool(bits & _PAIR_ARM_PART), "depth": depth}
        if bits & _PAIR_HIT:
            n, robot, env = self._robot_env_force(fl)
            out["robot_table_n"] = n
            if robot is not None:
                out["robot_table_geom"], out["robot_env_geom"] = robot, env
        return out

    def open_half(self, opening: float, internal: bool = False) -> float:
        """Finger joint value [m] of the ``open`` command for a planned ``opening`` [m]: the pad
        faces ``gripper.open_margin`` wider than planned (external), clipped to the stroke; for an
        internal grasp (the pad is the finger's outer face) the closed stroke end, whatever the
        bore: the fingers enter as narrow as they go and the grip spreads them to the wall, as a
        pneumatic gripper grips a bore (session 13)."""
        gc = self.cfg.gripper
        lo, hi = self.gripper.d_min / 2, self.gripper.d_max / 2
        if internal:
            return float(lo)
        return float(np.clip(opening / 2 + gc.open_margin / 2, lo, hi))

    # --- a pick -----------------------------------------------------------------------------
    def run_pick(self, traj, opening: float, internal: bool = False) -> HeldResult:
        """Execute ``traj`` (a planned grasp motion, :func:`cell.motion.trajectory.plan_grasp_motion`)
        up to the end of its ``rotate`` segment, then hold ``evaluate.hold_time``; the part must be
        at rest where :meth:`place` or :meth:`settle` left it, the arm at ``traj.positions[0]``.

        Parameters
        ----------
        traj : JointTrajectory
        opening : float
            Planned opening (pad-face distance) [m].
        internal : bool
            Internal grasp: the fingers open against the part's bore instead of closing on it.
        """
        t_wall, t_cpu = time.perf_counter(), time.process_time()
        m, d, c, ev, gc = self.model, self.data, self.cell, self.cfg.evaluate, self.cfg.gripper
        seg = {name: (a, b) for name, a, b in traj.segments}
        missing = [s for s in POST_SEGMENTS_RUN if s not in seg]
        if missing:
            raise PhysicsError(f"trajectory lacks segments {missing} (has {list(seg)})")
        end_k = seg["rotate"][1] - 1
        lift_end = seg["lift"][1] - 1
        grasp_end = seg["grasp"][1] - 1
        events = {e.index: e.action for e in traj.gripper_events}
        close_k = min((i for i, a in events.items() if a == "close"), default=None)
        if close_k is None:
            raise PhysicsError("trajectory has no close event")
        lo, hi = self.gripper.d_min / 2, self.gripper.d_max / 2
        open_half = self.open_half(opening, internal)
        close_target = hi + gc.close_overtravel if internal else lo - gc.close_overtravel
        pos, vel = np.asarray(traj.positions), np.asarray(traj.velocities)
        m.opt.disableflags = self._disable0
        # one contact point per convex pair from an external grasp's close on (session 20)
        grip_one_point = not internal and not self.cfg.solver.external_grip_multiccd
        nsub = max(1, int(round(traj.dt / m.opt.timestep)))
        h = m.opt.timestep
        log: list = []
        rest = self.rest_object2base if self.rest_object2base is not None else self.object2base()
        d.ctrl[c.finger_act] = open_half
        d.qpos[c.finger_qpos] = open_half
        self.mj.mj_forward(m, d)
        # The wake guard (solver.pick_sleep): the resting part may sleep only while every robot
        # body is farther from it than sleep_wake_distance_m plus twice its travel in the last
        # cycle, checked every controller cycle (_robot_near_part). Then, or at the
        # close at the latest, sleeping is off for the rest of the pick: every contact with the
        # part is solved awake (session 16: a finger entering the bore of a *sleeping* part
        # knocked it 3.71 mm where the awake part moved 0.55 mm on the same trajectory).
        wake_m = self.cfg.solver.sleep_wake_distance_m
        guard = [self._sleeping_allowed(), None]  # on, the last check's state
        gate = self.sleep_gate
        if gate is not None:
            sm = gate["support_margin_m"]
            log.append((float(d.time), "sleep gate: {} table contacts, support margin {}: {}".format(
                gate["table_contacts"], "-" if sm is None else f"{1000 * sm:.1f} mm",
                "asleep until the wake guard" if gate["allowed"] else "awake")))
            self.sleep_gate = None

        def wake(why):
            self._sleep(False)
            guard[0] = False
            log.append((float(d.time), f"part woken ({why}); sleeping off for the rest of the pick"))

        def check():
            near, guard[1] = self._robot_near_part(wake_m, guard[1])
            if near:
                wake(f"a robot body within {1000 * wake_m:.0f} mm + twice its last cycle's travel")

        if guard[0]:
            check()
        flags = {"robot_table": False, "robot_table_before_close": False, "robot_table_after_close": False,
                 "arm_part_before_close": False}
        depth, track, jl = 0.0, 0.0, False
        knock_m = knock_deg = 0.0
        grip2tcp = None
        held_lift = None
        slack = ev.joint_limit_slack

        # contact detection between meshes flickers from step to step: a finger counts as on the
        # part if it touched it within the last ``evaluate.held_window`` seconds
        window = max(1, int(round(ev.held_window / traj.dt)))
        last_touch = {"f1": -10**9, "f2": -10**9}
        cycle = [0]

        def held_now(bits):
            return (cycle[0] - last_touch["f1"] < window and cycle[0] - last_touch["f2"] < window
                    and not bits & _PAIR_PART_TABLE)

        # The loop's Python per physics step and per cycle kept to what it must do (session 19):
        # the views of mjData's fields, the step function and the contact read bound once (the
        # same mj_step calls with the same ctrl values in the same order: the pick bit for bit
        # the one of a step-by-step loop; tests/test_physics_pick_lean.py checks the values written)
        step, contact_bits = self.mj.mj_step, self._contact_bits
        # the arm's servos written per step through one view of ctrl, the setpoints in its order
        # (the same values into the same actuators as a fancy-indexed write, at a fraction of its cost)
        order = self._arm_act_order
        arm_ctrl = d.ctrl[self._arm_ctrl]
        frac = (np.arange(nsub) / nsub)[:, None]
        n_hold = int(round(ev.hold_time / traj.dt))
        # measured joints and the part's linear velocity per cycle, checked after the run (with
        # the setpoints: the trajectory's from its second point to the end of the rotation,
        # then the last one held)
        q_seen = np.empty((end_k + n_hold, len(c.arm_qpos)))
        v_seen = np.zeros((end_k + n_hold, 3))
        pd = c.part_dof
        qpos_arm = d.qpos[self._arm_qpos]
        qvel_part = d.qvel[pd:pd + 3]

        # the setpoint at the start of each physics step, every cycle's at once: the implicit
        # servo reaches it at the step's end, so the arm is where the trajectory is at every cycle
        q0s, v0s = pos[:end_k, None, :], vel[:end_k, None, :]
        sps = np.concatenate([q0s + frac[None] * (pos[1:end_k + 1, None, :] - q0s),
                              v0s + frac[None] * (vel[1:end_k + 1, None, :] - v0s)], axis=2)
        sps = np.ascontiguousarray(sps[:, :, order])

        def step_cycle(k_from, k_to, still=None):
            """One controller cycle: ``nsub`` physics steps from setpoint ``k_from`` to ``k_to``
            (``still``: the held setpoint, position and velocity, for ``k_from == k_to``); the
            cycle's contact flags and per-contact flags (:meth:`_contact_bits`)."""
            nonlocal depth
            i = cycle[0]
            if k_from == k_to:
                arm_ctrl[:] = still
                step(m, d, nsub)
            else:
                for sp in sps[k_from]:
                    arm_ctrl[:] = sp
                    step(m, d)
                if guard[0]:
                    check()
            v_seen[i] = qvel_part
            q_seen[i] = qpos_arm
            bits, dep, fl = contact_bits()
            if dep > depth:
                depth = dep
            cycle[0] = i + 1
            if bits & _PAIR_F1:
                last_touch["f1"] = i + 1
            if bits & _PAIR_F2:
                last_touch["f2"] = i + 1
            return bits, fl

        def slip_now():
            if grip2tcp is None:
                return float("nan"), float("nan")
            now = invert_transform(self.tcp2base()) @ self.object2base()
            delta = invert_transform(grip2tcp) @ now
            return float(np.linalg.norm(now[:3, 3] - grip2tcp[:3, 3])), _rot_angle_deg(delta[:3, :3])

        # per-phase cost (HeldResult.timing): the clocks read at each segment's first cycle
        timing: dict = {}
        starts = {a: name for name, (a, b) in seg.items() if name in POST_SEGMENTS_RUN}
        mark = [None, 0, 0.0, 0.0]  # phase, its first cycle, wall, thread CPU at its start

        def phase(name):
            w, cp = time.perf_counter(), time.thread_time()
            if mark[0] is not None:
                n = cycle[0] - mark[1]
                timing[mark[0]] = {"sim_s": round(n * traj.dt, 4), "steps": n * nsub,
                                   "wall_s": round(w - mark[2], 4), "cpu_s": round(cp - mark[3], 4)}
            mark[:] = [name, cycle[0], w, cp]

        table_n = ev.table_contact_force
        bits = self._contact_bits()[0]
        for k in range(0, end_k):
            if k in starts:
                phase(starts[k])
            act = events.get(k)
            if act == "open":
                d.ctrl[c.finger_act] = open_half
            elif act == "close":
                if guard[0]:
                    wake("the close")
                d.ctrl[c.finger_act] = close_target
                if grip_one_point:
                    m.opt.disableflags = self._disable0 | self._multiccd_bit
                    log.append((k * traj.dt, "one contact point per convex pair from the close (multiccd off)"))
                self.held_wall(True)
                p = invert_transform(rest) @ self.object2base()
                knock_m, knock_deg = float(np.linalg.norm(p[:3, 3])), _rot_angle_deg(p[:3, :3])
                log.append((k * traj.dt, "close"))
            bits, fl = step_cycle(k, k + 1)
            before_close = k + 1 <= close_k
            if bits & _PAIR_HIT:
                force, robot_geom, env_geom = self._robot_env_force(fl)
                if force > table_n:
                    if not flags["robot_table"]:
                        log.append(((k + 1) * traj.dt, f"{robot_geom} on {env_geom} ({force:.1f} N)"))
                    flags["robot_table"] = True
                    flags["robot_table_before_close" if before_close else "robot_table_after_close"] = True
            if before_close and bits & _PAIR_ARM_PART:
                flags["arm_part_before_close"] = True
            if k + 1 == grasp_end:
                grip2tcp = invert_transform(self.tcp2base()) @ self.object2base()
            if k + 1 == lift_end:
                held_lift = held_now(bits)
                log.append(((k + 1) * traj.dt, f"lifted: held {held_lift}, slip {1000 * slip_now()[0]:.1f} mm"))
        log.append((end_k * traj.dt, "rotated: slip {:.1f} mm {:.1f} deg".format(1000 * slip_now()[0], slip_now()[1])))
        if guard[0]:  # no close before the hold (not planned so): never hold a sleeping part
            wake("the hold")
        # hold at the last rotate setpoint
        phase("hold")
        still = np.concatenate([pos[end_k], vel[end_k]])[order]
        for _ in range(n_hold):
            bits, fl = step_cycle(end_k, end_k, still)
            if bits & _PAIR_HIT and self._robot_env_force(fl)[0] > table_n:
                flags["robot_table"] = flags["robot_table_after_close"] = True
        phase(None)
        # the model as compiled again (its flags, the bore's wall as the robot meets it before a close)
        m.opt.disableflags = self._disable0
        self.held_wall(False)
        held = held_now(bits)
        slip_m, slip_deg = slip_now()
        q_set = np.concatenate([pos[1:end_k + 1], np.repeat(pos[end_k:end_k + 1], n_hold, axis=0)])
        qs, qt = q_seen[:cycle[0]], q_set[:cycle[0]]
        track = float(np.max(np.abs(qs - qt))) if len(qs) else 0.0
        jl = bool(np.any(qs < c.joint_lower - slack) or np.any(qs > c.joint_upper + slack))
        log.append((end_k * traj.dt + ev.hold_time, f"after rotate + hold: held {held}, slip {1000 * slip_m:.1f} mm "
                                                    f"{slip_deg:.1f} deg"))
        # precedence follows time: before the close, then lift, rotation, whole-run checks; a
        # failed solve (the part flung faster than anything in the cell moves it) voids them all
        vs = v_seen[:cycle[0]]
        vmax = float(np.sqrt(np.max(np.einsum("ij,ij->i", vs, vs)))) if len(vs) else 0.0
        if vmax > ev.unstable_speed:
            reason = "physics_unstable"
            log.append((float(d.time), f"part speed {vmax:.1f} m/s > {ev.unstable_speed} m/s: the solve failed"))
        elif flags["robot_table_before_close"]:
            reason = "arm_collision"
        elif knock_m > ev.knock_m or knock_deg > ev.knock_deg:
            reason = "knocked_before_close"
        elif not held_lift:
            reason = "dropped_on_lift"
        elif not held:
            reason = "dropped_on_rotate"
        elif flags["robot_table_after_close"]:
            reason = "arm_collision"
        elif jl:
            reason = "joint_limit"
        elif not (slip_m <= ev.slip_max_m and slip_deg <= ev.slip_max_deg):
            reason = "slipped"
        else:
            reason = None
        contacts = {"robot_table": flags["robot_table"], "robot_table_before_close": flags["robot_table_before_close"],
                    "arm_part_before_close": flags["arm_part_before_close"],
                    "fingers_on_part": [bool(cycle[0] - last_touch[f] < window) for f in ("f1", "f2")], "part_on_table": bool(bits & _PAIR_PART_TABLE)}
        return HeldResult(success=reason is None, reason=reason, held=bool(held), held_after_lift=bool(held_lift),
                          slip_m=slip_m, slip_deg=slip_deg, knock_m=knock_m, knock_deg=knock_deg,
                          contacts=contacts, penetration_m=depth, penetration=bool(depth > ev.penetration_m),
                          joint_limit_exceeded=bool(jl), tracking_error_rad=track, sim_time_s=float(d.time),
                          wall_time_s=time.perf_counter() - t_wall, cpu_time_s=time.process_time() - t_cpu,
                          events=log, timing=timing)
