"""Sphere-decomposition survey of mesh folders (the table in ``docs/collision.md``).

``python -m cell.collision.survey DIR [DIR ...] --json OUT.json [--only-open|--only-watertight]``
decomposes every ``*.ply`` with the defaults of ``config/collision.yaml`` (cached under
``decomposition.cache_dir``), prints one Markdown row per object as it finishes and writes all
reports (JSON list, lengths in m) to ``--json`` after every object, so a long run can be
collected while it is still going.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from cell.config import CELL_YAML
from cell.configs import load_all


def main(argv: list[str] | None = None) -> int:
    import trimesh
    from .spheres import decompose_mesh

    ap = argparse.ArgumentParser(prog="python -m cell.collision.survey")
    ap.add_argument("dirs", nargs="+")
    ap.add_argument("--json", required=True)
    g = ap.add_mutually_exclusive_group()
    g.add_argument("--only-open", action="store_true")
    g.add_argument("--only-watertight", action="store_true")
    args = ap.parse_args(argv)
    cfg = load_all(CELL_YAML).collision
    rows = []
    out = Path(args.json)
    out.parent.mkdir(parents=True, exist_ok=True)
    for d in args.dirs:
        for f in sorted(Path(d).glob("*.ply")):
            mesh = trimesh.load(f, force="mesh")
            if (args.only_open and mesh.is_watertight) or (args.only_watertight and not mesh.is_watertight):
                continue
            _, rep = decompose_mesh(mesh, cfg.decomposition, name=f.stem, cache_dir=cfg.cache_path)
            r = rep.to_dict()
            r["set"] = Path(d).name
            rows.append(r)
            print(f"| {r['set']} | {f.stem} | {r['volume_kind']} | {r['n_spheres']} | {1e3 * r['voxel_m']:.2f} | "
                  f"{1e6 * r['volume_m3']:.1f} | {100 * r['coverage']:.1f} | {1e3 * r['protrusion_max_m']:.2f} | "
                  f"{1e3 * r['protrusion_p99_m']:.2f} | {r['time_s']:.1f}{' (cached)' if r['cached'] else ''} |",
                  flush=True)
            out.write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
