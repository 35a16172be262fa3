"""Optimal step counts: 4-connected BFS on static maps, a (cell, time) wavefront with movers.

The evaluation divides an agent's steps by these numbers (SPEC 8). With `turn_moves: true` every
move to a 4-neighbour costs one tick, so on a static map the optimum is the BFS distance. With
movers the optimum depends on the episode's mover phases: the wavefront below knows the movers'
deterministic motion (each kind's `step` and `cycle_length`, `maps/movers.py`) and applies the
tick rules of SPEC 2 exactly. Stochastic movers ignore the robot too, so an episode's mover
trajectory is fixed by its draws: `hindsight_optimal_steps` runs the same wavefront on the
recorded cells, for the hindsight optimum and whether any collision-free route existed.
A mover's state is `(at, direction)`: the index of its cell in
its kind's `cells` (a shuttle's: along - lo) and its direction.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Iterable, Sequence

import numpy as np

from hybridq.maps.scenario import HEADING_DELTAS, Cell, Mover, Scenario


def bfs_distances(blocked: np.ndarray, sources: Iterable[Cell]) -> np.ndarray:
    """4-connected multi-source BFS: int32 `[H, W]` steps to the nearest source, -1 unreachable.

    Sources outside the grid or on obstacles raise ValueError; an obstacle cell is always -1.
    """
    blocked = np.asarray(blocked, dtype=bool)
    h, w = blocked.shape
    pw = w + 2
    # padded flat lists: a blocked border replaces the bounds checks
    free = np.pad(~blocked, 1, constant_values=False).ravel().tolist()
    dist = [-1] * len(free)
    queue: deque[int] = deque()
    for cell in sources:
        r, c = int(cell[0]), int(cell[1])
        if not (0 <= r < h and 0 <= c < w):
            raise ValueError(f"BFS source {(r, c)} is outside the {h}x{w} grid")
        if blocked[r, c]:
            raise ValueError(f"BFS source {(r, c)} is on an obstacle")
        i = (r + 1) * pw + c + 1
        if dist[i] < 0:
            dist[i] = 0
            queue.append(i)
    offsets = [dr * pw + dc for dr, dc in HEADING_DELTAS]
    while queue:
        i = queue.popleft()
        d = dist[i] + 1
        for o in offsets:
            j = i + o
            if free[j] and dist[j] < 0:
                dist[j] = d
                queue.append(j)
    return np.asarray(dist, dtype=np.int32).reshape(h + 2, pw)[1:-1, 1:-1].copy()


def _default_max_steps(scenario: Scenario, max_steps: int | None) -> int:
    if max_steps is None:
        return 4 * scenario.height * scenario.width
    if max_steps < 0:
        raise ValueError(f"max_steps must be >= 0, not {max_steps}")
    return int(max_steps)


def _check_phases(scenario: Scenario, at: np.ndarray, direction: np.ndarray) -> None:
    m = len(scenario.movers)
    if at.ndim != 2 or at.shape != direction.shape or at.shape[1] != m:
        raise ValueError(
            f"at/direction must both have shape [B, {m}] (one column per mover), "
            f"got {at.shape} and {direction.shape}"
        )
    if m == 0:
        return
    n = np.array([len(mv.cells) for mv in scenario.movers])
    bad = (at < 0) | (at >= n)
    if bad.any():
        b, k = np.argwhere(bad)[0]
        raise ValueError(
            f"mover {k} of episode {b}: at={at[b, k]} outside its {n[k]} cells [0, {n[k] - 1}]"
        )
    if not np.isin(direction, (-1, 1)).all():
        raise ValueError("mover directions must be +1 or -1")


def optimal_steps_batch(
    scenario: Scenario,
    at: np.ndarray | Sequence,
    direction: np.ndarray | Sequence,
    max_steps: int | None = None,
) -> np.ndarray:
    """Fewest ticks from start to goal for B episodes at once: int64 `[B]`, -1 if unreachable.

    `at`/`direction` are int arrays `[B, M]`: each mover's state at t=0 (the episode's phases):
    the index of its cell in its `cells` and its direction. Episodes finishing later than
    `max_steps` (default `4*H*W`) count as unreachable. Runs one wavefront of bool grids over
    all episodes (`_search`); episodes the movers make unreachable forever may run all
    `max_steps` ticks.
    """
    at = np.asarray(at, dtype=np.int64)
    direction = np.asarray(direction, dtype=np.int64)
    if at.ndim == 1 and len(scenario.movers) == 0:
        at = at.reshape(-1, 0)
        direction = direction.reshape(-1, 0)
    _check_phases(scenario, at, direction)
    limit = _default_max_steps(scenario, max_steps)
    batch = at.shape[0]
    result = np.full(batch, -1, dtype=np.int64)
    if batch == 0:
        return result

    # The static distance is a lower bound and tells at once whether the goal is reachable at all.
    static = int(bfs_distances(scenario.blocked, [scenario.start])[scenario.goal])
    if static < 0 or static > limit:
        return result
    if not scenario.movers:
        result[:] = static
        return result
    return _wavefront(scenario, at, direction, limit, result)


def _mover_transitions(movers: Sequence[Mover]) -> tuple[np.ndarray, ...]:
    """The movers' rule (each kind's `step`) as a table: for mover k in state (a, d), code
    `first[k] + 2 * a + (d > 0)` indexes its next index and direction."""
    sizes = np.array([2 * len(mv.cells) for mv in movers], dtype=np.int64)
    first = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int64)
    next_at = np.zeros(int(sizes.sum()), dtype=np.int64)
    next_dir = np.zeros(int(sizes.sum()), dtype=np.int64)
    for k, mv in enumerate(movers):
        if not mv.deterministic or mv.period != 1:
            raise ValueError(f"the (cell, time) search needs movers that move every tick: {mv}")
        for a in range(len(mv.cells)):
            for d in (-1, 1):
                code = first[k] + 2 * a + (d > 0)
                next_at[code], next_dir[code], _ = mv.step((a, d, 0))
    return next_at, next_dir, first


def _padded_cells(scenario: Scenario) -> tuple[np.ndarray, np.ndarray]:
    """Padded flat cells (a blocked border around the grid, `(r + 1) * (W + 2) + c + 1`) of
    every mover's cells, mover k's from `first[k]` on (index `at`)."""
    pw = scenario.width + 2
    movers = scenario.movers
    cell_list = np.array(
        [(r + 1) * pw + c + 1 for mv in movers for r, c in mv.cells], dtype=np.int64
    )
    lengths = np.array([len(mv.cells) for mv in movers], dtype=np.int64)
    first = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64)
    return cell_list, first


def _wavefront(
    scenario: Scenario,
    at: np.ndarray,
    direction: np.ndarray,
    limit: int,
    result: np.ndarray,
) -> np.ndarray:
    """The deterministic movers' wavefront: their states advance by their kinds' rule (one
    gather of its table per tick); dead ends are found by the movers' period."""
    cell_list, cell_first = _padded_cells(scenario)
    next_at, next_dir, first = _mover_transitions(scenario.movers)
    # After the first tick every mover cycles with its kind's `cycle_length` (its t=0 state may
    # be a transient one: a shuttle at an end, facing outward). So the transfer from tick t to
    # t+1 repeats every `period` ticks for t >= 1, and if the wavefront at 1 + (k+1)*period is a
    # subset of the one at 1 + k*period it can only shrink from then on: the goal will never be
    # reached.
    period = math.lcm(*(mv.cycle_length for mv in scenario.movers))
    state = {"at": at, "dir": direction, "t": 0}

    def cells_at(t: int, active: np.ndarray) -> np.ndarray:
        while state["t"] < t:  # every episode's movers, in lock step with the ticks
            code = first + 2 * state["at"] + (state["dir"] > 0)
            state["at"], state["dir"] = next_at[code], next_dir[code]
            state["t"] += 1
        return cell_list[cell_first + state["at"][active]]

    return _search(scenario, cells_at, limit, result, period)


def _search(scenario, cells_at, limit: int, result: np.ndarray, period: int | None) -> np.ndarray:
    """The (cell, time) wavefront of all episodes at once: `reach[b]` holds the cells the
    agent can occupy at tick t without having collided. Each tick dilates it by one 4-step
    (plus waiting), takes the movers to their cells of the tick (`cells_at(t, active)`: padded
    flat cells `[n, M]` of the active episodes) and removes the cells SPEC 2 calls collisions.
    `period`: the ticks after which the movers' motion repeats (None: it need not)."""
    h, w = scenario.shape
    # Cells live in the grid padded by a blocked border, flattened: a 4-step is a flat offset and
    # the border (blocked in `free`) absorbs steps that would leave the grid or wrap a row.
    pw = w + 2
    size = (h + 2) * pw
    offsets = np.array([dr * pw + dc for dr, dc in HEADING_DELTAS])
    free = np.pad(~scenario.blocked, 1, constant_values=False).ravel()
    goal = (scenario.goal[0] + 1) * pw + scenario.goal[1] + 1
    start = (scenario.start[0] + 1) * pw + scenario.start[1] + 1

    active = np.arange(result.shape[0])  # episode ids still searching
    reach = np.zeros((len(active), size), dtype=bool)
    reach[:, start] = True
    checkpoint: np.ndarray | None = None
    old_cells = cells_at(0, active)  # [n, M] flat mover cells at tick t (-1: none)

    for t in range(limit):
        new_cells = cells_at(t + 1, active)
        n = len(active)
        row_start = (np.arange(n) * size)[:, None]  # [n, 1] offset of each episode's row

        # dilate: stay, or one step along each heading
        nxt = reach.copy()
        for o in offsets:
            if o > 0:
                nxt[:, o:] |= reach[:, :-o]
            else:
                nxt[:, :o] |= reach[:, -o:]

        # Swaps are collisions: a mover going y -> x forbids the agent's step x -> y. Only the
        # movers' old cells y are affected, so recompute reach there from the allowed neighbours.
        swapped = (new_cells != old_cells) & (new_cells >= 0) & (old_cells >= 0)
        if swapped.any():
            flat = reach.reshape(-1)
            y = (row_start + old_cells)[swapped]
            x = (row_start + new_cells)[swapped]
            cells, inverse = np.unique(y, return_inverse=True)
            # the agent enters y from z_k = y - offsets[k]; banned where z_k is the mover's new cell
            banned = np.zeros((len(cells), 4), dtype=bool)
            banned[inverse, np.argmax(offsets == (y - x)[:, None], axis=1)] = True
            value = flat[cells] | (flat[cells[:, None] - offsets] & ~banned).any(axis=1)
            nxt.reshape(-1)[cells] = value

        # collisions: walls/obstacles, and the movers' new cells
        nxt &= free
        taken = new_cells >= 0
        nxt.reshape(-1)[(row_start + new_cells)[taken]] = False
        reach = nxt
        old_cells = new_cells

        done = reach[:, goal]
        dead = ~reach.any(axis=1)
        if period is not None and t % period == 0:  # reach now holds tick 1 + k * period
            if checkpoint is not None:
                dead |= ~(reach & ~checkpoint).any(axis=1)
            checkpoint = reach.copy()
        if done.any():
            result[active[done]] = t + 1
        finished = done | dead
        if finished.all():
            break
        if finished.any():
            keep = ~finished
            active, reach, old_cells = active[keep], reach[keep], old_cells[keep]
            if checkpoint is not None:
                checkpoint = checkpoint[keep]
    return result


def hindsight_optimal_steps(
    scenario: Scenario, mover_cells: np.ndarray, max_steps: int | None = None
) -> np.ndarray:
    """Fewest ticks from start to goal for B episodes whose movers' cells are known at every
    tick (recorded, or replayed from the episodes' draws: movers ignore the robot): int64
    `[B]`, -1 where no collision-free route within `max_steps` existed.

    `mover_cells` is int `[B, T + 1, M]`: mover k's `(row * W + col)` cell at tick t of
    episode b (-1: none), for t = 0 .. T with T >= the limit (default `4*H*W`). The same
    wavefront and collision rules as `optimal_steps_batch` (SPEC 2), on these cells."""
    cells = np.asarray(mover_cells, dtype=np.int64)
    limit = _default_max_steps(scenario, max_steps)
    if cells.ndim != 3 or cells.shape[1] < limit + 1:
        raise ValueError(f"mover_cells must be [B, T + 1, M] with T >= {limit}, got {cells.shape}")
    result = np.full(cells.shape[0], -1, dtype=np.int64)
    if cells.shape[0] == 0:
        return result
    static = int(bfs_distances(scenario.blocked, [scenario.start])[scenario.goal])
    if static < 0 or static > limit:
        return result
    if cells.shape[2] == 0:
        result[:] = static
        return result
    w = scenario.width
    padded = np.where(cells >= 0, (cells // w + 1) * (w + 2) + cells % w + 1, -1)
    return _search(scenario, lambda t, active: padded[active, t], limit, result, None)


def optimal_steps(
    scenario: Scenario,
    mover_state: Sequence[tuple[int, int]] | None = None,
    max_steps: int | None = None,
) -> int | None:
    """Fewest ticks from start to goal, or None if not reachable within `max_steps`.

    Without movers this is the 4-connected BFS distance. With movers it is a search over
    (cell, time) that knows the movers' motion, allows waiting and obeys SPEC 2's collision rules
    (see `optimal_steps_batch`). `mover_state` is one `(at, direction)` per mover at t=0;
    by default each mover's fixed-phase start (`start_state`).
    """
    if mover_state is None:
        mover_state = [mv.start_state()[:2] for mv in scenario.movers]
    if len(mover_state) != len(scenario.movers):
        raise ValueError(
            f"mover_state has {len(mover_state)} entries, the scenario has "
            f"{len(scenario.movers)} movers"
        )
    at = np.array([[int(a) for a, _ in mover_state]], dtype=np.int64).reshape(1, -1)
    direction = np.array([[int(d) for _, d in mover_state]], dtype=np.int64).reshape(1, -1)
    steps = int(optimal_steps_batch(scenario, at, direction, max_steps)[0])
    return None if steps < 0 else steps
