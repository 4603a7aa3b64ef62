"""Helpers of the issue-12 safety tests.

:class:`QuickStages` stands in for the *pipeline* (perception, planning: seconds of compute per
job) so that the lock tests can run a thousand operations; its "arm" is a small motion loop
with the same contract as the real robot port (halt hooks honoured from the requesting thread,
``at_rest`` false while a motion runs). The executor, the state machine and the SQLite store
are the real ones. Tests that check the arm itself use the simulated cell's J519 controller.
"""

from __future__ import annotations

import dataclasses
import random
import threading
import time

import numpy as np

from cell.pipeline.errors import JobCancelled, UnknownObject
from cell.pipeline.stages import Grasp, Localisation, StageContext
from cell.service.store import Store
from cell.config import CELL_YAML
from cell.configs import load_all


class QuickArm:
    """A motion of ``duration`` s in ``dt`` cycles; ``setpoints`` counts the cycles sent."""

    def __init__(self, dt: float):
        self.dt = dt
        self.setpoints = 0
        self._moving = threading.Event()
        self._halt: str | None = None
        self.rest_violations = 0  # a setpoint sent after an abort was requested

    def run(self, duration: float, ctx: StageContext) -> dict:
        self._halt = None
        ctx.control.on_halt(self.halt)
        self._moving.set()
        try:
            t_end = time.perf_counter() + duration
            decel = None
            while time.perf_counter() < t_end:
                if self._halt == "abort":
                    raise JobCancelled("aborted during motion", how="abort")
                if self._halt is not None and decel is None:
                    decel = 3  # a controlled stop: three more (decelerating) cycles
                if decel is not None:
                    if decel == 0:
                        raise JobCancelled("stopped during motion", how="cancel")
                    decel -= 1
                self.setpoints += 1
                time.sleep(self.dt)
        finally:
            ctx.control.clear_abort_hooks()
            self._moving.clear()
        return {"cycles": self.setpoints}

    def halt(self, how: str) -> None:
        if self._moving.is_set():
            self._halt = "abort" if how == "abort" else (self._halt or how)

    @property
    def at_rest(self) -> bool:
        return not self._moving.is_set()


class QuickStages:
    """The CellStages port with sub-second stages (see the module docstring)."""

    name = "quick"

    def __init__(self, motion_s: float = 0.05, compute_s: float = 0.01, dt: float = 0.002, seed: int = 0):
        self.arm = QuickArm(dt)
        self.motion_s = motion_s
        self.compute_s = compute_s
        self._rng = random.Random(seed)
        self._lock = threading.Lock()

    def _compute(self, ctx: StageContext) -> None:
        with self._lock:
            t = self._rng.uniform(0.0, self.compute_s)
        t_end = time.perf_counter() + t
        while time.perf_counter() < t_end:
            ctx.check()
            time.sleep(0.001)

    def objects(self) -> list[str]:
        return ["part"]

    def teach(self, demo: dict, ctx: StageContext) -> dict:
        if demo["object"] != "part":
            raise UnknownObject("no such part", object=demo["object"])
        self._compute(ctx)
        return {"kind": demo["kind"], "object": "part"}

    def localise(self, object_id: str, ctx: StageContext) -> Localisation:
        self._compute(ctx)
        return Localisation.in_base(object_id, np.eye(4), 0.001, 100)

    def plan(self, loc, skill, ctx) -> Grasp:
        self._compute(ctx)
        return Grasp(np.eye(4), 0.05, 1.0)

    def escape(self, loc, grasp, ctx) -> Grasp:
        self._compute(ctx)
        return grasp

    def trajectory(self, loc, grasp, ctx):
        return self.motion_s

    def execute(self, traj, ctx) -> dict:
        return self.arm.run(traj, ctx)

    def post_rotate(self, loc, grasp, ctx) -> dict:
        return self.arm.run(self.motion_s, ctx)

    def stop_motion(self, how: str) -> None:
        self.arm.halt(how)

    def at_rest(self) -> bool:
        return self.arm.at_rest

    def recover(self) -> None:
        pass  # the quick arm keeps no session

    def robot_health(self) -> dict:
        return {"at_rest": self.arm.at_rest, "setpoints": self.arm.setpoints}

    def close(self) -> None:
        pass


class DelayStore(Store):
    """The real SQLite store with a random write latency (uniform in [0, max_delay] s) before
    each write, in the writing thread (a slow disk)."""

    def __init__(self, path, config, max_delay: float, seed: int = 0):
        self.max_delay = max_delay
        self._rng = random.Random(seed)
        self._rng_lock = threading.Lock()
        super().__init__(path, config)

    def _delay(self) -> None:
        with self._rng_lock:
            d = self._rng.uniform(0.0, self.max_delay)
        time.sleep(d)

    def _exec(self, sql, args=()):
        if not sql.lstrip().upper().startswith(("SELECT", "PRAGMA")):
            self._delay()
        return super()._exec(sql, args)

    def _txn(self, fn):
        self._delay()
        return super()._txn(fn)


def cell_sections(**control):
    """``config/cell.yaml`` jobs/control/store with ``control`` overrides."""
    cfg = load_all(CELL_YAML).cell
    jobs = dataclasses.replace(cfg.jobs, progress_min_interval_s=0.0)
    return jobs, dataclasses.replace(cfg.control, **control), cfg.store
