"""A model of the J519 side of an R-30iB Plus controller, independent of any transport.

The model is driven by two calls: :meth:`ControllerModel.receive` for every packet from a
client and :meth:`ControllerModel.tick` once per controller cycle. Both return the packets to
send back as ``(bytes, addr)`` pairs. :mod:`drivers.robot.j519_sim` wraps it in a UDP server
with a real-time timer; the in-process ``sim`` backend ticks it from the driver's thread.

Behaviour (what a client sees):

* Start opens a session; a status packet goes out every tick until Stop. A Start while a
  session runs raises MOTN-607 (the running session faults too); Stop from anyone ends it.
* One command is consumed per tick from a small buffer. Sequence rules: the first command's
  seq must equal the seq of one of the last ``seq_window`` statuses, later ones +1; a command
  ahead of the newest status is an error too (SIM-001).
* The first command must lie within ``first_position_tol_deg`` of the current position
  (MOTN-625), every command within the stroke limits (MOTN-017), and the commanded positions
  cycle by cycle within vel/acc (MOTN-721) and jerk (MOTN-722) limits
  (:func:`drivers.robot.wire.first_violation`).
* More than ``late_cycles`` consecutive ticks without a command once streaming started raise
  MOTN-603. ``last_data`` ends the motion: the ready bit drops until a new session.
* Unknown packets raise HOST-380. An alarm freezes the robot, drops the ready bit and is
  announced with the simulator-only :class:`~drivers.robot.j519.AlarmNotice`.
* :meth:`trigger_estop` drops SYSRDY and ready (the session survives, as measured on a CRX);
  after :meth:`release_estop` a new session (Stop, Start) is needed.
* ``servo`` (optional) is the arm behind the controller: every cycle of a started session it
  gets the commanded joints and digital outputs (the physics cell tracks them, position
  controlled). A servo that raises is alarm SIM-003, never a silent stop.
"""

from __future__ import annotations

import logging
import threading
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from . import j519
from .config import J519SimConfig
from .wire import AxisLimits, first_violation

log = logging.getLogger("drivers.robot.controller_model")

ALARM_TEXT = {
    "MOTN-603": "Receiving interval over",
    "MOTN-607": "Start received while streaming (no Stop)",
    "MOTN-625": "First position too far from current position",
    "MOTN-721": "Velocity/acceleration limit exceeded",
    "MOTN-722": "Jerk limit exceeded",
    "MOTN-017": "Stroke limit",
    "SIM-001": "Command sequence number error",
    "SIM-002": "Cartesian data style not supported by the simulator",
    "HOST-380": "Unknown packet type",
    "SIM-003": "Servo model failure (the simulated arm behind the controller)",
}


@dataclass
class CommandRecord:
    """One command as received (``t`` on the model's clock, [s])."""

    t: float
    seq: int
    last: bool
    positions: tuple[float, ...]
    wr_io: tuple[int, int, int, int]


@dataclass
class _Session:
    addr: object
    status_seq: int = 0
    started: bool = False  # first command consumed
    done: bool = False  # last_data consumed
    last_cmd_seq: int | None = None
    underruns: int = 0
    queue: deque = field(default_factory=deque)
    sent_seqs: deque = field(default_factory=deque)
    cmd_this_tick: bool = False
    rd_io: tuple[int, int, int] = (0, 0, 0)


@dataclass
class ModelStats:
    """Counters for benchmarks and tests."""

    ticks: int = 0
    statuses_sent: int = 0
    commands: int = 0
    underrun_ticks: int = 0  # ticks that found the command buffer empty while streaming
    limit_violations: int = 0
    stops: int = 0  # Stop packets received (from any client)
    alarms: list[str] = field(default_factory=list)


class ControllerModel:
    """J519 controller behaviour; thread-safe (the UDP server and tests call in parallel)."""

    def __init__(self, cfg: J519SimConfig, cycle_s: float | None = None):
        self.cfg = cfg
        self.cycle_s = cycle_s if cycle_s is not None else cfg.cycle_ms / 1000.0
        self.limits = AxisLimits.make(cfg.vel_deg_s, cfg.acc_deg_s2, cfg.jerk_deg_s3,
                                      np.maximum(np.abs(cfg.lower_deg), np.abs(cfg.upper_deg)))
        self._lock = threading.RLock()
        self.joints = np.array(cfg.initial_deg, dtype=float)
        self._history = np.tile(self.joints, (3, 1))
        self.alarm: str | None = None
        self.estop = False
        self._estop_in: int | None = None
        self.do_bits: dict[int, int] = {}
        self._session: _Session | None = None
        self._in_motion = False
        self._t0: float | None = None
        self._now = 0.0
        self._alarm_countdown = 0
        self.commands: list[CommandRecord] = []
        # The arm behind the controller (e.g. the physics cell): ``servo.follow(joints_deg,
        # do_bits, new_command)`` once per cycle of a started session, with the commanded joints
        # (wire convention [deg]) and the digital outputs. None: the commanded joints are the arm's.
        self.servo = None
        self.stop_times: list[float] = []  # receive time of every Stop packet [s], model clock
        self.stats = ModelStats()

    # ---- test API ------------------------------------------------------------------------
    def trigger_estop(self, after_ticks: int = 0) -> None:
        """Press the e-stop now, or after ``after_ticks`` more ticks."""
        with self._lock:
            if after_ticks > 0:
                self._estop_in = after_ticks
            else:
                self._do_estop()

    def release_estop(self) -> None:
        with self._lock:
            self.estop = False

    def raise_alarm(self, alarm: str) -> None:
        """Raise ``alarm`` as if the controller had detected it."""
        with self._lock:
            self._fault(alarm)

    @property
    def session_active(self) -> bool:
        return self._session is not None

    @property
    def ready(self) -> bool:
        s = self._session
        return bool(s and not s.done and self.alarm is None and not self.estop)

    # ---- packets in ----------------------------------------------------------------------
    def receive(self, data: bytes, addr, now: float) -> list[tuple[bytes, object]]:
        """Handle one packet from ``addr`` at time ``now`` [s]; returns immediate replies."""
        with self._lock:
            self._now = now
            out: list[tuple[bytes, object]] = []
            try:
                pkt = j519.parse_from_pc(data)
            except ValueError:
                return self._fault("HOST-380", addr)
            if isinstance(pkt, j519.LimitRequest):
                out.append((self._limit_reply(pkt).pack(), addr))
            elif isinstance(pkt, j519.Start):
                if self._session is not None:
                    return self._fault("MOTN-607", addr)
                self._session = _Session(addr=addr)
                # A new session re-runs the TP program: earlier MOTN alarms count as reset.
                self.alarm = None
                self._history = np.tile(self.joints, (3, 1))
                self._in_motion = False
            elif isinstance(pkt, j519.Stop):
                self.stats.stops += 1
                self.stop_times.append(now)
                self._end_session()
            elif isinstance(pkt, j519.Command):
                self.stats.commands += 1
                self.commands.append(CommandRecord(now, pkt.seq, pkt.last_data, pkt.positions,
                                                   (pkt.wr_io_type, pkt.wr_io_idx,
                                                    pkt.wr_io_mask, pkt.wr_io_val)))
                s = self._session
                if s is not None and s.addr == addr and self.ready:
                    if pkt.seq > s.status_seq:
                        return self._fault("SIM-001", addr)
                    s.queue.append(pkt)
            return out

    # ---- one cycle -----------------------------------------------------------------------
    def tick(self, now: float) -> list[tuple[bytes, object]]:
        """Advance one controller cycle at time ``now`` [s]; returns the status (and alarms)."""
        with self._lock:
            self._now = now
            if self._t0 is None:
                self._t0 = now
            self.stats.ticks += 1
            out: list[tuple[bytes, object]] = []
            if self._estop_in is not None:
                self._estop_in -= 1
                if self._estop_in <= 0:
                    self._estop_in = None
                    self._do_estop()
            s = self._session
            if s is None:
                return out
            s.cmd_this_tick = False
            moved = False
            if self.ready:
                if s.queue:
                    out += self._consume(s, s.queue.popleft())
                    moved = self._in_motion
                elif s.started:
                    s.underruns += 1
                    self.stats.underrun_ticks += 1
                    if s.underruns > self.cfg.late_cycles:
                        out += self._fault("MOTN-603")
            if self.servo is not None and s.started and self._session is s:
                try:
                    self.servo.follow(self.joints, self.do_bits, s.cmd_this_tick)
                except Exception as e:  # the arm model failed: a controller alarm, never silent
                    log.error("servo model failed: %s: %s", type(e).__name__, e)
                    out += self._fault("SIM-003")
            if self.alarm is not None:
                self._alarm_countdown -= 1
                if self._alarm_countdown <= 0:
                    self._alarm_countdown = self.cfg.alarm_repeat_cycles
                    out.append((j519.AlarmNotice(self.alarm, ALARM_TEXT.get(self.alarm, "")).pack(),
                                s.addr))
            s = self._session
            if s is None:
                return out
            s.status_seq += 1
            s.sent_seqs.append(s.status_seq)
            while len(s.sent_seqs) > self.cfg.seq_window:
                s.sent_seqs.popleft()
            bits = 0
            if self.ready:
                bits |= j519.BIT_READY
            if s.cmd_this_tick:
                bits |= j519.BIT_CMD_RECEIVED
            if not self.estop:
                bits |= j519.BIT_SYSRDY
            if moved and self.alarm is None and not self.estop:
                bits |= j519.BIT_IN_MOTION
            rd_type, rd_idx, rd_mask = s.rd_io
            rd_val = self._read_do(rd_idx, rd_mask) if rd_type else 0
            ts = int((now - self._t0) * 1000.0) // 2 * 2
            status = j519.Status(seq=s.status_seq, status=bits, time_stamp=ts,
                                 joints=tuple(self.joints), rd_io_type=rd_type,
                                 rd_io_idx=rd_idx, rd_io_mask=rd_mask, rd_io_val=rd_val)
            out.append((status.pack(), s.addr))
            self.stats.statuses_sent += 1
            return out

    # ---- internals -----------------------------------------------------------------------
    def _consume(self, s: _Session, cmd: j519.Command) -> list[tuple[bytes, object]]:
        first = not s.started
        if first:
            if cmd.seq not in s.sent_seqs:
                return self._fault("SIM-001")
        elif cmd.seq != (s.last_cmd_seq + 1) & 0xFFFFFFFF:
            return self._fault("SIM-001")
        s.last_cmd_seq = cmd.seq
        s.underruns = 0
        s.cmd_this_tick = True
        if cmd.data_style != j519.DATA_STYLE_JOINT:
            return self._fault("SIM-002")
        target = np.array(cmd.positions[:6], dtype=float)
        if not np.all(np.isfinite(target)):
            return self._fault("MOTN-017")
        if first and np.max(np.abs(target - self.joints)) > self.cfg.first_position_tol_deg:
            return self._fault("MOTN-625")
        if np.any(target < np.asarray(self.cfg.lower_deg)) or np.any(
                target > np.asarray(self.cfg.upper_deg)):
            return self._fault("MOTN-017")
        v = first_violation(self._history, target[None, :], self.cycle_s, self.limits,
                            self.cfg.limit_rel_tol)
        if v is not None:
            self.stats.limit_violations += 1
            return self._fault(v.alarm)
        s.started = True
        self._in_motion = bool(np.any(np.abs(target - self.joints) > 1e-9))
        self._history = np.vstack([self._history[1:], target])
        self.joints = target
        if cmd.wr_io_type:
            for bit in range(16):
                if cmd.wr_io_mask >> bit & 1:
                    self.do_bits[cmd.wr_io_idx + bit] = cmd.wr_io_val >> bit & 1
        s.rd_io = (cmd.rd_io_type, cmd.rd_io_idx, cmd.rd_io_mask)
        if cmd.last_data:
            s.done = True
        return []

    def _read_do(self, idx: int, mask: int) -> int:
        val = 0
        for bit in range(16):
            if mask >> bit & 1 and self.do_bits.get(idx + bit, 0):
                val |= 1 << bit
        return val

    def _fault(self, alarm: str, addr=None) -> list[tuple[bytes, object]]:
        self.stats.alarms.append(alarm)
        if self.alarm is None:
            self.alarm = alarm
        self._freeze()
        self._alarm_countdown = self.cfg.alarm_repeat_cycles
        notice = j519.AlarmNotice(alarm, ALARM_TEXT.get(alarm, "")).pack()
        dests = []
        if addr is not None:
            dests.append(addr)
        if self._session is not None and self._session.addr not in dests:
            dests.append(self._session.addr)
        return [(notice, d) for d in dests]

    def _freeze(self) -> None:
        # A controller stop: the robot halts where it is; later checks start from standstill.
        self._history = np.tile(self.joints, (3, 1))
        self._in_motion = False
        if self._session is not None:
            self._session.queue.clear()

    def _do_estop(self) -> None:
        self.estop = True
        self._freeze()

    def _end_session(self) -> None:
        self._freeze()
        self._session = None

    def _limit_reply(self, req: j519.LimitRequest) -> j519.LimitReply:
        table = {j519.KIND_VEL: self.cfg.vel_deg_s, j519.KIND_ACC: self.cfg.acc_deg_s2,
                 j519.KIND_JERK: self.cfg.jerk_deg_s3}.get(req.kind)
        if table is None or not 1 <= req.axis <= len(table):
            value = 0.0  # extended axes 7-9 are absent on this arm
        else:
            value = float(table[req.axis - 1])
        return j519.LimitReply(
            axis=req.axis, kind=req.kind, max_cartesian_speed=self.cfg.max_cartesian_speed,
            interval=int(round(self.cycle_s * 1000)), no_payload=(value,) * 20,
            full_payload=(value * self.cfg.full_payload_derate,) * 20)
