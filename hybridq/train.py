"""Train a Q-table: `python -m hybridq.train env=dynamic35 agent=hybrid [key=value ...]`.

`num_envs` worlds step together until `agent.episodes` episodes have completed across them.
Records go to the Hydra run folder: TensorBoard events under `tb/`, `episodes.csv`, the
checkpoint `q_table.pt` and, after a greedy evaluation, `eval.json`. `resume=RUN_DIR`
continues a run from its last checkpoint. See `--help` for the config groups.

Reliability (see the README's "When things go wrong"):
- Bad input (a map, a config value, an override, a checkpoint) ends with one `error:` line on
  stderr and exit code 2, before the run folder gets any record: records are created only after
  the config is validated and every part (maps, planner, Q-table) is built.
- A checkpoint (Q-table, world state, both RNG states, counters) is written atomically every
  `checkpoint_every` episodes, so a run killed at any instant (even SIGKILL) can be resumed and
  ends exactly as an uninterrupted run with the same seed would have.
- Ctrl-C (SIGINT) or SIGTERM stops at the next tick boundary, writes a checkpoint, flushes the
  records and exits with 130 (143 for SIGTERM); a second Ctrl-C stops at once, keeping the last
  periodic checkpoint.
- A Q-value that becomes inf or NaN stops training (exit 3) with the state, action, tick and
  episode where it happened; the last checkpoint (all finite) is kept.
- The run folder is locked (`records.lock_run_folder`) for the whole run, resume included: a
  second run on it is refused at once. A write into it that fails (read-only, full disk, a file
  in the way) is one `error:` line, exit 2, with the resume command when a checkpoint exists.
- In a multirun a failed job raises `JobFailed` instead of exiting, so the next jobs still run.
"""

from __future__ import annotations

import errno
import logging
import math
import os
import re
import shlex
import signal
import sys
import threading
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field, fields, is_dataclass
from pathlib import Path
from typing import Any

import hydra
import torch
from hydra.core.hydra_config import HydraConfig
from hydra.errors import HydraException, MissingConfigException, OverrideParseException
from hydra.types import RunMode
from hydra.utils import get_original_cwd
from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import ConfigAttributeError, ConfigKeyError, OmegaConfBaseException
from tqdm import tqdm

from hybridq.config.build import Components, build
from hybridq.config.schema import CONF_DIR, ConfigError, plain_config, validate
from hybridq.evaluate import evaluate, forget_eval_parts
from hybridq.learning.fused_tick import FusedTick, FusedUnavailable
from hybridq.learning.qlog import PackedTable, QChange, WriteLog
from hybridq.learning.qtable import TableTooLarge, epsilon_at
from hybridq.maps.scenario import MapError
from hybridq.planning import GoalUnreachable
from hybridq.records.run_files import (
    CHECKPOINT,
    CURVES_CSV,
    EPISODES_CSV,
    EVAL_JSON,
    ROUTE_JSON,
    CheckpointError,
    CheckpointWriter,
    CurveLog,
    EpisodeLog,
    Packed,
    RunFolderBusy,
    RunFolderUnwritable,
    TensorBoardLog,
    check_checkpoint_fits,
    clear_records,
    load_checkpoint,
    lock_run_folder,
    remove_stale_temp_files,
    run_folder_of,
    save_checkpoint,
    scenario_fingerprint,
    unlock_run_folder,
    write_error,
    write_json,
)
from hybridq.world.choices import DEFAULT_BACKEND
from hybridq.world.outcomes import COLLISION, SUCCESS

log = logging.getLogger("hybridq.train")
USER_ERRORS = (
    MapError, ConfigError, GoalUnreachable, CheckpointError, TableTooLarge, RunFolderBusy,
    RunFolderUnwritable,
)  # fmt: skip
EXIT_USER_ERROR = 2
# errno values that mean "the run folder cannot take this write" (not a bug): reported in one
# line; the checkpoint on disk is whole (atomic writes), so the run can be resumed from it
WRITE_ERRNOS = {
    errno.EACCES, errno.EPERM, errno.EROFS, errno.ENOSPC, errno.EDQUOT, errno.EFBIG,
    errno.ENOTDIR, errno.EEXIST, errno.EISDIR, errno.ENOENT, errno.EIO,
}  # fmt: skip
EXIT_NON_FINITE = 3
# What a resumed run must share with its checkpoint to continue it exactly (the other keys, e.g.
# log_every, eval_episodes, progress_bar, num_threads, backend, may change on resume).
RUN_IDENTITY = ("env", "agent", "seed", "num_envs")


class JobFailed(RuntimeError):
    """A multirun job that stopped on an error (already printed and logged): raised instead of
    exiting, so that Hydra records the failure and starts the next job."""


class NonFiniteQ(FloatingPointError):
    """A Q-value became inf or NaN; the message names the state, action, tick and episode."""


class Interrupted(KeyboardInterrupt):
    """SIGINT or SIGTERM: training stopped at a tick boundary after writing a checkpoint."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


def one_line(text: object) -> str:
    """`text` with its lines joined by "; " (messages end up on one terminal line)."""
    return "; ".join(line.strip() for line in str(text).splitlines() if line.strip())


# --------------------------------------------------------------------------------------------
# The tick, shared by train() and hybridq.soak
# --------------------------------------------------------------------------------------------


@dataclass
class Finished:
    """The episodes that ended on one tick, in env order."""

    returns: list[float]
    steps: list[int]
    outcomes: list[int]
    envs: list[int] = field(default_factory=list)  # which envs they ran in


class TrainLoop:
    """One training tick over all envs: act, step, reward, update, finite check, bookkeeping.

    Holds everything a checkpoint must capture to continue exactly: the world state and RNG,
    the agent RNG, the running episode returns and the counters (`state_dict`).
    """

    def __init__(self, cfg: DictConfig, parts: Components, *, track_writes: bool = False) -> None:
        """`track_writes`: log the table entries each tick writes (`writes`, a `WriteLog`), for
        the Q-change curve and the checkpoints of `train`."""
        self.parts = parts
        self.world, self.agent, self.table = parts.world, parts.agent, parts.table
        self.alpha, self.gamma = float(cfg.agent.alpha), float(cfg.agent.gamma)
        self.generator = torch.Generator().manual_seed(int(cfg.seed))
        self.obs = self.world.reset()
        self.states = self.agent.encode(self.obs)
        self.episode_return = torch.zeros(self.world.num_envs)
        self.fused: FusedTick | None = None
        if cfg.get("backend", DEFAULT_BACKEND) == "fused":
            try:
                self.fused = FusedTick(
                    self.world, self.agent, self.table, parts.rewards, self.alpha, self.gamma
                )
            except FusedUnavailable as exc:  # e.g. a subclassed agent: its own act() must run
                log.warning("backend=fused: %s; using the torch tick (same results)", exc)
            self._next_states = torch.empty_like(self.states)
        self.ticks = 0
        self.env_steps = 0
        self.episodes_ended = 0  # all episodes that ended (train() may count fewer at the end)
        self.tick_seconds = 0.0
        self.writes: WriteLog | None = None
        if track_writes:  # beyond 1/4 of the table, the readers scan the whole table anyway
            limit = max(self.table.values.numel() // 4, 1 << 16)
            self.writes = WriteLog(self.world.num_envs, limit)

    def tick(self, epsilon: float) -> Finished | None:
        """One tick of every env; the episodes that ended on it (None if none). The seconds
        spent here add up in `tick_seconds` (the bench compares them with the whole loop)."""
        t0 = time.perf_counter()
        try:
            if self.fused is not None:
                return self._fused_tick(epsilon)
            return self._torch_tick(epsilon)
        finally:
            self.tick_seconds += time.perf_counter() - t0

    def _torch_tick(self, epsilon: float) -> Finished | None:
        world, agent, table = self.world, self.agent, self.table
        decision = agent.act(self.obs, self.states, epsilon, self.generator)
        res = world.step(decision.actions)
        reward = self.parts.rewards(
            world.scenario_of_env, res.outcome, res.collided, decision.guided_reward,
            world.frame_offset + self.obs.cell, world.frame_offset + res.next_obs.cell,
        )  # fmt: skip
        next_states = agent.encode(res.next_obs)
        table.update(
            self.states, decision.actions, reward, next_states, res.terminated, decision.learn,
            self.alpha, self.gamma,
        )  # fmt: skip
        if self.writes is not None:
            written = torch.add(decision.actions, self.states, alpha=table.num_actions)
            self.writes.slot()[:] = written.masked_fill_(~decision.learn, -1).numpy()
        # Finite check of the table rows of this tick's states (they hold the entries it wrote):
        # one gather, one sum, one sync, ~5 us on 256 envs against a ~500 us tick (dynamic35).
        rows = table.values.index_select(0, self.states)
        if not math.isfinite(float(rows.sum())):
            self._non_finite(rows, decision.actions, reward, res.episode_steps)
        self.episode_return += reward
        self.env_steps += world.num_envs
        self.ticks += 1
        self.obs = res.obs
        done = res.done
        if not bool(done.any()):
            self.states = next_states
            return None
        self.states = agent.encode(self.obs)
        ended = done.nonzero().squeeze(1)
        finished = Finished(
            self.episode_return[ended].tolist(),
            res.episode_steps[ended].tolist(),
            res.outcome[ended].tolist(),
            ended.tolist(),
        )
        self.episode_return.masked_fill_(done, 0.0)
        self.episodes_ended += len(finished.returns)
        return finished

    def _fused_tick(self, epsilon: float) -> Finished | None:
        """`tick` as one compiled loop (fused.py): the same draws, updates and records."""
        fused, B = self.fused, self.world.num_envs
        if self.writes is not None:  # the kernel writes the tick's Q indices into the log
            fused.update_index = self.writes.slot()
        ended, returns, bad = fused.tick(
            epsilon, self.generator, self.states, self._next_states, self.episode_return
        )
        if bad >= 0:
            rows = self.table.values.index_select(0, self.states)
            self._non_finite(rows, fused.actions, fused.reward, fused.episode_steps)
        self.env_steps += B
        self.ticks += 1
        self.states, self._next_states = self._next_states, self.states
        self.obs = self.world.observation()
        if not len(ended):
            return None
        finished = Finished(
            returns.tolist(),
            fused.episode_steps.numpy()[ended].tolist(),
            fused.outcome.numpy()[ended].tolist(),
            ended.tolist(),
        )
        self.episodes_ended += len(finished.returns)
        return finished

    def _non_finite(self, rows, actions, reward, episode_steps) -> None:
        """Raise `NonFiniteQ` naming the first env whose state's Q-values went inf/NaN."""
        where = f"on training tick {self.ticks + 1}"
        bad = ~torch.isfinite(rows)
        if not bool(bad.any()):  # all finite, but their float32 sum overflowed: diverging
            raise NonFiniteQ(
                f"Q-values of magnitude {float(rows.abs().max()):g} {where} "
                f"({self.episodes_ended} episodes completed): the table diverges; check "
                "agent.alpha, agent.gamma and the reward scheme"
            )
        env = int(bad.any(1).nonzero()[0, 0])
        state, action = int(self.states[env]), int(actions[env])
        if not bool(bad[env, action]):  # another action of that state (not written now)
            action = int(bad[env].nonzero()[0, 0])
        described = ", ".join(f"{k}={v}" for k, v in self.parts.encoder.decode(state).items())
        names = self.world.action_names
        action_name = names[action] if action < len(names) else "?"
        raise NonFiniteQ(
            f"Q-value became {float(rows[env, action])} at state {state} ({described}), action "
            f"{action} ({action_name}) {where} (env {env}, step {int(episode_steps[env])} of "
            f"its episode, {self.episodes_ended} episodes completed; reward "
            f"{float(reward[env]):g}); check agent.alpha, agent.gamma and the reward scheme"
        )

    def state_dict(self) -> dict[str, Any]:
        return {
            "world_state": self.world.state.clone().__dict__,
            "world_rng": self.world.generator.get_state(),
            "agent_rng": self.generator.get_state(),
            "episode_return": self.episode_return.clone(),
            "env_steps": self.env_steps,
            "ticks": self.ticks,
        }

    def load_state_dict(self, ckpt: dict[str, Any], where: str | Path) -> None:
        try:
            state = type(self.world.state)(**ckpt["world_state"])
            ret = ckpt["episode_return"]
            want = (self.world.num_envs,)
            if tuple(state.cell.shape) != want or tuple(ret.shape) != want:
                raise ValueError(f"{tuple(state.cell.shape)} envs, this config has {want}")
            self.world.generator.set_state(ckpt["world_rng"])
            self.generator.set_state(ckpt["agent_rng"])
        except (KeyError, TypeError, ValueError, RuntimeError, AttributeError) as exc:
            raise CheckpointError(
                f"{where}: checkpoint's world state does not fit this run ({one_line(exc)})"
            ) from None
        self.world.state = state
        self.episode_return = ret.clone()
        self.env_steps = int(ckpt["env_steps"])
        self.ticks = int(ckpt.get("ticks", self.env_steps // self.world.num_envs))
        self.episodes_ended = int(ckpt["episodes_done"])
        self.obs = self.world.observation()
        self.states = self.agent.encode(self.obs)


# --------------------------------------------------------------------------------------------
# Signals
# --------------------------------------------------------------------------------------------


class _StopFlag:
    """Signal handler: the first SIGINT/SIGTERM asks the loop to stop at the next tick boundary;
    a second SIGINT interrupts at once."""

    def __init__(self) -> None:
        self.signum: int | None = None

    def __call__(self, signum: int, frame: object) -> None:
        if self.signum is not None and signum == signal.SIGINT:
            raise KeyboardInterrupt
        self.signum = signum


@contextmanager
def stop_on_signals() -> Iterator[_StopFlag]:
    """Install `_StopFlag` for SIGINT and SIGTERM (main thread only), restore on exit."""
    flag = _StopFlag()
    if threading.current_thread() is not threading.main_thread():
        yield flag
        return
    previous = {s: signal.signal(s, flag) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield flag
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler if handler is not None else signal.SIG_DFL)


# --------------------------------------------------------------------------------------------
# Training
# --------------------------------------------------------------------------------------------


def _diff(a: Any, b: Any, prefix: str) -> list[str]:
    """Keys where two plain configs differ, as `key: a vs b`."""
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for k in list(a) + [k for k in b if k not in a]:
            out += _diff(a.get(k), b.get(k), f"{prefix}.{k}" if prefix else str(k))
        return out
    if isinstance(a, list) and isinstance(b, list) and len(a) == len(b):
        return [
            d
            for k, (x, y) in enumerate(zip(a, b, strict=True))
            for d in _diff(x, y, f"{prefix}[{k}]")
        ]
    return [] if a == b else [f"{prefix}: {a!r} in the checkpoint, {b!r} here"]


def check_same_run(saved: dict, cfg: DictConfig, where: str | Path) -> None:
    """Raise `CheckpointError` if `cfg` differs from the checkpoint's config in `RUN_IDENTITY`."""
    now = plain_config(cfg)
    diffs = [d for key in RUN_IDENTITY for d in _diff(saved.get(key), now.get(key), key)]
    if diffs:
        more = f" (and {len(diffs) - 3} more)" if len(diffs) > 3 else ""
        raise CheckpointError(
            f"{where}: checkpoint is from another run config: {'; '.join(diffs[:3])}{more}; "
            f"`python -m hybridq.train resume={where}` alone continues the run as it was started"
        )


def _build(cfg: DictConfig) -> Components:
    try:
        return build(cfg)
    except GoalUnreachable as exc:
        raise GoalUnreachable(f"env {cfg.env.name} (map {cfg.env.map}): {exc}") from None


def warn_edited_hydra_config(run_dir: Path, saved: dict) -> None:
    """Warn if `run_dir/.hydra/config.yaml` no longer matches the checkpoint's config: a resume
    continues with the checkpoint's config, so edits to that file have no effect."""
    path = run_dir / ".hydra" / "config.yaml"
    try:
        recorded = OmegaConf.to_container(OmegaConf.load(path), resolve=True)
    except Exception:  # absent or unreadable: nothing to compare (the checkpoint decides)
        return
    if not isinstance(recorded, dict):
        return
    try:  # the run used num_envs clamped to agent.episodes (see train)
        recorded["num_envs"] = min(int(recorded["num_envs"]), int(recorded["agent"]["episodes"]))
    except (KeyError, TypeError, ValueError):
        pass
    diffs = [d for key in RUN_IDENTITY for d in _diff(saved.get(key), recorded.get(key), key)]
    if diffs:
        log.warning(
            "%s differs from the checkpoint's config (%s); the resumed run uses the checkpoint's "
            "config: edits to that file are ignored", path,
            "; ".join(d.replace(" here", " in the file") for d in diffs[:3]),
        )  # fmt: skip


@contextmanager
def _finishing(writer: CheckpointWriter) -> Iterator[None]:
    """On the way out (an error included), wait for a checkpoint still being written."""
    try:
        yield
    finally:
        writer.wait(raise_error=False)


def check_rising_epsilon(eps_start: float, eps_end: float) -> None:
    """Warn (legal, but likely a slip) when epsilon would rise over training."""
    if eps_end > eps_start:
        log.warning(
            "agent.eps_end=%g is above agent.eps_start=%g: exploration rises during training",
            eps_end, eps_start,
        )  # fmt: skip


def train(cfg: DictConfig, run_dir: Path, timing: dict | None = None) -> dict:
    """Train per `cfg`, write the run's records into `run_dir`, return the eval metrics.

    With `cfg.resume` (a run folder or its `q_table.pt`), continue from its checkpoint; `cfg`
    must match the checkpoint's config in `RUN_IDENTITY`. Raises one of `USER_ERRORS` for bad
    input before anything is written to `run_dir` (`RunFolderBusy` if another process trains
    there: the folder is locked for the whole run), `RunFolderUnwritable` if a write into it
    fails (the last checkpoint stays whole), `NonFiniteQ` if a Q-value becomes inf/NaN, and
    `KeyboardInterrupt` (`Interrupted` after a clean stop with a checkpoint) on Ctrl-C.
    `timing`, if given, receives `tick_seconds`: the seconds spent in the ticks (the bench).
    """
    validate(cfg)
    if cfg.num_envs > cfg.agent.episodes:
        # more envs than episodes would train on (and count only agent.episodes of) the
        # episodes of every env; the run needs no more envs than episodes
        log.warning(
            "num_envs=%d is more than agent.episodes=%d needs; using num_envs=%d",
            cfg.num_envs, cfg.agent.episodes, cfg.agent.episodes,
        )  # fmt: skip
        cfg.num_envs = int(cfg.agent.episodes)
    ckpt = load_checkpoint(run_folder_of(cfg.resume)) if cfg.resume else None
    if ckpt is not None:
        warn_edited_hydra_config(run_folder_of(cfg.resume), ckpt["config"])
    run_dir = Path(run_dir)
    if run_dir.is_dir():  # (as from the CLI) lock now: a second run stops before building
        lock_run_folder(run_dir)
    try:
        return _train_locked(cfg, run_dir, ckpt, timing)
    except OSError as exc:
        if exc.errno not in WRITE_ERRNOS:
            raise
        raise write_error(exc, run_dir) from exc
    finally:
        unlock_run_folder(run_dir)


def _train_locked(cfg: DictConfig, run_dir: Path, ckpt: dict | None, timing: dict | None) -> dict:
    """`train` once the run folder is locked and the checkpoint (if resuming) is loaded."""
    torch.set_num_threads(int(cfg.num_threads))
    parts = _build(cfg)
    world, table = parts.world, parts.table
    a = cfg.agent
    check_rising_epsilon(float(parts.eps_start), float(a.eps_end))
    total, B = int(a.episodes), world.num_envs
    fingerprint = scenario_fingerprint(parts.scenarios)
    loop = TrainLoop(cfg, parts, track_writes=True)
    done_count, train_seconds = 0, 0.0
    window = {"return": 0.0, "steps": 0, "n": 0, "success": 0, "collision": 0}
    # The first episodes to end are the short ones (completion order), so TensorBoard's train/*
    # curves start once every env has ended one episode (curves.csv keeps every logging point).
    ended_once = torch.zeros(B, dtype=torch.bool)
    if ckpt is not None:
        where = run_folder_of(cfg.resume)
        check_checkpoint_fits(ckpt, parts.encoder, fingerprint, world.num_actions, where)
        check_same_run(ckpt["config"], cfg, where)
        loop.load_state_dict(ckpt, where)
        table.values.copy_(ckpt["q_table"])
        try:
            q_change = QChange.from_checkpoint(table.values, ckpt)
        except (KeyError, TypeError, IndexError, ValueError, RuntimeError, AttributeError):
            raise CheckpointError(f"{where}: checkpoint's q_before is damaged") from None
        done_count = int(ckpt["episodes_done"])
        train_seconds = float(ckpt.get("train_seconds", 0.0))
        window.update(ckpt.get("window", {}))
        ended_once = ckpt.get("ended_once", torch.ones(B, dtype=torch.bool))
        log.info("resumed from %s at episode %d", cfg.resume, done_count)
    else:
        q_change = QChange(table.values)
    # the checkpoint's packed table, refreshed from the entries written since the last one
    packed = PackedTable(table.values, zero=ckpt is None)

    def drain_writes() -> None:
        written = loop.writes.drain()
        q_change.add(written)
        packed.add(written)

    log.info(
        "%s on %s: %d envs, %d states x %d actions, Q-table %.1f MiB",
        a.name, cfg.env.name, B, parts.encoder.num_states, world.num_actions,
        table.nbytes / 2**20,
    )  # fmt: skip

    # Everything is validated and built: from here on the run folder gets records.
    run_dir = Path(run_dir)
    lock_run_folder(run_dir)  # creates the folder (if train() did not lock it already)
    for stale in remove_stale_temp_files(run_dir):
        log.info("removed %s (left by a killed checkpoint write)", stale.name)
    resuming = ckpt is not None
    if not resuming:
        replaced = clear_records(run_dir)
        if replaced:
            log.warning("%s: replaced the records of an earlier run: %s", run_dir, replaced)
    episodes = EpisodeLog(run_dir / EPISODES_CSV, keep_rows=done_count if resuming else None)
    curves = CurveLog(run_dir / CURVES_CSV, resume_at=done_count if resuming else None)
    # purge_step: hide TensorBoard points a killed run logged after its checkpoint (x: env steps)
    tb = TensorBoardLog(run_dir, purge_step=loop.env_steps + 1 if resuming else None)

    writer = CheckpointWriter()

    def checkpoint() -> None:
        # never replace a good checkpoint: the entries written since the last one are finite
        drain_writes()
        q_table, finite = packed.pack()
        if not finite:
            raise NonFiniteQ(f"the Q-table holds inf/NaN at episode {done_count}")
        if isinstance(q_table, torch.Tensor):  # dense: the live table; the write runs on
            q_table = q_table.clone()
        episodes.flush()
        curves.flush()
        tb.flush()
        # written on a background thread (one at a time): the loop goes on meanwhile
        writer.save(
            run_dir / CHECKPOINT,
            {
                "q_table": Packed(q_table),
                "encoder": parts.encoder.describe(),
                "config": plain_config(cfg),
                "fingerprint": fingerprint,
                "episodes_done": done_count,
                "train_seconds": train_seconds + time.perf_counter() - t_start,
                **q_change.state(),
                "window": dict(window),
                "ended_once": ended_once.clone(),
                **loop.state_dict(),
            },
            save=save_checkpoint,  # this module's name (tests replace it)
        )

    bar = tqdm(
        total=total,
        initial=done_count,
        unit="ep",
        disable=not cfg.progress_bar,
        dynamic_ncols=True,
        mininterval=0.5,  # a log file (no tty) gets a line per refresh
    )
    # plain Python values: a DictConfig attribute costs ~0.1 ms, too much for every tick
    eps_start, eps_end = float(parts.eps_start), float(a.eps_end)
    log_every, ckpt_every = int(cfg.log_every), int(cfg.checkpoint_every)
    eval_every, eval_n = int(cfg.get("eval_every", 0)), int(cfg.get("periodic_eval_episodes", 1))
    all_ended_once = bool(ended_once.all())
    t_start = t_log = time.perf_counter()
    steps_at_log = loop.env_steps
    with stop_on_signals() as stop, _finishing(writer):
        try:
            while done_count < total:
                if stop.signum is not None:
                    raise Interrupted(stop.signum)
                epsilon = epsilon_at(done_count, eps_start, eps_end, total)
                finished = loop.tick(epsilon)
                if finished is None:
                    continue
                k = min(len(finished.returns), total - done_count)
                rets, lens, outs = finished.returns[:k], finished.steps[:k], finished.outcomes[:k]
                episodes.write(done_count, rets, lens, outs)
                window["return"] += sum(rets)
                window["steps"] += sum(lens)
                window["n"] += len(rets)
                window["success"] += outs.count(SUCCESS)
                window["collision"] += outs.count(COLLISION)
                previous, done_count = done_count, done_count + len(rets)
                bar.update(len(rets))
                if not all_ended_once:
                    ended_once[finished.envs[:k]] = True
                    all_ended_once = bool(ended_once.all())

                if done_count // log_every > previous // log_every or done_count >= total:
                    now = time.perf_counter()
                    n = window["n"]
                    sps = (loop.env_steps - steps_at_log) / max(now - t_log, 1e-9)
                    drain_writes()
                    q_delta = q_change.measure()
                    point = {
                        "train/episode_return": window["return"] / n,
                        "train/episode_length": window["steps"] / n,
                        "train/success_rate": window["success"] / n,
                        "train/collision_rate": window["collision"] / n,
                        "train/q_delta": q_delta,
                        "train/epsilon": float(epsilon),
                        "perf/env_steps_per_s": sps,
                    }
                    if all_ended_once or done_count >= total:
                        tb.scalars(loop.env_steps, {**point, "train/episodes": done_count})
                    curves.write(done_count, point)
                    bar.set_postfix(
                        success=f"{window['success'] / n:.0%}", sps=f"{sps:,.0f}", refresh=False
                    )
                    window = dict.fromkeys(window, 0)
                    t_log, steps_at_log = now, loop.env_steps
                if eval_every and done_count // eval_every > previous // eval_every:
                    # greedy episodes on their own world and RNG: training's stream is untouched
                    t_eval = time.perf_counter()
                    ev = evaluate(cfg, table, episodes=eval_n)
                    tb.scalars(loop.env_steps, eval_point(ev))
                    spent = time.perf_counter() - t_eval
                    t_start, t_log = t_start + spent, t_log + spent  # not training time
                if done_count // ckpt_every > previous // ckpt_every:
                    checkpoint()
        except Interrupted:
            checkpoint()
            writer.wait()
            tb.close()
            bar.close()
            log.warning("interrupted at episode %d; checkpoint written to %s", done_count, run_dir)
            raise
        except (KeyboardInterrupt, NonFiniteQ):
            # mid-tick: the state is not consistent, so the last periodic checkpoint stays
            writer.wait(raise_error=False)
            episodes.flush()
            curves.flush()
            tb.close()
            bar.close()
            raise
        bar.close()
        train_seconds += time.perf_counter() - t_start
        t_start = time.perf_counter()  # checkpoint() adds the time since t_start
        checkpoint()
        writer.wait()
        episodes.close()
        curves.close()
        late_signal = stop.signum
    if late_signal is not None:  # arrived during the last tick: training is complete
        tb.close()
        log.warning("interrupted after training; checkpoint written to %s", run_dir)
        raise Interrupted(late_signal)

    result = evaluate(cfg, table, record_env=0)
    forget_eval_parts()  # they hold this run's table
    write_json(run_dir / ROUTE_JSON, result.pop("route"))
    result.update(
        {
            "train_seconds": train_seconds,
            "env_steps": loop.env_steps,
            "episodes": done_count,
            "agent": a.name,
            "env": cfg.env.name,
            "seed": int(cfg.seed),
        }
    )
    write_json(run_dir / EVAL_JSON, result)
    if timing is not None:  # not recorded: timing of this process
        timing["tick_seconds"] = loop.tick_seconds
    tb.hparams(
        {
            "env": cfg.env.name,
            "agent": a.name,
            "seed": int(cfg.seed),
            "alpha": float(a.alpha),
            "gamma": float(a.gamma),
            "eps_start": parts.eps_start,
            "eps_end": float(a.eps_end),
            "episodes": total,
            "num_envs": B,
            "reward": a.reward,
            "features": ",".join(a.features),
            "danger_source": a.danger_source,
            "blind_moves": a.blind_moves,
            "learn_guided": bool(a.learn_guided),
            "free_space": a.free_space,
        },
        {
            k: result[k] if result[k] is not None else math.nan
            for k in ("success_rate", "collision_rate", "mean_steps", "optimality_ratio")
        },
    )
    tb.close()
    if cfg.plots:
        from hybridq.records.plots import write_run_plots  # matplotlib is imported only here

        try:
            write_run_plots(run_dir)
        except Exception as exc:  # pictures must never fail a run whose records are written
            log.warning("plots not written: %s", exc)
    return result


def eval_point(result: dict) -> dict[str, float]:
    """The `eval/*` TensorBoard scalars of an evaluation (mean steps only if one succeeded)."""
    point = {
        "eval/success_rate": result["success_rate"],
        "eval/collision_rate": result["collision_rate"],
    }
    if result["mean_steps"] is not None:
        point["eval/mean_steps"] = result["mean_steps"]
    return point


def summary_lines(result: dict, run_dir: Path) -> list[str]:
    def fmt(v, spec):
        return "n/a" if v is None else format(v, spec)

    worlds = [s for s in result.get("per_scenario", []) if s["episodes"]]
    per_scenario = [
        f"  {s['scenario']}: success {s['success_rate']:.1%}, collision {s['collision_rate']:.1%}"
        f" ({s['episodes']} episodes)"
        for s in worlds
    ]
    if len(per_scenario) > 8:  # many worlds: the weakest, the rest is in eval.json
        worst = min(worlds, key=lambda s: s["success_rate"])
        below = sum(s["success_rate"] < 1 for s in worlds)
        per_scenario = [
            f"  {len(worlds)} worlds evaluated, {below} below 100% success; the weakest "
            f"{worst['scenario']}: {worst['success_rate']:.1%} (per world: eval.json)"
        ]
    return [
        f"trained {result['agent']} on {result['env']}: {result['episodes']} episodes, "
        f"{result['env_steps']:,} env steps in {result['train_seconds']:.1f} s "
        f"({result['env_steps'] / max(result['train_seconds'], 1e-9):,.0f} steps/s)",
        f"greedy eval over {result['eval_episodes']} episodes: success {result['success_rate']:.1%}"
        f", collision {result['collision_rate']:.1%}, timeout {result['timeout_rate']:.1%}",
        *per_scenario,
        f"successful episodes: mean steps {fmt(result['mean_steps'], '.1f')} vs optimal "
        f"{fmt(result['optimal_steps'], '.1f')} (ratio {fmt(result['optimality_ratio'], '.3f')})",
        f"records in {run_dir}",
    ]


def objective(result: dict, name: str) -> float:
    """The value main() returns for sweepers: higher is better."""
    if name == "success_rate":
        # ties on success broken by fewer steps (a small bonus that never outweighs 1 episode)
        steps = result["mean_steps"] or 0.0
        return result["success_rate"] - 1e-6 * steps
    value = result.get(name)
    return math.nan if value is None else float(value)


# --------------------------------------------------------------------------------------------
# Command line
# --------------------------------------------------------------------------------------------


def _override_key(override: str) -> str:
    key = override.split("=", 1)[0].lstrip("+~")
    return key.split("@", 1)[0]


def resumed_config(cfg: DictConfig, overrides: Sequence[str]) -> DictConfig:
    """The config of `resume=RUN_DIR` on the command line: the checkpoint's config, with the
    keys this command line overrides taken from `cfg` (so `resume=RUN_DIR` alone continues the
    run as it was started; an override of a `RUN_IDENTITY` key that disagrees with the
    checkpoint is then refused by `train`)."""
    saved = load_checkpoint(Path(cfg.resume))["config"]
    keys = [_override_key(o) for o in overrides]
    if any(k.split(".")[0] == "experiment" for k in keys):
        return cfg  # an experiment sets many keys: take the command line as composed
    try:
        merged = OmegaConf.merge(cfg, {k: v for k, v in saved.items() if k != "resume"})
        for key in keys:
            if key != "resume":
                OmegaConf.update(merged, key, OmegaConf.select(cfg, key), merge=False)
    except OmegaConfBaseException:
        return cfg  # an older or foreign config: let train() report what differs
    merged.resume = cfg.resume
    return merged


def _fail(exc: BaseException, code: int) -> None:
    """Print `error: ...` (one line) to stderr, record it in the run's log file, exit `code`."""
    message = one_line(exc)
    record = log.makeRecord(log.name, logging.ERROR, __file__, 0, message, None, None)
    for handler in logging.getLogger().handlers:  # the file only: stderr gets the line below
        if isinstance(handler, logging.FileHandler):
            handler.handle(record)
    print(f"error: {message}", file=sys.stderr)
    if HydraConfig.initialized() and HydraConfig.get().mode == RunMode.MULTIRUN:
        raise JobFailed(message)
    sys.exit(code)


@hydra.main(version_base="1.3", config_path=str(CONF_DIR), config_name="config")
def main(cfg: DictConfig) -> float:
    try:
        return _main(cfg)
    except Exception as exc:
        exc.raised_in_task = True  # cli() keeps the traceback of errors in the task (bugs)
        raise


def _from_launch_folder(path: str) -> str:
    """`path` made absolute against the folder the command was launched from (Hydra's original
    cwd): with `hydra.job.chdir=true` the task runs inside its run folder."""
    return str(Path(path) if Path(path).is_absolute() else Path(get_original_cwd()) / path)


def resolve_launch_paths(cfg: DictConfig) -> None:
    """Make the relative paths of `cfg` (`env.map`, `env.scen`, `resume`) absolute against the
    launch folder, in place. A map or scen that is no file there stays as given: a shipped name
    (`static8`, `movingai/arena.map.scen`), or a missing file that the map loader reports."""
    if cfg.get("resume"):
        cfg.resume = _from_launch_folder(cfg.resume)
    env = cfg.env
    for key in ("map", "scen"):
        value = env.get(key)
        if isinstance(value, str) and value not in ("", "???"):
            candidate = Path(_from_launch_folder(value))
            if candidate.is_file():
                env[key] = str(candidate)


def resume_hint(run_dir: Path) -> str:
    """The command that continues the run in `run_dir`, quoted for the shell and, where the
    path holds characters of Hydra's override grammar (quotes, commas, brackets ...), for Hydra."""
    path = str(run_dir)
    value = path if re.fullmatch(r"[\w./+@%:~ -]*", path) else _hydra_quoted(path)
    return f"python -m hybridq.train {shlex.quote(f'resume={value}')}"


def _main(cfg: DictConfig) -> float:
    resolve_launch_paths(cfg)
    run_dir = Path(HydraConfig.get().runtime.output_dir)
    try:
        if cfg.resume:
            run_dir = run_folder_of(cfg.resume)
            cfg.resume = str(run_dir)
            cfg = resumed_config(cfg, HydraConfig.get().overrides.task)
            resolve_launch_paths(cfg)  # a saved config's paths are relative to its launch folder
        result = train(cfg, run_dir)
    except RunFolderUnwritable as exc:
        if (run_dir / CHECKPOINT).is_file():
            exc = f"{exc}; its last checkpoint is intact: fix that, then {resume_hint(run_dir)}"
        _fail(exc, EXIT_USER_ERROR)
    except USER_ERRORS as exc:
        _fail(exc, EXIT_USER_ERROR)
    except NonFiniteQ as exc:
        _fail(exc, EXIT_NON_FINITE)
    except KeyboardInterrupt as exc:
        signum = getattr(exc, "signum", signal.SIGINT)
        if (run_dir / CHECKPOINT).is_file():
            hint = f"resume with: {resume_hint(run_dir)}"
        else:
            hint = "no checkpoint was written yet; start the run again"
        print(f"interrupted ({signal.Signals(signum).name}); {hint}", file=sys.stderr)
        sys.exit(128 + signum)
    for line in summary_lines(result, run_dir):
        print(line)
    return objective(result, cfg.objective)


def hydra_error_line(exc: BaseException) -> str:
    """One line for an error Hydra raised while composing the config."""
    if isinstance(exc, MissingConfigException) and exc.options is not None:
        head = str(exc).splitlines()[0].removeprefix("In 'config': ")
        group = (exc.missing_cfg_file or "").rsplit("/", 1)[0]
        options = [o for o in exc.options if not o.endswith("_schema")]
        return f"{head} (available {group} options: {', '.join(options)})"
    if isinstance(exc, OverrideParseException):
        return f"cannot parse override {exc.override!r}: {one_line(exc.message)}"
    if isinstance(exc, MissingConfigException):
        return one_line(exc)
    head = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
    cause = exc.__cause__ if isinstance(exc.__cause__, OmegaConfBaseException) else None
    if cause is None and isinstance(exc, OmegaConfBaseException):
        cause, head = exc, ""
    if cause is None:
        return one_line(exc)
    msg = (getattr(cause, "msg", None) or str(cause)).splitlines()[0]
    line = f"{head.rstrip('.')}: {msg}" if head else msg
    schema = getattr(cause, "object_type", None)
    if isinstance(cause, ConfigKeyError | ConfigAttributeError) and is_dataclass(schema):
        line += f" (keys of {schema.__name__}: {', '.join(f.name for f in fields(schema))})"
    return line


def _raise_interrupted(signum: int, frame: object) -> None:
    raise Interrupted(signum)


def _override_value(argv: Sequence[str], key: str) -> str | None:
    """The value the command line gives `key`, as Hydra parses it (quotes removed); None if
    absent or not a plain string."""
    from hydra.core.override_parser.overrides_parser import OverridesParser

    values = [a for a in argv if a.startswith(f"{key}=")]
    if not values:
        return None
    try:
        value = OverridesParser.create().parse_override(values[-1]).value()
    except Exception:  # bad syntax: Hydra reports it when it composes
        return None
    return value if isinstance(value, str) else None


def _hydra_quoted(text: str) -> str:
    """`text` as a quoted Hydra override value (spaces, commas, brackets stay literal)."""
    return "'" + text.replace("\\", "\\\\").replace("'", "\\'") + "'"


def prepare_argv(argv: list[str]) -> list[str]:
    """The command line Hydra gets, and the run folder taken before Hydra writes into it.

    `resume=RUN` without `hydra.run.dir`: the run's own folder becomes the Hydra run folder (so
    the log goes to RUN/train.log and no new outputs/DATE/TIME/ appears) and `.hydra/` is not
    rewritten (it keeps the config the run was started with). A single run with a fixed
    `hydra.run.dir` locks that folder here, before Hydra rewrites its `.hydra/` and log: a
    second run on a busy folder is refused before touching it. Raises the errors of
    `lock_run_folder` (`RunFolderBusy`, `RunFolderUnwritable`).
    """
    if any(a.startswith("-") for a in argv):  # -m, --help, --cfg ...: Hydra decides
        return argv
    run_dir, resume = _override_value(argv, "hydra.run.dir"), _override_value(argv, "resume")
    if resume and run_dir is None:
        try:
            folder = run_folder_of(resume)
        except CheckpointError:
            return argv  # train() reports it
        argv = [*argv, f"hydra.run.dir={_hydra_quoted(str(folder))}", "hydra.output_subdir=null"]
        run_dir = str(folder)
    if run_dir is not None and "${" not in run_dir:
        lock_run_folder(Path(run_dir))
    return argv


def cli() -> None:
    """`python -m hybridq.train`: `main()`, with Hydra's composition errors (unknown config group
    option, wrong override key or type, bad override syntax) as one `error:` line and exit 2.

    Hydra prints such errors over several lines; with `HYDRA_FULL_ERROR=1` it raises them
    instead, which is what this sets (unless the user set it: then Hydra's full report stays).
    A run folder Hydra cannot create or write (read-only, a file in the way, /proc) is one
    `error:` line and exit 2 too; SIGTERM during startup or evaluation one `interrupted` line and
    exit 143. Errors raised after the task started (bugs) keep their traceback.
    """
    logging.raiseExceptions = False  # a log line an unwritable folder refuses: no traceback
    signal.signal(signal.SIGTERM, _raise_interrupted)  # training installs its own handler
    try:
        sys.argv[1:] = prepare_argv(sys.argv[1:])
    except (RunFolderBusy, RunFolderUnwritable) as exc:
        print(f"error: {one_line(exc)}", file=sys.stderr)
        sys.exit(EXIT_USER_ERROR)
    if os.environ.get("HYDRA_FULL_ERROR") == "1":
        main()
        return
    os.environ["HYDRA_FULL_ERROR"] = "1"
    try:
        main()
    except JobFailed as exc:  # the sweeper re-raises the first failed job after all jobs ran
        print(
            f"error: multirun: at least one job failed (first: {exc}); the other jobs ran: "
            "python -m hybridq.sweep MULTIRUN_DIR lists them",
            file=sys.stderr,
        )
        sys.exit(EXIT_USER_ERROR)
    except (HydraException, OmegaConfBaseException) as exc:
        if getattr(exc, "raised_in_task", False):
            raise
        print(f"error: {hydra_error_line(exc)}", file=sys.stderr)
        sys.exit(EXIT_USER_ERROR)
    except (OSError, ValueError) as exc:
        # Hydra creating the run folder, its log file (logging wraps that OSError in a
        # ValueError) or .hydra/: the folder cannot be written
        cause = exc if isinstance(exc, OSError) else exc.__cause__
        if getattr(exc, "raised_in_task", False) or not isinstance(cause, OSError):
            raise
        where = cause.filename or "the run folder"
        print(f"error: cannot write the run folder: {where}: {cause.strerror}", file=sys.stderr)
        sys.exit(EXIT_USER_ERROR)
    except KeyboardInterrupt as exc:  # before the task started: nothing was written
        signum = getattr(exc, "signum", signal.SIGINT)
        print(f"interrupted ({signal.Signals(signum).name}) during startup", file=sys.stderr)
        sys.exit(128 + signum)
    finally:
        os.environ.pop("HYDRA_FULL_ERROR", None)


if __name__ == "__main__":
    cli()
