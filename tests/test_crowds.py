"""Movers in formations (world/formations.py), the generated worlds that have them, and the
held-out crowd cases (hybridq/crowds.py, conf/env/crowd_*.yaml)."""

from __future__ import annotations

import numpy as np
import pytest

from hybridq import crowds
from hybridq.config.schema import ConfigError, compose_config, validate
from hybridq.maps.scenario import make_scenario
from hybridq.planning.astar import astar
from hybridq.world.env_configs import load_env
from hybridq.world.formations import formation_movers
from hybridq.world.generator import generate_scenarios, passable


def _cells(m: dict) -> list[tuple[int, int]]:
    (r, c), (lo, hi) = m["cell"], m["patrol"]
    return [(r, t) if m["axis"] == "h" else (t, c) for t in range(lo, hi + 1)]


OPEN = np.zeros((15, 30), dtype=bool)
START, GOAL = (7, 0), (7, 29)  # the route runs east along row 7


def test_a_pack_is_parallel_lanes_across_consecutive_route_cells():
    movers = formation_movers(OPEN, START, GOAL, ["pack"], seed=3)
    assert 2 <= len(movers) <= 3
    cols = sorted(m["cell"][1] for m in movers)
    assert cols == list(range(cols[0], cols[0] + len(movers)))  # side by side
    spans = {tuple(m["patrol"]) for m in movers}
    assert len(spans) == 1 and all(m["axis"] == "v" for m in movers)  # one span, across
    lo, hi = spans.pop()
    assert hi - lo >= 2 and lo <= 7 <= hi  # 3 cells or more, over the route


def test_head_on_lies_on_the_route_and_long_crossings_cross_it():
    path = set(astar(OPEN, START, GOAL))
    (head_on,) = formation_movers(OPEN, START, GOAL, ["head_on"], seed=1)
    assert head_on["axis"] == "h" and 3 <= len(_cells(head_on)) <= 8
    assert set(_cells(head_on)) <= path
    (long,) = formation_movers(OPEN, START, GOAL, ["long"], seed=1)
    assert long["axis"] == "v" and len(_cells(long)) == 13  # 6 cells each way
    assert len(set(_cells(long)) & path) == 1


def test_formations_keep_off_each_other_the_start_and_the_goal():
    movers = formation_movers(OPEN, START, GOAL, ["pack", "head_on", "long"] * 3, seed=0)
    cells = [c for m in movers for c in _cells(m)]
    assert len(cells) == len(set(cells))
    near_start = {(START[0] + dr, START[1] + dc) for dr in (-1, 0, 1) for dc in (-1, 0, 1)}
    assert not set(cells) & (near_start | {GOAL})
    make_scenario(OPEN, START, GOAL, movers=movers)  # valid movers
    with pytest.raises(ValueError, match="unknown formation"):
        formation_movers(OPEN, START, GOAL, ["wall"])


def test_passable_finds_a_pack_that_walls_a_corridor_off():
    # a corridor 2 cells wide, crossed by two 2-cell shuttles side by side: in the phases where
    # they move together, every cell of the crossing is taken on every tick, for good
    blocked = np.ones((4, 12), dtype=bool)
    blocked[1:3, :] = False
    pack = [
        {"cell": [1, 5], "axis": "v", "direction": 1, "patrol": [1, 2]},
        {"cell": [1, 6], "axis": "v", "direction": 1, "patrol": [1, 2]},
    ]
    scenario = make_scenario(blocked, (1, 0), (1, 11), movers=pack)
    share = passable(scenario, episodes=64)
    assert 0 < share < 1
    alone = make_scenario(blocked, (1, 0), (1, 11), movers=pack[:1])
    assert passable(alone, episodes=64) == 1.0


def test_generated_worlds_with_formations():
    plain = generate_scenarios(20, seed=3)
    mixed = generate_scenarios(20, seed=3, formations=0.5)
    changed = [i for i in range(20) if plain[i].movers != mixed[i].movers]
    assert 0 < len(changed) < 20
    for i in range(20):  # the maps, starts and goals are the same; only movers change
        assert (plain[i].blocked == mixed[i].blocked).all() and plain[i].goal == mixed[i].goal
    for i in changed:
        assert all(type(m).__name__ == "Mover" and m.pause == 0 for m in mixed[i].movers)
        assert passable(mixed[i], episodes=32) == 1.0
    again = generate_scenarios(20, seed=3, formations=0.0)
    assert [(s.name, s.movers) for s in again] == [(s.name, s.movers) for s in plain]


def test_formations_key_is_checked():
    validate(compose_config(["env=generated", "env.formations=0.3"]))
    with pytest.raises(ConfigError, match="env.formations"):
        validate(compose_config(["env=generated", "env.formations=1.5"]))


def test_the_shipped_crowd_cases_are_what_the_builder_makes(capsys):
    assert crowds.main(["--check"]) == 0


@pytest.mark.parametrize("case", crowds.CASES, ids=lambda c: c.name)
def test_each_crowd_case_loads_and_every_phase_is_passable(case):
    (scenario,) = load_env(f"crowd_{case.name}")
    assert len(scenario.movers) >= 6
    assert passable(scenario, episodes=200) == 1.0
    steps = len(astar(scenario.blocked, scenario.start, scenario.goal)) - 1
    assert abs(steps - case.route) <= 0.3 * case.route
