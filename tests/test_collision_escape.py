"""Escape vectors (paper Eq. 10-12) on hand-computable cases, against coal's exact GJK/EPA on
convex ones, the concave case where a convex-hull (EPA-style) answer is wrong, and bad inputs."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
from numba import njit
import pytest

from cell.collision import (EmptySphereSet, InvalidPose, ObjectSphereIndex, SphereSet, decompose_box, escape_vector,
                            exact_clearance, grid_signed_distance, minkowski_difference,
                            minkowski_sphere_pair)
from cell.collision.minkowski import Floor
from cell.collision.spheres import check_pose
from cell.config import CELL_YAML
from cell.configs import load_all


@pytest.fixture(scope="module")
def cfg():
    return replace(load_all(CELL_YAML).collision.escape, margin=0.0)


def test_minkowski_pair_eq11():
    """Eq. 11: centre difference, radius sum."""
    c, r = minkowski_sphere_pair(np.array([1.0, 2, 3]), 0.5, np.array([0.5, 0, 1]), 0.25)
    np.testing.assert_allclose(c, [0.5, 2, 2])
    assert r == pytest.approx(0.75)


def test_sphere_inside_sphere(cfg):
    """A 10 mm ball 10 mm off the centre of a 50 mm ball escapes along +x by 50 mm."""
    obj = SphereSet(np.zeros((1, 3)), np.array([0.05]))
    grip = SphereSet(np.array([[0.01, 0, 0]]), np.array([0.01]))
    e = escape_vector(obj, grip, cfg)
    assert e.colliding
    np.testing.assert_allclose(e.vector, [0.05, 0, 0], atol=cfg.grid_step * 1.01)
    assert exact_clearance(ObjectSphereIndex(obj, cfg.object_cell), grip.translated(e.vector)) == np.inf


def test_free_gripper_has_zero_escape(cfg):
    obj = SphereSet(np.zeros((1, 3)), np.array([0.01]))
    grip = SphereSet(np.array([[0.05, 0, 0]]), np.array([0.01]))
    e = escape_vector(obj, grip, cfg)
    assert not e.colliding and e.length == 0.0


def test_floor_blocks_the_downward_escape(cfg):
    """A floor just below the gripper: the straight-down escape is no longer allowed."""
    obj = SphereSet(np.zeros((1, 3)), np.array([0.02]))
    grip = SphereSet(np.array([[0.0, 0, -0.005]]), np.array([0.005]))
    free = escape_vector(obj, grip, cfg)
    assert free.vector[2] < 0
    floor = Floor(np.array([0, 0, 1.0]), -0.012, 0.0)
    e = escape_vector(obj, grip, cfg, floor=floor)
    assert (grip.centers[:, 2] + e.vector[2] - grip.radii).min() >= -0.012 - 1e-9
    assert e.length > free.length
    assert exact_clearance(ObjectSphereIndex(obj, cfg.object_cell), grip.translated(e.vector)) == np.inf


def _brute_force_escape(obj: SphereSet, grip: SphereSet, step: float, radius: float):
    """Eq. 10-12 without pruning or hierarchy: every |A|·|B| ball, every grid point."""
    cs, rs = minkowski_sphere_pair(obj.centers[:, None], obj.radii[:, None], grip.centers[None], grip.radii[None])
    union = SphereSet(cs.reshape(-1, 3), rs.ravel())
    n = int(radius / step)
    ax = np.arange(-n, n + 1) * step
    g = np.stack(np.meshgrid(ax, ax, ax, indexing="ij"), axis=-1).reshape(-1, 3)
    d = grid_signed_distance(g, union, load_all(CELL_YAML).collision.escape.chunk)
    free = g[d > 0]
    return free[np.argmin(np.linalg.norm(free, axis=1))]


def test_matches_brute_force_grid_on_random_clusters(cfg):
    """Pruned, coarse-to-fine search = full Eq. 10-12 grid, within one grid step."""
    rng = np.random.default_rng(0)
    for _ in range(3):
        obj = SphereSet(rng.normal(scale=0.006, size=(12, 3)), rng.uniform(0.003, 0.008, 12))
        grip = SphereSet(rng.normal(scale=0.004, size=(5, 3)) + [0.004, 0, 0], rng.uniform(0.002, 0.005, 5))
        e = escape_vector(obj, grip, cfg)
        bf = _brute_force_escape(obj, grip, 0.001, 0.03)
        assert e.length == pytest.approx(np.linalg.norm(bf), abs=cfg.grid_step * 1.01)
        assert exact_clearance(ObjectSphereIndex(obj, cfg.object_cell), grip.translated(e.vector)) == np.inf


def test_zero_penetration_after_escape(cfg):
    """After the escape step no sphere pair of the full (unpruned) union overlaps."""
    rng = np.random.default_rng(1)
    box = decompose_box([0.04, 0.03, 0.02], 0.0015, 0.0015)
    for _ in range(5):
        grip = decompose_box([0.01, 0.02, 0.03], 0.0015, 0.0015).translated(rng.uniform(-0.012, 0.012, 3))
        e = escape_vector(box, grip, cfg)
        moved = grip.translated(e.vector)
        cs, rs = minkowski_sphere_pair(box.centers[:, None], box.radii[:, None], moved.centers[None], moved.radii[None])
        assert (np.linalg.norm(cs, axis=2) - rs).min() >= 0.0


def _coal_box_sphere_depth(size, center):
    """coal's exact GJK/EPA signed distance between a box at the origin and a unit-free point
    sphere; returns (penetration depth [m], separating normal)."""
    import coal  # a project dependency (pyproject): must be present, never skipped
    b = coal.Box(*size)
    s = coal.Sphere(1e-6)
    t1, t2 = coal.Transform3s(), coal.Transform3s()
    t2.setTranslation(np.asarray(center, float))
    req, res = coal.DistanceRequest(), coal.DistanceResult()
    d = coal.distance(b, t1, s, t2, req, res)
    return -d, np.asarray(res.normal, float)


def test_box_cross_check_with_coal(cfg):
    """Convex case: a 10 mm ball inside a box. Exact answer from coal's EPA (box vs point, plus
    the ball radius plus the decomposition's protrusion); the sphere method agrees within one
    grid step, direction included."""
    prot = 0.0003
    size = (0.06, 0.04, 0.03)
    box = decompose_box(size, prot, 0.002)
    r = 0.005
    rng = np.random.default_rng(2)
    for _ in range(4):
        c = rng.uniform(-0.5, 0.5, 3) * np.array(size) * 0.6
        depth, normal = _coal_box_sphere_depth(size, c)
        exact = (depth + r + prot) * (-normal if normal @ c < 0 else normal)
        # coal's normal points from the box towards the sphere's exit side; orient it outward.
        axis = np.argmin(np.array(size) / 2 - np.abs(c))
        outward = np.zeros(3)
        outward[axis] = np.sign(c[axis])
        exact = (depth + r + prot) * outward
        e = escape_vector(box, SphereSet(c[None], np.array([r])), cfg)
        assert np.linalg.norm(e.vector - exact) <= cfg.grid_step * 1.5, (e.vector, exact)
        assert abs(e.length - np.linalg.norm(exact)) <= cfg.grid_step * 1.01


def test_deep_penetration_in_concave_cup_goes_into_the_cavity(cfg):
    """A finger-tip ball pushed 4 mm into the bottom of a cup: the true shortest way out is up
    into the cavity (≈ 4 mm + protrusion). EPA on the convex shape (coal, the cup's hull box)
    sends it out through the bottom, 10 mm the wrong way."""
    coal = __import__("coal")
    p = 0.0005
    wall = 0.006
    parts = [decompose_box([0.06, 0.06, wall], p, 0.002, center=(0, 0, wall / 2))]
    for sx, sy, cx, cy in [(wall, 0.06, 0.027, 0), (wall, 0.06, -0.027, 0), (0.06, wall, 0, 0.027), (0.06, wall, 0, -0.027)]:
        parts.append(decompose_box([sx, sy, 0.04], p, 0.002, center=(cx, cy, 0.02)))
    cup = SphereSet.concatenate(parts)
    tip = SphereSet(np.array([[0.0, 0.0, wall]]), np.array([0.004]))
    e = escape_vector(cup, tip, cfg)
    assert e.vector[2] > 0, "must leave into the cavity"
    assert e.length == pytest.approx(0.004 + p, abs=cfg.grid_step * 1.01)
    hull = coal.Box(0.06, 0.06, 0.04)
    th, ts = coal.Transform3s(), coal.Transform3s()
    th.setTranslation(np.array([0, 0, 0.02]))
    ts.setTranslation(np.array([0, 0, wall]))
    res = coal.DistanceResult()
    d = coal.distance(hull, th, coal.Sphere(0.004), ts, coal.DistanceRequest(), res)
    assert -d == pytest.approx(0.010, abs=1e-6)          # hull penetration: 6 mm floor + 4 mm ball
    assert abs(np.asarray(res.normal) @ [0, 0, 1]) > 0.99  # ... straight through the bottom
    assert -d > 1.5 * e.length


def test_pruning_keeps_few_pairs(cfg):
    """Only pairs that can matter are built (a fraction of |A|·|B|)."""
    a = decompose_box([0.1, 0.1, 0.1], 0.0015, 0.003)
    b = decompose_box([0.01, 0.01, 0.05], 0.0015, 0.003).translated([0.05, 0, 0])
    u = minkowski_difference(ObjectSphereIndex(a, cfg.object_cell), b, search_radius=0.0)
    assert 0 < len(u) < 0.5 * len(a) * len(b)


def test_pruned_union_is_the_brute_force_pair_list(cfg):
    """The compiled pair scan (object grids per radius class) returns exactly the Eq. 10-11 balls
    of the pairs with ``|c_A - c_B| < r_A + r_B + margin + R``: same set of (centre, radius,
    gripper index) as the full |A|x|B| list, for mixed radii (a few 40 mm interior spheres among
    mm ones, several classes), search radii 0-30 mm, and a buffer that must grow."""
    rng = np.random.default_rng(11)
    seen_empty = seen_big = 0
    for trial in range(40):
        n, m = int(rng.integers(20, 400)), int(rng.integers(1, 120))
        ra = rng.uniform(0.0008, 0.004, n)
        ra[: int(rng.integers(0, 4))] = rng.uniform(0.02, 0.04)
        a = SphereSet(rng.uniform(-0.05, 0.05, (n, 3)), ra)
        b = SphereSet(rng.uniform(-0.03, 0.03, (m, 3)) + rng.uniform(-0.08, 0.08, 3), rng.uniform(0.001, 0.008, m))
        idx = ObjectSphereIndex(a, cfg.object_cell)
        idx._cap = 8  # force the overflow-and-rerun path
        for radius, margin in ((0.0, 0.0), (0.016, 0.0005), (0.03, 0.002)):
            u = minkowski_difference(idx, b, search_radius=radius, margin=margin)
            c, r = minkowski_sphere_pair(a.centers[:, None, :], a.radii[:, None], b.centers[None], b.radii[None])
            d = np.linalg.norm(c, axis=2)
            hit = d < r + margin + radius
            if not hit.any():
                assert u is None
                seen_empty += 1
                continue
            want = np.column_stack([c[hit], r[hit] + margin, np.nonzero(hit)[1]])
            got = np.column_stack([u.centers, u.radii, u.labels])
            # near-boundary pairs may round either way (a squared against a rooted distance)
            margin_ok = np.abs(d - (r + margin + radius)) > 1e-12
            assert len(got) == len(want) or not margin_ok.all()
            key = lambda x: x[np.lexsort(np.round(x, 12).T[::-1])]
            if len(got) == len(want):
                np.testing.assert_allclose(key(got), key(want), rtol=0, atol=1e-15)
            seen_big += len(got) > 1000
    assert seen_empty > 0 and seen_big > 0


def test_empty_sphere_sets_raise():
    with pytest.raises(EmptySphereSet, match="no spheres"):
        SphereSet(np.zeros((0, 3)), np.zeros(0))


def test_nan_pose_raises():
    s = SphereSet(np.zeros((1, 3)), np.array([0.01]))
    bad = np.eye(4)
    bad[0, 3] = np.nan
    with pytest.raises(InvalidPose, match="finite"):
        s.transformed(bad)
    with pytest.raises(InvalidPose, match="orthonormal"):
        check_pose(np.diag([2.0, 1, 1, 1]))


def test_union_membership_is_exact(cfg):
    """The lattice search's membership test (compiled grids per radius class) equals brute-force
    Eq. 12 signs, including points right at ball boundaries; with no early stop its depth is the
    exact ``max (r - |t - c|)`` = ``-d`` of Eq. 12, and a stop only cuts the scan once reached."""
    from cell.collision.minkowski import _UnionIndex

    rng = np.random.default_rng(4)
    r = rng.uniform(0.001, 0.012, 300)
    r[:5] = 0.05  # a second and third radius class
    u = SphereSet(rng.normal(scale=0.01, size=(300, 3)), r)
    pts = np.vstack([rng.normal(scale=0.015, size=(3000, 3)),
                     u.centers[:60] + np.array([1.0, 0.0, 0.0]) * u.radii[:60, None],  # on a surface
                     u.centers[60:120] + 0.999 * np.array([0.0, 0.0, 1.0]) * u.radii[60:120, None],
                     rng.uniform(0.2, 0.3, (20, 3))])
    index = _UnionIndex(u, cfg.union_cell)
    assert len(index.grids) >= 2
    bf = grid_signed_distance(pts, u, load_all(CELL_YAML).collision.escape.chunk)
    inside, depth = index.query(pts, stop=np.inf)
    want = (((pts[:, None, :] - u.centers[None]) ** 2).sum(axis=2) < u.radii[None] ** 2).any(axis=1)
    assert np.array_equal(inside, want)
    assert np.array_equal(inside[bf < 0], np.ones(int((bf < 0).sum()), bool)) and not inside[bf > 0].any()
    np.testing.assert_allclose(depth[inside], -bf[inside], atol=1e-12)
    assert np.all(depth[~inside] == -np.inf) and inside[3060:3120].all() and not inside[-20:].any()
    for stop in (0.0, 0.002):
        ins_s, dep_s = index.query(pts, stop=stop)
        assert np.array_equal(ins_s, inside)
        # stopped early: only known to be >= stop; otherwise the exact depth
        assert np.all((dep_s >= stop) | (dep_s == depth)) and np.all(dep_s <= depth + 1e-15)
        assert np.array_equal(dep_s >= stop, depth >= stop)


def test_floor_only_collision_escapes_straight_up(cfg):
    """No object contact, gripper 3 mm below the floor: the escape is the 3 mm lift (+ one step)."""
    obj = SphereSet(np.array([[0.1, 0.0, 0.0]]), np.array([0.005]))
    grip = SphereSet(np.array([[0.0, 0.0, 0.002]]), np.array([0.005]))
    floor = Floor(np.array([0, 0, 1.0]), 0.0, 0.0)
    e = escape_vector(obj, grip, cfg, floor=floor)
    assert e.colliding
    assert e.vector[2] == pytest.approx(0.003, abs=cfg.grid_step * 1.01)
    assert np.hypot(e.vector[0], e.vector[1]) <= cfg.grid_step * 1.01


def test_exact_clearance_is_the_all_pairs_minimum():
    """The compiled scan (spheres ordered by x, pruned by reach) returns what the full |A|x|B|
    pair list gives, to the bit: the deepest overlap ``|c_A - c_B| - (r_A + r_B + margin)``, or
    +inf when no pair overlaps (touching-only and far-apart sets included)."""
    from cell.collision.minkowski import ObjectSphereIndex, exact_clearance
    from cell.collision.spheres import SphereSet

    rng = np.random.default_rng(7)
    seen = {"overlap": 0, "free": 0}
    for _ in range(200):
        n, m = int(rng.integers(5, 300)), int(rng.integers(1, 80))
        a = SphereSet(rng.uniform(-0.05, 0.05, (n, 3)), rng.uniform(0.001, 0.012, n))
        b = SphereSet(rng.uniform(-0.05, 0.05, (m, 3)) + rng.uniform(-0.1, 0.1, 3), rng.uniform(0.001, 0.008, m))
        idx = ObjectSphereIndex(a, load_all(CELL_YAML).collision.escape.object_cell)
        for margin in (0.0, 0.003):
            d = np.linalg.norm(a.centers[:, None, :] - b.centers[None, :, :], axis=2)
            lim = (a.radii[:, None] + b.radii[None, :]) + margin
            hit = d < lim
            want = float((d - lim)[hit].min()) if hit.any() else float("inf")
            assert exact_clearance(idx, b, margin) == want
            seen["overlap" if hit.any() else "free"] += 1
    assert seen["overlap"] > 50 and seen["free"] > 50  # both outcomes were exercised


@njit(nogil=True)
def _min_pair_gap(xs, centers, radii, rmax, gc, gr, margin):
    """The x-ordered slab scan ``exact_clearance`` used before the grid, kept here as the
    reference: min over pairs with ``|c_i - g_j| < (r_i + s_j) + margin`` of ``|c_i - g_j| -
    ((r_i + s_j) + margin)`` (+inf if none): object spheres ``centers`` (N, 3) / ``radii`` (N,) sorted by x
    (``xs`` their x, ``rmax`` the largest radius), gripper spheres ``gc`` (M, 3) / ``gr`` (M,) [m]."""
    best = np.inf
    n = xs.shape[0]
    for j in range(gc.shape[0]):
        gx, gy, gz, sj = gc[j, 0], gc[j, 1], gc[j, 2], gr[j]
        reach = sj + rmax + margin
        i = np.searchsorted(xs, gx - reach)
        hi = gx + reach
        while i < n and xs[i] <= hi:
            dy, dz = centers[i, 1] - gy, centers[i, 2] - gz
            if abs(dy) <= reach and abs(dz) <= reach:
                dx = centers[i, 0] - gx
                d2 = dx * dx + dy * dy + dz * dz
                lim = (radii[i] + sj) + margin
                # the square test only skips pairs surely apart; the kept ones get the exact one
                if d2 <= 1.000001 * lim * lim:
                    dist = np.sqrt(d2)
                    if dist < lim and dist - lim < best:
                        best = dist - lim
            i += 1
    return best


def test_clearance_grid_scan_is_the_x_slab_scan_to_the_bit():
    """exact_clearance's grid scan (the cells within each gripper sphere's reach) and the x-ordered
    slab scan it replaced meet the same pairs with the same arithmetic: the same minimum to the
    bit, on random sets (spheres on a cell boundary and far-apart sets included), and on the
    swept subset the jaw bisection scans (its own grid)."""
    from cell.collision.minkowski import ObjectSphereIndex, _min_pair_gap_grid, clearance_grid
    from cell.collision.spheres import SphereSet

    rng = np.random.default_rng(11)
    cell = load_all(CELL_YAML).collision.escape.object_cell
    overlaps = 0
    for trial in range(300):
        n, m = int(rng.integers(1, 400)), int(rng.integers(1, 60))
        c = rng.uniform(-0.05, 0.05, (n, 3))
        if trial % 3 == 0:  # centres on exact multiples of the cell from the grid's origin
            c = np.round(c / cell) * cell
        a = SphereSet(c, rng.uniform(0.0005, 0.012, n))
        b = SphereSet(rng.uniform(-0.05, 0.05, (m, 3)) + rng.uniform(-0.08, 0.08, 3), rng.uniform(0.001, 0.008, m))
        idx = ObjectSphereIndex(a, cell)
        sub = np.flatnonzero(rng.random(n) < 0.5)
        for margin in (0.0, 0.003):
            want = _min_pair_gap(idx.xs, idx.xs_centers, idx.xs_radii, idx.rmax, b.centers, b.radii, margin)
            got = _min_pair_gap_grid(*idx.all_grid, idx.rmax, b.centers, b.radii, margin)
            assert got == want
            overlaps += want < 0
            if len(sub):
                xs_c, xs_r = idx.xs_centers[sub], idx.xs_radii[sub]
                want = _min_pair_gap(np.ascontiguousarray(xs_c[:, 0]), xs_c, xs_r, idx.rmax, b.centers, b.radii, margin)
                got = _min_pair_gap_grid(*clearance_grid(xs_c, xs_r, idx.grid_cell), idx.rmax, b.centers, b.radii,
                                         margin)
                assert got == want
    assert 100 < overlaps < 1100  # both outcomes exercised


_OFF27 = np.stack(np.meshgrid([-1, 0, 1], [-1, 0, 1], [-1, 0, 1], indexing="ij"), axis=-1).reshape(-1, 3)


def _numpy_lattice_search(union, lb, radius, step, floor, lift, union_cell):
    """The coarse-to-fine search as it ran in numpy before it was compiled (session 8), kept here
    as the reference the compiled one (_lattice_kernel) must equal to the bit."""
    from cell.collision.minkowski import _UnionIndex

    levels = max(0, int(np.floor(np.log2(max(radius / step / 4.0, 1.0)))))
    n = int(np.ceil(radius / (step * 2**levels)))
    ax = np.arange(-n, n + 1)
    ijk = np.stack(np.meshgrid(ax, ax, ax, indexing="ij"), axis=-1).reshape(-1, 3)
    uidx = _UnionIndex(union, union_cell) if union is not None else None
    normal = None if floor is None else np.asarray(floor.normal, float)
    best, best_t, n_points = np.inf, None, 0
    for level in range(levels, -1, -1):
        s_l = step * 2**level
        hd = s_l * np.sqrt(3) / 2 if level else 0.0
        ts = ijk * s_l
        nt = np.sqrt(np.einsum("ij,ij->i", ts, ts))
        keep = (nt - hd < best) & (nt - hd <= radius + 1e-12) & (nt + hd >= lb - 1e-12)
        if normal is not None:
            keep &= ts @ normal + hd >= lift
        ijk, ts, nt = ijk[keep], ts[keep], nt[keep]
        if len(ts) == 0:
            break
        n_points += len(ts)
        if uidx is None:
            inside, depth = np.zeros(len(ts), bool), np.full(len(ts), -np.inf)
        else:
            inside, depth = uidx.query(ts, stop=hd)
        free = ~inside & (nt <= radius + 1e-12) & (nt >= lb - 1e-12)
        if normal is not None:
            free &= ts @ normal >= lift
        if free.any():
            f = np.flatnonzero(free)
            k = f[np.argmin(nt[f])]
            if nt[k] < best:
                best, best_t = float(nt[k]), ts[k].copy()
        if level == 0:
            break
        surv = ijk[~(depth >= hd)]
        if len(surv) == 0:
            break
        ch = surv * 2
        lo = ch.min(axis=0) - 1
        mask = np.zeros(tuple(ch.max(axis=0) - lo + 2), bool)
        for o in _OFF27:
            q = ch - lo + o
            mask[q[:, 0], q[:, 1], q[:, 2]] = True
        ijk = np.argwhere(mask) + lo
    return best_t, n_points


def test_compiled_lattice_search_is_the_numpy_search_to_the_bit(cfg):
    """The compiled coarse-to-fine search (all levels in one call) returns the numpy search's
    lattice point exactly, ties included (a lattice has many points of equal norm: which one wins
    depends on the norms' last bits and the points' order), and evaluates the same number of
    points: on random ball clusters around the origin, one to three levels, with no floor, an
    axis-aligned one and a tilted one, and with nothing to avoid."""
    from cell.collision.minkowski import _lattice_search

    rng = np.random.default_rng(11)
    checked = found = 0
    for trial in range(40):
        nb = int(rng.integers(20, 400))
        u = SphereSet(rng.normal(scale=0.006, size=(nb, 3)), rng.uniform(0.001, 0.008, nb))
        lb = float(max((u.radii - np.linalg.norm(u.centers, axis=1)).max(), 0.0))
        radius = max(1.5 * lb, lb + 8 * cfg.grid_step) * (1.0, 1.6, 3.0)[trial % 3]
        floors = [(None, -np.inf), (Floor(np.array([0.0, 0.0, 1.0]), -0.01), float(rng.uniform(-0.02, 0.004))),
                  (Floor(np.array([0.3, -0.2, 0.93]) / np.linalg.norm([0.3, -0.2, 0.93]), 0.0),
                   float(rng.uniform(-0.01, 0.003)))]
        for floor, lift in floors:
            got = _lattice_search(u, lb, radius, cfg.grid_step, floor, lift, cfg.union_cell)
            want = _numpy_lattice_search(u, lb, radius, cfg.grid_step, floor, lift, cfg.union_cell)
            assert got[1] == want[1], (trial, floor)
            assert (got[0] is None) == (want[0] is None)
            if want[0] is not None:
                assert np.array_equal(got[0], want[0]), (trial, got[0], want[0])
                found += 1
            checked += 1
    assert found > 0.5 * checked
    t, n = _lattice_search(None, 0.002, 0.01, cfg.grid_step, None, -np.inf, cfg.union_cell)
    assert (t, n)[1] == _numpy_lattice_search(None, 0.002, 0.01, cfg.grid_step, None, -np.inf, cfg.union_cell)[1]
    assert np.linalg.norm(t) == pytest.approx(0.002, abs=1e-12)


def test_search_scan_at_its_own_radius_keeps_the_wide_scans_pairs_in_order():
    """escape_vector scans the pairs at its search radius (+1 nm) instead of at 16 grid steps and
    filters them with ``|c| - r < R``: the kept balls must be those the wide scan kept under the
    same filter, in the same order (the lattice search's ties depend on it), and the overlap scan
    must find every ball holding t = 0."""
    from cell.collision.minkowski import _REACH_EPS, _pruned_union

    rng = np.random.default_rng(5)
    for trial in range(20):
        obj = ObjectSphereIndex(SphereSet(rng.normal(scale=0.02, size=(600, 3)), rng.uniform(0.0015, 0.006, 600)),
                                0.006)
        grip = SphereSet(rng.normal(scale=0.015, size=(200, 3)), rng.uniform(0.001, 0.004, 200))
        wide, wn = _pruned_union(obj, grip, 0.016, 0.0005)
        radius = float(rng.uniform(0.004, 0.016))
        own, on = _pruned_union(obj, grip, radius + _REACH_EPS, 0.0005)
        kw, ko = wn - wide.radii < radius, on - own.radii < radius
        assert ko.sum() > 0
        assert np.array_equal(wide.centers[kw], own.centers[ko]) and np.array_equal(wide.radii[kw], own.radii[ko])
        over, ovn = _pruned_union(obj, grip, _REACH_EPS, 0.0005)
        hw = wn < wide.radii
        ho = ovn < over.radii
        assert np.array_equal(wide.centers[hw], over.centers[ho])


def test_certify_scan_gives_the_depth_scans_answers(cfg):
    """The lattice kernel's scan (``_grid_certify``: once a point is inside it looks only for a
    certificate, and it stops at the first offset whose cell cannot be in reach) must give the
    full depth scan's two answers on every point: inside, and ``depth >= stop``. Random unions
    with several radius classes, points on and just inside ball surfaces, and points placed so
    that ``r - |t - c|`` sits right at the stop (certificates at the boundary)."""
    from cell.collision.minkowski import _UnionIndex, _grid_certify

    rng = np.random.default_rng(21)
    for trial in range(6):
        nb = int(rng.integers(200, 1500))
        r = rng.uniform(0.001, 0.008, nb)
        r[: nb // 50] *= 4.0  # a second / third radius class
        u = SphereSet(rng.normal(scale=0.01, size=(nb, 3)), r)
        index = _UnionIndex(u, cfg.union_cell)
        for stop in (0.0, 0.0009, 0.0017, 0.0035, 0.0069):
            d = rng.normal(size=(nb, 3))
            d /= np.linalg.norm(d, axis=1)[:, None]
            pts = np.vstack([rng.normal(scale=0.015, size=(2000, 3)),
                             u.centers + d * u.radii[:, None],               # on a surface
                             u.centers + 0.999 * d * u.radii[:, None],       # just inside
                             u.centers + d * np.maximum(u.radii - stop, 0.0)[:, None],  # r - |t - c| = stop
                             rng.uniform(0.2, 0.3, (20, 3))])
            inside, depth = index.query(pts, stop=np.inf)
            ins = np.zeros(len(pts), np.bool_)
            cert = np.zeros(len(pts), np.bool_)
            for lo, dims, h, start, c, rr, rmax, order in index.grids:
                _grid_certify(np.ascontiguousarray(pts), ins, cert, float(stop), lo, dims, h, start, c, rr, rmax, order)
            assert np.array_equal(ins, inside), (trial, stop)
            assert np.array_equal(cert, depth >= stop), (trial, stop)
            if stop > 0:
                assert 0 < cert.sum() < ins.sum()  # both outcomes among the inside points


def test_fused_search_union_is_the_subset_and_its_grids(cfg):
    """escape_vector filters and grids the search's union in one compiled pass
    (``_search_union``); it must keep the balls ``union.subset(|c| + r >= a & |c| - r < b)``
    keeps (in grid order: compared as sets of rows), and the lattice search on its grids must
    return the point and the point count of the search on that subset (``_UnionIndex``'s grids)."""
    from cell.collision.minkowski import _lattice_search, _lattice_search_packed, _search_union

    rng = np.random.default_rng(8)
    for trial in range(30):
        nb = int(rng.integers(50, 600))
        r = rng.uniform(0.001, 0.008, nb) * (1.0 if trial % 2 else rng.choice([1.0, 3.0], nb))
        u = SphereSet(rng.normal(scale=0.006, size=(nb, 3)), r)
        nc = np.linalg.norm(u.centers, axis=1)
        lb = float(max((u.radii - nc).max(), 0.0))
        radius = max(1.5 * lb, lb + 8 * cfg.grid_step) * (1.0, 2.0)[trial % 2]
        below = radius if trial % 3 else np.inf
        keep = (nc + u.radii >= lb - cfg.grid_step) & (nc - u.radii < below)
        want = u.subset(keep)
        got = _search_union(u, nc, lb - cfg.grid_step, below, cfg.union_cell)
        if want is None:
            assert got is None
            continue
        rows = lambda c, r: np.column_stack([c, r])[np.lexsort(np.column_stack([c, r]).T[::-1])]
        assert np.array_equal(rows(got[0], got[1]), rows(want.centers, want.radii))
        floor = (None, Floor(np.array([0.0, 0.0, 1.0]), -0.01))[trial % 2]
        lift = -np.inf if floor is None else float(rng.uniform(-0.02, 0.003))
        a = _lattice_search(want, lb, radius, cfg.grid_step, floor, lift, cfg.union_cell)
        b = _lattice_search_packed(got[2], lb, radius, cfg.grid_step, floor, lift)
        assert a[1] == b[1]
        assert (a[0] is None) == (b[0] is None)
        if a[0] is not None:
            assert np.array_equal(a[0], b[0])
