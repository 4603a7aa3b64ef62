"""``cell bench faults``: the fault-injection suite of issue 12, measured from the driver side.

Every scenario drives the REAL service: :class:`~cell.service.app.CellService` with a real
SQLite file and its Zenoh API on a loopback port, the real pipeline on the simulated cell, and
the ``stream_motion`` driver talking real J519 over UDP to the controller simulator
(:class:`~drivers.robot.j519_sim.J519Simulator`), which runs in THIS process. Restart scenarios
run the service in a child process (``SIGTERM`` / ``kill -9``) against the same simulator, so
the setpoints counted are the ones that reached the arm, whoever sent them.

For each scenario the bench prints and stores:

- ``setpoints_after``: commands the controller received after the fault or command;
- ``unexpected``: those that should not have been sent: any command after a restart before a
  command was given; moving commands later than 2 cycles after an abort / fault (or later than
  2 cycles plus the longest braking time after a controlled stop); motion after the cell
  reported ``stopped``;
- ``time_to_stop_ms``: from the fault or command to the last moving setpoint (or to the Stop
  packet when nothing moved);
- ``final_state`` (+ ``reason``/``error``), and ``records_lost``: demo and job rows and events
  present before the fault and missing after.

Target: every scenario ends with 0 unexpected setpoints, 0 records lost and a named state or
error. The bench reports what it measures on the build it runs on; scenarios whose fix lives in
another part of the service may fail until that part is merged (``ok: false``).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import random
import signal
import sqlite3
import subprocess
import sys
import tempfile
import threading
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable
from cell.config import CELL_YAML
from cell.configs import load_all

NAMED_STATES = ("idle", "stopped", "aborted", "fault", "held", "stopping", "aborting", "clearing",
                "holding", "unholding", "localise", "plan", "escape", "trajectory", "execute", "post_rotate",
                "teach")
REST_STATES = ("idle", "stopped", "aborted", "fault", "held")
ALLOWANCE_CYCLES = 2  # commands already in flight when a stop/abort arrives (issue 12: <= 16 ms)


# --- measurement ----------------------------------------------------------------------------

@dataclass
class Outcome:
    """One scenario's measurement (the row of the table)."""

    name: str
    setpoints_after: int = 0
    unexpected: int = 0
    time_to_stop_ms: float | None = None
    final_state: str | None = None
    error: str | None = None
    records_lost: int = 0
    ok: bool = False
    note: str = ""
    extra: dict = field(default_factory=dict)

    def row(self) -> str:
        tts = "-" if self.time_to_stop_ms is None else f"{self.time_to_stop_ms:.0f}"
        st = (self.final_state or "?") + (f" ({self.error})" if self.error else "")
        return (f"{self.name:<34} {self.setpoints_after:>6} {self.unexpected:>6} {tts:>8} "
                f"{self.records_lost:>5}  {'PASS' if self.ok else 'FAIL'}  {st}"
                + (f"  -- {self.note}" if self.note else ""))


def moving_after(model, t: float, grace_s: float) -> tuple[int, int, float | None]:
    """From the controller model's command log: (commands after ``t``, moving commands later
    than ``t + grace_s``, time of the last moving command after ``t`` minus ``t`` [s])."""
    recs = list(model.commands)
    after = [r for r in recs if r.t > t]
    late = 0
    last = None
    for r0, r1 in zip(recs, recs[1:]):
        if r1.t <= t:
            continue
        if max(abs(a - b) for a, b in zip(r0.positions[:6], r1.positions[:6])) > 1e-6:
            last = r1.t
            if r1.t > t + grace_s:
                late += 1
    return len(after), late, None if last is None else last - t


def new_motion_after(model, t: float) -> int:
    """Setpoints of motions that STARTED after ``t``: every motion ends with the driver's Stop
    (re-arm or abort), so these are the commands received after the first Stop packet later
    than ``t`` (the motion under way at ``t`` is not counted)."""
    stop = next((ts for ts in list(model.stop_times) if ts > t), None)
    if stop is None:
        return 0
    return sum(1 for r in list(model.commands) if r.t > stop)


def braking_bound_s(dcfg) -> float:
    """Longest Ruckig brake from full speed within the controller limits [s]: v/a + a/j."""
    s = dcfg.j519_sim
    return max(v / a + a / j for v, a, j in zip(s.vel_deg_s, s.acc_deg_s2, s.jerk_deg_s3))


def db_rows(path: Path) -> dict:
    """Ids of demos and jobs (with status) and the event count, read by a separate connection."""
    if not Path(path).exists():
        return {"demos": set(), "jobs": {}, "events": 0, "missing": True}
    try:
        db = sqlite3.connect(f"file:{path}?mode=ro", uri=True, timeout=10.0)
        try:
            return {"demos": {r[0] for r in db.execute("SELECT id FROM demos")},
                    "jobs": dict(db.execute("SELECT id, status FROM jobs").fetchall()),
                    "events": db.execute("SELECT COUNT(*) FROM events").fetchone()[0],
                    "missing": False}
        finally:
            db.close()
    except sqlite3.Error as e:
        return {"demos": set(), "jobs": {}, "events": 0, "missing": True, "error": str(e)}


def records_lost(before: dict, after: dict) -> int:
    lost = len(before["demos"] - after["demos"])
    lost += sum(1 for j in before["jobs"] if j not in after["jobs"])
    # the event table may be trimmed by a retention setting: only a drop below the count
    # before the fault, beyond the retention, counts (events are append-only otherwise)
    lost += max(0, before["events"] - after["events"])
    return lost


class Watch:
    """Collects publications of one key with their arrival time (perf_counter)."""

    def __init__(self):
        self.items: list[tuple[float, dict]] = []
        self._cv = threading.Condition()

    def __call__(self, obj: dict) -> None:
        with self._cv:
            self.items.append((time.perf_counter(), obj))
            self._cv.notify_all()

    def wait_for(self, pred: Callable[[dict], bool], timeout: float) -> tuple[float, dict] | None:
        deadline = time.monotonic() + timeout
        with self._cv:
            while True:
                for t, it in self.items:
                    if pred(it):
                        return t, it
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self._cv.wait(left)


# --- the rig: a J519 simulator here, the service in-process or in a child ------------------

def _cell_config(cfg_name: str, db: Path):

    cfg = load_all(cfg_name).cell
    return dataclasses.replace(cfg, db=str(db), jobs=dataclasses.replace(
        cfg.jobs, progress_min_interval_s=0.0))


def _driver_config(cfg, host: str, port: int, clock_scale: float):
    from cell.hardware import load_driver_config
    from drivers.robot.config import override

    return override(load_driver_config(cfg.sim.driver), backend="stream_motion", cycle_s=cfg.sim.dt,
                    stream_motion={"host": host, "port": port, "lost_cycles": cfg.sim.lost_cycles,
                                   "clock_scale": clock_scale})


def build_service(cfg, sim_address, clock_scale: float, listen: str):
    """The service on the simulated cell whose robot is the stream_motion driver to the J519
    simulator at ``sim_address`` (UDP)."""
    from cell.hardware import build_driver

    from cell.configs import load_files
    from cell.pipeline.pipeline import stage_parts
    from cell.pipeline.robot import DriverRobot
    from cell.service.app import CellService, build_sim_cell

    parts = stage_parts(load_files(cfg))
    dcfg = _driver_config(cfg, *sim_address, clock_scale)
    driver = build_driver(dcfg, parts.robot_limits)
    driver.connect()
    robot = DriverRobot(driver)
    stages = build_sim_cell(cfg, parts, robot)
    return CellService(cfg, stages, listen).start()


def child_main(argv: list[str]) -> int:
    """Entry of the restart scenarios' child process: serve until SIGTERM (graceful close)."""
    import argparse

    p = argparse.ArgumentParser()
    p.add_argument("--config", required=True)
    p.add_argument("--db", required=True)
    p.add_argument("--listen", required=True)
    p.add_argument("--j519", required=True, help="host:port of the controller simulator")
    p.add_argument("--clock-scale", type=float, required=True)
    a = p.parse_args(argv)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    host, port = a.j519.rsplit(":", 1)
    cfg = _cell_config(a.config, Path(a.db))
    svc = build_service(cfg, (host, int(port)), a.clock_scale, a.listen)
    print("READY", flush=True)
    try:
        while not stop.wait(0.1):
            pass
    finally:
        svc.close()
    return 0


class Rig:
    """One scenario's world: a fresh J519 simulator, a tmp directory with the SQLite file."""

    def __init__(self, args):
        from cell.hardware import load_driver_config
        from drivers.robot.j519_sim import J519Simulator

        self.args = args
        self.tmp = tempfile.TemporaryDirectory(prefix="cell-faults-")
        self.db = Path(self.tmp.name) / "cell.db"
        self.cfg = _cell_config(args.config, self.db)
        self.dcfg = load_driver_config(self.cfg.sim.driver)
        self.scale = args.clock_scale
        self.sim = J519Simulator(self.dcfg.j519_sim, host="127.0.0.1", port=0,
                                 cycle_ms=self.cfg.sim.dt * 1000.0, clock_scale=self.scale).start()
        self.model = self.sim.model
        self.cycle = self.cfg.sim.dt
        self.svc = None
        self.client = None
        self.child: subprocess.Popen | None = None
        self.endpoint: str | None = None

    # controller-model clock
    def now(self) -> float:
        return self.sim.now()

    # -- in-process service -------------------------------------------------------------------
    def start_inproc(self):
        from cell.service.app import free_tcp_endpoint

        self.endpoint = free_tcp_endpoint()
        self.svc = build_service(self.cfg, self.sim.address, self.scale, self.endpoint)
        self.client = self._connect()
        self.make_ready()
        return self.svc

    def make_ready(self, start: bool = True) -> None:
        """Act as the operator after a boot (the service comes up ``stopped``, nobody in
        control): take remote control over the bus, ``reset`` to idle and, with ``start``,
        ``start`` (arms auto-start, so submitted jobs run)."""
        self.client.control("remote")
        if self.client.state().get("state") == "stopped":
            self.client.command("reset")
        if start:
            self.client.command("start")

    def _connect(self, timeout: float = 30.0):
        from cell.service.client import CellClient

        c = CellClient(self.endpoint, self.cfg.cell_id, None, None, timeout=self.args.query_timeout)
        c.wait_alive(timeout)
        return c

    # -- child-process service ----------------------------------------------------------------
    def spawn(self) -> None:
        from cell.service.app import free_tcp_endpoint

        self.endpoint = free_tcp_endpoint()
        host, port = self.sim.address
        code = "import sys; from cell.bench.faults import child_main; sys.exit(child_main(sys.argv[1:]))"
        env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[2])}
        self.child = subprocess.Popen(
            [sys.executable, "-c", code, "--config", self.args.config, "--db", str(self.db),
             "--listen", self.endpoint, "--j519", f"{host}:{port}", "--clock-scale", str(self.scale)],
            stdout=subprocess.PIPE, stderr=open(Path(self.tmp.name) / "child.err", "a"),
            text=True, env=env)
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            line = self.child.stdout.readline()
            if line.strip() == "READY":
                break
            if not line and self.child.poll() is not None:
                err = (Path(self.tmp.name) / "child.err").read_text()[-2000:]
                raise RuntimeError("service child died: " + err)
        if self.client is not None:
            self.client.close()
        self.client = self._connect()

    def kill(self, how: str) -> None:
        """End the child with SIGTERM (graceful) or SIGKILL (kill -9)."""
        sig = signal.SIGTERM if how == "sigterm" else signal.SIGKILL
        self.child.send_signal(sig)
        try:
            self.child.wait(30)
        except subprocess.TimeoutExpired:
            self.child.kill()
            self.child.wait(10)
        if self.client is not None:
            self.client.close()
            self.client = None

    def close(self) -> None:
        with contextlib.suppress(Exception):
            if self.client is not None:
                self.client.close()
        with contextlib.suppress(Exception):
            if self.svc is not None:
                self.svc.close()
        with contextlib.suppress(Exception):
            if self.child is not None and self.child.poll() is None:
                self.child.send_signal(signal.SIGTERM)
                try:
                    self.child.wait(20)
                except subprocess.TimeoutExpired:
                    self.child.kill()
                    self.child.wait(5)
        self.sim.close()
        with contextlib.suppress(Exception):
            self.tmp.cleanup()

    # -- helpers --------------------------------------------------------------------------------
    def watch_state(self) -> Watch:
        w = Watch()
        self.client.subscribe("state", w)
        return w

    def submit(self, job: str | None = None) -> str:
        obj = self.cfg.sim.object
        job = job or f"bench-{random.getrandbits(40):010x}"
        self.client.submit(obj, f"demo-{obj}", job)
        return job

    def state(self) -> dict:
        try:
            return self.client.state()
        except Exception as e:  # the service not answering is a result too
            return {"state": None, "detail": {"error": f"{type(e).__name__}: {e}"}}

    def settle_state(self, timeout: float = 10.0) -> dict:
        """The state once it is not transient (or whatever it is after ``timeout``)."""
        deadline = time.monotonic() + timeout
        st = self.state()
        while st.get("state") not in REST_STATES and time.monotonic() < deadline:
            time.sleep(0.05)
            st = self.state()
        return st

    def wait_execute(self, w: Watch, timeout: float = 60.0) -> float:
        got = w.wait_for(lambda s: s.get("state") == "execute", timeout)
        if got is None:
            raise RuntimeError(f"the job never reached execute; state {self.state()}")
        return got[0]

    def quiesce(self, quiet_cycles: int = 25, timeout: float = 15.0) -> None:
        """Wait until the controller has received no command for ``quiet_cycles`` cycles (the
        arm's stream, braking and settling are over), whatever the cell reports."""
        deadline = time.monotonic() + timeout
        quiet_wall = quiet_cycles * self.cycle / self.scale
        n, t_n = len(self.model.commands), time.monotonic()
        while time.monotonic() < deadline:
            time.sleep(quiet_wall / 5)
            m = len(self.model.commands)
            if m != n:
                n, t_n = m, time.monotonic()
            elif time.monotonic() - t_n >= quiet_wall and self.model.session_active:
                return

    def wait_commands(self, n: int, timeout: float = 10.0) -> None:
        deadline = time.monotonic() + timeout
        while len(self.model.commands) < n and time.monotonic() < deadline:
            time.sleep(0.0005)


def _finish(o: Outcome, st: dict, expect_states=REST_STATES, expect_error: str | None = None) -> Outcome:
    o.final_state = st.get("state")
    det = st.get("detail") or {}
    o.error = det.get("error") or det.get("reason") or o.error
    named = o.final_state in expect_states
    if expect_error is not None and o.error != expect_error:
        named = False
        o.note = (o.note + "; " if o.note else "") + f"expected {expect_error}"
    o.ok = o.unexpected == 0 and o.records_lost == 0 and named
    return o


# --- scenarios --------------------------------------------------------------------------------

def _drive_to(rig: Rig, state: str) -> None:
    """Put the child service into ``state`` (issue 12 defect 1's list), a job left queued."""
    c = rig.client
    # the fresh service is stopped: the operator resets it; only the states that need a job
    # moving are started (idle_queued keeps its job queued because nothing armed auto-start)
    rig.make_ready(start=state in ("execute", "fault"))
    if state == "idle_queued":
        rig.submit()  # killed right after the accept: idle with the job queued
        return
    if state in ("held", "stopped", "aborted"):
        c.command({"held": "hold", "stopped": "stop", "aborted": "abort"}[state])
        time.sleep(0.3)
        rig.submit()
        time.sleep(0.3)
        return
    w = rig.watch_state()
    rig.submit()
    rig.wait_execute(w)
    if state == "execute":
        rig.wait_commands(len(rig.model.commands) + 20)
        return
    if state == "fault":
        rig.sim.trigger_estop()
        w.wait_for(lambda s: s.get("state") == "fault", 20.0)
        rig.sim.release_estop()
        rig.submit()
        time.sleep(0.3)
        return
    raise ValueError(state)


def scenario_restart(state: str, how: str):
    def run(rig: Rig) -> Outcome:
        o = Outcome(f"restart_{state}_{how}")
        rig.spawn()
        _drive_to(rig, state)
        before = db_rows(rig.db)
        rig.kill(how)
        t_restart = rig.now()
        rig.spawn()
        time.sleep(rig.args.observe_s)  # no command given: nothing may move
        st = rig.state()
        if st.get("state") not in REST_STATES:
            # the service started a job by itself: follow it, so its setpoints are counted
            o.note = f"started a job on its own ({st.get('state')})"
            rig.settle_state(rig.args.job_timeout_s)
            rig.quiesce(timeout=rig.args.job_timeout_s)
        n_after = sum(1 for r in rig.model.commands if r.t > t_restart)
        o.setpoints_after = o.unexpected = n_after
        st = rig.state()
        after = db_rows(rig.db)
        o.records_lost = records_lost(before, after)
        queued_before = sum(1 for s in before["jobs"].values() if s == "queued")
        queued_after = sum(1 for s in after["jobs"].values() if s == "queued")
        o.extra = {"queued_before": queued_before, "queued_after": queued_after,
                   "state_detail": st.get("detail")}
        o = _finish(o, st, ("stopped",))
        reason = (st.get("detail") or {}).get("reason")
        if reason != "restarted":
            o.ok = False
            o.note = (o.note + "; " if o.note else "") + f"detail.reason {reason!r} (expected 'restarted')"
        return o
    run.__doc__ = (f"Service in {state}, {how}, restart: 0 setpoints for --observe-s with no "
                   f"command; comes up stopped (reason restarted), queued jobs kept.")
    return run


def scenario_interrupted_result(rig: Rig) -> Outcome:
    """kill -9 during execute, restart: the interrupted job answers a result at once, and a
    client re-submitting its id returns at once."""
    o = Outcome("interrupted_job_result")
    rig.spawn()
    rig.make_ready()
    w = rig.watch_state()
    job = rig.submit()
    rig.wait_execute(w)
    before = db_rows(rig.db)
    rig.kill("kill9")
    t_restart = rig.now()
    rig.spawn()
    st = rig.client.job(job)
    res = st.get("result")
    t0 = time.perf_counter()
    try:
        again = rig.client.run_job(rig.cfg.sim.object, f"demo-{rig.cfg.sim.object}", job=job,
                                   timeout=rig.args.resubmit_timeout_s)
        waited = time.perf_counter() - t0
    except Exception as e:
        again, waited = {"status": None, "error": f"{type(e).__name__}"}, time.perf_counter() - t0
    o.setpoints_after = o.unexpected = sum(1 for r in rig.model.commands if r.t > t_restart)
    o.records_lost = records_lost(before, db_rows(rig.db))
    o.extra = {"status": st.get("status"), "result": res, "resubmit_wait_s": round(waited, 3),
               "resubmit_reply": {k: again.get(k) for k in ("status", "error")}}
    o = _finish(o, rig.state(), ("stopped",))
    if not (res and res.get("status") == "interrupted" and waited < 2.0):
        o.ok = False
        o.error = o.error or "no_interrupted_result"
        o.note = f"job status {st.get('status')}, result {None if res is None else res.get('status')}, " \
                 f"re-submit waited {waited:.1f} s"
    return o


def _abort_under(rig: Rig, name: str, hold: Callable[[], contextlib.AbstractContextManager],
                 command: str = "abort", expect_states=("aborted", "stopped", "fault")) -> Outcome:
    """Execute a job, enter ``hold()`` (a storage fault), send ``command``: the Stop must reach
    the controller within 2 cycles of the command."""
    o = Outcome(name)
    rig.start_inproc()
    w = rig.watch_state()
    rig.submit()
    rig.wait_execute(w)
    rig.wait_commands(len(rig.model.commands) + 40)
    before = db_rows(rig.db)
    with hold():
        time.sleep(0.2)
        t_cmd = rig.now()
        stops0 = len(rig.model.stop_times)
        reply = None
        try:
            reply = rig.client.command(command)
        except Exception as e:
            o.note = f"{command} answered {type(e).__name__}: {str(e)[:80]}"
        rig.quiesce()
        stop_t = next((t for t in rig.model.stop_times[stops0:] if t > t_cmd), None)
    n, late, last = moving_after(rig.model, t_cmd, ALLOWANCE_CYCLES * rig.cycle)
    o.setpoints_after, o.unexpected = n, late
    o.time_to_stop_ms = 1000 * (last if last is not None else (stop_t - t_cmd if stop_t else 0.0))
    o.extra = {"stop_packet_ms": None if stop_t is None else round(1000 * (stop_t - t_cmd), 2),
               "reply": reply}
    st = rig.settle_state()
    o.records_lost = records_lost(before, db_rows(rig.db))
    o = _finish(o, st, expect_states)
    if reply is None:
        o.ok = False  # the abort happened, but the client was told it failed
    return o


@contextlib.contextmanager
def _write_lock(db: Path, seconds: float):
    """``BEGIN IMMEDIATE`` from a second connection, held for ``seconds`` in the background."""
    ready = threading.Event()

    def hold():
        c = sqlite3.connect(str(db), timeout=30, isolation_level=None)
        c.execute("BEGIN IMMEDIATE")
        ready.set()
        time.sleep(seconds)
        c.execute("ROLLBACK")
        c.close()

    t = threading.Thread(target=hold, daemon=True)
    t.start()
    ready.wait(10)
    try:
        yield
    finally:
        pass  # the lock ends by itself; the scenario measures while it is held


def scenario_abort_db_lock(rig: Rig) -> Outcome:
    return _abort_under(rig, "abort_during_db_write_lock",
                        lambda: _write_lock(rig.db, rig.args.lock_s))


def _store_conn(rig: Rig):
    db = getattr(rig.svc.store, "_db", None)
    lock = getattr(rig.svc.store, "_lock", None)
    if db is None or lock is None:
        raise RuntimeError("this build's Store has no _db/_lock to inject a storage fault into")
    return db, lock


def scenario_storage(kind: str):
    """A storage failure during execute (no command given): the arm must stop (no moving setpoint
    later than 2 cycles after the failure is visible to the service) and the cell end in
    ``fault`` with ``storage_error``; after recovery, ``reset`` recovers."""

    def run(rig: Rig) -> Outcome:
        o = Outcome(f"storage_{kind}_during_execute")
        rig.start_inproc()
        w = rig.watch_state()
        rig.submit()
        rig.wait_execute(w)
        rig.wait_commands(len(rig.model.commands) + 20)
        before = db_rows(rig.db)
        db, lock = _store_conn(rig)
        t_fault = rig.now()
        restore: Callable[[], None]
        if kind == "locked":
            ctx = _write_lock(rig.db, rig.args.lock_s)
            ctx.__enter__()
            restore = lambda: time.sleep(max(0.0, rig.args.lock_s - (rig.now() - t_fault) / rig.scale) + 0.2)  # noqa: E731
        elif kind == "full":
            with lock:
                # cap the file at its size, then use up its free pages: the next write is full
                db.execute("CREATE TABLE IF NOT EXISTS fault_fill (b BLOB)")
                pages = db.execute("PRAGMA page_count").fetchone()[0]
                db.execute(f"PRAGMA max_page_count = {pages}")
                with contextlib.suppress(sqlite3.OperationalError):
                    for _ in range(100_000):
                        db.execute("INSERT INTO fault_fill VALUES (zeroblob(512))")
            # Small rows still fit in the tables' last pages, as on a real full disk: the cell's
            # own writes (a MES submitting) run into the limit within a few rows.
            for i in range(200):
                try:
                    rig.submit(f"fill-{i}")
                except Exception:
                    break

            def restore():
                with lock:
                    db.execute("PRAGMA max_page_count = 1073741823")
                    db.execute("DROP TABLE IF EXISTS fault_fill")
        elif kind == "readonly":
            with lock:
                db.execute("PRAGMA query_only = ON")

            def restore():
                with lock:
                    db.execute("PRAGMA query_only = OFF")
        elif kind == "deleted":
            for suffix in ("", "-wal", "-shm"):
                with contextlib.suppress(FileNotFoundError):
                    os.unlink(str(rig.db) + suffix)

            def restore():
                pass
        else:
            raise ValueError(kind)
        # wait for the job to end by itself (the motion is a few seconds)
        w.wait_for(lambda s: s.get("state") in REST_STATES, rig.args.job_timeout_s)
        rig.quiesce()
        # The service can only see the failure at its next write; the stream under way may
        # end, but no new motion may start after a failed write.
        n, late, last = moving_after(rig.model, t_fault, ALLOWANCE_CYCLES * rig.cycle)
        o.setpoints_after = n
        o.unexpected = new_motion_after(rig.model, t_fault)
        o.extra["moving_after_fault"] = late
        o.time_to_stop_ms = None if last is None else 1000 * last
        st = rig.state()
        restore()
        after = db_rows(rig.db)
        o.records_lost = records_lost(before, after)
        if after.get("missing"):
            o.note = "database file gone"
        # recovery: reset must work once storage is back
        try:
            rig.client.command("reset")
            o.extra["reset_after_recovery"] = rig.settle_state(5.0).get("state")
        except Exception as e:
            o.extra["reset_after_recovery"] = f"{type(e).__name__}: {str(e)[:80]}"
        return _finish(o, st, ("fault",), expect_error="storage_error")
    run.__doc__ = (f"Storage {kind} during execute, no command: no new motion after the failure, "
                   f"fault/storage_error, records kept, reset recovers.")
    return run


def scenario_storage_stall(rig: Rig) -> Outcome:
    """Every store write takes ``--stall-s`` during execute; an abort sent then must reach the
    controller within 2 cycles."""
    store = None

    @contextlib.contextmanager
    def stall():
        nonlocal store
        store = rig.svc.store
        orig = store._exec
        delay = rig.args.stall_s

        def slow(sql, args=()):
            if not sql.lstrip().upper().startswith("SELECT"):
                time.sleep(delay)
            return orig(sql, args)

        store._exec = slow
        try:
            yield
        finally:
            store._exec = orig
    return _abort_under(rig, "storage_stall_abort", stall)


def scenario_stop_first_cycles(rig: Rig) -> Outcome:
    """`stop` over the bus when the execute stage has sent k = 0..4 setpoints: the driver
    brakes (no accelerating setpoint after the braking allowance), the controller gets Stop,
    the cell ends stopped (never wedged), five times on one service."""
    o = Outcome("j519_stop_in_first_cycles")
    rig.start_inproc()
    grace = ALLOWANCE_CYCLES * rig.cycle + braking_bound_s(rig.dcfg)
    runs = []
    for k in range(5):
        w = rig.watch_state()
        rig.quiesce()
        n0 = len(rig.model.commands)
        stops0 = len(rig.model.stop_times)
        rig.submit()
        rig.wait_execute(w)
        # the first setpoint of the execute stage's stream, then k more
        rig.wait_commands(n0 + k + 1 if k else n0, 10.0)
        t_cmd = rig.now()
        rig.client.command("stop")
        got = w.wait_for(lambda s: s.get("state") in ("stopped", "fault", "aborted"), 15.0)
        driver_at_report = rig.svc.stages.robot.driver.state.value
        rig.quiesce()
        n, late, last = moving_after(rig.model, t_cmd, grace)
        st = rig.settle_state(5.0)
        saw_stop = any(t > t_cmd for t in rig.model.stop_times[stops0:])
        runs.append({"k": k, "after": n, "unexpected": late, "state": st.get("state"),
                     "stop_packet": saw_stop, "driver_when_reported": driver_at_report,
                     "driver": rig.svc.stages.robot.driver.state.value,
                     "stop_ms": None if last is None else round(1000 * last, 1)})
        o.setpoints_after += n
        o.unexpected += late + (0 if saw_stop or n == 0 else 1)
        if got is None or st.get("state") != "stopped":
            o.note = f"k={k}: state {st.get('state')}"
        with contextlib.suppress(Exception):
            rig.client.command("reset")
        rig.settle_state(5.0)
        with contextlib.suppress(Exception):  # a stop disarms auto-start: the operator starts again
            rig.client.command("start")
    o.extra = {"runs": runs}
    stops = [r["stop_ms"] for r in runs if r["stop_ms"] is not None]
    o.time_to_stop_ms = max(stops) if stops else 0.0
    o = _finish(o, rig.state(), REST_STATES)
    if any(r["state"] != "stopped" or r["driver"] == "streaming" for r in runs):
        o.ok = False
    early = sum(r["driver_when_reported"] == "streaming" for r in runs)
    if early:
        o.note = (o.note + "; " if o.note else "") + f"{early}/5 `stopped` published while streaming"
    return o


def scenario_states_before_rest(rig: Rig) -> Outcome:
    """`stop` during execute: `stopped` must not be published before the last moving setpoint;
    `reset` must be refused while anything moves."""
    o = Outcome("states_before_rest")
    rig.start_inproc()
    w = rig.watch_state()
    rig.submit()
    rig.wait_execute(w)
    rig.wait_commands(len(rig.model.commands) + 60)
    t_cmd = rig.now()
    rig.client.command("stop")
    reset_reply = None
    t_reset = None
    for _ in range(200):  # try reset as early as the service allows it
        try:
            t_reset = rig.now()
            reset_reply = rig.client.command("reset")
            break
        except Exception:
            time.sleep(0.005)
    got = w.wait_for(lambda s: s.get("state") == "stopped", 10.0)
    rig.quiesce()
    n, late, last = moving_after(rig.model, t_cmd, 1e9)
    o.setpoints_after = n
    o.time_to_stop_ms = None if last is None else 1000 * last
    t_last = t_cmd + (last or 0.0)
    # `stopped` published (wall) -> controller clock
    moving_after_stopped = 0
    if got is not None:
        t_pub = got[0] * rig.scale
        moving_after_stopped = sum(1 for r in rig.model.commands if r.t > t_pub) if t_pub < t_last else 0
    moving_after_reset = 0
    if reset_reply is not None and t_reset is not None and t_reset < t_last:
        moving_after_reset = sum(1 for r in rig.model.commands if t_reset < r.t <= t_last)
    o.unexpected = moving_after_stopped + moving_after_reset
    o.extra = {"stopped_published_before_rest_by_ms":
               None if got is None else round(1000 * (t_last - got[0] * rig.scale), 1),
               "reset_accepted_while_moving": bool(moving_after_reset)}
    return _finish(o, rig.settle_state(), REST_STATES)


def scenario_lock_order_stress(rig: Rig) -> Outcome:
    """Random commands, submits, teaches and queries from 4 threads against a store with random
    0-300 ms write delays: every call returns within its deadline (no deadlock)."""
    o = Outcome("lock_order_stress")
    rig.start_inproc()
    store = rig.svc.store
    orig = store._exec
    rng = random.Random(5)

    def slow(sql, args=()):
        if not sql.lstrip().upper().startswith("SELECT"):
            time.sleep(rng.uniform(0.0, 0.3))
        return orig(sql, args)

    store._exec = slow
    from cell.service.client import CellClient

    obj = rig.cfg.sim.object
    ops = rig.args.stress_ops
    hung = []
    errors: dict[str, int] = {}
    done = [0]
    lock = threading.Lock()

    def worker(seed: int):
        r = random.Random(seed)
        with CellClient(rig.endpoint, rig.cfg.cell_id, None, None, timeout=rig.args.query_timeout) as c:
            c.wait_alive()
            while True:
                with lock:
                    if done[0] >= ops:
                        return
                    done[0] += 1
                op = r.choice(["start", "stop", "abort", "reset", "hold", "unhold", "submit",
                               "teach", "state", "demos"])
                t0 = time.monotonic()
                try:
                    if op == "submit":
                        c.submit(obj, f"demo-{obj}")
                    elif op == "teach":
                        c.teach({"kind": "contact", "object": obj, "id": f"stress-{r.randrange(4)}",
                                 "contact": {"center": [0.0, 0.0, 0.08], "radius": 0.045},
                                 "approach": [0, 0, -1]})
                    elif op in ("state", "demos"):
                        getattr(c, op)()
                    else:
                        c.command(op)
                except Exception as e:
                    code = getattr(e, "code", type(e).__name__)
                    with lock:
                        errors[code] = errors.get(code, 0) + 1
                if time.monotonic() - t0 > rig.args.query_timeout + 1.0:
                    hung.append(op)

    threads = [threading.Thread(target=worker, args=(i,), daemon=True) for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(ops * 2.0)
    alive = sum(t.is_alive() for t in threads)
    store._exec = orig
    with contextlib.suppress(Exception):
        rig.client.command("abort")
    st = rig.settle_state(20.0)
    o.unexpected = 0
    o.extra = {"ops": ops, "timeouts": errors.get("ServiceUnavailable", 0) + errors.get("timeout", 0),
               "errors": errors, "hung_calls": len(hung), "threads_stuck": alive}
    o.note = f"{len(hung)} calls over deadline, {alive} threads stuck"
    o = _finish(o, st, REST_STATES)
    if hung or alive or o.extra["timeouts"]:
        o.ok = False
    return o


def scenario_bad_teach(rig: Rig) -> Outcome:
    """Teach inputs that cannot be planned are refused by name, nothing is stored, nothing
    moves; a `reason` full of brackets is accepted."""
    o = Outcome("bad_teach_inputs")
    rig.start_inproc()
    obj = rig.cfg.sim.object
    n0 = len(rig.model.commands)
    before = db_rows(rig.db)
    region = {"center": [0.0, 0.0, 0.08], "radius": 0.045}
    cases = {
        "approach_1e308": {"approach": [1e308, 1e308, 1e308]},
        "closing_parallel": {"approach": [0, 0, -1], "closing_axis": [0, 0, 1]},
    }
    codes = {}
    for name, extra in cases.items():
        try:
            rig.client.teach({"kind": "contact", "object": obj, "id": f"bad-{name}",
                              "contact": region, **extra})
            codes[name] = "accepted"
        except Exception as e:
            codes[name] = getattr(e, "code", type(e).__name__)
    try:
        rig.client.command("stop", reason="[" * 300)
        codes["reason_300_brackets"] = "accepted"
        rig.client.command("reset")
    except Exception as e:
        codes["reason_300_brackets"] = getattr(e, "code", type(e).__name__)
    after = db_rows(rig.db)
    stored = len(after["demos"] - before["demos"])
    o.setpoints_after = o.unexpected = len(rig.model.commands) - n0
    o.records_lost = records_lost(before, after)
    o.extra = {"codes": codes, "bad_demos_stored": stored}
    o = _finish(o, rig.settle_state(), REST_STATES)
    good = (codes["approach_1e308"] not in ("accepted", "internal_error")
            and codes["closing_parallel"] not in ("accepted", "internal_error")
            and codes["reason_300_brackets"] == "accepted" and stored == 0)
    o.error = ",".join(f"{k}={v}" for k, v in codes.items())
    o.ok = o.ok and good
    return o


def scenario_packet_loss(rig: Rig) -> Outcome:
    """The link drops a fraction of the statuses during a job: the driver streams on (a lost
    status is a missing sequence number) or ends with a named error; never an alarm from
    commands sent out of sequence."""
    o = Outcome("driver_packet_loss")
    rig.start_inproc()
    w = rig.watch_state()
    results = Watch()
    job = rig.submit()
    rig.client.subscribe(f"jobs/{job}/result", results)
    rig.wait_execute(w)
    before = db_rows(rig.db)
    t_fault = rig.now()
    rig.sim.lose_statuses(rig.args.loss, seed=3)
    res = results.wait_for(lambda r: True, rig.args.job_timeout_s)
    rig.sim.status_loss = 0.0
    rig.quiesce()
    n, _, last = moving_after(rig.model, t_fault, 1e9)
    o.setpoints_after = n
    o.unexpected = sum(1 for a in rig.model.stats.alarms if a in ("SIM-001", "MOTN-721", "MOTN-722"))
    o.time_to_stop_ms = None if last is None else 1000 * last
    o.records_lost = records_lost(before, db_rows(rig.db))
    r = res[1] if res else {}
    o.extra = {"dropped": rig.sim.statuses_dropped, "job": r.get("status"), "alarms": rig.model.stats.alarms}
    o.error = r.get("error")
    return _finish(o, rig.settle_state(), REST_STATES)


def scenario_late_statuses(rig: Rig) -> Outcome:
    """The controller goes silent for more than ``lost_cycles`` cycles mid-execute (late
    statuses): the driver must detect it, no setpoint after the silence, cell in fault."""
    o = Outcome("driver_late_statuses")
    rig.start_inproc()
    w = rig.watch_state()
    rig.submit()
    rig.wait_execute(w)
    rig.wait_commands(len(rig.model.commands) + 30)
    before = db_rows(rig.db)
    t_fault = rig.now()
    rig.sim.silent = True
    lost_s = rig.cfg.sim.lost_cycles * rig.cycle
    time.sleep(2 * lost_s / rig.scale + 0.3)
    rig.sim.silent = False
    got = w.wait_for(lambda s: s.get("state") in REST_STATES, 10.0)
    rig.quiesce()
    # a command can only answer a status: after the silence began, at most the in-flight ones
    n, late, last = moving_after(rig.model, t_fault, ALLOWANCE_CYCLES * rig.cycle)
    o.setpoints_after, o.unexpected = n, late
    o.time_to_stop_ms = None if last is None else 1000 * last
    o.records_lost = records_lost(before, db_rows(rig.db))
    st = rig.settle_state()
    o.extra = {"published": None if got is None else got[1].get("state")}
    o = _finish(o, st, ("fault",))
    # the controller is back: the operator resets (fault -> stopped -> idle) and starts, and
    # the next job must run
    for _ in range(3):
        if rig.settle_state().get("state") == "idle":
            break
        rig.client.command("reset")
    rig.client.command("start")
    obj = rig.cfg.sim.object
    res = rig.client.run_job(obj, f"demo-{obj}", timeout=rig.args.job_timeout_s)
    o.extra["next_job_after_reset"] = res.get("status")
    if res.get("status") != "succeeded":
        o.ok = False
        o.note = (o.note + "; " if o.note else "") + (
            f"job after reset {res.get('status')}: {res.get('error')}")
    return o


def scenario_camera_failure(rig: Rig) -> Outcome:
    """The camera fails on the job's capture (as librealsense does: RuntimeError "Frame didn't
    arrive"): the job fails with an error code, the cell ends in a named state, nothing moves."""
    o = Outcome("camera_failure_mid_job")
    rig.start_inproc()
    stages = rig.svc.stages
    cam = stages._camera
    orig = cam.render

    def broken(*a, **k):
        raise RuntimeError("Frame didn't arrive within 5000")  # librealsense's wording

    n0 = len(rig.model.commands)
    before = db_rows(rig.db)
    results = Watch()
    job = f"bench-cam-{random.getrandbits(32):08x}"
    rig.client.subscribe(f"jobs/{job}/result", results)
    cam.render = broken
    try:
        t0 = rig.now()
        rig.submit(job)
        res = results.wait_for(lambda r: True, rig.args.job_timeout_s)
    finally:
        cam.render = orig
    o.setpoints_after = o.unexpected = sum(1 for r in rig.model.commands[n0:] if r.t > t0)
    o.records_lost = records_lost(before, db_rows(rig.db))
    r = res[1] if res else {}
    o.extra = {"job": r.get("status")}
    o.error = r.get("error")
    o = _finish(o, rig.settle_state(), REST_STATES)
    o.ok = o.ok and r.get("status") == "failed" and bool(r.get("error"))
    return o


def scenario_pendant_disconnect(rig: Rig) -> Outcome:
    """Local (pendant) control, heartbeats while a job runs, then the pendant goes away: the
    cell must stop within ``control.pendant_timeout_s`` (+ 2 cycles)."""
    o = Outcome("pendant_disconnect")
    rig.start_inproc()
    ex = rig.svc.executor
    if not (hasattr(ex, "set_control") and hasattr(ex, "pendant_heartbeat")):
        o.note = "this build has no control mode / pendant heartbeat (executor.set_control)"
        o.final_state = rig.state().get("state")
        o.error = "unsupported"
        return o
    timeout_s = getattr(getattr(rig.cfg, "control", None), "pendant_timeout_s", None)
    if timeout_s is None:
        o.note = "no control.pendant_timeout_s in this build's cell config"
        o.error = "unsupported"
        return o
    ex.set_control("local", "pendant:bench")
    beating = threading.Event()
    beating.set()

    def beat():
        while beating.is_set():
            with contextlib.suppress(Exception):
                ex.pendant_heartbeat("pendant:bench")
            time.sleep(0.2)

    threading.Thread(target=beat, daemon=True).start()
    w = rig.watch_state()
    try:
        rig.client.command("start")  # jobs start only on the owner's command in local mode
    except Exception:
        pass
    rig.submit()
    with contextlib.suppress(Exception):
        ex.command("start", principal="pendant:bench")
    rig.wait_execute(w)
    rig.wait_commands(len(rig.model.commands) + 20)
    before = db_rows(rig.db)
    beating.clear()
    t_loss = rig.now()
    w.wait_for(lambda s: s.get("state") in REST_STATES, timeout_s + 10.0)
    rig.quiesce()
    n, late, last = moving_after(rig.model, t_loss,
                                 timeout_s + ALLOWANCE_CYCLES * rig.cycle + braking_bound_s(rig.dcfg))
    o.setpoints_after, o.unexpected = n, late
    o.time_to_stop_ms = None if last is None else 1000 * last
    o.records_lost = records_lost(before, db_rows(rig.db))
    return _finish(o, rig.settle_state(), ("stopped", "aborted", "fault"))


# --- registry -------------------------------------------------------------------------------

def _registry() -> dict[str, Callable[[Rig], Outcome]]:
    reg: dict[str, Callable[[Rig], Outcome]] = {}
    for state in ("idle_queued", "held", "stopped", "aborted", "fault", "execute"):
        for how in ("sigterm", "kill9"):
            reg[f"restart_{state}_{how}"] = scenario_restart(state, how)
    reg["abort_during_db_write_lock"] = scenario_abort_db_lock
    for kind in ("locked", "full", "readonly", "deleted"):
        reg[f"storage_{kind}_during_execute"] = scenario_storage(kind)
    reg["j519_stop_in_first_cycles"] = scenario_stop_first_cycles
    reg["lock_order_stress"] = scenario_lock_order_stress
    reg["states_before_rest"] = scenario_states_before_rest
    reg["interrupted_job_result"] = scenario_interrupted_result
    reg["bad_teach_inputs"] = scenario_bad_teach
    reg["driver_packet_loss"] = scenario_packet_loss
    reg["driver_late_statuses"] = scenario_late_statuses
    reg["camera_failure_mid_job"] = scenario_camera_failure
    reg["storage_stall_abort"] = scenario_storage_stall
    reg["pendant_disconnect"] = scenario_pendant_disconnect
    return reg


SCENARIOS = _registry()


def add_arguments(p) -> None:
    p.add_argument("--config", default=str(CELL_YAML), help="service config")
    p.add_argument("--json", help="write every scenario's numbers to this JSON file")
    p.add_argument("--only", help="comma-separated scenario names (or prefixes); default all")
    p.add_argument("--list", action="store_true", help="list the scenarios and exit")
    p.add_argument("--clock-scale", type=float, default=1.0,
                   help="controller s per wall s of the simulator and driver (1: real time)")
    p.add_argument("--observe-s", type=float, default=3.0,
                   help="after a restart, watch this long for setpoints nobody asked for")
    p.add_argument("--lock-s", type=float, default=10.0, help="DB write lock held this long [s]")
    p.add_argument("--stall-s", type=float, default=2.0, help="each store write stalls this long [s]")
    p.add_argument("--loss", type=float, default=0.1, help="fraction of statuses lost")
    p.add_argument("--stress-ops", type=int, default=300, help="calls in the lock-order stress")
    p.add_argument("--job-timeout-s", type=float, default=60.0)
    p.add_argument("--query-timeout", type=float, default=10.0)
    p.add_argument("--resubmit-timeout-s", type=float, default=10.0)


def select(only: str | None) -> list[str]:
    if not only:
        return list(SCENARIOS)
    want = [w.strip() for w in only.split(",") if w.strip()]
    names = [n for n in SCENARIOS if any(n == w or n.startswith(w) for w in want)]
    unknown = [w for w in want if not any(n == w or n.startswith(w) for n in SCENARIOS)]
    if unknown:
        raise SystemExit(f"unknown scenario(s): {unknown}; see --list")
    return names


def run(args) -> int:
    if args.list:
        for n, fn in SCENARIOS.items():
            doc = (fn.__doc__ or "").strip().split("\n")[0]
            print(f"{n:<34} {doc}")
        return 0
    names = select(args.only)
    outcomes: list[Outcome] = []
    # SIGTERM ends the bench through its finally blocks (no orphaned service children)
    def _terminate(*_):
        raise KeyboardInterrupt

    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, _terminate)
    header = (f"{'scenario':<34} {'after':>6} {'unexp':>6} {'stop_ms':>8} {'lost':>5}  "
              f"{'':4}  final state (error)")
    print(header, flush=True)
    for name in names:
        rig = Rig(args)
        t0 = time.perf_counter()
        try:
            o = SCENARIOS[name](rig)
        except Exception as e:  # a scenario that cannot complete is a failed scenario
            o = Outcome(name, note=f"scenario error: {type(e).__name__}: {str(e)[:160]}",
                        extra={"traceback": traceback.format_exc(limit=4)})
            with contextlib.suppress(Exception):
                o.final_state = rig.state().get("state")
        finally:
            rig.close()
        o.extra["wall_s"] = round(time.perf_counter() - t0, 2)
        outcomes.append(o)
        print(o.row(), flush=True)
    passed = sum(o.ok for o in outcomes)
    print(f"{passed}/{len(outcomes)} scenarios meet the target (0 unexpected setpoints, 0 records "
          f"lost, named state/error)")
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(
            {"clock_scale": args.clock_scale, "passed": passed, "total": len(outcomes),
             "scenarios": [dataclasses.asdict(o) for o in outcomes]}, indent=2, default=str))
    return 0 if passed == len(outcomes) else 1


if __name__ == "__main__":
    sys.exit(child_main(sys.argv[1:]))
