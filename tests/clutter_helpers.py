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
