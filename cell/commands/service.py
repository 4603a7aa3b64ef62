"""`cell` subcommands of the service area: the service itself (`serve`, `run-sim`) and the
clients that speak its Zenoh API (`state`, `health`, `cmd`, `control`, `teach`, `demos`, `job ...`)."""

from __future__ import annotations

import json
import sys
from cell.config import CELL_YAML
from cell.configs import load_cell


def _config(args):
    # cell.yaml alone: the clients need no more, and `cell serve` loads the rest of the set in
    # its start-up worker, after the bus serves (docs/service.md, "Start-up")
    return load_cell(args.config)


def _client_args(p) -> None:
    p.add_argument("--config", default=str(CELL_YAML), help="service config (cell id, endpoint)")
    p.add_argument("--connect", help="Zenoh endpoint of the service or router (default: bus.listen)")
    p.add_argument("--user", help="Zenoh user principal (mes, pendant, viewer) when auth is on")
    p.add_argument("--password-file", help="file holding that user's password")
    p.add_argument("--timeout", type=float, default=5.0, help="query timeout [s]")


def _client(args):
    from pathlib import Path

    from cell.service.client import CellClient

    cfg = _config(args)
    pw = Path(args.password_file).read_text().strip() if args.password_file else None
    c = CellClient(args.connect or cfg.bus.listen, cfg.cell_id, args.user, pw, args.timeout)
    return c


def _print(obj) -> None:
    print(json.dumps(obj, indent=2))


def add_parser(sub) -> None:
    """Register this area's subcommands on the top-level subparsers."""
    p = sub.add_parser("serve", help="run the cell service (Zenoh API for MES and pendant)")
    p.add_argument("--config", default=str(CELL_YAML), help="service config (default config/cell.yaml)")
    p.add_argument("--listen", help="Zenoh endpoint to listen on (overrides bus.listen)")
    p.add_argument("--sim", action="store_true", help="use the built-in simulated cell")
    p.add_argument("--db", help="SQLite file (overrides db)")
    p.add_argument("--once", action="store_true", help="exit after the first job ends (0 iff it succeeded)")
    p.add_argument("--pendant-port", type=int, help="teach pendant HTTP port (overrides pendant.port; 0 = off)")
    p.add_argument("--insecure", action="store_true",
                   help="allow listening (bus or pendant) beyond loopback with auth.enabled false; "
                        "logs a warning at every start (default: refused, insecure_endpoint)")
    p.set_defaults(func=_serve)

    p = sub.add_parser("run-sim", help="start the service on the simulated cell and run one job "
                                       "end to end through the Zenoh API, printing progress")
    p.add_argument("--config", default=str(CELL_YAML))
    p.add_argument("--listen", help="endpoint for the in-process service (default: a free loopback port)")
    p.add_argument("--db", help="SQLite file (default: a temporary one)")
    p.add_argument("--secure", action="store_true",
                   help="generate throw-away credentials and run with user/password auth + ACL")
    p.add_argument("--object", type=_sim_part, help="built-in part on the sim table (default sim.object)")
    p.add_argument("--demo", help="stored demo id (default the built-in demo)")
    p.add_argument("--robot", choices=["sim", "stream_motion"], help="override sim.robot")
    p.add_argument("--arm", choices=["physics", "replay"], help="override sim.arm")
    p.add_argument("--insecure", action="store_true",
                   help="allow a --listen beyond loopback without --secure (warning at start)")
    p.set_defaults(func=_run_sim)

    p = sub.add_parser("state", help="query the cell state")
    _client_args(p)
    p.add_argument("--watch", action="store_true", help="then print every published transition")
    p.set_defaults(func=_state)

    p = sub.add_parser("cmd", help="send a PackML command: start stop abort reset hold unhold")
    _client_args(p)
    p.add_argument("command", choices=["start", "stop", "abort", "reset", "hold", "unhold"])
    p.add_argument("--reason")
    p.set_defaults(func=lambda a: (_print(_with(a, lambda c: c.command(a.command, a.reason))), 0)[1])

    p = sub.add_parser("health", help="query the service's workers and storage")
    _client_args(p)
    p.set_defaults(func=lambda a: (_print(_with(a, lambda c: c.health())), 0)[1])

    p = sub.add_parser("control", help="take the point of control: local (pendant) or remote (MES)")
    _client_args(p)
    p.add_argument("mode", choices=["local", "remote"])
    p.set_defaults(func=lambda a: (_print(_with(a, lambda c: c.control(a.mode))), 0)[1])

    p = sub.add_parser("teach", help="teach a demonstration (JSON file, schema docs/schemas/teach_request.json)")
    _client_args(p)
    p.add_argument("file", help="demonstration JSON ('-' for stdin)")
    p.set_defaults(func=_teach)

    p = sub.add_parser("demos", help="list stored demos, or show one")
    _client_args(p)
    p.add_argument("demo", nargs="?")
    p.set_defaults(func=lambda a: (_print(_with(a, lambda c: c.demo(a.demo) if a.demo else c.demos())), 0)[1])

    p = sub.add_parser("job", help="submit, inspect or cancel jobs")
    jsub = p.add_subparsers(dest="job_cmd", required=True)
    s = jsub.add_parser("submit", help="submit a job and (unless --no-wait) print progress until its result")
    _client_args(s)
    s.add_argument("--object", required=True)
    s.add_argument("--demo", required=True, help="stored demo id")
    s.add_argument("--job", help="client job id (idempotent re-submission)")
    s.add_argument("--options", help="JSON options, e.g. '{\"speed\": 0.5}'")
    s.add_argument("--no-wait", action="store_true")
    s.set_defaults(func=_job_submit)
    s = jsub.add_parser("status", help="status of a job")
    _client_args(s)
    s.add_argument("job")
    s.set_defaults(func=lambda a: (_print(_with(a, lambda c: c.job(a.job))), 0)[1])
    s = jsub.add_parser("cancel", help="cancel a job")
    _client_args(s)
    s.add_argument("job")
    s.set_defaults(func=lambda a: (_print(_with(a, lambda c: c.cancel(a.job))), 0)[1])


def _sim_part(name: str) -> str:
    """``--object``: a built-in part of the simulated cell (:data:`cell.pipeline.sim.PARTS`),
    checked when the option is given, so that building the parser (every ``cell`` command,
    ``cell serve`` too) imports no stage code."""
    import argparse

    from cell.pipeline.sim import PARTS

    if name not in PARTS:
        raise argparse.ArgumentTypeError(f"invalid choice: {name!r} (choose from {', '.join(sorted(PARTS))})")
    return name


def _with(args, fn):
    with _client(args) as c:
        c.wait_alive(args.timeout)
        return fn(c)


def _serve(args) -> int:
    from cell.commands.serve import serve

    return serve(_config(args), args.sim, args.listen, args.db, args.once, pendant_port=args.pendant_port,
                 insecure=args.insecure)


def _run_sim(args) -> int:
    import dataclasses

    from cell.service.app import run_sim

    cfg = _config(args)
    if args.robot:
        cfg = dataclasses.replace(cfg, sim=dataclasses.replace(cfg.sim, robot=args.robot))
    if args.arm:
        cfg = dataclasses.replace(cfg, sim=dataclasses.replace(cfg.sim, arm=args.arm))
    if args.object:  # the simulated cell holds one part: put that one on the table
        cfg = dataclasses.replace(cfg, sim=dataclasses.replace(cfg.sim, object=args.object))
    return run_sim(cfg, args.listen, args.db, args.secure, args.object, args.demo,
                   out=lambda s: print(s, flush=True), insecure=args.insecure)


def _state(args) -> int:
    import threading

    with _client(args) as c:
        c.wait_alive(args.timeout)
        _print(c.state())
        if args.watch:
            c.subscribe("state", lambda s: print(json.dumps(s), flush=True))
            try:
                threading.Event().wait()
            except KeyboardInterrupt:
                pass
    return 0


def _teach(args) -> int:
    text = sys.stdin.read() if args.file == "-" else open(args.file, encoding="utf-8").read()
    _print(_with(args, lambda c: c.teach(json.loads(text))))
    return 0


def _job_submit(args) -> int:
    opts = json.loads(args.options) if args.options else None
    with _client(args) as c:
        c.wait_alive(args.timeout)
        if args.no_wait:
            _print(c.submit(args.object, args.demo, args.job, opts))
            return 0
        res = c.run_job(args.object, args.demo, args.job, opts, on_progress=lambda p: print(
            f"{p['percent']:5.1f}%  {p['stage']:<11} {p['message']}", flush=True))
        _print(res)
        return 0 if res["status"] == "succeeded" else 1
