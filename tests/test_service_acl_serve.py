"""No open doors by default: with authentication off, ``cell serve`` refuses to listen (bus or
pendant) beyond loopback with the named error ``insecure_endpoint``, unless ``--insecure``,
which logs a warning at every start."""

from __future__ import annotations

import dataclasses
import logging
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from cell.commands.serve import pendant_bind_host
from service_helpers import repo_pendant_routes
from cell.service.app import CellService, build_stages, check_exposure
from cell.service.auth import InsecureEndpoint, endpoint_host, is_loopback_host
from service_helpers import connect, make_config

REPO = Path(__file__).resolve().parents[1]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_endpoint_hosts_and_loopback():
    assert endpoint_host("tcp/127.0.0.1:7447") == "127.0.0.1"
    assert endpoint_host("tcp/[::1]:7447") == "::1"
    assert endpoint_host("udp/0.0.0.0:7447#iface=eth0") == "0.0.0.0"
    assert endpoint_host("tls/cell.example:7447?x=1") == "cell.example"
    assert endpoint_host("unixsock-stream//tmp/cell.sock") is None
    for host in ("127.0.0.1", "127.3.4.5", "::1", "localhost", None):
        assert is_loopback_host(host), host
    for host in ("0.0.0.0", "::", "192.168.1.10", "10.0.0.1", "no-such-host.invalid"):
        assert not is_loopback_host(host), host


def test_check_exposure_refuses_beyond_loopback_without_auth(tmp_path):
    cfg = make_config(tmp_path)
    assert cfg.auth.enabled is False
    assert check_exposure(cfg, "tcp/127.0.0.1:7447", "127.0.0.1") == []
    with pytest.raises(InsecureEndpoint) as e:
        check_exposure(cfg, "tcp/0.0.0.0:7447", None)
    assert e.value.code == "insecure_endpoint" and e.value.detail["doors"] == ["bus tcp/0.0.0.0:7447"]
    with pytest.raises(InsecureEndpoint, match="pendant http://0.0.0.0"):
        check_exposure(cfg, "tcp/127.0.0.1:7447", "0.0.0.0")
    client = dataclasses.replace(cfg, bus=dataclasses.replace(cfg.bus, mode="client",
                                                               connect=("tcp/10.1.2.3:7447",)))
    with pytest.raises(InsecureEndpoint, match="10.1.2.3"):
        check_exposure(client, None, None)  # an unauthenticated router connection is a door too
    assert check_exposure(cfg, "tcp/0.0.0.0:7447", "0.0.0.0", insecure=True) == [
        "bus tcp/0.0.0.0:7447", "pendant http://0.0.0.0"]
    secured = make_config(tmp_path, enabled=True)
    assert check_exposure(secured, "tcp/0.0.0.0:7447", "0.0.0.0") == []
    assert pendant_bind_host(cfg, 0) is None
    assert pendant_bind_host(cfg, 8080) == "127.0.0.1"


def test_cli_serve_refuses_open_listen_before_starting_anything(tmp_path, capsys):
    from cell.cli import main

    port = _free_port()
    t0 = time.perf_counter()
    rc = main(["serve", "--sim", "--listen", f"tcp/0.0.0.0:{port}", "--pendant-port", "0",
               "--db", str(tmp_path / "cell.db")])
    assert rc == 2
    assert "insecure_endpoint" in capsys.readouterr().err
    assert time.perf_counter() - t0 < 5.0  # refused before the simulated cell was built
    assert not (tmp_path / "cell.db").exists()
    with socket.socket() as s:  # nothing listens
        assert s.connect_ex(("127.0.0.1", port)) != 0


def test_insecure_start_warns_every_time(tmp_path, caplog):
    """``insecure=True`` starts the service on 0.0.0.0 and logs the warning at each start."""
    cfg = make_config(tmp_path)
    port = _free_port()
    for run in range(2):
        caplog.clear()
        with caplog.at_level(logging.WARNING, logger="cell.service"):
            svc = CellService(cfg, build_stages(cfg, sim=True), f"tcp/0.0.0.0:{port}", insecure=True, routes=repo_pendant_routes).start()
        try:
            warnings = [r for r in caplog.records if "INSECURE" in r.getMessage()]
            assert len(warnings) == 1, (run, caplog.records)
            assert svc.exposed == [f"bus tcp/0.0.0.0:{port}"]
            svc.listen = f"tcp/127.0.0.1:{port}"  # connect the test client over loopback
            with connect(svc) as c:
                st = c.state()  # it serves; every start comes up stopped (core: boot to stopped)
                assert st["state"] == "stopped" and st["detail"]["reason"] == "restarted", st
        finally:
            svc.close()


def test_cell_serve_insecure_process_prints_the_warning(tmp_path):
    """The real command line: ``cell serve --sim --insecure --listen tcp/0.0.0.0:P`` serves and
    says so at start (each start: test_insecure_start_warns_every_time); SIGTERM ends it cleanly."""
    port = _free_port()
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    cmd = [sys.executable, "-m", "cell.cli", "serve", "--sim", "--insecure", "--listen",
           f"tcp/0.0.0.0:{port}", "--pendant-port", "0", "--db", str(tmp_path / "cell.db")]
    p = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                         text=True)
    lines = []
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            line = p.stdout.readline()
            if not line:
                break
            lines.append(line)
            if "serving on" in line:
                break
        assert any("serving on" in ln for ln in lines), lines
        assert any("WARNING" in ln and "insecure" in ln.lower() for ln in lines), lines
    finally:
        p.send_signal(signal.SIGTERM)
        out, _ = p.communicate(timeout=30)
    assert p.returncode == 0, out
