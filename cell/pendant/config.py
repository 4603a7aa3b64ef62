"""Pendant settings (``config/pendant.yaml``) as frozen dataclasses."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from cell.config import ConfigPath, load_dataclass


@dataclass(frozen=True)
class TeachSettings:
    min_approach_angle: float  # rad from the tangent plane
    default_radius: float  # m
    max_radius: float  # m


@dataclass(frozen=True)
class ViewSettings:
    model_points: int


@dataclass(frozen=True)
class LoginSettings:
    """Operator login of the pendant (``login`` in ``config/pendant.yaml``)."""

    enabled: bool
    users_file: ConfigPath  # password file (one ``name:scrypt$n$r$p$salt$hash`` line per user)
    session_max_age_s: int
    cookie_name: str
    min_password_length: int
    max_failures: int  # failed logins of one (client address, name) within failure_window_s before a lock-out
    failure_window_s: float
    scrypt_n: int  # hashlib.scrypt cost parameters for new entries (each entry stores its own)
    scrypt_r: int
    scrypt_p: int


@dataclass(frozen=True)
class PendantSettings:
    """``config/pendant.yaml``: every key is required (the values live in the YAML)."""

    host: str
    allowed_hosts: tuple[str, ...]  # Host header names (without port) the server answers
    zenoh_timeout_s: float
    teach_timeout_s: float
    sse_keepalive_s: float
    stream_user_timeout_s: float
    max_body_bytes: int
    max_connections: int
    max_drafts: int
    heartbeat_interval_s: float
    login: LoginSettings
    teach: TeachSettings
    view: ViewSettings


def load_pendant_config(path: str | Path) -> PendantSettings:
    """Load a pendant file (``config/pendant.yaml``) into :class:`PendantSettings`."""
    return load_dataclass(PendantSettings, path)
