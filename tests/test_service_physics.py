"""The simulated cell on the physics arm (``sim.arm: physics``): the J519 driver streams to the
controller model and the MuJoCo cell tracks what the controller consumed; the part falls onto
the table and is localised where it came to rest; the job result carries ``held``; a part that
is not held fails the job by name; the trajectory stage runs the arm-path check. Real Zenoh on
loopback, a real SQLite file, the real physics."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from cell.configs import load_files
from cell.service.schemas import default_schemas
from cell.service.app import CellService, build_stages, free_tcp_endpoint
from service_helpers import connect, make_config, make_ready, repo_pendant_routes


def _service(tmp_path, arm: str, grip_force: float | None = None):
    cfg = make_config(tmp_path, time_scale=0.1, arm=arm)
    configs = load_files(cfg)
    if grip_force is not None:
        ph = configs.physics
        configs = dataclasses.replace(configs, physics=dataclasses.replace(
            ph, gripper=dataclasses.replace(ph.gripper, grip_force=grip_force)))
    svc = CellService(cfg, build_stages(cfg, sim=True, configs=configs), free_tcp_endpoint(),
                      routes=repo_pendant_routes).start()
    make_ready(svc)
    return svc


def test_a_job_on_the_physics_arm_holds_the_part_and_reports_it(tmp_path, shared_data):
    svc = _service(tmp_path, "physics")
    mes = connect(svc)
    try:
        stages = svc.stages
        # the feeder's part came to rest in physics, and the camera renders it there
        rest = stages.robot.part_pose()
        assert np.allclose(stages.scene.object2base, rest, atol=1e-9)
        assert abs(rest[2, 3] - stages.table_z) < 0.003 and rest[2, 2] > np.cos(np.radians(10))
        cycles0 = stages.robot.servo.cycles
        res = mes.run_job("builtin_mug", "demo-builtin_mug", job="phys-1", timeout=120)
        assert res["status"] == "succeeded", res
        default_schemas().validate("job_result", res)
        held = res["held"]
        assert held["held"] and held["within_slip_limits"] and all(held["fingers_on_part"]), held
        assert not held["part_on_table"] and held["slip_mm"] < 10.0 and held["slip_deg"] < 10.0
        assert res["stages"]["post_rotate"]["held"] == held
        assert res["stages"]["execute"]["arm"] == "physics"
        # the arm-path check ran on the planned trajectory
        assert res["stages"]["execute"]["trajectory"]["path_check"]["passed"] is True
        # the physics tracked every setpoint the controller consumed (and its settle cycles)
        commands = res["stages"]["execute"]["cycles"] + res["stages"]["post_rotate"]["cycles"]
        assert stages.robot.servo.cycles - cycles0 >= commands
        # the part went up with the gripper: it is in the hand, 8+ cm above where it lay
        assert stages.robot.part_pose()[2, 3] > rest[2, 3] + 0.08
        # the arm in physics ended where the controller says it is
        q_phys = stages.robot.sim.data.qpos[stages.robot.sim.cell.arm_qpos]
        assert np.abs(q_phys - stages.robot.joints()).max() < np.radians(0.2)
        # the stored result carries the same block
        assert mes.job("phys-1")["result"]["held"] == held
        # the next part is presented at rest again
        res2 = mes.run_job("builtin_mug", "demo-builtin_mug", job="phys-2", timeout=120)
        assert res2["status"] == "succeeded" and res2["held"]["within_slip_limits"], res2
    finally:
        mes.close()
        svc.close()


@pytest.mark.parametrize("arm", ["physics", "replay"])
def test_a_gripper_too_weak_to_hold_the_part_fails_the_job_by_name(tmp_path, shared_data, arm):
    """0.05 N per finger cannot lift the mug: on the physics arm the job fails with
    ``part_dropped`` and its ``held`` block; the replay arm, which has no physics, executes it."""
    svc = _service(tmp_path, arm, grip_force=0.05)
    mes = connect(svc)
    try:
        res = mes.run_job("builtin_mug", "demo-builtin_mug", job=f"weak-{arm}", timeout=120)
        if arm == "replay":
            assert res["status"] == "succeeded" and "held" not in res, res
            return
        assert res["status"] == "failed" and res["error"] == "part_dropped", res
        default_schemas().validate("job_result", res)
        held = res["held"]
        assert not held["within_slip_limits"] and (not held["held"] or held["slip_mm"] > 10.0), held
        assert "not held" in res["message"]
        assert mes.state()["state"] == "idle"  # a job failure, not an equipment fault
    finally:
        mes.close()
        svc.close()
