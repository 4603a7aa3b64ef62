"""Hardware-in-the-loop faults: the stream_motion backend against the J519 simulator over real
loopback UDP (free ports), and raw clients poking the simulator's alarms."""

import dataclasses
import socket
import threading
import time

import numpy as np
import pytest


from drivers.robot import DriverState, j519
from drivers.robot.errors import (ControllerFault, ControllerLost, EStopped, 
                                  ReceivingIntervalOver, SessionAlreadyRunning,
                                  UnknownPacketType)
from drivers.robot.j519_sim import J519Simulator
from drivers.robot.moves import move_to

from driver_helpers import move_traj, silent_after_commands, time_of_loss, tolerant_sim_config, udp_driver
from cell.config import CELL_YAML
from cell.configs import load_all

CYCLE = 0.008


@pytest.fixture
def sim():
    with J519Simulator(tolerant_sim_config(), host="127.0.0.1", port=0) as s:
        yield s


def raw_client(sim) -> socket.socket:
    c = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    c.connect(sim.address)
    c.settimeout(0.5)
    return c


def recv_until(c, kind, n=200):
    for _ in range(n):
        pkt = j519.parse_from_robot(c.recv(2048))
        if isinstance(pkt, kind):
            return pkt
    raise AssertionError(f"no {kind.__name__}")


def test_stream_motion_move_over_udp(sim):
    """A move over loopback UDP reaches the target; statuses arrive every cycle."""
    d = udp_driver(sim)
    d.connect()
    r = d.execute(move_traj(d, [20, 10, -10, 30, 20, 45]))
    assert r.outcome == "completed"
    assert np.median(r.status_intervals_s) == pytest.approx(CYCLE, abs=1e-3)
    assert sim.model.stats.alarms == [] and sim.model.stats.limit_violations == 0
    np.testing.assert_allclose(sim.model.joints[:6], d.wire_joints(), atol=1e-4)
    d.disconnect()


def test_lost_controller_detected_within_three_cycles(sim):
    """A controller that goes silent mid-stream ends the motion with ControllerLost after
    3 cycles without status (plus scheduling slack). Timed from the last status the simulator
    sent to the raise in the driver's own thread (neither the test thread's wake-up nor its
    sleep counts); the silence starts after 5 commands, so a paused interpreter has only those
    cycles to look like a loss before the real one."""
    d = udp_driver(sim, stream_motion={"lost_cycles": 3})
    assert d.lost_cycles == 3 == load_all(CELL_YAML).driver.stream_motion.lost_cycles
    d.connect()
    silence, lost = silent_after_commands(sim, 5), time_of_loss(d)
    h = d.start(move_traj(d, [90, 0, 0, 0, 0, 0], speed=0.3))
    with pytest.raises(ControllerLost, match="no status"):
        h.wait(2.0)
    dt = lost["t"] - silence["t_last_status"]
    assert 3 * CYCLE - 1e-3 <= dt < 0.25, f"ControllerLost {1000 * dt:.1f} ms after the last status"
    assert d.state == DriverState.FAULTED and d.status().error_code == "controller_lost"


def test_no_controller_is_a_named_error():
    """Nobody listening: connect fails with ControllerLost (not a hang, not a None)."""
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    probe.bind(("127.0.0.1", 0))
    port = probe.getsockname()[1]
    probe.close()
    from cell.hardware import robot_limits
    from drivers.robot.config import override
    from drivers.robot.stream_motion import J519Driver

    cfg = override(load_all(CELL_YAML).driver, backend="stream_motion",
                   stream_motion={"host": "127.0.0.1", "port": port, "limit_timeout_s": 0.05})
    with pytest.raises(ControllerLost):
        J519Driver(cfg, robot_limits=robot_limits(load_all(CELL_YAML))).connect()


def test_late_commands_raise_motn_603():
    """A client that stops answering statuses mid-stream gets MOTN-603 (after the configured
    late_cycles) as a named error."""
    with J519Simulator(load_all(CELL_YAML).driver.j519_sim, host="127.0.0.1", port=0) as sim:
        _late_client(sim)


def _late_client(sim):
    c = raw_client(sim)
    c.send(j519.Start().pack())
    st = recv_until(c, j519.Status)
    pos = list(st.joints[:6])
    seq = st.seq
    for _ in range(5):
        c.send(j519.Command(seq=seq, positions=tuple(pos)).pack())
        seq += 1
        recv_until(c, j519.Status)
    # go silent; the simulator counts cycles without a command (late_cycles = 5)
    notice = recv_until(c, j519.AlarmNotice)
    assert notice.alarm == "MOTN-603"
    st = recv_until(c, j519.Status)
    assert not st.ready
    c.send(j519.Stop().pack())
    c.close()
    from drivers.robot.errors import alarm_error

    assert isinstance(alarm_error(notice.alarm), ReceivingIntervalOver)


def test_start_without_stop_is_motn_607_and_unknown_packet_host_380(sim):
    """A second Start on a running session and an unknown packet type raise the alarms."""
    c = raw_client(sim)
    c.send(j519.Start().pack())
    recv_until(c, j519.Status)
    c.send(j519.Start().pack())
    assert recv_until(c, j519.AlarmNotice).alarm == "MOTN-607"
    c.send(j519.Stop().pack())
    c.send(b"\x00\x00\x00\x63\x00\x00\x00\x01")
    assert recv_until(c, j519.AlarmNotice).alarm == "HOST-380"
    c.close()


def test_driver_crash_without_stop_then_reconnect(sim):
    """A driver that vanished without Stop leaves a session; a new driver clears it with
    Stop-before-Start, while one configured without it gets MOTN-607 as a named error."""
    d1 = udp_driver(sim)
    d1.connect()
    d1._transport.close()  # crash: no Stop sent
    d2 = udp_driver(sim, stream_motion={"stop_before_start": False})
    with pytest.raises(SessionAlreadyRunning, match="MOTN-607"):
        d2.connect()
    d3 = udp_driver(sim)
    d3.connect()
    assert d3.state == DriverState.READY
    assert d3.execute(move_traj(d3, [5, 0, 0, 0, 0, 0])).outcome == "completed"
    d3.disconnect()


def test_reconnect_after_stop_has_no_leftover_state(sim):
    """connect, move, disconnect (Stop), connect again, move: no MOTN-607, no alarm."""
    for delta in ([10, 0, 0, 0, 0, 0], [-10, 0, 0, 0, 0, 0]):
        d = udp_driver(sim)
        d.connect()
        assert d.execute(move_traj(d, delta)).outcome == "completed"
        d.disconnect()
        deadline = time.perf_counter() + 0.5
        while sim.model.session_active and time.perf_counter() < deadline:
            time.sleep(0.002)
        assert not sim.model.session_active
    assert sim.model.stats.alarms == []


def test_simulator_limit_fault_reaches_caller_as_named_error():
    """A controller whose limit tables promise more than it enforces (payload mismatch):
    the driver plans to the promised limits, the simulator raises MOTN-721/722, and the caller
    gets the named error with the alarm number."""
    cfg = tolerant_sim_config(full_payload_derate=4.0, acc_deg_s2=(600.0,) * 6,
                              jerk_deg_s3=(6000.0,) * 6)
    with J519Simulator(cfg, host="127.0.0.1", port=0) as s:
        d = udp_driver(s)
        d.connect()
        with pytest.raises(ControllerFault) as ei:
            move_to(d, [60, 0, 0, 0, -90, 0], speed=1.0)
        assert ei.value.alarm in ("MOTN-721", "MOTN-722")
        assert ei.value.code in ("controller_limit_violation", "controller_jerk_violation")
        assert s.model.stats.limit_violations == 1
        assert d.state == DriverState.FAULTED
        d.reset()  # Stop + Start clears the session alarm in the simulator
        assert d.state == DriverState.READY
        d.disconnect()


def test_estop_over_udp(sim):
    """trigger_estop from the test: the stream ends with EStopped."""
    d = udp_driver(sim)
    d.connect()
    h = d.start(move_traj(d, [90, 0, 0, 0, 0, 0], speed=0.3))
    time.sleep(0.1)
    sim.trigger_estop()
    with pytest.raises(EStopped):
        h.wait(2.0)
    sim.release_estop()
    d.reset()
    assert d.state == DriverState.READY
    d.disconnect()


def test_abort_stops_the_stream_within_two_cycles(sim):
    """abort() mid-stream: at most 2 commands reach the simulator after the call and the
    simulated robot stands still from then on."""
    d = udp_driver(sim)
    d.connect()
    h = d.start(move_traj(d, [120, 0, 0, 0, 0, 0], speed=0.3))
    time.sleep(0.2)
    n_before = len(sim.model.commands)
    t_abort = time.perf_counter()
    d.abort()
    r = h.wait(5.0)  # the stream ends on the silence after Stop: TOLERANT_WALL_S
    assert r.outcome == "aborted" and d.state == DriverState.STOPPED
    after = [c for c in sim.model.commands if c.t > t_abort]
    assert n_before > 10 and len(after) <= 2
    frozen = sim.model.joints.copy()
    time.sleep(5 * CYCLE)
    np.testing.assert_array_equal(sim.model.joints, frozen)
    assert 0.01 < frozen[0] < 119.0
    # and the driver can move again afterwards
    assert d.execute(move_traj(d, [-1, 0, 0, 0, 0, 0])).outcome == "completed"
    d.disconnect()


def test_4ms_cycle():
    """The 250 Hz configuration streams at 4 ms against a 4 ms simulator."""
    with J519Simulator(tolerant_sim_config(), host="127.0.0.1", port=0, cycle_ms=4.0) as s:
        d = udp_driver(s, cycle_s=0.004)
        d.connect()
        r = d.execute(move_traj(d, [10, 5, 5, 0, 0, 0]))
        assert r.outcome == "completed"
        assert np.median(r.status_intervals_s) == pytest.approx(0.004, abs=1e-3)
        assert s.model.stats.alarms == []
        d.disconnect()


def test_abort_right_after_start_sends_nothing(sim):
    """An abort that lands before the first command (still validating) is not lost."""
    d = udp_driver(sim)
    d.connect()
    n0 = len(sim.model.commands)
    h = d.start(move_traj(d, [30, 0, 0, 0, 0, 0]))
    d.abort(timeout=0)
    r = h.wait(5.0)  # the stream may end on the silence after Stop: TOLERANT_WALL_S
    assert r.outcome == "aborted" and r.commands_sent <= 2
    assert len(sim.model.commands) - n0 <= 2
    d.disconnect()
