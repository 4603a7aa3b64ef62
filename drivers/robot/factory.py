"""``make_driver(config)``: the backend named in ``config/driver.yaml``."""

from __future__ import annotations

from .base import RobotDriver
from .config import DriverConfig


def make_driver(config: DriverConfig, transport=None, **kwargs) -> RobotDriver:
    """Build the driver for ``config.backend`` (``sim`` | ``stream_motion`` | ``rmi``).

    ``transport`` is handed to the backend (a datagram socket for ``stream_motion``, a
    connected TCP socket for ``rmi``); ``None`` opens one from ``host``/``port`` at connect.
    """
    if config.backend == "sim":
        from .sim import SimDriver

        return SimDriver(config, **kwargs)
    if config.backend == "stream_motion":
        from .stream_motion import StreamMotionDriver

        return StreamMotionDriver(config, transport, **kwargs)
    if config.backend == "rmi":
        from .rmi import RmiDriver

        return RmiDriver(config, transport, **kwargs)
    raise ValueError(f"unknown backend {config.backend!r}")
