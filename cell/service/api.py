"""The Zenoh API of the cell (eclipse-zenoh 1.x), everything under ``cell/<cell_id>/``.

Every query is first checked by a :class:`~cell.service.auth.RequestGuard` (with auth on: the
signed request proof in its attachment and the principal's right to the key); the verified
principal is what the executor records in its events, never a client-supplied ``source``.

One queryable on ``cell/<id>/**`` dispatches by key, so every query gets exactly one reply (a
wildcard queryable ``jobs/*`` would also match ``jobs/submit``; two queryables would both answer
a wildcard query). Publications go through one ordered outbox thread, so no Zenoh call is made
from inside a state-machine listener and subscribers see transitions in order.
"""

from __future__ import annotations

import json
import logging
import queue
import re
import threading
import traceback
from concurrent.futures import ThreadPoolExecutor
from typing import Callable

import zenoh

from cell.errors import CellError

from .auth import ANONYMOUS, RequestGuard
from .errors import Busy, InvalidKey, StateTooLarge, UnknownCommand, WrongEndpoint
from .executor import JobExecutor
from .schemas import Schemas, default_schemas, parse_json
from .statemachine import COMMANDS

log = logging.getLogger("cell.service")
_REFUSED = object()  # _checked: the request was refused and answered

_ID = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")
# Keys whose answer takes seconds (the planner runs): answered on the API's planning lane, one
# at a time with at most one waiting (else ``busy``), so they never take the pool's threads.
SLOW_KEYS = ("preview",)
# The stop path's keys and the halt each asks for (answered on the API's stop lane).
STOP_KEYS = {"cmd/stop": "stop", "cmd/abort": "abort"}


class Outbox:
    """Ordered, non-blocking publishing: ``publish`` enqueues, one thread puts."""

    def __init__(self, session, prefix: str):
        self._session = session
        self._prefix = prefix
        self._q: queue.Queue = queue.Queue()
        self._thread = threading.Thread(target=self._run, name="cell-outbox", daemon=True)
        self._thread.start()

    def publish(self, suffix: str, payload: dict) -> None:
        self._q.put((suffix, payload))

    def _run(self) -> None:
        while True:
            item = self._q.get()
            if item is None:
                return
            suffix, payload = item
            if suffix == "__flush__":
                payload.set()
                continue
            try:
                self._session.put(f"{self._prefix}/{suffix}", json.dumps(payload),
                                  encoding=zenoh.Encoding.APPLICATION_JSON)
            except Exception:  # a closed session at shutdown; nothing else to do with it
                log.debug("publish %s failed: %s", suffix, traceback.format_exc(limit=1))

    def flush(self, timeout: float = 2.0) -> None:
        done = threading.Event()
        self._q.put(("__flush__", done))
        done.wait(timeout)

    def close(self, timeout: float = 2.0) -> None:
        self._q.put(None)
        self._thread.join(timeout)


class ApiHandler:
    """Key -> handler dispatch, independent of Zenoh (the fuzz and unit tests call it directly too).

    ``handle(suffix, payload_bytes, principal)`` returns ``(ok, payload_dict)``; it never raises.
    ``principal`` is the already verified caller (``"anonymous"`` with auth off).
    """

    def __init__(self, executor: JobExecutor, max_payload: int, schemas: Schemas | None = None):
        self.ex = executor
        self.max_payload = max_payload
        self.schemas = schemas or default_schemas()
        # the state machine's published snapshot text (lock-free), as :meth:`state_text` answers
        # it; ZenohApi replies it to a state query that needs no check (ZenohApi._state_open)
        self.snapshot_json = executor.sm.snapshot_json

    def handle(self, suffix: str, payload: bytes | None,
               principal: str = ANONYMOUS.principal) -> tuple[bool, object]:
        try:
            return True, self._route(suffix, payload, principal)
        except CellError as e:
            return False, e.to_dict() if _jsonable(e.detail) else {"error": e.code, "message": e.message}
        except Exception as e:  # a bug must become an error reply, not a dead callback thread
            log.error("internal error on %s: %s", suffix, traceback.format_exc())
            return False, _internal_error(e)

    def halt_kind(self, suffix: str, payload: bytes | None) -> str | None:
        """``"stop"`` or ``"abort"`` when the query is a well-formed ``cmd/stop`` or ``cmd/abort``
        (the same parsing and schema as :meth:`handle`), else None; never raises. Checked
        before the halt, so that a malformed request stops nothing and is refused by name."""
        how = STOP_KEYS.get(suffix)
        if how is None:
            return None
        try:
            self._body(payload, "command_request", {})
        except Exception:  # CellError for bad input; anything else (a bug) is no halt either
            return None
        return how

    def state_text(self, payload: bytes | None) -> tuple[bool, str]:
        """The ``state`` query's reply as ``(ok, JSON text)``, never raises, takes no lock: the
        request is checked as :meth:`handle` checks it and the state is the state machine's
        published snapshot (:meth:`StateMachine.snapshot_json`). :class:`ZenohApi` answers it
        on Zenoh's callback thread, without a hand-off to the pool."""
        try:
            self._body(payload, "command_request", {})
        except CellError as e:
            return False, json.dumps(e.to_dict() if _jsonable(e.detail) else {"error": e.code, "message": e.message})
        except Exception as e:  # a bug must become an error reply, not a dead callback thread
            log.error("internal error on state: %s", traceback.format_exc())
            return False, json.dumps(_internal_error(e))
        return True, self.snapshot_json()

    def _body(self, payload: bytes | None, schema: str, empty=None):
        if empty == {} and not payload and self.schemas.empty_object_valid.get(schema):
            return empty  # an absent body is {}, which this schema accepts (Schemas, at start)
        obj = parse_json(payload, self.max_payload, empty)
        return self.schemas.validate(schema, obj)

    def _route(self, suffix: str, payload: bytes | None, principal: str):
        parts = suffix.split("/")
        if any(("*" in p or "$" in p or p == "") for p in parts):
            raise InvalidKey(f"'{suffix}': wildcard or empty chunks are not served; query a concrete key")
        head = parts[0]
        if suffix == "state":
            self._body(payload, "command_request", {})
            return self.ex.sm.snapshot()
        if suffix == "health":
            self._body(payload, "command_request", {})
            return self.ex.health()
        if head == "cmd" and len(parts) == 2:
            if parts[1] not in COMMANDS:
                raise UnknownCommand(f"unknown command '{parts[1]}' (commands: {', '.join(COMMANDS)})")
            # the request's optional "source" is accepted for compatibility and never recorded
            self._body(payload, "command_request", {})
            return self.ex.command(parts[1], principal=principal)
        if suffix == "control":
            return self.ex.set_control(self._body(payload, "control_request")["mode"], principal)
        if suffix == "pendant/heartbeat":
            self._body(payload, "command_request", {})
            return self.ex.pendant_heartbeat(principal)
        if suffix == "teach":
            return self.ex.teach(self._body(payload, "teach_request"), principal=principal)
        if suffix == "preview":
            return self.ex.preview(self._body(payload, "preview_request"))
        if suffix == "demos":
            self._body(payload, "command_request", {})
            return self.ex.store.list_demos()
        if head == "demos" and len(parts) == 2 and _ID.match(parts[1]):
            self._body(payload, "command_request", {})
            return self.ex.store.get_demo(parts[1])
        if head == "jobs" and len(parts) >= 2:
            if suffix == "jobs/submit":
                return self.ex.submit(self._body(payload, "job_submit"), principal=principal)
            job = parts[1]
            if _ID.match(job):
                if len(parts) == 2:
                    self._body(payload, "command_request", {})
                    return self.ex.job_status(job)
                if len(parts) == 3 and parts[2] == "cancel":
                    self._body(payload, "job_cancel", {})
                    return self.ex.cancel(job, principal=principal)
                if len(parts) == 3 and parts[2] == "result":
                    self._body(payload, "command_request", {})
                    st = self.ex.job_status(job)
                    if st["result"] is None:
                        raise InvalidKey(f"job '{job}' has no result yet (status {st['status']})")
                    return st["result"]
        raise InvalidKey(f"no such key: cell/<id>/{suffix}")


def _internal_error(e: Exception) -> dict:
    """The reply body of a bug caught at a boundary (``internal_error``): its type and the first
    200 characters of its message, never the traceback (that goes to the log)."""
    return {"error": "internal_error", "message": f"{type(e).__name__}: {str(e)[:200]}"}


def _jsonable(obj) -> bool:
    try:
        json.dumps(obj)
        return True
    except (TypeError, ValueError):
        return False


class ZenohApi:
    """Binds :class:`ApiHandler` to a Zenoh session: the dispatcher queryable, the liveliness
    token ``cell/<id>/alive`` and the outbox for ``state``, ``events`` and job publications.

    ``guard`` verifies each query's request proof and the principal's right to its key before
    the handler sees it (a refusal is one error reply; the handler is not called)."""

    def __init__(self, session, cell_id: str, handler: ApiHandler, guard: RequestGuard, *,
                 workers: int, halt: Callable[[str], None], max_payload: int):
        self.session = session
        self.prefix = f"cell/{cell_id}"
        self.handler = handler
        self.guard = guard
        self._halt = halt
        self._max_payload = max_payload
        self._queryable = None
        self._token = None
        # Two lanes. Zenoh runs one queryable's callbacks on one thread, so a query that waits
        # (a submit behind a locked database, a teach planning) would hold every later query,
        # a stop included. The callback thread therefore only verifies and routes: cmd/stop and
        # cmd/abort reach the driver right there (level 0 of the lock order, docs/service.md),
        # and everything else is answered by a small pool.
        self._pool = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="cell-api")
        self._stop_lane = ThreadPoolExecutor(max_workers=1, thread_name_prefix="cell-api-stop")
        self._planning_lane = ThreadPoolExecutor(max_workers=1, thread_name_prefix="cell-api-planning")
        self._planning_slots = threading.BoundedSemaphore(2)  # one answered, one waiting
        self._state_bytes = None  # (snapshot text, its reply payload, its length): _state_payload
        self._state_key = f"{self.prefix}/state"  # the hot read: _answer_state
        # A state query with neither attachment nor body, with auth off: the guard's answer is
        # a constant (anonymous: RequestGuard.check of no attachment) and so is the body's check
        # (an absent body is {}, which the state request's schema accepts: ApiHandler.state_text).
        # Both are worked out once, here, and such a query is answered at once (_on_query);
        # with auth on, every state query's proof is verified as before (_answer_state).
        self._state_open = (not guard.enabled and guard.check(self._state_key, "state", None, None) is ANONYMOUS
                            and handler.schemas.empty_object_valid.get("command_request", False))
        self._snapshot_json = handler.snapshot_json
        self._json = zenoh.Encoding.APPLICATION_JSON
        self._state_queryable = None  # the state endpoint's (open_state_endpoint)
        self._state_max_bytes = 0

    def open(self) -> None:
        self._queryable = self.session.declare_queryable(f"{self.prefix}/**", self._on_query,
                                                         complete=True)
        self._token = self.session.liveliness().declare_token(f"{self.prefix}/alive")

    def open_state_endpoint(self, session, max_reply_bytes: int) -> None:
        """Answer ``state`` on a second session, the state endpoint (``bus.state_listen``, on the
        lowlatency transport: ``cell.service.zconf.state_zenoh_config``), exactly as on the main
        one: the same admission, the guard's checks of every request proof, the same held reply
        bytes. Its one queryable covers ``cell/<id>/**`` so that any other key gets one named
        error (``wrong_endpoint``) rather than no reply; a snapshot larger than
        ``max_reply_bytes`` is refused (``state_too_large``), never sent: the lowlatency
        transport closes the link on a message it cannot fit in one batch."""
        self._state_max_bytes = max_reply_bytes
        self._state_queryable = session.declare_queryable(f"{self.prefix}/**", self._on_state_endpoint,
                                                          complete=True)

    def _on_state_endpoint(self, query) -> None:
        """The state endpoint's callback: :meth:`_on_query`'s state path, bounded replies."""
        ke = query.key_expr
        key = str(ke)
        try:
            if key != self._state_key:
                self._answer(query, key, False, WrongEndpoint(
                    f"the state endpoint answers {self._state_key} only: ask {key} on the cell's main "
                    f"endpoint").to_dict())
            elif self._state_open and query.attachment is None and query.payload is None:
                self._reply_state(query, ke, key, self._snapshot_json(), self._state_max_bytes)
            else:
                self._answer_state(query, ke, key, self._state_max_bytes)
        except Exception as e:
            self._answer_internal(query, key, e, "state endpoint: %s failed: %s")

    def _on_query(self, query) -> None:
        """Zenoh's callback thread: verify, then route to a lane; never blocks on the cell, and
        every query is answered (an exception here would leave the querier waiting it out)."""
        ke = query.key_expr  # read once: each read builds a new KeyExpr object (~3 us)
        key = str(ke)
        try:
            if key == self._state_key:
                if self._state_open and query.attachment is None and query.payload is None:
                    # admitted and valid (see __init__): the held reply bytes of the snapshot
                    self._reply_state(query, ke, key, self._snapshot_json())
                else:
                    self._answer_state(query, ke, key)
                return
            self._route(query, key)
        except Exception as e:
            self._answer_internal(query, key, e, "routing %s failed: %s")

    def _answer_internal(self, query, key: str, e: Exception, what: str) -> None:
        """A callback's last resort: log ``what`` (``key``, the traceback) and answer
        ``internal_error``, so that the querier never waits it out; a query already answered and
        dropped before the failure is left as it is."""
        log.error(what, key, traceback.format_exc())
        try:
            self._answer(query, key, False, _internal_error(e))
        except Exception:  # already answered and dropped before the failure
            pass

    def _answer_state(self, query, ke, key: str, max_bytes: int | None = None) -> None:
        """The ``state`` query (the hot read: a MES polls it), answered right here on the callback
        thread: no lock, no hand-off, no dispatch by key. The request is checked as every query
        is (the guard: a refusal is its error reply; then the handler's own check of the body,
        :meth:`ApiHandler.state_text`) and the reply is the payload bytes of the state machine's
        snapshot text (:meth:`_state_payload`), sent to the query's own key expression read once
        (``ke``)."""
        p = query.payload
        payload = None if p is None else p.to_bytes()
        att = query.attachment
        if self._checked(query, key, "state", payload, att) is _REFUSED:
            return
        ok, text = self.handler.state_text(payload)
        if not ok:
            self._answer_text(query, key, False, text)
            return
        self._reply_state(query, ke, key, text, max_bytes)

    def _reply_state(self, query, ke, key: str, text: str, max_bytes: int | None = None) -> None:
        """Reply ``text``'s payload bytes (:meth:`_state_payload`) to ``ke`` and drop the query,
        even if replying fails: the querier never waits it out. ``max_bytes`` (the state
        endpoint): a longer payload is refused by name instead (:class:`StateTooLarge`)."""
        held = self._state_payload(text)
        if max_bytes is not None and held[2] > max_bytes:
            log.error("state endpoint: a snapshot of %d bytes exceeds bus.state_max_reply_bytes %d",
                      held[2], max_bytes)
            self._answer(query, key, False, StateTooLarge(
                f"the state snapshot ({held[2]} bytes) exceeds the state endpoint's {max_bytes} bytes "
                f"(bus.state_max_reply_bytes): ask the cell's main endpoint", size=held[2],
                limit=max_bytes).to_dict())
            return
        with query:
            try:
                query.reply(ke, held[1], encoding=self._json)
            except Exception:
                log.warning("reply on %s failed: %s", key, traceback.format_exc(limit=1))

    def _checked(self, query, key: str, suffix: str, payload, att):
        """The guard's check of one request: its caller, or :data:`_REFUSED` once the refusal has
        been sent as the query's error reply."""
        try:
            return self.guard.check(key, suffix, payload, None if att is None else att.to_bytes())
        except CellError as e:
            log.warning("refused %s: %s: %s", key, e.code, e.message)
            self._answer(query, key, False, e.to_dict())
        except Exception as e:  # a bug in the check is a refusal, never an admitted request
            log.error("request check on %s failed: %s", key, traceback.format_exc())
            self._answer(query, key, False, _internal_error(e))
        return _REFUSED

    def _route(self, query, key: str) -> None:
        suffix = key[len(self.prefix) + 1:] if key.startswith(self.prefix + "/") else key
        payload = None if query.payload is None else query.payload.to_bytes()
        att = query.attachment
        caller = self._checked(query, key, suffix, payload, att)
        if caller is _REFUSED:
            return
        how = self.handler.halt_kind(suffix, payload)
        if how is not None:
            try:
                self._halt(how)  # the driver stops now; the transition and the reply follow
            except Exception:
                log.error("halt on %s failed: %s", key, traceback.format_exc(limit=3))
        # stop and abort (malformed ones too: answered by name) never queue behind other queries
        serve = self._serve
        if suffix in STOP_KEYS:
            lane = self._stop_lane
        elif suffix in SLOW_KEYS:
            if not self._planning_slots.acquire(blocking=False):
                self._answer(query, key, False, Busy("a preview is already being planned: retry when it "
                                                     "has been answered").to_dict())
                return
            lane, serve = self._planning_lane, self._serve_slow
        else:
            lane = self._pool
        try:
            lane.submit(serve, query, key, suffix, payload, caller.principal)
        except RuntimeError:  # shutting down: answer here rather than leave the querier waiting
            self._answer(query, key, False, {"error": "service_unavailable", "message": "the service is closing"})

    def _serve(self, query, key: str, suffix: str, payload: bytes | None, principal: str) -> None:
        ok, body = self.handler.handle(suffix, payload, principal)
        self._answer(query, key, ok, body)

    def _serve_slow(self, query, key: str, suffix: str, payload: bytes | None, principal: str) -> None:
        try:
            self._serve(query, key, suffix, payload, principal)
        finally:
            self._planning_slots.release()

    def _state_payload(self, text: str) -> tuple:
        """``(text, payload, its length in bytes)``: the reply payload (``zenoh.ZBytes``) of the
        state snapshot ``text``, encoded once per snapshot rather than per query: the state
        machine swaps in a new text object on every change (:meth:`StateMachine.snapshot_json`),
        so the text's identity says whether the bytes held are its own. One triple is kept,
        swapped as one reference."""
        held = self._state_bytes
        if held is None or held[0] is not text:
            raw = text.encode("utf-8")
            held = (text, zenoh.ZBytes(raw), len(raw))
            self._state_bytes = held
        return held

    def _answer(self, query, key: str, ok: bool, body) -> None:
        self._answer_text(query, key, ok, None, body)

    def _answer_text(self, query, key: str, ok: bool, text, body=None) -> None:
        """Reply ``text`` (str or ``zenoh.ZBytes``; or ``body`` as JSON when ``text`` is None)."""
        with query:  # always dropped, even if replying fails: the querier never waits it out
            if text is None:
                text = json.dumps(body)
            try:
                if ok:
                    query.reply(query.key_expr, text, encoding=self._json)
                else:
                    query.reply_err(text, encoding=self._json)
            except Exception:
                log.warning("reply on %s failed: %s", key, traceback.format_exc(limit=1))

    def close(self) -> None:
        self._pool.shutdown(wait=True, cancel_futures=False)
        self._stop_lane.shutdown(wait=True)
        self._planning_lane.shutdown(wait=True)
        for ent in (self._token, self._queryable, self._state_queryable):
            if ent is not None:
                try:
                    ent.undeclare()
                except Exception:
                    pass
