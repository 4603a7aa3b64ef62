"""Trajectories for the LR Mate 200iD, sampled at the controller cycle, and their limit check.

Every trajectory is a chain of rest-to-rest segments (Ruckig's community build has no offline
intermediate waypoints, so waypoints are points of zero velocity and acceleration):

- joint-space segments: one 6-DOF time-synchronised Ruckig profile (per-joint velocity,
  acceleration and jerk limits times the speed override);
- straight-line Cartesian segments: a 1-DOF Ruckig profile of the normalised path parameter
  u in [0, 1] (translation ``u * L`` along the line, rotation ``u * theta`` about one fixed
  axis), with u's limits derived from the Cartesian linear/angular limits; every cycle's TCP pose
  is inverted with :meth:`Kinematics.ik_path` (nearest solution, same arm branch). If the joints
  would exceed a limit (near a singularity), the whole segment is time-scaled down and replanned.

Ruckig has no position limits in the community build either; :func:`check_trajectory` checks
positions, and velocity, acceleration and jerk by finite differences, on the samples that are
actually streamed. The driver calls it before moving anything.

Speed override s in (0, 1] is a pure time scaling: velocity limits x s, acceleration x s^2,
jerk x s^3, so a move at s = 0.5 follows the same path in twice the time.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numba import njit  # already loaded by .kinematics (its IK kernels compile at import)

from cell.config import load_dataclass
from cell.errors import ConfigError
from drivers.robot.limits import JointLimits, check_speed_override
from drivers.robot.types import GripperEvent, JointTrajectory

from .errors import (
    CartesianPathInfeasible,
    InvalidJoints,
    TrajectoryGenerationFailed,
    TrajectoryLimitViolation,
    UnreachablePose,
)
from .kinematics import Kinematics, RobotConfig, _as_joints, _check_pose

Vec6 = tuple[float, float, float, float, float, float]
# Joint positions this far beyond a limit are accepted (IK clamps within 1e-9 rad).
POSITION_SLACK = 1e-9
# Below these a Cartesian segment has no translation [m] / rotation [rad] to parameterise.
MIN_LENGTH = 1e-9
MIN_ANGLE = 1e-9
# A Cartesian segment slowed below this fraction of its nominal speed is reported infeasible.
MIN_SLOWDOWN = 0.02


# ------------------------------------------------------------------------------ config
@dataclass(frozen=True)
class CartesianLimits:
    """Straight-line segment limits at speed override 1 (m, rad, s)."""

    max_speed: float
    max_acceleration: float
    max_jerk: float
    max_angular_speed: float
    max_angular_acceleration: float
    max_angular_jerk: float
    retries: int
    slowdown_margin: float
    split_below: float
    split_pad: float
    split_depth: int


@dataclass(frozen=True)
class GraspMotionConfig:
    """``motion.yaml`` ``grasp``: the grasp sequence's distances, angles and gripper timing."""

    pregrasp_distance: float
    lift_distance: float
    post_rotation_angle: float
    post_rotation_candidates: tuple[str, ...]
    gripper_close_dwell: float
    gripper_open_at_start: bool
    return_to: str
    place_joints: tuple[float, ...] | None  # null in the YAML unless return_to = place
    release_at_place: bool


@dataclass(frozen=True)
class MotionConfig:
    """``config/motion.yaml``."""

    dt: float
    speed_override: float
    home_joints: Vec6
    max_acceleration: Vec6
    max_jerk: Vec6
    cartesian: CartesianLimits
    grasp: GraspMotionConfig
    check_tolerance: float

    def __post_init__(self):
        if not 0.0 < self.dt <= 0.1:
            raise ConfigError(f"motion.yaml: dt must be in (0, 0.1] s, got {self.dt}")
        if not 0.0 < self.speed_override <= 1.0:
            raise ConfigError("motion.yaml: speed_override must be in (0, 1]")
        g = self.grasp
        if not g.post_rotation_candidates or any(c not in ("+x", "-x", "+y", "-y") for c in g.post_rotation_candidates):
            raise ConfigError("motion.yaml: grasp.post_rotation_candidates must be a non-empty list of +x, -x, +y, -y")
        if g.return_to not in ("start", "place"):
            raise ConfigError("motion.yaml: grasp.return_to must be start or place")
        if g.return_to == "place" and (g.place_joints is None or len(g.place_joints) != 6):
            raise ConfigError("motion.yaml: grasp.place_joints (6 values) required for return_to: place")
        if min(g.pregrasp_distance, g.lift_distance, g.gripper_close_dwell) < 0:
            raise ConfigError("motion.yaml: grasp distances and dwell must be >= 0")


def load_motion_config(path: str | Path, cycle_s: float) -> MotionConfig:
    """Load a motion file (``config/motion.yaml``); ``dt`` is the control cycle ``cycle_s`` [s]
    of ``driver.yaml``, passed in (not a key of the motion file)."""
    return load_dataclass(MotionConfig, path, given={"dt": cycle_s})


def joint_limits_from(robot: RobotConfig, motion: MotionConfig) -> JointLimits:
    """Positions and velocities from ``robot.yaml``, accelerations and jerks from ``motion.yaml``."""
    return JointLimits(
        lower=tuple(float(j.lower) for j in robot.joints),
        upper=tuple(float(j.upper) for j in robot.joints),
        velocity=tuple(float(j.max_velocity) for j in robot.joints),
        acceleration=tuple(motion.max_acceleration),
        jerk=tuple(motion.max_jerk),
    )




# ------------------------------------------------------------------------------ check
_KINDS = (
    # name, finite-difference order, unit, time offset of the difference (in cycles, see below)
    ("velocity", 1, "rad/s", -2.5),
    ("acceleration", 2, "rad/s^2", -2.0),
    ("jerk", 3, "rad/s^3", -1.5),
)
_PAD = 3  # rest samples prepended/appended: the robot is at rest before and after


@njit(cache=True, nogil=True)
def _scan_differences(p, dt, lim, tol, ratios):
    """Velocity, acceleration and jerk of ``p`` (N, 6) [rad] by finite differences of the
    rest-padded samples, and their check, in one compiled pass: ``ratios`` (3,) gets max |d| /
    ``lim[k]`` per kind k (velocity, acceleration, jerk; ``lim`` (3, 6)), and the first sample
    over ``lim[k] * (1 + tol)`` of the lowest kind that has one is returned as
    ``(kind, row, joint, value)`` (kind -1: none).

    With ``_PAD`` copies of the first/last sample on each side, the k-th difference row i is
    centred at sample ``i + offset`` of the unpadded trajectory (offsets in ``_KINDS``).
    Differences of a jerk-limited profile are averages of the true derivative, so they never
    exceed its bound. The values are numpy's (``np.diff`` of the padded rows, divided by ``dt``:
    the same operations), the first violation in the order of ``np.argwhere``."""
    n = p.shape[0]
    if n == 0:
        ratios[:] = 0.0
        return -1, -1, -1, 0.0
    m = n + 2 * _PAD
    pad = np.empty((m, 6))
    for i in range(m):
        r = min(max(i - _PAD, 0), n - 1)
        for j in range(6):
            pad[i, j] = p[r, j]
    v = (pad[1:] - pad[:-1]) / dt
    a = (v[1:] - v[:-1]) / dt
    jk = (a[1:] - a[:-1]) / dt
    first_kind, first_row, first_joint, first_value = -1, -1, -1, 0.0
    for kind in range(3):
        d = v if kind == 0 else a if kind == 1 else jk
        worst = 0.0
        for i in range(d.shape[0]):
            for j in range(6):
                x = abs(d[i, j])
                worst = max(worst, x / lim[kind, j])
                if first_kind < 0 and x > lim[kind, j] * (1.0 + tol):
                    first_kind, first_row, first_joint, first_value = kind, i, j, d[i, j]
        ratios[kind] = worst
    return first_kind, first_row, first_joint, first_value


def _rows(positions) -> np.ndarray:
    """``positions`` as the writable C-contiguous float64 (N, 6) array the kernels were compiled
    for (a read-only array would be another numba type: a compile inside a job)."""
    p = np.ascontiguousarray(positions, float)
    return p if p.flags.writeable else p.copy()


def _limit_table(limits: JointLimits) -> np.ndarray:
    """Velocity, acceleration and jerk limits (3, 6) in the order of ``_KINDS``."""
    return np.array([getattr(limits, kind) for kind, _, _, _ in _KINDS], float)


def limit_ratios(positions: np.ndarray, dt: float, limits: JointLimits) -> dict[str, float]:
    """Max |derivative| / limit over all joints and samples, per kind (velocity, acceleration,
    jerk) by finite differences on rest-padded samples ``positions`` (N, 6) [rad]."""
    ratios = np.zeros(3)
    _scan_differences(_rows(positions), float(dt), _limit_table(limits), 0.0, ratios)
    return {kind: float(r) for (kind, _, _, _), r in zip(_KINDS, ratios)}


def check_trajectory(traj: JointTrajectory, limits: JointLimits, tolerance: float = 1e-6) -> None:
    """Raise unless every controller-cycle sample of ``traj`` respects ``limits``.

    Checks, in order: shape and finiteness; positions inside [lower, upper]; velocity,
    acceleration and jerk by finite differences of the positions (what is streamed), with the
    robot at rest before the first and after the last sample; segment and gripper-event indices.
    The first violation of the lowest failing order is reported (position, velocity, ...).

    Parameters
    ----------
    traj : JointTrajectory
        ``positions`` (N, 6) [rad], URDF convention, at ``traj.dt`` [s].
    limits : JointLimits
        Hard limits (not speed-scaled).
    tolerance : float
        Relative slack on each derivative limit (rounding only).

    Raises
    ------
    InvalidJoints
        Wrong shape, NaN/inf, or non-positive dt.
    TrajectoryLimitViolation
        ``detail`` has joint (1..6), limit, value, max, time [s], index, segment.
    """
    p = np.asarray(traj.positions, dtype=float)
    if p.ndim != 2 or p.shape[1] != 6 or len(p) == 0:
        raise InvalidJoints(f"trajectory positions must have shape (N, 6), got {p.shape}")
    if not np.all(np.isfinite(p)):
        raise InvalidJoints("trajectory positions contain NaN or inf")
    dt = float(traj.dt)
    if not (dt > 0.0 and math.isfinite(dt)):
        raise InvalidJoints(f"trajectory dt must be > 0, got {traj.dt}")
    n = len(p)

    def fail(kind, k, j, value, lim, unit, t):
        seg = _segment_at(traj, k)
        raise TrajectoryLimitViolation(
            f"joint_{j + 1} {kind} {value:.6g} {unit} exceeds the limit {lim:.6g} {unit} at t = {t:.3f} s "
            f"(sample {k}{f', segment {seg!r}' if seg else ''})",
            joint=j + 1, limit=kind, value=float(value), max=float(lim), time=float(t), index=int(k), segment=seg,
        )  # fmt: skip

    lo, hi = np.asarray(limits.lower), np.asarray(limits.upper)
    bad = (p < lo - POSITION_SLACK) | (p > hi + POSITION_SLACK)
    if bad.any():
        k, j = np.argwhere(bad)[0]
        lim = lo[j] if p[k, j] < lo[j] else hi[j]
        fail("position", k, j, p[k, j], lim, "rad", k * dt)
    # Lowest derivative first: a position spike shows as velocity, acceleration and jerk
    # violations, and the velocity one names the cause (one compiled pass, _scan_differences).
    lim = _limit_table(limits)
    k_, i, j, value = _scan_differences(_rows(p), dt, lim, float(tolerance), np.zeros(3))
    if k_ >= 0:
        kind, _, unit, offset = _KINDS[k_]
        t = min(max((i + offset) * dt, 0.0), (n - 1) * dt)
        fail(kind, int(round(t / dt)), j, value, lim[k_, j], unit, t)
    for name, a, b in traj.segments:
        if not (0 <= a <= b <= n):
            raise InvalidJoints(f"segment {name!r} [{a}, {b}) outside the {n} samples")
    for ev in traj.gripper_events:
        if not 0 <= ev.index < n:
            raise InvalidJoints(f"gripper event {ev.action!r} at sample {ev.index} outside the {n} samples")


def _segment_at(traj: JointTrajectory, k: int) -> str | None:
    for name, a, b in traj.segments:
        if a <= k < b:
            return name
    return traj.segments[-1][0] if traj.segments and k >= traj.segments[-1][2] - 1 else None


# ------------------------------------------------------------------------------ planning
def _ruckig_samples(p0, p1, vmax, amax, jmax, dt: float, what: str):
    """Rest-to-rest Ruckig profile p0 -> p1 (n DOF) sampled at k * dt; the duration is rounded up
    to a whole number of cycles by Ruckig itself (Discrete), so the last sample is the target."""
    from ruckig import DurationDiscretization, InputParameter, Result, Ruckig, RuckigError, Trajectory

    dofs = len(p0)
    otg = Ruckig(dofs, dt)
    inp = InputParameter(dofs)
    inp.current_position = list(p0)
    inp.current_velocity = [0.0] * dofs
    inp.current_acceleration = [0.0] * dofs
    inp.target_position = list(p1)
    inp.target_velocity = [0.0] * dofs
    inp.target_acceleration = [0.0] * dofs
    inp.max_velocity = list(vmax)
    inp.max_acceleration = list(amax)
    inp.max_jerk = list(jmax)
    inp.duration_discretization = DurationDiscretization.Discrete
    traj = Trajectory(dofs)
    try:
        res = otg.calculate(inp, traj)
    except RuckigError as e:
        raise TrajectoryGenerationFailed(f"{what}: Ruckig rejected the input: {str(e).splitlines()[0]}") from e
    except ValueError as e:
        # ruckig 0.19.4's Python enum lacks some codes (-101 ErrorTrajectoryDuration, -104)
        raise TrajectoryGenerationFailed(f"{what}: Ruckig returned an unnamed error ({e})") from e
    if res not in (Result.Working, Result.Finished):
        raise TrajectoryGenerationFailed(f"{what}: Ruckig returned {res}")
    n = max(int(round(traj.duration / dt)), 0)
    pos, vel, acc = _sample_trajectory(traj, np.arange(n + 1) * dt, dofs)
    pos[-1] = p1
    vel[-1] = 0.0
    acc[-1] = 0.0
    return pos, vel, acc


# below this many samples the per-sample at_time calls (~2-6 us each) are cheaper than reading
# Ruckig's profiles out (~3-13 us for 1-6 DOF, ruckig 0.19) and the compiled evaluation
_VECTOR_MIN_SAMPLES = 8


def _sample_trajectory(traj, times: np.ndarray, dofs: int):
    """A Ruckig ``Trajectory`` sampled at ``times`` (K,) [s]: (positions, velocities,
    accelerations), each (K, dofs).

    Ruckig's ``at_time`` for one section without brake or acceleration pre-phases, in one
    compiled pass (:func:`_eval_profiles`): the phase of each time is the upper bound in the
    cumulative phase durations, and the state is the same cubic ``p + t (v + t (a/2 + t j/6))``
    from the phase start (bit-identical to the per-sample calls it replaces, 1000 per
    trajectory; tested). Anything
    else (short moves, several sections, pre-phases, times at or past the end) goes through
    ``at_time``.
    """
    k = len(times)
    pos, vel, acc = np.empty((k, dofs)), np.empty((k, dofs)), np.empty((k, dofs))
    late = times >= traj.duration
    if k < _VECTOR_MIN_SAMPLES:
        late[:] = True  # short move: reading the profiles out of Ruckig costs more than the calls
        sections = None
    else:
        sections = traj.profiles
    if sections is None:
        pass
    elif len(sections) != 1:
        late[:] = True
    elif not late.all():
        # Ruckig's profiles read out in one pass into one flat list, one array built from it (a
        # nested list per field cost ~4x as much; an attribute read is a copy out of Ruckig):
        # per DOF its 7 phase durations, then the phase start states p, v, a (7 each, then the
        # profile's end state) and jerks (7, then 0)
        flat = []
        for pr in sections[0]:
            if pr.brake.duration > 0 or pr.accel.duration > 0:
                late[:] = True
                break
            flat += pr.t
            flat += pr.p[:7]
            flat.append(pr.pf)
            flat += pr.v[:7]
            flat.append(pr.vf)
            flat += pr.a[:7]
            flat.append(pr.af)
            flat += pr.j[:7]
            flat.append(0.0)
        else:
            _eval_profiles(np.ascontiguousarray(times, float), late, np.array(flat, float).reshape(dofs, 39),
                           pos, vel, acc)
    for m in np.flatnonzero(late):
        pos[m], vel[m], acc[m] = traj.at_time(float(times[m]))
    return pos, vel, acc


@njit(cache=True, nogil=True)
def _eval_profiles(times, late, prof, pos, vel, acc):
    """:func:`_sample_trajectory`'s states at ``times`` (K,) where not ``late`` (K,), written to
    ``pos``/``vel``/``acc`` (K, dofs), from ``prof`` (dofs, 39): per degree of freedom its 7 phase
    durations, then the phase start states p, v, a (8 each: 7 phases, then the profile's end
    state) and jerks (8, the last 0). The phase of a time is the upper bound of the time in the
    cumulative phase durations (summed in order, as ``np.cumsum``), and the state the cubic
    from that phase's start, in numpy's (and Ruckig's) order of operations."""
    dofs = prof.shape[0]
    t_sum = np.empty((dofs, 7))
    for d in range(dofs):
        acc_t = 0.0
        for i in range(7):
            acc_t += prof[d, i]
            t_sum[d, i] = acc_t
    for m in range(times.shape[0]):
        if late[m]:
            continue
        tt = times[m]
        for d in range(dofs):
            i = 0
            while i < 7 and t_sum[d, i] <= tt:
                i += 1
            t = tt - (t_sum[d, i - 1] if i > 0 else 0.0)
            p0, v0, a0, j = prof[d, 7 + i], prof[d, 15 + i], prof[d, 23 + i], prof[d, 31 + i]
            pos[m, d] = p0 + t * (v0 + t * (a0 / 2 + t * j / 6))
            vel[m, d] = v0 + t * (a0 + t * j / 2)
            acc[m, d] = a0 + t * j


@functools.lru_cache(maxsize=16)
def _position_limits(limits: JointLimits) -> tuple[np.ndarray, np.ndarray]:
    """``limits``' lower and upper positions as arrays (6,), built once per limits object (the
    planner checks ~10 joint vectors a trajectory against the same limits)."""
    lo, hi = np.asarray(limits.lower, float), np.asarray(limits.upper, float)
    lo.flags.writeable = hi.flags.writeable = False
    return lo, hi


def _check_in_limits(q: np.ndarray, limits: JointLimits, what: str) -> None:
    lo, hi = _position_limits(limits)
    bad = np.flatnonzero((q < lo - POSITION_SLACK) | (q > hi + POSITION_SLACK))
    if bad.size:
        j = int(bad[0])
        raise TrajectoryLimitViolation(
            f"{what}: joint_{j + 1} = {q[j]:.6f} rad outside [{lo[j]:.6f}, {hi[j]:.6f}] rad",
            joint=j + 1, limit="position", value=float(q[j]), time=0.0, index=0, segment=what,
        )  # fmt: skip


def plan_joint_move(q_start, q_goal, limits: JointLimits, dt: float, speed_override: float = 1.0,
                    name: str = "move") -> JointTrajectory:  # fmt: skip
    """Time-synchronised, jerk-limited rest-to-rest joint move (Ruckig), checked.

    Parameters
    ----------
    q_start, q_goal : array-like, shape (6,)
        URDF joints [rad], inside the position limits.
    limits : JointLimits
        Hard limits; planned at ``limits.scaled(speed_override)``.
    dt : float
        Controller cycle [s].
    speed_override : float
        0 < s <= 1.
    name : str
        Segment name.

    Returns
    -------
    JointTrajectory
        Samples at k * dt from ``q_start`` to exactly ``q_goal``, one segment ``name``.

    Raises
    ------
    InvalidJoints, TrajectoryLimitViolation, TrajectoryGenerationFailed
    """
    q0 = _as_joints(q_start, "q_start").reshape(6)
    q1 = _as_joints(q_goal, "q_goal").reshape(6)
    _check_in_limits(q0, limits, f"{name} start")
    _check_in_limits(q1, limits, f"{name} goal")
    lim = limits.scaled(speed_override)
    pos, vel, acc = _ruckig_samples(q0, q1, lim.velocity, lim.acceleration, lim.jerk, dt, name)
    traj = JointTrajectory(dt=dt, positions=pos, velocities=vel, accelerations=acc, segments=[(name, 0, len(pos))])
    check_trajectory(traj, limits)
    return traj


def _rotvec_to_matrices(axis: np.ndarray, angles: np.ndarray) -> np.ndarray:
    """Rodrigues for a unit ``axis`` (3,) and ``angles`` (K,) -> (K, 3, 3)."""
    kx = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    s, c = np.sin(angles)[:, None, None], np.cos(angles)[:, None, None]
    return np.eye(3) + s * kx + (1.0 - c) * (kx @ kx)


def _rotation_log(r: np.ndarray) -> np.ndarray:
    """Rotation vector (3,) [rad] of a rotation matrix (3, 3) (angle in [0, pi])."""
    w = 0.5 * np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    sin_t = float(np.linalg.norm(w))
    cos_t = max(-1.0, min(1.0, (float(np.trace(r)) - 1.0) / 2.0))
    theta = math.atan2(sin_t, cos_t)
    if theta < 1e-12:
        return w
    if math.pi - theta > 1e-6:
        return w * (theta / sin_t)
    # Near pi the skew part vanishes; (R + I) / 2 ~ a a^T gives the axis, w its sign.
    b = 0.5 * (r + np.eye(3))
    i = int(np.argmax(np.diag(b)))
    a = b[:, i] / math.sqrt(max(b[i, i], 1e-300))
    a /= np.linalg.norm(a)
    if float(a @ w) < 0.0:
        a = -a
    return a * theta


def _fd_derivatives(q: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Central-difference velocity/acceleration of samples that start and end at rest."""
    v = np.zeros_like(q)
    a = np.zeros_like(q)
    if len(q) > 2:
        v[1:-1] = (q[2:] - q[:-2]) / (2.0 * dt)
        a[1:-1] = (q[2:] - 2.0 * q[1:-1] + q[:-2]) / (dt * dt)
    return v, a


def _segment_geometry(start: np.ndarray, goal: np.ndarray):
    """(p0, dp, length, r0, axis, angle) of the straight-line/one-axis-rotation segment: one
    compiled pass (:func:`_geometry_kernel`, :func:`_segment_geometry_py`'s operations)."""
    p0, dp, r0, axis = np.empty(3), np.empty(3), np.empty((3, 3)), np.empty(3)
    length, angle = _geometry_kernel(np.ascontiguousarray(start, float), np.ascontiguousarray(goal, float),
                                     float(MIN_ANGLE), p0, dp, r0, axis)
    return p0, dp, length, r0, axis, angle


@njit(cache=True, nogil=True)
def _geometry_kernel(start, goal, min_angle, p0, dp, r0, axis):
    """:func:`_segment_geometry_py` into ``p0``, ``dp``, ``r0``, ``axis``; returns (length,
    angle). The same operations in the same order, the products and norms through ``np.dot``
    (the BLAS numpy calls: the same bits, ``tests/test_trajectory.py``), ``_rotation_log``'s
    three cases included."""
    for i in range(3):
        p0[i] = start[i, 3]
        dp[i] = goal[i, 3] - start[i, 3]
        for j in range(3):
            r0[i, j] = start[i, j]
    length = np.sqrt(np.dot(dp, dp))
    r = np.dot(np.ascontiguousarray(r0.T), np.ascontiguousarray(goal[:3, :3]))
    w = np.empty(3)
    w[0], w[1], w[2] = 0.5 * (r[2, 1] - r[1, 2]), 0.5 * (r[0, 2] - r[2, 0]), 0.5 * (r[1, 0] - r[0, 1])
    sin_t = np.sqrt(np.dot(w, w))
    cos_t = max(-1.0, min(1.0, (np.trace(r) - 1.0) / 2.0))
    theta = math.atan2(sin_t, cos_t)
    if theta < 1e-12:
        rv = w
    elif math.pi - theta > 1e-6:
        rv = w * (theta / sin_t)
    else:
        b = 0.5 * (r + np.eye(3))
        k = 0
        for m in range(1, 3):
            if b[m, m] > b[k, k]:
                k = m
        a = b[:, k] / math.sqrt(max(b[k, k], 1e-300))
        a = a / np.sqrt(np.dot(a, a))
        if np.dot(a, w) < 0.0:
            a = -a
        rv = a * theta
    angle = np.sqrt(np.dot(rv, rv))
    for i in range(3):
        axis[i] = rv[i] / angle if angle >= min_angle else 0.0
    return length, angle


def _segment_geometry_py(start: np.ndarray, goal: np.ndarray):
    """:func:`_segment_geometry` in numpy (its definition, kept for the test)."""
    p0, r0 = start[:3, 3], start[:3, :3]
    dp = goal[:3, 3] - p0
    length = float(np.linalg.norm(dp))
    rv = _rotation_log(r0.T @ goal[:3, :3])
    angle = float(np.linalg.norm(rv))
    axis = rv / angle if angle >= MIN_ANGLE else np.zeros(3)
    return p0, dp, length, r0, axis, angle


def _segment_poses(geom, u: np.ndarray) -> np.ndarray:
    """TCP poses (K, 4, 4) at path parameters u (K,) in [0, 1]."""
    p0, dp, _, r0, axis, angle = geom
    tcp = np.zeros((len(u), 4, 4))
    tcp[:, :3, :3] = r0 @ _rotvec_to_matrices(axis, u * angle) if angle >= MIN_ANGLE else r0
    tcp[:, :3, 3] = p0 + u[:, None] * dp
    tcp[:, 3, 3] = 1.0
    return tcp


@njit(cache=True, nogil=True)
def _flange_poses_kernel(p0, dp, r0, axis, angle, rotate, u, flange2tcp, out):
    """:func:`_segment_poses` at ``u`` (K,), each pose then ``@ flange2tcp`` (4, 4), into ``out``
    (K, 4, 4): the same operations in the same order (Rodrigues ``I + sin K + (1 - cos) K^2``,
    ``r0 @ R``, ``p0 + u dp``). The two products are one ``np.dot`` each over all the poses
    side by side (``r0 @ [R_1 ... R_K]``, then the stacked poses ``@ flange2tcp``): the BLAS
    numpy's ``@`` calls, each output entry the same 3- or 4-term sum, so the same bits
    (``tests/test_trajectory.py``), without a call per pose."""
    n = u.shape[0]
    tcp = np.zeros((4 * n, 4))
    if rotate:
        kx = np.zeros((3, 3))
        kx[0, 1], kx[0, 2] = -axis[2], axis[1]
        kx[1, 0], kx[1, 2] = axis[2], -axis[0]
        kx[2, 0], kx[2, 1] = -axis[1], axis[0]
        kk = np.dot(kx, kx)
        rots = np.empty((3, 3 * n))
        for k in range(n):
            a = u[k] * angle
            sn, cs = np.sin(a), np.cos(a)
            for i in range(3):
                for j in range(3):
                    rots[i, 3 * k + j] = ((1.0 if i == j else 0.0) + sn * kx[i, j]) + (1.0 - cs) * kk[i, j]
        turned = np.dot(r0, rots)
        for k in range(n):
            for i in range(3):
                for j in range(3):
                    tcp[4 * k + i, j] = turned[i, 3 * k + j]
    else:
        for k in range(n):
            for i in range(3):
                for j in range(3):
                    tcp[4 * k + i, j] = r0[i, j]
    for k in range(n):
        for i in range(3):
            tcp[4 * k + i, 3] = p0[i] + u[k] * dp[i]
        tcp[4 * k + 3, 3] = 1.0
    out[:, :, :] = np.dot(tcp, flange2tcp).reshape(n, 4, 4)


def _segment_flange_poses(geom, u: np.ndarray, flange2tcp: np.ndarray) -> np.ndarray:
    """Flange poses (K, 4, 4) at path parameters u (K,): ``_segment_poses(geom, u) @ flange2tcp``
    in one compiled pass (:func:`_flange_poses_kernel`)."""
    p0, dp, _, r0, axis, angle = geom
    out = np.empty((len(u), 4, 4))
    _flange_poses_kernel(np.ascontiguousarray(p0, float), np.ascontiguousarray(dp, float),
                         np.ascontiguousarray(r0, float), np.ascontiguousarray(axis, float), float(angle),
                         bool(angle >= MIN_ANGLE), np.ascontiguousarray(u, float),
                         np.ascontiguousarray(flange2tcp, float), out)
    return out


def plan_cartesian_segment(kin: Kinematics, q_start, goal_tcp2base: np.ndarray, tcp2flange: np.ndarray,
                           limits: JointLimits, cartesian: CartesianLimits, dt: float,
                           speed_override: float = 1.0, name: str = "line",
                           info: dict | None = None) -> JointTrajectory:  # fmt: skip
    """Straight-line TCP motion from ``FK(q_start)`` to ``goal_tcp2base``, rest to rest.

    The TCP position moves along the segment and the orientation turns about one fixed axis
    (``R(u) = R0 @ exp(u * log(R0^T R1))``), both by the same path parameter u in [0, 1] whose
    time law is a 1-DOF Ruckig profile with ``vmax_u = min(v / L, w / theta)`` (likewise for
    acceleration and jerk, Cartesian limits x override^k). Each sample is inverted with IK on the
    start configuration's arm branch. If the joints would exceed a velocity/acceleration/jerk
    limit, u's limits are time-scaled down (up to ``cartesian.retries`` times).

    Parameters
    ----------
    kin : Kinematics
    q_start : array-like, shape (6,)
        Joints [rad] at the segment start.
    goal_tcp2base : ndarray, shape (4, 4)
        TCP goal pose in ``base`` [m].
    tcp2flange : ndarray, shape (4, 4)
        Tool.
    limits, cartesian, dt, speed_override, name
        Joint limits (hard), Cartesian limits, cycle [s], override, segment name.
    info : dict, optional
        Filled with ``scale``: the time scaling the segment was planned at (1.0 = the Cartesian
        limits themselves; below 1 it was slowed down near a singularity or a joint limit).

    Returns
    -------
    JointTrajectory
        One segment ``name``; velocities/accelerations by central differences.

    Raises
    ------
    CartesianPathInfeasible
        A sample has no IK solution on the branch within the limits, or the joints exceed their
        limits even after the slow-downs.
    """
    q0 = _as_joints(q_start, "q_start").reshape(6)
    _check_in_limits(q0, limits, f"{name} start")
    goal = _check_pose(goal_tcp2base, "goal_tcp2base")
    tool = _check_pose(tcp2flange, "tcp2flange")
    geom = _segment_geometry(kin.tcp2base(q0, tool), goal)
    return _segment_along(kin, q0, geom, tool, limits, cartesian, dt, speed_override, name, info)


def _segment_along(kin: Kinematics, q0: np.ndarray, geom, tool: np.ndarray, limits: JointLimits,
                   cartesian: CartesianLimits, dt: float, speed_override: float, name: str,
                   info: dict | None, split: int | None = None) -> JointTrajectory:  # fmt: skip
    """:func:`plan_cartesian_segment` from checked start joints ``q0`` (6,) [rad] and the
    segment's ``_segment_geometry(tcp2base(q0), goal)`` ``geom``, for a caller that has computed
    it already (the rotation ranking: the same FK and geometry, computed once).

    A segment slowed below ``cartesian.split_below`` x its Cartesian speed (a wrist crossing
    near q5 = 0 turns J4 and J6 by up to 180 deg within a few millimetres of the line) is also
    planned in three rest-to-rest pieces on the same line, only the middle one (where the joints
    outran their limits at full speed, ``cartesian.split_pad`` of the segment either side) slowed
    (:func:`_split_segment`); the shorter of the two is returned. Session 15: a 10 cm lift
    crossing the wrist singularity took 23.9 s uniformly slowed (49 s of a pick's physics)."""
    own = {}
    traj = _segment_uniform(kin, q0, geom, tool, limits, cartesian, dt, speed_override, name, own)
    depth = cartesian.split_depth if split is None else split
    if depth > 0 and own["scale"] < cartesian.split_below:
        pieces = _split_segment(kin, q0, geom, tool, limits, cartesian, dt, speed_override, name, own["q_full"],
                                depth - 1)
        if pieces is not None and len(pieces[0].positions) < len(traj.positions):
            traj, own["scale"] = pieces
    if info is not None:
        info["scale"] = own["scale"]
    return traj


def _split_segment(kin: Kinematics, q0: np.ndarray, geom, tool: np.ndarray, limits: JointLimits,
                   cartesian: CartesianLimits, dt: float, speed_override: float, name: str,
                   q_full: np.ndarray, depth: int):  # fmt: skip
    """The segment ``geom`` from ``q0`` as three rest-to-rest straight pieces of the same line,
    cut around the samples where the joints outran their velocity limit (by more than
    ``cartesian.slowdown_margin``) at the unslowed speed (``q_full``, (K, 6) [rad] at k * dt),
    widened by ``cartesian.split_pad`` of the segment either side; each piece is planned (and
    slowed) on its own. Returns (trajectory, lowest piece scale), or None when the fast samples
    span the whole segment or a piece cannot be planned."""
    vel = np.abs(np.diff(q_full, axis=0)) / dt / np.asarray(limits.velocity)
    fast = np.flatnonzero(vel.max(axis=1) > cartesian.slowdown_margin)
    if len(fast) == 0:
        return None
    # the samples' path parameters of the unslowed profile: u is monotonic, so the IK path's
    # sample k sits at the k-th u of that profile
    u_full = _segment_u_profile(geom, cartesian, dt, speed_override, 1.0, name)
    lo = max(0.0, float(u_full[fast[0]]) - cartesian.split_pad)
    hi = min(1.0, float(u_full[min(fast[-1] + 1, len(u_full) - 1)]) + cartesian.split_pad)
    if lo <= 0.0 and hi >= 1.0:
        return None
    cuts = [u for u in (lo, hi) if 0.0 < u < 1.0]
    ends = _segment_poses(geom, np.array(cuts + [1.0]))
    parts, q, scale = [], q0, 1.0
    try:
        for end in ends:
            start = kin.tcp2base(q, tool)
            info = {}
            part = _segment_along(kin, q, _segment_geometry(start, end), tool, limits, cartesian, dt,
                                  speed_override, name, info, depth)
            parts.append(part)
            scale = min(scale, info["scale"])
            q = part.positions[-1]
    except CartesianPathInfeasible:
        return None
    whole = concatenate(parts)
    return JointTrajectory(dt=dt, positions=whole.positions, velocities=whole.velocities,
                           accelerations=whole.accelerations, segments=[(name, 0, len(whole.positions))]), scale


def _segment_u_profile(geom, cartesian: CartesianLimits, dt: float, speed_override: float, scale: float,
                       name: str) -> np.ndarray:
    """The path parameter u (K,) of a segment's rest-to-rest Ruckig profile at ``scale`` x its
    Cartesian limits (x the override's powers), sampled at k * dt."""
    _, _, length, _, _, angle = geom
    s, c = check_speed_override(speed_override), cartesian

    def u_limit(lin: float, ang: float) -> float:
        cands = []
        if length >= MIN_LENGTH:
            cands.append(lin / length)
        if angle >= MIN_ANGLE:
            cands.append(ang / angle)
        return min(cands)

    base_v = u_limit(c.max_speed, c.max_angular_speed) * s
    base_a = u_limit(c.max_acceleration, c.max_angular_acceleration) * s * s
    base_j = u_limit(c.max_jerk, c.max_angular_jerk) * s**3
    try:
        u, _, _ = _ruckig_samples([0.0], [1.0], [base_v * scale], [base_a * scale**2], [base_j * scale**3], dt, name)
    except TrajectoryGenerationFailed as e:
        raise CartesianPathInfeasible(f"segment {name!r}: {e.message}", segment=name) from e
    return u[:, 0]


def _segment_uniform(kin: Kinematics, q0: np.ndarray, geom, tool: np.ndarray, limits: JointLimits,
                     cartesian: CartesianLimits, dt: float, speed_override: float, name: str,
                     info: dict) -> JointTrajectory:  # fmt: skip
    """The segment with one time scaling over its whole length (the scale in ``info["scale"]``,
    the unslowed attempt's joints in ``info["q_full"]``)."""
    flange2tcp = np.linalg.inv(tool)
    _, _, length, _, _, angle = geom
    if length < MIN_LENGTH and angle < MIN_ANGLE:
        z = np.zeros((1, 6))
        info["scale"], info["q_full"] = 1.0, q0[None].copy()
        return JointTrajectory(dt=dt, positions=q0[None].copy(), velocities=z, accelerations=z.copy(), segments=[(name, 0, 1)])
    c = cartesian
    branch = kin.branch(q0)[:2]
    scale = 1.0
    ratios = {}
    for _attempt in range(c.retries + 1):
        u = _segment_u_profile(geom, c, dt, speed_override, scale, name)
        try:
            q = kin.ik_path(_segment_flange_poses(geom, u, flange2tcp), q0, branch)
        except UnreachablePose as e:
            raise CartesianPathInfeasible(
                f"segment {name!r}: {e.message}", segment=name, **{k: v for k, v in e.detail.items()}
            ) from e
        if np.abs(q[0] - q0).max() > 1e-6:
            raise CartesianPathInfeasible(f"segment {name!r}: IK does not continue from q_start (singular start)", segment=name)
        q[0] = q0
        if _attempt == 0:
            info["q_full"] = q
        ratios = limit_ratios(q, dt, limits)
        if all(r <= 1.0 for r in ratios.values()):
            info["scale"] = scale
            v, a = _fd_derivatives(q, dt)
            return JointTrajectory(dt=dt, positions=q, velocities=v, accelerations=a, segments=[(name, 0, len(q))])
        m = c.slowdown_margin
        rv, ra, rj = (max(ratios[k], 1e-12) for k in ("velocity", "acceleration", "jerk"))
        scale *= min(m / rv, math.sqrt(m / ra), (m / rj) ** (1.0 / 3.0), 1.0)
        if scale < MIN_SLOWDOWN:
            break  # a (near-)singular crossing: no sensible speed follows this line
    worst = max(ratios, key=ratios.get)
    raise CartesianPathInfeasible(
        f"segment {name!r}: joint {worst} {ratios[worst]:.2f}x its limit even at {scale:.3g}x the Cartesian "
        f"speed (singularity on the path?)",
        segment=name, limit=worst, ratio=ratios[worst], scale=scale,
    )  # fmt: skip


def _hold(q: np.ndarray, dt: float, duration: float, name: str) -> JointTrajectory:
    n = max(int(math.ceil(duration / dt - 1e-9)), 0) + 1
    z = np.zeros((n, 6))
    return JointTrajectory(dt=dt, positions=np.repeat(q[None], n, 0), velocities=z, accelerations=z.copy(), segments=[(name, 0, n)])


def concatenate(parts: list[JointTrajectory], gripper_events: list[GripperEvent] | None = None) -> JointTrajectory:
    """Chain rest-to-rest trajectories: each part's first sample is the previous part's last
    (kept once). Segment indices are shifted; the shared sample starts the later segment.

    Raises
    ------
    InvalidJoints
        Parts do not join (> 1e-9 rad) or have different dt.
    """
    if not parts:
        raise InvalidJoints("nothing to concatenate")
    dt = parts[0].dt
    pos, vel, acc, segs = [parts[0].positions], [parts[0].velocities], [parts[0].accelerations], []
    offset = 0
    for i, part in enumerate(parts):
        if abs(part.dt - dt) > 1e-12:
            raise InvalidJoints("parts have different dt")
        if i > 0:
            prev_last = pos[-1][-1]
            if np.abs(part.positions[0] - prev_last).max() > 1e-9:
                raise InvalidJoints(f"part {i} does not start where part {i - 1} ends")
            pos.append(part.positions[1:])
            vel.append(part.velocities[1:])
            acc.append(part.accelerations[1:])
        n = len(part.positions)
        for name, _, _ in part.segments:
            segs.append([name, offset, offset + n - 1])
        offset += n - 1
    segs[-1][2] = offset + 1
    return JointTrajectory(dt=dt, positions=np.concatenate(pos), velocities=np.concatenate(vel),
                           accelerations=np.concatenate(acc), segments=[tuple(s) for s in segs],
                           gripper_events=list(gripper_events or []))  # fmt: skip


def _horizontal_axis(tcp2base: np.ndarray, which: str) -> np.ndarray | None:
    """Unit horizontal axis through the TCP: the base-xy projection of the TCP's ``which`` axis
    ("x" or "y"), or None if that axis is too close to vertical to define one."""
    a = tcp2base[:3, 0 if which == "x" else 1].copy()
    a[2] = 0.0
    n = float(np.linalg.norm(a))
    return a / n if n > 0.3 else None


def _rank_rotations(kin: Kinematics, q_start: np.ndarray, rotations: list, tool: np.ndarray,
                    limits: JointLimits, samples: int = 17) -> list:  # fmt: skip
    """Order the candidate rotation goals by how fast the arm can follow them.

    All candidates turn by the same angle under the same limits, so they differ only in the
    joint motion they need: each is sampled coarsely with IK; unreachable ones are dropped and
    the rest sorted by the peak joint speed per unit path parameter relative to v_max (the
    slow-down a fine plan would need), then by total joint travel.

    Returns ``(candidate, goal, geometry)`` triples, best first (the geometry from
    ``q_start``'s FK, for the segment's plan).
    """
    flange2tcp = np.linalg.inv(tool)
    start = kin.tcp2base(q_start, tool)
    u = np.linspace(0.0, 1.0, samples)
    vmax = np.asarray(limits.velocity)
    ranked = []
    for order, (cand, goal) in enumerate(rotations):
        geom = _segment_geometry(start, goal)
        try:
            q = kin.ik_path(_segment_flange_poses(geom, u, flange2tcp), q_start)
        except UnreachablePose:
            continue
        dq = np.abs(np.diff(q, axis=0)) / vmax
        ranked.append((round(float(dq.max()) * (samples - 1), 3), float(dq.sum()), order, cand, goal, geom))
    ranked.sort(key=lambda r: r[:3])
    return [(r[3], r[4], r[5]) for r in ranked]


def plan_grasp_motion(grasp_tcp2base: np.ndarray, q_start, tcp2flange: np.ndarray, *, kin: Kinematics,
                      config: MotionConfig, limits: JointLimits | None = None,
                      dt: float | None = None, speed_override: float | None = None,
                      return_joints=None, accept=None) -> JointTrajectory:  # fmt: skip
    """Plan the whole grasp: start -> pre-grasp -> approach -> close -> lift -> 90 deg turn -> return.

    Segments (named in ``JointTrajectory.segments``):

    - ``to_pregrasp``: joint move to the pre-grasp pose, the grasp pose backed off by
      ``grasp.pregrasp_distance`` along -approach (TCP -z);
    - ``approach``: straight line to the grasp pose;
    - ``grasp``: rest for ``grasp.gripper_close_dwell`` s, ``GripperEvent("close")`` at its start;
    - ``lift``: straight line ``grasp.lift_distance`` up along base +z, orientation fixed;
    - ``rotate``: ``grasp.post_rotation_angle`` about a horizontal axis through the TCP (paper
      sec. 4.2), TCP position fixed. Candidates (``grasp.post_rotation_candidates``): the
      horizontal projection of the TCP x or y axis, either sense, ranked by a coarse IK sampling
      (peak joint speed, then joint travel) and planned best first (one sense often drives the
      wrist through q5 = 0 or a joint limit, another does not);
    - ``return``: joint move to ``return_joints`` (default: ``q_start``, or ``grasp.place_joints``
      with ``return_to: place``).

    The pre-grasp IK solutions are tried nearest ``q_start`` first, and on each branch the
    rotation candidates in their rank; the first whole trajectory whose Cartesian segments
    (approach, lift, rotate) run at the Cartesian limits unslowed and that ``accept`` passes wins.
    A candidate slowed down near a singularity (a wrist-limited approach, lift or turn can take a
    minute) is kept aside, and the remaining branches and senses are planned too; then the
    shortest accepted trajectory of all wins (an unslowed one included).

    Parameters
    ----------
    grasp_tcp2base : ndarray, shape (4, 4)
        Grasp pose of the TCP in ``base`` [m]; TCP z = approach direction (palm -> object).
    q_start : array-like, shape (6,)
        Current (home) joints [rad], URDF convention.
    tcp2flange : ndarray, shape (4, 4)
        Tool (the gripper configuration's TCP in the flange frame).
    kin, config, limits : optional
        Defaults from ``config/robot.yaml`` and ``config/motion.yaml``.
    dt, speed_override : float, optional
        Override ``config.dt`` (0.008 / 0.004 s) and ``config.speed_override``.
    return_joints : array-like, shape (6,), optional
    accept : callable, optional
        ``accept(traj) -> None | dict``: a check of each whole candidate trajectory (e.g. the
        arm-path collision check, :mod:`cell.physics.pathcheck`); a dict rejects it with that
        description and the next rotation sense, then the next arm branch, is tried. All
        rejected: ``CartesianPathInfeasible`` with the descriptions in ``rejected``.

    Returns
    -------
    JointTrajectory
        Checked with :func:`check_trajectory`; starts at ``q_start`` and ends at rest.

    Raises
    ------
    InvalidPose, InvalidJoints
        Malformed or NaN inputs.
    UnreachablePose
        The grasp or pre-grasp pose has no IK solution in the limits (raised before any
        trajectory is planned).
    CartesianPathInfeasible
        No arm configuration can follow approach, lift and rotation.
    """
    cfg = config
    limits = limits or joint_limits_from(kin.robot, cfg)
    dt = float(dt if dt is not None else cfg.dt)
    s = check_speed_override(speed_override if speed_override is not None else cfg.speed_override)
    g = cfg.grasp
    q0 = _as_joints(q_start, "q_start").reshape(6)
    _check_in_limits(q0, limits, "start")
    grasp = _check_pose(grasp_tcp2base, "grasp_tcp2base")
    tool = _check_pose(tcp2flange, "tcp2flange")
    if return_joints is not None:
        q_ret = _as_joints(return_joints, "return_joints").reshape(6)
    elif g.return_to == "place":
        q_ret = np.asarray(g.place_joints, dtype=float)
    else:
        q_ret = q0.copy()
    _check_in_limits(q_ret, limits, "return")

    # Reachability first: no trajectory is planned for a pose the arm cannot take.
    try:
        kin.ik_tcp(grasp, tool, q0)
    except UnreachablePose as e:
        raise UnreachablePose(f"grasp pose unreachable: {e.message}", waypoint="grasp", **e.detail) from e
    pre = grasp.copy()
    pre[:3, 3] -= g.pregrasp_distance * grasp[:3, 2]
    try:
        pre_solutions = kin.ik_tcp(pre, tool, q0)
    except UnreachablePose as e:
        raise UnreachablePose(f"pre-grasp pose unreachable: {e.message}", waypoint="pregrasp", **e.detail) from e
    lift = grasp.copy()
    lift[2, 3] += g.lift_distance
    rotations = []
    for cand in g.post_rotation_candidates:
        axis = _horizontal_axis(lift, cand[1])
        if axis is None:
            continue
        sign = 1.0 if cand[0] == "+" else -1.0
        t = lift.copy()
        t[:3, :3] = _rotvec_to_matrices(axis, np.array([sign * g.post_rotation_angle]))[0] @ lift[:3, :3]
        rotations.append((cand, t))

    cart = cfg.cartesian
    reasons, rejected = [], []
    events0 = [GripperEvent(0, "open")] if g.gripper_open_at_start else []

    def whole(q_pre, approach, lift_seg, rot_seg):
        to_pre = plan_joint_move(q0, q_pre, limits, dt, s, "to_pregrasp")
        hold = _hold(approach.positions[-1], dt, g.gripper_close_dwell, "grasp")
        back = plan_joint_move(rot_seg.positions[-1], q_ret, limits, dt, s, "return")
        parts = [to_pre, approach, hold, lift_seg, rot_seg, back]
        close_at = sum(len(p.positions) - 1 for p in parts[:2])
        events = events0 + [GripperEvent(close_at, "close")]
        traj = concatenate(parts)
        if g.release_at_place and g.return_to == "place" and return_joints is None:
            events.append(GripperEvent(len(traj.positions) - 1, "open"))
        traj = JointTrajectory(dt=traj.dt, positions=traj.positions, velocities=traj.velocities,
                               accelerations=traj.accelerations, segments=traj.segments, gripper_events=events)  # fmt: skip
        check_trajectory(traj, limits, cfg.check_tolerance)
        return traj

    slowed = []  # (duration, order, trajectory, branch, rotation): planned, slowed, not yet checked

    def check(traj, q_pre, cand):
        hit = None if accept is None else accept(traj)
        if hit is not None:
            rejected.append({"branch": list(kin.branch(q_pre)), "rotation": cand, **hit})
        return hit is None

    def fastest_slowed(bound: float):
        """The shortest slowed candidate under ``bound`` [s] that ``accept`` passes (checked
        shortest first), or None; the checked ones are used up."""
        slowed.sort(key=lambda c: c[:2])
        while slowed and slowed[0][0] < bound:
            _, _, traj, q_pre, cand = slowed.pop(0)
            if check(traj, q_pre, cand):
                return traj
        return None

    for q_pre in pre_solutions:
        try:
            info_a, info_l = {}, {}
            approach = plan_cartesian_segment(kin, q_pre, grasp, tool, limits, cart, dt, s, "approach", info_a)
            lift_seg = plan_cartesian_segment(kin, approach.positions[-1], lift, tool, limits, cart, dt, s, "lift",
                                              info_l)
            planned, last = False, None
            q_lift = lift_seg.positions[-1]
            _check_in_limits(q_lift, limits, "rotate start")
            for cand, _, geom in _rank_rotations(kin, q_lift, rotations, tool, limits):
                info_r = {}
                try:
                    rot_seg = _segment_along(kin, q_lift, geom, tool, limits, cart, dt, s, "rotate", info_r)
                except CartesianPathInfeasible as e:
                    last = CartesianPathInfeasible(f"rotation {cand}: {e.message}", **e.detail)
                    continue
                planned = True
                traj = whole(q_pre, approach, lift_seg, rot_seg)
                if min(info_a["scale"], info_l["scale"], info_r["scale"]) < 1.0:
                    slowed.append((traj.duration, len(slowed), traj, q_pre, cand))
                    continue
                if check(traj, q_pre, cand):
                    # an earlier slowed candidate may still be shorter (a shorter joint move)
                    return fastest_slowed(traj.duration) or traj
            if not planned:
                raise last or CartesianPathInfeasible("no horizontal rotation axis through the TCP")
        except CartesianPathInfeasible as e:
            reasons.append(f"branch {kin.branch(q_pre)}: {e.message}")
            continue
    best = fastest_slowed(math.inf)
    if best is not None:
        return best
    if rejected:
        raise CartesianPathInfeasible(
            f"every planned trajectory was rejected ({len(rejected)} branch x rotation candidates)",
            reasons=reasons, rejected=rejected)
    raise CartesianPathInfeasible(
        "no arm configuration follows approach, lift and rotation: " + "; ".join(reasons), reasons=reasons
    )


def _warm_up() -> None:
    """Compile (or load from numba's on-disk cache) the kernels with the argument types the
    module passes, at import: no job compiles."""
    _scan_differences(np.zeros((2, 6)), 0.008, np.ones((3, 6)), 0.0, np.zeros(3))
    _flange_poses_kernel(np.zeros(3), np.zeros(3), np.eye(3), np.zeros(3), 0.0, False, np.zeros(2), np.eye(4),
                         np.empty((2, 4, 4)))
    _geometry_kernel(np.eye(4), np.eye(4), 1e-9, np.empty(3), np.empty(3), np.empty((3, 3)), np.empty(3))
    for dofs in (1, 6):  # the Cartesian segments' path parameter and the joint moves
        z = np.zeros((2, dofs))
        _eval_profiles(np.zeros(2), np.zeros(2, np.bool_), np.ones((dofs, 39)), z, z.copy(), z.copy())


_warm_up()

__all__ = [
    "CartesianLimits",
    "GraspMotionConfig",
    "JointLimits",
    "MotionConfig",
    "check_trajectory",
    "concatenate",
    "joint_limits_from",
    "limit_ratios",
    "load_motion_config",
    "plan_cartesian_segment",
    "plan_grasp_motion",
    "plan_joint_move",
]
