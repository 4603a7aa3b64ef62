"""Typed configuration of the physics cell: ``config/physics.yaml``."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from cell.config import ConfigPath, load_dataclass
from cell.errors import ConfigError

REPO_ROOT = Path(__file__).resolve().parents[2]


@dataclass(frozen=True)
class RobotPhysicsConfig:
    """The arm: URDF, stated link masses [kg], joint servo gains and armature (J1..J6)."""

    urdf: ConfigPath
    link_masses: dict[str, float]
    kp: tuple[float, float, float, float, float, float]
    kv: tuple[float, float, float, float, float, float]
    armature: tuple[float, float, float, float, float, float]
    gravity_compensation: bool


@dataclass(frozen=True)
class GripperPhysicsConfig:
    """The force-limited parallel gripper (geometry from ``config/gripper.yaml``)."""

    grip_force: float
    finger_kp: float
    close_overtravel: float
    finger_damping: float
    finger_armature: float
    finger_mass: float
    palm_mass: float
    open_margin: float
    pad_thickness: float
    pad_friction: tuple[float, float, float]
    pad_grid: int
    pad_solref: tuple[float, float]
    pad_solimp: tuple[float, float, float, float, float]
    finger_friction: tuple[float, float, float]
    contact_dim: int


@dataclass(frozen=True)
class TablePhysicsConfig:
    size: tuple[float, float, float]
    center_xy: tuple[float, float]
    friction: tuple[float, float, float]


@dataclass(frozen=True)
class PartPhysicsConfig:
    friction: tuple[float, float, float]
    contact_dim: int
    density: float
    masses: dict[str, float]


@dataclass(frozen=True)
class DecompositionConfig:
    """CoACD convex decomposition of non-convex parts, cached per mesh."""

    cache_dir: ConfigPath  # "" disables the cache
    convex_ratio: float
    threshold: float
    max_convex_hull: int
    preprocess_mode: str
    preprocess_resolution: int
    resolution: int
    mcts_nodes: int
    mcts_iterations: int
    mcts_max_depth: int
    max_faces: int
    seed: int


@dataclass(frozen=True)
class SolverConfig:
    timestep: float
    integrator: str
    cone: str
    iterations: int
    tolerance: float
    noslip_iterations: int
    impratio: float
    solref: tuple[float, float]
    solimp: tuple[float, float, float, float, float]
    gravity: tuple[float, float, float]
    max_hull_vertices: int
    disable: tuple[str, ...]


@dataclass(frozen=True)
class SettleConfig:
    drop_height: float
    max_time: float
    rest_speed: float
    rest_time: float
    attempts: int
    place_time: float


@dataclass(frozen=True)
class EvaluateConfig:
    hold_time: float
    slip_max_m: float
    slip_max_deg: float
    knock_m: float
    knock_deg: float
    held_window: float
    penetration_m: float
    joint_limit_slack: float
    table_contact_force: float


@dataclass(frozen=True)
class PathCheckConfig:
    stride: int
    part_table_tolerance: float


@dataclass(frozen=True)
class BenchConfig:
    """``cell bench pick``: where the parts are placed and which demos are reachable."""

    region_x: tuple[float, float]
    region_y: tuple[float, float]
    max_approach_deg: float


@dataclass(frozen=True)
class PhysicsConfig:
    """``config/physics.yaml``."""

    robot: RobotPhysicsConfig
    gripper: GripperPhysicsConfig
    table: TablePhysicsConfig
    part: PartPhysicsConfig
    decomposition: DecompositionConfig
    solver: SolverConfig
    settle: SettleConfig
    evaluate: EvaluateConfig
    path_check: PathCheckConfig
    bench: BenchConfig

    def __post_init__(self):
        s = self.solver
        if s.timestep <= 0 or s.solref[0] < 2 * s.timestep:
            raise ConfigError("physics.solver: timestep must be > 0 and solref[0] >= 2 timesteps")
        if self.gripper.grip_force <= 0:
            raise ConfigError("physics.gripper.grip_force must be > 0")
        if self.gripper.contact_dim not in (1, 3, 4, 6):
            raise ConfigError("physics.gripper.contact_dim must be 1, 3, 4 or 6")
        if self.part.density <= 0 or any(m <= 0 for m in self.part.masses.values()):
            raise ConfigError("physics.part: density and masses must be > 0")

    def mass_of(self, name: str) -> float | None:
        """The published mass of part ``name`` [kg], or None (then ``part.density`` applies)."""
        return self.part.masses.get(name)


def resolve(path: str) -> Path:
    """A configured path as a :class:`~pathlib.Path` (the loader made it absolute, see :mod:`cell.config`)."""
    return Path(path)


def load_physics_config(path: str | Path) -> PhysicsConfig:
    """Load a physics file (``config/physics.yaml``)."""
    return load_dataclass(PhysicsConfig, path)
