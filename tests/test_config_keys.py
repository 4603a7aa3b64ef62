"""Every key of the grasp and collision YAML files is read by the code (issue 14: keys that
nothing reads are deleted, not left to mislead)."""

import dataclasses
import io
import tokenize
import typing
from pathlib import Path

import pytest

from cell.collision.config import CollisionConfig
from cell.grasp.demos import SplitConfig
from cell.grasp.isf import PlannerConfig

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = [("planner.yaml", PlannerConfig), ("collision.yaml", CollisionConfig), ("splits.yaml", SplitConfig)]


def leaf_fields(cls, prefix=""):
    """(dotted path, field name) of every non-dataclass field of ``cls``, recursively."""
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        tp = hints[f.name]
        if dataclasses.is_dataclass(tp):
            yield from leaf_fields(tp, f"{prefix}{f.name}.")
        else:
            yield f"{prefix}{f.name}", f.name


def attribute_reads(files) -> set[str]:
    """Names read as attributes (``x.name``) in code, not in strings or comments."""
    names = set()
    for path in files:
        toks = list(tokenize.generate_tokens(io.StringIO(path.read_text()).readline))
        for a, b in zip(toks, toks[1:]):
            if a.type == tokenize.OP and a.string == "." and b.type == tokenize.NAME:
                names.add(b.string)
    return names


READS = attribute_reads(sorted((ROOT / "cell").rglob("*.py")))


@pytest.mark.parametrize("yaml_name,cls", CONFIGS, ids=[c[0] for c in CONFIGS])
def test_every_config_key_is_read(yaml_name, cls):
    unread = [path for path, name in leaf_fields(cls) if name not in READS]
    assert not unread, f"{yaml_name}: keys nothing reads: {unread}"


def test_the_check_catches_an_unread_key():
    @dataclasses.dataclass(frozen=True)
    class Probe:
        omega: float  # read by the planner
        never_read_by_anything_xyz: float

    assert [p for p, n in leaf_fields(Probe) if n not in READS] == ["never_read_by_anything_xyz"]
