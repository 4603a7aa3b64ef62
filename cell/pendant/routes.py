"""Service-side Zenoh keys the pendant needs that the core API does not have: the camera picture,
the (simulated) demonstrator's hand as the camera sees it, and the object models for the 3-D view.

They are served by the service's own dispatcher queryable on ``cell/<id>/**`` (wrapped by
:class:`PendantRoutes` in ``CellService.start``), so each query still gets exactly one reply and
falls under the same access-control rules (they are all reads):

=========================  =======================================================================
``objects``                ``[{"id", "in_view"}]``: objects this cell can localise
``objects/<id>/model``     ``{"object", "points", "normals", "extents", "bounds"}``: model samples
                           [m], object frame; ``bounds`` = [min, max] corners of the whole model
``camera/image``           ``{"format": "png", "png_base64", "width", "height", "intrinsics",
                           "camera2base", "object", "source"}``: the current camera picture
``camera/hand``            request ``{"object"?, "grasp"?: "top" | "side"}``; reply the hand of the
                           demonstration in the camera frame (``landmarks_camera`` 21x3 [m],
                           ``landmarks_px``), and in the object frame through the localised pose
                           (``landmarks_object``, ``object2camera``, ``fit_rmse``)
=========================  =======================================================================

Everything comes from the cell's own stages: the picture is a colour frame of its camera
(``stages.capture(ctx)``, on the simulated cell the sim RGB-D camera of ``drivers/camera/sim.py``),
the model is the one it localises and plans on (``stages.model``), and the object frame of the
demonstrator's landmarks comes from its own localisation (``stages.localise``). On the simulated
cell the demonstrator's hand is a synthetic pinch (``drivers.hands.synthetic``) placed on the part
at its true pose, its fingertips on the model's surface. A cell without a camera (the hardware
build, until its camera is wired) answers ``no_camera``.
"""

from __future__ import annotations

import base64
import logging
import time
import traceback

import numpy as np

from cell.errors import CellError

from .config import PendantSettings
from .errors import NoCamera
from cell.config import CELL_YAML
from cell.configs import load_all

log = logging.getLogger("cell.pendant")

KEYS = ("objects", "camera/image", "camera/hand")


def _ctx(job: str):
    from cell.service.stages import StageContext

    return StageContext(job, lambda f, msg: None)


class PendantRoutes:
    """Wraps the service's ``ApiHandler``: the pendant's keys first, everything else to ``base``.

    Parameters
    ----------
    base : cell.service.api.ApiHandler
    stages : CellStages
        The cell; the simulated one offers ``scene``, ``capture``, ``localise`` and ``model``.
    settings : PendantSettings, optional
    """

    def __init__(self, base, stages, settings: PendantSettings | None = None):
        self.base = base
        self.stages = stages
        self.settings = settings or load_all(CELL_YAML).pendant
        self._model_cache: dict[str, dict] = {}
        self._intrinsics: dict | None = None  # of the cell's camera, from its first frame

    def __getattr__(self, name):  # the wrapped handler's other attributes (ex, schemas, ...)
        return getattr(self.base, name)

    def handle(self, suffix: str, payload: bytes | None, principal: str = "anonymous") -> tuple[bool, object]:
        parts = suffix.split("/")
        mine = suffix in KEYS or (len(parts) == 3 and parts[0] == "objects" and parts[2] == "model")
        if not mine:
            return self.base.handle(suffix, payload, principal)  # the verified caller (cell.service.auth)
        try:
            return True, self._route(parts, payload)
        except CellError as e:
            return False, {"error": e.code, "message": e.message}
        except Exception as e:  # never raise into Zenoh's callback thread
            log.error("pendant route %s: %s", suffix, traceback.format_exc())
            return False, {"error": "internal_error", "message": f"{type(e).__name__}: {str(e)[:200]}"}

    # --- dispatch -----------------------------------------------------------------------------
    def _body(self, payload: bytes | None) -> dict:
        from cell.service.errors import InvalidPayload
        from cell.service.schemas import parse_json

        obj = parse_json(payload, getattr(self.base, "max_payload", 1 << 20), {})
        if not isinstance(obj, dict):
            raise InvalidPayload("expected a JSON object")
        return obj

    def _route(self, parts: list[str], payload: bytes | None):
        from cell.service.errors import InvalidPayload, UnknownObject

        body = self._body(payload)
        if parts == ["objects"]:
            scene = getattr(self.stages, "scene", None)
            in_view = scene.object_id if scene is not None else None
            return [{"id": o, "in_view": o == in_view} for o in self.stages.objects()]
        if parts[0] == "objects":
            return self.model_json(parts[1])
        if parts == ["camera", "image"]:
            return self.camera_image()
        if parts == ["camera", "hand"]:
            unknown = set(body) - {"object", "grasp"}
            if unknown:
                raise InvalidPayload(f"unknown fields {sorted(unknown)} (allowed: object, grasp)")
            grasp = body.get("grasp", "top")
            if grasp not in ("top", "side"):
                raise InvalidPayload("grasp must be 'top' or 'side'")
            oid = body.get("object") or self._scene().object_id
            if not isinstance(oid, str) or oid != self._scene().object_id:
                raise UnknownObject(f"object '{oid}' is not in view of the camera", object=str(oid))
            return self.demonstrator_hand(oid, grasp)
        raise AssertionError(parts)

    # --- models ------------------------------------------------------------------------------
    def _model(self, oid: str):
        """The cell's own model of ``oid`` (the one its localisation and planning use)."""
        from cell.service.errors import UnknownObject

        m = getattr(self.stages, "model", None)
        if m is None or getattr(m, "name", None) != oid or oid not in self.stages.objects():
            raise UnknownObject(f"this cell has no model of object '{oid}'", object=oid)
        return m

    def model_json(self, oid: str) -> dict:
        if oid not in self._model_cache:
            m = self._model(oid)
            n = min(len(m.points), self.settings.view.model_points)
            idx = np.random.default_rng(0).choice(len(m.points), n, replace=False) if n < len(m.points) \
                else np.arange(len(m.points))
            self._model_cache[oid] = {
                "object": oid, "points": np.round(m.points[idx], 5).tolist(),
                "normals": np.round(m.normals[idx], 4).tolist(),
                "extents": [float(x) for x in m.extents],
                "bounds": [np.round(m.points.min(axis=0), 5).tolist(), np.round(m.points.max(axis=0), 5).tolist()],
                "source": getattr(m, "source", None)}
        return self._model_cache[oid]

    # --- camera ------------------------------------------------------------------------------
    def _scene(self):
        scene = getattr(self.stages, "scene", None)
        if scene is None:
            raise NoCamera("this cell offers no camera picture to the pendant")
        return scene

    def _frame(self, hand_landmarks_camera=None):
        """An RGB-D frame of the cell's own camera (``capture(ctx, hand)``), or :class:`NoCamera`."""
        cap = getattr(self.stages, "capture", None)
        if cap is None:
            raise NoCamera("this cell offers no camera picture to the pendant")
        frame = cap(_ctx("pendant-camera"), hand_landmarks_camera)
        if getattr(frame, "color", None) is None:
            raise NoCamera("the cell's camera delivers no colour picture")
        k = frame.intrinsics
        self._intrinsics = {"width": k.width, "height": k.height, "fx": k.fx, "fy": k.fy, "cx": k.cx, "cy": k.cy}
        return frame

    def camera_image(self) -> dict:
        import cv2

        scene = self._scene()
        frame = self._frame()
        img = np.asarray(frame.color)
        ok, png = cv2.imencode(".png", np.ascontiguousarray(img[:, :, ::-1]))
        if not ok:
            raise NoCamera("could not encode the camera picture")
        return {"format": "png", "png_base64": base64.b64encode(png.tobytes()).decode("ascii"),
                "width": img.shape[1], "height": img.shape[0], "intrinsics": dict(self._intrinsics),
                "camera2base": scene.camera2base.ravel().tolist(), "object": scene.object_id,
                "source": "camera", "t": time.time()}

    def demonstrator_hand(self, oid: str, grasp: str) -> dict:
        from cell.transforms import invert_transform, transform_points
        from drivers.hands.synthetic import pinch_landmarks

        scene = self._scene()
        m = self._model(oid)
        thumb, index, up = pinch_contacts(m.points, grasp)
        lm_obj_true = pinch_landmarks(thumb, index, up)
        object2camera_true = invert_transform(scene.camera2base) @ scene.object2base
        lm_cam = transform_points(object2camera_true, lm_obj_true)
        # what the cell's perception makes of it: the object localised in a fresh frame
        loc = self.stages.localise(oid, _ctx("pendant-teach"))
        object2camera = invert_transform(loc.camera2base) @ loc.object2base
        lm_obj = transform_points(invert_transform(object2camera), lm_cam)
        k = self._intrinsics
        if k is None:
            self._frame()
            k = self._intrinsics
        uv = np.column_stack([k["fx"] * lm_cam[:, 0] / lm_cam[:, 2] + k["cx"],
                              k["fy"] * lm_cam[:, 1] / lm_cam[:, 2] + k["cy"]])
        return {"object": oid, "grasp": grasp, "handedness": "left", "source": "sim demonstrator",
                "landmarks_camera": np.round(lm_cam, 6).tolist(),
                "landmarks_px": np.round(uv, 1).tolist(), "image_size": [k["width"], k["height"]],
                "landmarks_object": np.round(lm_obj, 6).tolist(),
                "object2camera": object2camera.ravel().tolist(), "fit_rmse": float(loc.fit_rmse)}


def pinch_contacts(points: np.ndarray, grasp: str, below_top: float = 0.02, band: float = 0.004):
    """Where the simulated demonstrator's thumb and index touch the part: across its y at x = 0.

    ``top``: 2 cm below the part's top, wrist above; ``side``: at mid height, wrist towards -x
    (the side the robot stands on). The tips sit on the model's outermost surface along ±y within
    a ``band`` of that line (for the mug: its outer wall, ``MUG["radius"]`` from the axis).

    Parameters
    ----------
    points : ndarray, shape (N, 3)
        Model surface samples, object frame [m] (z up, standing on its lowest point).
    grasp : str
        ``"top"`` or ``"side"``.

    Returns
    -------
    thumb, index, up : ndarray, shape (3,)
        Thumb and index tip [m], and the direction from the tips to the wrist.
    """
    lo, hi = points.min(axis=0), points.max(axis=0)
    z = hi[2] - below_top if grasp == "top" else 0.5 * (lo[2] + hi[2])
    near = points[(np.abs(points[:, 0]) < band) & (np.abs(points[:, 2] - z) < band)]
    if len(near) < 2:
        from cell.errors import InvalidDemonstration

        raise InvalidDemonstration(f"the simulated demonstrator finds no surface across the part at "
                                   f"z = {z * 1e3:.0f} mm")
    y0, y1 = float(near[:, 1].min()), float(near[:, 1].max())
    up = np.array([0.0, 0.0, 1.0]) if grasp == "top" else np.array([-1.0, 0.0, 0.0])
    return np.array([0.0, y0, z]), np.array([0.0, y1, z]), up
