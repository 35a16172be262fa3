"""The mover model in plain Python: what a kind of mover declares (SPEC 2).

A mover walks over a list of cells, its `cells` in route order; its state is `(at, direction,
wait)`: the index of its cell in that list, its direction along the list (+1 / -1) and the
countdown of its `period` (it moves on the ticks where `wait` is 0; always 0 for period 1).
Every consumer reads what a kind declares here and re-derives none of it: the world bakes
`cells`, `kind_id`, `period` and `cell_axes` into its tables (`world/tables.py`; the fast
path's twin of each rule is `world/movers.py`), the plain-Python reference steps movers with
`step` and `reset`, planning takes `step` and `cycle_length`, the pictures draw `shape`.

The kinds (SPEC 2): `Mover`, the shuttle, patrols a straight segment back and forth (with a
`pause` probability it is the `pausing` kind); `RandomWalker` steps to a uniformly random one of
stay and its free 4-neighbours inside its area each tick (MiniGrid's Dynamic-Obstacles);
`LoopMover` walks a closed route of waypoints round and round (a person walking round a block). Any
kind may have a `period` (it moves every k-th tick) and a `pause` (each moving tick it stays
with that probability). A stochastic kind's `step` takes the tick's draw `z`
(`maps/counter_draws.py`: a pause reads its low 24 bits, a choice among cells its top 32).
Records are what run files fingerprint through their `repr`: a shuttle without pause or period
keeps the repr it always had.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import ClassVar, NamedTuple

import numpy as np

from hybridq.maps.choices import DEFAULT_PAUSE
from hybridq.maps.counter_draws import below_threshold, threshold_of, uniform_index

Cell = tuple[int, int]
MoverState = tuple[int, int, int]  # (at: index into `cells`, direction +1 / -1, wait)

# Kind ids: the fast path's switch (`world/movers.py`) and the baked `mover_kind` table.
SHUTTLE, RANDOM_WALK, LOOP = 0, 1, 2

# Neighbour order of a random walker's moves (E, N, W, S: `maps.scenario.HEADING_DELTAS`).
NEIGHBOUR_DELTAS: tuple[Cell, ...] = ((0, 1), (-1, 0), (0, -1), (1, 0))

# Lane axes of a cell (`cell_axes`): bit 0 a step along a row (horizontal), bit 1 along a column.
AXIS_H, AXIS_V = 1, 2


class MoverShape(NamedTuple):
    """How the pictures draw a mover's cells: `kind` "segment" (a line from `points[0]` to
    `points[1]`), "area" (the box from corner `points[0]` to corner `points[1]`) or "path" (a
    line through all its points)."""

    kind: str
    points: tuple[Cell, ...]


def advance_mover(along: int, direction: int, lo: int, hi: int) -> tuple[int, int]:
    """One tick of a shuttle: step; if blocked, reverse and step the other way; else stay
    (SPEC 2). The patrol range `lo..hi` is all free cells, so "blocked" means leaving the
    range. Returns the new (along, direction)."""
    nxt = along + direction
    if lo <= nxt <= hi:
        return nxt, direction
    direction = -direction
    nxt = along + direction
    if lo <= nxt <= hi:
        return nxt, direction
    return along, direction


def phase_index(u_along: float, n: int) -> int:
    """The cell index a reset's uniform `u_along` (a float32 value) picks among `n` cells:
    `min(int(f32(u * n)), n - 1)`, the float32 product the world's resets compute."""
    # u is a float32 and n a small integer: the double product is exact, and its rounding to
    # float32 is the float32 product
    return min(int(np.float32(u_along * n)), n - 1)


class Pacing:
    """What every kind shares: a `period` (it moves on every period-th tick: its state's
    `wait` counts down to 0) and a `pause` (each moving tick it stays put with that
    probability: a draw)."""

    pause: float
    period: int

    @property
    def pause_threshold(self) -> int:
        return threshold_of(self.pause)

    @property
    def deterministic(self) -> bool:
        """Its next state is a function of its state (no draw)."""
        return self.pause == 0.0 and not self.walks

    walks: ClassVar[bool] = False  # it chooses among cells (a draw every moving tick)

    def paced_step(self, state: MoverState, z: int) -> MoverState | None:
        """The state one tick on if pacing decides it (counting down, or a pause), else None:
        the kind's own move then applies."""
        at, d, wait = state
        if wait > 0:
            return at, d, wait - 1
        if self.pause and below_threshold(z, self.pause_threshold):
            return at, d, self.period - 1
        return None

    def _check_pacing(self) -> None:
        if not 0.0 <= self.pause < 1.0:
            raise ValueError(f"pause must be in [0, 1), not {self.pause}")
        if int(self.period) != self.period or self.period < 1:
            raise ValueError(f"period must be a positive integer, not {self.period}")


@dataclass(frozen=True, repr=False)
class Mover(Pacing):
    """The shuttle: a dynamic obstacle patrolling a straight segment (SPEC 2).

    `axis` is "h" (moves along the row, changing column) or "v" (changes row). `lo`..`hi` is the
    inclusive patrol range of the moving coordinate (column for "h", row for "v"); `fixed` is the
    other coordinate. `start`/`direction` are used when `mover_phase: fixed`. Its `cells` are
    the patrol from lo to hi, so its index `at` is `along - lo`. With `pause` > 0 it is the
    `pausing` kind.
    """

    axis: str
    fixed: int
    lo: int
    hi: int
    start: int
    direction: int
    pause: float = 0.0
    period: int = 1

    kind_id: ClassVar[int] = SHUTTLE

    def __post_init__(self) -> None:
        self._check_pacing()

    def __repr__(self) -> str:
        fields = f"axis={self.axis!r}, fixed={self.fixed}, lo={self.lo}, hi={self.hi}, "
        fields += f"start={self.start}, direction={self.direction}"
        if self.pause or self.period != 1:  # a plain shuttle keeps the repr run files hashed
            fields += f", pause={self.pause}, period={self.period}"
        return f"Mover({fields})"

    @property
    def kind(self) -> str:
        return "pausing" if self.pause else "shuttle"

    def cell(self, along: int) -> Cell:
        return (self.fixed, along) if self.axis == "h" else (along, self.fixed)

    @property
    def start_cell(self) -> Cell:
        return self.cell(self.start)

    @property
    def patrol_cells(self) -> list[Cell]:
        return list(self.cells)

    @property
    def delta(self) -> Cell:
        """(d_row, d_col) of one step in direction +1."""
        return (0, 1) if self.axis == "h" else (1, 0)

    # -- what the kind declares ------------------------------------------------------------------

    @cached_property
    def cells(self) -> tuple[Cell, ...]:
        """The cells it can occupy, in route order (index `at` = along - lo)."""
        return tuple(self.cell(t) for t in range(self.lo, self.hi + 1))

    @property
    def cell_axes(self) -> tuple[int, ...]:
        """Per cell of `cells`, the axes of the steps it makes in or out of it (`AXIS_H`,
        `AXIS_V` bits): its axis; both for a mover that never moves (it blocks both ways)."""
        bits = AXIS_H | AXIS_V if self.lo == self.hi else AXIS_H if self.axis == "h" else AXIS_V
        return (bits,) * len(self.cells)

    @property
    def cycle_length(self) -> int | None:
        """Ticks after which its state repeats, from its second tick on (the first may start
        at an end facing outward): 2 * (hi - lo) * period, 1 for a mover that never moves;
        None for a pausing one (it never repeats for sure)."""
        if not self.deterministic:
            return None
        return max(2 * (self.hi - self.lo), 1) * self.period

    @property
    def shape(self) -> MoverShape:
        return MoverShape("segment", (self.cells[0], self.cells[-1]))

    def start_state(self) -> MoverState:
        """Its state with `mover_phase: fixed`: the configured start and direction."""
        return self.start - self.lo, self.direction, 0

    def reset(self, u_along: float, u_flip: float) -> MoverState:
        """Its state with random phases from a reset's two uniforms: the cell `phase_index`
        picks, direction +1 iff `u_flip >= 0.5`."""
        return phase_index(u_along, len(self.cells)), 1 if u_flip >= 0.5 else -1, 0

    def step(self, state: MoverState, z: int = 0) -> MoverState:
        """Its state one tick on. `z` is the tick's random draw (read by a pause only)."""
        paced = self.paced_step(state, z)
        if paced is not None:
            return paced
        at, d, _ = state
        at, d = advance_mover(at, d, 0, len(self.cells) - 1)
        return at, d, self.period - 1

    def next_cells(self, state: MoverState) -> tuple[Cell, ...]:
        """The cells it may occupy next tick: the one its move takes it to, and (pausing, on a
        moving tick) the one it stands on."""
        at, d, wait = state
        if wait > 0:
            return (self.cells[at],)
        moved = self.cells[advance_mover(at, d, 0, len(self.cells) - 1)[0]]
        return (moved, self.cells[at]) if self.pause and moved != self.cells[at] else (moved,)


@dataclass(frozen=True)
class RandomWalker(Pacing):
    """A random walker (MiniGrid's Dynamic-Obstacles rule): each moving tick it goes to a
    uniformly random one of (stay, its free 4-neighbours inside its area). `area` is
    `(row0, col0, row1, col1)` (inclusive), `free` its free cells in row-major order (its
    `cells`), `start` its cell with `mover_phase: fixed`."""

    area: tuple[int, int, int, int]
    free: tuple[Cell, ...]
    start: Cell
    pause: float = 0.0
    period: int = 1

    kind_id: ClassVar[int] = RANDOM_WALK
    walks: ClassVar[bool] = True
    kind: ClassVar[str] = "random_walk"

    def __post_init__(self) -> None:
        self._check_pacing()
        if self.start not in self.free:
            raise ValueError(f"start {self.start} is not a free cell of its area {self.area}")

    @property
    def start_cell(self) -> Cell:
        return self.start

    @property
    def cells(self) -> tuple[Cell, ...]:
        return self.free

    @cached_property
    def neighbours(self) -> tuple[tuple[int, ...], ...]:
        """Per index, the indices of its free 4-neighbours in `NEIGHBOUR_DELTAS` order (-1:
        none there): the moves a tick chooses among, after staying."""
        index = {c: i for i, c in enumerate(self.free)}
        return tuple(
            tuple(index.get((r + dr, c + dc), -1) for dr, dc in NEIGHBOUR_DELTAS)
            for r, c in self.free
        )

    @property
    def cell_axes(self) -> tuple[int, ...]:
        """It steps both ways on every cell."""
        return (AXIS_H | AXIS_V,) * len(self.free)

    cycle_length: ClassVar[None] = None  # it never repeats for sure

    @property
    def shape(self) -> MoverShape:
        r0, c0, r1, c1 = self.area
        return MoverShape("area", ((r0, c0), (r1, c1)))

    def start_state(self) -> MoverState:
        return self.free.index(self.start), 1, 0

    def reset(self, u_along: float, u_flip: float) -> MoverState:
        """A random cell of its area (as a shuttle's phase: `phase_index`); `u_flip` sets a
        direction it does not use, so every kind draws the same two uniforms."""
        return phase_index(u_along, len(self.free)), 1 if u_flip >= 0.5 else -1, 0

    def choices(self, at: int) -> tuple[int, ...]:
        """The indices a moving tick chooses among: stay first, then the free neighbours."""
        return (at, *(j for j in self.neighbours[at] if j >= 0))

    def step(self, state: MoverState, z: int = 0) -> MoverState:
        paced = self.paced_step(state, z)
        if paced is not None:
            return paced
        at, d, _ = state
        options = self.choices(at)
        return options[uniform_index(z, len(options))], d, self.period - 1

    def next_cells(self, state: MoverState) -> tuple[Cell, ...]:
        at, _, wait = state
        if wait > 0:
            return (self.free[at],)
        return tuple(self.free[j] for j in self.choices(at))


@dataclass(frozen=True)
class LoopMover(Pacing):
    """A mover on a closed route (`route`: its cells in walking order, each a 4-neighbour of
    the next and the last of the first), one cell a tick in its `direction` (+1 along the
    route, -1 against it), round and round. `waypoints` are the route's corners as
    configured; `start` its cell with `mover_phase: fixed`."""

    route: tuple[Cell, ...]
    waypoints: tuple[Cell, ...]
    start: Cell
    direction: int = 1
    pause: float = 0.0
    period: int = 1

    kind_id: ClassVar[int] = LOOP
    kind: ClassVar[str] = "loop"

    def __post_init__(self) -> None:
        self._check_pacing()

    @property
    def start_cell(self) -> Cell:
        return self.start

    @property
    def cells(self) -> tuple[Cell, ...]:
        return self.route

    @property
    def cell_axes(self) -> tuple[int, ...]:
        """Per cell, the axes of its steps in (from the previous cell) and out (to the next)."""
        n, out = len(self.route), []
        for i, (r, _c) in enumerate(self.route):
            bits = 0
            for nr, _ in (self.route[i - 1], self.route[(i + 1) % n]):
                bits |= AXIS_H if nr == r else AXIS_V
            out.append(bits)
        return tuple(out)

    @property
    def cycle_length(self) -> int | None:
        return len(self.route) * self.period if self.deterministic else None

    @property
    def shape(self) -> MoverShape:
        return MoverShape("path", (*self.waypoints, self.waypoints[0]))

    def start_state(self) -> MoverState:
        return self.route.index(self.start), self.direction, 0

    def reset(self, u_along: float, u_flip: float) -> MoverState:
        """A random cell of its route, walked either way (a shuttle's two uniforms)."""
        return phase_index(u_along, len(self.route)), 1 if u_flip >= 0.5 else -1, 0

    def step(self, state: MoverState, z: int = 0) -> MoverState:
        paced = self.paced_step(state, z)
        if paced is not None:
            return paced
        at, d, _ = state
        return (at + d) % len(self.route), d, self.period - 1

    def next_cells(self, state: MoverState) -> tuple[Cell, ...]:
        at, d, wait = state
        here = self.route[at]
        if wait > 0:
            return (here,)
        moved = self.route[(at + d) % len(self.route)]
        return (moved, here) if self.pause else (moved,)


MoverKind = Mover | RandomWalker | LoopMover


def _pacing(spec: dict, kind: str) -> tuple[float, int]:
    """(pause, period) from a mover's config: `pause` defaults to `DEFAULT_PAUSE` for the
    pausing kind, 0 for the others."""
    pause = spec.get("pause")
    if pause is None:
        pause = DEFAULT_PAUSE if kind == "pausing" else 0.0
    pause, period = float(pause), spec.get("period")
    period = 1 if period is None else int(period)
    if kind == "pausing" and pause == 0.0:
        raise ValueError("a pausing mover needs pause > 0 (or kind: shuttle)")
    return pause, period


def shuttle_from_config(spec: dict, cell: Cell, blocked: np.ndarray) -> Mover:
    """A shuttle (or pausing shuttle) from its config: `axis: h|v`, `direction: 1|-1`,
    `patrol: [lo, hi]`; without `patrol`, the maximal free run along its axis through `cell`."""
    r, c = cell
    h, w = blocked.shape
    axis = str(spec.get("axis", "h"))
    if axis not in ("h", "v"):
        raise ValueError(f"axis must be 'h' or 'v', not {axis!r}")
    direction = int(spec.get("direction", 1))
    if direction not in (1, -1):
        raise ValueError(f"direction must be 1 or -1, not {direction}")
    fixed, along, n = (r, c, w) if axis == "h" else (c, r, h)

    def free(t: int) -> bool:
        return 0 <= t < n and not (blocked[fixed, t] if axis == "h" else blocked[t, fixed])

    patrol = spec.get("patrol")
    if patrol is None:
        lo = along
        while free(lo - 1):
            lo -= 1
        hi = along
        while free(hi + 1):
            hi += 1
    else:
        try:
            lo, hi = (int(v) for v in patrol)
        except (TypeError, ValueError):
            raise ValueError("'patrol' must be [lo, hi]") from None
        if lo > hi:
            lo, hi = hi, lo
        if not (lo <= along <= hi):
            raise ValueError(f"cell {(r, c)} is outside its patrol [{lo}, {hi}]")
        for t in range(lo, hi + 1):
            if not free(t):
                where = (fixed, t) if axis == "h" else (t, fixed)
                raise ValueError(f"patrol crosses a wall or obstacle at {where}")
    if lo == hi:
        raise ValueError(f"at {(r, c)} it can never move (no free cell along axis {axis})")
    pause, period = _pacing(spec, str(spec.get("kind") or "shuttle"))
    return Mover(axis, fixed, lo, hi, along, direction, pause=pause, period=period)


def walker_from_config(spec: dict, cell: Cell, blocked: np.ndarray) -> RandomWalker:
    """A random walker from its config: `area: [row0, col0, row1, col1]` (default: the grid),
    starting (with `mover_phase: fixed`) at `cell`; it walks over the area's free cells that
    `cell` can reach inside it."""
    h, w = blocked.shape
    area = spec.get("area")
    if area is None:
        area = (0, 0, h - 1, w - 1)
    try:
        r0, c0, r1, c1 = (int(v) for v in area)
    except (TypeError, ValueError):
        raise ValueError("'area' must be [row0, col0, row1, col1]") from None
    if not (0 <= r0 <= r1 < h and 0 <= c0 <= c1 < w):
        raise ValueError(f"area {[r0, c0, r1, c1]} is not a box inside the {h}x{w} grid")
    if not (r0 <= cell[0] <= r1 and c0 <= cell[1] <= c1):
        raise ValueError(f"cell {cell} is outside its area {[r0, c0, r1, c1]}")
    # the free cells of the area it can reach from its cell (it never leaves the area)
    seen, todo = {cell}, [cell]
    while todo:
        r, c = todo.pop()
        for dr, dc in NEIGHBOUR_DELTAS:
            x = (r + dr, c + dc)
            if r0 <= x[0] <= r1 and c0 <= x[1] <= c1 and not blocked[x] and x not in seen:
                seen.add(x)
                todo.append(x)
    if len(seen) == 1:
        raise ValueError(f"at {cell} it can never move (no free neighbour inside its area)")
    pause, period = _pacing(spec, "random_walk")
    free = tuple(sorted(seen))
    return RandomWalker((r0, c0, r1, c1), free, cell, pause=pause, period=period)


def loop_from_config(spec: dict, cell: Cell, blocked: np.ndarray) -> LoopMover:
    """A loop from its config: `waypoints: [[r, c], ...]`, the corners of a closed route
    (each straight segment to the next, the last back to the first; free cells, no cell
    twice), walked in `direction` (1: in the waypoints' order), starting (with
    `mover_phase: fixed`) at `cell`, a cell of the route."""
    try:
        corners = [(int(p[0]), int(p[1])) for p in spec.get("waypoints") or ()]
    except (TypeError, ValueError, IndexError):
        raise ValueError("'waypoints' must be a list of [row, col]") from None
    if len(corners) < 2:
        raise ValueError("a loop needs 'waypoints': at least two corners of a closed route")
    route: list[Cell] = []
    for (r0, c0), (r1, c1) in zip(corners, corners[1:] + corners[:1], strict=True):
        if r0 != r1 and c0 != c1:
            raise ValueError(f"waypoints {(r0, c0)} -> {(r1, c1)} are not on one row or column")
        n = abs(r1 - r0) + abs(c1 - c0)
        for t in range(n):  # the segment's cells, its end left to the next segment
            x = (r0 + (r1 > r0) * t - (r1 < r0) * t, c0 + (c1 > c0) * t - (c1 < c0) * t)
            h, w = blocked.shape
            if not (0 <= x[0] < h and 0 <= x[1] < w) or blocked[x]:
                raise ValueError(f"the route crosses a wall or obstacle at {x}")
            route.append(x)
    if len(set(route)) != len(route) or len(route) < 2:
        raise ValueError("the route visits a cell twice: waypoints must trace a simple loop")
    if cell not in route:
        raise ValueError(f"cell {cell} is not on its route")
    direction = int(spec.get("direction", 1))
    if direction not in (1, -1):
        raise ValueError(f"direction must be 1 or -1, not {direction}")
    pause, period = _pacing(spec, "loop")
    return LoopMover(tuple(route), tuple(corners), cell, direction, pause=pause, period=period)


# How each configured `kind` builds its mover (`maps/scenario.py` calls these).
MOVER_BUILDERS = {
    "shuttle": shuttle_from_config,
    "pausing": shuttle_from_config,
    "random_walk": walker_from_config,
    "loop": loop_from_config,
}


__all__ = [
    "AXIS_H",
    "AXIS_V",
    "LOOP",
    "LoopMover",
    "MOVER_BUILDERS",
    "NEIGHBOUR_DELTAS",
    "RANDOM_WALK",
    "SHUTTLE",
    "Cell",
    "Mover",
    "MoverKind",
    "Pacing",
    "RandomWalker",
    "MoverShape",
    "MoverState",
    "advance_mover",
    "phase_index",
]
