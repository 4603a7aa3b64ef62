"""``cell bench <name>``: benchmarks that print medians and ratios measured in one run.

Each area registers its benchmark in ``BENCHES`` (name -> module path exposing
``add_arguments(parser)`` and ``run(args) -> int``), imported lazily so a benchmark's heavy
dependencies load only when it runs.
"""

from __future__ import annotations

import importlib

BENCHES = {
    "grasp": "cell.bench.grasp",
    "escape": "cell.bench.escape",
    "ablation": "cell.bench.ablation",
    "motion": "cell.bench.motion",
    "perception": "cell.bench.perception",
    "service": "cell.bench.service",
}


def add_parser(sub) -> None:
    p = sub.add_parser("bench", help="run a benchmark")
    bsub = p.add_subparsers(dest="bench", required=True)
    for name, module in BENCHES.items():
        bp = bsub.add_parser(name, help=f"{name} benchmark")
        try:
            mod = importlib.import_module(module)
        except ModuleNotFoundError as e:
            if e.name != module:
                raise
            bp.set_defaults(func=lambda a, n=name: _missing(n))
            continue
        mod.add_arguments(bp)
        bp.set_defaults(func=mod.run)


def _missing(name: str) -> int:
    print(f"bench {name}: not available in this build")
    return 2
