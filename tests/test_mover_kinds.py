"""The mover kinds (`maps/movers.py`, `world/movers.py`): each kind's compiled rule against its
plain-Python twin tick by tick on both backends, the walker's area, the draws at 1 and 2
threads, and the predictions that know "will" from "may"."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from hybridq.maps import counter_draws
from hybridq.maps.movers import RandomWalker
from hybridq.maps.scenario import MapError, make_scenario
from hybridq.world.batched import World
from tests.test_world import both_backends, grid, make_world, step

WALKER = {"kind": "random_walk", "cell": [2, 3], "area": [1, 1, 4, 5]}
PAUSING = {"kind": "pausing", "cell": [0, 2], "axis": "h", "patrol": [1, 6], "pause": 0.4}
SLOW = {"kind": "shuttle", "cell": [5, 0], "axis": "v", "patrol": [2, 5], "period": 3}


def kinds_scenario(movers=(WALKER, PAUSING, SLOW), obstacles=((2, 2), (3, 4))):
    return make_scenario(grid(6, 7, obstacles), (5, 6), (0, 0), movers=list(movers))


def random_actions(n: int, envs: int, seed: int) -> list[list[int]]:
    rng = np.random.default_rng(seed)
    return rng.integers(0, 5, size=(n, envs)).tolist()


@both_backends
@pytest.mark.parametrize("phase", ["random", "fixed"])
def test_every_kind_matches_its_plain_python_twin_tick_by_tick(backend, phase):
    """World (both backends) and the reference agree on every tick's result and state, with
    walkers, pausing and slow movers, over many auto-resets (the draws follow the keys)."""
    world, _ = make_world(backend, kinds_scenario(), 8, mover_phase=phase, seed=7, max_steps=12)
    for acts in random_actions(200, 8, seed=1):
        step(world, *acts)


def test_walker_never_leaves_its_area_or_enters_a_wall():
    scen = kinds_scenario()
    walker = scen.movers[0]
    assert isinstance(walker, RandomWalker)
    r0, c0, r1, c1 = walker.area
    assert all(r0 <= r <= r1 and c0 <= c <= c1 and not scen.blocked[r, c] for r, c in walker.cells)
    world = World([scen], 64, seed=3, max_steps=50)
    world.reset()
    seen = set()
    for acts in random_actions(300, 64, seed=2):
        res = world.step(torch.tensor(acts))
        cells = world.mover_cells(world.state)[:, 0]
        r, c = world.row_col(cells)
        for rr, cc in zip(r.tolist(), c.tolist(), strict=True):
            assert r0 <= rr <= r1 and c0 <= cc <= c1 and not scen.blocked[rr, cc]
            seen.add((rr, cc))
        del res
    assert seen == set(walker.cells)  # it does reach every cell of its area


def test_walker_moves_are_uniform_among_stay_and_free_neighbours():
    """From a cell with k free neighbours each of the k + 1 choices comes up ~1/(k + 1)."""
    walker = kinds_scenario().movers[0]
    at = walker.cells.index((1, 2))  # neighbours (1, 1), (1, 3); (2, 2) is an obstacle; (0, 2) out
    options = walker.choices(at)
    assert [walker.cells[j] for j in options] == [(1, 2), (1, 3), (1, 1)]
    counts = {j: 0 for j in options}
    for t in range(6000):
        nxt, _, _ = walker.step((at, 1, 0), counter_draws.tick_draw(11, t, 0))
        counts[nxt] += 1
    assert all(1800 < v < 2200 for v in counts.values()), counts


def test_pause_and_period():
    """A pausing shuttle stays on about `pause` of its moving ticks; a period-3 shuttle moves on
    every third tick, deterministically."""
    scen = kinds_scenario()
    pausing, slow = scen.movers[1], scen.movers[2]
    assert not pausing.deterministic and slow.deterministic and slow.cycle_length == 18
    stays = sum(
        pausing.step((2, 1, 0), counter_draws.tick_draw(5, t, 1))[0] == 2 for t in range(5000)
    )
    assert 1800 < stays < 2200  # pause 0.4
    state, cells = slow.start_state(), []
    for _ in range(7):
        state = slow.step(state)
        cells.append(slow.cells[state[0]])
    # it moves on its first tick (from an end, it turns), then waits two
    assert cells == [(4, 0), (4, 0), (4, 0), (3, 0), (3, 0), (3, 0), (2, 0)]


def _trajectory(threads: int) -> list:
    torch.set_num_threads(threads)
    world = World([kinds_scenario()], 256, seed=5, max_steps=30)
    world.reset()
    out = []
    for acts in random_actions(120, 256, seed=4):
        world.step(torch.tensor(acts))
        out.append(world.mover_cells(world.state).clone())
    return out


def test_same_seed_same_walker_trajectories_at_one_and_two_threads():
    before = torch.get_num_threads()
    try:
        one, two = _trajectory(1), _trajectory(2)
    finally:
        torch.set_num_threads(before)
    assert all(torch.equal(a, b) for a, b in zip(one, two, strict=True))
    other = World([kinds_scenario()], 256, seed=6, max_steps=30)
    other.reset()
    other.step(torch.zeros(256, dtype=torch.int64))
    assert not torch.equal(other.mover_cells(other.state), one[0])


def test_world_seed_replays_the_draws_and_reset_moves_on():
    world = World([kinds_scenario()], 4, seed=9)
    world.reset()
    first = world.state.draw_key.clone()
    world.reset()
    assert not torch.equal(world.state.draw_key, first)  # a reset takes the next key
    world.seed(9)
    world.reset()
    assert torch.equal(world.state.draw_key, first)
    want = [counter_draws.as_signed(counter_draws.next_key(counter_draws.env_key(9, b)))
            for b in range(4)]  # fmt: skip
    assert first.tolist() == want


@both_backends
def test_mover_ahead_says_may_where_a_draw_decides(backend):
    """A walker beside the cell ahead may step onto it: 3; a shuttle certain to: 1."""
    walker = {"kind": "random_walk", "cell": [0, 2], "area": [0, 2, 0, 4]}
    scen = make_scenario(grid(3, 5), (1, 0), (2, 4), movers=[walker])
    world = World([scen], 1, backend=backend, mover_phase="fixed", predict_ahead=True)
    assert world.stochastic and world.feature_radices()["mover_ahead"] == 4
    obs = world.reset()
    # robot at (1, 0) facing east: the cell ahead (1, 1) is next to the walker at (0, 2)? no:
    # (0, 2) is two steps from (1, 1), so nothing is near
    assert int(obs.mover_ahead[0]) == 0
    world.state.cell[:] = (1 + 3) * world.frame_width + (2 + 3)  # robot at (1, 2), facing east
    world.state.heading[:] = 1  # north: the cell ahead is (0, 2), the walker's cell
    assert int(world.observation().mover_ahead[0]) == 3  # it may stay there, or step away
    shuttle = {"cell": [0, 2], "axis": "h", "patrol": [2, 4], "direction": 1}
    det = World([make_scenario(grid(3, 5), (1, 0), (2, 4), movers=[shuttle])], 1,
                backend=backend, mover_phase="fixed", predict_ahead=True)  # fmt: skip
    assert not det.stochastic and det.feature_radices()["mover_ahead"] == 3
    det.reset()
    det.state.cell[:] = (1 + 3) * det.frame_width + (3 + 3)  # robot at (1, 3), facing north
    det.state.heading[:] = 1
    assert int(det.observation().mover_ahead[0]) == 1  # it steps to (0, 3) for sure


def test_bad_kind_configs_are_one_line_errors():
    for spec, words in (
        ({"kind": "random_walk", "cell": [2, 3], "area": [1, 4, 4, 5]}, "outside its area"),
        ({"kind": "random_walk", "cell": [0, 0], "area": [0, 0, 0, 0]}, "never move"),
        ({"kind": "random_walk", "cell": [2, 3], "area": [1, 1, 9, 5]}, "not a box inside"),
        ({"kind": "pausing", "cell": [0, 2], "axis": "h", "pause": 0.0}, "pause > 0"),
        ({"kind": "pausing", "cell": [0, 2], "axis": "h", "pause": 1.5}, "pause must be"),
        ({"kind": "shuttle", "cell": [0, 2], "axis": "h", "period": 0}, "period must be"),
        ({"kind": "teleport", "cell": [0, 2]}, "kind must be one of"),
    ):
        with pytest.raises(MapError, match=words) as info:
            make_scenario(grid(6, 7), (5, 6), (0, 0), movers=[spec], source="x.yaml")
        assert "x.yaml: mover 0" in str(info.value) and "\n" not in str(info.value)


def test_a_plain_shuttle_keeps_its_fingerprint_repr():
    scen = make_scenario(grid(3, 5), (1, 0), (2, 4), movers=[{"cell": [0, 2], "axis": "h"}])
    assert repr(scen.movers[0]) == "Mover(axis='h', fixed=0, lo=0, hi=4, start=2, direction=1)"


def test_walkers_run_reports_the_hindsight_yardstick(tmp_path):
    """A run on dynamic35_walkers: eval.json's feasible_rate and success among the feasible
    episodes (the hindsight search on the replayed walker trajectories), no loop cut (a
    repeated state is no loop where movers draw), and optima no shorter than the static
    route's 64 steps."""
    import json

    from hybridq.config.schema import compose_config
    from hybridq.train import train

    cfg = compose_config(
        ["env=dynamic35_walkers", "agent=hybrid", "agent.episodes=1500", "num_envs=64",
         "eval_episodes=40", "progress_bar=false", "plots=false"]
    )  # fmt: skip
    train(cfg, tmp_path)
    result = json.loads((tmp_path / "eval.json").read_text())
    assert 0 < result["feasible_rate"] <= 1 and result["cut_rule"] == "off"
    optima = [v for v in result["optimal_steps_per_episode"] if v > 0]
    assert len(optima) == round(40 * result["feasible_rate"]) and min(optima) >= 64
    feasible = [
        o for o, v in zip(result["outcome_per_episode"], result["optimal_steps_per_episode"],
                          strict=True) if v > 0
    ]  # fmt: skip
    assert result["success_feasible"] == feasible.count("success") / len(feasible)


LOOP_ROUND = {"kind": "loop", "cell": [1, 1], "waypoints": [[1, 1], [1, 5], [4, 5], [4, 1]]}
LOOP_BACK = {**LOOP_ROUND, "cell": [4, 3], "direction": -1, "pause": 0.3, "period": 2}


def test_loop_walks_its_closed_route():
    """Round the 4x5 ring of corners (1, 1), (1, 5), (4, 5), (4, 1): 14 cells in order, one a
    tick, back where it started after 14 ticks; the other way round against the order."""
    scen = make_scenario(grid(6, 7), (5, 6), (0, 0), movers=[LOOP_ROUND])
    loop = scen.movers[0]
    assert len(loop.cells) == 14 and loop.cells[:6] == (
        (1, 1),
        (1, 2),
        (1, 3),
        (1, 4),
        (1, 5),
        (2, 5),
    )
    assert loop.deterministic and loop.cycle_length == 14 and loop.shape.kind == "path"
    state, seen = loop.start_state(), []
    for _ in range(14):
        state = loop.step(state)
        seen.append(loop.cells[state[0]])
    assert seen[-1] == (1, 1) and len(set(seen)) == 14
    assert loop.step((0, -1, 0)) == (13, -1, 0) and loop.cells[13] == (2, 1)
    assert loop.cell_axes[0] == 3 and loop.cell_axes[1] == 1 and loop.cell_axes[6] == 2


@both_backends
def test_loops_match_their_plain_python_twin_tick_by_tick(backend):
    scen = make_scenario(
        grid(6, 7, [(2, 2), (3, 3)]), (5, 6), (0, 0), movers=[LOOP_ROUND, LOOP_BACK, WALKER]
    )
    for phase in ("random", "fixed"):
        world, _ = make_world(backend, scen, 8, mover_phase=phase, seed=2, max_steps=15)
        for acts in random_actions(150, 8, seed=3):
            step(world, *acts)


def test_bad_loop_configs_are_one_line_errors():
    for spec, words in (
        ({**LOOP_ROUND, "waypoints": [[1, 1], [2, 5]]}, "not on one row or column"),
        ({**LOOP_ROUND, "waypoints": [[1, 1]]}, "at least two corners"),
        ({**LOOP_ROUND, "cell": [3, 3]}, "not on its route"),
        ({**LOOP_ROUND, "waypoints": [[1, 1], [1, 5], [1, 3]]}, "visits a cell twice"),
    ):
        with pytest.raises(MapError, match=words):
            make_scenario(grid(6, 7), (5, 6), (0, 0), movers=[spec])
    with pytest.raises(MapError, match="wall or obstacle at"):
        make_scenario(grid(6, 7, [(1, 3)]), (5, 6), (0, 0), movers=[LOOP_ROUND])


def test_generated_worlds_mix_the_kinds_and_keep_shuttle_worlds_as_they_were():
    """`mover_kinds` weights: shuttle-only worlds are the worlds of before (the kinds draw from
    a stream of their own); a mix turns placed shuttles into every kind, each a valid mover
    (make_scenario checks it) that keeps off the start and the goal."""
    from collections import Counter

    from hybridq.world.generator import generate_scenarios

    plain = generate_scenarios(40, seed=3)
    only = generate_scenarios(40, seed=3, mover_kinds={"shuttle": 1.0, "loop": 0.0})
    assert [repr(s.movers) for s in plain] == [repr(s.movers) for s in only]
    mixed = generate_scenarios(
        40, seed=3, mover_kinds={"shuttle": 1, "pausing": 1, "random_walk": 1, "loop": 1}
    )
    assert [s.blocked.tolist() for s in mixed] == [s.blocked.tolist() for s in plain]
    kinds = Counter(mv.kind for s in mixed for mv in s.movers)
    assert set(kinds) == {"shuttle", "pausing", "random_walk", "loop"} and min(kinds.values()) > 5
    for s in mixed:
        for mv in s.movers:
            assert s.start not in mv.cells and all(s.is_free(c) for c in mv.cells)


def test_mover_kinds_weights_are_checked():
    from hybridq.config.schema import ConfigError, compose_config, validate

    with pytest.raises(ConfigError, match="env.mover_kinds.loop: -1"):
        validate(compose_config(["env=generated", "env.mover_kinds.loop=-1"]))
    none = [f"env.mover_kinds.{k}=0" for k in ("shuttle", "pausing", "random_walk", "loop")]
    with pytest.raises(ConfigError, match="env.mover_kinds: give one kind a weight"):
        validate(compose_config(["env=generated", *none]))


def test_generated_movers_turned_along_the_route_run_along_it():
    """`mover_along`: a turned mover patrols along the A* route through its cell (the route
    runs that way there; at a corner of the route, along one of its legs), off the start and
    the goal."""
    from hybridq.planning.astar import astar
    from hybridq.world.generator import generate_scenarios

    plain = generate_scenarios(30, seed=4)
    turned = generate_scenarios(30, seed=4, mover_along=1.0)
    changed, along = 0, 0
    for a, b in zip(plain, turned, strict=True):
        path = set(astar(b.blocked, b.start, b.goal))
        for m0, m1 in zip(a.movers, b.movers, strict=True):
            assert b.start not in m1.cells and b.goal not in m1.cells
            if m1.axis != m0.axis:
                changed += 1
                along += len(set(m1.cells) & path) >= 2  # it runs along the route
    assert changed > 20 and along >= 0.8 * changed
