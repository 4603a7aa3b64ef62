"""Robot driver backends behind one :class:`RobotDriver` interface.

``make_driver(config, robot_limits)`` builds the backend chosen in ``config/driver.yaml``:
``sim`` (in-process controller model), ``stream_motion`` (FANUC J519 over UDP) or ``rmi``
(FANUC R912 over TCP/JSON). The cell loads the config and the robot's limits and builds the
driver (``cell.hardware.build_driver``). See ``docs/drivers.md``.
"""

from .base import DriverState, MotionHandle, MotionResult, RobotDriver, RobotStatus
from .config import DriverConfig
from .factory import make_driver
from .limits import JointLimits, RobotLimits

__all__ = ["DriverConfig", "DriverState", "JointLimits", "MotionHandle", "MotionResult",
           "RobotDriver", "RobotLimits", "RobotStatus", "make_driver"]
