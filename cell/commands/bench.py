"""``cell bench <name>``: benchmarks that print medians and ratios measured in one run.

Each area registers its benchmark in ``BENCHES`` (name -> module path exposing
``add_arguments(parser)`` and ``run(args) -> int``); the modules import their heavy
dependencies inside ``run``.
"""

from __future__ import annotations

import importlib

BENCHES = {
    "grasp": "cell.bench.grasp",
    "escape": "cell.bench.escape",
    "ablation": "cell.bench.ablation",
    "pick": "cell.bench.pick",
    "motion": "cell.bench.motion",
    "perception": "cell.bench.perception",
    "service": "cell.bench.service",
    "faults": "cell.bench.faults",
    "soak": "cell.bench.soak",
}


def add_parser(sub) -> None:
    p = sub.add_parser("bench", help="run a benchmark")
    bsub = p.add_subparsers(dest="bench", required=True)
    for name, module in BENCHES.items():
        bp = bsub.add_parser(name, help=f"{name} benchmark")
        mod = importlib.import_module(module)
        mod.add_arguments(bp)
        bp.set_defaults(func=mod.run)
