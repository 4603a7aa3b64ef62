"""The pick loop drives the arm's servos with the trajectory's setpoints, step by step (issue 13).

``PickSimulator.run_pick`` writes the arm's position and velocity actuators through one view of
``ctrl`` in the actuators' order and hands several substeps of the hold to one ``mj_step`` call
(session 19). What it must write is fixed by the trajectory alone: on every physics step of a
moving cycle k, sub-step j of n, the setpoint ``p[k] + (j / n) (p[k+1] - p[k])`` (positions and
velocities alike) on the actuators of the joints in the robot's order; then the last rotate
setpoint held for ``evaluate.hold_time``, n steps a cycle. The test records ``ctrl`` at every
``mj_step`` call of a real pick of the built-in box and compares it, to the bit, with that
interpolation computed here from the trajectory. The contact classification the loop reads is
tested against a contact-by-contact reading in ``tests/test_physics_contacts.py``; the held,
dropped and knocked verdicts in ``tests/test_physics_held.py``. Run without MuJoCo's contacts,
the same pick must not hold the part (the verdict is the contact dynamics', not a pass-through).
"""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from physics_helpers import BOX_AT, TABLE_Z, plan_builtin_box


@pytest.fixture(scope="module")
def box():
    return plan_builtin_box()[:3]


class _CtrlRecorder:
    """The ``mujoco`` module with ``mj_step`` recording the arm's actuator values and the step
    count of each call before stepping."""

    def __init__(self, mj, pos_act, vel_act):
        self._mj, self._pos, self._vel = mj, np.asarray(pos_act), np.asarray(vel_act)
        self.calls: list = []

    def __getattr__(self, name):
        return getattr(self._mj, name)

    def mj_step(self, m, d, nstep=1):
        self.calls.append((d.ctrl[self._pos].copy(), d.ctrl[self._vel].copy(), int(nstep)))
        self._mj.mj_step(m, d, nstep)


def _expected_calls(traj, nsub: int, n_hold: int) -> list:
    """The setpoints a step-by-step servo loop writes: positions and velocities interpolated
    linearly within each moving cycle up to the end of ``rotate``, then the last one held."""
    pos, vel = np.asarray(traj.positions), np.asarray(traj.velocities)
    end_k = dict((name, b) for name, a, b in traj.segments)["rotate"] - 1
    out = []
    for k in range(end_k):
        for j in range(nsub):
            f = j / nsub
            out.append((pos[k] + f * (pos[k + 1] - pos[k]), vel[k] + f * (vel[k + 1] - vel[k]), 1))
    out += [(pos[end_k], vel[end_k], nsub)] * n_hold
    return out


def test_pick_loop_writes_the_trajectory_setpoints_bit_for_bit(box):
    picker, grasp, traj = box
    sim = picker.sim
    sim.place(BOX_AT, traj.positions[0], sim.gripper.d_max / 2, sleep=sim.cfg.solver.pick_sleep)
    real = sim.mj
    rec = _CtrlRecorder(real, sim.cell.arm_pos_act, sim.cell.arm_vel_act)
    sim.mj = rec
    try:
        result = sim.run_pick(traj, grasp.width)
    finally:
        sim.mj = real
    nsub = max(1, int(round(traj.dt / sim.model.opt.timestep)))
    want = _expected_calls(traj, nsub, int(round(sim.cfg.evaluate.hold_time / traj.dt)))
    assert len(rec.calls) == len(want)
    for i, ((q, v, n), (q_w, v_w, n_w)) in enumerate(zip(rec.calls, want)):
        assert n == n_w and np.array_equal(q, q_w) and np.array_equal(v, v_w), i
    # the setpoints moved the arm (not a constant write) and the pick held the part
    assert np.ptp(np.array([c[0] for c in rec.calls]), axis=0).max() > 0.1
    assert result.success and result.held and sim.object2base()[2, 3] > BOX_AT[2, 3] + 0.08
    off = _no_contact(picker)
    off.place(BOX_AT, traj.positions[0], off.gripper.d_max / 2)
    assert not off.run_pick(traj, grasp.width).held


def _no_contact(picker):
    from cell.physics.model import build_cell_model
    from cell.physics.sim import PickSimulator

    cfg = picker.cfg
    off = dataclasses.replace(cfg, solver=dataclasses.replace(cfg.solver, disable=("contact",)))
    return PickSimulator(build_cell_model(off, picker.gripper, TABLE_Z, picker.spec), off, picker.gripper)


def test_a_model_whose_arm_servos_do_not_fill_one_range_is_refused_by_name():
    from cell.physics.sim import PhysicsError, _one_range

    assert _one_range(np.array([3, 4, 5]), "x") == slice(3, 6)
    with pytest.raises(PhysicsError, match="the arm's actuators in ctrl do not fill one range"):
        _one_range(np.array([0, 1, 3]), "the arm's actuators in ctrl")
