"""The solver and collision options of ``physics.yaml`` (``solver``; session 19): every one reaches
the compiled MuJoCo model, the stated values are MuJoCo's own defaults (the options main compiled
with: the model is the same), and nonsense values are refused."""

from __future__ import annotations

import dataclasses
import re

import pytest

from cell.config import CELL_YAML
from cell.configs import load_all
from cell.errors import ConfigError

TABLE_Z = -0.33
KEYS = ("iterations", "tolerance", "ls_iterations", "ls_tolerance", "ccd_iterations", "ccd_tolerance")


@pytest.fixture(scope="module")
def configs():
    return load_all(CELL_YAML)


def _model(configs, **solver):
    from cell.physics.model import build_cell_model

    cfg = configs.physics
    c = dataclasses.replace(cfg, solver=dataclasses.replace(cfg.solver, **solver))
    return build_cell_model(c, configs.gripper, TABLE_Z)


def test_every_solver_option_reaches_the_compiled_model(configs):
    """Each key set to a value that is neither MuJoCo's default nor the configured one is the
    compiled model's ``opt`` value (a key dropped on the way to the MJCF keeps the default)."""
    s = configs.physics.solver
    changed = {"iterations": s.iterations + 7, "tolerance": s.tolerance * 30.0,
               "ls_iterations": s.ls_iterations + 3, "ls_tolerance": s.ls_tolerance * 0.5,
               "ccd_iterations": s.ccd_iterations + 5, "ccd_tolerance": s.ccd_tolerance * 4.0}
    opt = _model(configs, **changed).model.opt
    for k, v in changed.items():
        assert getattr(opt, k) == pytest.approx(v, rel=1e-12), k
    base = _model(configs).model.opt
    for k in KEYS:
        assert getattr(base, k) == pytest.approx(getattr(s, k), rel=1e-12), k
        assert getattr(base, k) != pytest.approx(changed[k], rel=1e-6), k


def test_the_stated_collision_and_line_search_values_are_the_model_main_compiled(configs):
    """ls_* and ccd_* are stated at MuJoCo's defaults: the cell's MJCF without those attributes
    (main's, before session 19) compiles to the same options, so the physics is unchanged."""
    import mujoco

    cell = _model(configs)
    bare = re.sub(r' (ls|ccd)_(iterations|tolerance)="[^"]*"', "", cell.xml)
    assert bare != cell.xml and "ccd_" not in bare and "ls_" not in bare
    m0 = mujoco.MjModel.from_xml_string(bare)
    for k in KEYS:
        assert getattr(m0.opt, k) == getattr(cell.model.opt, k), k


@pytest.mark.parametrize("key,value", [("ls_iterations", 0), ("ccd_iterations", 0), ("iterations", 0),
                                       ("ls_tolerance", 0.0), ("ccd_tolerance", -1e-6), ("tolerance", 0.0)])
def test_nonsense_solver_values_are_refused(configs, key, value):
    cfg = configs.physics
    with pytest.raises(ConfigError):
        dataclasses.replace(cfg, solver=dataclasses.replace(cfg.solver, **{key: value}))
