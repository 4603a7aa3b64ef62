"""Named errors of the service area. Their ``code`` strings are part of the MES/pendant API."""

from __future__ import annotations

from cell.errors import CellError
from cell.perception.errors import PoseNotConfirmed  # noqa: F401 (re-export: the localiser's error)
# the stage errors the shell reports (cell/pipeline/errors.py), importable from here too
from cell.pipeline.errors import GraspNotForceClosure, JobCancelled, StageFault, UnknownObject  # noqa: F401


class ServiceError(CellError):
    code = "service_error"


class InvalidPayload(ServiceError):
    """The payload is not UTF-8 JSON or does not match its JSON schema."""

    code = "invalid_payload"


class PayloadTooLarge(ServiceError):
    code = "payload_too_large"


class InvalidKey(ServiceError):
    """A query on a key the service does not serve (or a wildcard it will not answer)."""

    code = "invalid_key"


class UnknownCommand(ServiceError):
    code = "unknown_command"


class CommandRefused(ServiceError):
    """A command or event not allowed now; ``code`` names the reason (cf. OPC UA Bad_InvalidState)."""

    code = "command_refused"


class InvalidState(CommandRefused):
    """The transition table does not allow this command in the current state."""

    code = "invalid_state"


class NoJobQueued(CommandRefused):
    code = "no_job_queued"


class CellHeld(CommandRefused):
    code = "held"


class NotHeld(CommandRefused):
    code = "not_held"


class AlreadyHeld(CommandRefused):
    code = "already_held"


class UnknownDemo(ServiceError):
    code = "unknown_demo"


class DemoExists(ServiceError):
    """A demo id re-used for a different demonstration."""

    code = "demo_exists"


class UnknownJob(ServiceError):
    code = "unknown_job"



class JobConflict(ServiceError):
    """A client job id re-used with a different request (submission is idempotent per id)."""

    code = "job_conflict"


class JobFinished(ServiceError):
    """Cancel of a job that already ended."""

    code = "job_finished"


class QueueFull(ServiceError):
    code = "queue_full"


class ServiceUnavailable(ServiceError):
    """Client side: no cell answered (not running, wrong endpoint, or refused by access control)."""

    code = "service_unavailable"


class RemoteError(ServiceError):
    """Client side: the service answered with an error reply; ``code`` is the service's code."""

    def __init__(self, code: str, message: str, **detail):
        super().__init__(message, **detail)
        self.code = code


class NotInControl(CommandRefused):
    """``start``/``unhold`` (motion) by a principal that does not own the control mode."""

    code = "not_in_control"


class RobotMoving(CommandRefused):
    """``reset`` while the driver still reports motion."""

    code = "robot_moving"


class InvalidControlMode(ServiceError):
    code = "invalid_control_mode"


class Busy(ServiceError):
    """The state machine was not free within ``control.call_timeout_s`` (never for stop/abort,
    which reach the driver without waiting)."""

    code = "busy"


class StorageError(ServiceError):
    """The SQLite store failed (locked beyond ``store.busy_timeout_s``, disk full, read-only or
    deleted file): the arm stops and the cell goes to ``fault`` with this code."""

    code = "storage_error"


class Starting(CommandRefused):
    """A command that needs the cell's stages (``reset``, ``start``, a job submission, a teach
    or preview, the pendant's camera and model keys) while the start-up worker is still
    building them (the bus, the state and stop/abort are served from the first moment)."""

    code = "starting"


class StartupFailed(CommandRefused):
    """The same, after the start-up worker failed: the stages will not come up in this
    process (the cell is in ``fault`` with the failure's own code); restart the service."""

    code = "startup_failed"


class StateTooLarge(ServiceError):
    """The state endpoint's snapshot is larger than ``bus.state_max_reply_bytes``: refused rather
    than sent (the endpoint's lowlatency transport cannot fragment; docs/service.md "The state
    endpoint"). The main endpoint answers the same query."""

    code = "state_too_large"


class WrongEndpoint(ServiceError):
    """A query other than ``state`` on the state endpoint (it answers ``state`` only)."""

    code = "wrong_endpoint"
