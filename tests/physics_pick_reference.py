"""The step-by-step reference of ``PickSimulator.run_pick`` (tests/test_physics_pick_lean.py):
the pick loop of main 13f7eda before session 19 trimmed its Python (a ctrl write through
``d.ctrl`` and a ``self.mj.mj_step`` look-up per physics step, the contact flags of a cycle
from a Python loop over the contacts and the geoms' role bits, the part speed per cycle)."""
from __future__ import annotations

import time

import numpy as np

from cell.physics.sim import (_ARM_PALM, _ENV, _F1, _F2, _PART, _ROBOT, _TABLE, POST_SEGMENTS_RUN, HeldResult,
                              PhysicsError, _rot_angle_deg)
from cell.transforms import invert_transform


def _contacts_by_role(sim) -> dict:
    """The current contacts' flags, one contact at a time from the two geoms' role bits."""
    m, d, role = sim.model, sim.data, sim._role
    out = {"f1": False, "f2": False, "part_table": False, "robot_table_n": 0.0, "arm_part": False, "depth": 0.0}
    f6 = np.zeros(6)
    for i in range(d.ncon):
        a, b = int(d.contact.geom[i, 0]), int(d.contact.geom[i, 1])
        ra, rb = int(role[a]), int(role[b])
        out["depth"] = max(out["depth"], -float(d.contact.dist[i]))
        if ra & _PART or rb & _PART:
            other = rb if ra & _PART else ra
            out["f1"] |= bool(other & _F1)
            out["f2"] |= bool(other & _F2)
            out["part_table"] |= bool(other & _TABLE)
            out["arm_part"] |= bool(other & _ARM_PALM)
        elif (ra & _ENV and rb & _ROBOT) or (rb & _ENV and ra & _ROBOT):
            sim.mj.mj_contactForce(m, d, i, f6)
            if abs(float(f6[0])) > out["robot_table_n"]:
                out["robot_table_n"] = abs(float(f6[0]))
                env_a = bool(ra & _ENV)
                out["robot_table_geom"] = sim.mj.mj_id2name(m, sim.mj.mjtObj.mjOBJ_GEOM, b if env_a else a)
                out["robot_env_geom"] = sim.mj.mj_id2name(m, sim.mj.mjtObj.mjOBJ_GEOM, a if env_a else b)
    return out


def run_pick_stepwise(self, traj, opening: float, internal: bool = False) -> HeldResult:
    """``PickSimulator.run_pick`` as it was before session 19's lean loop (main 13f7eda), the
    contacts classified one by one from the geoms' roles: the step-by-step reference the lean
    loop must equal bit for bit (``self`` is the simulator)."""
    t_wall, t_cpu = time.perf_counter(), time.process_time()
    m, d, c, ev, gc = self.model, self.data, self.cell, self.cfg.evaluate, self.cfg.gripper
    seg = {name: (a, b) for name, a, b in traj.segments}
    missing = [s for s in POST_SEGMENTS_RUN if s not in seg]
    if missing:
        raise PhysicsError(f"trajectory lacks segments {missing} (has {list(seg)})")
    end_k = seg["rotate"][1] - 1
    lift_end = seg["lift"][1] - 1
    grasp_end = seg["grasp"][1] - 1
    events = {e.index: e.action for e in traj.gripper_events}
    close_k = min((i for i, a in events.items() if a == "close"), default=None)
    if close_k is None:
        raise PhysicsError("trajectory has no close event")
    lo, hi = self.gripper.d_min / 2, self.gripper.d_max / 2
    open_half = self.open_half(opening, internal)
    close_target = hi + gc.close_overtravel if internal else lo - gc.close_overtravel
    pos, vel = np.asarray(traj.positions), np.asarray(traj.velocities)
    nsub = max(1, int(round(traj.dt / m.opt.timestep)))
    h = m.opt.timestep
    log: list = []
    rest = self.rest_object2base if self.rest_object2base is not None else self.object2base()
    d.ctrl[c.finger_act] = open_half
    d.qpos[c.finger_qpos] = open_half
    self.mj.mj_forward(m, d)
    # The wake guard (solver.pick_sleep): the resting part may sleep only while every robot
    # body is farther from it than sleep_wake_distance_m plus twice its travel in the last
    # cycle, checked every controller cycle (_robot_near_part). Then, or at the
    # close at the latest, sleeping is off for the rest of the pick: every contact with the
    # part is solved awake (session 16: a finger entering the bore of a *sleeping* part
    # knocked it 3.71 mm where the awake part moved 0.55 mm on the same trajectory).
    wake_m = self.cfg.solver.sleep_wake_distance_m
    guard = [self._sleeping_allowed(), None]  # on, the last check's state
    gate = self.sleep_gate
    if gate is not None:
        sm = gate["support_margin_m"]
        log.append((float(d.time), "sleep gate: {} table contacts, support margin {}: {}".format(
            gate["table_contacts"], "-" if sm is None else f"{1000 * sm:.1f} mm",
            "asleep until the wake guard" if gate["allowed"] else "awake")))
        self.sleep_gate = None

    def wake(why):
        self._sleep(False)
        guard[0] = False
        log.append((float(d.time), f"part woken ({why}); sleeping off for the rest of the pick"))

    def check():
        near, guard[1] = self._robot_near_part(wake_m, guard[1])
        if near:
            wake(f"a robot body within {1000 * wake_m:.0f} mm + twice its last cycle's travel")

    if guard[0]:
        check()
    flags = {"robot_table": False, "robot_table_before_close": False, "robot_table_after_close": False,
             "arm_part_before_close": False}
    depth, track, jl = 0.0, 0.0, False
    knock_m = knock_deg = 0.0
    grip2tcp = None
    held_lift = None
    slack = ev.joint_limit_slack

    # contact detection between meshes flickers from step to step: a finger counts as on the
    # part if it touched it within the last ``evaluate.held_window`` seconds
    window = max(1, int(round(ev.held_window / traj.dt)))
    last_touch = {"f1": -10**9, "f2": -10**9}
    cycle = [0]

    def held_now(cf):
        return (cycle[0] - last_touch["f1"] < window and cycle[0] - last_touch["f2"] < window
                and not cf["part_table"])

    vmax = [0.0]
    # the arm's position and velocity actuators as one slice of ctrl when they are contiguous
    # (one assignment per physics step instead of two fancy-indexed ones)
    arm_act = np.concatenate([c.arm_pos_act, c.arm_vel_act])
    if np.array_equal(arm_act, np.arange(arm_act[0], arm_act[0] + len(arm_act))):
        arm_act = slice(int(arm_act[0]), int(arm_act[0]) + len(arm_act))
    frac = (np.arange(nsub) / nsub)[:, None]
    n_hold = int(round(ev.hold_time / traj.dt))
    # measured joints and their setpoint per cycle, checked after the run
    q_seen = np.empty((end_k + n_hold, len(c.arm_qpos)))
    q_set = np.empty_like(q_seen)
    pd = c.part_dof

    # the setpoint at the start of each physics step, every cycle's at once: the implicit
    # servo reaches it at the step's end, so the arm is where the trajectory is at every cycle
    q0s, v0s = pos[:end_k, None, :], vel[:end_k, None, :]
    sps = np.concatenate([q0s + frac[None] * (pos[1:end_k + 1, None, :] - q0s),
                          v0s + frac[None] * (vel[1:end_k + 1, None, :] - v0s)], axis=2)

    def step_cycle(k_from, k_to):
        nonlocal depth
        q1 = pos[k_to]
        if k_from == k_to:
            d.ctrl[arm_act] = np.concatenate([pos[k_from], vel[k_from]])
            self.mj.mj_step(m, d, nsub)
        else:
            sp = sps[k_from]
            for j in range(nsub):
                d.ctrl[arm_act] = sp[j]
                self.mj.mj_step(m, d)
            if guard[0]:
                check()
        v = d.qvel[pd:pd + 3]
        vmax[0] = max(vmax[0], float(np.sqrt(v @ v)))
        q_seen[cycle[0]] = d.qpos[c.arm_qpos]
        q_set[cycle[0]] = q1
        cf = _contacts_by_role(self)
        depth = max(depth, cf["depth"])
        cycle[0] += 1
        for f in ("f1", "f2"):
            if cf[f]:
                last_touch[f] = cycle[0]
        return cf

    def slip_now():
        if grip2tcp is None:
            return float("nan"), float("nan")
        now = invert_transform(self.tcp2base()) @ self.object2base()
        delta = invert_transform(grip2tcp) @ now
        return float(np.linalg.norm(now[:3, 3] - grip2tcp[:3, 3])), _rot_angle_deg(delta[:3, :3])

    # per-phase cost (HeldResult.timing): the clocks read at each segment's first cycle
    timing: dict = {}
    starts = {a: name for name, (a, b) in seg.items() if name in POST_SEGMENTS_RUN}
    mark = [None, 0, 0.0, 0.0]  # phase, its first cycle, wall, thread CPU at its start

    def phase(name):
        w, cp = time.perf_counter(), time.thread_time()
        if mark[0] is not None:
            n = cycle[0] - mark[1]
            timing[mark[0]] = {"sim_s": round(n * traj.dt, 4), "steps": n * nsub,
                               "wall_s": round(w - mark[2], 4), "cpu_s": round(cp - mark[3], 4)}
        mark[:] = [name, cycle[0], w, cp]

    cf = _contacts_by_role(self)
    for k in range(0, end_k):
        if k in starts:
            phase(starts[k])
        act = events.get(k)
        if act == "open":
            d.ctrl[c.finger_act] = open_half
        elif act == "close":
            if guard[0]:
                wake("the close")
            d.ctrl[c.finger_act] = close_target
            p = invert_transform(rest) @ self.object2base()
            knock_m, knock_deg = float(np.linalg.norm(p[:3, 3])), _rot_angle_deg(p[:3, :3])
            log.append((k * traj.dt, "close"))
        cf = step_cycle(k, k + 1)
        before_close = k + 1 <= close_k
        if cf["robot_table_n"] > ev.table_contact_force:
            if not flags["robot_table"]:
                log.append(((k + 1) * traj.dt, f"{cf.get('robot_table_geom')} on {cf.get('robot_env_geom')} "
                                               f"({cf['robot_table_n']:.1f} N)"))
            flags["robot_table"] = True
            flags["robot_table_before_close" if before_close else "robot_table_after_close"] = True
        if before_close and cf["arm_part"]:
            flags["arm_part_before_close"] = True
        if k + 1 == grasp_end:
            grip2tcp = invert_transform(self.tcp2base()) @ self.object2base()
        if k + 1 == lift_end:
            held_lift = held_now(cf)
            log.append(((k + 1) * traj.dt, f"lifted: held {held_lift}, slip {1000 * slip_now()[0]:.1f} mm"))
    log.append((end_k * traj.dt, "rotated: slip {:.1f} mm {:.1f} deg".format(1000 * slip_now()[0], slip_now()[1])))
    if guard[0]:  # no close before the hold (not planned so): never hold a sleeping part
        wake("the hold")
    # hold at the last rotate setpoint
    phase("hold")
    for _ in range(n_hold):
        cf = step_cycle(end_k, end_k)
        if cf["robot_table_n"] > ev.table_contact_force:
            flags["robot_table"] = flags["robot_table_after_close"] = True
    phase(None)
    held = held_now(cf)
    slip_m, slip_deg = slip_now()
    qs, qt = q_seen[:cycle[0]], q_set[:cycle[0]]
    track = float(np.max(np.abs(qs - qt))) if len(qs) else 0.0
    jl = bool(np.any(qs < c.joint_lower - slack) or np.any(qs > c.joint_upper + slack))
    log.append((end_k * traj.dt + ev.hold_time, f"after rotate + hold: held {held}, slip {1000 * slip_m:.1f} mm "
                                                f"{slip_deg:.1f} deg"))
    # precedence follows time: before the close, then lift, rotation, whole-run checks; a
    # failed solve (the part flung faster than anything in the cell moves it) voids them all
    if vmax[0] > ev.unstable_speed:
        reason = "physics_unstable"
        log.append((float(d.time), f"part speed {vmax[0]:.1f} m/s > {ev.unstable_speed} m/s: the solve failed"))
    elif flags["robot_table_before_close"]:
        reason = "arm_collision"
    elif knock_m > ev.knock_m or knock_deg > ev.knock_deg:
        reason = "knocked_before_close"
    elif not held_lift:
        reason = "dropped_on_lift"
    elif not held:
        reason = "dropped_on_rotate"
    elif flags["robot_table_after_close"]:
        reason = "arm_collision"
    elif jl:
        reason = "joint_limit"
    elif not (slip_m <= ev.slip_max_m and slip_deg <= ev.slip_max_deg):
        reason = "slipped"
    else:
        reason = None
    contacts = {"robot_table": flags["robot_table"], "robot_table_before_close": flags["robot_table_before_close"],
                "arm_part_before_close": flags["arm_part_before_close"],
                "fingers_on_part": [bool(cycle[0] - last_touch[f] < window) for f in ("f1", "f2")], "part_on_table": bool(cf["part_table"])}
    return HeldResult(success=reason is None, reason=reason, held=bool(held), held_after_lift=bool(held_lift),
                      slip_m=slip_m, slip_deg=slip_deg, knock_m=knock_m, knock_deg=knock_deg,
                      contacts=contacts, penetration_m=depth, penetration=bool(depth > ev.penetration_m),
                      joint_limit_exceeded=bool(jl), tracking_error_rad=track, sim_time_s=float(d.time),
                      wall_time_s=time.perf_counter() - t_wall, cpu_time_s=time.process_time() - t_cpu,
                      events=log, timing=timing)
