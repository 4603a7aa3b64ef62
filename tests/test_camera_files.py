"""Files backend on the real D435 frames, depth loading, deprojection, camera config."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from cell.perception.errors import CameraError, CameraStreamEnded, InvalidPerceptionInput
from drivers.camera.base import deproject_depth, deproject_pixels, load_depth, load_intrinsics, project_points
from drivers.camera.factory import open_camera
from cell.hardware import load_camera_config
from cell.config import CELL_YAML
from cell.configs import load_all


def test_files_camera_on_real_d435_frames(shared_data):
    """Three aligned 1280x720 frames in metres, then CameraStreamEnded."""
    cfg = load_all(CELL_YAML).camera
    cfg = dataclasses.replace(cfg, backend="files",
                              files=dataclasses.replace(cfg.files, directory=str(shared_data / "depth" / "d435")))
    cam = open_camera(cfg)
    frames = []
    with cam:
        with pytest.raises(CameraStreamEnded):
            while True:
                frames.append(cam.read())
    assert len(frames) == 3
    meta = json.loads((shared_data / "depth" / "d435" / "intrinsics.json").read_text())
    for f, key in zip(frames, ("000", "001", "002")):
        assert f.depth.shape == (720, 1280) and f.color.shape == (720, 1280, 3)
        valid = f.depth > 0
        assert valid.mean() == pytest.approx(meta["frames"][key]["valid_fraction"], abs=1e-3)
        assert np.median(f.depth[valid]) == pytest.approx(meta["frames"][key]["depth_p50_mm"] / 1000, abs=1e-3)
    assert np.allclose(cam.camera2base, cfg.camera2base_matrix)


def test_deprojection_follows_the_documented_formula(shared_data):
    intr = load_intrinsics(shared_data / "depth" / "d435" / "intrinsics.json")
    depth = load_depth(shared_data / "depth" / "d435" / "depth_000.npy", intr.depth_scale)
    raw = np.load(shared_data / "depth" / "d435" / "depth_000.npy")
    pts, px = deproject_depth(depth, intr, stride=7)
    u, v = px[100]
    z = raw[v, u] / 1000.0
    assert pts[100] == pytest.approx([(u - 651.32) * z / 927.17, (v - 349.62) * z / 927.37, z], abs=1e-6)
    np.testing.assert_allclose(project_points(pts[:50], intr), px[:50], atol=1e-6)
    np.testing.assert_allclose(deproject_pixels(px[:50], pts[:50, 2], intr), pts[:50], atol=1e-9)


def test_depth_formats(tmp_path):
    """uint16 .npy and 16-bit PNG are raw units, float .npy is metres; bad files are named errors."""
    import cv2

    raw = (np.arange(12, dtype=np.uint16).reshape(3, 4) * 100)
    np.save(tmp_path / "d.npy", raw)
    cv2.imwrite(str(tmp_path / "d.png"), raw)
    np.save(tmp_path / "f.npy", raw.astype(np.float32) / 1000)
    for name in ("d.npy", "d.png", "f.npy"):
        np.testing.assert_allclose(load_depth(tmp_path / name, 1000.0), raw / 1000.0, rtol=1e-6)
    cv2.imwrite(str(tmp_path / "rgb.png"), np.zeros((3, 4, 3), np.uint8))
    np.save(tmp_path / "rgb.npy", np.zeros((3, 4, 3), np.uint16))
    with pytest.raises(InvalidPerceptionInput, match="16-bit"):
        load_depth(tmp_path / "rgb.png", 1000.0)
    with pytest.raises(InvalidPerceptionInput, match="single-channel"):
        load_depth(tmp_path / "rgb.npy", 1000.0)
    with pytest.raises(InvalidPerceptionInput, match="not found"):
        load_depth(tmp_path / "missing.npy", 1000.0)
    (tmp_path / "i.json").write_text('{"width": 4}')
    with pytest.raises(InvalidPerceptionInput, match="not valid"):
        load_intrinsics(tmp_path / "i.json")


def test_files_camera_empty_folder(tmp_path):
    cfg = load_all(CELL_YAML).camera
    cfg = dataclasses.replace(cfg, backend="files", files=dataclasses.replace(cfg.files, directory=str(tmp_path)))
    with pytest.raises(CameraError, match="need the same non-zero number"):
        open_camera(cfg).start()


def test_camera_config_rejects_bad_extrinsic(tmp_path):
    from cell.errors import CellError

    import yaml

    from cell.config import CONFIG_DIR

    src = tmp_path / "camera.yaml"

    data = yaml.safe_load((CONFIG_DIR / "camera.yaml").read_text())
    data["camera2base"][0][0] = 2.0
    src.write_text(yaml.safe_dump(data))
    with pytest.raises(CellError, match="camera2base"):
        load_camera_config(str(src))
