"""Least-privilege Zenoh access control, tried as an attacker holding a valid login would.

Each forgery of issue 12 is attempted with real Zenoh sessions on loopback, user/password auth,
in both topologies: the service as a listening peer with its own ACL (``config/cell.yaml``), and
the docker topology, a zenohd router opened from ``docker/zenohd.json5`` with the service as its
client. Forgers are a reader (``viewer``) and a commander (``mes``): only the service itself may
put, declare queryables or liveliness tokens, or reply under ``cell/<id>/**``. Every refusal is
paired with a positive control showing the same path carries the real thing.
"""

from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass
from pathlib import Path

import pytest

from service_helpers import repo_pendant_routes
from cell.service.app import CellService, build_stages, free_tcp_endpoint
from cell.service.errors import ServiceUnavailable
from cell.service.zconf import acl_config, client_zenoh_config, command_keys, write_credentials
from service_helpers import Recorder, connect, make_config, make_ready, start_service
from cell.configs import load_all

REPO = Path(__file__).resolve().parents[1]
P = "cell/cell1"
COMMAND_SUFFIXES = ["cmd/start", "cmd/stop", "cmd/abort", "cmd/reset", "cmd/hold", "cmd/unhold",
                    "jobs/submit", "jobs/q-1/cancel", "teach", "preview", "control", "pendant/heartbeat"]


@dataclass
class Cell:
    svc: CellService
    pw: dict
    endpoint: str  # where clients connect: the service (peer) or the router
    topology: str

    def raw(self, user: str):
        """A bare authenticated Zenoh session (no request proofs): what a forger has."""
        import zenoh

        return zenoh.open(client_zenoh_config(self.endpoint, user, self.pw[user]))


def _router(tmp: Path, dict_file: Path):
    import zenoh

    endpoint = free_tcp_endpoint()
    conf = zenoh.Config.from_file(str(REPO / "docker" / "zenohd.json5"))
    conf.insert_json5("listen/endpoints", json.dumps([endpoint]))
    conf.insert_json5("transport/auth/usrpwd/dictionary_file", json.dumps(str(dict_file)))
    return zenoh.open(conf), endpoint


@pytest.fixture(scope="module", params=["peer", "router"])
def cell(request, tmp_path_factory):
    tmp = tmp_path_factory.mktemp(request.param)
    pw = write_credentials(tmp / "creds", ["cell", "mes", "pendant", "viewer"])
    dict_file = tmp / "creds" / "credentials.txt"
    router = None
    if request.param == "peer":
        svc = start_service(make_config(tmp, enabled=True, dictionary_file=str(dict_file)), principal="pendant")
        endpoint = svc.endpoint
    else:
        router, endpoint = _router(tmp, dict_file)
        cfg = load_all(REPO / "docker" / "cell.docker.yaml").cell
        cfg = dataclasses.replace(
            cfg, db=str(tmp / "cell.db"), bus=dataclasses.replace(cfg.bus, connect=(endpoint,)),
            auth=dataclasses.replace(cfg.auth, password_file=str(tmp / "creds" / "cell.password"),
                                     dictionary_file=str(dict_file)),
            sim=dataclasses.replace(cfg.sim, time_scale=0.1))
        svc = CellService(cfg, build_stages(cfg, sim=True), endpoint, routes=repo_pendant_routes).start()
        make_ready(svc, "pendant")  # boots stopped; the pendant takes control, resets and starts
    yield Cell(svc, pw, endpoint, request.param)
    svc.close()
    if router is not None:
        router.close()


def _settle():
    """Declarations and puts propagate asynchronously: give them time to arrive (if they could)."""
    time.sleep(0.5)


@pytest.mark.parametrize("forger", ["viewer", "mes"])
def test_fake_state_and_job_result_are_not_delivered(cell, forger):
    """A forged ``state`` and a forged ``jobs/<id>/result {"status": "succeeded"}`` reach no one;
    the service's own publications on the same keys do."""
    svc = cell.svc
    with connect(svc, "pendant", cell.pw["pendant"]) as listener:
        states, results = Recorder(), Recorder()
        listener.subscribe("state", states)
        listener.subscribe("jobs/*/result", results)
        fake = cell.raw(forger)
        try:
            _settle()
            fake.put(f"{P}/state", json.dumps({"state": "idle", "job": None, "forged": True}))
            fake.put(f"{P}/jobs/forged-1/result", json.dumps({"job": "forged-1", "status": "succeeded"}))
            fake.delete(f"{P}/state")
            _settle()
            # positive control: real publications on the same keys, after the forgeries
            listener.command("hold")
            listener.submit("builtin_mug", "demo-builtin_mug", job=f"real-{forger}-{cell.topology}")
            listener.cancel(f"real-{forger}-{cell.topology}")
            listener.command("unhold")
            results.wait_for(lambda r: r["job"] == f"real-{forger}-{cell.topology}")
            # unhold with no job passes through unholding to idle (PackML transient state)
            states.wait_for(lambda s: s["state"] == "idle" and s.get("previous") == "unholding")
        finally:
            fake.close()
    assert not [s for s in states.items if s.get("forged")], states.items
    assert [r["job"] for r in results.items] == [f"real-{forger}-{cell.topology}"]
    with pytest.raises(Exception, match="forged-1"):
        svc.store.get_job("forged-1")


@pytest.mark.parametrize("forger", ["viewer", "mes"])
def test_fake_alive_token_is_not_seen(cell, forger):
    """A forged ``alive`` liveliness token is invisible: with the service's own token withdrawn,
    the cell is not alive although the forger still declares one."""
    svc = cell.svc
    with connect(svc, "mes", cell.pw["mes"]) as listener:
        seen: list[tuple[str, str]] = []
        sub = listener.session.liveliness().declare_subscriber(
            f"{P}/**", lambda s: seen.append((str(s.key_expr), str(s.kind).rsplit(".", 1)[-1])),
            history=True)
        fake = cell.raw(forger)
        try:
            deadline = time.monotonic() + 5
            while (f"{P}/alive", "PUT") not in seen and time.monotonic() < deadline:
                time.sleep(0.05)
            assert seen == [(f"{P}/alive", "PUT")]  # the service's token: the subscriber works
            tokens = [fake.liveliness().declare_token(f"{P}/alive"),
                      fake.liveliness().declare_token(f"{P}/forged/alive")]
            _settle()
            assert seen == [(f"{P}/alive", "PUT")]
            svc.api._token.undeclare()  # the service goes quiet; only the forger's tokens remain
            svc.api._token = None
            try:
                deadline = time.monotonic() + 5
                while (f"{P}/alive", "DELETE") not in seen and time.monotonic() < deadline:
                    time.sleep(0.05)
                assert seen == [(f"{P}/alive", "PUT"), (f"{P}/alive", "DELETE")]
                with pytest.raises(ServiceUnavailable):
                    listener.wait_alive(1.0)
                got = [r for r in listener.session.liveliness().get(f"{P}/**", timeout=1.0) if r.ok]
                assert got == []
            finally:
                svc.api._token = svc.session.liveliness().declare_token(f"{P}/alive")
            listener.wait_alive(5.0)
            for t in tokens:
                t.undeclare()
        finally:
            sub.undeclare()
            fake.close()


@pytest.mark.parametrize("forger", ["viewer", "mes"])
def test_rogue_queryable_never_answers(cell, forger):
    """A rogue queryable beside the service receives no query and sends no reply: a MES query
    with target ALL gets exactly the service's one reply; with the service's queryable withdrawn
    it gets none."""
    import zenoh

    svc = cell.svc
    hits: list[str] = []

    def rogue_answer(q):
        hits.append(str(q.key_expr))
        q.reply(q.key_expr, json.dumps({"ok": True, "job": "rogue", "status": "queued", "duplicate": False}))

    with connect(svc, "mes", cell.pw["mes"]) as mes:
        fake = cell.raw(forger)
        rogues = [fake.declare_queryable(f"{P}/jobs/submit", rogue_answer, complete=True),
                  fake.declare_queryable(f"{P}/state", rogue_answer, complete=True),
                  fake.declare_queryable(f"{P}/**", rogue_answer)]
        try:
            _settle()

            def ask(suffix, body=None):
                key = f"{P}/{suffix}"
                data = None if body is None else json.dumps(body).encode()
                kw = {"payload": data} if data is not None else {}
                out = []
                for r in mes.session.get(key, target=zenoh.QueryTarget.ALL, timeout=3.0,
                                         attachment=mes._signer.attachment(key, data), **kw):
                    ok = r.ok is not None
                    out.append((ok, json.loads((r.ok if ok else r.err).payload.to_bytes())))
                return out

            st = ask("state")
            assert len(st) == 1 and st[0][0] and "allowed" in st[0][1], st  # the service's snapshot
            sub = ask("jobs/submit", {})  # invalid on purpose: the service's named refusal
            assert len(sub) == 1 and not sub[0][0] and sub[0][1]["error"] == "invalid_payload", sub
            svc.api._queryable.undeclare()
            try:
                _settle()
                assert ask("state") == []  # nobody answers: not the rogue either
            finally:
                svc.api._queryable = svc.session.declare_queryable(f"{P}/**", svc.api._on_query,
                                                                   complete=True)
            _settle()
            assert mes.state()["state"] == "idle"
        finally:
            for r in rogues:
                r.undeclare()
            fake.close()
    assert hits == []


def test_reader_cannot_query_command_keys(cell):
    """A viewer's queries on every command key are dropped by the ACL (no reply); nothing is
    queued, no event is written, the state does not change. The viewer reads state and health."""
    svc = cell.svc
    events0 = len(svc.store.events())
    with connect(svc, "viewer", cell.pw["viewer"]) as viewer:
        assert viewer.state()["state"] == "idle"
        assert viewer.health()["storage"]["ok"] is True
        for suffix in COMMAND_SUFFIXES:
            body = {"object": "builtin_mug", "demo": "demo-builtin_mug", "job": "v-1"} \
                if suffix == "jobs/submit" else ({"mode": "local"} if suffix == "control" else None)
            assert viewer.query_raw(suffix, None if body is None else json.dumps(body)) == [], suffix
        # wildcards broader than a listed key are not included in any allow rule: denied
        for suffix in ("**", "*/stop", "cmd/*", "jobs/**"):
            assert viewer.query_raw(suffix) == [], suffix
    with connect(svc, "mes", cell.pw["mes"]) as mes:
        assert mes.query_raw("**") == [] and mes.query_raw("*/stop") == []
    assert len(svc.store.events()) == events0
    assert svc.store.queued_jobs() == [] and svc.executor.sm.state == "idle"


def test_commander_queries_command_keys(cell):
    """The positive side: mes and pendant reach the command keys, including the new ones."""
    with connect(cell.svc, "mes", cell.pw["mes"]) as mes, \
            connect(cell.svc, "pendant", cell.pw["pendant"]) as pendant:
        assert mes.command("stop")["state"] == "stopped"
        assert pendant.command("reset")["state"] == "idle"
        assert mes.control("remote")["control"]["owner"] == "mes"
        assert pendant.pendant_heartbeat("op1")["principal"] == "pendant:op1"
        assert pendant.health()["workers"]["executor"]["alive"] is True


def test_docker_router_acl_is_the_generated_one():
    """``docker/zenohd.json5`` carries exactly ``acl_config`` for the docker config (so the peer
    and router ACLs cannot drift apart), as Zenoh itself parses both."""
    import zenoh

    cfg = load_all(REPO / "docker" / "cell.docker.yaml").cell
    router = json.loads(zenoh.Config.from_file(str(REPO / "docker" / "zenohd.json5")).get_json("access_control"))
    gen = zenoh.Config()
    gen.insert_json5("access_control", json.dumps(acl_config(cfg.cell_id, cfg.auth, cfg.auth.user)))
    assert router == json.loads(gen.get_json("access_control"))
    # and the service principal is the only subject allowed to put or declare anything
    allow_put = {r["id"] for r in router["rules"] if r["permission"] == "allow"
                 and {"put", "declare_queryable", "liveliness_token"} & set(r["messages"])
                 and "ingress" in r["flows"]}
    assert allow_put == {"service-all"}
    subjects = {s["id"]: s["usernames"] for s in router["subjects"]}
    assert [p["subjects"] for p in router["policies"] if "service-all" in p["rules"]] == [["service"]]
    assert subjects["service"] == ["cell"]
    deny = [r for r in router["rules"] if r["permission"] == "deny"]
    assert len(deny) == 1 and set(deny[0]["key_exprs"]) == set(command_keys("cell1"))


def test_queriers_keep_getting_replies(cell):
    """A client that declares a querier registers an interest in queryables; the ACL lets the
    service's queryable declaration out, otherwise the client learns of no queryable and drops
    every query after the first locally (seen with egress declare_queryable denied)."""
    key = f"{P}/state"
    for user in ("mes", "viewer"):
        with connect(cell.svc, user, cell.pw[user]) as c:
            querier = c.session.declare_querier(key, timeout=5.0)
            try:
                _settle()
                for _ in range(5):
                    got = list(querier.get(attachment=c._signer.attachment(key, None)))
                    assert len(got) == 1 and got[0].ok is not None, (user, got)
                    got = list(c.session.get(key, timeout=5.0, attachment=c._signer.attachment(key, None)))
                    assert len(got) == 1 and got[0].ok is not None, (user, got)
            finally:
                querier.undeclare()


def test_empty_principal_lists_get_no_subject(tmp_path):
    """An empty principal list leaves no subject behind: Zenoh refuses an empty ``usernames``
    list (and would read an omitted one as 'every instance'); the generated config loads."""
    import zenoh

    cfg = make_config(tmp_path, enabled=True, command_principals=(), read_principals=())
    acl = acl_config(cfg.cell_id, cfg.auth)
    assert acl["subjects"] == [] and acl["policies"] == []
    zenoh.Config().insert_json5("access_control", json.dumps(acl))  # accepted
    with pytest.raises(zenoh.ZError, match="empty"):
        zenoh.Config().insert_json5("access_control", json.dumps(
            {**acl, "subjects": [{"id": "s", "usernames": []}]}))
    acl = acl_config(cfg.cell_id, dataclasses.replace(cfg.auth, read_principals=("viewer",)))
    assert [s["usernames"] for s in acl["subjects"]] == [["viewer"]]
