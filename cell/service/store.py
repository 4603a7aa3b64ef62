"""SQLite (WAL) persistence of demos, jobs and events.

WAL with ``synchronous=NORMAL`` survives a killed process (kill -9) without losing committed
transactions; only an OS crash or power loss may drop the last ones. Every write is its own
transaction, so what a client was told (accepted, succeeded) is on disk before the reply.
"""

from __future__ import annotations

import hashlib
import json
import sqlite3
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from .errors import JobConflict, UnknownDemo, UnknownJob

_SCHEMA = """
CREATE TABLE IF NOT EXISTS demos (
    id TEXT PRIMARY KEY, object TEXT NOT NULL, kind TEXT NOT NULL, created REAL NOT NULL,
    demo TEXT NOT NULL, skill TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS jobs (
    id TEXT PRIMARY KEY, object TEXT NOT NULL, demo TEXT NOT NULL, request TEXT NOT NULL,
    request_hash TEXT NOT NULL, status TEXT NOT NULL, stage TEXT, percent REAL NOT NULL DEFAULT 0,
    message TEXT NOT NULL DEFAULT '', created REAL NOT NULL, updated REAL NOT NULL, result TEXT);
CREATE INDEX IF NOT EXISTS jobs_status ON jobs(status, created);
CREATE TABLE IF NOT EXISTS events (
    seq INTEGER PRIMARY KEY AUTOINCREMENT, t REAL NOT NULL, kind TEXT NOT NULL, job TEXT,
    payload TEXT NOT NULL);
"""

JOB_STATUSES = ("queued", "running", "succeeded", "failed", "aborted", "cancelled", "interrupted")
FINAL_STATUSES = ("succeeded", "failed", "aborted", "cancelled", "interrupted")


@dataclass(frozen=True)
class JobRecord:
    id: str
    object: str
    demo: str
    request: dict
    status: str
    stage: str | None
    percent: float
    message: str
    created: float
    updated: float
    result: dict | None

    def status_dict(self) -> dict:
        """The ``jobs/<job>`` payload."""
        return {"job": self.id, "status": self.status, "stage": self.stage,
                "percent": self.percent, "message": self.message, "object": self.object,
                "demo": self.demo, "created": self.created, "updated": self.updated}


def request_hash(request: dict) -> str:
    """Stable hash of a job request (key order independent) for idempotent submission."""
    return hashlib.sha256(json.dumps(request, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


class Store:
    """One SQLite file; safe to share between the API and executor threads."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        if str(path) != ":memory:":
            self.path.parent.mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()
        self._db = sqlite3.connect(str(path), check_same_thread=False, isolation_level=None)
        self._db.execute("PRAGMA journal_mode=WAL")
        self._db.execute("PRAGMA synchronous=NORMAL")
        self._db.execute("PRAGMA busy_timeout=5000")
        self._db.executescript(_SCHEMA)

    def close(self) -> None:
        with self._lock:
            self._db.close()

    def _exec(self, sql: str, args: tuple = ()) -> list[tuple]:
        with self._lock:
            return self._db.execute(sql, args).fetchall()

    # --- demos ---------------------------------------------------------------------------
    def add_demo(self, demo_id: str, obj: str, kind: str, demo: dict, skill: dict,
                 created: float | None = None) -> dict:
        created = time.time() if created is None else created
        self._exec("INSERT OR REPLACE INTO demos VALUES (?,?,?,?,?,?)",
                   (demo_id, obj, kind, created, json.dumps(demo), json.dumps(skill)))
        return {"id": demo_id, "object": obj, "kind": kind, "created": created}

    def list_demos(self) -> list[dict]:
        rows = self._exec("SELECT id, object, kind, created FROM demos ORDER BY created, id")
        return [{"id": r[0], "object": r[1], "kind": r[2], "created": r[3]} for r in rows]

    def get_demo(self, demo_id: str) -> dict:
        rows = self._exec("SELECT id, object, kind, created, demo, skill FROM demos WHERE id=?", (demo_id,))
        if not rows:
            raise UnknownDemo(f"no demo '{demo_id}'", demo=demo_id)
        r = rows[0]
        return {"id": r[0], "object": r[1], "kind": r[2], "created": r[3],
                "demo": json.loads(r[4]), "skill": json.loads(r[5])}

    def has_demo(self, demo_id: str) -> bool:
        return bool(self._exec("SELECT 1 FROM demos WHERE id=?", (demo_id,)))

    # --- jobs ----------------------------------------------------------------------------
    def submit_job(self, job_id: str, obj: str, demo: str, request: dict) -> tuple[JobRecord, bool]:
        """Insert a queued job; returns (record, created). Same id + same request -> the existing
        record (idempotent retry); same id + different request -> :class:`JobConflict`."""
        h = request_hash(request)
        now = time.time()
        with self._lock:
            self._db.execute("BEGIN IMMEDIATE")
            try:
                row = self._db.execute("SELECT request_hash FROM jobs WHERE id=?", (job_id,)).fetchone()
                if row is None:
                    self._db.execute(
                        "INSERT INTO jobs (id, object, demo, request, request_hash, status, stage,"
                        " percent, message, created, updated) VALUES (?,?,?,?,?,'queued',NULL,0,'',?,?)",
                        (job_id, obj, demo, json.dumps(request), h, now, now))
                created = row is None
                self._db.execute("COMMIT")
            except BaseException:
                self._db.execute("ROLLBACK")
                raise
        if not created and row[0] != h:
            raise JobConflict(f"job id '{job_id}' already used for a different request", job=job_id)
        return self.get_job(job_id), created

    def get_job(self, job_id: str) -> JobRecord:
        rows = self._exec("SELECT id, object, demo, request, status, stage, percent, message, created,"
                          " updated, result FROM jobs WHERE id=?", (job_id,))
        if not rows:
            raise UnknownJob(f"no job '{job_id}'", job=job_id)
        r = rows[0]
        return JobRecord(r[0], r[1], r[2], json.loads(r[3]), r[4], r[5], r[6], r[7], r[8], r[9],
                         json.loads(r[10]) if r[10] else None)

    def update_job(self, job_id: str, *, status: str | None = None, stage: str | None = None,
                   percent: float | None = None, message: str | None = None,
                   result: dict | None = None) -> None:
        sets, args = ["updated=?"], [time.time()]
        for col, val in (("status", status), ("stage", stage), ("percent", percent), ("message", message)):
            if val is not None:
                sets.append(f"{col}=?")
                args.append(val)
        if result is not None:
            sets.append("result=?")
            args.append(json.dumps(result))
        self._exec(f"UPDATE jobs SET {', '.join(sets)} WHERE id=?", (*args, job_id))

    def queued_jobs(self) -> list[str]:
        return [r[0] for r in self._exec("SELECT id FROM jobs WHERE status='queued' ORDER BY created, id")]

    def count_queued(self) -> int:
        return int(self._exec("SELECT COUNT(*) FROM jobs WHERE status='queued'")[0][0])

    def mark_interrupted(self) -> list[str]:
        """After a restart: jobs left ``running`` by the dead process become ``interrupted``."""
        with self._lock:
            ids = [r[0] for r in self._db.execute("SELECT id FROM jobs WHERE status='running'")]
            self._db.execute("UPDATE jobs SET status='interrupted', updated=?,"
                             " message='service restarted while the job was running'"
                             " WHERE status='running'", (time.time(),))
        return ids

    # --- events --------------------------------------------------------------------------
    def add_event(self, kind: str, payload: dict, job: str | None = None) -> int:
        with self._lock:
            cur = self._db.execute("INSERT INTO events (t, kind, job, payload) VALUES (?,?,?,?)",
                                   (time.time(), kind, job, json.dumps(payload)))
            return int(cur.lastrowid)

    def events(self, job: str | None = None, limit: int = 1000) -> list[dict]:
        q = "SELECT seq, t, kind, job, payload FROM events"
        args: tuple = ()
        if job is not None:
            q += " WHERE job=?"
            args = (job,)
        rows = self._exec(q + " ORDER BY seq DESC LIMIT ?", (*args, limit))
        return [{"seq": r[0], "t": r[1], "kind": r[2], "job": r[3], "payload": json.loads(r[4])}
                for r in reversed(rows)]
