"""Each fact has one key (issue 15): no number is defined twice across the config files.

The check walks every YAML file under ``config/`` and ``docker/`` and fails when

(a) the same key name holds a number (or a list of numbers) in two places -- two files, or two
    sections of one file -- unless that key name is listed in ``REPEATS`` with the exact places
    and the reason they are different facts;
(b) a known fact (the control cycle, the J2/J3 coupling, the table height, the part placement)
    is set more than once, under any of its names;
(c) a variant file (``extends: base.yaml``) restates a value of its base unchanged (a mirror).

A fact one file owns and another subsystem needs is passed in by the loader
(``cell.configs.load_all``), never written twice.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import yaml

from cell.config import CELL_YAML
from cell.configs import load_all

ROOT = Path(__file__).resolve().parents[1]

# Known facts: each group is one fact, whatever the key is called; it may be set once.
FACTS = {
    "control cycle": {"cycle_s", "cycle_ms", "dt", "cycle", "period_s"},
    "FANUC J2/J3 coupling": {"j23_factor"},
    "table height": {"table_z"},
    "nominal part placement": {"part_pose"},
}

# Key names that hold different facts in different places: {name: (places, reason)}.
# A new place for one of these names fails until it is added here with its reason.
REPEATS: dict[str, tuple[set[str], str]] = {
    "max_outward_m": ({"physics.yaml:decomposition.max_outward_m", "physics.yaml:face_slab.max_outward_m"},
                      "how far CoACD's pieces may lie outside the mesh (2 mm), and how much farther out a merged "
                      "face slab may reach than the slabs it joins (0.05 mm)"),
    "samples": ({"perception.yaml:localisation.axis_turns.samples", "physics.yaml:face_slab.samples"},
                "model points of the revolute-axis fit, and surface points of a merged face slab checked against "
                "the mesh"),
    "max_faces": ({"physics.yaml:decomposition.max_faces", "physics.yaml:decomposition.overrides.tless_.max_faces"},
                  "the CoACD face budget of every part, and the T-LESS family's own"),
    "threshold": ({"physics.yaml:decomposition.threshold", "physics.yaml:decomposition.overrides.tless_.threshold"},
                  "the CoACD concavity threshold of every part, and the T-LESS family's own"),
    "max_refinements": ({"physics.yaml:decomposition.max_refinements",
                         "physics.yaml:decomposition.overrides.tless_.max_refinements"},
                        "the CoACD refinement budget of every part, and the T-LESS family's own"),
    "seed": ({"camera.yaml:sim.seed", "cell.yaml:sim.seed", "collision.yaml:decomposition.seed",
              "perception.yaml:localisation.global_registration.seed", "perception.yaml:clutter.candidates.seed",
              "physics.yaml:decomposition.seed", "planner.yaml:object_sampling.seed", "planner.yaml:isf.seed"},
             "each random generator has its own seed"),
    "width": ({"camera.yaml:realsense.width", "camera.yaml:sim.intrinsics.width", "clutter.yaml:camera.intrinsics.width",
               "gripper.yaml:pad.width", "gripper.yaml:finger.width"},
              "the live stream's requested size, the sim camera's image, the clutter camera's image, a pad, a finger"),
    "height": ({"camera.yaml:realsense.height", "camera.yaml:sim.intrinsics.height", "clutter.yaml:camera.intrinsics.height"},
               "the live stream's requested size, the sim camera's image, the clutter camera's image"),
    "cx": ({"camera.yaml:sim.intrinsics.cx", "clutter.yaml:camera.intrinsics.cx"}, "two simulated cameras"),
    "cy": ({"camera.yaml:sim.intrinsics.cy", "clutter.yaml:camera.intrinsics.cy"}, "two simulated cameras"),
    "fx": ({"camera.yaml:sim.intrinsics.fx", "clutter.yaml:camera.intrinsics.fx"}, "two simulated cameras"),
    "fy": ({"camera.yaml:sim.intrinsics.fy", "clutter.yaml:camera.intrinsics.fy"}, "two simulated cameras"),
    "depth_scale": ({"camera.yaml:sim.intrinsics.depth_scale", "clutter.yaml:camera.intrinsics.depth_scale"},
                    "two simulated cameras' depth units"),
    # The cell's sim camera (1280x720) and the clutter benchmark's camera (640x480) each carry
    # their own depth-noise model, tuned separately (clutter: docs/perception.md).
    **{k: ({f"camera.yaml:sim.noise.{k}", f"clutter.yaml:sensor.noise.{k}"},
           "the noise models of two simulated cameras (cell 1280x720, clutter 640x480), tuned apart")
       for k in ("baseline_m", "depth_focal_px", "subpixel_rms_px", "edge_jump_m", "edge_dropout_prob",
                 "random_dropout", "min_z_m", "max_z_m")},
    "table_size_m": ({"camera.yaml:sim.table_size_m", "clutter.yaml:scene.table_size_m"},
                     "the rendered table of the cell's sim camera and of the clutter scenes"),
    "size": ({"gripper.yaml:palm.size", "physics.yaml:table.size"}, "the palm box and the physics table slab"),
    "length": ({"gripper.yaml:pad.length", "gripper.yaml:finger.length", "gripper.yaml:flange.length"},
               "three parts of the gripper"),
    "friction": ({"physics.yaml:table.friction", "physics.yaml:part.friction"}, "two materials"),
    "contact_dim": ({"physics.yaml:gripper.contact_dim", "physics.yaml:part.contact_dim"}, "two contact pairs"),
    "port": ({"cell.yaml:pendant.port", "driver.yaml:stream_motion.port", "driver.yaml:rmi.port",
              "driver.yaml:j519_sim.port", "driver.yaml:rmi_sim.port"},
             "where the driver connects (the controller) and where a simulator listens are set apart"),
    "clock_scale": ({"driver.yaml:stream_motion.clock_scale", "driver.yaml:sim.clock_scale",
                     "driver.yaml:j519_sim.clock_scale"},
                    "the driver's view of the controller clock, the in-process sim's, a UDP simulator process's"),
    "limit_rel_tol": ({"driver.yaml:limit_rel_tol", "driver.yaml:j519_sim.limit_rel_tol"},
                      "the driver's own limit check and the simulated controller's"),
    "lost_cycles": ({"cell.yaml:sim.lost_cycles", "driver.yaml:stream_motion.lost_cycles", "driver.yaml:sim.lost_cycles"},
                    "the in-process sim cell shares the GIL; a real controller keeps the driver's threshold"),
    "timeout_s": ({"camera.yaml:realsense.timeout_s", "driver.yaml:rmi.timeout_s"}, "two devices"),
    "max_acceleration": ({"motion.yaml:max_acceleration", "motion.yaml:cartesian.max_acceleration"},
                         "joint [rad/s^2] and TCP [m/s^2] limits"),
    "max_jerk": ({"motion.yaml:max_jerk", "motion.yaml:cartesian.max_jerk"}, "joint and TCP limits"),
    "accept_E_total_mm": ({"planner.yaml:lfd_resample.accept_E_total_mm", "planner.yaml:isf.accept_E_total_mm"},
                          "LfD-ISF keeps its first run below one, ISF accepts a restart below the other"),
    "contact_tol": ({"collision.yaml:force_closure.contact_tol", "planner.yaml:isf.contact_tol"},
                    "force-closure contacts of the collision check and the ISF contact share (open point: "
                    "both 3 mm, may be one definition of contact)"),
    "spins_deg": ({"collision.yaml:loop.resample.spins_deg", "planner.yaml:lfd_resample.spins_deg"},
                  "restart angles of two different searches"),
    "max_approach_deg": ({"physics.yaml:bench.max_approach_deg", "planner.yaml:lfd_resample.max_approach_deg"},
                         "the pick bench's skip rule and the planner's restart bound"),
    "attempts": ({"perception.yaml:localisation.global_registration.attempts", "physics.yaml:settle.attempts"},
                 "two searches"),
    "iterations": ({"cell.yaml:localise.iterations", "perception.yaml:localisation.plane.iterations",
                    "perception.yaml:localisation.global_registration.iterations",
                    "perception.yaml:clutter.refine.iterations", "physics.yaml:solver.iterations"},
                   "five different algorithms"),
    "max_iterations": ({"collision.yaml:loop.max_iterations", "planner.yaml:lfd.max_iterations"}, "two loops"),
    "max_points": ({"perception.yaml:localisation.plane.max_points", "planner.yaml:object_sampling.max_points"},
                   "two samplings"),
    "max_candidates": ({"collision.yaml:decomposition.max_candidates", "perception.yaml:localisation.cluster.max_candidates"},
                       "sphere centres and scene clusters"),
    "max_radius": ({"collision.yaml:escape.max_radius", "pendant.yaml:teach.max_radius"},
                   "escape search and contact region"),
    "distance_m": ({"clutter.yaml:camera.distance_m", "perception.yaml:localisation.plane.distance_m"},
                   "camera distance and RANSAC band"),
    "distances_m": ({"cell.yaml:localise.distances_m", "perception.yaml:clutter.refine.distances_m"},
                    "ICP passes of the fast path and of the clutter refinement"),
    "min_points": ({"cell.yaml:localise.min_points", "perception.yaml:localisation.cluster.min_points",
                    "perception.yaml:localisation.accept.min_points", "perception.yaml:clutter.refine.min_points"},
                   "four acceptance rules"),
    "min_fitness": ({"cell.yaml:localise.min_fitness", "perception.yaml:localisation.accept.min_fitness",
                     "perception.yaml:localisation.flip_search.min_fitness"},
                    "the fast path's acceptance, the global registration's, and the flip search's entry "
                    "(a rejected fit on the part's body, below acceptance)"),
    "max_rmse_m": ({"cell.yaml:localise.max_rmse_m", "perception.yaml:localisation.accept.max_rmse_m"},
                   "the fast path's acceptance and the global registration's"),
    "min_visible_fraction": ({"clutter.yaml:bench.min_visible_fraction", "perception.yaml:clutter.decision.min_visible_fraction"},
                             "which objects the bench asks for, and the detector's acceptance"),
    "voxel_m": ({"cell.yaml:localise.voxel_m", "perception.yaml:localisation.cluster.voxel_m",
                 "perception.yaml:clutter.refine.voxel_m"}, "three algorithms' voxel grids"),
    "keep_above_m": ({"cell.yaml:localise.keep_above_m", "perception.yaml:localisation.plane.keep_above_m",
                      "perception.yaml:clutter.features.keep_above_m"},
                     "table band of the fast path (calibrated plane), of the RANSAC plane, of the clutter features"),
    "pixel_stride": ({"perception.yaml:localisation.pixel_stride", "perception.yaml:clutter.features.pixel_stride"},
                     "two deprojections"),
    "z_min_m": ({"perception.yaml:localisation.z_min_m", "perception.yaml:hands.lift.z_min_m",
                 "perception.yaml:clutter.features.z_min_m"}, "depth windows of three algorithms"),
    "z_max_m": ({"perception.yaml:localisation.z_max_m", "perception.yaml:hands.lift.z_max_m",
                 "perception.yaml:clutter.features.z_max_m"}, "depth windows of three algorithms"),
}


def config_files(root: Path) -> list[Path]:
    return sorted((root / "config").glob("*.yaml")) + sorted((root / "docker").glob("*.yaml"))


def _numeric(v) -> bool:
    if isinstance(v, bool):
        return False
    if isinstance(v, (int, float)):
        return True
    return isinstance(v, list) and bool(v) and all(_numeric(x) for x in v)


def _leaves(d: dict, prefix: str = ""):
    """(dotted key, value) of every non-mapping value; lists are one value (not descended)."""
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            yield from _leaves(v, key + ".")
        else:
            yield key, v


def problems(files: list[Path]) -> list[str]:
    """Every violation of rules (a), (b), (c) of the module docstring, as readable lines."""
    out: list[str] = []
    places: dict[str, set[str]] = {}
    facts: dict[str, list[str]] = {f: [] for f in FACTS}
    for f in files:
        data = yaml.safe_load(f.read_text(encoding="utf-8")) or {}
        variant = "extends" in data
        if variant:
            base = yaml.safe_load((f.parent / data["extends"]).read_text(encoding="utf-8"))
            base_leaves = dict(_leaves(base))
        for key, value in _leaves({k: v for k, v in data.items() if k != "extends"}):
            name = key.rsplit(".", 1)[-1]
            for fact, names in FACTS.items():
                if name in names:
                    facts[fact].append(f"{f.name}:{key}")
            if variant:
                if key in base_leaves and base_leaves[key] == value:
                    out.append(f"{f.name}:{key} restates {data['extends']} unchanged ({value!r}): delete it")
                continue  # a variant replaces its base's value: not a second definition
            if _numeric(value):
                places.setdefault(name, set()).add(f"{f.name}:{key}")
    for name, where in sorted(places.items()):
        if len(where) < 2:
            continue
        allowed = REPEATS.get(name)
        if allowed is None:
            out.append(f"key '{name}' holds a number in {sorted(where)}: one fact, one key "
                       "(or list it in REPEATS with why these are different facts)")
        elif where != allowed[0]:
            out.append(f"key '{name}' is now in {sorted(where)}, REPEATS lists {sorted(allowed[0])}")
    for fact, where in facts.items():
        if len(where) > 1:
            out.append(f"{fact} is set {len(where)} times: {where}")
    return out


def test_no_value_is_defined_twice():
    assert problems(config_files(ROOT)) == []


def test_repeats_list_only_keys_that_still_repeat():
    """Every REPEATS entry is needed: a stale entry would hide a future duplicate."""
    places: dict[str, set[str]] = {}
    for f in config_files(ROOT):
        data = yaml.safe_load(f.read_text(encoding="utf-8"))
        if "extends" in data:
            continue
        for key, value in _leaves(data):
            if _numeric(value):
                places.setdefault(key.rsplit(".", 1)[-1], set()).add(f"{f.name}:{key}")
    assert {n: w for n, w in places.items() if n in REPEATS} == {n: p for n, (p, _) in REPEATS.items()}


def _copy(tmp_path: Path) -> Path:
    for d in ("config", "docker"):
        (tmp_path / d).mkdir()
        for f in (ROOT / d).glob("*.yaml"):
            shutil.copy(f, tmp_path / d / f.name)
    return tmp_path


def _append(path: Path, text: str) -> None:
    path.write_text(path.read_text(encoding="utf-8") + text, encoding="utf-8")


def test_the_check_catches_a_reintroduced_cycle_time(tmp_path):
    root = _copy(tmp_path)
    _append(root / "config" / "motion.yaml", "dt: 0.008\n")
    found = problems(config_files(root))
    assert any(p.startswith("control cycle is set 2 times") and "motion.yaml:dt" in p for p in found), found


def test_the_check_catches_a_fact_repeated_in_a_section(tmp_path):
    root = _copy(tmp_path)
    text = (root / "config" / "driver.yaml").read_text(encoding="utf-8")
    (root / "config" / "driver.yaml").write_text(text.replace("rmi:\n", "rmi:\n  j23_factor: 1.0\n"), encoding="utf-8")
    found = problems(config_files(root))
    assert any("J2/J3 coupling is set 2 times" in p for p in found), found


def test_the_check_catches_a_new_repeated_number(tmp_path):
    root = _copy(tmp_path)
    _append(root / "config" / "collision.yaml", "extra:\n  pad_clearance: 0.0005\n")
    found = problems(config_files(root))
    assert any(p.startswith("key 'pad_clearance'") for p in found), found


def test_the_check_catches_a_variant_that_mirrors_its_base(tmp_path):
    root = _copy(tmp_path)
    _append(root / "docker" / "cell.docker.yaml", "store:\n  busy_timeout_s: 2.0\n")
    found = problems(config_files(root))
    assert any("cell.docker.yaml:store.busy_timeout_s restates" in p for p in found), found


def test_owned_facts_reach_every_subsystem_from_their_one_key():
    """The loader passes the owner's value in: the same number reaches each subsystem."""
    c = load_all(CELL_YAML)
    raw_driver = yaml.safe_load(Path(c.cell.files.driver).read_text(encoding="utf-8"))
    raw_cell = yaml.safe_load(CELL_YAML.read_text(encoding="utf-8"))
    assert c.driver.cycle_s == raw_driver["cycle_s"] == 0.008
    assert c.motion.dt == c.cell.sim.dt == c.driver.cycle_s
    assert c.driver.j519_sim.cycle_ms == 1000.0 * c.driver.cycle_s
    assert c.driver.j23_factor == raw_driver["j23_factor"]
    ws = raw_cell["workspace"]
    assert c.cell.sim.table_z == c.cell.hardware.table_z == ws["table_z"]
    assert c.cell.sim.part_pose == c.cell.hardware.part_pose == tuple(ws["part_pose"])
    assert c.cell.sim.camera == c.cell.hardware.camera == c.cell.files.camera
    assert c.cell.sim.driver == c.cell.hardware.driver == c.cell.files.driver
