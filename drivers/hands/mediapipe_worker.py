"""MediaPipe Hands worker: JSON lines on stdin -> JSON lines on stdout.

Runs under ``.venv-hands/bin/python`` (``mediapipe==0.10.21``, ``numpy<2``, created by
``tools/setup.sh``), never inside the product's venv, which keeps numpy 2 and open3d. Only the
standard library, numpy, OpenCV and mediapipe are imported here.

Protocol (one JSON object per line):

* start-up: the worker writes ``{"ready": true, "mediapipe": "<version>", ...}``;
* request ``{"id": 1, "image_path": "/abs/img.jpg"}`` or
  ``{"id": 1, "width": W, "height": H, "bgr_b64": "<base64 of H*W*3 uint8 BGR>"}``;
* reply ``{"id": 1, "ok": true, "width": W, "height": H, "hands": [{"handedness": "Left",
  "score": 0.98, "landmarks": [[x, y, z] * 21], "world_landmarks_m": [[x, y, z] * 21]}]}``
  with ``x, y`` normalised to the image (origin top-left) and ``z`` MediaPipe's relative depth;
  or ``{"id": 1, "ok": false, "error": "<code>", "message": "..."}``;
* ``{"cmd": "quit"}`` or end of stdin stops the worker.

Settings come as one JSON argument: ``--settings '{"static_image_mode": true, ...}'``.
"""

from __future__ import annotations

import base64
import json
import os
import sys


def _protocol_stream():
    """A private copy of stdout for the protocol; fd 1 is pointed at stderr so that anything the
    native graph prints cannot corrupt the JSON stream."""
    fd = os.dup(1)
    os.dup2(2, 1)
    return os.fdopen(fd, "w", buffering=1, encoding="utf-8")


def main(argv: list[str]) -> int:
    out = _protocol_stream()
    settings = {"static_image_mode": True, "max_num_hands": 2, "model_complexity": 1,
                "min_detection_confidence": 0.5, "min_tracking_confidence": 0.5}
    if "--settings" in argv:
        settings.update(json.loads(argv[argv.index("--settings") + 1]))
    import cv2
    import mediapipe as mp
    import numpy as np

    hands = mp.solutions.hands.Hands(**settings)
    out.write(json.dumps({"ready": True, "mediapipe": mp.__version__, "numpy": np.__version__,
                          "opencv": cv2.__version__, "settings": settings}) + "\n")
    try:
        for line in sys.stdin:
            line = line.strip()
            if not line:
                continue
            try:
                req = json.loads(line)
            except json.JSONDecodeError as e:
                out.write(json.dumps({"id": None, "ok": False, "error": "bad_request", "message": str(e)}) + "\n")
                continue
            if req.get("cmd") == "quit":
                break
            out.write(json.dumps(_handle(req, hands, cv2, np)) + "\n")
    finally:
        hands.close()
    return 0


def _handle(req: dict, hands, cv2, np) -> dict:
    rid = req.get("id")
    if "image_path" in req:
        bgr = cv2.imread(req["image_path"], cv2.IMREAD_COLOR)
        if bgr is None:
            return {"id": rid, "ok": False, "error": "unreadable_image", "message": f"cannot read {req['image_path']}"}
    elif "bgr_b64" in req:
        w, h = int(req["width"]), int(req["height"])
        buf = base64.b64decode(req["bgr_b64"])
        if len(buf) != w * h * 3:
            return {"id": rid, "ok": False, "error": "bad_request", "message": "bgr_b64 is not H*W*3 bytes"}
        bgr = np.frombuffer(buf, np.uint8).reshape(h, w, 3)
    else:
        return {"id": rid, "ok": False, "error": "bad_request", "message": "need image_path or bgr_b64"}
    # MediaPipe expects RGB; OpenCV decodes BGR (the reference landmarks were made this way).
    res = hands.process(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
    out = []
    for i, lm in enumerate(res.multi_hand_landmarks or []):
        cls = res.multi_handedness[i].classification[0]
        world = res.multi_hand_world_landmarks[i].landmark if res.multi_hand_world_landmarks else []
        out.append({"handedness": cls.label, "score": float(cls.score),
                    "landmarks": [[p.x, p.y, p.z] for p in lm.landmark],
                    "world_landmarks_m": [[p.x, p.y, p.z] for p in world]})
    return {"id": rid, "ok": True, "width": int(bgr.shape[1]), "height": int(bgr.shape[0]), "hands": out}


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
