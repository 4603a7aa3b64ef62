"""Service configuration (``config/cell.yaml``) as frozen dataclasses."""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path

from cell.config import load_dataclass

from .localiser import FastPathConfig


@dataclass(frozen=True)
class BusConfig:
    """Zenoh session of the service."""

    mode: str = "peer"  # "peer" listens itself; "client" connects to a zenohd router
    listen: str = "tcp/127.0.0.1:7447"
    connect: tuple[str, ...] = ()
    multicast_scouting: bool = False


@dataclass(frozen=True)
class AuthConfig:
    """Zenoh user/password authentication and the access-control principals.

    ``dictionary_file`` lists ``user:password`` lines accepted by the service's session;
    ``user``/``password_file`` is the service's own principal when it connects to a router.
    """

    enabled: bool = False
    dictionary_file: str = ""
    user: str = "cell"
    password_file: str = ""
    command_principals: tuple[str, ...] = ("pendant", "mes")
    read_principals: tuple[str, ...] = ("viewer",)


@dataclass(frozen=True)
class PendantConfig:
    port: int = 8080


@dataclass(frozen=True)
class JobsConfig:
    auto_start: bool = True
    max_queue: int = 100
    max_payload_bytes: int = 1_048_576
    progress_min_interval_s: float = 0.1


@dataclass(frozen=True)
class SimConfig:
    """The built-in simulated cell: a procedural part presented on a table by a (simulated)
    feeder, the perception area's sim RGB-D camera, and a simulated robot controller.

    ``part_pose`` is the feeder's nominal placement (x, y [m] in the robot base frame, yaw about
    the table normal [rad]); each new part lands within ``part_jitter`` (±x, ±y [m], ±yaw [rad],
    uniform) of it. The table frame of the sim camera (``config/camera.yaml`` ``camera2base``)
    has its origin at the nominal position on the table top, ``table_z`` in the base frame.
    """

    object: str = "builtin_mug"
    seed: int = 0
    table_z: float = -0.33
    part_pose: tuple[float, float, float] = (0.42, 0.0, 0.0)
    part_jitter: tuple[float, float, float] = (0.01, 0.01, 0.1)
    camera: str = "camera.yaml"  # sim camera intrinsics, noise and pose (its ``sim`` section)
    dt: float = 0.008
    time_scale: float = 1.0  # 1 = the controller runs in real time; < 1: as fast as the CPU allows
    robot: str = "sim"  # robot backend for the execute stage: "sim" or "stream_motion"
    # The simulated controller runs in this process and shares the GIL with the pipeline, so a
    # few cycles without a status mean a busy interpreter, not a lost controller; a real
    # controller keeps driver.yaml's threshold.
    lost_cycles: int = 25


@dataclass(frozen=True)
class HardwareConfig:
    """The hardware cell (``cell serve`` without ``--sim``): the camera backend of ``camera``
    (``config/camera.yaml``: backend, its settings, ``camera2base`` = camera -> robot base), the
    robot driver of ``driver`` (``config/driver.yaml``), and the parts: the meshes [m] of
    ``objects_dir`` (object id = file stem; ``objects`` selects some, empty = all), each standing
    on z = 0 of its frame.

    ``table_z`` is the table top in the robot base frame [m]; ``part_pose`` the nominal placement
    of a part on it (x, y [m] base frame, yaw [rad]), from which ICP re-localises first.
    """

    camera: str = "camera.yaml"
    driver: str = "driver.yaml"
    objects_dir: str = "data/objects"
    objects: tuple[str, ...] = ()
    table_z: float = -0.33
    part_pose: tuple[float, float, float] = (0.42, 0.0, 0.0)


@dataclass(frozen=True)
class GraspStageConfig:
    """Acceptance of a planned grasp by the service."""

    require_force_closure: bool = True  # a collision-free grasp without force closure fails the job


@dataclass(frozen=True)
class CellConfig:
    cell_id: str = "cell1"
    bus: BusConfig = field(default_factory=BusConfig)
    db: str = "out/cell.db"
    pendant: PendantConfig = field(default_factory=PendantConfig)
    auth: AuthConfig = field(default_factory=AuthConfig)
    jobs: JobsConfig = field(default_factory=JobsConfig)
    sim: SimConfig = field(default_factory=SimConfig)
    hardware: HardwareConfig = field(default_factory=HardwareConfig)
    localise: FastPathConfig = field(default_factory=FastPathConfig)
    grasp: GraspStageConfig = field(default_factory=GraspStageConfig)


def load_cell_config(path: str | Path = "cell.yaml") -> CellConfig:
    """Load ``config/cell.yaml`` (or another file) into :class:`CellConfig`."""
    return load_dataclass(CellConfig, path)


def with_overrides(cfg: CellConfig, **kw) -> CellConfig:
    """Copy of ``cfg`` with nested fields replaced: ``with_overrides(c, bus__listen="tcp/...")``."""
    nested: dict[str, dict] = {}
    top = {}
    for k, v in kw.items():
        if "__" in k:
            a, b = k.split("__", 1)
            nested.setdefault(a, {})[b] = v
        else:
            top[k] = v
    for a, sub in nested.items():
        top[a] = replace(getattr(cfg, a), **sub)
    return replace(cfg, **top)
