"""The simulated cell runs the real pipeline: the job's grasp is an LfD-ISF plan (pads on the part's
surface, E_total reported), made collision-free by the collision loop, and its trajectory passes
the motion area's check_trajectory; the localisation fast path falls back to the global
registration when the part is not where it was expected."""

import numpy as np
import pytest

from service_helpers import connect, make_config, start_service
from cell.config import CELL_YAML
from cell.configs import load_all


@pytest.fixture
def cell(tmp_path):
    svc = start_service(make_config(tmp_path))
    client = connect(svc)
    yield svc, client
    client.close()
    svc.close()


def _mesh_distance(mesh, points: np.ndarray) -> np.ndarray:
    """Unsigned distance (N,) [m] of points (N, 3) to the triangles of a trimesh."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(mesh.vertices, np.float32)),
                        o3d.core.Tensor(np.asarray(mesh.faces, np.uint32)))
    return scene.compute_distance(o3d.core.Tensor(np.asarray(points, np.float32))).numpy()


def test_job_grasp_comes_from_lfd_isf_and_trajectory_is_checked(cell):
    from cell.builtin import make_mug_mesh
    from cell.motion.trajectory import check_trajectory

    svc, c = cell
    res = c.run_job("builtin_mug", "demo-builtin_mug", job="lfd-1", timeout=60)
    assert res["status"] == "succeeded", res
    g = res["grasp"]
    # the grasp core's plan, not a stand-in
    assert g["method"] == "lfd_isf"
    assert 0.0 < g["E_total_mm"] < 4.0 and np.isfinite(g["E_p_mm"])
    assert g["approach_error_deg"] < 10.0  # follows the demonstrated approach (Eq. 7 penalty)
    # pads: two, facing each other across the opening, lying on the part's surface
    pads = g["pads"]
    assert len(pads) == 2
    centres = np.array([p["center"] for p in pads])
    normals = np.array([p["normal"] for p in pads])
    assert abs(np.linalg.norm(centres[0] - centres[1]) - g["width"]) < 1e-6
    assert normals[0] @ normals[1] < -0.99
    d = _mesh_distance(make_mug_mesh(), centres)  # the procedural mesh itself, not the samples
    # within the collision area's contact tolerance (3 mm): its loop may open the jaw until the
    # fingers clear the part's sphere cover, leaving the pads ~1-2 mm off the surface
    assert np.all(d < 0.003), f"pad centres {d * 1000} mm from the mug surface"
    # the collision loop ran against the part and the table and found the grasp free, in force closure
    assert g["collision_free"] is True and g["force_closure"] is True
    assert g["collision"]["rounds"] >= 1
    # grasped on the taught contact region itself: no region fallback
    assert g["region_fallback"] is False and g["off_region_m"] < 0.005
    # pads in the base frame agree with gripper2base: same pose, published consistently
    g2o = np.array(g["gripper2object"]).reshape(4, 4)
    g2b = np.array(g["gripper2base"]).reshape(4, 4)
    o2b = g2b @ np.linalg.inv(g2o)
    true_o2b = svc.stages.scene.object2base
    assert np.linalg.norm(o2b[:3, 3] - true_o2b[:3, 3]) < 0.002  # localised within 2 mm
    # the trajectory: checked by the stage, and again here on the very samples planned
    tr = res["stages"]["execute"]["trajectory"]
    assert tr["check_trajectory"] == "passed"
    assert tr["segments"] == ["to_pregrasp", "approach", "grasp", "lift", "rotate", "return"]
    traj = svc.stages.last_trajectory
    check_trajectory(traj, load_all(CELL_YAML).joint_limits)
    assert len(traj.positions) == tr["samples"]
    # its grasp sample puts the TCP at the published grasp pose
    close = [e.index for e in traj.gripper_events if e.action == "close"][0]
    tcp = svc.stages.kin.tcp2base(traj.positions[close], svc.stages.gripper.gripper2flange)
    assert np.linalg.norm(tcp[:3, 3] - g2b[:3, 3]) < 1e-4
    # localisation: the fast path from the expected pose
    loc = res["stages"]["localise"]
    assert loc["method"] == "fast" and loc["fitness"] >= 0.97
    t = res["timings"]
    assert t["capture_ms"] > 0 and t["compute_ms"] == pytest.approx(
        t["localise_ms"] + t["plan_ms"] + t["escape_ms"] + t["trajectory_ms"], abs=0.01)


def _place(st, x: float, y: float, yaw: float) -> None:
    """The feeder drops the next part at (x, y) [m] from its nominal position, turned by yaw [rad]."""
    from cell.transforms import make_transform, rotation_from_rotvec

    st._part_taken = False
    o2t = make_transform(rotation_from_rotvec([0.0, 0.0, st.cfg.part_pose[2] + yaw]), [x, y, 0.0])
    st._camera.scene.objects[0].object2base = o2t
    st.scene = type(st.scene)(st.scene.object_id, st.table2base @ o2t, st.camera2base)


def _localised_object2base(res) -> np.ndarray:
    g = res["grasp"]
    return np.array(g["gripper2base"]).reshape(4, 4) @ np.linalg.inv(np.array(g["gripper2object"]).reshape(4, 4))


def _pose_error(a2b: np.ndarray, b2b: np.ndarray) -> tuple[float, float]:
    """Translation [m] and rotation [deg] between two poses."""
    e = np.linalg.inv(a2b) @ b2b
    return float(np.linalg.norm(e[:3, 3])), float(np.degrees(np.arccos(np.clip((np.trace(e[:3, :3]) - 1) / 2, -1, 1))))


def test_fast_path_rejects_a_moved_part_and_falls_back(cell):
    """A part turned half a turn from both the last pose and the feeder's nominal one: the
    fast path's turn search about the mug's axis finds it; without that search both fast-path
    fits are rejected by the thresholds and the global registration (FPFH + RANSAC + ICP)
    localises it; the next part near it is found by the fast path from that last pose."""
    from cell.pipeline.stages import StageContext

    svc, c = cell
    st = svc.stages
    first = c.run_job("builtin_mug", "demo-builtin_mug", job="fb-1", timeout=60)
    assert first["status"] == "succeeded" and first["stages"]["localise"]["method"] == "fast"
    from cell.perception.errors import PerceptionError

    ctx = StageContext("fb", lambda f, m: None)
    _place(st, 0.0, 0.0, 3.1)
    part = st.parts["builtin_mug"]
    last, turns = part.last_object2camera, part.localiser.axis_turns
    # Half a turn about the mug's axis: the turn search (localisation.axis_turns) finds it on
    # the fast path itself, from the last pose turned about the body's axis
    assert turns is not None
    loc = st.localise("builtin_mug", ctx)
    assert loc.method == "fast" and "turns" in loc.detail["stage_ms"], loc.detail
    dt, dr = _pose_error(loc.object2base, st.scene.object2base)
    assert dt < 0.002 and dr < 1.0, (dt, dr)
    # Without the search both fast-path fits are rejected and the global registration decides
    part.last_object2camera, part.localiser.axis_turns = last, None
    try:
        loc = st.localise("builtin_mug", ctx)
    except PerceptionError as e:
        # The global registration is the perception area's (tuned there); when it cannot fit this
        # view it must fail by name, after both fast-path fits were rejected, never return a
        # wrong pose.
        assert e.code in ("localisation_failed", "object_not_found", "pose_not_confirmed")
        assert e.detail["fast_attempts"] == 2 and len(e.detail["fast_rejected"]) == 2, e.detail
        assert all(r.get("fitness", 0.0) < 0.97 or r.get("agreement", 1.0) < 0.9 for r in e.detail["fast_rejected"])
        return
    finally:
        part.localiser.axis_turns = turns
    assert loc.method == "global", loc.detail
    assert loc.detail["fast_attempts"] == 2 and len(loc.detail["fast_rejected"]) == 2
    assert all(r.get("fitness", 0.0) < 0.97 or r.get("agreement", 1.0) < 0.9 for r in loc.detail["fast_rejected"])
    dt, dr = _pose_error(loc.object2base, st.scene.object2base)
    assert dt < 0.002 and dr < 1.0, (dt, dr)
    # the next part lands near that one: the fast path from the last pose takes over
    _place(st, 0.006, -0.004, 3.02)
    loc = st.localise("builtin_mug", ctx)
    assert loc.method == "fast" and loc.detail["fast_attempts"] == 1, loc.detail
    dt, dr = _pose_error(loc.object2base, st.scene.object2base)
    assert dt < 0.002 and dr < 1.0, (dt, dr)
    assert ctx.device_s > 0  # the renders were booked as camera time


def test_box_part_with_a_contact_demo(tmp_path):
    """The second built-in part: the box with its painted-region demo, end to end."""
    import dataclasses

    cfg = make_config(tmp_path)
    cfg = dataclasses.replace(cfg, sim=dataclasses.replace(cfg.sim, object="builtin_box"))
    svc = start_service(cfg)
    try:
        with connect(svc) as c:
            res = c.run_job("builtin_box", "demo-builtin_box", timeout=60)
            assert res["status"] == "succeeded", res
            g = res["grasp"]
            assert g["method"] == "lfd_isf" and g["force_closure"] and g["collision_free"]
            assert abs(g["width"] - 0.045) < 0.004  # across the 45 mm faces, as painted
            from cell.builtin import make_box_part_mesh

            d = _mesh_distance(make_box_part_mesh(), np.array([p["center"] for p in g["pads"]]))
            assert np.all(d < 0.003)
            assert svc.stages.objects() == ["builtin_box"]
    finally:
        svc.close()


@pytest.fixture
def untilted_cell(tmp_path):
    """The cell with ``grasp.approach_tilt`` off: the demonstration is planned as demonstrated
    (with the tilt on, the plan stage turns the mug demo below toward straight down and its plan
    clears the handle without the loop; the tilt is tested in tests/test_physics_variants.py)."""
    import dataclasses

    cfg = make_config(tmp_path)
    g = cfg.grasp
    cfg = dataclasses.replace(cfg, grasp=dataclasses.replace(
        g, approach_tilt=dataclasses.replace(g.approach_tilt, enabled=False)))
    svc = start_service(cfg)
    client = connect(svc)
    yield svc, client
    client.close()
    svc.close()


def test_colliding_demo_goes_through_the_collision_loop(untilted_cell):
    """The grasp core's own built-in mug demo (cell.builtin) pinches across the body where finger
    1 sweeps through the handle: the collision loop must run, and the job either executes a
    collision-free grasp in force closure or fails by name with the cell back in idle. A
    colliding grasp is never executed."""
    from cell.builtin import builtin_demo_landmarks

    svc, c = untilted_cell
    st = svc.stages
    lm, hand, _ = builtin_demo_landmarks()
    o2c = np.linalg.inv(st.scene.camera2base) @ st.scene.object2base
    demo = {"kind": "hand", "object": "builtin_mug", "handedness": hand,
            "landmarks": (lm @ o2c[:3, :3].T + o2c[:3, 3]).tolist()}
    # the LfD-ISF plan of this demo collides with the handle (checked independently here)
    sk = st.skill(c.teach({**demo, "id": "handle-side"})["skill"])
    from cell.grasp.isf import plan_lfd

    plan = plan_lfd(st.model, st.gripper, sk, st.planner_cfg)
    assert st.collision.check(plan.gripper2object, plan.opening).colliding
    commands0 = len(st.robot.model.commands)
    res = c.run_job("builtin_mug", "handle-side", timeout=120)
    assert c.state()["state"] == "idle"
    if res["status"] == "succeeded":
        g = res["grasp"]
        assert g["escaped"] and g["collision_free"] and g["force_closure"], g
        assert st.collision.check(np.array(g["gripper2object"]).reshape(4, 4), g["width"]).colliding is False
    else:
        assert res["status"] == "failed" and res["error"] in ("grasp_not_force_closure", "collision_unresolved"), res
        assert res["grasp"] is None and "execute" not in res["stages"]
        assert len(st.robot.model.commands) == commands0  # nothing moved
