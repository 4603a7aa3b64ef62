"""The :class:`RobotDriver` interface and its lifecycle.

Lifecycle (after ros2_control's hardware components)::

    disconnected --connect()--> connected --(controller ready)--> ready
    ready --execute()/start()--> streaming --(done)--> ready
    streaming --stop()/abort()--> stopped --execute()/reset()--> ready
    any live state --(lost link, alarm, e-stop)--> faulted --reset()--> connected / ready
    any state --disconnect()--> disconnected

Reading joints before ``connect()`` raises :class:`~drivers.robot.errors.NotConnected`; an
operation outside its states raises :class:`~drivers.robot.errors.InvalidState` ("not allowed
in state X"). Every trajectory is validated (:mod:`drivers.robot.validation`) before anything
moves.
"""

from __future__ import annotations

import abc
import enum
import threading
from dataclasses import dataclass, field

import numpy as np

from drivers.robot.types import JointTrajectory

from .config import DriverConfig
from .errors import DriverError, InvalidState, NotConnected
from .limits import RobotLimits


class DriverState(str, enum.Enum):
    DISCONNECTED = "disconnected"
    CONNECTED = "connected"
    READY = "ready"
    STREAMING = "streaming"
    STOPPED = "stopped"
    FAULTED = "faulted"


S = DriverState
# Allowed transitions, in one place (the lifecycle above).
TRANSITIONS: dict[DriverState, set[DriverState]] = {
    S.DISCONNECTED: {S.CONNECTED, S.FAULTED},
    S.CONNECTED: {S.READY, S.FAULTED, S.DISCONNECTED, S.CONNECTED},
    S.READY: {S.STREAMING, S.CONNECTED, S.FAULTED, S.DISCONNECTED, S.READY, S.STOPPED},
    S.STREAMING: {S.READY, S.STOPPED, S.FAULTED, S.DISCONNECTED},
    S.STOPPED: {S.READY, S.CONNECTED, S.STREAMING, S.FAULTED, S.DISCONNECTED},
    S.FAULTED: {S.CONNECTED, S.READY, S.DISCONNECTED, S.FAULTED},
}
LIVE = (S.CONNECTED, S.READY, S.STREAMING, S.STOPPED, S.FAULTED)


@dataclass(frozen=True)
class RobotStatus:
    """Snapshot of the robot as the driver sees it.

    ``joints`` is shape (6,) [rad], URDF convention, or None when not connected.
    """

    state: DriverState
    ready: bool
    in_motion: bool
    estop: bool
    error_code: str | None = None
    error_message: str | None = None
    alarm: str | None = None
    joints: np.ndarray | None = None
    gripper: str | None = None  # "open" | "closed" | None (unknown)


@dataclass
class MotionResult:
    """What one streamed motion did.

    Attributes
    ----------
    outcome : str
        "completed", "stopped" (controlled stop) or "aborted".
    commands_sent : int
    duration_s : float
        First command to standstill [s].
    final_joints : ndarray, shape (6,)
        [rad] URDF convention, as last reported by the controller.
    status_intervals_s : ndarray, shape (M,)
        Arrival intervals of the status packets while streaming [s].
    late_statuses : int
        Intervals longer than 1.5 cycles.
    missing_statuses : int
        Status sequence numbers skipped while streaming (lost packets).
    """

    outcome: str
    commands_sent: int
    duration_s: float
    final_joints: np.ndarray
    status_intervals_s: np.ndarray = field(default_factory=lambda: np.zeros(0))
    late_statuses: int = 0
    missing_statuses: int = 0


class MotionHandle:
    """A motion running in a background thread (:meth:`RobotDriver.start`)."""

    def __init__(self, driver: "RobotDriver", traj: JointTrajectory):
        self._result: MotionResult | None = None
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, args=(driver, traj),
                                        name="robot-stream", daemon=True)
        self._thread.start()

    def _run(self, driver, traj) -> None:
        try:
            self._result = driver.execute(traj)
        except BaseException as e:  # re-raised in wait()
            self._error = e

    @property
    def done(self) -> bool:
        return not self._thread.is_alive()

    def wait(self, timeout: float | None = None) -> MotionResult:
        """Block until the motion ends; re-raises its error."""
        self._thread.join(timeout)
        if self._thread.is_alive():
            raise TimeoutError("motion still running")
        if self._error is not None:
            raise self._error
        return self._result


class RobotDriver(abc.ABC):
    """One interface for every robot backend (``sim``, ``stream_motion``, ``rmi``).

    Parameters
    ----------
    config : DriverConfig
    robot_limits : RobotLimits
        The robot's joint limits and the motion area's trajectory check and joint-move planner,
        handed in by whoever builds the driver (``cell.hardware.robot_limits(configs)``).
    """

    backend = "abstract"

    def __init__(self, config: DriverConfig, robot_limits: RobotLimits):
        self.config = config
        self.robot_limits = robot_limits
        self._state = DriverState.DISCONNECTED
        self._state_lock = threading.RLock()
        self.last_error: DriverError | None = None

    # ---- lifecycle -----------------------------------------------------------------------
    @property
    def state(self) -> DriverState:
        return self._state

    def _set_state(self, new: DriverState) -> None:
        with self._state_lock:
            if new not in TRANSITIONS[self._state]:
                raise InvalidState(f"transition {self._state.value} -> {new.value} not allowed",
                                   state=self._state.value)
            self._state = new

    def _fail(self, err: DriverError) -> DriverError:
        """Record ``err``, drop to ``faulted`` and return ``err`` for raising."""
        with self._state_lock:
            self.last_error = err
            self._state = DriverState.FAULTED
        return err

    def _require(self, what: str, *allowed: DriverState) -> None:
        st = self._state
        if st == DriverState.DISCONNECTED and DriverState.DISCONNECTED not in allowed:
            raise NotConnected(f"{what}: not connected (call connect() first)")
        if st not in allowed:
            raise InvalidState(f"{what} not allowed in state {st.value}", state=st.value)

    def __enter__(self) -> "RobotDriver":
        self.connect()
        return self

    def __exit__(self, *exc) -> None:
        self.disconnect()

    # ---- interface -----------------------------------------------------------------------
    @abc.abstractmethod
    def connect(self) -> None:
        """Open the link, read the controller limits, and become ``ready`` if the controller is."""

    @abc.abstractmethod
    def disconnect(self) -> None:
        """End the session cleanly (no leftover state on the controller)."""

    @abc.abstractmethod
    def reset(self) -> None:
        """Clear a fault or a stop and re-arm the controller session."""

    @abc.abstractmethod
    def read_joints(self) -> np.ndarray:
        """Current joints, shape (6,) [rad], URDF convention. Raises NotConnected before
        ``connect()`` and ControllerLost when the controller went silent."""

    @abc.abstractmethod
    def execute(self, traj: JointTrajectory) -> MotionResult:
        """Validate ``traj`` and stream it at the controller cycle; block until standstill."""

    def start(self, traj: JointTrajectory) -> MotionHandle:
        """Like :meth:`execute` but in a background thread; returns a handle."""
        self._require("start", DriverState.READY, DriverState.STOPPED)
        return MotionHandle(self, traj)

    @abc.abstractmethod
    def stop(self) -> None:
        """Controlled stop: decelerate within the limits, then end the stream."""

    @abc.abstractmethod
    def abort(self) -> None:
        """Immediate stop: no further commands; the controller halts at once."""

    @abc.abstractmethod
    def set_gripper(self, action: str) -> None:
        """``"open"`` or ``"close"`` the gripper through digital outputs."""

    def open_gripper(self) -> None:
        self.set_gripper("open")

    def close_gripper(self) -> None:
        self.set_gripper("close")

    @abc.abstractmethod
    def status(self) -> RobotStatus:
        """Ready / in motion / error code / e-stop snapshot."""
