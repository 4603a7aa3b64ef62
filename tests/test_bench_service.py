"""``cell bench service``: its accounting (issue 14) and the state query's hot path.

The bench's cold start is a real ``cell serve --sim`` process on a loopback port; the
compile/import accounting is checked with a kernel that is compiled on purpose, so an
implementation that misses a compile fails. The state query answered on Zenoh's callback thread
(``ApiHandler.state_text``) must say what the handler says, before and after transitions."""

from __future__ import annotations

import json
import sys
import types

import pytest
from numba import njit

from cell.bench.service import compiled_signatures
from cell.config import CELL_YAML
from cell.service.statemachine import JOB_PIPELINE, StateMachine


def test_compiled_signatures_sees_a_compile(monkeypatch):
    """A kernel compiled for a new type shows as a grown count (what the bench reports as a
    compile inside a job); one already compiled does not."""
    mod = types.ModuleType("cell._bench_probe")

    @njit
    def probe(x):
        return x + 1

    probe.__module__ = mod.__name__
    mod.probe = probe
    monkeypatch.setitem(sys.modules, mod.__name__, mod)
    before = compiled_signatures()
    assert before.get("cell._bench_probe.probe") == 0
    probe(1)
    once = compiled_signatures()
    assert once["cell._bench_probe.probe"] == 1
    probe(2)
    assert compiled_signatures()["cell._bench_probe.probe"] == 1  # same types: no new compile
    probe(2.5)
    assert compiled_signatures()["cell._bench_probe.probe"] == 2


def test_bench_service_smoke_and_its_cold_start(tmp_path):
    """`cell bench service` runs and writes its JSON (small N; the numbers are in
    docs/service.md), and its one cold start is timed from the launch: the liveliness token, then
    a state answer from the new process (it boots stopped, 'restarted'), then its stages ready
    (the state's startup says so); the process is shut down cleanly by the bench. (One
    ``cell serve`` launch for both: the cold start used to be launched a second time by a test of
    its own.)"""
    from cell.cli import main

    out = tmp_path / "b.json"
    rc = main(["bench", "service", "--queries", "200", "--jobs", "2", "--global-frames", "1", "--cold-starts", "1",
               "--json", str(out)])
    data = json.loads(out.read_text())
    assert data["compute_per_job_ms"]["succeeded"] == 2
    assert data["state_query_ms"]["p50"] < 5.0
    assert rc in (0, 1)
    (run,) = data["cold_start_s"]["runs"]
    assert 0.0 < run["alive_s"] <= run["first_state_s"] <= run["ready_s"] < 120.0
    assert data["cold_start_s"]["first_state_median"] == run["first_state_s"]
    assert run["state"]["state"] == "stopped" and run["state"]["detail"]["reason"] == "restarted"
    assert run["state"]["startup"]["state"] in ("starting", "ready")
    assert run["ready_state"]["startup"]["state"] == "ready" and run["ready_state"]["state"] == "stopped"
    assert run["exit_code"] == 0


class _Ex:
    def __init__(self, sm):
        self.sm = sm


def test_state_text_is_the_handlers_state_before_and_after_changes():
    from cell.service.api import ApiHandler

    sm = StateMachine("stopped", {"reason": "restarted"})
    h = ApiHandler(_Ex(sm), 1 << 16)

    def both():
        ok, text = h.state_text(None)
        ok2, body = h.handle("state", None)
        assert ok and ok2
        assert json.loads(text) == json.loads(json.dumps(body))
        return json.loads(text)

    assert both()["state"] == "stopped"
    sm.fire("reset", to="idle")
    assert both()["state"] == "idle"
    sm.fire("start", to=JOB_PIPELINE[0], job="j1")
    snap = both()
    assert snap["job"] == "j1" and snap["state"] != "idle" and snap["allowed"] == sm.snapshot()["allowed"]
    sm.set_extra("control", {"mode": "local", "owner": "op"})
    assert both()["control"] == {"mode": "local", "owner": "op"}
    # a malformed request is refused by name, as the handler refuses it
    ok, text = h.state_text(b"{not json")
    ok2, body = h.handle("state", b"{not json")
    assert not ok and not ok2 and json.loads(text)["error"] == body["error"] == "invalid_payload"
    # a body that is present is still checked against the schema
    ok, text = h.state_text(b'{"unexpected": 1}')
    ok2, body = h.handle("state", b'{"unexpected": 1}')
    assert ok == ok2 and (ok or json.loads(text)["error"] == body["error"])


def test_state_text_never_waits_for_the_state_machine_lock():
    """The callback thread's read takes no lock: it answers while another thread holds it."""
    import threading

    from cell.service.api import ApiHandler

    sm = StateMachine("idle")
    h = ApiHandler(_Ex(sm), 1 << 16)
    held, done = threading.Event(), threading.Event()

    def hold():
        with sm.lock:
            held.set()
            done.wait(5.0)

    t = threading.Thread(target=hold)
    t.start()
    try:
        assert held.wait(5.0)
        answered = []
        reader = threading.Thread(target=lambda: answered.append(h.state_text(None)))
        reader.start()
        reader.join(1.0)
        assert answered and answered[0][0] and json.loads(answered[0][1])["state"] == "idle"
    finally:
        done.set()
        t.join()


def test_state_queries_and_bare_gets_are_timed_in_the_same_run(tmp_path):
    """The bench times n state queries and n bare gets, interleaved, over real Zenoh sessions;
    the client's state query goes through one declared querier and answers what the service's
    state is, before and after a change (the reply bytes are re-encoded per snapshot)."""
    import dataclasses

    from cell.bench.service import _state_queries
    from cell.configs import load_all
    from cell.service.app import CellService, free_tcp_endpoint
    from cell.service.client import CellClient

    cfg = load_all(CELL_YAML).cell
    cfg = dataclasses.replace(cfg, db=str(tmp_path / "b.db"))

    def no_stages():
        raise RuntimeError("no stages in this test")

    with CellService(cfg, build=no_stages, listen=free_tcp_endpoint()) as svc, \
            CellClient(svc.endpoint, cfg.cell_id) as c:
        c.wait_alive()
        first = c.state()
        assert first["startup"]["state"] in ("starting", "failed")
        series = _state_queries(c, None, cfg, 230)
        rtt, bare = series["state"], series["bare"]
        assert set(series) == {"state", "bare"}  # no state endpoint asked for
        assert len(rtt) == len(bare) == 230
        assert all(x > 0 for x in rtt + bare)
        assert list(c._queriers) == ["state"]
        svc.executor.sm.set_extra("bench_marker", 1)
        assert c.state()["bench_marker"] == 1
        # the querier path and a plain get answer the same
        assert c.query_raw("state") == [(True, c.state())]
        # auth off: a state query with neither attachment nor body is admitted without per-query
        # checks (a constant, worked out at start); one with an attachment (an operator named)
        # goes through the guard and the handler, and both answer the same state
        assert svc.api._state_open
        assert c.query_raw("state", operator="op1") == [(True, c.state())] == [(True, c.query("state"))]
        svc.executor.sm.set_extra("bench_marker", 2)
        assert c.state()["bench_marker"] == 2 and c.query_raw("state", operator="op1")[0][1]["bench_marker"] == 2
        # the callback's state path checks the body as the handler does: refused by name
        [(ok, body)] = c.query_raw("state", "{not json")
        assert not ok and body["error"] == "invalid_payload"
        ok, text = svc.api.handler.state_text(b'{"unexpected": 1}')
        assert c.query_raw("state", '{"unexpected": 1}') == [(ok, json.loads(text))]


def test_state_payload_is_encoded_once_per_snapshot():
    from cell.service.api import ZenohApi

    api = ZenohApi.__new__(ZenohApi)
    api._state_bytes = None
    sm = StateMachine("idle")
    a = api._state_payload(sm.snapshot_json())[1]
    assert api._state_payload(sm.snapshot_json())[1] is a
    assert json.loads(a.to_bytes()) == sm.snapshot()
    assert api._state_payload(sm.snapshot_json())[2] == len(a.to_bytes())
    sm.set_extra("x", 2)
    b = api._state_payload(sm.snapshot_json())[1]
    assert b is not a and json.loads(b.to_bytes())["x"] == 2
