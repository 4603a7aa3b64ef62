"""Shared set-up of the clutter-localisation tests: the clutter configs and a prepared part."""

import pytest

from cell.config import CELL_YAML
from cell.configs import load_all


@pytest.fixture(scope="module")
def cfgs(shared_data):
    """(``clutter``, ``clutter_localisation``) configs; needs ../shared/data."""
    return load_all(CELL_YAML).clutter, load_all(CELL_YAML).clutter_localisation


def clutter_part(name, cfg):
    """The shared mesh ``name`` prepared for clutter localisation with ``cfg``."""
    from cell.model.object import load_object
    from cell.perception.clutter import objects_root
    from cell.perception.scene_match import prepare_clutter_model

    return prepare_clutter_model(load_object(objects_root() / f"{name}.ply", load_all(CELL_YAML).planner.object_sampling), cfg)


def candidates_until_chosen(scene, part, cfg, object2camera, stages=("hyps", "chosen")):
    """The candidate stages of one clutter localisation of ``part`` (a ``cell.bench.clutter._Part``)
    in ``scene``, run only up to the choice of the poses given a coarse ICP pass: ``(groups, {stage:
    errors})``, each stage's poses' errors against ``object2camera`` (``_errors``: ADD(-S) / d).
    The stages before the ICP are deterministic, so a test can pin what reaches it."""
    from cell.bench.clutter import _errors
    from cell.perception import scene_match as sm

    class Stop(Exception):
        pass

    class Debug(dict):
        def __setitem__(self, k, v):
            super().__setitem__(k, v)
            if k == "chosen":  # the candidates are chosen: the refinement is not under test
                raise Stop

    sv = sm._SceneView(scene.frame, cfg, None, None, {})
    poses, groups = sv.hypotheses(part.tpl, {})
    dbg = Debug()
    try:
        sm._detections(part.tpl, poses, sv, None, False, (), dbg, {}, groups)
    except Stop:
        pass
    return groups, {k: _errors(part, dbg[k], object2camera) for k in stages}
