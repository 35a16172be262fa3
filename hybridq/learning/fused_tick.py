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
`QTable.update` does. `reset_finished` then puts the finished envs at their start.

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
    mover_ahead,
    pack_code,
    phase_draws,
    reset_finished,
    sense_code,
    step_env,
)
from hybridq.world.kernels import (
    DirectCalls,
    FusedUnavailable,
    KernelChoice,
    jit,
    numba,
    prange,
    serial_and_parallel,
)
from hybridq.world.outcomes import COLLISION, SUCCESS
from hybridq.world.tables import COLLIDED, DONE, OUTCOME, TERMINATED


@jit
def _mover_beside(w, b, target, along, frame_width):
    """A mover of env b stands on frame cell `target` or next to it (agents.py: `check`)."""
    tr, tc = target // frame_width, target % frame_width
    for m in range(along.shape[1]):
        base = w.mover_base[b, m]
        if base >= 0:
            c = base + along[b, m] * w.mover_stride[b, m]
            if abs(c // frame_width - tr) + abs(c % frame_width - tc) <= 1:
                return True
    return False


@jit
def _threatened(w, g, b, target, along):
    """Frame cell `target` of env b is a lane cell with a mover on it or next to it."""
    return w.lanes[w.frame_offset[b] + target] != 0 and _mover_beside(
        w, b, target, along, w.frame_width
    )


@jit
def _shield(w, g, A, b, a, c, h, along):
    """agents.py `_hold_blind_moves`: a blind move into a threatened lane cell, or a move into
    a wall, becomes the first of (hold, 0, 1, ...) whose cell is free and not threatened; else
    it stays."""
    ha = h * A + a
    into_wall = w.kind[w.frame_offset[b] + c + w.move_offset[ha]] == 1
    if not into_wall and (
        g.blind_move[ha] == 0 or not _threatened(w, g, b, c + w.move_offset[ha], along)
    ):
        return a
    for k in range(-1, A):
        cand = g.hold_action[ha] if k < 0 else k
        target = c + w.move_offset[h * A + cand]
        if w.kind[w.frame_offset[b] + target] != 1 and not _threatened(w, g, b, target, along):
            return cand
    return a


def _train_tick(
    w, g, rw, q, acc, num_actions, alpha, gamma, epsilon, u, r,
    cell, heading, sensors, prev, steps, along, direction,
    states, next_states, episode_return,
    actions, reward, outcome, episode_steps, target, update_index,
    done_flag, done_envs, done_return,
):  # fmt: skip
    """One training tick of every env; returns (finished envs, first env with a non-finite
    written Q-value or -1). Finished envs are left for `reset_finished`."""
    B = cell.shape[0]
    A = num_actions
    guided_agent = g.guide_key.shape[0] > 0
    # Envs are independent until the update (which reads nothing they write): prange.
    for b in prange(B):
        # -- act (agents.py): epsilon-greedy on the pre-update table, or the guidance
        s = states[b]
        code = pack_code(sensors, b)
        key = (w.frame_offset[b] + cell[b]) * 4 + heading[b]
        guided = False
        a = -1
        if guided_agent:
            a = g.guide_lut[g.guide_key[key] + g.guide_mul * code]
            guided = a >= 0
        if not guided:
            if u[b] < epsilon:
                a = r[b]
            else:  # argmax: the first maximum
                row = s * A
                a, best = 0, q[row]
                for k in range(1, A):
                    if q[row + k] > best:
                        a, best = k, q[row + k]
        if g.blind_move.shape[0] > 0:  # agents.py `check`: the shield on blind lane entries
            a = _shield(w, g, A, b, a, cell[b], heading[b], along)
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
        col = STEP_COL
        if collided or out == COLLISION:
            col = COLLISION_COL
        if out == SUCCESS:
            col = GOAL_COL
        if guided and g.reward_guided and rw.guided_column:
            col = GUIDED_COL
        rew = rw.table[w.scenario[b] * rw.columns + col]
        if rw.potential.shape[0] > 0 and not (collided or out == COLLISION):
            # rewards.Rewards: + d(s) - gamma * d(s'), float32, in that order
            off = w.frame_offset[b]
            rew = rew + (rw.potential[off + cell[b]] - rw.gamma * rw.potential[off + new_c])
        s2 = g.state_table[(w.frame_offset[b] + new_c) * 4 + new_h]
        s2 += g.sensor_mul * scode + g.prev_mul * code
        if g.ahead_mul != 0:
            s2 += g.ahead_mul * mover_ahead(w, b, new_c, new_h, along, direction)
        boot = q[s2 * A]
        for k in range(1, A):
            boot = max(boot, q[s2 * A + k])
        if terminated:  # no bootstrap (qtable.py: masked to 0, then + reward)
            target[b] = rew
        elif gamma != 1:
            target[b] = boot * gamma + rew
        else:  # 1 * boot == boot: QTable.update skips the multiply too
            target[b] = boot + rew
        update_index[b] = s * A + a if learn else -1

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
            done_return[n_done] = episode_return[b]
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
        self.world, self.agent, self.table = world, agent, table
        self.alpha, self.gamma = float(alpha), float(gamma)
        self.w = world.tables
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
        # flat Q index each env updates (-1: none); a caller may swap in its own [B] int64 array
        self.update_index = np.zeros(B, dtype=np.int64)
        self._done_flag = np.zeros(B, dtype=np.bool_)
        self._done_envs = np.zeros(B, dtype=np.int64)
        self._done_return = np.zeros(B, dtype=np.float32)
        self._numpy_cache: dict[int, tuple[torch.Tensor, np.ndarray]] = {}
        self._no_ahead = np.zeros(0, dtype=np.int64)  # the tick keeps no observations
        self._u = torch.empty(B, dtype=torch.float32)  # this tick's epsilon-greedy draws
        self._r = torch.empty(B, dtype=torch.int64)
        self._alpha, self._gamma = self.np_dtype(alpha), self.np_dtype(gamma)
        self._choice = KernelChoice()
        self._call = DirectCalls()
        self._warm_up()

    def _warm_up(self) -> None:
        """Compile (or load from Numba's cache) the kernels for this run's argument types now,
        so the compile time does not land in the first training tick (and in `train_seconds`)."""
        tick_args = self._tick_args(0.0, self._r, self._r, self._u)
        kernels = [(_TRAIN_TICK[False], tick_args), (_TRAIN_TICK[True], tick_args)]  # either
        kernels.append((reset_finished, self._reset_args(0, phase_draws(self.world, 0), self._r)))
        for kernel, args in kernels:
            kernel.compile(tuple(numba.typeof(a) for a in args))

    def _numpy(self, t: torch.Tensor) -> np.ndarray:
        """`t.numpy()`, cached per tensor (the loop passes the same few tensors every tick: the
        world state, the state and return buffers, the outputs)."""
        hit = self._numpy_cache.get(id(t))
        if hit is None or hit[0] is not t:
            if not t.is_contiguous():
                raise FusedUnavailable("the fused tick needs contiguous tensors")
            if len(self._numpy_cache) > 32:  # tensors replaced over time: start afresh
                self._numpy_cache.clear()
            hit = self._numpy_cache[id(t)] = (t, t.numpy())
        return hit[1]

    def _state_views(self) -> tuple:
        """numpy views of the world state (cell, heading, sensors, prev, steps, movers)."""
        st, n = self.world.state, self._numpy
        return (
            n(st.cell), n(st.heading), n(st.sensors), n(st.prev_sensors), n(st.steps),
            n(st.mover_along), n(st.mover_dir),
        )  # fmt: skip

    def _tick_args(self, epsilon, states, next_states, episode_return) -> tuple:
        n, table = self._numpy, self.table
        return (
            self.w, self.g, self.rw, n(table.storage), self._acc_view(), table.num_actions,
            self._alpha, self._gamma, np.float32(epsilon), n(self._u), n(self._r),
            *self._state_views(), n(states), n(next_states), n(episode_return),
            n(self.actions), n(self.reward), n(self.outcome), n(self.episode_steps),
            self._target, self.update_index, self._done_flag, self._done_envs,
            self._done_return,
        )  # fmt: skip

    def _reset_args(self, n_done, draws, next_states) -> tuple:
        return (
            self.w, n_done, self._done_envs, *draws, *self._state_views(),
            self.g.state_table, self.g.sensor_mul, self._numpy(next_states),
            self.g.ahead_mul, self._no_ahead,
        )  # fmt: skip

    def tick(
        self,
        epsilon: float,
        generator: torch.Generator,
        states: torch.Tensor,
        next_states: torch.Tensor,
        episode_return: torch.Tensor,
    ) -> tuple[np.ndarray, np.ndarray, int]:
        """One tick; `(finished envs, their returns, first env with a non-finite Q or -1)`.

        Draws the tick's epsilon-greedy numbers from `generator` as `QTable.epsilon_greedy`
        does (`rand(B)` then `randint(A, (B,))`, whatever each env then does); `next_states`
        receives every env's next state (after the reset, for finished envs); `episode_return`
        is updated in place and zeroed for the finished envs.
        """
        world, B = self.world, self.world.num_envs
        torch.rand(B, generator=generator, out=self._u)
        torch.randint(0, self.table.num_actions, (B,), generator=generator, out=self._r)
        kernel = _TRAIN_TICK[self._choice.pick(B)]
        args = self._tick_args(epsilon, states, next_states, episode_return)
        t0 = time.perf_counter()
        n_done, bad = self._call(kernel, args)
        self._choice.record(time.perf_counter() - t0)
        if n_done:
            draws = phase_draws(world, n_done)
            self._call(reset_finished, self._reset_args(n_done, draws, next_states))
        # written in place behind torch's back: bump the version counters (torch's protocol),
        # so caches keyed on them (the torch step's, observations' codes) see the change
        st = world.state
        increment_version(
            (st.cell, st.heading, st.sensors, st.prev_sensors, st.mover_along, st.mover_dir)
        )
        return self._done_envs[:n_done], self._done_return[:n_done], int(bad)

    def _acc_view(self) -> np.ndarray:
        """The Q-table's update accumulator as interleaved (sum, count) pairs."""
        acc = self.table.scratch()
        if self.__dict__.get("_acc_of") is not acc:
            self._acc_of, self._acc = acc, torch.view_as_real(acc).reshape(-1).numpy()
        return self._acc


__all__ = ["FusedTick", "FusedUnavailable"]
