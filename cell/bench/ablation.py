"""``cell bench ablation``: paper Table 3 in simulation with a floor, judged by the planner's own
checks. Superseded as Table 3 by ``cell bench pick --methods m3,lfd,m1,m2,isf`` (issue 13), which
judges every method by physics (held through the lift, the 90 deg turn and a 2 s hold) and
removes what this bench decides by construction: its Method 3 contains Method 2 through the
region fallback (reported here as ``success_on_region``; in ``bench pick`` the fallback is its own
row, ``lfd``), its Method 2 keeps the grasp-point anchor, the region-derived closing axis and the
region width (``bench pick`` ``m2`` has none of them), its Method 1 is spun about a closing axis
taken from the region normals (``bench pick`` ``m1`` samples its approach ISF-style over the
region), and its samples reuse 3 demonstrations with a 2 mm / 3 deg jitter (``bench pick`` draws
independent (demo, placement) pairs). Kept for its planner-side diagnostics.

Original description: paper Table 3 — Method 1 (contact region
only), Method 2 (approach direction only), Method 3 (both), on external grasps (hand or operator
demonstrations of ``--demos`` on the meshes of ``--objects``) and internal grasps (the parametric
internal-grasp parts, optionally the real parts of ``--internal-objects``; Methods 1 and 3 only,
as in the paper: an internal grasp needs the marked hole).

What each method knows (the rest is taken away, not only switched off in the fit):

* Method 3: the demonstration's start (hand-plane pose at the grasp point, demonstrated
  aperture), pads matched to the contact region, approach penalty (Eq. 5).
* Method 1: the contact region and the grasp point, no approach: the start is the demonstrated
  closing axis through the grasp point with the approach turned by a random angle about it
  (seeded, the same for every run of the sample), no approach penalty.
* Method 2: the approach, no contact region (``plan_lfd(use_region=False)``): the same start and
  opening as Method 3 (the demonstrated hand pose), pads matched to the whole object.

All three get the same samples: sample ``k`` uses demonstration ``k mod n`` with the same jitter
(2 mm, 3 deg, for reused demonstrations); Method 1 additionally gets its random spin. Every
method runs through the same Fig. 1 collision loop (object + floor), with the same restart
budget; its restarts stay over the region the pads are matched to, i.e. the contact region for
Methods 1 and 3 and the whole object for Method 2 (``cell.collision.planner.resample_starts``).
The floor is the demonstration's table (DexYCB ``table_up_in_object``, the object resting on its
support plane) or, for operator demonstrations, which carry none, the plane under the object
normal to the demonstrated approach. Success (the same rule for every method) = reachable from above the
floor (gripper approach pointing down, ``z · up <= -cos reach_deg``), collision-free (object and
floor), force closure. ``success_optimal`` additionally needs a converged fit with both pads in
contact.

A method with a contact region (1 and 3) that finds no good grasp on it gets the loop's region
fallback (``loop.region_fallback``: the pads matched to the whole part, kept only within
``max_off_region_m`` of the region), as the product's planner does; ``success_on_region`` counts
the successes without it, and the summary compares Method 3 both ways.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
from cell.config import CELL_YAML
from cell.configs import load_all

METHODS = (1, 2, 3)


def add_arguments(p) -> None:
    p.add_argument("--objects", required=True, help="folder of meshes (object name = file stem)")
    p.add_argument("--demos", required=True, help="folder of demonstration JSON files (DexYCB or operator demos)")
    p.add_argument("--internal-objects", default=None,
                   help="industrial folder whose real internal-grasp parts are added to the parametric ones")
    p.add_argument("--no-internal", action="store_true", help="external grasps only")
    p.add_argument("--samples", type=int, default=20, help="runs per object (demonstrations cycled with jitter)")
    p.add_argument("--max-objects", type=int, default=4, help="external objects with the most demonstrations")
    p.add_argument("--reach-deg", type=float, default=80.0)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--only", default=None, help="comma-separated object names (external and internal)")
    p.add_argument("--json", default=None)


def _one(scene, plan_cfg, init, opening, internal, skill, target, use_approach, up, reach_cos):
    from ..collision.errors import CollisionError
    from ..collision.planner import plan_collision_free

    kw = dict(skill=skill, use_approach=use_approach)
    if target is not None:
        kw["target_indices"] = target
    try:
        sg = plan_collision_free(scene, plan_cfg, init, opening, internal=internal, avoid=True, strict=False, **kw)
    except CollisionError as e:
        return {"success": False, "reason": e.code}
    z = sg.grasp.gripper2object[:3, 2]
    reach = bool(z @ up <= -reach_cos)
    r = sg.record(scene.gripper)
    # Success = the rule, identical for every method: reachable from above the floor,
    # collision-free (object + floor), force closure. ``optimal`` (a converged fit) is recorded
    # and counted separately (``success_optimal``), it is not part of success.
    r.update(reachable=reach, success=bool(reach and r["collision_free"] and r["force_closure"]))
    return r


def _spin_about_closing_axis(pose: np.ndarray, angle: float) -> np.ndarray:
    """``pose`` turned by ``angle`` [rad] about its own closing axis (gripper y) through its origin."""
    from ..transforms import rotation_from_rotvec

    out = pose.copy()
    out[:3, :3] = rotation_from_rotvec(pose[:3, 1] * angle) @ pose[:3, :3]
    return out


def _method_summary(runs: list[dict]) -> dict:
    """Counts over one method's samples: ``success``; ``success_optimal`` (also a converged fit
    with both pads in contact); ``success_on_region`` (also not a ``region_fallback`` grasp, i.e.
    planned with the pads matched to the region alone); ``region_fallback`` (successes that
    needed the fallback)."""
    ok = [r for r in runs if r["success"]]
    return {"success": len(ok),
            "success_optimal": sum(bool(r.get("optimal", False)) for r in ok),
            "success_on_region": sum(not r.get("region_fallback", False) for r in ok),
            "region_fallback": sum(bool(r.get("region_fallback", False)) for r in ok),
            "grasps": runs}


def _summary(rec: dict, methods) -> str:
    def one(m):
        s = rec[f"method{m}"]
        fb = f", {s['region_fallback']} off-region" if s["region_fallback"] else ""
        return f"M{m} {s['success']:2d}/{rec['samples']} ({s['success_optimal']:2d} opt{fb})"
    return "  ".join(one(m) for m in methods)


def external_records(args, gripper, plan_cfg, ccfg, rng, reach_cos, log=print) -> list[dict]:
    from ..collision.planner import CollisionScene, floor_under
    from ..grasp.demos import load_demo
    from ..grasp.isf import initial_opening, initial_pose_from_skill
    from ..model.object import load_object
    from ..transforms import rotation_from_rotvec

    by_obj: dict[str, list] = {}
    for f in sorted(Path(args.demos).glob("*.json")):
        d = json.loads(f.read_text())
        name = d["object"]["name"] if isinstance(d.get("object"), dict) else d.get("object")
        if not name or not (Path(args.objects) / f"{name}.ply").is_file() or d.get("internal"):
            continue
        up = d.get("table_up_in_object")
        by_obj.setdefault(name, []).append((f, None if up is None else np.asarray(up, float)))
    records = []
    names = sorted(by_obj, key=lambda n: (-len(by_obj[n]), n))
    if args.only:
        names = [n for n in names if n in args.only.split(",")]
    for name in names[: args.max_objects]:
        t0 = time.perf_counter()
        obj = load_object(Path(args.objects) / f"{name}.ply", load_all(CELL_YAML).planner.object_sampling)
        demos = by_obj[name]
        scene = CollisionScene(obj, gripper, ccfg, None)
        every = np.arange(len(obj.points))
        rec = {"object": name, "grasp": "external", "samples": args.samples, "demos": len(demos)}
        runs = {m: [] for m in METHODS}
        for k in range(args.samples):
            f, up = demos[k % len(demos)]
            try:
                skill = load_demo(f).skill(obj, gripper.d1, gripper.d2)
            except Exception as e:  # a demo whose hand plane misses the object: a failure for all
                for m in METHODS:
                    runs[m].append({"success": False, "reason": getattr(e, "code", type(e).__name__)})
                continue
            if up is None:
                # An operator demonstration carries no table: the operator approaches from
                # straight above, so the support plane is normal to the demonstrated approach.
                up = -skill.approach
            up = up / np.linalg.norm(up)
            scene.floor = floor_under(obj, up, ccfg.floor.clearance)
            init = initial_pose_from_skill(obj, skill)
            if k >= len(demos):
                # Reused demonstrations get a small jitter (2 mm, 3 deg) so samples differ.
                init = init.copy()
                init[:3, :3] = rotation_from_rotvec(rng.normal(scale=np.radians(3), size=3)) @ init[:3, :3]
                init[:3, 3] += rng.normal(scale=0.002, size=3)
            opening = initial_opening(obj, gripper, skill, init, plan_cfg)
            spin = rng.uniform(0.0, 2 * np.pi)
            # Method 3: the demonstration as it is.
            runs[3].append(_one(scene, plan_cfg, init, opening, False, skill, None, True, up, reach_cos))
            # Method 1: region and grasp point, approach unknown.
            runs[1].append(_one(scene, plan_cfg, _spin_about_closing_axis(init, spin), opening, False, skill,
                                None, False, up, reach_cos))
            # Method 2: approach only (``plan_lfd(use_region=False)``): the same start as
            # Method 3, the pads matched to the whole object instead of the region.
            runs[2].append(_one(scene, plan_cfg, init, opening, False, skill, every, True, up, reach_cos))
        for m in METHODS:
            rec[f"method{m}"] = _method_summary(runs[m])
        rec["time_s"] = time.perf_counter() - t0
        records.append(rec)
        log(f"{name:24s} external  {_summary(rec, METHODS)}  ({rec['time_s']:.0f} s)")
    return records


def internal_records(args, gripper, plan_cfg, ccfg, rng, reach_cos, log=print) -> list[dict]:
    from ..collision.planner import CollisionScene, floor_under
    from ..grasp.skill import Skill
    from .escape import hole_frame, hole_region, internal_objects, random_pose

    records = []
    t = gripper.config.finger
    o_min = gripper.d_min + 2 * t.thickness
    for name, obj, hole, kind in internal_objects(args.internal_objects, True):
        if args.only and name not in args.only.split(","):
            continue
        t0 = time.perf_counter()
        a, mouth, diam, usable = hole_frame(obj, hole)
        if gripper.entry_diameter >= diam:  # the closed finger pair's cross-section across the bore
            continue
        skill = Skill.from_region(obj, hole_region(obj, a, mouth, diam, usable), -a, internal=True)
        scene = CollisionScene(obj, gripper, ccfg, floor_under(obj, a, ccfg.floor.clearance))
        rec = {"object": name, "grasp": "internal", "kind": kind, "samples": args.samples}
        runs = {1: [], 3: []}
        for k in range(args.samples):
            # The demonstration marks the hole; the start is the operator's rough placement:
            # near the mouth, random spin, up to 30 deg off the hole axis.
            init = random_pose(rng, a, mouth, diam, min(ccfg.internal.depth, usable), np.radians(30), 0.2 * diam)
            opening = rng.uniform(o_min, max(o_min, diam - 0.004))
            runs[3].append(_one(scene, plan_cfg, init, opening, True, skill, None, True, a, reach_cos))
            runs[1].append(_one(scene, plan_cfg, init, opening, True, skill, None, False, a, reach_cos))
        for m in runs:
            rec[f"method{m}"] = _method_summary(runs[m])
        rec["time_s"] = time.perf_counter() - t0
        records.append(rec)
        log(f"{name:24s} internal  {_summary(rec, (1, 3))}  ({rec['time_s']:.0f} s)")
    return records


def run(args) -> int:

    t0 = time.perf_counter()
    gripper = load_all(CELL_YAML).gripper
    plan_cfg = load_all(CELL_YAML).planner
    ccfg = load_all(CELL_YAML).collision
    rng = np.random.default_rng(args.seed)
    reach_cos = float(np.cos(np.radians(args.reach_deg)))
    log = lambda s: print(s, flush=True)  # noqa: E731
    records = external_records(args, gripper, plan_cfg, ccfg, rng, reach_cos, log)
    if not args.no_internal:
        records += internal_records(args, gripper, plan_cfg, ccfg, rng, reach_cos, log)
    ok, strict = [], []
    for r in records:
        others = [r[f"method{m}"]["success"] for m in (1, 2) if f"method{m}" in r]
        r["method3_at_least_others"] = bool(all(r["method3"]["success"] >= o for o in others))
        # the same comparison without the grasps the region fallback supplied
        r["method3_on_region_at_least_others"] = bool(all(r["method3"]["success_on_region"] >= o for o in others))
        ok.append(r["method3_at_least_others"])
        strict.append(r["method3_on_region_at_least_others"])
    print("note: planner-judged figures; Table 3 proper is `cell bench pick --methods m3,lfd,m1,m2,isf` (physics-judged)")
    print(f"ablation: {len(records)} objects in {time.perf_counter() - t0:.0f} s; Method 3 >= Methods 1, 2 on "
          f"{sum(ok)}/{len(ok)} (on the region alone, without the fallback's grasps: {sum(strict)}/{len(strict)})")
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(records, indent=1))
    return 0
