"""`cell` subcommands of the motion area: controller simulators and robot moves.

* ``cell sim-controller --port P [--host H] [--cycle-ms 8]``: J519 controller simulator (UDP).
* ``cell sim-rmi --port P [--host H]``: RMI controller simulator (TCP/JSON).
* ``cell robot move --backend stream_motion --host H --port P --joints J1 .. J6``: move from
  the controller's current joints to the target (deg, FANUC convention) with a Ruckig
  trajectory; exit 0 once the controller reports the target at standstill, else the named
  error (exit 2).
* ``cell robot status --backend ... --host H --port P``: print joints and status as JSON.
"""

from __future__ import annotations

import json
from cell.config import CELL_YAML
from cell.configs import load_all


def add_parser(sub) -> None:
    """Register this area's subcommands on the top-level subparsers."""
    from drivers.robot import j519_sim, rmi_sim

    p = sub.add_parser("sim-controller", help="run the J519 Stream Motion controller simulator")
    j519_sim.add_arguments(p)
    p.set_defaults(func=lambda args: j519_sim.run(args, _load(args)))

    p = sub.add_parser("sim-rmi", help="run the RMI (R912) controller simulator")
    rmi_sim.add_arguments(p)
    p.set_defaults(func=lambda args: rmi_sim.run(args, _load(args)))

    p = sub.add_parser("robot", help="command the robot through a driver backend")
    rsub = p.add_subparsers(dest="robot_command", required=True)
    m = rsub.add_parser("move", help="joint move to a target (deg, FANUC convention)")
    _link_args(m)
    m.add_argument("--joints", type=float, nargs=6, required=True,
                   metavar=("J1", "J2", "J3", "J4", "J5", "J6"),
                   help="target joints [deg], FANUC convention")
    m.add_argument("--speed", type=float, default=None,
                   help="speed override in (0, 1] (default: motion.yaml speed_override)")
    m.set_defaults(func=_move)
    s = rsub.add_parser("status", help="print the robot status as JSON")
    _link_args(s)
    s.set_defaults(func=_status)


def _link_args(p) -> None:
    p.add_argument("--backend", choices=["sim", "stream_motion", "rmi"], default=None,
                   help="driver backend (default: config/driver.yaml)")
    p.add_argument("--host", default=None, help="controller address")
    p.add_argument("--port", type=int, default=None, help="controller port")
    p.add_argument("--cycle-ms", type=float, default=None, help="controller cycle, 8 or 4 ms")
    p.add_argument("--config", help="driver config file (default: files.driver of config/cell.yaml)")
    p.add_argument("--lost-cycles", type=int, default=None,
                   help="cycles without status before controller_lost (default: config, 3)")


def _load(args):
    from cell.hardware import load_driver_config

    return load_driver_config(args.config or load_all(CELL_YAML).cell.files.driver)


def _config(args):
    from drivers.robot.config import override

    cfg = _load(args)
    changes: dict = {}
    if args.backend:
        changes["backend"] = args.backend
    if args.cycle_ms is not None:
        changes["cycle_s"] = args.cycle_ms / 1000.0
    cfg = override(cfg, **changes)
    link = {k: v for k, v in (("host", args.host), ("port", args.port)) if v is not None}
    if args.lost_cycles is not None:
        section = "sim" if cfg.backend == "sim" else "stream_motion"
        cfg = override(cfg, **{section: {"lost_cycles": args.lost_cycles}})
    if link and cfg.backend in ("stream_motion", "rmi"):
        cfg = override(cfg, **{cfg.backend: link})
    return cfg


def _move(args) -> int:
    from cell.hardware import build_driver, robot_limits
    from drivers.robot.moves import move_to

    cfg = _config(args)
    driver = build_driver(cfg, robot_limits(load_all(CELL_YAML)))
    driver.connect()
    try:
        result = move_to(driver, args.joints, speed=args.speed)
    except KeyboardInterrupt:
        driver.stop()
        raise
    finally:
        driver.disconnect()
    print(json.dumps(result))
    return 0


def _status(args) -> int:
    import numpy as np

    from cell.hardware import build_driver, robot_limits

    driver = build_driver(_config(args), robot_limits(load_all(CELL_YAML)))
    driver.connect()
    try:
        st = driver.status()
    finally:
        driver.disconnect()
    print(json.dumps({"state": st.state.value, "ready": st.ready, "in_motion": st.in_motion,
                      "estop": st.estop, "error": st.error_code, "alarm": st.alarm,
                      "joints_rad_urdf": None if st.joints is None else
                      np.round(st.joints, 6).tolist()}))
    return 0
