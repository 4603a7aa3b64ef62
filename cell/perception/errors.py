"""Named errors of the perception area: cameras, hand tracking, object localisation.

The ``code`` strings are part of the MES/pendant interface: keep them stable.
"""

from __future__ import annotations

# The sensors' errors are defined beside the sensors (drivers/), re-exported here unchanged so
# that the perception area's errors are all importable from one module.
from drivers.camera.errors import CameraError, CameraStreamEnded  # noqa: F401 (re-export)
from drivers.errors import InvalidPerceptionInput, PerceptionError
from drivers.hands.errors import HandTrackerUnavailable, NoHandFound  # noqa: F401 (re-export)



# --- hands --------------------------------------------------------------------------------
class HandDepthMissing(PerceptionError):
    """Too many of a hand's 21 landmarks have no usable depth to lift the hand to 3-D."""

    code = "hand_depth_missing"


class NoGraspMoment(PerceptionError):
    """A demonstration sequence ended without the hand resting near the object."""

    code = "no_grasp_moment"


# --- objects ------------------------------------------------------------------------------
class ObjectNotFound(PerceptionError):
    """No cluster of the scene is compatible with the object (size, point count)."""

    code = "object_not_found"


class LocalisationFailed(PerceptionError):
    """Registration ran but the fit is below the thresholds of ``config/perception.yaml``."""

    code = "localisation_failed"


class PartNotFound(ObjectNotFound):
    """Clutter localisation: no pose of the part reaches the visible-surface score threshold
    (``config/perception.yaml`` ``clutter.decision``). Detail: ``candidates``, best ``score``."""

    code = "not_found"


class PoseAmbiguous(LocalisationFailed):
    """Clutter localisation: a different pose scores within the margin of the best; the top-2
    margin is in the detail (``margin``)."""

    code = "ambiguous"


class PoseNotConfirmed(LocalisationFailed):
    """The global registration's pose does not pass the part localiser's ICP confirmation
    (``localise`` thresholds and the depth-agreement check): no pose rather than a wrong one."""

    code = "pose_not_confirmed"
