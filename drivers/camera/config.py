"""Typed camera configuration (``config/camera.yaml``)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class RealSenseConfig:
    """pyrealsense2 backend: a live device, or playback of a recording when ``playback`` is set."""

    serial: str = ""            # empty: first device found
    playback: str = ""          # recording to play instead of a live device (.bag / .db3)
    width: int = 1280
    height: int = 720
    fps: int = 30
    real_time: bool = False     # playback: False delivers every recorded frame, however slow we read
    timeout_s: float = 5.0      # no frame within this -> CameraError (live) / end of recording
    sync_tolerance_s: float = 0.010  # depth and colour stamps closer than this form one frame


@dataclass(frozen=True)
class FilesConfig:
    """A folder of aligned depth + colour files and one intrinsics JSON."""

    directory: str = "../shared/data/depth/d435"
    depth_pattern: str = "depth_*.npy"
    color_pattern: str = "color_*.png"
    intrinsics: str = "intrinsics.json"
    loop: bool = False


@dataclass(frozen=True)
class DepthNoiseConfig:
    """Stereo depth error model of a D435-like camera.

    RMS depth error ``sigma_z = z**2 * subpixel_rms_px / (depth_focal_px * baseline_m)`` (Intel's
    D400 depth-RMS formula), then quantisation to ``1 / depth_scale``; pixels at depth
    discontinuities drop out with ``edge_dropout_prob``, others at random with ``random_dropout``.
    """

    baseline_m: float = 0.050
    depth_focal_px: float = 640.0
    subpixel_rms_px: float = 0.08
    edge_jump_m: float = 0.010
    edge_dropout_prob: float = 0.6
    random_dropout: float = 0.002
    min_z_m: float = 0.28
    max_z_m: float = 3.0


@dataclass(frozen=True)
class SimCameraConfig:
    """Ray-cast RGB-D renders of meshes on a table (the base frame's z = 0 plane)."""

    width: int = 1280
    height: int = 720
    fx: float = 927.17
    fy: float = 927.37
    cx: float = 651.32
    cy: float = 349.62
    depth_scale: float = 1000.0
    table_size_m: float = 1.2
    noise: DepthNoiseConfig = DepthNoiseConfig()
    seed: int = 0


@dataclass(frozen=True)
class CameraConfig:
    """``config/camera.yaml``: which backend, its settings, and where the camera is."""

    backend: str
    camera2base: list[list[float]]
    realsense: RealSenseConfig = RealSenseConfig()
    files: FilesConfig = FilesConfig()
    sim: SimCameraConfig = SimCameraConfig()

    @property
    def camera2base_matrix(self) -> np.ndarray:
        from cell.transforms import check_transform

        return check_transform(np.array(self.camera2base, dtype=float), "camera2base")


def load_camera_config(path: str = "camera.yaml") -> CameraConfig:
    """Load and check ``config/camera.yaml`` (or another file of that form)."""
    from cell.config import load_dataclass
    from cell.errors import ConfigError

    cfg = load_dataclass(CameraConfig, path)
    if cfg.backend not in ("realsense", "files", "sim"):
        raise ConfigError(f"camera.backend must be realsense, files or sim, got {cfg.backend!r}")
    _ = cfg.camera2base_matrix  # validates the extrinsic now rather than at first use
    return cfg
