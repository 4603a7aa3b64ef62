"""Issue 12, defect 5: one lock hierarchy, no deadlock.

1 000 random operations (commands, submits, teaches, cancels, control changes, heartbeats and
queries) from 16 threads at once, against the real executor and a real SQLite store whose every
write is delayed by a random 0-300 ms. Every call returns within its deadline, and a checker
thread sees the state-machine invariants hold throughout (see ``_invariants``).
"""

import random
import threading
import time

import pytest

from cell.errors import CellError
from cell.service.executor import JobExecutor
from cell.service.statemachine import COMMANDS, JOB_STATES, STATES
from safety_helpers import DelayStore, QuickStages, cell_sections

N_OPS = 1000
THREADS = 16
MAX_WRITE_DELAY_S = 0.3
PRINCIPALS = ("mes", "pendant:alice")


def test_random_interleavings_keep_deadlines_and_invariants(tmp_path):
    jobs, control, store_cfg = cell_sections(initial_owner="mes", call_timeout_s=2.0)
    deadline_s = 2 * control.call_timeout_s + 2 * MAX_WRITE_DELAY_S + 0.5  # lock wait + flush + own writes
    store = DelayStore(tmp_path / "cell.db", store_cfg, MAX_WRITE_DELAY_S, seed=1)
    stages = QuickStages(motion_s=0.05, compute_s=0.02)
    published: list[tuple[str, dict]] = []
    ex = JobExecutor(stages, store, lambda k, p: published.append((k, p)), jobs, control=control)
    violations: list[str] = []

    def at_rest_on_stop(tr):  # a listener: runs in transition order, under the state-machine lock
        if tr.target in ("stopped", "aborted") and not stages.at_rest():
            violations.append(f"{tr.target} published while the arm moves")
    ex.sm.add_listener(at_rest_on_stop)
    ex.start()
    ex.take_control_and_start("mes")

    def _invariants() -> None:
        with ex.sm.lock:
            st, job, run = ex.sm.state, ex.sm.job, ex._running
            if st not in STATES:
                violations.append(f"unknown state {st}")
            if st in JOB_STATES and job is not None and (run is None or run.job != job):
                violations.append(f"{st} with job {job} but running {run and run.job}")
            if st in JOB_STATES and job is None and not (st == "teach" and run is None):
                violations.append(f"{st} without a job (only a teach request runs without one)")
            if st in ("idle", "stopped", "aborted") and job is not None:
                violations.append(f"{st} with a job {job}")

    done = threading.Event()

    def checker():
        while not done.is_set():
            _invariants()
            time.sleep(0.001)

    rng = random.Random(12)
    ops = []
    for i in range(N_OPS):
        kind = rng.choices(["command", "submit", "teach", "cancel", "control", "heartbeat", "query"],
                           [30, 25, 8, 8, 4, 5, 20])[0]
        ops.append((i, kind, rng.choice(COMMANDS), rng.choice(PRINCIPALS), rng.random()))
    known_jobs: list[str] = []
    slow: list[tuple[float, str]] = []
    errors: list[str] = []
    lock = threading.Lock()

    def run(op):
        i, kind, cmd, who, r = op
        t0 = time.monotonic()
        name = kind
        try:
            if kind == "command":
                name = f"command {cmd}"
                ex.command(cmd, who)
            elif kind == "submit":
                jid = f"j{i}"
                with lock:
                    known_jobs.append(jid)
                ex.submit({"object": "part", "demo": {"kind": "contact", "object": "part"}, "job": jid}, who)
            elif kind == "teach":
                ex.teach({"kind": "contact", "object": "part", "id": f"d{i}"}, who)
            elif kind == "cancel":
                with lock:
                    jid = known_jobs[int(r * len(known_jobs))] if known_jobs else "none"
                ex.cancel(jid, who)
            elif kind == "control":
                ex.set_control("local" if r < 0.3 else "remote", who)
            elif kind == "heartbeat":
                ex.pendant_heartbeat(who)
            else:
                (ex.sm.snapshot, ex.health, lambda: ex.store.list_demos(),
                 lambda: ex.job_status(known_jobs[-1]) if known_jobs else None)[int(r * 4)]()
        except CellError:
            pass  # a named refusal is an answer
        except Exception as e:  # anything else is a bug
            errors.append(f"{name}: {type(e).__name__}: {e}")
        dt = time.monotonic() - t0
        if dt > deadline_s:
            slow.append((dt, name))

    def worker(chunk):
        for op in chunk:
            run(op)

    chk = threading.Thread(target=checker, daemon=True)
    chk.start()
    threads = [threading.Thread(target=worker, args=(ops[k::THREADS],), daemon=True) for k in range(THREADS)]
    t_start = time.monotonic()
    for t in threads:
        t.start()
    for t in threads:
        t.join(N_OPS * deadline_s / THREADS)
    hung = [t.name for t in threads if t.is_alive()]
    # wind down: anyone may abort; the cell ends aborted at rest, a reset clears it
    try:
        ex.command("abort", "pendant:alice")
    except CellError:  # already aborting/aborted
        pass
    t_end = time.monotonic() + 10
    while ex.sm.state != "aborted" and time.monotonic() < t_end:
        time.sleep(0.01)
    final = ex.sm.state
    done.set()
    chk.join(2)
    ex.flush(10)
    wall = time.monotonic() - t_start
    ex.close()
    assert not hung, f"deadlock: {hung}"
    assert not errors, errors[:5]
    assert not slow, sorted(slow)[-5:]
    assert not violations, violations[:5]
    assert final == "aborted" and stages.at_rest()
    running = [j for j in known_jobs if _status(store, j) == "running"]
    assert not running, f"jobs left running after the abort: {running}"
    kinds = {k for k, _ in published}
    assert {"state", "events"} <= kinds
    print(f"{N_OPS} operations in {wall:.1f} s wall, {len(published)} publications")


def _status(store, jid):
    try:
        return store.get_job(jid).status
    except CellError:
        return None


def test_a_worker_is_supervised_only_once_it_runs(tmp_path, monkeypatch):
    """Supervision reads the worker table without a lock: a worker listed before its thread
    runs looks dead to the other worker (seen on a loaded machine: worker_lost at start-up).
    Here the executor's check runs exactly in that window, at every thread start."""
    jobs, control, store_cfg = cell_sections(initial_owner="mes", call_timeout_s=2.0)
    store = DelayStore(tmp_path / "cell.db", store_cfg, 0.0, seed=1)
    ex = JobExecutor(QuickStages(motion_s=0.05, compute_s=0.02), store, lambda k, p: None, jobs, control=control)
    real_start = threading.Thread.start

    def start_after_a_check(t):
        ex._check_workers("test")  # as the running workers do: every worker but the caller
        real_start(t)
    monkeypatch.setattr(threading.Thread, "start", start_after_a_check)
    try:
        ex.start()
        monkeypatch.setattr(threading.Thread, "start", real_start)
        time.sleep(0.2)
        assert ex.sm.state == "stopped" and ex.sm.detail.get("error") != "worker_lost", ex.sm.detail
        assert all(w["alive"] for w in ex.health()["workers"].values())
    finally:
        monkeypatch.setattr(threading.Thread, "start", real_start)
        ex.close()


@pytest.mark.filterwarnings("ignore::pytest.PytestUnhandledThreadExceptionWarning")  # the thread is killed on purpose
def test_a_restarted_worker_is_not_reported_lost_again_while_it_starts(tmp_path, monkeypatch):
    """Clearing after worker_lost restarts the lost worker in the caller's thread while the
    monitor keeps supervising. While the new thread is being started, the dead one is still
    the registered worker: the monitor's check in that window must not fault worker_lost a
    second time (seen on a loaded machine: test_service_safety's lost-worker test stayed in
    fault after reset, 'worker thread executor is lost' logged twice). Here the monitor's check
    runs exactly in that window."""
    jobs, control, store_cfg = cell_sections(initial_owner="mes", call_timeout_s=2.0)
    store = DelayStore(tmp_path / "cell.db", store_cfg, 0.0, seed=1)
    ex = JobExecutor(QuickStages(motion_s=0.05, compute_s=0.02), store, lambda k, p: None, jobs, control=control)
    stages = ex.stages

    class Lost(BaseException):
        pass

    def dying(*a, **kw):
        raise Lost("the worker thread dies here")
    real_start = threading.Thread.start
    try:
        ex.start()
        ex.take_control_and_start("mes")
        stages.localise = dying  # the next job's localise kills the executor's worker thread
        ex.submit({"object": "part", "demo": {"kind": "contact", "object": "part"}, "job": "dies"}, "mes")
        deadline = time.monotonic() + 10
        while ex.sm.state != "fault" and time.monotonic() < deadline:
            time.sleep(0.005)
        assert ex.sm.state == "fault" and ex.sm.detail["error"] == "worker_lost", ex.sm.detail
        del stages.localise
        faults = []
        ex.sm.add_listener(lambda tr: faults.append(tr.detail) if tr.target == "fault" else None)

        def start_after_a_check(t):
            ex._check_workers("monitor")  # the monitor's tick while the new worker starts
            real_start(t)
        monkeypatch.setattr(threading.Thread, "start", start_after_a_check)
        ex.command("reset", "mes")
        monkeypatch.setattr(threading.Thread, "start", real_start)
        assert faults == [], faults
        assert ex.sm.state == "stopped", ex.sm.detail
        assert all(w["alive"] for w in ex.health()["workers"].values())
    finally:
        monkeypatch.setattr(threading.Thread, "start", real_start)
        ex.close()
