"""One contact point per (pad tile, part piece) pair in the held phases of an external grasp
(``solver.external_grip_multiccd``; session 20).

MuJoCo 4.1's multi-point convex contacts (multiccd) give a pad tile pressed flat on a face up to
4 points from every convex piece under it; ``run_pick`` turns them off at an external grasp's
close when the key is false, and only there: before the close (the approach, the knock check),
in internal grasps and after the pick the model's own flags hold. The test records the disable
flags and the contacts at every ``mj_step`` of a real pick of the built-in box (one convex piece)
and checks where the flag acts, that it acts (the same pinch with the key true has tiles with
several points on the box), that the box is held either way, and that no pick leaves the flag set.
"""
from __future__ import annotations

import collections
import dataclasses

import numpy as np
import pytest

from cell.config import CELL_YAML
from cell.configs import load_all
from physics_helpers import BOX_AT, TABLE_Z, plan_builtin_box


@pytest.fixture(scope="module")
def box():
    return plan_builtin_box()


class _Recorder:
    """The ``mujoco`` module with ``mj_step`` logging, after each call, the simulated time, the
    multiccd bit of the disable flags and the most contacts any (inner pad tile, part geom) pair has."""

    def __init__(self, mj, sim):
        self._mj, self.rows = mj, []
        m = sim.model
        names = [mj.mj_id2name(m, mj.mjtObj.mjOBJ_GEOM, i) or "" for i in range(m.ngeom)]
        self._tile = np.array(["_pad_in" in n for n in names])
        self._part = np.zeros(m.ngeom, bool)
        self._part[list(sim._part)] = True
        self._bit = int(mj.mjtDisableBit.mjDSBL_MULTICCD)

    def __getattr__(self, name):
        return getattr(self._mj, name)

    def mj_step(self, m, d, nstep=1):
        self._mj.mj_step(m, d, nstep)
        g = d.contact.geom[:d.ncon]
        on = (self._tile[g[:, 0]] & self._part[g[:, 1]]) | (self._tile[g[:, 1]] & self._part[g[:, 0]])
        per_pair = collections.Counter(map(tuple, g[on].tolist()))
        self.rows.append((float(d.time), bool(m.opt.disableflags & self._bit), max(per_pair.values(), default=0)))


def _pick(sim, grasp, traj, internal=False):
    real = sim.mj
    rec = sim.mj = _Recorder(real, sim)
    try:
        sim.place(BOX_AT, traj.positions[0], sim.gripper.d_max / 2, sleep=sim.cfg.solver.pick_sleep)
        t0 = float(sim.data.time)
        rec.rows = []
        held = sim.run_pick(traj, grasp.width, internal=internal)
    finally:
        sim.mj = real
    close_t = t0 + min(e.index for e in traj.gripper_events if e.action == "close") * traj.dt
    rows = np.array(rec.rows)
    return held, rows[rows[:, 0] <= close_t + 1e-9], rows[rows[:, 0] > close_t + 1e-9]


def _simulator(picker, configs, on: bool):
    from cell.physics.model import build_cell_model
    from cell.physics.sim import PickSimulator

    cfg = configs.physics
    cfg = dataclasses.replace(cfg, solver=dataclasses.replace(cfg.solver, external_grip_multiccd=on))
    return PickSimulator(build_cell_model(cfg, configs.gripper, TABLE_Z, picker.sim.cell.part, cfg.obstacles),
                         cfg, configs.gripper)


def test_one_point_per_tile_and_piece_from_the_close_of_an_external_grasp(box):
    picker, grasp, traj, configs = box
    one = _simulator(picker, configs, on=False)
    multi = _simulator(picker, configs, on=True)
    compiled = int(one.model.opt.disableflags)

    held, before, after = _pick(one, grasp, traj)
    assert held.success, held.reason
    assert not before[:, 1].any(), "multiccd switched off before the close"
    assert after[:, 1].all(), "multiccd not off in the held phases"
    assert after[:, 2].max() == 1, "a tile got more than one point from the box with multiccd off"
    assert int(one.model.opt.disableflags) == compiled, "the pick left the flag set"

    held_m, before_m, after_m = _pick(multi, grasp, traj)
    assert held_m.success, held_m.reason
    assert not before_m[:, 1].any() and not after_m[:, 1].any()
    # the key acts: with multiccd the box's flat faces give a tile several points
    assert after_m[:, 2].max() >= 3
    # before the close both ran the same physics (the same flags and inputs)
    assert held.knock_m == held_m.knock_m and held.knock_deg == held_m.knock_deg


def test_internal_grasps_keep_the_models_multi_point_contacts(box):
    picker, grasp, traj, configs = box
    one = _simulator(picker, configs, on=False)
    compiled = int(one.model.opt.disableflags)
    _, before, after = _pick(one, grasp, traj, internal=True)
    assert not before[:, 1].any() and not after[:, 1].any()
    assert int(one.model.opt.disableflags) == compiled


def test_the_key_is_in_the_configuration():
    cfg = load_all(CELL_YAML).physics
    assert isinstance(cfg.solver.external_grip_multiccd, bool)
