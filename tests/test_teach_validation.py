"""Issue 12 defect 8: demonstrations that cannot be planned are refused at teach time by name
and nothing is stored; the payload's container cap ignores brackets inside strings.

Through the real service (CellService, real SQLite file, Zenoh on loopback)."""

import json
import sqlite3

import numpy as np
import pytest

from cell.errors import ClosingAxisParallel, DirectionNotFinite
from cell.service.errors import InvalidPayload, RemoteError
from cell.service.schemas import MAX_CONTAINERS, count_containers, parse_json
from service_helpers import connect, make_config, start_service

RIM = {"center": [0.0, 0.0, 0.08], "radius": 0.045}  # a region on the built-in mug's rim


@pytest.fixture(scope="module")
def cell(tmp_path_factory):
    svc = start_service(make_config(tmp_path_factory.mktemp("teach")))
    client = connect(svc)
    yield svc, client
    client.close()
    svc.close()


def stored_demo_ids(svc) -> set[str]:
    """Demo ids as the SQLite file holds them (a second connection, not the service's cache)."""
    with sqlite3.connect(svc.db_path) as db:
        return {r[0] for r in db.execute("SELECT id FROM demos")}


def refused(c, svc, demo: dict) -> RemoteError:
    before = stored_demo_ids(svc)
    with pytest.raises(RemoteError) as e:
        c.teach(demo)
    assert stored_demo_ids(svc) == before, "a refused demonstration was stored"
    assert c.state()["state"] == "idle"
    return e.value


def contact(demo_id: str, **fields) -> dict:
    return {"kind": "contact", "object": "builtin_mug", "id": demo_id, "contact": RIM,
            "approach": [0, 0, -1], **fields}


def test_overflowing_approach_is_refused_by_name(cell):
    svc, c = cell
    e = refused(c, svc, contact("huge", approach=[1e308, 1e308, 1e308]))
    assert e.code == DirectionNotFinite.code == "direction_not_finite"
    e = refused(c, svc, contact("huge-neg", approach=[-1e308, 0.0, 1e308]))
    assert e.code == "direction_not_finite"
    e = refused(c, svc, contact("huge-one", approach=[0.0, 0.0, -1e300]))  # |v|^2 overflows
    assert e.code == "direction_not_finite"
    # a large direction whose norm is representable is just a direction
    r = c.teach(contact("large-ok", approach=[0.0, 0.0, -1e150], closing_axis=[0, 1, 0]))
    assert r["skill"]["approach"] == [0.0, 0.0, -1.0] and "large-ok" in stored_demo_ids(svc)


def test_overflowing_closing_axis_is_refused(cell):
    svc, c = cell
    e = refused(c, svc, contact("huge-axis", closing_axis=[1e308, -1e308, 0.0]))
    assert e.code == "direction_not_finite"


@pytest.mark.parametrize("axis", [[0, 0, 1], [0, 0, -1], [0, 0, -5.0],
                                  [np.sin(np.radians(0.5)), 0, -np.cos(np.radians(0.5))]])
def test_closing_axis_parallel_to_the_approach_is_refused(cell, axis):
    svc, c = cell
    e = refused(c, svc, contact("parallel", closing_axis=list(map(float, axis))))
    assert e.code == ClosingAxisParallel.code == "closing_axis_parallel"


def test_closing_axis_a_few_degrees_off_the_approach_is_accepted(cell):
    """The refusal is about a degenerate frame, not a blanket rule: 10 deg off is taught and
    the stored closing axis is the given one, normalised."""
    svc, c = cell
    a = np.radians(10.0)
    axis = [float(np.sin(a)), 0.0, float(-np.cos(a))]
    r = c.teach(contact("ten-deg", closing_axis=axis))
    np.testing.assert_allclose(r["skill"]["closing_axis"], axis, atol=1e-12)
    assert "ten-deg" in stored_demo_ids(svc)


def test_hand_landmarks_whose_spread_overflows_are_refused(cell):
    svc, c = cell
    lm = [[0.0, 0.0, 0.5]] * 20 + [[1e308, -1e308, 1e308]]
    e = refused(c, svc, {"kind": "hand", "object": "builtin_mug", "id": "huge-hand",
                         "landmarks": lm, "handedness": "left"})
    assert e.code == "landmarks_out_of_range"


# --- the payload's container cap ------------------------------------------------------------

def test_brackets_inside_strings_are_text():
    assert count_containers(json.dumps({"reason": "[" * 300}).encode()) == 1
    # escaped quotes do not end the string early
    tricky = json.dumps({"reason": 'a \\" [[[' + "{" * 400 + '" still text'}).encode()
    assert count_containers(tricky) == 1
    assert parse_json(tricky, 1 << 20)["reason"].endswith("still text")
    # structure is still counted, strings or not
    nested = ("[" * 300 + '"x"' + "]" * 300).encode()
    assert count_containers(nested) == 300
    many = json.dumps([{"k": "[[["} for _ in range(MAX_CONTAINERS)]).encode()
    assert count_containers(many) == MAX_CONTAINERS + 1


def test_deep_structure_refused_string_brackets_accepted_over_the_bus(cell):
    """A command whose `reason` holds 300 `[` is executed; a 300-deep payload is refused
    with invalid_payload, as is one with 300 objects whose strings are full of brackets."""
    svc, c = cell
    r = c.command("stop", reason="[" * 300)
    assert r["ok"] and r["state"] in ("stopped", "stopping")
    c.command("reset")
    deep = "[" * 300 + "]" * 300
    ok, body = c.query_raw("teach", deep)[0]
    assert not ok and body["error"] == "invalid_payload"
    with pytest.raises(InvalidPayload):
        parse_json(deep.encode(), 1 << 20)
    wide = json.dumps({"kind": "contact", "pad": [{"r": "[" * 10} for _ in range(300)]})
    ok, body = c.query_raw("teach", wide)[0]
    assert not ok and body["error"] == "invalid_payload"
    assert "arrays/objects" in body["message"]
    assert c.state()["state"] == "idle"
