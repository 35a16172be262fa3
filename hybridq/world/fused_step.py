"""`World.step` as compiled loops (Numba), for `World(backend="fused")` (the default).

The torch step (`world/batched.py`) costs about 45 tensor calls whatever B, and at B <= 1024
their fixed dispatch cost is most of the tick. Here the same tick runs as compiled loops over the
envs, reading the world's `WorldTables` (`world/tables.py`) and numpy views of its state:

- the rules of SPEC 2, one implementation each for this backend: `sense_code` (sensing),
  `mover_rule` (the mover rule), `step_env` (one env's tick), `reset_finished` (auto-reset, with
  the mover phases drawn from the world's torch generator, `PhaseDraws`: same numbers, same
  order as the torch step) and `mover_ahead` (the one-tick prediction);
- `WorldStep`: `World.step` of a fused world: new buffers each step, as the torch step makes
  new tensors, their fields handed out deferred (`state.deferred`, `state.BufferFields`: cut
  from the buffers and made tensors when first read).

The training tick (`learning/fused_tick.py`) calls the same functions. Same semantics, same
random stream: `tests/test_fused.py` asserts that results are bit-identical to the torch step.
This module imports only numpy, numba, torch and the world's lower modules (never
`world/batched.py`: it is the one importing this).
"""

from __future__ import annotations

import time
from typing import TYPE_CHECKING

import numpy as np
import torch

from hybridq.world import kernels
from hybridq.world.kernels import (
    DirectCalls,
    FusedUnavailable,
    KernelChoice,
    int64_array_at,
    jit,
    numba,
    prange,
    serial_and_parallel,
)
from hybridq.world.state import BufferFields, Observation, StepResult, WorldState, deferred
from hybridq.world.tables import (
    COLLIDED,
    DONE,
    OUTCOME,
    TERMINATED,
    TRUNCATED,
    world_tables,
)
from hybridq.world.torch_draws import TorchDraws, check_torch_generator, fill_uniform

if TYPE_CHECKING:
    from hybridq.world.batched import World


@jit
def pack_code(s, b):
    return s[b, 0] * 16 + s[b, 1] * 4 + s[b, 2]


@jit
def sense_code(w, b, cell, heading, along):
    """Sensor code at (cell, heading) of env b: the static hits OR the movers' cells (of the
    movers `mover_near` names for the cell: no other can be in a ray)."""
    mask = w.static_mask[(w.frame_offset[b] + cell) * 4 + heading]
    reach = w.ray_bits.shape[1] // 2
    near, m, M = w.mover_near[w.frame_offset[b] + cell], 0, along.shape[1]
    while near != 0 and m < M:
        base = w.mover_base[b, m]
        if near & 1 and base >= 0:
            d = base + along[b, m] * w.mover_stride[b, m] - cell  # its offset from the robot
            if -reach <= d <= reach:
                mask |= w.ray_bits[heading, d + reach]
        near >>= 1
        m += 1
    return w.mask_code[mask]


@jit
def mover_rule(lo, hi, a, d):
    """SPEC 2's mover rule: (next position, direction) of a mover at `a` moving `d` in its
    patrol lo..hi: step; leaving the patrol, reverse and step; a one-cell patrol stays."""
    if not lo <= a + d <= hi:
        d = -d
    return (a + d if lo <= a + d <= hi else a), d


@jit
def mover_ahead(w, b, cell, heading, along, direction):
    """World.mover_ahead for env b at (cell, heading): 1 moving forward collides this tick,
    2 a mover on or next to the cell ahead that stays clear, 0 none (of the movers
    `mover_near` names for the cell, in order: no other comes that close)."""
    x = cell + w.ahead_offset[heading]
    row, col = w.cell_row, w.cell_col
    xr, xc = row[x], col[x]
    out = 0
    near, m, M = w.mover_near[w.frame_offset[b] + cell], 0, along.shape[1]
    while near != 0 and m < M:
        base = w.mover_base[b, m]
        if near & 1 and base >= 0:
            a = along[b, m]
            nxt, _ = mover_rule(w.mover_lo[b, m], w.mover_hi[b, m], a, direction[b, m])
            stride = w.mover_stride[b, m]
            now_c, next_c = base + a * stride, base + nxt * stride
            if next_c == x or (now_c == x and next_c == cell):
                return 1
            if now_c != cell and abs(row[now_c] - xr) + abs(col[now_c] - xc) <= 1:
                out = 2
        near >>= 1
        m += 1
    return out


@jit
def step_env(w, A, b, a, c, h, steps, along, direction):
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
    near = w.mover_near[w.frame_offset[b] + c]  # the movers that can hit: the others only move
    for m in range(along.shape[1]):
        old = along[b, m]
        new, d = mover_rule(w.mover_lo[b, m], w.mover_hi[b, m], old, direction[b, m])
        along[b, m], direction[b, m] = new, d
        if near & 1 and w.mover_base[b, m] >= 0:
            base, stride = w.mover_base[b, m], w.mover_stride[b, m]
            old_cell, new_cell = base + old * stride, base + new * stride
            # takes the candidate cell, or swaps cells with the robot
            if new_cell == cand or (old_cell == cand and new_cell == c):
                hit = True
        near >>= 1
    if hit:
        status += 3
    new_c = c if w.status_lut[COLLIDED, status] != 0 else cand  # a collision leaves it on its cell
    return new_c, new_h, n_steps, status


@jit
def reset_finished(
    w, n_done, done_envs, words, left, nxt, phases, random_phase,
    cell, heading, sensors, prev, steps, along, direction,
    state_table, sensor_mul, next_states, ahead_mul, ahead,
):  # fmt: skip
    """Put the finished envs at their start with fresh mover phases (and, given a state
    table, write their next state; given `ahead`, their mover_ahead). Random phases are drawn
    first from the world's generator state `words`, `left`, `nxt` (`PhaseDraws`) into
    `phases`: the torch step's `rand(n, M)` twice (phase, then direction), in order."""
    M = along.shape[1]
    if random_phase and n_done:
        fill_uniform(words, left, nxt, phases[: 2 * n_done * M])
    for j in range(n_done):
        b = done_envs[j]
        for m in range(M):
            if random_phase:  # as World.step: along = lo + min(int(u * span), span - 1)
                span = w.mover_hi[b, m] - w.mover_lo[b, m] + 1
                t = min(int(phases[j * M + m] * np.float32(span)), span - 1)
                along[b, m] = w.mover_lo[b, m] + t
                direction[b, m] = 1 if phases[(n_done + j) * M + m] >= 0.5 else -1
            else:
                along[b, m], direction[b, m] = w.mover_start[b, m], w.mover_start_dir[b, m]
        c, h = w.start_cell[b], w.start_heading[b]
        cell[b], heading[b], steps[b] = c, h, 0
        scode = sense_code(w, b, c, h, along)
        sensors[b, 0], sensors[b, 1], sensors[b, 2] = scode // 16, scode // 4 % 4, scode % 4
        prev[b, 0], prev[b, 1], prev[b, 2] = 0, 0, 0
        if w.predict_ahead:
            pa = mover_ahead(w, b, c, h, along, direction)
            if ahead.shape[0]:
                ahead[b] = pa
        else:
            pa = 0
        if state_table.shape[0]:
            s0 = state_table[(w.frame_offset[b] + c) * 4 + h] + sensor_mul * scode
            next_states[b] = s0 + ahead_mul * pa


@jit
def reset_finished_flat(
    tables_buffer, tables_layout, n_done, done_envs, words, left, nxt, phases, random_phase,
    cell, heading, sensors, prev, steps, along, direction,
    state_table, sensor_mul, next_states, ahead_mul, ahead,
):  # fmt: skip
    """`reset_finished` called from Python: the world's tables as `FlatTables`' buffer and
    layout, not the record (whose 22 arrays numba would unbox one by one)."""
    reset_finished(
        world_tables(tables_buffer, tables_layout), n_done, done_envs, words, left, nxt, phases,
        random_phase, cell, heading, sensors, prev, steps, along, direction,
        state_table, sensor_mul, next_states, ahead_mul, ahead,
    )  # fmt: skip


# The int64 buffer a fused `World.step` writes a tick into, `STATE_INTS` ints per env in
# blocks of B: these are the blocks' numbers (sensors and previous sensors take three, env b's
# reading k at 3 * b + k). Its fields (and the state's) are slices of it (`_layouts`); the next
# step reads the state from it. The flags buffer: `FLAG_BLOCKS` blocks of B bools.
IN_CELL, IN_HEADING, IN_STEPS, IN_OUTCOME, IN_SENSORS, IN_PREV, IN_AHEAD = 0, 1, 2, 3, 4, 7, 10
STATE_INTS = 11
IN_TERMINATED, IN_TRUNCATED, IN_COLLIDED, IN_DONE = 0, 1, 2, 3
FLAG_BLOCKS = 4


def _world_step(
    tables_buffer, tables_layout, actions, actions_at, state, movers_before, out, flags, movers,
    done_envs,
):  # fmt: skip
    """`World.step` without the resets: reads the state (`state`, laid out as `out`, and
    `movers_before`), writes the tick into new buffers: `out` (per env: cell, heading, episode
    steps, outcome, 3 sensors, 3 previous sensors, mover_ahead; each a block of B), `flags`
    (terminated, truncated, collided, done) and `movers` (along, then direction: the old ones,
    advanced). Returns the number of finished envs, or -1 - b for the first env b with a bad
    action. The actions: `actions`, or where `actions_at` is not 0 the B int64s at that address
    (a tensor's memory). The world's tables come as `FlatTables`' buffer and layout."""
    w = world_tables(tables_buffer, tables_layout)
    B = flags.shape[0] // FLAG_BLOCKS
    if actions_at != 0:
        actions = int64_array_at(actions_at, B)
    A = w.new_heading.shape[0] // 4
    for b in range(B):
        if not 0 <= actions[b] < A:
            return -1 - b
    M = movers.size // (2 * B) if B else 0
    movers[:] = movers_before
    along, direction = movers[: B * M].reshape((B, M)), movers[B * M :].reshape((B, M))
    # (offsets into the buffers, not slices of them: numba's parallel compile lost the
    # writes into slices of `out`)
    for b in prange(B):
        new_c, new_h, n_steps, status = step_env(
            w,
            A,
            b,
            actions[b],
            state[IN_CELL * B + b],
            state[IN_HEADING * B + b],
            state[IN_STEPS * B + b],
            along,
            direction,
        )
        scode = sense_code(w, b, new_c, new_h, along)
        out[IN_CELL * B + b], out[IN_HEADING * B + b] = new_c, new_h
        out[IN_STEPS * B + b] = n_steps
        out[IN_OUTCOME * B + b] = w.status_lut[OUTCOME, status]
        for k in range(3):
            out[IN_PREV * B + 3 * b + k] = state[IN_SENSORS * B + 3 * b + k]
        at = IN_SENSORS * B + 3 * b
        out[at], out[at + 1], out[at + 2] = scode // 16, scode // 4 % 4, scode % 4
        ahead = mover_ahead(w, b, new_c, new_h, along, direction) if w.predict_ahead else 0
        out[IN_AHEAD * B + b] = ahead
        flags[IN_TERMINATED * B + b] = w.status_lut[TERMINATED, status] != 0
        flags[IN_TRUNCATED * B + b] = w.status_lut[TRUNCATED, status] != 0
        flags[IN_COLLIDED * B + b] = w.status_lut[COLLIDED, status] != 0
        flags[IN_DONE * B + b] = w.status_lut[DONE, status] != 0
    n_done = 0
    for b in range(B):
        if flags[IN_DONE * B + b]:
            done_envs[n_done] = b
            n_done += 1
    return n_done


@jit
def _reset_into(
    tables_buffer, tables_layout, n_done, done_envs, words, left, nxt, phases, random_phase,
    now, movers, no_states,
):  # fmt: skip
    """`reset_finished` of the finished envs, into `now` (a state laid out as `_world_step`'s
    `out`) and `movers`."""
    w = world_tables(tables_buffer, tables_layout)
    B = now.size // STATE_INTS
    M = movers.size // (2 * B)
    along, direction = movers[: B * M].reshape((B, M)), movers[B * M :].reshape((B, M))
    ahead = now[IN_AHEAD * B : (IN_AHEAD + 1) * B] if w.predict_ahead else now[:0]
    reset_finished(
        w, n_done, done_envs, words, left, nxt, phases, random_phase,
        now[IN_CELL * B : (IN_CELL + 1) * B], now[IN_HEADING * B : (IN_HEADING + 1) * B],
        now[IN_SENSORS * B : (IN_SENSORS + 3) * B].reshape((B, 3)),
        now[IN_PREV * B : (IN_PREV + 3) * B].reshape((B, 3)),
        now[IN_STEPS * B : (IN_STEPS + 1) * B], along, direction, no_states, 0, no_states, 0,
        ahead,
    )  # fmt: skip


_WORLD_STEP = serial_and_parallel(_world_step)
# dtype instances: `np.empty(n, np.int64)` converts the type on each call (~0.1-0.3 us here)
_INT64, _BOOL = np.dtype(np.int64), np.dtype(np.bool_)


class PhaseDraws:
    """The arguments `reset_finished` draws the resets' mover phases with: the world
    generator's state (`World.generator_draws`: copied in only if the generator was handed out
    since, set back by `after`) and a scratch buffer; nothing to draw without movers or with
    fixed phases."""

    # a generator state for kernels that draw nothing
    NO_STATE = (np.zeros(624, np.uint64), np.ones(1, np.int32), np.zeros(1, np.uint64))

    def __init__(self, world: World) -> None:
        self.world = world
        self.random = bool(world.num_movers) and world.mover_phase == "random"
        self.phases = np.zeros(2 * world.num_envs * world.num_movers, dtype=np.float32)
        self._draws: TorchDraws | None = None

    def before(self) -> tuple:
        """`words, left, nxt, phases, random_phase` for this tick's resets."""
        if not self.random:
            return (*self.NO_STATE, self.phases, False)
        self._draws = self.world.generator_draws()  # (World.reset draws from it too)
        return (*self._draws.arrays, self.phases, True)

    def after(self) -> None:
        """Set the generator where the torch step's draws would have left it."""
        if self.random:
            self._draws.push()


def _layouts(B: int, M: int, predict_ahead: bool) -> tuple[dict, dict, dict]:
    """`BufferFields` layouts of a step's observations (buffer 0: the ints a tick is written
    into), its state (and buffer 1: the movers) and its `StepResult` (buffer 1: the flags)."""

    def blocks(buffer: int, first: int, count: int = 1) -> tuple:
        return buffer, first * B, (first + count) * B, (B, 3) if count == 3 else None

    obs = {
        "cell": blocks(0, IN_CELL), "heading": blocks(0, IN_HEADING),
        "sensors": blocks(0, IN_SENSORS, 3), "prev_sensors": blocks(0, IN_PREV, 3),
    }  # fmt: skip
    if predict_ahead:
        obs["mover_ahead"] = blocks(0, IN_AHEAD)
    state = {
        **{k: v for k, v in obs.items() if k != "mover_ahead"}, "steps": blocks(0, IN_STEPS),
        "mover_along": (1, 0, B * M, (B, M)), "mover_dir": (1, B * M, 2 * B * M, (B, M)),
    }  # fmt: skip
    result = {
        "terminated": blocks(1, IN_TERMINATED), "truncated": blocks(1, IN_TRUNCATED),
        "collided": blocks(1, IN_COLLIDED), "done": blocks(1, IN_DONE),
        "outcome": blocks(0, IN_OUTCOME), "episode_steps": blocks(0, IN_STEPS),
    }  # fmt: skip
    return obs, state, result


class WorldStep:
    """`World.step` as compiled loops (`World(backend="fused")`): the same `StepResult`, with
    new arrays for the new state (earlier results stay valid), its fields and the state's
    deferred (made tensors when first read). A tick is written into three new buffers (ints,
    flags, movers), its fields slices of them (`BufferFields`), so a step at B=1 makes three
    arrays, not twenty."""

    def __init__(self, world: World) -> None:
        if numba is None:
            raise FusedUnavailable("backend=fused needs numba (pip install numba)")
        check_torch_generator()
        self.world = world
        self._flat = world.flat_tables.kernel_args  # the world's tables, as the kernels take them
        B, M = world.num_envs, world.num_movers
        self._sizes = (STATE_INTS * B, FLAG_BLOCKS * B, 2 * B * M)  # ints, flags, movers
        self._obs_layout, self._state_layout, self._result_layout = _layouts(
            B, M, world.predict_ahead
        )
        self._no_ahead = {} if world.predict_ahead else {"mover_ahead": None}  # None: not deferred
        self._done_envs = np.zeros(B, dtype=np.int64)
        self._no_states = np.zeros(0, dtype=np.int64)
        self._choice = KernelChoice(one_thread_parallel=False)
        self._call = DirectCalls()
        # the state as the last step left it (its fields, its ints and movers), see step
        self._deferred: tuple[BufferFields | None, tuple] = (None, ())
        self._phases = PhaseDraws(world)

    def _state_buffers(self, st: WorldState) -> tuple[np.ndarray, np.ndarray]:
        """The state's ints (laid out as a step writes them) and movers: the buffers the last
        step left, or (a field read or set since, or a reset) packed from its fields."""
        d = st.__dict__
        if len(d) == 1 and d["_arrays"] is self._deferred[0]:  # as this step left it
            return self._deferred[1]
        cell, heading, sensors, steps, along, direction = _state_arrays(st)
        B = self.world.num_envs
        ints = np.empty(self._sizes[0], np.int64)
        for first, values in ((IN_CELL, cell), (IN_HEADING, heading), (IN_STEPS, steps)):
            ints[first * B : (first + 1) * B] = values
        ints[IN_SENSORS * B : (IN_SENSORS + 3) * B] = sensors.reshape(-1)
        movers = np.concatenate([along.reshape(-1), direction.reshape(-1)], dtype=np.int64)
        return ints, movers

    def step(self, actions: torch.Tensor | np.ndarray) -> StepResult:
        world, st = self.world, self.world.state
        B = world.num_envs
        if type(actions) is np.ndarray:
            if actions.dtype != np.int64 or not actions.flags.c_contiguous:
                actions = np.ascontiguousarray(actions, dtype=np.int64)
            acts, at = actions, 0
        else:  # the kernel reads the tensor's memory: `.numpy()` of it costs 1-2 us
            if actions.dtype != torch.int64 or not actions.is_contiguous() or not actions.is_cpu:
                actions = actions.to("cpu", torch.int64).contiguous()
            acts, at = self._no_states, actions.data_ptr()
        if actions.shape != (B,):
            raise ValueError(f"actions must have shape ({B},), not {tuple(actions.shape)}")
        state, movers_before = self._state_buffers(st)
        n_ints, n_flags, n_movers = self._sizes
        out, flags = np.empty(n_ints, _INT64), np.empty(n_flags, _BOOL)
        # (no movers: one empty buffer serves every step)
        movers = np.empty(n_movers, _INT64) if n_movers else movers_before
        args = (
            *self._flat, acts, at, state, movers_before, out, flags, movers, self._done_envs,
        )  # fmt: skip
        if B < kernels.PARALLEL_MIN_ENVS:  # one thread (`max_threads`): one kernel, no choice
            n_done = self._call(_WORLD_STEP[False], args)
        else:
            choice = self._choice
            kernel = _WORLD_STEP[choice.pick(B)]
            if choice.timed:
                t0 = time.perf_counter()
                n_done = self._call(kernel, args)
                choice.record(time.perf_counter() - t0)
            else:  # one variant: nothing to time
                n_done = self._call(kernel, args)
        if n_done < 0:
            b = -1 - n_done
            raise ValueError(
                f"action {int(actions[b])} of env {b} is out of range 0..{world.num_actions - 1}"
            )
        if n_done == 0:  # no reset: the new state is the successor (the same buffer)
            now = out
        else:  # the finished envs at their start, in a copy
            now = out.copy()
            self._call(
                _reset_into,
                (
                    *self._flat, n_done, self._done_envs, *self._phases.before(), now, movers,
                    self._no_states,
                ),
            )  # fmt: skip
            self._phases.after()
        fields = BufferFields((now, movers), self._state_layout)
        st.defer(fields)
        # the next step reads these unless a field was read (made a tensor) or set meanwhile
        self._deferred = fields, (now, movers)
        obs_layout, values = self._obs_layout, self._no_ahead
        return deferred(
            StepResult,
            {
                "obs": deferred(Observation, values, BufferFields((now,), obs_layout)),
                "next_obs": deferred(Observation, values, BufferFields((out,), obs_layout)),
            },
            BufferFields((out, flags), self._result_layout),
        )


_STATE_READ = ("cell", "heading", "sensors", "steps", "mover_along", "mover_dir")


def _state_arrays(st: WorldState) -> tuple[np.ndarray, ...]:
    """numpy views of the state's cell, heading, sensors, steps and movers: the arrays of its
    deferred fields, or its tensors' memory."""
    d = st.__dict__
    arrays = d.get("_arrays") or {}
    return tuple(arrays[n] if n not in d else d[n].numpy() for n in _STATE_READ)


__all__ = [
    "WorldStep",
    "mover_ahead",
    "mover_rule",
    "pack_code",
    "PhaseDraws",
    "reset_finished",
    "sense_code",
    "step_env",
]
