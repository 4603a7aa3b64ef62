"""J519 v1 packet layouts (byte-exact) and the driver over a socketpair."""

import socket
import struct

import numpy as np
import pytest

from cell.hardware import robot_limits
from drivers.robot import j519
from drivers.robot.j519_sim import J519Simulator
from drivers.robot.stream_motion import J519Driver
from drivers.robot.wire import AxisLimits, first_violation, to_float32, urdf_to_wire, wire_to_urdf
from cell.config import CELL_YAML
from cell.configs import load_all


def be32(x):
    return struct.pack(">I", x)


def test_sizes_match_the_spec():
    """Start/Stop 8 B, command 64 B, status 132 B, limit request 16 B, limit reply 184 B."""
    assert len(j519.Start().pack()) == 8
    assert len(j519.Stop().pack()) == 8
    assert len(j519.Command(seq=1, positions=(0.0,) * 6).pack()) == 64
    assert len(j519.Status(seq=1, status=0, time_stamp=0).pack()) == 132
    assert len(j519.LimitRequest(1, 0).pack()) == 16
    assert len(j519.LimitReply(1, 0, 2000, 8).pack()) == 184


def test_start_stop_limit_request_bytes():
    """Big-endian uint32 fields in spec order."""
    assert j519.Start().pack() == be32(0) + be32(1)
    assert j519.Stop().pack() == be32(2) + be32(1)
    assert j519.LimitRequest(axis=3, kind=2).pack() == be32(3) + be32(1) + be32(3) + be32(2)


def test_command_bytes_field_by_field():
    """type, version, seq, last u8, rd_io_type u8, rd_io_idx u16, rd_io_mask u16, data_style u8,
    wr_io_type u8, wr_io_idx u16, wr_io_mask u16, wr_io_val u16, unused u16, 9 float32."""
    pos = (1.5, -2.25, 3.0, 0.0, 90.0, -180.0)
    cmd = j519.Command(seq=0x01020304, positions=pos, last_data=True, rd_io_type=2,
                       rd_io_idx=1, rd_io_mask=3, wr_io_type=2, wr_io_idx=1, wr_io_mask=3,
                       wr_io_val=2)
    expected = (be32(1) + be32(1) + bytes([1, 2, 3, 4]) + bytes([1, 2]) + b"\x00\x01"
                + b"\x00\x03" + bytes([1, 2]) + b"\x00\x01" + b"\x00\x03" + b"\x00\x02"
                + b"\x00\x00" + b"".join(struct.pack(">f", v) for v in pos + (0.0,) * 3))
    assert cmd.pack() == expected
    back = j519.Command.unpack(expected)
    assert back.positions == pos + (0.0,) * 3 and back.seq == cmd.seq and back.last_data


def test_status_bytes_and_bits():
    """Status layout and the bit meanings (ready, cmd received, SYSRDY, in motion)."""
    joints = (10.0, 20.0, 30.0, 40.0, 50.0, 60.0)
    st = j519.Status(seq=9, status=0b1101, time_stamp=1234, joints=joints, rd_io_type=2,
                     rd_io_idx=1, rd_io_mask=3, rd_io_val=1)
    data = st.pack()
    assert data[:12] == be32(0) + be32(1) + be32(9)
    assert data[12] == 0b1101 and data[13] == 2
    assert data[14:20] == b"\x00\x01\x00\x03\x00\x01"
    assert data[20:24] == be32(1234)
    assert struct.unpack(">9f", data[60:96])[:6] == joints
    back = j519.Status.unpack(data)
    assert back.ready and not back.cmd_received and back.sysrdy and back.in_motion
    assert back.joints[:6] == joints


def test_limit_reply_roundtrip_and_unknown_packets():
    """The 184-byte limit reply round-trips; garbage is rejected by the parsers."""
    r = j519.LimitReply(2, 1, 2000, 8, tuple(float(i) for i in range(20)),
                        tuple(float(-i) for i in range(20)))
    assert j519.parse_from_robot(r.pack()) == r
    with pytest.raises(ValueError, match="unknown packet"):
        j519.parse_from_pc(be32(77) + be32(1))
    with pytest.raises(ValueError, match="unexpected packet"):
        j519.parse_from_robot(b"\x00" * 10)


def test_coupling_roundtrip_and_factor():
    """FANUC J3 = URDF J3 - k * J2 on the wire; the inverse restores URDF joints."""
    rng = np.random.default_rng(0)
    q = rng.uniform(-1.5, 1.5, size=(20, 6))
    for k in (0.0, 1.0):
        w = urdf_to_wire(q, k)
        np.testing.assert_allclose(w[:, 2], np.degrees(q[:, 2] - k * q[:, 1]))
        np.testing.assert_allclose(wire_to_urdf(w, k), q, atol=1e-12)


def test_per_cycle_check_finds_the_first_violation():
    """A velocity step is flagged as MOTN-721, a smooth ramp within the limits passes."""
    lim = AxisLimits.make([100.0] * 6, [1000.0] * 6, [10000.0] * 6)
    hist = np.zeros((3, 6))
    step = np.zeros((4, 6))
    step[1:, 0] = 5.0  # 5 deg in one 8 ms cycle: 625 deg/s
    v = first_violation(hist, step, 0.008, lim, 1e-3)
    assert v.kind == "velocity" and v.axis == 0 and v.index == 1 and v.alarm == "MOTN-721"
    t = np.arange(1, 200) * 0.008
    ramp = np.zeros((len(t), 6))
    ramp[:, 1] = 10000.0 / 6 * np.minimum(t, 0.05) ** 3  # jerk-limited start, then cruise
    ramp[:, 1] = to_float32(ramp[:, 1])
    assert first_violation(hist, ramp[:5], 0.008, lim, 1e-3) is None


def test_driver_over_socketpair_follows_the_sequence_rules():
    """Hand the driver one end of a socketpair and the simulator the other: the first command
    carries the seq of a status received, each later one +1, the last has last_data set."""
    from driver_helpers import TOLERANT_CYCLES, tolerant_sim_config

    cfg = load_all(CELL_YAML).driver
    a, b = socket.socketpair(socket.AF_UNIX, socket.SOCK_DGRAM)
    with J519Simulator(tolerant_sim_config(), sock=b) as sim:
        d = J519Driver(cfg, transport=a, robot_limits=robot_limits(load_all(CELL_YAML)), lost_cycles=TOLERANT_CYCLES)
        d.connect()
        assert d.state.value == "ready"
        np.testing.assert_allclose(d.limits.vel, np.array(cfg.j519_sim.vel_deg_s) * 0.8)
        q0 = d.wire_joints()
        from drivers.robot.moves import plan_move

        r = d.execute(plan_move(d, q0, q0 + [5, -5, 5, 0, 10, 20]))
        assert r.outcome == "completed"
        cmds = sim.model.commands
        seqs = [c.seq for c in cmds]
        assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))
        assert [c.last for c in cmds] == [False] * (len(cmds) - 1) + [True]
        np.testing.assert_allclose(d.wire_joints(), q0 + [5, -5, 5, 0, 10, 20], atol=1e-4)
        assert sim.model.stats.alarms == []
        d.disconnect()
    a.close()
