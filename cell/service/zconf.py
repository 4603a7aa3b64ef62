"""Zenoh session configurations: the service's (listen or connect, auth, access control) and a
client's. Key expressions the access-control rules name are built from the cell id here, in one
place, so the ACL and the API cannot drift apart.
"""

from __future__ import annotations

import json
import secrets
from pathlib import Path

from cell.errors import ConfigError

from .config import AuthConfig, BusConfig


def command_keys(cell_id: str) -> list[str]:
    """Keys whose queries command the cell or the robot (pendant and MES only)."""
    p = f"cell/{cell_id}"
    return [f"{p}/cmd/*", f"{p}/jobs/submit", f"{p}/jobs/*/cancel", f"{p}/teach"]


def acl_config(cell_id: str, auth: AuthConfig) -> dict:
    """Zenoh 1.x ``access_control`` section.

    Default deny. Command principals may do everything under ``cell/<id>/**``; read principals
    may query and subscribe there, but an explicit deny on :func:`command_keys` wins (Zenoh gives
    deny rules precedence), because ``jobs/*`` also matches ``jobs/submit``.
    """
    p = f"cell/{cell_id}"
    every = ["put", "delete", "declare_subscriber", "query", "declare_queryable", "reply",
             "liveliness_token", "liveliness_query", "declare_liveliness_subscriber"]
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": [
            {"id": "cell-all", "permission": "allow", "flows": ["ingress", "egress"],
             "messages": every, "key_exprs": [f"{p}/**"]},
            {"id": "cell-read", "permission": "allow", "flows": ["ingress", "egress"],
             "messages": ["query", "reply", "declare_subscriber", "put", "delete", "declare_queryable",
                          "liveliness_token", "liveliness_query", "declare_liveliness_subscriber"],
             "key_exprs": [f"{p}/**"]},
            {"id": "cell-no-command", "permission": "deny", "flows": ["ingress", "egress"],
             "messages": ["query", "reply"], "key_exprs": command_keys(cell_id)},
        ],
        "subjects": [
            {"id": "commanders", "usernames": list(auth.command_principals)},
            *([{"id": "readers", "usernames": list(auth.read_principals)}] if auth.read_principals else []),
        ],
        "policies": [
            {"rules": ["cell-all"], "subjects": ["commanders"]},
            *([{"rules": ["cell-read", "cell-no-command"], "subjects": ["readers"]}]
              if auth.read_principals else []),
        ],
    }


def _base(mode: str, multicast: bool):
    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(multicast))
    return conf


def _read_password(path: str) -> str:
    try:
        return Path(path).read_text(encoding="utf-8").strip()
    except OSError as e:
        raise ConfigError(f"cannot read password file {path}: {e}") from e


def service_zenoh_config(cell_id: str, bus: BusConfig, auth: AuthConfig, listen: str | None = None):
    """The service's session: a listening peer (default) or a client of a zenohd router."""
    conf = _base(bus.mode, bus.multicast_scouting)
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


def client_zenoh_config(connect: str, user: str | None = None, password: str | None = None,
                        mode: str = "client"):
    """A MES/pendant/CLI session connecting to the service (or to the router)."""
    conf = _base(mode, False)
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
