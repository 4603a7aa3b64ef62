"""A client of the cell's Zenoh API, as a MES or the pendant would write it (the CLI uses it)."""

from __future__ import annotations

import json
import queue
import threading
import time
import uuid
from typing import Any, Callable

import orjson
import zenoh

from .auth import RequestSigner
from .errors import RemoteError, ServiceUnavailable
from .zconf import client_zenoh_config

_NO_CONSOLIDATION = zenoh.ConsolidationMode.NONE  # CellClient.query: the one reply as it arrives
# Keys a client asks again and again (a MES polls the state, the pendant beats): queried through
# a querier declared once per key rather than ``session.get``, which declares one per query
_REPEATED_KEYS = ("state", "health", "pendant/heartbeat")

READY_POLL_S = 0.05  # state queries while waiting for a starting service's stages [s]

# The halts go out ahead of everything else this client sends: Zenoh's highest user priority and
# express (not held back to batch). Queries of one priority leave a session in order, so without
# this a stop sent while a large request (a teach, an inline demo) is still being written waited
# for its last fragment; with it the stop overtakes (docs/service.md "The stop's priority"). The
# reply comes back at the query's priority. Needs QoS on the link, the main session's default.
_HALT_SUFFIXES = ("cmd/stop", "cmd/abort")
_HALT_QOS = {"priority": zenoh.Priority.REAL_TIME, "express": True}


# orjson reads an integer outside int64/uint64 as a float, silently: a reply with a run of 19
# digits or more (every integer that can fall outside has |x| >= 1e18) is left to json.loads.
# The run is found by mapping digits to "0" and the rest to " " (bytes.translate, < 1 us on the
# state reply; a regular expression took ~6 us, half of what orjson saves)
_DIGITS_TO_ZERO = bytes(48 if 48 <= i <= 57 else 32 for i in range(256))
_LONG_RUN = b"0" * 19


def _loads(raw: bytes) -> Any:
    """A reply's JSON: orjson's decoder (the state reply, long-number check included, in
    under half of ``json.loads``'s time; docs/service.md), and ``json.loads`` for what orjson
    refuses or reads otherwise but Python's JSON accepts (``NaN``/``Infinity``, which the
    service's ``json.dumps`` may write; integers beyond 64 bits): the values ``json.loads``
    gives. Raises ``ValueError`` when neither decodes it."""
    if _LONG_RUN in raw.translate(_DIGITS_TO_ZERO):
        return json.loads(raw)
    try:
        return orjson.loads(raw)
    except orjson.JSONDecodeError:
        return json.loads(raw)


def _read_only(self, *args, **kwargs):
    raise TypeError("a state reply is read-only: the client hands the same object to every caller "
                    "while the state is unchanged; copy.deepcopy() gives a mutable copy")


class FrozenDict(dict):
    """A JSON object that refuses changes through its methods: :meth:`CellClient.state`'s reply,
    shared by every call that gets the same reply bytes. It is a ``dict`` for everything that
    reads (``==``, ``json.dumps``, ``isinstance``, jsonschema); ``copy()`` is a plain shallow
    copy and ``copy.deepcopy`` a plain mutable tree (:func:`thaw`)."""

    __slots__ = ()
    __init__ = __setitem__ = __delitem__ = __ior__ = _read_only
    clear = pop = popitem = setdefault = update = _read_only

    def __deepcopy__(self, memo) -> dict:
        return thaw(self)

    def __reduce_ex__(self, protocol):
        return thaw, (dict(self),)


class FrozenList(list):
    """A JSON array that refuses changes through its methods (see :class:`FrozenDict`)."""

    __slots__ = ()
    __init__ = __setitem__ = __delitem__ = __iadd__ = __imul__ = _read_only
    append = extend = insert = pop = remove = clear = sort = reverse = _read_only

    def __deepcopy__(self, memo) -> list:
        return thaw(self)

    def __reduce_ex__(self, protocol):
        return thaw, (list(self),)


def freeze(value: Any) -> Any:
    """Decoded JSON as :class:`FrozenDict` / :class:`FrozenList` (scalars are immutable already):
    each container copied in C, only the nested containers visited in Python."""
    t = type(value)
    if t is dict:
        out = dict.__new__(FrozenDict)
        dict.update(out, value)
        for k, v in value.items():
            tv = type(v)
            if tv is dict or tv is list:
                dict.__setitem__(out, k, freeze(v))
        return out
    if t is list:
        out = list.__new__(FrozenList)
        list.extend(out, value)
        for i, v in enumerate(value):
            tv = type(v)
            if tv is dict or tv is list:
                list.__setitem__(out, i, freeze(v))
        return out
    return value


def thaw(value: Any) -> Any:
    """A plain mutable copy of (frozen) decoded JSON."""
    if isinstance(value, dict):
        return {k: thaw(v) for k, v in value.items()}
    if isinstance(value, list):
        return [thaw(v) for v in value]
    return value


class CellClient:
    """Connects to the service (or its router) and speaks ``cell/<cell_id>/...``.

    Parameters
    ----------
    connect : str
        Zenoh endpoint, e.g. ``tcp/127.0.0.1:7447``.
    cell_id : str
    user, password : str, optional
        Zenoh user/password principal (``mes``, ``pendant``, ...) when auth is on. With both
        given, every query also carries the signed request proof of ``cell.service.auth`` (the
        service records this user, or ``pendant:<operator>``, as the principal in its events).
    timeout : float
        Per-query timeout [s].
    retry_s : float
        Keep trying to open the session for this long [s] (the service may still be starting).
    state_connect : str, optional
        The service's state endpoint (its ``bus.state_listen``): :meth:`state` then asks there,
        through a second session on Zenoh's lowlatency transport (docs/service.md "The state
        endpoint"); everything else goes to ``connect``. Opened at once, retried for ``retry_s``
        as the main session: a service without that endpoint is ``service_unavailable``.
    """

    def __init__(self, connect: str, cell_id: str = "cell1", user: str | None = None,
                 password: str | None = None, timeout: float = 5.0, mode: str = "client",
                 retry_s: float = 0.0, state_connect: str | None = None):
        self.prefix = f"cell/{cell_id}"
        self.timeout = timeout
        self._signer = RequestSigner(user, password) if user and password is not None else None
        deadline = time.monotonic() + retry_s
        self.session = self._open(client_zenoh_config(connect, user, password, mode), connect, deadline)
        self._subs: list = []
        self._queriers: dict = {}
        self._querier_lock = threading.Lock()
        self._state_querier = None  # _queriers["state"] once declared: state()'s own path
        # state()'s last reply: (its payload bytes, its frozen value), swapped as one reference;
        # an equal reply is answered with the same read-only value, without decoding it again
        self._state_held: tuple[bytes, Any] | None = None
        # the state endpoint's session and its state querier (declared at once: state() then
        # never takes the generic path)
        self.state_session = None
        self._endpoint_querier = None
        if state_connect:
            try:
                self.state_session = self._open(client_zenoh_config(state_connect, user, password, mode,
                                                                    lowlatency=True), state_connect, deadline)
            except BaseException:
                self.session.close()
                raise
            self._endpoint_querier = self.state_session.declare_querier(
                f"{self.prefix}/state", consolidation=_NO_CONSOLIDATION, timeout=self.timeout)

    @staticmethod
    def _open(conf, connect: str, deadline: float):
        while True:  # a client session fails at once if nothing listens yet: retry until deadline
            try:
                return zenoh.open(conf)
            except zenoh.ZError as e:
                if time.monotonic() >= deadline:
                    raise ServiceUnavailable(f"cannot open a Zenoh session to {connect}: {e}") from None
                time.sleep(0.2)

    def close(self) -> None:
        for q in self._queriers.values():
            try:
                q.undeclare()
            except Exception:
                pass
        self._queriers.clear()
        self._state_querier = None
        for s in self._subs:
            try:
                s.undeclare()
            except Exception:
                pass
        self._subs.clear()
        if self._endpoint_querier is not None:
            try:
                self._endpoint_querier.undeclare()
            except Exception:
                pass
            self._endpoint_querier = None
        if self.state_session is not None:
            self.state_session.close()
            self.state_session = None
        self.session.close()

    def __enter__(self) -> "CellClient":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # --- plumbing ----------------------------------------------------------------------------
    def wait_alive(self, timeout: float = 5.0) -> None:
        """Block until the service's liveliness token is visible (avoids the start-up race)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            replies = list(self.session.liveliness().get(f"{self.prefix}/alive", timeout=0.5))
            if any(r.ok is not None for r in replies):
                break
            time.sleep(0.05)
        else:
            raise ServiceUnavailable(f"no cell '{self.prefix}' alive within {timeout} s")
        # the state endpoint's queryable, as this client's querier sees it (a query sent before
        # its declaration arrives is dropped on this side, unanswered)
        while self._endpoint_querier is not None and not self._endpoint_querier.matching_status.matching:
            if time.monotonic() >= deadline:
                raise ServiceUnavailable(f"no state endpoint of cell '{self.prefix}' within {timeout} s")
            time.sleep(0.01)
        return

    def wait_ready(self, timeout: float = 60.0) -> dict:
        """Block until the service's stages are ready (its state's ``startup`` leaves
        ``starting``; the bus serves earlier, see docs/service.md "Start-up"); returns that state.

        A state query that gets no reply within the query timeout is asked again until
        ``timeout``: while the start-up worker imports open3d, whose C++ module initialisation
        holds Python's GIL for seconds on a loaded machine, the service's callback thread cannot
        answer (docs/service.md, "Start-up").

        Raises
        ------
        RemoteError
            ``startup_failed``: the service's start-up failed (the state names its code).
        ServiceUnavailable
            Still starting (or not answering) after ``timeout`` [s].
        """
        deadline = time.monotonic() + timeout
        while True:
            try:
                st = self.state()
            except ServiceUnavailable:
                if time.monotonic() >= deadline:
                    raise
                continue
            startup = st["startup"]
            if startup["state"] == "ready":
                return st
            if startup["state"] == "failed":
                raise RemoteError("startup_failed", f"the cell's start-up failed: {startup.get('error')}: "
                                  f"{startup.get('message')}", error=startup.get("error"))
            if time.monotonic() >= deadline:
                raise ServiceUnavailable(f"cell '{self.prefix}' still starting after {timeout} s")
            time.sleep(READY_POLL_S)

    def _query_kw(self, key: str, data: bytes | None, operator: str | None) -> dict[str, Any]:
        """``session.get``'s payload and attachment (the signed request proof) for one query."""
        kw: dict[str, Any] = {} if data is None else {"payload": data}
        if self._signer is not None:
            kw["attachment"] = self._signer.attachment(key, data, operator)
        elif operator is not None:
            # auth off (loopback only): the operator is named but cannot be proven
            kw["attachment"] = json.dumps({"operator": operator})
        return kw

    def query_raw(self, suffix: str, payload: bytes | str | None = None,
                  timeout: float | None = None, operator: str | None = None) -> list[tuple[bool, Any]]:
        """All replies to one query as (ok, decoded JSON or text).

        ``operator`` (the pendant's logged-in operator) goes into the signed request proof; it
        is only sent when this client has a user and password (auth on).
        """
        key = f"{self.prefix}/{suffix}"
        data = payload.encode("utf-8") if isinstance(payload, str) else payload
        out = []
        kw = self._query_kw(key, data, operator)
        if suffix in _HALT_SUFFIXES:
            kw.update(_HALT_QOS)
        for r in self.session.get(key, timeout=timeout or self.timeout, **kw):
            ok = r.ok is not None
            raw = (r.ok if ok else r.err).payload.to_bytes()
            try:
                body = _loads(raw)
            except ValueError:
                body = raw.decode("utf-8", "replace")
            out.append((ok, body))
        return out

    def query(self, suffix: str, body: Any = None, timeout: float | None = None,
              operator: str | None = None) -> Any:
        """One query; the decoded reply, or :class:`RemoteError` carrying the service's code.

        The service answers every query with exactly one reply (one dispatcher queryable,
        ``cell.service.api``), so this asks for it unconsolidated and returns on it, without
        waiting for the query's final message (which follows once the service drops the query)."""
        return self._value(*self._ask(suffix, body, timeout, operator))

    def _ask(self, suffix: str, body: Any = None, timeout: float | None = None,
             operator: str | None = None) -> tuple[bool, bytes]:
        """:meth:`query`'s one reply, undecoded: ``(ok, payload bytes)``."""
        key = f"{self.prefix}/{suffix}"
        data = None if body is None else json.dumps(body).encode("utf-8")
        # no consolidation: Zenoh's default (latest per key) holds every reply back until the
        # final; there is one reply, so nothing to consolidate
        kw = self._query_kw(key, data, operator)
        if suffix in _REPEATED_KEYS and (timeout is None or timeout == self.timeout):
            querier = self._queriers.get(suffix)
            if querier is None:
                with self._querier_lock:  # one querier per key when threads share the client
                    querier = self._queriers.get(suffix)
                    if querier is None:
                        querier = self._queriers[suffix] = self.session.declare_querier(
                            key, consolidation=_NO_CONSOLIDATION, timeout=self.timeout)
                        if suffix == "state":
                            self._state_querier = querier
            replies = querier.get(**kw)
        else:
            if suffix in _HALT_SUFFIXES:
                kw.update(_HALT_QOS)
            replies = self.session.get(key, timeout=timeout or self.timeout, consolidation=_NO_CONSOLIDATION, **kw)
        for r in replies:
            sample = r.ok
            return (True, sample.payload.to_bytes()) if sample is not None else (False, r.err.payload.to_bytes())
        raise ServiceUnavailable(f"no reply on {self.prefix}/{suffix} (service down or access denied)")

    @staticmethod
    def _value(ok: bool, raw: bytes) -> Any:
        """:meth:`query`'s result of its one reply: the decoded JSON (the text if it is none), or
        :class:`RemoteError` for an error reply."""
        try:
            data = _loads(raw)
        except ValueError:
            data = raw.decode("utf-8", "replace")
        if not ok:
            if isinstance(data, dict) and "error" in data:
                raise RemoteError(data["error"], data.get("message", ""), **data.get("detail", {}))
            raise RemoteError("error", str(data))
        return data

    def subscribe(self, suffix: str, callback: Callable[[dict], None]):
        """Subscribe to ``cell/<id>/<suffix>``; ``callback`` gets the decoded JSON."""
        def on_sample(sample):
            try:
                callback(_loads(sample.payload.to_bytes()))
            except ValueError:
                pass
        sub = self.session.declare_subscriber(f"{self.prefix}/{suffix}", on_sample)
        self._subs.append(sub)
        return sub

    # --- the API -----------------------------------------------------------------------------
    # ``operator``: the pendant's logged-in operator, recorded as ``pendant:<operator>`` (the
    # service refuses it from any other principal); ignored with auth off.
    def state(self) -> dict:
        """``cell/<id>/state``: the same reply and errors as :meth:`query` ``("state")``, as a
        read-only value (:class:`FrozenDict`, nested objects and arrays frozen too): a reply
        equal, byte for byte, to this client's previous one is answered with the same object,
        without decoding it again (a MES polls an unchanged state; the decoding after the reply
        was most of the query's margin over a bare Zenoh get: docs/service.md, session 19). Any
        other reply is decoded. ``copy.deepcopy`` of it is a plain mutable copy.

        Once the state querier is declared (by the first call), a client without request proofs
        (auth off) asks it directly, skipping the generic query's key and proof handling. With a
        state endpoint (``state_connect``) it asks there, with the request proof when this client
        signs (auth on)."""
        querier = self._endpoint_querier
        if querier is not None:
            replies = querier.get() if self._signer is None else querier.get(
                **self._query_kw(f"{self.prefix}/state", None, None))
        else:
            querier = self._state_querier
            if querier is None or self._signer is not None:
                return self._state_value(*self._ask("state"))
            replies = querier.get()
        for r in replies:
            sample = r.ok
            if sample is None:
                return self._value(False, r.err.payload.to_bytes())
            raw = sample.payload.to_bytes()
            held = self._state_held
            if held is not None and held[0] == raw:
                return held[1]
            return self._state_value(True, raw)
        raise ServiceUnavailable(f"no reply on {self.prefix}/state (service down or access denied)")

    def _state_value(self, ok: bool, raw: bytes) -> Any:
        """:meth:`state`'s value of one reply: the held one for the same bytes, else decoded
        (:meth:`_value`: an error reply raises), frozen and held."""
        held = self._state_held
        if ok and held is not None and held[0] == raw:
            return held[1]
        value = freeze(self._value(ok, raw))
        self._state_held = (raw, value)
        return value

    def health(self) -> dict:
        """Workers and storage of the service (``cell/<id>/health``, any authorised reader)."""
        return self.query("health")

    def command(self, name: str, reason: str | None = None, operator: str | None = None) -> dict:
        return self.query(f"cmd/{name}", {"reason": reason} if reason else None, operator=operator)

    def control(self, mode: str, operator: str | None = None) -> dict:
        """Take the point of control: ``"local"`` (pendant) or ``"remote"`` (MES)."""
        return self.query("control", {"mode": mode}, operator=operator)

    def pendant_heartbeat(self, operator: str | None = None) -> dict:
        """The pendant's liveness signal (about every 0.5 s while a browser event stream is open)."""
        return self.query("pendant/heartbeat", operator=operator)

    def teach(self, demo: dict, operator: str | None = None) -> dict:
        return self.query("teach", demo, timeout=max(self.timeout, 30.0), operator=operator)

    def preview(self, demo: str | dict, object2base=None, timeout: float | None = None,
                operator: str | None = None) -> dict:
        """``cell/<id>/preview``: the cell's plan of a stored demo id or a demonstration at
        ``object2base`` (16 floats, row-major, [m]; None: where it finds the part now)."""
        body: dict = {"demo": demo}
        if object2base is not None:
            body["object2base"] = [float(x) for x in object2base]
        return self.query("preview", body, timeout=timeout or max(self.timeout, 60.0), operator=operator)

    def demos(self) -> list[dict]:
        return self.query("demos")

    def demo(self, demo_id: str) -> dict:
        return self.query(f"demos/{demo_id}")

    def submit(self, obj: str, demo: str | dict, job: str | None = None, options: dict | None = None,
               operator: str | None = None) -> dict:
        body: dict = {"object": obj, "demo": demo}
        if job:
            body["job"] = job
        if options:
            body["options"] = options
        return self.query("jobs/submit", body, operator=operator)

    def job(self, job_id: str) -> dict:
        return self.query(f"jobs/{job_id}")

    def cancel(self, job_id: str, operator: str | None = None) -> dict:
        return self.query(f"jobs/{job_id}/cancel", operator=operator)

    def run_job(self, obj: str, demo: str | dict, job: str | None = None, options: dict | None = None,
                on_progress: Callable[[dict], None] | None = None, timeout: float = 120.0,
                operator: str | None = None) -> dict:
        """Submit and wait for the result, as a MES does: subscribe to progress and result
        first, then submit; fall back to querying the status if the result was missed."""
        job = job or f"mes-{uuid.uuid4().hex[:12]}"
        results: queue.Queue = queue.Queue()
        subs = [self.subscribe(f"jobs/{job}/result", results.put)]
        if on_progress is not None:
            subs.append(self.subscribe(f"jobs/{job}/progress", on_progress))
        try:
            acc = self.submit(obj, demo, job, options, operator=operator)
            if acc.get("result") is not None:  # already final (e.g. interrupted): at once
                return acc["result"]
            deadline = time.monotonic() + timeout
            while time.monotonic() < deadline:
                try:
                    return results.get(timeout=0.5)
                except queue.Empty:
                    st = self.job(job)
                    if st.get("result") is not None and st["status"] not in ("queued", "running"):
                        return st["result"]
            raise ServiceUnavailable(f"job {job} did not finish within {timeout} s")
        finally:
            for s in subs:
                s.undeclare()
                self._subs.remove(s)


def watch(client: CellClient, suffix: str, stop: threading.Event, callback: Callable[[dict], None]) -> None:
    """Subscribe until ``stop`` is set (CLI helper)."""
    client.subscribe(suffix, callback)
    stop.wait()
