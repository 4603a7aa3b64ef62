"""The skill library's key (``SkillLibrary._key``, orjson with sorted keys, ``json.dumps`` for
what orjson writes ambiguously or refuses) tells two records apart exactly when
``json.dumps(record, sort_keys=True)`` does, and a job's record read back from the store (a JSON
round trip) finds the skill remembered at teach time."""

from __future__ import annotations

import itertools
import json

import numpy as np

from cell.grasp.skill import SkillLibrary


def _hand_record(rng) -> dict:
    return {"object": "builtin_mug", "kind": "hand", "method": "lfd_isf", "source": "camera",
            "handedness": "left", "landmarks_object": rng.normal(0, 0.05, (21, 3)).tolist(),
            "approach": [0.0, -1.0, 0.0], "closing_axis": [1.0, 0.0, 0.0], "aperture": 0.041,
            "contact_center": [0.01, 0.02, 0.05], "grasp_point": [0.01, 0.02, 0.05], "n_contact": 312,
            "hand2object": rng.normal(size=16).tolist(),
            "localisation": {"method": "fast", "fitness": 1.0, "rmse_m": 0.0014}}


def test_key_separates_records_as_json_dumps_does():
    rng = np.random.default_rng(0)
    base = _hand_record(rng)
    variants = [base, json.loads(json.dumps(base)), dict(reversed(list(base.items())))]
    for field, values in (("aperture", [0.041, float("nan"), None, np.float64(0.041), 0.0410000000000001,
                                        float("inf"), 1, 1.0, True, 2 ** 70, -0.0, 0.0]),
                          ("handedness", ["left", "right", "null", "l\u00e9ft"]),
                          ("localisation", [{"fitness": 1.0}, {"fitness": None}, {"fitness": float("nan")},
                                            {"fitness": 1}, {}])):
        for v in values:
            variants.append({**base, field: v})
    variants.append({**base, "landmarks_object": [tuple(p) for p in base["landmarks_object"]]})
    variants.append({**base, "landmarks_object": base["landmarks_object"][:-1]})
    keys = [SkillLibrary._key(r) for r in variants]
    texts = [json.dumps(r, sort_keys=True) for r in variants]
    for (ka, ta), (kb, tb) in itertools.combinations(zip(keys, texts), 2):
        assert (ka == kb) == (ta == tb)
    assert len(set(texts)) >= 18  # the variants are mostly different records


def test_key_is_the_fast_one_for_the_hand_record_and_the_same_after_a_round_trip():
    rng = np.random.default_rng(1)
    rec = _hand_record(rng)
    key = SkillLibrary._key(rec)
    assert not key.startswith(b"\x00")  # orjson's text, not the json.dumps fallback
    assert SkillLibrary._key(json.loads(json.dumps(rec))) == key
    assert SkillLibrary._key({**rec, "aperture": np.float64(rec["aperture"])}) == key
    # a record with a null (NaN or None) or what orjson refuses takes the fallback, consistently
    for odd in ({**rec, "aperture": None}, {**rec, "aperture": float("nan")}, {**rec, "n_contact": 2 ** 70}):
        k = SkillLibrary._key(odd)
        assert k.startswith(b"\x00") and k == SkillLibrary._key(json.loads(json.dumps(odd)))


def test_a_stored_record_finds_the_taught_skill():
    rng = np.random.default_rng(2)
    lib = SkillLibrary(0.01, 0.01)
    rec, other = _hand_record(rng), _hand_record(rng)
    taught, taught_other = object(), object()
    lib.remember(rec, taught)
    lib.remember(other, taught_other)
    # the model is only needed to build a skill not yet known: a hit never touches it
    assert lib.skill(None, json.loads(json.dumps(rec))) is taught
    assert lib.skill(None, json.loads(json.dumps(other))) is taught_other
