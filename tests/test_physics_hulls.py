"""CoACD settings per part family (issue 13): the T-LESS override applies by name prefix, other
parts keep the base settings and their cached pieces."""

from __future__ import annotations

import dataclasses

from cell.config import CELL_YAML
from cell.configs import load_all


def test_family_override_applies_by_prefix_and_keeps_other_keys():
    import trimesh

    from cell.physics.config import DecompositionOverride
    from cell.physics.hulls import _key

    base = load_all(CELL_YAML).physics.decomposition
    cfg = dataclasses.replace(base, overrides={"tless_": DecompositionOverride(0.3, 500),
                                               "tless_obj_1": DecompositionOverride(0.25, 700)})
    t = cfg.for_part("tless_obj_02")
    assert (t.threshold, t.max_faces) == (0.3, 500) and t.overrides == {}
    longest = cfg.for_part("tless_obj_13")
    assert (longest.threshold, longest.max_faces) == (0.25, 700)
    y = cfg.for_part("025_mug")
    assert (y.threshold, y.max_faces) == (base.threshold, base.max_faces)
    mesh = trimesh.creation.box((0.1, 0.05, 0.02))
    # the override table is not part of the cache key: a part it does not touch keeps its pieces
    assert _key(mesh, y) == _key(mesh, base) == _key(mesh, cfg)
    assert _key(mesh, t) != _key(mesh, base)
