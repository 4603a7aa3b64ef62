"""The service's start-up order (issue 14, docs/service.md "Start-up"): the bus, the liveliness
token and the state come up before the stages; until they are ready the cell refuses by name
what needs them and still serves stop/abort; a start-up failure is a visible fault.

Real Zenoh sessions on loopback, a real SQLite file; the start-up worker builds the real
simulated cell (built once per module, handed over when the test lets the worker go on)."""

from __future__ import annotations

import subprocess
import sys
import threading

import pytest

from cell.config import CELL_YAML
from cell.errors import ConfigError
from cell.service.client import CellClient
from cell.service.errors import RemoteError, StartupFailed
from cell.service.schemas import default_schemas
from cell.service.shell import CellService, free_tcp_endpoint
from service_helpers import Recorder, make_config

WAIT_S = 60.0


def _refused(fn, code: str) -> RemoteError:
    with pytest.raises(RemoteError) as e:
        fn()
    assert e.value.code == code, (e.value.code, e.value.message)
    return e.value


def test_bus_and_state_before_the_stages_then_ready(tmp_path):
    """Token and a state answer while the worker is held; reset, start, submit, teach and
    preview are refused with ``starting``; abort is served and reaches the halt; after the worker
    finishes the state says ready and a job runs through the same service."""
    from cell.service.app import build_stages

    cfg = make_config(tmp_path)
    go, entered = threading.Event(), threading.Event()

    def held_build():
        entered.set()
        assert go.wait(WAIT_S)
        return build_stages(cfg, sim=True)

    schemas = default_schemas()
    svc = CellService(cfg, None, free_tcp_endpoint(), build=held_build).start()
    try:
        with CellClient(svc.endpoint, cfg.cell_id, timeout=10.0) as c:
            c.wait_alive(10.0)
            assert entered.wait(10.0)
            st = c.state()
            schemas.validate("state", st)
            assert st["state"] == "stopped" and st["detail"]["reason"] == "restarted"
            assert st["startup"] == {"state": "starting"}
            assert c.health()["startup"]["state"] == "starting"
            c.control("remote")  # the point of control needs no stages
            _refused(lambda: c.command("reset"), "starting")
            _refused(lambda: c.command("start"), "starting")
            _refused(lambda: c.submit(cfg.sim.object, f"demo-{cfg.sim.object}"), "starting")
            _refused(lambda: c.preview(f"demo-{cfg.sim.object}"), "starting")
            assert c.state()["state"] == "stopped"  # nothing refused changed the state
            # the stop path is served at once: abort reaches the executor's halt and settles
            before = svc.executor.last_halt
            assert c.command("abort")["state"] == "aborted"
            assert svc.executor.last_halt is not None and svc.executor.last_halt != before
            _refused(lambda: c.command("reset"), "starting")  # clearing needs the driver: refused too
            states = Recorder()
            c.subscribe("state", states)
            go.set()
            assert svc.wait_ready(WAIT_S)
            ready = states.wait_for(lambda s: s.get("trigger") == "ready", WAIT_S)
            assert ready["state"] == "aborted"
            st = c.state()
            schemas.validate("state", st)
            assert st["startup"]["state"] == "ready" and st["startup"]["elapsed_s"] > 0
            assert f"demo-{cfg.sim.object}" in {d["id"] for d in c.demos()}  # built-in demo stored
            assert c.command("reset")["state"] == "stopped"  # aborted -> clearing -> stopped
            assert c.command("reset")["state"] == "idle"
            assert c.command("start")["state"] == "idle"  # arms auto-start (nothing queued)
            res = c.run_job(cfg.sim.object, f"demo-{cfg.sim.object}", timeout=120.0)
            assert res["status"] == "succeeded", res
    finally:
        go.set()
        svc.close()


@pytest.mark.parametrize("error,raised,code", [
    (ConfigError("planner.yaml: unknown keys ['omegga']"), ConfigError, "config_error"),
    (RuntimeError("a bug in a stage's constructor"), StartupFailed, "startup_failed")])
def test_startup_failure_is_a_visible_fault(tmp_path, error, raised, code):
    """The worker's failure faults the cell with its own code (an unexpected exception:
    ``startup_failed``), is published and recorded, and what needs the stages is refused with
    ``startup_failed`` from then on."""
    cfg = make_config(tmp_path)
    go = threading.Event()

    def failing_build():
        assert go.wait(WAIT_S)
        raise error

    svc = CellService(cfg, None, free_tcp_endpoint(), build=failing_build).start()
    try:
        with CellClient(svc.endpoint, cfg.cell_id, timeout=10.0) as c:
            c.wait_alive(10.0)
            states, events = Recorder(), Recorder()
            c.subscribe("state", states)
            c.subscribe("events", events)
            assert c.state()["startup"]["state"] == "starting"
            go.set()
            with pytest.raises(raised):
                svc.wait_ready(WAIT_S)
            assert svc.startup_error.code == code
            fault = states.wait_for(lambda s: s["state"] == "fault", WAIT_S)
            assert fault["detail"]["error"] == code and "start-up failed" in fault["detail"]["message"]
            ev = events.wait_for(lambda e: e["kind"] == "fault", WAIT_S)
            assert ev["code"] == code
            st = c.state()
            default_schemas().validate("state", st)
            assert st["state"] == "fault" and st["startup"]["state"] == "failed" and st["startup"]["error"] == code
            e = _refused(lambda: c.command("reset"), "startup_failed")
            assert code in e.message
            _refused(lambda: c.submit(cfg.sim.object, f"demo-{cfg.sim.object}"), "startup_failed")
            assert c.health()["startup"]["error"] == code
        # the fault is on disk as well: a later boot reports it as the previous state
        rows = svc.store.load_cell_state()
        assert rows["state"] == "fault"
    finally:
        go.set()
        svc.close()


def test_the_stages_heap_is_frozen_when_ready_and_given_back_at_close(tmp_path):
    """Ready means the start-up's heap is out of the collector's reach (gc.freeze): the stages'
    own objects are in no generation, a full collection does not walk them, and close() gives
    them back (gc.unfreeze)."""
    import gc

    from cell.service.app import build_stages

    cfg = make_config(tmp_path)
    built = {}

    def build():
        built["stages"] = build_stages(cfg, sim=True)
        return built["stages"]

    gc.unfreeze()
    assert gc.get_freeze_count() == 0
    svc = CellService(cfg, None, free_tcp_endpoint(), build=build).start()
    try:
        assert svc.wait_ready(WAIT_S)
        frozen = gc.get_freeze_count()
        assert frozen > 10_000  # the stages alone are ~280 k tracked objects
        marker = built["stages"].__dict__
        assert not any(o is marker for o in gc.get_objects())
        with CellClient(svc.endpoint, cfg.cell_id, timeout=10.0) as c:
            assert c.state()["startup"]["state"] == "ready"
    finally:
        svc.close()
    assert gc.get_freeze_count() == 0
    assert any(o is marker for o in gc.get_objects())


def test_the_shell_imports_no_stage_code():
    """What ``cell serve`` runs before its bus serves (the CLI's parser, its own cell.yaml, the
    shell) imports neither the heavy libraries nor the planner: the cold start depends on it."""
    code = (
        "import sys, cell.cli; cell.cli.build_parser()\n"
        "from cell.configs import load_cell; load_cell(sys.argv[1])\n"
        "import cell.commands.serve, cell.service.shell\n"
        "heavy = ('numba', 'scipy', 'open3d', 'trimesh', 'cv2', 'ruckig', 'mujoco', 'cell.grasp.isf',\n"
        "         'cell.collision.minkowski', 'cell.pipeline.pipeline', 'cell.pipeline.sim')\n"
        "print(','.join(sorted(m for m in heavy if m in sys.modules)))\n")
    out = subprocess.run([sys.executable, "-c", code, str(CELL_YAML)], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "", f"imported before the bus serves: {out.stdout.strip()}"


def test_serve_exits_2_naming_a_startup_failure(tmp_path):
    """``cell serve --sim`` with a broken planner file: the bus comes up (the token is seen), the
    worker fails with ``config_error``, and the process ends with exit 2 and the error line."""
    import yaml

    cell = yaml.safe_load(CELL_YAML.read_text())
    bad = tmp_path / "planner.yaml"
    planner = yaml.safe_load((CELL_YAML.parent / cell["files"]["planner"]).read_text())
    planner["omegga"] = 1.0  # an unknown key: a config error of a file only the stages load
    bad.write_text(yaml.safe_dump(planner))
    for k, v in cell["files"].items():
        if k != "planner":
            cell["files"][k] = str((CELL_YAML.parent / v).resolve())
    cell["files"]["planner"] = str(bad)
    cfg_file = tmp_path / "cell.yaml"
    cfg_file.write_text(yaml.safe_dump(cell))
    listen = free_tcp_endpoint()
    proc = subprocess.Popen([sys.executable, "-m", "cell.cli", "serve", "--sim", "--config", str(cfg_file),
                             "--listen", listen, "--db", str(tmp_path / "c.db"), "--pendant-port", "0"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        with CellClient(listen, "cell1", timeout=5.0, retry_s=60.0) as c:
            c.wait_alive(60.0)
        out, _ = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 2, out
    assert "error: config_error:" in out and "omegga" in out, out
