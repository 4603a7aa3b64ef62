"""Pendant server against a real service (simulated cell, real Zenoh on loopback, real SQLite):
the page's HTTP API, its refusals of bad input, double-submission guards, the camera and model
keys on the bus, and `cell serve --pendant-port`."""

from __future__ import annotations

import base64
import json
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from cell.builtin import MUG

# a point on the mug's outer wall a quarter turn from the handle (+x), at 60 % of its height (where
# the built-in hand demonstration pinches it); its surface normal there is +y. (Straight from the
# robot's side, -x, the pre-grasp pose is out of the arm's reach.)
SIDE = [0.0, MUG["radius"], 0.6 * MUG["height"]]

from cell.service.client import CellClient
from pendant_helpers import OPERATORS, Operator, count_rows, http, running_cell
from cell.config import CELL_YAML
from cell.configs import load_all


@pytest.fixture()
def cell(tmp_path):
    with running_cell(tmp_path) as c:
        yield c


@pytest.fixture()
def op(cell):
    """Operator alice, logged in (cookie, Origin and CSRF token as the page sends them)."""
    return Operator(cell[1].url, "alice", OPERATORS["alice"])


def _builtin_demo(op, oid: str) -> str:
    """The stored demonstration the cell inserted for its part at start-up."""
    st, demos = op.req("api/demos")
    ids = [d["id"] for d in demos if d["object"] == oid]
    assert st == 200 and len(ids) == 1, demos
    return ids[0]


def test_page_assets_and_plotly_come_from_the_installed_package(cell, op):
    """The page, our JS/CSS and plotly.min.js (from the plotly wheel) (read from the installed plotly wheel) are served."""
    _, srv = cell
    st, html = op.req("")
    assert st == 200 and b'data-testid="view3d"' in html and b"/vendor/plotly.min.js" in html
    for key in (b'"state"', b'"demo-select"', b'"run"', b'"stop"', b'"abort"', b'"reset"', b'"progress"', b'"message"'):
        assert b"data-testid=" + key in html
    st, js = op.req("vendor/plotly.min.js")
    from cell.pendant.server import plotly_js_path

    assert st == 200 and b"plotly.js v" in js[:200] and js == plotly_js_path().read_bytes()
    assert "site-packages" in str(plotly_js_path())
    st, own = op.req("static/pendant.js")
    assert st == 200 and len(own) < 100_000
    assert op.req("static/../server.py")[0] == 404


def test_camera_and_model_keys_answer_once_on_the_bus(cell, op):
    """camera/image (a decodable PNG), camera/hand (21 landmarks, localised), objects/<id>/model:
    each query gets exactly one reply, like every other key of the API."""
    import cv2

    from cell.transforms import invert_transform, transform_points

    svc, srv = cell
    oid = svc.cfg.sim.object  # the part the simulated cell presents (config/cell.yaml)
    assert oid == "builtin_mug"  # the geometry checks below are the mug's (cell/builtin.py MUG)
    with CellClient(svc.endpoint, svc.cfg.cell_id) as c:
        c.wait_alive()
        for key in ("camera/image", "camera/hand", "objects", f"objects/{oid}/model"):
            assert len(c.query_raw(key)) == 1, key
        assert c.query("objects") == [{"id": oid, "in_view": True}]
        model = c.query(f"objects/{oid}/model")
        # the cell's own model: the mug's outer wall, height, and the handle on +x
        lo, hi = np.asarray(model["bounds"])
        assert hi[2] == pytest.approx(MUG["height"], abs=1e-4) and lo[2] == pytest.approx(0, abs=1e-4)
        assert -lo[0] == pytest.approx(MUG["radius"], abs=1e-3)
        assert hi[0] == pytest.approx(MUG["radius"] + MUG["handle"][0] - 0.002, abs=1e-3)
        assert lo[1] == pytest.approx(-MUG["radius"], abs=1e-3) and hi[1] == pytest.approx(MUG["radius"], abs=1e-3)
        img = c.query("camera/image")
        assert img["source"] == "camera" and img["object"] == oid
        pic = cv2.imdecode(np.frombuffer(base64.b64decode(img["png_base64"]), np.uint8), cv2.IMREAD_COLOR)
        assert pic.shape == (img["height"], img["width"], 3)
        # the sim camera's picture: the part (reddish albedo) where the mug model, at the cell's
        # true pose, projects through the reply's intrinsics and camera2base
        k = img["intrinsics"]
        assert (k["width"], k["height"]) == (img["width"], img["height"])
        o2c = invert_transform(np.asarray(img["camera2base"]).reshape(4, 4)) @ svc.stages.scene.object2base
        pc = transform_points(o2c, np.asarray(model["points"]))
        uv = np.column_stack([k["fx"] * pc[:, 0] / pc[:, 2] + k["cx"], k["fy"] * pc[:, 1] / pc[:, 2] + k["cy"]])
        red = (pic[:, :, 2] > 2 * pic[:, :, 1].astype(int)) & (pic[:, :, 2] > 60)
        assert red.sum() > 2000
        vv, uu = np.nonzero(red)
        assert uu.min() >= uv[:, 0].min() - 4 and uu.max() <= uv[:, 0].max() + 4
        assert vv.min() >= uv[:, 1].min() - 4 and vv.max() <= uv[:, 1].max() + 4
        assert np.hypot(uu.mean() - uv[:, 0].mean(), vv.mean() - uv[:, 1].mean()) < 15
        hand = c.query("camera/hand", {"grasp": "top"})
        lm_obj = np.asarray(hand["landmarks_object"])
        assert lm_obj.shape == (21, 3) and hand["fit_rmse"] < 0.005
        # thumb and index tips on the mug's outer wall at either side (-y, +y) of its axis, 2 cm
        # below its rim, as demonstrated (the handle fixes the yaw for localisation)
        top = MUG["height"] - 0.02
        assert lm_obj[4] == pytest.approx([0, -MUG["radius"], top], abs=0.006)
        assert lm_obj[8] == pytest.approx([0, MUG["radius"], top], abs=0.006)
        assert abs(np.linalg.norm(lm_obj[4] - lm_obj[8]) - 2 * MUG["radius"]) < 0.006
        assert lm_obj[0, 2] > MUG["height"]  # the wrist above the rim
        px = np.asarray(hand["landmarks_px"])
        assert px.shape == (21, 2) and hand["image_size"] == [img["width"], img["height"]]
        assert ((px >= 0) & (px < [img["width"], img["height"]])).all()  # the hand is in the picture
        ok, err = c.query_raw("camera/hand", json.dumps({"grasp": "sideways"}))[0]
        assert not ok and err["error"] == "invalid_payload"
        ok, err = c.query_raw("objects/sim_soup_can/model")[0]  # the old stand-in's part is gone
        assert not ok and err["error"] == "unknown_object"
    st, png = op.req("api/camera.png")
    assert st == 200 and png[:8] == b"\x89PNG\r\n\x1a\n"


def test_bad_input_gets_a_plain_message_and_changes_nothing(cell, op):
    """Empty selection, an approach along the surface, malformed bodies, an unknown draft, a
    command not allowed now: a clear message, no demo stored, no job."""
    svc, srv = cell
    demos0, jobs0 = count_rows(svc, "demos"), count_rows(svc, "jobs")
    st, r = op.req("api/run", {"demo": "", "job": "pendant-x1"})
    assert st == 400 and r["error"] == "nothing_selected" and "No demonstration is selected" in r["message"]
    oid = svc.cfg.sim.object
    # a point on the mug's side, approached from above: parallel to the surface there
    st, r = op.req("api/teach/contact", {"object": oid, "center": SIDE, "radius": 0.02,
                                                 "approach": "from_above"})
    assert st == 400 and r["error"] == "approach_parallel_to_surface"
    assert "runs along the surface" in r["message"]
    # pointing away from the surface (outwards, along the wall's normal)
    st, r = op.req("api/teach/contact", {"object": oid, "center": SIDE, "radius": 0.02,
                                                 "approach": [0, 1, 0]})
    assert st == 400 and "points away from the surface" in r["message"]
    st, r = op.req("api/teach/contact", {"object": oid, "center": None,
                                                 "radius": 0.02, "approach": "against_surface"})
    assert st == 400 and r["error"] == "nothing_selected" and "No contact point" in r["message"]
    st, r = op.req("api/teach/contact", {"object": oid, "center": [0.2, 0, 0],
                                                 "radius": 0.02, "approach": [-1, 0, 0]})
    assert st == 400 and "off the object's surface" in r["message"]
    # the mug is open: its axis at the rim's height is 35 mm from any surface
    st, r = op.req("api/teach/contact", {"object": oid, "center": [0, 0, MUG["height"]],
                                                 "radius": 0.02, "approach": "from_above"})
    assert st == 400 and "off the object's surface" in r["message"]
    st, r = op.req("api/teach/contact", {"object": "", "center": SIDE})
    assert st == 400 and r["error"] == "nothing_selected"
    st, r = op.req("api/teach/accept", {"draft": "draft-nope"})
    assert st == 400 and r["error"] == "unknown_draft"
    st, r = op.req("api/run", "{not json")
    assert st == 400 and r["error"] == "bad_request"
    st, r = op.req("api/cmd/reset", {})
    assert st == 409 and r["message"] == "Reset is not possible now: the cell is idle."
    st, r = op.req("api/cmd/launch", {})
    assert st == 400
    assert (count_rows(svc, "demos"), count_rows(svc, "jobs")) == (demos0, jobs0)
    assert op.req("api/state")[1]["state"] == "idle"


def test_preview_stores_nothing_until_accept_then_one_demo(cell, op):
    """Hand and contact previews run the grasp core (contact region, hand plane, LfD-ISF grasp);
    redo drops a preview; accept stores exactly one demo under the chosen name."""
    svc, srv = cell
    demos0 = count_rows(svc, "demos")
    oid = svc.cfg.sim.object
    st, hand = op.req("api/teach/hand", {"object": oid, "grasp": "top"})
    assert st == 200, hand
    sc = hand["scene"]
    assert len(sc["contact"]) > 50 and len(sc["hand_plane"]) == 4 and sc["grasp"]["segments"]
    assert sc["approach"]["direction"][2] < -0.7  # from above, as the hand came in
    # the hand opened across the mug's outer diameter
    assert sc["summary"]["aperture_mm"] == pytest.approx(2e3 * MUG["radius"], abs=6)
    assert len(hand["hand_px"]) == 21
    assert op.req("api/teach/redo", {"draft": hand["draft"]})[0] == 200
    assert op.req("api/teach/accept", {"draft": hand["draft"]})[1]["error"] == "unknown_draft"
    st, side = op.req("api/teach/contact", {"object": oid, "center": SIDE,
                                                    "radius": 0.02, "approach": "against_surface"})
    assert st == 200, side
    # against the wall at the point: -y (the wall's outward normal there is +y), within the
    # error of the cell model's estimated normals (14 deg here, tilted in z)
    assert np.dot(side["request"]["approach"], [0, -1, 0]) > np.cos(np.radians(20))
    # snapped to the nearest of the served model samples (3000 over the mug: ~5 mm apart)
    assert side["request"]["contact"]["center"] == pytest.approx(SIDE, abs=0.005)
    assert side["scene"]["grasp"]["segments"], side["scene"]["grasp"]
    assert count_rows(svc, "demos") == demos0
    st, bad = op.req("api/teach/accept", {"draft": side["draft"], "name": "no spaces allowed"})
    assert st == 400 and count_rows(svc, "demos") == demos0
    st, acc = op.req("api/teach/accept", {"draft": side["draft"], "name": "pendant-side"})
    assert st == 200 and acc["demo"] == "pendant-side", acc
    assert count_rows(svc, "demos") == demos0 + 1
    assert any(d["id"] == "pendant-side" for d in op.req("api/demos")[1])
    st, d = op.req("api/demos/pendant-side")
    assert st == 200 and d["scene"]["contact"] and np.dot(d["demo"]["skill"]["approach"], [0, -1, 0]) > np.cos(np.radians(20))


def test_run_is_never_started_twice(cell, op):
    """The same client job id twice (a double click that got through) -> one job, the second
    answered as a duplicate; a new id while that job runs is refused; the result arrives."""
    svc, srv = cell
    oid = svc.cfg.sim.object
    body = {"demo": _builtin_demo(op, oid), "object": oid, "job": "pendant-dbl1"}
    st1, r1 = op.req("api/run", body)
    st2, r2 = op.req("api/run", body)
    assert st1 == 200 and r1["duplicate"] is False, r1
    assert st2 == 200 and r2["duplicate"] is True and "not started again" in r2["notice"]
    st3, r3 = op.req("api/run", {**body, "job": "pendant-dbl2"})
    if st3 == 200:  # the first job may have finished already on a fast sim clock
        assert op.req("api/jobs/pendant-dbl1")[1]["status"]["status"] in ("succeeded",)
    else:
        assert st3 == 409 and r3["error"] == "job_already_running"
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        st, j = op.req("api/jobs/pendant-dbl1")
        if j["status"]["status"] not in ("queued", "running"):
            break
        time.sleep(0.1)
    assert j["status"]["status"] == "succeeded" and j["grasp"]["segments"]
    assert count_rows(svc, "jobs") == (2 if st3 == 200 else 1)


def test_events_stream_state_progress_and_result(cell, op):
    """/api/events: the current state at once, then progress and the result of a job."""
    svc, srv = cell
    resp = op.open("api/events")
    assert resp.headers["Content-Type"].split(";")[0] == "text/event-stream"

    def next_event():
        name = data = None
        while True:
            line = resp.readline().decode().rstrip("\n")
            if line.startswith("event: "):
                name = line[7:]
            elif line.startswith("data: "):
                data = json.loads(line[6:])
            elif line == "" and name:
                return name, data

    name, first = next_event()
    assert name == "state" and first["state"] == "idle"
    oid = svc.cfg.sim.object
    op.req("api/run", {"demo": _builtin_demo(op, oid), "object": oid, "job": "pendant-sse"})
    seen, pct = set(), []
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        name, data = next_event()
        seen.add(name)
        if name == "progress" and data["job"] == "pendant-sse":
            pct.append(data["percent"])
        if name == "result" and data["job"] == "pendant-sse":
            assert data["status"] == "succeeded" and "succeeded" in data["plain"]
            break
    resp.close()
    assert {"state", "progress", "result"} <= seen
    assert pct and pct == sorted(pct)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_cell_serve_starts_the_pendant(tmp_path):
    """`cell pendant-user add` then `cell serve --sim --pendant-port P`, with a cell.yaml in a fresh
    directory naming its own pendant.yaml, whose relative `login.users_file` resolves there (paths
    are relative to the file naming them): the page needs a login, the operator added by the CLI
    logs in and reads the state, on loopback."""
    import os

    import yaml

    repo = Path(__file__).resolve().parents[1]
    env = {**os.environ, "PYTHONPATH": str(repo)}
    pendant_yaml, cell_yaml = tmp_path / "pendant.yaml", tmp_path / "cell.yaml"
    pendant_yaml.write_text(yaml.safe_dump({"extends": str(CELL_YAML.parent / "pendant.yaml"),
                                            "login": {"users_file": "pendant-users"}}))
    cell_yaml.write_text(yaml.safe_dump({"extends": str(CELL_YAML), "files": {"pendant": "pendant.yaml"}}))
    add = subprocess.run([sys.executable, "-m", "cell.cli", "pendant-user", "add", "carol", "--password-stdin",
                          "--config", str(pendant_yaml)],
                         input="carol-pass-3\n", capture_output=True, text=True, cwd=tmp_path, env=env, timeout=60)
    assert add.returncode == 0, add.stderr
    users_file = Path(load_all(cell_yaml).pendant.login.users_file)
    assert users_file == tmp_path / "pendant-users"
    assert users_file.is_file() and f"'carol' added in" in add.stdout
    zport, hport = _free_port(), _free_port()
    proc = subprocess.Popen([sys.executable, "-m", "cell.cli", "serve", "--sim", "--config", str(cell_yaml),
                             "--listen", f"tcp/127.0.0.1:{zport}",
                             "--db", str(tmp_path / "cell.db"), "--pendant-port", str(hport)],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=tmp_path, env=env)
    url = f"http://127.0.0.1:{hport}/"
    try:
        deadline = time.monotonic() + 60
        st = None
        while time.monotonic() < deadline and proc.poll() is None:
            try:
                st, refused = http(url + "api/state", timeout=2)
                break
            except OSError:
                time.sleep(0.2)
        assert st == 401 and refused["error"] == "login_required"
        carol = Operator(url)
        assert carol.login("carol", "wrong-password")[0] == 401
        assert carol.login("carol", "carol-pass-3")[0] == 200
        st, state = carol.req("api/state")
        assert st == 200 and state["state"] == "stopped"  # every boot: stopped (issue 12)
        assert state["detail"]["reason"] == "restarted"
        assert b"data-testid" in carol.req("")[1]
    finally:
        proc.terminate()
        out = proc.communicate(timeout=20)[0]
    assert f"pendant: {url}" in out, out
    assert proc.returncode == 0, out


def test_plain_result_says_when_the_grasp_left_the_taught_region():
    """The operator's result line: width, and the region fallback with its distance (the job
    result's ``grasp.region_fallback`` / ``off_region_m``); failures keep their error."""
    from cell.pendant.server import plain_result

    on = plain_result({"job": "j1", "status": "succeeded",
                       "grasp": {"width": 0.0523, "region_fallback": False, "off_region_m": 0.001}})
    assert on == "Job j1 succeeded: grasp executed, width 52.3 mm."
    off = plain_result({"job": "j2", "status": "succeeded",
                        "grasp": {"width": 0.0523, "region_fallback": True, "off_region_m": 0.0251}})
    assert "picked 25 mm off the taught contact region" in off and "Re-teach" in off
    failed = plain_result({"job": "j3", "status": "failed", "error": "collision_unresolved", "message": "x"})
    assert failed.startswith("Job j3 failed: ") and "off the taught" not in failed


def test_plain_result_says_whether_the_part_was_held():
    """The physics arm's ``held`` block in the operator's words; ``part_dropped`` and
    ``arm_path_collision`` say what to do next."""
    from cell.pendant.server import plain_message, plain_result

    ok = plain_result({"job": "j1", "status": "succeeded", "grasp": {"width": 0.05},
                       "held": {"held": True, "within_slip_limits": True, "slip_mm": 0.64, "slip_deg": 0.4}})
    assert ok.endswith("The part stayed in the gripper through the turn (slip 0.6 mm, 0.4°).")
    dropped = plain_result({"job": "j2", "status": "failed", "error": "part_dropped",
                            "message": "the part was not held through the post-grasp rotation: on the table"})
    assert "did not keep hold of the part" in dropped and "on the table" in dropped
    assert "Nothing moved" in plain_message("arm_path_collision", "branch 0 rotation +x: link_5/table")
