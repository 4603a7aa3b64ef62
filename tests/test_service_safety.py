"""Issue 12 (core): the stop path, storage failures, supervision, hold, control mode, watchdog.

The simulated cell with its J519 controller model (real time, 8 ms cycles), a real SQLite file
and real Zenoh clients. Setpoints are counted on the controller model (``robot.model.commands``:
every command packet the controller received) - the driver side, not the executor's view.
"""

import dataclasses
import os
import sqlite3
import stat
import threading
import time

import pytest

from cell.service.errors import NotInControl, RemoteError, RobotMoving
from service_helpers import Recorder, connect, make_config, start_service

CYCLE_S = 0.008


def _wait(pred, timeout=30.0, what="condition", why=None):
    deadline = time.monotonic() + timeout
    while not pred():
        if time.monotonic() > deadline:
            raise AssertionError(f"{what} not reached within {timeout} s" + (f": {why()}" if why else ""))
        time.sleep(0.002)


@pytest.fixture
def cell(tmp_path, request):
    control = getattr(request, "param", {})
    cfg = make_config(tmp_path, time_scale=1.0)
    cfg = dataclasses.replace(cfg, store=dataclasses.replace(cfg.store, busy_timeout_s=0.5),
                              control=dataclasses.replace(cfg.control, **control))
    svc = start_service(cfg, principal="mes")
    c = connect(svc)
    yield svc, c
    c.close()
    svc.close()


def _to_execute(svc, c, job="j1"):
    c.submit("builtin_mug", "demo-builtin_mug", job=job)
    _wait(lambda: svc.executor.sm.state == "execute" and len(svc.stages.robot.model.commands) > 5,
          what="execute streaming")


def _spy(drv, name, log):
    orig = getattr(drv, name)

    def spy(*a, **kw):
        log.append((time.perf_counter(), name))
        return orig(*a, **kw)
    setattr(drv, name, spy)


def test_abort_reaches_the_driver_while_the_database_is_locked(cell, tmp_path):
    """Defect 2: BEGIN IMMEDIATE held by a second connection during execute (a hold's
    transition is blocked writing behind it) until every check under the lock is done (at most
    30 s); abort -> the driver's abort within 2 cycles of the command's arrival, at most 2 more
    setpoints. Storage then fails (locked beyond busy_timeout); after the lock is gone, reset
    recovers."""
    svc, c = cell
    ex, model = svc.executor, svc.stages.robot.model
    calls = []
    _spy(svc.stages.robot.driver, "abort", calls)
    _to_execute(svc, c)
    other = sqlite3.connect(svc.db_path, isolation_level=None, check_same_thread=False)
    other.execute("BEGIN IMMEDIATE")
    released = threading.Event()
    checked = threading.Event()  # the checks under the lock are done (a fixed 10 s wait before)

    def release():
        checked.wait(30.0)
        other.execute("ROLLBACK")
        released.set()
    threading.Thread(target=release, daemon=True).start()
    try:
        threading.Thread(target=lambda: ex.command("hold", "mes"), daemon=True).start()
        time.sleep(0.1)  # the hold's persistence now waits on the lock
        n0 = len(model.commands)
        t_arrival = time.perf_counter()
        ex.command("abort", "pendant:alice")
        assert calls and calls[0][0] - t_arrival <= 2 * CYCLE_S, f"driver abort after {1000 * (calls[0][0] - t_arrival):.1f} ms"
        _wait(lambda: svc.stages.at_rest(), 2, "arm at rest")
        assert len(model.commands) - n0 <= 2, f"{len(model.commands) - n0} setpoints after the abort"
        _wait(lambda: ex.sm.state == "aborted", 2, "aborted")
        _wait(lambda: not ex.health()["storage"]["ok"], 5, "storage failure seen")
        with pytest.raises(RemoteError) as e:  # storage still locked: reset refused by name ...
            c.command("reset")
        assert e.value.code == "storage_error"
        assert ex.sm.state == "aborted"  # ... and the cell stays where it was, arm at rest
    finally:
        checked.set()
        released.wait(15)
    assert c.command("reset")["state"] == "stopped"
    assert ex.health()["storage"] == {"ok": True, "error": None}
    assert c.command("reset")["state"] == "idle"
    assert c.job("j1")["result"]["status"] == "aborted"


def _break(kind, svc, db):
    """Make storage fail; returns the undo."""
    if kind == "locked":
        other = sqlite3.connect(db, isolation_level=None)
        other.execute("BEGIN IMMEDIATE")
        return lambda: (other.execute("ROLLBACK"), other.close())
    if kind == "full":
        st = svc.store
        with st._lock:  # SQLite's own limit: writes beyond it fail with SQLITE_FULL, as on a full disk
            n = st._db.execute("PRAGMA page_count").fetchone()[0]
            st._db.execute(f"PRAGMA max_page_count={n}")

        def undo():
            with st._lock:
                st._db.execute("PRAGMA max_page_count=1073741823")
        return undo
    if kind == "read_only":
        db.chmod(stat.S_IRUSR)
        return lambda: db.chmod(stat.S_IRUSR | stat.S_IWUSR)
    if kind == "deleted":
        moved = db.with_name("moved.db")
        os.rename(db, moved)
        return lambda: os.rename(moved, db)
    raise ValueError(kind)


@pytest.mark.parametrize("kind", ["locked", "full", "read_only", "deleted"])
def test_storage_failure_stops_the_arm_and_faults(cell, kind):
    """Defect 3: storage failing during execute -> the arm stops, fault with storage_error
    (published), the workers live on, what was written before is intact, reset recovers."""
    svc, c = cell
    ex, model = svc.executor, svc.stages.robot.model
    states = Recorder()
    c.subscribe("state", states)
    c.teach({"kind": "contact", "object": "builtin_mug", "id": "kept", "contact": {"center": [0, 0, 0.08],
             "radius": 0.045}, "approach": [0, 0, -1], "closing_axis": [0, 1, 0]})
    _to_execute(svc, c)
    time.sleep(0.4)  # well into the approach motion
    events_before = svc.store.count_events()
    undo = _break(kind, svc, svc.db_path)
    try:
        for i in range(200):  # writes until one fails (a full database still fits a few rows)
            try:
                c.submit("builtin_mug", "demo-builtin_mug", job=f"w{i}")
            except RemoteError as e:
                assert e.code == "storage_error", e
                break
        else:
            raise AssertionError("storage never failed")
        fault = states.wait_for(lambda s: s["state"] == "fault", 10)
        assert fault["detail"]["error"] == "storage_error"
        _wait(lambda: svc.stages.at_rest(), 2, "arm at rest")
        n = len(model.commands)
        time.sleep(0.3)
        assert len(model.commands) == n  # the arm stays stopped
        h = ex.health()
        assert not h["storage"]["ok"] and h["storage"]["error"]
        assert all(w["alive"] for w in h["workers"].values()), h["workers"]
        with pytest.raises(RemoteError) as e:  # queries still answer; the job is not lost
            c.query("cmd/start")
        assert e.value.code in ("invalid_state", "not_in_control")
    finally:
        undo()
    assert svc.store.count_events() >= events_before  # nothing written before was lost
    assert "kept" in {d["id"] for d in c.demos()}
    c.command("reset")
    _wait(lambda: ex.sm.state == "stopped", 10, "stopped after clearing",
          lambda: f"state {ex.sm.state}, detail {ex.sm.detail}, health {ex.health()}")
    assert ex.health()["storage"]["ok"]
    assert c.command("reset")["state"] == "idle"
    res = c.job("j1")
    assert res["status"] in ("aborted", "failed", "interrupted") and res["result"] is not None
    for i in range(200):  # the submissions of the loop above that were accepted stay queued
        try:
            c.cancel(f"w{i}")
        except RemoteError as e:
            assert e.code in ("unknown_job", "job_finished")
    ex.command("start", "mes")  # the owner re-arms auto-start
    out = c.run_job("builtin_mug", "kept", job="after", timeout=60)
    assert out["status"] == "succeeded", (out["error"], out["message"], out["timings"], list(out["stages"]))


@pytest.mark.filterwarnings("ignore::pytest.PytestUnhandledThreadExceptionWarning")  # the thread is killed on purpose
def test_a_lost_worker_faults_and_stops_and_reset_restarts_it(cell):
    """Supervision: the worker thread dies (an exception no handler catches) -> fault
    worker_lost, arm halted; health shows it; reset (clearing) restarts the worker."""
    svc, c = cell
    ex = svc.executor

    class Lost(BaseException):
        pass

    def dying(*a, **kw):
        raise Lost("the worker thread dies here")
    svc.stages.localise = dying  # instance attribute: the next job's localise kills the worker
    c.submit("builtin_mug", "demo-builtin_mug", job="dies")
    _wait(lambda: ex.sm.state == "fault", 10, "fault")
    assert ex.sm.detail["error"] == "worker_lost"
    assert ex.health()["workers"]["executor"]["alive"] is False
    del svc.stages.localise
    c.command("reset")
    _wait(lambda: ex.sm.state == "stopped", 10, "stopped")
    assert all(w["alive"] for w in ex.health()["workers"].values())
    assert c.job("dies")["result"]["status"] == "interrupted"
    c.command("reset")
    ex.command("start", "mes")
    assert c.run_job("builtin_mug", "demo-builtin_mug", job="lives", timeout=60)["status"] == "succeeded"


def test_stopped_only_at_rest_and_reset_refused_while_moving(cell):
    """Defect 6: stop during execute -> stopping while the arm decelerates; stopped is
    published only once the driver reports it at rest; reset is refused before."""
    svc, c = cell
    ex, model = svc.executor, svc.stages.robot.model
    seen = []
    ex.sm.add_listener(lambda tr: seen.append((tr.target, svc.stages.at_rest(), len(model.commands))))
    _to_execute(svc, c)
    refusals = []

    def reset_while_stopping():
        _wait(lambda: ex.sm.state == "stopping", 5)
        try:
            ex.command("reset", "mes")
        except Exception as e:
            refusals.append(e)
    t = threading.Thread(target=reset_while_stopping)
    t.start()
    r = c.command("stop")  # the reply waits for the arm at rest
    t.join(5)
    assert r["state"] == "stopped" and ex.sm.state == "stopped"
    assert refusals and refusals[0].code in ("invalid_state", "robot_moving")  # refused while it decelerated
    stopped = [s for s in seen if s[0] == "stopped"]
    assert stopped and stopped[0][1] is True  # at rest when stopped was taken
    time.sleep(0.2)
    assert len(model.commands) == stopped[0][2]  # no setpoint after stopped
    after = [s[0] for s in seen]
    assert after[after.index("stopping"):][:2] == ["stopping", "stopped"]
    assert c.job("j1")["status"] == "cancelled"


def test_reset_refused_while_the_arm_moves(cell):
    """reset in fault while a motion still runs is refused (robot_moving)."""
    svc, c = cell
    ex = svc.executor
    _to_execute(svc, c)
    with ex.sm.lock:  # a fault raised while the stream still runs (before its halt lands)
        ex.sm.fire("fault", detail={"error": "test"})
    with pytest.raises(RobotMoving):
        ex.command("reset", "mes")
    ex.command("abort", "mes")
    _wait(lambda: svc.stages.at_rest(), 2)


def test_hold_in_execute_pauses_at_rest_and_unhold_resumes(cell):
    """hold during execute: holding until the stage ends (the arm at rest), held keeps the job;
    no setpoint while held; unhold by the owner only; the job resumes and succeeds."""
    svc, c = cell
    ex, model = svc.executor, svc.stages.robot.model
    res = Recorder()
    c.subscribe("jobs/j1/result", res)
    _to_execute(svc, c)
    assert c.command("hold")["state"] == "holding"
    _wait(lambda: ex.sm.state == "held", 20, "held")
    assert ex.sm.job == "j1" and ex.sm.detail["paused_before"] == "post_rotate"
    assert c.job("j1")["status"] == "running"
    n = len(model.commands)
    time.sleep(0.5)
    assert len(model.commands) == n and svc.stages.at_rest()
    with pytest.raises(NotInControl):
        ex.command("unhold", "pendant:alice")  # mes owns the control
    ex.command("unhold", "mes")
    assert res.wait_for(lambda r: True, 30)["status"] == "succeeded"
    assert len(model.commands) > n  # post_rotate ran after the unhold


def test_control_mode_owner_starts_anyone_stops(cell):
    svc, c = cell
    ex = svc.executor
    events = Recorder()
    c.subscribe("events", events)
    time.sleep(0.3)  # the subscription reaches the service
    r = ex.set_control("local", "pendant:alice")
    assert r["control"]["mode"] == "local" and r["control"]["owner"] == "pendant:alice"
    assert ex.sm.snapshot()["control"]["owner"] == "pendant:alice"
    with pytest.raises(NotInControl) as e:
        ex.command("start", "mes")
    assert e.value.code == "not_in_control"
    assert ex.command("stop", "mes")["state"] == "stopped"  # anyone authorised may stop
    ex.command("reset", "mes")
    assert ex.command("start", "pendant:alice")["auto_start"] is True
    ev = events.wait_for(lambda e: e["kind"] == "control")
    assert ev["principal"] == "pendant:alice" and ev["mode"] == "local"
    tr = events.wait_for(lambda e: e["kind"] == "transition" and e["trigger"] == "stop")
    assert tr["principal"] == "mes"


@pytest.mark.parametrize("cell", [{"pendant_timeout_s": 0.5}], indirect=True)
def test_pendant_loss_stops_the_moving_arm(cell):
    """Local control, the pendant's heartbeats stop while the arm moves -> stop, reason
    pendant_lost (published, principal watchdog), pendant_timeout_s after the last heartbeat the
    executor received (timed from that heartbeat to the stop transition, in the watchdog's
    thread: the test thread's wake-ups do not count)."""
    svc, c = cell
    ex, model = svc.executor, svc.stages.robot.model
    events = Recorder()
    c.subscribe("events", events)
    t_stopping = []
    ex.sm.add_listener(lambda tr: t_stopping.append(time.monotonic())
                       if tr.target == "stopping" and tr.principal == "watchdog" else None)
    ex.set_control("local", "pendant:alice")
    ex.command("start", "pendant:alice")
    beating = threading.Event()
    beating.set()

    def beat():
        while beating.is_set():
            ex.pendant_heartbeat("pendant:alice")
            time.sleep(0.1)
    threading.Thread(target=beat, daemon=True).start()
    _to_execute(svc, c)
    time.sleep(0.8)  # heartbeats still come: the arm keeps moving
    assert ex.sm.state == "execute"
    beating.clear()
    _wait(lambda: ex.sm.state in ("stopping", "stopped"), 3, "stop after pendant loss")
    assert t_stopping, "the stop was not the watchdog's"
    dt = t_stopping[0] - ex._last_heartbeat
    assert 0.5 <= dt < 0.5 + 0.2, f"stopped {dt:.3f} s after the last heartbeat"
    assert ex.sm.detail.get("reason") == "pendant_lost" or ex.sm.state == "stopped"
    _wait(lambda: ex.sm.state == "stopped", 5)
    ev = events.wait_for(lambda e: e.get("code") == "pendant_lost")
    assert ev["principal"] == "watchdog"
    n = len(model.commands)
    time.sleep(0.2)
    assert len(model.commands) == n


def test_database_deleted_for_good_keeps_its_records(cell):
    """Defect 3, the file deleted for good (db, -wal and -shm unlinked) during execute: the arm
    stops, the cell faults with storage_error, and every record written before is back on disk
    at the same path (rescued from the still-open connection); reset then recovers."""
    svc, c = cell
    ex = svc.executor
    c.teach({"kind": "contact", "object": "builtin_mug", "id": "kept", "contact": {"center": [0, 0, 0.08],
             "radius": 0.045}, "approach": [0, 0, -1], "closing_axis": [0, 1, 0]})
    _to_execute(svc, c)
    time.sleep(0.4)
    events_before = svc.store.count_events()
    db = svc.db_path
    for suffix in ("", "-wal", "-shm"):
        try:
            os.unlink(str(db) + suffix)
        except FileNotFoundError:
            pass
    with pytest.raises(RemoteError) as e:
        c.submit("builtin_mug", "demo-builtin_mug", job="after-delete")
    assert e.value.code == "storage_error"
    _wait(lambda: ex.sm.state == "fault", 10, "fault")
    _wait(lambda: svc.stages.at_rest() and ex.health()["running"] is None, 5, "arm at rest, job wound down")
    assert db.exists()
    other = sqlite3.connect(db)
    try:
        assert other.execute("SELECT COUNT(*) FROM demos WHERE id='kept'").fetchone()[0] == 1
        assert other.execute("SELECT COUNT(*) FROM events").fetchone()[0] >= events_before
        assert other.execute("SELECT COUNT(*) FROM jobs WHERE id='j1'").fetchone()[0] == 1
    finally:
        other.close()
    c.command("reset")
    _wait(lambda: ex.sm.state == "stopped", 10, "stopped after clearing",
          lambda: f"state {ex.sm.state}, detail {ex.sm.detail}, health {ex.health()}")
    assert ex.health()["storage"]["ok"]
    assert "kept" in {d["id"] for d in c.demos()}
