"""Tests for hybridq.learning.rewards and hybridq.world.outcomes (SPEC 6, 7)."""

from __future__ import annotations

from types import SimpleNamespace

import pytest
import torch

from hybridq.learning.rewards import (
    COLLISION_COL,
    GOAL_COL,
    GUIDED_COL,
    REWARD_COLUMNS,
    REWARD_SCHEMES,
    STEP_COL,
    compute_rewards,
    reward_table,
    reward_values,
)
from hybridq.world.outcomes import COLLISION, OUTCOME_NAMES, RUNNING, SUCCESS, TIMEOUT


def test_outcome_codes():
    assert (RUNNING, SUCCESS, COLLISION, TIMEOUT) == (0, 1, 2, 3)
    assert OUTCOME_NAMES[SUCCESS] == "success" and OUTCOME_NAMES[TIMEOUT] == "timeout"
    assert len(OUTCOME_NAMES) == 4


def test_reward_values_on_a_35x35_map():
    occupied = 201  # e.g. 200 machine cells + the goal
    assert reward_values("unit", 35, 35, occupied) == {
        "step": -1.0,
        "collision": -10.0,
        "goal": 20.0,
        "guided": -1.0,  # plain Q has no guided ticks; a guided move costs a step
    }
    assert reward_values("area", 35, 35, occupied) == {
        "step": -1225.0 + 201.0,
        "collision": -1225.0,
        "goal": 0.0,
        "guided": 0.0,
    }
    assert reward_values("unit_guided", 35, 35, occupied) == {
        "step": -1.0,
        "collision": -10.0,
        "goal": 0.0,
        "guided": 0.0,
    }


def test_unknown_scheme_and_bad_sizes():
    with pytest.raises(ValueError, match="unit, area, unit_guided, unit_safe, shaped"):
        reward_values("dense", 8, 8, 3)
    with pytest.raises(ValueError, match="unit, area, unit_guided, unit_safe, shaped"):
        reward_table("dense", [(8, 8, 3)])
    with pytest.raises(ValueError, match="occupied"):
        reward_values("area", 8, 8, 65)
    with pytest.raises(ValueError, match="max_steps"):
        reward_values("shaped", 8, 8, 3, max_steps=0)
    assert REWARD_SCHEMES == ("unit", "area", "unit_guided", "unit_safe", "shaped")


def test_reward_table_rows_and_column_order():
    assert REWARD_COLUMNS == ("step", "collision", "goal", "guided")
    assert (STEP_COL, COLLISION_COL, GOAL_COL, GUIDED_COL) == (0, 1, 2, 3)
    scen = SimpleNamespace(height=8, width=8, occupied=9)  # e.g. a Scenario
    table = reward_table("area", [(35, 35, 201), scen, (5, 16, 1)])
    assert table.dtype == torch.float32 and table.shape == (3, 4)
    assert table.tolist() == [
        [-1024.0, -1225.0, 0.0, 0.0],
        [-55.0, -64.0, 0.0, 0.0],
        [-79.0, -80.0, 0.0, 0.0],
    ]
    assert reward_table("unit", [(8, 8, 9)]).tolist() == [[-1.0, -10.0, 20.0, -1.0]]


def test_compute_rewards_for_each_outcome_and_guided():
    table = reward_table("area", [(35, 35, 201), (8, 8, 9)])
    cases = [
        # scenario, outcome, collided, guided, expected
        (0, RUNNING, False, False, -1024.0),  # step
        (0, SUCCESS, False, False, 0.0),  # goal
        (0, COLLISION, True, False, -1225.0),  # collision
        (0, TIMEOUT, False, False, -1024.0),  # timeout ticks earn the step reward
        (1, RUNNING, True, False, -64.0),  # collision that does not end the episode
        (1, RUNNING, False, True, 0.0),  # guided
        (1, SUCCESS, False, True, 0.0),  # guided wins whatever the outcome
        (1, COLLISION, True, True, 0.0),
        (1, RUNNING, False, False, -55.0),
        (1, TIMEOUT, False, False, -55.0),
    ]
    sc, out, col, gd, exp = zip(*cases, strict=True)
    r = compute_rewards(
        table, torch.tensor(sc), torch.tensor(out), torch.tensor(col), torch.tensor(gd)
    )
    assert r.dtype == torch.float32 and r.tolist() == list(exp)

    unit = reward_table("unit", [(8, 8, 9)])
    z = torch.zeros(5, dtype=torch.long)
    r = compute_rewards(
        unit,
        z,
        torch.tensor([RUNNING, SUCCESS, COLLISION, TIMEOUT, RUNNING]),
        torch.tensor([False, False, True, False, False]),
        torch.tensor([False, False, False, False, True]),
    )
    assert r.tolist() == [-1.0, 20.0, -10.0, -1.0, -1.0]


def test_collision_outcome_without_collided_flag_still_earns_collision():
    table = reward_table("unit_guided", [(8, 8, 9)])
    r = compute_rewards(
        table,
        torch.zeros(1, dtype=torch.long),
        torch.tensor([COLLISION]),
        torch.tensor([False]),
        torch.tensor([False]),
    )
    assert r.tolist() == [-10.0]
