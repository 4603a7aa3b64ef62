"""Shared helpers of the driver tests (tests/test_driver_*.py)."""

from __future__ import annotations

import math

import numpy as np

from cell.hardware import robot_limits
from drivers.robot.config import override
from drivers.robot.moves import plan_move
from drivers.robot.stream_motion import J519Driver
from cell.config import CELL_YAML
from cell.configs import load_all


# The simulator runs in the test process, so the GIL and a loaded 2-core CI box can delay its
# ticks by tens of ms; tests that do not test loss detection allow 25 cycles (200 ms).
TOLERANT_CYCLES = 25


def tolerant_cycles(clock_scale: float = 1.0) -> int:
    """TOLERANT_CYCLES of wall time at ``clock_scale`` controller s per wall s: at scale 2 a
    cycle is 4 ms of wall time, and 25 of them (100 ms) is within one pause of the shared test
    interpreter (CI run of stop 26: ControllerLost mid-stream in the 100-stop test)."""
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
    """The simulator config with MOTN-603 after TOLERANT_CYCLES of wall time at
    ``clock_scale`` (see above); ``changes`` override any field."""
    import dataclasses

    return dataclasses.replace(load_all(CELL_YAML).driver.j519_sim,
                               **{"late_cycles": tolerant_cycles(clock_scale), **changes})
