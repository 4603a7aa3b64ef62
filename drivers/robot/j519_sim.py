"""J519 controller simulator: a UDP server around :class:`ControllerModel`.

Run ``cell sim-controller --port P`` (``--host``, ``--cycle-ms``), or in-process::

    with J519Simulator(cfg.j519_sim, port=0) as sim:   # port 0: a free port
        host, port = sim.address
        ...
        sim.trigger_estop()

After a Start it sends a status packet every cycle, timed by :class:`~drivers.robot.timing.
Ticker` (sleep until the deadline minus ``spin_s``, then spin); packets arriving while it sleeps
are handled at once, so the command log carries accurate receive times.
"""

from __future__ import annotations

import dataclasses
import socket
import threading
import time

from . import j519
from .config import DriverConfig, J519SimConfig
from .controller_model import ControllerModel
from .timing import Ticker, interval_stats, set_realtime_priority


class J519Simulator:
    """UDP J519 controller simulator. ``port=0`` binds a free port (see :attr:`address`)."""

    def __init__(self, cfg: J519SimConfig, host: str | None = None,
                 port: int | None = None, cycle_ms: float | None = None, sock=None,
                 clock_scale: float | None = None):
        changes = {k: v for k, v in (("host", host), ("port", port), ("cycle_ms", cycle_ms),
                                     ("clock_scale", clock_scale)) if v is not None}
        self.cfg = dataclasses.replace(cfg, **changes)
        if not self.cfg.clock_scale > 0:
            raise ValueError(f"clock_scale must be > 0, got {self.cfg.clock_scale}")
        self.model = ControllerModel(self.cfg)
        # The controller's cycle on its own clock stays cycle_ms; in wall time it is shorter
        # by clock_scale (faster-than-real-time soak runs); the model sees controller time.
        self.ticker = Ticker(self.cfg.cycle_ms / 1000.0 / self.cfg.clock_scale, self.cfg.spin_s)
        # An injected socket (e.g. one end of a socketpair) is used as is.
        self._sock: socket.socket | None = sock
        if sock is not None:
            sock.setblocking(False)
        self._thread: threading.Thread | None = None
        self._running = threading.Event()
        self.send_errors = 0
        self.silent = False  # test API: keep running but send nothing (a hung controller)
        # test API: drop this fraction of status packets (seeded, see lose_statuses)
        self.status_loss = 0.0
        self.statuses_dropped = 0
        self._loss_rng = None

    # ---- lifecycle -----------------------------------------------------------------------
    def bind(self) -> tuple[str, int]:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind((self.cfg.host, self.cfg.port))
        s.setblocking(False)
        self._sock = s
        return self.address

    @property
    def address(self) -> tuple[str, int]:
        if self._sock is None:
            raise RuntimeError("simulator not bound")
        return tuple(self._sock.getsockname()[:2])

    def start(self) -> "J519Simulator":
        """Bind (if needed) and run the cycle loop in a background thread."""
        if self._sock is None:
            self.bind()
        self._running.set()
        self._thread = threading.Thread(target=self._loop, name="j519-sim", daemon=True)
        self._thread.start()
        return self

    def serve_forever(self) -> None:
        """Run the cycle loop in the calling thread until :meth:`close` or Ctrl-C."""
        if self._sock is None:
            self.bind()
        self._running.set()
        self._loop()

    def close(self) -> None:
        self._running.clear()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def __enter__(self) -> "J519Simulator":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    # ---- test API ------------------------------------------------------------------------
    def trigger_estop(self, after_ticks: int = 0) -> None:
        self.model.trigger_estop(after_ticks)

    def release_estop(self) -> None:
        self.model.release_estop()

    def lose_statuses(self, fraction: float, seed: int) -> None:
        """Drop ``fraction`` of the status packets from now on (a lossy link), seeded."""
        import random

        self._loss_rng = random.Random(seed)
        self.status_loss = fraction

    def tick_jitter(self):
        """:class:`~drivers.robot.timing.JitterStats` of the tick intervals so far."""
        return interval_stats(self.ticker.tick_times, self.ticker.period)

    def now(self) -> float:
        """The simulated controller's clock [s]: wall clock times ``clock_scale``."""
        return time.perf_counter() * self.cfg.clock_scale

    # ---- loop ----------------------------------------------------------------------------
    def _send(self, packets) -> None:
        if self.silent:
            return
        for data, addr in packets:
            if (self.status_loss and len(data) == j519.STATUS_FMT.size
                    and self._loss_rng.random() < self.status_loss):
                self.statuses_dropped += 1
                continue
            try:
                if addr:
                    self._sock.sendto(data, addr)
                else:  # connected/socketpair peer without an address
                    self._sock.send(data)
            except OSError:
                self.send_errors += 1

    def _drain(self) -> None:
        while True:
            try:
                data, addr = self._sock.recvfrom(2048)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                return
            self._send(self.model.receive(data, addr, self.now()))

    def _loop(self) -> None:
        sock = self._sock
        while self._running.is_set():
            self.ticker.wait(sock, self._drain)
            self._drain()
            self._send(self.model.tick(self.now()))


def add_arguments(p) -> None:
    p.add_argument("--host", default=None, help="bind address (default: config j519_sim.host)")
    p.add_argument("--port", type=int, default=None, help="UDP port (default: config, 60015)")
    p.add_argument("--cycle-ms", type=float, default=None, help="controller cycle, 8 or 4 ms")
    p.add_argument("--late-cycles", type=int, default=None,
                   help="MOTN-603 after this many cycles without a command")
    p.add_argument("--config", default=None,
                   help="driver config file (default: the caller's, files.driver of config/cell.yaml for `cell`)")
    p.add_argument("--clock-scale", type=float, default=None,
                   help="controller s per wall s (default: config j519_sim.clock_scale)")
    p.add_argument("--rt-priority", type=int, default=0,
                   help="run under SCHED_FIFO at this priority if permitted (0: off)")


def run(args, config: DriverConfig) -> int:
    """``cell sim-controller``: serve ``config.j519_sim`` (``config`` is ``args.config`` loaded)."""
    cfg = config.j519_sim
    if args.late_cycles is not None:
        cfg = dataclasses.replace(cfg, late_cycles=args.late_cycles)
    sim = J519Simulator(cfg, host=args.host, port=args.port, cycle_ms=args.cycle_ms,
                        clock_scale=args.clock_scale)
    host, port = sim.bind()
    if args.rt_priority and not set_realtime_priority(args.rt_priority):
        print("j519 simulator: SCHED_FIFO not permitted, running at normal priority", flush=True)
    print(f"j519 simulator listening on udp://{host}:{port} cycle {sim.cfg.cycle_ms} ms",
          flush=True)
    try:
        sim.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        sim.close()
    return 0
