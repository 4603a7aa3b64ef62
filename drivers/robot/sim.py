"""The ``sim`` backend: the J519 driver talking to an in-process :class:`ControllerModel`.

The same client code as ``stream_motion`` runs against the same controller behaviour (limits,
sequence rules, faults, e-stop), without sockets. With ``sim.realtime: false`` (default) the
controller ticks whenever the driver waits for a status, so tests and planning previews run
as fast as the CPU allows; with ``true`` it ticks on the wall clock, ``sim.clock_scale`` times
faster than real time (the driver's timeouts, counted in cycles, scale with it).
"""

from __future__ import annotations

import threading
import time
from collections import deque

from .config import DriverConfig
from .controller_model import ControllerModel
from .limits import RobotLimits
from .stream_motion import J519Driver


class InProcessTransport:
    """A datagram-socket look-alike whose peer is a :class:`ControllerModel`."""

    ADDR = ("in-process", 0)

    def __init__(self, model: ControllerModel, realtime: bool, clock_scale: float):
        self.model = model
        self.realtime = realtime
        self.clock_scale = clock_scale  # controller s per wall s when realtime
        self._inbox: deque[bytes] = deque()
        self._lock = threading.Lock()
        self._timeout: float | None = None
        self._clock = 0.0
        self._next_tick = time.perf_counter()
        self.closed = False

    def _now(self) -> float:
        return time.perf_counter() * self.clock_scale if self.realtime else self._clock

    def _deliver(self, packets) -> None:
        for data, addr in packets:
            if addr == self.ADDR:
                self._inbox.append(data)

    def send(self, data: bytes) -> int:
        with self._lock:
            self._deliver(self.model.receive(data, self.ADDR, self._now()))
        return len(data)

    def settimeout(self, t: float | None) -> None:
        self._timeout = t

    def recv(self, bufsize: int = 2048) -> bytes:
        while True:
            with self._lock:
                if self._inbox:
                    return self._inbox.popleft()
                if not self.model.session_active:
                    if self._timeout == 0:
                        raise BlockingIOError
                    raise TimeoutError
                nap, then_timeout = 0.0, False
                if self.realtime:
                    wait = self._next_tick - time.perf_counter()
                    # A tick that is already due is delivered even to a non-blocking read: a
                    # real socket would hold that status in its buffer. (Otherwise a reader
                    # that was descheduled past its deadline would see "no status" from a
                    # controller that kept ticking; on a scaled clock that window is only
                    # lost_cycles / clock_scale of wall time.)
                    if wait > 0:
                        if self._timeout == 0:
                            raise BlockingIOError
                        then_timeout = self._timeout is not None and wait > self._timeout
                        nap = max(self._timeout, 0.0) if then_timeout else wait
                    else:
                        period = self.model.cycle_s / self.clock_scale  # wall s per tick
                        self._next_tick = max(self._next_tick + period,
                                              time.perf_counter() - period)
                else:
                    if self._timeout == 0:
                        raise BlockingIOError
                    self._clock += self.model.cycle_s
                if nap == 0.0:
                    self._deliver(self.model.tick(self._now()))
                    if self._inbox:
                        return self._inbox.popleft()
                    raise TimeoutError
            # Sleep without the lock: a Stop from another thread (abort) goes out at once.
            time.sleep(nap)
            if then_timeout:
                raise TimeoutError

    def close(self) -> None:
        self.closed = True


class SimDriver(J519Driver):
    """The ``sim`` backend. ``controller`` is the simulated controller (e-stop, alarms...)."""

    backend = "sim"

    def __init__(self, config: DriverConfig, controller: ControllerModel | None = None, *,
                 robot_limits: RobotLimits):
        self.controller = controller or ControllerModel(config.j519_sim, cycle_s=config.cycle_s)
        scale = config.sim.clock_scale if config.sim.realtime else 1.0
        transport = InProcessTransport(self.controller, realtime=config.sim.realtime,
                                       clock_scale=scale)
        super().__init__(config, transport, j23_factor=config.j23_factor,
                         lost_cycles=config.sim.lost_cycles, clock_scale=scale,
                         robot_limits=robot_limits)
