"""The pendant's preview is the cell's own plan (cell/<id>/preview over the bus, real Zenoh on
loopback, real service on the simulated cell): for the same demonstration and pose it gives the
gripper2object the executed job used, moves nothing and stores nothing; the key is validated,
access-controlled and authenticated like the other command keys."""

from __future__ import annotations

import numpy as np
import pytest

from cell.builtin import MUG
from cell.service.errors import RemoteError
from cell.service.zconf import key_class, write_credentials
from pendant_helpers import OPERATORS, Operator, running_cell
from service_helpers import connect, make_config, start_service

SIDE = [0.0, MUG["radius"], 0.6 * MUG["height"]]  # the mug's outer wall, a quarter turn from the handle


def _g2o(grasp: dict) -> np.ndarray:
    return np.asarray(grasp["gripper2object"], float).reshape(4, 4)


@pytest.fixture()
def cell(tmp_path):
    with running_cell(tmp_path) as c:
        yield c


def test_pendant_preview_is_the_executed_plan(cell):
    """Teach on the pendant (contact region on the mug's side), accept, run: the job's
    gripper2object equals the pendant's preview; the bus preview at the job's own localised
    pose gives it again, to the last bit of the JSON."""
    svc, srv = cell
    op = Operator(srv.url, "alice", OPERATORS["alice"])
    setpoints0 = svc.stages.robot_health()["setpoints"]
    demos0 = len(svc.executor.store.list_demos())
    st, rep = op.req("api/teach/contact", {"object": "builtin_mug", "center": SIDE, "radius": 0.015,
                                           "approach": "against_surface"})
    assert st == 200, rep
    grasp = rep["scene"]["grasp"]
    assert grasp["segments"] and "error" not in grasp, grasp
    preview = _g2o(grasp)
    # the preview moved nothing and stored nothing
    assert svc.stages.robot_health()["setpoints"] == setpoints0
    assert len(svc.executor.store.list_demos()) == demos0
    assert svc.executor.sm.state == "idle"

    st, acc = op.req("api/teach/accept", {"draft": rep["draft"], "name": "side-pinch"})
    assert st == 200, acc
    with connect(svc) as mes:
        res = mes.run_job("builtin_mug", "side-pinch", timeout=180.0)
        assert res["status"] == "succeeded", res
        executed = _g2o(res["grasp"])
        np.testing.assert_allclose(preview, executed, rtol=0, atol=1e-9)
        # the pendant's preview is the bus preview of the stored demo at the pose it was made at
        at_preview = mes.preview("side-pinch", grasp["object2base"])
        np.testing.assert_allclose(_g2o(at_preview["grasp"]), preview, rtol=0, atol=1e-12)
        # the bus preview of the stored demo at the pose the job localised: the same grasp
        o2b = res["stages"]["localise"]["object2base"]
        again = mes.preview("side-pinch", o2b)
        assert again["object"] == "builtin_mug" and again["localise"]["method"] == "given"
        np.testing.assert_allclose(_g2o(again["grasp"]), executed, rtol=0, atol=1e-12)
        assert again["grasp"]["collision_free"] == res["grasp"]["collision_free"]
        np.testing.assert_allclose(again["object2base"], o2b, rtol=0, atol=1e-12)


def test_preview_refuses_bad_input_by_name(tmp_path):
    svc = start_service(make_config(tmp_path))
    try:
        with connect(svc) as mes:
            cases = [({"demo": "no-such-demo"}, "unknown_demo"),
                     ({"demo": "demo-builtin_mug", "object2base": [1.0] * 16}, "invalid_payload"),
                     ({"demo": "demo-builtin_mug", "object2base": [0.0] * 15}, "invalid_payload"),
                     ({"demo": "demo-builtin_mug", "speed": 1}, "invalid_payload"),
                     ({"demo": {"kind": "contact", "object": "builtin_mug",
                                "contact": {"center": [5.0, 5.0, 5.0], "radius": 0.01},
                                "approach": [0.0, 0.0, -1.0]}}, "empty_contact_region")]
            for body, code in cases:
                with pytest.raises(RemoteError) as e:
                    mes.query("preview", body, timeout=60.0)
                assert e.value.code == code, (body, e.value.code, e.value.message)
            assert svc.executor.sm.state == "idle"
    finally:
        svc.close()


def test_preview_is_a_command_key_under_auth_and_acl(tmp_path):
    """With auth on: the viewer's preview is dropped by the ACL (no reply); the pendant
    principal gets the plan."""
    assert key_class("preview") == "command"
    pw = write_credentials(tmp_path / "creds", ["cell", "mes", "pendant", "viewer"])
    cfg = make_config(tmp_path, enabled=True, dictionary_file=str(tmp_path / "creds" / "credentials.txt"))
    svc = start_service(cfg, principal="pendant")
    try:
        with connect(svc, "viewer", pw["viewer"]) as viewer:
            assert viewer.state()["state"] == "idle"
            assert viewer.query_raw("preview", '{"demo": "demo-builtin_mug"}') == []
        with connect(svc, "pendant", pw["pendant"]) as pendant:
            r = pendant.preview("demo-builtin_mug")
            assert r["object"] == "builtin_mug" and len(r["grasp"]["gripper2object"]) == 16
            assert r["localise"]["method"] in ("fast", "global")
    finally:
        svc.close()
