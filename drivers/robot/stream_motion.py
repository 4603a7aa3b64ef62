"""Stream Motion (J519, protocol v1) client: :class:`J519Driver` over an injected transport.

The transport is any connected datagram socket-like object (``send``, ``recv``,
``settimeout``, ``close``): a UDP socket for hardware and the simulator, one end of a
``socket.socketpair(AF_UNIX, SOCK_DGRAM)`` in unit tests, or the in-process controller of the
``sim`` backend.

Session, as implemented::

    connect: [Stop] -> limit request per axis x {vel, acc, jerk} -> Start -> status ... (ready)
    stream:  for every status received, one command; the first carries that status's seq,
             each later one seq + 1; the last has last_data = 1
    settle:  statuses until the target is reached and in_motion is clear
    re-arm:  Stop -> Start (the TP program waits at IBGN start again)

The stream loop reads like Ruckig's cycle loop: wait for the controller's status, check it,
send the next sample. No status for ``lost_cycles`` cycles, an alarm, a dropped SYSRDY
(e-stop) or a dropped ready bit end it with a named error.
"""

from __future__ import annotations

import socket
import threading
import time

import numpy as np

from drivers.robot.types import JointTrajectory

from . import j519
from .base import DriverState, MotionResult, RobotDriver, RobotStatus
from .config import DriverConfig
from .errors import (ControllerFault, ControllerLimitsExceeded, ControllerLost, DriverError,
                     EStopped, InvalidState, MotionTimeout, NonFiniteJoints, ProtocolError,
                     StreamInternalError, alarm_error)
from .limits import JointLimits, RobotLimits
from .validation import validate_trajectory
from .wire import AxisLimits, first_violation, to_float32, urdf_to_wire, wire_to_urdf

S = DriverState


def open_udp(host: str, port: int) -> socket.socket:
    """A UDP socket connected to the controller (replies from other hosts are dropped)."""
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.connect((host, port))
    return s


class J519Driver(RobotDriver):
    """Stream Motion v1 driver.

    Parameters
    ----------
    config : DriverConfig
    transport : socket-like, optional
        Connected datagram transport; ``None``: :meth:`_open_transport` opens one at connect.
    robot_limits : RobotLimits
        Joint limits and the trajectory check every trajectory passes before it streams.
    j23_factor, lost_cycles : float, int
        Backend-specific coupling factor and lost-controller threshold.
    clock_scale : float
        Controller seconds per wall-clock second (``stream_motion.clock_scale``, 1 on hardware).
    """

    backend = "stream_motion"

    def __init__(self, config: DriverConfig, transport=None, *, robot_limits: RobotLimits,
                 j23_factor: float | None = None, lost_cycles: int | None = None,
                 clock_scale: float | None = None):
        super().__init__(config, robot_limits)
        sm = config.stream_motion
        self.sm = sm
        # Controller seconds per wall second: 1 on hardware; a simulated controller may run
        # faster. Every time the driver reasons about (timeouts, intervals, durations) is on the
        # controller's clock, so its logic in cycles is the same at any scale.
        self.clock_scale = sm.clock_scale if clock_scale is None else clock_scale
        if not self.clock_scale > 0:
            raise ValueError(f"clock_scale must be > 0, got {self.clock_scale}")
        self.j23_factor = config.j23_factor if j23_factor is None else j23_factor
        self.lost_cycles = sm.lost_cycles if lost_cycles is None else lost_cycles
        self.cycle_s = config.cycle_s
        self._transport = transport
        self._owns_transport = transport is None
        self._send_lock = threading.Lock()
        self._last_status: j519.Status | None = None
        self._last_status_t = 0.0
        self._alarm: j519.AlarmNotice | None = None
        self._limit_replies: dict[tuple[int, int], j519.LimitReply] = {}
        self.limits: AxisLimits | None = None
        self._stop_evt = threading.Event()
        self._abort_evt = threading.Event()
        self._stream_done = threading.Event()
        self._stream_done.set()
        self._motion_active = False  # from start()/execute() entry until execute() returns
        self._pre_begun = False
        self._gripper_state: str | None = None
        self.final_status: j519.Status | None = None  # last status of the last stream
        g = config.gripper
        self._io_idx = min(g.do_open, g.do_close)
        self._io_mask = (1 << (g.do_open - self._io_idx)) | (1 << (g.do_close - self._io_idx))

    # ---- transport -----------------------------------------------------------------------
    def _now(self) -> float:
        """The controller's clock [s]: the wall clock times :attr:`clock_scale`."""
        return time.perf_counter() * self.clock_scale

    def _open_transport(self):
        return open_udp(self.sm.host, self.sm.port)

    def _send(self, pkt) -> None:
        try:
            self._transport.send(pkt.pack())
        except OSError as e:
            raise ControllerLost(f"send to controller failed: {e}") from e

    def _recv_raw(self, timeout: float) -> bytes | None:
        try:
            self._transport.settimeout(max(timeout, 0.0) / self.clock_scale)
            return self._transport.recv(2048)
        except (TimeoutError, socket.timeout, BlockingIOError, InterruptedError):
            return None
        except ConnectionRefusedError as e:  # ICMP port unreachable: nothing listens
            raise ControllerLost("controller port unreachable (connection refused)") from e

    def _handle(self, data: bytes):
        try:
            pkt = j519.parse_from_robot(data)
        except ValueError as e:
            raise ProtocolError(str(e)) from e
        if isinstance(pkt, j519.Status):
            self._last_status = pkt
            self._last_status_t = self._now()
        elif isinstance(pkt, j519.LimitReply):
            self._limit_replies[(pkt.axis, pkt.kind)] = pkt
        elif isinstance(pkt, j519.AlarmNotice):
            self._alarm = pkt
        return pkt

    def _wait_status(self, timeout: float) -> j519.Status:
        """The next status packet; alarms and limit replies on the way are recorded."""
        deadline = self._now() + timeout
        while True:
            data = self._recv_raw(deadline - self._now())
            if data is None:
                raise ControllerLost(
                    f"no status from the controller for {timeout * 1e3:.0f} ms "
                    f"({timeout / self.cycle_s:.0f} cycles)")
            pkt = self._handle(data)
            if isinstance(pkt, j519.Status):
                return pkt
            if isinstance(pkt, j519.AlarmNotice):
                raise alarm_error(pkt.alarm, pkt.message)

    def _drain(self) -> None:
        while (data := self._recv_raw(0.0)) is not None:
            self._handle(data)

    @property
    def _lost_timeout(self) -> float:
        return self.lost_cycles * self.cycle_s

    # ---- lifecycle -----------------------------------------------------------------------
    def connect(self) -> None:
        self._require("connect", S.DISCONNECTED)
        if self._transport is None:
            self._transport = self._open_transport()
            self._owns_transport = True
        try:
            if self.sm.stop_before_start:
                self._send(j519.Stop(self.sm.version))
            self._drain()
            self.limits = self._read_limits()
            self._start_session()
        except DriverError as e:
            self._close_transport()
            self._state = S.DISCONNECTED
            self.last_error = e
            raise
        self._set_state(S.CONNECTED)
        if self._last_status.ready:
            self._set_state(S.READY)

    def _read_limits(self) -> AxisLimits:
        column = self.sm.limit_column
        values = {k: [] for k in (j519.KIND_VEL, j519.KIND_ACC, j519.KIND_JERK)}
        for axis in range(1, self.sm.axes + 1):
            for kind in values:
                reply = None
                for _ in range(self.sm.limit_retries):
                    self._send(j519.LimitRequest(axis, kind, self.sm.version))
                    deadline = self._now() + self.sm.limit_timeout_s
                    while (axis, kind) not in self._limit_replies:
                        data = self._recv_raw(deadline - self._now())
                        if data is None:
                            break
                        pkt = self._handle(data)
                        if isinstance(pkt, j519.AlarmNotice):
                            raise alarm_error(pkt.alarm, pkt.message)
                    reply = self._limit_replies.get((axis, kind))
                    if reply is not None:
                        break
                if reply is None:
                    raise ControllerLost(f"no limit reply for axis {axis} kind {kind}")
                # The table is indexed by speed and payload; the smallest entry is safe everywhere.
                v = min(getattr(reply, column))
                if not v > 0:
                    raise ProtocolError(f"controller limit for axis {axis} kind {kind} is {v}")
                values[kind].append(v)
        return AxisLimits.make(values[j519.KIND_VEL], values[j519.KIND_ACC],
                               values[j519.KIND_JERK])

    def _start_session(self) -> None:
        self._alarm = None
        self._send(j519.Start(self.sm.version))
        st = self._wait_status(max(self.sm.connect_timeout_s, self._lost_timeout))
        deadline = self._now() + self.config.ready_timeout_s
        while not st.ready and st.sysrdy and self._now() < deadline:
            st = self._wait_status(self._lost_timeout)

    def _rearm(self) -> None:
        with self._send_lock:
            self._send(j519.Stop(self.sm.version))
        self._drain()
        self._start_session()

    def disconnect(self) -> None:
        if self._state == S.DISCONNECTED:
            return
        if self._state == S.STREAMING:
            self.abort()
        try:
            with self._send_lock:
                self._send(j519.Stop(self.sm.version))
        except DriverError:
            pass
        self._close_transport()
        self._state = S.DISCONNECTED

    def _close_transport(self) -> None:
        if self._transport is not None and self._owns_transport:
            try:
                self._transport.close()
            except OSError:
                pass
            self._transport = None

    def reset(self) -> None:
        self._require("reset", S.CONNECTED, S.READY, S.STOPPED, S.FAULTED)
        try:
            self._rearm()
        except DriverError as e:
            raise self._fail(e)
        self.last_error = None
        self._state = S.READY if self._last_status.ready else S.CONNECTED

    # ---- state ---------------------------------------------------------------------------
    def _fresh_status(self) -> j519.Status:
        if self._state == S.STREAMING:
            return self._last_status
        self._drain()
        if self._now() - self._last_status_t > self._lost_timeout:
            try:
                self._wait_status(self._lost_timeout)
            except ControllerLost as e:
                raise self._fail(e)
        return self._last_status

    def read_joints(self) -> np.ndarray:
        self._require("read_joints", S.CONNECTED, S.READY, S.STREAMING, S.STOPPED, S.FAULTED)
        st = self._fresh_status()
        return wire_to_urdf(np.array(st.joints[:6]), self.j23_factor)

    def wire_joints(self) -> np.ndarray:
        """Current joints as on the wire, shape (6,) [deg] FANUC convention."""
        self._require("wire_joints", S.CONNECTED, S.READY, S.STREAMING, S.STOPPED, S.FAULTED)
        return np.array(self._fresh_status().joints[:6], dtype=float)

    def status(self) -> RobotStatus:
        st = self._last_status
        if self._state != S.DISCONNECTED and self._state != S.STREAMING:
            try:
                st = self._fresh_status()
            except DriverError:
                st = self._last_status
        err = self.last_error
        joints = None if st is None else wire_to_urdf(np.array(st.joints[:6]), self.j23_factor)
        return RobotStatus(
            state=self._state, ready=bool(st and st.ready and self._state in (S.READY, S.STOPPED)),
            in_motion=bool(st and st.in_motion), estop=bool(st and not st.sysrdy),
            error_code=err.code if err else None, error_message=err.message if err else None,
            alarm=self._alarm.alarm if self._alarm else None, joints=joints,
            gripper=self._gripper_state)

    # ---- motion --------------------------------------------------------------------------
    def _check_status(self, st: j519.Status, started: bool) -> None:
        if self._alarm is not None:
            raise alarm_error(self._alarm.alarm, self._alarm.message)
        if not st.sysrdy:
            raise EStopped("controller e-stopped (SYSRDY dropped)")
        if started and not st.ready:
            raise ControllerFault("controller dropped the ready bit without an alarm notice")

    def _ensure_ready(self) -> j519.Status:
        st = self._fresh_status()
        if not st.ready:
            self._rearm()
            st = self._last_status
        if self._alarm is not None:
            raise alarm_error(self._alarm.alarm, self._alarm.message)
        if not st.sysrdy:
            raise EStopped("controller e-stopped (SYSRDY low)")
        if not st.ready:
            raise ControllerFault("controller not ready for commands (TP program not at IBGN)")
        return st

    def planner_limits(self) -> JointLimits:
        """The joint limits the trajectory check enforces (URDF, not speed-scaled)."""
        return self.robot_limits.joints

    def wire_commands(self, traj: JointTrajectory) -> np.ndarray:
        """The command positions (M, 6) [deg, float32-rounded] that stream ``traj``: samples
        1..N-1 (sample 0 is the current state), or sample 0 alone for a 1-sample plan."""
        wire = to_float32(urdf_to_wire(traj.positions, self.j23_factor))
        if not np.all(np.isfinite(wire)):
            raise NonFiniteJoints("trajectory positions not finite on the wire")
        return wire[1:] if len(wire) > 1 else wire[:1]

    def wire_violation(self, traj: JointTrajectory):
        """First per-cycle violation of the controller limits on the wire, or None.

        The robot is taken at rest at the last reported position, exactly as the controller
        checks it; the J2/J3 coupling can push FANUC J3 over its limit even when every URDF
        joint is within the planner's limits."""
        history = np.tile(np.array(self._last_status.joints[:6], dtype=float), (3, 1))
        return first_violation(history, self.wire_commands(traj), self.cycle_s, self.limits,
                               self.config.limit_rel_tol)

    def _begin_motion(self) -> None:
        self._stop_evt.clear()
        self._abort_evt.clear()
        self._stream_done.clear()
        self._motion_active = True

    def _end_motion(self) -> None:
        self._motion_active = False
        self._pre_begun = False
        self._stream_done.set()

    def start(self, traj: JointTrajectory):
        self._require("start", S.READY, S.STOPPED)
        if self._motion_active:
            raise InvalidState("start not allowed while a motion is running")
        # Begin here, not in the thread: an abort() right after start() must not be lost.
        self._begin_motion()
        self._pre_begun = True
        return super().start(traj)

    def execute(self, traj: JointTrajectory) -> MotionResult:
        if not self._pre_begun:
            self._require("execute", S.READY, S.STOPPED, S.CONNECTED)
            if self._motion_active:
                raise InvalidState("execute not allowed while a motion is running")
            self._begin_motion()
        self._pre_begun = False
        try:
            return self._execute(traj)
        finally:
            self._end_motion()

    def _execute(self, traj: JointTrajectory) -> MotionResult:
        self._require("execute", S.READY, S.STOPPED, S.CONNECTED)
        q_now = self.read_joints()
        validate_trajectory(traj, q_now, self.cycle_s, self.config.start_tolerance_rad,
                            self.robot_limits)
        cmds = self.wire_commands(traj)
        v = self.wire_violation(traj)
        if v is not None:
            raise ControllerLimitsExceeded(f"trajectory would exceed the controller limits: "
                                           f"{v.describe()}", alarm_expected=v.alarm,
                                           axis=v.axis + 1, kind=v.kind, index=v.index)
        offset = 1 if len(traj.positions) > 1 else 0
        events = {max(e.index - offset, 0): e.action for e in traj.gripper_events}
        vel = urdf_to_wire(traj.velocities, self.j23_factor)
        acc = urdf_to_wire(traj.accelerations, self.j23_factor)
        return self._stream(cmds, events, vel[offset:], acc[offset:])

    def _io_fields(self, action: str) -> dict:
        g = self.config.gripper
        on = g.do_open if action == "open" else g.do_close
        return dict(wr_io_type=g.wr_io_type, wr_io_idx=self._io_idx, wr_io_mask=self._io_mask,
                    wr_io_val=1 << (on - self._io_idx))

    def _stream(self, cmds: np.ndarray, events: dict[int, str], vel=None, acc=None
                ) -> MotionResult:
        """Stream wire positions ``cmds`` (M, 6) [deg], then settle and re-arm."""
        if self._abort_evt.is_set() or self._stop_evt.is_set():  # cancelled before streaming
            return MotionResult(outcome="aborted" if self._abort_evt.is_set() else "stopped",
                                commands_sent=0, duration_s=0.0,
                                final_joints=wire_to_urdf(np.array(self._last_status.joints[:6]),
                                                          self.j23_factor))
        try:
            self._ensure_ready()
        except DriverError as e:
            raise self._fail(e)
        with self._send_lock:
            self._set_state(S.STREAMING)
        arrivals: list[float] = []
        prev_seq = None
        missing = 0
        seq = None
        k = 0
        n = len(cmds)
        outcome = "completed"
        t_first = None
        # Everything from here to the re-arm runs in `streaming`: whatever goes wrong (a driver
        # error, or a bug such as an index error in a sampler) sends Stop and ends in `faulted`
        # with a named error; the controller never keeps a session the driver has left.
        try:
            g = self.config.gripper
            rd = dict(rd_io_type=g.wr_io_type, rd_io_idx=self._io_idx, rd_io_mask=self._io_mask)
            self._drain()
            while True:
                try:
                    st = self._wait_status(self._lost_timeout)
                except ControllerLost:
                    if self._abort_evt.is_set():
                        outcome = "aborted"
                        break
                    raise
                arrivals.append(self._last_status_t)
                if prev_seq is not None and st.seq != (prev_seq + 1) & 0xFFFFFFFF:
                    missing += (st.seq - prev_seq - 1) & 0xFFFFFFFF
                prev_seq = st.seq
                if self._abort_evt.is_set():
                    outcome = "aborted"
                    break
                self._check_status(st, started=seq is not None)
                if self._stop_evt.is_set() and outcome != "stopped":
                    outcome = "stopped"
                    if k == 0:
                        # Nothing sent yet: the arm is at rest where it was, nothing to brake.
                        break
                    cmds = np.vstack([cmds[:k], self._decel(cmds[:k], k, vel, acc)])
                    n = len(cmds)
                    if k == n:  # already at rest on the last command sent
                        break
                seq = st.seq if seq is None else (seq + 1) & 0xFFFFFFFF
                io = self._io_fields(events[k]) if k in events else {}
                pkt = j519.Command(seq=seq, positions=tuple(cmds[k]), last_data=k == n - 1,
                                   version=self.sm.version, **rd, **io)
                with self._send_lock:
                    if self._abort_evt.is_set():
                        outcome = "aborted"
                        break
                    self._send(pkt)
                if t_first is None:
                    t_first = self._now()
                if k in events:
                    self._gripper_state = "open" if events[k] == "open" else "closed"
                k += 1
                if k == n:
                    break
            if outcome != "aborted" and k > 0:
                self._settle(cmds[k - 1], arrivals)
            self.final_status = self._last_status
            self._rearm()
        except BaseException as e:
            self._send_stop_quietly()
            if isinstance(e, DriverError):
                raise self._fail(e)
            if isinstance(e, Exception):
                raise self._fail(StreamInternalError(
                    f"stream loop failed at command {k}: {type(e).__name__}: {e}",
                    exception=type(e).__name__, index=k)) from e
            # KeyboardInterrupt / SystemExit: Stop is sent, the driver faults, the signal goes on.
            self._fail(StreamInternalError(f"stream interrupted by {type(e).__name__}",
                                           exception=type(e).__name__, index=k))
            raise
        self._set_state(S.READY if outcome == "completed" else S.STOPPED)
        d = np.diff(np.asarray(arrivals))
        return MotionResult(
            outcome=outcome, commands_sent=k,
            duration_s=(self._now() - t_first) if t_first else 0.0,
            final_joints=wire_to_urdf(np.array(self._last_status.joints[:6]), self.j23_factor),
            status_intervals_s=d, late_statuses=int(np.sum(d > 1.5 * self.cycle_s)),
            missing_statuses=missing)

    def _send_stop_quietly(self) -> None:
        """Send Stop; a failing link is already the fault being reported."""
        try:
            with self._send_lock:
                self._send(j519.Stop(self.sm.version))
        except Exception:
            pass

    def _settle(self, target: np.ndarray, arrivals: list[float]) -> None:
        """Wait until the controller reports ``target`` [deg] and standstill."""
        tol = self.config.standstill_tolerance_deg
        need = self.config.standstill_cycles
        deadline = self._now() + self.config.settle_timeout_s
        still = 0
        while still < need:
            if self._now() > deadline:
                raise MotionTimeout("controller did not report the target at standstill in "
                                    f"{self.config.settle_timeout_s} s")
            st = self._wait_status(self._lost_timeout)
            arrivals.append(self._last_status_t)
            if self._alarm is not None:
                raise alarm_error(self._alarm.alarm, self._alarm.message)
            if not st.sysrdy:
                raise EStopped("controller e-stopped while settling")
            at = np.max(np.abs(np.array(st.joints[:6]) - target)) <= tol
            still = still + 1 if at and not st.in_motion else 0

    def _decel(self, sent: np.ndarray, k: int, vel, acc) -> np.ndarray:
        """Wire positions [deg] that bring the robot from command ``k - 1`` to rest within the
        controller limits (Ruckig, velocity interface, target velocity 0)."""
        from ruckig import ControlInterface, InputParameter, OutputParameter, Result, Ruckig

        if k == 0:
            return np.zeros((0, 6))
        p0 = sent[-1]
        if vel is not None and k - 1 < len(vel):
            v0, a0 = vel[k - 1], acc[k - 1]
        else:
            v0 = (sent[-1] - sent[-2]) / self.cycle_s if k >= 2 else np.zeros(6)
            a0 = np.zeros(6)
        lim = self.limits.scaled(self.config.plan_margin)
        otg = Ruckig(6, self.cycle_s)
        inp, out = InputParameter(6), OutputParameter(6)
        inp.control_interface = ControlInterface.Velocity
        inp.current_position = list(p0)
        inp.current_velocity = list(v0)
        inp.current_acceleration = list(a0)
        inp.target_velocity = [0.0] * 6
        inp.target_acceleration = [0.0] * 6
        inp.max_velocity = list(lim.vel)
        inp.max_acceleration = list(lim.acc)
        inp.max_jerk = list(lim.jerk)
        samples = []
        while True:
            res = otg.update(inp, out)
            if res not in (Result.Working, Result.Finished):
                raise ControllerLimitsExceeded(f"controlled stop could not be planned: {res}")
            samples.append(list(out.new_position))
            if res == Result.Finished:
                break
            out.pass_to_input(inp)
        return to_float32(np.array(samples))

    def stop(self, timeout: float | None = 5.0) -> None:
        """Controlled stop of a running stream; waits (up to ``timeout`` s) for standstill."""
        if not self._motion_active:
            return
        self._stop_evt.set()
        self._stream_done.wait(timeout)

    def abort(self, timeout: float | None = 2.0) -> None:
        """Stop at once: no command after this call; Stop is sent now."""
        if not self._motion_active:
            return
        with self._send_lock:
            # One Stop packet per motion: a second Stop during the same stream makes the
            # controller stop answering, so a repeated abort only waits for the end.
            first = not self._abort_evt.is_set()
            self._abort_evt.set()
            if first and self._state == S.STREAMING:  # else the motion ends before its first command
                try:
                    self._send(j519.Stop(self.sm.version))
                except DriverError:
                    pass
        self._stream_done.wait(timeout)

    def set_gripper(self, action: str) -> None:
        if action not in ("open", "close"):
            raise ValueError(f"gripper action must be 'open' or 'close', got {action!r}")
        self._require("set_gripper", S.READY, S.STOPPED, S.CONNECTED)
        if self._state == S.STREAMING:
            raise InvalidState("set_gripper not allowed in state streaming (use gripper_events)")
        if self._motion_active:
            raise InvalidState("set_gripper not allowed while a motion is running")
        here = np.array(self._fresh_status().joints[:6], dtype=float)
        cmds = np.tile(here, (max(self.config.gripper.hold_cycles, 1), 1))
        self._begin_motion()
        try:
            self._stream(cmds, {0: action})
        finally:
            self._end_motion()
        # Verify through the DO bits the controller echoes in the status (rd_io fields).
        st = self.final_status
        g = self.config.gripper
        on = g.do_open if action == "open" else g.do_close
        if st.rd_io_mask and not (st.rd_io_val >> (on - self._io_idx)) & 1:
            raise ProtocolError(f"DO[{on}] not set after gripper {action}")

