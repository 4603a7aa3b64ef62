"""Stream Motion (J519) protocol version 1 ("classic") packets, byte-exact.

Layouts (big-endian, every field uint32 unless marked) follow ``fanuc.md`` §1A:

====================  ======  =============================================================
packet                bytes   fields
====================  ======  =============================================================
Start (PC→robot)      8       type=0, version
Stop                  8       type=2, version
Command               64      type=1, version, seq, last_data u8, rd_io_type u8,
                              rd_io_idx u16, rd_io_mask u16, data_style u8, wr_io_type u8,
                              wr_io_idx u16, wr_io_mask u16, wr_io_val u16, unused u16,
                              9 × float32 (deg / mm)
Status (robot→PC)     132     type=0, version, seq, status u8, rd_io_type u8, rd_io_idx u16,
                              rd_io_mask u16, rd_io_val u16, time_stamp (ms),
                              9 float Cartesian, 9 float joint, 9 float motor current
Limit request         16      type=3, version, axis (1-9), kind (0 vel, 1 acc, 2 jerk)
Limit reply           184     type=3, version, axis, kind, max_cartesian_speed, interval,
                              20 float no-payload, 20 float full-payload
====================  ======  =============================================================

One extra packet is **not** part of J519: :class:`AlarmNotice` (type 0x5349_4D41, "SIMA"),
sent only by :mod:`drivers.robot.j519_sim` to tell the client which alarm it raised. A real
controller shows the alarm on the pendant (readable over RMI FRC_ReadError); over v1 Stream
Motion the client only sees the ready bit drop.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field

VERSION = 1

TYPE_START = 0
TYPE_STATUS = 0
TYPE_COMMAND = 1
TYPE_STOP = 2
TYPE_LIMIT = 3
TYPE_ALARM = 0x53494D41  # simulator extension, see module docstring

DATA_STYLE_CARTESIAN = 0
DATA_STYLE_JOINT = 1

KIND_VEL = 0
KIND_ACC = 1
KIND_JERK = 2

# Status bits (v1).
BIT_READY = 1 << 0  # TP program waiting at IBGN start: commands accepted
BIT_CMD_RECEIVED = 1 << 1
BIT_SYSRDY = 1 << 2  # servo power on; dropped by an e-stop
BIT_IN_MOTION = 1 << 3

START_FMT = struct.Struct(">II")
STOP_FMT = struct.Struct(">II")
COMMAND_FMT = struct.Struct(">IIIBBHHBBHHHH9f")
STATUS_FMT = struct.Struct(">IIIBBHHHI9f9f9f")
LIMIT_REQ_FMT = struct.Struct(">IIII")
LIMIT_REPLY_FMT = struct.Struct(">IIIIII20f20f")
ALARM_FMT = struct.Struct(">II16s64s")

assert START_FMT.size == 8 and COMMAND_FMT.size == 64 and STATUS_FMT.size == 132
assert LIMIT_REQ_FMT.size == 16 and LIMIT_REPLY_FMT.size == 184


def _floats9(values) -> tuple[float, ...]:
    vals = tuple(float(v) for v in values)
    if len(vals) > 9:
        raise ValueError(f"at most 9 axis values, got {len(vals)}")
    return vals + (0.0,) * (9 - len(vals))


@dataclass(frozen=True)
class Start:
    version: int = VERSION

    def pack(self) -> bytes:
        return START_FMT.pack(TYPE_START, self.version)


@dataclass(frozen=True)
class Stop:
    version: int = VERSION

    def pack(self) -> bytes:
        return STOP_FMT.pack(TYPE_STOP, self.version)


@dataclass(frozen=True)
class Command:
    """One motion command (PC→robot), positions in deg (joint) or mm/deg (Cartesian)."""

    seq: int
    positions: tuple[float, ...]
    last_data: bool = False
    data_style: int = DATA_STYLE_JOINT
    rd_io_type: int = 0
    rd_io_idx: int = 0
    rd_io_mask: int = 0
    wr_io_type: int = 0
    wr_io_idx: int = 0
    wr_io_mask: int = 0
    wr_io_val: int = 0
    version: int = VERSION

    def pack(self) -> bytes:
        return COMMAND_FMT.pack(
            TYPE_COMMAND, self.version, self.seq & 0xFFFFFFFF, int(self.last_data),
            self.rd_io_type, self.rd_io_idx, self.rd_io_mask, self.data_style,
            self.wr_io_type, self.wr_io_idx, self.wr_io_mask, self.wr_io_val, 0,
            *_floats9(self.positions),
        )

    @classmethod
    def unpack(cls, data: bytes) -> "Command":
        f = COMMAND_FMT.unpack(data)
        return cls(seq=f[2], last_data=bool(f[3]), rd_io_type=f[4], rd_io_idx=f[5],
                   rd_io_mask=f[6], data_style=f[7], wr_io_type=f[8], wr_io_idx=f[9],
                   wr_io_mask=f[10], wr_io_val=f[11], positions=tuple(f[13:22]), version=f[1])


@dataclass(frozen=True)
class Status:
    """One status packet (robot→PC). Joint values in deg, FANUC convention."""

    seq: int
    status: int
    time_stamp: int
    cartesian: tuple[float, ...] = (0.0,) * 9
    joints: tuple[float, ...] = (0.0,) * 9
    currents: tuple[float, ...] = (0.0,) * 9
    rd_io_type: int = 0
    rd_io_idx: int = 0
    rd_io_mask: int = 0
    rd_io_val: int = 0
    version: int = VERSION

    @property
    def ready(self) -> bool:
        return bool(self.status & BIT_READY)

    @property
    def cmd_received(self) -> bool:
        return bool(self.status & BIT_CMD_RECEIVED)

    @property
    def sysrdy(self) -> bool:
        return bool(self.status & BIT_SYSRDY)

    @property
    def in_motion(self) -> bool:
        return bool(self.status & BIT_IN_MOTION)

    def pack(self) -> bytes:
        return STATUS_FMT.pack(
            TYPE_STATUS, self.version, self.seq & 0xFFFFFFFF, self.status, self.rd_io_type,
            self.rd_io_idx, self.rd_io_mask, self.rd_io_val, self.time_stamp & 0xFFFFFFFF,
            *_floats9(self.cartesian), *_floats9(self.joints), *_floats9(self.currents),
        )

    @classmethod
    def unpack(cls, data: bytes) -> "Status":
        f = STATUS_FMT.unpack(data)
        return cls(seq=f[2], status=f[3], rd_io_type=f[4], rd_io_idx=f[5], rd_io_mask=f[6],
                   rd_io_val=f[7], time_stamp=f[8], cartesian=tuple(f[9:18]),
                   joints=tuple(f[18:27]), currents=tuple(f[27:36]), version=f[1])


@dataclass(frozen=True)
class LimitRequest:
    axis: int  # 1..9
    kind: int  # KIND_VEL / KIND_ACC / KIND_JERK
    version: int = VERSION

    def pack(self) -> bytes:
        return LIMIT_REQ_FMT.pack(TYPE_LIMIT, self.version, self.axis, self.kind)

    @classmethod
    def unpack(cls, data: bytes) -> "LimitRequest":
        f = LIMIT_REQ_FMT.unpack(data)
        return cls(axis=f[2], kind=f[3], version=f[1])


@dataclass(frozen=True)
class LimitReply:
    """Limit table of one axis and kind: 20 values per 5 % step of Vmax, no/full payload."""

    axis: int
    kind: int
    max_cartesian_speed: int
    interval: int
    no_payload: tuple[float, ...] = field(default=(0.0,) * 20)
    full_payload: tuple[float, ...] = field(default=(0.0,) * 20)
    version: int = VERSION

    def pack(self) -> bytes:
        if len(self.no_payload) != 20 or len(self.full_payload) != 20:
            raise ValueError("limit reply needs 20 + 20 values")
        return LIMIT_REPLY_FMT.pack(TYPE_LIMIT, self.version, self.axis, self.kind,
                                    self.max_cartesian_speed, self.interval,
                                    *self.no_payload, *self.full_payload)

    @classmethod
    def unpack(cls, data: bytes) -> "LimitReply":
        f = LIMIT_REPLY_FMT.unpack(data)
        return cls(axis=f[2], kind=f[3], max_cartesian_speed=f[4], interval=f[5],
                   no_payload=tuple(f[6:26]), full_payload=tuple(f[26:46]), version=f[1])


@dataclass(frozen=True)
class AlarmNotice:
    """Simulator-only: the alarm the simulator just raised (see module docstring)."""

    alarm: str
    message: str = ""

    def pack(self) -> bytes:
        return ALARM_FMT.pack(TYPE_ALARM, VERSION, self.alarm.encode()[:16],
                              self.message.encode()[:64])

    @classmethod
    def unpack(cls, data: bytes) -> "AlarmNotice":
        f = ALARM_FMT.unpack(data)
        return cls(alarm=f[2].rstrip(b"\0").decode(errors="replace"),
                   message=f[3].rstrip(b"\0").decode(errors="replace"))


def packet_type(data: bytes) -> int | None:
    """The leading type field of a packet, or None if shorter than 4 bytes."""
    if len(data) < 4:
        return None
    return struct.unpack_from(">I", data)[0]


def parse_from_robot(data: bytes) -> Status | LimitReply | AlarmNotice:
    """Decode a robot→PC packet by type and size; raise ValueError if it is neither."""
    t = packet_type(data)
    if t == TYPE_STATUS and len(data) == STATUS_FMT.size:
        return Status.unpack(data)
    if t == TYPE_LIMIT and len(data) == LIMIT_REPLY_FMT.size:
        return LimitReply.unpack(data)
    if t == TYPE_ALARM and len(data) == ALARM_FMT.size:
        return AlarmNotice.unpack(data)
    raise ValueError(f"unexpected packet from robot: type={t} size={len(data)}")


def parse_from_pc(data: bytes) -> Start | Stop | Command | LimitRequest:
    """Decode a PC→robot packet by type and size; raise ValueError if it is none of them."""
    t = packet_type(data)
    if t == TYPE_START and len(data) == START_FMT.size:
        return Start(version=START_FMT.unpack(data)[1])
    if t == TYPE_STOP and len(data) == STOP_FMT.size:
        return Stop(version=STOP_FMT.unpack(data)[1])
    if t == TYPE_COMMAND and len(data) == COMMAND_FMT.size:
        return Command.unpack(data)
    if t == TYPE_LIMIT and len(data) == LIMIT_REQ_FMT.size:
        return LimitRequest.unpack(data)
    raise ValueError(f"unknown packet: type={t} size={len(data)}")
