"""Helpers of the service tests: a real service on a free loopback port, real Zenoh clients."""

from __future__ import annotations

import dataclasses
import threading
import time
from pathlib import Path

from cell.commands.serve import pendant_routes
from cell.service.app import CellService, build_stages, free_tcp_endpoint
from cell.service.client import CellClient
from cell.service.config import CellConfig
from cell.config import CELL_YAML
from cell.configs import load_all


def make_config(tmp_path: Path, time_scale: float = 0.1, robot: str = "sim", arm: str = "replay",
                **auth) -> CellConfig:
    """config/cell.yaml with a tmp db, a fast sim clock, the arm behind the simulated controller
    (``replay`` for speed unless a test needs the physics) and optional auth overrides."""
    cfg = load_all(CELL_YAML).cell
    cfg = dataclasses.replace(cfg, db=str(tmp_path / "cell.db"),
                              sim=dataclasses.replace(cfg.sim, time_scale=time_scale, robot=robot, arm=arm),
                              jobs=dataclasses.replace(cfg.jobs, progress_min_interval_s=0.0))
    if auth:
        cfg = dataclasses.replace(cfg, auth=dataclasses.replace(cfg.auth, **auth))
    return cfg


def start_service(cfg: CellConfig, ready: bool = True, principal: str = "anonymous") -> CellService:
    """A service on the simulated cell. It boots ``stopped`` (reason ``restarted``); ``ready``:
    ``principal`` takes remote control, resets and starts it (idle, auto-start armed), as the
    MES does."""
    # the pendant's camera and model keys too, as `cell serve` runs it
    svc = CellService(cfg, build_stages(cfg, sim=True), free_tcp_endpoint(), routes=repo_pendant_routes).start()
    if ready:
        make_ready(svc, principal)
    return svc


def make_ready(svc: CellService, principal: str = "anonymous") -> None:
    svc.executor.take_control_and_start(principal)


def connect(svc: CellService, user=None, password=None) -> CellClient:
    c = CellClient(svc.endpoint, svc.cfg.cell_id, user, password, timeout=5.0)
    c.wait_alive()
    return c


class Recorder:
    """Collects publications of one key (thread-safe)."""

    def __init__(self):
        self.items: list[dict] = []
        self._cv = threading.Condition()

    def __call__(self, obj: dict) -> None:
        with self._cv:
            self.items.append(obj)
            self._cv.notify_all()

    def wait_for(self, pred, timeout: float = 20.0) -> dict:
        deadline = time.monotonic() + timeout
        with self._cv:
            while True:
                for it in self.items:
                    if pred(it):
                        return it
                left = deadline - time.monotonic()
                if left <= 0:
                    raise AssertionError(f"not seen within {timeout} s; got {self.items[-5:]}")
                self._cv.wait(left)


def repo_pendant_routes(handler, stages):
    """``pendant_routes`` with the pendant file of the repository's ``config/cell.yaml``."""
    return pendant_routes(handler, stages, load_all(CELL_YAML).pendant)
