"""The mover model in plain Python: what a kind of mover declares (SPEC 2).

A mover walks over a list of cells, its `cells` in route order; its state is `(at, direction,
wait)`: the index of its cell in that list, its direction along the list (+1 / -1) and the
countdown of its `period` (it moves on the ticks where `wait` is 0; always 0 for period 1).
Every consumer reads what a kind declares here and re-derives none of it: the world bakes
`cells`, `kind_id`, `period` and `cell_axes` into its tables (`world/tables.py`; the fast
path's twin of each rule is `world/movers.py`), the plain-Python reference steps movers with
`step` and `reset`, planning takes `step` and `cycle_length`, the pictures draw `shape`.

`Mover` is the one kind so far, the shuttle: it patrols a straight segment, back and forth.
Its record (axis, fixed, lo, hi, start, direction) is what run files fingerprint through its
`repr`, so the declarations are derived from the record, never added to it.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import ClassVar, NamedTuple

import numpy as np

Cell = tuple[int, int]
MoverState = tuple[int, int, int]  # (at: index into `cells`, direction +1 / -1, wait)

# Kind ids: the fast path's switch (`world/movers.py`) and the baked `mover_kind` table.
SHUTTLE = 0

# Lane axes of a cell (`cell_axes`): bit 0 a step along a row (horizontal), bit 1 along a column.
AXIS_H, AXIS_V = 1, 2


class MoverShape(NamedTuple):
    """How the pictures draw a mover's cells: `kind` "segment" (a line from `points[0]` to
    `points[1]`)."""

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


@dataclass(frozen=True)
class Mover:
    """The shuttle: a dynamic obstacle patrolling a straight segment (SPEC 2).

    `axis` is "h" (moves along the row, changing column) or "v" (changes row). `lo`..`hi` is the
    inclusive patrol range of the moving coordinate (column for "h", row for "v"); `fixed` is the
    other coordinate. `start`/`direction` are used when `mover_phase: fixed`. Its `cells` are
    the patrol from lo to hi, so its index `at` is `along - lo`.
    """

    axis: str
    fixed: int
    lo: int
    hi: int
    start: int
    direction: int

    kind_id: ClassVar[int] = SHUTTLE
    deterministic: ClassVar[bool] = True  # its next state is a function of its state
    period: ClassVar[int] = 1  # it moves every tick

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
    def cycle_length(self) -> int:
        """Ticks after which its state repeats, from its second tick on (the first may start
        at an end facing outward): 2 * (hi - lo), 1 for a mover that never moves."""
        return max(2 * (self.hi - self.lo), 1)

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
        """Its state one tick on. `z` is the tick's random draw (a shuttle uses none)."""
        at, d, wait = state
        if wait > 0:
            return at, d, wait - 1
        at, d = advance_mover(at, d, 0, len(self.cells) - 1)
        return at, d, self.period - 1

    def next_cells(self, state: MoverState) -> tuple[Cell, ...]:
        """The cells it may occupy next tick (a shuttle: the one `step` takes it to)."""
        return (self.cells[self.step(state)[0]],)


__all__ = [
    "AXIS_H",
    "AXIS_V",
    "SHUTTLE",
    "Cell",
    "Mover",
    "MoverShape",
    "MoverState",
    "advance_mover",
    "phase_index",
]
