"""The cell's PackML-style state machine: every state and transition is in the table below.

Commands (``start``, ``stop``, ``abort``, ``reset``, ``hold``, ``unhold``) come from MES and the
pendant; events come from the executor: ``teach`` (a teach request), ``next`` (PackML's state
complete, SC: a stage finished, or a transient state reached its end), ``end`` (the job failed or
was cancelled) and ``fault``. Anything not in the table is refused with
:class:`~cell.service.errors.InvalidState` ("not allowed in state X", as OPC UA's
``Bad_InvalidState``).

PackML mapping: ``stopping``/``aborting`` end (SC) only when the driver reports the arm at rest,
so ``stopped``/``aborted`` are never published while it moves. ``reset`` doubles as PackML's
``clear`` (aborted/fault -> ``clearing`` -> stopped). Hold is a state: ``holding`` runs the job
to its next stage boundary (the arm is at rest between stages), ``held`` keeps the paused job
(or none, when held from idle), ``unhold`` -> ``unholding`` resumes it with the next stage.
After any boot the cell is ``stopped`` (``detail.reason == "restarted"``); a ``reset`` then goes
to ``held`` if the cell was held before the restart, else ``idle``.

Guards that need more than the state (a queued job, the owner of the control mode, the arm at
rest) are the executor's (:mod:`cell.service.executor`).
"""

from __future__ import annotations

import json
import threading
import time
from functools import lru_cache
from dataclasses import dataclass, field
from typing import Callable

from cell.pipeline.stages import JOB_PIPELINE, MOTION_STAGES, STAGE_NAMES

from .errors import AlreadyHeld, CellHeld, InvalidState, NotHeld

JOB_STATES = STAGE_NAMES  # one state per pipeline stage (cell/pipeline/stages.py STAGES)
MOTION_STATES = MOTION_STAGES  # stages that stream to the robot
HOLD_STATES = ("holding", "held", "unholding")
STATES = ("idle",) + JOB_STATES + HOLD_STATES + ("stopping", "stopped", "aborting", "aborted",
                                                   "clearing", "fault")
COMMANDS = ("start", "stop", "abort", "reset", "hold", "unhold")
REST_STATES = ("idle", "held", "stopped", "aborted", "fault")  # no job stage runs; the job is None or paused

_ACTIVE = ("idle",) + JOB_STATES + HOLD_STATES
# trigger      from                                              to (one target, or the set a caller picks from)
TRANSITIONS: tuple[tuple[str, tuple[str, ...], tuple[str, ...]], ...] = (
    ("start",  ("idle",),                                        (STAGE_NAMES[0], JOB_PIPELINE[0])),  # guard: job queued, owner
    ("stop",   _ACTIVE,                                          ("stopping",)),          # category 2 stop
    ("abort",  _ACTIVE + ("stopping", "stopped", "clearing", "fault"), ("aborting",)),   # category 1 stop
    ("reset",  ("stopped",),                                     ("idle", "held")),       # guard: at rest; held if held before a restart
    ("reset",  ("aborted", "fault"),                             ("clearing",)),          # PackML clear; guard: at rest
    ("hold",   JOB_STATES,                                       ("holding",)),
    ("hold",   ("idle",),                                        ("held",)),
    ("unhold", ("held",),                                        ("unholding",)),         # guard: owner
    ("teach",  ("idle",),                                        ("teach",)),             # a teach request
    ("next",   (STAGE_NAMES[0],),                                (JOB_PIPELINE[0], "idle")),  # teach done (SC): the job, or a teach request's end
    *(("next", (a,), (b,)) for a, b in zip(JOB_PIPELINE, JOB_PIPELINE[1:])),  # stage complete (SC), in STAGES order
    ("next",   (JOB_PIPELINE[-1],),                              ("idle",)),
    ("next",   ("holding",),                                     ("held",)),              # at a stage boundary, at rest
    ("next",   ("unholding",),                                   JOB_STATES + ("idle",)),  # the paused job's next stage
    ("next",   ("stopping",),                                    ("stopped",)),           # SC: job wound down, arm at rest
    ("next",   ("aborting",),                                    ("aborted",)),
    ("next",   ("clearing",),                                    ("stopped",)),           # storage and driver checked
    ("end",    JOB_STATES + ("unholding",),                      ("idle",)),              # job failed or cancelled
    ("end",    ("holding", "held"),                              ("held",)),
    ("fault",  _ACTIVE + ("stopping", "stopped", "clearing"),    ("fault",)),             # equipment or storage failure
)


@dataclass(frozen=True)
class Transition:
    """One transition that happened (published on ``state`` and ``events``)."""

    trigger: str
    source: str
    target: str
    job: str | None
    since: float
    detail: dict = field(default_factory=dict)
    principal: str | None = None  # who commanded it (None: the executor itself)


def _targets(trigger: str, state: str) -> tuple[str, ...] | None:
    for trig, sources, targets in TRANSITIONS:
        if trig == trigger and state in sources:
            return targets
    return None


def allowed_commands(state: str, held: bool | None = None) -> list[str]:
    """Commands the table accepts in ``state`` (ignoring the executor's guards). ``held`` is
    accepted for compatibility and ignored: hold is a state now."""
    return list(_allowed(state))


@lru_cache(maxsize=None)
def _allowed(state: str) -> tuple[str, ...]:
    # a pure function of the (constant) table: worked out once per state, not per state query
    return tuple(c for c in COMMANDS if _targets(c, state) is not None)


class StateMachine:
    """Holder of the current state. Listeners run in transition order, under the lock, so they
    must only enqueue (the executor's journal persists, then publishes, on its own thread)."""

    def __init__(self, initial: str = "idle", detail: dict | None = None):
        if initial not in STATES:
            raise ValueError(f"unknown state {initial!r}")
        self._lock = threading.RLock()
        self.state = initial
        self.job: str | None = None
        self.since = time.time()
        self.detail: dict = dict(detail or {})
        self.extra: dict = {}  # merged into the snapshot (the executor's control mode): set_extra
        self._listeners: list[Callable[[Transition], None]] = []
        self._snapshot_text = ""
        self._refresh()

    def add_listener(self, fn: Callable[[Transition], None]) -> None:
        self._listeners.append(fn)

    @property
    def lock(self) -> threading.RLock:
        return self._lock

    @property
    def held(self) -> bool:
        return self.state in ("holding", "held")

    def snapshot(self) -> dict:
        """The ``state`` payload: state, job, since, detail, held, allowed commands."""
        with self._lock:
            return self._snapshot()

    def _snapshot(self) -> dict:
        return {"state": self.state, "job": self.job, "since": self.since,
                "detail": dict(self.detail), "held": self.held,
                "allowed": allowed_commands(self.state), **self.extra}

    def snapshot_json(self) -> str:
        """:meth:`snapshot` as JSON text, without taking the lock: the text is rebuilt under the
        lock on every change (:meth:`fire`, :meth:`set_extra`) and swapped in as one reference,
        so a reader sees the state before or after a transition, never a mix. The state query
        is answered from it on Zenoh's callback thread, which must never wait for a lock."""
        return self._snapshot_text

    def set_extra(self, key: str, value) -> None:
        """Set ``extra[key]`` (merged into the snapshot) and refresh the published snapshot."""
        with self._lock:
            self.extra[key] = value
            self._refresh()

    def _refresh(self) -> None:
        """Rebuild :meth:`snapshot_json` (under the lock)."""
        # default=str: a detail value JSON cannot hold is published as its text rather than
        # failing the transition that set it
        self._snapshot_text = json.dumps(self._snapshot(), default=str)

    def check(self, trigger: str, to: str | None = None) -> str:
        """Target state of ``trigger`` now, or raise the named refusal."""
        with self._lock:
            targets = _targets(trigger, self.state)
            if targets is None:
                if trigger == "hold" and self.state in HOLD_STATES:
                    raise AlreadyHeld("the cell is already held", state=self.state)
                if trigger == "unhold":
                    raise NotHeld(f"the cell is not held (state '{self.state}')", state=self.state)
                if trigger == "start" and self.state in HOLD_STATES:
                    raise CellHeld("the cell is held: unhold first", state=self.state)
                raise InvalidState(f"'{trigger}' not allowed in state '{self.state}'",
                                   state=self.state, command=trigger)
            if to is None:
                if len(targets) != 1:
                    raise ValueError(f"{trigger} from {self.state}: pick one of {targets}")
                to = targets[0]
            elif to not in targets:
                raise InvalidState(f"'{trigger}' cannot go from '{self.state}' to '{to}'",
                                   state=self.state, command=trigger)
            return to

    def fire(self, trigger: str, to: str | None = None, job: str | None = ...,
             detail: dict | None = None, expect: str | tuple[str, ...] | None = None,
             principal: str | None = None) -> Transition:
        """Take a transition. ``expect`` refuses it unless the state still is (one of)
        ``expect`` (so an executor's stage completion cannot overwrite a concurrent stop)."""
        with self._lock:
            if expect is not None and self.state not in ((expect,) if isinstance(expect, str) else expect):
                raise InvalidState(f"'{trigger}' expected state '{expect}', now '{self.state}'",
                                   state=self.state, command=trigger)
            target = self.check(trigger, to)
            source = self.state
            self.state = target
            if job is not ...:
                self.job = job
            elif target in ("idle", "stopped", "aborted", "fault", "clearing"):
                self.job = None
            self.since = time.time()
            self.detail = dict(detail or {})
            self._refresh()
            tr = Transition(trigger, source, target, self.job, self.since, dict(self.detail), principal)
            for fn in self._listeners:
                fn(tr)
            return tr
