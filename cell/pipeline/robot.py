"""The execute-stage robot over the robot area's :class:`drivers.robot.RobotDriver`.

Both simulated robots run the robot area's J519 client against its controller model, so every
trajectory passes the driver's checks (``check_trajectory``, start tolerance, the wire-side
per-cycle limits) and the controller's own:

- ``SimDriverRobot.start(sim_cfg, driver_cfg, limits)``: the ``sim`` backend (in-process ``ControllerModel``, no
  sockets); real time with ``sim.time_scale >= 1``, as fast as the CPU allows below;
- ``J519SimRobot.start(sim_cfg, driver_cfg, limits)``: the J519 UDP controller simulator on a free loopback port and
  the ``stream_motion`` backend talking to it over the real wire protocol.

``robot.model`` is the controller model either way (its ``commands`` log is what the arm was
sent). A stop, cancel or abort calls the driver from the thread that received the command (no
polling delay, no executor lock): ``driver.abort()`` for an abort, the controlled ``stop()``
otherwise. ``at_rest()`` is the driver's own view (no stream running).
"""

from __future__ import annotations

import dataclasses
import gc
import threading
import time

import numpy as np

from cell.hardware import build_driver
from drivers.robot import DriverConfig
from drivers.robot.j519_sim import J519Simulator
from drivers.robot.limits import RobotLimits

from .errors import JobCancelled
from .stages import StageContext


class DriverRobot:
    """Adapts a connected ``RobotDriver`` to the simulated cell's robot port (``joints``, ``run``)."""

    def __init__(self, driver, owned=(), model=None):
        self.driver = driver
        self.model = model  # the controller model behind the driver (simulated robots)
        self._owned = list(owned)  # closed with the robot (e.g. the controller simulator)
        # One abort per motion: a second J519 Stop packet during the same stream leaves the
        # controller silent (ControllerLost on the next read), so repeats are dropped here.
        self._halt_lock = threading.Lock()  # a leaf: held for a flag test-and-set only
        self._aborted = False

    def joints(self) -> np.ndarray:
        return np.asarray(self.driver.read_joints(), dtype=float)

    def wire_violation(self, traj):
        """First controller-limit violation of ``traj`` on the wire (J2/J3 coupling), or None."""
        check = getattr(self.driver, "wire_violation", None)
        return None if check is None else check(traj)

    def run(self, traj, ctx: StageContext) -> dict:
        drv = self.driver
        self.recover()
        with self._halt_lock:
            self._aborted = False
        ctx.control.on_halt(self.stop_motion)
        gc_was_enabled = gc.isenabled()
        try:
            # A full collection of the pipeline's heap (open3d, trimesh, the models) takes 20-250 ms
            # here, longer than the 3 cycles (24 ms) the driver waits for a status: it showed as
            # controller_lost in `cell run-sim --robot stream_motion`. The collector stays off
            # while the arm streams (a few seconds; cyclic garbage only waits). No collection
            # before the stream either: it would delay the motion by as much.
            gc.disable()
            handle = drv.start(traj)
            if ctx.abort_event.is_set():  # an abort before the start: the driver's was a no-op
                self.stop_motion("abort")
            stop_sent = False
            t0 = time.perf_counter()
            while not handle.done:
                if ctx.cancel_event.is_set() and not stop_sent:
                    drv.stop(timeout=0)
                    stop_sent = True
                el = time.perf_counter() - t0
                ctx.progress(min(1.0, el / max(traj.duration, 1e-3)),
                             f"streaming {_segment_at(traj, el)}, {min(el, traj.duration):.1f}/{traj.duration:.1f} s")
                handle._thread.join(0.02)
            res = handle.wait()
        finally:
            if gc_was_enabled:
                gc.enable()
            ctx.control.clear_abort_hooks()
        if res.outcome == "aborted":
            raise JobCancelled("aborted during motion", how="abort", commands_sent=res.commands_sent)
        if res.outcome == "stopped":
            raise JobCancelled("stopped during motion", how="cancel", commands_sent=res.commands_sent)
        ctx.progress(1.0, f"{res.commands_sent} setpoints streamed ({drv.backend}): "
                          + ", ".join(s[0] for s in traj.segments))
        return {"cycles": res.commands_sent, "duration_s": res.duration_s,
                "late_statuses": res.late_statuses, "backend": drv.backend}

    def stop_motion(self, how: str) -> None:
        """Halt whatever streams now (non-blocking; a no-op at rest; one abort per motion)."""
        drv = self.driver
        if how == "abort":
            with self._halt_lock:
                if self._aborted:
                    return
                # counted only once a motion is active (before, the driver's abort is a no-op)
                self._aborted = bool(getattr(drv, "_motion_active", True))
            drv.abort(timeout=0)
        elif not self._aborted:
            drv.stop(timeout=0)

    def at_rest(self) -> bool:
        drv = self.driver
        return not getattr(drv, "_motion_active", False) and drv.state.value != "streaming"

    def recover(self) -> None:
        """A stopped or faulted driver opens a new session (J519: Stop, then Start); a
        controller that went silent keeps no session, so without this the next job's first
        joint read fails with ``controller_lost``. Moves nothing."""
        drv = self.driver
        if drv.state.value in ("stopped", "faulted"):
            drv.reset()

    def health(self) -> dict:
        """Driver state, at rest, and (simulated controllers) the setpoints it received."""
        commands = getattr(self.model, "commands", None)
        return {"driver": self.driver.state.value, "backend": self.driver.backend,
                "at_rest": self.at_rest(), "setpoints": None if commands is None else len(commands)}

    def close(self) -> None:
        try:
            self.driver.disconnect()
        finally:
            for o in self._owned:
                o.close()


def _segment_at(traj, t: float) -> str:
    """Name of the trajectory segment at time ``t`` [s] (by the sample index)."""
    k = min(int(t / traj.dt), len(traj.positions) - 1)
    for name, a, b in traj.segments:
        if a <= k < b:
            return name
    return traj.segments[-1][0] if traj.segments else "motion"


class J519SimRobot(DriverRobot):
    """``stream_motion`` driver talking UDP to an in-process J519 controller simulator."""

    @classmethod
    def start(cls, sim_cfg, dcfg: DriverConfig, limits: RobotLimits) -> "J519SimRobot":
        """On ``dcfg`` (``config/driver.yaml``) with the cycle, port and lost-status threshold
        of the simulated cell ``sim_cfg`` and the robot's ``limits`` (:func:`cell.hardware.robot_limits`)."""
        cycle_ms = sim_cfg.dt * 1000.0
        sim = J519Simulator(dcfg.j519_sim, host="127.0.0.1", port=0, cycle_ms=cycle_ms).start()
        host, port = sim.address
        dcfg = dataclasses.replace(
            dcfg, backend="stream_motion", cycle_s=sim_cfg.dt,
            stream_motion=dataclasses.replace(dcfg.stream_motion, host=host, port=port,
                                              lost_cycles=sim_cfg.lost_cycles))
        driver = build_driver(dcfg, limits)
        try:
            driver.connect()
        except BaseException:
            sim.close()
            raise
        robot = cls(driver, owned=[sim], model=sim.model)
        robot.simulator = sim
        return robot


class SimDriverRobot(DriverRobot):
    """The ``sim`` backend: the J519 driver talking to an in-process controller model."""

    @classmethod
    def start(cls, sim_cfg, dcfg: DriverConfig, limits: RobotLimits) -> "SimDriverRobot":
        """On ``dcfg`` (``config/driver.yaml``) with the cycle, time scale and lost-status
        threshold of the simulated cell ``sim_cfg`` and the robot's ``limits``."""
        cycle_ms = sim_cfg.dt * 1000.0
        dcfg = dataclasses.replace(
            dcfg, backend="sim", cycle_s=sim_cfg.dt,
            sim=dataclasses.replace(dcfg.sim, realtime=sim_cfg.time_scale >= 1.0,
                                    lost_cycles=sim_cfg.lost_cycles),
            j519_sim=dataclasses.replace(dcfg.j519_sim, cycle_ms=cycle_ms))
        driver = build_driver(dcfg, limits)
        driver.connect()
        return cls(driver, model=driver.controller)
