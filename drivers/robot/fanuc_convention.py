"""URDF <-> FANUC joint convention, for the driver boundary only.

FANUC controllers report J3 relative to the horizontal, the URDF measures joint_3 relative to
link_2: ``FANUC J3 = URDF J3 - factor * J2``. ROS-Industrial uses ``factor = 1`` (J23_factor);
FANUC's own ROS 2 driver applies it on RMI but streams Stream Motion joints unchanged
(``factor = 0``). The right factor depends on protocol and model, so every caller passes it
explicitly from its backend's configuration; nothing in the planner uses FANUC joints.

All functions accept shape (..., n) with n >= 3 (6 joints, or 9 values of a J519 packet),
return a new float array and leave axes other than J3 unchanged.
"""

from __future__ import annotations

import numpy as np


def _copy(q) -> np.ndarray:
    a = np.array(q, dtype=float)  # always a copy
    if a.ndim == 0 or a.shape[-1] < 3:
        raise ValueError(f"joint array must have shape (..., n>=3), got {a.shape}")
    return a


def urdf_to_fanuc(q, factor: float) -> np.ndarray:
    """URDF joints [rad] -> FANUC joints [rad]: ``J3_fanuc = J3_urdf - factor * J2``.

    Parameters
    ----------
    q : array-like, shape (..., n), n >= 3
        URDF joint angles [rad].
    factor : float
        J2/J3 coupling factor of the backend (1 = ROS-Industrial convention, 0 = none).
    """
    a = _copy(q)
    a[..., 2] -= factor * a[..., 1]
    return a


def fanuc_to_urdf(q, factor: float) -> np.ndarray:
    """FANUC joints [rad] -> URDF joints [rad]: ``J3_urdf = J3_fanuc + factor * J2``."""
    a = _copy(q)
    a[..., 2] += factor * a[..., 1]
    return a


def urdf_rad_to_fanuc_deg(q, factor: float) -> np.ndarray:
    """URDF joints [rad] -> FANUC joints [deg] (the J519/RMI wire unit)."""
    return np.degrees(urdf_to_fanuc(q, factor))


def fanuc_deg_to_urdf_rad(q_deg, factor: float) -> np.ndarray:
    """FANUC joints [deg] (from J519/RMI) -> URDF joints [rad]."""
    return fanuc_to_urdf(np.radians(np.asarray(q_deg, dtype=float)), factor)
