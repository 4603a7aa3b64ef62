"""Geometric symmetries of an object model, and pose errors measured modulo them.

A localiser cannot tell apart two poses of a part that differ by a symmetry of its shape (a box
turned 180°, a clamp flipped), so pose errors are taken as the smallest over the symmetric
equivalents of the ground truth. Only *discrete* symmetries are searched: 2-, 3-, 4- and 6-fold
rotations about the object frame's axes through the bounding-box centre (CAD parts are modelled
on their symmetry axes) and about the principal axes through the centroid.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np

from ..transforms import rotation_from_rotvec


def discrete_symmetries(model, tolerance_m: float = 0.0005, samples: int = 3000, seed: int = 0) -> list[np.ndarray]:
    """Rotations (4, 4) of the object frame that map the model's surface onto itself, identity first.

    A candidate counts when the mean distance of the rotated surface samples to the surface
    exceeds that of an unrotated independent sample by less than ``tolerance_m``.
    """
    out = [np.eye(4)]
    for t, excess in _rotation_excess(model, samples, seed):
        if excess < tolerance_m and not any(np.allclose(t, s, atol=1e-6) for s in out):
            out.append(t)
    return out


_EXCESS_CACHE: dict[tuple, list[tuple[np.ndarray, float]]] = {}
_EXCESS_CACHE_SIZE = 64  # parts of a cell; each entry is a few kB
_REVOLUTE_CACHE_VERSION = 1  # bump when near_revolute_axis's fit changes, so old cache files are ignored


def _turn_about(centre: np.ndarray, rotvec: np.ndarray) -> np.ndarray:
    """The turn (4, 4) by the rotation vector ``rotvec`` (3,) [rad] about an axis through
    ``centre`` (3,) [m]."""
    r = rotation_from_rotvec(rotvec)
    t = np.eye(4)
    t[:3, :3] = r
    t[:3, 3] = centre - r @ centre
    return t


def _scan_axes(model, samples: int, seed: int):
    """What the symmetry scans share: ``samples`` surface samples (N, 3) [m] drawn from ``seed``,
    their mean distance to the model's surface samples [m], and the candidate axes as
    ``(centre (3,), unit axis (3,))``: the object frame's axes through the bounding-box centre,
    then the principal axes through the samples' centroid."""
    import trimesh

    rng = np.random.default_rng(seed)
    pts = np.asarray(trimesh.sample.sample_surface(model.mesh, samples, seed=int(rng.integers(1 << 31)))[0])
    base = float(model.kdtree.query(pts)[0].mean())
    centroid = pts.mean(axis=0)
    _, _, pca = np.linalg.svd(pts - centroid, full_matrices=False)
    bbox_centre = model.mesh.bounds.mean(axis=0)
    return pts, base, [(bbox_centre, e) for e in np.eye(3)] + [(centroid, e) for e in pca]


def _rotation_excess(model, samples: int, seed: int) -> list[tuple[np.ndarray, float]]:
    """Every candidate turn (4, 4) with its mean-distance excess [m], in search order.

    The scan (~90 nearest-neighbour queries of ``samples`` points) does not depend on the
    tolerance, and a part's template asks twice (symmetries, then near twins), so it is kept per
    (mesh, surface samples, ``samples``, ``seed``): a second template of the same part is free.
    """
    key = (_model_digest(model).hexdigest(), int(samples), int(seed))
    hit = _EXCESS_CACHE.get(key)
    if hit is not None:
        return hit
    pts, base, axes = _scan_axes(model, samples, seed)
    tree = model.kdtree
    found = []
    for centre, a in axes:
        # the 2-, 3-, 4- and 6-fold turns repeat angles (180 deg four times, 120 deg twice): each
        # distinct turn k/n in lowest terms is scanned once and listed at every place it occurs
        scanned: dict[tuple[int, int], tuple[np.ndarray, float]] = {}
        for n in (2, 3, 4, 6):
            for k in range(1, n):
                g = math.gcd(k, n)
                turn = (k // g, n // g)
                if turn not in scanned:
                    t = _turn_about(centre, a * 2 * np.pi * turn[0] / turn[1])
                    q = (pts - centre) @ t[:3, :3].T + centre
                    scanned[turn] = (t, float(tree.query(q)[0].mean()) - base)
                found.append(scanned[turn])
    if len(_EXCESS_CACHE) >= _EXCESS_CACHE_SIZE:
        _EXCESS_CACHE.pop(next(iter(_EXCESS_CACHE)))
    _EXCESS_CACHE[key] = found
    return found


def pose_error(est_object2camera: np.ndarray, gt_object2camera: np.ndarray, symmetries: list[np.ndarray],
               centre: np.ndarray) -> tuple[float, float]:
    """(translation error [m] of the object's ``centre``, rotation error [rad]) modulo symmetries."""
    best = None
    for s in symmetries:
        g = gt_object2camera @ s
        d = est_object2camera[:3, :3].T @ g[:3, :3]
        ang = float(np.arccos(np.clip((np.trace(d) - 1) / 2, -1.0, 1.0)))
        te = float(np.linalg.norm((est_object2camera[:3, :3] @ centre + est_object2camera[:3, 3])
                                  - (g[:3, :3] @ centre + g[:3, 3])))
        if best is None or ang < best[1]:
            best = (te, ang)
    return best


def equivalent_turns(model, tolerance_m: float, max_deviation_m: float, quantile: float) -> list[np.ndarray]:
    """The turns (4, 4) that give the same part for the robot, identity first: those of
    :func:`discrete_symmetries` within ``tolerance_m`` (mean distance) whose ``quantile`` of the
    model's points, turned, lies within ``max_deviation_m`` of the surface. With the values of
    ``config/cell.yaml`` ``grasp.symmetric`` these are the equivalents the plan stage may swap a
    localised pose for (:func:`cell.grasp.variants.planning_symmetries`): a near-cuboid box and its
    180° twin (pudding box: 0.6 mm mean, 4.1 mm at the 98 % quantile), never a mug with its handle
    turned away."""
    out = []
    for s in discrete_symmetries(model, tolerance_m=tolerance_m):
        d = model.kdtree.query(np.asarray(model.points) @ s[:3, :3].T + s[:3, 3])[0]
        if float(np.quantile(d, quantile)) <= max_deviation_m:
            out.append(s)
    return out


def revolute_turns(model, tolerance_m: float, max_deviation_m: float, quantile: float, test_turns_deg,
                   step_deg: float, samples: int = 3000, seed: int = 0) -> list[np.ndarray]:
    """A fully revolute part's continuous symmetry, sampled: the turns (4, 4) about its axis by every
    multiple of ``step_deg`` (identity left out, nearest first: +step, -step, +2 step, ...), or []
    when the part has no such axis (session 17).

    The axis is one of those :func:`discrete_symmetries` scans (the object frame's axes through the
    bounding-box centre, the principal axes through the centroid) about which every turn of
    ``test_turns_deg`` (angles no 2-, 3-, 4- or 6-fold scan lists, e.g. 25 deg) meets
    :func:`equivalent_turns`' tests: the turned surface samples' mean distance to the surface
    exceeds the unturned one's by less than ``tolerance_m``, and ``quantile`` of the model's
    points, turned, lie within ``max_deviation_m`` of it. A can passes; a mug (its handle), a box
    and a hexagonal nut (their turns are discrete) do not. Of several axes that pass (a sphere),
    the one with the smallest worst excess. Its turn about the axis cannot be seen by a camera nor
    felt by the gripper, so the plan stage may choose it
    (:func:`cell.grasp.variants.plan_variant`'s reach fallback)."""
    pts, base, axes = _scan_axes(model, samples, seed)
    tree = model.kdtree
    ref = np.asarray(model.points, float)

    def turn(c, a, deg):
        return _turn_about(c, a * np.radians(deg))

    best = None
    for c, a in axes:
        worst = 0.0
        for deg in test_turns_deg:
            t = turn(c, a, float(deg))
            excess = float(tree.query(pts @ t[:3, :3].T + t[:3, 3])[0].mean()) - base
            dev = float(np.quantile(tree.query(ref @ t[:3, :3].T + t[:3, 3])[0], quantile))
            if excess >= tolerance_m or dev > max_deviation_m:
                worst = None
                break
            worst = max(worst, excess)
        if worst is not None and (best is None or worst < best[0]):
            best = (worst, c, a)
    if best is None:
        return []
    _, c, a = best
    n = int(round(360.0 / step_deg))
    out = []
    for k in range(1, n // 2 + 1):
        out.append(turn(c, a, k * step_deg))
        if 2 * k != n:
            out.append(turn(c, a, -k * step_deg))
    return out


def refined_equivalent_turns(model, tolerance_m: float, max_deviation_m: float, quantile: float,
                             start_tolerance_m: float, iterations: int, distinct_m: float,
                             samples: int = 3000, seed: int = 0, icp_samples: int = 1000,
                             compose_rounds: int = 0) -> list[np.ndarray]:
    """:func:`equivalent_turns` and, after them, the equivalents the axis scan misses because the
    part's near-symmetry turns about an axis a little off the scanned ones (session 16).

    The scan of :func:`discrete_symmetries` turns about the frame's axes through the bounding-box
    centre and about the principal axes through the centroid, by exact angles. A scanned part's
    near-symmetry may lie about another axis: the YCB wood block turned end over end maps onto
    itself within 1.3-1.9 mm mean distance (98 % of its points within 2.4-4.1 mm) about an axis
    ~17 mm off its box centre, while the scanned 180° turns miss by 3.1 and 4.4 mm. Each scanned
    turn whose mean-distance excess is at least ``tolerance_m`` but below ``start_tolerance_m`` is
    therefore refined by at most ``iterations`` steps of point-to-point ICP of ``icp_samples`` of
    the turned surface samples onto the model's points (the turn as the start; it stops when a step
    moves the turn by less than 1 µm), and kept when it then meets the same tests as
    :func:`equivalent_turns` (excess below ``tolerance_m``, ``quantile`` of the model's points,
    turned, within ``max_deviation_m`` of the surface) and lies more than ``distinct_m`` (mean
    distance of the turned model points) from every turn already kept, the identity included.
    So the result begins with :func:`equivalent_turns`' list, unchanged; ``iterations`` 0 gives
    that list alone.

    ``compose_rounds`` > 0 (session 21): the list is then closed under composition, up to that
    many rounds: each product ``a @ b`` of two kept turns that lies more than ``distinct_m`` from
    every kept turn is refined the same way and kept when it meets the same tests. The tests are
    tolerances, so the scanned and refined turns need not form a group: the foam brick's 92.8° turn
    about its long axis and its refined end-over-end turn are equivalents, their product, refined,
    passes the same tests (0.7 mm excess, 9.1-9.8 mm at the 98 % quantile) but was not in the list,
    and "the same answer modulo the equivalents" was not transitive (tuning seed 1094: an answer
    one equivalent from a right detection, two from the truth, counted wrong). Appended after the
    others, so the list still begins with the plan stage's."""
    import trimesh

    out = equivalent_turns(model, tolerance_m, max_deviation_m, quantile)
    if iterations <= 0:
        return out
    rng = np.random.default_rng(seed)
    pts = np.asarray(trimesh.sample.sample_surface(model.mesh, samples, seed=int(rng.integers(1 << 31)))[0])
    tree = model.kdtree
    ref = np.asarray(model.points, float)
    base = float(tree.query(pts)[0].mean())
    seen: set[int] = set()
    for t0, excess in _rotation_excess(model, samples, seed):
        # the scan lists a turn at every place it occurs (180° four times): each is refined once
        if not tolerance_m <= excess < start_tolerance_m or id(t0) in seen:
            continue
        seen.add(id(t0))
        t = _self_icp(t0, pts[:icp_samples], ref, tree, iterations)
        q = pts @ t[:3, :3].T + t[:3, 3]
        if float(tree.query(q)[0].mean()) - base >= tolerance_m:
            continue
        d = tree.query(ref @ t[:3, :3].T + t[:3, 3])[0]
        if float(np.quantile(d, quantile)) > max_deviation_m:
            continue
        turned = ref @ t[:3, :3].T + t[:3, 3]
        if all(float(np.linalg.norm(turned - (ref @ k[:3, :3].T + k[:3, 3]), axis=1).mean()) > distinct_m for k in out):
            out.append(t)
    for _ in range(compose_rounds):
        added = 0
        for a in list(out):
            for b in list(out):
                p = a @ b
                if any(float(np.linalg.norm(ref @ (p[:3, :3] - k[:3, :3]).T + (p[:3, 3] - k[:3, 3]), axis=1).mean())
                       <= distinct_m for k in out):
                    continue
                t = _self_icp(p, pts[:icp_samples], ref, tree, iterations)
                q = pts @ t[:3, :3].T + t[:3, 3]
                if float(tree.query(q)[0].mean()) - base >= tolerance_m:
                    continue
                if float(np.quantile(tree.query(ref @ t[:3, :3].T + t[:3, 3])[0], quantile)) > max_deviation_m:
                    continue
                if all(float(np.linalg.norm(ref @ (t[:3, :3] - k[:3, :3]).T + (t[:3, 3] - k[:3, 3]), axis=1).mean())
                       > distinct_m for k in out):
                    out.append(t)
                    added += 1
        if not added:
            break
    return out


def _self_icp(t0: np.ndarray, pts: np.ndarray, ref: np.ndarray, tree, iterations: int) -> np.ndarray:
    """``t0`` (4, 4) refined by point-to-point ICP of ``pts`` turned by it onto the points
    ``ref`` (their ``tree``): each step the nearest neighbours, then the best rigid fit (Kabsch)."""
    t = np.array(t0, float)
    for _ in range(iterations):
        nn = ref[tree.query(pts @ t[:3, :3].T + t[:3, 3])[1]]
        cp, cn = pts.mean(axis=0), nn.mean(axis=0)
        u, _, vt = np.linalg.svd((pts - cp).T @ (nn - cn))
        r = vt.T @ u.T
        if np.linalg.det(r) < 0:
            vt[-1] *= -1
            r = vt.T @ u.T
        step = np.eye(4)
        step[:3, :3], step[:3, 3] = r, cn - r @ cp
        moved = float(np.abs(step - t).max())
        t = step
        if moved < 1e-6:
            break
    return t


def near_revolute_axis(model, turns_deg, fit_turns_deg, inlier_m: float, min_share: float, max_share: float,
                       samples: int, iterations: int, refine_starts: int, seed: int = 0,
                       cache_dir: Path | None = None) -> np.ndarray | None:
    """The axis about which ``model`` is rotationally symmetric except for a feature (a mug's
    body without its handle), as the turns (4, 4) of the object frame about it by ``turns_deg``;
    None when the part has no such axis.

    The axis (a direction and a point) is fitted, from each of the object frame's axes through
    the bounding-box centre and the principal axes through the centroid, by Nelder-Mead on the
    share of the model's points that, turned by every one of ``turns_deg``, lie within
    ``inlier_m`` of the surface (the worst turn counts). A feature off the axis (the handle)
    moves the centroid and the principal axes off the body's axis, hence the fit. The axis is
    kept when its worst-turn share is at least ``min_share`` (most of the surface is revolute)
    and the worst-turn share within ``3 * inlier_m`` is below ``max_share`` (a feature stands off
    the body: not a fully revolute part, a can, whose turns cannot be told apart and are not
    searched). The fit uses ``samples`` model points, the turns ``fit_turns_deg`` and at most
    ``iterations`` simplex steps on each of the ``refine_starts`` starts nearest a revolute axis
    (mean clipped distance of the turned points); the result is kept per model in memory and,
    with ``cache_dir``, on disk as ``<cache_dir>/<sha1 of the model's points, mesh and every
    parameter>.npz`` (the fit costs ~3 s CPU: a service start finds it there, as the collision
    area's spheres and the physics' hulls).
    """
    import json

    pts_all = np.asarray(model.points, float)
    h = _model_digest(model)
    params = {"v": _REVOLUTE_CACHE_VERSION, "turns": [float(t) for t in turns_deg],
              "fit_turns": [float(t) for t in fit_turns_deg], "inlier": float(inlier_m), "min": float(min_share),
              "max": float(max_share), "samples": int(samples), "iterations": int(iterations),
              "starts": int(refine_starts), "seed": int(seed)}
    h.update(json.dumps(params, sort_keys=True).encode())
    key = ("revolute", h.hexdigest())
    if key in _EXCESS_CACHE:
        return _EXCESS_CACHE[key]
    f = None if cache_dir is None else Path(cache_dir) / f"revolute-{h.hexdigest()}.npz"
    if f is not None and f.is_file():
        try:
            z = np.load(f, allow_pickle=False)
            out = np.asarray(z["turns"], float) if bool(z["found"]) else None
            _remember(key, out, tuple(float(v) for v in z["shares"]))
            return out
        except Exception:  # a truncated or foreign file: fit again and overwrite it
            pass
    out, shares = _fit_revolute_axis(model, pts_all, turns_deg, fit_turns_deg, inlier_m, min_share, max_share,
                                     samples, iterations, refine_starts, seed)
    _remember(key, out, shares)
    if f is not None:
        f.parent.mkdir(parents=True, exist_ok=True)
        tmp = f.parent / f"{f.stem}.{os.getpid()}.tmp.npz"  # one per process: two services may start at once
        np.savez(tmp, found=out is not None, turns=np.zeros((0, 4, 4)) if out is None else out,
                 shares=np.asarray(shares, float))
        tmp.replace(f)
    return out


def _model_digest(model):
    """sha1 of a model's points and, when it has one, its mesh (vertices, faces): the key of the
    per-model results kept in memory and on disk."""
    import hashlib

    h = hashlib.sha1(np.ascontiguousarray(model.points, np.float64).tobytes())
    mesh = getattr(model, "mesh", None)
    if mesh is not None:
        h.update(np.ascontiguousarray(mesh.vertices, np.float64).tobytes())
        h.update(np.ascontiguousarray(mesh.faces, np.int64).tobytes())
    return h


def _remember(key: tuple, out, shares: tuple[float, float]) -> None:
    if len(_EXCESS_CACHE) >= _EXCESS_CACHE_SIZE:
        _EXCESS_CACHE.pop(next(iter(_EXCESS_CACHE)))
    _EXCESS_CACHE[key] = out
    _EXCESS_CACHE[key + ("share",)] = shares


def _fit_revolute_axis(model, pts_all, turns_deg, fit_turns_deg, inlier_m, min_share, max_share, samples,
                       iterations, refine_starts, seed) -> tuple[np.ndarray | None, tuple[float, float]]:
    """:func:`near_revolute_axis`'s fit, uncached: ``(turns (K, 4, 4) or None, (share within
    inlier_m, share within 3 inlier_m))``."""
    from scipy.optimize import minimize

    rng = np.random.default_rng(seed)
    pts = pts_all[rng.permutation(len(pts_all))[:samples]]
    angles = np.radians(np.asarray(turns_deg, float))
    fit_angles = np.radians(np.asarray(fit_turns_deg, float))
    centroid = pts.mean(axis=0)
    _, _, pca = np.linalg.svd(pts - centroid, full_matrices=False)
    box = (pts_all.min(axis=0) + pts_all.max(axis=0)) / 2

    def frame_of(a):
        a = a / np.linalg.norm(a)
        u = np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0])
        u /= np.linalg.norm(u)
        return u, np.cross(a, u)

    def axis_of(x, c0, a0, u, v):
        a = a0 + x[0] * u + x[1] * v
        return c0 + x[2] * u + x[3] * v, a / np.linalg.norm(a)

    def dist(q):
        # only distances up to 3 inlier bands matter (the cost clips there, the shares count
        # within it): farther ones come back inf, the same results at a cheaper search
        return np.asarray(model.query(q, distance_upper_bound=3 * inlier_m)[0], float)

    def share(c, a, band):
        worst = 1.0
        for ang in angles:
            r = rotation_from_rotvec(a * ang)
            worst = min(worst, float((dist((pts - c) @ r.T + c) <= band).mean()))
        return worst

    def cost_of(c0, a0, u, v):
        # a smooth objective for the simplex: the mean distance of the turned points, clipped at
        # a few inlier bands (the feature's points do not pull the axis)
        def cost(x):
            c, a = axis_of(x, c0, a0, u, v)
            tot = 0.0
            for ang in fit_angles:
                r = rotation_from_rotvec(a * ang)
                tot += float(np.minimum(dist((pts - c) @ r.T + c), 3 * inlier_m).mean())
            return tot
        return cost

    starts = []
    for c0, a0 in [(box, e) for e in np.eye(3)] + [(centroid, e) for e in pca]:
        u, v = frame_of(a0)
        cost = cost_of(c0, a0, u, v)
        starts.append((cost(np.zeros(4)), c0, a0, u, v, cost))
    # only the starts nearest a revolute axis are refined
    starts.sort(key=lambda t: t[0])
    best = (-1.0, None, None)
    for _, c0, a0, u, v, cost in starts[:refine_starts]:
        # the simplex: tilts of the direction by ~0.1 rad, shifts of the point by 5 mm
        simplex = np.vstack([np.zeros(4), np.diag([0.1, 0.1, 0.005, 0.005])])
        x = minimize(cost, np.zeros(4), method="Nelder-Mead",
                     options={"initial_simplex": simplex, "xatol": 1e-4, "fatol": 1e-6, "maxiter": iterations}).x
        c, a = axis_of(x, c0, a0, u, v)
        s = share(c, a, inlier_m)
        if s > best[0]:
            best = (s, c, a)
    s, c, a = best
    wide = share(c, a, 3 * inlier_m)
    out = None
    if s >= min_share and wide < max_share:
        out = []
        for ang in angles:
            r = rotation_from_rotvec(a * ang)
            t = np.eye(4)
            t[:3, :3] = r
            t[:3, 3] = c - r @ c
            out.append(t)
        out = np.asarray(out)
    return out, (float(s), float(wide))
