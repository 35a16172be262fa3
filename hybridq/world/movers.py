"""The mover rules of the fast path, one home each (Numba, inlined into the kernels).

A mover slot m of env b walks over its cell list: `w.mover_cell_list[w.mover_first[b, m] +
at]` for `at` in `0 .. w.mover_len[b, m] - 1` (frame cells; a padding slot has one cell, -1).
Its state is three `[B, M]` int64 arrays: `at` (the index into the list), `direction` (+1 /
-1) and `wait` (the countdown of its period: it moves on the ticks where `wait` is 0). How it
walks is its kind, `w.mover_kind[b, m]` (`maps/movers.py`'s kind ids; its plain-Python twin is
the kind's class there, which the reference steps with):

- `SHUTTLE`: back and forth along the list (`shuttle_step`, SPEC 2's rule);
- `RANDOM_WALK`: to a uniformly random one of (stay, the free neighbours in its area:
  `w.mover_nbr[(first + at) * 4 + k]`, an index into its list or -1) (`walk_step`);
- `LOOP`: round its closed list, one index a tick in its direction (`loop_step`).

Any kind may pause (`w.mover_pause[b, m]`, a threshold of 2**24: each moving tick it stays with
that probability) and have a period (`w.mover_period`). A slot that pauses or walks draws
`tick_draw(key, step, m)` (`world/draws.py`) on its moving ticks, from its env's episode key and
the tick: the same numbers in every path and at any thread count.

Every compiled consumer (`world/fused_step.py`: the step, sensing, `mover_ahead`, the resets;
`learning/fused_tick.py`'s shield; `learning/fused_greedy.py`; the torch step through
`advance_movers`, `reset_movers`, `locate_movers`) reads a mover through these functions and
never re-derives a kind. A kind is a branch of `mover_step`, `mover_reset` and
`mover_next_cells` on its id.
"""

from __future__ import annotations

import numpy as np

from hybridq.maps.movers import LOOP, RANDOM_WALK, SHUTTLE
from hybridq.world.draws import below_threshold, next_key, tick_draw, uniform_index
from hybridq.world.kernels import jit, jit_inline

# The most cells `mover_next_cells` returns (stay and the four neighbours).
MAX_NEXT_CELLS = 5


@jit_inline
def shuttle_step(n, at, d):
    """SPEC 2's shuttle rule on a list of `n` cells: (next index, direction) of a shuttle at
    index `at` moving `d`: step; leaving the list, reverse and step; a one-cell list stays."""
    if not 0 <= at + d < n:
        d = -d
    return (at + d if 0 <= at + d < n else at), d


@jit_inline
def mover_cell(w, b, m, at):
    """Frame cell of slot m of env b at index `at` of its list (-1: a padding slot)."""
    return w.mover_cell_list[w.mover_first[b, m] + at]


@jit_inline
def loop_step(n, at, d):
    """A loop's next index on its closed list of `n` cells."""
    at += d
    if at < 0:
        at += n
    elif at >= n:
        at -= n
    return at


@jit_inline
def walk_step(at, n0, n1, n2, n3, z):
    """A random walker's move from index `at` with neighbour indices `n0`..`n3` (E, N, W, S;
    -1: none): choice `uniform_index(z, 1 + free neighbours)` of (stay, the neighbours in
    that order), as `maps/movers.py` `RandomWalker.step`."""
    count = 1 + (n0 >= 0) + (n1 >= 0) + (n2 >= 0) + (n3 >= 0)
    pick = uniform_index(z, count)
    for j in (n0, n1, n2, n3):
        if pick == 0:
            break
        if j >= 0:
            pick -= 1
            if pick == 0:
                return j
    return at


@jit_inline
def _neighbours(w, b, m, at):
    """Slot m's neighbour indices at index `at` (`w.mover_nbr`; -1 for every kind but the
    walker's)."""
    base = (w.mover_first[b, m] + at) * 4
    nbr = w.mover_nbr
    return nbr[base], nbr[base + 1], nbr[base + 2], nbr[base + 3]


@jit_inline
def mover_step(w, b, m, at, d, wait, key, step):
    """Slot m of env b one tick on from state (at, d, wait) at tick `step` of the episode of
    key `key` (its draw, where it pauses or walks): the new (at, d, wait)."""
    kind, n, period = w.mover_kind[b, m], w.mover_len[b, m], w.mover_period[b, m]
    pause = w.mover_pause[b, m]
    if wait > 0:
        return at, d, wait - 1
    if kind == SHUTTLE and pause == 0:  # the plain shuttle first: no draw, no neighbours
        at, d = shuttle_step(n, at, d)
        return at, d, period - 1
    z = tick_draw(key, step, m) if pause > 0 or kind == RANDOM_WALK else np.uint64(0)
    if pause > 0 and below_threshold(z, pause):
        return at, d, period - 1
    if kind == SHUTTLE:
        at, d = shuttle_step(n, at, d)
    elif kind == RANDOM_WALK:
        n0, n1, n2, n3 = _neighbours(w, b, m, at)
        at = walk_step(at, n0, n1, n2, n3, z)
    elif kind == LOOP:
        at = loop_step(n, at, d)
    return at, d, period - 1


@jit_inline
def mover_reset(w, b, m, u_along, u_flip):
    """Slot m's state at a reset with random phases, from the reset's two float32 uniforms:
    the index `min(int(u_along * len), len - 1)` (a float32 product), direction +1 iff
    `u_flip >= 0.5`, no wait (`maps/movers.py` `Mover.reset`)."""
    n = w.mover_len[b, m]
    return min(int(u_along * np.float32(n)), n - 1), 1 if u_flip >= 0.5 else -1, 0


@jit_inline
def mover_start(w, b, m):
    """Slot m's state at a reset with fixed phases: the configured start."""
    return w.mover_start_at[b, m], w.mover_start_dir[b, m], 0


@jit_inline
def mover_next_cells(w, b, m, at, d, wait):
    """The cells slot m may occupy next tick from state (at, d, wait): (count, certain,
    cells), the first `count` of the `MAX_NEXT_CELLS` cells valid; `certain`: it will be on
    the first (no draw can change where it goes)."""
    kind, n, pause = w.mover_kind[b, m], w.mover_len[b, m], w.mover_pause[b, m]
    first = w.mover_first[b, m]
    cells = w.mover_cell_list
    if wait > 0:
        return 1, True, (cells[first + at], -1, -1, -1, -1)
    if kind == SHUTTLE and pause == 0:
        nat, _ = shuttle_step(n, at, d)
        return 1, True, (cells[first + nat], -1, -1, -1, -1)
    here = cells[first + at]
    if kind == RANDOM_WALK:  # stays, or one of its free neighbours
        o1, o2, o3, o4, count = -1, -1, -1, -1, 1
        for j in _neighbours(w, b, m, at):
            if j >= 0:
                c = cells[first + j]
                if count == 1:
                    o1 = c
                elif count == 2:
                    o2 = c
                elif count == 3:
                    o3 = c
                else:
                    o4 = c
                count += 1
        return count, count == 1, (here, o1, o2, o3, o4)
    nat = loop_step(n, at, d) if kind == LOOP else shuttle_step(n, at, d)[0]
    moved = cells[first + nat]
    if pause > 0 and moved != here:
        return 2, False, (moved, here, -1, -1, -1)
    return 1, True, (moved, -1, -1, -1, -1)


@jit
def advance_movers(
    w, at, direction, wait, keys, steps, new_at, new_dir, new_wait, located, region, block, centre
):
    """The torch step's mover tick: every slot of every env one tick on from (`at`,
    `direction`, `wait`) at tick `steps[b]` of the episode of key `keys[b]` into the `new_*`
    arrays, and its *located cell* (`world/tables.py`
    `MoverLuts`) into `located` `[M * B]` (mover-major, int32): `region_of * block + centre +
    cell` (small frames) or the cell alone with `region_of * block + centre` in `region` (large
    frames, `region.shape[0] > 0`), where `region_of` is 0 for a padding slot and 1 + the
    direction of its step (0 E, 1 N, 2 W, 3 S, 4 none)."""
    B, M = at.shape
    Wf = w.frame_width
    for b in range(B):
        for m in range(M):
            a, d, wt = mover_step(w, b, m, at[b, m], direction[b, m], wait[b, m], keys[b], steps[b])
            new_at[b, m], new_dir[b, m], new_wait[b, m] = a, d, wt
            old_c, new_c = mover_cell(w, b, m, at[b, m]), mover_cell(w, b, m, a)
            step = new_c - old_c
            r = 0
            if new_c >= 0:
                r = 5  # none
                if step == 1:
                    r = 1
                elif step == -Wf:
                    r = 2
                elif step == -1:
                    r = 3
                elif step == Wf:
                    r = 4
            _locate(located, region, m * B + b, r, new_c, block, centre)


@jit
def reset_movers(
    w, envs, u_along, u_flip, random_phase, at, direction, wait, keys, located, region, block,
    centre,
):  # fmt: skip
    """The torch step's resets: the envs `envs` get their next episode key in `keys`, their
    slots their reset state (random phases from the `[n, M]` float32 uniforms, else the fixed
    start), written into `at`, `direction`, `wait` and their located cells (`advance_movers`'s,
    region as for a step of none) into `located` `[M * n]` (mover-major over `envs`)."""
    n = envs.shape[0]
    M = at.shape[1]
    for j in range(n):
        b = envs[j]
        keys[b] = next_key(keys[b])
        for m in range(M):
            if random_phase:
                a, d, wt = mover_reset(w, b, m, u_along[j, m], u_flip[j, m])
            else:
                a, d, wt = mover_start(w, b, m)
            at[b, m], direction[b, m], wait[b, m] = a, d, wt
            c = mover_cell(w, b, m, a)
            _locate(located, region, m * n + j, 5 if c >= 0 else 0, c, block, centre)


@jit
def locate_movers(w, at, located, region, block, centre):
    """Located cells `[M * B]` of the state's movers (region as for a step of none)."""
    B, M = at.shape
    for b in range(B):
        for m in range(M):
            c = mover_cell(w, b, m, at[b, m])
            _locate(located, region, m * B + b, 5 if c >= 0 else 0, c, block, centre)


@jit
def mover_trajectories(w, envs, at, direction, wait, keys, out):
    """The cells `out` `[n, T + 1, M]` (frame cells, -1 padding) of the movers of envs `envs`
    from their state (`at`, `direction`, `wait` `[B, M]`, draw keys `keys` `[B]`) at tick 0
    through tick T, as the step moves them (movers ignore the robot: this is the episode's
    trajectory, the hindsight yardstick's input)."""
    n, T1, M = out.shape
    for j in range(n):
        b = envs[j]
        for m in range(M):
            a, d, wt = at[b, m], direction[b, m], wait[b, m]
            out[j, 0, m] = mover_cell(w, b, m, a)
            for t in range(T1 - 1):
                a, d, wt = mover_step(w, b, m, a, d, wt, keys[b], t)
                out[j, t + 1, m] = mover_cell(w, b, m, a)


@jit_inline
def _locate(located, region, k, r, cell, block, centre):
    """Entry k of the located cells: block `r` (0: a padding slot) of `block` entries, at
    `centre` + the cell."""
    if region.shape[0] > 0:
        located[k] = cell if r > 0 else 0
        region[k] = r * block + centre
    else:
        located[k] = r * block + centre + (cell if r > 0 else 0)


__all__ = [
    "MAX_NEXT_CELLS",
    "advance_movers",
    "locate_movers",
    "mover_cell",
    "mover_next_cells",
    "mover_reset",
    "mover_start",
    "mover_step",
    "loop_step",
    "mover_trajectories",
    "reset_movers",
    "shuttle_step",
    "walk_step",
]
