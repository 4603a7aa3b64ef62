"""Session 21: the part-mode answer refuted by the cell's other catalogue parts, each searched on
the answer's explained pixels only (``localise_with_catalogue``, ``cell bench perception --clutter
--mode catalogue``; docs/perception.md "Session 21 (clut)")."""

import numpy as np
import pytest

from clutter_helpers import cfgs  # noqa: F401  (cfgs: a fixture)


def test_a_wrong_answer_is_refuted_by_a_catalogue_part_and_a_right_one_stands(cfgs):
    """Tuning seed 1093 (never reported): part mode returns the power drill turned 178° (0.30 d off,
    confidence 0.78); the wood block of the catalogue, searched on that answer's pixels, explains
    most of them with a passing, more confident pose, so the catalogue mode refuses it
    ``not_found`` and names it. Another part's right answer of the same frame (ABC 03) stands
    against the same catalogue."""
    from cell.bench.clutter import _Part, _targets
    from cell.perception.clutter import generate_scene
    from cell.perception.errors import PartNotFound
    from cell.perception.scene_match import localise_in_clutter, localise_with_catalogue

    ccfg, lcfg = cfgs
    scene = generate_scene(1093, ccfg)
    targets = {o.name: o for o in _targets(scene, ccfg.bench)}
    drill, block, abc = (_Part(n, lcfg) for n in ("ycb/035_power_drill", "ycb/036_wood_block", "industrial/abc_obj_03"))
    catalogue = {p.tpl.name: p.tpl for p in (drill, block, abc)}
    o = targets["ycb/035_power_drill"]
    alone = localise_in_clutter(scene.frame, drill.tpl, lcfg)
    assert drill.error(alone.object2camera, o.object2camera) > 0.1 * drill.tpl.diameter  # wrong in part mode
    with pytest.raises(PartNotFound) as e:
        localise_with_catalogue(scene.frame, drill.tpl, catalogue, lcfg)
    assert "036_wood_block" in e.value.message
    o = targets["industrial/abc_obj_03"]
    res = localise_with_catalogue(scene.frame, abc.tpl, catalogue, lcfg)
    assert abc.error(res.object2camera, o.object2camera) < 0.1 * abc.tpl.diameter
    assert res.stage_s["catalogue"] > 0
    # the catalogue's own entry for the asked part is skipped: alone in it, nothing refutes
    alone_cat = localise_with_catalogue(scene.frame, drill.tpl, {drill.tpl.name: drill.tpl}, lcfg)
    assert np.allclose(alone_cat.object2camera, alone.object2camera)
