"""Pictures of a planned grasp like paper Figs. 8-11: object points, the contact region in red,
the approach arrow in yellow and both fingers in place."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..model.gripper import ParallelGripper
from ..model.object import ObjectModel
from .skill import Skill

_BOX_EDGES = [(0, 1), (1, 3), (3, 2), (2, 0), (4, 5), (5, 7), (7, 6), (6, 4), (0, 4), (1, 5), (2, 6), (3, 7)]


def _box_corners(center: np.ndarray, size: np.ndarray) -> np.ndarray:
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], float)
    return center + signs * size / 2


def render_grasp(path: str | Path, obj: ObjectModel, gripper: ParallelGripper, gripper2object: np.ndarray,
                 opening: float, skill: Skill | None = None, title: str = "", internal: bool = False,
                 max_points: int = 6000, views: tuple[tuple[float, float], ...] = ((25, -60), (10, 30))) -> Path:
    """Write a PNG of the grasp.

    Parameters
    ----------
    path : str or Path
        Output file (parent folders are created).
    gripper2object : ndarray, shape (4, 4)
    opening : float [m]
    skill : Skill, optional
        Draws the contact region (red) and the approach arrow (yellow).
    views : tuple of (elevation, azimuth) [deg]
        One panel per view.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(0)
    pts = obj.points
    if len(pts) > max_points:
        pts = pts[rng.choice(len(pts), max_points, replace=False)]
    r, t = gripper2object[:3, :3], gripper2object[:3, 3]
    fig = plt.figure(figsize=(5.2 * len(views), 5.2))
    span = float(np.max(obj.extents)) * 0.75 + 0.03
    centre = obj.center
    for k, (elev, azim) in enumerate(views):
        ax = fig.add_subplot(1, len(views), k + 1, projection="3d")
        ax.scatter(*pts.T, s=0.6, c="#7a8fb0", alpha=0.35, depthshade=False)
        if skill is not None:
            cp = skill.contact_points(obj)
            if len(cp) > max_points // 2:
                cp = cp[rng.choice(len(cp), max_points // 2, replace=False)]
            ax.scatter(*cp.T, s=1.5, c="red", alpha=0.8, depthshade=False)
            a = skill.approach
            start = skill.grasp_point - a * 0.09
            ax.quiver(*start, *(a * 0.07), color="gold", linewidth=3, arrow_length_ratio=0.3)
        for box in gripper.boxes(opening, internal):
            corners = _box_corners(box.center, box.size) @ r.T + t
            colour = "#1b7f3b" if box.name.startswith("finger") else "#444444"
            for i, j in _BOX_EDGES:
                ax.plot(*np.stack([corners[i], corners[j]]).T, color=colour, linewidth=1.4)
        pads, _, fing = gripper.pad_points(opening, internal)
        pads = pads @ r.T + t
        ax.scatter(*pads.T, s=6, c=np.where(fing == 1, "#00a0ff", "#ff00c8"), depthshade=False)
        for axis, colour in zip(range(3), ("r", "g", "b")):
            ax.quiver(*t, *(r[:, axis] * 0.03), color=colour, linewidth=1)
        ax.set_xlim(centre[0] - span, centre[0] + span)
        ax.set_ylim(centre[1] - span, centre[1] + span)
        ax.set_zlim(centre[2] - span, centre[2] + span)
        ax.set_box_aspect((1, 1, 1))
        ax.view_init(elev=elev, azim=azim)
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        ax.set_zlabel("z [m]")
        ax.tick_params(labelsize=6)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(out, dpi=90)
    plt.close(fig)
    return out
