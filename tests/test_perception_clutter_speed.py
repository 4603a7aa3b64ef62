"""Clutter localisation, issue 16 session 16: the performance refactors give the same numbers as
the code they replaced (kept here as the references, the session-15 code)."""

import dataclasses

import numpy as np
import pytest

from clutter_helpers import cfgs, clutter_part as _part  # noqa: F401  (cfgs is a fixture)


def _intr():
    from drivers.camera.base import Intrinsics

    return Intrinsics(width=640, height=480, fx=615.0, fy=612.0, cx=321.3, cy=239.7)


def _ray_grid_reference(intr):
    vv, uu = np.mgrid[0:intr.height, 0:intr.width].astype(np.float32)
    return np.stack([(uu - intr.cx) / intr.fx, (vv - intr.cy) / intr.fy, np.ones_like(uu)], axis=-1)


def _render_grid_reference(tpl, o2c, intr, u0, u1, v0, v1, s):
    """Session 15's render: float32 ray grid promoted per call, origins broadcast, concatenated."""
    import open3d as o3d

    d = _ray_grid_reference(intr)[v0:v1:s, u0:u1:s]
    rot, t = o2c[:3, :3], o2c[:3, 3]
    d_obj = d @ rot
    o_obj = np.broadcast_to(-(rot.T @ t), d_obj.shape)
    rays = np.concatenate([o_obj, d_obj], axis=-1).astype(np.float32)
    th = tpl.rc.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
    return np.where(np.isfinite(th), th, 0.0)


def _poses(tpl, n, rng):
    from scipy.spatial.transform import Rotation

    out = []
    for r in Rotation.random(n, random_state=int(rng.integers(1 << 30))).as_matrix():
        p = np.eye(4)
        p[:3, :3] = r
        p[:3, 3] = -r @ tpl.centre + [rng.uniform(-0.15, 0.15), rng.uniform(-0.1, 0.1), rng.uniform(0.5, 1.2)]
        out.append(p)
    return out


def test_ray_grid_is_cached_per_intrinsics_as_float64_of_the_float32_values():
    """The grid is built once per intrinsics (the same array again), float64 holding exactly the
    float32 grid's values, and other intrinsics get their own grid."""
    from cell.perception.scene_match import _ray_grid

    intr = _intr()
    g = _ray_grid(intr)
    assert g.dtype == np.float64 and g is _ray_grid(intr)
    assert np.array_equal(g, _ray_grid_reference(intr).astype(np.float64))
    other = dataclasses.replace(intr, fx=600.0)
    assert _ray_grid(other) is not g and not np.array_equal(_ray_grid(other), g)


def test_render_is_bit_identical_to_the_session_15_render(cfgs):
    """Random poses, image boxes and strides: the depth renders are equal to the bit."""
    from cell.perception.scene_match import _image_box, _render_grid, render_depth

    tpl = _part("tless/tless_obj_05", cfgs[1])
    intr, rng = _intr(), np.random.default_rng(3)
    hits = 0
    for o2c in _poses(tpl, 24, rng):
        box = _image_box(tpl, o2c, intr)
        assert box is not None
        for s in (1, 2, 3, 5):
            a = _render_grid(tpl, o2c, intr, *box, s)
            b = _render_grid_reference(tpl, o2c, intr, *box, s)
            assert a.shape == b.shape and a.dtype == b.dtype and np.array_equal(a, b)
            hits += int((a > 0).sum())
        (u0, v0, s), r = render_depth(tpl, o2c, intr, 800)
        assert np.array_equal(r, _render_grid_reference(tpl, o2c, intr, box[0], box[1], box[2], box[3], s))
    assert hits > 1000


def _vss_reference(depth, box, rendered, cfg, plane=None, exclude_mask=None, explained=None, appearance=None,
                   ac=None):
    """Session 15's visible_surface_score (copies, sums, the fit map built twice)."""
    from cell.perception.scene_match import _plane_distance, _square_max, colour_continuation

    u0, v0, s = box
    h, w = rendered.shape
    obs = depth[v0:v0 + h * s:s, u0:u0 + w * s:s].astype(float)
    obs = obs[:h, :w]
    rendered = rendered[:obs.shape[0], :obs.shape[1]]
    m = rendered > 0
    if exclude_mask is not None:
        m &= ~exclude_mask[v0:v0 + h * s:s, u0:u0 + w * s:s][:obs.shape[0], :obs.shape[1]]
    z = rendered[m]
    d = obs[m]
    tau = cfg.tau_m + cfg.tau_per_z2 * z * z
    known = d > 0
    e = d - z
    fits = known & (np.abs(e) <= tau)
    stolen = np.zeros_like(fits)
    ex = None
    if explained is not None:
        ex = explained[v0:v0 + h * s:s, u0:u0 + w * s:s][:obs.shape[0], :obs.shape[1]]
        stolen = fits & ex[m]
        fits &= ~stolen
    fit = int(fits.sum())
    violate = int((known & (e > tau)).sum()) + int(stolen.sum())
    occluded = int((known & (e < -tau)).sum())
    unknown = int((~known).sum())
    k = max(1, int(round(cfg.ring_px / s)))
    grown = _square_max(rendered, k)
    ring = (grown > 0) & ~m & (rendered == 0)
    ro, rz = obs[ring], grown[ring]
    ok = ro > 0
    if cfg.ring_needs_fit:
        fitmap = np.zeros_like(m)
        fitmap[m] = fits | stolen
        ok &= _square_max(fitmap, k)[ring]
    if ex is not None:
        ok &= ~ex[ring]
    if plane is not None and ok.any():
        vv, uu = np.nonzero(ring)
        off_table = np.ones(len(ro), bool)
        off_table[ok] = _plane_distance(plane, ro[ok], u0 + uu[ok] * s, v0 + vv[ok] * s) > plane[2]
        ok &= off_table
    tau_r = cfg.tau_m + cfg.tau_per_z2 * rz * rz
    n_ring = int(ring.sum())
    continues = ok & (np.abs(ro - rz) <= tau_r)
    cont = float(continues.sum() / n_ring) if n_ring else 0.0
    ring_unknown = float((ro <= 0).sum() / n_ring) if n_ring else 1.0
    n_model = int(m.sum())
    score = fit / (fit + violate) - cfg.ring_weight * cont if fit + violate else 0.0
    out = {"fit": fit, "violate": violate, "occluded": occluded, "unknown": unknown,
           "model_px": n_model * s * s, "continuation": cont, "ring_unknown": ring_unknown, "score": float(score),
           "visible_fraction": fit / n_model if n_model else 0.0, "colour_continuation": 0.0}
    if appearance is not None:
        fitmap = np.zeros_like(m)
        fitmap[m] = fits
        out["colour_continuation"] = colour_continuation(appearance, box, fitmap, ring, continues, k, ac)
    return out


@pytest.mark.parametrize("ring_needs_fit", [True, False])
def test_visible_surface_score_is_the_session_15_score(cfgs, ring_needs_fit):
    """Renders of random poses against a scene of the part, a flush neighbour, noise, holes, a
    table plane, an excluded and an explained region and a colour image: every field equal."""
    from cell.perception.scene_match import Appearance, render_depth, visible_surface_score

    cfg = dataclasses.replace(cfgs[1].verify, ring_needs_fit=ring_needs_fit)
    ac = cfgs[1].appearance
    tpl = _part("ycb/004_sugar_box", cfg=cfgs[1])
    intr, rng = _intr(), np.random.default_rng(11)
    poses = _poses(tpl, 12, rng)
    from cell.perception.scene_match import _render_grid

    depth = np.full((intr.height, intr.width), 1.3)
    for o2c in poses[:3]:
        r = _render_grid(tpl, o2c, intr, 0, intr.width, 0, intr.height, 1)
        depth = np.where((r > 0) & (r < depth), r, depth)
    depth += rng.normal(scale=0.003, size=depth.shape)
    depth[rng.random(depth.shape) < 0.05] = 0.0
    colour = rng.integers(0, 255, (intr.height, intr.width, 3), dtype=np.uint8)
    colour[:, ::2] = [200, 40, 40]
    app = Appearance(colour)
    exclude = np.zeros(depth.shape, bool)
    exclude[200:260, 250:330] = True
    explained = np.zeros(depth.shape, bool)
    explained[100:220, 300:420] = True
    plane = (np.array([0.0, -0.3, -1.0]) / np.linalg.norm([0.0, -0.3, -1.0]), 1.2, 0.006, intr)
    n = 0
    for o2c in poses[:3] + [p @ _small_turn(rng) for p in poses[:3]] + poses[3:]:
        for rays in (800, 3200):
            box, rendered = render_depth(tpl, o2c, intr, rays)
            for kw in ({}, {"plane": plane}, {"exclude_mask": exclude}, {"explained": explained},
                       {"appearance": app, "ac": ac}, {"plane": plane, "explained": explained, "exclude_mask": exclude,
                                                       "appearance": app, "ac": ac}):
                a = visible_surface_score(depth, box, rendered, cfg, **kw)
                b = _vss_reference(depth, box, rendered, cfg, **kw)
                assert a == b
                n += a["fit"] > 0 and a["continuation"] > 0
    assert n > 10


def _small_turn(rng):
    from scipy.spatial.transform import Rotation

    t = np.eye(4)
    t[:3, :3] = Rotation.from_rotvec(rng.normal(scale=0.05, size=3)).as_matrix()
    t[:3, 3] = rng.normal(scale=0.004, size=3)
    return t


def test_votes_do_not_depend_on_the_order_of_the_neighbour_lists(cfgs):
    """The compiled voting gives the same peaks (reference, model point, alpha bin, votes) for
    every order of each reference's neighbours, and vote() (unsorted scipy lists, flattened at
    once) the same hypotheses as with the sorted lists flattened one array per list."""
    from scipy.spatial import cKDTree

    from cell.perception.ppf import _to_x_axis, _vote_kernel, vote

    tpl = _part("tless/tless_obj_05", cfgs[1])
    m = tpl.ppf
    rng = np.random.default_rng(2)
    o2c = _poses(tpl, 1, rng)[0]
    spts = np.vstack([m.points @ o2c[:3, :3].T + o2c[:3, 3] + rng.normal(scale=0.001, size=m.points.shape),
                      rng.uniform(-0.15, 0.15, (300, 3)) + o2c[:3, 3]])
    snrm = np.vstack([m.normals @ o2c[:3, :3].T, rng.normal(size=(300, 3))])
    snrm /= np.linalg.norm(snrm, axis=1)[:, None]
    refs = np.sort(rng.permutation(len(spts))[:len(spts) // 5])
    nbrs = cKDTree(spts).query_ball_point(spts[refs], m.max_dist)   # sorted (the session-15 lists)
    rot_s = _to_x_axis(snrm[refs])

    def kernel(lists):
        ptr = np.zeros(len(refs) + 1, np.int64)
        ptr[1:] = np.cumsum([len(n) for n in lists])
        flat = np.concatenate([np.asarray(n, np.int64) for n in lists])
        return _vote_kernel(spts, snrm, refs, ptr, flat, rot_s, m.start, m.count, m.ref, m.alpha, len(m.points),
                            m.step, m.angle_bins, 30, 3)

    ref_out = kernel(nbrs)
    assert len(ref_out[3]) > 0
    for _ in range(3):
        shuffled = [list(rng.permutation(n)) for n in nbrs]
        assert all(np.array_equal(a, b) for a, b in zip(kernel(shuffled), ref_out))
    votes = vote(m, spts, snrm, refs, 30, 3)
    assert [v for v, _ in votes] == ref_out[3].astype(float).tolist()
    r, mi, ab, _ = ref_out
    from cell.perception.ppf import _poses as ppf_poses

    expect = ppf_poses(m, mi, spts[refs[r]], rot_s[r], (ab + 0.5) / 30 * 2 * np.pi - np.pi)
    assert np.array_equal(np.stack([p for _, p in votes]), expect)


def _pose_distance_reference(tpl, a, b, turns=None):
    """Session 15's _pose_distance (the turns converted and both poses' points moved per call)."""
    from cell.perception.scene_match import _add_s

    if tpl.continuous:
        return _add_s(tpl, a, b)
    pa = tpl.add_points @ a[:3, :3].T + a[:3, 3]
    g = b @ np.asarray(tpl.symmetries if turns is None else turns)
    pb = tpl.add_points @ g[:, :3, :3].transpose(0, 2, 1) + g[:, None, :3, 3]
    return float(np.linalg.norm(pb - pa, axis=2).mean(axis=1).min())


def test_pose_distances_with_the_turns_and_points_moved_once_are_the_same(cfgs):
    """The template holds its symmetries as one array (set-up); the distances of pose pairs with
    each pose's points moved once (_add_points_at / _add_points_turned, the duplicate test of the
    ICP starts) equal the per-pair distances of session 15 to the bit, with and without turns."""
    from cell.perception.scene_match import _add_between, _add_points_at, _add_points_turned, _pose_distance

    tpl = _part("ycb/004_sugar_box", cfgs[1])
    assert not tpl.continuous and len(tpl.symmetries) > 1
    assert np.array_equal(tpl.symmetries_array, np.asarray(tpl.symmetries))
    rng = np.random.default_rng(4)
    poses = _poses(tpl, 8, rng)
    poses += [p @ tpl.symmetries[1] @ _small_turn(rng) for p in poses[:4]]
    turned = [_add_points_turned(tpl, q, tpl.symmetries_array) for q in poses]
    for a in poses:
        pa = _add_points_at(tpl, a)
        for q, pb in zip(poses, turned):
            ref = _pose_distance_reference(tpl, a, q)
            assert _add_between(pa, pb) == ref == _pose_distance(tpl, a, q)
            assert _pose_distance(tpl, a, q, tpl.equivalents) == _pose_distance_reference(tpl, a, q, tpl.equivalents)
    assert min(_pose_distance(tpl, a, a @ tpl.symmetries[1]) for a in poses) < 1e-9


def test_quick_check_reuses_its_moved_points_for_the_table_term(cfgs):
    """The quick check's table term from the points it already moved equals the table check on
    its own, and so the quick check equals the one of session 15 (the points moved twice)."""
    from cell.perception.scene_match import _below_table, _prescore

    tpl = _part("tless/tless_obj_05", cfgs[1])
    assert tpl.below_is_pre
    vc, dc = cfgs[1].verify, cfgs[1].decision
    intr, rng = _intr(), np.random.default_rng(9)
    poses = np.stack(_poses(tpl, 64, rng))
    depth = np.where(rng.random((intr.height, intr.width)) < 0.9, rng.uniform(0.5, 1.2, (intr.height, intr.width)), 0.0)
    n = np.array([0.0, -0.5, -1.0]) / np.linalg.norm([0.0, -0.5, -1.0])
    plane = (n, 0.95, 0.006, intr)
    x = tpl.below_points @ poses[:, :3, :3].transpose(0, 2, 1) + poses[:, None, :3, 3]
    pen = _below_table(tpl, poses, plane, vc)
    assert np.array_equal(_below_table(tpl, poses, plane, vc, x), pen) and 0 < (pen > 0).sum() < len(poses)
    flat = dataclasses.replace(vc, table_penetration_weight=0.0)
    assert np.array_equal(_prescore(tpl, poses, depth, intr, vc, dc, None, plane),
                          _prescore(tpl, poses, depth, intr, flat, dc, None, plane) - vc.table_penetration_weight * pen)


def test_surface_pass_takes_tau_in_the_render_precision(cfgs):
    """A float32 render's tau(z) is computed in float32 (as numpy did with the config's Python
    floats): pixels whose depth error lies between the float32 and the float64 tau(z) are
    classed as the numpy check classes them (float64 tau would class them otherwise)."""
    from cell.perception.scene_match import visible_surface_score

    vc = dataclasses.replace(cfgs[1].verify, ring_needs_fit=False)
    rng = np.random.default_rng(8)
    z = rng.uniform(0.4, 1.4, (40, 40)).astype(np.float32)
    tau32 = (vc.tau_m + vc.tau_per_z2 * z * z).astype(np.float64)
    z64 = z.astype(np.float64)
    tau64 = vc.tau_m + vc.tau_per_z2 * z64 * z64
    between = tau32 != tau64
    assert between.mean() > 0.5
    obs = z64 + (tau32 + tau64) / 2           # between the two: a fit under one, a violation under the other
    depth = np.zeros((480, 640))
    depth[100:140, 200:240] = obs
    rendered = np.zeros((44, 44), np.float32)
    rendered[2:42, 2:42] = z
    a = visible_surface_score(depth, (198, 98, 1), rendered, vc)
    b = _vss_reference(depth, (198, 98, 1), rendered, vc)
    assert a == b
    assert a["fit"] + a["violate"] == 1600 and 0 < a["fit"] < 1600
