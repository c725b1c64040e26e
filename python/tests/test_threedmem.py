"""A fake TSDFPlanner with 3D-Mem's attribute names, logged with step_from_planner, imports
(frontiers on unknown cells reached by the boundary rule) and prunes like the binary."""

import json
from dataclasses import dataclass, field
from typing import Optional

import numpy as np
from PIL import Image

from conftest import run, write_ecdf
from helpers import import_run, rgb, status
from ptp_calib import RunWriter, load_ecdf
from ptp_calib.threedmem import choose_frontier, step_from_planner


@dataclass
class Frontier:  # as 3D-Mem's src/tsdf_planner.py declares it
    position: np.ndarray
    orientation: np.ndarray
    region: np.ndarray
    frontier_id: int
    image: Optional[str] = None
    target_detected: bool = False
    feature: object = None

    def __eq__(self, other):  # 3D-Mem compares regions and raises on other types
        if not isinstance(other, Frontier):
            raise TypeError("Cannot compare Frontier with non-Frontier object.")
        return np.array_equal(self.region, other.region)


@dataclass
class SnapShot:
    image: str
    color: tuple
    obs_point: np.ndarray
    full_obj_list: dict = field(default_factory=dict)
    cluster: list = field(default_factory=list)
    position: np.ndarray = None


class TSDFPlanner:
    """The attributes update_frontier_map leaves behind, on a 20 × 30 voxel map: explored space
    on the left (island), unexplored on the right from column 20, a wall in row 10."""

    def __init__(self):
        h, w = 20, 30
        self._voxel_size = 0.1
        self.unexplored = np.zeros((h, w), dtype=int)
        self.unexplored[:, 20:] = 1
        self.occupied = np.zeros((h, w), dtype=int)
        self.occupied[10, :15] = 1
        self.island = (self.unexplored == 0) & (self.occupied == 0)
        self.unoccupied = ~self.occupied.astype(bool)
        self.frontiers = []
        self.max_point = None
        self.target_point = None

    def add_frontier(self, pos, fid, image):
        region = np.zeros(self.unexplored.shape, dtype=bool)
        region[pos[0], pos[1]] = True
        f = Frontier(position=np.array(pos), orientation=np.array([0.0, 1.0]), region=region,
                     frontier_id=fid, image=image)
        self.frontiers.append(f)
        return f


def test_planner_steps_log_import_and_prune(tmp_path, binary):
    frontier_dir = tmp_path / "frontier"
    frontier_dir.mkdir()
    planner = TSDFPlanner()
    # 3D-Mem puts frontiers where explored meets unexplored: (4, 20) and (15, 20) lie on
    # unexplored cells, (12, 19) on an island cell, (10, 3) on the wall's edge.
    for i, (pos, fid) in enumerate([((4, 20), 11), ((15, 20), 12), ((12, 19), 13), ((10, 3), 14)]):
        Image.fromarray(rgb(i)).save(frontier_dir / f"0_{i}.png")
        planner.add_frontier(pos, fid, f"0_{i}.png")
    agent = np.array([5, 5])
    snapshot = SnapShot(image="0-view_0.png", color=(0.1, 0.2, 0.3), obs_point=np.array([5, 5, 0]))
    logits = [[2.0, 1.5, -1.0, 0.3], [1.0, 2.0, 0.5, -0.5], [0.2, 0.1, 3.0, 0.0]]
    logged = []
    with RunWriter(tmp_path / "run", source="3d-mem", dataset="A-EQA") as run_writer:
        with run_writer.episode("q-001", "Where is the kettle?", scene_id="00826") as ep:
            for t, max_point in enumerate([planner.frontiers[1], snapshot, None]):
                planner.max_point = max_point
                s = step_from_planner(planner, t, agent, logits=logits[t], image_dir=str(frontier_dir),
                                      trajectory=[[5, 3], [5, 4]] if t else None)
                ep.step(**s)
                logged.append(s)
    s0 = logged[0]
    # What is read, exactly as SPEC section 13 says.
    assert [f["id"] for f in s0["frontiers"]] == ["A", "B", "C", "D"]
    assert [f["cell"] for f in s0["frontiers"]] == [[4, 20], [15, 20], [12, 19], [10, 3]]
    assert [f["key"] for f in s0["frontiers"]] == [11, 12, 13, 14]
    assert s0["frontiers"][2]["image"] == str(frontier_dir / "0_2.png")
    assert s0["resolution_m"] == 0.1
    occ = s0["occupancy"]
    assert occ.dtype == np.uint8 and occ.shape == (20, 30)
    assert (occ[10, 3], occ[4, 20], occ[4, 5]) == (0, 127, 255)
    assert set(np.unique(occ)) == {0, 127, 255}
    assert [s["chosen"] for s in logged] == ["B", None, None]
    # Import: every frontier reached, those on unexplored cells and the wall from a free neighbour.
    data = tmp_path / "data"
    summary = import_run(binary, data, tmp_path / "run")
    assert (summary["episodes_new"], summary["steps"], summary["frontiers"]) == (1, 3, 12)
    assert (summary["distances_computed"], summary["distances_unreachable"]) == (12, 0)
    st = status(binary, data)
    assert (st["episodes"], st["steps"], st["frontiers"]) == (1, 3, 12)
    # The same frontier images across the three steps were stored once.
    shots = list((tmp_path / "run" / "episodes" / "q-001" / "frontier").iterdir())
    assert len(shots) == 4

    # Pruning with an export: the package's choice equals `ptp-calib prune`'s.
    pool = [0.05, 0.1, 0.2, 0.3, 0.4, 0.6]
    ecdf_path = write_ecdf(tmp_path, pool)
    ecdf = load_ecdf(ecdf_path)
    chars = {255: ".", 0: "#", 127: "?"}
    rows = ["".join(chars[v] for v in r) for r in occ.tolist()]
    for t in range(3):
        chosen, out = choose_frontier(ecdf, planner, agent, logits=logits[t], alpha=0.9)
        line = json.dumps({"step": t, "agent": agent.tolist(),
                           "occupancy": {"rows": rows, "resolution_m": 0.1},
                           "frontiers": [{"id": f["id"], "logit": z, "cell": f["cell"]}
                                         for f, z in zip(s0["frontiers"], logits[t])]})
        want = json.loads(run(binary, "prune", "--ecdf", ecdf_path, "--alpha", 0.9,
                              stdin=line + "\n").stdout)
        for k in ("confidences", "scores", "p_values", "distances", "kept", "pruned", "chosen",
                  "fallback"):
            assert out[k] == want[k], (t, k)
        assert None not in out["distances"]
        assert chosen is planner.frontiers["ABCD".index(out["chosen"])]
