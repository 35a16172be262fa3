"""`backend=fused` (the default): the training tick as one compiled loop (Numba).

The torch tick (`world/batched.py` + `agents.py` + `rewards.py` + `qtable.py`) costs about 135
tensor calls whatever B, and at B <= 1024 their fixed dispatch cost is most of the tick. Here
the same tick runs as compiled loops over the envs, on the same memory (numpy views of the
world's state tensors and of the Q-table storage) and with the tables those modules bake: the
world's `WorldTables` (`world.tables`), the agent's `AgentTables` (`agent.kernel_tables()`) and
the rewards' `RewardTables` (`rewards.kernel_tables()`).

`FusedTick` (the training tick, `TrainLoop.tick`): `_train_tick` does, per env, the agent's
action (epsilon-greedy on the pre-update table, or the baked guidance), the world step of SPEC 2
(`world/fused_step.py`: `step_env`, `sense_code`), the reward, the Q target and the next state;
then the batched Q update with duplicate `(s, a)` targets averaged, in env order, as
`QTable.update` does; then `reset_finished` puts the finished envs at their start.

Same semantics, same random stream, same float32 rounding order: `tests/test_fused.py` asserts
that world states, Q-tables and episode records are bit-identical to the torch tick. Both draw
the tick's B uniforms then B actions from the loop's `MTState` (`world/draws.py`), so a run's
numbers do not depend on the backend. The kernel runs on `kernels.max_threads(B)` threads.
"""

from __future__ import annotations

import numpy as np
import torch

from hybridq.learning.agents import Agent
from hybridq.learning.qtable import QTable
from hybridq.learning.rewards import COLLISION_COL, GOAL_COL, GUIDED_COL, STEP_COL, Rewards
from hybridq.world.batched import World
from hybridq.world.draws import MAX_RANGE, MTState, fill_below, fill_uniform
from hybridq.world.fused_step import (
    PhaseDraws,
    mover_ahead,
    mover_may_meet,
    pack_code,
    reset_finished,
    sense_code,
    step_env,
)
from hybridq.world.kernels import (
    FusedUnavailable,
    jit_inline,
    jit_parallel,
    numba,
    prange,
    use_threads,
)
from hybridq.world.movers import mover_cell
from hybridq.world.outcomes import COLLISION, SUCCESS
from hybridq.world.tables import COLLIDED, DONE, OUTCOME, TERMINATED


@jit_inline
def _mover_beside(w, b, c, target, at):
    """A mover of env b stands on frame cell `target` (a step from cell c) or next to it
    (agents.py: `check`); of the movers `mover_near` names for c: no other comes that close."""
    row, col = w.cell_row, w.cell_col
    tr, tc = row[target], col[target]
    near, m, M = w.mover_near[w.frame_offset[b] + c], 0, at.shape[1]
    while near != 0 and m < M:
        if near & 1:
            x = mover_cell(w, b, m, at[b, m])
            if x >= 0 and abs(row[x] - tr) + abs(col[x] - tc) <= 1:
                return True
        near >>= 1
        m += 1
    return False


@jit_inline
def _threatened(w, g, b, c, target, at):
    """Frame cell `target` (a step from cell c) of env b is a lane cell with a mover on it or
    next to it."""
    return w.lanes[w.frame_offset[b] + target] != 0 and _mover_beside(w, b, c, target, at)


@jit_inline
def _shield(w, g, A, b, a, c, h, at, direction, wait):
    """agents.py `_hold_blind_moves`: a blind move into a threatened lane cell, or a move into
    a wall, becomes the first of (hold, 0, 1, ...) whose cell is free and not threatened; else
    the first whose cell no mover can meet this tick; else it stays."""
    ha = h * A + a
    into_wall = w.kind[w.frame_offset[b] + c + w.move_offset[ha]] == 1
    if not into_wall and (
        g.blind_move[ha] == 0 or not _threatened(w, g, b, c, c + w.move_offset[ha], at)
    ):
        return a
    for k in range(-1, A):
        cand = g.hold_action[ha] if k < 0 else k
        target = c + w.move_offset[h * A + cand]
        if w.kind[w.frame_offset[b] + target] != 1 and not _threatened(w, g, b, c, target, at):
            return cand
    for k in range(-1, A):
        cand = g.hold_action[ha] if k < 0 else k
        target = c + w.move_offset[h * A + cand]
        if w.kind[w.frame_offset[b] + target] != 1 and not mover_may_meet(
            w, b, c, target, at, direction, wait
        ):
            return cand
    return a


@jit_inline
def act_env(w, g, q, A, b, s, code, c, h, at, direction, wait, explore, explore_action):
    """agents.py `act` for env b in state s (sensor code `code`) at cell c, heading h: the
    baked guidance where it holds, else the table's first maximum (`explore_action` where
    `explore`, epsilon-greedy's random pick); then the shield. Returns (action, guided)."""
    guided = False
    a = -1
    radix, ahead_mul = g.ahead_radix, g.ahead_mul  # read before the branches (numba)
    if g.guide_key.shape[0] > 0:
        a = g.guide_lut[g.guide_key[(w.frame_offset[b] + c) * 4 + h] + g.guide_mul * code]
        guided = a >= 0
        if guided and a == 0 and radix > 0:  # agents.py `_ahead_guard`
            # the state's mover_ahead digit; the hybrid's is its last (ahead_mul 1): no division
            top = s if ahead_mul == 1 else s // ahead_mul
            pa = top & 3 if radix == 4 else top % 3
            guided = pa != 1 and pa != 3
    if not guided:
        if explore:
            a = explore_action
        else:  # argmax: the first maximum
            row = s * A
            a, best = 0, q[row]
            for k in range(1, A):
                if q[row + k] > best:
                    a, best = k, q[row + k]
    if g.blind_move.shape[0] > 0:  # agents.py `check`: the shield on blind lane entries
        a = _shield(w, g, A, b, a, c, h, at, direction, wait)
    return a, guided


@jit_inline
def reward_env(w, g, rw, b, guided, collided, out, c, new_c):
    """rewards.py `Rewards` for env b's move from frame cell c to new_c (float32)."""
    col = STEP_COL
    if collided or out == COLLISION:
        col = COLLISION_COL
    if out == SUCCESS:
        col = GOAL_COL
    if guided and g.reward_guided and rw.guided_column:
        col = GUIDED_COL
    rew = rw.table[w.scenario[b] * rw.columns + col]
    if rw.potential.shape[0] > 0 and not (collided or out == COLLISION):
        # + d(s) - gamma * d(s'), float32, in that order
        off = w.frame_offset[b]
        rew = rew + (rw.potential[off + c] - rw.gamma * rw.potential[off + new_c])
    return rew


@jit_inline
def next_state(w, g, b, new_c, new_h, scode, code, at, direction, wait):
    """The state code env b reaches (encoding.py): pose, sensor code `scode`, previous code."""
    s2 = g.state_table[(w.frame_offset[b] + new_c) * 4 + new_h]
    s2 += g.sensor_mul * scode + g.prev_mul * code
    if g.ahead_mul != 0:
        s2 += g.ahead_mul * mover_ahead(w, b, new_c, new_h, at, direction, wait)
    return s2


@jit_parallel
def _train_tick(
    w, g, rw, q, acc, num_actions, alpha, gamma, epsilon,
    mt_key, mt_pos, u, r,
    cell, heading, sensors, prev, steps, at, direction, wait, keys,
    states, next_states, episode_return,
    actions, reward, outcome, episode_steps, target, update_index, update_before,
    done_flag, done_envs, ep_returns, ep_steps, ep_outcomes, ep_envs, ep_at,
    reset_key, reset_pos, phases, random_phase,
):  # fmt: skip
    """One training tick of every env; returns (how many envs finished, first env with a
    non-finite written Q-value or -1). The finished envs go to the front of `done_envs`, and
    their episodes (return, steps, outcome, env), in env order, into `ep_returns`, `ep_steps`,
    `ep_outcomes`, `ep_envs` from position `ep_at` on. The epsilon-greedy numbers `u`, `r` are
    drawn first from the loop's MT19937 state `mt_key`, `mt_pos` (`world/draws.py`), as
    `QTable.epsilon_greedy` draws them (B uniforms, then B actions). The finished envs are then
    reset (`reset_finished`, their mover phases drawn from the world's state `reset_key`,
    `reset_pos`)."""
    B = cell.shape[0]
    A = num_actions
    fill_uniform(mt_key, mt_pos, u)
    fill_below(mt_key, mt_pos, A, r)
    # Envs are independent until the update (which reads nothing they write): prange.
    for b in prange(B):
        # -- act (agents.py): epsilon-greedy on the pre-update table, or the guidance
        s = states[b]
        code = pack_code(sensors, b)
        a, guided = act_env(
            w, g, q, A, b, s, code, cell[b], heading[b], at, direction, wait, u[b] < epsilon, r[b]
        )
        learn = g.learn_guided or not guided

        # -- step (world/fused_step.py, SPEC 2)
        new_c, new_h, n_steps, status = step_env(
            w, A, b, a, cell[b], heading[b], steps[b], at, direction, wait, keys[b]
        )
        scode = sense_code(w, b, new_c, new_h, at)
        collided = w.status_lut[COLLIDED, status] != 0
        terminated = w.status_lut[TERMINATED, status] != 0
        done = w.status_lut[DONE, status] != 0
        out = w.status_lut[OUTCOME, status]

        # -- reward (rewards.py) and Q target (qtable.py), against the pre-update table
        rew = reward_env(w, g, rw, b, guided, collided, out, cell[b], new_c)
        s2 = next_state(w, g, b, new_c, new_h, scode, code, at, direction, wait)
        boot = q[s2 * A]
        for k in range(1, A):
            boot = max(boot, q[s2 * A + k])
        if terminated:  # no bootstrap (qtable.py: masked to 0, then + reward)
            target[b] = rew
        elif gamma != 1:
            target[b] = boot * gamma + rew
        else:  # 1 * boot == boot: QTable.update skips the multiply too
            target[b] = boot + rew
        if learn:  # the entry this env updates, and its value before (the write log's)
            update_index[b] = s * A + a
            update_before[b] = q[s * A + a]
        else:
            update_index[b] = -1

        # -- records and the env's new state (resets finish in reset_finished)
        actions[b], reward[b], outcome[b], episode_steps[b] = a, rew, out, n_steps
        episode_return[b] += rew
        done_flag[b] = done
        if not done:
            cell[b], heading[b], steps[b] = new_c, new_h, n_steps
            for k in range(3):
                prev[b, k] = sensors[b, k]
            sensors[b, 0], sensors[b, 1], sensors[b, 2] = scode // 16, scode // 4 % 4, scode % 4
            next_states[b] = s2

    n_done = 0
    for b in range(B):
        if done_flag[b]:
            done_envs[n_done] = b
            e = ep_at + n_done
            ep_returns[e], ep_steps[e], ep_outcomes[e], ep_envs[e] = (
                episode_return[b],
                episode_steps[b],
                outcome[b],
                b,
            )
            n_done += 1
            episode_return[b] = 0
    # -- the batched update: sums and counts per (s, a) in env order, then one write each
    for b in range(B):
        i = update_index[b]
        if i >= 0:
            acc[2 * i] += target[b]
            acc[2 * i + 1] += 1
    bad = -1
    for b in range(B):
        i = update_index[b]
        if i >= 0 and acc[2 * i + 1] != 0:
            old = q[i]
            new = (acc[2 * i] / acc[2 * i + 1] - old) * alpha + old
            q[i] = new
            acc[2 * i] = 0
            acc[2 * i + 1] = 0
            if bad < 0 and not np.isfinite(new):
                bad = b
    if n_done:
        reset_finished(
            w, n_done, done_envs, reset_key, reset_pos, phases, random_phase,
            cell, heading, sensors, prev, steps, at, direction, wait, keys,
            g.state_table, g.sensor_mul, next_states, g.ahead_mul, done_envs[:0],
        )  # fmt: skip
    return n_done, bad


class FusedTick:
    """The fused training tick of one world + agent + table, on their own memory.

    `tick` reads and writes `world.state` and the Q-table storage in place. Outputs of the last
    tick are the `[B]` tensors `actions`, `reward`, `outcome`, `episode_steps`.
    """

    def __init__(
        self,
        world: World,
        agent: Agent,
        table: QTable,
        rewards: Rewards,
        alpha: float,
        gamma: float,
    ) -> None:
        if numba is None:
            raise FusedUnavailable("backend=fused needs numba (pip install numba)")
        if table.num_actions != world.num_actions:
            raise ValueError("table and world disagree on the number of actions")
        if table.num_actions > MAX_RANGE:  # as MTState.below
            raise FusedUnavailable(f"the fused tick draws for at most {MAX_RANGE} actions")
        self.world, self.agent, self.table = world, agent, table
        g = agent.kernel_tables()
        if g is None:
            raise FusedUnavailable(
                f"the fused tick does not know agent {type(agent).__name__} with encoder "
                f"{type(agent.encoder).__name__}"
            )
        self.g, self.rw = g, rewards.kernel_tables()
        B = world.num_envs
        self.np_dtype = np.float32 if table.dtype == torch.float32 else np.float64
        self.alpha, self.gamma = self.np_dtype(alpha), self.np_dtype(gamma)
        self.actions = torch.zeros(B, dtype=torch.int64)
        self.reward = torch.zeros(B, dtype=torch.float32)
        self.outcome = torch.zeros(B, dtype=torch.int64)
        self.episode_steps = torch.zeros(B, dtype=torch.int64)
        self._target = np.zeros(B, dtype=self.np_dtype)
        # flat Q index each env updates (-1: none) and that entry's value before the update; a
        # caller may swap in its own [B] arrays (a write log's slot)
        self.update_index = np.zeros(B, dtype=np.int64)
        self.update_before = np.zeros(B, dtype=self.np_dtype)
        self._done_flag = np.zeros(B, dtype=np.bool_)
        self._done_envs = np.zeros(B, dtype=np.int64)
        # the ended episodes' return, steps, outcome and env; a caller may hand in its own
        # arrays to `tick` (the records' buffer), written from a position on
        self.episodes = (
            np.zeros(B, dtype=np.float64), np.zeros(B, dtype=np.int64),
            np.zeros(B, dtype=np.int64), np.zeros(B, dtype=np.int64),
        )  # fmt: skip
        # this tick's epsilon-greedy draws, made by the kernel from the loop's MT19937 state
        self._u, self._r = np.empty(B, dtype=np.float32), np.empty(B, dtype=np.int64)
        self._phases = PhaseDraws(world)  # the resets' mover phases, from the world's state
        # numpy views of the table's memory and of this tick's own outputs (theirs for good)
        self._q = table.storage.numpy()
        self._acc = torch.view_as_real(table.scratch()).reshape(-1).numpy()  # (sum, count)
        self._outputs = [t.numpy() for t in (self.actions, self.reward, self.outcome)]
        self._outputs.append(self.episode_steps.numpy())
        self._load_kernel()

    def finished(self, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The `n` episodes that ended on the last `tick` into `episodes` (its own arrays), in
        env order: their returns (float64), steps, outcomes and envs (int64). Views of the
        kernel's buffers, valid until the next tick."""
        returns, steps, outcomes, envs = self.episodes
        return returns[:n], steps[:n], outcomes[:n], envs[:n]

    def _load_kernel(self) -> None:
        """Compile (or load from Numba's cache) the kernel for this run's argument types now,
        so the compile time does not land in the first training tick (and in `train_seconds`)."""
        B = self.world.num_envs
        ints, floats = torch.empty(B, dtype=torch.int64), torch.empty(B, dtype=torch.float32)
        draws = MTState().arrays
        args = self._args(0.0, draws, ints, ints, floats, self.episodes, 0, self._phases.args())
        use_threads(B)  # starts numba's threads (keeping torch's count) before the load
        _train_tick.compile(tuple(numba.typeof(a) for a in args))

    def _args(self, epsilon, draws, states, next_states, episode_return, episodes, at, resets):
        st = self.world.state
        views = []
        for t in (st.cell, st.heading, st.sensors, st.prev_sensors, st.steps, st.mover_at,
                  st.mover_dir, st.mover_wait, st.draw_key, states, next_states,
                  episode_return):  # fmt: skip
            if not t.is_contiguous():
                raise FusedUnavailable("the fused tick needs contiguous tensors")
            views.append(t.numpy())
        return (
            self.world.tables, self.g, self.rw, self._q, self._acc, self.table.num_actions,
            self.alpha, self.gamma, np.float32(epsilon), *draws, self._u, self._r, *views,
            *self._outputs, self._target, self.update_index, self.update_before,
            self._done_flag, self._done_envs, *episodes, at, *resets,
        )  # fmt: skip

    def tick(
        self,
        epsilon: float,
        rng: MTState,
        states: torch.Tensor,
        next_states: torch.Tensor,
        episode_return: torch.Tensor,
        episodes: tuple[np.ndarray, ...] | None = None,
        at: int = 0,
    ) -> tuple[int, int]:
        """One tick; `(how many envs finished, first env with a non-finite Q or -1)`. The
        ended episodes go into `episodes` (return, steps, outcome and env arrays with room for
        `num_envs` more) from position `at` on; None: into `self.episodes` from 0 (`finished`).

        Draws the tick's epsilon-greedy numbers from `rng` as `QTable.epsilon_greedy` does (B
        uniforms then B actions, whatever each env then does), in the kernel
        (`world/draws.py`); `next_states` receives every env's next state (after the
        reset, for finished envs); `episode_return` is updated in place and zeroed for the
        finished envs.
        """
        if episodes is None:
            episodes, at = self.episodes, 0
        args = self._args(
            epsilon, rng.arrays, states, next_states, episode_return, episodes, at,
            self._phases.args(),
        )  # fmt: skip
        use_threads(self.world.num_envs)
        n_done, bad = _train_tick(*args)
        return n_done, int(bad)


__all__ = ["FusedTick", "FusedUnavailable", "act_env", "next_state", "reward_env"]
