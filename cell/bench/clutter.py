"""``cell bench perception --clutter``: localisation of known parts among others, on seeded
cluttered scenes (:mod:`cell.perception.clutter`) with the sensor model, and on request the
calibration of the confidence on the *tuning* seeds (``--calibrate``, ``--calibrate-colour``,
``--calibrate-answer``).

Per scene, every object at least ``bench.min_visible_fraction`` visible is asked for (up to
``max_targets_per_scene``, the most visible first); the others stay as clutter. An answer is
*correct* when its ADD(-S) error is below ``add_threshold`` x the part's diameter (BOP): ADD
modulo the part's discrete symmetries (:mod:`cell.perception.symmetry`), ADD-S for parts with a
continuous symmetry (6-fold or more found). *Wrong* = a pose returned with a larger error;
refusals (``not_found``, ``ambiguous``) are neither. Recall = correct / asked, per occlusion bin.
Time: wall and process CPU of :func:`localise_in_clutter` with a prepared template.

Parameters are tuned on ``bench.tune_seeds`` and reported on ``bench.report_seeds`` (disjoint).
"""

from __future__ import annotations

import os
import time

import numpy as np
from cell.config import CELL_YAML
from cell.configs import load_all


def add_clutter_arguments(p) -> None:
    p.add_argument("--clutter", action="store_true", help="cluttered-scene benchmark instead of single parts")
    p.add_argument("--seeds", default=None, help="FIRST:LAST scene seeds (default bench.report_seeds of config/clutter.yaml)")
    p.add_argument("--calibrate", action="store_true",
                   help="fit the confidence weights on bench.tune_seeds and print them (for config/perception.yaml)")
    p.add_argument("--calibrate-colour", action="store_true",
                   help="fit the bias and the colour term's weight with the other confidence weights fixed, on the "
                        "refined candidates of --seeds (default bench.tune_seeds); prints the weights")
    p.add_argument("--calibrate-answer", action="store_true",
                   help="fit decision.answer_weights (the refined detections' second confidence stage) on the refined "
                        "detections of --seeds (default bench.tune_seeds; tuning seeds only); prints the weights and "
                        "the decision replayed at bench.sweep_min_confidences")
    p.add_argument("--diagnose", action="store_true",
                   help="per miss, where the right pose was lost: (a) never generated, (b) ranked below a wrong one, "
                        "(c) found but refused (default seeds: bench.tune_seeds)")
    p.add_argument("--mode", choices=["scene", "part", "exclusive", "catalogue"], default=None,
                   help="scene: the asked parts of a scene localised together; part: one by one (default bench.mode); "
                        "exclusive: one by one, then no two answers claiming the same pixels (localise_exclusive); "
                        "catalogue: one by one, each answer refutable by the other parts of the catalogue (scene.objects) "
                        "localised on its pixels (localise_with_catalogue)")


class _Part:
    """A part's template, symmetries and error function (built once per mesh)."""

    def __init__(self, name: str, cfg):
        from ..model.object import load_object
        from ..perception.clutter import objects_root
        from ..perception.scene_match import prepare_clutter_model
        from ..perception.symmetry import discrete_symmetries

        model = load_object(objects_root() / f"{name}.ply", load_all(CELL_YAML).planner.object_sampling)
        self.tpl = prepare_clutter_model(model, cfg)
        self.syms = discrete_symmetries(model)
        self.continuous = len(self.syms) >= 6
        self.points = self.tpl.add_points

    def error(self, est: np.ndarray, gt: np.ndarray, strict: bool = False) -> float:
        """ADD(-S) [m] of ``est`` against ``gt`` (object2camera (4, 4)) modulo the part's
        equivalents (the turns the plan stage treats as the same part, ``decision.equivalent_*``),
        or with ``strict`` modulo its exact symmetries only (0.5 mm: a near-cuboid box's 180° twin
        is then a wrong pose)."""
        from ..perception.scene_match import _add_s

        if self.continuous:
            return _add_s(self.tpl, est, gt)
        pe = self.points @ est[:3, :3].T + est[:3, 3]
        best = np.inf
        for s in (self.syms if strict else self.tpl.equivalents):
            g = gt @ s
            pg = self.points @ g[:3, :3].T + g[:3, 3]
            best = min(best, float(np.linalg.norm(pe - pg, axis=1).mean()))
        return best


def _targets(scene, bench):
    objs = [o for o in scene.objects if o.visible_fraction >= bench.min_visible_fraction]
    objs.sort(key=lambda o: -o.visible_fraction)
    return objs[:bench.max_targets_per_scene]


def run_clutter(args) -> int:
    import open3d as o3d

    from ..perception.clutter import generate_scene
    from ..perception.errors import PerceptionError
    from ..perception.scene_match import localise_exclusive, localise_in_clutter, localise_scene, localise_with_catalogue

    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    ccfg = load_all(CELL_YAML).clutter
    lcfg = load_all(CELL_YAML).clutter_localisation
    bench = ccfg.bench
    if args.calibrate:
        return _calibrate(ccfg, lcfg)
    if getattr(args, "calibrate_colour", False):
        seeds = range(*((int(x) for x in args.seeds.split(":")) if args.seeds else bench.tune_seeds))
        return _calibrate_colour(ccfg, lcfg, seeds)
    if getattr(args, "calibrate_answer", False):
        seeds = range(*((int(x) for x in args.seeds.split(":")) if args.seeds else bench.tune_seeds))
        if seeds.start < bench.tune_seeds[0]:
            # the report split (0:20, bench.report_seeds) lies below the tuning seeds: never fitted on
            print(f"error: --calibrate-answer fits on tuning seeds only ({bench.tune_seeds[0]} and up); "
                  f"seeds {seeds.start}:{seeds.stop} include the report split (0:20, bench.report_seeds)")
            return 2
        return _calibrate_answer(ccfg, lcfg, seeds)
    if getattr(args, "diagnose", False):
        return _diagnose(ccfg, lcfg, args)
    first, last = (int(x) for x in args.seeds.split(":")) if args.seeds else bench.report_seeds
    if not (last <= bench.tune_seeds[0] or first >= bench.tune_seeds[1]):
        print(f"warning: seeds {first}:{last} overlap the tuning seeds {bench.tune_seeds[0]}:{bench.tune_seeds[1]}")
    parts: dict[str, _Part] = {}
    records = []
    load = os.getloadavg()[0]
    mode = args.mode or bench.mode
    catalogue = {}
    if mode == "catalogue":
        for name in ccfg.scene.objects:
            parts[name] = _Part(name, lcfg)
            catalogue[parts[name].tpl.name] = parts[name].tpl
    for seed in range(first, last):
        scene = generate_scene(seed, ccfg)
        targets = _targets(scene, bench)
        for o in targets:
            if o.name not in parts:
                parts[o.name] = _Part(o.name, lcfg)
        if mode in ("scene", "exclusive"):
            # every asked part of the scene in one call; its time is shared equally among them
            t, c = time.perf_counter(), time.process_time()
            joint = localise_scene if mode == "scene" else localise_exclusive
            answers = joint(scene.frame, {o.name: parts[o.name].tpl for o in targets}, lcfg)
            dt, dc = (time.perf_counter() - t) / len(targets), (time.process_time() - c) / len(targets)
        for o in targets:
            part = parts[o.name]
            rec = {"seed": seed, "object": o.name, "occlusion": o.occlusion, "objects_in_scene": len(scene.objects)}
            t, c = time.perf_counter(), time.process_time()
            try:
                if mode in ("scene", "exclusive"):
                    res = answers[o.name]
                    if isinstance(res, PerceptionError):
                        raise res
                elif mode == "catalogue":
                    # the part alone, its answer refutable by every other part the cell knows (config's
                    # scene.objects: the part catalogue, not the parts in view); templates built once, outside timing
                    res = localise_with_catalogue(scene.frame, part.tpl, catalogue, lcfg)
                else:
                    res = localise_in_clutter(scene.frame, part.tpl, lcfg)
                err = part.error(res.object2camera, o.object2camera)
                ok = err < bench.add_threshold * part.tpl.diameter
                strict = part.error(res.object2camera, o.object2camera, strict=True)
                from ..perception.symmetry import pose_error

                te, re = pose_error(res.object2camera, o.object2camera, part.tpl.equivalents, part.tpl.centre)
                rec.update(status="correct" if ok else "wrong", add_m=err, add_d=err / part.tpl.diameter,
                           strict_correct=bool(strict < bench.add_threshold * part.tpl.diameter),
                           trans_mm=te * 1000, rot_deg=float(np.degrees(re)) if not part.continuous else float("nan"),
                           score=res.score, visible_fraction=res.visible_fraction, confidence=res.best.confidence,
                           candidates=res.candidates, margin=res.margin)
            except PerceptionError as e:
                rec.update(status=e.code, message=e.message)
            if mode in ("scene", "exclusive"):
                rec.update(time_s=dt, cpu_s=dc)
            else:
                rec.update(time_s=time.perf_counter() - t, cpu_s=time.process_time() - c)
            records.append(rec)
            print(f"  seed {seed} {o.name:28s} occ {o.occlusion:4.2f}: {rec['status']}"
                  + (f" ADD {rec['add_d']:.3f} d, conf {rec['confidence']:.2f}" if "add_d" in rec else "")
                  + f"  {rec['time_s'] * 1000:.0f} ms", flush=True)
    summary = summarise(records, bench)
    print(f"clutter ({mode} mode): seeds {first}:{last} ({last - first} scenes, {len(records)} localisations), "
          f"load average at start {load:.1f} on {os.cpu_count()} cores")
    print("  recall / wrong modulo the part's equivalents (the plan stage's symmetric twins); 'strict': modulo its exact "
          "symmetries only")
    print(f"  {'occlusion':>10s} {'n':>4s} {'recall':>7s} {'strict':>7s} {'wrong':>5s} {'refused':>7s} {'med mm':>7s} "
          f"{'med deg':>7s} {'med ms':>7s} {'cpu ms':>7s}")
    for b in summary["bins"]:
        print(f"  {b['bin']:>10s} {b['n']:4d} {b['recall']:7.1%} {b['strict_recall']:7.1%} {b['wrong']:5d} {b['refused']:7d} "
              f"{b['median_trans_mm']:7.2f} {b['median_rot_deg']:7.2f} {b['median_time_ms']:7.0f} {b['median_cpu_ms']:7.0f}")
    t, tg = summary["total"], summary["targets"]
    print(f"  strict: recall < 50 % occl. {tg['strict_recall_lt50']:.1%}, 50-70 % {tg['strict_recall_50_70']:.1%}, "
          f"wrong {t['strict_wrong']} of {t['answers']} answers ({t['strict_wrong_share']:.1%})")
    print(f"  all: recall {t['recall']:.1%}, wrong {t['wrong']} of {t['answers']} answers ({t['wrong_share']:.1%}), "
          f"median {t['median_time_ms']:.0f} ms wall / {t['median_cpu_ms']:.0f} ms CPU per localisation")
    tg = summary["targets"]
    print(f"  targets: recall < 50 % occl. {tg['recall_lt50']:.1%} (>= 85 %), 50-70 % {tg['recall_50_70']:.1%} "
          f"(>= 60 %), wrong {t['wrong_share']:.1%} of answers (<= 1 %), median {t['median_time_ms']:.0f} ms (<= 500)")
    if getattr(args, "json", None):
        from ..perception.io import write_json_atomic

        write_json_atomic(args.json, {"clutter": {"summary": summary, "records": records}})
    return 0


def summarise(records: list[dict], bench) -> dict:
    edges = list(bench.occlusion_bins)
    bins = []

    def stats(rs, label):
        ok = [r for r in rs if r["status"] == "correct"]
        wrong = [r for r in rs if r["status"] == "wrong"]

        def med(key, sel):
            v = [r[key] for r in sel if key in r and np.isfinite(r[key])]
            return float(np.median(v)) if v else float("nan")

        strict = sum(bool(r.get("strict_correct")) for r in rs)
        return {"bin": label, "n": len(rs), "correct": len(ok), "wrong": len(wrong),
                "strict_correct": strict, "strict_recall": strict / len(rs) if rs else float("nan"),
                "refused": len(rs) - len(ok) - len(wrong), "recall": len(ok) / len(rs) if rs else float("nan"),
                "median_trans_mm": med("trans_mm", ok), "median_rot_deg": med("rot_deg", ok),
                "median_time_ms": 1000 * med("time_s", rs), "median_cpu_ms": 1000 * med("cpu_s", rs)}

    for lo, hi in zip(edges[:-1], edges[1:]):
        rs = [r for r in records if lo <= r["occlusion"] < hi or (hi == edges[-1] and r["occlusion"] == hi)]
        bins.append(stats(rs, f"{lo * 100:.0f}-{hi * 100:.0f}%"))
    total = stats(records, "all")
    answers = total["correct"] + total["wrong"]
    total.update(answers=answers, wrong_share=total["wrong"] / answers if answers else 0.0,
                 strict_wrong=answers - total["strict_correct"],
                 strict_wrong_share=(answers - total["strict_correct"]) / answers if answers else 0.0)
    lt50 = [r for r in records if r["occlusion"] < 0.5]
    mid = [r for r in records if 0.5 <= r["occlusion"] < 0.7]

    def rec(rs):
        return sum(r["status"] == "correct" for r in rs) / len(rs) if rs else float("nan")

    def strict(rs):
        return sum(bool(r.get("strict_correct")) for r in rs) / len(rs) if rs else float("nan")

    return {"bins": bins, "total": total, "targets": {"recall_lt50": rec(lt50), "recall_50_70": rec(mid),
                                                      "strict_recall_lt50": strict(lt50),
                                                      "strict_recall_50_70": strict(mid)}}


def miss_bucket(status: str, errors: list[float], threshold: float) -> str:
    """Where a part's answer was lost, from the call's outcome ``status`` (``correct``, ``wrong``
    or a refusal code) and the ADD(-S) errors [in diameters] of its refined candidates, best
    confidence first: ``a`` no refined candidate within ``threshold`` (candidate generation lost
    it, or the quick check and the clustering dropped it before verification), ``b`` a right one
    was refined but a wrong one ranks above it (verification), ``c`` the best-ranked is right but
    was refused (confidence, ambiguity, twin or table checks: the calibration)."""
    if status in ("correct", "wrong"):
        return status
    if errors and errors[0] < threshold:
        return "c"
    return "b" if any(e < threshold for e in errors) else "a"


STAGES = ("correct", "wrong", "refused: not_found", "refused: ambiguous", "outranked after refinement",
          "lost by the fine ICP", "below the fine cut", "lost by the coarse ICP", "below the coarse cut",
          "lost in quick check / clustering", "only votes within 0.2 d", "no vote within 0.2 d")


def miss_stage(status: str, right: dict, threshold: float) -> str:
    """The stage where a part's answer was lost (a finer split of :func:`miss_bucket`), from the
    call's outcome ``status`` and, per stage of :func:`~cell.perception.scene_match._detections`,
    the errors [in diameters] of its poses: ``right`` maps ``votes``, ``hyps`` (after the quick
    check and clustering), ``chosen`` (the distinct verified candidates given a coarse ICP pass),
    ``coarse`` (after it, best first), ``starts`` (those given the fine passes) and
    ``detections`` (the refined answers, best first) to error arrays. The first stage without a
    pose within ``threshold`` is where the truth was lost."""
    def has(k, t=threshold):
        return bool(np.any(np.asarray(right.get(k, ())) < t))

    if status in ("correct", "wrong"):
        return status
    det = np.asarray(right.get("detections", ()))
    if len(det) and det[0] < threshold:
        return "refused: ambiguous" if status == "ambiguous" else "refused: not_found"
    for key, stage in (("detections", "outranked after refinement"), ("starts", "lost by the fine ICP"),
                       ("coarse", "below the fine cut"), ("chosen", "lost by the coarse ICP"),
                       ("hyps", "below the coarse cut"), ("votes", "lost in quick check / clustering")):
        if has(key):
            return stage
    return "only votes within 0.2 d" if has("votes", 2 * threshold) else "no vote within 0.2 d"


def _errors(part, poses, gt: np.ndarray) -> np.ndarray:
    """ADD(-S) [in diameters] of each of ``poses`` (N, 4, 4) against ``gt`` modulo the part's
    equivalents, as :meth:`_Part.error` (batched: the votes are hundreds to thousands)."""
    from ..perception.scene_match import _add_s

    poses = np.asarray(poses, float).reshape(-1, 4, 4)
    if part.continuous:
        return np.array([_add_s(part.tpl, p, gt) for p in poses]) / part.tpl.diameter
    pe = part.points @ poses[:, :3, :3].transpose(0, 2, 1) + poses[:, None, :3, 3]
    best = np.full(len(poses), np.inf)
    for s in part.tpl.equivalents:
        g = gt @ s
        best = np.minimum(best, np.linalg.norm(pe - (part.points @ g[:3, :3].T + g[:3, 3]), axis=2).mean(axis=1))
    return best / part.tpl.diameter


def _diagnose(ccfg, lcfg, args) -> int:
    """Every asked part of the scenes (default ``bench.tune_seeds``) localised with the
    intermediate results kept; per occlusion bin the counts of :func:`miss_bucket`, and for the
    (a) misses whether a PPF vote within 0.2 d existed (lost in the quick check / clustering)."""
    import open3d as o3d

    from ..perception.clutter import generate_scene
    from ..perception.errors import PerceptionError
    from ..perception.scene_match import _SceneView, localise_in_clutter

    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    bench = ccfg.bench
    first, last = (int(x) for x in args.seeds.split(":")) if args.seeds else bench.tune_seeds
    parts: dict[str, _Part] = {}
    edges = list(bench.occlusion_bins)
    counts = [dict.fromkeys(("correct", "wrong", "a", "a_voted", "b", "c"), 0) for _ in edges[:-1]]
    stages = [dict.fromkeys(STAGES, 0) for _ in edges[:-1]]
    load = os.getloadavg()[0]
    wall: list[float] = []
    cpu: list[float] = []
    asks: list = []
    for seed in range(first, last):
        scene = generate_scene(seed, ccfg)
        view = _SceneView(scene.frame, lcfg, None, None, {})
        for o in _targets(scene, bench):
            part = parts.get(o.name) or parts.setdefault(o.name, _Part(o.name, lcfg))
            dbg: dict = {}
            t, c = time.perf_counter(), time.process_time()
            try:
                res = localise_in_clutter(scene.frame, part.tpl, lcfg, debug=dbg)
                ok = part.error(res.object2camera, o.object2camera) < bench.add_threshold * part.tpl.diameter
                status = "correct" if ok else "wrong"
            except PerceptionError as e:
                status = e.code
            wall.append(time.perf_counter() - t)
            cpu.append(time.process_time() - c)
            d = part.tpl.diameter
            errs = [part.error(x.object2camera, o.object2camera) / d for x in dbg.get("detections", [])]
            bucket = miss_bucket(status, errs, bench.add_threshold)
            per = {"votes": dbg.get("votes", np.zeros((0, 4, 4))), "hyps": dbg.get("hyps", []),
                   "chosen": dbg.get("chosen", []), "coarse": [x.object2camera for x in dbg.get("coarse", [])],
                   "starts": dbg.get("starts", [])}
            right = {key: _errors(part, v, o.object2camera) if len(v) else np.zeros(0) for key, v in per.items()}
            right["detections"] = np.asarray(errs)
            voted = bucket == "a" and bool(np.any(right["votes"] < 2 * bench.add_threshold))
            k = next(i for i, (lo, hi) in enumerate(zip(edges[:-1], edges[1:]))
                     if lo <= o.occlusion < hi or (hi == edges[-1] and o.occlusion == hi))
            counts[k][bucket] += 1
            counts[k]["a_voted"] += int(voted)
            stages[k][miss_stage(status, right, bench.add_threshold)] += 1
            # the decision's depth test of a rival (refute_*) reads the frame: kept with the ask for the replay
            asks.append((part, o, dbg.get("detections", []), view.evidence(part.tpl)))
            print(f"  seed {seed} {o.name:28s} occ {o.occlusion:4.2f}: {status:9s} -> {bucket}"
                  + (" (a vote within 0.2 d existed)" if voted else "")
                  + (f", best-ranked at {errs[0]:.2f} d, confidence {dbg['detections'][0].confidence:.2f}" if errs else ""),
                  flush=True)
    print(f"diagnosis: seeds {first}:{last}, {len(wall)} localisations, median {1000 * np.median(wall):.0f} ms wall / "
          f"{1000 * np.median(cpu):.0f} ms CPU (debug kept), load average at start {load:.1f} on {os.cpu_count()} cores")
    print(f"  {'occlusion':>10s} {'correct':>7s} {'wrong':>5s} {'(a)':>4s} {'(a) voted':>9s} {'(b)':>4s} {'(c)':>4s}")
    for (lo, hi), c in zip(zip(edges[:-1], edges[1:]), counts):
        print(f"  {f'{lo * 100:.0f}-{hi * 100:.0f}%':>10s} {c['correct']:7d} {c['wrong']:5d} {c['a']:4d} {c['a_voted']:9d} "
              f"{c['b']:4d} {c['c']:4d}")
    print("  where the truth was lost, by stage (the first stage without a pose within 0.1 d):")
    print(f"  {'':34s}" + "".join(f"{f'{lo * 100:.0f}-{hi * 100:.0f}%':>8s}" for lo, hi in zip(edges[:-1], edges[1:]))
          + f"{'< 50 %':>8s}")
    for st in STAGES:
        row = [c[st] for c in stages]
        below = sum(c[st] for c, hi in zip(stages, edges[1:]) if hi <= 0.5)
        print(f"  {st:34s}" + "".join(f"{v:8d}" for v in row) + f"{below:8d}")
    print("  the decision replayed on the same refined detections (right / wrong answers; right below 50 % occlusion):")
    for mu in bench.sweep_max_unknown_shares:
        cells = []
        for mc in bench.sweep_min_confidences:
            right, wrong, lt50 = replay_decision(asks, lcfg.decision, mc, mu, bench.add_threshold)
            cells.append(f"{mc:.2f}: {right:3d} / {wrong:2d} ({lt50:3d})")
        print(f"    max_unknown_share {mu:.2f}  min_confidence " + "   ".join(cells))
    return 0


def replay_decision(asks: list, dc, min_confidence: float, max_unknown_share: float,
                    threshold: float) -> tuple[int, int, int]:
    """Right and wrong answers, and right answers below 50 % occlusion, of :func:`_decide` run
    again on each ask's refined detections (``asks``: (part, scene object, detections)) with the
    operating point ``min_confidence`` / ``max_unknown_share`` (the rest of ``dc`` as it is). An
    ask may carry a fourth item, the ``evidence`` of :func:`_decide` on its frame (the rival's
    depth test, :meth:`~cell.perception.scene_match._SceneView.evidence`)."""
    import dataclasses

    from ..perception.errors import PerceptionError
    from ..perception.scene_match import _decide

    d2 = dataclasses.replace(dc, min_confidence=min_confidence, max_unknown_share=max_unknown_share)
    right = wrong = lt50 = 0
    for part, o, dets, *evidence in asks:
        try:
            res = _decide(part.tpl, dets, 0, d2, False, 0.0, {}, *evidence)
        except PerceptionError:
            continue
        if part.error(res.object2camera, o.object2camera) < threshold * part.tpl.diameter:
            right += 1
            lt50 += int(o.occlusion < 0.5)
        else:
            wrong += 1
    return right, wrong, lt50


def _calibrate(ccfg, lcfg) -> int:
    """Fit the logistic confidence on the refined candidates of the tuning scenes (plus a
    refinement started at the true pose, so that every part has positives), label = ADD(-S) <
    add_threshold x d; prints the weights for ``clutter.decision.confidence_weights``."""
    x, y = harvest(ccfg, lcfg, range(*ccfg.bench.tune_seeds))
    x[:, 5] = 0.0  # the unknown share held out: the sensor drops the part's own edges, so it
    # predicts a right pose in the samples, but at the decision it lets a pose over a depth hole win
    w = fit_logistic(x, y)
    p = 1 / (1 + np.exp(-x @ w))
    print("confidence_weights:", "[" + ", ".join(f"{v:.3f}" for v in w) + "]")
    for lo, hi in [(0, .2), (.2, .5), (.5, .8), (.8, .95), (.95, 1.01)]:
        sel = (p >= lo) & (p < hi)
        if sel.any():
            print(f"  predicted {lo:.2f}-{hi:.2f}: {sel.sum():4d} samples, {np.mean(y[sel]):.1%} right")
    return 0


COLOUR_FEATURE = 7  # confidence_features: the outline continuing in the part's colour


def _calibrate_colour(ccfg, lcfg, seeds) -> int:
    """Session 12: the bias and the colour term's weight fitted on the refined candidates of the
    scenes ``seeds`` as the localiser produced them (no refinement from the true pose), with the
    other weights of ``clutter.decision.confidence_weights`` fixed as an offset: they were fitted
    with the true-pose refinements, which a refit without them lost (fewer right answers at 0
    wrong on the tuning seeds, docs/perception.md); prints the weights."""
    x, y = harvest(ccfg, lcfg, seeds, true_starts=False)
    x[:, 5] = 0.0
    w0 = np.array(lcfg.decision.confidence_weights, float)
    free = [0, COLOUR_FEATURE]
    w0[free] = 0.0
    w = w0.copy()
    w[free] = fit_logistic(x[:, free], y, offset=x @ w0)
    print("confidence_weights:", "[" + ", ".join(f"{v:.3f}" for v in w) + "]")
    return 0


ANSWER_L2 = 1.0  # L2 penalty of the answer stage's fit (session 15's choice, docs/perception.md "Session 15")


def _calibrate_answer(ccfg, lcfg, seeds) -> int:
    """Session 15: ``decision.answer_weights`` fitted on every refined detection (the ones that
    reach the decision, twins included) of every asked part of the scenes ``seeds``, label =
    ADD(-S) < add_threshold x d; prints the weights, and the decision replayed on the same
    detections (right / wrong answers, right below 50 % occlusion in brackets) at every
    ``bench.sweep_min_confidences``: the first stage alone, the weights of the config, the fit
    2-fold (fitted on the even seeds, replayed on the odd, and back) and the fit in-sample."""
    asks = harvest_answers(ccfg, lcfg, seeds)
    w = fit_answer_weights(asks)
    n = sum(len(a[4]) for a in asks)
    print(f"calibrate-answer: seeds {seeds.start}:{seeds.stop}, {len(asks)} asks, {n} refined detections, "
          f"{int(sum(a[5].sum() for a in asks))} right (L2 {ANSWER_L2})")
    print("answer_weights:", "[" + ", ".join(f"{v:.3f}" for v in w) + "]")
    folds = [[a for a in asks if a[1] % 2 == k] for k in (0, 1)]
    fold_w = [fit_answer_weights(f) if any(len(a[4]) for a in f) else None for f in folds]
    for k, fw in enumerate(fold_w):
        if fw is not None:
            print(f"  fitted on the {('even', 'odd')[k]} seeds:", "[" + ", ".join(f"{v:.3f}" for v in fw) + "]")
    first_stage = np.zeros(len(w))
    first_stage[1] = 1.0  # the logit of the first-stage confidence alone
    bench, dc = ccfg.bench, lcfg.decision
    print("  the decision replayed (right / wrong (right below 50 %)) at min_confidence")
    rows = [("first stage alone", [(asks, first_stage)]),
            ("config's weights", [(asks, np.array(dc.answer_weights, float))]),
            ("2-fold", [(folds[1 - k], fw) for k, fw in enumerate(fold_w) if fw is not None]),
            ("in-sample", [(asks, np.round(w, 3))])]
    for name, parts in rows:
        cells = []
        for mc in bench.sweep_min_confidences:
            tot = np.zeros(3, int)
            for sub, ww in parts:
                tot += replay_decision(with_answer_weights(sub, ww), dc, mc, dc.max_unknown_share, bench.add_threshold)
            cells.append(f"{mc:.2f}: {tot[0]:3d} / {tot[1]:2d} ({tot[2]:3d})")
        print(f"    {name:18s} " + "   ".join(cells))
    return 0


def harvest_answers(ccfg, lcfg, seeds) -> list:
    """Per asked part of the scenes ``seeds``: (part, seed, scene object, evidence of the frame,
    its refined detections, their labels (D,), their :func:`answer_design` rows (D, F)); the
    first-stage confidence recomputed from each detection's counts (:func:`_confidence`, as
    ``_refine`` computes it before the recalibration), its outline continuation scaled by the
    detection's ``unbent`` as the recalibration takes it (:func:`answer_first_stage`)."""
    from ..perception.clutter import generate_scene
    from ..perception.errors import PerceptionError
    from ..perception.scene_match import (N_ANSWER_FEATURES, _confidence, _SceneView, answer_design, answer_first_stage,
                                         localise_in_clutter)

    bench, dc = ccfg.bench, lcfg.decision
    parts: dict[str, _Part] = {}
    asks = []
    for seed in seeds:
        scene = generate_scene(seed, ccfg)
        view = _SceneView(scene.frame, lcfg, None, None, {})
        for o in _targets(scene, bench):
            part = parts.get(o.name) or parts.setdefault(o.name, _Part(o.name, lcfg))
            dbg: dict = {}
            try:
                localise_in_clutter(scene.frame, part.tpl, lcfg, debug=dbg)
            except PerceptionError:
                pass
            dets = dbg.get("detections", [])
            rows = []
            for d in dets:
                f = {"residual": d.residual, "outline_edge": d.outline_edge, "outline_front": d.outline_front,
                     "tight_fit": d.tight_fit}
                sc = {"fit": d.fit, "violate": d.violate, "occluded": d.occluded, "unknown": d.unknown,
                      "continuation": d.continuation, "visible_fraction": d.visible_fraction,
                      "colour_continuation": d.colour_continuation}
                rows.append(answer_design(answer_first_stage(_confidence(sc, dc, d.fitness), d, dc), f))
            y = np.array([part.error(d.object2camera, o.object2camera) < bench.add_threshold * part.tpl.diameter
                          for d in dets], float)
            asks.append((part, seed, o, view.evidence(part.tpl), dets, y, np.array(rows).reshape(len(dets), N_ANSWER_FEATURES)))
        print(f"  seed {seed}: {len(asks)} asks, {sum(len(a[4]) for a in asks)} refined detections", flush=True)
    return asks


def fit_answer_weights(asks: list, l2: float = ANSWER_L2) -> np.ndarray:
    """``decision.answer_weights`` (N_ANSWER_FEATURES,): :func:`fit_logistic` on the refined
    detections of ``asks`` (:func:`harvest_answers`)."""
    x = np.vstack([a[6] for a in asks if len(a[4])])
    y = np.concatenate([a[5] for a in asks if len(a[4])])
    return fit_logistic(x, y, l2=l2)


def with_answer_weights(asks: list, w: np.ndarray) -> list:
    """``asks`` as :func:`replay_decision` takes them, (part, scene object, detections, evidence),
    each detection's confidence that of the answer weights ``w``, the detections ranked by it."""
    import dataclasses

    out = []
    for part, _, o, evidence, dets, _, x in asks:
        p = 1 / (1 + np.exp(-(x @ w))) if len(dets) else []
        ranked = sorted((dataclasses.replace(d, confidence=float(c)) for d, c in zip(dets, p)),
                        key=lambda d: -d.confidence)
        out.append((part, o, ranked, evidence))
    return out


def harvest(ccfg, lcfg, seeds, true_starts: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Calibration samples of the scenes ``seeds``: features (N, F) and labels (N,) of every
    refined candidate of every visible part (with ``true_starts`` one refinement starting at the
    true pose), and of one part that is not in the scene (all negatives)."""
    from ..perception.clutter import generate_scene
    from ..perception.errors import PerceptionError
    from ..perception.scene_match import confidence_features, localise_in_clutter

    bench = ccfg.bench
    parts: dict[str, _Part] = {}
    x, y = [], []
    for seed in seeds:
        scene = generate_scene(seed, ccfg)
        present = {o.name for o in scene.objects}
        absent = [n for n in ccfg.scene.objects if n not in present]
        asks = [(o.name, o.object2camera) for o in _targets(scene, bench)]
        asks.append((absent[seed % len(absent)], None))
        for name, gt in asks:
            part = parts.get(name) or parts.setdefault(name, _Part(name, lcfg))
            dbg: dict = {}
            try:
                localise_in_clutter(scene.frame, part.tpl, lcfg, extra_starts=[gt] if gt is not None and true_starts else [],
                                    debug=dbg)
            except PerceptionError:
                pass
            for d in dbg.get("detections", []):
                sc = {"fit": d.fit, "violate": d.violate, "occluded": d.occluded, "unknown": d.unknown,
                      "continuation": d.continuation, "visible_fraction": d.visible_fraction,
                      "colour_continuation": d.colour_continuation}
                x.append(confidence_features(sc, d.fitness))
                y.append(gt is not None and part.error(d.object2camera, gt) < bench.add_threshold * part.tpl.diameter)
        print(f"  seed {seed}: {len(y)} samples, {int(np.sum(y))} positive", flush=True)
    return np.array(x), np.array(y, float)


def fit_logistic(x: np.ndarray, y: np.ndarray, l2: float = 1e-2, iterations: int = 50,
                 offset: np.ndarray | None = None) -> np.ndarray:
    """Weights (F,) of ``P(y=1 | x) = 1 / (1 + exp(-(offset + x @ w)))`` by Newton's method with an
    L2 penalty (the first column is the bias, not penalised; ``offset`` (N,) a fixed part of the
    logit, 0 by default). Each step is halved until the penalised loss does not grow: on few or
    separable samples a full Newton step runs away."""
    off = np.zeros(len(x)) if offset is None else np.asarray(offset, float)
    w = np.zeros(x.shape[1])
    reg = np.full(x.shape[1], l2)
    reg[0] = 0.0

    def loss(w):
        z = off + x @ w
        # -log-likelihood, stable for large |z|: log(1 + e^z) - y z
        return float(np.sum(np.logaddexp(0.0, z) - y * z) + 0.5 * np.sum(reg * w * w))

    cur = loss(w)
    for _ in range(iterations):
        p = 1 / (1 + np.exp(-np.clip(off + x @ w, -500, 500)))
        g = x.T @ (p - y) + reg * w
        h = (x * (p * (1 - p))[:, None]).T @ x + np.diag(reg) + 1e-9 * np.eye(x.shape[1])
        step = np.linalg.solve(h, g)
        t = 1.0
        while t > 1e-6 and loss(w - t * step) > cur:
            t /= 2
        w = w - t * step
        new = loss(w)
        if abs(cur - new) < 1e-10 or np.abs(t * step).max() < 1e-8:
            break
        cur = new
    return w
