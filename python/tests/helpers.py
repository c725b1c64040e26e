"""Images and runs the writer tests share."""

import json
from pathlib import Path

import numpy as np
from PIL import Image

from conftest import run


def rgb(seed: int, size=(24, 32)) -> np.ndarray:
    """A small RGB array, different for each seed."""
    r = np.random.default_rng(seed)
    return r.integers(0, 256, size=(size[0], size[1], 3), dtype=np.uint8)


def png_file(folder: Path, name: str, seed: int) -> Path:
    p = folder / name
    Image.fromarray(rgb(seed)).save(p, format="PNG")
    return p


def jpeg_file(folder: Path, name: str, seed: int) -> Path:
    p = folder / name
    Image.fromarray(rgb(seed)).save(p, format="JPEG", quality=90)
    return p


def import_run(binary, data: Path, run_folder: Path, check=True):
    """``ptp-calib --data DATA import RUN --json``: the summary dict (or the process)."""
    out = run(binary, "--data", data, "import", run_folder, "--json", check=check)
    return json.loads(out.stdout) if check else out


def status(binary, data: Path) -> dict:
    return json.loads(run(binary, "--data", data, "status", "--json").stdout)
