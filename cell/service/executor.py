"""The job executor: one worker thread runs queued jobs through the stages, drives the state
machine, persists every step and publishes progress and results.

It talks to the outside through three narrow things only: a :class:`CellStages` (simulated or
real), a :class:`~cell.service.store.Store` and a ``publish(suffix, payload)`` callable (the
Zenoh API in production, a list in unit tests).

Threads
-------
``cell-executor`` (the worker: runs jobs), ``cell-journal`` (the ordered writer: persists each
transition, event and result, then publishes it), ``cell-monitor`` (settles ``stopping`` /
``aborting`` once the arm is at rest, supervises the other two, runs the pendant watchdog; the
worker supervises the monitor). A lost thread stops the arm and puts the cell in ``fault``
(``worker_lost``); ``reset`` (clearing, run in the caller's thread) restarts it. API calls run
in the caller's thread; a ``stop``/``abort`` reply waits (at most ``control.call_timeout_s``)
for the arm at rest, after the driver got the stop.

Lock hierarchy (a thread holding a lock only ever takes locks further down)
-------------------------------------------------------------------------------
0. **No lock: the stop path.** ``command("stop"|"abort")`` first calls the running job's
   :meth:`JobControl.request` (its hooks call the driver's ``abort()`` / controlled ``stop()``)
   and :meth:`CellStages.stop_motion`; these touch only events and the driver's own send lock.
   Nothing the store or planning holds is on this path.
1. **The state-machine lock** ``sm.lock`` (an RLock; the worker's condition ``_cond`` is built on
   it, so there is no second executor lock to invert). Held only for in-memory decisions and
   transitions: never while calling the store, a stage (planning, camera) or a blocking driver
   call. Listeners run under it and only enqueue into the journal. API calls take it with the
   deadline ``control.call_timeout_s`` (else ``busy``).
2. **Leaves:** the journal's queue, the store's connection lock, the outbox queue, the driver's
   send lock. None of them is held while taking a lock of level 1.

The store calls ``_storage_failed`` on any failure, from the failing thread, which holds no
lock of level 1 by rule 1.
"""

from __future__ import annotations

import ctypes
import logging
import queue
import threading
import time
import traceback
import uuid
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from cell.errors import CellError
from cell.pipeline.errors import PartDropped
from cell.pipeline.stages import (JOB_PIPELINE, MOTION_STAGES, STAGE_NAMES, STAGES, CellStages, JobControl,
                                  StageContext)
from drivers.robot.errors import DriverError

from .config import ControlConfig, JobsConfig
from .errors import (Busy, DemoExists, InvalidControlMode, InvalidPayload, InvalidState, JobCancelled,
                     JobFinished, NoJobQueued, NotInControl, QueueFull, RobotMoving, StageFault, Starting,
                     StartupFailed, StorageError, UnknownCommand, UnknownObject)
from .statemachine import COMMANDS, HOLD_STATES, JOB_STATES, MOTION_STATES, StateMachine, Transition
from .store import FINAL_STATUSES, Store

log = logging.getLogger("cell.service")

# Share of the job's 0-100 % taken by each stage (renormalised when a job has no teach stage).
STAGE_WEIGHTS = {s.name: s.weight for s in STAGES}
PIPELINE = JOB_PIPELINE
COMPUTE_STAGES = tuple(n for n in JOB_PIPELINE if n not in MOTION_STAGES)  # their sum: the job's compute_ms
CONTROL_MODES = ("local", "remote")
RIGID_TOLERANCE = 1e-6  # |R^T R - I| of a pose a client sends (a 16-digit JSON matrix is exact to ~1e-15)
SERVICE = "service"  # the principal of transitions the executor takes itself

Publish = Callable[[str, dict], None]


@dataclass
class _Running:
    job: str
    control: JobControl = field(default_factory=JobControl)


@dataclass
class _JobStages:
    """What one job's stages hand each other (request, skill, localisation, grasp, trajectory)."""

    req: dict
    inline: bool
    options: dict
    info: dict
    skill: dict | None = None
    loc: Any = None
    grasp: Any = None
    traj: Any = None
    grasp_json: dict | None = None


class _Progress:
    """Maps stage-local fractions onto a job percentage that never decreases."""

    def __init__(self, job: str, stages: tuple[str, ...], publish: Publish, min_interval: float):
        total = sum(STAGE_WEIGHTS[s] for s in stages)
        self.job = job
        self.base: dict[str, float] = {}
        acc = 0.0
        for s in stages:
            self.base[s] = acc
            acc += 100.0 * STAGE_WEIGHTS[s] / total
        self.span = {s: 100.0 * STAGE_WEIGHTS[s] / total for s in stages}
        self.percent = 0.0
        self.stage = stages[0]
        self.last_message = ""
        self._publish = publish
        self._min_interval = min_interval
        self._last_t = 0.0

    def enter(self, stage: str, message: str) -> None:
        self.stage = stage
        self.last_message = ""
        self.report(0.0, message, force=True)

    def leave(self, stage: str) -> None:
        """End of a stage: its last message (the stage's own summary, which the rate limit may
        have held back) is always published, at the stage's final percentage."""
        msg = self.last_message if self.last_message and self.last_message != f"{stage} started" else ""
        self.report(1.0, msg or f"{stage} done", force=True)

    def report(self, fraction: float, message: str, force: bool = False) -> None:
        pct = min(100.0, self.base[self.stage] + self.span[self.stage] * fraction)
        pct = max(self.percent, round(pct, 2))
        now = time.monotonic()
        if message:
            self.last_message = message
        if not force and (pct == self.percent or now - self._last_t < self._min_interval):
            return
        self.percent, self._last_t = pct, now
        self._publish(f"jobs/{self.job}/progress",
                      {"job": self.job, "stage": self.stage, "percent": pct, "message": message,
                       "t": time.time()})

    def finish(self, message: str) -> None:
        self.percent = 100.0
        self._publish(f"jobs/{self.job}/progress",
                      {"job": self.job, "stage": "done", "percent": 100.0, "message": message, "t": time.time()})


def _find_malloc_trim() -> Callable[[int], int] | None:
    try:
        return ctypes.CDLL(None).malloc_trim  # glibc; absent on musl and macOS
    except (OSError, AttributeError):
        return None


_MALLOC_TRIM = _find_malloc_trim()


def release_free_heap() -> bool:
    """Give the heap memory that is free back to the operating system (glibc ``malloc_trim``).

    A job allocates tens of MB of short-lived native buffers (depth frames, point clouds,
    k-d trees, trajectories) from several threads, and glibc keeps what they free in its arenas.
    Measured with ``cell bench soak --memory-report`` (100 jobs): the resident size between jobs
    is ~28 MB lower with this than without (437 against 465 MB); neither grows over the jobs.
    Called by the executor thread after a job is final, when the arm is at rest; a no-op where
    the C library has no ``malloc_trim``.

    Returns
    -------
    bool
        Whether ``malloc_trim`` was available and called.
    """
    if _MALLOC_TRIM is None:
        return False
    _MALLOC_TRIM(0)
    return True


class _Journal:
    """The ordered writer: items are persisted, then published, in the order they were put.

    An item is ``(records, publishes, done)``: store records (``Store.write_batch``), then
    ``publish(suffix, payload)`` calls, then an optional callback. Items waiting together are
    committed in one transaction (group commit), so a slow disk delays but does not back up
    the cell. A persistence failure (:class:`StorageError`) has already faulted the cell through
    the store's ``on_error``; the publications go out anyway, so the fault reaches the clients.
    """

    def __init__(self, store: Store, publish: Publish, max_batch: int):
        self._store = store
        self._publish = publish
        self._max_batch = max_batch
        self.q: queue.Queue = queue.Queue()
        self.thread: threading.Thread | None = None
        self.beat = time.monotonic()

    def start(self) -> None:
        t = threading.Thread(target=self._run, name="cell-journal", daemon=True)
        t.start()  # then published: supervision must never see it registered and not yet running
        self.thread = t

    def put(self, records: list[tuple], publishes: list[tuple[str, dict]], done=None) -> None:
        self.q.put((records, publishes, done))

    def _run(self) -> None:
        while True:
            items = [self.q.get()]
            while len(items) < self._max_batch:
                try:
                    items.append(self.q.get_nowait())
                except queue.Empty:
                    break
            self.beat = time.monotonic()
            stop = None in items
            items = items[:items.index(None)] if stop else items
            records = [r for it in items for r in it[0]]
            if records:
                try:
                    self._store.write_batch(records)
                except StorageError:
                    pass  # the store's on_error faulted the cell; the clients must still see it
            for _, publishes, done in items:
                for suffix, payload in publishes:
                    try:
                        self._publish(suffix, payload)
                    except Exception:  # a publisher failing must not end the journal
                        log.error("publish %s failed: %s", suffix, traceback.format_exc(limit=2))
                if done is not None:
                    done()
            if stop:
                return

    def flush(self, timeout: float) -> None:
        ev = threading.Event()
        self.q.put(([], [], ev.set))
        ev.wait(timeout)

    def close(self, timeout: float) -> None:
        self.q.put(None)
        if self.thread is not None and self.thread.is_alive():
            self.thread.join(timeout)


class JobExecutor:
    """Runs jobs; every public method is safe to call from Zenoh callback threads.

    Parameters
    ----------
    stages : CellStages
    store : Store
    publish : callable
        ``publish(suffix, payload)``, non-blocking (the API's outbox).
    config : JobsConfig
        ``config/cell.yaml`` ``jobs``.
    control : ControlConfig
        ``config/cell.yaml`` ``control``.
    starting : bool
        The stages are still being built (the service's start-up worker,
        :class:`cell.service.shell.CellService`): ``reset``, ``start``, submissions, teach and
        preview are refused by name (``starting``) until :meth:`stages_ready`, and the state
        says ``startup: {"state": "starting"}``; stop and abort are served as always.
    """

    def __init__(self, stages: CellStages, store: Store, publish: Publish, config: JobsConfig,
                 sm: StateMachine | None = None, *, control: ControlConfig, starting: bool = False):
        self.stages = stages
        self.store = store
        self.cfg = config
        self.ccfg = control
        self._publish = publish
        self._journal = _Journal(store, publish, control.journal_batch)
        self._storage_error: str | None = None
        # --- boot: whatever the cell did before, it comes up stopped (docs/safety.md) --------
        prev = store.load_cell_state()
        interrupted = store.mark_interrupted()
        self._restore_held = bool(prev and (prev["held"] or prev["state"] in HOLD_STATES))
        self.control = dict(prev["control"]) if prev else {
            "mode": control.initial_mode, "owner": control.initial_owner or None, "since": time.time()}
        detail = {"reason": "restarted", "previous": prev["state"] if prev else None,
                  "held": self._restore_held, "recovered_interrupted": [r["job"] for r in interrupted]}
        self.sm = sm or StateMachine("stopped", detail)
        self.sm.set_extra("control", dict(self.control))
        # start-up: "starting" until the stages are built, then "ready" (or "failed", with the code)
        self.startup: dict = {"state": "starting" if starting else "ready"}
        self.sm.set_extra("startup", dict(self.startup))
        self.sm.add_listener(self._on_transition)
        self._cond = threading.Condition(self.sm.lock)
        store.on_error = self._storage_failed
        self._running: _Running | None = None
        self._starting = False
        self._armed = False  # auto-start: armed by an explicit start, never by a boot
        self._queue_dirty = True
        self._closed = False
        self._last_heartbeat = time.monotonic()
        self._heartbeat_principal: str | None = None
        self._unsaved: dict[str, dict] = {}  # job -> result that storage could not take
        self._lost_reported: set[str] = set()
        self._beats = {"executor": time.monotonic(), "monitor": time.monotonic()}
        self._threads: dict[str, threading.Thread] = {}
        self.last_halt: tuple[float, str] | None = None  # (perf_counter, how) of the last driver halt
        self.last_result: dict | None = None
        self._save_state()
        self.event("restart", "service started: stopped until an explicit reset and start",
                   previous=detail["previous"], held=self._restore_held, reason="restarted")
        self._journal.put([], [("state", self.sm.snapshot())])
        for res in interrupted:
            self._journal.put([], [(f"jobs/{res['job']}/result", res)])
            self.event("job", res["message"], res["job"], status="interrupted", error="interrupted")

    # --- lifecycle ------------------------------------------------------------------------
    def start(self) -> None:
        self._journal.start()
        self._spawn("executor")
        self._spawn("monitor")

    def stages_ready(self, elapsed_s: float) -> None:
        """The start-up worker built the stages (``elapsed_s`` after the service opened):
        commands that need them are served from now on; the state is published again."""
        with self._cond:
            self.startup = {"state": "ready", "elapsed_s": round(float(elapsed_s), 3)}
            self.sm.set_extra("startup", dict(self.startup))
            snap = self.sm.snapshot()
        self.event("startup", f"stages ready after {elapsed_s:.2f} s", elapsed_s=round(float(elapsed_s), 3))
        self._publish_ordered("state", {**snap, "trigger": "ready", "previous": snap["state"]})

    def startup_failed(self, code: str, message: str) -> None:
        """The start-up worker failed with ``code``: the stages will not come up in this
        process. Commands that need them are refused (``startup_failed``) and the cell faults
        with ``code`` (from any state a fault may enter; the event is recorded in any case)."""
        with self._cond:
            self.startup = {"state": "failed", "error": code, "message": message[:300]}
            self.sm.set_extra("startup", dict(self.startup))
        self._fault(None, code, f"start-up failed: {message}")

    def _require_ready(self, what: str) -> None:
        """Refuse ``what`` by name while the stages are not built (see ``starting``)."""
        st = self.startup  # one attribute read: the worker swaps the dict, never edits it
        if st["state"] == "starting":
            raise Starting(f"'{what}' refused: the cell is still starting (its stages are being built); "
                           "retry when the state's startup says ready", command=what)
        if st["state"] == "failed":
            raise StartupFailed(f"'{what}' refused: the cell's start-up failed ({st['error']}: {st['message']}); "
                                "restart the service", command=what, error=st["error"])

    def _spawn(self, name: str) -> None:
        target = {"executor": self._loop, "monitor": self._monitor}[name]
        self._beats[name] = time.monotonic()
        t = threading.Thread(target=target, name=f"cell-{name}", daemon=True)
        # registered only once it runs: the other worker's supervision (_check_workers) reads
        # _threads without a lock, and a registered thread not yet started is not alive -- on a
        # loaded machine the executor saw the monitor in that window and faulted worker_lost
        t.start()
        self._threads[name] = t
        # and reported lost again only from then on: while a restart (clearing) starts the new
        # thread, the dead one is still registered, and the monitor's check in that window
        # faulted worker_lost a second time (the cell stayed in fault after reset, under load)
        self._lost_reported.discard(name)

    def close(self, timeout: float = 5.0) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify_all()
        self._halt("stop")  # a controlled stop of whatever moves; the job ends cancelled
        for t in self._threads.values():
            if t.is_alive() and t is not threading.current_thread():
                t.join(timeout)
        self._journal.close(timeout)

    def flush(self, timeout: float | None = None) -> None:
        """Wait (up to ``timeout``, default ``control.call_timeout_s``) until everything
        journalled so far is persisted and handed to ``publish``. API calls end with it, so a
        reply follows the persistence and publication of what the call did."""
        self._journal.flush(self.ccfg.call_timeout_s if timeout is None else timeout)

    @contextmanager
    def _locked(self):
        """The state-machine lock within ``control.call_timeout_s``, else :class:`Busy`."""
        if not self.sm.lock.acquire(timeout=self.ccfg.call_timeout_s):
            raise Busy(f"the state machine was not free within {self.ccfg.call_timeout_s} s")
        try:
            yield
        finally:
            self.sm.lock.release()

    # --- events out (persist, then publish, in order: the journal) ------------------------
    def _held_flag(self) -> bool:
        st = self.sm.state
        return st in HOLD_STATES or (st == "stopped" and self._restore_held)

    def _save_state(self) -> None:
        self._journal.put([("cell_state", self.sm.state, self.sm.job, self._held_flag(),
                            dict(self.sm.detail), dict(self.control))], [])

    def _on_transition(self, tr: Transition) -> None:
        """Listener, under the state-machine lock: enqueue only."""
        principal = tr.principal or SERVICE
        snap = {"state": tr.target, "job": tr.job, "since": tr.since, "detail": tr.detail,
                "held": self.sm.held, "trigger": tr.trigger, "previous": tr.source,
                "control": dict(self.control), "principal": principal}
        ev = {"kind": "transition", "t": tr.since, "job": tr.job, "trigger": tr.trigger,
              "from": tr.source, "to": tr.target, "detail": tr.detail, "principal": principal}
        # whatever a client saw must survive a crash: the rows first, then the publication
        self._journal.put([("event", "transition", ev, tr.job),
                           ("cell_state", tr.target, tr.job, self._held_flag(), dict(tr.detail),
                            dict(self.control))],
                          [("state", snap), ("events", ev)])

    def event(self, kind: str, message: str, job: str | None = None, principal: str = SERVICE,
              **extra) -> None:
        """Persist, then publish, a warning, fault, command or job event."""
        ev = {"kind": kind, "t": time.time(), "job": job, "message": message, "principal": principal, **extra}
        self._journal.put([("event", kind, ev, job)], [("events", ev)])

    def _publish_ordered(self, suffix: str, payload: dict) -> None:
        self._journal.put([], [(suffix, payload)])

    # --- the stop path: no lock ---------------------------------------------------------------
    def halt(self, how: str) -> None:
        """The level-0 stop path, for the API's stop lane: the driver stop of ``how`` ("stop" or
        "abort"), with no lock taken. :meth:`command` follows with the transition."""
        if how not in ("stop", "abort"):
            raise ValueError(f"halt is 'stop' or 'abort', not {how!r}")
        self._halt(how)

    def _halt(self, how: str) -> None:
        """Reach the driver first (lock hierarchy level 0): the job's halt hooks and the
        stages' ``stop_motion``. ``how``: "abort" (category 1) or "stop" (category 2)."""
        run = self._running  # one attribute read: no lock
        self.last_halt = (time.perf_counter(), how)
        if run is not None:
            try:
                run.control.request(how)
            except Exception:
                log.error("halt hook failed: %s", traceback.format_exc(limit=3))
        try:
            stop = getattr(self.stages, "stop_motion", None)
            if stop is not None:
                stop(how)
        except Exception:
            log.error("stop_motion failed: %s", traceback.format_exc(limit=3))

    def _at_rest(self) -> bool:
        fn = getattr(self.stages, "at_rest", None)
        return True if fn is None else bool(fn())

    def _settle(self) -> None:
        """``stopping``/``aborting`` -> ``stopped``/``aborted`` once no job runs and the driver
        reports the arm at rest (PackML SC of the transient states)."""
        with self._cond:
            if (self.sm.state in ("stopping", "aborting") and self._running is None
                    and not self._starting and self._at_rest()):
                self.sm.fire("next", detail={**self.sm.detail, "at_rest": True})
                self._cond.notify_all()

    # --- failures -------------------------------------------------------------------------------
    def _storage_failed(self, err: StorageError) -> None:
        """The store's ``on_error`` (any thread, no level-1 lock held): stop the arm, fault.
        An error of a write that ran before the last recovery (``reset`` probed the storage
        good since) reaches here late, from another thread: it does not fault the cell again."""
        gen = getattr(err, "generation", None)
        if gen is not None and gen < getattr(self.store, "generation", 0):
            log.warning("stale storage error from before the last recovery: %s", err.message)
            return
        first = self._storage_error is None
        self._storage_error = err.message
        if first:
            log.error("storage failure: %s", err.message)
        self._halt("abort")
        with self._cond:
            if self.sm.state not in ("fault", "aborting", "aborted"):
                self.sm.fire("fault", detail={"error": "storage_error", "message": err.message[:300],
                                              "job": self.sm.job})
            self._armed = False
            self._cond.notify_all()

    def _fault(self, job: str | None, code: str, message: str, halt: str = "abort") -> None:
        self._halt(halt)
        self.event("fault", message, job, code=code)
        with self._cond:
            if self.sm.state not in ("fault", "aborting", "aborted"):
                self.sm.fire("fault", detail={"job": job, "error": code, "message": message[:300]})
            self._armed = False
            self._cond.notify_all()

    def _worker_lost(self, name: str) -> None:
        if name in self._lost_reported:
            return
        self._lost_reported.add(name)
        msg = f"worker thread '{name}' is lost"
        log.error(msg)
        self._fault(self.sm.job, "worker_lost", msg)
        if name == "journal":  # nobody would publish the fault: publish it here
            self._publish("state", self.sm.snapshot())
            self._publish("events", {"kind": "fault", "t": time.time(), "job": None, "message": msg,
                                     "code": "worker_lost", "principal": SERVICE})

    def _check_workers(self, me: str) -> None:
        if self._closed:
            return
        for name in ("executor", "monitor"):
            t = self._threads.get(name)
            if name != me and t is not None and not t.is_alive():
                self._worker_lost(name)
        jt = self._journal.thread
        if jt is not None and not jt.is_alive():
            self._worker_lost("journal")

    # --- API entry points -------------------------------------------------------------------
    def _reply(self, name: str, previous: str) -> dict:
        snap = self.sm.snapshot()
        return {"ok": True, "state": snap["state"], "previous": previous, "command": name,
                "held": snap["held"], "control": dict(self.control)}

    def _require_owner(self, what: str, principal: str) -> None:
        owner = self.control.get("owner")
        if owner != principal:
            raise NotInControl(f"'{what}' needs the point of control: {self.control['mode']} control is held by "
                               f"{owner or 'nobody'}, not {principal}", owner=owner, mode=self.control["mode"])

    def command(self, name: str, principal: str = "anonymous") -> dict:
        """Run a PackML command; returns the command reply or raises the named refusal.

        ``stop`` and ``abort`` reach the driver before anything else, without a lock; the
        transition (``stopping``/``aborting``) and its persistence follow."""
        if name not in COMMANDS:
            raise UnknownCommand(f"unknown command '{name}' (commands: {', '.join(COMMANDS)})")
        if name in ("stop", "abort"):
            self._halt(name)
        elif name in ("reset", "start", "unhold"):
            self._require_ready(name)
        if name == "start":
            return self._start_command(principal)
        if name == "reset" and self._storage_error is not None:
            # Storage first, before the transition to clearing is journaled: a write still
            # failing on the old file would fault the cell again in the middle of clearing.
            # Refused (storage_error) while the storage is still bad; no lock held.
            self.store.probe()
        with self._locked():
            previous = self.sm.state
            if name in ("stop", "abort"):
                run = self._running
                self.sm.fire(name, detail={"job": self.sm.job or (run.job if run else None)},
                             principal=principal)
                self._armed = False
            elif name == "reset":
                self.sm.check("reset", "idle" if previous == "stopped" else None)
                if not self._at_rest() or self._running is not None:
                    raise RobotMoving(f"'reset' refused in '{previous}': the arm or a job is still moving",
                                      state=previous)
                if previous == "stopped":
                    self.sm.fire("reset", to="held" if self._restore_held else "idle", principal=principal)
                    self._restore_held = False
                    self._queue_dirty = True
                else:
                    self.sm.fire("reset", principal=principal, detail={"cleared": self.sm.detail})
            elif name == "hold":
                self.sm.fire("hold", principal=principal,
                             detail={"job": self.sm.job} if self.sm.job else {})
            elif name == "unhold":
                self.sm.check("unhold")
                self._require_owner("unhold", principal)
                job = self.sm.job
                self.sm.fire("unhold", principal=principal, detail={"job": job} if job else {})
                if job is None:  # nothing paused: unholding ends at once
                    self.sm.fire("next", to="idle", principal=principal)
                    self._queue_dirty = True
            self._cond.notify_all()
            reply = self._reply(name, previous)
        if name in ("stop", "abort"):
            # The driver has its stop already; the reply waits (bounded) for the arm at rest.
            self._settle()
            self._wait_while(("stopping", "aborting"), self.ccfg.call_timeout_s)
        elif name == "reset" and reply["state"] == "clearing":
            self._clear()  # in the caller's thread, no lock held: probes the storage
        reply["state"] = self.sm.state
        self.flush()
        return reply

    def _wait_while(self, states: tuple[str, ...], timeout: float) -> None:
        deadline = time.monotonic() + timeout
        with self._cond:
            while self.sm.state in states:
                left = deadline - time.monotonic()
                if left <= 0:
                    return
                self._cond.wait(min(left, self.ccfg.monitor_period_s))

    def _start_command(self, principal: str) -> dict:
        with self._locked():
            previous = self.sm.state
            self.sm.check("start", PIPELINE[0])
            self._require_owner("start", principal)
            if self._running is not None or self._starting:
                raise InvalidState("a job is already running", state=self.sm.state, command="start")
        run = self._try_start(principal, explicit=True)
        with self._locked():
            if run is None:
                if not self.cfg.auto_start:
                    raise NoJobQueued("no job is queued")
                if self.sm.state != "idle":
                    raise InvalidState(f"'start' not allowed in state '{self.sm.state}'",
                                       state=self.sm.state, command="start")
            if self.cfg.auto_start:
                self._armed = True
            reply = self._reply("start", previous)
            reply["auto_start"] = self._armed
        self.event("command", "start" + (" (auto-start armed)" if self._armed else ""), principal=principal,
                   command="start", job=run.job if run else None)
        self.flush()
        return reply

    def set_control(self, mode: str, principal: str) -> dict:
        """Take the point of control: ``mode`` "local" (pendant) or "remote" (MES). Only the
        owner may start motion or unhold; anyone authorised may stop or abort."""
        if mode not in CONTROL_MODES:
            raise InvalidControlMode(f"control mode must be one of {CONTROL_MODES}, not {mode!r}", mode=mode)
        with self._locked():
            previous = dict(self.control)
            if previous.get("owner") != principal:
                self._armed = False  # a new owner starts motion only by its own start
            self.control = {"mode": mode, "owner": principal, "since": time.time()}
            self.sm.set_extra("control", dict(self.control))
            self._last_heartbeat = time.monotonic()  # the pendant's watchdog starts now
            snap = self.sm.snapshot()
            self._save_state()
        self.event("control", f"{principal} took {mode} control", principal=principal,
                   mode=mode, previous=previous)
        self._publish_ordered("state", {**snap, "trigger": "control", "previous": snap["state"]})
        self.flush()
        return {"ok": True, "control": dict(self.control), "state": snap["state"]}

    def take_control_and_start(self, principal: str, mode: str = "remote") -> dict:
        """In-process tools (``cell run-sim``, benches, tests) acting as the operator after a
        boot: take ``mode`` control, ``reset`` the stopped cell, ``start`` (arms auto-start)."""
        self.set_control(mode, principal)
        if self.sm.state == "stopped":
            self.command("reset", principal)
        return self.command("start", principal)

    def pendant_heartbeat(self, principal: str) -> dict:
        """The pendant's sign of life while a browser event stream is connected (no lock)."""
        self._last_heartbeat = time.monotonic()
        self._heartbeat_principal = principal
        return {"ok": True, "t": time.time(), "mode": self.control["mode"], "principal": principal,
                "timeout_s": self.ccfg.pendant_timeout_s}

    def health(self) -> dict:
        """Workers, storage, state and the driver side (setpoints the controller received)."""
        now = time.monotonic()
        workers = {}
        for name in ("executor", "monitor"):
            t = self._threads.get(name)
            workers[name] = {"alive": bool(t is not None and t.is_alive()),
                             "last_beat_s": round(now - self._beats.get(name, now), 3)}
        jt = self._journal.thread
        workers["journal"] = {"alive": bool(jt is not None and jt.is_alive()),
                              "last_beat_s": round(now - self._journal.beat, 3),
                              "backlog": self._journal.q.qsize()}
        robot = getattr(self.stages, "robot_health", None)
        return {"workers": workers,
                "storage": {"ok": self._storage_error is None, "error": self._storage_error},
                "state": self.sm.state, "job": self.sm.job, "control": dict(self.control),
                "startup": dict(self.startup), "auto_start_armed": self._armed,
                # the job the executor thread still winds down (reset is refused until it is None)
                "running": getattr(self._running, "job", None),
                "pendant": {"last_heartbeat_s": round(now - self._last_heartbeat, 3),
                            "principal": self._heartbeat_principal},
                "robot": robot() if robot is not None else None}

    def submit(self, request: dict, principal: str = "anonymous") -> dict:
        """Accept a validated ``job_submit`` request; returns the ``job_accept`` reply."""
        self._require_ready("jobs/submit")
        obj = request["object"]
        if obj not in self.stages.objects():
            raise UnknownObject(f"object '{obj}' is not known to this cell (known: {self.stages.objects()})",
                                object=obj)
        demo = request["demo"]
        if isinstance(demo, str):
            self.store.get_demo(demo)  # raises unknown_demo
            demo_ref = demo
        else:
            if demo["object"] != obj:
                raise UnknownObject(f"inline demonstration is of '{demo['object']}', the job of '{obj}'")
            demo_ref = "inline"
        job_id = request.get("job") or f"job-{uuid.uuid4().hex[:12]}"
        if "job" not in request and self.store.count_queued() >= self.cfg.max_queue:
            raise QueueFull(f"{self.cfg.max_queue} jobs already queued")
        canonical = {**request, "job": job_id}
        if "job" in request:
            try:
                existing = self.store.get_job(job_id)
            except CellError:
                existing = None
            if existing is None and self.store.count_queued() >= self.cfg.max_queue:
                raise QueueFull(f"{self.cfg.max_queue} jobs already queued")
        rec, created = self.store.submit_job(job_id, obj, demo_ref, canonical, principal)
        if created:
            self.event("job", "accepted", job_id, principal=principal, status="queued")
            self._wake_queue()
        self.flush()
        reply = {"ok": True, "job": job_id, "status": rec.status, "duplicate": not created}
        if rec.status in FINAL_STATUSES and rec.result is not None:
            reply["result"] = rec.result  # a client waiting on a final job returns at once
        return reply

    def _wake_queue(self) -> None:
        with self._cond:
            self._queue_dirty = True
            self._cond.notify_all()

    def cancel(self, job_id: str, principal: str = "anonymous") -> dict:
        rec = self.store.get_job(job_id)
        if rec.status in FINAL_STATUSES:
            raise JobFinished(f"job '{job_id}' already {rec.status}", job=job_id, status=rec.status)
        if rec.status == "queued":
            result = {"job": job_id, "status": "cancelled", "grasp": None, "timings": {},
                      "error": None, "message": f"cancelled before it started (by {principal})"}
            if self.store.cancel_queued(job_id, result):
                self._publish_ordered(f"jobs/{job_id}/result", result)
                self.event("job", "cancelled", job_id, principal=principal, status="cancelled")
                self.flush()
                return {"ok": True, "job": job_id, "status": "cancelled"}
        run = self._running
        if run is not None and run.job == job_id:
            self.event("job", "cancel requested", job_id, principal=principal, status="running")
            run.control.request("cancel")
            with self._cond:
                self._cond.notify_all()  # a held job ends now
        return {"ok": True, "job": job_id, "status": "running"}

    def job_status(self, job_id: str) -> dict:
        rec = self.store.get_job(job_id)
        return {**rec.status_dict(), "result": rec.result}

    def preview(self, request: dict) -> dict:
        """``cell/<id>/preview`` (validated ``preview_request``): the plan and escape stages of the
        cell's own planner for a stored demo (its stored skill) or a demonstration (read as the
        teach stage would, not stored), at ``object2base`` or where the part is found now.
        Nothing moves and nothing is stored; the state does not change.

        Raises
        ------
        InvalidPayload
            ``object2base`` is not a rigid transform.
        """
        self._require_ready("preview")
        o2b = request.get("object2base")
        if o2b is not None:
            o2b = np.asarray(o2b, float).reshape(4, 4)
            if (not np.allclose(o2b[3], [0.0, 0.0, 0.0, 1.0])
                    or not np.allclose(o2b[:3, :3].T @ o2b[:3, :3], np.eye(3), atol=RIGID_TOLERANCE)
                    or np.linalg.det(o2b[:3, :3]) <= 0):
                raise InvalidPayload("object2base is not a rigid transform (rotation + translation, last row 0 0 0 1)")
        demo = request["demo"]
        ctx = StageContext(f"preview-{uuid.uuid4().hex[:10]}", lambda f, m: None)
        if isinstance(demo, str):
            out = self.stages.preview(ctx, skill=self.store.get_demo(demo)["skill"], object2base=o2b)
        else:
            out = self.stages.preview(ctx, demo=demo, object2base=o2b)
        return {"demo": demo if isinstance(demo, str) else demo.get("id"), **out}

    def teach(self, demo: dict, principal: str = "anonymous") -> dict:
        """Teach request (validated ``teach_request``): idle -> teach -> idle; returns the reply."""
        self._require_ready("teach")
        demo_id = demo.get("id") or f"demo-{uuid.uuid4().hex[:10]}"
        if self.store.has_demo(demo_id):
            old = self.store.get_demo(demo_id)
            if old["demo"] == demo:
                return {"ok": True, "demo": demo_id, "object": old["object"], "kind": old["kind"],
                        "created": old["created"], "skill": old["skill"]}
            raise DemoExists(f"demo id '{demo_id}' is taken by a different demonstration", demo=demo_id)
        with self._locked():
            if self._starting:
                raise InvalidState("a job is starting", state=self.sm.state, command="teach")
            self.sm.fire("teach", job=None, detail={"demo": demo_id}, principal=principal)
        ctx = StageContext(demo_id, lambda f, m: None)
        try:
            skill = self.stages.teach(demo, ctx)
            row = self.store.add_demo(demo_id, demo["object"], demo["kind"], demo, skill)
        except BaseException as e:
            self._end_teach_request("end", {"demo": demo_id, "error": getattr(e, "code", "error")}, principal)
            raise
        self._end_teach_request("next", {"demo": demo_id}, principal)
        return {"ok": True, "demo": demo_id, "object": row["object"], "kind": row["kind"],
                "created": row["created"], "skill": skill}

    def _end_teach_request(self, trigger: str, detail: dict, principal: str) -> None:
        """teach -> idle; a hold that came in meanwhile -> held; a stop/abort settles itself."""
        with self._cond:
            if self.sm.state == "teach" and self._running is None:
                self.sm.fire(trigger, to="idle", detail=detail, principal=principal)
            elif self.sm.state == "holding" and self._running is None:
                self.sm.fire("end", detail=detail, principal=principal)
            self._queue_dirty = True
            self._cond.notify_all()
        self.flush()

    def ensure_demo(self, demo: dict) -> None:
        """Store a built-in demo at start-up (no state change) if it is not there yet."""
        if not self.store.has_demo(demo["id"]):
            skill = self.stages.teach(demo, StageContext(demo["id"], lambda f, m: None))
            self.store.add_demo(demo["id"], demo["object"], demo["kind"], demo, skill)

    # --- starting a job -------------------------------------------------------------------------
    def _try_start(self, principal: str, explicit: bool) -> "_Running | None":
        """Claim the oldest queued job and fire ``start`` (the store's I/O outside the lock)."""
        with self._cond:
            if (self.sm.state != "idle" or self._running is not None or self._starting or self._closed
                    or not (explicit or self._armed)):
                return None
            self._starting = True
            self._queue_dirty = False
        job = None
        try:
            for jid in self.store.queued_jobs():
                if self.store.claim_job(jid):
                    job = jid
                    break
            if job is None:
                return None
            rec = self.store.get_job(job)
            first = STAGE_NAMES[0] if isinstance(rec.request["demo"], dict) else PIPELINE[0]
            self.store.update_job(job, stage=first)
            with self._cond:
                if self.sm.state == "idle" and (explicit or self._armed) and not self._closed:
                    self._running = _Running(job)
                    self.sm.fire("start", to=first, job=job, principal=principal,
                                 detail={"job": job, "auto": not explicit})
                    self._cond.notify_all()
                    started, job = self._running, None
                    return started
            return None
        finally:
            if job is not None:  # claimed but not started (a stop or hold came in between)
                try:
                    self.store.unclaim_job(job)
                except StorageError:
                    pass
            with self._cond:
                self._starting = False
                self._cond.notify_all()

    # --- the worker -------------------------------------------------------------------------
    def _loop(self) -> None:
        tick = self.ccfg.monitor_period_s
        freed_at = None  # monotonic end of the last job whose freed heap is still held
        while True:
            self._beats["executor"] = time.monotonic()
            self._check_workers("executor")
            with self._cond:
                if self._closed:
                    return
                want = (self.cfg.auto_start and self._armed and self._queue_dirty
                        and self.sm.state == "idle" and self._running is None)
                run = self._running
                idle = run is None and not want
                if idle:
                    self._cond.wait(tick)
            if idle:
                # Idle since a job for release_heap_idle_s (no lock held, no job running, the arm
                # at rest): give its freed heap back now. Right after each job instead, a job
                # following at once faulted every page in again (docs/service.md "Memory").
                if freed_at is not None and time.monotonic() - freed_at >= self.cfg.release_heap_idle_s:
                    freed_at = None
                    release_free_heap()
                continue
            if run is None:
                try:
                    run = self._try_start(self.control.get("owner") or SERVICE, explicit=False)
                except CellError:
                    run = None  # storage faults are handled by the store's on_error
                if run is None:
                    continue
            try:
                self._run(run)
            finally:
                with self._cond:
                    self._running = None
                    self._queue_dirty = True
                    self._cond.notify_all()
                self._settle()
            run = None  # the job's frames, clouds and plans are garbage from here on
            if self.cfg.release_heap_after_job:
                freed_at = time.monotonic()  # given back once the cell idles (above)

    def _monitor(self) -> None:
        period = self.ccfg.monitor_period_s
        while not self._closed:
            time.sleep(period)
            self._beats["monitor"] = time.monotonic()
            try:
                self._settle()
                self._check_workers("monitor")
                self._pendant_watchdog()
            except Exception:
                log.error("monitor: %s", traceback.format_exc(limit=3))

    def _pendant_watchdog(self) -> None:
        if self.control.get("mode") != "local":
            return
        if time.monotonic() - self._last_heartbeat <= self.ccfg.pendant_timeout_s:
            return
        state = self.sm.state
        moving = state in MOTION_STATES or not self._at_rest()
        if not moving or state in ("stopping", "stopped", "aborting", "aborted", "fault"):
            return
        self._halt("stop")
        with self._cond:
            if self.sm.state in ("idle",) + JOB_STATES + HOLD_STATES:
                self.sm.fire("stop", detail={"reason": "pendant_lost", "job": self.sm.job},
                             principal="watchdog")
                self._armed = False
        self.event("warning", f"no pendant heartbeat for {self.ccfg.pendant_timeout_s} s in local "
                   "control while the arm moved: stopped", self.sm.job, principal="watchdog",
                   code="pendant_lost")

    def _clear(self) -> None:
        """``clearing``: restart lost workers, check the storage, settle the jobs the failure
        left ``running``; then ``stopped`` (or back to ``fault``)."""
        try:
            for name in ("executor", "monitor"):
                t = self._threads.get(name)
                if t is None or not t.is_alive():
                    self._spawn(name)
            if self._journal.thread is None or not self._journal.thread.is_alive():
                self._journal.start()
                self._lost_reported.discard("journal")
            self.store.probe()
            for job, result in list(self._unsaved.items()):
                self.store.update_job(job, status=result["status"], message=result["message"], result=result)
                self._unsaved.pop(job, None)
            for res in self.store.mark_interrupted(message="the job was cut off by a fault"):
                self._publish_ordered(f"jobs/{res['job']}/result", res)
                self.event("job", res["message"], res["job"], status="interrupted", error="interrupted")
            self._storage_error = None
            self.stages.recover()  # the driver re-armed, or its error keeps the cell in fault
            with self._cond:
                if self.sm.state == "clearing":
                    self.sm.fire("next", detail={"cleared": True})
        except StorageError:
            pass  # on_error faulted the cell again
        except DriverError as e:
            log.warning("clearing: the robot did not re-arm: %s", e)
            with self._cond:
                if self.sm.state == "clearing":
                    self.sm.fire("fault", detail={"error": e.code, "message": str(e)})
        except Exception as e:
            log.error("clearing failed: %s", traceback.format_exc(limit=3))
            with self._cond:
                if self.sm.state == "clearing":
                    self.sm.fire("fault", detail={"error": "clear_failed", "message": f"{type(e).__name__}: {e}"})

    def _advance(self, run: "_Running", current: str, stage: str) -> None:
        """From stage ``current`` to ``stage`` (or "idle" at the end), through a hold: at this
        stage boundary ``holding`` becomes ``held`` and the job waits for ``unhold``."""
        with self._cond:
            while True:
                st = self.sm.state
                if run.control.abort.is_set() or run.control.cancel.is_set():
                    raise JobCancelled(run.control.how or "cancelled", how=run.control.how or "cancel")
                if st == current:
                    self.sm.fire("next", to=stage, job=run.job if stage != "idle" else None,
                                 detail={"last_job": run.job} if stage == "idle" else {})
                    return
                if st == "holding":
                    if stage == "idle":
                        self.sm.fire("end", job=None, detail={"last_job": run.job, "status": "succeeded"})
                        return
                    self.sm.fire("next", to="held", detail={"job": run.job, "paused_before": stage})
                elif st == "held":
                    if self._closed:
                        raise JobCancelled("service closing", how="stop")
                    self._cond.wait(self.ccfg.monitor_period_s)
                elif st == "unholding":
                    self.sm.fire("next", to=stage, job=run.job if stage != "idle" else None,
                                 detail={"resumed": run.job})
                    return
                else:
                    raise JobCancelled("the cell left the job's stage", how=run.control.how or "stop")

    def _run(self, run: "_Running") -> None:
        job = run.job
        status, error, message = "failed", "internal_error", "not started"
        timings: dict[str, float] = {}
        info: dict[str, Any] = {}
        grasp_json = None
        current = "start"
        prog = None
        t_job = time.perf_counter()
        try:
            rec = self.store.get_job(job)
            req = rec.request
            options = req.get("options", {})
            inline = isinstance(req["demo"], dict)
            stages = (STAGE_NAMES[:1] if inline else ()) + PIPELINE
            prog = _Progress(job, stages, self._publish_ordered, self.cfg.progress_min_interval_s)
            ctx = StageContext(job, prog.report, run.control, options)
            status, error, message = "succeeded", None, "grasp executed"
            current = stages[0]
            job_state = _JobStages(req, inline, options, info)
            for i, stage in enumerate(stages):
                # The job row names the stage before the transition is published, so a client that
                # saw the state finds it in the store after a crash (kill -9 right after `execute`).
                self.store.update_job(job, stage=stage, percent=prog.percent)
                if i > 0:
                    self._advance(run, current, stage)
                current = stage
                prog.enter(stage, f"{stage} started")
                ctx.check()
                t0, d0, c0 = time.perf_counter(), ctx.device_s, time.thread_time()
                self._stage_runners[stage](job, job_state, ctx)
                # this thread's CPU time in the stage (steadier than wall time on a shared machine;
                # localise's includes the sim camera's render, which runs in this thread)
                timings[f"{stage}_cpu_ms"] = 1000 * (time.thread_time() - c0)
                if job_state.grasp_json is not None:
                    grasp_json = job_state.grasp_json
                # Time spent waiting for the camera (the sim camera's render) is hardware time,
                # not the stage's compute: booked as capture_ms.
                device = ctx.device_s - d0
                timings[f"{stage}_ms"] = 1000 * (time.perf_counter() - t0 - device)
                if device > 0:
                    timings["capture_ms"] = timings.get("capture_ms", 0.0) + 1000 * device
                prog.leave(stage)
            self._advance(run, current, "idle")
        except StorageError as e:
            status, error, message = "failed", e.code, f"storage failure in {current}: {e.message}"
        except JobCancelled as e:
            how = run.control.how or e.detail.get("how", "cancel")
            status = "aborted" if how == "abort" else "cancelled"
            error = None
            message = {"abort": f"aborted in {current}", "stop": f"stopped in {current}"}.get(
                how, f"cancelled in {current}")
            info["cancel"] = {k: v for k, v in e.detail.items() if isinstance(v, (int, float, str))}
            self._end_if_running(job, {"last_job": job, "status": status})
        except (StageFault, *_driver_errors()) as e:
            if run.control.how is not None:  # the driver reporting the stop we asked for
                status = "aborted" if run.control.how == "abort" else "cancelled"
                error, message = None, f"{run.control.how} in {current}: {e}"
                self._end_if_running(job, {"last_job": job, "status": status})
            else:
                status, error, message = "failed", getattr(e, "code", "stage_fault"), str(e)
                self._fault(job, error, message)
        except CellError as e:  # planning or demonstration failure: the job fails, the cell is fine
            status, error, message = "failed", e.code, e.message
            self._end_if_running(job, {"last_job": job, "status": status, "error": e.code})
        except Exception as e:  # a bug or an unexpected equipment error: stop the cell
            status, error, message = "failed", "internal_error", f"{type(e).__name__}: {e}"
            log.error("job %s: %s", job, traceback.format_exc())
            self._fault(job, error, message)
        timings["total_ms"] = 1000 * (time.perf_counter() - t_job)
        timings["compute_ms"] = sum(timings.get(f"{k}_ms", 0.0) for k in COMPUTE_STAGES)
        result = {"job": job, "status": status, "grasp": grasp_json,
                  "timings": {k: round(v, 3) for k, v in timings.items()},
                  "error": error, "message": message, "stages": info}
        held = info.get("post_rotate", {}).get("held")
        if held is not None:
            result["held"] = held
        percent = 100.0 if status == "succeeded" else (prog.percent if prog else 0.0)
        try:
            self.store.update_job(job, status=status, stage=current if current != "start" else None,
                                  percent=percent, message=message, result=result)
        except StorageError:
            self._unsaved[job] = result  # written when storage is back (clearing)
        if status == "succeeded" and prog is not None:
            prog.finish(message)
        self._publish_ordered(f"jobs/{job}/result", result)
        self.event("job", message, job, status=status, **({"error": error} if error else {}))
        self.last_result = result

    # --- the stages of a job, one runner per entry of STAGES ---------------------------------
    def _run_teach(self, job: str, js: "_JobStages", ctx: StageContext) -> None:
        demo = js.req["demo"]
        js.skill = self.stages.teach(demo, ctx)
        demo_id = demo.get("id") or f"job-{job}"
        if not self.store.has_demo(demo_id):
            self.store.add_demo(demo_id, demo["object"], demo["kind"], demo, js.skill)
        js.info["teach"] = {"demo": demo_id}

    def _run_localise(self, job: str, js: "_JobStages", ctx: StageContext) -> None:
        if not js.inline:
            js.skill = self.store.get_demo(js.req["demo"])["skill"]
        js.loc = self.stages.localise(js.req["object"], ctx)
        js.info["localise"] = js.loc.info()

    def _run_plan(self, job: str, js: "_JobStages", ctx: StageContext) -> None:
        js.grasp = self.stages.plan(js.loc, js.skill, ctx)

    def _run_escape(self, job: str, js: "_JobStages", ctx: StageContext) -> None:
        js.grasp = self.stages.escape(js.loc, js.grasp, ctx)
        js.grasp_json = js.grasp.to_json(js.loc.object2base)

    def _run_trajectory(self, job: str, js: "_JobStages", ctx: StageContext) -> None:
        js.traj = self.stages.trajectory(js.loc, js.grasp, ctx)

    def _run_execute(self, job: str, js: "_JobStages", ctx: StageContext) -> None:
        js.info["execute"] = self.stages.execute(js.traj, ctx)

    def _run_post_rotate(self, job: str, js: "_JobStages", ctx: StageContext) -> None:
        if js.options.get("post_rotate", True):
            rep = js.info["post_rotate"] = self.stages.post_rotate(js.loc, js.grasp, ctx)
        else:
            js.info["post_rotate"] = {"skipped": True}
            return
        held = rep.get("held")  # a physics arm reports whether the part stayed in the gripper
        if held is not None and not held.get("within_slip_limits"):
            where = ("on the table" if held.get("part_on_table") else
                     "out of the gripper" if not held.get("held") else "slipped in the gripper")
            slip = "" if held.get("slip_mm") is None else (
                f" (slip {held['slip_mm']:.1f} mm, {held['slip_deg']:.1f} deg)")
            raise PartDropped(f"the part was not held through the post-grasp rotation: {where}{slip}",
                              held=held)

    @property
    def _stage_runners(self) -> dict[str, Callable[[str, "_JobStages", StageContext], None]]:
        return {name: getattr(self, f"_run_{name}") for name in STAGE_NAMES}

    def _end_if_running(self, job: str, detail: dict) -> None:
        with self._cond:
            if self.sm.state in JOB_STATES + HOLD_STATES:
                self.sm.fire("end", job=None, detail=detail)


def _driver_errors() -> tuple[type, ...]:
    """Robot-driver failures are equipment faults."""
    return (DriverError,)
