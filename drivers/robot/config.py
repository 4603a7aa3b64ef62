"""Typed driver configuration (``config/driver.yaml``) as frozen dataclasses.

Only the dataclasses and their checks live here; the cell loads the YAML into them
(``cell.hardware.load_driver_config``), so the drivers depend on nothing in ``cell``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from drivers.errors import ConfigError

BACKENDS = ("sim", "stream_motion", "rmi")


@dataclass(frozen=True)
class GripperIoConfig:
    wr_io_type: int
    do_open: int
    do_close: int
    hold_cycles: int


@dataclass(frozen=True)
class StreamMotionConfig:
    host: str
    port: int
    version: int
    lost_cycles: int
    connect_timeout_s: float
    limit_timeout_s: float
    limit_retries: int
    stop_before_start: bool
    limit_column: str
    axes: int
    clock_scale: float  # controller s per wall s: 1 on hardware (only a loopback simulator may differ)


@dataclass(frozen=True)
class SimBackendConfig:
    realtime: bool
    lost_cycles: int
    clock_scale: float  # with realtime: controller s per wall s (> 1: faster than real time)


@dataclass(frozen=True)
class RmiConfig:
    host: str
    port: int
    timeout_s: float
    group_mask: int


@dataclass(frozen=True)
class J519SimConfig:
    host: str
    port: int
    cycle_ms: float  # the driver's cycle_s (passed in by the loader, not a key of j519_sim)
    late_cycles: int
    seq_window: int
    first_position_tol_deg: float
    spin_s: float
    alarm_repeat_cycles: int
    max_cartesian_speed: int
    full_payload_derate: float
    vel_deg_s: tuple[float, ...]
    acc_deg_s2: tuple[float, ...]
    jerk_deg_s3: tuple[float, ...]
    lower_deg: tuple[float, ...]
    upper_deg: tuple[float, ...]
    initial_deg: tuple[float, ...]
    limit_rel_tol: float
    clock_scale: float  # simulated controller s per wall s (> 1: faster than real time)


@dataclass(frozen=True)
class RmiSimConfig:
    host: str
    port: int
    data_port: int
    major_version: int
    minor_version: int


@dataclass(frozen=True)
class DriverConfig:
    """``config/driver.yaml``: every section and key is required (the values live in the YAML)."""

    backend: str
    cycle_s: float  # the control cycle, the one key of this fact in the cell's configuration
    j23_factor: float  # FANUC J3 = URDF J3 - j23_factor * J2, for every backend
    start_tolerance_rad: float
    standstill_tolerance_deg: float
    standstill_cycles: int
    settle_timeout_s: float
    ready_timeout_s: float
    limit_rel_tol: float
    plan_margin: float
    gripper: GripperIoConfig
    stream_motion: StreamMotionConfig
    sim: SimBackendConfig
    rmi: RmiConfig
    j519_sim: J519SimConfig
    rmi_sim: RmiSimConfig

    @property
    def cycle_ms(self) -> float:
        return self.cycle_s * 1000.0

    def __post_init__(self) -> None:
        if self.backend not in BACKENDS:
            raise ConfigError(f"driver.backend must be one of {BACKENDS}, got {self.backend!r}")
        if self.cycle_s not in (0.004, 0.008):
            raise ConfigError(f"driver.cycle_s must be 0.004 or 0.008, got {self.cycle_s}")
        if abs(self.gripper.do_open - self.gripper.do_close) >= 16:
            raise ConfigError("gripper.do_open and do_close must lie within one 16-bit I/O word")
        if self.stream_motion.limit_column not in ("full_payload", "no_payload"):
            raise ConfigError("stream_motion.limit_column must be full_payload or no_payload")
        for where, scale in (("stream_motion", self.stream_motion.clock_scale),
                             ("sim", self.sim.clock_scale), ("j519_sim", self.j519_sim.clock_scale)):
            if not scale > 0:
                raise ConfigError(f"{where}.clock_scale must be > 0, got {scale}")
        if self.stream_motion.clock_scale != 1.0 and not _is_loopback(self.stream_motion.host):
            # A real controller runs in real time: a scaled clock would rescale every timeout.
            raise ConfigError("stream_motion.clock_scale != 1 is only allowed towards a loopback "
                              f"simulator, not {self.stream_motion.host}")
        s = self.j519_sim
        for name in ("vel_deg_s", "acc_deg_s2", "jerk_deg_s3", "lower_deg", "upper_deg",
                     "initial_deg"):
            if len(getattr(s, name)) != 6:
                raise ConfigError(f"j519_sim.{name} needs 6 values")


def _is_loopback(host: str) -> bool:
    import ipaddress

    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def override(cfg: DriverConfig, **overrides) -> DriverConfig:
    """A copy of ``cfg`` with top-level fields or (dict) nested sections replaced."""
    changes = {}
    for key, value in overrides.items():
        current = getattr(cfg, key)
        if dataclasses.is_dataclass(current) and isinstance(value, dict):
            value = dataclasses.replace(current, **value)
        changes[key] = value
    return dataclasses.replace(cfg, **changes)
