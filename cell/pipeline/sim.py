"""The built-in SIMULATED CELL: the real pipeline (:class:`cell.pipeline.pipeline.PipelineCell`)
on simulated hardware.

Only the hardware is simulated: a feeder presents one of the project's procedural parts
(``cell/builtin.py``: the mug or the box part) on a table, the perception area's sim RGB-D camera
(``drivers/camera/sim.py``) ray-casts it with a D435-like depth noise (and the demonstrator's hand
while teaching), and the robot area's J519 controller model (in-process, or the UDP simulator)
plays the arm. Every stage is the pipeline's, shared with the hardware cell
(``cell.pipeline.pipeline.build_hardware_cell``); see that module for what each stage runs.

The camera render is booked as device time (:class:`~cell.pipeline.stages.DeviceTime`), not as
localisation compute.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from cell.errors import ConfigError
from cell.builtin import MUG, make_box_part_mesh, make_mug_mesh, synthetic_hand
from cell.model.object import ObjectModel
from cell.perception.part_localiser import FastPathConfig
from cell.transforms import invert_transform, make_transform, rotation_from_rotvec, transform_points
from drivers.camera.config import CameraConfig
from drivers.camera.sim import SimCamera, SimObject
from drivers.camera.sim import SimScene as CameraScene
from drivers.hands.synthetic import hand_mesh

from .config import GraspStageConfig, SimConfig
from .errors import UnknownObject
from .pipeline import EXECUTE_SEGMENTS, POST_SEGMENTS, PipelineCell, StageParts, _part, _score  # noqa: F401  (re-exported)

# procedural parts of cell/builtin.py (object frame: standing on z = 0, z up)
PARTS = {"builtin_mug": make_mug_mesh, "builtin_box": make_box_part_mesh}


def part_mesh(object_id: str):
    """The trimesh of a built-in part (a copy of its own: the caller may transform it), or
    :class:`UnknownObject`."""
    if object_id not in PARTS:
        raise UnknownObject(f"the simulated cell has no part '{object_id}' (known: {sorted(PARTS)})",
                            object=object_id)
    return _built_part(object_id).copy()


@functools.lru_cache(maxsize=None)
def _built_part(object_id: str):
    # the physics arm and the cell's stages each ask for the part at start-up: built once per
    # process (the mug's booleans-free concatenation still costs ~0.3 s of CPU)
    return PARTS[object_id]()


def demo_hand_landmarks(object_id: str) -> tuple[np.ndarray, str]:
    """The built-in hand demonstration on the mug, in the mug frame: a left-hand pinch across the
    body at 60 % of its height, the hand coming from the side opposite the handle (mug -x).

    Returns
    -------
    landmarks : ndarray, shape (21, 3)
        MediaPipe-order joints, object frame [m].
    handedness : str
    """
    if object_id != "builtin_mug":
        raise UnknownObject(f"no built-in hand demonstration for '{object_id}'", object=object_id)
    hand = synthetic_hand(2 * MUG["radius"] + 0.012)
    # synthetic_hand's frame: z distal, y thumb -> index, x toward the palm; fingertips at z = 0.16
    z, y = np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0])
    rot = np.column_stack([np.cross(y, z), y, z])
    tips = np.array([0.004, 0.0, 0.16])
    hand2object = make_transform(rot, np.array([0.0, 0.0, 0.6 * MUG["height"]]) - rot @ tips)
    return transform_points(hand2object, hand), "left"


def builtin_demo(object_id: str, object2camera: np.ndarray) -> dict:
    """The stored demonstration of a built-in part (schema ``teach_request``).

    The mug's is a hand demonstration as the camera saw it (landmarks in the camera frame, the
    part at ``object2camera``); the box part's a contact region painted across its two 45 mm
    faces near the top, approached from above.
    """
    if object_id == "builtin_mug":
        lm, hand = demo_hand_landmarks(object_id)
        return {"kind": "hand", "object": object_id, "id": f"demo-{object_id}", "handedness": hand,
                "landmarks": transform_points(object2camera, lm).tolist()}
    if object_id == "builtin_box":
        return {"kind": "contact", "object": object_id, "id": f"demo-{object_id}",
                "contact": {"center": [0.0, 0.0, 0.06], "radius": 0.03},
                "approach": [0.0, 0.0, -1.0], "closing_axis": [0.0, 1.0, 0.0]}
    raise UnknownObject(f"no built-in demonstration for '{object_id}'", object=object_id)


@dataclass(frozen=True)
class CellScene:
    """Ground truth of the simulated cell (base frame): the part on the table and the camera."""

    object_id: str
    object2base: np.ndarray
    camera2base: np.ndarray


class SimCell(PipelineCell):
    """SIMULATED CELL: :class:`~cell.pipeline.pipeline.PipelineCell` with the sim camera, the
    feeder's scene and a simulated robot.

    Parameters
    ----------
    config : SimConfig
    robot
        The execute-stage robot (``joints()``, ``run(traj, ctx)``, optional ``wire_violation``),
        e.g. the ``sim`` driver backend (:class:`~cell.pipeline.robot.SimDriverRobot`).
    localise : FastPathConfig
        ``config/cell.yaml`` ``localise``.
    grasp : GraspStageConfig
        ``config/cell.yaml`` ``grasp``.
    parts : StageParts
        Gripper, planner, kinematics, motion, collision and sampling configuration.
    camera : CameraConfig
        The sim camera (``config/camera.yaml`` as named by ``sim.camera``: its ``sim`` section
        and ``camera2base``, here camera -> table).
    distractors : sequence of (trimesh.Trimesh, ndarray (4, 4))
        Other objects on the table (mesh, ``object2table``) that stay in view: the localise stage
        must find the part among them.
    """

    name = "sim"

    def __init__(self, config: SimConfig, robot, *, localise: FastPathConfig, grasp: GraspStageConfig,
                 parts: StageParts, camera: CameraConfig, distractors=()):
        self.cfg = config
        object_id = config.object
        self._mesh = part_mesh(object_id)
        model = ObjectModel.from_trimesh(self._mesh, object_id, parts.sampling, source="cell.builtin")

        cam_cfg = camera
        px, py, _ = config.part_pose
        self.table2base = make_transform(np.eye(3), [px, py, config.table_z])
        self.camera2table = cam_cfg.camera2base_matrix
        camera2base = self.table2base @ self.camera2table
        nominal2table = make_transform(rotation_from_rotvec([0.0, 0.0, config.part_pose[2]]), np.zeros(3))
        sim_camera = SimCamera(cam_cfg.sim, self.camera2table,
                           CameraScene([SimObject(self._mesh, np.eye(4), name=object_id)]
                                       + [SimObject(m, np.asarray(t, float), (90, 110, 160), name=f"distractor{i}")
                                          for i, (m, t) in enumerate(distractors)])).start()
        super().__init__(sim_camera, robot, [model], camera2base, config.table_z,
                         {object_id: self.table2base @ nominal2table}, config.dt, localise, grasp, parts)
        collide = getattr(robot, "path_collision", None)
        if collide is not None:  # the physics arm checks on its own cell model
            self.path_check = lambda object_id, *args: collide(*args)
        self._rng = np.random.default_rng(config.seed)
        self._noise_rng = np.random.default_rng((config.seed, 1))
        self.scene: CellScene | None = None
        self._present_part()
        self._part_taken = False

    # --- the simulated feeder and camera ---------------------------------------------------
    def _present_part(self) -> None:
        """A new part lands near the feeder's nominal pose. On a physics arm (``sim.arm:
        physics``) it falls onto the table there and the camera sees it where it came to rest."""
        jx, jy, jyaw = self.cfg.part_jitter
        d = self._rng.uniform(-1.0, 1.0, 3) * np.array([jx, jy, jyaw])
        yaw = rotation_from_rotvec([0.0, 0.0, self.cfg.part_pose[2] + d[2]])
        object2table = make_transform(yaw, [d[0], d[1], 0.0])
        settle = getattr(self.robot, "settle_part", None)
        if settle is not None:
            rotation = None
            if self.cfg.drop == "upright":
                axis = np.array([*self._rng.normal(size=2), 0.0])
                tilt = np.radians(self.cfg.drop_tilt_deg) * self._rng.uniform()
                rotation = rotation_from_rotvec(tilt * axis / max(np.linalg.norm(axis), 1e-12)) @ yaw
            elif self.cfg.drop != "random":
                raise ConfigError(f"sim.drop must be upright or random, not {self.cfg.drop!r}")
            xy = (self.table2base @ object2table)[:2, 3]
            object2table = invert_transform(self.table2base) @ settle(self._rng, xy, rotation)
        self._camera.scene.objects[0].object2base = object2table
        self.scene = CellScene(self.model.name, self.table2base @ object2table, self.camera2base)

    def _present_if_taken(self) -> None:
        with self._lock:
            if self._part_taken:
                self._present_part()
                self._part_taken = False

    def _before_capture(self) -> None:
        self._present_if_taken()

    def _after_lift(self) -> None:
        self._part_taken = True  # lifted off the table: the feeder will present the next one

    def _grab(self, hand_landmarks_camera: np.ndarray | None):
        """A render of the sim camera, with the demonstrator's hand if given (caller holds the lock)."""
        scene = self._camera.scene
        if hand_landmarks_camera is not None:
            lm_table = transform_points(self.camera2table, np.asarray(hand_landmarks_camera, float))
            scene = CameraScene(list(scene.objects) + [SimObject(hand_mesh(lm_table), np.eye(4), name="hand")])
        return self._camera.render(scene, self._noise_rng).frame

    def _table_in_camera(self) -> tuple[np.ndarray, float]:
        """The table top ``n · x + d = 0`` in the camera frame, ``n`` towards the camera."""
        table2camera = invert_transform(self.camera2table)
        n = table2camera[:3, 2]
        return n, -float(n @ table2camera[:3, 3])

    def _expected_object2camera(self, part=None) -> np.ndarray:
        nominal = make_transform(rotation_from_rotvec([0.0, 0.0, self.cfg.part_pose[2]]), np.zeros(3))
        return invert_transform(self.camera2table) @ nominal

    @property
    def _last_object2camera(self):
        return self.parts[self.model.name].last_object2camera

    @_last_object2camera.setter
    def _last_object2camera(self, value) -> None:
        self.parts[self.model.name].last_object2camera = value

    # --- CellStages ------------------------------------------------------------------------
    def builtin_demos(self) -> list[dict]:
        """The stored demo of the part in the cell (inserted at start-up if missing)."""
        object2camera = invert_transform(self.camera2base) @ self.scene.object2base
        return [builtin_demo(self.model.name, object2camera)]

    def _part_of(self, object_id: str):
        if object_id != self.model.name:
            raise UnknownObject(f"object '{object_id}' is not in the simulated cell "
                                f"(it holds '{self.model.name}')", object=object_id)
        return self.parts[object_id]
