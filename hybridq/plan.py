"""`python -m hybridq.plan MAP`: plan an A* path on a map and print or draw it.

MAP is a shipped map name (`static35`), a plain-text map file, a Moving AI `.map` (then the
start and goal come from `--scen FILE --line N`, or from `--start r,c --goal r,c`), or
`generated` with `--world N` (world N of env=generated's defaults, `--world-seed S`).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from hybridq.maps.scenario import (
    Cell,
    MapError,
    Scenario,
    is_movingai,
    load_movingai_scenarios,
    load_scenario,
    make_scenario,
    resolve_map_path,
)
from hybridq.planning.astar import astar, path_cost

EXIT_ERROR = 2


def parse_cell(text: str, what: str) -> Cell:
    """`"r,c"` -> (r, c); ValueError with a message naming the option otherwise."""
    parts = text.replace(" ", "").split(",")
    try:
        if len(parts) != 2:
            raise ValueError
        return int(parts[0]), int(parts[1])
    except ValueError:
        raise ValueError(f"{what} must be 'row,col' (two integers), not {text!r}") from None


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m hybridq.plan",
        description=(
            "Plan an A* path on a grid map and print it as text (or draw it as a PNG).\n"
            "Coordinates are row,col with row 0 at the top."
        ),
        epilog=(
            "examples:\n"
            "  python -m hybridq.plan static35\n"
            "  python -m hybridq.plan arena.map --scen arena.map.scen --line 5 --connectivity 8\n"
            "  python -m hybridq.plan my.map --start 0,0 --goal 7,7 --png path.png\n"
            "  python -m hybridq.plan generated --world 3 --png world3.png"
        ),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument(
        "map",
        metavar="MAP",
        help="shipped map name (e.g. static35), plain-text map file, or Moving AI .map file",
    )
    parser.add_argument(
        "--scen", metavar="FILE", help="Moving AI .scen file giving start and goal (x=col, y=row)"
    )
    parser.add_argument(
        "--line",
        metavar="N",
        type=int,
        default=0,
        help="0-based scenario line of --scen to use (default 0)",
    )
    parser.add_argument("--start", metavar="R,C", help="start cell, overriding the map/.scen one")
    parser.add_argument("--goal", metavar="R,C", help="goal cell, overriding the map/.scen one")
    parser.add_argument(
        "--connectivity",
        type=int,
        choices=(4, 8),
        default=4,
        help="4: orthogonal moves (Manhattan); 8: plus diagonals, cost sqrt 2, no corner cutting "
        "(the Moving AI convention). Default 4",
    )
    parser.add_argument(
        "--png", metavar="FILE", help="draw the map and path to this PNG instead of text"
    )
    parser.add_argument(
        "--world", metavar="N", type=int, default=0,
        help="with MAP generated: which generated world (0-based; default 0)",
    )  # fmt: skip
    parser.add_argument(
        "--world-seed", metavar="S", type=int, default=0,
        help="with MAP generated: the worlds' seed (env.world_seed; default 0)",
    )  # fmt: skip
    return parser


def _looks_movingai(path: Path) -> bool:
    if not path.is_file():
        return False  # the loader reports the missing file
    with path.open("rb") as fh:
        head = fh.read(256)
    return is_movingai(head.decode("utf-8", errors="replace"))


def load_for_planning(args: argparse.Namespace) -> Scenario:
    """The scenario named by the command line (map, optional .scen line, start/goal overrides)."""
    start = parse_cell(args.start, "--start") if args.start else None
    goal = parse_cell(args.goal, "--goal") if args.goal else None
    if args.map == "generated":
        if args.world < 0:
            raise MapError(f"--world {args.world}: must be >= 0")
        if args.world_seed < 0:
            raise MapError(f"--world-seed {args.world_seed}: must be >= 0")
        from omegaconf import OmegaConf

        from hybridq.world.env_configs import ENV_CONF_DIR, generated_scenarios

        env = OmegaConf.load(ENV_CONF_DIR / "generated.yaml")  # the worlds env=generated trains on
        env.world_seed = args.world_seed
        return generated_scenarios(env, worlds=[args.world])[0]
    path = resolve_map_path(args.map)
    if _looks_movingai(path):
        if args.scen:
            scenario = load_movingai_scenarios(path, args.scen, [args.line])[0]
        elif start is None or goal is None:
            raise MapError(f"{path}: a Moving AI map needs --scen FILE or both --start and --goal")
        else:
            return load_movingai_scenarios(path, starts_goals=[(start, goal)])[0]
    else:
        if args.scen:
            raise MapError(f"{path}: --scen is only for Moving AI .map files")
        scenario = load_scenario(path)
    if start is None and goal is None:
        return scenario
    return make_scenario(
        scenario.blocked,
        start or scenario.start,
        goal or scenario.goal,
        name=scenario.name,
        source=scenario.source,
        description=scenario.description,
    )


def png_path(name: str) -> Path:
    """The file `--png NAME` writes: NAME, with `.png` appended unless it already ends so
    (matplotlib would otherwise pick the format from the suffix, or append .png silently)."""
    path = Path(name)
    return path if path.suffix.lower() == ".png" else path.with_name(path.name + ".png")


def draw_png(scenario: Scenario, path: list[Cell], out: str) -> None:
    """Obstacles dark, the path as a line, S and G marked."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    h, w = scenario.shape
    scale = max(4.0, min(12.0, max(h, w) / 4.0))
    fig, ax = plt.subplots(figsize=(scale * w / max(h, w) + 0.5, scale * h / max(h, w) + 0.5))
    ax.imshow(scenario.blocked, cmap="Greys", vmin=0, vmax=1.4, interpolation="nearest")
    rows = [r for r, _ in path]
    cols = [c for _, c in path]
    ax.plot(cols, rows, color="tab:blue", linewidth=2)
    for cell, mark, colour in ((scenario.start, "S", "tab:green"), (scenario.goal, "G", "tab:red")):
        ax.plot(cell[1], cell[0], "o", color=colour, markersize=12)
        ax.text(cell[1], cell[0], mark, ha="center", va="center", color="white", weight="bold")
    ax.set_title(f"{scenario.name}: {len(path) - 1} steps, cost {path_cost(path):.6g}")
    ax.set_xticks([])
    ax.set_yticks([])
    fig.tight_layout()
    fig.savefig(out, dpi=100, format="png")
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        scenario = load_for_planning(args)
        path = astar(scenario.blocked, scenario.start, scenario.goal, args.connectivity)
        print(f"map: {scenario.source or scenario.name} ({scenario.height}x{scenario.width})")
        print(f"start: {scenario.start}  goal: {scenario.goal}")
        print(
            f"path: {len(path) - 1} steps, cost {path_cost(path):.8f} "
            f"({args.connectivity}-connected)"
        )
        if args.png:
            out = png_path(args.png)
            draw_png(scenario, path, str(out))
            added = "" if str(out) == args.png else " (.png added to the name given)"
            print(f"wrote {out}{added}")
        else:
            print(scenario.render(path))
    except (ValueError, OSError) as exc:  # MapError and GoalUnreachable are ValueErrors
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_ERROR
    return 0


if __name__ == "__main__":
    sys.exit(main())
