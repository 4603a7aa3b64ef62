"""The part localiser's flip search (``localisation.flip_search``): ICP from a guess (the fast
path's, or the global registration's pose it confirms) can settle in a near-twin of the part's
pose, a few mm off the surface in places, with a fitness just below the fast path's acceptance;
one of the template's flipped twins of that fit then fits. Traced on ``cell bench pick
--perception`` (tune seed 7, ``010_potted_meat_can``): the global pose (fitness 0.933) refined to
0.949 by the fast path and refused as ``pose_not_confirmed`` although two of its flips refine
to 0.998, 0.1 mm from the truth.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from cell.config import CELL_YAML
from cell.configs import load_all
from cell.model.object import load_object
from cell.perception.part_localiser import PartLocaliser
from cell.transforms import make_transform, rotation_from_rotvec
from drivers.camera.sim import SimCamera, SimObject, SimScene

NAME = "010_potted_meat_can"


@pytest.fixture(scope="module")
def scene(shared_data):
    import trimesh

    path = shared_data / "objects" / "ycb" / f"{NAME}.ply"
    if not path.is_file():
        pytest.skip(f"{path} not present")
    configs = load_all(CELL_YAML)
    mesh = trimesh.load(path, force="mesh")
    model = load_object(path, configs.planner.object_sampling, name=NAME)
    cam_cfg = configs.camera
    # standing on the table at a yaw of 27 deg (the traced placement, rounded)
    object2base = make_transform(rotation_from_rotvec([0.0, 0.0, 0.476]),
                                 [-0.017, -0.099, -float(mesh.bounds[0][2])])
    cam = SimCamera(cam_cfg.sim, cam_cfg.camera2base_matrix, SimScene([SimObject(mesh, object2base)]))
    frame = cam.render(cam.scene, np.random.default_rng(3)).frame
    truth = cam.object2camera(cam.scene.objects[0])
    base2camera = np.linalg.inv(cam_cfg.camera2base_matrix)
    n = base2camera[:3, 2]
    table = (n, -float(n @ base2camera[:3, 3]))
    return configs, model, frame, truth, table


def _localiser(configs, model, flips: bool) -> PartLocaliser:
    lc = configs.localisation
    lc = dataclasses.replace(lc, flip_search=dataclasses.replace(lc.flip_search, enabled=flips))
    return PartLocaliser(model, configs.cell.localise, lc, configs.clutter_localisation)


def _adds_mm(model, a: np.ndarray, b: np.ndarray) -> float:
    from scipy.spatial import cKDTree

    p = np.asarray(model.points)
    pa, pb = p @ a[:3, :3].T + a[:3, 3], p @ b[:3, :3].T + b[:3, 3]
    return 1000.0 * float(cKDTree(pa).query(pb)[0].mean())


def _near_twin_guesses(loc, frame, truth, table) -> list[np.ndarray]:
    """The truth's flipped twins from which the fast path settles in a rejected fit on the body."""
    out = []
    for f in loc.template.flips:
        g = truth @ f
        res = loc.refine(frame, g, table)
        if not loc._accept(res, frame) and res.fitness >= loc.loc_cfg.flip_search.min_fitness:
            out.append(g)
    return out


def test_near_twin_fit_is_replaced_by_a_flip_that_passes(scene):
    configs, model, frame, truth, table = scene
    off = _localiser(configs, model, flips=False)
    guesses = _near_twin_guesses(off, frame, truth, table)
    assert guesses, "no flipped guess settles in a rejected near-twin: the scene does not exercise the search"
    on = _localiser(configs, model, flips=True)
    for g in guesses:
        res = on.localise(frame, [g], table)
        # without the search this guess's fit is refused (_near_twin_guesses) and the global
        # fallback decides; with it the fast path returns a flip of that fit, on the part
        assert res.method == "fast"
        assert "flips" in res.stage_ms
        assert _adds_mm(model, truth, res.object2camera) < 1.5


def test_right_fit_pays_no_flip_search(scene):
    configs, model, frame, truth, table = scene
    on = _localiser(configs, model, flips=True)
    res = on.localise(frame, [truth], table)
    assert res.method == "fast" and "flips" not in res.stage_ms
    assert _adds_mm(model, truth, res.object2camera) < 1.0
