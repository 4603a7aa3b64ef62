"""Clutter: the seeded scene generator and the localisation of a known part among others
(cell/perception/clutter.py, scene_match.py, ppf.py), on 1-3 small generated scenes."""

import json

import numpy as np
import pytest

from cell.cli import main
from clutter_helpers import cfgs, clutter_part as _part  # noqa: F401  (cfgs is a fixture)


def test_generator_is_seeded_and_has_the_sensor_model(cfgs):
    from cell.perception.clutter import generate_scene

    ccfg, _ = cfgs
    objs = ["ycb/004_sugar_box", "tless/tless_obj_05", "ycb/011_banana", "industrial/itodd_obj_16"]
    a = generate_scene(7, ccfg, objs)
    b = generate_scene(7, ccfg, objs)
    c = generate_scene(8, ccfg, objs)
    assert np.array_equal(a.frame.depth, b.frame.depth) and np.array_equal(a.frame.color, b.frame.color)
    assert not np.array_equal(a.frame.depth, c.frame.depth)
    assert a.frame.depth.shape == (480, 640) and a.frame.color.shape == (480, 640, 3)
    assert len(a.objects) == 4 and all(0.0 <= o.visible_fraction <= 1.0 for o in a.objects)
    hit = a.depth_true > 0
    valid = a.frame.depth > 0
    # holes: edges, dark / grazing surfaces; some depth is missing where the truth has a surface
    assert 0.01 < (hit & ~valid).sum() / hit.sum() < 0.5
    # noise and bias: the measured depth differs from the truth, by mm not cm
    err = (a.frame.depth - a.depth_true)[valid & hit]
    assert 0.0005 < np.std(err) < 0.01 and abs(np.median(err) - a.bias_m) < 0.002
    assert abs(a.bias_m) <= ccfg.sensor.bias_m
    # the ground-truth pose projects onto the object's own pixels
    o = a.objects[int(np.argmax([x.pixels for x in a.objects]))]
    k = a.objects.index(o) + 1
    ctr = o.object2camera[:3, 3]
    intr = a.frame.intrinsics
    vv, uu = np.nonzero(a.labels == k)
    u = intr.fx * ctr[0] / ctr[2] + intr.cx
    v = intr.fy * ctr[1] / ctr[2] + intr.cy
    assert uu.min() - 30 < u < uu.max() + 30 and vv.min() - 30 < v < vv.max() + 30


def test_finds_each_part_among_the_others(cfgs):
    """Parts on the table: each is found within 0.1 x its diameter (ADD-S), or refused by name;
    never a wrong pose. At least one is found. (Until issue 16 session 3 two were required; the
    sugar box, nearly a cuboid, is now refused as `ambiguous` with its 180° twin 0.54 d away,
    which depth alone does not tell apart: twins count as different answers unless they differ by a
    symmetry of the part.)"""
    from cell.perception.clutter import generate_scene
    from cell.perception.errors import PerceptionError
    from cell.perception.scene_match import _add_s, localise_in_clutter

    ccfg, lcfg = cfgs
    scene = generate_scene(3, ccfg, ["ycb/004_sugar_box", "tless/tless_obj_05", "ycb/035_power_drill"])
    found = 0
    for o in scene.objects:
        tpl = _part(o.name, lcfg)
        try:
            r = localise_in_clutter(scene.frame, tpl)
        except PerceptionError as e:
            assert e.code in ("not_found", "ambiguous")
            if e.code == "ambiguous":
                assert e.detail["margin"] < lcfg.decision.ambiguous_margin
            continue
        assert _add_s(tpl, r.object2camera, o.object2camera) < 0.1 * tpl.diameter, o.name
        assert 0 < r.best.confidence <= 1 and r.candidates > 0 and 0 < r.visible_fraction <= 1
        found += 1
    assert found >= 1


def test_absent_part_is_not_found(cfgs):
    from cell.perception.clutter import generate_scene
    from cell.perception.errors import PerceptionError
    from cell.perception.scene_match import localise_in_clutter

    ccfg, lcfg = cfgs
    scene = generate_scene(4, ccfg, ["ycb/004_sugar_box", "ycb/011_banana", "tless/tless_obj_05"])
    with pytest.raises(PerceptionError) as e:
        localise_in_clutter(scene.frame, _part("industrial/itodd_obj_08", lcfg))
    assert e.value.code in ("not_found", "ambiguous")
    assert "candidates" in e.value.detail


def test_cli_all_instances_of_a_bin(cfgs, tmp_path, shared_data):
    """Three identical parts and a distractor: ``cell localise --all`` returns distinct instances,
    each on one of the parts, never two on the same one; ``--json`` keeps the old fields and adds
    the new."""
    import cv2

    from cell.perception.clutter import generate_scene

    ccfg, lcfg = cfgs
    name = "tless/tless_obj_05"
    scene = generate_scene(5, ccfg, [name, name, name, "ycb/011_banana"])
    f = scene.frame
    cv2.imwrite(str(tmp_path / "depth.png"), np.round(f.depth * 1000).astype(np.uint16))
    cv2.imwrite(str(tmp_path / "color.png"), f.color[..., ::-1])
    (tmp_path / "intr.json").write_text(json.dumps(f.intrinsics.to_dict()))
    out = tmp_path / "loc.json"
    rc = main(["localise", "--depth", str(tmp_path / "depth.png"), "--color", str(tmp_path / "color.png"),
               "--intrinsics", str(tmp_path / "intr.json"), "--all",
               "--object", str(shared_data / "objects" / f"{name}.ply"), "--json", str(out)])
    assert rc == 0
    data = json.loads(out.read_text())
    assert {"object2camera", "fitness", "rmse_m", "time_s", "n_points", "score", "visible_fraction",
            "candidates"} <= set(data)
    tpl = _part(name, lcfg)
    from cell.perception.scene_match import _add_s

    gts = [o.object2camera for o in scene.objects if o.name == name and o.visible_fraction > 0.3]
    hits = set()
    for inst in data["instances"]:
        e = [_add_s(tpl, np.array(inst["object2camera"]), g) for g in gts]
        assert min(e) < 0.1 * tpl.diameter
        hits.add(int(np.argmin(e)))
    # distinct instances, each on its own part; at the session-3 operating point (min_confidence
    # 0.8) one of the three copies passes here (the others score 0.47-0.80), at 0.6 two did
    assert len(data["instances"]) == len(hits) >= 1


def test_batch_alignment_of_hypotheses_converges_on_a_rendered_box():
    """align_hypotheses (projective point-to-plane ICP of many votes at once): perturbed poses of
    a box seen on three faces come back to the truth; a pose with no depth under it stays put."""
    import open3d as o3d
    from scipy.spatial.transform import Rotation

    from drivers.camera.base import Intrinsics
    from cell.perception.scene_match import _angle, align_hypotheses

    box = o3d.geometry.TriangleMesh.create_box(0.10, 0.06, 0.04)
    box.translate(-box.get_center())
    gt = np.eye(4)
    gt[:3, :3] = Rotation.from_rotvec([0.5, 0.6, 0.2]).as_matrix()
    gt[:3, 3] = [0.01, -0.01, 0.6]
    intr = Intrinsics(width=640, height=480, fx=615.0, fy=615.0, cx=320.0, cy=240.0, depth_scale=1000.0)
    rc = o3d.t.geometry.RaycastingScene()
    m = o3d.t.geometry.TriangleMesh.from_legacy(box)
    m.transform(gt)
    rc.add_triangles(m)
    rays = o3d.t.geometry.RaycastingScene.create_rays_pinhole(
        o3d.core.Tensor([[615.0, 0, 320.0], [0, 615.0, 240.0], [0, 0, 1]]), o3d.core.Tensor(np.eye(4)), 640, 480)
    hit = rc.cast_rays(rays)["t_hit"].numpy()
    dirs = rays.numpy()[..., 3:]
    depth = np.where(np.isfinite(hit), hit * dirs[..., 2], 0.0)
    pcd = box.sample_points_uniformly(2000)
    pcd.estimate_normals()
    pts = np.asarray(pcd.points)
    nrm = np.asarray(pcd.normals)
    nrm *= np.sign(np.einsum("ij,ij->i", nrm, pts))[:, None]  # outward for a centred box
    rng = np.random.default_rng(0)
    starts = []
    for _ in range(8):
        p = gt.copy()
        p[:3, :3] = Rotation.from_rotvec(rng.normal(size=3) * 0.06).as_matrix() @ p[:3, :3]
        p[:3, 3] += rng.normal(size=3) * 0.004
        starts.append(p)
    far = gt.copy()
    far[:3, 3] += [0.5, 0.0, 0.0]  # off the box: no depth under it
    starts = np.array(starts + [far])
    out = align_hypotheses(starts, pts[:150], nrm[:150], np.zeros(3), depth, intr, [0.02] * 3 + [0.01] * 5, 0.05)
    for a, b in zip(starts[:-1], out[:-1]):
        assert np.linalg.norm(b[:3, 3] - gt[:3, 3]) < 0.25 * np.linalg.norm(a[:3, 3] - gt[:3, 3]) + 5e-4
        assert _angle(b[:3, :3], gt[:3, :3]) < 0.25 * _angle(a[:3, :3], gt[:3, :3]) + 0.005
    assert np.allclose(out[-1], far)


def test_miss_buckets_of_the_diagnosis():
    """`cell bench perception --clutter --diagnose`: a refusal whose best-ranked refined candidate
    is right is (c), one with a right candidate ranked lower is (b), one with none is (a)."""
    from cell.bench.clutter import miss_bucket

    assert miss_bucket("correct", [0.01], 0.1) == "correct"
    assert miss_bucket("wrong", [0.5, 0.01], 0.1) == "wrong"
    assert miss_bucket("not_found", [0.02, 0.6], 0.1) == "c"
    assert miss_bucket("ambiguous", [0.02, 0.5], 0.1) == "c"
    assert miss_bucket("not_found", [0.6, 0.3, 0.05], 0.1) == "b"
    assert miss_bucket("not_found", [0.6, 0.3], 0.1) == "a"
    assert miss_bucket("not_found", [], 0.1) == "a"


def test_miss_stages_of_the_diagnosis():
    """`--diagnose`'s finer split: the first stage of the pipeline without a pose within 0.1 d is
    where the truth was lost; a refused right best answer is split by the refusal."""
    from cell.bench.clutter import STAGES, miss_stage

    ok, far = [0.02], [0.5]
    full = {"votes": [0.5, 0.05], "hyps": ok, "chosen": ok, "coarse": far + ok, "starts": ok, "detections": far + ok}
    assert miss_stage("correct", full, 0.1) == "correct"
    assert miss_stage("not_found", full, 0.1) == "outranked after refinement"
    assert miss_stage("not_found", dict(full, detections=ok), 0.1) == "refused: not_found"
    assert miss_stage("ambiguous", dict(full, detections=ok), 0.1) == "refused: ambiguous"
    assert miss_stage("not_found", dict(full, detections=far), 0.1) == "lost by the fine ICP"
    assert miss_stage("not_found", dict(full, detections=far, starts=far), 0.1) == "below the fine cut"
    lost = dict(full, detections=far, starts=far, coarse=far)
    assert miss_stage("not_found", lost, 0.1) == "lost by the coarse ICP"
    assert miss_stage("not_found", dict(lost, chosen=far), 0.1) == "below the coarse cut"
    assert miss_stage("not_found", dict(lost, chosen=far, hyps=far), 0.1) == "lost in quick check / clustering"
    assert miss_stage("not_found", dict(lost, chosen=far, hyps=far, votes=[0.15]), 0.1) == "only votes within 0.2 d"
    assert miss_stage("not_found", dict(lost, chosen=far, hyps=far, votes=far), 0.1) == "no vote within 0.2 d"
    assert len(set(STAGES)) == len(STAGES) == 12


def test_near_twins_are_distinct_answers(cfgs):
    """Each near-symmetric twin kept by the template is a different answer for the robot from
    every other kept twin (duplicates would only cost refinements), and none is a symmetry; the
    deduplication keeps fewer twins than the scan finds for T-LESS 19."""
    from cell.model.object import load_object
    from cell.perception.clutter import objects_root
    from cell.perception.scene_match import _pose_distance
    from cell.perception.symmetry import discrete_symmetries
    from cell.config import CELL_YAML
    from cell.configs import load_all

    tpl = _part("tless/tless_obj_19", cfgs[1])
    d = cfgs[1].refine.duplicate_centre_diameters * tpl.diameter
    model = load_object(objects_root() / "tless/tless_obj_19.ply", load_all(CELL_YAML).planner.object_sampling)
    scanned = discrete_symmetries(model, tolerance_m=cfgs[1].decision.twin_tolerance_m)
    assert 2 <= len(tpl.near_twins) < len(scanned) - len(tpl.symmetries)
    for i, a in enumerate(tpl.near_twins):
        assert not any(np.allclose(a, s, atol=1e-6) for s in tpl.symmetries)
        for b in tpl.near_twins[i + 1:]:
            assert _pose_distance(tpl, a, b) > d
