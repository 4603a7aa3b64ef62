"""Clutter localisation, issue 16 session 21: the scene segments cut where the colour changes
(ppf.scene_segments ``colours``), and the whole scene's references paired within their own
segment (ppf.vote ``partner_labels``, ``candidates.segment_restrict_votes``)."""

import dataclasses

import numpy as np

from clutter_helpers import cfgs  # noqa: F401  (a fixture)

STEP = 0.006
HALF = (0.03, 0.02, 0.015)                        # the small box [m]: 60 x 40 x 30 mm
BIG_HALF = (0.10, 0.08, 0.03)                     # its flush neighbour: 200 x 160 x 60 mm


def _box_surface(half, rng, noise):
    """Points (N, 3) on a box's surface every STEP and their outward unit normals (N, 3), with
    ``noise`` (rad-ish) added to the normals (the scene's estimated normals are noisy)."""
    g = np.stack(np.meshgrid(*[np.arange(-h, h + 1e-9, STEP) for h in half], indexing="ij"), axis=-1).reshape(-1, 3)
    on = np.abs(np.abs(g) - np.asarray(half)) < 1e-9
    g, on = g[on.any(axis=1)], on[on.any(axis=1)]
    n = np.where(on, np.sign(g), 0.0) + rng.normal(scale=noise, size=g.shape)
    return g, n / np.linalg.norm(n, axis=1)[:, None]


def _flush_scene():
    """A small box seen from the camera at the origin (0.7 m), one half hidden by a nearer part
    (its points at x > 0 removed), with a big box flush against it whose top face is level with
    its own: the seam is neither a depth gap nor a concave crease, only the colour changes.
    Returns the model's points / normals, the scene's points / normals / RGB, how many scene
    points are the small box's (the first ones), and its true object2camera."""
    rng = np.random.default_rng(1)
    mp, mn = _box_surface(HALF, rng, 0.0)
    c, s = np.cos(0.5), np.sin(0.5)
    rot = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]]) @ np.diag([1.0, -1.0, -1.0])
    t = np.array([0.0, 0.0, 0.7])
    toward = np.array([0.0, 0.0, -1.0])
    sp, sn = _box_surface(HALF, rng, 0.05)
    p, n = sp @ rot.T + t, sn @ rot.T
    keep = (n @ toward > 0.3) & ((sp @ rot.T)[:, 0] <= 0.0)
    p, n = p[keep] + rng.normal(scale=0.001, size=(int(keep.sum()), 3)), n[keep]
    bp, bn = _box_surface(BIG_HALF, rng, 0.05)
    bp = bp + [-HALF[0] - BIG_HALF[0] - 0.003, 0.0, t[2] - HALF[2] + BIG_HALF[2]]
    keep = bn @ toward > 0.3
    bp, bn = bp[keep], bn[keep]
    rgb = np.vstack([np.tile([200, 40, 40], (len(p), 1)), np.tile([40, 40, 200], (len(bp), 1))])
    o2c = np.eye(4)
    o2c[:3, :3], o2c[:3, 3] = rot, t
    return mp, mn, np.vstack([p, bp]), np.vstack([n, bn]), rgb, len(p), o2c


def _errors(mp, votes, o2c):
    """ADD (in diameters) of each vote against ``o2c`` modulo the box's three 180-degree turns."""
    d = 2 * np.linalg.norm(HALF)
    turns = [np.diag(x) for x in ([1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1])]
    return np.array([min(np.linalg.norm(mp @ p[:3, :3].T + p[:3, 3] - mp @ (o2c[:3, :3] @ s).T - o2c[:3, 3],
                                        axis=1).mean() for s in turns) / d for _, p in votes])


def test_segments_are_cut_where_the_colour_changes_not_where_the_shading_does():
    from cell.perception.ppf import scene_segments

    _, _, pts, nrm, rgb, k, _ = _flush_scene()
    flat = scene_segments(pts, nrm, 1.5 * STEP, 0.35)
    assert len(np.unique(flat[:k])) == 1 and flat[0] == flat[k]            # flush: one segment by depth and normals
    lab = scene_segments(pts, nrm, 1.5 * STEP, 0.35, rgb, 0.03, 45)
    assert len(np.unique(lab[:k])) == 1 and len(np.unique(lab[k:])) == 1 and lab[0] != lab[k]
    shaded = rgb * np.where(np.arange(len(rgb)) % 2 == 0, 1.0, 0.5)[:, None]   # same chroma, half the light
    assert (scene_segments(pts, nrm, 1.5 * STEP, 0.35, shaded, 0.03, 45) == lab).all()
    dark = np.where(np.arange(len(rgb))[:, None] < k, [20, 25, 30], rgb)        # a dark part beside a bright one
    lab = scene_segments(pts, nrm, 1.5 * STEP, 0.35, dark, 0.03, 45)
    assert lab[0] != lab[k] and len(np.unique(lab[:k])) == 1
    assert (scene_segments(pts, nrm, 1.5 * STEP, 0.35, rgb, 0.0, 45) == flat).all()   # 0: off


def test_votes_within_the_segment_find_the_half_hidden_box_that_the_whole_scene_outvotes():
    """Each point of the small box as a reference, its best accumulator cell: paired with the
    whole scene, the flush neighbour's pairs outvote the box's own (a right peak for at most 2 of
    its references); paired within its colour segment, several are right."""
    from cell.perception.ppf import PPFModel, scene_segments, vote

    mp, mn, pts, nrm, rgb, k, o2c = _flush_scene()
    model = PPFModel(mp, mn, STEP, 30, 2 * np.linalg.norm(HALF))
    refs = np.arange(k)
    lab = scene_segments(pts, nrm, 1.5 * STEP, 0.35, rgb, 0.03, 45)
    whole = _errors(mp, vote(model, pts, nrm, refs, 30, 1), o2c)
    within = _errors(mp, vote(model, pts, nrm, refs, 30, 1, lab), o2c)
    assert (whole < 0.1).sum() <= 2 and (within < 0.1).sum() >= 3 * max(1, (whole < 0.1).sum())
    # every label -1 ("too small a segment: pair with all") or one label for all: the whole scene's votes
    same = vote(model, pts, nrm, refs, 30, 1, np.full(len(pts), -1))
    assert np.allclose(_errors(mp, same, o2c), whole)
    assert np.allclose(_errors(mp, vote(model, pts, nrm, refs, 30, 1, np.zeros(len(pts), np.int64)), o2c), whole)


def test_restricted_votes_are_off_by_default_and_change_the_votes_when_on(cfgs):
    """``segment_restrict_votes`` off: the configuration votes as main; on (with the colour cut),
    the whole scene's votes of a generated tuning scene change and no segment votes are added
    when ``segment_references`` is 0."""
    from cell.perception.clutter import generate_scene
    from cell.perception.scene_match import _SceneView

    from clutter_helpers import clutter_part

    ccfg, lcfg = cfgs
    cc = lcfg.candidates
    assert not cc.segment_restrict_votes and cc.segment_chroma_max == 0.0
    scene = generate_scene(1001, ccfg)
    tpl = clutter_part("tless/tless_obj_06", lcfg)
    off = _SceneView(scene.frame, lcfg, None, None, {}).hypotheses(tpl, {})
    on_cfg = dataclasses.replace(lcfg, candidates=dataclasses.replace(
        cc, segment_link_steps=1.5, segment_chroma_max=0.03, segment_restrict_votes=True, segment_references=0))
    on = _SceneView(scene.frame, on_cfg, None, None, {}).hypotheses(tpl, {})
    assert (off[1] < 0).all() and (on[1] < 0).all()
    assert len(on[0]) != len(off[0]) or not np.allclose(on[0], off[0])
