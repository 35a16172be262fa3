"""Reliability: bad input, crashes, resumes, non-finite Q-values, fuzzing, soak.

1. Bad input gives one `error:` line and a non-zero exit, never a traceback or a half-written run
   folder: map files, env configs, config overrides, table size, checkpoints (in-process for
   most cases, a handful of real CLI subprocesses run concurrently).
2. Crash safety: a run killed with SIGKILL keeps a loadable checkpoint and `resume=RUN_DIR` ends
   exactly as the uninterrupted run (Q-table, eval.json minus timing, episodes.csv, curves.csv);
   SIGINT writes a checkpoint, flushes TensorBoard and exits 130.
3. A non-finite Q-value stops training with the state, action, tick and episode.
4. Hypothesis: random map text loads or raises MapError; random small worlds keep their
   invariants.
5. The soak (`hybridq.soak.main`) runs, reports, and fails on a memory leak.
"""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import hybridq.learning.rewards as rewards_module
from hybridq import evaluate as evaluate_module
from hybridq import plan as plan_module
from hybridq import soak as soak_module
from hybridq.config.schema import ConfigError, compose_config
from hybridq.learning.loop import NonFiniteQ, TrainLoop
from hybridq.learning.qtable import TableTooLarge
from hybridq.learning.rewards import reward_table
from hybridq.maps.scenario import (
    MAX_MAP_BYTES,
    MapError,
    load_scenario,
    make_scenario,
    parse_movingai_map,
)
from hybridq.planning.astar import GoalUnreachable
from hybridq.records.run_files import atomic_write_bytes, load_checkpoint, save_checkpoint
from hybridq.records.run_folder import CHECKPOINT, CheckpointError
from hybridq.train import Interrupted, train
from hybridq.world.batched import World
from hybridq.world.env_configs import scenario_from_env_config
from hybridq.world.frame import PAD
from hybridq.world.outcomes import OUTCOME_NAMES

REPO = Path(__file__).resolve().parents[1]
RECORDS = ("episodes.csv", "curves.csv", "tb", CHECKPOINT, "eval.json", "route.json")

# The run the crash tests kill and resume: movers (so the world RNG matters), a small state
# (small checkpoints), 16 envs, checkpoints every 100 of CRASH_EPISODES episodes.
CRASH_EPISODES = 12000  # the fused tick trains 1500 in well under a second: too fast to interrupt
CRASH_RUN = (
    "env=dynamic5x16",
    "agent=hybrid",
    "agent.features=[heading,sensors,goal_direction,progress]",
    f"agent.episodes={CRASH_EPISODES}",
    "num_envs=16",
    "num_threads=1",
    "checkpoint_every=100",
    "checkpoint_min_seconds=0",
    "log_every=50",
    "eval_episodes=16",
    "settle_evals=0",  # all CRASH_EPISODES (the run would settle sooner)
    "progress_bar=false",
)
FAST = ("num_envs=8", "num_threads=1", "eval_episodes=4", "progress_bar=false")


def cfg_of(*overrides: str):
    return compose_config(list(overrides))


def write(folder: Path, name: str, data: str | bytes) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / name
    if isinstance(data, bytes):
        path.write_bytes(data)
    else:
        path.write_text(data)
    return path


def one_error_line(text: str) -> str:
    """The single `error:` line of a CLI's stderr (fails on anything else, e.g. a traceback)."""
    lines = [ln for ln in text.strip().splitlines() if ln.strip()]
    assert len(lines) == 1, text
    assert lines[0].startswith("error: "), text
    assert "Traceback" not in text
    return lines[0]


def no_records(run_dir: Path) -> bool:
    return not any((run_dir / name).exists() for name in RECORDS)


def python(*args: str, cwd: Path) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    env.pop("HYDRA_FULL_ERROR", None)
    return subprocess.Popen(
        [sys.executable, *args],
        cwd=cwd,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def read_json(path: Path) -> dict:
    return json.loads(Path(path).read_text())


def without(d: dict, *keys: str) -> dict:
    return {k: v for k, v in d.items() if k not in keys}


def curves_without_timing(path: Path) -> list[dict]:
    with Path(path).open(newline="") as f:
        return [without(r, "perf/env_steps_per_s") for r in csv.DictReader(f)]


def assert_same_as_uninterrupted(run: Path, ref: Path) -> None:
    a, b = load_checkpoint(ref), load_checkpoint(run)
    assert torch.equal(a["q_table"], b["q_table"])
    assert a["episodes_done"] == b["episodes_done"] and a["env_steps"] == b["env_steps"]
    assert without(read_json(run / "eval.json"), "train_seconds") == without(
        read_json(ref / "eval.json"), "train_seconds"
    )
    assert (run / "episodes.csv").read_text() == (ref / "episodes.csv").read_text()
    assert curves_without_timing(run / "curves.csv") == curves_without_timing(ref / "curves.csv")


@pytest.fixture(scope="module")
def reference_run(tmp_path_factory) -> Path:
    """CRASH_RUN trained uninterrupted, in-process."""
    run = tmp_path_factory.mktemp("reference")
    train(cfg_of(*CRASH_RUN), run)
    return run


@pytest.fixture(scope="module")
def small_run(tmp_path_factory) -> Path:
    """A finished tiny run to corrupt, tamper with and evaluate."""
    run = tmp_path_factory.mktemp("small")
    train(cfg_of("env=static8", "agent=hybrid", "agent.episodes=50", *FAST), run)
    return run


def copy_run(src: Path, dst: Path) -> Path:
    import shutil

    shutil.copytree(src, dst)
    return dst


def snapshot(run: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(run.iterdir()) if p.is_file()}


# ------------------------------------------------------------------------------------------------
# 1. Bad input: map files

GOOD = "S...\n.##.\n...G\n"

BAD_MAPS = {
    "ragged": ("S...\n.#\n...G\n", r"ragged row: 2 characters, expected 4"),
    "unknown-char": ("S..x\n....\n...G\n", r"unknown character 'x' at column 3"),
    "no-start": ("....\n....\n...G\n", r"no start cell \('S'\)"),
    "two-starts": ("S..S\n....\n...G\n", r"2 start cells \('S'\)"),
    "no-goal": ("S...\n....\n....\n", r"no goal cell \('G'\)"),
    "two-goals": ("S..G\n....\n...G\n", r"2 goal cells \('G'\)"),
    "empty": ("", r"map file is empty"),
    "blank-only": ("\n\n  \n", r"no grid rows"),
    "comments-only": ("; a map\n; nothing else\n", r"no grid rows"),
    "blank-line-inside": ("S...\n\n...G\n", r"blank line inside the grid"),
    "binary": (b"S..\x00\x01\x02\n..G\n", r"binary data"),
    "not-utf8": (b"S..\xff\xfe\n...G\n", r"not a UTF-8 text map"),
    "huge": (b"." * (MAX_MAP_BYTES + 1), r"over the \d+-byte limit"),
    "movingai-no-map-line": ("type octile\nheight 2\nwidth 2\n", r"no 'map' line"),
    "movingai-bad-header": ("type octile\nheight 2\nwidth 2\n..\n", r"bad Moving AI header"),
    "movingai-short": ("type octile\nheight 3\nwidth 2\nmap\n..\n..\n", r"has 2 rows"),
}


@pytest.mark.parametrize("case", sorted(BAD_MAPS))
def test_malformed_map_file_is_a_one_line_map_error(tmp_path, case):
    data, message = BAD_MAPS[case]
    path = write(tmp_path, f"{case}.map", data)
    env = {"name": case, "map": str(path)}
    with pytest.raises(MapError, match=message) as err:
        scenario_from_env_config(env)
    assert str(path) in str(err.value) and "\n" not in str(err.value)


def test_missing_map_and_folder_as_map(tmp_path):
    with pytest.raises(MapError, match="map file not found"):
        load_scenario(tmp_path / "nope.map")
    with pytest.raises(MapError, match="no such map file or shipped map"):
        load_scenario("no_such_shipped_map")
    (tmp_path / "dir.map").mkdir()
    with pytest.raises(MapError, match="not a regular file"):
        load_scenario(tmp_path / "dir.map")


BAD_ENVS = {
    "start-on-obstacle": ({"start": [1, 1]}, r"start \(1, 1\) is on an obstacle"),
    "goal-on-obstacle": ({"goal": [1, 2]}, r"goal \(1, 2\) is on an obstacle"),
    "start-outside": ({"start": [7, 0]}, r"start \(7, 0\) is outside the 3x4 grid"),
    "start-is-goal": ({"start": [2, 3]}, r"start and goal are the same cell"),
    "mover-on-obstacle": ({"movers": [{"cell": [1, 1]}]}, r"mover 0: cell \(1, 1\) is on a static"),
    "mover-outside": ({"movers": [{"cell": [0, 9]}]}, r"mover 0: cell \(0, 9\) is outside"),
    "mover-never-moves": (
        {"movers": [{"cell": [1, 0], "axis": "h"}]},
        r"mover 0: at \(1, 0\) it can never move",
    ),
    "mover-patrol-through-wall": (
        {"movers": [{"cell": [1, 0], "axis": "h", "patrol": [0, 2]}]},
        r"patrol crosses a wall or obstacle at \(1, 1\)",
    ),
    "mover-covers-start": ({"movers": [{"cell": [0, 2], "axis": "h"}]}, r"covers the start"),
    "mover-bad-axis": ({"movers": [{"cell": [0, 2], "axis": "d"}]}, r"axis must be 'h' or 'v'"),
    "start-not-a-pair": ({"start": "north"}, r"env.start: must be \[row, col\]"),
}


@pytest.mark.parametrize("case", sorted(BAD_ENVS))
def test_bad_start_goal_or_mover_is_a_map_error(tmp_path, case):
    extra, message = BAD_ENVS[case]
    env = {"name": case, "map": str(write(tmp_path, "m.map", GOOD)), **extra}
    with pytest.raises(MapError, match=message) as err:
        scenario_from_env_config(env)
    assert "\n" not in str(err.value)


# ------------------------------------------------------------------------------------------------
# 1. Bad input: train() fails before writing any record


def test_unreachable_goal_fails_before_records(tmp_path):
    path = write(tmp_path, "walled.map", "S.#..\n..#.G\n..#..\n")
    run = tmp_path / "run"
    with pytest.raises(GoalUnreachable, match=r"env walled .*unreachable") as err:
        train(cfg_of("env=static8", f"env.map={path}", "env.name=walled", *FAST), run)
    assert "\n" not in str(err.value)
    assert not run.exists()


def test_malformed_map_through_train_fails_before_records(tmp_path):
    path = write(tmp_path, "ragged.map", BAD_MAPS["ragged"][0])
    run = tmp_path / "run"
    with pytest.raises(MapError, match="ragged row"):
        train(cfg_of("env=static8", f"env.map={path}", *FAST), run)
    assert not run.exists()


def test_table_too_large_is_refused_before_allocating(tmp_path):
    every = "[position,heading,sensors,prev_sensors,goal_direction,progress,path_heading]"
    run = tmp_path / "run"
    with pytest.raises(TableTooLarge, match=r"2569011200 states x 5 actions needs [\d.]+ GiB"):
        train(cfg_of("env=static35", f"agent.features={every}", *FAST), run)
    assert not run.exists()


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        (("+agent.alpah=0.5",), r"agent.alpah: unknown key; AgentConfig has: name"),
        (("agent.alpha=0",), r"agent.alpha: 0.0 is not allowed; must be in \(0.0, 1.0\]"),
        (("agent=regions", "env=corridor20", "agent.actions=relative5"), r"needs absolute6"),
        (("eval_episodes=0",), r"eval_episodes: 0 is not allowed; must be in \[1, 2\*\*62\]"),
        (("checkpoint_min_seconds=-1",), r"checkpoint_min_seconds: -1.0 is not allowed"),
        (("checkpoint_min_seconds=nan",), r"checkpoint_min_seconds: nan is not allowed"),
    ],
    # (enumerated values such as agent.reward=foo fail earlier, at compose: tests/test_config.py)
    ids=["added-key", "range", "regions-actions", "eval-episodes", "gap", "gap-nan"],
)
def test_bad_config_value_fails_before_records(tmp_path, overrides, message):
    run = tmp_path / "run"
    with pytest.raises(ConfigError, match=message) as err:
        train(cfg_of("env=static8", *FAST, *overrides), run)
    assert "\n" not in str(err.value)
    assert not run.exists()


# ------------------------------------------------------------------------------------------------
# 1. Bad input: checkpoints (resume and evaluate)


def _truncated(src: Path, dst: Path) -> None:
    data = (src / CHECKPOINT).read_bytes()
    (dst / CHECKPOINT).write_bytes(data[: len(data) // 2])


def _garbage(src: Path, dst: Path) -> None:
    (dst / CHECKPOINT).write_bytes(os.urandom(4096))


def _not_a_dict(src: Path, dst: Path) -> None:
    torch.save(torch.zeros(3), dst / CHECKPOINT)


def _lacks_keys(src: Path, dst: Path) -> None:
    ckpt = load_checkpoint(src)
    del ckpt["fingerprint"]
    torch.save(ckpt, dst / CHECKPOINT)


def _other_map(src: Path, dst: Path) -> None:
    ckpt = load_checkpoint(src)
    ckpt["fingerprint"] = "0" * 16
    save_checkpoint(dst / CHECKPOINT, without(ckpt, "format"))


def _other_encoder(src: Path, dst: Path) -> None:
    ckpt = load_checkpoint(src)
    ckpt["encoder"] = {
        **ckpt["encoder"],
        "features": ["sensors", "heading", *ckpt["encoder"]["features"][2:]],
    }
    save_checkpoint(dst / CHECKPOINT, without(ckpt, "format"))


def _old_format(number: int):
    def spoil(src: Path, dst: Path) -> None:
        content = torch.load(src / CHECKPOINT, weights_only=True)
        torch.save({**content, "format": number}, dst / CHECKPOINT)

    return spoil


def _foreign_format(src: Path, dst: Path) -> None:
    torch.save({**torch.load(src / CHECKPOINT, weights_only=True), "format": 99}, dst / CHECKPOINT)


def _sparse_index(index: int):
    def spoil(src: Path, dst: Path) -> None:
        content = torch.load(src / CHECKPOINT, weights_only=True)
        q = load_checkpoint(src)["q_table"]
        content["q_table"] = {
            "shape": list(q.shape), "index": torch.tensor([0, index]),
            "values": torch.tensor([1.0, 2.0]),
        }  # fmt: skip
        torch.save(content, dst / CHECKPOINT)

    return spoil


def _no_checkpoint(src: Path, dst: Path) -> None:
    (dst / CHECKPOINT).unlink()


BAD_CHECKPOINTS = {
    "truncated": (_truncated, r"corrupt or truncated checkpoint"),
    "garbage": (_garbage, r"corrupt or truncated checkpoint"),
    "not-a-dict": (_not_a_dict, r"not a hybridq checkpoint"),
    "lacks-keys": (_lacks_keys, r"incomplete checkpoint \(lacks fingerprint\)"),
    "other-map": (_other_map, r"trained on another map"),
    "other-encoder": (_other_encoder, r"another state encoder"),
    "no-checkpoint": (_no_checkpoint, r"no checkpoint in this run folder"),
    "old-format": (_old_format(3), r"checkpoint format 3 \(written by an earlier hybridq\) is no"),
    # format 4 held torch's generator states
    "format-4": (_old_format(4), r"checkpoint format 4 \(written by an earlier hybridq\) is no"),
    "foreign-format": (_foreign_format, r"not a hybridq checkpoint \(format 99; this hybridq"),
    "negative-index": (_sparse_index(-1), r"checkpoint's q_table is damaged"),
    "huge-index": (_sparse_index(1 << 40), r"checkpoint's q_table is damaged"),
}


@pytest.mark.parametrize("case", sorted(BAD_CHECKPOINTS))
def test_bad_checkpoint_refused_by_resume_and_evaluate(tmp_path, small_run, capsys, case):
    spoil, message = BAD_CHECKPOINTS[case]
    run = copy_run(small_run, tmp_path / "run")
    spoil(small_run, run)
    before = snapshot(run)
    cfg = cfg_of("env=static8", "agent=hybrid", "agent.episodes=50", *FAST, f"resume={run}")
    with pytest.raises(CheckpointError, match=message) as err:
        train(cfg, run)
    assert "\n" not in str(err.value)
    assert snapshot(run) == before  # a refused resume touches nothing

    assert evaluate_module.main([str(run)]) == 2
    assert message.split("\\")[0] in one_error_line(capsys.readouterr().err)
    assert snapshot(run) == before


def test_resume_with_a_damaged_random_state_is_refused(tmp_path, small_run):
    run = copy_run(small_run, tmp_path / "run")
    ckpt = load_checkpoint(run)
    ckpt["agent_rng"] = {**ckpt["agent_rng"], "mt_pos": 999}
    save_checkpoint(run / CHECKPOINT, without(ckpt, "format"))
    before = snapshot(run)
    cfg = cfg_of("env=static8", "agent=hybrid", "agent.episodes=50", *FAST, f"resume={run}")
    with pytest.raises(CheckpointError, match=r"does not fit this run \(MT19937 position 999"):
        train(cfg, run)
    assert snapshot(run) == before


def test_resume_from_another_config_names_the_key(tmp_path, small_run):
    run = copy_run(small_run, tmp_path / "run")
    before = snapshot(run)
    cfg = cfg_of("env=static8", "agent=hybrid", "agent.episodes=50", *FAST, "seed=7")
    cfg.resume = str(run)
    with pytest.raises(CheckpointError, match=r"seed: 0 in the checkpoint, 7 here"):
        train(cfg, run)
    assert snapshot(run) == before


def test_resume_of_missing_folder(tmp_path):
    with pytest.raises(CheckpointError, match="no such run folder"):
        train(cfg_of("env=static8", *FAST, f"resume={tmp_path / 'nope'}"), tmp_path / "nope")
    assert not (tmp_path / "nope").exists()


def test_evaluate_good_run_and_bad_episodes(small_run, tmp_path, capsys):
    run = copy_run(small_run, tmp_path / "run")
    assert evaluate_module.main([str(run), "--episodes", "3"]) == 0
    assert read_json(run / "eval.json")["eval_episodes"] == 3
    with pytest.raises(SystemExit) as exit_:
        evaluate_module.main([str(run), "--episodes", "0"])
    assert exit_.value.code == 2


def test_plan_bad_and_unreachable_maps(tmp_path, capsys):
    ragged = write(tmp_path, "ragged.map", BAD_MAPS["ragged"][0])
    walled = write(tmp_path, "walled.map", "S.#..\n..#.G\n")
    for path, message in ((ragged, "ragged row"), (walled, "unreachable")):
        assert plan_module.main([str(path)]) == 2
        assert message in one_error_line(capsys.readouterr().err)


# ------------------------------------------------------------------------------------------------
# 1. Bad input: the real command lines (concurrently; mostly import time)


@pytest.mark.slow
def test_cli_bad_input_is_one_line_exit_2_and_nothing_half_written(tmp_path, small_run):
    ragged = write(tmp_path, "ragged.map", BAD_MAPS["ragged"][0])
    corrupt = copy_run(small_run, tmp_path / "corrupt")
    _truncated(small_run, corrupt)
    every = "[position,heading,sensors,prev_sensors,goal_direction,progress,path_heading]"
    train_cases = {
        "unknown-env": (["env=foo"], r"error: Could not find 'env/foo' \(available env options: "),
        "unknown-agent": (["agent=bar"], r"error: Could not find 'agent/bar' \(available agent"),
        "wrong-key": (["agent.alpah=0.1"], r"error: Could not override 'agent.alpah': Key 'alpah'"),
        "wrong-type": (["agent.alpha=abc"], r"error: Error merging override agent.alpha=abc: "),
        "bad-map": ([f"env.map={ragged}"], r"error: .*ragged.map:2: ragged row"),
        "too-large": (
            ["env=static35", f"agent.features={every}"],
            r"error: Q-table of 2569011200 states x 5 actions needs [\d.]+ GiB",
        ),
    }
    procs = {
        name: python("-m", "hybridq.train", *args, f"hydra.run.dir={tmp_path / name}", cwd=tmp_path)
        for name, (args, _) in train_cases.items()
    }
    procs["evaluate"] = python("-m", "hybridq.evaluate", str(corrupt), cwd=tmp_path)
    procs["plan"] = python("-m", "hybridq.plan", str(ragged), cwd=tmp_path)
    results = {name: p.communicate(timeout=300) + (p.returncode,) for name, p in procs.items()}

    import re

    for name, (_, pattern) in train_cases.items():
        out, err, code = results[name]
        assert code == 2, (name, err)
        assert re.match(pattern, one_error_line(err)), (name, err)
        assert no_records(tmp_path / name), name  # Hydra's own .hydra/ and train.log only
    for name, pattern in (("evaluate", "corrupt or truncated"), ("plan", "ragged row")):
        out, err, code = results[name]
        assert code == 2 and pattern in one_error_line(err), (name, err)
    assert not (tmp_path / "outputs").exists()


# ------------------------------------------------------------------------------------------------
# 2. Crash safety


def wait_for_checkpoint(proc: subprocess.Popen, run: Path, timeout: float = 120.0) -> None:
    deadline = time.monotonic() + timeout
    while not (run / CHECKPOINT).exists():
        if proc.poll() is not None:
            raise AssertionError(f"run ended before its first checkpoint: {proc.communicate()}")
        assert time.monotonic() < deadline, "no checkpoint in time"
        time.sleep(0.01)


@pytest.mark.slow
def test_sigkill_then_resume_ends_as_uninterrupted(tmp_path, reference_run):
    run = tmp_path / "run"
    proc = python("-m", "hybridq.train", *CRASH_RUN, f"hydra.run.dir={run}", cwd=tmp_path)
    wait_for_checkpoint(proc, run)
    time.sleep(0.2)  # somewhere between checkpoints, maybe inside one
    proc.send_signal(signal.SIGKILL)
    proc.communicate(timeout=60)
    assert proc.returncode == -signal.SIGKILL
    ckpt = load_checkpoint(run)  # the last checkpoint is whole
    assert 0 < ckpt["episodes_done"] < CRASH_EPISODES, "killed too late: raise agent.episodes"
    # periodic: on the tick that completes a multiple of checkpoint_every (16 envs: up to 16
    # episodes end per tick)
    assert ckpt["episodes_done"] % 100 < 16
    assert {"world_rng", "agent_rng", "world_state"} <= set(ckpt)
    assert not (run / "eval.json").exists()
    (run / f".{CHECKPOINT}.killed.tmp").write_bytes(b"half a checkpoint")  # as a killed write

    # `resume=RUN` alone: the run's own config comes from its checkpoint
    resume = python(
        "-m", "hybridq.train", f"resume={run}", f"hydra.run.dir={tmp_path / 'h'}", cwd=tmp_path
    )
    out, err = resume.communicate(timeout=300)
    assert resume.returncode == 0, err
    assert f"trained hybrid on dynamic5x16: {CRASH_EPISODES} episodes" in out
    assert not list(run.glob(".*.tmp"))
    assert_same_as_uninterrupted(run, reference_run)


@pytest.mark.slow
def test_sigint_checkpoints_flushes_and_exits_130(tmp_path, reference_run):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    run = tmp_path / "run"
    proc = python("-m", "hybridq.train", *CRASH_RUN, f"hydra.run.dir={run}", cwd=tmp_path)
    wait_for_checkpoint(proc, run)
    time.sleep(0.15)
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert f"resume with: python -m hybridq.train resume={run}" in err
    assert "Traceback" not in err
    ckpt = load_checkpoint(run)
    done = ckpt["episodes_done"]
    assert 0 < done < CRASH_EPISODES, "interrupted too late: raise agent.episodes"
    rows = (run / "episodes.csv").read_text().splitlines()
    assert len(rows) >= done + 1  # flushed up to the checkpoint
    with (run / "curves.csv").open(newline="") as f:
        logged = [int(r["episodes"]) for r in csv.DictReader(f)]
    assert logged and logged[-1] <= done < logged[-1] + 50 + 16  # flushed up to the checkpoint
    acc = EventAccumulator(str(run / "tb"))
    acc.Reload()
    tb_logged = [int(e.value) for e in acc.Scalars("train/episodes")]  # its x axis: env steps
    assert tb_logged and tb_logged == logged[len(logged) - len(tb_logged) :]  # TensorBoard too

    # the checkpoint is at a tick boundary, usually mid-episode: resuming is still exact
    train(cfg_of(*CRASH_RUN, f"resume={run}"), run)
    assert_same_as_uninterrupted(run, reference_run)


def _signal_on_tick(monkeypatch, tick: int, *signals: int) -> None:
    """Make the training tick number `tick` send `signals` to this very process."""
    real = TrainLoop.tick_into

    def tick_and_signal(self, epsilon, sink):
        out = real(self, epsilon, sink)
        if self.ticks == tick:
            for sig in signals:
                os.kill(os.getpid(), sig)
        return out

    monkeypatch.setattr(TrainLoop, "tick_into", tick_and_signal)


def test_sigterm_stops_at_the_tick_boundary_and_resumes_exactly(
    tmp_path, monkeypatch, reference_run
):
    run = tmp_path / "run"
    _signal_on_tick(monkeypatch, 150, signal.SIGTERM)
    with pytest.raises(Interrupted) as stop:
        train(cfg_of(*CRASH_RUN), run)
    assert stop.value.signum == signal.SIGTERM
    assert signal.getsignal(signal.SIGTERM) == signal.SIG_DFL  # handlers restored
    ckpt = load_checkpoint(run)
    assert ckpt["ticks"] == 150  # the tick that got the signal completed, the next did not
    assert not (run / "eval.json").exists()
    stored = torch.load(run / CHECKPOINT, weights_only=True)  # a plain dict of torch.save
    assert stored["format"] == 6 and stored["config"] == ckpt["config"]
    assert torch.equal(stored["world_state"]["cell"], ckpt["world_state"]["cell"])
    monkeypatch.undo()
    train(cfg_of(*CRASH_RUN, f"resume={run}"), run)
    assert_same_as_uninterrupted(run, reference_run)


def test_second_ctrl_c_stops_at_once_and_keeps_the_periodic_checkpoint(tmp_path, monkeypatch):
    run = tmp_path / "run"
    _signal_on_tick(monkeypatch, 400, signal.SIGINT, signal.SIGINT)
    with pytest.raises(KeyboardInterrupt) as stop:
        train(cfg_of(*CRASH_RUN), run)
    assert not isinstance(stop.value, Interrupted)  # mid-tick: no checkpoint of that state
    ckpt = load_checkpoint(run)
    assert ckpt["ticks"] < 400 and ckpt["episodes_done"] % 100 < 16  # the last periodic one
    assert signal.getsignal(signal.SIGINT) == signal.default_int_handler


def test_fresh_run_in_a_used_folder_replaces_its_records(tmp_path, small_run):
    """No folder mixes two runs: episodes.csv is not appended to, old TensorBoard events go."""
    run = copy_run(small_run, tmp_path / "run")
    (run / "plot.png").write_bytes(b"kept")
    train(cfg_of("env=static8", "agent=hybrid", "agent.episodes=50", *FAST, "seed=3"), run)
    fresh = tmp_path / "fresh"
    train(cfg_of("env=static8", "agent=hybrid", "agent.episodes=50", *FAST, "seed=3"), fresh)
    assert (run / "episodes.csv").read_text() == (fresh / "episodes.csv").read_text()
    assert len(list((run / "tb").iterdir())) == len(list((fresh / "tb").iterdir()))
    assert load_checkpoint(run)["config"]["seed"] == 3
    assert (run / "plot.png").read_bytes() == b"kept"


def test_interrupted_atomic_write_keeps_the_old_file(tmp_path, monkeypatch):
    path = tmp_path / "eval.json"
    atomic_write_bytes(path, b"old")

    def fail(fd):
        raise KeyboardInterrupt

    monkeypatch.setattr(os, "fsync", fail)
    with pytest.raises(KeyboardInterrupt):
        atomic_write_bytes(path, b"new and longer")
    assert path.read_bytes() == b"old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["eval.json"]


# ------------------------------------------------------------------------------------------------
# 3. Non-finite Q-values


@pytest.mark.parametrize("bad", [float("inf"), float("nan")])
def test_non_finite_q_stops_with_state_action_tick_episode(tmp_path, monkeypatch, bad):
    def poisoned(scheme, shapes, max_steps=None):
        table = reward_table(scheme, shapes, max_steps)
        table[:, 0] = bad  # the step reward
        return table

    monkeypatch.setattr(rewards_module, "reward_table", poisoned)
    run = tmp_path / "run"
    cfg = cfg_of("env=static8", "agent=q", "agent.features=[heading,sensors]", *FAST)
    with pytest.raises(NonFiniteQ) as err:
        train(cfg, run)
    msg = str(err.value)
    # an inf target may land as nan: the Q-update sums targets and counts in one complex
    # accumulator, where inf * 0 in the product with 1+0j makes the count nan
    assert ("Q-value became nan" in msg or f"Q-value became {bad}" in msg) and "\n" not in msg
    assert "state " in msg and "heading=" in msg and "sensors=(" in msg  # decoded
    assert "action " in msg and "on training tick 1 " in msg and "episodes completed" in msg
    assert not (run / CHECKPOINT).exists()  # no checkpoint with inf/NaN is written


# ------------------------------------------------------------------------------------------------
# 4. Fuzzing


@st.composite
def mutated_maps(draw) -> bytes:
    """A valid plain map, then (usually) one random edit: mostly loads, sometimes just not."""
    h, w = draw(st.integers(1, 6)), draw(st.integers(2, 6))
    rows = [list(draw(st.text(alphabet=".#", min_size=w, max_size=w))) for _ in range(h)]
    cells = [(r, c) for r in range(h) for c in range(w)]
    (sr, sc), (gr, gc) = draw(st.lists(st.sampled_from(cells), min_size=2, max_size=2, unique=True))
    rows[sr][sc], rows[gr][gc] = "S", "G"
    text = "\n".join("".join(r) for r in rows) + draw(st.sampled_from(["\n", "", "\r\n", "\n\n"]))
    if draw(st.booleans()):
        at = draw(st.integers(0, len(text)))
        edit = draw(st.sampled_from(["", ".", "#", "S", "G", "\n", " ", "x", ";c\n"]))
        text = text[:at] + edit + text[at + draw(st.integers(0, 1)) :]
    if draw(st.booleans()):
        text = draw(st.sampled_from(["; header\n", "", "\n"])) + text
    return text.encode()


MAP_TEXTS = st.one_of(
    mutated_maps(),
    st.text(alphabet=".#SG\n", max_size=80).map(str.encode),
    st.text(alphabet=".#SG;x \t\r\n\x0b\x0c\u2028\ufeff", max_size=80).map(str.encode),
    st.text(max_size=60).map(str.encode),
    st.binary(max_size=60),
    st.binary(max_size=60).map(lambda b: b"type octile\n" + b),
)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(MAP_TEXTS)
def test_fuzz_map_file_loads_or_raises_map_error(data):
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "fuzz.map"
        path.write_bytes(data)
        try:
            s = load_scenario(path)
        except MapError as exc:
            assert "\n" not in str(exc) and str(path) in str(exc)
            return
    h, w = s.blocked.shape
    assert h >= 1 and w >= 1
    for cell in (s.start, s.goal):
        assert 0 <= cell[0] < h and 0 <= cell[1] < w and not s.blocked[cell]
    assert s.start != s.goal


@settings(max_examples=150, deadline=None)
@given(
    st.integers(1, 6),
    st.integers(1, 6),
    st.lists(st.text(alphabet=".GS@OTW x", min_size=0, max_size=7), max_size=7),
    st.sampled_from(["map", "MAP", "", "map extra"]),
)
def test_fuzz_movingai_map_parses_or_raises_map_error(height, width, rows, map_line):
    text = f"type octile\nheight {height}\nwidth {width}\n{map_line}\n" + "\n".join(rows)
    try:
        blocked = parse_movingai_map(text, "fuzz.map")
    except MapError:
        return
    assert blocked.shape == (height, width)


@st.composite
def worlds(draw):
    """A small random scenario: mostly free grid, S, G, up to 3 movers (most of them valid:
    placed on a free cell, maximal patrol or a random one; some anywhere, to be refused)."""
    h, w = draw(st.integers(2, 7)), draw(st.integers(2, 7))
    cells = [(r, c) for r in range(h) for c in range(w)]
    blocked = np.array(draw(st.lists(st.integers(0, 3), min_size=h * w, max_size=h * w)))
    blocked = (blocked == 0).reshape(h, w)
    start = draw(st.sampled_from(cells))
    goal = draw(st.sampled_from([c for c in cells if c != start]))
    blocked[start] = blocked[goal] = False
    free = [cell for cell in cells if not blocked[cell] and cell != start]
    anywhere = st.tuples(st.integers(-1, h), st.integers(-1, w))
    mover = st.fixed_dictionaries(
        {
            "cell": st.sampled_from(free) if free else anywhere,
            "axis": st.sampled_from(["h", "v"]),
            "direction": st.sampled_from([1, -1]),
            "patrol": st.one_of(
                st.none(), st.none(), st.none(), st.tuples(st.integers(-1, 7), st.integers(-1, 7))
            ),
        }
    )
    bad_mover = st.fixed_dictionaries({"cell": anywhere, "axis": st.sampled_from(["h", "v", "x"])})
    n_movers = draw(st.sampled_from([2, 1, 3, 0]))
    movers = draw(
        st.lists(st.one_of(mover, mover, mover, bad_mover), min_size=n_movers, max_size=n_movers)
    )
    options = {
        "actions": draw(st.sampled_from(["relative5", "absolute6"])),
        "turn_moves": draw(st.booleans()),
        "collision_ends_episode": draw(st.booleans()),
        "mover_phase": draw(st.sampled_from(["random", "fixed"])),
        "free_space": draw(st.sampled_from(["rejoin", "nearest_node"])),
        "max_steps": draw(st.sampled_from([None, 1, 5, 40])),
        "seed": draw(st.integers(0, 2**31 - 1)),
    }
    heading = draw(st.integers(0, 3))
    num_envs = draw(st.integers(1, 6))
    return blocked, start, goal, movers, heading, options, num_envs


@settings(max_examples=250, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(worlds(), st.integers(0, 2**31 - 1))
def test_fuzz_world_keeps_its_invariants(spec, action_seed):
    blocked, start, goal, movers, heading, options, num_envs = spec
    try:
        scen = make_scenario(
            blocked, start, goal, name="fuzz", movers=movers, start_heading=heading
        )
        world = World([scen], num_envs, predict_ahead=True, **options)
    except (MapError, GoalUnreachable):
        return
    h, w = scen.shape
    wf = world.frame_width
    gen = torch.Generator().manual_seed(action_seed)
    obs = world.reset()
    radices = world.feature_radices()
    for _ in range(60):
        actions = torch.randint(0, world.num_actions, (num_envs,), generator=gen)
        res = world.step(actions)
        st_ = world.state
        for o in (res.obs, res.next_obs):
            r, c = o.cell // wf - PAD, o.cell % wf - PAD
            assert bool(((r >= 0) & (r < h) & (c >= 0) & (c < w)).all())
            assert not bool(torch.as_tensor(scen.blocked)[r, c].any())  # never in an obstacle
            assert bool(((o.sensors >= 0) & (o.sensors <= 3)).all())
            assert bool(((o.prev_sensors >= 0) & (o.prev_sensors <= 3)).all())
            assert bool(((o.heading >= 0) & (o.heading <= 3)).all())
            feats = world.features(o, [f for f in radices if f != "guide_move"])  # the agent's
            for name, v in feats.items():
                assert bool(((v >= 0) & (v < radices[name])).all()), name
        m = len(scen.movers)
        if m:
            at = st_.mover_at[:, :m]
            length = torch.tensor([len(mv.cells) for mv in scen.movers])
            assert bool(((at >= 0) & (at < length)).all())
            mr, mc = world.row_col(world.mover_cells(st_)[:, :m].reshape(-1))
            assert not bool(torch.as_tensor(scen.blocked)[mr, mc].any())  # on their patrols
        assert bool((res.outcome >= 0).all() and (res.outcome < len(OUTCOME_NAMES)).all())
        assert bool((res.episode_steps <= world.env_max_steps).all())
        assert not bool((res.terminated & res.truncated).any())
        obs = res.obs
    del obs


# ------------------------------------------------------------------------------------------------
# 5. Soak


@pytest.mark.slow
def test_soak_runs_and_reports(capsys):
    code = soak_module.main(
        ["--minutes", "0.03", "--report-every", "0.5", "--env", "static8", "num_threads=1"]
    )
    out = capsys.readouterr().out
    assert code == 0, out
    assert "RSS at start" in out and "RSS after warm-up" in out
    assert out.count("steps/s  RSS") >= 2  # a line per --report-every
    assert out.strip().splitlines()[-1].endswith("OK")


@pytest.mark.slow
def test_soak_fails_on_a_leak(capsys, monkeypatch):
    leak: list[torch.Tensor] = []

    class LeakyLoop(soak_module.TrainLoop):
        def tick(self, epsilon):
            leak.append(torch.ones(64 * 1024 // 4))  # 64 KiB per tick, resident
            return super().tick(epsilon)

    monkeypatch.setattr(soak_module, "TrainLoop", LeakyLoop)
    code = soak_module.main(
        [
            "--minutes", "0.03", "--env", "static8", "--slack-mib", "2",
            "agent.features=[heading,sensors]", "num_threads=1",
        ]
    )  # fmt: skip
    out = capsys.readouterr().out
    assert code == 1, out
    assert out.strip().splitlines()[-1].endswith("FAIL")


def test_soak_bad_input(capsys):
    assert soak_module.main(["--minutes", "0", "--env", "nope"]) == 2
    assert "Could not find 'env/nope'" in one_error_line(capsys.readouterr().err)
    assert soak_module.main(["--minutes", "-1"]) == 2
    one_error_line(capsys.readouterr().err)


def test_checkpoint_writer_writes_the_latest_waiting_and_reports_errors(tmp_path):
    """One write at a time; checkpoints saved meanwhile wait, the latest replacing the others
    (the loop never blocks on the disk); a failed write is raised once, by `wait`."""
    import threading

    from hybridq.records.run_files import CheckpointWriter

    writer, started, release, written = CheckpointWriter(), threading.Event(), threading.Event(), []

    def slow(path, payload):
        written.append(payload)
        started.set()
        assert release.wait(10)

    writer.save(tmp_path / "c.pt", 1, save=slow)
    assert started.wait(10)
    writer.save(tmp_path / "c.pt", 2, save=slow)  # waits behind the first...
    writer.save(tmp_path / "c.pt", 3, save=slow)  # ... and is replaced
    release.set()
    writer.wait()
    assert written == [1, 3]

    def full_disk(path, payload):
        raise OSError(28, "No space left on device")

    writer.save(tmp_path / "c.pt", 4, save=full_disk)
    with pytest.raises(OSError, match="No space left"):
        writer.wait()
    writer.wait()  # raised once
    writer.save(tmp_path / "c.pt", 5, save=slow)
    writer.wait()
    assert written == [1, 3, 5]  # and the writer goes on
