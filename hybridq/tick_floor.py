"""The floor under the training tick: a compiled loop doing only the work no tick can skip.

Per env, the unavoidable work of a Q-learning tick on a large table: two random reads of an
A-float row of a 10 MiB table (the state's row, for the greedy pick, and the next state's, for
the bootstrap), one write into the first row, and six shuttle updates (SPEC 2's rule, its one
home `world/movers.py` `shuttle_step`). No
world, no agent: the bench times it next to the full tick at the same B, in turns, so the ratio
tick / floor compares the two on one machine at one moment (absolute rates move with the
machine's load; the ratio much less).
"""

from __future__ import annotations

from collections.abc import Callable

import numba
import numpy as np

from hybridq.world.movers import shuttle_step

FLOOR_TABLE_BYTES = 10 * 2**20
FLOOR_ACTIONS = 5
FLOOR_MOVERS = 6
FLOOR_ROUNDS = 64  # pre-drawn index sets, used in turn (a new draw per call would be timed)


@numba.njit(cache=True, nogil=True)
def floor_tick(q, states, next_states, length, at, direction, alpha, gamma):
    """One floor tick of every env (`states[b]`, `next_states[b]`: row numbers of `q`,
    `A` floats each): the row max of both rows, one Q update of the state's first maximum, and
    the env's shuttles advanced in place (`at`, `direction` over `length` cells each)."""
    A = q.shape[1]
    for b in range(states.shape[0]):
        s, s2 = states[b], next_states[b]
        a, best = 0, q[s, 0]
        for k in range(1, A):
            if q[s, k] > best:
                a, best = k, q[s, k]
        boot = q[s2, 0]
        for k in range(1, A):
            boot = max(boot, q[s2, k])
        q[s, a] = best + alpha * (gamma * boot - best)
        for m in range(at.shape[1]):
            at[b, m], direction[b, m] = shuttle_step(length[b, m], at[b, m], direction[b, m])


def floor_ticks(num_envs: int, ticks: int, seed: int = 0) -> Callable[[], int]:
    """A bench function: `ticks` floor ticks of `num_envs` envs per call; returns the ticks.
    The rows are drawn up front, uniform over the 10 MiB table (a cold row each read, as a
    large table's are); movers patrol lanes of 2-12 cells from random phases."""
    rng = np.random.default_rng(seed)
    rows = FLOOR_TABLE_BYTES // 4 // FLOOR_ACTIONS
    q = rng.standard_normal((rows, FLOOR_ACTIONS)).astype(np.float32)
    draws = [rng.integers(0, rows, (2, num_envs)) for _ in range(FLOOR_ROUNDS)]
    shape = (num_envs, FLOOR_MOVERS)
    length = rng.integers(1, 12, shape) + 1
    at = rng.integers(0, length)
    direction = np.where(rng.random(shape) < 0.5, -1, 1).astype(np.int64)
    alpha, gamma = np.float32(0.1), np.float32(0.99)
    k = [0]

    def run() -> int:
        for _ in range(ticks):
            states, next_states = draws[k[0] % FLOOR_ROUNDS]
            floor_tick(q, states, next_states, length, at, direction, alpha, gamma)
            k[0] += 1
        return ticks

    return run


__all__ = ["FLOOR_TABLE_BYTES", "floor_tick", "floor_ticks"]
