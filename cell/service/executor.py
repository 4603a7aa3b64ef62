"""The job executor: one worker thread runs queued jobs through the stages, drives the state
machine, persists every step and publishes progress and results.

It talks to the outside through three narrow things only: a :class:`CellStages` (simulated or
real), a :class:`~cell.service.store.Store` and a ``publish(suffix, payload)`` callable (the
Zenoh API in production, a list in unit tests).
"""

from __future__ import annotations

import threading
import time
import traceback
import uuid
from dataclasses import dataclass, field
from typing import Any, Callable

from cell.errors import CellError

from .config import JobsConfig
from .errors import (DemoExists, InvalidState, JobCancelled, JobFinished, NoJobQueued, QueueFull,
                     StageFault, UnknownObject)
from .stages import CellStages, JobControl, StageContext
from .statemachine import JOB_STATES, StateMachine, Transition
from .store import FINAL_STATUSES, Store

# Share of the job's 0-100 % taken by each stage (renormalised when a job has no teach stage).
STAGE_WEIGHTS = {"teach": 5.0, "localise": 15.0, "plan": 15.0, "escape": 10.0,
                 "execute": 45.0, "post_rotate": 10.0}
PIPELINE = ("localise", "plan", "escape", "execute", "post_rotate")

Publish = Callable[[str, dict], None]


@dataclass
class _Running:
    job: str
    control: JobControl = field(default_factory=JobControl)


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


class JobExecutor:
    """Runs jobs; every public method is safe to call from Zenoh callback threads."""

    def __init__(self, stages: CellStages, store: Store, publish: Publish, config: JobsConfig,
                 sm: StateMachine | None = None):
        self.stages = stages
        self.store = store
        self.cfg = config
        self._publish = publish
        recovered = store.mark_interrupted()
        for jid in recovered:
            store.add_event("job", {"kind": "job", "t": time.time(), "job": jid, "status": "interrupted",
                                    "message": "service restarted while the job was running"}, jid)
        # A job cut off by a crash may have left the arm anywhere: come up stopped, an operator resets.
        self.sm = sm or StateMachine("stopped" if recovered else "idle",
                                     {"recovered_interrupted": recovered} if recovered else {})
        self.sm.add_listener(self._on_transition)
        self._cond = threading.Condition()
        self._running: _Running | None = None
        self._closed = False
        self._thread = threading.Thread(target=self._loop, name="cell-executor", daemon=True)
        self.last_result: dict | None = None
        # The authenticated principal of the request whose transition is being fired (set and
        # read under the state-machine lock); None for the service's own transitions.
        self._actor: str | None = None
        # BUS-BRANCH PLACEHOLDER (issue 12): control mode and pendant heartbeat state for
        # set_control/pendant_heartbeat below; the lead replaces them with core's implementation.
        self._control = {"mode": "remote", "owner": None, "since": time.time()}
        self._pendant_seen: dict[str, float] = {}

    # --- lifecycle ------------------------------------------------------------------------
    def start(self) -> None:
        self._thread.start()

    def close(self, timeout: float = 5.0) -> None:
        with self._cond:
            self._closed = True
            run = self._running
            self._cond.notify_all()
        if run is not None:
            run.control.request("stop")
        if self._thread.is_alive():
            self._thread.join(timeout)

    def _wake(self) -> None:
        with self._cond:
            self._cond.notify_all()

    # --- events out -------------------------------------------------------------------------
    def _on_transition(self, tr: Transition) -> None:
        snap = {"state": tr.target, "job": tr.job, "since": tr.since, "detail": tr.detail,
                "held": self.sm.held, "trigger": tr.trigger, "previous": tr.source}
        ev = {"kind": "transition", "t": tr.since, "job": tr.job, "trigger": tr.trigger,
              "from": tr.source, "to": tr.target, "detail": tr.detail}
        if self._actor is not None:
            ev["principal"] = self._actor
        # persist before publishing: whatever a client saw must survive a crash
        self.store.add_event("transition", ev, tr.job)
        self._publish("state", snap)
        self._publish("events", ev)

    def event(self, kind: str, message: str, job: str | None = None, **extra) -> None:
        """Publish and persist a warning, fault or job event."""
        ev = {"kind": kind, "t": time.time(), "job": job, "message": message, **extra}
        self._publish("events", ev)
        self.store.add_event(kind, ev, job)

    # --- API entry points -------------------------------------------------------------------
    def _fire_as(self, principal: str, *args, **kw) -> Transition:
        """``sm.fire`` on behalf of a request: its transition event records ``principal``."""
        with self.sm.lock:
            self._actor = principal
            try:
                return self.sm.fire(*args, **kw)
            finally:
                self._actor = None

    def command(self, name: str, principal: str = "anonymous") -> dict:
        """Run a PackML command; returns the command reply or raises the named refusal.

        ``principal``: the authenticated caller, recorded in the transition event."""
        with self.sm.lock:
            self._actor = principal
            try:
                previous = self.sm.state
                run = self._running
                if name == "start":
                    self._begin_next_job()
                elif name in ("stop", "abort"):
                    self.sm.check(name)
                    if run is not None:
                        # flag first: the robot loop sees the abort before the transition is published
                        run.control.request(name)
                    self.sm.fire(name, detail={"job": run.job} if run else {})
                else:
                    self.sm.fire(name)
                snap = self.sm.snapshot()
            finally:
                self._actor = None
        if name in ("reset", "unhold"):
            self._wake()
        return {"ok": True, "state": snap["state"], "previous": previous, "command": name,
                "held": snap["held"]}

    def submit(self, request: dict, principal: str = "anonymous") -> dict:
        """Accept a validated ``job_submit`` request; returns the ``job_accept`` reply."""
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
        rec, created = self.store.submit_job(job_id, obj, demo_ref, canonical)
        if created:
            self.event("job", "accepted", job_id, status="queued", principal=principal)
            self._wake()
        return {"ok": True, "job": job_id, "status": rec.status, "duplicate": not created}

    def cancel(self, job_id: str, principal: str = "anonymous") -> dict:
        with self.sm.lock:
            rec = self.store.get_job(job_id)
            if rec.status in FINAL_STATUSES:
                raise JobFinished(f"job '{job_id}' already {rec.status}", job=job_id, status=rec.status)
            if rec.status == "queued":
                self.store.update_job(job_id, status="cancelled", message="cancelled before it started")
                result = {"job": job_id, "status": "cancelled", "grasp": None, "timings": {},
                          "error": None, "message": "cancelled before it started"}
                self.store.update_job(job_id, result=result)
                self._publish(f"jobs/{job_id}/result", result)
                self.event("job", "cancelled", job_id, status="cancelled", principal=principal)
                return {"ok": True, "job": job_id, "status": "cancelled"}
            run = self._running
            if run is not None and run.job == job_id:
                run.control.request("cancel")
                self.event("job", "cancel requested", job_id, status="running", principal=principal)
            return {"ok": True, "job": job_id, "status": "running"}

    def job_status(self, job_id: str) -> dict:
        rec = self.store.get_job(job_id)
        return {**rec.status_dict(), "result": rec.result}

    def teach(self, demo: dict, principal: str = "anonymous") -> dict:
        """Teach request (validated ``teach_request``): idle -> teach -> idle; returns the reply."""
        demo_id = demo.get("id") or f"demo-{uuid.uuid4().hex[:10]}"
        if self.store.has_demo(demo_id):
            old = self.store.get_demo(demo_id)
            if old["demo"] == demo:
                return {"ok": True, "demo": demo_id, "object": old["object"], "kind": old["kind"],
                        "created": old["created"], "skill": old["skill"]}
            raise DemoExists(f"demo id '{demo_id}' is taken by a different demonstration", demo=demo_id)
        self._fire_as(principal, "teach", job=None, detail={"demo": demo_id})
        ctx = StageContext(demo_id, lambda f, m: None)
        try:
            skill = self.stages.teach(demo, ctx)
        except BaseException as e:
            self._fire_as(principal, "end", expect="teach",
                          detail={"demo": demo_id, "error": getattr(e, "code", "error")})
            raise
        row = self.store.add_demo(demo_id, demo["object"], demo["kind"], demo, skill)
        self._fire_as(principal, "next", to="idle", expect="teach", detail={"demo": demo_id})
        self._wake()
        return {"ok": True, "demo": demo_id, "object": row["object"], "kind": row["kind"],
                "created": row["created"], "skill": skill}

    # --- BUS-BRANCH PLACEHOLDERS (issue 12) ------------------------------------------------------
    # Thin stand-ins so the bus routing of ``control``, ``pendant/heartbeat`` and ``health`` is
    # testable on the bus branch. The lead replaces all three with the core helper's versions
    # (control ownership rules, pendant-loss watchdog, worker/storage supervision).
    def set_control(self, mode: str, principal: str) -> dict:
        """PLACEHOLDER: record the control mode and its owner; no ownership rules enforced."""
        with self.sm.lock:
            self._control = {"mode": mode, "owner": principal, "since": time.time()}
            return {"ok": True, "control": dict(self._control)}

    def pendant_heartbeat(self, principal: str) -> dict:
        """PLACEHOLDER: remember when ``principal`` last sent a heartbeat; no watchdog."""
        now = time.time()
        self._pendant_seen[principal] = now
        return {"ok": True, "principal": principal, "t": now}

    def health(self) -> dict:
        """PLACEHOLDER: executor thread liveness and a trivial storage probe."""
        try:
            self.store.count_queued()
            storage = {"ok": True, "error": None}
        except Exception as e:  # the probe's failure is the answer, not an error reply
            storage = {"ok": False, "error": f"{type(e).__name__}: {e}"}
        return {"workers": {"executor": {"alive": self._thread.is_alive()}}, "storage": storage,
                "state": self.sm.snapshot()["state"]}

    def ensure_demo(self, demo: dict) -> None:
        """Store a built-in demo at start-up (no state change) if it is not there yet."""
        if not self.store.has_demo(demo["id"]):
            skill = self.stages.teach(demo, StageContext(demo["id"], lambda f, m: None))
            self.store.add_demo(demo["id"], demo["object"], demo["kind"], demo, skill)

    # --- the worker -------------------------------------------------------------------------
    def _begin_next_job(self) -> _Running:
        """``start``: take the oldest queued job (caller holds the state-machine lock)."""
        self.sm.check("start", "localise")
        if self._running is not None:
            raise InvalidState("a job is already running", state=self.sm.state, command="start")
        queued = self.store.queued_jobs()
        if not queued:
            raise NoJobQueued("no job is queued")
        job = queued[0]
        rec = self.store.get_job(job)
        first = "teach" if isinstance(rec.request["demo"], dict) else "localise"
        self.store.update_job(job, status="running", stage=first, message="started")
        self._running = _Running(job)
        self.sm.fire("start", to=first, job=job)
        self._wake()
        return self._running

    def _loop(self) -> None:
        while True:
            with self._cond:
                if self._closed:
                    return
                run = self._running
                if run is None and self.cfg.auto_start:
                    with self.sm.lock:
                        if (self.sm.state == "idle" and not self.sm.held and self.store.count_queued()):
                            try:
                                run = self._begin_next_job()
                            except CellError:
                                run = None
                if run is None:
                    self._cond.wait(0.25)
                    continue
            try:
                self._run(run)
            except Exception:  # never let the worker die: the service must keep answering
                self.event("fault", "executor crashed: " + traceback.format_exc(limit=3), run.job,
                           code="executor_error")
            finally:
                with self.sm.lock:
                    self._running = None
                self._wake()

    def _run(self, run: _Running) -> None:
        job = run.job
        rec = self.store.get_job(job)
        req = rec.request
        options = req.get("options", {})
        inline = isinstance(req["demo"], dict)
        stages = (("teach",) if inline else ()) + PIPELINE
        prog = _Progress(job, stages, self._publish, self.cfg.progress_min_interval_s)
        ctx = StageContext(job, prog.report, run.control, options)
        timings: dict[str, float] = {}
        info: dict[str, Any] = {}
        grasp_json = None
        status, error, message = "succeeded", None, "grasp executed"
        t_job = time.perf_counter()
        current = stages[0]
        loc = grasp = traj = None
        try:
            for i, stage in enumerate(stages):
                # The job row names the stage before the transition is published, so a client that
                # saw the state finds it in the store after a crash (kill -9 right after `execute`).
                self.store.update_job(job, stage=stage, percent=prog.percent)
                if i > 0:
                    try:
                        self.sm.fire("next", to=stage, job=job, expect=current)
                    except InvalidState:
                        raise JobCancelled("the cell left the job's stage", how=run.control.how or "stop")
                current = stage
                prog.enter(stage, f"{stage} started")
                ctx.check()
                t0, d0 = time.perf_counter(), ctx.device_s
                if stage == "teach":
                    skill = self.stages.teach(req["demo"], ctx)
                    demo_id = req["demo"].get("id") or f"job-{job}"
                    if not self.store.has_demo(demo_id):
                        self.store.add_demo(demo_id, req["demo"]["object"], req["demo"]["kind"], req["demo"], skill)
                    info["teach"] = {"demo": demo_id}
                elif stage == "localise":
                    if not inline:
                        skill = self.store.get_demo(req["demo"])["skill"]
                    loc = self.stages.localise(req["object"], ctx)
                    info["localise"] = loc.info()
                elif stage == "plan":
                    grasp = self.stages.plan(loc, skill, ctx)
                elif stage == "escape":
                    grasp = self.stages.escape(loc, grasp, ctx)
                    grasp_json = grasp.to_json(loc.object2base)
                elif stage == "execute":
                    traj = self.stages.trajectory(loc, grasp, ctx.sub(0.0, 0.1))
                    timings["trajectory_ms"] = 1000 * (time.perf_counter() - t0)
                    ctx.progress(0.1, f"trajectory {traj.duration:.2f} s")
                    t0 = time.perf_counter()
                    info["execute"] = self.stages.execute(traj, ctx.sub(0.1, 1.0))
                elif stage == "post_rotate":
                    if options.get("post_rotate", True):
                        info["post_rotate"] = self.stages.post_rotate(loc, grasp, ctx)
                    else:
                        info["post_rotate"] = {"skipped": True}
                # Time spent waiting for the camera (the sim camera's render) is hardware time,
                # not the stage's compute: booked as capture_ms.
                device = ctx.device_s - d0
                timings[f"{stage}_ms"] = 1000 * (time.perf_counter() - t0 - device)
                if device > 0:
                    timings["capture_ms"] = timings.get("capture_ms", 0.0) + 1000 * device
                prog.leave(stage)
            self.sm.fire("next", to="idle", job=None, expect="post_rotate", detail={"last_job": job})
        except JobCancelled as e:
            how = run.control.how or e.detail.get("how", "cancel")
            status = "aborted" if how == "abort" else "cancelled"
            error = None
            message = {"abort": f"aborted in {current}", "stop": f"stopped in {current}"}.get(
                how, f"cancelled in {current}")
            info["cancel"] = {k: v for k, v in e.detail.items() if isinstance(v, (int, float, str))}
            self._end_if_running(current, job, {"last_job": job, "status": status})
        except (StageFault, *_driver_errors()) as e:
            if run.control.how is not None:  # the driver reporting the stop we asked for
                status = "aborted" if run.control.how == "abort" else "cancelled"
                error, message = None, f"{run.control.how} in {current}: {e}"
                self._end_if_running(current, job, {"last_job": job, "status": status})
            else:
                status, error, message = "failed", getattr(e, "code", "stage_fault"), str(e)
                self._fault(current, job, error, message)
        except CellError as e:  # planning or demonstration failure: the job fails, the cell is fine
            status, error, message = "failed", e.code, e.message
            self._end_if_running(current, job, {"last_job": job, "status": status, "error": e.code})
        except Exception as e:  # a bug or an unexpected equipment error: stop the cell
            status, error, message = "failed", "internal_error", f"{type(e).__name__}: {e}"
            self._fault(current, job, error, message)
        timings["total_ms"] = 1000 * (time.perf_counter() - t_job)
        timings["compute_ms"] = sum(timings.get(k, 0.0) for k in
                                    ("localise_ms", "plan_ms", "escape_ms", "trajectory_ms"))
        result = {"job": job, "status": status, "grasp": grasp_json,
                  "timings": {k: round(v, 3) for k, v in timings.items()},
                  "error": error, "message": message, "stages": info}
        self.store.update_job(job, status=status, stage=current, percent=prog.percent if status != "succeeded" else 100.0,
                              message=message, result=result)
        if status == "succeeded":
            prog.finish(message)
        self._publish(f"jobs/{job}/result", result)
        self.event("job", message, job, status=status)
        self.last_result = result

    def _end_if_running(self, current: str, job: str, detail: dict) -> None:
        with self.sm.lock:
            if self.sm.state in JOB_STATES:
                self.sm.fire("end", job=None, detail=detail)

    def _fault(self, current: str, job: str, code: str, message: str) -> None:
        self.event("fault", message, job, code=code)
        with self.sm.lock:
            if self.sm.state not in ("aborted", "fault"):
                self.sm.fire("fault", job=None, detail={"job": job, "error": code, "message": message[:300]})


def _driver_errors() -> tuple[type, ...]:
    """Robot-driver failures are equipment faults (drivers.robot.errors, once present)."""
    try:
        from drivers.robot.errors import DriverError
    except ImportError:  # the driver area has not landed in this build
        return (StageFault,)
    return (DriverError,)
