"""Reward schemes (SPEC 6) and the batched per-tick reward.

Every scenario gets one row of a `[S, 4]` float32 table whose columns are, in this order,
`REWARD_COLUMNS = ("step", "collision", "goal", "guided")`; a tick picks one column per env and
`Rewards.__call__` reads them all with a single gather.

Schemes:
- the report's: `unit` (step -1, collision -10, goal +20), `area` (step -(H*W) + occupied,
  collision -(H*W), goal 0, guided 0) and `unit_guided` (step -1, collision -10, goal 0,
  guided 0). Under all three a collision costs less than a long route, so crashing early is the
  optimum of the problem they pose; they stay for the report's experiments.
- `unit_safe`: step -1, collision -(max_steps + 1), goal +20. Reaching the goal beats crashing
  on any route (a route costs at most max_steps); no map knowledge: plain `q`'s default.
- `shaped`: `unit_safe`'s step and collision costs plus potential-based shaping on the BFS
  distance d to the goal (Ng, Harada & Russell 1999): a step earns -1 + d(s) - gamma * d(s'),
  so a step along a shortest route earns (1 - gamma) * (d(s) - 1) and a wait or detour costs
  what it adds; the goal tick earns -1 + d(s) (d(goal) = 0). A collision earns -(max_steps + 1)
  and no shaping term, so it never pays a distance bonus. The table then learns the *extra*
  cost of an action (near a mover, say), which does not depend on where the robot is. The
  hybrid's and regions' default.

Which column a tick earns, highest priority first:
  1. `guided` when the tick's action came from the A* guidance and the scheme has a guided
     reward (`unit`, `area`, `unit_guided`; SPEC 7: "guided ticks earn the guided reward"),
     whatever the outcome;
  2. `goal` when the outcome is SUCCESS;
  3. `collision` when the outcome is COLLISION or the agent collided without the episode ending
     (`collision_ends_episode: false`);
  4. `step` otherwise (RUNNING and TIMEOUT).
Then, under `shaped`, every tick but a collision adds its shaping term.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
import torch

from hybridq.learning.choices import REWARD_SCHEMES
from hybridq.world.outcomes import COLLISION, SUCCESS

# Schemes with a reward of their own for guided ticks (the report's); the others charge a guided
# tick like any other, so a guided move into a mover costs a collision.
GUIDED_REWARD_SCHEMES: tuple[str, ...] = ("unit", "area", "unit_guided")
SHAPED_SCHEMES: tuple[str, ...] = ("shaped",)
REWARD_COLUMNS: tuple[str, ...] = ("step", "collision", "goal", "guided")
STEP_COL, COLLISION_COL, GOAL_COL, GUIDED_COL = range(4)


def _check_scheme(scheme: str) -> None:
    if scheme not in REWARD_SCHEMES:
        raise ValueError(f"unknown reward scheme {scheme!r}; allowed: {', '.join(REWARD_SCHEMES)}")


def reward_values(
    scheme: str, height: int, width: int, occupied: int, max_steps: int | None = None
) -> dict[str, float]:
    """`{"step", "collision", "goal", "guided"}` rewards of `scheme` on an `height` x `width` map.

    `occupied` = static obstacle cells plus the goal (used by `area` only); `max_steps` (None:
    4 * H * W, the world's default) sets the collision penalty of `unit_safe` and `shaped`.
    Under `unit` a guided tick earns the step reward: the report's plain Q-learning has no
    guided ticks, and charging a guided move like any other move keeps returns comparable to
    (minus) step counts when a hybrid agent is run with `unit`. Under `shaped` the goal column
    is a step's -1: the shaping term d(s) - gamma * d(goal) = d(s) pays back the distance.
    """
    _check_scheme(scheme)
    for name, v in (("height", height), ("width", width)):
        if int(v) != v or v < 1:
            raise ValueError(f"{name} must be a positive integer, got {v!r}")
    area = int(height) * int(width)
    if int(occupied) != occupied or not 0 <= occupied <= area:
        raise ValueError(f"occupied must be an integer in 0..{area}, got {occupied!r}")
    if max_steps is None:
        max_steps = 4 * area
    if int(max_steps) != max_steps or max_steps < 1:
        raise ValueError(f"max_steps must be a positive integer, got {max_steps!r}")
    if scheme == "unit":
        return {"step": -1.0, "collision": -10.0, "goal": 20.0, "guided": -1.0}
    if scheme == "area":
        return {
            "step": float(-area + int(occupied)),
            "collision": float(-area),
            "goal": 0.0,
            "guided": 0.0,
        }
    if scheme == "unit_guided":
        return {"step": -1.0, "collision": -10.0, "goal": 0.0, "guided": 0.0}
    crash = -float(int(max_steps) + 1)  # worse than any route, which ends by max_steps
    goal = 20.0 if scheme == "unit_safe" else -1.0
    return {"step": -1.0, "collision": crash, "goal": goal, "guided": -1.0}


def _shape_and_occupied(item: Any) -> tuple[int, int, int]:
    # Accept `(height, width, occupied)` tuples or anything shaped like `scenario.Scenario`.
    if hasattr(item, "height") and hasattr(item, "width") and hasattr(item, "occupied"):
        return int(item.height), int(item.width), int(item.occupied)
    h, w, occ = item
    return int(h), int(w), int(occ)


def reward_table(
    scheme: str, scenarios: Iterable[Any], max_steps: Sequence[int] | None = None
) -> torch.Tensor:
    """float32 `[S, 4]` rewards, one row per scenario, columns in `REWARD_COLUMNS` order.

    Each scenario is a `(height, width, occupied)` tuple or an object with those attributes
    (e.g. a `Scenario`); `max_steps` gives each scenario's episode limit (None: 4 * H * W).
    """
    _check_scheme(scheme)
    rows = []
    items = list(scenarios)
    limits = [None] * len(items) if max_steps is None else [int(m) for m in max_steps]
    if len(limits) != len(items):
        raise ValueError(f"{len(limits)} max_steps for {len(items)} scenarios")
    for item, limit in zip(items, limits, strict=True):
        v = reward_values(scheme, *_shape_and_occupied(item), max_steps=limit)
        rows.append([v[c] for c in REWARD_COLUMNS])
    if not rows:
        raise ValueError("reward_table needs at least one scenario")
    return torch.tensor(rows, dtype=torch.float32)


def compute_rewards(
    table: torch.Tensor,
    scenario_index: torch.Tensor,
    outcome: torch.Tensor,
    collided: torch.Tensor,
    guided: torch.Tensor,
) -> torch.Tensor:
    """Per-env table rewards of one tick, float `[B]` (module docstring: the precedence).

    `table` from `reward_table`; `scenario_index` int `[B]` rows of it; `outcome` int `[B]` codes
    of `hybridq.world.outcomes`; `collided` bool `[B]` (also true for collisions that did not end
    the episode); `guided` bool `[B]`: ticks that earn the `guided` column.
    """
    col = torch.where(collided | (outcome == COLLISION), COLLISION_COL, STEP_COL)
    col = torch.where(outcome == SUCCESS, GOAL_COL, col)
    col = torch.where(guided, GUIDED_COL, col)
    # one flat gather; 2-D advanced indexing stalled for ~7 ms with 2 threads at B=4096
    flat = torch.add(col, scenario_index, alpha=table.shape[1])
    return table.reshape(-1).index_select(0, flat)


class RewardTables(NamedTuple):
    """A `Rewards` as the compiled tick reads it (numpy, float32)."""

    table: np.ndarray  # [S * columns]: `Rewards.table` flat, one row per scenario
    columns: int  # len(REWARD_COLUMNS)
    potential: np.ndarray  # [S * F] shaping potential per frame cell (empty: no shaping)
    gamma: np.float32  # discount of the shaping term
    guided_column: bool  # guided ticks earn the `guided` column


@dataclass(frozen=True)
class Rewards:
    """A run's reward scheme, baked: what a tick earns, for both tick backends.

    `table` float32 `[S, 4]` (`reward_table`); `potential` float32 `[S * F]` per frame cell, the
    BFS distance to the goal (`World.goal_distance`) for shaped schemes, else None; `gamma` the
    discount of the shaping term (the agent's); `guided_column` whether guided ticks earn the
    `guided` column.
    """

    scheme: str
    table: torch.Tensor
    potential: torch.Tensor | None
    gamma: float
    guided_column: bool

    def __call__(
        self,
        scenario_index: torch.Tensor,
        outcome: torch.Tensor,
        collided: torch.Tensor,
        guided: torch.Tensor,
        at: torch.Tensor,
        next_at: torch.Tensor,
    ) -> torch.Tensor:
        """float32 `[B]` rewards of one tick: `at`/`next_at` are the flat frame indices (frame
        offset + cell) of each env's cell before and after the tick (before any reset)."""
        no = torch.zeros_like(guided)
        r = compute_rewards(
            self.table, scenario_index, outcome, collided, guided if self.guided_column else no
        )
        if self.potential is None:
            return r
        # float32 throughout, in this order: the fused kernel and the reference round alike
        gamma = torch.tensor(self.gamma, dtype=torch.float32)
        shaping = self.potential[at] - gamma * self.potential[next_at]
        crashed = collided | (outcome == COLLISION)
        return r + torch.where(crashed, torch.zeros_like(shaping), shaping)

    def kernel_tables(self) -> RewardTables:
        """This scheme's tables for the fused tick (`learning/fused_tick.py`)."""
        potential = np.zeros(0, np.float32) if self.potential is None else self.potential.numpy()
        return RewardTables(
            table=np.ascontiguousarray(self.table.to(torch.float32).reshape(-1).numpy()),
            columns=len(REWARD_COLUMNS),
            potential=np.ascontiguousarray(potential),
            gamma=np.float32(self.gamma),
            guided_column=bool(self.guided_column),
        )


def build_rewards(
    scheme: str, scenarios: Sequence[Any], max_steps: Sequence[int], potential: torch.Tensor,
    gamma: float,
) -> Rewards:  # fmt: skip
    """`Rewards` of `scheme` for a world's scenarios (their `max_steps`, the world's
    `goal_distance` as the potential) and the agent's discount `gamma`."""
    table = reward_table(scheme, scenarios, max_steps)
    shaped = scheme in SHAPED_SCHEMES
    return Rewards(
        scheme,
        table,
        potential.to(torch.float32) if shaped else None,
        float(gamma),
        scheme in GUIDED_REWARD_SCHEMES,
    )


__all__ = [
    "COLLISION_COL",
    "GOAL_COL",
    "GUIDED_COL",
    "GUIDED_REWARD_SCHEMES",
    "REWARD_COLUMNS",
    "REWARD_SCHEMES",
    "SHAPED_SCHEMES",
    "RewardTables",
    "Rewards",
    "build_rewards",
    "STEP_COL",
    "compute_rewards",
    "reward_table",
    "reward_values",
]
