"""TensorBoard conventions of a run: env steps on the x axis, periodic greedy evaluation
(`eval/*`) that leaves the training untouched, no completion-order artefact at the start."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from hybridq.config.schema import compose_config
from hybridq.records.run_files import load_checkpoint, read_curves
from hybridq.train import train

FAST = ("env=static8", "agent=q", "num_envs=64", "progress_bar=false", "plots=false")


def _scalars(run: Path) -> dict[str, list[tuple[int, float]]]:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(run / "tb"))
    acc.Reload()
    return {t: [(e.step, e.value) for e in acc.Scalars(t)] for t in acc.Tags()["scalars"]}


def test_periodic_eval_is_logged_and_leaves_training_unchanged(tmp_path):
    common = (*FAST, "agent.episodes=400", "log_every=50", "eval_episodes=8", "backend=fused")
    with_eval, without = tmp_path / "with", tmp_path / "without"
    # (the last table: keep_best would end the run with the best evaluation's instead)
    periodic = ["eval_every=100", "periodic_eval_episodes=8", "keep_best=false", "settle_evals=0"]
    train(compose_config([*common, *periodic]), with_eval)
    train(compose_config([*common, "eval_every=0"]), without)

    a, b = load_checkpoint(with_eval), load_checkpoint(without)
    assert torch.equal(a["q_table"], b["q_table"])
    assert a["env_steps"] == b["env_steps"]
    assert (with_eval / "episodes.csv").read_bytes() == (without / "episodes.csv").read_bytes()

    tb, tb0 = _scalars(with_eval), _scalars(without)
    assert not any(tag.startswith("eval/") for tag in tb0)
    evals = tb["eval/success_rate"]
    assert len(evals) == 4 == len(tb["eval/collision_rate"])
    # at the env step of the tick that crossed 100, 200, 300, 400 episodes (the last: the end)
    steps = [s for s, _ in evals]
    assert steps == sorted(set(steps)) and all(s % 64 == 0 for s in steps)
    assert steps[-1] == a["env_steps"]
    assert all(0.0 <= v <= 1.0 for _, v in evals)


def test_train_curves_start_once_every_env_ended_an_episode(tmp_path):
    run = tmp_path / "run"
    train(compose_config([*FAST, "agent.episodes=300", "log_every=10", "eval_every=0"]), run)
    curves = read_curves(run / "curves.csv")
    tb = _scalars(run)
    logged = [int(v) for _, v in tb["train/episodes"]]
    # curves.csv keeps every logging point; TensorBoard starts later, once each of the 64 envs
    # has ended one episode (so at least 64 episodes), and keeps the final point
    assert curves["episodes"][0] < 64 and logged[-1] == 300
    assert logged[0] >= 64 and logged == [x for x in curves["episodes"] if x >= logged[0]]
    steps = [s for s, _ in tb["train/episode_return"]]
    assert steps == sorted(set(steps)) and all(s % 64 == 0 for s in steps)


def _raw_points(log_dir: Path) -> list[tuple[str, int, float]]:
    """Every scalar point in the event files, as any reader sees them (no purging)."""
    from tensorboard.backend.event_processing.event_file_loader import EventFileLoader

    points = []
    for path in sorted(log_dir.glob("events.out.tfevents.*")):
        for event in EventFileLoader(str(path)).Load():
            for value in event.summary.value:
                if value.HasField("simple_value"):
                    points.append((value.tag, event.step, value.simple_value))
                elif value.HasField("tensor"):  # (a reader's conversion of simple_value)
                    points.append((value.tag, event.step, value.tensor.float_val[0]))
    return points


def test_points_reach_the_file_at_a_flush_with_their_wall_time(tmp_path):
    """`TensorBoardLog` writes each scalar under its tag at its step, with the wall time it
    was logged at; a flush puts them in the file."""
    import time

    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    from hybridq.records.run_files import TensorBoardLog

    log = TensorBoardLog(tmp_path)
    t0 = time.time()
    log.scalars(10, {"train/a": 1.5, "train/b": 2})
    time.sleep(0.02)
    log.scalars(20, {"train/a": -0.25, "train/b": 3})
    log.flush()
    acc = EventAccumulator(str(tmp_path / "tb"))
    acc.Reload()
    got = {
        t: [(e.step, e.value, e.wall_time) for e in acc.Scalars(t)] for t in ("train/a", "train/b")
    }
    assert [(s, v) for s, v, _ in got["train/a"]] == [(10, 1.5), (20, -0.25)]
    assert [(s, v) for s, v, _ in got["train/b"]] == [(10, 2.0), (20, 3.0)]
    (_, _, w1), (_, _, w2) = got["train/a"]
    assert t0 <= w1 < w2 - 0.015  # the times they were logged at
    log.close()


def test_a_resume_leaves_one_point_per_step_in_the_raw_files(tmp_path):
    """A run killed after its checkpoint had written points past it; the resumed run removes
    them from the files (not only hides them from TensorBoard's loader), so each tag has one
    point per step, the resumed run's."""
    from hybridq.records.run_files import TensorBoardLog

    killed = TensorBoardLog(tmp_path)
    for step in (10, 20, 30, 40):
        killed.scalars(step, {"train/a": step / 10})
    killed.flush()  # (the checkpoint was at step 20; 30 and 40 reached the file, then a kill)
    # a partial record at the end, as a kill in mid-write leaves
    (path,) = (tmp_path / "tb").glob("events.out.tfevents.*")
    with path.open("ab") as f:
        f.write(b"\x20\x00\x00")
    resumed = TensorBoardLog(tmp_path, purge_step=21)
    for step in (30, 40, 50):
        resumed.scalars(step, {"train/a": step / 10 + 100})
    resumed.close()
    points = _raw_points(tmp_path / "tb")
    assert sorted(points, key=lambda p: p[1]) == [
        ("train/a", 10, 1.0), ("train/a", 20, 2.0), ("train/a", 30, 103.0),
        ("train/a", 40, 104.0), ("train/a", 50, 105.0),
    ]  # fmt: skip


def test_episode_rows_for_a_hand_worked_case(tmp_path):
    """`episodes.csv`'s bytes: index, the return as `%.6g`, steps, the outcome's name, CRLF
    line ends; rows of later calls continue the file."""
    from hybridq.records.run_files import EpisodeLog

    log = EpisodeLog(tmp_path / "episodes.csv")
    log.write(0, np.array([-1.25, 2 / 3, -0.0]), np.array([3, 40, 7]), np.array([1, 2, 3]))
    log.write(3, [1234567.0, float("nan")], [1, 2], [1, 1])
    log.close()
    assert (tmp_path / "episodes.csv").read_bytes() == (
        b"episode,return,steps,outcome\r\n"
        b"0,-1.25,3,success\r\n"
        b"1,0.666667,40,collision\r\n"
        b"2,-0,7,timeout\r\n"
        b"3,1.23457e+06,1,success\r\n"
        b"4,nan,2,success\r\n"
    )
