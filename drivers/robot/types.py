"""Records shared by trajectory generation (cell.motion) and the robot drivers (drivers.robot)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class GripperEvent:
    """Open or close the gripper once the trajectory reaches sample ``index``."""

    index: int
    action: str  # "open" | "close"


@dataclass(frozen=True)
class JointTrajectory:
    """A trajectory sampled at the controller cycle, in URDF joint convention.

    Attributes
    ----------
    dt : float
        Controller cycle [s] (0.008 or 0.004).
    positions : ndarray, shape (N, 6)
        Joint positions [rad] at t = k * dt, k = 0..N-1; sample 0 is the start state.
    velocities, accelerations : ndarray, shape (N, 6)
        [rad/s], [rad/s^2] at the same instants.
    segments : list of (name, start_index, end_index)
        Named parts of the motion ("approach", "lift", ...), end exclusive.
    gripper_events : list of GripperEvent
        Digital-I/O gripper actions, in order.
    """

    dt: float
    positions: np.ndarray
    velocities: np.ndarray
    accelerations: np.ndarray
    segments: list[tuple[str, int, int]] = field(default_factory=list)
    gripper_events: list[GripperEvent] = field(default_factory=list)

    @property
    def duration(self) -> float:
        """Duration [s] from the first to the last sample."""
        return (len(self.positions) - 1) * self.dt
