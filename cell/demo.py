"""``cell demo``: plan a grasp on the built-in mug from the built-in hand demonstration, print
the result and write a PNG (paper Figs. 8-11 style)."""

from __future__ import annotations

import json
import time

import numpy as np
from cell.config import CELL_YAML
from cell.configs import load_all


def run_demo(png: str) -> int:
    from .builtin import builtin_demo_landmarks, make_mug_mesh
    from .grasp.isf import approach_error_deg, plan_lfd
    from .grasp.render import render_grasp
    from .grasp.skill import skill_from_hand
    from .model.object import ObjectModel

    cfg = load_all(CELL_YAML).planner
    gripper = load_all(CELL_YAML).gripper
    obj = ObjectModel.from_trimesh(make_mug_mesh(), "builtin_mug", load_all(CELL_YAML).planner.object_sampling)
    landmarks, hand, _ = builtin_demo_landmarks()
    t0 = time.perf_counter()
    skill = skill_from_hand(obj, landmarks, hand, gripper.d1, gripper.d2)
    res = plan_lfd(obj, gripper, skill, cfg)
    elapsed = time.perf_counter() - t0
    out = res.to_dict(gripper)
    out.update({"object": obj.name, "demo": "builtin_mug_side_pinch", "handedness": hand,
                "contact_points": int(len(skill.contact_indices)),
                "approach_error_deg": approach_error_deg(res, skill), "time_s": elapsed})
    print(json.dumps(out, indent=1))
    path = render_grasp(png, obj, gripper, res.gripper2object, res.opening, skill,
                        title=f"built-in mug, LfD-ISF: E_total {res.E_total_mm:.2f} mm, opening {res.opening * 1e3:.1f} mm")
    print(f"grasp: opening {res.opening * 1e3:.1f} mm, E_total {res.E_total_mm:.2f} mm, "
          f"approach error {out['approach_error_deg']:.2f} deg, {elapsed * 1e3:.1f} ms; picture {path}")
    return 0 if np.isfinite(res.E_total_mm) else 1
