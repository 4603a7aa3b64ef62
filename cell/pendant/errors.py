"""Named errors of the pendant area. Codes are part of the page <-> server API."""

from __future__ import annotations

from cell.errors import CellError


class PendantError(CellError):
    code = "pendant_error"


class BadRequest(PendantError):
    """The page sent something malformed (not JSON, a missing field, a wrong type)."""

    code = "bad_request"


class NothingSelected(PendantError):
    """A required choice (demo, object, contact point) was left empty."""

    code = "nothing_selected"


class ApproachAlongSurface(PendantError):
    """The approach runs (nearly) parallel to the surface at the contact, or away from it."""

    code = "approach_parallel_to_surface"


class UnknownDraft(PendantError):
    code = "unknown_draft"


class NoCamera(PendantError):
    """The cell has no camera picture to offer the pendant (e.g. the hardware build)."""

    code = "no_camera"


class JobAlreadyRunning(PendantError):
    code = "job_already_running"


# --- HTTP security (docs/pendant.md "Security"); the HTTP status is part of the class --------
class LoginRequired(PendantError):
    """No valid session: log in first (``/login``)."""

    code = "login_required"
    status = 401


class LoginFailed(PendantError):
    """Unknown user or wrong password (the two are not told apart)."""

    code = "login_failed"
    status = 401


class LoginLocked(PendantError):
    """Too many failed logins of this name from this client address: wait, then try again."""

    code = "login_locked"
    status = 429


class CsrfRejected(PendantError):
    """A state-changing request without this session's CSRF token (header ``X-CSRF-Token``)."""

    code = "csrf_rejected"
    status = 403


class ForeignOrigin(PendantError):
    """The request's ``Origin`` is not the page's own origin (or a state-changing request has none)."""

    code = "foreign_origin"
    status = 403


class ForeignHost(PendantError):
    """The ``Host`` header is not in ``allowed_hosts`` (DNS rebinding)."""

    code = "foreign_host"
    status = 403


class BadContentLength(PendantError):
    """A body request with a missing, negative or malformed ``Content-Length`` (or chunked)."""

    code = "bad_content_length"
    status = 400


class BodyTooLarge(PendantError):
    """A request body over ``max_body_bytes``, by its header or while it is read."""

    code = "body_too_large"
    status = 413


class UnsupportedMediaType(PendantError):
    """A request body that is not ``application/json``."""

    code = "unsupported_media_type"
    status = 415


class MethodNotAllowed(PendantError):
    code = "method_not_allowed"
    status = 405


class InsecureBind(PendantError):
    """The pendant would listen beyond loopback with its login turned off (needs ``insecure``)."""

    code = "insecure_bind"


class UserFileError(PendantError):
    """The pendant's password file is unreadable or malformed, or an entry is refused."""

    code = "pendant_user_file"
