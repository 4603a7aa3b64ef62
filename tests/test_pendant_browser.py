"""The pendant in a real headless Chromium (Debian's chromium + chromium-driver, selenium):
teach -> review -> run against the simulated cell, bad input and a double click on run, with
screenshots under out/pendant/. Skips only when Chromium is absent and CI is unset."""

from __future__ import annotations

import os
import shutil
import time
from pathlib import Path

import pytest

from cell.builtin import MUG
from pendant_helpers import OPERATORS, Operator, count_rows, start_cell

REPO = Path(__file__).resolve().parents[1]
SHOTS = REPO / "out" / "pendant"
CHROMIUM, CHROMEDRIVER = "/usr/bin/chromium", "/usr/bin/chromedriver"
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync",
         "--enable-unsafe-swiftshader",  # software WebGL for plotly's 3-D view without a GPU
         "--window-size=1500,1150"]


def _need_browser():
    missing = [p for p in (CHROMIUM, CHROMEDRIVER) if not (Path(p).exists() or shutil.which(Path(p).name))]
    try:
        import selenium  # noqa: F401
    except ImportError:
        missing.append("selenium")
    if missing:
        if os.environ.get("CI"):
            pytest.fail(f"browser test needs {missing} (tools/setup.sh installs them)")
        pytest.skip(f"{missing} not installed (and CI unset)")


@pytest.fixture()
def browser(tmp_path):
    _need_browser()
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    for f in FLAGS:
        opts.add_argument(f)
    opts.add_argument(f"--user-data-dir={tmp_path / 'chrome-profile'}")
    drv = webdriver.Chrome(service=Service(CHROMEDRIVER), options=opts)
    drv.set_page_load_timeout(30)
    yield drv
    drv.quit()


@pytest.fixture()
def cell(tmp_path):
    svc, srv = start_cell(tmp_path, time_scale=0.3)
    yield svc, srv
    srv.close()
    svc.close()


def test_teach_review_run_in_chromium(browser, cell):
    """A worker's session: see state and camera; empty selection and a parallel approach are
    refused in plain words; capture a hand demo, redo; mark a contact on the model, accept;
    run it with a double click (one job), watch progress to 100 %; abort, reset, reset."""
    from selenium.webdriver.common.action_chains import ActionChains
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import Select, WebDriverWait

    svc, srv = cell
    op = Operator(srv.url, "bob", OPERATORS["bob"])  # the test's own reads, beside the browser
    oid = svc.cfg.sim.object
    assert oid == "builtin_mug"  # the points below are on the mug (cell/builtin.py MUG)
    # on the outer wall a quarter turn from the handle (+x), at 60 % height [mm]: outward normal +y
    side_mm = ", ".join(f"{1000 * v:g}" for v in (0.0, MUG["radius"], 0.6 * MUG["height"]))
    SHOTS.mkdir(parents=True, exist_ok=True)
    d = browser
    wait = WebDriverWait(d, 20, poll_frequency=0.05)

    def tid(name):
        return d.find_element(By.CSS_SELECTOR, f'[data-testid="{name}"]')

    def text_of(name):
        return tid(name).text.strip()

    def shot(name):
        d.save_screenshot(str(SHOTS / f"{name}.png"))

    def always_visible():
        for b in ("stop", "abort", "reset", "state", "message"):
            assert tid(b).is_displayed(), b

    # --- log in: the page sends a stranger to the login form; a wrong password is refused ----
    d.get(srv.url)
    wait.until(lambda _: d.current_url.endswith("/login"))
    tid("login-user").send_keys("alice")
    tid("login-password").send_keys("not-her-password")
    tid("login-submit").click()
    wait.until(lambda _: "wrong password" in text_of("login-message"))
    assert d.current_url.endswith("/login")
    SHOTS.mkdir(parents=True, exist_ok=True)
    d.save_screenshot(str(SHOTS / "00_login_refused.png"))
    tid("login-password").send_keys(OPERATORS["alice"])
    tid("login-submit").click()
    wait.until(lambda _: d.current_url.rstrip("/") == srv.url.rstrip("/"))
    wait.until(lambda _: d.execute_script("return document.body.dataset.ready") == "1")
    assert text_of("operator") == "Operator alice"
    # the session cookie is HttpOnly (invisible to the page's script) and SameSite=Strict
    assert "pendant_session" not in d.execute_script("return document.cookie")
    ck = d.get_cookie("pendant_session")
    assert ck and ck["httpOnly"] is True and ck["sameSite"] == "Strict"
    # a POST from the page without the session's CSRF token is refused
    forged = d.execute_script(
        "return fetch('/api/cmd/hold', {method: 'POST', headers: {'Content-Type': 'application/json'},"
        " body: '{}'}).then(r => r.status)")
    assert forged == 403
    # the control mode from the state payload (not set before anyone takes it); take control
    wait.until(lambda _: text_of("control") != "unknown")
    shown_control = text_of("control")
    tid("take-control").click()
    wait.until(lambda _: text_of("message") != "" and "Ready" not in text_of("message")
               or "Control taken" in text_of("message"))
    print("control shown:", shown_control, "| after take control:", text_of("message"))
    # how the page shows a control field of the state payload: this operator's, or another's
    d.execute_script("showState({state: 'idle', held: false, control: {mode: 'local', owner: 'pendant:alice',"
                     " since: 1700000000}})")
    assert text_of("control").startswith("local · pendant:alice since ")
    assert "mine" in tid("control").get_attribute("class")
    d.execute_script("showState({state: 'idle', held: false, control: {mode: 'remote', owner: 'mes', since: 1700000000}})")
    assert text_of("control").startswith("remote · mes") and "other" in tid("control").get_attribute("class")
    wait.until(lambda _: text_of("state") == "idle")
    wait.until(lambda _: d.execute_script(
        "const i = document.getElementById('camera'); return i.complete && i.naturalWidth > 0"))
    assert d.execute_script("return document.querySelectorAll('#view3d .gl-container canvas, #view3d canvas').length") > 0
    # the object list is the cell's own part, in view; the camera picture is its camera's
    assert Select(tid("object-select")).first_selected_option.get_attribute("value") == oid
    import cv2
    import numpy as np

    png = op.req("api/camera.png")[1]
    h, w = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR).shape[:2]
    assert d.execute_script("const i = document.getElementById('camera'); return [i.naturalWidth, i.naturalHeight]") == [w, h]
    assert d.execute_script("return document.getElementById('camera-overlay').getAttribute('viewBox')") == f"0 0 {w} {h}"
    always_visible()
    shot("01_ready")
    demos0, jobs0 = count_rows(svc, "demos"), count_rows(svc, "jobs")

    # --- bad input: empty selection, then an approach along the surface -------------------
    assert Select(tid("demo-select")).first_selected_option.get_attribute("value") == ""
    tid("run").click()
    wait.until(lambda _: "No demonstration is selected" in text_of("message"))
    assert "error" in tid("message").get_attribute("class")
    tid("contact-point").clear()
    tid("contact-point").send_keys(side_mm)  # on the mug's side
    Select(tid("approach")).select_by_value("from_above")
    tid("preview-contact").click()
    wait.until(lambda _: "runs along the surface" in text_of("message"))
    assert not tid("accept").is_enabled()
    shot("02_refused_parallel_approach")
    assert (count_rows(svc, "demos"), count_rows(svc, "jobs")) == (demos0, jobs0)

    # --- teach from the camera, review, redo ----------------------------------------------
    tid("teach-hand").click()
    wait.until(lambda _: tid("accept").is_enabled())
    assert "Hand demonstration" in text_of("review-summary")
    assert d.execute_script("return document.querySelectorAll('#camera-overlay line').length") == 21
    traces = d.execute_script("return document.getElementById('view3d').data.map(t => t.name)")
    assert {"object", "contact region", "hand plane", "hand", "approach", "grasp"} <= set(traces)
    shot("03_hand_review")
    tid("redo").click()
    wait.until(lambda _: not tid("accept").is_enabled())
    assert count_rows(svc, "demos") == demos0

    # --- mark on the model: plotly's click event on an object point fills the contact point.
    # (Emitted from script: a real mouse-up on the WebGL canvas stalls headless SwiftShader.)
    tid("contact-point").clear()
    ActionChains(d).move_to_element(tid("view3d")).pause(0.2).perform()  # hover works for real
    picked = d.execute_script(
        "const v = document.getElementById('view3d'); const t = v.data[0];"
        "v.emit('plotly_click', {points: [{x: t.x[7], y: t.y[7], z: t.z[7], data: t}]});"
        "return [t.x[7], t.y[7], t.z[7]];")
    wait.until(lambda _: tid("contact-point").get_attribute("value"))
    shown = [float(v) for v in tid("contact-point").get_attribute("value").split(",")]
    assert shown == pytest.approx([1000 * v for v in picked], abs=0.06)
    wait.until(lambda _: "Contact point marked" in text_of("message"))
    # then the grasp we want: on the mug's wall beside the handle, 20 mm region, straight
    # against the wall (-y)
    tid("contact-point").clear()
    tid("contact-point").send_keys(side_mm)
    tid("radius").clear()
    tid("radius").send_keys("20")
    Select(tid("approach")).select_by_value("against_surface")
    tid("preview-contact").click()
    wait.until(lambda _: tid("accept").is_enabled())
    traces = d.execute_script("return document.getElementById('view3d').data.map(t => t.name)")
    assert {"contact region", "approach", "grasp"} <= set(traces)
    shot("04_contact_review")
    approach = d.execute_script("return ui.scene.approach.direction")
    assert -approach[1] > np.cos(np.radians(20)), approach  # model normals: ~14 deg off here
    tid("demo-name").send_keys("pendant-side")
    tid("accept").click()
    wait.until(lambda _: "stored" in text_of("message"))
    assert Select(tid("demo-select")).first_selected_option.get_attribute("value") == "pendant-side"
    assert count_rows(svc, "demos") == demos0 + 1
    shot("05_accepted")

    # --- run with a double click: exactly one job; progress to 100 % -----------------------
    ActionChains(d).double_click(tid("run")).perform()
    seen_states = set()
    t0 = time.monotonic()
    running_shot = False
    while time.monotonic() - t0 < 40:
        # state and the run button read at one instant: a sim job's stages can be short
        st, run_disabled = d.execute_script(
            "return [document.querySelector('[data-testid=state]').textContent.trim(),"
            " document.querySelector('[data-testid=run]').disabled]")
        seen_states.add(st)
        if st in ("teach", "localise", "plan", "escape", "trajectory", "execute", "post_rotate"):
            assert run_disabled, st
            if not running_shot or st == "execute" and running_shot != "execute":
                shot("06_running")  # the first job state seen, replaced by execute if caught
                running_shot = st
            always_visible()
        if "succeeded" in text_of("message"):
            break
        time.sleep(0.05)
    assert "succeeded" in text_of("message"), text_of("message")
    wait.until(lambda _: tid("progress").get_attribute("value") == "100")
    wait.until(lambda _: text_of("state") == "idle")
    assert running_shot and {"localise", "execute"} & seen_states, seen_states
    print("job states seen by the page:", sorted(seen_states))
    assert count_rows(svc, "jobs") == jobs0 + 1
    job = d.execute_script("return ui.job")
    st, status = op.req(f"api/jobs/{job}")
    assert status["status"]["status"] == "succeeded"
    wait.until(lambda _: "executed grasp" in d.find_element(By.ID, "view-caption").text)
    shot("07_done")

    # --- the same click's job id again from the page (the guard bypassed): not started twice
    again = d.execute_script(
        "return fetch('/api/run', {method: 'POST', headers: {'Content-Type': 'application/json', 'X-CSRF-Token': ui.csrf},"
        " body: JSON.stringify({demo: 'pendant-side', object: arguments[1], job: arguments[0]})})"
        ".then(r => r.json())", job, oid)
    assert again["duplicate"] is True
    assert count_rows(svc, "jobs") == jobs0 + 1

    # --- abort is always there; reset twice back to idle; reset in idle refused --------------
    tid("abort").click()
    wait.until(lambda _: text_of("state") == "aborted")
    shot("08_aborted")
    tid("reset").click()
    wait.until(lambda _: text_of("state") == "stopped")
    tid("reset").click()
    wait.until(lambda _: text_of("state") == "idle")
    tid("reset").click()
    wait.until(lambda _: text_of("message") == "Reset is not possible now: the cell is idle.")
    always_visible()

    # --- log out: back to the login form; the stream and the API refuse the old session ------
    tid("logout").click()
    wait.until(lambda _: d.current_url.endswith("/login"))
    assert d.execute_script("return fetch('/api/state').then(r => r.status)") == 401
