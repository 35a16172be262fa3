"""A GIF of one greedy episode: `python -m hybridq.animate RUN_DIR [--out FILE.gif]`.

Each frame shows the grid with its obstacles, the A* path (faint), the movers' patrols (faint)
and the movers, the goal, the robot as a triangle pointing along its heading with its three
sensor rays (forward, forward-left, forward-right; range 3), each ray drawn up to the first
blocked cell it sees (the grid's border where that is the edge) and coloured by its reading
(4 - distance: 0 clear, 1 at 3 cells, 2 at 2 cells, 3 adjacent; `reading_legend`), and a step
counter with the branch that chose the tick's action. The last frame (the pose the episode ended
in, rebuilt by `plot.route_frames`) is held for a second.

The episode is the run's `route.json` (env 0 of the post-training greedy evaluation), or, with
`--episodes-seed N` (or when the run has no route.json), one fresh greedy episode with the saved
table: `evaluate(cfg, table, episodes=1, seed=N, record_env=0)`. Written with matplotlib's Pillow
writer.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
from matplotlib.animation import PillowWriter
from matplotlib.patches import Polygon, Rectangle
from omegaconf import DictConfig

from hybridq.maps.scenario import HEADING_DELTAS, Scenario
from hybridq.records.plots import (
    MOVER_COLOUR,
    PLOTS_DIR,
    RunRecordsError,
    draw_map,
    greedy_route,
    new_figure,
    route_frames,
    run_config,
    run_scenario,
    sensor_rays,
)
from hybridq.records.run_files import ROUTE_JSON, CheckpointError
from hybridq.world.frame import SENSOR_RANGE

GIF_NAME = "route.gif"
GIF_DPI = 80
DEFAULT_FPS = 4
DEFAULT_MAX_FRAMES = 300  # a timed-out q episode can last 4*H*W ticks; the GIF stops here
READING_COLOURS = ("0.55", "gold", "darkorange", "red")  # reading 0 (clear) .. 3 (adjacent)
READING_COLOUR_NAMES = ("grey", "yellow", "orange", "red")
READING_MEANINGS = ("clear", "3 cells", "2 cells", "adjacent")  # reading 4 - d, d = distance


def reading_legend() -> str:
    """The GIF's legend: each reading (what the step counter shows) with its ray colour."""
    parts = [
        f"{k} {name} ({meaning})"
        for k, (name, meaning) in enumerate(
            zip(READING_COLOUR_NAMES, READING_MEANINGS, strict=True)
        )
    ]
    return "sensor readings: " + ", ".join(parts)


SENSOR_NAMES = ("forward", "forward-left", "forward-right")
BRANCH_SHORT = {
    "astar": "A* guide",
    "free_space": "free-space",
    "region": "region",
    "q_table": "Q-table",
}


def gif_figsize(scenario: Scenario) -> tuple[float, float]:
    h, w = scenario.shape
    return 7.0, round(float(np.clip(6.0 * h / w + 1.2, 2.8, 8.0)) * GIF_DPI) / GIF_DPI


def robot_polygon(cell, heading: int) -> np.ndarray:
    """A triangle (x=col, y=row) centred on the cell, its tip along the heading."""
    r, c = cell
    dr, dc = HEADING_DELTAS[heading]
    fwd = np.array([dc, dr], dtype=float)
    perp = np.array([-fwd[1], fwd[0]])
    centre = np.array([c, r], dtype=float)
    return np.array(
        [centre + 0.7 * fwd, centre - 0.45 * fwd + 0.5 * perp, centre - 0.45 * fwd - 0.5 * perp]
    )


def ray_segment(
    cell, heading: int, sensor: int, reading: int, shape: tuple[int, int] | None = None
) -> tuple[list, list, tuple | None]:
    """(xs, ys) of the ray from the robot to the cell it stops at, and the hit point or None.

    With the grid's `shape`, a ray whose hit is the edge (a cell outside the grid) stops where
    it crosses the grid's border, and the hit is drawn there: diagonal rays stay on the map.
    """
    ray = sensor_rays(cell, heading)[sensor]
    if reading > 0:
        hit = ray[SENSOR_RANGE - reading]  # reading 4 - d: the blocked cell at distance d
        end = hit
    else:
        hit, end = None, ray[-1]
    if shape is not None:
        end = _clip_to_grid(cell, end, shape)
        if hit is not None:
            hit = end
    return [cell[1], end[1]], [cell[0], end[0]], hit


def _clip_to_grid(start, end, shape: tuple[int, int]) -> tuple[float, float]:
    """`end` moved back along the segment from `start` (a cell centre) onto the grid's border
    (cell edges at -0.5 and size - 0.5) if it lies outside."""
    t = 1.0
    for axis in (0, 1):
        d = end[axis] - start[axis]
        low, high = -0.5, shape[axis] - 0.5
        if end[axis] > high:
            t = min(t, (high - start[axis]) / d)
        elif end[axis] < low:
            t = min(t, (low - start[axis]) / d)
    if t >= 1.0:
        return end
    return (start[0] + t * (end[0] - start[0]), start[1] + t * (end[1] - start[1]))


def animate_route(
    cfg: DictConfig,
    route: list[dict],
    out: Path,
    *,
    fps: int = DEFAULT_FPS,
    max_frames: int = DEFAULT_MAX_FRAMES,
    scenario: Scenario | None = None,
    path=None,
) -> Path:
    """Write the route as a GIF; returns `out`."""
    if scenario is None:
        scenario, path = run_scenario(cfg)
    frames = route_frames(route, scenario, cfg)
    if not frames:
        raise RunRecordsError("the route has no ticks to animate")
    truncated = len(frames) > max_frames
    if truncated:
        frames = frames[: max_frames - 1] + [frames[-1]]
    hold = max(1, fps)  # the final pose stays up for about a second
    order = list(range(len(frames))) + [len(frames) - 1] * hold

    fig = new_figure(gif_figsize(scenario))
    ax = fig.add_subplot()
    draw_map(ax, scenario, path)
    ax.grid(False, which="major")
    trail = ax.plot([], [], color="0.3", linewidth=1.0, alpha=0.6, zorder=5)[0]
    robot = Polygon(robot_polygon(frames[0]["cell"], frames[0]["heading"]), closed=True,
                    facecolor="tab:red", edgecolor="k", zorder=8)  # fmt: skip
    ax.add_patch(robot)
    movers = [
        Rectangle((0, 0), 0.8, 0.8, facecolor=MOVER_COLOUR, edgecolor="k", zorder=7)
        for _ in scenario.movers
    ]
    for m in movers:
        ax.add_patch(m)
    rays = [ax.plot([], [], linewidth=2.2, zorder=9, solid_capstyle="round")[0] for _ in range(3)]
    hits = [ax.plot([], [], "x", markersize=8, mew=2.2, zorder=9)[0] for _ in range(3)]
    crash = ax.plot([], [], "X", color="red", markersize=14, markeredgecolor="k", zorder=10)[0]
    # no tick labels: they dominate the redraw time of every frame
    ax.set_xticks([])
    ax.set_yticks([])
    ax.set_xlabel("")
    ax.set_ylabel("")
    counter = ax.set_title(" ", fontsize=9, family="monospace")
    fig.text(
        0.5, 0.01,
        f"{cfg.agent.name} on {cfg.env.name}. {reading_legend()}"
        + (f" (first {max_frames - 1} ticks)" if truncated else ""),
        ha="center", va="bottom", fontsize=8,
    )  # fmt: skip
    fig.tight_layout(rect=(0, 0.04, 1, 1))
    total = frames[-1]["step"]

    def update(i: int):
        f = frames[order[i]]
        cell, heading = f["cell"], f["heading"]
        robot.set_xy(robot_polygon(cell, heading))
        for patch, (mr, mc) in zip(movers, f["movers"], strict=True):
            patch.set_xy((mc - 0.4, mr - 0.4))
        for k in range(3):
            xs, ys, hit = ray_segment(cell, heading, k, int(f["sensors"][k]), scenario.shape)
            colour = READING_COLOURS[int(f["sensors"][k])]
            rays[k].set_data(xs, ys)
            rays[k].set_color(colour)
            hits[k].set_data([hit[1]] if hit else [], [hit[0]] if hit else [])
            hits[k].set_color(colour)
        upto = frames[: order[i] + 1]
        trail.set_data([g["cell"][1] for g in upto], [g["cell"][0] for g in upto])
        if "collision_at" in f:
            crash.set_data([f["collision_at"][1]], [f["collision_at"][0]])
        else:
            crash.set_data([], [])
        if "end" in f:
            status = f"end: {f['end']}"
        else:
            status = BRANCH_SHORT[f["branch"]]
        readings = "".join(str(int(v)) for v in f["sensors"])
        counter.set_text(f"step {f['step']:>4}/{total}  sensors {readings}  {status:<14}")

    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    writer = PillowWriter(fps=fps)
    with writer.saving(fig, str(out), dpi=GIF_DPI):  # one draw per frame (FuncAnimation: two)
        for i in range(len(order)):
            update(i)
            writer.grab_frame()
    return out


def write_route_gif(
    run_dir: Path,
    out: Path | None = None,
    *,
    seed: int | None = None,
    fps: int = DEFAULT_FPS,
    max_frames: int = DEFAULT_MAX_FRAMES,
) -> Path:
    """Animate the run's route.json (or, with `seed` or without route.json, a fresh greedy episode).

    Default `out`: `RUN_DIR/plots/route.gif`. Raises `RunRecordsError` without a checkpoint.
    """
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise RunRecordsError(f"{run_dir}: not a folder")
    cfg = run_config(run_dir)
    route_path = run_dir / ROUTE_JSON
    if seed is None and route_path.is_file():
        route = json.loads(route_path.read_text())
    else:
        route = greedy_route(cfg, run_dir, seed=seed)
    out = Path(out) if out is not None else run_dir / PLOTS_DIR / GIF_NAME
    return animate_route(cfg, route, out, fps=fps, max_frames=max_frames)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m hybridq.animate",
        description=(
            "Animate one greedy episode of a trained run as a GIF: grid, obstacles, movers, the "
            "robot with its heading and three sensor rays (coloured by reading), goal, step "
            "counter. Uses RUN_DIR/route.json unless --episodes-seed asks for a fresh episode."
        ),
    )
    parser.add_argument("run_dir", type=Path, help="a hybridq.train run folder (with q_table.pt)")
    parser.add_argument(
        "--out", type=Path, default=None, help=f"GIF to write (default RUN_DIR/plots/{GIF_NAME})"
    )
    parser.add_argument(
        "--episodes-seed", type=int, default=None, metavar="N",
        help="run one fresh greedy episode with evaluation seed N (mover phases) instead of "
        "replaying route.json",
    )  # fmt: skip
    parser.add_argument("--fps", type=int, default=DEFAULT_FPS, help="frames (ticks) per second")
    parser.add_argument(
        "--max-frames", type=int, default=DEFAULT_MAX_FRAMES,
        help="longest GIF in ticks (a timed-out episode is cut, its last pose kept)",
    )  # fmt: skip
    args = parser.parse_args(argv)
    if args.fps < 1 or args.max_frames < 2:
        parser.error("--fps must be >= 1 and --max-frames >= 2")
    try:
        out = write_route_gif(
            args.run_dir, args.out, seed=args.episodes_seed, fps=args.fps,
            max_frames=args.max_frames,
        )  # fmt: skip
    except (RunRecordsError, CheckpointError, ValueError, KeyError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
