"""Named errors of the camera backends (re-exported by :mod:`cell.perception.errors`)."""

from __future__ import annotations

from drivers.errors import PerceptionError


class CameraError(PerceptionError):
    """The camera backend could not be opened or stopped delivering frames."""

    code = "camera_error"


class CameraStreamEnded(CameraError):
    """A recording (bag / file sequence) has no more frames."""

    code = "camera_stream_ended"
