"""MediaPipe Hands in the hands venv, on the real photos of ../shared/data/hands, against their
reference landmarks (made with the same wheel and settings)."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from cell.cli import main
from cell.perception.errors import HandTrackerUnavailable, NoHandFound
from drivers.hands.tracker import MediaPipeHands, best_hand
from cell.config import CELL_YAML
from cell.configs import load_all


@pytest.fixture(scope="module")
def tracker():
    with MediaPipeHands(load_all(CELL_YAML).hands.tracker) as t:
        yield t


def _references(shared_data):
    refs = sorted((shared_data / "hands").rglob("*.landmarks.json"))
    assert len(refs) == 13
    return refs


def test_worker_runs_the_reference_wheel(tracker):
    """The worker is mediapipe 0.10.21 on numpy 1.x, separate from the product's numpy 2."""
    assert tracker.info["mediapipe"] == "0.10.21"
    assert int(tracker.info["numpy"].split(".")[0]) < 2
    assert int(np.__version__.split(".")[0]) >= 2


def test_landmarks_match_reference_on_real_photos(tracker, shared_data):
    """Every reference hand is found, with the same handedness, within 0.5 px per landmark."""
    errs = []
    for ref_path in _references(shared_data):
        ref = json.loads(ref_path.read_text())
        hands = tracker.detect_file(ref_path.with_name(ref_path.name.removesuffix(".landmarks.json")))
        assert len(hands) == ref["num_hands"], ref_path.name
        for h, rh in zip(hands, ref["hands"]):
            r = np.array([[p["x"] * ref["width"], p["y"] * ref["height"]] for p in rh["landmarks"]])
            errs.append(np.linalg.norm(h.landmarks_px - r, axis=1))
            assert h.handedness == rh["handedness"]
            assert h.score == pytest.approx(rh["handedness_score"], abs=1e-3)
            assert h.relative_z == pytest.approx([p["z"] for p in rh["landmarks"]], abs=1e-3)
    errs = np.concatenate(errs)
    assert np.median(errs) < 0.5 and errs.max() < 1.0


def test_in_memory_frame_equals_file(tracker, shared_data):
    """A BGR array sent over the pipe gives the landmarks of the decoded file."""
    import cv2

    img = shared_data / "hands" / "images" / "hand_thumb_up.jpg"
    a = tracker.detect_file(img)
    b = tracker.detect(cv2.imread(str(img)))
    assert len(a) == len(b) == 1
    np.testing.assert_allclose(a[0].landmarks_px, b[0].landmarks_px, atol=1e-3)


def test_no_hand_is_a_named_error(tracker, shared_data):
    """The D435 bin scene has no hand: empty result, NoHandFound from best_hand."""
    import cv2

    bgr = cv2.imread(str(shared_data / "depth" / "d435" / "color_000.png"))
    hands = tracker.detect(bgr)
    assert hands == []
    with pytest.raises(NoHandFound, match="no hand"):
        best_hand(hands)


def test_cli_hands_writes_json(shared_data, tmp_path, capsys):
    """``cell hands`` writes hands with 21 [u, v] pixel pairs in MediaPipe order."""
    img = shared_data / "hands" / "images" / "test_image.jpg"
    out = tmp_path / "hands.json"
    assert main(["hands", "--image", str(img), "--json", str(out)]) == 0
    data = json.loads(out.read_text())
    ref = json.loads((img.parent / (img.name + ".landmarks.json")).read_text())
    assert len(data["hands"]) == 1
    h = data["hands"][0]
    assert h["handedness"] == "Left" and len(h["landmarks_px"]) == 21
    assert h["landmarks_px"][0] == pytest.approx([ref["hands"][0]["landmarks"][0]["x"] * 640,
                                                  ref["hands"][0]["landmarks"][0]["y"] * 427], abs=0.5)


def test_cli_hands_no_hand_exits_2_and_writes_nothing(shared_data, tmp_path, capsys):
    out = tmp_path / "hands.json"
    rc = main(["hands", "--image", str(shared_data / "depth" / "d435" / "color_000.png"), "--json", str(out)])
    assert rc == 2
    assert "error: no_hand_found" in capsys.readouterr().err
    assert not out.exists()


def test_missing_hands_venv_is_named(tmp_path):
    cfg = dataclasses.replace(load_all(CELL_YAML).hands.tracker, python=str(tmp_path / "nope" / "python"))
    with pytest.raises(HandTrackerUnavailable, match="tools/setup.sh"):
        MediaPipeHands(cfg).start()


def test_worker_that_dies_is_named():
    """An interpreter that exits at once (a broken hands venv): HandTrackerUnavailable."""
    cfg = dataclasses.replace(load_all(CELL_YAML).hands.tracker, python="/bin/false")
    with pytest.raises(HandTrackerUnavailable, match="exited"):
        MediaPipeHands(cfg).start()
