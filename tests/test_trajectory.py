"""Trajectories: grasp motion (straight lines, 90-degree turn, rest-to-rest, limits), joint moves,
and the sampled limit checker with named errors. Real Ruckig, real IK."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from cell.motion.errors import (
    CartesianPathInfeasible,
    InvalidJoints,
    InvalidPose,
    TrajectoryLimitViolation,
    UnreachablePose,
)
from cell.motion.kinematics import Kinematics
from cell.motion.trajectory import (
    check_trajectory,
    joint_limits_from,
    limit_ratios,
    plan_cartesian_segment,
    plan_grasp_motion,
    plan_joint_move,
)
from drivers.robot.types import JointTrajectory
from cell.config import CELL_YAML
from cell.configs import load_all


@pytest.fixture(scope="module")
def kin():
    return Kinematics(load_all(CELL_YAML).robot)


@pytest.fixture(scope="module")
def cfg():
    return load_all(CELL_YAML).motion


@pytest.fixture(scope="module")
def limits(kin, cfg):
    return joint_limits_from(kin.robot, cfg)


@pytest.fixture(scope="module")
def tool():
    """A gripper whose TCP is 0.15 m out along the flange z axis."""
    t = np.eye(4)
    t[2, 3] = 0.15
    return t


def _top_down(x, y, z, yaw=0.0):
    """TCP pose with z (approach) pointing down, rotated by ``yaw`` about base z."""
    c, s = math.cos(yaw), math.sin(yaw)
    t = np.eye(4)
    t[:3, :3] = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ np.diag([1.0, -1.0, -1.0])
    t[:3, 3] = [x, y, z]
    return t


@pytest.fixture(scope="module")
def grasp_traj(kin, cfg, tool):
    return plan_grasp_motion(_top_down(0.45, 0.05, -0.20, 0.3), np.array(cfg.home_joints), tool, kin=kin, config=cfg)


def _seg(traj, name):
    for n, a, b in traj.segments:
        if n == name:
            return a, b
    raise KeyError(name)


def _line_deviation(points):
    """Max distance [m] of points (K, 3) from the line through the first and last point."""
    d = points[-1] - points[0]
    d = d / np.linalg.norm(d)
    rel = points - points[0]
    return float(np.linalg.norm(rel - np.outer(rel @ d, d), axis=1).max())


def test_grasp_motion_passes_checker_and_rests_at_ends(grasp_traj, limits, cfg):
    """The grasp trajectory passes check_trajectory, starts at home and ends at rest at home."""
    t = grasp_traj
    check_trajectory(t, limits)
    assert t.dt == cfg.dt
    assert [s[0] for s in t.segments] == ["to_pregrasp", "approach", "grasp", "lift", "rotate", "return"]
    assert t.segments[0][1] == 0 and t.segments[-1][2] == len(t.positions)
    assert all(a <= b for _, a, b in t.segments)
    np.testing.assert_allclose(t.positions[0], cfg.home_joints, atol=1e-12)
    np.testing.assert_allclose(t.positions[-1], cfg.home_joints, atol=1e-12)
    for k in (0, -1):
        assert np.abs(t.velocities[k]).max() < 1e-9 and np.abs(t.accelerations[k]).max() < 1e-9
    # the streamed samples come to rest: last-cycle speed is a jerk ramp's tail, << v_max
    assert (np.abs(np.diff(t.positions[-2:], axis=0)) / t.dt).max() < 0.01
    assert (np.abs(np.diff(t.positions[:2], axis=0)) / t.dt).max() < 0.01
    assert t.positions.shape == t.velocities.shape == t.accelerations.shape


def test_approach_and_lift_are_straight_lines(grasp_traj, kin, tool):
    """Approach ends at the grasp pose along TCP z; lift goes straight up 0.10 m; both < 0.1 mm
    off the line with constant orientation."""
    t = grasp_traj
    grasp = _top_down(0.45, 0.05, -0.20, 0.3)
    for name in ("approach", "lift"):
        a, b = _seg(t, name)
        tcp = kin.tcp2base_batch(t.positions[a : b + 1], tool)
        assert b - a > 10
        assert _line_deviation(tcp[:, :3, 3]) < 1e-4, name
        assert np.abs(tcp[:, :3, :3] - tcp[0, :3, :3]).max() < 1e-6, name
    a, b = _seg(t, "approach")
    tcp = kin.tcp2base_batch(t.positions[[a, b]], tool)
    np.testing.assert_allclose(tcp[1], grasp, atol=1e-6)
    np.testing.assert_allclose(tcp[1, :3, 3] - tcp[0, :3, 3], 0.10 * grasp[:3, 2], atol=1e-6)
    a, b = _seg(t, "lift")
    tcp = kin.tcp2base_batch(t.positions[[a, b]], tool)
    np.testing.assert_allclose(tcp[1, :3, 3] - tcp[0, :3, 3], [0, 0, 0.10], atol=1e-6)


def test_gripper_closes_at_rest_at_the_grasp_pose(grasp_traj):
    """GripperEvent close at the start of the grasp dwell, where the robot rests."""
    a, b = _seg(grasp_traj, "grasp")
    actions = [(e.index, e.action) for e in grasp_traj.gripper_events]
    assert actions == [(0, "open"), (a, "close")]
    assert b - a >= int(0.5 / grasp_traj.dt)
    assert np.abs(grasp_traj.positions[a:b] - grasp_traj.positions[a]).max() == 0.0


def test_post_rotation_turns_tcp_90deg_about_horizontal_axis(grasp_traj, kin, tool):
    """Rotate: TCP stays put and turns 90 deg about one fixed horizontal axis."""
    a, b = _seg(grasp_traj, "rotate")
    tcp = kin.tcp2base_batch(grasp_traj.positions[a : b + 1], tool)
    assert np.abs(tcp[:, :3, 3] - tcp[0, :3, 3]).max() < 1e-4
    rel = tcp[-1, :3, :3] @ tcp[0, :3, :3].T  # rotation in base
    angle = math.acos(max(-1.0, min(1.0, (np.trace(rel) - 1) / 2)))
    assert angle == pytest.approx(math.pi / 2, abs=1e-6)
    axis = np.array([rel[2, 1] - rel[1, 2], rel[0, 2] - rel[2, 0], rel[1, 0] - rel[0, 1]])
    axis /= np.linalg.norm(axis)
    assert abs(axis[2]) < 1e-6
    # every intermediate orientation lies on the same one-axis rotation
    for k in range(1, len(tcp) - 1, 25):
        r = tcp[k, :3, :3] @ tcp[0, :3, :3].T
        w = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
        if np.linalg.norm(w) > 1e-6:
            assert abs(abs(w @ axis) / np.linalg.norm(w) - 1.0) < 1e-6
    # the approach axis ends horizontal
    assert abs(tcp[-1, 2, 2]) < 1e-6


def test_grasp_motion_at_4ms_and_to_a_place_pose(kin, cfg, tool, limits):
    """dt = 4 ms and a return to a separate place pose also pass the checker."""
    place = np.array([-0.6, 0.2, -0.2, 0.0, -1.2, 0.0])
    c = dataclasses.replace(cfg, grasp=dataclasses.replace(cfg.grasp, return_to="place", place_joints=tuple(place), release_at_place=True))
    t = plan_grasp_motion(_top_down(0.40, -0.10, -0.15), np.array(cfg.home_joints), tool, kin=kin, config=c, dt=0.004, speed_override=1.0)
    assert t.dt == 0.004
    check_trajectory(t, limits)
    np.testing.assert_allclose(t.positions[-1], place, atol=1e-12)
    assert t.gripper_events[-1].action == "open" and t.gripper_events[-1].index == len(t.positions) - 1


def test_velocity_spike_is_rejected_with_named_error(grasp_traj, limits):
    """One sample moved by 0.1 rad on joint 2 -> trajectory_limit_violation naming joint_2 velocity."""
    p = grasp_traj.positions.copy()
    k = len(p) // 2
    p[k, 1] += 0.1
    bad = dataclasses.replace(grasp_traj, positions=p)
    with pytest.raises(TrajectoryLimitViolation, match=r"joint_2 velocity .* exceeds the limit") as e:
        check_trajectory(bad, limits)
    assert e.value.code == "trajectory_limit_violation"
    d = e.value.detail
    assert d["joint"] == 2 and d["limit"] == "velocity"
    assert abs(d["time"] - k * grasp_traj.dt) <= grasp_traj.dt
    assert d["segment"] is not None


def test_checker_catches_position_acceleration_and_jerk(limits):
    """Out-of-range positions, an acceleration step and a start that is not at rest are rejected."""
    dt = 0.008
    n = 200
    q = np.zeros((n, 6))
    q[:, 4] = -1.0
    z = np.zeros_like(q)
    ok = JointTrajectory(dt=dt, positions=q, velocities=z, accelerations=z)
    check_trajectory(ok, limits)
    p = q.copy()
    p[50:, 0] = limits.upper[0] + 0.01
    with pytest.raises(TrajectoryLimitViolation, match="joint_1 position"):
        check_trajectory(dataclasses.replace(ok, positions=p), limits)
    # constant acceleration above the J3 limit from rest: acceleration is the first violation
    t = np.arange(n) * dt
    p = q.copy()
    p[:, 2] = 0.5 * (limits.acceleration[2] * 1.5) * np.minimum(t, 0.1) ** 2
    with pytest.raises(TrajectoryLimitViolation, match="joint_3 (acceleration|jerk)"):
        check_trajectory(dataclasses.replace(ok, positions=p), limits)
    # starts moving at full speed: the implied jump from rest is a velocity/accel/jerk violation
    p = q.copy()
    p[:, 5] = 0.5 * limits.velocity[5] * t
    with pytest.raises(TrajectoryLimitViolation, match="joint_6"):
        check_trajectory(dataclasses.replace(ok, positions=p), limits)
    nan = q.copy()
    nan[3, 3] = np.nan
    with pytest.raises(InvalidJoints, match="NaN"):
        check_trajectory(dataclasses.replace(ok, positions=nan), limits)


def test_unreachable_grasp_raises_before_any_trajectory(kin, cfg, tool):
    """A grasp 1.5 m away raises UnreachablePose; so does a NaN pose (InvalidPose) / NaN start."""
    with pytest.raises(UnreachablePose, match="grasp pose unreachable") as e:
        plan_grasp_motion(_top_down(1.5, 0.0, -0.2), np.array(cfg.home_joints), tool, kin=kin, config=cfg)
    assert e.value.code == "unreachable_pose" and e.value.detail["waypoint"] == "grasp"
    bad = _top_down(0.45, 0.0, -0.2)
    bad[1, 3] = np.nan
    with pytest.raises(InvalidPose, match="NaN") as e:
        plan_grasp_motion(bad, np.array(cfg.home_joints), tool, kin=kin, config=cfg)
    assert e.value.code == "invalid_pose"
    with pytest.raises(InvalidJoints, match="NaN"):
        plan_grasp_motion(_top_down(0.45, 0.0, -0.2), [0, 0, np.nan, 0, -1, 0], tool, kin=kin, config=cfg)


def test_joint_move_rest_to_rest_and_override(limits):
    """plan_joint_move hits the goal exactly, passes the checker, and override 0.5 doubles the time."""
    q0 = np.array([0.0, 0.0, 0.0, 0.0, -1.5, 0.0])
    q1 = np.array([1.2, 0.4, -0.3, 2.0, -0.5, -3.0])
    fast = plan_joint_move(q0, q1, limits, 0.008, 1.0)
    slow = plan_joint_move(q0, q1, limits, 0.008, 0.5)
    for t in (fast, slow):
        check_trajectory(t, limits)
        np.testing.assert_array_equal(t.positions[-1], q1)
        np.testing.assert_array_equal(t.positions[0], q0)
        assert t.segments == [("move", 0, len(t.positions))]
    assert slow.duration == pytest.approx(2 * fast.duration, abs=2 * 0.008)
    r = limit_ratios(fast.positions, fast.dt, limits)
    assert max(r.values()) > 0.9  # time-optimal: some limit is (nearly) reached
    with pytest.raises(TrajectoryLimitViolation, match="joint_5 = .* outside"):
        plan_joint_move(q0, [0, 0, 0, 0, 3.0, 0], limits, 0.008)
    assert len(plan_joint_move(q0, q0, limits, 0.008).positions) == 1


def test_cartesian_segment_slows_down_near_singularity(kin, limits, cfg, tool):
    """A 0.35 m line with fixed orientation passing the wrist singularity (q5 = -0.01) needs fast
    J4/J6 motion: the segment is time-scaled until the joints fit and still passes the checker."""
    def line(q5, cart=cfg.cartesian):
        q0 = np.array([-0.25, 0.3, 0.2, 0.0, q5, 0.0])
        goal = kin.tcp2base(q0, tool)
        goal[1, 3] = -goal[1, 3]
        return plan_cartesian_segment(kin, q0, goal, tool, limits, cart, 0.008, 1.0, "line")

    # slowed as a whole (no split) and split around the crossing (cartesian.split_*)
    easy, whole, hard = line(-0.3), line(-0.01, dataclasses.replace(cfg.cartesian, split_depth=0)), line(-0.01)
    for t in (easy, whole, hard):
        check_trajectory(t, limits)
        tcp = kin.tcp2base_batch(t.positions, tool)
        assert _line_deviation(tcp[:, :3, 3]) < 1e-4
        assert max(limit_ratios(t.positions, t.dt, limits).values()) <= 1.0
    assert whole.duration > 2.5 * easy.duration  # slowed down, not clipped
    assert easy.duration < hard.duration <= whole.duration  # the split slows only the crossing


def test_cartesian_segment_off_branch_is_named_error(kin, limits, cfg, tool):
    """A line leaving the reachable workspace is cartesian_path_infeasible, not a partial path."""
    q0 = np.array([0.0, 0.3, 0.0, 0.0, -1.2, 0.0])
    goal = kin.tcp2base(q0, tool)
    goal[0, 3] += 0.6
    with pytest.raises(CartesianPathInfeasible, match="no IK solution") as e:
        plan_cartesian_segment(kin, q0, goal, tool, limits, cfg.cartesian, 0.008, 1.0, "reach")
    assert e.value.code == "cartesian_path_infeasible" and e.value.detail["segment"] == "reach"


def test_joint_limits_match_config(kin, cfg):
    """Configs.joint_limits combines robot.yaml positions/velocities with motion.yaml acc/jerk."""
    lim = load_all(CELL_YAML).joint_limits
    np.testing.assert_array_equal(lim.lower, kin.lower)
    np.testing.assert_array_equal(lim.velocity, kin.max_velocity)
    assert lim.acceleration == cfg.max_acceleration and lim.jerk == cfg.max_jerk
    half = lim.scaled(0.5)
    assert half.velocity[0] == lim.velocity[0] / 2 and half.jerk[0] == lim.jerk[0] / 8


def test_vectorised_ruckig_sampling_is_ruckigs_own_at_time():
    """``_sample_trajectory`` (one vectorised pass over Ruckig's phase profiles) gives the very
    values of Ruckig's ``at_time`` per sample, to the bit, on random rest-to-rest moves (long
    ones, tiny ones where some phases vanish, and one DOF at rest; six DOF and one), including
    times past the duration (left to ``at_time``)."""
    from ruckig import DurationDiscretization, InputParameter, Ruckig, Trajectory

    from cell.motion.trajectory import _sample_trajectory

    rng = np.random.default_rng(3)
    for trial in range(90):
        n = 1 if trial >= 60 else 6  # the Cartesian segments' path parameter is one DOF
        otg, inp = Ruckig(n, 0.008), InputParameter(n)
        p0 = rng.uniform(-2, 2, n)
        p1 = p0 + (rng.uniform(-1e-3, 1e-3, n) if trial % 3 == 0 else rng.uniform(-2, 2, n))
        if n == 6:
            p1[trial % 6] = p0[trial % 6]
        inp.current_position, inp.target_position = list(p0), list(p1)
        inp.current_velocity = inp.current_acceleration = inp.target_velocity = inp.target_acceleration = [0.0] * n
        inp.max_velocity, inp.max_acceleration = list(rng.uniform(0.5, 3, n)), list(rng.uniform(1, 10, n))
        inp.max_jerk = list(rng.uniform(5, 100, n))
        inp.duration_discretization = DurationDiscretization.Discrete
        tr = Trajectory(n)
        otg.calculate(inp, tr)
        times = np.arange(int(round(tr.duration / 0.008)) + 3) * 0.008
        pos, vel, acc = _sample_trajectory(tr, times, n)
        want = np.array([np.concatenate(tr.at_time(float(t))) for t in times])
        assert np.array_equal(np.hstack([pos, vel, acc]), want), trial


def test_a_slowed_candidate_loses_to_a_faster_one(kin, cfg, tool):
    """A grasp whose first-ranked arm branch x rotation sense is slowed near the wrist
    singularity (its whole trajectory 122.5 s under the old first-plannable rule) gets the
    shortest plannable candidate instead: no single-sense plan is shorter, and one of them is
    over 50 s (found by a random search over 600 poses, ``out/s10/rotab.py``; 7 of 522 changed,
    all shorter). An ``accept`` that rejects the fastest gets the next fastest, never the slow one."""
    from cell.transforms import rotation_from_rotvec

    t = np.eye(4)
    t[:3, :3] = rotation_from_rotvec([1.80164, 0.823313, 2.099856])
    t[:3, 3] = [0.544501, 0.159843, -0.268839]
    q0 = np.array(cfg.home_joints)
    split = plan_grasp_motion(t, q0, tool, kin=kin, config=cfg)
    # the ranking rule as measured then: segments slowed as a whole (no split, session 15)
    cfg = dataclasses.replace(cfg, cartesian=dataclasses.replace(cfg.cartesian, split_depth=0))
    chosen = plan_grasp_motion(t, q0, tool, kin=kin, config=cfg)
    assert split.duration <= chosen.duration + 1e-9
    single = []
    for cand in cfg.grasp.post_rotation_candidates:
        one = dataclasses.replace(cfg, grasp=dataclasses.replace(cfg.grasp, post_rotation_candidates=(cand,)))
        try:
            single.append(plan_grasp_motion(t, q0, tool, kin=kin, config=one).duration)
        except CartesianPathInfeasible:
            continue
    assert len(single) >= 2 and max(single) > 50.0
    assert chosen.duration <= min(single) + 1e-9 and chosen.duration < 20.0
    seen = []

    def reject_first(traj):
        seen.append(traj.duration)
        return {"pair": "test"} if len(seen) == 1 else None

    second = plan_grasp_motion(t, q0, tool, kin=kin, config=cfg, accept=reject_first)
    assert seen[0] == pytest.approx(chosen.duration)
    assert chosen.duration <= second.duration < 100.0


def _numpy_scan(p, dt, limits, tol):
    """The checker's finite-difference test as numpy computed it before the compiled pass:
    (ratios per kind, first violation (kind, row, joint, value) of the lowest failing kind)."""
    pad = np.concatenate([np.repeat(p[:1], 3, 0), p, np.repeat(p[-1:], 3, 0)])
    v = np.diff(pad, axis=0) / dt
    a = np.diff(v, axis=0) / dt
    j = np.diff(a, axis=0) / dt
    ratios, first = [], None
    for k, (kind, d) in enumerate(zip(("velocity", "acceleration", "jerk"), (v, a, j))):
        lim = np.asarray(getattr(limits, kind))
        ratios.append(float((np.abs(d) / lim).max(initial=0.0)))
        over = np.abs(d) > lim * (1.0 + tol)
        if first is None and over.any():
            r, c = np.argwhere(over)[0]
            first = (k, int(r), int(c), float(d[r, c]))
    return ratios, first


def test_compiled_difference_scan_is_numpys(grasp_traj, limits):
    """The checker's compiled pass (``_scan_differences``) gives numpy's ratios and numpy's first
    violation, value for value, on a planned trajectory, on copies with spikes, steps and slow
    ramps pushed into random joints, and on a read-only array."""
    from cell.motion.trajectory import _limit_table, _scan_differences

    rng = np.random.default_rng(5)
    cases = [grasp_traj.positions, grasp_traj.positions[:1], grasp_traj.positions[:4]]
    for _ in range(40):
        p = grasp_traj.positions.copy()
        k, jnt = rng.integers(0, len(p)), rng.integers(0, 6)
        kind = rng.integers(0, 3)
        if kind == 0:
            p[k, jnt] += rng.normal(0, 1e-3)  # spike
        elif kind == 1:
            p[k:, jnt] += rng.normal(0, 0.1)  # step (a velocity violation when > ~0.06 rad)
        else:
            p[k:, jnt] += np.arange(len(p) - k) * rng.normal(0, 5e-4)  # ramp
        cases.append(p)
    ro = grasp_traj.positions.copy()
    ro.flags.writeable = False
    cases.append(ro)
    seen = set()
    for p in cases:
        for tol in (0.0, 1e-6, 0.5):
            want_r, want_first = _numpy_scan(np.asarray(p), grasp_traj.dt, limits, tol)
            got_r = limit_ratios(p, grasp_traj.dt, limits)
            assert list(got_r.values()) == want_r
            ratios = np.zeros(3)
            pc = np.ascontiguousarray(p) if np.asarray(p).flags.writeable else np.array(p)
            got = _scan_differences(pc, grasp_traj.dt, _limit_table(limits), tol, ratios)
            assert list(ratios) == want_r
            if want_first is None:
                assert got[0] == -1
            else:
                assert tuple(got) == want_first
                seen.add(want_first[0])
    assert seen == {0, 1, 2}  # every kind was the first violation somewhere


def test_compiled_segment_poses_are_numpys(kin, tool):
    """The Cartesian segments' flange poses in one compiled pass (``_segment_flange_poses``) are
    ``_segment_poses(geom, u) @ flange2tcp`` (numpy's Rodrigues, ``r0 @ R`` and ``p0 + u dp``),
    pose for pose, on 600 random segments (turning and not) and path parameters; and the
    single-row FK (``Kinematics.flange2base``, compiled) is the batch FK's row."""
    from cell.motion.trajectory import _segment_flange_poses, _segment_geometry, _segment_poses

    rng = np.random.default_rng(11)
    f2t = np.linalg.inv(tool)
    turned = 0
    for n in range(600):
        q0, q1 = (rng.uniform(kin.lower, kin.upper) for _ in range(2))
        start, goal = kin.tcp2base(q0, tool), kin.tcp2base(q1, tool)
        if n % 4 == 0:
            goal[:3, :3] = start[:3, :3]  # a straight line, no turn
        geom = _segment_geometry(start, goal)
        turned += geom[5] > 1e-9
        u = np.sort(rng.uniform(size=int(rng.integers(1, 30))))
        want = _segment_poses(geom, u) @ f2t
        # the same BLAS products on this machine give the same bits; another BLAS build may
        # round a last digit differently
        np.testing.assert_allclose(_segment_flange_poses(geom, u, f2t), want, rtol=0, atol=1e-14)
    assert 300 < turned < 600
    q = rng.uniform(kin.lower, kin.upper, size=(500, 6))
    batch = kin.flange2base_batch(q)
    for i in range(len(q)):
        np.testing.assert_allclose(kin.flange2base(q[i]), batch[i], rtol=0, atol=1e-14)


def test_compiled_segment_geometry_is_numpys():
    """``_segment_geometry`` (compiled) gives its numpy definition's start, offset, length, start
    rotation, axis and angle on 2 000 random segments: no turn, a turn of almost pi (the rotation
    log's axis-from-(R + I) case), a turn below its 1e-12 rad cut-off, and random turns."""
    from scipy.spatial.transform import Rotation

    from cell.motion.trajectory import _segment_geometry, _segment_geometry_py

    rng = np.random.default_rng(4)
    near_pi = 0
    for n in range(2000):
        s = np.eye(4)
        s[:3, :3], s[:3, 3] = Rotation.random(random_state=n).as_matrix(), rng.normal(size=3)
        g = np.eye(4)
        g[:3, 3] = rng.normal(size=3)
        kind = n % 4
        if kind == 0:
            g[:3, :3] = s[:3, :3]
        elif kind == 1:
            ax = rng.normal(size=3)
            g[:3, :3] = s[:3, :3] @ Rotation.from_rotvec(ax / np.linalg.norm(ax) * (np.pi - rng.uniform(0, 2e-6))).as_matrix()
        elif kind == 2:
            g[:3, :3] = s[:3, :3] @ Rotation.from_rotvec(rng.normal(size=3) * 1e-13).as_matrix()
        else:
            g[:3, :3] = Rotation.random(random_state=10**6 + n).as_matrix()
        got, want = _segment_geometry(s, g), _segment_geometry_py(s, g)
        near_pi += want[5] > np.pi - 1e-6
        for x, y in zip(got, want):
            np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=0, atol=1e-14)
    assert near_pi > 100


def test_a_wrist_crossing_is_slowed_only_where_the_wrist_turns(kin, limits, cfg):
    """Session 15's slowest pick: a 10 cm lift from a grasp at q5 = -0.16 whose straight line
    crosses the wrist singularity (J4 and J6 turn by ~3 rad within millimetres). Slowed as a whole
    it took 23.9 s; split into pieces with only the crossing slowed it is much shorter, the same
    straight line within the limits, and at rest at every cut."""
    tool = load_all(CELL_YAML).gripper.gripper2flange  # the project's gripper (the pick's tool)
    q0 = np.array([0.113066, 0.700038, -0.686357, 3.108364, -0.155803, -0.783637])
    goal = kin.tcp2base(q0, tool)
    goal[2, 3] += 0.10
    whole = dataclasses.replace(cfg.cartesian, split_depth=0)
    info_u, info_s = {}, {}
    uniform = plan_cartesian_segment(kin, q0, goal, tool, limits, whole, 0.008, cfg.speed_override, "lift", info_u)
    split = plan_cartesian_segment(kin, q0, goal, tool, limits, cfg.cartesian, 0.008, cfg.speed_override, "lift", info_s)
    assert info_u["scale"] < cfg.cartesian.split_below and uniform.duration > 20.0
    assert split.duration < 0.35 * uniform.duration, (split.duration, uniform.duration)
    assert info_s["scale"] < 1.0  # still a slowed candidate for plan_grasp_motion's ranking
    check_trajectory(split, limits)
    assert max(limit_ratios(split.positions, split.dt, limits).values()) <= 1.0
    tcp = kin.tcp2base_batch(split.positions, tool)
    assert _line_deviation(tcp[:, :3, 3]) < 1e-4
    assert np.allclose(tcp[-1], goal, atol=1e-6)
    assert np.abs(split.positions[-1, 3] - q0[3]) > 2.5  # the wrist does turn across
    # the cuts: interior samples at rest (rest-to-rest pieces)
    rest = np.flatnonzero(np.abs(split.velocities[1:-1]).max(axis=1) < 1e-9)
    assert len(rest) >= 2
    assert split.segments == [("lift", 0, len(split.positions))]
