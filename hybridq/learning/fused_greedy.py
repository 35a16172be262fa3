"""Greedy evaluation as one compiled loop (Numba): every env's whole episode in one call.

`run_greedy` (`learning/greedy.py`) plays one greedy episode per env. With `backend=fused` it
hands the episodes to `greedy_episodes` here, which runs them to their ends inside one kernel:
tick by tick over the envs still running, the tick of `learning/fused_tick.py` at epsilon 0 and
without the update (`act_env`, `step_env`, `sense_code`, `reward_env`, `next_state`: the same
compiled rules), the return summed in float32, and Brent's loop cut on the world state
(`greedy.LoopCut`, the same rule and ring). No Python runs per tick, where the torch loop makes
~40 tensor calls a tick.

The results are those of the torch loop, bit for bit (`tests/test_fused_greedy.py`): steps,
outcomes, returns, collisions, cut episodes, and the recorded env's route, built from the
kernel's trace of that env (its state before each tick, the action, whether it was guided,
and the pose it ended in). The finished envs are not reset: the world's state is left where
their episodes ended, and the next evaluation resets it anyway.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from hybridq.learning.agents import Agent
from hybridq.learning.fused_tick import act_env, next_state, reward_env
from hybridq.learning.rewards import Rewards
from hybridq.world.batched import World
from hybridq.world.fused_step import pack_code, sense_code, step_env
from hybridq.world.kernels import (
    FusedUnavailable,
    SerialOrParallel,
    jit_inline,
    numba,
    prange,
    use_threads,
)
from hybridq.world.outcomes import TIMEOUT
from hybridq.world.tables import COLLIDED, DONE, OUTCOME

# The trace of the recorded env, one row per tick: its state before the tick, then the action
# and whether it was guided (the movers' states follow: M indices, M directions, M waits).
T_CELL, T_HEADING, T_SENSORS, T_PREV, T_STEPS = 0, 1, 2, 5, 8
T_ACTION, T_GUIDED, T_MOVERS = 9, 10, 11
# The end row: the pose the episode ended in (before any reset), its steps and outcome, then
# the movers' states there (as the trace's).
E_CELL, E_HEADING, E_SENSORS, E_PREV, E_STEPS, E_OUTCOME, E_MOVERS = 0, 1, 2, 5, 8, 9, 10


@jit_inline
def _same_state(b, cell, heading, sensors, prev, at, direction, wait, saved, M):
    """Env b's world state equals its `saved` one (cell, heading, readings, previous
    readings, movers' states: `greedy.LoopCut`'s key)."""
    if cell[b] != saved[b, 0] or heading[b] != saved[b, 1]:
        return False
    for k in range(3):
        if sensors[b, k] != saved[b, 2 + k] or prev[b, k] != saved[b, 5 + k]:
            return False
    for m in range(M):
        if (
            at[b, m] != saved[b, 8 + m]
            or direction[b, m] != saved[b, 8 + M + m]
            or wait[b, m] != saved[b, 8 + 2 * M + m]
        ):
            return False
    return True


@jit_inline
def _save_state(b, cell, heading, sensors, prev, at, direction, wait, saved, M):
    saved[b, 0], saved[b, 1] = cell[b], heading[b]
    for k in range(3):
        saved[b, 2 + k], saved[b, 5 + k] = sensors[b, k], prev[b, k]
    for m in range(M):
        saved[b, 8 + m], saved[b, 8 + M + m] = at[b, m], direction[b, m]
        saved[b, 8 + 2 * M + m] = wait[b, m]


@jit_inline
def _movers_into(row, first, b, at, direction, wait, M):
    """Env b's movers' states into `row` from column `first` on (M indices, directions,
    waits)."""
    for m in range(M):
        row[first + m], row[first + M + m] = at[b, m], direction[b, m]
        row[first + 2 * M + m] = wait[b, m]


def _greedy_episodes(
    w, g, rw, q, num_actions, cut, ring,
    cell, heading, sensors, prev, steps, at, direction, wait, keys, states,
    out_steps, out_outcome, out_return, out_hit, out_loop, record, trace, end,
):  # fmt: skip
    """One greedy episode of every env from its current state. Per env: steps, outcome,
    return (float32), whether any tick collided, and `out_loop` (the tick the loop cut it
    after and the loop's length; -1: not cut). Env `record` (-1: none) is traced.

    Tick by tick over the envs still running, as the torch loop (tick `t` is the same for
    all, as `LoopCut` counts it), the envs of a tick in a `prange` loop."""
    B = cell.shape[0]
    A = num_actions
    M = at.shape[1]
    s = states.copy()
    rewards = np.zeros((B, ring if cut else 1), dtype=np.float32)
    saved = np.empty((B, 8 + 3 * M), dtype=np.int64)
    power = np.ones(B, dtype=np.int64)
    lam = np.zeros(B, dtype=np.int64)
    running = np.arange(B)
    alive = np.zeros(B, dtype=np.bool_)
    n_running = B
    for b in range(B):
        out_return[b], out_hit[b] = 0, False
        out_loop[b, 0], out_loop[b, 1] = -1, 0
        _save_state(b, cell, heading, sensors, prev, at, direction, wait, saved, M)
    t = 0
    while n_running > 0:
        # Envs are independent (no update): prange
        for j in prange(n_running):
            b = running[j]
            alive[j] = False
            c, h = cell[b], heading[b]
            code = pack_code(sensors, b)
            a, guided = act_env(w, g, q, A, b, s[b], code, c, h, at, direction, wait, False, 0)
            if b == record:
                row = trace[t]
                row[T_CELL], row[T_HEADING], row[T_STEPS] = c, h, steps[b]
                for k in range(3):
                    row[T_SENSORS + k], row[T_PREV + k] = sensors[b, k], prev[b, k]
                row[T_ACTION], row[T_GUIDED] = a, 1 if guided else 0
                _movers_into(row, T_MOVERS, b, at, direction, wait, M)
            new_c, new_h, n_steps, status = step_env(
                w, A, b, a, c, h, steps[b], at, direction, wait, keys[b]
            )
            scode = sense_code(w, b, new_c, new_h, at)
            collided = w.status_lut[COLLIDED, status] != 0
            out = w.status_lut[OUTCOME, status]
            rew = reward_env(w, g, rw, b, guided, collided, out, c, new_c)
            out_return[b] += rew
            if collided:
                out_hit[b] = True
            if w.status_lut[DONE, status] != 0:
                out_steps[b], out_outcome[b] = n_steps, out
                if b == record:
                    end[E_CELL], end[E_HEADING], end[E_STEPS], end[E_OUTCOME] = (
                        new_c, new_h, n_steps, out,
                    )  # fmt: skip
                    end[E_SENSORS], end[E_SENSORS + 1], end[E_SENSORS + 2] = (
                        scode // 16, scode // 4 % 4, scode % 4,
                    )  # fmt: skip
                    for k in range(3):
                        end[E_PREV + k] = sensors[b, k]
                    _movers_into(end, E_MOVERS, b, at, direction, wait, M)
                continue
            s[b] = next_state(w, g, b, new_c, new_h, scode, code, at, direction, wait)
            cell[b], heading[b], steps[b] = new_c, new_h, n_steps
            for k in range(3):
                prev[b, k] = sensors[b, k]
            sensors[b, 0], sensors[b, 1], sensors[b, 2] = scode // 16, scode // 4 % 4, scode % 4
            if cut:  # greedy.LoopCut.tick for a running env
                rewards[b, t % ring] = rew
                lam[b] += 1
                n = lam[b]
                if n <= ring and _same_state(
                    b, cell, heading, sensors, prev, at, direction, wait, saved, M
                ):
                    out_steps[b], out_outcome[b] = w.max_steps[b], TIMEOUT
                    out_loop[b, 0], out_loop[b, 1] = t, n
                    # greedy.LoopCut.fill_returns: the loop's rewards on to max_steps
                    ret = out_return[b]
                    for u in range(w.max_steps[b] - 1 - t):
                        ret += rewards[b, (t - n + 1 + u % n) % ring]
                    out_return[b] = ret
                    continue
                if n == power[b]:
                    _save_state(b, cell, heading, sensors, prev, at, direction, wait, saved, M)
                    power[b] *= 2
                    lam[b] = 0
            alive[j] = True
        still = 0
        for j in range(n_running):
            if alive[j]:
                running[still] = running[j]
                still += 1
        n_running = still
        t += 1


class GreedyEpisodes:
    """What `greedy_episodes` returns: per env `steps`, `outcome`, `returns` (float32), `hit`
    (any tick collided), `loop` (`[B, 2]`: the tick a loop cut the episode after and the
    loop's length; -1, 0 where not cut); for the recorded env, `trace` (one row per tick
    played, columns `T_*`) and `end` (columns `E_*`, where the episode ended; unset if cut)."""

    def __init__(self, n: int, trace_rows: int, num_movers: int) -> None:
        self.steps = np.zeros(n, dtype=np.int64)
        self.outcome = np.zeros(n, dtype=np.int64)
        self.returns = np.zeros(n, dtype=np.float32)
        self.hit = np.zeros(n, dtype=np.bool_)
        self.loop = np.zeros((n, 2), dtype=np.int64)
        self.trace = np.zeros((trace_rows, T_MOVERS + 3 * num_movers), dtype=np.int64)
        self.end = np.zeros(E_MOVERS + 3 * num_movers, dtype=np.int64)

    def traced_ticks(self, env: int) -> int:
        """How many trace rows env `env`'s episode filled."""
        t = int(self.loop[env, 0])
        return t + 1 if t >= 0 else int(self.steps[env])


_GREEDY_EPISODES = SerialOrParallel(_greedy_episodes)


def greedy_episodes(
    world: World,
    agent: Agent,
    rewards: Rewards,
    states: torch.Tensor,
    *,
    cut: bool,
    ring: int,
    record_env: int | None,
) -> GreedyEpisodes:
    """One greedy episode per env of `world` from its state now (fresh from `reset`), whose
    state codes are `states`; `cut`: Brent's loop cut with a ring of `ring` rewards. Raises
    `FusedUnavailable` where the compiled tick does not know the agent."""
    record = -1 if record_env is None else int(record_env)
    rows = int(world.env_max_steps[record]) if record >= 0 else 1
    out = GreedyEpisodes(world.num_envs, rows, world.num_movers)
    args = _kernel_args(world, agent, rewards, states, cut, ring, record, out)
    use_threads(world.num_envs)
    _GREEDY_EPISODES.for_envs(world.num_envs)(*args)
    return out


def load_kernel(
    world: World, agent: Agent, rewards: Rewards, eval_sizes: Sequence[int] = ()
) -> None:
    """Compile (or load from numba's cache) the kernel for the evaluations of a run on
    `world`'s kind of world (reset: its state's types are the kernel's) now, before training:
    compiling it at the first periodic evaluation would stall the progress bar. `eval_sizes`:
    the evaluations' numbers of envs (they pick the serial or parallel compilation), default
    `world`'s. Nothing where the compiled tick does not know the agent."""
    if world.state is None:
        raise ValueError("load_kernel needs a world after reset()")
    try:
        out = GreedyEpisodes(1, 1, world.num_movers)
        states = torch.zeros(world.num_envs, dtype=torch.int64)
        args = _kernel_args(world, agent, rewards, states, True, 1, -1, out)
    except FusedUnavailable:
        return
    use_threads(world.num_envs)  # starts numba's threads (keeping torch's count) before the load
    signature = tuple(numba.typeof(a) for a in args)
    for kernel in {_GREEDY_EPISODES.for_envs(n) for n in eval_sizes or [world.num_envs]}:
        kernel.compile(signature)


def _kernel_args(world, agent, rewards, states, cut, ring, record, out) -> tuple:
    """The kernel's arguments."""
    if numba is None:
        raise FusedUnavailable("backend=fused needs numba (pip install numba)")
    g = agent.kernel_tables()
    if g is None:
        raise FusedUnavailable(f"the fused tick does not know agent {type(agent).__name__}")
    st = world.state
    tensors = (st.cell, st.heading, st.sensors, st.prev_sensors, st.steps, st.mover_at,
               st.mover_dir, st.mover_wait, st.draw_key,
               states.to(torch.int64).contiguous())  # fmt: skip
    if not all(t.is_contiguous() for t in tensors):
        raise FusedUnavailable("the fused evaluation needs contiguous tensors")
    table = agent.table
    args = (
        world.tables, g, rewards.kernel_tables(), table.storage.numpy(), table.num_actions,
        bool(cut), int(ring), *(t.numpy() for t in tensors), out.steps, out.outcome,
        out.returns, out.hit, out.loop, record, out.trace, out.end,
    )  # fmt: skip
    return args


__all__ = ["GreedyEpisodes", "greedy_episodes", "load_kernel"]
