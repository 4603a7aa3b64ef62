"""Which instance of a part the localise stage may pick in clutter: the most visible one the arm
can reach over (``PipelineCell._reachable``, passed to the localiser as ``reachable``)."""

from __future__ import annotations

import numpy as np

from cell.service.app import build_stages
from cell.transforms import invert_transform
from service_helpers import make_config


def test_an_instance_beyond_the_arms_reach_is_not_reachable(tmp_path):
    stages = build_stages(make_config(tmp_path), sim=True)
    try:
        part = stages.parts[stages.model.name]
        at = invert_transform(stages.camera2base) @ stages.scene.object2base  # object2camera
        assert stages._reachable(part, at)
        for dx, dy in ((1.5, 0.0), (0.0, -1.6), (-0.42, 0.0)):  # 1.9 m out, 1.6 m aside, under the base
            moved = stages.scene.object2base.copy()
            moved[:2, 3] += (dx, dy)
            assert not stages._reachable(part, invert_transform(stages.camera2base) @ moved), (dx, dy)
    finally:
        stages.close()
