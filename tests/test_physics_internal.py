"""Internal grasps in the physics cell: the ``open`` command before the fingers enter a bore
(``PickSimulator.open_half``, session 12): the fingers' outer corners stay
``gripper.internal_entry_clearance`` inside the planned wall, closed to the stroke's end when
the bore leaves no more room; an external grasp still opens ``open_margin`` wider than planned."""

from __future__ import annotations

import numpy as np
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


def test_internal_open_keeps_the_finger_corners_off_the_wall(sim):
    f, gc = sim.gripper.config.finger, sim.cfg.gripper
    lo = sim.gripper.d_min / 2
    for opening in (0.076, 0.060, 0.050):  # large bores: partly open, the corners at the clearance
        q = sim.open_half(opening, internal=True)
        corner = np.hypot(q + f.thickness, f.width / 2)
        assert q > lo
        assert corner == pytest.approx(opening / 2 - gc.internal_entry_clearance, abs=1e-9)
        # the old rule (the outer face's centre open_margin / 2 off the wall) put the corners closer
        old_corner = np.hypot(opening / 2 - gc.open_margin / 2, f.width / 2)
        assert old_corner > opening / 2 - gc.internal_entry_clearance
    for opening in (0.0327, 0.034, 0.0277):  # the gear, valve and pipe: closed
        assert sim.open_half(opening, internal=True) == pytest.approx(lo)
    # external grasps are unchanged: the pads open_margin wider than planned
    assert sim.open_half(0.05) == pytest.approx(0.025 + gc.open_margin / 2)
