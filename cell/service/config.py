"""Service configuration (``config/cell.yaml``) as frozen dataclasses."""

from __future__ import annotations

from dataclasses import dataclass, replace

from cell.config import ConfigPath
from cell.pipeline.config import GraspStageConfig, HardwareConfig, SimConfig

from cell.perception.part_localiser import FastPathConfig


@dataclass(frozen=True)
class BusConfig:
    """Zenoh session of the service."""

    mode: str  # "peer" listens itself; "client" connects to a zenohd router
    listen: str
    connect: tuple[str, ...]
    multicast_scouting: bool
    shared_memory: bool  # Zenoh's shared-memory transport (a 16 MB pool per session)
    api_workers: int  # threads answering queries other than cmd/stop and cmd/abort
    # a second endpoint answering only ``state``, on Zenoh's lowlatency transport ("" = none;
    # peer mode only; docs/service.md "The state endpoint"); its replies are at most
    # ``state_max_reply_bytes`` (the lowlatency transport cannot fragment: a larger message
    # closes the link), a larger snapshot is refused by name (``state_too_large``)
    state_listen: str
    state_max_reply_bytes: int


@dataclass(frozen=True)
class AuthConfig:
    """Zenoh user/password authentication, the access-control principals and request proofs.

    ``dictionary_file`` lists ``user:password`` lines: accepted by the service's session (peer
    mode) and, in both modes, the keys the service verifies request proofs with
    (``cell.service.auth``); ``user``/``password_file`` is the service's own principal when it
    connects to a router. ``pendant_principal`` is the one user that may name an ``operator``
    (recorded as ``pendant:<operator>``) and send ``pendant/heartbeat``. A request proof older
    or newer than ``request_max_age_s`` [s] on the service's clock is refused (``auth_stale``).
    """

    enabled: bool
    dictionary_file: ConfigPath
    user: str
    password_file: ConfigPath
    command_principals: tuple[str, ...]
    read_principals: tuple[str, ...]
    pendant_principal: str
    request_max_age_s: float


@dataclass(frozen=True)
class PendantConfig:
    port: int


@dataclass(frozen=True)
class JobsConfig:
    auto_start: bool
    max_queue: int
    max_payload_bytes: int
    progress_min_interval_s: float
    release_heap_after_job: bool
    release_heap_idle_s: float


@dataclass(frozen=True)
class ControlConfig:
    """Point of control and the executor's supervision (``config/cell.yaml`` ``control``).

    ``initial_mode`` / ``initial_owner`` apply to a new database only (afterwards the persisted
    control is restored); an empty owner means nobody may start motion until a principal takes
    control. ``pendant_timeout_s``: in ``local`` mode the cell stops (reason ``pendant_lost``) when
    no pendant heartbeat arrived for this long while the arm moves. ``monitor_period_s``: the
    monitor thread's tick (settles ``stopping``/``aborting`` once the arm is at rest, supervises
    the workers, runs the pendant watchdog). ``call_timeout_s``: the longest an API call waits
    for the state machine before it answers ``busy``. ``journal_batch``: at most this many
    journal items (transitions, events, publications) are committed in one transaction.
    """

    initial_mode: str  # "local" (pendant) | "remote" (MES)
    initial_owner: str
    pendant_timeout_s: float
    monitor_period_s: float
    call_timeout_s: float
    journal_batch: int


@dataclass(frozen=True)
class StoreConfig:
    """SQLite store (``config/cell.yaml`` ``store``).

    ``busy_timeout_s``: a write that cannot get the database for this long is a storage failure
    (the cell stops and goes to ``fault``, ``storage_error``). The event table keeps at most
    ``event_retention_rows`` rows and none older than ``event_retention_days``; the store prunes
    every ``retention_check_every`` events.
    """

    busy_timeout_s: float
    event_retention_rows: int
    event_retention_days: float
    retention_check_every: int


@dataclass(frozen=True)
class FilesConfig:
    """``cell.yaml`` ``files``: the other config files of the cell (relative to ``cell.yaml``)."""

    gripper: ConfigPath
    planner: ConfigPath
    robot: ConfigPath
    motion: ConfigPath
    collision: ConfigPath
    driver: ConfigPath
    camera: ConfigPath
    perception: ConfigPath
    physics: ConfigPath
    pendant: ConfigPath
    clutter: ConfigPath
    splits: ConfigPath


@dataclass(frozen=True)
class WorkspaceConfig:
    """The table top in the robot base frame and the nominal part placement on it."""

    table_z: float  # [m]
    part_pose: tuple[float, float, float]  # x, y [m] (base frame), yaw [rad]


@dataclass(frozen=True)
class CellConfig:
    """``config/cell.yaml``: every section and key is required (the values live in the YAML).

    Load it with :func:`cell.configs.load_all` (which passes in the facts other files own).
    """

    cell_id: str
    files: FilesConfig
    workspace: WorkspaceConfig
    bus: BusConfig
    db: ConfigPath
    pendant: PendantConfig
    auth: AuthConfig
    jobs: JobsConfig
    control: ControlConfig
    store: StoreConfig
    sim: SimConfig
    hardware: HardwareConfig
    localise: FastPathConfig
    grasp: GraspStageConfig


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
