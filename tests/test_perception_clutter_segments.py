"""Clutter localisation, issue 16 session 17: a second candidate source, point-pair voting within
the scene's Euclidean segments (ppf.scene_segments, ppf.vote_segments), and the segments' own
clusters and ICP starts (scene_match.segment_clusters, _detections)."""

import dataclasses

import numpy as np

from clutter_helpers import candidates_until_chosen, cfgs  # noqa: F401  (cfgs: a fixture)


def _box_cloud(rng, half=0.04, n=7):
    """Points and noisy unit normals of a cube's surface (a box-like model)."""
    g = np.stack(np.meshgrid(*[np.linspace(-half, half, n)] * 3), axis=-1).reshape(-1, 3)
    pts = g[np.abs(g).max(axis=1) > half * 0.9]
    nrm = np.where(np.abs(pts) == np.abs(pts).max(axis=1, keepdims=True), np.sign(pts), 0.0)
    nrm = nrm + rng.normal(scale=0.05, size=nrm.shape)
    return pts, nrm / np.linalg.norm(nrm, axis=1)[:, None]


def test_segments_split_at_a_gap_and_join_across_a_bridge():
    from cell.perception.ppf import scene_segments

    rng = np.random.default_rng(0)
    g = np.stack(np.meshgrid(*[np.arange(0, 0.05, 0.006)] * 3), axis=-1).reshape(-1, 3)
    a = g + rng.normal(scale=0.001, size=g.shape)
    b = g + rng.normal(scale=0.001, size=g.shape) + [0.08, 0, 0]       # 3 cm gap
    n = len(a)
    up = np.tile([0.0, 0.0, -1.0], (2 * n + 10, 1))                     # one normal: no crease anywhere
    lab = scene_segments(np.vstack([a, b]), up[:2 * n], 0.01, 0.35)
    assert len(np.unique(lab[:n])) == 1 and len(np.unique(lab[n:])) == 1 and lab[0] != lab[n]
    bridge = np.column_stack([np.linspace(0.05, 0.08, 10), np.full(10, 0.025), np.full(10, 0.025)])
    lab = scene_segments(np.vstack([a, b, bridge]), up, 0.01, 0.35)
    assert len(np.unique(lab)) == 1


def _two_faces(sign):
    """Two 6 cm faces meeting at x = 0 at 45 deg each side, seen from the camera at the origin
    (z = 0.5 m): ``sign`` +1 a ridge towards the camera (convex, one part's edge), -1 a valley
    (concave: where two parts touch). Points (N, 3) and normals towards the camera (N, 3)."""
    s = np.arange(0.003, 0.06, 0.004)
    y = np.arange(-0.03, 0.03, 0.004)
    pts, nrm = [], []
    for side in (-1, 1):
        xx, yy = np.meshgrid(side * s, y)
        zz = 0.5 + sign * np.abs(xx)                                    # farther from the camera away from x = 0
        pts.append(np.column_stack([xx.ravel(), yy.ravel(), zz.ravel()]))
        n = np.array([side * sign, 0.0, -1.0])                         # outward: away from the other face
        nrm.append(np.tile(n / np.linalg.norm(n), (xx.size, 1)))
    return np.vstack(pts), np.vstack(nrm)


def test_segments_are_cut_at_a_concave_seam_not_at_a_convex_edge():
    """Two parts touching meet in a concave seam, one part's faces in a convex edge (LCCP)."""
    from cell.perception.ppf import scene_segments

    p, n = _two_faces(+1)
    assert len(np.unique(scene_segments(p, n, 0.008, 0.35))) == 1
    p, n = _two_faces(-1)
    lab = scene_segments(p, n, 0.008, 0.35)
    assert len(np.unique(lab)) == 2 and len(np.unique(lab[p[:, 0] < 0])) == 1
    assert len(np.unique(scene_segments(p, n, 0.008, np.pi))) == 1     # no crease is sharp enough to cut


def test_segment_votes_pair_within_the_segment_only():
    """A segment's votes are those of a scene holding that segment alone: its references are
    paired with none of the clutter's points, however near."""
    from cell.perception.ppf import PPFModel, vote, vote_segments

    rng = np.random.default_rng(5)
    pts, nrm = _box_cloud(rng)
    m = PPFModel(pts, nrm, 0.008, 30, 0.14)
    c, s = np.cos(0.4), np.sin(0.4)
    rot = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    part = pts @ rot.T + [0.01, 0.02, 0.7]
    clutter = rng.uniform(-0.06, 0.06, (60, 3)) + [0.05, 0.0, 0.7]   # within the diameter of the part
    spts = np.vstack([clutter, part])
    snrm = np.vstack([rng.normal(size=(60, 3)), nrm @ rot.T])
    snrm /= np.linalg.norm(snrm, axis=1)[:, None]
    members = np.arange(60, len(spts))
    k = len(members) // 2
    got, seg = vote_segments(m, spts, snrm, [members], k, 30, 3)
    refs = np.unique(np.round(np.linspace(0, len(part) - 1, k)).astype(int))
    alone = vote(m, part, nrm @ rot.T, refs, 30, 3)
    assert len(got) == len(alone) > 0 and np.all(seg == 0)
    assert sorted(v for v, _ in got) == sorted(v for v, _ in alone)
    assert np.allclose(np.stack([p for _, p in got]), np.stack([p for _, p in alone]))
    # voting over the whole scene pairs the same references with the clutter too: other counts
    mixed = vote(m, spts, snrm, members[refs], 30, 3)
    assert sorted(v for v, _ in mixed) != sorted(v for v, _ in got)


def test_a_small_segments_best_cluster_is_verified_when_the_others_fill_every_slot(cfgs):
    """The whole scene's clusters fill ``max_hypotheses`` before a small segment's best vote (the
    quick check ranks it last); segment_clusters adds it, and adds nothing already kept."""
    from scipy.spatial.transform import Rotation

    from cell.perception.scene_match import cluster_hypotheses, segment_clusters

    cc = dataclasses.replace(cfgs[1].candidates, segment_hypotheses=2)
    d, centre = 0.2, np.zeros(3)
    poses = []
    for k in range(3 * cc.max_hypotheses):          # distinct clusters, in many regions
        p = np.eye(4)
        p[:3, :3] = Rotation.from_rotvec([0, 0, np.radians(30) * (k % 12)]).as_matrix()
        p[:3, 3] = [0.15 * (k // 12), 0.0, 0.8]
        poses.append(p)
    truth = np.eye(4)
    truth[:3, 3] = [0.0, 0.4, 0.8]
    poses += [truth, truth.copy(), poses[0].copy()]   # the segment: the truth twice, and a kept pose
    poses = np.array(poses)
    n = len(poses)
    pre = np.linspace(1.0, 0.5, n)
    pre[-1] = 0.45
    groups = np.full(n, -1)
    groups[-3:] = 0
    kept = cluster_hypotheses(poses, pre, centre, d, cc)
    assert n - 3 not in kept and n - 2 not in kept and len(kept) == cc.max_hypotheses
    added = segment_clusters(poses, pre, groups, kept, centre, d, cc)
    assert added == [n - 3]                          # one per cluster; the copy of a kept pose is not added
    assert segment_clusters(poses, pre, np.full(n, -1), kept, centre, d, cc) == []


def test_a_partly_hidden_part_gets_a_right_start_from_its_segment(cfgs):
    """Tuning seed 1010 (never reported): ITODD 08, 48 % hidden. The whole scene's votes hold a
    right pose, but it ranks below hundreds of poses on the neighbours' faces and no right pose
    reaches the rendered check; its segment's own votes put one among the candidates given an
    ICP pass. (The stages before the ICP are deterministic.)"""
    from cell.bench.clutter import _Part, _targets
    from cell.perception.clutter import generate_scene

    ccfg, lcfg = cfgs
    scene = generate_scene(1010, ccfg)
    o = next(x for x in _targets(scene, ccfg.bench) if x.name == "industrial/itodd_obj_08")
    assert 0.3 < o.occlusion < 0.5
    part = _Part(o.name, lcfg)
    on = dataclasses.replace(lcfg, candidates=dataclasses.replace(lcfg.candidates, segment_link_steps=1.5))

    def right(cfg):
        return candidates_until_chosen(scene, part, cfg, o.object2camera, ("votes", "hyps", "chosen"))

    off = dataclasses.replace(lcfg, candidates=dataclasses.replace(lcfg.candidates, segment_link_steps=0.0))
    groups, e = right(off)
    assert np.all(groups < 0) and (e["votes"] < 0.1).any() and not (e["hyps"] < 0.1).any()
    groups, e = right(on)
    assert (groups >= 0).any() and (e["chosen"] < 0.1).any()
