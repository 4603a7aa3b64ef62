"""Zenoh session configurations: the service's (listen or connect, auth, access control) and a
client's. Key expressions the access-control rules name are built from the cell id here, in one
place, so the ACL, the service's own authorisation check and the API cannot drift apart.

Key classes (suffixes under ``cell/<id>/``; ``*`` is one chunk):

- :data:`COMMAND_SUFFIXES`: queries that command the cell or the robot (command principals).
- :data:`READ_SUFFIXES`: queries that only read (read and command principals).
- Publications (``state``, ``events``, ``jobs/*/progress``, ``jobs/*/result``) and the
  liveliness token ``alive``: put/declared by the service only; anyone authorised subscribes.
"""

from __future__ import annotations

import json
import secrets
from dataclasses import replace
from pathlib import Path

import zenoh

from cell.errors import ConfigError

from .config import AuthConfig, BusConfig

COMMAND_SUFFIXES = ("cmd/*", "jobs/submit", "jobs/*/cancel", "teach", "preview", "control", "pendant/heartbeat")
READ_SUFFIXES = ("state", "health", "demos", "demos/*", "jobs/*", "jobs/*/result",
                 # the pendant's read keys (cell/pendant/routes.py)
                 "objects", "objects/*/model", "camera/image", "camera/hand")

# Every message type of eclipse-zenoh 1.x's access control (zenoh-config AclMessage).
ALL_MESSAGES = ("put", "delete", "declare_subscriber", "query", "declare_queryable", "reply",
                "liveliness_token", "liveliness_query", "declare_liveliness_subscriber")


def command_keys(cell_id: str) -> list[str]:
    """Keys whose queries command the cell or the robot (pendant and MES only)."""
    return [f"cell/{cell_id}/{s}" for s in COMMAND_SUFFIXES]


def read_keys(cell_id: str) -> list[str]:
    """Keys any authorised principal may query."""
    return [f"cell/{cell_id}/{s}" for s in READ_SUFFIXES]


def _matches(pattern: str, suffix: str) -> bool:
    p, s = pattern.split("/"), suffix.split("/")
    return len(p) == len(s) and all(a == "*" or a == b for a, b in zip(p, s))


def key_class(suffix: str) -> str | None:
    """``"command"``, ``"read"`` or ``None`` (not served) for a concrete key suffix.

    ``jobs/submit`` also matches ``jobs/*``: command patterns are tried first.
    """
    if any(_matches(p, suffix) for p in COMMAND_SUFFIXES):
        return "command"
    if any(_matches(p, suffix) for p in READ_SUFFIXES):
        return "read"
    return None


def _rule(rid: str, flow: str, messages, keys) -> dict:
    return {"id": rid, "permission": "allow", "flows": [flow], "messages": list(messages),
            "key_exprs": list(keys)}


def acl_config(cell_id: str, auth: AuthConfig, service_principal: str | None = None) -> dict:
    """Zenoh 1.x ``access_control`` section, least privilege, default deny.

    Flows are those of the instance applying the ACL (the service's peer session, or the
    zenohd router): ``ingress`` = from the remote principal, ``egress`` = to it.

    - Readers may declare subscribers and liveliness subscribers, send liveliness queries and
      queries on :func:`read_keys`; they receive puts, the liveliness token, and replies on the
      read keys. Nothing they put, declare as queryable or as liveliness token, and no reply
      they send, enters.
    - Commanders additionally query and get replies on :func:`command_keys`.
    - ``service_principal`` (router only; in peer mode the service is the local session, which
      the ACL does not filter): every message type under ``cell/<id>/**``.

    Default deny, so a key no rule names, or a wildcard query broader than a rule's key (Zenoh
    applies a rule only to message keys its key expression includes), is denied. One explicit
    deny for readers (deny wins over allow): the read key ``jobs/*`` includes ``jobs/submit``.
    """
    p = f"cell/{cell_id}"
    everything = [f"{p}/**"]
    listen_in = ["declare_subscriber", "liveliness_query", "declare_liveliness_subscriber"]
    rules = [
        _rule("listen-in", "ingress", listen_in, everything),
        # the service's queryable declaration goes out too: a client that declared a querier
        # (an interest in queryables) otherwise learns of none and drops its queries locally
        _rule("listen-out", "egress", ["put", "delete", "liveliness_token", "declare_queryable"],
              everything),
        _rule("read-in", "ingress", ["query"], read_keys(cell_id)),
        _rule("read-out", "egress", ["reply"], read_keys(cell_id)),
        _rule("command-in", "ingress", ["query"], command_keys(cell_id)),
        _rule("command-out", "egress", ["reply"], command_keys(cell_id)),
        {"id": "no-command", "permission": "deny", "flows": ["ingress", "egress"],
         "messages": ["query", "reply"], "key_exprs": command_keys(cell_id)},
    ]
    # An empty principal list gets no subject at all: eclipse-zenoh 1.10 refuses an empty
    # ``usernames`` list ("Given collection was empty"), and an omitted one is a wildcard.
    subjects: list[dict] = []
    policies: list[dict] = []
    if auth.command_principals:
        subjects.append({"id": "commanders", "usernames": list(auth.command_principals)})
        policies.append({"id": "commanders", "rules": ["listen-in", "listen-out", "read-in", "read-out",
                                                       "command-in", "command-out"],
                         "subjects": ["commanders"]})
    if auth.read_principals:
        subjects.append({"id": "readers", "usernames": list(auth.read_principals)})
        policies.append({"id": "readers", "rules": ["listen-in", "listen-out", "read-in", "read-out",
                                                    "no-command"],
                         "subjects": ["readers"]})
    if service_principal:
        rules.append({"id": "service-all", "permission": "allow", "flows": ["ingress", "egress"],
                      "messages": list(ALL_MESSAGES), "key_exprs": everything})
        subjects.append({"id": "service", "usernames": [service_principal]})
        policies.append({"id": "service", "rules": ["service-all"], "subjects": ["service"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


def _base(mode: str, multicast: bool, shared_memory: bool):
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(multicast))
    conf.insert_json5("transport/shared_memory/enabled", json.dumps(shared_memory))
    return conf


def _lowlatency(conf) -> None:
    """Zenoh's lowlatency unicast transport (eclipse-zenoh 1.x): a message is written to the link
    by the thread that sends it, with no transmission queue and no hand-off to Zenoh's tx task
    (which needs QoS off: one priority). It negotiates down: a session without it, at the other
    end, gets the default transport and works as before. It does not fragment: a message that
    does not fit one batch (measured: ~49 100 bytes of payload, eclipse-zenoh 1.10.2) closes the
    link, so only the state endpoint, whose replies are bounded, uses it."""
    conf.insert_json5("transport/unicast/lowlatency", "true")
    conf.insert_json5("transport/unicast/qos/enabled", "false")


def _read_password(path: str) -> str:
    try:
        return Path(path).read_text(encoding="utf-8").strip()
    except OSError as e:
        raise ConfigError(f"cannot read password file {path}: {e}") from e


def service_zenoh_config(cell_id: str, bus: BusConfig, auth: AuthConfig, listen: str | None = None):
    """The service's session: a listening peer (default) or a client of a zenohd router."""
    conf = _base(bus.mode, bus.multicast_scouting, bus.shared_memory)
    if bus.mode == "peer":
        conf.insert_json5("listen/endpoints", json.dumps([listen or bus.listen]))
        # peers found by gossip would connect to each other directly; nothing to gain here
        conf.insert_json5("scouting/gossip/enabled", "false")
    elif bus.mode != "client":
        raise ConfigError(f"bus.mode must be peer or client, not {bus.mode!r}")
    if bus.connect:
        conf.insert_json5("connect/endpoints", json.dumps(list(bus.connect)))
    if auth.enabled:
        usrpwd: dict = {}
        if bus.mode == "peer":
            if not auth.dictionary_file or not Path(auth.dictionary_file).is_file():
                raise ConfigError("auth.enabled needs auth.dictionary_file (user:password lines)")
            usrpwd["dictionary_file"] = str(auth.dictionary_file)
            conf.insert_json5("access_control", json.dumps(acl_config(cell_id, auth)))
        if auth.password_file:
            usrpwd["user"] = auth.user
            usrpwd["password"] = _read_password(auth.password_file)
        elif bus.mode == "client":
            raise ConfigError("auth.enabled in client mode needs auth.password_file")
        conf.insert_json5("transport/auth/usrpwd", json.dumps(usrpwd))
    return conf


def state_zenoh_config(cell_id: str, bus: BusConfig, auth: AuthConfig, listen: str):
    """The service's state endpoint (``bus.state_listen``): a second listening peer, with the
    main session's authentication and access control, on the lowlatency transport
    (:func:`_lowlatency`). It connects to nothing. Peer mode only (a client of a router has no
    endpoint of its own)."""
    if bus.mode != "peer":
        raise ConfigError(f"bus.state_listen needs bus.mode peer (the service listens itself), not {bus.mode!r}")
    if not listen:
        raise ConfigError("the state endpoint needs an endpoint to listen on (bus.state_listen)")
    conf = service_zenoh_config(cell_id, replace(bus, connect=()), auth, listen)
    _lowlatency(conf)
    return conf


def client_zenoh_config(connect: str, user: str | None = None, password: str | None = None,
                        mode: str = "client", shared_memory: bool = False, lowlatency: bool = False):
    """A MES/pendant/CLI session connecting to the service (or to the router). Shared memory
    is off unless asked for, as in the service's ``bus.shared_memory``: the API's messages are
    small, and each session's pool (16 MB) would otherwise become resident. ``lowlatency``: the
    lowlatency transport (:func:`_lowlatency`), for the state endpoint only."""
    conf = _base(mode, False, shared_memory)
    if lowlatency:
        _lowlatency(conf)
    conf.insert_json5("connect/endpoints", json.dumps([connect]))
    if mode == "peer":
        conf.insert_json5("scouting/gossip/enabled", "false")
    if user:
        conf.insert_json5("transport/auth/usrpwd", json.dumps({"user": user, "password": password or ""}))
    return conf


def write_credentials(directory: str | Path, users: list[str]) -> dict[str, str]:
    """Generate random passwords: ``<dir>/credentials.txt`` (dictionary for the service or
    router) and ``<dir>/<user>.password`` per user (mode 0600). Returns {user: password}."""
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    pw = {u: secrets.token_urlsafe(18) for u in users}
    dict_file = d / "credentials.txt"
    dict_file.write_text("".join(f"{u}:{p}\n" for u, p in pw.items()), encoding="utf-8")
    dict_file.chmod(0o600)
    for u, p in pw.items():
        f = d / f"{u}.password"
        f.write_text(p + "\n", encoding="utf-8")
        f.chmod(0o600)
    return pw
