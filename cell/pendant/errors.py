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
