"""The stage list is defined once (cell/pipeline/stages.py STAGES): the state machine, the
executor, the store, the payload schemas and the pendant (its page included, as served) agree with
it."""

from __future__ import annotations

import json
import re
import shutil
import subprocess

import pytest

from cell.errors import ConfigError
from cell.pipeline.stages import JOB_PIPELINE, MOTION_STAGES, STAGE_NAMES, STAGES
from cell.service import executor, statemachine
from cell.config import CELL_YAML
from cell.configs import load_all
from cell.service.schemas import SCHEMA_DIR, Schemas, state_enums
from cell.service.store import Store
from pendant_helpers import OPERATORS, Operator, running_cell


def test_state_machine_walks_the_stages_in_order():
    """start -> the first job stage, each ``next`` to the following stage, the last to idle."""
    assert statemachine.JOB_STATES == STAGE_NAMES
    assert statemachine.MOTION_STATES == MOTION_STAGES == ("execute", "post_rotate")
    assert "trajectory" in STAGE_NAMES and STAGE_NAMES.index("trajectory") == STAGE_NAMES.index("execute") - 1
    for first in (STAGE_NAMES[0], JOB_PIPELINE[0]):
        sm = statemachine.StateMachine("idle")
        sm.fire("start", to=first, job="j")
        seen = [sm.state]
        while sm.state != "idle":
            targets = statemachine._targets("next", sm.state)
            sm.fire("next", to=targets[0])
            seen.append(sm.state)
        assert seen == list(STAGE_NAMES[STAGE_NAMES.index(first):]) + ["idle"]
    # every state of the table is a stage, a hold/stop state or idle: no other spelling of a stage
    others = set(statemachine.STATES) - set(STAGE_NAMES)
    assert others == {"idle", "holding", "held", "unholding", "stopping", "stopped", "aborting", "aborted",
                      "clearing", "fault"}


def test_executor_runs_every_stage_and_weighs_them():
    assert executor.PIPELINE == JOB_PIPELINE
    assert list(executor.STAGE_WEIGHTS) == list(STAGE_NAMES)
    assert sum(executor.STAGE_WEIGHTS.values()) == pytest.approx(100.0)
    assert executor.COMPUTE_STAGES == ("localise", "plan", "escape", "trajectory")
    for name in STAGE_NAMES:
        assert callable(getattr(executor.JobExecutor, f"_run_{name}")), name


def test_schemas_state_enums_are_the_state_machine_states(tmp_path):
    s = Schemas()
    enums = state_enums(s.raw)
    assert {f for f, _, _ in enums} == {"state.json", "event.json", "command_reply.json"}
    assert len(enums) == 6
    for file, path, enum in enums:
        assert tuple(enum) == statemachine.STATES, (file, path)
    assert s.is_valid("state", {"state": "trajectory", "job": "j", "since": 1.0,
                                                             "detail": {}})
    # a schema that lags the stage list refuses to load, naming the file
    stale = tmp_path / "schemas"
    shutil.copytree(SCHEMA_DIR, stale)
    p = stale / "event.json"
    p.write_text(p.read_text().replace('"trajectory",\n', "", 1))
    with pytest.raises(ConfigError, match="event.json"):
        Schemas(stale)


def test_store_takes_pipeline_stages_only(tmp_path):
    st = Store(tmp_path / "cell.db", load_all(CELL_YAML).cell.store)
    try:
        _, created = st.submit_job("j1", "builtin_mug", "demo-builtin_mug",
                                   {"object": "builtin_mug", "demo": "demo-builtin_mug"})
        assert created
        for name in STAGE_NAMES:
            st.update_job("j1", stage=name)
            assert st.get_job("j1").stage == name
        with pytest.raises(ValueError, match="not a pipeline stage"):
            st.update_job("j1", stage="planning")
        assert st.get_job("j1").stage == STAGE_NAMES[-1]
    finally:
        st.close()


@pytest.fixture()
def cell(tmp_path):
    with running_cell(tmp_path) as c:
        yield c


def test_pendant_serves_the_stage_list_and_its_page_reads_it(cell):
    """/api/config carries STAGES; the served pendant.js spells no stage list of its own and
    builds its list from that reply (the page's own expression, run by node on the served
    config)."""
    op = Operator(cell[1].url, "alice", OPERATORS["alice"])
    st, cfg = op.req("api/config")
    assert st == 200
    assert cfg["stages"] == [{"name": s.name, "label": s.label, "moves": s.moves} for s in STAGES]
    st, js = op.req("static/pendant.js")
    assert st == 200
    js = js.decode()
    names = set(STAGE_NAMES)
    for arr in re.findall(r"\[([^\[\]]*)\]", js):
        quoted = set(re.findall(r"[\"']([a-z_]+)[\"']", arr))
        assert len(quoted & names) < 2, f"pendant.js spells a stage list: [{arr}]"
    m = re.search(r"JOB_STATES = (cfg\.stages[^;]*);", js)
    assert m, "pendant.js does not take its stage list from /api/config"
    node = shutil.which("node")
    if node is None:
        pytest.skip("node is not installed")
    out = subprocess.run([node, "-e", f"const cfg = {json.dumps(cfg)}; console.log(JSON.stringify({m.group(1)}));"],
                         capture_output=True, text=True, timeout=30, check=True).stdout
    assert json.loads(out) == list(STAGE_NAMES)
