"""The declarative state table: every command in every state is either taken or refused by name.

Changed by issue 12: hold is a state (holding/held/unholding), not a flag; stop and abort go
through the transient stopping/aborting; reset of aborted/fault goes through clearing.
"""

import pytest

from cell.service.errors import AlreadyHeld, CellHeld, InvalidState, NotHeld
from cell.service.statemachine import COMMANDS, STATES, TRANSITIONS, StateMachine, allowed_commands

_RUN = {"stop": "stopping", "abort": "aborting", "hold": "holding"}
EXPECTED = {  # state -> {command: target}
    "idle": {"start": "localise", "stop": "stopping", "abort": "aborting", "hold": "held"},
    "teach": _RUN, "localise": _RUN, "plan": _RUN, "escape": _RUN, "trajectory": _RUN, "execute": _RUN, "post_rotate": _RUN,
    "holding": {"stop": "stopping", "abort": "aborting"},
    "held": {"stop": "stopping", "abort": "aborting", "unhold": "unholding"},
    "unholding": {"stop": "stopping", "abort": "aborting"},
    "stopping": {"abort": "aborting"},
    "stopped": {"reset": "idle", "abort": "aborting"},
    "aborting": {},
    "aborted": {"reset": "clearing"},
    "clearing": {"abort": "aborting"},
    "fault": {"reset": "clearing", "abort": "aborting"},
}


def test_every_state_and_command_is_in_the_table_or_refused():
    """All 17 states x 6 commands: the expected target, or a named refusal; nothing changes."""
    assert set(STATES) == set(EXPECTED)
    for state in STATES:
        for cmd in COMMANDS:
            sm = StateMachine(state)
            want = EXPECTED[state].get(cmd)
            to = {"start": "localise", "reset": "idle" if state == "stopped" else None}.get(cmd)
            if want is None:
                with pytest.raises((InvalidState, NotHeld, AlreadyHeld, CellHeld)):
                    sm.fire(cmd, to=to)
                assert sm.state == state
            else:
                assert sm.fire(cmd, to=to).target == want
            assert sorted(allowed_commands(state)) == sorted(EXPECTED[state])


def test_job_stage_sequence_hold_and_transients():
    """The SC chain idle -> localise -> ... -> idle; hold -> held at a stage boundary, unhold
    resumes; stop/abort end only by their SC; expect= protects a stop."""
    sm = StateMachine("idle")
    seen = []
    sm.add_listener(lambda tr: seen.append(tr.target))
    sm.fire("start", to="localise", job="j1")
    for nxt in ("plan", "escape", "trajectory", "execute", "post_rotate", "idle"):
        sm.fire("next", to=nxt)
    assert seen == ["localise", "plan", "escape", "trajectory", "execute", "post_rotate", "idle"]
    assert sm.job is None
    sm.fire("hold")
    assert sm.state == "held" and sm.held
    with pytest.raises(AlreadyHeld, match="already held"):
        sm.fire("hold")
    with pytest.raises(CellHeld, match="held"):
        sm.fire("start", to="localise")
    sm.fire("unhold")
    sm.fire("next", to="idle")
    with pytest.raises(NotHeld):
        sm.fire("unhold")
    sm.fire("start", to="localise", job="j2")
    sm.fire("hold")
    assert sm.state == "holding" and sm.job == "j2"
    with pytest.raises(InvalidState, match="expected state 'localise'"):
        sm.fire("next", to="plan", expect="localise")
    sm.fire("next", to="held")
    sm.fire("unhold")
    sm.fire("next", to="plan")  # the paused job resumes with its next stage
    assert sm.state == "plan" and sm.job == "j2"
    sm.fire("stop")
    assert sm.state == "stopping" and sm.job == "j2"
    with pytest.raises(InvalidState):
        sm.fire("reset", to="idle")  # not before the arm is at rest (stopped)
    sm.fire("next")
    assert sm.state == "stopped" and sm.job is None
    sm.fire("abort")
    sm.fire("next")
    sm.fire("reset")
    assert sm.state == "clearing"
    sm.fire("next")
    assert sm.state == "stopped"
    with pytest.raises(InvalidState, match="cannot go from 'teach' to 'plan'"):
        StateMachine("teach").fire("next", to="plan")


def test_table_fits_on_one_screen_and_names_only_known_states():
    assert len(TRANSITIONS) <= 25
    for trig, src, dst in TRANSITIONS:
        assert set(src) <= set(STATES)
        assert set(dst) <= set(STATES)
    assert allowed_commands("execute") == ["stop", "abort", "hold"]
    assert allowed_commands("aborted") == ["reset"]
