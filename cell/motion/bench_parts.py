"""Measurement pieces behind ``cell bench motion`` (the driver area's ``cell/bench/motion.py``
calls these and prints/writes the numbers). Each returns a plain dict measured in one run."""

from __future__ import annotations

import math
import time

import numpy as np
from cell.config import CELL_YAML
from cell.configs import load_all


def _stats_us(ns: list[int]) -> dict:
    a = np.asarray(ns, dtype=float) / 1e3
    return {"median_us": float(np.median(a)), "p99_us": float(np.percentile(a, 99)), "max_us": float(a.max())}


def bench_ik(n: int = 10_000, seed: int = 0) -> dict:
    """Time :meth:`Kinematics.ik` (all roots, nearest-turn, sorted) on ``n`` random in-limit poses.

    Returns
    -------
    dict
        median_us, p99_us, max_us per call; also ``nearest_median_us`` for
        :meth:`Kinematics.ik_nearest` on its branch (the per-cycle call of Cartesian segments),
        ``mean_solutions`` and ``n``.
    """
    from .kinematics import Kinematics

    kin = Kinematics(load_all(CELL_YAML).robot)
    rng = np.random.default_rng(seed)
    q = rng.uniform(kin.lower, kin.upper, size=(n, 6))
    poses = kin.flange2base_batch(q)
    for i in range(min(n, 200)):  # warm-up
        kin.ik(poses[i], q[i])
    ns, ns_near, count = [], [], 0
    clock = time.perf_counter_ns
    for i in range(n):
        t, r = poses[i], q[i]
        t0 = clock()
        s = kin.ik(t, r)
        ns.append(clock() - t0)
        count += len(s)
        br = kin.branch(r)[:2]
        t0 = clock()
        kin.ik_nearest(t, r, br)
        ns_near.append(clock() - t0)
    out = _stats_us(ns)
    out["nearest_median_us"] = float(np.median(ns_near) / 1e3)
    out["mean_solutions"] = count / n
    out["n"] = n
    return out


def random_grasp_poses(n: int, seed: int = 0) -> np.ndarray:
    """``n`` table-top grasp poses tcp2base (n, 4, 4): TCP in x 0.35..0.55, y -0.2..0.2,
    z -0.25..-0.10 m (base frame), approach within 20 deg of straight down, random yaw."""
    rng = np.random.default_rng(seed)
    out = np.zeros((n, 4, 4))
    for i in range(n):
        yaw = rng.uniform(-math.pi / 2, math.pi / 2)
        tilt = rng.uniform(0.0, math.radians(20.0))
        tilt_dir = rng.uniform(0.0, 2 * math.pi)
        cz, sz = math.cos(yaw), math.sin(yaw)
        rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1.0]])
        k = np.array([math.cos(tilt_dir), math.sin(tilt_dir), 0.0])
        kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
        rt = np.eye(3) + math.sin(tilt) * kx + (1 - math.cos(tilt)) * kx @ kx
        out[i, :3, :3] = rt @ rz @ np.diag([1.0, -1.0, -1.0])
        out[i, :3, 3] = [rng.uniform(0.35, 0.55), rng.uniform(-0.2, 0.2), rng.uniform(-0.25, -0.10)]
        out[i, 3, 3] = 1.0
    return out


def bench_trajectory(n: int = 20, seed: int = 0, dt: float | None = None, tcp2flange: np.ndarray | None = None) -> dict:
    """Time :func:`plan_grasp_motion` (including its :func:`check_trajectory`) on ``n`` random
    table-top grasps from the home joints, with a TCP 0.15 m along the flange z unless
    ``tcp2flange`` is given.

    Returns
    -------
    dict
        median_ms, p90_ms, p99_ms, max_ms over planned grasps; ``check_median_ms`` (check_trajectory
        alone), ``median_motion_s`` (trajectory duration), ``n_planned``, ``n_failed`` (named
        errors, by code in ``failures``), ``n``.
    """
    from cell.errors import CellError

    from .kinematics import Kinematics
    from .trajectory import check_trajectory, joint_limits_from, plan_grasp_motion

    kin = Kinematics(load_all(CELL_YAML).robot)
    cfg = load_all(CELL_YAML).motion
    limits = joint_limits_from(kin.robot, cfg)
    tool = np.eye(4) if tcp2flange is None else np.asarray(tcp2flange, float)
    if tcp2flange is None:
        tool[2, 3] = 0.15
    home = np.asarray(cfg.home_joints)
    poses = random_grasp_poses(n, seed)
    try:  # warm-up: imports (ruckig) and caches
        plan_grasp_motion(poses[0], home, tool, kin=kin, config=cfg, limits=limits, dt=dt)
    except CellError:
        pass
    ms, check_ms, motion_s, failures = [], [], [], {}
    for t in poses:
        t0 = time.perf_counter()
        try:
            traj = plan_grasp_motion(t, home, tool, kin=kin, config=cfg, limits=limits, dt=dt)
        except CellError as e:
            failures[e.code] = failures.get(e.code, 0) + 1
            continue
        ms.append((time.perf_counter() - t0) * 1e3)
        t1 = time.perf_counter()
        check_trajectory(traj, limits)
        check_ms.append((time.perf_counter() - t1) * 1e3)
        motion_s.append(traj.duration)
    out = {"n": n, "n_planned": len(ms), "n_failed": n - len(ms), "failures": failures}
    if ms:
        out.update(
            median_ms=float(np.median(ms)),
            p90_ms=float(np.percentile(ms, 90)),
            p99_ms=float(np.percentile(ms, 99)),
            max_ms=float(np.max(ms)),
            check_median_ms=float(np.median(check_ms)),
            median_motion_s=float(np.median(motion_s)),
        )
    return out
