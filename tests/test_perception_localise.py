"""Object localisation on sim renders of the real YCB / T-LESS meshes, and its named failures."""

from __future__ import annotations

import json

import numpy as np
import pytest

from cell.cli import main
from cell.model.object import load_object
from cell.perception.errors import LocalisationFailed, ObjectNotFound
from cell.perception.localise import localise, prepare_model
from perception_helpers import resting_pose, rot_err_deg, sim_camera
from cell.config import CELL_YAML
from cell.configs import load_all


@pytest.fixture(scope="module")
def drill(shared_data):
    m = load_object(shared_data / "objects" / "ycb" / "035_power_drill.ply", load_all(CELL_YAML).planner.object_sampling)
    return m, prepare_model(m, load_all(CELL_YAML).localisation)


@pytest.fixture(scope="module")
def tless05(shared_data):
    m = load_object(shared_data / "objects" / "tless" / "tless_obj_05.ply", load_all(CELL_YAML).planner.object_sampling)
    return m, prepare_model(m, load_all(CELL_YAML).localisation)


@pytest.mark.parametrize("which,yaw,xy,face", [("drill", 0.4, (0.02, -0.03), 0), ("drill", -2.0, (-0.05, 0.04), 1),
                                               ("tless05", 1.1, (0.03, 0.02), 0)])
def test_localise_sim_scene(which, yaw, xy, face, request):
    """Within 2 mm (object centre) and 1°, with fitness and RMSE reported."""
    model, tpl = request.getfixturevalue(which)
    pose = resting_pose(model.mesh, yaw, xy, face)
    cam = sim_camera([(model.mesh, pose)])
    frame = cam.render(cam.scene, np.random.default_rng(7)).frame
    res = localise(frame, tpl)
    gt = cam.object2camera(cam.scene.objects[0])
    c = model.mesh.bounds.mean(axis=0)
    te = np.linalg.norm(res.object2camera[:3, :3] @ c + res.object2camera[:3, 3] - (gt[:3, :3] @ c + gt[:3, 3]))
    # T-LESS 05 has a 2-fold symmetry about its z axis through the box centre.
    alt = gt @ np.diag([-1.0, -1.0, 1.0, 1.0])
    alt[:3, 3] = gt[:3, 3] + gt[:3, :3] @ (c - np.diag([-1.0, -1.0, 1.0]) @ c)
    re = min(rot_err_deg(res.object2camera, gt), rot_err_deg(res.object2camera, alt) if which == "tless05" else 180)
    assert te < 0.002 and re < 1.0
    assert res.fitness >= 0.93 and res.rmse_m <= 0.002 and res.agreement >= 0.9


def test_empty_table_is_object_not_found(drill):
    cam = sim_camera([])
    frame = cam.render(cam.scene, np.random.default_rng(0)).frame
    with pytest.raises(ObjectNotFound, match="no cluster"):
        localise(frame, drill[1])


def test_wrong_object_is_never_a_silent_pose(drill, tless05, shared_data):
    """A different part of similar size in view: a named failure, not a pose."""
    other = load_object(shared_data / "objects" / "tless" / "tless_obj_06.ply", load_all(CELL_YAML).planner.object_sampling)
    cam = sim_camera([(other.mesh, resting_pose(other.mesh, 0.7, (0.0, 0.0), 0))])
    frame = cam.render(cam.scene, np.random.default_rng(1)).frame
    with pytest.raises((LocalisationFailed, ObjectNotFound)):
        localise(frame, tless05[1])


def test_hand_mask_excludes_pixels(drill):
    """An exclude mask over the whole object leaves nothing to find."""
    model, tpl = drill
    cam = sim_camera([(model.mesh, resting_pose(model.mesh, 0.0))])
    r = cam.render(cam.scene, np.random.default_rng(2))
    with pytest.raises(ObjectNotFound):
        localise(r.frame, tpl, exclude_mask=r.labels == 1)


def test_cli_localise_on_files(drill, tmp_path, shared_data, capsys):
    """``cell localise`` on a sim frame saved as uint16 PNG + JSON intrinsics."""
    import cv2

    model, _ = drill
    cam = sim_camera([(model.mesh, resting_pose(model.mesh, 1.0, (0.01, 0.0)))])
    frame = cam.render(cam.scene, np.random.default_rng(3)).frame
    cv2.imwrite(str(tmp_path / "depth.png"), np.round(frame.depth * 1000).astype(np.uint16))
    cv2.imwrite(str(tmp_path / "color.png"), frame.color_bgr)
    (tmp_path / "intr.json").write_text(json.dumps(frame.intrinsics.to_dict()))
    out = tmp_path / "out" / "loc.json"
    rc = main(["localise", "--depth", str(tmp_path / "depth.png"), "--color", str(tmp_path / "color.png"),
               "--intrinsics", str(tmp_path / "intr.json"),
               "--object", str(shared_data / "objects" / "ycb" / "035_power_drill.ply"), "--json", str(out)])
    assert rc == 0
    data = json.loads(out.read_text())
    gt = cam.object2camera(cam.scene.objects[0])
    est = np.array(data["object2camera"])
    assert np.abs(est[:3, 3] - gt[:3, 3]).max() < 0.003 and rot_err_deg(est, gt) < 1.0
    assert {"fitness", "rmse_m", "time_s"} <= set(data)


def test_cli_localise_real_d435_without_the_part(tmp_path, shared_data, capsys):
    """The real D435 bin holds no mustard bottle: exit 2 with a named error, no JSON written."""
    d = shared_data / "depth" / "d435"
    out = tmp_path / "loc.json"
    rc = main(["localise", "--depth", str(d / "depth_000.npy"), "--color", str(d / "color_000.png"),
               "--intrinsics", str(d / "intrinsics.json"),
               "--object", str(shared_data / "objects" / "ycb" / "006_mustard_bottle.ply"), "--json", str(out)])
    assert rc == 2
    # the clutter localisation (the CLI's default since issue 16) refuses by its own names
    err = capsys.readouterr().err
    assert any(c in err for c in ("error: localisation_failed", "error: object_not_found",
                                  "error: not_found", "error: ambiguous")), err
    assert not out.exists() and not list(tmp_path.iterdir())


def test_cli_localise_bad_inputs(tmp_path, shared_data, capsys):
    d = shared_data / "depth" / "d435"
    rc = main(["localise", "--depth", str(tmp_path / "none.npy"), "--color", str(d / "color_000.png"),
               "--intrinsics", str(d / "intrinsics.json"),
               "--object", str(shared_data / "objects" / "ycb" / "006_mustard_bottle.ply")])
    assert rc == 2 and "error: invalid_perception_input" in capsys.readouterr().err
    small = np.zeros((10, 10), np.uint16)
    np.save(tmp_path / "small.npy", small)
    rc = main(["localise", "--depth", str(tmp_path / "small.npy"), "--color", str(d / "color_000.png"),
               "--intrinsics", str(d / "intrinsics.json"),
               "--object", str(shared_data / "objects" / "ycb" / "006_mustard_bottle.ply")])
    assert rc == 2 and "one pixel grid" in capsys.readouterr().err
