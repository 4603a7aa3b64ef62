"""Skills from one demonstration: hand plane, Eq. 1-2 contact region, bad inputs."""

from dataclasses import replace

import numpy as np
import pytest

from cell.builtin import make_box_part_mesh, synthetic_hand
from cell.errors import (DegenerateMesh, EmptyContactRegion, HandPlaneMissesObject, InvalidDemonstration, LandmarksOutOfRange,
                         MeshLoadError)
from cell.grasp.demos import load_demos
from cell.grasp.skill import (Skill, contact_region, fit_hand_plane, origin_distance_mask, plane_distance_mask,
                              skill_from_hand)
from cell.model.object import ObjectModel
from cell.transforms import make_transform, rotation_from_rotvec, transform_points
from cell.config import CELL_YAML
from cell.configs import load_all

SAMPLING = replace(load_all(CELL_YAML).planner.object_sampling,
                   spacing=0.002, max_points=60000, seed=0)


def planar_hand() -> np.ndarray:
    """A left hand whose thumb and index joints lie exactly in the plane x = 0."""
    lm = synthetic_hand(0.06)
    lm[1:9, 0] = 0.0
    return lm


def random_pose(rng) -> np.ndarray:
    return make_transform(rotation_from_rotvec(rng.normal(size=3)), rng.normal(size=3) * 0.2)


def test_hand_plane_of_a_known_hand():
    """Origin, axes and approach of a planar hand, also after an arbitrary rigid motion."""
    rng = np.random.default_rng(0)
    lm0 = planar_hand()
    for _ in range(5):
        pose = random_pose(rng)
        lm = transform_points(pose, lm0)
        hp = fit_hand_plane(lm, "left")
        r = pose[:3, :3]
        y = lm0[5] - lm0[1]
        y /= np.linalg.norm(y)
        np.testing.assert_allclose(hp.origin, transform_points(pose, ((lm0[1] + lm0[5]) / 2)[None])[0], atol=1e-12)
        np.testing.assert_allclose(hp.hand2object[:3, 1], r @ y, atol=1e-9)
        assert abs(abs(hp.normal @ (r @ [1.0, 0, 0])) - 1.0) < 1e-9
        np.testing.assert_allclose(hp.approach, np.cross(hp.normal, hp.hand2object[:3, 1]), atol=1e-12)
        # Z = ±(x × Y), the sign that points distally (wrist -> index root)
        z = np.cross([1.0, 0, 0], y)
        z *= np.sign(z @ (lm0[5] - lm0[0]))
        np.testing.assert_allclose(hp.approach, r @ z, atol=1e-9)
        np.testing.assert_allclose(hp.hand2object[:3, :3].T @ hp.hand2object[:3, :3], np.eye(3), atol=1e-12)
        a, b, c, d = hp.coefficients
        assert abs(np.array([a, b, c]) @ hp.origin + d) < 1e-12


def test_right_hand_mirror_gives_the_same_approach():
    """A mirrored (right) hand has its X on the other side but the same approach sense."""
    lm = planar_hand()
    mirror = np.diag([-1.0, 1.0, 1.0])
    left = fit_hand_plane(lm, "left")
    right = fit_hand_plane(lm @ mirror, "right")
    np.testing.assert_allclose(right.approach, mirror @ left.approach, atol=1e-12)
    assert right.approach @ (mirror @ (lm[5] - lm[0])) > 0


def test_second_plane_thumb_middle():
    lm = planar_hand()
    hp = fit_hand_plane(lm, "left", finger="middle")
    y = lm[9] - lm[1]
    np.testing.assert_allclose(hp.hand2object[:3, 1], y / np.linalg.norm(y), atol=1e-12)
    assert hp.finger == "middle"


def test_eq1_eq2_contact_band_of_a_box_is_the_analytic_band():
    obj = ObjectModel.from_trimesh(make_box_part_mesh((0.06, 0.045, 0.08)), "box", SAMPLING)
    z0, d1 = 0.05, 0.012
    coeffs = np.array([0.0, 0.0, 2.0, -2.0 * z0])  # 2z - 2 z0 = 0: Eq. 1 normalises
    mask = plane_distance_mask(obj.points, coeffs, d1)
    np.testing.assert_array_equal(mask, np.abs(obj.points[:, 2] - z0) <= d1)
    origin = np.array([0.03, 0.0, z0])
    m2 = origin_distance_mask(obj.points, origin, 0.025)
    np.testing.assert_array_equal(m2, np.linalg.norm(obj.points - origin, axis=1) <= 0.025)


def test_contact_region_from_a_hand_over_a_box():
    obj = ObjectModel.from_trimesh(make_box_part_mesh((0.06, 0.045, 0.08)), "box", SAMPLING)
    lm = planar_hand()
    # put the hand plane horizontal at z = 0.06 with the fingertips around the box's middle
    rot = np.column_stack([[0, 0, 1.0], [1.0, 0, 0], [0, 1.0, 0]])  # hand x->z, y->x, z->y
    pose = make_transform(rot, [0, -0.16, 0.06])
    world = transform_points(pose, lm)
    skill = skill_from_hand(obj, world, "left", d1=0.01, d2=0.2)
    pts = skill.contact_points(obj)
    assert np.all(np.abs(pts[:, 2] - 0.06) <= 0.01 + 1e-12)
    expected = np.abs(obj.points[:, 2] - 0.06) <= 0.01
    assert len(pts) == int(expected.sum())
    assert abs(skill.approach[2]) < 1e-9 and skill.approach[1] > 0.5  # in the hand plane, toward the box
    assert skill.kind == "hand" and skill.aperture == pytest.approx(np.linalg.norm(lm[4] - lm[8]))


def test_region_demonstration_form():
    obj = ObjectModel.from_trimesh(make_box_part_mesh(), "box", SAMPLING)
    idx = np.flatnonzero(np.abs(obj.points[:, 0]) > 0.0299)
    s = Skill.from_region(obj, idx, [0, 0, -2.0])
    np.testing.assert_allclose(s.approach, [0, 0, -1.0])
    assert s.kind == "region" and len(s.contact_indices) == len(idx)
    with pytest.raises(EmptyContactRegion):
        Skill.from_region(obj, [], [0, 0, -1])
    with pytest.raises(InvalidDemonstration, match="out of range"):
        Skill.from_region(obj, [len(obj.points)], [0, 0, -1])
    with pytest.raises(InvalidDemonstration, match="zero length"):
        Skill.from_region(obj, idx, [0, 0, 0])


@pytest.mark.parametrize("bad, match", [
    (lambda lm: np.where(np.arange(21)[:, None] == 3, np.nan, lm), "NaN"),
    (lambda lm: lm[:20], "21 landmarks"),
    (lambda lm: "not numbers", "numeric|21 landmarks"),
    (lambda lm: np.tile(lm[:1], (21, 1)), "coincide"),
])
def test_bad_landmarks_raise_named_errors(bad, match):
    with pytest.raises(InvalidDemonstration, match=match):
        fit_hand_plane(bad(planar_hand()), "left")


def test_bad_handedness():
    with pytest.raises(InvalidDemonstration, match="handedness"):
        fit_hand_plane(planar_hand(), "both")


def test_hand_plane_that_misses_the_object():
    obj = ObjectModel.from_trimesh(make_box_part_mesh(), "box", SAMPLING)
    lm = transform_points(make_transform(np.eye(3), [1.0, 0, 0]), planar_hand())  # plane x = 1 m
    with pytest.raises(HandPlaneMissesObject):
        skill_from_hand(obj, lm, "left", d1=0.03, d2=0.15)


def test_empty_contact_region():
    obj = ObjectModel.from_trimesh(make_box_part_mesh(), "box", SAMPLING)
    rot = np.column_stack([[0, 0, 1.0], [1.0, 0, 0], [0, 1.0, 0]])
    lm = transform_points(make_transform(rot, [0, -0.5, 0.04]), planar_hand())  # plane cuts, hand far
    with pytest.raises(EmptyContactRegion):
        skill_from_hand(obj, lm, "left", d1=0.03, d2=0.15)


def test_degenerate_and_missing_meshes(tmp_path):
    import trimesh

    flat = trimesh.Trimesh(vertices=[[0, 0, 0], [1, 0, 0], [2, 0, 0]], faces=[[0, 1, 2]], process=False)
    with pytest.raises(DegenerateMesh):
        ObjectModel.from_trimesh(flat, "flat", SAMPLING)
    nan = trimesh.Trimesh(vertices=[[0, 0, 0], [np.nan, 0, 0], [0, 1, 0]], faces=[[0, 1, 2]], process=False)
    with pytest.raises(DegenerateMesh):
        ObjectModel.from_trimesh(nan, "nan", SAMPLING)
    with pytest.raises(MeshLoadError):
        ObjectModel.from_mesh(tmp_path / "nope.ply", SAMPLING)
    junk = tmp_path / "junk.stl"
    junk.write_bytes(b"\x00" * 10)
    with pytest.raises((MeshLoadError, DegenerateMesh)):
        ObjectModel.from_mesh(junk, SAMPLING)


def test_object_model_normals_point_outward():
    obj = ObjectModel.from_trimesh(make_box_part_mesh((0.06, 0.045, 0.08)), "box", SAMPLING)
    assert obj.watertight and obj.normals_verified
    out = obj.points - obj.center
    assert np.mean(np.einsum("ij,ij->i", out, obj.normals) > 0) > 0.999
    np.testing.assert_allclose(obj.extents, [0.06, 0.045, 0.08], atol=2e-3)
    d, i = obj.query(obj.points[:5])
    np.testing.assert_allclose(d, 0.0, atol=1e-12)
    np.testing.assert_array_equal(i, np.arange(5))


def test_sign_convention_on_real_dexycb_demos(shared_data):
    """On the real demonstrations the approach Z points from the hand toward the object, for
    the recorded left hands and for their mirrored (right-hand) copies."""
    from cell.model.object import load_object

    demos = load_demos(shared_data / "demos" / "dexycb")
    assert len(demos) >= 200
    objs = {}
    ok_left = ok_right = 0
    mirror = np.diag([-1.0, 1.0, 1.0])
    for d in demos:
        if d.object not in objs:
            objs[d.object] = load_object(shared_data / "objects" / "ycb" / f"{d.object}.ply", load_all(CELL_YAML).planner.object_sampling)
        o = objs[d.object]
        tips = (d.landmarks[4] + d.landmarks[8]) / 2
        _, i = o.query(tips[None])
        target = o.points[i[0]]
        hp = fit_hand_plane(d.landmarks, "left")
        ok_left += hp.approach @ (target - hp.origin) > 0
        hr = fit_hand_plane(d.landmarks @ mirror, "right")
        ok_right += hr.approach @ (mirror @ target - hr.origin) > 0
    assert ok_left == len(demos)
    assert ok_right == len(demos)


@pytest.mark.parametrize("row, value, error, match", [
    (3, np.nan, InvalidDemonstration, r"landmarks \[3\] are NaN"),
    (20, np.inf, InvalidDemonstration, r"landmarks \[20\] are NaN"),
    (0, -np.inf, InvalidDemonstration, r"landmarks \[0\] are NaN"),
    (7, 1e308, LandmarksOutOfRange, "more than a float"),
])
def test_compiled_landmark_check_refuses_what_the_python_checks_refuse(row, value, error, match):
    """A float (21, 3) array takes the compiled check (validate_landmarks' fast path); whatever
    it cannot pass must still reach the named errors of the full checks, not come back as
    landmarks. The span case: one joint at +1e308 and one at -1e308 overflow the span."""
    from cell.grasp.skill import validate_landmarks

    lm = np.ascontiguousarray(planar_hand(), dtype=np.float64)
    assert validate_landmarks(lm) is lm  # valid: the same array back, no copy
    bad = lm.copy()
    bad[row, 1] = value
    if value == 1e308:
        bad[0, 1] = -1e308
    with pytest.raises(error, match=match):
        validate_landmarks(bad)
    with pytest.raises(error, match=match):
        fit_hand_plane(bad, "left")


def test_hand_skill_in_one_compiled_call_is_the_pieces_bit_for_bit(shared_data):
    """skill_from_hand computes the plane, Eq. 1-2, the grasp point and the aperture in one
    compiled call: on real DexYCB demonstrations (every 3rd, as recorded and mirrored) it gives
    exactly what fit_hand_plane, contact_region and numpy give."""
    from cell.model.object import load_object

    g = load_all(CELL_YAML).gripper
    objs = {}
    mirror = np.diag([-1.0, 1.0, 1.0])
    demos = load_demos(shared_data / "demos" / "dexycb")[::3]
    for d in demos:
        if d.object not in objs:
            objs[d.object] = load_object(shared_data / "objects" / "ycb" / f"{d.object}.ply",
                                         load_all(CELL_YAML).planner.object_sampling)
        o = objs[d.object]
        for hand, lm in (("left", d.landmarks), ("right", d.landmarks @ mirror)):
            s = skill_from_hand(o, lm, hand, g.d1, g.d2)
            plane = fit_hand_plane(lm, hand)
            np.testing.assert_array_equal(s.hand_plane.hand2object, plane.hand2object)
            np.testing.assert_array_equal(s.contact_indices, contact_region(o, plane, g.d1, g.d2))
            np.testing.assert_array_equal(s.grasp_point, (lm[4] + lm[8]) / 2)
            assert s.aperture == float(np.linalg.norm(lm[4] - lm[8]))
            np.testing.assert_array_equal(s.approach, plane.approach)
            np.testing.assert_array_equal(s.closing_axis, plane.hand2object[:3, 1])


@pytest.mark.parametrize("bad, hand, match", [
    (lambda lm: np.tile(lm[:1], (21, 1)), "left", "coincide"),
    (lambda lm: lm, "both", "handedness"),
])
def test_skill_from_hand_refuses_a_degenerate_hand_by_name(bad, hand, match):
    obj = ObjectModel.from_trimesh(make_box_part_mesh(), "box", SAMPLING)
    with pytest.raises(InvalidDemonstration, match=match):
        skill_from_hand(obj, bad(planar_hand()), hand, d1=0.03, d2=0.15)
