"""``cell bench grasp``: Table 1's protocol — ISF and LfD-ISF on every demonstration whose object
mesh is in the objects folder, both measured in the same run.

Output: a table like Table 1 (per object: E_total and time of each method; averages; the
ISF/LfD median-time ratio), the LfD approach error and, for hand demonstrations, how far the
pads' midpoint lies from the demonstrator's thumb/index tips. ``--json`` gets one record per
(demo, method); a ``<name>.summary.json`` beside it gets the aggregate numbers.
"""

from __future__ import annotations

import contextlib
import gc
import json
import os
import time
from collections import defaultdict
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Callable

import numpy as np

from ..errors import CellError
from cell.config import CELL_YAML
from cell.configs import load_all


def add_arguments(p) -> None:
    p.add_argument("--objects", required=True, help="folder of object meshes (.ply/.stl/.obj, metres)")
    p.add_argument("--demos", required=True, help="folder of demonstration JSON files")
    p.add_argument("--json", help="write one record per (demo, method) here")
    p.add_argument("--png-dir", help="write a picture of every grasp here")
    p.add_argument("--limit", type=int, default=0, help="use only the first N demonstrations (0 = all)")
    p.add_argument("--methods", default="isf,lfd", help="comma-separated subset of isf,lfd")
    p.add_argument("--split", default="all", choices=("tune", "test", "all"),
                   help="demonstrations of this split (config/splits.yaml); every split present is reported")
    p.add_argument("--oracle-every", type=int, default=0,
                   help="for every N-th demo, also search ISF's and dense local starts for the best grasp "
                        "that stays where the human grasped, with an LP lower bound (0 = off); see docs/grasp.md")


def _mesh_index(folder: Path) -> dict[str, Path]:
    out = {}
    for ext in ("*.ply", "*.stl", "*.obj"):
        for f in sorted(folder.glob(ext)):
            out.setdefault(f.stem, f)
    return out


@dataclass(frozen=True)
class BenchMethod:
    """One planner as the benchmark times it.

    ``plan(obj, demo, index) -> (GraspResult, Skill | None)`` is the per-call work and runs
    inside the timed region in full (LfD: the skill extraction, Eq. 1-2, and the plan). Per-object
    work is not here: the benchmark's ``setup`` does it once per object for every method, outside
    the timing (:func:`run_timed`).
    """

    name: str
    plan: Callable


def lfd_method(gripper, cfg) -> BenchMethod:
    from ..grasp.isf import plan_lfd, plan_lfd_hand

    def plan(obj, demo, index):
        if demo.kind == "hand":
            # the skill extraction (Eq. 1-2) and the plan in one call: the same skill and grasp
            # as the two calls below, with the first run compiled through (docs/grasp.md)
            return plan_lfd_hand(obj, gripper, demo.landmarks, demo.handedness, cfg)
        skill = demo.skill(obj, gripper.d1, gripper.d2)  # Eq. 1-2: per call, timed
        return plan_lfd(obj, gripper, skill, cfg), skill

    return BenchMethod("lfd", plan)


def isf_method(gripper, cfg) -> BenchMethod:
    from ..grasp.isf import plan_isf

    def plan(obj, demo, index):
        # the object's clusters are shared (setup); each run orders the starts with its own
        # seed, as independent ISF trials
        return plan_isf(obj, gripper, cfg, order_seed=cfg.isf.seed + index), None

    return BenchMethod("isf", plan)


def object_setup(cfg, gripper) -> Callable:
    """The bench's per-object work (:func:`run_timed`'s ``setup``): every planner's
    (:func:`cell.grasp.isf.prepare_object`), with the gripper, so that the first LfD plan on an
    object does not build its compiled call's arguments inside its timing."""
    from ..grasp.isf import prepare_object

    return lambda obj: prepare_object(obj, cfg, gripper=gripper)


def run_timed(demos, load, setup, methods, split_cfg, gripper, on_result=None):
    """Time every method on every demonstration.

    Parameters
    ----------
    demos : list of Demonstration
    load : callable(name) -> ObjectModel
        Reads an object (not timed, not setup).
    setup : callable(ObjectModel)
        Per-object work shared by every method (trees, clusters): run once per object before any
        method plans on it, timed apart as ``setup_s``, never inside a method's ``time_s``.
    methods : list of BenchMethod
    split_cfg : cell.grasp.demos.SplitConfig
    gripper : ParallelGripper
        For the records' pad centres.
    on_result : callable(demo, obj, method, result, skill), optional

    Returns
    -------
    records : list of dict
        One per (demo, method): ``time_s`` (wall) and ``cpu_time_s`` of ``method.plan`` alone.
    failures : list of dict
    setup_s : dict
        Object name -> seconds of its setup.

    Notes
    -----
    Every timed call starts as a service job does (:func:`cell.service.shell.freeze_startup_heap`):
    what is alive before it (the libraries, the objects, the records so far) is collected once and
    frozen out of the cyclic collector's reach, untimed and outside ``setup_s``. A collection inside
    a call then walks only what that call allocated, the same for every method. Without it the
    generation counts carry over from the previous call and its records, and a collection lands
    inside some calls (4 of 223 LfD calls, up to 9 ms under load; a full one would walk the
    libraries' heap, 0.47 s here; docs/grasp.md). No result changes: the collector frees memory,
    it computes nothing. The heap is given back (:func:`gc.unfreeze`) at the end when nothing was
    frozen before the call.
    """
    from ..grasp.demos import split_of

    objects, setup_s, records, failures = {}, {}, [], []
    with _heap_given_back():
        for i, demo in enumerate(demos):
            if demo.object not in objects:
                obj = load(demo.object)
                t0 = time.perf_counter()
                setup(obj)
                setup_s[demo.object] = time.perf_counter() - t0
                objects[demo.object] = obj
            obj = objects[demo.object]
            split = split_of(demo.name, split_cfg)
            for m in methods:
                gc.collect()  # untimed: the garbage of what ran before, then the heap out of reach
                gc.freeze()
                try:
                    # the CPU clock is read outside the wall-clock window (it is a system call, not a
                    # vDSO read like perf_counter): inside, it would add the same few µs to both methods
                    c0 = time.process_time()
                    t0 = time.perf_counter()
                    res, skill = m.plan(obj, demo, i)
                    elapsed = time.perf_counter() - t0
                    cpu = time.process_time() - c0
                except CellError as e:
                    failures.append({"demo": demo.name, "method": m.name, "split": split, "error": e.code,
                                     "message": e.message})
                    continue
                records.append(_record(demo, m.name, split, res, skill, elapsed, cpu, gripper))
                if on_result is not None:
                    on_result(demo, obj, m.name, res, skill)
    return records, failures, setup_s


@contextlib.contextmanager
def _heap_given_back():
    """Around :func:`run_timed`'s calls: the heap its calls froze (:func:`gc.freeze`) is given back
    (:func:`gc.unfreeze`) at the end, unless something was frozen before it (then that owner's)."""
    frozen_before = gc.get_freeze_count()
    try:
        yield
    finally:
        if frozen_before == 0:
            gc.unfreeze()


def _record(demo, method, split, res, skill, elapsed, cpu, gripper) -> dict:
    from ..grasp.isf import approach_error_deg

    rec = {
        "demo": demo.name,
        "object": demo.object,
        "split": split,
        "method": method,
        "E_total_mm": res.E_total_mm,
        "E_p_mm": res.E_p_mm,
        "E_n": res.E_n,
        "time_s": elapsed,
        "cpu_time_s": cpu,
        "iterations": res.iterations,
        "opening_m": res.opening,
        "gripper2object": res.gripper2object.tolist(),
        "pads": res.pads(gripper),
        "approach_error_deg": approach_error_deg(res, skill) if skill is not None else None,
        "restarts": res.restarts,
        "contact_share": list(res.contact_share),
    }
    if demo.kind == "hand" and demo.landmarks is not None and skill is not None:
        tips = (demo.landmarks[4] + demo.landmarks[8]) / 2
        mid = np.mean([p["center"] for p in rec["pads"]], axis=0)
        rec["pad_mid_to_tips_mm"] = float(np.linalg.norm(mid - tips) * 1e3)
    return rec


def run(args) -> int:
    from ..grasp.demos import load_demos, select_split
    from ..grasp.render import render_grasp
    from ..model.object import load_object

    load_before = os.getloadavg()
    cfg = load_all(CELL_YAML).planner
    split_cfg = load_all(CELL_YAML).splits
    gripper = load_all(CELL_YAML).gripper
    meshes = _mesh_index(Path(args.objects))
    demos = select_split([d for d in load_demos(args.demos) if d.object in meshes], args.split, split_cfg)
    if args.limit:
        demos = demos[: args.limit]
    if not demos:
        raise CellError(f"no demonstration of split {args.split!r} in {args.demos} has its object mesh in {args.objects}")
    makers = {"lfd": lfd_method, "isf": isf_method}
    names = [m.strip() for m in args.methods.split(",") if m.strip()]
    unknown = [m for m in names if m not in makers]
    if unknown:
        raise CellError(f"unknown method(s) {unknown} (isf, lfd)")
    methods = [makers[m](gripper, cfg) for m in names]

    def picture(demo, obj, method, res, skill):
        render_grasp(Path(args.png_dir) / f"{demo.name}_{method}.png", obj, gripper, res.gripper2object, res.opening,
                     skill, title=f"{demo.name} {method.upper()}  E_total {res.E_total_mm:.2f} mm")

    t_start = time.perf_counter()
    records, failures, setup_s = run_timed(demos, lambda name: load_object(meshes[name], load_all(CELL_YAML).planner.object_sampling),
                                           object_setup(cfg, gripper), methods, split_cfg,
                                           gripper, picture if args.png_dir else None)
    summary = summarise(records, failures)
    summary["setup_s"] = {"total": float(sum(setup_s.values())), "per_object": setup_s}
    if args.oracle_every:
        summary["constrained_oracle"] = constrained_oracle(demos[:: args.oracle_every], {}, meshes, gripper, cfg)
    summary["wall_time_s"] = time.perf_counter() - t_start
    summary["objects_dir"], summary["demos_dir"], summary["split"] = str(args.objects), str(args.demos), args.split
    summary["load_average_before"], summary["load_average_after"] = list(load_before), list(os.getloadavg())
    print(format_table(records, summary))
    if args.json:
        out = Path(args.json)
        out.parent.mkdir(parents=True, exist_ok=True)
        _atomic_write(out, records)
        _atomic_write(out.with_name(out.stem + ".summary.json"), summary)
        print(f"wrote {out} ({len(records)} records) and {out.with_name(out.stem + '.summary.json')}")
    return 0 if not failures else 1


def _oracle_starts(init: np.ndarray, spins_deg, tilt_deg: float) -> list[np.ndarray]:
    """Starts around the demonstrated pose: turned about its approach by each spin, and each of
    those tilted by ``tilt_deg`` about gripper x and y both ways."""
    from ..transforms import rotation_from_rotvec

    out = []
    for spin in np.radians(spins_deg):
        s = init.copy()
        s[:3, :3] = rotation_from_rotvec(init[:3, 2] * spin) @ init[:3, :3]
        out.append(s)
        for axis in (0, 1):
            for sign in (1.0, -1.0):
                t = s.copy()
                t[:3, :3] = rotation_from_rotvec(s[:3, axis] * sign * np.radians(tilt_deg)) @ s[:3, :3]
                out.append(t)
    return out


def lower_bound_mean(e: np.ndarray, need_approach: float, need_place: float) -> float:
    """LP lower bound on the mean E_total of any choice of one grasp per demo that meets the
    aggregate targets: a share ``need_approach`` of the demos with the approach within its bound
    (the median target) and a share ``need_place`` with the pads at the demonstrated place.

    Parameters
    ----------
    e : ndarray, shape (N, 4)
        Per demo, the lowest E_total [mm] among candidates that are: 0 both near the approach and
        at the place, 1 at the place only, 2 near the approach only, 3 neither (inf = none).
    """
    from scipy.optimize import linprog

    n = len(e)
    ok = np.isfinite(e)
    cost = np.where(ok, e, 0.0).ravel() / n
    bounds = [(0.0, 1.0 if f else 0.0) for f in ok.ravel()]
    a_eq = np.kron(np.eye(n), np.ones(4))
    app = np.tile([1.0, 0.0, 1.0, 0.0], n)
    place = np.tile([1.0, 1.0, 0.0, 0.0], n)
    res = linprog(cost, A_ub=-np.vstack([app, place]), b_ub=-np.array([need_approach * n, need_place * n]),
                  A_eq=a_eq, b_eq=np.ones(n), bounds=bounds, method="highs")
    return float(res.fun) if res.status == 0 else float("inf")


def constrained_oracle(demos, objects, meshes, gripper, cfg, max_place_mm: float = 25.0,
                       max_approach_deg: float = 5.0, spins_deg=(0, 30, 60, 90, 120, 150),
                       tilt_deg: float = 5.0) -> dict:
    """How good can a grasp *at the demonstrated place* be (docs/grasp.md)?

    For each demonstration the candidates are the LfD-ISF result, every ISF start refined, and
    a dense set of local restarts around the demonstrated pose (turned about the approach,
    tilted, matched to the region or the whole object, with the configured and a 5x weaker
    approach penalty). A candidate is "at the place" when its pad midpoint is within
    ``max_place_mm`` of the demonstrated grasp point (hand demos: the thumb/index-tip midpoint)
    and "near the approach" within ``max_approach_deg``. Reported: the mean of the best
    candidate per demo under both, under each alone, and unconstrained, and the LP lower bound
    (:func:`lower_bound_mean`) for meeting the issue's aggregate targets (approach median and
    90 % at the place) at once.
    """
    from ..grasp.isf import (approach_error_deg, initial_opening, initial_pose_from_skill, isf_initial_poses,
                             plan_lfd, refine)
    from ..model.object import load_object

    weak = replace(cfg, lfd=replace(cfg.lfd, omega=cfg.lfd.omega / 5.0))
    rows, lfd_e = [], []
    for demo in demos:
        obj = objects.get(demo.object) or load_object(meshes[demo.object], load_all(CELL_YAML).planner.object_sampling)
        skill = demo.skill(obj, gripper.d1, gripper.d2)
        lfd = plan_lfd(obj, gripper, skill, cfg)
        init = initial_pose_from_skill(obj, skill)
        cands = [lfd] + [refine(obj, gripper, p, gripper.d_max, cfg, method="isf")
                         for p in isf_initial_poses(obj, gripper, cfg)]
        every = np.arange(len(obj.points))
        for c in (cfg, weak):
            for start in _oracle_starts(init, spins_deg, tilt_deg):
                op = initial_opening(obj, gripper, replace(skill, aperture=None), start, c)
                for target in (None, every):
                    cands.append(refine(obj, gripper, start, op, c, skill=skill, target_indices=target))
        best = np.full(4, np.inf)
        for r in cands:
            if min(r.contact_share) < cfg.isf.min_contact_share:
                continue
            mid = np.mean([q["center"] for q in r.pads(gripper)], axis=0)
            place = np.linalg.norm(mid - skill.grasp_point) * 1e3 <= max_place_mm
            near = approach_error_deg(r, skill) <= max_approach_deg
            k = {(True, True): 0, (True, False): 1, (False, True): 2, (False, False): 3}[(place, near)]
            best[k] = min(best[k], r.E_total_mm)
        rows.append(best)
        lfd_e.append(lfd.E_total_mm)
    if not rows:
        return {}
    e = np.array(rows)
    # "at most this constrained": a candidate meeting more constraints also meets fewer
    both = e[:, 0]
    place = np.fmin(e[:, 0], e[:, 1])
    near = np.fmin(e[:, 0], e[:, 2])
    free = e.min(axis=1)
    need_place = 0.9 if all(d.kind == "hand" for d in demos) else 0.0

    def mean(v):
        ok = np.isfinite(v)
        return (float(v[ok].mean()) if ok.any() else None), float(ok.mean())

    out = {"demos": len(e), "candidates_per_demo": len(cands), "max_place_mm": max_place_mm,
           "max_approach_deg": max_approach_deg, "lfd_E_total_mean_mm": float(np.mean(lfd_e))}
    for key, v in (("both", both), ("place_only", place), ("approach_only", near), ("unconstrained", free)):
        m, share = mean(v)
        out[f"best_{key}_E_total_mean_mm"], out[f"best_{key}_feasible_share"] = m, share
    lb = lower_bound_mean(e, 0.5, need_place)
    out["lower_bound_mean_mm"] = lb if np.isfinite(lb) else None
    print(f"constrained oracle over {len(e)} demos, {len(cands)} candidates each (pads within {max_place_mm:.0f} mm "
          f"of the grasp point / approach within {max_approach_deg:.0f} deg):")
    for key, label in (("both", "both"), ("place_only", "place only"), ("approach_only", "approach only"),
                       ("unconstrained", "neither")):
        m, share = out[f"best_{key}_E_total_mean_mm"], out[f"best_{key}_feasible_share"]
        print(f"  best with {label:13s}: mean {m:.2f} mm (a candidate exists on {100 * share:.0f} %)" if m is not None
              else f"  best with {label:13s}: none")
    print(f"  LP lower bound for approach median <= {max_approach_deg:.0f} deg"
          + (f" and {100 * need_place:.0f} % at the place" if need_place else "")
          + (f": mean E_total >= {lb:.2f} mm" if np.isfinite(lb)
             else ": no choice of these candidates meets them")
          + f" (LfD-ISF here {out['lfd_E_total_mean_mm']:.2f} mm)")
    return out


def _atomic_write(path: Path, data) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=1))
    os.replace(tmp, path)


def summarise_methods(records: list[dict]) -> dict:
    """Aggregate numbers of one set of records (all from one run): per method E_total, time
    median / p99 / mean (wall) and CPU median; LfD's approach error and place share; the
    ISF/LfD median-time ratio."""
    by = defaultdict(list)
    for r in records:
        by[r["method"]].append(r)
    s: dict = {"n_demos": len({r["demo"] for r in records})}
    for m, rs in by.items():
        e = np.array([r["E_total_mm"] for r in rs])
        t = np.array([r["time_s"] for r in rs])
        c = np.array([r["cpu_time_s"] for r in rs])
        s[m] = {"n": len(rs), "E_total_mean_mm": float(e.mean()), "E_total_median_mm": float(np.median(e)),
                "time_median_s": float(np.median(t)), "time_p99_s": float(np.percentile(t, 99)),
                "time_mean_s": float(t.mean()), "cpu_time_median_s": float(np.median(c))}
    if "lfd" in by:
        ae = [r["approach_error_deg"] for r in by["lfd"]]
        s["lfd"]["approach_error_median_deg"] = float(np.median(ae))
        tips = [r["pad_mid_to_tips_mm"] for r in by["lfd"] if "pad_mid_to_tips_mm" in r]
        if tips:
            s["lfd"]["pad_mid_to_tips_median_mm"] = float(np.median(tips))
            s["lfd"]["share_within_25mm"] = float(np.mean(np.array(tips) <= 25.0))
    if "lfd" in by and "isf" in by:
        s["isf_lfd_median_time_ratio"] = s["isf"]["time_median_s"] / s["lfd"]["time_median_s"]
        s["lfd_isf_mean_E_ratio"] = s["lfd"]["E_total_mean_mm"] / s["isf"]["E_total_mean_mm"]
    return s


def summarise(records: list[dict], failures: list[dict]) -> dict:
    """Aggregate numbers of a grasp benchmark run: over all records (top level, as before) and
    per split (``splits``: tune, test, and unsplit when present), all from this one run."""
    s = summarise_methods(records)
    s["failures"] = failures
    s["splits"] = {}
    for split in ("tune", "test", "unsplit"):
        rs = [r for r in records if r.get("split") == split]
        if rs:
            s["splits"][split] = summarise_methods(rs)
    return s


def _summary_lines(label: str, summary: dict) -> list[str]:
    lines = []
    for m in ("isf", "lfd"):
        if m in summary:
            x = summary[m]
            lines.append(f"{label}{m.upper()}: median time {x['time_median_s'] * 1e3:.2f} ms, p99 {x['time_p99_s'] * 1e3:.2f} ms "
                         f"(CPU median {x['cpu_time_median_s'] * 1e3:.2f} ms), E_total mean {x['E_total_mean_mm']:.3f} mm, "
                         f"median {x['E_total_median_mm']:.3f} mm (n={x['n']})")
    if "lfd" in summary and "approach_error_median_deg" in summary["lfd"]:
        x = summary["lfd"]
        line = f"{label}LfD approach error median {x['approach_error_median_deg']:.2f} deg"
        if "share_within_25mm" in x:
            line += (f"; pad midpoint to thumb/index-tip midpoint median {x['pad_mid_to_tips_median_mm']:.1f} mm, "
                     f"within 25 mm on {100 * x['share_within_25mm']:.1f} % of demos")
        lines.append(line)
    if "isf_lfd_median_time_ratio" in summary:
        lines.append(f"{label}ISF/LfD median-time ratio {summary['isf_lfd_median_time_ratio']:.2f}; "
                     f"LfD/ISF mean E_total ratio {summary['lfd_isf_mean_E_ratio']:.3f}")
    return lines


def format_table(records: list[dict], summary: dict) -> str:
    """Table 1 layout: per object, E_total [mm] and t [s] of each method, then averages."""
    per = defaultdict(lambda: defaultdict(list))
    for r in records:
        per[r["object"]][r["method"]].append(r)
    lines = [f"{'object':28s} {'n':>3s} {'ISF E_total':>11s} {'ISF t':>8s} {'LfD E_total':>11s} {'LfD t':>8s}",
             f"{'':28s} {'':>3s} {'(mm)':>11s} {'(s)':>8s} {'(mm)':>11s} {'(s)':>8s}"]

    def cell(rs, key):
        return f"{np.mean([r[key] for r in rs]):.3f}" if rs else "-"

    for name in sorted(per):
        d = per[name]
        n = max(len(d.get("isf", [])), len(d.get("lfd", [])))
        lines.append(f"{name:28s} {n:3d} {cell(d.get('isf'), 'E_total_mm'):>11s} {cell(d.get('isf'), 'time_s'):>8s} "
                     f"{cell(d.get('lfd'), 'E_total_mm'):>11s} {cell(d.get('lfd'), 'time_s'):>8s}")
    allm = defaultdict(list)
    for r in records:
        allm[r["method"]].append(r)
    lines.append(f"{'Average (all demos)':28s} {summary['n_demos']:3d} {cell(allm.get('isf'), 'E_total_mm'):>11s} "
                 f"{cell(allm.get('isf'), 'time_s'):>8s} {cell(allm.get('lfd'), 'E_total_mm'):>11s} {cell(allm.get('lfd'), 'time_s'):>8s}")
    lines += _summary_lines("", summary)
    for split in ("tune", "test", "unsplit"):
        sub = summary.get("splits", {}).get(split)
        lines.append(f"-- split {split}: " + (f"{sub['n_demos']} demos" if sub else "no demonstrations in this run"))
        if sub:
            lines += _summary_lines(f"[{split}] ", sub)
    if "setup_s" in summary:
        lines.append(f"per-object setup (trees, ISF clusters; outside every timed plan): "
                     f"{summary['setup_s']['total']:.2f} s over {len(summary['setup_s']['per_object'])} objects")
    if "load_average_before" in summary:
        lines.append("load average (1/5/15 min) before " + "/".join(f"{x:.2f}" for x in summary["load_average_before"])
                     + ", after " + "/".join(f"{x:.2f}" for x in summary["load_average_after"]))
    if summary.get("failures"):
        lines.append(f"failures: {len(summary['failures'])} (see the summary JSON)")
    return "\n".join(lines)
