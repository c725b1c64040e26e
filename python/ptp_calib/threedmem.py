"""Reading a 3D-Mem ``TSDFPlanner`` (SPEC section 13), with no import of 3D-Mem itself.

What is read, after ``update_frontier_map`` (and, for ``chosen``, after
``set_next_navigation_point``) of a step:

- ``planner.frontiers``: the ``Frontier`` list; frontier ``i`` gets id A, B, C… in list order,
  ``cell`` = its ``position`` (the 2-D voxel index, first axis as rows), ``key`` = its
  ``frontier_id``, ``image`` = ``image_dir/`` its ``image`` (the file 3D-Mem saves as
  ``{cnt_step}_{i}.png`` in the episode's frontier folder when ``save_frontier_image`` is on).
- ``planner.occupied``, ``planner.unexplored``, ``planner.island``: the voxel maps of the step;
  ``occupancy`` = 0 where occupied, else 127 where unexplored, else 255 where island, else 0.
- ``planner._voxel_size``: ``resolution_m``.
- ``planner.max_point``: ``chosen`` = the id of the frontier it *is* (identity, as 3D-Mem sets
  it from the list), None when it is a snapshot or None.
"""

import os
from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np

from .core import default_ids, prune
from .ecdf import Ecdf


def _maps(planner: Any) -> Tuple[np.ndarray, float]:
    arrays = {}
    for name in ("occupied", "unexplored", "island"):
        a = getattr(planner, name, None)
        if a is None:
            raise ValueError(f"planner.{name}: missing; call step_from_planner after "
                             "update_frontier_map")
        a = np.asarray(a)
        if a.ndim != 2:
            raise ValueError(f"planner.{name}: must be a 2-D voxel map, got shape {a.shape}")
        arrays[name] = a.astype(bool)
    shapes = {a.shape for a in arrays.values()}
    if len(shapes) != 1:
        raise ValueError(f"planner.occupied, unexplored, island: shapes differ: {sorted(shapes)}")
    occ = np.where(arrays["occupied"], 0,
                   np.where(arrays["unexplored"], 127,
                            np.where(arrays["island"], 255, 0))).astype(np.uint8)
    res = getattr(planner, "_voxel_size", None)
    if res is None:
        raise ValueError("planner._voxel_size: missing")
    return occ, float(res)


def step_from_planner(planner: Any, step: int, agent: Sequence[int],
                      logits: Optional[Sequence[float]] = None,
                      confidences: Optional[Sequence[float]] = None,
                      image_dir: str = ".",
                      trajectory: Optional[Sequence[Sequence[int]]] = None) -> Dict[str, Any]:
    """The keyword arguments of :meth:`ptp_calib.run.EpisodeWriter.step` for one step of a
    3D-Mem ``TSDFPlanner`` (see the module docs for exactly what is read).

    ``agent`` is the agent's voxel cell (3D-Mem: ``tsdf_planner.habitat2voxel(pts)[:2]``);
    ``logits`` (or ``confidences``) give one value per frontier of ``planner.frontiers``, in
    its order; ``image_dir`` is where the frontier images were saved (``eps_frontier_dir``).

    >>> import numpy as np
    >>> class F:  # a stand-in with 3D-Mem's Frontier attributes
    ...     def __init__(self, pos, fid): self.position, self.frontier_id, self.image = np.array(pos), fid, f"0_{fid}.png"
    >>> class P:
    ...     occupied = np.array([[0, 0, 1]]); unexplored = np.array([[0, 0, 1]]); island = np.array([[1, 1, 0]])
    ...     _voxel_size = 0.1; frontiers = [F([0, 1], 7)]; max_point = None
    >>> s = step_from_planner(P, 3, [0, 0], logits=[1.2], image_dir="frontier")
    >>> s["occupancy"].tolist(), s["frontiers"][0]["key"], s["frontiers"][0]["image"], s["chosen"]
    ([[255, 255, 0]], 7, 'frontier/0_7.png', None)
    """
    fs = list(getattr(planner, "frontiers", None) or [])
    if not fs:
        raise ValueError("planner.frontiers: no frontier at this step")
    if (logits is None) == (confidences is None):
        raise ValueError("needs exactly one of logits, confidences (one per planner.frontiers)")
    values = list(logits if logits is not None else confidences)
    name = "logits" if logits is not None else "confidences"
    if len(values) != len(fs):
        raise ValueError(f"{name}: {len(values)} values for {len(fs)} planner.frontiers")
    occupancy, resolution_m = _maps(planner)
    ids = default_ids(len(fs))
    frontiers = []
    chosen = None
    max_point = getattr(planner, "max_point", None)
    for i, (f, fid, v) in enumerate(zip(fs, ids, values)):
        if getattr(f, "image", None) is None:
            raise ValueError(f"planner.frontiers[{i}].image: none saved; turn on "
                             "save_frontier_image (cfg.save_visualization) in update_frontier_map")
        frontiers.append({
            "id": fid,
            "image": os.path.join(image_dir, f.image),
            "logit" if logits is not None else "confidence": v,
            "cell": np.asarray(f.position).tolist(),
            "key": getattr(f, "frontier_id", None),
        })
        if max_point is not None and f is max_point:
            chosen = fid
    return {
        "step": step,
        "frontiers": frontiers,
        "agent": np.asarray(agent).tolist(),
        "trajectory": None if trajectory is None else np.asarray(trajectory).tolist(),
        "occupancy": occupancy,
        "resolution_m": resolution_m,
        "chosen": chosen,
    }


def choose_frontier(ecdf: Ecdf, planner: Any, agent: Sequence[int],
                    logits: Optional[Sequence[float]] = None,
                    confidences: Optional[Sequence[float]] = None,
                    distances: Optional[Sequence[Optional[float]]] = None,
                    alpha: float = 0.5, on_empty: str = "keep-all") -> Tuple[Any, Dict[str, Any]]:
    """Prune-Then-Plan on a ``TSDFPlanner``'s frontiers: the chosen ``Frontier`` (None when no
    kept frontier is reachable) and the :func:`ptp_calib.prune` answer (ids A, B, C… in
    ``planner.frontiers`` order).

    Distances are the geodesic on the planner's occupancy from ``agent`` (boundary rule
    included), unless ``distances`` (metres, e.g. from habitat's path finder) are given.
    """
    fs: List[Any] = list(getattr(planner, "frontiers", None) or [])
    if not fs:
        raise ValueError("planner.frontiers: no frontier at this step")
    occupancy, resolution_m = _maps(planner)
    out = prune(ecdf, logits=logits, confidences=confidences, distances=distances,
                occupancy=occupancy, resolution_m=resolution_m, agent=list(np.asarray(agent).tolist()),
                cells=[np.asarray(f.position).tolist() for f in fs], alpha=alpha,
                on_empty=on_empty)
    ids = default_ids(len(fs))
    chosen = None if out["chosen"] is None else fs[ids.index(out["chosen"])]
    return chosen, out
