"""Grasp quality for a parallel jaw: antipodal / force-closure test (Dex-Net ``force_closure``).

Two point contacts with Coulomb friction μ are in force closure iff the line through them lies
inside both friction cones: at each contact the angle between the line (pointing the way the pad
pushes) and the inward surface normal is at most ``atan(μ)``. An external grasp squeezes (finger 1
pushes towards finger 2); an internal grasp spreads (finger 1 pushes away from finger 2).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from .config import ForceClosureConfig


@dataclass(frozen=True)
class ForceClosure:
    """Result of :func:`force_closure` (angles in rad, points in m, object frame)."""

    force_closure: bool
    reason: str
    angles: tuple[float, float]
    cone_half_angle: float
    contacts: tuple[int, int]
    contact_points: list
    contact_normals: list

    def to_dict(self) -> dict:
        d = asdict(self)
        d["angles_deg"] = [float(np.degrees(a)) for a in self.angles]
        return d


def facing_contacts(surface_normals: np.ndarray, pad_normals: np.ndarray, cfg: ForceClosureConfig,
                    internal: bool) -> np.ndarray:
    """Which pad samples can press on the surface point nearest them: the surface's outward
    normal (N, 3) within ``cfg.surface_facing_deg`` of the sample's pad normal (N, 3, outward from the
    pad) reversed. A surface parallel to the pad's push (a rim's end face beside a bore's mouth,
    a box's top beside the pinched side) or facing away from it (the far side of a thin wall,
    nearest to a sample past the wall) bears no pad force; averaged in, its normal tilted the
    contact normal (session 14: the pulley's bore grasp, held in physics, refused at 18 / 32 deg).
    ``cfg.surface_facing_scope``: "all" grasps, "internal" only, or "none" (every sample within
    ``contact_tol``). Returns a bool mask (N,)."""
    if cfg.surface_facing_scope == "none" or (cfg.surface_facing_scope == "internal" and not internal):
        return np.ones(len(surface_normals), dtype=bool)
    return np.einsum("ij,ij->i", surface_normals, pad_normals) <= -np.cos(np.radians(cfg.surface_facing_deg))


def force_closure(obj, gripper, gripper2object: np.ndarray, opening: float, internal: bool,
                  cfg: ForceClosureConfig) -> ForceClosure:
    """Antipodal force-closure test of the planned grasp.

    Each finger's contact is the mean of its pad samples that lie within ``contact_tol`` of the
    object surface where that surface faces the pad (its outward normal within ``surface_facing_deg``
    of the pad's inward direction, :func:`facing_contacts`), with the mean outward object normal
    there.

    Parameters
    ----------
    obj : ObjectModel
    gripper : ParallelGripper
    gripper2object : ndarray, shape (4, 4)
    opening : float
        [m] distance between the pad faces.
    internal : bool
    cfg : ForceClosureConfig
    """
    cone = float(np.arctan(cfg.mu))
    p, pn, finger = gripper.pad_points(opening, internal)
    pw = p @ gripper2object[:3, :3].T + gripper2object[:3, 3]
    d, idx = obj.kdtree.query(pw)
    near = (d <= cfg.contact_tol) & facing_contacts(obj.normals[idx], pn @ gripper2object[:3, :3].T, cfg, internal)
    cps, cns, counts = [], [], []
    for j in (1, 2):
        sel = (finger == j) & near
        counts.append(int(sel.sum()))
        if sel.any():
            cps.append(obj.points[idx[sel]].mean(axis=0))
            n = obj.normals[idx[sel]].sum(axis=0)
            cns.append(n / max(np.linalg.norm(n), 1e-12))
        else:
            cps.append(np.full(3, np.nan))
            cns.append(np.full(3, np.nan))
    if min(counts) < cfg.min_contacts:
        return ForceClosure(False, "too_few_contacts", (np.nan, np.nan), cone, tuple(counts),
                            [c.tolist() for c in cps], [n.tolist() for n in cns])
    line = cps[1] - cps[0]
    ln = float(np.linalg.norm(line))
    if ln < 1e-9:
        return ForceClosure(False, "coincident_contacts", (np.nan, np.nan), cone, tuple(counts),
                            [c.tolist() for c in cps], [n.tolist() for n in cns])
    u = line / ln
    push1 = -u if internal else u
    # Force finger j exerts on the object must lie in the cone around the inward normal -n_j.
    a1 = float(np.arccos(np.clip(push1 @ -cns[0], -1, 1)))
    a2 = float(np.arccos(np.clip(-push1 @ -cns[1], -1, 1)))
    ok = a1 <= cone and a2 <= cone
    return ForceClosure(ok, "ok" if ok else "outside_friction_cone", (a1, a2), cone, tuple(counts),
                        [c.tolist() for c in cps], [n.tolist() for n in cns])
