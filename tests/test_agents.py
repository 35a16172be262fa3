"""The three policies of SPEC 7 (issue "The trainer", item 8): `q`, `hybrid` and `regions`.

Hand-built worlds (`make_scenario` + `World` + `StateEncoder` + `QTable` + `make_agent`) with
expected decisions written out from SPEC 7:
- hybrid, on the A* path with no danger: the action toward the next node for each relative
  wanted heading (ahead -> forward, left -> turn_left, behind -> backward, right -> turn_right;
  absolute6: the move of that heading), and taking it does reach the next node;
- hybrid, off the path: the free-space rule (`rejoin` vs `nearest_node`);
- hybrid, a reading >= danger_threshold: the epsilon-greedy table action;
- hybrid, `danger_source="movers"`: readings the static map explains are ignored, a mover counts;
- guided ticks learn only with `learn_guided`;
- regions: the region's action unless a sensor reads 2 or more; every tick learns;
- q: always the table, every tick learns.
A closing rollout checks that a hybrid on an open map walks the path with real sensors and
never learns.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from hybridq.learning.agents import HybridAgent, RegionsAgent, make_agent
from hybridq.learning.encoding import StateEncoder
from hybridq.learning.qtable import QTable
from hybridq.maps.scenario import make_scenario
from hybridq.world.batched import World
from hybridq.world.draws import MTState
from hybridq.world.frame import PAD
from hybridq.world.outcomes import RUNNING, SUCCESS
from hybridq.world.state import Observation

EAST, NORTH, WEST, SOUTH = 0, 1, 2, 3
# relative5 (SPEC 4)
FORWARD, BACKWARD, TURN_LEFT, TURN_RIGHT, WAIT = range(5)
# absolute6 (SPEC 4)
UP, DOWN, LEFT, RIGHT, ABS_TURN_LEFT, ABS_TURN_RIGHT = range(6)
# the report's Part 2 state (the hybrid default, SPEC 5)
HYBRID_FEATURES = ["heading", "sensors", "prev_sensors", "goal_direction", "progress"]
REGIONS_FEATURES = ["position", "heading", "sensors", "prev_sensors"]


# ------------------------------------------------------------------------------------------------
# helpers


def grid(h: int, w: int, obstacles=()) -> np.ndarray:
    blocked = np.zeros((h, w), dtype=bool)
    for r, c in obstacles:
        blocked[r, c] = True
    return blocked


def build(
    scenario,
    num_envs: int,
    agent: str = "hybrid",
    *,
    features=HYBRID_FEATURES,
    actions: str = "relative5",
    free_space: str = "rejoin",
    **agent_kw,
):
    world = World([scenario], num_envs, actions=actions, free_space=free_space, mover_phase="fixed")
    encoder = StateEncoder(features, world.feature_radices())
    table = QTable(encoder.num_states, world.num_actions)
    return world, table, make_agent(agent, world, encoder, table, **agent_kw)


def frame_cell(world: World, r: int, c: int) -> int:
    return (r + PAD) * world.frame_width + (c + PAD)


def obs_at(world: World, cells, headings, sensors=None) -> Observation:
    """Env i at scenario cell cells[i] with heading headings[i] and the given readings."""
    n = len(cells)
    cell = torch.tensor([frame_cell(world, r, c) for r, c in cells])
    heading = torch.tensor(list(headings), dtype=torch.int64)
    if sensors is None:
        sens = torch.zeros(n, 3, dtype=torch.int64)
    else:
        sens = torch.tensor([list(s) for s in sensors], dtype=torch.int64)
    return Observation(cell, heading, sens, torch.zeros(n, 3, dtype=torch.int64))


def place(world: World, cells, headings, mover_rows=None) -> Observation:
    """Put the envs at (cell, heading) in the live world state, readings sensed for real."""
    world.reset()
    st = world.state
    st.cell = torch.tensor([frame_cell(world, r, c) for r, c in cells])
    st.heading = torch.tensor(list(headings), dtype=torch.int64)
    if mover_rows is not None:  # the one mover's row: its index is row - lo
        lo = world.scenarios[0].movers[0].lo
        st.mover_at = torch.tensor([[r - lo] for r in mover_rows], dtype=torch.int64)
    world.resense()
    return world.observation()


def act(agent, obs, epsilon=0.0, seed=0):
    states = agent.encode(obs)
    return agent.act(obs, states, epsilon, MTState(seed))


def left_of(h: int) -> int:
    return (h + 1) % 4  # headings count counter-clockwise (SPEC 3)


def right_of(h: int) -> int:
    return (h + 3) % 4


def behind(h: int) -> int:
    return (h + 2) % 4


# ------------------------------------------------------------------------------------------------
# hybrid on the path: the action toward the next node

# Four 9x9 open maps whose straight A* path crosses the centre (4, 4) heading east / north /
# west / south. Every ray from the centre stays within rows/cols 1..7: all readings are 0.
STRAIGHT = {
    EAST: ((4, 1), (4, 7), (4, 5)),  # start, goal, the node after (4, 4)
    NORTH: ((7, 4), (1, 4), (3, 4)),
    WEST: ((4, 7), (4, 1), (4, 3)),
    SOUTH: ((1, 4), (7, 4), (5, 4)),
}


def relative_action(wanted: int, heading: int) -> tuple[str, int]:
    if wanted == heading:
        return "ahead", FORWARD
    if wanted == left_of(heading):
        return "left", TURN_LEFT
    if wanted == behind(heading):
        return "behind", BACKWARD
    assert wanted == right_of(heading)
    return "right", TURN_RIGHT


@pytest.mark.parametrize("wanted", [EAST, NORTH, WEST, SOUTH])
@pytest.mark.parametrize("danger_source", ["any", "movers"])
def test_hybrid_on_path_moves_toward_next_node_relative5(wanted, danger_source):
    start, goal, nxt = STRAIGHT[wanted]
    scen = make_scenario(grid(9, 9), start, goal)
    headings = [EAST, NORTH, WEST, SOUTH]
    world, table, agent = build(scen, 4, danger_source=danger_source)
    assert bool(world.on_path[frame_cell(world, 4, 4)])
    obs = place(world, [(4, 4)] * 4, headings)
    assert obs.sensors.abs().sum() == 0  # no danger anywhere
    # a table that would pick something else if it were consulted
    table.values[:, WAIT] = 5.0
    d = act(agent, obs)
    expected = [relative_action(wanted, h)[1] for h in headings]
    assert d.actions.tolist() == expected
    # every relative heading occurs once: ahead, left, behind, right
    assert sorted(relative_action(wanted, h)[0] for h in headings) == [
        "ahead",
        "behind",
        "left",
        "right",
    ]
    assert d.guided.all() and d.guided_reward.all()
    assert not d.learn.any()
    # and the action does take the robot to the next path node (turns move, SPEC 4)
    res = world.step(d.actions)
    r, c = world.row_col(res.obs.cell)
    assert list(zip(r.tolist(), c.tolist(), strict=True)) == [nxt] * 4
    assert (res.outcome == RUNNING).all()


@pytest.mark.parametrize(
    ("wanted", "action"), [(EAST, RIGHT), (NORTH, UP), (WEST, LEFT), (SOUTH, DOWN)]
)
def test_hybrid_on_path_absolute6_moves_along_wanted_heading(wanted, action):
    start, goal, nxt = STRAIGHT[wanted]
    scen = make_scenario(grid(9, 9), start, goal)
    world, table, agent = build(scen, 4, actions="absolute6")
    obs = place(world, [(4, 4)] * 4, [EAST, NORTH, WEST, SOUTH])
    d = act(agent, obs)
    assert d.actions.tolist() == [action] * 4  # whatever the robot's heading
    assert d.guided.all() and not d.learn.any()
    res = world.step(d.actions)
    r, c = world.row_col(res.obs.cell)
    assert list(zip(r.tolist(), c.tolist(), strict=True)) == [nxt] * 4


def test_hybrid_learn_guided_makes_guided_ticks_learn():
    start, goal, _ = STRAIGHT[EAST]
    scen = make_scenario(grid(9, 9), start, goal)
    world, _, agent = build(scen, 2, learn_guided=True)
    obs = place(world, [(4, 4), (4, 4)], [EAST, NORTH])
    d = act(agent, obs)
    assert d.guided.all() and d.learn.all()
    world, _, agent = build(scen, 2, learn_guided=False)
    d = act(agent, place(world, [(4, 4), (4, 4)], [EAST, NORTH]))
    assert d.guided.all() and not d.learn.any()


# ------------------------------------------------------------------------------------------------
# hybrid off the path: the free-space rule

# 13x13 open map, path along row 6 from (6, 1) to (6, 9), east. From (8, 5) every ray stays in
# rows 5..11, cols 2..8: readings 0. The nearest path node (Euclidean) is (6, 5), heading east;
# the shortest route back to the path is two steps north.
OPEN13 = dict(start=(6, 1), goal=(6, 9))


@pytest.mark.parametrize(
    ("rule", "expected"),
    [
        # wanted north: from heading east it is left, from north ahead, west right, south behind
        ("rejoin", [TURN_LEFT, FORWARD, TURN_RIGHT, BACKWARD]),
        # wanted east: from heading east ahead, north right, west behind, south left
        ("nearest_node", [FORWARD, TURN_RIGHT, BACKWARD, TURN_LEFT]),
    ],
)
def test_hybrid_off_path_follows_free_space_rule(rule, expected):
    scen = make_scenario(grid(13, 13), OPEN13["start"], OPEN13["goal"])
    world, table, agent = build(scen, 4, free_space=rule)
    cell = frame_cell(world, 8, 5)
    assert not bool(world.on_path[cell])
    assert int(world.wanted_heading[cell]) == (NORTH if rule == "rejoin" else EAST)
    obs = place(world, [(8, 5)] * 4, [EAST, NORTH, WEST, SOUTH])
    assert obs.sensors.abs().sum() == 0
    table.values[:, WAIT] = 5.0
    d = act(agent, obs)
    assert d.actions.tolist() == expected
    assert d.guided.all() and d.guided_reward.all() and not d.learn.any()


def test_hybrid_rejoin_goes_around_an_obstacle_nearest_node_does_not():
    # A wall under the path at row 7, cols 4..6. From (8, 4) the path is nearest straight up
    # (Euclidean: (6, 4), heading east), but the shortest way back goes west round the wall:
    # (8,3) (7,3) (6,3), 3 steps, against 5 steps east round it.
    blocked = grid(13, 13, [(7, 4), (7, 5), (7, 6)])
    scen = make_scenario(blocked, OPEN13["start"], OPEN13["goal"])
    for rule, want, action in (("rejoin", WEST, BACKWARD), ("nearest_node", EAST, FORWARD)):
        # the wall sits in the robot's left-forward ray: only "movers" ignores it
        world, table, agent = build(scen, 1, free_space=rule, danger_source="movers")
        assert int(world.wanted_heading[frame_cell(world, 8, 4)]) == want
        obs = place(world, [(8, 4)], [EAST])
        assert obs.sensors.tolist() == [[0, 3, 0]]  # wall at distance 1 on the forward-left ray
        table.values[:, WAIT] = 5.0
        d = act(agent, obs)
        assert d.actions.tolist() == [action]
        assert d.guided.tolist() == [True]
        assert d.learn.tolist() == [False]


# ------------------------------------------------------------------------------------------------
# hybrid in danger: the (epsilon-)greedy table action


def test_hybrid_danger_takes_greedy_table_action_and_learns():
    scen = make_scenario(grid(9, 9), (4, 1), (4, 7))
    world, table, agent = build(scen, 5, danger_threshold=2)
    sensors = [(0, 0, 0), (1, 1, 1), (2, 0, 0), (0, 0, 3), (0, 2, 1)]
    obs = obs_at(world, [(4, 4)] * 5, [EAST] * 5, sensors)
    states = agent.encode(obs)
    # make the greedy action differ per state: WAIT for some, TURN_LEFT for others
    table.values[states[2], WAIT] = 1.0
    table.values[states[3], TURN_LEFT] = 1.0
    table.values[states[4], BACKWARD] = -1.0  # all others 0: argmax ties -> lowest, FORWARD
    table.values[states[0], WAIT] = 9.0  # consulted only in danger: not here
    table.values[states[1], WAIT] = 9.0
    d = agent.act(obs, states, 0.0, MTState(0))
    # readings below 2 -> the path (east, ahead: forward); 2 or more -> the table
    assert d.actions.tolist() == [FORWARD, FORWARD, WAIT, TURN_LEFT, FORWARD]
    assert d.guided.tolist() == [True, True, False, False, False]
    assert d.guided_reward.tolist() == d.guided.tolist()
    assert d.learn.tolist() == [False, False, True, True, True]


def test_hybrid_danger_is_epsilon_greedy():
    scen = make_scenario(grid(9, 9), (4, 1), (4, 7))
    n = 64
    world, table, agent = build(scen, n)  # danger_threshold 1
    sensors = [(k % 4, 0, 0) for k in range(n)]  # a quarter safe, the rest in danger
    obs = obs_at(world, [(4, 4)] * n, [EAST] * n, sensors)
    states = agent.encode(obs)
    g = MTState(123)
    replay = g.copy()
    # the draws of QTable.epsilon_greedy (one uniform and one action per env, every tick)
    replay.uniform(n)
    random_action = replay.below(world.num_actions, n)
    d = agent.act(obs, states, 1.0, g)
    danger = torch.tensor([k % 4 >= 1 for k in range(n)])
    assert torch.equal(d.actions[danger], random_action[danger])
    assert (d.actions[~danger] == FORWARD).all()
    assert torch.equal(d.guided, ~danger)
    # the stream advanced exactly as one epsilon_greedy call: same state as the replay
    assert np.array_equal(g.key, replay.key) and g.pos[0] == replay.pos[0]


def test_hybrid_cell_without_wanted_heading_uses_table():
    # (0, 8) is walled off from the path (cut by walls at (0, 7) and (1, 8)): no wanted heading
    blocked = grid(9, 9, [(0, 7), (1, 8)])
    scen = make_scenario(blocked, (4, 1), (4, 7))
    world, table, agent = build(scen, 1, danger_source="movers")
    assert int(world.wanted_heading[frame_cell(world, 0, 8)]) == -1
    obs = obs_at(world, [(0, 8)], [WEST])
    table.values[agent.encode(obs), WAIT] = 1.0
    d = act(agent, obs)
    assert d.actions.tolist() == [WAIT]
    assert d.guided.tolist() == [False] and d.learn.tolist() == [True]


# ------------------------------------------------------------------------------------------------
# hybrid with danger_source="movers"

# 13x13 open map, path along row 6 east; a vertical mover patrols column 8 (rows 0..12).
# The robot stands on the path at (6, 5) facing east: forward ray (6,6) (6,7) (6,8), forward-left
# (5,6) (4,7) (3,8), forward-right (7,6) (8,7) (9,8); no wall within range.


@pytest.mark.parametrize("danger_source", ["any", "movers"])
def test_hybrid_reacts_to_a_mover_in_range(danger_source):
    mover = {"cell": [0, 8], "axis": "v", "direction": 1, "patrol": [0, 12]}
    scen = make_scenario(grid(13, 13), (6, 1), (6, 9), movers=[mover])
    world, table, agent = build(scen, 4, danger_source=danger_source)
    # mover rows: on the forward ray (reading 1), forward-left (1), forward-right (1), nowhere
    obs = place(world, [(6, 5)] * 4, [EAST] * 4, mover_rows=[6, 3, 9, 0])
    assert obs.sensors.tolist() == [[1, 0, 0], [0, 1, 0], [0, 0, 1], [0, 0, 0]]
    table.values[:, WAIT] = 1.0
    d = act(agent, obs)
    assert d.actions.tolist() == [WAIT, WAIT, WAIT, FORWARD]
    assert d.guided.tolist() == [False, False, False, True]
    assert d.learn.tolist() == [True, True, True, False]


def mover_danger(world: World, obs: Observation) -> torch.Tensor:
    """Readings `[B, 3]` where a mover is the first thing the ray hits (0 elsewhere)."""
    static = world.static_sensors[(world.frame_offset + obs.cell) * 4 + obs.heading]
    return torch.where(obs.sensors > static, obs.sensors, 0)


def test_hybrid_movers_ignores_static_readings():
    # a one-cell corridor along row 4 (walls on rows 3 and 5): on the path at (4, 4) facing
    # east the forward-left and forward-right rays hit the corridor walls at distance 1
    walls = [(r, c) for r in (3, 5) for c in range(9)]
    scen = make_scenario(grid(9, 9, walls), (4, 0), (4, 8))
    decisions = {}
    for source in ("any", "movers"):
        world, table, agent = build(scen, 1, danger_source=source)
        assert bool(world.on_path[frame_cell(world, 4, 4)])
        obs = place(world, [(4, 4)], [EAST])
        assert obs.sensors.tolist() == [[0, 3, 3]]
        assert mover_danger(world, obs).abs().sum() == 0  # the static map explains both
        table.values[:, WAIT] = 1.0
        d = act(agent, obs)
        decisions[source] = (d.actions.tolist(), d.guided.tolist(), d.learn.tolist())
    assert decisions["any"] == ([WAIT], [False], [True])  # the report: walls are danger
    assert decisions["movers"] == ([FORWARD], [True], [False])  # along the path


def test_hybrid_movers_mover_behind_a_wall_is_explained():
    # the wall at (6, 7) is hit first on the forward ray; the mover at (6, 8) behind it is hidden
    mover = {"cell": [0, 8], "axis": "v", "direction": 1, "patrol": [0, 12]}
    scen = make_scenario(grid(13, 13, [(6, 7)]), (6, 1), (6, 10), movers=[mover])
    world, table, agent = build(scen, 2, danger_source="movers")
    obs = place(world, [(8, 5), (8, 5)], [NORTH, NORTH], mover_rows=[0, 5])
    # (8,5) facing north: forward-right ray (7,6) (6,7)=wall -> 2 for both; the second env's
    # mover at (5, 8) is on the same ray at distance 3, behind the wall: explained, no danger
    assert obs.sensors.tolist() == [[0, 0, 2], [0, 0, 2]]
    assert mover_danger(world, obs).abs().sum() == 0
    d = act(agent, obs)
    assert d.guided.tolist() == [True, True]


def test_hybrid_rejects_unknown_danger_source():
    scen = make_scenario(grid(5, 5), (2, 0), (2, 4))
    with pytest.raises(ValueError, match="danger_source"):
        build(scen, 1, danger_source="walls")


# ------------------------------------------------------------------------------------------------
# regions

# 8x8 open map; R1 rows 3..7 (all columns) "up", R2 rows 0..2 cols 0..5 "right"; the cells of
# rows 0..2, cols 6..7 lie in no region. Start (7, 0), goal (0, 7).
REGIONS = [
    {"rows": [3, 7], "cols": [0, 7], "action": "up"},
    {"rows": [0, 2], "cols": [0, 5], "action": "right"},
]


def regions_world(n, **kw):
    scen = make_scenario(grid(8, 8), (7, 0), (0, 7), regions=REGIONS)
    kw.setdefault("danger_threshold", 2)  # conf/agent/regions.yaml, Algorithm 2
    return build(scen, n, "regions", features=REGIONS_FEATURES, actions="absolute6", **kw)


def test_regions_region_action_unless_reading_two_or_more():
    world, table, agent = regions_world(7)
    cells = [(5, 3), (5, 3), (5, 3), (1, 2), (1, 2), (1, 7), (4, 0)]
    sensors = [(0, 0, 0), (1, 1, 1), (0, 2, 0), (0, 0, 0), (3, 0, 0), (0, 0, 0), (1, 0, 1)]
    obs = obs_at(world, cells, [NORTH, EAST, NORTH, EAST, EAST, EAST, WEST], sensors)
    table.values[:, ABS_TURN_LEFT] = 1.0  # greedy everywhere: turn_left
    d = act(agent, obs)
    assert d.actions.tolist() == [UP, UP, ABS_TURN_LEFT, RIGHT, ABS_TURN_LEFT, ABS_TURN_LEFT, UP]
    assert d.guided.tolist() == [True, True, False, True, False, False, True]
    assert d.learn.all()  # Algorithm 2: every tick updates the table
    assert not d.guided_reward.any()


def test_regions_danger_is_epsilon_greedy_region_ticks_are_not():
    n = 32
    world, table, agent = regions_world(n)
    sensors = [(2 * (k % 2), 0, 0) for k in range(n)]  # odd envs in danger
    obs = obs_at(world, [(5, 3)] * n, [NORTH] * n, sensors)
    g = MTState(7)
    replay = g.copy()
    replay.uniform(n)
    random_action = replay.below(world.num_actions, n)
    d = agent.act(obs, agent.encode(obs), 1.0, g)
    assert d.actions[0::2].tolist() == [UP] * (n // 2)
    assert torch.equal(d.actions[1::2], random_action[1::2])
    assert d.learn.all()


def test_regions_first_listed_region_wins_on_overlap():
    regions = [
        {"rows": [0, 7], "cols": [0, 3], "action": "down"},
        {"rows": [0, 7], "cols": [2, 7], "action": "left"},
    ]
    scen = make_scenario(grid(8, 8), (7, 0), (0, 7), regions=regions)
    world, _, agent = build(
        scen, 3, "regions", features=REGIONS_FEATURES, actions="absolute6", danger_threshold=2
    )
    d = act(agent, obs_at(world, [(3, 1), (3, 2), (3, 5)], [EAST] * 3))
    assert d.actions.tolist() == [DOWN, DOWN, LEFT]


def test_regions_needs_absolute6():
    scen = make_scenario(grid(8, 8), (7, 0), (0, 7), regions=REGIONS)
    with pytest.raises(ValueError, match="absolute6"):
        build(scen, 1, "regions", features=REGIONS_FEATURES, actions="relative5")


# ------------------------------------------------------------------------------------------------
# q and make_agent


def test_q_agent_always_uses_table_and_learns():
    scen = make_scenario(grid(9, 9), (4, 1), (4, 7))
    world, table, agent = build(scen, 3, "q", features=["position", "heading", "sensors"])
    assert not isinstance(agent, HybridAgent | RegionsAgent)
    obs = obs_at(world, [(4, 4), (4, 2), (0, 0)], [EAST, NORTH, SOUTH], [(0, 0, 0)] * 3)
    states = agent.encode(obs)
    table.values[states[0], WAIT] = 1.0
    table.values[states[1], TURN_RIGHT] = 1.0
    table.values[states[2], BACKWARD] = 1.0
    d = agent.act(obs, states, 0.0, MTState(0))
    assert d.actions.tolist() == [WAIT, TURN_RIGHT, BACKWARD]
    assert not d.guided.any() and not d.guided_reward.any() and d.learn.all()


def test_make_agent_unknown_name():
    scen = make_scenario(grid(5, 5), (2, 0), (2, 4))
    world = World([scen], 1)
    enc = StateEncoder(["heading"], world.feature_radices())
    with pytest.raises(ValueError, match="unknown agent"):
        make_agent("sarsa", world, enc, QTable(enc.num_states, world.num_actions))


# ------------------------------------------------------------------------------------------------
# a real rollout: the hybrid walks the path with live sensors and never learns


@pytest.mark.parametrize("danger_source", ["any", "movers"])
def test_hybrid_rollout_on_open_map_follows_path_without_learning(danger_source):
    # 13x13 open map, S (9, 3) facing east, G (3, 9): every shortest route stays in rows/cols
    # 3..9, so no ray ever reaches the border wall: all readings 0, every tick guided.
    scen = make_scenario(grid(13, 13), (9, 3), (3, 9))
    world, table, agent = build(scen, 1, danger_source=danger_source)
    path = world.fields[0].path
    obs = world.reset()
    visited = [(9, 3)]
    for _ in range(40):
        d = act(agent, obs, epsilon=1.0)  # epsilon is irrelevant: nothing comes from the table
        assert d.guided.tolist() == [True] and d.learn.tolist() == [False]
        res = world.step(d.actions)
        assert int(res.next_obs.sensors.amax()) == 0
        r, c = world.row_col(res.next_obs.cell)
        visited.append((int(r), int(c)))
        if int(res.outcome[0]) != RUNNING:
            break
        obs = res.obs
    assert int(res.outcome[0]) == SUCCESS
    assert visited == path
    assert len(path) - 1 == 12  # Manhattan = BFS optimum on an open map


def _least_cost_moves_loop(t, scen, base, Wf, lanes, cost, penalty, new_heading, move, A):
    """The per-cell loop `agents._least_cost_moves` replaced (the reference it must equal)."""
    from hybridq.maps.scenario import HEADING_DELTAS

    step = [dr * Wf + dc for dr, dc in HEADING_DELTAS]
    for r, c in zip(*np.nonzero(~scen.blocked), strict=True):
        fi = base + (int(r) + PAD) * Wf + int(c) + PAD
        for h in range(4):
            options = []
            for a in range(A):
                mh = int(move[h, a])
                if mh < 0:
                    continue
                nr, nc = r + HEADING_DELTAS[mh][0], c + HEADING_DELTAS[mh][1]
                if not (0 <= nr < scen.height and 0 <= nc < scen.width) or scen.blocked[nr, nc]:
                    continue
                blind = mh != h and lanes[fi + step[mh]]
                total = 1.0 + (penalty if blind else 0.0)
                total += cost[nr, nc, int(new_heading[h, a])]
                options.append((total, mh != h, a))  # ties: forward first
            if not options:
                continue
            best = min(options)
            k = fi * 4 + h
            own = int(t[k]) - 1
            if not (own >= 0 and any(o[2] == own and o[0] == best[0] for o in options)):
                t[k] = best[2] + 1 if np.isfinite(best[0]) else 0


@pytest.mark.parametrize(
    "overrides",
    [
        ["env=dynamic5x16", "agent.blind_moves=avoid"],
        ["env=generated", "env.num_maps=6", "agent.blind_moves=avoid"],
        ["env=generated", "env.num_maps=6", "agent.blind_moves=check", "agent.actions=absolute6"],
        ["env=dynamic35", "agent.blind_moves=check"],
    ],
)
def test_least_cost_moves_equal_the_per_cell_loop(overrides, monkeypatch):
    """The arrays version of `blind_moves` avoid/check planning gives the per-cell loop's guide
    values on every scenario with movers (real lanes, costs and field moves)."""
    from hybridq.config.build import build
    from hybridq.config.schema import compose_config
    from hybridq.learning import agents

    arrays, calls = agents._least_cost_moves, []

    def both(t, *args):
        before, want = t.copy(), t.copy()
        _least_cost_moves_loop(want, *args)
        arrays(t, *args)
        np.testing.assert_array_equal(t, want)
        calls.append(int((want != before).sum()))

    monkeypatch.setattr(agents, "_least_cost_moves", both)
    build(compose_config(["agent=hybrid", "num_envs=4", *overrides]))
    assert calls and sum(calls) > 0  # scenarios with movers were planned, moves replaced
