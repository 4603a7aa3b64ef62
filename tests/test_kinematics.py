"""LR Mate 200iD kinematics: FK against an independent URDF parser, IK round trips, named errors,
OPW parameters, and the URDF <-> FANUC J2/J3 convention."""

from __future__ import annotations

import dataclasses
import math
import xml.etree.ElementTree as ET

import numpy as np
import pytest

from cell.errors import ConfigError
from cell.motion.errors import InvalidJoints, InvalidPose, UnreachablePose
from drivers.robot.fanuc_convention import fanuc_deg_to_urdf_rad, fanuc_to_urdf, urdf_rad_to_fanuc_deg, urdf_to_fanuc
from cell.motion.kinematics import Kinematics
from cell.motion.kinematics import Kinematics
from cell.config import CELL_YAML
from cell.configs import load_all

N = 10_000


# ---------------------------------------------------------------- independent URDF parser
def _rpy(rpy):
    r, p, y = rpy
    rx = np.array([[1, 0, 0], [0, math.cos(r), -math.sin(r)], [0, math.sin(r), math.cos(r)]])
    ry = np.array([[math.cos(p), 0, math.sin(p)], [0, 1, 0], [-math.sin(p), 0, math.cos(p)]])
    rz = np.array([[math.cos(y), -math.sin(y), 0], [math.sin(y), math.cos(y), 0], [0, 0, 1]])
    return rz @ ry @ rx


def _origin(el):
    o = el.find("origin")
    xyz = [float(v) for v in (o.get("xyz", "0 0 0") if o is not None else "0 0 0").split()]
    rpy = [float(v) for v in (o.get("rpy", "0 0 0") if o is not None else "0 0 0").split()]
    t = np.eye(4)
    t[:3, :3] = _rpy(rpy)
    t[:3, 3] = xyz
    return t


def _axis_rotations(axis, angles):
    """Rodrigues for one axis and many angles: (N,) -> (N, 4, 4)."""
    k = np.asarray(axis, float) / np.linalg.norm(axis)
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    s, c = np.sin(angles)[:, None, None], np.cos(angles)[:, None, None]
    out = np.tile(np.eye(4), (len(angles), 1, 1))
    out[:, :3, :3] = np.eye(3) + s * kx + (1 - c) * (kx @ kx)
    return out


class UrdfChain:
    """Chains URDF joint origins (xyz, rpy) and axis rotations from the root to a link."""

    def __init__(self, path):
        root = ET.parse(path).getroot()
        self.joints = {j.find("child").get("link"): j for j in root.findall("joint")}

    def path(self, link):
        chain = []
        while link in self.joints:
            j = self.joints[link]
            chain.append(j)
            link = j.find("parent").get("link")
        return link, chain[::-1]

    def pose(self, link, q):
        """link2root for joint values q (N, n_actuated) in chain order."""
        _, chain = self.path(link)
        t = np.tile(np.eye(4), (len(q), 1, 1))
        i = 0
        for j in chain:
            t = t @ _origin(j)
            if j.get("type") in ("revolute", "continuous"):
                axis = [float(v) for v in j.find("axis").get("xyz").split()]
                t = t @ _axis_rotations(axis, q[:, i])
                i += 1
        return t

    def limits(self):
        _, chain = self.path("flange")
        rows = [j.find("limit") for j in chain if j.get("type") == "revolute"]
        return np.array([[float(r.get("lower")), float(r.get("upper")), float(r.get("velocity"))] for r in rows])


@pytest.fixture(scope="module")
def urdf(shared_data):
    return UrdfChain(shared_data / "robots" / "lrmate200id" / "lrmate200id.urdf")


@pytest.fixture(scope="module")
def kin():
    return Kinematics(load_all(CELL_YAML).robot)


def _random_q(kin, n, seed):
    return np.random.default_rng(seed).uniform(kin.lower, kin.upper, size=(n, 6))


def _rot_err(r1, r2):
    """Rotation angle [rad] between stacks of rotations (N, 3, 3)."""
    c = (np.einsum("nij,nij->n", r1, r2) - 1.0) / 2.0
    # arccos loses precision near 0; use the skew part too
    d = r1.transpose(0, 2, 1) @ r2
    s = 0.5 * np.linalg.norm(np.stack([d[:, 2, 1] - d[:, 1, 2], d[:, 0, 2] - d[:, 2, 0], d[:, 1, 0] - d[:, 0, 1]], 1), axis=1)
    return np.arctan2(s, c)


# ---------------------------------------------------------------- FK
def test_config_matches_urdf(urdf, kin):
    """robot.yaml carries the URDF's joint origins, axes and limits."""
    _, chain = urdf.path("flange")
    revolute = [j for j in chain if j.get("type") == "revolute"]
    for j, spec in zip(revolute, kin.robot.joints):
        assert j.get("name") == spec.name
        np.testing.assert_allclose(_origin(j)[:3, 3], spec.origin_xyz, atol=1e-12)
        np.testing.assert_allclose([float(v) for v in j.find("axis").get("xyz").split()], spec.axis)
    lim = urdf.limits()
    np.testing.assert_allclose(lim[:, 0], kin.lower, rtol=0, atol=1e-15)
    np.testing.assert_allclose(lim[:, 1], kin.upper, rtol=0, atol=1e-15)
    np.testing.assert_allclose(lim[:, 2], kin.max_velocity, rtol=0, atol=1e-15)


def test_fk_matches_independent_urdf_chain(urdf, kin):
    """Flange (= URDF tool0), URDF flange link and base_link FK agree with the URDF chain to
    1e-6 m / 1e-6 rad on 10 000 random configs."""
    q = _random_q(kin, N, seed=0)
    base2base_link = urdf.pose("base", q[:, :0])
    base_link2base = np.linalg.inv(base2base_link)
    for link, got in (("tool0", kin.flange2base_batch(q)), ("flange", kin.urdf_flange2base_batch(q))):
        ref = base_link2base @ urdf.pose(link, q)
        assert np.abs(got[:, :3, 3] - ref[:, :3, 3]).max() < 1e-6, link
        assert _rot_err(got[:, :3, :3], ref[:, :3, :3]).max() < 1e-6, link
    np.testing.assert_allclose(kin.base2base_link(), base2base_link[0], atol=1e-12)
    np.testing.assert_allclose(kin.flange2base_link(q[7]), urdf.pose("tool0", q[7:8])[0], atol=1e-9)
    np.testing.assert_allclose(kin.flange2base(q[3]), kin.flange2base_batch(q[3:4])[0], atol=1e-12)
    np.testing.assert_allclose(kin.urdf_flange2base_batch(q[:5]) @ kin.flange2urdf_flange(), kin.flange2base_batch(q[:5]), atol=1e-12)


def test_fk_zero_pose(kin):
    """At q = 0 the flange is at (0.465, 0, 0.365) in base (0.695 in base_link), z along base +x."""
    np.testing.assert_allclose(
        kin.flange2base(np.zeros(6)), [[0, 0, 1, 0.465], [0, -1, 0, 0], [1, 0, 0, 0.365], [0, 0, 0, 1]], atol=1e-12
    )
    np.testing.assert_allclose(kin.flange2base_link(np.zeros(6))[:3, 3], [0.465, 0, 0.695], atol=1e-12)
    urdf_flange_at_zero = np.eye(4)
    urdf_flange_at_zero[:3, 3] = [0.465, 0, 0.365]  # URDF flange link: aligned with base at q = 0
    np.testing.assert_allclose(kin.urdf_flange2base_batch(np.zeros((1, 6)))[0], urdf_flange_at_zero, atol=1e-12)


def test_opw_parameters_verified_by_fk(kin):
    """The candidate OPW parameters (fanuc.md section 5) are what the URDF implies, and the OPW
    forward formulas with those offsets/signs reproduce the flange pose."""
    p = kin.opw
    assert (p.a1, p.a2, p.b, p.c1, p.c2, p.c3, p.c4) == pytest.approx((0.050, -0.035, 0.0, 0.330, 0.330, 0.335, 0.080), abs=1e-12)
    q = _random_q(kin, N, seed=1)
    th = q * np.array(p.signs) - np.array(p.offsets)  # opw_kinematics: theta = q * sign - offset
    psi3, k = math.atan2(p.a2, p.c3), math.hypot(p.a2, p.c3)
    t1, t2, t3, t4, t5, t6 = th.T
    cx1 = p.c2 * np.sin(t2) + k * np.sin(t2 + t3 + psi3) + p.a1
    cz1 = p.c2 * np.cos(t2) + k * np.cos(t2 + t3 + psi3)
    wc = np.stack([cx1 * np.cos(t1) - p.b * np.sin(t1), cx1 * np.sin(t1) + p.b * np.cos(t1), cz1 + p.c1], 1)

    def rz(a):
        r = np.zeros((len(a), 3, 3))
        r[:, 0, 0], r[:, 0, 1], r[:, 1, 0], r[:, 1, 1], r[:, 2, 2] = np.cos(a), -np.sin(a), np.sin(a), np.cos(a), 1
        return r

    def ry(a):
        r = np.zeros((len(a), 3, 3))
        r[:, 0, 0], r[:, 0, 2], r[:, 2, 0], r[:, 2, 2], r[:, 1, 1] = np.cos(a), np.sin(a), -np.sin(a), np.cos(a), 1
        return r

    r0e = rz(t1) @ ry(t2 + t3) @ rz(t4) @ ry(t5) @ rz(t6)
    pos = wc + p.c4 * r0e[:, :, 2]
    f2b = kin.flange2base_batch(q)
    assert np.abs(pos - (f2b[:, :3, 3] + [0, 0, kin.base2base_link()[2, 3]])).max() < 1e-9
    # OPW end frame = flange rotated by one constant rotation about their common z (the J6 axis)
    x = f2b[0, :3, :3].T @ r0e[0]
    assert np.abs(f2b[:, :3, :3] @ x - r0e).max() < 1e-9
    np.testing.assert_allclose(x[:, 2], [0, 0, 1], atol=1e-12)


def test_tcp_fk_applies_tool_offset(kin):
    """tcp2base = flange2base @ tcp2flange; a 0.15 m TCP along flange z lies on the J6 axis."""
    tcp2flange = np.eye(4)
    tcp2flange[2, 3] = 0.15
    q = np.array([0.2, 0.3, -0.1, 0.4, -0.9, 1.2])
    f = kin.flange2base(q)
    uf = kin.urdf_flange2base_batch(q[None])[0]
    t = kin.tcp2base(q, tcp2flange)
    np.testing.assert_allclose(t[:3, 3], f[:3, 3] + 0.15 * uf[:3, 0], atol=1e-12)
    np.testing.assert_allclose(t[:3, 2], uf[:3, 0], atol=1e-12)
    np.testing.assert_allclose(kin.tcp2base_batch(q[None], tcp2flange)[0], t, atol=1e-12)


# ---------------------------------------------------------------- IK
def test_ik_round_trip_10000(kin):
    """For 10 000 random in-limit configs, every IK solution reproduces the pose to 1e-6 m /
    1e-6 rad, the original q is among the solutions, and the default (nearest-turn) mode puts it first."""
    q = _random_q(kin, N, seed=2)
    poses = kin.flange2base_batch(q)
    sols, owner, first_err, missing = [], [], [], []
    for i in range(N):
        s_all = kin.ik(poses[i], q[i], all_turns=True)
        s = kin.ik(poses[i], q[i])
        sols.append(s_all)
        owner.append(np.full(len(s_all), i))
        first_err.append(np.abs(s[0] - q[i]).max())
        if np.abs(s_all - q[i]).max(axis=1).min() > 1e-6:
            missing.append(i)
    sols, owner = np.concatenate(sols), np.concatenate(owner)
    assert np.all(sols >= kin.lower - 1e-9) and np.all(sols <= kin.upper + 1e-9)
    back = kin.flange2base_batch(sols)
    assert np.abs(back[:, :3, 3] - poses[owner, :3, 3]).max() < 1e-6
    assert _rot_err(back[:, :3, :3], poses[owner, :3, :3]).max() < 1e-6
    # a random config is (almost surely) far from the singular sets, where q is recoverable
    assert missing == [], f"original q not recovered for {len(missing)} configs, e.g. {q[missing[:3]]}"
    assert max(first_err) < 1e-6
    assert len(sols) / N > 4  # on average several configurations per pose


def test_ik_solutions_are_distinct_and_sorted(kin):
    """ik returns up to 8 distinct roots, ordered by joint distance from q_ref."""
    q = np.array([0.3, 0.4, 0.2, 0.5, -0.7, 1.0])
    ref = np.array([0.0, 0.0, 0.0, 0.0, -math.pi / 2, 0.0])
    s = kin.ik(kin.flange2base(q), ref)
    assert 1 <= len(s) <= 8
    d = np.linalg.norm(s - ref, axis=1)
    assert np.all(np.diff(d) >= 0)
    assert len({tuple(np.round(r, 9)) for r in s}) == len(s)
    assert len({kin.branch(r) for r in s}) == len(s)


def test_ik_wrist_singularity_keeps_q4(kin):
    """At q5 = 0 only q4 + q6 is defined: IK keeps q4 from q_ref and still reproduces the pose."""
    q = np.array([0.1, 0.2, 0.3, 0.7, 0.0, -0.4])
    ref = q + [0.01, 0.01, 0.01, -0.2, 0.0, 0.01]
    t = kin.flange2base(q)
    s = kin.ik(t, ref)
    assert s[0][3] == pytest.approx(ref[3], abs=1e-9)
    np.testing.assert_allclose(kin.flange2base(s[0]), t, atol=1e-9)


def test_ik_tcp_and_nearest(kin):
    """ik_tcp inverts tcp2base with the tool; ik_nearest picks q on the requested branch."""
    tcp2flange = np.eye(4)
    tcp2flange[:3, :3] = _rpy((0.1, -0.2, 0.3))
    tcp2flange[:3, 3] = [0.01, 0.02, 0.12]
    q = np.array([-0.5, 0.6, 0.4, -1.0, 0.8, 2.5])
    t = kin.tcp2base(q, tcp2flange)
    s = kin.ik_tcp(t, tcp2flange, q)
    np.testing.assert_allclose(s[0], q, atol=1e-9)
    near = kin.ik_nearest(kin.flange2base(q), q + 0.01, kin.branch(q)[:2])
    np.testing.assert_allclose(near, q, atol=1e-9)
    other = kin.ik_nearest(kin.flange2base(q), q, (1 - kin.branch(q)[0], kin.branch(q)[1])) if len(s) > 1 else None
    if other is not None:
        assert kin.branch(other)[0] != kin.branch(q)[0]


def test_unreachable_pose_raises_named_error(kin):
    """A pose beyond the 0.717 m reach, or reachable only outside the joint limits, is UnreachablePose."""
    t = np.eye(4)
    t[:3, 3] = [1.5, 0.0, 0.2]
    with pytest.raises(UnreachablePose, match="no IK solution") as e:
        kin.ik(t)
    assert e.value.code == "unreachable_pose"
    with pytest.raises(UnreachablePose, match="no IK solution"):
        kin.ik_nearest(t, np.zeros(6))
    # Wrist centre inside the workspace (reachable pointing down) but the flange pointing up
    # into the arm needs joints outside the limits.
    def pose(z_up):
        r = np.eye(3) if z_up > 0 else np.diag([1.0, -1.0, -1.0])  # flange z = J6 axis
        t = np.eye(4)
        t[:3, :3] = r
        t[:3, 3] = np.array([-0.1, 0.0, -0.3]) + 0.08 * r[:, 2]
        return t

    assert len(kin.ik(pose(-1))) >= 1
    with pytest.raises(UnreachablePose, match="within the joint limits"):
        kin.ik(pose(1))


def test_nan_and_malformed_inputs_raise_named_errors(kin):
    """NaN poses/joints and non-rigid matrices are named errors, not garbage solutions."""
    t = kin.flange2base(np.zeros(6))
    bad = t.copy()
    bad[0, 3] = np.nan
    with pytest.raises(InvalidPose, match="NaN") as e:
        kin.ik(bad)
    assert e.value.code == "invalid_pose"
    with pytest.raises(InvalidPose, match="NaN"):
        kin.ik_nearest(bad, np.zeros(6))
    skewed = t.copy()
    skewed[0, 0] = 1.1
    with pytest.raises(InvalidPose, match="rigid"):
        kin.ik(skewed)
    with pytest.raises(InvalidJoints, match="NaN") as e:
        kin.ik(t, [0, np.nan, 0, 0, 0, 0])
    assert e.value.code == "invalid_joints"
    with pytest.raises(InvalidJoints, match="NaN"):
        kin.flange2base([0, 0, np.inf, 0, 0, 0])
    with pytest.raises(InvalidJoints, match="shape"):
        kin.flange2base([0, 0, 0])


def test_structure_mismatch_is_config_error():
    """The analytic IK refuses a model whose joint axes differ from the LR Mate layout."""
    robot = load_all(CELL_YAML).robot
    joints = list(robot.joints)
    joints[3] = dataclasses.replace(joints[3], axis=(1.0, 0.0, 0.0))
    with pytest.raises(ConfigError, match="axis"):
        Kinematics(dataclasses.replace(robot, joints=tuple(joints)))


# ---------------------------------------------------------------- FANUC convention
def test_fanuc_j2_j3_coupling_round_trip():
    """FANUC J3 = URDF J3 - factor * J2, inverse exact, deg helpers, other axes untouched."""
    rng = np.random.default_rng(3)
    q = rng.uniform(-2, 2, size=(100, 6))
    f = urdf_to_fanuc(q, 1.0)
    np.testing.assert_allclose(f[:, 2], q[:, 2] - q[:, 1])
    np.testing.assert_array_equal(np.delete(f, 2, axis=1), np.delete(q, 2, axis=1))
    np.testing.assert_allclose(fanuc_to_urdf(f, 1.0), q, atol=1e-15)
    np.testing.assert_array_equal(urdf_to_fanuc(q, 0.0), q)
    deg = urdf_rad_to_fanuc_deg(q[0], 1.0)
    np.testing.assert_allclose(deg, np.degrees(f[0]))
    np.testing.assert_allclose(fanuc_deg_to_urdf_rad(deg, 1.0), q[0], atol=1e-12)
    nine = np.arange(9.0)
    np.testing.assert_allclose(urdf_to_fanuc(nine, 1.0), [0, 1, 1, 3, 4, 5, 6, 7, 8])
    assert urdf_to_fanuc(q, 1.0) is not q and q[0, 2] != f[0, 2]  # input not modified in place


def test_ik_path_kernel_follows_chained_ik_nearest(kin):
    """The compiled ``ik_path`` is the closed form of ``ik_nearest`` chained sample by sample:
    the same joints (to 1e-12 rad: numba's hypot rounds differently from CPython's) and the same
    first failing sample, on random straight-line paths, some starting at the wrist singularity."""
    rng = np.random.default_rng(1)
    solved = failed = 0
    for trial in range(200):
        q0 = rng.uniform(kin.lower * 0.8, kin.upper * 0.8)
        if trial % 10 == 0:
            q0[4] = 0.0  # q5 = 0: the singular case keeps q4 from the reference
        seq = np.repeat(kin.flange2base(q0)[None], 40, axis=0)
        seq[:, :3, 3] += np.outer(np.linspace(0.0, 1.0, 40), rng.normal(0.0, 0.1, 3))
        br = kin.branch(q0)[:2]
        want, ref, stop = [], tuple(q0), None
        for i, m in enumerate(seq):
            try:
                ref = kin.ik_nearest(m, ref, br)
            except UnreachablePose:
                stop = i
                break
            want.append(ref)
        if stop is None:
            got = kin.ik_path(seq, q0, br)
            assert got.shape == (40, 6) and np.abs(got - np.array(want)).max() < 1e-12
            solved += 1
        else:
            with pytest.raises(UnreachablePose) as e:
                kin.ik_path(seq, q0, br)
            assert e.value.detail["index"] == stop
            failed += 1
    assert solved > 50 and failed > 20  # both outcomes were exercised
