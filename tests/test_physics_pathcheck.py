"""Arm-path collision check (issue 13): a held part that the post-grasp rotation would sweep
through the table is re-planned with another rotation, or the job is refused by name before any
motion."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from cell.transforms import make_transform
from cell.config import CELL_YAML
from cell.configs import load_all

TABLE_Z = -0.33
BAR = (0.300, 0.030, 0.030)  # [m] a bar lying along its x


@pytest.fixture(scope="module")
def bar():
    import trimesh

    from cell.model.object import ObjectModel
    from cell.physics.pick import PhysicsPicker

    mesh = trimesh.creation.box(BAR)
    mesh.apply_translation([0.0, 0.0, BAR[2] / 2])
    model = ObjectModel.from_trimesh(mesh, "bar", load_all(CELL_YAML).planner.object_sampling)
    picker = PhysicsPicker("bar", mesh, model, TABLE_Z, load_all(CELL_YAML))
    at = make_transform(np.eye(3), [0.45, 0.0, TABLE_Z])
    # pinch across the bar's middle from above, the bar along the gripper x
    g2o = make_transform(np.column_stack([[1.0, 0, 0], [0, -1.0, 0], [0, 0, -1.0]]), [0.0, 0.0, 0.020])
    return picker, at, g2o


def _grasp(g2o):
    from cell.pipeline.stages import Grasp

    return Grasp(g2o, BAR[1], 1.0)


def test_rotation_through_the_table_is_refused_before_motion(bar):
    from cell.physics.pathcheck import ArmPathCollision, checked_grasp_motion, first_collision

    picker, at, g2o = bar
    planner, pc = picker.planner, picker.cfg.path_check
    loc = planner.localisation(at)
    mc = planner.cell.motion_cfg
    # only rotations about the closing axis: either sense swings a bar end 150 mm down from 115 mm up
    planner.cell.motion_cfg = dataclasses.replace(mc, grasp=dataclasses.replace(mc.grasp, post_rotation_candidates=("+y", "-y")))
    try:
        unchecked = planner.cell.trajectory(loc, _grasp(g2o), __import__("cell.physics.pick", fromlist=["_ctx"])._ctx())
        hit = first_collision(picker.sim, unchecked, at, g2o, BAR[1], pc.stride, pc.part_table_tolerance)
        assert hit is not None and hit["segment"] == "rotate" and "table" in hit["pair"]
        with pytest.raises(ArmPathCollision) as e:
            checked_grasp_motion(planner, picker.sim, loc, _grasp(g2o), pc.stride, pc.part_table_tolerance)
        assert e.value.code == "arm_path_collision"
        # every plannable arm branch x sense was checked (here two wrist branches), each hit named
        cands = e.value.detail["candidates"]
        assert len({(tuple(c["branch"]), c["rotation"]) for c in cands}) == len(cands) >= 2
        assert {c["rotation"] for c in cands} <= {"+y", "-y"}
        assert all(c["segment"] == "rotate" and "table" in c["pair"] for c in cands)
    finally:
        planner.cell.motion_cfg = mc
    # and the sweep is real: executed in physics, the bar hits the table and turns in the gripper
    picker.sim.place(at, unchecked.positions[0], picker.gripper.d_max / 2)
    r = picker.sim.run_pick(unchecked, BAR[1])
    assert not r.success


def test_rotation_about_the_bar_axis_is_chosen_and_holds(bar):
    from cell.physics.pathcheck import checked_grasp_motion, first_collision

    picker, at, g2o = bar
    planner, pc = picker.planner, picker.cfg.path_check
    loc = planner.localisation(at)
    traj, hits = checked_grasp_motion(planner, picker.sim, loc, _grasp(g2o), pc.stride, pc.part_table_tolerance)
    assert first_collision(picker.sim, traj, at, g2o, BAR[1], pc.stride, pc.part_table_tolerance) is None
    # every rejected candidate was a collision, and it reported where
    assert all("pair" in h and "segment" in h for h in hits)
    picker.sim.place(at, traj.positions[0], picker.gripper.d_max / 2)
    r = picker.sim.run_pick(traj, BAR[1])
    assert r.success, r.to_dict()


def test_open_fingers_on_the_table_are_found_before_the_close():
    """A grasp tilted 50 deg about the gripper x, its TCP 27 mm above the table: at the planned
    opening the lower finger's outer face clears the table by ~1.4 mm, opened as the gripper
    opens it (+ open_margin / 2 per side) it is ~0.9 mm into it. The check poses the open fingers;
    with the margin taken away it finds nothing before the close. In physics the open finger
    presses on the table (arm_collision)."""
    import trimesh

    from cell.model.object import ObjectModel
    from cell.motion.kinematics import Kinematics
    from cell.motion.trajectory import plan_grasp_motion
    from cell.physics.model import build_cell_model
    from cell.physics.pathcheck import first_collision
    from cell.physics.pick import PhysicsPicker
    from cell.physics.sim import PickSimulator
    from cell.transforms import rotation_from_rotvec

    cfg = load_all(CELL_YAML)
    size = (0.060, 0.030, 0.030)
    mesh = trimesh.creation.box(size)
    mesh.apply_translation([0.0, 0.0, size[2] / 2])
    model = ObjectModel.from_trimesh(mesh, "block", cfg.planner.object_sampling)
    picker = PhysicsPicker("block", mesh, model, TABLE_Z, cfg)
    at = make_transform(np.eye(3), [0.45, 0.0, TABLE_Z])
    down = np.column_stack([[1.0, 0, 0], [0, -1.0, 0], [0, 0, -1.0]])
    r = rotation_from_rotvec([np.radians(50.0), 0.0, 0.0]) @ down
    g2b = make_transform(r, [0.45, 0.0, TABLE_Z + 0.027])
    g2o = np.linalg.inv(at) @ g2b
    traj = plan_grasp_motion(g2b, np.asarray(cfg.motion.home_joints, float), picker.gripper.gripper2flange,
                             kin=Kinematics(cfg.robot), config=cfg.motion)
    close = next(e.index for e in traj.gripper_events if e.action == "close")
    pc = picker.cfg.path_check
    hit = first_collision(picker.sim, traj, at, g2o, size[1], 1, pc.part_table_tolerance)
    assert hit is not None and hit["index"] <= close and "table" in hit["pair"], hit
    assert any(n.startswith("robot/finger") for n in hit["pair"] if n)
    ph = picker.cfg
    shut = dataclasses.replace(ph, gripper=dataclasses.replace(ph.gripper, open_margin=0.0))
    sim0 = PickSimulator(build_cell_model(shut, picker.gripper, TABLE_Z, picker.spec), shut, picker.gripper)
    hit0 = first_collision(sim0, traj, at, g2o, size[1], 1, pc.part_table_tolerance)
    assert hit0 is None or hit0["index"] > close, hit0
    picker.sim.place(at, traj.positions[0], picker.gripper.d_max / 2)
    res = picker.sim.run_pick(traj, size[1])
    assert res.reason == "arm_collision" and res.contacts["robot_table_before_close"], res.to_dict()


def test_the_service_trajectory_stage_refuses_or_replans_a_sweep_through_the_table(bar):
    """The service's own trajectory stage (``PipelineCell.trajectory``) with the cell's arm-path
    check (:class:`CellPathChecker`, as the hardware cell builds it): rotations about the closing
    axis only are refused by name before any motion; with every rotation sense one about the
    bar's axis is chosen (any rejected candidates before it are recorded)."""
    from cell.motion.errors import ArmPathCollision
    from cell.physics.pathcheck import CellPathChecker, first_collision
    from cell.physics.pick import _ctx

    picker, at, g2o = bar
    cfg, pc = load_all(CELL_YAML), picker.cfg.path_check
    cell = picker.planner.cell
    loc = picker.planner.localisation(at)
    assert cell.path_check is None  # the planner's cell has no check of its own
    import trimesh

    mesh = trimesh.creation.box(BAR)
    mesh.apply_translation([0.0, 0.0, BAR[2] / 2])
    cell.path_check = CellPathChecker(cfg.physics, cfg.gripper, TABLE_Z, {loc.object_id: mesh})
    mc = cell.motion_cfg
    try:
        cell.motion_cfg = dataclasses.replace(mc, grasp=dataclasses.replace(mc.grasp, post_rotation_candidates=("+y", "-y")))
        with pytest.raises(ArmPathCollision) as e:
            cell.trajectory(loc, _grasp(g2o), _ctx())
        assert e.value.code == "arm_path_collision" and len(e.value.detail["candidates"]) >= 2
        cell.motion_cfg = mc
        traj = cell.trajectory(loc, _grasp(g2o), _ctx())
        info = cell._traj_info["path_check"]
        assert info["passed"] is True
        assert all("table" in " ".join(h["pair"]) for h in info["rejected"])
        assert first_collision(picker.sim, traj, at, g2o, BAR[1], pc.stride, pc.part_table_tolerance) is None
    finally:
        cell.motion_cfg = mc
        cell.path_check = None


def _reference_first_collision(sim, traj, object2base, gripper2object, opening, stride, tol):
    """The check's rules written plainly (every pose set from scratch, the held part's pose by
    4x4 products): what the optimised loop of ``first_collision`` must reproduce."""
    from cell.physics.pathcheck import _check_models

    mj, m, c = sim.mj, sim.model, sim.cell
    (m_pre, d_pre), (m_post, d_post) = _check_models(sim)
    close = min((e.index for e in traj.gripper_events if e.action == "close"), default=len(traj.positions))
    g = sim.gripper
    open_half, closed_half = sim.open_half(opening, False), float(np.clip(opening / 2, g.d_min / 2, g.d_max / 2))
    groups = {k: set(v) for k, v in (("robot", sim._robot), ("ap", sim._arm_or_palm), ("table", sim._table),
                                     ("part", sim._part), ("obst", sim.cell.geoms["obstacle"]))}
    idx = list(range(0, len(traj.positions), stride))
    if idx[-1] != len(traj.positions) - 1:
        idx.append(len(traj.positions) - 1)
    for k in idx:
        held = k >= close
        mm, d = (m_post, d_post) if held else (m_pre, d_pre)
        d.qpos[:] = m.qpos0
        d.qpos[c.arm_qpos] = traj.positions[k]
        d.qpos[c.finger_qpos] = closed_half if held else open_half
        o2b = object2base
        if held:
            mj.mj_kinematics(mm, d)
            t2b = np.eye(4)
            t2b[:3, :3], t2b[:3, 3] = d.site_xmat[c.tcp_site].reshape(3, 3), d.site_xpos[c.tcp_site]
            o2b = t2b @ np.linalg.inv(gripper2object)
        q = np.zeros(4)
        mj.mju_mat2Quat(q, np.ascontiguousarray(o2b[:3, :3]).ravel())
        d.qpos[c.part_qpos:c.part_qpos + 3], d.qpos[c.part_qpos + 3:c.part_qpos + 7] = o2b[:3, 3], q
        mj.mj_kinematics(mm, d)
        mj.mj_collision(mm, d)
        for n in range(d.ncon):
            pair, dist = (int(d.contact.geom1[n]), int(d.contact.geom2[n])), float(d.contact.dist[n])
            has = {k_: any(x in v for x in pair) for k_, v in groups.items()}
            env = has["table"] or has["obst"]
            bad = (env and has["robot"]) or (has["part"] and has["ap"] and not env)
            bad = bad and dist < 0
            if held and has["part"] and not has["robot"]:
                bad = bad or (has["table"] and dist < -tol) or (has["obst"] and not has["table"] and dist < 0)
            if bad:
                return k, [mj.mj_id2name(m, mj.mjtObj.mjOBJ_GEOM, x) for x in pair]
    return None


def test_first_collision_poses_what_the_plain_rules_pose(bar):
    """The optimised per-pose loop (arm joints only per pose, the held part composed by MuJoCo's
    pose product) finds the same first colliding sample and pair as the plain per-pose set-up,
    on perturbed pinches of the bar (tilts that sweep it or the fingers through the table, and
    clear ones), at stride 1 and the configured stride."""
    from cell.motion.kinematics import Kinematics
    from cell.motion.trajectory import plan_grasp_motion
    from cell.physics.pathcheck import first_collision
    from cell.transforms import rotation_from_rotvec

    picker, at, _ = bar
    cfg, pc = load_all(CELL_YAML), picker.cfg.path_check
    kin = Kinematics(cfg.robot)
    down = np.column_stack([[1.0, 0, 0], [0, -1.0, 0], [0, 0, -1.0]])
    rng = np.random.default_rng(5)
    seen = {"hit": 0, "clear": 0}
    for _ in range(16):
        g2b = make_transform(rotation_from_rotvec(rng.normal(size=3) * 0.5) @ down,
                             [0.45 + rng.uniform(-0.02, 0.02), rng.uniform(-0.02, 0.02), TABLE_Z + rng.uniform(0.005, 0.04)])
        g2o = np.linalg.inv(at) @ g2b
        try:
            traj = plan_grasp_motion(g2b, np.asarray(cfg.motion.home_joints, float), picker.gripper.gripper2flange,
                                     kin=kin, config=cfg.motion)
        except Exception:  # unreachable or off-branch perturbations: nothing to check
            continue
        for stride in (1, pc.stride):
            got = first_collision(picker.sim, traj, at, g2o, BAR[1], stride, pc.part_table_tolerance)
            want = _reference_first_collision(picker.sim, traj, at, g2o, BAR[1], stride, pc.part_table_tolerance)
            assert (got is None) == (want is None), (got, want)
            if got is not None:
                assert (got["index"], got["pair"]) == want
            seen["hit" if got else "clear"] += 1
    assert seen["hit"] >= 4 and seen["clear"] >= 2, seen


def _bar_trajectories(picker, at, seed: int, n: int):
    """Planned pinches of the bar perturbed in tilt and height (some sweep the fingers, the
    wrist or the bar through the table, some are clear): ``(trajectory, gripper2object)``."""
    from cell.motion.kinematics import Kinematics
    from cell.motion.trajectory import plan_grasp_motion
    from cell.transforms import rotation_from_rotvec

    cfg = load_all(CELL_YAML)
    kin = Kinematics(cfg.robot)
    down = np.column_stack([[1.0, 0, 0], [0, -1.0, 0], [0, 0, -1.0]])
    rng = np.random.default_rng(seed)
    out = []
    while len(out) < n:
        g2b = make_transform(rotation_from_rotvec(rng.normal(size=3) * 0.5) @ down,
                             [0.45 + rng.uniform(-0.02, 0.02), rng.uniform(-0.02, 0.02), TABLE_Z + rng.uniform(0.005, 0.04)])
        try:
            traj = plan_grasp_motion(g2b, np.asarray(cfg.motion.home_joints, float), picker.gripper.gripper2flange,
                                     kin=kin, config=cfg.motion)
        except Exception:  # unreachable or off-branch perturbations: nothing to check
            continue
        out.append((traj, np.linalg.inv(at) @ g2b))
    return out


def _spiked(traj, k: int, dq: np.ndarray):
    """``traj`` with sample ``k`` alone moved by ``dq`` (one pose pushed into the table or the
    bar between clear neighbours)."""
    import dataclasses as dc

    pos = np.array(traj.positions, float, copy=True)
    pos[k] += dq
    return dc.replace(traj, positions=pos)


def test_screened_check_flags_every_collision_of_the_per_sample_check(bar):
    """The batch screening (``path_check.screen_clearance_m``) gives the unscreened check's
    answer (same first colliding sample, pair, segment and depth) on perturbed pinches of the
    bar, and on trajectories with one sample alone pushed into the table or the bar. A screening
    that called a colliding pose clear (a bound above the true distance, a pair left out) returns
    None or a later sample on these."""
    from cell.physics.pathcheck import first_collision

    picker, at, _ = bar
    pc = picker.cfg.path_check
    assert pc.screen_clearance_m is not None
    rng = np.random.default_rng(11)
    seen = {"hit": 0, "clear": 0, "spike_hit": 0, "held_hit": 0}
    for traj, g2o in _bar_trajectories(picker, at, 7, 10):
        cases = [(traj, False)]
        close = min(e.index for e in traj.gripper_events if e.action == "close")
        for _ in range(5):
            k = int(rng.integers(1, len(traj.positions) - 1))
            dq = np.zeros(6)
            dq[int(rng.integers(1, 3))] = rng.choice([-1.0, 1.0]) * rng.uniform(0.2, 0.6)  # J2 or J3: down into the table
            cases.append((_spiked(traj, k, dq), True))
        for t, spike in cases:
            for stride in (1, pc.stride):
                want = first_collision(picker.sim, t, at, g2o, BAR[1], stride, pc.part_table_tolerance)
                got = first_collision(picker.sim, t, at, g2o, BAR[1], stride, pc.part_table_tolerance, False,
                                      pc.screen_clearance_m)
                assert (got is None) == (want is None), (got, want)
                if got is not None:
                    assert (got["index"], got["pair"], got["segment"]) == (want["index"], want["pair"], want["segment"])
                    assert got["depth_mm"] == pytest.approx(want["depth_mm"])
                    seen["spike_hit"] += spike
                    seen["held_hit"] += got["index"] >= close
                seen["hit" if got else "clear"] += 1
    assert seen["hit"] >= 10 and seen["clear"] >= 4 and seen["spike_hit"] >= 4 and seen["held_hit"] >= 2, seen
    # and the screening did skip poses (else the comparison above would be vacuous)
    calls = {"n": 0}
    real = picker.sim.mj

    class Counting:
        def __getattr__(self, name):
            return getattr(real, name)

        def mj_collision(self, mm, d):
            calls["n"] += 1
            real.mj_collision(mm, d)

    picker.sim.mj = Counting()
    try:
        first_collision(picker.sim, traj, at, g2o, BAR[1], 1, pc.part_table_tolerance)
        full, calls["n"] = calls["n"], 0
        first_collision(picker.sim, traj, at, g2o, BAR[1], 1, pc.part_table_tolerance, False, pc.screen_clearance_m)
        assert calls["n"] < 0.8 * full, (calls["n"], full)
    finally:
        picker.sim.mj = real


def test_screening_bounds_are_below_the_true_distances(bar):
    """``box_gap`` on the geoms' bounding boxes, posed by the screening's own batch kinematics,
    never exceeds MuJoCo's distance between the geoms (robot geom vs table, palm / links vs the
    part) over random arm configurations; and the batch kinematics poses every geom where
    ``mj_kinematics`` does."""
    from cell.physics.pathcheck import _check_models, _screen_model, _screened_clear, box_gap, first_collision

    picker, at, g2o = bar
    sim = picker.sim
    mj, m, c = sim.mj, sim.model, sim.cell
    sc = _screen_model(sim)
    assert sc is not None
    (mm, d), _ = _check_models(sim)
    rng = np.random.default_rng(3)
    lo, hi = m.jnt_range[:6, 0], m.jnt_range[:6, 1]
    parts = sorted(sim._part)
    checked = 0
    for _ in range(60):
        q = rng.uniform(lo, hi) * 0.6
        d.qpos[:] = m.qpos0
        d.qpos[c.arm_qpos] = q
        d.qpos[c.finger_qpos] = 0.02
        d.qpos[c.part_qpos:c.part_qpos + 3], d.qpos[c.part_qpos + 3:c.part_qpos + 7] = at[:3, 3], [1, 0, 0, 0]
        mj.mj_kinematics(mm, d)
        for g in sorted(sim._robot):
            b, ctr, r, h = sc["local"][g]
            wr = d.xmat[b].reshape(3, 3)
            wc = d.xpos[b] + wr @ ctr
            assert np.allclose(wr @ r, d.geom_xmat[g].reshape(3, 3), atol=1e-9)
            for other in [0] + (parts if g in sim._arm_or_palm else []):
                ob, octr, orr, oh = sc["local"][other]
                owr = d.xmat[ob].reshape(3, 3)
                bound = box_gap(wc, wr @ r, h, d.xpos[ob] + owr @ octr, owr @ orr, oh)
                true = mj.mj_geomDistance(mm, d, g, other, 10.0, None)
                assert bound <= true + 1e-9, (g, other, bound, true)
                checked += 1
    assert checked > 1000
    # the batch pass: every pose it calls clear is clear in MuJoCo's exact check (each pose
    # checked alone), and it does call most of a pinch's poses clear
    pc = picker.cfg.path_check
    for traj, g2o in _bar_trajectories(picker, at, 2, 3):
        close = min(e.index for e in traj.gripper_events if e.action == "close")
        held = np.arange(len(traj.positions)) >= close
        ok = _screened_clear(sim, np.asarray(traj.positions), held, sim.open_half(BAR[1]), BAR[1] / 2, at,
                             np.linalg.inv(g2o), pc.part_table_tolerance, pc.screen_clearance_m)
        assert ok.mean() > 0.5, ok.mean()
        for k in np.flatnonzero(ok)[::7]:
            one = dataclasses.replace(traj, positions=np.asarray(traj.positions)[k:k + 1], segments=[("x", 0, 1)],
                                      gripper_events=[type(traj.gripper_events[0])(0, "close")] if held[k] else [])
            assert first_collision(sim, one, at, g2o, BAR[1], 1, pc.part_table_tolerance) is None, k


def test_motion_bound_clears_a_pose_only_when_it_is_clear_by_its_margin(bar):
    """The screen's motion bound (a pose the arm has not moved far enough from the last pose
    screened clear to close any pair's proven slack is clear without being posed) clears no pose
    that is not: on planned bar pinches (some sweep the fingers, the wrist or the bar through the
    table), checked at every pose and at every 6th (the arm moves 6x as far between checked
    poses), every pose it clears unposed has each robot geom at least the screen's clearance from
    the table and, before the close, each arm link / the palm / the flange that far from the bar
    (MuJoCo's distance), and MuJoCo's own check of that pose alone finds no collision; the
    bound's answer is the plain screen's on every pose the plain screen clears; and it does skip
    poses (most of them on these pinches)."""
    from cell.physics.pathcheck import _check_models, _screen_model, _screened_clear, first_collision

    picker, at, _ = bar
    sim = picker.sim
    mj, m, c = sim.mj, sim.model, sim.cell
    pc = picker.cfg.path_check
    clearance = pc.screen_clearance_m
    (mm, d), _ = _check_models(sim)
    parts, table = sorted(sim._part), sorted(sim._table)
    # the robot geoms that move with the arm (MuJoCo never pairs the base, welded to the world,
    # with the table)
    moving = [g for g, mv in zip(sorted(sim._robot), _screen_model(sim)["kernel"]["geoms"][4]) if mv]
    skipped_all = posed_all = 0
    for traj, g2o in _bar_trajectories(picker, at, 2, 3):
        close = min(e.index for e in traj.gripper_events if e.action == "close")
        o2g = np.linalg.inv(g2o)
        for step in (1, 6):
            idx = np.arange(0, len(traj.positions), step)
            q = np.asarray(traj.positions)[idx]
            held = idx >= close
            args = (sim, q, held, sim.open_half(BAR[1]), BAR[1] / 2, at, o2g, pc.part_table_tolerance, clearance)
            stats = {}
            ok = _screened_clear(*args, motion_bound=True, stats=stats)
            plain = _screened_clear(*args, motion_bound=False)
            posed = stats["screened_mask"]
            # where a pose is posed the answer is the plain screen's; a pose cleared unposed follows a clear one
            assert np.array_equal(ok[posed], plain[posed])
            skipped = np.flatnonzero(ok & ~posed)
            skipped_all += len(skipped)
            posed_all += int(posed.sum())
            for k in skipped:
                d.qpos[:] = m.qpos0
                d.qpos[c.arm_qpos] = q[k]
                d.qpos[c.finger_qpos] = BAR[1] / 2 if held[k] else sim.open_half(BAR[1])
                d.qpos[c.part_qpos:c.part_qpos + 3], d.qpos[c.part_qpos + 3:c.part_qpos + 7] = at[:3, 3], [1, 0, 0, 0]
                mj.mj_kinematics(mm, d)
                for g in moving:
                    others = table + (parts if g in sim._arm_or_palm and not held[k] else [])
                    for other in others:
                        dist = mj.mj_geomDistance(mm, d, g, other, 10.0, None)
                        assert dist >= clearance - 1e-6, (step, int(k), g, other, dist)
                one = dataclasses.replace(traj, positions=q[k:k + 1], segments=[("x", 0, 1)],
                                          gripper_events=[type(traj.gripper_events[0])(0, "close")] if held[k] else [])
                assert first_collision(sim, one, at, g2o, BAR[1], 1, pc.part_table_tolerance) is None, (step, int(k))
    assert skipped_all > posed_all, (skipped_all, posed_all)


def test_motion_bound_does_not_skip_a_move_into_the_table(bar):
    """Two checked poses, the first clear above the bar, the second the same arm turned down at
    the shoulder until MuJoCo finds a robot geom in the table: the motion bound must not clear
    the second from the first, however small the turn that brings the collision (each of a
    series of turns, finer and finer, is screened as MuJoCo's own check of it alone says)."""
    from cell.physics.pathcheck import _screened_clear, first_collision

    picker, at, _ = bar
    sim = picker.sim
    pc = picker.cfg.path_check
    traj, g2o = _bar_trajectories(picker, at, 2, 1)[0]
    close = min(e.index for e in traj.gripper_events if e.action == "close")
    q_pre = np.asarray(traj.positions)[close // 2]  # on the way down, open, not holding
    o2g = np.linalg.inv(g2o)

    def collides(q):
        one = dataclasses.replace(traj, positions=q[None], segments=[("x", 0, 1)], gripper_events=[])
        return first_collision(sim, one, at, g2o, BAR[1], 1, pc.part_table_tolerance) is not None

    assert not collides(q_pre)
    # turn joint 2 (the shoulder) forward until the arm is in the table
    hit = None
    for dq in np.linspace(0.0, 1.2, 241)[1:]:
        q = q_pre.copy()
        q[1] += dq
        if collides(q):
            hit = dq
            break
    assert hit is not None
    tested = 0
    for dq in hit + np.array([0.0, 0.002, 0.02, 0.1]):
        q = q_pre.copy()
        q[1] += dq
        if not collides(q):
            continue
        pair = np.stack([q_pre, q])
        ok = _screened_clear(sim, pair, np.zeros(2, bool), sim.open_half(BAR[1]), BAR[1] / 2, at, o2g,
                             pc.part_table_tolerance, pc.screen_clearance_m, motion_bound=True)
        assert ok[0] and not ok[1], (dq, ok)
        tested += 1
    assert tested >= 2
