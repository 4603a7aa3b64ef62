"""Zenoh user/password authentication + access control on loopback: only the pendant and MES
principals command the cell; a viewer reads; an unknown or password-less session gets nothing.
Every request carries a signed proof of its user; events record that authenticated principal.
(The forgery tests of the ACL itself are in tests/test_service_acl.py.)"""

import dataclasses
import json
import time

import pytest

from cell.service.auth import (AuthInvalid, AuthReplayed, AuthStale, NotAuthorised, RequestGuard,
                               RequestSigner)
from cell.service.errors import RemoteError, ServiceUnavailable
from cell.service.client import CellClient
from cell.service.zconf import write_credentials
from service_helpers import connect, make_config, start_service
from cell.config import CELL_YAML
from cell.configs import load_all


@pytest.fixture
def secure_cell(tmp_path):
    pw = write_credentials(tmp_path / "creds", ["mes", "pendant", "viewer"])
    cfg = make_config(tmp_path, enabled=True, dictionary_file=str(tmp_path / "creds" / "credentials.txt"))
    svc = start_service(cfg, principal="mes")  # boots stopped; the MES takes remote control and starts
    yield svc, pw
    svc.close()


def test_only_command_principals_start_jobs(secure_cell):
    svc, pw = secure_cell
    with connect(svc, "viewer", pw["viewer"]) as viewer:
        assert viewer.state()["state"] == "idle"  # reading is allowed
        assert viewer.demos()
        for key in ("jobs/submit", "cmd/stop", "cmd/abort", "teach", "jobs/x/cancel"):
            body = '{"object": "builtin_mug", "demo": "demo-builtin_mug"}' if key == "jobs/submit" else None
            assert viewer.query_raw(key, body) == [], key  # denied by the ACL: no reply at all
        with pytest.raises(ServiceUnavailable, match="access denied"):
            viewer.submit("builtin_mug", "demo-builtin_mug", job="v1")
    assert svc.store.queued_jobs() == [] and svc.executor.sm.state == "idle"
    with pytest.raises(ServiceUnavailable, match="cannot open"):
        CellClient(svc.endpoint, "cell1", "mes", "wrong-password")
    with pytest.raises(ServiceUnavailable, match="cannot open"):
        CellClient(svc.endpoint, "cell1")  # no credentials at all
    with connect(svc, "mes", pw["mes"]) as mes:
        res = mes.run_job("builtin_mug", "demo-builtin_mug", job="m1", timeout=30)
        assert res["status"] == "succeeded"
    with connect(svc, "pendant", pw["pendant"]) as pendant:
        assert pendant.command("stop")["state"] == "stopped"
        assert pendant.command("reset")["state"] == "idle"
    assert svc.store.get_job("m1").status == "succeeded"
    with pytest.raises(Exception, match="v1"):
        svc.store.get_job("v1")


def test_the_state_query_checks_the_request_proof(secure_cell):
    """The state query, answered on the callback thread's own path, is checked like every query:
    no proof, a forged proof: refused by name; the signed query: answered."""
    svc, pw = secure_cell
    with connect(svc, "viewer", pw["viewer"]) as viewer:
        key = f"{viewer.prefix}/state"
        forged = json.dumps({"v": 1, "user": "viewer", "ts_ms": int(time.time() * 1000), "nonce": "0" * 32,
                             "sig": "0" * 64})
        for att, code in ((None, "auth_required"), (forged, "auth_invalid")):
            kw = {} if att is None else {"attachment": att}
            replies = list(viewer.session.get(key, timeout=5.0, **kw))
            assert len(replies) == 1 and replies[0].ok is None, code
            assert json.loads(replies[0].err.payload.to_bytes())["error"] == code
        assert viewer.state()["state"] == "idle"


# --- the authenticated principal (signed request proofs, cell/service/auth.py) ---------------
def _transitions(svc, trigger):
    return [e["payload"] for e in svc.store.events() if e["kind"] == "transition"
            and e["payload"]["trigger"] == trigger]


def test_events_record_the_authenticated_principal_not_the_source(secure_cell):
    """Commands, submits, cancels and teaches are recorded under the verified Zenoh user, or
    pendant:<operator>; a client-supplied ``source`` is ignored; only the pendant may name an
    operator."""
    svc, pw = secure_cell
    with connect(svc, "mes", pw["mes"]) as mes, connect(svc, "pendant", pw["pendant"]) as pendant:
        mes.query("cmd/hold", {"source": "pendant", "reason": "claims to be the pendant"})
        assert _transitions(svc, "hold")[-1]["principal"] == "mes"
        pendant.submit("builtin_mug", "demo-builtin_mug", job="p-1", operator="alice")
        accepted = [e["payload"] for e in svc.store.events(job="p-1") if e["payload"].get("status") == "queued"]
        assert [e["principal"] for e in accepted] == ["pendant:alice"]
        mes.cancel("p-1")
        cancelled = [e["payload"] for e in svc.store.events(job="p-1") if e["payload"].get("status") == "cancelled"]
        assert [e["principal"] for e in cancelled] == ["mes"]
        pendant.control("local", operator="bob")  # only the point of control may unhold
        pendant.command("unhold", operator="bob")
        assert _transitions(svc, "unhold")[-1]["principal"] == "pendant:bob"
        with pytest.raises(RemoteError) as e:
            mes.command("stop", operator="alice")  # a MES cannot speak for a pendant operator
        assert e.value.code == "auth_invalid"
        assert svc.executor.sm.state == "idle"
        demo = {"kind": "contact", "object": "builtin_mug", "id": "rim-by-alice",
                "contact": {"center": [0.0, 0.0, 0.08], "radius": 0.045}, "approach": [0, 0, -1],
                "closing_axis": [0, 1, 0]}
        pendant.teach(demo, operator="alice")
        assert {t["principal"] for t in _transitions(svc, "teach")} == {"pendant:alice"}
        assert pendant.control("local", operator="alice")["control"]["owner"] == "pendant:alice"
        assert pendant.pendant_heartbeat("alice")["principal"] == "pendant:alice"
        with pytest.raises(RemoteError) as e:
            mes.pendant_heartbeat()  # only the pendant principal keeps the pendant alive
        assert e.value.code == "not_authorised"
    for ev in svc.store.events():
        # "service": the executor's own transitions (the boot event), never a client's claim
        assert ev["payload"].get("principal") in (None, "service", "mes", "pendant:alice", "pendant:bob")


def _raw_query(client, suffix, payload=None, attachment=None):
    key = f"cell/cell1/{suffix}"
    kw = {}
    if payload is not None:
        kw["payload"] = payload
    if attachment is not None:
        kw["attachment"] = attachment
    out = []
    for r in client.session.get(key, timeout=5.0, **kw):
        ok = r.ok is not None
        out.append((ok, json.loads((r.ok if ok else r.err).payload.to_bytes())))
    return out


def test_request_proofs_missing_forged_stale_and_replayed_are_refused(secure_cell):
    """Over real Zenoh, as an authenticated mes session: a query without a proof, with a proof
    signed by the wrong password, for another key or payload, too old, or replayed, gets one
    named error reply and changes nothing."""
    svc, pw = secure_cell
    key = "cell/cell1/cmd/hold"
    with connect(svc, "mes", pw["mes"]) as mes:
        def refused(code, **kw):
            got = _raw_query(mes, "cmd/hold", **kw)
            assert len(got) == 1 and not got[0][0] and got[0][1]["error"] == code, got
            assert svc.executor.sm.held is False

        refused("auth_required")
        refused("auth_invalid", attachment=RequestSigner("mes", pw["viewer"]).attachment(key, None))
        refused("auth_invalid", attachment=RequestSigner("viewer", pw["viewer"]).attachment(key, None)
                .replace(b'"viewer"', b'"mes"'))
        refused("auth_invalid", attachment=RequestSigner("mes", pw["mes"]).attachment("cell/cell1/cmd/stop", None))
        body = b'{"reason": "r"}'
        refused("auth_invalid", payload=b'{"reason": "x"}',
                attachment=RequestSigner("mes", pw["mes"]).attachment(key, body))
        refused("auth_invalid", attachment=b"\xff not json")
        refused("auth_stale", attachment=RequestSigner("mes", pw["mes"], clock=lambda: time.time() - 60)
                .attachment(key, None))
        refused("auth_stale", attachment=RequestSigner("mes", pw["mes"], clock=lambda: time.time() + 60)
                .attachment(key, None))
        good = RequestSigner("mes", pw["mes"]).attachment(key, body)
        ok = _raw_query(mes, "cmd/hold", payload=body, attachment=good)
        assert ok[0][0] and ok[0][1]["held"] is True
        mes.command("unhold")
        again = _raw_query(mes, "cmd/hold", payload=body, attachment=good)  # captured and replayed
        assert len(again) == 1 and again[0][1]["error"] == "auth_replayed"
        assert svc.executor.sm.held is False
    holds = _transitions(svc, "hold")
    assert [h["principal"] for h in holds] == ["mes"]


# --- RequestGuard without Zenoh (fake clock) ---------------------------------------------------
def _guard(clock):

    auth = dataclasses.replace(load_all(CELL_YAML).cell.auth, enabled=True)
    pw = {"mes": "m-pw", "pendant": "p-pw", "viewer": "v-pw"}
    return RequestGuard(auth, pw, clock=clock), pw, auth.request_max_age_s


def test_guard_windows_and_nonce_memory_is_bounded():
    """The replay window is the timestamp window: a nonce is remembered until its proof would be
    stale anyway, so the table holds at most the requests of one window."""
    now = [1_000_000.0]
    guard, pw, age = _guard(lambda: now[0])
    signer = RequestSigner("mes", pw["mes"], clock=lambda: now[0])
    key = "cell/cell1/state"
    att = signer.attachment(key, None)
    assert guard.check(key, "state", None, att).principal == "mes"
    with pytest.raises(AuthReplayed):
        guard.check(key, "state", None, att)
    now[0] += age + 0.01  # the nonce is forgotten, and its timestamp is now stale
    with pytest.raises(AuthStale):
        guard.check(key, "state", None, att)
    for i in range(2000):  # 2000 requests over 4 windows
        now[0] += 2 * age / 1000
        guard.check(key, "state", None, signer.attachment(key, None))
    assert len(guard._seen) <= 501 and len(guard._expiry) <= 501


def test_guard_authorises_by_key_class():
    """Behind the ACL, the service checks the verified principal's class again."""
    guard, pw, _ = _guard(time.time)

    def check(user, suffix, operator=None):
        key = f"cell/cell1/{suffix}"
        return guard.check(key, suffix, None, RequestSigner(user, pw[user]).attachment(key, None, operator))

    for suffix in ("cmd/stop", "jobs/submit", "jobs/j/cancel", "teach", "control", "pendant/heartbeat"):
        with pytest.raises(NotAuthorised):
            check("viewer", suffix)
    for suffix in ("state", "health", "demos", "jobs/j", "jobs/j/result", "camera/image"):
        assert check("viewer", suffix).principal == "viewer"
    assert check("mes", "cmd/stop").principal == "mes"
    with pytest.raises(NotAuthorised):
        check("mes", "pendant/heartbeat")
    assert check("pendant", "pendant/heartbeat", "op.1").principal == "pendant:op.1"
    with pytest.raises(AuthInvalid):
        check("pendant", "cmd/stop", "bad operator!")
    with pytest.raises(AuthInvalid):
        guard.check("cell/cell1/state", "state", None,
                    RequestSigner("intruder", "x").attachment("cell/cell1/state", None))
    assert RequestGuard(dataclasses.replace(guard.auth, enabled=False), {}).check(
        "cell/cell1/cmd/stop", "cmd/stop", None, None).principal == "anonymous"
