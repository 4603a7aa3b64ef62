"""The real YCB-Video frame (../shared/data/real/ycbv_scene50_frame629, Asus Xtion, BOP layout):
the cracker box and the mustard bottle found among the other objects of the frame."""

import json

import numpy as np
import pytest
from cell.config import CELL_YAML
from cell.configs import load_all


def _pose(o) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    t = np.eye(4)
    t[:3, :3] = Rotation.from_quat(o["q_xyzw"]).as_matrix()
    t[:3, 3] = o["t_m"]
    return t


@pytest.fixture(scope="module")
def ycbv(shared_data):
    from drivers.camera.base import load_frame

    d = shared_data / "real" / "ycbv_scene50_frame629"
    frame = load_frame(d / "test/000050/depth/000629.png", d / "test/000050/rgb/000629.png", d / "intrinsics.json")
    gt = {o["name"]: _pose(o) for o in json.loads((d / "ground_truth.json").read_text())["objects"]}
    return d, frame, gt


def _cracker(ycbv):
    from cell.commands.perception import _load_scaled
    from cell.perception.scene_match import prepare_clutter_model

    d, frame, gt = ycbv
    tpl = prepare_clutter_model(_load_scaled(str(d / "models" / "obj_000002.ply"), 0.001), load_all(CELL_YAML).clutter_localisation)
    # models_info.json: 71.7 x 164.0 x 213.5 mm; d here is the box diagonal (278.6 mm, BOP's
    # diameter is the largest point distance, 269.6 mm)
    assert abs(tpl.diameter - 0.2786) < 0.002
    return tpl, frame, gt["003_cracker_box"]


def test_cracker_box_single_answer_within_a_tenth_of_its_diameter(ycbv):
    """The frame holds a second box of nearly the cracker box's size (the drill's, top left, about
    1 d away), which depth alone does not tell apart from it. Until session 9 the single answer was
    `ambiguous` against it; since session 10 a rival must be another pose at the same place (an
    alternative pose of the same object), so the more confident of the two boxes is the answer:
    the cracker box within 0.1 d, with a margin against its own alternative poses."""
    from cell.perception.scene_match import _add_s, localise_in_clutter

    tpl, frame, gt = _cracker(ycbv)
    r = localise_in_clutter(frame, tpl)
    assert _add_s(tpl, r.object2camera, gt) < 0.1 * tpl.diameter
    assert r.margin >= tpl.cfg.decision.ambiguous_margin


def test_cracker_box_within_a_tenth_of_its_diameter(ycbv):
    """Among the ``--all`` instances (at most two: the frame's second box of nearly the same size,
    the drill's, is the other), one is the cracker box within 0.1 d. Session 9: found (it was
    refused: the true box's hidden bottom lies up to 13.5 mm below the fitted table plane at 1.03 m,
    which the flat 1 cm table check called inside the table, and the mustard bottle in front of it
    counted as outline continuation)."""
    from cell.perception.scene_match import _add_s, localise_in_clutter

    tpl, frame, gt = _cracker(ycbv)
    r = localise_in_clutter(frame, tpl, all_instances=True)
    errs = [_add_s(tpl, d.object2camera, gt) for d in r.instances]
    assert min(errs) < 0.1 * tpl.diameter, errs
    assert len(r.instances) <= 2


def test_mustard_within_a_tenth_of_its_diameter_against_its_point_set(ycbv, shared_data):
    """The mustard's reference is a 2620-point YCB-Video point set in its own frame; our mesh
    (../shared/data/objects/ycb) may sit in another frame, so ADD-S is taken surface to
    surface: each reference point at the true pose to the nearest model point at ours. Session 9:
    found as the single answer (its true pose was voted but ranked out by the cracker box's many
    clusters; the quick check's region cap lets it into the rendered check)."""
    from scipy.spatial import cKDTree

    from cell.model.object import load_object
    from cell.perception.scene_match import localise_in_clutter, prepare_clutter_model

    d, frame, gt = ycbv
    model = load_object(shared_data / "objects" / "ycb" / "006_mustard_bottle.ply", load_all(CELL_YAML).planner.object_sampling)
    tpl = prepare_clutter_model(model, load_all(CELL_YAML).clutter_localisation)
    r = localise_in_clutter(frame, tpl)
    ref = np.loadtxt(d / "models_points_posecnn" / "006_mustard_bottle.points.xyz")
    g = gt["006_mustard_bottle"]
    ref_cam = ref @ g[:3, :3].T + g[:3, 3]
    est = np.asarray(model.points) @ r.object2camera[:3, :3].T + r.object2camera[:3, 3]
    err = float(cKDTree(est).query(ref_cam)[0].mean())
    assert err < 0.1 * tpl.diameter, err
