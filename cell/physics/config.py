"""Typed configuration of the physics cell: ``config/physics.yaml``."""

from __future__ import annotations

import dataclasses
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
    pad_friction: tuple[float, float, float]    # the inner (external-grasp) pad tiles
    pad_grid: int                               # inner pad: pad_grid tiles across the width ...
    pad_rows: int                               # ... in this many rows along the finger's length
    outer_pad_friction: tuple[float, float, float]  # the outer (internal-grasp) pad tiles
    outer_pad_grid: int                         # outer pad: outer_pad_grid tiles across the width (chords of the rounded face)
    outer_pad_rows: int                         # ... in this many rows along the finger's length
    pad_solref: tuple[float, float]
    pad_solimp: tuple[float, float, float, float, float]
    finger_friction: tuple[float, float, float]
    contact_dim: int


@dataclass(frozen=True)
class TablePhysicsConfig:
    shape: str  # "box" (the slab) or "plane" (its top face as a half-space: cheaper part-table contacts)
    size: tuple[float, float, float]
    center_xy: tuple[float, float]
    friction: tuple[float, float, float]


@dataclass(frozen=True)
class ObstacleConfig:
    """A fixed box in the cell besides the table (a fixture, a fence post, a tray), base frame."""

    name: str
    center: tuple[float, float, float]  # [m] box centre in the robot base frame
    size: tuple[float, float, float]    # [m] full extents along the box's own x, y, z
    rpy: tuple[float, float, float]     # [rad] box orientation in base (URDF roll-pitch-yaw)


@dataclass(frozen=True)
class PartPhysicsConfig:
    friction: tuple[float, float, float]
    contact_dim: int
    density: float
    masses: dict[str, float]


@dataclass(frozen=True)
class DecompositionOverride:
    """Settings of :class:`DecompositionConfig` that differ for a family of parts."""

    threshold: float
    max_faces: int
    max_refinements: int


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
    # faithfulness: the pieces' surface may lie at most max_outward_m outside the mesh (the
    # outward_quantile of outward_samples points on the pieces); else CoACD runs again with its
    # threshold x refine_factor, at most max_refinements times (cell.physics.hulls.decompose)
    max_outward_m: float
    outward_quantile: float
    outward_samples: int
    refine_factor: float
    max_refinements: int
    # part-name prefix -> settings for that family (the longest matching prefix applies)
    overrides: dict[str, DecompositionOverride]

    def for_part(self, name: str) -> "DecompositionConfig":
        """The settings for part ``name``: these, with the override of the longest prefix of
        ``name`` in ``overrides`` applied (``overrides`` emptied: the result is what runs)."""
        hits = [k for k in self.overrides if name.startswith(k)]
        if not hits:
            return dataclasses.replace(self, overrides={})
        o = self.overrides[max(hits, key=len)]
        return dataclasses.replace(self, threshold=o.threshold, max_faces=o.max_faces,
                                   max_refinements=o.max_refinements, overrides={})


@dataclass(frozen=True)
class SolverConfig:
    timestep: float
    integrator: str
    cone: str
    iterations: int
    tolerance: float
    # Newton's line search and the convex collision (GJK / EPA) of MuJoCo's native CCD (session
    # 19): stated at MuJoCo's defaults, the values main compiled with
    ls_iterations: int
    ls_tolerance: float
    ccd_iterations: int
    ccd_tolerance: float
    noslip_iterations: int
    impratio: float
    solref: tuple[float, float]
    solimp: tuple[float, float, float, float, float]
    gravity: tuple[float, float, float]
    max_hull_vertices: int
    disable: tuple[str, ...]
    enable: tuple[str, ...]
    # MuJoCo's island sleeping during place and a pick (never while settling): the part at rest,
    # untouched, may sleep (no table contacts solved) only while every robot geom is farther than
    # sleep_wake_distance_m from it; then sleeping is switched off for the rest of the pick, so
    # every contact with the part is solved awake (sessions 16-17, PickSimulator._wake_guard)
    pick_sleep: bool
    sleep_tolerance: float  # [m/s, rad/s] MuJoCo's opt.sleep_tolerance
    sleep_wake_distance_m: float  # [m] bounding-box distance robot geom - part piece that wakes the part
    # the gate of place (session 18, PickSimulator._sleep_gate): the part sleeps only if it rests on
    # at least this many table contacts (where sleeping pays) ...
    sleep_min_table_contacts: int
    sleep_support_margin_m: float  # [m] ... with its centre of mass this far inside their convex hull
    # MuJoCo's multi-point convex contacts (multiccd) in the held phases of an external grasp, from
    # the close on (session 20, PickSimulator.run_pick): False = one contact point per (pad tile,
    # part piece) pair there, as the tiles' torsion rule assumes; before the close, in internal
    # grasps and everywhere else the model's own setting
    external_grip_multiccd: bool


@dataclass(frozen=True)
class SettleConfig:
    drop_height: float
    max_time: float
    rest_speed: float
    rest_time: float
    attempts: int
    place_time: float
    # session 21 (PickSimulator._rest_stable): a rest is accepted only when it is stable; an
    # unstable one (balanced on an edge, a rim or one point) settles on (no random draw)
    stable_check: bool
    stable_support_margin_m: float  # [m] centre of mass this far inside the table contacts' hull: stable at once
    stable_time: float  # [s] else: released there at rest (as place does) for this long ...
    stable_max_m: float  # [m] ... and it must move less than this ...
    stable_max_deg: float  # [deg] ... and turn less than this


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
    unstable_speed: float  # [m/s] the part faster than this = the simulation failed (physics_unstable)


@dataclass(frozen=True)
class BoreCarveConfig:
    """Known bores cut out of the part's convex pieces (:func:`cell.physics.hulls.carve_bores`)."""

    enabled: bool
    carve_sag_m: float
    carve_radius_margin_m: float
    carve_end_margin_m: float
    carve_min_sectors: int
    carve_min_piece_m3: float
    carve_surface_samples: int
    # [m] session 19: the stacked chord-cut sectors of one angle split this far behind the chord
    # into wall slabs, merged where their union is convex (None: off; carve_bores)
    merge_slab_m: float | None
    merge_max_outward_m: float  # [m] a merged slab may reach at most this farther outside the mesh than its slabs
    merge_samples: int  # surface points of a merged slab checked against the mesh
    # [m] session 20: per bore sector one wall prism this deep from the mesh's own wall, the
    # robot's contacts only, where the mesh is solid behind (None: off; carve_bores_split)
    wall_prism_m: float | None
    wall_max_outward_m: float  # [m] no point of a wall prism may lie farther than this outside the mesh
    wall_grid_m: float  # [m] the lattice spacing over a prism's volume checked against the mesh
    wall_min_run_m: float  # [m] a prism is made only where its solid run along the bore is at least this long
    wall_box: bool  # the wall as a MuJoCo box with the prism's face (else the prism as a convex mesh)
    # session 21: a solid run over the whole carved span makes a prism even when shorter than
    # wall_min_run_m (a bore shallower than the pad)
    wall_whole_span: bool


@dataclass(frozen=True)
class FaceSlabConfig:
    """Flat faces of the mesh that CoACD split into coplanar pieces, met by the robot as one
    merged slab per face from the close on (:func:`cell.physics.hulls.face_slabs`; session 21)."""

    slab_m: float | None  # [m] the slab's depth behind the face (None: off, the robot meets the pieces)
    min_face_area_m2: float  # [m^2] a piece's facet smaller than this is not a face to merge
    on_surface_m: float  # [m] a facet's centroid within this of the mesh's surface lies on it
    coplanar_deg: float  # [deg] facets' normals within this are one plane ...
    coplanar_offset_m: float  # [m] ... and their offsets within this
    max_outward_m: float  # [m] a merged slab's face points farther outside the mesh must lie in its slabs; none farther out than its slabs + this
    samples: int  # surface points of a merged slab checked against the mesh


@dataclass(frozen=True)
class PathCheckConfig:
    stride: int
    part_table_tolerance: float
    screen_clearance_m: float | None  # [m] batch box screening before MuJoCo (cell.physics.pathcheck.first_collision); None: off


@dataclass(frozen=True)
class BenchConfig:
    """``cell bench pick``: where the parts are placed and which demos are reachable."""

    region_x: tuple[float, float]
    region_y: tuple[float, float]
    max_approach_deg: float
    # --samples N draws at most this x N (demo, placement) pairs per object (skipped pairs are
    # drawn again): a part that rarely lies with its demonstrated approach from above (a pipe
    # on its side) needs many draws for N executed samples
    max_draws_per_sample: int
    # [m] an internal-grasp part is benched only when the closed finger pair clears its bore by
    # at least this per side (else demo_refused:hole_too_tight)
    internal_entry_clearance_m: float


@dataclass(frozen=True)
class PhysicsConfig:
    """``config/physics.yaml``."""

    robot: RobotPhysicsConfig
    gripper: GripperPhysicsConfig
    table: TablePhysicsConfig
    part: PartPhysicsConfig
    decomposition: DecompositionConfig
    bore_carve: BoreCarveConfig
    face_slab: FaceSlabConfig
    solver: SolverConfig
    settle: SettleConfig
    evaluate: EvaluateConfig
    path_check: PathCheckConfig
    bench: BenchConfig
    obstacles: list[ObstacleConfig]  # in the physics model and the arm-path check

    def __post_init__(self):
        s = self.solver
        if s.timestep <= 0 or s.solref[0] < 2 * s.timestep:
            raise ConfigError("physics.solver: timestep must be > 0 and solref[0] >= 2 timesteps")
        if min(s.iterations, s.ls_iterations, s.ccd_iterations) < 1 or min(s.tolerance, s.ls_tolerance, s.ccd_tolerance) <= 0:
            raise ConfigError("physics.solver: iterations, ls_iterations and ccd_iterations must be >= 1, "
                              "tolerance, ls_tolerance and ccd_tolerance > 0")
        if self.table.shape not in ("box", "plane"):
            raise ConfigError("physics.table.shape must be 'box' or 'plane'")
        if self.gripper.grip_force <= 0:
            raise ConfigError("physics.gripper.grip_force must be > 0")
        if min(self.gripper.pad_grid, self.gripper.pad_rows, self.gripper.outer_pad_grid, self.gripper.outer_pad_rows) < 1:
            raise ConfigError("physics.gripper: pad_grid, pad_rows, outer_pad_grid and outer_pad_rows must be >= 1")
        if self.gripper.contact_dim not in (1, 3, 4, 6):
            raise ConfigError("physics.gripper.contact_dim must be 1, 3, 4 or 6")
        if any(min(o.size) <= 0 for o in self.obstacles) or len({o.name for o in self.obstacles}) != len(self.obstacles):
            raise ConfigError("physics.obstacles: every box needs a unique name and positive sizes")
        fs = self.face_slab
        if fs.slab_m is not None and (fs.slab_m <= 0 or fs.samples < 1 or min(fs.coplanar_deg, fs.coplanar_offset_m,
                                                                             fs.on_surface_m, fs.max_outward_m) < 0):
            raise ConfigError("physics.face_slab: slab_m must be > 0 (or null), samples >= 1, the tolerances >= 0")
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
