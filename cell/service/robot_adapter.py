"""The execute-stage robot over the robot area's :class:`drivers.robot.RobotDriver`.

``J519SimRobot.start(sim_cfg)`` runs the J519 UDP controller simulator on a free loopback port
and connects the ``stream_motion`` backend to it, so the simulated cell streams over the real
wire protocol. An abort calls ``driver.abort()`` from the thread that received the command (no
polling delay); a cancel or stop calls the driver's controlled ``stop()``.
"""

from __future__ import annotations

import time

import numpy as np

from .errors import JobCancelled
from .stages import StageContext


class DriverRobot:
    """Adapts a connected ``RobotDriver`` to the simulated cell's robot port (``joints``, ``run``)."""

    def __init__(self, driver, owned=()):
        self.driver = driver
        self._owned = list(owned)  # closed with the robot (e.g. the controller simulator)

    def joints(self) -> np.ndarray:
        return np.asarray(self.driver.read_joints(), dtype=float)

    def run(self, traj, ctx: StageContext) -> dict:
        drv = self.driver
        if drv.state.value in ("stopped", "faulted"):
            drv.reset()
        ctx.control.on_abort(lambda: drv.abort(timeout=0))
        try:
            handle = drv.start(traj)
            if ctx.abort_event.is_set():
                drv.abort(timeout=0)
            stop_sent = False
            t0 = time.perf_counter()
            while not handle.done:
                if ctx.cancel_event.is_set() and not stop_sent:
                    drv.stop(timeout=0)
                    stop_sent = True
                ctx.progress(min(1.0, (time.perf_counter() - t0) / max(traj.duration, 1e-3)),
                             f"streaming, {traj.duration:.2f} s motion")
                handle._thread.join(0.02)
            res = handle.wait()
        finally:
            ctx.control.clear_abort_hooks()
        if res.outcome == "aborted":
            raise JobCancelled("aborted during motion", how="abort", commands_sent=res.commands_sent)
        if res.outcome == "stopped":
            raise JobCancelled("stopped during motion", how="cancel", commands_sent=res.commands_sent)
        return {"cycles": res.commands_sent, "duration_s": res.duration_s,
                "late_statuses": res.late_statuses, "backend": drv.backend}

    def close(self) -> None:
        try:
            self.driver.disconnect()
        finally:
            for o in self._owned:
                o.close()


class J519SimRobot(DriverRobot):
    """``stream_motion`` driver talking UDP to an in-process J519 controller simulator."""

    @classmethod
    def start(cls, sim_cfg) -> "J519SimRobot":
        import dataclasses

        from drivers.robot import load_driver_config, make_driver
        from drivers.robot.j519_sim import J519Simulator

        dcfg = load_driver_config()
        cycle_ms = sim_cfg.dt * 1000.0
        sim = J519Simulator(dcfg.j519_sim, host="127.0.0.1", port=0, cycle_ms=cycle_ms).start()
        host, port = sim.address
        dcfg = dataclasses.replace(
            dcfg, backend="stream_motion", cycle_ms=cycle_ms,
            stream_motion=dataclasses.replace(dcfg.stream_motion, host=host, port=port))
        driver = make_driver(dcfg)
        try:
            driver.connect()
        except BaseException:
            sim.close()
            raise
        robot = cls(driver, owned=[sim])
        robot.simulator = sim
        return robot
