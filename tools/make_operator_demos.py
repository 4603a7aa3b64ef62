"""Generate operator-style demonstrations (paper Fig. 8: a painted contact region and an
approach direction) for the T-LESS meshes, reproducibly from a seed.

An operator at the pendant picks an approach, turns the view until the gripper's jaws would
span the part within their stroke, and paints the two faces the fingers should touch. This
script does the same: for a seeded random approach it scans closing directions perpendicular
to it, keeps those where the part's width across the jaws (in the finger-wide slab through the
part's centre) fits the stroke, picks one at random, and records brush strokes on two patches
facing each other across the jaws, on faces whose normals look along the closing axis.

Usage::

    .venv/bin/python tools/make_operator_demos.py --objects ../shared/data/objects/tless \
        --out tests/data/demos/tless --per-object 3 --seed 7
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from cell.model.object import load_object
from cell.config import CELL_YAML
from cell.configs import load_all

BRUSH_RADIUS = 0.006  # m
STROKES_PER_FACE = 12
FACE_COS = 0.95  # painted faces look along the closing axis within 18°: a parallel jaw needs parallel faces
SPACING = 0.002  # m, object sampling of config/planner.yaml
FILL_LEVELS = (0.7, 0.4, 0.0)  # share of a patch the face must cover, relaxed in turn
PATCH_HALF = 0.012  # m, half-size of a painted patch across and along the approach


def _one_demo(obj, gripper, rng: np.random.Generator):
    # Parts without a flat pair (a cylinder) get the best the operator can do: curved sides.
    for fill in FILL_LEVELS:
        found = _try_demo(obj, gripper, rng, fill)
        if found is not None:
            return found
    raise RuntimeError(f"no feasible demonstration found for {obj.name}")


def _try_demo(obj, gripper, rng: np.random.Generator, fill: float, attempts: int = 60):
    c = obj.center
    for _ in range(attempts):
        a = rng.normal(size=3)
        a /= np.linalg.norm(a)
        helper = np.eye(3)[np.argmin(np.abs(a))]
        u = np.cross(a, helper)
        u /= np.linalg.norm(u)
        w = np.cross(a, u)
        feasible = []
        for th in np.linspace(0, np.pi, 24, endpoint=False):
            y = np.cos(th) * u + np.sin(th) * w
            x = np.cross(y, a)
            rel = obj.points - c
            slab = np.abs(rel @ x) <= gripper.config.finger.width / 2
            if slab.sum() < 50:
                continue
            s = rel[slab] @ y
            width = s.max() - s.min()
            faces = np.abs(obj.normals @ y) > FACE_COS
            pos = faces & (rel @ y > 0)
            neg = faces & (rel @ y < 0)
            if gripper.d_min + 0.005 < width < gripper.d_max - 0.01 and (pos & slab).sum() > 20 and (neg & slab).sum() > 20:
                feasible.append((y, pos, neg, slab))
        rng.shuffle(feasible)
        for y, pos, neg, slab in feasible:
            x = np.cross(y, a)
            # paint two patches facing each other across the jaws, as an operator would
            seeds = np.flatnonzero(pos & slab)
            for seed in rng.choice(seeds, size=min(10, len(seeds)), replace=False):
                off = obj.points - obj.points[seed]
                near = (np.abs(off @ a) < PATCH_HALF) & (np.abs(off @ x) < PATCH_HALF)
                pa, na = np.flatnonzero(pos & near), np.flatnonzero(neg & near)
                # the face must fill most of the patch on both sides, or a pad would hang over
                # an edge: an operator paints where the pad fits
                if min(len(pa), len(na)) < max(STROKES_PER_FACE, fill * (2 * PATCH_HALF / SPACING) ** 2):
                    continue
                strokes = [obj.points[rng.choice(m, STROKES_PER_FACE, replace=False)] for m in (pa, na)]
                return a, np.round(np.concatenate(strokes), 5).tolist()
    return None


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--objects", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--per-object", type=int, default=3)
    ap.add_argument("--seed", type=int, default=7)
    args = ap.parse_args()
    gripper = load_all(CELL_YAML).gripper
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for mesh in sorted(Path(args.objects).glob("*.ply")):
        obj = load_object(mesh, load_all(CELL_YAML).planner.object_sampling)
        # one generator per object so that adding an object does not change the others
        rng = np.random.default_rng([args.seed, int.from_bytes(mesh.stem.encode()[-4:], "big")])
        for k in range(args.per_object):
            a, strokes = _one_demo(obj, gripper, rng)
            demo = {
                "schema": "operator_demo/1",
                "object": mesh.stem,
                "kind": "region",
                "units": "m",
                "frame": "object (mesh frame)",
                "approach": np.round(a, 6).tolist(),
                "brush_radius_m": BRUSH_RADIUS,
                "strokes": strokes,
                "internal": False,
                "generator": {"tool": "tools/make_operator_demos.py", "seed": args.seed, "index": k},
            }
            (out / f"{mesh.stem}_op{k}.json").write_text(json.dumps(demo, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
