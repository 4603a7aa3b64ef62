"""``cell bench pick``: picks proven in physics (issue 13).

For every demonstration of a part (``--demos``; DexYCB hand demos or operator region demos, its
mesh in ``--objects``), ``--placements`` K random placements: a rest pose from physics (the part
dropped from a random orientation settles on the table) turned by a random yaw and moved to a
random position of ``bench.region_x/y`` (``config/physics.yaml``). Per placement:

1. the demo, stored in the object frame, is mapped to the placement; a pair whose mapped
   approach points more than ``bench.max_approach_deg`` from straight down is skipped and
   counted by name (a top-mounted gripper cannot take it);
2. the service's planning (:class:`cell.physics.pick.ServicePlanner` = the pipeline's plan,
   escape, trajectory stages) runs on the localised pose: the true pose with
   ``--pose-noise-mm`` / ``--pose-noise-deg`` of error (a random direction / axis, that magnitude),
   or with ``--perception`` the pipeline's localise stage on a sim-camera frame of the placed part
   (:meth:`cell.physics.pick.ServicePlanner.localise`; refused = ``not_localised:<code>``);
3. the whole job runs in physics: approach, close, 10 cm lift, the 90 deg turn, a 2 s hold;
4. success = held, slip <= 10 mm and <= 10 deg, no robot-table hit, no knock before the close,
   no joint limit; failures carry a reason code (``cell.physics.sim``, plus ``unreachable`` and
   ``plan_refused:<code>`` from planning).

Parts: the meshes of ``--objects`` with the demos of ``--demos`` (DexYCB hand demos, T-LESS
operator demos), and with ``--internal`` the internal-grasp parts (parametric, plus the real ones
of ``--internal-objects``), each demonstrated by its hole (:func:`_cases`).

Methods (``--methods``), Table 3 made honest; every method gets the same placements, the same
noisy pose, the same table knowledge (starts and grasps must approach within
``bench.max_approach_deg`` of straight down), the same collision loop (part + table, force
closure required) and the same trajectory stage, and is judged by the same physics:

- ``lfd``: the product as it runs (``PipelineCell.plan`` + ``escape``: LfD-ISF from the
  demonstration, the collision loop with its region fallback) = "Method 3 + fallback";
- ``m3``: the same plans, counted on the region only: a region-fallback grasp is a failure
  (``off_region``). The headline Method 3;
- ``m1``: region only: ISF-style guided starts (k-means centres x principal-axis orientations,
  plus straight down) over the contact region's points, pads matched to the region, no approach
  penalty; the approach comes from the sampling;
- ``m2``: approach only: starts at the whole part's k-means centres with the demonstrated
  approach and the closing axis along each principal direction across it; pads matched to the
  whole part, approach penalty on, no grasp-point anchor, no region-derived axis or width;
- ``isf``: no demonstration: guided starts over the whole part, pads matched to it.

``m1``, ``m2`` and ``isf`` refine from their starts with ``plan_isf``'s acceptance rule and budget
(``planner.yaml`` ``isf``).
"""

from __future__ import annotations

import json
import os
import time
from collections import Counter, defaultdict
from pathlib import Path

import numpy as np
from cell.config import CELL_YAML
from cell.configs import load_all

KNOWN = ("lfd", "m3", "m1", "m2", "isf")


def add_arguments(p) -> None:
    p.add_argument("--objects", default=None, help="folder of part meshes (object name = file stem)")
    p.add_argument("--demos", default=None, help="folder of demonstration JSON files (DexYCB or operator demos)")
    p.add_argument("--internal", action="store_true",
                   help="also the internal-grasp parts: the four parametric ones (cell.collision.parametric) and "
                        "those of --internal-objects, each with its hole as the demonstration")
    p.add_argument("--internal-objects", default=None,
                   help="folder with meshes + manifest.json (internal_grasp entries), e.g. ../shared/data/objects/industrial")
    p.add_argument("--json", required=True, help="per-sample records and the summary are written here")
    p.add_argument("--methods", default="lfd,m3,m1,m2,isf", help=f"comma-separated, of {','.join(KNOWN)}")
    p.add_argument("--placements", type=int, default=20, help="placements per demonstration")
    p.add_argument("--samples", type=int, default=0,
                   help="instead: this many executed (demo, placement) samples per object, demos cycled, "
                        "skipped pairs drawn again (at most bench.max_draws_per_sample x as many draws)")
    p.add_argument("--pose-noise-mm", type=float, default=2.0, help="localisation error: translation [mm]")
    p.add_argument("--pose-noise-deg", type=float, default=2.0, help="localisation error: rotation [deg]")
    p.add_argument("--perception", action="store_true", help="plan on a rendered RGB-D frame through the localiser")
    p.add_argument("--only", default=None, help="comma-separated object names")
    p.add_argument("--max-objects", type=int, default=0, help="at most this many objects (0 = all)")
    p.add_argument("--max-demos", type=int, default=0, help="at most this many demos per object (0 = all)")
    p.add_argument("--no-arm-check", dest="arm_check", action="store_false",
                   help="plan the trajectory without the arm-path collision check (cell.physics.pathcheck; on by "
                        "default: arm branches x rotation senses that sweep the arm, the open fingers or the held part "
                        "through the table are dropped, all colliding = plan_refused:arm_path_collision)")
    p.add_argument("--no-obstacles", action="store_true",
                   help="leave the cell obstacles of physics.yaml (obstacles) out of the model and the path check")
    p.add_argument("--execute-refused", action="store_true",
                   help="diagnostic: a grasp the force-closure test refuses is still counted as refused, and is also "
                        "run in physics; each such sample gets a 'refused_executed' record (its physics verdict) and "
                        "the run prints how many of them would have been held")
    p.add_argument("--keys", default=None,
                   help="diagnostic: run the methods only on these samples, comma-separated OBJECT/DEMO#PLACEMENT (as "
                        "the run prints them); every other draw is still made (placement, pose noise), so the chosen "
                        "samples are exactly those of the full run with the same --seed and --samples")
    p.add_argument("--seed", type=int, default=0)


def _demos_by_object(objects: Path, demos: Path) -> dict[str, list]:
    from cell.grasp.demos import load_demo

    out: dict[str, list] = defaultdict(list)
    for f in sorted(demos.glob("*.json")):
        try:
            d = load_demo(f)
        except Exception:  # not a demonstration file (a manifest, a README as JSON)
            continue
        if (objects / f"{d.object}.ply").is_file():
            out[d.object].append(d)
    return dict(out)


def _off_down(object2base: np.ndarray, skill) -> float:
    """How far [deg] the demonstration's approach, with the part at ``object2base`` (4, 4), is
    from straight down."""
    approach_base = object2base[:3, :3] @ skill.approach
    return float(np.degrees(np.arccos(np.clip(-approach_base[2], -1.0, 1.0))))


def _noisy(pose: np.ndarray, rng, noise_m: float, noise_rad: float) -> np.ndarray:
    """``pose`` with a translation error of ``noise_m`` [m] in a random direction and a rotation
    error of ``noise_rad`` [rad] about a random axis through its origin."""
    from cell.transforms import rotation_from_rotvec

    out = pose.copy()
    u = rng.normal(size=3)
    a = rng.normal(size=3)
    out[:3, 3] += noise_m * u / np.linalg.norm(u)
    out[:3, :3] = rotation_from_rotvec(noise_rad * a / np.linalg.norm(a)) @ pose[:3, :3]
    return out


def _skill_record(demo, skill) -> dict:
    if demo.kind == "hand":
        return {"object": demo.object, "kind": "hand", "landmarks_object": np.asarray(demo.landmarks).tolist(),
                "handedness": demo.handedness}
    return {"object": demo.object, "kind": "contact", "_skill": skill}


def _keys(text: str | None) -> set[tuple[str, str, int]] | None:
    """``--keys``: the (object, demo, placement) samples named as ``OBJECT/DEMO#K``, comma-separated;
    None when not given. A malformed key is a :class:`ValueError` naming it."""
    if not text:
        return None
    out = set()
    for item in text.split(","):
        obj, sep, rest = item.strip().partition("/")
        demo, sep2, k = rest.partition("#")
        if not (sep and sep2 and obj and demo and k.isdigit()):
            raise ValueError(f"--keys: {item!r} is not OBJECT/DEMO#PLACEMENT")
        out.add((obj, demo, int(k)))
    return out


def _table(rows: list[dict], methods: list[str], key: str) -> list[str]:
    lines = [f"{key:24s} " + "  ".join(f"{m:>18s}" for m in methods)]
    groups = sorted({r[key] for r in rows})
    for gname in groups + ["ALL"]:
        cells = []
        for m in methods:
            rs = [r for r in rows if r["method"] == m and (gname == "ALL" or r[key] == gname)]
            ok = sum(r["success"] for r in rs)
            cells.append(f"{ok:3d}/{len(rs):3d} {100.0 * ok / max(len(rs), 1):5.1f}%   " if rs else f"{'-':>18s}")
        lines.append(f"{gname:24s} " + "  ".join(f"{c:>18s}" for c in cells))
    return lines


def _load(avg) -> str:
    return " ".join(f"{x:.2f}" for x in avg)


def _cases(args, configs, errors: list) -> list[dict]:
    """The parts of the run and their demonstrations: ``{"name", "mesh", "model", "kind",
    "demos": [(demo name, Skill, skill record)]}``. YCB / T-LESS: the demos of ``--demos`` on the
    meshes of ``--objects``; ``--internal``: the parametric internal-grasp parts and the real ones
    of ``--internal-objects``, each with one demonstration, its hole (the bore wall as the
    contact region, the approach into the mouth, an internal grasp), as ``cell bench ablation``
    and ``cell bench escape`` define it."""
    import trimesh

    from cell.errors import CellError
    from cell.model.object import load_object

    gripper = configs.gripper
    only = set(args.only.split(",")) if args.only else None
    out = []
    if args.objects and args.demos:
        objects = Path(args.objects)
        by_obj = _demos_by_object(objects, Path(args.demos))
        names = [n for n in sorted(by_obj) if only is None or n in only]
        if args.max_objects:
            names = names[: args.max_objects]
        for name in names:
            mesh = trimesh.load(objects / f"{name}.ply", force="mesh")
            model = load_object(objects / f"{name}.ply", configs.planner.object_sampling, name=name)
            ds = by_obj[name][: args.max_demos] if args.max_demos else by_obj[name]
            demos = []
            for demo in ds:
                try:
                    skill = demo.skill(model, gripper.d1, gripper.d2)
                except CellError as e:
                    errors.append({"object": name, "demo": demo.name, "reason": f"demo_refused:{e.code}"})
                    continue
                demos.append((demo.name, skill, _skill_record(demo, skill)))
            out.append({"name": name, "mesh": mesh, "model": model, "kind": "external", "demos": demos})
    if args.internal:
        from cell.grasp.skill import Skill
        from cell.physics.hulls import Bore

        from .escape import hole_frame, hole_region, internal_objects

        for name, model, hole, kind in internal_objects(args.internal_objects, True):
            if only is not None and name not in only:
                continue
            a, mouth, diam, usable = hole_frame(model, hole)
            # the closed finger pair's cross-section must fit the bore (its farthest point,
            # the flat outer faces' corners or the rounded faces' arc: gripper.entry_diameter)
            if gripper.entry_diameter >= diam:
                errors.append({"object": name, "demo": "hole", "reason": "demo_refused:hole_too_small"})
                continue
            # ... with bench.internal_entry_clearance_m to spare per side: a bore the closed pair
            # clears by less than the pose error the bench plans with cannot be entered without
            # striking its rim (session 15: itodd_obj_27 0.57 mm, abc_obj_28 0.12 mm per side)
            side = (diam - gripper.entry_diameter) / 2
            if side < configs.physics.bench.internal_entry_clearance_m:
                errors.append({"object": name, "demo": "hole", "reason": "demo_refused:hole_too_tight",
                               "clearance_per_side_mm": round(1000.0 * side, 2)})
                continue
            if kind == "parametric":
                from cell.collision.parametric import PARTS

                mesh = PARTS[name][0]()
            else:
                mesh = trimesh.load(_internal_file(args.internal_objects, name), force="mesh")
            skill = Skill.from_region(model, hole_region(model, a, mouth, diam, usable), -a, internal=True)
            # the hole is cut out of the physics model's convex pieces (physics.yaml bore_carve)
            out.append({"name": name, "mesh": mesh, "model": model, "kind": f"internal ({kind})",
                        "bores": (Bore(a, mouth, usable),),
                        "demos": [("hole", skill, {"object": name, "kind": "contact", "_skill": skill})]})
    return out


def _internal_file(folder: str, name: str) -> Path:
    d = Path(folder)
    man = json.loads((d / "manifest.json").read_text())
    return d / next(o["file"] for o in man["objects"] if o["name"] == name)


def _pose_error(a: np.ndarray, b: np.ndarray, points: np.ndarray) -> tuple[float, float, float]:
    """Translation [mm] and rotation [deg] between two poses (4, 4), and ADD-S [mm]: the mean
    distance of the model ``points`` (N, 3) at ``b`` to the nearest of them at ``a`` (a symmetric
    part's equivalent poses, e.g. a box upside down, are no error for the gripper)."""
    from scipy.spatial import cKDTree

    d = np.linalg.solve(a, b)
    ang = np.degrees(np.arccos(np.clip((np.trace(d[:3, :3]) - 1.0) / 2.0, -1.0, 1.0)))
    pa, pb = points @ a[:3, :3].T + a[:3, 3], points @ b[:3, :3].T + b[:3, 3]
    adds = float(cKDTree(pa).query(pb)[0].mean())
    return float(1000.0 * np.linalg.norm(a[:3, 3] - b[:3, 3])), float(ang), 1000.0 * adds


def draw_placement(picker, rng: np.random.Generator, skill, b, noise_m: float, noise_rad: float):
    """One draw of the bench from the part's stream ``rng``: a placement ``xy`` in the region
    (``b``: ``BenchConfig``), the part settled there (:meth:`PhysicsPicker.stable_pose_timed`), a
    random yaw, and when the demonstration's approach is within ``b.max_approach_deg`` of straight
    down, the localisation error (``noise_m`` [m], ``noise_rad`` [rad]). Returns ``(rest,
    settle_s, err, true, off_down_deg, noisy)``: ``err`` the PartNotAtRest (rest, true, noisy
    None), ``noisy`` None when the approach is too far off (the draw is skipped).

    When settle turned an unstable rest down (``settle.stable_check``, session 21), ``rng`` is
    drawn from as the draw of that rest would have drawn from it (its yaw; its noise if it would
    have run), and this draw's own noise, where that one drew none, comes from a side stream
    (:func:`cell.physics.sim.side_stream`): common random numbers, so every other draw of the
    part is the one it had without the check, bit for bit."""
    from cell.physics.sim import side_stream

    xy = [rng.uniform(*b.region_x), rng.uniform(*b.region_y)]
    rest, settle_s, err = picker.stable_pose_timed(rng, xy)
    rejected = picker.sim.rests_rejected if settle_s.get("rests_rejected") else []
    was = None
    if rejected or err is None:
        yaw = rng.uniform(-np.pi, np.pi)
    if rejected:  # the placement the rejected rest would have had, and whether it would have run
        was = picker.placed(rejected[0]["pose"], yaw, xy)
        was = was if _off_down(was, skill) <= b.max_approach_deg else None
    if err is not None:
        if was is not None:
            _noisy(was, rng, noise_m, noise_rad)
        return None, settle_s, err, None, None, None
    true = picker.placed(rest, yaw, xy)
    off_down = _off_down(true, skill)
    if off_down > b.max_approach_deg:
        if was is not None:
            _noisy(was, rng, noise_m, noise_rad)
        return rest, settle_s, None, true, off_down, None
    # drawn with and without --perception, so both runs see the same placements
    noisy = _noisy(true, rng if (was is not None or not rejected) else side_stream(rng), noise_m, noise_rad)
    return rest, settle_s, None, true, off_down, noisy


def run(args) -> int:
    import zlib

    from cell.errors import CellError
    from cell.physics.pick import PhysicsPicker
    from cell.transforms import make_transform

    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    bad = [m for m in methods if m not in KNOWN]
    if bad:
        print(f"unknown methods {bad} (known: {', '.join(KNOWN)})")
        return 2
    if not ((args.objects and args.demos) or args.internal):
        print("give --objects and --demos, or --internal (or both)")
        return 2
    configs = load_all(CELL_YAML)
    cfg = configs.physics
    b = cfg.bench
    samples, skipped, errors, parts = [], [], [], []
    cases = _cases(args, configs, errors)
    if not cases:
        print(f"no parts with demonstrations (objects {args.objects}, demos {args.demos}, internal {args.internal})")
        return 2
    table_z = configs.cell.workspace.table_z
    # the camera looks at the middle of the placement region (the feeder's table frame)
    table2base = make_transform(np.eye(3), [float(np.mean(b.region_x)), float(np.mean(b.region_y)), table_z])
    noise_m, noise_rad = args.pose_noise_mm / 1000.0, np.radians(args.pose_noise_deg)
    keys = _keys(args.keys)
    t_all = time.perf_counter()
    load_before = os.getloadavg()
    for case in cases:
        name, mesh, model, ds = case["name"], case["mesh"], case["model"], case["demos"]
        t0 = time.perf_counter()
        # one stream per part: a part's samples do not depend on which other parts run
        rng = np.random.default_rng([args.seed, zlib.crc32(name.encode())])
        picker = PhysicsPicker(name, mesh, model, table_z, configs, arm_check=args.arm_check,
                               obstacles=not args.no_obstacles, bores=case.get("bores", ()))
        if args.perception:
            picker.planner.use_camera(configs.camera, table2base, mesh)
        if args.execute_refused:
            picker.execute_refused(True)
        if args.samples:
            draws = ([(ds[i % len(ds)], i // len(ds)) for i in range(b.max_draws_per_sample * args.samples)]
                     if ds else [])
        else:
            draws = [(d, k) for d in ds for k in range(args.placements)]
        executed = 0
        # the part's set-up (once per part: hulls, MuJoCo model, simulator) and its settling draws
        part = {"object": name, "build_s": picker.build_s, "hulls": len(picker.spec.hulls),
                "ngeom": int(picker.sim.model.ngeom), "settle": {"draws": 0, "wall_s": 0.0, "cpu_s": 0.0}}
        parts.append(part)
        for (demo_name, skill, rec), k in draws:
            if args.samples and executed >= args.samples:
                break
            d = draw_placement(picker, rng, skill, b, noise_m, noise_rad)
            rest, settle_s, err, true, off_down, noisy = d
            st = part["settle"]
            st["draws"] += 1
            st["wall_s"] = round(st["wall_s"] + settle_s["wall_s"], 4)
            st["cpu_s"] = round(st["cpu_s"] + settle_s["cpu_s"], 4)
            if settle_s.get("rests_rejected"):  # unstable rests turned down (settle.stable_check)
                st["rests_rejected"] = st.get("rests_rejected", 0) + settle_s["rests_rejected"]
            if err is not None:
                skipped.append({"object": name, "demo": demo_name, "placement": k, "reason": err.code})
                continue
            if noisy is None:
                skipped.append({"object": name, "demo": demo_name, "placement": k,
                                "approach_off_down_deg": round(off_down, 1)})
                continue
            executed += 1
            if keys is not None and (name, demo_name, k) not in keys:
                continue
            base = {"object": name, "kind": case["kind"], "demo": demo_name, "placement": k,
                    "approach_off_down_deg": round(off_down, 1), "object2base_true": true.tolist(),
                    "settle": settle_s}
            refused = None
            if args.perception:
                try:
                    loc = picker.planner.localise(true)
                    planned = loc.object2base
                    base["localisation"] = {"method": loc.method, "fitness": float(loc.fitness),
                                            "rmse_mm": 1000.0 * float(loc.rmse_m), "time_s": float(loc.time_s)}
                except CellError as e:
                    refused, planned = f"not_localised:{e.code}", None
            else:
                planned = noisy
            if planned is not None:
                base["object2base_planned"] = planned.tolist()
                base["pose_error_mm"], base["pose_error_deg"], base["pose_error_adds_mm"] = (
                    round(v, 2) for v in _pose_error(true, planned, model.points))
            lfd = None
            for m in methods:
                if refused is not None:
                    samples.append({**base, "method": m, "success": False, "reason": refused, "region_fallback": False,
                                    "held": None, "grasp": None, "plan_s": 0.0, "plan_cpu_s": 0.0,
                                    "physics_s": 0.0, "physics_cpu_s": 0.0})
                    continue
                if m in ("lfd", "m3"):
                    if lfd is None:
                        lfd = picker.pick(true, planned, rec)
                    out = lfd
                else:
                    out = picker.pick_method(m, true, planned, skill)
                reason, held, grasp = out.reason, out.held, out.grasp
                fb = bool(grasp.extra.get("region_fallback", False)) if grasp is not None else False
                if m == "m3" and reason is None and fb:
                    reason = "off_region"
                cpu = held.cpu_time_s if held is not None else 0.0
                samples.append({**base, "method": m, "success": reason is None, "reason": reason,
                                "region_fallback": fb, "held": None if held is None else held.to_dict(),
                                "grasp": None if grasp is None else
                                {"gripper2object": np.asarray(grasp.gripper2object).tolist(), "width": grasp.width,
                                 # lfd / m3: the symmetric equivalent and tilt the plan stage chose
                                 "demo_variant": grasp.extra.get("demo_variant")},
                                "plan_s": round(out.plan_s, 3), "plan_cpu_s": round(out.plan_cpu_s, 3),
                                "physics_s": round(out.physics_s, 3),
                                "physics_cpu_s": round(cpu, 3), "refusal": out.refusal,
                                # per stage (plan, escape, trajectory with the arm-path check,
                                # place); the physics run's phases are held.timing
                                "timing": out.timing,
                                **({"refused_executed": out.refused} if out.refused is not None else {})})
            done = [s for s in samples if s["object"] == name and s["demo"] == demo_name and s["placement"] == k]
            err = (f" [{base['pose_error_mm']:.1f} mm {base['pose_error_deg']:.1f} deg, ADD-S "
                   f"{base['pose_error_adds_mm']:.1f} mm]" if "pose_error_mm" in base else "")
            print(f"{name:24s} {demo_name:34s} #{k:<2d}{err} " + "  ".join(
                f"{s['method']}:{'ok' if s['success'] else s['reason']}" for s in done), flush=True)
        part["wall_s"] = round(time.perf_counter() - t0, 3)
        print(f"{name}: {time.perf_counter() - t0:.0f} s (set-up {sum(v['wall_s'] for v in picker.build_s.values()):.2f} s, "
              f"{part['settle']['draws']} settling draws {part['settle']['cpu_s']:.1f} s CPU)", flush=True)
        # written after every part: a long run stopped midway keeps the parts it finished
        _write(args, methods, samples, skipped, errors, load_before, os.getloadavg(), partial=True, parts=parts)
    print()
    for line in _table(samples, methods, "object"):
        print(line)
    if len({s["kind"] for s in samples}) > 1:
        print()
        for line in _table(samples, methods, "kind"):
            print(line)
    print()
    print("failure reasons per method:")
    for m in methods:
        c = Counter(s["reason"] for s in samples if s["method"] == m and not s["success"])
        print(f"  {m:6s} " + (", ".join(f"{k} {v}" for k, v in c.most_common()) or "none"))
    diag = [s for s in samples if "refused_executed" in s]
    if args.execute_refused:
        print("force-closure refusals run in physics anyway (diagnostic, not counted):")
        for m in methods:
            ds = [s["refused_executed"] for s in diag if s["method"] == m]
            if ds:
                c = Counter(d["reason"] or "held" for d in ds)
                print(f"  {m:6s} {len(ds)} refused: " + ", ".join(f"{k} {v}" for k, v in c.most_common()))
    far = [s for s in skipped if "reason" not in s]
    print(f"skipped (mapped approach > {b.max_approach_deg:.0f} deg from straight down): {len(far)}: "
          + ", ".join(f"{s['object']}/{s['demo']}#{s['placement']}" for s in far[:50])
          + (" ..." if len(far) > 50 else ""))
    restless = [s for s in skipped if "reason" in s]
    if restless:
        print(f"skipped (part never came to rest): {len(restless)}: "
              + ", ".join(f"{s['object']}/{s['demo']}#{s['placement']}" for s in restless))
    if errors:
        print(f"demos refused: {len(errors)}: " + ", ".join(f"{e['object']}/{e['demo']} ({e['reason']})" for e in errors))
    phys = [s["physics_s"] for s in samples if s["physics_s"] > 0]
    phys_cpu = [s["physics_cpu_s"] for s in samples if s["physics_s"] > 0]
    plan = [s["plan_s"] for s in samples]
    plan_cpu = [s["plan_cpu_s"] for s in samples]
    simt = [s["held"]["sim_time_s"] for s in samples if s["held"]]
    if phys:
        print(f"physics per executed sample: wall median {np.median(phys):.2f} s, max {np.max(phys):.2f} s; "
              f"CPU (this process) median {np.median(phys_cpu):.2f} s, max {np.max(phys_cpu):.2f} s "
              f"(simulated {np.median(simt):.1f} s: {np.median(simt) / np.median(phys):.1f}x real time); "
              f"over 2 s: wall {sum(x > 2.0 for x in phys)}, CPU {sum(x > 2.0 for x in phys_cpu)} of {len(phys)}")
        for line in _phase_lines([s for s in samples if s["physics_s"] > 0]):
            print(line)
    if plan:
        print(f"planning per (sample, method): wall median {np.median(plan):.2f} s, CPU median "
              f"{np.median(plan_cpu):.2f} s, CPU total {np.sum(plan_cpu):.0f} s")
    per_sample = {(s["object"], s["demo"], s["placement"]): s for s in samples}.values()
    adds = [s["pose_error_adds_mm"] for s in per_sample if "pose_error_adds_mm" in s]
    if adds:
        nl = sum(1 for s in per_sample if str(s["reason"]).startswith("not_localised"))
        print(f"planning pose vs truth ({'rendered frame + localiser' if args.perception else 'pose noise'}): "
              f"ADD-S median {np.median(adds):.2f} mm, max {np.max(adds):.2f} mm over {len(adds)} samples"
              + (f"; not localised: {nl}" if args.perception else ""))
    load_after = os.getloadavg()
    print(f"total {time.perf_counter() - t_all:.0f} s; load average before {_load(load_before)}, after {_load(load_after)}")
    _write(args, methods, samples, skipped, errors, load_before, load_after, partial=False, parts=parts)
    return 0


def _phase_lines(executed: list[dict]) -> list[str]:
    """Where an executed sample's physics time goes: per phase of the run (``held.timing``) the
    median and largest CPU time [s] and the median CPU per physics step [ms]."""
    if not executed or not executed[0]["held"].get("timing"):
        return []
    names = list(executed[0]["held"]["timing"])
    cells = []
    for n in names:
        ts = [s["held"]["timing"][n] for s in executed if n in s["held"]["timing"]]
        cpu = [t["cpu_s"] for t in ts]
        per_step = [1000.0 * t["cpu_s"] / t["steps"] for t in ts if t["steps"]]
        cells.append(f"{n} {np.median(cpu):.2f}/{np.max(cpu):.2f} s ({np.median(per_step):.3f} ms/step)")
    place = [s["timing"]["place"]["cpu_s"] for s in executed if s.get("timing") and "place" in s["timing"]]
    if place:
        cells.append(f"place {np.median(place):.3f}/{np.max(place):.3f} s")
    return ["physics CPU per phase, median/max: " + ", ".join(cells)]


def _write(args, methods, samples, skipped, errors, load_before, load_after, partial: bool, parts=()) -> None:
    """The run's JSON (``--json``): per-method summary, load averages, skipped pairs, refused
    demos, the parts' set-up and settling cost (``parts``) and every sample; ``partial`` true
    while parts are still to come."""
    summary = {m: {"samples": sum(s["method"] == m for s in samples),
                   "success": sum(s["success"] for s in samples if s["method"] == m),
                   "reasons": dict(Counter(s["reason"] for s in samples if s["method"] == m and not s["success"]))}
               for m in methods}
    out = {"args": {k: v for k, v in vars(args).items() if k != "func"}, "partial": partial, "summary": summary,
           "load_average_before": list(load_before), "load_average_after": list(load_after),
           "skipped": skipped, "demos_refused": errors, "parts": list(parts), "samples": samples}
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(str(args.json) + ".tmp")
    tmp.write_text(json.dumps(out, indent=1))
    tmp.replace(args.json)
