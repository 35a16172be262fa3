"""Movers placed across a route: shuttles that cross a scenario's A* path (SPEC 2 movers).

`movers_across_route(blocked, start, goal, count, seed)` spreads `count` shuttles along the
4-connected A* route from start to goal; each one patrols a straight run of free cells
perpendicular to the route where it crosses it (a vertical shuttle where the route runs
east-west, and so on), so every mover stands in the robot's way at some phase. The results are
env-config mover entries (`{cell, axis, direction, patrol}`), as in the `movingai_*` configs.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from hybridq.maps.scenario import Cell, MapError
from hybridq.planning.astar import astar
from hybridq.world.choices import STYLES
from hybridq.world.formations import DESIGNS, formation_movers, free_run


def _shuttle(cell: Cell, axis: str, lo: int, hi: int, rng: np.random.Generator) -> dict:
    """An env-config mover dict: through `cell` along `axis`, patrol lo..hi, random direction."""
    return {
        "cell": [int(cell[0]), int(cell[1])],
        "axis": axis,
        "direction": int(rng.choice([-1, 1])),
        "patrol": [int(lo), int(hi)],
    }


def movers_across_route(
    blocked: np.ndarray,
    start: Cell,
    goal: Cell,
    count: int,
    *,
    seed: int = 0,
    reach: int = 3,
    keep_clear: int = 3,
    junctions: bool = False,
) -> list[dict]:
    """Up to `count` shuttles across the A* route from `start` to `goal` (env-config dicts).

    Crossing points are spread evenly along the route, at least `keep_clear` cells from the
    start and the goal; a patrol is the free run perpendicular to the route through its
    crossing point, up to `reach` cells each way, and never covers the start or the goal.
    Crossings whose perpendicular run is a single cell (a one-cell-wide corridor) are skipped.
    With `junctions`, each crossing also gets a second shuttle through the next route cell on
    the other axis (where it fits), meeting the first one there: a robot on the first lane
    then faces a lane along its heading. `seed` picks the initial directions.
    """
    blocked = np.asarray(blocked, dtype=bool)
    path = astar(blocked, start, goal)
    rng = np.random.default_rng(seed)
    inner = list(range(keep_clear, len(path) - 1 - keep_clear))
    if not inner or count < 1:
        return []
    # candidate crossing points, spread evenly, then their neighbours as fall-backs
    picks = np.linspace(0, len(inner) - 1, count + 2)[1:-1].round().astype(int)
    order = [inner[i] for i in picks] + [i for i in inner if i not in {inner[j] for j in picks}]
    movers: list[dict] = []
    used: set[Cell] = set()
    for i in order:
        if len(movers) == count:
            break
        (r0, c0), (r1, c1) = path[i - 1], path[i + 1]
        axis = "v" if r0 == r1 else "h" if c0 == c1 else ("v" if rng.random() < 0.5 else "h")
        lo, hi = free_run(blocked, path[i], axis, reach)
        cells = [(t, path[i][1]) if axis == "v" else (path[i][0], t) for t in range(lo, hi + 1)]
        if hi - lo < 1 or start in cells or goal in cells or used & set(cells):
            continue
        used |= set(cells)
        movers.append(_shuttle(path[i], axis, lo, hi, rng))
        if junctions and len(movers) < count:
            other, nxt = ("h" if axis == "v" else "v"), path[i + 1]
            lo, hi = free_run(blocked, nxt, other, reach)
            k = 1 if other == "h" else 0  # the moving coordinate; keep off the first lane's cell
            if path[i][k] < nxt[k]:
                lo = max(lo, path[i][k] + 1)
            elif path[i][k] > nxt[k]:
                hi = min(hi, path[i][k] - 1)
            cells = [(t, nxt[1]) if other == "v" else (nxt[0], t) for t in range(lo, hi + 1)]
            if hi - lo >= 1 and start not in cells and goal not in cells and not used & set(cells):
                used |= set(cells)
                movers.append(_shuttle(nxt, other, lo, hi, rng))
    return movers


# ---------------------------------------------------------------------------------------------
# Generated worlds (env=generated): maps of several styles with movers across their routes


def _rooms(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """Walls one cell thick every 4-8 cells, a door of 1-2 cells in each wall segment."""
    blocked = np.zeros((h, w), dtype=bool)
    rows = list(range(int(rng.integers(4, 8)), h - 2, int(rng.integers(4, 8))))
    cols = list(range(int(rng.integers(4, 8)), w - 2, int(rng.integers(4, 8))))
    for r in rows:
        blocked[r, :] = True
    for c in cols:
        blocked[:, c] = True
    edges_r, edges_c = [0, *[r + 1 for r in rows]], [0, *[c + 1 for c in cols]]
    ends_r, ends_c = [*rows, h], [*cols, w]
    for r in rows:  # a door in every segment of a horizontal wall, between two vertical walls
        for c0, c1 in zip(edges_c, ends_c, strict=True):
            if c1 - c0 >= 1:
                d = int(rng.integers(c0, c1))
                blocked[r, d : min(d + int(rng.integers(1, 3)), c1)] = False
    for c in cols:
        for r0, r1 in zip(edges_r, ends_r, strict=True):
            if r1 - r0 >= 1:
                d = int(rng.integers(r0, r1))
                blocked[d : min(d + int(rng.integers(1, 3)), r1), c] = False
    return blocked


def blocks(
    rng: np.random.Generator,
    h: int,
    w: int,
    *,
    edge: tuple[int, int] = (1, 3),
    rows: tuple[int, int] = (2, 5),
    cols: tuple[int, int] = (3, 7),
    gap: tuple[int, int] = (1, 4),
    margin: int = 1,
) -> np.ndarray:
    """Rectangular blocks in rows and columns (each range a `rng.integers` low, high): the
    aisles style's machines by default (2-4 x 3-6 cells, aisles 1-3 wide); `margin` free
    cells kept at the bottom and right edges."""
    blocked = np.zeros((h, w), dtype=bool)
    r = int(rng.integers(*edge))
    while r < h - margin - 1:
        bh = int(rng.integers(*rows))
        c = int(rng.integers(*edge))
        while c < w - margin - 1:
            bw = int(rng.integers(*cols))
            blocked[r : min(r + bh, h - margin), c : min(c + bw, w - margin)] = True
            c += bw + int(rng.integers(*gap))
        r += bh + int(rng.integers(*gap))
    return blocked


def _maze(rng: np.random.Generator, h: int, w: int, corridor: int = 2) -> np.ndarray:
    """A maze of corridors `corridor` cells wide between walls 1 cell thick (a spanning tree of
    blocks carved depth first), with a few extra openings so that it has loops."""
    blocked = np.ones((h, w), dtype=bool)
    s = corridor + 1
    rows, cols = (h - 1) // s, (w - 1) // s
    if rows < 1 or cols < 1:
        return np.zeros((h, w), dtype=bool)

    def carve(r: int, c: int) -> None:
        blocked[s * r + 1 : s * r + s, s * c + 1 : s * c + s] = False

    seen = {(0, 0)}
    stack = [(0, 0)]
    carve(0, 0)
    while stack:
        r, c = stack[-1]
        nxt = [
            (r + dr, c + dc)
            for dr, dc in ((0, 1), (1, 0), (0, -1), (-1, 0))
            if 0 <= r + dr < rows and 0 <= c + dc < cols and (r + dr, c + dc) not in seen
        ]
        if not nxt:
            stack.pop()
            continue
        nr, nc = nxt[int(rng.integers(len(nxt)))]
        carve(nr, nc)  # and the wall between the two blocks
        blocked[min(s * r, s * nr) + 1 : max(s * r, s * nr) + s,
                min(s * c, s * nc) + 1 : max(s * c, s * nc) + s] = False  # fmt: skip
        seen.add((nr, nc))
        stack.append((nr, nc))
    walls = np.argwhere(blocked[1:-1, 1:-1]) + 1
    for r, c in walls[rng.random(len(walls)) < 0.03]:  # loops
        blocked[r, c] = False
    return blocked


def _scatter(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    return rng.random((h, w)) < rng.uniform(0.08, 0.2)


def draw_layout(
    style: str, rng: np.random.Generator, h: int, w: int, *, corridor: int = 2
) -> np.ndarray:
    """An `h` x `w` grid (True = blocked) of one of the `STYLES`; `corridor`: a maze's width."""
    if style == "maze":
        return _maze(rng, h, w, corridor)
    if style == "open":
        return np.zeros((h, w), dtype=bool)
    return {"rooms": _rooms, "aisles": blocks, "scatter": _scatter}[style](rng, h, w)


def _lane(mv: dict, off: int) -> list[Cell]:
    """The cells of a shuttle dict's patrol moved `off` cells across its axis."""
    (r, c), (lo, hi) = mv["cell"], mv["patrol"]
    return [(r + off, t) if mv["axis"] == "h" else (t, c + off) for t in range(lo, hi + 1)]


def _clear(cells: list[Cell], blocked: np.ndarray, avoid: tuple[Cell, Cell]) -> bool:
    h, w = blocked.shape
    return all(
        0 <= x < h and 0 <= y < w and not blocked[x, y] and (x, y) not in avoid for x, y in cells
    )


def _along(mv: dict, blocked: np.ndarray, avoid: tuple[Cell, Cell]) -> dict:
    """A shuttle dict placed across the route turned to patrol along it (its axis flipped:
    the route runs that way through its cell, so it meets the robot head-on or follows it),
    up to 3 cells each way and off the start and the goal; unchanged where that run is a
    single cell or would cover them."""
    axis = "h" if mv["axis"] == "v" else "v"
    lo, hi = free_run(blocked, tuple(mv["cell"]), axis, 3)
    turned = {**mv, "axis": axis, "patrol": [int(lo), int(hi)]}
    cells = _lane(turned, 0)
    return turned if hi > lo and not set(cells) & set(avoid) else mv


def with_kinds(
    movers: list[dict],
    blocked: np.ndarray,
    avoid: tuple[Cell, Cell],
    weights: dict[str, float],
    rng: np.random.Generator,
    along: float = 0.0,
) -> list[dict]:
    """The placed shuttles (env-config dicts), each turned along the route with probability
    `along` (`_along`), then into a kind drawn with `weights`: `pausing` (pause 0.1-0.4),
    `random_walk` (in its patrol's box, one cell wider on each side across it where no wall,
    start or goal is there), `loop` (round its patrol and the free lane beside it, where
    there is one); else it stays a shuttle."""
    kinds = [k for k, v in weights.items() if v > 0]
    if kinds == ["shuttle"] and along == 0:
        return movers
    p = np.array([weights[k] for k in kinds], dtype=float)
    out = []
    for mv in movers:
        if along and rng.random() < along:
            mv = _along(mv, blocked, avoid)
        kind = kinds[int(rng.choice(len(kinds), p=p / p.sum()))]
        (r, c), (lo, hi) = mv["cell"], mv["patrol"]
        beside = []  # the free lanes beside its patrol (a walker's wider box, a loop's way back)
        if kind in ("random_walk", "loop"):
            beside = [off for off in (1, -1) if _clear(_lane(mv, off), blocked, avoid)]
        if kind == "pausing":
            out.append({**mv, "kind": "pausing", "pause": round(float(rng.uniform(0.1, 0.4)), 2)})
        elif kind == "random_walk":
            grow = 1 if len(beside) == 2 else 0
            r0, r1 = (r - grow, r + grow) if mv["axis"] == "h" else (lo, hi)
            c0, c1 = (lo, hi) if mv["axis"] == "h" else (c - grow, c + grow)
            out.append({"kind": "random_walk", "cell": [r, c], "area": [r0, c0, r1, c1]})
        elif kind == "loop" and beside:
            here, side = _lane(mv, 0), _lane(mv, beside[0])
            corners = [here[0], here[-1], side[-1], side[0]]
            out.append({
                "kind": "loop", "cell": [r, c], "direction": mv["direction"],
                "waypoints": [list(x) for x in corners],
            })  # fmt: skip
        else:
            out.append(mv)
    return out


def passable(scenario, episodes: int = 32, seed: int = 0) -> float:
    """The share of `episodes` random mover phases (seeded) in which the goal can be reached:
    lanes of one pack keep their relative phase, and some phases make a wall for good."""
    from hybridq.planning.baselines import optimal_steps_batch

    rng = np.random.default_rng(seed)
    at = np.stack([rng.integers(0, len(m.cells), episodes) for m in scenario.movers], 1)
    direction = np.stack([rng.choice([-1, 1], episodes) for _ in scenario.movers], 1)
    limit = 4 * sum(scenario.blocked.shape)
    return float((optimal_steps_batch(scenario, at, direction, limit) >= 0).mean())


def generate_scenarios(
    num_maps: int,
    *,
    size: tuple[int, int] = (8, 48),
    styles: tuple[str, ...] = STYLES,
    movers: tuple[int, int] = (1, 6),
    mover_kinds: dict[str, float] | None = None,
    mover_along: float = 0.0,
    formations: float = 0.0,
    seed: int = 0,
    start_heading: int = 0,
    worlds: Iterable[int] | None = None,
) -> list:
    """`num_maps` solvable worlds: map i has a style from `styles` (in turn), a side length drawn
    from `size` (rows and columns separately), a start and a goal at least half the map apart
    (BFS steps) and `movers` (lo, hi) shuttles across its A* route, each then of a kind drawn
    from `mover_kinds` (weights; default shuttles only: `with_kinds`), a `mover_along` share of
    them turned to run along the route. A `formations` share of the worlds (drawn from a stream
    of their own) get `movers` formations instead (`world/formations.py`: packs, head-on
    stretches, long crossings; shuttles), placed where every sampled mover phase leaves the goal
    reachable. Same seed, same worlds.
    Each world is drawn from its own seed (`seed`, i): `worlds` picks some of them (default:
    `range(num_maps)`), the same worlds as in the whole list."""
    from hybridq.maps.scenario import make_scenario
    from hybridq.planning.baselines import bfs_distances

    unknown = [s for s in styles if s not in STYLES]
    if unknown or not styles:
        raise ValueError(f"unknown world style(s) {unknown}; choose from {', '.join(STYLES)}")
    out = []
    for i in range(int(num_maps)) if worlds is None else worlds:
        rng = np.random.default_rng([int(seed), i])
        style = styles[i % len(styles)]
        for _attempt in range(50):
            h, w = (int(rng.integers(size[0], size[1] + 1)) for _ in range(2))
            blocked = draw_layout(style, rng, h, w)
            free = np.argwhere(~blocked)
            start = tuple(int(v) for v in free[rng.integers(len(free))])
            dist = bfs_distances(blocked, [start])
            far = np.argwhere(dist >= (h + w) // 2)
            if len(far) == 0:
                continue
            goal = tuple(int(v) for v in far[rng.integers(len(far))])
            count = int(rng.integers(movers[0], movers[1] + 1))
            shuttles = movers_across_route(
                blocked, start, goal, count, seed=int(rng.integers(1 << 30)),
                reach=int(rng.integers(1, 4)), junctions=bool(rng.random() < 0.25),
            )  # fmt: skip
            if len(shuttles) < min(count, 1):
                continue
            form_rng, placed = np.random.default_rng([int(seed), i, 2]), None
            if formations and form_rng.random() < formations:
                designs = [DESIGNS[int(k)] for k in form_rng.integers(0, len(DESIGNS), count)]
                placed = formation_movers(
                    blocked, start, goal, designs, seed=int(form_rng.integers(1 << 30))
                )
                world = make_scenario(blocked, start, goal, movers=placed or [])
                if placed and passable(world, seed=int(form_rng.integers(1 << 30))) == 1.0:
                    shuttles = placed
            # the kinds from a stream of their own: shuttle-only worlds stay as they were
            kind_rng = np.random.default_rng([int(seed), i, 1])
            if shuttles is not placed:
                shuttles = with_kinds(
                    shuttles, blocked, (start, goal), mover_kinds or {"shuttle": 1.0}, kind_rng,
                    mover_along,
                )  # fmt: skip
            out.append(
                make_scenario(
                    blocked,
                    start,
                    goal,
                    name=f"gen{i}-{style}-{h}x{w}",
                    movers=shuttles,
                    start_heading=start_heading,
                    source=f"<generated world {i}, seed {seed}>",
                )  # fmt: skip
            )
            break
        else:
            raise MapError(
                f"env.size: generated world {i} ({style}) found no solvable layout of "
                f"{size[0]}-{size[1]} rows and columns in 50 tries; raise env.size[0]"
            )
    return out
