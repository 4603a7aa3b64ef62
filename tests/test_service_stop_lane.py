"""The API's stop lane (issue 12, defect 2 at the bus): Zenoh runs one queryable's callbacks on one
thread, so a slow query (a submit behind a locked database, a long teach) must not hold a later
``cmd/stop`` or ``cmd/abort``. Real Zenoh sessions on loopback; the handler behind the API is a
stand-in that is slow on purpose, and the halt callable records when the driver stop was issued."""

from __future__ import annotations

import threading
import time

import zenoh

from cell.service.api import ApiHandler, ZenohApi
from cell.service.schemas import default_schemas
from cell.service.app import free_tcp_endpoint
from cell.service.auth import RequestGuard
from cell.service.client import CellClient
from cell.config import CELL_YAML
from cell.configs import load_all
from cell.service.zconf import service_zenoh_config

SLOW_S = 3.0


class _SlowHandler:
    """``demos`` takes SLOW_S; commands answer at once. Records the order of answers."""

    # the real request check of the API (parsing, bracket depth, schema), on the stand-in
    halt_kind = ApiHandler.halt_kind
    _body = ApiHandler._body

    def __init__(self):
        self.schemas = default_schemas()
        self.max_payload = 1 << 16
        self.answered: list[str] = []
        self._lock = threading.Lock()

    @staticmethod
    def snapshot_json():
        return '{"state": "stopped"}'

    def handle(self, suffix, payload, principal):
        if suffix == "demos":
            time.sleep(SLOW_S)
        with self._lock:
            self.answered.append(suffix)
        if suffix.startswith("cmd/"):
            return True, {"ok": True, "command": suffix[4:], "state": "stopped", "previous": "execute",
                          "held": False}
        return True, []


def _serve(handler, halts):
    cfg = load_all(CELL_YAML).cell
    listen = free_tcp_endpoint()
    session = zenoh.open(service_zenoh_config(cfg.cell_id, cfg.bus, cfg.auth, listen))
    api = ZenohApi(session, cfg.cell_id, handler, RequestGuard(cfg.auth), workers=cfg.bus.api_workers,
                   halt=lambda how: halts.append((time.perf_counter(), how)),
                   max_payload=cfg.jobs.max_payload_bytes)
    api.open()
    return cfg, listen, session, api


def test_stop_and_abort_are_not_queued_behind_a_slow_query():
    """While ``demos`` is busy for 3 s, ``cmd/abort`` reaches the halt within 50 ms and is
    answered first; the slow query is still answered."""
    handler, halts = _SlowHandler(), []
    cfg, listen, session, api = _serve(handler, halts)
    try:
        with CellClient(listen, cfg.cell_id, timeout=10.0) as c:
            c.wait_alive()
            slow = threading.Thread(target=c.demos)
            slow.start()
            time.sleep(0.3)  # the slow query is being handled now
            for how in ("abort", "stop"):
                t0 = time.perf_counter()
                reply = c.command(how)
                assert reply["command"] == how
                t_halt, got = halts[-1]
                assert got == how
                assert t_halt - t0 < 0.05, f"{how} reached the halt after {1000 * (t_halt - t0):.0f} ms"
                assert time.perf_counter() - t0 < 1.0  # the reply did not wait for the slow query
            slow.join(SLOW_S + 5)
            assert not slow.is_alive()
        assert handler.answered[:2] == ["cmd/abort", "cmd/stop"] and "demos" in handler.answered
    finally:
        api.close()
        session.close()


def test_a_malformed_stop_halts_nothing_and_is_answered_by_name():
    """A stop whose payload is not a JSON object moves nothing and stops nothing: no halt; the
    handler's named refusal is the reply (here the stand-in answers; the real handler refuses
    with ``invalid_payload``, tests/test_service_fuzz.py)."""
    handler, halts = _SlowHandler(), []
    cfg, listen, session, api = _serve(handler, halts)
    try:
        with CellClient(listen, cfg.cell_id, timeout=5.0) as c:
            c.wait_alive()
            for key, bad in [("cmd/stop", "[1, 2"), ("cmd/stop", "[]"),
                             ("cmd/stop", "[" * 3000),  # too deep for json.loads: never a dead callback
                             ("cmd/abort", '{"reason": "r", "extra": 1}'),  # fails the schema
                             ("cmd/abort", b"\xff\xfe{}")]:
                assert len(c.query_raw(key, bad)) == 1, (key, bad[:20])  # answered, once
            assert halts == []
            c.query_raw("cmd/stop", "{}")
            assert [h for _, h in halts] == ["stop"]
    finally:
        api.close()
        session.close()


def test_real_service_abort_passes_a_submit_stuck_behind_a_locked_database(tmp_path):
    """The real service: a second sqlite3 connection holds BEGIN IMMEDIATE, so a ``jobs/submit``
    waits in the store for the busy timeout (3 s). An ``abort`` sent meanwhile reaches the
    executor's halt within 50 ms of being sent and is answered while the submit still waits."""
    import dataclasses
    import sqlite3

    from service_helpers import connect, make_config, start_service

    cfg = make_config(tmp_path)
    cfg = dataclasses.replace(cfg, store=dataclasses.replace(cfg.store, busy_timeout_s=3.0))
    svc = start_service(cfg, principal="mes")
    c = connect(svc)
    other = sqlite3.connect(svc.db_path, timeout=1.0, isolation_level=None)
    try:
        other.execute("BEGIN IMMEDIATE")
        done = {}

        def submit():
            try:
                c.submit("builtin_mug", "demo-builtin_mug", job="stuck")
                done["submit"] = "ok"
            except Exception as e:  # the store's busy timeout: storage_error, named
                done["submit"] = getattr(e, "code", type(e).__name__)
            done["t"] = time.perf_counter()
        th = threading.Thread(target=submit)
        th.start()
        time.sleep(0.3)  # the submit is in the store now, waiting on the lock
        t0 = time.perf_counter()
        reply = c.command("abort")
        t_reply = time.perf_counter()
        t_halt, how = svc.executor.last_halt
        assert how == "abort"
        assert t_halt - t0 < 0.05, f"abort reached the halt {1000 * (t_halt - t0):.0f} ms after it was sent"
        assert "submit" not in done, "the abort's reply waited for the stuck submit"
        assert reply["command"] == "abort"
        other.execute("ROLLBACK")
        th.join(10)
        assert not th.is_alive() and done["t"] > t_reply
    finally:
        other.close()
        c.close()
        svc.close()


BIG_BYTES = 16 << 20  # a long transfer on loopback, standing in for a 1 MB request on a slower link


class _Arrivals(_SlowHandler):
    """Records when each query reaches the handler (``teach`` carries the large payload)."""

    def __init__(self):
        super().__init__()
        self.at: dict[str, float] = {}

    def handle(self, suffix, payload, principal):
        self.at.setdefault(suffix, time.perf_counter())
        return super().handle(suffix, payload, principal)


def test_a_stop_overtakes_a_large_request_in_flight_from_the_same_client():
    """``CellClient.command("stop"/"abort")`` goes out at Zenoh's real-time priority, express, on
    the main session's QoS link: sent while the same client is still writing a 16 MB request, it
    reaches the halt before that request has arrived. (At the default priority, as before, the
    stop waited for the request's last fragment: 0 of 8 rounds first, ~5-7 ms later, load 5;
    ``out/s20/prio.py``.)"""
    handler, halts = _Arrivals(), []
    cfg, listen, session, api = _serve(handler, halts)
    big = b'{"kind": "contact", "pad": "' + b"x" * BIG_BYTES + b'"}'
    try:
        with CellClient(listen, cfg.cell_id, timeout=20.0) as c:
            c.wait_alive()
            for how in ("stop", "abort", "stop"):
                handler.at.clear()
                sender = threading.Thread(target=c.query_raw, args=("teach", big))
                sender.start()
                time.sleep(0.002)  # the request is being written
                reply = c.command(how)
                t_halt, got = halts[-1]
                assert reply["command"] == how and got == how
                sender.join(20)
                assert not sender.is_alive()
                assert t_halt < handler.at["teach"], (
                    f"{how} reached the halt {1000 * (t_halt - handler.at['teach']):.1f} ms after the large request")
    finally:
        api.close()
        session.close()
