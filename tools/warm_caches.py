"""Warm the on-disk caches that a fresh clone starts without, on both cores (``tools/setup.sh``
runs this right after installing ``.venv/``).

1. numba's compiled kernels (``cache=True``: files under each module's ``__pycache__``). Most
   kernels are compiled when their module is imported (each module's warm-up call) or when the
   first part localiser is built (``fast_icp.compile_kernels``). On a fresh clone that is about
   3.5 min of CPU, which the first test (or the first ``cell serve``) would otherwise pay on one
   core. The groups below import disjoint sets of those modules in two processes at once, so no
   kernel is compiled twice.
2. Then, in this process, the simulated cell's stages of ``config/cell.yaml`` are built once: the
   kernels compiled at the localiser's start, the built-in part's sphere decomposition
   (``.cache/spheres``) and its CoACD hulls (``.cache/coacd``).

Nothing here changes a result: a kernel or cache left out is compiled/built at its first use,
exactly as without this script. A failure is reported and leaves the set-up as it was (exit 0):
the caches are an optimisation, the test suite checks the code itself.
"""

from __future__ import annotations

import importlib
import multiprocessing as mp
import sys
import time
import traceback
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:  # the spawned workers import this file too
    sys.path.insert(0, str(REPO))

# "module" or "module:function" (called once after the import). The two groups share no module
# that compiles kernels (cell.grasp.isf imports skill, kernel and equations; the motion, collision,
# physics and perception modules import no planner module). CPU seconds on a fresh clone
# (2026-12-17, load 8-11): one process importing them in turn: isf + skill 78, variants 1,
# kinematics 19, trajectory 13, minkowski 17, pathcheck 13, then the stage build 70 (216 s in
# all); this script: group 1 91 | group 2 87, then the stages 65 (CoACD hulls, localiser
# kernels); afterwards a fresh process imports everything and builds the stages in 9.5 s.
GROUPS = (
    ("cell.grasp.isf", "cell.grasp.variants"),
    ("cell.motion.kinematics", "cell.motion.trajectory", "cell.collision.minkowski", "cell.physics.pathcheck",
     "cell.perception.fast_icp:compile_kernels"),
)


def warm_group(names: tuple[str, ...]) -> tuple[tuple[str, ...], float]:
    """Import each module of ``names`` (and call its named function); returns the CPU seconds."""
    t0 = time.process_time()
    for name in names:
        module, _, func = name.partition(":")
        mod = importlib.import_module(module)
        if func:
            getattr(mod, func)()
    return names, time.process_time() - t0


def build_sim_stages() -> None:
    """The simulated cell's stages of ``config/cell.yaml``, built once and closed."""
    from cell.config import CELL_YAML
    from cell.configs import load_all
    from cell.service.app import build_stages

    build_stages(load_all(CELL_YAML).cell, sim=True).close()


def main() -> int:
    t0 = time.perf_counter()
    try:
        with ProcessPoolExecutor(len(GROUPS), mp_context=mp.get_context("spawn")) as pool:
            for names, cpu in pool.map(warm_group, GROUPS):
                print(f"warm_caches: {', '.join(names)}: {cpu:.1f} s CPU", flush=True)
        t1 = time.process_time()
        build_sim_stages()
        print(f"warm_caches: simulated cell's stages: {time.process_time() - t1:.1f} s CPU", flush=True)
    except Exception:  # an optimisation only: say so loudly, change nothing else
        traceback.print_exc()
        print("warm_caches: WARNING: the caches were not fully warmed (see above); the first use builds them",
              file=sys.stderr)
    print(f"warm_caches: {time.perf_counter() - t0:.1f} s", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
