"""The service's localise stage in clutter: the simulated cell with distractor parts on the
table next to the mug. The fast path's crop then holds other surfaces, so it is rejected and the
clutter localisation (point-pair votes, render-and-compare, ICP) finds the mug among them; the
job succeeds end to end."""

import numpy as np
import pytest

from service_helpers import connect, make_config, make_ready


@pytest.fixture
def cluttered_cell(tmp_path, shared_data):
    import trimesh

    from cell.builtin import make_box_part_mesh
    from cell.service.app import CellService, build_stages, free_tcp_endpoint
    from cell.transforms import make_transform, rotation_from_rotvec
    from drivers.camera.sim import resting_pose

    import dataclasses

    cfg = make_config(tmp_path)
    # the clutter fallback is opt-in (config/cell.yaml localise.fallback; docs/perception.md)
    cfg = dataclasses.replace(cfg, localise=dataclasses.replace(cfg.localise, fallback="clutter"))
    drill = trimesh.load(shared_data / "objects" / "ycb" / "035_power_drill.ply", force="mesh")
    tless = trimesh.load(shared_data / "objects" / "tless" / "tless_obj_05.ply", force="mesh")
    distractors = [
        (make_box_part_mesh(), make_transform(rotation_from_rotvec([0, 0, 0.4]), [0.0, 0.085, 0.0])),
        (drill, resting_pose(drill, 1.2, (0.02, -0.13))),
        (tless, resting_pose(tless, -0.5, (-0.09, 0.02))),
    ]
    stages = build_stages(cfg, sim=True, distractors=distractors)
    svc = CellService(cfg, stages, free_tcp_endpoint()).start()
    make_ready(svc)  # it boots stopped (issue 12): take control, reset, start
    client = connect(svc)
    yield svc, client
    client.close()
    svc.close()


def test_job_succeeds_with_other_parts_in_view(cluttered_cell):
    from cell.pipeline.stages import StageContext

    svc, c = cluttered_cell
    st = svc.stages
    # the distractors are in the rendered frame: more than the mug stands on the table
    frame = st._grab(None)
    assert len(st._camera.scene.objects) == 4
    res = c.run_job("builtin_mug", "demo-builtin_mug", job="clutter-1", timeout=120)
    assert res["status"] == "succeeded", res
    loc = res["stages"]["localise"]
    assert loc["method"] == "global", loc  # the fast path's crop holds distractor surface
    # the pose the job used is the mug's (within 3 mm / 3 deg of the truth)
    ctx = StageContext("c", lambda f, m: None)
    got = st.localise("builtin_mug", ctx)
    e = np.linalg.inv(got.object2base) @ st.scene.object2base
    assert np.linalg.norm(e[:3, 3]) < 0.003
    assert np.degrees(np.arccos(np.clip((np.trace(e[:3, :3]) - 1) / 2, -1, 1))) < 3.0
    assert frame.depth.shape == (st._camera.cfg.intrinsics.height, st._camera.cfg.intrinsics.width)
