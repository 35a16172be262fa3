"""The held-out crowd cases: `python -m hybridq.crowds [--check]`.

Movers in formations (`world/formations.py`: packs, head-on stretches, long crossings) on maps
the generated training worlds do not contain: three Moving AI maps (`maps/movingai/`) and four
maps drawn here at sizes and corridor widths outside env=generated's (`maps/crowds/*.map`).
Each case is one env config, `conf/env/crowd_NAME.yaml`, with its start, goal and movers
written out; this module is how they were made (`--check`: the shipped files are what it
makes). No default was tuned on them: they are the test, kept out of the generator's worlds.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hybridq.conf import CONF_DIR
from hybridq.maps.scenario import MAPS_DIR, make_scenario, parse_movingai_map, read_map_text
from hybridq.world.formations import formation_movers
from hybridq.world.generator import blocks, draw_layout, passable

CROWD_MAPS = MAPS_DIR / "crowds"


@dataclass(frozen=True)
class Case:
    """One held-out case: a map (shipped Moving AI, or drawn: `style` at `size`), a route of
    about `route` steps and the formations on it."""

    name: str
    what: str
    designs: tuple[str, ...]
    route: int
    movingai: str | None = None  # a shipped Moving AI map, else drawn from style and size
    style: str = "maze"
    size: tuple[int, int] = (32, 32)
    corridor: int = 2
    seed: int = 0


P, H, L = "pack", "head_on", "long"
CASES: tuple[Case, ...] = (
    Case("maze32", "the Moving AI maze-32-32-2 (corridors 2 wide), all three designs",
         (P, H, L, P, H, L, P), 90, movingai="maze-32-32-2", seed=1),
    Case("maze4", "a 32x32 maze with corridors 4 wide, 11 movers mostly in packs",
         (P, P, P, P, H, L), 70, style="maze", size=(32, 32), corridor=4, seed=2),
    Case("room32", "the Moving AI room-32-32-4, head-on movers in the rooms",
         (H, H, H, H, H, H), 60, movingai="room-32-32-4", seed=3),
    Case("rooms64", "64x64 rooms, 12 movers in packs",
         (P, P, P, P, P, P), 110, style="rooms", size=(64, 64), seed=4),
    Case("arena", "the Moving AI arena (49x49, open), 19 movers of all three designs",
         (L, P, H, L, P, L, H, P, L, L, P, H, L), 70, movingai="arena", seed=5),
    Case("maze128", "a 128x128 maze with corridors 3 wide, 18 movers of all three designs",
         (P, L, H, P, L, H, P, L, H, P, L, H), 480, style="maze", size=(128, 128),
         corridor=3, seed=6),
    Case("city256", "a 256x256 city of blocks and streets 2-5 wide, 15 movers, long crossings",
         (L, L, P, L, H, L, L, P, L, H, L, L), 450, style="city", size=(256, 256), seed=7),
)  # fmt: skip


def case_map(case: Case) -> np.ndarray:
    """The case's grid (True = blocked)."""
    if case.movingai:
        path = MAPS_DIR / "movingai" / f"{case.movingai}.map"
        return parse_movingai_map(read_map_text(path), str(path))
    rng = np.random.default_rng([1_000_003, case.seed])  # a stream env=generated never draws
    h, w = case.size
    if case.style == "city":  # blocks of 6-16 cells between streets 2-5 wide
        return blocks(rng, h, w, edge=(2, 5), rows=(6, 17), cols=(6, 17), gap=(2, 6), margin=2)
    return draw_layout(case.style, rng, h, w, corridor=case.corridor)


def case_route(blocked: np.ndarray, case: Case) -> tuple[tuple[int, int], tuple[int, int]]:
    """A start and a goal about `case.route` BFS steps apart, in the largest free component."""
    from hybridq.planning.baselines import bfs_distances

    rng = np.random.default_rng([1_000_033, case.seed])
    free = np.argwhere(~blocked)
    best = None
    for _ in range(40):
        start = tuple(int(v) for v in free[rng.integers(len(free))])
        dist = bfs_distances(blocked, [start])
        reach = np.argwhere(dist >= 0)
        gap = np.abs(dist[reach[:, 0], reach[:, 1]] - case.route)
        k = int(np.argmin(gap))
        if best is None or gap[k] < best[0]:
            best = (int(gap[k]), start, tuple(int(v) for v in reach[k]))
        if best[0] == 0:
            break
    return best[1], best[2]


def case_config(case: Case) -> tuple[dict, np.ndarray]:
    """The env config dict of a case, and its grid."""
    blocked = case_map(case)
    start, goal = case_route(blocked, case)
    for k in range(20):  # the first placement every sampled mover phase leaves passable
        movers = formation_movers(blocked, start, goal, case.designs, seed=case.seed + 100 * k)
        if passable(make_scenario(blocked, start, goal, movers=movers), 200) == 1.0:
            break
    map_name = f"movingai/{case.movingai}" if case.movingai else f"crowds/{case.name}"
    env = {
        "name": f"crowd_{case.name}",
        "map": map_name,
        "start": list(start),
        "goal": list(goal),
        "movers": movers,
    }
    return env, blocked


def movingai_text(blocked: np.ndarray) -> str:
    """A grid as a Moving AI `.map` file (`@` blocked, `.` free)."""
    h, w = blocked.shape
    rows = ["".join("@" if b else "." for b in row) for row in blocked]
    return f"type octile\nheight {h}\nwidth {w}\nmap\n" + "\n".join(rows) + "\n"


def config_text(case: Case, env: dict, blocked: np.ndarray) -> str:
    from hybridq.planning.astar import astar

    steps = len(astar(blocked, tuple(env["start"]), tuple(env["goal"]))) - 1
    designs = ", ".join(f"{case.designs.count(d)} {d}" for d in dict.fromkeys(case.designs))
    movers = "\n".join(f"  - {_flow(m)}" for m in env["movers"])
    return (
        f"# crowd_{case.name}: held-out crowd case: {case.what}.\n"
        f"# Description: made by `python -m hybridq.crowds` (hybridq/crowds.py, case "
        f"{case.name!r}); a route of {steps}\n"
        f"#   steps (4-connected A*) with formations on it ({designs}: "
        "hybridq/world/formations.py),\n"
        f"#   {len(env['movers'])} shuttles. No default was tuned on it (README, Crowds).\n"
        "# Movers: mover_phase random (a random cell of the patrol and direction at every reset).\n"
        "# Termination: collision or goal -> terminated; max_steps -> truncated.\n"
        "# Agents: hybrid.\n"
        f"name: crowd_{case.name}\n"
        f"map: {env['map']}\n"
        "scen: null\n"
        f"start: {env['start']}\n"
        f"goal: {env['goal']}\n"
        "movers:\n"
        f"{movers}\n"
        "regions: []\n"
        "start_heading: 0\n"
        f"max_steps: {max(400, 4 * steps)}          # 4x the route (4*H*W would be long)\n"
        "collision_ends_episode: true\n"
        "mover_phase: random\n"
    )


def _flow(m: dict) -> str:
    return (
        f"{{cell: {m['cell']}, axis: {m['axis']}, direction: {m['direction']}, "
        f"patrol: {m['patrol']}}}"
    )


def case_files(case: Case) -> dict[Path, str]:
    """The files of a case: its env config and (a drawn map) its `.map`."""
    env, blocked = case_config(case)
    files = {CONF_DIR / "env" / f"crowd_{case.name}.yaml": config_text(case, env, blocked)}
    if not case.movingai:
        files[CROWD_MAPS / f"{case.name}.map"] = movingai_text(blocked)
    return files


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m hybridq.crowds",
        description="Write the held-out crowd cases (conf/env/crowd_*.yaml, maps/crowds/).",
    )
    parser.add_argument("--check", action="store_true", help="only compare with the shipped files")
    args = parser.parse_args(argv)
    stale = []
    for case in CASES:
        for path, text in case_files(case).items():
            if args.check:
                if not path.is_file() or path.read_text() != text:
                    stale.append(str(path))
            else:
                path.parent.mkdir(parents=True, exist_ok=True)
                path.write_text(text)
                print(f"wrote {path}")
    if stale:
        print(f"error: not what hybridq.crowds makes: {', '.join(stale)}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
