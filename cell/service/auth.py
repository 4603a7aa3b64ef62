"""Who asked: the authenticated principal of a Zenoh query, and what that principal may do.

Zenoh's user/password authentication admits a session and its access control filters the
messages of that session, but a queryable is not told which user sent a query. So each client
also proves its user inside the query (application level): the ``attachment`` of every query
carries a request proof,

.. code-block:: json

    {"v": 1, "user": "mes", "ts_ms": 1765893600123, "nonce": "<32 hex>", "operator": "alice",
     "sig": "<64 hex>"}

``operator`` is optional (only the pendant principal may name one). ``sig`` is
HMAC-SHA256, keyed with the user's Zenoh password (UTF-8; the same ``user:password`` dictionary
file the Zenoh session authenticates against), over the UTF-8 bytes of the compact JSON array

.. code-block:: text

    ["cell-request-v1", <key>, <user>, <ts_ms>, <nonce>, <operator or "">, <sha256 hex of payload>]

(``json.dumps(..., separators=(",", ":"))``, ``key`` the full key expression queried, e.g.
``cell/cell1/cmd/stop``, the payload's hash over its raw bytes, empty when there is none).
The service accepts a proof only if the user is in its dictionary, the signature matches, the
timestamp is within ``auth.request_max_age_s`` of its own clock and the nonce has not been seen
within that window. The principal recorded in events is then the user, or
``pendant:<operator>`` when the user is ``auth.pendant_principal`` and it names an operator.

With ``auth.enabled: false`` nothing is checked and every caller is ``anonymous`` (the service
then refuses to listen beyond loopback unless started ``--insecure``).
"""

from __future__ import annotations

import hashlib
import heapq
import hmac
import ipaddress
import json
import re
import secrets
import socket
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from cell.errors import CellError, ConfigError

from .config import AuthConfig
from .zconf import key_class

SIGNING_TAG = "cell-request-v1"
MAX_ATTACHMENT_BYTES = 1024  # a proof is ~250 bytes; anything far larger is not one
_OPERATOR = re.compile(r"^[A-Za-z0-9_.@-]{1,64}$")
_NONCE = re.compile(r"^[0-9a-f]{32}$")
_SIG = re.compile(r"^[0-9a-f]{64}$")


# --- named errors (codes are part of the MES/pendant API) ------------------------------------
class AuthError(CellError):
    code = "auth_error"


class AuthRequired(AuthError):
    """Auth is on and the query carries no request proof."""

    code = "auth_required"


class AuthInvalid(AuthError):
    """Malformed proof, unknown user, wrong signature, or an operator named by a non-pendant."""

    code = "auth_invalid"


class AuthStale(AuthError):
    """The proof's timestamp is outside ``auth.request_max_age_s`` of the service's clock."""

    code = "auth_stale"


class AuthReplayed(AuthError):
    """The proof's nonce was already used (a replayed request)."""

    code = "auth_replayed"


class NotAuthorised(AuthError):
    """The authenticated principal may not use this key (e.g. a reader on a command key)."""

    code = "not_authorised"


class InsecureEndpoint(ConfigError):
    """``cell serve`` would listen beyond loopback with authentication off (``--insecure``
    overrides, with a warning at every start)."""

    code = "insecure_endpoint"


@dataclass(frozen=True)
class Caller:
    """The verified origin of a request.

    ``user`` is the Zenoh user (``None`` with auth off); ``principal`` is what events record.
    """

    user: str | None
    principal: str


ANONYMOUS = Caller(None, "anonymous")


def _unverified(attachment: bytes | None) -> Caller:
    """Auth off (the service then listens on loopback only, or was started ``--insecure``): a
    pendant's logged-in operator is recorded as ``pendant:<operator>``, everyone else is
    ``anonymous``. Nothing is proven, so nothing is authorised by it."""
    if not attachment or len(attachment) > MAX_ATTACHMENT_BYTES:
        return ANONYMOUS
    try:
        op = json.loads(attachment.decode("utf-8")).get("operator")
    except (UnicodeDecodeError, ValueError, AttributeError):
        return ANONYMOUS
    if isinstance(op, str) and _OPERATOR.match(op):
        return Caller(None, f"pendant:{op}")
    return ANONYMOUS


def signing_bytes(key: str, user: str, ts_ms: int, nonce: str, operator: str | None,
                  payload: bytes | None) -> bytes:
    """The bytes the request HMAC covers (module docstring); one function for both ends."""
    digest = hashlib.sha256(payload or b"").hexdigest()
    return json.dumps([SIGNING_TAG, key, user, int(ts_ms), nonce, operator or "", digest],
                      separators=(",", ":"), ensure_ascii=False).encode("utf-8")


def _mac(password: str, msg: bytes) -> str:
    return hmac.new(password.encode("utf-8"), msg, hashlib.sha256).hexdigest()


class RequestSigner:
    """Client side: the attachment proving ``user`` for one query."""

    def __init__(self, user: str, password: str, clock: Callable[[], float] = time.time):
        self.user = user
        self._password = password
        self._clock = clock

    def attachment(self, key: str, payload: bytes | None, operator: str | None = None) -> bytes:
        ts_ms = int(round(self._clock() * 1000))
        nonce = secrets.token_hex(16)
        proof = {"v": 1, "user": self.user, "ts_ms": ts_ms, "nonce": nonce,
                 "sig": _mac(self._password, signing_bytes(key, self.user, ts_ms, nonce, operator, payload))}
        if operator is not None:
            proof["operator"] = operator
        return json.dumps(proof, separators=(",", ":")).encode("utf-8")


def read_dictionary(path: str | Path) -> dict[str, str]:
    """``user:password`` lines (Zenoh's usrpwd dictionary format) -> {user: password}."""
    try:
        text = Path(path).read_text(encoding="utf-8")
    except OSError as e:
        raise ConfigError(f"cannot read auth.dictionary_file {path}: {e}") from e
    out: dict[str, str] = {}
    for n, line in enumerate(text.splitlines(), 1):
        line = line.strip()
        if not line:
            continue
        user, sep, pw = line.partition(":")
        if not sep or not user:
            raise ConfigError(f"{path}:{n}: not a user:password line")
        out[user] = pw
    return out


class RequestGuard:
    """Service side: verifies a query's proof and checks the principal's right to the key.

    Parameters
    ----------
    auth : AuthConfig
        ``enabled``, the principals, ``pendant_principal`` and ``request_max_age_s`` [s].
    passwords : dict, optional
        {user: password}; default: read from ``auth.dictionary_file``.
    clock : callable
        Wall clock [s since the epoch] (the proofs carry the client's wall clock).
    """

    def __init__(self, auth: AuthConfig, passwords: dict[str, str] | None = None,
                 clock: Callable[[], float] = time.time):
        self.auth = auth
        self.enabled = auth.enabled
        self._clock = clock
        self._passwords: dict[str, str] = {}
        if self.enabled:
            if passwords is None:
                if not auth.dictionary_file:
                    raise ConfigError("auth.enabled needs auth.dictionary_file (user:password lines): "
                                      "the service verifies request proofs against it")
                passwords = read_dictionary(auth.dictionary_file)
            self._passwords = dict(passwords)
        self._max_age_ms = int(round(auth.request_max_age_s * 1000))
        self._seen: dict[tuple[str, str], int] = {}  # (user, nonce) -> expiry ts_ms
        self._expiry: list[tuple[int, str, str]] = []  # heap of (expiry, user, nonce)
        self._lock = threading.Lock()

    def check(self, key: str, suffix: str, payload: bytes | None, attachment: bytes | None) -> Caller:
        """The caller of one query, or the named refusal (``AuthError`` subclasses)."""
        if not self.enabled:
            return _unverified(attachment)
        caller = self.verify(key, payload, attachment)
        self.authorise(caller, suffix)
        return caller

    def verify(self, key: str, payload: bytes | None, attachment: bytes | None) -> Caller:
        if not attachment:
            raise AuthRequired("this cell requires a signed request proof in the query attachment "
                               "(cell.service.auth)")
        if len(attachment) > MAX_ATTACHMENT_BYTES:
            raise AuthInvalid(f"request proof of {len(attachment)} bytes (at most {MAX_ATTACHMENT_BYTES})")
        try:
            proof = json.loads(attachment.decode("utf-8"))
        except (UnicodeDecodeError, ValueError):
            raise AuthInvalid("request proof is not UTF-8 JSON") from None
        if not isinstance(proof, dict) or proof.get("v") != 1:
            raise AuthInvalid("request proof: expected a JSON object with v = 1")
        user, ts_ms, nonce, sig = (proof.get(k) for k in ("user", "ts_ms", "nonce", "sig"))
        operator = proof.get("operator")
        if (not isinstance(user, str) or type(ts_ms) is not int or not isinstance(nonce, str)
                or not _NONCE.match(nonce) or not isinstance(sig, str) or not _SIG.match(sig)
                or set(proof) - {"v", "user", "ts_ms", "nonce", "sig", "operator"}):
            raise AuthInvalid("request proof: fields v, user, ts_ms (int), nonce (32 hex), sig (64 hex)"
                              " [, operator] expected")
        if operator is not None and (not isinstance(operator, str) or not _OPERATOR.match(operator)):
            raise AuthInvalid("request proof: operator must match [A-Za-z0-9_.@-]{1,64}")
        password = self._passwords.get(user)
        # compare against a dummy for an unknown user too, so its timing does not tell users apart
        expected = _mac(password if password is not None else "\0",
                        signing_bytes(key, user, ts_ms, nonce, operator, payload))
        if not hmac.compare_digest(expected, sig) or password is None:
            raise AuthInvalid("request proof: bad signature or unknown user")
        now_ms = int(round(self._clock() * 1000))
        if abs(now_ms - ts_ms) > self._max_age_ms:
            raise AuthStale(f"request timestamp {(ts_ms - now_ms) / 1000:+.1f} s from the service clock "
                            f"(at most {self.auth.request_max_age_s} s)", skew_s=(ts_ms - now_ms) / 1000)
        with self._lock:
            while self._expiry and self._expiry[0][0] < now_ms:
                _, u, n = heapq.heappop(self._expiry)
                self._seen.pop((u, n), None)
            if (user, nonce) in self._seen:
                raise AuthReplayed("request nonce already used: a replayed request")
            # after ts + max_age the timestamp alone refuses it: the nonce can be forgotten then
            self._seen[(user, nonce)] = ts_ms + self._max_age_ms
            heapq.heappush(self._expiry, (ts_ms + self._max_age_ms, user, nonce))
        if operator is not None:
            if user != self.auth.pendant_principal:
                raise AuthInvalid(f"only the pendant principal '{self.auth.pendant_principal}' may name "
                                  "an operator")
            return Caller(user, f"{user}:{operator}")
        return Caller(user, user)

    def authorise(self, caller: Caller, suffix: str) -> None:
        """Refuse a key the principal's class may not use (the ACL's rule, again, in the app)."""
        cls = key_class(suffix)
        if cls is None:
            return  # not a served key: the dispatcher answers invalid_key
        user = caller.user
        if cls == "command" and user not in self.auth.command_principals:
            raise NotAuthorised(f"principal '{user}' may not use command key '{suffix}'",
                                principal=user, key=suffix)
        if suffix == "pendant/heartbeat" and user != self.auth.pendant_principal:
            raise NotAuthorised(f"only the pendant principal sends pendant/heartbeat, not '{user}'",
                                principal=user, key=suffix)
        if cls == "read" and user not in (*self.auth.read_principals, *self.auth.command_principals):
            raise NotAuthorised(f"principal '{user}' may not read '{suffix}'", principal=user, key=suffix)


# --- no open doors by default ----------------------------------------------------------------
def endpoint_host(endpoint: str) -> str | None:
    """Host part of a Zenoh locator ``proto/host:port[?...][#...]``; ``None`` for local-only
    transports (unix sockets)."""
    proto, _, rest = endpoint.partition("/")
    if proto.startswith("unixsock") or proto == "unixpipe":
        return None
    rest = re.split(r"[?#]", rest, maxsplit=1)[0]
    if rest.startswith("["):
        return rest[1:rest.index("]")] if "]" in rest else rest
    host, _, _port = rest.rpartition(":")
    return host or rest


def is_loopback_host(host: str | None) -> bool:
    """True only if every address ``host`` names is a loopback address (a name that does not
    resolve is not loopback)."""
    if host is None:
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        pass
    try:
        infos = socket.getaddrinfo(host, None)
    except OSError:
        return False
    return bool(infos) and all(ipaddress.ip_address(i[4][0].split("%")[0]).is_loopback for i in infos)
