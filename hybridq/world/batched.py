"""The batched grid world: `B` envs stepping at once as structure-of-arrays CPU tensors.

Description:
    A robot (cell, heading) crosses a grid of static obstacles and movers (dynamic obstacles
    patrolling straight segments) from its scenario's start to its goal. Each env has a scenario
    index; all scenarios' grids sit in one padded *frame* (`PAD` wall cells around the largest
    grid), so every per-cell table is a flat tensor looked up with one gather.

Action Space (SPEC 4):
    `relative5`: 0 forward, 1 backward (heading kept), 2 turn_left, 3 turn_right (rotate and move
    one cell in the new heading; `turn_moves=False` turns in place), 4 wait.
    `absolute6`: 0 up, 1 down, 2 left, 3 right (move and face that way), 4 turn_left,
    5 turn_right (in place).

Observation (SPEC 3, 5), read after the tick at the new pose against the movers' new cells:
    heading, three proximity readings (forward, forward-left, forward-right; range 3; reading
    4 - d for the first blocked cell at distance d, 0 if none), the previous tick's readings,
    and per-cell features baked once per scenario: position, goal direction (8 sectors),
    progress along the A* path, and the direction field's wanted heading relative to the robot.

Rewards:
    The world reports outcomes only; `rewards.py` turns them into numbers per reward scheme.

Termination (SPEC 2):
    Collision (candidate cell is a wall/obstacle, equals a mover's new cell, or the robot and a
    mover swapped cells) or success (candidate cell is the goal) terminate; `max_steps` truncates.
    Finished envs reset in the same tick; `StepResult.next_obs` keeps the pre-reset observation.

Backends (one implementation of each rule apiece): `fused` (the default) runs `step` as
compiled loops (`world/fused_step.py`); `torch` as tensor ops here: sensing is `_sense_code`
over the static hit masks, auto-reset is `_restart` (also behind `reset`). The movers' rules
have one home for both, `world/movers.py` (compiled): the torch step calls its
`advance_movers` / `reset_movers` on numpy views of the state. Both read the same `WorldTables`
(`world/tables.py`); frame geometry is in `world/frame.py`, the state and result records in
`world/state.py`.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from hybridq.maps.movers import RANDOM_WALK
from hybridq.maps.scenario import Scenario
from hybridq.planning.baselines import bfs_distances
from hybridq.planning.direction_field import DirectionField, direction_field
from hybridq.world.choices import ACTION_SETS, BACKENDS, DEFAULT_BACKEND, MOVER_PHASES
from hybridq.world.draws import MTState, episode_keys
from hybridq.world.frame import (
    PAD,
    SENSOR_CODES,
    action_tables,
    frame_cell,
    frame_table,
    goal_sector,
    lane_mask,
    ray_offsets,
    step_offsets,
)
from hybridq.world.fused_step import WorldStep, movers_ahead
from hybridq.world.kernels import FusedUnavailable
from hybridq.world.movers import advance_movers, locate_movers, reset_movers
from hybridq.world.state import Observation, StepResult, WorldState
from hybridq.world.tables import (
    COLLIDED,
    DONE,
    OUTCOME,
    TERMINATED,
    TRUNCATED,
    WorldTables,
    contiguous_tables,
    mask_codes,
    mover_luts,
    mover_near_masks,
    mover_slots,
    ray_bits,
    static_masks,
    status_table,
)

_log = logging.getLogger(__name__)


def _pack(readings: torch.Tensor) -> torch.Tensor:
    """`[B, 3]` readings -> `[B]` codes `forward * 16 + left * 4 + right` (int64)."""
    r = readings if readings.dtype == torch.int64 else readings.long()
    return torch.add(r[:, 2], r[:, 1], alpha=4).add_(r[:, 0], alpha=16)


def _or_rows_into(out: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
    """`out |= rows[0] | rows[1] | ...` for a contiguous integer `[m, n]` and int64 `out` `[n]`.

    torch has no bitwise-OR reduction; numpy's (on the same memory, no copy) is one call.
    """
    o = out.numpy()
    np.bitwise_or(o, np.bitwise_or.reduce(rows.numpy(), axis=0), out=o)
    return out


class World:
    """Static tables for a batch of envs over one or more scenarios, plus the tick."""

    def __init__(
        self,
        scenarios: Sequence[Scenario],
        num_envs: int,
        *,
        actions: str = "relative5",
        turn_moves: bool = True,
        max_steps: int | None = None,
        collision_ends_episode: bool = True,
        mover_phase: str = "random",
        progress_bins: int = 4,
        free_space: str = "rejoin",
        seed: int = 0,
        scenario_of_env: Sequence[int] | None = None,
        backend: str = DEFAULT_BACKEND,
        predict_ahead: bool = False,
        fields: Sequence[DirectionField] | None = None,
    ) -> None:
        if not scenarios:
            raise ValueError("World needs at least one scenario")
        if mover_phase not in MOVER_PHASES:
            raise ValueError(f"mover_phase must be 'random' or 'fixed', not {mover_phase!r}")
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, not {num_envs}")
        if backend not in BACKENDS:
            raise ValueError(f"backend must be one of {BACKENDS}, not {backend!r}")
        self.backend = backend
        # observations carry `mover_ahead` (the one-tick prediction of the cell ahead)
        self.predict_ahead = bool(predict_ahead)
        self._fused_step: WorldStep | None = None  # built on the first fused step
        self.scenarios = list(scenarios)
        self.num_envs = B = int(num_envs)
        self.actions = actions
        self.action_names = ACTION_SETS.get(actions, ())
        self.num_actions = len(self.action_names)
        self.turn_moves = turn_moves
        self.collision_ends_episode = collision_ends_episode
        self.mover_phase = mover_phase
        self.progress_bins = int(progress_bins)
        self.free_space = free_space
        # the resets' mover phases, drawn in place by the fused kernels too (`seed`, `rng_state`)
        self.rng = MTState(seed)
        self._seeded_keys = episode_keys(seed, B)  # the envs' draw keys before their first reset

        S = len(self.scenarios)
        self.height = max(s.height for s in self.scenarios)
        self.width = max(s.width for s in self.scenarios)
        self.frame_height = Hf = self.height + 2 * PAD
        self.frame_width = Wf = self.width + 2 * PAD
        self.frame_size = Hf * Wf

        if scenario_of_env is None:
            scen = torch.arange(B) % S
        else:
            scen = torch.as_tensor(list(scenario_of_env), dtype=torch.int64)
            if scen.shape != (B,) or scen.min() < 0 or scen.max() >= S:
                raise ValueError(f"scenario_of_env must be {B} indices in 0..{S - 1}")
        self.scenario_of_env = scen

        # Per-cell tables in the frame.
        # (`fields`: the scenarios' direction fields, planned already by another world)
        self.fields = list(fields or [direction_field(s) for s in self.scenarios])
        self.blocked = self.frame([s.blocked for s in self.scenarios], fill=True)
        rows, cols = np.mgrid[0 : self.height, 0 : self.width]
        self.goal_direction = self.frame(
            [goal_sector(s.goal[0] - rows, s.goal[1] - cols) for s in self.scenarios], fill=0
        )
        self.position = self.frame([rows * self.width + cols for _ in self.scenarios], fill=0)
        bins = self.progress_bins
        self.progress = self.frame(
            [np.minimum((f.progress * bins).astype(np.int64), bins - 1) for f in self.fields],
            fill=0,
        )
        self.on_path = self.frame([f.on_path for f in self.fields], fill=False)
        self.wanted_heading = self.frame([f.heading(free_space) for f in self.fields], fill=-1)
        # Cells a mover can occupy (its lane), per scenario: where a move the sensors do not
        # cover (a turn, a step back) may meet a mover.
        self.mover_lanes = self.frame([lane_mask(s) > 0 for s in self.scenarios], fill=False)
        # ... and their axes: bit 0 a horizontal lane, bit 1 a vertical one (the lane_ahead
        # feature: does the cell ahead lie on a lane crossing the heading, or along it?)
        self.lane_axes = self.frame([lane_mask(s) for s in self.scenarios], fill=0)
        # BFS steps to the goal (4-connected: the optimal steps on a static map, SPEC 4), float32
        # for the shaped rewards' potential; 0 on obstacles and cells cut off from the goal.
        self.goal_distance = self.frame(
            [np.maximum(bfs_distances(s.blocked, [s.goal]), 0) for s in self.scenarios], fill=0
        ).to(torch.float32)

        self.start_cell = torch.tensor([self._cell(*s.start) for s in self.scenarios])
        self.goal_cell = torch.tensor([self._cell(*s.goal) for s in self.scenarios])
        self.start_heading = torch.tensor([s.start_heading for s in self.scenarios])
        steps = [max_steps or 4 * s.height * s.width for s in self.scenarios]
        self.max_steps = torch.tensor(steps, dtype=torch.int64)
        self.env_goal = self.goal_cell[scen]

        self.tables = contiguous_tables(self._world_tables())
        t = torch.from_numpy  # the torch step reads the record's memory
        tb = self.tables
        self.frame_offset = t(tb.frame_offset)  # [B] base of each env's scenario in the tables
        self.env_max_steps = t(tb.max_steps)
        # Movers, padded to M slots per scenario; a padding slot sits at frame cell -1.
        self.num_movers = tb.mover_first.shape[1]
        self._mover_first, self._mover_cell_list = t(tb.mover_first), t(tb.mover_cell_list)
        # Readings the static map alone explains, per (frame cell, heading): [S * F * 4, 3].
        c = torch.arange(SENSOR_CODES)
        self._code_readings = torch.stack((c // 16, c // 4 % 4, c % 4), dim=1)
        self._static_code = t(tb.mask_code).index_select(0, t(tb.static_mask))
        self.static_sensors = self._code_readings.index_select(0, self._static_code)
        self.state: WorldState | None = None
        self._torch_step_tables()

    # -- tables (built once) ---------------------------------------------------------------------

    def _world_tables(self) -> WorldTables:
        """The record both backends read (`world/tables.py`)."""
        S, F, Wf = len(self.scenarios), self.frame_size, self.frame_width
        scen = self.scenario_of_env.numpy()
        new_heading, move = action_tables(self.actions, self.turn_moves)
        step = step_offsets(Wf)
        rays = ray_offsets(Wf)
        kind = self.blocked.numpy().astype(np.int64)
        kind[np.arange(S) * F + self.goal_cell.numpy()] = 2
        movers = mover_slots(self.scenarios, Wf)
        start_cell = self.start_cell.numpy()[scen]
        return WorldTables(
            kind=kind,
            new_heading=new_heading.reshape(-1),
            move_offset=step[move].reshape(-1),
            ahead_offset=step[:4].copy(),
            status_lut=status_table(self.collision_ends_episode),
            static_mask=static_masks(self.blocked.numpy(), rays, F),
            mask_code=mask_codes(),
            ray_bits=ray_bits(rays),
            lanes=self.mover_lanes.numpy().astype(np.int64),
            frame_offset=scen * F,
            scenario=scen.copy(),
            max_steps=self.max_steps.numpy()[scen],
            start_cell=start_cell,
            start_heading=self.start_heading.numpy()[scen],
            mover_kind=movers.kind[scen],
            mover_first=movers.first[scen],
            mover_len=movers.length[scen],
            mover_period=movers.period[scen],
            mover_pause=movers.pause[scen],
            mover_start_at=movers.start_at[scen],
            mover_start_dir=movers.start_dir[scen],
            mover_cell_list=movers.cell_list,
            mover_nbr=movers.nbr,
            cell_row=np.arange(F, dtype=np.int64) // Wf,
            cell_col=np.arange(F, dtype=np.int64) % Wf,
            mover_near=mover_near_masks(movers, F, Wf),
            frame_width=int(Wf),
            predict_ahead=self.predict_ahead,
        )

    def _torch_step_tables(self) -> None:
        """The torch step's views of `tables` and the values it derives from them once.

        The step turns most of a tick into a few flat gathers: key = `frame_offset * 4 + cell *
        4 + heading` for the per-(frame cell, heading) tables; `status` = kind + 3 * mover_hit
        + 6 * time_up for the tick's flags (`_lut_*`, one gather each); sensing as 9-bit hit
        masks, the static mask of the pose OR the movers' bits, then mask -> code -> readings;
        the movers' tick is one compiled call (`world/movers.py`) that also writes their
        located cells (`MoverLuts`), so the collision and sensing tests of all movers are one
        gather each.
        """
        t, tb = torch.from_numpy, self.tables
        self._key_base = self.frame_offset * 4
        self._kind = t(tb.kind)
        self._new_heading, self._move_offset = t(tb.new_heading), t(tb.move_offset)
        self._heading_offset = t(tb.ahead_offset)
        lut = t(tb.status_lut)
        self._lut_collided, self._lut_terminated, self._lut_truncated, self._lut_done = (
            lut[k].bool().contiguous() for k in (COLLIDED, TERMINATED, TRUNCATED, DONE)
        )
        self._lut_outcome = lut[OUTCOME].contiguous()
        self._static_mask, self._mask_code = t(tb.static_mask), t(tb.mask_code)
        self._env_start_cell, self._env_start_heading = t(tb.start_cell), t(tb.start_heading)
        self._env_start_key = self._key_base + self._env_start_cell * 4 + self._env_start_heading
        self._env_start_mask = self._static_mask.index_select(0, self._env_start_key)
        self._env_start_code = self._static_code.index_select(0, self._env_start_key)
        if not self.num_movers:
            return
        luts = mover_luts(
            self.frame_size, self.frame_width, ray_offsets(self.frame_width), tb.move_offset
        )
        self._m_clamp, self._m_block, self._m_centre = luts.clamp, luts.block, luts.centre
        self._hit_lut, self._ha_hit_ctx = luts.hit_lut, luts.hit_context
        self._sense_lut, self._sense_ctx = luts.sense_lut, luts.sense_context
        self._env_start_context = self._sense_ctx[self._env_start_heading]

    def _located_buffers(self, n: int) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Fresh located-cell tensors `[M * n]` (int32) for `n` envs: cells, and the blocks
        for large frames."""
        M = self.num_movers
        cx = torch.empty(M * n, dtype=torch.int32)
        return cx, None if self._m_clamp is None else torch.empty(M * n, dtype=torch.int32)

    def _located(self, located: tuple[torch.Tensor, torch.Tensor | None]) -> tuple:
        """The located cells as `[M, n]` views (`_mover_lut_index`'s argument)."""
        M = self.num_movers
        cx, region = located
        return cx.view(M, -1), None if region is None else region.view(M, -1)

    def _located_args(self, located: tuple[torch.Tensor, torch.Tensor | None]) -> tuple:
        """The compiled mover functions' located-cell arguments."""
        cx, region = located
        no_region = np.zeros(0, dtype=np.int32)
        region = no_region if region is None else region.numpy()
        return cx.numpy(), region, self._m_block, self._m_centre

    def _mover_lut_index(
        self,
        located: tuple[torch.Tensor, torch.Tensor | None],
        cell: torch.Tensor,
        context: torch.Tensor,
    ) -> torch.Tensor:
        """`[M, n]` indices `context + region * R + C + (mover cell - cell)` into the mover
        tables; `cell` and `context` are `[n]` (or broadcastable)."""
        cx, region = located
        if region is None:
            return torch.sub(cx, torch.sub(cell, context).to(torch.int32))
        d1 = self._m_clamp
        v = torch.sub(cx, cell.to(torch.int32)).clamp_(-d1, d1)
        return v.add_(region).add_(context.to(torch.int32))

    def _sense_code(self, mask: torch.Tensor, mover_index: torch.Tensor) -> torch.Tensor:
        """Sensor codes `[n]` from fresh static hit masks `[n]` (modified) and the movers'
        sensing-table indices `[M, n]`."""
        bits = self._sense_lut.index_select(0, mover_index.view(-1)).view(mover_index.shape)
        return self._mask_code.index_select(0, _or_rows_into(mask, bits))

    def obs_codes(self, obs: Observation) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(key, sensor code, previous-sensor code) `[B]` of an observation.

        key = `frame_offset * 4 + cell * 4 + heading` indexes per-(frame cell, heading) tables;
        codes are `forward * 16 + left * 4 + right`.
        """
        key = torch.add(self._key_base, obs.cell, alpha=4).add_(obs.heading)
        return key, _pack(obs.sensors), _pack(obs.prev_sensors)

    # -- frame helpers ---------------------------------------------------------------------------

    def _cell(self, row: int, col: int) -> int:
        return frame_cell(row, col, self.frame_width)

    def frame(self, arrays: Sequence[np.ndarray], fill: float | bool | int) -> torch.Tensor:
        """Stack per-scenario `[H_s, W_s]` arrays into one flat `[S * Hf * Wf]` frame table."""
        return torch.as_tensor(frame_table(arrays, self.frame_height, self.frame_width, fill))

    def row_col(self, cell: torch.Tensor | np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        """Grid row and column of frame cells (a tensor's or a numpy array's, as given)."""
        return cell // self.frame_width - PAD, cell % self.frame_width - PAD

    def mover_cells(self, state: WorldState) -> torch.Tensor:
        """Frame cells `[B, M]` of the movers (-1 for padding slots)."""
        return self._mover_cell_list[self._mover_first + state.mover_at]

    # -- the tick --------------------------------------------------------------------------------

    def reset(self) -> Observation:
        """Reset every env (the step's auto-reset, for all of them); returns the first
        observation."""
        B, M = self.num_envs, self.num_movers
        at = torch.zeros(B, M, dtype=torch.int64)
        direction = torch.ones(B, M, dtype=torch.int64)
        wait = torch.zeros(B, M, dtype=torch.int64)
        keys = self._seeded_keys.clone() if self.state is None else self.state.draw_key.clone()
        code = self._restart(torch.arange(B), at, direction, wait, keys)
        self.state = WorldState(
            cell=self._env_start_cell.clone(),
            heading=self._env_start_heading.clone(),
            sensors=self._code_readings.index_select(0, code),
            prev_sensors=torch.zeros(B, 3, dtype=torch.int64),
            steps=torch.zeros(B, dtype=torch.int64),
            mover_at=at,
            mover_dir=direction,
            mover_wait=wait,
            draw_key=keys,
        )
        return self.observation()

    def resense(self) -> None:
        """Recompute `state.sensors` from the state's poses and movers (after writing the state
        by hand, as tests do), with the step's sensing."""
        st = self.state
        key = torch.add(self._key_base, st.cell, alpha=4).add_(st.heading)
        if self.num_movers:
            buffers = self._located_buffers(self.num_envs)
            at = st.mover_at.contiguous().numpy()
            locate_movers(self.tables, at, *self._located_args(buffers))
            located = self._located(buffers)
            mask = self._static_mask.index_select(0, key)
            index = self._mover_lut_index(
                located, st.cell, self._sense_ctx.index_select(0, st.heading)
            )
            code = self._sense_code(mask, index)
        else:
            code = self._static_code.index_select(0, key)
        st.sensors = self._code_readings.index_select(0, code)

    def _restart(
        self,
        envs: torch.Tensor,
        at: torch.Tensor,
        direction: torch.Tensor,
        wait: torch.Tensor,
        keys: torch.Tensor,
    ) -> torch.Tensor:
        """Auto-reset (SPEC 2) of `envs` (increasing indices): their next draw keys into `keys`
        `[B]`, fresh mover states into `at`, `direction`, `wait` (contiguous `[B, M]`, in
        place; `world/movers.py` `reset_movers`); returns the envs' sensor codes at their
        start. Draws `n * M` uniforms twice (phase, then direction) for random phases."""
        n, M = envs.shape[0], self.num_movers
        if not M:  # nothing draws: the keys stay
            return self._env_start_code.index_select(0, envs)
        random_phase = self.mover_phase == "random"
        if random_phase:
            u_along = self.rng.uniform(n * M).view(n, M)
            u_flip = self.rng.uniform(n * M).view(n, M)
        else:
            u_along = u_flip = torch.zeros(0, M)
        buffers = self._located_buffers(n)
        reset_movers(
            self.tables, envs.numpy(), u_along.numpy(), u_flip.numpy(), random_phase,
            at.numpy(), direction.numpy(), wait.numpy(), keys.numpy(),
            *self._located_args(buffers),
        )  # fmt: skip
        cell0 = self._env_start_cell.index_select(0, envs)
        context0 = self._env_start_context.index_select(0, envs)
        mask = self._env_start_mask.index_select(0, envs)
        return self._sense_code(
            mask, self._mover_lut_index(self._located(buffers), cell0, context0)
        )

    def seed(self, seed: int) -> None:
        """Seed the world's random numbers as a fresh `World` of that `seed` has them: the
        resets' mover phases (MT19937 from the seed's low 32 bits, as torch seeds) and the
        envs' draw keys (the next reset takes each env's first episode key)."""
        self.rng.seed(seed)
        self._seeded_keys = episode_keys(seed, self.num_envs)
        if self.state is not None:
            self.state.draw_key = self._seeded_keys.clone()

    @property
    def stochastic(self) -> bool:
        """Some mover pauses or walks: its motion is a draw, not a function of its state."""
        tb = self.tables
        return bool((tb.mover_pause > 0).any() or (tb.mover_kind == RANDOM_WALK).any())

    def rng_state(self) -> dict[str, Any]:
        """The state of the world's random numbers, for a checkpoint (`MTState.state_dict`; the
        draw keys are in the state)."""
        return self.rng.state_dict()

    def load_rng_state(self, state: dict[str, Any]) -> None:
        """Continue the world's random numbers from `rng_state()`'s dict (`ValueError` if it is
        not one)."""
        self.rng.load_state_dict(state)

    @property
    def move_offset(self) -> torch.Tensor:
        """int64 `[4 * A]` per (heading, action): the frame-cell offset of the move (0: none)."""
        return self._move_offset

    def observation(self) -> Observation:
        st = self.state
        ahead = None
        if self.predict_ahead:
            ahead = self.mover_ahead(st.cell, st.heading, st.mover_at, st.mover_dir, st.mover_wait)
        return Observation(st.cell, st.heading, st.sensors, st.prev_sensors, ahead)

    def mover_ahead(
        self,
        cell: torch.Tensor,
        heading: torch.Tensor,
        at: torch.Tensor,
        direction: torch.Tensor,
        wait: torch.Tensor,
    ) -> torch.Tensor:
        """The `mover_ahead` feature `[B]` of poses `(cell, heading)` with movers in state
        `(at, direction, wait)` `[B, M]`: a one-tick prediction for the cell ahead X, from the
        movers on X and on the cells next to it (all four are cells the rays see: X and the
        one beyond on the forward ray, X's sides the first cells of the diagonal rays), each
        taken to the cells its kind may occupy next tick, as a tracker that knows the lanes
        would predict them.

        1: moving forward collides this tick (a mover's next cell is X, or it stands on X and
        steps onto the robot's cell); 2: a mover is on or next to X but X stays clear; 0: none.
        (`world/fused_step.py` `mover_ahead`, compiled, for both backends.)
        """
        out = torch.zeros_like(cell)
        if not self.num_movers:
            return out
        arrays = (t.contiguous().numpy() for t in (cell, heading, at, direction, wait))
        movers_ahead(self.tables, *arrays, out.numpy())
        return out

    def step(self, actions: torch.Tensor | np.ndarray) -> StepResult:
        """Advance every env one tick (SPEC 2) and auto-reset the ones that finished.
        `actions`: int64 `[B]`, a tensor or a numpy array.

        About 40 tensor ops whatever B and M (about 25 more on ticks where envs reset): flat
        gathers from `tables` and `MoverLuts` and elementwise ops on `[B]` / `[B, M]` tensors,
        and the movers' tick as one compiled call (`world/movers.py`).
        With `backend="fused"`, compiled loops over the envs (`world/fused_step.py`) give the
        same result.
        """
        st = self.state
        if st is None:
            raise RuntimeError("call reset() before step()")
        if self.backend == "fused":
            if self._fused_step is None:
                try:
                    self._fused_step = WorldStep(self)
                except FusedUnavailable as exc:  # the same results as tensor ops
                    _log.warning("backend=fused: %s; World.step runs as tensor ops", exc)
                    self.backend = "torch"
            if self._fused_step is not None:
                return self._fused_step.step(actions)
        if isinstance(actions, np.ndarray):
            actions = torch.from_numpy(np.ascontiguousarray(actions, dtype=np.int64))
        B, M = self.num_envs, self.num_movers
        cell, heading = st.cell, st.heading
        ha = torch.add(actions, heading, alpha=self.num_actions)
        new_heading = self._new_heading.index_select(0, ha)
        candidate = self._move_offset.index_select(0, ha).add_(cell)
        steps = st.steps + 1
        status = self._kind.index_select(0, torch.add(candidate, self.frame_offset))
        status.add_(steps >= self.env_max_steps, alpha=6)
        new_at = new_dir = new_wait = st.mover_at  # [B, 0] without movers
        if M:
            # Movers advance: one compiled call (their located cells too). Then one gather
            # answers, per mover, whether the robot's move collides with it (candidate cell
            # taken, or a swap).
            new_at, new_dir, new_wait = (torch.empty(B, M, dtype=torch.int64) for _ in range(3))
            buffers = self._located_buffers(B)
            old = (t.contiguous().numpy() for t in (st.mover_at, st.mover_dir, st.mover_wait))
            advance_movers(
                self.tables, *old, st.draw_key.numpy(), st.steps.numpy(), new_at.numpy(),
                new_dir.numpy(), new_wait.numpy(), *self._located_args(buffers),
            )  # fmt: skip
            located = self._located(buffers)
            index = self._mover_lut_index(located, cell, self._ha_hit_ctx.index_select(0, ha))
            # amax over bools = any
            hit = self._hit_lut.index_select(0, index.view(-1)).view(M, B).amax(0)
            status.add_(hit, alpha=3)
        collided = self._lut_collided.index_select(0, status)
        terminated = self._lut_terminated.index_select(0, status)
        truncated = self._lut_truncated.index_select(0, status)
        outcome = self._lut_outcome.index_select(0, status)
        done = self._lut_done.index_select(0, status)

        # The robot never enters an obstacle: a collision leaves it on its cell. Readings at
        # the new pose against the movers' new cells.
        new_cell = torch.where(collided, cell, candidate)
        key = torch.add(self._key_base, new_cell, alpha=4).add_(new_heading)
        if M:
            context = self._sense_ctx.index_select(0, new_heading)
            mask = self._static_mask.index_select(0, key)
            scode = self._sense_code(mask, self._mover_lut_index(located, new_cell, context))
        else:
            scode = self._static_code.index_select(0, key)
        sensors = self._code_readings.index_select(0, scode)
        prev = st.sensors
        next_ahead = None
        if self.predict_ahead:  # the movers' new states, before any reset
            next_ahead = self.mover_ahead(new_cell, new_heading, new_at, new_dir, new_wait)
        next_obs = Observation(new_cell, new_heading, sensors, prev, next_ahead)
        next_movers = (new_at, new_dir, new_wait)

        envs = done.nonzero().squeeze(1)
        if envs.shape[0]:
            # Auto-reset (SPEC 2) into new tensors, so next_obs keeps the pre-reset values.
            st.mover_at, st.mover_dir, st.mover_wait = (t.clone() for t in next_movers)
            st.draw_key = st.draw_key.clone()
            reset_code = self._restart(envs, st.mover_at, st.mover_dir, st.mover_wait, st.draw_key)
            st.cell = torch.where(done, self._env_start_cell, new_cell)
            st.heading = torch.where(done, self._env_start_heading, new_heading)
            st.sensors = self._code_readings.index_select(0, scode.index_copy(0, envs, reset_code))
            st.prev_sensors = prev.masked_fill(done.unsqueeze(1), 0)  # zeros after a reset
            st.steps = steps.masked_fill(done, 0)
            obs = self.observation()
        else:
            st.cell, st.heading, st.sensors, st.prev_sensors = new_cell, new_heading, sensors, prev
            st.steps = steps
            st.mover_at, st.mover_dir, st.mover_wait = next_movers
            obs = next_obs
        return StepResult(
            obs, next_obs, terminated, truncated, outcome, collided, steps, next_movers
        )

    # -- features --------------------------------------------------------------------------------

    def feature_radices(self) -> dict[str, int]:
        return {
            "position": self.height * self.width,
            "heading": 4,
            "sensors": SENSOR_CODES,
            "prev_sensors": SENSOR_CODES,
            "goal_direction": 8,
            "progress": self.progress_bins,
            "path_heading": 4,
            "lane_ahead": 3,
            "lane_here": 3,
            # 3 "may collide" only where a mover's next cell is a draw (`mover_ahead`)
            "mover_ahead": 4 if self.stochastic else 3,
            "guide_move": 4,  # the agent's (HybridAgent.key_features)
        }

    def features(self, obs: Observation, names: Sequence[str]) -> dict[str, torch.Tensor]:
        """The named integer features of SPEC 5 for each env."""
        return self.features_at(self.frame_offset + obs.cell, obs, names)

    def features_at(
        self, at: torch.Tensor, obs: Observation, names: Sequence[str]
    ) -> dict[str, torch.Tensor]:
        """`features` with the flat frame index `at` (scenario offset + cell) given."""
        out: dict[str, torch.Tensor] = {}
        for name in names:
            if name == "position":
                out[name] = self.position[at]
            elif name == "heading":
                out[name] = obs.heading
            elif name == "sensors":
                s = obs.sensors
                out[name] = s[:, 0] * 16 + s[:, 1] * 4 + s[:, 2]
            elif name == "prev_sensors":
                s = obs.prev_sensors
                out[name] = s[:, 0] * 16 + s[:, 1] * 4 + s[:, 2]
            elif name == "goal_direction":
                out[name] = self.goal_direction[at]
            elif name == "progress":
                out[name] = self.progress[at]
            elif name == "path_heading":
                wanted = self.wanted_heading[at].long()
                out[name] = torch.where(wanted >= 0, (wanted - obs.heading) % 4, 0)
            elif name in ("lane_ahead", "lane_here"):
                if name == "lane_ahead":
                    at_lane = (at + self._heading_offset[obs.heading]).clamp(
                        0, self.lane_axes.numel() - 1
                    )
                else:
                    at_lane = at
                axes = self.lane_axes[at_lane]
                along = torch.where(obs.heading % 2 == 0, axes & 1, axes & 2) > 0  # E/W: h
                out[name] = torch.where(along, 2, torch.where(axes > 0, 1, 0))
            elif name == "mover_ahead":
                if obs.mover_ahead is None:
                    raise ValueError(
                        "the mover_ahead feature needs World(predict_ahead=True): this "
                        "observation has no prediction"
                    )
                out[name] = obs.mover_ahead
            else:
                raise KeyError(f"unknown feature {name!r}")
        return out

    # -- inspection ------------------------------------------------------------------------------

    def snapshot(self, env: int) -> dict:
        """One env's pose and movers in scenario coordinates (for tests, plots, animations)."""
        st = self.state
        r, c = self.row_col(st.cell[env : env + 1])
        movers = self.mover_cells(st)[env]
        scen = self.scenarios[int(self.scenario_of_env[env])]
        mr, mc = self.row_col(movers[: len(scen.movers)])
        return {
            "cell": (int(r), int(c)),
            "heading": int(st.heading[env]),
            "sensors": tuple(int(v) for v in st.sensors[env]),
            "prev_sensors": tuple(int(v) for v in st.prev_sensors[env]),
            "steps": int(st.steps[env]),
            "movers": [(int(a), int(b)) for a, b in zip(mr, mc, strict=True)],
            "mover_dir": [int(d) for d in st.mover_dir[env, : len(scen.movers)]],
        }
