"""Clutter localisation, issue 16 session 15: the refined detections' confidence recalibrated on
a finer render (`answer_features`, `answer_confidence`, `decision.answer_*`)."""

import dataclasses

import numpy as np
import pytest

from clutter_helpers import cfgs, clutter_part as _part  # noqa: F401  (cfgs is a fixture)


def _scene(tpl, z=0.7):
    """The part at ``z`` in front of a table 20 cm behind it, its depth as rendered (no noise)."""
    from drivers.camera.base import Intrinsics
    from cell.perception.scene_match import _render_grid

    intr = Intrinsics(width=640, height=480, fx=615.0, fy=615.0, cx=320.0, cy=240.0)
    pose = np.eye(4)
    pose[:3, 3] = -tpl.centre + [0.0, 0.0, z]
    depth = np.full((intr.height, intr.width), z + 0.2)
    part = _render_grid(tpl, pose, intr, 0, intr.width, 0, intr.height, 1)
    depth[part > 0] = part[part > 0]
    return intr, pose, depth, part


def test_a_right_pose_has_a_tight_fit_and_its_outline_on_a_depth_edge(cfgs):
    """At its true pose over a table 20 cm behind, the part fits to the sensor noise (residual
    about 0, every seen pixel tight) and its outline ring shows the table behind it (a depth edge);
    with a constant 3 mm sensor bias the residual, taken about its median, stays the same. The
    same part with a flush neighbour at its depth all round has its outline on no depth edge."""
    from cell.perception.scene_match import answer_features

    tpl = _part("ycb/004_sugar_box", cfgs[1])
    intr, pose, depth, part = _scene(tpl)
    f = answer_features(tpl, pose, depth, intr, cfgs[1])
    assert f["residual"] < 0.05 and f["tight_fit"] > 0.99
    assert f["outline_edge"] > 0.9 and f["outline_front"] == 0.0
    biased = answer_features(tpl, pose, depth + 0.003 * (depth > 0), intr, cfgs[1])
    assert biased["residual"] < 0.05 and biased["tight_fit"] > 0.99
    flush = depth.copy()
    flush[part == 0] = float(np.median(part[part > 0]))
    assert answer_features(tpl, pose, flush, intr, cfgs[1])["outline_edge"] < 0.2


def test_a_pose_across_another_surface_leaves_a_residual(cfgs):
    """The part's pose turned 20° about the view ray's normal, laid on a flat surface where the
    part's front face is: most of it still fits within tau(z), but the depth errors about their
    median are well above the sensor noise, and fewer pixels fit tightly."""
    from scipy.spatial.transform import Rotation

    from cell.perception.scene_match import answer_features

    tpl = _part("ycb/004_sugar_box", cfgs[1])
    intr, pose, depth, part = _scene(tpl)
    right = answer_features(tpl, pose, depth, intr, cfgs[1])
    tilted = pose.copy()
    c = pose[:3, :3] @ tpl.centre + pose[:3, 3]
    r = Rotation.from_rotvec(np.radians(20) * np.array([1.0, 0.0, 0.0])).as_matrix()
    tilted[:3, :3] = r @ pose[:3, :3]
    tilted[:3, 3] = c - tilted[:3, :3] @ tpl.centre
    wrong = answer_features(tpl, tilted, depth, intr, cfgs[1])
    assert wrong["residual"] > right["residual"] + 0.3
    assert wrong["tight_fit"] < right["tight_fit"] - 0.1


def test_the_recalibrated_confidence_follows_the_answer_features(cfgs):
    """The recalibration is monotone in the first-stage confidence, rises with the outline on a
    depth edge and the tight fit, falls with the residual and the outline under another surface
    (the signs of the fitted weights), and is what a refined detection carries."""
    from cell.perception.scene_match import Detection, _recalibrated, answer_confidence

    dc = cfgs[1].decision
    f = {"residual": 0.4, "outline_edge": 0.5, "outline_front": 0.05, "tight_fit": 0.95}
    c = answer_confidence(0.6, f, dc)
    assert answer_confidence(0.7, f, dc) > c > answer_confidence(0.5, f, dc)
    assert answer_confidence(0.6, {**f, "outline_edge": 0.8}, dc) > c
    assert answer_confidence(0.6, {**f, "tight_fit": 1.0}, dc) > c
    assert answer_confidence(0.6, {**f, "residual": 0.6}, dc) < c
    assert answer_confidence(0.6, {**f, "outline_front": 0.3}, dc) < c
    tpl = _part("ycb/004_sugar_box", cfgs[1])
    intr, pose, depth, _ = _scene(tpl)
    d = _recalibrated(tpl, Detection(pose, score=0.97, visible_fraction=0.9, confidence=0.6), depth, intr,
                      cfgs[1], None)
    assert d.outline_edge > 0.9 and d.confidence > 0.6
    assert d.confidence == pytest.approx(answer_confidence(0.6, {k: getattr(d, k) for k in f}, dc))


def test_the_answer_weights_must_match_the_features(cfgs):
    from cell.perception.scene_match import N_ANSWER_FEATURES, ClutterLocalisationConfig

    lc = cfgs[1]
    assert len(lc.decision.answer_weights) == N_ANSWER_FEATURES
    short = dataclasses.replace(lc.decision, answer_weights=tuple(lc.decision.answer_weights[:-1]))
    with pytest.raises(ValueError, match="answer_weights"):
        ClutterLocalisationConfig(lc.features, lc.candidates, lc.verify, lc.appearance, lc.refine, short)


def test_calibrate_answer_recovers_weights_that_separate_right_from_wrong():
    """`--calibrate-answer`'s fit (`fit_answer_weights`, `with_answer_weights`) on synthetic asks:
    the first-stage logit does not tell the right detection from the wrong one (both drawn alike),
    the answer features do (a right pose: a low residual, its outline on a depth edge, not under a
    surface, a tight fit). The fit gives each feature the sign that separates them, and re-ranked
    by the fitted weights the right detection comes first in nearly every ask."""
    from cell.bench.clutter import fit_answer_weights, with_answer_weights
    from cell.perception.scene_match import N_ANSWER_FEATURES, Detection, answer_design

    rng = np.random.default_rng(5)
    asks = []
    for i in range(150):
        dets, rows, y = [], [], []
        for right in (False, True):  # the wrong one first: the first stage ranks it as high
            f = {"residual": rng.normal(0.35 if right else 0.55, 0.07),
                 "outline_edge": rng.uniform(0.3, 0.8) if right else rng.uniform(0.0, 0.45),
                 "outline_front": rng.uniform(0.0, 0.08) if right else rng.uniform(0.03, 0.35),
                 "tight_fit": rng.uniform(0.85, 1.0) if right else rng.uniform(0.65, 0.93)}
            c = float(rng.uniform(0.3, 0.7))
            dets.append(Detection(np.eye(4), score=0.9, visible_fraction=0.8, confidence=c))
            rows.append(answer_design(c, f))
            y.append(float(right))
        asks.append((None, 1000 + i, None, None, dets, np.array(y), np.array(rows)))
    # an ask without refined detections (found nothing) takes no part
    asks.append((None, 999, None, None, [], np.zeros(0), np.zeros((0, N_ANSWER_FEATURES))))
    w = fit_answer_weights(asks)
    asks.pop()
    assert w.shape == (N_ANSWER_FEATURES,) and np.all(np.isfinite(w))
    assert w[2] < 0 and w[3] > 0 and w[4] < 0 and w[5] > 0   # residual, edge, front, tight fit
    def right_first(weights):
        """Share of the asks whose detection ranked first by ``weights`` is the right one."""
        ranked = with_answer_weights(asks, weights)
        return np.mean([np.isclose(r[2][0].confidence, 1 / (1 + np.exp(-a[6][1] @ weights)))
                        for r, a in zip(ranked, asks)])

    assert right_first(w) > 0.9
    alone = np.zeros(N_ANSWER_FEATURES)
    alone[1] = 1.0  # the first stage alone ranks them no better than chance
    assert right_first(alone) < 0.7


def _with_crease(lc, deg=25.0):
    """``lc`` with the session-19 crease test on at ``deg`` (shipped off: ``outline_crease_deg`` 0)."""
    return dataclasses.replace(lc, decision=dataclasses.replace(lc.decision, outline_crease_deg=deg))


def _face_scene(tpl):
    """The cracker box 0.7 m away, its large face towards the camera (93 % of its render), and the
    plane of that face (fitted to its rendered points): ``(intr, pose, part render, plane depth)``."""
    from scipy.spatial.transform import Rotation

    from drivers.camera.base import Intrinsics
    from cell.perception.scene_match import _render_grid

    intr = Intrinsics(width=640, height=480, fx=615.0, fy=615.0, cx=320.0, cy=240.0)
    pose = np.eye(4)
    pose[:3, :3] = Rotation.from_rotvec([np.pi / 2, 0.0, 0.0]).as_matrix()
    pose[:3, 3] = -pose[:3, :3] @ tpl.centre + [0.0, 0.0, 0.7]
    part = _render_grid(tpl, pose, intr, 0, intr.width, 0, intr.height, 1)
    vv, uu = np.mgrid[0:intr.height, 0:intr.width]
    ray = np.stack([(uu - intr.cx) / intr.fx, (vv - intr.cy) / intr.fy, np.ones(uu.shape)], axis=-1)
    face = (part > 0) & (part < part[part > 0].min() + 0.003)
    pts = ray[face] * part[face][:, None]
    c = pts.mean(axis=0)
    n = np.linalg.svd(pts - c)[2][2]
    return intr, pose, part, (n @ c) / (ray @ n)


def _surrounded(part, plane, intr, slope):
    """Depth (H, W): the part's render, and around it a surface that starts on the plane of its
    face at its outline and recedes from that plane at ``slope`` (depth per lateral distance): 0
    continues the part's face (a pose pasted into a larger face), 1.7 / 3 bend away by 60° / 72°
    (a neighbour flush against the part at a crease)."""
    from scipy.ndimage import distance_transform_edt

    dist = distance_transform_edt(part == 0) * float(np.median(part[part > 0])) / intr.fx
    depth = plane + slope * dist
    depth[part > 0] = part[part > 0]
    return depth


def test_unbent_tells_a_flush_neighbour_from_a_larger_face(cfgs):
    """Session 19: the surface around the part goes on at its depth in each scene (no depth edge at
    the outline), so the outline continuation cannot tell them apart; where it keeps the part's
    face's normal (a larger face the pose is pasted into) most of it is `unbent`, where it bends at
    a crease (a neighbour flush with the part) little is, the less the sharper the crease. (Not 1
    for the face: the ring's normals are taken over a few pixels that reach the box's bevelled
    edges.) With `outline_crease_deg` 0 the feature is off (1)."""
    from cell.perception.scene_match import answer_features

    lc = _with_crease(cfgs[1])
    tpl = _part("ycb/003_cracker_box", lc)
    intr, pose, part, plane = _face_scene(tpl)
    f = {sl: answer_features(tpl, pose, _surrounded(part, plane, intr, sl), intr, lc) for sl in (0.0, 1.7, 3.0)}
    assert all(x["outline_edge"] < 0.35 for x in f.values())
    assert f[0.0]["unbent"] > 0.6
    assert f[1.7]["unbent"] < f[0.0]["unbent"] - 0.25
    assert f[3.0]["unbent"] < 0.3
    off = _with_crease(lc, 0.0)
    assert answer_features(tpl, pose, _surrounded(part, plane, intr, 3.0), intr, off)["unbent"] == 1.0


def test_the_answer_discounts_only_a_continuation_that_bends(cfgs):
    """The first-stage confidence at the answer (`answer_first_stage`): unchanged when the whole
    continuation is unbent, its logit raised by the continuation weights times the bent part
    otherwise; and a refined detection beside a creased neighbour is recalibrated from it."""
    from cell.perception.scene_match import Detection, _recalibrated, answer_confidence, answer_first_stage

    lc = _with_crease(cfgs[1])
    w = lc.decision.confidence_weights
    d = Detection(np.eye(4), score=0.9, visible_fraction=0.8, continuation=0.2, colour_continuation=0.05)
    assert answer_first_stage(0.4, dataclasses.replace(d, unbent=1.0), lc.decision) == 0.4
    half = answer_first_stage(0.4, dataclasses.replace(d, unbent=0.5), lc.decision)
    logit = lambda c: np.log(c / (1 - c))
    assert logit(half) - logit(0.4) == pytest.approx(-w[4] * 0.1, rel=1e-9)   # colour 0.05 <= 0.1: unchanged
    none = answer_first_stage(0.4, dataclasses.replace(d, unbent=0.0), lc.decision)
    assert logit(none) - logit(0.4) == pytest.approx(-w[4] * 0.2 - w[7] * 0.05, rel=1e-9)
    tpl = _part("ycb/003_cracker_box", lc)
    intr, pose, part, plane = _face_scene(tpl)
    depth = _surrounded(part, plane, intr, 3.0)
    det = Detection(pose, score=0.8, visible_fraction=0.9, confidence=0.5, continuation=0.3)
    r = _recalibrated(tpl, det, depth, intr, lc, None)
    f = {k: getattr(r, k) for k in ("residual", "outline_edge", "outline_front", "tight_fit")}
    assert r.unbent < 0.3
    assert r.confidence == pytest.approx(answer_confidence(answer_first_stage(0.5, r, lc.decision), f, lc.decision))
    assert r.confidence > answer_confidence(0.5, f, lc.decision)
