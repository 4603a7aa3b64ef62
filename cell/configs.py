"""The whole configuration of one cell, loaded once from its ``cell.yaml``.

``cell.yaml`` names the other files it uses (``files:``, relative to ``cell.yaml``); see
:mod:`cell.config` for the rules (explicit paths, paths relative to the file naming them, one key
per fact). :func:`load_all` reads the set once into :class:`Configs` and passes each fact that one
file owns and another subsystem needs from its owner:

- the control cycle, ``driver.yaml`` ``cycle_s`` -> ``motion.dt``, ``cell.sim.dt`` (and the J519
  simulator's ``j519_sim.cycle_ms``, filled by the driver loader);
- the table and the part, ``cell.yaml`` ``workspace`` -> ``cell.sim`` and ``cell.hardware``
  (``table_z``, ``part_pose``);
- the camera and driver files, ``cell.yaml`` ``files`` -> ``cell.sim`` / ``cell.hardware``
  (``camera``, ``driver``).

Benches, CLI commands and tests load ``load_all(CELL_YAML)`` (or another cell file) and take the
parts they need; the service's composition root does the same with ``--config``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from drivers.robot.config import DriverConfig

from .config import from_dict, read_config, read_yaml
from .errors import ConfigError
from .hardware import load_driver_config
from .service.config import CellConfig, FilesConfig

if TYPE_CHECKING:  # the subsystems' loaders import them when the whole set is loaded (_load_files)
    from drivers.camera.config import CameraConfig
    from drivers.hands.config import HandsConfig

    from .collision.config import CollisionConfig
    from .grasp.demos import SplitConfig
    from .grasp.isf import PlannerConfig
    from .model.gripper import ParallelGripper
    from .motion.kinematics import RobotConfig
    from .motion.trajectory import JointLimits, MotionConfig
    from .pendant.config import PendantSettings
    from .perception.clutter import ClutterConfig
    from .perception.localise import LocalisationConfig
    from .perception.scene_match import ClutterLocalisationConfig
    from .physics.config import PhysicsConfig

# Only the service's own file (cell.yaml and the driver cycle) is loaded with the light imports
# above: `cell serve` answers on the bus before the subsystems (numba kernels, scipy, open3d) are
# imported (docs/service.md, "Start-up"). The rest load in _load_files.


@dataclass(frozen=True)
class Configs:
    """Every config of one cell, typed (one object per file or file section).

    Attributes
    ----------
    cell : CellConfig
        ``cell.yaml`` (with the facts of other files passed in).
    gripper : ParallelGripper
        The gripper model of ``files.gripper``.
    planner, robot, motion, collision : PlannerConfig, RobotConfig, MotionConfig, CollisionConfig
        ``files.planner``, ``files.robot``, ``files.motion`` (``dt`` = ``driver.cycle_s``),
        ``files.collision``.
    driver, camera : DriverConfig, CameraConfig
        ``files.driver``, ``files.camera``.
    localisation, clutter_localisation, hands : LocalisationConfig, ClutterLocalisationConfig, HandsConfig
        Sections ``localisation``, ``clutter`` and ``hands`` of ``files.perception``.
    physics, pendant, clutter, splits : PhysicsConfig, PendantSettings, ClutterConfig, SplitConfig
        ``files.physics``, ``files.pendant``, ``files.clutter``, ``files.splits``.
    """

    cell: CellConfig
    gripper: ParallelGripper
    planner: PlannerConfig
    robot: RobotConfig
    motion: MotionConfig
    collision: CollisionConfig
    driver: DriverConfig
    camera: CameraConfig
    localisation: LocalisationConfig
    clutter_localisation: ClutterLocalisationConfig
    hands: HandsConfig
    physics: PhysicsConfig
    pendant: PendantSettings
    clutter: ClutterConfig
    splits: SplitConfig

    @property
    def joint_limits(self) -> JointLimits:
        """The hard joint limits: positions and velocities of ``robot``, acc/jerk of ``motion``."""
        from .motion.trajectory import joint_limits_from

        return joint_limits_from(self.robot, self.motion)


def load_cell_config(path: str | Path, driver: DriverConfig) -> CellConfig:
    """Load a ``cell.yaml``; the control cycle comes from ``driver`` (its owner).

    ``sim.table_z``/``part_pose`` and ``hardware.table_z``/``part_pose`` are given from the file's
    ``workspace``, ``sim.camera``/``driver`` and ``hardware.camera``/``driver`` from ``files``.
    """
    data, origins = read_config(path)
    for section in ("files", "workspace", "sim", "hardware"):
        if not isinstance(data.get(section), dict):
            raise ConfigError(f"{path}: missing section '{section}'")
    files, ws = data["files"], data["workspace"]
    given = {"sim": {"table_z": ws.get("table_z"), "part_pose": ws.get("part_pose"),
                     "camera": files.get("camera"), "driver": files.get("driver"), "dt": driver.cycle_s},
             "hardware": {"table_z": ws.get("table_z"), "part_pose": ws.get("part_pose"),
                          "camera": files.get("camera"), "driver": files.get("driver")}}
    for section, values in given.items():
        owned = sorted(set(values) & set(data[section]))
        if owned:
            raise ConfigError(f"{path}: {section}.{owned[0]} is set in workspace, files or driver.yaml "
                              "and passed in; remove it here")
        data[section] = {**data[section], **values}
        # the given file names resolve against the file that wrote files.*
        for k in ("camera", "driver"):
            origins[f"{section}.{k}"] = _dir_of(origins, f"files.{k}")
    return from_dict(CellConfig, data, "", origins)


def _dir_of(origins: dict[str, Path], key: str) -> Path:
    while key not in origins and "." in key:
        key = key.rsplit(".", 1)[0]
    return origins.get(key, origins[""])


_CACHE: dict[Path, tuple[list[Path], tuple, Configs]] = {}


def _stamp(files: list[Path]) -> tuple | None:
    try:
        return tuple((f.stat().st_mtime_ns, f.stat().st_size) for f in files)
    except OSError:
        return None


def load_all(cell_yaml: str | Path) -> Configs:
    """Load the cell configuration ``cell_yaml`` and every file its ``files`` names, once.

    The result is frozen and shared: a second call with unchanged files (modification time and
    size of each) returns the same object without reading them again.

    Raises
    ------
    ConfigError
        A file is missing or invalid, or sets a key another file owns.
    """
    key = Path(cell_yaml).absolute()
    hit = _CACHE.get(key)
    if hit is not None and _stamp(hit[0]) == hit[1]:
        return hit[2]
    data, origins = read_config(key)
    if not isinstance(data.get("files"), dict):
        raise ConfigError(f"{cell_yaml}: missing section 'files'")
    files = from_dict(FilesConfig, data["files"], "files", origins)
    read = _extends_chain(key) + [Path(getattr(files, f)) for f in FilesConfig.__dataclass_fields__]
    stamp = _stamp(read)
    configs = _load_all(key, files)
    if stamp is not None:
        _CACHE[key] = (read, stamp, configs)
    return configs


def load_cell(cell_yaml: str | Path) -> CellConfig:
    """The service's own configuration: ``cell_yaml`` with the driver's control cycle, without
    the other files it names (those are :func:`load_all`'s, and import the subsystems that own
    them). ``cell serve`` opens its bus with this, then loads the whole set in its start-up
    worker; the clients of the service (``cell state``, ``cell cmd``) need no more.

    Raises
    ------
    ConfigError
        ``cell_yaml`` or its driver file is missing or invalid.
    """
    key = Path(cell_yaml).absolute()
    data, origins = read_config(key)
    if not isinstance(data.get("files"), dict):
        raise ConfigError(f"{cell_yaml}: missing section 'files'")
    files = from_dict(FilesConfig, data["files"], "files", origins)
    return load_cell_config(key, load_driver_config(files.driver))


def _extends_chain(path: Path) -> list[Path]:
    out = [path]
    while True:
        ext = read_yaml(out[-1]).get("extends")
        if not isinstance(ext, str) or len(out) > 16:
            return out
        out.append(Path(ext) if Path(ext).is_absolute() else out[-1].parent / ext)


def _load_all(cell_yaml: Path, files: FilesConfig) -> Configs:
    driver = load_driver_config(files.driver)
    return _load_files(files, load_cell_config(cell_yaml, driver), driver)


_FILES_CACHE: dict[tuple, tuple[tuple, Configs]] = {}


def load_files(cell: CellConfig) -> Configs:
    """The :class:`Configs` of the files a loaded ``cell.yaml`` names (``cell.files``), with
    ``cell`` as given (a copy the caller changed, e.g. ``with_overrides``, is kept).

    For a composition root handed a :class:`CellConfig` rather than its file; like
    :func:`load_all`, unchanged files are read once.
    """
    paths = [Path(getattr(cell.files, f)) for f in FilesConfig.__dataclass_fields__]
    key = tuple(paths)
    stamp = _stamp(paths)
    hit = _FILES_CACHE.get(key)
    if hit is not None and stamp is not None and hit[0] == stamp:
        base = hit[1]
    else:
        base = _load_files(cell.files, cell, load_driver_config(cell.files.driver))
        if stamp is not None:
            _FILES_CACHE[key] = (stamp, base)
    return base if base.cell is cell else dataclasses.replace(base, cell=cell)


def _load_files(files: FilesConfig, cell: CellConfig, driver: DriverConfig) -> Configs:
    from .collision.config import load_collision_config
    from .grasp.demos import load_split_config
    from .grasp.isf import load_planner_config
    from .hardware import load_camera_config, load_hands_config
    from .model.gripper import load_gripper
    from .motion.kinematics import load_robot_config
    from .motion.trajectory import load_motion_config
    from .pendant.config import load_pendant_config
    from .perception.clutter import load_clutter_config
    from .perception.localise import load_localisation_config
    from .perception.scene_match import load_clutter_localisation_config
    from .physics.config import load_physics_config

    return Configs(
        cell=cell,
        gripper=load_gripper(files.gripper),
        planner=load_planner_config(files.planner),
        robot=load_robot_config(files.robot),
        motion=load_motion_config(files.motion, driver.cycle_s),
        collision=load_collision_config(files.collision),
        driver=driver,
        camera=load_camera_config(files.camera),
        localisation=load_localisation_config(files.perception),
        clutter_localisation=load_clutter_localisation_config(files.perception),
        hands=load_hands_config(files.perception),
        physics=load_physics_config(files.physics),
        pendant=load_pendant_config(files.pendant),
        clutter=load_clutter_config(files.clutter),
        splits=load_split_config(files.splits),
    )
