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
  `checkpoint_every` episodes (at most one per `checkpoint_min_seconds` of training), so a run
  killed at any instant (even SIGKILL) can be resumed and ends exactly as an uninterrupted run
  with the same seed would have.
- Ctrl-C (SIGINT) or SIGTERM stops at the next tick boundary, writes a checkpoint, flushes the
  records and exits with 130 (143 for SIGTERM); a second Ctrl-C stops at once, keeping the last
  periodic checkpoint.
- A Q-value that becomes inf or NaN stops training (exit 3) with the state, action, tick and
  episode where it happened; the last checkpoint (all finite) is kept.
- The run folder is locked (`records.run_folder.lock_run_folder`) for the whole run, resume
  included: a second run on it is refused at once. A write into it that fails (read-only, full
  disk, a file in the way) is one `error:` line, exit 2, with the resume command when a
  checkpoint exists.
- In a multirun a failed job raises `JobFailed` instead of exiting, so the next jobs still run.

The parts `train` puts together: the tick in `learning.loop` (`TrainLoop`), resuming and
checkpoints in `records.checkpoints`, the records written while training (and the counters
behind them) in `records.train_records`, greedy evaluation in `hybridq.evaluate`.
"""

from __future__ import annotations

import errno
import gc
import logging
import math
import os
import re
import shlex
import signal
import sys
import threading
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING

import hydra
from hydra.core.hydra_config import HydraConfig
from hydra.core.object_type import ObjectType
from hydra.errors import HydraException
from hydra.types import RunMode
from hydra.utils import get_original_cwd
from omegaconf import DictConfig
from omegaconf.errors import OmegaConfBaseException

from hybridq.conf import CONF_DIR
from hybridq.config.schema import (
    PERIODIC_EVAL_SEED_OFFSET,
    ConfigError,
    check_bool_overrides,
    validate,
)
from hybridq.records.error_lines import hydra_error_line, one_line
from hybridq.records.run_folder import (
    CHECKPOINT,
    CheckpointError,
    RunFolderBusy,
    RunFolderUnwritable,
    lock_run_folder,
    run_folder_of,
    unlock_run_folder,
    write_error,
)

# The training machinery (and with it torch, 1.2 s, and numpy) is imported by the functions that
# run training, not here: `--help`, a wrong override and a busy run folder are answered without.
if TYPE_CHECKING:
    from hybridq.config.build import Components
    from hybridq.records.checkpoints import Checkpointer
    from hybridq.records.plots import FigureChild
    from hybridq.records.train_records import TrainProgress, TrainRecords

log = logging.getLogger("hybridq.train")


def user_errors() -> tuple[type[Exception], ...]:
    """The errors that mean bad input (a map, a config value, a checkpoint, a busy or unwritable
    run folder, a table too large): one `error:` line and exit 2, not a traceback."""
    from hybridq.learning.qtable import TableTooLarge
    from hybridq.maps.scenario import MapError
    from hybridq.planning.astar import GoalUnreachable

    return (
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


class JobFailed(RuntimeError):
    """A multirun job that stopped on an error (already printed and logged): raised instead of
    exiting, so that Hydra records the failure and starts the next job."""


class StopTraining(Exception):
    """Raised by `train`'s `on_eval` hook to end training at that evaluation (a pruned tuning
    trial): a checkpoint of now is written and the records are flushed, as on a signal."""


class Interrupted(KeyboardInterrupt):
    """SIGINT or SIGTERM: training stopped at a tick boundary after writing a checkpoint."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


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


def _build(cfg: DictConfig) -> Components:
    from hybridq.config.build import build
    from hybridq.planning.astar import GoalUnreachable

    try:
        return build(cfg)
    except GoalUnreachable as exc:
        raise GoalUnreachable(f"env {cfg.env.name} (map {cfg.env.map}): {exc}") from None


def check_rising_epsilon(eps_start: float, eps_end: float) -> None:
    """Warn (legal, but likely a slip) when epsilon would rise over training."""
    if eps_end > eps_start:
        log.warning(
            "agent.eps_end=%g is above agent.eps_start=%g: exploration rises during training",
            eps_end, eps_start,
        )  # fmt: skip


def train(
    cfg: DictConfig,
    run_dir: Path,
    *,
    on_eval: Callable[[int, int, dict], None] | None = None,
) -> dict:
    """Train per `cfg`, write the run's records into `run_dir`, return the eval metrics.

    With `cfg.resume` (a run folder or its `q_table.pt`), continue from its checkpoint; `cfg`
    must match the checkpoint's config in `records.checkpoints.RUN_IDENTITY`. Raises one of
    `user_errors()` for bad input before anything is written to `run_dir` (`RunFolderBusy` if
    another process trains there: the folder is locked for the whole run),
    `RunFolderUnwritable` if a write into it fails (the last checkpoint stays whole),
    `NonFiniteQ` if a Q-value becomes inf/NaN, and `KeyboardInterrupt` (`Interrupted` after a
    clean stop with a checkpoint) on Ctrl-C.
    `on_eval`, if given, is called after each periodic evaluation with (episodes done, env steps,
    its result); raising `StopTraining` there ends training at that point (`hybridq.tune`).
    """
    from hybridq.records.checkpoints import warn_edited_hydra_config
    from hybridq.records.run_files import load_checkpoint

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
    child = _figure_child(cfg)
    try:
        return _train_locked(cfg, run_dir, ckpt, on_eval, child)
    except OSError as exc:
        if exc.errno not in WRITE_ERRNOS:
            raise
        raise write_error(exc, run_dir) from exc
    finally:
        if child is not None:
            child.close()
        unlock_run_folder(run_dir)


def _train_locked(
    cfg: DictConfig,
    run_dir: Path,
    ckpt: dict | None,
    on_eval: Callable[[int, int, dict], None] | None,
    child: FigureChild | None,
) -> dict:
    """`train` once the run folder is locked and the checkpoint (if resuming) is loaded: build
    the parts, resume, then the loop (act, step, learn; record; periodic evaluation; checkpoint),
    then the final evaluation and plots."""
    import torch

    from hybridq.evaluate import evaluate, forget_eval_parts
    from hybridq.learning.fused_greedy import load_kernel
    from hybridq.learning.loop import TrainLoop
    from hybridq.learning.qlog import TableWatch
    from hybridq.learning.qtable import epsilon_at
    from hybridq.records.checkpoints import Checkpointer, CheckpointSpacing
    from hybridq.records.train_records import TrainProgress, TrainRecords, run_hparams
    from hybridq.world.kernels import compile_notice

    torch.set_num_threads(int(cfg.num_threads))
    parts = _build(cfg)  # (no kernel runs here: generating, planning and baking log their own)
    _check_evaluations_fit(cfg, parts)
    eps_start, eps_end = float(parts.eps_start), float(cfg.agent.eps_end)
    check_rising_epsilon(eps_start, eps_end)
    with compile_notice(log.info):
        loop = TrainLoop(cfg, parts, track_writes=True)
        if loop.fused is not None:  # the evaluations' kernel too, before the progress bar
            periodic = int(cfg.get("periodic_eval_episodes", 1)) if cfg.get("eval_every") else 0
            sizes = [int(cfg.eval_episodes)] + [periodic] * (periodic > 0)
            load_kernel(parts.world, parts.agent, parts.rewards, sizes)
        table_writes = TableWatch.fresh(loop.writes, parts.table.values)
    progress = TrainProgress(int(cfg.agent.episodes), loop.world.num_envs, table_writes)
    checkpoints = Checkpointer(run_dir, cfg, parts, loop, progress)
    if ckpt is not None:
        checkpoints.restore(ckpt, run_folder_of(cfg.resume))
    _log_run_size(cfg, parts)
    # Everything is validated and built: from here on the run folder gets records.
    records = TrainRecords(
        run_dir, progress, resuming=ckpt is not None, env_steps=loop.env_steps,
        progress_bar=bool(cfg.progress_bar),
    )  # fmt: skip
    # plain Python values: a DictConfig attribute is too slow to read on every tick
    total, log_every, ckpt_every = progress.total, int(cfg.log_every), int(cfg.checkpoint_every)
    eval_every, eval_n = int(cfg.get("eval_every", 0)), int(cfg.get("periodic_eval_episodes", 1))
    # the periodic evaluations pick the kept table: their mover phases are not the final one's
    periodic_seed = int(cfg.seed) + PERIODIC_EVAL_SEED_OFFSET
    keep_best, settle = bool(cfg.get("keep_best", False)), int(cfg.get("settle_evals", 0))
    best = progress.best
    sink, done = records.episode_sink, progress.done
    # epsilon follows the episodes done, which change only on a tick where some ended
    epsilon = epsilon_at(progress.episodes, eps_start, eps_end, total)
    _collect_before_loop()
    progress.clock.start()
    # (a config saved before the key existed checkpoints every checkpoint_every episodes)
    spacing = CheckpointSpacing(cfg.get("checkpoint_min_seconds", 0.0), progress.clock.seconds())
    with stop_on_signals() as stop, _ending_early(checkpoints, records):
        while not done:
            if stop.signum is not None:
                raise Interrupted(stop.signum)
            ended = loop.tick_into(epsilon, sink)  # act, step, learn
            if not ended:
                continue
            before, now = records.add_ended(ended)
            done = now >= total
            if now // log_every > before // log_every or done:
                records.log_point(loop.env_steps, epsilon)
            if eval_every and now // eval_every > before // eval_every:
                with progress.clock.paused():  # own world and RNG: training's stream untouched
                    point = evaluate(
                        cfg, parts.table, episodes=eval_n, seed=periodic_seed, planned=parts
                    )
                    records.eval_point(loop.env_steps, point)
                    if keep_best or settle:
                        best.offer(point, parts.table.values, now)
                    if on_eval is not None:
                        on_eval(now, loop.env_steps, point)
                if not done and best.settled(settle):
                    progress.stopped = (
                        f"settled: {settle} periodic evaluations in a row did not beat the "
                        f"perfect one after episode {best.episode}"
                    )
                    done = True
            if (
                now // ckpt_every > before // ckpt_every
                and not done  # (at the end: the final one, just below)
                and spacing.due(progress.clock.seconds())
            ):
                checkpoints.save(records)
            epsilon = epsilon_at(now, eps_start, eps_end, total)
        progress.clock.stop()
        kept = _keep_best(parts, progress, keep_best)
        checkpoints.save(records)
        checkpoints.wait()
        records.end_training()
        late_signal = stop.signum
    if late_signal is not None:  # arrived during the last tick: training is complete
        records.stop()
        log.warning("interrupted after training; checkpoint written to %s", run_dir)
        raise Interrupted(late_signal)

    result = evaluate(cfg, parts.table, record_env=0, planned=parts)
    forget_eval_parts()  # they hold this run's table
    result.update(
        train_seconds=progress.clock.seconds(), env_steps=loop.env_steps,
        episodes=progress.episodes, episodes_planned=progress.total,
        stopped=progress.stopped or "planned: agent.episodes were run",
        kept_episode=kept, agent=cfg.agent.name, env=cfg.env.name, seed=int(cfg.seed),
    )  # fmt: skip
    records.write_results(result, run_hparams(cfg, eps_start))
    if cfg.plots:
        _write_plots(run_dir, cfg, parts, child)
    return result


def _keep_best(parts: Components, progress: TrainProgress, keep: bool) -> int | None:
    """With `keep` (`keep_best`), put the best periodic evaluation's table back as the run's;
    the episode it was taken at (None: the last table). The log says why training ended and
    which table the run kept."""
    best = progress.best
    ended = progress.stopped or f"planned: all {progress.total} episodes"
    if not keep or best.values is None:
        log.info("trained %d episodes (%s); kept the last table", progress.episodes, ended)
        return None
    parts.table.values.copy_(best.values)
    progress.table_writes.replaced()
    success, collisions, _steps = best.score
    log.info(
        "trained %d episodes (%s); kept the table of episode %d (periodic evaluation: "
        "success %.1f%%, collisions %.1f%%)",
        progress.episodes, ended, best.episode, 100 * success, -100 * collisions,
    )  # fmt: skip
    return best.episode


def _check_evaluations_fit(cfg: DictConfig, parts: Components) -> None:
    """The evaluations' worlds (`eval_episodes`, `periodic_eval_episodes` envs) checked against
    the memory before training, not after it."""
    from hybridq.config.build import check_memory

    check_memory(parts.scenarios, int(cfg.eval_episodes), envs_key="eval_episodes")
    if cfg.get("eval_every", 0):
        n = int(cfg.get("periodic_eval_episodes", 1))
        check_memory(parts.scenarios, n, envs_key="periodic_eval_episodes")


def _log_run_size(cfg: DictConfig, parts: Components) -> None:
    log.info(
        "%s on %s: %d envs, %d states x %d actions, Q-table %.1f MiB",
        cfg.agent.name, cfg.env.name, parts.world.num_envs, parts.encoder.num_states,
        parts.world.num_actions, parts.table.nbytes / 2**20,
    )  # fmt: skip


@contextmanager
def _ending_early(checkpoints: Checkpointer, records: TrainRecords) -> Iterator[None]:
    """How the training loop ends early. A clean stop (`Interrupted`, at a tick boundary) writes
    a checkpoint of now; a stop mid-tick (a second Ctrl-C, `NonFiniteQ`) keeps the last periodic
    one, its state not being consistent. Either way the records are flushed, and on any way out
    a checkpoint still being written is waited for."""
    from hybridq.learning.loop import NonFiniteQ

    try:
        yield
    except (Interrupted, StopTraining) as exc:
        checkpoints.save(records)
        checkpoints.wait()
        records.stop()
        stopped = isinstance(exc, StopTraining)  # asked for: not a warning
        log.log(
            logging.INFO if stopped else logging.WARNING,
            "%s at episode %d; checkpoint written to %s",
            "stopped" if stopped else "interrupted", records.progress.episodes, records.run_dir,
        )  # fmt: skip
        raise
    except (KeyboardInterrupt, NonFiniteQ):
        checkpoints.wait(raise_error=False)
        records.stop()
        raise
    finally:
        checkpoints.wait(raise_error=False)


def single_threaded_blas() -> None:
    """numpy's BLAS on one thread (unless the user set it): hybridq does no BLAS work, and
    without that pool's thread the process has none when it forks its `FigureChild`. Called by
    the commands before numpy is imported; later it has no effect."""
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")


def _figure_child(cfg: DictConfig) -> FigureChild | None:
    """The process that draws half the run's figures (`FigureChild`), forked now, before the
    run starts threads; None without plots (matplotlib is imported only where there are)."""
    if not cfg.plots:
        return None
    from hybridq.records.plots import FigureChild

    return FigureChild.fork()


def _write_plots(
    run_dir: Path, cfg: DictConfig, parts: Components, child: FigureChild | None
) -> None:
    from hybridq.records.plots import write_run_plots

    try:  # the run's config and map as built: not read from the checkpoint, not built again
        write_run_plots(run_dir, config=cfg, parts=parts, child=child)
    except Exception as exc:  # pictures must never fail a run whose records are written
        log.warning("plots not written: %s", exc)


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


# The command line's collector state: the imports frozen (`_imports_out_of_gc`), and whether
# the first run still owes the full pass that `_collect_before_loop` makes.
_gc_state = {"frozen": False, "collect": False}


@contextmanager
def _imports_out_of_gc() -> Iterator[None]:
    """The training machinery's imports without the cyclic collector, then out of its reach for
    good (`gc.freeze`; refcounting still frees them): its full passes over torch's objects
    otherwise run during the imports, the kernels' loading and at exit. Pays: the collector
    takes 14-16 % of a default static35 or dynamic35 run's wall time without it, 3 % with it.
    Once per process, from the command line only
    (`train()` called from Python leaves the collector as it is)."""
    if _gc_state["frozen"] or not gc.isenabled():
        yield
        return
    gc.disable()
    try:
        yield
    finally:
        gc.freeze()
        gc.enable()
        _gc_state.update(frozen=True, collect=True)


def _collect_before_loop() -> None:
    """After `_imports_out_of_gc`: one full pass over what the run built, before the training
    loop's clock starts, not inside the loop (the collector's count since the freeze has it due
    within the first ticks)."""
    if _gc_state["collect"]:
        _gc_state["collect"] = False
        gc.collect()


def _main(cfg: DictConfig) -> float:
    with _imports_out_of_gc():
        from hybridq.learning.loop import NonFiniteQ
        from hybridq.records.checkpoints import resumed_config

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
    except user_errors() as exc:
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
    `lock_run_folder` (`RunFolderBusy`, `RunFolderUnwritable`), and `ConfigError` for a number
    given to a true/false key (`check_bool_overrides`).
    """
    check_bool_overrides([a for a in argv if not a.startswith("-")])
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


def _sets_hydra_mode(argv: Sequence[str]) -> bool:
    """Whether the command line may set `hydra.mode`: an override of it, an experiment (a
    `# @package _global_` file, which could) or another primary config (`--config-name`,
    `--config-dir`, `-cn` ...). No shipped config sets it."""
    if any(a.startswith(("--config", "-c")) for a in argv):
        return True
    keys = (a.split("=", 1)[0].lstrip("+~") for a in argv if "=" in a)
    return any(k.startswith(("hydra.mode", "experiment")) for k in keys)


@contextmanager
def _mode_from_flags(argv: Sequence[str]) -> Iterator[None]:
    """Hydra composes the whole config once only to read `hydra.mode` before composing it again
    for the run (~0.4 s of a short run's start-up here). Where nothing can set it, it is unset,
    and Hydra then runs or sweeps by `-m` exactly as after that compose: skip it."""
    from hydra._internal.hydra import Hydra

    original = getattr(Hydra, "get_mode", None)
    if original is None or _sets_hydra_mode(argv):
        yield
        return
    Hydra.get_mode = lambda self, config_name, overrides: None
    try:
        yield
    finally:
        Hydra.get_mode = original


HELP_FLAGS = ("--help", "-h", "--hydra-help")


@contextmanager
def _one_group_listing(argv: Sequence[str]) -> Iterator[None]:
    """Hydra's help lists the config groups through ~64 `get_group_options` calls, each of which
    deep-copies the whole config repository again (~1 s of `--help` here). The help's calls all
    ask for the primary search path (no config name, no overrides), so with a help flag those
    share one copy: the same listing, built once."""
    from hydra._internal.config_loader_impl import ConfigLoaderImpl

    original = getattr(ConfigLoaderImpl, "get_group_options", None)
    if original is None or not any(a in HELP_FLAGS for a in argv):
        yield
        return
    shared: dict[int, object] = {}

    def get_group_options(self, group_name, results_filter=ObjectType.CONFIG,
                          config_name=None, overrides=None):  # fmt: skip
        if config_name is not None or overrides:
            return original(self, group_name, results_filter, config_name, overrides)
        if id(self) not in shared:
            shared[id(self)] = self._parse_overrides_and_create_caching_repo(None, [])[1]
        return shared[id(self)].get_group_options(group_name, results_filter)

    ConfigLoaderImpl.get_group_options = get_group_options
    try:
        yield
    finally:
        ConfigLoaderImpl.get_group_options = original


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
    single_threaded_blas()
    try:
        sys.argv[1:] = prepare_argv(sys.argv[1:])
    except (RunFolderBusy, RunFolderUnwritable, ConfigError) as exc:
        print(f"error: {one_line(exc)}", file=sys.stderr)
        sys.exit(EXIT_USER_ERROR)
    if os.environ.get("HYDRA_FULL_ERROR") == "1":
        with _mode_from_flags(sys.argv[1:]), _one_group_listing(sys.argv[1:]):
            main()
        return
    os.environ["HYDRA_FULL_ERROR"] = "1"
    try:
        with _mode_from_flags(sys.argv[1:]), _one_group_listing(sys.argv[1:]):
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
