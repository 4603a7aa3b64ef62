"""Helpers of the pendant tests: a real service on loopback (simulated cell), the pendant server
as its Zenoh client on a free HTTP port, and a small HTTP client (standard library)."""

from __future__ import annotations

import json
import urllib.error
import urllib.request

from cell.pendant.server import PendantServer
from service_helpers import make_config, start_service


def start_cell(tmp_path, time_scale: float = 0.1):
    """(service, pendant server) on free loopback ports; close pendant first, then service."""
    svc = start_service(make_config(tmp_path, time_scale=time_scale))
    try:
        srv = PendantServer(svc.endpoint, svc.cfg.cell_id, port=0).start()
    except BaseException:
        svc.close()
        raise
    return svc, srv


def http(url: str, body: dict | str | None = None, timeout: float = 30.0) -> tuple[int, object]:
    """GET (``body`` None) or POST JSON; returns (status, decoded JSON or bytes)."""
    data = None if body is None else (body if isinstance(body, str) else json.dumps(body)).encode()
    req = urllib.request.Request(url, data=data, headers={"Content-Type": "application/json"} if data else {})
    try:
        with urllib.request.urlopen(req, timeout=timeout) as r:
            raw, status, ctype = r.read(), r.status, r.headers.get("Content-Type", "")
    except urllib.error.HTTPError as e:
        raw, status, ctype = e.read(), e.code, e.headers.get("Content-Type", "")
    return status, (json.loads(raw) if ctype.startswith("application/json") else raw)


def count_rows(svc, table: str) -> int:
    """Rows of ``jobs`` or ``demos`` in the service's SQLite file, opened read-only."""
    import sqlite3

    assert table in ("jobs", "demos")
    con = sqlite3.connect(f"file:{svc.db_path}?mode=ro", uri=True)
    try:
        return con.execute(f"SELECT COUNT(*) FROM {table}").fetchone()[0]
    finally:
        con.close()
