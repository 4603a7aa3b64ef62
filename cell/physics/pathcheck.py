"""Arm-path collision check of a whole planned grasp trajectory on the physics model.

Kinematic, before any motion: at every ``path_check.stride``-th sample the model is posed (arm
joints, fingers, the part) and MuJoCo's collision detection lists the contacts:

- before the close the part is where it was localised and the fingers are open as the physics
  gripper opens them (the planned opening + ``gripper.open_margin``); a robot geom (arm link,
  palm, flange, finger) on the table or a cell obstacle (``physics.obstacles``), or an arm link /
  the palm / the flange on the part, is a collision (the fingers may touch the part: that is the
  grasp);
- from the close on the part rides with the gripper at the planned ``gripper2object``; any robot
  geom on the table or an obstacle, the held part in an obstacle, or the held part more than
  ``path_check.part_table_tolerance`` into the table, is a collision (the part starts on the
  table, so touching it is not).

The checked samples are first screened all at once (``path_check.screen_clearance_m``): the
arm's kinematics for every pose in one vectorised pass and, per judged pair, a lower bound on its
distance from the geoms' bounding boxes; MuJoCo collides only the poses not proven clear, so the
answer is the per-sample check's (:func:`first_collision`).

:func:`checked_grasp_motion` runs ``plan_grasp_motion`` with this check as its ``accept``: every
arm branch (pre-grasp IK solution, nearest first) x post-rotation sense is planned until one is
collision-free; none = the job is refused by name (:class:`ArmPathCollision`) before anything
moves.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from cell.motion.errors import ArmPathCollision  # noqa: F401  (the stage raises it; re-exported for the bench)
from cell.transforms import invert_transform


def _check_models(sim):
    """Two copies of ``sim``'s model whose collision filters (contype / conaffinity) keep only
    the pairs the check judges, with a scratch ``MjData`` each, built once per model:

    - before the close: robot geoms with the table (and any other environment geom), arm links
      / palm / flange with the part; the fingers may touch the part (that is the grasp) and the
      part rests on the table, so neither pair is generated;
    - from the close: as before, plus the held part with the table; the fingers hold the part.

    So on a clear pose MuJoCo generates no contact at all, and the per-pose work is two
    forward-kinematics passes and a broad phase.
    """
    if sim.path_models is None:
        import copy

        from .model import ENV, PART, ROBOT

        finger_bit = 8  # a bit of its own for the fingers in the copies
        fingers = sorted(sim._f1 | sim._f2)
        env = [i for i in range(sim.model.ngeom) if sim.model.geom_contype[i] & ENV]
        # the bore's wall prisms (session 20) stand in for table-side pieces the check keeps:
        # left out, the check meets the part's pieces exactly as without them
        robot_only = sorted(sim.cell.geoms.get("part_robot_only", ()))
        parts = sorted(set(sim._part) - set(robot_only))
        out = []
        for held in (False, True):
            mm = copy.copy(sim.model)
            # kinematics and collision only, every body awake (the sim may have sleeping on)
            mm.opt.enableflags &= ~int(sim.mj.mjtEnableBit.mjENBL_SLEEP)
            mm.geom_contype[fingers] = finger_bit
            mm.geom_conaffinity[fingers] = ENV
            mm.geom_conaffinity[parts] = (ENV | ROBOT) if held else ROBOT
            mm.geom_conaffinity[env] = (PART | ROBOT) if held else ROBOT
            mm.geom_contype[robot_only] = 0
            mm.geom_conaffinity[robot_only] = 0
            out.append((mm, sim.mj.MjData(mm)))
        sim.path_models = tuple(out)
    return sim.path_models


def _as_slice(idx: np.ndarray):
    """``idx`` as a slice when it is a run of consecutive addresses (cheaper to assign through)."""
    idx = np.asarray(idx)
    if len(idx) and np.array_equal(idx, np.arange(idx[0], idx[0] + len(idx))):
        return slice(int(idx[0]), int(idx[0]) + len(idx))
    return idx


def _screen_model(sim):
    """What the batch screening of :func:`first_collision` needs of ``sim``'s model, built once:
    the bodies from the world down (each with its one joint, if any), every geom's bounding box
    in its body (MuJoCo's ``geom_aabb``: it holds the geom, a mesh's convex hull included), the
    TCP site, the static environment geoms' boxes in the world, and the part's box in its own
    frame (the union of its geoms' boxes). None when the model has something the screening does
    not bound (a plane in the environment, a body with more than one joint on the arm side)."""
    if getattr(sim, "path_screen", None) is None:
        mj, m, c = sim.mj, sim.model, sim.cell

        def mat(quat):
            out = np.zeros(9)
            mj.mju_quat2Mat(out, np.asarray(quat, float))
            return out.reshape(3, 3)

        part_body = int(m.geom_bodyid[sorted(sim._part)[0]])
        bodies = []
        ok = True
        for b in range(1, m.nbody):
            if b == part_body:
                continue
            joints = list(range(m.body_jntadr[b], m.body_jntadr[b] + m.body_jntnum[b]))
            if len(joints) > 1 or any(int(m.jnt_type[j]) not in (int(mj.mjtJoint.mjJNT_HINGE), int(mj.mjtJoint.mjJNT_SLIDE))
                                      for j in joints):
                ok = False
            j = joints[0] if joints else None
            bodies.append((b, int(m.body_parentid[b]), m.body_pos[b].copy(), mat(m.body_quat[b]),
                           None if j is None else (int(m.jnt_type[j]), m.jnt_axis[j].copy(), m.jnt_pos[j].copy(),
                                                   int(m.jnt_qposadr[j]))))
        env = [g for g in range(m.ngeom) if g in sim._table or g in set(sim.cell.geoms["obstacle"])]
        if any(m.geom_bodyid[g] != 0 for g in env):
            ok = False
        local = []  # per geom: body, centre of its box in the body frame, axes, half sizes
        for g in range(m.ngeom):
            local.append((int(m.geom_bodyid[g]), *_env_box(mj, m, g, mat)))
        # the part as the check meets it (the bore's robot-only wall prisms left out, _check_models)
        part_geoms = sorted(set(sim._part) - set(sim.cell.geoms.get("part_robot_only", ())))
        corners = []
        for g in part_geoms:
            _, ctr, r, h = local[g]
            sgn = np.array([[i, j, k] for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)], float)
            corners.append(ctr + (sgn * h) @ r.T)
        corners = np.concatenate(corners)
        lo, hi = corners.min(axis=0), corners.max(axis=0)
        kernel = None
        if ok:
            chain = {b: i for i, (b, *_rest) in enumerate(bodies)}
            arm_cols = {int(a_): i for i, a_ in enumerate(np.atleast_1d(c.arm_qpos))}
            fingers = set(int(x) for x in np.atleast_1d(c.finger_qpos))
            jtype, jcol, axis, anchor = [], [], [], []
            for b, parent, bpos, brot, joint in bodies:
                if joint is None:
                    jtype.append(0), jcol.append(0), axis.append(np.zeros(3)), anchor.append(np.zeros(3))
                    continue
                jt, ax, an, adr = joint
                if jt == int(mj.mjtJoint.mjJNT_HINGE) and adr in arm_cols:
                    jtype.append(1), jcol.append(arm_cols[adr])
                elif jt == int(mj.mjtJoint.mjJNT_SLIDE) and adr in fingers:
                    jtype.append(2), jcol.append(0)
                else:
                    ok = False
                    break
                axis.append(ax), anchor.append(an)
        if ok:
            robot = sorted(sim._robot)
            root = {g: _rigid_root(sim, int(m.geom_bodyid[g])) for g in robot}
            site_root = _rigid_root(sim, int(m.site_bodyid[c.tcp_site]))
            # the rigid geoms' boxes in the TCP frame, from one posing of the model (fixed offsets)
            d0 = mj.MjData(m)
            mj.mj_kinematics(m, d0)
            s_r, s_p = d0.site_xmat[c.tcp_site].reshape(3, 3), d0.site_xpos[c.tcp_site]
            rigid = [g for g in robot if g in sim._arm_or_palm and root[g] == site_root]
            rigid_local = []
            for g in rigid:
                b = int(m.geom_bodyid[g])
                br, bp = d0.xmat[b].reshape(3, 3), d0.xpos[b]
                wc, wr_ = bp + br @ local[g][1], br @ local[g][2]
                rigid_local.append((s_r.T @ (wc - s_p), np.ascontiguousarray(s_r.T @ wr_), local[g][3]))
            f64 = lambda x: np.ascontiguousarray(np.asarray(x, float))
            # per body with moving geoms: one box around all of them (body frame, axis-aligned)
            sgn = np.array([[i, j, k] for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)], float)
            u_bodies = sorted({int(m.geom_bodyid[g]) for g in robot if root[g] != 0})
            u_boxes = []
            for b in u_bodies:
                pts = np.concatenate([local[g][1] + (sgn * local[g][3]) @ local[g][2].T
                                      for g in robot if int(m.geom_bodyid[g]) == b])
                u_boxes.append(((pts.min(axis=0) + pts.max(axis=0)) / 2, (pts.max(axis=0) - pts.min(axis=0)) / 2))
            u_of = {b: i for i, b in enumerate(u_bodies)}
            kernel = {
                "bodies": (np.array([chain.get(p_, -1) for _b, p_, *_r in bodies], np.int64),
                           f64([x[2] for x in bodies]), f64([x[3] for x in bodies]), np.array(jtype, np.int64),
                           np.array(jcol, np.int64), f64(axis), f64(anchor)),
                "geoms": (np.array([chain[int(m.geom_bodyid[g])] for g in robot], np.int64),
                          f64([local[g][1] for g in robot]), f64([local[g][2] for g in robot]),
                          f64([local[g][3] for g in robot]), np.array([root[g] != 0 for g in robot], np.bool_),
                          np.array([u_of.get(int(m.geom_bodyid[g]), 0) for g in robot], np.int64),
                          np.array([chain[b] for b in u_bodies], np.int64), f64([x[0] for x in u_boxes]),
                          f64(np.broadcast_to(np.eye(3), (len(u_boxes), 3, 3))), f64([x[1] for x in u_boxes])),
                # vs the part: 1 always, 2 before the close only (fixed to the TCP: bounded once), 0 never
                "part_test": np.array([0 if g not in sim._arm_or_palm else 2 if g in rigid else 1 for g in robot],
                                      np.int64),
                "site": (chain[int(m.site_bodyid[c.tcp_site])], f64(m.site_pos[c.tcp_site]), f64(mat(m.site_quat[c.tcp_site]))),
                "rigid": rigid, "rigid_local": rigid_local,
                # the same boxes stacked for _rigid_worst: the rigid robot geoms in the TCP frame,
                # the part's geoms in the part frame
                "rigid_boxes": (f64([x[0] for x in rigid_local]).reshape(-1, 3),
                                f64([x[1] for x in rigid_local]).reshape(-1, 3, 3),
                                f64([x[2] for x in rigid_local]).reshape(-1, 3)),
                "part_boxes": (f64([local[g][1] for g in part_geoms]).reshape(-1, 3),
                               f64([local[g][2] for g in part_geoms]).reshape(-1, 3, 3),
                               f64([local[g][3] for g in part_geoms]).reshape(-1, 3)),
            }
        sim.path_screen = None if not ok else {
            "kernel": kernel,
            "bodies": bodies, "local": local, "env": env,
            "env_box": [_env_box(mj, m, g, mat) for g in env],
            "site": (int(m.site_bodyid[c.tcp_site]), m.site_pos[c.tcp_site].copy(), mat(m.site_quat[c.tcp_site])),
            "part_box": ((lo + hi) / 2, (hi - lo) / 2),
        }
        if sim.path_screen is not None:
            env_box = sim.path_screen["env_box"]
            kernel["env"] = (np.ascontiguousarray([e[0] for e in env_box], float).reshape(-1, 3),
                             np.ascontiguousarray([e[1] for e in env_box], float).reshape(-1, 3, 3),
                             np.ascontiguousarray([e[2] for e in env_box], float).reshape(-1, 3))
            kernel["part"] = (np.ascontiguousarray((lo + hi) / 2), np.ascontiguousarray((hi - lo) / 2))
    return sim.path_screen


def _rigid_root(sim, body: int) -> int:
    """The nearest body at or above ``body`` that has a joint (its pose is ``body``'s up to a
    fixed offset)."""
    m = sim.model
    while body != 0 and m.body_jntnum[body] == 0:
        body = int(m.body_parentid[body])
    return body


def box_gap(ca, ra, ha, cb, rb, hb) -> np.ndarray:
    """A lower bound on the distance between oriented boxes A and B [m] (<= 0: they may touch):
    the largest gap between their projections on one of the six face normals (for any unit
    axis, the projections' gap is at most the distance between the boxes).

    Parameters
    ----------
    ca, cb : ndarray (..., 3)
        Box centres [m] (broadcast against each other).
    ra, rb : ndarray (..., 3, 3)
        Box axes as columns.
    ha, hb : ndarray (..., 3)
        Half sizes [m].
    """
    t = (np.asarray(cb) - np.asarray(ca))[..., None]
    ra_t, rb_t = np.swapaxes(ra, -1, -2), np.swapaxes(rb, -1, -2)
    cab = np.abs(ra_t @ rb)  # |A_i . B_k|
    on_a = np.abs((ra_t @ t)[..., 0]) - ha - (cab @ np.asarray(hb)[..., None])[..., 0]
    on_b = np.abs((rb_t @ t)[..., 0]) - hb - (np.swapaxes(cab, -1, -2) @ np.asarray(ha)[..., None])[..., 0]
    return np.maximum(on_a.max(axis=-1), on_b.max(axis=-1))


# geom group bits of _first_judged_hit
_ENV, _TABLE, _OBSTACLE, _PART, _ROBOT, _ARM_OR_PALM = 1, 2, 4, 8, 16, 32


# [m] a plane (the table's top as a half-space, physics.table.shape: plane) is screened as a box
# this far below and beside its origin: a box bound against it is then the plane distance for
# every geom within the arm's reach (MuJoCo's own AABB of a plane, 1e10 m, is no use as a box)
_PLANE_BOX_HALF_M = 10.0


def _env_box(mj, m, g: int, mat) -> tuple:
    """A geom's screening box in its body's frame: (centre (3,), axes (3, 3), half sizes (3,))
    (the environment geoms' body is the world)."""
    r = mat(m.geom_quat[g])
    if int(m.geom_type[g]) == int(mj.mjtGeom.mjGEOM_PLANE):
        h = _PLANE_BOX_HALF_M
        return m.geom_pos[g] + r @ np.array([0.0, 0.0, -h]), r, np.full(3, h)
    return m.geom_pos[g] + r @ m.geom_aabb[g, :3], r, m.geom_aabb[g, 3:].copy()


@njit(cache=True, nogil=True)
def _first_judged_hit(g1, g2, dist, flags, held, part_table_tolerance) -> int:
    """The first contact (index, -1 for none) that the check's rules count as a collision: a
    robot geom in the environment or an arm link / the palm / the flange in the part (distance
    < 0), and once held the part in an obstacle (< 0) or more than ``part_table_tolerance`` into
    the table. ``flags``: per geom, the group bits ``_ENV`` .. ``_ARM_OR_PALM``."""
    for i in range(dist.shape[0]):
        f = flags[g1[i]] | flags[g2[i]]
        e, t, o = (f & _ENV) != 0, (f & _TABLE) != 0, (f & _OBSTACLE) != 0
        p, r, ap = (f & _PART) != 0, (f & _ROBOT) != 0, (f & _ARM_OR_PALM) != 0
        if (e and r) or (p and ap and not e):
            thr = 0.0
        elif held and o and p and not r and not t:
            thr = 0.0
        elif held and t and p and not r:
            thr = -part_table_tolerance
        else:
            continue
        if dist[i] < thr:
            return i
    return -1


@njit(cache=True, nogil=True)
def _box_gap(ca, ra, ha, cb, rb, hb, cab) -> float:
    """:func:`box_gap` of one pair of boxes (centres (3,), axes (3, 3) as columns, half sizes
    (3,)); ``cab`` (3, 3) is scratch."""
    t0, t1, t2 = cb[0] - ca[0], cb[1] - ca[1], cb[2] - ca[2]
    best = -np.inf
    for i in range(3):
        for k in range(3):
            cab[i, k] = abs(ra[0, i] * rb[0, k] + ra[1, i] * rb[1, k] + ra[2, i] * rb[2, k])
    for i in range(3):
        g = abs(t0 * ra[0, i] + t1 * ra[1, i] + t2 * ra[2, i]) - ha[i] - (cab[i, 0] * hb[0] + cab[i, 1] * hb[1] + cab[i, 2] * hb[2])
        best = max(best, g)
    for k in range(3):
        g = abs(t0 * rb[0, k] + t1 * rb[1, k] + t2 * rb[2, k]) - hb[k] - (cab[0, k] * ha[0] + cab[1, k] * ha[1] + cab[2, k] * ha[2])
        best = max(best, g)
    return best


# [m] what the motion bound of :func:`_screen_kernel` keeps below a proven slack, far above the
# rounding of its sums (~1e-16 m at the arm's metre scale)
_BOUND_EPS_M = 1e-9


@njit(cache=True, nogil=True)
def _screen_kernel(q, held, open_half, closed_half, b_parent, b_pos, b_rot, b_jtype, b_jcol, b_axis, b_anchor,
                   g_body, g_ctr, g_rot, g_half, g_moving, g_union, u_body, u_ctr, u_rot, u_half, g_part_test,
                   e_ctr, e_rot, e_half, e_held_thr,
                   site_body, site_pos, site_rot, o2b, o2g, part_ctr, part_half, clearance, motion_bound, screened):
    """:func:`_screened_clear`'s pass over every pose: forward kinematics on the model's bodies
    (joint types 0 fixed, 1 arm hinge of column ``b_jcol``, 2 finger slide), each geom's box in
    the world and the judged pairs' bounds. Returns (S,) bool; ``screened`` (S,) is set True
    where a pose's boxes were posed and bounded (False: proven clear by the motion bound).

    The motion bound (``motion_bound``): once a pose is screened clear, every judged pair has a
    proven slack there (its bound minus its threshold minus ``clearance``, > 0), per moving body
    box (the least over the proofs its box or geoms took part in) and for the held part. A later
    pose with the same held state is clear when no box can have moved by its slack: taking the
    arm from the screened pose ``q0`` to ``q`` one joint at a time from the base out, joint i
    turns the points below it about its axis by ``|q_i - q0_i|``, and a point at distance ``r``
    from a point of the axis moves by at most ``r |q_i - q0_i|``; that distance is the screened
    pose's own, since the joints above i (already moved) keep it and the joints below i are
    still at ``q0``. So a box (centre ``c``, half sizes ``h``) moves by at most ``sum_i |q_i -
    q0_i| (|c - a_i| + |h|)`` over the hinges ``i`` at or above its body (``a_i`` their anchors at
    the screened pose); the environment does not move, the part only when held (then a pair of
    a body and the part may close by both motions). The fingers' opening is fixed per held
    state. A pose cleared so has every judged pair's distance above its threshold plus
    ``clearance``, as a screened one has."""
    n, nb, ng, ne, nu = q.shape[0], b_parent.shape[0], g_body.shape[0], e_ctr.shape[0], u_body.shape[0]
    nq = q.shape[1]
    ok = np.ones(n, dtype=np.bool_)
    u_ok = np.ones(nu, dtype=np.bool_)
    # per body box: 1 a geom of it is judged against the part at every pose, 2 before the close only
    u_part = np.zeros(nu, dtype=np.int64)
    for g in range(ng):
        if g_moving[g] and g_part_test[g] > 0:
            u = g_union[g]
            u_part[u] = 1 if (g_part_test[g] == 1 or u_part[u] == 1) else 2
    u_part_ok = np.zeros(nu, dtype=np.bool_)
    # the motion bound's tables: the body of each arm hinge, which hinges move each body box and
    # the TCP (the held part), and the screened pose's per-box lever arms and slacks
    j_body = np.full(nq, -1, np.int64)
    for b in range(nb):
        if b_jtype[b] == 1:
            j_body[b_jcol[b]] = b
    u_anc = np.zeros((nu, nq), dtype=np.bool_)
    for u in range(nu):
        b = u_body[u]
        while b >= 0:
            if b_jtype[b] == 1:
                u_anc[u, b_jcol[b]] = True
            b = b_parent[b]
    p_anc = np.zeros(nq, dtype=np.bool_)
    b = site_body
    while b >= 0:
        if b_jtype[b] == 1:
            p_anc[b_jcol[b]] = True
        b = b_parent[b]
    u_rad = np.empty(nu)
    for u in range(nu):
        u_rad[u] = np.sqrt(u_half[u, 0] ** 2 + u_half[u, 1] ** 2 + u_half[u, 2] ** 2)
    p_rad = np.sqrt(part_half[0] ** 2 + part_half[1] ** 2 + part_half[2] ** 2)
    lever = np.zeros((nu, nq))
    p_lever = np.zeros(nq)
    slack = np.empty(nu)  # the reference pose's, and this pose's (kept only when it is clear)
    cur = np.empty(nu)
    u_gc = np.empty((nu, 3))
    ref = -1  # the last pose screened clear (its tables above), none yet
    ref_held = False
    p_slack = np.inf
    p_cur = np.inf
    wr = np.empty((nb, 3, 3))
    wp = np.empty((nb, 3))
    jr = np.empty((3, 3))
    gc, gr = np.empty(3), np.empty((3, 3))
    pr, pp = np.empty((3, 3)), np.empty(3)
    ra, jra, nr = np.empty(3), np.empty(3), np.empty((3, 3))
    tp, tr, pc, cab = np.empty(3), np.empty((3, 3)), np.empty(3), np.empty((3, 3))
    for s in range(n):
        if motion_bound and ref >= 0 and held[s] == ref_held:
            d_p = 0.0
            if held[s]:
                for i in range(nq):
                    d_p += abs(q[s, i] - q[ref, i]) * p_lever[i]
            moved_clear = d_p < p_slack - _BOUND_EPS_M
            for u in range(nu):
                if not moved_clear:
                    break
                d_u = 0.0
                for i in range(nq):
                    d_u += abs(q[s, i] - q[ref, i]) * lever[u, i]
                moved_clear = d_u + d_p < slack[u] - _BOUND_EPS_M
            if moved_clear:
                screened[s] = False
                ok[s] = True
                continue
        screened[s] = True
        for b in range(nb):
            par = b_parent[b]
            if par < 0:
                for i in range(3):
                    wp[b, i] = b_pos[b, i]
                    for j in range(3):
                        wr[b, i, j] = b_rot[b, i, j]
            else:
                for i in range(3):
                    wp[b, i] = wp[par, i] + wr[par, i, 0] * b_pos[b, 0] + wr[par, i, 1] * b_pos[b, 1] + wr[par, i, 2] * b_pos[b, 2]
                    for j in range(3):
                        wr[b, i, j] = wr[par, i, 0] * b_rot[b, 0, j] + wr[par, i, 1] * b_rot[b, 1, j] + wr[par, i, 2] * b_rot[b, 2, j]
            jt = b_jtype[b]
            if jt == 1:
                ax = b_axis[b]
                th = q[s, b_jcol[b]]
                sn, cs = np.sin(th), np.cos(th)
                # Rodrigues: I + sin K + (1 - cos) K^2
                kx, ky, kz = ax[0], ax[1], ax[2]
                jr[0, 0] = cs + kx * kx * (1 - cs)
                jr[0, 1] = kx * ky * (1 - cs) - kz * sn
                jr[0, 2] = kx * kz * (1 - cs) + ky * sn
                jr[1, 0] = ky * kx * (1 - cs) + kz * sn
                jr[1, 1] = cs + ky * ky * (1 - cs)
                jr[1, 2] = ky * kz * (1 - cs) - kx * sn
                jr[2, 0] = kz * kx * (1 - cs) - ky * sn
                jr[2, 1] = kz * ky * (1 - cs) + kx * sn
                jr[2, 2] = cs + kz * kz * (1 - cs)
                an = b_anchor[b]
                # position: p + R a - R jr a ; rotation: R jr
                for i in range(3):
                    jra[i] = jr[i, 0] * an[0] + jr[i, 1] * an[1] + jr[i, 2] * an[2]
                for i in range(3):
                    ra[i] = wr[b, i, 0] * (an[0] - jra[0]) + wr[b, i, 1] * (an[1] - jra[1]) + wr[b, i, 2] * (an[2] - jra[2])
                for i in range(3):
                    for j in range(3):
                        nr[i, j] = wr[b, i, 0] * jr[0, j] + wr[b, i, 1] * jr[1, j] + wr[b, i, 2] * jr[2, j]
                for i in range(3):
                    wp[b, i] += ra[i]
                    for j in range(3):
                        wr[b, i, j] = nr[i, j]
            elif jt == 2:
                d = closed_half if held[s] else open_half
                ax = b_axis[b]
                for i in range(3):
                    wp[b, i] += (wr[b, i, 0] * ax[0] + wr[b, i, 1] * ax[1] + wr[b, i, 2] * ax[2]) * d
        # the part's box: localised before the close, with the TCP after it
        if held[s]:
            sb = site_body
            for i in range(3):
                tp[i] = wp[sb, i] + wr[sb, i, 0] * site_pos[0] + wr[sb, i, 1] * site_pos[1] + wr[sb, i, 2] * site_pos[2]
                for j in range(3):
                    tr[i, j] = wr[sb, i, 0] * site_rot[0, j] + wr[sb, i, 1] * site_rot[1, j] + wr[sb, i, 2] * site_rot[2, j]
            for i in range(3):
                pp[i] = tp[i] + tr[i, 0] * o2g[0, 3] + tr[i, 1] * o2g[1, 3] + tr[i, 2] * o2g[2, 3]
                for j in range(3):
                    pr[i, j] = tr[i, 0] * o2g[0, j] + tr[i, 1] * o2g[1, j] + tr[i, 2] * o2g[2, j]
        else:
            for i in range(3):
                pp[i] = o2b[i, 3]
                for j in range(3):
                    pr[i, j] = o2b[i, j]
        for i in range(3):
            pc[i] = pp[i] + pr[i, 0] * part_ctr[0] + pr[i, 1] * part_ctr[1] + pr[i, 2] * part_ctr[2]
        clear = True
        # slacks of this pose's proofs: per body box, and for the held part (against the
        # environment and the geoms welded to the world)
        for u in range(nu):
            cur[u] = np.inf
        p_cur = np.inf
        # the environment against each body's box around all its geoms first; a body whose box
        # is not clear is tested geom by geom
        for u in range(nu):
            b = u_body[u]
            for i in range(3):
                gc[i] = wp[b, i] + wr[b, i, 0] * u_ctr[u, 0] + wr[b, i, 1] * u_ctr[u, 1] + wr[b, i, 2] * u_ctr[u, 2]
                u_gc[u, i] = gc[i]
                for j in range(3):
                    gr[i, j] = wr[b, i, 0] * u_rot[u, 0, j] + wr[b, i, 1] * u_rot[u, 1, j] + wr[b, i, 2] * u_rot[u, 2, j]
            u_ok[u] = True
            su = np.inf
            for e in range(ne):
                gap = _box_gap(gc, gr, u_half[u], e_ctr[e], e_rot[e], e_half[e], cab)
                if gap <= clearance:
                    u_ok[u] = False
                    break
                su = min(su, gap - clearance)
            if u_ok[u]:
                cur[u] = su
            # and against the part, when one of its geoms is judged against it at this pose: a
            # body box clear of the part's box bounds every geom box inside it (one bound
            # instead of one per geom)
            u_part_ok[u] = False
            if u_part[u] == 1 or (u_part[u] == 2 and not held[s]):
                gap = _box_gap(gc, gr, u_half[u], pc, pr, part_half, cab)
                u_part_ok[u] = gap > clearance
                if u_part_ok[u]:
                    cur[u] = min(cur[u], gap - clearance)
        for g in range(ng):
            env_test = g_moving[g] and not u_ok[g_union[g]]
            part_test = g_part_test[g] == 1 or (g_part_test[g] == 2 and not held[s])
            if part_test and g_moving[g] and u_part_ok[g_union[g]]:
                part_test = False
            if not (env_test or part_test):
                continue
            b = g_body[g]
            for i in range(3):
                gc[i] = wp[b, i] + wr[b, i, 0] * g_ctr[g, 0] + wr[b, i, 1] * g_ctr[g, 1] + wr[b, i, 2] * g_ctr[g, 2]
                for j in range(3):
                    gr[i, j] = wr[b, i, 0] * g_rot[g, 0, j] + wr[b, i, 1] * g_rot[g, 1, j] + wr[b, i, 2] * g_rot[g, 2, j]
            if env_test:
                for e in range(ne):
                    gap = _box_gap(gc, gr, g_half[g], e_ctr[e], e_rot[e], e_half[e], cab)
                    if gap <= clearance:
                        clear = False
                        break
                    cur[g_union[g]] = min(cur[g_union[g]], gap - clearance)
            if clear and part_test:
                gap = _box_gap(gc, gr, g_half[g], pc, pr, part_half, cab)
                if gap <= clearance:
                    clear = False
                elif g_moving[g]:
                    cur[g_union[g]] = min(cur[g_union[g]], gap - clearance)
                elif held[s]:
                    p_cur = min(p_cur, gap - clearance)  # welded to the world: only the part moves
            if not clear:
                break
        if clear and held[s]:
            for e in range(ne):
                gap = _box_gap(pc, pr, part_half, e_ctr[e], e_rot[e], e_half[e], cab)
                if gap <= e_held_thr[e] + clearance:
                    clear = False
                    break
                p_cur = min(p_cur, gap - e_held_thr[e] - clearance)
        ok[s] = clear
        if clear and motion_bound:
            # this pose is the reference of the motion bound: its hinges' anchors and the lever
            # arms of the body boxes (and of the held part) about them
            for i in range(nq):
                jb = j_body[i]
                if jb < 0:  # a column no hinge reads moves nothing
                    for u in range(nu):
                        lever[u, i] = 0.0
                    p_lever[i] = 0.0
                    continue
                an = b_anchor[jb]
                for k in range(3):
                    ra[k] = wp[jb, k] + wr[jb, k, 0] * an[0] + wr[jb, k, 1] * an[1] + wr[jb, k, 2] * an[2]
                for u in range(nu):
                    if u_anc[u, i]:
                        lever[u, i] = np.sqrt((u_gc[u, 0] - ra[0]) ** 2 + (u_gc[u, 1] - ra[1]) ** 2
                                              + (u_gc[u, 2] - ra[2]) ** 2) + u_rad[u]
                    else:
                        lever[u, i] = 0.0
                if held[s] and p_anc[i]:
                    p_lever[i] = np.sqrt((pc[0] - ra[0]) ** 2 + (pc[1] - ra[1]) ** 2 + (pc[2] - ra[2]) ** 2) + p_rad
                else:
                    p_lever[i] = 0.0
            ref, ref_held = s, held[s]
            for u in range(nu):
                slack[u] = cur[u]
            p_slack = p_cur
    return ok


def _screened_clear(sim, positions: np.ndarray, held: np.ndarray, open_half: float, closed_half: float,
                    object2base: np.ndarray, object2gripper: np.ndarray, part_table_tolerance: float,
                    clearance: float, motion_bound: bool = True, stats: dict | None = None):
    """Which poses are provably free of every judged collision (S,) bool, from bounding boxes:
    the arm's forward kinematics for all poses at once on the model's own bodies and joints,
    each geom's box in the world, and per judged pair a lower bound on its distance
    (:func:`box_gap`): robot geom vs environment, arm link / palm / flange vs the part, the held
    part vs the environment. A pose whose every bound exceeds its pair's threshold (0, or
    ``-part_table_tolerance`` for the held part on the table) by ``clearance`` cannot collide; the
    others are checked by MuJoCo as they are. None: the model cannot be screened.

    Pairs that keep their distance are bounded once instead: a geom welded to the world (the
    base) is never paired with the environment by MuJoCo; once held, the part keeps its place
    against the palm and flange, bounded per part geom at the first held pose (if that bound
    does not clear them, no held pose is screened clear). ``motion_bound``: a pose the arm has
    not moved far enough from the last pose screened clear to close any pair's proven slack is
    clear without being posed (:func:`_screen_kernel`); ``stats``, when given, receives how many
    poses were posed and bounded (``screened``) and which (``screened_mask`` (S,) bool)."""
    sc = _screen_model(sim)
    if sc is None:
        return None
    k = sc["kernel"]
    held = np.ascontiguousarray(held, dtype=np.bool_)
    o2b = np.ascontiguousarray(object2base, float)
    o2g = np.ascontiguousarray(object2gripper, float)
    e_thr = np.array([-part_table_tolerance if g in sim._table else 0.0 for g in sc["env"]])
    q = np.ascontiguousarray(positions, float)
    screened = np.ones(len(q), dtype=np.bool_)
    ok = _screen_kernel(q, held, float(open_half), float(closed_half),
                        *k["bodies"], *k["geoms"], k["part_test"], *k["env"], e_thr, *k["site"], o2b, o2g,
                        *k["part"], float(clearance), bool(motion_bound), screened)
    if stats is not None:
        stats["screened"], stats["screened_mask"] = int(screened.sum()), screened
    if held.any() and len(k["rigid"]):
        # the palm and flange against each of the part's geoms, held (a fixed relative pose)
        worst = _rigid_worst(o2g, *k["part_boxes"], *k["rigid_boxes"])
        if not worst > clearance:
            ok &= ~held
    return ok


@njit(cache=True, nogil=True)
def _rigid_worst(o2tcp, p_ctr, p_rot, p_half, r_ctr, r_rot, r_half) -> float:
    """The smallest :func:`_box_gap` between the part's geom boxes (``p_*``, part frame), placed
    in the TCP frame by ``o2tcp`` (4, 4), and the rigid robot geom boxes (``r_*``, TCP frame)."""
    worst = np.inf
    pc, pr, cab = np.empty(3), np.empty((3, 3)), np.empty((3, 3))
    for g in range(p_ctr.shape[0]):
        for i in range(3):
            pc[i] = o2tcp[i, 0] * p_ctr[g, 0] + o2tcp[i, 1] * p_ctr[g, 1] + o2tcp[i, 2] * p_ctr[g, 2] + o2tcp[i, 3]
            for j in range(3):
                pr[i, j] = o2tcp[i, 0] * p_rot[g, 0, j] + o2tcp[i, 1] * p_rot[g, 1, j] + o2tcp[i, 2] * p_rot[g, 2, j]
        for r in range(r_ctr.shape[0]):
            worst = min(worst, _box_gap(r_ctr[r], r_rot[r], r_half[r], pc, pr, p_half[g], cab))
    return worst


def prepare(sim) -> None:
    """The check's per-model work, done at start-up rather than in the first job: the filtered
    model copies (:func:`_check_models`) and the screening's model (:func:`_screen_model`)."""
    _check_models(sim)
    _screen_model(sim)


def _warm_up() -> None:
    """Compile (or load from numba's on-disk cache) the check's kernels with the argument types
    the check passes, at import: no job compiles."""
    f, i, b = np.zeros((1, 3)), np.zeros(1, np.int64), np.zeros(1, np.bool_)
    r = np.zeros((1, 3, 3))
    _screen_kernel(np.zeros((1, 6)), b, 0.0, 0.0, i - 1, f, r, i, i, f, f,
                   i, f, r, f, b, i, i, f, r, f, i, f, r, f, np.zeros(1), 0, np.zeros(3), np.eye(3),
                   np.eye(4), np.eye(4), np.zeros(3), np.zeros(3), 0.0, True, np.ones(1, np.bool_))
    contacts = np.zeros(2, np.int32)  # MuJoCo's contact geom ids (copied contiguous)
    _first_judged_hit(contacts, contacts, np.zeros(2), np.zeros(1, np.int64), True, 0.0)
    _box_gap(np.zeros(3), np.eye(3), np.ones(3), np.ones(3), np.eye(3), np.ones(3), np.zeros((3, 3)))
    _rigid_worst(np.eye(4), f, r, f, f, r, f)


def first_collision(sim, traj, object2base: np.ndarray, gripper2object: np.ndarray, opening: float,
                    stride: int, part_table_tolerance: float, internal: bool = False,
                    screen_clearance: float | None = None) -> dict | None:
    """The first colliding sample of ``traj`` on ``sim``'s model (kinematic poses only), or None.

    The checked samples are every ``stride``-th one (and the last). With ``screen_clearance``
    they are first screened all at once (:func:`_screened_clear`: the arm's kinematics for
    every pose in one pass, a lower bound on each judged pair's distance from the geoms'
    bounding boxes); MuJoCo collides only the poses the screening cannot prove clear. A pose it
    proves clear has no judged pair nearer than its threshold, so the answer (first colliding
    sample and pair) is the one without screening.

    Parameters
    ----------
    sim : cell.physics.sim.PickSimulator
        Its model is used through filtered copies with scratch ``MjData`` (:func:`_check_models`;
        the simulation state is not touched).
    traj : JointTrajectory
    object2base : ndarray (4, 4)
        The localised part pose [m].
    gripper2object : ndarray (4, 4)
        The planned grasp.
    opening : float
        Planned opening [m].
    internal : bool
        Internal grasp (the fingers open against a bore).
    stride : int
        Check every ``stride``-th sample (and the last).
    screen_clearance : float or None
        A pose is screened clear when every bound exceeds its threshold by this [m]; None: no
        screening (every checked pose collided by MuJoCo).

    Returns
    -------
    dict or None
        ``{"index", "segment", "time_s", "pair": [geom, geom], "depth_mm"}``.
    """
    mj, m, c = sim.mj, sim.model, sim.cell
    (m_pre, d_pre), (m_post, d_post) = _check_models(sim)
    close = min((e.index for e in traj.gripper_events if e.action == "close"), default=len(traj.positions))
    g = sim.gripper
    lo, hi = g.d_min / 2, g.d_max / 2
    # open as the physics gripper opens before the close; at the planned opening once closed
    open_half, closed_half = sim.open_half(opening, internal), float(np.clip(opening / 2, lo, hi))
    # geom id -> group, as lookup tables: the contact list is tested with array masks per pose
    # (a Python loop over the contacts was 60 % of this check's time)
    def member(ids):
        out = np.zeros(m.ngeom, dtype=bool)
        out[list(ids)] = True
        return out

    robot, arm_or_palm = member(sim._robot), member(sim._arm_or_palm)
    table, part, obstacle = member(sim._table), member(sim._part), member(sim.cell.geoms["obstacle"])
    env = table | obstacle
    flags = (env * _ENV + table * _TABLE + obstacle * _OBSTACLE + part * _PART + robot * _ROBOT
             + arm_or_palm * _ARM_OR_PALM).astype(np.int64)
    object2gripper = invert_transform(gripper2object)

    def segment_of(k: int):
        return next((name for name, a_, b_ in traj.segments if a_ <= k < b_), None)

    idx = list(range(0, len(traj.positions), max(1, stride)))
    if idx[-1] != len(traj.positions) - 1:
        idx.append(len(traj.positions) - 1)
    # Per pose only the arm joints change (and, once held, the part): everything else of qpos is
    # set once per model, and the part's pose after the close is composed by MuJoCo's own pose
    # arithmetic (the Python work per pose was most of this check's time).
    a = c.part_qpos
    arm = _as_slice(c.arm_qpos)
    q = np.zeros(4)
    mj.mju_mat2Quat(q, np.ascontiguousarray(object2base[:3, :3]).ravel())
    o2g_pos = np.ascontiguousarray(object2gripper[:3, 3])
    o2g_quat = np.zeros(4)
    mj.mju_mat2Quat(o2g_quat, np.ascontiguousarray(object2gripper[:3, :3]).ravel())
    for d_, half, held_ in ((d_pre, open_half, False), (d_post, closed_half, True)):
        d_.qpos[:] = m.qpos0
        d_.qpos[c.finger_qpos] = half
        if not held_:
            d_.qpos[a:a + 3], d_.qpos[a + 3:a + 7] = object2base[:3, 3], q
    s_ = c.tcp_site
    tcp_quat, part_pos, part_quat = np.zeros(4), np.zeros(3), np.zeros(4)
    positions = traj.positions

    def collide(k: int, held: bool):
        mm, d = (m_post, d_post) if held else (m_pre, d_pre)
        d.qpos[arm] = positions[k]
        if held:
            # the part's pose follows the TCP: forward kinematics first, then place the part
            mj.mj_kinematics(mm, d)
            mj.mju_mat2Quat(tcp_quat, d.site_xmat[s_])
            mj.mju_mulPose(part_pos, part_quat, d.site_xpos[s_], tcp_quat, o2g_pos, o2g_quat)
            d.qpos[a:a + 3], d.qpos[a + 3:a + 7] = part_pos, part_quat
        mj.mj_kinematics(mm, d)
        mj.mj_collision(mm, d)
        return d

    def first_hit(k: int, held: bool):
        d = collide(k, held)
        if d.ncon == 0:  # the usual case: the filtered models list only candidate collisions
            return None
        # contiguous copies: MuJoCo's contact fields are strided views (and one contact is
        # contiguous), one layout for the compiled rule whatever the count
        g1, g2 = np.ascontiguousarray(d.contact.geom1[:d.ncon]), np.ascontiguousarray(d.contact.geom2[:d.ncon])
        dist = np.ascontiguousarray(d.contact.dist[:d.ncon])
        i = int(_first_judged_hit(g1, g2, dist, flags, bool(held), float(part_table_tolerance)))
        if i >= 0:
            names = [mj.mj_id2name(m, mj.mjtObj.mjOBJ_GEOM, int(x)) for x in (g1[i], g2[i])]
            return {"index": int(k), "segment": segment_of(k), "time_s": k * traj.dt, "pair": names,
                    "depth_mm": -1000.0 * float(dist[i])}
        return None

    clear = None
    if screen_clearance is not None:
        held_of = np.asarray(idx) >= close
        clear = _screened_clear(sim, np.asarray(positions, float)[idx], held_of, open_half, closed_half,
                                np.asarray(object2base, float), object2gripper, part_table_tolerance,
                                float(screen_clearance))
    for i, k in enumerate(idx):
        if clear is not None and clear[i]:
            continue
        hit = first_hit(k, k >= close)
        if hit is not None:
            return hit
    return None


def checked_grasp_motion(planner, sim, loc, grasp, stride: int, part_table_tolerance: float):
    """The service's trajectory stage (:meth:`PipelineCell.trajectory`) with :func:`first_collision`
    on ``sim``'s model as the cell's ``path_check``: the first arm branch x rotation sense whose
    whole trajectory is clear wins.

    Parameters
    ----------
    planner : cell.physics.pick.ServicePlanner
    sim : PickSimulator
    loc : Localisation
    grasp : Grasp

    Returns
    -------
    (JointTrajectory, list of dict)
        The trajectory and the rejected candidates before it (``branch``, ``rotation``, the hit).

    Raises
    ------
    ArmPathCollision
        Every plannable candidate collides (the job is refused before any motion).
    CartesianPathInfeasible, UnreachablePose
        The motion stage's own refusals (nothing plannable at all).
    """
    from cell.pipeline.pipeline import _quiet_context

    cell = planner.cell

    def check(object_id, traj, object2base, gripper2object, opening, internal):
        return first_collision(sim, traj, object2base, gripper2object, opening, stride,
                               part_table_tolerance, internal, sim.cfg.path_check.screen_clearance_m)

    # the service's own trajectory stage, with this simulator's model as the cell's check
    saved, cell.path_check = cell.path_check, check
    try:
        traj = cell.trajectory(loc, grasp, _quiet_context("pick"))
    finally:
        cell.path_check = saved
    return traj, list(cell._traj_info["path_check"]["rejected"])

class CellPathChecker:
    """The arm-path check of a cell without a physics arm (the hardware cell): one kinematic
    model of the cell (arm, gripper, table, cell obstacles) per part, built at start-up (CoACD
    pieces cached), used by the trajectory stage as ``PipelineCell.path_check``.

    Parameters
    ----------
    cfg : PhysicsConfig
        ``files.physics`` (URDF, gripper model, ``path_check`` settings).
    gripper : cell.model.gripper.ParallelGripper
    table_z : float
        Table top in the robot base frame [m].
    meshes : dict of str -> trimesh.Trimesh
        The cell's parts (object frame [m]).
    """

    def __init__(self, cfg, gripper, table_z: float, meshes: dict):
        from .model import build_cell_model, part_spec
        from .sim import PickSimulator

        self.cfg = cfg
        self._sims = {name: PickSimulator(build_cell_model(cfg, gripper, table_z, part_spec(name, mesh, cfg),
                                                            cfg.obstacles), cfg, gripper)
                      for name, mesh in meshes.items()}
        for sim in self._sims.values():
            prepare(sim)

    def __call__(self, object_id: str, traj, object2base: np.ndarray, gripper2object: np.ndarray,
                 opening: float, internal: bool = False) -> dict | None:
        pc = self.cfg.path_check
        return first_collision(self._sims[object_id], traj, object2base, gripper2object, opening,
                               pc.stride, pc.part_table_tolerance, internal, pc.screen_clearance_m)


_warm_up()
