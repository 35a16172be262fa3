"""Reward schemes (SPEC 6) and the batched per-tick reward lookup.

Every scenario gets one row of a `[S, 4]` float32 table whose columns are, in this order,
`REWARD_COLUMNS = ("step", "collision", "goal", "guided")`; a tick picks one column per env and
`compute_rewards` reads them all with a single gather.

Which column a tick earns, highest priority first:
  1. `guided` when the tick's action came from the A* guidance (SPEC 7: "guided ticks earn the
     guided reward"), whatever the outcome;
  2. `goal` when the outcome is SUCCESS;
  3. `collision` when the outcome is COLLISION or the agent collided without the episode ending
     (`collision_ends_episode: false`);
  4. `step` otherwise (RUNNING and TIMEOUT).
"""

from __future__ import annotations

from collections.abc import Iterable
from enum import StrEnum
from typing import Any

import torch

from hybridq.outcomes import COLLISION, SUCCESS

REWARD_SCHEMES: tuple[str, ...] = ("unit", "area", "unit_guided")
RewardScheme = StrEnum("RewardScheme", {s: s for s in REWARD_SCHEMES})  # typed config key
REWARD_COLUMNS: tuple[str, ...] = ("step", "collision", "goal", "guided")
STEP_COL, COLLISION_COL, GOAL_COL, GUIDED_COL = range(4)


def _check_scheme(scheme: str) -> None:
    if scheme not in REWARD_SCHEMES:
        raise ValueError(f"unknown reward scheme {scheme!r}; allowed: {', '.join(REWARD_SCHEMES)}")


def reward_values(scheme: str, height: int, width: int, occupied: int) -> dict[str, float]:
    """`{"step", "collision", "goal", "guided"}` rewards of `scheme` on an `height` x `width` map.

    `occupied` = static obstacle cells plus the goal (used by `area` only). Under `unit` a guided
    tick earns the step reward: the report's plain Q-learning has no guided ticks, and charging a
    guided move like any other move keeps returns comparable to (minus) step counts when a hybrid
    agent is run with `unit`.
    """
    _check_scheme(scheme)
    for name, v in (("height", height), ("width", width)):
        if int(v) != v or v < 1:
            raise ValueError(f"{name} must be a positive integer, got {v!r}")
    area = int(height) * int(width)
    if int(occupied) != occupied or not 0 <= occupied <= area:
        raise ValueError(f"occupied must be an integer in 0..{area}, got {occupied!r}")
    if scheme == "unit":
        return {"step": -1.0, "collision": -10.0, "goal": 20.0, "guided": -1.0}
    if scheme == "area":
        return {
            "step": float(-area + int(occupied)),
            "collision": float(-area),
            "goal": 0.0,
            "guided": 0.0,
        }
    return {"step": -1.0, "collision": -10.0, "goal": 0.0, "guided": 0.0}  # unit_guided


def _shape_and_occupied(item: Any) -> tuple[int, int, int]:
    # Accept `(height, width, occupied)` tuples or anything shaped like `scenario.Scenario`.
    if hasattr(item, "height") and hasattr(item, "width") and hasattr(item, "occupied"):
        return int(item.height), int(item.width), int(item.occupied)
    h, w, occ = item
    return int(h), int(w), int(occ)


def reward_table(scheme: str, scenarios: Iterable[Any]) -> torch.Tensor:
    """float32 `[S, 4]` rewards, one row per scenario, columns in `REWARD_COLUMNS` order.

    Each scenario is a `(height, width, occupied)` tuple or an object with those attributes
    (e.g. a `Scenario`).
    """
    _check_scheme(scheme)
    rows = []
    for item in scenarios:
        v = reward_values(scheme, *_shape_and_occupied(item))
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
    """Per-env rewards of one tick, float `[B]` (see the module docstring for the precedence).

    `table` from `reward_table`; `scenario_index` int `[B]` rows of it; `outcome` int `[B]` codes
    of `hybridq.outcomes`; `collided` bool `[B]` (also true for collisions that did not end the
    episode); `guided` bool `[B]`.
    """
    col = torch.where(collided | (outcome == COLLISION), COLLISION_COL, STEP_COL)
    col = torch.where(outcome == SUCCESS, GOAL_COL, col)
    col = torch.where(guided, GUIDED_COL, col)
    # one flat gather; 2-D advanced indexing stalled for ~7 ms with 2 threads at B=4096
    flat = torch.add(col, scenario_index, alpha=table.shape[1])
    return table.reshape(-1).index_select(0, flat)


__all__ = [
    "COLLISION_COL",
    "GOAL_COL",
    "GUIDED_COL",
    "REWARD_COLUMNS",
    "REWARD_SCHEMES",
    "STEP_COL",
    "compute_rewards",
    "reward_table",
    "reward_values",
]
