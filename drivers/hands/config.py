"""Typed hand-tracking configuration (``config/perception.yaml``, section ``hands``): the
dataclasses only; the cell loads the YAML into them (``cell.hardware.load_hands_config``)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated


@dataclass(frozen=True)
class TrackerConfig:
    """The MediaPipe worker and its settings (those of the reference landmarks)."""

    python: Annotated[str, "path"]  # interpreter of the hands venv (the loader resolves it against the YAML file)
    static_image_mode: bool
    max_num_hands: int
    model_complexity: int
    min_detection_confidence: float
    min_tracking_confidence: float
    start_timeout_s: float
    request_timeout_s: float
    image_is_mirrored: bool     # MediaPipe labels handedness for a mirrored (selfie) image


@dataclass(frozen=True)
class LiftConfig:
    """Lifting 2-D landmarks to 3-D with the aligned depth image."""

    window_half_px: int         # depth window (2 h + 1)^2 around each landmark
    min_valid_px: int           # fewest depths of one surface in the window to trust it
    discontinuity_m: float      # depths farther than this behind the front surface are background
    surface_to_joint_m: float   # joint centre lies this far behind the skin seen by the camera
    palm_length_m: float        # WRIST -> MIDDLE_MCP prior, scales MediaPipe's relative z
    outlier_m: float            # a joint's depth this far off the hand's z model is rejected
    max_missing: int            # more joints without depth than this -> HandDepthMissing
    mask_radius_m: float        # depth points this close to a bone are hand (kept out of localisation)
    z_min_m: float
    z_max_m: float


@dataclass(frozen=True)
class FilterConfig:
    window: int                 # per-joint median over this many frames


@dataclass(frozen=True)
class GraspMomentConfig:
    steady_frames: int          # N frames in a row ...
    steady_motion_m: float      # ... each moving every joint less than this since the last ...
    near_object_m: float        # ... with thumb tip and index tip this close to the object surface


@dataclass(frozen=True)
class HandsConfig:
    tracker: TrackerConfig
    lift: LiftConfig
    filter: FilterConfig
    grasp_moment: GraspMomentConfig
