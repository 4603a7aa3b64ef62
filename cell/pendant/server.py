"""The pendant's server: static page + a small JSON/SSE API, every handler a Zenoh client of
the cell service (``cell/<id>/...``), exactly as the MES is. The page never reaches the state
machine; the service stays the one source of truth for commands and state.

HTTP is Starlette on uvicorn (``web.py``: routes, login, CSRF, Origin/Host and body checks,
server-sent events); this module holds the pendant's logic (:class:`PendantApp`);
``runner.py`` runs the server on its own thread (:class:`~cell.pendant.runner.PendantServer`). The page's JavaScript is our own (``static/``)
plus plotly.js served from the installed ``plotly`` package at run time. API: ``docs/pendant.md``.
"""

from __future__ import annotations

import asyncio
import base64
import importlib.util
import ipaddress
import json
import logging
import re
import threading
import time
import uuid
from collections import OrderedDict
from http import HTTPStatus
from pathlib import Path
from typing import Any

import numpy as np

from cell.errors import CellError
from cell.model.gripper import ParallelGripper
from cell.pipeline.stages import STAGE_NAMES, STAGES
from cell.service.client import CellClient
from cell.service.errors import RemoteError, ServiceUnavailable

from .config import PendantSettings
from .errors import BadRequest, InsecureBind, JobAlreadyRunning, NothingSelected, UnknownDraft
from .review import contact_preview, grasp_scene, hand_preview, model_from_json, stored_scene, surface_normal

log = logging.getLogger("cell.pendant")

STATIC = Path(__file__).resolve().parent / "static"
_ID = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")
COMMANDS = ("start", "stop", "abort", "reset", "hold", "unhold")
JOB_STATES = STAGE_NAMES  # the pipeline (cell/pipeline/stages.py STAGES); the page gets it via /api/config
FINAL = ("succeeded", "failed", "aborted", "cancelled", "interrupted")


def plotly_js_path() -> Path:
    """plotly.min.js inside the installed ``plotly`` wheel (a dependency of open3d)."""
    spec = importlib.util.find_spec("plotly")
    if spec is None or spec.origin is None:
        raise FileNotFoundError("the plotly package is not installed (pip install plotly)")
    p = Path(spec.origin).parent / "package_data" / "plotly.min.js"
    if not p.is_file():
        raise FileNotFoundError(f"{p} is missing from the plotly package")
    return p


# --- plain words -------------------------------------------------------------------------------
_NICE = {**{st.name: st.label for st in STAGES},
         "idle": "idle", "stopped": "stopped", "aborted": "aborted", "fault": "in fault"}


def plain_result(r: dict) -> str:
    """A job result in plain words for the operator: the error, or what was grasped, and whether
    the grasp had to leave the taught contact region (``region_fallback``)."""
    if r.get("status") != "succeeded":
        return (f"Job {r.get('job')} {r.get('status')}: "
                + (plain_message(r["error"], r.get("message", "")) if r.get("error") else str(r.get("message", ""))))
    g = r.get("grasp") or {}
    out = f"Job {r.get('job')} succeeded: grasp executed"
    if g.get("width"):
        out += f", width {1e3 * g['width']:.1f} mm"
    if g.get("region_fallback") and g.get("off_region_m") is not None:
        out += (f"; picked {1e3 * g['off_region_m']:.0f} mm off the taught contact region (nothing "
                "collision-free there). Re-teach if it must be picked there.")
    else:
        out += "."
    held = r.get("held")
    if held and held.get("slip_mm") is not None:
        out += (f" The part stayed in the gripper through the turn (slip {held['slip_mm']:.1f} mm, "
                f"{held['slip_deg']:.1f}°).")
    return out


def plain_message(code: str, message: str = "", detail: dict | None = None) -> str:
    """A worker-facing sentence for an error code of the service or the pendant."""
    detail = detail or {}
    if code == "invalid_state":
        m = re.match(r"'(\w+)' not allowed in state '(\w+)'", message or "")
        if m:
            cmd, st = m.groups()
            return f"{cmd.capitalize()} is not possible now: the cell is {_NICE.get(st, st)}."
        return f"The cell cannot do that in its current state ({message})."
    fixed = {
        "no_job_queued": "There is no job waiting to start.",
        "held": "The cell is on hold: release the hold first.",
        "already_held": "The cell is already on hold.",
        "not_held": "The cell is not on hold.",
        "unknown_demo": "That demonstration is not stored in the cell.",
        "demo_exists": "A different demonstration is already stored under that name. Choose another name.",
        "queue_full": "The job queue is full. Wait until queued jobs have finished.",
        "job_conflict": "This job number was already used for a different job.",
        "job_finished": "That job has already finished.",
        "service_unavailable": "The cell service does not answer. Check that it is running and connected.",
        "no_camera": "This cell has no camera picture for the pendant.",
        "not_in_control": "Another station has control of the cell. Take control first (or ask the MES to release it).",
        "login_required": "You are not logged in (or your login expired). Log in again.",
        "login_failed": "Unknown user or wrong password.",
        "login_locked": message or "Too many failed logins: wait a minute, then try again.",
        "csrf_rejected": "The request was refused (its security token is missing or stale). Reload the page.",
    }
    if code in fixed:
        return fixed[code]
    if code in ("hand_plane_misses_object", "empty_contact_region", "invalid_demonstration"):
        return f"The demonstration cannot be used: {message}. Please show the grasp again."
    if code == "planning_failed":
        return f"No grasp could be planned: {message}."
    if code == "unknown_object":
        return f"The cell does not know this object: {message}."
    if code in ("invalid_payload", "payload_too_large", "invalid_key"):
        return f"The cell refused the request: {message}."
    if code == "part_dropped":
        return (f"The robot did not keep hold of the part: {message}. Check where the part is and "
                "clear it before the next job; if it happens again, re-teach the grasp.")
    if code == "arm_path_collision":
        return (f"No collision-free path for the arm: {message}. Nothing moved. Move the part "
                "or clear the obstacle, then run the job again.")
    if code in ("stage_fault", "internal_error", "executor_error"):
        return f"The cell reported a fault: {message}. Abort, then reset the cell."
    return message or code.replace("_", " ")


class Listener:
    """One open browser event stream: an asyncio queue on the HTTP server's event loop, fed from
    Zenoh's callback threads through ``call_soon_threadsafe``."""

    def __init__(self, loop, operator: str | None, maxsize: int = 1000):
        self.loop = loop
        self.operator = operator
        self.queue: asyncio.Queue = asyncio.Queue(maxsize=maxsize)

    def offer(self, item: tuple[str, Any]) -> None:
        """Thread-safe; a stalled tab drops publications rather than hold up the others."""
        def put():
            if item[0] == "bye":  # the end always gets through
                while not self.queue.empty():
                    self.queue.get_nowait()
            try:
                self.queue.put_nowait(item)
            except asyncio.QueueFull:
                pass

        try:
            self.loop.call_soon_threadsafe(put)
        except RuntimeError:  # the server's loop is gone: nobody listens any more
            pass


class PendantApp:
    """The pendant's logic, between HTTP and Zenoh. One Zenoh client session (``CellClient``);
    publications fan out to every open event stream. Every commanding call names the logged-in
    operator (``operator=``: the service records ``pendant:<operator>`` as the principal).

    While at least one event stream of a logged-in operator is open, a heartbeat thread calls
    ``client.pendant_heartbeat(operator)`` every ``heartbeat_interval_s`` for each such operator;
    with no stream open it sends nothing, so the service sees the pendant as lost.

    Parameters
    ----------
    client : cell.service.client.CellClient
        Connected to the service (or its router); the app closes it.
    settings : PendantSettings
    gripper : ParallelGripper
        The cell's gripper, to draw planned and executed grasps (the pendant plans nothing: a
        preview is the cell's own plan, ``cell/<id>/preview``).
    """

    def __init__(self, client, settings: PendantSettings, gripper: ParallelGripper):
        self.client = client
        self.settings = settings
        self.gripper = gripper
        self._lock = threading.Lock()  # listeners and drafts; never held across a Zenoh call
        self._run_lock = threading.Lock()  # one submission at a time; never taken in callbacks
        self._listeners: set[Listener] = set()
        self._drafts: OrderedDict[str, Any] = OrderedDict()
        self._models: dict[str, tuple[dict, Any]] = {}
        self._active: str | None = None  # the job this pendant started and has not seen end
        self._submitted: set[str] = set()
        self.closed = threading.Event()
        self.heartbeats_sent = 0  # answered heartbeats (a health figure of the loop)
        self._heartbeat = threading.Thread(target=self._heartbeat_loop, name="cell-pendant-heartbeat",
                                           daemon=True)

    # --- bus -> page ---------------------------------------------------------------------------
    def subscribe(self) -> None:
        c = self.client
        c.subscribe("state", lambda s: self._emit("state", s))
        c.subscribe("events", lambda e: self._emit("event", e))
        c.subscribe("jobs/*/progress", lambda p: self._emit("progress", p))
        c.subscribe("jobs/*/result", self._on_result)
        self._heartbeat.start()

    def _on_result(self, r: dict) -> None:
        if r.get("job") == self._active:  # no lock here: run() holds its lock across queries
            self._active = None
        r = dict(r)
        r["plain"] = plain_result(r)
        self._emit("result", r)

    def _emit(self, name: str, data: dict) -> None:
        with self._lock:
            listeners = list(self._listeners)
        for lst in listeners:
            lst.offer((name, data))

    def listen(self, loop, operator: str | None) -> Listener:
        """Register an event stream of ``operator`` (``None`` with the login off)."""
        lst = Listener(loop, operator)
        with self._lock:
            self._listeners.add(lst)
        return lst

    def unlisten(self, lst: Listener) -> None:
        with self._lock:
            self._listeners.discard(lst)

    def stream_operators(self) -> list[str | None]:
        """The operators with at least one open event stream."""
        with self._lock:
            return sorted({lst.operator for lst in self._listeners}, key=lambda o: o or "")

    def _heartbeat_loop(self) -> None:
        """Never dies: a failed heartbeat is logged (once per kind of failure in a row) and the
        next one is tried on time; a missing heartbeat is what the service acts on."""
        last_error = None
        while not self.closed.wait(self.settings.heartbeat_interval_s):
            for op in self.stream_operators():
                if self.closed.is_set():
                    return
                try:
                    self.client.pendant_heartbeat(op)
                    self.heartbeats_sent += 1
                    last_error = None
                except Exception as e:  # noqa: BLE001 - logged; the loop must go on
                    err = getattr(e, "code", type(e).__name__)
                    if err != last_error:
                        log.warning("pendant heartbeat for %s failed: %s: %s", op, err, e)
                    last_error = err

    # --- queries ---------------------------------------------------------------------------------
    def state(self) -> dict:
        return self.client.query("state")

    def demos(self) -> list[dict]:
        return self.client.query("demos")

    def objects(self) -> list[dict]:
        return self.client.query("objects")

    def model(self, oid: str):
        if not _ID.match(oid or ""):
            raise NothingSelected("No object is chosen.")
        if oid not in self._models:
            m = self.client.query(f"objects/{oid}/model")
            self._models[oid] = (m, model_from_json(m))
        return self._models[oid]

    def demo(self, demo_id: str) -> dict:
        if not demo_id:
            raise NothingSelected("No demonstration is selected. Choose one in the list first.")
        if not _ID.match(demo_id):
            raise BadRequest("that is not a demonstration name")
        d = self.client.query(f"demos/{demo_id}")
        _, obj = self.model(d["object"])
        return {"demo": d, "scene": stored_scene(obj, d)}

    def camera_png(self) -> bytes:
        r = self.client.query("camera/image")
        return base64.b64decode(r["png_base64"])

    def job(self, job_id: str) -> dict:
        if not _ID.match(job_id or ""):
            raise BadRequest("that is not a job id")
        st = self.client.query(f"jobs/{job_id}")
        out = {"status": st}
        res = st.get("result") or {}
        g = res.get("grasp")
        if g:
            g2o = np.asarray(g["gripper2object"], float).reshape(4, 4)
            out["grasp"] = grasp_scene(self.gripper, g2o, float(g["width"]),
                                       f"executed grasp: width {1e3 * g['width']:.1f} mm, "
                                       f"score {g.get('score', 0):.2f}")
        return out

    # --- teach: preview, accept, redo ----------------------------------------------------------
    def _keep_draft(self, preview) -> str:
        draft = f"draft-{uuid.uuid4().hex[:10]}"
        with self._lock:
            self._drafts[draft] = preview
            while len(self._drafts) > self.settings.max_drafts:
                self._drafts.popitem(last=False)
        return draft

    def _reply(self, draft: str, preview, **extra) -> dict:
        return {"draft": draft, "object": preview.object, "scene": preview.scene,
                "request": preview.request, **extra}

    def _planned(self, request: dict) -> dict:
        """The cell's own plan of a demonstration (``cell/<id>/preview``: its plan and escape
        stages where it finds the part now) as the 3-D view's grasp; the refusal's reason when
        it plans none."""
        try:
            r = self.client.preview(request, timeout=self.settings.teach_timeout_s)
        except RemoteError as e:
            return {"segments": [], "label": "no grasp planned", "error": e.code, "message": e.message}
        g = r["grasp"]
        g2o = np.asarray(g["gripper2object"], float).reshape(4, 4)
        return grasp_scene(self.gripper, g2o, float(g["width"]),
                           f"planned grasp (LfD-ISF, collision-free {g.get('collision_free')}): opening "
                           f"{g['width'] * 1e3:.0f} mm, fit error {g.get('E_total_mm', float('nan')):.1f} mm",
                           E_total_mm=float(g.get("E_total_mm", float("nan"))), object2base=r["object2base"])

    def preview_hand(self, body: dict) -> dict:
        """Capture the demonstrating hand from the camera, review the grasp core's reading and
        the cell's own plan of it."""
        oid = body.get("object")
        if not oid:
            raise NothingSelected("No object is chosen.")
        grasp = body.get("grasp", "top")
        cap = self.client.query("camera/hand", {"object": oid, "grasp": grasp},
                                timeout=self.settings.teach_timeout_s)
        _, obj = self.model(oid)
        p = hand_preview(obj, cap, self.gripper)
        p.scene["grasp"] = self._planned(p.request)
        return self._reply(self._keep_draft(p), p, hand_px=cap["landmarks_px"])

    def preview_contact(self, body: dict) -> dict:
        """Review a contact region + approach marked on the model and the cell's own plan of it
        (nothing stored)."""
        oid = body.get("object")
        if not oid:
            raise NothingSelected("No object is chosen.")
        _, obj = self.model(oid)
        center = body.get("center")
        if center is not None and (not isinstance(center, list) or len(center) != 3
                                   or not all(isinstance(x, (int, float)) for x in center)):
            raise NothingSelected("No contact point is marked. Click on the object where the fingers should touch.")
        approach = body.get("approach")
        if approach in ("against_surface", "from_above"):
            if center is None:
                raise NothingSelected("No contact point is marked. Click on the object where the fingers should touch.")
            if approach == "from_above":
                approach = [0.0, 0.0, -1.0]
            else:
                approach = (-surface_normal(obj, center)).tolist()
        elif approach is None:
            raise NothingSelected("No approach is chosen.")
        p = contact_preview(obj, center, body.get("radius", self.settings.teach.default_radius), approach,
                            self.settings.teach)
        p.scene["grasp"] = self._planned(p.request)
        return self._reply(self._keep_draft(p), p)

    def accept(self, body: dict, operator: str | None = None) -> dict:
        """Store the reviewed demonstration in the cell (``cell/<id>/teach``)."""
        draft = body.get("draft") or ""
        with self._lock:
            preview = self._drafts.get(draft)
        if preview is None:
            raise UnknownDraft("There is nothing to accept: preview a demonstration first "
                               "(or it was replaced by a newer one).")
        req = dict(preview.request)
        name = (body.get("name") or "").strip()
        if name:
            if not _ID.match(name):
                raise BadRequest("A demonstration name may use letters, digits, '-', '_' and '.' (at most 64).")
            req["id"] = name
        reply = self.client.teach(req, operator=operator)
        with self._lock:
            self._drafts.pop(draft, None)
        out = self.demo(reply["demo"])
        return {"demo": reply["demo"], "skill": reply["skill"], "scene": out["scene"],
                "notice": f"Demonstration '{reply['demo']}' stored."}

    def redo(self, body: dict) -> dict:
        with self._lock:
            self._drafts.pop(body.get("draft") or "", None)
        return {"notice": "Preview discarded. Show or mark the grasp again."}

    # --- run and commands ------------------------------------------------------------------------
    def run(self, body: dict, operator: str | None = None) -> dict:
        """Submit a job with the page's client job id. The same id again (a double click that got
        through, a retried request) is answered from the service's idempotent submission and
        never starts a second run; a new id while this pendant's job still runs is refused."""
        demo = body.get("demo") or ""
        if not demo:
            raise NothingSelected("No demonstration is selected. Choose one in the list first.")
        job = body.get("job") or ""
        if not _ID.match(job):
            raise BadRequest("the run request carries no valid job id; reload the page")
        oid = body.get("object") or ""
        if not oid:
            d = self.client.query(f"demos/{demo}") if _ID.match(demo) else None
            oid = d["object"] if d else ""
        with self._run_lock:
            if job in self._submitted:
                st = self.client.query(f"jobs/{job}")
                return {"ok": True, "job": job, "status": st["status"], "duplicate": True,
                        "notice": f"Job {job} was already started; it was not started again."}
            active = self._active
            if active is not None:
                st = self.client.query(f"jobs/{active}")
                if st["status"] in FINAL:
                    self._active = None
                else:
                    raise JobAlreadyRunning(f"A job is already running (job {active}). "
                                            "Wait for it to finish, or stop it.")
            state = self.client.state()
            if state["state"] != "idle" or state.get("held"):
                what = "on hold" if state.get("held") else _NICE.get(state["state"], state["state"])
                hint = " Reset it first." if state["state"] in ("stopped", "aborted", "fault") else ""
                raise JobAlreadyRunning(f"The cell is {what}; a job can start only when it is idle.{hint}")
            acc = self.client.submit(oid, demo, job, operator=operator)
            self._submitted.add(job)
            self._active = job
            if not acc.get("duplicate"):
                self._start(job, operator)
        acc["notice"] = (f"Job {job} was already started; it was not started again." if acc.get("duplicate")
                         else f"Job {job} started with demonstration '{demo}'.")
        return acc

    def _start(self, job: str, operator: str | None) -> None:
        """Run is the operator's explicit start: the service starts motion only on its point of
        control's ``start`` (taking control disarms auto-start); with auto-start armed nothing
        is sent. A job already started answers ``invalid_state``; any other refusal (``not_in_control``) cancels the
        submitted job so it is not left queued, and is shown to the operator."""
        if self.client.health().get("auto_start_armed"):
            return  # the point of control armed auto-start: the queued job runs by itself
        try:
            self.client.command("start", reason="pendant", operator=operator)
        except RemoteError as e:
            if e.code == "invalid_state":
                return
            try:
                self.client.cancel(job, operator=operator)
            finally:
                self._active = None
            raise

    def command(self, name: str, operator: str | None = None) -> dict:
        if name not in COMMANDS:
            raise BadRequest(f"unknown command '{name}'")
        r = self.client.command(name, reason="pendant", operator=operator)
        r["notice"] = f"{name.capitalize()} sent: the cell is {_NICE.get(r['state'], r['state'])}."
        return r

    def control(self, body: dict, operator: str | None = None) -> dict:
        """Take the cell's control mode for this pendant (``local``); the MES takes ``remote``
        itself. Only the owner of the mode may start motion; anyone may stop or abort."""
        mode = body.get("mode", "local")
        if mode != "local":
            raise BadRequest("the pendant can only take local control; the MES takes remote control itself")
        r = self.client.control("local", operator=operator)
        ctl = r.get("control") or {}
        r["notice"] = f"Control taken: the cell is in {ctl.get('mode', 'local')} mode, owner {ctl.get('owner', operator)}."
        return r

    def stop_streams(self) -> None:
        """End every event stream and the heartbeat (before the HTTP server shuts down)."""
        self.closed.set()
        self._emit("bye", {})

    def close(self) -> None:
        self.stop_streams()
        if self._heartbeat.is_alive():
            self._heartbeat.join(self.settings.zenoh_timeout_s + 1.0)
        self.client.close()


def _error_body(e: Exception) -> tuple[int, dict]:
    if isinstance(e, CellError):
        code = e.code
        detail = e.detail if isinstance(e.detail, dict) else {}
        status = getattr(e, "status", None) or (HTTPStatus.SERVICE_UNAVAILABLE if isinstance(e, ServiceUnavailable) else (
            HTTPStatus.CONFLICT if code in ("invalid_state", "job_already_running", "held", "no_job_queued",
                                            "demo_exists", "job_conflict", "not_in_control")
            else HTTPStatus.BAD_REQUEST))
        if isinstance(e, RemoteError) and code in ("internal_error",):
            status = HTTPStatus.BAD_GATEWAY
        try:
            json.dumps(detail)
        except (TypeError, ValueError):
            detail = {}
        return status, {"error": code, "message": plain_message(code, e.message, detail), "detail": detail,
                        "raw": e.message}
    log.error("pendant handler: %r", e, exc_info=True)
    return HTTPStatus.INTERNAL_SERVER_ERROR, {"error": "internal_error",
                                              "message": f"The pendant hit an internal error ({type(e).__name__})."}




def is_loopback(host: str) -> bool:
    """Whether a bind address is loopback only (``localhost``, 127/8, ``::1``)."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def check_bind(host: str, settings: PendantSettings, insecure: bool) -> None:
    """Refuse to listen beyond loopback with the login turned off, unless ``insecure``.

    Raises
    ------
    InsecureBind
    """
    if settings.login.enabled or is_loopback(host):
        return
    if not insecure:
        raise InsecureBind(f"the pendant's login is off (pendant.yaml login.enabled: false): it may listen "
                           f"on loopback only, not on {host!r}, unless started with --insecure")
    log.warning("INSECURE: the pendant listens on %s with its login turned off: anyone who reaches "
                "this address can move the robot", host)
