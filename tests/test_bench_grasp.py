"""``cell bench grasp``: the record fields MES and test rigs read, and the oracle's LP bound."""

import json
import subprocess
import sys

import numpy as np
import pytest

from cell.bench.grasp import lower_bound_mean

INF = np.inf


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


def test_bench_grasp_records_on_real_demos(shared_data, tmp_path):
    out = tmp_path / "g.json"
    r = subprocess.run([sys.executable, "-m", "cell.cli", "bench", "grasp", "--objects", str(shared_data / "objects" / "ycb"),
                        "--demos", str(shared_data / "demos" / "dexycb"), "--limit", "3", "--json", str(out)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert "ISF/LfD median-time ratio" in r.stdout
    recs = json.loads(out.read_text())
    assert {x["method"] for x in recs} == {"isf", "lfd"} and len(recs) == 6
    for x in recs:
        for key in ("demo", "object", "method", "E_total_mm", "E_p_mm", "E_n", "time_s", "iterations",
                    "opening_m", "gripper2object", "pads", "approach_error_deg"):
            assert key in x
        t = np.array(x["gripper2object"])
        assert t.shape == (4, 4) and np.allclose(t[:3, :3] @ t[:3, :3].T, np.eye(3), atol=1e-9)
        assert len(x["pads"]) == 2 and all(len(p["center"]) == 3 and len(p["normal"]) == 3 for p in x["pads"])
        assert x["E_total_mm"] == pytest.approx(x["E_p_mm"] + 10.0 * x["E_n"], rel=1e-9)
        assert (x["approach_error_deg"] is None) == (x["method"] == "isf")
    summary = json.loads((tmp_path / "g.summary.json").read_text())
    assert summary["isf_lfd_median_time_ratio"] > 0
