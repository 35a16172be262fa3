"""Movers in formations on a route: packs, head-on stretches, long crossings (issue "crowds").

`formation_movers(blocked, start, goal, designs, seed)` places one formation per entry of
`designs` along the 4-connected A* route from start to goal, spread evenly, as env-config
shuttle dicts (`{cell, axis, direction, patrol}`):

- `pack`: two or three shuttles side by side, one on each of consecutive cells of a straight
  stretch of the route, patrolling the same span (3 cells or more) across it: a moving wall
  whose gaps open and close (each shuttle's phase is its own);
- `head_on`: one shuttle patrolling a straight stretch of the route itself (3-8 cells), so it
  meets the robot face on or runs ahead of it;
- `long`: one shuttle across the route with a patrol of up to 13 cells (6 each way).

No two lanes share a cell, no lane covers the start or the goal or a cell beside the start, and
the first and last `keep_clear` route cells have none.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from hybridq.maps.scenario import Cell
from hybridq.planning.astar import astar

DESIGNS = ("pack", "head_on", "long")


def free_run(blocked: np.ndarray, cell: Cell, axis: str, reach: int) -> tuple[int, int]:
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


def _run(blocked: np.ndarray, cell: Cell, axis: str, reach: int) -> list[Cell]:
    """The cells of `free_run`, in order."""
    lo, hi = free_run(blocked, cell, axis, reach)
    r, c = cell
    return [(r, t) if axis == "h" else (t, c) for t in range(lo, hi + 1)]


def _lane(cells: list[Cell], axis: str, rng: np.random.Generator) -> dict:
    """A shuttle dict over `cells` (in order along `axis`), starting at a random one."""
    k = 1 if axis == "h" else 0
    cell = cells[int(rng.integers(len(cells)))]
    return {
        "cell": [int(cell[0]), int(cell[1])],
        "axis": axis,
        "direction": int(rng.choice([-1, 1])),
        "patrol": sorted([int(cells[0][k]), int(cells[-1][k])]),
    }


def _straight(path: list[Cell], i: int) -> int:
    """How many route cells from `i` on lie on one straight line with path[i]."""
    if i + 1 >= len(path):
        return 1
    d = (path[i + 1][0] - path[i][0], path[i + 1][1] - path[i][1])
    n = 1
    while i + n < len(path) and (path[i + n][0] - path[i + n - 1][0],
                                 path[i + n][1] - path[i + n - 1][1]) == d:  # fmt: skip
        n += 1
    return n


def _place(design: str, path: list[Cell], i: int, blocked: np.ndarray,
           rng: np.random.Generator) -> list[list[Cell]] | None:  # fmt: skip
    """The lanes (cell lists) of one formation at route index `i`, or None where it does not
    fit there."""
    n = _straight(path, i)
    if n < 2 or _straight(path, i - 1) < 3:  # the route runs straight through path[i]
        return None
    across = "v" if path[i][0] == path[i + 1][0] else "h"  # the route runs east-west: lanes v
    if design == "head_on":
        if n < 3:
            return None
        return [path[i : i + min(n, int(rng.integers(3, 9)))]]
    if design == "long":
        cells = _run(blocked, path[i], across, 6)
        return [cells] if len(cells) >= 5 else None
    size = min(n, int(rng.integers(2, 4)))  # pack
    reach = int(rng.integers(2, 5))
    runs = [_run(blocked, path[i + j], across, reach) for j in range(size)]
    k = 0 if across == "v" else 1
    lo = max(run[0][k] for run in runs)
    hi = min(run[-1][k] for run in runs)
    if hi - lo < 2:  # two-cell lanes of one pack keep their relative phase: a wall for good
        return None
    return [[c for c in run if lo <= c[k] <= hi] for run in runs]


def formation_movers(
    blocked: np.ndarray,
    start: Cell,
    goal: Cell,
    designs: Sequence[str],
    *,
    seed: int = 0,
    keep_clear: int = 3,
) -> list[dict]:
    """Shuttle dicts of one formation per entry of `designs` (each one of `DESIGNS`) on the A*
    route from `start` to `goal`, spread evenly along it; a formation that fits nowhere is
    left out."""
    bad = [d for d in designs if d not in DESIGNS]
    if bad:
        raise ValueError(f"unknown formation(s) {bad}; choose from {', '.join(DESIGNS)}")
    blocked = np.asarray(blocked, dtype=bool)
    path = astar(blocked, start, goal)
    rng = np.random.default_rng(seed)
    inner = list(range(keep_clear, len(path) - 1 - keep_clear))
    if not inner or not designs:
        return []
    near_start = {(start[0] + dr, start[1] + dc) for dr in (-1, 0, 1) for dc in (-1, 0, 1)}
    used: set[Cell] = set(near_start) | {tuple(goal)}
    picks = np.linspace(0, len(inner) - 1, len(designs) + 2)[1:-1].round().astype(int)
    movers: list[dict] = []
    for design, pick in zip(designs, picks, strict=True):
        # from the even spot outwards until the formation fits
        for off in sorted(range(-len(inner), len(inner)), key=abs):
            j = pick + off
            if not 0 <= j < len(inner):
                continue
            lanes = _place(design, path, inner[j], blocked, rng)
            if lanes and not any(used & set(lane) for lane in lanes):
                for lane in lanes:
                    used |= set(lane)
                    axis = "h" if lane[0][0] == lane[-1][0] else "v"
                    movers.append(_lane(lane, axis, rng))
                break
    return movers
