"""The pendant's HTTP server: static page + a small JSON/SSE API, every handler a Zenoh client of
the cell service (``cell/<id>/...``), exactly as the MES is. The page never reaches the state
machine; the service stays the one source of truth for commands and state.

Standard library only (``http.server.ThreadingHTTPServer``). The page's JavaScript is our own
(``static/``) plus plotly.js served from the installed ``plotly`` package at run time.
API: ``docs/pendant.md``.
"""

from __future__ import annotations

import base64
import json
import logging
import queue
import re
import threading
import time
import uuid
from collections import OrderedDict
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any, Callable
from urllib.parse import unquote, urlsplit

from cell.errors import CellError

from .config import PendantSettings, load_pendant_config
from .errors import BadRequest, JobAlreadyRunning, NothingSelected, UnknownDraft

log = logging.getLogger("cell.pendant")

STATIC = Path(__file__).resolve().parent / "static"
_ID = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")
COMMANDS = ("start", "stop", "abort", "reset", "hold", "unhold")
JOB_STATES = ("teach", "localise", "plan", "escape", "execute", "post_rotate")
FINAL = ("succeeded", "failed", "aborted", "cancelled", "interrupted")
_TYPES = {".html": "text/html; charset=utf-8", ".js": "text/javascript; charset=utf-8",
          ".css": "text/css; charset=utf-8", ".png": "image/png", ".svg": "image/svg+xml"}


def plotly_js_path() -> Path:
    """plotly.min.js inside the installed ``plotly`` wheel (a dependency of open3d)."""
    import importlib.util

    spec = importlib.util.find_spec("plotly")
    if spec is None or spec.origin is None:
        raise FileNotFoundError("the plotly package is not installed (pip install plotly)")
    p = Path(spec.origin).parent / "package_data" / "plotly.min.js"
    if not p.is_file():
        raise FileNotFoundError(f"{p} is missing from the plotly package")
    return p


# --- plain words -------------------------------------------------------------------------------
_NICE = {"teach": "teaching", "localise": "localising the object", "plan": "planning",
         "escape": "checking collisions", "execute": "moving the robot", "post_rotate": "turning the part",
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
    if code in ("stage_fault", "internal_error", "executor_error"):
        return f"The cell reported a fault: {message}. Abort, then reset the cell."
    return message or code.replace("_", " ")


class PendantApp:
    """The pendant's logic, between HTTP and Zenoh. One Zenoh client session (``CellClient``);
    publications fan out to every open event stream.

    Parameters
    ----------
    client : cell.service.client.CellClient
        Connected to the service (or its router); the app closes it.
    settings : PendantSettings
    """

    def __init__(self, client, settings: PendantSettings):
        from cell.grasp.isf import load_planner_config
        from cell.model.gripper import load_gripper

        self.client = client
        self.settings = settings
        self.gripper = load_gripper()
        self.planner = load_planner_config()
        self._lock = threading.Lock()  # listeners and drafts; never held across a Zenoh call
        self._run_lock = threading.Lock()  # one submission at a time; never taken in callbacks
        self._listeners: set[queue.Queue] = set()
        self._drafts: OrderedDict[str, Any] = OrderedDict()
        self._models: dict[str, tuple[dict, Any]] = {}
        self._active: str | None = None  # the job this pendant started and has not seen end
        self._submitted: set[str] = set()
        self.closed = threading.Event()

    # --- bus -> page ---------------------------------------------------------------------------
    def subscribe(self) -> None:
        c = self.client
        c.subscribe("state", lambda s: self._emit("state", s))
        c.subscribe("events", lambda e: self._emit("event", e))
        c.subscribe("jobs/*/progress", lambda p: self._emit("progress", p))
        c.subscribe("jobs/*/result", self._on_result)

    def _on_result(self, r: dict) -> None:
        if r.get("job") == self._active:  # no lock here: run() holds its lock across queries
            self._active = None
        r = dict(r)
        r["plain"] = plain_result(r)
        self._emit("result", r)

    def _emit(self, name: str, data: dict) -> None:
        with self._lock:
            listeners = list(self._listeners)
        for q in listeners:
            try:
                q.put_nowait((name, data))
            except queue.Full:  # a stalled browser tab must not hold up the others
                pass

    def listen(self) -> queue.Queue:
        q: queue.Queue = queue.Queue(maxsize=1000)
        with self._lock:
            self._listeners.add(q)
        return q

    def unlisten(self, q: queue.Queue) -> None:
        with self._lock:
            self._listeners.discard(q)

    # --- queries ---------------------------------------------------------------------------------
    def state(self) -> dict:
        return self.client.query("state")

    def demos(self) -> list[dict]:
        return self.client.query("demos")

    def objects(self) -> list[dict]:
        return self.client.query("objects")

    def model(self, oid: str):
        from .review import model_from_json

        if not _ID.match(oid or ""):
            raise NothingSelected("No object is chosen.")
        if oid not in self._models:
            m = self.client.query(f"objects/{oid}/model")
            self._models[oid] = (m, model_from_json(m))
        return self._models[oid]

    def demo(self, demo_id: str) -> dict:
        from .review import stored_scene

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
        from .review import grasp_scene

        if not _ID.match(job_id or ""):
            raise BadRequest("that is not a job id")
        st = self.client.query(f"jobs/{job_id}")
        out = {"status": st}
        res = st.get("result") or {}
        g = res.get("grasp")
        if g:
            import numpy as np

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

    def preview_hand(self, body: dict) -> dict:
        """Capture the demonstrating hand from the camera and review the grasp core's reading."""
        from .review import hand_preview

        oid = body.get("object")
        if not oid:
            raise NothingSelected("No object is chosen.")
        grasp = body.get("grasp", "top")
        cap = self.client.query("camera/hand", {"object": oid, "grasp": grasp},
                                timeout=self.settings.teach_timeout_s)
        _, obj = self.model(oid)
        p = hand_preview(obj, cap, self.gripper, self.planner)
        return self._reply(self._keep_draft(p), p, hand_px=cap["landmarks_px"])

    def preview_contact(self, body: dict) -> dict:
        """Review a contact region + approach marked on the model (nothing stored)."""
        from .review import contact_preview, surface_normal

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
                            self.settings.teach, self.gripper, self.planner)
        return self._reply(self._keep_draft(p), p)

    def accept(self, body: dict) -> dict:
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
        reply = self.client.query("teach", req, timeout=self.settings.teach_timeout_s)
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
    def run(self, body: dict) -> dict:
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
            acc = self.client.submit(oid, demo, job)
            self._submitted.add(job)
            self._active = job
        acc["notice"] = (f"Job {job} was already started; it was not started again." if acc.get("duplicate")
                         else f"Job {job} started with demonstration '{demo}'.")
        return acc

    def command(self, name: str) -> dict:
        if name not in COMMANDS:
            raise BadRequest(f"unknown command '{name}'")
        r = self.client.command(name, reason="pendant")
        r["notice"] = f"{name.capitalize()} sent: the cell is {_NICE.get(r['state'], r['state'])}."
        return r

    def close(self) -> None:
        self.closed.set()
        self._emit("bye", {})
        self.client.close()


def _error_body(e: Exception) -> tuple[int, dict]:
    from cell.service.errors import RemoteError, ServiceUnavailable

    if isinstance(e, CellError):
        code = e.code
        detail = e.detail if isinstance(e.detail, dict) else {}
        status = HTTPStatus.SERVICE_UNAVAILABLE if isinstance(e, ServiceUnavailable) else (
            HTTPStatus.CONFLICT if code in ("invalid_state", "job_already_running", "held", "no_job_queued",
                                            "demo_exists", "job_conflict") else HTTPStatus.BAD_REQUEST)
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


class _Handler(BaseHTTPRequestHandler):
    server_version = "cell-pendant/1"
    protocol_version = "HTTP/1.1"

    @property
    def app(self) -> PendantApp:
        return self.server.app  # type: ignore[attr-defined]

    def log_message(self, fmt, *args) -> None:  # keep test output quiet; errors are logged
        log.debug("%s " + fmt, self.address_string(), *args)

    # --- responses ---------------------------------------------------------------------------
    def _send(self, status: int, body: bytes, ctype: str, cache: bool = False) -> None:
        self.send_response(status)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "max-age=3600" if cache else "no-store")
        self.send_header("X-Content-Type-Options", "nosniff")
        self.end_headers()
        if self.command != "HEAD":
            self.wfile.write(body)

    def _json(self, status: int, obj) -> None:
        self._send(status, json.dumps(obj).encode(), "application/json")

    def _call(self, fn: Callable[[], Any]) -> None:
        try:
            out = fn()
        except Exception as e:
            status, body = _error_body(e)
            self._json(status, body)
            return
        if isinstance(out, tuple):  # (bytes, content type)
            self._send(200, out[0], out[1])
        else:
            self._json(200, out)

    def _body(self) -> dict:
        n = int(self.headers.get("Content-Length") or 0)
        if n > self.server.app.settings.max_body_bytes:  # type: ignore[attr-defined]
            raise BadRequest("the request is too large")
        raw = self.rfile.read(n) if n else b"{}"
        try:
            obj = json.loads(raw or b"{}")
        except ValueError:
            raise BadRequest("the request is not JSON") from None
        if not isinstance(obj, dict):
            raise BadRequest("the request must be a JSON object")
        return obj

    # --- routes ------------------------------------------------------------------------------
    def do_HEAD(self) -> None:
        self.do_GET()

    def do_GET(self) -> None:
        path = unquote(urlsplit(self.path).path)
        app = self.app
        if path in ("/", "/index.html"):
            self._file(STATIC / "index.html")
        elif path.startswith("/static/"):
            name = path[len("/static/"):]
            if "/" in name or name.startswith(".") or not (STATIC / name).is_file():
                self._json(404, {"error": "not_found", "message": "no such file"})
            else:
                self._file(STATIC / name)
        elif path == "/favicon.ico":
            self._send(204, b"", "image/x-icon", cache=True)
        elif path == "/vendor/plotly.min.js":
            self._file(plotly_js_path(), cache=True)
        elif path == "/api/state":
            self._call(app.state)
        elif path == "/api/events":
            self._events()
        elif path == "/api/demos":
            self._call(app.demos)
        elif path.startswith("/api/demos/"):
            self._call(lambda: app.demo(path[len("/api/demos/"):]))
        elif path == "/api/objects":
            self._call(app.objects)
        elif path.startswith("/api/objects/"):
            self._call(lambda: app.model(path[len("/api/objects/"):])[0])
        elif path == "/api/camera.png":
            self._call(lambda: (app.camera_png(), "image/png"))
        elif path.startswith("/api/jobs/"):
            self._call(lambda: app.job(path[len("/api/jobs/"):]))
        elif path == "/api/config":
            t = app.settings.teach
            self._json(200, {"default_radius": t.default_radius, "max_radius": t.max_radius,
                             "min_approach_angle": t.min_approach_angle})
        else:
            self._json(404, {"error": "not_found", "message": f"no page {path}"})

    def do_POST(self) -> None:
        path = urlsplit(self.path).path
        app = self.app
        routes = {"/api/teach/hand": app.preview_hand, "/api/teach/contact": app.preview_contact,
                  "/api/teach/accept": app.accept, "/api/teach/redo": app.redo, "/api/run": app.run}
        if path in routes:
            self._call(lambda: routes[path](self._body()))
        elif path.startswith("/api/cmd/"):
            name = path[len("/api/cmd/"):]
            self._call(lambda: (self._body(), app.command(name))[1])
        else:
            self._json(404, {"error": "not_found", "message": f"no action {path}"})

    def _file(self, p: Path, cache: bool = False) -> None:
        self._send(200, p.read_bytes(), _TYPES.get(p.suffix, "application/octet-stream"), cache)

    def _events(self) -> None:
        """Server-sent events: the current state first, then every publication."""
        app = self.app
        q = app.listen()
        self.send_response(200)
        self.send_header("Content-Type", "text/event-stream")
        self.send_header("Cache-Control", "no-store")
        self.send_header("Connection", "close")
        self.end_headers()
        self.close_connection = True
        try:
            try:
                self._sse("state", app.state())
            except CellError as e:
                self._sse("notice", {"message": plain_message(e.code, e.message)})
            keep = app.settings.sse_keepalive_s
            last = time.monotonic()
            while not app.closed.is_set():
                try:
                    name, data = q.get(timeout=0.5)
                except queue.Empty:
                    if time.monotonic() - last > keep:
                        self.wfile.write(b": keep-alive\n\n")
                        self.wfile.flush()
                        last = time.monotonic()
                    continue
                if name == "bye":
                    break
                self._sse(name, data)
                last = time.monotonic()
        except (BrokenPipeError, ConnectionResetError, OSError):
            pass  # the tab went away
        finally:
            app.unlisten(q)

    def _sse(self, name: str, data) -> None:
        self.wfile.write(f"event: {name}\ndata: {json.dumps(data)}\n\n".encode())
        self.wfile.flush()


class PendantServer:
    """HTTP server + :class:`PendantApp`, on its own thread.

    Parameters
    ----------
    connect : str
        Zenoh endpoint of the service or its router.
    cell_id : str
    port : int
        TCP port; 0 picks a free one (see :attr:`url`).
    host : str, optional
        Bind address (default ``pendant.yaml`` ``host``, loopback).
    user, password : str, optional
        Zenoh principal (``pendant``) when the service runs with auth.
    """

    def __init__(self, connect: str, cell_id: str = "cell1", port: int = 8080, host: str | None = None,
                 user: str | None = None, password: str | None = None,
                 settings: PendantSettings | None = None):
        self.settings = settings or load_pendant_config()
        self.connect = connect
        self.cell_id = cell_id
        self.host = host or self.settings.host
        self.port = port
        self.user, self.password = user, password
        self.app: PendantApp | None = None
        self.httpd: ThreadingHTTPServer | None = None
        self._thread: threading.Thread | None = None

    @property
    def url(self) -> str:
        host, port = self.httpd.server_address[:2] if self.httpd else (self.host, self.port)
        return f"http://{host}:{port}/"

    def start(self, wait_alive_s: float = 5.0) -> "PendantServer":
        from cell.service.client import CellClient

        client = CellClient(self.connect, self.cell_id, self.user, self.password,
                            timeout=self.settings.zenoh_timeout_s, retry_s=wait_alive_s)
        try:
            client.wait_alive(wait_alive_s)
            self.app = PendantApp(client, self.settings)
            self.app.subscribe()
            httpd = ThreadingHTTPServer((self.host, self.port), _Handler)
        except BaseException:
            client.close()
            raise
        httpd.daemon_threads = True
        httpd.block_on_close = False
        httpd.app = self.app  # type: ignore[attr-defined]
        self.httpd = httpd
        self._thread = threading.Thread(target=httpd.serve_forever, kwargs={"poll_interval": 0.2},
                                        name="cell-pendant-http", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        if self.httpd is not None:
            self.httpd.shutdown()
            self.httpd.server_close()
        if self.app is not None:
            self.app.close()
        if self._thread is not None:
            self._thread.join(2.0)

    def __enter__(self) -> "PendantServer":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()


def _client_endpoint(cfg, endpoint: str) -> str:
    """Where the pendant's session connects: the service's own listener (peer mode, a wildcard
    address turned into loopback) or the first router (client mode)."""
    if cfg.bus.mode == "client" and cfg.bus.connect:
        return cfg.bus.connect[0]
    return re.sub(r"/(0\.0\.0\.0|\[::\]):", "/127.0.0.1:", endpoint)


def start_for_service(cfg, endpoint: str, port: int | None = None,
                      out: Callable[[str], None] = print) -> PendantServer | None:
    """Start the pendant next to a running service (``cell serve``); ``None`` if disabled.

    ``port`` overrides ``cfg.pendant.port``; 0 disables the pendant. With ``auth.enabled`` the
    pendant needs its own principal: ``CELL_PENDANT_USER`` (default ``pendant``) and the file
    named by ``CELL_PENDANT_PASSWORD_FILE``.
    """
    import os

    port = cfg.pendant.port if port is None else int(port)
    if port == 0:
        return None
    user = password = None
    if cfg.auth.enabled:
        pw_file = os.environ.get("CELL_PENDANT_PASSWORD_FILE")
        if not pw_file:
            out("pendant: not started: auth is on and CELL_PENDANT_PASSWORD_FILE is not set")
            return None
        user = os.environ.get("CELL_PENDANT_USER", "pendant")
        password = Path(pw_file).read_text(encoding="utf-8").strip()
    try:
        srv = PendantServer(_client_endpoint(cfg, endpoint), cfg.cell_id, port, user=user,
                            password=password).start()
    except (OSError, CellError) as e:  # a busy port must not take the service down with it
        out(f"pendant: not started on port {port}: {e}")
        return None
    out(f"pendant: {srv.url} (Zenoh client of {srv.connect})")
    return srv
