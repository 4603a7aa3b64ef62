"""Internal grasps in the physics cell: the ``open`` command before the fingers enter a bore
(``PickSimulator.open_half``, session 13): the fingers enter at the closed stroke end whatever
the bore; an external grasp still opens ``open_margin`` wider than planned."""

from __future__ import annotations

import pytest

from cell.config import CELL_YAML
from cell.configs import load_all

TABLE_Z = -0.33


@pytest.fixture(scope="module")
def sim():
    from cell.builtin import make_box_part_mesh
    from cell.physics.model import build_cell_model, part_spec
    from cell.physics.sim import PickSimulator

    configs = load_all(CELL_YAML)
    cfg, gripper = configs.physics, configs.gripper
    return PickSimulator(build_cell_model(cfg, gripper, TABLE_Z, part_spec("builtin_box", make_box_part_mesh(), cfg)),
                         cfg, gripper)


def test_internal_open_enters_closed_external_opens_wider(sim):
    gc = sim.cfg.gripper
    lo = sim.gripper.d_min / 2
    # internal: the closed stroke end for every bore (the ring housing's 79 mm, the pulley's 51,
    # the gear, valve and pipe); the grip spreads the fingers to the wall
    for opening in (0.0776, 0.050, 0.0327, 0.034, 0.0277):
        assert sim.open_half(opening, internal=True) == pytest.approx(lo)
    # the closed pair's farthest point is its entry radius, well inside the valve's 17 mm
    assert sim.gripper.internal_reach(lo) == pytest.approx(sim.gripper.entry_diameter / 2)
    assert sim.gripper.entry_diameter / 2 < 0.017 - 0.004
    # external grasps are unchanged: the pads open_margin wider than planned
    assert sim.open_half(0.05) == pytest.approx(0.025 + gc.open_margin / 2)
