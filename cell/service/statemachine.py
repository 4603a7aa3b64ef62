"""The cell's PackML-style state machine: every state and transition is in the table below.

Commands (``start``, ``stop``, ``abort``, ``reset``, ``hold``, ``unhold``) come from MES and the
pendant; events (``teach``, ``next``, ``end``, ``fault``) come from the job executor. Anything not
in the table is refused with :class:`~cell.service.errors.InvalidState` ("not allowed in state X",
as OPC UA's ``Bad_InvalidState``). PackML mapping: ``reset`` doubles as PackML's ``clear``
(aborted/fault -> stopped), and ``hold`` is a flag, not a state: a held cell finishes the running
job and starts no new one until ``unhold``.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field
from typing import Callable

from .errors import AlreadyHeld, CellHeld, InvalidState, NotHeld

STATES = ("idle", "teach", "localise", "plan", "escape", "execute", "post_rotate",
          "stopped", "aborted", "fault")
JOB_STATES = ("teach", "localise", "plan", "escape", "execute", "post_rotate")
COMMANDS = ("start", "stop", "abort", "reset", "hold", "unhold")
SAME = "="  # target meaning "stay in the current state"

_RUNNING = ("idle",) + JOB_STATES
# trigger      from                                    to (one target, or the set a caller picks from)
TRANSITIONS: tuple[tuple[str, tuple[str, ...], tuple[str, ...]], ...] = (
    ("start",  ("idle",),                              ("teach", "localise")),  # guard: job queued, not held
    ("stop",   _RUNNING,                               ("stopped",)),
    ("abort",  _RUNNING + ("stopped", "fault"),        ("aborted",)),
    ("reset",  ("stopped",),                           ("idle",)),
    ("reset",  ("aborted", "fault"),                   ("stopped",)),
    ("hold",   _RUNNING,                               (SAME,)),                # guard: not held
    ("unhold", _RUNNING + ("stopped",),                (SAME,)),                # guard: held
    ("teach",  ("idle",),                              ("teach",)),             # a teach request
    ("next",   ("teach",),                             ("localise", "idle")),   # stage complete (SC)
    ("next",   ("localise",),                          ("plan",)),
    ("next",   ("plan",),                              ("escape",)),
    ("next",   ("escape",),                            ("execute",)),
    ("next",   ("execute",),                           ("post_rotate",)),
    ("next",   ("post_rotate",),                       ("idle",)),
    ("end",    JOB_STATES,                             ("idle",)),              # job failed or cancelled
    ("fault",  _RUNNING + ("stopped",),                ("fault",)),             # equipment failure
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


def _targets(trigger: str, state: str) -> tuple[str, ...] | None:
    for trig, sources, targets in TRANSITIONS:
        if trig == trigger and state in sources:
            return targets
    return None


def allowed_commands(state: str, held: bool) -> list[str]:
    """Commands accepted in ``state`` (ignoring the queued-job guard of ``start``)."""
    out = []
    for c in COMMANDS:
        if _targets(c, state) is None:
            continue
        if (c == "hold" and held) or (c == "unhold" and not held) or (c == "start" and held):
            continue
        out.append(c)
    return out


class StateMachine:
    """Thread-safe holder of the current state; listeners run in transition order, under the lock,
    so subscribers see the transitions in the order they happened."""

    def __init__(self, initial: str = "idle", detail: dict | None = None):
        if initial not in STATES:
            raise ValueError(f"unknown state {initial!r}")
        self._lock = threading.RLock()
        self.state = initial
        self.job: str | None = None
        self.since = time.time()
        self.detail: dict = dict(detail or {})
        self.held = False
        self._listeners: list[Callable[[Transition], None]] = []

    def add_listener(self, fn: Callable[[Transition], None]) -> None:
        self._listeners.append(fn)

    @property
    def lock(self) -> threading.RLock:
        return self._lock

    def snapshot(self) -> dict:
        """The ``state`` payload: state, job, since, detail (+ held, allowed commands)."""
        with self._lock:
            return {"state": self.state, "job": self.job, "since": self.since,
                    "detail": dict(self.detail), "held": self.held,
                    "allowed": allowed_commands(self.state, self.held)}

    def check(self, trigger: str, to: str | None = None) -> str:
        """Target state of ``trigger`` now, or raise the named refusal."""
        with self._lock:
            targets = _targets(trigger, self.state)
            if targets is None:
                raise InvalidState(f"'{trigger}' not allowed in state '{self.state}'",
                                   state=self.state, command=trigger)
            if trigger == "hold" and self.held:
                raise AlreadyHeld("the cell is already held", state=self.state)
            if trigger == "unhold" and not self.held:
                raise NotHeld("the cell is not held", state=self.state)
            if trigger == "start" and self.held:
                raise CellHeld("the cell is held: unhold first", state=self.state)
            if to is None:
                if len(targets) != 1:
                    raise ValueError(f"{trigger} from {self.state}: pick one of {targets}")
                to = targets[0]
            elif to not in targets:
                raise InvalidState(f"'{trigger}' cannot go from '{self.state}' to '{to}'",
                                   state=self.state, command=trigger)
            return self.state if to == SAME else to

    def fire(self, trigger: str, to: str | None = None, job: str | None = ...,
             detail: dict | None = None, expect: str | None = None) -> Transition:
        """Take a transition. ``expect`` refuses it unless the state still is ``expect`` (so an
        executor's stage completion cannot overwrite a concurrent stop or abort)."""
        with self._lock:
            if expect is not None and self.state != expect:
                raise InvalidState(f"'{trigger}' expected state '{expect}', now '{self.state}'",
                                   state=self.state, command=trigger)
            target = self.check(trigger, to)
            if trigger == "hold":
                self.held = True
            elif trigger == "unhold":
                self.held = False
            source = self.state
            self.state = target
            if job is not ...:
                self.job = job
            if target in ("idle", "stopped", "aborted", "fault") and job is ...:
                self.job = None
            self.since = time.time()
            self.detail = dict(detail or {})
            tr = Transition(trigger, source, target, self.job, self.since, dict(self.detail))
            for fn in self._listeners:
                fn(tr)
            return tr
