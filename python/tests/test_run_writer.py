"""A run written with RunWriter imports with exact counts; images are stored once by content."""

import json
import sqlite3

import numpy as np
import pytest
from PIL import Image

from helpers import import_run, jpeg_file, png_file, rgb, status
from ptp_calib import RunWriter
from ptp_calib.grid import DistanceField, parse_occupancy

ROWS = ["....?", ".##.?", "....#", "?...."]


def write_run(tmp_path):
    """Two episodes, five steps, every kind of image input; returns what was written."""
    imgs = tmp_path / "shots"
    imgs.mkdir()
    a = png_file(imgs, "a.png", 1)
    b = jpeg_file(imgs, "b.jpg", 2)
    grid = parse_occupancy(ROWS)
    expected = {"frontiers": 0, "logged": 0, "computed": 0, "unreachable": 0}
    steps = []
    with RunWriter(tmp_path / "run", dataset="A-EQA", notes="pytest") as run:
        with run.episode("ep-1", "Where can I wash my hands?", scene_id="00826-BFRyYbPCCPE",
                         answer="In the bathroom sink", category="object localization") as ep:
            s = [
                dict(step=0, agent=[0, 0], occupancy=ROWS, resolution_m=0.1, chosen="B",
                     frontiers=[
                         {"id": "A", "image": a, "logit": 2.5, "cell": [0, 4], "key": 1},
                         {"id": "B", "image": rgb(3), "logit": -1e4, "cell": [2, 4], "key": 2},
                         {"id": "C", "image": Image.fromarray(rgb(4)), "logit": 0.5,
                          "cell": [3, 0], "key": "c"}]),
                # The same content again: A by path, B as an array equal to a.png's pixels.
                dict(step=1, agent=[2, 1], trajectory=[[0, 0], [1, 0]], occupancy=grid,
                     resolution_m=0.1, chosen=None,
                     frontiers=[
                         {"id": "A", "image": a, "logit": 1.0, "cell": [0, 4], "key": 1},
                         {"id": "B", "image": rgb(3), "logit": 0.0, "distance_m": 3.5, "key": 2}]),
                dict(step=2, frontiers=[{"id": "A", "image": str(b), "confidence": 0.7},
                                        {"id": "B", "image": b, "confidence": 0.2}]),
            ]
            for st in s:
                ep.step(**st)
            steps += s
        ep2 = run.episode("ep-2", "Is the stove on?")
        s = [dict(step=5, agent=[3, 4], occupancy=ROWS, resolution_m=0.25,
                  frontiers=[{"id": "A", "image": rgb(9), "confidence": 1.0, "cell": [1, 1]},
                             {"id": "B", "image": rgb(10), "confidence": 0.5, "cell": [0, 0]}]),
             dict(step=7, frontiers=[{"id": "A", "image": rgb(9), "logit": 3.0}])]
        for st in s:
            ep2.step(**st)
        steps += s
        # ep2 is closed by leaving the run's block.
    for st in steps:
        for f in st["frontiers"]:
            expected["frontiers"] += 1
            if "distance_m" in f:
                expected["logged"] += 1
            elif "cell" in f and "agent" in st:
                occ = parse_occupancy(st["occupancy"])
                d = DistanceField(occ, tuple(st["agent"])).frontier_cost(tuple(f["cell"]))
                expected["unreachable" if d is None else "computed"] += 1
    return tmp_path / "run", steps, expected


def test_written_run_imports_with_exact_counts(tmp_path, binary):
    folder, steps, want = write_run(tmp_path)
    eps = sorted(p.name for p in (folder / "episodes").iterdir())
    assert eps == ["ep-1", "ep-2"]  # no staging folder left
    # Images stored once per episode by content: ep-1 holds a.png, rgb(3), rgb(4), b.jpg.
    shots = sorted(p.suffix for p in (folder / "episodes" / "ep-1" / "frontier").iterdir())
    assert shots == [".jpg", ".png", ".png", ".png"]
    maps = list((folder / "episodes" / "ep-1" / "maps").iterdir())
    assert len(maps) == 1  # the rows and the array are the same grid
    doc = json.loads((folder / "episodes" / "ep-1" / "episode.json").read_text())
    assert doc["steps"][1]["frontiers"][0]["image"] == doc["steps"][0]["frontiers"][0]["image"]
    assert doc["steps"][0]["chosen"] == "B" and doc["steps"][1]["chosen"] is None
    assert "chosen" not in doc["steps"][2]  # not logged
    assert json.loads((folder / "run.json").read_text()) == {
        "format": "ptp-run", "version": 1, "source": "3d-mem", "dataset": "A-EQA", "notes": "pytest"}

    data = tmp_path / "data"
    s = import_run(binary, data, folder)
    assert s["episodes_new"] == 2 and s["episodes_unchanged"] == 0
    assert s["steps"] == len(steps) == 5
    assert s["frontiers"] == want["frontiers"] == 10
    assert (s["distances_logged"], s["distances_computed"], s["distances_unreachable"]) == (
        want["logged"], want["computed"], want["unreachable"])
    # Frontiers on the unknown cells (0, 4) and (3, 0) and the wall (2, 4) are all reached.
    assert want["unreachable"] == 0 and want["computed"] == 6
    st = status(binary, data)
    assert (st["runs"], st["episodes"], st["steps"], st["frontiers"]) == (1, 2, 5, 10)
    # Distinct snapshots (ep-1: 4, ep-2: 2), occupancy PNGs (1: both episodes log ROWS) and one
    # rendered map per step with a grid (3), each stored once.
    assert st["images"] == 4 + 2 + 1 + 3
    # Scores: the sentinel logit is clamped, never a database error.
    db = sqlite3.connect(data / "ptp.sqlite")
    scores = [r[0] for r in db.execute("SELECT score FROM frontiers ORDER BY id")]
    assert 2.2250738585072014e-308 in scores and all(0 < x <= 1 for x in scores)
    # Importing the same run again changes nothing.
    again = import_run(binary, data, folder)
    assert again["episodes_new"] == 0 and again["episodes_unchanged"] == 2
    assert status(binary, data)["steps"] == 5


def test_key_and_chosen_are_stored(tmp_path, binary):
    """Needs the run format's key/chosen in import (migration 0005 of the ingest branch)."""
    folder, _, _ = write_run(tmp_path)
    data = tmp_path / "data"
    import_run(binary, data, folder)
    db = sqlite3.connect(data / "ptp.sqlite")
    keys = [r[0] for r in db.execute(
        "SELECT f.key_json FROM frontiers f JOIN steps s ON s.id = f.step_id "
        "JOIN episodes e ON e.id = s.episode_id WHERE e.episode_id = 'ep-1' AND s.step = 0 "
        "ORDER BY f.position")]
    assert keys == ["1", "2", '"c"']
    chosen = [tuple(r) for r in db.execute(
        "SELECT s.step, s.chosen, s.chosen_logged FROM steps s JOIN episodes e "
        "ON e.id = s.episode_id WHERE e.episode_id = 'ep-1' ORDER BY s.step")]
    assert chosen == [(0, "B", 1), (1, None, 1), (2, None, 0)]


def test_reopening_a_run_keeps_its_episodes(tmp_path, binary):
    with RunWriter(tmp_path / "run") as run:
        with run.episode("e1", "q?") as ep:
            ep.step(0, [{"id": "A", "image": rgb(1), "logit": 1.0}])
    with RunWriter(tmp_path / "run") as run:  # same run.json: appends
        with pytest.raises(ValueError, match=r"episode_id: 'e1' is already written"):
            run.episode("e1", "q?")
        with run.episode("e2", "q?") as ep:
            ep.step(0, [{"id": "A", "image": rgb(1), "logit": 1.0}])
    with pytest.raises(ValueError, match="run.json: .* different run.json"):
        RunWriter(tmp_path / "run", dataset="other")
    s = import_run(binary, tmp_path / "data", tmp_path / "run")
    assert s["episodes_new"] == 2
