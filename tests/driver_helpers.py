"""Shared helpers of the driver tests (tests/test_driver_*.py)."""

from __future__ import annotations

import numpy as np

from drivers.robot.config import load_driver_config, override
from drivers.robot.moves import plan_move
from drivers.robot.stream_motion import StreamMotionDriver


def udp_config(sim, **changes):
    """Driver config pointing the stream_motion backend at ``sim`` (a J519Simulator)."""
    host, port = sim.address
    sm = {"host": host, "port": port, **changes.pop("stream_motion", {})}
    return override(load_driver_config(), backend="stream_motion", stream_motion=sm, **changes)


def udp_driver(sim, **changes) -> StreamMotionDriver:
    return StreamMotionDriver(udp_config(sim, **changes))


def move_traj(driver, delta_deg, speed=1.0):
    """A Ruckig joint move of ``delta_deg`` (6,) [deg] from the driver's current wire joints."""
    q0 = driver.wire_joints()
    return plan_move(driver, q0, q0 + np.asarray(delta_deg, float), speed)
