"""``cell serve``: the composition of the service shell and the teach pendant. The service
(:class:`cell.service.shell.CellService`) gets the pendant's keys (:class:`PendantRoutes`) as its
``routes``; the pendant's HTTP server runs next to it as a Zenoh client. The shell itself never
imports the pendant.

Start-up order (docs/service.md, "Start-up"): the service's own ``cell.yaml``, then the store,
the bus, the liveliness token and the API (the cell answers ``stopped``, ``startup: starting``),
then, in the shell's start-up worker, the whole configuration set and the stages (for the
hardware cell the camera before the robot driver). The pendant and the stage code are imported
only after the bus serves."""

from __future__ import annotations

import signal
import threading
from typing import Callable

from cell.pendant.config import PendantSettings, load_pendant_config
from cell.service.config import CellConfig
from cell.service.shell import CellService, check_exposure


def pendant_routes(handler, stages, settings: PendantSettings):
    """The service's handler plus the pendant's camera/* and objects/* keys (docs/pendant.md),
    with the pendant file the cell's config names (``files.pendant``), loaded by the caller."""
    from cell.pendant.routes import PendantRoutes  # cv2 and the pendant's code: after the bus serves

    return PendantRoutes(handler, stages, settings)


def pendant_bind_host(cfg: CellConfig, pendant_port: int | None) -> str | None:
    """The host the pendant will bind (``config/pendant.yaml`` ``host``), ``None`` if it is off."""
    port = cfg.pendant.port if pendant_port is None else int(pendant_port)
    if port == 0:
        return None
    return load_pendant_config(cfg.files.pendant).host


def build_cell_stages(cfg: CellConfig, sim: bool):
    """The stages of ``cfg`` (the simulated cell with ``sim``), for the start-up worker: the
    stage code (open3d, numba kernels, models) is imported here, not before the bus serves."""
    from cell.service.app import build_stages

    return build_stages(cfg, sim)


def serve(cfg: CellConfig, sim: bool, listen: str | None = None, db: str | None = None,
          once: bool = False, out: Callable[[str], None] = print, pendant_port: int | None = None,
          insecure: bool = False) -> int:
    """Run until SIGINT/SIGTERM (``once``: until the first job ends).

    Refuses (:class:`InsecureEndpoint`) to listen or to bind the pendant beyond loopback while
    auth is off, unless ``insecure`` (then a warning is logged and printed at every start).
    A failed start-up (the stages could not be built: a config file, the camera, the robot
    driver) faults the cell with its code, which the clients see; then this prints
    ``error: <code>: <message>`` and returns 2: the stages do not come up in this process.
    """
    pendant_host = pendant_bind_host(cfg, pendant_port)
    # refuse before any stage (camera, robot driver) is opened; CellService.start logs the warning
    check_exposure(cfg, listen, pendant_host, insecure, warn=False)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    with CellService(cfg, None, listen, db, insecure=insecure, pendant_host=pendant_host,
                     routes=lambda h, st: pendant_routes(h, st, load_pendant_config(cfg.files.pendant)),
                     build=lambda: build_cell_stages(cfg, sim)) as svc:
        ex = svc.executor
        if svc.exposed:
            out(f"WARNING: --insecure: authentication is off and the cell is reachable beyond loopback "
                f"({', '.join(svc.exposed)})")
        out(f"cell {cfg.cell_id}: serving on {svc.endpoint} ({'simulated cell' if sim else 'hardware'}), "
            f"db {svc.db_path}, state {ex.sm.state}; building the stages")
        pendant = None
        try:
            from cell.pendant.runner import start_for_service  # the pendant's server: after the bus serves

            pendant = start_for_service(cfg, svc.endpoint, pendant_port, out, insecure=insecure)
            reported = False
            while not stop.wait(0.2):
                if svc.startup_error is not None:
                    err = svc.startup_error
                    out(f"error: {err.code}: {err.message}")
                    return 2
                if not reported and ex.startup["state"] == "ready":
                    out(f"cell {cfg.cell_id}: stages ready after {ex.startup['elapsed_s']:.2f} s")
                    reported = True
                if once and ex.last_result is not None:
                    break
        finally:
            if pendant is not None:
                pendant.close()
        return 0 if not once or (ex.last_result or {}).get("status") == "succeeded" else 1
