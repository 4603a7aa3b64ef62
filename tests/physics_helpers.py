"""The built-in box picked in the physics cell, shared by the pick-loop tests.

``plan_builtin_box`` teaches the built-in hand demo on the box part and plans its grasp at
``BOX_AT``, one of the box's rest poses on the table at ``TABLE_Z`` [m]; the tests then run the
planned trajectory through ``PickSimulator`` themselves.
"""
from __future__ import annotations

import numpy as np

from cell.config import CELL_YAML
from cell.configs import load_all
from cell.transforms import make_transform, rotation_from_rotvec

TABLE_Z = -0.33
BOX_AT = make_transform(rotation_from_rotvec([0.0, 0.0, 0.3]), [0.42, 0.02, TABLE_Z])  # upright: a rest pose


def plan_builtin_box():
    """Returns ``(picker, grasp, traj, configs)``: a ``PhysicsPicker`` for the built-in box, the
    grasp and trajectory it plans for the box at ``BOX_AT``, and the loaded configuration."""
    from cell.builtin import make_box_part_mesh
    from cell.model.object import ObjectModel
    from cell.physics.pick import PhysicsPicker, _ctx
    from cell.pipeline.sim import builtin_demo

    mesh = make_box_part_mesh()
    configs = load_all(CELL_YAML)
    picker = PhysicsPicker("builtin_box", mesh, ObjectModel.from_trimesh(mesh, "builtin_box", configs.planner.object_sampling),
                           TABLE_Z, configs)
    rec = picker.planner.cell.teach(builtin_demo("builtin_box", np.eye(4)), _ctx())
    grasp, traj = picker.planner.plan(BOX_AT, rec)
    return picker, grasp, traj, configs


def builtin_box(configs):
    """The built-in box part (60 x 45 x 80 mm, watertight): its mesh and its ObjectModel."""
    from cell.builtin import make_box_part_mesh
    from cell.model.object import ObjectModel

    mesh = make_box_part_mesh()
    return mesh, ObjectModel.from_trimesh(mesh, "builtin_box", configs.planner.object_sampling)
