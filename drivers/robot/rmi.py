"""RMI (R912) client: program-level commands over TCP with JSON messages ending in "\\r\\n".

Connection (``fanuc.md`` §2)::

    TCP host:16001  -> {"Communication": "FRC_Connect"}
                    <- {"Communication": "FRC_Connect", "ErrorID": 0, "PortNumber": 16002, ...}
    TCP host:16002  -> FRC_GetStatus, [FRC_Abort if RMI_MOVE runs], FRC_Initialize, ...
                    -> {"Communication": "FRC_Disconnect"} at the end

Replies echo the request's ``Communication``/``Command``/``Instruction`` key; a non-zero
``ErrorID`` becomes a named error (:func:`drivers.robot.errors.rmi_error`). The robot may push
``FRC_Terminate`` (idle timeout) or ``FRC_SystemFault`` at any time.

RMI has no cycle-synchronous streaming, so :meth:`RmiDriver.execute` raises ``NotSupported``;
joint state, gripper DOs, abort/reset and status work.
"""

from __future__ import annotations

import json
import socket
import time

import numpy as np

from drivers.robot.types import JointTrajectory

from .base import DriverState, MotionResult, RobotDriver, RobotStatus
from .config import DriverConfig
from .errors import (ControllerLost, DriverError, NotConnected, NotSupported, ProtocolError,
                     RmiError, rmi_error)
from .limits import RobotLimits
from .wire import wire_to_urdf

S = DriverState


def _dial(host: str, port: int, timeout: float) -> socket.socket:
    try:
        return socket.create_connection((host, port), timeout=timeout)
    except OSError as e:
        raise ControllerLost(f"cannot reach RMI at {host}:{port}: {e}") from e


class RmiConnection:
    """One RMI TCP connection: send a JSON message, read the reply that echoes its key."""

    def __init__(self, sock: socket.socket, timeout: float):
        self.sock = sock
        self.timeout = timeout
        self._buf = b""
        self.pushed: list[dict] = []  # unsolicited messages (FRC_SystemFault, FRC_Terminate)

    def send(self, msg: dict) -> None:
        try:
            self.sock.sendall(json.dumps(msg).encode() + b"\r\n")
        except OSError as e:
            raise ControllerLost(f"RMI send failed: {e}") from e

    def _read_message(self, deadline: float) -> dict:
        while b"\r\n" not in self._buf:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise ControllerLost(f"no RMI reply within {self.timeout} s")
            self.sock.settimeout(remaining)
            try:
                chunk = self.sock.recv(65536)
            except socket.timeout:
                continue
            except OSError as e:
                raise ControllerLost(f"RMI receive failed: {e}") from e
            if not chunk:
                raise ControllerLost("RMI connection closed by the controller")
            self._buf += chunk
        line, self._buf = self._buf.split(b"\r\n", 1)
        try:
            msg = json.loads(line)
        except json.JSONDecodeError as e:
            raise ProtocolError(f"RMI message is not JSON: {line[:80]!r}") from e
        if not isinstance(msg, dict):
            raise ProtocolError(f"RMI message is not an object: {line[:80]!r}")
        return msg

    def request(self, msg: dict, check: bool = True) -> dict:
        """Send ``msg`` and return its reply; ErrorID != 0 raises when ``check``."""
        key = next(k for k in ("Communication", "Command", "Instruction") if k in msg)
        self.send(msg)
        deadline = time.monotonic() + self.timeout
        while True:
            reply = self._read_message(deadline)
            if reply.get(key) == msg[key]:
                break
            self.pushed.append(reply)
            comm = reply.get("Communication")
            if comm == "FRC_Terminate":
                raise ControllerLost("controller ended the RMI session (FRC_Terminate)")
            if comm == "FRC_SystemFault":
                raise RmiError("controller system fault (FRC_SystemFault)",
                               sequence_id=reply.get("SequenceID"))
        err = int(reply.get("ErrorID", 0))
        if check and err != 0:
            raise rmi_error(err, msg[key])
        return reply

    def close(self) -> None:
        try:
            self.sock.close()
        except OSError:
            pass


class RmiDriver(RobotDriver):
    """The ``rmi`` backend.

    Parameters
    ----------
    config : DriverConfig
    transport : callable, optional
        ``dial(host, port) -> connected socket``; default ``socket.create_connection``. Tests
        can hand their own (both connections go through it).
    robot_limits : RobotLimits
        The robot's joint limits (see :class:`~drivers.robot.base.RobotDriver`).
    """

    backend = "rmi"

    def __init__(self, config: DriverConfig, transport=None, *, robot_limits: RobotLimits):
        super().__init__(config, robot_limits)
        self.rc = config.rmi
        self.j23_factor = config.j23_factor
        self._dial = transport or (lambda h, p: _dial(h, p, self.rc.timeout_s))
        self.conn: RmiConnection | None = None
        self.version: tuple[int, int] | None = None
        self.data_port: int | None = None
        self._last_status: dict = {}
        self._gripper_state: str | None = None

    def connect(self) -> None:
        self._require("connect", S.DISCONNECTED)
        first = RmiConnection(self._dial(self.rc.host, self.rc.port), self.rc.timeout_s)
        try:
            reply = first.request({"Communication": "FRC_Connect"})
        finally:
            first.close()
        try:
            self.data_port = int(reply["PortNumber"])
            self.version = (int(reply.get("MajorVersion", 0)), int(reply.get("MinorVersion", 0)))
        except (KeyError, TypeError, ValueError) as e:
            raise ProtocolError(f"FRC_Connect reply without PortNumber: {reply}") from e
        self.conn = RmiConnection(self._dial(self.rc.host, self.data_port), self.rc.timeout_s)
        self._set_state(S.CONNECTED)
        try:
            st = self.get_status()
            if int(st.get("RMIMotionStatus", 0)) != 0:
                self.conn.request({"Command": "FRC_Abort"})
            self.conn.request({"Command": "FRC_Initialize", "GroupMask": self.rc.group_mask})
        except DriverError as e:
            raise self._fail(e)
        self._set_state(S.READY)

    def disconnect(self) -> None:
        if self.conn is None:
            self._state = S.DISCONNECTED
            return
        try:
            self.conn.request({"Communication": "FRC_Disconnect"}, check=False)
        except DriverError:
            pass
        self.conn.close()
        self.conn = None
        self._state = S.DISCONNECTED

    def _call(self, msg: dict, check: bool = True) -> dict:
        if self.conn is None:
            raise self._not_connected(msg)
        try:
            return self.conn.request(msg, check)
        except (ControllerLost, ProtocolError) as e:
            raise self._fail(e)

    def _not_connected(self, msg):
        what = msg.get("Command") or msg.get("Communication")
        return NotConnected(f"{what}: not connected (call connect() first)")

    def get_status(self) -> dict:
        """The raw FRC_GetStatus reply (ServoReady, TPMode, RMIMotionStatus, ...)."""
        self._last_status = self._call({"Command": "FRC_GetStatus"})
        return self._last_status

    def reset(self) -> None:
        self._require("reset", S.CONNECTED, S.READY, S.STOPPED, S.FAULTED)
        self._call({"Command": "FRC_Reset"})
        self._call({"Command": "FRC_Initialize", "GroupMask": self.rc.group_mask})
        self.last_error = None
        self._state = S.READY

    def read_joints(self) -> np.ndarray:
        self._require("read_joints", S.CONNECTED, S.READY, S.STOPPED, S.FAULTED)
        reply = self._call({"Command": "FRC_ReadJointAngles", "Group": 1})
        try:
            ja = reply["JointAngle"]
            deg = np.array([float(ja[f"J{i}"]) for i in range(1, 7)])
        except (KeyError, TypeError, ValueError) as e:
            raise ProtocolError(f"FRC_ReadJointAngles reply without JointAngle: {reply}") from e
        return wire_to_urdf(deg, self.j23_factor)

    def execute(self, traj: JointTrajectory) -> MotionResult:
        raise NotSupported("the rmi backend does not stream trajectories; use stream_motion "
                           "(RMI is for program-level commands)")

    def stop(self) -> None:
        """RMI has no stream to decelerate; pauses any running RMI program (FRC_Pause)."""
        if self.conn is not None:
            self._call({"Command": "FRC_Pause"}, check=False)

    def abort(self) -> None:
        """FRC_Abort: abort the RMI_MOVE program at once."""
        self._call({"Command": "FRC_Abort"})
        self._state = S.STOPPED

    def set_gripper(self, action: str) -> None:
        if action not in ("open", "close"):
            raise ValueError(f"gripper action must be 'open' or 'close', got {action!r}")
        self._require("set_gripper", S.READY, S.STOPPED, S.CONNECTED)
        g = self.config.gripper
        on, off = (g.do_open, g.do_close) if action == "open" else (g.do_close, g.do_open)
        # Release first so the valve never sees both coils energised.
        self._call({"Command": "FRC_WriteDOUT", "PortNumber": off, "PortValue": "OFF"})
        self._call({"Command": "FRC_WriteDOUT", "PortNumber": on, "PortValue": "ON"})
        self._gripper_state = "open" if action == "open" else "closed"

    def status(self) -> RobotStatus:
        joints = None
        st = self._last_status
        if self.conn is not None:
            try:
                st = self.get_status()
                joints = self.read_joints()
            except DriverError:
                pass
        err = self.last_error
        servo = int(st.get("ServoReady", 0)) == 1 if st else False
        return RobotStatus(
            state=self._state, ready=servo and self._state == S.READY,
            in_motion=int(st.get("RMIMotionStatus", 0)) != 0 if st else False,
            estop=bool(st) and not servo, error_code=err.code if err else None,
            error_message=err.message if err else None, joints=joints,
            gripper=self._gripper_state)
