"""Typed camera configuration (``config/camera.yaml``): the dataclasses and their checks; the
cell loads the YAML into them (``cell.hardware.load_camera_config``)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated

import numpy as np

from drivers.errors import ConfigError
from drivers.transforms import check_transform

from .base import Intrinsics

BACKENDS = ("realsense", "files", "sim")

#: A path field: the loader resolves a relative name against the YAML file that names it
#: (``cell.config.ConfigPath``; drivers/ depends on nothing in cell, so the marker is repeated).
Path_ = Annotated[str, "path"]


@dataclass(frozen=True)
class RealSenseConfig:
    """pyrealsense2 backend: a live device, or playback of a recording when ``playback`` is set."""

    serial: str  # empty: first device found
    playback: Path_  # recording to play instead of a live device (.bag / .db3)
    width: int
    height: int
    fps: int
    real_time: bool  # playback: False delivers every recorded frame, however slow we read
    timeout_s: float  # no frame within this -> CameraError (live) / end of recording
    sync_tolerance_s: float  # depth and colour stamps closer than this form one frame


@dataclass(frozen=True)
class FilesConfig:
    """A folder of aligned depth + colour files and one intrinsics JSON."""

    directory: Path_
    depth_pattern: str
    color_pattern: str
    intrinsics: str  # file name inside ``directory``
    loop: bool


@dataclass(frozen=True)
class DepthNoiseConfig:
    """Stereo depth error model of a D435-like camera.

    RMS depth error ``sigma_z = z**2 * subpixel_rms_px / (depth_focal_px * baseline_m)`` (Intel's
    D400 depth-RMS formula), then quantisation to ``1 / depth_scale``; pixels at depth
    discontinuities drop out with ``edge_dropout_prob``, others at random with ``random_dropout``.
    """

    baseline_m: float
    depth_focal_px: float
    subpixel_rms_px: float
    edge_jump_m: float
    edge_dropout_prob: float
    random_dropout: float
    min_z_m: float
    max_z_m: float


@dataclass(frozen=True)
class SimCameraConfig:
    """Ray-cast RGB-D renders of meshes on a table (the base frame's z = 0 plane)."""

    intrinsics: Intrinsics
    table_size_m: float
    noise: DepthNoiseConfig
    seed: int


@dataclass(frozen=True)
class CameraConfig:
    """``config/camera.yaml``: which backend, its settings, and where the camera is."""

    backend: str
    camera2base: list[list[float]]
    realsense: RealSenseConfig
    files: FilesConfig
    sim: SimCameraConfig

    def __post_init__(self) -> None:
        if self.backend not in BACKENDS:
            raise ConfigError(f"camera.backend must be realsense, files or sim, got {self.backend!r}")
        _ = self.camera2base_matrix  # validates the extrinsic now rather than at first use

    @property
    def camera2base_matrix(self) -> np.ndarray:
        return check_transform(np.array(self.camera2base, dtype=float), "camera2base")
