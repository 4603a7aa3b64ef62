"""``make_driver(config, robot_limits)``: the backend named in ``config/driver.yaml``."""

from __future__ import annotations

from .base import RobotDriver
from .config import DriverConfig
from .limits import RobotLimits
from .rmi import RmiDriver
from .sim import SimDriver
from .stream_motion import J519Driver


def make_driver(config: DriverConfig, robot_limits: RobotLimits, transport=None, **kwargs
                ) -> RobotDriver:
    """Build the driver for ``config.backend`` (``sim`` | ``stream_motion`` | ``rmi``).

    ``robot_limits`` are the robot's joint limits and the motion area's trajectory check and
    planner (the cell builds them: ``cell.hardware.robot_limits(configs)``). ``transport`` is handed to
    the backend (a datagram socket for ``stream_motion``, a connected TCP socket for ``rmi``);
    ``None`` opens one from ``host``/``port`` at connect.
    """
    if config.backend == "sim":
        return SimDriver(config, robot_limits=robot_limits, **kwargs)
    if config.backend == "stream_motion":
        return J519Driver(config, transport, robot_limits=robot_limits, **kwargs)
    if config.backend == "rmi":
        return RmiDriver(config, transport, robot_limits=robot_limits, **kwargs)
    raise ValueError(f"unknown backend {config.backend!r}")
