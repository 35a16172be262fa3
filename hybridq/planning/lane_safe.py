"""Costs to go that avoid blind entries into mover lanes (the hybrid's `blind_moves: avoid`).

The robot's three sensors look ahead, so a turn or a step back moves it into a cell that no
sensor covered, and a mover may arrive there in the same tick. A forward move is always seen:
every cell from which a mover can enter the cell ahead lies on one of the three rays. So the
guidance should enter a mover's lane (its patrol cells) only with a forward move.

`lane_safe_costs` is a Dijkstra search backwards from the goal over (cell, heading) states with
the action set's own moves: each move costs 1, plus `penalty` when it enters a lane cell by a
move other than forward, plus `along_cost` when it moves along a lane (a cell whose lane runs
in the move's direction: a mover may come head-on, and a shuttle's lane cannot be crossed
lengthwise past its turning point), so routes take a parallel aisle where one is near. The
hybrid replaces a guided blind lane entry by the move of least
cost to go, so that it turns before or after a lane and crosses it facing it.
"""

from __future__ import annotations

import heapq

import numpy as np

from hybridq.maps.scenario import HEADING_DELTAS, Cell

# the hybrid's extra cost of a move along a lane (measured: see conf/agent/hybrid.yaml)
ALONG_LANE_COST = 2.0


def blind_entry_penalty(height: int, width: int, blind_moves: str) -> float:
    """The cost of a blind lane entry: with `check` (the shield holds such a move while a mover
    is near its cell) a detour of up to 12 steps; else more than any detour (a last resort)."""
    return 12.0 if blind_moves == "check" else float(height * width)


def lane_safe_costs(
    blocked: np.ndarray,
    goal: Cell,
    lanes: np.ndarray,
    new_heading: np.ndarray,
    move: np.ndarray,
    penalty: float,
    lane_axes: np.ndarray | None = None,
    along_cost: float = 0.0,
) -> np.ndarray:
    """float `[H, W, 4]`: least cost from (cell, heading) to the goal (inf: unreachable).

    `new_heading`, `move` are `world.action_tables` (per heading and action: the new heading
    and the heading of the move, -1 for none); `lanes` bool `[H, W]` the mover patrol cells;
    `lane_axes` int `[H, W]` their axes (bit 0 horizontal, bit 1 vertical), for `along_cost`.
    """
    blocked = np.asarray(blocked, dtype=bool)
    h, w = blocked.shape
    cost = np.full((h, w, 4), np.inf)
    heap: list[tuple[float, int, int, int]] = []
    for k in range(4):
        cost[goal[0], goal[1], k] = 0.0
        heap.append((0.0, goal[0], goal[1], k))
    # (heading before, heading of the move) for each action that moves, by new heading
    into: dict[int, list[tuple[int, int]]] = {k: [] for k in range(4)}
    for hb in range(4):
        for a in range(move.shape[1]):
            if move[hb, a] >= 0:
                into[int(new_heading[hb, a])].append((hb, int(move[hb, a])))
    while heap:
        d, r, c, k = heapq.heappop(heap)
        if d > cost[r, c, k]:
            continue
        for hb, m in into[k]:
            dr, dc = HEADING_DELTAS[m]
            pr, pc = r - dr, c - dc  # the move from (pr, pc) facing hb lands on (r, c) facing k
            if not (0 <= pr < h and 0 <= pc < w) or blocked[pr, pc]:
                continue
            if (pr, pc) == tuple(goal):
                continue  # the episode ends at the goal
            step = 1.0 + (penalty if (m != hb and lanes[r, c]) else 0.0)
            if along_cost and lane_axes is not None and lane_axes[r, c] & (1 if m % 2 == 0 else 2):
                step += along_cost
            if d + step < cost[pr, pc, hb]:
                cost[pr, pc, hb] = d + step
                heapq.heappush(heap, (d + step, pr, pc, hb))
    return cost
