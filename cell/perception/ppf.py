"""Point-pair-feature voting (Drost et al., CVPR 2010), vectorised with numpy.

The model's oriented point pairs are hashed once by their quantised feature
``F = (|d|, angle(n1, d), angle(n2, d), angle(n1, n2))``. Every scene reference point pairs with
the scene points within the model's diameter; each pair looks up the model pairs with the same
key and votes for (model reference point, rotation ``alpha`` about the normal). The peak of a
reference point's accumulator is one pose hypothesis. Votes need no descriptor matching, so a
texture-less part in clutter (where FPFH matches are 1-10 % right) still collects its pose.
"""

from __future__ import annotations

import numpy as np
from numba import njit


def _to_x_axis(n: np.ndarray) -> np.ndarray:
    """Rotations (N, 3, 3) taking unit normals ``n`` (N, 3) onto +x (Rodrigues)."""
    ex = np.array([1.0, 0.0, 0.0])
    axis = np.cross(n, ex)
    s = np.linalg.norm(axis, axis=1)
    c = n[:, 0]
    k = np.where(s[:, None] > 1e-9, axis / np.maximum(s, 1e-12)[:, None], np.array([0.0, 0.0, 1.0]))
    ang = np.arctan2(s, c)
    kx = np.zeros((len(n), 3, 3))
    kx[:, 0, 1], kx[:, 0, 2], kx[:, 1, 2] = -k[:, 2], k[:, 1], -k[:, 0]
    kx[:, 1, 0], kx[:, 2, 0], kx[:, 2, 1] = k[:, 2], -k[:, 1], k[:, 0]
    sa, ca = np.sin(ang)[:, None, None], np.cos(ang)[:, None, None]
    return np.eye(3) + sa * kx + (1 - ca) * kx @ kx


def pair_features(p1, n1, p2, n2, step: float, angle_bins: int):
    """Quantised PPF keys (M,) int64 of the pairs (p1, n1) -> (p2, n2), arrays (M, 3)."""
    d = p2 - p1
    dist = np.linalg.norm(d, axis=1)
    du = d / np.maximum(dist, 1e-12)[:, None]

    def ang(a, b):
        return np.arccos(np.clip(np.einsum("ij,ij->i", a, b), -1.0, 1.0))

    q = angle_bins / np.pi
    f1 = np.floor(dist / step).astype(np.int64)
    f2 = np.minimum((ang(n1, du) * q).astype(np.int64), angle_bins - 1)
    f3 = np.minimum((ang(n2, du) * q).astype(np.int64), angle_bins - 1)
    f4 = np.minimum((ang(n1, n2) * q).astype(np.int64), angle_bins - 1)
    return ((f1 * angle_bins + f2) * angle_bins + f3) * angle_bins + f4


def _alpha(rot: np.ndarray, p1: np.ndarray, p2: np.ndarray) -> np.ndarray:
    """Angle (M,) of the partner ``p2`` about +x once ``p1`` is at the origin with its normal on
    +x (``rot`` (M, 3, 3) from :func:`_to_x_axis`)."""
    v = np.einsum("mij,mj->mi", rot, p2 - p1)
    return np.arctan2(v[:, 2], v[:, 1])


class PPFModel:
    """The hashed pair table of a model point set (K, 3) with unit normals (K, 3)."""

    def __init__(self, points: np.ndarray, normals: np.ndarray, step: float, angle_bins: int, max_dist: float):
        self.points, self.normals = points, normals
        self.step, self.angle_bins, self.max_dist = step, angle_bins, max_dist
        k = len(points)
        i, j = np.nonzero(~np.eye(k, dtype=bool))
        keys = pair_features(points[i], normals[i], points[j], normals[j], step, angle_bins)
        self.rot = _to_x_axis(normals)
        alpha = _alpha(self.rot[i], points[i], points[j])
        order = np.argsort(keys, kind="stable")
        self.ref, self.alpha = i[order], alpha[order]
        # dense key -> [start, start + count) table: O(1) look-ups instead of a binary search
        n_keys = (int(np.floor(max_dist / step)) + 2) * angle_bins ** 3
        self.count = np.bincount(keys, minlength=n_keys)
        self.start = np.cumsum(self.count) - self.count


def vote(model: PPFModel, scene_pts: np.ndarray, scene_nrm: np.ndarray, ref_idx: np.ndarray,
         alpha_bins: int, peaks: int, partner_labels: np.ndarray | None = None) -> list[tuple[float, np.ndarray]]:
    """Hypotheses ``(votes, object2camera (4, 4))``: the ``peaks`` best accumulator cells of each
    scene reference point ``scene_pts[ref_idx]``, paired with the scene points within the
    model's diameter (the compiled :func:`_vote_kernel`; :func:`vote_numpy` is the same voting in
    numpy, kept as its reference).

    ``partner_labels`` (N,) int (session 21): a reference with a label >= 0 pairs only with the
    points of the same label (its scene segment, :func:`scene_segments`), one with -1 with all
    (a segment too small to hold a part's visible surface). A part's few visible points are then
    not outvoted in their accumulators by the pairs with a larger neighbour's surface."""
    from scipy.spatial import cKDTree

    import itertools

    tree = cKDTree(scene_pts)
    # unsorted neighbour lists, flattened without one array per list: the kernel's votes do not
    # depend on the order of a reference's neighbours (its accumulator counts do not, and its peaks
    # are the best cells by (votes, lower cell), a total order), so the hypotheses are the same
    nbrs = tree.query_ball_point(scene_pts[ref_idx], model.max_dist, return_sorted=False)
    ptr = np.zeros(len(ref_idx) + 1, np.int64)
    np.cumsum(np.fromiter(map(len, nbrs), np.int64, len(nbrs)), out=ptr[1:])
    flat = np.fromiter(itertools.chain.from_iterable(nbrs), np.int64, int(ptr[-1]))
    if partner_labels is not None:
        lab = np.asarray(partner_labels, np.int64)
        row = np.repeat(np.arange(len(ref_idx)), np.diff(ptr))
        own = lab[np.asarray(ref_idx, np.int64)][row]
        keep = (own < 0) | (lab[flat] == own)
        flat = flat[keep]
        np.cumsum(np.bincount(row[keep], minlength=len(ref_idx)), out=ptr[1:])
    rot_s = _to_x_axis(scene_nrm[ref_idx])
    rows, m_i, a_bin, v = _vote_kernel(np.ascontiguousarray(scene_pts, np.float64),
                                       np.ascontiguousarray(scene_nrm, np.float64), np.asarray(ref_idx, np.int64),
                                       ptr, flat, rot_s, model.start, model.count, model.ref, model.alpha,
                                       len(model.points), model.step, model.angle_bins, alpha_bins, peaks)
    if len(v) == 0:
        return []
    alpha = (a_bin + 0.5) / alpha_bins * 2 * np.pi - np.pi
    poses = _poses(model, m_i, scene_pts[ref_idx[rows]], rot_s[rows], alpha)
    return list(zip(v.astype(float).tolist(), poses))


@njit(cache=True, nogil=True)
def _vote_kernel(pts, nrm, ref_idx, ptr, flat, rot_s, m_start, m_count, m_ref, m_alpha, km, step, angle_bins,
                 alpha_bins, peaks):
    """Per reference point, one accumulator over (model point, alpha bin) filled by the pairs with
    its neighbours ``flat[ptr[r]:ptr[r + 1]]`` and its ``peaks`` best non-empty cells, best first
    (ties: the lower cell). Returns the reference row, model point, alpha bin and votes of each
    peak. The same arithmetic as :func:`pair_features` / :func:`_alpha` and the numpy voting,
    without its (votes,)-sized temporaries."""
    n_ref = len(ref_idx)
    n_cells = km * alpha_bins
    acc = np.zeros(n_cells, np.int32)
    out_r = np.empty(n_ref * peaks, np.int64)
    out_m = np.empty(n_ref * peaks, np.int64)
    out_a = np.empty(n_ref * peaks, np.int64)
    out_v = np.empty(n_ref * peaks, np.int64)
    n_out = 0
    q = angle_bins / np.pi
    n_keys = len(m_count)
    two_pi = 2 * np.pi
    touched = np.empty(n_cells, np.int64)
    best_c = np.empty(peaks, np.int64)
    best_v = np.empty(peaks, np.int64)
    for r in range(n_ref):
        i = ref_idx[r]
        n_touched = 0
        for k in range(ptr[r], ptr[r + 1]):
            j = flat[k]
            if j == i:
                continue
            d0, d1, d2 = pts[j, 0] - pts[i, 0], pts[j, 1] - pts[i, 1], pts[j, 2] - pts[i, 2]
            dist = np.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
            inv = 1.0 / max(dist, 1e-12)
            u0, u1, u2 = d0 * inv, d1 * inv, d2 * inv
            c2 = min(1.0, max(-1.0, nrm[i, 0] * u0 + nrm[i, 1] * u1 + nrm[i, 2] * u2))
            c3 = min(1.0, max(-1.0, nrm[j, 0] * u0 + nrm[j, 1] * u1 + nrm[j, 2] * u2))
            c4 = min(1.0, max(-1.0, nrm[i, 0] * nrm[j, 0] + nrm[i, 1] * nrm[j, 1] + nrm[i, 2] * nrm[j, 2]))
            f1 = np.int64(np.floor(dist / step))
            f2 = min(np.int64(np.arccos(c2) * q), angle_bins - 1)
            f3 = min(np.int64(np.arccos(c3) * q), angle_bins - 1)
            f4 = min(np.int64(np.arccos(c4) * q), angle_bins - 1)
            key = min(((f1 * angle_bins + f2) * angle_bins + f3) * angle_bins + f4, n_keys - 1)
            cnt = m_count[key]
            if cnt == 0:
                continue
            vy = rot_s[r, 1, 0] * d0 + rot_s[r, 1, 1] * d1 + rot_s[r, 1, 2] * d2
            vz = rot_s[r, 2, 0] * d0 + rot_s[r, 2, 1] * d1 + rot_s[r, 2, 2] * d2
            a_s = np.arctan2(vz, vy)
            s0 = m_start[key]
            for mi in range(s0, s0 + cnt):
                x = a_s - m_alpha[mi] + np.pi
                x = x - two_pi * np.floor(x / two_pi)
                ab = np.int64(x / two_pi * alpha_bins) % alpha_bins
                c = m_ref[mi] * alpha_bins + ab
                if acc[c] == 0:
                    touched[n_touched] = c
                    n_touched += 1
                acc[c] += 1
        # the best cells of this reference, then the accumulator cleared where it was touched
        nb = 0
        for t in range(n_touched):
            c = touched[t]
            val = np.int64(acc[c])
            if nb < peaks:
                p = nb
                nb += 1
            elif val > best_v[nb - 1] or (val == best_v[nb - 1] and c < best_c[nb - 1]):
                p = nb - 1
            else:
                continue
            while p > 0 and (best_v[p - 1] < val or (best_v[p - 1] == val and best_c[p - 1] > c)):
                best_v[p], best_c[p] = best_v[p - 1], best_c[p - 1]
                p -= 1
            best_v[p], best_c[p] = val, c
        for t in range(n_touched):
            acc[touched[t]] = 0
        for p in range(nb):
            out_r[n_out] = r
            out_m[n_out] = best_c[p] // alpha_bins
            out_a[n_out] = best_c[p] % alpha_bins
            out_v[n_out] = best_v[p]
            n_out += 1
    return out_r[:n_out], out_m[:n_out], out_a[:n_out], out_v[:n_out]


def vote_numpy(model: PPFModel, scene_pts: np.ndarray, scene_nrm: np.ndarray, ref_idx: np.ndarray,
               alpha_bins: int, peaks: int, chunk: int = 64) -> list[tuple[float, np.ndarray]]:
    """:func:`vote` in numpy (the reference of the compiled kernel; several times slower: its
    temporaries have one entry per matched model pair)."""
    from scipy.spatial import cKDTree

    tree = cKDTree(scene_pts)
    nbrs = tree.query_ball_point(scene_pts[ref_idx], model.max_dist)
    rot_s = _to_x_axis(scene_nrm[ref_idx])
    km = len(model.points)
    out = []
    for c0 in range(0, len(ref_idx), chunk):
        refs = np.arange(c0, min(len(ref_idx), c0 + chunk))
        r_local = np.concatenate([np.full(len(nbrs[r]), r - c0) for r in refs])
        partner = np.concatenate([np.asarray(nbrs[r], np.int64) for r in refs])
        ref_glob = ref_idx[refs][r_local]
        keep = partner != ref_glob
        r_local, partner, ref_glob = r_local[keep], partner[keep], ref_glob[keep]
        if len(partner) == 0:
            continue
        keys = pair_features(scene_pts[ref_glob], scene_nrm[ref_glob], scene_pts[partner], scene_nrm[partner],
                             model.step, model.angle_bins)
        a_s = _alpha(rot_s[r_local + c0], scene_pts[ref_glob], scene_pts[partner])
        keys = np.minimum(keys, len(model.count) - 1)
        lo, cnt = model.start[keys], model.count[keys]
        tot = int(cnt.sum())
        if tot == 0:
            continue
        pair_of = np.repeat(np.arange(len(keys)), cnt)
        start = np.repeat(lo - np.cumsum(cnt) + cnt, cnt)
        mi = start + np.arange(tot)
        alpha = a_s[pair_of] - model.alpha[mi]
        ab = (((alpha + np.pi) % (2 * np.pi)) / (2 * np.pi) * alpha_bins).astype(np.int64) % alpha_bins
        cell = (r_local[pair_of] * km + model.ref[mi]) * alpha_bins + ab
        acc = np.bincount(cell, minlength=len(refs) * km * alpha_bins).reshape(len(refs), km * alpha_bins)
        top = np.argpartition(-acc, peaks - 1, axis=1)[:, :peaks] if peaks < acc.shape[1] else \
            np.tile(np.arange(acc.shape[1]), (len(refs), 1))
        rows = np.repeat(np.arange(len(refs)), top.shape[1])
        cols = top.ravel()
        v = acc[rows, cols]
        ok = v > 0
        rows, cols, v = rows[ok], cols[ok], v[ok]
        if len(v) == 0:
            continue
        m_i, a_bin = np.divmod(cols, alpha_bins)
        alpha = (a_bin + 0.5) / alpha_bins * 2 * np.pi - np.pi
        r = refs[rows]
        poses = _poses(model, m_i, scene_pts[ref_idx[r]], rot_s[r], alpha)
        out.extend(zip(v.astype(float).tolist(), poses))
    return out


def _poses(model: PPFModel, m_i: np.ndarray, s_r: np.ndarray, rot_s: np.ndarray, alpha: np.ndarray) -> np.ndarray:
    """:func:`_pose` for N votes at once: model points ``m_i`` (N,), scene reference points
    ``s_r`` (N, 3), their rotations ``rot_s`` (N, 3, 3) and angles ``alpha`` (N,); (N, 4, 4)."""
    ca, sa = np.cos(alpha), np.sin(alpha)
    rx = np.zeros((len(alpha), 3, 3))
    rx[:, 0, 0] = 1.0
    rx[:, 1, 1], rx[:, 1, 2], rx[:, 2, 1], rx[:, 2, 2] = ca, -sa, sa, ca
    r = rot_s.transpose(0, 2, 1) @ rx @ model.rot[m_i]
    out = np.zeros((len(alpha), 4, 4))
    out[:, :3, :3] = r
    out[:, :3, 3] = s_r - (r @ model.points[m_i][:, :, None])[:, :, 0]
    out[:, 3, 3] = 1.0
    return out


def _pose(model: PPFModel, m_i: int, s_r: np.ndarray, rot_s: np.ndarray, alpha: float) -> np.ndarray:
    """object2camera = T_s^-1 Rx(alpha) T_m, with T_x = rot_x (. - x)."""
    ca, sa = np.cos(alpha), np.sin(alpha)
    rx = np.array([[1.0, 0, 0], [0, ca, -sa], [0, sa, ca]])
    r = rot_s.T @ rx @ model.rot[m_i]
    t = s_r - r @ model.points[m_i]
    out = np.eye(4)
    out[:3, :3], out[:3, 3] = r, t
    return out


@njit(cache=True, nogil=True)
def cluster_kernel(order, centres, rot, near, cos_max, region_d, region_cap, max_kept):
    """The greedy loop of :func:`cell.perception.scene_match.cluster_hypotheses` over ``order`` (best first), compiled."""
    kept = np.empty(max_kept, np.int64)
    regions = np.empty(max_kept, np.int64)
    per_region = np.zeros(max_kept, np.int64)
    n_kept = 0
    n_reg = 0
    for i in order:
        dup = False
        for q in range(n_kept):
            k = kept[q]
            d0, d1, d2 = centres[k, 0] - centres[i, 0], centres[k, 1] - centres[i, 1], centres[k, 2] - centres[i, 2]
            if np.sqrt(d0 * d0 + d1 * d1 + d2 * d2) < near:
                # rotation angle < a  <=>  (trace(Rk^T Ri) - 1) / 2 > cos a
                tr = 0.0
                for x in range(3):
                    for y in range(3):
                        tr += rot[k, x, y] * rot[i, x, y]
                if (tr - 1) / 2 > cos_max:
                    dup = True
                    break
        if dup:
            continue
        r = -1
        best = np.inf
        for q in range(n_reg):
            g = regions[q]
            d0, d1, d2 = centres[g, 0] - centres[i, 0], centres[g, 1] - centres[i, 1], centres[g, 2] - centres[i, 2]
            dist = np.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
            if dist < best:
                best, r = dist, q
        if r >= 0 and not best < region_d:
            r = -1
        if r >= 0 and per_region[r] >= region_cap:
            continue
        if r < 0:
            regions[n_reg] = i
            r = n_reg
            n_reg += 1
        per_region[r] += 1
        kept[n_kept] = i
        n_kept += 1
        if n_kept >= max_kept:
            break
    return kept[:n_kept]


def scene_segments(scene_pts: np.ndarray, scene_nrm: np.ndarray, link: float, concave_rad: float,
                   colours: np.ndarray | None = None, chroma_max: float = 0.0, dark_value: float = 0.0) -> np.ndarray:
    """Label (N,) of each scene point's segment: points closer than ``link`` [m] are one segment
    (connected components), unless their surfaces meet in a concave crease sharper than
    ``concave_rad`` (normals (N, 3) towards the camera): parts lie convex side out, so where two
    touch, the seam between them is concave (locally convex connected patches, Stein et al. 2014).
    With the support plane removed, a part standing apart or against a neighbour, or the visible
    part of one hidden behind a nearer neighbour (a depth gap at its outline), is a segment of its own.

    With ``colours`` (N, 3) RGB of each point's pixel and ``chroma_max`` > 0 (session 21) a link is
    also cut where the colour changes: the two chromas (RGB / (R + G + B), unchanged by the
    shading) differ by more than ``chroma_max`` (L1), or one point is dark (max RGB below
    ``dark_value``: its chroma is quantisation noise) and the other is not. Two parts packed with
    flush, coplanar faces meet without a depth gap or a concave crease, but rarely in one colour."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    n = len(scene_pts)
    pairs = cKDTree(scene_pts).query_pairs(link, output_type="ndarray")
    i, j = pairs[:, 0], pairs[:, 1]
    ni, nj = scene_nrm[i], scene_nrm[j]
    # convex (or flat) where the normals open away from each other along the joining vector
    convex = np.einsum("ij,ij->i", ni - nj, scene_pts[j] - scene_pts[i]) <= 0
    keep = convex | (np.einsum("ij,ij->i", ni, nj) >= np.cos(concave_rad))
    if colours is not None and chroma_max > 0:
        c = np.asarray(colours, np.float64)
        dark = c.max(axis=1) < dark_value
        chroma = c / np.maximum(c.sum(axis=1, keepdims=True), 1.0)
        same = np.abs(chroma[i] - chroma[j]).sum(axis=1) <= chroma_max
        keep &= np.where(dark[i] | dark[j], dark[i] == dark[j], same)
    g = coo_matrix((np.ones(int(keep.sum()), np.int8), (i[keep], j[keep])), shape=(n, n))
    return connected_components(g, directed=False)[1]


def vote_segments(model: PPFModel, scene_pts: np.ndarray, scene_nrm: np.ndarray, segments: list,
                  max_refs: int, alpha_bins: int, peaks: int) -> tuple[list[tuple[float, np.ndarray]], np.ndarray]:
    """:func:`vote` within segments: up to ``max_refs`` points of each segment (index arrays of
    ``segments``), evenly spread over its point list, are references, each paired with the points
    *of its own segment* within the model's diameter only. A small visible region of a part gets
    references of its own (the whole scene's voting gives it one point in ``reference_stride``), and
    its accumulators are not filled by the pairs with its neighbours' points. Returns the
    hypotheses and the segment (its position in ``segments``) of each."""
    refs, ptr, flat, seg_of = [], [0], [], []
    for k, members in enumerate(segments):
        members = np.asarray(members, np.int64)
        p = scene_pts[members]
        pick = np.unique(np.round(np.linspace(0, len(members) - 1, min(len(members), max_refs))).astype(np.int64))
        near = np.linalg.norm(p[pick, None, :] - p[None, :, :], axis=2) <= model.max_dist
        for r in range(len(pick)):
            refs.append(members[pick[r]])
            flat.append(members[near[r]])
            ptr.append(ptr[-1] + int(near[r].sum()))
            seg_of.append(k)
    if not refs:
        return [], np.zeros(0, np.int64)
    ref_idx = np.asarray(refs, np.int64)
    rot_s = _to_x_axis(scene_nrm[ref_idx])
    rows, m_i, a_bin, v = _vote_kernel(np.ascontiguousarray(scene_pts, np.float64),
                                       np.ascontiguousarray(scene_nrm, np.float64), ref_idx,
                                       np.asarray(ptr, np.int64), np.concatenate(flat), rot_s, model.start,
                                       model.count, model.ref, model.alpha, len(model.points), model.step,
                                       model.angle_bins, alpha_bins, peaks)
    if len(v) == 0:
        return [], np.zeros(0, np.int64)
    alpha = (a_bin + 0.5) / alpha_bins * 2 * np.pi - np.pi
    poses = _poses(model, m_i, scene_pts[ref_idx[rows]], rot_s[rows], alpha)
    return list(zip(v.astype(float).tolist(), poses)), np.asarray(seg_of, np.int64)[rows]
