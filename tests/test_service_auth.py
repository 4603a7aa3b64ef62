"""Zenoh user/password authentication + access control on loopback: only the pendant and MES
principals command the cell; a viewer reads; an unknown or password-less session gets nothing."""

import pytest

from cell.service.errors import ServiceUnavailable
from cell.service.client import CellClient
from cell.service.zconf import write_credentials
from service_helpers import connect, make_config, start_service


@pytest.fixture
def secure_cell(tmp_path):
    pw = write_credentials(tmp_path / "creds", ["mes", "pendant", "viewer"])
    cfg = make_config(tmp_path, enabled=True, dictionary_file=str(tmp_path / "creds" / "credentials.txt"))
    svc = start_service(cfg)
    yield svc, pw
    svc.close()


def test_only_command_principals_start_jobs(secure_cell):
    svc, pw = secure_cell
    with connect(svc, "viewer", pw["viewer"]) as viewer:
        assert viewer.state()["state"] == "idle"  # reading is allowed
        assert viewer.demos()
        for key in ("jobs/submit", "cmd/stop", "cmd/abort", "teach", "jobs/x/cancel"):
            body = '{"object": "builtin_mug", "demo": "demo-builtin_mug"}' if key == "jobs/submit" else None
            assert viewer.query_raw(key, body) == [], key  # denied by the ACL: no reply at all
        with pytest.raises(ServiceUnavailable, match="access denied"):
            viewer.submit("builtin_mug", "demo-builtin_mug", job="v1")
    assert svc.store.queued_jobs() == [] and svc.executor.sm.state == "idle"
    with pytest.raises(ServiceUnavailable, match="cannot open"):
        CellClient(svc.endpoint, "cell1", "mes", "wrong-password")
    with pytest.raises(ServiceUnavailable, match="cannot open"):
        CellClient(svc.endpoint, "cell1")  # no credentials at all
    with connect(svc, "mes", pw["mes"]) as mes:
        res = mes.run_job("builtin_mug", "demo-builtin_mug", job="m1", timeout=30)
        assert res["status"] == "succeeded"
    with connect(svc, "pendant", pw["pendant"]) as pendant:
        assert pendant.command("stop")["state"] == "stopped"
        assert pendant.command("reset")["state"] == "idle"
    assert svc.store.get_job("m1").status == "succeeded"
    with pytest.raises(Exception, match="v1"):
        svc.store.get_job("v1")
