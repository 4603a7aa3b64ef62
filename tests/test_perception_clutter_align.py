"""Session 18: the pose clusters kept for the rendered check are aligned before it
(``candidates.cluster_align_steps``, docs/perception.md "Localisation in clutter", step 3b)."""

import dataclasses

import numpy as np

from clutter_helpers import candidates_until_chosen, cfgs  # noqa: F401  (cfgs: a fixture)


def _with_align(lcfg, steps, keep_better=True):
    return dataclasses.replace(lcfg, candidates=dataclasses.replace(lcfg.candidates, cluster_align_steps=tuple(steps),
                                                                    cluster_align_keep_better=keep_better))


def test_an_unaligned_right_cluster_ranks_below_the_coarse_cut_and_an_aligned_one_above(cfgs):
    """Tuning seed 1003 (never reported): the banana, unoccluded. A right pose is among the 60
    clusters, but unaligned (off by the vote quantisation) its render ranks 21st and no right pose
    gets a coarse ICP pass; aligned by two projective ICP steps it is among the 12 that do. (The
    stages before the ICP are deterministic.)"""
    from cell.bench.clutter import _Part, _targets
    from cell.perception.clutter import generate_scene

    ccfg, lcfg = cfgs
    scene = generate_scene(1003, ccfg)
    o = next(x for x in _targets(scene, ccfg.bench) if x.name == "ycb/011_banana")
    assert o.occlusion < 0.1
    part = _Part(o.name, lcfg)

    def right(cfg):
        return candidates_until_chosen(scene, part, cfg, o.object2camera)[1]

    e = right(_with_align(lcfg, ()))
    assert (e["hyps"] < 0.1).any() and not (e["chosen"] < 0.1).any()
    for keep_better in (False, True):
        e = right(_with_align(lcfg, (2.0, 1.0), keep_better))
        assert (e["chosen"] < 0.1).any()


def test_alignment_moves_a_quantised_pose_onto_the_observed_surface(cfgs):
    """A cluster off by a vote's quantisation (a few mm and degrees) comes closer to the true pose
    after the alignment ``_detections`` applies to the kept clusters; the true pose stays."""
    from scipy.spatial.transform import Rotation

    from cell.bench.clutter import _Part, _targets
    from cell.perception.clutter import generate_scene
    from cell.perception.scene_match import align_hypotheses

    ccfg, lcfg = cfgs
    scene = generate_scene(1003, ccfg)
    o = next(x for x in _targets(scene, ccfg.bench) if x.name == "ycb/008_pudding_box")
    tpl = _Part(o.name, lcfg).tpl
    cc = lcfg.candidates
    off = np.eye(4)
    off[:3, :3] = Rotation.from_rotvec(np.deg2rad([4.0, -3.0, 5.0])).as_matrix()
    off[:3, 3] = [0.004, -0.003, 0.002]
    poses = np.stack([o.object2camera, o.object2camera @ off])
    out = align_hypotheses(poses, tpl.pre_points[:cc.align_points], tpl.pre_normals[:cc.align_points], tpl.centre,
                           np.asarray(scene.frame.depth, float), scene.frame.intrinsics, [2 * tpl.step, tpl.step],
                           cc.align_damping)

    def add(a):
        pa = tpl.pre_points @ a[:3, :3].T + a[:3, 3]
        pg = tpl.pre_points @ o.object2camera[:3, :3].T + o.object2camera[:3, 3]
        return float(np.linalg.norm(pa - pg, axis=1).mean())

    assert add(out[0]) < 0.004                      # the truth stays within the sensor's few mm
    assert add(out[1]) < 0.6 * add(poses[1])        # the quantised pose moves towards it
