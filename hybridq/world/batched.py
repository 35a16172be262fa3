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
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from hybridq.maps.scenario import HEADING_DELTAS, Scenario
from hybridq.planning import bfs_distances, direction_field
from hybridq.world.choices import ACTION_SETS, BACKENDS, MOVER_PHASES
from hybridq.world.outcomes import COLLISION, RUNNING, SUCCESS, TIMEOUT

PAD = 3  # = sensor range: rays from any in-grid cell stay inside the frame
SENSOR_RANGE = 3

# Goal-direction sectors as the report numbers them, indexed by round(angle / 45deg) mod 8
# with angle measured counter-clockwise from east: east, NE, N, NW, W, SW, S, SE.
_SECTOR_OF_OCTANT = (3, 2, 1, 0, 7, 6, 5, 4)
# Sensor rays relative to heading h: forward = h; forward-left = h and h+1; forward-right = h, h-1.
_RAY_WEIGHTS = (3, 2, 1)  # reading for a hit at distance 1, 2, 3
# Frames up to this many cells use unclamped mover offsets (mover tables: 108 entries per cell);
# larger frames clamp the offsets to the sensor window (two more ops per tick).
_REGION_MAX_FRAME = 1 << 15


def _pack(readings: torch.Tensor) -> torch.Tensor:
    """`[B, 3]` readings -> `[B]` codes `forward * 16 + left * 4 + right` (int64)."""
    r = readings if readings.dtype == torch.int64 else readings.long()
    return torch.add(r[:, 2], r[:, 1], alpha=4).add_(r[:, 0], alpha=16)


def _version(t: torch.Tensor) -> int | None:
    """A tensor's in-place modification counter (None for inference tensors, which have none)."""
    try:
        return t._version
    except RuntimeError:
        return None


def _versions(obs) -> tuple | None:
    try:
        return (
            obs.cell._version,
            obs.heading._version,
            obs.sensors._version,
            obs.prev_sensors._version,
        )
    except RuntimeError:  # inference tensors have no version counter
        return None


def _attach_codes(obs, key: torch.Tensor, code: torch.Tensor, prev: torch.Tensor) -> None:
    """Cache an observation's key and sensor codes on it (checked against its tensors' ids and
    versions before use, so a modified observation is recomputed)."""
    versions = _versions(obs)
    if versions is not None:
        obs._codes = (
            obs.cell,
            obs.heading,
            obs.sensors,
            obs.prev_sensors,
            versions,
            key,
            code,
            prev,
        )


def _or_rows_into(out: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
    """`out |= rows[0] | rows[1] | ...` for a contiguous integer `[m, n]` and int64 `out` `[n]`.

    torch has no bitwise-OR reduction; numpy's (on the same memory, no copy) is one call.
    """
    o = out.numpy()
    np.bitwise_or(o, np.bitwise_or.reduce(rows.numpy(), axis=0), out=o)
    return out


def action_tables(actions: str, turn_moves: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Per (heading, action): the new heading and the heading of the move (-1: no move)."""
    if actions not in ACTION_SETS:
        raise ValueError(f"unknown action set {actions!r} (choose from {sorted(ACTION_SETS)})")
    n = len(ACTION_SETS[actions])
    new_heading = np.zeros((4, n), dtype=np.int64)
    move = np.full((4, n), -1, dtype=np.int64)
    for h in range(4):
        left, right, back = (h + 1) % 4, (h + 3) % 4, (h + 2) % 4
        if actions == "relative5":
            new_heading[h] = (h, h, left, right, h)
            move[h] = (h, back, left if turn_moves else -1, right if turn_moves else -1, -1)
        else:
            new_heading[h] = (1, 3, 2, 0, left, right)
            move[h] = (1, 3, 2, 0, -1, -1)
    return new_heading, move


def _patrol_mask(scenario: Scenario) -> np.ndarray:
    """int64 `[H, W]`: the cells of the scenario's mover patrols, bit 0 for a horizontal
    mover's, bit 1 for a vertical mover's (both for a mover that never moves)."""
    mask = np.zeros(scenario.shape, dtype=np.int64)
    for mv in scenario.movers:
        for r, c in mv.patrol_cells:  # a one-cell patrol blocks both ways: both bits
            mask[r, c] |= 3 if mv.lo == mv.hi else 1 if mv.axis == "h" else 2
    return mask


def goal_sector(d_row: np.ndarray, d_col: np.ndarray) -> np.ndarray:
    """Sector (report numbering) of the vector (d_row, d_col) from the robot to the goal."""
    angle = np.arctan2(-np.asarray(d_row, float), np.asarray(d_col, float))
    octant = np.round(angle / (np.pi / 4)).astype(np.int64) % 8
    return np.asarray(_SECTOR_OF_OCTANT)[octant]


@dataclass
class WorldState:
    """Per-env dynamic state; `World.step` updates it in place."""

    cell: torch.Tensor  # int64 [B] frame index of the robot
    heading: torch.Tensor  # int64 [B]
    sensors: torch.Tensor  # int64 [B, 3] current readings (forward, left, right)
    prev_sensors: torch.Tensor  # int64 [B, 3] readings of the previous tick
    steps: torch.Tensor  # int64 [B] ticks into the episode
    mover_along: torch.Tensor  # int64 [B, M] position along each mover's axis
    mover_dir: torch.Tensor  # int64 [B, M] +1 / -1

    def clone(self) -> WorldState:
        return WorldState(**{k: v.clone() for k, v in self.__dict__.items()})


@dataclass
class Observation:
    """The robot's pose and readings; per-cell features come from `World.features`."""

    cell: torch.Tensor
    heading: torch.Tensor
    sensors: torch.Tensor
    prev_sensors: torch.Tensor
    # int64 [B] `mover_ahead` (World.predict_ahead): 0 no mover on or next to the cell ahead,
    # 1 moving forward collides with one this tick, 2 movers there but forward is clear.
    # None when the world does not predict (no encoder asks for it).
    mover_ahead: torch.Tensor | None = None


@dataclass
class StepResult:
    obs: Observation  # after auto-reset: what the agent acts on next
    next_obs: Observation  # before auto-reset: the tick's true successor (for bootstrapping)
    terminated: torch.Tensor  # bool [B]
    truncated: torch.Tensor  # bool [B]
    outcome: torch.Tensor  # int64 [B]: RUNNING, SUCCESS, COLLISION, TIMEOUT
    collided: torch.Tensor  # bool [B] (also when collisions do not end the episode)
    episode_steps: torch.Tensor  # int64 [B] ticks of the episode including this one

    @property
    def done(self) -> torch.Tensor:
        return self.terminated | self.truncated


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
        backend: str = "torch",
        predict_ahead: bool = False,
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
        self._fused_step = None  # fused.WorldStep, built on the first fused step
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
        self.generator = torch.Generator().manual_seed(int(seed))

        S = len(self.scenarios)
        self.height = max(s.height for s in self.scenarios)
        self.width = max(s.width for s in self.scenarios)
        self.frame_height = Hf = self.height + 2 * PAD
        self.frame_width = Wf = self.width + 2 * PAD
        self.frame_size = F = Hf * Wf

        if scenario_of_env is None:
            scen = torch.arange(B) % S
        else:
            scen = torch.as_tensor(list(scenario_of_env), dtype=torch.int64)
            if scen.shape != (B,) or scen.min() < 0 or scen.max() >= S:
                raise ValueError(f"scenario_of_env must be {B} indices in 0..{S - 1}")
        self.scenario_of_env = scen
        self.frame_offset = scen * F  # [B] base of each env's scenario in flat frame tables

        # Action tables, flattened over (heading, action); moves as frame-index offsets.
        new_heading, move = action_tables(actions, turn_moves)
        step_offset = np.array([dr * Wf + dc for dr, dc in HEADING_DELTAS] + [0])
        self._new_heading = torch.as_tensor(new_heading.reshape(-1))
        self._move_offset = torch.as_tensor(step_offset[move].reshape(-1))
        self._heading_offset = torch.as_tensor(step_offset[:4])  # one cell ahead, per heading

        # Sensor rays: [4 headings, 3 sensors x 3 distances] frame offsets.
        rays = np.zeros((4, 9), dtype=np.int64)
        for h in range(4):
            fwd = np.array(HEADING_DELTAS[h])
            dirs = (fwd, fwd + HEADING_DELTAS[(h + 1) % 4], fwd + HEADING_DELTAS[(h + 3) % 4])
            for k, (dr, dc) in enumerate(dirs):
                for d in range(1, SENSOR_RANGE + 1):
                    rays[h, 3 * k + d - 1] = d * (dr * Wf + dc)
        self._rays = torch.as_tensor(rays)
        self._ray_weight = torch.tensor(_RAY_WEIGHTS * 3, dtype=torch.int64)

        # Per-cell tables in the frame.
        self.fields = [direction_field(s) for s in self.scenarios]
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
        # Cells a mover can occupy (its patrol), per scenario: where a move the sensors do not
        # cover (a turn, a step back) may meet a mover.
        self.mover_lanes = self.frame([_patrol_mask(s) > 0 for s in self.scenarios], fill=False)
        # ... and their axes: bit 0 a horizontal lane, bit 1 a vertical one (the lane_ahead
        # feature: does the cell ahead lie on a lane crossing the heading, or along it?)
        self.lane_axes = self.frame([_patrol_mask(s) for s in self.scenarios], fill=0)
        # BFS steps to the goal (4-connected: the optimal steps on a static map, SPEC 4), float32
        # for the shaped rewards' potential; 0 on obstacles and cells cut off from the goal.
        self.goal_distance = self.frame(
            [np.maximum(bfs_distances(s.blocked, [s.goal]), 0) for s in self.scenarios], fill=0
        ).to(torch.float32)

        # Readings the static map alone explains, per (frame cell, heading): [S * F * 4, 3].
        cells = torch.arange(S * F) % F
        offsets = torch.arange(S * F) // F * F
        self.static_sensors = torch.stack(
            [
                self.sense(cells, torch.full_like(cells, h), torch.empty(S * F, 0), offsets)
                for h in range(4)
            ],
            dim=1,
        ).reshape(S * F * 4, 3)

        self.start_cell = torch.tensor([self._cell(*s.start) for s in self.scenarios])
        self.goal_cell = torch.tensor([self._cell(*s.goal) for s in self.scenarios])
        self.start_heading = torch.tensor([s.start_heading for s in self.scenarios])
        steps = [max_steps or 4 * s.height * s.width for s in self.scenarios]
        self.max_steps = torch.tensor(steps, dtype=torch.int64)

        # Movers, padded to M per scenario; a padding mover sits at frame cell -1 and never moves.
        self.num_movers = M = max((len(s.movers) for s in self.scenarios), default=0)
        base = np.full((S, M), -1, dtype=np.int64)
        stride = np.zeros((S, M), dtype=np.int64)
        lo = np.zeros((S, M), dtype=np.int64)
        hi = np.zeros((S, M), dtype=np.int64)
        start = np.zeros((S, M), dtype=np.int64)
        direction = np.ones((S, M), dtype=np.int64)
        for i, s in enumerate(self.scenarios):
            for m, mv in enumerate(s.movers):
                base[i, m] = self._cell(*mv.cell(0))
                stride[i, m] = 1 if mv.axis == "h" else Wf
                lo[i, m], hi[i, m] = mv.lo, mv.hi
                start[i, m], direction[i, m] = mv.start, mv.direction
        idx = scen.numpy()
        self.mover_base = torch.as_tensor(base[idx])  # [B, M]
        self.mover_stride = torch.as_tensor(stride[idx])
        self.mover_lo = torch.as_tensor(lo[idx])
        self.mover_hi = torch.as_tensor(hi[idx])
        self._mover_start = torch.as_tensor(start[idx])
        self._mover_start_dir = torch.as_tensor(direction[idx])

        self.env_max_steps = self.max_steps[scen]
        self.env_goal = self.goal_cell[scen]
        self.state: WorldState | None = None
        self._bake()

    # -- tables of the fast tick (built once) -----------------------------------------------------

    def _bake(self) -> None:
        """Lookup tables that turn most of a tick into a few flat gathers (see `step`).

        - key = `frame_offset * 4 + cell * 4 + heading` indexes per-(frame cell, heading)
          tables: `static_sensors`, the static hit masks, the agents' guidance, the encoder's
          cell features;
        - `_kind[frame cell]`: 0 free, 1 blocked (walls, obstacles, the frame border), 2 goal;
        - `_lut_*[status]`, status = kind + 3 * mover_hit + 6 * time_up: the tick's collided /
          terminated / truncated / done flags and outcome code, one gather each;
        - sensing as 9-bit hit masks (bit 3 * k + d - 1: sensor k at distance d): the static
          mask of the pose OR the bits of the movers, then mask -> code -> readings (gathers);
        - movers: one code per (env, mover) = its patrol slot + 4 * (along - lo) + dir + 1, with
          per-code tables of the next code, along, direction and a *located cell* `cellx`
          (below): a mover tick is one gather; the collision and sensing tests of all movers
          are one gather each from `_hit_lut` / `_sense_lut`.
        """
        S, F, M = len(self.scenarios), self.frame_size, self.num_movers
        Wf = self.frame_width
        scen = self.scenario_of_env.numpy()
        self._key_base = self.frame_offset * 4
        kind = self.blocked.to(torch.int64)
        kind[torch.arange(S) * F + self.goal_cell] = 2
        self._kind = kind
        flags = []
        for status in range(12):
            cell_kind, mover_hit, time_up = status % 3, (status // 3) % 2, status // 6
            collided = cell_kind == 1 or bool(mover_hit)
            success = cell_kind == 2 and not mover_hit
            terminated = success or (collided and self.collision_ends_episode)
            truncated = not terminated and bool(time_up)
            if success:
                outcome = SUCCESS
            elif collided and terminated:
                outcome = COLLISION
            else:
                outcome = TIMEOUT if truncated else RUNNING
            flags.append((collided, terminated, truncated, terminated or truncated, outcome))
        lut = torch.tensor(flags, dtype=torch.int64).t()
        self._lut_collided, self._lut_terminated, self._lut_truncated, self._lut_done = (
            lut[k].bool().contiguous() for k in range(4)
        )
        self._lut_outcome = lut[4].contiguous()

        # Static sensing: per key the 9-bit mask of blocked ray cells (rays clamped to the frame
        # like `sense`), and mask -> code -> readings.
        codes = torch.zeros(512, dtype=torch.int64)
        for mask in range(512):
            for k in range(3):
                bits = (mask >> (3 * k)) & 7
                if bits:  # the nearest hit (lowest set bit, distance d) reads 4 - d
                    codes[mask] += (4 - (bits & -bits).bit_length()) * (16, 4, 1)[k]
        self._mask_code = codes
        c = torch.arange(64)
        self._code_readings = torch.stack((c // 16, c // 4 % 4, c % 4), dim=1)
        cells = torch.arange(S * F)
        rays = (cells % F).view(-1, 1, 1) + self._rays.unsqueeze(0)  # [S * F, 4, 9]
        hit = self.blocked[(cells - cells % F).view(-1, 1, 1) + rays.clamp(0, F - 1)]
        self._static_mask = (hit.long() << torch.arange(9)).sum(2).view(-1)  # [S * F * 4]
        self._static_code = self._mask_code.index_select(0, self._static_mask)
        if not torch.equal(self._code_readings[self._static_code], self.static_sensors):
            raise AssertionError("static sensing tables disagree")  # a bug, never user input

        scen_t = self.scenario_of_env
        self._env_start_cell = self.start_cell[scen_t]
        self._env_start_heading = self.start_heading[scen_t]
        self._env_start_key = self._key_base + self._env_start_cell * 4 + self._env_start_heading
        self._env_start_mask = self._static_mask.index_select(0, self._env_start_key)
        self._env_start_code = self._static_code.index_select(0, self._env_start_key)
        self._one_scenario = S == 1  # frame offsets all zero: skip adding them
        self._max_steps_one = int(self.max_steps[0])
        self._start_cell_one = self._env_start_cell[:1]
        self._start_mask_one = int(self._env_start_mask[0])
        self._start_code_one = self._env_start_code[:1]
        self._mc = None  # cached mover codes of the state: see _mover_codes
        self._sc = None  # cached sensor code of the state: see _state_sensor_code
        if not M:
            return

        # Movers. A mover code's located cell is cellx = region * R + C + cell, with region 0
        # for padding movers and 1 + (direction of its last step: 0 E, 1 N, 2 W, 3 S, 4 none)
        # otherwise. For a robot cell c, v = cellx - c lands in block `region` of width R at
        # C + (mover cell - c), so one gather of a table over [context, region, offset] answers
        # a per-mover question: with context = the robot's move, "does it collide with this
        # mover (the mover takes the candidate cell, or they swap)?"; with context = the new
        # heading (and c the new cell), "which ray cells does it block?". Small frames use
        # R = 2F (every offset fits, no clamping); large ones clamp offsets to the sensor
        # window and keep region * R + C in a second table.
        self._m_clamp = None if F <= _REGION_MAX_FRAME else 3 * Wf + SENSOR_RANGE + 1
        if self._m_clamp is None:
            R, C = 2 * F, F
        else:
            R, C = 2 * self._m_clamp + 1, self._m_clamp
        slot_lo = np.zeros((S, M), dtype=np.int64)
        slot_hi = np.zeros((S, M), dtype=np.int64)
        base = np.full((S, M), -1, dtype=np.int64)
        stride = np.zeros((S, M), dtype=np.int64)
        for i, sc in enumerate(self.scenarios):
            for m, mv in enumerate(sc.movers):
                slot_lo[i, m], slot_hi[i, m] = mv.lo, mv.hi
                base[i, m] = self._cell(*mv.cell(0))
                stride[i, m] = 1 if mv.axis == "h" else Wf
        sizes = 4 * (slot_hi - slot_lo + 1)
        first = np.concatenate([[0], np.cumsum(sizes.reshape(-1))[:-1]]).reshape(S, M)
        n_codes = int(sizes.sum())
        nxt = np.zeros(n_codes, dtype=np.int64)
        cell = np.zeros(n_codes, dtype=np.int64)
        region = np.zeros(n_codes, dtype=np.int64)
        along = np.zeros(n_codes, dtype=np.int64)
        dirs = np.ones(n_codes, dtype=np.int64)
        step_of = {1: 0, -Wf: 1, -1: 2, Wf: 3, 0: 4}  # frame offset of a step -> direction
        for i in range(S):
            for m in range(M):
                a_lo, a_hi = int(slot_lo[i, m]), int(slot_hi[i, m])
                for a in range(a_lo, a_hi + 1):
                    for d in (-1, 1):
                        k = first[i, m] + 4 * (a - a_lo) + d + 1
                        # the mover rule: step; if leaving the patrol, reverse and step; if
                        # leaving it again (a one-cell patrol: padding), stay
                        d2 = -d if not a_lo <= a + d <= a_hi else d
                        a2 = a + d2 if a_lo <= a + d2 <= a_hi else a
                        nxt[k] = first[i, m] + 4 * (a2 - a_lo) + d2 + 1
                        along[k], dirs[k] = a, d
                        if base[i, m] >= 0:  # a code reached by a step in direction d
                            cell[k] = base[i, m] + a * stride[i, m]
                            region[k] = 1 + step_of[d * int(stride[i, m])]
        # int32: the per-mover tensors of a tick are the largest ([M * B]); half the bytes
        i32 = torch.int32
        if self._m_clamp is None:
            self._m_cellx = torch.as_tensor(region * R + C + cell).to(i32)
        else:
            self._m_cellx = torch.as_tensor(cell).to(i32)
            self._m_region = torch.as_tensor(region * R + C).to(i32)
        self._m_next = torch.as_tensor(nxt).to(i32)
        B = self.num_envs  # mover-major index m * B + b of the env-major position b * M + m
        self._m_env_major = (torch.arange(B).unsqueeze(1) + torch.arange(M) * B).reshape(-1)
        self._m_env_major = self._m_env_major.to(i32)
        self._m_along = torch.as_tensor(along)
        self._m_dir = torch.as_tensor(dirs)
        slot = torch.as_tensor(first[scen])  # [B, M] first code of each env's mover slots
        self._m_code_base = slot - 4 * self.mover_lo + 1  # code = base + 4 * along + dir
        self._m_fixed_code = self._m_code_base + 4 * self._mover_start + self._mover_start_dir
        span = self.mover_hi - self.mover_lo + 1
        if S == 1:  # every env alike: broadcast rows instead of per-env gathers at resets
            slot, span = slot[:1], span[:1]
        self._m_slot, self._m_span, self._m_span_max = slot, span.to(torch.float32), span - 1

        # Collision table over [robot move (E, N, W, S, none), region, offset].
        moves = [dr * Wf + dc for dr, dc in HEADING_DELTAS] + [0]
        hit = torch.zeros(5, 6, R, dtype=torch.bool)
        for o, off in enumerate(moves):
            for r in range(1, 6):
                hit[o, r, C + off] = True  # the mover's new cell is the candidate cell
                if off and moves[r - 1] == -off:
                    hit[o, r, C] = True  # it steps onto the robot's cell from the candidate
        self._hit_lut = hit.view(-1)
        move_of = torch.where(self._move_offset == 0, 4, 0)
        for o, off in enumerate(moves[:4]):
            move_of = torch.where(self._move_offset == off, o, move_of)
        self._ha_hit_ctx = move_of * (6 * R)  # per (heading, action)
        # Sensing table over [heading, region, offset]: the ray bits of a mover there.
        sense = torch.zeros(4, 6, R, dtype=torch.int32)
        for h in range(4):
            for b in range(9):
                sense[h, 1:, C + int(self._rays[h, b])] = 1 << b
        self._sense_lut = sense.view(-1)
        self._sense_ctx = torch.arange(4) * (6 * R)  # per heading
        self._env_start_context = self._sense_ctx[self._env_start_heading]
        self._start_context_one = self._env_start_context[:1]

    def _mover_codes(self, st: WorldState) -> torch.Tensor:
        """Mover codes of `st`, flat mover-major (`[M * B]`: mover m of env b at m * B + b),
        cached while its tensors are unchanged."""
        c = self._mc
        if (
            c is not None
            and c[0] is st.mover_along
            and c[1] is st.mover_dir
            and c[2] == (_version(st.mover_along), _version(st.mover_dir))
            and c[2][0] is not None
        ):
            return c[3]
        code = torch.add(self._m_code_base, st.mover_along, alpha=4).add_(st.mover_dir)
        return code.t().reshape(-1).to(torch.int32)

    def _mover_located(self, mcode: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Located cells `[M, n]` of mover-major codes (and, for large frames, their blocks)."""
        M = self.num_movers
        cx = self._m_cellx.index_select(0, mcode).view(M, -1)
        if self._m_clamp is None:
            return cx, None
        return cx, self._m_region.index_select(0, mcode).view(M, -1)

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

    def _state_sensor_code(self, st: WorldState) -> torch.Tensor:
        """Packed code of `st.sensors`, cached while the tensor is unchanged."""
        c = self._sc
        if c is not None and c[0] is st.sensors and c[1] == _version(st.sensors) is not None:
            return c[2]
        return _pack(st.sensors)

    def _sense_code(self, mask: torch.Tensor, mover_index: torch.Tensor) -> torch.Tensor:
        """Sensor codes `[n]` from fresh static hit masks `[n]` (modified) and the movers'
        sensing-table indices `[M, n]`."""
        bits = self._sense_lut.index_select(0, mover_index.view(-1)).view(mover_index.shape)
        return self._mask_code.index_select(0, _or_rows_into(mask, bits))

    def obs_codes(self, obs: Observation) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(key, sensor code, previous-sensor code) `[B]` of an observation.

        key = `frame_offset * 4 + cell * 4 + heading` indexes per-(frame cell, heading) tables;
        codes are `forward * 16 + left * 4 + right`. Observations made by `step` carry them; for
        any other (or since modified) observation they are computed here.
        """
        f = obs.__dict__.get("_codes")
        if (
            f is not None
            and f[0] is obs.cell
            and f[1] is obs.heading
            and f[2] is obs.sensors
            and f[3] is obs.prev_sensors
            and f[4] == _versions(obs)
        ):
            return f[5], f[6], f[7]
        key = torch.add(self._key_base, obs.cell, alpha=4).add_(obs.heading)
        codes = (key, _pack(obs.sensors), _pack(obs.prev_sensors))
        _attach_codes(obs, *codes)
        return codes

    # -- frame helpers ---------------------------------------------------------------------------

    def _cell(self, row: int, col: int) -> int:
        return (row + PAD) * self.frame_width + (col + PAD)

    def frame(self, arrays: Sequence[np.ndarray], fill: float | bool | int) -> torch.Tensor:
        """Stack per-scenario `[H_s, W_s]` arrays into one flat `[S * Hf * Wf]` frame table."""
        first = np.asarray(arrays[0])
        out = np.full((len(arrays), self.frame_height, self.frame_width), fill, dtype=first.dtype)
        for i, a in enumerate(arrays):
            a = np.asarray(a)
            out[i, PAD : PAD + a.shape[0], PAD : PAD + a.shape[1]] = a
        return torch.as_tensor(out.reshape(-1))

    def lookup(self, table: torch.Tensor, cell: torch.Tensor) -> torch.Tensor:
        """Gather a flat frame table at each env's cell."""
        return table[self.frame_offset + cell]

    def row_col(self, cell: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return cell // self.frame_width - PAD, cell % self.frame_width - PAD

    def mover_cells(self, state: WorldState) -> torch.Tensor:
        """Frame cells `[B, M]` of the movers (-1 for padding movers)."""
        return self.mover_base + state.mover_along * self.mover_stride

    # -- the tick --------------------------------------------------------------------------------

    def sense(
        self,
        cell: torch.Tensor,
        heading: torch.Tensor,
        movers: torch.Tensor,
        frame_offset: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Readings `[B, 3]` at (cell, heading) against static obstacles and mover cells."""
        offset = self.frame_offset if frame_offset is None else frame_offset
        # clamp: rays from frame-border cells (only in the static table) would leave the frame
        ray = (cell.unsqueeze(1) + self._rays[heading]).clamp(0, self.frame_size - 1)
        hit = self.blocked[offset.unsqueeze(1) + ray]
        if movers.shape[1]:
            hit = hit | (ray.unsqueeze(2) == movers.unsqueeze(1)).any(2)
        return (hit * self._ray_weight).view(-1, 3, 3).amax(2)

    def reset(self) -> Observation:
        """Reset every env; returns the first observation."""
        B, M = self.num_envs, self.num_movers
        z = torch.zeros(B, dtype=torch.int64)
        self.state = WorldState(
            cell=z.clone(),
            heading=z.clone(),
            sensors=torch.zeros(B, 3, dtype=torch.int64),
            prev_sensors=torch.zeros(B, 3, dtype=torch.int64),
            steps=z.clone(),
            mover_along=torch.zeros(B, M, dtype=torch.int64),
            mover_dir=torch.ones(B, M, dtype=torch.int64),
        )
        self._reset_envs(torch.arange(B))
        return self.observation()

    def _reset_envs(self, envs: torch.Tensor) -> None:
        """Put `envs` (increasing indices) at their start; draw mover phases (SPEC 2)."""
        st = self.state
        scen = self.scenario_of_env[envs]
        st.cell[envs] = self.start_cell[scen]
        st.heading[envs] = self.start_heading[scen]
        st.steps[envs] = 0
        st.prev_sensors[envs] = 0
        if self.num_movers:
            if self.mover_phase == "random":
                lo, hi = self.mover_lo[envs], self.mover_hi[envs]
                u = torch.rand(len(envs), self.num_movers, generator=self.generator)
                along = lo + (u * (hi - lo + 1)).long().clamp_max(hi - lo)
                flip = torch.rand(len(envs), self.num_movers, generator=self.generator) < 0.5
                direction = torch.where(flip, -1, 1)
            else:
                along, direction = self._mover_start[envs], self._mover_start_dir[envs]
            st.mover_along[envs] = along
            st.mover_dir[envs] = direction
        movers = self.mover_base[envs] + st.mover_along[envs] * self.mover_stride[envs]
        st.sensors[envs] = self.sense(
            st.cell[envs], st.heading[envs], movers, self.frame_offset[envs]
        )

    @property
    def move_offset(self) -> torch.Tensor:
        """int64 `[4 * A]` per (heading, action): the frame-cell offset of the move (0: none)."""
        return self._move_offset

    def forget_cached_codes(self) -> None:
        """Drop the step's caches of the state's mover and sensor codes: call after writing
        `state` in place by other means (its tensors' version counters do not see numpy
        writes, so the caches could not tell)."""
        self._mc = self._sc = None

    def observation(self) -> Observation:
        st = self.state
        obs = Observation(st.cell, st.heading, st.sensors, st.prev_sensors)
        if self.predict_ahead:
            obs.mover_ahead = self.mover_ahead(st.cell, st.heading, st.mover_along, st.mover_dir)
        return obs

    def mover_ahead(
        self,
        cell: torch.Tensor,
        heading: torch.Tensor,
        along: torch.Tensor,
        direction: torch.Tensor,
    ) -> torch.Tensor:
        """The `mover_ahead` feature `[B]` of poses `(cell, heading)` with movers at `(along,
        direction)` `[B, M]`: a one-tick prediction for the cell ahead X, from the movers on X
        and on the cells next to it (all four are cells the rays see: X and the one beyond on
        the forward ray, X's sides the first cells of the diagonal rays), each advanced by the
        mover rule (SPEC 2), as a tracker that knows the lanes would predict them.

        1: moving forward collides this tick (a mover's next cell is X, or it stands on X and
        steps onto the robot's cell); 2: a mover is on or next to X but X stays clear; 0: none.
        """
        ahead = torch.add(cell, self._heading_offset.index_select(0, heading))
        if not self.num_movers:
            return torch.zeros_like(cell)
        # the mover rule is the step's own table: code -> next code -> its position
        code = torch.add(self._m_code_base, along, alpha=4).add_(direction).view(-1)
        nxt = self._m_along.index_select(0, self._m_next.index_select(0, code)).view_as(along)
        now_c = self.mover_base + along * self.mover_stride
        next_c = self.mover_base + nxt * self.mover_stride
        valid = self.mover_base >= 0
        x, here = ahead.unsqueeze(1), cell.unsqueeze(1)
        hits = valid & ((next_c == x) | ((now_c == x) & (next_c == here)))
        Wf = self.frame_width
        dist = (now_c // Wf - x // Wf).abs() + (now_c % Wf - x % Wf).abs()
        near = valid & (dist <= 1) & (now_c != here)
        return torch.where(hits.any(1), 1, torch.where(near.any(1), 2, 0))

    def step(self, actions: torch.Tensor) -> StepResult:
        """Advance every env one tick (SPEC 2) and auto-reset the ones that finished.

        About 40 tensor ops whatever B and M (about 25 more on ticks where envs reset): flat
        gathers from the tables of `_bake` and elementwise ops on `[B]` / `[B, M]` tensors.
        With `backend="fused"`, compiled loops over the envs (`fused.WorldStep`) give the same
        result.
        """
        st = self.state
        if st is None:
            raise RuntimeError("call reset() before step()")
        if self.backend == "fused":
            if self._fused_step is None:
                from hybridq.learning.fused_tick import WorldStep  # fused.py builds on this module

                self._fused_step = WorldStep(self)
            return self._fused_step.step(actions)
        B, M = self.num_envs, self.num_movers
        one = self._one_scenario
        cell, heading = st.cell, st.heading
        ha = torch.add(actions, heading, alpha=self.num_actions)
        new_heading = self._new_heading.index_select(0, ha)
        candidate = self._move_offset.index_select(0, ha).add_(cell)
        steps = st.steps + 1
        status = self._kind.index_select(
            0, candidate if one else torch.add(candidate, self.frame_offset)
        )
        status.add_(steps >= (self._max_steps_one if one else self.env_max_steps), alpha=6)
        if M:
            # Movers advance: one gather. Then one gather answers, per mover, whether the
            # robot's move collides with it (candidate cell taken, or a swap).
            mcode = self._m_next.index_select(0, self._mover_codes(st))
            located = self._mover_located(mcode)
            index = self._mover_lut_index(located, cell, self._ha_hit_ctx.index_select(0, ha))
            # amax over bools = any, and ~4x faster than any(0) here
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
        if one:
            key = torch.add(new_heading, new_cell, alpha=4)
        else:
            key = torch.add(self._key_base, new_cell, alpha=4).add_(new_heading)
        if M:
            context = self._sense_ctx.index_select(0, new_heading)
            mask = self._static_mask.index_select(0, key)
            scode = self._sense_code(mask, self._mover_lut_index(located, new_cell, context))
        else:
            scode = self._static_code.index_select(0, key)
        sensors = self._code_readings.index_select(0, scode)
        prev, prev_code = st.sensors, self._state_sensor_code(st)
        next_obs = Observation(new_cell, new_heading, sensors, prev)
        _attach_codes(next_obs, key, scode, prev_code)
        if self.predict_ahead:
            if M:  # the movers' new cells, before any reset
                env_major = mcode.index_select(0, self._m_env_major)
                next_obs.mover_ahead = self.mover_ahead(
                    new_cell,
                    new_heading,
                    self._m_along.index_select(0, env_major).view(B, M),
                    self._m_dir.index_select(0, env_major).view(B, M),
                )
            else:
                next_obs.mover_ahead = torch.zeros_like(new_cell)

        envs = done.nonzero().squeeze(1)
        n = envs.shape[0]
        if n:
            # Auto-reset (SPEC 2) into new tensors, so next_obs keeps the pre-reset values.
            if M:
                if self.mover_phase == "random":
                    # the draws and arithmetic of `_reset_envs`, straight to mover codes
                    u = torch.rand(n, M, generator=self.generator)
                    up = torch.rand(n, M, generator=self.generator) >= 0.5  # direction +1
                    if one:
                        span, span_max, slot = self._m_span, self._m_span_max, self._m_slot
                    else:
                        span = self._m_span.index_select(0, envs)
                        span_max = self._m_span_max.index_select(0, envs)
                        slot = self._m_slot.index_select(0, envs)
                    t = torch.mul(u, span).long()
                    t = torch.minimum(t, span_max, out=t)
                    fresh = torch.add(slot, t, alpha=4).add_(up, alpha=2)
                else:
                    fresh = self._m_fixed_code.index_select(0, envs)
                fresh = fresh.to(torch.int32)
                mcode.view(M, B).index_copy_(1, envs, fresh.t())
                fresh = fresh.t().reshape(-1)  # mover-major
                if one:
                    cell0, context0 = self._start_cell_one, self._start_context_one
                    mask = torch.full((n,), self._start_mask_one, dtype=torch.int64)
                else:
                    cell0 = self._env_start_cell.index_select(0, envs)
                    context0 = self._env_start_context.index_select(0, envs)
                    mask = self._env_start_mask.index_select(0, envs)
                index = self._mover_lut_index(self._mover_located(fresh), cell0, context0)
                reset_code = self._sense_code(mask, index)
            elif one:
                reset_code = self._start_code_one.expand(n)
            else:
                reset_code = self._env_start_code.index_select(0, envs)
            obs_code = scode.index_copy(0, envs, reset_code)
            obs_prev_code = prev_code.masked_fill(done, 0)  # zeros after a reset
            obs = Observation(
                torch.where(done, self._env_start_cell, new_cell),
                torch.where(done, self._env_start_heading, new_heading),
                self._code_readings.index_select(0, obs_code),
                self._code_readings.index_select(0, obs_prev_code),
            )
            _attach_codes(obs, torch.where(done, self._env_start_key, key), obs_code, obs_prev_code)
            st.steps = steps.masked_fill(done, 0)
        else:
            obs, obs_code = Observation(new_cell, new_heading, sensors, prev), scode
            obs.__dict__.update(_codes=next_obs.__dict__.get("_codes"))
            obs.mover_ahead = next_obs.mover_ahead
            st.steps = steps
        st.cell, st.heading, st.sensors, st.prev_sensors = (
            obs.cell, obs.heading, obs.sensors, obs.prev_sensors,
        )  # fmt: skip
        self._sc = (st.sensors, _version(st.sensors), obs_code)
        if M:
            env_major = mcode.index_select(0, self._m_env_major)
            st.mover_along = self._m_along.index_select(0, env_major).view(B, M)
            st.mover_dir = self._m_dir.index_select(0, env_major).view(B, M)
            versions = (_version(st.mover_along), _version(st.mover_dir))
            self._mc = (st.mover_along, st.mover_dir, versions, mcode)
        if self.predict_ahead and n:
            obs.mover_ahead = self.mover_ahead(st.cell, st.heading, st.mover_along, st.mover_dir)
        return StepResult(obs, next_obs, terminated, truncated, outcome, collided, steps)

    # -- features --------------------------------------------------------------------------------

    def feature_radices(self) -> dict[str, int]:
        return {
            "position": self.height * self.width,
            "heading": 4,
            "sensors": 64,
            "prev_sensors": 64,
            "goal_direction": 8,
            "progress": self.progress_bins,
            "path_heading": 4,
            "lane_ahead": 3,
            "lane_here": 3,
            "mover_ahead": 3,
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

    def mover_danger(self, obs: Observation) -> torch.Tensor:
        """Readings `[B, 3]` where a mover is the first thing the ray hits (0 elsewhere)."""
        static = self.static_sensors[(self.frame_offset + obs.cell) * 4 + obs.heading]
        return torch.where(obs.sensors > static, obs.sensors, 0)

    def relative_wanted_heading(self, obs: Observation) -> torch.Tensor:
        """Direction field's heading relative to the robot: 0 ahead, 1 left, 2 behind, 3 right."""
        wanted = self.wanted_heading[self.frame_offset + obs.cell].long()
        return torch.where(wanted >= 0, (wanted - obs.heading) % 4, 0)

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
