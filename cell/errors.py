"""Named errors. Every failure the cell reports has a class here and a stable ``code``.

The ``code`` strings are part of the MES/pendant interface: keep them stable.
"""

from __future__ import annotations

# The root class and ConfigError live at the bottom layer (drivers raise them too); these are
# the very same classes, so ``except CellError`` catches every named error of cell and drivers.
from drivers.errors import CellError, ConfigError  # noqa: F401 (re-export)


# --- demonstration and skills -------------------------------------------------------------
class InvalidDemonstration(CellError):
    """Landmarks missing, NaN, wrong shape, or geometrically degenerate."""

    code = "invalid_demonstration"


class DirectionNotFinite(InvalidDemonstration):
    """A demonstrated direction (approach, closing axis) whose length is not a finite number,
    e.g. ``[1e308, 1e308, 1e308]``: its norm overflows, so it has no unit vector."""

    code = "direction_not_finite"


class ClosingAxisParallel(InvalidDemonstration):
    """The demonstrated closing axis is (nearly) parallel to the approach: the fingers would
    close along the approach, there is no gripper frame."""

    code = "closing_axis_parallel"


class LandmarksOutOfRange(InvalidDemonstration):
    """Finite hand landmarks whose spread overflows (e.g. +-1e308): no geometry can use them."""

    code = "landmarks_out_of_range"


class HandPlaneMissesObject(CellError):
    """The hand plane does not pass through the object within the tolerances."""

    code = "hand_plane_misses_object"


class EmptyContactRegion(CellError):
    code = "empty_contact_region"


# --- models -------------------------------------------------------------------------------
class DegenerateMesh(CellError):
    """A mesh with no faces, no area, or non-finite vertices."""

    code = "degenerate_mesh"


class MeshLoadError(CellError):
    code = "mesh_load_error"


# --- planning -----------------------------------------------------------------------------
class PlanningFailed(CellError):
    code = "planning_failed"
