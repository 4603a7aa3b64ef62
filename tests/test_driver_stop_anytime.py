"""Issue 12 defect 4: a stop (or any failure) at any point of a J519 stream ends with the Stop
packet on the wire and the driver in a named, non-streaming state.

Every test runs the stream_motion backend over real loopback UDP against the J519 controller
simulator (drivers/robot/j519_sim.py). Stops are placed at an exact command index by a hook on
the driver's own status wait (the stop() call itself is the public one, from another thread),
and at random wall-clock times from a second thread.
"""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from drivers.robot import DriverState
from drivers.robot.errors import DriverError, StreamInternalError
from drivers.robot.j519_sim import J519Simulator

from driver_helpers import move_traj, tolerant_sim_config, udp_driver

# The random-time runs use the simulator's faster-than-real-time clock (driver and simulator on
# the same scale) so 100 stops take seconds, not a minute.
FAST = 2.0


@pytest.fixture
def sim():
    with J519Simulator(tolerant_sim_config(), host="127.0.0.1", port=0) as s:
        yield s


@pytest.fixture
def fast_sim():
    with J519Simulator(tolerant_sim_config(FAST), host="127.0.0.1", port=0, clock_scale=FAST) as s:
        yield s


def stop_at_command(drv, k_stop: int) -> dict:
    """Arrange for ``drv.stop()`` to be called (from another thread) when the stream has sent
    exactly ``k_stop`` commands and has just received the next status. Returns a dict that
    records whether it fired."""
    sent = {"n": 0, "fired": False}
    orig_send, orig_wait = drv._send, drv._wait_status

    def send(pkt):
        if type(pkt).__name__ == "Command":
            sent["n"] += 1
        return orig_send(pkt)

    def wait_status(timeout):
        st = orig_wait(timeout)
        if drv.state == DriverState.STREAMING and not sent["fired"] and sent["n"] == k_stop:
            sent["fired"] = True
            t = threading.Thread(target=drv.stop, kwargs={"timeout": 0})
            t.start()
            t.join()
        return st

    drv._send, drv._wait_status = send, wait_status
    return sent


def unhook(drv) -> None:
    for name in ("_send", "_wait_status"):
        drv.__dict__.pop(name, None)


def saw_stop(sim, stops_before: int, timeout: float = 0.5) -> bool:
    """Whether the simulator has received a Stop since ``stops_before`` (its thread handles
    the datagram a moment after the driver sent it)."""
    deadline = time.monotonic() + timeout
    while sim.model.stats.stops <= stops_before:
        if time.monotonic() > deadline:
            return False
        time.sleep(0.002)
    return True


def assert_clean_stop(sim, drv, stops_before: int, result) -> None:
    assert result.outcome == "stopped"
    assert drv.state == DriverState.STOPPED  # named, not streaming
    assert saw_stop(sim, stops_before), "the controller never saw a Stop packet"
    assert sim.model.stats.alarms == [] and sim.model.stats.limit_violations == 0


@pytest.mark.parametrize("k_stop", [0, 1, 2, 3, 4])
def test_stop_in_each_of_the_first_five_cycles(sim, k_stop):
    """Stop after 0..4 commands: no IndexError, Stop on the wire, driver `stopped`, the arm at
    rest within one braking plan, and the driver moves again afterwards."""
    d = udp_driver(sim)
    d.connect()
    try:
        traj = move_traj(d, [30, 0, 0, 0, 0, 0])
        n_cmd0, stops0 = len(sim.model.commands), sim.model.stats.stops
        hook = stop_at_command(d, k_stop)
        r = d.execute(traj)
        unhook(d)
        assert hook["fired"]
        assert_clean_stop(sim, d, stops0, r)
        sent = sim.model.commands[n_cmd0:]
        assert r.commands_sent == len(sent) >= k_stop
        if k_stop == 0:
            assert sent == []  # nothing was sent, nothing to brake
        frozen = sim.model.joints.copy()
        time.sleep(0.05)
        np.testing.assert_array_equal(sim.model.joints, frozen)
        assert d.execute(move_traj(d, [-1, 0, 0, 0, 0, 0])).outcome == "completed"
    finally:
        d.disconnect()


def test_stop_at_100_random_command_indices(fast_sim):
    """100 stops at seeded random command indices over a whole move: each one ends `stopped`
    with Stop on the wire and no controller alarm; the driver is reused for all of them."""
    rng = np.random.default_rng(12)
    d = udp_driver(fast_sim, stream_motion={"clock_scale": FAST})
    d.connect()
    try:
        sign = 1.0
        for i in range(100):
            traj = move_traj(d, [sign * 6, 0, 0, 0, 0, 0])
            n = len(traj.positions) - 1
            k_stop = int(rng.integers(0, n))
            stops0 = fast_sim.model.stats.stops
            hook = stop_at_command(d, k_stop)
            r = d.execute(traj)
            unhook(d)
            assert hook["fired"], f"run {i}: stop at {k_stop}/{n} never fired"
            assert_clean_stop(fast_sim, d, stops0, r)
            sign = -sign
    finally:
        d.disconnect()


def test_stop_at_random_wall_times_from_another_thread(fast_sim):
    """Stops from another thread at seeded random wall times (before, during and after the
    stream): the motion ends `stopped` or `completed` (if the stop came after the last
    command), Stop is on the wire, never a wedged `streaming`."""
    rng = np.random.default_rng(7)
    d = udp_driver(fast_sim, stream_motion={"clock_scale": FAST})
    d.connect()
    try:
        sign = 1.0
        for i in range(20):
            traj = move_traj(d, [sign * 8, 0, 0, 0, 0, 0])
            stops0 = fast_sim.model.stats.stops
            h = d.start(traj)
            time.sleep(float(rng.uniform(0.0, traj.duration / FAST)))
            d.stop(timeout=2.0)
            r = h.wait(5.0)
            assert d.state in (DriverState.STOPPED, DriverState.READY)
            assert r.outcome in ("stopped", "completed")
            # a stop that caught the stream re-arms with Stop; a completed one re-arms too
            assert saw_stop(fast_sim, stops0)
            assert fast_sim.model.stats.alarms == []
            sign = -sign
    finally:
        d.disconnect()


class Boom(RuntimeError):
    pass


@pytest.mark.parametrize("where", ["decel", "check_status", "io_fields"])
def test_any_exception_in_the_stream_loop_sends_stop_and_faults(sim, where):
    """An arbitrary exception inside the loop (a braking planner, a status check, an I/O field
    builder that raises) sends Stop and ends `faulted` with the named stream_internal_error;
    reset() recovers and the arm moves again."""
    d = udp_driver(sim)
    d.connect()
    try:
        traj = move_traj(d, [25, 0, 0, 0, 0, 0])
        calls = {"n": 0}
        if where == "decel":
            def boom(*a, **k):
                raise Boom("braking sampler failed")

            d._decel = boom
            stop_at_command(d, 5)
        elif where == "check_status":
            orig = d._check_status

            def boom(st, started):
                calls["n"] += 1
                if calls["n"] == 8:
                    raise Boom("status check failed")
                return orig(st, started)

            d._check_status = boom
        else:
            import dataclasses

            from drivers.robot.types import GripperEvent

            traj = dataclasses.replace(traj, gripper_events=[GripperEvent(6, "close")])

            def boom(action):
                raise Boom("io sampler failed")

            d._io_fields = boom
        n_cmd0, stops0 = len(sim.model.commands), sim.model.stats.stops
        with pytest.raises(StreamInternalError) as ei:
            d.execute(traj)
        assert ei.value.code == "stream_internal_error"
        assert isinstance(ei.value, DriverError) and isinstance(ei.value.__cause__, Boom)
        assert d.state == DriverState.FAULTED and d.last_error is ei.value
        assert saw_stop(sim, stops0)
        assert not sim.model.session_active  # the controller's session was ended by the Stop
        n_after = len(sim.model.commands)
        time.sleep(0.1)
        assert len(sim.model.commands) == n_after  # nothing streams on after the fault
        assert n_after - n_cmd0 < len(traj.positions)
        for name in ("_decel", "_check_status", "_io_fields"):
            d.__dict__.pop(name, None)
        unhook(d)
        d.reset()
        assert d.state == DriverState.READY
        assert d.execute(move_traj(d, [-2, 0, 0, 0, 0, 0])).outcome == "completed"
    finally:
        d.disconnect()


def test_abort_at_the_first_status_sends_stop_and_nothing_else(sim):
    """abort() exactly when streaming begins: no command reaches the controller, Stop does."""
    d = udp_driver(sim)
    d.connect()
    try:
        traj = move_traj(d, [20, 0, 0, 0, 0, 0])
        orig_wait = d._wait_status
        fired = {"v": False}

        def wait_status(timeout):
            st = orig_wait(timeout)
            if d.state == DriverState.STREAMING and not fired["v"]:
                fired["v"] = True
                t = threading.Thread(target=d.abort, kwargs={"timeout": 0})
                t.start()
                t.join()
            return st

        d._wait_status = wait_status
        n_cmd0, stops0 = len(sim.model.commands), sim.model.stats.stops
        r = d.execute(traj)
        d.__dict__.pop("_wait_status")
        assert fired["v"] and r.outcome == "aborted" and r.commands_sent == 0
        assert len(sim.model.commands) == n_cmd0
        assert saw_stop(sim, stops0) and d.state == DriverState.STOPPED
    finally:
        d.disconnect()


def test_clock_scale_keeps_cycle_logic(fast_sim):
    """At clock_scale 2 the controller's cycle is 4 ms of wall time; the driver measures the
    status intervals on the controller's clock: median 8 ms, none late; the move is identical
    in commands to the same move at real time. The wall time is the fastest of 3 runs (there,
    back, there): a paused interpreter only lengthens a run (one run: ~0.20 s against the
    0.35 s bound at load 6, less margin than the > 0.2 s pauses seen at load 7-8)."""
    d = udp_driver(fast_sim, stream_motion={"clock_scale": FAST})
    d.connect()
    try:
        wall = None
        for i in range(3):
            sign = 1 if i % 2 == 0 else -1
            traj = move_traj(d, [sign * 15, sign * 5, 0, 0, 0, 0])
            t0 = time.perf_counter()
            r = d.execute(traj)
            wall = min(wall or np.inf, time.perf_counter() - t0)
            assert r.outcome == "completed" and r.commands_sent == len(traj.positions) - 1
            assert np.median(r.status_intervals_s) == pytest.approx(0.008, abs=1e-3)
        # streaming + settle take the trajectory's duration on the controller's clock
        assert wall < traj.duration  # faster than real time (FAST = 2)
        assert fast_sim.model.stats.alarms == []
        cmds = [c.t for c in fast_sim.model.commands]
        assert np.median(np.diff(cmds)) == pytest.approx(0.008, abs=1.5e-3)
    finally:
        d.disconnect()


def test_repeated_abort_sends_one_stop_and_the_driver_stays_usable(sim):
    """abort() three times in one motion (an operator and the MES both hit it): the controller
    sees exactly one Stop packet (a second one would silence it), the motion ends `aborted`, and
    the next motion runs to completion."""
    d = udp_driver(sim)
    d.connect()
    try:
        traj = move_traj(d, [25, 0, 0, 0, 0, 0])
        stops0 = sim.model.stats.stops
        n = {"status": 0}
        orig_wait = d._wait_status

        def wait_status(timeout):
            st = orig_wait(timeout)
            n["status"] += 1
            if d.state == DriverState.STREAMING and n["status"] == 10:
                ts = [threading.Thread(target=d.abort, kwargs={"timeout": 0}) for _ in range(3)]
                for t in ts:
                    t.start()
                for t in ts:
                    t.join()
            return st

        d._wait_status = wait_status
        r = d.execute(traj)
        d.__dict__.pop("_wait_status")
        assert r.outcome == "aborted"
        assert saw_stop(sim, stops0)
        time.sleep(0.1)
        # the three aborts' one Stop, and the re-arm Stop (+ Start) the driver sends after every motion
        assert sim.model.stats.stops == stops0 + 2
        d.abort(timeout=0)  # after the motion: a no-op, nothing on the wire
        time.sleep(0.05)
        assert sim.model.stats.stops == stops0 + 2
        assert d.execute(move_traj(d, [-2, 0, 0, 0, 0, 0])).outcome == "completed"
    finally:
        d.disconnect()
