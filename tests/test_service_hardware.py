"""The hardware cell: `cell serve --config <cell.yaml>` without --sim, with real parts where they
run here. The camera is the `files` backend playing an RGB-D frame written to a tmp folder (a sim
render of the procedural box part of cell/builtin.py, saved as a D435 would: 16-bit depth in mm,
colour PNG, intrinsics JSON); the robot is the `stream_motion` driver over UDP to the J519
controller simulator on loopback; the part model is the box mesh written as a PLY [m] into the
configured objects folder. A contact-region demonstration is taught through the Zenoh API, then
one job runs end to end. And an unavailable camera stops the service by name before the robot
is connected."""

from __future__ import annotations

import gc
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from cell.config import CONFIG_DIR
from cell.service.app import free_tcp_endpoint
from cell.service.client import CellClient
from cell.config import CELL_YAML
from cell.configs import load_all
from driver_helpers import TOLERANT_CYCLES, tolerant_sim_config

CELL = str(Path(sys.executable).parent / "cell")
PART = "box_part"
TABLE_Z, PART_POSE = -0.33, (0.42, 0.0, 0.0)
BOX_DEMO = {"kind": "contact", "object": PART, "id": "hw-box-top",
            "contact": {"center": [0.0, 0.0, 0.06], "radius": 0.03},
            "approach": [0.0, 0.0, -1.0], "closing_axis": [0.0, 1.0, 0.0]}


def _write_frame(folder: Path, camera2table: np.ndarray) -> None:
    """One sim render of the box part at the nominal placement, in the files backend's format."""
    import cv2

    from cell.builtin import make_box_part_mesh
    from drivers.camera.sim import SimCamera, SimObject, SimScene

    cam = SimCamera(load_all(CELL_YAML).camera.sim, camera2table, SimScene([SimObject(make_box_part_mesh(), np.eye(4))]))
    frame = cam.start().render(cam.scene, np.random.default_rng(7)).frame
    cam.stop()
    folder.mkdir()
    np.save(folder / "depth_000.npy", np.round(frame.depth * 1000.0).astype(np.uint16))
    cv2.imwrite(str(folder / "color_000.png"), np.ascontiguousarray(frame.color[..., ::-1]))
    (folder / "intrinsics.json").write_text(json.dumps(frame.intrinsics.to_dict()))


def _write_config(tmp: Path, frames: Path, sim_port: int, render: bool = True) -> Path:
    """cell.yaml + camera.yaml + driver.yaml of a hardware cell in ``tmp``."""
    from cell.builtin import make_box_part_mesh
    from cell.transforms import make_transform

    # each file: the repository's with the keys of this cell replaced (cell.config: extends)
    camera2table = np.array(yaml.safe_load((CONFIG_DIR / "camera.yaml").read_text())["camera2base"], float)
    table2base = make_transform(np.eye(3), [PART_POSE[0], PART_POSE[1], TABLE_Z])
    camera = {"extends": str(CONFIG_DIR / "camera.yaml"), "backend": "files",
              "camera2base": (table2base @ camera2table).tolist(),
              "files": {"directory": str(frames), "depth_pattern": "depth_*.npy", "loop": True}}
    (tmp / "camera.yaml").write_text(yaml.safe_dump(camera))
    # The controller simulator ticks in this test process while the service and its pipeline
    # run in another, on a shared 2-core box: a status the simulator sends late is the rig's
    # starvation, not the driver's, so the driver tolerates TOLERANT_WALL_S here (3 cycles on a
    # real cell; 12 cycles = 96 ms is shorter than the > 200 ms pauses seen at load 7-8, see
    # tests/driver_helpers.py), as the simulator tolerates the serve process's late commands
    # (fixture j519).
    driver = {"extends": str(CONFIG_DIR / "driver.yaml"), "backend": "stream_motion",
              "stream_motion": {"host": "127.0.0.1", "port": sim_port, "lost_cycles": TOLERANT_CYCLES}}
    (tmp / "driver.yaml").write_text(yaml.safe_dump(driver))
    objects = tmp / "objects"
    objects.mkdir()
    make_box_part_mesh().export(objects / f"{PART}.ply")
    cell = {"extends": str(CONFIG_DIR / "cell.yaml"), "db": "cell.db",  # relative to this cell.yaml
            "jobs": {"progress_min_interval_s": 0.0},
            "control": {"initial_owner": "anonymous"},  # the MES below may start (auth off: anonymous)
            "files": {"camera": "camera.yaml", "driver": "driver.yaml"},
            "workspace": {"table_z": TABLE_Z, "part_pose": list(PART_POSE)},
            "hardware": {"objects_dir": "objects", "objects": [PART]}}
    (tmp / "cell.yaml").write_text(yaml.safe_dump(cell))
    if render:
        _write_frame(frames, camera2table)
    return tmp / "cell.yaml"


@pytest.fixture
def j519():
    from drivers.robot.j519_sim import J519Simulator

    # MOTN-603 after TOLERANT_WALL_S without a command, not after the configured 5 cycles (40 ms):
    # the commands come from the `cell serve` process, which a loaded CI box pauses longer
    sim = J519Simulator(tolerant_sim_config(), host="127.0.0.1", port=0, cycle_ms=8.0).start()
    yield sim
    sim.close()


def _serve(cfg: Path, listen: str) -> subprocess.Popen:
    return subprocess.Popen([CELL, "serve", "--config", str(cfg), "--listen", listen, "--pendant-port", "0",
                             "--once"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def test_hardware_cell_files_camera_stream_motion_job(tmp_path, j519):
    cfg = _write_config(tmp_path, tmp_path / "frames", j519.address[1])
    listen = free_tcp_endpoint()
    proc = _serve(cfg, listen)
    try:
        with CellClient(listen, "cell1", timeout=10.0, retry_s=60.0) as mes:
            mes.wait_alive(timeout=60.0)
            mes.wait_ready(60.0)  # the bus serves first; reset/start wait for the stages (issue 14)
            assert mes.state()["state"] == "stopped"  # every boot: stopped until reset + start (issue 12)
            assert mes.command("reset")["state"] == "idle"
            taught = mes.teach(BOX_DEMO)
            assert taught["skill"]["kind"] == "contact" and taught["skill"]["n_contact"] > 0
            assert [d["id"] for d in mes.demos()] == ["hw-box-top"]  # no built-in demo on hardware
            assert j519.model.commands == []  # teaching a region does not move the arm
            # the J519 simulator's 8 ms cycle runs in this process: no collector pauses while it streams
            assert mes.command("start")["auto_start"] is True
            gc.collect()
            gc.disable()
            try:
                res = mes.run_job(PART, "hw-box-top", options={"speed": 1.0}, timeout=90.0)
            finally:
                gc.enable()
        assert res["status"] == "succeeded", (res.get("error"), res.get("message"), res.get("detail"))
        g = res["grasp"]
        assert g["method"] == "lfd_isf" and g["collision_free"] and g["force_closure"]
        loc = res["stages"]["localise"]
        assert loc["fitness"] >= 0.97  # the recorded frame localised against the configured mesh
        # the grasp is on the part where the (recorded) camera saw it: base frame, nominal placement
        gripper2base = np.asarray(g["gripper2base"], float).reshape(4, 4)
        assert np.linalg.norm(gripper2base[:2, 3] - np.array(PART_POSE[:2])) < 0.03
        assert res["stages"]["execute"]["backend"] == "stream_motion"
        out, _ = proc.communicate(timeout=30)
        assert proc.returncode == 0, out
        assert "(hardware)" in out
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    # the J519 controller simulator received the trajectory over UDP and the arm moved
    q = np.array([c.positions[:6] for c in j519.model.commands])
    assert len(q) > 100 and np.abs(np.diff(q, axis=0)).max() > 1e-6


def test_hardware_cell_refuses_to_start_without_its_camera(tmp_path, j519):
    frames = tmp_path / "no-such-recording"
    cfg = _write_config(tmp_path, frames, j519.address[1], render=False)
    t0 = time.monotonic()
    proc = subprocess.run([CELL, "serve", "--config", str(cfg), "--listen", free_tcp_endpoint(),
                           "--pendant-port", "0"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2, proc.stdout + proc.stderr
    assert "error: camera_error: files camera: folder not found" in proc.stdout + proc.stderr
    assert str(frames) in proc.stdout + proc.stderr
    time.sleep(0.1)
    assert j519.model.commands == []  # the robot was never connected, let alone moved
    assert time.monotonic() - t0 < 120
