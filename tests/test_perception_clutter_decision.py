"""Clutter localisation, issue 16 session 9: equivalent twins are one answer, the outline ring
does not continue across an occluder in front, the table check's tolerance grows with z²."""

import dataclasses

import numpy as np
import pytest
import yaml

from clutter_helpers import cfgs, clutter_part as _part  # noqa: F401  (cfgs is a fixture)


def _turn(axis, deg, centre):
    from scipy.spatial.transform import Rotation

    t = np.eye(4)
    t[:3, :3] = Rotation.from_rotvec(np.radians(deg) * np.asarray(axis, float)).as_matrix()
    t[:3, 3] = centre - t[:3, :3] @ centre
    return t


def test_equivalents_are_the_plan_stage_symmetries(cfgs):
    """The localiser's equivalent turns are those the plan stage swaps a pose for (same settings
    in config/perception.yaml and config/cell.yaml grasp.symmetric, same turns): for the pudding
    box its 180° twins (not exact symmetries), for the mug the identity only (its handle). Since
    session 16 the localiser's list may go on with refined turns the plan stage's scan misses
    (the wood block, test_the_wood_blocks_end_over_end_turn_is_one_answer); its first turns are
    the plan stage's, and for these two parts there are no others."""
    from cell.config import CELL_YAML
    from cell.configs import load_all
    from cell.grasp.variant_config import SymmetricPlanConfig
    from cell.grasp.variants import planning_symmetries
    from cell.model.object import load_object
    from cell.perception.clutter import objects_root

    dc = cfgs[1].decision
    sym = SymmetricPlanConfig(**yaml.safe_load(CELL_YAML.read_text())["grasp"]["symmetric"])
    assert (dc.equivalent_tolerance_m, dc.equivalent_max_deviation_m, dc.equivalent_quantile) == (
        sym.tolerance_m, sym.max_deviation_m, sym.deviation_quantile)
    for name, n_min, n_max in [("ycb/008_pudding_box", 2, 8), ("ycb/025_mug", 1, 1)]:
        tpl = _part(name, cfgs[1])
        model = load_object(objects_root() / f"{name}.ply", load_all(CELL_YAML).planner.object_sampling)
        plan = planning_symmetries(model, sym)
        assert n_min <= len(tpl.equivalents) <= n_max, name
        assert len(tpl.equivalents) == len(plan)
        assert all(np.allclose(a, b) for a, b in zip(tpl.equivalents, plan))
    pudding = _part("ycb/008_pudding_box", cfgs[1])
    assert len(pudding.symmetries) == 1 < len(pudding.equivalents)  # near twins, not symmetries


def _det(o2c, conf):
    from cell.perception.scene_match import Detection

    return Detection(o2c, score=0.95, visible_fraction=0.6, confidence=conf)


def test_an_equivalent_twin_is_one_answer_a_different_pose_is_ambiguous(cfgs):
    from cell.perception.errors import PoseAmbiguous
    from cell.perception.scene_match import _decide, _pose_distance

    tpl = _part("ycb/008_pudding_box", cfgs[1])
    dc = cfgs[1].decision
    best = np.eye(4)
    best[:3, 3] = [0.02, -0.01, 0.7]
    twin = best @ tpl.equivalents[1]
    # the twin is a different pose by the exact symmetries (the session-8 test) ...
    assert _pose_distance(tpl, best, twin) > dc.distinct_diameters * tpl.diameter
    r = _decide(tpl, [_det(best, 0.93), _det(twin, 0.92)], 100, dc, False, 0.1, {})
    assert np.allclose(r.object2camera, best) and r.margin == 1.0
    # ... a pose turned 90° about the box's long axis is no equivalent: ambiguous
    other = best @ _turn([0, 0, 1], 90, tpl.centre)
    assert _pose_distance(tpl, best, other, tpl.equivalents) > dc.distinct_diameters * tpl.diameter
    with pytest.raises(PoseAmbiguous) as e:
        _decide(tpl, [_det(best, 0.93), _det(other, 0.92)], 100, dc, False, 0.1, {})
    assert e.value.detail["margin"] == pytest.approx(0.01)
    # with the exact symmetries as the equivalents (session 8) the twin was ambiguous
    tpl.equivalents, saved = tpl.symmetries, tpl.equivalents
    try:
        with pytest.raises(PoseAmbiguous):
            _decide(tpl, [_det(best, 0.93), _det(twin, 0.92)], 100, dc, False, 0.1, {})
    finally:
        tpl.equivalents = saved


def test_outline_does_not_continue_across_an_occluder_in_front(cfgs):
    """A flat 'part' render 0.7 m away; on the right a curved occluder 20 mm in front hides the
    part's right end and, curving back, goes on beyond it within tau of the part's depth (like the
    real frame's mustard bottle before the cracker box): without ``ring_needs_fit`` its pixels
    there count as continuation, with it they do not. A surface that goes on from fitting pixels (the part pasted into a larger
    face) still counts."""
    from cell.perception.scene_match import visible_surface_score

    vc = cfgs[1].verify
    assert vc.ring_needs_fit
    h, w = 60, 80
    rendered = np.zeros((h, w))
    rendered[20:40, 20:60] = 0.70
    depth = np.full((h, w), 0.90)          # background far behind
    depth[20:40, 20:60] = 0.70             # the part, seen
    depth[10:50, 50:60] = 0.680            # occluder 20 mm in front of the part's right end ...
    depth[10:50, 60:75] = 0.695            # ... and beyond the outline within tau of its depth
    on = visible_surface_score(depth, (0, 0, 1), rendered, vc)
    off = visible_surface_score(depth, (0, 0, 1), rendered, dataclasses.replace(vc, ring_needs_fit=False))
    assert off["continuation"] > 0.1 and on["continuation"] == 0.0
    assert on["occluded"] > 0 and on["fit"] > 0
    pasted = np.full((h, w), 0.70)          # the part's face continues everywhere around it
    assert visible_surface_score(pasted, (0, 0, 1), rendered, vc)["continuation"] > 0.9


def test_table_tolerance_grows_with_depth(cfgs):
    """A part's lowest points 12 mm below the support plane: inside the table at 0.3 m (tau 6.9 mm),
    not at 1.03 m (tau 16.6 mm, the real YCB-V cracker box's hidden bottom at its true pose)."""
    from drivers.camera.base import Intrinsics
    from cell.perception.scene_match import _below_table

    tpl = _part("ycb/004_sugar_box", cfgs[1])
    vc = cfgs[1].verify
    intr = Intrinsics(width=640, height=480, fx=615.0, fy=615.0, cx=320.0, cy=240.0, depth_scale=1000.0)
    shares = []
    for z in (0.3, 1.03):
        pose = np.eye(4)
        pose[:3, 3] = [0.0, 0.0, z] - tpl.centre
        pts = tpl.below_points + pose[:3, 3]
        # plane y = (lowest point) - 12 mm with its normal -y (towards the camera): distance -y + offset
        plane = (np.array([0.0, -1.0, 0.0]), float(pts[:, 1].max()) - 0.012, cfgs[1].features.keep_above_m, intr)
        shares.append(_below_table(tpl, pose[None], plane, vc)[0])
    assert shares[0] > vc.table_penetration_share and shares[1] == 0.0


def test_batched_vote_poses_equal_the_single_pose_formula():
    from cell.perception.ppf import PPFModel, _pose, _poses, _to_x_axis

    rng = np.random.default_rng(3)
    pts = rng.normal(size=(40, 3)) * 0.03
    nrm = rng.normal(size=(40, 3))
    nrm /= np.linalg.norm(nrm, axis=1)[:, None]
    m = PPFModel(pts, nrm, 0.008, 30, 0.12)
    s_n = rng.normal(size=(7, 3))
    s_n /= np.linalg.norm(s_n, axis=1)[:, None]
    rot_s, s_r = _to_x_axis(s_n), rng.normal(size=(7, 3))
    m_i, alpha = rng.integers(0, 40, 7), rng.uniform(-np.pi, np.pi, 7)
    batch = _poses(m, m_i, s_r, rot_s, alpha)
    for k in range(7):
        assert np.allclose(batch[k], _pose(m, int(m_i[k]), s_r[k], rot_s[k], float(alpha[k])), atol=1e-12)


def test_clustering_caps_the_hypotheses_of_one_region(cfgs):
    """Many distinct pose clusters on one neighbour (best quick check) and the truth's elsewhere
    (ranked below them): the region cap lets the truth's cluster in; without it (cap = max) the
    neighbour's clusters take every slot."""
    from scipy.spatial.transform import Rotation

    from cell.perception.scene_match import cluster_hypotheses

    cc = cfgs[1].candidates
    d, centre = 0.2, np.zeros(3)
    poses = []
    for k in range(3 * cc.max_hypotheses):       # distinct clusters (rotations 30 deg apart) at one place
        p = np.eye(4)
        p[:3, :3] = Rotation.from_rotvec([0, 0, np.radians(30) * (k // 3)]).as_matrix() @ \
            Rotation.from_rotvec([np.radians(30) * (k % 3), 0, 0]).as_matrix()
        p[:3, 3] = [0.01 * np.cos(k), 0.01 * np.sin(k), 0.8]
        poses.append(p)
    truth = np.eye(4)
    truth[:3, 3] = [0.3, 0.0, 0.8]
    poses.append(truth)
    poses = np.array(poses)
    pre = np.linspace(1.0, 0.5, len(poses))        # the truth ranked last
    kept = cluster_hypotheses(poses, pre, centre, d, cc)
    assert len(poses) - 1 in kept and len(kept) <= cc.max_hypotheses
    assert sum(k < len(poses) - 1 for k in kept) <= cc.region_hypotheses
    flat = cluster_hypotheses(poses, pre, centre, d, dataclasses.replace(cc, region_hypotheses=cc.max_hypotheses))
    assert len(poses) - 1 not in flat and len(flat) == cc.max_hypotheses


def test_compiled_voting_equals_the_numpy_voting():
    """The compiled PPF voting (ppf._vote_kernel) gives every reference point the same peak
    vote counts as the numpy voting, and the same poses where the peak cells are not tied."""
    from cell.perception.ppf import PPFModel, vote, vote_numpy

    rng = np.random.default_rng(5)
    # a box-like model and a scene holding it turned and shifted, plus noise points
    g = np.stack(np.meshgrid(*[np.linspace(-0.04, 0.04, 7)] * 3), axis=-1).reshape(-1, 3)
    pts = g[np.abs(g).max(axis=1) > 0.035]
    nrm = np.where(np.abs(pts) == np.abs(pts).max(axis=1, keepdims=True), np.sign(pts), 0.0)
    # perturbed normals: exactly perpendicular ones put the angle features on bin edges, where
    # one rounding of a dot product (einsum's or the kernel's) decides the bin
    nrm = nrm + rng.normal(scale=0.05, size=nrm.shape)
    nrm /= np.linalg.norm(nrm, axis=1)[:, None]
    m = PPFModel(pts, nrm, 0.008, 30, 0.14)
    c, s = np.cos(0.4), np.sin(0.4)
    rot = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    spts = np.vstack([pts @ rot.T + [0.01, 0.02, 0.7], rng.uniform(-0.1, 0.1, (30, 3)) + [0, 0, 0.7]])
    snrm = np.vstack([nrm @ rot.T, rng.normal(size=(30, 3))])
    snrm /= np.linalg.norm(snrm, axis=1)[:, None]
    refs = np.arange(0, len(spts), 3)
    a, b = vote(m, spts, snrm, refs, 30, 3), vote_numpy(m, spts, snrm, refs, 30, 3)
    assert len(a) == len(b) > 0
    assert sorted(v for v, _ in a) == sorted(v for v, _ in b)
    pb = np.stack([p for _, p in b])
    same = [np.abs(pb - p).reshape(len(pb), -1).max(axis=1).min() < 1e-9 for _, p in a]
    assert np.mean(same) > 0.5


def test_a_rival_is_another_pose_at_the_same_place(cfgs):
    """Session 10: a pose of the part ~1 d away within the margin is another instance (or another
    object of the same shape, the real frame's drill box beside the cracker box), not an
    ambiguity: the more confident is the answer. The same pose turned 90° at the same place stays
    `ambiguous`."""
    from cell.perception.errors import PoseAmbiguous
    from cell.perception.scene_match import _decide

    tpl = _part("ycb/008_pudding_box", cfgs[1])
    dc = cfgs[1].decision
    best = np.eye(4)
    best[:3, 3] = [0.02, -0.01, 0.7]
    far = best.copy()
    far[:3, 3] += [tpl.diameter, 0.0, 0.0]
    assert 1.0 > dc.instance_centre_diameters
    r = _decide(tpl, [_det(best, 0.93), _det(far, 0.92)], 100, dc, False, 0.1, {})
    assert np.allclose(r.object2camera, best) and r.margin == 1.0
    turned = best @ _turn([0, 0, 1], 90, tpl.centre)
    with pytest.raises(PoseAmbiguous):
        _decide(tpl, [_det(best, 0.93), _det(far, 0.92), _det(turned, 0.90)], 100, dc, False, 0.1, {})


def test_an_answer_over_a_depth_hole_is_refused(cfgs):
    """Session 10: a confident detection whose render is mostly without depth (unknown share
    above max_unknown_share) is not an answer; with the same confidence and depth on its pixels it is."""
    from cell.perception.errors import PartNotFound
    from cell.perception.scene_match import Detection, _decide

    tpl = _part("ycb/008_pudding_box", cfgs[1])
    dc = cfgs[1].decision
    o2c = np.eye(4)
    o2c[:3, 3] = [0.0, 0.0, 0.7]
    unk = int(np.ceil(100 * dc.max_unknown_share / (1 - dc.max_unknown_share))) + 5
    hole = Detection(o2c, score=1.0, visible_fraction=0.3, confidence=0.95, fit=100, unknown=unk)
    with pytest.raises(PartNotFound):
        _decide(tpl, [hole], 100, dc, False, 0.1, {})
    seen = Detection(o2c, score=1.0, visible_fraction=0.3, confidence=0.95, fit=100, occluded=unk)
    assert np.allclose(_decide(tpl, [seen], 100, dc, False, 0.1, {}).object2camera, o2c)


def test_a_dark_parts_own_hole_is_answered(cfgs):
    """Session 11: the depth-hole gate refuses a render mostly without depth only when the hole
    goes on past its outline (most of the ring without depth too); a hole that ends at the
    outline, with depth around it, is a dark part's own and the detection is an answer."""
    from cell.perception.errors import PartNotFound
    from cell.perception.scene_match import Detection, _decide

    tpl = _part("ycb/008_pudding_box", cfgs[1])
    dc = cfgs[1].decision
    assert 0.0 < dc.max_ring_unknown_share < 1.0
    o2c = np.eye(4)
    o2c[:3, 3] = [0.0, 0.0, 0.7]
    unk = int(np.ceil(100 * dc.max_unknown_share / (1 - dc.max_unknown_share))) + 5
    args = dict(score=1.0, visible_fraction=0.3, confidence=0.95, fit=100, unknown=unk)
    own = Detection(o2c, ring_unknown=dc.max_ring_unknown_share - 0.05, **args)
    assert np.allclose(_decide(tpl, [own], 100, dc, False, 0.1, {}).object2camera, o2c)
    wider = Detection(o2c, ring_unknown=dc.max_ring_unknown_share + 0.05, **args)
    with pytest.raises(PartNotFound):
        _decide(tpl, [wider], 100, dc, False, 0.1, {})


def test_the_ring_unknown_share_is_measured_outside_the_outline(cfgs):
    """`visible_surface_score` reports the share of the outline ring without depth: 0 with depth
    all around the render, 1 when the hole around it is wider than the part."""
    from cell.perception.scene_match import visible_surface_score

    vc = cfgs[1].verify
    rendered = np.zeros((20, 20))
    rendered[6:14, 6:14] = 0.7
    depth = np.full((20, 20), 0.9)
    depth[6:14, 6:14] = 0.0  # the part's own pixels without depth
    assert visible_surface_score(depth, (0, 0, 1), rendered, vc)["ring_unknown"] == 0.0
    depth[2:18, 2:18] = 0.0  # the hole goes on past the outline
    assert visible_surface_score(depth, (0, 0, 1), rendered, vc)["ring_unknown"] == 1.0


def test_a_rival_elsewhere_refused_only_by_its_confidence_is_ambiguous(cfgs):
    """Session 11 (`distant_rivals`): a pose at another place within the margin that would pass
    but for its confidence makes the answer `ambiguous` (the truth at 0.78 beside a wrong pose on
    a neighbour at 0.85); one that passes is another instance, and one over a depth hole that
    goes on past its outline is no evidence."""
    from cell.perception.errors import PoseAmbiguous
    from cell.perception.scene_match import Detection, _decide

    tpl = _part("ycb/008_pudding_box", cfgs[1])
    dc = cfgs[1].decision
    assert dc.distant_rivals
    best = np.eye(4)
    best[:3, 3] = [0.02, -0.01, 0.7]
    far = best.copy()
    far[:3, 3] += [tpl.diameter, 0.0, 0.0]
    answer = Detection(best, score=0.97, visible_fraction=0.8, confidence=dc.min_confidence + 0.05, fit=150)
    below = Detection(far, score=0.95, visible_fraction=0.6, confidence=dc.min_confidence - 0.02, fit=90)
    with pytest.raises(PoseAmbiguous):
        _decide(tpl, [answer, below], 100, dc, False, 0.1, {})
    unk = int(np.ceil(90 * dc.max_unknown_share / (1 - dc.max_unknown_share))) + 5
    hole = Detection(far, score=0.95, visible_fraction=0.3, confidence=dc.min_confidence - 0.02, fit=90,
                     unknown=unk, ring_unknown=1.0)
    assert np.allclose(_decide(tpl, [answer, hole], 100, dc, False, 0.1, {}).object2camera, best)
    off = dataclasses.replace(dc, distant_rivals=False)
    assert np.allclose(_decide(tpl, [answer, below], 100, off, False, 0.1, {}).object2camera, best)


def test_the_compiled_kernels_are_loaded_with_the_template(cfgs):
    """Building a part's template loads the voting and clustering kernels (the service builds its
    templates at start, so no job pays numba's compile or cache load)."""
    from cell.perception import ppf

    _part("ycb/008_pudding_box", cfgs[1])
    assert ppf._vote_kernel.signatures and ppf.cluster_kernel.signatures


def test_the_diagnosis_replays_the_decision_at_each_operating_point(cfgs):
    """`--diagnose` replays `_decide` on stored detections: a right answer at confidence 0.8 with
    65 % of its render without depth and a wrong one at 0.9 count as 1 / 1 at (0.75, no gate),
    0 / 1 at (0.85, no gate) and 0 / 1 at (0.75, gate 0.6)."""
    from types import SimpleNamespace

    from cell.bench.clutter import replay_decision
    from cell.perception.scene_match import Detection, _pose_distance

    tpl = _part("ycb/008_pudding_box", cfgs[1])
    part = SimpleNamespace(tpl=tpl, error=lambda a, b: _pose_distance(tpl, a, b, tpl.equivalents))
    gt_a, gt_b = np.eye(4), np.eye(4)
    gt_a[:3, 3], gt_b[:3, 3] = [0.0, 0.0, 0.7], [0.2, 0.0, 0.7]
    wrong = gt_b.copy()
    wrong[:3, 3] += [0.1, 0.0, 0.0]
    right = Detection(gt_a.copy(), score=1.0, visible_fraction=0.3, confidence=0.8, fit=35, unknown=65)
    bad = Detection(wrong, score=1.0, visible_fraction=0.6, confidence=0.9, fit=100)
    asks = [(part, SimpleNamespace(object2camera=gt_a, occlusion=0.2), [right]),
            (part, SimpleNamespace(object2camera=gt_b, occlusion=0.6), [bad])]
    dc = cfgs[1].decision
    assert replay_decision(asks, dc, 0.75, 1.0, 0.1) == (1, 1, 1)
    assert replay_decision(asks, dc, 0.85, 1.0, 0.1) == (0, 1, 0)
    assert replay_decision(asks, dc, 0.75, 0.6, 0.1) == (0, 1, 0)


def test_a_rival_the_depth_refutes_where_it_differs_is_no_ambiguity(cfgs):
    """Session 14 (`refute_*`): a rival at the answer's place within the margin is rendered with
    the answer on one grid; where only the rival puts the part and the camera sees the table
    behind it (free space violated) the rival is refuted and the answer returned. When that
    region is hidden behind an occluder in front, the depth cannot tell the two apart: still
    `ambiguous`."""
    from drivers.camera.base import Intrinsics
    from cell.perception.errors import PoseAmbiguous
    from cell.perception.scene_match import (_decide, _render_grid, discriminating_evidence,
                                             rival_refuted)

    tpl = _part("ycb/036_wood_block", cfgs[1])
    dc, vc = cfgs[1].decision, cfgs[1].verify
    intr = Intrinsics(width=640, height=480, fx=615.0, fy=615.0, cx=320.0, cy=240.0)
    best = np.eye(4)
    best[:3, 3] = -tpl.centre + [0.0, 0.0, 0.7]
    rival = best.copy()
    rival[:3, 3] += best[:3, :3] @ np.array([0.25 * tpl.diameter, 0.0, 0.0])  # slid sideways, same place
    depth = np.full((intr.height, intr.width), 0.9)              # the table 20 cm behind the part
    part = _render_grid(tpl, best, intr, 0, intr.width, 0, intr.height, 1)
    depth[part > 0] = part[part > 0]
    ev = discriminating_evidence(tpl, best, rival, depth, intr, vc, dc.refute_rays)
    assert ev["a"]["violate"] == 0 and ev["b"]["violate"] >= dc.refute_violation_share * ev["b"]["px"] > 0
    assert rival_refuted(ev, vc.min_model_pixels, dc)
    assert not rival_refuted(discriminating_evidence(tpl, rival, best, depth, intr, vc, dc.refute_rays),
                             vc.min_model_pixels, dc)  # the other way round the answer violates

    def evidence(d):
        return lambda a, b: (discriminating_evidence(tpl, a, b, d, intr, vc, dc.refute_rays), vc.min_model_pixels)

    dets = [_det(best, 0.93), _det(rival, 0.90)]
    with pytest.raises(PoseAmbiguous):
        _decide(tpl, dets, 100, dc, False, 0.1, {})             # without the evidence: ambiguous
    assert np.allclose(_decide(tpl, dets, 100, dc, False, 0.1, {}, evidence(depth)).object2camera, best)
    hidden = depth.copy()
    only_rival = (_render_grid(tpl, rival, intr, 0, intr.width, 0, intr.height, 1) > 0) & (part == 0)
    hidden[only_rival] = 0.5                                      # an occluder in front of the rival's extra part
    with pytest.raises(PoseAmbiguous):
        _decide(tpl, dets, 100, dc, False, 0.1, {}, evidence(hidden))


def test_the_wood_blocks_end_over_end_turn_is_one_answer(cfgs):
    """Session 16 (tuning seeds 1009, 1011, 1019, 1027, 1036: `ambiguous`): the YCB wood block
    turned end over end about an axis a little off the scanned ones maps onto itself within
    ~1.5 mm; refined (``decision.equivalent_refine_*``) it is an equivalent, so the two poses are
    one answer. Without the refinement the plan stage's list lacks it and the two are ambiguous."""
    from cell.config import CELL_YAML
    from cell.configs import load_all
    from cell.grasp.variant_config import SymmetricPlanConfig
    from cell.grasp.variants import planning_symmetries
    from cell.model.object import load_object
    from cell.perception.clutter import objects_root
    from cell.perception.errors import PoseAmbiguous
    from cell.perception.scene_match import _decide, _pose_distance

    name = "ycb/036_wood_block"
    tpl = _part(name, cfgs[1])
    dc = cfgs[1].decision
    model = load_object(objects_root() / f"{name}.ply", load_all(CELL_YAML).planner.object_sampling)
    plan = planning_symmetries(model, SymmetricPlanConfig(**yaml.safe_load(CELL_YAML.read_text())["grasp"]["symmetric"]))
    assert all(np.allclose(a, b) for a, b in zip(tpl.equivalents, plan))
    added = tpl.equivalents[len(plan):]
    pts = np.asarray(model.points)
    long_axis = np.eye(3)[int(np.argmax(np.ptp(pts, axis=0)))]
    flips = [t for t in added if float(long_axis @ t[:3, :3] @ long_axis) < -0.95]
    assert flips
    best = np.eye(4)
    best[:3, 3] = [0.02, -0.01, 0.75]
    flipped = best @ flips[0]
    # a different pose modulo the plan stage's turns, one answer modulo the refined ones
    assert _pose_distance(tpl, best, flipped, plan) > dc.distinct_diameters * tpl.diameter
    r = _decide(tpl, [_det(best, 0.90), _det(flipped, 0.89)], 100, dc, False, 0.1, {})
    assert np.allclose(r.object2camera, best) and r.margin == 1.0
    tpl.equivalents, saved = plan, tpl.equivalents
    try:
        with pytest.raises(PoseAmbiguous):
            _decide(tpl, [_det(best, 0.90), _det(flipped, 0.89)], 100, dc, False, 0.1, {})
    finally:
        tpl.equivalents = saved


def test_the_foam_bricks_equivalents_compose_and_an_open_set_is_compared_by_orbits(cfgs):
    """Session 21 (tuning seed 1094, the foam brick returned 0.34 d off at 0.855 while a right
    detection had 0.853): "ADD modulo the equivalents" was not transitive. The answer differed
    from the right detection by one equivalent (a turn about the long axis) and the right one
    from the truth by another (the refined end-over-end turn); their product was in no list, so
    the answer was no rival's and the bench counted it wrong. (i) With
    ``equivalent_compose_rounds`` the list is closed under composition: the product, refined, passes
    the same surface tests and is an equivalent, so the answer is the truth's equivalent. (ii) With
    ``equivalent_orbits`` a set that is still open (here: main's list) cannot return a pose whose
    equivalents miss the truth's: the right detection is a rival and the answer is ``ambiguous``.
    Closed sets (the wood block's, the pudding box's) keep their twins one answer."""
    from cell.perception.errors import PoseAmbiguous
    from cell.perception.scene_match import _decide, _pose_distance, same_answer

    dc = cfgs[1].decision
    assert dc.equivalent_compose_rounds > 0
    old_dc = dataclasses.replace(dc, equivalent_compose_rounds=0, equivalent_orbits=False)
    old = _part("ycb/061_foam_brick", dataclasses.replace(cfgs[1], decision=old_dc))  # sessions 16-20
    lim = dc.distinct_diameters * old.diameter
    eq = old.equivalents
    # two equivalents whose product is no equivalent (12 of the 25 products of main's list)
    pairs = [(a, b) for a in eq for b in eq if _pose_distance(old, np.eye(4), a @ b, eq) > lim]
    assert pairs
    e1, e2 = pairs[0]
    truth = np.eye(4)
    truth[:3, 3] = [0.03, 0.01, 0.72]
    right = truth @ e1          # right modulo the equivalents ...
    answer = right @ e2         # ... and the answer one equivalent from it, two from the truth
    assert _pose_distance(old, right, truth, eq) <= lim < _pose_distance(old, answer, truth, eq)
    assert _pose_distance(old, answer, right, eq) <= lim
    dets = [_det(answer, 0.855), _det(right, 0.853)]
    # sessions 9-20: the right detection is the same answer, the wrong one is returned
    r = _decide(old, dets, 100, old_dc, False, 0.1, {})
    assert np.allclose(r.object2camera, answer) and r.margin == 1.0
    # (ii) the open set compared by orbits: a rival within the margin
    on = dataclasses.replace(old_dc, equivalent_orbits=True)
    assert not same_answer(old, answer, right, on)
    with pytest.raises(PoseAmbiguous) as e:
        _decide(old, dets, 100, on, False, 0.1, {})
    assert e.value.detail["margin"] == pytest.approx(0.002)
    # (i) the closed list: more turns, its products all equivalents, the answer the truth's equivalent
    new = _part("ycb/061_foam_brick", cfgs[1])
    closed = new.equivalents
    assert len(closed) > len(eq) and all(np.allclose(a, b) for a, b in zip(closed, eq))
    assert all(_pose_distance(new, np.eye(4), a @ b, closed) <= lim for a in closed for b in closed)
    assert _pose_distance(new, answer, truth, closed) <= lim
    r = _decide(new, dets, 100, dc, False, 0.1, {})
    assert np.allclose(r.object2camera, answer) and r.margin == 1.0
    # a closed set: every wood block / pudding box equivalent is one answer with the orbits
    dco = dataclasses.replace(dc, equivalent_orbits=True)
    for name in ("ycb/036_wood_block", "ycb/008_pudding_box"):
        t = _part(name, cfgs[1])
        for q in t.equivalents:
            assert same_answer(t, truth, truth @ q, dco), name
        r = _decide(t, [_det(truth, 0.90), _det(truth @ t.equivalents[-1], 0.89)], 100, dco, False, 0.1, {})
        assert np.allclose(r.object2camera, truth) and r.margin == 1.0
