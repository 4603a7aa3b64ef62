"""Shared helpers of the driver tests (tests/test_driver_*.py)."""

from __future__ import annotations

import math
import time

import numpy as np

from cell.hardware import robot_limits
from drivers.robot.config import override
from drivers.robot.moves import plan_move
from drivers.robot.stream_motion import J519Driver
from cell.config import CELL_YAML
from cell.configs import load_all


# The simulator runs in the test process (or beside it), so the GIL and a loaded 2-core CI box
# can delay its ticks or the driver's commands: tests that do not test loss detection allow
# TOLERANT_WALL_S of wall time without a status (driver) or a command (simulator, MOTN-603).
# 200 ms was not enough: at load 7-8 test_stop_at_100_random_command_indices lost the controller
# (ControllerLost, 50 cycles at 4 ms) in 1 of 5 runs (session 16); CI of stop 26 had failed at
# 100 ms. A longer tolerance changes nothing a test proves (loss detection is tested with an
# explicit lost_cycles, tests/test_driver_faults.py and test_driver_clock.py); a real hang only
# fails later. Not longer: after an abort's Stop the controller goes quiet and the stream loop
# ends on that silence, so every abort over UDP takes this long to finish.
TOLERANT_WALL_S = 1.0
TOLERANT_CYCLES = math.ceil(TOLERANT_WALL_S / load_all(CELL_YAML).driver.cycle_s)  # at real time


def tolerant_cycles(clock_scale: float = 1.0) -> int:
    """TOLERANT_WALL_S in controller cycles at ``clock_scale`` controller s per wall s (at
    scale 2 a cycle is 4 ms of wall time, so twice the cycles of real time)."""
    return math.ceil(TOLERANT_CYCLES * clock_scale)


def udp_config(sim, **changes):
    """Driver config pointing the stream_motion backend at ``sim`` (a J519Simulator)."""
    host, port = sim.address
    sm_changes = changes.pop("stream_motion", {})
    sm = {"host": host, "port": port,
          "lost_cycles": tolerant_cycles(sm_changes.get("clock_scale", 1.0)), **sm_changes}
    return override(load_all(CELL_YAML).driver, backend="stream_motion", stream_motion=sm, **changes)


def udp_driver(sim, **changes) -> J519Driver:
    return J519Driver(udp_config(sim, **changes), robot_limits=robot_limits(load_all(CELL_YAML)))


def move_traj(driver, delta_deg, speed=1.0):
    """A Ruckig joint move of ``delta_deg`` (6,) [deg] from the driver's current wire joints."""
    q0 = driver.wire_joints()
    return plan_move(driver, q0, q0 + np.asarray(delta_deg, float), speed)


def tolerant_sim_config(clock_scale: float = 1.0, **changes):
    """The simulator config with MOTN-603 after TOLERANT_WALL_S of wall time at
    ``clock_scale`` (see above); ``changes`` override any field."""
    import dataclasses

    return dataclasses.replace(load_all(CELL_YAML).driver.j519_sim,
                               **{"late_cycles": tolerant_cycles(clock_scale), **changes})


def silent_after_commands(sim, n: int) -> dict:
    """Make ``sim`` (a J519Simulator) go silent once it has received ``n`` more commands (mid-
    stream), decided in the simulator's own thread. Returns a dict whose ``"t_last_status"`` is
    the wall time [s] (perf_counter) the last status packet went out before the silence."""
    from drivers.robot import j519

    rec = {"t_last_status": None}
    n0 = len(sim.model.commands)
    orig = sim._send

    def send(packets):
        if len(sim.model.commands) >= n0 + n:
            sim.silent = True
        orig(packets)
        if not sim.silent and any(len(data) == j519.STATUS_FMT.size for data, _ in packets):
            rec["t_last_status"] = time.perf_counter()

    sim._send = send
    return rec


def time_of_loss(driver) -> dict:
    """Record the wall time [s] (perf_counter, ``"t"``) at which ``driver``'s own status wait
    raised ControllerLost, in the driver's thread: a loss-detection time measured from there does
    not include the test thread's wake-up."""
    from drivers.robot.errors import ControllerLost

    rec = {"t": None}
    orig = driver._wait_status

    def wait_status(timeout):
        try:
            return orig(timeout)
        except ControllerLost:
            if rec["t"] is None:
                rec["t"] = time.perf_counter()
            raise

    driver._wait_status = wait_status
    return rec
