"""The physics cell judges picks by the simulated contact dynamics (issue 13).

Three tiny scenes on the LR Mate 200iD model with the SMC gripper, each a few seconds of
simulated time: a box pinched flat by the planner's grasp is held; the same grasp turned so one
pad misses the box drops it on the lift; a pinch that only catches the top of a mug's rim lets
the mug turn and slide in the gripper during the rotation (slipped). Each outcome is also run with MuJoCo's contacts disabled, and must then
come out differently: the verdicts come from the contact dynamics, not from the geometry alone.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from cell.builtin import MUG
from cell.transforms import make_transform, rotation_from_rotvec
from cell.config import CELL_YAML
from cell.configs import load_all
from cell.motion.kinematics import Kinematics

TABLE_Z = -0.33
BOX_AT = make_transform(rotation_from_rotvec([0.0, 0.0, 0.3]), [0.42, 0.02, TABLE_Z])  # upright: a rest pose
MUG_MASS = 0.30  # [kg] a ceramic mug of the built-in mug's size (test scene)


@pytest.fixture(scope="module")
def box_picker():
    from cell.builtin import make_box_part_mesh
    from cell.model.object import ObjectModel
    from cell.physics.pick import PhysicsPicker

    mesh = make_box_part_mesh()
    model = ObjectModel.from_trimesh(mesh, "builtin_box",
                                     load_all(CELL_YAML).planner.object_sampling)
    return PhysicsPicker("builtin_box", mesh, model, TABLE_Z, load_all(CELL_YAML))


@pytest.fixture(scope="module")
def box_plan(box_picker):
    """The planner's grasp of the box demo (contact region across the 45 mm faces, from above)."""
    from cell.physics.pick import _ctx
    from cell.pipeline.sim import builtin_demo

    rec = box_picker.planner.cell.teach(builtin_demo("builtin_box", np.eye(4)), _ctx())
    grasp, traj = box_picker.planner.plan(BOX_AT, rec)
    return grasp, traj


def _no_contact(picker):
    """The same cell with MuJoCo's contact dynamics switched off."""
    from cell.physics.model import build_cell_model
    from cell.physics.sim import PickSimulator

    cfg = picker.cfg
    off = dataclasses.replace(cfg, solver=dataclasses.replace(cfg.solver, disable=("contact",)))
    return PickSimulator(build_cell_model(off, picker.gripper, TABLE_Z, picker.spec), off, picker.gripper)


def _run(sim, object2base, traj, opening):
    sim.place(object2base, traj.positions[0], sim.gripper.d_max / 2, sleep=sim.cfg.solver.pick_sleep)
    return sim.run_pick(traj, opening)


def test_settled_part_is_at_rest_on_the_table(box_picker):
    rng = np.random.default_rng(3)
    pose = box_picker.stable_pose(rng, [0.42, 0.0])
    # a box at rest lies on one of its faces: one box axis vertical, its lowest corner on the table
    assert np.max(np.abs(pose[:3, :3][2])) > 0.999
    verts = np.concatenate([v for v, _ in box_picker.spec.hulls]) @ pose[:3, :3].T + pose[:3, 3]
    assert abs(verts[:, 2].min() - TABLE_Z) < 0.002


def test_planned_box_pinch_is_held(box_picker, box_plan):
    grasp, traj = box_plan
    assert grasp.extra["force_closure"] and grasp.extra["collision_free"]
    r = _run(box_picker.sim, BOX_AT, traj, grasp.width)
    assert r.success, r.to_dict()
    assert r.held and r.held_after_lift and r.contacts["fingers_on_part"] == [True, True]
    assert r.slip_m <= 0.010 and r.slip_deg <= 10.0
    assert not r.contacts["robot_table"] and not r.penetration
    # the part really went up with the gripper: 10 cm lift, then the turn about the TCP
    assert box_picker.sim.object2base()[2, 3] > BOX_AT[2, 3] + 0.08
    # the per-phase cost covers the whole run, phase by phase in time order
    t = r.timing
    assert list(t) == ["to_pregrasp", "approach", "grasp", "lift", "rotate", "hold"]
    assert t["hold"]["sim_s"] == pytest.approx(box_picker.cfg.evaluate.hold_time)
    dt = box_picker.sim.model.opt.timestep
    # the simulated time counts place()'s settle.place_time before the run too
    run_s = r.sim_time_s - box_picker.cfg.settle.place_time
    assert sum(p["steps"] for p in t.values()) * dt == pytest.approx(run_s, abs=1e-6)
    assert all(p["cpu_s"] > 0.0 for p in t.values())
    off = _run(_no_contact(box_picker), BOX_AT, traj, grasp.width)
    assert not off.success and not off.held


def test_one_pad_off_the_part_drops_it(box_picker, box_plan):
    from cell.motion.trajectory import plan_grasp_motion

    grasp, _ = box_plan
    g = box_picker.gripper
    g2b = BOX_AT @ grasp.gripper2object
    # turn the gripper by 15 deg about the approach through finger 2's pad centre and slide it
    # 30 mm along the box's long side: half of pad 2 stays on its face, pad 1 hangs past the box
    # end (box 60 mm along its x, pads 20 mm wide); the open fingers still clear the box
    pivot = g2b[:3, :3] @ np.array([0.0, -grasp.width / 2, 0.0]) + g2b[:3, 3]
    turn = rotation_from_rotvec(g2b[:3, 2] * np.radians(15.0))
    bad = g2b.copy()
    bad[:3, :3] = turn @ g2b[:3, :3]
    bad[:3, 3] = turn @ (g2b[:3, 3] - pivot) + pivot + 0.030 * BOX_AT[:3, 0]
    pad1 = bad[:3, :3] @ np.array([0.0, grasp.width / 2, 0.0]) + bad[:3, 3]
    in_box = np.linalg.inv(BOX_AT) @ np.append(pad1, 1.0)
    assert abs(in_box[0]) - g.config.pad.width / 2 > 0.030
    traj = plan_grasp_motion(bad, box_picker.q_home, g.gripper2flange, kin=Kinematics(load_all(CELL_YAML).robot),
                             config=load_all(CELL_YAML).motion)
    r = _run(box_picker.sim, BOX_AT, traj, grasp.width)
    assert r.reason == "dropped_on_lift", r.to_dict()
    assert not r.held
    off = _run(_no_contact(box_picker), BOX_AT, traj, grasp.width)
    assert off.reason != "dropped_on_lift"


def _mug_spec(cfg, sectors=24):
    """The built-in mug as convex pieces: wall sectors and the bottom disc (no handle)."""
    import trimesh

    from cell.physics.model import PartSpec

    ro, ri, h, b = MUG["radius"], MUG["radius"] - MUG["wall"], MUG["height"], MUG["bottom"]
    hulls = []
    for k in range(sectors):
        a0, a1 = 2 * np.pi * k / sectors, 2 * np.pi * (k + 1) / sectors
        pts = [[r * np.cos(a), r * np.sin(a), z] for r in (ri, ro) for a in (a0, a1) for z in (0.0, h)]
        c = trimesh.convex.convex_hull(np.array(pts))
        hulls.append((np.asarray(c.vertices), np.asarray(c.faces)))
    c = trimesh.creation.cylinder(radius=ri, height=b, sections=24)
    c.apply_translation([0.0, 0.0, b / 2])
    hulls.append((np.asarray(c.vertices), np.asarray(c.faces)))
    vol = float(sum(trimesh.Trimesh(v, f).volume for v, f in hulls))
    return PartSpec("mug", hulls, MUG_MASS, vol, "test scene")


def test_pinch_grazing_a_mug_rim_slips():
    from cell.motion.trajectory import plan_grasp_motion
    from cell.physics.model import build_cell_model
    from cell.physics.sim import PickSimulator

    cfg, g = load_all(CELL_YAML).physics, load_all(CELL_YAML).gripper
    mc = load_all(CELL_YAML).motion
    # the paper's 90 deg turn about the closing axis: the mug's weight twists it about the line
    # through the two rim contacts
    mc = dataclasses.replace(mc, grasp=dataclasses.replace(mc.grasp, post_rotation_candidates=("+y", "-y")))
    q0 = np.asarray(mc.home_joints, float)
    spec = _mug_spec(cfg)
    at = make_transform(np.eye(3), [0.45, 0.0, TABLE_Z])
    # closing across the mug's diameter from above, the pads catching only the top 1.5 mm of the
    # wall (of their 20 mm): force-closed in the planner's two-contact terms. Measured over the
    # overlap (300 g mug, tiled compliant pads): 1-1.5 mm the mug goes up with the gripper and
    # slides out of the pads in the turn (dropped_on_rotate), 2 mm it turns and slides ~10 mm,
    # 2.5 mm and more it is held (< 10 mm).
    tcp = make_transform(np.column_stack([[1.0, 0, 0], [0, -1.0, 0], [0, 0, -1.0]]),
                         [at[0, 3], 0.0, TABLE_Z + MUG["height"] + g.config.pad.length / 2 - 0.0015])
    traj = plan_grasp_motion(tcp, q0, g.gripper2flange, kin=Kinematics(load_all(CELL_YAML).robot), config=mc)
    sims = {}
    for name, c in (("on", cfg), ("off", dataclasses.replace(cfg, solver=dataclasses.replace(cfg.solver, disable=("contact",))))):
        sim = PickSimulator(build_cell_model(c, g, TABLE_Z, spec), c, g)
        sim.place(at, traj.positions[0], g.d_max / 2)
        sims[name] = sim.run_pick(traj, 2 * MUG["radius"])
    r = sims["on"]
    # it was lifted (held after the lift), then the turn moved it out of the pads
    assert r.reason in ("slipped", "dropped_on_rotate"), r.to_dict()
    assert r.held_after_lift and not r.success and (r.slip_m > 0.010 or r.slip_deg > 10.0)
    assert not sims["off"].held_after_lift


def test_physics_robot_runs_a_job_in_two_parts_and_reports_held(box_picker, box_plan):
    """The execute-stage robot port on physics: the pipeline's two stream parts, state kept
    between them, the ``held`` block after the rotation; without contacts the part is not held."""
    from cell.physics.robot import PhysicsRobot
    from cell.physics.sim import PickSimulator
    from cell.pipeline.pipeline import EXECUTE_SEGMENTS, POST_SEGMENTS, _part
    from cell.pipeline.stages import StageContext

    grasp, traj = box_plan
    reports = {}
    for name, sim in (("on", PickSimulator(box_picker.sim.cell, box_picker.cfg, box_picker.gripper)),
                      ("off", _no_contact(box_picker))):
        robot = PhysicsRobot(sim, traj.positions[0])
        robot.present(BOX_AT)
        ctx = StageContext("t", lambda f, m: None)
        first = robot.run(_part(traj, EXECUTE_SEGMENTS), ctx)
        assert "held" not in first and first["backend"] == "physics"
        reports[name] = robot.run(_part(traj, POST_SEGMENTS), ctx)
        assert np.allclose(robot.joints(), traj.positions[-1], atol=2e-3)
    held = reports["on"]["held"]
    assert held["held"] and held["within_slip_limits"], held
    assert not reports["off"]["held"]["held"]


def test_a_part_flung_faster_than_the_cell_moves_it_is_physics_unstable(box_picker, box_plan):
    """The detector of a failed solve: with ``evaluate.unstable_speed`` below the speed the lift
    gives the held box, the same (otherwise held) pick is ``physics_unstable``; at the configured
    5 m/s it is held (test above)."""
    import dataclasses

    from cell.physics.model import build_cell_model
    from cell.physics.sim import PickSimulator

    grasp, traj = box_plan
    ph = box_picker.cfg
    slow = dataclasses.replace(ph, evaluate=dataclasses.replace(ph.evaluate, unstable_speed=0.02))
    sim = PickSimulator(build_cell_model(slow, box_picker.gripper, TABLE_Z, box_picker.spec), slow, box_picker.gripper)
    r = _run(sim, BOX_AT, traj, grasp.width)
    assert r.reason == "physics_unstable", r.to_dict()
    assert ph.evaluate.unstable_speed > 1.0


def test_pick_sleep_lets_the_untouched_part_sleep_in_place_never_in_settle(box_picker):
    """solver.pick_sleep (session 16): from place(sleep=True) on, the part resting untouched sleeps
    (MuJoCo island sleeping); settle() turns sleeping off, so rest poses come from the part's own
    motion, and place() without ``sleep`` leaves it off."""
    import dataclasses

    import mujoco

    sim = box_picker.sim
    cfg0 = sim.cfg
    body = sim.cell.part_body
    q = np.asarray(box_picker.q_home, float)
    try:
        # the gate of place opened (session 18; the box rests on 4 table contacts): MuJoCo's sleeping itself
        sim.cfg = dataclasses.replace(cfg0, solver=dataclasses.replace(cfg0.solver, pick_sleep=True,
                                                                       sleep_min_table_contacts=0))
        pose = sim.settle(np.random.default_rng(0), (0.45, 0.0), q)
        assert not sim.model.opt.enableflags & int(mujoco.mjtEnableBit.mjENBL_SLEEP)
        sim.place(pose, q, sim.gripper.d_max / 2, sleep=True)
        for _ in range(200):
            mujoco.mj_step(sim.model, sim.data)
        assert sim.data.body_awake[body] == int(mujoco.mjtSleepState.mjS_ASLEEP)
        # off (the default of place: anything but run_pick, e.g. the physics robot backend, which
        # has no wake guard): the same placement stays awake
        sim.place(pose, q, sim.gripper.d_max / 2)
        for _ in range(200):
            mujoco.mj_step(sim.model, sim.data)
        assert sim.data.body_awake[body] == int(mujoco.mjtSleepState.mjS_AWAKE)
    finally:
        sim.cfg = cfg0
        sim._sleep(False)


class _StepSpy:
    """The mujoco module as the simulator sees it (``PickSimulator.mj``), but every ``mj_step``
    also records, until the first robot-part contact: whether the part slept in that step and the
    true distance [m] from the robot geoms to the part pieces (``mj_geomDistance``, capped at
    ``cap``; pairs whose bounding spheres are farther apart than ``cap`` count as ``cap``)."""

    def __init__(self, mj, sim, cap: float):
        self._mj, self._sim, self._cap = mj, sim, cap
        g = sim.cell.geoms
        robot = np.array(sorted(g["finger1"] | g["finger2"] | g["gripper"] | g["arm"]))
        part = np.array(sorted(g["part"]))
        self._pairs = np.array([(a, b) for a in robot for b in part])
        self._robot = set(robot.tolist())
        self._part = set(part.tolist())
        self.rows: list = []  # (asleep, distance) per step
        self.touched = False

    def __getattr__(self, name):
        return getattr(self._mj, name)

    def _distance(self, m, d) -> float:
        a, b = self._pairs[:, 0], self._pairs[:, 1]
        spheres = np.linalg.norm(d.geom_xpos[a] - d.geom_xpos[b], axis=1) - m.geom_rbound[a] - m.geom_rbound[b]
        near = self._pairs[spheres < self._cap]
        return min([self._cap] + [self._mj.mj_geomDistance(m, d, int(i), int(j), self._cap, None) for i, j in near])

    def mj_step(self, m, d, nstep=1):
        for _ in range(nstep):
            self._mj.mj_step(m, d)
            if self.touched:
                continue
            asleep = d.body_awake[self._sim.cell.part_body] == int(self._mj.mjtSleepState.mjS_ASLEEP)
            self.rows.append((bool(asleep), float(self._distance(m, d))))
            g = d.contact.geom[:d.ncon]
            self.touched = any((int(i) in self._robot and int(j) in self._part) or
                               (int(j) in self._robot and int(i) in self._part) for i, j in g)


def test_pick_sleep_wake_guard_keeps_every_robot_part_contact_awake(box_picker, box_plan):
    """solver.pick_sleep with the wake guard (session 17): in a pick the resting part sleeps (the
    guard is not vacuous: most of the steps before the fingers come near), but never in a step
    where a robot geom is within half of ``sleep_wake_distance_m`` of it (the true distance), and it
    is awake when a finger first touches it; the verdict and slip are the awake pick's. Without the
    guard (the part sleeps until a contact or the close wakes it) the same check fails."""
    grasp, traj = box_plan
    sim = box_picker.sim
    cfg0 = sim.cfg
    wake_m = cfg0.solver.sleep_wake_distance_m
    assert wake_m > 0.0

    def run(sleep: bool, guarded: bool = True):
        # the gate of place opened (session 18; the box rests on 4 table contacts): the guard itself
        sim.cfg = dataclasses.replace(cfg0, solver=dataclasses.replace(cfg0.solver, pick_sleep=sleep,
                                                                       sleep_min_table_contacts=0))
        spy = _StepSpy(sim.mj, sim, wake_m)
        sim.mj = spy
        if not guarded:  # the mechanism removed: nothing but a contact (or the close) wakes the part
            sim._robot_near_part = lambda distance, last=None: (False, None)
        try:
            return _run(sim, BOX_AT, traj, grasp.width), spy.rows
        finally:
            sim.mj = spy._mj
            sim.__dict__.pop("_robot_near_part", None)

    try:
        awake, _ = run(False)
        held, rows = run(True)
        _, unguarded = run(True, guarded=False)
    finally:
        sim.cfg = cfg0
        sim._sleep(False)
    asleep_at = [dist for asleep, dist in rows if asleep]
    assert len(asleep_at) > 100, "the part never slept: the guard would prove nothing"
    assert min(asleep_at) >= wake_m / 2, min(asleep_at)
    assert not rows[-1][0], "the part must be awake at its first contact with a robot geom"
    assert any(asleep and dist < wake_m / 2 for asleep, dist in unguarded), "the check cannot fail"
    assert held.reason == awake.reason is None
    assert abs(held.slip_m - awake.slip_m) < 2e-4 and abs(held.knock_m - awake.knock_m) < 2e-4
    assert any("part woken" in e for _, e in held.events)


def _plate_spec(n=5, side=0.012, height=0.008, mass=0.05, feet=0.0):
    """A flat plate of n x n box pieces (side x side x height [m] each), lying on z = 0; with
    ``feet`` > 0 it stands 2 mm up on three 1 mm cube-ish feet, ``feet`` [m] from its centre."""
    import trimesh

    from cell.physics.model import PartSpec

    hulls = []
    up = 0.002 if feet else 0.0
    for i in range(n):
        for j in range(n):
            b = trimesh.creation.box(extents=(side, side, height))
            b.apply_translation([(i - (n - 1) / 2) * side, (j - (n - 1) / 2) * side, up + height / 2])
            hulls.append((np.asarray(b.vertices), np.asarray(b.faces)))
    for k in range(3 if feet else 0):
        a = np.radians(90.0 + 120.0 * k)
        b = trimesh.creation.box(extents=(0.001, 0.001, up))
        b.apply_translation([feet * np.cos(a), feet * np.sin(a), up / 2])
        hulls.append((np.asarray(b.vertices), np.asarray(b.faces)))
    return PartSpec("plate", hulls, mass, n * n * side * side * height, "test scene")


def test_support_margin_is_the_distance_inside_the_contacts_hull():
    from cell.physics.sim import support_margin

    sq = np.array([[0.0, 0.0], [0.04, 0.0], [0.04, 0.02], [0.0, 0.02], [0.01, 0.01]])
    assert support_margin(sq, np.array([0.01, 0.01])) == pytest.approx(0.01)
    assert support_margin(sq, np.array([0.03, 0.015])) == pytest.approx(0.005)
    assert support_margin(sq, np.array([0.05, 0.01])) == pytest.approx(-0.01)
    line = np.array([[0.0, 0.0], [0.01, 0.0], [0.03, 0.0]])  # an edge: no area
    assert support_margin(line, np.array([0.01, 0.0])) == float("-inf")
    assert support_margin(sq[:2], np.array([0.01, 0.0])) == float("-inf")


def test_pick_sleep_gate_sleeps_only_a_part_dear_at_rest_and_on_its_support_polygon(box_picker):
    """The gate of place (session 18, solver.sleep_min_table_contacts, sleep_support_margin_m): a
    many-piece plate lying flat (100 table contacts, its centre of mass 30 mm inside them) sleeps;
    the box standing on 4 contacts stays awake for the whole pick, as with pick_sleep off (sleeping
    pays nothing there), though MuJoCo would let it sleep (the gate opened, it does); the plate
    standing on three feet 1.5 mm from its centre of mass (balanced on a ~1 mm support margin)
    stays awake even with the contact count gate opened. Without either condition one of these
    fails."""
    import mujoco

    from cell.physics.model import build_cell_model
    from cell.physics.sim import PickSimulator

    configs = load_all(CELL_YAML)
    cfg0, g = configs.physics, configs.gripper
    assert cfg0.solver.sleep_min_table_contacts > 4 and cfg0.solver.sleep_support_margin_m > 0.0
    on = dataclasses.replace(cfg0, solver=dataclasses.replace(cfg0.solver, pick_sleep=True))
    q = np.asarray(configs.motion.home_joints, float)
    asleep = int(mujoco.mjtSleepState.mjS_ASLEEP)

    def placed(sim, pose, steps=200):
        sim.place(pose, q, g.d_max / 2, sleep=True)
        gate = dict(sim.sleep_gate)
        for _ in range(steps):
            mujoco.mj_step(sim.model, sim.data)
        return gate, int(sim.data.body_awake[sim.cell.part_body]) == asleep

    spec = _plate_spec()
    flat = make_transform(np.eye(3), [0.45, 0.0, TABLE_Z])
    plate = PickSimulator(build_cell_model(on, g, TABLE_Z, spec), on, g)
    gate, slept = placed(plate, flat)
    assert gate["allowed"] and gate["table_contacts"] >= on.solver.sleep_min_table_contacts, gate
    assert gate["support_margin_m"] == pytest.approx(0.030, abs=0.002)
    assert slept

    # the same plate balanced on three feet 1.5 mm from its centre (at rest, but on a support
    # polygon ~1 mm around its centre of mass), the count gate opened: the margin alone refuses it
    edge = dataclasses.replace(on, solver=dataclasses.replace(on.solver, sleep_min_table_contacts=1))
    plate2 = PickSimulator(build_cell_model(edge, g, TABLE_Z, _plate_spec(feet=0.0015)), edge, g)
    gate, slept = placed(plate2, flat)
    assert gate["table_contacts"] >= 3 and not gate["allowed"], gate
    assert 0.0 < gate["support_margin_m"] < on.solver.sleep_support_margin_m, gate
    assert not plate2._sleeping_allowed() and not slept
    # ... and lets it sleep with a margin below its own (the check is not vacuous)
    loose = dataclasses.replace(edge, solver=dataclasses.replace(edge.solver, sleep_support_margin_m=gate["support_margin_m"] / 2))
    plate2.cfg = loose
    gate2, slept = placed(plate2, flat)
    assert gate2["allowed"] and slept, gate2

    # the box on 4 contacts: refused by the count, so its pick is the pick with sleeping off
    sim = box_picker.sim
    keep = sim.cfg
    try:
        sim.cfg = on
        gate, slept = placed(sim, BOX_AT)
        assert gate["table_contacts"] < on.solver.sleep_min_table_contacts and not gate["allowed"], gate
        assert not slept and not sim._sleeping_allowed()
        sim.cfg = dataclasses.replace(on, solver=dataclasses.replace(on.solver, sleep_min_table_contacts=0))
        gate, slept = placed(sim, BOX_AT)
        assert gate["allowed"] and slept, "MuJoCo would let the box sleep: the gate is what keeps it awake"
    finally:
        sim.cfg = keep
        sim._sleep(False)
