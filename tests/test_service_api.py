"""The Zenoh API on loopback: state, commands, teach, demos, jobs, exactly one reply, schemas."""

import json

import numpy as np
import pytest

from cell.service.errors import RemoteError
from cell.service.schemas import default_schemas
from service_helpers import Recorder, connect, make_config, start_service


@pytest.fixture
def cell(tmp_path):
    svc = start_service(make_config(tmp_path))
    client = connect(svc)
    yield svc, client
    client.close()
    svc.close()


def test_state_query_and_refused_command(cell):
    """state answers with the schema; a command not allowed is refused by name, nothing changes."""
    svc, c = cell
    schemas = default_schemas()
    st = c.state()
    schemas.validate("state", st)
    assert st["state"] == "idle" and st["job"] is None
    with pytest.raises(RemoteError, match="'reset' not allowed in state 'idle'") as e:
        c.command("reset")
    assert e.value.code == "invalid_state"
    r = c.command("start")  # nothing queued: (re-)arms auto-start, no motion (issue 12)
    assert r["state"] == "idle" and r["auto_start"] is True
    with pytest.raises(RemoteError) as e:
        c.query("cmd/launch")
    assert e.value.code == "unknown_command"
    r = c.command("stop")
    schemas.validate("command_reply", r)
    assert r["state"] == "stopped"  # nothing moved: stopping ends at once
    assert c.command("reset")["state"] == "idle"


def test_exactly_one_reply_per_query_including_wildcards(cell):
    """jobs/submit, jobs/<id>, wildcard and unknown keys each get exactly one reply."""
    svc, c = cell
    for key, payload in [("jobs/submit", "{}"), ("jobs/nope", None), ("jobs/*", None), ("**", None),
                         ("cmd/*", None), ("jobs/nope/cancel", None), ("state", None), ("events", None)]:
        replies = c.query_raw(key, payload)
        assert len(replies) == 1, (key, replies)
    ok, body = c.query_raw("jobs/*")[0]
    assert not ok and body["error"] == "invalid_key"
    ok, body = c.query_raw("jobs/submit", "{}")[0]
    assert not ok and body["error"] == "invalid_payload"


def test_submit_progress_result_and_idempotency(cell):
    """A MES submission: accept, non-decreasing progress 0..100, result with grasp and timings;
    re-submitting the same client id is idempotent, a different request under it a conflict."""
    svc, c = cell
    schemas = default_schemas()
    prog, res, states = Recorder(), Recorder(), Recorder()
    c.subscribe("jobs/j-1/progress", prog)
    c.subscribe("jobs/j-1/result", res)
    c.subscribe("state", states)
    acc = c.submit("builtin_mug", "demo-builtin_mug", job="j-1")
    schemas.validate("job_accept", acc)
    assert acc == {"ok": True, "job": "j-1", "status": "queued", "duplicate": False}
    again = c.submit("builtin_mug", "demo-builtin_mug", job="j-1")
    assert again["duplicate"] is True
    with pytest.raises(RemoteError) as e:
        c.submit("builtin_mug", "demo-builtin_mug", job="j-1", options={"speed": 0.5})
    assert e.value.code == "job_conflict"
    result = res.wait_for(lambda r: True)
    schemas.validate("job_result", result)
    assert result["status"] == "succeeded", result
    assert result["grasp"]["width"] < 0.11 and len(result["grasp"]["gripper2base"]) == 16
    for k in ("localise_ms", "plan_ms", "escape_ms", "trajectory_ms", "compute_ms", "total_ms"):
        assert result["timings"][k] > 0
    for k in ("plan", "escape", "trajectory"):  # the job thread's CPU time: within the stage's wall time
        assert 0 < result["timings"][f"{k}_cpu_ms"] <= result["timings"][f"{k}_ms"] + 1.0
    # progress and result are two key expressions: Zenoh orders samples per key expression, not
    # across them, so the last progress sample may arrive just after the result
    prog.wait_for(lambda p: p["percent"] == 100.0, timeout=5.0)
    pct = [p["percent"] for p in prog.items]
    for p in prog.items:
        schemas.validate("job_progress", p)
    assert pct == sorted(pct) and pct[-1] == 100.0
    states.wait_for(lambda s: s["state"] == "idle" and s.get("previous") == "post_rotate")
    seq = [s["state"] for s in states.items]
    assert seq == ["localise", "plan", "escape", "trajectory", "execute", "post_rotate", "idle"]
    for s in states.items:
        schemas.validate("state", s)
    st = c.job("j-1")
    schemas.validate("job_status", st)
    assert st["status"] == "succeeded"
    with pytest.raises(RemoteError) as e:
        c.cancel("j-1")
    assert e.value.code == "job_finished"
    # the grasp is on the object: its centre within 2 cm of the true object position
    g2b = np.array(result["grasp"]["gripper2base"]).reshape(4, 4)
    true_xy = svc.stages.scene.object2base[:2, 3]
    assert np.linalg.norm(g2b[:2, 3] - true_xy) < 0.02


def _rim_pinch_landmarks() -> np.ndarray:
    """A synthetic left hand pinching the mug from above (mug frame): placed so that its hand
    plane (the thumb-index plane the skill is built from) has the approach straight down and the
    closing axis along mug y, the fingertips 15 mm below the rim on either side of the body."""
    from cell.builtin import MUG, synthetic_hand
    from cell.grasp.skill import fit_hand_plane
    from cell.transforms import make_transform, transform_points

    hand = synthetic_hand(2 * MUG["radius"] + 0.012)
    plane2hand = fit_hand_plane(hand, "left").hand2object
    z, y = np.array([0.0, 0.0, -1.0]), np.array([0.0, 1.0, 0.0])
    plane2object = make_transform(np.column_stack([np.cross(y, z), y, z]), np.zeros(3))
    hand2object = plane2object @ np.linalg.inv(plane2hand)
    lm = transform_points(hand2object, hand)
    tips = (lm[4] + lm[8]) / 2
    return lm + (np.array([0.0, 0.0, MUG["height"] - 0.015]) - tips)


def test_teach_demos_and_inline_demo_job(cell):
    """teach (contact and hand landmarks) -> demo id and skill; list and fetch; a job with an
    inline demonstration passes through the teach state first."""
    from cell.grasp.skill import fit_hand_plane

    svc, c = cell
    schemas = default_schemas()
    # a contact region painted around the rim, approached from above
    demo = {"kind": "contact", "object": "builtin_mug", "id": "side-grasp",
            "contact": {"center": [0.0, 0.0, 0.08], "radius": 0.045}, "approach": [0, 0, -1],
            "closing_axis": [0, 1, 0]}
    r = c.teach(demo)
    schemas.validate("teach_reply", r)
    assert r["demo"] == "side-grasp" and r["skill"]["approach"] == [0.0, 0.0, -1.0]
    assert r["skill"]["n_contact"] > 100
    assert c.teach(demo)["demo"] == "side-grasp"  # same demo again: idempotent
    with pytest.raises(RemoteError) as e:
        c.teach({**demo, "approach": [0, 0, 1]})
    assert e.value.code == "demo_exists"
    # hand landmarks in the camera frame (from the true pose of the part): the service localises
    # the part in a frame that shows the hand, and maps the landmarks back into the part frame
    sc = svc.stages.scene
    obj2cam = np.linalg.inv(sc.camera2base) @ sc.object2base
    lm_obj = _rim_pinch_landmarks()
    lm_cam = (obj2cam[:3, :3] @ lm_obj.T).T + obj2cam[:3, 3]
    r = c.teach({"kind": "hand", "object": "builtin_mug", "landmarks": lm_cam.tolist(), "handedness": "left"})
    demonstrated = fit_hand_plane(lm_obj, "left").approach
    angle = np.degrees(np.arccos(np.clip(np.dot(r["skill"]["approach"], demonstrated), -1, 1)))
    assert angle < 1.0, f"taught approach {angle:.2f} deg off the demonstrated one"
    assert np.allclose(r["skill"]["landmarks_object"], lm_obj, atol=0.002)  # localisation error < 2 mm
    assert abs(r["skill"]["aperture"] - np.linalg.norm(lm_obj[4] - lm_obj[8])) < 1e-6
    assert r["skill"]["localisation"]["method"] == "fast"
    demos = c.demos()
    schemas.validate("demo_list", demos)
    assert {d["id"] for d in demos} >= {"demo-builtin_mug", "side-grasp", r["demo"]}
    one = c.demo("side-grasp")
    schemas.validate("demo", one)
    with pytest.raises(RemoteError) as e:
        c.demo("missing")
    assert e.value.code == "unknown_demo"
    states = Recorder()
    c.subscribe("state", states)
    out = c.run_job("builtin_mug", demo, timeout=30)
    assert out["status"] == "succeeded", out
    states.wait_for(lambda s: s["state"] == "idle", timeout=5.0)  # another key than the result
    seq = [s["state"] for s in states.items]
    assert seq[:2] == ["teach", "localise"] and seq[-1] == "idle"
    # the taught hand skill runs too (a pinch across the body from above)
    hand_job = c.run_job("builtin_mug", r["demo"], timeout=30)
    assert hand_job["status"] == "succeeded", hand_job


def test_teach_refuses_bad_demonstrations(cell):
    """Named errors for a region off the part and for a degenerate hand; nothing is stored."""
    svc, c = cell
    with pytest.raises(RemoteError) as e:
        c.teach({"kind": "contact", "object": "builtin_mug", "contact": {"center": [0.3, 0.0, 0.0], "radius": 0.01},
                 "approach": [0, 0, -1]})
    assert e.value.code == "empty_contact_region"
    with pytest.raises(RemoteError) as e:
        c.teach({"kind": "hand", "object": "builtin_mug", "landmarks": [[0.0, 0.0, 0.5]] * 21})
    assert e.value.code == "invalid_demonstration"
    assert {d["id"] for d in c.demos()} == {"demo-builtin_mug"}
    assert c.state()["state"] == "idle"


def test_unknown_object_and_demo_are_refused(cell):
    svc, c = cell
    with pytest.raises(RemoteError) as e:
        c.submit("sim_banana", "demo-builtin_mug")
    assert e.value.code == "unknown_object"
    with pytest.raises(RemoteError) as e:
        c.submit("builtin_mug", "nope")
    assert e.value.code == "unknown_demo"
    ok, body = c.query_raw("jobs/submit", json.dumps({"object": "builtin_mug", "demo": "x", "extra": 1}))[0]
    assert not ok and body["error"] == "invalid_payload" and "extra" in body["message"]


def test_hold_keeps_jobs_queued_and_cancel_queued(cell):
    """hold: submitted jobs stay queued; cancel of a queued job; unhold runs the rest."""
    svc, c = cell
    c.command("hold")
    c.submit("builtin_mug", "demo-builtin_mug", job="q1")
    c.submit("builtin_mug", "demo-builtin_mug", job="q2")
    assert c.job("q1")["status"] == "queued"
    assert c.cancel("q1")["status"] == "cancelled"
    res = Recorder()
    c.subscribe("jobs/q2/result", res)
    c.command("unhold")
    assert res.wait_for(lambda r: True)["status"] == "succeeded"
    assert c.job("q1")["status"] == "cancelled"


def test_health_control_and_heartbeat_keys(cell):
    """The keys added by issue 12 are routed: health (schema health.json), control (payload
    schema control_request.json, bad modes refused by name) and pendant/heartbeat; with auth
    off every caller is recorded as ``anonymous``."""
    svc, c = cell
    schemas = default_schemas()
    h = c.health()
    schemas.validate("health", h)
    assert h["workers"]["executor"]["alive"] is True and h["storage"] == {"ok": True, "error": None}
    for body in ({}, {"mode": "manual"}, {"mode": "local", "extra": 1}):
        with pytest.raises(RemoteError) as e:
            c.query("control", body)
        assert e.value.code == "invalid_payload", body
    r = c.control("local")
    assert r["control"]["mode"] == "local" and r["control"]["owner"] == "anonymous"
    assert c.pendant_heartbeat()["principal"] == "anonymous"
    for key in ("health", "control", "pendant/heartbeat"):
        assert len(c.query_raw(key, "{}")) == 1, key
    c.command("stop")
    c.command("reset")
    ev = [e["payload"] for e in svc.store.events()
          if e["kind"] == "transition" and e["payload"]["trigger"] in ("stop", "reset")][-2:]
    assert [(e["trigger"], e["principal"]) for e in ev] == [("stop", "anonymous"), ("reset", "anonymous")]


def test_query_returns_on_the_reply_without_waiting_for_the_final():
    """``CellClient.query`` returns on the service's one reply; it does not wait for the query's
    final message. A bare queryable that replies and then holds the query open until released:
    ``query`` comes back with the reply long before its timeout (``query_raw``, which collects
    every reply, waits for the final and so for the release)."""
    import threading
    import time

    import zenoh

    from cell.service.app import free_tcp_endpoint
    from cell.service.client import CellClient
    from cell.service.zconf import _base

    endpoint = free_tcp_endpoint()
    conf = _base("peer", False, False)
    conf.insert_json5("listen/endpoints", json.dumps([endpoint]))
    release = threading.Event()

    def held(q):
        with q:
            q.reply(q.key_expr, json.dumps({"state": "idle"}))
            release.wait(10.0)

    with zenoh.open(conf) as s:
        qa = s.declare_queryable("cell/held/**", held, complete=True)
        c = CellClient(endpoint, "held", timeout=8.0, retry_s=5.0)
        try:
            time.sleep(0.5)  # the queryable's declaration reaches the client
            t0 = time.monotonic()
            assert c.query("state") == {"state": "idle"}
            assert not release.is_set() and time.monotonic() - t0 < 4.0
            threading.Timer(1.0, release.set).start()
            t0 = time.monotonic()
            assert c.query_raw("state") == [(True, {"state": "idle"})]
            assert release.is_set() and time.monotonic() - t0 >= 0.9  # query_raw saw the final
        finally:
            release.set()
            c.close()
            qa.undeclare()


def test_client_reply_decoder_gives_json_loads_values():
    """The client's reply decoder (orjson, falling back on Python's JSON) returns what
    ``json.loads`` returns, including the NaN/Infinity the service's ``json.dumps`` may write
    and integers over 64 bits, which orjson alone refuses; undecodable bytes stay a ValueError
    (the client then keeps the text)."""
    from cell.service.client import _loads

    body = {"state": "idle", "queue": [{"job_id": "j-1", "prio": 3}], "x": 0.1 + 0.2, "ok": True,
            "none": None, "unicode": "µm ±", "nested": {"a": [1.5e-300, -0.0, 12345678901234]}}
    for raw in (json.dumps(body).encode(), json.dumps({"margin": float("nan"), "far": float("inf")}).encode(),
                json.dumps({"big": 2**70, "neg": -(2**63) - 1, "u64": 2**64 - 1, "i64": -(2**63)}).encode(),
                b'{"f": 0.1234567890123456789012, "e": 1e400, "s": "1234567890123456789012"}',
                b'{"dup": 1, "dup": 2, "z": -0, "w": 1E2, "lone": "\\ud800"}'):
        got, ref = _loads(raw), json.loads(raw)
        assert json.dumps(got, sort_keys=True) == json.dumps(ref, sort_keys=True)
        assert type(got) is type(ref)
        assert [type(v) for v in got.values()] == [type(v) for v in ref.values()]
    assert _loads(b'{"big": 1180591620717411303424}')["big"] == 2**70
    assert _loads(b"[-9223372036854775809]") == [-(2**63) - 1]
    with pytest.raises(ValueError):
        _loads(b"not json {")
