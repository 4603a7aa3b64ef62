"""Issue 12, defect 1: a restart never starts motion by itself.

The real ``cell serve --sim`` in a subprocess on a real SQLite file. The cell is driven into
each state (idle with a queued job, held, stopped, aborted, fault, execute), the process is
ended by SIGTERM or kill -9, and restarted on the same database. After each boot: the cell is
``stopped`` with ``detail.reason == "restarted"``, queued jobs are still queued, and the
simulated controller (the driver side, counted on the controller model the driver streams to
and reported by ``health``) received 0 setpoints until a command is given.
"""

import os
import signal
import sqlite3
import stat
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import yaml

from cell.service.app import free_tcp_endpoint
from cell.service.client import CellClient

REPO = Path(__file__).resolve().parents[1]
OBSERVE_S = 2.0  # after a boot: watch this long for motion nobody commanded (auto-start polls every 10 ms)


def _serve(cfg_path: Path, listen: str, db: Path) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "cell.cli", "serve", "--sim", "--config", str(cfg_path),
                             "--listen", listen, "--db", str(db), "--pendant-port", "0"], cwd=REPO,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def _wait_state(c: CellClient, pred, timeout: float = 30.0) -> dict:
    deadline = time.monotonic() + timeout
    while True:
        st = c.state()
        if pred(st["state"]):
            return st
        if time.monotonic() > deadline:
            raise AssertionError(f"state {st['state']} after {timeout} s")
        time.sleep(0.02)


def _wait_persisted(db: Path, state: str, timeout: float = 10.0) -> None:
    """Until the journal has written ``state`` to the ``cell_state`` row (read from a second
    connection, as a restart would)."""
    deadline = time.monotonic() + timeout
    while True:
        con = sqlite3.connect(db, timeout=1.0)
        try:
            row = con.execute("SELECT state FROM cell_state WHERE id=1").fetchone()
        finally:
            con.close()
        if row is not None and row[0] == state:
            return
        if time.monotonic() > deadline:
            raise AssertionError(f"cell_state row is {row} after {timeout} s, not {state}")
        time.sleep(0.01)


def _reach(c: CellClient, target: str, db: Path, n: int, queued: list[str]) -> None:
    """Drive the (just booted, stopped) cell into ``target``; ``queued``: the jobs left queued."""
    st = c.state()["state"]
    if st == "stopped" and target != "stopped" and target != "aborted":
        st = c.command("reset")["state"]  # -> idle, or held when it was held before the restart
    if st == "held" and target != "held":
        c.command("unhold")
        st = _wait_state(c, lambda s: s == "idle")["state"]
    job = f"q{n}-{target}"
    if target == "idle_queued":
        assert st == "idle"
    elif target == "held":
        assert c.command("hold")["state"] == "held"
    elif target == "stopped":
        c.command("stop")
        _wait_state(c, lambda s: s == "stopped")
    elif target == "aborted":
        c.command("abort")
        _wait_state(c, lambda s: s == "aborted")
    elif target == "fault":
        db.chmod(stat.S_IRUSR)  # storage fails on the next write (the file made read-only) ...
        try:
            c.command("hold")
            _wait_state(c, lambda s: s == "fault", 10)
        finally:
            db.chmod(stat.S_IRUSR | stat.S_IWUSR)  # ... and is back for the submission below
        assert c.state()["detail"]["error"] == "storage_error"
    elif target == "execute":
        c.command("start")  # the only way to motion: an explicit start (takes the oldest queued job)
        queued.remove(_wait_state(c, lambda s: s == "execute")["job"])
        _wait_persisted(db, "execute")  # the journal writes behind the publish: kill after it landed
        return
    c.submit("builtin_mug", "demo-builtin_mug", job=job)
    time.sleep(0.3)
    assert c.job(job)["status"] == "queued"
    queued.append(job)


SIGNALS = {"SIGTERM": signal.SIGTERM, "kill-9": signal.SIGKILL}
READY_S = 120.0  # a start-up's deadline: both runs build their stages at the same time (~10 s idle)
RUN_TIMEOUT_S = 900.0  # one run's seven start-ups, ~100 s on an idle 2-core machine


@pytest.fixture(scope="module")
def restart_runs(tmp_path_factory):
    """Both signals' runs (:func:`_restart_run`), started at once in two threads: each run is
    its own ``cell serve`` process on its own database and endpoint (Zenoh without scouting: the
    clients reach only their own cell), so nothing is shared, and the CI machine's second core
    builds the other run's stages while one run waits for its process. Yields {id: thread}; a
    thread's ``error`` is what its run raised (an assertion of the run), ``None`` if it passed."""
    runs = {}
    for name, sig in SIGNALS.items():
        t = threading.Thread(target=_capture, args=(tmp_path_factory.mktemp(f"restart-{name}"), sig),
                             name=f"restart-{name}", daemon=True)
        t.error = None
        runs[name] = t
    for t in runs.values():
        t.start()
    yield runs
    for t in runs.values():
        t.join(RUN_TIMEOUT_S)


def _capture(tmp_path: Path, sig) -> None:
    try:
        _restart_run(tmp_path, sig)
    except BaseException as e:  # re-raised by the test of this signal, with its traceback
        threading.current_thread().error = e


@pytest.mark.parametrize("name", list(SIGNALS))
def test_no_motion_after_any_restart(restart_runs, name):
    """The run of :func:`_restart_run` for one signal (both run at the same time, see
    ``restart_runs``): its assertions are raised here."""
    t = restart_runs[name]
    t.join(RUN_TIMEOUT_S)
    assert not t.is_alive(), f"the {name} run did not end within {RUN_TIMEOUT_S} s"
    if t.error is not None:
        raise t.error


def _restart_run(tmp_path: Path, sig) -> None:
    """Six times: drive the cell into a state, end the process by ``sig``, restart it on the same
    database and check that nothing moves until a command is given."""
    # the repository's cell.yaml with two keys replaced (cell.config: extends)
    cfg = {"extends": str(REPO / "config" / "cell.yaml"), "sim": {"time_scale": 1.0}, "control": {}}
    cfg["control"]["initial_owner"] = "anonymous"  # auth off: the test's client owns the control
    cfg_path = tmp_path / "cell.yaml"
    cfg_path.write_text(yaml.safe_dump(cfg))
    db = tmp_path / "cell.db"
    listen = free_tcp_endpoint()
    queued_all: list[str] = []
    proc = _serve(cfg_path, listen, db)
    try:
        for n, target in enumerate(["idle_queued", "held", "stopped", "aborted", "fault", "execute"]):
            with CellClient(listen, "cell1", retry_s=60) as c:
                c.wait_alive(60)
                c.wait_ready(READY_S)  # the bus serves first; reset/start wait for the stages (issue 14)
                _reach(c, target, db, n, queued_all)
            proc.send_signal(sig)
            proc.wait(30)
            proc = _serve(cfg_path, listen, db)
            with CellClient(listen, "cell1", retry_s=60) as c:
                c.wait_alive(60)
                c.wait_ready(READY_S)  # the bus serves first; reset/start wait for the stages (issue 14)
                time.sleep(OBSERVE_S)
                st = c.state()
                h = c.query("health")
                assert st["state"] == "stopped" and st["detail"]["reason"] == "restarted", (target, st)
                assert h["robot"]["setpoints"] == 0, (target, h["robot"])  # no motion without a command
                assert h["state"] == "stopped" and h["storage"]["ok"]
                assert all(w["alive"] for w in h["workers"].values()), h["workers"]
                assert st["detail"]["held"] == (target == "held")  # held is persisted and restored
                for jid in queued_all:
                    assert c.job(jid)["status"] == "queued", (target, jid)
                if target == "execute" and sig == signal.SIGKILL:  # cut off: interrupted, with a result
                    assert st["detail"]["previous"] == "execute"
                    (jid,) = st["detail"]["recovered_interrupted"]
                    assert c.job(jid)["result"]["status"] == "interrupted"
                elif target == "execute":  # SIGTERM: a controlled stop ended the job before the exit
                    assert st["detail"]["recovered_interrupted"] == []
                # and still nothing after a reset without a start
                c.command("reset")
                time.sleep(0.5)
                assert c.query("health")["robot"]["setpoints"] == 0
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(15)
            except subprocess.TimeoutExpired:
                proc.kill()
