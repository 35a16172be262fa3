"""Picture details that can mislead a reader (the GIF's sensor legend and its rays), and how
the figures are drawn."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from hybridq.maps.scenario import load_scenario
from hybridq.records import animation as animate

COLOUR_NAMES = {"0.55": "grey", "gold": "yellow", "darkorange": "orange", "red": "red"}


def test_legend_names_each_reading_with_its_ray_colour():
    legend = animate.reading_legend()
    for reading, colour in enumerate(animate.READING_COLOURS):
        assert f"{reading} {COLOUR_NAMES[colour]}" in legend
    assert "3 red (adjacent)" in legend and "1 yellow (3 cells)" in legend


@pytest.mark.parametrize("heading", range(4))
@pytest.mark.parametrize("cell", [(0, 0), (0, 7), (7, 0), (7, 7), (1, 1), (3, 4)])
def test_rays_stay_on_the_grid(cell, heading):
    scenario = load_scenario("static8")
    if not scenario.is_free(cell):
        pytest.skip("an obstacle cell")
    h, w = scenario.shape
    for k, reading in [(k, r) for k in range(3) for r in range(4)]:  # every sensor, any reading
        xs, ys, hit = animate.ray_segment(cell, heading, k, reading, scenario.shape)
        for x, y in zip(xs, ys, strict=True):
            assert -0.5 <= x <= w - 0.5 and -0.5 <= y <= h - 0.5, (k, reading, xs, ys)
        if hit is not None:
            assert (hit[1], hit[0]) == (xs[1], ys[1])


def test_a_ray_inside_the_grid_is_unchanged():
    # facing east from (3, 0) with reading 1 (blocked 3 cells ahead), far from any border
    xs, ys, hit = animate.ray_segment((3, 0), 0, 0, 1, (8, 8))
    assert (xs, ys, hit) == ([0, 3], [3, 3], (3, 3))


def test_comparison_of_two_reward_schemes_has_no_twin_axes_and_no_nan(tmp_path, monkeypatch):
    """q (unit rewards) and hybrid (area rewards) on static8, tabled from finished runs as the
    notebook does: a return panel per agent (no twin axes), the runs' training time (not nan)."""
    from matplotlib.figure import Figure

    from hybridq.compare import write_comparison
    from hybridq.config.schema import compose_config
    from hybridq.train import train

    run_dirs = []
    for agent, reward in (("q", "unit"), ("hybrid", "area")):
        cfg = compose_config(
            ["env=static8", f"agent={agent}", f"agent.reward={reward}", "agent.episodes=60",
             "num_envs=16", "eval_episodes=4", "progress_bar=false", "plots=false", "eval_every=0"]
        )  # fmt: skip
        run_dirs.append(tmp_path / agent)
        train(cfg, run_dirs[-1])
    figures = []
    save = Figure.savefig
    monkeypatch.setattr(
        Figure, "savefig", lambda fig, *a, **k: (figures.append(fig), save(fig, *a, **k))
    )
    paths = write_comparison(run_dirs, tmp_path / "cmp")
    md = paths["md"].read_text()
    assert "nan" not in md and "Training time of the runs" in md
    (fig,) = [f for f in figures if len(f.axes) >= 3]
    boxes = [tuple(ax.get_position().bounds) for ax in fig.axes]
    assert len(boxes) == len(set(boxes)) == 4  # return q, return hybrid, steps, success
    labels = [ax.get_ylabel() for ax in fig.axes[:2]]
    assert "unit" in labels[0] and "area" in labels[1]


FIGURE_CHILD_SCRIPT = """
import functools, os, pathlib, sys, threading, time
from hybridq.records import plots

plots._cores = lambda: 2  # the split also where CI has one core
out = pathlib.Path(sys.argv[1])
parent = os.getpid()

def write_pid(path, fail_in_child=False, fail=False):
    if fail or (fail_in_child and os.getpid() != parent):
        raise ValueError(f"cannot draw {path.name}")
    path.write_text(str(os.getpid()))

def figures(names, **kw):
    return [functools.partial(write_pid, out / n, **kw) for n in names]

assert plots._threads() == 1, plots._threads()
plots.draw_figures(figures([f"f{k}" for k in range(5)]), plots.FigureChild.fork())
# a figure the child cannot draw is drawn here again; one that cannot be drawn raises here
plots.draw_figures(figures(["g0", "g1", "g2"], fail_in_child=True), plots.FigureChild.fork())
try:
    plots.draw_figures(figures(["h0"], fail=True) + figures(["h1"]), plots.FigureChild.fork())
except ValueError as exc:
    print("raised:", exc)
child = plots.FigureChild.fork()
child.close()  # unused: it ends on its own
threading.Thread(target=time.sleep, args=(2,), daemon=True).start()
print("with a thread:", plots.FigureChild.fork())
print("parent:", parent)
"""


@pytest.mark.skipif(sys.platform != "linux", reason="the figure child is a fork on Linux")
def test_figures_are_drawn_on_two_cores_and_a_failed_child_is_drawn_again(tmp_path):
    # a fresh process: pytest's has threads (and a fork is refused where threads run)
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1"}
    done = subprocess.run(
        [sys.executable, "-c", FIGURE_CHILD_SCRIPT, str(tmp_path)],
        capture_output=True, text=True, env=env, timeout=120,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    lines = dict(line.split(": ", 1) for line in done.stdout.splitlines())
    parent = int(lines["parent"])
    pids = [int((tmp_path / f"f{k}").read_text()) for k in range(5)]
    assert pids[1::2] == [parent] * 2 and parent not in pids[0::2]
    assert [int((tmp_path / f"g{k}").read_text()) for k in range(3)] == [parent] * 3
    assert lines["raised"] == "cannot draw h0"
    assert lines["with a thread"] == "None"
