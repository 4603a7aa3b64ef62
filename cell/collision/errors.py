"""Named errors of the collision area (``cell.collision``); all derive from :class:`CellError`."""

from __future__ import annotations

from ..errors import CellError


class CollisionError(CellError):
    """Base class of the collision area's errors."""

    code = "collision_error"


class EmptySphereSet(CollisionError):
    """A sphere set with no spheres (or no sphere of positive radius) was given."""

    code = "empty_sphere_set"


class InvalidSphereSet(CollisionError):
    """Centres/radii of the wrong shape, non-finite, or negative radii."""

    code = "invalid_sphere_set"


class InvalidPose(CollisionError):
    """A transform that is not a finite rigid 4x4 matrix (e.g. NaN entries)."""

    code = "invalid_pose"


class NoVolume(CollisionError):
    """A mesh that encloses no volume and has no surface to build a shell from."""

    code = "no_volume"


class EscapeNotFound(CollisionError):
    """No collision-free translation within ``escape.max_radius``."""

    code = "escape_not_found"


class CollisionUnresolved(CollisionError):
    """The plan -> check -> escape -> re-plan loop ended with the gripper still colliding."""

    code = "collision_unresolved"


class HoleTooSmall(CollisionError):
    """The closed finger pair does not fit into the hole of an internal grasp."""

    code = "hole_too_small"


class BoreTooTight(CollisionError):
    """An internal grasp's bore (circle fitted to the demonstrated wall region across the
    approach) is narrower than the closed finger pair's spheres plus the object spheres'
    protrusion (plus ``internal.entry_clearance`` per side): the collision model cannot hold the
    closed pair inside it anywhere, so every escape leaves the bore (docs/collision.md, session
    21). Refused before the loop (``internal.refuse_tight_bore``)."""

    code = "bore_too_tight"
