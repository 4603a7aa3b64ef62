"""The docker topology on loopback: a router with docker/zenohd.json5 (auth + ACL) opened from
Python, the service as its authenticated client, MES and viewer clients through the router."""

import dataclasses
import json
from pathlib import Path

import pytest

from service_helpers import repo_pendant_routes
from cell.service.app import CellService, build_stages, free_tcp_endpoint
from cell.service.zconf import write_credentials
from service_helpers import connect
from cell.configs import load_all

REPO = Path(__file__).resolve().parents[1]


def test_router_acl_from_docker_config(tmp_path):
    import zenoh

    pw = write_credentials(tmp_path, ["cell", "pendant", "mes", "viewer"])
    endpoint = free_tcp_endpoint()
    conf = zenoh.Config.from_file(str(REPO / "docker" / "zenohd.json5"))
    conf.insert_json5("listen/endpoints", json.dumps([endpoint]))
    conf.insert_json5("transport/auth/usrpwd/dictionary_file", json.dumps(str(tmp_path / "credentials.txt")))
    router = zenoh.open(conf)
    cfg = load_all(REPO / "docker" / "cell.docker.yaml").cell
    cfg = dataclasses.replace(cfg, db=str(tmp_path / "cell.db"),
                              bus=dataclasses.replace(cfg.bus, connect=(endpoint,)),
                              auth=dataclasses.replace(cfg.auth, password_file=str(tmp_path / "cell.password"),
                                                       dictionary_file=str(tmp_path / "credentials.txt")),
                              sim=dataclasses.replace(cfg.sim, time_scale=0.1))
    # client mode: `endpoint` is only where the test clients connect (the router)
    svc = CellService(cfg, build_stages(cfg, sim=True), endpoint, routes=repo_pendant_routes).start()
    svc.executor.take_control_and_start("mes")  # boots stopped (issue 12): the MES resets and starts
    try:
        with connect(svc, "mes", pw["mes"]) as mes:
            assert mes.run_job("builtin_mug", "demo-builtin_mug", job="r1", timeout=30)["status"] == "succeeded"
        with connect(svc, "viewer", pw["viewer"]) as viewer:
            assert viewer.job("r1")["status"] == "succeeded"
            assert viewer.query_raw("jobs/submit", json.dumps({"object": "builtin_mug", "demo": "demo-builtin_mug"})) == []
            assert viewer.query_raw("cmd/stop") == []
        assert svc.executor.sm.state == "idle" and svc.store.queued_jobs() == []
    finally:
        svc.close()
        router.close()
