"""The learning design: shaped rewards, blind moves, threats, lane_ahead, movers across routes.

Small hand-built worlds with exact expected values; the batched/fused/reference equivalence of
the same rules is in test_fused.py and test_reference.py.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from hybridq.config.build import build as build_components
from hybridq.config.schema import compose_config
from hybridq.evaluate import evaluate
from hybridq.learning.qtable import QTable
from hybridq.learning.rewards import build_rewards, reward_values
from hybridq.maps.scenario import HEADING_DELTAS, make_scenario
from hybridq.planning.astar import astar
from hybridq.world.batched import World
from hybridq.world.env_configs import load_env
from hybridq.world.frame import action_tables
from hybridq.world.generator import movers_across_route
from hybridq.world.outcomes import COLLISION, RUNNING, SUCCESS
from hybridq.world.state import Observation
from tests.test_agents import act, build, frame_cell, grid, place

EAST, NORTH, WEST, SOUTH = range(4)
FORWARD, BACKWARD, TURN_LEFT, TURN_RIGHT, WAIT = range(5)
COMPACT = ["heading", "sensors", "prev_sensors", "path_heading", "lane_ahead"]


def f32(x: float) -> float:
    return float(np.float32(x))


# ------------------------------------------------------------------------------------------------
# rewards


def test_unit_safe_and_shaped_values():
    # a crash costs more than any route: a route ends by max_steps
    assert reward_values("unit_safe", 6, 7, 5) == {
        "step": -1.0,
        "collision": -169.0,
        "goal": 20.0,
        "guided": -1.0,
    }
    assert reward_values("shaped", 6, 7, 5, max_steps=30)["collision"] == -31.0
    assert reward_values("shaped", 6, 7, 5)["goal"] == -1.0  # the goal tick is a step


def test_shaped_rewards_on_a_corridor_by_hand():
    """1x6 corridor, start (0, 0) east, goal (0, 5): d = 5 - col; gamma 0.95."""
    scen = make_scenario(grid(1, 6), (0, 0), (0, 5))
    world = World([scen], 4, mover_phase="fixed")
    rewards = build_rewards("shaped", [scen], world.max_steps.tolist(), world.goal_distance, 0.95)
    at = torch.tensor([frame_cell(world, 0, c) for c in (0, 2, 4, 1)])
    nxt = torch.tensor([frame_cell(world, 0, c) for c in (1, 2, 5, 1)])
    outcome = torch.tensor([RUNNING, RUNNING, SUCCESS, COLLISION])
    collided = outcome == COLLISION
    r = rewards(torch.zeros(4, dtype=torch.int64), outcome, collided, ~collided, at, nxt)
    g = f32(0.95)
    assert r.tolist() == [
        f32(-1.0 + f32(5 - f32(g * 4))),  # a step along the route: (1 - gamma)(d - 1) = 0.2
        f32(-1.0 + f32(3 - f32(g * 3))),  # a wait costs what it adds
        0.0,  # the goal tick pays the last step back: -1 + d(s) = 0
        -25.0,  # a crash: -(max_steps + 1), max_steps = 4 * 1 * 6, no shaping term
    ]
    assert r[0] == pytest.approx(0.2, abs=1e-6)


def test_shaped_return_rises_as_the_agent_learns(tmp_path):
    """Episode returns under the new rewards: early crashes cost more than later successes."""
    from hybridq.records.run_files import read_episodes
    from hybridq.train import train

    cfg = compose_config(
        ["env=dynamic5x16", "agent.episodes=2000", "num_envs=32", "eval_episodes=8"]
        + ["plots=false", "progress_bar=false", "eval_every=0"]
    )
    train(cfg, tmp_path / "run")
    ret = read_episodes(tmp_path / "run" / "episodes.csv")["return"]
    assert np.mean(ret[-200:]) > np.mean(ret[:200])


# ------------------------------------------------------------------------------------------------
# blind moves: lane-safe guidance and the proximity shield

# 7x7 open room, a vertical shuttle over the whole column 3: every route from the west half to
# the east half crosses its lane.
ROOM = dict(blocked=grid(7, 7), start=(5, 0), goal=(1, 6))
LANE = [{"cell": [3, 3], "axis": "v", "direction": 1, "patrol": [0, 6]}]


def guided_moves(agent) -> dict[tuple[int, int, int], int]:
    """The guide table of a hybrid as {(row, col, heading): action} (guided keys only)."""
    world = agent.world
    out = {}
    t = torch.from_numpy(agent.kernel_tables().guide_key) // 64 % 5  # the public baked guide
    for k in t.nonzero().squeeze(1).tolist():
        fc, h = k // 4 % world.frame_size, k % 4
        r, c = fc // world.frame_width - 3, fc % world.frame_width - 3
        if 0 <= r < 7 and 0 <= c < 7:
            out[(r, c, h)] = int(t[k]) - 1
    return out


@pytest.mark.parametrize("rule", ["take", "avoid"])
def test_avoid_enters_lanes_only_facing_them(rule):
    scen = make_scenario(**ROOM, movers=LANE)
    _, _, agent = build(scen, 1, blind_moves=rule, danger_source="movers")
    _, move = action_tables("relative5")
    blind_entries = [
        (r, c, h)
        for (r, c, h), a in guided_moves(agent).items()
        if move[h, a] >= 0 and move[h, a] != h and c + HEADING_DELTAS[move[h, a]][1] == 3
    ]
    if rule == "take":
        assert blind_entries  # the A* field turns into the lane somewhere
        return
    assert blind_entries == []
    # and the guidance alone still leads from the start to the goal
    new_heading, _ = action_tables("relative5")
    guide = guided_moves(agent)
    (r, c), h = scen.start, scen.start_heading
    for _ in range(40):
        a = guide[(r, c, h)]
        dr, dc = HEADING_DELTAS[move[h, a]]
        r, c, h = r + dr, c + dc, int(new_heading[h, a])
        if (r, c) == scen.goal:
            break
    assert (r, c) == scen.goal


def test_check_holds_escapes_or_goes_by_a_proximity_check():
    """Robot at (2, 1) facing north; the table picks turn_right (east, into the lane cell
    (2, 2) that no sensor covers). Lanes: columns 2 and 3."""
    lanes = [
        {"cell": [0, 2], "axis": "v", "direction": 1, "patrol": [0, 6]},
        {"cell": [0, 3], "axis": "v", "direction": 1, "patrol": [0, 6]},
    ]
    scen = make_scenario(grid(7, 7), (6, 0), (0, 6), movers=lanes)
    world, table, agent = build(
        scen, 3, blind_moves="check", danger_threshold=0, danger_source="movers"
    )
    table.values[:, TURN_RIGHT] = 1.0  # danger_threshold 0: the table decides every tick
    world.reset()
    st = world.state
    # env 0: mover beside (2, 2) -> hold (wait; the robot's cell is no lane)
    # env 1: movers far away -> the turn is taken
    # env 2: robot on the lane (2, 2) with a mover ahead (exposed), target (2, 3) threatened:
    #        wait, forward and backward are threatened too; turn_left (west, no lane) escapes
    cells = [(2, 1), (2, 1), (2, 2)]
    st.cell = torch.tensor([frame_cell(world, r, c) for r, c in cells])
    st.heading = torch.tensor([NORTH, NORTH, NORTH])
    lo = torch.tensor([mv.lo for mv in world.scenarios[0].movers])
    st.mover_at = torch.tensor([[1, 6], [5, 6], [1, 3]]) - lo  # along - lo
    world.resense()
    obs = world.observation()
    assert act(agent, obs).actions.tolist() == [WAIT, TURN_RIGHT, TURN_LEFT]
    _, _, take = build(scen, 3, blind_moves="avoid", danger_threshold=0, danger_source="movers")
    take.table.values[:, TURN_RIGHT] = 1.0
    assert act(take, obs).actions.tolist() == [TURN_RIGHT] * 3  # no shield: can fail


# ------------------------------------------------------------------------------------------------
# threats and lane_ahead


def test_threats_hand_a_step_ahead_to_the_table_only_when_a_mover_can_enter_its_cell():
    """Robot at (2, 1) facing east on its path; a vertical lane crosses at column 2."""
    lane = [{"cell": [0, 2], "axis": "v", "direction": 1, "patrol": [0, 4]}]
    scen = make_scenario(grid(5, 7), (2, 0), (2, 6), movers=lane)
    for source, expect in (("threats", [True, False]), ("movers", [False, False])):
        world, _, agent = build(scen, 2, danger_source=source, blind_moves="check")
        # env 0: the mover stands on the cell ahead (it leaves it sideways this tick);
        # env 1: the mover is beside that cell (forward-left diagonal): it may enter it
        obs = place(world, [(2, 1), (2, 1)], [EAST, EAST], mover_rows=[2, 1])
        assert obs.sensors.tolist() == [[3, 1, 1], [0, 3, 1]]  # 1s: the grid edge
        decision = act(agent, obs)
        assert decision.guided.tolist() == expect, source
        if expect[0]:
            assert int(decision.actions[0]) == FORWARD


def test_threats_hand_a_guided_turn_to_the_table_only_into_a_lane_cell():
    """Robot at (2, 2) facing east, goal straight north: the guidance turns left into (1, 2).
    A mover seen ahead on a lane at column 4 cannot reach (1, 2): the turn stays guided. A
    mover on a lane through (1, 2) can: the table decides."""
    cases = (
        ({"cell": [2, 4], "axis": "v", "direction": 1, "patrol": [0, 4]}, 2, True),
        ({"cell": [1, 3], "axis": "h", "direction": 1, "patrol": [2, 4]}, 3, False),
    )
    for lane, along, guided in cases:
        scen = make_scenario(grid(5, 5), (2, 2), (0, 2), movers=[lane])
        for source, expect in (("threats", guided), ("movers", False)):
            world, _, agent = build(scen, 1, danger_source=source, blind_moves="take")
            obs = place(world, [(2, 2)], [EAST], mover_rows=[along])
            static = world.static_sensors[(world.frame_offset + obs.cell) * 4 + obs.heading]
            assert bool((obs.sensors > static).any())  # the mover is seen
            decision = act(agent, obs)
            assert bool(decision.guided[0]) == expect, (lane["axis"], source)
            if expect:
                assert int(decision.actions[0]) == TURN_LEFT


def test_lane_ahead_feature():
    lanes = [
        {"cell": [0, 2], "axis": "v", "direction": 1, "patrol": [0, 4]},
        {"cell": [4, 4], "axis": "h", "direction": 1, "patrol": [4, 5]},
    ]
    scen = make_scenario(grid(5, 7), (2, 0), (0, 6), movers=lanes)
    world = World([scen], 5)
    obs = place(
        world,
        [(2, 1), (3, 2), (1, 0), (3, 4), (4, 3)],
        [EAST, NORTH, EAST, SOUTH, EAST],
    )
    got = world.features(obs, ["lane_ahead"])["lane_ahead"].tolist()
    # across (vertical lane, heading east), along (heading north on it), none, across
    # (horizontal lane, heading south), along (horizontal lane ahead, heading east)
    assert got == [1, 2, 0, 1, 2]


def test_lane_here_feature():
    lanes = [
        {"cell": [0, 2], "axis": "v", "direction": 1, "patrol": [0, 4]},
        {"cell": [4, 4], "axis": "h", "direction": 1, "patrol": [4, 5]},
    ]
    scen = make_scenario(grid(5, 7), (2, 0), (0, 6), movers=lanes)
    world = World([scen], 4)
    obs = place(world, [(2, 2), (2, 2), (4, 5), (2, 1)], [EAST, SOUTH, NORTH, EAST])
    # on the vertical lane facing east (across) and south (along); on the horizontal lane
    # facing north (across); beside a lane (none)
    assert world.features(obs, ["lane_here"])["lane_here"].tolist() == [1, 2, 1, 0]


def _placed(world: World, cells, headings, along, direction) -> World:
    world.reset()
    st = world.state
    st.cell = torch.tensor([frame_cell(world, r, c) for r, c in cells])
    st.heading = torch.tensor(list(headings), dtype=torch.int64)
    lo = world.scenarios[0].movers[0].lo
    st.mover_at = torch.tensor([[a - lo] for a in along], dtype=torch.int64)
    st.mover_dir = torch.tensor([[d] for d in direction], dtype=torch.int64)
    world.resense()
    return world


@pytest.mark.parametrize(
    "axis, patrol, along, direction, expect",
    [
        # a vertical lane through the cell ahead X = (2, 2); rows 0..4
        ("v", [0, 4], [1, 1, 3, 2, 4, 0], [1, -1, -1, 1, 1, -1], [1, 2, 1, 2, 0, 0]),
        # a horizontal lane along the robot's row; columns 1..5: a swap, an entry, a leaver
        ("h", [1, 5], [2, 3, 3], [-1, -1, 1], [1, 1, 2]),
    ],
)
def test_mover_ahead_by_hand(axis, patrol, along, direction, expect):
    """Robot at (2, 1) facing east: X = (2, 2). 1: moving forward collides this tick (the
    mover's next cell is X, or it leaves X for the robot's cell); 2: a mover on X or next to
    it that does not; 0: none near. Row 4 moving down and row 0 moving up turn back (the
    mover rule) and stay two cells from X."""
    start = (2, 0) if axis == "v" else (3, 1)
    lane = [{"cell": [0, 2] if axis == "v" else [2, 1], "axis": axis, "direction": 1,
             "patrol": patrol}]  # fmt: skip
    scen = make_scenario(grid(5, 7), start, (0, 6), movers=lane)
    n = len(along)
    for backend in ("torch", "fused"):
        world = World([scen], n, backend=backend, predict_ahead=True, mover_phase="fixed")
        _placed(world, [(2, 1)] * n, [EAST] * n, along, direction)
        assert world.observation().mover_ahead.tolist() == expect, backend
    # a tick later both backends predict the same for the new poses
    results = []
    for backend in ("torch", "fused"):
        world = World([scen], n, backend=backend, predict_ahead=True, mover_phase="fixed")
        _placed(world, [(2, 1)] * n, [EAST] * n, along, direction)
        res = world.step(torch.full((n,), WAIT, dtype=torch.int64))
        results.append((res.next_obs.mover_ahead.tolist(), res.obs.mover_ahead.tolist()))
    assert results[0] == results[1]


def test_mover_ahead_needs_a_predicting_world():
    scen = make_scenario(grid(3, 5), (1, 0), (1, 4))
    world = World([scen], 2)
    assert world.reset().mover_ahead is None
    with pytest.raises(ValueError, match="predict_ahead"):
        world.features(world.observation(), ["mover_ahead"])


def test_guide_move_is_the_guidance_direction():
    """With no movers the guidance is the direction field: guide_move == path_heading at every
    pose the field covers; with lanes and `check` it leaves the field where the field's move
    would enter a lane blind."""
    for env, differs in (("static8", False), ("movingai_room32", True)):
        cfg = compose_config([f"env={env}", "agent=hybrid", "agent.blind_moves=check"])
        parts = build_components(cfg, num_envs=1)
        world, agent = parts.world, parts.agent
        key = torch.arange(world.wanted_heading.numel() * 4)
        at, heading = key // 4, key % 4
        free = world.wanted_heading[at] >= 0
        zeros = torch.zeros(key.numel(), 3, dtype=torch.int64)
        o = Observation(at - world.frame_offset[0], heading, zeros, zeros)
        path = world.features_at(at, o, ["path_heading"])["path_heading"]
        guide = agent.key_features()["guide_move"]
        same = (guide[free] == path[free]).float().mean().item()
        assert (same < 1.0) == differs, env
        assert same > 0.5, env


# ------------------------------------------------------------------------------------------------
# movers across routes (the movingai_* env configs) and evaluation records


def test_movers_across_route_cross_the_route_and_spare_its_ends():
    blocked = grid(12, 12, [(r, 6) for r in range(0, 9)])
    start, goal = (0, 0), (0, 11)
    movers = movers_across_route(blocked, start, goal, 3, seed=4)
    assert movers == movers_across_route(blocked, start, goal, 3, seed=4)  # deterministic
    route = set(astar(blocked, start, goal))
    assert len(movers) == 3
    for m in movers:
        lo, hi = m["patrol"]
        r, c = m["cell"]
        cells = (
            [(t, c) for t in range(lo, hi + 1)]
            if m["axis"] == "v"
            else [(r, t) for t in range(lo, hi + 1)]
        )
        assert hi > lo and route & set(cells) and start not in cells and goal not in cells
        assert not any(blocked[p] for p in cells)


def test_movers_across_route_junctions_meet_on_the_next_route_cell():
    blocked = grid(14, 14)
    start, goal = (7, 0), (7, 13)
    plain = movers_across_route(blocked, start, goal, 4, seed=2)
    joined = movers_across_route(blocked, start, goal, 4, seed=2, junctions=True)
    assert all(m["axis"] == "v" for m in plain)  # a straight route east: all across it
    route = astar(blocked, start, goal)
    assert len(joined) == 4 and [m["axis"] for m in joined].count("h") >= 1
    for k, along in enumerate(joined):
        if along["axis"] != "h":
            continue
        across = joined[k - 1]  # placed right after the crossing it meets
        i = route.index(tuple(across["cell"]))
        assert across["axis"] == "v" and tuple(along["cell"]) == route[i + 1]
        lo, hi = along["patrol"]
        assert lo > across["cell"][1] and hi > lo  # it never covers the crossing's cell
    cells = [
        (r, t) if m["axis"] == "h" else (t, c)
        for m in joined
        for r, c in [m["cell"]]
        for t in range(m["patrol"][0], m["patrol"][1] + 1)
    ]
    assert len(cells) == len(set(cells))  # no two patrols share a cell


@pytest.mark.parametrize("name", ["movingai_empty8", "movingai_maze32", "movingai_room32",
                                  "movingai_arena"])  # fmt: skip
def test_movingai_env_configs_put_movers_across_routes(name):
    scenarios = load_env(name)
    routes = [set(astar(s.blocked, s.start, s.goal)) for s in scenarios]
    for mv in scenarios[0].movers:
        assert any(route & set(mv.patrol_cells) for route in routes), name
        assert all(s.start not in mv.patrol_cells for s in scenarios)


def test_eval_steps_and_optimal_over_the_same_episodes_and_per_scenario():
    """An untrained table on movingai_room32 (two scenarios): some episodes fail; steps,
    optimal steps and their ratio are means over the same (successful) episodes."""
    from hybridq.config.build import build as build_parts

    cfg = compose_config(["env=movingai_room32", "eval_episodes=40"])
    parts = build_parts(cfg, num_envs=1)
    r = evaluate(cfg, QTable(parts.encoder.num_states, parts.world.num_actions))
    steps = np.array(r["steps_per_episode"])
    optimal = np.array(r["optimal_steps_per_episode"])
    ok = (np.array(r["outcome_per_episode"]) == "success") & (optimal > 0)
    assert 0 < ok.sum() < 40  # the guidance alone does not pass every mover
    assert r["mean_steps"] == pytest.approx(steps[ok].mean())
    assert r["optimal_steps"] == pytest.approx(optimal[ok].mean())
    assert r["optimality_ratio"] == pytest.approx((steps[ok] / optimal[ok]).mean())
    assert r["optimal_steps_all"] == pytest.approx(optimal[optimal > 0].mean())
    per = r["per_scenario"]
    assert [s["episodes"] for s in per] == [20, 20]
    assert np.mean([s["success_rate"] for s in per]) == pytest.approx(r["success_rate"])
