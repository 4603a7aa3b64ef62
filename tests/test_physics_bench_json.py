"""``cell bench pick`` writes its JSON after every part (issue 13): a long run stopped midway keeps
the parts it finished, marked ``partial``; the last write is the whole run."""

from __future__ import annotations

import argparse
import json


def test_the_json_is_replaced_whole_and_marked_partial_until_the_end(tmp_path):
    from cell.bench.pick import _write

    out = tmp_path / "run.json"
    args = argparse.Namespace(json=str(out), seed=3, func=print)
    s1 = {"object": "a", "method": "lfd", "success": True, "reason": None}
    s2 = {"object": "b", "method": "lfd", "success": False, "reason": "slipped"}
    _write(args, ["lfd"], [s1], [], [], (1.0, 1.0, 1.0), (2.0, 2.0, 2.0), partial=True)
    d = json.loads(out.read_text())
    assert d["partial"] is True and d["summary"]["lfd"] == {"samples": 1, "success": 1, "reasons": {}}
    assert "func" not in d["args"] and d["args"]["seed"] == 3
    _write(args, ["lfd"], [s1, s2], [], [], (1.0, 1.0, 1.0), (3.0, 3.0, 3.0), partial=False)
    d = json.loads(out.read_text())
    assert d["partial"] is False and d["summary"]["lfd"] == {"samples": 2, "success": 1, "reasons": {"slipped": 1}}
    assert d["load_average_after"] == [3.0, 3.0, 3.0]
    assert [p.name for p in tmp_path.iterdir()] == ["run.json"]  # no temporary file left behind
