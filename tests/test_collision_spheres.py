"""Sphere decomposition: coverage/protrusion targets on a shared mesh, the cache, open meshes,
bad meshes; force closure; the Fig. 1 loop on a parametric internal-grasp part."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import trimesh

from cell.collision import NoVolume, decompose_mesh, force_closure
from cell.collision.spheres import GripperSpheres, decompose_box
from cell.model.gripper import ParallelGripper
from cell.model.object import ObjectModel
from cell.config import CELL_YAML
from cell.configs import load_all

SAMPLING = replace(load_all(CELL_YAML).planner.object_sampling,
                   spacing=0.002, max_points=20000, seed=0)


@pytest.fixture(scope="module")
def dcfg():
    return replace(load_all(CELL_YAML).collision.decomposition, coverage_samples=8000)


def test_shared_mesh_meets_targets_and_is_cached(shared_data, dcfg, tmp_path):
    """T-LESS obj_04: >= 95 % coverage, <= 2 mm protrusion; the second call reads the cache."""
    m = trimesh.load(shared_data / "objects/tless/tless_obj_04.ply", force="mesh")
    s, rep = decompose_mesh(m, dcfg, "tless_obj_04", cache_dir=tmp_path)
    assert rep.coverage >= 0.95 and rep.protrusion_max_m <= 0.002
    assert not rep.cached and len(list(tmp_path.glob("*.npz"))) == 1
    s2, rep2 = decompose_mesh(m, dcfg, "tless_obj_04", cache_dir=tmp_path)
    assert rep2.cached and np.array_equal(s2.radii, s.radii)


def test_open_mesh_is_a_shell(dcfg):
    """A box with its lid removed encloses nothing: it is decomposed as a surface skin."""
    b = trimesh.creation.box((0.03, 0.03, 0.03))
    top = b.face_normals[:, 2] > 0.9
    m = trimesh.Trimesh(b.vertices, b.faces[~top])
    s, rep = decompose_mesh(m, dcfg, "open_box")
    assert rep.volume_kind == "shell" and rep.coverage >= 0.9 and rep.protrusion_max_m <= 0.002
    # The inside of the cup stays free.
    assert not s.contains(np.array([[0.0, 0.0, 0.0]]))[0]


def test_flat_mesh_has_no_volume(dcfg):
    m = trimesh.Trimesh([[0, 0, 0], [0.01, 0, 0], [0, 0.01, 0], [0.01, 0.01, 0]], [[0, 1, 2], [1, 3, 2]])
    with pytest.raises(NoVolume, match="flat"):
        decompose_mesh(m, dcfg, "sheet")


def test_box_cover_protrusion_bound():
    """Analytic box cover: every sphere stays within depth + protrusion of the faces."""
    s = decompose_box([0.02, 0.01, 0.1], 0.002, 0.002)
    half = np.array([0.01, 0.005, 0.05])
    reach = np.abs(s.centers) + s.radii[:, None]
    assert (reach - half).max() <= 0.002 + 1e-12
    rng = np.random.default_rng(0)
    pts = (rng.random((5000, 3)) - 0.5) * 2 * half
    assert s.contains(pts).mean() >= 0.99


def test_gripper_spheres_follow_the_opening():
    g = GripperSpheres(load_all(CELL_YAML).gripper, 0.0015, 0.002, 0.002)
    a, b = g.at(0.02), g.at(0.06)
    f1 = a.labels == 0
    assert np.allclose(b.centers[f1, 1] - a.centers[f1, 1], 0.02)
    # External: finger 1 body beyond its pad face (+y); internal: inside it.
    assert a.centers[f1, 1].min() - a.radii[f1].max() > 0.0
    c = g.at(0.04, internal=True)
    assert c.centers[c.labels == 0, 1].max() < 0.02


def _ball(radius=0.03):
    return ObjectModel.from_trimesh(trimesh.creation.icosphere(4, radius), "ball", SAMPLING)


def test_force_closure_on_a_ball():
    """Pads across a ball's centre are antipodal; 20 mm off-centre the contact normals are ~40 deg
    from the grasp line, outside the μ = 0.5 cone (26.6 deg)."""
    obj, g = _ball(), load_all(CELL_YAML).gripper
    fc_cfg = load_all(CELL_YAML).collision.force_closure
    pose = np.eye(4)
    assert force_closure(obj, g, pose, 0.06, False, fc_cfg).force_closure
    off = np.eye(4)
    off[0, 3] = 0.02
    r = force_closure(obj, g, off, 2 * np.sqrt(0.03**2 - 0.02**2), False, fc_cfg)
    assert not r.force_closure and r.reason == "outside_friction_cone"
    far = np.eye(4)
    far[2, 3] = 0.2
    assert force_closure(obj, g, far, 0.06, False, fc_cfg).reason == "too_few_contacts"


def test_loop_gives_collision_free_internal_grasp():
    """Fig. 1 loop on the parametric pipe: a random start near the mouth ends collision-free and
    in force closure; without the loop the least-squares fit leaves a flat pad's edges in the
    wall (the rounded outer faces clear it)."""
    from cell.bench.escape import hole_frame, hole_region, random_pose
    from cell.collision.parametric import PARTS
    from cell.collision.planner import CollisionScene, floor_under, plan_collision_free
    from cell.grasp.skill import Skill

    build, hole = PARTS["param_water_pipe"]
    obj = ObjectModel.from_trimesh(build(), "pipe", SAMPLING)
    g = load_all(CELL_YAML).gripper
    ccfg = load_all(CELL_YAML).collision
    ccfg = replace(ccfg, decomposition=replace(ccfg.decomposition, cache_dir=""))
    a, mouth, diam, usable = hole_frame(obj, hole)
    skill = Skill.from_region(obj, hole_region(obj, a, mouth, diam, usable), -a, internal=True)
    scene = CollisionScene(obj, g, ccfg, floor_under(obj, a, 0.001))
    pose = random_pose(np.random.default_rng(3), a, mouth, diam, 0.01, np.radians(10), 0.004)
    pc = load_all(CELL_YAML).planner
    sg = plan_collision_free(scene, pc, pose, 0.030, internal=True, skill=skill)
    assert sg.collision_free and sg.force_closure.force_closure
    assert scene.check(sg.grasp.gripper2object, sg.grasp.opening, True).object_clearance == np.inf
    # flat outer faces (finger.outer_radius null): the least-squares fit leaves the pad's corners
    # in the bore wall; the rounded faces of config/gripper.yaml (session 13) clear it there
    flat = ParallelGripper(replace(g.config, finger=replace(g.config.finger, outer_radius=None)))
    flat_scene = CollisionScene(obj, flat, ccfg, floor_under(obj, a, 0.001))
    raw = plan_collision_free(flat_scene, pc, pose, 0.030, internal=True, avoid=False, skill=skill)
    assert not raw.collision_free and raw.check.object_clearance < 0
    raw = plan_collision_free(scene, pc, pose, 0.030, internal=True, avoid=False, skill=skill)
    assert raw.collision_free


def test_loop_on_jig_keeps_tip_above_floor():
    """Parametric jig (20 mm plate on the floor, 45 mm through hole): the fit wants the pad
    centred in the 20 mm wall, which puts the finger tips into the support plane; the loop
    escapes upward and re-plans with the depth held. Result: free of object and floor, force
    closure, a converged fit with both pads in contact (``optimal``)."""
    from cell.bench.escape import hole_frame, hole_region, random_pose
    from cell.collision.parametric import PARTS
    from cell.collision.planner import CollisionScene, floor_under, plan_collision_free
    from cell.grasp.skill import Skill

    build, hole = PARTS["param_jig"]
    obj = ObjectModel.from_trimesh(build(), "jig", SAMPLING)
    g = load_all(CELL_YAML).gripper
    ccfg = load_all(CELL_YAML).collision
    ccfg = replace(ccfg, decomposition=replace(ccfg.decomposition, cache_dir=""))
    a, mouth, diam, usable = hole_frame(obj, hole)
    skill = Skill.from_region(obj, hole_region(obj, a, mouth, diam, usable), -a, internal=True)
    scene = CollisionScene(obj, g, ccfg, floor_under(obj, a, 0.001))
    pc = load_all(CELL_YAML).planner
    rng = np.random.default_rng(7)
    escaped = 0
    for _ in range(3):
        pose = random_pose(rng, a, mouth, diam, 0.01, np.radians(15), 0.1 * diam)
        sg = plan_collision_free(scene, pc, pose, 0.030, internal=True, skill=skill)
        escaped += bool(sg.escapes)
        assert sg.collision_free and sg.force_closure.force_closure and sg.optimal
        assert sg.check.floor_clearance >= 0.0
    assert escaped >= 1, "at least one start must have needed the escape"


@pytest.mark.parametrize("name", ["tless/tless_obj_10", "industrial/itodd_obj_16"])
def test_grazing_rays_and_cracks_stay_within_protrusion(shared_data, dcfg, tmp_path, name):
    """T-LESS obj_10 (watertight: one grazing ray once put a 21 mm sphere outside the part, 37.9 mm
    protrusion) and ITODD obj_16 (open, cracked: 4.29 mm) meet >= 95 % / <= 2 mm."""
    m = trimesh.load(shared_data / f"objects/{name}.ply", force="mesh")
    _, rep = decompose_mesh(m, dcfg, name, cache_dir=tmp_path)
    assert rep.coverage >= 0.95 and rep.protrusion_max_m <= 0.002, rep


def test_clamp_to_exterior_cuts_only_unseparated_spheres():
    """A centre 1 mm outside a plane that was labelled inside is cut to protrusion - u; a centre
    really inside (the exterior beyond the surface) keeps depth + protrusion."""
    from cell.collision.spheres import clamp_to_exterior

    p, h = 0.0015, 0.001
    ext = np.array([[0.0, 0.0, z] for z in np.arange(0.002, 0.02, h)])  # exterior above z = 0
    ext_u = ext[:, 2]
    # really inside: centre at z = -1 mm, depth 1 mm
    r_in = clamp_to_exterior(np.array([[0.0, 0.0, -0.001]]), np.array([0.001 + p]), np.array([0.001]),
                             ext, ext_u, p, h)
    assert r_in[0] == pytest.approx(0.001 + p)
    # mislabelled: centre at z = +1 mm (outside, u = 1 mm) but given radius u + p
    r_out = clamp_to_exterior(np.array([[0.0, 0.0, 0.001]]), np.array([0.001 + p]), np.array([0.001]),
                              ext, ext_u, p, h)
    assert r_out[0] == pytest.approx(p - 0.001, abs=1e-9)


def test_centre_jaw_puts_both_pads_on_the_part():
    """A 40 mm box grasped across y with the gripper 8 mm off centre: the symmetric jaw stops
    when finger 1 touches (finger 2 clear); closing each finger to its own contact centres the
    gripper (y -> 0) at a 40 mm opening, both pads in contact, force closure."""
    from cell.collision.planner import CollisionScene, centre_jaw, contact_opening, open_to_contact
    from cell.collision.quality import force_closure

    obj = ObjectModel.from_trimesh(trimesh.creation.box((0.03, 0.04, 0.03)), "box40", SAMPLING)
    g = load_all(CELL_YAML).gripper
    ccfg = load_all(CELL_YAML).collision
    ccfg = replace(ccfg, decomposition=replace(ccfg.decomposition, cache_dir="", coverage_samples=4000))
    scene = CollisionScene(obj, g, ccfg, None)
    pose = np.eye(4)
    pose[:3, :3] = np.column_stack([[-1.0, 0, 0], [0, 1.0, 0], [0, 0, -1.0]])  # approach from above
    pose[:3, 3] = [0.0, 0.008, 0.0]
    o_sym = open_to_contact(scene, pose, g.d_max, False)
    assert o_sym is not None
    fc_sym = force_closure(obj, g, pose, o_sym, False, ccfg.force_closure)
    assert not fc_sym.force_closure and min(fc_sym.contacts) == 0
    assert contact_opening(scene, pose, o_sym, False) == o_sym
    out = centre_jaw(scene, pose, o_sym)
    assert out is not None
    p2, o2 = out
    assert abs(p2[1, 3]) < 0.001 and abs(o2 - 0.040) < 0.003
    fc = force_closure(obj, g, p2, o2, False, ccfg.force_closure)
    assert fc.force_closure and min(fc.contacts) >= ccfg.force_closure.min_contacts
    assert not scene.check(p2, o2).colliding


def test_wall_thinner_than_the_grid_is_covered(dcfg):
    """A closed 0.8 mm plate (thinner than the 1.5 mm grid, like the YCB bowl's wall) holds few
    cell centres; the surface-centred spheres bring it to >= 95 % within the protrusion bound."""
    m = trimesh.creation.box((0.03, 0.03, 0.0008))
    m.apply_transform(trimesh.transformations.rotation_matrix(np.radians(30), [1.0, 0.3, 0.0]))
    _, grid_only = decompose_mesh(m, replace(dcfg, min_coverage=0.0), "plate")
    assert grid_only.coverage < 0.9          # the grid alone misses most of the wall
    _, rep = decompose_mesh(m, dcfg, "plate")
    assert rep.volume_kind == "watertight" and rep.n_spheres > grid_only.n_spheres
    assert rep.coverage >= 0.95 and rep.protrusion_max_m <= dcfg.protrusion + 1e-6, rep
