"""Named errors of the robot drivers.

Every failure a driver reports is one of these classes (all derive from
:class:`drivers.errors.CellError`, which ``cell.errors`` re-exports) with a stable ``code``.
Controller alarms (``MOTN-603`` ...) are mapped to classes by :func:`alarm_error`; the alarm
number itself is kept in ``alarm`` and in ``detail["alarm"]``.
"""

from __future__ import annotations

from drivers.errors import CellError


class DriverError(CellError):
    """Base class of every robot-driver error."""

    code = "driver_error"


class NotConnected(DriverError):
    """An operation that needs a live controller link was called before ``connect()``."""

    code = "driver_not_connected"


class InvalidState(DriverError):
    """The operation is not allowed in the driver's current lifecycle state."""

    code = "driver_invalid_state"


class NotSupported(DriverError):
    """The backend cannot do this (e.g. trajectory streaming over RMI)."""

    code = "driver_not_supported"


# --- validation (nothing has moved) --------------------------------------------------------
class TrajectoryRejected(DriverError):
    """The trajectory was refused before anything moved."""

    code = "trajectory_rejected"


class NonFiniteJoints(TrajectoryRejected):
    """NaN or infinite joint values in a command or a trajectory."""

    code = "nan_joints"


class StartMismatch(TrajectoryRejected):
    """The trajectory does not start at the robot's current joints."""

    code = "trajectory_start_mismatch"


class CycleMismatch(TrajectoryRejected):
    """The trajectory's ``dt`` is not the controller cycle."""

    code = "trajectory_cycle_mismatch"


class ControllerLimitsExceeded(TrajectoryRejected):
    """Per-cycle velocity/acceleration/jerk on the wire would exceed the controller's limits."""

    code = "trajectory_exceeds_controller_limits"


class TargetOutOfLimits(TrajectoryRejected):
    """A joint target lies outside the joint position limits (unreachable)."""

    code = "target_out_of_limits"


# --- link ----------------------------------------------------------------------------------
class ControllerLost(DriverError):
    """No status from the controller for the configured number of cycles (lost or late)."""

    code = "controller_lost"


class ProtocolError(DriverError):
    """A malformed or unexpected packet/message from the controller."""

    code = "protocol_error"


class EStopped(DriverError):
    """The controller is e-stopped (servo power off)."""

    code = "estop"


class MotionAborted(DriverError):
    """The stream was aborted by the caller (``abort()``)."""

    code = "motion_aborted"


class MotionTimeout(DriverError):
    """The robot did not reach the target and stand still in time."""

    code = "motion_timeout"


# --- controller alarms ---------------------------------------------------------------------
class StreamInternalError(DriverError):
    """The stream loop failed on something that is not a controller or link error (a bug, a
    sampler that raised): Stop was sent and the driver is ``faulted``."""

    code = "stream_internal_error"


class ControllerFault(DriverError):
    """The controller raised an alarm; ``alarm`` holds its number (e.g. ``MOTN-603``)."""

    code = "controller_fault"

    def __init__(self, message: str = "", alarm: str = "unknown", **detail):
        super().__init__(message or f"controller alarm {alarm}", alarm=alarm, **detail)
        self.alarm = alarm


class ReceivingIntervalOver(ControllerFault):
    """MOTN-603: commands late or buffer empty for too many cycles."""

    code = "controller_late_commands"


class SessionAlreadyRunning(ControllerFault):
    """MOTN-607: Start received while a session is running (no Stop before it)."""

    code = "controller_session_running"


class FirstPositionTooFar(ControllerFault):
    """MOTN-625: the first command is too far from the current position."""

    code = "controller_first_position_too_far"


class ControllerLimitViolation(ControllerFault):
    """MOTN-721: per-cycle velocity or acceleration limit exceeded on the controller."""

    code = "controller_limit_violation"


class ControllerJerkViolation(ControllerFault):
    """MOTN-722: per-cycle jerk limit exceeded on the controller."""

    code = "controller_jerk_violation"


class ControllerStrokeLimit(ControllerFault):
    """MOTN-017: a commanded joint position is outside the joint range."""

    code = "controller_stroke_limit"


class ControllerSequenceError(ControllerFault):
    """SIM-001 (simulator): command sequence number broke the sequence rules."""

    code = "controller_sequence_error"


class UnknownPacketType(ControllerFault):
    """HOST-380: the controller received a packet of unknown type."""

    code = "controller_unknown_packet"


ALARMS: dict[str, type[ControllerFault]] = {
    "MOTN-603": ReceivingIntervalOver,
    "MOTN-607": SessionAlreadyRunning,
    "MOTN-625": FirstPositionTooFar,
    "MOTN-721": ControllerLimitViolation,
    "MOTN-722": ControllerJerkViolation,
    "MOTN-017": ControllerStrokeLimit,
    "SIM-001": ControllerSequenceError,
    "HOST-380": UnknownPacketType,
}


def alarm_error(alarm: str, message: str = "", **detail) -> ControllerFault:
    """The named error for controller alarm ``alarm`` (``ControllerFault`` if unknown)."""
    cls = ALARMS.get(alarm, ControllerFault)
    return cls(f"{alarm} {message}".strip(), alarm=alarm, **detail)


# --- RMI -----------------------------------------------------------------------------------
class RmiError(DriverError):
    """An RMI reply with a non-zero ErrorID; ``error_id`` holds it."""

    code = "rmi_error"

    def __init__(self, message: str = "", error_id: int = 0, **detail):
        super().__init__(message or f"RMI ErrorID {error_id}", error_id=error_id, **detail)
        self.error_id = error_id


class RmiInvalidSequenceId(RmiError):
    """ErrorID 2556957 (RMIT-029): instruction sequence IDs not consecutive."""

    code = "rmi_invalid_sequence_id"


class RmiInitializeRefused(RmiError):
    """ErrorID 7015: FRC_Initialize refused (RMI_MOVE selected on the pendant)."""

    code = "rmi_initialize_refused"


class RmiNotReady(RmiError):
    """The simulator/controller refused a command in its current state (alarm, not initialized)."""

    code = "rmi_not_ready"


RMI_ERRORS: dict[int, type[RmiError]] = {
    2556957: RmiInvalidSequenceId,
    7015: RmiInitializeRefused,
    9000001: RmiNotReady,  # simulator code (drivers.robot.rmi_sim), not a FANUC number
}


def rmi_error(error_id: int, what: str) -> RmiError:
    """The named error for RMI ``error_id`` returned by ``what``."""
    cls = RMI_ERRORS.get(int(error_id), RmiError)
    return cls(f"{what} failed with ErrorID {error_id}", error_id=int(error_id), request=what)
