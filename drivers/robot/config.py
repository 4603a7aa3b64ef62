"""Typed driver configuration (``config/driver.yaml``) as frozen dataclasses."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from cell.config import load_dataclass
from cell.errors import ConfigError

BACKENDS = ("sim", "stream_motion", "rmi")


@dataclass(frozen=True)
class GripperIoConfig:
    wr_io_type: int = 2
    do_open: int = 1
    do_close: int = 2
    hold_cycles: int = 3


@dataclass(frozen=True)
class StreamMotionConfig:
    host: str = "127.0.0.1"
    port: int = 60015
    version: int = 1
    j23_factor: float = 1.0
    lost_cycles: int = 3
    connect_timeout_s: float = 1.0
    limit_timeout_s: float = 0.2
    limit_retries: int = 3
    stop_before_start: bool = True
    limit_column: str = "full_payload"
    axes: int = 6


@dataclass(frozen=True)
class SimBackendConfig:
    j23_factor: float = 1.0
    realtime: bool = False
    lost_cycles: int = 3


@dataclass(frozen=True)
class RmiConfig:
    host: str = "127.0.0.1"
    port: int = 16001
    j23_factor: float = 1.0
    timeout_s: float = 2.0
    group_mask: int = 1


@dataclass(frozen=True)
class J519SimConfig:
    host: str = "127.0.0.1"
    port: int = 60015
    cycle_ms: float = 8.0
    late_cycles: int = 5
    seq_window: int = 10
    first_position_tol_deg: float = 1.0
    spin_s: float = 0.0005
    alarm_repeat_cycles: int = 25
    max_cartesian_speed: int = 2000
    full_payload_derate: float = 0.8
    vel_deg_s: tuple[float, ...] = (450.0, 380.0, 520.0, 550.0, 545.0, 1000.0)
    acc_deg_s2: tuple[float, ...] = (2000.0, 1800.0, 2400.0, 2800.0, 2800.0, 4500.0)
    jerk_deg_s3: tuple[float, ...] = (20000.0, 18000.0, 24000.0, 28000.0, 28000.0, 45000.0)
    lower_deg: tuple[float, ...] = (-170.0, -100.0, -215.0, -190.0, -125.0, -360.0)
    upper_deg: tuple[float, ...] = (170.0, 145.0, 305.0, 190.0, 125.0, 360.0)
    initial_deg: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, -90.0, 0.0)
    limit_rel_tol: float = 1.0e-3


@dataclass(frozen=True)
class RmiSimConfig:
    host: str = "127.0.0.1"
    port: int = 16001
    data_port: int = 0
    major_version: int = 5
    minor_version: int = 0


@dataclass(frozen=True)
class DriverConfig:
    backend: str = "sim"
    cycle_ms: float = 8.0
    start_tolerance_rad: float = 1.0e-3
    standstill_tolerance_deg: float = 0.01
    standstill_cycles: int = 3
    settle_timeout_s: float = 2.0
    ready_timeout_s: float = 1.0
    limit_rel_tol: float = 1.0e-3
    plan_margin: float = 0.9
    gripper: GripperIoConfig = GripperIoConfig()
    stream_motion: StreamMotionConfig = StreamMotionConfig()
    sim: SimBackendConfig = SimBackendConfig()
    rmi: RmiConfig = RmiConfig()
    j519_sim: J519SimConfig = J519SimConfig()
    rmi_sim: RmiSimConfig = RmiSimConfig()

    @property
    def cycle_s(self) -> float:
        return self.cycle_ms / 1000.0

    def __post_init__(self) -> None:
        if self.backend not in BACKENDS:
            raise ConfigError(f"driver.backend must be one of {BACKENDS}, got {self.backend!r}")
        if self.cycle_ms not in (4.0, 8.0):
            raise ConfigError(f"driver.cycle_ms must be 4 or 8, got {self.cycle_ms}")
        if abs(self.gripper.do_open - self.gripper.do_close) >= 16:
            raise ConfigError("gripper.do_open and do_close must lie within one 16-bit I/O word")
        if self.stream_motion.limit_column not in ("full_payload", "no_payload"):
            raise ConfigError("stream_motion.limit_column must be full_payload or no_payload")
        s = self.j519_sim
        for name in ("vel_deg_s", "acc_deg_s2", "jerk_deg_s3", "lower_deg", "upper_deg",
                     "initial_deg"):
            if len(getattr(s, name)) != 6:
                raise ConfigError(f"j519_sim.{name} needs 6 values")


def load_driver_config(path: str = "driver.yaml", **overrides) -> DriverConfig:
    """Load ``config/driver.yaml`` (or ``path``); keyword overrides replace top-level fields.

    Nested sections can be overridden with ``section={"key": value}``.
    """
    cfg = load_dataclass(DriverConfig, path)
    return override(cfg, **overrides)


def override(cfg: DriverConfig, **overrides) -> DriverConfig:
    """A copy of ``cfg`` with top-level fields or (dict) nested sections replaced."""
    changes = {}
    for key, value in overrides.items():
        current = getattr(cfg, key)
        if dataclasses.is_dataclass(current) and isinstance(value, dict):
            value = dataclasses.replace(current, **value)
        changes[key] = value
    return dataclasses.replace(cfg, **changes)
