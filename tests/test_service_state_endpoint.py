"""The state endpoint (``bus.state_listen``, docs/service.md "The state endpoint"): a second
listening session of the service that answers ``state`` on Zenoh's lowlatency transport.

Real services and real Zenoh sessions on loopback (free ports); the services are built without
stages (``build`` fails at once: the state is answered from the first moment, as while starting).
A default-config Zenoh client (nothing set but the endpoint) must get its state on both
endpoints; a snapshot the lowlatency link cannot carry is refused by name and the link lives on;
with auth on, every request proof is checked there as on the main endpoint."""

from __future__ import annotations

import copy
import dataclasses
import json
import time

import pytest
import zenoh

from cell.config import CELL_YAML
from cell.configs import load_all
from cell.errors import ConfigError
from cell.service.app import CellService, free_tcp_endpoint
from cell.service.auth import InsecureEndpoint
from cell.service.client import CellClient
from cell.service.errors import RemoteError, ServiceUnavailable
from cell.service.zconf import client_zenoh_config, state_zenoh_config, write_credentials


def _no_stages():
    raise RuntimeError("no stages in this test")


def _cfg(tmp_path, **auth):
    cfg = load_all(CELL_YAML).cell
    cfg = dataclasses.replace(cfg, db=str(tmp_path / "cell.db"))
    if auth:
        cfg = dataclasses.replace(cfg, auth=dataclasses.replace(cfg.auth, **auth))
    return cfg


def _service(cfg):
    return CellService(cfg, build=_no_stages, listen=free_tcp_endpoint(), state_listen=free_tcp_endpoint())


def _default_session(endpoint: str, user: str | None = None, password: str | None = None):
    """A MES's session with Zenoh's defaults: only the endpoint (and its credentials) set."""
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    if user:
        conf.insert_json5("transport/auth/usrpwd", json.dumps({"user": user, "password": password}))
    return zenoh.open(conf)


def _get(session, key, **kw) -> list[tuple[bool, dict]]:
    out = []
    for r in session.get(key, timeout=5.0, **kw):
        ok = r.ok is not None
        out.append((ok, json.loads((r.ok if ok else r.err).payload.to_bytes())))
    return out


def _wait_answered(session, key, deadline_s: float = 5.0):
    """A default session learns of the queryable a moment after it opens: ask until answered."""
    t0 = time.monotonic()
    while True:
        replies = _get(session, key)
        if replies or time.monotonic() - t0 > deadline_s:
            return replies
        time.sleep(0.02)


def test_the_state_endpoint_is_lowlatency_and_the_main_one_is_not(tmp_path):
    cfg = _cfg(tmp_path)
    conf = state_zenoh_config(cfg.cell_id, cfg.bus, cfg.auth, free_tcp_endpoint())
    assert json.loads(conf.get_json("transport/unicast/lowlatency")) is True
    assert json.loads(conf.get_json("transport/unicast/qos/enabled")) is False
    assert json.loads(conf.get_json("connect/endpoints")) == []
    client = client_zenoh_config("tcp/127.0.0.1:7447", lowlatency=True)
    assert json.loads(client.get_json("transport/unicast/lowlatency")) is True
    assert json.loads(client_zenoh_config("tcp/127.0.0.1:7447").get_json("transport/unicast/lowlatency")) is False
    # a router's client has no endpoint of its own: refused by name, not a session that never serves
    with pytest.raises(ConfigError, match="peer"):
        state_zenoh_config(cfg.cell_id, dataclasses.replace(cfg.bus, mode="client"), cfg.auth, free_tcp_endpoint())


def test_state_on_the_endpoint_equals_the_main_state_for_both_kinds_of_client(tmp_path):
    cfg = _cfg(tmp_path)
    with _service(cfg) as svc, \
            CellClient(svc.endpoint, cfg.cell_id, state_connect=svc.state_listen) as c, \
            CellClient(svc.endpoint, cfg.cell_id) as main:
        c.wait_alive()
        main.wait_alive()
        assert c.state() == main.state()
        svc.executor.sm.set_extra("probe", 1)
        assert c.state()["probe"] == 1 == main.state()["probe"]
        # a MES with Zenoh's default settings (no lowlatency): the transport negotiates down and
        # it gets the same state on the state endpoint, and on the main one
        for endpoint in (svc.state_listen, svc.endpoint):
            s = _default_session(endpoint)
            try:
                assert _wait_answered(s, f"cell/{cfg.cell_id}/state") == [(True, main.state())], endpoint
            finally:
                s.close()
        # every other key is one named error there, and answered on the main endpoint
        [(ok, body)] = _get(c.state_session, f"cell/{cfg.cell_id}/health")
        assert not ok and body["error"] == "wrong_endpoint"
        assert "workers" in main.health()
        # a malformed state request is refused by name on the endpoint too (the checked path)
        [(ok, body)] = _get(c.state_session, f"cell/{cfg.cell_id}/state", payload=b"{not json")
        assert not ok and body["error"] == "invalid_payload"
        assert c.state() == main.state()


def test_a_snapshot_the_link_cannot_carry_is_refused_by_name_and_the_link_lives_on(tmp_path):
    """60 000 bytes do not fit one lowlatency batch (the link closes on ~49 100): the endpoint
    refuses it with ``state_too_large`` (never sent) and its next answer arrives on the same
    link; the main endpoint answers the large state."""
    cfg = _cfg(tmp_path)
    assert cfg.bus.state_max_reply_bytes < 49_000
    with _service(cfg) as svc, \
            CellClient(svc.endpoint, cfg.cell_id, state_connect=svc.state_listen) as c, \
            CellClient(svc.endpoint, cfg.cell_id) as main:
        c.wait_alive()
        main.wait_alive()
        svc.executor.sm.set_extra("big", "x" * 60_000)
        with pytest.raises(RemoteError, match="state_max_reply_bytes") as e:
            c.state()
        assert e.value.code == "state_too_large" and e.value.detail["limit"] == cfg.bus.state_max_reply_bytes
        assert len(main.state()["big"]) == 60_000
        svc.executor.sm.set_extra("big", "small")
        assert c.state()["big"] == "small"


def test_the_endpoint_checks_auth_and_access_as_the_main_one(tmp_path):
    pw = write_credentials(tmp_path / "creds", ["mes", "viewer"])
    cfg = _cfg(tmp_path, enabled=True, dictionary_file=str(tmp_path / "creds" / "credentials.txt"))
    with _service(cfg) as svc:
        with CellClient(svc.endpoint, cfg.cell_id, "viewer", pw["viewer"], state_connect=svc.state_listen) as v:
            v.wait_alive()
            st = v.state()  # signed: answered, as on the main endpoint
            assert st == v.query("state") and st["state"] in ("stopped", "fault")
            key = f"cell/{cfg.cell_id}/state"
            forged = json.dumps({"v": 1, "user": "viewer", "ts_ms": int(time.time() * 1000), "nonce": "0" * 32,
                                 "sig": "0" * 64})
            for att, code in ((None, "auth_required"), (forged, "auth_invalid")):
                kw = {} if att is None else {"attachment": att}
                [(ok, body)] = _get(v.state_session, key, **kw)
                assert not ok and body["error"] == code
            # the ACL applies there too: a reader's command query gets no reply at all
            assert _get(v.state_session, f"cell/{cfg.cell_id}/cmd/stop") == []
        # no credentials, a wrong password: no session on the state endpoint either
        for user, password in (("mes", "wrong-password"), (None, None)):
            with pytest.raises(zenoh.ZError):
                _default_session(svc.state_listen, user, password)
        # a default-config MES with its credentials: answered on the endpoint with its proof
        with CellClient(svc.endpoint, cfg.cell_id, "mes", pw["mes"]) as signer:
            s = _default_session(svc.state_listen, "mes", pw["mes"])
            try:
                t0 = time.monotonic()
                while True:
                    replies = _get(s, key, attachment=signer._signer.attachment(key, None, None))
                    if replies or time.monotonic() - t0 > 5.0:
                        break
                    time.sleep(0.02)
                assert replies and replies[0][0] and replies[0][1] == signer.query("state")
            finally:
                s.close()


def test_a_state_endpoint_beyond_loopback_with_auth_off_is_refused(tmp_path):
    cfg = _cfg(tmp_path)
    svc = CellService(cfg, build=_no_stages, listen=free_tcp_endpoint(), state_listen="tcp/0.0.0.0:0")
    with pytest.raises(InsecureEndpoint, match="0.0.0.0"):
        svc.start()
    assert svc.state_session is None and svc.session is None


def test_the_bench_times_both_endpoints_and_both_bare_gets_interleaved(tmp_path):
    """``cell bench service``'s state part: n round trips of each of the four, every one a real
    answer (the endpoint's state is the main one's)."""
    from cell.bench.service import QUERY_BLOCK, _state_queries

    cfg = _cfg(tmp_path)
    n = QUERY_BLOCK + 30  # a partial block too
    with _service(cfg) as svc, \
            CellClient(svc.endpoint, cfg.cell_id) as c, \
            CellClient(svc.endpoint, cfg.cell_id, state_connect=svc.state_listen) as ce:
        c.wait_alive()
        ce.wait_alive()
        series = _state_queries(c, ce, cfg, n)
        assert set(series) == {"state", "bare", "endpoint", "bare_lowlatency"}
        assert all(len(xs) == n and min(xs) > 0 for xs in series.values())
        assert ce.state() == c.state()


_MUTATIONS = (
    lambda st: st.__setitem__("state", "idle"),
    lambda st: st.update(state="idle"),
    lambda st: st.pop("state"),
    lambda st: st.setdefault("new", 1),
    lambda st: st.__delitem__("state"),
    lambda st: st.clear(),
    lambda st: st.__init__({"state": "idle"}),
    lambda st: st.__ior__({"state": "idle"}),
    lambda st: st["allowed"].append("start"),
    lambda st: st["allowed"].__setitem__(slice(None), []),
    lambda st: st["allowed"].__iadd__(["start"]),
    lambda st: st["allowed"].sort(),
    lambda st: st["control"].__setitem__("mode", "local"),
    lambda st: st["startup"].update(state="ready"),
)


@pytest.mark.parametrize("on_endpoint", [True, False], ids=["state endpoint", "main endpoint"])
def test_an_unchanged_state_is_one_read_only_value_and_a_changed_one_is_never_answered_stale(tmp_path, on_endpoint):
    """``CellClient.state`` answers a reply equal to its previous one with the same read-only
    value (no decoding), and decodes every other reply: after each change of the service's state
    the client has the new state, equal to what a default-config MES decodes itself; the value a
    caller holds can be changed by no caller; the client still asks the service every time."""
    cfg = _cfg(tmp_path)
    svc = _service(cfg).start()
    try:
        with CellClient(svc.endpoint, cfg.cell_id, timeout=1.0,
                        state_connect=svc.state_listen if on_endpoint else None) as c:
            c.wait_alive()
            s = _default_session(svc.endpoint)
            try:
                def raw_state():
                    [(ok, body)] = _wait_answered(s, f"cell/{cfg.cell_id}/state")
                    assert ok
                    return body

                first = c.state()
                again = c.state()
                assert again is first  # the same reply bytes: the held value
                assert first == raw_state() and json.loads(json.dumps(first)) == raw_state()
                assert isinstance(first, dict) and isinstance(first["allowed"], list)
                before = json.dumps(first)
                for mutate in _MUTATIONS:
                    with pytest.raises(TypeError, match="read-only"):
                        mutate(first)
                assert json.dumps(first) == before and c.state() is first
                mine = copy.deepcopy(first)  # a plain mutable copy for a caller that wants one
                mine["allowed"].append("start")
                mine["state"] = "idle"
                assert type(mine) is dict and c.state() == first and json.dumps(first) == before
                # every change is decoded: never the held value of an earlier reply
                seen = [first]
                for probe in (1, 2, 1, "x" * 300, None):
                    svc.executor.sm.set_extra("probe", probe)
                    st = c.state()
                    assert st["probe"] == probe and st == raw_state()
                    assert all(st is not old for old in seen)
                    seen.append(st)
                    assert c.state() is st
                assert "probe" not in first and json.dumps(first) == before
            finally:
                s.close()
            svc.close()
            with pytest.raises(ServiceUnavailable):  # asked every time: no answer from the held value
                c.state()
    finally:
        svc.close()


def test_a_signing_client_sends_a_verified_proof_with_every_state_query_while_the_value_is_held(tmp_path):
    """Auth on: the held value saves the decoding only; each ``state()`` is a query with its own
    request proof, checked by the service's guard (on both endpoints)."""
    pw = write_credentials(tmp_path / "creds", ["mes"])
    cfg = _cfg(tmp_path, enabled=True, dictionary_file=str(tmp_path / "creds" / "credentials.txt"))
    with _service(cfg) as svc:
        guard, calls = svc.api.guard, []
        check = guard.check

        def counted(*args):
            calls.append(args[0])
            return check(*args)

        guard.check = counted
        for state_connect in (svc.state_listen, None):
            with CellClient(svc.endpoint, cfg.cell_id, "mes", pw["mes"], state_connect=state_connect) as c:
                c.wait_alive()
                first = c.state()
                del calls[:]
                assert all(c.state() is first for _ in range(5))
                assert calls == [f"cell/{cfg.cell_id}/state"] * 5
                svc.executor.sm.set_extra("probe", state_connect)
                assert c.state()["probe"] == state_connect
