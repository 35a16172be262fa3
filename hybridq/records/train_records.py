"""What a training run records while it runs, and the counters behind those records.

`TrainProgress` holds the counters a checkpoint keeps (episodes done, the logging window, which
envs have ended an episode, the training seconds, the Q-table's written entries); `TrainRecords`
writes from them into the run folder: `episodes.csv` (every episode), `curves.csv` and
TensorBoard (every logging point, periodic evaluations), the progress bar, and at the end
`route.json`, `eval.json` and the hyperparameters.
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import torch
from omegaconf import DictConfig
from tqdm import tqdm

from hybridq.learning.best_table import BestTable
from hybridq.learning.loop import Finished
from hybridq.learning.qlog import TableWatch
from hybridq.records.run_files import (
    CurveLog,
    EpisodeLog,
    TensorBoardLog,
    prepare_run_folder,
    write_json,
)
from hybridq.records.run_folder import CURVES_CSV, EPISODES_CSV, EVAL_JSON, ROUTE_JSON
from hybridq.world.kernels import jit
from hybridq.world.outcomes import COLLISION, SUCCESS


class TrainClock:
    """Training seconds: those of the run before (its checkpoint's) plus the time since `start`,
    without the time spent `paused` (periodic evaluations are not training time)."""

    def __init__(self, seconds: float = 0.0) -> None:
        self.saved = seconds
        self.started: float | None = None

    def start(self) -> None:
        self.started = time.perf_counter()

    def stop(self) -> None:
        self.saved = self.seconds()
        self.started = None

    def seconds(self) -> float:
        running = 0.0 if self.started is None else time.perf_counter() - self.started
        return self.saved + running

    @contextmanager
    def paused(self) -> Iterator[None]:
        self.stop()
        try:
            yield
        finally:
            self.start()


@jit
def _window_sums(
    w_return, returns, steps, outcomes, envs, tick_ends, first_tick, ticks, first, ended_once,
    success, collision,
):  # fmt: skip
    """The window's sums over the buffered episodes of ticks `first_tick..ticks` (from episode
    `first`): the return sum as the loop adds it, tick by tick (each tick's sum, in env order,
    added to `w_return`), the steps, successes and collisions, and how many envs ended their
    first episode (marked in `ended_once`). Compiled because it pays on long runs: the same in
    Python cost a 300k-episode generated run ~8 % of its training time (docs/performance.md)."""
    steps_sum = n_success = n_collision = newly = 0
    a = first
    for t in range(first_tick, ticks):
        b = tick_ends[t]
        tick_sum = 0.0
        for i in range(a, b):
            tick_sum += returns[i]
            steps_sum += steps[i]
            n_success += outcomes[i] == success
            n_collision += outcomes[i] == collision
            if not ended_once[envs[i]]:
                ended_once[envs[i]] = True
                newly += 1
        w_return += tick_sum
        a = b
    return w_return, steps_sum, n_success, n_collision, newly


class EpisodeBuffer:
    """The episodes counted since their rows were last written (returns, steps, outcomes,
    envs; numpy) and where each tick's episodes end (the window adds them tick by tick).
    Episodes `[0, windowed)` are in the window (`TrainProgress.add`)."""

    def __init__(self, capacity: int) -> None:
        self.returns = np.empty(capacity, dtype=np.float64)
        self.steps = np.empty(capacity, dtype=np.int64)
        self.outcomes = np.empty(capacity, dtype=np.int64)
        self.envs = np.empty(capacity, dtype=np.int64)
        self.tick_ends = np.empty(capacity, dtype=np.int64)  # a tick adds at least one
        # what `TrainLoop.tick_into` writes into (an `EpisodeSink`)
        self.arrays = (self.returns, self.steps, self.outcomes, self.envs)
        self.clear()

    def clear(self) -> None:
        self.n = self.ticks = self.windowed = self.ticks_windowed = 0

    def add(self, finished: Finished, k: int) -> None:
        """The first `k` episodes of a tick's `finished` (copied: its arrays last one tick)."""
        self.put(finished)
        self.took(k)

    def put(self, finished: Finished) -> None:
        """Write a tick's `finished` from `n` on, not yet counted (`took`)."""
        a, b = self.n, self.n + len(finished.returns)
        self.returns[a:b] = finished.returns
        self.steps[a:b] = finished.steps
        self.outcomes[a:b] = finished.outcomes
        self.envs[a:b] = finished.envs

    def took(self, k: int) -> None:
        """Count the first `k` episodes written from `n` on (by `put` or `tick_into`) as one
        tick's."""
        self.n += k
        self.tick_ends[self.ticks] = self.n
        self.ticks += 1


class TrainProgress:
    """The counters of a training run that its checkpoint keeps (`state_dict`), so that a
    resumed run logs and checkpoints exactly as an uninterrupted one."""

    def __init__(self, total: int, num_envs: int, table_writes: TableWatch) -> None:
        self.total = total  # agent.episodes: training ends when this many have completed
        self.episodes = 0  # completed episodes counted so far (at most `total`)
        # sums over the episodes since the last logging point
        self.window: dict[str, float] = {
            "return": 0.0, "steps": 0, "n": 0, "success": 0, "collision": 0,
        }  # fmt: skip
        # The first episodes to end are the short ones (completion order), so TensorBoard's
        # train/* curves start once every env has ended one episode (curves.csv keeps every
        # logging point).
        self.ended_once = torch.zeros(num_envs, dtype=torch.bool)
        self.all_ended_once = False
        self.clock = TrainClock()
        self.table_writes = table_writes  # the Q-change curve and the checkpoint's table
        self.best = BestTable()  # the best periodic evaluation's table (keep_best, settle_evals)
        self.stopped = ""  # why training ended before `total` episodes ("" : it did not)

    @property
    def done(self) -> bool:
        return self.episodes >= self.total or bool(self.stopped)

    def count(self, n: int) -> int:
        """Count `n` episodes that ended on a tick, up to `total`: how many of them count."""
        k = min(n, self.total - self.episodes)
        self.episodes += k
        return k

    def add(self, episodes: EpisodeBuffer) -> int:
        """Add the buffer's episodes not yet in the window to it; how many that was."""
        w, first, n = self.window, episodes.windowed, episodes.n
        total, steps, success, collision, newly = _window_sums(
            float(w["return"]), episodes.returns, episodes.steps, episodes.outcomes,
            episodes.envs, episodes.tick_ends, episodes.ticks_windowed, episodes.ticks, first,
            self.ended_once.numpy(), SUCCESS, COLLISION,
        )  # fmt: skip
        w["return"] = total
        w["steps"] += steps
        w["n"] += n - first
        w["success"] += success
        w["collision"] += collision
        if newly:
            self.all_ended_once = bool(self.ended_once.all())
        episodes.windowed, episodes.ticks_windowed = n, episodes.ticks
        return n - first

    def state_dict(self) -> dict[str, Any]:
        """The counters (`ended_once` the live tensor: the checkpoint's bytes are its copy)."""
        return {
            "episodes_done": self.episodes,
            "train_seconds": self.clock.seconds(),
            **self.table_writes.state(),
            "window": dict(self.window),
            "ended_once": self.ended_once,
            "stopped": self.stopped,
            **self.best.state_dict(),
        }

    def load_state_dict(self, ckpt: dict[str, Any]) -> None:
        """The counters of `ckpt` (the Q-change state is restored with `table_writes`)."""
        self.episodes = int(ckpt["episodes_done"])
        self.clock = TrainClock(float(ckpt.get("train_seconds", 0.0)))
        self.window.update(ckpt.get("window", {}))
        self.ended_once = ckpt.get("ended_once", torch.ones_like(self.ended_once))
        self.all_ended_once = bool(self.ended_once.all())
        self.stopped = str(ckpt.get("stopped", ""))


def eval_point(result: dict) -> dict[str, float]:
    """The `eval/*` TensorBoard scalars of an evaluation (mean steps only if one succeeded)."""
    point = {
        "eval/success_rate": result["success_rate"],
        "eval/collision_rate": result["collision_rate"],
    }
    if result["mean_steps"] is not None:
        point["eval/mean_steps"] = result["mean_steps"]
    return point


def run_hparams(cfg: DictConfig, eps_start: float) -> dict[str, Any]:
    """The hyperparameters TensorBoard shows beside a run's final metrics."""
    a = cfg.agent
    return {
        "env": cfg.env.name,
        "agent": a.name,
        "seed": int(cfg.seed),
        "alpha": float(a.alpha),
        "gamma": float(a.gamma),
        "eps_start": eps_start,
        "eps_end": float(a.eps_end),
        "episodes": int(a.episodes),
        "num_envs": int(cfg.num_envs),
        "reward": a.reward,
        "features": ",".join(a.features),
        "danger_source": a.danger_source,
        "blind_moves": a.blind_moves,
        "learn_guided": bool(a.learn_guided),
        "free_space": a.free_space,
    }


class TrainRecords:
    """The records a training run writes into its folder, from its `TrainProgress`.

    Creating it locks and prepares the run folder (`prepare_run_folder`): call it only once
    everything is validated and built. A resumed run (`resuming`) keeps its records up to the
    checkpoint's episode and hides the TensorBoard points logged after it.
    """

    SETTLE_TICKS = 64  # ticks with ended episodes that may wait for the window and the bar
    WRITE_ROWS = 4096  # episodes whose rows may wait (written together: one call each)

    def __init__(
        self,
        run_dir: Path,
        progress: TrainProgress,
        *,
        resuming: bool,
        env_steps: int,
        progress_bar: bool,
    ) -> None:
        self.run_dir = Path(run_dir)
        self.progress = progress
        prepare_run_folder(self.run_dir, resuming=resuming)
        done = progress.episodes
        self.episodes = EpisodeLog(
            self.run_dir / EPISODES_CSV, keep_rows=done if resuming else None
        )
        self.curves = CurveLog(self.run_dir / CURVES_CSV, resume_at=done if resuming else None)
        # purge_step: hide TensorBoard points a killed run logged after its checkpoint (x: env
        # steps)
        self.tb = TensorBoardLog(self.run_dir, purge_step=env_steps + 1 if resuming else None)
        self.bar = tqdm(
            total=progress.total,
            initial=progress.episodes,
            unit="ep",
            disable=not progress_bar,
            dynamic_ncols=True,
            mininterval=0.5,  # a log file (no tty) gets a line per refresh
        )
        # the episodes since their rows were last written (at most WRITE_ROWS, then a tick's)
        self._episodes = EpisodeBuffer(self.WRITE_ROWS + len(progress.ended_once))
        # where the last logging point was: env steps and training seconds (for steps/s)
        self.steps_at_log, self.seconds_at_log = env_steps, progress.clock.seconds()

    @property
    def episode_sink(self) -> EpisodeBuffer:
        """Where `TrainLoop.tick_into` writes the next tick's ended episodes (`add_ended`
        counts them)."""
        return self._episodes

    def add_ended(self, n: int) -> tuple[int, int]:
        """Count the `n` episodes that ended on a tick (`TrainLoop.tick_into` wrote them into
        `episode_sink`); the episodes done before and after them. The window's sums and the
        progress bar take them at the next logging point or flush, or after `SETTLE_TICKS`
        ticks; their rows wait for `WRITE_ROWS` of them or a flush."""
        before = self.progress.episodes
        k = self.progress.count(n)
        if k:
            episodes = self._episodes
            episodes.took(k)
            if episodes.n >= self.WRITE_ROWS:
                self._write_rows()
            elif episodes.ticks - episodes.ticks_windowed >= self.SETTLE_TICKS:
                self._settle()  # the progress bar moves on between sparse logging points
        return before, self.progress.episodes

    def _settle(self) -> None:
        """Add the buffered episodes not yet in the window to it and to the progress bar."""
        if self._episodes.n > self._episodes.windowed:
            self.bar.update(self.progress.add(self._episodes))

    def _write_rows(self) -> None:
        """Write the buffered episodes' rows to `episodes.csv` (settled first) and empty it."""
        self._settle()
        e = self._episodes
        if e.n:
            first = self.progress.episodes - e.n
            self.episodes.write(first, e.returns[: e.n], e.steps[: e.n], e.outcomes[: e.n])
            e.clear()

    def log_point(self, env_steps: int, epsilon: float) -> None:
        """A logging point: the window's means, the Q-change and the speed since the last one,
        to `curves.csv`, TensorBoard and the progress bar; the window starts again."""
        self._settle()
        p = self.progress
        seconds = p.clock.seconds()
        n = p.window["n"]
        sps = (env_steps - self.steps_at_log) / max(seconds - self.seconds_at_log, 1e-9)
        point = {
            "train/episode_return": p.window["return"] / n,
            "train/episode_length": p.window["steps"] / n,
            "train/success_rate": p.window["success"] / n,
            "train/collision_rate": p.window["collision"] / n,
            "train/q_delta": p.table_writes.q_delta(),
            "train/epsilon": float(epsilon),
            "perf/env_steps_per_s": sps,
        }
        if p.all_ended_once or p.done:
            self.tb.scalars(env_steps, {**point, "train/episodes": p.episodes})
        self.curves.write(p.episodes, point)
        if not self.bar.disable:
            self.bar.set_postfix(
                success=f"{p.window['success'] / n:.0%}", sps=f"{sps:,.0f}", refresh=False
            )
        p.window = dict.fromkeys(p.window, 0)
        self.steps_at_log, self.seconds_at_log = env_steps, seconds

    def eval_point(self, env_steps: int, result: dict) -> None:
        """A periodic greedy evaluation's `eval/*` scalars."""
        self.tb.scalars(env_steps, eval_point(result))

    def flush(self) -> None:
        """Put what is written so far on disk (before a checkpoint: the records of a resumed
        run must reach its checkpoint's episode)."""
        self._write_rows()
        self.episodes.flush()
        self.curves.flush()
        self.tb.flush()

    def stop(self) -> None:
        """Training stopped early (a signal, an error): flush and close what the loop writes."""
        self._write_rows()
        self.episodes.flush()
        self.curves.flush()
        self.tb.close()
        self.bar.close()

    def end_training(self) -> None:
        """Training is complete: close the bar and the CSV files (TensorBoard stays open for the
        final evaluation)."""
        self._write_rows()
        self.bar.close()
        self.episodes.close()
        self.curves.close()

    def write_results(self, result: dict, hparams: dict[str, Any]) -> None:
        """The final evaluation's records: `route.json` (its recorded episode, taken out of
        `result`), `eval.json` and the hyperparameters with the final metrics; closes
        TensorBoard."""
        write_json(self.run_dir / ROUTE_JSON, result.pop("route"))
        write_json(self.run_dir / EVAL_JSON, result)
        metrics = ("success_rate", "collision_rate", "mean_steps", "optimality_ratio")
        self.tb.hparams(
            hparams, {k: result[k] if result[k] is not None else math.nan for k in metrics}
        )
        self.tb.close()
