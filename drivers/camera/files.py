"""``files`` backend: aligned depth (``.npy`` / 16-bit ``.png``) + colour images + intrinsics JSON,
e.g. the real D435 frames in ``../shared/data/depth/d435``."""

from __future__ import annotations

import numpy as np

from .base import Camera, Intrinsics, RGBDFrame, load_color, load_depth, load_intrinsics, resolve_path
from .config import FilesConfig
from .errors import CameraError, CameraStreamEnded


class FilesCamera(Camera):
    """Plays the matching ``depth_pattern`` / ``color_pattern`` files of a folder in name order."""

    def __init__(self, cfg: FilesConfig, camera2base: np.ndarray):
        super().__init__(camera2base)
        self.cfg = cfg
        self.directory = resolve_path(cfg.directory)
        self._intr: Intrinsics | None = None
        self._pairs: list = []
        self._next = 0

    @property
    def intrinsics(self) -> Intrinsics:
        if self._intr is None:
            raise CameraError("FilesCamera: intrinsics are known after start()")
        return self._intr

    def start(self) -> "FilesCamera":
        if not self.directory.is_dir():
            raise CameraError(f"files camera: folder not found: {self.directory}")
        depths = sorted(self.directory.glob(self.cfg.depth_pattern))
        colors = sorted(self.directory.glob(self.cfg.color_pattern))
        if not depths or len(depths) != len(colors):
            raise CameraError(f"files camera: {len(depths)} depth and {len(colors)} colour files "
                              f"in {self.directory}; need the same non-zero number")
        self._intr = load_intrinsics(self.directory / self.cfg.intrinsics)
        self._pairs = list(zip(depths, colors))
        self._next = 0
        return super().start()

    def _read(self) -> RGBDFrame:
        if self._next >= len(self._pairs):
            if not self.cfg.loop:
                raise CameraStreamEnded(f"files camera: all {len(self._pairs)} frames of {self.directory} read")
            self._next = 0
        i = self._next
        self._next += 1
        d, c = self._pairs[i]
        return RGBDFrame(color=load_color(c), depth=load_depth(d, self.intrinsics.depth_scale),
                         intrinsics=self.intrinsics, timestamp_s=float(i), index=i)
