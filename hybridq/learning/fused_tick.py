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
`QTable.update` does. `reset_finished` then puts the finished envs at their start: inside the
kernel when the last tick had finished envs (large B: most ticks do), else in a call of its own
(B=1: most ticks then need no copy of the world generator's state).

Same semantics, same random stream, same float32 rounding order: `tests/test_fused.py` asserts
that world states, Q-tables and episode records are bit-identical to the torch tick. Random
numbers stay torch draws (`torch.rand(B)` and `torch.randint(A, (B,))` per tick), so a run's
numbers do not depend on the backend. The kernel variant of each tick (serial, parallel on one
thread, parallel on all) is the fastest measured (`world/kernels.py: KernelChoice`).
"""

from __future__ import annotations

import time

import numpy as np
import torch
from torch.autograd.graph import increment_version

from hybridq.learning.agents import Agent
from hybridq.learning.qtable import QTable
from hybridq.learning.rewards import COLLISION_COL, GOAL_COL, GUIDED_COL, STEP_COL, Rewards
from hybridq.world.batched import World
from hybridq.world.fused_step import (
    PhaseDraws,
    mover_ahead,
    pack_code,
    reset_finished,
    reset_finished_flat,
    sense_code,
    step_env,
)
from hybridq.world.kernels import (
    DirectCalls,
    FusedUnavailable,
    KernelChoice,
    jit_inline,
    numba,
    prange,
    serial_and_parallel,
)
from hybridq.world.outcomes import COLLISION, SUCCESS
from hybridq.world.tables import COLLIDED, DONE, OUTCOME, TERMINATED, world_tables
from hybridq.world.torch_draws import (
    MAX_RANGE,
    GeneratorDraws,
    TorchDraws,
    check_torch_generator,
    fill_below,
    fill_uniform,
)


@jit_inline
def _mover_beside(w, b, c, target, along):
    """A mover of env b stands on frame cell `target` (a step from cell c) or next to it
    (agents.py: `check`); of the movers `mover_near` names for c: no other comes that close."""
    row, col = w.cell_row, w.cell_col
    tr, tc = row[target], col[target]
    near, m, M = w.mover_near[w.frame_offset[b] + c], 0, along.shape[1]
    while near != 0 and m < M:
        base = w.mover_base[b, m]
        if near & 1 and base >= 0:
            x = base + along[b, m] * w.mover_stride[b, m]
            if abs(row[x] - tr) + abs(col[x] - tc) <= 1:
                return True
        near >>= 1
        m += 1
    return False


@jit_inline
def _threatened(w, g, b, c, target, along):
    """Frame cell `target` (a step from cell c) of env b is a lane cell with a mover on it or
    next to it."""
    return w.lanes[w.frame_offset[b] + target] != 0 and _mover_beside(w, b, c, target, along)


@jit_inline
def _shield(w, g, A, b, a, c, h, along):
    """agents.py `_hold_blind_moves`: a blind move into a threatened lane cell, or a move into
    a wall, becomes the first of (hold, 0, 1, ...) whose cell is free and not threatened; else
    it stays."""
    ha = h * A + a
    into_wall = w.kind[w.frame_offset[b] + c + w.move_offset[ha]] == 1
    if not into_wall and (
        g.blind_move[ha] == 0 or not _threatened(w, g, b, c, c + w.move_offset[ha], along)
    ):
        return a
    for k in range(-1, A):
        cand = g.hold_action[ha] if k < 0 else k
        target = c + w.move_offset[h * A + cand]
        if w.kind[w.frame_offset[b] + target] != 1 and not _threatened(w, g, b, c, target, along):
            return cand
    return a


@jit_inline
def act_env(w, g, q, A, b, s, code, c, h, along, explore, explore_action):
    """agents.py `act` for env b in state s (sensor code `code`) at cell c, heading h: the
    baked guidance where it holds, else the table's first maximum (`explore_action` where
    `explore`, epsilon-greedy's random pick); then the shield. Returns (action, guided)."""
    guided = False
    a = -1
    if g.guide_key.shape[0] > 0:
        a = g.guide_lut[g.guide_key[(w.frame_offset[b] + c) * 4 + h] + g.guide_mul * code]
        guided = a >= 0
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
        a = _shield(w, g, A, b, a, c, h, along)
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
def next_state(w, g, b, new_c, new_h, scode, code, along, direction):
    """The state code env b reaches (encoding.py): pose, sensor code `scode`, previous code."""
    s2 = g.state_table[(w.frame_offset[b] + new_c) * 4 + new_h]
    s2 += g.sensor_mul * scode + g.prev_mul * code
    if g.ahead_mul != 0:
        s2 += g.ahead_mul * mover_ahead(w, b, new_c, new_h, along, direction)
    return s2


def _train_tick(
    tables_buffer, tables_layout, g, rw, q, acc, num_actions, alpha, gamma, epsilon,
    words, left, nxt, u, r,
    cell, heading, sensors, prev, steps, along, direction,
    states, next_states, episode_return,
    actions, reward, outcome, episode_steps, target, update_index, update_before,
    done_flag, done_envs, ep_returns, ep_steps, ep_outcomes, ep_envs, ep_at,
    resets, reset_words, reset_left, reset_nxt, phases, random_phase,
):  # fmt: skip
    """One training tick of every env; returns (how many envs finished, first env with a
    non-finite written Q-value or -1). The finished envs go to the front of `done_envs`, and
    their episodes (return, steps, outcome, env), in env order, into `ep_returns`, `ep_steps`,
    `ep_outcomes`, `ep_envs` from position `ep_at` on. The epsilon-greedy numbers `u`, `r` are
    drawn first from the generator state `words`, `left`, `nxt` (`world/torch_draws.py`), as
    `QTable.epsilon_greedy`'s `rand(B)` then `randint(A, (B,))`. `resets`: the finished envs
    are reset here too (`reset_finished`, its phases drawn from the world generator's state
    `reset_words`, ...), else left for the caller's `reset_finished`. The world's tables come
    as `FlatTables`' buffer and layout."""
    w = world_tables(tables_buffer, tables_layout)
    B = cell.shape[0]
    A = num_actions
    fill_uniform(words, left, nxt, u)
    fill_below(words, left, nxt, A, r)
    # Envs are independent until the update (which reads nothing they write): prange.
    for b in prange(B):
        # -- act (agents.py): epsilon-greedy on the pre-update table, or the guidance
        s = states[b]
        code = pack_code(sensors, b)
        a, guided = act_env(
            w, g, q, A, b, s, code, cell[b], heading[b], along, u[b] < epsilon, r[b]
        )
        learn = g.learn_guided or not guided

        # -- step (world/fused_step.py, SPEC 2)
        new_c, new_h, n_steps, status = step_env(
            w, A, b, a, cell[b], heading[b], steps[b], along, direction
        )
        scode = sense_code(w, b, new_c, new_h, along)
        collided = w.status_lut[COLLIDED, status] != 0
        terminated = w.status_lut[TERMINATED, status] != 0
        done = w.status_lut[DONE, status] != 0
        out = w.status_lut[OUTCOME, status]

        # -- reward (rewards.py) and Q target (qtable.py), against the pre-update table
        rew = reward_env(w, g, rw, b, guided, collided, out, cell[b], new_c)
        s2 = next_state(w, g, b, new_c, new_h, scode, code, along, direction)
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
    if resets and n_done:  # here, not in a call of its own: that call cost ~11 us a tick
        reset_finished(
            w, n_done, done_envs, reset_words, reset_left, reset_nxt, phases, random_phase,
            cell, heading, sensors, prev, steps, along, direction,
            g.state_table, g.sensor_mul, next_states, g.ahead_mul, done_envs[:0],
        )  # fmt: skip
    return n_done, bad


_TRAIN_TICK = serial_and_parallel(_train_tick)


class FusedTick:
    """The fused training tick of one world + agent + table, on their own memory.

    `tick` reads and writes `world.state` in place (its tensors keep their identity, their
    version counters are bumped), and the Q-table storage in place. Outputs of the last tick
    are the `[B]` tensors `actions`, `reward`, `outcome`, `episode_steps`.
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
        if table.num_actions > MAX_RANGE:  # the kernel's draws are torch's up to that
            raise FusedUnavailable(f"the fused tick draws for at most {MAX_RANGE} actions")
        check_torch_generator()
        self.world, self.agent, self.table = world, agent, table
        self.alpha, self.gamma = float(alpha), float(gamma)
        self._flat = world.flat_tables.kernel_args  # the world's tables, as the kernels take them
        g = agent.kernel_tables()
        if g is None:
            raise FusedUnavailable(
                f"the fused tick does not know agent {type(agent).__name__} with encoder "
                f"{type(agent.encoder).__name__}"
            )
        self.g, self.rw = g, rewards.kernel_tables()
        B = world.num_envs
        dtype = table.dtype
        self.np_dtype = np.float32 if dtype == torch.float32 else np.float64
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
        self._args_cache: dict[tuple, tuple] = {}
        self._no_ahead = np.zeros(0, dtype=np.int64)  # the tick keeps no observations
        # this tick's epsilon-greedy draws, made by the kernel from the loop's generator
        self._u_np, self._r_np = np.empty(B, dtype=np.float32), np.empty(B, dtype=np.int64)
        self._phases = PhaseDraws(world)  # the resets' mover phases, from the world's generator
        self._no_resets = (False, *PhaseDraws.NO_STATE, self._phases.phases, False)
        self._resets_last = False  # whether the last tick had envs to reset
        self.resets_in_kernel = False  # whether the last tick's kernel was to reset them too
        self._outputs = tuple(
            t.numpy() for t in (self.actions, self.reward, self.outcome, self.episode_steps)
        )
        self._alpha, self._gamma = self.np_dtype(alpha), self.np_dtype(gamma)
        self._epsilon, self._epsilon32 = None, np.float32(0)
        self._done = (self._done_flag, self._done_envs)
        self._choice = KernelChoice()
        self._call = DirectCalls()
        self._warm_up()

    def finished(self, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The `n` episodes that ended on the last `tick` into `episodes` (its own arrays), in
        env order: their returns (float64), steps, outcomes and envs (int64). Views of the
        kernel's buffers, valid until the next tick: the kernel wrote them, so no gather or
        copy here (those cost ~10 us a tick with ended episodes, the caches cold after it)."""
        returns, steps, outcomes, envs = self.episodes
        return returns[:n], steps[:n], outcomes[:n], envs[:n]

    def _warm_up(self) -> None:
        """Compile (or load from Numba's cache) the kernels for this run's argument types now,
        so the compile time does not land in the first training tick (and in `train_seconds`)."""
        B = self.world.num_envs
        ints, floats = torch.empty(B, dtype=torch.int64), torch.empty(B, dtype=torch.float32)
        head, middle, reset = self._views(ints, ints, floats)
        words = TorchDraws(torch.Generator()).arrays
        draws = self._phases.before()
        tick_args = self._tick_args(
            head, middle, np.float32(0), words, self.episodes, 0, (True, *draws)
        )
        kernels = [(_TRAIN_TICK[False], tick_args), (_TRAIN_TICK[True], tick_args)]  # either
        kernels.append((reset_finished_flat, (*self._flat, 0, self._done_envs, *draws, *reset)))
        for kernel, args in kernels:
            kernel.compile(tuple(numba.typeof(a) for a in args))

    def _numpy(self, t: torch.Tensor) -> np.ndarray:
        if not t.is_contiguous():
            raise FusedUnavailable("the fused tick needs contiguous tensors")
        return t.numpy()

    def _views(self, states, next_states, episode_return) -> tuple[tuple, tuple, tuple]:
        """The kernels' arguments but for the per-tick ones: the tick's `head` and `middle`
        around epsilon (`update_index`, `update_before` and the done outputs follow), and the
        reset's state part. Cached on the identity of the tensors behind them: the loop passes
        the same few every tick (the world state, the two state buffers it swaps, the returns),
        and building ~30 numpy views cost 3 us a tick, most of a B=1 kernel call."""
        st, table = self.world.state, self.table
        tensors = (
            st.cell, st.heading, st.sensors, st.prev_sensors, st.steps, st.mover_along,
            st.mover_dir, states, next_states, episode_return, table.storage, table.scratch(),
        )  # fmt: skip
        key = tuple(map(id, tensors))
        hit = self._args_cache.get(key)
        if hit is not None:
            return hit[1]
        if len(self._args_cache) > 8:  # tensors replaced over time (a restore): start afresh
            self._args_cache.clear()
        n = self._numpy
        state = tuple(n(t) for t in tensors[:7])
        head = (*self._flat, self.g, self.rw, n(table.storage), self._acc_view(), table.num_actions,
                self._alpha, self._gamma)  # fmt: skip
        middle = (
            self._u_np, self._r_np, *state, n(states), n(next_states), n(episode_return),
            *self._outputs, self._target,
        )  # fmt: skip
        reset = (
            *state, self.g.state_table, self.g.sensor_mul, n(next_states), self.g.ahead_mul,
            self._no_ahead,
        )  # fmt: skip
        views = head, middle, reset
        self._args_cache[key] = (tensors, views)  # the tensors kept alive: their ids stay theirs
        return views

    def _tick_args(
        self, head: tuple, middle: tuple, epsilon32: np.float32, words: tuple, episodes: tuple,
        at: int, resets: tuple,
    ) -> tuple:  # fmt: skip
        return (
            *head, epsilon32, *words, *middle, self.update_index, self.update_before, *self._done,
            *episodes, at, *resets,
        )  # fmt: skip

    def tick(
        self,
        epsilon: float,
        generator: GeneratorDraws,
        states: torch.Tensor,
        next_states: torch.Tensor,
        episode_return: torch.Tensor,
        episodes: tuple[np.ndarray, ...] | None = None,
        at: int = 0,
    ) -> tuple[int, int]:
        """One tick; `(how many envs finished, first env with a non-finite Q or -1)`. The
        ended episodes go into `episodes` (return, steps, outcome and env arrays with room for
        `num_envs` more) from position `at` on; None: into `self.episodes` from 0 (`finished`).

        Draws the tick's epsilon-greedy numbers from `generator` as `QTable.epsilon_greedy`
        does (`rand(B)` then `randint(A, (B,))`, whatever each env then does), in the kernel
        (`world/torch_draws.py`; its state copied in only if the generator was handed out
        since the last tick); `next_states` receives every env's next state (after the reset,
        for finished envs); `episode_return` is updated in place and zeroed for the finished
        envs.
        """
        world, B = self.world, self.world.num_envs
        draws = generator.draws()
        kernel = _TRAIN_TICK[self._choice.pick(B)]
        head, middle, reset = self._views(states, next_states, episode_return)
        if epsilon != self._epsilon:
            self._epsilon, self._epsilon32 = epsilon, np.float32(epsilon)
        if episodes is None:
            episodes, at = self.episodes, 0
        # The kernel resets the finished envs itself when the last tick had some (then most
        # ticks do: large B); else they cost a call of their own, and most ticks (B=1) no
        # pull and push of the world generator. Either way the same draws, in the same order.
        fold = self.resets_in_kernel = self._resets_last
        resets = (True, *self._phases.before()) if fold else self._no_resets
        args = self._tick_args(head, middle, self._epsilon32, draws.arrays, episodes, at, resets)
        t0 = time.perf_counter()
        n_done, bad = self._call(kernel, args)
        self._choice.record(time.perf_counter() - t0)
        draws.push()  # where torch's rand(B) and randint(A, (B,)) would have left it
        if fold:
            self._phases.after()
        elif n_done:
            draws = self._phases.before()
            self._call(reset_finished_flat, (*self._flat, n_done, self._done_envs, *draws, *reset))
            self._phases.after()
        self._resets_last = n_done > 0
        # written in place behind torch's back: bump the version counters (torch's protocol),
        # so caches keyed on them (the torch step's, observations' codes) see the change
        st = world.state
        increment_version(
            (st.cell, st.heading, st.sensors, st.prev_sensors, st.mover_along, st.mover_dir)
        )
        return n_done, int(bad)

    def _acc_view(self) -> np.ndarray:
        """The Q-table's update accumulator as interleaved (sum, count) pairs."""
        acc = self.table.scratch()
        if self.__dict__.get("_acc_of") is not acc:
            self._acc_of, self._acc = acc, torch.view_as_real(acc).reshape(-1).numpy()
        return self._acc


__all__ = ["FusedTick", "FusedUnavailable", "act_env", "next_state", "reward_env"]
