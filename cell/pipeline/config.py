"""The stages' configuration (``config/cell.yaml`` ``sim``, ``hardware``, ``grasp``) as frozen
dataclasses; :class:`cell.service.config.CellConfig` holds them."""

from __future__ import annotations

from dataclasses import dataclass

from cell.config import ConfigPath
from cell.grasp.variant_config import ApproachTiltConfig, FinalLeverConfig, InternalEntryConfig, SymmetricPlanConfig


@dataclass(frozen=True)
class SimConfig:
    """The built-in simulated cell: a procedural part presented on a table by a (simulated)
    feeder, the perception area's sim RGB-D camera, and a simulated robot controller.

    ``part_pose`` is the feeder's nominal placement (x, y [m] in the robot base frame, yaw about
    the table normal [rad]); each new part lands within ``part_jitter`` (±x, ±y [m], ±yaw [rad],
    uniform) of it. The table frame of the sim camera (``config/camera.yaml`` ``camera2base``)
    has its origin at the nominal position on the table top, ``table_z`` in the base frame.

    ``table_z`` and ``part_pose`` (``workspace``), ``camera`` and ``driver`` (``files``) and ``dt``
    (``driver.yaml`` ``cycle_s``) are not keys of ``sim``: :func:`cell.configs.load_all` passes
    them in from their owners.
    """

    object: str
    seed: int
    table_z: float
    part_pose: tuple[float, float, float]
    part_jitter: tuple[float, float, float]
    camera: ConfigPath  # sim camera intrinsics, noise and pose (its ``sim`` section)
    driver: ConfigPath  # driver.yaml: the driver settings of the execute stage
    dt: float  # the control cycle [s]
    time_scale: float  # 1 = the controller runs in real time; < 1: as fast as the CPU allows
    robot: str  # robot backend for the execute stage: "sim" or "stream_motion"
    arm: str  # the arm behind the simulated controller: "physics" (MuJoCo cell) or "replay"
    drop: str  # physics: a new part is dropped "upright" (the feeder's orientation) or from a "random" one
    drop_tilt_deg: float  # upright drops: tilted by up to this about a random horizontal axis [deg]
    # The simulated controller runs in this process and shares the GIL with the pipeline, so a
    # few cycles without a status mean a busy interpreter, not a lost controller; a real
    # controller keeps driver.yaml's threshold.
    lost_cycles: int


@dataclass(frozen=True)
class HardwareConfig:
    """The hardware cell (``cell serve`` without ``--sim``): the camera backend of ``camera``
    (``config/camera.yaml``: backend, its settings, ``camera2base`` = camera -> robot base), the
    robot driver of ``driver`` (``config/driver.yaml``), and the parts: the meshes [m] of
    ``objects_dir`` (object id = file stem; ``objects`` selects some, empty = all), each standing
    on z = 0 of its frame.

    ``table_z`` is the table top in the robot base frame [m]; ``part_pose`` the nominal placement
    of a part on it (x, y [m] base frame, yaw [rad]), from which ICP re-localises first. Those
    two (``workspace``) and ``camera``, ``driver`` (``files``) are passed in by the loader.
    """

    camera: ConfigPath
    driver: ConfigPath
    objects_dir: ConfigPath
    objects: tuple[str, ...]
    path_check: bool  # check every planned trajectory on a kinematic cell model (config/physics.yaml)
    table_z: float
    part_pose: tuple[float, float, float]


@dataclass(frozen=True)
class GraspStageConfig:
    """Acceptance of a planned grasp by the service."""

    require_force_closure: bool  # a collision-free grasp without force closure fails the job
    approach_tilt: ApproachTiltConfig  # a steep mapped demo approach tilted toward the table normal (cell.grasp.variants)
    symmetric: SymmetricPlanConfig  # the demo planned on the localised pose's best symmetric equivalent
    internal_entry: InternalEntryConfig  # an internal grasp's grasp point raised toward the bore's mouth (cell.grasp.variants)
    final_lever: FinalLeverConfig  # the final grasp's lever about the centre of mass judged, re-planned slid toward it (cell.grasp.variants)
    reach_yaws_deg: tuple[float, ...]  # an instance in clutter is reachable if a straight-down TCP over it has IK at one of these yaws [deg]
