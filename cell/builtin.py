"""Built-in data made by the project itself (no dataset files): procedural parts and a synthetic
hand demonstration, so the demo and the simulated cell run anywhere.

All lengths in metres; object frames have z up with the object standing on z = 0.
"""

from __future__ import annotations

import numpy as np

from .transforms import make_transform, transform_points

# A mug: outer radius, wall, height, bottom thickness; a handle box on +x.
MUG = {"radius": 0.040, "wall": 0.005, "height": 0.095, "bottom": 0.006,
       "handle": (0.022, 0.012, 0.060)}


def make_mug_mesh():
    """A procedural mug (watertight pieces, outward normals), base on z = 0, axis along z.

    Returns
    -------
    trimesh.Trimesh
    """
    import trimesh

    m = MUG
    body = trimesh.creation.annulus(r_min=m["radius"] - m["wall"], r_max=m["radius"], height=m["height"], sections=96)
    body.apply_translation([0, 0, m["height"] / 2])
    bottom = trimesh.creation.cylinder(radius=m["radius"] - m["wall"], height=m["bottom"], sections=96)
    bottom.apply_translation([0, 0, m["bottom"] / 2])
    hx, hy, hz = m["handle"]
    handle = trimesh.creation.box(extents=(hx, hy, hz))
    handle.apply_translation([m["radius"] + hx / 2 - 0.002, 0, m["height"] / 2])
    return trimesh.util.concatenate([body, bottom, handle])


def make_box_part_mesh(size=(0.060, 0.045, 0.080)):
    """A plain box part standing on z = 0."""
    import trimesh

    box = trimesh.creation.box(extents=size)
    box.apply_translation([0, 0, size[2] / 2])
    return box


def synthetic_hand(aperture: float, flex: float = 0.35) -> np.ndarray:
    """A left hand in a pinch, in its own frame (metres, MediaPipe landmark order).

    Hand frame: z distal (wrist toward the fingertips), y from the thumb side to the index side,
    x toward the palm. The thumb and index tips meet the plane z = 0.16 at y = ∓aperture/2;
    middle, ring and pinky curl toward the palm (+x). Bone lengths are those of an adult hand.

    Parameters
    ----------
    aperture : float
        Distance between the thumb and index tips [m].
    flex : float
        Curl of the three other fingers [rad per joint].

    Returns
    -------
    ndarray, shape (21, 3)
    """
    h = aperture / 2
    tip_z = 0.16
    lm = np.zeros((21, 3))
    # thumb: CMC near the wrist on the thumb side, reaching forward to y = -h
    lm[1] = [0.010, -0.025, 0.030]
    lm[2] = [0.012, -0.035 - 0.3 * h, 0.070]
    lm[3] = [0.008, -0.040 - 0.7 * h, 0.115]
    lm[4] = [0.004, -h, tip_z]
    # index: MCP across the palm from the thumb, then forward and in to y = +h
    lm[5] = [0.004, 0.020, 0.095]
    lm[6] = [0.004, 0.020 + 0.4 * (h - 0.020), 0.125]
    lm[7] = [0.004, 0.020 + 0.8 * (h - 0.020), 0.145]
    lm[8] = [0.004, h, tip_z]
    # middle, ring, pinky: MCP row behind the index, curled toward the palm
    for base, (y, z0) in zip((9, 13, 17), ((0.040, 0.093), (0.058, 0.088), (0.074, 0.080))):
        p = np.array([0.0, y, z0])
        lm[base] = p
        ang = 0.0
        for j, bone in enumerate((0.040, 0.025, 0.020)):
            ang += flex
            p = p + bone * np.array([np.sin(ang), 0.0, np.cos(ang)])
            lm[base + 1 + j] = p
    return lm


def builtin_demo_landmarks() -> tuple[np.ndarray, str, np.ndarray]:
    """The built-in demonstration on the mug: a side pinch across the body, thumb and index on
    either side, the hand coming in horizontally along -y of the mug, fingertips at 60 % height.

    Returns
    -------
    landmarks : ndarray, shape (21, 3)
        Mug frame [m].
    handedness : str
    hand2object : ndarray, shape (4, 4)
        The pose used to place the synthetic hand.
    """
    m = MUG
    aperture = 2 * m["radius"] + 0.012
    hand = synthetic_hand(aperture)
    # hand z (distal) -> mug -y ; hand y (thumb->index) -> mug +x rotated 20° about z so the
    # fingers clear the handle ; hand x = y × z
    a = np.radians(20.0)
    y = np.array([np.cos(a), np.sin(a), 0.0])
    z = np.array([np.sin(a), -np.cos(a), 0.0])
    x = np.cross(y, z)
    rot = np.column_stack([x, y, z])
    tips_local = np.array([0.004, 0.0, 0.16])
    target = np.array([0.0, 0.0, 0.6 * m["height"]])
    hand2object = make_transform(rot, target - rot @ tips_local)
    return transform_points(hand2object, hand), "left", hand2object
