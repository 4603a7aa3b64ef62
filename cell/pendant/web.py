"""The pendant's HTTP layer: a Starlette app (run on uvicorn by ``runner.PendantServer``).

Every request passes, in this order (``docs/pendant.md`` "Security"):

1. :class:`Guard` (pure ASGI, outermost): the ``Host`` header must name an ``allowed_hosts``
   entry (else 403, against DNS rebinding); an ``Origin`` header must equal the page's own
   origin, and a state-changing request (POST) must carry one (else 403: a cross-site form or
   ``fetch`` with ``text/plain`` is refused before any handler runs); a POST needs a plain
   decimal ``Content-Length`` (missing, negative, malformed or chunked: 400) of at most
   ``max_body_bytes`` (else 413, answered at once, the body left unread and the connection
   closed); the body stream is counted while it is read too (413 past the limit). Only GET,
   HEAD and POST are served (405).
2. Starlette's ``SessionMiddleware``: a signed cookie (HttpOnly, SameSite=Strict) carrying only
   a random session id; the session itself (operator, CSRF token, login time) lives in this
   server's memory (:class:`Sessions`), so logout and expiry take effect at once and a restart
   logs everyone out. The signing key is random per process.
3. The routes: everything under ``/api/`` except ``/api/login`` needs a session (401), the page
   ``/`` redirects to ``/login`` without one; every POST except the login also needs this
   session's CSRF token in the ``X-CSRF-Token`` header (403) and an ``application/json`` body
   (415). The login itself is guarded by the Origin check (no session exists yet).

Blocking work (Zenoh queries, the grasp core) runs in Starlette's thread pool; server-sent events
are a ``StreamingResponse`` (``text/event-stream``) fed from an asyncio queue.
"""

from __future__ import annotations

import asyncio
import hmac
import json
import logging
import re
import secrets
import threading
import time
from dataclasses import dataclass
from typing import Any, Awaitable, Callable

from starlette.applications import Starlette
from starlette.concurrency import run_in_threadpool
from starlette.datastructures import Headers, MutableHeaders
from starlette.exceptions import HTTPException
from starlette.middleware import Middleware
from starlette.middleware.sessions import SessionMiddleware
from starlette.requests import Request
from starlette.responses import FileResponse, JSONResponse, RedirectResponse, Response, StreamingResponse
from starlette.routing import Mount, Route
from starlette.staticfiles import StaticFiles

from cell.errors import CellError
from cell.pipeline.stages import stages_json

from .config import PendantSettings
from .errors import (BadContentLength, BadRequest, BodyTooLarge, CsrfRejected, ForeignHost, ForeignOrigin,
                     LoginFailed, LoginLocked, LoginRequired, MethodNotAllowed, PendantError, UnsupportedMediaType)
from .server import STATIC, PendantApp, _error_body, plain_message, plotly_js_path
from .users import Authenticator

log = logging.getLogger("cell.pendant")

SAFE_METHODS = ("GET", "HEAD")
SERVED_METHODS = ("GET", "HEAD", "POST")
CSRF_HEADER = "x-csrf-token"
_LENGTH = re.compile(r"^[0-9]{1,15}$")
SECURITY_HEADERS = (("x-content-type-options", "nosniff"), ("x-frame-options", "DENY"),
                    ("content-security-policy", "frame-ancestors 'none'"),
                    ("referrer-policy", "same-origin"), ("cache-control", "no-store"))


# --- sessions ----------------------------------------------------------------------------------
@dataclass(frozen=True)
class OperatorSession:
    sid: str
    user: str | None  # None: the login is turned off
    csrf: str
    created: float  # time.monotonic() of the login


class Sessions:
    """The logged-in sessions of this server process, by random id (the cookie holds only it).

    Parameters
    ----------
    max_age_s : float
        A session ends this long after its login.
    """

    def __init__(self, max_age_s: float):
        self.max_age_s = max_age_s
        self._lock = threading.Lock()
        self._by_sid: dict[str, OperatorSession] = {}

    def new(self, user: str | None) -> OperatorSession:
        s = OperatorSession(secrets.token_urlsafe(32), user, secrets.token_urlsafe(32), time.monotonic())
        with self._lock:
            now = time.monotonic()
            for sid in [k for k, v in self._by_sid.items() if now - v.created > self.max_age_s]:
                del self._by_sid[sid]
            self._by_sid[s.sid] = s
        return s

    def get(self, sid: Any) -> OperatorSession | None:
        if not isinstance(sid, str):
            return None
        with self._lock:
            s = self._by_sid.get(sid)
            if s is not None and time.monotonic() - s.created > self.max_age_s:
                del self._by_sid[sid]
                s = None
        return s

    def drop(self, sid: str) -> None:
        with self._lock:
            self._by_sid.pop(sid, None)


# --- the guard ---------------------------------------------------------------------------------
def host_name(host: str) -> str:
    """The name part of a ``Host`` header value (``[::1]:8080`` -> ``::1``), lower case."""
    host = host.strip().lower()
    if host.startswith("["):
        end = host.find("]")
        return host[1:end] if end > 0 else ""
    name, sep, port = host.rpartition(":")
    return name if sep and port.isdigit() else host


def _deny(e: PendantError) -> Response:
    status, body = _error_body(e)
    # a refused body stays unread: the connection cannot carry another request after it
    close = isinstance(e, (BadContentLength, BodyTooLarge))
    return JSONResponse(body, status, headers={"connection": "close"} if close else None)


class Guard:
    """Host allow-list, Origin check, Content-Length and body-size limits (see the module
    docstring), and the security headers on every response. Pure ASGI, so a refused request
    never reaches the routes and a streamed response is not buffered.

    Parameters
    ----------
    app : ASGI app
    settings : PendantSettings
    """

    def __init__(self, app, settings: PendantSettings):
        self.app = app
        self.allowed = {h.lower().strip("[]") for h in settings.allowed_hosts}
        self.limit = settings.max_body_bytes

    def check(self, scope) -> None:
        """Raise the named error a request is refused with, or return."""
        h = Headers(scope=scope)
        method = scope["method"]
        hosts = h.getlist("host")
        if len(hosts) != 1 or host_name(hosts[0]) not in self.allowed:
            raise ForeignHost(f"host {hosts[0] if hosts else '(none)'!r} is not served here")
        own = f"{scope['scheme']}://{hosts[0].strip().lower()}"
        origins = h.getlist("origin")
        if len(origins) > 1 or (origins and origins[0].strip().lower() != own):
            raise ForeignOrigin(f"requests from {origins[0] if origins else ''!r} are refused (this page is {own})")
        if method not in SAFE_METHODS and not origins:
            raise ForeignOrigin("a state-changing request must carry the page's Origin")
        if method not in SERVED_METHODS:
            raise MethodNotAllowed(f"method {method} is not served")
        if h.getlist("transfer-encoding"):
            raise BadContentLength("chunked request bodies are refused: send a Content-Length")
        lengths = h.getlist("content-length")
        if method in SAFE_METHODS and not lengths:
            return
        if len(lengths) != 1 or not _LENGTH.match(lengths[0].strip()):
            raise BadContentLength("a request body needs one Content-Length: a non-negative whole number "
                                   f"(got {lengths if lengths else 'none'})")
        n = int(lengths[0])
        if n > self.limit:
            raise BodyTooLarge(f"the request body ({n} bytes) is larger than {self.limit} bytes")

    async def __call__(self, scope, receive, send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return

        async def send_with_headers(message) -> None:
            if message["type"] == "http.response.start":
                message.setdefault("headers", [])
                headers = MutableHeaders(scope=message)
                for k, v in SECURITY_HEADERS:
                    headers.setdefault(k, v)
            await send(message)

        try:
            self.check(scope)
        except PendantError as e:
            log.info("pendant: refused %s %s: %s", scope["method"], scope["path"], e.code)
            await _deny(e)(scope, receive, send_with_headers)
            return
        seen = 0

        async def receive_limited():
            nonlocal seen
            message = await receive()
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                if seen > self.limit:  # whatever the header said: counted as it arrives
                    raise BodyTooLarge(f"the request body is larger than {self.limit} bytes")
            return message

        await self.app(scope, receive_limited, send_with_headers)


# --- the app -----------------------------------------------------------------------------------
class Web:
    """The Starlette app of one :class:`PendantApp` (``asgi``), its sessions and its login.

    Parameters
    ----------
    app : PendantApp
    settings : PendantSettings
    """

    def __init__(self, app: PendantApp, settings: PendantSettings):
        self.app = app
        self.settings = settings
        self.sessions = Sessions(settings.login.session_max_age_s)
        self.auth = Authenticator(settings.login) if settings.login.enabled else None
        self._failures: dict[tuple[str, str], list[float]] = {}  # (client address, name) -> failure times
        self._failures_lock = threading.Lock()
        self._plotly = plotly_js_path()
        e = self._endpoint
        a = app
        routes = [
            Route("/", self.index), Route("/index.html", self.index), Route("/login", self.login_page),
            Route("/favicon.ico", lambda r: Response(status_code=204, headers={"cache-control": "max-age=3600"})),
            Route("/vendor/plotly.min.js", lambda r: FileResponse(self._plotly,
                                                                  headers={"cache-control": "max-age=3600"})),
            Mount("/static", StaticFiles(directory=STATIC)),
            Route("/api/login", e(self.login, write=True, public=True), methods=["POST"]),
            Route("/api/logout", e(self.logout, write=True), methods=["POST"]),
            Route("/api/session", e(self.session_info, create=True)),
            Route("/api/events", self.events),
            Route("/api/state", e(lambda r, s, b: run_in_threadpool(a.state))),
            Route("/api/demos", e(lambda r, s, b: run_in_threadpool(a.demos))),
            Route("/api/demos/{demo_id}", e(lambda r, s, b: run_in_threadpool(a.demo, r.path_params["demo_id"]))),
            Route("/api/objects", e(lambda r, s, b: run_in_threadpool(a.objects))),
            Route("/api/objects/{oid}",
                  e(lambda r, s, b: run_in_threadpool(lambda: a.model(r.path_params["oid"])[0]))),
            Route("/api/camera.png", e(self.camera)),
            Route("/api/jobs/{job_id}", e(lambda r, s, b: run_in_threadpool(a.job, r.path_params["job_id"]))),
            Route("/api/config", e(self.config)),
            Route("/api/teach/hand", e(lambda r, s, b: run_in_threadpool(a.preview_hand, b), write=True),
                  methods=["POST"]),
            Route("/api/teach/contact", e(lambda r, s, b: run_in_threadpool(a.preview_contact, b), write=True),
                  methods=["POST"]),
            Route("/api/teach/accept", e(lambda r, s, b: run_in_threadpool(a.accept, b, s.user), write=True),
                  methods=["POST"]),
            Route("/api/teach/redo", e(lambda r, s, b: run_in_threadpool(a.redo, b), write=True),
                  methods=["POST"]),
            Route("/api/run", e(lambda r, s, b: run_in_threadpool(a.run, b, s.user), write=True),
                  methods=["POST"]),
            Route("/api/cmd/{name}",
                  e(lambda r, s, b: run_in_threadpool(a.command, r.path_params["name"], s.user), write=True),
                  methods=["POST"]),
            Route("/api/control", e(lambda r, s, b: run_in_threadpool(a.control, b, s.user), write=True),
                  methods=["POST"]),
        ]
        login = settings.login
        middleware = [
            Middleware(Guard, settings=settings),
            Middleware(SessionMiddleware, secret_key=secrets.token_urlsafe(32), session_cookie=login.cookie_name,
                       max_age=login.session_max_age_s, same_site="strict", https_only=False),
        ]
        self.asgi = Starlette(routes=routes, middleware=middleware,
                              exception_handlers={404: self._not_found, 405: self._not_found})

    # --- plumbing ------------------------------------------------------------------------------
    async def _not_found(self, request: Request, exc: HTTPException) -> Response:
        code = "not_found" if exc.status_code == 404 else "method_not_allowed"
        return JSONResponse({"error": code, "message": f"no {request.method} {request.url.path}"}, exc.status_code)

    def session(self, request: Request, create: bool = False) -> OperatorSession:
        """The request's session; with the login off, ``create`` opens an anonymous one.

        Raises
        ------
        LoginRequired
        """
        s = self.sessions.get(request.session.get("sid"))
        if s is not None:
            return s
        if not self.settings.login.enabled and create:
            s = self.sessions.new(None)
            request.session["sid"] = s.sid
            return s
        raise LoginRequired("Log in first.")

    @staticmethod
    def _csrf(request: Request, s: OperatorSession) -> None:
        token = request.headers.get(CSRF_HEADER, "")
        if not token or not hmac.compare_digest(token.encode(), s.csrf.encode()):
            raise CsrfRejected("this request lacks the session's CSRF token (X-CSRF-Token)")

    @staticmethod
    async def _json_body(request: Request) -> dict:
        ctype = request.headers.get("content-type", "").split(";")[0].strip().lower()
        if ctype != "application/json":
            raise UnsupportedMediaType(f"the request body must be application/json, not {ctype or 'untyped'}")
        raw = b"".join([chunk async for chunk in request.stream()])  # counted by Guard as it arrives
        try:
            obj = json.loads(raw or b"{}")
        except ValueError:
            raise BadRequest("the request is not JSON") from None
        if not isinstance(obj, dict):
            raise BadRequest("the request must be a JSON object")
        return obj

    def _endpoint(self, fn: Callable[[Request, OperatorSession | None, dict | None], Awaitable[Any]],
                  write: bool = False, public: bool = False, create: bool = False):
        """An API route: session (unless ``public``), then for ``write`` the CSRF token (unless
        ``public``) and the JSON body; errors as ``{"error", "message", ...}`` JSON."""
        async def endpoint(request: Request) -> Response:
            try:
                s = None if public else self.session(request, create)
                body = None
                if write:
                    if s is not None:
                        self._csrf(request, s)
                    body = await self._json_body(request)
                out = await fn(request, s, body)
            except Exception as e:  # noqa: BLE001 - every failure becomes a named JSON answer
                if isinstance(e, PendantError) and getattr(e, "status", None):
                    return _deny(e)
                status, b = _error_body(e)
                return JSONResponse(b, status)
            return out if isinstance(out, Response) else JSONResponse(out)

        return endpoint

    # --- pages ---------------------------------------------------------------------------------
    async def index(self, request: Request) -> Response:
        try:
            self.session(request, create=True)
        except LoginRequired:
            return RedirectResponse("/login", status_code=303)
        return FileResponse(STATIC / "index.html")

    async def login_page(self, request: Request) -> Response:
        if not self.settings.login.enabled:
            return RedirectResponse("/", status_code=303)
        return FileResponse(STATIC / "login.html")

    # --- login ---------------------------------------------------------------------------------
    async def login(self, request: Request, _s, body: dict) -> dict:
        if self.auth is None:
            raise BadRequest("the pendant's login is turned off")
        user, password = body.get("user"), body.get("password")
        who = (request.client.host if request.client else "?", str(user)[:64])
        lim = self.settings.login
        with self._failures_lock:
            now = time.monotonic()
            if len(self._failures) > 1024:  # many names tried: forget the stale ones
                self._failures = {k: v for k, v in self._failures.items() if v and now - v[-1] < lim.failure_window_s}
            recent = [t for t in self._failures.pop(who, []) if now - t < lim.failure_window_s]
            if recent:
                self._failures[who] = recent
            if len(recent) >= lim.max_failures:  # refused before scrypt: no guessing, no CPU burnt
                wait = lim.failure_window_s - (now - recent[0])
                raise LoginLocked(f"Too many failed logins for {who[1]!r}: try again in {wait:.0f} s.")
        if not await run_in_threadpool(self.auth.check, user, password):
            with self._failures_lock:
                self._failures.setdefault(who, []).append(time.monotonic())
            log.warning("pendant: failed login for %r from %s", who[1], who[0])
            raise LoginFailed("Unknown user or wrong password.")
        with self._failures_lock:
            self._failures.pop(who, None)
        old = request.session.get("sid")
        if isinstance(old, str):
            self.sessions.drop(old)
        request.session.clear()  # a fresh id on every login (no session fixation)
        s = self.sessions.new(user)
        request.session["sid"] = s.sid
        log.info("pendant: operator %s logged in", user)
        return {"user": user, "csrf": s.csrf}

    async def logout(self, request: Request, s: OperatorSession, _b) -> dict:
        self.sessions.drop(s.sid)
        request.session.clear()
        return {"notice": "Logged out."}

    async def session_info(self, request: Request, s: OperatorSession, _b) -> dict:
        return {"user": s.user, "csrf": s.csrf, "login": self.settings.login.enabled}

    # --- other reads ---------------------------------------------------------------------------
    async def camera(self, request: Request, s, _b) -> Response:
        return Response(await run_in_threadpool(self.app.camera_png), media_type="image/png")

    async def config(self, request: Request, s, _b) -> dict:
        t = self.settings.teach
        return {"default_radius": t.default_radius, "max_radius": t.max_radius,
                "min_approach_angle": t.min_approach_angle, "stages": stages_json()}

    # --- server-sent events --------------------------------------------------------------------
    async def events(self, request: Request) -> Response:
        """The current state first, then every publication; ends on logout, expiry or shutdown.
        The stream counts as connected (for the heartbeat) from its first event until the
        browser goes away: Starlette cancels the generator on the disconnect."""
        try:
            s = self.session(request)
        except LoginRequired as e:
            return _deny(e)
        app, keep = self.app, self.settings.sse_keepalive_s

        def sse(name: str, data) -> str:
            return f"event: {name}\ndata: {json.dumps(data)}\n\n"

        async def stream():
            # registered inside the generator: a response that never starts leaves nothing behind
            lst = app.listen(asyncio.get_running_loop(), s.user)
            try:
                try:
                    yield sse("state", await run_in_threadpool(app.state))
                except CellError as e:
                    yield sse("notice", {"message": plain_message(e.code, e.message)})
                while not app.closed.is_set():
                    if self.sessions.get(s.sid) is None:
                        yield sse("notice", {"message": plain_message("login_required"), "logout": True})
                        return
                    try:
                        name, data = await asyncio.wait_for(lst.queue.get(), keep)
                    except asyncio.TimeoutError:
                        yield ": keep-alive\n\n"  # a write: a vanished peer shows up here
                        continue
                    if name == "bye":
                        return
                    yield sse(name, data)
            finally:
                app.unlisten(lst)

        return StreamingResponse(stream(), media_type="text/event-stream",
                                 headers={"cache-control": "no-store", "x-accel-buffering": "no"})


def build_web(app: PendantApp, settings: PendantSettings) -> Web:
    return Web(app, settings)
