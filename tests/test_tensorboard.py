"""TensorBoard conventions of a run: env steps on the x axis, periodic greedy evaluation
(`eval/*`) that leaves the training untouched, no completion-order artefact at the start."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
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
    train(compose_config([*common, "eval_every=100", "periodic_eval_episodes=8"]), with_eval)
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


def test_points_reach_the_file_at_a_flush_with_their_wall_time(tmp_path, monkeypatch):
    """`TensorBoardLog` keeps a logging point's scalars (one event) until a flush or close, or
    until `HANDOFF_SECONDS` have passed; each keeps the wall time it was made at."""
    import time

    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    from hybridq.records.run_files import TensorBoardLog

    def scalars():
        acc = EventAccumulator(str(tmp_path / "tb"))
        acc.Reload()
        tags = acc.Tags()["scalars"]
        return {t: [(e.step, e.value, e.wall_time) for e in acc.Scalars(t)] for t in tags}

    log = TensorBoardLog(tmp_path)
    t0 = time.time()
    log.scalars(10, {"train/a": 1.5, "train/b": 2})
    time.sleep(0.02)
    log.scalars(20, {"train/a": -0.25, "train/b": 3})
    log.file.flush()
    assert scalars() == {}  # not written yet
    log.flush()
    got = scalars()
    assert [(s, v) for s, v, _ in got["train/a"]] == [(10, 1.5), (20, -0.25)]
    assert [(s, v) for s, v, _ in got["train/b"]] == [(10, 2.0), (20, 3.0)]
    (_, _, w1), (_, _, w2) = got["train/a"]
    assert t0 <= w1 < w2 - 0.015  # the times they were made at, not the flush's
    monkeypatch.setattr(TensorBoardLog, "HANDOFF_SECONDS", 0.0)  # handed over at once
    log.scalars(30, {"train/a": 4.0})
    log.file.flush()
    assert scalars()["train/a"][-1][:2] == (30, 4.0)
    log.close()


def test_event_file_crc_matches_the_reference_and_tensorboard_reads_it(tmp_path, monkeypatch):
    """`EventFile`'s compiled CRC-32C against the published check value and TensorBoard's own
    (pure-Python) masked CRC; a file it writes, purge step included, as TensorBoard reads it."""
    import os
    import types

    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    from tensorboard.compat.proto.summary_pb2 import Summary
    from tensorboard.compat.tensorflow_stub.pywrap_tensorflow import masked_crc32c as reference

    from hybridq.records import event_file
    from hybridq.records.event_file import EventFile, crc32c, masked_crc32c

    assert crc32c(b"123456789") == 0xE3069283  # CRC-32C check value (RFC 3720)
    assert crc32c(b"") == 0
    for n in (1, 7, 8, 9, 300, 4097):
        data = os.urandom(n)
        assert masked_crc32c(data) == reference(data), n
    # tfrecord framing of several records at once (their CRCs in one kernel call)
    records = [os.urandom(n) for n in (0, 1, 300, 4097, 9)]
    want = b"".join(
        len(d).to_bytes(8, "little") + reference(len(d).to_bytes(8, "little")).to_bytes(4, "little")
        + d + reference(d).to_bytes(4, "little")
        for d in records
    )  # fmt: skip
    assert event_file.frame_records(records) == want
    assert event_file.frame_records([]) == b""

    def write(step: int, value: float, purge_step=None) -> None:
        # one file a "second" (as separate runs), so that the file names sort as written
        stamp = 1e9 + len(list(tmp_path.iterdir()))
        monkeypatch.setattr(event_file, "time", types.SimpleNamespace(time=lambda: stamp))
        f = EventFile(tmp_path, purge_step=purge_step)
        f.add_summary(Summary(value=[Summary.Value(tag="x", simple_value=value)]), step, 1.0)
        f.close()

    for step in (10, 20, 30):
        write(step, step / 10)
    write(25, 9.0, purge_step=20)  # a resumed run from step 20: points >= 20 hidden
    acc = EventAccumulator(str(tmp_path))
    acc.Reload()
    assert [(e.step, e.value) for e in acc.Scalars("x")] == [(10, 1.0), (25, 9.0)]


@pytest.mark.parametrize("as_arrays", [False, True])
def test_episode_rows_are_what_csv_writer_writes(tmp_path, monkeypatch, as_arrays):
    """`EpisodeLog` formats each (return, steps, outcome) once and reuses the text: the file
    is the same as csv.writer gives, -0.0, NaN and repeats included, across calls."""
    import csv
    import io
    import random

    from hybridq.records.run_files import EpisodeLog
    from hybridq.world.outcomes import OUTCOME_NAMES

    rng = random.Random(0)
    pool = [0.0, -0.0, float("nan"), 1e-7, -3.25, 123456789.0, 2 / 3]
    monkeypatch.setattr(EpisodeLog, "MAX_TAILS", 5)  # the cache is cleared on the way too
    log = EpisodeLog(tmp_path / "episodes.csv")
    want = io.StringIO(newline="")
    ref = csv.writer(want)
    ref.writerow(EpisodeLog.FIELDS)
    first = 0
    for _ in range(20):
        n = rng.randrange(0, 30)
        rets = [rng.choice(pool) for _ in range(n)]
        steps = [rng.randrange(1, 4) for _ in range(n)]
        outs = [rng.randrange(len(OUTCOME_NAMES)) for _ in range(n)]
        if as_arrays:
            log.write(first, np.array(rets), np.array(steps), np.array(outs))
        else:
            log.write(first, rets, steps, outs)
        for i, r, s, o in zip(range(first, first + n), rets, steps, outs, strict=True):
            ref.writerow([i, f"{r:.6g}", s, OUTCOME_NAMES[o]])
        first += n
    log.close()
    with (tmp_path / "episodes.csv").open(newline="") as f:
        assert f.read() == want.getvalue()


def test_hparams_summaries_are_torchs():
    """The HPARAMS tab's summaries, made without torch.utils.tensorboard, byte for byte as
    `torch.utils.tensorboard.summary.hparams` makes them."""
    from torch.utils.tensorboard.summary import hparams

    from hybridq.records.event_file import hparams_summaries

    values = {"agent": "hybrid", "alpha": 0.1, "episodes": 10000, "plots": True, "scen": None}
    metrics = {"hparam/success_rate": 1.0, "hparam/mean_steps": 51.5}
    mine = [s.SerializeToString() for s in hparams_summaries(values, list(metrics))]
    assert mine == [s.SerializeToString() for s in hparams(values, metrics)]


def test_scalar_events_are_protobufs_bytes():
    """`scalar_event` writes the bytes protobuf serializes for the same `Event`: zero and
    negative steps, zero and -0.0 wall times, an empty tag, non-ASCII and 200-byte tags
    (two-byte lengths), values beyond float32 (inf), NaN, -0.0 and subnormals."""
    import random
    import warnings

    from tensorboard.compat.proto.event_pb2 import Event

    from hybridq.records.event_file import scalar_event, scalar_summary

    rng = random.Random(0)
    edge = [0.0, -0.0, 1.5, 1e300, -1e39, 3.4028235e38, float("nan"), float("inf"), 1e-50, 1e-40]
    cases = [
        ({"train/a": 1.5, "": 3.0, "é/ü": 1e300, "k" * 200: -0.0}, 123456, 1734500000.123),
        ({"a": 0.0}, 0, 0.0),
        ({"a": 2.0}, -5, -0.0),
        ({}, 7, 1.0),
        ({f"v{i}": x for i, x in enumerate(edge)}, 2**62, 5.5),
    ]
    for _ in range(50):
        values = {f"train/m{i}": rng.choice(edge + [rng.uniform(-1e6, 1e6)]) for i in range(8)}
        cases.append((values, rng.randrange(0, 10**9), rng.uniform(1e9, 2e9)))
    for values, step, wall in cases:
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # numpy's overflowing cast must stay quiet
            mine = scalar_event(values, step, wall)
        event = Event(wall_time=wall, step=step, summary=scalar_summary(values))
        assert mine == event.SerializeToString(), (values, step, wall)
