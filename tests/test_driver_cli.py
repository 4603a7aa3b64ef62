"""`cell sim-controller` and `cell robot move` as separate processes over loopback UDP."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

from driver_helpers import TOLERANT_CYCLES

REPO = Path(__file__).resolve().parents[1]
CELL = [sys.executable, "-m", "cell.cli"]


@pytest.fixture(scope="module")
def controller():
    """`cell sim-controller --port 0` on a free port (read back from its first line)."""
    p = subprocess.Popen(CELL + ["sim-controller", "--host", "127.0.0.1", "--port", "0",
                                 "--late-cycles", str(TOLERANT_CYCLES)],
                         cwd=REPO, stdout=subprocess.PIPE, text=True)
    line = p.stdout.readline()
    assert "listening on udp://" in line, line
    port = int(line.split("udp://")[1].split()[0].rsplit(":", 1)[1])
    yield port
    p.terminate()
    p.wait(timeout=5)


# Both processes share a 2-core CI box with the rest of the suite: moves that do not test loss
# detection allow TOLERANT_WALL_S without a status (the move) or a command (the simulator, whose
# default MOTN-603 after 5 cycles = 40 ms would fail a move process paused that long).
TOLERANT = ("--lost-cycles", str(TOLERANT_CYCLES))


def run(*args):
    return subprocess.run(CELL + list(args), cwd=REPO, capture_output=True, text=True,
                          timeout=30, env={**os.environ, "PYTHONPATH": str(REPO)})


def test_move_reaches_target_and_exits_0(controller):
    """Exit 0 once the controller reports the target at standstill."""
    r = run("robot", "move", "--backend", "stream_motion", "--host", "127.0.0.1", "--port",
            str(controller), "--joints", "15", "-10", "20", "30", "-60", "90", *TOLERANT)
    assert r.returncode == 0, r.stderr
    assert '"reached": true' in r.stdout and "[15.0, -10.0, 20.0, 30.0, -60.0, 90.0]" in r.stdout
    r = run("robot", "move", "--backend", "stream_motion", "--host", "127.0.0.1", "--port",
            str(controller), "--joints", "0", "0", "0", "0", "-90", "0", *TOLERANT)
    assert r.returncode == 0, r.stderr


def test_out_of_limits_target_exits_2_with_named_error(controller):
    r = run("robot", "move", "--backend", "stream_motion", "--host", "127.0.0.1", "--port",
            str(controller), "--joints", "0", "0", "0", "0", "0", "400")
    assert r.returncode == 2
    assert "error: target_out_of_limits:" in r.stderr


def test_lost_controller_exits_2():
    import socket

    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    r = run("robot", "move", "--backend", "stream_motion", "--host", "127.0.0.1", "--port",
            str(port), "--joints", "1", "0", "0", "0", "-90", "0")
    assert r.returncode == 2 and "error: controller_lost:" in r.stderr


def test_sim_backend_move():
    r = run("robot", "move", "--backend", "sim", "--joints", "5", "5", "5", "5", "-80", "5")
    assert r.returncode == 0, r.stderr
