"""Rigid transforms. Every transform is a 4x4 homogeneous matrix named ``a2b``: it maps
coordinates expressed in frame ``a`` into frame ``b`` (``camera2base @ object2camera`` is
``object2base``). Lengths in metres, angles in radians.
"""

from __future__ import annotations

import math

import numpy as np

from drivers.errors import CellError


def skew(v: np.ndarray) -> np.ndarray:
    """Skew-symmetric matrix ``[v]x`` of a vector, shape (3,) -> (3, 3); ``skew(a) @ b == a x b``."""
    x, y, z = v
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def rotation_from_rotvec(w: np.ndarray) -> np.ndarray:
    """Rodrigues' formula: rotation vector (3,) [rad] -> rotation matrix (3, 3)."""
    # Scalar math: this runs every planner iteration, where numpy's per-call cost dominates.
    x, y, z = float(w[0]), float(w[1]), float(w[2])
    theta = math.sqrt(x * x + y * y + z * z)
    if theta < 1e-12:
        return np.array([[1.0, -z, y], [z, 1.0, -x], [-y, x, 1.0]])
    kx, ky, kz = x / theta, y / theta, z / theta
    s, c = math.sin(theta), math.cos(theta)
    v = 1.0 - c
    return np.array([
        [c + kx * kx * v, kx * ky * v - kz * s, kx * kz * v + ky * s],
        [ky * kx * v + kz * s, c + ky * ky * v, ky * kz * v - kx * s],
        [kz * kx * v - ky * s, kz * ky * v + kx * s, c + kz * kz * v],
    ])


def make_transform(rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """Build a 4x4 transform from a (3, 3) rotation and a (3,) translation [m]."""
    t = np.eye(4)
    t[:3, :3] = rotation
    t[:3, 3] = translation
    return t


def invert_transform(a2b: np.ndarray) -> np.ndarray:
    """Inverse of a rigid 4x4 transform: ``a2b`` -> ``b2a``."""
    r = a2b[:3, :3]
    out = np.eye(4)
    out[:3, :3] = r.T
    out[:3, 3] = -r.T @ a2b[:3, 3]
    return out


def transform_points(a2b: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Map points (N, 3) [m] from frame a to frame b."""
    return points @ a2b[:3, :3].T + a2b[:3, 3]


def transform_vectors(a2b: np.ndarray, vectors: np.ndarray) -> np.ndarray:
    """Rotate direction vectors (N, 3) from frame a to frame b (no translation)."""
    return vectors @ a2b[:3, :3].T


def check_transform(a2b: np.ndarray, name: str = "transform", tol: float = 1e-6) -> np.ndarray:
    """Validate a 4x4 rigid transform (finite, orthonormal, det +1); returns it as float array."""
    m = np.asarray(a2b, dtype=float)
    if m.shape != (4, 4) or not np.all(np.isfinite(m)):
        raise CellError(f"{name} must be a finite 4x4 matrix")
    r = m[:3, :3]
    if np.abs(r @ r.T - np.eye(3)).max() > tol or abs(np.linalg.det(r) - 1.0) > tol:
        raise CellError(f"{name} has a non-orthonormal rotation")
    if np.abs(m[3] - [0, 0, 0, 1]).max() > tol:
        raise CellError(f"{name} bottom row must be [0, 0, 0, 1]")
    return m


def angle_between(a: np.ndarray, b: np.ndarray) -> float:
    """Angle [rad] between two non-zero vectors (3,)."""
    c = float(np.dot(a, b) / (np.linalg.norm(a) * np.linalg.norm(b)))
    return float(np.arccos(np.clip(c, -1.0, 1.0)))
