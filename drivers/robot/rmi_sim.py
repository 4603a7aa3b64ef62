"""RMI (R912) controller simulator over TCP: ``cell sim-rmi --port P``.

The listening port answers ``FRC_Connect`` with the port of a second listener (``data_port``,
0 = free port) where the session runs; one session at a time. Supported: FRC_Connect,
FRC_Disconnect, FRC_Initialize, FRC_Abort, FRC_Pause, FRC_Continue, FRC_Reset, FRC_GetStatus,
FRC_ReadJointAngles, FRC_WriteDOUT, FRC_ReadDOUT (simulator convenience), FRC_ReadError.

ErrorIDs: 0 ok; 7015 Initialize while RMI_MOVE selected (``select_rmi_move()``); the
simulator's own codes, not FANUC's (whose numbers for these cases are not in our references):
9000001 not ready (alarm/e-stop active, or not initialized), 9000002 unknown command,
9000003 another session is connected.
"""

from __future__ import annotations

import json
import socket
import threading

import numpy as np

from .config import DriverConfig, RmiSimConfig

ERR_NOT_READY = 9000001
ERR_UNKNOWN = 9000002
ERR_BUSY = 9000003
ERR_RMI_MOVE_SELECTED = 7015


class RmiSimulator:
    """TCP RMI simulator; ``port=0`` picks a free port (see :attr:`address`).

    ``initial_deg`` (6,) are the joints [deg] it starts at (``cell sim-rmi``: ``driver.yaml``
    ``j519_sim.initial_deg``).
    """

    def __init__(self, cfg: RmiSimConfig, host: str | None = None,
                 port: int | None = None, *, initial_deg):
        self.cfg = cfg
        self.host = host or self.cfg.host
        self.port = self.cfg.port if port is None else port
        self.joints_deg = np.zeros(9)
        self.joints_deg[:6] = initial_deg
        self.do_bits: dict[int, bool] = {}
        self.alarm: str | None = None
        self.estop = False
        self.initialized = False
        self.rmi_move_selected = False
        self.next_sequence_id = 1
        self.override = 100
        self.requests: list[dict] = []
        self._lock = threading.Lock()
        self._session = False
        self._listen: socket.socket | None = None
        self._data: socket.socket | None = None
        self._threads: list[threading.Thread] = []
        self._running = threading.Event()

    # ---- test API ------------------------------------------------------------------------
    def raise_alarm(self, alarm: str = "SRVO-001") -> None:
        with self._lock:
            self.alarm = alarm
            self.initialized = False

    def select_rmi_move(self, selected: bool = True) -> None:
        self.rmi_move_selected = selected

    # ---- lifecycle -----------------------------------------------------------------------
    @property
    def address(self) -> tuple[str, int]:
        return self._listen.getsockname()[:2]

    def bind(self) -> tuple[str, int]:
        self._listen = socket.create_server((self.host, self.port))
        self._data = socket.create_server((self.host, self.cfg.data_port))
        return self.address

    def start(self) -> "RmiSimulator":
        if self._listen is None:
            self.bind()
        self._running.set()
        for target, sock in ((self._serve_connect, self._listen), (self._serve_data, self._data)):
            t = threading.Thread(target=self._accept_loop, args=(sock, target), daemon=True)
            t.start()
            self._threads.append(t)
        return self

    def serve_forever(self) -> None:
        self.start()
        try:
            while self._running.is_set():
                self._running.wait(0.5)
                for t in self._threads:
                    t.join(0.01)
        finally:
            self.close()

    def close(self) -> None:
        self._running.clear()
        for s in (self._listen, self._data):
            if s is not None:
                try:
                    s.close()
                except OSError:
                    pass

    def __enter__(self) -> "RmiSimulator":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    # ---- serving -------------------------------------------------------------------------
    def _accept_loop(self, sock: socket.socket, handler) -> None:
        sock.settimeout(0.2)
        while self._running.is_set():
            try:
                conn, _ = sock.accept()
            except socket.timeout:
                continue
            except OSError:
                return
            threading.Thread(target=self._client, args=(conn, handler), daemon=True).start()

    def _client(self, conn: socket.socket, handler) -> None:
        buf = b""
        with conn:
            conn.settimeout(0.2)
            while self._running.is_set():
                try:
                    chunk = conn.recv(65536)
                except socket.timeout:
                    continue
                except OSError:
                    break
                if not chunk:
                    break
                buf += chunk
                while b"\r\n" in buf:
                    line, buf = buf.split(b"\r\n", 1)
                    try:
                        msg = json.loads(line)
                    except json.JSONDecodeError:
                        msg = {"Command": "?"}
                    self.requests.append(msg)
                    reply, close = handler(msg)
                    if reply is not None:
                        conn.sendall(json.dumps(reply).encode() + b"\r\n")
                    if close:
                        return
        if handler == self._serve_data:
            with self._lock:
                self._session = False
                self.initialized = False

    def _serve_connect(self, msg: dict):
        if msg.get("Communication") in ("FRC_Connect", "FRC_Connect_STMO"):
            with self._lock:
                busy = self._session
                if not busy:
                    self._session = True
            reply = {"Communication": msg["Communication"],
                     "ErrorID": ERR_BUSY if busy else 0,
                     "PortNumber": self._data.getsockname()[1],
                     "MajorVersion": self.cfg.major_version,
                     "MinorVersion": self.cfg.minor_version}
            return reply, True
        return {"Communication": msg.get("Communication", "?"), "ErrorID": ERR_UNKNOWN}, False

    def _serve_data(self, msg: dict):
        if "Communication" in msg:
            if msg["Communication"] == "FRC_Disconnect":
                with self._lock:
                    self._session = False
                    self.initialized = False
                return {"Communication": "FRC_Disconnect", "ErrorID": 0}, True
            return {"Communication": msg["Communication"], "ErrorID": ERR_UNKNOWN}, False
        cmd = msg.get("Command")
        with self._lock:
            return self._command(cmd, msg), False

    def _command(self, cmd, msg: dict) -> dict:
        r = {"Command": cmd, "ErrorID": 0}
        ready = self.alarm is None and not self.estop
        if cmd == "FRC_Initialize":
            if self.rmi_move_selected:
                r["ErrorID"] = ERR_RMI_MOVE_SELECTED
            elif not ready:
                r["ErrorID"] = ERR_NOT_READY
            else:
                self.initialized = True
                r["GroupMask"] = msg.get("GroupMask", 1)
        elif cmd == "FRC_Abort":
            if not self.initialized:
                r["ErrorID"] = ERR_NOT_READY
            self.initialized = False
        elif cmd in ("FRC_Pause", "FRC_Continue"):
            if not self.initialized:
                r["ErrorID"] = ERR_NOT_READY
        elif cmd == "FRC_Reset":
            self.alarm = None
        elif cmd == "FRC_GetStatus":
            r.update(ServoReady=int(ready), TPMode=1, RMIMotionStatus=int(self.initialized),
                     ProgramStatus=int(self.initialized), SingleStepMode=0, NumberUTool=1,
                     NextSequenceID=self.next_sequence_id, NumberUFrame=0,
                     Override=self.override)
        elif cmd == "FRC_ReadJointAngles":
            r["TimeTag"] = 0
            r["JointAngle"] = {f"J{i + 1}": float(v) for i, v in enumerate(self.joints_deg)}
        elif cmd == "FRC_WriteDOUT":
            value = msg.get("PortValue")
            port = msg.get("PortNumber")
            if not isinstance(port, int) or value not in ("ON", "OFF", 0, 1):
                r["ErrorID"] = ERR_UNKNOWN
            else:
                self.do_bits[port] = value in ("ON", 1)
        elif cmd == "FRC_ReadDOUT":
            r["PortNumber"] = msg.get("PortNumber")
            r["PortValue"] = "ON" if self.do_bits.get(msg.get("PortNumber")) else "OFF"
        elif cmd == "FRC_ReadError":
            r["ErrorData"] = self.alarm or ""
        else:
            r["ErrorID"] = ERR_UNKNOWN
        return r


def add_arguments(p) -> None:
    p.add_argument("--host", default=None, help="bind address (default: config rmi_sim.host)")
    p.add_argument("--port", type=int, default=None, help="TCP port (default: config, 16001)")
    p.add_argument("--config", default=None,
                   help="driver config file (default: the caller's, files.driver of config/cell.yaml for `cell`)")


def run(args, config: DriverConfig) -> int:
    """``cell sim-rmi``: serve ``config.rmi_sim`` (``config`` is ``args.config`` loaded)."""
    cfg = config
    sim = RmiSimulator(cfg.rmi_sim, host=args.host, port=args.port,
                       initial_deg=cfg.j519_sim.initial_deg)
    host, port = sim.bind()
    print(f"rmi simulator listening on tcp://{host}:{port} (session port "
          f"{sim._data.getsockname()[1]})", flush=True)
    try:
        sim.serve_forever()
    except KeyboardInterrupt:
        pass
    return 0
