"""Pendant settings (``config/pendant.yaml``) as frozen dataclasses."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from cell.config import load_dataclass


@dataclass(frozen=True)
class TeachSettings:
    min_approach_angle: float  # rad from the tangent plane
    default_radius: float  # m
    max_radius: float  # m


@dataclass(frozen=True)
class ViewSettings:
    model_points: int


@dataclass(frozen=True)
class PendantSettings:
    """``config/pendant.yaml``: every key is required (the values live in the YAML)."""

    host: str
    zenoh_timeout_s: float
    teach_timeout_s: float
    sse_keepalive_s: float
    max_body_bytes: int
    max_drafts: int
    teach: TeachSettings
    view: ViewSettings


def load_pendant_config(path: str | Path = "pendant.yaml") -> PendantSettings:
    """Load ``config/pendant.yaml`` (or another file) into :class:`PendantSettings`."""
    return load_dataclass(PendantSettings, path)
