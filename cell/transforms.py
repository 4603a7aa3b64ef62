"""Rigid transforms ``a2b`` (4x4): the functions are defined once, in :mod:`drivers.transforms`
(the bottom layer, so that the camera drivers can use them too), and re-exported here for the
cell's modules."""

from drivers.transforms import (  # noqa: F401 (re-export)
    angle_between,
    check_transform,
    invert_transform,
    make_transform,
    rotation_from_rotvec,
    skew,
    transform_points,
    transform_vectors,
)
