"""Pendant settings (``config/pendant.yaml``) as frozen dataclasses."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from cell.config import load_dataclass


@dataclass(frozen=True)
class TeachSettings:
    min_approach_angle: float = 0.2618  # rad from the tangent plane
    default_radius: float = 0.02  # m
    max_radius: float = 0.08  # m


@dataclass(frozen=True)
class ViewSettings:
    model_points: int = 3000


@dataclass(frozen=True)
class PendantSettings:
    host: str = "127.0.0.1"
    zenoh_timeout_s: float = 5.0
    teach_timeout_s: float = 30.0
    sse_keepalive_s: float = 10.0
    max_body_bytes: int = 65536
    max_drafts: int = 16
    teach: TeachSettings = field(default_factory=TeachSettings)
    view: ViewSettings = field(default_factory=ViewSettings)


def load_pendant_config(path: str | Path = "pendant.yaml") -> PendantSettings:
    """Load ``config/pendant.yaml`` (or another file) into :class:`PendantSettings`."""
    return load_dataclass(PendantSettings, path)
