"""``cell bench ablation``: paper Table 3 in simulation with a floor — Method 1 (contact region
only), Method 2 (approach direction only), Method 3 (both), on external grasps (DexYCB hand
demonstrations of ``--demos`` on the meshes of ``--objects``) and internal grasps (the holes of
``cell bench escape``; Methods 1 and 3 only, as in the paper).

Success = reachable from above the floor (gripper approach pointing down, ``z · up <= -cos
reach_deg``, whole gripper above the support plane), collision-free after the Fig. 1 loop, and
force closure. Every method runs through the same collision loop; they differ only in the skill
they use.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

METHODS = {1: dict(use_region=True, use_approach=False), 2: dict(use_region=False, use_approach=True),
           3: dict(use_region=True, use_approach=True)}


def add_arguments(p) -> None:
    p.add_argument("--objects", required=True, help="folder of YCB meshes (object name = file stem)")
    p.add_argument("--demos", required=True, help="folder of DexYCB demonstration JSON files")
    p.add_argument("--internal-objects", default=None, help="industrial folder for the internal part (optional)")
    p.add_argument("--samples", type=int, default=20, help="demonstrations per object (cycled with jitter)")
    p.add_argument("--max-objects", type=int, default=4)
    p.add_argument("--reach-deg", type=float, default=80.0)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", default=None)


def _one(scene, plan_cfg, init, opening, internal, skill, method, up, reach_cos):
    from ..collision.errors import CollisionError
    from ..collision.planner import plan_collision_free

    kw = dict(skill=skill, use_approach=METHODS[method]["use_approach"])
    if not METHODS[method]["use_region"]:
        kw["target_indices"] = np.arange(len(scene.obj.points))
    try:
        sg = plan_collision_free(scene, plan_cfg, init, opening, internal=internal, avoid=True, strict=False, **kw)
    except CollisionError as e:
        return {"success": False, "reason": e.code}
    z = sg.grasp.gripper2object[:3, 2]
    reach = bool(z @ up <= -reach_cos)
    r = sg.record(scene.gripper)
    r.update(reachable=reach, success=bool(reach and r["collision_free"] and r["force_closure"]))
    return r


def run(args) -> int:
    from ..collision.config import load_collision_config
    from ..collision.planner import CollisionScene, floor_under
    from ..grasp.demos import load_demo
    from ..grasp.isf import initial_opening, initial_pose_from_skill, load_planner_config
    from ..model.object import load_object
    from ..model.gripper import load_gripper
    from ..transforms import rotation_from_rotvec

    gripper = load_gripper()
    plan_cfg = load_planner_config()
    ccfg = load_collision_config()
    rng = np.random.default_rng(args.seed)
    reach_cos = float(np.cos(np.radians(args.reach_deg)))
    by_obj: dict[str, list] = {}
    for f in sorted(Path(args.demos).glob("*.json")):
        d = json.loads(f.read_text())
        if not (Path(args.objects) / f"{d['object']['name']}.ply").is_file():
            continue
        by_obj.setdefault(d["object"]["name"], []).append((f, np.asarray(d["table_up_in_object"], float)))
    records = []
    for name in sorted(by_obj, key=lambda n: -len(by_obj[n]))[: args.max_objects]:
        obj = load_object(Path(args.objects) / f"{name}.ply")
        demos = by_obj[name]
        up = demos[0][1] / np.linalg.norm(demos[0][1])
        scene = CollisionScene(obj, gripper, ccfg, floor_under(obj, up, ccfg.floor.clearance))
        rec = {"object": name, "grasp": "external", "samples": args.samples}
        runs = {m: [] for m in METHODS}
        for k in range(args.samples):
            f, up_k = demos[k % len(demos)]
            demo = load_demo(f)
            try:
                skill = demo.skill(obj, gripper.d1, gripper.d2)
            except Exception as e:  # a demo whose hand plane misses the object: counts as failure
                for m in METHODS:
                    runs[m].append({"success": False, "reason": getattr(e, "code", type(e).__name__)})
                continue
            init = initial_pose_from_skill(obj, skill)
            if k >= len(demos):
                # Reused demonstrations get a small jitter (2 mm, 3 deg) so samples differ.
                init = init.copy()
                init[:3, :3] = rotation_from_rotvec(rng.normal(scale=np.radians(3), size=3)) @ init[:3, :3]
                init[:3, 3] += rng.normal(scale=0.002, size=3)
            opening = initial_opening(obj, gripper, skill, init, plan_cfg)
            for m in METHODS:
                runs[m].append(_one(scene, plan_cfg, init, opening, False, skill, m, up, reach_cos))
        for m in METHODS:
            rec[f"method{m}"] = {"success": int(sum(r["success"] for r in runs[m])), "grasps": runs[m]}
        records.append(rec)
        print(f"{name:24s} external  M1 {rec['method1']['success']:2d}/{args.samples}  "
              f"M2 {rec['method2']['success']:2d}/{args.samples}  M3 {rec['method3']['success']:2d}/{args.samples}", flush=True)
    if args.internal_objects:
        from ..grasp.skill import Skill
        from .escape import hole_frame, hole_region, internal_objects, random_pose

        for name, obj, hole, kind in internal_objects(args.internal_objects, True):
            a, mouth, diam, usable = hole_frame(obj, hole)
            t = gripper.config.finger
            if np.hypot(gripper.d_min + 2 * t.thickness, t.width) >= diam:
                continue
            skill = Skill.from_region(obj, hole_region(obj, a, mouth, diam, usable), -a, internal=True)
            scene = CollisionScene(obj, gripper, ccfg, floor_under(obj, a, ccfg.floor.clearance))
            rec = {"object": name, "grasp": "internal", "kind": kind, "samples": args.samples}
            runs = {1: [], 3: []}
            o_min = gripper.d_min + 2 * t.thickness
            for k in range(args.samples):
                # The demonstration marks the hole; the initial pose is the operator's rough
                # placement: near the mouth, random spin, up to 30 deg off the hole axis.
                init = random_pose(rng, a, mouth, diam, min(ccfg.internal.depth, usable), np.radians(30), 0.2 * diam)
                opening = rng.uniform(o_min, max(o_min, diam - 0.004))
                for m in runs:
                    runs[m].append(_one(scene, plan_cfg, init, opening, True, skill, m, a, reach_cos))
            for m in runs:
                rec[f"method{m}"] = {"success": int(sum(r["success"] for r in runs[m])), "grasps": runs[m]}
            records.append(rec)
            print(f"{name:24s} internal  M1 {rec['method1']['success']:2d}/{args.samples}  "
                  f"M3 {rec['method3']['success']:2d}/{args.samples}", flush=True)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(records, indent=1))
    return 0
