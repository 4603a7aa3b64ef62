"""Parallel-jaw gripper model (paper §3.2.1, §4): pads sampled as points with normals, finger and
palm boxes for collision checking.

Gripper frame (REP-103, right-handed): origin midway between the two pad centres, ``z`` the
approach direction (palm -> object), ``y`` the closing axis with finger 1 on ``+y``, ``x = y × z``.
The opening ``d`` is the distance between the two pad faces [m].
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np

from ..config import load_dataclass
from ..errors import ConfigError


@dataclass(frozen=True)
class PadConfig:
    width: float
    length: float
    samples_x: int
    samples_z: int


@dataclass(frozen=True)
class StrokeConfig:
    d_min: float
    d_max: float


@dataclass(frozen=True)
class FingerConfig:
    length: float
    thickness: float
    width: float
    # radius [m] of the outer face (the internal-grip face) about the finger's centre line, its
    # apex at ``thickness``; None = a flat outer face (see ParallelGripper.finger_section)
    outer_radius: float | None


@dataclass(frozen=True)
class PalmConfig:
    size: tuple[float, float, float]


@dataclass(frozen=True)
class FlangeConfig:
    radius: float
    length: float


@dataclass(frozen=True)
class GripperConfig:
    name: str
    pad: PadConfig
    stroke: StrokeConfig
    closing_axis: tuple[float, float, float]
    finger: FingerConfig
    palm: PalmConfig
    flange: FlangeConfig
    contact_scale_alpha: float


@dataclass(frozen=True)
class Box:
    """An axis-aligned box in the gripper frame: ``center`` (3,) and full ``size`` (3,) [m]."""

    name: str
    center: np.ndarray
    size: np.ndarray


class ParallelGripper:
    """Geometry of a two-finger parallel gripper.

    Parameters
    ----------
    config : GripperConfig
    """

    def __init__(self, config: GripperConfig):
        c = config
        if not (0.0 <= c.stroke.d_min < c.stroke.d_max):
            raise ConfigError("gripper stroke must satisfy 0 <= d_min < d_max")
        if c.pad.samples_x < 2 or c.pad.samples_z < 2:
            raise ConfigError("gripper pad needs at least 2x2 samples")
        v = np.asarray(c.closing_axis, dtype=float)
        if abs(np.linalg.norm(v) - 1.0) > 1e-9 or abs(v[1] - 1.0) > 1e-9:
            # The frame definition above fixes the closing axis to +y; the field documents it.
            raise ConfigError("closing_axis must be the gripper y axis [0, 1, 0]")
        r = c.finger.outer_radius
        if r is not None and not r >= c.finger.width / 2:
            raise ConfigError("gripper finger.outer_radius must be at least half the finger width (or null)")
        if r is not None and r - np.sqrt(r * r - (c.finger.width / 2) ** 2) >= c.finger.thickness:
            raise ConfigError("gripper finger.outer_radius leaves no finger side wall (the arc cuts the inner face)")
        self.config = c
        self.closing_axis = v

    # --- contact-region tolerances (paper §4: d1 = α·2 cm, d2 = α·10 cm) ------------------
    @property
    def d1(self) -> float:
        """Eq. 1 tolerance [m]: distance from the hand plane (α × finger width)."""
        return self.config.contact_scale_alpha * self.config.finger.width

    @property
    def d2(self) -> float:
        """Eq. 2 tolerance [m]: distance from the hand-plane origin (α × finger length)."""
        return self.config.contact_scale_alpha * self.config.finger.length

    @property
    def d_min(self) -> float:
        return self.config.stroke.d_min

    @property
    def d_max(self) -> float:
        return self.config.stroke.d_max

    def opening_range(self, internal: bool = False) -> tuple[float, float]:
        """Range [m] of the opening (distance between the pad faces). For an internal grasp the
        pad faces are the fingers' outer faces, so the stroke shifts by two finger thicknesses."""
        if internal:
            t2 = 2.0 * self.config.finger.thickness
            return self.d_min + t2, self.d_max + t2
        return self.d_min, self.d_max

    # --- finger cross-section (the outer, internal-grip face) ----------------------------
    def outer_setback(self, x) -> np.ndarray:
        """How far the finger's outer face lies behind its apex at ``x`` [m] across the finger
        (gripper x): 0 for a flat outer face, ``R - sqrt(R^2 - x^2)`` for one of radius
        ``finger.outer_radius`` = R."""
        r = self.config.finger.outer_radius
        x = np.asarray(x, float)
        if r is None:
            return np.zeros_like(x)
        return r - np.sqrt(np.maximum(r * r - x * x, 0.0))

    def finger_section(self, n_arc: int = 24) -> np.ndarray:
        """One finger's cross-section (x across the finger, y from its inner pad face out) as a
        convex polygon (K, 2) [m], counter-clockwise: the flat inner face at y = 0 over the finger
        width, the side walls, and the outer face at y = thickness - :meth:`outer_setback` (an arc
        of ``finger.outer_radius`` sampled at ``n_arc`` + 1 points, or the flat face)."""
        f = self.config.finger
        w2, t = f.width / 2, f.thickness
        xs = np.linspace(w2, -w2, (n_arc if f.outer_radius is not None else 1) + 1)
        outer = np.column_stack([xs, t - self.outer_setback(xs)])
        return np.vstack([[[-w2, 0.0], [w2, 0.0]], outer])

    def internal_reach(self, half_opening: float) -> float:
        """The farthest point of the finger pair's cross-section from the gripper axis [m] with
        the inner pad faces ``half_opening`` [m] off the centre plane (the bore radius the pair
        needs there)."""
        sec = self.finger_section()
        return float(np.max(np.hypot(sec[:, 0], half_opening + sec[:, 1])))

    @property
    def entry_diameter(self) -> float:
        """The smallest bore diameter [m] the closed finger pair (stroke end ``d_min``) enters."""
        return 2.0 * self.internal_reach(self.d_min / 2)

    # --- pad samples --------------------------------------------------------------------
    @cached_property
    def pad_grid(self) -> np.ndarray:
        """Pad-face sample offsets (M, 3) in the gripper frame, y = 0 (the pad-face plane), [m]."""
        p = self.config.pad
        xs = np.linspace(-p.width / 2, p.width / 2, p.samples_x)
        zs = np.linspace(-p.length / 2, p.length / 2, p.samples_z)
        gx, gz = np.meshgrid(xs, zs, indexing="ij")
        return np.stack([gx.ravel(), np.zeros(gx.size), gz.ravel()], axis=1)

    def pad_points(self, opening: float, internal: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Pad surface samples of both fingers at ``opening``.

        For an external grasp the pad faces look at each other (finger 1: -y); for an internal
        grasp (fingers inside a bore, opening against its wall) they look away (finger 1: +y).

        Returns
        -------
        points : ndarray, shape (2M, 3)
            Gripper frame [m]; finger 1 (+y) first, then finger 2.
        normals : ndarray, shape (2M, 3)
            Outward pad-face normals (finger 1: -y, finger 2: +y).
        finger : ndarray, shape (2M,)
            Finger index j in {1, 2}.

        The samples lie on the pad-face plane at ``opening / 2`` for both grasp kinds: with a
        rounded outer face (``finger.outer_radius``) that is the plane through the arc's apex,
        the pad's edges up to :meth:`outer_setback` behind it. Session 13: samples on the arc
        made the fit and the force-closure test refuse every sample of the tray's 38 mm pocket
        (too few contacts; 0/20 on the tune seed, 20/20 with the plane).
        """
        g = self.pad_grid
        m = len(g)
        pts = np.concatenate([g + [0, opening / 2, 0], g + [0, -opening / 2, 0]])
        nrm = np.concatenate([np.tile([0.0, -1.0, 0.0], (m, 1)), np.tile([0.0, 1.0, 0.0], (m, 1))])
        if internal:
            nrm = -nrm
        finger = np.concatenate([np.ones(m, int), np.full(m, 2)])
        return pts, nrm, finger

    def pad_centers(self, opening: float) -> np.ndarray:
        """Centres of the two pad faces (2, 3) in the gripper frame [m]."""
        return np.array([[0.0, opening / 2, 0.0], [0.0, -opening / 2, 0.0]])

    # --- collision geometry -------------------------------------------------------------
    def boxes(self, opening: float, internal: bool = False) -> list[Box]:
        """Finger, palm boxes in the gripper frame at ``opening`` (flange is :meth:`flange_cylinder`).

        External grasp: each finger lies outside its pad face; internal grasp: inside it.
        """
        c = self.config
        pad_half = c.pad.length / 2
        tip_z = pad_half
        finger_len = c.finger.length
        fz = tip_z - finger_len / 2
        fy = opening / 2 + (-1.0 if internal else 1.0) * c.finger.thickness / 2
        size_f = np.array([c.finger.width, c.finger.thickness, finger_len])
        palm = np.asarray(c.palm.size, dtype=float)
        palm_z = tip_z - finger_len - palm[2] / 2
        return [
            Box("finger1", np.array([0.0, fy, fz]), size_f),
            Box("finger2", np.array([0.0, -fy, fz]), size_f),
            Box("palm", np.array([0.0, 0.0, palm_z]), palm),
        ]

    def flange_cylinder(self) -> tuple[np.ndarray, float, float]:
        """Flange disc: (centre (3,), radius, length along z) in the gripper frame [m]."""
        c = self.config
        palm_bottom = c.pad.length / 2 - c.finger.length - c.palm.size[2]
        return np.array([0.0, 0.0, palm_bottom - c.flange.length / 2]), c.flange.radius, c.flange.length

    @cached_property
    def gripper2flange(self) -> np.ndarray:
        """The TCP (gripper frame) in the robot flange frame (tool z = flange z), 4x4 [m]."""
        c = self.config
        t = np.eye(4)
        t[2, 3] = c.flange.length + c.palm.size[2] + c.finger.length - c.pad.length / 2
        return t


def load_gripper(path: str | Path) -> ParallelGripper:
    """Load the gripper of a gripper file (``config/gripper.yaml``)."""
    return ParallelGripper(load_dataclass(GripperConfig, path))
