"""``cell bench motion``: IK and trajectory timings, and a streaming run against the J519
simulator on loopback (jitter, late/missing packets, limit violations).

The simulator runs in its own process (as it would on a separate controller), the driver in
this one. IK and trajectory timings come from ``cell.motion.bench_parts`` (``bench_ik``,
``bench_trajectory``) when that module exists, else from a local measurement of
``Kinematics.ik`` and Ruckig planning.
"""

from __future__ import annotations

import gc
import json
import multiprocessing as mp
import time
from pathlib import Path

import numpy as np
from cell.config import CELL_YAML
from cell.configs import load_all

TARGETS = {"ik_median_us": 50.0, "limit_violations": 0, "late_packets": 0, "p99_jitter_ms": 1.0}


def add_arguments(p) -> None:
    p.add_argument("--json", default=None, help="write the results here")
    p.add_argument("--duration", type=float, default=60.0, help="streaming run length [s]")
    p.add_argument("--cycle-ms", type=float, default=8.0, help="controller cycle (8 or 4)")
    p.add_argument("--ik-samples", type=int, default=2000, help="IK calls to time")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--rt-priority", type=int, default=0,
                   help="SCHED_FIFO priority for the simulator process and the streaming "
                        "driver if permitted (0: normal scheduling)")


def _sim_process(cycle_ms: float, port_q, stop_evt, stats_q, rt_priority: int) -> None:
    from drivers.robot.j519_sim import J519Simulator
    from drivers.robot.timing import set_realtime_priority

    set_realtime_priority(rt_priority)
    sim = J519Simulator(load_all(CELL_YAML).driver.j519_sim, host="127.0.0.1", port=0,
                        cycle_ms=cycle_ms)
    port_q.put(sim.bind()[1])
    sock = sim._sock
    while not stop_evt.is_set():
        now = sim.ticker.wait(sock, sim._drain)
        sim._drain()
        sim._send(sim.model.tick(now))
    s = sim.model.stats
    stats_q.put({"tick_times": list(sim.ticker.tick_times), "skipped": sim.ticker.skipped,
                 "underrun_ticks": s.underrun_ticks, "limit_violations": s.limit_violations,
                 "alarms": s.alarms, "commands": s.commands, "statuses": s.statuses_sent})
    sim.close()


def _bench_ik(n: int, seed: int) -> dict:
    try:
        from cell.motion.bench_parts import bench_ik
    except ImportError:
        bench_ik = None
    if bench_ik is not None:
        return {"source": "cell.motion.bench_parts.bench_ik", **bench_ik(seed=seed)}
    from cell.motion.kinematics import Kinematics

    kin = Kinematics(load_all(CELL_YAML).robot)
    rng = np.random.default_rng(seed)
    lo = np.radians([-150, -60, -40, -170, -110, -300])
    hi = np.radians([150, 120, 150, 170, 110, 300])
    qs = rng.uniform(lo, hi, size=(n, 6))
    poses = [kin.flange2base(q) for q in qs]
    times, ok = [], 0
    for q, T in zip(qs, poses):
        t0 = time.perf_counter()
        try:
            kin.ik(T, q_ref=q)
            ok += 1
        except Exception:  # unreachable samples still cost a call
            pass
        times.append(time.perf_counter() - t0)
    t = np.array(times) * 1e6
    return {"source": "local Kinematics.ik", "n": n, "solved": ok,
            "median_us": float(np.median(t)), "p99_us": float(np.percentile(t, 99))}


def _bench_trajectory(seed: int, cycle_s: float) -> dict:
    try:
        from cell.motion.bench_parts import bench_trajectory
    except ImportError:
        bench_trajectory = None
    if bench_trajectory is not None:
        return {"source": "cell.motion.bench_parts.bench_trajectory (plan_grasp_motion)",
                **bench_trajectory(seed=seed, dt=cycle_s)}
    from drivers.robot.moves import plan_wire_move
    from drivers.robot.wire import AxisLimits

    s = load_all(CELL_YAML).driver.j519_sim
    lim = AxisLimits.make(s.vel_deg_s, s.acc_deg_s2, s.jerk_deg_s3).scaled(0.72)
    rng = np.random.default_rng(seed)
    times = []
    for _ in range(50):
        a, b = rng.uniform(-90, 90, size=(2, 6))
        t0 = time.perf_counter()
        plan_wire_move(a, b, lim, cycle_s, 1.0)
        times.append(time.perf_counter() - t0)
    t = np.array(times) * 1e3
    return {"source": "local Ruckig joint move (sampled)", "n": len(t),
            "median_ms": float(np.median(t)), "p99_ms": float(np.percentile(t, 99))}


def _stream(duration: float, cycle_ms: float, seed: int, rt_priority: int = 0) -> dict:
    from cell.hardware import robot_limits
    from drivers.robot.config import override
    from drivers.robot.moves import plan_move
    from drivers.robot.stream_motion import J519Driver
    from drivers.robot.timing import interval_stats, set_realtime_priority

    ctx = mp.get_context("spawn")
    port_q, stats_q, stop_evt = ctx.Queue(), ctx.Queue(), ctx.Event()
    proc = ctx.Process(target=_sim_process, args=(cycle_ms, port_q, stop_evt, stats_q, rt_priority),
                       daemon=True)
    proc.start()
    port = port_q.get(timeout=30)
    rt = set_realtime_priority(rt_priority)
    # The IK/trajectory runs above leave many objects; a full collection in the middle of the
    # stream would pause this process for tens of ms. Freeze them out of the collector.
    gc.collect()
    gc.freeze()
    cfg = override(load_all(CELL_YAML).driver, backend="stream_motion", cycle_s=cycle_ms / 1000.0,
                   stream_motion={"host": "127.0.0.1", "port": port})
    cycle = cfg.cycle_s
    d = J519Driver(cfg, robot_limits=robot_limits(load_all(CELL_YAML)))  # limits as data, read before streaming
    rng = np.random.default_rng(seed)
    intervals, late, missing, moves, cmds, errors = [], 0, 0, 0, 0, []
    t_end = time.perf_counter() + duration
    d.connect()
    try:
        home = d.wire_joints()
        while time.perf_counter() < t_end:
            goal = home + rng.uniform(-60, 60, size=6) * [1, 0.5, 0.5, 1, 0.5, 1]
            try:
                r = d.execute(plan_move(d, d.wire_joints(), goal, speed=rng.uniform(0.3, 1.0)))
            except Exception as e:  # a fault is a result of the benchmark, not a crash
                errors.append(f"{type(e).__name__}: {e}")
                d.reset()
                continue
            moves += 1
            cmds += r.commands_sent
            intervals.append(r.status_intervals_s)
            late += r.late_statuses
            missing += r.missing_statuses
        d.execute(plan_move(d, d.wire_joints(), home))
    finally:
        d.disconnect()
        stop_evt.set()
    sim = stats_q.get(timeout=30)
    proc.join(timeout=10)
    iv = np.concatenate(intervals) if intervals else np.zeros(0)
    arr = interval_stats(np.concatenate([[0.0], np.cumsum(iv)]), cycle).to_ms()
    ticks = interval_stats(sim["tick_times"], cycle).to_ms()
    if rt:
        import os

        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    return {"duration_s": duration, "cycle_ms": cycle_ms, "rt_priority": rt_priority if rt else 0,
            "moves": moves, "commands": cmds,
            "status_arrival": arr, "sim_ticks": ticks, "late_packets": int(late),
            "missing_packets": int(missing), "sim_underrun_ticks": sim["underrun_ticks"],
            "sim_skipped_ticks": sim["skipped"], "limit_violations": sim["limit_violations"],
            "alarms": sim["alarms"], "driver_errors": errors}


def run(args) -> int:
    cycle_s = args.cycle_ms / 1000.0
    ik = _bench_ik(args.ik_samples, args.seed)
    traj = _bench_trajectory(args.seed, cycle_s)
    stream = _stream(args.duration, args.cycle_ms, args.seed, args.rt_priority)
    p99_jitter = max(stream["status_arrival"]["p99_abs_jitter_ms"],
                     stream["sim_ticks"]["p99_abs_jitter_ms"])
    checks = {
        "ik_median_us<=50": ik.get("median_us", float("inf")) <= TARGETS["ik_median_us"],
        "limit_violations==0": stream["limit_violations"] == 0,
        "late_packets==0": stream["late_packets"] == 0 and stream["missing_packets"] == 0,
        "p99_jitter_ms<=1": p99_jitter <= TARGETS["p99_jitter_ms"],
    }
    out = {"ik": ik, "trajectory": traj, "stream": stream, "p99_jitter_ms": p99_jitter,
           "targets": checks}
    print(f"IK median {ik.get('median_us', float('nan')):.1f} us/call ({ik.get('source', 'bench_parts')})")
    print(f"trajectory generation median {traj.get('median_ms', float('nan')):.3f} ms "
          f"({traj.get('source', 'bench_parts')})")
    sa, st = stream["status_arrival"], stream["sim_ticks"]
    print(f"streaming {stream['duration_s']:.0f} s at {1000 / args.cycle_ms:.0f} Hz "
          f"(SCHED_FIFO {stream['rt_priority'] or 'off'}): "
          f"{stream['moves']} moves, {stream['commands']} commands")
    print(f"  status arrival interval p50 {sa['p50_ms']:.3f} ms p99 {sa['p99_ms']:.3f} ms "
          f"max {sa['max_ms']:.3f} ms, |jitter| p99 {sa['p99_abs_jitter_ms']:.3f} ms")
    print(f"  sim tick interval      p50 {st['p50_ms']:.3f} ms p99 {st['p99_ms']:.3f} ms "
          f"max {st['max_ms']:.3f} ms, |jitter| p99 {st['p99_abs_jitter_ms']:.3f} ms")
    print(f"  late {stream['late_packets']}, missing {stream['missing_packets']}, "
          f"sim underruns {stream['sim_underrun_ticks']}, limit violations "
          f"{stream['limit_violations']}, alarms {stream['alarms']}, errors "
          f"{len(stream['driver_errors'])}")
    print("targets: " + ", ".join(f"{k} {'ok' if v else 'MISSED'}" for k, v in checks.items()))
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(out, indent=2))
    return 0
