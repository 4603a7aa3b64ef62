"""SQLite (WAL) persistence of demos, jobs, events and the cell's own state.

WAL with ``synchronous=NORMAL`` survives a killed process (kill -9) without losing committed
transactions; only an OS crash or power loss may drop the last ones. Every write is its own
transaction, so what a client was told (accepted, succeeded) is on disk before the reply.

Any failure of the database (locked beyond ``store.busy_timeout_s``, disk full, the file made
read-only or deleted under the open connection) raises :class:`~cell.service.errors.StorageError`
and calls ``on_error`` (the executor stops the arm and goes to ``fault``). A failed write is
rolled back, so what was committed before stays intact. The store's lock is a leaf of the
executor's lock hierarchy: no other lock is taken while it is held.
"""

from __future__ import annotations

import hashlib
import json
import os
import sqlite3
import stat
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from cell.pipeline.stages import STAGE_NAMES

from .config import StoreConfig
from .errors import JobConflict, StorageError, UnknownDemo, UnknownJob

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
CREATE INDEX IF NOT EXISTS events_t ON events(t);
CREATE TABLE IF NOT EXISTS cell_state (
    id INTEGER PRIMARY KEY CHECK (id = 1), state TEXT NOT NULL, job TEXT, held INTEGER NOT NULL,
    detail TEXT NOT NULL, control TEXT NOT NULL, updated REAL NOT NULL);
"""
_MIGRATIONS = ("ALTER TABLE jobs ADD COLUMN principal TEXT NOT NULL DEFAULT 'anonymous'",)
INTERRUPTED_MESSAGE = "service restarted while the job was running"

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
    principal: str = "anonymous"

    def status_dict(self) -> dict:
        """The ``jobs/<job>`` payload."""
        return {"job": self.id, "status": self.status, "stage": self.stage,
                "percent": self.percent, "message": self.message, "object": self.object,
                "demo": self.demo, "created": self.created, "updated": self.updated}


def request_hash(request: dict) -> str:
    """Stable hash of a job request (key order independent) for idempotent submission."""
    return hashlib.sha256(json.dumps(request, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


class Store:
    """One SQLite file; safe to share between the API and executor threads.

    Parameters
    ----------
    path : str or Path
    config : StoreConfig
        ``config/cell.yaml`` ``store``.
    on_error : callable, optional
        ``on_error(StorageError)``, called (without the store's lock) on every storage failure.
    """

    def __init__(self, path: str | Path, config: StoreConfig,
                 on_error: Callable[[StorageError], None] | None = None):
        self.cfg = config
        self.path = Path(path)
        self.on_error = on_error
        self._memory = str(path) == ":memory:"
        if not self._memory:
            self.path.parent.mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()
        self._events_since_prune = 0
        self.last_error: StorageError | None = None
        self.generation = 0  # +1 at every successful probe (recovery); stamped on each StorageError
        try:
            self._db = sqlite3.connect(str(path), check_same_thread=False, isolation_level=None,
                                       timeout=config.busy_timeout_s)
            self._db.execute("PRAGMA journal_mode=WAL")
            self._db.execute("PRAGMA synchronous=NORMAL")
            self._db.execute(f"PRAGMA busy_timeout={int(1000 * config.busy_timeout_s)}")
            self._db.executescript(_SCHEMA)
            cols = {r[1] for r in self._db.execute("PRAGMA table_info(jobs)")}
            if "principal" not in cols:
                self._db.execute(_MIGRATIONS[0])
        except sqlite3.Error as e:
            raise StorageError(f"cannot open the database {path}: {e}", path=str(path)) from None
        self._ident = None if self._memory else self._file_ident()

    def close(self) -> None:
        with self._lock:
            self._db.close()

    def _file_ident(self) -> tuple[int, int] | None:
        try:
            st = os.stat(self.path)
        except OSError:
            return None
        return st.st_dev, st.st_ino

    def _check_file(self) -> None:
        """SQLite keeps writing into a deleted or chmod-ed file through its open descriptor:
        check that the file is still the one opened, and writable, before each write."""
        if self._memory:
            return
        try:
            st = os.stat(self.path)
        except OSError:
            raise StorageError(f"the database file {self.path} is gone; {self._rescue()}",
                               path=str(self.path)) from None
        if (st.st_dev, st.st_ino) != self._ident:
            raise StorageError(f"the database file {self.path} was replaced", path=str(self.path))
        if not st.st_mode & (stat.S_IWUSR | stat.S_IWGRP | stat.S_IWOTH):
            raise StorageError(f"the database file {self.path} is read-only", path=str(self.path))

    def _rescue(self) -> str:
        """The file was deleted under the running service, but the open connection still reads
        every committed record (SQLite holds the unlinked file and its WAL open): write them back
        to the path, so nothing stored is lost. :meth:`probe` (on ``reset``) re-opens it."""
        try:
            self._db.execute("VACUUM INTO ?", (str(self.path),))
        except sqlite3.Error as e:
            return f"its records could not be rescued ({e})"
        return "its records were rescued from the open connection to the same path"

    def _reopen(self) -> None:
        """Close the connection and open the file now at :attr:`path` (caller holds the lock)."""
        self._db.close()
        self._db = sqlite3.connect(str(self.path), check_same_thread=False, isolation_level=None,
                                   timeout=self.cfg.busy_timeout_s)
        self._db.execute("PRAGMA journal_mode=WAL")
        self._db.execute("PRAGMA synchronous=NORMAL")
        self._db.execute(f"PRAGMA busy_timeout={int(1000 * self.cfg.busy_timeout_s)}")
        self._ident = self._file_ident()

    def _before_write(self) -> None:
        """Hook run before every write, under the store's lock (tests inject delays here)."""

    def _failed(self, err: Exception, generation: int) -> StorageError:
        """``err`` as a :class:`StorageError` stamped with the :attr:`generation` its write ran
        in (read under the lock), then reported to ``on_error``."""
        e = err if isinstance(err, StorageError) else StorageError(
            f"database error: {type(err).__name__}: {err}", path=str(self.path))
        e.generation = generation
        self.last_error = e
        if self.on_error is not None:
            self.on_error(e)
        return e

    def _exec(self, sql: str, args: tuple = ()) -> list[tuple]:
        """One statement; a write (anything but SELECT/PRAGMA) is checked and rolled back on error."""
        write = not sql.lstrip().upper().startswith(("SELECT", "PRAGMA"))
        try:
            with self._lock:
                gen = self.generation
                if write:
                    self._check_file()
                    self._before_write()
                return self._db.execute(sql, args).fetchall()
        except (sqlite3.Error, StorageError) as e:
            raise self._failed(e, gen) from None

    def _txn(self, fn):
        """``fn(db)`` inside BEGIN IMMEDIATE ... COMMIT (rolled back on any error)."""
        try:
            with self._lock:
                gen = self.generation
                self._check_file()
                self._before_write()
                self._db.execute("BEGIN IMMEDIATE")
                try:
                    out = fn(self._db)
                    self._db.execute("COMMIT")
                    return out
                except BaseException:
                    try:
                        self._db.execute("ROLLBACK")
                    except sqlite3.Error:
                        pass
                    raise
        except (sqlite3.Error, StorageError) as e:
            raise self._failed(e, gen) from None

    def probe(self) -> None:
        """A write that changes nothing (raises :class:`StorageError` while storage is bad). A
        database file put back in place (restored) is re-opened first."""
        if not self._memory and self._file_ident() not in (None, self._ident):
            with self._lock:
                self._reopen()
        self._txn(lambda db: db.execute("UPDATE cell_state SET updated=updated WHERE id=1"))
        with self._lock:
            # storage is good again: an error of an earlier write (still on its way to on_error
            # from another thread) is stale from here on
            self.generation += 1
        self.last_error = None

    # --- demos ---------------------------------------------------------------------------
    def add_demo(self, demo_id: str, obj: str, kind: str, demo: dict, skill: dict,
                 created: float | None = None) -> dict:
        """Insert (or replace) a demo with its skill."""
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
    def submit_job(self, job_id: str, obj: str, demo: str, request: dict,
                   principal: str = "anonymous") -> tuple[JobRecord, bool]:
        """Insert a queued job; returns (record, created). Same id + same request -> the existing
        record (idempotent retry); same id + different request -> :class:`JobConflict`."""
        h = request_hash(request)
        now = time.time()

        def txn(db):
            row = db.execute("SELECT request_hash FROM jobs WHERE id=?", (job_id,)).fetchone()
            if row is None:
                db.execute(
                    "INSERT INTO jobs (id, object, demo, request, request_hash, status, stage,"
                    " percent, message, created, updated, principal)"
                    " VALUES (?,?,?,?,?,'queued',NULL,0,'',?,?,?)",
                    (job_id, obj, demo, json.dumps(request), h, now, now, principal))
            return row

        row = self._txn(txn)
        created = row is None
        if not created and row[0] != h:
            raise JobConflict(f"job id '{job_id}' already used for a different request", job=job_id)
        return self.get_job(job_id), created

    def cancel_queued(self, job_id: str, result: dict) -> bool:
        """queued -> cancelled with its result, atomically (False if it started meanwhile)."""
        def txn(db):
            return db.execute("UPDATE jobs SET status='cancelled', message=?, result=?, updated=?"
                              " WHERE id=? AND status='queued'",
                              (result["message"], json.dumps(result), time.time(), job_id)).rowcount
        return self._txn(txn) == 1

    def claim_job(self, job_id: str) -> bool:
        """queued -> running, atomically (False if it was cancelled meanwhile)."""
        def txn(db):
            return db.execute("UPDATE jobs SET status='running', message='started', updated=?"
                              " WHERE id=? AND status='queued'", (time.time(), job_id)).rowcount
        return self._txn(txn) == 1

    def unclaim_job(self, job_id: str) -> None:
        """running -> queued: a claimed job the cell could not start after all."""
        self._exec("UPDATE jobs SET status='queued', message='', updated=? WHERE id=? AND status='running'",
                   (time.time(), job_id))

    def get_job(self, job_id: str) -> JobRecord:
        rows = self._exec("SELECT id, object, demo, request, status, stage, percent, message, created,"
                          " updated, result, principal FROM jobs WHERE id=?", (job_id,))
        if not rows:
            raise UnknownJob(f"no job '{job_id}'", job=job_id)
        r = rows[0]
        return JobRecord(r[0], r[1], r[2], json.loads(r[3]), r[4], r[5], r[6], r[7], r[8], r[9],
                         json.loads(r[10]) if r[10] else None, r[11])

    def update_job(self, job_id: str, *, status: str | None = None, stage: str | None = None,
                   percent: float | None = None, message: str | None = None,
                   result: dict | None = None) -> None:
        """Update a job row; ``stage`` is one of the pipeline's ``STAGES`` (a job's current stage)."""
        if stage is not None and stage not in STAGE_NAMES:
            raise ValueError(f"job {job_id}: {stage!r} is not a pipeline stage {list(STAGE_NAMES)}")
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

    def running_jobs(self) -> list[str]:
        return [r[0] for r in self._exec("SELECT id FROM jobs WHERE status='running' ORDER BY created, id")]

    def mark_interrupted(self, ids: list[str] | None = None, message: str = INTERRUPTED_MESSAGE) -> list[dict]:
        """Jobs left ``running`` (by a dead process, or while storage failed) become
        ``interrupted`` with a result (``error: interrupted``); returns those results."""
        now = time.time()

        def txn(db):
            rows = db.execute("SELECT id, stage, percent FROM jobs WHERE status='running' ORDER BY created, id").fetchall()
            out = []
            for jid, stage, _pct in rows:
                if ids is not None and jid not in ids:
                    continue
                result = {"job": jid, "status": "interrupted", "grasp": None, "timings": {},
                          "error": "interrupted", "message": f"{message} (in {stage or 'start'})",
                          "stages": {}}
                db.execute("UPDATE jobs SET status='interrupted', updated=?, message=?, result=? WHERE id=?",
                           (now, result["message"], json.dumps(result), jid))
                out.append(result)
            return out

        return self._txn(txn)

    # --- the cell's own state ----------------------------------------------------------------
    def save_cell_state(self, state: str, job: str | None, held: bool, detail: dict, control: dict) -> None:
        self._exec("INSERT OR REPLACE INTO cell_state (id, state, job, held, detail, control, updated)"
                   " VALUES (1,?,?,?,?,?,?)", (state, job, int(held), json.dumps(detail), json.dumps(control),
                                              time.time()))

    def load_cell_state(self) -> dict | None:
        rows = self._exec("SELECT state, job, held, detail, control, updated FROM cell_state WHERE id=1")
        if not rows:
            return None
        r = rows[0]
        return {"state": r[0], "job": r[1], "held": bool(r[2]), "detail": json.loads(r[3]),
                "control": json.loads(r[4]), "updated": r[5]}

    # --- events --------------------------------------------------------------------------
    def add_event(self, kind: str, payload: dict, job: str | None = None) -> int:
        seq = int(self._txn(lambda db: db.execute(
            "INSERT INTO events (t, kind, job, payload) VALUES (?,?,?,?)",
            (time.time(), kind, job, json.dumps(payload))).lastrowid))
        self._events_since_prune += 1
        if self._events_since_prune >= self.cfg.retention_check_every:
            self.prune_events()
        return seq

    def write_batch(self, records: list[tuple]) -> None:
        """Several records in one transaction (the executor's journal: group commit).
        ``("event", kind, payload, job)`` or ``("cell_state", state, job, held, detail, control)``."""
        now = time.time()
        n_events = 0

        def txn(db):
            nonlocal n_events
            for rec in records:
                if rec[0] == "event":
                    _, kind, payload, job = rec
                    db.execute("INSERT INTO events (t, kind, job, payload) VALUES (?,?,?,?)",
                               (now, kind, job, json.dumps(payload, default=str)))
                    n_events += 1
                elif rec[0] == "cell_state":
                    _, state, job, held, detail, control = rec
                    db.execute("INSERT OR REPLACE INTO cell_state (id, state, job, held, detail, control, updated)"
                               " VALUES (1,?,?,?,?,?,?)", (state, job, int(held), json.dumps(detail, default=str),
                                                          json.dumps(control), now))
                else:
                    raise ValueError(f"unknown journal record {rec[0]!r}")

        self._txn(txn)
        self._events_since_prune += n_events
        if self._events_since_prune >= self.cfg.retention_check_every:
            self.prune_events()

    def prune_events(self) -> int:
        """Enforce the retention (``store.event_retention_rows`` / ``_days``); rows deleted."""
        self._events_since_prune = 0
        cutoff = time.time() - 86400.0 * self.cfg.event_retention_days

        def txn(db):
            n = db.execute("DELETE FROM events WHERE t < ?", (cutoff,)).rowcount
            n += db.execute("DELETE FROM events WHERE seq <= (SELECT MAX(seq) FROM events) - ?",
                            (self.cfg.event_retention_rows,)).rowcount
            return n

        return self._txn(txn)

    def count_events(self) -> int:
        return int(self._exec("SELECT COUNT(*) FROM events")[0][0])

    def events(self, job: str | None = None, limit: int = 1000) -> list[dict]:
        q = "SELECT seq, t, kind, job, payload FROM events"
        args: tuple = ()
        if job is not None:
            q += " WHERE job=?"
            args = (job,)
        rows = self._exec(q + " ORDER BY seq DESC LIMIT ?", (*args, limit))
        return [{"seq": r[0], "t": r[1], "kind": r[2], "job": r[3], "payload": json.loads(r[4])}
                for r in reversed(rows)]
