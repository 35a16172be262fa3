"""A GIF of one greedy episode (`write_route_gif`; the command is `python -m hybridq.animate`).

Each frame shows the grid with its obstacles, the A* path (faint), the movers' patrols (faint)
and the movers, the goal, the robot as a triangle pointing along its heading with its three
sensor rays (forward, forward-left, forward-right; range 3), each ray drawn up to the first
blocked cell it sees (the grid's border where that is the edge) and coloured by its reading
(4 - distance: 0 clear, 1 at 3 cells, 2 at 2 cells, 3 adjacent; `reading_legend`), and a step
counter with the branch that chose the tick's action. The last frame (the pose the episode ended
in) is held for a second.

The episode is a route as greedy evaluation recorded it (`hybridq.learning.greedy`; by default
the run's `route.json`, env 0 of the evaluation after training): every frame shows the recorded
state and the readings the world computed; nothing here simulates or senses. `SceneView` draws
one frame; gym's `render` uses it too. Written with matplotlib's Pillow writer.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.animation import PillowWriter
from matplotlib.patches import Polygon, Rectangle
from omegaconf import DictConfig

from hybridq.maps.scenario import HEADING_DELTAS, SENSOR_DIRECTIONS, Scenario
from hybridq.records.plots import (
    MOVER_COLOUR,
    PLOTS_DIR,
    RunRecordsError,
    draw_map,
    new_figure,
    read_route,
    route_frames,
    run_config,
    run_scenario,
)
from hybridq.records.run_folder import ROUTE_JSON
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
    dr, dc = SENSOR_DIRECTIONS[heading][sensor]
    # reading 4 - d: the blocked cell at distance d; a clear ray is drawn to its full range
    distance = SENSOR_RANGE + 1 - reading if reading > 0 else SENSOR_RANGE
    end = (cell[0] + distance * dr, cell[1] + distance * dc)
    hit = end if reading > 0 else None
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


class SceneView:
    """One scenario's map (obstacles, A* path, patrols, goal) with the robot, its sensor rays,
    the movers, the robot's trail and a crash mark, on a figure of `gif_figsize`; `show` puts
    them where one frame (a `route_frames` frame or a `World.snapshot`) has them."""

    def __init__(self, scenario: Scenario, path=None) -> None:
        self.scenario = scenario
        self.fig = fig = new_figure(gif_figsize(scenario))
        self.ax = ax = fig.add_subplot()
        draw_map(ax, scenario, path)
        ax.grid(False, which="major")
        self.trail = ax.plot([], [], color="0.3", linewidth=1.0, alpha=0.6, zorder=5)[0]
        self.robot = Polygon(np.zeros((3, 2)), closed=True, facecolor="tab:red", edgecolor="k",
                             zorder=8)  # fmt: skip
        ax.add_patch(self.robot)
        self.movers = [
            Rectangle((0, 0), 0.8, 0.8, facecolor=MOVER_COLOUR, edgecolor="k", zorder=7)
            for _ in scenario.movers
        ]
        for m in self.movers:
            ax.add_patch(m)
        self.rays = [
            ax.plot([], [], linewidth=2.2, zorder=9, solid_capstyle="round")[0] for _ in range(3)
        ]
        self.hits = [ax.plot([], [], "x", markersize=8, mew=2.2, zorder=9)[0] for _ in range(3)]
        self.crash = ax.plot([], [], "X", color="red", markersize=14, markeredgecolor="k",
                             zorder=10)[0]  # fmt: skip
        # no tick labels: they dominate the redraw time of every frame
        ax.set_xticks([])
        ax.set_yticks([])
        ax.set_xlabel("")
        ax.set_ylabel("")
        self.title = ax.set_title(" ", fontsize=9, family="monospace")

    def show(self, frame: dict, title: str, trail: list[tuple[int, int]] = ()) -> None:
        """Move the robot, rays, movers and crash mark to `frame`; `trail`: the cells so far."""
        cell, heading = tuple(frame["cell"]), int(frame["heading"])
        self.robot.set_xy(robot_polygon(cell, heading))
        for patch, (mr, mc) in zip(self.movers, frame["movers"], strict=True):
            patch.set_xy((mc - 0.4, mr - 0.4))
        for k, reading in enumerate(int(v) for v in frame["sensors"]):
            xs, ys, hit = ray_segment(cell, heading, k, reading, self.scenario.shape)
            colour = READING_COLOURS[reading]
            self.rays[k].set_data(xs, ys)
            self.rays[k].set_color(colour)
            self.hits[k].set_data([hit[1]] if hit else [], [hit[0]] if hit else [])
            self.hits[k].set_color(colour)
        self.trail.set_data([c for _, c in trail], [r for r, _ in trail])
        if "collision_at" in frame:
            self.crash.set_data([frame["collision_at"][1]], [frame["collision_at"][0]])
        else:
            self.crash.set_data([], [])
        self.title.set_text(title)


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
    """Write a recorded route (`hybridq.learning.greedy`) as a GIF; returns `out`."""
    if scenario is None:
        scenario, path = run_scenario(cfg)
    frames = route_frames(route)
    if not frames:
        raise RunRecordsError("the route has no ticks to animate")
    truncated = len(frames) > max_frames
    if truncated:
        frames = frames[: max_frames - 1] + [frames[-1]]
    hold = max(1, fps)  # the final pose stays up for about a second
    order = list(range(len(frames))) + [len(frames) - 1] * hold

    view = SceneView(scenario, path)
    view.fig.text(
        0.5, 0.01,
        f"{cfg.agent.name} on {cfg.env.name}. {reading_legend()}"
        + (f" (first {max_frames - 1} ticks)" if truncated else ""),
        ha="center", va="bottom", fontsize=8,
    )  # fmt: skip
    view.fig.tight_layout(rect=(0, 0.04, 1, 1))
    total = frames[-1]["step"]

    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    writer = PillowWriter(fps=fps)
    with writer.saving(view.fig, str(out), dpi=GIF_DPI):  # one draw per frame (FuncAnimation: two)
        for i in order:
            f = frames[i]
            status = f"end: {f['end']}" if "end" in f else BRANCH_SHORT[f["branch"]]
            readings = "".join(str(int(v)) for v in f["sensors"])
            view.show(
                f,
                f"step {f['step']:>4}/{total}  sensors {readings}  {status:<14}",
                [g["cell"] for g in frames[: i + 1]],
            )
            writer.grab_frame()
    return out


def write_route_gif(
    run_dir: Path,
    out: Path | None = None,
    *,
    route: list[dict] | None = None,
    fps: int = DEFAULT_FPS,
    max_frames: int = DEFAULT_MAX_FRAMES,
) -> Path:
    """Animate `route` (default: the run's route.json) with the run's config.

    Default `out`: `RUN_DIR/plots/route.gif`. Raises `RunRecordsError` without a checkpoint,
    `RouteRecordError` for a missing or older route.json.
    """
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise RunRecordsError(f"{run_dir}: not a folder")
    cfg = run_config(run_dir)
    if route is None:
        route = read_route(run_dir / ROUTE_JSON)
    out = Path(out) if out is not None else run_dir / PLOTS_DIR / GIF_NAME
    return animate_route(cfg, route, out, fps=fps, max_frames=max_frames)
