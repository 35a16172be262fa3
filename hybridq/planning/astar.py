"""A* on a static grid: 4-connected (Manhattan) or 8-connected (octile, no corner cutting).

The search runs on flat indices into the grid padded with a one-cell blocked border, so a
neighbour is `index + offset` and the border replaces every bounds check.

Tie-breaking is deterministic: the open list is a binary heap of `(f, h, counter, index)`. Among
equal `f` the node with the smaller `h` (nearer the goal) is expanded first, and among equal
`(f, h)` the one pushed first (FIFO on the insertion counter). Neighbours are generated in heading
order east, north, west, south (`scenario.HEADING_DELTAS`), then the diagonals north-east,
north-west, south-west, south-east. A node's parent is only replaced by a strictly cheaper one.
"""

from __future__ import annotations

import heapq
import math

import numpy as np

from hybridq.maps.scenario import HEADING_DELTAS, Cell, Scenario

SQRT2 = math.sqrt(2.0)

# (d_row, d_col) of the four diagonals, each with the two orthogonal cells it passes between.
DIAGONAL_DELTAS: tuple[tuple[int, int], ...] = ((-1, 1), (-1, -1), (1, -1), (1, 1))


class GoalUnreachable(ValueError):
    """No path connects the start to the goal through free cells."""


def _as_blocked(grid: np.ndarray | Scenario) -> np.ndarray:
    blocked = grid.blocked if isinstance(grid, Scenario) else grid
    blocked = np.asarray(blocked)
    if blocked.ndim != 2:
        raise ValueError(f"grid must be a 2-D bool array [H, W], got shape {blocked.shape}")
    return blocked.astype(bool, copy=False)


def check_cell(blocked: np.ndarray, cell: Cell, what: str) -> Cell:
    """`cell` as a (row, col) tuple of ints; ValueError if outside the grid or on an obstacle."""
    try:
        r, c = (int(v) for v in cell)
    except (TypeError, ValueError):
        raise ValueError(f"{what} must be a (row, col) pair, not {cell!r}") from None
    h, w = blocked.shape
    if not (0 <= r < h and 0 <= c < w):
        raise ValueError(f"{what} {(r, c)} is outside the {h}x{w} grid")
    if blocked[r, c]:
        raise ValueError(f"{what} {(r, c)} is on an obstacle")
    return r, c


def astar(
    grid: np.ndarray | Scenario,
    start: Cell,
    goal: Cell,
    connectivity: int = 4,
) -> list[Cell]:
    """Shortest path from `start` to `goal` as (row, col) cells, both ends included.

    `grid` is a bool array `[H, W]` (True = blocked) or a `Scenario` (its `.blocked`; movers are
    ignored). 4-connected steps cost 1 (Manhattan heuristic); 8-connected adds diagonals costing
    sqrt(2) (octile heuristic), allowed only when both orthogonal cells beside the diagonal are free
    (no corner cutting, the Moving AI convention). Raises `GoalUnreachable` if no path exists and
    `ValueError` for a start/goal outside the grid or on an obstacle.
    """
    if connectivity not in (4, 8):
        raise ValueError(f"connectivity must be 4 or 8, not {connectivity!r}")
    blocked = _as_blocked(grid)
    start = check_cell(blocked, start, "start")
    goal = check_cell(blocked, goal, "goal")
    if start == goal:
        return [start]

    h, w = blocked.shape
    pw = w + 2  # padded width
    free = np.pad(~blocked, 1, constant_values=False).ravel().tolist()
    s = (start[0] + 1) * pw + start[1] + 1
    g = (goal[0] + 1) * pw + goal[1] + 1
    gr, gc = divmod(g, pw)

    orth = [dr * pw + dc for dr, dc in HEADING_DELTAS]
    # each diagonal: (offset, the two orthogonal offsets that must be free)
    diag = [(dr * pw + dc, dr * pw, dc) for dr, dc in DIAGONAL_DELTAS] if connectivity == 8 else []

    if connectivity == 4:

        def heuristic(i: int) -> float:
            r, c = divmod(i, pw)
            return float(abs(r - gr) + abs(c - gc))
    else:
        extra = SQRT2 - 1.0

        def heuristic(i: int) -> float:
            r, c = divmod(i, pw)
            dr, dc = abs(r - gr), abs(c - gc)
            return max(dr, dc) + extra * min(dr, dc)

    n = len(free)
    inf = math.inf
    cost = [inf] * n
    parent = [-1] * n
    closed = [False] * n
    cost[s] = 0.0
    h0 = heuristic(s)
    heap: list[tuple[float, float, int, int]] = [(h0, h0, 0, s)]
    counter = 1
    push, pop = heapq.heappush, heapq.heappop

    while heap:
        _, _, _, i = pop(heap)
        if closed[i]:
            continue  # a stale entry: this node was already expanded via a cheaper route
        if i == g:
            break
        closed[i] = True
        gi = cost[i]
        steps = [(i + o, gi + 1.0) for o in orth]
        for o, o_row, o_col in diag:
            if free[i + o_row] and free[i + o_col]:
                steps.append((i + o, gi + SQRT2))
        for j, gj in steps:
            if not free[j] or closed[j] or gj >= cost[j]:
                continue
            cost[j] = gj
            parent[j] = i
            hj = heuristic(j)
            push(heap, (gj + hj, hj, counter, j))
            counter += 1
    else:
        raise GoalUnreachable(
            f"goal {goal} is unreachable from start {start} "
            f"({connectivity}-connected, {h}x{w} grid)"
        )

    path: list[Cell] = []
    i = g
    while i != -1:
        r, c = divmod(i, pw)
        path.append((r - 1, c - 1))
        i = parent[i]
    path.reverse()
    return path


def path_cost(path: list[Cell]) -> float:
    """Length of a path: 1 per orthogonal step, sqrt(2) per diagonal step.

    Raises ValueError if two consecutive cells are not 8-neighbours (or are the same cell).
    """
    orthogonal = diagonal = 0
    for (r0, c0), (r1, c1) in zip(path, path[1:], strict=False):
        dr, dc = abs(r1 - r0), abs(c1 - c0)
        if (dr, dc) in ((0, 1), (1, 0)):
            orthogonal += 1
        elif (dr, dc) == (1, 1):
            diagonal += 1
        else:
            raise ValueError(f"path step {(r0, c0)} -> {(r1, c1)} is not a move to a neighbour")
    # counting first and multiplying once keeps the sum exact up to one rounding
    return orthogonal + diagonal * SQRT2
