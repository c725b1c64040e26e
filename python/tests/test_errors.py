"""Bad values raise ValueError naming the field the way import names it; nothing of a refused
step is written. Where JSON can hold the bad value, the same step written by hand is imported
and the import's message must be the writer's, word for word."""

import json
import math

import numpy as np
import pytest

from conftest import run
from helpers import png_file, rgb
from ptp_calib import RunWriter

GOOD = [{"id": "A", "image": "a.png", "logit": 1.0}, {"id": "B", "image": "b.png", "logit": 0.5}]


def step(**changes):
    s = {"step": 0, "frontiers": [dict(f) for f in GOOD]}
    s.update(changes)
    return s


def frontier(j, **changes):
    fs = [dict(f) for f in GOOD]
    fs[j].update(changes)
    for k, v in list(fs[j].items()):
        if v is DROP:
            del fs[j][k]
    return step(frontiers=fs)


DROP = object()
ROWS = ["....", "..#.", "...."]

# (case, the steps, the writer's message). Every one of these is also checked against import.
CASES = [
    ("nan logit", [frontier(1, logit=math.nan)],
     "steps[0].frontiers[1].logit: must be a finite number, got NaN"),
    ("infinite logit", [frontier(0, logit=-math.inf)],
     "steps[0].frontiers[0].logit: must be a finite number, got -Infinity"),
    ("string logit", [frontier(0, logit="high")],
     "steps[0].frontiers[0].logit: must be a number, got a string"),
    ("confidence above 1", [step(frontiers=[{"id": "A", "image": "a.png", "confidence": 1.5}])],
     "steps[0].frontiers[0].confidence: must be in (0, 1], got 1.5"),
    ("confidence 0", [step(frontiers=[{"id": "A", "image": "a.png", "confidence": 0}])],
     "steps[0].frontiers[0].confidence: must be in (0, 1], got 0"),
    ("both signals", [frontier(0, confidence=0.5)],
     "steps[0].frontiers[0]: needs exactly one of logit, confidence (has both)"),
    ("no signal", [frontier(1, logit=DROP)],
     "steps[0].frontiers[1]: needs exactly one of logit, confidence (has neither)"),
    ("mixed signals", [frontier(1, logit=DROP, confidence=0.5)],
     "steps[0]: mixes logits and confidences; a step's frontiers must all give the same kind"),
    ("duplicate id", [frontier(1, id="A")],
     'steps[0].frontiers[1].id: "A" is used twice in this step'),
    ("empty id", [frontier(0, id=" ")], "steps[0].frontiers[0].id: must not be empty"),
    ("missing id", [frontier(0, id=DROP)], "steps[0].frontiers[0].id: is required"),
    ("missing image", [frontier(1, image=DROP)], "steps[0].frontiers[1].image: is required"),
    ("negative cell", [frontier(0, cell=[-1, 2])],
     "steps[0].frontiers[0].cell[0]: must be an integer >= 0, got -1"),
    ("three-number cell", [frontier(0, cell=[1, 2, 3])],
     "steps[0].frontiers[0].cell: must be a [row, col] pair of integers, got an array"),
    ("negative distance", [frontier(1, distance_m=-1)],
     "steps[0].frontiers[1].distance_m: must be >= 0 metres, got -1"),
    ("negative step", [step(step=-1)], "steps[0].step: must be an integer >= 0, got -1"),
    ("repeated step", [step(step=3), step(step=3)],
     "steps[1].step: step 3 appears twice (also at steps[0])"),
    ("zero resolution", [step(occupancy=ROWS, resolution_m=0)],
     "steps[0].occupancy.resolution_m: must be > 0 metres per cell, got 0"),
    ("ragged rows", [step(occupancy=["...", "..", "..."])],
     "steps[0].occupancy.rows[1]: has 2 cells but rows[0] has 3 (rows must be of equal length)"),
    ("bad map character", [step(occupancy=[".x."])],
     "steps[0].occupancy.rows[0]: column 1 is 'x'; use '.' free, '#' occupied, '?' unknown"),
    ("cell outside the grid", [frontier(0, cell=[3, 1]) | {"occupancy": ROWS}],
     "steps[0].frontiers[0].cell: [3, 1] is outside the occupancy grid (3 rows × 4 cols)"),
    ("agent outside the grid", [step(occupancy=ROWS, agent=[0, 4])],
     "steps[0].agent: [0, 4] is outside the occupancy grid (3 rows × 4 cols)"),
]

# Needs the run format's key and chosen in import (the ingest branch): import ignores them today.
KEY_CHOSEN = [
    ("duplicate key", [frontier(0, key=7) | {"frontiers": [
        {"id": "A", "image": "a.png", "logit": 1.0, "key": 7},
        {"id": "B", "image": "b.png", "logit": 0.5, "key": 7}]}],
     "steps[0].frontiers[1].key: 7 is used twice in this step (also at frontiers[0])"),
    ("boolean key", [frontier(0, key=True)],
     "steps[0].frontiers[0].key: must be a string or an integer, got a boolean"),
    ("empty key", [frontier(0, key="")], "steps[0].frontiers[0].key: must not be empty"),
    ("chosen not a frontier", [step(chosen="Z")],
     'steps[0].chosen: "Z" is not the id of a frontier of this step'),
    ("chosen a number", [step(chosen=1)],
     "steps[0].chosen: must be the id of a frontier of this step or null, got a number"),
]


def write_steps(run_folder, shots, steps):
    """Writes the steps with RunWriter; returns the ValueError text (or None)."""
    with RunWriter(run_folder) as run:
        ep = run.episode("e", "Where is the sink?")
        try:
            for s in steps:
                kwargs = dict(s)
                kwargs["frontiers"] = [
                    {k: (shots / v if k == "image" else v) for k, v in f.items()}
                    for f in s["frontiers"]]
                ep.step(**kwargs)
        except ValueError as e:
            return str(e)
        ep.close()
    return None


def import_message(binary, tmp_path, steps):
    """Imports the same steps written as JSON by hand: import's problem lines."""
    folder = tmp_path / "by-hand"
    ep = folder / "episodes" / "e"
    ep.mkdir(parents=True)
    (folder / "run.json").write_text('{"format": "ptp-run", "version": 1}')
    png_file(ep, "a.png", 1)
    png_file(ep, "b.png", 2)
    out = []
    for s in steps:
        s = dict(s)
        if "occupancy" in s:
            s["occupancy"] = {"rows": s["occupancy"], "resolution_m": s.pop("resolution_m", 0.1)}
        out.append(s)
    (ep / "episode.json").write_text(json.dumps(
        {"episode_id": "e", "question": "Where is the sink?", "steps": out}))
    proc = run(binary, "--data", tmp_path / "data", "import", folder, check=False)
    assert proc.returncode != 0, f"import accepted {out}"
    return proc.stderr


@pytest.mark.parametrize("case,steps,message", CASES + KEY_CHOSEN, ids=[c[0] for c in CASES + KEY_CHOSEN])
def test_bad_values_name_the_field_as_import_does(tmp_path, binary, case, steps, message):
    shots = tmp_path / "shots"
    shots.mkdir()
    png_file(shots, "a.png", 1)
    png_file(shots, "b.png", 2)
    assert write_steps(tmp_path / "run", shots, steps) == message
    # Nothing of the refused step was written: the first step's episode (if any) holds one step.
    eps = [p for p in (tmp_path / "run" / "episodes").iterdir()]
    if len(steps) == 1:
        assert eps == [], "a refused first step leaves no episode"
    assert f"episodes/e/episode.json: {message}" in import_message(binary, tmp_path, steps)


def test_writer_only_refusals(tmp_path):
    shots = tmp_path / "shots"
    shots.mkdir()
    good = png_file(shots, "a.png", 1)
    (shots / "notes.txt").write_text("not an image")
    cut = shots / "cut.png"
    cut.write_bytes(good.read_bytes()[:60])
    with RunWriter(tmp_path / "run") as run:
        with pytest.raises(ValueError, match=r"^episode_id: 'a/b' cannot be a folder name"):
            run.episode("a/b", "q?")
        with pytest.raises(ValueError, match=r"^episode_id: '\.hidden' cannot be a folder name"):
            run.episode(".hidden", "q?")
        with pytest.raises(ValueError, match=r'^category: "all" is reserved'):
            run.episode("x", "q?", category="all")
        with pytest.raises(ValueError, match=r"^question: must not be empty"):
            run.episode("x", "  ")
        ep = run.episode("e", "q?")
        ep.step(0, [{"id": "A", "image": good, "logit": 1.0}])
        before = sorted(p.name for p in ep._dir.rglob("*"))
        bad = [
            ({"id": "A", "image": shots / "missing.png", "logit": 1.0},
             r"^steps\[1\]\.frontiers\[0\]\.image: cannot read .*missing\.png"),
            ({"id": "A", "image": shots / "notes.txt", "logit": 1.0},
             r"^steps\[1\]\.frontiers\[0\]\.image: .*notes\.txt is not a PNG or JPEG image"),
            ({"id": "A", "image": cut, "logit": 1.0},
             r"^steps\[1\]\.frontiers\[0\]\.image: does not decode as an image"),
            ({"id": "A", "image": np.zeros((4, 4), np.uint8), "logit": 1.0},
             r"^steps\[1\]\.frontiers\[0\]\.image: must be an HxWx3 \(or HxWx4\) uint8 array"),
            ({"id": "A", "image": rgb(5).astype(np.float32), "logit": 1.0},
             r"^steps\[1\]\.frontiers\[0\]\.image: must be an HxWx3"),
            ({"id": "A", "image": 7, "logit": 1.0},
             r"^steps\[1\]\.frontiers\[0\]\.image: must be an image path, a PIL image"),
            ({"id": "A", "image": good, "logits": 1.0},
             r"^steps\[1\]\.frontiers\[0\]\.logits: unknown field; a frontier has id, image"),
            ({"id": "ABCDEFGHIJKLMNOPQ", "image": good, "logit": 1.0},
             r"^steps\[1\]\.frontiers\[0\]\.id: is 17 characters long; at most 16"),
            ({"id": "A", "image": good, "logit": np.float32("nan")},
             r"^steps\[1\]\.frontiers\[0\]\.logit: must be a finite number, got NaN"),
            ({"id": "A", "image": good, "logit": True},
             r"^steps\[1\]\.frontiers\[0\]\.logit: must be a number, got a boolean"),
        ]
        for f, pattern in bad:
            with pytest.raises(ValueError, match=pattern):
                ep.step(1, [{"id": "Z", "image": good, "logit": 0.0}, f] if False else [f])
        with pytest.raises(ValueError, match=r"^steps\[1\]\.occupancy: pixel \(row 0, col 1\) has grey value 5"):
            ep.step(1, [{"id": "A", "image": good, "logit": 1.0}],
                    occupancy=np.array([[255, 5]], np.uint8))
        with pytest.raises(ValueError, match=r"^steps\[1\]\.frontiers: must hold at least one frontier"):
            ep.step(1, [])
        # None of the refusals stored a file or a step.
        assert sorted(p.name for p in ep._dir.rglob("*")) == before and ep.steps == 1
        ep.close()
        with pytest.raises(ValueError, match="episode 'e' is closed"):
            ep.step(1, [{"id": "A", "image": good, "logit": 1.0}])
        empty = run.episode("empty", "q?")
        empty.close()  # no step: nothing to write (the format needs one), no error
        assert not empty.written and ep.written
    assert sorted(p.name for p in (tmp_path / "run" / "episodes").iterdir()) == ["e"]
