"""Service-side Zenoh keys the pendant needs that the core API does not have: the camera picture,
the (simulated) demonstrator's hand as the camera sees it, and the object models for the 3-D view.

They are served by the service's own dispatcher queryable on ``cell/<id>/**`` (wrapped by
:class:`PendantRoutes` in ``CellService.start``), so each query still gets exactly one reply and
falls under the same access-control rules (they are all reads):

=========================  =======================================================================
``objects``                ``[{"id", "in_view"}]``: objects this cell can localise
``objects/<id>/model``     ``{"object", "points", "normals", "extents"}``: model samples [m]
``camera/image``           ``{"format": "png", "png_base64", "width", "height", "intrinsics",
                           "camera2base", "object", "source"}``: the current camera picture
``camera/hand``            request ``{"object"?, "grasp"?: "top" | "side"}``; reply the hand of the
                           demonstration in the camera frame (``landmarks_camera`` 21x3 [m],
                           ``landmarks_px``), and in the object frame through the localised pose
                           (``landmarks_object``, ``object2camera``, ``fit_rmse``)
=========================  =======================================================================

On the simulated cell the picture is rendered from the sim scene (object model at its true pose
on the table) and the demonstrator's hand is a synthetic pinch placed on the object
(``drivers.hands.synthetic``); the object frame of the landmarks comes from the cell's own
localisation (RANSAC + ICP on a fresh depth frame), as ``cell.perception.teach`` does on the real
camera. A cell without these (the hardware build) answers ``no_camera``.
"""

from __future__ import annotations

import base64
import logging
import time
import traceback

import numpy as np

from cell.errors import CellError

from .config import PendantSettings, load_pendant_config
from .errors import NoCamera

log = logging.getLogger("cell.pendant")

KEYS = ("objects", "camera/image", "camera/hand")


class PendantRoutes:
    """Wraps the service's ``ApiHandler``: the pendant's keys first, everything else to ``base``.

    Parameters
    ----------
    base : cell.service.api.ApiHandler
    stages : CellStages
        The cell; the simulated one offers ``scene``, ``localise`` and its object models.
    settings : PendantSettings, optional
    """

    def __init__(self, base, stages, settings: PendantSettings | None = None):
        self.base = base
        self.stages = stages
        self.settings = settings or load_pendant_config()
        self._model_cache: dict[str, dict] = {}

    def __getattr__(self, name):  # the wrapped handler's other attributes (ex, schemas, ...)
        return getattr(self.base, name)

    def handle(self, suffix: str, payload: bytes | None) -> tuple[bool, object]:
        parts = suffix.split("/")
        mine = suffix in KEYS or (len(parts) == 3 and parts[0] == "objects" and parts[2] == "model")
        if not mine:
            return self.base.handle(suffix, payload)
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
            in_view = self._scene().object_id if hasattr(self.stages, "scene") else None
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
        from cell.service.errors import UnknownObject

        one = getattr(self.stages, "model", None)  # a cell holding one part exposes its model
        if one is not None and getattr(one, "name", None) == oid:
            return one
        models = getattr(self.stages, "_models", None)  # the first sim cell kept them privately
        if not isinstance(models, dict) or oid not in models:
            raise UnknownObject(f"this cell has no model of object '{oid}'", object=oid)
        return models[oid]

    def model_json(self, oid: str) -> dict:
        if oid not in self._model_cache:
            m = self._model(oid)
            n = min(len(m.points), self.settings.view.model_points)
            idx = np.random.default_rng(0).choice(len(m.points), n, replace=False) if n < len(m.points) \
                else np.arange(len(m.points))
            self._model_cache[oid] = {
                "object": oid, "points": np.round(m.points[idx], 5).tolist(),
                "normals": np.round(m.normals[idx], 4).tolist(),
                "extents": [float(x) for x in m.extents], "source": getattr(m, "source", None)}
        return self._model_cache[oid]

    # --- camera ------------------------------------------------------------------------------
    def _scene(self):
        scene = getattr(self.stages, "scene", None)
        if scene is None:
            raise NoCamera("this cell offers no camera picture to the pendant")
        return scene

    def intrinsics(self) -> dict:
        c = self.settings.camera
        return {"width": c.width, "height": c.height, "fx": c.focal_px, "fy": c.focal_px,
                "cx": (c.width - 1) / 2, "cy": (c.height - 1) / 2}

    def _frame(self, hand_landmarks_camera=None):
        """An RGB-D frame from a cell whose ``capture(ctx, hand)`` gives one (colour + intrinsics),
        else ``None`` (the first sim cell's capture gave only a point cloud)."""
        import inspect

        from cell.service.stages import StageContext

        cap = getattr(self.stages, "capture", None)
        if cap is None or len(inspect.signature(cap).parameters) < 1:
            return None
        frame = cap(StageContext("pendant-camera", lambda f, msg: None), hand_landmarks_camera)
        return frame if getattr(frame, "color", None) is not None else None

    def camera_image(self, hand_landmarks_camera=None) -> dict:
        import cv2

        scene = self._scene()
        frame = self._frame(hand_landmarks_camera)
        if frame is not None:  # the cell's own camera picture
            img, k = np.asarray(frame.color), frame.intrinsics
            k = {"width": k.width, "height": k.height, "fx": k.fx, "fy": k.fy, "cx": k.cx, "cy": k.cy}
            source = "camera"
        else:  # rendered from the object model at the scene's pose
            img, k = render_sim_view(scene, self.stages.cfg.table_z, self.intrinsics(),
                                     self.settings.camera.object_points), self.intrinsics()
            source = "sim render"
        ok, png = cv2.imencode(".png", np.ascontiguousarray(img[:, :, ::-1]))
        if not ok:
            raise NoCamera("could not encode the camera picture")
        return {"format": "png", "png_base64": base64.b64encode(png.tobytes()).decode("ascii"),
                "width": img.shape[1], "height": img.shape[0], "intrinsics": k,
                "camera2base": scene.camera2base.ravel().tolist(), "object": scene.object_id,
                "source": source, "t": time.time()}

    def demonstrator_hand(self, oid: str, grasp: str) -> dict:
        from cell.service.stages import StageContext
        from cell.transforms import invert_transform, transform_points
        from drivers.hands.synthetic import pinch_landmarks

        scene = self._scene()
        m = self._model(oid)
        half = np.asarray(m.extents) / 2
        if grasp == "top":  # pinch across the object's y, 2 cm below the top, wrist above
            z = half[2] - 0.02
            thumb, index, up = [0, -half[1], z], [0, half[1], z], [0, 0, 1.0]
        else:  # from the side the robot stands on: wrist towards -x, at mid height
            thumb, index, up = [0, -half[1], 0.0], [0, half[1], 0.0], [-1.0, 0, 0]
        lm_obj_true = pinch_landmarks(np.array(thumb, float), np.array(index, float), np.array(up, float))
        object2camera_true = invert_transform(scene.camera2base) @ scene.object2base
        lm_cam = transform_points(object2camera_true, lm_obj_true)
        # what the cell's perception makes of it: the object localised in a fresh depth frame
        loc = self.stages.localise(oid, StageContext("pendant-teach", lambda f, msg: None))
        object2camera = invert_transform(loc.camera2base) @ loc.object2base
        lm_obj = transform_points(invert_transform(object2camera), lm_cam)
        k = self.camera_image()["intrinsics"] if self._frame() is not None else self.intrinsics()
        uv = np.column_stack([k["fx"] * lm_cam[:, 0] / lm_cam[:, 2] + k["cx"],
                              k["fy"] * lm_cam[:, 1] / lm_cam[:, 2] + k["cy"]])
        return {"object": oid, "grasp": grasp, "handedness": "left", "source": "sim demonstrator",
                "landmarks_camera": np.round(lm_cam, 6).tolist(),
                "landmarks_px": np.round(uv, 1).tolist(),
                "landmarks_object": np.round(lm_obj, 6).tolist(),
                "object2camera": object2camera.ravel().tolist(), "fit_rmse": float(loc.fit_rmse)}


def render_sim_view(scene, table_z: float, k: dict, n_points: int) -> np.ndarray:
    """The sim camera's picture: table with a 5 cm grid, the object shaded, z-buffered.

    Parameters
    ----------
    scene : cell.service.simcell.SimScene
    table_z : float
        Table top in the base frame [m].
    k : dict
        Pinhole intrinsics (``width``, ``height``, ``fx``, ``fy``, ``cx``, ``cy``) [px].
    n_points : int
        Object surface samples splatted into the picture.

    Returns
    -------
    ndarray, shape (H, W, 3), uint8
        RGB.
    """
    from cell.service.simcell import sample_object
    from cell.transforms import invert_transform, transform_points

    h, w = k["height"], k["width"]
    base2camera = invert_transform(scene.camera2base)
    # table: intersect each pixel's ray with the plane z = table_z (base frame)
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    rays_c = np.stack([(u - k["cx"]) / k["fx"], (v - k["cy"]) / k["fy"], np.ones_like(u, float)], -1)
    r, t = scene.camera2base[:3, :3], scene.camera2base[:3, 3]
    rays_b = rays_c @ r.T
    s = (table_z - t[2]) / rays_b[..., 2]
    hit = t + rays_b * s[..., None]
    img = np.empty((h, w, 3), float)
    img[:] = (0.22, 0.24, 0.27)  # floor
    rel = hit[..., :2] - t[:2]
    on_table = (np.abs(rel) < 0.25).all(-1)
    img[on_table] = (0.78, 0.77, 0.74)
    grid = on_table & (np.minimum(np.abs((hit[..., 0] + 0.025) % 0.05 - 0.025),
                                  np.abs((hit[..., 1] + 0.025) % 0.05 - 0.025)) < 0.0008)
    img[grid] = (0.62, 0.62, 0.60)
    # object: dense surface samples, visible side, z-buffer, Lambert shading from the camera
    pts, nrm = sample_object(scene.object_id, n_points, np.random.default_rng(1))
    o2c = base2camera @ scene.object2base
    pc = transform_points(o2c, pts)
    nc = nrm @ o2c[:3, :3].T
    facing = np.einsum("ij,ij->i", nc, -pc) > 0
    pc, nc = pc[facing], nc[facing]
    shade = np.abs(np.einsum("ij,ij->i", nc, -pc / np.linalg.norm(pc, axis=1, keepdims=True)))
    zc = pc[:, 2]
    uu = np.round(k["fx"] * pc[:, 0] / zc + k["cx"]).astype(int)
    vv = np.round(k["fy"] * pc[:, 1] / zc + k["cy"]).astype(int)
    depth = np.full((h, w), np.inf)
    colour = np.zeros((h, w))
    order = np.argsort(-zc)  # far first, so nearer samples overwrite them
    for du in (-1, 0, 1):
        for dv in (-1, 0, 1):
            x, y = uu[order] + du, vv[order] + dv
            ok = (x >= 0) & (x < w) & (y >= 0) & (y < h)
            depth[y[ok], x[ok]] = zc[order][ok]
            colour[y[ok], x[ok]] = shade[order][ok]
    obj = np.isfinite(depth)
    base_rgb = np.array([0.80, 0.25, 0.18]) if "can" in scene.object_id else np.array([0.85, 0.75, 0.35])
    img[obj] = (0.35 + 0.65 * colour[obj, None]) * base_rgb
    # the object's shadow-free footprint edge would be invisible on a light table: outline it
    edge = obj & ~(np.roll(obj, 1, 0) & np.roll(obj, -1, 0) & np.roll(obj, 1, 1) & np.roll(obj, -1, 1))
    img[edge] *= 0.6
    return np.clip(img * 255, 0, 255).astype(np.uint8)
