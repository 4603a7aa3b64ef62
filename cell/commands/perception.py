"""`cell` subcommands of the perception area: ``cell localise`` and ``cell hands``."""

from __future__ import annotations

import json
from cell.config import CELL_YAML
from cell.configs import load_all


def add_parser(sub) -> None:
    """Register this area's subcommands on the top-level subparsers."""
    p = sub.add_parser("localise", help="localise an object mesh in one RGB-D frame (FPFH+RANSAC, ICP)")
    p.add_argument("--depth", required=True, help="depth: .npy (uint16 raw units or float metres) or 16-bit PNG")
    p.add_argument("--color", required=True, help="colour image on the depth's pixel grid")
    p.add_argument("--intrinsics", required=True, help="intrinsics JSON (width, height, fx, fy, cx, cy, depth_scale)")
    p.add_argument("--object", required=True, help="object mesh (PLY/STL/OBJ), metres, object frame")
    p.add_argument("--json", help="write the result here (atomically)")
    p.add_argument("--config", help="perception config (default: files.perception of config/cell.yaml)")
    p.add_argument("--scale", type=float, default=1.0, help="mesh units to metres (0.001 for a mesh in mm)")
    p.add_argument("--all", action="store_true",
                   help="every instance of the part above the score threshold (implies --clutter)")
    p.add_argument("--clutter", action="store_true",
                   help="the clutter localisation (issue 16; experimental, docs/perception.md) instead of the "
                        "single-part method (support plane, clusters, FPFH+RANSAC, ICP)")
    p.set_defaults(func=_localise)

    h = sub.add_parser("hands", help="2-D hand landmarks (MediaPipe Hands) in an image")
    h.add_argument("--image", required=True)
    h.add_argument("--json", help="write the result here (atomically)")
    h.add_argument("--config", help="perception config (default: files.perception of config/cell.yaml)")
    h.set_defaults(func=_hands)


def _perception_yaml(args) -> str:
    return args.config or load_all(CELL_YAML).cell.files.perception


def _localise(args) -> int:
    from cell.model.object import load_object
    from cell.perception.io import write_json_atomic
    from drivers.camera.base import load_frame

    frame = load_frame(args.depth, args.color, args.intrinsics)
    model = load_object(args.object, load_all(CELL_YAML).planner.object_sampling) if args.scale == 1.0 else _load_scaled(args.object, args.scale)
    if not (args.clutter or args.all):
        from cell.perception.localise import load_localisation_config, localise

        res = localise(frame, model, load_localisation_config(_perception_yaml(args)))
        out = {"object": args.object, "object2camera": res.object2camera.tolist(), "fitness": res.fitness,
               "rmse_m": res.rmse_m, "time_s": res.time_s, "n_points": res.n_points}
    else:
        from cell.perception.scene_match import load_clutter_localisation_config, localise_in_clutter

        res = localise_in_clutter(frame, model, load_clutter_localisation_config(_perception_yaml(args)), all_instances=args.all)
        out = {"object": args.object, "object2camera": res.object2camera.tolist(), "fitness": res.fitness,
               "rmse_m": res.rmse_m, "time_s": res.time_s, "n_points": res.n_points,
               "score": res.score, "visible_fraction": res.visible_fraction, "confidence": res.best.confidence,
               "candidates": res.candidates, "margin": res.margin}
        if args.all:
            out["instances"] = [{"object2camera": d.object2camera.tolist(), "score": d.score,
                                 "visible_fraction": d.visible_fraction, "confidence": d.confidence,
                                 "fitness": d.fitness, "rmse_m": d.rmse_m, "n_points": d.n_points}
                                for d in res.instances]
    if args.json:
        write_json_atomic(args.json, out)
    print(json.dumps(out, indent=1))
    return 0


def _load_scaled(path: str, scale: float):
    """An object model from a mesh in other units (e.g. a BOP model in mm)."""
    import trimesh

    from cell.errors import MeshLoadError
    from cell.model.object import ObjectModel
    from pathlib import Path

    p = Path(path)
    if not p.is_file():
        raise MeshLoadError(f"mesh file not found: {p}")
    mesh = trimesh.load(p, force="mesh", process=True)
    mesh.apply_scale(scale)
    return ObjectModel.from_trimesh(mesh, p.stem, load_all(CELL_YAML).planner.object_sampling,
                                    source=str(p))


def _hands(args) -> int:
    from cell.perception.io import write_json_atomic
    from cell.hardware import load_hands_config
    from drivers.hands.tracker import MediaPipeHands, best_hand

    cfg = load_hands_config(_perception_yaml(args))
    with MediaPipeHands(cfg.tracker) as tracker:
        hands = tracker.detect_file(args.image)
    best_hand(hands, f"image {args.image}")  # NoHandFound when empty
    out = {"image": args.image, "width": hands[0].width, "height": hands[0].height,
           "hands": [h.to_dict() for h in hands]}
    if args.json:
        write_json_atomic(args.json, out)
    print(json.dumps(out))
    return 0
