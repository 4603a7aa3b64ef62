"""The configuration of :mod:`cell.grasp.variants` (``config/cell.yaml`` ``grasp``), in a module of
its own: the service's config loader imports it before the bus serves, without the planner's
heavy libraries."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class FaceAlignConfig:
    """``config/cell.yaml`` ``grasp.approach_tilt.face_align``: square the demonstrated closing
    axis to the two faces it pinches (:func:`cell.grasp.variants.face_align_rotvec`)."""

    enabled: bool  # turn the closing axis onto the axis across the two faces it meets
    max_turn_deg: float  # ... when that turn is at most this [deg] (a larger one is another grasp)
    min_turn_deg: float  # ... and at least this [deg] (a smaller one changes nothing the pads feel)
    radius_m: float  # the faces: the part's points within this of the closing axis's line through the grasp point [m]
    facing_deg: float  # ... whose outward normal is within this of the closing axis, each side its way [deg]
    cluster_deg: float  # the face on each side: the normals within this of their (re-taken) mean [deg]
    share_none: float  # ... not squared at all when the smaller side's share of facing normals in its face is this or less (curved, not flat)
    share_full: float  # ... squared fully from this share up (between the two: the turn in proportion, a smoothstep)
    min_face_samples: float  # ... and fully only when each face weighs this many samples (a few faint samples at the edges count as little)
    soft_radius_m: float  # a sample beyond radius_m fades from full weight to 0 over this band [m]
    soft_deg: float  # ... and one beyond facing_deg over this band; its membership of the face fades from cluster_deg over this band [deg]
    max_opposition_deg: float  # the two faces' mean normals must be antiparallel within this [deg] (fading out over soft_deg beyond)


@dataclass(frozen=True)
class MassShiftConfig:
    """``config/cell.yaml`` ``grasp.approach_tilt.mass_shift``: slide the demonstrated grasp point,
    along the pads' width, toward the part's centre of mass (:func:`cell.grasp.variants.mass_shift`)."""

    enabled: bool  # slide the grasp point across the pads' width toward the centre of mass
    max_shift_m: float  # ... by at most this [m]
    min_offset_m: float  # ... only when the grasp point is at least this far from it along the pad width [m] (nearer, the pads' friction patch holds gravity's torque)
    region_margin_m: float  # ... keeping the pad centre this far inside the demonstrated region's extent along the pad width [m]


@dataclass(frozen=True)
class FinalLeverConfig:
    """``config/cell.yaml`` ``grasp.final_lever``: the *final* grasp (after the fit and the escape)
    judged by gravity's torque about the closing axis against the pads' torsional friction, and
    re-planned slid toward the centre of mass when the torque is over it (:func:`cell.grasp.variants.final_lever_shift`,
    docs/physics.md session 21). The slide of ``approach_tilt.mass_shift`` is decided at the
    demonstrated grasp point, before the fit and the escape move the pads. The friction
    coefficient is the force-closure test's (``config/collision.yaml`` ``force_closure.mu``), the
    grip force the finger actuators' (``config/physics.yaml`` ``gripper.grip_force``), the region
    margin the slide's (``approach_tilt.mass_shift.region_margin_m``): one fact, one key."""

    enabled: bool  # check (and re-plan) the final grasp's lever about the centre of mass
    torsion_lever_m: float  # mean lever of the pad's friction about its centre [m] (a curved side's line contact across the 20 mm pad: L / 4 = 5 mm)
    safety_factor: float  # the torsion capacity 2 mu F r divided by this (the lift and rotate accelerations, soft-contact creep)
    density_kg_m3: float  # the part's mass taken as this x its mesh volume (the convex hull's when the mesh is not watertight) [kg/m^3]
    shift_fractions: tuple[float, ...]  # the slide to the centre of mass times each of these in turn, until a re-plan is placed on the region nearer it


@dataclass(frozen=True)
class UprightConfig:
    """``config/cell.yaml`` ``grasp.approach_tilt.upright``: the demo's second candidate, its approach
    tilted as near straight down and its closing axis as near level as the tilt and levelling
    caps allow (escape takes it when the first candidate is refused or leaves the region)."""

    enabled: bool  # plan the upright candidate when the demo as mapped cannot be placed on the region
    down_within_deg: float  # its tilt brings the approach within this of straight down [deg] (the first candidate: threshold_deg)
    level_within_deg: float  # its levelling brings the closing axis within this of the table plane [deg]
    min_change_deg: float  # planned only when its approach or closing axis differs from the first candidate's by at least this [deg]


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
    face_align: FaceAlignConfig  # then the closing axis squared to the faces it pinches (then the tilt again)
    mass_shift: MassShiftConfig  # then the grasp point slid across the pads' width toward the centre of mass
    upright: UprightConfig  # the second candidate when the first cannot be placed on the region


@dataclass(frozen=True)
class SymmetricPlanConfig:
    """``config/cell.yaml`` ``grasp.symmetric``."""

    enabled: bool  # plan the demonstration on the localised pose's symmetric equivalent closest to it
    tolerance_m: float  # a turn is an equivalent when it maps the surface onto itself within this [m]
    min_twin_gain_deg: float  # an equivalent replaces the localised pose only when its approach is this much nearer down [deg]
    max_deviation_m: float  # ... and only when this quantile of the model's points lands this close to the surface [m]
    deviation_quantile: float  # (a mean criterion alone lets a mug's handle turn away: 2 % of points, 15-21 mm off)
    reach_fallback: bool  # when the arm cannot reach the demo as planned on the chosen equivalent, plan the nearest equivalent it reaches
    revolute_test_turns_deg: tuple[float, ...]  # a part is fully revolute about an axis when each of these turns is an equivalent (the tests above) [deg]
    revolute_step_deg: float  # ... and its turns about that axis, sampled this far apart, are equivalents too (for the reach fallback) [deg]


@dataclass(frozen=True)
class InternalEntryConfig:
    """``config/cell.yaml`` ``grasp.internal_entry``: an internal grasp's grasp point raised toward
    the mouth of the demonstrated bore (:func:`cell.grasp.variants.internal_entry`)."""

    enabled: bool
    pad_margin_m: float  # the pad's far end this far inside the region's mouth, beyond the whole pad
