"""``cell serve``: the composition of the service shell and the teach pendant. The service
(:class:`cell.service.app.CellService`) gets the pendant's keys (:class:`PendantRoutes`) as its
``routes``; the pendant's HTTP server runs next to it as a Zenoh client. The shell itself never
imports the pendant."""

from __future__ import annotations

import signal
import threading
from typing import Callable

from cell.pendant.config import PendantSettings, load_pendant_config
from cell.pendant.routes import PendantRoutes
from cell.pendant.runner import start_for_service
from cell.service.app import CellService, build_stages, check_exposure
from cell.service.config import CellConfig


def pendant_routes(handler, stages, settings: PendantSettings) -> PendantRoutes:
    """The service's handler plus the pendant's camera/* and objects/* keys (docs/pendant.md),
    with the pendant file the cell's config names (``files.pendant``), loaded by the caller."""
    return PendantRoutes(handler, stages, settings)


def pendant_bind_host(cfg: CellConfig, pendant_port: int | None) -> str | None:
    """The host the pendant will bind (``config/pendant.yaml`` ``host``), ``None`` if it is off."""
    port = cfg.pendant.port if pendant_port is None else int(pendant_port)
    if port == 0:
        return None
    return load_pendant_config(cfg.files.pendant).host


def serve(cfg: CellConfig, sim: bool, listen: str | None = None, db: str | None = None,
          once: bool = False, out: Callable[[str], None] = print, pendant_port: int | None = None,
          insecure: bool = False) -> int:
    """Run until SIGINT/SIGTERM (``once``: until the first job ends).

    Refuses (:class:`InsecureEndpoint`) to listen or to bind the pendant beyond loopback while
    auth is off, unless ``insecure`` (then a warning is logged and printed at every start).
    """
    pendant_host = pendant_bind_host(cfg, pendant_port)
    # refuse before any stage (camera, robot driver) is opened; CellService.start logs the warning
    check_exposure(cfg, listen, pendant_host, insecure, warn=False)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    with CellService(cfg, build_stages(cfg, sim), listen, db, insecure=insecure,
                     pendant_host=pendant_host,
                     routes=lambda h, st: pendant_routes(h, st, load_pendant_config(cfg.files.pendant))) as svc:
        ex = svc.executor
        if svc.exposed:
            out(f"WARNING: --insecure: authentication is off and the cell is reachable beyond loopback "
                f"({', '.join(svc.exposed)})")
        out(f"cell {cfg.cell_id}: serving on {svc.endpoint} ({'simulated cell' if sim else 'hardware'}), "
            f"db {svc.db_path}, state {ex.sm.state}")
        pendant = start_for_service(cfg, svc.endpoint, pendant_port, out, insecure=insecure)
        try:
            while not stop.wait(0.2):
                if once and ex.last_result is not None:
                    break
        finally:
            if pendant is not None:
                pendant.close()
        return 0 if not once or (ex.last_result or {}).get("status") == "succeeded" else 1
