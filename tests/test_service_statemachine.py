"""The declarative state table: every command in every state is either taken or refused by name."""

import pytest

from cell.service.errors import AlreadyHeld, CellHeld, InvalidState, NotHeld
from cell.service.statemachine import COMMANDS, STATES, TRANSITIONS, StateMachine, allowed_commands

EXPECTED = {  # state -> {command: target}; "=" keeps the state
    "idle": {"start": "localise", "stop": "stopped", "abort": "aborted", "hold": "="},
    "teach": {"stop": "stopped", "abort": "aborted", "hold": "="},
    "localise": {"stop": "stopped", "abort": "aborted", "hold": "="},
    "plan": {"stop": "stopped", "abort": "aborted", "hold": "="},
    "escape": {"stop": "stopped", "abort": "aborted", "hold": "="},
    "execute": {"stop": "stopped", "abort": "aborted", "hold": "="},
    "post_rotate": {"stop": "stopped", "abort": "aborted", "hold": "="},
    "stopped": {"reset": "idle", "abort": "aborted"},
    "aborted": {"reset": "stopped"},
    "fault": {"reset": "stopped", "abort": "aborted"},
}


def test_every_state_and_command_is_in_the_table_or_refused():
    """All 10 states x 6 commands: the expected target, or invalid_state naming the state."""
    assert set(STATES) == set(EXPECTED)
    for state in STATES:
        for cmd in COMMANDS:
            sm = StateMachine(state)
            want = EXPECTED[state].get(cmd)
            if cmd == "unhold":
                with pytest.raises((NotHeld, InvalidState)):
                    sm.fire(cmd)
                continue
            if want is None:
                with pytest.raises(InvalidState, match=f"'{cmd}' not allowed in state '{state}'"):
                    sm.fire(cmd, to="localise" if cmd == "start" else None)
                assert sm.state == state
            else:
                tr = sm.fire(cmd, to="localise" if cmd == "start" else None)
                assert tr.target == (state if want == "=" else want)


def test_job_stage_sequence_and_guards():
    """The SC chain idle -> localise -> ... -> idle, hold/unhold guards, expect= protects a stop."""
    sm = StateMachine("idle")
    seen = []
    sm.add_listener(lambda tr: seen.append(tr.target))
    sm.fire("start", to="localise", job="j1")
    for nxt in ("plan", "escape", "execute", "post_rotate", "idle"):
        sm.fire("next", to=nxt)
    assert seen == ["localise", "plan", "escape", "execute", "post_rotate", "idle"]
    assert sm.job is None
    sm.fire("hold")
    with pytest.raises(AlreadyHeld, match="already held"):
        sm.fire("hold")
    with pytest.raises(CellHeld, match="held"):
        sm.fire("start", to="localise")
    sm.fire("unhold")
    with pytest.raises(NotHeld):
        sm.fire("unhold")
    sm.fire("start", to="localise", job="j2")
    sm.fire("stop")
    with pytest.raises(InvalidState, match="expected state 'localise'"):
        sm.fire("next", to="plan", expect="localise")
    assert sm.state == "stopped"
    with pytest.raises(InvalidState, match="cannot go from 'teach' to 'plan'"):
        StateMachine("teach").fire("next", to="plan")


def test_table_fits_on_one_screen_and_names_only_known_states():
    assert len(TRANSITIONS) <= 20
    for trig, src, dst in TRANSITIONS:
        assert set(src) <= set(STATES)
        assert set(dst) <= set(STATES) | {"="}
    assert allowed_commands("execute", held=False) == ["stop", "abort", "hold"]
    assert allowed_commands("aborted", held=False) == ["reset"]
