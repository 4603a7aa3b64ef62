"""Client of the MediaPipe worker (``drivers/hands/mediapipe_worker.py``) running in the hands
venv: 2-D hand landmarks from a colour image."""

from __future__ import annotations

import base64
import json
import os
import subprocess
import tempfile
import threading
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from drivers.errors import InvalidPerceptionInput
from drivers.hands.errors import HandTrackerUnavailable, NoHandFound

from .config import TrackerConfig

REPO = Path(__file__).resolve().parents[2]
WORKER = Path(__file__).resolve().parent / "mediapipe_worker.py"

LANDMARK_NAMES = (
    "WRIST", "THUMB_CMC", "THUMB_MCP", "THUMB_IP", "THUMB_TIP",
    "INDEX_FINGER_MCP", "INDEX_FINGER_PIP", "INDEX_FINGER_DIP", "INDEX_FINGER_TIP",
    "MIDDLE_FINGER_MCP", "MIDDLE_FINGER_PIP", "MIDDLE_FINGER_DIP", "MIDDLE_FINGER_TIP",
    "RING_FINGER_MCP", "RING_FINGER_PIP", "RING_FINGER_DIP", "RING_FINGER_TIP",
    "PINKY_MCP", "PINKY_PIP", "PINKY_DIP", "PINKY_TIP",
)


@dataclass(frozen=True)
class Hand2D:
    """One detected hand.

    Attributes
    ----------
    handedness : str
        "Left"/"Right" exactly as MediaPipe labels it (for a mirrored image).
    score : float
    landmarks_px : ndarray, shape (21, 2)
        ``[u, v]`` pixels, origin top-left, MediaPipe order.
    relative_z : ndarray, shape (21,)
        MediaPipe's relative depth (wrist = 0), in image-width units.
    world_m : ndarray, shape (21, 3)
        MediaPipe's metric hand-centred landmarks [m].
    width, height : int
        Image size the landmarks refer to.
    """

    handedness: str
    score: float
    landmarks_px: np.ndarray
    relative_z: np.ndarray
    world_m: np.ndarray
    width: int
    height: int

    def anatomical_handedness(self, image_is_mirrored: bool) -> str:
        """"left"/"right" of the real hand: MediaPipe's label assumes a mirrored image."""
        label = self.handedness.lower()
        if image_is_mirrored:
            return label
        return {"left": "right", "right": "left"}[label]

    def to_dict(self) -> dict:
        return {"handedness": self.handedness, "score": self.score,
                "landmarks_px": self.landmarks_px.tolist()}


class MediaPipeHands:
    """MediaPipe Hands in a worker process. ``start()`` / ``detect()`` / ``stop()``, or ``with``.

    The worker keeps one ``Hands`` graph; with ``static_image_mode`` every image is detected
    independently, so results do not depend on what came before.
    """

    def __init__(self, cfg: TrackerConfig):
        self.cfg = cfg
        self._proc: subprocess.Popen | None = None
        self._next_id = 0
        self._log = None
        self.info: dict = {}

    @property
    def python(self) -> Path:
        p = Path(self.cfg.python)
        return p if p.is_absolute() else REPO / p

    def start(self) -> "MediaPipeHands":
        if self._proc is not None:
            return self
        if not self.python.exists():
            raise HandTrackerUnavailable(f"hands venv interpreter not found: {self.python} "
                                         "(run: bash tools/setup.sh)")
        settings = {"static_image_mode": self.cfg.static_image_mode, "max_num_hands": self.cfg.max_num_hands,
                    "model_complexity": self.cfg.model_complexity,
                    "min_detection_confidence": self.cfg.min_detection_confidence,
                    "min_tracking_confidence": self.cfg.min_tracking_confidence}
        env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME", "VIRTUAL_ENV")}
        env.setdefault("GLOG_minloglevel", "2")
        env.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
        # The worker's log (TFLite, absl) goes to a temporary file, quoted when the worker fails.
        self._log = tempfile.TemporaryFile()
        self._proc = subprocess.Popen([str(self.python), str(WORKER), "--settings", json.dumps(settings)],
                                      stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=self._log,
                                      text=True, bufsize=1, env=env)
        self.info = self._read_line(self.cfg.start_timeout_s)
        if not self.info.get("ready"):
            self.stop()
            raise HandTrackerUnavailable(f"hand worker did not start: {self.info}")
        return self

    def _log_tail(self, n: int = 400) -> str:
        if self._log is None:
            return ""
        self._log.seek(0)
        return self._log.read().decode("utf-8", "replace")[-n:].strip()

    def stop(self) -> None:
        proc, self._proc = self._proc, None
        if proc is None:
            return
        try:
            if proc.poll() is None:
                proc.stdin.write(json.dumps({"cmd": "quit"}) + "\n")
                proc.stdin.flush()
                proc.wait(timeout=5)
        except (OSError, subprocess.TimeoutExpired):
            proc.kill()
            proc.wait()

    def __enter__(self) -> "MediaPipeHands":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def detect(self, image_bgr: np.ndarray) -> list[Hand2D]:
        """Hands in a BGR uint8 image (H, W, 3); an empty list when there are none."""
        img = np.ascontiguousarray(image_bgr)
        if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
            raise InvalidPerceptionInput(f"expected a uint8 (H, W, 3) BGR image, got {img.dtype} {img.shape}")
        h, w = img.shape[:2]
        return self._request({"width": w, "height": h, "bgr_b64": base64.b64encode(img.tobytes()).decode("ascii")})

    def detect_file(self, path: str | Path) -> list[Hand2D]:
        """Hands in an image file (decoded by OpenCV in the worker, as the reference was)."""
        p = Path(path).resolve()
        if not p.is_file():
            raise InvalidPerceptionInput(f"image not found: {p}")
        return self._request({"image_path": str(p)})

    def _request(self, req: dict) -> list[Hand2D]:
        self.start()
        self._next_id += 1
        req["id"] = self._next_id
        try:
            self._proc.stdin.write(json.dumps(req) + "\n")
            self._proc.stdin.flush()
        except OSError as e:
            self.stop()
            raise HandTrackerUnavailable(f"hand worker is gone: {e}") from e
        rep = self._read_line(self.cfg.request_timeout_s)
        if rep.get("id") != req["id"]:
            self.stop()
            raise HandTrackerUnavailable(f"hand worker answered out of turn: {rep}")
        if not rep.get("ok"):
            raise InvalidPerceptionInput(f"hand worker: {rep.get('error')}: {rep.get('message')}")
        w, h = rep["width"], rep["height"]
        hands = []
        for d in rep["hands"]:
            lm = np.asarray(d["landmarks"], float)
            world = np.asarray(d["world_landmarks_m"], float) if d["world_landmarks_m"] else np.full((21, 3), np.nan)
            hands.append(Hand2D(handedness=d["handedness"], score=float(d["score"]),
                                landmarks_px=lm[:, :2] * [w, h], relative_z=lm[:, 2], world_m=world,
                                width=w, height=h))
        return hands

    def _read_line(self, timeout: float) -> dict:
        proc = self._proc
        box: list = []
        t = threading.Thread(target=lambda: box.append(proc.stdout.readline()), daemon=True)
        t.start()
        t.join(timeout)
        if not box:
            self.stop()
            raise HandTrackerUnavailable(f"hand worker did not answer within {timeout:.0f} s")
        line = box[0]
        if not line:
            code = proc.wait(timeout=5)
            self._proc = None
            raise HandTrackerUnavailable(f"hand worker exited (code {code}): {self._log_tail()}")
        try:
            return json.loads(line)
        except json.JSONDecodeError as e:
            self.stop()
            raise HandTrackerUnavailable(f"hand worker wrote a non-JSON line: {line[:200]!r}") from e


def best_hand(hands: list[Hand2D], what: str = "image") -> Hand2D:
    """The highest-scoring hand; :class:`NoHandFound` when there is none."""
    if not hands:
        raise NoHandFound(f"no hand found in the {what}")
    return max(hands, key=lambda h: h.score)
