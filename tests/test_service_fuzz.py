"""Fuzz: >= 10 000 malformed payloads to every query key of the API over real Zenoh (in-process
sessions on loopback). Every query gets exactly one error reply; the service survives; nothing
is queued, taught or moved."""

import copy
import json
import random
import time

import numpy as np
import pytest

from cell.service.schemas import default_schemas, parse_json
from service_helpers import connect, make_config, start_service

PER_KEY = int(__import__("os").environ.get("FUZZ_PER_KEY", 10_000))
# queries sent before their replies are collected: 256 keeps the service's queue busy (1000 per
# key: 2840 queries/s against 2490 with 32, the same replies)
IN_FLIGHT = 256

# key suffix -> (schema of its payload, a valid payload to mutate)
TARGETS = {
    "state": ("command_request", {}),
    "cmd/start": ("command_request", {"reason": "r"}),
    "cmd/stop": ("command_request", {"reason": "r"}),
    "cmd/abort": ("command_request", {"reason": "r"}),
    "cmd/reset": ("command_request", {"source": "s"}),
    "cmd/hold": ("command_request", {}),
    "cmd/unhold": ("command_request", {}),
    "teach": ("teach_request", {"kind": "contact", "object": "builtin_mug", "contact": {"center": [0, 0, 0.08], "radius": 0.045}, "approach": [0, 0, -1]}),
    "demos": ("command_request", {}),
    "demos/demo-builtin_mug": ("command_request", {}),
    "jobs/submit": ("job_submit", {"object": "builtin_mug", "demo": "demo-builtin_mug", "job": "fz", "options": {"speed": 0.5}}),
    "jobs/fz": ("command_request", {}),
    "jobs/fz/cancel": ("job_cancel", {"reason": "r"}),
    "jobs/fz/result": ("command_request", {}),
    "health": ("command_request", {}),
    "control": ("control_request", {"mode": "local", "reason": "r"}),
    "pendant/heartbeat": ("command_request", {}),
}

JUNK_VALUES = [None, True, -1, 0, 1e308, -1e308, 10**30, 0.5, "", "x" * 600, "a/b", "*", [], [1, 2],
               [[0, 0]] * 21, {}, {"a": 1}, [None] * 3, "NaN"]


def _mutate(valid, rng):
    """A structural mutation of ``valid`` (may by chance still be valid: filtered later)."""
    obj = copy.deepcopy(valid)
    op = rng.randrange(6)
    if op == 0 or not isinstance(obj, dict) or not obj:
        return rng.choice(JUNK_VALUES)
    k = rng.choice(list(obj))
    if op == 1:
        obj[k] = rng.choice(JUNK_VALUES)
    elif op == 2:
        obj[f"extra{rng.randrange(100)}"] = 1
    elif op == 3:
        del obj[k]
    elif op == 4:
        obj[k] = _mutate(obj[k], rng) if isinstance(obj[k], dict) else [obj[k]]
    else:
        obj = [obj]
    return obj


def _must_refuse(schemas, schema: str, p: bytes) -> bool:
    """Whether the service must refuse ``p`` on a key of ``schema`` (not JSON the schema accepts)."""
    try:
        return not schemas.is_valid(schema, parse_json(p, 1 << 20))
    except Exception:
        return True


def _payloads(schema: str, valid, rng, n: int) -> list[bytes]:
    schemas = default_schemas()
    out: list[bytes] = []
    # the filter's answer per distinct payload: the same payloads come again (about 53 000 of the
    # 170 000 are distinct), and each answer is a pure function of the payload
    refused: dict[bytes, bool] = {}
    text = json.dumps(valid).encode()
    while len(out) < n:
        kind = rng.randrange(7)
        if kind == 0:
            p = rng.randbytes(rng.randrange(1, 40))  # raw bytes
        elif kind == 1:
            p = text[: rng.randrange(1, max(2, len(text)))]  # truncated JSON
        elif kind == 2:
            p = text.replace(b"0", b"NaN", 1).replace(b"\"r\"", b"Infinity")  # non-finite tokens
        elif kind == 3:
            p = b"[" * rng.randrange(300, 5000)  # deep nesting
        elif kind == 4:
            p = b"\xff\xfe" + text  # invalid UTF-8
        else:
            p = json.dumps(_mutate(valid, rng)).encode()
        must = refused.get(p)
        if must is None:
            must = refused[p] = _must_refuse(schemas, schema, p)
        if must:  # keep only payloads the service must refuse
            out.append(p)
    return out


@pytest.fixture
def cell(tmp_path):
    svc = start_service(make_config(tmp_path))
    c = connect(svc)
    yield svc, c
    c.close()
    svc.close()


def test_fuzz_every_query_key(cell):
    svc, c = cell
    rng = random.Random(0)
    q0 = svc.stages.robot.joints()
    demos0 = svc.store.list_demos()
    replies = {k: [0, 0, 0] for k in TARGETS}  # ok, err, queries with != 1 reply
    corpus = {key: _payloads(schema, valid, rng, PER_KEY) for key, (schema, valid) in TARGETS.items()}
    total = PER_KEY * len(TARGETS)
    t0 = time.perf_counter()
    for key, payloads in corpus.items():
        querier = c.session.declare_querier(f"cell/cell1/{key}", timeout=10.0)
        for i in range(0, len(payloads), IN_FLIGHT):  # a window of queries in flight, then their replies
            pending = [querier.get(payload=p) for p in payloads[i:i + IN_FLIGHT]]
            for h in pending:
                got = list(h)
                replies[key][2] += len(got) != 1
                for r in got:
                    replies[key][0 if r.ok is not None else 1] += 1
        querier.undeclare()
    elapsed = time.perf_counter() - t0
    for key, (ok, err, not_one) in replies.items():
        assert not_one == 0, f"{key}: {not_one} queries did not get exactly one reply"
        assert ok == 0, f"{key}: {ok} malformed payloads were accepted"
        assert err == PER_KEY, f"{key}: {err} error replies for {PER_KEY} queries"
    # alive, idle, nothing queued/taught/moved
    st = c.state()
    assert st["state"] == "idle" and st["job"] is None
    assert svc.store.queued_jobs() == [] and svc.store.list_demos() == demos0
    assert np.array_equal(svc.stages.robot.joints(), q0) and svc.stages.robot.model.commands == []
    print(f"fuzz: {total} malformed queries in {elapsed:.1f} s ({total / elapsed:.0f}/s)")


def test_fuzz_request_proofs(tmp_path):
    """With auth on: malformed, truncated, mutated and re-signed-wrong request proofs on a
    command key each get exactly one auth_* error reply; nothing changes."""
    from cell.service.auth import RequestSigner
    from cell.service.zconf import write_credentials

    pw = write_credentials(tmp_path / "creds", ["mes", "pendant", "viewer"])
    svc = start_service(make_config(tmp_path, enabled=True,
                                    dictionary_file=str(tmp_path / "creds" / "credentials.txt")))
    try:
        c = connect(svc, "mes", pw["mes"])
        rng = random.Random(1)
        key = "cell/cell1/cmd/hold"
        good = json.loads(RequestSigner("mes", pw["mes"]).attachment(key, None))
        proofs: list[bytes] = []
        n = max(200, PER_KEY // 10)
        while len(proofs) < n:
            kind = rng.randrange(5)
            if kind == 0:
                p = rng.randbytes(rng.randrange(0, 300))
            elif kind == 1:
                t = json.dumps(good).encode()
                p = t[: rng.randrange(0, len(t))]
            elif kind == 2:
                p = json.dumps(_mutate(good, rng)).encode()
            elif kind == 3:  # a well-formed proof by the wrong key, user or field type
                f = dict(good, nonce=f"{rng.getrandbits(128):032x}")
                f[rng.choice(["sig", "user", "ts_ms", "operator"])] = rng.choice(
                    ["0" * 64, "viewer", str(f["ts_ms"]), 1.5, "pendant", None])
                p = json.dumps(f).encode()
            else:
                p = b"x" * rng.randrange(1025, 5000)
            proofs.append(p)
        codes: dict[str, int] = {}
        not_one = 0
        querier = c.session.declare_querier(key, timeout=10.0)
        for i in range(0, len(proofs), 32):
            pending = [querier.get(attachment=p) if p else querier.get() for p in proofs[i:i + 32]]
            for h in pending:
                got = list(h)
                not_one += len(got) != 1
                for r in got:
                    assert r.ok is None, "a malformed proof was accepted"
                    code = json.loads(r.err.payload.to_bytes())["error"]
                    codes[code] = codes.get(code, 0) + 1
        querier.undeclare()
        assert not_one == 0
        assert set(codes) <= {"auth_required", "auth_invalid", "auth_stale", "auth_replayed"}, codes
        assert sum(codes.values()) == n
        assert c.state()["state"] == "idle" and svc.executor.sm.held is False
        c.close()
    finally:
        svc.close()
