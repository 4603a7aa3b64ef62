"""Shared set-up of the perception tests: sim scenes of the real meshes in ../shared/data."""

from __future__ import annotations

import numpy as np

from drivers.camera.sim import SimCamera, SimObject, SimScene, resting_pose
from cell.config import CELL_YAML
from cell.configs import load_all


def sim_camera(objects):
    """A sim camera (config/camera.yaml) rendering ``objects``: list of (mesh, object2base[, rgb])."""
    cfg = load_all(CELL_YAML).camera
    scene = SimScene([SimObject(o[0], o[1], *(o[2:] or ())) for o in objects])
    return SimCamera(cfg.sim, cfg.camera2base_matrix, scene)


def rot_err_deg(a2b: np.ndarray, b2b: np.ndarray) -> float:
    d = a2b[:3, :3].T @ b2b[:3, :3]
    return float(np.degrees(np.arccos(np.clip((np.trace(d) - 1) / 2, -1, 1))))


__all__ = ["sim_camera", "rot_err_deg", "resting_pose"]
