"""Persistence: SQLite WAL store; after kill -9 of `cell serve` and a restart every demo is there,
the job that was running is `interrupted` with a result, the cell is `stopped` (reason
`restarted`), and submission stays idempotent per client job id."""

import os
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from cell.service.app import free_tcp_endpoint
from cell.service.client import CellClient
from cell.service.errors import JobConflict, UnknownJob
from cell.service.store import Store
from service_helpers import Recorder
from cell.config import CELL_YAML
from cell.configs import load_all

REPO = Path(__file__).resolve().parents[1]


def test_store_wal_idempotent_submission(tmp_path):
    db = tmp_path / "c.db"
    s = Store(db, load_all(CELL_YAML).cell.store)
    assert sqlite3.connect(db).execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    req = {"object": "o", "demo": "d", "job": "j"}
    rec, created = s.submit_job("j", "o", "d", req)
    assert created and rec.status == "queued"
    rec2, created2 = s.submit_job("j", "o", "d", dict(reversed(list(req.items()))))  # key order
    assert not created2 and rec2.created == rec.created
    with pytest.raises(JobConflict, match="already used for a different request"):
        s.submit_job("j", "o", "d2", {**req, "demo": "d2"})
    with pytest.raises(UnknownJob):
        s.get_job("nope")
    s.update_job("j", status="running", stage="plan")
    s.close()
    s = Store(db, load_all(CELL_YAML).cell.store)
    (res,) = s.mark_interrupted()
    assert res["job"] == "j" and res["status"] == "interrupted" and res["error"] == "interrupted"
    rec = s.get_job("j")
    assert rec.status == "interrupted" and rec.result == res  # defect 7: an interrupted job has a result


def test_event_retention_rows_and_days(tmp_path):
    """The store bounds the event table (store.event_retention_rows / _days)."""
    import dataclasses

    cfg = dataclasses.replace(load_all(CELL_YAML).cell.store, event_retention_rows=50, retention_check_every=10)
    s = Store(tmp_path / "e.db", cfg)
    for i in range(205):
        s.add_event("job", {"i": i})
    assert 50 <= s.count_events() <= 50 + 10
    assert s.events(limit=1)[0]["payload"]["i"] >= 200  # the newest are kept
    s._exec("UPDATE events SET t = t - ?", (86400.0 * (cfg.event_retention_days + 1),))  # age them all
    s.add_event("job", {"i": "new"})
    assert s.prune_events() > 0 and [e["payload"]["i"] for e in s.events()] == ["new"]


def _serve(cfg_path: Path, listen: str, db: Path) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "cell.cli", "serve", "--sim", "--config", str(cfg_path),
                             "--listen", listen, "--db", str(db)], cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT)


def test_kill_9_and_restart(tmp_path):
    # the repository's cell.yaml with two keys replaced (cell.config: extends)
    cfg = {"extends": str(REPO / "config" / "cell.yaml"), "sim": {"time_scale": 1.0}, "control": {}}
    cfg["control"]["initial_owner"] = "anonymous"  # auth off: the test's client may start motion
    cfg_path = tmp_path / "cell.yaml"
    cfg_path.write_text(yaml.safe_dump(cfg))
    db = tmp_path / "cell.db"
    listen = free_tcp_endpoint()
    proc = _serve(cfg_path, listen, db)
    try:
        with CellClient(listen, "cell1", retry_s=30) as mes:
            mes.wait_alive(30)
            mes.wait_ready(60)  # the bus serves first; reset/start wait for the stages (issue 14)
            assert mes.state()["state"] == "stopped" and mes.command("reset")["state"] == "idle"
            taught = mes.teach({"kind": "contact", "object": "builtin_mug", "id": "kept",
                                "contact": {"center": [0, 0, 0.08], "radius": 0.045}, "approach": [0, 0, -1],
                                "closing_axis": [0, 1, 0]})
            states = Recorder()
            mes.subscribe("state", states)
            mes.command("start")
            mes.submit("builtin_mug", "kept", job="k1")
            states.wait_for(lambda s: s["state"] == "execute", timeout=30)
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
    proc = _serve(cfg_path, listen, db)
    try:
        with CellClient(listen, "cell1", retry_s=30) as mes:
            mes.wait_alive(30)
            mes.wait_ready(60)  # the bus serves first; reset/start wait for the stages (issue 14)
            ids = {d["id"] for d in mes.demos()}
            assert {"kept", "demo-builtin_mug"} <= ids
            assert mes.demo("kept")["skill"] == taught["skill"]
            st = mes.job("k1")
            assert st["status"] == "interrupted" and st["stage"] == "execute"
            state = mes.state()
            assert state["state"] == "stopped" and state["detail"]["recovered_interrupted"] == ["k1"]
            assert state["detail"]["reason"] == "restarted" and state["detail"]["previous"] == "execute"
            again = mes.submit("builtin_mug", "kept", job="k1")  # idempotent: same job, not re-run
            assert again["duplicate"] and again["status"] == "interrupted"
            assert again["result"]["status"] == "interrupted" and again["result"]["error"] == "interrupted"
            t0 = time.monotonic()
            assert mes.run_job("builtin_mug", "kept", job="k1")["status"] == "interrupted"
            assert time.monotonic() - t0 < 2.0  # a client waiting on a final job returns at once
            assert mes.command("reset")["state"] == "idle"
            assert mes.command("start")["state"] in ("idle", "localise")
            assert mes.run_job("builtin_mug", "kept", job="k2", timeout=60)["status"] == "succeeded"
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(15)
        except subprocess.TimeoutExpired:
            proc.kill()
    assert proc.returncode == 0
