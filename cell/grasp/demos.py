"""Demonstration files: real human grasps (DexYCB export) and operator-style region demos.

* ``dexycb_grasp_demo/1`` (``../shared/data/demos/dexycb``): 21 MediaPipe-order joints at the
  grasp moment in the object frame, metres, with handedness.
* ``operator_demo/1`` (``tests/data/demos/tless``, made by ``tools/make_operator_demos.py``): the
  paper's simulation form (Fig. 8) — surface points an operator painted with a brush of radius
  ``brush_radius_m`` and an approach direction, in the object frame.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..config import load_dataclass
from ..errors import InvalidDemonstration
from ..model.object import ObjectModel
from .skill import Skill, skill_from_hand


@dataclass(frozen=True)
class Demonstration:
    """One demonstration as read from disk.

    Attributes
    ----------
    name : str
    object : str
        Object name (mesh file stem).
    kind : str
        "hand" or "region".
    landmarks : ndarray, shape (21, 3) or None
        Object frame [m] (hand demos).
    handedness : str or None
    strokes : ndarray, shape (S, 3) or None
        Painted surface points, object frame [m] (region demos).
    brush_radius : float or None [m]
    approach : ndarray, shape (3,) or None
    internal : bool
    """

    name: str
    object: str
    kind: str
    landmarks: np.ndarray | None = None
    handedness: str | None = None
    strokes: np.ndarray | None = None
    brush_radius: float | None = None
    approach: np.ndarray | None = None
    internal: bool = False

    def skill(self, obj: ObjectModel, d1: float, d2: float) -> Skill:
        """Extract the skill on ``obj`` (Eq. 1-2 for hand demos; the painted region otherwise)."""
        if self.kind == "hand":
            return skill_from_hand(obj, self.landmarks, self.handedness, d1, d2)
        return Skill.from_region(obj, paint_region(obj, self.strokes, self.brush_radius), self.approach,
                                 internal=self.internal)


BRUSH_MAX_TILT_DEG = 45.0  # a brush stroke paints the face it lands on, not the faces round an edge


def paint_region(obj: ObjectModel, strokes: np.ndarray, radius: float) -> np.ndarray:
    """Object points painted by brush strokes: within ``radius`` [m] of a stroke point (S, 3)
    and on the same face as it (normal within ``BRUSH_MAX_TILT_DEG`` of the surface normal under
    the stroke), as a pendant's paint tool does.

    Returns
    -------
    ndarray of int
        Sorted indices into ``obj.points``.
    """
    strokes = np.asarray(strokes, float).reshape(-1, 3)
    if len(strokes) == 0:
        return np.array([], int)
    _, under = obj.kdtree.query(strokes)
    cos_max = np.cos(np.radians(BRUSH_MAX_TILT_DEG))
    picked = []
    for s_idx, hit in zip(under, obj.kdtree.query_ball_point(strokes, radius)):
        hit = np.asarray(hit, int)
        picked.append(hit[obj.normals[hit] @ obj.normals[s_idx] >= cos_max])
    return np.unique(np.concatenate(picked))


def load_demo(path: str | Path) -> Demonstration:
    """Read one demonstration JSON (either schema)."""
    p = Path(path)
    try:
        d = json.loads(p.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise InvalidDemonstration(f"cannot read demonstration {p}: {e}") from e
    schema = d.get("schema", "")
    if schema.startswith("dexycb_grasp_demo/"):
        return Demonstration(name=p.stem, object=d["object"]["name"], kind="hand",
                             landmarks=np.asarray(d["grasp_joints"], float), handedness=d["handedness"])
    if schema.startswith("operator_demo/"):
        return Demonstration(name=p.stem, object=d["object"], kind="region",
                             strokes=np.asarray(d["strokes"], float), brush_radius=float(d["brush_radius_m"]),
                             approach=np.asarray(d["approach"], float), internal=bool(d.get("internal", False)))
    raise InvalidDemonstration(f"{p}: unknown demonstration schema {schema!r}")


def load_demos(folder: str | Path) -> list[Demonstration]:
    """All demonstration JSON files of a folder, sorted by name."""
    return [load_demo(f) for f in sorted(Path(folder).glob("*.json"))]


SPLITS = ("tune", "test")


@dataclass(frozen=True)
class SplitConfig:
    """``config/splits.yaml``: the subjects of the tune and the test split."""

    tune: tuple[str, ...]
    test: tuple[str, ...]

    def __post_init__(self):
        both = set(self.tune) & set(self.test)
        if both:
            raise InvalidDemonstration(f"subjects in both splits: {sorted(both)}")


def load_split_config(path: str | Path) -> SplitConfig:
    """Load a splits file (``config/splits.yaml``)."""

    return load_dataclass(SplitConfig, path)


def demo_subject(name: str) -> str:
    """The subject of a demonstration file stem: the part before the first ``_``."""
    return name.split("_", 1)[0]


def split_of(name: str, cfg: SplitConfig) -> str:
    """"tune", "test" or "unsplit" for the demonstration named ``name``."""
    subject = demo_subject(name)
    if subject in cfg.tune:
        return "tune"
    if subject in cfg.test:
        return "test"
    return "unsplit"


def select_split(demos: list[Demonstration], split: str, cfg: SplitConfig) -> list[Demonstration]:
    """The demonstrations of ``split`` ("tune", "test", or "all" for every one)."""
    if split == "all":
        return list(demos)
    if split not in SPLITS:
        raise InvalidDemonstration(f"unknown split {split!r} (tune, test or all)")
    return [d for d in demos if split_of(d.name, cfg) == split]
