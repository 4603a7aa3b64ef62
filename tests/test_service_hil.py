"""Hardware-in-the-loop simulation: a MES client on real Zenoh (loopback, no multicast) drives the
service; the execute stage streams through the robot area's stream_motion driver to the J519 UDP
controller simulator with the physics cell as its arm (or the in-process sim robot on the replay
arm); abort stops the arm within 2 cycles."""

import time

import numpy as np
import pytest

from service_helpers import Recorder, connect, make_config, start_service

SEQUENCE = ["localise", "plan", "escape", "trajectory", "execute", "post_rotate", "idle"]


@pytest.fixture(params=["stream_motion", "sim"])
def hil_cell(request, tmp_path):
    # over UDP the physics cell plays the arm behind the controller simulator (as `cell serve
    # --sim` runs); the in-process controller keeps the replay arm
    arm = "physics" if request.param == "stream_motion" else "replay"
    svc = start_service(make_config(tmp_path, time_scale=1.0, robot=request.param, arm=arm))
    mes = connect(svc, None, None)
    yield request.param, svc, mes
    mes.close()
    svc.close()


# "Moving before the abort" is counted in controller cycles, not wall time: on a loaded machine
# the simulator's cycle (the physics arm behind UDP) stretches (17 setpoints in 0.4 s at load
# 8.4), and 0.1 s of wall time held only 3-4 of them although the arm moved at every one.
BEFORE_CYCLES = 12  # ~0.1 s of the controller's 8 ms cycle
WELL_INTO_CYCLES = 50  # ~0.4 s of motion: well into the approach


def _moving_commands_after(backend, svc, t: float) -> tuple[int, int]:
    """(setpoints that still moved the arm after perf_counter time t, moving setpoints among the
    BEFORE_CYCLES setpoints before t)."""
    # both backends run the robot area's controller model (in-process or behind UDP); its command
    # log holds every setpoint the arm received, stamped with perf_counter in real-time mode
    recs = [(c.t, np.array(c.positions[:6])) for c in svc.stages.robot.model.commands]
    steps = [(t1, int(np.abs(q1 - q0).max() > 1e-6)) for (t0, q0), (t1, q1) in zip(recs, recs[1:])]
    moved = sum(step for t1, step in steps if t1 > t)
    before = sum([step for t1, step in steps if t1 <= t][-BEFORE_CYCLES:])
    return moved, before


def test_mes_job_state_sequence(hil_cell):
    """submit -> localise, plan, escape, execute, post_rotate, idle observed on `state`."""
    backend, svc, mes = hil_cell
    states = Recorder()
    mes.subscribe("state", states)
    res = mes.run_job("builtin_mug", "demo-builtin_mug", job="hil-1", timeout=60)
    assert res["status"] == "succeeded", res
    states.wait_for(lambda s: s["state"] == "idle")
    assert [s["state"] for s in states.items] == SEQUENCE
    assert res["stages"]["execute"]["cycles"] > 100
    assert res["stages"]["post_rotate"]["segments"] == ["rotate", "return"]
    model = svc.stages.robot.model
    assert model.stats.commands > 200 and not model.stats.alarms
    assert res["stages"]["execute"]["backend"] == backend
    if backend == "stream_motion":  # the physics arm tracked the streamed setpoints and held the part
        assert res["held"]["within_slip_limits"], res["held"]
        assert svc.stages.robot.servo.cycles >= model.stats.commands - 5


def test_abort_during_execute_stops_within_two_cycles(hil_cell):
    backend, svc, mes = hil_cell
    states = Recorder()
    mes.subscribe("state", states)
    res = Recorder()
    mes.subscribe("jobs/hil-2/result", res)
    model = svc.stages.robot.model
    n0 = len(model.commands)
    mes.submit("builtin_mug", "demo-builtin_mug", job="hil-2")
    states.wait_for(lambda s: s["state"] == "execute", timeout=30)
    deadline = time.monotonic() + 30  # well into the approach motion, in the controller's cycles
    while len(model.commands) < n0 + WELL_INTO_CYCLES and time.monotonic() < deadline:
        time.sleep(0.002)
    t_sent = time.perf_counter()
    reply = mes.command("abort", reason="test")
    assert reply["state"] == "aborted"
    out = res.wait_for(lambda r: True, timeout=10)
    assert out["status"] == "aborted"
    time.sleep(0.1)
    moved, before = _moving_commands_after(backend, svc, t_sent)
    print(f"{backend}: {moved} moving setpoints after the abort, {before} of the {BEFORE_CYCLES} before")
    assert before >= 8, "the arm was not moving when the abort was sent"
    assert moved <= 2, f"{backend}: the arm moved for {moved} cycles after the abort"
    q1 = svc.stages.robot.joints()
    time.sleep(0.1)
    assert np.abs(svc.stages.robot.joints() - q1).max() < 1e-6  # at rest
    assert mes.state()["state"] == "aborted"
    assert mes.job("hil-2")["status"] == "aborted"
    # PackML recovery: reset (clear) -> stopped, reset -> idle; the next job runs
    assert mes.command("reset")["state"] == "stopped"
    assert mes.command("reset")["state"] == "idle"
    assert mes.command("start")["auto_start"] is True  # an abort disarms auto-start (issue 12)
    # the next job plans from wherever the abort left the arm
    assert mes.run_job("builtin_mug", "demo-builtin_mug", timeout=60)["status"] == "succeeded"
