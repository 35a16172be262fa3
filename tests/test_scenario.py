"""Map loading (plain and Moving AI), the shipped maps and their env configs, mover motion."""

from __future__ import annotations

import random
from collections import deque
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hybridq.maps.movers import MoverShape, advance_mover
from hybridq.maps.scenario import (
    HEADING_DELTAS,
    MAPS_DIR,
    MapError,
    Mover,
    Scenario,
    load_movingai_scenarios,
    load_scenario,
    make_scenario,
    parse_movingai_map,
    parse_plain_map,
    read_scen,
    shipped_maps,
)
from hybridq.world.env_configs import ENV_CONF_DIR, load_env_yaml, scenario_from_env_config

MOVINGAI_DIR = Path(__file__).resolve().parents[1] / "hybridq" / "maps" / "movingai"

SHIPPED = {  # SPEC 9: env -> (size, number of movers, (horizontal, vertical))
    "corridor20": ((20, 20), 2, (1, 1)),
    "static8": ((8, 8), 0, (0, 0)),
    "static35": ((35, 35), 0, (0, 0)),
    "dynamic5x16": ((5, 16), 3, (0, 3)),
    "dynamic35": ((35, 35), 6, (3, 3)),
}
DYNAMIC = [name for name, (_, n, _) in SHIPPED.items() if n]


# ---------------------------------------------------------------------------------------------
# helpers


def bfs(blocked: np.ndarray, src: tuple[int, int]) -> np.ndarray:
    """4-connected BFS distances from src (-1 = unreachable)."""
    h, w = blocked.shape
    dist = np.full((h, w), -1, dtype=np.int64)
    dist[src] = 0
    queue = deque([src])
    while queue:
        r, c = queue.popleft()
        for dr, dc in HEADING_DELTAS:
            n = (r + dr, c + dc)
            if 0 <= n[0] < h and 0 <= n[1] < w and not blocked[n] and dist[n] < 0:
                dist[n] = dist[r, c] + 1
                queue.append(n)
    return dist


def write_map(tmp_path: Path, text: str, name: str = "bad.map") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def map_error(tmp_path: Path, text: str, **kw) -> str:
    path = write_map(tmp_path, text)
    with pytest.raises(MapError) as info:
        load_scenario(path, **kw)
    msg = str(info.value)
    assert str(path) in msg, msg
    return msg


def env_scenario(name: str) -> Scenario:
    scenarios = scenario_from_env_config(load_env_yaml(name))
    assert len(scenarios) == 1
    return scenarios[0]


def mover_timeline(scn: Scenario, along: list[int], direction: list[int], ticks: int):
    """Mover cells at ticks 0..ticks, stepping with advance_mover (SPEC 2)."""
    out = []
    for _ in range(ticks + 1):
        out.append([mv.cell(a) for mv, a in zip(scn.movers, along, strict=True)])
        steps = [
            advance_mover(a, d, mv.lo, mv.hi)
            for mv, a, d in zip(scn.movers, along, direction, strict=True)
        ]
        along, direction = [s[0] for s in steps], [s[1] for s in steps]
    return out


def timed_arrival(scn: Scenario, along: list[int], direction: list[int], ticks: int) -> int:
    """Fewest ticks to the goal for a robot that knows the movers and may wait, or -1.

    Collision rules of SPEC 2: the candidate cell must be free and not a mover's new cell, and
    the robot and a mover must not swap cells.
    """
    timeline = mover_timeline(scn, along, direction, ticks)
    reach = {scn.start}
    for t in range(ticks):
        now, nxt = timeline[t], timeline[t + 1]
        new = set()
        for cell in reach:
            for dr, dc in ((0, 0), *HEADING_DELTAS):
                cand = (cell[0] + dr, cell[1] + dc)
                if not scn.is_free(cand) or cand in nxt:
                    continue
                if any(a == cand and b == cell for a, b in zip(now, nxt, strict=True)):
                    continue
                new.add(cand)
        if scn.goal in new:
            return t + 1
        reach = new
    return -1


# ---------------------------------------------------------------------------------------------
# plain-map loader errors


def test_ragged_rows(tmp_path):
    msg = map_error(tmp_path, "S..\n..\n..G\n")
    assert "ragged row" in msg and ":2:" in msg


def test_unknown_character(tmp_path):
    msg = map_error(tmp_path, "S.x\n..G\n")
    assert "unknown character 'x'" in msg and "column 2" in msg


@pytest.mark.parametrize(
    "text, words",
    [
        ("...\n..G\n", "no start"),
        ("S.S\n..G\n", "2 start cells"),
        ("S..\n...\n", "no goal"),
        ("S.G\n..G\n", "2 goal cells"),
    ],
)
def test_start_goal_count(tmp_path, text, words):
    assert words in map_error(tmp_path, text)


@pytest.mark.parametrize("what", ["start", "goal"])
def test_start_or_goal_on_obstacle(what):
    blocked = np.zeros((3, 3), dtype=bool)
    blocked[1, 1] = True
    start, goal = ((1, 1), (2, 2)) if what == "start" else ((0, 0), (1, 1))
    with pytest.raises(MapError, match=rf"x\.map: {what} \(1, 1\) is on an obstacle"):
        make_scenario(blocked, start, goal, source="x.map")


def test_start_or_goal_outside_grid():
    blocked = np.zeros((3, 3), dtype=bool)
    with pytest.raises(MapError, match=r"x\.map: goal \(3, 0\) is outside the 3x3 grid"):
        make_scenario(blocked, (0, 0), (3, 0), source="x.map")


MOVER_MAP = "S....\n.###.\n.#...\n..#.G\n"


@pytest.mark.parametrize(
    "mover, words",
    [
        ({"cell": [1, 2], "axis": "h"}, "mover 0: cell (1, 2) is on a static obstacle"),
        ({"cell": [4, 0], "axis": "v"}, "mover 0: cell (4, 0) is outside the 4x5 grid"),
        ({"cell": [0, -1], "axis": "h"}, "is outside the 4x5 grid"),
        ({"cell": [2, 2], "axis": "v", "patrol": [0, 3]}, "patrol crosses a wall or obstacle"),
        ({"cell": [3, 3], "axis": "h", "patrol": [0, 1]}, "is outside its patrol"),
        ({"cell": [2, 2], "axis": "v"}, "can never move"),
        ({"cell": [2, 2], "axis": "h", "patrol": [2, 2]}, "can never move"),
        ({"cell": [0, 2], "axis": "h"}, "patrol covers the start cell (0, 0)"),
        ({"cell": [3, 1], "axis": "d"}, "axis must be 'h' or 'v'"),
        ({"cell": [3, 1], "direction": 2}, "direction must be 1 or -1"),
        ({"axis": "h"}, "'cell' must be [row, col]"),
    ],
)
def test_bad_mover(tmp_path, mover, words):
    assert words in map_error(tmp_path, MOVER_MAP, movers=[mover])


def test_good_mover_default_patrol(tmp_path):
    scn = load_scenario(write_map(tmp_path, MOVER_MAP, "ok.map"), movers=[{"cell": [2, 3]}])
    (mv,) = scn.movers
    assert (mv.axis, mv.fixed, mv.lo, mv.hi, mv.start, mv.direction) == ("h", 2, 2, 4, 3, 1)


def test_bad_region(tmp_path):
    region = {"rows": [0, 9], "cols": [0, 1], "action": "up"}
    assert "leaves the 4x5 grid" in map_error(tmp_path, MOVER_MAP, regions=[region])
    region = {"rows": [0, 1], "cols": [0, 1], "action": "jump"}
    assert "action must be one of" in map_error(tmp_path, MOVER_MAP, regions=[region])


def test_empty_file(tmp_path):
    assert "map file is empty" in map_error(tmp_path, "")


def test_comments_only(tmp_path):
    assert "no grid rows" in map_error(tmp_path, "; just a header\n;\n")


def test_blank_line_inside_grid(tmp_path):
    assert "blank line inside the grid" in map_error(tmp_path, "S..\n\n..G\n")


def test_binary_file(tmp_path):
    path = tmp_path / "bin.map"
    path.write_bytes(b"S..\x00\x01\x02\n..G\n")
    with pytest.raises(MapError, match="binary") as info:
        load_scenario(path)
    assert str(path) in str(info.value)
    path.write_bytes(b"S..\xff\xfe\n..G\n")
    with pytest.raises(MapError, match="not a UTF-8 text map"):
        load_scenario(path)


def test_missing_file_and_unknown_shipped_name(tmp_path):
    with pytest.raises(MapError, match="map file not found"):
        load_scenario(tmp_path / "nope.map")
    with pytest.raises(MapError, match="no such map file or shipped map"):
        load_scenario("no_such_shipped_map")


def test_header_comment_and_trailing_comments():
    text = "; name\n; more\nS.#\n;inside\n..G\n\n; after\n"
    blocked, start, goal, desc = parse_plain_map(text, "t.map")
    assert desc == "name\nmore"
    assert blocked.tolist() == [[False, False, True], [False, False, False]]
    assert (start, goal) == ((0, 0), (1, 2))


# ---------------------------------------------------------------------------------------------
# Moving AI files


MOVINGAI_SIZES = {
    "arena": (49, 49),
    "empty-8-8": (8, 8),
    "maze-32-32-2": (32, 32),
    "room-32-32-4": (32, 32),
}
SCEN_LINES = {
    "arena.map.scen": 130,
    "empty-8-8-even-1.scen": 32,
    "maze-32-32-2-even-1.scen": 230,
    "room-32-32-4-even-1.scen": 130,
}


@pytest.mark.parametrize("stem", sorted(MOVINGAI_SIZES))
def test_movingai_map_parses(stem):
    path = MOVINGAI_DIR / f"{stem}.map"
    blocked = parse_movingai_map(path.read_text(), str(path))
    assert blocked.shape == MOVINGAI_SIZES[stem]
    assert 0 < int((~blocked).sum()) <= blocked.size


@pytest.mark.parametrize("scen_name", sorted(SCEN_LINES))
def test_movingai_scen_on_free_cells(scen_name):
    scen_path = MOVINGAI_DIR / scen_name
    lines = read_scen(scen_path)
    text_lines = [ln for ln in scen_path.read_text().splitlines()[1:] if ln.strip()]
    assert len(lines) == len(text_lines) == SCEN_LINES[scen_name]
    map_path = MOVINGAI_DIR / lines[0].map_name
    blocked = parse_movingai_map(map_path.read_text(), str(map_path))
    for sl in lines:
        assert (sl.height, sl.width) == blocked.shape
        assert not blocked[sl.start] and not blocked[sl.goal], sl
        # the .scen optimum is octile; the 4-connected distance is at least it
        assert bfs(blocked, sl.start)[sl.goal] >= sl.optimal_length - 1e-6


def test_movingai_scenarios_and_errors(tmp_path):
    map_path = MOVINGAI_DIR / "room-32-32-4.map"
    scen_path = MOVINGAI_DIR / "room-32-32-4-even-1.scen"
    scns = load_movingai_scenarios(map_path, scen_path, [0, 2])
    assert [s.name for s in scns] == ["room-32-32-4#0", "room-32-32-4#2"]
    assert scns[0].start == (1, 9) and scns[0].goal == (21, 29)  # x = column, y = row
    with pytest.raises(MapError, match="line index 130 out of range"):
        load_movingai_scenarios(map_path, scen_path, [130])
    with pytest.raises(MapError, match="scenario is for a 8x8 map"):
        load_movingai_scenarios(map_path, MOVINGAI_DIR / "empty-8-8-even-1.scen", [0])
    with pytest.raises(MapError, match="no start/goal given"):
        load_movingai_scenarios(map_path)
    bad = write_map(tmp_path, "type octile\nheight 2\nwidth 3\nmap\n...\n..\n", "bad_mai.map")
    with pytest.raises(MapError, match=r"bad_mai\.map:6: ragged row"):
        load_movingai_scenarios(bad, starts_goals=[((0, 0), (0, 2))])
    scen = tmp_path / "bad.scen"
    scen.write_text("version 1\n0\tx.map\t8\t8\t0\t0\n")
    with pytest.raises(MapError, match=r"bad\.scen:2: expected 9 fields"):
        read_scen(scen)


def test_movingai_map_errors():
    with pytest.raises(MapError, match="lacks 'height'"):
        parse_movingai_map("type octile\nwidth 2\nmap\n..\n", "m.map")
    with pytest.raises(MapError, match="has 1 rows, header says 2"):
        parse_movingai_map("type octile\nheight 2\nwidth 2\nmap\n..\n", "m.map")
    with pytest.raises(MapError, match="unknown character '#'"):
        parse_movingai_map("type octile\nheight 1\nwidth 2\nmap\n.#\n", "m.map")


# ---------------------------------------------------------------------------------------------
# shipped maps and env configs (SPEC 9)


def test_shipped_maps_and_env_configs_exist():
    assert set(SHIPPED) <= set(shipped_maps())
    for name in [*SHIPPED, "movingai"]:
        assert (ENV_CONF_DIR / f"{name}.yaml").is_file()


@pytest.mark.parametrize("name", sorted(SHIPPED))
def test_shipped_map_loads(name):
    size, n_movers, (n_h, n_v) = SHIPPED[name]
    scn = env_scenario(name)
    assert scn.shape == size
    assert len(scn.movers) == n_movers
    assert sum(m.axis == "h" for m in scn.movers) == n_h
    assert sum(m.axis == "v" for m in scn.movers) == n_v
    assert bfs(scn.blocked, scn.start)[scn.goal] > 0, "goal unreachable"
    assert scn.source == str(MAPS_DIR / f"{name}.map")
    # the MiniGrid-style header
    for words in ("Description", "Action Space", "Rewards", "Termination", "Movers"):
        assert f"## {words}" in scn.description, words
    # the map's own start heading points at a free cell
    dr, dc = HEADING_DELTAS[scn.start_heading]
    assert scn.is_free((scn.start[0] + dr, scn.start[1] + dc))


def test_env_yaml_keys_match_schema():
    config = pytest.importorskip("hybridq.config.schema")
    from omegaconf import OmegaConf

    for path in sorted(ENV_CONF_DIR.glob("*.yaml")):
        merged = OmegaConf.merge(OmegaConf.structured(config.EnvConfig), OmegaConf.load(path))
        assert merged.name == path.stem
        config.validate_env(merged)


def test_static35_long_route():
    scn = env_scenario("static35")
    assert bfs(scn.blocked, scn.start)[scn.goal] >= 60


def test_static8_forces_a_detour():
    scn = env_scenario("static8")
    manhattan = abs(scn.start[0] - scn.goal[0]) + abs(scn.start[1] - scn.goal[1])
    assert bfs(scn.blocked, scn.start)[scn.goal] > manhattan
    assert 3 <= int(scn.blocked.sum()) <= 20  # "a few static obstacles"


def test_dynamic35_is_static35_plus_movers():
    static, dynamic = env_scenario("static35"), env_scenario("dynamic35")
    assert np.array_equal(static.blocked, dynamic.blocked)
    assert (static.start, static.goal) == (dynamic.start, dynamic.goal)


@pytest.mark.parametrize("name", DYNAMIC)
def test_every_patrol_crosses_a_shortest_path(name):
    scn = env_scenario(name)
    from_start, to_goal = bfs(scn.blocked, scn.start), bfs(scn.blocked, scn.goal)
    length = from_start[scn.goal]
    for k, mv in enumerate(scn.movers):
        cells = mv.patrol_cells
        assert len(cells) >= 2
        assert scn.start not in cells and scn.goal not in cells
        on_path = [c for c in cells if from_start[c] >= 0 and from_start[c] + to_goal[c] == length]
        assert on_path, f"{name}: mover {k} misses every shortest path"


def test_dynamic35_patrols_cut_every_shortest_path():
    """Stronger than crossing one: blocking any one patrol lengthens (or cuts) the route, so the
    A* path crosses all six whatever its tie-breaking."""
    scn = env_scenario("dynamic35")
    length = bfs(scn.blocked, scn.start)[scn.goal]
    for k, mv in enumerate(scn.movers):
        blocked = scn.blocked.copy()
        for cell in mv.patrol_cells:
            blocked[cell] = True
        d = bfs(blocked, scn.start)[scn.goal]
        assert d < 0 or d > length, f"mover {k} can be bypassed at equal length"


@pytest.mark.parametrize("name", DYNAMIC)
def test_dynamic_maps_are_passable(name):
    """A robot that knows the movers and may wait reaches the goal, from the configured phases
    and from random ones (mover_phase: random)."""
    scn = env_scenario(name)
    rng = random.Random(0)
    phases = [([m.start for m in scn.movers], [m.direction for m in scn.movers])]
    for _ in range(3):
        along = [rng.randint(m.lo, m.hi) for m in scn.movers]
        phases.append((along, [rng.choice((1, -1)) for _ in scn.movers]))
    length = bfs(scn.blocked, scn.start)[scn.goal]
    for along, direction in phases:
        arrival = timed_arrival(scn, along, direction, ticks=4 * length)
        assert arrival >= length, (name, along, direction, arrival)


def test_corridor20_regions():
    scn = env_scenario("corridor20")
    free = list(zip(*np.nonzero(~scn.blocked), strict=True))
    for cell in free:
        hits = [g for g in scn.regions if g.contains(cell)]
        assert len(hits) == 1, f"free cell {cell} in {len(hits)} regions"
    r1 = [g for g in scn.regions if g.contains(scn.start)]
    assert r1[0].action == "up"
    assert {g.action for g in scn.regions} == {"up", "right"}
    assert [g for g in scn.regions if g.contains(scn.goal)][0].action == "right"
    # region actions alone, from the start: up R1, right along R2, to the goal
    cell, moves = scn.start, {"up": (-1, 0), "right": (0, 1)}
    for _ in range(scn.height + scn.width):
        action = [g for g in scn.regions if g.contains(cell)][0].action
        cell = (cell[0] + moves[action][0], cell[1] + moves[action][1])
        assert scn.is_free(cell)
        if cell == scn.goal:
            break
    assert cell == scn.goal
    axes = sorted(
        (m.axis, [g.action for g in scn.regions if g.contains(m.start_cell)][0]) for m in scn.movers
    )
    assert axes == [("h", "right"), ("v", "up")]  # vertical mover in R1, horizontal in R2


def test_dynamic5x16_movers_span_the_corridor():
    scn = env_scenario("dynamic5x16")
    assert scn.start[1] == 0 and scn.goal[1] == scn.width - 1
    for mv in scn.movers:
        assert mv.axis == "v" and (mv.lo, mv.hi) == (0, scn.height - 1)


def test_env_config_overrides_and_errors():
    env = load_env_yaml("static8")
    env.update(start=[1, 0], goal=[0, 7])
    (scn,) = scenario_from_env_config(env)
    assert (scn.start, scn.goal) == ((1, 0), (0, 7))
    env = load_env_yaml("static8") | {"scen": "x.scen"}
    with pytest.raises(MapError, match="env.scen is for Moving AI maps"):
        scenario_from_env_config(env)
    with pytest.raises(MapError, match="env.map: not set"):
        scenario_from_env_config(load_env_yaml("movingai"))


def test_env_config_from_dictconfig():
    from omegaconf import OmegaConf

    (scn,) = scenario_from_env_config(OmegaConf.create(load_env_yaml("dynamic35")))
    assert len(scn.movers) == 6


def test_movingai_env_config():
    env = load_env_yaml("movingai")
    env.update(
        map=str(MOVINGAI_DIR / "room-32-32-4.map"),
        scen=str(MOVINGAI_DIR / "room-32-32-4-even-1.scen"),
        scen_lines=[0, 1, 2],
    )
    scns = scenario_from_env_config(env)
    assert len(scns) == 3 and all(s.shape == (32, 32) for s in scns)
    env.update(scen=None, map=str(MOVINGAI_DIR / "empty-8-8.map"), start=[0, 0], goal=[7, 7])
    (scn,) = scenario_from_env_config(env)
    assert (scn.start, scn.goal) == ((0, 0), (7, 7))
    env.update(goal=None)
    with pytest.raises(MapError, match="must be given together"):
        scenario_from_env_config(env)


# ---------------------------------------------------------------------------------------------
# movers


def test_advance_mover_bounces_at_both_ends():
    assert advance_mover(2, 1, 0, 4) == (3, 1)
    assert advance_mover(4, 1, 0, 4) == (3, -1)  # reverses and steps in the same tick
    assert advance_mover(0, -1, 0, 4) == (1, 1)
    assert advance_mover(3, 1, 3, 3) == (3, -1)  # boxed in: stays
    along, direction, seen = 1, 1, []
    for _ in range(8):
        along, direction = advance_mover(along, direction, 1, 3)
        seen.append(along)
    assert seen == [2, 3, 2, 1, 2, 3, 2, 1]


@given(lo=st.integers(-5, 5), span=st.integers(1, 6), data=st.data())
def test_advance_mover_stays_in_range_with_period(lo, span, data):
    hi = lo + span
    along = data.draw(st.integers(lo, hi))
    direction = data.draw(st.sampled_from((1, -1)))
    state = (along, direction)
    for _ in range(2 * span):
        nxt = advance_mover(*state, lo, hi)
        assert lo <= nxt[0] <= hi and abs(nxt[0] - state[0]) == 1
        state = nxt
    assert state[0] == along  # period 2 * span


def test_mover_patrol_cells():
    h = Mover(axis="h", fixed=3, lo=2, hi=4, start=3, direction=1)
    v = Mover(axis="v", fixed=1, lo=0, hi=2, start=0, direction=-1)
    assert h.patrol_cells == [(3, 2), (3, 3), (3, 4)]
    assert v.patrol_cells == [(0, 1), (1, 1), (2, 1)]
    assert (h.start_cell, v.start_cell) == ((3, 3), (0, 1))
    assert (h.delta, v.delta) == ((0, 1), (1, 0))


def test_shuttle_declares_cells_steps_resets_and_shape():
    """The shuttle's model (maps/movers.py): its cells lo..hi in route order (index at = along -
    lo), its step the patrol rule on the indices, the cell it takes next, its resets from the
    two uniforms, its cycle, lane axes and shape; its repr (which run files fingerprint) is the
    record's alone, also once `cells` was computed."""
    h = Mover(axis="h", fixed=3, lo=2, hi=4, start=3, direction=1)
    v = Mover(axis="v", fixed=1, lo=0, hi=2, start=0, direction=-1)
    stuck = Mover(axis="v", fixed=0, lo=5, hi=5, start=5, direction=1)
    assert h.cells == ((3, 2), (3, 3), (3, 4)) and v.cells[2] == (2, 1)
    assert repr(h) == "Mover(axis='h', fixed=3, lo=2, hi=4, start=3, direction=1)"
    state, cells = h.start_state(), []
    assert state == (1, 1, 0)
    for _ in range(6):
        assert h.next_cells(state) == (h.cells[h.step(state)[0]],)
        state = h.step(state)
        cells.append(h.cells[state[0]])
    assert cells == [(3, 4), (3, 3), (3, 2), (3, 3), (3, 4), (3, 3)]  # bounces at both ends
    assert h.step((2, 1, 0)) == (1, -1, 0)  # at an end facing out: reverses and steps
    assert stuck.step((0, 1, 0)) == (0, -1, 0) and stuck.next_cells((0, -1, 0)) == ((5, 0),)
    assert (h.cycle_length, stuck.cycle_length) == (4, 1)
    assert (h.cell_axes, v.cell_axes, stuck.cell_axes) == ((1, 1, 1), (2, 2, 2), (3,))
    assert h.shape == MoverShape("segment", ((3, 2), (3, 4)))
    # resets: the index min(int(f32(u * n)), n - 1), direction +1 iff u_flip >= 0.5
    assert h.reset(0.0, 0.4999) == (0, -1, 0) and h.reset(0.5, 0.5) == (1, 1, 0)
    below_one = float(np.nextafter(np.float32(1), np.float32(0)))  # the largest u
    assert h.reset(below_one, 0.9) == (2, 1, 0) and h.reset(float(np.float32(2 / 3)), 0) == (
        2,
        -1,
        0,
    )
    assert v.start_state() == (0, -1, 0) and stuck.start_state() == (0, 1, 0)


# ---------------------------------------------------------------------------------------------
# parse_plain_map never fails with anything but MapError


def render(blocked: np.ndarray, start, goal) -> str:
    rows = [["#" if b else "." for b in row] for row in blocked]
    rows[start[0]][start[1]] = "S"
    rows[goal[0]][goal[1]] = "G"
    return "\n".join("".join(r) for r in rows) + "\n"


def check_parse(text: str) -> None:
    try:
        blocked, start, goal, _ = parse_plain_map(text, "h.map")
    except MapError as exc:
        assert str(exc).startswith("h.map")
        return
    again = parse_plain_map(render(blocked, start, goal), "h2.map")
    assert np.array_equal(again[0], blocked) and again[1:3] == (start, goal)
    assert not blocked[start] and not blocked[goal] and start != goal


@settings(max_examples=300, deadline=None)
@given(st.text(alphabet=".#SG;x \t\r\n", max_size=80))
def test_parse_plain_map_small_alphabet(text):
    check_parse(text)


@settings(max_examples=200, deadline=None)
@given(st.text(max_size=40))
def test_parse_plain_map_any_text(text):
    check_parse(text)


@st.composite
def plain_maps(draw):
    h, w = draw(st.integers(1, 6)), draw(st.integers(2, 6))
    blocked = np.array(draw(st.lists(st.booleans(), min_size=h * w, max_size=h * w)))
    blocked = blocked.reshape(h, w)
    cells = [(r, c) for r in range(h) for c in range(w)]
    start, goal = draw(st.permutations(cells))[:2]
    blocked[start] = blocked[goal] = False
    return blocked, start, goal


@given(plain_maps(), st.booleans())
def test_parse_plain_map_round_trip(m, crlf):
    blocked, start, goal = m
    text = "; header\n" + render(blocked, start, goal)
    if crlf:
        text = text.replace("\n", "\r\n")
    got = parse_plain_map(text, "rt.map")
    assert np.array_equal(got[0], blocked) and got[1:] == (start, goal, "header")
