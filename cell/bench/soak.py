"""``cell bench soak --jobs N``: N jobs on the simulated cell with random stop, abort, hold and
reset commands in between, on the sim controller's faster-than-real-time clock.

The service is the real one (:class:`~cell.service.app.CellService`: SQLite file, Zenoh API on
loopback, the real pipeline on the simulated cell); the robot is the ``sim`` driver backend
whose in-process J519 controller model runs ``--clock-scale`` times faster than real time
(``sim.realtime: true`` + ``sim.clock_scale``, driver.yaml); the driver's logic, counted in
cycles, is the same as at real time. Every part comes from the simulated feeder at a random
pose (``sim.part_jitter`` around ``sim.part_pose``, seeded by ``--seed``). The bench acts as a
MES over Zenoh: submit, sometimes interrupt (a random command at a random time), wait for the
result, bring the cell back to ``idle``.

Reported (targets in brackets):

- ``crashes`` (0): the executor thread died, a fault with ``executor_error``/``internal_error``,
  or the service stopped answering;
- ``limit_violations`` (0): vel/acc/jerk/stroke alarms of the controller model;
- ``lost_rows`` (0): accepted jobs missing from the SQLite file or never final, or events lost;
- ``deadlocks`` (0): a query over its deadline, or a job not final within ``--job-timeout-s``;
- ``memory_growth_mb`` (<= 20): RSS of the process holding the service, sampled after every
  job past the warm-up: median of the last ``--memory-window`` samples minus the median of the
  first (:func:`memory_growth`). The bench's client shares the process; its own state is a few
  counters; the simulated controller's command log, a test instrument, is emptied after every
  job. ``--memory-report`` says whether a growth is Python objects or native memory.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import queue
import random
import sqlite3
import statistics
import tempfile
import threading
import time
from pathlib import Path
from cell.config import CELL_YAML
from cell.configs import load_all

COMMANDS = ("stop", "abort", "hold", "reset")
REST = ("idle", "stopped", "aborted", "fault", "held")


def add_arguments(p) -> None:
    p.add_argument("--config", default=str(CELL_YAML), help="service config")
    p.add_argument("--jobs", type=int, default=500, help="jobs to run")
    p.add_argument("--clock-scale", type=float, default=16.0,
                   help="sim controller s per wall s (the fast clock; 1 = real time)")
    p.add_argument("--interrupt", type=float, default=0.3,
                   help="fraction of jobs that get a random stop/abort/hold/reset")
    p.add_argument("--seed", type=int, default=12)
    p.add_argument("--camera-downscale", type=int, default=2,
                   help="render the sim camera at 1/k of its configured size, intrinsics scaled "
                        "alike (the 1280x720 ray-cast dominates a job's wall time; 1: as configured)")
    p.add_argument("--warmup", type=int, default=20, help="jobs before the memory baseline")
    p.add_argument("--memory-window", type=int, default=20,
                   help="memory growth = median RSS after the last this many jobs minus the "
                        "median after the first this many past the warm-up")
    p.add_argument("--job-timeout-s", type=float, default=60.0)
    p.add_argument("--query-timeout", type=float, default=10.0)
    p.add_argument("--memory-report", action="store_true",
                   help="diagnosis: print the growth of live Python objects per type and of "
                        "Python's allocated blocks from the memory baseline to the end")
    p.add_argument("--trace-memory", type=int, default=0, metavar="FRAMES",
                   help="with --memory-report: also trace Python allocations (tracemalloc, "
                        "FRAMES deep; slows the service several-fold)")
    p.add_argument("--db", help="keep the service's SQLite file here (default: a temporary one)")
    p.add_argument("--json", help="write the numbers to this JSON file")


def rss_mb() -> float:
    """Resident set size of this process [MB] (``/proc/self/status`` VmRSS)."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


def downscaled_camera(camera_yaml: str, k: int, directory: Path) -> str:
    """A copy of the camera config whose ``sim`` camera renders at 1/``k`` of the size, with
    the intrinsics (and the noise model's focal length) scaled alike; returns its path."""
    import yaml

    from cell.config import read_config

    s = read_config(camera_yaml)[0]["sim"]
    i = s["intrinsics"]
    intr = {"width": int(i["width"]) // k, "height": int(i["height"]) // k,
            **{key: float(i[key]) / k for key in ("fx", "fy", "cx", "cy")}}
    # extends: the copy holds only what differs, the rest (and its relative paths) stays the original's
    d = {"extends": str(Path(camera_yaml).absolute()),
         "sim": {"intrinsics": intr, "noise": {"depth_focal_px": float(s["noise"]["depth_focal_px"]) / k}}}
    out = directory / f"camera_1_{k}.yaml"
    out.write_text(yaml.safe_dump(d))
    return str(out)


def build(cfg, clock_scale: float, listen: str):
    """The service on the simulated cell, robot = the ``sim`` backend on the fast clock."""
    from cell.hardware import load_driver_config
    from drivers.robot.config import override
    from drivers.robot.sim import SimDriver

    from cell.configs import load_files
    from cell.pipeline.pipeline import stage_parts
    from cell.pipeline.robot import DriverRobot
    from cell.service.app import CellService, build_sim_cell

    parts = stage_parts(load_files(cfg))
    cycle_ms = cfg.sim.dt * 1000.0
    dcfg = override(load_driver_config(cfg.sim.driver), backend="sim", cycle_s=cfg.sim.dt,
                    sim={"realtime": True, "clock_scale": clock_scale,
                         "lost_cycles": cfg.sim.lost_cycles},
                    j519_sim={"cycle_ms": cycle_ms})
    driver = SimDriver(dcfg, robot_limits=parts.robot_limits)  # limits as data, read before streaming
    driver.connect()
    robot = DriverRobot(driver, model=driver.controller)
    stages = build_sim_cell(cfg, parts, robot)
    return CellService(cfg, stages, listen).start()


class Soak:
    def __init__(self, args, svc, client):
        self.args = args
        self.svc = svc
        self.c = client
        self.rng = random.Random(args.seed)
        self.accepted: list[str] = []
        self.status: dict[str, int] = {}
        self.commands: dict[str, int] = {}
        self.refused: dict[str, int] = {}
        self.deadlocks: list[str] = []
        self.no_answer = 0
        self.need_start = False  # set by a reset: auto-start is armed again only by a start
        self.results: queue.Queue = queue.Queue()
        obj = svc.cfg.sim.object
        self.obj, self.demo = obj, f"demo-{obj}"
        client.subscribe("jobs/*/result", self.results.put)

    def query(self, what: str, fn, *a, **k):
        """One API call with a deadline; a call over it is a deadlock, a missing answer a crash."""
        t0 = time.monotonic()
        try:
            return fn(*a, **k)
        except Exception as e:
            from cell.service.errors import RemoteError

            code = e.code if isinstance(e, RemoteError) else None
            if code is None:  # not a named refusal: the service did not answer
                self.no_answer += 1
                if time.monotonic() - t0 >= self.args.query_timeout * 0.9:
                    self.deadlocks.append(f"{what}: no answer in {self.args.query_timeout} s")
            else:
                self.refused[code] = self.refused.get(code, 0) + 1
            return None

    def state(self) -> dict:
        return self.query("state", self.c.state) or {}

    def to_idle(self, timeout: float = 30.0) -> bool:
        """Bring the cell to idle (not held): reset a stop/abort/fault, unhold a hold."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            st = self.state()
            s, held = st.get("state"), st.get("held")
            if s == "idle" and not held:
                if self.need_start:  # stop/abort/fault disarm auto-start: the operator starts again
                    if self.query("start", self.c.command, "start") is None:
                        time.sleep(0.02)
                        continue
                    self.need_start = False
                return True
            if s in ("stopped", "aborted", "fault"):
                if self.query("reset", self.c.command, "reset") is not None:
                    self.need_start = True
            elif s == "held" or (held and s == "idle"):
                self.query("unhold", self.c.command, "unhold")
            time.sleep(0.02)
        self.deadlocks.append(f"cell not back to idle in {timeout} s: {self.state()}")
        return False

    def one(self, i: int) -> None:
        if not self.to_idle():
            return
        job = f"soak-{self.args.seed}-{i:05d}"
        if self.query("submit", self.c.submit, self.obj, self.demo, job) is None:
            return
        self.accepted.append(job)
        t_job = time.monotonic()
        if self.rng.random() < self.args.interrupt:
            cmd = self.rng.choice(COMMANDS)
            time.sleep(self.rng.uniform(0.0, self.args.expected_job_s))
            self.commands[cmd] = self.commands.get(cmd, 0) + 1
            self.query(cmd, self.c.command, cmd)
        deadline = time.monotonic() + self.args.job_timeout_s
        while time.monotonic() < deadline:
            try:
                r = self.results.get(timeout=0.25)
            except queue.Empty:
                st = self.query("job", self.c.job, job) or {}
                if st.get("status") not in (None, "queued", "running"):
                    self.status[st["status"]] = self.status.get(st["status"], 0) + 1
                    return
                cell = self.state()
                if st.get("status") == "queued" and (cell.get("held") or cell.get("state") in
                                                     ("stopped", "aborted", "fault", "held")):
                    self.to_idle()  # a stop/hold before the job started leaves it queued
                elif st.get("status") == "running" and cell.get("state") == "held":
                    # a hold paused the job at a stage boundary: the operator resumes it
                    self.query("unhold", self.c.command, "unhold")
                continue
            if r.get("job") == job:
                self.status[r["status"]] = self.status.get(r["status"], 0) + 1
                if r["status"] == "succeeded":  # the command window follows the job time
                    self.args.expected_job_s += 0.2 * (time.monotonic() - t_job
                                                       - self.args.expected_job_s)
                return
        self.deadlocks.append(f"job {job} not final in {self.args.job_timeout_s} s")
        self.query("abort", self.c.command, "abort")


class MemoryTracer:
    """Diagnosis of memory growth: Python allocations traced from the baseline on, and the
    count of live objects per type (what grows is either here, or native memory)."""

    def __init__(self, frames: int):
        import sys
        import tracemalloc

        self.frames = frames
        if frames:
            tracemalloc.start(frames)
            self.snapshot = tracemalloc.take_snapshot()
        self.counts = self._counts()
        self.blocks = sys.getallocatedblocks()
        self.modules = set(sys.modules)
        self.maps = _smaps_rss()
        self.rss = rss_mb()  # after the last job seen [MB]
        self.threads = _native_thread_names()
        self.job = -1
        self.compiles: list[tuple[int, str]] = []  # (job, function) of every JIT compile
        try:
            from numba.core import event

            tracer = self

            class _Compiles(event.Listener):
                def on_start(self, ev):
                    tracer.compiles.append((tracer.job, str(ev.data.get("dispatcher", ev.data))[:120]))

                def on_end(self, ev):
                    pass

            event.register("numba:compile", _Compiles())
        except ImportError:
            pass

    def after_job(self, i: int, soak: "Soak") -> None:
        """Print what job ``i`` changed: first imports, native threads started or ended, and an
        RSS rise of more than 2 MB (with the thread counts and the soak's tallies)."""
        import sys

        self.job = i + 1
        last, self.rss = self.rss, rss_mb()
        new = sorted(set(sys.modules) - self.modules)
        if new:
            print(f"  job {i}: first imports {new[:12]}{' ...' if len(new) > 12 else ''}", flush=True)
            self.modules |= set(new)
        before, self.threads = self.threads, _native_thread_names()
        if sorted(self.threads) != sorted(before):
            print(f"  job {i}: native threads {sorted(before)} -> {sorted(self.threads)}", flush=True)
        if self.rss - last > 2.0:
            print(f"  job {i}: RSS {last:.0f} -> {self.rss:.0f} MB, {threading.active_count()} "
                  f"threads, {len(self.threads)} native; statuses {soak.status}, "
                  f"commands {soak.commands}", flush=True)

    @staticmethod
    def _counts() -> dict[str, int]:
        import collections
        import gc

        return collections.Counter(type(o).__qualname__ for o in gc.get_objects())

    def progress(self) -> str:
        import sys
        import tracemalloc

        out = f"Python blocks {sys.getallocatedblocks() - self.blocks:+d}"
        if self.frames:
            cur, peak = tracemalloc.get_traced_memory()
            out += f", traced {cur / 2**20:.1f} MB (peak {peak / 2**20:.1f})"
        return out

    def report(self, top: int = 15) -> None:
        import tracemalloc

        print(f"memory: {self.progress()}")
        maps = _smaps_rss()
        grown = sorted(((rss - self.maps.get(k, (0, 0))[1], k, size) for k, (size, rss) in maps.items()),
                       reverse=True)[:8]
        print("memory: mappings grown since the baseline (Rss): " + "; ".join(
            f"{k} ({size / 1024:.0f} MB) {d / 1024:+.1f} MB" for d, k, size in grown if d > 512))
        print(f"memory: JIT compiles after the baseline: {len(self.compiles)}"
              + "".join(f"\n  job {j}: {f}" for j, f in self.compiles[:20]))
        counts = self._counts()
        grown = sorted(((counts[k] - self.counts.get(k, 0), k) for k in counts), reverse=True)
        print("memory: live objects grown since the baseline: "
              + ", ".join(f"{k} {d:+d}" for d, k in grown[:top] if d > 0))
        if not self.frames:
            return
        snap = tracemalloc.take_snapshot().filter_traces(
            [tracemalloc.Filter(False, tracemalloc.__file__)])
        print("memory: Python allocations grown since the baseline (tracemalloc):")
        for st in snap.compare_to(self.snapshot, "traceback")[:top]:
            print(f"  {st.size_diff / 2**20:+.2f} MB in {st.count_diff:+d} blocks")
            for line in st.traceback.format()[-6:]:
                print("     " + line)
        tracemalloc.stop()


def memory_growth(rss: list[float], window: int, rss0: float | None,
                  rss1: float | None) -> dict:
    """Memory growth from the RSS sampled after each job past the warm-up.

    A single sample is a poor baseline: the RSS seen just after a job swings by ~20-30 MB with
    whether that job's last buffers were freed yet. The growth is therefore the median of the
    last ``window`` samples minus the median of the first ``window``; with fewer than
    ``2 * window`` samples, the end minus the start (both after a ``gc.collect``).

    Parameters
    ----------
    rss : list of float
        RSS after each job past the warm-up, in job order [MB].
    window : int
        Jobs per median window.
    rss0, rss1 : float or None
        RSS after the warm-up and at the end, both after ``gc.collect`` [MB].
    """
    out = {"rss_mb": {"after_warmup": rss0, "end": rss1,
                      "max": round(max(rss), 1) if rss else None}}
    if len(rss) >= 2 * window > 0:
        first, last = statistics.median(rss[:window]), statistics.median(rss[-window:])
        out["memory_growth_mb"] = round(last - first, 1)
        out["rss_mb"].update(first_window_median=round(first, 1), last_window_median=round(last, 1),
                             window=window)
    else:
        out["memory_growth_mb"] = None if rss0 is None or rss1 is None else round(rss1 - rss0, 1)
    return out


def _smaps_rss() -> dict[str, tuple[int, int]]:
    """``/proc/self/smaps``: mapping (address range + path) -> (size, Rss) [kB]."""
    out, key, size = {}, None, 0
    for line in Path("/proc/self/smaps").read_text().splitlines():
        head = line.split()
        if head and "-" in head[0] and not head[0].endswith(":"):
            key = head[0] + (" " + head[5] if len(head) > 5 else " [anon]")
        elif head and head[0] == "Size:":
            size = int(head[1])
        elif head and head[0] == "Rss:" and key is not None:
            out[key] = (size, int(head[1]))
    return out


def _native_thread_names() -> list[str]:
    """Names (``comm``) of this process's threads, Python's and native (Rust, OpenMP) alike."""
    out = []
    for t in Path("/proc/self/task").iterdir():
        try:
            out.append((t / "comm").read_text().strip())
        except OSError:
            pass
    return out


def _db_check(db: Path, accepted: list[str]) -> dict:
    con = sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=10.0)
    try:
        rows = dict(con.execute("SELECT id, status FROM jobs").fetchall())
        events = con.execute("SELECT COUNT(*) FROM events").fetchone()[0]
        faults = [json.loads(p) for (p,) in con.execute(
            "SELECT payload FROM events WHERE kind = 'fault'")]
    finally:
        con.close()
    missing = [j for j in accepted if j not in rows]
    not_final = [j for j in accepted if rows.get(j) in ("queued", "running")]
    return {"missing": missing, "not_final": not_final, "events": events, "faults": faults}


def run(args) -> int:
    from cell.service.app import free_tcp_endpoint
    from cell.service.client import CellClient

    cfg = load_all(args.config).cell
    t_start = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="cell-soak-") as tmp:
        db = Path(args.db) if args.db else Path(tmp) / "soak.db"
        if db.exists():
            raise SystemExit(f"--db {db}: the file exists; the soak starts from a new database")
        camera = cfg.sim.camera
        if args.camera_downscale > 1:
            camera = downscaled_camera(camera, args.camera_downscale, Path(tmp))
        cfg = dataclasses.replace(cfg, db=str(db), sim=dataclasses.replace(cfg.sim, seed=args.seed,
                                                                            camera=camera))
        svc = build(cfg, args.clock_scale, free_tcp_endpoint())
        model = svc.stages.robot.model
        try:
            with CellClient(svc.endpoint, cfg.cell_id, None, None, timeout=args.query_timeout) as c:
                c.wait_alive(30.0)
                # the service boots stopped with nobody in control: act as the MES
                c.control("remote")
                c.command("reset")
                c.command("start")
                # one uninterrupted job sets the expected job time (the window for commands)
                t0 = time.perf_counter()
                c.run_job(cfg.sim.object, f"demo-{cfg.sim.object}", job=f"soak-{args.seed}-probe",
                          timeout=args.job_timeout_s)
                args.expected_job_s = time.perf_counter() - t0
                soak = Soak(args, svc, c)
                soak.accepted.append(f"soak-{args.seed}-probe")
                rss0 = None
                rss_after_job: list[float] = []  # after each job past the warm-up [MB]
                tracer = None
                thread_dead = 0
                setpoints = 0
                for i in range(args.jobs):
                    if i == min(args.warmup, args.jobs - 1):
                        import gc

                        gc.collect()
                        rss0 = rss_mb()
                        tracer = MemoryTracer(args.trace_memory) if args.memory_report else None
                    soak.one(i)
                    if rss0 is not None:
                        rss_after_job.append(rss_mb())
                    if tracer:
                        tracer.after_job(i, soak)
                    # The simulated controller's command log is a test instrument (~0.6 MB per
                    # job here), not part of the service: the setpoints are counted, then it is
                    # emptied so the RSS figure is the service's.
                    with model._lock:
                        setpoints += len(model.commands)
                        model.commands.clear()
                        model.stop_times.clear()
                    workers = svc.executor.health()["workers"]  # executor, monitor, journal
                    if not all(w["alive"] for w in workers.values()):
                        thread_dead += 1
                        break
                    if (i + 1) % 50 == 0:
                        st = soak.state()
                        print(f"  {i + 1}/{args.jobs} jobs, {time.perf_counter() - t_start:.0f} s, "
                              f"RSS {rss_mb():.0f} MB, state {st.get('state')}, {soak.status}"
                              + (f", detail {st.get('detail')}, refused {soak.refused}"
                                 if st.get("state") == "fault" else "")
                              + (f", {tracer.progress()}" if tracer else ""),
                              flush=True)
                soak.to_idle()
                import gc

                gc.collect()
                rss1 = rss_mb()
                if tracer:
                    tracer.report()
        finally:
            svc.close()
        check = _db_check(db, soak.accepted)
    wall = time.perf_counter() - t_start
    crash_faults = [f for f in check["faults"] if f.get("code") in ("executor_error", "internal_error")]
    alarms = [a for a in model.stats.alarms if a in ("MOTN-721", "MOTN-722", "MOTN-017")]
    out = {
        "jobs": args.jobs, "clock_scale": args.clock_scale, "seed": args.seed,
        "camera_downscale": args.camera_downscale,
        "wall_s": round(wall, 1), "job_s_ema": round(args.expected_job_s, 3),
        "statuses": soak.status, "commands": soak.commands, "refused": soak.refused,
        "crashes": thread_dead + len(crash_faults),
        "crash_faults": [f.get("message", "")[:200] for f in crash_faults][:5],
        "limit_violations": model.stats.limit_violations + len(alarms),
        "controller_alarms": sorted(set(model.stats.alarms)),
        "lost_rows": len(check["missing"]) + len(check["not_final"]),
        "lost_detail": {"missing": check["missing"][:10], "not_final": check["not_final"][:10]},
        "deadlocks": len(soak.deadlocks), "deadlock_detail": soak.deadlocks[:10],
        "unanswered_queries": soak.no_answer,
        **memory_growth(rss_after_job, args.memory_window, rss0, rss1),
        "setpoints": model.stats.commands, "setpoints_logged": setpoints,
    }
    out["pass"] = (out["crashes"] == 0 and out["limit_violations"] == 0 and out["lost_rows"] == 0
                   and out["deadlocks"] == 0 and (out["memory_growth_mb"] or 0.0) <= 20.0)
    print(f"soak: {args.jobs} jobs in {wall:.0f} s (clock x{args.clock_scale}, sim camera 1/"
          f"{args.camera_downscale} size): {soak.status}; "
          f"commands {soak.commands}")
    print(f"crashes {out['crashes']} (0), limit violations {out['limit_violations']} (0), lost rows "
          f"{out['lost_rows']} (0), deadlocks {out['deadlocks']} (0), memory growth "
          f"{out['memory_growth_mb']} MB (<= 20) -> {'PASS' if out['pass'] else 'FAIL'}")
    if soak.deadlocks:
        print("deadlocks: " + "; ".join(soak.deadlocks[:3]))
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(out, indent=2, default=str))
    return 0 if out["pass"] else 1
