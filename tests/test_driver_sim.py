"""The ``sim`` backend: lifecycle, validation before motion, limits, e-stop, gripper, stop."""

import dataclasses

import numpy as np
import pytest

from cell.hardware import build_driver, robot_limits
from cell.motion.errors import TrajectoryLimitViolation
from drivers.robot import DriverState
from drivers.robot.errors import (ControllerLimitsExceeded, CycleMismatch, EStopped,
                                  InvalidState, NonFiniteJoints, NotConnected, StartMismatch,
                                  TargetOutOfLimits)
from drivers.robot.moves import move_to
from drivers.robot.types import GripperEvent, JointTrajectory

from driver_helpers import move_traj
from cell.config import CELL_YAML
from cell.configs import load_all


@pytest.fixture
def drv():
    d = build_driver(load_all(CELL_YAML).driver, robot_limits(load_all(CELL_YAML)))  # backend: sim in config/driver.yaml
    d.connect()
    yield d
    d.disconnect()


def test_reading_before_connect_is_an_error():
    """read_joints before connect raises NotConnected instead of returning None."""
    d = build_driver(load_all(CELL_YAML).driver, robot_limits(load_all(CELL_YAML)))
    assert d.state == DriverState.DISCONNECTED
    with pytest.raises(NotConnected, match="connect"):
        d.read_joints()


def test_move_reaches_the_target_and_mirrors_state(drv):
    """A Ruckig move is streamed; the controller reports the target at standstill."""
    assert drv.state == DriverState.READY
    delta = np.array([30.0, -20.0, 15.0, 45.0, 30.0, -90.0])
    q0 = drv.wire_joints()
    r = drv.execute(move_traj(drv, delta))
    assert r.outcome == "completed" and drv.state == DriverState.READY
    np.testing.assert_allclose(drv.wire_joints(), q0 + delta, atol=1e-3)
    assert drv.controller.stats.alarms == [] and drv.controller.stats.limit_violations == 0
    st = drv.status()
    assert st.ready and not st.in_motion and not st.estop and st.error_code is None


def test_nan_trajectory_rejected_before_motion(drv):
    """NaN joints -> NonFiniteJoints, and no command reaches the controller."""
    traj = move_traj(drv, [10, 0, 0, 0, 0, 0])
    pos = traj.positions.copy()
    pos[5, 2] = np.nan
    with pytest.raises(NonFiniteJoints, match="NaN"):
        drv.execute(dataclasses.replace(traj, positions=pos))
    assert drv.controller.stats.commands == 0


def test_start_mismatch_and_cycle_mismatch_rejected(drv):
    """A plan that does not start at the current joints, or at another dt, does not move."""
    traj = move_traj(drv, [10, 0, 0, 0, 0, 0])
    shifted = dataclasses.replace(traj, positions=traj.positions + 0.05)
    with pytest.raises(StartMismatch, match="away from the current"):
        drv.execute(shifted)
    with pytest.raises(CycleMismatch, match="controller cycle"):
        drv.execute(dataclasses.replace(traj, dt=0.004))
    assert drv.controller.stats.commands == 0


def test_trajectory_outside_joint_limits_rejected(drv):
    """A plan leaving the position limits is refused by the planner check, robot unmoved."""
    n = 50
    q0 = drv.read_joints()
    pos = np.tile(q0, (n, 1))
    pos[:, 4] = np.linspace(q0[4], q0[4] - 1.2, n)  # J5 from -90 to about -159 deg
    z = np.zeros_like(pos)
    traj = JointTrajectory(dt=0.008, positions=pos, velocities=z, accelerations=z)
    with pytest.raises((TargetOutOfLimits, TrajectoryLimitViolation)):
        drv.execute(traj)
    assert drv.controller.stats.commands == 0


def test_controller_limits_checked_on_the_wire(drv):
    """A plan inside the planner's URDF limits can still exceed the controller's FANUC-J3
    limit through the J2/J3 coupling: refused with a named error before anything moves."""
    from cell.motion.trajectory import plan_joint_move

    q0 = drv.read_joints()
    traj = plan_joint_move(q0, q0 + np.radians([0, 40, -40, 0, 0, 0]), load_all(CELL_YAML).joint_limits,
                           0.008, 1.0)
    with pytest.raises(ControllerLimitsExceeded, match="J3 jerk"):
        drv.execute(traj)
    assert drv.controller.stats.commands == 0


def test_move_to_replans_slower_when_the_wire_check_fails(drv):
    """move_to (the CLI path) slows the planner down until the wire side fits."""
    r = move_to(drv, [0, 40, -40, 0, -90, 0], speed=1.0)
    assert r["reached"] and drv.controller.stats.limit_violations == 0


def test_target_out_of_limits_from_move_to(drv):
    """move_to refuses an unreachable target with a named error."""
    with pytest.raises(TargetOutOfLimits, match="joint_5"):
        move_to(drv, [0, 0, 0, 0, -170, 0])


def test_estop_during_stream_is_a_named_error_and_faults(drv):
    """The simulated e-stop drops SYSRDY; the driver stops with EStopped and needs reset."""
    drv.controller.trigger_estop(after_ticks=20)
    with pytest.raises(EStopped, match="e-stop"):
        drv.execute(move_traj(drv, [60, 0, 0, 0, 0, 0]))
    assert drv.state == DriverState.FAULTED and drv.status().estop
    with pytest.raises(InvalidState, match="not allowed in state faulted"):
        drv.execute(move_traj(drv, [1, 0, 0, 0, 0, 0]))
    drv.controller.release_estop()
    drv.reset()
    assert drv.state == DriverState.READY
    assert drv.execute(move_traj(drv, [5, 0, 0, 0, 0, 0])).outcome == "completed"


def test_gripper_events_and_idle_gripper_use_digital_outputs(drv):
    """Gripper events set the configured DOs in the command stream; set_gripper works idle."""
    g = drv.config.gripper
    traj = move_traj(drv, [10, 0, 0, 0, 0, 0])
    traj = dataclasses.replace(traj, gripper_events=[GripperEvent(10, "close")])
    drv.execute(traj)
    assert drv.controller.do_bits[g.do_close] == 1 and drv.controller.do_bits[g.do_open] == 0
    drv.open_gripper()
    assert drv.controller.do_bits[g.do_open] == 1 and drv.controller.do_bits[g.do_close] == 0
    assert drv.status().gripper == "open"


def test_controlled_stop_decelerates_within_limits(drv):
    """stop() mid-motion brakes with Ruckig inside the limits: no alarm, robot at rest."""
    import threading

    traj = move_traj(drv, [120, 0, 0, 0, 0, 0])
    # The non-realtime sim streams as fast as the CPU: request the stop from a tick hook.
    original_tick = drv.controller.tick
    count = {"n": 0}

    def tick(now):
        count["n"] += 1
        if count["n"] == 40:
            stopper = threading.Thread(target=drv.stop, kwargs={"timeout": 0})
            stopper.start()
            stopper.join()
        return original_tick(now)

    drv.controller.tick = tick
    r = drv.execute(traj)
    assert r.outcome == "stopped" and drv.state == DriverState.STOPPED
    assert drv.controller.stats.alarms == []
    final = drv.wire_joints()
    assert 1.0 < final[0] - 0.0 < 119.0
    assert drv.execute(move_traj(drv, [-5, 0, 0, 0, 0, 0])).outcome == "completed"
