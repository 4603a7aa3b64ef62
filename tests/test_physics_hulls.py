"""CoACD settings per part family (issue 13): the T-LESS override applies by name prefix, other
parts keep the base settings and their cached pieces."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from cell.config import CELL_YAML
from cell.configs import load_all


def test_family_override_applies_by_prefix_and_keeps_other_keys():
    import trimesh

    from cell.physics.config import DecompositionOverride
    from cell.physics.hulls import _key

    base = load_all(CELL_YAML).physics.decomposition
    cfg = dataclasses.replace(base, overrides={"tless_": DecompositionOverride(0.3, 500, 0),
                                               "tless_obj_1": DecompositionOverride(0.25, 700, 1)})
    t = cfg.for_part("tless_obj_02")
    assert (t.threshold, t.max_faces) == (0.3, 500) and t.overrides == {}
    longest = cfg.for_part("tless_obj_13")
    assert (longest.threshold, longest.max_faces) == (0.25, 700)
    y = cfg.for_part("025_mug")
    assert (y.threshold, y.max_faces) == (base.threshold, base.max_faces)
    mesh = trimesh.creation.box((0.1, 0.05, 0.02))
    # the override table is not part of the cache key: a part it does not touch keeps its pieces
    assert _key(mesh, y) == _key(mesh, base) == _key(mesh, cfg)
    assert _key(mesh, t) != _key(mesh, base)


def _u_channel():
    """A U-shaped channel, 80 mm wide (x), 60 mm long (y), 40 mm high (z), 10 mm walls and floor:
    its convex hull fills the 60 mm x 30 mm slot, whose floor lies 30 mm below the hull's top."""
    import trimesh

    prof = np.array([(-0.04, 0.0), (0.04, 0.0), (0.04, 0.04), (0.03, 0.04), (0.03, 0.01), (-0.03, 0.01),
                     (-0.03, 0.04), (-0.04, 0.04)])
    n = len(prof)
    v = np.array([(x, y, z) for y in (-0.03, 0.03) for x, z in prof])
    cap = [(0, 1, 4), (0, 4, 5), (1, 2, 3), (1, 3, 4), (0, 5, 6), (0, 6, 7)]
    f = [c[::-1] for c in cap] + [(a + n, b + n, c + n) for a, b, c in cap]
    for i in range(n):
        j = (i + 1) % n
        f += [(i, j, j + n), (i, j + n, i + n)]
    u = trimesh.Trimesh(v, np.array(f), process=True)
    trimesh.repair.fix_normals(u)
    return u


def test_outward_deviation_measures_how_far_the_pieces_reach_outside_the_part():
    import trimesh

    from cell.physics.hulls import outward_deviation

    box = trimesh.creation.box((0.08, 0.06, 0.04))
    assert outward_deviation(box, [(box.vertices, box.faces)], 0.99, 5000) < 1e-4
    u = _u_channel()
    assert u.is_watertight
    hull = u.convex_hull
    # the hull's top face spans the slot: its points there lie up to 30 mm above the slot floor
    dev = outward_deviation(u, [(hull.vertices, hull.faces)], 0.99, 5000)
    assert 0.015 < dev <= 0.0301
    assert np.isnan(outward_deviation(trimesh.Trimesh(box.vertices, box.faces[:-1], process=False),
                                      [(box.vertices, box.faces)], 0.99, 1000))


def test_decompose_refines_until_the_pieces_are_within_max_outward():
    from cell.physics.hulls import decompose

    u = _u_channel()
    base = load_all(CELL_YAML).physics.decomposition
    # coarse start: CoACD at 1.0 keeps the U as (nearly) its hull; no refinement allowed -> fat
    coarse = dataclasses.replace(base, cache_dir="", threshold=1.0, convex_ratio=0.0, max_refinements=0)
    fat = decompose(u, coarse)
    assert fat.outward_m > base.max_outward_m and fat.threshold == 1.0
    fine = decompose(u, dataclasses.replace(coarse, max_refinements=6))
    assert fine.outward_m <= base.max_outward_m
    assert fine.threshold < 1.0 and len(fine.hulls) >= 2
    # the slot is open again: the pieces' volume is close to the U's, not to its hull's
    assert fine.volume < 1.15 * u.volume < u.convex_hull.volume


def test_the_outward_deviation_is_cached_beside_the_pieces(tmp_path):
    """A second start-up reads the measured deviation back instead of re-measuring it; the value
    is the one measured, and a different sampling is measured anew."""
    from cell.physics import hulls

    u = _u_channel()
    base = load_all(CELL_YAML).physics.decomposition
    cfg = dataclasses.replace(base, cache_dir=str(tmp_path), threshold=1.0, convex_ratio=0.0, max_refinements=0)
    first = hulls.decompose(u, cfg)
    stored = sorted(p.name for p in tmp_path.glob("*.outward-*.json"))
    assert len(stored) == 1 and not list(tmp_path.glob("*.tmp*"))
    calls = []
    real = hulls.outward_deviation
    try:
        hulls.outward_deviation = lambda *a: calls.append(a) or real(*a)
        again = hulls.decompose(u, cfg)
        assert calls == [] and again.outward_m == first.outward_m
        other = hulls.decompose(u, dataclasses.replace(cfg, outward_samples=cfg.outward_samples // 2))
        assert len(calls) == 1 and abs(other.outward_m - first.outward_m) < 0.003
    finally:
        hulls.outward_deviation = real


def _ring_sectors(r_in: float, r_out: float, height: float, n: int):
    """A ring about z (bore radius ``r_in``) as ``n`` convex sector pieces whose inner faces are
    chords (as CoACD cuts a ring), and the ring's own mesh."""
    import trimesh

    pieces = []
    for k in range(n):
        th = np.linspace(2 * np.pi * k / n, 2 * np.pi * (k + 1) / n, 6)
        pts = [(r * np.cos(t), r * np.sin(t), z) for r in (r_in, r_out) for t in th for z in (0.0, height)]
        h = trimesh.Trimesh(np.array(pts)).convex_hull
        pieces.append((np.asarray(h.vertices), np.asarray(h.faces)))
    ring = trimesh.creation.annulus(r_min=r_in, r_max=r_out, height=height, sections=128)
    ring.apply_translation([0.0, 0.0, height / 2])
    return pieces, ring


def _radius_in_span(pieces, lo: float, hi: float) -> float:
    import trimesh

    pts = np.concatenate([trimesh.sample.sample_surface(trimesh.Trimesh(v, f, process=False), 4000, seed=1)[0]
                          for v, f in pieces])
    m = (pts[:, 2] > lo) & (pts[:, 2] < hi)
    return float(np.hypot(pts[m, 0], pts[m, 1]).min())


def _in_convex(piece, pts: np.ndarray, tol: float) -> np.ndarray:
    """Which of ``pts`` lie inside the convex ``piece`` (vertices, faces) or within ``tol`` of it."""
    import trimesh

    t = trimesh.Trimesh(*piece, process=False)
    n = t.face_normals
    d = np.einsum("ij,ij->i", n, t.vertices[t.faces[:, 0]])
    return (pts @ n.T - d <= tol).all(axis=1)


def test_carved_bore_is_the_mesh_bore_within_the_sag_and_nothing_of_the_part_is_cut():
    """Five sector pieces narrow a 27 mm bore to 2 x 10.9 mm (their chords, as CoACD cut
    itodd_obj_27's); carved over the hole's span, the model's bore is the mesh's within the sag,
    the carved pieces lie inside the original ones, and the ring's material is all still covered."""
    import trimesh

    from cell.physics.hulls import Bore, bore_radius, carve_bores

    r_in, r_out, hgt = 0.0135, 0.0275, 0.019
    pieces, ring = _ring_sectors(r_in, r_out, hgt, 5)
    assert _radius_in_span(pieces, 0.001, hgt - 0.001) < r_in - 0.0025  # the chords: 2.6 mm in
    bore = Bore(np.array([0.0, 0.0, 1.0]), np.array([0.0, 0.0, hgt]), hgt)
    r = bore_radius(ring, bore, 20000)
    assert abs(r - r_in) < 2e-4  # the annulus' polygon: within its own sag of 13.5 mm
    sag = 2e-4
    carved = carve_bores(pieces, [r - 5e-5], [bore], sag, 8, 1e-10)
    got = _radius_in_span(carved, 0.0005, hgt - 0.0005)
    assert r - 5e-5 - sag - 1e-5 <= got <= r + 1e-4
    # nothing outside the original pieces: every carved vertex lies in one of them
    for v, _ in carved:
        assert np.any([_in_convex(o, v, 1e-7) for o in pieces], axis=0).all()
    # the ring's material the pieces covered is still covered: its surface points inside an
    # original piece (the sectors' outer faces are chords too) lie in (or on) a carved piece
    pts, _ = trimesh.sample.sample_surface(ring, 3000, seed=2)
    pts = pts[np.any([_in_convex(o, pts, 0.0) for o in pieces], axis=0)]
    assert len(pts) > 1000
    assert np.any([_in_convex(h, pts, 1e-6) for h in carved], axis=0).all()
    # the pieces that reach into no bore are kept as they were
    same = carve_bores(pieces, [0.5 * r], [bore], sag, 8, 1e-10)
    assert len(same) == len(pieces) and all(np.allclose(np.sort(a[0], axis=0), np.sort(b[0], axis=0))
                                            for a, b in zip(same, pieces))


def _sector_pieces(r0: float, r1: float, z0: float, z1: float, k: int) -> list:
    """``k`` convex sector pieces (vertices, faces) of the ring r0..r1 [m] between z0 and z1 [m],
    each the hull of its arc's corners (its inner face a chord, as CoACD cuts a ring)."""
    import trimesh

    out = []
    for j in range(k):
        th = np.linspace(2 * np.pi * j / k, 2 * np.pi * (j + 1) / k, 4)
        pts = [(r * np.cos(t), r * np.sin(t), z) for r in (r0, r1) for t in th for z in (z0, z1)]
        h = trimesh.Trimesh(np.array(pts)).convex_hull
        out.append((np.asarray(h.vertices), np.asarray(h.faces)))
    return out


def _stacked_ring(r_in: float, r_out: float, layers, groove: float, n: int):
    """A ring about z (bore radius ``r_in``) cut into ``n`` sector pieces per layer (inner faces
    chords, as CoACD cuts a ring) in the stacked ``layers`` ((z0, z1) each), and its mesh; with
    ``groove`` > 0 the wall between the first two layers is a groove ``groove`` deep (its pieces
    in 48 sectors: they do not reach the bore)."""
    import trimesh

    def sectors(r0, z0, z1, k):
        return _sector_pieces(r0, r_out, z0, z1, k)

    pieces = [p for z0, z1 in layers for p in sectors(r_in, z0, z1, n)]
    (a0, a1), (b0, b1) = layers[0], layers[1]
    prof = [(r_in, a0), (r_out, a0), (r_out, layers[-1][1]), (r_in, layers[-1][1])]
    if groove > 0:
        pieces += sectors(r_in + groove, a1, b0, 48)
        prof += [(r_in, b0), (r_in + groove, b0), (r_in + groove, a1), (r_in, a1)]
    mesh = trimesh.creation.revolve(np.array(prof + [prof[0]]), sections=256)
    return pieces, mesh


def _wall_pieces(pieces, n: int, chord: float):
    """Per bore sector (n about +z, as carve_bores lays them: edges at 2 pi k / n from +y toward
    -x): how many pieces have a face on its chord plane (the bore wall the pads meet there)."""
    mid = 2 * np.pi * (np.arange(n) + 0.5) / n
    m = np.c_[-np.sin(mid), np.cos(mid), np.zeros(n)]
    return [sum(1 for v, _ in pieces if (np.abs(v @ mk - chord) < 1e-7).sum() >= 3
                and (v @ mk >= chord - 1e-7).all()) for mk in m]


@pytest.fixture(scope="module")
def stacked():
    """Three stacked layers of five sector pieces around a 27 mm bore, carved plain and with the
    wall slabs merged (2 mm slabs, reaching at most 0.05 mm farther outside the mesh than theirs)."""
    from cell.physics.hulls import Bore, bore_radius, carve_bores, signed_distance

    r_in, r_out, sag, slab, tol = 0.0135, 0.0275, 2e-4, 0.002, 5e-5
    full, mesh = _stacked_ring(r_in, r_out, [(0.0, 0.012), (0.012, 0.022), (0.022, 0.03)], 0.0, 5)
    bore = Bore(np.array([0.0, 0.0, 1.0]), np.array([0.0, 0.0, 0.03]), 0.03)
    r = bore_radius(mesh, bore, 20000) - 5e-5
    n = max(8, int(np.ceil(np.pi / np.arccos(1.0 - sag / r))))
    sdf = signed_distance(mesh)
    plain = carve_bores(full, [r], [bore], sag, 8, 1e-10)
    merged = carve_bores(full, [r], [bore], sag, 8, 1e-10, slab, tol, sdf)
    return full, mesh, bore, r, n, r * np.cos(np.pi / n), sag, slab, tol, sdf, plain, merged


def test_stacked_bore_sectors_merge_into_one_wall_piece_per_sector_but_not_across_a_groove(stacked):
    """Three stacked layers of five sector pieces around a 27 mm bore (the stacked CoACD pieces
    of abc_obj_03's 30 mm bore): carved, the wall of every sector is one piece per layer; with
    the wall slabs merged (bore_carve.merge_slab_m) one piece per sector, the part the same
    material (nothing farther outside the mesh than the plain carve's chords, the mesh's material
    all still covered) and the bore still within the sag. With a 1 mm groove between the first two
    layers the merge does not bridge it: the groove stays empty in the model."""
    import trimesh

    from cell.physics.hulls import Bore, bore_radius, carve_bores, signed_distance

    full, mesh, bore, r, n, chord, sag, slab, tol, sdf, plain, merged = stacked
    assert min(_wall_pieces(plain, n, chord)) >= 3  # a piece per layer at least
    assert _wall_pieces(merged, n, chord) == [1] * n
    got = _radius_in_span(merged, 0.0005, 0.0295)
    assert r - sag - 1e-5 <= got <= r + 1e-4
    # the same part: no piece farther outside the mesh than the plain carve's (the chords, within
    # the sag and the radius margin of the bore) plus the bound, the mesh's material covered
    def reach(ps):
        out = []
        for v, f in ps:
            pts, _ = trimesh.sample.sample_surface(trimesh.Trimesh(v, f, process=False), 500, seed=3)
            out.append(sdf(np.vstack([v, pts])).max())
        return max(out)
    assert reach(merged) <= reach(plain) + tol + 1e-6 and reach(plain) <= sag + 5e-5 + 1e-5
    pts, _ = trimesh.sample.sample_surface(mesh, 3000, seed=2)
    pts = pts[np.any([_in_convex(o, pts, 0.0) for o in full], axis=0)]  # the pieces' own part of it
    assert len(pts) > 1000
    assert np.any([_in_convex(h, pts, 1e-6) for h in merged], axis=0).all()
    vol = lambda ps: sum(trimesh.Trimesh(v, f, process=False).volume for v, f in ps)
    assert abs(vol(merged) - vol(plain)) < 0.01 * vol(plain)

    # a 1 mm groove between the first two layers (12-14 mm up): never bridged
    grooved, gmesh = _stacked_ring(0.0135, 0.0275, [(0.0, 0.012), (0.014, 0.022), (0.022, 0.03)], 0.001, 5)
    rg = bore_radius(gmesh, bore, 20000) - 5e-5
    merged = carve_bores(grooved, [rg], [bore], sag, 8, 1e-10, slab, tol, signed_distance(gmesh))
    th = np.linspace(0, 2 * np.pi, 400, endpoint=False)
    rr = rg + 0.0005  # in the groove: behind the bore wall, in front of the groove's floor
    groove = np.c_[rr * np.cos(th), rr * np.sin(th), np.full_like(th, 0.013)]
    assert not np.any([_in_convex(h, groove, 0.0) for h in merged], axis=0).any()
    wall = _wall_pieces(merged, n, rg * np.cos(np.pi / n))
    assert min(wall) >= 2 and max(wall) <= 2  # one below the groove, one above it (the upper two layers merged)


def _wall_touches(pieces, n: int, chord: float, disable=()):
    """The ring's pieces (static) and an outer-pad tile (6.7 x 20 x 3 mm on a free body) pressed
    0.2 mm into the bore wall across three sectors and two layers; MuJoCo's contacts after one
    forward pass: (contacts, distinct pieces touched)."""
    import mujoco

    mid = np.pi / n  # the middle of sector 0 (carve_bores: from +y toward -x)
    m0 = np.array([-np.sin(mid), np.cos(mid), 0.0])
    t0 = np.cross([0.0, 0.0, 1.0], m0)
    c = (chord + 0.0002 - 0.0015) * m0 + np.array([0.0, 0.0, 0.012])
    rot = np.c_[t0, [0.0, 0.0, 1.0], m0]  # box x: tangential, y: along the bore, z: toward the wall
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, rot.flatten())
    fmt = lambda a: " ".join(f"{x:.9g}" for x in np.ravel(a))
    xml = ['<mujoco><option gravity="0 0 0">' + "".join(f'<flag {d}="disable"/>' for d in disable) + '</option><asset>']
    xml += [f'<mesh name="p{i}" vertex="{fmt(v)}"/>' for i, (v, _) in enumerate(pieces)]
    xml += ["</asset><worldbody>"] + [f'<geom name="p{i}" type="mesh" mesh="p{i}"/>' for i in range(len(pieces))]
    xml += [f'<body name="tile" pos="{fmt(c)}" quat="{fmt(quat)}"><freejoint/>'
            '<geom name="tile" type="box" size="0.00335 0.01 0.0015"/></body></worldbody></mujoco>']
    m = mujoco.MjModel.from_xml_string("".join(xml))
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    tile = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "tile")
    g = d.contact.geom[: d.ncon]
    touched = {int(a if b == tile else b) for a, b in g if tile in (a, b)}
    return d.ncon, len(touched)


def test_a_pad_tile_on_the_merged_bore_wall_meets_one_piece_per_sector(stacked):
    """In MuJoCo, a tile pressed into the stacked ring's bore wall across two layers and three
    sectors touches a piece per layer and sector on the plain carve (>= 6), one per sector on the
    merged one (3); with the contacts switched off it touches nothing."""
    full, mesh, bore, r, n, chord, *_, plain, merged = stacked
    ncon_p, plain_touched = _wall_touches(plain, n, chord)
    ncon_m, merged_touched = _wall_touches(merged, n, chord)
    assert plain_touched >= 6
    assert merged_touched == 3 and ncon_m < ncon_p
    assert _wall_touches(merged, n, chord, disable=("contact",)) == (0, 0)


def _box_corners(box):
    ctr, axes, half = box
    sgn = np.array([[i, j, k] for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)], float)
    return ctr + (sgn * half) @ axes.T


def _in_box(box, pts, tol: float):
    ctr, axes, half = box
    return (np.abs((pts - ctr) @ axes) <= half + tol).all(axis=1)


def _split(stacked, grooved=None):
    """The stacked ring (or the grooved one) carved with the wall prisms (2 mm, 0.3 mm bound)."""
    from cell.physics.hulls import Bore, WallPrism, bore_radius, carve_bores, carve_bores_split, signed_distance, surface_points

    full, mesh, bore, r, n, chord, sag, *_ = stacked
    if grooved is not None:
        full, mesh = grooved
        r = bore_radius(mesh, bore, 20000) - 5e-5
    sdf = signed_distance(mesh)
    prism = WallPrism(0.002, 3e-4, 3e-4, 5e-5, surface_points(mesh, 20000), sdf)
    return (full, mesh, r, sdf, carve_bores(full, [r], [bore], sag, 8, 1e-10),
            carve_bores_split(full, [r], [bore], sag, 8, 1e-10, prism=prism))


def test_wall_prisms_stand_in_for_the_stacked_wall_pieces_for_the_robot_only(stacked):
    """bore_carve.wall_prism_m (session 20): on the stacked ring (three layers of five sector
    pieces), every sector's wall pieces are tagged table-only and one box per sector stands in for
    them for the robot, its face within the sag of the mesh's wall and nothing of it farther
    outside the mesh than the 0.3 mm bound; the table side is the plain carve's, piece for piece;
    the robot's side covers the ring's material; a pad tile pressed into the wall across three
    sectors and two layers meets three pieces (the plain carve: >= 6)."""
    import trimesh

    _, _, bore, _, n, chord, sag, *_ = stacked
    full, mesh, r, sdf, plain, tagged = _split(stacked)
    table_side = [p for p, t in tagged if t in ("both", "table")]
    assert len(table_side) == len(plain) and all(np.array_equal(a[0], b[0]) for a, b in zip(table_side, plain))
    boxes = [p for p, t in tagged if t == "robot_box"]
    assert len(boxes) == n
    assert sum(t == "table" for _, t in tagged) == sum(_wall_pieces(plain, n, chord))
    for ctr, axes, half in boxes:
        face = float(ctr[:2] @ axes[:2, 0]) - half[0]  # the front face's distance from the axis
        assert chord - 1e-6 <= face <= r + 1e-4
        grid = np.stack(np.meshgrid(*[np.linspace(-1, 1, 7)] * 3, indexing="ij"), -1).reshape(-1, 3)
        assert sdf(ctr + (grid * half) @ axes.T).max() <= 3e-4 + 1e-6
    robot = [p for p, t in tagged if t in ("both", "robot")]
    pts, _ = trimesh.sample.sample_surface(mesh, 3000, seed=2)
    pts = pts[np.any([_in_convex(o, pts, 0.0) for o in full], axis=0)]
    assert len(pts) > 1000
    cover = np.any([_in_convex(h, pts, 1e-6) for h in robot] + [_in_box(b, pts, 1e-6) for b in boxes], axis=0)
    # all of it but the slivers between neighbouring boxes behind their faces (the box is the
    # prism less them: a V of no width at the wall, <= 2 mm x tan(pi / n) wide at the back,
    # which a pad on the wall cannot enter without pressing into both boxes)
    ang = np.arctan2(pts[:, 1], pts[:, 0]) - np.pi / 2  # sector edges at 2 pi k / n from +y
    edge = np.abs((ang + np.pi / n) % (2 * np.pi / n) - np.pi / n)  # angle to the nearest sector edge
    rad = np.linalg.norm(pts[:, :2], axis=1)
    sliver = (rad * np.sin(edge) <= 0.002 * np.tan(np.pi / n) + 1e-6) & (rad <= r / np.cos(np.pi / n) + 0.002 + 1e-4)
    assert cover[~sliver].all() and cover.mean() > 0.95
    as_mesh = [(_box_corners(b), None) for b in boxes]
    assert _wall_touches(plain, n, chord)[1] >= 6
    assert _wall_touches(robot + as_mesh, n, chord)[1] == 3


def test_wall_prisms_leave_a_groove_open(stacked):
    """With a 1 mm groove between the first two layers the prisms span only the longest solid run
    of the wall (above the groove): no box and no robot piece covers the groove, and the plain
    pieces below it stay the robot's."""
    grooved = _stacked_ring(0.0135, 0.0275, [(0.0, 0.012), (0.014, 0.022), (0.022, 0.03)], 0.001, 5)
    full, mesh, r, sdf, plain, tagged = _split(stacked, grooved)
    boxes = [p for p, t in tagged if t == "robot_box"]
    robot = [p for p, t in tagged if t in ("both", "robot")]
    assert len(boxes) == stacked[4]
    th = np.linspace(0, 2 * np.pi, 400, endpoint=False)
    rr = r + 0.0005
    groove = np.c_[rr * np.cos(th), rr * np.sin(th), np.full_like(th, 0.013)]
    assert not np.any([_in_convex(h, groove, 0.0) for h in robot] + [_in_box(b, groove, 0.0) for b in boxes], axis=0).any()
    for ctr, axes, half in boxes:
        assert ctr[2] - half[2] >= 0.014 - 3e-4  # above the groove
    low = np.c_[(r + 0.0005) * np.cos(th), (r + 0.0005) * np.sin(th), np.full_like(th, 0.006)]
    assert np.any([_in_convex(h, low, 1e-6) for h in robot], axis=0).all()  # the lower layer: the plain pieces
    # bore_carve.wall_min_run_m: the solid run above the groove is 16 mm; asked for 20 mm (the
    # pad's length) no sector gets a prism, and every piece is the plain carve's for both
    from cell.physics.hulls import Bore, WallPrism, carve_bores_split, surface_points

    prism = WallPrism(0.002, 3e-4, 3e-4, 5e-5, surface_points(mesh, 20000), sdf, True, 0.02)
    bore = Bore(np.array([0.0, 0.0, 1.0]), np.array([0.0, 0.0, 0.03]), 0.03)
    none = carve_bores_split(full, [r], [bore], stacked[6], 8, 1e-10, prism=prism)
    assert all(t == "both" for _, t in none) and len(none) == len(plain)


def test_held_wall_switches_the_robot_to_the_wall_boxes_at_the_close_only(stacked):
    """In the physics cell (the stacked ring as the part): the wall boxes carry no mass (the
    part's mass and inertia are the plain carve's, bit for bit) and are off for everything until
    PickSimulator.held_wall(True) (run_pick's close); a pad tile pressed into the wall touches the
    table-only pieces before and only the box after; reset switches it back."""
    import mujoco

    from cell.physics.model import PartSpec, build_cell_model
    from cell.physics.sim import PickSimulator

    configs = load_all(CELL_YAML)
    cfg, table_z = configs.physics, configs.cell.workspace.table_z
    full, mesh, r, sdf, plain, tagged = _split(stacked)
    side = [(p, t) for p, t in tagged if t in ("both", "table")]
    spec = PartSpec("ring", [p for p, _ in side], 0.05, 1e-5, "stated",
                    tuple(i for i, (_, t) in enumerate(side) if t == "table"),
                    [p for p, t in tagged if t == "robot"], [p for p, t in tagged if t == "robot_box"])
    base = build_cell_model(cfg, configs.gripper, table_z, PartSpec("ring", plain, 0.05, 1e-5, "stated")).model
    cell = build_cell_model(cfg, configs.gripper, table_z, spec)
    m = cell.model
    b = cell.part_body
    for f in ("body_mass", "body_inertia", "body_ipos", "body_iquat"):
        assert np.array_equal(getattr(base, f)[b], getattr(m, f)[b])
    part = sorted(cell.geoms["part"] - cell.geoms["part_robot_only"])
    assert np.array_equal(m.geom_contype[part], base.geom_contype[part]) and np.array_equal(m.geom_conaffinity[part], base.geom_conaffinity[part])
    sim = PickSimulator(cell, cfg, configs.gripper)
    sim.reset(np.zeros(6), sim.gripper.d_min / 2)
    d = sim.data
    tile = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "robot/finger1_pad_out_10")
    box0 = min(cell.geoms["part_robot_only"] & {i for i in range(m.ngeom) if m.geom_type[i] == mujoco.mjtGeom.mjGEOM_BOX})
    ctr, axes, half = spec.robot_boxes[0]
    xm = d.geom_xmat[tile].reshape(3, 3)
    n_out, tz = xm[:, 1], xm[:, 2]
    target = np.c_[n_out, np.cross(tz, n_out), tz]
    rot = target @ axes.T
    face_world = d.geom_xpos[tile] + m.geom_size[tile][1] * n_out - 0.0003 * n_out
    from cell.transforms import make_transform
    sim.set_part(make_transform(rot, face_world - rot @ (ctr - half[0] * axes[:, 0])))

    def partners():
        mujoco.mj_forward(m, d)
        return {int(a if bb == tile else bb) for a, bb in d.contact.geom[: d.ncon] if tile in (a, bb)}

    table_only = set(cell.geoms["part_table_only"])
    before = partners()
    assert before and before <= table_only
    sim.held_wall(True)
    after = partners()
    assert box0 in after and not (after & table_only)
    sim.reset(np.zeros(6), sim.gripper.d_min / 2)
    assert not m.geom_conaffinity[sorted(cell.geoms["part_robot_only"])].any()


def test_a_wall_solid_over_the_whole_span_gets_its_prisms_even_when_shorter_than_a_pad(stacked):
    """bore_carve.wall_whole_span (session 21): a bore carved over 10 mm (shallower than the 20 mm
    wall_min_run_m, as itodd_obj_08's 10.5 mm) gets no prism by the minimum run alone; with
    wall_whole_span every sector gets one box over the whole span and its wall pieces are
    table-only. A run that is not the whole span (the grooved ring's 16 mm above the groove, of
    30 mm) still gets none: the groove is never bridged."""
    from cell.physics.hulls import Bore, WallPrism, bore_radius, carve_bores_split, signed_distance, surface_points

    n = stacked[4]
    full, mesh = _stacked_ring(0.0135, 0.0275, [(0.0, 0.004), (0.004, 0.01)], 0.0, 5)
    bore = Bore(np.array([0.0, 0.0, 1.0]), np.array([0.0, 0.0, 0.01]), 0.01)
    r = bore_radius(mesh, bore, 20000) - 5e-5
    sdf = signed_distance(mesh)
    pts = surface_points(mesh, 20000)

    def split(whole):
        prism = WallPrism(0.002, 3e-4, 3e-4, 5e-5, pts, sdf, True, 0.02, whole)
        return carve_bores_split(full, [r], [bore], stacked[6], 8, 1e-10, prism=prism)

    assert all(t == "both" for _, t in split(False))
    tagged = split(True)
    boxes = [p for p, t in tagged if t == "robot_box"]
    assert len(boxes) == n and any(t == "table" for _, t in tagged)
    for ctr, axes, half in boxes:
        assert abs(ctr[2] + half[2] - 0.01) < 1e-9 and abs(ctr[2] - half[2]) < 1e-9  # mouth to the span's end
    grooved, gmesh = _stacked_ring(0.0135, 0.0275, [(0.0, 0.012), (0.014, 0.022), (0.022, 0.03)], 0.001, 5)
    gr = bore_radius(gmesh, stacked[2], 20000) - 5e-5
    prism = WallPrism(0.002, 3e-4, 3e-4, 5e-5, surface_points(gmesh, 20000), signed_distance(gmesh), True, 0.02, True)
    assert all(t == "both" for _, t in carve_bores_split(grooved, [gr], [stacked[2]], stacked[6], 8, 1e-10, prism=prism))


def test_a_thinner_wall_box_reaches_the_mouth_where_the_wall_thins_there():
    """bore_carve.wall_prism_m 2 -> 1 mm (session 21): a ring whose wall is 1.5 mm thick over its
    top 1 mm (abc_obj_03's outer chamfer at the mouth) is solid 2 mm behind the bore's wall only
    below that, so with 2 mm prisms the boxes stop short of the mouth and the plain pieces' chord
    faces stay the robot's there (what a pad reaching the mouth then also meets: 17 (tile,
    piece) pairs more per held step on abc_obj_03 tune pick #56); with 1 mm prisms the boxes run
    from the mouth and nothing of the robot's side is in front of their faces."""
    import trimesh

    from cell.physics.hulls import Bore, WallPrism, bore_radius, carve_bores_split, signed_distance, surface_points

    r_in, n_pieces = 0.0135, 5  # a round bore: the box faces lie on the chords, where the plain pieces' do

    def sectors(r0, r1, z0, z1):
        return _sector_pieces(r0, r1, z0, z1, n_pieces)

    full = sectors(r_in, 0.0275, 0.0, 0.029) + sectors(r_in, 0.015, 0.029, 0.03)
    prof = [(r_in, 0.0), (0.0275, 0.0), (0.0275, 0.029), (0.015, 0.029), (0.015, 0.03), (r_in, 0.03), (r_in, 0.0)]
    mesh = trimesh.creation.revolve(np.array(prof), sections=256)
    bore = Bore(np.array([0.0, 0.0, 1.0]), np.array([0.0, 0.0, 0.03]), 0.03)
    r = bore_radius(mesh, bore, 20000) - 5e-5
    sdf, pts = signed_distance(mesh), surface_points(mesh, 20000)
    n = max(8, int(np.ceil(np.pi / np.arccos(1.0 - 2e-4 / r))))
    chord = r * np.cos(np.pi / n)
    mid = 2 * np.pi * (np.arange(n) + 0.5) / n
    # on each sector's middle, 0.05 mm behind the chord, in the top 1 mm: the wall the pads meet
    probe = np.c_[-(chord + 5e-5) * np.sin(mid), (chord + 5e-5) * np.cos(mid), np.full(n, 0.0295)]

    def split(depth):
        prism = WallPrism(depth, 3e-4, 3e-4, 5e-5, pts, sdf, True, 0.02)
        tagged = carve_bores_split(full, [r], [bore], 2e-4, 8, 1e-10, prism=prism)
        boxes = [p for p, t in tagged if t == "robot_box"]
        robot = [p for p, t in tagged if t in ("both", "robot")]
        hit = np.any([_in_convex(h, probe, 1e-7) for h in robot], axis=0)  # a piece's, not a box's
        return boxes, hit

    boxes, hit = split(0.002)
    assert len(boxes) == n and all(ctr[2] + half[2] <= 0.029 + 3e-4 for ctr, _, half in boxes)  # within a lattice step
    # the plain pieces in front of the wall, the robot's at the mouth (on nearly every sector's
    # middle: where a piece's own facet lies behind its chord the probe is in front of it)
    assert hit.sum() >= n - 2
    boxes, hit = split(0.001)
    assert len(boxes) == n and all(abs(ctr[2] + half[2] - 0.03) < 1e-9 for ctr, _, half in boxes)
    assert not hit.any()  # only the boxes there
    assert np.any([_in_box(b, probe, 1e-7) for b in boxes], axis=0).all()
