"""The composition root of the stages (:func:`build_stages`) and ``cell run-sim`` (one job end to
end on the simulated cell, submitted through the real Zenoh API as a MES would). The service's
shell (store + executor + Zenoh API + the start-up worker, :class:`CellService`) is
:mod:`cell.service.shell`, re-exported here; it imports none of this module's stage code, so
``cell serve`` answers on the bus before the stages are built. ``cell serve`` (the service with
the pendant next to it) is composed in :mod:`cell.commands.serve`: the shell does not import the
pendant."""

from __future__ import annotations

import dataclasses
import logging
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Callable

from cell.configs import Configs, load_files
from cell.errors import ConfigError
from cell.hardware import load_camera_config, load_driver_config
from cell.pipeline.pipeline import StageParts, build_hardware_cell, stage_parts
from cell.pipeline.robot import J519SimRobot, SimDriverRobot
from cell.pipeline.sim import SimCell
from cell.pipeline.stages import CellStages
from drivers.robot.limits import RobotLimits

from .client import CellClient
from .config import CellConfig
# the shell (store, bus, API, executor, start-up worker) lives in .shell, which imports none of
# the stages' code; re-exported here, where the callers of build_stages find it
from .shell import CellService, check_exposure, exposed_endpoints, free_tcp_endpoint  # noqa: F401
from .zconf import write_credentials

log = logging.getLogger("cell.service")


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
