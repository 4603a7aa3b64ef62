"""Sim backend: ray-cast RGB-D of meshes on a table with the D435-like depth noise model."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import trimesh

from drivers.camera.factory import open_camera
from drivers.camera.sim import SimObject, SimScene, apply_depth_noise, resting_pose
from cell.config import CELL_YAML
from cell.configs import load_all


def _small_cfg():
    cfg = load_all(CELL_YAML).camera
    s = cfg.sim
    half = dataclasses.replace(s, intrinsics=s.intrinsics.scaled(0.5))  # 640 x 360
    return dataclasses.replace(cfg, backend="sim", sim=half)


def test_render_geometry_and_noise():
    """A 6 cm cube on the table: exact depth matches the pose, noise has the z² stereo RMS."""
    cfg = _small_cfg()
    box = trimesh.creation.box(extents=[0.06, 0.06, 0.06])
    pose = resting_pose(box, 0.3, (0.0, 0.0))
    cam = open_camera(cfg, SimScene([SimObject(box, pose)]))
    r = cam.render(cam.scene, np.random.default_rng(0))
    assert set(np.unique(r.labels)) <= {-1, 0, 1} and (r.labels == 1).sum() > 500
    # The table's origin lies on the optical axis of the default camera at ~0.57 m.
    z_origin = np.linalg.norm(cfg.camera2base_matrix[:3, 3])
    v, u = int(round(cfg.sim.intrinsics.cy)), int(round(cfg.sim.intrinsics.cx))
    assert r.depth_true[v + 60, u] > 0
    top = r.depth_true[r.labels == 1].min()
    assert z_origin - 0.09 < top < z_origin
    table = (r.labels == 0) & (r.frame.depth > 0)
    resid = (r.frame.depth - r.depth_true)[table]
    z = r.depth_true[table]
    n = cfg.sim.noise
    sigma = np.sqrt(np.mean((z**2 * n.subpixel_rms_px / (n.depth_focal_px * n.baseline_m)) ** 2 + (1e-3) ** 2 / 12))
    assert resid.std() == pytest.approx(sigma, rel=0.15)
    assert np.allclose(np.round(r.frame.depth * 1000), r.frame.depth * 1000, atol=1e-3)  # 1 mm quantisation


def test_edge_dropouts_and_determinism():
    cfg = _small_cfg()
    depth = np.full((100, 100), 0.6, np.float32)
    depth[40:60, 40:60] = 0.5
    a = apply_depth_noise(depth, cfg.sim.noise, 1000.0, np.random.default_rng(3))
    b = apply_depth_noise(depth, cfg.sim.noise, 1000.0, np.random.default_rng(3))
    np.testing.assert_array_equal(a, b)
    edge = np.zeros_like(depth, bool)
    edge[39:61, 39:61] = True
    edge[41:59, 41:59] = False
    assert (a[edge] == 0).mean() > 0.4
    assert (a[~edge] == 0).mean() < 0.01
    near = np.full((10, 10), 0.2, np.float32)  # closer than the D435 minimum
    assert not apply_depth_noise(near, cfg.sim.noise, 1000.0, np.random.default_rng(0)).any()


def test_sim_camera_reads_fresh_noise():
    cfg = _small_cfg()
    box = trimesh.creation.box(extents=[0.05, 0.05, 0.05])
    with open_camera(cfg, SimScene([SimObject(box, resting_pose(box, 0.0))])) as cam:
        f1, f2 = cam.read(), cam.read()
    assert f1.index == 0 and f2.index == 1
    assert not np.array_equal(f1.depth, f2.depth)
    assert f1.color.shape == (360, 640, 3)
