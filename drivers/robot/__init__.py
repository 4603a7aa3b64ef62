"""Robot driver backends behind one :class:`RobotDriver` interface.

``make_driver(load_driver_config())`` builds the backend chosen in ``config/driver.yaml``:
``sim`` (in-process controller model), ``stream_motion`` (FANUC J519 over UDP) or ``rmi``
(FANUC R912 over TCP/JSON). See ``docs/drivers.md``.
"""

from .base import DriverState, MotionHandle, MotionResult, RobotDriver, RobotStatus
from .config import DriverConfig, load_driver_config
from .factory import make_driver

__all__ = ["DriverConfig", "DriverState", "MotionHandle", "MotionResult", "RobotDriver",
           "RobotStatus", "load_driver_config", "make_driver"]
