"""``cell bench service``: the service's latency and per-job compute on the simulated cell.

- state query round trip over real Zenoh on loopback (client session -> service session), and
  beside it, interleaved in the same run, a bare Zenoh get on loopback (a second session opened
  as the service's replying a prebuilt payload of the state's size: the floor of a state query),
- compute per job (localise + plan + escape + trajectory) from the job results of N jobs
  submitted through the API on the simulated cell running the real pipeline (sim camera render
  booked separately as ``capture_ms``; the sim controller runs as fast as the CPU allows with
  ``--time-scale`` < 1). Each job is a new part from the feeder (``sim.part_jitter``),
- cold start: ``cell serve --sim`` launched as a new process, timed to its liveliness token and
  to the first state query answered (``--cold-starts`` runs, median), and, reported beside it,
  to its stages ready (the state's ``startup`` says ``ready``: a job could start),
- warm-up: the modules first imported and the numba kernels first compiled while the jobs ran
  (both must be empty: the service imports and compiles at start, never inside a job). The
  in-process service starts as ``cell serve`` does (the stages built by its start-up worker
  after the bus serves), and the jobs run once it is ready.
Targets (issue 14): state query p50 <= 0.3 ms; compute median <= 40 ms; cold start <= 3 s.
"""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from cell.config import CELL_YAML
from cell.configs import load_all


def add_arguments(p) -> None:
    p.add_argument("--config", default=str(CELL_YAML))
    p.add_argument("--queries", type=int, default=2000, help="state queries to time")
    p.add_argument("--jobs", type=int, default=20, help="jobs to run for the compute figure")
    p.add_argument("--time-scale", type=float, default=0.05,
                   help="sim controller clock: >= 1 real time, < 1 as fast as the CPU allows")
    p.add_argument("--global-frames", type=int, default=5,
                   help="frames localised by the global registration alone (the fallback's cost)")
    p.add_argument("--cold-starts", type=int, default=3,
                   help="times to launch `cell serve --sim` for the cold-start figure (0 = skip)")
    p.add_argument("--json", help="write the numbers to this JSON file")


def _pct(xs: list[float], q: float) -> float:
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(round(q * (len(xs) - 1))))]


def run(args) -> int:
    from cell.service.app import CellService, build_stages, free_tcp_endpoint
    from cell.service.client import CellClient

    load_before = os.getloadavg()
    cfg = load_all(args.config).cell
    with tempfile.TemporaryDirectory() as tmp:
        cfg = dataclasses.replace(cfg, db=str(Path(tmp) / "bench.db"),
                                  sim=dataclasses.replace(cfg.sim, time_scale=args.time_scale))
        # the state endpoint (bus.state_listen) on a free port too, whatever the config says
        with CellService(cfg, build=lambda: build_stages(cfg, sim=True), listen=free_tcp_endpoint(),
                         state_listen=free_tcp_endpoint()) as svc, \
                CellClient(svc.endpoint, cfg.cell_id) as c, \
                CellClient(svc.endpoint, cfg.cell_id, state_connect=svc.state_listen) as ce:
            c.wait_alive()
            ce.wait_alive()
            if not svc.wait_ready(READY_TIMEOUT_S):  # a failed start-up raises its own error
                raise TimeoutError(f"the service's stages were not ready within {READY_TIMEOUT_S} s")
            svc.executor.take_control_and_start("anonymous")  # the cell boots stopped (docs/safety.md)
            series = _state_queries(c, ce, cfg, args.queries)
            rtt, bare = series["state"], series["bare"]
            modules0, compiled0 = set(sys.modules), compiled_signatures()
            results = [c.run_job(cfg.sim.object, f"demo-{cfg.sim.object}", timeout=120)
                       for _ in range(args.jobs)]
            compiled1 = compiled_signatures()
            late_imports = sorted(set(sys.modules) - modules0)
            late_compiles = sorted(k for k, n in compiled1.items() if n > compiled0.get(k, 0))
            fallback = _global_only(svc.stages, args.global_frames)
    cold = [cold_start(args.config, cfg.cell_id) for _ in range(args.cold_starts)]
    ok = [r for r in results if r["status"] == "succeeded"]
    keys = ("localise_ms", "plan_ms", "escape_ms", "trajectory_ms", "compute_ms", "capture_ms",
            "localise_cpu_ms", "plan_cpu_ms", "escape_cpu_ms", "trajectory_cpu_ms")
    stage = {k: statistics.median(r["timings"].get(k, 0.0) for r in ok) for k in keys} if ok else {}
    methods: dict[str, int] = {}
    for r in ok:
        m = r["stages"]["localise"].get("method", "?")
        methods[m] = methods.get(m, 0) + 1
    compute = sorted(r["timings"]["compute_ms"] for r in ok)
    out = {
        "state_query_ms": _summary(rtt),
        "bare_get_ms": _summary(bare),
        # the state endpoint (lowlatency transport, docs/service.md "The state endpoint") and its
        # bare get (the same transport settings), interleaved with the two above
        "state_endpoint_query_ms": _summary(series["endpoint"]),
        "bare_get_lowlatency_ms": _summary(series["bare_lowlatency"]),
        "compute_per_job_ms": {"median": stage.get("compute_ms"), "stages_median": stage,
                               "p90": _pct(compute, 0.9) if compute else None,
                               "max": compute[-1] if compute else None,
                               "jobs": len(results), "succeeded": len(ok),
                               "localise_methods": methods,
                               "failed": [{k: r.get(k) for k in ("job", "status", "error", "message")}
                                          for r in results if r["status"] != "succeeded"]},
        "global_fallback_ms": fallback,
        "cold_start_s": {"alive_median": statistics.median(x["alive_s"] for x in cold) if cold else None,
                         "first_state_median": statistics.median(x["first_state_s"] for x in cold) if cold else None,
                         "ready_median": statistics.median(x["ready_s"] for x in cold) if cold else None,
                         "slowest_state_while_starting_max": max(x["slowest_state_while_starting_s"] for x in cold)
                         if cold else None,
                         "runs": cold},
        "first_used_in_a_job": {"imports": late_imports, "numba_compiles": late_compiles},
        "load_average_before": list(load_before),
        "pipeline": "real: PartLocaliser (ICP fast path, FPFH+RANSAC fallback), LfD-ISF, collision loop "
                    "(Fig. 1), plan_grasp_motion + check_trajectory, J519 sim driver",
        "targets": {"state_query_p50_ms": 0.3, "compute_median_ms": 40.0, "cold_start_s": 3.0},
        "load_average_after": list(os.getloadavg()),
    }
    cold_ok = not cold or out["cold_start_s"]["first_state_median"] <= 3.0
    out["pass"] = bool(ok) and out["state_query_ms"]["p50"] <= 0.3 and stage["compute_ms"] <= 40.0 and cold_ok \
        and not late_imports and not late_compiles
    q, b = out["state_query_ms"], out["bare_get_ms"]
    print(f"state query over Zenoh loopback: p50 {q['p50']:.3f} ms, p90 {q['p90']:.3f} ms, "
          f"p99 {q['p99']:.3f} ms (n={q['n']}; target p50 <= 0.3 ms)")
    print(f"  bare Zenoh get in the same run (same sessions' settings, a prebuilt reply of the state's size, "
          f"interleaved): p50 {b['p50']:.3f} ms, p90 {b['p90']:.3f} ms, p99 {b['p99']:.3f} ms; "
          f"state / bare p50 {q['p50'] / b['p50']:.2f}")
    e, bl = out["state_endpoint_query_ms"], out["bare_get_lowlatency_ms"]
    print(f"state query on the state endpoint (bus.state_listen, lowlatency transport, interleaved): p50 "
          f"{e['p50']:.3f} ms, p90 {e['p90']:.3f} ms, p99 {e['p99']:.3f} ms; its bare get (lowlatency) p50 "
          f"{bl['p50']:.3f} ms; endpoint / main state p50 {e['p50'] / q['p50']:.2f}, endpoint / its bare get "
          f"{e['p50'] / bl['p50']:.2f}")
    if ok:
        c = out["compute_per_job_ms"]
        print(f"compute per job (localise+plan+escape+trajectory): median {stage['compute_ms']:.1f} ms, "
              f"p90 {c['p90']:.1f}, max {c['max']:.1f} [medians: localise {stage['localise_ms']:.1f}, "
              f"plan {stage['plan_ms']:.1f}, escape {stage['escape_ms']:.1f}, trajectory {stage['trajectory_ms']:.1f}] "
              f"over {len(ok)}/{len(results)} jobs (target <= 40 ms)")
        print(f"  CPU time of the job's thread, medians: plan {stage['plan_cpu_ms']:.1f}, escape "
              f"{stage['escape_cpu_ms']:.1f}, trajectory {stage['trajectory_cpu_ms']:.1f} ms (localise "
              f"{stage['localise_cpu_ms']:.1f} ms incl. the sim camera's render)")
        print(f"localisation: {methods}; camera capture (sim render, not compute) median {stage['capture_ms']:.0f} ms")
    if fallback["n"]:
        print(f"global registration fallback alone (FPFH+RANSAC+ICP + ICP confirmation): median "
              f"{fallback['median']:.0f} ms over {fallback['n']} frames, {fallback['failed']} failed by name")
    if cold:
        cs = out["cold_start_s"]
        print(f"cold start (`cell serve --sim`, new process): liveliness token after {cs['alive_median']:.2f} s, "
              f"first state answered after {cs['first_state_median']:.2f} s (median of {len(cold)}; target <= 3 s); "
              f"stages ready (a job could start) after {cs['ready_median']:.2f} s; slowest state answer while "
              f"starting {cs['slowest_state_while_starting_max']:.2f} s")
    print(f"first imported during the jobs: {late_imports or 'nothing'}; numba kernels first compiled during "
          f"the jobs: {late_compiles or 'none'}")
    print("load average (1/5/15 min) before " + "/".join(f"{x:.2f}" for x in load_before)
          + ", after " + "/".join(f"{x:.2f}" for x in out["load_average_after"]))
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(out, indent=2))
    return 0 if out["pass"] else 1


QUERY_BLOCK = 100  # state queries and bare gets alternate in blocks of this many (same load for both)


def _summary(xs: list[float]) -> dict:
    return {"p50": statistics.median(xs), "p90": _pct(xs, 0.9), "p99": _pct(xs, 0.99), "n": len(xs)}


def _bare_pair(server_conf, client_conf, timeout: float):
    """A queryable replying at once on a session of ``server_conf``, and a querier of it on a
    session of ``client_conf`` once it sees the queryable: ``(get, close, payload)``, where the
    caller puts the reply's ``zenoh.ZBytes`` in ``payload["bytes"]`` before the first get."""
    import zenoh

    sessions, ents = [], []

    def close():
        for e in reversed(ents):
            e.undeclare()
        for ses in reversed(sessions):
            ses.close()

    try:
        server = zenoh.open(server_conf)
        sessions.append(server)
        payload, enc = {}, zenoh.Encoding.APPLICATION_JSON

        def reply(q):
            with q:
                q.reply(q.key_expr, payload["bytes"], encoding=enc)

        ents.append(server.declare_queryable("bench/bare", reply, complete=True))
        querier_session = zenoh.open(client_conf)
        sessions.append(querier_session)
        querier = querier_session.declare_querier("bench/bare", consolidation=zenoh.ConsolidationMode.NONE,
                                                  timeout=timeout)
        ents.append(querier)
        deadline = time.monotonic() + READY_TIMEOUT_S
        while not querier.matching_status.matching and time.monotonic() < deadline:
            time.sleep(READY_POLL_S)
    except BaseException:
        close()
        raise

    def get():
        for r in querier.get():
            r.ok.payload.to_bytes()
            break

    return get, close, payload


def _state_queries(client, endpoint_client, cfg, n: int) -> dict[str, list[float]]:
    """Round trips [ms], ``n`` of each, interleaved in blocks of :data:`QUERY_BLOCK`:

    - ``state``: ``client.state()`` on the service's main endpoint;
    - ``bare``: what a state query costs at least: a queryable on a second session opened as the
      service's (``service_zenoh_config``) replies a prebuilt payload of the state's size at once,
      queried from a session opened as ``CellClient`` opens its own (``client_zenoh_config``)
      through a declared querier, the one reply taken as it arrives (as ``CellClient.query``
      does, minus its JSON decoding);
    - with ``endpoint_client`` (else these two are left out): ``endpoint``:
      ``endpoint_client.state()`` on the state endpoint (lowlatency transport), and
      ``bare_lowlatency``: the bare get with the state endpoint's settings
      (``state_zenoh_config`` and ``client_zenoh_config(lowlatency=True)``), the floor there."""
    import zenoh

    from cell.service.app import free_tcp_endpoint
    from cell.service.zconf import client_zenoh_config, service_zenoh_config, state_zenoh_config

    raw = json.dumps(client.state()).encode("utf-8")
    no_auth = dataclasses.replace(cfg.auth, enabled=False)
    ep = free_tcp_endpoint()
    bare, close_bare, p1 = _bare_pair(service_zenoh_config(f"{cfg.cell_id}-bare", cfg.bus, no_auth, ep),
                                      client_zenoh_config(ep), client.timeout)
    try:
        close_ll = None
        calls = {"state": client.state, "bare": bare}
        p1["bytes"] = zenoh.ZBytes(raw)  # a prebuilt reply of the state's size
        if endpoint_client is not None:
            ep_ll = free_tcp_endpoint()
            bare_ll, close_ll, p2 = _bare_pair(state_zenoh_config(f"{cfg.cell_id}-bare", cfg.bus, no_auth, ep_ll),
                                               client_zenoh_config(ep_ll, lowlatency=True), client.timeout)
            p2["bytes"] = p1["bytes"]
            calls.update(endpoint=endpoint_client.state, bare_lowlatency=bare_ll)
        try:
            out: dict[str, list[float]] = {k: [] for k in calls}
            for f in calls.values():  # warm-up
                for _ in range(QUERY_BLOCK):
                    f()
            while len(out["state"]) < n:
                for name, f in calls.items():
                    xs = out[name]
                    for _ in range(min(QUERY_BLOCK, n - len(xs))):
                        t0 = time.perf_counter()
                        f()
                        xs.append(1000 * (time.perf_counter() - t0))
        finally:
            if close_ll is not None:
                close_ll()
    finally:
        close_bare()
    return out


def _global_only(stages, n: int) -> dict:
    """The fallback's cost: ``n`` sim-camera frames of the part in the cell localised with no
    guess (global registration, then the ICP confirmation), timed without the render."""
    from cell.errors import CellError
    from cell.pipeline.stages import StageContext

    ms, failed = [], 0
    for i in range(n):
        frame = stages.capture(StageContext(f"bench-global-{i}", lambda f, m: None))
        t0 = time.perf_counter()
        try:
            stages.localiser.localise(frame, [], stages._table_in_camera())
        except CellError:
            failed += 1
        ms.append(1000 * (time.perf_counter() - t0))
    return {"median": statistics.median(ms) if ms else None, "max": max(ms) if ms else None, "n": n,
            "failed": failed}


def compiled_signatures() -> dict[str, int]:
    """Compiled signatures of every numba kernel in the loaded ``cell`` and ``drivers`` modules
    (``module.name`` -> count): a count that grows during a job is a compile inside the job."""
    from numba.core.registry import CPUDispatcher

    out = {}
    for name, mod in list(sys.modules.items()):
        if mod is None or not (name.startswith("cell.") or name.startswith("drivers.")):
            continue
        for attr, obj in list(vars(mod).items()):
            if isinstance(obj, CPUDispatcher) and getattr(obj, "__module__", name) == name:
                out[f"{name}.{attr}"] = len(obj.signatures)
    return out


READY_TIMEOUT_S = 300.0  # the bench's patience for a start-up worker on a loaded machine [s]
READY_POLL_S = 0.05  # state queries while waiting for the stages to be ready [s]


def cold_start(config: str, cell_id: str, timeout_s: float = 120.0) -> dict:
    """Launch ``cell serve --sim`` as a new process (own SQLite file in a temporary folder, a free
    loopback port, the pendant off) and time, from the launch, the liveliness token
    ``cell/<id>/alive``, the first answered state query and the stages ready (the state's
    ``startup`` leaves ``starting``) [s]. The first state is kept as answered (``state``), the
    last one too (``ready_state``). The process is then stopped with SIGTERM (its own clean
    shutdown)."""
    from cell.service.app import free_tcp_endpoint
    from cell.service.client import CellClient
    from cell.service.errors import ServiceUnavailable

    endpoint = free_tcp_endpoint()
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [sys.executable, "-m", "cell.cli", "serve", "--sim", "--config", str(config), "--listen", endpoint,
               "--db", str(Path(tmp) / "cold.db"), "--pendant-port", "0"]
        t0 = time.perf_counter()
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            with CellClient(endpoint, cell_id, retry_s=timeout_s) as c:
                c.wait_alive(timeout_s)
                alive = time.perf_counter() - t0
                state = c.state()
                first = time.perf_counter() - t0
                last, slowest = state, first - alive
                while last["startup"]["state"] == "starting" and time.perf_counter() - t0 < timeout_s:
                    time.sleep(READY_POLL_S)
                    tq = time.perf_counter()
                    try:
                        last = c.state()
                    except ServiceUnavailable:  # no reply within the query timeout: counted, asked again
                        pass
                    slowest = max(slowest, time.perf_counter() - tq)
                ready = time.perf_counter() - t0
        finally:
            proc.send_signal(signal.SIGTERM)
            try:
                code = proc.wait(30)
            except subprocess.TimeoutExpired:
                proc.kill()
                code = proc.wait(10)
    return {"alive_s": alive, "first_state_s": first, "ready_s": ready, "state": state, "ready_state": last,
            "slowest_state_while_starting_s": slowest, "exit_code": code}
