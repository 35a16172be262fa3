"""`World.step` as compiled loops (Numba), for `World(backend="fused")` (the default).

The torch step (`world/batched.py`) costs about 45 tensor calls whatever B, and at B <= 1024
their fixed dispatch cost is most of the tick. Here the same tick runs as compiled loops over the
envs, reading the world's `WorldTables` (`world/tables.py`) and numpy views of its state:

- the rules of SPEC 2, one implementation each for this backend: `sense_code` (sensing),
  `step_env` (one env's tick), `reset_finished` (auto-reset, with the mover phases drawn from
  the world's MT19937 state, `PhaseDraws`: same numbers, same order as the torch step) and
  `mover_ahead` (the one-tick prediction); the movers' own rules live in `world/movers.py`
  (the torch step calls them too);
- `WorldStep`: `World.step` of a fused world, writing each tick into new tensors, as the torch
  step makes new tensors.

The training tick (`learning/fused_tick.py`) calls the same functions. Same semantics, same
random stream: `tests/test_fused.py` asserts that results are bit-identical to the torch step.
This module imports only numpy, numba, torch and the world's lower modules (never
`world/batched.py`: it is the one importing this).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import torch

from hybridq.world.draws import MT_N, fill_uniform, next_key
from hybridq.world.kernels import (
    FusedUnavailable,
    jit,
    jit_inline,
    jit_parallel,
    numba,
    prange,
    use_threads,
)
from hybridq.world.movers import (
    mover_cell,
    mover_next_cells,
    mover_reset,
    mover_start,
    mover_step,
)
from hybridq.world.state import Observation, StepResult, WorldState
from hybridq.world.tables import COLLIDED, DONE, OUTCOME, TERMINATED, TRUNCATED

if TYPE_CHECKING:
    from hybridq.world.batched import World


@jit
def pack_code(s, b):
    return s[b, 0] * 16 + s[b, 1] * 4 + s[b, 2]


@jit
def sense_code(w, b, cell, heading, at):
    """Sensor code at (cell, heading) of env b with movers at `at`: the static hits OR the
    movers' cells (of the movers `mover_near` names for the cell: no other can be in a ray)."""
    mask = w.static_mask[(w.frame_offset[b] + cell) * 4 + heading]
    reach = w.ray_bits.shape[1] // 2
    near, m, M = w.mover_near[w.frame_offset[b] + cell], 0, at.shape[1]
    while near != 0 and m < M:
        if near & 1:
            x = mover_cell(w, b, m, at[b, m])
            d = x - cell  # its offset from the robot
            if x >= 0 and -reach <= d <= reach:
                mask |= w.ray_bits[heading, d + reach]
        near >>= 1
        m += 1
    return w.mask_code[mask]


@jit_inline
def mover_ahead(w, b, cell, heading, at, direction, wait):
    """World.mover_ahead for env b at (cell, heading): 1 moving forward collides this tick
    (a mover certain to take the cell ahead, or to swap with the robot), 3 it may (a mover
    whose draw could take it there), 2 a mover on or next to the cell ahead that stays
    clear, 0 none (of the movers `mover_near` names for the cell, in order: no other comes
    that close). Inlined, as `step_env`."""
    x = cell + w.ahead_offset[heading]
    row, col = w.cell_row, w.cell_col
    xr, xc = row[x], col[x]
    out, may = 0, False
    near, m, M = w.mover_near[w.frame_offset[b] + cell], 0, at.shape[1]
    while near != 0 and m < M:
        if near & 1:
            now_c = mover_cell(w, b, m, at[b, m])
            if now_c >= 0:
                n, certain, nxt = mover_next_cells(w, b, m, at[b, m], direction[b, m], wait[b, m])
                meets = False  # (an OR over the cells, then one branch: fewer instructions)
                for k in range(n):
                    meets |= nxt[k] == x or (now_c == x and nxt[k] == cell)
                if meets:
                    if certain:
                        return 1
                    may = True
                if now_c != cell and abs(row[now_c] - xr) + abs(col[now_c] - xc) <= 1:
                    out = 2
        near >>= 1
        m += 1
    return 3 if may else out


@jit
def mover_may_meet(w, b, cell, target, at, direction, wait):
    """A mover of env b may take frame cell `target` (a step from the robot's `cell`, or the
    cell itself) this tick, or swap with the robot from it: the cells each may occupy next
    (`mover_next_cells`), of the movers `mover_near` names for the cell."""
    near, m, M = w.mover_near[w.frame_offset[b] + cell], 0, at.shape[1]
    while near != 0 and m < M:
        if near & 1:
            now_c = mover_cell(w, b, m, at[b, m])
            if now_c >= 0:
                n, _, nxt = mover_next_cells(w, b, m, at[b, m], direction[b, m], wait[b, m])
                for k in range(n):
                    if nxt[k] == target or (now_c == target and nxt[k] == cell):
                        return True
        near >>= 1
        m += 1
    return False


@jit
def movers_may_meet(w, envs, cell, target, at, direction, wait, out):
    """`mover_may_meet` of envs `envs` (robot cells `cell`, targets `target`, `[n]`) into
    `out` `[n]` (the torch shield's)."""
    for j in range(envs.shape[0]):
        out[j] = mover_may_meet(w, envs[j], cell[j], target[j], at, direction, wait)


@jit
def movers_ahead(w, cell, heading, at, direction, wait, out):
    """`mover_ahead` of every env into `out` `[B]` (World.mover_ahead of the torch step)."""
    for b in range(cell.shape[0]):
        out[b] = mover_ahead(w, b, cell[b], heading[b], at, direction, wait)


@jit_inline
def step_env(w, A, b, a, c, h, steps, at, direction, wait, key):
    """SPEC 2 for env b taking action a at (cell c, heading h) at tick `steps` of the episode
    of draw key `key`: the movers of row b advance in place (`world/movers.py`); returns
    (new cell, new heading, episode steps, status), where status = cell kind + 3 * mover hit
    + 6 * time up indexes `status_lut`. Inlined into the kernels by numba: with the mover
    kinds it grew past what LLVM inlines, and the call (the tables record passed by value)
    cost the training tick most of its time (docs/performance.md)."""
    ha = h * A + a
    new_h = w.new_heading[ha]
    cand = c + w.move_offset[ha]
    n_steps = steps + 1
    status = w.kind[w.frame_offset[b] + cand]
    if n_steps >= w.max_steps[b]:
        status += 6
    hit = False
    near = w.mover_near[w.frame_offset[b] + c]  # the movers that can hit: the others only move
    for m in range(at.shape[1]):
        old = at[b, m]
        new, d, wt = mover_step(w, b, m, old, direction[b, m], wait[b, m], key, steps)
        at[b, m], direction[b, m], wait[b, m] = new, d, wt
        old_cell, new_cell = mover_cell(w, b, m, old), mover_cell(w, b, m, new)
        # takes the candidate cell, or swaps cells with the robot (a padding slot's cell, -1,
        # is no robot's)
        if near & 1 and (new_cell == cand or (old_cell == cand and new_cell == c)):
            hit = True
        near >>= 1
    if hit:
        status += 3
    new_c = c if w.status_lut[COLLIDED, status] != 0 else cand  # a collision leaves it on its cell
    return new_c, new_h, n_steps, status


@jit
def reset_finished(
    w, n_done, done_envs, mt_key, mt_pos, phases, random_phase,
    cell, heading, sensors, prev, steps, at, direction, wait, keys,
    state_table, sensor_mul, next_states, ahead_mul, ahead,
):  # fmt: skip
    """Put the finished envs at their start with their next draw key and fresh mover phases
    (and, given a state table, write their next state; given `ahead`, their mover_ahead).
    Random phases are drawn first from the world's MT19937 state `mt_key`, `mt_pos`
    (`PhaseDraws`) into `phases`: the torch step's two `n * M` uniforms (phase, then
    direction), in order."""
    M = at.shape[1]
    if random_phase and n_done:
        fill_uniform(mt_key, mt_pos, phases[: 2 * n_done * M])
    for j in range(n_done):
        b = done_envs[j]
        if M:  # without movers nothing draws: the keys stay
            keys[b] = next_key(keys[b])
        for m in range(M):
            if random_phase:  # u_along, u_flip: the phase block's, then the direction block's
                a, d, wt = mover_reset(w, b, m, phases[j * M + m], phases[(n_done + j) * M + m])
            else:
                a, d, wt = mover_start(w, b, m)
            at[b, m], direction[b, m], wait[b, m] = a, d, wt
        c, h = w.start_cell[b], w.start_heading[b]
        cell[b], heading[b], steps[b] = c, h, 0
        scode = sense_code(w, b, c, h, at)
        sensors[b, 0], sensors[b, 1], sensors[b, 2] = scode // 16, scode // 4 % 4, scode % 4
        prev[b, 0], prev[b, 1], prev[b, 2] = 0, 0, 0
        if w.predict_ahead:
            pa = mover_ahead(w, b, c, h, at, direction, wait)
            if ahead.shape[0]:
                ahead[b] = pa
        else:
            pa = 0
        if state_table.shape[0]:
            s0 = state_table[(w.frame_offset[b] + c) * 4 + h] + sensor_mul * scode
            next_states[b] = s0 + ahead_mul * pa


@jit_parallel
def _world_step(
    w, actions, cell, heading, steps, sensors, at, direction, wait, keys,
    new_cell, new_heading, new_steps, outcome, new_sensors, ahead,
    terminated, truncated, collided, done, new_at, new_direction, new_wait, done_envs,
):  # fmt: skip
    """`World.step` without the resets: reads the state (`cell` ... `direction`), writes the
    tick into the `new_*` arrays, `outcome`, `ahead` (mover_ahead) and the flags. Returns the
    number of finished envs (their indices at the front of `done_envs`), or -1 - b for the
    first env b with a bad action."""
    B = cell.shape[0]
    A = w.new_heading.shape[0] // 4
    for b in range(B):
        if not 0 <= actions[b] < A:
            return -1 - b
    new_at[:] = at
    new_direction[:] = direction
    new_wait[:] = wait
    for b in prange(B):
        c, h, n_steps, status = step_env(
            w,
            A,
            b,
            actions[b],
            cell[b],
            heading[b],
            steps[b],
            new_at,
            new_direction,
            new_wait,
            keys[b],
        )
        scode = sense_code(w, b, c, h, new_at)
        new_cell[b], new_heading[b], new_steps[b] = c, h, n_steps
        outcome[b] = w.status_lut[OUTCOME, status]
        new_sensors[b, 0], new_sensors[b, 1], new_sensors[b, 2] = (
            scode // 16, scode // 4 % 4, scode % 4,
        )  # fmt: skip
        if w.predict_ahead:
            ahead[b] = mover_ahead(w, b, c, h, new_at, new_direction, new_wait)
        else:
            ahead[b] = 0
        terminated[b] = w.status_lut[TERMINATED, status] != 0
        truncated[b] = w.status_lut[TRUNCATED, status] != 0
        collided[b] = w.status_lut[COLLIDED, status] != 0
        done[b] = w.status_lut[DONE, status] != 0
    n_done = 0
    for b in range(B):
        if done[b]:
            done_envs[n_done] = b
            n_done += 1
    return n_done


class PhaseDraws:
    """The arguments `reset_finished` draws the resets' mover phases with: the world's
    MT19937 state (`World.rng`, drawn in place) and a scratch buffer; nothing to draw without
    movers or with fixed phases."""

    # an MT19937 state for kernels that draw nothing
    NO_STATE = (np.zeros(MT_N, np.uint32), np.full(1, MT_N, np.int64))

    def __init__(self, world: World) -> None:
        self.world = world
        self.random = bool(world.num_movers) and world.mover_phase == "random"
        self.phases = np.zeros(2 * world.num_envs * world.num_movers, dtype=np.float32)

    def args(self) -> tuple:
        """`mt_key, mt_pos, phases, random_phase` for this tick's resets."""
        if not self.random:
            return (*self.NO_STATE, self.phases, False)
        return (*self.world.rng.arrays, self.phases, True)


def _int64(*shape: int) -> torch.Tensor:
    return torch.empty(shape, dtype=torch.int64)


class WorldStep:
    """`World.step` as compiled loops (`World(backend="fused")`): the same `StepResult`, in
    new tensors (earlier results stay valid)."""

    def __init__(self, world: World) -> None:
        if numba is None:
            raise FusedUnavailable("backend=fused needs numba (pip install numba)")
        self.world = world
        self._done_envs = np.zeros(world.num_envs, dtype=np.int64)
        self._no_states = np.zeros(0, dtype=np.int64)
        self._phases = PhaseDraws(world)

    def step(self, actions: torch.Tensor | np.ndarray) -> StepResult:
        world, st = self.world, self.world.state
        B, M = world.num_envs, world.num_movers
        acts = np.ascontiguousarray(
            actions.numpy(force=True) if isinstance(actions, torch.Tensor) else actions,
            dtype=np.int64,
        )
        if acts.shape != (B,):
            raise ValueError(f"actions must have shape ({B},), not {tuple(acts.shape)}")
        cell, heading, steps, outcome, ahead = _int64(B), _int64(B), _int64(B), _int64(B), _int64(B)
        sensors, at, direction, wait = _int64(B, 3), _int64(B, M), _int64(B, M), _int64(B, M)
        flags = torch.empty((4, B), dtype=torch.bool)
        arrays = [t.numpy() for t in (cell, heading, steps, outcome, sensors, ahead, *flags)]
        before = [
            t.contiguous().numpy()
            for t in (
                st.cell, st.heading, st.steps, st.sensors, st.mover_at, st.mover_dir,
                st.mover_wait, st.draw_key,
            )
        ]  # fmt: skip
        use_threads(B)
        n_done = _world_step(
            world.tables, acts, *before, *arrays, at.numpy(), direction.numpy(), wait.numpy(),
            self._done_envs,
        )  # fmt: skip
        if n_done < 0:
            b = -1 - n_done
            raise ValueError(
                f"action {int(acts[b])} of env {b} is out of range 0..{world.num_actions - 1}"
            )
        terminated, truncated, collided, _ = flags
        prev = st.sensors
        mover_ahead = ahead if world.predict_ahead else None
        next_obs = Observation(cell, heading, sensors, prev, mover_ahead)
        next_movers = (at, direction, wait)
        if n_done == 0:  # no reset: the new state is the successor (the same tensors)
            world.state = WorldState(
                cell, heading, sensors, prev, steps, at, direction, wait, st.draw_key
            )
            obs = next_obs
        else:  # the finished envs at their start, in copies
            now = WorldState(
                cell.clone(), heading.clone(), sensors.clone(), prev.clone(), steps.clone(),
                at.clone(), direction.clone(), wait.clone(), st.draw_key.clone(),
            )  # fmt: skip
            now_ahead = ahead.clone() if world.predict_ahead else None
            reset_finished(
                world.tables, n_done, self._done_envs, *self._phases.args(),
                now.cell.numpy(), now.heading.numpy(), now.sensors.numpy(),
                now.prev_sensors.numpy(), now.steps.numpy(), now.mover_at.numpy(),
                now.mover_dir.numpy(), now.mover_wait.numpy(), now.draw_key.numpy(),
                self._no_states, 0, self._no_states, 0,
                self._no_states if now_ahead is None else now_ahead.numpy(),
            )  # fmt: skip
            world.state = now
            obs = Observation(now.cell, now.heading, now.sensors, now.prev_sensors, now_ahead)
        return StepResult(
            obs, next_obs, terminated, truncated, outcome, collided, steps, next_movers
        )


__all__ = [
    "WorldStep",
    "mover_may_meet",
    "movers_may_meet",
    "mover_ahead",
    "movers_ahead",
    "pack_code",
    "PhaseDraws",
    "reset_finished",
    "sense_code",
    "step_env",
]
