"""``open_camera(cfg)``: the backend named by ``config/camera.yaml`` ``backend``.

The backends import the interface from :mod:`drivers.camera.base`; only this module imports
the backends, so nothing imports the file that imports it.
"""

from __future__ import annotations

from drivers.errors import ConfigError

from .base import Camera
from .config import CameraConfig
from .files import FilesCamera
from .realsense import RealSenseCamera
from .sim import SimCamera


def open_camera(cfg: CameraConfig, scene=None) -> Camera:
    """Build the backend named by ``cfg.backend`` (not started).

    Parameters
    ----------
    scene : drivers.camera.sim.SimScene, optional
        What the ``sim`` backend renders (required for it).
    """
    t = cfg.camera2base_matrix
    if cfg.backend == "files":
        return FilesCamera(cfg.files, t)
    if cfg.backend == "realsense":
        return RealSenseCamera(cfg.realsense, t)
    if cfg.backend == "sim":
        if scene is None:
            raise ConfigError("the sim camera backend needs a SimScene to render")
        return SimCamera(cfg.sim, t, scene)
    raise ConfigError(f"unknown camera backend {cfg.backend!r}")
