"""Service configuration (``config/cell.yaml``) as frozen dataclasses."""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path

from cell.config import load_dataclass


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
    """The built-in simulated cell: sim robot, sim camera, one object on a table, one demo."""

    object: str = "sim_soup_can"
    seed: int = 0
    table_z: float = -0.33
    camera_height: float = 0.7
    camera_noise: float = 0.001
    camera_points: int = 6000
    pose_x: tuple[float, float] = (0.38, 0.46)
    pose_y: tuple[float, float] = (-0.08, 0.08)
    dt: float = 0.008
    time_scale: float = 1.0  # 1 = real time; 0.1 = streaming 10x faster than real time
    pregrasp_offset: float = 0.10
    lift_height: float = 0.10
    post_rotate_angle: float = 1.5708
    vel_scale: float = 0.5
    robot: str = "sim"  # robot backend for the execute stage: "sim" or "stream_motion"


@dataclass(frozen=True)
class CellConfig:
    cell_id: str = "cell1"
    bus: BusConfig = field(default_factory=BusConfig)
    db: str = "out/cell.db"
    pendant: PendantConfig = field(default_factory=PendantConfig)
    auth: AuthConfig = field(default_factory=AuthConfig)
    jobs: JobsConfig = field(default_factory=JobsConfig)
    sim: SimConfig = field(default_factory=SimConfig)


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
