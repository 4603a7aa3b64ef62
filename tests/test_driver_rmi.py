"""RMI client against the RMI simulator over loopback TCP."""

import numpy as np
import pytest

from cell.hardware import build_driver, robot_limits

from drivers.robot import DriverState
from drivers.robot.config import override
from drivers.robot.errors import (NotConnected, NotSupported, RmiInitializeRefused,
                                  RmiNotReady)
from drivers.robot.rmi_sim import RmiSimulator
from cell.config import CELL_YAML
from cell.configs import load_all


@pytest.fixture
def sim():
    cfg = load_all(CELL_YAML).driver
    with RmiSimulator(cfg.rmi_sim, host="127.0.0.1", port=0,
                      initial_deg=(10.0, 20.0, 5.0, 0.0, -90.0, 30.0)) as s:
        yield s


def rmi_driver(sim):
    host, port = sim.address
    return build_driver(override(load_all(CELL_YAML).driver, backend="rmi",
                                rmi={"host": host, "port": port, "timeout_s": 1.0}),
                        robot_limits(load_all(CELL_YAML)))


def test_connect_redirects_to_the_session_port_and_initializes(sim):
    """FRC_Connect hands out a second port; GetStatus and Initialize run there."""
    d = rmi_driver(sim)
    with pytest.raises(NotConnected):
        d.read_joints()
    d.connect()
    assert d.state == DriverState.READY
    assert d.data_port != sim.address[1] and d.version == (5, 0)
    names = [m.get("Communication") or m.get("Command") for m in sim.requests]
    assert names[:3] == ["FRC_Connect", "FRC_GetStatus", "FRC_Initialize"]
    d.disconnect()
    assert sim.requests[-1] == {"Communication": "FRC_Disconnect"}


def test_joint_angles_with_j23_coupling(sim):
    """JointAngle J1..J6 [deg FANUC] -> URDF rad with J3_urdf = J3_fanuc + J2."""
    d = rmi_driver(sim)
    d.connect()
    q = d.read_joints()
    np.testing.assert_allclose(np.degrees(q), [10, 20, 25, 0, -90, 30], atol=1e-9)
    d.disconnect()


def test_gripper_writes_digital_outputs(sim):
    """close/open set the configured DOs with FRC_WriteDOUT."""
    g = load_all(CELL_YAML).driver.gripper
    d = rmi_driver(sim)
    d.connect()
    d.close_gripper()
    assert sim.do_bits == {g.do_open: False, g.do_close: True}
    d.open_gripper()
    assert sim.do_bits == {g.do_open: True, g.do_close: False}
    d.disconnect()


def test_error_ids_become_named_errors_and_reset_recovers(sim):
    """ErrorID 7015 (RMI_MOVE selected) and the simulator's not-ready code are named errors."""
    sim.select_rmi_move(True)
    d = rmi_driver(sim)
    with pytest.raises(RmiInitializeRefused, match="7015"):
        d.connect()
    assert d.state == DriverState.FAULTED
    d.disconnect()
    sim.select_rmi_move(False)
    d = rmi_driver(sim)
    d.connect()
    sim.raise_alarm("SRVO-001")
    with pytest.raises(RmiNotReady):
        d.conn.request({"Command": "FRC_Initialize", "GroupMask": 1})
    d.reset()  # FRC_Reset + FRC_Initialize
    assert d.state == DriverState.READY and d.status().ready
    d.abort()
    assert d.state == DriverState.STOPPED
    d.disconnect()


def test_reconnect_after_disconnect_and_streaming_not_supported(sim):
    """Only one session at a time, but a clean disconnect frees it; RMI does not stream."""
    from drivers.robot.types import JointTrajectory

    for _ in range(2):
        d = rmi_driver(sim)
        d.connect()
        z = np.zeros((2, 6))
        with pytest.raises(NotSupported, match="stream_motion"):
            d.execute(JointTrajectory(dt=0.008, positions=z, velocities=z, accelerations=z))
        d.disconnect()
