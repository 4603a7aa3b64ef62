"""The service's shell: the SQLite store, the Zenoh session, the liveliness token, the API's
queryables and the executor, and the start-up worker that builds the cell's stages after them.

This module imports no planner, perception, collision or motion code (nor numba, scipy or
open3d): ``cell serve`` loads its own ``cell.yaml`` (:func:`cell.configs.load_cell`), opens this
shell and answers on the bus within a second or two, while the start-up worker builds the
stages (the whole configuration set, open3d, the numba kernels, the part models, the robot
driver, the built-in demos). Until they are ready the cell is ``stopped`` as after any restart,
its state says ``startup: {"state": "starting"}``, stop and abort are served as always, and
every command that needs the stages is refused by name (``starting``). A failure of the worker
is a fault with the failure's own code (``config_error``, ``camera_error``, a driver's code, or
``startup_failed`` for anything unexpected), never silent (docs/service.md, "Start-up").

:class:`CellService` also takes stages already built (tests, benches, ``cell run-sim``): then
they are ready before the bus opens, as before.
"""

from __future__ import annotations

import gc
import logging
import socket
import threading
import time
import traceback
from pathlib import Path
from typing import Callable

import zenoh

from cell.errors import CellError

from .api import ApiHandler, Outbox, ZenohApi
from .auth import InsecureEndpoint, RequestGuard, endpoint_host, is_loopback_host
from .config import CellConfig
from .errors import Starting, StartupFailed
from .executor import JobExecutor
from .store import Store
from .zconf import service_zenoh_config, state_zenoh_config

log = logging.getLogger("cell.service")

#: The code of a start-up failure that is not one of the cell's named errors (a bug, an
#: unexpected exception of a library): the fault's ``error``.
STARTUP_FAILED = StartupFailed.code


def freeze_startup_heap() -> None:
    """Collect once, then move every object alive into the collector's permanent generation
    (:func:`gc.freeze`); :meth:`CellService.close` gives them back (:func:`gc.unfreeze`).

    The stages' heap (open3d, trimesh, numba, the part models: ~280 k objects the collector
    tracks) is built once and lives as long as the service. Left in reach, every full collection
    walks it: 230 ms of CPU here (session 16), every ~6 jobs on the executor, inside a job's
    compute. Frozen, a full collection walks only what jobs allocate (< 0.1 ms measured). The
    collection first frees the start-up's garbage, so none of it is kept for good."""
    gc.collect()
    gc.freeze()


def free_tcp_endpoint(host: str = "127.0.0.1") -> str:
    """``tcp/<host>:<port>`` on a port free right now (tests, run-sim)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return f"tcp/{host}:{s.getsockname()[1]}"


def exposed_endpoints(cfg: CellConfig, listen: str | None, pendant_host: str | None = None,
                      state_listen: str | None = None) -> list[str]:
    """The service's network doors that reach beyond loopback: the bus endpoint it listens on
    (peer mode) and its state endpoint (``state_listen`` or ``bus.state_listen``), or the routers
    it connects to (client mode), and the pendant's bind host (``None``: no pendant)."""
    out = []
    if cfg.bus.mode == "peer":
        endpoints = [listen or cfg.bus.listen, *cfg.bus.connect]
    else:
        endpoints = list(cfg.bus.connect)
    if state_listen or cfg.bus.state_listen:
        endpoints.append(state_listen or cfg.bus.state_listen)
    for ep in endpoints:
        if not is_loopback_host(endpoint_host(ep)):
            out.append(f"bus {ep}")
    if pendant_host is not None and not is_loopback_host(pendant_host):
        out.append(f"pendant http://{pendant_host}")
    return out


def check_exposure(cfg: CellConfig, listen: str | None, pendant_host: str | None = None,
                   insecure: bool = False, warn: bool = True, state_listen: str | None = None) -> list[str]:
    """No open doors by default: with ``auth.enabled`` false, refuse any door beyond loopback
    (:class:`InsecureEndpoint`) unless ``insecure``; then log a warning (every start)."""
    if cfg.auth.enabled:
        return []
    doors = exposed_endpoints(cfg, listen, pendant_host, state_listen)
    if doors and not insecure:
        raise InsecureEndpoint(
            f"authentication is off (auth.enabled: false) and the service would be reachable beyond "
            f"loopback: {', '.join(doors)}. Turn auth on, listen on loopback, or pass --insecure",
            doors=doors)
    if doors and warn:
        log.warning("INSECURE: authentication is off and the cell is reachable beyond loopback (%s): "
                    "anyone on that network can command the robot", ", ".join(doors))
    return doors


class StagesSlot:
    """The cell's stages (:class:`~cell.pipeline.stages.CellStages`) to the executor and the
    pendant's routes while the start-up worker builds them.

    Before :meth:`fill`, the stop path's methods answer for an arm this process has not
    connected yet (``stop_motion``: nothing to stop; ``at_rest``: True; ``robot_health``: None)
    and any other attribute raises :class:`Starting` (after :meth:`fail`,
    :class:`StartupFailed`); after it, every attribute is the built stages' own.
    """

    def __init__(self):
        self._stages = None
        self._failure: tuple[str, str] | None = None

    @property
    def built(self):
        """The built stages, or None."""
        return self._stages

    def fill(self, stages) -> None:
        self._stages = stages

    def fail(self, code: str, message: str) -> None:
        self._failure = (code, message)

    def stop_motion(self, how: str) -> None:
        st = self._stages  # one attribute read: the stop path takes no lock
        fn = None if st is None else getattr(st, "stop_motion", None)
        if fn is not None:
            fn(how)

    def at_rest(self) -> bool:
        st = self._stages
        fn = None if st is None else getattr(st, "at_rest", None)
        return True if fn is None else bool(fn())

    def robot_health(self):
        st = self._stages
        fn = None if st is None else getattr(st, "robot_health", None)
        return None if fn is None else fn()

    def close(self) -> None:
        st = self._stages
        if st is not None:
            st.close()

    def __getattr__(self, name: str):
        if name.startswith("__"):
            raise AttributeError(name)
        st = self.__dict__.get("_stages")
        if st is not None:
            return getattr(st, name)
        failure = self.__dict__.get("_failure")
        if failure is not None:
            raise StartupFailed(f"the cell's start-up failed ({failure[0]}: {failure[1]}); restart the service",
                                error=failure[0], need=name)
        raise Starting("the cell is still starting (its stages are being built); retry when the state's "
                       "startup says ready", need=name)


class CellService:
    """The running service. ``start()`` opens everything; ``close()`` releases it in order.

    Give exactly one of ``stages`` (the cell's stages, built: ready before the bus opens) and
    ``build`` (a callable that builds them, called in the start-up worker ``cell-startup`` after
    the bus, the token and the API are up; see the module docstring). ``insecure``: allow listening beyond loopback with auth
    off (:func:`check_exposure`, a warning at every start); ``pendant_host``: the pendant's bind
    host, checked the same way. ``routes``: ``routes(handler, stages)`` wraps the API handler
    with further keys (the pendant's camera and model keys,
    :class:`cell.pendant.routes.PendantRoutes`); with a builder, the start-up worker installs it
    first, on the :class:`StagesSlot` (its keys answer ``starting`` until the stages are ready).
    """

    def __init__(self, cfg: CellConfig, stages=None, listen: str | None = None,
                 db: str | Path | None = None, insecure: bool = False,
                 pendant_host: str | None = None, routes: Callable | None = None,
                 build: Callable[[], object] | None = None, state_listen: str | None = None):
        if (stages is None) == (build is None):
            raise ValueError("CellService takes either built stages or a build callable, not both or neither")
        self.cfg = cfg
        self.routes = routes
        self._build = build
        self._slot = StagesSlot() if build is not None else None
        self._stages = stages
        self.listen = listen or cfg.bus.listen
        # the state endpoint (docs/service.md "The state endpoint"): "" = none
        self.state_listen = state_listen or cfg.bus.state_listen
        self.state_session = None
        self.insecure = insecure
        self.pendant_host = pendant_host
        self.exposed: list[str] = []
        self.db_path = Path(db or cfg.db)
        self.session = None
        self.outbox: Outbox | None = None
        self.executor: JobExecutor | None = None
        self.api: ZenohApi | None = None
        self.store: Store | None = None
        self.startup_error: CellError | None = None  # the start-up worker's failure
        self._startup: threading.Thread | None = None
        self._done = threading.Event()  # the start-up worker ended (ready or failed)
        self._froze = False  # the start-up worker froze the heap (freeze_startup_heap)
        self._lock = threading.Lock()  # the worker's hand-over of the stages against close()
        self._closed = False

    @property
    def endpoint(self) -> str:
        return self.listen

    @property
    def stages(self):
        """The cell's stages: the built ones, or (while the worker builds them) the slot."""
        if self._stages is not None:
            return self._stages
        built = self._slot.built
        return built if built is not None else self._slot

    def start(self) -> "CellService":
        """Open everything; on any failure release what was opened (and the stages), then raise.
        With a stages builder this returns once the bus serves; :meth:`wait_ready` waits for
        the stages."""
        try:
            return self._start()
        except BaseException:
            self.close()
            raise

    def _start(self) -> "CellService":
        # before anything opens: a refused start leaves nothing listening
        self.exposed = check_exposure(self.cfg, self.listen, self.pendant_host, self.insecure,
                                      state_listen=self.state_listen)
        state_conf = (state_zenoh_config(self.cfg.cell_id, self.cfg.bus, self.cfg.auth, self.state_listen)
                      if self.state_listen else None)  # a config error refuses the start before anything opens
        guard = RequestGuard(self.cfg.auth)
        self.store = Store(self.db_path, self.cfg.store)
        self.session = zenoh.open(service_zenoh_config(self.cfg.cell_id, self.cfg.bus, self.cfg.auth,
                                                       self.listen))
        self.outbox = Outbox(self.session, f"cell/{self.cfg.cell_id}")
        deferred = self._build is not None
        self.executor = JobExecutor(self._slot if deferred else self._stages, self.store, self.outbox.publish,
                                    self.cfg.jobs, control=self.cfg.control, starting=deferred)
        handler = ApiHandler(self.executor, self.cfg.jobs.max_payload_bytes)
        if not deferred:
            self._ensure_demos(self._stages)
            if self.routes is not None:
                handler = self.routes(handler, self._stages)
        self.api = ZenohApi(self.session, self.cfg.cell_id, handler, guard,
                            workers=self.cfg.bus.api_workers, halt=self.executor.halt,
                            max_payload=self.cfg.jobs.max_payload_bytes)
        self.api.open()
        if state_conf is not None:
            self.state_session = zenoh.open(state_conf)
            self.api.open_state_endpoint(self.state_session, self.cfg.bus.state_max_reply_bytes)
        self.executor.start()
        self.outbox.publish("state", self.executor.sm.snapshot())
        if deferred:
            self._startup = threading.Thread(target=self._run_startup, args=(time.perf_counter(),),
                                             name="cell-startup", daemon=True)
            self._startup.start()
        else:
            self._done.set()
        return self

    def _ensure_demos(self, stages) -> None:
        for demo in getattr(stages, "builtin_demos", lambda: [])():
            self.executor.ensure_demo(demo)

    def _run_startup(self, t0: float) -> None:
        """The start-up worker: the pendant's routes, the stages, the built-in demos, then
        ready. Any failure faults the cell with its code (never silent)."""
        try:
            if self.routes is not None:
                self.api.handler = self.routes(self.api.handler, self._slot)  # one reference swap
            stages = self._build()
            with self._lock:
                if self._closed:  # closed while building: release what was built, serve nothing
                    stages.close()
                    return
                self._slot.fill(stages)
            self._ensure_demos(stages)
            freeze_startup_heap()
            self._froze = True
            self.executor.stages_ready(time.perf_counter() - t0)
            log.info("cell %s: stages ready after %.2f s", self.cfg.cell_id, time.perf_counter() - t0)
        except BaseException as e:  # noqa: BLE001 (the worker's failure must reach the cell, whatever it is)
            if isinstance(e, CellError):
                err = e
            else:
                log.error("start-up failed: %s", traceback.format_exc())
                err = StartupFailed(f"{type(e).__name__}: {e}")
            code = err.code
            self.startup_error = err
            self._slot.fail(code, err.message)
            if not self._closed:
                log.error("cell %s: start-up failed: %s: %s", self.cfg.cell_id, code, err.message)
                self.executor.startup_failed(code, err.message)
                self.executor.flush()
        finally:
            self._done.set()

    def wait_ready(self, timeout: float) -> bool:
        """Wait (at most ``timeout`` s) for the start-up worker; True once the stages are ready.

        Raises
        ------
        CellError
            The start-up failed (its own error, e.g. ``config_error``, or ``startup_failed``).
        """
        if not self._done.wait(timeout):
            return False
        if self.startup_error is not None:
            raise self.startup_error
        return True

    def close(self) -> None:
        """Release in order; idempotent (a failed ``start`` has already closed). A start-up
        worker still building is waited for (it stops at its next step and closes what it
        built)."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
        if self._startup is not None and self._startup is not threading.current_thread():
            self._startup.join()
        if self.executor is not None:
            self.executor.close()
        if self.api is not None:
            self.api.close()
        if self.outbox is not None:
            self.outbox.flush(1.0)
            self.outbox.close()
        if self.state_session is not None:
            self.state_session.close()
        if self.session is not None:
            self.session.close()
        if self.store is not None:
            self.store.close()
        if self._stages is not None:
            self._stages.close()
        elif self._slot is not None:
            self._slot.close()
        if self._froze:  # the stages are released: their objects are the collector's again
            gc.unfreeze()

    def __enter__(self) -> "CellService":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()
