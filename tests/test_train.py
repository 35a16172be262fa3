"""The trainer (issue "The trainer", item 8): `train(cfg, run_dir)`, its records, the CLIs.

- the hybrid on a map where no sensor ever fires along the A* path walks it exactly and never
  touches the table; `q` on a tiny map converges to the BFS optimum;
- every record of a run (TensorBoard scalars and hparams, episodes.csv, curves.csv, the
  checkpoint, eval.json), cross-checked against each other;
- determinism per seed; `python -m hybridq.evaluate` and `python -m hybridq.train` as
  subprocesses; every env x agent pair of SPEC 9; resuming (mid-run checkpoint, finished run,
  extended run, refused checkpoints).
Runs are kept tiny (`num_envs` 16-64, a few hundred episodes, `progress_bar=false`).
"""

from __future__ import annotations

import csv
import json
import math
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from omegaconf import OmegaConf

import hybridq.records.checkpoints as checkpoints_module
from hybridq.config.schema import compose_config
from hybridq.evaluate import main as evaluate_main
from hybridq.learning.encoding import StateEncoder
from hybridq.learning.qtable import epsilon_at
from hybridq.maps.scenario import load_scenario
from hybridq.planning.baselines import optimal_steps
from hybridq.records.run_files import load_checkpoint, read_curves, read_episodes
from hybridq.records.run_folder import CheckpointError
from hybridq.train import train
from hybridq.world.batched import World

REPO = Path(__file__).resolve().parents[1]
SCALARS = (
    "train/episode_return",
    "train/episode_length",
    "train/success_rate",
    "train/collision_rate",
    "train/q_delta",
    "train/epsilon",
    "perf/env_steps_per_s",
)
EVAL_KEYS = (
    "success_rate",
    "collision_rate",
    "timeout_rate",
    "mean_steps",
    "optimal_steps",
    "optimality_ratio",
    "train_seconds",
    "env_steps",
    "episodes",
)
OUTCOMES = {"success", "collision", "timeout"}

# 13x13 open map, S (9, 3), G (3, 9): every shortest route stays in rows/cols 3..9, so no
# sensor ray (range 3) ever reaches the border wall along the A* path: all readings stay 0.
OPEN13 = "\n".join(
    "".join("S" if (r, c) == (9, 3) else "G" if (r, c) == (3, 9) else "." for c in range(13))
    for r in range(13)
)
# 3x5 map with a wall: from (0, 0) to (0, 3) the robot must go round: 7 steps (Manhattan 3).
TINY = "S.#G.\n..#..\n.....\n"


def cfg_of(*overrides: str):
    return compose_config(["progress_bar=false", *overrides])


def write_map(folder: Path, name: str, text: str) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / name
    path.write_text(text + ("" if text.endswith("\n") else "\n"))
    return path


def read_json(path: Path) -> dict:
    return json.loads(Path(path).read_text())


def without(d: dict, *keys: str) -> dict:
    return {k: v for k, v in d.items() if k not in keys}


def csv_rows(path: Path) -> list[list[str]]:
    with Path(path).open(newline="") as f:
        return list(csv.reader(f))


def tb_scalars(run_dir: Path) -> dict[str, list[tuple[int, float]]]:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(Path(run_dir) / "tb"))
    acc.Reload()
    return {t: [(e.step, e.value) for e in acc.Scalars(t)] for t in acc.Tags()["scalars"]}


def tb_hparams(run_dir: Path) -> dict:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    from tensorboard.plugins.hparams import plugin_data_pb2

    acc = EventAccumulator(str(Path(run_dir) / "tb"))
    acc.Reload()
    content = acc.PluginTagToContent("hparams")
    start = plugin_data_pb2.HParamsPluginData.FromString(content["_hparams_/session_start_info"])
    out = {}
    for k, v in start.session_start_info.hparams.items():
        kind = v.WhichOneof("kind")
        out[k] = getattr(v, kind)
    return out


def run_clis(*commands: list[str], cwd: Path) -> list[subprocess.CompletedProcess]:
    """Run `python ARGS...` commands concurrently (most of their time is imports)."""
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    env.pop("HYDRA_FULL_ERROR", None)
    procs = [
        subprocess.Popen(
            [sys.executable, *args],
            cwd=cwd,
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for args in commands
    ]
    done = []
    for proc, args in zip(procs, commands, strict=True):
        out, err = proc.communicate(timeout=300)
        done.append(subprocess.CompletedProcess(args, proc.returncode, out, err))
    return done


# ------------------------------------------------------------------------------------------------
# shared runs (module scope: trained once)

SMALL_DYNAMIC = (
    "env=dynamic5x16",
    "agent=hybrid",
    "agent.episodes=300",
    "num_envs=32",
    "log_every=100",
    "checkpoint_every=100",
    "checkpoint_min_seconds=0",
    "eval_episodes=16",
)


@pytest.fixture(scope="module")
def dynamic_run(tmp_path_factory) -> tuple[Path, dict, object]:
    """A short hybrid run on dynamic5x16 (movers: non-trivial episodes and a learning table)."""
    run_dir = tmp_path_factory.mktemp("dynamic_run")
    cfg = cfg_of(*SMALL_DYNAMIC)
    result = train(cfg, run_dir)
    return run_dir, result, cfg


def copy_run(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


# ------------------------------------------------------------------------------------------------
# the hybrid follows the path and never learns where nothing is near it; q converges


@pytest.mark.parametrize(
    ("env", "danger_source", "optimum"),
    [
        ("open13", "any", 12),  # the report's rule: nothing ever reads >= 1 along this path
        ("static8", "movers", 18),  # static walls do not count: every tick guided
    ],
)
def test_hybrid_follows_path_and_never_updates_table(tmp_path, env, danger_source, optimum):
    overrides = [
        "env=static8", "agent=hybrid", f"agent.danger_source={danger_source}",
        "agent.learn_guided=false",  # Algorithm 3 (the default learns on guided ticks too)
    ]  # fmt: skip
    if env == "open13":
        overrides.append(f"env.map={write_map(tmp_path / 'maps', 'open13.map', OPEN13)}")
    run = tmp_path / "run"
    cfg = cfg_of(*overrides, "agent.episodes=200", "num_envs=16", "eval_episodes=4")
    result = train(cfg, run)
    scen = load_scenario(cfg.env.map)
    assert optimal_steps(scen) == optimum
    assert result["success_rate"] == 1.0
    assert result["mean_steps"] == result["optimal_steps"] == optimum
    assert result["optimality_ratio"] == 1.0
    ckpt = load_checkpoint(run)
    assert not ckpt["q_table"].any(), "guided ticks must not update the table"
    eps = read_episodes(run / "episodes.csv")
    assert set(eps["outcome"]) == {"success"} and set(eps["steps"]) == {optimum}
    assert set(read_curves(run / "curves.csv")["train/q_delta"]) == {0.0}
    # and the greedy route is the A* path itself, every tick guided (the last entry, `end`, is
    # recorded after the auto-reset: see hybridq/records/plots.py)
    route = read_json(run / "route.json")
    ticks = [s for s in route if "end" not in s]
    assert [tuple(s["cell"]) for s in ticks] == World([scen], 1).fields[0].path[:-1]
    assert all(s["guided"] and s["on_path"] for s in ticks)
    assert route[-1]["end"] == 1  # SUCCESS


def test_q_converges_to_bfs_optimum_on_tiny_map(tmp_path):
    path = write_map(tmp_path / "maps", "tiny.map", TINY)
    assert optimal_steps(load_scenario(path)) == 7
    cfg = cfg_of(
        "env=static8",
        f"env.map={path}",
        "agent=q",
        "agent.episodes=1000",
        "num_envs=32",
        "eval_episodes=4",
    )
    result = train(cfg, tmp_path / "run")
    assert result["success_rate"] == 1.0
    assert result["mean_steps"] == result["optimal_steps"] == 7.0
    assert result["optimality_ratio"] == 1.0
    # the learning shows in the records: late episodes succeed far more than early ones
    eps = read_episodes(tmp_path / "run" / "episodes.csv")
    early = eps["outcome"][:100].count("success")
    late = eps["outcome"][-100:].count("success")
    assert late > early and late >= 80


# ------------------------------------------------------------------------------------------------
# the records of a run


def test_run_writes_every_record(dynamic_run):
    run, result, cfg = dynamic_run
    n = int(cfg.agent.episodes)
    eps_start = 1.0  # the hybrid default (the report: 0.8 on a map with movers)

    # eval.json: the keys of SPEC 8, equal to what train() returned
    ev = read_json(run / "eval.json")
    for key in EVAL_KEYS:
        assert key in ev, key
    assert ev == json.loads(json.dumps(result))
    assert ev["episodes"] == n
    assert math.isclose(ev["success_rate"] + ev["collision_rate"] + ev["timeout_rate"], 1.0)
    assert ev["env_steps"] > 0 and ev["env_steps"] % cfg.num_envs == 0
    assert ev["train_seconds"] > 0
    assert ev["eval_episodes"] == 16 == len(ev["steps_per_episode"])
    assert ev["optimal_steps"] >= 15  # the corridor is 15 steps long; movers can only add

    # episodes.csv: exactly N rows, indices 0..N-1, outcome names
    rows = csv_rows(run / "episodes.csv")
    assert rows[0] == ["episode", "return", "steps", "outcome"]
    assert len(rows) == n + 1
    eps = read_episodes(run / "episodes.csv")
    assert eps["episode"] == list(range(n))
    assert set(eps["outcome"]) <= OUTCOMES
    assert all(s >= 1 for s in eps["steps"])

    # curves.csv: one row per logging point, each the mean over its window of episodes.csv
    curves = read_curves(run / "curves.csv")
    assert list(curves) == ["episodes", *SCALARS]
    xs = curves["episodes"]
    assert xs == sorted(xs) and xs[-1] == n
    assert all(b // 100 > a // 100 for a, b in zip([0, *xs[:-1]], xs, strict=True))
    lo = 0
    for k, x in enumerate(xs):
        window = slice(lo, x)
        m = x - lo
        assert curves["train/episode_return"][k] == pytest.approx(
            sum(eps["return"][window]) / m, rel=1e-5
        )
        assert curves["train/episode_length"][k] == pytest.approx(
            sum(eps["steps"][window]) / m, rel=1e-5
        )
        assert curves["train/success_rate"][k] == pytest.approx(
            eps["outcome"][window].count("success") / m, rel=1e-5
        )
        assert curves["train/collision_rate"][k] == pytest.approx(
            eps["outcome"][window].count("collision") / m, rel=1e-5
        )
        # epsilon of the window's last tick: decayed from the previous point, not past this one
        eps_k = curves["train/epsilon"][k]
        hi = epsilon_at(lo, eps_start, cfg.agent.eps_end, n)
        low = epsilon_at(x, eps_start, cfg.agent.eps_end, n)
        assert low * (1 - 1e-5) <= eps_k <= hi * (1 + 1e-5)
        assert curves["train/q_delta"][k] >= 0
        assert curves["perf/env_steps_per_s"][k] > 0
        lo = x
    assert max(curves["train/q_delta"]) > 0  # the hybrid learned near the movers

    # TensorBoard: the same scalars against env steps (`train/episodes` names the logging point;
    # points before every env ended an episode are left out), plus the hparams
    tb = tb_scalars(run)
    steps = [s for s, _ in tb["train/episodes"]]
    rows = [xs.index(int(v)) for _, v in tb["train/episodes"]]
    assert rows[-1] == len(xs) - 1 and steps == sorted(steps) and steps[-1] == ev["env_steps"]
    for tag in SCALARS:
        assert [s for s, _ in tb[tag]] == steps, tag
        assert [v for _, v in tb[tag]] == pytest.approx([curves[tag][k] for k in rows], rel=1e-5), (
            tag
        )
    hp = tb_hparams(run)
    assert hp["env"] == "dynamic5x16" and hp["agent"] == "hybrid"
    assert hp["episodes"] == n and hp["num_envs"] == cfg.num_envs and hp["seed"] == 0
    assert hp["alpha"] == pytest.approx(0.1) and hp["eps_start"] == pytest.approx(eps_start)
    assert hp["reward"] == "shaped" and hp["features"] == ",".join(cfg.agent.features)
    assert tb["hparam/success_rate"][-1][1] == pytest.approx(ev["success_rate"])

    # q_table.pt: the table, the encoder description and the config
    ckpt = load_checkpoint(run)
    world = World([load_scenario("dynamic5x16", movers=OmegaConf.to_container(cfg.env.movers))], 1)
    encoder = StateEncoder(list(cfg.agent.features), world.feature_radices())
    assert ckpt["encoder"] == encoder.describe()
    assert ckpt["config"] == OmegaConf.to_container(cfg, resolve=True)
    assert tuple(ckpt["q_table"].shape) == (encoder.num_states, 5)
    assert ckpt["episodes_done"] == n and ckpt["env_steps"] == ev["env_steps"]
    assert torch.isfinite(ckpt["q_table"]).all() and ckpt["q_table"].any()

    # route.json: env 0's greedy episode, tick by tick, from the start
    route = read_json(run / "route.json")
    assert tuple(route[0]["cell"]) == (2, 0)
    assert "end" in route[-1]


# ------------------------------------------------------------------------------------------------
# determinism


def test_same_seed_same_results_different_seed_differs(tmp_path, dynamic_run):
    first, _, _ = dynamic_run
    again = tmp_path / "again"
    train(cfg_of(*SMALL_DYNAMIC), again)
    assert without(read_json(again / "eval.json"), "train_seconds") == without(
        read_json(first / "eval.json"), "train_seconds"
    )
    assert torch.equal(load_checkpoint(again)["q_table"], load_checkpoint(first)["q_table"])
    assert csv_rows(again / "episodes.csv") == csv_rows(first / "episodes.csv")

    other = tmp_path / "other"
    train(cfg_of(*SMALL_DYNAMIC, "seed=1"), other)
    assert not torch.equal(load_checkpoint(other)["q_table"], load_checkpoint(first)["q_table"])
    assert csv_rows(other / "episodes.csv") != csv_rows(first / "episodes.csv")
    assert read_json(other / "eval.json")["seed"] == 1


# ------------------------------------------------------------------------------------------------
# python -m hybridq.evaluate


def test_evaluate_cli_reproduces_eval_json_and_refuses_folder_without_checkpoint(
    tmp_path, dynamic_run
):
    run = copy_run(dynamic_run[0], tmp_path / "run")
    before = read_json(run / "eval.json")
    empty = tmp_path / "empty"
    empty.mkdir()
    ok, bad = run_clis(
        ["-m", "hybridq.evaluate", str(run)], ["-m", "hybridq.evaluate", str(empty)], cwd=tmp_path
    )
    assert ok.returncode == 0, ok.stderr
    assert "success" in ok.stdout and str(run / "eval.json") in ok.stdout
    after = read_json(run / "eval.json")
    for key in (
        "success_rate",
        "collision_rate",
        "timeout_rate",
        "mean_steps",
        "optimal_steps",
        "optimality_ratio",
        "steps_per_episode",
        "train_seconds",
        "env_steps",
        "episodes",
    ):
        assert after[key] == before[key], key

    assert bad.returncode != 0
    lines = bad.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error:"), bad.stderr
    assert "q_table.pt" in lines[0]
    assert not (empty / "eval.json").exists()


def test_evaluate_cli_keeps_every_training_field_of_eval_json(tmp_path, dynamic_run):
    run = copy_run(dynamic_run[0], tmp_path / "run")
    before = read_json(run / "eval.json")
    assert evaluate_main([str(run)]) == 0
    after = read_json(run / "eval.json")
    missing = sorted(set(before) - set(after))
    assert missing == [], f"re-evaluation dropped {missing}"


def test_evaluate_main_corrupt_checkpoint(tmp_path, capsys):
    (tmp_path / "q_table.pt").write_bytes(b"not a checkpoint")
    assert evaluate_main([str(tmp_path)]) != 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error:") and "corrupt" in err[0]


# ------------------------------------------------------------------------------------------------
# python -m hybridq.train


def test_train_cli_runs_and_prints_summary_wrong_key_fails_before_training(tmp_path):
    run, bad_run = tmp_path / "run", tmp_path / "bad"
    ok, bad = run_clis(
        [
            "-m",
            "hybridq.train",
            "env=static8",
            "agent=hybrid",
            "agent.episodes=300",
            "eval_episodes=10",
            f"hydra.run.dir={run}",
            "progress_bar=false",
        ],
        ["-m", "hybridq.train", "env=static8", "agent.alpah=1", f"hydra.run.dir={bad_run}"],
        cwd=tmp_path,
    )
    assert ok.returncode == 0, ok.stderr
    out = ok.stdout
    assert "trained hybrid on static8: 300 episodes" in out
    assert "greedy eval over 10 episodes: success 100.0%" in out
    assert "mean steps 18.0 vs optimal 18.0 (ratio 1.000)" in out
    assert f"records in {run}" in out
    for name in ("q_table.pt", "episodes.csv", "curves.csv", "eval.json", "tb"):
        assert (run / name).exists(), name
    assert read_json(run / "eval.json")["episodes"] == 300

    assert bad.returncode != 0
    assert "alpah" in bad.stderr
    assert "trained" not in bad.stdout
    for name in ("q_table.pt", "episodes.csv", "curves.csv", "eval.json", "tb"):
        assert not (bad_run / name).exists(), name
    assert not (tmp_path / "outputs").exists()  # hydra.run.dir was honoured


# ------------------------------------------------------------------------------------------------
# every env x agent pair of SPEC 9

PAIRS = [
    ("corridor20", "regions"),
    ("static8", "q"),
    ("static8", "hybrid"),
    ("static35", "q"),
    ("static35", "hybrid"),
    ("dynamic5x16", "q"),
    ("dynamic5x16", "hybrid"),
    ("dynamic35", "q"),
    ("dynamic35", "hybrid"),
]


@pytest.mark.parametrize(("env", "agent"), PAIRS, ids=[f"{e}-{a}" for e, a in PAIRS])
def test_every_spec9_pair_trains(tmp_path, env, agent):
    # env.max_steps caps the greedy evaluation of untrained tables (4*H*W = 4900 on 35x35)
    cfg = cfg_of(
        f"env={env}",
        f"agent={agent}",
        "agent.episodes=200",
        "num_envs=64",
        "eval_episodes=8",
        "env.max_steps=300",
    )
    run = tmp_path / "run"
    result = train(cfg, run)
    assert result["episodes"] == 200 and result["agent"] == agent and result["env"] == env
    assert len(read_episodes(run / "episodes.csv")["episode"]) == 200
    assert result["optimal_steps_all"] is not None and result["optimal_steps_all"] > 0
    ckpt = load_checkpoint(run)
    assert torch.isfinite(ckpt["q_table"]).all()
    if agent != "hybrid" or env.startswith("dynamic"):
        assert ckpt["q_table"].any()  # these learn from the first episodes
    del ckpt
    (run / "q_table.pt").unlink()  # corridor20's table is ~300 MB on disk


# ------------------------------------------------------------------------------------------------
# resume

RESUME = (
    "env=dynamic5x16",
    "agent=q",
    "agent.episodes=600",
    "num_envs=32",
    "log_every=100",
    "checkpoint_every=200",
    "checkpoint_min_seconds=0",
    "eval_episodes=8",
)


@pytest.mark.parametrize(
    "world",
    [
        ("env=dynamic5x16", "agent=q"),
        ("env=dynamic35_walkers", "agent=hybrid"),
        # the kept table and the settled stop (after episode 500) continue from the checkpoint
        (
            "env=crowd_maze4",
            "agent=hybrid",
            "eval_every=100",
            "periodic_eval_episodes=16",
            "settle_evals=2",
        ),
    ],  # fmt: skip
)
def test_resume_from_mid_run_checkpoint_ends_identical(tmp_path, monkeypatch, world):
    """A run killed after its first checkpoint and resumed ends as if never interrupted: with
    random walkers too (their draws continue from the checkpoint's keys), and with the table
    the periodic evaluations keep."""
    config = (*world, *RESUME[2:])
    full = tmp_path / "full"
    first: list[Path] = []
    real_save = checkpoints_module.save_checkpoint

    def save_and_keep_first(path, payload):
        real_save(path, payload)
        if not first:
            keep = tmp_path / "first_checkpoint.pt"
            shutil.copy(path, keep)
            first.append(keep)

    monkeypatch.setattr(checkpoints_module, "save_checkpoint", save_and_keep_first)
    train(cfg_of(*config), full)
    monkeypatch.undo()
    ckpt0 = load_checkpoint(first[0])
    assert 200 <= ckpt0["episodes_done"] < 600

    # The crashed run's folder: records written past the checkpoint, the checkpoint itself.
    crashed = copy_run(full, tmp_path / "crashed")
    shutil.copy(first[0], crashed / "q_table.pt")
    (crashed / "eval.json").unlink()
    train(cfg_of(*config, f"resume={crashed}"), crashed)

    a, b = load_checkpoint(full), load_checkpoint(crashed)
    assert torch.equal(a["q_table"], b["q_table"])
    settles = "settle_evals=2" in world
    assert a["env_steps"] == b["env_steps"] and a["episodes_done"] == b["episodes_done"]
    assert (a["episodes_done"] < 600) if settles else (a["episodes_done"] == 600)
    assert a["stopped"] == b["stopped"] and bool(a["stopped"]) == settles
    assert without(read_json(full / "eval.json"), "train_seconds") == without(
        read_json(crashed / "eval.json"), "train_seconds"
    )
    assert csv_rows(full / "episodes.csv") == csv_rows(crashed / "episodes.csv")
    ca, cb = read_curves(full / "curves.csv"), read_curves(crashed / "curves.csv")
    assert without(ca, "perf/env_steps_per_s") == without(cb, "perf/env_steps_per_s")
    # TensorBoard: the steps past the checkpoint were purged, not duplicated
    ta, tb = tb_scalars(full), tb_scalars(crashed)
    for tag in SCALARS:
        assert [s for s, _ in tb[tag]] == [s for s, _ in ta[tag]], tag
        if tag != "perf/env_steps_per_s":
            assert [v for _, v in tb[tag]] == [v for _, v in ta[tag]], tag


@pytest.mark.parametrize("backend", ["fused", "torch"])
def test_write_log_gives_the_records_of_a_whole_table_compare(tmp_path, monkeypatch, backend):
    """A table above `SMALL_TABLE` entries keeps a log of its written entries (the kernel's or
    the torch tick's, with their values before) for the Q-change curve and the checkpoints; a
    small one is compared whole. Both give the same records bit for bit, also across a resume
    from a mid-run checkpoint of the logged run."""
    from hybridq.learning import loop as loop_module

    config = (*RESUME, f"backend={backend}")
    whole = tmp_path / "whole"
    monkeypatch.setattr(loop_module, "SMALL_TABLE", 1 << 62)  # no table keeps the log
    train(cfg_of(*config), whole)
    monkeypatch.setattr(loop_module, "SMALL_TABLE", 0)  # every table keeps the log
    first: list[Path] = []
    real_save = checkpoints_module.save_checkpoint

    def save_and_keep_first(path, payload):
        real_save(path, payload)
        if not first:
            first.append(tmp_path / "first.pt")
            shutil.copy(path, first[0])

    monkeypatch.setattr(checkpoints_module, "save_checkpoint", save_and_keep_first)
    logged = tmp_path / "logged"
    train(cfg_of(*config), logged)
    assert set(load_checkpoint(first[0])) >= {"q_before_entries"}  # the log's form
    assert "q_before_entries" in load_checkpoint(whole)  # where its whole copy differs
    resumed = copy_run(logged, tmp_path / "resumed")
    shutil.copy(first[0], resumed / "q_table.pt")
    train(cfg_of(*config, f"resume={resumed}"), resumed)
    want = without(read_curves(whole / "curves.csv"), "perf/env_steps_per_s")
    assert len(want["train/q_delta"]) == 6 and min(want["train/q_delta"]) > 0
    for run in (logged, resumed):
        assert without(read_curves(run / "curves.csv"), "perf/env_steps_per_s") == want, run
        assert torch.equal(load_checkpoint(run)["q_table"], load_checkpoint(whole)["q_table"])


def test_resume_finished_run_changes_nothing(tmp_path, dynamic_run):
    src = dynamic_run[0]
    run = copy_run(src, tmp_path / "run")
    train(cfg_of(*SMALL_DYNAMIC, f"resume={run}"), run)
    assert torch.equal(load_checkpoint(run)["q_table"], load_checkpoint(src)["q_table"])
    assert csv_rows(run / "episodes.csv") == csv_rows(src / "episodes.csv")
    assert read_curves(run / "curves.csv") == read_curves(src / "curves.csv")
    assert without(read_json(run / "eval.json"), "train_seconds") == without(
        read_json(src / "eval.json"), "train_seconds"
    )


def test_resume_with_other_episodes_is_refused(tmp_path, dynamic_run):
    """Raising `agent.episodes` on resume cannot continue the run exactly (epsilon decays over
    `agent.episodes`), so the trainer refuses it (RUN_IDENTITY) and leaves the records alone."""
    run = copy_run(dynamic_run[0], tmp_path / "run")
    before = {p.name: p.read_bytes() for p in run.iterdir() if p.is_file()}
    with pytest.raises(CheckpointError, match="agent.episodes"):
        train(cfg_of(*SMALL_DYNAMIC, "agent.episodes=600", f"resume={run}"), run)
    assert {p.name: p.read_bytes() for p in run.iterdir() if p.is_file()} == before


def test_resume_refuses_another_map_or_encoder(tmp_path, dynamic_run):
    run = copy_run(dynamic_run[0], tmp_path / "run")
    before = {p.name: p.read_bytes() for p in run.iterdir() if p.is_file()}
    # hybrid features are position-free: the encoder fits, the map does not
    with pytest.raises(CheckpointError, match="another map"):
        train(cfg_of(*SMALL_DYNAMIC, "env=static8", f"resume={run}"), run)
    with pytest.raises(CheckpointError, match="another state encoder"):
        train(cfg_of(*SMALL_DYNAMIC, "agent.features=[heading,sensors]", f"resume={run}"), run)
    after = {p.name: p.read_bytes() for p in run.iterdir() if p.is_file()}
    assert after == before  # a refused resume leaves the run's records alone


def test_resume_without_checkpoint_is_a_checkpoint_error(tmp_path):
    with pytest.raises(CheckpointError, match="no checkpoint"):
        train(cfg_of("env=static8", "agent=q", f"resume={tmp_path}"), tmp_path)


def _counted_saves(monkeypatch) -> list[int]:
    """The episodes done at each checkpoint the run writes (filled as it runs)."""
    saved: list[int] = []
    real_save = checkpoints_module.Checkpointer.save

    def counting_save(self, records):
        saved.append(self.progress.episodes)
        real_save(self, records)

    monkeypatch.setattr(checkpoints_module.Checkpointer, "save", counting_save)
    return saved


def test_a_checkpoint_per_checkpoint_every_and_one_at_the_end(tmp_path, monkeypatch):
    """600 episodes, checkpoint_every 200: checkpoints at 200 and 400 and the final one at 600,
    not a periodic one at 600 as well (the same state, written twice)."""
    saved = _counted_saves(monkeypatch)
    train(cfg_of(*RESUME), tmp_path)
    assert len(saved) == 3 and 200 <= saved[0] < 400 <= saved[1] < 600 == saved[2], saved
    assert load_checkpoint(tmp_path)["episodes_done"] == 600


def test_periodic_checkpoints_keep_checkpoint_min_seconds_apart(tmp_path, monkeypatch):
    """With more training time between checkpoints asked than the run takes, only the final
    checkpoint is written (and it is whole: the run resumes and evaluates from it)."""
    saved = _counted_saves(monkeypatch)
    train(cfg_of(*RESUME, "checkpoint_min_seconds=3600"), tmp_path)
    assert saved == [600]
    assert load_checkpoint(tmp_path)["episodes_done"] == 600


def test_checkpoint_spacing_counts_training_time_since_the_last_checkpoint():
    spacing = checkpoints_module.CheckpointSpacing(1.0, seconds=5.0)  # a resumed run's clock
    assert not spacing.due(5.9)  # under a second of this run's training
    assert spacing.due(6.0)  # exactly the gap: due, and the clock restarts from there
    assert not spacing.due(6.5)
    assert not spacing.due(6.99)
    assert spacing.due(7.5)
    every = checkpoints_module.CheckpointSpacing(0.0, seconds=0.0)  # 0: every one is due
    assert all(every.due(t) for t in (0.0, 0.0, 1e-9, 2.0))


def test_window_sums_add_tick_by_tick_as_python_does():
    """`TrainProgress.add` over an `EpisodeBuffer`: the window's return sum is each tick's sum
    (Python's `sum` in env order) added to it in turn, bit for bit, whatever ticks a call
    takes; steps, outcome counts and the envs that ended once as counted directly."""
    import numpy as np

    from hybridq.learning.loop import Finished
    from hybridq.records.train_records import EpisodeBuffer, TrainProgress
    from hybridq.world.outcomes import COLLISION, SUCCESS

    rng = np.random.default_rng(3)
    envs_n = 16
    progress = TrainProgress(10**9, envs_n, table_writes=None)
    buffer = EpisodeBuffer(4096)
    want = {"return": 0.0, "steps": 0, "n": 0, "success": 0, "collision": 0}
    ended = set()
    for tick in range(300):
        pool = envs_n if tick > 20 else 4  # the first ticks: a few envs end again and again
        k = int(rng.integers(1, min(6, pool + 1)))
        envs = np.sort(rng.choice(pool, k, replace=False))
        returns = (rng.normal(0, 1e3, k) * 10.0 ** rng.integers(-8, 8, k)).astype(np.float32)
        f = Finished(
            returns.astype(np.float64), rng.integers(1, 500, k), rng.integers(1, 4, k), envs
        )
        buffer.add(f, progress.count(len(f.returns)))
        want["return"] += sum(f.returns.tolist())
        want["steps"] += int(f.steps.sum())
        want["n"] += k
        want["success"] += int((f.outcomes == SUCCESS).sum())
        want["collision"] += int((f.outcomes == COLLISION).sum())
        ended.update(envs.tolist())
        if rng.random() < 0.2:
            progress.add(buffer)
            assert progress.window == want, tick
            assert progress.ended_once.tolist() == [e in ended for e in range(envs_n)]
            assert progress.all_ended_once == (len(ended) == envs_n)
    progress.add(buffer)
    assert progress.window == want and progress.all_ended_once
    assert torch.equal(progress.ended_once, torch.ones(envs_n, dtype=torch.bool))


@pytest.mark.parametrize("nonzero", [3, 150])
def test_checkpoint_round_trip_through_torch_load(tmp_path, nonzero):
    """A checkpoint is a plain dict that `torch.load(weights_only=True)` reads: the format
    number, the payload as given (a mostly-zero table as its entries, else dense), and
    `load_checkpoint` gives the table back whole."""
    from hybridq.learning.qlog import pack_table
    from hybridq.records.run_files import CHECKPOINT_FORMAT, save_checkpoint

    table = torch.zeros(50, 4)
    table.view(-1)[torch.randperm(200, generator=torch.Generator().manual_seed(0))[:nonzero]] = 1.5
    payload = {
        "q_table": pack_table(table), "encoder": {"features": ["cell"], "radices": [50]},
        "config": {"seed": 3, "env": {"name": "static8"}}, "fingerprint": "ab" * 8,
        "episodes_done": 7, "world_state": {"cell": torch.arange(4)},
    }  # fmt: skip
    path = tmp_path / "q_table.pt"
    save_checkpoint(path, payload)
    raw = torch.load(path, weights_only=True)
    assert CHECKPOINT_FORMAT == 6 and raw["format"] == 6
    assert isinstance(raw["q_table"], dict) == (nonzero == 3)  # sparse only where smaller
    assert raw["config"] == payload["config"] and raw["encoder"] == payload["encoder"]
    assert torch.equal(raw["world_state"]["cell"], torch.arange(4))
    loaded = load_checkpoint(path)
    assert torch.equal(loaded["q_table"], table) and loaded["episodes_done"] == 7
