"""Parametric internal-grasp parts built in code (no data files): the paper's gear, water valve,
water pipe and jig (Table 2), as watertight trimesh meshes in metres.

Each part's hole axis is the object z axis, open at +z, centred on the origin in x, y; the part
rests on z = 0. :data:`PARTS` gives, per part, the mesh builder and the hole description in the
same form as ``shared/data/objects/industrial/manifest.json``'s ``internal_grasp``.
"""

from __future__ import annotations

import numpy as np


def ring_extrusion(r_out, r_in, height: float, n: int = 128):
    """Watertight prism between an outer and an inner star-shaped outline.

    Parameters
    ----------
    r_out, r_in : callable
        Radius [m] of the outer / inner boundary as a function of the angle (array -> array).
    height : float
        Along z, from 0 to ``height`` [m].
    """
    import trimesh

    th = np.linspace(0, 2 * np.pi, n, endpoint=False)
    ro, ri = r_out(th), r_in(th)
    c, s = np.cos(th), np.sin(th)
    v = np.concatenate([
        np.column_stack([ro * c, ro * s, np.zeros(n)]), np.column_stack([ro * c, ro * s, np.full(n, height)]),
        np.column_stack([ri * c, ri * s, np.zeros(n)]), np.column_stack([ri * c, ri * s, np.full(n, height)]),
    ])
    ob, ot, ib, it = 0, n, 2 * n, 3 * n
    f = []
    for i in range(n):
        j = (i + 1) % n
        f += [[ob + i, ob + j, ot + j], [ob + i, ot + j, ot + i]]      # outer wall
        f += [[ib + i, it + j, ib + j], [ib + i, it + i, it + j]]      # inner wall
        f += [[ot + i, ot + j, it + j], [ot + i, it + j, it + i]]      # top
        f += [[ob + i, ib + j, ob + j], [ob + i, ib + i, ib + j]]      # bottom
    m = trimesh.Trimesh(v, np.asarray(f), process=True)
    if m.volume < 0:
        m.invert()
    return m


def gear(bore: float = 0.040, root: float = 0.040, tip: float = 0.046, teeth: int = 24, height: float = 0.025):
    """Spur gear with a central through-bore (diameter ``bore``)."""
    def r_out(th):
        w = 0.5 + 0.5 * np.tanh(4 * np.cos(teeth * th))
        return root + (tip - root) * w
    return ring_extrusion(r_out, lambda th: np.full_like(th, bore / 2), height, n=teeth * 16)


def pipe(inner: float = 0.036, outer: float = 0.046, length: float = 0.080):
    """Straight pipe section."""
    return ring_extrusion(lambda th: np.full_like(th, outer / 2), lambda th: np.full_like(th, inner / 2), length)


def valve_body(bore: float = 0.034, body: float = 0.050, flange: float = 0.070, height: float = 0.060,
               flange_h: float = 0.010):
    """Water-valve body: a thick-walled revolved body with a flange at its base and a bore open at
    the top that steps down to a narrower seat (a blind stepped bore)."""
    import trimesh

    seat = bore * 0.5
    prof = np.array([
        [seat / 2, 0.0], [flange / 2, 0.0], [flange / 2, flange_h], [body / 2, flange_h],
        [body / 2, height], [bore / 2, height], [bore / 2, 0.020], [seat / 2, 0.020], [seat / 2, 0.0],
    ])
    m = trimesh.creation.revolve(prof, sections=96)
    if m.volume < 0:
        m.invert()
    return m


def jig_plate(hole: float = 0.045, width: float = 0.120, depth: float = 0.090, height: float = 0.020):
    """Rectangular jig plate with a large locating hole through its centre."""
    def r_out(th):
        c, s = np.abs(np.cos(th)), np.abs(np.sin(th))
        return np.minimum((width / 2) / np.maximum(c, 1e-9), (depth / 2) / np.maximum(s, 1e-9))
    return ring_extrusion(r_out, lambda th: np.full_like(th, hole / 2), height, n=256)


def _hole(d, top, usable, kind="through_hole"):
    return {"primary_feature_type": kind, "hole_diameter_mm": d * 1e3, "hole_axis_object_frame": [0, 0, 1],
            "open_side": "+z", "hole_centre_m": [0.0, 0.0, 0.0], "mouth_coord_along_axis_m": top,
            "usable_length_mm": usable * 1e3}


PARTS = {
    "param_gear": (gear, _hole(0.040, 0.025, 0.025)),
    "param_water_valve": (valve_body, _hole(0.034, 0.060, 0.040, "blind_pocket")),
    "param_water_pipe": (pipe, _hole(0.036, 0.080, 0.080)),
    "param_jig": (jig_plate, _hole(0.045, 0.020, 0.020)),
}
