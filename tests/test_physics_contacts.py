"""The physics cell's per-cycle contact classification (``PickSimulator._contacts``, one geom-pair
table look-up since session 12) gives, on random poses of the arm, fingers and part, the flags a
contact-by-contact reading of the geom names gives: a finger on the part, the part on the table,
an arm link / the palm on the part, and the largest robot-on-table force with its geom names."""

from __future__ import annotations

import numpy as np

from cell.config import CELL_YAML
from cell.configs import load_all

TABLE_Z = -0.33


def _by_name(sim) -> dict:
    """The flags from the contact list, one contact at a time, by geom name."""
    mj, m, d = sim.mj, sim.model, sim.data
    name = lambda g: mj.mj_id2name(m, mj.mjtObj.mjOBJ_GEOM, int(g)) or ""  # noqa: E731
    out = {"f1": False, "f2": False, "part_table": False, "arm_part": False, "robot_table_n": 0.0,
           "depth": 0.0, "geoms": None}
    f6 = np.zeros(6)
    for i in range(d.ncon):
        c = d.contact[i]
        a, b = name(c.geom[0]), name(c.geom[1])
        out["depth"] = max(out["depth"], -float(c.dist))
        if a.startswith("part/") or b.startswith("part/"):
            other = b if a.startswith("part/") else a
            out["f1"] |= other.startswith("robot/finger1")
            out["f2"] |= other.startswith("robot/finger2")
            out["part_table"] |= other == "table"
            out["arm_part"] |= other.startswith("robot/") and not other.startswith("robot/finger")
            continue
        env = [n for n in (a, b) if n == "table" or n.startswith("obstacle/")]
        robot = [n for n in (a, b) if n.startswith("robot/")]
        if env and robot:
            mj.mj_contactForce(m, d, i, f6)
            if abs(f6[0]) > out["robot_table_n"]:
                out["robot_table_n"], out["geoms"] = abs(float(f6[0])), (robot[0], env[0])
    return out


def test_contact_flags_match_a_contact_by_contact_reading():
    from cell.builtin import make_box_part_mesh
    from cell.physics.config import ObstacleConfig
    from cell.physics.model import build_cell_model, part_spec
    from cell.physics.sim import PickSimulator

    configs = load_all(CELL_YAML)
    cfg, gripper = configs.physics, configs.gripper
    obstacle = ObstacleConfig("fixture", (0.45, 0.0, TABLE_Z + 0.05), (0.1, 0.1, 0.1), (0.0, 0.0, 0.0))
    sim = PickSimulator(build_cell_model(cfg, gripper, TABLE_Z, part_spec("builtin_box", make_box_part_mesh(), cfg),
                                         [obstacle]), cfg, gripper)
    mj, m, d, c = sim.mj, sim.model, sim.data, sim.cell
    rng = np.random.default_rng(5)
    seen = {"f1": 0, "f2": 0, "part_table": 0, "arm_part": 0, "hit": 0, "none": 0}
    for _ in range(400):
        d.qpos[:] = m.qpos0
        d.qpos[c.arm_qpos] = rng.uniform(c.joint_lower, c.joint_upper) * 0.8
        d.qpos[c.finger_qpos] = rng.uniform(gripper.d_min / 2, gripper.d_max / 2)
        mj.mj_kinematics(m, d)
        # the part near the TCP or on the table, randomly turned
        tcp = d.site_xpos[c.tcp_site].copy()
        at = tcp + rng.normal(scale=0.03, size=3) if rng.random() < 0.7 else np.array([0.45, 0.0, TABLE_Z + 0.01])
        q = rng.normal(size=4)
        d.qpos[c.part_qpos:c.part_qpos + 3], d.qpos[c.part_qpos + 3:c.part_qpos + 7] = at, q / np.linalg.norm(q)
        mj.mj_forward(m, d)
        got, want = sim._contacts(), _by_name(sim)
        for k in ("f1", "f2", "part_table", "arm_part"):
            assert got[k] == want[k], (k, got, want)
            seen[k] += got[k]
        assert got["depth"] == want["depth"] or (d.ncon == 0 and got["depth"] == 0.0)
        assert got["robot_table_n"] == want["robot_table_n"]
        if want["geoms"] is not None:
            assert (got["robot_table_geom"], got["robot_env_geom"]) == want["geoms"]
            seen["hit"] += 1
        seen["none"] += d.ncon == 0
    # the random poses exercised every flag (else the comparison would be vacuous)
    assert min(seen[k] for k in ("f1", "f2", "part_table", "arm_part", "hit", "none")) >= 5, seen
