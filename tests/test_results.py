"""Results people can look at: run plots, the route GIF, the q-vs-hybrid comparison, the notebook.

Short real runs (a few hundred episodes) into tmp folders; the notebook runs with its smallest
settings injected in a cell after its parameter cell.
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from hybridq import animate as animate_cli
from hybridq import compare
from hybridq import plot as plot_cli
from hybridq.config.schema import compose_config
from hybridq.learning.greedy import BRANCHES, branch_of
from hybridq.maps.scenario import SENSOR_DIRECTIONS
from hybridq.records import animation as animate
from hybridq.records import plots as plot
from hybridq.train import train
from hybridq.world.frame import SENSOR_RANGE

REPO = Path(__file__).resolve().parents[1]
NOTEBOOK = REPO / "notebooks" / "reproduce_report.ipynb"
SMALL = ["agent.episodes=200", "num_envs=32", "eval_episodes=16", "progress_bar=false"]
SERIES_PLOTS = ("reward", "steps", "q_change", "epsilon", "outcomes")


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> dict[str, Path]:
    """Two short real runs: q on static8, hybrid on dynamic5x16 (movers, guided ticks)."""
    base = tmp_path_factory.mktemp("runs")
    out = {}
    for env, agent in (("static8", "q"), ("dynamic5x16", "hybrid")):
        cfg = compose_config([f"env={env}", f"agent={agent}", *SMALL])
        out[f"{env}_{agent}"] = run_dir = base / f"{env}_{agent}"
        train(cfg, run_dir)
    return out


# ---------------------------------------------------------------------------------------------
# plot


@pytest.mark.parametrize("name", ["static8_q", "dynamic5x16_hybrid"])
def test_run_plots_written_with_expected_size(runs, name):
    run_dir = runs[name]
    paths = plot.write_run_plots(run_dir)
    assert [p.stem for p in paths] == [*SERIES_PLOTS, "route"]
    for stem in SERIES_PLOTS:
        png = run_dir / "plots" / f"{stem}.png"
        assert png.is_file()
        with Image.open(png) as im:
            assert im.format == "PNG"
            assert im.size == plot.PLOT_SIZE_PX
    cfg = plot.run_config(run_dir)
    scenario, _ = plot.run_scenario(cfg)
    w, h = plot.route_figsize(scenario)
    with Image.open(run_dir / "plots" / "route.png") as im:
        assert im.size == (round(w * plot.DPI), round(h * plot.DPI))


def _sensed(scenario, cell, movers, direction, distance) -> bool:
    """Whether a ray sees something at `distance` along `direction`: the edge, an obstacle or a
    mover (what the drawn ray must stop at)."""
    rc = (cell[0] + distance * direction[0], cell[1] + distance * direction[1])
    return not scenario.is_free(rc) or rc in movers


def test_route_frames_are_the_recorded_episode(runs):
    run_dir = runs["dynamic5x16_hybrid"]
    cfg = plot.run_config(run_dir)
    scenario, path = plot.run_scenario(cfg)
    assert path[0] == scenario.start and path[-1] == scenario.goal
    route = plot.read_route(run_dir / "route.json")
    frames = plot.route_frames(route)
    assert len(frames) == len(route)  # the ticks, then the end pose instead of the reset pose
    for entry, frame in zip(route, frames, strict=True):
        assert frame["sensors"] == tuple(entry["sensors"])  # the world's readings, as recorded
        assert frame["step"] == entry["steps"]
        # the drawn rays stop where the world's readings say something blocks them
        for k, reading in enumerate(frame["sensors"]):
            direction = SENSOR_DIRECTIONS[frame["heading"]][k]
            ends = SENSOR_RANGE + 1 - reading if reading else SENSOR_RANGE + 1
            movers = set(frame["movers"])
            assert not any(_sensed(scenario, frame["cell"], movers, direction, d)
                           for d in range(1, ends))  # fmt: skip
            if reading:
                assert _sensed(scenario, frame["cell"], movers, direction, ends)
    assert all(f["branch"] in plot.BRANCH_STYLE for f in frames[:-1])
    end = frames[-1]
    assert end["end"] in ("success", "collision", "timeout")
    if end["end"] == "success":
        assert end["cell"] == scenario.goal
    for prev, cur in zip(frames, frames[1:], strict=False):
        assert abs(prev["cell"][0] - cur["cell"][0]) + abs(prev["cell"][1] - cur["cell"][1]) <= 1


def test_a_collision_is_recorded_where_the_move_went():
    """q with an untrained (zero) table on static8 walks forward into the wall ahead."""
    from hybridq.config.build import build
    from hybridq.evaluate import evaluate

    cfg = compose_config(["env=static8", "agent=q"])
    parts = build(cfg, num_envs=1)
    route = evaluate(cfg, parts.table, episodes=1, record_env=0)["route"]
    end = plot.route_frames(route)[-1]
    assert end["end"] == "collision"
    (r0, c0), (r1, c1) = end["cell"], end["collision_at"]
    assert abs(r0 - r1) + abs(c0 - c1) == 1 and not parts.scenarios[0].is_free((r1, c1))


def test_branch_of():
    assert branch_of("hybrid", guided=False, on_path=True) == "q_table"
    assert branch_of("hybrid", guided=True, on_path=True) == "astar"
    assert branch_of("hybrid", guided=True, on_path=False) == "free_space"
    assert branch_of("regions", guided=True, on_path=False) == "region"
    assert tuple(plot.BRANCH_STYLE) == BRANCHES


def _older_route(run_dir: Path, tmp_path: Path) -> Path:
    """A copy of the run whose route.json is as older runs wrote it (no `branch`)."""
    import shutil

    old = tmp_path / "older"
    shutil.copytree(run_dir, old, ignore=shutil.ignore_patterns("plots", "tb"))
    route = json.loads((old / "route.json").read_text())
    (old / "route.json").write_text(json.dumps([{k: v for k, v in e.items() if k != "branch"}
                                                for e in route]))  # fmt: skip
    return old


def test_an_older_route_is_refused_by_the_library_and_recorded_again_by_the_commands(
    runs, tmp_path, capsys
):
    old = _older_route(runs["static8_q"], tmp_path)
    with pytest.raises(plot.RouteRecordError) as exc:
        plot.write_run_plots(old)
    assert str(old / "route.json") in str(exc.value) and "\n" not in str(exc.value)
    assert not (old / "plots").exists()  # refused before drawing anything
    assert plot_cli.main([str(old)]) == 0
    assert "note: " in capsys.readouterr().err and (old / "plots" / "route.png").is_file()
    assert animate_cli.main([str(old), "--out", str(tmp_path / "o.gif"), "--max-frames", "5"]) == 0
    assert (tmp_path / "o.gif").is_file()


def test_moving_average():
    x = np.arange(10.0)
    assert np.allclose(plot.moving_average(x, 3), [1, 2, 3, 4, 5, 6, 7, 8])
    assert np.allclose(plot.moving_average(x, 1), x)
    assert plot.moving_average(x, 20).size == 0
    assert plot.ma_window(10000) == 200 and plot.ma_window(500) == 50 and plot.ma_window(3) == 1


def test_plot_cli(runs, tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        plot_cli.main(["--help"])
    assert exc.value.code == 0
    capsys.readouterr()
    assert plot_cli.main([str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1
    assert plot_cli.main([str(tmp_path / "missing")]) == 2
    assert capsys.readouterr().err.startswith("error: ")


# ---------------------------------------------------------------------------------------------
# animate


def test_gif_has_frames(runs, tmp_path):
    out = animate.write_route_gif(runs["dynamic5x16_hybrid"], tmp_path / "route.gif", fps=8)
    with Image.open(out) as im:
        assert im.format == "GIF"
        assert im.n_frames > 1


def test_animate_cli_fresh_episode(runs, tmp_path, capsys):
    out = tmp_path / "fresh.gif"
    rc = animate_cli.main(
        [str(runs["static8_q"]), "--out", str(out), "--episodes-seed", "7", "--max-frames", "20"]
    )
    assert rc == 0 and out.is_file()
    with Image.open(out) as im:
        assert im.n_frames > 1
    capsys.readouterr()
    assert animate_cli.main([str(tmp_path)]) == 2
    assert capsys.readouterr().err.startswith("error: ")


# ---------------------------------------------------------------------------------------------
# compare


def test_settle_episode():
    w = 10
    assert compare.settle_episode([5.0] * 100, window=w) == w  # flat from the start
    step = [0.0] * 50 + [10.0] * 50
    assert compare.settle_episode(step, window=w) == 50 + w  # the first window all past the step
    rng = np.random.default_rng(0)
    noisy = rng.normal(0, 1, 2000)  # no trend: the noise term keeps it from settling late
    assert compare.settle_episode(noisy, window=100) < 1500
    ramp = np.linspace(0, 1, 1000)  # never stops moving: settles only near the end
    assert compare.settle_episode(ramp, window=10) > 900


def test_q_settle_and_tail():
    eps = [100, 200, 300, 400, 500]
    assert compare.q_settle_episode(eps, [0, 0, 0, 0, 0]) == 100
    assert compare.q_settle_episode(eps, [1.0, 0.5, 0.05, 0.01, 0.0]) == 300
    assert compare.q_settle_episode(eps, [0.1, 1.0, 0.5, 0.4, 0.3]) == 500  # never settles
    assert compare.q_tail_ratio([0, 0, 0]) == 0.0
    assert math.isclose(compare.q_tail_ratio([1.0] * 9 + [0.5], fraction=0.1), 0.5)


def test_compare_table_matches_eval_json(tmp_path, capsys):
    out = tmp_path / "cmp"
    maps, agents = ["static8", "dynamic5x16"], ["q", "hybrid"]
    rc = compare.main(
        [
            "--maps", ",".join(maps), "--agents", ",".join(agents), "--seeds", "0",
            "--episodes", "150", "--num-envs", "32", "--out", str(out), "eval_episodes=16",
        ]
    )  # fmt: skip
    assert rc == 0
    printed = capsys.readouterr().out
    assert "[1/4] static8 q seed 0" in printed
    with (out / "comparison.csv").open(newline="") as f:
        rows = list(csv.DictReader(f))
    assert [(r["env"], r["agent"]) for r in rows] == [(m, a) for m in maps for a in agents]
    md = (out / "comparison.md").read_text()
    for r in rows:
        result = json.loads((out / r["env"] / r["agent"] / "seed0" / "eval.json").read_text())
        for key in (
            "train_seconds",
            "env_steps",
            "success_rate",
            "collision_rate",
            "mean_steps",
            "optimal_steps",
            "optimality_ratio",
        ):
            if result[key] is None:
                assert r[f"{key}_mean"] == ""
            else:
                assert float(r[f"{key}_mean"]) == pytest.approx(result[key], rel=1e-12)
        assert f"| {r['env']} | {r['agent']} | {result['train_seconds']:.1f} |" in md
    for m in maps:
        assert (out / f"compare_{m}.png").is_file()
        assert f"| {m} | " in md.split("## The report's claims")[1]
    assert "984.11" in md and "296.23" in md
    assert "static35 with both q and hybrid is not in this comparison" in md
    runs_rows = list(csv.DictReader((out / "runs.csv").open(newline="")))
    assert len(runs_rows) == 4


def test_compare_claims_from_numbers():
    def row(agent, seconds, settle, q_settle, success=1.0):
        r = {"env": "static35", "agent": agent, "q_delta_zero": False}
        for key, v in (
            ("train_seconds", seconds),
            ("settle_return", settle),
            ("settle_steps", settle),
            ("q_settle", q_settle),
            ("greedy_settle", settle),
            ("success_rate", success),
        ):
            r[f"{key}_mean"], r[f"{key}_std"] = v, 1.0
        return r

    (c,) = compare.claims([row("q", 30.0, 5000, 8000), row("hybrid", 10.0, 4999.5, 9000)])
    assert c["faster"] == "holds" and math.isclose(c["time_ratio"], 3.0)
    assert c["settle_return"] == "holds (spreads overlap)"
    assert c["q_flatter"] == "fails"


def test_greedy_success_episode_reads_the_periodic_evaluations(tmp_path):
    from hybridq.config.schema import compose_config
    from hybridq.train import train

    got = {}
    for agent in ("hybrid", "q"):
        cfg = compose_config(
            ["env=static8", f"agent={agent}", "agent.episodes=600", "num_envs=16"]
            + ["eval_every=100", "periodic_eval_episodes=4", "eval_episodes=4"]
            + ["progress_bar=false", "plots=false"]
        )
        train(cfg, tmp_path / agent)
        got[agent] = compare.greedy_success_episode(tmp_path / agent, 600)
    # the guidance solves static8 from the first evaluation (the tick that passes episode 100
    # ends up to 16 episodes); plain q has not learned it yet
    assert 100 <= got["hybrid"] < 116 and got["q"] == 600


def test_compare_cli_errors(tmp_path, capsys):
    assert compare.main(["--maps", "nowhere", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: unknown env 'nowhere'") and err.count("\n") == 1


# ---------------------------------------------------------------------------------------------
# notebook


@pytest.mark.slow
def test_notebook_runs_with_smallest_settings(tmp_path):
    nbformat = pytest.importorskip("nbformat")
    nbclient = pytest.importorskip("nbclient")
    nb = nbformat.read(NOTEBOOK, as_version=4)
    first = nb.cells[0]
    assert first.cell_type == "code" and "EPISODES =" in first.source
    assert "parameters" in first.metadata.get("tags", [])
    assert all(not c.get("outputs") for c in nb.cells if c.cell_type == "code")  # saved clean
    inject = nbformat.v4.new_code_cell(
        f"EPISODES = 100\nNUM_ENVS = 32\nEVAL_EPISODES = 8\nOUT = {str(tmp_path / 'nb')!r}\n"
    )
    inject.metadata["tags"] = ["injected-parameters"]
    nb.cells.insert(1, inject)
    client = nbclient.NotebookClient(  # timeout: a cell that hangs fails the test
        nb, timeout=300, kernel_name="python3", resources={"metadata": {"path": str(tmp_path)}}
    )
    client.execute()
    images = sum(
        1
        for c in nb.cells
        if c.cell_type == "code"
        for o in c.get("outputs", [])
        if "image/png" in o.get("data", {}) or "image/gif" in o.get("data", {})
    )
    assert images >= 10
    assert (tmp_path / "nb" / "comparison" / "comparison.md").is_file()
