"""Clutter localisation, issue 16 session 12: the verification's colour term beside depth — an
outline ring that goes on at the part's depth and in its colour — on synthetic images whose
answers are known."""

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
    return depth, color, rendered, intr


def test_outline_continuing_in_the_parts_colour_is_told_from_a_neighbour_of_another_colour(cfgs):
    """The depth goes on past the outline all round in both cases (continuation > 0.9). When the
    surface beyond it has the part's colour (a pose pasted into a larger face) the colour
    continuation is as high; when it is another colour (a neighbour flush with the part), it is 0."""
    from cell.perception.scene_match import appearance_maps, visible_surface_score

    _, lc = cfgs
    out = {}
    for case, fill in (("same", (200, 40, 40)), ("other", (40, 60, 200))):
        depth, color, rendered, intr = _scene(fill)
        out[case] = visible_surface_score(depth, (0, 0, 1), rendered, lc.verify,
                                          appearance=appearance_maps(_Frame(depth, color, intr)), ac=lc.appearance)
    assert out["same"]["continuation"] > 0.9 and out["other"]["continuation"] > 0.9
    assert out["same"]["colour_continuation"] > 0.9
    assert out["other"]["colour_continuation"] == 0.0
    # the depth does not go on (background far behind): no colour continuation whatever the colour
    depth, color, rendered, intr = _scene((200, 40, 40), ring_depth=0.9)
    far = visible_surface_score(depth, (0, 0, 1), rendered, lc.verify,
                                appearance=appearance_maps(_Frame(depth, color, intr)), ac=lc.appearance)
    assert far["continuation"] == 0.0 and far["colour_continuation"] == 0.0


def test_the_part_colour_is_taken_beside_each_ring_pixel(cfgs):
    """A two-coloured part (a print: left half red, right half blue) inside a surface that goes
    on in red: the ring beside the red half continues in colour, beside the blue half it does not
    (against the part's mean colour both halves would be a mismatch)."""
    from cell.perception.scene_match import appearance_maps, visible_surface_score

    _, lc = cfgs
    depth, color, rendered, intr = _scene((200, 40, 40))
    color[20:40, 40:60] = (40, 60, 200)
    sc = visible_surface_score(depth, (0, 0, 1), rendered, lc.verify,
                               appearance=appearance_maps(_Frame(depth, color, intr)), ac=lc.appearance)
    assert 0.3 < sc["colour_continuation"] < 0.7 and sc["continuation"] > 0.9


def test_a_lighting_change_is_not_a_colour_change(cfgs):
    """Chroma, not RGB: the surface beyond the outline in the part's colour at half the brightness
    (another face of the same object, turned from the light) still continues in colour."""
    from cell.perception.scene_match import appearance_maps, visible_surface_score

    _, lc = cfgs
    depth, color, rendered, intr = _scene((100, 20, 20))
    sc = visible_surface_score(depth, (0, 0, 1), rendered, lc.verify,
                               appearance=appearance_maps(_Frame(depth, color, intr)), ac=lc.appearance)
    assert sc["colour_continuation"] > 0.9


def test_without_colour_the_term_is_zero(cfgs):
    from cell.perception.scene_match import visible_surface_score

    depth, _, rendered, _ = _scene((200, 40, 40))
    sc = visible_surface_score(depth, (0, 0, 1), rendered, cfgs[1].verify)
    assert sc["continuation"] > 0.9 and sc["colour_continuation"] == 0.0


def test_the_colour_term_lowers_the_confidence(cfgs):
    """The calibrated weight of the colour term is negative: the same render, its outline going
    on in the part's colour, is less likely the part than with a neighbour of another colour there."""
    from cell.perception.scene_match import _confidence

    dc = cfgs[1].decision
    sc = {"fit": 300, "violate": 5, "occluded": 20, "unknown": 10, "continuation": 0.2, "visible_fraction": 0.8}
    assert _confidence(dict(sc, colour_continuation=0.2), dc, 0.95) < _confidence(dict(sc, colour_continuation=0.0), dc, 0.95)


def test_the_confidence_weights_must_match_the_features(cfgs):
    """A weight vector of the wrong length is a configuration error, not a silent dot product."""
    from cell.perception.scene_match import N_CONFIDENCE_FEATURES, ClutterLocalisationConfig

    lc = cfgs[1]
    assert len(lc.decision.confidence_weights) == N_CONFIDENCE_FEATURES
    short = dataclasses.replace(lc.decision, confidence_weights=tuple(lc.decision.confidence_weights[:-1]))
    with pytest.raises(ValueError, match="confidence_weights"):
        ClutterLocalisationConfig(lc.features, lc.candidates, lc.verify, lc.appearance, lc.refine, short)


def test_the_colour_calibration_fits_beside_fixed_weights():
    """`--calibrate-colour`'s fit: with the rest of the logit given as a fixed offset, the bias
    and the new term's weight of a known logistic are recovered from its samples (and without the
    offset they come out different: the offset is used)."""
    from cell.bench.clutter import fit_logistic

    rng = np.random.default_rng(3)
    n = 20000
    base, colour = rng.normal(size=n), rng.uniform(0, 0.3, n)
    offset = 2.0 * base
    p = 1 / (1 + np.exp(-(offset - 1.0 - 7.0 * colour)))
    y = (rng.uniform(size=n) < p).astype(float)
    x = np.column_stack([np.ones(n), colour])
    w = fit_logistic(x, y, l2=1e-6, offset=offset)
    assert w == pytest.approx([-1.0, -7.0], abs=0.6)
    w_no = fit_logistic(x, y, l2=1e-6)
    assert abs(w_no[1] - (-7.0)) > abs(w[1] - (-7.0))


def test_the_logistic_fit_does_not_run_away_on_few_separable_samples():
    """Twelve samples that a threshold separates (one seed's worth): the halved Newton steps keep
    the weights finite and the fit still orders the samples by their label."""
    from cell.bench.clutter import fit_logistic

    f = np.array([0.0, 0.02, 0.05, 0.1, 0.12, 0.15, 0.3, 0.32, 0.4, 0.45, 0.5, 0.6])
    y = (f < 0.2).astype(float)
    x = np.column_stack([np.ones(len(f)), f])
    w = fit_logistic(x, y, offset=np.full(len(f), 3.0))
    assert np.all(np.isfinite(w)) and np.abs(w).max() < 1e4
    p = 1 / (1 + np.exp(-(3.0 + x @ w)))
    assert p[y == 1].min() > p[y == 0].max()
