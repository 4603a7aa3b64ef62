"""ISF and LfD-ISF (Eq. 3-9, Algorithm 1): each equation on a hand-derived case, both planners
on a box, and LfD-ISF on real DexYCB demonstrations."""

from dataclasses import replace

import numpy as np
import pytest

from cell.builtin import make_box_part_mesh
from cell.errors import CellError
from cell.grasp.demos import load_demos
from cell.grasp.isf import (approach_error_deg, approach_penalty_rows, finger_displacement, linearised_rotation,
                            plan_isf, plan_lfd, refine, solve_pose_step,
                            surface_fitting_error, surface_normal_equations)
from cell.grasp.skill import Skill
from cell.model.object import ObjectModel, ObjectSamplingConfig
from cell.transforms import make_transform, rotation_from_rotvec, skew
from cell.config import CELL_YAML
from cell.configs import load_all

CFG = load_all(CELL_YAML).planner
GRIPPER = load_all(CELL_YAML).gripper
BOX = (0.06, 0.045, 0.08)


@pytest.fixture(scope="module")
def box():
    return ObjectModel.from_trimesh(make_box_part_mesh(BOX), "box", ObjectSamplingConfig(0.0015, 80000, 0, CFG.object_sampling.crease_deg))


def box_side_skill(box, approach=(0.0, 0.0, -1.0)):
    """Region demo: the two x faces of the box, upper part, approached from above."""
    p = box.points
    idx = np.flatnonzero((np.abs(np.abs(p[:, 0]) - BOX[0] / 2) < 1e-6) & (p[:, 2] > 0.05) & (np.abs(p[:, 1]) < 0.015))
    return Skill.from_region(box, idx, approach, closing_axis=[1.0, 0, 0])


def test_eq6_linearised_rotation_matches_rodrigues_to_second_order():
    w = np.array([1e-3, -2e-3, 1.5e-3])
    err = np.abs(linearised_rotation(w) - rotation_from_rotvec(w)).max()
    assert err < np.linalg.norm(w) ** 2


def test_eq7_approach_rows_are_the_linearisation():
    rng = np.random.default_rng(1)
    n_z = rng.normal(size=3)
    n_z /= np.linalg.norm(n_z)
    n_app = n_z + 0.2 * rng.normal(size=3)
    n_app /= np.linalg.norm(n_app)
    g, f = approach_penalty_rows(n_z, n_app)
    dr = 1e-4 * rng.normal(size=3)
    exact = np.cross(rotation_from_rotvec(dr) @ n_z, n_app)
    lin = g[:, :3] @ dr - f
    np.testing.assert_allclose(lin, exact, atol=1e-7)
    np.testing.assert_array_equal(g[:, 3:], 0)


def test_eq8_one_step_recovers_a_small_offset():
    """Pads offset from two parallel planes by a known small translation: one step undoes it."""
    pts_y = np.linspace(-0.01, 0.01, 5)
    grid = np.array([[x, 0, z] for x in pts_y for z in pts_y])
    q = np.concatenate([grid + [0, 0.03, 0], grid + [0, -0.03, 0]])
    n_q = np.concatenate([np.tile([0, 1.0, 0], (25, 1)), np.tile([0, -1.0, 0], (25, 1))])
    shift = np.array([0.0, 0.002, 0.0])
    p, n_p = q + shift, -n_q
    h, g = surface_normal_equations(p, n_p, q, n_q, shift, normal_weight=0.01)
    x = solve_pose_step(h, g, None, None, 0.0, np.full(6, 1e-9))
    np.testing.assert_allclose(x[3:], -shift, atol=1e-9)
    np.testing.assert_allclose(x[:3], 0, atol=1e-9)


def test_eq9_displacement_is_least_squares_and_clamped():
    rng = np.random.default_rng(2)
    k = rng.normal(size=20)
    true_dd = 0.004
    h = -k * true_dd
    assert finger_displacement(h, k, 0.05, 0.0, 0.14) == pytest.approx(true_dd)
    # wants to open by 4 mm but only 1 mm of stroke is left
    assert finger_displacement(h, k, 0.139, 0.0, 0.14) == pytest.approx(0.001)
    assert finger_displacement(-h, k, 0.002, 0.0, 0.14) == pytest.approx(-0.002)


def test_eq3_metric_zero_for_flush_pads(box):
    pose = make_transform(np.column_stack([[0, 1.0, 0], [1.0, 0, 0], [0, 0, -1.0]]), [0, 0, 0.065])
    e_p, e_n, e_tot = surface_fitting_error(box, GRIPPER, pose, BOX[0], CFG.metric.lambda_mm)
    assert e_p < 0.05 and e_n < 1e-9 and e_tot == pytest.approx(e_p + CFG.metric.lambda_mm * e_n)
    e_p2, _, _ = surface_fitting_error(box, GRIPPER, pose, BOX[0] + 0.004, CFG.metric.lambda_mm)
    assert e_p2 == pytest.approx(2.0, abs=0.1)  # each pad 2 mm off its face


def test_lfd_on_a_box_converges_to_flush_pads(box):
    skill = box_side_skill(box)
    res = plan_lfd(box, GRIPPER, skill, CFG)
    assert res.E_p_mm < 0.5
    assert res.opening == pytest.approx(BOX[0], abs=0.5e-3)
    pads = res.pads(GRIPPER)
    for pad in pads:
        c, n = np.array(pad["center"]), np.array(pad["normal"])
        assert abs(abs(c[0]) - BOX[0] / 2) < 0.5e-3
        assert n @ [np.sign(c[0]), 0, 0] < -0.999  # pad faces the box face
    assert approach_error_deg(res, skill) < 1.0


def test_approach_penalty_holds_z_at_large_omega(box):
    """A demonstrated approach tilted 12° from the face plane: with a large ω the gripper keeps
    it (within 1°); with ω = 0 the surfaces rotate it away."""
    tilt = np.radians(12.0)
    approach = np.array([np.sin(tilt), 0.0, -np.cos(tilt)])
    skill = box_side_skill(box, approach)
    strong = replace(CFG, lfd=replace(CFG.lfd, omega=1e4))
    free = replace(CFG, lfd=replace(CFG.lfd, omega=0.0))
    r_strong = plan_lfd(box, GRIPPER, skill, strong)
    r_free = plan_lfd(box, GRIPPER, skill, free)
    assert approach_error_deg(r_strong, skill) < 1.0
    assert approach_error_deg(r_free, skill) > 5.0


def test_opening_stays_in_the_stroke(box):
    """Pads started wider than the stroke allows on a part wider than d_max: clamped."""
    narrow = load_all(CELL_YAML).gripper
    cfg_g = replace(narrow.config, stroke=replace(narrow.config.stroke, d_max=0.05))
    g = type(narrow)(cfg_g)
    skill = box_side_skill(box)
    res = plan_lfd(box, g, skill, CFG)
    assert g.d_min <= res.opening <= g.d_max + 1e-12
    for h in res.history:
        assert np.isfinite(h)


def test_isf_baseline_finds_a_good_grasp_on_a_box(box):
    res = plan_isf(box, GRIPPER, CFG)
    assert res.method == "isf" and res.restarts >= 1
    assert res.E_total_mm < 2.0
    assert min(res.contact_share) >= CFG.isf.min_contact_share
    assert GRIPPER.d_min < res.opening < GRIPPER.d_max


def test_refine_rejects_bad_poses(box):
    bad = np.eye(4)
    bad[0, 0] = np.nan
    with pytest.raises(CellError):
        refine(box, GRIPPER, bad, 0.05, CFG)
    with pytest.raises(CellError):
        refine(box, GRIPPER, np.eye(4), float("nan"), CFG)


def test_lfd_on_real_dexycb_demos(shared_data):
    """A few real human grasps: low fitting error, the demonstrated approach kept, and the pads
    where the fingertips were."""
    from cell.model.object import load_object

    demos = load_demos(shared_data / "demos" / "dexycb")
    picks = [d for d in demos if d.object in ("003_cracker_box", "005_tomato_soup_can", "006_mustard_bottle")][:6]
    assert len(picks) == 6
    errs = []
    for d in picks:
        obj = load_object(shared_data / "objects" / "ycb" / f"{d.object}.ply", load_all(CELL_YAML).planner.object_sampling)
        skill = d.skill(obj, GRIPPER.d1, GRIPPER.d2)
        res = plan_lfd(obj, GRIPPER, skill, CFG)
        tips = (d.landmarks[4] + d.landmarks[8]) / 2
        mid = np.mean([p["center"] for p in res.pads(GRIPPER)], axis=0)
        assert res.E_total_mm < 8.0, d.name
        errs.append(approach_error_deg(res, skill))
        assert errs[-1] < 20.0, d.name
        assert np.linalg.norm(mid - tips) < 0.04, d.name
    assert np.median(errs) < 6.0


@pytest.mark.parametrize("corner_deg", [30.0, np.degrees(np.arctan2(BOX[1], BOX[0]))])
def test_lfd_resampling_leaves_a_corner_pinch_for_flush_faces(box, corner_deg):
    """The operator paints the top band of the box's side faces and closes the fingers across two
    vertical edges (closing axis 30° and corner-to-corner from x): the first fit stays on the
    edges (a local optimum); the restarts turned about the demonstrated approach find a face
    pair of the region, flush, with the approach and the grasp point kept."""
    c = np.radians(corner_deg)
    y = np.array([np.cos(c), np.sin(c), 0.0])
    p = box.points
    idx = np.flatnonzero((p[:, 2] > 0.05) & (p[:, 2] < p[:, 2].max() - 1e-4))
    skill = Skill.from_region(box, idx, [0.0, 0.0, -1.0], closing_axis=y)
    single = replace(CFG, lfd_resample=replace(CFG.lfd_resample, spins_deg=()))
    first = plan_lfd(box, GRIPPER, skill, single)
    res = plan_lfd(box, GRIPPER, skill, CFG)
    assert first.E_total_mm > CFG.lfd_resample.accept_E_total_mm  # the edge pinch is a local optimum
    assert res.restarts > 1
    assert res.E_p_mm < 0.5 and res.E_total_mm < 1.0
    assert abs(res.gripper2object[:3, 1] @ [1.0, 0, 0]) > 0.999 or abs(res.gripper2object[:3, 1] @ [0, 1.0, 0]) > 0.999
    assert approach_error_deg(res, skill) < 1.0
    assert np.linalg.norm(res.gripper2object[:3, 3] - skill.grasp_point) <= CFG.lfd_resample.max_offset_m


def test_lfd_keeps_an_accepted_first_run(box):
    """A good first fit is returned without restarts (the resampling costs nothing there)."""
    res = plan_lfd(box, GRIPPER, box_side_skill(box), CFG)
    assert res.restarts == 1


def test_kernel_knn_is_exact_and_has_no_cut_off(box):
    """The fused loop's k-d tree returns exactly scipy's k nearest samples, also for points far
    outside the object (no distance cut-off)."""
    from scipy.spatial import cKDTree

    from cell.grasp.kernel import object_tree, query

    rng = np.random.default_rng(7)
    near = box.points[rng.integers(0, len(box.points), 200)] + rng.normal(scale=0.004, size=(200, 3))
    far = rng.normal(scale=0.3, size=(50, 3))
    q = np.concatenate([near, far])
    ref_d, ref_i = cKDTree(box.points).query(q, k=4)
    d, i = query(object_tree(box), q, 4)
    np.testing.assert_allclose(d, ref_d, rtol=0, atol=1e-12)
    # same samples (ties aside: compare the points, not the indices)
    np.testing.assert_allclose(box.points[i], box.points[ref_i], atol=1e-12)
    assert d[200:].min() > 0.05


def test_compiled_loop_pulls_offset_pads_back_flush(box):
    """The compiled loop (Eq. 8 pose steps, Eq. 9 opening steps): a jaw 2 mm off-centre and 2 mm
    too wide on the box's x faces ends centred and flush."""
    skill = box_side_skill(box)
    pose = make_transform(np.column_stack([[0, 1.0, 0], [1.0, 0, 0], [0, 0, -1.0]]), [0.0, 0.0, 0.065])
    shifted = pose.copy()
    shifted[:3, 3] += [0.002, 0.0, 0.0]
    res = refine(box, GRIPPER, shifted, BOX[0] + 0.002, CFG, skill=skill, target_indices=skill.contact_indices)
    assert abs(res.gripper2object[0, 3]) < 2e-4
    assert res.opening == pytest.approx(BOX[0], abs=2e-4)
    assert res.E_total_mm < 0.1 and res.history[0] > res.E_total_mm


def test_pad_band_gives_every_turned_start_the_same_straddle_answer(shared_data):
    """plan_lfd tests its turned starts on the region points within half a pad length of the
    origin along the approach (_pad_band) instead of the whole region: on real DexYCB demos and
    every configured turn the answer must be the one on the whole region, while the band drops
    most of the region (else it would prove nothing), and both answers occur."""
    from cell.config import CELL_YAML
    from cell.configs import load_all
    from cell.grasp.isf import _pad_band, _region_straddles, initial_pose_from_skill
    from cell.model.object import load_object

    allc = load_all(CELL_YAML)
    cfg, gripper = allc.planner, allc.gripper
    demos = [d for d in load_demos(shared_data / "demos" / "dexycb")
             if d.object in ("025_mug", "009_gelatin_box", "037_scissors")]
    objs = {name: load_object(shared_data / "objects" / "ycb" / f"{name}.ply", cfg.object_sampling)
            for name in {d.object for d in demos}}
    answers, kept = [], []
    for d in demos:
        obj = objs[d.object]
        skill = d.skill(obj, gripper.d1, gripper.d2)
        init = initial_pose_from_skill(obj, skill)
        band = _pad_band(obj.points, skill.contact_indices, init, gripper)
        kept.append(len(band) / len(skill.contact_indices))
        assert set(band.tolist()) <= set(skill.contact_indices.tolist())
        for spin in np.radians([0.0, *cfg.lfd_resample.spins_deg]):
            start = init.copy()
            start[:3, :3] = rotation_from_rotvec(init[:3, 2] * spin) @ init[:3, :3]
            full = _region_straddles(obj.points, obj.normals, skill.contact_indices, start, gripper,
                                     cfg.lfd.opposing_cos, cfg.isf.min_contact_share)
            assert _region_straddles(obj.points, obj.normals, band, start, gripper, cfg.lfd.opposing_cos,
                                     cfg.isf.min_contact_share) == full, (d.name, spin)
            answers.append(full)
    assert any(answers) and not all(answers)
    assert np.median(kept) < 0.6
