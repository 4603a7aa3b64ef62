"""LR Mate 200iD forward and analytic inverse kinematics, URDF joint convention.

Frames (all 4x4 transforms named ``a2b``, SI units):

- ``base``: the URDF ``base`` frame = FANUC World, 0.330 m above ``base_link``, at J2 height.
  All poses of this module are in ``base`` unless a name says ``base_link``.
- ``flange``: the FANUC faceplate frame = the URDF ``tool0`` frame. Its **z** axis is the J6 axis,
  pointing out of the faceplate (a gripper mounted straight on the faceplate has
  ``tcp2flange`` = a translation along z). At q = 0 it is rotated [[0,0,1],[0,-1,0],[1,0,0]]
  from ``base``.
- ``urdf_flange``: the URDF ``flange`` link (= ``link_6``), x out of the faceplate;
  ``flange = urdf_flange`` rotated by rpy (pi, -pi/2, 0) (:meth:`Kinematics.flange2urdf_flange`).
  The closed-form IK works on it internally.
- TCP: ``tcp2flange`` is passed in (the gripper configuration supplies it).

Joints are the URDF ``joint_1..joint_6`` angles [rad]. The FANUC pendant's J3 differs (FANUC
J3 = URDF J3 - J2); that conversion lives in :mod:`drivers.robot.fanuc_convention` and is applied
only at the driver boundary.

The inverse kinematics is the closed-form solution of an ortho-parallel arm with a spherical
wrist (OPW, Brandstoetter et al. 2014), derived here directly in URDF joint convention: J1 from
the wrist centre, J2/J3 from the planar two-link triangle, J4/J5/J6 as X-Y-X Euler angles of the
wrist rotation. It is written in plain ``math`` floats because numpy on 3x3 arrays costs more
than the arithmetic. The equivalent OPW parameters are exposed as :attr:`Kinematics.opw` and are
checked against the URDF in ``tests/test_kinematics.py``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numba import njit

from cell.config import load_dataclass
from cell.errors import ConfigError

from .errors import InvalidJoints, InvalidPose, UnreachablePose

TWO_PI = 2.0 * math.pi
# Joint values this far outside a limit (rounding in atan2/acos) are clamped onto the limit.
LIMIT_EPS = 1e-9
# |sin(q5)| below this is the wrist singularity: only q4 + q6 is defined, q4 is kept from q_ref.
WRIST_SINGULAR_EPS = 1e-10
# Wrist centre closer than this [m] to the J1 axis is the shoulder singularity: q1 from q_ref.
SHOULDER_SINGULAR_EPS = 1e-9
# Rigid-transform check of IK inputs (orthonormality of the rotation).
POSE_TOL = 1e-6


@dataclass(frozen=True)
class JointSpec:
    """One revolute joint as in the URDF: origin in the parent link, axis in the joint frame.

    Attributes
    ----------
    origin_xyz, origin_rpy : tuple of 3 float
        Joint origin in the parent link [m], [rad] (URDF ``<origin>``).
    axis : tuple of 3 float
        Rotation axis in the joint frame (unit vector).
    lower, upper : float
        Position limits [rad].
    max_velocity : float
        Velocity limit [rad/s].
    """

    name: str
    origin_xyz: tuple[float, float, float]
    origin_rpy: tuple[float, float, float]
    axis: tuple[float, float, float]
    lower: float
    upper: float
    max_velocity: float


@dataclass(frozen=True)
class RobotConfig:
    """``config/robot.yaml``: the arm's kinematic model, copied from the URDF."""

    model: str
    base_in_base_link_xyz: tuple[float, float, float]
    flange_in_urdf_flange_rpy: tuple[float, float, float]
    joints: tuple[JointSpec, ...]


@dataclass(frozen=True)
class OPWParameters:
    """OPW parameters (Brandstoetter et al.) equivalent to the URDF chain [m].

    ``c1`` is the J2 height above ``base_link``. With ``offsets`` and ``signs`` the OPW angles
    map to URDF joints as ``q_urdf = (theta_opw + offset) * sign``.
    """

    a1: float
    a2: float
    b: float
    c1: float
    c2: float
    c3: float
    c4: float
    offsets: tuple[float, float, float, float, float, float]
    signs: tuple[int, int, int, int, int, int]


def load_robot_config(path: str | Path) -> RobotConfig:
    """Load :class:`RobotConfig` from a robot file (``config/robot.yaml``)."""
    return load_dataclass(RobotConfig, path)


def _rpy_matrix(rpy) -> np.ndarray:
    """URDF rpy [rad] -> rotation (3, 3) = Rz(yaw) @ Ry(pitch) @ Rx(roll)."""
    r, p, y = rpy
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


def _as_joints(q, name: str = "q") -> np.ndarray:
    a = np.asarray(q, dtype=float)
    if a.shape[-1:] != (6,):
        raise InvalidJoints(f"{name} must have shape (6,) or (N, 6), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise InvalidJoints(f"{name} contains NaN or inf: {a.tolist() if a.ndim == 1 else '...'}")
    return a


_EXPECTED_AXES = ((0, 0, 1), (0, 1, 0), (0, -1, 0), (-1, 0, 0), (0, -1, 0), (-1, 0, 0))


class Kinematics:
    """FK/IK of the LR Mate 200iD (any arm with the same URDF axis layout and an OPW geometry).

    Parameters
    ----------
    robot : RobotConfig
        Kinematic model; :meth:`from_config` loads ``config/robot.yaml``.

    Raises
    ------
    ConfigError
        If the joint layout is not the one the closed-form IK is derived for.
    """

    __slots__ = (
        "robot", "lower", "upper", "max_velocity", "opw",
        "_lo", "_hi", "_a1", "_zs", "_c2", "_lx", "_lz", "_k", "_gamma", "_d6", "_zb",
        "_flange2uf", "_uf_perm", "_fk_geo", "_flange2uf_rw",
    )  # fmt: skip

    def __init__(self, robot: RobotConfig):
        j = robot.joints
        if len(j) != 6:
            raise ConfigError(f"robot.yaml: expected 6 joints, got {len(j)}")
        for i, (spec, ax) in enumerate(zip(j, _EXPECTED_AXES)):
            if tuple(float(v) for v in spec.axis) != tuple(float(v) for v in ax):
                raise ConfigError(f"robot.yaml: joint {i + 1} axis {spec.axis} != {ax}; the analytic IK needs the LR Mate layout")
            if any(abs(v) > 0 for v in spec.origin_rpy):
                raise ConfigError(f"robot.yaml: joint {i + 1} origin_rpy must be zero for the analytic IK")
            if not spec.lower < spec.upper or spec.max_velocity <= 0:
                raise ConfigError(f"robot.yaml: joint {i + 1} has invalid limits")
        # Which origin components may be non-zero for the OPW structure (x, y, z per joint).
        allowed = ((0, 0, 1), (1, 0, 1), (0, 0, 1), (1, 0, 1), (1, 0, 0), (1, 0, 0))
        for i, (spec, ok) in enumerate(zip(j, allowed)):
            for v, allow in zip(spec.origin_xyz, ok):
                if v != 0 and not allow:
                    raise ConfigError(f"robot.yaml: joint {i + 1} origin {spec.origin_xyz} breaks the OPW structure")
        bx, by, bz = robot.base_in_base_link_xyz
        if bx != 0 or by != 0:
            raise ConfigError("robot.yaml: base must lie on the J1 axis")
        self.robot = robot
        self.lower = np.array([s.lower for s in j])
        self.upper = np.array([s.upper for s in j])
        self.max_velocity = np.array([s.max_velocity for s in j])
        for a in (self.lower, self.upper, self.max_velocity):
            a.flags.writeable = False
        self._lo = tuple(float(s.lower) for s in j)
        self._hi = tuple(float(s.upper) for s in j)
        self._zb = float(bz)
        self._a1 = float(j[1].origin_xyz[0])
        self._zs = float(j[0].origin_xyz[2] + j[1].origin_xyz[2] - bz)  # shoulder height in base
        self._c2 = float(j[2].origin_xyz[2])
        # Forearm J3 -> wrist centre, in link_3 at q4 = 0: (lx, 0, lz).
        self._lx = float(j[3].origin_xyz[0] + j[4].origin_xyz[0])
        self._lz = float(j[3].origin_xyz[2])
        self._k = math.hypot(self._lx, self._lz)
        self._gamma = math.atan2(self._lz, self._lx)
        self._d6 = float(j[5].origin_xyz[0])
        self._fk_geo = np.array([self._a1, self._c2, self._lx, self._lz, self._zs, self._d6])
        t = np.eye(4)
        t[:3, :3] = _rpy_matrix(robot.flange_in_urdf_flange_rpy)
        t[:3, :3] = np.round(t[:3, :3], 15)  # cos(pi/2) = 6e-17 noise would break the exact permutation
        t.flags.writeable = False
        self._flange2uf = t
        self._flange2uf_rw = t.copy()  # the compiled FK's argument (a read-only array is another numba type)
        # urdf_flange = flange @ inv(flange2urdf_flange): column j of R_uf is sign_j * column p_j
        # of R_flange. The IK uses that signed permutation (it is one for every 90-degree rpy).
        c = t[:3, :3].T
        perm = []
        for jcol in range(3):
            nz = np.flatnonzero(np.abs(c[:, jcol]) > 0.5)
            if len(nz) != 1 or abs(abs(c[nz[0], jcol]) - 1.0) > 1e-12:
                raise ConfigError("robot.yaml: flange_in_urdf_flange_rpy must be a multiple of 90 degrees per axis")
            perm.append((int(nz[0]), float(np.sign(c[nz[0], jcol]))))
        self._uf_perm = tuple(perm)
        self.opw = OPWParameters(
            a1=self._a1,
            a2=-self._lz,
            b=0.0,
            c1=float(j[0].origin_xyz[2] + j[1].origin_xyz[2]),
            c2=self._c2,
            c3=self._lx,
            c4=self._d6,
            offsets=(0.0, 0.0, -math.pi / 2, 0.0, 0.0, math.pi),
            signs=(1, 1, -1, -1, -1, -1),
        )

    @classmethod
    def from_config(cls, path: str | Path) -> "Kinematics":
        """Build from a robot file (``config/robot.yaml``)."""
        return cls(load_robot_config(path))

    # ------------------------------------------------------------------ frames
    def flange2urdf_flange(self) -> np.ndarray:
        """The project ``flange`` (= URDF ``tool0``) in the URDF ``flange`` link, shape (4, 4):
        the pure rotation rpy (pi, -pi/2, 0)."""
        return self._flange2uf.copy()

    def base2base_link(self) -> np.ndarray:
        """``base`` (FANUC World) in ``base_link``, shape (4, 4): +0.330 m along z."""
        t = np.eye(4)
        t[2, 3] = self._zb
        return t

    # ------------------------------------------------------------------ FK
    def urdf_flange2base_batch(self, q) -> np.ndarray:
        """URDF ``flange`` link (= link_6, x out of the faceplate) poses in ``base``.

        Parameters
        ----------
        q : array-like, shape (N, 6)
            URDF joint angles [rad].

        Returns
        -------
        ndarray, shape (N, 4, 4)
            ``urdf_flange2base`` for each row.
        """
        q = np.atleast_2d(_as_joints(q))
        c1, s1 = np.cos(q[:, 0]), np.sin(q[:, 0])
        phi = q[:, 1] - q[:, 2]
        cp, sp = np.cos(phi), np.sin(phi)
        # Wrist rotation Rx(a) Ry(b) Rx(c) with a, b, c = -q4, -q5, -q6 (axes -x, -y, -x).
        ca, sa = np.cos(-q[:, 3]), np.sin(-q[:, 3])
        cb, sb = np.cos(-q[:, 4]), np.sin(-q[:, 4])
        cc, sc = np.cos(-q[:, 5]), np.sin(-q[:, 5])
        w = np.empty((len(q), 3, 3))
        w[:, 0, 0] = cb
        w[:, 0, 1] = sb * sc
        w[:, 0, 2] = sb * cc
        w[:, 1, 0] = sa * sb
        w[:, 1, 1] = ca * cc - sa * cb * sc
        w[:, 1, 2] = -ca * sc - sa * cb * cc
        w[:, 2, 0] = -ca * sb
        w[:, 2, 1] = sa * cc + ca * cb * sc
        w[:, 2, 2] = -sa * sc + ca * cb * cc
        r03 = np.zeros((len(q), 3, 3))
        r03[:, 0, 0] = c1 * cp
        r03[:, 0, 1] = -s1
        r03[:, 0, 2] = c1 * sp
        r03[:, 1, 0] = s1 * cp
        r03[:, 1, 1] = c1
        r03[:, 1, 2] = s1 * sp
        r03[:, 2, 0] = -sp
        r03[:, 2, 2] = cp
        rot = r03 @ w
        r = self._a1 + self._c2 * np.sin(q[:, 1]) + self._lx * cp + self._lz * sp
        z = self._zs + self._c2 * np.cos(q[:, 1]) - self._lx * sp + self._lz * cp
        out = np.zeros((len(q), 4, 4))
        out[:, :3, :3] = rot
        out[:, 0, 3] = r * c1 + self._d6 * rot[:, 0, 0]
        out[:, 1, 3] = r * s1 + self._d6 * rot[:, 1, 0]
        out[:, 2, 3] = z + self._d6 * rot[:, 2, 0]
        out[:, 3, 3] = 1.0
        return out

    def flange2base_batch(self, q) -> np.ndarray:
        """Flange (FANUC faceplate = URDF tool0, z out) poses for many joint vectors.

        Parameters
        ----------
        q : array-like, shape (N, 6)
            URDF joint angles [rad].

        Returns
        -------
        ndarray, shape (N, 4, 4)
            ``flange2base`` for each row.
        """
        return self.urdf_flange2base_batch(q) @ self._flange2uf

    def flange2base(self, q) -> np.ndarray:
        """Flange pose, ``flange2base`` shape (4, 4), for joints ``q`` shape (6,) [rad].

        One compiled pass (:func:`_flange_pose_kernel`): :meth:`flange2base_batch`'s arithmetic
        on one row, bit for bit (the batch's numpy on a single row cost ~150 us, three times a
        trajectory stage)."""
        q = _as_joints(q)
        if q.ndim != 1:
            raise InvalidJoints(f"q must have shape (6,), got {q.shape}; use flange2base_batch")
        out = np.empty((4, 4))
        _flange_pose_kernel(np.ascontiguousarray(q), self._fk_geo, self._flange2uf_rw, out)
        return out

    def flange2base_link(self, q) -> np.ndarray:
        """Flange pose in ``base_link`` (URDF root), shape (4, 4)."""
        t = self.flange2base(q)
        t[2, 3] += self._zb
        return t

    def tcp2base(self, q, tcp2flange: np.ndarray) -> np.ndarray:
        """TCP pose ``tcp2base`` (4, 4) for joints ``q`` (6,) [rad] and tool ``tcp2flange`` (4, 4)."""
        return self.flange2base(q) @ _check_pose(tcp2flange, "tcp2flange")

    def tcp2base_batch(self, q, tcp2flange: np.ndarray) -> np.ndarray:
        """TCP poses (N, 4, 4) for joints ``q`` (N, 6) [rad] and one ``tcp2flange`` (4, 4)."""
        return self.flange2base_batch(q) @ _check_pose(tcp2flange, "tcp2flange")

    # ------------------------------------------------------------------ IK
    def branch(self, q) -> tuple[int, int, int]:
        """Configuration branch of joints ``q`` (6,): (shoulder_back, elbow, wrist_flip).

        shoulder_back = 1 when the wrist centre is behind the J1 axis (r < 0 in the arm plane);
        elbow = 1 when cos(q3 + gamma) < 0 (the second root of the elbow triangle);
        wrist_flip = 1 when q5 > 0. These flags are this module's, not FANUC's config string.
        """
        q1, q2, q3, q4, q5, q6 = (float(v) for v in q)
        phi = q2 - q3
        r = self._a1 + self._c2 * math.sin(q2) + self._lx * math.cos(phi) + self._lz * math.sin(phi)
        return (int(r < 0.0), int(math.cos(q3 + self._gamma) < 0.0), int(q5 > 0.0))

    def _solutions(self, m: list, ref: tuple | None, all_turns: bool = False, branch=None) -> list:
        """Closed-form IK of ``flange2base`` (nested list ``m``, rows of the 4x4), wrapped into
        the joint limits.

        Derivation (URDF convention, ``base`` frame, R/p of the URDF flange link): the wrist
        centre ``w = p - d6 * x_urdf_flange``
        fixes q1 = atan2(wy, wx) (or + pi, shoulder back). In the arm plane (radial u, height v
        from J2) the upper arm c2 (sin q2, cos q2) plus the forearm k (cos psi, -sin psi) reach
        (u, v); the law of cosines gives sin(q2 - psi) = (u^2 + v^2 - c2^2 - k^2) / (2 c2 k),
        two elbow roots beta, and q3 = beta - gamma with gamma = atan2(lz, lx) the forearm's
        offset angle. The wrist rotation Ry(q2 - q3)^T Rz(q1)^T R = Rx(-q4) Ry(-q5) Rx(-q6) is
        an X-Y-X Euler decomposition with two roots (q5 sign).

        Parameters
        ----------
        ref : tuple of 6 float or None
            Reference joints: picks the 2*pi turns and the singular-case values.
        all_turns : bool
            True: every 2*pi turn of J1/J4/J6 inside the limits; False: the turn nearest ref.
        branch : (shoulder_back, elbow) or None
            Only this arm branch (skips the other roots' arithmetic).

        Returns
        -------
        list of 6-tuples of float
        """
        # urdf_flange = flange @ flange2urdf_flange^-1: a signed column permutation
        (i0, g0), (i1, g1), (i2, g2) = self._uf_perm
        m0, m1, m2 = m[0], m[1], m[2]
        r00, r01, r02, px = g0 * m0[i0], g1 * m0[i1], g2 * m0[i2], m0[3]
        r10, r11, r12, py = g0 * m1[i0], g1 * m1[i1], g2 * m1[i2], m1[3]
        r20, r21, r22, pz = g0 * m2[i0], g1 * m2[i1], g2 * m2[i2], m2[3]
        d6 = self._d6
        wx, wy, wz = px - d6 * r00, py - d6 * r10, pz - d6 * r20
        rho = math.hypot(wx, wy)
        r0, _, _, r3, _, r5 = ref if ref is not None else (0.0,) * 6
        if rho < SHOULDER_SINGULAR_EPS:
            t1 = r0
        else:
            t1 = math.atan2(wy, wx)
        t1b = t1 - math.pi if t1 > 0.0 else t1 + math.pi
        a1, c2, k, gamma = self._a1, self._c2, self._k, self._gamma
        v = wz - self._zs
        denom = 2.0 * c2 * k
        base = c2 * c2 + k * k
        pi = math.pi
        cos, sin, atan2, hypot = math.cos, math.sin, math.atan2, math.hypot
        lo1, lo2, lo3, lo4, lo5, lo6 = self._lo
        hi1, hi2, hi3, hi4, hi5, hi6 = self._hi
        eps = LIMIT_EPS
        out = []
        shoulders = ((0, t1, rho), (1, t1b, -rho))
        if branch is not None:
            shoulders = (shoulders[branch[0]],)
        for shoulder, q1, rr in shoulders:
            u = rr - a1
            s = (u * u + v * v - base) / denom
            if s > 1.0:
                if s > 1.0 + 1e-12:
                    continue
                s = 1.0
            elif s < -1.0:
                if s < -1.0 - 1e-12:
                    continue
                s = -1.0
            q1s = _all_in(q1, lo1, hi1) if all_turns else _nearest_in(q1, lo1, hi1, r0)
            if not q1s:
                continue
            c1, s1 = cos(q1), sin(q1)
            # N = Rz(q1)^T R (rows 0 and 1; row 2 is R's)
            n00, n01, n02 = c1 * r00 + s1 * r10, c1 * r01 + s1 * r11, c1 * r02 + s1 * r12
            n10, n11, n12 = c1 * r10 - s1 * r00, c1 * r11 - s1 * r01, c1 * r12 - s1 * r02
            b1 = math.asin(s)
            atuv = atan2(u, v)
            elbows = ((0, b1), (1, pi - b1))
            if branch is not None:
                elbows = (elbows[branch[1]],)
            for elbow, beta in elbows:
                q2 = atuv - atan2(k * cos(beta), c2 + k * sin(beta))
                q3 = beta - gamma
                phi = q2 - q3
                # q2 lies in (-2 pi, 2 pi), q3 in [-pi/2 - gamma, 3 pi/2 - gamma]; both ranges
                # are < 2 pi wide, so one shift at most
                if q2 < lo2 - eps:
                    q2 += TWO_PI
                elif q2 > hi2 + eps:
                    q2 -= TWO_PI
                if q2 < lo2 - eps or q2 > hi2 + eps:
                    continue
                if q3 < lo3 - eps:
                    q3 += TWO_PI
                elif q3 > hi3 + eps:
                    q3 -= TWO_PI
                if q3 < lo3 - eps or q3 > hi3 + eps:
                    continue
                q2 = lo2 if q2 < lo2 else hi2 if q2 > hi2 else q2
                q3 = lo3 if q3 < lo3 else hi3 if q3 > hi3 else q3
                cp, sp = cos(phi), sin(phi)
                # M = Ry(phi)^T N = Rx(a) Ry(b) Rx(c) with a, b, c = -q4, -q5, -q6
                m00 = cp * n00 - sp * r20
                m01 = cp * n01 - sp * r21
                m02 = cp * n02 - sp * r22
                m20 = sp * n00 + cp * r20
                sb = hypot(m01, m02)
                if sb < WRIST_SINGULAR_EPS:
                    # Only a + c is defined: keep q4 from the reference, put the rest on q6.
                    a = -r3
                    ca, sa = cos(a), sin(a)
                    m21 = sp * n01 + cp * r21
                    m22 = sp * n02 + cp * r22
                    # Rx(a)^T M = Ry(b) Rx(c): c = atan2(-[1,2], [1,1]), b = atan2(-[2,0], [0,0])
                    c = atan2(-(ca * n12 + sa * m22), ca * n11 + sa * m21)
                    b = atan2(-(ca * m20 - sa * n10), m00)
                    wrists = ((-a, -b, -c),)
                else:
                    b = atan2(sb, m00)
                    a = atan2(n10, -m20)
                    c = atan2(m01, m02)
                    wrists = (
                        (-a, -b, -c),
                        ((pi - a) if a > 0.0 else (-pi - a), b, (pi - c) if c > 0.0 else (-pi - c)),
                    )  # fmt: skip
                for q4, q5, q6 in wrists:
                    if q5 < lo5 - eps or q5 > hi5 + eps:
                        continue
                    q5 = lo5 if q5 < lo5 else hi5 if q5 > hi5 else q5
                    if all_turns:
                        for x1 in q1s:
                            for x4 in _all_in(q4, lo4, hi4):
                                for x6 in _all_in(q6, lo6, hi6):
                                    out.append((x1, q2, q3, x4, q5, x6))
                        continue
                    # the turn nearest the reference (inline _nearest_in: hot path)
                    q4 += TWO_PI * round((r3 - q4) / TWO_PI)
                    if q4 < lo4 - eps:
                        q4 += TWO_PI
                    elif q4 > hi4 + eps:
                        q4 -= TWO_PI
                    if q4 < lo4 - eps or q4 > hi4 + eps:
                        continue
                    q6 += TWO_PI * round((r5 - q6) / TWO_PI)
                    if q6 < lo6 - eps:
                        q6 += TWO_PI
                    elif q6 > hi6 + eps:
                        q6 -= TWO_PI
                    if q6 < lo6 - eps or q6 > hi6 + eps:
                        continue
                    q4 = lo4 if q4 < lo4 else hi4 if q4 > hi4 else q4
                    q6 = lo6 if q6 < lo6 else hi6 if q6 > hi6 else q6
                    out.append((q1s[0], q2, q3, q4, q5, q6))
        return out

    def ik(self, flange2base: np.ndarray, q_ref=None, all_turns: bool = False) -> np.ndarray:
        """All IK solutions of a flange pose inside the joint limits.

        Parameters
        ----------
        flange2base : ndarray, shape (4, 4)
            Flange pose in ``base`` [m].
        q_ref : array-like, shape (6,), optional
            Current joints [rad] (zero if omitted). Solutions are ordered by Euclidean joint
            distance from it; it also picks the 2*pi turn of J1/J4/J6 and resolves the singular
            cases (wrist centre on the J1 axis: q1 = q_ref[0]; q5 = 0: q4 = q_ref[3]).
        all_turns : bool
            False: one row per closed-form root (up to 8: shoulder front/back x elbow x wrist
            flip), each joint on the 2*pi turn nearest ``q_ref`` inside the limits. True: every
            2*pi turn of J1/J4/J6 inside the limits as its own row (typically 16 rows).

        Returns
        -------
        ndarray, shape (M, 6)
            Joints [rad], M >= 1, nearest to ``q_ref`` first.

        Raises
        ------
        InvalidPose
            ``flange2base`` is not a finite rigid transform.
        InvalidJoints
            ``q_ref`` has NaN or a wrong shape.
        UnreachablePose
            No solution lies inside the joint limits.
        """
        m = _pose_list(flange2base, "flange2base")
        ref = _ref_tuple(q_ref)
        r0, r1, r2, r3, r4, r5 = ref if ref is not None else (0.0,) * 6
        keyed = []
        for s in self._solutions(m, ref, all_turns):
            d0, d1, d2, d3, d4, d5 = s[0] - r0, s[1] - r1, s[2] - r2, s[3] - r3, s[4] - r4, s[5] - r5
            keyed.append((d0 * d0 + d1 * d1 + d2 * d2 + d3 * d3 + d4 * d4 + d5 * d5, s))
        if not keyed:
            raise UnreachablePose(
                f"no IK solution within the joint limits for flange position "
                f"({m[0][3]:.4f}, {m[1][3]:.4f}, {m[2][3]:.4f}) m",
                position=[m[0][3], m[1][3], m[2][3]],
            )
        keyed.sort(key=_first)
        return np.array([v for _, s in keyed for v in s]).reshape(-1, 6)

    def ik_tcp(self, tcp2base: np.ndarray, tcp2flange: np.ndarray, q_ref=None, all_turns: bool = False) -> np.ndarray:
        """All IK solutions (M, 6) [rad] for a TCP pose ``tcp2base`` (4, 4) with tool ``tcp2flange``
        (4, 4); see :meth:`ik`."""
        return self.ik(self.flange_from_tcp(tcp2base, tcp2flange), q_ref, all_turns)

    def flange_from_tcp(self, tcp2base: np.ndarray, tcp2flange: np.ndarray) -> np.ndarray:
        """``flange2base = tcp2base @ inv(tcp2flange)``, shape (4, 4)."""
        t = _check_pose(tcp2base, "tcp2base")
        f = _check_pose(tcp2flange, "tcp2flange")
        inv = np.eye(4)
        inv[:3, :3] = f[:3, :3].T
        inv[:3, 3] = -f[:3, :3].T @ f[:3, 3]
        return t @ inv

    def ik_nearest(self, flange2base: np.ndarray, q_ref, branch: tuple[int, int] | None = None) -> tuple:
        """The IK solution nearest ``q_ref`` (fast path for Cartesian paths).

        Parameters
        ----------
        flange2base : ndarray, shape (4, 4)
            Flange pose in ``base`` [m].
        q_ref : array-like, shape (6,)
            Previous joints [rad].
        branch : (shoulder_back, elbow), optional
            Only solutions on this arm branch are considered (see :meth:`branch`); the wrist
            flip is left free because a path may cross q5 = 0 continuously.

        Returns
        -------
        tuple of 6 float
            Joints [rad] inside the limits, each J1/J4/J6 on the 2*pi variant nearest ``q_ref``.

        Raises
        ------
        UnreachablePose
            No solution on the branch inside the limits.
        """
        m = _pose_list(flange2base, "flange2base")
        ref = _ref_tuple(q_ref)
        if ref is None:
            raise InvalidJoints("ik_nearest needs q_ref")
        r0, r1, r2, r3, r4, r5 = ref
        best, best_d = None, math.inf
        for s in self._solutions(m, ref, False, None if branch is None else (branch[0], branch[1])):
            d0, d1, d2, d3, d4, d5 = s[0] - r0, s[1] - r1, s[2] - r2, s[3] - r3, s[4] - r4, s[5] - r5
            d = d0 * d0 + d1 * d1 + d2 * d2 + d3 * d3 + d4 * d4 + d5 * d5
            if d < best_d:
                best, best_d = s, d
        if best is None:
            raise UnreachablePose(
                f"no IK solution on branch {branch} within the joint limits for flange position "
                f"({m[0][3]:.4f}, {m[1][3]:.4f}, {m[2][3]:.4f}) m",
                position=[m[0][3], m[1][3], m[2][3]],
            )
        return best

    def ik_path(self, flange2base_seq: np.ndarray, q_start, branch: tuple[int, int] | None = None) -> np.ndarray:
        """IK along a densely sampled pose path, continuing on one arm branch.

        Each sample takes the solution nearest the previous sample's joints (first: nearest
        ``q_start``) on ``branch`` (default: ``branch(q_start)``), so the joints follow the path
        continuously unless it crosses a singularity or a limit.

        Parameters
        ----------
        flange2base_seq : ndarray, shape (K, 4, 4)
            Flange poses in ``base`` [m], finite rigid transforms.
        q_start : array-like, shape (6,)
            Joints [rad] at (or next to) the first pose.
        branch : (shoulder_back, elbow), optional

        Returns
        -------
        ndarray, shape (K, 6)
            Joints [rad].

        Raises
        ------
        InvalidPose
            A pose is not a finite rigid transform.
        UnreachablePose
            A sample has no solution on the branch inside the limits (``detail['index']``).
        """
        seq = np.ascontiguousarray(flange2base_seq, dtype=float)
        if seq.ndim != 3 or seq.shape[1:] != (4, 4):
            raise InvalidPose(f"flange2base_seq must be a finite (K, 4, 4) array, got shape {seq.shape}")
        # one compiled pass (the numpy isfinite + stacked R R^T cost ~100 us on a segment's poses)
        err = _rigid_error(seq)
        if not math.isfinite(err):
            raise InvalidPose(f"flange2base_seq must be a finite (K, 4, 4) array, got shape {seq.shape}")
        if err > POSE_TOL:
            raise InvalidPose("flange2base_seq holds a non-rigid transform")
        ref = _ref_tuple(q_start)
        if ref is None:
            raise InvalidJoints("ik_path needs q_start")
        if branch is None:
            branch = self.branch(ref)[:2]
        br = (branch[0], branch[1])
        # One compiled pass (_ik_path_kernel): the closed form of _solutions on one branch,
        # each sample nearest the previous one, as ik_nearest chained sample by sample (same
        # arithmetic, test_kinematics); the Python loop cost ~30 us a sample, ~25 ms a job.
        (i0, g0), (i1, g1), (i2, g2) = self._uf_perm
        out = np.empty((len(seq), 6))
        bad = _ik_path_kernel(seq, np.array(ref), np.array([i0, i1, i2], np.int64),
                              np.array([g0, g1, g2]), np.array([self._d6, self._a1, self._c2, self._k,
                                                                self._gamma, self._zs]),
                              np.array(self._lo), np.array(self._hi), int(br[0]), int(br[1]), out)
        if bad >= 0:
            m = seq[bad]
            raise UnreachablePose(
                f"path sample {bad}/{len(seq)} has no IK solution on branch {br} within the joint "
                f"limits (flange at ({m[0, 3]:.4f}, {m[1, 3]:.4f}, {m[2, 3]:.4f}) m)",
                index=int(bad), position=[float(m[0, 3]), float(m[1, 3]), float(m[2, 3])],
            )
        return out

    def within_limits(self, q, tol: float = LIMIT_EPS) -> bool:
        """True if joints ``q`` (6,) or (N, 6) [rad] are inside the position limits."""
        q = _as_joints(q)
        return bool(np.all(q >= self.lower - tol) and np.all(q <= self.upper + tol))


def _all_in(x: float, lo: float, hi: float) -> tuple:
    """Every x + 2*pi*k inside [lo, hi] (clamped onto a limit within LIMIT_EPS)."""
    y = lo - LIMIT_EPS + (x - lo + LIMIT_EPS) % TWO_PI
    if y > hi + LIMIT_EPS:
        return ()
    y1 = y + TWO_PI
    if y1 > hi + LIMIT_EPS:
        return (lo if y < lo else hi if y > hi else y,)
    out = [lo if y < lo else y]
    while y1 <= hi + LIMIT_EPS:
        out.append(hi if y1 > hi else y1)
        y1 += TWO_PI
    return tuple(out)


def _nearest_in(x: float, lo: float, hi: float, ref: float) -> tuple:
    """The x + 2*pi*k inside [lo, hi] nearest ``ref``, as a 1-tuple (or () if none)."""
    y = x + TWO_PI * round((ref - x) / TWO_PI)
    if y < lo - LIMIT_EPS:
        y += TWO_PI
    elif y > hi + LIMIT_EPS:
        y -= TWO_PI
    if y < lo - LIMIT_EPS or y > hi + LIMIT_EPS:
        return ()
    return (lo if y < lo else hi if y > hi else y,)


def _first(item):
    return item[0]


def _ref_tuple(q_ref) -> tuple | None:
    if q_ref is None:
        return None
    if isinstance(q_ref, np.ndarray) and q_ref.shape == (6,):
        t = tuple(q_ref.tolist())
    elif isinstance(q_ref, tuple) and len(q_ref) == 6:
        t = tuple(float(v) for v in q_ref)
    else:
        t = tuple(float(v) for v in _as_joints(q_ref, "q_ref").reshape(6))
    for v in t:
        if not math.isfinite(v):
            raise InvalidJoints(f"q_ref contains NaN or inf: {list(t)}")
    return t


def _pose_list(t, name: str) -> list:
    """4x4 pose -> nested list, with a cheap finiteness and orthonormality check in floats."""
    try:
        m = t.tolist() if isinstance(t, np.ndarray) else [list(map(float, row)) for row in t]
    except (TypeError, ValueError) as e:
        raise InvalidPose(f"{name} must be a 4x4 matrix") from e
    if len(m) != 4 or any(len(row) != 4 for row in m):
        raise InvalidPose(f"{name} must be a 4x4 matrix")
    # any NaN/inf makes the sum NaN/inf
    if not math.isfinite(sum(m[0]) + sum(m[1]) + sum(m[2]) + sum(m[3])):
        raise InvalidPose(f"{name} contains NaN or inf")
    (a, b, c, _), (d, e, f, _), (g, h, i, _) = m[0], m[1], m[2]
    err = max(
        abs(a * a + d * d + g * g - 1.0),
        abs(b * b + e * e + h * h - 1.0),
        abs(c * c + f * f + i * i - 1.0),
        abs(a * b + d * e + g * h),
        abs(a * c + d * f + g * i),
        abs(b * c + e * f + h * i),
        abs(a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g) - 1.0),
    )
    if err > POSE_TOL or abs(m[3][0]) + abs(m[3][1]) + abs(m[3][2]) + abs(m[3][3] - 1.0) > POSE_TOL:
        raise InvalidPose(f"{name} is not a rigid transform (orthonormality error {err:.2e})")
    return m


def _check_pose(t, name: str) -> np.ndarray:
    _pose_list(t, name)
    return np.asarray(t, dtype=float)


@njit(cache=True, nogil=True)
def _flange_pose_kernel(q, geo, flange2uf, out):
    """``flange2base`` (4, 4) of joints ``q`` (6,) into ``out``: :meth:`Kinematics.urdf_flange2base_batch`
    then ``@ flange2uf`` on one row, the same operations in the same order (``geo``: a1, c2,
    lx, lz, zs, d6 [m]); the two matrix products through ``np.dot`` (the BLAS numpy's ``@``
    calls, so the same bits)."""
    a1, c2, lx, lz, zs, d6 = geo[0], geo[1], geo[2], geo[3], geo[4], geo[5]
    c1, s1 = np.cos(q[0]), np.sin(q[0])
    phi = q[1] - q[2]
    cp, sp = np.cos(phi), np.sin(phi)
    ca, sa = np.cos(-q[3]), np.sin(-q[3])
    cb, sb = np.cos(-q[4]), np.sin(-q[4])
    cc, sc = np.cos(-q[5]), np.sin(-q[5])
    w = np.empty((3, 3))
    w[0, 0] = cb
    w[0, 1] = sb * sc
    w[0, 2] = sb * cc
    w[1, 0] = sa * sb
    w[1, 1] = ca * cc - sa * cb * sc
    w[1, 2] = -ca * sc - sa * cb * cc
    w[2, 0] = -ca * sb
    w[2, 1] = sa * cc + ca * cb * sc
    w[2, 2] = -sa * sc + ca * cb * cc
    r03 = np.zeros((3, 3))
    r03[0, 0] = c1 * cp
    r03[0, 1] = -s1
    r03[0, 2] = c1 * sp
    r03[1, 0] = s1 * cp
    r03[1, 1] = c1
    r03[1, 2] = s1 * sp
    r03[2, 0] = -sp
    r03[2, 2] = cp
    rot = np.dot(r03, w)
    r = a1 + c2 * np.sin(q[1]) + lx * cp + lz * sp
    z = zs + c2 * np.cos(q[1]) - lx * sp + lz * cp
    uf = np.zeros((4, 4))
    uf[:3, :3] = rot
    uf[0, 3] = r * c1 + d6 * rot[0, 0]
    uf[1, 3] = r * s1 + d6 * rot[1, 0]
    uf[2, 3] = z + d6 * rot[2, 0]
    uf[3, 3] = 1.0
    out[:, :] = np.dot(uf, flange2uf)


@njit(cache=True, nogil=True)
def _rigid_error(seq):
    """Max |R R^T - I| over the rotation blocks of ``seq`` (K, 4, 4) (0.0 for K = 0), or inf
    when any of its entries is NaN or inf: :meth:`Kinematics.ik_path`'s input check."""
    err = 0.0
    for n in range(seq.shape[0]):
        for i in range(4):
            for j in range(4):
                if not np.isfinite(seq[n, i, j]):
                    return np.inf
        for i in range(3):
            for j in range(3):
                d = seq[n, i, 0] * seq[n, j, 0] + seq[n, i, 1] * seq[n, j, 1] + seq[n, i, 2] * seq[n, j, 2]
                e = abs(d - 1.0) if i == j else abs(d)
                if e > err:
                    err = e
    return err


@njit(cache=True, nogil=True)
def _wrap_nearest(x, lo, hi, ref):
    """:func:`_nearest_in` for the kernel: the x + 2*pi*k in [lo, hi] nearest ``ref``
    (clamped), or NaN when none lies within LIMIT_EPS."""
    return _wrap_once(x + TWO_PI * np.rint((ref - x) / TWO_PI), lo, hi)


@njit(cache=True, nogil=True)
def _wrap_once(x, lo, hi):
    """One 2*pi shift into [lo, hi] (ranges < 2 pi wide), clamped; NaN when outside."""
    if x < lo - LIMIT_EPS:
        x += TWO_PI
    elif x > hi + LIMIT_EPS:
        x -= TWO_PI
    if x < lo - LIMIT_EPS or x > hi + LIMIT_EPS:
        return np.nan
    return lo if x < lo else hi if x > hi else x


@njit(cache=True, nogil=True)
def _ik_path_kernel(seq, ref0, perm_i, perm_g, geo, lo, hi, shoulder, elbow, out):
    """:meth:`Kinematics.ik_path` on branch (``shoulder``, ``elbow``): for each flange pose of
    ``seq`` (K, 4, 4) the solution of :meth:`Kinematics._solutions` (``all_turns`` False) nearest
    the previous sample's joints (first: ``ref0`` (6,)), written to ``out`` (K, 6) [rad].
    ``perm_i``/``perm_g``: the urdf-flange column permutation and signs; ``geo``: d6, a1, c2, k,
    gamma, zs [m, rad]; ``lo``/``hi`` (6,): joint limits. Returns -1, or the index of the first
    sample without a solution."""
    d6, a1, c2, k, gamma, zs = geo[0], geo[1], geo[2], geo[3], geo[4], geo[5]
    i0, i1, i2 = perm_i[0], perm_i[1], perm_i[2]
    g0, g1, g2 = perm_g[0], perm_g[1], perm_g[2]
    pi = math.pi
    eps = LIMIT_EPS
    ref = ref0.copy()
    sol = np.empty(6)
    for n in range(seq.shape[0]):
        m = seq[n]
        r00, r01, r02, px = g0 * m[0, i0], g1 * m[0, i1], g2 * m[0, i2], m[0, 3]
        r10, r11, r12, py = g0 * m[1, i0], g1 * m[1, i1], g2 * m[1, i2], m[1, 3]
        r20, r21, r22, pz = g0 * m[2, i0], g1 * m[2, i1], g2 * m[2, i2], m[2, 3]
        wx, wy, wz = px - d6 * r00, py - d6 * r10, pz - d6 * r20
        rho = math.hypot(wx, wy)
        r0, r3, r5 = ref[0], ref[3], ref[5]
        t1 = r0 if rho < SHOULDER_SINGULAR_EPS else math.atan2(wy, wx)
        if shoulder == 0:
            q1, rr = t1, rho
        else:
            q1, rr = (t1 - pi if t1 > 0.0 else t1 + pi), -rho
        v = wz - zs
        denom = 2.0 * c2 * k
        base = c2 * c2 + k * k
        best_d = np.inf
        found = False
        u = rr - a1
        s = (u * u + v * v - base) / denom
        ok = True
        if s > 1.0:
            if s > 1.0 + 1e-12:
                ok = False
            s = 1.0
        elif s < -1.0:
            if s < -1.0 - 1e-12:
                ok = False
            s = -1.0
        q1n = _wrap_nearest(q1, lo[0], hi[0], r0) if ok else np.nan
        if ok and not np.isnan(q1n):
            c1, s1 = math.cos(q1), math.sin(q1)
            n00, n01, n02 = c1 * r00 + s1 * r10, c1 * r01 + s1 * r11, c1 * r02 + s1 * r12
            n10, n11, n12 = c1 * r10 - s1 * r00, c1 * r11 - s1 * r01, c1 * r12 - s1 * r02
            b1 = math.asin(s)
            atuv = math.atan2(u, v)
            beta = b1 if elbow == 0 else pi - b1
            q2 = atuv - math.atan2(k * math.cos(beta), c2 + k * math.sin(beta))
            q3 = beta - gamma
            phi = q2 - q3
            q2 = _wrap_once(q2, lo[1], hi[1])
            q3 = _wrap_once(q3, lo[2], hi[2])
            if not (np.isnan(q2) or np.isnan(q3)):
                cp, sp = math.cos(phi), math.sin(phi)
                m00 = cp * n00 - sp * r20
                m01 = cp * n01 - sp * r21
                m02 = cp * n02 - sp * r22
                m20 = sp * n00 + cp * r20
                sb = math.hypot(m01, m02)
                nw = 1
                if sb < WRIST_SINGULAR_EPS:
                    a = -r3
                    ca, sa = math.cos(a), math.sin(a)
                    m21 = sp * n01 + cp * r21
                    m22 = sp * n02 + cp * r22
                    c = math.atan2(-(ca * n12 + sa * m22), ca * n11 + sa * m21)
                    b = math.atan2(-(ca * m20 - sa * n10), m00)
                    w4a, w5a, w6a = -a, -b, -c
                    w4b, w5b, w6b = 0.0, 0.0, 0.0
                else:
                    b = math.atan2(sb, m00)
                    a = math.atan2(n10, -m20)
                    c = math.atan2(m01, m02)
                    w4a, w5a, w6a = -a, -b, -c
                    w4b = (pi - a) if a > 0.0 else (-pi - a)
                    w5b = b
                    w6b = (pi - c) if c > 0.0 else (-pi - c)
                    nw = 2
                for w in range(nw):
                    if w == 0:
                        q4, q5, q6 = w4a, w5a, w6a
                    else:
                        q4, q5, q6 = w4b, w5b, w6b
                    if q5 < lo[4] - eps or q5 > hi[4] + eps:
                        continue
                    q5 = lo[4] if q5 < lo[4] else hi[4] if q5 > hi[4] else q5
                    q4 = _wrap_nearest(q4, lo[3], hi[3], r3)
                    if np.isnan(q4):
                        continue
                    q6 = _wrap_nearest(q6, lo[5], hi[5], r5)
                    if np.isnan(q6):
                        continue
                    e0, e1, e2 = q1n - ref[0], q2 - ref[1], q3 - ref[2]
                    e3, e4, e5 = q4 - ref[3], q5 - ref[4], q6 - ref[5]
                    d = e0 * e0 + e1 * e1 + e2 * e2 + e3 * e3 + e4 * e4 + e5 * e5
                    if d < best_d:
                        best_d = d
                        sol[0], sol[1], sol[2], sol[3], sol[4], sol[5] = q1n, q2, q3, q4, q5, q6
                        found = True
        if not found:
            return n
        for j in range(6):
            out[n, j] = sol[j]
            ref[j] = sol[j]
    return -1


# Compile (or load from numba's on-disk cache) at import / service start, never inside a job.
_rigid_error(np.eye(4)[None])
_ik_path_kernel(np.eye(4)[None], np.zeros(6), np.arange(3, dtype=np.int64), np.ones(3), np.ones(6),
                -np.ones(6), np.ones(6), 0, 0, np.empty((1, 6)))
_flange_pose_kernel(np.zeros(6), np.ones(6), np.eye(4), np.empty((4, 4)))
