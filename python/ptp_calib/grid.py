"""Occupancy grids and the geodesic distance on them (SPEC section 1), in numpy.

Only free cells and the agent's own cell are walkable; moves are 8-connected, 1 orthogonal and
√2 diagonal, and a diagonal move needs both cells it cuts past walkable (no corner cutting). A
frontier on a walkable cell is reached at it; a frontier on an unknown or occupied cell is
reached from its best reachable walkable 8-neighbour (+1 or +√2, no corner rule on that last
step), and is unreachable only when no neighbour is reachable.

The numbers are bit-identical to the Rust core's: every path costs ``a + b·√2`` (``a``
orthogonal, ``b`` diagonal moves), distinct ``(a, b)`` differ by far more than rounding, so
both sides find the same shortest ``(a, b)`` per cell and round ``a + b·√2`` the one canonical
way (product first, then sum).
"""

import math
import numbers
from typing import List, Optional, Sequence, Tuple, Union

import numpy as np

SQRT_2 = math.sqrt(2.0)

#: Grey values of an occupancy image (SPEC section 2).
FREE, OCCUPIED, UNKNOWN = 255, 0, 127

_CHARS = {".": FREE, "#": OCCUPIED, "?": UNKNOWN}

# (dr, dc) of the 8 moves, orthogonal first.
_MOVES = [(-1, 0), (1, 0), (0, -1), (0, 1), (-1, -1), (-1, 1), (1, -1), (1, 1)]

Occupancy = Union[np.ndarray, Sequence[str]]


def cost_of(orthogonal: int, diagonal: int) -> float:
    """The canonical cost of ``a`` orthogonal and ``b`` diagonal moves: ``a + b·√2``.

    >>> cost_of(1, 2) == 1.0 + 2.0 * math.sqrt(2.0)
    True
    """
    return float(orthogonal) + float(diagonal) * SQRT_2


def parse_occupancy(occupancy: Occupancy, field: str = "occupancy") -> np.ndarray:
    """An occupancy grid as a 2-D uint8 array of 255 free, 0 occupied, 127 unknown.

    ``occupancy`` is such an array (any integer dtype with only those values) or a list of row
    strings (``.`` free, ``#`` occupied, ``?`` unknown). Problems raise ``ValueError`` naming
    ``field`` and the place, in the words of ``ptp-calib``.

    >>> parse_occupancy(["..#", "?.."]).tolist()
    [[255, 255, 0], [127, 255, 255]]
    """
    if isinstance(occupancy, np.ndarray):
        a = occupancy
        if a.ndim != 2 or a.shape[0] == 0 or a.shape[1] == 0:
            raise ValueError(f"{field}: must be a non-empty 2-D array, got shape {a.shape}")
        if a.dtype == np.bool_ or not np.issubdtype(a.dtype, np.integer):
            raise ValueError(
                f"{field}: must be an integer array of 255 free, 0 occupied, 127 unknown, "
                f"got dtype {a.dtype}"
            )
        bad = (a != FREE) & (a != OCCUPIED) & (a != UNKNOWN)
        if bad.any():
            r, c = (int(x) for x in np.argwhere(bad)[0])
            raise ValueError(
                f"{field}: pixel (row {r}, col {c}) has grey value {int(a[r, c])}; "
                "use 255 free, 0 occupied, 127 unknown"
            )
        return a.astype(np.uint8, copy=False)
    if isinstance(occupancy, (str, bytes)) or not isinstance(occupancy, Sequence):
        raise ValueError(f"{field}: must be a 2-D uint8 array or a list of row strings")
    rows = list(occupancy)
    if not rows:
        raise ValueError(f"{field}: the occupancy grid is empty")
    out = np.empty((len(rows), 0), dtype=np.uint8)
    width = None
    for r, line in enumerate(rows):
        if not isinstance(line, str):
            raise ValueError(f"{field}.rows[{r}]: must be a string, got {type(line).__name__}")
        if width is None:
            width = len(line)
            if width == 0:
                raise ValueError(f"{field}: the occupancy grid is empty")
            out = np.empty((len(rows), width), dtype=np.uint8)
        if len(line) != width:
            raise ValueError(
                f"{field}.rows[{r}]: has {len(line)} cells but rows[0] has {width} "
                "(rows must be of equal length)"
            )
        for c, ch in enumerate(line):
            v = _CHARS.get(ch)
            if v is None:
                raise ValueError(
                    f"{field}.rows[{r}]: column {c} is {ch!r}; "
                    "use '.' free, '#' occupied, '?' unknown"
                )
            out[r, c] = v
    return out


def check_resolution(resolution_m: float, field: str = "resolution_m") -> float:
    """``resolution_m`` as a float, refused unless finite and > 0 metres per cell."""
    if isinstance(resolution_m, bool) or not isinstance(resolution_m, numbers.Real):
        raise ValueError(f"{field}: must be a number, got {type(resolution_m).__name__}")
    r = float(resolution_m)
    if not (math.isfinite(r) and r > 0.0):
        raise ValueError(f"{field}: must be a finite number > 0, got {r}")
    return r


def check_cell(cell: Sequence[int], field: str) -> Tuple[int, int]:
    """A ``[row, col]`` pair of integers (numpy integers and integral floats accepted)."""
    if isinstance(cell, (str, bytes)) or not isinstance(cell, (Sequence, np.ndarray)) or len(cell) != 2:
        raise ValueError(f"{field}: must be a [row, col] pair of integers, got {cell!r}")
    out = []
    for k, v in enumerate(cell):
        if isinstance(v, (bool, np.bool_)):
            raise ValueError(f"{field}[{k}]: must be an integer, got {v!r}")
        if isinstance(v, numbers.Integral):
            out.append(int(v))
        elif isinstance(v, numbers.Real) and math.isfinite(v) and float(v).is_integer():
            out.append(int(v))
        else:
            raise ValueError(f"{field}[{k}]: must be an integer, got {v!r}")
    return out[0], out[1]


class DistanceField:
    """Shortest move counts from the agent to every cell of a grid (see the module docs).

    >>> d = DistanceField(parse_occupancy(["...?", "...?"]), (0, 0))
    >>> d.cost((0, 2)), d.cost((0, 3)), d.frontier_cost((0, 3))
    (2.0, None, 3.0)
    """

    def __init__(self, grid: np.ndarray, agent: Tuple[int, int]):
        rows, cols = grid.shape
        ar, ac = agent
        if not (0 <= ar < rows and 0 <= ac < cols):
            raise ValueError(f"agent: [{ar}, {ac}] is outside the {rows}×{cols} grid")
        self.rows, self.cols = rows, cols
        # Padded by one non-walkable cell on every side: moves need no bounds checks.
        walk = np.zeros((rows + 2, cols + 2), dtype=bool)
        walk[1:-1, 1:-1] = grid == FREE
        walk[ar + 1, ac + 1] = True
        self._walk = walk
        pen = _penalties(walk)
        d = _sweep(walk, pen, (ar + 1, ac + 1))
        self._a, self._b, self._reach = _move_counts(walk, pen, d, (ar + 1, ac + 1))
        cost = self._a.astype(np.float64) + self._b.astype(np.float64) * SQRT_2
        cost[~self._reach] = np.inf
        #: Canonical cost per cell (padded), +inf when unreachable or not walkable.
        self._cost = cost

    def costs(self) -> np.ndarray:
        """The cost of every cell itself, ``rows × cols``, +inf when unreachable or not walkable."""
        return self._cost[1:-1, 1:-1].copy()

    def cost(self, cell: Tuple[int, int]) -> Optional[float]:
        """The cost of the cell itself (moves: 1 orthogonal, √2 diagonal), None if unreachable."""
        r, c = cell
        if not (0 <= r < self.rows and 0 <= c < self.cols):
            return None
        v = float(self._cost[r + 1, c + 1])
        return v if math.isfinite(v) else None

    def frontier_cost(self, cell: Tuple[int, int]) -> Optional[float]:
        """The cost of reaching a frontier at ``cell`` under the boundary rule, None if unreachable."""
        r, c = cell
        if not (0 <= r < self.rows and 0 <= c < self.cols):
            return None
        i, j = r + 1, c + 1
        if self._walk[i, j]:
            return self.cost(cell)
        best = math.inf
        for dr, dc in _MOVES:
            n = (i + dr, j + dc)
            if not self._reach[n]:
                continue
            a, b = int(self._a[n]), int(self._b[n])
            v = cost_of(a, b + 1) if dr and dc else cost_of(a + 1, b)
            if v < best:
                best = v
        return best if math.isfinite(best) else None


def _penalties(walk: np.ndarray) -> List[np.ndarray]:
    """Per move (dr, dc), an array over target cells: the move's weight where the move from
    ``target - (dr, dc)`` into the target is allowed, +inf elsewhere (padded shape)."""
    out = []
    w = walk
    for dr, dc in _MOVES:
        src = np.zeros_like(w)
        # src[v] = walk[v - (dr, dc)]
        src[max(dr, 0):w.shape[0] + min(dr, 0), max(dc, 0):w.shape[1] + min(dc, 0)] = w[
            max(-dr, 0):w.shape[0] + min(-dr, 0), max(-dc, 0):w.shape[1] + min(-dc, 0)
        ]
        ok = w & src
        if dr and dc:
            # Cells cut past: (v.r - dr, v.c) and (v.r, v.c - dc).
            cut_r = np.zeros_like(w)
            cut_r[max(dr, 0):w.shape[0] + min(dr, 0), :] = w[max(-dr, 0):w.shape[0] + min(-dr, 0), :]
            cut_c = np.zeros_like(w)
            cut_c[:, max(dc, 0):w.shape[1] + min(dc, 0)] = w[:, max(-dc, 0):w.shape[1] + min(-dc, 0)]
            ok &= cut_r & cut_c
        weight = SQRT_2 if dr and dc else 1.0
        out.append(np.where(ok, weight, np.inf))
    return out


def _sweep(walk: np.ndarray, pen: List[np.ndarray], start: Tuple[int, int]) -> np.ndarray:
    """Approximate shortest costs by fast sweeping: line-by-line passes top→bottom,
    bottom→top, left→right and right→left (each line vectorised, taking the three moves from
    the previous line), repeated until nothing changes. Float sums in any order: only used to
    find the shortest move counts, which give the exact canonical cost. `pen`: the
    move penalties of `walk` (see `_penalties`)."""
    moves = {m: p for m, p in zip(_MOVES, pen)}
    d = np.full(walk.shape, np.inf)
    d[start] = 0.0
    dt = np.ascontiguousarray(d.T)
    # For the transposed passes: penalties of the transposed moves, transposed.
    pen_t = {(dc, dr): np.ascontiguousarray(p.T) for (dr, dc), p in moves.items()}
    tmp = np.empty(max(walk.shape))

    def passes(a: np.ndarray, p: dict, step: int) -> None:
        # Lines in order `step` (+1 down, -1 up); each line takes moves (step, -1|0|+1).
        n = a.shape[0]
        rng = range(1, n - 1) if step > 0 else range(n - 2, 0, -1)
        p_up, p_l, p_r = p[(step, 0)], p[(step, -1)], p[(step, 1)]
        m = a.shape[1]
        t = tmp[:m]
        for r in rng:
            prev, cur = a[r - step], a[r]
            np.add(prev, p_up[r], out=t)
            np.minimum(cur, t, out=cur)
            # from (r - step, c - 1) into (r, c) with move (step, +1)
            np.add(prev[:-1], p_r[r][1:], out=t[1:])
            np.minimum(cur[1:], t[1:], out=cur[1:])
            # from (r - step, c + 1) into (r, c) with move (step, -1)
            np.add(prev[1:], p_l[r][:-1], out=t[:-1])
            np.minimum(cur[:-1], t[:-1], out=cur[:-1])

    while True:
        before = d.copy()
        passes(d, moves, 1)
        passes(d, moves, -1)
        dt[...] = d.T
        passes(dt, pen_t, 1)
        passes(dt, pen_t, -1)
        d[...] = dt.T
        if np.array_equal(d, before):
            return d


def _move_counts(
    walk: np.ndarray, pen: List[np.ndarray], d: np.ndarray, start: Tuple[int, int]
):
    """Orthogonal and diagonal move counts of a shortest path to every reachable cell: each
    cell's best predecessor by the approximate costs (`pen`: the move penalties of `walk`),
    then pointer jumping along them."""
    h, w = walk.shape
    reach = np.isfinite(d)
    cand = np.full((len(_MOVES), h, w), np.inf)
    for k, ((dr, dc), p) in enumerate(zip(_MOVES, pen)):
        # cand[k][v] = d[v - (dr, dc)] + weight, where the move is allowed.
        cand[k, max(dr, 0):h + min(dr, 0), max(dc, 0):w + min(dc, 0)] = d[
            max(-dr, 0):h + min(-dr, 0), max(-dc, 0):w + min(-dc, 0)
        ]
        cand[k] += p
    best = np.argmin(cand, axis=0)
    flat = np.arange(h * w).reshape(h, w)
    offs = np.array([dr * w + dc for dr, dc in _MOVES])
    pred = flat - offs[best]
    diag = best >= 4
    a = np.where(reach & ~diag, 1, 0).astype(np.int64).ravel()
    b = np.where(reach & diag, 1, 0).astype(np.int64).ravel()
    pred = np.where(reach, pred, flat).ravel()
    s = start[0] * w + start[1]
    pred[s], a[s], b[s] = s, 0, 0
    # Pointer jumping: a[v], b[v] count the moves from v to pred[v]; each round doubles the
    # links covered. The agent and unreachable cells point to themselves with zero counts.
    while True:
        nxt = pred[pred]
        if np.array_equal(nxt, pred):
            break
        a = a + a[pred]
        b = b + b[pred]
        pred = nxt
    return a.reshape(h, w), b.reshape(h, w), reach
