"""Success counting and timing accounting of ``cell bench escape`` and ``cell bench ablation``
(issue 14): known outcomes go in, the counts that come out are checked one by one, so a rule
that counts a grasp it should not (or a median over the wrong calls) fails."""

import pytest

from cell.bench import ablation, escape
from cell.config import CELL_YAML
from cell.configs import load_all


def _g(cf, fc, opt=None, times=(), lengths=()):
    g = {"collision_free": cf, "force_closure": fc, "escape_times_s": list(times), "escape_lengths_m": list(lengths)}
    if opt is not None:
        g["optimal"] = opt
    return g


def test_escape_success_needs_collision_free_force_closure_and_an_optimal_fit():
    grasps = [_g(True, True, True),     # success
              _g(True, True, False),    # escaped, closed, but the fit did not converge: no
              _g(True, False, True),    # no force closure: no
              _g(False, True, True),    # colliding: no
              _g(True, True)]           # a failed plan carries no "optimal": no
    out = escape.count_outcomes(grasps)
    assert out["success"] == 1
    assert [g["success"] for g in out["grasps"]] == [True, False, False, False, False]
    assert out["collision_free"] == 4 and out["force_closure"] == 4


def test_escape_median_over_non_zero_escapes_is_reported_apart():
    grasps = [_g(True, True, True, times=[0.001, 0.030], lengths=[0.0, 0.004]),
              _g(True, True, True, times=[0.002], lengths=[0.0]),
              _g(False, False, False, times=[0.010, 0.020], lengths=[0.002, 0.003])]
    s = escape.escape_time_stats(grasps)
    assert s["escape_calls"] == 5
    assert s["escape_time_median_s"] == pytest.approx(0.010)
    # the zero-length calls (already free) do not dilute this one
    assert s["escape_nonzero_calls"] == 3
    assert s["escape_nonzero_time_median_s"] == pytest.approx(0.020)
    assert escape.escape_time_stats([_g(True, True, True)])["escape_nonzero_time_median_s"] is None


def test_escape_summary_pools_objects_and_splits_by_kind():
    def rec(kind, times, lengths, setup):
        r = {"object": kind + "x", "kind": kind, "setup_s": setup}
        r.update(escape.escape_time_stats([_g(True, True, True, times, lengths)]))
        return r

    records = [rec("real", [0.004, 0.050, 0.060], [0.0, 0.01, 0.01], 2.0),
               rec("parametric", [0.001, 0.008], [0.0, 0.002], 1.0),
               {"object": "tiny", "skipped": "hole_too_small"}]
    s = escape.summarise(records)
    assert s["objects"] == 2 and s["skipped"] == ["tiny"]
    assert s["escape_calls"] == 5 and s["escape_nonzero_calls"] == 3
    assert s["escape_nonzero_time_median_s"] == pytest.approx(0.050)
    assert s["real_escape_nonzero_time_median_s"] == pytest.approx(0.055)
    assert s["parametric_escape_nonzero_time_median_s"] == pytest.approx(0.008)
    # the scene set-up is reported, and only as set-up: it is in no escape time
    assert s["setup_s"] == pytest.approx(3.0)
    assert max(t for r in records if "skipped" not in r for t in r["escape_times_s"]) < 1.0


def test_escape_run_keeps_setup_out_of_the_escape_times(monkeypatch):
    """A scene whose construction (sphere decomposition) is slow shows in setup_s, never in the
    escape times, on a real parametric part."""
    import time

    from cell.collision import planner
    from cell.collision.parametric import PARTS
    from cell.model.object import ObjectModel

    real_init = planner.CollisionScene.__init__
    # one scene for the part: 1 s of set-up against escapes of ~15-30 ms (load 8), so a paused
    # interpreter does not make an escape look like it holds the set-up
    slow = 1.0

    def slow_init(self, *a, **k):
        time.sleep(slow)
        real_init(self, *a, **k)

    monkeypatch.setattr(planner.CollisionScene, "__init__", slow_init)
    sampling = load_all(CELL_YAML).planner.object_sampling
    name = "param_jig"
    build, hole = PARTS[name]
    obj = ObjectModel.from_trimesh(build(), name, sampling)
    rec = escape.run_object(name, obj, hole, load_all(CELL_YAML).gripper, load_all(CELL_YAML).planner, load_all(CELL_YAML).collision,
                            samples=3, seed=0, log=lambda s: None)
    assert rec["setup_s"] >= slow
    assert rec["escape_calls"] >= 1
    assert all(t < slow for t in rec["escape_times_s"])
    assert rec["with_avoidance"]["success"] == sum(g["success"] for g in rec["with_avoidance"]["grasps"])


def test_ablation_counts_successes_optimal_and_region_fallbacks():
    runs = [{"success": True, "optimal": True},
            {"success": True, "optimal": False, "region_fallback": True},
            {"success": True, "optimal": True, "region_fallback": False},
            {"success": False, "optimal": True},            # optimal but not a success: not counted
            {"success": False, "region_fallback": True},    # a failed fallback is not counted either
            {"success": False, "reason": "hand_plane_misses_object"}]
    s = ablation._method_summary(runs)
    assert s["success"] == 3
    assert s["success_optimal"] == 2
    assert s["success_on_region"] == 2
    assert s["region_fallback"] == 1
    assert s["grasps"] is runs
    assert ablation._method_summary([]) == {"success": 0, "success_optimal": 0, "success_on_region": 0,
                                            "region_fallback": 0, "grasps": []}


def test_ablation_summary_line_reports_the_counts():
    rec = {"samples": 20, "method1": ablation._method_summary([{"success": True, "optimal": True}] * 3),
           "method3": ablation._method_summary([{"success": True, "optimal": False, "region_fallback": True}] * 2)}
    line = ablation._summary(rec, (1, 3))
    assert "M1  3/20 ( 3 opt)" in line and "M3  2/20 ( 0 opt, 2 off-region)" in line


def test_exact_membership_scan_matches_the_definition():
    """The escape search's exact membership test (``_UnionIndex``, compiled grid scan) is
    ``|p - c| < r`` for some ball: checked against numpy on random balls, including points
    placed on ball surfaces (strictly inside only), just inside, and far outside."""
    import numpy as np

    from cell.collision.minkowski import _UnionIndex
    from cell.collision.spheres import SphereSet

    rng = np.random.default_rng(0)
    c = rng.uniform(-0.02, 0.02, (3000, 3))
    r = rng.uniform(0.0005, 0.004, 3000)
    p = np.vstack([rng.uniform(-0.03, 0.03, (2000, 3)),
                   c[:50] + np.array([1.0, 0.0, 0.0]) * r[:50, None],  # on a surface
                   c[50:100] + 0.999 * np.array([0.0, 0.0, 1.0]) * r[50:100, None],  # just inside
                   rng.uniform(0.2, 0.3, (20, 3))])
    want = (((p[:, None, :] - c[None]) ** 2).sum(axis=2) < r[None] ** 2).any(axis=1)
    got, _ = _UnionIndex(SphereSet(c, r), 0.5).query(p, stop=0.0)
    assert np.array_equal(got, want)
    assert got[2050:2100].all() and not got[-20:].any()


def test_escape_cpu_median_is_over_the_non_zero_escapes_only():
    """The CPU-time median pairs each call's CPU time with its own length: zero escapes (cheap)
    are left out, as for the wall-time median."""
    g = _g(True, True, True, times=(0.001, 0.03, 0.002), lengths=(0.0, 0.004, 0.0))
    g["escape_cpu_times_s"] = [0.0009, 0.02, 0.0015]
    g2 = _g(True, True, True, times=(0.05,), lengths=(0.01,))
    g2["escape_cpu_times_s"] = [0.04]
    s = escape.escape_time_stats([g, g2])
    assert s["escape_nonzero_cpu_times_s"] == [0.02, 0.04]
    assert s["escape_nonzero_cpu_time_median_s"] == pytest.approx(0.03)
    assert escape.summarise([{"object": "a", **s}])["escape_nonzero_cpu_time_median_s"] == pytest.approx(0.03)


def test_escape_cpu_medians_per_kind_pool_only_that_kind():
    """The per-kind CPU medians (real parts / parametric parts) pool the non-zero escapes' CPU
    times of that kind's objects only; a kind without CPU times reports None."""
    def rec(name, kind, cpu):
        g = _g(True, True, True, times=tuple(2 * c for c in cpu) + (0.0001,), lengths=(0.01,) * len(cpu) + (0.0,))
        g["escape_cpu_times_s"] = list(cpu) + [0.00005]
        return {"object": name, "kind": kind, **escape.escape_time_stats([g])}

    s = escape.summarise([rec("a", "real", [0.004, 0.030]), rec("b", "real", [0.010]),
                          rec("c", "parametric", [0.001, 0.002, 0.050])])
    assert s["real_escape_nonzero_cpu_time_median_s"] == pytest.approx(0.010)
    assert s["parametric_escape_nonzero_cpu_time_median_s"] == pytest.approx(0.002)
    assert s["escape_nonzero_cpu_time_median_s"] == pytest.approx(0.007)
    s = escape.summarise([rec("a", "real", [0.004])])
    assert s["parametric_escape_nonzero_cpu_time_median_s"] is None


def test_escape_summary_reports_all_parts_and_the_admitted_parts_apart():
    """A part the planner's bore gate refuses (``refused`` in its record, its samples run with the
    gate off) is named in ``refused``, counted in the all-parts medians and left out of the
    ``admitted_*`` ones; a skipped part is in neither."""
    def rec(name, kind, times, lengths, refused=None):
        r = {"object": name, "kind": kind, "setup_s": 0.5}
        if refused:
            r["refused"] = refused
        r.update(escape.escape_time_stats([_g(True, True, True, times, lengths)]))
        return r

    records = [rec("a", "real", [0.002, 0.003], [0.01, 0.01]),
               rec("tight", "real", [0.040, 0.050, 0.060], [0.03, 0.03, 0.03], refused="bore_too_tight: ..."),
               rec("p", "parametric", [0.001, 0.004], [0.0, 0.002]),
               {"object": "tiny", "skipped": "hole_too_small"}]
    s = escape.summarise(records)
    assert s["objects"] == 3 and s["admitted_objects"] == 2
    assert s["refused"] == ["tight"] and s["skipped"] == ["tiny"]
    assert s["escape_nonzero_calls"] == 6 and s["admitted_escape_nonzero_calls"] == 3
    assert s["real_escape_nonzero_time_median_s"] == pytest.approx(0.040)
    assert s["admitted_real_escape_nonzero_time_median_s"] == pytest.approx(0.0025)
    assert s["admitted_escape_nonzero_time_median_s"] == pytest.approx(0.003)
    assert s["admitted_parametric_escape_nonzero_time_median_s"] == pytest.approx(0.004)
    assert s["setup_s"] == pytest.approx(1.5)
