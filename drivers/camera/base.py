"""The :class:`Camera` interface every backend implements, and the records they share: pinhole
intrinsics, RGB-D frames, deprojection.

Pixel convention (librealsense and the D435 data in ``../shared``): ``u`` is the column, ``v`` the
row, pixel centres at integer coordinates; ``X = (u - cx) Z / fx``, ``Y = (v - cy) Z / fy``.
Camera frame: x right, y down, z forward (optical frame).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from drivers.errors import InvalidPerceptionInput

from .errors import CameraError

REPO = Path(__file__).resolve().parents[2]


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics of the (colour-aligned) depth image; no distortion.

    ``depth_scale`` is raw depth units per metre (1000 for millimetre ``uint16``).
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    depth_scale: float = 1000.0

    @property
    def matrix(self) -> np.ndarray:
        """Camera matrix K, shape (3, 3)."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def scaled(self, factor: float) -> "Intrinsics":
        """Intrinsics of the image resized by ``factor`` (pixel centres kept at integers)."""
        return replace(self, width=int(round(self.width * factor)), height=int(round(self.height * factor)),
                       fx=self.fx * factor, fy=self.fy * factor,
                       cx=(self.cx + 0.5) * factor - 0.5, cy=(self.cy + 0.5) * factor - 0.5)

    def to_dict(self) -> dict:
        return {"width": self.width, "height": self.height, "fx": self.fx, "fy": self.fy,
                "cx": self.cx, "cy": self.cy, "depth_scale": self.depth_scale}


@dataclass(frozen=True)
class RGBDFrame:
    """One depth frame aligned to its colour frame.

    Attributes
    ----------
    color : ndarray, shape (H, W, 3), uint8
        RGB.
    depth : ndarray, shape (H, W), float32
        Depth along the optical axis [m]; 0 where there is no measurement.
    intrinsics : Intrinsics
        Of the colour grid (depth is aligned to it).
    timestamp_s : float
    index : int
        Frame number within the stream.
    """

    color: np.ndarray
    depth: np.ndarray
    intrinsics: Intrinsics
    timestamp_s: float = 0.0
    index: int = 0

    def __post_init__(self):
        h, w = self.depth.shape
        if self.color.shape[:2] != (h, w) or (w, h) != (self.intrinsics.width, self.intrinsics.height):
            raise InvalidPerceptionInput(
                f"depth {w}x{h}, colour {self.color.shape[1]}x{self.color.shape[0]} and intrinsics "
                f"{self.intrinsics.width}x{self.intrinsics.height} are not on one pixel grid")

    @property
    def color_bgr(self) -> np.ndarray:
        return np.ascontiguousarray(self.color[..., ::-1])

    def points(self, stride: int = 1, z_min: float = 0.0, z_max: float = np.inf) -> np.ndarray:
        """Valid pixels deprojected to the camera frame, shape (N, 3) [m]."""
        return deproject_depth(self.depth, self.intrinsics, stride=stride, z_min=z_min, z_max=z_max)[0]


def deproject_pixels(uv: np.ndarray, z: np.ndarray, intr: Intrinsics) -> np.ndarray:
    """Pixels (N, 2) ``[u, v]`` with depths (N,) [m] -> camera-frame points (N, 3) [m]."""
    uv = np.asarray(uv, dtype=float).reshape(-1, 2)
    z = np.asarray(z, dtype=float).reshape(-1)
    return np.column_stack([(uv[:, 0] - intr.cx) * z / intr.fx, (uv[:, 1] - intr.cy) * z / intr.fy, z])


def project_points(points: np.ndarray, intr: Intrinsics) -> np.ndarray:
    """Camera-frame points (N, 3) [m] -> pixels (N, 2) ``[u, v]``."""
    p = np.asarray(points, dtype=float).reshape(-1, 3)
    return np.column_stack([intr.fx * p[:, 0] / p[:, 2] + intr.cx, intr.fy * p[:, 1] / p[:, 2] + intr.cy])


def deproject_depth(depth: np.ndarray, intr: Intrinsics, stride: int = 1, z_min: float = 0.0,
                    z_max: float = np.inf, mask: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Back-project a depth image [m] (H, W).

    Returns
    -------
    points : ndarray, shape (N, 3)
        Camera-frame points [m] of the valid pixels (``z_min < z < z_max``, ``mask`` true).
    pixels : ndarray, shape (N, 2), int
        Their ``[u, v]``.
    """
    d = depth[::stride, ::stride]
    vv, uu = np.mgrid[0:depth.shape[0]:stride, 0:depth.shape[1]:stride]
    ok = np.isfinite(d) & (d > z_min) & (d < z_max)
    if mask is not None:
        ok &= mask[::stride, ::stride]
    z = d[ok].astype(float)
    u = uu[ok]
    v = vv[ok]
    pts = np.column_stack([(u - intr.cx) * z / intr.fx, (v - intr.cy) * z / intr.fy, z])
    return pts, np.column_stack([u, v])


def load_intrinsics(path: str | Path) -> Intrinsics:
    """Read an intrinsics JSON (``width``, ``height``, ``fx``, ``fy``, ``cx``, ``cy``,
    ``depth_scale``; the format of ``../shared/data/depth/d435/intrinsics.json``)."""
    p = Path(path)
    try:
        data = json.loads(p.read_text(encoding="utf-8"))
        return Intrinsics(width=int(data["width"]), height=int(data["height"]), fx=float(data["fx"]),
                          fy=float(data["fy"]), cx=float(data["cx"]), cy=float(data["cy"]),
                          depth_scale=float(data.get("depth_scale", 1000.0)))
    except FileNotFoundError as e:
        raise InvalidPerceptionInput(f"intrinsics file not found: {p}") from e
    except (ValueError, KeyError, TypeError) as e:
        raise InvalidPerceptionInput(f"intrinsics file {p} is not valid: {e!r}") from e


def load_depth(path: str | Path, depth_scale: float) -> np.ndarray:
    """Read a depth image as metres (H, W) float32, 0 = no measurement.

    ``.npy``: integer arrays are raw units (metres = value / ``depth_scale``), float arrays are
    metres already. ``.png``: 16-bit raw units.
    """
    p = Path(path)
    if not p.is_file():
        raise InvalidPerceptionInput(f"depth file not found: {p}")
    if p.suffix.lower() == ".npy":
        try:
            raw = np.load(p, allow_pickle=False)
        except Exception as e:  # numpy raises ValueError/OSError/EOFError on bad files
            raise InvalidPerceptionInput(f"cannot read depth {p}: {e}") from e
    else:
        import cv2

        raw = cv2.imread(str(p), cv2.IMREAD_ANYDEPTH)
        if raw is None:
            raise InvalidPerceptionInput(f"cannot read depth image {p}")
        if raw.dtype != np.uint16:
            raise InvalidPerceptionInput(f"depth PNG {p} must be 16-bit, got {raw.dtype}")
    if raw.ndim != 2:
        raise InvalidPerceptionInput(f"depth {p} must be a single-channel (H, W) image, got {raw.shape}")
    if np.issubdtype(raw.dtype, np.integer):
        depth = raw.astype(np.float32) / np.float32(depth_scale)
    elif np.issubdtype(raw.dtype, np.floating):
        depth = np.nan_to_num(raw.astype(np.float32), nan=0.0, posinf=0.0, neginf=0.0)
    else:
        raise InvalidPerceptionInput(f"depth {p} has unsupported dtype {raw.dtype}")
    depth[depth < 0] = 0.0
    return depth


def load_color(path: str | Path) -> np.ndarray:
    """Read a colour image as RGB uint8 (H, W, 3)."""
    import cv2

    p = Path(path)
    bgr = cv2.imread(str(p), cv2.IMREAD_COLOR) if p.is_file() else None
    if bgr is None:
        raise InvalidPerceptionInput(f"cannot read colour image {p}")
    return np.ascontiguousarray(bgr[..., ::-1])


def load_frame(depth_path, color_path, intrinsics_path, index: int = 0) -> RGBDFrame:
    """One aligned RGB-D frame from files (see :func:`load_depth`, :func:`load_intrinsics`)."""
    intr = load_intrinsics(intrinsics_path)
    return RGBDFrame(color=load_color(color_path), depth=load_depth(depth_path, intr.depth_scale),
                     intrinsics=intr, index=index)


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
