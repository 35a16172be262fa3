"""Tests of hybridq.planning (A*, BFS, (cell, time) search, direction fields) and hybridq.plan."""

from __future__ import annotations

import heapq
import math
import subprocess
import sys
from collections import deque
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from hybridq.maps import counter_draws
from hybridq.maps.movers import Mover, advance_mover
from hybridq.maps.scenario import (
    HEADING_DELTAS,
    MapError,
    Scenario,
    load_scenario,
    make_scenario,
    parse_movingai_map,
    read_scen,
    shipped_maps,
)
from hybridq.planning.astar import GoalUnreachable, astar, path_cost
from hybridq.planning.baselines import (
    bfs_distances,
    hindsight_optimal_steps,
    optimal_steps,
    optimal_steps_batch,
)
from hybridq.planning.direction_field import direction_field, stack_fields
from hybridq.world.env_configs import load_env

REPO = Path(__file__).resolve().parents[1]
MOVINGAI = REPO / "hybridq" / "maps" / "movingai"
SCEN_FILES = sorted(MOVINGAI.glob("*.scen"))
STAY_OR_MOVE = ((0, 0), *HEADING_DELTAS)

FAST = settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def grid_from(rows: list[str]) -> np.ndarray:
    return np.array([[ch == "#" for ch in row] for row in rows], dtype=bool)


# ---------------------------------------------------------------------------------------------
# Strategies


@st.composite
def static_problems(draw, max_side: int = 12):
    """A random grid (True = blocked) with a free start and goal (possibly disconnected)."""
    h = draw(st.integers(1, max_side))
    w = draw(st.integers(2 if h == 1 else 1, max_side))
    density = draw(st.sampled_from([0.0, 0.15, 0.3, 0.45]))
    seed = draw(st.integers(0, 2**32 - 1))
    blocked = np.random.default_rng(seed).random((h, w)) < density
    cells = [(r, c) for r in range(h) for c in range(w)]
    start = draw(st.sampled_from(cells))
    goal = draw(st.sampled_from([c for c in cells if c != start]))
    blocked[start] = blocked[goal] = False
    return blocked, start, goal


@st.composite
def dynamic_scenarios(draw, max_side: int = 6, max_movers: int = 3):
    """A tiny map with 1..max_movers movers on random patrols (never covering the start)."""
    h = draw(st.integers(2, max_side))
    w = draw(st.integers(2, max_side))
    seed = draw(st.integers(0, 2**32 - 1))
    blocked = np.random.default_rng(seed).random((h, w)) < draw(st.sampled_from([0.0, 0.15, 0.3]))
    cells = [(r, c) for r in range(h) for c in range(w)]
    start = draw(st.sampled_from(cells))
    goal = draw(st.sampled_from([c for c in cells if c != start]))
    blocked[start] = blocked[goal] = False

    movers = []
    for _ in range(draw(st.integers(1, max_movers))):
        axis = draw(st.sampled_from("hv"))
        r, c = draw(st.sampled_from([x for x in cells if x != start and not blocked[x]]))
        fixed, along, n = (r, c, w) if axis == "h" else (c, r, h)

        def usable(t: int, axis=axis, fixed=fixed, n=n) -> bool:
            cell = (fixed, t) if axis == "h" else (t, fixed)
            return 0 <= t < n and not blocked[cell] and cell != start

        lo = hi = along
        while usable(lo - 1):
            lo -= 1
        while usable(hi + 1):
            hi += 1
        if lo == hi:
            continue  # no room to move here; fewer movers is fine
        p_lo = draw(st.integers(lo, min(along, hi - 1)))
        p_hi = draw(st.integers(max(along, p_lo + 1), hi))
        movers.append(
            {"cell": [r, c], "axis": axis, "direction": draw(st.sampled_from([1, -1])),
             "patrol": [p_lo, p_hi]}
        )  # fmt: skip
    assume(movers)
    return make_scenario(blocked, start, goal, movers=movers)


def random_phases(draw, scenario: Scenario) -> list[tuple[int, int]]:
    """(along, direction) per mover (the brute force's state)."""
    return [
        (draw(st.integers(mv.lo, mv.hi)), draw(st.sampled_from([1, -1]))) for mv in scenario.movers
    ]


def as_states(scenario: Scenario, phases: list[tuple[int, int]]) -> list[tuple[int, int]]:
    """(along, direction) per mover -> the planner's (at, direction): at = along - lo."""
    return [(a - mv.lo, d) for mv, (a, d) in zip(scenario.movers, phases, strict=True)]


def los(scenario: Scenario) -> np.ndarray:
    return np.array([mv.lo for mv in scenario.movers], dtype=np.int64)


# ---------------------------------------------------------------------------------------------
# Independent references, written plainly


def reference_bfs(blocked: np.ndarray, start, goal) -> int:
    h, w = blocked.shape
    dist = {start: 0}
    queue = deque([start])
    while queue:
        cell = queue.popleft()
        for dr, dc in HEADING_DELTAS:
            nxt = (cell[0] + dr, cell[1] + dc)
            if 0 <= nxt[0] < h and 0 <= nxt[1] < w and not blocked[nxt] and nxt not in dist:
                dist[nxt] = dist[cell] + 1
                queue.append(nxt)
    return dist.get(goal, -1)


def reference_octile_dijkstra(blocked: np.ndarray, start, goal) -> float:
    """8-connected Dijkstra without corner cutting (the Moving AI convention)."""
    h, w = blocked.shape

    def free(r: int, c: int) -> bool:
        return 0 <= r < h and 0 <= c < w and not blocked[r, c]

    best = {start: 0.0}
    heap = [(0.0, start)]
    while heap:
        d, (r, c) = heapq.heappop(heap)
        if (r, c) == goal:
            return d
        if d > best[(r, c)]:
            continue
        for dr in (-1, 0, 1):
            for dc in (-1, 0, 1):
                if (dr, dc) == (0, 0) or not free(r + dr, c + dc):
                    continue
                if dr and dc and not (free(r + dr, c) and free(r, c + dc)):
                    continue
                nd = d + (math.sqrt(2) if dr and dc else 1.0)
                if nd < best.get((r + dr, c + dc), math.inf) - 1e-9:
                    best[(r + dr, c + dc)] = nd
                    heapq.heappush(heap, (nd, (r + dr, c + dc)))
    return -1.0


def brute_force_steps(
    scenario: Scenario,
    phases: list[tuple[int, int]],
    max_steps: int,
    forbid_swaps: bool = True,
) -> int | None:
    """BFS over (cell, t) simulating every mover tick by tick with `advance_mover` (SPEC 2)."""
    # mover cells at every tick 0..max_steps
    timeline = [[mv.cell(a) for mv, (a, _) in zip(scenario.movers, phases, strict=True)]]
    state = list(phases)
    for _ in range(max_steps):
        state = [
            advance_mover(a, d, mv.lo, mv.hi)
            for mv, (a, d) in zip(scenario.movers, state, strict=True)
        ]
        timeline.append([mv.cell(a) for mv, (a, _) in zip(scenario.movers, state, strict=True)])

    seen = {(scenario.start, 0)}
    queue = deque([(scenario.start, 0)])
    while queue:
        x, t = queue.popleft()
        if t == max_steps:
            continue
        old, new = timeline[t], timeline[t + 1]
        for dr, dc in STAY_OR_MOVE:
            y = (x[0] + dr, x[1] + dc)
            if not scenario.is_free(y):
                continue  # wall, static obstacle or outside: collision
            if y in new:
                continue  # a mover's new cell: collision
            if forbid_swaps and any(o == y and n == x for o, n in zip(old, new, strict=True)):
                continue  # agent and mover swapped cells: collision
            if y == scenario.goal:
                return t + 1  # BFS pops by increasing t, so the first success is the fewest ticks
            if (y, t + 1) not in seen:
                seen.add((y, t + 1))
                queue.append((y, t + 1))
    return None


# ---------------------------------------------------------------------------------------------
# A*


def assert_valid_path(blocked, path, start, goal, connectivity):
    assert path[0] == start and path[-1] == goal
    assert len(set(path)) == len(path)
    for r, c in path:
        assert not blocked[r, c]
    for (r0, c0), (r1, c1) in zip(path, path[1:], strict=False):
        dr, dc = r1 - r0, c1 - c0
        if connectivity == 4:
            assert abs(dr) + abs(dc) == 1
        else:
            assert max(abs(dr), abs(dc)) == 1
            if dr and dc:  # no corner cutting
                assert not blocked[r0 + dr, c0] and not blocked[r0, c0 + dc]


@FAST
@given(static_problems())
def test_astar_4_connected_matches_bfs(problem):
    blocked, start, goal = problem
    expected = reference_bfs(blocked, start, goal)
    assert int(bfs_distances(blocked, [start])[goal]) == expected
    if expected < 0:
        with pytest.raises(GoalUnreachable):
            astar(blocked, start, goal)
        return
    path = astar(blocked, start, goal, connectivity=4)
    assert_valid_path(blocked, path, start, goal, 4)
    assert len(path) - 1 == expected
    assert path_cost(path) == expected


@FAST
@given(static_problems())
def test_astar_8_connected_matches_dijkstra(problem):
    blocked, start, goal = problem
    expected = reference_octile_dijkstra(blocked, start, goal)
    if expected < 0:
        with pytest.raises(GoalUnreachable):
            astar(blocked, start, goal, connectivity=8)
        return
    path = astar(blocked, start, goal, connectivity=8)
    assert_valid_path(blocked, path, start, goal, 8)
    assert path_cost(path) == pytest.approx(expected, abs=1e-9)


def test_astar_is_deterministic_and_accepts_a_scenario():
    blocked = np.zeros((5, 5), dtype=bool)
    scenario = make_scenario(blocked, (0, 0), (4, 4))
    first = astar(scenario, (0, 0), (4, 4))
    assert all(astar(blocked, (0, 0), (4, 4)) == first for _ in range(3))
    assert len(first) == 9
    assert astar(blocked, (2, 2), (2, 2)) == [(2, 2)]


def test_astar_errors():
    blocked = grid_from(["..#..", "..#..", "..#.."])
    with pytest.raises(GoalUnreachable, match=r"goal \(0, 4\).*start \(0, 0\)"):
        astar(blocked, (0, 0), (0, 4))
    with pytest.raises(ValueError, match=r"start \(5, 0\) is outside the 3x5 grid"):
        astar(blocked, (5, 0), (0, 1))
    with pytest.raises(ValueError, match=r"goal \(1, 2\) is on an obstacle"):
        astar(blocked, (0, 0), (1, 2))
    with pytest.raises(ValueError, match="connectivity"):
        astar(blocked, (0, 0), (0, 1), connectivity=6)
    assert issubclass(GoalUnreachable, ValueError)


def test_path_cost():
    assert path_cost([(0, 0)]) == 0.0
    assert path_cost([(0, 0), (0, 1), (1, 2), (2, 3)]) == pytest.approx(1 + 2 * math.sqrt(2))
    with pytest.raises(ValueError):
        path_cost([(0, 0), (0, 2)])


def test_corner_cutting_is_forbidden():
    # the diagonal (0,0)->(1,1) squeezes between two obstacles' corners: not allowed
    blocked = grid_from([".#", ".."])
    assert astar(blocked, (0, 0), (1, 1), connectivity=8) == [(0, 0), (1, 0), (1, 1)]
    # with both orthogonal cells free the diagonal is taken
    assert astar(grid_from(["..", ".."]), (0, 0), (1, 1), connectivity=8) == [(0, 0), (1, 1)]


@pytest.mark.parametrize("scen_path", SCEN_FILES, ids=lambda p: p.name)
def test_movingai_optimal_lengths(scen_path: Path):
    grids: dict[str, np.ndarray] = {}
    mismatches = []
    lines = read_scen(scen_path)
    for k, line in enumerate(lines):
        if line.map_name not in grids:
            map_path = MOVINGAI / line.map_name
            grids[line.map_name] = parse_movingai_map(map_path.read_text(), str(map_path))
        cost = path_cost(astar(grids[line.map_name], line.start, line.goal, connectivity=8))
        if abs(cost - line.optimal_length) > 1e-6:
            mismatches.append((k, line.start, line.goal, cost, line.optimal_length))
    assert not mismatches, f"{len(mismatches)}/{len(lines)} lines differ: {mismatches[:5]}"


# ---------------------------------------------------------------------------------------------
# BFS and the (cell, time) search


def test_bfs_distances_multi_source():
    blocked = grid_from(["....", ".##.", "...."])
    dist = bfs_distances(blocked, [(0, 0), (2, 3)])
    assert dist.dtype == np.int32
    np.testing.assert_array_equal(dist, [[0, 1, 2, 2], [1, -1, -1, 1], [2, 2, 1, 0]])
    assert (bfs_distances(grid_from([".#."]), [(0, 0)]) == [[0, -1, -1]]).all()
    with pytest.raises(ValueError, match="obstacle"):
        bfs_distances(blocked, [(1, 1)])


def test_optimal_steps_static_is_bfs():
    blocked = grid_from(["S..#", ".#.#", "...G"])
    scenario = make_scenario(blocked, (0, 0), (2, 3))
    assert optimal_steps(scenario) == 5
    assert optimal_steps(scenario, max_steps=5) == 5
    assert optimal_steps(scenario, max_steps=4) is None
    np.testing.assert_array_equal(
        optimal_steps_batch(scenario, np.zeros((3, 0)), np.zeros((3, 0))), 5
    )


def test_must_wait_for_a_mover():
    # The vertical mover at column 2 shuttles rows 0..2 and is on the corridor at even ticks
    # (t=0 at row 1 going down). The agent reaches (1,1) at t=1, must wait there while the mover
    # passes, enters (1,2) at t=3 and the goal at t=5 (4 without the mover).
    blocked = grid_from(["##.##", ".....", "##.##"])
    mover = {"cell": [1, 2], "axis": "v", "direction": 1}
    scenario = make_scenario(blocked, (1, 0), (1, 4), movers=[mover])
    assert optimal_steps(scenario) == 5
    assert brute_force_steps(scenario, [(1, 1)], 60) == 5
    # from the top going down it is out of the way in time: no wait
    assert optimal_steps(scenario, [(0, 1)]) == 4


def test_swap_is_a_collision():
    # Row 0 has a mover shuttling between columns 1 and 2 (at column 2 on even ticks). Passing it
    # along row 0 needs a swap ((0,1)->(0,2) while it goes (0,2)->(0,1)): 4 ticks with swaps
    # allowed, but a swap is a collision, so the agent detours through row 1: 5 ticks.
    blocked = np.zeros((2, 4), dtype=bool)
    mover = {"cell": [0, 2], "axis": "h", "direction": -1, "patrol": [1, 2]}
    scenario = make_scenario(blocked, (0, 0), (0, 3), movers=[mover])
    assert brute_force_steps(scenario, [(2, -1)], 40, forbid_swaps=False) == 4
    assert brute_force_steps(scenario, [(2, -1)], 40) == 5
    assert optimal_steps(scenario) == 5
    # a one-row corridor leaves no detour: unreachable, and found so without running 4*H*W ticks
    corridor = make_scenario(np.zeros((1, 4), dtype=bool), (0, 0), (0, 3), movers=[mover])
    assert optimal_steps(corridor) is None
    assert brute_force_steps(corridor, [(2, -1)], 16) is None


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.data())
def test_cell_time_search_matches_brute_force(data):
    scenario = data.draw(dynamic_scenarios())
    phases = random_phases(data.draw, scenario)
    max_steps = 4 * scenario.height * scenario.width
    got = optimal_steps(scenario, as_states(scenario, phases))
    assert got == brute_force_steps(scenario, phases, max_steps)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.data())
def test_batch_matches_single(data):
    scenario = data.draw(dynamic_scenarios())
    episodes = [random_phases(data.draw, scenario) for _ in range(data.draw(st.integers(1, 8)))]
    m = len(scenario.movers)
    along = np.array([[a for a, _ in ep] for ep in episodes], dtype=np.int64).reshape(-1, m)
    at = along - los(scenario)
    direction = np.array([[d for _, d in ep] for ep in episodes], dtype=np.int64).reshape(-1, m)
    batch = optimal_steps_batch(scenario, at, direction)
    single = [optimal_steps(scenario, as_states(scenario, ep)) for ep in episodes]
    assert batch.tolist() == [-1 if s is None else s for s in single]
    # torch inputs work too, and max_steps cuts the same way
    cut = max(0, int(batch.max()) - 1)
    via_torch = optimal_steps_batch(
        scenario, torch.from_numpy(at), torch.from_numpy(direction), cut
    )
    assert via_torch.tolist() == [s if 0 <= s <= cut else -1 for s in batch.tolist()]


def test_batch_on_a_35x35_map_with_six_movers():
    blocked = np.zeros((35, 35), dtype=bool)
    for r0, c0 in [(4, 4), (4, 14), (4, 24), (14, 4), (14, 24), (24, 4), (24, 14), (24, 24)]:
        blocked[r0 : r0 + 6, c0 : c0 + 6] = True
    movers = [{"cell": [12, 5], "axis": "h"}, {"cell": [22, 10], "axis": "h"},
              {"cell": [2, 20], "axis": "h"}, {"cell": [5, 12], "axis": "v"},
              {"cell": [20, 22], "axis": "v"}, {"cell": [30, 2], "axis": "v"}]  # fmt: skip
    scenario = make_scenario(blocked, (0, 0), (34, 34), movers=movers)
    rng = np.random.default_rng(0)
    along = np.stack([rng.integers(mv.lo, mv.hi + 1, 200) for mv in scenario.movers], axis=1)
    direction = rng.choice([-1, 1], size=(200, 6))
    steps = optimal_steps_batch(scenario, along - los(scenario), direction)
    assert (steps >= 68).all()  # never below the static BFS distance
    for b in (0, 7, 199):
        phases = list(zip(along[b].tolist(), direction[b].tolist(), strict=True))
        assert steps[b] == brute_force_steps(scenario, phases, 4 * 35 * 35)


def test_bad_mover_state():
    blocked = np.zeros((2, 4), dtype=bool)
    mover = {"cell": [0, 2], "axis": "h", "direction": -1, "patrol": [1, 2]}
    scenario = make_scenario(blocked, (0, 0), (0, 3), movers=[mover])
    with pytest.raises(ValueError, match="outside its 2 cells"):
        optimal_steps(scenario, [(3, 1)])
    with pytest.raises(ValueError, match="1 movers"):
        optimal_steps(scenario, [])


# ---------------------------------------------------------------------------------------------
# Direction fields


def follow(heading: np.ndarray, blocked: np.ndarray, cell, stop, limit: int):
    """Cells visited following `heading` from `cell` until `stop(cell)`; None on a dead end."""
    visited = [cell]
    for _ in range(limit):
        if stop(cell):
            return visited
        k = int(heading[cell])
        if k < 0:
            return None
        dr, dc = HEADING_DELTAS[k]
        cell = (cell[0] + dr, cell[1] + dc)
        h, w = blocked.shape
        assert 0 <= cell[0] < h and 0 <= cell[1] < w and not blocked[cell]
        visited.append(cell)
    return visited if stop(cell) else None


def check_field_leads_to_goal(scenario: Scenario) -> None:
    field = direction_field(scenario)
    blocked, goal = scenario.blocked, scenario.goal
    n = len(field.path)
    assert field.path[0] == scenario.start and field.path[-1] == goal
    assert len(field.path) - 1 == reference_bfs(blocked, scenario.start, goal)

    walk = follow(field.path_heading, blocked, scenario.start, lambda c: c == goal, n)
    assert walk is not None and len(walk) - 1 == n - 1

    area = blocked.size
    to_path_steps = bfs_distances(blocked, field.path)
    for cell in zip(*np.nonzero(~blocked & ~field.on_path), strict=True):
        cell = (int(cell[0]), int(cell[1]))
        if field.rejoin_heading[cell] < 0:
            # only cells that cannot reach the path have no rejoin heading
            assert reference_bfs(blocked, cell, goal) < 0
            continue
        to_path = follow(field.rejoin_heading, blocked, cell, lambda c: field.on_path[c], area)
        assert to_path is not None, f"rejoin from {cell} never reaches the path"
        # the route is a shortest one to the path
        assert len(to_path) - 1 == int(to_path_steps[cell])
        on = to_path[-1]
        rest = follow(field.rejoin_heading, blocked, on, lambda c: c == goal, n)
        assert rest is not None and len(rest) - 1 == n - 1 - int(field.path_index[on])

    assert (
        (field.nearest_node_heading >= 0)
        == (~blocked & (~field.on_path | (field.path_heading >= 0)))
    ).all()
    np.testing.assert_allclose(field.progress, field.nearest_index / (n - 1))


def test_tiny_field_exact():
    # Open 3x3, start top-left, goal bottom-right. Ties in A* go to the smaller h, then FIFO with
    # neighbours east, north, west, south, so the path runs along the top row and then down.
    scenario = make_scenario(np.zeros((3, 3), dtype=bool), (0, 0), (2, 2))
    field = direction_field(scenario)
    assert field.path == [(0, 0), (0, 1), (0, 2), (1, 2), (2, 2)]
    np.testing.assert_array_equal(field.path_index, [[0, 1, 2], [-1, -1, 3], [-1, -1, 4]])
    np.testing.assert_array_equal(field.path_heading, [[0, 0, 3], [-1, -1, 3], [-1, -1, -1]])
    # (1,1) is 1 from nodes 1 and 3: tie -> 1. (2,0) is 2 from nodes 0 and 4: tie -> 0.
    np.testing.assert_array_equal(field.nearest_index, [[0, 1, 2], [0, 1, 3], [0, 4, 4]])
    np.testing.assert_array_equal(
        field.progress, np.array([[0, 0.25, 0.5], [0, 0.25, 0.75], [0, 1, 1]], dtype=np.float32)
    )
    # (2,1) is nearest to the goal: it takes the last step's heading into the goal (south)
    np.testing.assert_array_equal(field.nearest_node_heading, [[0, 0, 3], [0, 0, 3], [0, 3, -1]])
    # rejoin: (1,0) north to node 0; (1,1) east to node 3 (further along than node 1);
    # (2,1) east onto the goal; (2,0) east (towards the goal rather than up to node 0)
    np.testing.assert_array_equal(field.rejoin_heading, [[0, 0, 3], [1, 0, 3], [0, 0, -1]])
    assert field.heading("rejoin") is field.rejoin_heading
    assert field.heading("nearest_node") is field.nearest_node_heading
    with pytest.raises(ValueError, match="rule"):
        field.heading("closest")


def test_rejoin_prefers_the_later_path_node():
    # Path (0,2) west to (0,0), then down to the goal (2,0). (1,1) is one step from node 1 (north)
    # and node 3 (west): it rejoins node 3, although north comes first in heading order; (2,2)
    # goes west towards the goal, not north to the start.
    scenario = make_scenario(np.zeros((3, 3), dtype=bool), (0, 2), (2, 0))
    field = direction_field(scenario)
    assert field.path == [(0, 2), (0, 1), (0, 0), (1, 0), (2, 0)]
    np.testing.assert_array_equal(field.rejoin_heading, [[3, 2, 2], [3, 2, 1], [-1, 2, 2]])
    # the report's rule: (1,1) is equidistant from nodes 1 and 3 -> node 1 (west); (2,2) from
    # nodes 0 and 4 -> node 0 (west); (2,1) is nearest the goal -> the last step's heading (south)
    np.testing.assert_array_equal(field.nearest_node_heading, [[3, 2, 2], [3, 2, 2], [-1, 3, 2]])


def test_field_with_obstacles_and_unreachable_pocket():
    blocked = grid_from(["....#.", ".##.#.", "...#..", "#.....", "####.#", "...###"])
    scenario = make_scenario(blocked, (0, 0), (2, 5))
    field = direction_field(scenario)
    assert field.rejoin_heading[5, 0] == -1  # the bottom-left pocket is cut off
    assert field.nearest_node_heading[5, 0] >= 0  # the report's rule does not care
    assert (field.rejoin_heading[blocked] == -1).all()
    assert (field.nearest_node_heading[blocked] == -1).all()
    check_field_leads_to_goal(scenario)
    with pytest.raises(ValueError, match="4-connected"):
        direction_field(scenario, connectivity=8)


@FAST
@given(static_problems(max_side=10))
def test_field_leads_to_goal_on_random_maps(problem):
    blocked, start, goal = problem
    if reference_bfs(blocked, start, goal) < 0:
        with pytest.raises(GoalUnreachable):
            direction_field(make_scenario(blocked, start, goal))
        return
    check_field_leads_to_goal(make_scenario(blocked, start, goal))


SHIPPED = [m for m in shipped_maps() if "/" not in m]  # plain maps (S and G in the file)


@pytest.mark.parametrize("name", SHIPPED or ["<no shipped maps yet>"])
def test_field_on_shipped_maps(name: str):
    if not SHIPPED:
        pytest.skip("hybridq/maps/*.map not written yet")
    try:
        scenario = load_scenario(name)
    except MapError as exc:
        pytest.skip(f"shipped map {name} does not load: {exc}")
    check_field_leads_to_goal(scenario)
    assert optimal_steps(scenario) == len(direction_field(scenario).path) - 1


ENV_CONFIGS = sorted((REPO / "conf/env").glob("*.yaml"))


@pytest.mark.parametrize("config", ENV_CONFIGS or [None], ids=lambda p: p.stem if p else "none")
def test_optimal_steps_on_configured_envs(config: Path | None):
    """The env configs' movers on the shipped maps: batch == brute force on a few phases."""
    yaml = pytest.importorskip("yaml")
    if config is None:
        pytest.skip("conf/env/*.yaml not written yet")
    cfg = yaml.safe_load(config.read_text())
    if cfg.get("map") == "???":
        pytest.skip(f"{config.name}: takes its map from the command line")

    def shuttles_only(s) -> bool:
        return all(isinstance(mv, Mover) and mv.deterministic for mv in s.movers)

    scenarios = [s for s in load_env(config.stem) if shuttles_only(s)]
    if not scenarios:
        pytest.skip(f"{config.name}: movers that draw (the hindsight search: test_hindsight_*)")
    scenario = max(scenarios, key=lambda s: len(s.movers))  # the first with most
    rng = np.random.default_rng(0)
    m = len(scenario.movers)
    along = np.array([rng.integers(mv.lo, mv.hi + 1, 50) for mv in scenario.movers]).T
    along = along.reshape(50, m)
    direction = rng.choice([-1, 1], size=(50, m))
    # (the config's episode limit: 4*H*W of a 256x256 map is 262,144 ticks to search)
    max_steps = cfg.get("max_steps") or 4 * scenario.height * scenario.width
    steps = optimal_steps_batch(scenario, along - los(scenario), direction, max_steps)
    static = len(direction_field(scenario).path) - 1
    assert (steps >= static).all()
    if scenario.height * scenario.width > 64 * 64:
        return  # (the brute force takes minutes on crowd_maze128 and crowd_city256)
    for b in range(3):
        phases = list(zip(along[b].tolist(), direction[b].tolist(), strict=True))
        expected = brute_force_steps(scenario, phases, max_steps)
        assert steps[b] == (-1 if expected is None else expected)


def test_stack_fields_pads():
    small = direction_field(make_scenario(np.zeros((2, 3), dtype=bool), (0, 0), (1, 2)))
    large = direction_field(make_scenario(np.zeros((3, 4), dtype=bool), (2, 0), (0, 3)))
    stacked = stack_fields([small, large], rule="nearest_node")
    assert stacked["heading"].shape == (2, 3, 4) and stacked["heading"].dtype == torch.int8
    assert stacked["on_path"].dtype == torch.bool
    assert stacked["progress"].dtype == torch.float32
    assert stacked["path_heading"].dtype == torch.int8
    np.testing.assert_array_equal(stacked["heading"][0, :2, :3].numpy(), small.nearest_node_heading)
    assert (stacked["heading"][0, 2, :] == -1).all() and (stacked["heading"][0, :, 3] == -1).all()
    assert not stacked["on_path"][0, 2, :].any() and (stacked["progress"][0, :, 3] == 0).all()
    np.testing.assert_array_equal(stacked["heading"][1].numpy(), large.nearest_node_heading)
    rejoin = stack_fields([small], shape=(4, 4))
    assert rejoin["heading"].shape == (1, 4, 4)
    np.testing.assert_array_equal(rejoin["heading"][0, :2, :3].numpy(), small.rejoin_heading)
    with pytest.raises(ValueError, match="larger"):
        stack_fields([large], shape=(2, 2))
    with pytest.raises(ValueError, match="rule"):
        stack_fields([small], rule="bogus")


# ---------------------------------------------------------------------------------------------
# python -m hybridq.plan


def run_plan(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "hybridq.plan", *args],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=60,
    )


def test_plan_cli_movingai():
    scen = MOVINGAI / "maze-32-32-2-even-1.scen"
    line = read_scen(scen)[2]
    out = run_plan(str(MOVINGAI / "maze-32-32-2.map"), "--scen", str(scen), "--line", "2",
                   "--connectivity", "8")  # fmt: skip
    assert out.returncode == 0, out.stderr
    cost_line = next(ln for ln in out.stdout.splitlines() if ln.startswith("path:"))
    cost = float(cost_line.split("cost ")[1].split()[0])
    assert cost == pytest.approx(line.optimal_length, abs=1e-6)
    assert f"start: {line.start}" in out.stdout and "(32x32)" in out.stdout
    assert out.stdout.count("S") >= 1 and "*" in out.stdout


def test_plan_cli_plain_map_and_png(tmp_path: Path):
    map_file = tmp_path / "tiny.map"
    map_file.write_text("; a tiny map\nS..#\n.#.#\n...G\n")
    out = run_plan(str(map_file))
    assert out.returncode == 0, out.stderr
    assert "path: 5 steps, cost 5.0" in out.stdout and "(3x4)" in out.stdout
    png = tmp_path / "tiny.png"
    out = run_plan(str(map_file), "--start", "2,0", "--png", str(png))
    assert out.returncode == 0, out.stderr
    assert "path: 3 steps" in out.stdout
    assert png.read_bytes()[:4] == b"\x89PNG"


def test_plan_cli_errors(tmp_path: Path):
    map_file = tmp_path / "split.map"
    map_file.write_text("S.#.\n..#G\n")
    for args, needle in [
        ((str(map_file),), "unreachable"),
        ((str(map_file), "--start", "1;0"), "--start"),
        ((str(tmp_path / "missing.map"),), "not found"),
        ((str(map_file), "--goal", "0,2"), "obstacle"),
    ]:
        out = run_plan(*args)
        assert out.returncode == 2
        lines = out.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("error: ") and needle in lines[0], out.stderr
        assert "Traceback" not in out.stderr


# -- the hindsight yardstick: the wavefront on recorded mover cells --------------------------


def _trajectory(scenario, states, ticks, keys=None):
    """`[B, ticks + 1, M]` flat cells of the movers from `states` (per episode, per mover:
    (at, direction, wait)), stepped by their kinds' `step` with the episodes' draws."""
    w = scenario.width
    out = np.empty((len(states), ticks + 1, len(scenario.movers)), dtype=np.int64)
    for b, row in enumerate(states):
        row = list(row)
        for t in range(ticks + 1):
            for k, mv in enumerate(scenario.movers):
                r, c = mv.cells[row[k][0]]
                out[b, t, k] = r * w + c
                z = 0 if keys is None else counter_draws.tick_draw(keys[b], t, k)
                row[k] = mv.step(row[k], z)
    return out


def test_hindsight_equals_the_deterministic_search_on_shuttle_trajectories():
    """Recorded shuttle cells give the optimum the search that knows their rule gives."""
    scenario = max(load_env("dynamic35"), key=lambda s: len(s.movers))
    rng = np.random.default_rng(3)
    m = len(scenario.movers)
    at = np.array([rng.integers(0, len(mv.cells), 40) for mv in scenario.movers]).T
    direction = rng.choice([-1, 1], size=(40, m))
    want = optimal_steps_batch(scenario, at, direction, max_steps=300)
    states = [[(int(a), int(d), 0) for a, d in zip(at[b], direction[b], strict=True)]
              for b in range(40)]  # fmt: skip
    got = hindsight_optimal_steps(scenario, _trajectory(scenario, states, 300), max_steps=300)
    assert got.tolist() == want.tolist() and (got > 0).all()


def test_hindsight_hand_worked_corridor():
    """A 1-wide corridor (row 1 of a 3x5 map, walls above and below but one bay at (0, 2)):
    the robot goes (1, 0) -> (1, 4), 4 steps. A mover on (1, 2) for good: no route. On (1, 2)
    until it steps into the bay at tick 6: (1, 2) is free from tick 6, the goal reached at 8.
    No mover (a padding slot, -1): 4. In the bay but on (1, 2) at tick 2 only: the robot
    waits a tick on (1, 1) and arrives at 5."""
    blocked = np.array([[1, 1, 0, 1, 1], [0, 0, 0, 0, 0], [1, 1, 1, 1, 1]], dtype=bool)
    scen = make_scenario(blocked, (1, 0), (1, 4))
    w, T = 5, 40
    stays = np.full((1, T + 1, 1), 1 * w + 2)
    leaves = stays.copy()
    leaves[0, 6:, 0] = 0 * w + 2  # in the bay from tick 6 on
    none = np.full((1, T + 1, 1), -1)  # a padding slot: the static optimum
    swap = np.full((1, T + 1, 1), 0 * w + 2)
    swap[0, 2, 0] = 1 * w + 2  # steps down onto (1, 2) at tick 2 only, then back up
    got = [hindsight_optimal_steps(scen, cells, T)[0] for cells in (stays, leaves, none, swap)]
    assert got == [-1, 8, 4, 5]
    with pytest.raises(ValueError, match="T >= 40"):
        hindsight_optimal_steps(scen, stays[:, :10], T)


def test_hindsight_on_random_walkers_against_brute_force():
    """Walkers' replayed trajectories: the wavefront == a plain BFS over (cell, tick)."""
    scenario = load_env("dynamic35_walkers")[0]
    rng = np.random.default_rng(5)
    n, T = 6, 200
    states = [[(int(rng.integers(len(mv.cells))), 1, 0) for mv in scenario.movers]
              for _ in range(n)]  # fmt: skip
    keys = [int(k) for k in rng.integers(0, 2**63, n)]
    cells = _trajectory(scenario, states, T, keys)
    got = hindsight_optimal_steps(scenario, cells, T)
    w = scenario.width
    for b in range(n):
        frontier, t = {scenario.start}, 0
        best = -1
        while frontier and t < T:
            new = set(cells[b, t + 1].tolist())
            moves = {}
            for r, c in frontier:
                for dr, dc in ((0, 0), (0, 1), (-1, 0), (0, -1), (1, 0)):
                    x = (r + dr, c + dc)
                    if not scenario.is_free(x) or x[0] * w + x[1] in new:
                        continue
                    # a swap: a mover went x -> (r, c) while the robot went (r, c) -> x
                    if (dr or dc) and any(
                        cells[b, t, k] == x[0] * w + x[1] and cells[b, t + 1, k] == r * w + c
                        for k in range(cells.shape[2])
                    ):
                        continue
                    moves[x] = True
            frontier, t = set(moves), t + 1
            if scenario.goal in frontier:
                best = t
                break
        assert got[b] == best, b
