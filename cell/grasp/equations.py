"""The surface-fitting equations of paper §3.2.1 (Eq. 3 and 6-9), one named function each.

They are numba-compiled so that the fused iteration loop (:mod:`cell.grasp.kernel`) calls the
same code as everything else; each is callable from Python as well. Units: metres and radians;
the metric's E_p in mm as in Table 1.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit


@njit(cache=True, nogil=True)
def fitting_error_terms(p, n_p, q, n_q, lambda_mm):
    """Eq. 3 in its Table 1 form for pad samples ``p`` (M, 3) [m] with normals ``n_p`` matched to
    object points ``q`` (M, 3) with normals ``n_q`` (each sample's nearest surface point over the
    whole object, no distance cut-off: the caller's match).

    ``E_p = mean |(p − q)·n_q|`` [mm], ``E_n = mean (1 + n_p·n_q)``, ``E_total = E_p + λ E_n``.

    Returns
    -------
    (E_p_mm, E_n, E_total_mm) : tuple of float
    """
    m = p.shape[0]
    sp = 0.0
    sn = 0.0
    for i in range(m):
        sp += abs((p[i, 0] - q[i, 0]) * n_q[i, 0] + (p[i, 1] - q[i, 1]) * n_q[i, 1] + (p[i, 2] - q[i, 2]) * n_q[i, 2])
        sn += n_p[i, 0] * n_q[i, 0] + n_p[i, 1] * n_q[i, 1] + n_p[i, 2] * n_q[i, 2]
    e_p = sp * 1e3 / m
    e_n = sn / m + 1.0
    return e_p, e_n, e_p + lambda_mm * e_n


@njit(cache=True, nogil=True)
def linearised_rotation(delta_r):
    """Eq. 6: ``R ≈ I + [δr]x`` for a small rotation vector ``δr = (δφ, δθ, δψ)`` [rad]."""
    x, y, z = delta_r[0], delta_r[1], delta_r[2]
    r = np.eye(3)
    r[0, 1], r[0, 2] = -z, y
    r[1, 0], r[1, 2] = z, -x
    r[2, 0], r[2, 1] = -y, x
    return r


@njit(cache=True, nogil=True)
def approach_penalty_rows(n_z, n_app):
    """Eq. 7: the approach term ``‖(R n_z) × n_app‖²`` linearised as ``‖E δr − f‖²``.

    With ``R n_z ≈ n_z + δr × n_z`` (Eq. 6): ``E = [n_app]x [n_z]x`` and ``f = −[n_z]x n_app``.

    Parameters
    ----------
    n_z : ndarray, shape (3,)
        Current gripper z axis in the object frame.
    n_app : ndarray, shape (3,)
        Demonstrated approach direction.

    Returns
    -------
    G : ndarray, shape (3, 6)
        ``[E, 0]`` over the unknowns ``[δr, t]``.
    F : ndarray, shape (3,)
    """
    # [a]x [b]x = b aᵀ − (a·b) I
    zx, zy, zz = n_z[0], n_z[1], n_z[2]
    ax, ay, az = n_app[0], n_app[1], n_app[2]
    dot = zx * ax + zy * ay + zz * az
    g = np.zeros((3, 6))
    g[0, 0], g[0, 1], g[0, 2] = zx * ax - dot, zx * ay, zx * az
    g[1, 0], g[1, 1], g[1, 2] = zy * ax, zy * ay - dot, zy * az
    g[2, 0], g[2, 1], g[2, 2] = zz * ax, zz * ay, zz * az - dot
    f = np.empty(3)
    f[0] = -(zy * az - zz * ay)
    f[1] = -(zz * ax - zx * az)
    f[2] = -(zx * ay - zy * ax)
    return g, f


@njit(cache=True, nogil=True)
def surface_normal_equations(p, n_p, q, n_q, center, normal_weight, normal_ok=None):
    """``AᵀA`` and ``Aᵀb`` of Eq. 3 linearised about the current pose (the ISF least squares [32]).

    Unknowns ``x = [δr, δt]``: a small rotation (Eq. 6) about ``center`` (the gripper origin),
    then a translation. Point rows: ``((p − c) × n_q) · δr + n_q · δt = (q − p) · n_q``.
    Normal rows use the vector residual ``n_p + n_q`` (``‖n_p + n_q‖² = 2 (1 + n_p · n_q)``, the
    E_n summand): ``−[n_p]x δr = −(n_p + n_q)``, which stays well conditioned near the optimum
    where the scalar form's gradient vanishes. Their normal-equation terms are closed form:
    ``Σ (I − n_p n_pᵀ)`` and ``−Σ n_p × n_q``, weighted by ``normal_weight²`` [m²].

    Parameters
    ----------
    p, n_p, q, n_q : ndarray, shape (K, 3)
        Matched pad samples and object points [m] with their unit normals.
    center : ndarray, shape (3,)
    normal_weight : float [m]
    normal_ok : ndarray of bool, shape (K,), optional
        Pairs that get normal rows (default all).

    Returns
    -------
    H : ndarray, shape (6, 6);  g : ndarray, shape (6,)
    """
    h = np.zeros((6, 6))
    g = np.zeros(6)
    a = np.empty(6)
    w2 = normal_weight * normal_weight
    for i in range(p.shape[0]):
        rx, ry, rz = p[i, 0] - center[0], p[i, 1] - center[1], p[i, 2] - center[2]
        nx, ny, nz = n_q[i, 0], n_q[i, 1], n_q[i, 2]
        a[0], a[1], a[2] = ry * nz - rz * ny, rz * nx - rx * nz, rx * ny - ry * nx
        a[3], a[4], a[5] = nx, ny, nz
        b = (q[i, 0] - p[i, 0]) * nx + (q[i, 1] - p[i, 1]) * ny + (q[i, 2] - p[i, 2]) * nz
        for r in range(6):
            g[r] += a[r] * b
            for c in range(r, 6):
                h[r, c] += a[r] * a[c]
        ok = True
        if normal_ok is not None:
            ok = normal_ok[i]
        if ok:
            px, py, pz = n_p[i, 0], n_p[i, 1], n_p[i, 2]
            # w² (I − n_p n_pᵀ) and −w² n_p × n_q
            h[0, 0] += w2 * (1.0 - px * px)
            h[1, 1] += w2 * (1.0 - py * py)
            h[2, 2] += w2 * (1.0 - pz * pz)
            h[0, 1] -= w2 * px * py
            h[0, 2] -= w2 * px * pz
            h[1, 2] -= w2 * py * pz
            g[0] -= w2 * (py * nz - pz * ny)
            g[1] -= w2 * (pz * nx - px * nz)
            g[2] -= w2 * (px * ny - py * nx)
    for r in range(6):
        for c in range(r):
            h[r, c] = h[c, r]
    return h, g


@njit(cache=True, nogil=True)
def solve_pose_step(h, rhs, g, f, omega, damping):
    """Eq. 8: ``[δr, t] = (AᵀA + ω GᵀG)⁻¹ (Aᵀb + ω GᵀF)``, given ``h = AᵀA`` and ``rhs = Aᵀb``.

    A Levenberg damping ``diag(damping)`` (6,) keeps directions the surfaces leave free (sliding
    along a flat face) at their current value instead of drifting on noise: the grasp stays
    where it was demonstrated. ``g`` (3, 6) and ``f`` (3,) are Eq. 7's rows, or None without the
    approach term.

    Returns
    -------
    ndarray, shape (6,)
        ``[δr (rad), δt (m)]``.
    """
    a = h.copy()
    x = rhs.copy()
    for i in range(6):
        a[i, i] += damping[i]
    if g is not None:
        # G = [E, 0]: only the rotation block of the normal equations changes
        for r in range(3):
            for c in range(3):
                s = 0.0
                for k in range(3):
                    s += g[k, r] * g[k, c]
                a[r, c] += omega * s
            s = 0.0
            for k in range(3):
                s += g[k, r] * f[k]
            x[r] += omega * s
    # H is symmetric positive definite (normal equations plus a positive damping): an in-place
    # Cholesky of the 6x6, with a general solve if rounding ever breaks definiteness
    l = np.zeros((6, 6))
    for j in range(6):
        s = a[j, j]
        for k in range(j):
            s -= l[j, k] * l[j, k]
        if s <= 0.0:
            return np.linalg.solve(a, x)
        l[j, j] = math.sqrt(s)
        for i in range(j + 1, 6):
            t = a[i, j]
            for k in range(j):
                t -= l[i, k] * l[j, k]
            l[i, j] = t / l[j, j]
    for i in range(6):
        t = x[i]
        for k in range(i):
            t -= l[i, k] * x[k]
        x[i] = t / l[i, i]
    for i in range(5, -1, -1):
        t = x[i]
        for k in range(i + 1, 6):
            t -= l[k, i] * x[k]
        x[i] = t / l[i, i]
    return x


@njit(cache=True, nogil=True)
def finger_displacement(h, k, opening, d_min, d_max):
    """Eq. 9: the optimal change of opening with the pose fixed, clamped to the stroke.

    The residual of pad sample i of finger j after the fingers move by ``δd`` is ``H_ij + K_ij δd``
    with ``H_ij = (R p_ij + t − q_ij) · n_q`` and ``K_ij = 0.5 (−1)^(j−1) (R v) · n_q``; its least
    squares minimum is ``δd* = −Σ K H / Σ K²`` (the paper writes H with the opposite sign).

    Parameters
    ----------
    h, k : ndarray, shape (K,)
    opening, d_min, d_max : float [m]

    Returns
    -------
    float
        ``δd`` [m] such that ``opening + δd`` lies in ``[d_min, d_max]``.
    """
    kk = 0.0
    kh = 0.0
    for i in range(h.shape[0]):
        kk += k[i] * k[i]
        kh += k[i] * h[i]
    dd = 0.0 if kk < 1e-12 else -kh / kk
    return min(max(opening + dd, d_min), d_max) - opening


@njit(cache=True, nogil=True)
def rotation_from_rotvec(w):
    """Rodrigues' formula: rotation vector (3,) [rad] -> rotation matrix (3, 3) (the exact
    rotation applied after the linearised step, as :func:`cell.transforms.rotation_from_rotvec`)."""
    x, y, z = w[0], w[1], w[2]
    theta = math.sqrt(x * x + y * y + z * z)
    r = np.empty((3, 3))
    if theta < 1e-12:
        r[0, 0], r[0, 1], r[0, 2] = 1.0, -z, y
        r[1, 0], r[1, 1], r[1, 2] = z, 1.0, -x
        r[2, 0], r[2, 1], r[2, 2] = -y, x, 1.0
        return r
    kx, ky, kz = x / theta, y / theta, z / theta
    s, c = math.sin(theta), math.cos(theta)
    v = 1.0 - c
    r[0, 0], r[0, 1], r[0, 2] = c + kx * kx * v, kx * ky * v - kz * s, kx * kz * v + ky * s
    r[1, 0], r[1, 1], r[1, 2] = ky * kx * v + kz * s, c + ky * ky * v, ky * kz * v - kx * s
    r[2, 0], r[2, 1], r[2, 2] = kz * kx * v - ky * s, kz * ky * v + kx * s, c + kz * kz * v
    return r
