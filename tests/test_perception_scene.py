"""Scene-level clutter localisation (cell/perception/scene_match.py ``localise_scene``): each
observed pixel explained by at most one accepted pose; answers of one part that differ by more
than its symmetries are different answers."""

import dataclasses

import numpy as np

from clutter_helpers import cfgs, clutter_part as _part  # noqa: F401  (cfgs is a fixture)


def test_explained_pixels_count_as_violations(cfgs):
    """A pose scored on pixels another accepted pose explains loses them: its fitting pixels
    there become free-space violations, so it cannot win by laying itself onto a neighbour."""
    from cell.perception.clutter import generate_scene
    from cell.perception.scene_match import _explained_pixels, render_depth, visible_surface_score

    ccfg, lcfg = cfgs
    scene = generate_scene(3, ccfg, ["ycb/004_sugar_box", "tless/tless_obj_05", "ycb/035_power_drill"])
    o = max(scene.objects, key=lambda x: x.visible_fraction)
    tpl = _part(o.name, lcfg)
    depth = np.asarray(scene.frame.depth, float)
    intr = scene.frame.intrinsics
    box, rendered = render_depth(tpl, o.object2camera, intr, lcfg.verify.max_rays)
    free = visible_surface_score(depth, box, rendered, lcfg.verify)
    mask = _explained_pixels(tpl, o.object2camera, depth, intr, lcfg.verify)
    # the true pose explains most of the part's observed pixels, none elsewhere
    k = scene.objects.index(o) + 1
    assert (mask & (scene.labels == k)).sum() > 0.8 * mask.sum() > 0
    taken = visible_surface_score(depth, box, rendered, lcfg.verify, explained=mask)
    assert free["fit"] > 50 and taken["fit"] < 0.1 * free["fit"]
    assert taken["violate"] >= free["violate"] + 0.9 * free["fit"]
    assert taken["score"] < 0.2 < free["score"]


def test_pose_distance_is_modulo_the_parts_symmetries(cfgs):
    """T-LESS 05 has a 2-fold symmetry (found numerically): its turned twin is the same answer.
    The drill has none: a 180° turn about its vertical axis is a different answer."""
    from cell.perception.scene_match import _pose_distance

    _, lcfg = cfgs
    for name, same in (("tless/tless_obj_05", True), ("ycb/035_power_drill", False)):
        tpl = _part(name, lcfg)
        pose = np.eye(4)
        pose[:3, 3] = [0.0, 0.0, 0.7]
        assert _pose_distance(tpl, pose, pose) < 1e-9
        if same:
            assert len(tpl.symmetries) >= 2
            twin = pose @ tpl.symmetries[1]
            assert _pose_distance(tpl, pose, twin) < 1e-6
        else:
            assert len(tpl.symmetries) == 1
            turn = np.eye(4)
            turn[:3, :3] = np.diag([-1.0, -1.0, 1.0])
            c = tpl.centre
            turn[:3, 3] = c - turn[:3, :3] @ c
            assert _pose_distance(tpl, pose, pose @ turn) > 0.1 * tpl.diameter


def test_localise_scene_answers_each_part_or_refuses(cfgs):
    """Three parts asked in one call: each answer is within 0.1 d (ADD modulo symmetries) or a
    named refusal, never a wrong pose; at least one is found (the near-cuboid sugar box is
    `ambiguous` with its 180° twin), and no two accepted poses share their pixels."""
    from cell.perception.clutter import generate_scene
    from cell.perception.errors import PerceptionError
    from cell.perception.scene_match import SceneLocalisation, _explained_pixels, _pose_distance, localise_scene

    ccfg, lcfg = cfgs
    scene = generate_scene(3, ccfg, ["ycb/004_sugar_box", "tless/tless_obj_05", "ycb/035_power_drill"])
    tpls = {o.name: _part(o.name, lcfg) for o in scene.objects}
    out = localise_scene(scene.frame, tpls, lcfg)
    assert set(out) == set(tpls)
    masks = []
    for o in scene.objects:
        r = out[o.name]
        if isinstance(r, PerceptionError):
            assert r.code in ("not_found", "ambiguous")
            continue
        assert isinstance(r, SceneLocalisation)
        tpl = tpls[o.name]
        assert _pose_distance(tpl, r.object2camera, o.object2camera) < 0.1 * tpl.diameter, o.name
        assert r.best.confidence >= lcfg.decision.min_confidence and r.time_s > 0
        masks.append(_explained_pixels(tpl, r.object2camera, np.asarray(scene.frame.depth, float),
                                       scene.frame.intrinsics, lcfg.verify))
    assert len(masks) >= 1
    for i in range(len(masks)):
        for j in range(i + 1, len(masks)):
            assert (masks[i] & masks[j]).sum() < 0.05 * min(masks[i].sum(), masks[j].sum())


def test_a_pose_inside_the_table_is_penalised_and_dropped(cfgs):
    """The true pose of a part on the table has no point inside it; the same pose pushed 3 cm into
    the table has many, and the quick check ranks it lower by the table term."""
    from cell.perception.clutter import generate_scene
    from cell.perception.scene_match import _SceneView, _below_table, _prescore

    ccfg, lcfg = cfgs
    scene = generate_scene(3, ccfg, ["ycb/004_sugar_box", "tless/tless_obj_05", "ycb/035_power_drill"])
    o = max(scene.objects, key=lambda x: x.visible_fraction)
    tpl = _part(o.name, lcfg)
    sv = _SceneView(scene.frame, lcfg, None, None, {})
    assert sv.plane is not None
    sunk = o.object2camera.copy()
    sunk[:3, 3] -= 0.03 * sv.plane[0]  # the plane normal points up, towards the camera
    poses = np.stack([o.object2camera, sunk])
    below = _below_table(tpl, poses, sv.plane, lcfg.verify)
    assert below[0] <= lcfg.verify.table_penetration_share < below[1]
    with_table = _prescore(tpl, poses, sv.depth, sv.intr, lcfg.verify, lcfg.decision, None, sv.plane)
    without = _prescore(tpl, poses, sv.depth, sv.intr, lcfg.verify, lcfg.decision, None, None)
    assert np.isclose(without[0] - with_table[0], lcfg.verify.table_penetration_weight * below[0])
    assert np.isclose(without[1] - with_table[1], lcfg.verify.table_penetration_weight * below[1])
    assert with_table[0] > with_table[1]


def test_depth_offset_is_the_lower_median_of_the_near_errors():
    """``_depth_offset``: per row the lower median of the errors marked near, 0 for a row without."""
    from cell.perception.scene_match import _depth_offset

    e = np.array([[0.004, 0.001, 0.009, 0.5], [0.003, 0.002, -0.001, 0.0], [1.0, 2.0, 3.0, 4.0]])
    near = np.array([[True, True, True, False], [True, True, True, True], [False] * 4])
    assert np.allclose(_depth_offset(e, near), [0.004, 0.0, 0.0])


def test_the_depth_shift_option_forgives_a_vote_off_along_the_ray(cfgs):
    """With ``prescore_depth_shift`` the soft quick check takes each hypothesis's depth errors
    about their median: the true pose moved 8 mm along the ray scores about as the truth does,
    and clearly higher than it does without the option; 0 leaves the quick check as it was."""
    import dataclasses

    from cell.perception.clutter import generate_scene
    from cell.perception.scene_match import _SceneView, _prescore

    ccfg, lcfg = cfgs
    scene = generate_scene(3, ccfg, ["ycb/004_sugar_box", "tless/tless_obj_05", "ycb/035_power_drill"])
    o = max(scene.objects, key=lambda x: x.visible_fraction)
    tpl = _part(o.name, lcfg)
    sv = _SceneView(scene.frame, lcfg, None, None, {})
    moved = o.object2camera.copy()
    ray = moved[:3, 3] / np.linalg.norm(moved[:3, 3])
    moved[:3, 3] += 0.008 * ray
    poses = np.stack([o.object2camera, moved])
    off = dataclasses.replace(lcfg.verify, prescore_mode="soft", prescore_depth_shift=0.0)
    on = dataclasses.replace(off, prescore_depth_shift=2.0)
    plain = _prescore(tpl, poses, sv.depth, sv.intr, off, lcfg.decision, None, sv.plane)
    shifted = _prescore(tpl, poses, sv.depth, sv.intr, on, lcfg.decision, None, sv.plane)
    assert plain[1] < plain[0] - 0.1
    assert shifted[1] > plain[1] + 0.1
    assert abs(shifted[1] - shifted[0]) < 0.1


def test_exclusive_refuses_an_answer_on_a_neighbours_surface(cfgs):
    """Session 18 (``localise_exclusive``, ``decision.claimed_share_max``). Tuning seed 1016: the
    potted meat can is 88 % hidden, and alone its best pose lies on the pudding box beside it
    (wrong, at a confidence of ~0.58: answered at a min_confidence of 0.55). With both parts in
    view, the pudding box's right answer is more confident and explains the can's pixels, so the
    can is refused by name; with the check off (1.0) the wrong pose is returned. The pudding box
    keeps its answer either way."""
    from cell.perception.clutter import generate_scene
    from cell.perception.errors import PartNotFound
    from cell.perception.scene_match import SceneLocalisation, _pose_distance, localise_exclusive

    ccfg, lcfg = cfgs
    scene = generate_scene(1016, ccfg)
    by_name = {o.name: o for o in scene.objects}
    box, can = "ycb/008_pudding_box", "ycb/010_potted_meat_can"
    assert by_name[can].occlusion > 0.8
    low = dataclasses.replace(lcfg, decision=dataclasses.replace(lcfg.decision, min_confidence=0.55))
    tpls = {n: _part(n, low) for n in (box, can)}
    on = localise_exclusive(scene.frame, tpls, low)
    off = localise_exclusive(scene.frame, tpls, dataclasses.replace(
        low, decision=dataclasses.replace(low.decision, claimed_share_max=1.0)))
    for out in (on, off):
        assert isinstance(out[box], SceneLocalisation)
        assert _pose_distance(tpls[box], out[box].object2camera, by_name[box].object2camera) < 0.1 * tpls[box].diameter
    assert isinstance(off[can], SceneLocalisation)
    assert _pose_distance(tpls[can], off[can].object2camera, by_name[can].object2camera) > 0.1 * tpls[can].diameter
    assert off[can].best.confidence < off[box].best.confidence
    assert isinstance(on[can], PartNotFound) and "008_pudding_box" in on[can].message
