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
         alpha_bins: int, peaks: int, chunk: int = 64) -> list[tuple[float, np.ndarray]]:
    """Hypotheses ``(votes, object2camera (4, 4))``: the ``peaks`` best accumulator cells of each
    scene reference point ``scene_pts[ref_idx]``, paired with the scene points within the
    model's diameter."""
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
