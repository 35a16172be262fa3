"""The batched world (SPEC 2-4, issue "The world", item 5), on both backends.

Every test that builds a world runs once per backend (`torch`, `fused`), named explicitly. Two
kinds of tests:
- tiny hand-built worlds with exact expected values written out by hand from the SPEC
  (action tables, sensor readings, mover bounces, collisions, goal/timeout, auto-reset,
  random mover phases, features);
- hypothesis property tests over random small maps: invariants, batched == single-env stepping,
  multi-scenario == per-scenario worlds, and the World against the plain-Python reference
  (`hybridq.learning.reference`, which shares no tick code with the world); the same
  comparison as a seeded sweep over 120 random maps with movers and on the shipped dynamic envs.

Every world `make_world` builds has a reference twin (`RefBatch`, the world alone: no agent)
with the same scenarios and options, fed the world's own mover-phase draws (`Replay`); the
`step` helper ticks both and asserts that every env's result and state agree. So the hand-worked
examples check the reference too, and the property tests need no comparison code of their own.
"""

from __future__ import annotations

import math
import weakref
from collections import Counter, deque

import numpy as np
import pytest
import torch
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from hybridq.learning.reference import RefBatch, RefConfig
from hybridq.maps.scenario import MapError, Mover, Scenario, load_scenario, make_scenario
from hybridq.world.batched import World
from hybridq.world.env_configs import load_env
from hybridq.world.frame import PAD
from hybridq.world.outcomes import COLLISION, RUNNING, SUCCESS, TIMEOUT
from hybridq.world.state import Observation, StepResult
from tests.test_reference import Replay

EAST, NORTH, WEST, SOUTH = 0, 1, 2, 3
ACTION_NAMES = {
    "relative5": ("forward", "backward", "turn_left", "turn_right", "wait"),
    "absolute6": ("up", "down", "left", "right", "turn_left", "turn_right"),
}
REL = {name: i for i, name in enumerate(ACTION_NAMES["relative5"])}
ABS = {name: i for i, name in enumerate(ACTION_NAMES["absolute6"])}
FORWARD, BACKWARD, TURN_LEFT, TURN_RIGHT, WAIT = range(5)
ALL_FEATURES = (
    "position",
    "heading",
    "sensors",
    "prev_sensors",
    "goal_direction",
    "progress",
    "path_heading",
)


# ------------------------------------------------------------------------------------------------
# helpers


def grid(h: int, w: int, obstacles=()) -> np.ndarray:
    blocked = np.zeros((h, w), dtype=bool)
    for r, c in obstacles:
        blocked[r, c] = True
    return blocked


def scenario(h, w, start, goal, *, obstacles=(), movers=(), heading=0) -> Scenario:
    return make_scenario(
        grid(h, w, obstacles), start, goal, movers=list(movers), start_heading=heading
    )


def mover(cell, axis, direction, patrol=None) -> dict:
    spec = {"cell": list(cell), "axis": axis, "direction": direction}
    if patrol is not None:
        spec["patrol"] = list(patrol)
    return spec


# World options the reference follows too (the rest do not change the world's tick).
REFERENCE_OPTIONS = ("actions", "turn_moves", "max_steps", "collision_ends_episode", "mover_phase")
# world -> (its reference twin, the replay of its random numbers); weak: a test's worlds die with it
TWINS: weakref.WeakKeyDictionary[World, tuple[RefBatch, Replay]] = weakref.WeakKeyDictionary()
both_backends = pytest.mark.parametrize("backend", ["torch", "fused"])


def make_world(backend: str, scenarios, num_envs=1, **kw) -> tuple[World, Observation]:
    """A reset World of `backend` (fixed mover phases unless told) and its reference twin."""
    if isinstance(scenarios, Scenario):
        scenarios = [scenarios]
    kw.setdefault("mover_phase", "fixed")
    world = World(scenarios, num_envs, backend=backend, **kw)
    # features=(): the world alone, no state index
    cfg = RefConfig(features=(), **{k: kw[k] for k in REFERENCE_OPTIONS if k in kw})
    ref = RefBatch.build(scenarios, num_envs, cfg, kw.get("scenario_of_env"), kw.get("seed", 0))
    replay = Replay(world.rng)
    replay.save()
    obs = world.reset()
    ref.reset(replay.phases(world.num_movers))
    replay.check()
    TWINS[world] = (ref, replay)
    check_twin(world, ref)
    return world, obs


def step(world: World, *actions: int) -> StepResult:
    """One tick of `world`; with a reference twin, the twin ticks too and both must agree."""
    twin = TWINS.get(world)
    if twin is None:
        return world.step(torch.tensor(actions, dtype=torch.int64))
    ref, replay = twin
    replay.save()
    res = world.step(torch.tensor(actions, dtype=torch.int64))
    expect = ref.step(actions, replay.phases(world.num_movers))
    replay.check()  # the reference's resets used exactly the world's draws
    for i, record in enumerate(expect):
        assert world_record(world, res, i) == record, (i, actions[i])
    check_twin(world, ref)
    return res


def check_twin(world: World, ref: RefBatch) -> None:
    """Every env of `world` in the state of its reference env, and within the SPEC's bounds."""
    for i, env in enumerate(ref.envs):
        snap = world.snapshot(i)
        check_invariants(world.scenarios[int(world.scenario_of_env[i])], snap)
        assert snap == env.snapshot(), i


def world_record(world: World, res: StepResult, i: int = 0) -> dict:
    """Env i's tick as `RefEnv.step` reports it: the successor (before any reset), the ending."""
    o = res.next_obs
    return {
        "cell": cell_of(world, o, i),
        "heading": int(o.heading[i]),
        "sensors": readings(o, i),
        "prev_sensors": prev_readings(o, i),
        "outcome": int(res.outcome[i]),
        "terminated": bool(res.terminated[i]),
        "truncated": bool(res.truncated[i]),
        "collided": bool(res.collided[i]),
        "episode_steps": int(res.episode_steps[i]),
    }


def check_invariants(scen: Scenario, snap: dict) -> None:
    r, c = snap["cell"]
    assert scen.in_bounds((r, c)) and not scen.blocked[r, c], snap
    for m, cell in zip(scen.movers, snap["movers"], strict=True):
        assert cell in m.cells and scen.is_free(cell), snap
    assert all(0 <= v <= 3 for v in snap["sensors"] + snap["prev_sensors"]), snap
    assert snap["mover_dir"] == [d for d in snap["mover_dir"] if d in (1, -1)]


def cell_of(world: World, obs: Observation, i: int = 0) -> tuple[int, int]:
    r, c = world.row_col(obs.cell[i : i + 1])
    return int(r), int(c)


def pose(world: World, obs: Observation, i: int = 0) -> tuple[tuple[int, int], int]:
    return cell_of(world, obs, i), int(obs.heading[i])


def readings(obs: Observation, i: int = 0) -> tuple[int, int, int]:
    return tuple(int(v) for v in obs.sensors[i])


def prev_readings(obs: Observation, i: int = 0) -> tuple[int, int, int]:
    return tuple(int(v) for v in obs.prev_sensors[i])


def frame_cell(world: World, r: int, c: int) -> int:
    """Frame index of scenario cell (r, c) (ARCHITECTURE: offset (PAD, PAD) in a [Hf, Wf] frame)."""
    return (r + PAD) * world.frame_width + (c + PAD)


def obs_at(world: World, cells, headings=None) -> Observation:
    """An observation placing env i at scenario cell cells[i] (for per-cell feature checks)."""
    n = len(cells)
    cell = torch.tensor([frame_cell(world, r, c) for r, c in cells], dtype=torch.int64)
    heading = torch.tensor(headings if headings is not None else [0] * n, dtype=torch.int64)
    zeros = torch.zeros(n, 3, dtype=torch.int64)
    return Observation(cell, heading, zeros, zeros.clone())


def run_movers(world: World, ticks: int, action: int = WAIT) -> list[tuple[list, list]]:
    """Step env 0 `ticks` times with `action`; the movers' (cells, directions) after each tick."""
    out = []
    for _ in range(ticks):
        res = step(world, action)
        assert int(res.outcome[0]) == RUNNING
        snap = world.snapshot(0)
        out.append((snap["movers"], snap["mover_dir"]))
    return out


# ------------------------------------------------------------------------------------------------
# SPEC 4: actions. Tables computed by hand: from (2, 2) on an open 5x5 grid, per
# (heading, action): (new cell, new heading). Heading 0 east, 1 north, 2 west, 3 south.

RELATIVE5_TURN_MOVES = {
    (0, "forward"): ((2, 3), 0),
    (0, "backward"): ((2, 1), 0),
    (0, "turn_left"): ((1, 2), 1),
    (0, "turn_right"): ((3, 2), 3),
    (0, "wait"): ((2, 2), 0),
    (1, "forward"): ((1, 2), 1),
    (1, "backward"): ((3, 2), 1),
    (1, "turn_left"): ((2, 1), 2),
    (1, "turn_right"): ((2, 3), 0),
    (1, "wait"): ((2, 2), 1),
    (2, "forward"): ((2, 1), 2),
    (2, "backward"): ((2, 3), 2),
    (2, "turn_left"): ((3, 2), 3),
    (2, "turn_right"): ((1, 2), 1),
    (2, "wait"): ((2, 2), 2),
    (3, "forward"): ((3, 2), 3),
    (3, "backward"): ((1, 2), 3),
    (3, "turn_left"): ((2, 3), 0),
    (3, "turn_right"): ((2, 1), 2),
    (3, "wait"): ((2, 2), 3),
}
RELATIVE5_TURN_IN_PLACE = {
    (0, "forward"): ((2, 3), 0),
    (0, "backward"): ((2, 1), 0),
    (0, "turn_left"): ((2, 2), 1),
    (0, "turn_right"): ((2, 2), 3),
    (0, "wait"): ((2, 2), 0),
    (1, "forward"): ((1, 2), 1),
    (1, "backward"): ((3, 2), 1),
    (1, "turn_left"): ((2, 2), 2),
    (1, "turn_right"): ((2, 2), 0),
    (1, "wait"): ((2, 2), 1),
    (2, "forward"): ((2, 1), 2),
    (2, "backward"): ((2, 3), 2),
    (2, "turn_left"): ((2, 2), 3),
    (2, "turn_right"): ((2, 2), 1),
    (2, "wait"): ((2, 2), 2),
    (3, "forward"): ((3, 2), 3),
    (3, "backward"): ((1, 2), 3),
    (3, "turn_left"): ((2, 2), 0),
    (3, "turn_right"): ((2, 2), 2),
    (3, "wait"): ((2, 2), 3),
}
ABSOLUTE6 = {
    (0, "up"): ((1, 2), 1),
    (0, "down"): ((3, 2), 3),
    (0, "left"): ((2, 1), 2),
    (0, "right"): ((2, 3), 0),
    (0, "turn_left"): ((2, 2), 1),
    (0, "turn_right"): ((2, 2), 3),
    (1, "up"): ((1, 2), 1),
    (1, "down"): ((3, 2), 3),
    (1, "left"): ((2, 1), 2),
    (1, "right"): ((2, 3), 0),
    (1, "turn_left"): ((2, 2), 2),
    (1, "turn_right"): ((2, 2), 0),
    (2, "up"): ((1, 2), 1),
    (2, "down"): ((3, 2), 3),
    (2, "left"): ((2, 1), 2),
    (2, "right"): ((2, 3), 0),
    (2, "turn_left"): ((2, 2), 3),
    (2, "turn_right"): ((2, 2), 1),
    (3, "up"): ((1, 2), 1),
    (3, "down"): ((3, 2), 3),
    (3, "left"): ((2, 1), 2),
    (3, "right"): ((2, 3), 0),
    (3, "turn_left"): ((2, 2), 0),
    (3, "turn_right"): ((2, 2), 2),
}


@both_backends
@pytest.mark.parametrize("actions", ["relative5", "absolute6"])
def test_action_names_and_count(backend, actions):
    world, _ = make_world(backend, scenario(3, 3, (0, 0), (2, 2)), actions=actions)
    assert tuple(world.action_names) == ACTION_NAMES[actions]
    assert world.num_actions == len(ACTION_NAMES[actions])


@both_backends
@pytest.mark.parametrize(
    ("actions", "turn_moves", "table"),
    [
        ("relative5", True, RELATIVE5_TURN_MOVES),
        ("relative5", False, RELATIVE5_TURN_IN_PLACE),
        ("absolute6", True, ABSOLUTE6),
        ("absolute6", False, ABSOLUTE6),  # turn_moves only concerns relative5
    ],
)
@pytest.mark.parametrize("heading", range(4))
def test_action_table(backend, actions, turn_moves, table, heading):
    names = ACTION_NAMES[actions]
    assert set(table) == {(h, a) for h in range(4) for a in names}
    # one env per action, all starting at (2, 2) facing `heading`
    world, obs = make_world(
        backend,
        scenario(5, 5, (2, 2), (0, 0), heading=heading),
        len(names),
        actions=actions,
        turn_moves=turn_moves,
    )
    for i in range(len(names)):
        assert pose(world, obs, i) == ((2, 2), heading)
    res = step(world, *range(len(names)))
    for i, name in enumerate(names):
        assert pose(world, res.next_obs, i) == table[(heading, name)], name
        assert world.snapshot(i)["cell"] == table[(heading, name)][0]
        assert world.snapshot(i)["heading"] == table[(heading, name)][1]
    assert res.outcome.tolist() == [RUNNING] * len(names)
    assert not res.collided.any() and not res.done.any()
    assert res.episode_steps.tolist() == [1] * len(names)


@both_backends
def test_action_table_in_multi_heading_world(backend):
    """The same table with all four headings in one world (one scenario per start heading)."""
    scens = [scenario(5, 5, (2, 2), (0, 0), heading=h) for h in range(4)]
    keys = sorted(RELATIVE5_TURN_MOVES)
    world, _ = make_world(backend, scens, len(keys), scenario_of_env=[h for h, _ in keys])
    res = step(world, *[REL[a] for _, a in keys])
    assert [pose(world, res.next_obs, i) for i in range(len(keys))] == [
        RELATIVE5_TURN_MOVES[k] for k in keys
    ]


@both_backends
@pytest.mark.parametrize("heading", range(4))
def test_turn_moves_reach_every_neighbour_in_one_tick(backend, heading):
    """SPEC 4: with turn_moves each 4-neighbour is one relative5 action away, any heading."""
    world, _ = make_world(backend, scenario(5, 5, (2, 2), (0, 0), heading=heading), 5)
    res = step(world, *range(5))
    moved = {cell_of(world, res.next_obs, i) for i in range(4)}
    assert moved == {(1, 2), (3, 2), (2, 1), (2, 3)}


# ------------------------------------------------------------------------------------------------
# SPEC 3: sensors. Ray unit steps (d_row, d_col) per heading: forward, forward-left, forward-right.

RAYS = {
    EAST: ((0, 1), (-1, 1), (1, 1)),
    NORTH: ((-1, 0), (-1, -1), (-1, 1)),
    WEST: ((0, -1), (1, -1), (-1, -1)),
    SOUTH: ((1, 0), (1, 1), (1, -1)),
}
RAY_CASES = [(h, k, d) for h in range(4) for k in range(3) for d in (1, 2, 3)]


def expected(k: int, value: int) -> tuple[int, int, int]:
    out = [0, 0, 0]
    out[k] = value
    return tuple(out)


@both_backends
@pytest.mark.parametrize("heading", range(4))
def test_sensors_none_in_range(backend, heading):
    # from the centre of a 9x9 grid every ray's first 3 cells are free and inside
    world, obs = make_world(backend, scenario(9, 9, (4, 4), (0, 0), heading=heading))
    assert readings(obs) == (0, 0, 0)


@both_backends
@pytest.mark.parametrize(("heading", "k", "d"), RAY_CASES)
def test_sensor_static_obstacle(backend, heading, k, d):
    dr, dc = RAYS[heading][k]
    world, obs = make_world(
        backend,
        scenario(9, 9, (4, 4), (0, 0), obstacles=[(4 + d * dr, 4 + d * dc)], heading=heading),
    )
    assert readings(obs) == expected(k, 4 - d)
    f, left, right = readings(obs)
    feats = world.features(obs, ["sensors", "prev_sensors"])
    assert int(feats["sensors"][0]) == 16 * f + 4 * left + right
    assert int(feats["prev_sensors"][0]) == 0


def _wall_cases():
    cases = []
    for h in range(4):
        for k in range(3):
            dr, dc = RAYS[h][k]
            for d in (1, 2, 3):
                if dr:
                    cases.append((h, k, d, "row"))
                if dc:
                    cases.append((h, k, d, "col"))
    return cases


@both_backends
@pytest.mark.parametrize(("heading", "k", "d", "exit_via"), _wall_cases())
def test_sensor_wall(backend, heading, k, d, exit_via):
    """The ray leaves the 9x9 grid (through a row or a column edge) at distance d."""
    dr, dc = RAYS[heading][k]
    near = {-1: d - 1, 1: 9 - d}
    r = near[dr] if exit_via == "row" else 4
    c = near[dc] if exit_via == "col" else 4
    _, obs = make_world(backend, scenario(9, 9, (r, c), (0, 0), heading=heading))
    assert readings(obs)[k] == 4 - d


@both_backends
def test_sensor_wall_examples(backend):
    # 3x3, at the centre facing east: every ray leaves the grid at distance 2
    _, obs = make_world(backend, scenario(3, 3, (1, 1), (0, 0), heading=EAST))
    assert readings(obs) == (2, 2, 2)
    # top-left corner facing east: forward edge at 3, forward-left (north-east) at 1,
    # forward-right (south-east) along the diagonal (1,1), (2,2), then out at 3
    _, obs = make_world(backend, scenario(3, 3, (0, 0), (2, 0), heading=EAST))
    assert readings(obs) == (1, 3, 1)
    # same corner facing south: forward (1,0), (2,0), out at 3; forward-left = south-east
    # (1,1), (2,2), out at 3; forward-right = south-west: out at 1
    _, obs = make_world(backend, scenario(3, 3, (0, 0), (2, 2), heading=SOUTH))
    assert readings(obs) == (1, 1, 3)


@both_backends
@pytest.mark.parametrize(("heading", "k", "d"), RAY_CASES)
def test_sensor_mover(backend, heading, k, d):
    dr, dc = RAYS[heading][k]
    tr, tc = 4 + d * dr, 4 + d * dc
    # a two-cell patrol through the target cell that avoids the robot's start (4, 4)
    if tr == 4:
        spec = mover((tr, tc), "v", 1, [tr, tr + 1] if tr < 8 else [tr - 1, tr])
    else:
        spec = mover((tr, tc), "h", 1, [tc, tc + 1] if tc < 8 else [tc - 1, tc])
    world, obs = make_world(backend, scenario(9, 9, (4, 4), (0, 0), movers=[spec], heading=heading))
    assert world.snapshot(0)["movers"] == [(tr, tc)]
    assert readings(obs) == expected(k, 4 - d)


@both_backends
def test_sensor_first_blocked_cell_wins_and_range_is_three(backend):
    # obstacles at distance 2 and 3 forward: reading of the first one
    _, obs = make_world(backend, scenario(9, 9, (4, 4), (0, 0), obstacles=[(4, 6), (4, 7)]))
    assert readings(obs) == (2, 0, 0)
    # obstacle at distance 1 with a mover further along: 3
    s = scenario(9, 9, (4, 4), (0, 0), obstacles=[(4, 5)], movers=[mover((4, 7), "v", 1)])
    _, obs = make_world(backend, s)
    assert readings(obs) == (3, 0, 0)
    # distance 4 is out of range, forward and diagonal
    _, obs = make_world(backend, scenario(9, 9, (4, 4), (0, 0), obstacles=[(4, 8), (0, 8), (8, 8)]))
    assert readings(obs) == (0, 0, 0)


@both_backends
def test_sensor_goal_is_not_an_obstacle(backend):
    _, obs = make_world(backend, scenario(9, 9, (4, 4), (4, 5)))
    assert readings(obs) == (0, 0, 0)
    _, obs = make_world(backend, scenario(9, 9, (4, 4), (3, 5)))
    assert readings(obs) == (0, 0, 0)


@both_backends
def test_sensors_read_after_the_tick_against_new_mover_cells(backend):
    # robot waits at (4, 4) facing east; a vertical mover on column 6 moves down one row per tick:
    # (3,6) on no ray; (4,6) forward d=2; (5,6) on no ray; (6,6) forward-right d=2
    s = scenario(9, 9, (4, 4), (0, 0), movers=[mover((3, 6), "v", 1, [2, 8])])
    world, obs = make_world(backend, s)
    assert readings(obs) == (0, 0, 0)
    seen = []
    for _ in range(3):
        res = step(world, WAIT)
        seen.append((readings(res.next_obs), prev_readings(res.next_obs)))
    assert seen == [((2, 0, 0), (0, 0, 0)), ((0, 0, 0), (2, 0, 0)), ((0, 0, 2), (0, 0, 0))]


@both_backends
def test_sensors_after_a_move_use_the_new_pose(backend):
    # 5x5, robot at (2,0) facing east; obstacle at (2,3). Diagonals leave the grid at 3.
    world, obs = make_world(backend, scenario(5, 5, (2, 0), (0, 4), obstacles=[(2, 3)]))
    assert readings(obs) == (1, 1, 1)
    res = step(world, FORWARD)  # -> (2,1): obstacle at d=2; diagonals still out at 3
    assert readings(res.next_obs) == (2, 1, 1)
    assert prev_readings(res.next_obs) == (1, 1, 1)
    # turn_left (moves north to (1,1), faces north): forward (0,1), out at 2; NW (0,0), out at 2;
    # NE (0,2), out at 2
    res = step(world, TURN_LEFT)
    assert pose(world, res.next_obs) == ((1, 1), NORTH)
    assert readings(res.next_obs) == (2, 2, 2)
    assert prev_readings(res.next_obs) == (2, 1, 1)


# ------------------------------------------------------------------------------------------------
# SPEC 2: movers


@both_backends
def test_mover_bounces_at_the_grid_edge(backend):
    # row 2 of a 3x6 grid is free: the default patrol is columns 0..5
    s = scenario(3, 6, (0, 0), (0, 5), movers=[mover((2, 3), "h", 1)])
    world, _ = make_world(backend, s)
    assert world.snapshot(0)["movers"] == [(2, 3)]
    assert run_movers(world, 9) == [
        ([(2, 4)], [1]),
        ([(2, 5)], [1]),
        ([(2, 4)], [-1]),  # next cell (2,6) is off the grid: reverse and step in the same tick
        ([(2, 3)], [-1]),
        ([(2, 2)], [-1]),
        ([(2, 1)], [-1]),
        ([(2, 0)], [-1]),
        ([(2, 1)], [1]),  # (2,-1) is off the grid
        ([(2, 2)], [1]),
    ]


@both_backends
def test_mover_bounces_at_a_static_obstacle(backend):
    # obstacle at (2,4): the default patrol of a mover at (2,1) is columns 0..3
    s = scenario(3, 6, (0, 0), (0, 5), obstacles=[(2, 4)], movers=[mover((2, 1), "h", -1)])
    world, _ = make_world(backend, s)
    assert run_movers(world, 6) == [
        ([(2, 0)], [-1]),
        ([(2, 1)], [1]),
        ([(2, 2)], [1]),
        ([(2, 3)], [1]),
        ([(2, 2)], [-1]),
        ([(2, 1)], [-1]),
    ]


@both_backends
def test_mover_bounces_at_its_patrol_ends(backend):
    # vertical mover on column 1 patrolling rows 1..3 of a free 6x3 grid
    s = scenario(6, 3, (5, 0), (0, 0), movers=[mover((2, 1), "v", 1, [1, 3])])
    world, _ = make_world(backend, s)
    assert run_movers(world, 7) == [
        ([(3, 1)], [1]),
        ([(2, 1)], [-1]),  # row 4 is free but outside the patrol
        ([(1, 1)], [-1]),
        ([(2, 1)], [1]),
        ([(3, 1)], [1]),
        ([(2, 1)], [-1]),
        ([(1, 1)], [-1]),
    ]


@both_backends
def test_mover_with_two_cell_patrol_alternates(backend):
    s = scenario(3, 4, (0, 0), (0, 3), movers=[mover((2, 2), "h", 1, [1, 2])])
    world, _ = make_world(backend, s)
    assert run_movers(world, 4) == [
        ([(2, 1)], [-1]),
        ([(2, 2)], [1]),
        ([(2, 1)], [-1]),
        ([(2, 2)], [1]),
    ]


@both_backends
def test_movers_ignore_each_other(backend):
    s = scenario(3, 5, (0, 0), (0, 4), movers=[mover((1, 0), "h", 1), mover((1, 4), "h", -1)])
    world, _ = make_world(backend, s)
    assert run_movers(world, 4) == [
        ([(1, 1), (1, 3)], [1, -1]),
        ([(1, 2), (1, 2)], [1, -1]),  # they share a cell
        ([(1, 3), (1, 1)], [1, -1]),
        ([(1, 4), (1, 0)], [1, -1]),
    ]


@both_backends
def test_movers_ignore_the_robot(backend):
    # collisions do not end the episode: the mover passes through the robot's cell
    s = scenario(3, 4, (2, 0), (0, 3), heading=NORTH, movers=[mover((1, 2), "h", -1)])
    world, _ = make_world(backend, s, collision_ends_episode=False)
    res = step(world, FORWARD)  # robot -> (1,0); mover -> (1,1)
    assert not bool(res.collided[0])
    res = step(world, WAIT)  # mover -> (1,0): onto the waiting robot
    assert bool(res.collided[0]) and not bool(res.done[0])
    assert world.snapshot(0)["cell"] == (1, 0)
    assert world.snapshot(0)["movers"] == [(1, 0)]
    res = step(world, WAIT)  # mover reverses at the edge and leaves: (1,1)
    assert not bool(res.collided[0])
    assert world.snapshot(0)["movers"] == [(1, 1)]
    assert world.snapshot(0)["mover_dir"] == [1]


@both_backends
def test_mover_blocked_both_ways_stays(backend):
    # make_scenario refuses a one-cell patrol; build the Scenario directly to reach SPEC 2's
    # "if that is blocked too it stays"
    stuck = Mover(axis="h", fixed=2, lo=1, hi=1, start=1, direction=1)
    s = Scenario(name="stuck", blocked=grid(3, 3), start=(0, 0), goal=(0, 2), movers=(stuck,))
    world, _ = make_world(backend, s)
    for _ in range(3):
        res = step(world, WAIT)
        assert int(res.outcome[0]) == RUNNING
        assert world.snapshot(0)["movers"] == [(2, 1)]


@both_backends
def test_world_argument_errors(backend):
    s = scenario(3, 3, (0, 0), (2, 2))
    with pytest.raises(ValueError, match="mover_phase"):
        World([s], 1, mover_phase="sometimes", backend=backend)
    with pytest.raises(ValueError, match="num_envs"):
        World([s], 0, backend=backend)
    with pytest.raises(ValueError, match="at least one scenario"):
        World([], 1, backend=backend)
    with pytest.raises(ValueError, match="scenario_of_env"):
        World([s, s], 2, scenario_of_env=[0, 2], backend=backend)
    with pytest.raises(ValueError, match="action set"):
        World([s], 1, actions="diagonal8", backend=backend)
    with pytest.raises(RuntimeError, match="reset"):
        World([s], 1, backend=backend).step(torch.zeros(1, dtype=torch.int64))
    with pytest.raises(ValueError, match="backend"):
        World([s], 1, backend="gpu")


# ------------------------------------------------------------------------------------------------
# SPEC 2: collisions, success, timeout


def assert_collision(world, res, i=0, cell=None):
    assert int(res.outcome[i]) == COLLISION
    assert bool(res.collided[i]) and bool(res.terminated[i]) and not bool(res.truncated[i])
    if cell is not None:
        assert cell_of(world, res.next_obs, i) == cell  # the robot never enters the obstacle


@both_backends
def test_collision_with_static_obstacle(backend):
    s = scenario(3, 3, (1, 1), (0, 0), obstacles=[(1, 2)])
    world, _ = make_world(backend, s)
    res = step(world, FORWARD)
    assert_collision(world, res, cell=(1, 1))
    assert int(res.episode_steps[0]) == 1


@both_backends
@pytest.mark.parametrize(
    ("start", "heading", "action"),
    [
        ((0, 0), NORTH, FORWARD),
        ((0, 0), EAST, TURN_LEFT),  # turns north and moves off the grid
        ((0, 0), EAST, BACKWARD),  # backward from column 0 facing east
        ((2, 2), EAST, FORWARD),
        ((2, 2), EAST, TURN_RIGHT),
        ((2, 0), WEST, FORWARD),
        ((2, 0), NORTH, TURN_LEFT),
    ],
)
def test_collision_with_grid_edge(backend, start, heading, action):
    world, _ = make_world(backend, scenario(3, 3, start, (1, 1), heading=heading))
    res = step(world, action)
    assert_collision(world, res, cell=start)


@both_backends
@pytest.mark.parametrize("action", ["up", "down", "left", "right"])
def test_collision_with_edge_absolute(backend, action):
    start = {"up": (0, 1), "down": (2, 1), "left": (1, 0), "right": (1, 2)}[action]
    world, _ = make_world(backend, scenario(3, 3, start, (1, 1)), actions="absolute6")
    res = step(world, ABS[action])
    assert_collision(world, res, cell=start)


@both_backends
def test_collision_moving_into_a_movers_new_cell(backend):
    # robot (1,0) facing east; vertical mover on column 1 from (0,1) moving down -> (1,1)
    s = scenario(3, 3, (1, 0), (2, 2), movers=[mover((0, 1), "v", 1)])
    world, _ = make_world(backend, s)
    res = step(world, FORWARD)
    assert_collision(world, res, cell=(1, 0))


@both_backends
def test_no_collision_following_a_mover_into_its_old_cell(backend):
    # robot (1,0) facing east behind a mover at (1,1) moving east: it moves into the cell the
    # mover leaves (neither the mover's new cell nor a swap)
    s = scenario(3, 5, (1, 0), (2, 4), movers=[mover((1, 1), "h", 1, [1, 4])])
    world, _ = make_world(backend, s)
    for expect_robot, expect_mover in [((1, 1), (1, 2)), ((1, 2), (1, 3))]:
        res = step(world, FORWARD)
        assert int(res.outcome[0]) == RUNNING and not bool(res.collided[0])
        assert world.snapshot(0)["cell"] == expect_robot
        assert world.snapshot(0)["movers"] == [expect_mover]


@both_backends
@pytest.mark.parametrize("goal", [(0, 4), (1, 2)])
def test_swap_collision(backend, goal):
    # 3x5; robot at (2,0) facing east; mover on row 1 from (1,4) moving west
    s = scenario(3, 5, (2, 0), goal, movers=[mover((1, 4), "h", -1)])
    world, _ = make_world(backend, s)
    res = step(world, TURN_LEFT)  # robot -> (1,0) facing north; mover -> (1,3)
    assert int(res.outcome[0]) == RUNNING
    res = step(world, TURN_RIGHT)  # robot -> (1,1) facing east; mover -> (1,2)
    assert int(res.outcome[0]) == RUNNING
    assert world.snapshot(0)["cell"] == (1, 1) and world.snapshot(0)["movers"] == [(1, 2)]
    # robot -> (1,2) while the mover -> (1,1): they swap cells. With the goal at (1,2),
    # collision still takes precedence over success.
    res = step(world, FORWARD)
    assert_collision(world, res, cell=(1, 1))


@both_backends
def test_mover_moving_into_a_waiting_robot(backend):
    s = scenario(3, 4, (2, 0), (0, 3), heading=NORTH, movers=[mover((1, 3), "h", -1)])
    world, _ = make_world(backend, s)
    res = step(world, FORWARD)  # robot -> (1,0); mover -> (1,2)
    assert int(res.outcome[0]) == RUNNING
    res = step(world, WAIT)  # mover -> (1,1)
    assert int(res.outcome[0]) == RUNNING
    res = step(world, WAIT)  # mover -> (1,0), the robot's cell
    assert_collision(world, res, cell=(1, 0))
    assert int(res.episode_steps[0]) == 3


@both_backends
@pytest.mark.parametrize("ends", [True, False])
def test_collision_takes_precedence_over_success(backend, ends):
    # the goal (1,1) is the robot's candidate and the mover's new cell
    s = scenario(3, 3, (1, 0), (1, 1), movers=[mover((0, 1), "v", 1)])
    world, _ = make_world(backend, s, collision_ends_episode=ends)
    res = step(world, FORWARD)
    assert bool(res.collided[0])
    assert int(res.outcome[0]) == (COLLISION if ends else RUNNING)
    assert bool(res.terminated[0]) == ends
    assert cell_of(world, res.next_obs) == (1, 0)


@both_backends
@pytest.mark.parametrize(
    ("actions", "start", "heading", "goal", "sequence"),
    [
        ("relative5", (0, 0), EAST, (0, 2), [FORWARD, FORWARD]),
        ("relative5", (0, 2), EAST, (0, 0), [BACKWARD, BACKWARD]),
        ("relative5", (2, 0), EAST, (0, 1), [TURN_LEFT, TURN_RIGHT, TURN_LEFT]),
        ("absolute6", (2, 2), EAST, (0, 1), [ABS["up"], ABS["left"], ABS["up"]]),
    ],
)
def test_goal_reached(backend, actions, start, heading, goal, sequence):
    world, _ = make_world(backend, scenario(3, 3, start, goal, heading=heading), actions=actions)
    for t, a in enumerate(sequence, start=1):
        res = step(world, a)
        if t < len(sequence):
            assert int(res.outcome[0]) == RUNNING and not bool(res.done[0])
    assert int(res.outcome[0]) == SUCCESS
    assert bool(res.terminated[0]) and not bool(res.truncated[0]) and not bool(res.collided[0])
    assert int(res.episode_steps[0]) == len(sequence)
    assert cell_of(world, res.next_obs) == goal
    assert pose(world, res.obs) == (start, heading)  # auto-reset


@both_backends
def test_timeout_is_truncation(backend):
    world, _ = make_world(backend, scenario(3, 3, (1, 1), (0, 0)), max_steps=3)
    for t in (1, 2):
        res = step(world, WAIT)
        assert int(res.outcome[0]) == RUNNING and not bool(res.done[0])
        assert int(res.episode_steps[0]) == t
    res = step(world, WAIT)
    assert int(res.outcome[0]) == TIMEOUT
    assert bool(res.truncated[0]) and not bool(res.terminated[0])
    assert int(res.episode_steps[0]) == 3
    assert world.snapshot(0)["steps"] == 0  # reset
    res = step(world, WAIT)
    assert int(res.outcome[0]) == RUNNING and int(res.episode_steps[0]) == 1


@both_backends
def test_default_max_steps_is_4hw(backend):
    world, _ = make_world(backend, scenario(2, 3, (0, 0), (1, 2)))
    for _ in range(4 * 2 * 3 - 1):
        res = step(world, WAIT)
        assert int(res.outcome[0]) == RUNNING
    res = step(world, WAIT)
    assert int(res.outcome[0]) == TIMEOUT and int(res.episode_steps[0]) == 24


@both_backends
def test_terminal_outcomes_on_the_last_tick_are_not_truncations(backend):
    s = scenario(3, 3, (1, 1), (1, 2), obstacles=[(0, 1)], heading=NORTH)
    world, _ = make_world(backend, s, 2, max_steps=1)
    res = step(world, FORWARD, TURN_RIGHT)  # env 0 hits the obstacle, env 1 reaches the goal
    assert res.outcome.tolist() == [COLLISION, SUCCESS]
    assert res.terminated.tolist() == [True, True]
    assert res.truncated.tolist() == [False, False]
    # without collision_ends_episode, a collision on the last tick is a timeout
    world, _ = make_world(backend, s, 1, max_steps=1, collision_ends_episode=False)
    res = step(world, FORWARD)
    assert int(res.outcome[0]) == TIMEOUT and bool(res.collided[0])
    assert bool(res.truncated[0]) and not bool(res.terminated[0])


@both_backends
def test_collision_does_not_end_episode_when_disabled(backend):
    s = scenario(3, 3, (1, 1), (0, 0), obstacles=[(1, 2)])
    world, _ = make_world(backend, s, collision_ends_episode=False)
    res = step(world, FORWARD)  # into the obstacle
    assert bool(res.collided[0]) and int(res.outcome[0]) == RUNNING
    assert not bool(res.terminated[0]) and not bool(res.truncated[0])
    assert pose(world, res.next_obs) == ((1, 1), EAST) and pose(world, res.obs) == ((1, 1), EAST)
    assert world.snapshot(0)["steps"] == 1
    res = step(world, TURN_LEFT)  # -> (0,1) facing north
    assert not bool(res.collided[0]) and pose(world, res.obs) == ((0, 1), NORTH)
    res = step(world, FORWARD)  # off the grid
    assert bool(res.collided[0]) and int(res.outcome[0]) == RUNNING
    assert pose(world, res.obs) == ((0, 1), NORTH)
    assert world.snapshot(0)["steps"] == 3
    res = step(world, TURN_LEFT)  # -> (0,0) facing west: the goal
    assert int(res.outcome[0]) == SUCCESS and int(res.episode_steps[0]) == 4


# ------------------------------------------------------------------------------------------------
# SPEC 2: auto-reset


@both_backends
def test_auto_reset_only_resets_the_finished_env(backend):
    # 3x3, robot at (1,1) facing north, goal (1,2); vertical mover on column 0 from (0,0) down
    s = scenario(3, 3, (1, 1), (1, 2), heading=NORTH, movers=[mover((0, 0), "v", 1)])
    world, obs0 = make_world(backend, s, 2)
    # facing north at (1,1): forward out at 2, NW = mover at (0,0): 3, NE out at 2
    assert readings(obs0, 0) == readings(obs0, 1) == (2, 3, 2)
    res = step(world, TURN_RIGHT, WAIT)  # env 0 turns east onto the goal
    assert res.outcome.tolist() == [SUCCESS, RUNNING]
    assert res.done.tolist() == [True, False]
    # next_obs: the pre-reset pose. At (1,2) facing east every ray leaves the grid at 1.
    assert pose(world, res.next_obs, 0) == ((1, 2), EAST)
    assert readings(res.next_obs, 0) == (3, 3, 3)
    assert prev_readings(res.next_obs, 0) == (2, 3, 2)
    # obs: back at the start, heading = start_heading, prev_sensors zeros, movers at their start
    assert pose(world, res.obs, 0) == ((1, 1), NORTH)
    assert readings(res.obs, 0) == (2, 3, 2)
    assert prev_readings(res.obs, 0) == (0, 0, 0)
    snap0 = world.snapshot(0)
    assert snap0["steps"] == 0 and snap0["movers"] == [(0, 0)] and snap0["mover_dir"] == [1]
    # env 1 untouched: obs == next_obs; mover moved to (1,0), NW ray now (0,0) free, out at 2
    for o in (res.obs, res.next_obs):
        assert pose(world, o, 1) == ((1, 1), NORTH)
        assert readings(o, 1) == (2, 2, 2)
        assert prev_readings(o, 1) == (2, 3, 2)
    snap1 = world.snapshot(1)
    assert snap1["steps"] == 1 and snap1["movers"] == [(1, 0)]
    # the returned tensors are not changed by later ticks
    kept = [t.clone() for t in (res.obs.cell, res.next_obs.cell, res.next_obs.sensors)]
    kept += [res.obs.prev_sensors.clone(), res.next_obs.prev_sensors.clone()]
    res2 = step(world, WAIT, WAIT)
    for a, b in zip(
        kept,
        [res.obs.cell, res.next_obs.cell, res.next_obs.sensors]
        + [res.obs.prev_sensors, res.next_obs.prev_sensors],
        strict=True,
    ):
        assert torch.equal(a, b)
    assert world.snapshot(0)["steps"] == 1 and world.snapshot(0)["movers"] == [(1, 0)]
    assert world.snapshot(1)["steps"] == 2 and world.snapshot(1)["movers"] == [(2, 0)]
    assert prev_readings(res2.next_obs, 0) == (2, 3, 2)


@both_backends
def test_auto_reset_after_collision_and_timeout(backend):
    s = scenario(3, 3, (1, 1), (0, 0), obstacles=[(1, 2)])
    world, _ = make_world(backend, s, 3, max_steps=2)
    res = step(world, FORWARD, TURN_RIGHT, WAIT)  # env0 collides; env1 -> (2,1) south
    assert res.outcome.tolist() == [COLLISION, RUNNING, RUNNING]
    assert pose(world, res.obs, 0) == ((1, 1), EAST)
    assert pose(world, res.obs, 1) == ((2, 1), SOUTH)
    res = step(world, WAIT, WAIT, WAIT)
    assert res.outcome.tolist() == [RUNNING, TIMEOUT, TIMEOUT]
    assert pose(world, res.next_obs, 1) == ((2, 1), SOUTH)
    assert pose(world, res.obs, 1) == ((1, 1), EAST)
    assert [world.snapshot(i)["steps"] for i in range(3)] == [1, 0, 0]


# ------------------------------------------------------------------------------------------------
# SPEC 2: mover_phase random

PHASE_SCENARIO_ARGS = dict(
    h=6,
    w=6,
    start=(0, 0),
    goal=(5, 0),
    movers=[mover((1, 2), "h", 1, [1, 4]), mover((3, 5), "v", -1, [2, 5])],
)


def phase_scenario(heading=0):
    a = PHASE_SCENARIO_ARGS
    return scenario(a["h"], a["w"], a["start"], a["goal"], movers=a["movers"], heading=heading)


def phases(world: World) -> list[tuple]:
    out = []
    for i in range(world.num_envs):
        snap = world.snapshot(i)
        out.append(tuple(zip(snap["movers"], snap["mover_dir"], strict=True)))
    return out


@both_backends
def test_random_phase_covers_patrols_and_directions(backend):
    scen = phase_scenario()
    patrols = [set(m.patrol_cells) for m in scen.movers]
    assert patrols == [{(1, 1), (1, 2), (1, 3), (1, 4)}, {(2, 5), (3, 5), (4, 5), (5, 5)}]
    world = World([scen], 250, mover_phase="random", seed=3, backend=backend)
    seen = [Counter(), Counter()]
    for _ in range(4):
        world.reset()
        for ph in phases(world):
            for m, (cell, d) in enumerate(ph):
                assert cell in patrols[m] and d in (1, -1)
                seen[m][(cell, d)] += 1
    for m in range(2):
        assert set(seen[m]) == {(c, d) for c in patrols[m] for d in (1, -1)}
        # roughly uniform over the 8 (cell, direction) pairs of 1000 draws
        assert min(seen[m].values()) > 1000 / 8 * 0.6
        cells = Counter()
        for (c, _), n in seen[m].items():
            cells[c] += n
        assert min(cells.values()) > 1000 / 4 * 0.75


@both_backends
def test_random_phase_is_redrawn_at_auto_reset(backend):
    # facing north at (0,0): forward collides every tick, so every env resets every tick
    scen = phase_scenario(heading=NORTH)
    world, _ = make_world(backend, scen, 100, mover_phase="random", seed=5)
    patrols = [set(m.patrol_cells) for m in scen.movers]
    seen = [set(), set()]
    first = phases(world)
    changed = 0
    for _ in range(10):
        res = step(world, *[FORWARD] * 100)
        assert res.outcome.tolist() == [COLLISION] * 100
        now = phases(world)
        changed += sum(a != b for a, b in zip(first, now, strict=True))
        for ph in now:
            for m, (cell, d) in enumerate(ph):
                assert cell in patrols[m]
                seen[m].add((cell, d))
        assert all(world.snapshot(i)["steps"] == 0 for i in range(100))
    assert changed > 500
    for m in range(2):
        assert seen[m] == {(c, d) for c in patrols[m] for d in (1, -1)}


def _trajectory(backend: str, seed: int, ticks: int = 30, envs: int = 16) -> list:
    world, _ = make_world(backend, phase_scenario(), envs, mover_phase="random", seed=seed)
    rng = np.random.default_rng(123)
    out = [[world.snapshot(i) for i in range(envs)]]
    for _ in range(ticks):
        res = step(world, *rng.integers(0, 5, envs).tolist())
        out.append([world.snapshot(i) for i in range(envs)] + [res.outcome.tolist()])
    return out


@both_backends
def test_random_phase_same_seed_same_run_different_seed_differs(backend):
    a, b, c = _trajectory(backend, 11), _trajectory(backend, 11), _trajectory(backend, 12)
    assert a == b
    assert a[0] != c[0]  # initial phases differ
    assert a != c


@both_backends
def test_fixed_phase_uses_configured_start_and_direction(backend):
    world, _ = make_world(backend, phase_scenario(), 5, mover_phase="fixed", seed=1)
    assert phases(world) == [(((1, 2), 1), ((3, 5), -1))] * 5


# ------------------------------------------------------------------------------------------------
# SPEC 3, 5: features

NEIGHBOUR_SECTORS = {
    (-1, -1): 0,  # top-left
    (-1, 0): 1,  # top
    (-1, 1): 2,  # top-right
    (0, 1): 3,  # right
    (1, 1): 4,  # bottom-right
    (1, 0): 5,  # bottom
    (1, -1): 6,  # bottom-left
    (0, -1): 7,  # left
}
OFF_AXIS_SECTORS = {  # (d_row, d_col) robot -> goal: sector (45-degree sectors around compass)
    (-1, 3): 3,  # 18 deg above east
    (-2, 3): 2,  # 34 deg: north-east sector (22.5..67.5)
    (-3, 2): 2,  # 56 deg
    (-3, 1): 1,  # 72 deg: north
    (-3, -1): 1,
    (-3, -2): 0,  # 124 deg: north-west
    (-1, -3): 7,  # 162 deg: west
    (2, -3): 6,  # -146 deg: south-west
    (3, -1): 5,  # -108 deg: south
    (3, 2): 4,  # -56 deg: south-east
    (1, 3): 3,  # -18 deg: east
    (0, 3): 3,
    (-3, 0): 1,
    (3, 3): 4,
}


@both_backends
@pytest.mark.parametrize("table", [NEIGHBOUR_SECTORS, OFF_AXIS_SECTORS])
def test_goal_direction_sectors(backend, table):
    vectors = sorted(table)
    scens = [scenario(7, 7, (3, 3), (3 + dr, 3 + dc)) for dr, dc in vectors]
    world, obs = make_world(backend, scens, len(scens))
    got = world.features(obs, ["goal_direction"])["goal_direction"].tolist()
    assert got == [table[v] for v in vectors]


@both_backends
def test_goal_direction_every_cell_is_the_nearest_compass_direction(backend):
    goal = (2, 4)
    cells = [(r, c) for r in range(6) for c in range(7) if (r, c) != goal]
    world, _ = make_world(backend, scenario(6, 7, (0, 0), goal), len(cells))
    got = world.features(obs_at(world, cells), ["goal_direction"])["goal_direction"].tolist()
    unit = {s: (dr / math.hypot(dr, dc), dc / math.hypot(dr, dc))
            for (dr, dc), s in NEIGHBOUR_SECTORS.items()}  # fmt: skip
    for (r, c), sector in zip(cells, got, strict=True):
        v = (goal[0] - r, goal[1] - c)
        best = max(unit, key=lambda s: v[0] * unit[s][0] + v[1] * unit[s][1])
        assert sector == best, (r, c)


@both_backends
def test_position_feature_is_row_major(backend):
    world, obs = make_world(backend, scenario(4, 6, (3, 5), (0, 0)), 24)
    cells = [(r, c) for r in range(4) for c in range(6)]
    got = world.features(obs_at(world, cells), ["position"])["position"].tolist()
    assert got == [r * 6 + c for r, c in cells]
    assert world.feature_radices()["position"] == 24
    # through the tick: start (3,5) = 23; backward facing east -> (3,4) = 22
    assert world.features(obs, ["position"])["position"].tolist() == [23] * 24
    res = step(world, *[BACKWARD] * 24)
    assert world.features(res.obs, ["position"])["position"].tolist() == [22] * 24


@both_backends
def test_heading_and_prev_sensors_features(backend):
    s = scenario(9, 9, (4, 4), (0, 0), movers=[mover((3, 6), "v", 1, [2, 8])])
    world, obs = make_world(backend, s)
    feats = world.features(obs, ["heading", "sensors", "prev_sensors"])
    assert [int(feats[k][0]) for k in ("heading", "sensors", "prev_sensors")] == [0, 0, 0]
    res = step(world, WAIT)  # forward reading 2 (see the mover test above)
    feats = world.features(res.obs, ["sensors", "prev_sensors"])
    assert int(feats["sensors"][0]) == 2 * 16 and int(feats["prev_sensors"][0]) == 0
    res = step(world, TURN_LEFT)  # -> (3,4) facing north; mover at (5,6): nothing in range
    feats = world.features(res.obs, ["heading", "sensors", "prev_sensors"])
    assert int(feats["heading"][0]) == NORTH
    assert int(feats["sensors"][0]) == 0 and int(feats["prev_sensors"][0]) == 2 * 16


# ------------------------------------------------------------------------------------------------
# The reference itself


def test_reference_agrees_on_the_hand_built_swap():
    """Sanity check of the reference alone on a hand-computed case (the swap test above)."""
    s = scenario(3, 5, (2, 0), (0, 4), movers=[mover((1, 4), "h", -1)])
    ref = RefBatch.build([s], 1, RefConfig(features=(), mover_phase="fixed"))
    ref.reset()
    assert [ref.step([a])[0]["outcome"] for a in (TURN_LEFT, TURN_RIGHT, FORWARD)] == [
        RUNNING,
        RUNNING,
        COLLISION,
    ]
    assert ref.envs[0].snapshot()["cell"] == (2, 0)  # reset


# ------------------------------------------------------------------------------------------------
# property tests

PROPERTY = settings(max_examples=50, deadline=None)


def reachable(blocked: np.ndarray, start, goal) -> bool:
    h, w = blocked.shape
    seen, todo = {start}, deque([start])
    while todo:
        r, c = todo.popleft()
        if (r, c) == goal:
            return True
        for dr, dc in ((0, 1), (1, 0), (0, -1), (-1, 0)):
            n = (r + dr, c + dc)
            if 0 <= n[0] < h and 0 <= n[1] < w and not blocked[n] and n not in seen:
                seen.add(n)
                todo.append(n)
    return False


class _Reject(Exception):
    pass


def build_scenario(integer, pick, *, max_side=8, min_movers=0, max_movers=3) -> Scenario:
    """A random small scenario; `integer(lo, hi)` and `pick(seq)` are the source of choices.

    Obstacles cover about 20% of the cells; start and goal are free and connected; each mover
    gets a patrol (explicit, or the default maximal run) of >= 2 free cells avoiding the start.
    Raises `_Reject` for unusable draws (fewer than 2 free cells, goal unreachable).
    """
    h = integer(1, max_side)
    w = integer(2 if h == 1 else 1, max_side)
    blocked = np.array([integer(0, 9) >= 8 for _ in range(h * w)]).reshape(h, w)
    free = [(r, c) for r in range(h) for c in range(w) if not blocked[r, c]]
    if len(free) < 2:
        raise _Reject
    start = pick(free)
    goal = pick([c for c in free if c != start])
    if not reachable(blocked, start, goal):
        raise _Reject
    movers = []
    for _ in range(integer(min_movers, max_movers)):
        cell = pick([c for c in free if c != start])
        axis = pick("hv")
        direction = pick([1, -1])
        fixed, along, n = (cell[0], cell[1], w) if axis == "h" else (cell[1], cell[0], h)

        def at(t, fixed=fixed, axis=axis):
            return (fixed, t) if axis == "h" else (t, fixed)

        def ok(t, n=n, at=at):
            return 0 <= t < n and not blocked[at(t)]

        lo = hi = along
        while ok(lo - 1) and at(lo - 1) != start:
            lo -= 1
        while ok(hi + 1) and at(hi + 1) != start:
            hi += 1
        if lo == hi:
            continue
        full = not ok(lo - 1) and not ok(hi + 1)  # the maximal free run (start not on it)
        if full and pick([True, False]):
            movers.append(mover(cell, axis, direction))
            continue
        p_lo, p_hi = integer(lo, along), integer(along, hi)
        if p_lo == p_hi:
            p_hi, p_lo = (along + 1, p_lo) if along < hi else (p_hi, along - 1)
        movers.append(mover(cell, axis, direction, [p_lo, p_hi]))
    try:
        return make_scenario(blocked, start, goal, movers=movers, start_heading=integer(0, 3))
    except MapError:
        raise _Reject from None


@st.composite
def small_scenarios(draw, max_side: int = 8, max_movers: int = 3) -> Scenario:
    try:
        return build_scenario(
            lambda lo, hi: draw(st.integers(lo, hi)),
            lambda seq: draw(st.sampled_from(seq)),
            max_side=max_side,
            max_movers=max_movers,
        )
    except _Reject:
        assume(False)


def seeded_scenarios(seed: int, count: int, **kw) -> list[Scenario]:
    rng = np.random.default_rng(seed)
    out = []
    while len(out) < count:
        try:
            out.append(
                build_scenario(
                    lambda lo, hi: int(rng.integers(lo, hi + 1)),
                    lambda seq: seq[int(rng.integers(len(seq)))],
                    **kw,
                )
            )
        except _Reject:
            pass
    return out


world_options = st.fixed_dictionaries(
    {
        "actions": st.sampled_from(
            [("relative5", True), ("relative5", False), ("absolute6", True)]
        ),
        "collision_ends_episode": st.booleans(),
        "max_steps": st.one_of(st.none(), st.integers(1, 25)),
    }
)


def world_kwargs(opts: dict) -> dict:
    actions, turn_moves = opts["actions"]
    return {
        "actions": actions,
        "turn_moves": turn_moves,
        "collision_ends_episode": opts["collision_ends_episode"],
        "max_steps": opts["max_steps"],
    }


action_lists = st.lists(st.integers(0, 5), min_size=10, max_size=40)


def compare_with_reference(backend, scen, kw, acts, mover_phase="fixed", seed=0) -> None:
    """Step a one-env World and its reference twin with `acts` (see `step`)."""
    compare_batch_with_reference(backend, [scen], [0], kw, [acts], mover_phase, seed)


def compare_batch_with_reference(
    backend, scens, which, kw, seqs, mover_phase="fixed", seed=0
) -> None:
    """A World of len(which) envs (env i on scens[which[i]], actions seqs[i]) and its reference
    twin: every tick's result and every env's state agree (`step`), phases drawn by the world."""
    world, _ = make_world(
        backend, scens, len(which), mover_phase=mover_phase, seed=seed, scenario_of_env=which, **kw
    )
    for t in range(len(seqs[0])):
        step(world, *[seq[t] % world.num_actions for seq in seqs])


@both_backends
@PROPERTY
@given(scen=small_scenarios(), opts=world_options, acts=action_lists)
def test_property_world_matches_reference(backend, scen, opts, acts):
    """World (one env, fixed phases) == the reference tick by tick, sensors and outcomes too."""
    compare_with_reference(backend, scen, world_kwargs(opts), acts)


@both_backends
@PROPERTY
@given(scen=small_scenarios(), opts=world_options, acts=action_lists, seed=st.integers(0, 99))
def test_property_random_phase_matches_reference(backend, scen, opts, acts, seed):
    compare_with_reference(backend, scen, world_kwargs(opts), acts, mover_phase="random", seed=seed)


@both_backends
@PROPERTY
@given(
    scens=st.lists(small_scenarios(max_side=6), min_size=1, max_size=3),
    opts=world_options,
    seed=st.integers(0, 99),
    phase=st.sampled_from(["random", "fixed"]),
    data=st.data(),
)
def test_property_multi_scenario_world_matches_reference(backend, scens, opts, seed, phase, data):
    """Several envs over several scenarios (padded frame, padding movers) against the reference."""
    B = data.draw(st.integers(1, 5))
    which = data.draw(st.lists(st.integers(0, len(scens) - 1), min_size=B, max_size=B))
    T = data.draw(st.integers(5, 30))
    seqs = [data.draw(st.lists(st.integers(0, 5), min_size=T, max_size=T)) for _ in range(B)]
    compare_batch_with_reference(backend, scens, which, world_kwargs(opts), seqs, phase, seed)


OPTION_GRID = [
    {"actions": at, "collision_ends_episode": ends, "max_steps": ms}
    for at in [("relative5", True), ("relative5", False), ("absolute6", True)]
    for ends in (True, False)
    for ms in (None, 12)
]


@both_backends
def test_world_matches_reference_on_seeded_random_maps(backend):
    """A wider deterministic sweep than hypothesis' examples: 120 maps, all with movers."""
    rng = np.random.default_rng(2024)
    for k, scen in enumerate(seeded_scenarios(7, 120, min_movers=1)):
        opts = OPTION_GRID[k % len(OPTION_GRID)]
        acts = rng.integers(0, 6, 40).tolist()
        phase = "random" if k % 2 else "fixed"
        compare_with_reference(backend, scen, world_kwargs(opts), acts, mover_phase=phase, seed=k)


@both_backends
@pytest.mark.parametrize("name", ["corridor20", "dynamic5x16", "dynamic35"])
def test_shipped_envs_match_reference(backend, name):
    (scen,) = load_env(name)
    assert scen.movers
    rng = np.random.default_rng(len(name))
    for k, opts in enumerate(OPTION_GRID[:4]):
        acts = rng.integers(0, 6, 120).tolist()
        compare_with_reference(
            backend, scen, world_kwargs(opts), acts, mover_phase="random", seed=k
        )


@both_backends
def test_loaded_map_with_configured_movers_matches_reference(backend):
    movers = [mover((6, 4), "v", 1), mover((3, 2), "h", -1, [0, 5])]
    scen = load_scenario("static8", movers=movers, start_heading=SOUTH)
    assert [m.patrol_cells[0] for m in scen.movers] == [(0, 4), (3, 0)]
    assert [len(m.patrol_cells) for m in scen.movers] == [8, 6]
    rng = np.random.default_rng(8)
    for k, opts in enumerate(OPTION_GRID):
        acts = rng.integers(0, 6, 60).tolist()
        phase = "random" if k % 2 else "fixed"
        compare_with_reference(backend, scen, world_kwargs(opts), acts, mover_phase=phase, seed=k)


@both_backends
@PROPERTY
@given(scen=small_scenarios(), opts=world_options, data=st.data())
def test_property_batched_equals_single(backend, scen, opts, data):
    kw = world_kwargs(opts)
    B = data.draw(st.integers(2, 4))
    T = data.draw(st.integers(1, 40))
    seqs = [data.draw(st.lists(st.integers(0, 5), min_size=T, max_size=T)) for _ in range(B)]
    batch, obs = make_world(backend, scen, B, **kw)
    singles = [make_world(backend, scen, 1, **kw)[0] for _ in range(B)]
    prev_obs_sensors = [readings(obs, i) for i in range(B)]
    for t in range(T):
        acts = [seqs[i][t] % batch.num_actions for i in range(B)]
        res = step(batch, *acts)
        feats = batch.features(res.obs, ALL_FEATURES)
        for i, single in enumerate(singles):
            r1 = step(single, acts[i])
            assert world_record(batch, res, i) == world_record(single, r1)
            snap = batch.snapshot(i)
            assert snap == single.snapshot(0)
            check_invariants(scen, snap)
            f1 = single.features(r1.obs, ALL_FEATURES)
            assert {k: int(v[i]) for k, v in feats.items()} == {k: int(v[0]) for k, v in f1.items()}
            # prev_sensors of the successor are the readings the env acted on
            assert prev_readings(res.next_obs, i) == prev_obs_sensors[i]
            prev_obs_sensors[i] = readings(res.obs, i)
            if bool(res.done[i]):
                assert prev_readings(res.obs, i) == (0, 0, 0)


@both_backends
@PROPERTY
@given(
    scens=st.lists(small_scenarios(max_side=7), min_size=2, max_size=2),
    opts=world_options,
    data=st.data(),
)
def test_property_multi_scenario_equals_single_scenario_worlds(backend, scens, opts, data):
    kw = world_kwargs(opts)
    B = data.draw(st.integers(2, 4))
    which = data.draw(st.lists(st.integers(0, 1), min_size=B, max_size=B))
    T = data.draw(st.integers(1, 30))
    seqs = [data.draw(st.lists(st.integers(0, 5), min_size=T, max_size=T)) for _ in range(B)]
    multi, _ = make_world(backend, scens, B, scenario_of_env=which, **kw)
    assert (multi.height, multi.width) == (
        max(s.height for s in scens),
        max(s.width for s in scens),
    )
    singles = [make_world(backend, scens[k], 1, **kw)[0] for k in which]
    for t in range(T):
        acts = [seqs[i][t] % multi.num_actions for i in range(B)]
        res = step(multi, *acts)
        feats = multi.features(res.obs, ALL_FEATURES)
        for i, single in enumerate(singles):
            r1 = step(single, acts[i])
            assert world_record(multi, res, i) == world_record(single, r1)
            snap = multi.snapshot(i)
            assert snap == single.snapshot(0)
            check_invariants(scens[which[i]], snap)
            f1 = single.features(r1.obs, ALL_FEATURES)
            r, c = snap["cell"]
            # position is row-major in the common (largest) frame
            assert int(feats["position"][i]) == r * multi.width + c
            assert int(f1["position"][0]) == r * single.width + c
            for name in ALL_FEATURES[1:]:
                assert int(feats[name][i]) == int(f1[name][0]), name


def _sensed_or_met(dr: int, dc: int) -> bool:
    """A mover at (dr, dc) from the robot lies on a sensor ray of some heading (the eight
    compass directions, distance 1..3) or within two steps of it (the cell ahead's prediction
    and the shield look at a mover on or next to a cell one step away)."""
    on_ray = max(abs(dr), abs(dc)) <= 3 and (dr == 0 or dc == 0 or abs(dr) == abs(dc))
    return on_ray or abs(dr) + abs(dc) <= 2


def test_mover_near_masks_name_exactly_the_movers_a_cell_can_sense_or_meet():
    """The kernels skip the movers whose bit `mover_near` leaves clear at the robot's cell: for
    every free cell of every shipped map with movers (three scenarios in one world, so in its
    common frame) the bit of mover m is set iff a cell of m's patrol is sensed or met from it,
    found here from rows and columns."""
    from hybridq.world.frame import frame_cell

    scens = [s for name in ("dynamic35", "dynamic5x16", "corridor20") for s in load_env(name)]
    world = World(scens, len(scens), backend="torch", scenario_of_env=torch.arange(len(scens)))
    tables = world.tables
    F, Wf = tables.cell_row.shape[0], tables.frame_width
    culled = 0
    for i, scen in enumerate(scens):
        assert int(world.frame_offset[i]) == i * F
        free = np.argwhere(~scen.blocked)
        for m, mv in enumerate(scen.movers):
            patrol = np.array(mv.patrol_cells)
            for r, c in free:
                want = any(_sensed_or_met(pr - r, pc - c) for pr, pc in patrol)
                have = bool((int(tables.mover_near[i * F + frame_cell(r, c, Wf)]) >> m) & 1)
                assert have == want, (scen.name, m, (r, c))
                culled += not have
    assert culled > 0  # the cells far from a patrol skip it


def test_world_of_more_than_63_movers_steps_as_the_torch_world():
    """`mover_near` has 63 usable bits: a world of more movers names them all at every cell
    (the kernels then look at each), and its fused step is the torch step's, prediction too."""
    from hybridq.world.tables import mover_near_masks, mover_slots

    movers = [mover((r, 1 + r % 8), "h", 1 if r % 2 else -1, [1, 8]) for r in range(1, 67)]
    scen = scenario(68, 10, (0, 0), (67, 9), movers=movers)
    slots = mover_slots([scen], 16)
    assert slots.first.shape == (1, 66)
    assert (mover_near_masks(slots, 74 * 16, 16) == -1).all()
    worlds = [World([scen], 8, backend=b, predict_ahead=True, seed=3) for b in ("torch", "fused")]
    for w in worlds:
        w.reset()
    g = torch.Generator().manual_seed(2)
    sensed = predicted = 0
    for t in range(150):
        actions = torch.randint(0, worlds[0].num_actions, (8,), generator=g)
        ra, rb = (w.step(actions) for w in worlds)
        for o in ("obs", "next_obs"):
            for k in ("cell", "heading", "sensors", "mover_ahead"):
                a, b = getattr(getattr(ra, o), k), getattr(getattr(rb, o), k)
                assert torch.equal(a, b), (t, o, k)
        assert torch.equal(ra.outcome, rb.outcome), t
        sensed += int(ra.obs.sensors.ne(0).sum())
        predicted += int(ra.obs.mover_ahead.ne(0).sum())
    assert sensed > 0 and predicted > 0
