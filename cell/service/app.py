"""Assembly of the service (store + stages + executor + Zenoh API), the composition root of the
stages (:func:`build_stages`) and ``cell run-sim`` (one job end to end on the simulated cell,
submitted through the real Zenoh API as a MES would). ``cell serve`` (the service with the
pendant next to it) is composed in :mod:`cell.commands.serve`: the shell does not import the
pendant."""

from __future__ import annotations

import dataclasses
import logging
import socket
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Callable

import zenoh

from cell.configs import Configs, load_files
from cell.errors import ConfigError
from cell.hardware import load_camera_config, load_driver_config
from cell.pipeline.pipeline import StageParts, build_hardware_cell, stage_parts
from cell.pipeline.robot import J519SimRobot, SimDriverRobot
from cell.pipeline.sim import SimCell
from cell.pipeline.stages import CellStages
from drivers.robot.limits import RobotLimits

from .api import ApiHandler, Outbox, ZenohApi
from .auth import InsecureEndpoint, RequestGuard, endpoint_host, is_loopback_host
from .client import CellClient
from .config import CellConfig
from .executor import JobExecutor
from .store import Store
from .zconf import service_zenoh_config, write_credentials

log = logging.getLogger("cell.service")


def free_tcp_endpoint(host: str = "127.0.0.1") -> str:
    """``tcp/<host>:<port>`` on a port free right now (tests, run-sim)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return f"tcp/{host}:{s.getsockname()[1]}"


def build_stages(cfg: CellConfig, sim: bool, configs: Configs | None = None, distractors=()) -> CellStages:
    """The composition root of the cell's stages: the configuration set is loaded here, once
    (``configs``, default :func:`cell.configs.load_files` of the files ``cfg.files`` names), and
    handed to the cell as :class:`~cell.pipeline.pipeline.StageParts`. ``sim``: the built-in
    simulated cell, its robot from ``sim.robot`` (``distractors``: other objects on its table,
    see :class:`~cell.pipeline.sim.SimCell`); otherwise the hardware cell of ``cfg.hardware``
    (camera, robot driver, object meshes)."""
    configs = configs if configs is not None else load_files(cfg)
    parts = stage_parts(configs)
    if not sim:
        cell = build_hardware_cell(cfg.hardware, localise=cfg.localise, grasp=cfg.grasp, parts=parts)
        if cfg.hardware.path_check:
            try:
                from cell.physics.pathcheck import CellPathChecker  # MuJoCo loads only for it

                cell.path_check = CellPathChecker(configs.physics, configs.gripper, cfg.hardware.table_z,
                                                  {name: p.model.mesh for name, p in cell.parts.items()})
            except BaseException:
                cell.close()
                raise
        return cell
    return build_sim_cell(cfg, parts, sim_robot(cfg, parts.robot_limits, configs), distractors)


def sim_robot(cfg: CellConfig, limits: RobotLimits, configs: Configs | None = None):
    """The simulated cell's robot of ``sim.robot`` (the J519 transport: ``sim`` in-process,
    ``stream_motion`` over UDP to the controller simulator) on the driver configuration
    ``sim.driver``, with the arm of ``sim.arm`` behind the controller: ``physics`` (the MuJoCo
    cell of ``files.physics`` with the part of ``sim.object``) or ``replay`` (the commanded
    joints are the arm's; no part physics)."""
    dcfg = load_driver_config(cfg.sim.driver)
    if cfg.sim.robot not in ("sim", "stream_motion"):
        raise ConfigError(f"sim.robot must be sim or stream_motion, not {cfg.sim.robot!r}")
    if cfg.sim.arm == "replay":
        cls = J519SimRobot if cfg.sim.robot == "stream_motion" else SimDriverRobot
        return cls.start(cfg.sim, dcfg, limits)
    if cfg.sim.arm != "physics":
        raise ConfigError(f"sim.arm must be physics or replay, not {cfg.sim.arm!r}")
    # MuJoCo and CoACD load only for a physics cell
    from cell.physics.robot import PhysicsDriverRobot, PhysicsJ519Robot
    from cell.pipeline.sim import part_mesh

    configs = configs if configs is not None else load_files(cfg)
    cls = PhysicsJ519Robot if cfg.sim.robot == "stream_motion" else PhysicsDriverRobot
    return cls.start(cfg.sim, dcfg, limits, physics=configs.physics, gripper=configs.gripper,
                     mesh=part_mesh(cfg.sim.object), name=cfg.sim.object, table_z=cfg.sim.table_z)


def build_sim_cell(cfg: CellConfig, parts: StageParts, robot, distractors=()) -> SimCell:
    """The simulated cell of ``cfg.sim`` on ``robot`` (closed if the cell cannot be built)."""
    try:
        return SimCell(cfg.sim, robot, localise=cfg.localise, grasp=cfg.grasp, parts=parts,
                       camera=load_camera_config(cfg.sim.camera), distractors=distractors)
    except BaseException:
        robot.close()
        raise


def exposed_endpoints(cfg: CellConfig, listen: str | None, pendant_host: str | None = None) -> list[str]:
    """The service's network doors that reach beyond loopback: the bus endpoint it listens on
    (peer mode) or the routers it connects to (client mode), and the pendant's bind host
    (``None``: no pendant)."""
    out = []
    if cfg.bus.mode == "peer":
        endpoints = [listen or cfg.bus.listen, *cfg.bus.connect]
    else:
        endpoints = list(cfg.bus.connect)
    for ep in endpoints:
        if not is_loopback_host(endpoint_host(ep)):
            out.append(f"bus {ep}")
    if pendant_host is not None and not is_loopback_host(pendant_host):
        out.append(f"pendant http://{pendant_host}")
    return out


def check_exposure(cfg: CellConfig, listen: str | None, pendant_host: str | None = None,
                   insecure: bool = False, warn: bool = True) -> list[str]:
    """No open doors by default: with ``auth.enabled`` false, refuse any door beyond loopback
    (:class:`InsecureEndpoint`) unless ``insecure``; then log a warning (every start)."""
    if cfg.auth.enabled:
        return []
    doors = exposed_endpoints(cfg, listen, pendant_host)
    if doors and not insecure:
        raise InsecureEndpoint(
            f"authentication is off (auth.enabled: false) and the service would be reachable beyond "
            f"loopback: {', '.join(doors)}. Turn auth on, listen on loopback, or pass --insecure",
            doors=doors)
    if doors and warn:
        log.warning("INSECURE: authentication is off and the cell is reachable beyond loopback (%s): "
                    "anyone on that network can command the robot", ", ".join(doors))
    return doors


class CellService:
    """The running service. ``start()`` opens everything; ``close()`` releases it in order.

    ``insecure``: allow listening beyond loopback with auth off (:func:`check_exposure`, a
    warning at every start); ``pendant_host``: the pendant's bind host, checked the same way.
    ``routes``: ``routes(handler, stages)`` wraps the API handler with further keys (the
    pendant's camera and model keys, :class:`cell.pendant.routes.PendantRoutes`).
    """

    def __init__(self, cfg: CellConfig, stages: CellStages, listen: str | None = None,
                 db: str | Path | None = None, insecure: bool = False,
                 pendant_host: str | None = None, routes: Callable | None = None):
        self.cfg = cfg
        self.routes = routes
        self.stages = stages
        self.listen = listen or cfg.bus.listen
        self.insecure = insecure
        self.pendant_host = pendant_host
        self.exposed: list[str] = []
        self.db_path = Path(db or cfg.db)
        self.session = None
        self.outbox: Outbox | None = None
        self.executor: JobExecutor | None = None
        self.api: ZenohApi | None = None
        self.store: Store | None = None
        self._closed = False

    @property
    def endpoint(self) -> str:
        return self.listen

    def start(self) -> "CellService":
        """Open everything; on any failure release what was opened (and the stages), then raise."""
        try:
            return self._start()
        except BaseException:
            self.close()
            raise

    def _start(self) -> "CellService":
        # before anything opens: a refused start leaves nothing listening
        self.exposed = check_exposure(self.cfg, self.listen, self.pendant_host, self.insecure)
        guard = RequestGuard(self.cfg.auth)
        self.store = Store(self.db_path, self.cfg.store)
        self.session = zenoh.open(service_zenoh_config(self.cfg.cell_id, self.cfg.bus, self.cfg.auth,
                                                       self.listen))
        self.outbox = Outbox(self.session, f"cell/{self.cfg.cell_id}")
        self.executor = JobExecutor(self.stages, self.store, self.outbox.publish, self.cfg.jobs,
                                    control=self.cfg.control)
        for demo in getattr(self.stages, "builtin_demos", lambda: [])():
            self.executor.ensure_demo(demo)
        handler = ApiHandler(self.executor, self.cfg.jobs.max_payload_bytes)
        if self.routes is not None:
            handler = self.routes(handler, self.stages)
        self.api = ZenohApi(self.session, self.cfg.cell_id, handler, guard,
                            workers=self.cfg.bus.api_workers, halt=self.executor.halt,
                            max_payload=self.cfg.jobs.max_payload_bytes)
        self.api.open()
        self.executor.start()
        self.outbox.publish("state", self.executor.sm.snapshot())
        return self

    def close(self) -> None:
        """Release in order; idempotent (a failed ``start`` has already closed)."""
        if self._closed:
            return
        self._closed = True
        if self.executor is not None:
            self.executor.close()
        if self.api is not None:
            self.api.close()
        if self.outbox is not None:
            self.outbox.flush(1.0)
            self.outbox.close()
        if self.session is not None:
            self.session.close()
        if self.store is not None:
            self.store.close()
        self.stages.close()

    def __enter__(self) -> "CellService":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()


def run_sim(cfg: CellConfig, listen: str | None = None, db: str | None = None, secure: bool = False,
            obj: str | None = None, demo: str | None = None, options: dict | None = None,
            out: Callable[[str], None] = print, insecure: bool = False) -> int:
    """Start the service in-process on the simulated cell, then act as a MES: connect over Zenoh,
    submit one job, print progress lines and the result. Exit code 0 iff the job succeeded."""
    tmp = tempfile.TemporaryDirectory(prefix="cell-run-sim-")
    listen = listen or free_tcp_endpoint()
    db = db or str(Path(tmp.name) / "cell.db")
    user = password = None
    if secure:
        pw = write_credentials(tmp.name, ["cell", "mes", "pendant", "viewer"])
        cfg = dataclasses.replace(cfg, auth=dataclasses.replace(
            cfg.auth, enabled=True, dictionary_file=str(Path(tmp.name) / "credentials.txt")))
        user, password = "mes", pw["mes"]
    lock = threading.Lock()
    raw_out = out

    def out(line: str) -> None:  # noqa: F811  (Zenoh callback threads print concurrently)
        with lock:
            raw_out(line)

    out(f"[cell] building the simulated cell: part {cfg.sim.object}, robot driver {cfg.sim.robot} ...")
    stages = build_stages(cfg, sim=True)
    obj = obj or cfg.sim.object
    demo = demo or f"demo-{obj}"
    t0 = time.perf_counter()
    try:
        with CellService(cfg, stages, listen, db, insecure=insecure) as svc:
            out(f"[service] cell {cfg.cell_id} on {listen} (simulated cell, db {db}"
                f"{', user/password auth + ACL' if secure else ''})")
            # The service boots stopped (docs/safety.md): the MES takes control, resets, starts.
            svc.executor.take_control_and_start(user or "anonymous")
            with CellClient(listen, cfg.cell_id, user, password) as mes:
                mes.wait_alive()
                st = mes.state()
                out(f"[mes] connected; cell state {st['state']}; demos: "
                    + ", ".join(d["id"] for d in mes.demos()))
                mes.subscribe("state", lambda s: out(
                    f"[state] {s.get('previous', '?'):>11} -> {s['state']:<11}"
                    + (f" job {s['job']}" if s.get("job") else "")))

                def progress(p: dict) -> None:
                    out(f"[progress] {p['percent']:5.1f}%  {p['stage']:<11} {p['message']}")

                res = mes.run_job(obj, demo, options=options, on_progress=progress)
                time.sleep(0.1)  # let the last state publication arrive before printing the result
            g = res.get("grasp") or {}
            tm = res.get("timings", {})
            loc = (res.get("stages") or {}).get("localise") or {}
            out(f"[result] job {res['job']}: {res['status']}"
                + (f"; {res.get('error')}: {res.get('message')}" if res["status"] != "succeeded" else ""))
            if loc:
                out(f"[result] localise: {loc.get('method', '?')} registration, fitness {loc.get('fitness', 0):.3f}, "
                    f"RMSE {1000 * loc.get('fit_rmse', 0):.2f} mm over {loc.get('n_points', 0)} points")
            if g:
                pads = "; ".join("(" + ", ".join(f"{1000 * v:.1f}" for v in p["center"]) + ")" for p in g.get("pads", []))
                out(f"[result] grasp: {g.get('method', '?')}, opening {1000 * g['width']:.1f} mm, "
                    f"E_total {g.get('E_total_mm', float('nan')):.2f} mm, score {g.get('score', 0):.2f}, "
                    f"collision-free {g.get('collision_free')}, force closure {g.get('force_closure')}"
                    + (f", OFF the taught region by {1000 * g['off_region_m']:.0f} mm (region fallback)"
                       if g.get("region_fallback") and g.get("off_region_m") is not None else "")
                    + (f"; pads at {pads} mm (object frame)" if pads else ""))
            held = res.get("held")
            if held:
                slip = ("" if held.get("slip_mm") is None else
                        f", slip {held['slip_mm']:.1f} mm / {held['slip_deg']:.1f} deg")
                out(f"[result] held (physics): {'yes' if held['within_slip_limits'] else 'NO'}"
                    f" (both fingers on the part: {all(held['fingers_on_part'])}, part on the table:"
                    f" {held['part_on_table']}{slip}, penetration {held['penetration_mm']:.1f} mm)")
            if tm:
                out(f"[result] compute {tm.get('compute_ms', 0):.1f} ms = localise {tm.get('localise_ms', 0):.1f}"
                    f" + plan {tm.get('plan_ms', 0):.1f} + escape {tm.get('escape_ms', 0):.1f}"
                    f" + trajectory {tm.get('trajectory_ms', 0):.1f}; camera capture (sim render)"
                    f" {tm.get('capture_ms', 0):.0f} ms; job {tm.get('total_ms', 0) / 1000:.2f} s")
            out(f"[done] {time.perf_counter() - t0:.2f} s wall")
            return 0 if res["status"] == "succeeded" else 1
    finally:
        tmp.cleanup()
        sys.stdout.flush()
