"""Clutter localisation, issue 16 session 12: the verification's appearance terms beside depth —
the observed surface normals against the render's, the outline on a colour edge, and an outline
ring that goes on in the part's colour — on synthetic images whose answers are known."""

import dataclasses

import numpy as np
import pytest

from clutter_helpers import cfgs  # noqa: F401  (a fixture)


class _Intr:
    def __init__(self, w, h, f=600.0):
        self.width, self.height, self.fx, self.fy, self.cx, self.cy = w, h, f, f, w / 2, h / 2


class _Frame:
    def __init__(self, depth, color, intr):
        self.depth, self.color, self.intrinsics = depth, color, intr


def _plane_depth(intr, normal, point):
    """Depth (H, W) [m] of the plane through ``point`` with ``normal`` seen by the pinhole ``intr``."""
    vv, uu = np.mgrid[0:intr.height, 0:intr.width].astype(float)
    rays = np.stack([(uu - intr.cx) / intr.fx, (vv - intr.cy) / intr.fy, np.ones_like(uu)], axis=-1)
    return (np.asarray(normal) @ np.asarray(point)) / (rays @ np.asarray(normal))


def test_observed_normals_are_the_planes_and_not_taken_across_a_jump(cfgs):
    """On a plane tilted 30° about the camera's x axis the normals from the depth image are the
    plane's (within 0.5°); beside a 5 cm depth step, and where the stencil has no depth, none is
    taken."""
    from cell.perception.scene_match import _observed_normals, appearance_maps

    ac = cfgs[1].appearance
    intr = _Intr(120, 100)
    n_true = np.array([0.0, np.sin(np.radians(30)), -np.cos(np.radians(30))])
    depth = _plane_depth(intr, n_true, [0, 0, 0.7]).astype(np.float32)
    depth[:, 90:] += 0.05                 # a step
    depth[70:, :20] = 0.0                 # a hole
    app = appearance_maps(_Frame(depth, np.zeros((100, 120, 3), np.uint8), intr))
    vv, uu = np.array([50, 50, 50, 85]), np.array([40, 60, 90, 10])
    n, ok = _observed_normals(app, vv, uu, ac)
    assert ok.tolist() == [True, True, False, False]
    cos = np.abs(n[ok] @ n_true)
    assert cos.min() > np.cos(np.radians(0.5))


def _scene(fill_colour, part_colour=(200, 40, 40), ring_depth=0.70):
    """A 20 x 40 px flat 'part' render at 0.7 m, the observed surface at the part's depth around it
    (ring_depth) in ``fill_colour``, the part's pixels in ``part_colour``."""
    h, w = 60, 80
    intr = _Intr(w, h)
    rendered = np.zeros((h, w))
    rendered[20:40, 20:60] = 0.70
    depth = np.full((h, w), ring_depth, np.float32)
    depth[20:40, 20:60] = 0.70
    color = np.zeros((h, w, 3), np.uint8)
    color[:] = fill_colour
    color[20:40, 20:60] = part_colour
    normals = np.zeros((h, w, 3), np.float32)
    normals[..., 2] = -1.0                 # the render faces the camera, as the observed plane
    return depth, color, rendered, normals, intr


def test_outline_continuing_in_the_parts_colour_is_told_from_a_neighbour_of_another_colour(cfgs):
    """The depth goes on past the outline all round in both cases (continuation > 0.9). When the
    surface beyond it has the part's colour (a pose pasted into a larger face) the colour
    continuation is as high and the outline lies on no colour edge; when it is another colour (a
    neighbour flush with the part), the colour continuation is 0 and the outline is on an edge."""
    from cell.perception.scene_match import appearance_maps, visible_surface_score

    _, lc = cfgs
    out = {}
    for case, fill in (("same", (200, 40, 40)), ("other", (40, 60, 200))):
        depth, color, rendered, normals, intr = _scene(fill)
        app = appearance_maps(_Frame(depth, color, intr))
        out[case] = visible_surface_score(depth, (0, 0, 1), rendered, lc.verify, appearance=app,
                                          model_normals=normals, ac=lc.appearance)
    assert out["same"]["continuation"] > 0.9 and out["other"]["continuation"] > 0.9
    assert out["same"]["colour_continuation"] > 0.9
    assert out["other"]["colour_continuation"] == 0.0
    assert out["same"]["outline_edge"] == 0.0
    assert out["other"]["outline_edge"] == 1.0
    # the render's normals along the observed plane's: full agreement; turned 60°, |cos| = 0.5
    assert out["same"]["normal_agreement"] == pytest.approx(1.0, abs=1e-3)
    depth, color, rendered, normals, intr = _scene((40, 60, 200))
    normals[..., 1], normals[..., 2] = np.sin(np.radians(60)), -np.cos(np.radians(60))
    turned = visible_surface_score(depth, (0, 0, 1), rendered, lc.verify, appearance=appearance_maps(
        _Frame(depth, color, intr)), model_normals=normals, ac=lc.appearance)
    assert turned["normal_agreement"] == pytest.approx(0.5, abs=1e-3)


def test_a_lighting_change_is_not_a_colour_change(cfgs):
    """Chroma, not RGB: the surface beyond the outline in the part's colour at half the brightness
    (another face of the same object, turned from the light) still continues in colour."""
    from cell.perception.scene_match import appearance_maps, visible_surface_score

    _, lc = cfgs
    depth, color, rendered, normals, intr = _scene((100, 20, 20))
    sc = visible_surface_score(depth, (0, 0, 1), rendered, lc.verify, appearance=appearance_maps(
        _Frame(depth, color, intr)), model_normals=normals, ac=lc.appearance)
    assert sc["colour_continuation"] > 0.9


def test_without_appearance_the_terms_are_neutral(cfgs):
    from cell.perception.scene_match import visible_surface_score

    depth, _, rendered, _, _ = _scene((40, 60, 200))
    sc = visible_surface_score(depth, (0, 0, 1), rendered, cfgs[1].verify)
    assert (sc["normal_agreement"], sc["outline_edge"], sc["colour_continuation"]) == (0.5, 0.5, 0.0)


def test_the_confidence_weights_must_match_the_features(cfgs):
    """A weight vector of the wrong length is a configuration error, not a silent dot product."""
    from cell.perception.scene_match import N_CONFIDENCE_FEATURES, ClutterLocalisationConfig

    lc = cfgs[1]
    assert len(lc.decision.confidence_weights) == N_CONFIDENCE_FEATURES
    short = dataclasses.replace(lc.decision, confidence_weights=tuple(lc.decision.confidence_weights[:7]))
    with pytest.raises(ValueError, match="confidence_weights"):
        ClutterLocalisationConfig(lc.features, lc.candidates, lc.verify, lc.appearance, lc.refine, short)


def test_the_rendered_normals_are_the_models_in_the_camera_frame(cfgs):
    """A box part rendered straight on (its +z face towards the camera, turned 90° about the
    view axis): the ray-cast normals of the face are along the camera's z axis."""
    from clutter_helpers import clutter_part
    from cell.perception.scene_match import render_depth

    lc = cfgs[1]
    tpl = clutter_part("ycb/036_wood_block", lc)
    intr = _Intr(640, 480, 615.0)
    o2c = np.eye(4)
    o2c[:3, :3] = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]
    o2c[:3, 3] = -o2c[:3, :3] @ tpl.centre + [0, 0, 0.7]
    # camera looks along +z; the object's -z face (turned: still -z) faces the camera
    box, depth, normals = render_depth(tpl, o2c, intr, 2000, normals=True)
    hit = depth > 0
    assert hit.sum() > 100
    centre = normals[hit][np.argsort(depth[hit])[: hit.sum() // 4]]   # the nearest quarter: the face
    assert np.median(np.abs(centre[:, 2])) > 0.99
