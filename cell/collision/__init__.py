"""Collision-free grasps (paper §3.2.2): sphere decomposition, Minkowski escape vector (Eq. 10-12),
the plan/check/escape loop of Fig. 1, internal grasps and force closure. See docs/collision.md."""

from .config import CollisionConfig, load_collision_config
from .errors import (BoreTooTight, CollisionError, CollisionUnresolved, EmptySphereSet, EscapeNotFound, HoleTooSmall,
                     InvalidPose, InvalidSphereSet, NoVolume)
from .minkowski import (EscapeResult, Floor, ObjectSphereIndex, escape_vector, exact_clearance,
                        grid_signed_distance, minkowski_difference, minkowski_sphere_pair)
from .quality import ForceClosure, force_closure
from .spheres import (DecompositionReport, GripperSpheres, SphereSet, decompose_box, decompose_cylinder,
                      decompose_mesh, decompose_object)

__all__ = [
    "CollisionConfig", "load_collision_config", "BoreTooTight", "CollisionError", "CollisionUnresolved", "EmptySphereSet",
    "EscapeNotFound", "HoleTooSmall", "InvalidPose", "InvalidSphereSet", "NoVolume", "EscapeResult", "Floor",
    "ObjectSphereIndex", "escape_vector", "exact_clearance", "grid_signed_distance",
    "minkowski_difference", "minkowski_sphere_pair", "ForceClosure", "force_closure", "DecompositionReport",
    "GripperSpheres", "SphereSet", "decompose_box", "decompose_cylinder", "decompose_mesh", "decompose_object",
]
