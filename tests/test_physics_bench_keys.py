"""``cell bench pick --keys`` (issue 13, a diagnostic for A/B runs): the named samples of a run,
and only those, with exactly the placement, planning pose and verdict they get in the full run
with the same ``--seed`` and ``--samples``; a malformed key is refused by name."""

from __future__ import annotations

import argparse
import json

import numpy as np
import pytest


def _args(tmp_path, shared_data, name: str, **kw) -> argparse.Namespace:
    from cell.bench.pick import add_arguments

    p = argparse.ArgumentParser()
    add_arguments(p)
    argv = ["--objects", str(shared_data / "objects" / "ycb"), "--demos", str(shared_data / "demos" / "dexycb"),
            "--only", "005_tomato_soup_can", "--samples", "2", "--methods", "m3", "--seed", "3",
            "--json", str(tmp_path / f"{name}.json")]
    for k, v in kw.items():
        argv += [f"--{k}", v]
    return p.parse_args(argv)


def test_keys_run_the_named_sample_as_the_full_run_does(tmp_path, shared_data):
    from cell.bench.pick import run

    full = _args(tmp_path, shared_data, "full")
    assert run(full) == 0
    rows = json.loads((tmp_path / "full.json").read_text())["samples"]
    assert len(rows) == 2
    second = rows[1]
    key = f"{second['object']}/{second['demo']}#{second['placement']}"
    keyed = _args(tmp_path, shared_data, "keyed", keys=key)
    assert run(keyed) == 0
    only = json.loads((tmp_path / "keyed.json").read_text())["samples"]
    assert [(s["object"], s["demo"], s["placement"]) for s in only] == [
        (second["object"], second["demo"], second["placement"])]
    s = only[0]
    assert np.allclose(s["object2base_true"], second["object2base_true"], atol=1e-12)
    assert np.allclose(s["object2base_planned"], second["object2base_planned"], atol=1e-12)
    assert s["reason"] == second["reason"] and s["success"] == second["success"]
    assert np.allclose(s["grasp"]["gripper2object"], second["grasp"]["gripper2object"], atol=1e-9)


def test_a_malformed_key_is_refused_by_name():
    from cell.bench.pick import _keys

    assert _keys(None) is None
    assert _keys("a/b_c#3, d/e#0") == {("a", "b_c", 3), ("d", "e", 0)}
    for bad in ("a/b", "a#3", "a/b#x", "/b#1"):
        with pytest.raises(ValueError, match="OBJECT/DEMO#PLACEMENT"):
            _keys(bad)
