"""RealSense backend with the real pyrealsense2 SDK: a recording made from a software device and
played back through the SDK's playback device."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from cell.perception.errors import CameraError, CameraStreamEnded
from drivers.camera.base import Intrinsics, RGBDFrame
from drivers.camera.realsense import RealSenseCamera, align_depth_to_color, record_frames
from cell.config import CELL_YAML
from cell.configs import load_all


def _frames(n=6, w=96, h=64, seed=0):
    rng = np.random.default_rng(seed)
    intr = Intrinsics(w, h, 80.0, 80.5, 47.3, 31.6)
    return [RGBDFrame(color=rng.integers(0, 256, (h, w, 3), dtype=np.uint8),
                      depth=(0.4 + 0.01 * i + 0.2 * rng.random((h, w))).astype(np.float32)
                      * (rng.random((h, w)) > 0.05), intrinsics=intr, index=i) for i in range(n)]


def _play(path):
    rs = dataclasses.replace(load_all(CELL_YAML).camera.realsense, playback=str(path), timeout_s=2.0)
    return RealSenseCamera(rs, np.eye(4))


def test_software_device_recording_round_trip(tmp_path):
    """Every recorded frame comes back once, in order: depth to the 1 mm unit, colour exact."""
    frames = _frames()
    path = record_frames(tmp_path / "demo.db3", frames)
    assert path.is_file() and not list(tmp_path.glob("*.part*"))
    got = []
    with _play(path) as cam:
        # The SDK stores intrinsics as float32.
        assert dataclasses.astuple(cam.intrinsics) == pytest.approx(dataclasses.astuple(frames[0].intrinsics), abs=1e-5)
        with pytest.raises(CameraStreamEnded, match="no more frames"):
            while True:
                got.append(cam.read())
    assert [f.index for f in got] == list(range(len(frames)))
    for f, src in zip(got, frames):
        np.testing.assert_array_equal(f.color, src.color)
        np.testing.assert_allclose(f.depth, np.round(src.depth * 1000) / 1000, atol=1e-6)
        assert f.depth.dtype == np.float32 and f.intrinsics == cam.intrinsics


def test_mixed_frames_are_refused_and_leave_no_file(tmp_path):
    frames = _frames(2) + _frames(1, w=48, h=32)
    with pytest.raises(CameraError, match="one set of intrinsics"):
        record_frames(tmp_path / "mixed.db3", frames)
    assert not list(tmp_path.iterdir())


def test_recording_is_repeatable(tmp_path):
    """Non-real-time playback: the same frames on every run (no start-up race)."""
    path = record_frames(tmp_path / "r.db3", _frames(4))
    for _ in range(3):
        n = 0
        with _play(path) as cam:
            with pytest.raises(CameraStreamEnded):
                while True:
                    cam.read()
                    n += 1
        assert n == 4


def test_truncated_recording_is_a_named_error(tmp_path):
    path = record_frames(tmp_path / "t.db3", _frames(3))
    data = path.read_bytes()
    bad = tmp_path / "bad.db3"
    bad.write_bytes(data[: len(data) // 3])
    with pytest.raises(CameraError, match="cannot play the recording"):
        _play(bad).start()


def test_missing_recording_and_read_before_start(tmp_path):
    with pytest.raises(CameraError, match="not found"):
        _play(tmp_path / "nothing.db3").start()
    with pytest.raises(CameraError, match="before start"):
        _play(tmp_path / "nothing.db3").read()


def test_align_depth_to_color_moves_pixels_by_the_extrinsic():
    """A fronto-parallel plane seen by a depth camera 2 cm to the side lands shifted by f*b/z."""
    di = Intrinsics(80, 60, 70.0, 70.0, 39.5, 29.5)
    depth = np.full((60, 80), 0.5, np.float32)
    depth[:, 40:] = 0.0  # right half empty
    out = align_depth_to_color(depth, di, di, np.eye(3), np.array([0.02, 0.0, 0.0]))
    shift = 70.0 * 0.02 / 0.5  # 2.8 px
    cols = np.flatnonzero((out > 0).any(axis=0))
    assert cols.min() == pytest.approx(shift, abs=1) and cols.max() == pytest.approx(39 + shift, abs=1)
    assert np.allclose(out[out > 0], 0.5)
