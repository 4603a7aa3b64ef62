"""The FANUC side of the driver boundary: J2/J3 coupling, deg<->rad, and the per-cycle
velocity/acceleration/jerk check that both the driver (before streaming) and the controller
simulator (on every received command) run, so the two always agree.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from drivers.robot.fanuc_convention import fanuc_deg_to_urdf_rad, urdf_rad_to_fanuc_deg


def urdf_to_wire(q_rad: np.ndarray, j23_factor: float) -> np.ndarray:
    """URDF joints [rad] -> FANUC wire joints [deg].

    Parameters
    ----------
    q_rad : array-like, shape (6,) or (N, 6)
        Joint positions (or velocities/accelerations: the map is linear) in URDF convention.
    j23_factor : float
        Coupling factor k of the backend: FANUC J3 = URDF J3 - k * URDF J2.

    Returns
    -------
    ndarray, same shape, [deg] in FANUC convention.
    """
    return urdf_rad_to_fanuc_deg(q_rad, j23_factor)


def wire_to_urdf(q_deg: np.ndarray, j23_factor: float) -> np.ndarray:
    """FANUC wire joints [deg], shape (6,) or (N, 6) -> URDF joints [rad] (inverse of
    :func:`urdf_to_wire`)."""
    return fanuc_deg_to_urdf_rad(q_deg, j23_factor)


@dataclass(frozen=True)
class AxisLimits:
    """Per-axis limits on the wire (FANUC convention).

    Attributes
    ----------
    vel, acc, jerk : ndarray, shape (6,)
        [deg/s], [deg/s^2], [deg/s^3].
    pos_ulp : ndarray, shape (6,)
        float32 resolution [deg] of the largest position magnitude of each axis: positions
        travel as float32, so finite differences carry this rounding noise.
    """

    vel: np.ndarray
    acc: np.ndarray
    jerk: np.ndarray
    pos_ulp: np.ndarray

    @staticmethod
    def make(vel, acc, jerk, max_abs_deg=(360.0,) * 6) -> "AxisLimits":
        ulp = np.spacing(np.asarray(max_abs_deg, dtype=np.float32)).astype(float)
        return AxisLimits(np.asarray(vel, float), np.asarray(acc, float),
                          np.asarray(jerk, float), ulp)

    def scaled(self, factor: float) -> "AxisLimits":
        return AxisLimits(self.vel * factor, self.acc * factor, self.jerk * factor, self.pos_ulp)


@dataclass(frozen=True)
class Violation:
    """First per-cycle limit violation: ``index`` counts rows of the checked positions."""

    index: int
    kind: str  # "velocity" | "acceleration" | "jerk"
    axis: int  # 0-based
    value: float
    limit: float

    @property
    def alarm(self) -> str:
        return "MOTN-722" if self.kind == "jerk" else "MOTN-721"

    def describe(self) -> str:
        unit = {"velocity": "deg/s", "acceleration": "deg/s^2", "jerk": "deg/s^3"}[self.kind]
        return (f"J{self.axis + 1} {self.kind} {abs(self.value):.1f} {unit} > limit "
                f"{self.limit:.1f} at command {self.index}")


def first_violation(history: np.ndarray, positions: np.ndarray, dt: float, limits: AxisLimits,
                    rel_tol: float) -> Violation | None:
    """Check commanded positions cycle by cycle against ``limits``.

    Parameters
    ----------
    history : ndarray, shape (3, 6)
        The three commanded positions before ``positions[0]`` [deg] (a standing robot: three
        copies of its position).
    positions : ndarray, shape (N, 6)
        Positions [deg] as sent (float32-rounded).
    dt : float
        Cycle [s].
    limits : AxisLimits
    rel_tol : float
        Relative slack; an absolute slack covers float32 rounding of the positions.

    Returns
    -------
    Violation or None
    """
    p = np.vstack([np.asarray(history, float), np.asarray(positions, float)])
    v = np.diff(p, axis=0) / dt
    a = np.diff(v, axis=0) / dt
    j = np.diff(a, axis=0) / dt
    found: list[Violation] = []
    # Differences of rounded positions carry up to 2^n/2 ulp of noise for the n-th difference.
    for kind, x, lim, n in (("velocity", v[2:], limits.vel, 1),
                            ("acceleration", a[1:], limits.acc, 2),
                            ("jerk", j, limits.jerk, 3)):
        allowed = lim * (1.0 + rel_tol) + (2.0 ** n / 2.0) * limits.pos_ulp / dt ** n
        bad = np.abs(x) > allowed
        if bad.any():
            row, axis = np.argwhere(bad)[0]
            found.append(Violation(int(row), kind, int(axis), float(x[row, axis]),
                                   float(lim[axis])))
    if not found:
        return None
    return min(found, key=lambda f: f.index)


def to_float32(positions: np.ndarray) -> np.ndarray:
    """Round [deg] positions exactly as the wire's float32 fields do."""
    return np.asarray(positions, dtype=np.float32).astype(float)
