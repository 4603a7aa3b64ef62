"""JSON schemas of every payload (``docs/schemas/*.json``), checked at the edge of the service.

Parsing is strict: UTF-8 only, no NaN/Infinity tokens (Python's json accepts them), a size cap,
then the schema. Anything else is :class:`InvalidPayload` -> an error reply, never an exception
escaping into Zenoh's callback thread.
"""

from __future__ import annotations

import json
import re
from functools import lru_cache
from pathlib import Path
from typing import Any

import jsonschema
from referencing import Registry, Resource

from cell.errors import ConfigError

from .errors import InvalidPayload, PayloadTooLarge
from .statemachine import STATES

SCHEMA_DIR = Path(__file__).resolve().parents[2] / "docs" / "schemas"


def _reject_constant(name: str) -> Any:
    raise ValueError(f"{name} is not valid JSON")


class Schemas:
    """Compiled validators of ``docs/schemas`` (one instance per service, no module state)."""

    def __init__(self, directory: Path = SCHEMA_DIR):
        self.raw = {p.name: json.loads(p.read_text()) for p in sorted(directory.glob("*.json"))}
        check_state_enums(self.raw)
        registry = Registry().with_resources(
            [(s["$id"], Resource.from_contents(s)) for s in self.raw.values()])
        self._validators = {}
        for name, s in self.raw.items():
            cls = jsonschema.validators.validator_for(s)
            cls.check_schema(s)
            self._validators[name.removesuffix(".json")] = cls(s, registry=registry)
        # an absent request body stands for the empty object: whether {} matches each schema
        # is a constant, worked out once (the state query's request is checked on every call)
        self.empty_object_valid = {name: self._validators[name].is_valid({}) for name in self._validators}

    def validate(self, name: str, obj: Any) -> Any:
        """Raise :class:`InvalidPayload` naming the first error if ``obj`` does not match."""
        v = self._validators[name]
        if v.is_valid(obj):  # the fast path; errors are only enumerated for refusals
            return obj
        err = next(v.iter_errors(obj), None)
        if err is not None:
            where = "/".join(str(p) for p in err.absolute_path) or "(root)"
            raise InvalidPayload(f"{name}: {where}: {err.message[:300]}", schema=name, path=where)
        return obj

    def is_valid(self, name: str, obj: Any) -> bool:
        return self._validators[name].is_valid(obj)


def state_enums(raw: dict[str, dict]) -> list[tuple[str, str, list]]:
    """Every enum of cell states in the schemas ``raw`` (file name -> schema): an enum that holds
    ``idle`` and ``fault``. Returns ``(file, JSON path, enum)`` triples."""
    out = []

    def walk(node, file, path):
        if isinstance(node, dict):
            enum = node.get("enum")
            if isinstance(enum, list) and "idle" in enum and "fault" in enum:
                out.append((file, path, enum))
            for k, v in node.items():
                walk(v, file, f"{path}/{k}")
        elif isinstance(node, list):
            for i, v in enumerate(node):
                walk(v, file, f"{path}/{i}")

    for file, schema in raw.items():
        walk(schema, file, "")
    return out


def check_state_enums(raw: dict[str, dict]) -> None:
    """The schemas' state enums are the state machine's :data:`STATES` (the pipeline's
    ``STAGES`` among them), in order: a stale ``docs/schemas`` file fails the service's start.

    Raises
    ------
    ConfigError
    """
    for file, path, enum in state_enums(raw):
        if tuple(enum) != STATES:
            raise ConfigError(f"docs/schemas/{file} {path}: the state enum {enum} is not the state machine's "
                              f"{list(STATES)} (cell/pipeline/stages.py STAGES)")


MAX_CONTAINERS = 256  # arrays + objects in one payload; a teach request has 23

# A JSON string token: a quote, then runs of ordinary bytes or backslash escapes, then a quote
# (the unrolled form: linear time, no backtracking between the two alternatives).
_STRING_TOKEN = re.compile(rb'"[^"\\]*(?:\\.[^"\\]*)*"', re.DOTALL)


def count_containers(payload: bytes) -> int:
    """Arrays + objects opened in ``payload`` (``[`` and ``{`` outside JSON string tokens), for
    the :data:`MAX_CONTAINERS` cap: exact above the cap; within it, the raw bracket count (an
    upper bound) is returned as is.

    Brackets inside strings (a ``reason`` quoting ``[[[``) are text, not structure. The raw
    byte count is an upper bound and costs microseconds; only when it exceeds
    :data:`MAX_CONTAINERS` are the string tokens cut out (a C-level regex, linear time: about
    25-100 ms for a 1 MB payload here), so a deeply nested payload is still refused before
    the recursive parser sees it. An unterminated string leaves its tail counted; such a
    payload is not JSON anyway.
    """
    raw = payload.count(b"[") + payload.count(b"{")
    if raw <= MAX_CONTAINERS or b'"' not in payload:
        return raw
    structure = _STRING_TOKEN.sub(b"", payload)
    return structure.count(b"[") + structure.count(b"{")


def parse_json(payload: bytes | None, max_bytes: int, empty: Any = None) -> Any:
    """Decode a query payload. ``None``/empty gives ``empty``; else strict UTF-8 JSON with at most
    :data:`MAX_CONTAINERS` arrays/objects outside strings (:func:`count_containers`, before
    parsing, so a deeply nested payload costs nothing and cannot hit the parser's recursion
    limit, while brackets inside a string are accepted)."""
    if payload is None or len(payload) == 0:
        if empty is None:
            raise InvalidPayload("a JSON payload is required")
        return empty
    if len(payload) > max_bytes:
        raise PayloadTooLarge(f"payload of {len(payload)} bytes exceeds {max_bytes}")
    if count_containers(bytes(payload)) > MAX_CONTAINERS:
        raise InvalidPayload(f"payload has more than {MAX_CONTAINERS} arrays/objects")
    try:
        text = payload.decode("utf-8")
        return json.loads(text, parse_constant=_reject_constant)
    except (UnicodeDecodeError, ValueError, RecursionError) as e:
        raise InvalidPayload(f"payload is not valid UTF-8 JSON: {str(e)[:200]}") from None


@lru_cache(maxsize=1)
def default_schemas() -> Schemas:
    """Schemas from the repository's ``docs/schemas`` (compiled once per process)."""
    return Schemas()
