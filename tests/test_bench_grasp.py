"""``cell bench grasp``: its timing and counting rules (issue 14, "Fair benchmarks"), the split
handling, the record fields MES and test rigs read, and the oracle's LP bound.

Each accounting test is built so that a wrong implementation fails it: a setup that sleeps must
not show in the timed figure, a skill extraction that sleeps must, per-split numbers must be
computed from that split's records only.
"""

import gc
import json
import re
import subprocess
import sys
import time
import weakref
from dataclasses import dataclass

import numpy as np
import pytest

from cell.bench.grasp import BenchMethod, lfd_method, lower_bound_mean, object_setup, run_timed, summarise
from cell.grasp.demos import SplitConfig, load_demos, select_split, split_of
from cell.errors import CellError, InvalidDemonstration
from cell.grasp.isf import GraspResult, prepare_object, surface_fitting_error
from cell.model.object import load_object
from cell.config import CELL_YAML
from cell.configs import load_all

INF = np.inf
SPLITS = SplitConfig(tune=("subject-01", "subject-02", "subject-03"), test=("subject-04", "subject-05"))
GRIPPER = load_all(CELL_YAML).gripper


def test_lower_bound_is_the_cheapest_mix_that_meets_both_shares():
    # columns: both constraints met, place only, approach only, neither (best E_total, mm)
    e = np.array([[4.0, 1.0, 3.0, 1.0],
                  [2.0, 2.0, 2.0, 0.5],
                  [6.0, 1.0, INF, 1.0],
                  [3.0, 3.0, 1.0, 1.0]])
    # no constraint: every demo takes its cheapest column
    assert lower_bound_mean(e, 0.0, 0.0) == pytest.approx((1 + 0.5 + 1 + 1) / 4)
    # half at the approach: the two cheapest upgrades to an approach column are demo 1 (0.5 -> 2)
    # and demo 3 (1 -> 1)
    assert lower_bound_mean(e, 0.5, 0.0) == pytest.approx((1 + 2 + 1 + 1) / 4)
    # everything at the place and at the approach: column 0 only
    assert lower_bound_mean(e, 1.0, 1.0) == pytest.approx((4 + 2 + 6 + 3) / 4)
    # a demo with no candidate meeting both cannot satisfy "all of them at both"
    e[2, 0] = INF
    assert lower_bound_mean(e, 1.0, 1.0) == INF


# ---- splits -------------------------------------------------------------------------------


def test_split_of_uses_the_subject_prefix():
    assert split_of("subject-02_20200709_141931", SPLITS) == "tune"
    assert split_of("subject-05_20200820_143304", SPLITS) == "test"
    assert split_of("obj_01_demo_03", SPLITS) == "unsplit"
    # the subject is the whole prefix: subject-1 or subject-010 are not subject-01
    assert split_of("subject-010_x", SPLITS) == "unsplit"


def test_a_subject_in_both_splits_is_refused():
    with pytest.raises(Exception, match="both splits"):
        SplitConfig(tune=("subject-01",), test=("subject-01", "subject-04"))


def test_select_split_on_the_real_dexycb_files(shared_data):
    demos = load_demos(shared_data / "demos" / "dexycb")
    cfg = load_all(CELL_YAML).splits
    tune, test = select_split(demos, "tune", cfg), select_split(demos, "test", cfg)
    assert tune and test
    assert {d.name[:10] for d in tune} == {"subject-01", "subject-02", "subject-03"}
    assert {d.name[:10] for d in test} == {"subject-04", "subject-05"}
    assert len(tune) + len(test) == len(select_split(demos, "all", cfg)) == len(demos)


# ---- timing: setup outside, per-call work inside -------------------------------------------


@dataclass(frozen=True)
class FakeDemo:
    name: str
    object: str
    kind: str = "region"
    landmarks: None = None


def _result(e_total: float, t: float = 0.0) -> GraspResult:
    return GraspResult(np.eye(4), 0.05, e_total, 0.0, e_total, 3, t, "x")


def test_setup_is_timed_apart_and_never_inside_a_method():
    # a set-up inside the timed region would put a plan at >= setup_sleep + plan_sleep: the bound
    # below is setup_sleep, which leaves a plan 0.29 s of scheduling slack on a loaded CI box
    setup_sleep, plan_sleep = 0.3, 0.01
    calls = []

    def setup(obj):
        calls.append(obj)
        time.sleep(setup_sleep)

    def plan(obj, demo, index):
        time.sleep(plan_sleep)
        return _result(1.0), None

    demos = [FakeDemo("subject-01_a", "cup"), FakeDemo("subject-04_b", "cup"), FakeDemo("subject-04_c", "box")]
    recs, fails, setup_s = run_timed(demos, lambda name: f"obj:{name}", setup, [BenchMethod("m", plan)], SPLITS, GRIPPER)
    assert not fails and len(recs) == 3
    # once per object, before its first plan
    assert calls == ["obj:cup", "obj:box"]
    assert set(setup_s) == {"cup", "box"} and all(s >= setup_sleep for s in setup_s.values())
    for r in recs:
        assert plan_sleep <= r["time_s"] < setup_sleep, "setup leaked into the timed region"
    assert [r["split"] for r in recs] == ["tune", "test", "test"]


def test_cpu_clock_is_read_outside_the_wall_window(monkeypatch):
    """``time_s`` is the plan alone: the CPU-clock reads (a system call, ~5 µs here, the same
    for every method) are made to take 50 ms and must not show in it, while ``cpu_time_s``
    still covers the plan."""
    plan_sleep, clock_sleep = 0.005, 0.05
    real_clock, real_sleep = time.process_time, time.sleep

    def slow_clock():
        real_sleep(clock_sleep)
        return real_clock()

    def plan(obj, demo, index):
        real_sleep(plan_sleep)
        sum(range(20000))  # some CPU time inside the plan
        return _result(1.0), None

    monkeypatch.setattr(time, "process_time", slow_clock)
    recs, fails, _ = run_timed([FakeDemo("subject-01_a", "cup")], lambda name: name, lambda obj: None,
                               [BenchMethod("m", plan)], SPLITS, GRIPPER)
    assert not fails
    assert plan_sleep <= recs[0]["time_s"] < clock_sleep, "a CPU-clock read inside the wall-clock window"
    assert recs[0]["cpu_time_s"] > 0


class _Tracked:
    """A container the cyclic collector tracks (an instance with a ``__dict__``)."""


def _in_reach(o) -> bool:
    """Whether ``o`` is in one of the collector's three generations (not frozen)."""
    return any(x is o for g in range(3) for x in gc.get_objects(g))


def test_every_timed_call_starts_with_the_heap_before_it_frozen():
    """A collection inside a timed call walks only what that call allocated (as in the service,
    whose start-up heap is frozen): the object, the previous calls' allocations and the records are
    frozen before each call, and the young generation is empty, so a call that allocates fewer
    containers than the generation-0 threshold triggers no collection at all, even right after a
    call that left almost a threshold's worth alive; a cycle a call left as garbage is collected,
not frozen for good. Run without the freeze, the second call
    below crosses the threshold and collects inside its timing, and the checks of reach fail."""
    threshold = gc.get_threshold()[0]
    kept, seen, collections, cycles = [], [], [], []
    state = {"in": False}

    def on_gc(phase, info):
        if phase == "start" and state["in"]:
            collections.append(info["generation"])

    def plan(obj, demo, index):
        state["in"] = True
        try:
            seen.append((gc.get_count()[0], _in_reach(obj), any(_in_reach(k) for k in kept[-3:]),
                         [c() is None for c in cycles]))
            garbage = _Tracked()
            garbage.me = garbage  # a cycle, garbage when this call returns
            cycles.append(weakref.ref(garbage))
            del garbage
            # the first call leaves most of a threshold alive; the second allocates the rest and more
            n = threshold - threshold // 10 if index == 0 else threshold // 5
            kept.extend(_Tracked() for _ in range(n))
            return _result(1.0), None
        finally:
            state["in"] = False

    frozen_before = gc.get_freeze_count()
    gc.callbacks.append(on_gc)
    try:
        recs, fails, _ = run_timed([FakeDemo("subject-01_a", "cup"), FakeDemo("subject-04_b", "cup")],
                                   lambda name: _Tracked(), lambda obj: None, [BenchMethod("m", plan)], SPLITS,
                                   GRIPPER)
    finally:
        gc.callbacks.remove(on_gc)
    assert not fails and len(recs) == 2
    for young, obj_in_reach, kept_in_reach, freed in seen:
        assert all(freed), "garbage of an earlier call was frozen instead of collected"
        assert young <= threshold // 20, "the young generation was not empty at the start of a timed call"
        assert not obj_in_reach, "the object was not frozen before the timed call"
        assert not kept_in_reach, "an earlier call's allocations were not frozen"
    assert collections == [], f"a collection ran inside a timed call (generations {collections})"
    if frozen_before == 0:
        assert gc.get_freeze_count() == 0, "the heap was not given back after the run"


@pytest.mark.parametrize("kind", ["hand", "region"])
def test_lfd_timing_includes_skill_extraction(shared_data, monkeypatch, kind):
    """LfD's timed call must contain Eq. 1-2: a skill extraction that sleeps shows in time_s. A
    hand demonstration's skill is extracted inside ``plan_lfd_hand``'s compiled call, so that
    call is made to sleep; a region demonstration's is ``demo.skill``."""
    import cell.grasp.isf as isf

    cfg = load_all(CELL_YAML).planner
    real = [d for d in load_demos(shared_data / "demos" / "dexycb") if d.object == "025_mug"][0]
    obj = load_object(shared_data / "objects" / "ycb" / "025_mug.ply", load_all(CELL_YAML).planner.object_sampling)
    prepare_object(obj, cfg)
    slow = 0.08

    class SlowSkillDemo:
        name, object, landmarks, handedness = real.name, real.object, real.landmarks, real.handedness

        def skill(self, o, d1, d2):
            time.sleep(slow)
            return real.skill(o, d1, d2)

    SlowSkillDemo.kind = kind
    if kind == "hand":
        kernel = isf._lfd_hand_kernel

        def slow_kernel(*a):
            time.sleep(slow)
            return kernel(*a)

        monkeypatch.setattr(isf, "_lfd_hand_kernel", slow_kernel)
    recs, fails, _ = run_timed([SlowSkillDemo()], lambda n: obj, lambda o: None, [lfd_method(GRIPPER, cfg)],
                               SPLITS, GRIPPER)
    assert not fails
    assert recs[0]["time_s"] >= slow
    assert recs[0]["approach_error_deg"] is not None and ("pad_mid_to_tips_mm" in recs[0]) == (kind == "hand")


# ---- counting ------------------------------------------------------------------------------


def _rec(demo, method, split, e, t, app=None, tips=None):
    r = {"demo": demo, "object": "o", "method": method, "split": split, "E_total_mm": e, "time_s": t,
         "cpu_time_s": t, "approach_error_deg": app}
    if tips is not None:
        r["pad_mid_to_tips_mm"] = tips
    return r


def test_summary_counts_each_split_from_its_own_records():
    recs = [
        _rec("a", "lfd", "tune", 1.0, 0.001, 1.0, 10.0), _rec("a", "isf", "tune", 0.5, 0.004),
        _rec("b", "lfd", "tune", 3.0, 0.003, 2.0, 30.0), _rec("b", "isf", "tune", 0.7, 0.012),
        _rec("c", "lfd", "test", 5.0, 0.010, 9.0, 20.0), _rec("c", "isf", "test", 2.0, 0.020),
    ]
    s = summarise(recs, [])
    assert s["n_demos"] == 3
    tune, test = s["splits"]["tune"], s["splits"]["test"]
    assert "unsplit" not in s["splits"]
    assert tune["lfd"]["n"] == 2 and test["lfd"]["n"] == 1
    assert tune["lfd"]["E_total_mean_mm"] == pytest.approx(2.0)
    assert test["lfd"]["E_total_mean_mm"] == pytest.approx(5.0)
    assert s["lfd"]["E_total_mean_mm"] == pytest.approx(3.0)
    # the ratio of medians within one split, not a mix of splits
    assert tune["isf_lfd_median_time_ratio"] == pytest.approx(0.008 / 0.002)
    assert test["isf_lfd_median_time_ratio"] == pytest.approx(2.0)
    # place: within 25 mm (10 and 20 yes, 30 no)
    assert tune["lfd"]["share_within_25mm"] == pytest.approx(0.5)
    assert s["lfd"]["share_within_25mm"] == pytest.approx(2 / 3)
    assert tune["lfd"]["approach_error_median_deg"] == pytest.approx(1.5)
    assert s["lfd"]["time_p99_s"] == pytest.approx(np.percentile([0.001, 0.003, 0.010], 99))


def test_failures_are_recorded_not_counted():
    from cell.errors import PlanningFailed

    def plan(obj, demo, index):
        if demo.name.endswith("bad"):
            raise PlanningFailed("no start")
        return _result(2.0), None

    demos = [FakeDemo("subject-04_ok", "o"), FakeDemo("subject-04_bad", "o")]
    recs, fails, _ = run_timed(demos, lambda n: n, lambda o: None, [BenchMethod("isf", plan)], SPLITS, GRIPPER)
    assert [r["demo"] for r in recs] == ["subject-04_ok"]
    assert [(f["demo"], f["method"], f["split"], f["error"]) for f in fails] == [
        ("subject-04_bad", "isf", "test", PlanningFailed.code)]
    assert summarise(recs, fails)["isf"]["n"] == 1


# ---- the metric ----------------------------------------------------------------------------


def test_metric_has_no_distance_cut_off():
    """Pads far from every surface still count, at their true distance: E_p grows linearly with
    the offset (a cut-off would clip it or drop the far samples)."""
    from cell.builtin import make_box_part_mesh
    from cell.model.object import ObjectModel, ObjectSamplingConfig
    from cell.transforms import make_transform

    cfg = load_all(CELL_YAML).planner
    box = ObjectModel.from_trimesh(make_box_part_mesh((0.06, 0.045, 0.08)), "box",
                                   ObjectSamplingConfig(0.0015, 80000, 0, cfg.object_sampling.crease_deg))
    pose = make_transform(np.column_stack([[0, 1.0, 0], [1.0, 0, 0], [0, 0, -1.0]]), [0, 0, 0.065])
    for extra in (0.0, 0.05, 0.10):  # up to 50 mm off each face: past match_radius (40 mm)
        e_p, e_n, _ = surface_fitting_error(box, GRIPPER, pose, 0.06 + 2 * extra, cfg.metric.lambda_mm)
        assert e_p == pytest.approx(extra * 1e3, abs=0.1)
        assert e_n < 1e-9


def test_bench_grasp_records_on_real_demos(shared_data, tmp_path):
    out = tmp_path / "g.json"
    r = subprocess.run([sys.executable, "-m", "cell.cli", "bench", "grasp", "--objects", str(shared_data / "objects" / "ycb"),
                        "--demos", str(shared_data / "demos" / "dexycb"), "--split", "test", "--limit", "3",
                        "--json", str(out)], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    assert "ISF/LfD median-time ratio" in r.stdout and "load average" in r.stdout
    assert "-- split test: 3 demos" in r.stdout and "-- split tune: no demonstrations" in r.stdout
    recs = json.loads(out.read_text())
    assert {x["method"] for x in recs} == {"isf", "lfd"} and len(recs) == 6
    assert {x["split"] for x in recs} == {"test"}
    cfg = load_all(CELL_YAML).planner
    objs = {}
    for x in recs:
        for key in ("demo", "object", "method", "E_total_mm", "E_p_mm", "E_n", "time_s", "iterations",
                    "opening_m", "gripper2object", "pads", "approach_error_deg"):
            assert key in x
        t = np.array(x["gripper2object"])
        assert t.shape == (4, 4) and np.allclose(t[:3, :3] @ t[:3, :3].T, np.eye(3), atol=1e-9)
        assert len(x["pads"]) == 2 and all(len(p["center"]) == 3 and len(p["normal"]) == 3 for p in x["pads"])
        # the reported error is the Table 1 metric of the reported pose, recomputed independently
        obj = objs.setdefault(x["object"], load_object(shared_data / "objects" / "ycb" / f"{x['object']}.ply", load_all(CELL_YAML).planner.object_sampling))
        e_p, e_n, e_t = surface_fitting_error(obj, GRIPPER, t, x["opening_m"], cfg.metric.lambda_mm)
        assert (x["E_p_mm"], x["E_n"], x["E_total_mm"]) == pytest.approx((e_p, e_n, e_t), rel=1e-6, abs=1e-9)
        assert (x["approach_error_deg"] is None) == (x["method"] == "isf")
    summary = json.loads((tmp_path / "g.summary.json").read_text())
    lfd_t = sorted(x["time_s"] for x in recs if x["method"] == "lfd")
    isf_t = sorted(x["time_s"] for x in recs if x["method"] == "isf")
    # the ratio is the ratio of this run's medians
    assert summary["isf_lfd_median_time_ratio"] == pytest.approx(isf_t[1] / lfd_t[1])
    assert summary["splits"]["test"]["isf_lfd_median_time_ratio"] == pytest.approx(isf_t[1] / lfd_t[1])
    assert set(summary["setup_s"]["per_object"]) == {x["object"] for x in recs}
    assert len(summary["load_average_before"]) == 3 and len(summary["load_average_after"]) == 3


# ---- per-object work stays per object, for both methods -------------------------------------


def test_prepared_object_needs_no_per_object_work_inside_either_plan(shared_data, monkeypatch):
    """After prepare_object, neither planner may rebuild per-object state inside its call (ISF's
    k-means/SVD, the loop's tree): the constructors are made to fail, so recomputing them would
    raise. Each call sets the loop up once for all its starts (one _Fit per call, both methods)."""
    import cell.grasp.isf as isf
    import cell.grasp.kernel as kernel

    cfg = load_all(CELL_YAML).planner
    demo = [d for d in load_demos(shared_data / "demos" / "dexycb") if d.object == "025_mug"][0]
    obj = load_object(shared_data / "objects" / "ycb" / "025_mug.ply", cfg.object_sampling)
    prepare_object(obj, cfg)

    def forbidden(*a, **k):
        raise AssertionError("per-object work inside a timed plan")

    monkeypatch.setattr(isf, "kmeans2", forbidden)
    monkeypatch.setattr(kernel, "build_tree", forbidden)
    fits = []
    real_fit = isf._Fit

    class CountingFit(real_fit):
        def __init__(self, *a, **k):
            fits.append(1)
            super().__init__(*a, **k)

    monkeypatch.setattr(isf, "_Fit", CountingFit)
    r_isf = isf.plan_isf(obj, GRIPPER, cfg, order_seed=3)
    assert len(fits) == 1 and r_isf.restarts >= 1
    cols = obj.__dict__["_sample_columns"]  # Eq. 1-2's coordinate columns: built by prepare_object
    r_lfd = isf.plan_lfd(obj, GRIPPER, demo.skill(obj, GRIPPER.d1, GRIPPER.d2), cfg)
    assert len(fits) == 2 and np.isfinite(r_lfd.E_total_mm)
    assert obj.__dict__["_sample_columns"] is cols


def test_bench_setup_leaves_no_per_object_set_up_to_the_first_plan_of_either_method(shared_data, monkeypatch):
    """The bench's per-object setup (object_setup) must also build what the first plan on an
    object would otherwise build inside its timing: plan_lfd_hand's compiled-call arguments
    (their builder is made to fail afterwards) and ISF's target-free phase-1 mask (the same
    array in every ISF call on the object, not a fresh one per call)."""
    import cell.grasp.isf as isf

    cfg = load_all(CELL_YAML).planner
    demo = [d for d in load_demos(shared_data / "demos" / "dexycb") if d.object == "025_mug"][0]
    obj = load_object(shared_data / "objects" / "ycb" / "025_mug.ply", cfg.object_sampling)
    object_setup(cfg, GRIPPER)(obj)
    want, want_skill = isf.plan_lfd_hand(obj, GRIPPER, demo.landmarks, demo.handedness, cfg)

    def forbidden(*a, **k):
        raise AssertionError("per-object set-up inside a timed plan")

    fresh = load_object(shared_data / "objects" / "ycb" / "025_mug.ply", cfg.object_sampling)
    object_setup(cfg, GRIPPER)(fresh)
    monkeypatch.setattr(isf, "_lfd_hand_args", forbidden)
    got, skill = isf.plan_lfd_hand(fresh, GRIPPER, demo.landmarks, demo.handedness, cfg)
    assert np.array_equal(got.gripper2object, want.gripper2object) and got.E_total_mm == want.E_total_mm
    assert np.array_equal(skill.contact_indices, want_skill.contact_indices)
    masks = []
    real_fit = isf._Fit

    class RecordingFit(real_fit):
        def __init__(self, *a, **k):
            super().__init__(*a, **k)
            masks.append(self.mask)

    monkeypatch.setattr(isf, "_Fit", RecordingFit)
    a = isf.plan_isf(fresh, GRIPPER, cfg, order_seed=3)
    b = isf.plan_isf(fresh, GRIPPER, cfg, order_seed=4)
    assert len(masks) == 2 and masks[0] is masks[1] and masks[0].shape == (len(fresh.points),)
    assert not masks[0].any() and np.isfinite(a.E_total_mm) and np.isfinite(b.E_total_mm)


def test_one_set_up_per_call_gives_the_same_fit_as_one_per_start(shared_data):
    """The set-up shared by a call's starts (_Fit) must hand the loop what refine() builds for a
    single start: the same start through both paths gives the same grasp, to the bit."""
    import cell.grasp.isf as isf

    cfg = load_all(CELL_YAML).planner
    demo = [d for d in load_demos(shared_data / "demos" / "dexycb") if d.object == "006_mustard_bottle"][0]
    obj = load_object(shared_data / "objects" / "ycb" / "006_mustard_bottle.ply", cfg.object_sampling)
    prepare_object(obj, cfg)
    skill = demo.skill(obj, GRIPPER.d1, GRIPPER.d2)
    fit = isf._Fit(obj, GRIPPER, cfg, skill, False, skill.contact_indices, True, False)
    init = isf.initial_pose_from_skill(obj, skill)
    for spin in (0.0, 0.7):
        start = init.copy()
        start[:3, :3] = isf.rotation_from_rotvec(init[:3, 2] * spin) @ init[:3, :3]
        a = fit.run(start, 0.05, "lfd")
        b = isf.refine(obj, GRIPPER, start, 0.05, cfg, skill=skill)
        assert np.array_equal(a.gripper2object, b.gripper2object) and a.E_total_mm == b.E_total_mm
        assert a.iterations == b.iterations and a.history == b.history



def test_loop_parameters_kept_per_config_are_that_configs():
    """_Fit keeps the loop's parameter vectors per (config, kind of fit) on the gripper instead of
    filling them on every call: each config must still get its own numbers (also after older
    entries were dropped), every fit its own float vector (each run writes its start opening into
    it), and an ISF fit (no skill, no mask) not an LfD fit's flags."""
    from dataclasses import replace

    import cell.grasp.isf as isf
    from cell.builtin import make_box_part_mesh
    from cell.grasp import kernel
    from cell.grasp.skill import Skill
    from cell.model.object import ObjectModel

    base = load_all(CELL_YAML).planner
    box = ObjectModel.from_trimesh(make_box_part_mesh((0.06, 0.045, 0.08)), "box", base.object_sampling)
    isf.prepare_object(box, base, clusters=False)
    idx = np.flatnonzero(box.points[:, 2] > 0.05)
    skill = Skill.from_region(box, idx, [0.0, 0.0, -1.0], closing_axis=[1.0, 0.0, 0.0])
    cfgs = [replace(base, lfd=replace(base.lfd, max_step_m=0.001 * (i + 1), max_iterations=10 + i)) for i in range(40)]
    for c in cfgs + cfgs[:3]:
        fit = isf._Fit(box, GRIPPER, c, skill, False, skill.contact_indices, True, False)
        assert fit.fp[kernel.F_MAX_STEP_M] == c.lfd.max_step_m and fit.ip[kernel.I_MAX_ITER] == c.lfd.max_iterations
        assert fit.ip[kernel.I_HAS_MASK] and fit.ip[kernel.I_USE_APPROACH] and fit.ip[kernel.I_USE_ANCHOR]
    a = isf._Fit(box, GRIPPER, base, skill, False, skill.contact_indices, True, False)
    b = isf._Fit(box, GRIPPER, base, skill, False, skill.contact_indices, True, False)
    assert a.fp is not b.fp
    a.run(isf.initial_pose_from_skill(box, skill), 0.07, "lfd")
    assert a.fp[kernel.F_D0] == 0.07 and b.fp[kernel.F_D0] != 0.07
    plain = isf._Fit(box, GRIPPER, base, None, False, None, True, False)
    assert not plain.ip[kernel.I_HAS_MASK] and not plain.ip[kernel.I_USE_APPROACH] and not plain.ip[kernel.I_USE_ANCHOR]
    assert not plain.mask.any()

# ---- the compiled per-call pieces give numpy's numbers --------------------------------------


def _numpy_hand_plane(lm, chain):
    """The hand plane as the numpy formula of docs/grasp.md (the reference the kernel must match)."""
    thumb_root, finger_root = lm[1], lm[chain[0]]
    gap = finger_root - thumb_root
    y = gap / np.linalg.norm(gap)
    joints = lm[[1, 2, 3, 4] + list(chain)]
    _, _, vt = np.linalg.svd(joints - joints.mean(axis=0), full_matrices=False)
    x = vt[2] - (vt[2] @ y) * y
    x /= np.linalg.norm(x)
    z = np.cross(x, y)
    if z @ (lm[5] - lm[0]) < 0:
        x, z = -x, -z
    t = np.eye(4)
    t[:3, 0], t[:3, 1], t[:3, 2], t[:3, 3] = x, y, z, (thumb_root + finger_root) / 2
    return t


def test_compiled_hand_plane_and_region_match_numpy_on_every_real_demo(shared_data):
    """The compiled hand plane equals the numpy formula (LAPACK's SVD) on every DexYCB demo and
    its mirror to rounding (its own Jacobi SVD: 7e-15 at most on these 892 planes, so 1e-13
    here), and on the mug's demos the contact region from it is the very region numpy's plane
    gives (Eq. 1 ∧ Eq. 2 from the two masks), as is the one-pass region of the compiled plane."""
    from cell.grasp.skill import HandPlane, contact_region, fit_hand_plane, origin_distance_mask, plane_distance_mask

    demos = load_demos(shared_data / "demos" / "dexycb")
    mirror = np.diag([-1.0, 1.0, 1.0])
    for d in demos:
        for lm, hand in ((d.landmarks, "left"), (d.landmarks @ mirror, "right")):
            for finger, chain in (("index", (5, 6, 7, 8)), ("middle", (9, 10, 11, 12))):
                got = fit_hand_plane(lm, hand, finger).hand2object
                want = _numpy_hand_plane(lm, chain)
                assert np.allclose(got[:3, :3], want[:3, :3], rtol=0, atol=1e-13), d.name
                assert np.allclose(got[:3, 3], want[:3, 3], rtol=0, atol=1e-15)
    cfg = load_all(CELL_YAML).planner
    obj = load_object(shared_data / "objects" / "ycb" / "025_mug.ply", cfg.object_sampling)
    for d in [d for d in demos if d.object == "025_mug"]:
        plane = fit_hand_plane(d.landmarks, d.handedness)
        numpy_plane = HandPlane(hand2object=_numpy_hand_plane(d.landmarks, (5, 6, 7, 8)), finger="index")
        for p in (plane, numpy_plane):
            want = np.flatnonzero(plane_distance_mask(obj.points, p.coefficients, GRIPPER.d1)
                                  & origin_distance_mask(obj.points, p.origin.copy(), GRIPPER.d2))
            assert np.array_equal(contact_region(obj, plane, GRIPPER.d1, GRIPPER.d2), want)


def test_jacobi_plane_normal_is_the_smallest_singular_vector():
    """``_plane_normal`` (the hand plane's SVD, written out) against numpy's SVD: the normal is
    the right singular vector of the smallest singular value (up to sign) and the returned
    spread the middle singular value, on random point sets of 8 (the hand's joints) with
    spreads from isotropic to nearly flat and nearly collinear, in any column order. Taking the
    largest or the middle vector, or the wrong singular value, fails it."""
    from cell.grasp.skill import _plane_normal

    rng = np.random.default_rng(5)
    for trial in range(300):
        scale = np.array([0.05, 0.02, 10.0 ** rng.uniform(-6, -1.5)])[rng.permutation(3)]
        rot = np.linalg.qr(rng.normal(size=(3, 3)))[0]
        a = (rng.normal(size=(8, 3)) * scale) @ rot.T
        a -= a.mean(axis=0)
        _, sv, vt = np.linalg.svd(a, full_matrices=False)
        normal = np.empty(3)
        mid = _plane_normal(a, normal)
        assert abs(abs(normal @ vt[2]) - 1.0) < 1e-12, trial
        assert np.linalg.norm(normal) == pytest.approx(1.0, abs=1e-14)
        assert mid == pytest.approx(sv[1], rel=1e-12, abs=1e-16)
    # collinear joints: no plane (the kernel's "collinear" error reads this spread)
    line = np.outer(np.linspace(-1, 1, 8), [0.01, 0.02, 0.03])
    assert _plane_normal(line, np.empty(3)) < 1e-12


def test_warm_started_nearest_sample_is_the_exact_nearest(shared_data):
    """The loop's query seeded with a stale neighbour (knn1_warm) must still return the exact
    nearest sample: checked against scipy's tree for points near and far from the surface, with
    seeds that are deliberately bad (a random sample)."""
    from scipy.spatial import cKDTree

    import cell.grasp.kernel as kernel

    cfg = load_all(CELL_YAML).planner
    obj = load_object(shared_data / "objects" / "ycb" / "025_mug.ply", cfg.object_sampling)
    tree = kernel.object_tree(obj)
    rng = np.random.default_rng(1)
    q = obj.points[rng.integers(0, len(obj.points), 400)] + rng.normal(size=(400, 3)) * np.repeat(
        [0.0005, 0.004, 0.03, 0.1], 100)[:, None]
    prev = rng.integers(0, len(tree.points), (400, 1))
    d = np.empty((400, 1))
    i = np.empty((400, 1), np.int64)
    a = tree.arrays()
    kernel.knn1_warm(a[0], *a[2:], np.ascontiguousarray(q), prev, d, i)
    want_d, want_i = cKDTree(obj.points).query(q)
    assert np.allclose(d[:, 0], want_d, rtol=0, atol=1e-15)
    assert np.array_equal(tree.perm[i[:, 0]], want_i)


def test_neighbour_list_shortcut_is_exact_where_it_is_taken(shared_data):
    """The warm query's shortcut (a query within half the neighbour-list radius of its seed is
    answered from the seed's list, ``kernel.knn1_warm``) and the phase-1 k-nearest from the list
    (``kernel._knn_from_list``) must give scipy's answer. Queries sit 0-4 mm off the surface with
    seeds 0-3 mm from the query's true nearest, as in the loop, so that most take the shortcut
    (asserted) and some lie near its limit; a bound of R instead of R/2 (or R - r) gives wrong
    neighbours on these."""
    from scipy.spatial import cKDTree

    import cell.grasp.kernel as kernel

    cfg = load_all(CELL_YAML).planner
    obj = load_object(shared_data / "objects" / "ycb" / "025_mug.ply", cfg.object_sampling)
    tree = kernel.object_tree(obj)
    rng = np.random.default_rng(2)
    n = 3000
    at = rng.integers(0, len(obj.points), n)
    q = np.ascontiguousarray(obj.points[at] + obj.normals[at] * rng.uniform(0.0, 0.004, n)[:, None]
                             + rng.normal(size=(n, 3)) * 0.0007)
    ref = cKDTree(tree.points)
    # seeds: the nearest sample of a point up to 3 mm from the query
    _, seed = ref.query(q + rng.normal(size=(n, 3)) * rng.uniform(0.0, 0.0017, n)[:, None])
    prev = np.ascontiguousarray(seed.reshape(-1, 1), dtype=np.int64)
    d = np.empty((n, 1))
    i = np.empty((n, 1), np.int64)
    a = tree.arrays()
    kernel.knn1_warm(a[0], *a[2:], q, prev, d, i)
    want_d, want_i = ref.query(q, 4)
    assert np.allclose(d[:, 0], want_d[:, 0], rtol=0, atol=1e-15)
    assert np.array_equal(i[:, 0], want_i[:, 0])
    seed_d2 = np.sum((tree.points[seed] - q) ** 2, axis=1)
    shortcut = 4.0 * seed_d2 <= tree.nb_r[seed] ** 2
    assert 0.3 < shortcut.mean() < 1.0  # both paths are exercised
    # the k = 4 list answer, wherever it claims exactness
    d2k = np.empty(4)
    ik = np.empty(4, np.int64)
    claimed = 0
    for m in range(n):
        j, r = int(want_i[m, 0]), float(want_d[m, 0])
        if kernel._knn_from_list(tree.points, tree.nb, tree.nb_r, j, r, q[m, 0], q[m, 1], q[m, 2], 4, d2k, ik):
            claimed += 1
            assert np.array_equal(ik, want_i[m]), m
            assert np.allclose(np.sqrt(d2k), want_d[m], rtol=0, atol=1e-15)
    assert claimed > n // 3
    # every list holds the sample's nearest other samples, and nothing outside is nearer than R
    dd, ii = ref.query(tree.points[:200], kernel.NEIGHBOURS + 1)
    for j in range(200):
        assert set(tree.nb[j]) == set(ii[j]) - {j}
        assert tree.nb_r[j] <= dd[j, -1]


def _demos_on_their_objects(shared_data, cfg, every, **prepare):
    """Every ``every``-th DexYCB demo with its YCB object, each object loaded and prepared
    (``prepare_object(obj, cfg, **prepare)``) once."""
    objects = {}
    for demo in load_demos(shared_data / "demos" / "dexycb")[::every]:
        if demo.object not in objects:
            obj = load_object(shared_data / "objects" / "ycb" / f"{demo.object}.ply", cfg.object_sampling)
            prepare_object(obj, cfg, **prepare)
            objects[demo.object] = obj
        yield demo, objects[demo.object]


def test_loop_counted_region_share_is_the_python_region_share(shared_data):
    """plan_lfd's on-region test reads the share the loop counted on its last match
    (GraspResult.target_share); it must be region_share's at the result, start by start, on
    real demos and turned starts, and it must depend on the region: a count that ignored the
    region (the contact share) differs on some of these runs."""
    import cell.grasp.isf as isf

    cfg = load_all(CELL_YAML).planner
    runs = differs = 0
    for demo, obj in _demos_on_their_objects(shared_data, cfg, 9):
        skill = demo.skill(obj, GRIPPER.d1, GRIPPER.d2)
        region = np.zeros(len(obj.points), bool)
        region[skill.contact_indices] = True
        fit = isf._Fit(obj, GRIPPER, cfg, skill, False, skill.contact_indices, True, False)
        init = isf.initial_pose_from_skill(obj, skill)
        for spin in (0.0, 1.2, 2.4):
            start = init.copy()
            start[:3, :3] = isf.rotation_from_rotvec(init[:3, 2] * spin) @ init[:3, :3]
            r = fit.run(start, 0.05, "lfd")
            want = isf.region_share(obj, GRIPPER, r.gripper2object, r.opening, region, cfg.isf.contact_tol)
            assert r.target_share == want, (demo.name, spin)
            runs += 1
            differs += r.target_share != r.contact_share
    assert runs >= 60 and differs > 0
    # no target set (ISF): no target share
    isf_fit = isf._Fit(obj, GRIPPER, cfg, None, False, None, True, False)
    assert isf_fit.run(init, 0.05, "isf").target_share is None


def test_hand_plan_targets_are_eq12_flags_read_through_the_tree_order(shared_data):
    """``plan_lfd_hand``'s loop takes Eq. 1-2's own flags as its phase-1 targets (object order,
    read through the tree's ``perm``; no per-call scatter into tree order): the mask the kernel
    returns is exactly the skill's contact region, and the share of pad samples the loop counts
    on it is ``region_share``'s at the result. Reading the mask without ``perm`` (tree indices
    into an object-order mask) fails it: emulated on these runs, such a read changes the counted
    share on every one of them."""
    import cell.grasp.isf as isf

    cfg = load_all(CELL_YAML).planner
    runs = differs = 0
    for demo, obj in _demos_on_their_objects(shared_data, cfg, 7, gripper=GRIPPER):
        args = obj.__dict__["_lfd_hand_args"][2]
        code, idx, mask, *_, out = isf._lfd_hand_kernel(demo.landmarks, *args)
        assert code == 0 and mask.dtype == np.bool_ and mask.shape == (len(obj.points),)
        assert np.array_equal(np.flatnonzero(mask), idx), demo.name
        r, skill = isf.plan_lfd_hand(obj, GRIPPER, demo.landmarks, demo.handedness, cfg)
        assert np.array_equal(skill.contact_indices, idx)
        if r.restarts != 1:
            continue  # a turned start's share is checked by the test above
        region = np.zeros(len(obj.points), bool)
        region[idx] = True
        want = isf.region_share(obj, GRIPPER, r.gripper2object, r.opening, region, cfg.isf.contact_tol)
        assert r.target_share == want, demo.name
        runs += 1
        differs += r.target_share != r.contact_share
    assert runs >= 20 and differs > 0


def _python_turned_search(obj, gripper, skill, cfg):
    """plan_lfd's turned-start search written out in Python with the documented rules
    (docs/grasp.md, "Resampling"): each start turned about the demonstrated approach, skipped
    unless the region straddles it, fitted from the region's width; a fit counts with both pads in
    contact and on the region, its approach and place kept; the lowest E_total wins; an accepted
    fit ends the search."""
    from dataclasses import replace

    from cell.grasp.isf import (_Fit, _pad_band, _region_straddles, approach_error_deg, initial_opening,
                                initial_pose_from_skill)
    from cell.transforms import rotation_from_rotvec

    rcfg, share = cfg.lfd_resample, cfg.isf.min_contact_share
    init = initial_pose_from_skill(obj, skill)
    fit = _Fit(obj, gripper, cfg, skill, skill.internal, skill.contact_indices, True, False)
    best = fit.run(init, initial_opening(obj, gripper, skill, init, cfg), "lfd")
    first, tried, total = best, 1, best.iterations

    def accepted(r):
        return r.converged and min(r.contact_share) >= share and r.E_total_mm <= rcfg.accept_E_total_mm

    def offset(r):
        return float(np.linalg.norm(r.gripper2object[:3, 3] - skill.grasp_point))

    if not accepted(best):
        max_app = max(rcfg.max_approach_deg, approach_error_deg(first, skill))
        max_off = max(rcfg.max_offset_m, offset(first))
        band = _pad_band(obj.points, skill.contact_indices, init, gripper)
        for spin in np.radians(rcfg.spins_deg):
            start = init.copy()
            start[:3, :3] = rotation_from_rotvec(init[:3, 2] * spin) @ init[:3, :3]
            if not _region_straddles(obj.points, obj.normals, band, start, gripper, cfg.lfd.opposing_cos, share):
                continue
            r = fit.run(start, initial_opening(obj, gripper, replace(skill, aperture=None), start, cfg), "lfd")
            tried, total = tried + 1, total + r.iterations
            if not (min(r.contact_share) >= share and approach_error_deg(r, skill) <= max_app
                    and offset(r) <= max_off and min(r.target_share) >= share):
                continue
            if min(best.contact_share) < share or r.E_total_mm < best.E_total_mm:
                best = r
            if accepted(r):
                break
    return best, tried, total


def test_compiled_turned_start_search_is_the_python_rule_bit_for_bit(shared_data):
    """plan_lfd runs its turned starts compiled (``_turns``, ``_turned_search``): on every gelatin
    box demo as recorded and tilted toward object -z (Method 3's variant), the same grasp to the
    bit, the same number of fits and iterations as the rule written out in Python — including
    calls where a turned start wins, where an accepted one ends the search early and where four
    or more turned starts are fitted."""
    import dataclasses

    from cell.grasp.isf import plan_lfd
    from cell.grasp.variants import plan_variant

    configs = load_all(CELL_YAML)
    cfg, gripper, g = configs.planner, configs.gripper, configs.cell.grasp
    no_sym = dataclasses.replace(g.symmetric, enabled=False)
    obj = load_object(shared_data / "objects" / "ycb" / "009_gelatin_box.ply", cfg.object_sampling)
    prepare_object(obj, cfg, clusters=False)
    demos = [d for d in load_demos(shared_data / "demos" / "dexycb") if d.object == "009_gelatin_box"]
    seen = {"turned_won": 0, "ended_early": 0, "long_search": 0}
    for demo in demos:
        sk = demo.skill(obj, gripper.d1, gripper.d2)
        for skill in (sk, plan_variant(obj, sk, np.array([0.0, 0.0, -1.0]), g.approach_tilt, no_sym, None)[0]):
            want, tried, total = _python_turned_search(obj, gripper, skill, cfg)
            got = plan_lfd(obj, gripper, skill, cfg)
            assert np.array_equal(got.gripper2object, want.gripper2object), demo.name
            assert (got.opening, got.E_total_mm, got.history, got.contact_share, got.target_share) == \
                (want.opening, want.E_total_mm, want.history, want.contact_share, want.target_share), demo.name
            assert (got.restarts, got.iterations) == (tried, total), demo.name
            seen["turned_won"] += want.history != _python_turned_search_first(obj, gripper, skill, cfg)
            seen["ended_early"] += tried > 1 and want.E_total_mm <= cfg.lfd_resample.accept_E_total_mm
            seen["long_search"] += tried >= 5
    # the demos exercise every branch of the search
    assert all(v > 0 for v in seen.values()), seen


def _python_turned_search_first(obj, gripper, skill, cfg):
    from cell.grasp.isf import _Fit, initial_opening, initial_pose_from_skill

    init = initial_pose_from_skill(obj, skill)
    fit = _Fit(obj, gripper, cfg, skill, skill.internal, skill.contact_indices, True, False)
    return fit.run(init, initial_opening(obj, gripper, skill, init, cfg), "lfd").history


def test_hand_plan_in_one_compiled_call_is_the_two_calls_bit_for_bit(shared_data, monkeypatch):
    """``plan_lfd_hand`` (the bench's LfD call for a hand demonstration: skill extraction and the
    first run in one compiled call) must give what ``skill_from_hand`` then ``plan_lfd`` give:
    every field of the Skill and of the grasp, on every demo of objects whose calls include
    first runs accepted and turned-start searches, recorded and mirrored (the other hand); inputs
    the kernel is not compiled for take the two calls and keep their named errors; no per-object
    work and no compile inside the call."""
    import dataclasses

    import cell.grasp.isf as isf
    import cell.grasp.kernel as kernel
    from cell.grasp.skill import Skill, skill_from_hand

    cfg = load_all(CELL_YAML).planner
    demos = load_demos(shared_data / "demos" / "dexycb")
    seen = {"accepted": 0, "searched": 0}
    objs = {}
    for name in ("009_gelatin_box", "037_scissors", "025_mug"):
        obj = objs[name] = load_object(shared_data / "objects" / "ycb" / f"{name}.ply", cfg.object_sampling)
        prepare_object(obj, cfg)

    def forbidden(*a, **k):
        raise AssertionError("per-object work inside a timed plan")

    monkeypatch.setattr(isf, "kmeans2", forbidden)
    monkeypatch.setattr(kernel, "build_tree", forbidden)
    signatures = len(isf._lfd_hand_kernel.signatures)
    for demo in (d for d in demos if d.object in objs):
        obj = objs[demo.object]
        other = "right" if demo.handedness == "left" else "left"
        for lm, hand in ((demo.landmarks, demo.handedness), (demo.landmarks * np.array([-1.0, 1.0, 1.0]), other)):
            want_skill = skill_from_hand(obj, lm, hand, GRIPPER.d1, GRIPPER.d2)
            want = isf.plan_lfd(obj, GRIPPER, want_skill, cfg)
            got, got_skill = isf.plan_lfd_hand(obj, GRIPPER, lm, hand, cfg)
            assert type(got_skill) is Skill
            for f in dataclasses.fields(Skill):
                a, b = getattr(got_skill, f.name), getattr(want_skill, f.name)
                if f.name == "hand_plane":
                    assert np.array_equal(a.hand2object, b.hand2object) and a.finger == b.finger, demo.name
                elif isinstance(b, np.ndarray):
                    assert a.dtype == b.dtype and np.array_equal(a, b), (demo.name, f.name)
                else:
                    assert a == b, (demo.name, f.name)
            for f in dataclasses.fields(GraspResult):
                if f.name == "time_s":
                    continue
                a, b = getattr(got, f.name), getattr(want, f.name)
                assert (np.array_equal(a, b) if isinstance(b, np.ndarray) else a == b), (demo.name, f.name)
            seen["accepted" if want.restarts == 1 else "searched"] += 1
    assert all(v > 0 for v in seen.values()), seen
    assert len(isf._lfd_hand_kernel.signatures) == signatures  # compiled at import, never in a call

    obj = objs["025_mug"]
    demo = next(d for d in demos if d.object == "025_mug")
    # a list is not the kernel's type: the two calls plan it, the same grasp
    got, _ = isf.plan_lfd_hand(obj, GRIPPER, demo.landmarks.tolist(), demo.handedness, cfg)
    want, _ = isf.plan_lfd_hand(obj, GRIPPER, demo.landmarks, demo.handedness, cfg)
    assert np.array_equal(got.gripper2object, want.gripper2object) and got.E_total_mm == want.E_total_mm
    # failures the compiled checks catch get the two calls' named errors
    bad = demo.landmarks.copy()
    bad[3, 1] = np.nan
    with pytest.raises(InvalidDemonstration, match="NaN or infinite"):
        isf.plan_lfd_hand(obj, GRIPPER, bad, demo.handedness, cfg)
    flat = demo.landmarks.copy()
    flat[:] = flat[0]
    with pytest.raises(InvalidDemonstration, match="roots coincide"):
        isf.plan_lfd_hand(obj, GRIPPER, flat, demo.handedness, cfg)
    far = demo.landmarks + np.array([5.0, 0.0, 0.0])
    with pytest.raises(CellError) as e_two:
        skill_from_hand(obj, far, demo.handedness, GRIPPER.d1, GRIPPER.d2)
    with pytest.raises(type(e_two.value), match=re.escape(str(e_two.value))):
        isf.plan_lfd_hand(obj, GRIPPER, far, demo.handedness, cfg)
    with pytest.raises(InvalidDemonstration, match="handedness"):
        isf.plan_lfd_hand(obj, GRIPPER, demo.landmarks, "both", cfg)


def test_phase_two_takes_phase_one_tail_only_where_it_is_phase_one_bit_for_bit(shared_data):
    """The loop's phase 2 starts from phase 1's best iterate and takes phase 1's later iterates
    instead of recomputing them while phase 1's match there was phase 2's (kernel
    ``I_REUSE_TAIL``). On real LfD-ISF first runs and ISF starts the fit must be the same to the
    bit with and without it (pose, opening, metric, iterations, history, shares); the set must
    hold runs where phase 2 did repeat phase 1's tail and runs where it did not, so that taking
    the tail without the match test, or never, is told apart from the rule."""
    import cell.grasp.isf as isf
    import cell.grasp.kernel as kernel

    cfg = load_all(CELL_YAML).planner
    names = ("009_gelatin_box", "025_mug")
    demos = [d for d in load_demos(shared_data / "demos" / "dexycb") if d.object in names]
    taken = differs = 0
    for name in names:
        obj = load_object(shared_data / "objects" / "ycb" / f"{name}.ply", cfg.object_sampling)
        prepare_object(obj, cfg)
        starts = [(None, p, GRIPPER.d_max) for p in isf.isf_initial_poses(obj, GRIPPER, cfg)[:12]]
        for d in [d for d in demos if d.object == name]:
            skill = d.skill(obj, GRIPPER.d1, GRIPPER.d2)
            init = isf.initial_pose_from_skill(obj, skill)
            starts.append((skill, init, isf.initial_opening(obj, GRIPPER, skill, init, cfg)))
        for skill, pose, opening in starts:
            fit = isf._Fit(obj, GRIPPER, cfg, skill, False, None, True, False)
            fit.ip = fit.ip.copy()  # the kept vector is shared with every other fit
            runs = {}
            for reuse, polish in ((1, 1), (0, 1), (0, 0)):
                fit.ip[kernel.I_REUSE_TAIL], fit.ip[kernel.I_POLISH] = reuse, polish
                runs[reuse, polish] = fit.run(pose.copy(), opening, "lfd" if skill else "isf")
            a, b, one = runs[1, 1], runs[0, 1], runs[0, 0]
            assert np.array_equal(a.gripper2object, b.gripper2object)
            assert (a.opening, a.E_p_mm, a.E_n, a.E_total_mm, a.iterations, a.converged) == \
                (b.opening, b.E_p_mm, b.E_n, b.E_total_mm, b.iterations, b.converged)
            assert a.history == b.history and a.contact_share == b.contact_share
            assert a.target_share == b.target_share
            # phase 1 alone (no polish) is phase 1 of the full run: its iterates after the best
            h1, best, at = one.history, one.history[0], 0
            for j in range(1, len(h1)):
                if h1[j] < best - cfg.lfd.delta_err:
                    best, at = h1[j], j
            tail, phase2 = h1[at + 1:], a.history[len(h1):]
            if tail and phase2[:1] == tail[:1]:
                taken += 1
            elif tail and phase2:
                differs += 1
    assert taken >= 5 and differs >= 5, (taken, differs)
