"""`backend=fused` (the default): the training tick and `World.step` as compiled loops (Numba).

The torch tick (`world.py` + `agents.py` + `rewards.py` + `qtable.py`) costs about 135 tensor
calls whatever B, and at B <= 1024 their fixed dispatch cost is most of the tick. Here the same
tick runs as compiled loops over the envs, on the same memory (numpy views of the world's state
tensors and of the Q-table storage) and with the tables those modules baked:

- `FusedTick` (the training tick, `TrainLoop.tick`): `_train_tick` does, per env, the agent's
  action (epsilon-greedy on the pre-update table, or the baked guidance), the world step of
  SPEC 2 (`_step_env`, `_sense`), the reward, the Q target and the next state; then the batched
  Q update with duplicate `(s, a)` targets averaged, in env order, as `QTable.update` does.
  `_reset_finished` then puts the finished envs at their start, with the mover phases drawn by
  torch from the world's generator (same draws, same order as `World.step`).
- `WorldStep` (`World.step` of a world built with `backend="fused"`, e.g. for evaluation):
  `_world_step` and `_reset_finished`, writing new tensors as the torch step does.

Same semantics, same random stream, same float32 rounding order: `tests/test_fused.py` asserts
that world states, Q-tables and episode records are bit-identical to the torch tick. Random
numbers stay torch draws (`torch.rand(B)` and `torch.randint(A, (B,))` per tick), so a run's
numbers do not depend on the backend. Each kernel is compiled twice: serial, and with its
per-env loop as a `prange` (each env writes only its own entries, so the results do not depend
on the thread count). `KernelChoice` runs, tick by tick, the variant that measures fastest: the
serial kernel, the parallel one on one thread (for the training tick numba's separate loop-body
function measured 2x faster here), or, with `num_threads` > 1 and B >= `PARALLEL_MIN_ENVS`, the
parallel one on all threads, left when another process holds a core.
"""

from __future__ import annotations

import math
import threading
import time
import types
from typing import NamedTuple

import numpy as np
import torch

from hybridq.learning.agents import Agent, HybridAgent, RegionsAgent
from hybridq.learning.qtable import QTable
from hybridq.learning.rewards import COLLISION_COL, GOAL_COL, GUIDED_COL, STEP_COL, Rewards
from hybridq.world.batched import Observation, StepResult, World
from hybridq.world.outcomes import COLLISION, SUCCESS

try:  # numba is a dependency; without it `backend=torch` still works
    import numba
except ImportError:  # pragma: no cover - exercised only where numba is missing
    numba = None


class FusedUnavailable(RuntimeError):
    """The fused tick cannot run this setup (numba missing, or a custom encoder/agent)."""


def _jit(fn):
    return numba.njit(cache=True, nogil=True)(fn) if numba is not None else fn


def _serial_and_parallel(fn) -> dict[bool, object]:
    """`{False: serial, True: parallel}` compilations of `fn`, whose `prange` loops run on
    `numba.get_num_threads()` threads in the parallel one. The parallel copy gets its own name:
    numba's cache files are keyed by function name and signature, not by compile flags."""
    if numba is None:
        return {False: fn, True: fn}
    twin = types.FunctionType(fn.__code__, fn.__globals__, fn.__name__ + "_parallel")
    twin.__qualname__ = twin.__name__
    return {
        False: numba.njit(cache=True, nogil=True)(fn),
        True: numba.njit(cache=True, nogil=True, parallel=True)(twin),
    }


prange = numba.prange if numba is not None else range


# Below this many envs the parallel kernels were slower than the serial ones on this 2-core
# machine (thread wake-ups cost more than the split saves; break-even measured at 768-1024).
PARALLEL_MIN_ENVS = 1024


# True: each tick runs the fastest measured of the kernel variants (`KernelChoice`); False: the
# parallel kernel whenever more than one thread is allowed, else the serial one (tests).
MEASURED_CHOICE = True


def _max_threads(num_envs: int) -> int:
    """Threads a tick may use: torch's count (`num_threads`) for batches of at least
    `PARALLEL_MIN_ENVS` envs, else 1."""
    n = torch.get_num_threads()
    if n <= 1 or num_envs < PARALLEL_MIN_ENVS or numba is None:
        return 1
    return min(n, numba.config.NUMBA_NUM_THREADS)


_numba_threads: dict[int, int] = {}  # calling thread -> the numba thread count set for it


def _set_numba_threads(n: int) -> None:
    """`numba.set_num_threads(n)` (per calling thread), skipped when already set (~1 us)."""
    me = threading.get_ident()
    if _numba_threads.get(me) != n:
        # numba's first call starts its OpenMP layer, which sets the OpenMP thread count that
        # torch shares (the same libgomp) to NUMBA_NUM_THREADS: keep torch's `num_threads`
        torch_threads = torch.get_num_threads()
        numba.set_num_threads(n)
        if torch.get_num_threads() != torch_threads:
            torch.set_num_threads(torch_threads)
        _numba_threads[me] = n


def _parallel_threads(num_envs: int) -> bool:
    """More than one thread allowed for this batch (the numba thread count then follows)."""
    n = _max_threads(num_envs)
    if n > 1:
        _set_numba_threads(n)
    return n > 1


class KernelChoice:
    """Which compiled variant runs a tick, by measured time: the results are the same for all
    (each env writes only its own entries), so the choice is a matter of speed only.

    Variants `(parallel, threads)`: the serial kernel; the parallel (`prange`) kernel on one
    thread, which numba compiles into a separate loop-body function (measured here 2x faster
    than the serial kernel for the training tick, the same for `World.step`); and, with more
    threads allowed, the parallel kernel on all of them, which pays off at large B on free cores
    and costs up to 20x when another process holds a core (a parallel tick waits for a thread
    the scheduler does not run). The serial kernel runs first; each other variant is tried for
    `PROBE` ticks, and the fastest (by median) runs on. A variant's next try comes `period`
    ticks later: the period doubles each time it loses, and is long enough to keep the tries
    near 1 % of the time (up to `MAX_PERIOD`). When the running variant gets 1.5x slower than
    its best (another process took a core), the variants that measured less than twice its new
    time are tried at once.
    """

    PROBE = 3
    FIRST_PERIOD = 8
    MAX_PERIOD = 8192

    def __init__(self, *, one_thread_parallel: bool = True) -> None:
        """`one_thread_parallel`: the parallel kernel on one thread is a variant (not for
        `World.step`, where it measured the same as the serial one)."""
        self.one_thread_parallel = one_thread_parallel
        self.variants: list[tuple[bool, int]] = [(False, 1)]
        self.best = (False, 1)
        self.best_times: list[float] = []  # the best variant's last seconds per tick
        self.best_ref = math.inf  # its lowest median of 5 ticks since it won
        self.period: dict[tuple[bool, int], int] = {}
        self.next_probe: dict[tuple[bool, int], int] = {}
        self.last: dict[tuple[bool, int], float] = {}  # each variant's last median
        self.probe: tuple[bool, int] | None = None  # the variant being tried
        self.probe_times: list[float] = []
        self.current = self.best
        self.ticks = 0
        self._threads = 0

    def _set_variants(self, threads: int) -> None:
        self._threads = threads
        variants = [(False, 1)] + ([(True, 1)] if self.one_thread_parallel else [])
        self.variants = variants + ([(True, threads)] if threads > 1 else [])
        for k, v in enumerate(self.variants):
            if v not in self.period:
                self.period[v] = self.FIRST_PERIOD
                self.next_probe[v] = self.ticks + self.FIRST_PERIOD * k
        if self.best not in self.variants:  # the thread count changed
            self.best, self.best_times, self.best_ref = (False, 1), [], math.inf
        if self.probe not in self.variants:
            self.probe, self.probe_times = None, []

    def pick(self, num_envs: int) -> bool:
        """This tick's kernel, True: the parallel one (numba's thread count is set for it)."""
        threads = _max_threads(num_envs)
        if not MEASURED_CHOICE:
            if threads > 1:
                _set_numba_threads(threads)
            return threads > 1
        if threads != self._threads:
            self._set_variants(threads)
        if self.probe is None:
            for v in self.variants:
                if v != self.best and self.ticks >= self.next_probe[v]:
                    self.probe = v
                    break
        self.current = self.best if self.probe is None else self.probe
        parallel, n = self.current
        if parallel:
            _set_numba_threads(n)
        return parallel

    def record(self, seconds: float) -> None:
        """The seconds the picked kernel took."""
        if not MEASURED_CHOICE:
            return
        self.ticks += 1
        if self.current == self.best:
            self.best_times = [*self.best_times[-15:], seconds]
            if len(self.best_times) >= 5:
                now = _median(self.best_times[-5:])
                if now > 1.5 * self.best_ref:  # got slower: try the ones that may win now
                    for v in self.variants:
                        if v != self.best and self.last.get(v, 0.0) < 2 * now:
                            self.next_probe[v] = min(self.next_probe[v], self.ticks)
                    self.best_ref, self.best_times = now, self.best_times[-5:]
                self.best_ref = min(self.best_ref, now)
            return
        self.probe_times.append(seconds)
        if len(self.probe_times) < self.PROBE:
            return
        v, self.probe = self.probe, None
        other = self.last[v] = _median(self.probe_times)
        mine = _median(self.best_times) if self.best_times else math.inf
        if other < 0.95 * mine:
            winner, loser, ratio = v, self.best, mine / other
            self.last[self.best] = mine
            self.best, self.best_times, self.best_ref = v, self.probe_times, other
        else:
            winner, loser, ratio = self.best, v, other / max(mine, 1e-12)
        self.period[winner] = self.FIRST_PERIOD
        # the loser's next try: later each time it loses, and late enough to cost ~1 %
        cost = min(ratio, 1e3) * self.PROBE * 100
        self.period[loser] = int(min(max(2 * self.period[loser], cost), self.MAX_PERIOD))
        self.next_probe[loser] = self.ticks + self.period[loser]
        self.probe_times = []


class _Calls:
    """Calls of compiled kernels without numba's per-call dispatch (resolving the types of
    some 50 arguments: ~4 us of an 8 us B=1 kernel call): after a first call through the
    dispatcher, the compiled entry point for those argument types is called directly. The
    owner passes arguments of the same types on every call (its own arrays, the world's int64
    state, the table's dtype), so the entry point stays the right one; the dispatcher is kept
    where numba has none at hand."""

    def __init__(self) -> None:
        self._entry: dict[int, object] = {}

    def __call__(self, kernel, args: tuple):
        entry = self._entry.get(id(kernel))
        if entry is not None:
            return entry(*args)
        out = kernel(*args)
        sig = tuple(numba.typeof(a) for a in args)
        compiled = kernel.overloads.get(sig)
        self._entry[id(kernel)] = getattr(compiled, "entry_point", None) or kernel
        return out


def _median(xs: list[float]) -> float:
    return sorted(xs)[len(xs) // 2]


class WorldTables(NamedTuple):
    """Per-env and per-cell tables of a `World` (numpy views, built once)."""

    kind: np.ndarray  # int64 [S * F]: 0 free, 1 blocked, 2 goal
    new_heading: np.ndarray  # int64 [4 * A]: per (heading, action)
    move_offset: np.ndarray  # int64 [4 * A]: frame offset of the move (0: none)
    status_lut: np.ndarray  # int64 [5, 12]: collided, terminated, truncated, done, outcome
    static_mask: np.ndarray  # int64 [S * F * 4]: 9-bit ray hits of the static map per key
    mask_code: np.ndarray  # int64 [512]: hit mask -> sensor code
    ray_bits: np.ndarray  # int64 [4, 2 * reach + 1]: hit bits of a cell at offset d - reach
    frame_offset: np.ndarray  # int64 [B]
    max_steps: np.ndarray  # int64 [B]
    start_cell: np.ndarray  # int64 [B]
    start_heading: np.ndarray  # int64 [B]
    mover_base: np.ndarray  # int64 [B, M]: frame cell at along = 0 (-1: padding mover)
    mover_stride: np.ndarray  # int64 [B, M]
    mover_lo: np.ndarray  # int64 [B, M]
    mover_hi: np.ndarray  # int64 [B, M]
    mover_start: np.ndarray  # int64 [B, M]: fixed-phase start
    mover_start_dir: np.ndarray  # int64 [B, M]
    ahead_offset: np.ndarray  # int64 [4]: frame offset of the cell ahead, per heading
    frame_width: int
    predict_ahead: bool  # observations carry mover_ahead (World.predict_ahead)


class AgentTables(NamedTuple):
    """The agent's guidance and the encoder's state table, per key (frame cell, heading)."""

    state_table: np.ndarray  # int64 [S * F * 4]: cell and heading features, weighted
    sensor_mul: int  # state multiplier of the sensor code
    prev_mul: int  # ... and of the previous tick's sensor code
    ahead_mul: int  # ... and of the mover_ahead prediction (0: not in the state)
    guide_key: np.ndarray  # int64 [S * F * 4] (empty: no guidance, plain q)
    guide_mul: int  # guide index = guide_key[key] + guide_mul * sensor code
    guide_lut: np.ndarray  # int64: guided action, -1 for the table
    blind_move: np.ndarray  # int64 [4 * A]: the move enters an unsensed cell (empty: no check)
    hold_action: np.ndarray  # int64 [4 * A]: the action instead, while a mover is beside it
    lanes: np.ndarray  # int64 [S * F]: mover lane (patrol) cells
    frame_width: int
    learn_guided: bool  # guided ticks update the table
    reward_guided: bool  # guided ticks earn the `guided` reward column
    rewards: np.ndarray  # float32 [S * 4]: reward table, flat
    potential: np.ndarray  # float32 [S * F]: shaping potential per frame cell (empty: none)
    shaping_gamma: np.float32  # discount of the shaping term
    scenario: np.ndarray  # int64 [B]


@_jit
def _pack(s, b):
    return s[b, 0] * 16 + s[b, 1] * 4 + s[b, 2]


@_jit
def _sense(w, b, cell, heading, along):
    """Sensor code at (cell, heading) of env b: the static hits OR the movers' cells."""
    mask = w.static_mask[(w.frame_offset[b] + cell) * 4 + heading]
    reach = w.ray_bits.shape[1] // 2
    for m in range(along.shape[1]):
        base = w.mover_base[b, m]
        if base < 0:
            continue
        d = base + along[b, m] * w.mover_stride[b, m] - cell  # the mover's offset from the robot
        if -reach <= d <= reach:
            mask |= w.ray_bits[heading, d + reach]
    return w.mask_code[mask]


@_jit
def _mover_rule(lo, hi, a, d):
    """SPEC 2's mover rule: (next position, direction) of a mover at `a` moving `d` in its
    patrol lo..hi: step; leaving the patrol, reverse and step; a one-cell patrol stays."""
    if not lo <= a + d <= hi:
        d = -d
    return (a + d if lo <= a + d <= hi else a), d


@_jit
def _mover_ahead(w, b, cell, heading, along, direction):
    """World.mover_ahead for env b at (cell, heading): 1 moving forward collides this tick,
    2 a mover on or next to the cell ahead that stays clear, 0 none."""
    x = cell + w.ahead_offset[heading]
    W = w.frame_width
    xr, xc = x // W, x % W
    out = 0
    for m in range(along.shape[1]):
        base = w.mover_base[b, m]
        if base < 0:
            continue
        a = along[b, m]
        nxt, _ = _mover_rule(w.mover_lo[b, m], w.mover_hi[b, m], a, direction[b, m])
        stride = w.mover_stride[b, m]
        now_c, next_c = base + a * stride, base + nxt * stride
        if next_c == x or (now_c == x and next_c == cell):
            return 1
        if now_c != cell and abs(now_c // W - xr) + abs(now_c % W - xc) <= 1:
            out = 2
    return out


@_jit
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


@_jit
def _threatened(w, g, b, target, along):
    """Frame cell `target` of env b is a lane cell with a mover on it or next to it."""
    return g.lanes[w.frame_offset[b] + target] != 0 and _mover_beside(
        w, b, target, along, g.frame_width
    )


@_jit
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


@_jit
def _step_env(w, A, b, a, c, h, steps, along, direction):
    """SPEC 2 for env b taking action a at (cell c, heading h): the movers of row b advance
    in place; returns (new cell, new heading, episode steps, status), where status = cell
    kind + 3 * mover hit + 6 * time up indexes `status_lut`. (Sensing stays a separate call:
    folded in here, this function was no longer inlined and the tick ran 3x slower.)"""
    ha = h * A + a
    new_h = w.new_heading[ha]
    cand = c + w.move_offset[ha]
    n_steps = steps + 1
    status = w.kind[w.frame_offset[b] + cand]
    if n_steps >= w.max_steps[b]:
        status += 6
    hit = False
    for m in range(along.shape[1]):
        old = along[b, m]
        new, d = _mover_rule(w.mover_lo[b, m], w.mover_hi[b, m], old, direction[b, m])
        along[b, m], direction[b, m] = new, d
        base = w.mover_base[b, m]
        if base >= 0:
            stride = w.mover_stride[b, m]
            old_cell, new_cell = base + old * stride, base + new * stride
            # takes the candidate cell, or swaps cells with the robot
            if new_cell == cand or (old_cell == cand and new_cell == c):
                hit = True
    if hit:
        status += 3
    new_c = c if w.status_lut[0, status] != 0 else cand  # a collision leaves it on its cell
    return new_c, new_h, n_steps, status


def _train_tick(
    w, g, q, acc, num_actions, alpha, gamma, epsilon, u, r,
    cell, heading, sensors, prev, steps, along, direction,
    states, next_states, episode_return,
    actions, reward, outcome, episode_steps, target, update_index,
    done_flag, done_envs, done_return,
):  # fmt: skip
    """One training tick of every env; returns (finished envs, first env with a non-finite
    written Q-value or -1). Finished envs are left for `_reset_finished`."""
    B = cell.shape[0]
    A = num_actions
    guided_agent = g.guide_key.shape[0] > 0
    # Envs are independent until the update (which reads nothing they write): prange.
    for b in prange(B):
        # -- act (agents.py): epsilon-greedy on the pre-update table, or the guidance
        s = states[b]
        code = _pack(sensors, b)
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

        # -- step (world.py, SPEC 2)
        new_c, new_h, n_steps, status = _step_env(
            w, A, b, a, cell[b], heading[b], steps[b], along, direction
        )
        scode = _sense(w, b, new_c, new_h, along)
        collided = w.status_lut[0, status] != 0
        terminated = w.status_lut[1, status] != 0
        done = w.status_lut[3, status] != 0
        out = w.status_lut[4, status]

        # -- reward (rewards.py) and Q target (qtable.py), against the pre-update table
        col = STEP_COL
        if collided or out == COLLISION:
            col = COLLISION_COL
        if out == SUCCESS:
            col = GOAL_COL
        if guided and g.reward_guided:
            col = GUIDED_COL
        rew = g.rewards[g.scenario[b] * 4 + col]
        if g.potential.shape[0] > 0 and not (collided or out == COLLISION):
            # rewards.Rewards: + d(s) - gamma * d(s'), float32, in that order
            off = w.frame_offset[b]
            rew = rew + (g.potential[off + cell[b]] - g.shaping_gamma * g.potential[off + new_c])
        s2 = g.state_table[(w.frame_offset[b] + new_c) * 4 + new_h]
        s2 += g.sensor_mul * scode + g.prev_mul * code
        if g.ahead_mul != 0:
            s2 += g.ahead_mul * _mover_ahead(w, b, new_c, new_h, along, direction)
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

        # -- records and the env's new state (resets finish in _reset_finished)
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


@_jit
def _reset_finished(
    w, n_done, done_envs, draw_u, draw_up, random_phase,
    cell, heading, sensors, prev, steps, along, direction,
    state_table, sensor_mul, next_states, ahead_mul, ahead,
):  # fmt: skip
    """Put the finished envs at their start with fresh mover phases (and, given a state
    table, write their next state; given `ahead`, their mover_ahead)."""
    M = along.shape[1]
    for j in range(n_done):
        b = done_envs[j]
        for m in range(M):
            if random_phase:  # as World.step: along = lo + min(int(u * span), span - 1)
                span = w.mover_hi[b, m] - w.mover_lo[b, m] + 1
                t = min(int(draw_u[j, m] * np.float32(span)), span - 1)
                along[b, m] = w.mover_lo[b, m] + t
                direction[b, m] = 1 if draw_up[j, m] >= 0.5 else -1
            else:
                along[b, m], direction[b, m] = w.mover_start[b, m], w.mover_start_dir[b, m]
        c, h = w.start_cell[b], w.start_heading[b]
        cell[b], heading[b], steps[b] = c, h, 0
        scode = _sense(w, b, c, h, along)
        sensors[b, 0], sensors[b, 1], sensors[b, 2] = scode // 16, scode // 4 % 4, scode % 4
        prev[b, 0], prev[b, 1], prev[b, 2] = 0, 0, 0
        if w.predict_ahead:
            pa = _mover_ahead(w, b, c, h, along, direction)
            if ahead.shape[0]:
                ahead[b] = pa
        else:
            pa = 0
        if state_table.shape[0]:
            s0 = state_table[(w.frame_offset[b] + c) * 4 + h] + sensor_mul * scode
            next_states[b] = s0 + ahead_mul * pa


def _world_step(
    w, actions, cell, heading, sensors, steps, along, direction,
    next_cell, next_heading, next_sensors, obs_cell, obs_heading, obs_sensors, obs_prev,
    obs_steps, terminated, truncated, collided, outcome, episode_steps, done_flag, done_envs,
    next_ahead, obs_ahead,
):  # fmt: skip
    """`World.step` without the resets: reads the state, writes new arrays (`along` and
    `direction` are the new mover arrays, holding a copy of the old ones, advanced in place).
    Returns the number of finished envs, or -1 - b for the first env b with a bad action."""
    B = cell.shape[0]
    A = w.new_heading.shape[0] // 4
    for b in range(B):
        if not 0 <= actions[b] < A:
            return -1 - b
    for b in prange(B):
        new_c, new_h, n_steps, status = _step_env(
            w, A, b, actions[b], cell[b], heading[b], steps[b], along, direction
        )
        scode = _sense(w, b, new_c, new_h, along)
        next_cell[b], next_heading[b], episode_steps[b] = new_c, new_h, n_steps
        s0, s1, s2 = scode // 16, scode // 4 % 4, scode % 4
        next_sensors[b, 0], next_sensors[b, 1], next_sensors[b, 2] = s0, s1, s2
        collided[b] = w.status_lut[0, status] != 0
        terminated[b] = w.status_lut[1, status] != 0
        truncated[b] = w.status_lut[2, status] != 0
        outcome[b] = w.status_lut[4, status]
        obs_cell[b], obs_heading[b], obs_steps[b] = new_c, new_h, n_steps
        obs_sensors[b, 0], obs_sensors[b, 1], obs_sensors[b, 2] = s0, s1, s2
        for k in range(3):
            obs_prev[b, k] = sensors[b, k]
        if w.predict_ahead:
            next_ahead[b] = obs_ahead[b] = _mover_ahead(w, b, new_c, new_h, along, direction)
        done_flag[b] = w.status_lut[3, status] != 0
    n_done = 0
    for b in range(B):
        if done_flag[b]:
            done_envs[n_done] = b
            n_done += 1
    return n_done


_TRAIN_TICK = _serial_and_parallel(_train_tick)
_WORLD_STEP = _serial_and_parallel(_world_step)


def _ray_bits(rays: np.ndarray) -> np.ndarray:
    """Per heading, the 9-bit hit mask of a cell at each frame offset from the robot (bit k: ray
    cell k of `World._rays`), so sensing a mover is one lookup instead of nine compares."""
    reach = int(np.abs(rays).max())
    bits = np.zeros((4, 2 * reach + 1), dtype=np.int64)
    for h in range(4):
        for k in range(9):
            bits[h, rays[h, k] + reach] |= 1 << k
    return bits


def world_tables(world: World) -> WorldTables:
    B, M = world.num_envs, world.num_movers
    lut = torch.stack(
        [
            world._lut_collided.long(),
            world._lut_terminated.long(),
            world._lut_truncated.long(),
            world._lut_done.long(),
            world._lut_outcome,
        ]
    )

    def n(t: torch.Tensor) -> np.ndarray:
        return np.ascontiguousarray(t.numpy())

    return WorldTables(
        kind=n(world._kind.long()),
        new_heading=n(world._new_heading.long()),
        move_offset=n(world._move_offset.long()),
        status_lut=n(lut),
        static_mask=n(world._static_mask.long()),
        mask_code=n(world._mask_code.long()),
        ray_bits=_ray_bits(world._rays.numpy()),
        frame_offset=n(world.frame_offset.long()),
        max_steps=n(world.env_max_steps.long()),
        start_cell=n(world._env_start_cell.long()),
        start_heading=n(world._env_start_heading.long()),
        mover_base=n(world.mover_base.long().reshape(B, M)),
        mover_stride=n(world.mover_stride.long().reshape(B, M)),
        mover_lo=n(world.mover_lo.long().reshape(B, M)),
        mover_hi=n(world.mover_hi.long().reshape(B, M)),
        mover_start=n(world._mover_start.long().reshape(B, M)),
        mover_start_dir=n(world._mover_start_dir.long().reshape(B, M)),
        ahead_offset=n(world._heading_offset.long()),
        frame_width=int(world.frame_width),
        predict_ahead=bool(world.predict_ahead),
    )


def agent_tables(agent: Agent, rewards: Rewards) -> AgentTables:
    fast = agent._fast_encoder()
    if fast is None:
        raise FusedUnavailable("the fused tick needs the standard state encoder")
    table, m_sensors, m_prev, m_ahead = fast
    none = torch.zeros(0, dtype=torch.int64)
    blind_move = hold_action = none
    if type(agent) is HybridAgent:
        guide_key, guide_mul, guide_lut = agent._guide_key, agent._guide_mul, agent._guide_lut
        if agent.blind_moves == "check":
            blind_move, hold_action = agent._blind_move, agent._hold_action
        learn_guided, reward_guided = agent.learn_guided, True
    elif type(agent) is RegionsAgent:
        guide_key, guide_mul, guide_lut = agent._region_key, 8, agent._region_lut
        learn_guided, reward_guided = True, False  # Algorithm 2 learns on region ticks too
    elif type(agent) is Agent:
        guide_key = guide_lut = torch.zeros(0, dtype=torch.int64)
        guide_mul, learn_guided, reward_guided = 0, True, False
    else:
        raise FusedUnavailable(f"the fused tick does not know agent {type(agent).__name__}")
    return AgentTables(
        state_table=np.ascontiguousarray(table.long().numpy()),
        sensor_mul=int(m_sensors),
        prev_mul=int(m_prev),
        ahead_mul=int(m_ahead),
        guide_key=np.ascontiguousarray(guide_key.long().numpy()),
        guide_mul=int(guide_mul),
        guide_lut=np.ascontiguousarray(guide_lut.long().numpy()),
        blind_move=np.ascontiguousarray(blind_move.long().numpy()),
        hold_action=np.ascontiguousarray(hold_action.long().numpy()),
        lanes=np.ascontiguousarray(agent.world.mover_lanes.long().numpy()),
        frame_width=int(agent.world.frame_width),
        learn_guided=bool(learn_guided),
        reward_guided=bool(reward_guided) and rewards.guided_column,
        rewards=np.ascontiguousarray(rewards.table.to(torch.float32).reshape(-1).numpy()),
        potential=np.ascontiguousarray(
            np.zeros(0, np.float32) if rewards.potential is None else rewards.potential.numpy()
        ),
        shaping_gamma=np.float32(rewards.gamma),
        scenario=np.ascontiguousarray(agent.world.scenario_of_env.long().numpy()),
    )


def _phase_draws(world: World, n: int) -> tuple[np.ndarray, np.ndarray, bool]:
    """Mover phases for `n` resets: the draws of `World.step`'s auto-reset, in its order."""
    M = world.num_movers
    if M and world.mover_phase == "random":
        u = torch.rand(n, M, generator=world.generator).numpy()
        up = torch.rand(n, M, generator=world.generator).numpy()
        return u, up, True
    none = np.zeros((n, M), dtype=np.float32)
    return none, none, False


class WorldStep:
    """`World.step` as compiled loops (`World(backend="fused")`): the same `StepResult`, with
    new tensors for the new state as the torch step makes (earlier results stay valid)."""

    def __init__(self, world: World) -> None:
        if numba is None:
            raise FusedUnavailable("backend=fused needs numba (pip install numba)")
        self.world = world
        self.w = world_tables(world)
        self._done_flag = np.zeros(world.num_envs, dtype=np.bool_)
        self._done_envs = np.zeros(world.num_envs, dtype=np.int64)
        self._no_states = np.zeros(0, dtype=np.int64)
        self._choice = KernelChoice(one_thread_parallel=False)
        self._call = _Calls()

    def step(self, actions: torch.Tensor) -> StepResult:
        world, st = self.world, self.world.state
        B = world.num_envs
        if actions.dtype != torch.int64 or not actions.is_contiguous():
            actions = actions.to(torch.int64).contiguous()
        if tuple(actions.shape) != (B,):
            raise ValueError(f"actions must have shape ({B},), not {tuple(actions.shape)}")
        # New arrays for the new state (numpy-allocated: cheaper than torch.empty + .numpy())
        e, i64 = np.empty, np.int64
        along, direction = st.mover_along.numpy().copy(), st.mover_dir.numpy().copy()
        next_cell, next_heading, next_sensors = e(B, i64), e(B, i64), e((B, 3), i64)
        cell, heading, sensors, prev = e(B, i64), e(B, i64), e((B, 3), i64), e((B, 3), i64)
        steps, outcome, episode_steps = e(B, i64), e(B, i64), e(B, i64)
        terminated, truncated, collided = e(B, np.bool_), e(B, np.bool_), e(B, np.bool_)
        ahead_n = B if world.predict_ahead else 0
        next_ahead, obs_ahead = np.zeros(ahead_n, i64), np.zeros(ahead_n, i64)
        kernel = _WORLD_STEP[self._choice.pick(B)]
        args = (
            self.w, actions.numpy(), st.cell.numpy(), st.heading.numpy(), st.sensors.numpy(),
            st.steps.numpy(), along, direction, next_cell, next_heading, next_sensors,
            cell, heading, sensors, prev, steps, terminated, truncated, collided, outcome,
            episode_steps, self._done_flag, self._done_envs, next_ahead, obs_ahead,
        )  # fmt: skip
        t0 = time.perf_counter()
        n_done = self._call(kernel, args)
        self._choice.record(time.perf_counter() - t0)
        if n_done < 0:
            b = -1 - n_done
            raise ValueError(
                f"action {int(actions[b])} of env {b} is out of range 0..{world.num_actions - 1}"
            )
        if n_done:
            _reset_finished(
                self.w, n_done, self._done_envs, *_phase_draws(world, n_done),
                cell, heading, sensors, prev, steps, along, direction,
                self._no_states, 0, self._no_states, 0, obs_ahead,
            )  # fmt: skip
        t = torch.from_numpy
        next_obs = Observation(t(next_cell), t(next_heading), t(next_sensors), st.sensors)
        obs = Observation(t(cell), t(heading), t(sensors), t(prev))
        if world.predict_ahead:
            next_obs.mover_ahead, obs.mover_ahead = t(next_ahead), t(obs_ahead)
        st.cell, st.heading, st.sensors, st.prev_sensors = (
            obs.cell, obs.heading, obs.sensors, obs.prev_sensors,
        )  # fmt: skip
        st.steps, st.mover_along, st.mover_dir = t(steps), t(along), t(direction)
        world.forget_cached_codes()  # the torch step's caches describe older tensors
        return StepResult(
            obs, next_obs, t(terminated), t(truncated), t(outcome), t(collided), t(episode_steps)
        )


class FusedTick:
    """The fused training tick of one world + agent + table, on their own memory.

    `tick` reads and writes `world.state` in place (its tensors keep their identity), and the
    Q-table storage in place. Outputs of the last tick are the `[B]` tensors `actions`,
    `reward`, `outcome`, `episode_steps`.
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
        self.w = world_tables(world)
        self.g = agent_tables(agent, rewards)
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
        self._call = _Calls()
        self._warm_up()

    def _warm_up(self) -> None:
        """Compile (or load from Numba's cache) the kernels for this run's argument types now,
        so the compile time does not land in the first training tick (and in `train_seconds`)."""
        tick_args = self._tick_args(0.0, self._r, self._r, self._u)
        kernels = [(_TRAIN_TICK[False], tick_args), (_TRAIN_TICK[True], tick_args)]  # either
        kernels.append((_reset_finished, self._reset_args(0, _phase_draws(self.world, 0), self._r)))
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
            self.w, self.g, n(table._storage), self._acc_view(), table.num_actions,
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
            draws = _phase_draws(world, n_done)
            self._call(_reset_finished, self._reset_args(n_done, draws, next_states))
        world.forget_cached_codes()  # written in place: the torch step must not trust them
        return self._done_envs[:n_done], self._done_return[:n_done], int(bad)

    def _acc_view(self) -> np.ndarray:
        """The Q-table's update accumulator as interleaved (sum, count) pairs."""
        acc = self.table._scratch()
        if self.__dict__.get("_acc_of") is not acc:
            self._acc_of, self._acc = acc, torch.view_as_real(acc).reshape(-1).numpy()
        return self._acc


__all__ = [
    "AgentTables",
    "FusedTick",
    "FusedUnavailable",
    "WorldStep",
    "WorldTables",
    "world_tables",
]
