"""load_ecdf refuses what the binary refuses; prune's own argument errors name the argument."""

import json
import math

import numpy as np
import pytest

from conftest import run
from ptp_calib import MIN_SCORE, Ecdf, load_ecdf, prune, step_scores

BAD_ARTIFACTS = [
    ({"format": "ptp-ecdf", "version": 1, "n": 2, "scores": [0.7, 0.2]}, "scores[1]: scores must be sorted ascending"),
    ({"format": "ptp-ecdf", "version": 1, "n": 1, "scores": [1.5]}, "scores[0]"),
    ({"format": "ptp-ecdf", "version": 1, "n": 1, "scores": [0]}, "scores[0]"),
    ({"format": "ptp-ecdf", "version": 1, "n": 0, "scores": []}, "scores: the pool is empty"),
    ({"format": "ptp-ecdf", "version": 2, "n": 1, "scores": [0.5]}, "version"),
    ({"format": "other", "version": 1, "n": 1, "scores": [0.5]}, "format"),
    ({"format": "ptp-ecdf", "version": 1, "n": 5, "scores": [0.5]}, "n: says 5 but scores holds 1 values"),
    ({"format": "ptp-ecdf", "version": 1, "n": 1}, "scores"),
    ({"format": "ptp-ecdf", "version": 1, "n": 1, "scores": ["0.5"]}, "scores[0]"),
    ({"format": "ptp-ecdf", "version": 1, "n": 1, "scores": [math.nan]}, "NaN"),
]


@pytest.mark.parametrize("art,needle", BAD_ARTIFACTS)
def test_load_ecdf_refuses_what_the_binary_refuses(tmp_path, binary, art, needle):
    p = tmp_path / "ecdf.json"
    p.write_text(json.dumps(art))
    with pytest.raises(ValueError) as e:
        load_ecdf(p)
    assert str(e.value).startswith(f"{p}: ") and needle in str(e.value), str(e.value)
    out = run(binary, "prune", "--ecdf", p, "--alpha", 0.5, check=False)
    assert out.returncode == 2, out.stderr


def test_load_ecdf_reads_a_good_artifact(tmp_path):
    p = tmp_path / "ecdf.json"
    p.write_text(json.dumps({"format": "ptp-ecdf", "version": 1, "n": 3, "scores": [0.1, 0.1, 1],
                             "source": {"policy": "both", "bad": 3}}))
    e = load_ecdf(p)
    assert e.n == 3 and e.scores.tolist() == [0.1, 0.1, 1.0] and e.source["bad"] == 3
    assert e.p_values([0.1, 0.05, 1.0]).tolist() == [0.5, 1.0, 0.25]
    with pytest.raises(ValueError, match="cannot read"):
        load_ecdf(tmp_path / "missing.json")


def test_prune_argument_errors_name_the_argument():
    e = Ecdf([0.2, 0.4])
    cases = [
        (dict(logits=[1.0, math.nan], distances=[1, 1]), r"logits\[1\]: must be a finite number, got nan"),
        (dict(logits=[1.0, "x"], distances=[1, 1]), r"logits\[1\]: must be a number"),
        (dict(confidences=[0.5, 0.0], distances=[1, 1]), r"confidences\[1\]: must be in \(0, 1\]"),
        (dict(logits=[1.0], confidences=[0.5], distances=[1]), "exactly one of logits, confidences"),
        (dict(logits=[], distances=[]), "logits: a step needs at least one frontier"),
        (dict(logits=[0.0] * 257, distances=[1] * 257), "more than 256 frontiers"),
        (dict(logits=[1.0, 2.0], distances=[1, -1]), r"distances\[1\]: must be >= 0"),
        (dict(logits=[1.0, 2.0], distances=[1]), "distances: 1 distances for 2 frontiers"),
        (dict(logits=[1.0, 2.0], distances=[1, None]), r"distances\[1\]: frontier 1 needs a distance or a cell"),
        (dict(logits=[1.0], cells=[[0, 0]]), "occupancy: needed"),
        (dict(logits=[1.0], cells=[[0, 0]], occupancy=[".."]), "agent: needed"),
        (dict(logits=[1.0], cells=[[0, 5]], occupancy=[".."], agent=[0, 0]), r"cells\[0\]: \[0, 5\] is outside the 1×2 grid"),
        (dict(logits=[1.0], cells=[[0, 1]], occupancy=[".."], agent=[3, 0]), r"agent: \[3, 0\] is outside"),
        (dict(logits=[1.0], cells=[[0, 1]], occupancy=[".", ".."], agent=[0, 0]), r"occupancy.rows\[1\]: has 2 cells"),
        (dict(logits=[1.0], cells=[[0, 1]], occupancy=np.array([[255, 3]]), agent=[0, 0]), r"pixel \(row 0, col 1\) has grey value 3"),
        (dict(logits=[1.0], cells=[[0, 1]], occupancy=[".."], agent=[0, 0], resolution_m=0), "resolution_m: must be a finite number > 0"),
        (dict(logits=[1.0], distances=[1], alpha=0), r"alpha: must be in \(0, 1\]"),
        (dict(logits=[1.0], distances=[1], alpha=True), r"alpha: must be in \(0, 1\]"),
        (dict(logits=[1.0], distances=[1], on_empty="none"), "on_empty: must be keep-all or argmax"),
        (dict(logits=[1.0, 2.0], distances=[1, 1], ids=["A", "A"]), r"ids\[1\]: duplicate id 'A'"),
    ]
    for kwargs, pattern in cases:
        with pytest.raises(ValueError, match=pattern):
            prune(e, **kwargs)


def test_numpy_inputs_and_defaults():
    e = Ecdf([0.05, 0.1, 0.2, 0.3])
    out = prune(e, logits=np.array([2.0, -3.0]), distances=np.array([3.5, 1.0]), alpha=np.float64(0.5))
    assert out["kept"] == ["A"] and out["chosen"] == "A" and out["fallback"] is False
    assert step_scores(logits=[0.0, -1e4]) == [1.0, MIN_SCORE]
    assert MIN_SCORE == np.finfo(np.float64).tiny
