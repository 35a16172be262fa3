"""Pictures of a finished run (`write_run_plots`; the command is `python -m hybridq.plot RUN_DIR`):
PNGs in `RUN_DIR/plots/`.

From the run's own files (`episodes.csv`, `curves.csv`, `route.json`, the config in `q_table.pt`):

- `reward.png`    total reward per episode;
- `steps.png`     steps (ticks) per episode;
- `q_change.png`  mean |Q_now - Q_before| over the table between logging points (`train/q_delta`);
- `epsilon.png`   the exploration rate over episodes (`train/epsilon`);
- `outcomes.png`  shares of success / collision / timeout over episodes (stacked, moving window);
- `route.png`     the map, the A* path, the movers' patrol segments and the greedy evaluation route
                  of `route.json`, each move coloured by the branch that chose it. The route is
                  drawn as the evaluation recorded it (`hybridq.learning.greedy`: each tick's
                  state and branch, the end pose): nothing here simulates or senses.

Per-episode series are drawn raw (faint) with a trailing moving average on top. Its window is
`ma_window(n) = min(200, max(1, n // 10))` episodes for a run of `n` episodes (200 for the
report's 10000), and the average at episode k is the mean of episodes k-w+1..k (drawn from the
first full window on). Logged curves (Q-change) use a moving average of `curve_window(n) =
min(10, max(1, n // 10))` logging points. Epsilon is a deterministic schedule: one line, no average.

Every figure is drawn on a matplotlib `Figure` with the Agg canvas (no pyplot state), at
`FIGSIZE` inches and `DPI`, i.e. `PLOT_SIZE_PX` pixels; `route.png` is sized by the map's aspect
(`route_figsize`).
"""

from __future__ import annotations

import csv
import json
import os
import pickle
import signal
import sys
from collections.abc import Callable
from dataclasses import dataclass
from functools import partial
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import LineCollection
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Rectangle
from omegaconf import DictConfig, OmegaConf

from hybridq.config.build import Components, build
from hybridq.learning.greedy import BRANCHES
from hybridq.maps.scenario import Scenario
from hybridq.records.run_files import load_checkpoint, read_curves, read_episodes
from hybridq.records.run_folder import (
    CHECKPOINT,
    CURVES_CSV,
    EPISODES_CSV,
    ROUTE_JSON,
    CheckpointError,
)
from hybridq.world.outcomes import OUTCOME_NAMES

PLOTS_DIR = "plots"
FIGSIZE = (8.0, 4.5)  # inches
DPI = 100
PLOT_SIZE_PX = (int(FIGSIZE[0] * DPI), int(FIGSIZE[1] * DPI))  # (width, height) of each PNG
MA_MAX_WINDOW = 200
CURVE_MAX_WINDOW = 10
RAW_ALPHA = 0.25
LEGEND_INCHES = 0.9  # room below the map in route.png for the legend

# Colour and legend of each branch of the policy (a route entry's `branch`), in BRANCHES' order
BRANCH_STYLE = dict(
    zip(
        BRANCHES,
        (
            ("tab:blue", "A* guidance (on the path)"),
            ("tab:orange", "free-space rule (off the path)"),
            ("tab:cyan", "region action"),
            ("tab:red", "Q-table (greedy)"),
        ),
        strict=True,
    )
)
OUTCOME_COLOURS = {"success": "tab:green", "collision": "tab:red", "timeout": "0.6"}
MOVER_COLOUR = "tab:purple"
PATH_COLOUR = "tab:blue"


class RunRecordsError(RuntimeError):
    """A folder that is not a hybridq run folder, or misses the records a picture needs."""


class RouteRecordError(RunRecordsError):
    """A run without a usable `route.json`: none, unreadable, or recorded before routes held
    every tick's state and branch and the end pose (older runs)."""


# The fields a picture reads from a route's tick entries and from its end entry
TICK_FIELDS = ("steps", "cell", "heading", "sensors", "movers", "action", "branch")
END_FIELDS = ("steps", "cell", "heading", "sensors", "movers", "end")


# ---------------------------------------------------------------------------------------------
# Reading a run


@dataclass
class Run:
    """What the pictures need from a run folder."""

    run_dir: Path
    config: DictConfig | None
    episodes: dict[str, list]
    curves: dict[str, list]


def load_run(run_dir: Path, config: DictConfig | None = None) -> Run:
    """Read a run folder's records and (unless given as `config`) the config of its checkpoint;
    raises `RunRecordsError` if it has no records."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise RunRecordsError(f"{run_dir}: not a folder")
    ep_path, cv_path = run_dir / EPISODES_CSV, run_dir / CURVES_CSV
    if not ep_path.is_file() or not cv_path.is_file():
        raise RunRecordsError(
            f"{run_dir}: no run records (expected {EPISODES_CSV} and {CURVES_CSV}; "
            "is this a hybridq.train run folder?)"
        )
    episodes = _read_csv(ep_path, read_episodes)
    if not episodes["episode"]:
        raise RunRecordsError(f"{ep_path}: no completed episodes recorded")
    if config is None and (run_dir / CHECKPOINT).is_file():
        config = OmegaConf.create(load_checkpoint(run_dir)["config"])
    return Run(run_dir, config, episodes, _read_csv(cv_path, read_curves))


def _read_csv(path: Path, reader: Callable[[Path], dict]) -> dict:
    """`reader(path)`; a file it cannot read is a `RunRecordsError` naming the file and the
    first line that is not a row of numbers (`outcome` aside) under the header's columns."""
    try:
        return reader(path)
    except (OSError, ValueError, KeyError, TypeError, csv.Error) as exc:
        problem = f"missing column {exc}" if isinstance(exc, KeyError) else str(exc)
        raise RunRecordsError(f"{path}{_bad_line(path)}: unreadable ({problem})") from None


def _bad_line(path: Path) -> str:
    """`:N` of the first malformed line of a run's CSV file (`''` if none is found)."""
    try:
        with Path(path).open(newline="", errors="replace") as f:
            rows = csv.DictReader(f)
            for row in rows:
                for key, value in row.items():
                    if key is None or value is None:  # too many or too few cells
                        return f":{rows.line_num}"
                    if key != "outcome":
                        float(value)
    except ValueError:
        return f":{rows.line_num}"
    except (OSError, csv.Error):
        pass
    return ""


def read_route(path: Path) -> list[dict]:
    """The entries of a `route.json`; raises `RouteRecordError` (one line, naming the file)
    for a missing or unreadable file or one without the recorded states."""
    path = Path(path)
    if not path.is_file():
        raise RouteRecordError(f"{path}: no such file (the route of the run's evaluation)")
    try:
        route = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise RouteRecordError(f"{path}: unreadable ({' '.join(str(exc).split())})") from None
    problem = route_problem(route)
    if problem is not None:
        raise RouteRecordError(f"{path}: {problem}")
    return route


def route_problem(route) -> str | None:
    """Why `route` cannot be drawn as recorded (None if it can): tick entries, then one end
    entry, each with the fields the pictures read (`TICK_FIELDS`, `END_FIELDS`)."""
    if not isinstance(route, list) or not route or not all(isinstance(e, dict) for e in route):
        return "not a list of route entries"
    for k, entry in enumerate(route):
        is_end = k == len(route) - 1
        missing = [f for f in (END_FIELDS if is_end else TICK_FIELDS) if f not in entry]
        if missing:
            return (
                f"entry {k} has no {', '.join(missing)} (recorded before routes held each "
                "tick's state and branch and the end pose)"
            )
    return None


def run_config(run_dir: Path) -> DictConfig:
    """The run's config, from its checkpoint."""
    try:
        return OmegaConf.create(load_checkpoint(run_dir)["config"])
    except CheckpointError as exc:
        raise RunRecordsError(str(exc)) from None


def run_scenario(cfg: DictConfig) -> tuple[Scenario, list[tuple[int, int]]]:
    """The run's (first) scenario and its A* path, rebuilt from the config."""
    return scenario_and_path(build(cfg, num_envs=1))


def scenario_and_path(parts: Components) -> tuple[Scenario, list[tuple[int, int]]]:
    """The (first) scenario of built `parts` and its A* path."""
    return parts.scenarios[0], [tuple(c) for c in parts.world.fields[0].path]


# ---------------------------------------------------------------------------------------------
# Smoothing


def ma_window(n: int) -> int:
    """Moving-average window (episodes) for a run of `n` episodes: min(200, max(1, n // 10))."""
    return min(MA_MAX_WINDOW, max(1, n // 10))


def curve_window(n: int) -> int:
    """Moving-average window (logging points) for a curve of `n` points."""
    return min(CURVE_MAX_WINDOW, max(1, n // 10))


def moving_average(values, window: int) -> np.ndarray:
    """Trailing mean over `window` values; element i averages values[i : i + window].

    Has `len(values) - window + 1` elements; element i belongs to position i + window - 1.
    """
    x = np.asarray(values, dtype=np.float64)
    if window <= 1 or len(x) < window:
        return x.copy() if window <= 1 else np.empty(0)
    c = np.cumsum(np.concatenate([[0.0], x]))
    return (c[window:] - c[:-window]) / window


# ---------------------------------------------------------------------------------------------
# Route: the greedy episode as evaluation recorded it, tick by tick, then the pose it ended in


def route_frames(route: list[dict]) -> list[dict]:
    """The frames of a recorded route (`route_problem` is None): per tick entry its cell,
    heading, sensors, movers (tuples), `step`, `action` and `branch`; the end entry's pose with
    `end` (an outcome name) and, for a collision, `collision_at`."""
    frames = []
    for e in route:
        frame = {
            "cell": tuple(e["cell"]),
            "heading": int(e["heading"]),
            "sensors": tuple(int(v) for v in e["sensors"]),
            "movers": [tuple(m) for m in e["movers"]],
            "step": int(e["steps"]),
        }
        if "end" in e:
            frame["end"] = OUTCOME_NAMES[int(e["end"])]
            if "collision_at" in e:
                frame["collision_at"] = tuple(e["collision_at"])
        else:
            frame["action"] = int(e["action"])
            frame["branch"] = str(e["branch"])
        frames.append(frame)
    return frames


# ---------------------------------------------------------------------------------------------
# Drawing


def new_figure(figsize=FIGSIZE) -> Figure:
    fig = Figure(figsize=figsize, dpi=DPI)
    FigureCanvasAgg(fig)
    return fig


def save_figure(fig: Figure, out: Path) -> None:
    """`fig` as a PNG at `DPI`, laid out already (`tight_layout`). `tight_layout` leaves a
    placeholder layout engine on the figure, and savefig then runs a layout pass of its own
    (a draw without rendering: up to a third of a figure's time here); the figure gets none."""
    fig.set_layout_engine(None)
    fig.savefig(out, dpi=DPI)


def _title(run: Run) -> str:
    if run.config is None:
        return run.run_dir.name
    c = run.config
    return f"{c.agent.name} on {c.env.name} (seed {c.seed})"


def _series_figure(
    ax, x, y, window: int, colour: str, label: str, alpha: float = RAW_ALPHA
) -> None:
    ax.plot(x, y, color=colour, alpha=alpha, linewidth=0.7, label=f"{label} (raw)")
    ma = moving_average(y, window)
    if len(ma):
        ax.plot(
            x[window - 1 :], ma, color=colour, linewidth=1.8, label=f"moving average ({window})"
        )
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=8)


def plot_episode_series(run: Run, key: str, ylabel: str, title: str, colour: str, out: Path):
    y = np.asarray(run.episodes[key], dtype=np.float64)
    x = np.arange(1, len(y) + 1)
    fig = new_figure()
    ax = fig.add_subplot()
    _series_figure(ax, x, y, ma_window(len(y)), colour, key)
    ax.set_xlabel("episode (completed, across all envs)")
    ax.set_ylabel(ylabel)
    ax.set_title(f"{title}: {_title(run)}")
    fig.tight_layout()
    save_figure(fig, out)
    return out


def plot_q_change(run: Run, out: Path) -> Path:
    fig = new_figure()
    ax = fig.add_subplot()
    x = np.asarray(run.curves.get("episodes", []))
    y = np.asarray(run.curves.get("train/q_delta", []), dtype=np.float64)
    if len(y):
        _series_figure(ax, x, y, curve_window(len(y)), "tab:purple", "mean |dQ|", alpha=0.45)
    interval = run.config.log_every if run.config is not None else "?"
    ax.set_xlabel("episode (completed, across all envs)")
    ax.set_ylabel(f"mean |Q_now - Q_before|\n(reward units, per {interval} episodes)")
    ax.set_title(f"Q-value change: {_title(run)}")
    fig.tight_layout()
    save_figure(fig, out)
    return out


def plot_epsilon(run: Run, out: Path) -> Path:
    fig = new_figure()
    ax = fig.add_subplot()
    x = np.asarray(run.curves.get("episodes", []))
    y = np.asarray(run.curves.get("train/epsilon", []), dtype=np.float64)
    ax.plot(x, y, color="tab:green", linewidth=1.8, label="epsilon at the logging point")
    ax.set_ylim(0, 1.05)
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    ax.set_xlabel("episode (completed, across all envs)")
    ax.set_ylabel("epsilon (probability of a random action)")
    ax.set_title(f"Exploration rate: {_title(run)}")
    fig.tight_layout()
    save_figure(fig, out)
    return out


def outcome_shares(outcomes: list[str], window: int) -> dict[str, np.ndarray]:
    """Per outcome, its share over the trailing `window` episodes (from the first full window)."""
    arr = np.asarray(outcomes)
    return {
        name: moving_average((arr == name).astype(np.float64), window) for name in OUTCOME_COLOURS
    }


def plot_outcomes(run: Run, out: Path) -> Path:
    outcomes = run.episodes["outcome"]
    w = ma_window(len(outcomes))
    shares = outcome_shares(outcomes, w)
    x = np.arange(w, len(outcomes) + 1)
    fig = new_figure()
    ax = fig.add_subplot()
    ax.stackplot(
        x,
        *(shares[k] * 100 for k in OUTCOME_COLOURS),
        labels=list(OUTCOME_COLOURS),
        colors=list(OUTCOME_COLOURS.values()),
        alpha=0.85,
    )
    ax.set_xlim(1, max(len(outcomes), 2))
    ax.set_ylim(0, 100)
    ax.legend(loc="lower right", fontsize=8)
    ax.set_xlabel("episode (completed, across all envs)")
    ax.set_ylabel(f"share of the last {w} episodes (%)")
    ax.set_title(f"Episode outcomes: {_title(run)}")
    fig.tight_layout()
    save_figure(fig, out)
    return out


def route_figsize(scenario: Scenario) -> tuple[float, float]:
    """Inches for `route.png`: 8 wide, the map's aspect, room below for the legend."""
    h, w = scenario.shape
    height = float(np.clip(7.0 * h / w + 1.0 + LEGEND_INCHES, 3.5, 10.0))
    return 8.0, round(height * DPI) / DPI  # whole pixels


def draw_map(ax, scenario: Scenario, path=None, patrols: bool = True) -> None:
    """Obstacles, grid, start/goal, the A* path and the movers' lanes (each kind's declared
    `shape`) on `ax`."""
    h, w = scenario.shape
    ax.imshow(scenario.blocked, cmap="Greys", vmin=0, vmax=1.25, interpolation="nearest", zorder=0)
    # cell borders as one collection (minor-tick grids make every redraw of an animation slow)
    edges = [[(x, -0.5), (x, h - 0.5)] for x in np.arange(-0.5, w, 1)]
    edges += [[(-0.5, y), (w - 0.5, y)] for y in np.arange(-0.5, h, 1)]
    ax.add_collection(LineCollection(edges, colors="0.85", linewidths=0.4, zorder=0.5))
    step = max(1, int(np.ceil(max(h, w) / 10)))
    ax.set_xticks(np.arange(0, w, step))
    ax.set_yticks(np.arange(0, h, step))
    ax.set_xlabel("column")
    ax.set_ylabel("row")
    if patrols:
        for mv in scenario.movers:
            shape = mv.shape  # an area: a box between its corners; else a line through them
            if shape.kind == "area":
                (r0, c0), (r1, c1) = shape.points
                ax.add_patch(
                    Rectangle(
                        (c0 - 0.5, r0 - 0.5), c1 - c0 + 1, r1 - r0 + 1, color=MOVER_COLOUR,
                        alpha=0.15, linewidth=0, zorder=1,
                    )
                )  # fmt: skip
                continue
            ax.plot(
                [c for _, c in shape.points], [r for r, _ in shape.points], color=MOVER_COLOUR,
                alpha=0.35, linewidth=7, solid_capstyle="round", zorder=1,
            )  # fmt: skip
    if path:
        ax.plot(
            [c for _, c in path], [r for r, _ in path], color=PATH_COLOUR, linewidth=7,
            alpha=0.2, solid_capstyle="round", zorder=2,
        )  # fmt: skip
    for (r, c), mark, colour in ((scenario.start, "S", "tab:green"), (scenario.goal, "G", "gold")):
        ax.plot(c, r, "s", color=colour, markersize=11, zorder=3, markeredgecolor="k")
        ax.text(c, r, mark, ha="center", va="center", fontsize=7, weight="bold", zorder=4)
    ax.set_xlim(-0.5, w - 0.5)
    ax.set_ylim(h - 0.5, -0.5)


def plot_route(
    cfg: DictConfig, route: list[dict], out: Path, scenario=None, path=None, title=None
) -> Path:
    """`route.png`: map, A* path, patrols and the greedy route coloured by branch."""
    if scenario is None:
        scenario, path = run_scenario(cfg)
    frames = route_frames(route)
    fig = new_figure(route_figsize(scenario))
    ax = fig.add_subplot()
    draw_map(ax, scenario, path)
    # each move a segment, each tick without one a dot, coloured by branch: one collection
    # and a line of dots per branch (an artist per tick made long routes slow to draw)
    used, segments, colours, dots = set(), [], [], {}
    for a, b in zip(frames, frames[1:], strict=False):
        colour = BRANCH_STYLE[a["branch"]][0]
        used.add(a["branch"])
        (r0, c0), (r1, c1) = a["cell"], b["cell"]
        if (r0, c0) == (r1, c1):
            dots.setdefault(colour, []).append((c0, r0))
        else:
            segments.append([(c0, r0), (c1, r1)])
            colours.append(colour)
    if segments:
        ax.add_collection(
            LineCollection(
                segments, colors=colours, linewidths=2.0, zorder=5, capstyle="projecting"
            )
        )
    for colour, cells in dots.items():
        xs, ys = zip(*cells, strict=True)
        ax.plot(xs, ys, "o", color=colour, markersize=5, zorder=5, alpha=0.8, linestyle="")
    if frames:
        last = frames[-1]
        r, c = last["cell"]
        ax.plot(c, r, "o", color="k", markersize=6, zorder=6)
        if "collision_at" in last:
            cr, cc = last["collision_at"]
            ax.plot(cc, cr, "X", color="red", markersize=13, markeredgecolor="k", zorder=7)
    handles = [
        Line2D([], [], color=BRANCH_STYLE[k][0], linewidth=2.6, label=BRANCH_STYLE[k][1])
        for k in BRANCH_STYLE
        if k in used
    ]
    handles += [
        Line2D([], [], color=PATH_COLOUR, alpha=0.2, linewidth=7, label="A* path (movers ignored)"),
        Line2D([], [], color="k", marker="o", linestyle="", label="route end; dot = no move"),
    ]
    if scenario.movers:
        handles.append(
            Line2D([], [], color=MOVER_COLOUR, alpha=0.35, linewidth=7, label="mover patrols")
        )
    if frames and "collision_at" in frames[-1]:
        handles.append(
            Line2D([], [], color="red", marker="X", linestyle="", markersize=10, label="collision")
        )
    fig.legend(handles=handles, loc="lower center", ncol=2, fontsize=8, frameon=False)
    end = frames[-1].get("end", "?") if frames else "no ticks"
    ax.set_title(
        title
        or f"greedy route: {cfg.agent.name} on {cfg.env.name}, {max(len(frames) - 1, 0)} steps, "
        f"{end}"
    )
    fig.tight_layout(rect=(0, LEGEND_INCHES / fig.get_figheight(), 1, 1))
    save_figure(fig, out)
    return out


def write_run_plots(
    run_dir: Path,
    route: list[dict] | None = None,
    *,
    config: DictConfig | None = None,
    parts: Components | None = None,
    child: FigureChild | None = None,
) -> list[Path]:
    """Write the run's PNGs into `run_dir/plots/`; returns their paths (route.png last).

    `route.png` needs the config (the checkpoint's, or `config`) and draws `route` (default:
    the run's `route.json`, read before anything is drawn) on the map of `parts` (the run's
    built `Components`; default: built again from the config). Raises `RunRecordsError` for a
    folder without records, `RouteRecordError` for a missing or older route.json. With `child`
    (a `FigureChild`, used up here) half the figures are drawn there (`draw_figures`).
    """
    run = load_run(run_dir, config=config)
    if run.config is not None and route is None:
        route = read_route(Path(run_dir) / ROUTE_JSON)
    out = Path(run_dir) / PLOTS_DIR
    out.mkdir(exist_ok=True)
    figures = [  # (file name, drawing function, its arguments before `out`)
        ("reward.png", plot_episode_series,
         (run, "return", "total reward per episode (reward units)", "Return", "tab:blue")),
        ("steps.png", plot_episode_series,
         (run, "steps", "steps per episode (ticks)", "Episode length", "tab:brown")),
        ("q_change.png", plot_q_change, (run,)),
        ("epsilon.png", plot_epsilon, (run,)),
        ("outcomes.png", plot_outcomes, (run,)),
    ]  # fmt: skip
    pngs = [out / name for name, _, _ in figures]
    draws = [partial(draw, *args, png) for (_, draw, args), png in zip(figures, pngs, strict=True)]
    if run.config is not None:
        # the map before any drawing: built here, never in a forked child (torch, numba)
        scenario, path = scenario_and_path(parts) if parts is not None else run_scenario(run.config)
        pngs.append(out / "route.png")
        draws.append(partial(plot_route, run.config, route, pngs[-1], scenario, path))
    draw_figures(draws, child)
    return pngs


def _cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def _threads() -> int:
    """This process's threads (Linux's count: Python's and native ones, e.g. torch's and
    numba's); 0 where it cannot be read."""
    try:
        with open("/proc/self/status") as f:
            return next(int(line.split()[1]) for line in f if line.startswith("Threads:"))
    except (OSError, StopIteration, ValueError, IndexError):
        return 0


class FigureChild:
    """A child process that draws every other figure of a run's plots while the run's own
    process draws the rest (`draw_figures`; what it saves: docs/performance.md). It is
    forked when the run starts, before any thread
    runs (a fork of a process whose threads may hold locks can hang the child), and waits on a
    pipe for the figures (pickled drawings) or its end; `fork` gives None where that cannot be
    safe or useful (not Linux, one core, threads already running)."""

    def __init__(self, pid: int, pipe: int) -> None:
        self.pid, self.pipe = pid, pipe

    @classmethod
    def fork(cls) -> FigureChild | None:
        if sys.platform != "linux" or _cores() < 2 or _threads() != 1:
            return None
        read, write = os.pipe()
        pid = os.fork()
        if pid == 0:  # the child: draw what comes, then leave without the parent's exit handlers
            code = 1
            try:
                signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent's Ctrl-C ends it by EOF
                os.close(write)
                with os.fdopen(read, "rb") as f:
                    data = f.read()
                for draw in pickle.loads(data) if data else []:
                    draw()
                code = 0
            finally:
                os._exit(code)
        os.close(read)
        return cls(pid, write)

    def send(self, figures: list[Callable[[], object]]) -> bool:
        """Hand `figures` to the child to draw (once); False if they could not be sent."""
        try:
            data = pickle.dumps(figures)
        except Exception:  # e.g. a drawing that does not pickle: the caller draws it
            return False
        pipe, self.pipe = self.pipe, -1
        try:
            with os.fdopen(pipe, "wb") as f:
                f.write(data)
        except OSError:
            return False
        return True

    def close(self) -> bool:
        """Wait for the child to end (it draws what it was sent first); whether it drew all."""
        if self.pipe >= 0:
            os.close(self.pipe)
            self.pipe = -1
        if self.pid <= 0:
            return False
        _, status = os.waitpid(self.pid, 0)
        self.pid = 0
        return os.WIFEXITED(status) and os.WEXITSTATUS(status) == 0


def draw_figures(figures: list[Callable[[], object]], child: FigureChild | None = None) -> None:
    """Call each figure's drawing: with `child` (a `FigureChild`, used up here), every other
    one there while this process draws the rest. If the child fails in any way, its figures
    are drawn here again, so an error is raised here as it would be without it."""
    theirs, mine = figures[0::2], figures[1::2]
    if child is None or len(figures) < 2 or not child.send(theirs):
        theirs, mine = [], figures
    try:
        for draw in mine:
            draw()
    finally:
        drawn = child.close() if child is not None else True
    if not drawn:
        for draw in theirs:  # raises what the child met
            draw()
