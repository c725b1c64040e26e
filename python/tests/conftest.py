"""Shared fixtures: the package from this checkout, the ptp-calib binary, an ECDF file."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

PYTHON_DIR = Path(__file__).resolve().parents[1]
REPO = PYTHON_DIR.parent
sys.path.insert(0, str(PYTHON_DIR))


@pytest.fixture(scope="session")
def binary() -> Path:
    """``ptp-calib``: ``$PTP_CALIB_BIN``, else the repo's debug build (``cargo build``)."""
    p = Path(os.environ.get("PTP_CALIB_BIN", REPO / "target" / "debug" / "ptp-calib"))
    if not p.is_file():
        pytest.fail(f"the ptp-calib binary {p} is missing: run `cargo build` or set PTP_CALIB_BIN")
    return p


def write_ecdf(folder: Path, scores, name="ecdf.json") -> Path:
    """An ECDF artifact holding ``scores`` (sorted here)."""
    p = folder / name
    s = sorted(scores)
    p.write_text(json.dumps({"format": "ptp-ecdf", "version": 1, "n": len(s), "scores": s,
                             "source": {"policy": "both"}}))
    return p


def run(binary: Path, *args, stdin: str = "", check: bool = True) -> subprocess.CompletedProcess:
    """Runs the binary, returning the completed process (stdout/stderr as text)."""
    out = subprocess.run([str(binary), *map(str, args)], input=stdin, capture_output=True,
                         text=True, timeout=600)
    if check and out.returncode != 0:
        raise AssertionError(f"{binary} {' '.join(map(str, args))} exited {out.returncode}:\n"
                             f"{out.stderr}")
    return out
