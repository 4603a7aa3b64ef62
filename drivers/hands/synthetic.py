"""Synthetic hands for the sim camera and tests: a 21-joint pinch pose around a grasp, its mesh
(spheres and capsules, so the depth image sees fingers), and the landmarks MediaPipe would
report for it."""

from __future__ import annotations

import numpy as np

from drivers.camera.base import project_points

from .tracker import Hand2D

BONES = [(0, 1), (1, 2), (2, 3), (3, 4), (0, 5), (5, 6), (6, 7), (7, 8), (5, 9), (9, 10), (10, 11), (11, 12),
         (9, 13), (13, 14), (14, 15), (15, 16), (13, 17), (0, 17), (17, 18), (18, 19), (19, 20)]


def pinch_landmarks(thumb_tip: np.ndarray, index_tip: np.ndarray, up: np.ndarray) -> np.ndarray:
    """21 MediaPipe-order joints (21, 3) [m] of a thumb-index pinch, in the frame of the inputs.

    Parameters
    ----------
    thumb_tip, index_tip : ndarray, shape (3,)
        Where the two fingertips touch [m].
    up : ndarray, shape (3,)
        Unit direction from the object towards the wrist (the approach reversed).
    """
    t, i = np.asarray(thumb_tip, float), np.asarray(index_tip, float)
    up = np.asarray(up, float) / np.linalg.norm(up)
    y = i - t
    y -= (y @ up) * up
    y /= np.linalg.norm(y)
    x = np.cross(y, up)
    g = (t + i) / 2
    lm = np.zeros((21, 3))
    lm[0] = g + 0.14 * up - 0.01 * y                       # wrist
    lm[5] = g + 0.075 * up + 0.45 * (i - g)                # index MCP
    lm[8] = i
    lm[6] = lm[5] + 0.45 * (i - lm[5]) + 0.012 * y          # knuckles bow outwards
    lm[7] = lm[5] + 0.75 * (i - lm[5]) + 0.008 * y
    lm[1] = lm[0] + 0.3 * (g - lm[0]) - 0.025 * y          # thumb CMC
    lm[4] = t
    lm[2] = lm[1] + 0.4 * (t - lm[1]) - 0.015 * y
    lm[3] = lm[1] + 0.72 * (t - lm[1]) - 0.01 * y
    for k, (mcp, off) in enumerate(((9, 0.022), (13, 0.042), (17, 0.060))):
        base = lm[5] + off * x - 0.005 * (k + 1) * up
        tip = base + 0.045 * (i - lm[5]) / np.linalg.norm(i - lm[5]) + 0.02 * up
        lm[mcp] = base
        lm[mcp + 1] = base + 0.4 * (tip - base) + 0.01 * up
        lm[mcp + 2] = base + 0.7 * (tip - base) + 0.008 * up
        lm[mcp + 3] = tip
    return lm


def hand_mesh(landmarks: np.ndarray, radius: float = 0.008):
    """A trimesh of spheres at the joints and cylinders along the bones (radius [m])."""
    import trimesh

    parts = []
    for p in landmarks:
        s = trimesh.creation.icosphere(subdivisions=2, radius=radius)
        s.apply_translation(p)
        parts.append(s)
    for a, b in BONES:
        seg = np.stack([landmarks[a], landmarks[b]])
        if np.linalg.norm(seg[1] - seg[0]) > 1e-6:
            parts.append(trimesh.creation.cylinder(radius=radius * 0.9, segment=seg, sections=12))
    return trimesh.util.concatenate(parts)


def hand2d_from_camera(landmarks_camera: np.ndarray, intrinsics, handedness: str = "Left",
                       score: float = 0.99) -> Hand2D:
    """What MediaPipe would report for joints (21, 3) in the camera frame [m]: pixels, and the
    relative z in image-width units (wrist = 0)."""
    p = np.asarray(landmarks_camera, float)
    uv = project_points(p, intrinsics)
    rel = (p[:, 2] - p[0, 2]) * intrinsics.fx / (intrinsics.width * p[0, 2])
    return Hand2D(handedness=handedness, score=score, landmarks_px=uv, relative_z=rel,
                  world_m=p - p.mean(axis=0), width=intrinsics.width, height=intrinsics.height)
