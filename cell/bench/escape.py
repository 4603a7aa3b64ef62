"""``cell bench escape``: paper Table 2 — internal grasps from random initial poses near the hole,
with and without collision avoidance; collision-free optimal grasps out of ``--samples`` and the
median escape computation time.

Objects: the parts of ``--objects`` (an ``industrial``-style folder with ``manifest.json`` giving
the holes) whose hole the closed finger pair can enter, plus (``--parametric``, default on) the
project's parametric gear, water valve, water pipe and jig (:mod:`cell.collision.parametric`).
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
from cell.config import CELL_YAML
from cell.configs import load_all


def add_arguments(p) -> None:
    p.add_argument("--objects", default=None, help="folder with meshes + manifest.json (internal_grasp entries)")
    p.add_argument("--samples", type=int, default=20)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", default=None, help="write the per-object records here")
    p.add_argument("--no-parametric", action="store_true", help="skip the parametric parts")
    p.add_argument("--only", default=None, help="comma-separated object names to run")


def hole_frame(obj, hole: dict) -> tuple[np.ndarray, np.ndarray, float, float]:
    """(axis pointing out of the mouth (3,), mouth centre (3,), diameter [m], usable depth [m])."""
    ax = np.asarray(hole.get("hole_axis_object_frame", [0, 0, 1]), float)
    ax /= np.linalg.norm(ax)
    side = hole.get("open_side", "+z")
    a = -ax if side.startswith("-") else ax
    c = np.asarray(hole.get("hole_centre_m", [0, 0, 0]), float)
    mouth = hole.get("mouth_coord_along_axis_m")
    if mouth is None:
        s = obj.points @ a
        mouth_pt = c - (c @ a) * a + a * float(s.max())
    else:
        mouth_pt = c - (c @ ax) * ax + ax * float(mouth)
    d = float(hole["hole_diameter_mm"]) / 1e3
    usable = float(hole.get("usable_length_mm") or 10.0) / 1e3
    return a, mouth_pt, d, usable


def hole_region(obj, a: np.ndarray, mouth: np.ndarray, diameter: float, usable: float) -> np.ndarray:
    """Indices of the object's points on the inner wall of the hole (the demonstrated region)."""
    rel = obj.points - mouth
    depth = -(rel @ a)
    radial = rel + np.outer(depth, a)
    rr = np.linalg.norm(radial, axis=1)
    inward = np.einsum("ij,ij->i", obj.normals, radial / np.maximum(rr[:, None], 1e-9)) < -0.5
    sel = (depth >= 0) & (depth <= usable) & (rr <= diameter / 2 + 0.003) & inward
    return np.flatnonzero(sel)


def random_pose(rng, a, mouth, diameter, depth, max_tilt_rad, lateral):
    """A gripper pose near the hole: approach -a tilted up to ``max_tilt_rad``, random spin, pad
    centre ``U(0, 2·depth)`` inside the mouth and up to ``lateral`` off the axis."""
    from ..transforms import rotation_from_rotvec

    z = -a
    tmp = np.array([1.0, 0, 0]) if abs(z[0]) < 0.9 else np.array([0, 1.0, 0])
    x = np.cross(tmp, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    base = np.column_stack([x, y, z])
    spin = rotation_from_rotvec(z * rng.uniform(0, 2 * np.pi))
    axis = rng.normal(size=3)
    axis -= (axis @ z) * z
    axis /= np.linalg.norm(axis)
    tilt = rotation_from_rotvec(axis * rng.uniform(0, max_tilt_rad))
    pose = np.eye(4)
    pose[:3, :3] = tilt @ spin @ base
    off = rng.normal(size=3)
    off -= (off @ a) * a
    off *= rng.uniform(0, lateral) / max(np.linalg.norm(off), 1e-12)
    pose[:3, 3] = mouth - a * rng.uniform(0.0, 2 * depth) + off
    return pose


def internal_objects(objects_dir: str | None, parametric: bool):
    """[(name, ObjectModel, hole dict, kind)] for the benchmark; kind "real" or "parametric"."""
    from ..model.object import ObjectModel

    sampling = load_all(CELL_YAML).planner.object_sampling
    out = []
    if objects_dir:
        d = Path(objects_dir)
        man = json.loads((d / "manifest.json").read_text())
        for o in man["objects"]:
            if "internal_grasp" not in o:
                continue
            obj = ObjectModel.from_mesh(d / o["file"], sampling, name=o["name"])
            out.append((o["name"], obj, o["internal_grasp"], "real"))
    if parametric:
        from ..collision.parametric import PARTS

        for name, (build, hole) in PARTS.items():
            out.append((name, ObjectModel.from_trimesh(build(), name, sampling), hole, "parametric"))
    return out


def run_object(name, obj, hole, gripper, plan_cfg, ccfg, samples, seed, log=print) -> dict:
    from ..collision.errors import BoreTooTight, CollisionError
    from ..collision.planner import CollisionScene, bore_entry, floor_under, plan_collision_free
    from ..grasp.isf import prepare_object
    from ..grasp.skill import Skill

    a, mouth, diam, usable = hole_frame(obj, hole)
    t = gripper.config.finger
    closed = gripper.entry_diameter  # the closed finger pair's cross-section across the bore
    rec = {"object": name, "samples": samples, "hole_diameter_m": diam, "usable_depth_m": usable}
    if closed >= diam:
        rec.update(skipped=f"hole_too_small: closed finger pair {closed*1e3:.1f} mm across >= hole {diam*1e3:.1f} mm")
        log(f"{name}: skipped ({rec['skipped']})")
        return rec
    idx = hole_region(obj, a, mouth, diam, usable)
    if len(idx) < 10:
        rec.update(skipped="hole region not found on the surface samples")
        return rec
    skill = Skill.from_region(obj, idx, -a, internal=True)
    floor = floor_under(obj, a, ccfg.floor.clearance) if ccfg.floor.enabled else None
    t0 = time.perf_counter()
    prepare_object(obj, plan_cfg)  # the planner's per-object work, as in cell bench grasp
    scene = CollisionScene(obj, gripper, ccfg, floor)
    rec["decomposition"] = scene.report.to_dict()
    rec["setup_s"] = time.perf_counter() - t0
    # The planner's own bore gate (collision.yaml internal.refuse_tight_bore, BoreTooTight): a part
    # it refuses is reported as refused, by name, with the planner's error; its samples are still
    # run with the gate off so that the escape timing over all parts stays measurable
    # (summarise: all parts and the admitted parts, apart).
    entry = bore_entry(scene, idx, -a)
    rec["bore_entry"] = entry.record()
    if ccfg.internal.refuse_tight_bore and not entry.ok:
        pose0 = random_pose(np.random.default_rng(seed), a, mouth, diam, min(ccfg.internal.depth, usable),
                            np.radians(15), 0.25 * diam)
        try:
            plan_collision_free(scene, plan_cfg, pose0, gripper.opening_range(True)[0], internal=True, avoid=True,
                                strict=False, skill=skill)
            rec["refused"] = None  # the gate said no but the planner did not refuse: a bug, shown as such
        except BoreTooTight as e:
            rec["refused"] = f"{e.code}: {e.message}"
        scene.cfg = replace(ccfg, internal=replace(ccfg.internal, refuse_tight_bore=False))
    rng = np.random.default_rng(seed)
    depth = min(ccfg.internal.depth, usable)
    o_min = gripper.d_min + 2 * t.thickness
    inits = []
    for _ in range(samples):
        pose = random_pose(rng, a, mouth, diam, depth, np.radians(15), 0.25 * diam)
        opening = rng.uniform(o_min, max(o_min, diam - 0.004))
        inits.append((pose, opening))
    for mode, avoid in (("without_avoidance", False), ("with_avoidance", True)):
        grasps = []
        for pose, opening in inits:
            try:
                sg = plan_collision_free(scene, plan_cfg, pose, opening, internal=True, avoid=avoid,
                                         strict=False, skill=skill)
                r = sg.record(gripper)
            except CollisionError as e:
                r = {"gripper2object": pose.tolist(), "opening_m": opening, "pads": [], "collision_free": False,
                     "force_closure": False, "reason": f"{e.code}: {e.message}"}
            grasps.append(r)
        rec[mode] = count_outcomes(grasps)
        if avoid:
            rec.update(escape_time_stats(grasps))
    if "refused" in rec:
        log(f"{name}: refused by the planner ({rec['refused']}); with the gate off:")
    log(f"{name}: with {rec['with_avoidance']['success']}/{samples}  without {rec['without_avoidance']['success']}/{samples}"
        f"  escape median {_ms(rec['escape_time_median_s'])} ms over {rec['escape_calls']} calls, "
        f"{_ms(rec['escape_nonzero_time_median_s'])} ms over the {rec['escape_nonzero_calls']} non-zero escapes")
    return rec


def _ms(t) -> str:
    return "-" if t is None else f"{t * 1e3:.1f}"


def count_outcomes(grasps: list[dict]) -> dict:
    """Success accounting of one mode over its grasp records (each given its ``success``).

    Success = collision-free (object + floor), force closure, and an optimal grasp (a converged
    fit with both pads in contact, not only an escaped pose); a record without ``optimal`` (a
    failed plan) is not optimal.
    """
    for g in grasps:
        g["success"] = bool(g["collision_free"] and g["force_closure"] and g.get("optimal", False))
    return {"success": int(sum(g["success"] for g in grasps)), "grasps": grasps,
            "collision_free": int(sum(bool(g["collision_free"]) for g in grasps)),
            "force_closure": int(sum(bool(g["force_closure"]) for g in grasps))}


def escape_time_stats(grasps: list[dict]) -> dict:
    """Escape timing over the grasp records of one mode: the median over all escape calls and,
    separately, over the non-zero escapes (the gripper overlapped and had to move; a call that
    finds the pose already free is cheap and would dilute the median)."""
    times, nonzero, cpu_nonzero = [], [], []
    for g in grasps:
        lengths = g.get("escape_lengths_m", [])
        cpu = g.get("escape_cpu_times_s", [None] * len(lengths))
        for t, length, c in zip(g.get("escape_times_s", []), lengths, cpu):
            times.append(t)
            if length > 0.0:
                nonzero.append(t)
                if c is not None:
                    cpu_nonzero.append(c)
    return {"escape_calls": len(times), "escape_time_median_s": float(np.median(times)) if times else None,
            "escape_nonzero_calls": len(nonzero),
            "escape_nonzero_time_median_s": float(np.median(nonzero)) if nonzero else None,
            "escape_nonzero_cpu_time_median_s": float(np.median(cpu_nonzero)) if cpu_nonzero else None,
            "escape_times_s": times, "escape_nonzero_times_s": nonzero, "escape_nonzero_cpu_times_s": cpu_nonzero}


def _timing(ran: list[dict], prefix: str = "") -> dict:
    """Escape medians pooled over the records ``ran`` (all calls, the non-zero escapes, their CPU
    time, and per kind), keys prefixed with ``prefix``."""
    all_t = [t for r in ran for t in r["escape_times_s"]]
    nz = [t for r in ran for t in r["escape_nonzero_times_s"]]
    out = {"escape_calls": len(all_t), "escape_time_median_s": float(np.median(all_t)) if all_t else None,
           "escape_nonzero_calls": len(nz), "escape_nonzero_time_median_s": float(np.median(nz)) if nz else None}
    nz_cpu = [t for r in ran for t in r.get("escape_nonzero_cpu_times_s", [])]
    out["escape_nonzero_cpu_time_median_s"] = float(np.median(nz_cpu)) if nz_cpu else None
    for kind in ("real", "parametric"):
        k_nz = [t for r in ran if r.get("kind") == kind for t in r["escape_nonzero_times_s"]]
        out[f"{kind}_escape_nonzero_time_median_s"] = float(np.median(k_nz)) if k_nz else None
        out[f"{kind}_escape_nonzero_calls"] = len(k_nz)
        k_cpu = [t for r in ran if r.get("kind") == kind for t in r.get("escape_nonzero_cpu_times_s", [])]
        out[f"{kind}_escape_nonzero_cpu_time_median_s"] = float(np.median(k_cpu)) if k_cpu else None
    return {prefix + k: v for k, v in out.items()}


def summarise(records: list[dict]) -> dict:
    """Aggregate escape numbers over the objects that ran (one run): over all of them (the parts
    the planner's bore gate refuses run with the gate off, ``refused`` in their record) and, as
    ``admitted_*``, over the parts the planner admits."""
    ran = [r for r in records if "skipped" not in r]
    admitted = [r for r in ran if "refused" not in r]
    out = {"objects": len(ran), "skipped": [r["object"] for r in records if "skipped" in r],
           "refused": [r["object"] for r in ran if "refused" in r], "admitted_objects": len(admitted),
           "setup_s": float(sum(r.get("setup_s", 0.0) for r in ran))}
    out.update(_timing(ran))
    out.update(_timing(admitted, "admitted_"))
    return out


def run(args) -> int:

    load_before = os.getloadavg()
    gripper = load_all(CELL_YAML).gripper
    plan_cfg = load_all(CELL_YAML).planner
    ccfg = load_all(CELL_YAML).collision
    objs = internal_objects(args.objects, not args.no_parametric)
    if args.only:
        keep = set(args.only.split(","))
        objs = [o for o in objs if o[0] in keep]
    records = []
    for name, obj, hole, kind in objs:
        rec = run_object(name, obj, hole, gripper, plan_cfg, ccfg, args.samples, args.seed)
        rec["kind"] = kind
        records.append(rec)
    summary = summarise(records)
    summary["load_average_before"], summary["load_average_after"] = list(load_before), list(os.getloadavg())
    for p, what in (("", f"escape: all {summary['objects']} internal-grasp objects"
                         + (f" (the {len(summary['refused'])} refused run with the bore gate off)" if summary["refused"] else "")),
                    ("admitted_", f"escape: the {summary['admitted_objects']} objects the planner admits"
                     + (f" (refused: {', '.join(summary['refused'])})" if summary["refused"] else ""))):
        print(f"{what}; median escape time "
              f"{_ms(summary[p + 'escape_time_median_s'])} ms over {summary[p + 'escape_calls']} calls; over the "
              f"{summary[p + 'escape_nonzero_calls']} non-zero escapes {_ms(summary[p + 'escape_nonzero_time_median_s'])} ms "
              f"(real parts {_ms(summary[p + 'real_escape_nonzero_time_median_s'])} ms over "
              f"{summary[p + 'real_escape_nonzero_calls']}, parametric {_ms(summary[p + 'parametric_escape_nonzero_time_median_s'])} ms over "
              f"{summary[p + 'parametric_escape_nonzero_calls']}); CPU time median over the non-zero escapes "
              f"{_ms(summary[p + 'escape_nonzero_cpu_time_median_s'])} ms (real parts "
              f"{_ms(summary[p + 'real_escape_nonzero_cpu_time_median_s'])}, parametric "
              f"{_ms(summary[p + 'parametric_escape_nonzero_cpu_time_median_s'])})")
    print(f"per-object setup (sphere decomposition, trees; outside the escape timing): {summary['setup_s']:.2f} s; "
          "splits: none (random starts around each hole, no demonstrations)")
    for r in records:
        if "skipped" in r:
            print(f"  {r['object']:22s} skipped: {r['skipped']}")
        elif "refused" in r:
            print(f"  {r['object']:22s} REFUSED by the planner: {r['refused']}; with the gate off: "
                  f"with {r['with_avoidance']['success']:2d}/{r['samples']}  without {r['without_avoidance']['success']:2d}/{r['samples']}, "
                  f"{r['escape_nonzero_calls']} non-zero escapes")
        else:
            print(f"  {r['object']:22s} with {r['with_avoidance']['success']:2d}/{r['samples']}  "
                  f"without {r['without_avoidance']['success']:2d}/{r['samples']}")
    print("load average (1/5/15 min) before " + "/".join(f"{x:.2f}" for x in summary["load_average_before"])
          + ", after " + "/".join(f"{x:.2f}" for x in summary["load_average_after"]))
    if args.json:
        out = Path(args.json)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(records, indent=1))
        out.with_name(out.stem + ".summary.json").write_text(json.dumps(summary, indent=1))
    return 0
