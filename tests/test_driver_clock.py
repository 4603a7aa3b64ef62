"""The simulated controllers' faster-than-real-time clock (``clock_scale`` in driver.yaml): the
wall time shrinks, the driver's cycle logic (intervals, lateness, timeouts in cycles) does not."""

import time

import numpy as np
import pytest

from cell.errors import ConfigError
from cell.hardware import robot_limits
from drivers.robot import DriverState
from drivers.robot.config import override
from drivers.robot.errors import ControllerLost
from drivers.robot.j519_sim import J519Simulator
from drivers.robot.sim import SimDriver

from driver_helpers import (move_traj, silent_after_commands, time_of_loss, tolerant_cycles,
                            tolerant_sim_config, udp_driver)
from cell.config import CELL_YAML
from cell.configs import load_all


def realtime_sim(scale: float) -> SimDriver:
    cfg = override(load_all(CELL_YAML).driver, sim={"realtime": True, "clock_scale": scale,
                                              "lost_cycles": tolerant_cycles(scale)})
    d = SimDriver(cfg, robot_limits=robot_limits(load_all(CELL_YAML)))
    d.connect()
    return d


def test_yaml_has_the_keys_and_real_time_is_the_configured_value():
    cfg = load_all(CELL_YAML).driver
    assert cfg.stream_motion.clock_scale == 1.0  # hardware: real time
    assert cfg.sim.clock_scale > 0 and cfg.j519_sim.clock_scale > 0


def test_scaled_clock_towards_a_real_controller_is_refused():
    with pytest.raises(ConfigError, match="loopback"):
        override(load_all(CELL_YAML).driver, stream_motion={"host": "192.168.1.10", "clock_scale": 4.0})
    with pytest.raises(ConfigError, match="clock_scale"):
        override(load_all(CELL_YAML).driver, sim={"clock_scale": 0.0})
    override(load_all(CELL_YAML).driver, stream_motion={"host": "127.0.0.1", "clock_scale": 4.0})


def test_sim_backend_at_4x_runs_the_same_cycles_in_a_quarter_of_the_time():
    """The same move on the in-process controller at scale 1 and 4: the same commands, status
    intervals averaging 8 ms on the controller clock either way, and ~4x less wall time. The
    scale-4 wall time is the fastest of 3 runs of the move (there, back, there): a paused
    interpreter only lengthens a run, and a single ~0.12 s run had only ~0.1 s of margin
    against half of the ~0.43 s real-time one (measured at load 6; pauses > 0.2 s were seen at
    load 7-8)."""
    walls, cmds = {}, {}
    for scale, runs in ((1.0, 1), (4.0, 3)):
        d = realtime_sim(scale)
        for i in range(runs):
            n0 = len(d.controller.commands)
            traj = move_traj(d, [20 if i % 2 == 0 else -20, 0, 0, 0, 0, 0])
            t0 = time.perf_counter()
            r = d.execute(traj)
            wall = time.perf_counter() - t0
            walls[scale] = min(walls.get(scale, wall), wall)
            assert r.outcome == "completed"  # (late statuses: wall jitter is magnified by the scale)
            # Intervals are on the controller clock: never shorter in sum than one cycle per
            # status (in wall seconds they would be 4x shorter). A loaded CPU can only make them
            # longer.
            assert np.sum(r.status_intervals_s) >= 0.65 * 0.008 * len(r.status_intervals_s)
            if i == 0:
                cmds[scale] = np.array([c.positions[:6] for c in d.controller.commands[n0:]])
        assert d.controller.stats.alarms == []
        d.disconnect()
    np.testing.assert_array_equal(cmds[1.0], cmds[4.0])
    assert walls[4.0] < walls[1.0] / 2  # 4x nominal; generous for a shared 2-core box


def test_lost_controller_timeout_counts_cycles_on_the_scaled_clock():
    """A silent UDP simulator at scale 4: ControllerLost after lost_cycles cycles of the
    controller's clock, i.e. about a quarter of the real-time wall timeout. Timed from the last
    status the simulator sent to the raise in the driver's own thread."""
    with J519Simulator(tolerant_sim_config(4.0), host="127.0.0.1", port=0, clock_scale=4.0) as sim:
        d = udp_driver(sim, stream_motion={"clock_scale": 4.0, "lost_cycles": 50})
        d.connect()
        silence, lost = silent_after_commands(sim, 5), time_of_loss(d)
        h = d.start(move_traj(d, [60, 0, 0, 0, 0, 0], speed=0.3))
        with pytest.raises(ControllerLost, match="50 cycles"):
            h.wait(5.0)
        wall = lost["t"] - silence["t_last_status"]
        assert d.state == DriverState.FAULTED
        # 50 cycles = 400 ms at real time; at 4x: 100 ms (+ scheduling slack)
        assert 0.1 - 1e-3 <= wall < 0.3, f"ControllerLost {1000 * wall:.1f} ms after the last status"
        sim.__dict__.pop("_send")  # the simulator talks again
        sim.silent = False
        d.disconnect()


def test_a_due_status_reaches_a_reader_that_was_descheduled():
    """A non-blocking read after the reader thread missed its deadline still gets the status
    the in-process controller owes it (as a UDP socket buffer would hold it): a stall of the
    driver's thread longer than lost_cycles/scale is not a lost controller."""
    d = realtime_sim(8.0)
    t = d._transport
    d._drain()
    time.sleep(5 * d.cycle_s / 8.0)  # five ticks due, nobody read them
    t.settimeout(0)
    assert t.recv() is not None  # due: delivered without blocking
    st = d._wait_status(0.0)  # even a zero timeout finds the tick that is due (or the next one)
    assert st.ready
    d.disconnect()
