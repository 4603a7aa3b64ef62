"""The quick check counts what the rendered check could see (session 20, docs/perception.md step
3c): the check points the part's own faces hide (a per-view table ray-cast at set-up), no depth on
a dark or grazing surface as unknown, and the nearest depth around a point for its free-space test."""

import dataclasses
from types import SimpleNamespace

import numpy as np

from clutter_helpers import cfgs, clutter_part as _part  # noqa: F401  (cfgs is a fixture)


def _step_mesh_template():
    """A template-like namespace over a step: a 0.1 x 0.1 x 0.02 m slab with a 0.05 x 0.1 x 0.06 m
    block on its -x half, check points on the slab's top (z = 0.02) at x > 0 and on the block's
    top (z = 0.08), normals +z."""
    import open3d as o3d

    slab = o3d.geometry.TriangleMesh.create_box(0.1, 0.1, 0.02).translate((-0.05, -0.05, 0.0))
    block = o3d.geometry.TriangleMesh.create_box(0.05, 0.1, 0.06).translate((-0.05, -0.05, 0.02))
    mesh = slab + block
    rc = o3d.t.geometry.RaycastingScene()
    rc.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    g = np.linspace(0.01, 0.04, 4)
    low = np.array([(x, y, 0.02) for x in g for y in g - 0.025])
    high = np.array([(-x, y, 0.08) for x in g for y in g - 0.025])
    pts = np.concatenate([low, high])
    v = np.asarray(mesh.vertices)
    return SimpleNamespace(pre_points=pts, pre_normals=np.tile([0.0, 0.0, 1.0], (len(pts), 1)), rc=rc,
                           centre=(v.min(0) + v.max(0)) / 2, radius=float(np.linalg.norm(v - (v.min(0) + v.max(0)) / 2, axis=1).max()))


def test_the_view_table_hides_points_behind_the_parts_own_faces():
    """From straight above every check point is seen; from low over the -x side (the camera at
    -x, 70° from the vertical) the block hides the slab's points behind it, not its own top; from
    below nothing faces the camera. The table is off with 0 views."""
    from cell.perception.scene_match import pre_visibility

    tpl = _step_mesh_template()
    views, visible = pre_visibility(tpl, 2000, 0.003)
    assert views.shape == (2000, 3) and visible.shape == (2000, len(tpl.pre_points))
    assert np.allclose(np.linalg.norm(views, axis=1), 1.0)

    def at(direction):
        d = np.asarray(direction, float) / np.linalg.norm(direction)
        return visible[np.argmax(views @ d)]

    assert at([0, 0, 1]).all()
    a = np.radians(70)
    low_side = at([-np.sin(a), 0, np.cos(a)])
    assert not low_side[:16].any() and low_side[16:].all()
    # from the +x side the block is behind the slab's points: all seen
    assert at([np.sin(a), 0, np.cos(a)]).all()
    assert not at([0, 0, -1]).any()
    v0, vis0 = pre_visibility(tpl, 0, 0.003)
    assert v0.shape == (0, 3) and vis0.shape == (0, len(tpl.pre_points))


def test_nearest_depth_is_the_minimum_over_the_square_without_holes():
    from cell.perception.scene_match import nearest_depth

    rng = np.random.default_rng(3)
    d = rng.uniform(0.5, 0.9, (30, 40))
    d[rng.random(d.shape) < 0.3] = 0.0
    d[:, :5] = 0.0
    near = nearest_depth(d, 2)
    for v, u in [(0, 0), (10, 10), (29, 39), (15, 6), (3, 2)]:
        win = d[max(0, v - 2):v + 3, max(0, u - 2):u + 3]
        want = win[win > 0].min() if (win > 0).any() else np.inf
        assert near[v, u] == want


def _plane_case():
    """Check points on a 10 x 10 cm plane 0.6 m in front of the camera, facing it; the depth image
    sees the plane where x < 0 and has no depth where x > 0; the colour is dark where x > 0."""
    from drivers.camera.base import Intrinsics

    intr = Intrinsics(width=160, height=120, fx=150.0, fy=150.0, cx=80.0, cy=60.0, depth_scale=1000.0)
    g = np.linspace(-0.045, 0.045, 10)
    pts = np.array([(x, y, 0.0) for x in g for y in g])
    tpl = SimpleNamespace(pre_points=pts, pre_normals=np.tile([0.0, 0.0, -1.0], (len(pts), 1)),
                          pre_views=np.zeros((0, 3)), pre_visible=np.zeros((0, len(pts)), bool),
                          below_points=pts, below_is_pre=True, centre=np.zeros(3))
    pose = np.eye(4)
    pose[2, 3] = 0.6
    u = np.arange(intr.width)
    depth = np.where((u < intr.cx)[None, :], 0.6, 0.0) * np.ones((intr.height, 1))
    dark = np.broadcast_to((u >= intr.cx)[None, :], depth.shape)
    return tpl, pose[None], depth, intr, dark


def test_no_depth_on_a_dark_surface_is_unknown_not_missing(cfgs):
    """Half of the plane's points have no depth: off, they count in the denominator (score about
    0.5); with the dark pixels excused the score is that of the half with depth (about 1), and the
    floor ``prescore_min_counted`` caps it at fit / (floor x facing points). Without a dark mask or
    with the option at 0 nothing changes."""
    from cell.perception.scene_match import _prescore

    _, lcfg = cfgs
    tpl, poses, depth, intr, dark = _plane_case()
    off = dataclasses.replace(lcfg.verify, prescore_mode="soft", prescore_dark_value=0, prescore_grazing_rad=0.0,
                              prescore_min_counted=0.0, prescore_violation_px=0)
    on = dataclasses.replace(off, prescore_dark_value=45)
    floor = dataclasses.replace(on, prescore_min_counted=0.8)
    dc = lcfg.decision
    s_off = _prescore(tpl, poses, depth, intr, off, dc)[0]
    s_on = _prescore(tpl, poses, depth, intr, on, dc, dark=dark)[0]
    s_floor = _prescore(tpl, poses, depth, intr, floor, dc, dark=dark)[0]
    assert 0.45 < s_off < 0.55
    assert s_on > 0.95
    assert np.isclose(s_floor, s_on * 50 / 80)
    assert _prescore(tpl, poses, depth, intr, on, dc)[0] == s_off  # no colour, no excuse
    assert _prescore(tpl, poses, depth, intr, off, dc, dark=dark)[0] == s_off


def test_grazing_points_without_depth_are_unknown(cfgs):
    """The plane tilted 80° away from the camera: every point is seen beyond 75° from its normal.
    With depth on half of it (fitting), the grazing holes of the other half count against the pose
    unless ``prescore_grazing_rad`` is 75°, then only down to the floor ``prescore_min_counted``;
    with no depth at all nothing fits either way (0)."""
    from cell.perception.scene_match import _prescore

    _, lcfg = cfgs
    tpl, poses, _, intr, _ = _plane_case()
    a = np.radians(80)
    rot = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    tpl.pre_points = tpl.pre_points @ rot.T
    tpl.pre_normals = tpl.pre_normals @ rot.T
    depth = np.zeros((intr.height, intr.width))
    base = dataclasses.replace(lcfg.verify, prescore_mode="soft", prescore_dark_value=0, prescore_grazing_rad=0.0,
                               prescore_min_counted=0.5, prescore_violation_px=0)
    graz = dataclasses.replace(base, prescore_grazing_rad=np.radians(75))
    x = tpl.pre_points + poses[0, :3, 3]
    assert ((tpl.pre_normals * x).sum(1) < 0).all()  # still facing
    assert _prescore(tpl, poses, depth, intr, base, lcfg.decision)[0] == 0.0
    assert _prescore(tpl, poses, depth, intr, graz, lcfg.decision)[0] == 0.0
    # with depth on half the plane, fitting it: the grazing holes are excused, down to the floor
    d = np.zeros_like(depth)
    zs = x[:, 2]
    u = np.round(intr.fx * x[:, 0] / zs + intr.cx).astype(int)
    v = np.round(intr.fy * x[:, 1] / zs + intr.cy).astype(int)
    half = x[:, 1] < 0
    d[v[half], u[half]] = zs[half]
    s_base = _prescore(tpl, poses, d, intr, base, lcfg.decision)[0]
    s_graz = _prescore(tpl, poses, d, intr, graz, lcfg.decision)[0]
    assert s_graz > 1.5 * s_base > 0


def test_the_nearest_depth_forgives_a_point_just_past_the_outline(cfgs):
    """A point of the plane projected just past the observed surface's edge (the surface within 2
    px): a violation at the pixel, none with ``prescore_violation_px`` 2; far from the surface it
    still violates."""
    from cell.perception.scene_match import _prescore, nearest_depth

    _, lcfg = cfgs
    tpl, poses, depth, intr, _ = _plane_case()
    behind = np.where(depth > 0, depth, 0.9)  # the table 0.3 m behind where the plane is not seen
    vc = dataclasses.replace(lcfg.verify, prescore_mode="share", prescore_dark_value=0, prescore_grazing_rad=0.0,
                             prescore_min_counted=0.0, prescore_violation_px=2, prescore_violation_weight=2.0)
    s_pixel = _prescore(tpl, poses, behind, intr, vc, lcfg.decision)[0]
    s_near = _prescore(tpl, poses, behind, intr, vc, lcfg.decision, nearest=nearest_depth(behind, 2))[0]
    # x > 0: 50 points; those within 2 px of the edge (x = 0.005 -> u = 81.25) are forgiven
    x = tpl.pre_points[:, 0]
    u = np.round(intr.fx * x / 0.6 + intr.cx)
    forgiven = ((u >= intr.cx) & (u <= intr.cx + 1)).sum()
    assert forgiven == 10
    assert np.isclose(s_pixel, (50 - 2 * 50) / 100)
    assert np.isclose(s_near, (50 - 2 * (50 - forgiven)) / 100)
