"""The root of every named error, at the bottom layer so that drivers and cell share it.

:class:`CellError` is re-exported by :mod:`cell.errors` as the very same class: an ``except
CellError`` in the cell catches driver errors too. The ``code`` strings are part of the
MES/pendant interface: keep them stable.
"""

from __future__ import annotations


class CellError(Exception):
    """Base class of every named error of the cell and its drivers."""

    code = "cell_error"

    def __init__(self, message: str = "", **detail):
        super().__init__(message or self.code)
        self.message = message or self.code
        self.detail = detail

    def to_dict(self) -> dict:
        return {"error": self.code, "message": self.message, **({"detail": self.detail} if self.detail else {})}


class ConfigError(CellError):
    """A configuration value that is missing, of the wrong type or out of range."""

    code = "config_error"


# --- sensors (the perception area's errors start here: cameras and hand trackers raise them) --
class PerceptionError(CellError):
    """Base class of the perception area's errors (re-exported by :mod:`cell.perception.errors`)."""

    code = "perception_error"


class InvalidPerceptionInput(PerceptionError):
    """An image, depth map or intrinsics file that is missing, unreadable or inconsistent."""

    code = "invalid_perception_input"
