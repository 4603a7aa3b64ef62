"""The part localiser's turn search about a near-revolute axis (``localisation.axis_turns``):
a mug's body fits any turn about its axis, so ICP from a guess turned away from the truth stays
there with a high fitness and the handle is planned where it is not. After a fit that is not
convincing the localiser scores the pose turned about the axis the model has (fitted once per
part and cached on disk, :func:`cell.perception.symmetry.near_revolute_axis`) without moving it,
re-fits the best few turns and keeps the best fitness x agreement; a convincing fit pays nothing.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from cell.builtin import MUG, make_box_part_mesh, make_mug_mesh
from cell.config import CELL_YAML
from cell.errors import CellError
from cell.configs import load_all
from cell.model.object import ObjectModel
from cell.perception.part_localiser import PartLocaliser
from cell.transforms import make_transform, rotation_from_rotvec
from drivers.camera.sim import SimCamera, SimObject, SimScene


@pytest.fixture(scope="module")
def mug():
    configs = load_all(CELL_YAML)
    model = ObjectModel.from_trimesh(make_mug_mesh(), "builtin_mug", configs.planner.object_sampling,
                                     source="cell.builtin")
    return configs, model


def _localiser(configs, model, enabled: bool, rescue: bool = True) -> PartLocaliser:
    lc = configs.localisation
    lc = dataclasses.replace(lc, axis_turns=dataclasses.replace(lc.axis_turns, enabled=enabled))
    fast = dataclasses.replace(configs.cell.localise, rescue_global=rescue)
    return PartLocaliser(model, fast, lc, configs.clutter_localisation)


def _turn_deg(a: np.ndarray, b: np.ndarray) -> float:
    d = np.linalg.inv(a)[:3, :3] @ b[:3, :3]
    return float(np.degrees(np.arccos(np.clip((np.trace(d) - 1) / 2, -1.0, 1.0))))


def _scenes(configs, model, n: int, seed: int):
    """``n`` rendered frames of the mug upright at random yaw (handle visible or not) with
    ``(frame, truth object2camera, table plane in the camera)``."""
    cam_cfg = configs.camera
    rng = np.random.default_rng(seed)
    base2camera = np.linalg.inv(cam_cfg.camera2base_matrix)
    table_n = base2camera[:3, 2]
    table = (table_n, -float(table_n @ base2camera[:3, 3]))
    out = []
    for _ in range(n):
        yaw = rng.uniform(-np.pi, np.pi)
        object2base = make_transform(rotation_from_rotvec([0.0, 0.0, yaw]), [*rng.uniform(-0.03, 0.03, 2), 0.0])
        cam = SimCamera(cam_cfg.sim, cam_cfg.camera2base_matrix, SimScene([SimObject(model.mesh, object2base)]))
        out.append((cam.render(cam.scene, rng).frame, cam.object2camera(cam.scene.objects[0]), table))
    return out


def _handle_seen(frame, model, truth, min_points: int = 30, tol_m: float = 0.003) -> bool:
    """At least ``min_points`` of the handle's model points (off the body's radius,
    ``cell.builtin.MUG``) are seen by the camera at the true pose (the depth image there)."""
    pts = np.asarray(model.points)
    handle = pts[np.hypot(pts[:, 0], pts[:, 1]) > MUG["radius"] + 0.003]
    p = handle @ truth[:3, :3].T + truth[:3, 3]
    k = frame.intrinsics
    u = np.round(k.fx * p[:, 0] / p[:, 2] + k.cx).astype(int)
    v = np.round(k.fy * p[:, 1] / p[:, 2] + k.cy).astype(int)
    ok = (u >= 0) & (u < k.width) & (v >= 0) & (v < k.height)
    d = frame.depth[v[ok], u[ok]]
    return int((np.abs(d - p[ok, 2]) < tol_m).sum()) >= min_points


def test_mug_has_a_near_revolute_axis_and_a_box_none(mug):
    configs, model = mug
    loc = _localiser(configs, model, True)
    assert loc.axis_turns is not None and len(loc.axis_turns) == len(configs.localisation.axis_turns.turns_deg)
    # the turns are about the mug's own axis (z through the body's centre, cell.builtin)
    for t, deg in zip(loc.axis_turns, configs.localisation.axis_turns.turns_deg):
        axis = rotation_axis = np.array([t[2, 1] - t[1, 2], t[0, 2] - t[2, 0], t[1, 0] - t[0, 1]])
        if np.linalg.norm(axis) > 1e-6:
            assert abs(rotation_axis[2]) / np.linalg.norm(rotation_axis) > 0.99
        assert _turn_deg(np.eye(4), t) == pytest.approx(min(deg, 360 - deg), abs=0.5)
        # the axis passes through the body's centre (x = y = 0): a point on it stays put
        assert np.linalg.norm(t[:2, :3] @ [0.0, 0.0, 0.05] + t[:2, 3] - [0.0, 0.0]) < 0.003
    box = ObjectModel.from_trimesh(make_box_part_mesh(), "builtin_box", configs.planner.object_sampling,
                                   source="cell.builtin")
    assert _localiser(configs, box, True).axis_turns is None


@pytest.mark.parametrize("turn_deg", [120.0, -150.0])
def test_mug_found_with_its_handle_from_a_turned_guess(mug, turn_deg):
    """From a guess turned about the axis (the previous mug's yaw), the handle comes back to
    within 10 deg on every frame where it is seen; without the search the localiser refuses
    some of them (or returns them turned)."""
    configs, model = mug
    # off: neither the search nor the rescue of a rejected global pose (which uses the fast path)
    on, off = _localiser(configs, model, True), _localiser(configs, model, False, rescue=False)
    turn = make_transform(rotation_from_rotvec([0.0, 0.0, np.radians(turn_deg)]), np.zeros(3))
    errs_on, errs_off = [], []
    seen = 0
    for frame, truth, table in _scenes(configs, model, 8, seed=5):
        if not _handle_seen(frame, model, truth):
            continue  # the handle behind the body: every turn that keeps it hidden is as good
        seen += 1
        guess = truth @ turn
        errs_on.append(_turn_deg(truth, on.localise(frame, [guess], table).object2camera))
        try:
            errs_off.append(_turn_deg(truth, off.localise(frame, [guess], table).object2camera))
        except CellError:  # refused (LocalisationFailed, PoseNotConfirmed)
            errs_off.append(None)
    assert seen >= 3
    assert max(errs_on) < 10.0, errs_on
    # without the search the same frames are refused or found turned (the case exists)
    assert any(e is None or e > 30.0 for e in errs_off), errs_off


def test_right_first_fit_skips_the_search_and_a_turned_one_refines_few(mug, monkeypatch):
    """A fit from the true pose passes the gate (fitness and agreement above
    ``search_below_*``): no turn is scored or re-fitted. From a half-turned guess with the handle
    seen, the turns are screened unmoved and at most ``refine_best`` of them get an ICP."""
    configs, model = mug
    loc = _localiser(configs, model, True)
    at = configs.localisation.axis_turns
    calls = []
    real = loc.refine
    monkeypatch.setattr(loc, "refine", lambda *a, **k: calls.append(1) or real(*a, **k))
    n_seen = 0
    for frame, truth, table in _scenes(configs, model, 6, seed=8):
        if not _handle_seen(frame, model, truth):
            continue
        n_seen += 1
        right = loc.localise(frame, [truth], table)
        assert "turns" not in right.stage_ms and right.method == "fast", right.stage_ms
        assert right.fitness >= at.search_below_fitness and right.agreement >= at.search_below_agreement
        calls.clear()
        turned = loc.localise(frame, [truth @ make_transform(rotation_from_rotvec([0.0, 0.0, np.pi]), np.zeros(3))], table)
        assert "turns" in turned.stage_ms
        assert 1 <= len(calls) <= at.refine_best, len(calls)
        assert _turn_deg(truth, turned.object2camera) < 10.0
    assert n_seen >= 2


def test_axis_fit_is_cached_on_disk_per_model(mug, tmp_path, monkeypatch):
    """The axis fit (seconds of CPU) is written once per model under ``cache_dir`` and read back
    by a fresh process (here: the in-memory cache emptied, the fit itself made to fail): the same
    turns. Another model gets its own file."""
    from cell.perception import symmetry

    configs, model = mug
    at = configs.localisation.axis_turns
    args = (at.turns_deg, at.fit_turns_deg, at.inlier_m, at.min_share, at.max_share, at.samples, at.fit_iterations,
            at.refine_starts)
    monkeypatch.setattr(symmetry, "_EXCESS_CACHE", {})
    first = symmetry.near_revolute_axis(model, *args, cache_dir=tmp_path)
    files = sorted(tmp_path.glob("*.npz"))
    assert first is not None and len(files) == 1
    monkeypatch.setattr(symmetry, "_EXCESS_CACHE", {})

    def no_fit(*a, **k):
        raise AssertionError("the axis was fitted again")

    monkeypatch.setattr(symmetry, "_fit_revolute_axis", no_fit)
    again = symmetry.near_revolute_axis(model, *args, cache_dir=tmp_path)
    np.testing.assert_array_equal(again, first)
    # a changed parameter is another entry (the fit runs, here: fails)
    with pytest.raises(AssertionError, match="fitted again"):
        symmetry.near_revolute_axis(model, *args[:-1], args[-1] - 1, cache_dir=tmp_path)


def test_rejected_global_pose_is_rescued_by_the_fast_path_and_the_turn_search(mug, monkeypatch):
    """When the global registration's own check rejects its best pose (here: the registration
    stubbed to reject the true pose turned 120 deg about the axis, as on lying YCB mugs), the
    part localiser refines that pose with the fast path and its turn search and returns it when
    it passes the fast path's check (``localise.rescue_global``); with the rescue off the named
    error is raised, without the pose in its detail."""
    from cell.perception import part_localiser as pl
    from cell.perception.errors import LocalisationFailed

    configs, model = mug
    loc = _localiser(configs, model, True)
    turn = make_transform(rotation_from_rotvec([0.0, 0.0, np.radians(120.0)]), np.zeros(3))
    far = make_transform(np.eye(3), [0.0, 0.0, 0.3])  # a guess far off the part: the fast path fails
    done = 0
    for frame, truth, table in _scenes(configs, model, 6, seed=9):
        if not _handle_seen(frame, model, truth):
            continue

        def rejected(*a, _pose=truth @ turn, **k):
            raise LocalisationFailed("stub: best fit rejected", fitness=0.9, rmse_m=0.0015, n_points=500,
                                     agreement=0.8, best_object2camera=_pose.tolist())

        monkeypatch.setattr(pl, "localise", rejected)
        res = loc.localise(frame, [truth @ far], table)
        assert res.method == "global" and res.fast["rescued"], res.fast
        assert _turn_deg(truth, res.object2camera) < 10.0
        off = PartLocaliser(model, dataclasses.replace(configs.cell.localise, rescue_global=False),
                            loc.loc_cfg, configs.clutter_localisation)
        with pytest.raises(LocalisationFailed, match="stub") as e:
            off.localise(frame, [truth @ far], table)
        assert "best_object2camera" not in e.value.detail and e.value.detail["fast_attempts"] == 1
        done += 1
        if done == 2:
            break
    assert done == 2
