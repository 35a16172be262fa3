"""Movers placed across a route: shuttles that cross a scenario's A* path (SPEC 2 movers).

`movers_across_route(blocked, start, goal, count, seed)` spreads `count` shuttles along the
4-connected A* route from start to goal; each one patrols a straight run of free cells
perpendicular to the route where it crosses it (a vertical shuttle where the route runs
east-west, and so on), so every mover stands in the robot's way at some phase. The results are
env-config mover entries (`{cell, axis, direction, patrol}`), as in the `movingai_*` configs.
"""

from __future__ import annotations

import numpy as np

from hybridq.planning.astar import astar
from hybridq.scenario import Cell


def _free_run(blocked: np.ndarray, cell: Cell, axis: str, reach: int) -> tuple[int, int]:
    """The free run through `cell` along `axis` ("h": columns, "v": rows), at most `reach`
    cells each way: (lo, hi) of the moving coordinate."""
    h, w = blocked.shape
    r, c = cell
    along, limit = (c, w) if axis == "h" else (r, h)

    def free(t: int) -> bool:
        return 0 <= t < limit and not (blocked[r, t] if axis == "h" else blocked[t, c])

    lo = hi = along
    while lo - 1 >= along - reach and free(lo - 1):
        lo -= 1
    while hi + 1 <= along + reach and free(hi + 1):
        hi += 1
    return lo, hi


def movers_across_route(
    blocked: np.ndarray,
    start: Cell,
    goal: Cell,
    count: int,
    *,
    seed: int = 0,
    reach: int = 3,
    keep_clear: int = 3,
) -> list[dict]:
    """Up to `count` shuttles across the A* route from `start` to `goal` (env-config dicts).

    Crossing points are spread evenly along the route, at least `keep_clear` cells from the
    start and the goal; a patrol is the free run perpendicular to the route through its
    crossing point, up to `reach` cells each way, and never covers the start or the goal.
    Crossings whose perpendicular run is a single cell (a one-cell-wide corridor) are skipped.
    `seed` picks the initial directions.
    """
    blocked = np.asarray(blocked, dtype=bool)
    path = astar(blocked, start, goal)
    rng = np.random.default_rng(seed)
    inner = list(range(keep_clear, len(path) - 1 - keep_clear))
    if not inner or count < 1:
        return []
    # candidate crossing points, spread evenly, then their neighbours as fall-backs
    picks = np.linspace(0, len(inner) - 1, count + 2)[1:-1].round().astype(int)
    order = [inner[i] for i in picks] + [i for i in inner if i not in {inner[j] for j in picks}]
    movers: list[dict] = []
    used: set[Cell] = set()
    for i in order:
        if len(movers) == count:
            break
        (r0, c0), (r1, c1) = path[i - 1], path[i + 1]
        axis = "v" if r0 == r1 else "h" if c0 == c1 else ("v" if rng.random() < 0.5 else "h")
        lo, hi = _free_run(blocked, path[i], axis, reach)
        cells = [(t, path[i][1]) if axis == "v" else (path[i][0], t) for t in range(lo, hi + 1)]
        if hi - lo < 1 or start in cells or goal in cells or used & set(cells):
            continue
        used |= set(cells)
        movers.append(
            {
                "cell": [int(path[i][0]), int(path[i][1])],
                "axis": axis,
                "direction": int(rng.choice([-1, 1])),
                "patrol": [int(lo), int(hi)],
            }
        )
    return movers
