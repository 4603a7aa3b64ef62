"""``cell bench perception``: object localisation on sim-rendered scenes of the real YCB and
T-LESS meshes, and MediaPipe hand landmarks on the real photos against their reference.

Localisation: every object of ``--objects`` is rendered by the ``sim`` camera (D435 intrinsics
and depth-noise model of ``config/camera.yaml``) lying on the table in ``--poses`` poses (a
different support facet each, random yaw and position, seeded), and localised with
``config/perception.yaml``. The error is measured modulo the object's discrete geometric
symmetries (:mod:`cell.perception.symmetry`): translation of the object's bounding-box centre,
rotation angle. A localisation that is accepted but more than 5 mm / 5° off counts as *wrong*
(silent wrong pose); one that raises ``ObjectNotFound``/``LocalisationFailed`` counts as a
*failure*. Time is the wall time of ``localise`` with a prepared model template (the template is
built once per object, as the cell does when a part is loaded); the process CPU time (both
open3d threads) is reported beside it, since wall time on a shared 2-core machine depends on
what else runs.

Objects with a continuous symmetry (cans, the bowl, the marker, T-LESS 02/04/13-16) are left
out, since the error modulo a continuous symmetry is not implemented; so is the mug, whose
handle is hidden in some views, making the pose ambiguous from the image alone.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
from cell.config import CELL_YAML
from cell.configs import load_all

DEFAULT_OBJECTS = [
    "ycb/003_cracker_box", "ycb/004_sugar_box", "ycb/006_mustard_bottle", "ycb/011_banana",
    "ycb/021_bleach_cleanser", "ycb/035_power_drill", "ycb/052_extra_large_clamp", "ycb/019_pitcher_base",
    "tless/tless_obj_05", "tless/tless_obj_06", "tless/tless_obj_08", "tless/tless_obj_09",
    "tless/tless_obj_11", "tless/tless_obj_12", "tless/tless_obj_19",
]
WRONG_MM, WRONG_DEG = 5.0, 5.0


def _shared() -> Path:
    import os

    return Path(os.environ.get("CELL_SHARED", Path(__file__).resolve().parents[2].parent / "shared"))


def add_arguments(p) -> None:
    p.add_argument("--objects", default=",".join(DEFAULT_OBJECTS),
                   help="comma-separated meshes under ../shared/data/objects (without .ply)")
    p.add_argument("--poses", type=int, default=3, help="poses per object")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--hands", default=None, help="folder of hand images with *.landmarks.json "
                   "(default ../shared/data/hands); 'none' skips the hand part")
    p.add_argument("--json", help="write per-case records and the summary here")
    from .clutter import add_clutter_arguments

    add_clutter_arguments(p)


def run(args) -> int:
    if getattr(args, "clutter", False):
        from .clutter import run_clutter

        return run_clutter(args)
    out = {"localisation": _bench_localisation(args)}
    if args.hands != "none":
        out["hands"] = _bench_hands(Path(args.hands) if args.hands else _shared() / "data" / "hands")
    s = out["localisation"]["summary"]
    print(f"localisation: {s['n']} scenes, {s['accepted']} accepted, {s['failed']} failed, {s['wrong']} wrong "
          f"(>{WRONG_MM:.0f} mm or >{WRONG_DEG:.0f} deg)")
    print(f"  error median {s['median_trans_mm']:.2f} mm / {s['median_rot_deg']:.2f} deg "
          f"(p90 {s['p90_trans_mm']:.2f} mm / {s['p90_rot_deg']:.2f} deg) over accepted")
    print(f"  time median {s['median_time_ms']:.0f} ms, p90 {s['p90_time_ms']:.0f} ms wall per localisation; "
          f"median CPU {s['median_cpu_ms']:.0f} ms (all threads); load average at start "
          f"{s['load_average']:.1f} on {s['cpus']} cores")
    ok = s["median_trans_mm"] <= 2.0 and s["median_rot_deg"] <= 1.0 and s["median_time_ms"] <= 300
    print(f"  targets (median <= 2 mm, <= 1 deg, <= 300 ms): {'met' if ok else 'NOT met'}")
    if "hands" in out:
        h = out["hands"]["summary"]
        print(f"hands: {h['images']} images, {h['hands_matched']}/{h['hands_reference']} reference hands found, "
              f"landmark error median {h['median_px']:.3f} px, max {h['max_px']:.3f} px; "
              f"handedness agrees {h['handedness_agree']}/{h['hands_matched']}; "
              f"{h['median_ms']:.0f} ms per image")
        print(f"  target (median <= 5 px): {'met' if h['median_px'] <= 5 else 'NOT met'}")
    if args.json:
        from ..perception.io import write_json_atomic

        write_json_atomic(args.json, out)
    return 0


def _bench_localisation(args) -> dict:
    import os

    import open3d as o3d
    from drivers.camera.sim import SimCamera, SimObject, SimScene, resting_pose

    from ..model.object import load_object
    from ..perception.errors import PerceptionError
    from ..perception.localise import localise, prepare_model
    from ..perception.symmetry import discrete_symmetries, pose_error

    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    cam_cfg = load_all(CELL_YAML).camera
    loc_cfg = load_all(CELL_YAML).localisation
    rng = np.random.default_rng(args.seed)
    records = []
    load = os.getloadavg()[0]
    for name in [n.strip() for n in args.objects.split(",") if n.strip()]:
        model = load_object(_shared() / "data" / "objects" / f"{name}.ply", load_all(CELL_YAML).planner.object_sampling)
        t = time.perf_counter()
        tpl = prepare_model(model, loc_cfg)
        t_tpl = time.perf_counter() - t
        syms = discrete_symmetries(model)
        centre = model.mesh.bounds.mean(axis=0)
        for k in range(args.poses):
            pose = resting_pose(model.mesh, rng.uniform(-np.pi, np.pi), rng.uniform(-0.08, 0.08, 2), face_down=k)
            cam = SimCamera(cam_cfg.sim, cam_cfg.camera2base_matrix, SimScene([SimObject(model.mesh, pose)]))
            frame = cam.render(cam.scene, rng).frame
            gt = cam.object2camera(cam.scene.objects[0])
            rec = {"object": name, "pose": k, "symmetries": len(syms), "template_s": t_tpl}
            t, c = time.perf_counter(), time.process_time()
            try:
                res = localise(frame, tpl)
            except PerceptionError as e:
                rec.update(status="failed", error=e.code, message=e.message, time_s=time.perf_counter() - t,
                           cpu_s=time.process_time() - c)
                records.append(rec)
                print(f"  {name} pose {k}: {e.code}")
                continue
            te, re = pose_error(res.object2camera, gt, syms, centre)
            wrong = te * 1000 > WRONG_MM or np.degrees(re) > WRONG_DEG
            rec.update(status="wrong" if wrong else "ok", trans_mm=te * 1000, rot_deg=float(np.degrees(re)),
                       time_s=res.time_s, cpu_s=time.process_time() - c, fitness=res.fitness, rmse_mm=res.rmse_m * 1000,
                       agreement=res.agreement, stage_ms=dict(res.stage_ms))
            records.append(rec)
            print(f"  {name} pose {k}: {te * 1000:.2f} mm {np.degrees(re):.2f} deg {res.time_s * 1000:.0f} ms"
                  f"{'  WRONG' if wrong else ''}")
    acc = [r for r in records if r["status"] in ("ok", "wrong")]
    tr = np.array([r["trans_mm"] for r in acc]) if acc else np.array([np.nan])
    ro = np.array([r["rot_deg"] for r in acc]) if acc else np.array([np.nan])
    tm = np.array([r["time_s"] for r in records]) * 1000
    cpu = np.array([r["cpu_s"] for r in records]) * 1000
    summary = {"n": len(records), "accepted": len(acc), "failed": len(records) - len(acc),
               "wrong": sum(r["status"] == "wrong" for r in records),
               "median_trans_mm": float(np.median(tr)), "median_rot_deg": float(np.median(ro)),
               "p90_trans_mm": float(np.percentile(tr, 90)), "p90_rot_deg": float(np.percentile(ro, 90)),
               "median_time_ms": float(np.median(tm)), "p90_time_ms": float(np.percentile(tm, 90)),
               "median_cpu_ms": float(np.median(cpu)),
               "load_average": load, "cpus": os.cpu_count(),
               "objects_with_symmetry": sorted({r["object"] for r in records if r["symmetries"] > 1})}
    return {"summary": summary, "records": records}


def _bench_hands(folder: Path) -> dict:
    import json
    from drivers.hands.tracker import MediaPipeHands

    refs = sorted(folder.rglob("*.landmarks.json"))
    cfg = load_all(CELL_YAML).hands
    errs, records, times = [], [], []
    matched = total = agree = 0
    with MediaPipeHands(cfg.tracker) as tracker:
        for ref_path in refs:
            ref = json.loads(ref_path.read_text())
            img = ref_path.with_name(ref_path.name[: -len(".landmarks.json")])
            t = time.perf_counter()
            hands = tracker.detect_file(img)
            times.append(time.perf_counter() - t)
            size = np.array([ref["width"], ref["height"]], float)
            for rh in ref["hands"]:
                total += 1
                r = np.array([[p["x"], p["y"]] for p in rh["landmarks"]]) * size
                if not hands:
                    records.append({"image": str(img), "found": False})
                    continue
                d = [np.linalg.norm(h.landmarks_px - r, axis=1) for h in hands]
                j = int(np.argmin([x.mean() for x in d]))
                matched += 1
                agree += hands[j].handedness == rh["handedness"]
                errs.extend(d[j].tolist())
                records.append({"image": str(img), "found": True, "median_px": float(np.median(d[j])),
                                "max_px": float(d[j].max()), "handedness": hands[j].handedness,
                                "reference_handedness": rh["handedness"]})
    e = np.array(errs) if errs else np.array([np.inf])
    summary = {"images": len(refs), "hands_reference": total, "hands_matched": matched,
               "handedness_agree": agree, "median_px": float(np.median(e)), "max_px": float(e.max()),
               "median_ms": float(np.median(times) * 1000) if times else float("nan"),
               "mediapipe": tracker.info.get("mediapipe"), "numpy_in_worker": tracker.info.get("numpy")}
    return {"summary": summary, "records": records}
