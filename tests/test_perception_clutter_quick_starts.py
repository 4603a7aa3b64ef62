"""Session 19: the quick check's best pose clusters get a coarse ICP pass even when the rendered
check ranks them below the coarse cut (``candidates.quick_check_starts``, docs/perception.md
"Localisation in clutter", step 5a)."""

import dataclasses

import numpy as np

from clutter_helpers import candidates_until_chosen, cfgs  # noqa: F401  (cfgs: a fixture)


def _with(lcfg, k):
    return dataclasses.replace(lcfg, candidates=dataclasses.replace(lcfg.candidates, quick_check_starts=k))


def test_a_right_cluster_first_in_the_quick_check_but_ranked_out_by_the_render_gets_a_coarse_pass(cfgs):
    """Tuning seed 1005 (never reported): the sugar box, 42 % hidden. A right pose cluster is among
    the quick check's best 3, but its unrefined render ranks ~30th, so without the key no right pose
    gets a coarse ICP pass; with ``quick_check_starts: 3`` one does, and the passes added are at most
    3, each distinct from the others (ADD > ``duplicate_centre_diameters`` x d)."""
    from cell.bench.clutter import _Part, _targets
    from cell.perception.clutter import generate_scene
    from cell.perception.scene_match import _pose_distance

    ccfg, lcfg = cfgs
    scene = generate_scene(1005, ccfg)
    o = next(x for x in _targets(scene, ccfg.bench) if x.name == "ycb/004_sugar_box")
    assert 0.3 < o.occlusion < 0.5
    part = _Part(o.name, lcfg)

    _, e0 = candidates_until_chosen(scene, part, _with(lcfg, 0), o.object2camera)
    assert (e0["hyps"][:3] < 0.1).any() and not (e0["chosen"] < 0.1).any()

    cfg3 = _with(lcfg, 3)
    _, e3 = candidates_until_chosen(scene, part, cfg3, o.object2camera)
    assert (e3["chosen"] < 0.1).any()
    assert len(e0["chosen"]) < len(e3["chosen"]) <= len(e0["chosen"]) + 3
    # the coarse cut itself is unchanged: the first poses chosen are the same
    n0 = len(e0["chosen"])
    assert np.allclose(e3["chosen"][:n0], e0["chosen"])


def test_quick_check_starts_are_distinct_from_the_coarse_cut(cfgs):
    """The added starts are the quick check's clusters in its order that are not duplicates of a pose
    already chosen: every pair of chosen poses is more than ``duplicate_centre_diameters`` x d apart."""
    from cell.bench.clutter import _Part, _targets
    from cell.perception import scene_match as sm
    from cell.perception.clutter import generate_scene

    ccfg, lcfg = cfgs
    cfg = _with(lcfg, 3)
    scene = generate_scene(1005, ccfg)
    o = next(x for x in _targets(scene, ccfg.bench) if x.name == "ycb/004_sugar_box")
    tpl = _Part(o.name, cfg).tpl
    sv = sm._SceneView(scene.frame, cfg, None, None, {})
    poses, groups = sv.hypotheses(tpl, {})

    class Stop(Exception):
        pass

    class Debug(dict):
        def __setitem__(self, k, v):
            super().__setitem__(k, v)
            if k == "chosen":
                raise Stop

    dbg = Debug()
    try:
        sm._detections(tpl, poses, sv, None, False, (), dbg, {}, groups)
    except Stop:
        pass
    chosen = dbg["chosen"]
    lim = cfg.refine.duplicate_centre_diameters * tpl.diameter
    assert len(chosen) > cfg.refine.coarse_top
    for i in range(len(chosen)):
        for j in range(i):
            assert sm._pose_distance(tpl, chosen[i], chosen[j]) > lim
    # the added ones are among the quick check's clusters (dbg["hyps"])
    hyps = dbg["hyps"]
    for c in chosen[cfg.refine.coarse_top:]:
        assert any(np.array_equal(c, h) for h in hyps)
