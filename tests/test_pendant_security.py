"""The pendant's HTTP security (issue 12), against the real server (Starlette on uvicorn) and a
real service on loopback: login required, wrong passwords refused, the session cookie's flags,
CSRF tokens, Origin and Host checks, Content-Length and body limits (raw sockets, so the bytes on
the wire are exactly the attack's), each operator as their own principal at the service, the
heartbeat while an event stream is open, and no non-loopback bind with the login off."""

from __future__ import annotations

import asyncio
import dataclasses
import json
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from cell.pendant.errors import InsecureBind
from cell.pendant.runner import PendantServer, start_for_service
from cell.pendant.server import check_bind, is_loopback
from cell.service.api import ZenohApi
from cell.service.client import CellClient
from pendant_helpers import OPERATORS, Operator, http, pendant_settings
from service_helpers import make_config, start_service
from cell.config import CELL_YAML
from cell.configs import load_all

REPO = Path(__file__).resolve().parents[1]
GRIPPER = load_all(CELL_YAML).gripper  # the repository cell's gripper, for drawing grasps


class RecordingApi(ZenohApi):
    """The service's own dispatcher queryable, recording each query's key and attachment as it
    arrives over Zenoh (what reaches the service), then handling it as usual."""

    def __init__(self, *a, **k):
        super().__init__(*a, **k)
        self.seen: list[tuple[float, str, dict | None]] = []
        self._seen_lock = threading.Lock()

    def _on_query(self, query) -> None:
        att = query.attachment
        try:
            att = None if att is None else json.loads(att.to_bytes())
        except ValueError:
            att = {"undecodable": True}
        with self._seen_lock:
            self.seen.append((time.monotonic(), str(query.key_expr)[len(self.prefix) + 1:], att))
        super()._on_query(query)

    def queries(self, key: str) -> list[tuple[float, str | None]]:
        """(arrival time, operator named in the attachment) of each query on ``key``."""
        with self._seen_lock:
            return [(t, _operator(a)) for t, k, a in self.seen if k == key]


def _operator(att: dict | None) -> str | None:
    """The ``operator`` field of a query's attachment (other fields, e.g. a signature, aside)."""
    return att.get("operator") if isinstance(att, dict) else None


@pytest.fixture(scope="module")
def cell(tmp_path_factory):
    """One service (its queryable recording) and one pendant for the whole module."""
    tmp = tmp_path_factory.mktemp("pendant-sec")
    # boots stopped; alice's pendant session (auth off: recorded unverified as pendant:alice)
    # holds the point of control, so her unhold is allowed
    svc = start_service(make_config(tmp), principal="pendant:alice")
    rec = RecordingApi(svc.session, svc.cfg.cell_id, svc.api.handler, svc.api.guard,
                       workers=svc.cfg.bus.api_workers, halt=svc.executor.halt,
                       max_payload=svc.cfg.jobs.max_payload_bytes)
    svc.api.close()
    svc.api = rec
    rec.open()
    try:
        srv = PendantServer(svc.endpoint, svc.cfg.cell_id, port=0, settings=pendant_settings(tmp), gripper=GRIPPER).start()
    except BaseException:
        svc.close()
        raise
    yield svc, srv, rec
    srv.close()
    svc.close()


@pytest.fixture()
def alice(cell):
    return Operator(cell[1].url, "alice", OPERATORS["alice"])


def _held(svc) -> bool:
    """The cell's hold flag, asked over Zenoh as another client would."""
    with CellClient(svc.endpoint, svc.cfg.cell_id) as c:
        return bool(c.state().get("held"))


def _addr(srv) -> tuple[str, int]:
    host, port = srv.url.split("//")[1].rstrip("/").rsplit(":", 1)
    return host, int(port)


def raw(srv, head: str, body: bytes = b"", read_first: bool = False, timeout: float = 10.0):
    """Send ``head`` (request line + headers, ``\\n`` separated, no final blank line) and
    ``body`` over a raw TCP connection; (status, headers dict, body bytes, socket)."""
    s = socket.create_connection(_addr(srv), timeout=timeout)
    s.sendall(head.replace("\n", "\r\n").encode() + b"\r\n\r\n")
    if body and not read_first:
        s.sendall(body)
    data = b""
    while b"\r\n\r\n" not in data:
        chunk = s.recv(65536)
        if not chunk:
            break
        data += chunk
    head_b, _, rest = data.partition(b"\r\n\r\n")
    lines = head_b.decode("latin-1").split("\r\n")
    status = int(lines[0].split()[1])
    headers = {k.strip().lower(): v.strip() for k, v in (ln.split(":", 1) for ln in lines[1:] if ":" in ln)}
    n = int(headers.get("content-length", "0"))
    while len(rest) < n:
        chunk = s.recv(65536)
        if not chunk:
            break
        rest += chunk
    return status, headers, rest, s


def _post_head(srv, path: str, op: Operator | None = None, extra: str = "", origin: bool = True) -> str:
    host, port = _addr(srv)
    lines = [f"POST {path} HTTP/1.1", f"Host: {host}:{port}"]
    if origin:
        lines.append(f"Origin: http://{host}:{port}")
    if op is not None:
        lines.append("Cookie: " + "; ".join(f"{c.name}={c.value}" for c in op.jar))
        lines.append(f"X-CSRF-Token: {op.csrf}")
    return "\n".join(lines + ([extra] if extra else []))


# --- login ---------------------------------------------------------------------------------------
def test_login_is_required_for_the_page_the_api_and_the_stream(cell):
    svc, srv, _ = cell
    st, r = http(srv.url + "api/state")
    assert st == 401 and r["error"] == "login_required"
    for path in ("api/demos", "api/events", "api/session", "api/camera.png", "api/jobs/x"):
        assert http(srv.url + path)[0] == 401, path
    anon = Operator(srv.url)
    st, _ = anon.get("")  # the page itself: a redirect to the login page, not the pendant
    assert st == 303
    st, page = http(srv.url + "login")
    assert st == 200 and b'data-testid="login-form"' in page
    st, r = anon.post("api/cmd/hold", {})
    assert st == 401 and not _held(svc)
    # the login page's assets are public; nothing else is
    assert http(srv.url + "static/login.js")[0] == 200


def test_wrong_password_and_unknown_user_are_refused_alike(cell):
    svc, srv, _ = cell
    for user, pw in (("alice", "alice-pass-X"), ("alice", ""), ("mallory", "whatever-1"),
                     ("alice", None), (None, None), (["alice"], OPERATORS["alice"])):
        op = Operator(srv.url)
        st, r = op.login(user, pw)
        assert st == 401 and r["error"] == "login_failed" and r["message"] == "Unknown user or wrong password."
        assert op.get("api/state")[0] == 401
    assert Operator(srv.url).login("alice", OPERATORS["alice"])[0] == 200


def test_session_cookie_is_httponly_samesite_strict_and_carries_no_secret(cell):
    _, srv, _ = cell
    host, port = _addr(srv)
    body = json.dumps({"user": "alice", "password": OPERATORS["alice"]}).encode()
    st, h, _, s = raw(srv, f"POST /api/login HTTP/1.1\nHost: {host}:{port}\nOrigin: http://{host}:{port}\n"
                           f"Content-Type: application/json\nContent-Length: {len(body)}", body)
    s.close()
    assert st == 200
    cookie = h["set-cookie"]
    flags = [f.strip().lower() for f in cookie.split(";")]
    assert "httponly" in flags and "samesite=strict" in flags and "path=/" in flags
    value = cookie.split(";")[0].split("=", 1)[1]
    import base64

    payload = json.loads(base64.b64decode(value.split(".")[0]))
    assert set(payload) == {"sid"}  # only a random id: user and token stay on the server
    assert OPERATORS["alice"] not in value
    # a forged or tampered cookie is no session
    op = Operator(srv.url, "alice", OPERATORS["alice"])
    for c in op.jar:
        c.value = c.value[:-2] + ("AA" if not c.value.endswith("AA") else "BB")
    assert op.get("api/state")[0] == 401


def test_logout_ends_the_session_on_the_server(cell):
    _, srv, _ = cell
    op = Operator(srv.url, "bob", OPERATORS["bob"])
    stolen = [(c.name, c.value) for c in op.jar]
    assert op.post("api/logout", {})[0] == 200
    replay = Operator(srv.url)
    st, _ = http(srv.url + "api/state", headers={"Cookie": "; ".join(f"{n}={v}" for n, v in stolen)})
    assert st == 401  # the old cookie (still validly signed) names a session that is gone
    assert replay.get("api/state")[0] == 401


def test_each_login_gets_a_fresh_session_and_token(cell):
    _, srv, _ = cell
    op = Operator(srv.url, "alice", OPERATORS["alice"])
    first_cookie, first_csrf = [c.value for c in op.jar], op.csrf
    op.login("alice", OPERATORS["alice"])
    assert [c.value for c in op.jar] != first_cookie and op.csrf != first_csrf
    assert op.post("api/cmd/unhold", {}, headers={"X-CSRF-Token": first_csrf})[0] == 403


# --- CSRF, Origin, Host ------------------------------------------------------------------------
def test_state_changing_requests_need_the_sessions_csrf_token(cell, alice):
    svc, srv, _ = cell
    bob = Operator(srv.url, "bob", OPERATORS["bob"])
    for headers, csrf in (({}, False), ({"X-CSRF-Token": "not-the-token"}, False),
                          ({"X-CSRF-Token": bob.csrf}, False), ({"X-CSRF-Token": ""}, False)):
        st, r = alice.post("api/cmd/hold", {}, csrf=csrf, headers=headers)
        assert st == 403 and r["error"] == "csrf_rejected", (headers, r)
        assert not _held(svc)
    for path in ("api/run", "api/teach/accept", "api/teach/contact", "api/control", "api/logout"):
        assert alice.post(path, {}, csrf=False)[0] == 403, path
    st, r = alice.post("api/cmd/hold", {})
    assert st == 200 and _held(svc)
    assert alice.post("api/cmd/unhold", {})[0] == 200 and not _held(svc)


def test_foreign_origin_is_refused_including_the_text_plain_attack(cell, alice):
    """The reproduction of the issue: a page on evil.example posting `hold` as text/plain (a
    "simple" request, no preflight). Refused even with the operator's cookie and token."""
    svc, srv, _ = cell
    cookie = "; ".join(f"{c.name}={c.value}" for c in alice.jar)
    for origin in ("http://evil.example", "null", f"{alice.origin}.evil.example", alice.origin.replace("http", "https")):
        for ctype in ("text/plain", "application/json"):
            st, r = http(srv.url + "api/cmd/hold", "{}", headers={
                "Origin": origin, "Content-Type": ctype, "Cookie": cookie, "X-CSRF-Token": alice.csrf})
            assert st == 403 and r["error"] == "foreign_origin", (origin, ctype, r)
    st, r = http(srv.url + "api/run", "{}", headers={"Origin": "http://evil.example", "Content-Type": "text/plain",
                                                       "Cookie": cookie})
    assert st == 403
    # no Origin at all on a POST: refused too (a browser always sends it on POST)
    st, r = http(srv.url + "api/cmd/hold", {}, headers={"Cookie": cookie, "X-CSRF-Token": alice.csrf})
    assert st == 403 and r["error"] == "foreign_origin"
    # a cross-site read of the state or the stream
    st, _ = http(srv.url + "api/state", headers={"Origin": "http://evil.example", "Cookie": cookie})
    assert st == 403
    # the same-origin page's own text/plain post still gets no further than the media type
    st, r = alice.post("api/cmd/hold", "{}", headers={"Content-Type": "text/plain"})
    assert st == 415 and r["error"] == "unsupported_media_type"
    assert not _held(svc)
    # the login is a POST as well: a cross-site login is refused
    st, r = http(srv.url + "api/login", {"user": "alice", "password": OPERATORS["alice"]},
                 headers={"Origin": "http://evil.example"})
    assert st == 403


def test_foreign_host_is_refused(cell, alice):
    """DNS rebinding: evil.example resolving to 127.0.0.1 reaches the server with its own name."""
    svc, srv, _ = cell
    _, port = _addr(srv)
    cookie = "; ".join(f"{c.name}={c.value}" for c in alice.jar)
    for host in ("evil.example", f"evil.example:{port}", f"127.0.0.1.evil.example:{port}", ""):
        st, r = http(srv.url + "api/state", headers={"Host": host, "Cookie": cookie})
        assert st == 403 and r["error"] == "foreign_host", host
        st, r = http(srv.url, headers={"Host": host})
        assert st == 403
        st, r = http(srv.url + "api/cmd/hold", {}, headers={
            "Host": host, "Origin": f"http://{host}", "Cookie": cookie, "X-CSRF-Token": alice.csrf})
        assert st == 403 and r["error"] == "foreign_host"
    assert not _held(svc)
    # a name of the allow-list is served (with the matching Origin)
    st, _ = http(srv.url + "api/state", headers={"Host": f"localhost:{port}", "Cookie": cookie})
    assert st == 200


# --- Content-Length and body size ---------------------------------------------------------------
@pytest.mark.parametrize("extra", ["Content-Length: -1", "", "Content-Length: abc", "Content-Length: 1e3",
                                   "Content-Length: 2\nContent-Length: 3", "Transfer-Encoding: chunked"])
def test_bad_content_length_gives_400(cell, alice, extra):
    svc, srv, _ = cell
    body = b"{}" if "chunked" not in extra else b"2\r\n{}\r\n0\r\n\r\n"
    st, h, rest, s = raw(srv, _post_head(srv, "/api/cmd/hold", alice, "Content-Type: application/json\n" + extra
                                         if extra else "Content-Type: application/json"), body)
    s.close()
    assert st == 400, (extra, rest)
    assert not _held(svc)


def test_oversize_body_gives_413_and_a_20_mb_body_is_not_read(cell, alice):
    """The header announces 20 MB: 413 arrives before a byte of the body is sent; the server
    then closes the connection, so pushing the 20 MB fails instead of being swallowed."""
    svc, srv, _ = cell
    limit = srv.settings.max_body_bytes
    n = 20 * 1024 * 1024
    t0 = time.monotonic()
    st, h, rest, s = raw(srv, _post_head(srv, "/api/teach/accept", alice,
                                         f"Content-Type: application/json\nContent-Length: {n}"),
                         b"x", read_first=True)
    assert st == 413 and json.loads(rest)["error"] == "body_too_large"
    assert time.monotonic() - t0 < 5.0 and h.get("connection") == "close"
    s.settimeout(10.0)
    chunk = b"x" * (1 << 20)
    sent = 0
    with pytest.raises(OSError):
        for _ in range(20):
            s.sendall(chunk)
            sent += len(chunk)
        s.shutdown(socket.SHUT_WR)
        if s.recv(1) == b"":  # the peer closed: nothing of it was taken in
            raise ConnectionResetError("closed")
    s.close()
    assert sent < n
    # one byte over the limit by the header: 413 as well; at the limit: read and parsed (400: not JSON)
    for size, want in ((limit + 1, 413), (limit, 400)):
        st, _, rest, s = raw(srv, _post_head(srv, "/api/teach/accept", alice,
                                             f"Content-Type: application/json\nContent-Length: {size}"),
                             b" " * (size - 1) + b"x")
        s.close()
        assert st == want, (size, rest)


def test_body_is_counted_while_it_is_read_not_only_from_the_header():
    """The guard's own count: a body stream longer than its header (an ASGI server that did not
    frame it) is cut off at max_body_bytes with 413 (the real Guard over a real Starlette route)."""
    from starlette.applications import Starlette
    from starlette.responses import JSONResponse
    from starlette.routing import Route

    from cell.pendant.web import Guard

    settings = load_all(CELL_YAML).pendant
    got = {}

    async def echo(request):
        from cell.pendant.errors import BodyTooLarge

        try:
            got["n"] = len(b"".join([c async for c in request.stream()]))
        except BodyTooLarge as e:
            return JSONResponse({"error": e.code}, 413)
        return JSONResponse({"n": got["n"]})

    asgi = Guard(Starlette(routes=[Route("/x", echo, methods=["POST"])]), settings)
    chunk = b"y" * 8192
    n_chunks = 4 * settings.max_body_bytes // len(chunk)

    async def run():
        sent, out = 0, []

        async def receive():
            nonlocal sent
            sent += 1
            return {"type": "http.request", "body": chunk, "more_body": sent < n_chunks}

        async def send(msg):
            out.append(msg)

        scope = {"type": "http", "method": "POST", "path": "/x", "raw_path": b"/x", "query_string": b"",
                 "scheme": "http", "server": ("127.0.0.1", 80), "root_path": "", "http_version": "1.1",
                 "headers": [(b"host", b"127.0.0.1"), (b"origin", b"http://127.0.0.1"),
                             (b"content-length", b"10")]}
        await asgi(scope, receive, send)
        return sent, out

    sent, out = asyncio.run(run())
    assert out[0]["status"] == 413 and "n" not in got
    assert sent * len(chunk) <= settings.max_body_bytes + len(chunk)  # stopped at the limit, not at 4x


# --- principals and heartbeat --------------------------------------------------------------------
def test_two_operators_reach_the_service_as_two_principals(cell):
    """alice and bob, logged in at once: every commanding query the service receives names the
    operator whose session sent it (attachment ``operator``), never the other."""
    svc, srv, rec = cell
    alice = Operator(srv.url, "alice", OPERATORS["alice"])
    bob = Operator(srv.url, "bob", OPERATORS["bob"])
    n0 = len(rec.seen)
    assert alice.post("api/cmd/hold", {})[0] == 200
    assert alice.post("api/control", {"mode": "local"})[0] == 200
    assert bob.post("api/control", {"mode": "local"})[0] == 200  # only the point of control may unhold
    assert bob.post("api/cmd/unhold", {})[0] == 200
    st, r = bob.post("api/run", {"demo": "no-such-demo", "object": svc.cfg.sim.object, "job": "pendant-bob-1"})
    new = rec.seen[n0:]
    by_key = {}
    for _, key, att in new:
        by_key.setdefault(key, []).append(_operator(att))
    assert by_key["cmd/hold"] == ["alice"]
    assert by_key["cmd/unhold"] == ["bob"]
    assert by_key["control"] == ["alice", "bob"]
    assert by_key["jobs/submit"] == ["bob"]
    # reads carry no operator: only commanding calls act as a principal
    reads = [op for key, ops in by_key.items() if key in ("state", "demos/no-such-demo") for op in ops]
    assert reads and all(op is None for op in reads), by_key


def _events(op: Operator):
    resp = op.open("api/events")
    line = resp.readline()  # the stream is open once its first event arrives
    assert line.startswith(b"event: ")
    return resp


def test_heartbeat_while_a_stream_is_open_per_operator_and_none_after(cell):
    """With alice's and bob's event streams open, the service receives pendant/heartbeat for
    each about every heartbeat_interval_s; alice's stop within ~2 intervals of closing her
    stream while bob's go on; with no stream, none."""
    svc, srv, rec = cell
    dt = srv.settings.heartbeat_interval_s

    def beats(name, since):
        return [t for t, op in rec.queries("pendant/heartbeat") if t >= since and op == name]

    time.sleep(3 * dt)
    quiet = time.monotonic()
    time.sleep(3 * dt)
    assert beats("alice", quiet) == [] and beats("bob", quiet) == []  # no stream: no heartbeat
    alice = Operator(srv.url, "alice", OPERATORS["alice"])
    bob = Operator(srv.url, "bob", OPERATORS["bob"])
    ra, rb = _events(alice), _events(bob)
    t_open = time.monotonic()
    time.sleep(10 * dt)
    a_beats, b_beats = beats("alice", t_open), beats("bob", t_open)
    assert len(a_beats) >= 6 and len(b_beats) >= 6, (len(a_beats), len(b_beats))
    gaps = [b - a for a, b in zip(a_beats, a_beats[1:])]
    assert sorted(gaps)[len(gaps) // 2] == pytest.approx(dt, abs=0.25 * dt)  # median interval
    ra.close()
    t_closed = time.monotonic()
    time.sleep(8 * dt)
    after = beats("alice", t_closed)
    print(f"heartbeat: median interval {sorted(gaps)[len(gaps) // 2]:.3f} s; alice's after her stream "
          f"closed: {[round(t - t_closed, 3) for t in after]} s")
    late = [t for t in after if t > t_closed + 2 * dt]
    assert late == [], f"heartbeats for alice {[round(t - t_closed, 2) for t in late]} s after her stream closed"
    assert len(beats("bob", t_closed + 2 * dt)) >= 3  # bob's stream is still open
    rb.close()
    t_all = time.monotonic()
    time.sleep(6 * dt)
    assert [t for t in beats("bob", t_all) if t > t_all + 2 * dt] == []


def test_logout_ends_the_event_stream_and_its_heartbeat(cell):
    svc, srv, rec = cell
    dt = srv.settings.heartbeat_interval_s
    op = Operator(srv.url, "bob", OPERATORS["bob"])
    resp = _events(op)
    assert op.post("api/logout", {})[0] == 200
    t0 = time.monotonic()
    tail = b""
    while time.monotonic() - t0 < 10:
        line = resp.readline()
        if not line:
            break
        tail += line
    assert b'"logout": true' in tail and time.monotonic() - t0 < 5
    time.sleep(4 * dt)
    assert [t for t, op in rec.queries("pendant/heartbeat") if t > t0 + 2 * dt and op == "bob"] == []


# --- binding ------------------------------------------------------------------------------------
def test_no_non_loopback_bind_with_the_login_off_unless_insecure(tmp_path, caplog):
    off = dataclasses.replace(load_all(CELL_YAML).pendant, login=dataclasses.replace(load_all(CELL_YAML).pendant.login,
                                                                               enabled=False))
    assert is_loopback("127.0.0.1") and is_loopback("::1") and is_loopback("localhost")
    assert not is_loopback("0.0.0.0") and not is_loopback("192.168.1.20")
    for host in ("0.0.0.0", "::", "192.168.1.20"):
        with pytest.raises(InsecureBind) as e:
            PendantServer("tcp/127.0.0.1:1", host=host, settings=off, gripper=GRIPPER)
        assert e.value.code == "insecure_bind" and "--insecure" in e.value.message
    check_bind("127.0.0.1", off, insecure=False)  # loopback: allowed
    check_bind("0.0.0.0", load_all(CELL_YAML).pendant, insecure=False)  # login on: allowed
    with caplog.at_level("WARNING", logger="cell.pendant"):
        PendantServer("tcp/127.0.0.1:1", host="0.0.0.0", settings=off, gripper=GRIPPER, insecure=True)
    assert "INSECURE" in caplog.text


def test_login_off_on_loopback_still_checks_csrf_and_origin(tmp_path):
    svc = start_service(make_config(tmp_path))
    try:
        off = pendant_settings(tmp_path, login_enabled=False)
        with PendantServer(svc.endpoint, svc.cfg.cell_id, port=0, settings=off, gripper=GRIPPER) as srv:
            op = Operator(srv.url)
            assert op.get("")[0] == 200  # an anonymous session, no login page
            st, sess = op.get("api/session")
            assert st == 200 and sess["user"] is None and sess["login"] is False
            op.csrf = sess["csrf"]
            assert op.post("api/cmd/hold", {}, csrf=False)[0] == 403
            assert http(srv.url + "api/cmd/hold", "{}", headers={"Origin": "http://evil.example",
                                                                  "Content-Type": "text/plain"})[0] == 403
            assert op.post("api/cmd/hold", {})[0] == 200 and _held(svc)
            assert op.post("api/cmd/unhold", {})[0] == 200
    finally:
        svc.close()


# --- the CLI -------------------------------------------------------------------------------------
def test_pendant_user_add_writes_a_salted_scrypt_entry(tmp_path):
    from cell.pendant.users import read_users, verify_password

    f = tmp_path / "users"

    def cli(*args, stdin=""):
        return subprocess.run([sys.executable, "-m", "cell.cli", "pendant-user", *args, "--file", str(f)],
                              input=stdin, capture_output=True, text=True, cwd=REPO, timeout=60)

    assert cli("add", "dana", "--password-stdin", stdin="dana-pass-4\n").returncode == 0
    assert cli("add", "erin", "--password-stdin", stdin="dana-pass-4\n").returncode == 0
    users = read_users(f)
    assert set(users) == {"dana", "erin"} and "dana-pass-4" not in f.read_text()
    assert users["dana"] != users["erin"]  # same password, own salt
    kind, n, r, p, salt, h = users["dana"].split("$")
    assert kind == "scrypt" and int(n) == load_all(CELL_YAML).pendant.login.scrypt_n
    assert verify_password("dana-pass-4", users["dana"]) and not verify_password("dana-pass-5", users["dana"])
    assert (f.stat().st_mode & 0o777) == 0o600
    short = cli("add", "fay", "--password-stdin", stdin="short\n")
    assert short.returncode == 2 and "pendant_user_file" in short.stderr and "fay" not in read_users(f)
    bad = cli("add", "no spaces", "--password-stdin", stdin="long-enough-1\n")
    assert bad.returncode == 2
    again = cli("add", "dana", "--password-stdin", stdin="dana-pass-new\n")
    assert again.returncode == 0 and "replaced" in again.stdout
    assert verify_password("dana-pass-new", read_users(f)["dana"])
    assert cli("list").stdout.split() == ["dana", "erin"]
    assert cli("remove", "erin").returncode == 0 and set(read_users(f)) == {"dana"}


def test_cell_serve_entry_refuses_a_non_loopback_pendant_with_the_login_off(tmp_path, monkeypatch):
    """``start_for_service`` (what ``cell serve`` calls) with a pendant.yaml of login off and
    host 0.0.0.0, named by the cell config's files.pendant (no file is looked up in the working
    directory): the named error before anything is opened; with
    ``insecure`` it goes on (and here fails only to reach a service, printed, not raised)."""
    import yaml

    from cell.config import CONFIG_DIR

    data = {"extends": str(CONFIG_DIR / "pendant.yaml"), "host": "0.0.0.0", "login": {"enabled": False}}
    (tmp_path / "pendant.yaml").write_text(yaml.safe_dump(data))
    cell = {"extends": str(CELL_YAML), "files": {"pendant": "pendant.yaml"}}  # relative to this cell.yaml
    (tmp_path / "cell.yaml").write_text(yaml.safe_dump(cell))
    monkeypatch.chdir(tmp_path)
    cfg = load_all(tmp_path / "cell.yaml").cell
    with pytest.raises(InsecureBind):
        start_for_service(cfg, "tcp/127.0.0.1:1", port=_free_port(), out=lambda s: None)
    lines: list[str] = []
    assert start_for_service(cfg, "tcp/127.0.0.1:1", port=_free_port(), out=lines.append, insecure=True) is None
    assert lines and lines[0].startswith("pendant: not started")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_repeated_failed_logins_lock_that_name_out_for_a_while(cell):
    """After login.max_failures wrong passwords for one name from one address, even the right
    one is refused (429) until the window passes; another name is not affected."""
    _, srv, _ = cell
    lim = srv.settings.login
    name = "erin-locked"  # not an operator: the lock-out does not depend on the name existing
    for _ in range(lim.max_failures):
        assert Operator(srv.url).login(name, "guess-guess")[0] == 401
    auth, checks = srv.web.auth, []
    real_check = auth.check
    auth.check = lambda *a: checks.append(a) or real_check(*a)
    try:
        st, r = Operator(srv.url).login(name, "guess-guess")
    finally:
        auth.check = real_check
    assert st == 429 and r["error"] == "login_locked" and "try again in" in r["message"]
    assert checks == []  # refused before any password check (no scrypt run)
    assert Operator(srv.url).login("bob", OPERATORS["bob"])[0] == 200
