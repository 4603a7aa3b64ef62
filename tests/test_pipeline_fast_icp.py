"""The localise stage's compiled fast path (``cell.perception.fast_icp``) computes what open3d's
``voxel_down_sample`` and point-to-plane ``registration_icp`` computed before:

- the voxel down-sampling gives the same points (in another order);
- the grid's nearest neighbour is the exact one (brute force), for any cell size;
- the whole fast-path refinement (crop, centre passes, three ICP passes, re-crop) gives the pose
  of the same refinement on open3d to well under a micrometre, the same fitness and point count,
  on rendered frames of the built-in mug from guesses a few mm / degrees off.
"""

from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest

from cell.builtin import make_mug_mesh
from cell.config import CELL_YAML
from cell.configs import load_all
from cell.model.object import ObjectModel
from cell.perception import fast_icp
from cell.perception.part_localiser import PartLocaliser
from cell.transforms import make_transform, rotation_from_rotvec
from drivers.camera.sim import SimCamera, SimObject, SimScene


@pytest.fixture(scope="module")
def setup():
    configs = load_all(CELL_YAML)
    cfg = configs.cell
    model = ObjectModel.from_trimesh(make_mug_mesh(), "builtin_mug", configs.planner.object_sampling,
                                     source="cell.builtin")
    loc = PartLocaliser(model, cfg.localise, configs.localisation, configs.clutter_localisation)
    return configs, model, loc


def _sorted_rows(a):
    a = np.asarray(a)
    return a[np.lexsort(a.T[::-1])]


def test_voxel_down_gives_open3ds_points():
    rng = np.random.default_rng(0)
    for n, voxel in ((1, 0.004), (50, 0.004), (3000, 0.004), (3000, 0.0013)):
        pts = rng.uniform(-0.05, 0.05, (n, 3)) + [0.0, 0.0, 0.6]
        ref = np.asarray(o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts)).voxel_down_sample(voxel).points)
        got = fast_icp.voxel_down(pts, voxel)
        assert got.shape == ref.shape
        np.testing.assert_array_equal(_sorted_rows(got), _sorted_rows(ref))


def test_within_keeps_numpys_rows_in_order():
    """``within`` (one pass, the kept rows cut from a buffer) returns the rows numpy's rule keeps
    (squared distance, summed x, y, z, at most r²), in order, C-contiguous; points on the
    sphere itself are kept."""
    rng = np.random.default_rng(6)
    ctr = np.array([0.01, -0.02, 0.6])
    pts = ctr + rng.uniform(-0.1, 0.1, (5000, 3))
    on = ctr + np.array([[0.05, 0.0, 0.0], [0.0, -0.05, 0.0]])  # exactly r away, in float
    pts = np.concatenate([pts, on, pts[:3]])
    for r in (0.0, 0.05, 0.08, 1.0):
        got = fast_icp.within(pts, ctr, r)
        want = pts[((pts - ctr) ** 2).sum(axis=1) <= r * r]
        np.testing.assert_array_equal(got, want)
        assert got.flags.c_contiguous and got.shape == want.shape
    assert len(fast_icp.within(pts, ctr, 0.05)) > 100


@pytest.mark.parametrize("cell_m", [0.0015, 0.003, 0.007])
def test_grid_nearest_is_the_exact_nearest_within_the_distance(setup, cell_m):
    _, _, loc = setup
    pts, nrm = loc._model_points, loc._model_normals
    reach = 0.02
    grid = fast_icp.model_grid(pts, nrm, cell_m, reach)
    np.testing.assert_array_equal(grid.points, pts[grid.source_index])
    rng = np.random.default_rng(1)
    # queries near the surface, far from it, and outside the grid; a random subset of targets
    q = np.concatenate([pts[rng.integers(0, len(pts), 300)] + rng.normal(0, 0.003, (300, 3)),
                        rng.uniform(pts.min(0) - 0.03, pts.max(0) + 0.03, (300, 3))])
    mask = rng.uniform(size=len(pts)) < 0.5
    for r in (0.004, 0.02):
        idx = np.empty(len(q), np.int64)
        fast_icp._correspond(q, grid.points, mask[grid.source_index], grid.lo, grid.cell_m, grid.dims, grid.start,
                             r * r, idx)
        d2 = ((q[:, None, :] - pts[None, mask, :]) ** 2).sum(-1)
        best = d2.min(axis=1)
        want = np.where(best < r * r, np.flatnonzero(mask)[d2.argmin(axis=1)], -1)
        got = np.where(idx >= 0, grid.source_index[np.maximum(idx, 0)], -1)
        np.testing.assert_array_equal(got, want)
        assert (want >= 0).sum() > 50 and (want < 0).sum() > 50  # both kinds of query occur


@pytest.mark.parametrize("cell_m", [0.0015, 0.003, 0.007])
def test_hinted_correspondences_are_the_exact_ones_whatever_the_hints(setup, cell_m):
    """The ICP's search from candidates (its last correspondences, each cell's nearest point)
    returns exactly the full search's correspondences (and count and squared sum) for any hints:
    none, the right ones, random masked and unmasked points."""
    _, _, loc = setup
    pts, nrm = loc._model_points, loc._model_normals
    grid = fast_icp.model_grid(pts, nrm, cell_m, 0.02)
    # every cell's nearest point is the nearest to its centre (ties aside, to rounding)
    rng = np.random.default_rng(3)
    cells = rng.integers(0, len(grid.cell_nearest), 500)
    ijk = np.stack(np.unravel_index(cells, tuple(grid.dims)), axis=1)
    centres = grid.lo + (ijk + 0.5) * grid.cell_m
    d_all = np.sqrt(((centres[:, None, :] - grid.points[None]) ** 2).sum(-1))
    np.testing.assert_allclose(d_all[np.arange(len(cells)), grid.cell_nearest[cells]], d_all.min(axis=1), atol=1e-12)
    q = np.concatenate([pts[rng.integers(0, len(pts), 300)] + rng.normal(0, 0.003, (300, 3)),
                        rng.uniform(pts.min(0) - 0.03, pts.max(0) + 0.03, (300, 3))])
    # a random mask, and the camera-facing masks the ICP uses (where cell_opposite is read)
    masks = [(rng.uniform(size=len(pts)) < 0.5)[grid.source_index],
             fast_icp.facing(grid.points, grid.normals, np.array([0.05, -0.3, 0.45])),
             fast_icp.facing(grid.points, grid.normals, np.array([-0.4, 0.1, 0.2]))]
    for mask, r in ((m, r) for m in masks for r in (0.004, 0.02)):
        want = np.empty(len(q), np.int64)
        n_want, e_want = fast_icp._correspond(q, grid.points, mask, grid.lo, grid.cell_m, grid.dims, grid.start,
                                              r * r, want)
        hints = [np.full(len(q), -1, np.int64), want.copy(), rng.integers(-1, len(pts), len(q)),
                 np.where(rng.uniform(size=len(q)) < 0.5, want, rng.integers(0, len(pts), len(q)))]
        for hint in hints:
            idx = hint.copy()
            n_got, e_got = fast_icp._correspond_hinted(q, grid.points, mask, grid.lo, grid.cell_m, grid.dims,
                                                       grid.start, r * r, idx, grid.cell_nearest,
                                                       grid.cell_opposite)
            np.testing.assert_array_equal(idx, want)
            assert n_got == n_want and e_got == pytest.approx(e_want, rel=1e-12)
        assert (want >= 0).sum() > 50 and (want < 0).sum() > 50


@pytest.mark.parametrize("cell_m, share", [(0.0015, 0.25), (0.003, 0.7)])
def test_cell_opposite_is_the_nearest_opposite_normal_point_in_reach(setup, cell_m, share):
    """Each cell's ``cell_opposite`` is, by brute force, the point nearest its centre among the
    points within ``OPPOSITE_CELLS`` cells whose normal points against the normal of the cell's
    nearest point (-1 when there is none); at the localiser's 3 mm cells it exists for most
    cells within ~2 mm of the mug's thin wall (the other wall is in reach), at 1.5 mm for
    fewer (the reach is 2 cells). Which candidate the search gets never changes its result
    (the test above)."""
    _, _, loc = setup
    grid = fast_icp.model_grid(loc._model_points, loc._model_normals, cell_m, 0.02)
    R = fast_icp.OPPOSITE_CELLS
    rng = np.random.default_rng(5)
    near = grid.points[rng.integers(0, len(grid.points), 300)] + rng.normal(0, 0.002, (300, 3))
    ijk = np.clip(np.floor((near - grid.lo) / cell_m).astype(np.int64), 0, grid.dims - 1)
    cells = np.ravel_multi_index(ijk.T, tuple(grid.dims))
    pcell = np.minimum(np.floor((grid.points - grid.lo) / cell_m).astype(np.int64), grid.dims - 1)
    found = 0
    for c, cijk in zip(cells, ijk):
        centre = grid.lo + (cijk + 0.5) * cell_m
        n0 = grid.normals[grid.cell_nearest[c]]
        ok = (np.abs(pcell - cijk).max(axis=1) <= R) & (grid.normals @ n0 < 0)
        if not ok.any():
            assert grid.cell_opposite[c] == -1
            continue
        d2 = ((grid.points - centre) ** 2).sum(axis=1)
        want = np.flatnonzero(ok)[np.argmin(d2[ok])]
        got = grid.cell_opposite[c]
        assert got >= 0 and ok[got] and d2[got] == d2[want]
        found += 1
    assert found > share * len(cells)


def test_icp_result_does_not_depend_on_the_hint(setup):
    """``fast_icp.icp`` with a hint (the correspondences of an ICP just before) gives the pose,
    fitness and RMSE it gives without one, bit for bit; the hint comes back as its last
    correspondences; a malformed hint is refused."""
    _, _, loc = setup
    grid = loc._grid
    rng = np.random.default_rng(4)
    src = loc._model_points[rng.choice(len(loc._model_points), 800, replace=False)] + rng.normal(0, 0.0005, (800, 3))
    init = make_transform(rotation_from_rotvec([0.02, -0.01, 0.03]), [0.004, -0.003, 0.002])
    mask = fast_icp.facing(grid.points, grid.normals, np.array([0.0, 0.3, 0.5]))
    a = fast_icp.icp(src, init, grid, mask, 0.02, 10, 1e-6, 1e-6)
    hint = np.full(len(src), -1, np.int64)
    b = fast_icp.icp(src, init, grid, mask, 0.02, 10, 1e-6, 1e-6, hint)
    c = fast_icp.icp(src, b[0], grid, mask, 0.008, 10, 1e-6, 1e-6)
    d = fast_icp.icp(src, b[0], grid, mask, 0.008, 10, 1e-6, 1e-6, hint)
    for x, y in ((a, b), (c, d)):
        np.testing.assert_array_equal(x[0], y[0])
        assert x[1:] == y[1:]
    assert (hint >= 0).mean() > 0.9
    with pytest.raises(ValueError):
        fast_icp.icp(src, init, grid, mask, 0.02, 10, 1e-6, 1e-6, np.full(len(src), len(grid.points), np.int64))
    with pytest.raises(ValueError):
        fast_icp.icp(src, init, grid, mask, 0.02, 10, 1e-6, 1e-6, np.full(3, -1, np.int64))


def _open3d_refine(loc, frame, guess, table):
    """The fast path's refinement as it ran on open3d (before the compiled kernels)."""
    reg = o3d.pipelines.registration
    c = loc.cfg
    pool = loc._pool(frame, guess, table, None)
    o2c = np.asarray(guess, float)
    pts = loc._crop(frame, o2c, table, None, pool)
    for _ in range(c.centre_passes):
        facing = loc._facing_points(np.linalg.inv(o2c))
        shift = pts.mean(axis=0) - (facing @ o2c[:3, :3].T + o2c[:3, 3]).mean(axis=0)
        shift -= (shift @ table[0]) * table[0]
        o2c = o2c.copy()
        o2c[:3, 3] += shift
        pts = loc._crop(frame, o2c, table, None, pool)
    c2o, src = np.linalg.inv(o2c), None
    for i, dist in enumerate(c.distances_m):
        if i == len(c.distances_m) - 1 and i > 0:
            pts, src = loc._crop(frame, np.linalg.inv(c2o), table, None, pool), None
        if src is None:
            src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts)).voxel_down_sample(c.voxel_m)
        keep = loc._facing_mask(c2o)
        tgt = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(loc._model_points[keep]))
        tgt.normals = o3d.utility.Vector3dVector(loc._model_normals[keep])
        fit = reg.registration_icp(src, tgt, dist, c2o, reg.TransformationEstimationPointToPlane(),
                                   reg.ICPConvergenceCriteria(relative_fitness=1e-6, relative_rmse=1e-6,
                                                              max_iteration=c.iterations))
        c2o = np.asarray(fit.transformation)
    return np.linalg.inv(c2o), fit.fitness, fit.inlier_rmse, len(src.points)


def test_fast_path_refinement_matches_open3d_on_rendered_frames(setup):
    configs, model, loc = setup
    cam_cfg = load_all(CELL_YAML).camera
    rng = np.random.default_rng(2)
    table_n = None
    cases = 0
    for k in range(4):
        yaw = rng.uniform(-np.pi, np.pi)
        object2base = make_transform(rotation_from_rotvec([0.0, 0.0, yaw]), [*rng.uniform(-0.03, 0.03, 2), 0.0])
        cam = SimCamera(cam_cfg.sim, cam_cfg.camera2base_matrix, SimScene([SimObject(model.mesh, object2base)]))
        frame = cam.render(cam.scene, rng).frame
        truth = cam.object2camera(cam.scene.objects[0])
        base2camera = np.linalg.inv(cam_cfg.camera2base_matrix)
        table_n = base2camera[:3, 2]
        table = (table_n, -float(table_n @ base2camera[:3, 3]))
        for off_mm, off_deg in ((0.0, 0.0), (6.0, 4.0), (15.0, 8.0)):
            d = rng.normal(size=3)
            guess = make_transform(rotation_from_rotvec([0.0, 0.0, np.radians(off_deg)]), 0.001 * off_mm * d / np.linalg.norm(d))
            guess = truth @ guess
            ref_pose, ref_fit, ref_rmse, ref_n = _open3d_refine(loc, frame, guess, table)
            got = loc.refine(frame, guess, table)
            delta = np.linalg.inv(ref_pose) @ got.object2camera
            assert np.linalg.norm(delta[:3, 3]) < 1e-6  # m
            assert np.abs(delta[:3, :3] - np.eye(3)).max() < 1e-5  # rad
            assert got.n_points == ref_n
            assert got.fitness == pytest.approx(ref_fit, abs=1e-9)
            assert got.rmse_m == pytest.approx(ref_rmse, abs=1e-8)
            cases += 1
    assert cases == 12
