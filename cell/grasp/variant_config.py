"""The configuration of :mod:`cell.grasp.variants` (``config/cell.yaml`` ``grasp``), in a module of
its own: the service's config loader imports it before the bus serves, without the planner's
heavy libraries."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class ApproachTiltConfig:
    """``config/cell.yaml`` ``grasp.approach_tilt``."""

    enabled: bool  # tilt a steep mapped approach toward the table normal (Method 3's definition)
    threshold_deg: float  # a mapped approach farther than this from straight down is tilted to it [deg]
    max_deg: float  # the largest tilt about the demonstrated closing axis [deg]
    min_tilt_gain_deg: float  # no tilt unless it brings the approach at least this much nearer straight down [deg]
    level_threshold_deg: float | None  # after the tilt, a closing axis steeper than this above the table plane is turned toward it [deg]; None = off
    level_max_deg: float  # ... by at most this (then the tilt again, about the levelled closing axis) [deg]
    level_max_elevation_deg: float  # a closing axis steeper than this is not levelled: the direction to level it in is undefined near vertical [deg]


@dataclass(frozen=True)
class SymmetricPlanConfig:
    """``config/cell.yaml`` ``grasp.symmetric``."""

    enabled: bool  # plan the demonstration on the localised pose's symmetric equivalent closest to it
    tolerance_m: float  # a turn is an equivalent when it maps the surface onto itself within this [m]
    min_twin_gain_deg: float  # an equivalent replaces the localised pose only when its approach is this much nearer down [deg]
    max_deviation_m: float  # ... and only when this quantile of the model's points lands this close to the surface [m]
    deviation_quantile: float  # (a mean criterion alone lets a mug's handle turn away: 2 % of points, 15-21 mm off)
