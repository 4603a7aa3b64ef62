"""Named errors of the hand tracker (re-exported by :mod:`cell.perception.errors`)."""

from __future__ import annotations

from drivers.errors import PerceptionError


class HandTrackerUnavailable(PerceptionError):
    """The MediaPipe worker (``.venv-hands``) is missing, failed to start, or died."""

    code = "hand_tracker_unavailable"


class NoHandFound(PerceptionError):
    code = "no_hand_found"
