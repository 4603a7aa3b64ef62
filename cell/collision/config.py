"""Typed configuration of the collision area (``config/collision.yaml``)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from ..config import ConfigPath, load_dataclass


@dataclass(frozen=True)
class DecompositionConfig:
    voxel: float
    protrusion: float
    max_candidates: int
    occupancy_rays: int
    coverage_samples: int
    min_coverage: float
    seed: int
    cache_dir: ConfigPath  # "" disables the cache


@dataclass(frozen=True)
class EscapeConfig:
    grid_step: float
    grid_radius: float
    max_radius: float
    margin: float
    chunk: int
    object_cell: float  # smallest cell of the object's sphere grids (pair scan) [m]
    union_cell: float   # cell of the Minkowski union's grids, as a fraction of the class's largest radius


@dataclass(frozen=True)
class ResampleConfig:
    """Restarts within the contact region after a pass without a force-closed grasp
    (:func:`cell.collision.planner.resample_starts`)."""

    spins_deg: tuple[float, ...]
    max_starts: int
    min_region_points: int


@dataclass(frozen=True)
class RegionFallbackConfig:
    """A method with a contact region that finds no collision-free, force-closed grasp on it
    plans once more with the pads matched to the whole part along the same approach
    (:func:`cell.collision.planner.plan_collision_free`)."""

    enabled: bool
    max_off_region_m: float


@dataclass(frozen=True)
class LoopConfig:
    max_iterations: int
    pad_clearance: float
    backoff_steps: tuple[float, ...]
    backoff_close_jaw: bool
    centre_jaw: bool
    resample: ResampleConfig
    region_fallback: RegionFallbackConfig


@dataclass(frozen=True)
class FloorConfig:
    enabled: bool
    clearance: float


@dataclass(frozen=True)
class ForceClosureConfig:
    mu: float
    contact_tol: float
    min_contacts: int
    surface_facing_deg: float  # a pad sample's contact counts only where the surface faces the pad within this
    surface_facing_scope: str  # "all", "internal" or "none": which grasps use the facing rule

    def __post_init__(self):
        from ..errors import ConfigError

        if self.surface_facing_scope not in ("all", "internal", "none"):
            raise ConfigError(f"collision force_closure.surface_facing_scope must be all, internal or none, not {self.surface_facing_scope!r}")
        if not 0.0 < self.surface_facing_deg < 90.0:
            raise ConfigError("collision force_closure.surface_facing_deg must lie in (0, 90) degrees")


@dataclass(frozen=True)
class InternalConfig:
    """Internal grasps fit with the planner's own parameters (``config/planner.yaml`` ``lfd``);
    the start depth and the bore gate are theirs.

    ``refuse_tight_bore``: refuse (:class:`~cell.collision.errors.BoreTooTight`) an internal grasp
    whose bore — the circle fitted to the demonstrated wall region across the approach — is
    narrower than the closed finger pair's spheres plus the object spheres' protrusion plus
    ``entry_clearance`` [m] per side (:func:`cell.collision.planner.bore_entry`)."""

    depth: float
    refuse_tight_bore: bool
    entry_clearance: float


@dataclass(frozen=True)
class CollisionConfig:
    decomposition: DecompositionConfig
    escape: EscapeConfig
    loop: LoopConfig
    floor: FloorConfig
    force_closure: ForceClosureConfig
    internal: InternalConfig

    @property
    def cache_path(self) -> Path | None:
        """Absolute sphere-cache directory, or None when caching is off."""
        d = self.decomposition.cache_dir
        if not d:
            return None
        return Path(d)


def load_collision_config(path: str | Path) -> CollisionConfig:
    """Load a collision file (``config/collision.yaml``) into a :class:`CollisionConfig`."""
    return load_dataclass(CollisionConfig, path)
