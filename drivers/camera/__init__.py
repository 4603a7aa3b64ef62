"""RGB-D camera backends behind one :class:`~drivers.camera.base.Camera` interface, chosen by
``config/camera.yaml``: ``realsense`` (live D435 or a recording), ``files`` (depth + colour +
intrinsics on disk) and ``sim`` (ray-cast renders with a D435-like depth noise model)."""

from .base import Camera, Intrinsics, RGBDFrame, deproject_depth, deproject_pixels, load_frame, project_points
from .config import CameraConfig
from .factory import open_camera

__all__ = ["Camera", "CameraConfig", "Intrinsics", "RGBDFrame", "deproject_depth", "deproject_pixels",
           "load_frame", "open_camera", "project_points"]
