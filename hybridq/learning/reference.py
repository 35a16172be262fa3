"""A plain-Python reference of the training tick: one env at a time, no tensors (SPEC 2-7).

Two jobs:
- the *speed baseline* of `hybridq.bench`: the report's per-env loop style (one robot, one
  decision, one table update per step), written plainly in Python;
- the *independent check* of the batched code, on both backends: `tests/test_reference.py`
  steps B of these envs next to the batched `World` + agent + `QTable` with the same actions
  and uniform draws and asserts that both agree exactly, tick by tick, for thousands of ticks;
  `tests/test_world.py` steps the world alone (`RefBatch.step`) next to every hand-worked
  SPEC example and random small map.

It shares no tick code with `world/batched.py`, `world/movers.py`, `learning/fused_tick.py`,
`agents.py`, `encoding.py`, `rewards.py` or `qtable.py`: only the scenario with the rules
`maps/` states in plain Python (heading deltas; the mover model of `maps/movers.py`: each
kind's cells, lane axes, `reset`, `step` and `next_cells`) and the direction field of its A*
path (`planning/`, built once per scenario, like the world does) are common ground.

Random numbers are injected, never drawn here. Per tick each env consumes one epsilon-greedy
pair `(u, r)` (u uniform in [0, 1) as float32, r an action index: SPEC 7 draws both for every
env on every tick, whatever branch the agent takes), and every reset with random mover phases
consumes per mover `(u_along, u_flip)`. `RefBatch.tick` and `RefBatch.step` take them as lists,
so they can come from a replay of the batched run's MT19937 states (the tests) or from
`random` (the bench). The stochastic movers' draws are counter-based (`maps/counter_draws.py`,
the twin of the world's): each env keeps its episode key, as the world does.

Float32. The batched table is float32, so the reference rounds every arithmetic result of the
update to float32 (`f32`) in the same order as `QTable.update`: `target = r + f32(gamma) * boot`
(boot dropped on terminated), duplicate `(s, a)` targets summed in env order and divided by
their count, then `Q += f32(alpha) * (mean - Q)`. Comparisons with epsilon use `f32(epsilon)`,
as torch does when it compares a float32 tensor with a Python float.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from hybridq.maps import counter_draws
from hybridq.maps.choices import ACTION_NAMES_ABSOLUTE
from hybridq.maps.movers import AXIS_H, AXIS_V
from hybridq.maps.scenario import HEADING_DELTAS, Scenario
from hybridq.planning.direction_field import direction_field
from hybridq.planning.lane_safe import ALONG_LANE_COST, blind_entry_penalty, lane_safe_costs
from hybridq.world.outcomes import COLLISION, RUNNING, SUCCESS, TIMEOUT

_F32 = struct.Struct("<f")
GUIDED_REWARD_SCHEMES = ("unit", "area", "unit_guided")  # the others charge guided ticks alike

SENSOR_RANGE = 3
# SPEC 3 goal sectors, report numbering, for the octant k = round(angle / 45 degrees) mod 8 with
# the angle counter-clockwise from east: E -> 3, NE -> 2, N -> 1, NW -> 0, W -> 7, SW -> 6, ...
GOAL_SECTOR = (3, 2, 1, 0, 7, 6, 5, 4)
# Per tick: how many envs reset -> per env, per mover, (u_along, u_flip) uniform draws.
PhaseDraws = Callable[[int], Sequence[Sequence[tuple[float, float]]]]


def f32(x: float) -> float:
    """`x` rounded to the nearest float32 (as a Python float)."""
    return _F32.unpack(_F32.pack(x))[0]


def reward_values(scheme: str, scenario: Scenario, max_steps: int) -> dict[str, float]:
    """SPEC 6: the step / collision / goal / guided rewards of a scheme on a map."""
    area = scenario.height * scenario.width
    if scheme == "unit":
        return {"step": -1.0, "collision": -10.0, "goal": 20.0, "guided": -1.0}
    if scheme == "area":
        return {
            "step": float(scenario.occupied - area),
            "collision": float(-area),
            "goal": 0.0,
            "guided": 0.0,
        }
    if scheme == "unit_guided":
        return {"step": -1.0, "collision": -10.0, "goal": 0.0, "guided": 0.0}
    if scheme in ("unit_safe", "shaped"):  # a crash costs more than any route
        goal = 20.0 if scheme == "unit_safe" else -1.0  # shaped: the goal tick is a step
        return {"step": -1.0, "collision": -float(max_steps + 1), "goal": goal, "guided": -1.0}
    raise ValueError(f"unknown reward scheme {scheme!r}")


def goal_distances(scenario: Scenario) -> list[list[int]]:
    """4-connected BFS steps to the goal per cell (0 on obstacles and cut-off cells)."""
    h, w = scenario.height, scenario.width
    blocked = scenario.blocked.tolist()
    dist = [[0] * w for _ in range(h)]
    seen = {scenario.goal}
    frontier = [scenario.goal]
    d = 0
    while frontier:
        d += 1
        nxt = []
        for r, c in frontier:
            for dr, dc in HEADING_DELTAS:
                p = (r + dr, c + dc)
                if 0 <= p[0] < h and 0 <= p[1] < w and not blocked[p[0]][p[1]] and p not in seen:
                    seen.add(p)
                    dist[p[0]][p[1]] = d
                    nxt.append(p)
        frontier = nxt
    return dist


@dataclass
class RefConfig:
    """The world and agent options a reference env follows (names as in the configs)."""

    agent: str = "hybrid"  # q | hybrid | regions
    features: Sequence[str] = ("heading", "sensors", "prev_sensors", "goal_direction", "progress")
    actions: str = "relative5"  # relative5 | absolute6
    turn_moves: bool = True
    reward: str = "area"
    alpha: float = 0.1
    gamma: float = 1.0
    danger_threshold: int = 1
    danger_source: str = "any"  # any | movers
    blind_moves: str = "take"  # take | table | avoid | check
    learn_guided: bool = False
    free_space: str = "rejoin"  # rejoin | nearest_node
    progress_bins: int = 4
    max_steps: int | None = None  # None: 4 * H * W
    collision_ends_episode: bool = True
    mover_phase: str = "random"  # random | fixed
    # the position feature is row * grid_width + col over the largest map of the run
    grid_height: int | None = None
    grid_width: int | None = None

    @property
    def num_actions(self) -> int:
        return 5 if self.actions == "relative5" else 6


class RefMap:
    """What a reference env knows about its scenario, as plain lists (built once)."""

    def __init__(self, scenario: Scenario, cfg: RefConfig) -> None:
        self.h, self.w = scenario.height, scenario.width
        self.blocked = scenario.blocked.tolist()
        self.start, self.goal = scenario.start, scenario.goal
        self.start_heading = scenario.start_heading
        self.movers = scenario.movers
        # each mover's cells, by index (its kind's `cells`, looked up once here)
        self.mover_cell = [mv.cells for mv in self.movers]
        self.max_steps = cfg.max_steps or 4 * self.h * self.w
        self.rewards = reward_values(cfg.reward, scenario, self.max_steps)
        # shaped rewards: + d(s) - gamma * d(s') on every tick but a collision
        self.goal_distance = goal_distances(scenario) if cfg.reward == "shaped" else None
        self.grid_height = cfg.grid_height or self.h
        self.grid_width = cfg.grid_width or self.w
        # The A* path baked per scenario (SPEC 7): wanted heading per cell under the free-space
        # rule (-1: none), and the progress bucket of the nearest path node.
        fld = direction_field(scenario)
        self.wanted = fld.heading(cfg.free_space).tolist()
        bins = cfg.progress_bins
        self.progress = [
            [min(int(f32(float(p) * bins)), bins - 1) for p in row] for row in fld.progress
        ]
        # Mover lanes (patrol cells) and, for `blind_moves: avoid`, the lane-safe cost to go
        # per (cell, heading): planning.lane_safe, common ground like the direction field.
        self.lanes = [[False] * self.w for _ in range(self.h)]
        self.lane_axes = [[""] * self.w for _ in range(self.h)]  # "h", "v" or "hv"
        for mv in scenario.movers:
            for (lr, lc), bits in zip(mv.cells, mv.cell_axes, strict=True):
                self.lanes[lr][lc] = True
                axes = "h" * bool(bits & AXIS_H) + "v" * bool(bits & AXIS_V)
                self.lane_axes[lr][lc] = "".join(sorted(set(self.lane_axes[lr][lc] + axes)))
        self.lane_cost: dict = {}
        if scenario.movers and cfg.blind_moves in ("avoid", "check"):
            n = cfg.num_actions
            new_heading = [
                [action_effect(cfg.actions, cfg.turn_moves, h, a)[1] for a in range(n)]
                for h in range(4)
            ]
            move = [
                [action_effect(cfg.actions, cfg.turn_moves, h, a)[0] for a in range(n)]
                for h in range(4)
            ]
            cost = lane_safe_costs(
                scenario.blocked, self.goal, np.array(self.lanes), np.array(new_heading),
                np.array([[-1 if x is None else x for x in row] for row in move]),
                blind_entry_penalty(self.h, self.w, cfg.blind_moves),
                np.array([[("h" in a) + 2 * ("v" in a) for a in row] for row in self.lane_axes]),
                ALONG_LANE_COST,
            )  # fmt: skip
            self.lane_cost = {
                (rr, cc): cost[rr, cc].tolist() for rr in range(self.h) for cc in range(self.w)
            }
        # Region actions: the first listed region containing the cell (-1: none, or blocked).
        self.region = [[-1] * self.w for _ in range(self.h)]
        for r in range(self.h):
            for c in range(self.w):
                if self.blocked[r][c]:
                    continue
                for reg in scenario.regions:
                    if reg.contains((r, c)):
                        self.region[r][c] = ACTION_NAMES_ABSOLUTE.index(reg.action)
                        break

    def wall(self, r: int, c: int) -> bool:
        """Outside the grid counts as wall (SPEC 2)."""
        return not (0 <= r < self.h and 0 <= c < self.w) or self.blocked[r][c]

    def goal_direction(self, r: int, c: int) -> int:
        """Sector of the vector from (r, c) to the goal (SPEC 3), rows growing downwards."""
        angle = math.atan2(-(self.goal[0] - r), self.goal[1] - c)
        return GOAL_SECTOR[round(angle / (math.pi / 4)) % 8]


def action_effect(actions: str, turn_moves: bool, heading: int, a: int) -> tuple[int | None, int]:
    """(heading of the one-cell move or None, new heading) of action `a` (SPEC 4)."""
    left, right = (heading + 1) % 4, (heading + 3) % 4
    if actions == "relative5":
        if a == 0:  # forward
            return heading, heading
        if a == 1:  # backward, heading kept
            return (heading + 2) % 4, heading
        if a == 2:  # turn_left
            return (left if turn_moves else None), left
        if a == 3:  # turn_right
            return (right if turn_moves else None), right
        return None, heading  # wait
    if a < 4:  # up, down, left, right: move that way and face it
        facing = (1, 3, 2, 0)[a]
        return facing, facing
    return None, (left if a == 4 else right)  # turn in place


def toward_action(actions: str, heading: int, wanted: int) -> int:
    """The action that moves the robot along the wanted heading (SPEC 7)."""
    if actions == "relative5":
        # ahead -> forward, left -> turn_left, behind -> backward, right -> turn_right
        return (0, 2, 1, 3)[(wanted - heading) % 4]
    return (3, 0, 2, 1)[wanted]  # east -> right, north -> up, west -> left, south -> down


def argmax_first(row: Sequence[float]) -> int:
    best, value = 0, row[0]
    for a in range(1, len(row)):
        if row[a] > value:
            best, value = a, row[a]
    return best


@dataclass
class Transition:
    """What one env did in one tick (before its auto-reset)."""

    action: int
    guided: bool
    learn: bool
    state: int
    reward: float
    next_state: int
    cell: tuple[int, int]
    heading: int
    sensors: tuple[int, int, int]
    prev_sensors: tuple[int, int, int]
    outcome: int
    terminated: bool
    truncated: bool
    collided: bool
    episode_steps: int

    @property
    def done(self) -> bool:
        return self.terminated or self.truncated


class RefEnv:
    """One env and its robot: world step, sensors, state index and the agent's decision."""

    def __init__(self, refmap: RefMap, cfg: RefConfig) -> None:
        self.map = refmap
        self.cfg = cfg
        self.num_actions = cfg.num_actions
        radix = {
            "position": refmap.grid_height * refmap.grid_width,
            "heading": 4,
            "sensors": 64,
            "prev_sensors": 64,
            "goal_direction": 8,
            "progress": cfg.progress_bins,
            "path_heading": 4,
            "lane_ahead": 3,
            "lane_here": 3,
            "mover_ahead": 3 if all(mv.deterministic for mv in refmap.movers) else 4,
            "guide_move": 4,
        }
        for f in cfg.features:
            if f not in radix:
                raise ValueError(f"unknown state feature {f!r}")
        self.features = tuple(cfg.features)
        self.radices = tuple(radix[f] for f in self.features)
        self.cell = refmap.start
        self.heading = refmap.start_heading
        self.steps = 0
        self.phase: list[tuple[int, int, int]] = []  # (at, direction, wait) per mover
        self.key = 0  # the episode's draw key (RefBatch sets the seeded one)
        self.keys_advance = bool(refmap.movers)  # as the world's: only where it has movers
        self.sensors = (0, 0, 0)
        self.prev = (0, 0, 0)
        self.s = 0  # state index of the current observation (kept by RefBatch.reset, .tick)

    # -- world ---------------------------------------------------------------------------------
    def reset(self, phase_draws: Sequence[tuple[float, float]] | None = None) -> None:
        """Back to the start; movers on a random cell of their patrol with a random direction
        (one `(u_along, u_flip)` pair per mover) or, with `mover_phase: fixed`, as configured."""
        m = self.map
        self.cell, self.heading, self.steps = m.start, m.start_heading, 0
        self.prev = (0, 0, 0)
        if self.keys_advance:
            self.key = counter_draws.next_key(self.key)
        if self.cfg.mover_phase == "fixed":
            self.phase = [mv.start_state() for mv in m.movers]
        else:
            self.phase = [mv.reset(*phase_draws[k]) for k, mv in enumerate(m.movers)]
        self.sensors = self.sense(self.cell, self.heading, self.mover_cells())

    def mover_cells(self) -> list[tuple[int, int]]:
        cells = self.map.mover_cell
        return [cells[k][at] for k, (at, _, _) in enumerate(self.phase)]

    def advance_movers(self) -> None:
        """One tick of every mover: its kind's `step` (`maps/movers.py`, SPEC 2), with slot k's
        draw for the tick."""
        self.phase = [
            mv.step(ph, 0 if mv.deterministic else counter_draws.tick_draw(self.key, self.steps, k))
            for k, (mv, ph) in enumerate(zip(self.map.movers, self.phase, strict=True))
        ]

    def sense(
        self, cell: tuple[int, int], heading: int, movers: Sequence[tuple[int, int]]
    ) -> tuple[int, int, int]:
        """Forward, forward-left, forward-right readings: 4 - distance of the first blocked
        cell within range 3 (wall, obstacle, edge or mover), 0 if none (SPEC 3)."""
        r, c = cell
        fr, fc = HEADING_DELTAS[heading]
        lr, lc = HEADING_DELTAS[(heading + 1) % 4]
        rr, rc = HEADING_DELTAS[(heading + 3) % 4]
        out = []
        for dr, dc in ((fr, fc), (fr + lr, fc + lc), (fr + rr, fc + rc)):
            reading = 0
            for d in range(1, SENSOR_RANGE + 1):
                p = (r + d * dr, c + d * dc)
                if self.map.wall(*p) or p in movers:
                    reading = 4 - d
                    break
            out.append(reading)
        return out[0], out[1], out[2]

    def step(self, action: int) -> dict:
        """One tick of SPEC 2: the pose and readings after it and how it ended (no auto-reset:
        `RefBatch` resets with the tick's draws)."""
        m, cfg = self.map, self.cfg
        move, new_heading = action_effect(cfg.actions, cfg.turn_moves, self.heading, action)
        r, c = self.cell
        cand = self.cell
        if move is not None:
            cand = (r + HEADING_DELTAS[move][0], c + HEADING_DELTAS[move][1])
        old = self.mover_cells()
        self.advance_movers()
        new = self.mover_cells()
        swapped = any(o == cand and n == self.cell for o, n in zip(old, new, strict=True))
        collided = m.wall(*cand) or cand in new or swapped
        success = not collided and cand == m.goal
        self.steps += 1
        terminated = success or (collided and cfg.collision_ends_episode)
        truncated = not terminated and self.steps >= m.max_steps
        if not collided:  # the robot never enters an obstacle
            self.cell = cand
        self.heading = new_heading
        self.prev, self.sensors = self.sensors, self.sense(self.cell, self.heading, new)
        if success:
            outcome = SUCCESS
        elif collided and terminated:
            outcome = COLLISION
        elif truncated:
            outcome = TIMEOUT
        else:
            outcome = RUNNING
        return {
            "cell": self.cell,
            "heading": self.heading,
            "sensors": self.sensors,
            "prev_sensors": self.prev,
            "outcome": outcome,
            "terminated": terminated,
            "truncated": truncated,
            "collided": collided,
            "episode_steps": self.steps,
        }

    def snapshot(self) -> dict:
        """The env's pose and movers, as `World.snapshot` gives them."""
        return {
            "cell": self.cell,
            "heading": self.heading,
            "sensors": self.sensors,
            "prev_sensors": self.prev,
            "steps": self.steps,
            "movers": self.mover_cells(),
            "mover_dir": [d for _, d, _ in self.phase],
        }

    # -- observation -> state ------------------------------------------------------------------
    def feature(self, name: str) -> int:
        r, c = self.cell
        m = self.map
        if name == "position":
            return r * m.grid_width + c
        if name == "heading":
            return self.heading
        if name == "sensors":
            s = self.sensors
            return s[0] * 16 + s[1] * 4 + s[2]
        if name == "prev_sensors":
            s = self.prev
            return s[0] * 16 + s[1] * 4 + s[2]
        if name == "goal_direction":
            return m.goal_direction(r, c)
        if name == "progress":
            return m.progress[r][c]
        if name in ("lane_ahead", "lane_here"):  # no lane 0, a crossing lane 1, along 2
            ar, ac = r, c
            if name == "lane_ahead":  # the cell ahead
                ar, ac = r + HEADING_DELTAS[self.heading][0], c + HEADING_DELTAS[self.heading][1]
            if not (0 <= ar < m.h and 0 <= ac < m.w):
                return 0
            axes = m.lane_axes[ar][ac]
            along = "h" if self.heading % 2 == 0 else "v"
            return 2 if along in axes else 1 if axes else 0
        if name == "mover_ahead":
            return self.mover_ahead()
        if name == "guide_move":  # the guided move's direction, relative (0 also for none)
            guide = self.guide()
            move = (
                None
                if guide is None
                else action_effect(self.cfg.actions, self.cfg.turn_moves, self.heading, guide)[0]
            )
            return 0 if move is None else (move - self.heading) % 4
        # path_heading: the wanted heading relative to the robot (0 ahead, 1 left, 2 behind,
        # 3 right), 0 where the field has none
        w = m.wanted[r][c]
        return (w - self.heading) % 4 if w >= 0 else 0

    def mover_ahead(self) -> int:
        """1 if moving forward collides with a mover this tick for sure (its one next cell is
        the cell ahead X, or it stands on X and steps onto the robot's cell); else 3 if it may
        (one of the cells a mover may take next does that); else 2 if a mover stands on X or
        next to it (not on the robot's cell); else 0."""
        r, c = self.cell
        x = (r + HEADING_DELTAS[self.heading][0], c + HEADING_DELTAS[self.heading][1])
        now = self.mover_cells()
        # where each kind may take them next
        nxt = [mv.next_cells(ph) for mv, ph in zip(self.map.movers, self.phase, strict=True)]
        hits = [
            len(n) for o, n in zip(now, nxt, strict=True) if x in n or (o == x and self.cell in n)
        ]
        if 1 in hits:
            return 1
        if hits:
            return 3
        near = [o for o in now if o != self.cell and abs(o[0] - x[0]) + abs(o[1] - x[1]) <= 1]
        return 2 if near else 0

    def guide(self) -> int | None:
        """The hybrid's guided action at this pose (None: no guidance), blind-move rule
        applied; the danger test is `decide`'s."""
        cfg = self.cfg
        rr, cc = self.cell
        wanted = self.map.wanted[rr][cc]
        guide = toward_action(cfg.actions, self.heading, wanted) if wanted >= 0 else None
        if self.map.movers and cfg.blind_moves != "take":
            guide = self.guard_blind_move(guide)
        return guide

    def state(self) -> int:
        """Mixed-radix index of the current observation, first feature most significant."""
        index = 0
        for name, radix in zip(self.features, self.radices, strict=True):
            index = index * radix + self.feature(name)
        return index

    # -- agent ---------------------------------------------------------------------------------
    def decide(
        self, row: Callable[[], Sequence[float]], u: float, r: int, eps32: float
    ) -> tuple[int, bool, bool]:
        """(action, guided, learn) of the configured agent (SPEC 7).

        `row()` gives Q[state]; `(u, r)` is this tick's epsilon-greedy draw: the table action
        is `r` when `u < eps32`, else the first maximum of the row.
        """
        cfg = self.cfg
        rr, cc = self.cell
        if cfg.agent == "regions":
            region = self.map.region[rr][cc]
            if max(self.sensors) < cfg.danger_threshold and region >= 0:
                return region, True, True  # region ticks learn too (Algorithm 2)
        elif cfg.agent == "hybrid":
            readings = self.sensors
            if cfg.danger_source in ("movers", "threats"):
                # only readings the static map does not explain: a mover is the first thing hit
                static = self.sense(self.cell, self.heading, ())
                readings = tuple(s if s > t else 0 for s, t in zip(readings, static, strict=True))
            guide = self.guide()
            danger = max(readings) >= cfg.danger_threshold
            if cfg.danger_source == "threats" and cfg.actions == "relative5" and guide == 0:
                danger = self.step_ahead_threatened(readings)
            elif cfg.danger_source == "threats" and cfg.actions == "relative5" and guide:
                # another guided move: in danger only into a lane cell (no mover reaches others)
                tr, tc = self.target(guide)
                danger = (
                    danger
                    and 0 <= tr < self.map.h
                    and 0 <= tc < self.map.w
                    and (self.map.lanes[tr][tc])
                )
            if (
                guide == 0
                and cfg.danger_source == "threats"
                and cfg.actions == "relative5"
                and "mover_ahead" in cfg.features
            ):  # the prediction says a step forward collides, or may
                danger = danger or self.mover_ahead() in (1, 3)
            if not danger and guide is not None:
                return self.shield(guide), True, cfg.learn_guided
        return self.shield(r if u < eps32 else argmax_first(row())), False, True

    def step_ahead_threatened(self, readings: tuple[int, int, int]) -> bool:
        """`danger_source: threats`: a mover that a ray sees can enter the cell ahead X this
        tick: on X, on a lane along the heading (or a mover that never moves); one beyond X on
        a lane along the heading; or beside X on a lane across the heading."""
        m = self.map
        (r, c), h = self.cell, self.heading
        f, left, right = HEADING_DELTAS[h], HEADING_DELTAS[(h + 1) % 4], HEADING_DELTAS[(h + 3) % 4]
        along = "h" if h % 2 == 0 else "v"
        across = "v" if along == "h" else "h"

        def lane(dr: int, dc: int, axis: str) -> bool:
            rr, cc = r + dr, c + dc
            return 0 <= rr < m.h and 0 <= cc < m.w and axis in m.lane_axes[rr][cc]

        x = (f[0], f[1])
        return (
            (readings[0] == 3 and lane(*x, along))
            or (readings[0] == 2 and lane(2 * f[0], 2 * f[1], along))
            or (readings[1] == 3 and lane(x[0] + left[0], x[1] + left[1], across))
            or (readings[2] == 3 and lane(x[0] + right[0], x[1] + right[1], across))
        )

    def shield(self, a: int) -> int:
        """`blind_moves: check` (hybrid): a blind move into a lane cell with a mover on it or
        beside it, or a move into a wall, becomes the first of (hold, 0, 1, ...) whose cell is
        free and not such a threatened lane cell (the own cell for a move in place); else the
        first no mover can meet this tick (`may_meet`); else it stays."""
        cfg = self.cfg
        if cfg.agent != "hybrid" or cfg.blind_moves != "check":
            return a
        blind_risk = self.blind_lane_entry(a) is not None and self.threatened(self.target(a))
        if not blind_risk and not self.map.wall(*self.target(a)):
            return a
        candidates = (self.hold_action(a), *range(self.num_actions))
        for cand in candidates:
            cell = self.target(cand)
            if not self.map.wall(*cell) and not self.threatened(cell):
                return cand
        # nowhere clear of movers: the first move no mover can meet this tick (the cells each
        # may take, as its kind declares them, and swaps); else it stays
        for cand in candidates:
            cell = self.target(cand)
            if not self.map.wall(*cell) and not self.may_meet(cell):
                return cand
        return a

    def may_meet(self, cell: tuple[int, int]) -> bool:
        """A mover may take `cell` this tick, or swap with the robot from it."""
        now = self.mover_cells()
        nxt = [mv.next_cells(ph) for mv, ph in zip(self.map.movers, self.phase, strict=True)]
        return any(
            cell in n or (o == cell and self.cell in n) for o, n in zip(now, nxt, strict=True)
        )

    def target(self, a: int) -> tuple[int, int]:
        """The cell action `a` moves into (the robot's own cell for a move in place)."""
        move, _ = action_effect(self.cfg.actions, self.cfg.turn_moves, self.heading, a)
        if move is None:
            return self.cell
        return self.cell[0] + HEADING_DELTAS[move][0], self.cell[1] + HEADING_DELTAS[move][1]

    def threatened(self, cell: tuple[int, int]) -> bool:
        """A lane cell with a mover on it or next to it (it may enter it this tick)."""
        r, c = cell
        if not (0 <= r < self.map.h and 0 <= c < self.map.w) or not self.map.lanes[r][c]:
            return False
        return any(abs(mr - r) + abs(mc - c) <= 1 for mr, mc in self.mover_cells())

    def blind_lane_entry(self, a: int) -> tuple[int, int] | None:
        """The cell action `a` enters if no sensor covers it and it is on a mover's lane."""
        cfg, m = self.cfg, self.map
        move, _ = action_effect(cfg.actions, cfg.turn_moves, self.heading, a)
        if move is None or move == self.heading:
            return None
        r, c = self.cell[0] + HEADING_DELTAS[move][0], self.cell[1] + HEADING_DELTAS[move][1]
        inside = 0 <= r < m.h and 0 <= c < m.w
        return (r, c) if inside and m.lanes[r][c] else None

    def hold_action(self, a: int) -> int:
        """Wait; with in-place turns only (absolute6), the turn toward the cell `a` enters."""
        cfg = self.cfg
        if cfg.actions == "relative5":
            return 4
        move, _ = action_effect(cfg.actions, cfg.turn_moves, self.heading, a)
        return 5 if (move - self.heading) % 4 == 3 else 4

    def guard_blind_move(self, guide: int | None) -> int | None:
        """The hybrid's `blind_moves` rule: a guided move into a lane cell (a mover patrol)
        that no sensor covers (a move other than forward) goes to the table (`table`), or
        every pose takes the move of least lane-safe cost to go (`avoid`), its own kept on
        ties, forward moves preferred among the others."""
        cfg, m = self.cfg, self.map
        (r, c), h = self.cell, self.heading
        if cfg.blind_moves == "table":
            blind = guide is not None and self.blind_lane_entry(guide) is not None
            return None if blind else guide
        # avoid and check: the move of least lane-safe cost to go
        options = []
        for a in range(self.num_actions):
            move, heading = action_effect(cfg.actions, cfg.turn_moves, h, a)
            if move is None:
                continue
            cell = (r + HEADING_DELTAS[move][0], c + HEADING_DELTAS[move][1])
            is_blind = self.blind_lane_entry(a) is not None
            if m.wall(*cell):
                continue
            penalty = blind_entry_penalty(m.h, m.w, cfg.blind_moves)
            total = 1.0 + (penalty if is_blind else 0.0) + m.lane_cost[cell][heading]
            options.append((total, move != h, a))
        if not options:
            return guide
        best = min(options)
        if guide is not None and any(o[2] == guide and o[0] == best[0] for o in options):
            return guide
        return best[2] if math.isfinite(best[0]) else None


@dataclass
class RefBatch:
    """B reference envs sharing one Q-table: one training tick as in `train.py`'s loop.

    `q` maps a state index to its list of action values (missing states are all zero). Every
    env acts and steps on its own; the tick's Q update is then applied jointly, averaging the
    targets of envs that share a `(state, action)` like the batched update (SPEC 7).
    `written` holds the `(state, action) -> value` entries the last tick's update wrote.
    """

    envs: list[RefEnv]
    # movers per env in the phase draws: the most of any scenario (the world pads to that many)
    num_movers: int = 0
    q: dict[int, list[float]] = field(default_factory=dict)
    written: dict[tuple[int, int], float] = field(default_factory=dict)

    @classmethod
    def build(
        cls,
        scenarios: Sequence[Scenario],
        num_envs: int,
        cfg: RefConfig,
        scenario_of_env: Sequence[int] | None = None,
        seed: int = 0,
    ) -> RefBatch:
        """Env i runs scenario `scenario_of_env[i]`, by default i mod len(scenarios) (the
        world's assignment); its draw keys are a `World(seed=seed)`'s."""
        maps = [RefMap(s, cfg) for s in scenarios]
        if scenario_of_env is None:
            scenario_of_env = [i % len(maps) for i in range(num_envs)]
        envs = [RefEnv(maps[k], cfg) for k in scenario_of_env]
        num_movers = max(len(s.movers) for s in scenarios)
        for i, env in enumerate(envs):
            env.key = counter_draws.env_key(seed, i)
            env.keys_advance = num_movers > 0
        return cls(envs, num_movers=num_movers)

    def row(self, state: int) -> list[float]:
        return self.q.get(state) or [0.0] * self.envs[0].num_actions

    def reset(self, phase_draws: PhaseDraws | None = None) -> None:
        """Reset every env; with random mover phases `phase_draws(n)` gives n envs' draws."""
        self._reset(self.envs, phase_draws)
        for env in self.envs:
            env.s = env.state()

    def _reset(self, envs: Sequence[RefEnv], phase_draws: PhaseDraws | None) -> None:
        """The auto-reset of SPEC 2, for the envs that finished this tick (in env order)."""
        cfg = self.envs[0].cfg
        draws = None
        if envs and cfg.mover_phase == "random" and self.num_movers:
            draws = phase_draws(len(envs))  # one call per tick, like the batched reset
        for j, env in enumerate(envs):
            env.reset(draws[j] if draws is not None else None)

    def step(self, actions: Sequence[int], phase_draws: PhaseDraws | None = None) -> list[dict]:
        """The world's tick alone on given actions (the bench's env-only baseline, the world
        tests): every env steps (`RefEnv.step`'s result per env), then the finished ones reset.
        No agent: the state index `RefEnv.s` is `reset`'s and `tick`'s, left alone here."""
        out = [env.step(a) for env, a in zip(self.envs, actions, strict=True)]
        finished = [res["terminated"] or res["truncated"] for res in out]
        self._reset([env for env, f in zip(self.envs, finished, strict=True) if f], phase_draws)
        return out

    def tick(
        self,
        epsilon: float,
        act_draws: Sequence[tuple[float, int]],
        phase_draws: PhaseDraws | None = None,
    ) -> list[Transition]:
        """Decide, step, reward, learn (jointly), auto-reset; one `Transition` per env."""
        eps32 = f32(epsilon)
        out: list[Transition] = []
        for env, (u, r) in zip(self.envs, act_draws, strict=True):
            s, before = env.s, env.cell
            action, guided, learn = env.decide(lambda s=s: self.row(s), u, r, eps32)
            res = env.step(action)
            rw = env.map.rewards
            crashed = res["collided"] or res["outcome"] == COLLISION
            if guided and env.cfg.agent == "hybrid" and env.cfg.reward in GUIDED_REWARD_SCHEMES:
                reward = rw["guided"]  # the report's guided ticks earn `guided` (SPEC 7)
            elif res["outcome"] == SUCCESS:
                reward = rw["goal"]
            elif crashed:
                reward = rw["collision"]
            else:
                reward = rw["step"]
            dist = env.map.goal_distance
            if dist is not None and not crashed:
                d0, d1 = dist[before[0]][before[1]], dist[env.cell[0]][env.cell[1]]
                reward = f32(reward + f32(d0 - f32(f32(env.cfg.gamma) * d1)))
            env.s = env.state()
            out.append(
                Transition(
                    action=action,
                    guided=guided,
                    learn=learn,
                    state=s,
                    reward=reward,
                    next_state=env.s,
                    **res,
                )
            )
        self.written = self.learn(out)
        finished = [env for env, t in zip(self.envs, out, strict=True) if t.done]
        self._reset(finished, phase_draws)
        for env in finished:
            env.s = env.state()
        return out

    def learn(self, transitions: Sequence[Transition]) -> dict[tuple[int, int], float]:
        """The tick's Q update; returns the new value of every `(state, action)` it wrote."""
        cfg = self.envs[0].cfg
        gamma32, alpha32 = f32(cfg.gamma), f32(cfg.alpha)
        sums: dict[tuple[int, int], list] = {}
        for t in transitions:  # targets from the table before this tick's update
            if not t.learn:
                continue
            boot = 0.0 if t.terminated else f32(gamma32 * max(self.row(t.next_state)))
            target = f32(t.reward + boot)
            acc = sums.setdefault((t.state, t.action), [0.0, 0])
            acc[0] = f32(acc[0] + target)  # summed in env order, like the batched update
            acc[1] += 1
        written = {}
        for (s, a), (total, count) in sums.items():
            row = self.q.setdefault(s, [0.0] * self.envs[0].num_actions)
            mean = f32(total / count)
            row[a] = f32(row[a] + f32(alpha32 * f32(mean - row[a])))
            written[(s, a)] = row[a]
        return written


def ref_config(cfg) -> RefConfig:
    """The reference settings of a composed hybridq config (its `agent` and `env` nodes)."""
    a, e = cfg.agent, cfg.env
    return RefConfig(
        agent=a.name,
        features=tuple(a.features),
        actions=a.actions,
        turn_moves=a.turn_moves,
        reward=a.reward,
        alpha=a.alpha,
        gamma=a.gamma,
        danger_threshold=a.danger_threshold,
        danger_source=a.get("danger_source", "any"),
        blind_moves=a.get("blind_moves", "take"),
        learn_guided=a.learn_guided,
        free_space=a.free_space,
        progress_bins=a.progress_bins,
        max_steps=e.max_steps,
        collision_ends_episode=e.collision_ends_episode,
        mover_phase=e.mover_phase,
    )
