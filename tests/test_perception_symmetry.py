"""The symmetry scan is kept per part: a second ask gives the same turns, and another part does
not get the first part's answer."""

import numpy as np

from cell.builtin import make_box_part_mesh, make_mug_mesh
from cell.configs import load_all
from cell.config import CELL_YAML
from cell.model.object import ObjectModel
from cell.perception import symmetry


def _model(mesh, name):
    return ObjectModel.from_trimesh(mesh, name, load_all(CELL_YAML).planner.object_sampling)


def test_symmetries_are_kept_per_part_and_not_shared():
    symmetry._EXCESS_CACHE.clear()
    box, mug = _model(make_box_part_mesh(), "box"), _model(make_mug_mesh(), "mug")
    first = symmetry.discrete_symmetries(box)
    assert len(symmetry._EXCESS_CACHE) == 1
    again = symmetry.discrete_symmetries(box)
    assert len(symmetry._EXCESS_CACHE) == 1  # answered from the kept scan
    assert len(first) == len(again) and all(np.array_equal(a, b) for a, b in zip(first, again))
    # a box of three different edge lengths: identity and the half turns about its axes (found
    # again, a hair apart, about its principal axes), no quarter turn
    for axis in np.eye(3):
        half = np.diag(np.where(axis > 0, 1.0, -1.0))
        assert any(np.allclose(s[:3, :3], half, atol=1e-6) for s in first), axis
    assert all(np.isclose(abs(np.trace(s[:3, :3])), 3.0) or np.isclose(np.trace(s[:3, :3]), -1.0, atol=1e-3)
               for s in first)
    mug_syms = symmetry.discrete_symmetries(mug)
    assert len(symmetry._EXCESS_CACHE) == 2
    assert len(mug_syms) == 1  # the handle breaks every turn about the mug's axis
    # the tolerance filters the kept scan: a loose one admits more turns, never fewer
    loose = symmetry.discrete_symmetries(mug, tolerance_m=0.01)
    assert len(loose) > len(mug_syms) and len(symmetry._EXCESS_CACHE) == 2



def test_refined_equivalents_find_the_turn_off_the_scanned_axes(monkeypatch):
    """Session 16: a scanned turn within equivalent_refine_start_m of a near-symmetry is refined
    by ICP onto the model and kept when it then passes as an equivalent. The scan is replaced by
    one turn 5° off the bar's end-over-end half turn (as the scan misses the YCB wood block's by
    an axis a little off the scanned ones): the scanned list rejects it, the refined one keeps
    the half turn it converges to, and with 0 iterations the list is the scanned one."""
    import trimesh
    from scipy.spatial.transform import Rotation

    bar = _model(trimesh.creation.box(extents=[0.06, 0.08, 0.16]), "bar")
    off = np.eye(4)
    off[:3, :3] = (Rotation.from_euler("y", 5, degrees=True) * Rotation.from_euler("x", 180, degrees=True)).as_matrix()
    pts = np.asarray(bar.points)
    excess = float(bar.kdtree.query(pts @ off[:3, :3].T)[0].mean()) - float(bar.kdtree.query(pts)[0].mean())
    monkeypatch.setattr(symmetry, "_rotation_excess", lambda model, samples, seed: [(off, excess)])
    args = (0.002, 0.010, 0.98)
    assert 0.002 <= excess < 0.005  # the turn as scanned is no equivalent, but within the refinement's start
    scanned = symmetry.equivalent_turns(bar, *args)
    assert len(scanned) == 1  # the identity alone
    assert len(symmetry.refined_equivalent_turns(bar, *args, 0.005, 0, 0.018)) == 1
    refined = symmetry.refined_equivalent_turns(bar, *args, 0.005, 20, 0.018)
    assert len(refined) == 2 and np.array_equal(refined[0], scanned[0])
    # the exact half turn about x, found from 5° off
    assert np.allclose(refined[1][:3, :3], np.diag([1.0, -1.0, -1.0]), atol=5e-3)  # within 0.3°
    assert np.linalg.norm(refined[1][:3, 3]) < 1e-3
    # a turn only 4 mm from the model is not refined (outside the start tolerance)
    monkeypatch.setattr(symmetry, "_rotation_excess", lambda model, samples, seed: [(off, 0.006)])
    assert len(symmetry.refined_equivalent_turns(bar, *args, 0.005, 20, 0.018)) == 1
