"""Runs the pendant: the Starlette app (``web.py``) on uvicorn with :class:`PendantApp`
(``server.py``), on its own thread; and :func:`start_for_service`, what ``cell serve`` calls.

Kept apart from ``server.py`` so that the pendant's logic and its HTTP layer import in one
direction only (runner -> web -> server).
"""

from __future__ import annotations

import asyncio
import logging
import os
import re
import socket
import threading
import time
from pathlib import Path
from typing import Callable

from cell.errors import CellError
from cell.model.gripper import ParallelGripper, load_gripper
from cell.service.client import CellClient

from .config import PendantSettings, load_pendant_config
from .errors import InsecureBind
from .server import PendantApp, check_bind
from .users import read_users
from .web import build_web

log = logging.getLogger("cell.pendant")

def _listen_socket(host: str, port: int, settings: PendantSettings) -> socket.socket:
    """The server's listening socket, bound here so a busy port fails in ``start``. Accepted
    connections inherit TCP_USER_TIMEOUT: an event stream whose peer stops acknowledging (a
    cable pulled, a tablet out of reach) is closed within ``stream_user_timeout_s`` of the next
    keep-alive write, so the heartbeat stops, instead of after TCP's own ~15 min."""
    fam, kind, proto, _, addr = socket.getaddrinfo(host.strip("[]"), port, type=socket.SOCK_STREAM,
                                                   flags=socket.AI_PASSIVE)[0]
    sock = socket.socket(fam, kind, proto)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        if hasattr(socket, "TCP_USER_TIMEOUT"):
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_USER_TIMEOUT,
                            int(1000 * settings.stream_user_timeout_s))
        sock.bind(addr)
        sock.listen(128)
        sock.setblocking(False)
    except BaseException:
        sock.close()
        raise
    return sock


class PendantServer:
    """Starlette app (``web.py``) on uvicorn + :class:`PendantApp`, on its own thread.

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
    settings : PendantSettings
        The pendant file the cell's config names (``files.pendant``), loaded by the caller.
    gripper : ParallelGripper
        The cell's gripper (``files.gripper``), for drawing grasps.
    insecure : bool
        Allow a non-loopback ``host`` with the login off (``cell serve --insecure``).

    Raises
    ------
    InsecureBind
        A non-loopback ``host`` with ``login.enabled`` false and not ``insecure``.
    """

    def __init__(self, connect: str, cell_id: str = "cell1", port: int = 8080, host: str | None = None,
                 user: str | None = None, password: str | None = None, *,
                 settings: PendantSettings, gripper: ParallelGripper, insecure: bool = False):
        self.settings = settings
        self.gripper = gripper
        self.connect = connect
        self.cell_id = cell_id
        self.host = host or self.settings.host
        check_bind(self.host, self.settings, insecure)
        self.port = port
        self.user, self.password = user, password
        self.app: PendantApp | None = None
        self.web = None
        self._uv = None
        self._sock: socket.socket | None = None
        self._thread: threading.Thread | None = None

    @property
    def url(self) -> str:
        host, port = self._sock.getsockname()[:2] if self._sock else (self.host, self.port)
        return f"http://{f'[{host}]' if ':' in host else host}:{port}/"

    def start(self, wait_alive_s: float = 5.0) -> "PendantServer":
        import uvicorn  # the HTTP server's own dependency: loaded when a server starts

        client = CellClient(self.connect, self.cell_id, self.user, self.password,
                            timeout=self.settings.zenoh_timeout_s, retry_s=wait_alive_s)
        try:
            client.wait_alive(wait_alive_s)
            self.app = PendantApp(client, self.settings, self.gripper)
            self._sock = _listen_socket(self.host, self.port, self.settings)
            self.web = build_web(self.app, self.settings)
            cfg = uvicorn.Config(self.web.asgi, lifespan="off", loop="asyncio", http="h11", ws="none",
                                 log_config=None, log_level="warning", access_log=False,
                                 proxy_headers=False, server_header=False,
                                 limit_concurrency=self.settings.max_connections,
                                 timeout_graceful_shutdown=1)
            self._uv = uvicorn.Server(cfg)
            self._thread = threading.Thread(target=self._uv.run, kwargs={"sockets": [self._sock]},
                                            name="cell-pendant-http", daemon=True)
            self._thread.start()
            deadline = time.monotonic() + wait_alive_s
            while not self._uv.started:
                if not self._thread.is_alive() or time.monotonic() > deadline:
                    raise OSError("the pendant's HTTP server did not start")
                time.sleep(0.01)
            self.app.subscribe()
        except BaseException:
            self._stop_http()
            if self.app is not None:
                self.app.close()
            else:
                client.close()
            raise
        return self

    def _stop_http(self) -> None:
        if self._uv is not None:
            self._uv.should_exit = True
        if self._thread is not None:
            self._thread.join(3.0)
            if self._thread.is_alive() and self._uv is not None:
                self._uv.force_exit = True
                self._thread.join(2.0)
        if self._sock is not None:
            self._sock.close()

    def close(self) -> None:
        if self.app is not None:
            self.app.stop_streams()  # the event streams end, so uvicorn's shutdown need not wait
        self._stop_http()
        if self.app is not None:
            self.app.close()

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
                      out: Callable[[str], None] = print, insecure: bool = False) -> PendantServer | None:
    """Start the pendant next to a running service (``cell serve``); ``None`` if disabled.

    ``port`` overrides ``cfg.pendant.port``; 0 disables the pendant. With ``auth.enabled`` the
    pendant needs its own principal: ``CELL_PENDANT_USER`` (default ``pendant``) and the file
    named by ``CELL_PENDANT_PASSWORD_FILE``. Operators log in with the entries of
    ``pendant.yaml`` ``login.users_file`` (``cell pendant-user add NAME``).

    Raises
    ------
    InsecureBind
        The pendant's host is not loopback, its login is off and ``insecure`` is not given.
    """
    port = cfg.pendant.port if port is None else int(port)
    if port == 0:
        return None
    settings = load_pendant_config(cfg.files.pendant)  # the pendant file the cell's config names
    check_bind(settings.host, settings, insecure)  # a named error, before anything is opened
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
                            password=password, settings=settings, insecure=insecure,
                            gripper=load_gripper(cfg.files.gripper)).start()
    except (OSError, CellError) as e:  # a busy port must not take the service down with it
        out(f"pendant: not started on port {port}: {e}")
        return None
    out(f"pendant: {srv.url} (Zenoh client of {srv.connect})")
    if settings.login.enabled:
        try:
            n = len(read_users(settings.login.users_file))
        except CellError as e:
            out(f"pendant: {e.message}")
            n = 0
        if n == 0:
            out(f"pendant: no operator can log in yet: add one with `cell pendant-user add NAME` "
                f"(file {settings.login.users_file})")
    else:
        out("pendant: login is OFF (pendant.yaml login.enabled: false)")
    return srv
