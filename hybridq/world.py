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

from hybridq.outcomes import COLLISION, RUNNING, SUCCESS, TIMEOUT
from hybridq.planning import direction_field
from hybridq.scenario import HEADING_DELTAS, Scenario

PAD = 3  # = sensor range: rays from any in-grid cell stay inside the frame
SENSOR_RANGE = 3

ACTION_SETS: dict[str, tuple[str, ...]] = {
    "relative5": ("forward", "backward", "turn_left", "turn_right", "wait"),
    "absolute6": ("up", "down", "left", "right", "turn_left", "turn_right"),
}
# Goal-direction sectors as the report numbers them, indexed by round(angle / 45deg) mod 8
# with angle measured counter-clockwise from east: east, NE, N, NW, W, SW, S, SE.
_SECTOR_OF_OCTANT = (3, 2, 1, 0, 7, 6, 5, 4)
# Sensor rays relative to heading h: forward = h; forward-left = h and h+1; forward-right = h, h-1.
_RAY_WEIGHTS = (3, 2, 1)  # reading for a hit at distance 1, 2, 3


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
    ) -> None:
        if not scenarios:
            raise ValueError("World needs at least one scenario")
        if mover_phase not in ("random", "fixed"):
            raise ValueError(f"mover_phase must be 'random' or 'fixed', not {mover_phase!r}")
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, not {num_envs}")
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

    def observation(self) -> Observation:
        st = self.state
        return Observation(st.cell, st.heading, st.sensors, st.prev_sensors)

    def step(self, actions: torch.Tensor) -> StepResult:
        """Advance every env one tick (SPEC 2) and auto-reset the ones that finished."""
        st = self.state
        if st is None:
            raise RuntimeError("call reset() before step()")
        idx = st.heading * self.num_actions + actions
        new_heading = self._new_heading[idx]
        candidate = st.cell + self._move_offset[idx]

        # Movers advance: step; if leaving the patrol, reverse and step; if blocked again, stay.
        if self.num_movers:
            old_movers = self.mover_cells(st)
            lo, hi = self.mover_lo, self.mover_hi
            nxt = st.mover_along + st.mover_dir
            out = (nxt < lo) | (nxt > hi)
            st.mover_dir = torch.where(out, -st.mover_dir, st.mover_dir)
            nxt = st.mover_along + st.mover_dir
            stuck = (nxt < lo) | (nxt > hi)
            st.mover_along = torch.where(stuck, st.mover_along, nxt)
            new_movers = self.mover_cells(st)
            cand = candidate.unsqueeze(1)
            collided = (
                self.blocked[self.frame_offset + candidate]
                | (new_movers == cand).any(1)
                | ((old_movers == cand) & (new_movers == st.cell.unsqueeze(1))).any(1)
            )
        else:
            new_movers = torch.empty(self.num_envs, 0, dtype=torch.int64)
            collided = self.blocked[self.frame_offset + candidate]
        success = ~collided & (candidate == self.env_goal)
        st.steps += 1
        episode_steps = st.steps.clone()
        if self.collision_ends_episode:
            terminated = collided | success
        else:
            terminated = success
        truncated = ~terminated & (st.steps >= self.env_max_steps)

        # The robot never enters an obstacle: a collision leaves it on its cell.
        st.cell = torch.where(collided, st.cell, candidate)
        st.heading = new_heading
        st.prev_sensors = st.sensors
        st.sensors = self.sense(st.cell, st.heading, new_movers)
        next_obs = Observation(st.cell, st.heading, st.sensors, st.prev_sensors)

        outcome = torch.full_like(st.steps, RUNNING)
        outcome = torch.where(truncated, TIMEOUT, outcome)
        outcome = torch.where(collided & terminated, COLLISION, outcome)
        outcome = torch.where(success, SUCCESS, outcome)

        done = terminated | truncated
        if bool(done.any()):
            # Copy before resetting so next_obs keeps the pre-reset values.
            st.cell, st.heading = st.cell.clone(), st.heading.clone()
            st.sensors, st.prev_sensors = st.sensors.clone(), st.prev_sensors.clone()
            self._reset_envs(done.nonzero().squeeze(1))
        obs = self.observation()
        return StepResult(obs, next_obs, terminated, truncated, outcome, collided, episode_steps)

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
        }

    def features(self, obs: Observation, names: Sequence[str]) -> dict[str, torch.Tensor]:
        """The named integer features of SPEC 5 for each env."""
        out: dict[str, torch.Tensor] = {}
        at = self.frame_offset + obs.cell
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
                out[name] = self.relative_wanted_heading(obs)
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
