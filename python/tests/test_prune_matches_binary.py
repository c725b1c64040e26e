"""The package's prune equals ``ptp-calib prune`` field by field on thousands of random steps.

Steps mix logits (ties, sentinels, huge gaps) and confidences, given distances and occupancy
grids (as rows and as arrays) with frontiers on free, unknown and occupied cells beside free
space, agents on non-free cells, unreachable pockets, ties in distance, and small α (fallback)
under both ``on_empty`` policies. All steps of one setting go through one prune process.
"""

import json
import random

import numpy as np
import pytest

from conftest import run, write_ecdf
from ptp_calib import load_ecdf, prune
from ptp_calib.core import default_ids

STEPS_PER_SETTING = 400
SETTINGS = [(a, e) for a in (0.05, 0.3, 0.9, 1.0) for e in ("keep-all", "argmax")]
FIELDS = ("confidences", "scores", "p_values", "distances", "kept", "pruned", "chosen", "fallback")


def random_grid(rng: random.Random):
    rows, cols = rng.randint(1, 18), rng.randint(1, 18)
    free = rng.choice([0.5, 0.7, 0.9])
    grid = [[rng.choices(".#?", [free, (1 - free) / 2, (1 - free) / 2])[0] for _ in range(cols)]
            for _ in range(rows)]
    return ["".join(r) for r in grid]


def boundary_cells(rows):
    """Non-free cells with a free 8-neighbour: where 3D-Mem puts frontiers."""
    out = []
    h, w = len(rows), len(rows[0])
    for r in range(h):
        for c in range(w):
            if rows[r][c] == ".":
                continue
            if any(0 <= r + dr < h and 0 <= c + dc < w and rows[r + dr][c + dc] == "."
                   for dr in (-1, 0, 1) for dc in (-1, 0, 1)):
                out.append((r, c))
    return out


def random_signal(rng: random.Random, k: int):
    kind = rng.random()
    if kind < 0.6:
        z = [rng.randint(-40, 10) / 10 for _ in range(k)]
        if rng.random() < 0.15:
            z[rng.randrange(k)] = -1e4  # a logger's sentinel
        if rng.random() < 0.05:
            z[rng.randrange(k)] = -740.0  # exp gives a subnormal
        if rng.random() < 0.05:
            z = [3.0] * k  # all tied
        return "logit", z
    c = [rng.randint(1, 20) / 20 for _ in range(k)]
    if rng.random() < 0.05:
        c[rng.randrange(k)] = 1e-310  # a subnormal confidence
    return "confidence", c


def random_step(rng: random.Random, i: int):
    k = rng.choice([1, 2, 3, 4, 5, 6, 8, 10, 12]) if rng.random() < 0.97 else rng.randint(13, 256)
    kind, values = random_signal(rng, k)
    step = {"step": i}
    frontiers = [{"id": f, kind: v} for f, v in zip(default_ids(k), values)]
    step["frontiers"] = frontiers
    mode = rng.random()
    grid = None
    if mode < 0.3:
        for f in frontiers:
            f["distance_m"] = rng.randint(0, 12) / 4  # coarse: ties in distance
    else:
        grid = random_grid(rng)
        h, w = len(grid), len(grid[0])
        edge = boundary_cells(grid)
        agent = [rng.randrange(h), rng.randrange(w)]
        step["agent"] = agent
        step["occupancy"] = {"rows": grid, "resolution_m": rng.choice([0.05, 0.1, 0.25, 1.0])}
        for f in frontiers:
            u = rng.random()
            if u < 0.5 and edge:
                f["cell"] = list(rng.choice(edge))
            elif u < 0.9:
                f["cell"] = [rng.randrange(h), rng.randrange(w)]
            else:
                f["distance_m"] = rng.randint(0, 40) / 8
                if rng.random() < 0.5:
                    f["cell"] = [rng.randrange(h), rng.randrange(w)]  # the logged distance wins
    return step, grid


def python_answer(ecdf, step, grid, alpha, on_empty, as_array: bool):
    fs = step["frontiers"]
    kind = "logit" if "logit" in fs[0] else "confidence"
    values = [f[kind] for f in fs]
    occ = None
    if grid is not None:
        occ = grid
        if as_array:
            occ = np.array([[{".": 255, "#": 0, "?": 127}[ch] for ch in row] for row in grid],
                           dtype=np.uint8)
    return prune(
        ecdf,
        logits=values if kind == "logit" else None,
        confidences=values if kind == "confidence" else None,
        distances=[f.get("distance_m") for f in fs],
        cells=[f.get("cell") for f in fs],
        occupancy=occ,
        resolution_m=step["occupancy"]["resolution_m"] if grid is not None else 0.1,
        agent=step.get("agent"),
        alpha=alpha,
        on_empty=on_empty,
        ids=[f["id"] for f in fs],
    )


@pytest.mark.parametrize("pool_kind", ["coarse", "fine"])
def test_prune_equals_the_binary_field_by_field(tmp_path, binary, pool_kind):
    rng = random.Random(20 + len(pool_kind))
    if pool_kind == "coarse":
        # Coarse pool values so that scores tie with pool values.
        pool = [rng.randint(1, 50) / 50 for _ in range(300)] + [1.0, 2.2250738585072014e-308]
    else:
        pool = [rng.random() ** 3 or 0.5 for _ in range(3600)]
    ecdf_path = write_ecdf(tmp_path, pool)
    ecdf = load_ecdf(ecdf_path)
    compared = 0
    for s, (alpha, on_empty) in enumerate(SETTINGS):
        steps = [random_step(rng, i) for i in range(STEPS_PER_SETTING)]
        lines = "".join(json.dumps(st) + "\n" for st, _ in steps)
        out = run(binary, "prune", "--ecdf", ecdf_path, "--alpha", alpha, "--on-empty", on_empty,
                  stdin=lines)
        answers = [json.loads(line) for line in out.stdout.splitlines()]
        assert len(answers) == len(steps)
        for i, ((st, grid), want) in enumerate(zip(steps, answers)):
            got = python_answer(ecdf, st, grid, alpha, on_empty, as_array=(i + s) % 2 == 0)
            for field in FIELDS:
                assert got[field] == want[field], (
                    f"alpha {alpha} {on_empty}, step {json.dumps(st)}: {field}: "
                    f"python {got[field]} vs binary {want[field]}")
            compared += 1
    assert compared == len(SETTINGS) * STEPS_PER_SETTING


def test_the_random_steps_cover_every_case(tmp_path, binary):
    """The generator above reaches what the comparison is meant to cover."""
    rng = random.Random(21)
    ecdf = load_ecdf(write_ecdf(tmp_path, [rng.randint(1, 50) / 50 for _ in range(300)]))
    seen = set()
    for i in range(STEPS_PER_SETTING * 2):
        st, grid = random_step(rng, i)
        got = python_answer(ecdf, st, grid, 0.05, "argmax", as_array=False)
        fs = st["frontiers"]
        if got["fallback"]:
            seen.add("fallback")
        if any(s == 2.2250738585072014e-308 for s in got["scores"]):
            seen.add("clamped")
        if None in got["distances"]:
            seen.add("unreachable")
        if got["chosen"] is None:
            seen.add("no choice")
        if len(set(d for d in got["distances"] if d is not None)) < len(
                [d for d in got["distances"] if d is not None]):
            seen.add("distance tie")
        if grid is not None:
            for f, d in zip(fs, got["distances"]):
                if "cell" in f and "distance_m" not in f and d is not None:
                    r, c = f["cell"]
                    if grid[r][c] != "." and [r, c] != st["agent"]:
                        seen.add("boundary frontier reached")
        if len(fs) > 100:
            seen.add("large K")
    assert seen == {"fallback", "clamped", "unreachable", "no choice", "distance tie",
                    "boundary frontier reached", "large K"}, seen
