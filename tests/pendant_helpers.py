"""Helpers of the pendant tests: a real service on loopback (simulated cell), the pendant server
as its Zenoh client on a free HTTP port (Starlette on uvicorn), operators in a real password
file, and small HTTP clients (standard library): :func:`http` without a session, and
:class:`Operator`, a logged-in browser-like client (cookie jar, the page's Origin, the CSRF
token on every POST)."""

from __future__ import annotations

import contextlib
import dataclasses
from http.cookiejar import CookieJar
import json
import urllib.error
import urllib.request
from urllib.parse import urlsplit

from cell.pendant.runner import PendantServer
from cell.pendant.users import add_user
from service_helpers import make_config, start_service
from cell.config import CELL_YAML
from cell.configs import load_all

# the operators of the tests; their entries use a cheaper scrypt cost than config/pendant.yaml's
# (each entry stores its own), so the many logins of the suite stay fast
OPERATORS = {"alice": "alice-pass-1", "bob": "bob-pass-22"}
TEST_SCRYPT_N = 1 << 14


def pendant_settings(tmp_path, **over):
    """config/pendant.yaml with the password file in ``tmp_path`` (alice and bob in it)."""
    s = load_all(CELL_YAML).pendant
    login = dataclasses.replace(s.login, users_file=str(tmp_path / "pendant-users"), scrypt_n=TEST_SCRYPT_N,
                                **{k[6:]: v for k, v in over.items() if k.startswith("login_")})
    for name, pw in OPERATORS.items():
        add_user(login.users_file, name, pw, login)
    return dataclasses.replace(s, login=login, **{k: v for k, v in over.items() if not k.startswith("login_")})


def start_cell(tmp_path, time_scale: float = 0.1, **over):
    """(service, pendant server) on free loopback ports; close pendant first, then service."""
    svc = start_service(make_config(tmp_path, time_scale=time_scale))
    try:
        srv = PendantServer(svc.endpoint, svc.cfg.cell_id, port=0, settings=pendant_settings(tmp_path, **over),
                            gripper=load_all(CELL_YAML).gripper).start()
    except BaseException:
        svc.close()
        raise
    return svc, srv


@contextlib.contextmanager
def running_cell(tmp_path, time_scale: float = 0.1, **over):
    """:func:`start_cell` as a context: the pendant is closed first, then the service."""
    svc, srv = start_cell(tmp_path, time_scale, **over)
    try:
        yield svc, srv
    finally:
        srv.close()
        svc.close()


def _decode(raw: bytes, ctype: str):
    return json.loads(raw) if ctype.startswith("application/json") else raw


def http(url: str, body: dict | str | None = None, timeout: float = 30.0, headers: dict | None = None,
         opener=None) -> tuple[int, object]:
    """GET (``body`` None) or POST JSON without a session; returns (status, decoded JSON or bytes)."""
    data = None if body is None else (body if isinstance(body, str) else json.dumps(body)).encode()
    h = {"Content-Type": "application/json"} if data is not None else {}
    h.update(headers or {})
    req = urllib.request.Request(url, data=data, headers=h)
    try:
        with (opener.open if opener else urllib.request.urlopen)(req, timeout=timeout) as r:
            raw, status, ctype = r.read(), r.status, r.headers.get("Content-Type", "")
    except urllib.error.HTTPError as e:
        raw, status, ctype = e.read(), e.code, e.headers.get("Content-Type", "")
    return status, _decode(raw, ctype)


class _NoRedirect(urllib.request.HTTPRedirectHandler):
    def redirect_request(self, *a, **k):
        return None


class Operator:
    """A logged-in operator's browser session against the pendant at ``url``: cookies kept,
    every POST with the page's ``Origin`` and the session's CSRF token (as the page sends them).

    Parameters
    ----------
    url : str
        The pendant's base URL (``srv.url``).
    user, password : str, optional
        Logged in at once when given.
    """

    def __init__(self, url: str, user: str | None = None, password: str | None = None):
        self.url = url
        p = urlsplit(url)
        self.origin = f"{p.scheme}://{p.netloc}"
        self.jar = CookieJar()
        self.opener = urllib.request.build_opener(urllib.request.HTTPCookieProcessor(self.jar), _NoRedirect)
        self.csrf: str | None = None
        self.user = user
        if user is not None:
            st, r = self.login(user, password)
            assert st == 200, r

    def login(self, user: str, password: str) -> tuple[int, object]:
        st, r = self.post("api/login", {"user": user, "password": password}, csrf=False)
        if st == 200:
            self.csrf, self.user = r["csrf"], r["user"]
        return st, r

    def get(self, path: str, timeout: float = 30.0) -> tuple[int, object]:
        return http(self.url + path, timeout=timeout, opener=self.opener)

    def post(self, path: str, body: dict | str | None = None, csrf: bool = True, timeout: float = 30.0,
             headers: dict | None = None) -> tuple[int, object]:
        h = {"Origin": self.origin}
        if csrf and self.csrf:
            h["X-CSRF-Token"] = self.csrf
        h.update(headers or {})
        return http(self.url + path, {} if body is None else body, timeout=timeout, headers=h, opener=self.opener)

    def req(self, path: str, body: dict | str | None = None, timeout: float = 30.0) -> tuple[int, object]:
        """GET ``path`` (``body`` None) or POST ``body`` in this session."""
        return self.get(path, timeout) if body is None else self.post(path, body, timeout=timeout)

    def open(self, path: str, timeout: float = 30.0):
        """A streaming GET (``api/events``) in this session."""
        return self.opener.open(urllib.request.Request(self.url + path), timeout=timeout)


def count_rows(svc, table: str) -> int:
    """Rows of ``jobs`` or ``demos`` in the service's SQLite file, opened read-only."""
    import sqlite3

    assert table in ("jobs", "demos")
    con = sqlite3.connect(f"file:{svc.db_path}?mode=ro", uri=True)
    try:
        return con.execute(f"SELECT COUNT(*) FROM {table}").fetchone()[0]
    finally:
        con.close()
