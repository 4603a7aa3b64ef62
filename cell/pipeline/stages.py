"""The narrow interface between the job executor and the cell's stages, and the one list of them.

:data:`STAGES` is the pipeline, in order; the state machine's job states and transitions, the
executor's stage dispatch and progress shares, the store, the payload schemas and the pendant
(its page gets the list from the pendant server) all read it. The executor knows only
:class:`CellStages`: teach, localise, plan, escape, trajectory, execute, post_rotate, each given a :class:`StageContext` to report progress and to learn that its job was
cancelled or aborted. The simulated cell (:mod:`cell.pipeline.sim`) implements it with the
real pipeline (perception, grasp core, collision loop, motion, drivers) on simulated hardware;
a hardware cell implements the same methods, so the executor and the API never change.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Callable, NamedTuple, Protocol

import numpy as np

from .errors import JobCancelled

if TYPE_CHECKING:  # annotations only: the service's shell imports this module before the planner
    from cell.grasp.isf import GraspResult
    from cell.grasp.skill import Skill
    from cell.perception.localise import Localisation
    from drivers.robot.types import JointTrajectory


def __getattr__(name: str):
    """``Localisation``, the one pose result, re-exported here; imported on first use so that
    the state machine and the service's shell, which import this module for :data:`STAGES`,
    load no planner or perception code (docs/service.md, "Start-up")."""
    if name == "Localisation":
        from cell.perception.localise import Localisation

        return Localisation
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


@dataclass(frozen=True)
class Stage:
    """One stage of the pipeline.

    ``weight`` is its share of a job's 0-100 % progress (renormalised over the stages a job
    runs); ``moves``: the stage streams to the robot; ``label``: what the operator reads while it
    runs.
    """

    name: str
    weight: float
    moves: bool
    label: str


# The pipeline, in order. A job that names a stored demo starts at localise; a job with an inline
# demonstration, or a teach request, starts at teach.
STAGES: tuple[Stage, ...] = (
    Stage("teach", 5.0, False, "teaching"),
    Stage("localise", 15.0, False, "localising the object"),
    Stage("plan", 15.0, False, "planning"),
    Stage("escape", 10.0, False, "checking collisions"),
    Stage("trajectory", 4.5, False, "planning the robot's motion"),
    Stage("execute", 40.5, True, "moving the robot"),
    Stage("post_rotate", 10.0, True, "turning the part"),
)
STAGE_NAMES: tuple[str, ...] = tuple(s.name for s in STAGES)
JOB_PIPELINE: tuple[str, ...] = STAGE_NAMES[1:]  # a job's stages after an (inline) teach
MOTION_STAGES: tuple[str, ...] = tuple(s.name for s in STAGES if s.moves)
STAGE_BY_NAME: dict[str, Stage] = {s.name: s for s in STAGES}


def stages_json() -> list[dict]:
    """The stage list as the pendant's page receives it (``/api/config`` ``stages``)."""
    return [{"name": s.name, "label": s.label, "moves": s.moves} for s in STAGES]


class GraspCore(NamedTuple):
    """What plan hands escape with a grasp: the grasp core's result and the skill it fitted
    (``skill`` None for a grasp not planned from a demonstration); ``unslid`` the same demo
    planned at its demonstrated grasp point when the plan stage slid it toward the centre of
    mass (``grasp.approach_tilt.mass_shift``): escape falls back to it when the slid grasp is
    refused or leaves the region; ``upright`` plans the same demo with its approach near straight
    down and its closing axis levelled (``grasp.approach_tilt.upright``), mapped and fitted with
    escape's context only when the candidates before it are refused or leave the region; it returns
    None when that is the same grasp as the one planned."""

    result: GraspResult
    skill: Skill | None
    unslid: "Grasp | None" = None
    upright: "Callable[[StageContext], Grasp | None] | None" = None


@dataclass
class Grasp:
    """A planned grasp: gripper frame in the object frame (4, 4) [m] and the finger opening [m].

    ``extra`` is published with the grasp (JSON-ready); ``core`` is stage-private (e.g. the grasp
    core's result and skill handed from plan to escape) and never serialised.
    """

    gripper2object: np.ndarray
    width: float
    score: float
    escaped: bool = False
    extra: dict = field(default_factory=dict)
    core: GraspCore | None = field(default=None, repr=False)

    def to_json(self, object2base: np.ndarray) -> dict:
        return {"gripper2object": [float(x) for x in self.gripper2object.ravel()],
                "gripper2base": [float(x) for x in (object2base @ self.gripper2object).ravel()],
                "width": float(self.width), "score": float(self.score), "escaped": self.escaped,
                **self.extra}


@dataclass
class JobControl:
    """Cancellation state of one job, shared by the executor, the API threads and the stages.

    ``cancel`` is a controlled end (cancel or stop: decelerate, then return); ``abort`` is the
    rapid stop that a robot stage must honour within one or two controller cycles. The halt
    hooks (a robot stage hands in the driver's stop/abort) run in the requesting thread, at
    once, and take no lock of the executor: this is the stop path of the cell.
    """

    cancel: threading.Event = field(default_factory=threading.Event)
    abort: threading.Event = field(default_factory=threading.Event)
    how: str | None = None  # "cancel" | "stop" | "abort"
    requested_at: float | None = None  # time.perf_counter() of the request

    hooks: list = field(default_factory=list)  # fn(how), called on every request

    def request(self, how: str) -> None:
        if self.how is None or how == "abort":
            self.how = how
            self.requested_at = time.perf_counter()
        (self.abort if how == "abort" else self.cancel).set()
        for fn in list(self.hooks):
            fn(how)

    def on_halt(self, fn) -> None:
        """Run ``fn(how)`` at once on every stop, cancel or abort request (and now, if one is
        pending)."""
        self.hooks.append(fn)
        if self.abort.is_set():
            fn("abort")
        elif self.cancel.is_set():
            fn(self.how or "cancel")

    def on_abort(self, fn) -> None:
        """Run ``fn()`` at once when the job is aborted."""
        self.on_halt(lambda how: fn() if how == "abort" else None)

    def clear_abort_hooks(self) -> None:
        self.hooks.clear()


@dataclass
class DeviceTime:
    """Wall time a stage spent waiting for (simulated) hardware rather than computing [s]:
    a camera exposure/readout, or the sim camera's ray-cast render standing in for it."""

    seconds: float = 0.0


class StageContext:
    """Handed to each stage: progress reporting, cooperative cancellation and device time."""

    def __init__(self, job: str, report: Callable[[float, str], None],
                 control: JobControl | None = None, options: dict | None = None,
                 device: DeviceTime | None = None):
        self.job = job
        self._report = report
        self.control = control or JobControl()
        self.options = dict(options or {})
        self.device = device or DeviceTime()

    @property
    def device_s(self) -> float:
        """Device time accumulated so far in this job [s] (see :class:`DeviceTime`)."""
        return self.device.seconds

    def add_device_time(self, seconds: float) -> None:
        """Book ``seconds`` of the current stage as hardware time (not compute)."""
        self.device.seconds += float(seconds)

    @property
    def cancel_event(self) -> threading.Event:
        return self.control.cancel

    @property
    def abort_event(self) -> threading.Event:
        return self.control.abort

    def progress(self, fraction: float, message: str = "") -> None:
        """Report progress within the stage, ``fraction`` in [0, 1]."""
        self._report(min(1.0, max(0.0, float(fraction))), message)

    def sub(self, lo: float, hi: float) -> "StageContext":
        """A context whose progress fractions map onto [lo, hi] of this one (same control)."""
        return StageContext(self.job, lambda f, m: self._report(lo + (hi - lo) * f, m),
                            self.control, self.options, self.device)

    @property
    def stopping(self) -> bool:
        return self.control.cancel.is_set() or self.control.abort.is_set()

    def check(self) -> None:
        """Raise :class:`JobCancelled` if the job was cancelled, stopped or aborted."""
        if self.control.abort.is_set():
            raise JobCancelled("aborted", how="abort")
        if self.control.cancel.is_set():
            raise JobCancelled(self.control.how or "cancelled", how=self.control.how or "cancel")


class CellStages(Protocol):
    """What the executor needs from a cell (simulated or real)."""

    name: str

    def objects(self) -> list[str]:
        """Object ids the cell can localise."""

    def teach(self, demo: dict, ctx: StageContext) -> dict:
        """Demonstration (schema ``teach_request``) -> skill (schema ``skill``)."""

    def localise(self, object_id: str, ctx: StageContext) -> Localisation: ...

    def plan(self, loc: Localisation, skill: dict, ctx: StageContext) -> Grasp: ...

    def escape(self, loc: Localisation, grasp: Grasp, ctx: StageContext) -> Grasp: ...

    def trajectory(self, loc: Localisation, grasp: Grasp, ctx: StageContext) -> JointTrajectory:
        """Approach, grasp, lift (and the post-rotation), checked, not yet streamed."""

    def execute(self, traj: JointTrajectory, ctx: StageContext) -> dict:
        """Stream ``traj`` to the robot; honour ``ctx.abort_event`` every cycle."""

    def post_rotate(self, loc: Localisation, grasp: Grasp, ctx: StageContext) -> dict: ...

    def preview(self, ctx: StageContext, *, demo: dict | None = None, skill: dict | None = None,
                object2base: np.ndarray | None = None) -> dict:
        """What a job would plan (plan and escape) for ``demo`` or a stored ``skill`` record at
        ``object2base`` (or where the part is found now), nothing moved or stored."""

    def stop_motion(self, how: str) -> None:
        """Halt the arm now, whatever runs: ``"abort"`` (category 1: the driver's abort) or a
        controlled stop (category 2). Lock-free and non-blocking; a no-op at rest."""

    def at_rest(self) -> bool:
        """True when the driver streams nothing and reports no motion."""

    def recover(self) -> None:
        """Re-arm the robot after a stop, abort or fault (``reset``'s clearing): a driver that
        is stopped or faulted opens a new session. Moves nothing. Raises the driver's error
        (e.g. ``controller_lost``) while the controller does not answer."""

    def robot_health(self) -> dict:
        """``{"setpoints": int, "at_rest": bool, ...}`` as the driver side counts them."""

    def close(self) -> None: ...
