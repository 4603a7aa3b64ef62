"""The camera interface every backend implements, and the factory that picks one from config."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .base import Intrinsics, RGBDFrame
from .config import CameraConfig

REPO = Path(__file__).resolve().parents[2]


class Camera:
    """An RGB-D camera: ``start()``, then ``read()`` aligned frames, then ``stop()``.

    Reading before ``start()`` is an error, not ``None``. Usable as a context manager.
    """

    def __init__(self, camera2base: np.ndarray):
        self.camera2base = np.asarray(camera2base, dtype=float)
        self._started = False

    @property
    def intrinsics(self) -> Intrinsics:
        raise NotImplementedError

    def start(self) -> "Camera":
        self._started = True
        return self

    def read(self) -> RGBDFrame:
        """The next frame, depth aligned to colour.

        Raises
        ------
        CameraStreamEnded
            A recording has no more frames.
        CameraError
            Not started, or the device stopped delivering.
        """
        from cell.perception.errors import CameraError

        if not self._started:
            raise CameraError(f"{type(self).__name__}.read() before start()")
        return self._read()

    def _read(self) -> RGBDFrame:
        raise NotImplementedError

    def stop(self) -> None:
        self._started = False

    def __enter__(self) -> "Camera":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


def resolve_path(p: str) -> Path:
    """Config paths are relative to the repository root."""
    q = Path(p)
    return q if q.is_absolute() else REPO / q


def open_camera(cfg: CameraConfig, scene=None) -> Camera:
    """Build the backend named by ``cfg.backend`` (not started).

    Parameters
    ----------
    scene : drivers.camera.sim.SimScene, optional
        What the ``sim`` backend renders (required for it).
    """
    from cell.errors import ConfigError

    t = cfg.camera2base_matrix
    if cfg.backend == "files":
        from .files import FilesCamera

        return FilesCamera(cfg.files, t)
    if cfg.backend == "realsense":
        from .realsense import RealSenseCamera

        return RealSenseCamera(cfg.realsense, t)
    if cfg.backend == "sim":
        from .sim import SimCamera

        if scene is None:
            raise ConfigError("the sim camera backend needs a SimScene to render")
        return SimCamera(cfg.sim, t, scene)
    raise ConfigError(f"unknown camera backend {cfg.backend!r}")
