"""The localise stage's fast-path crop (``PartLocaliser._sphere_points``, one compiled pass over
the sphere's pixel box) keeps exactly the points of the plain numpy rules: every stride-th pixel
of the image, depth within the sphere's padded range and the camera's limits (compared in
float32, as numpy compares them with the float32 image), not masked, inside the sphere, above
the table plane, in row-major pixel order."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from cell.perception.part_localiser import PartLocaliser, _NoPoints


def _reference(frame, ctr, r, table, mask, stride, z_min, z_max, keep):
    intr = frame.intrinsics
    half_u = intr.fx * r / (ctr[2] - r)
    half_v = intr.fy * r / (ctr[2] - r)
    uc, vc = intr.fx * ctr[0] / ctr[2] + intr.cx, intr.fy * ctr[1] / ctr[2] + intr.cy
    u0, u1 = int(max(0, np.floor(uc - half_u))), int(min(intr.width, np.ceil(uc + half_u) + 1))
    v0, v1 = int(max(0, np.floor(vc - half_v))), int(min(intr.height, np.ceil(vc + half_v) + 1))
    u0, v0 = u0 - u0 % stride, v0 - v0 % stride
    d = frame.depth[v0:v1:stride, u0:u1:stride]
    pad = 1.01 * r
    ok = (d >= ctr[2] - pad) & (d <= ctr[2] + pad) & (d > z_min) & (d < z_max)
    if mask is not None:
        ok &= ~mask[v0:v1:stride, u0:u1:stride]
    vv, uu = np.nonzero(ok)
    z = d[vv, uu].astype(float)
    pts = np.column_stack([(u0 + uu * stride - intr.cx) * z / intr.fx, (v0 + vv * stride - intr.cy) * z / intr.fy, z])
    dv = pts - ctr
    sel = np.einsum("ij,ij->i", dv, dv) <= r * r
    if table is not None:
        sel &= pts @ table[0] + table[1] > keep
    return pts[sel]


def _localiser(stride, z_min, z_max, keep, min_points=1):
    return SimpleNamespace(loc_cfg=SimpleNamespace(pixel_stride=stride, z_min_m=z_min, z_max_m=z_max),
                           cfg=SimpleNamespace(keep_above_m=keep, min_points=min_points))


def _frame(rng, h=240, w=320):
    # a tilted table with a bump (the part) and noise, holes (0) and far background
    vv, uu = np.mgrid[0:h, 0:w]
    depth = 0.60 + 0.0004 * (vv - h / 2) + rng.normal(0, 0.002, (h, w))
    bump = np.exp(-(((uu - 170) / 30.0) ** 2 + ((vv - 110) / 25.0) ** 2))
    depth = (depth - 0.06 * bump).astype(np.float32)
    depth[rng.uniform(size=(h, w)) < 0.05] = 0.0
    depth[:, :20] = 3.5
    intr = SimpleNamespace(fx=300.0, fy=300.0, cx=w / 2 - 0.5, cy=h / 2 - 0.5, width=w, height=h)
    return SimpleNamespace(depth=depth, intrinsics=intr)


@pytest.mark.parametrize("stride", [1, 2, 3])
def test_compiled_crop_keeps_the_plain_rules_points(stride):
    rng = np.random.default_rng(stride)
    frame = _frame(rng)
    table = (np.array([0.0, -0.55, -0.835]) / np.linalg.norm([0.0, -0.55, -0.835]), 0.5)
    loc = _localiser(stride, 0.3, 3.0, 0.005)
    seen = 0
    for trial in range(30):
        ctr = np.array([0.03, -0.01, 0.56]) + rng.normal(0, 0.03, 3)
        r = rng.uniform(0.03, 0.12)
        mask = None if trial % 3 == 0 else rng.uniform(size=frame.depth.shape) < 0.3
        tab = None if trial % 5 == 4 else table
        want = _reference(frame, ctr, r, tab, mask, stride, 0.3, 3.0, 0.005)
        try:
            got = PartLocaliser._sphere_points(loc, frame, ctr, r, tab, mask)
        except _NoPoints:
            assert len(want) < 1
            continue
        assert got.shape == want.shape and np.array_equal(got, want)
        seen += len(got) > 0
    assert seen >= 20


def test_depth_limits_compare_as_float32():
    """A depth below z_max in float64 but equal to it in float32 is dropped, as numpy drops it."""
    frame = _frame(np.random.default_rng(0), 40, 40)
    z_max = 0.60000003  # above float32(0.6) in float64, equal to it in float32
    frame.depth[:] = np.float32(0.6)
    loc = _localiser(1, 0.3, z_max, 0.0)
    want = _reference(frame, np.array([0.0, 0.0, 0.59]), 0.05, None, None, 1, 0.3, z_max, 0.0)
    assert len(want) == 0
    with pytest.raises(_NoPoints):
        PartLocaliser._sphere_points(loc, frame, np.array([0.0, 0.0, 0.59]), 0.05, None, None)


def test_compiled_centre_shift_is_numpys():
    """The centroid pre-alignment's shift in one compiled pass (``_centre_shift``) is refine's
    numpy expression, ``pts.mean(0) - (facing @ R.T + t).mean(0)`` over the model points facing
    the camera, on random model clouds, poses and crops (and NaN with no facing point, as
    numpy's mean of nothing)."""
    import warnings

    from scipy.spatial.transform import Rotation

    from cell.perception import fast_icp
    from cell.perception import part_localiser as pl

    pl._compile_kernels()
    rng = np.random.default_rng(8)
    for n in range(200):
        pts_m = rng.normal(size=(int(rng.integers(50, 4000)), 3)) * 0.04
        nrm = rng.normal(size=pts_m.shape)
        nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
        o2c = np.eye(4)
        o2c[:3, :3], o2c[:3, 3] = Rotation.random(random_state=n).as_matrix(), [0.0, 0.0, 0.6] + rng.normal(size=3) * 0.05
        crop = rng.normal(size=(int(rng.integers(150, 9000)), 3)) * 0.03 + o2c[:3, 3]
        cam = np.linalg.inv(o2c)[:3, 3]
        facing = pts_m[(nrm * (cam - pts_m)).sum(axis=1) > 0]
        want = crop.mean(axis=0) - (facing @ o2c[:3, :3].T + o2c[:3, 3]).mean(axis=0)
        got = pl._centre_shift(pts_m, fast_icp.facing(pts_m, nrm, cam), np.ascontiguousarray(o2c[:3, :3].T),
                               np.ascontiguousarray(o2c[:3, 3]), crop)
        # numpy's @ and the kernel's np.dot call the same BLAS: the same bits on one machine
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-15)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        got = pl._centre_shift(np.zeros((3, 3)), fast_icp.facing(np.zeros((3, 3)), np.tile([0.0, 0.0, -1.0], (3, 1)),
                                                                  np.array([0.0, 0.0, 1.0])),
                               np.eye(3), np.zeros(3), np.ones((4, 3)))
    assert np.isnan(got).all()
