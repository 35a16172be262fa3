"""Hyperparameter search with Optuna (extra `tune`): `hybridq-tune SPACE.yaml [--trials N]`.

    hybridq-tune hybrid --trials 20       # conf/tune/hybrid.yaml (shipped), or a file's path
    hybridq-tune hybrid --trials 20 agent.episodes=1000   # more overrides for every trial
    optuna-dashboard sqlite:///outputs/tune/hybrid-dynamic35/study.db   # the live view

A search space (`conf/tune/*.yaml`) names the study, the overrides every trial trains with and
the parameters to search (module `load_space`). Each trial is one `train()` run in this process
(the library call behind `hybridq-train`), in `outputs/tune/STUDY/trial-NNNN/`, with the run's
usual records; its value is train's `objective` (success rate minus 1e-6 x mean steps by
default) of the final greedy evaluation.

- The study lives in SQLite, `outputs/tune/STUDY/study.db`: running the same command again
  continues it until it holds `--trials` finished (complete or pruned) trials, and several
  processes (or SLURM jobs on one file system) started with the same command share it, each
  running trials.
- TPE samples by default (`sampler:`); trials are pruned on train's periodic greedy evaluations
  (`eval_every`; `pruner:`, the median rule by default): a pruned run stops at that evaluation.
- A trial stopped by Ctrl-C or SIGTERM writes its checkpoint; one whose process was killed
  stops sending Optuna's heartbeat and is failed after `--heartbeat` x 3 seconds. Either way
  the study queues it again with the same parameters, and that trial continues the killed
  run from its checkpoint (`resume=`), ending as the uninterrupted run would have.
- At the end: the best trial, its overrides as a `hybridq-train` command, and the parameter
  importances (Optuna's default evaluator) in `importance.png`, all in `summary.txt`.
"""

from __future__ import annotations

import argparse
import fcntl
import logging
import os
import shlex
import signal
import socket
import sys
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from hybridq.conf import CONF_DIR
from hybridq.config.schema import ConfigError

log = logging.getLogger("hybridq.tune")

OUTPUT_ROOT = Path("outputs") / "tune"
STUDY_DB = "study.db"
SUMMARY = "summary.txt"
IMPORTANCE_PNG = "importance.png"
# what every trial adds to the space's overrides: no progress bar, no pictures (a trial's
# records are read through the study; `hybridq-plot RUN_DIR` draws one afterwards)
TRIAL_OVERRIDES = ("progress_bar=false", "plots=false")
# objectives where lower is better (train's `objective` names; the others are maximised)
MINIMIZED = ("collision_rate", "timeout_rate", "mean_steps", "optimality_ratio")
SAMPLERS = ("tpe", "random")
PRUNERS = ("median", "percentile", "hyperband", "none")
PARAM_TYPES = ("float", "int", "categorical")


class SpaceError(ValueError):
    """A search-space file that cannot be used; the message names the file and the key."""


@dataclass
class Param:
    """One searched override: `key` (a train config key), its type and range or choices."""

    key: str
    type: str
    low: float | None = None
    high: float | None = None
    log: bool = False
    step: float | None = None
    choices: list[Any] = field(default_factory=list)

    def suggest(self, trial: Any) -> Any:
        if self.type == "float":
            return trial.suggest_float(self.key, self.low, self.high, log=self.log, step=self.step)
        if self.type == "int":
            step = 1 if self.step is None else int(self.step)
            return trial.suggest_int(
                self.key, int(self.low), int(self.high), log=self.log, step=step
            )
        return trial.suggest_categorical(self.key, self.choices)

    def example(self) -> Any:
        """A value in the space (its low end or first choice), to check the key against the
        config before any trial runs."""
        if self.type == "categorical":
            return self.choices[0]
        return int(self.low) if self.type == "int" else float(self.low)


@dataclass
class Space:
    """A search-space file (`conf/tune/*.yaml`)."""

    path: Path
    study: str
    overrides: list[str]
    params: list[Param]
    sampler: dict[str, Any]
    pruner: dict[str, Any]


def space_path(name: str | Path) -> Path:
    """A search-space file: the path given or, where none is there, a shipped space by name
    (`hybrid` -> `conf/tune/hybrid.yaml` of the installed package)."""
    path = Path(name)
    shipped = CONF_DIR / "tune" / f"{path.name.removesuffix('.yaml')}.yaml"
    return shipped if not path.exists() and path.parent == Path(".") and shipped.is_file() else path


def load_space(path: str | Path) -> Space:
    """Read a search space; raise `SpaceError` naming the file and key on a bad one.

    study: NAME                       # outputs/tune/NAME/ (study.db, trial-NNNN/, summary)
    overrides: [env=dynamic35, ...]   # every trial's train overrides
    sampler: {name: tpe, ...}         # tpe | random, with the sampler's keyword arguments
    pruner: {name: median, ...}       # median | percentile | hyperband | none, likewise
    params:                           # train config key: its distribution
      agent.alpha: {type: float, low: 0.02, high: 1.0, log: true}
      agent.danger_threshold: {type: int, low: 1, high: 3}
      agent.learn_guided: {type: categorical, choices: [true, false]}
    """
    path = space_path(path)
    try:
        data = yaml.safe_load(path.read_text())
    except OSError as exc:
        raise SpaceError(f"{path}: {exc.strerror}") from None
    except yaml.YAMLError as exc:
        raise SpaceError(f"{path}: not valid YAML: {' '.join(str(exc).split())}") from None
    if not isinstance(data, dict):
        raise SpaceError(f"{path}: expected a mapping with study, overrides and params")
    unknown = sorted(set(data) - {"study", "overrides", "params", "sampler", "pruner"})
    if unknown:
        raise SpaceError(f"{path}: unknown key(s) {', '.join(unknown)}")
    study = data.get("study")
    if not isinstance(study, str) or not study or "/" in study:
        raise SpaceError(f"{path}: study must be a name (no '/'), got {study!r}")
    overrides = data.get("overrides") or []
    if not isinstance(overrides, list) or not all(isinstance(o, str) for o in overrides):
        raise SpaceError(f"{path}: overrides must be a list of key=value strings")
    raw = data.get("params")
    if not isinstance(raw, dict) or not raw:
        raise SpaceError(f"{path}: params must map config keys to distributions")
    params = [_param(path, str(k), v) for k, v in raw.items()]
    sampler = _named(path, "sampler", data.get("sampler") or {"name": "tpe"}, SAMPLERS)
    pruner = _named(path, "pruner", data.get("pruner") or {"name": "median"}, PRUNERS)
    return Space(path, study, list(overrides), params, sampler, pruner)


def _param(path: Path, key: str, spec: Any) -> Param:
    where = f"{path}: params.{key}"
    if not isinstance(spec, dict) or spec.get("type") not in PARAM_TYPES:
        raise SpaceError(f"{where}: needs type: {' | '.join(PARAM_TYPES)}")
    kind = spec["type"]
    allowed = (
        {"type", "choices"} if kind == "categorical" else {"type", "low", "high", "log", "step"}
    )
    extra = sorted(set(spec) - allowed)
    if extra:
        raise SpaceError(f"{where}: unknown key(s) {', '.join(extra)} for type {kind}")
    if kind == "categorical":
        choices = spec.get("choices")
        if not isinstance(choices, list) or not choices:
            raise SpaceError(f"{where}: choices must be a non-empty list")
        return Param(key, kind, choices=choices)
    low, high = spec.get("low"), spec.get("high")
    if not all(isinstance(v, int | float) and not isinstance(v, bool) for v in (low, high)):
        raise SpaceError(f"{where}: low and high must be numbers")
    if not low < high:
        raise SpaceError(f"{where}: low ({low}) must be below high ({high})")
    if spec.get("log") and low <= 0:
        raise SpaceError(f"{where}: log needs low > 0")
    return Param(key, kind, low, high, bool(spec.get("log", False)), spec.get("step"))


def _named(path: Path, key: str, spec: Any, names: tuple[str, ...]) -> dict[str, Any]:
    if isinstance(spec, str):
        spec = {"name": spec}
    if not isinstance(spec, dict) or spec.get("name") not in names:
        raise SpaceError(f"{path}: {key}.name must be one of {', '.join(names)}")
    return dict(spec)


def _sampler(spec: dict[str, Any], seed: int | None):
    import optuna

    kwargs = {k: v for k, v in spec.items() if k != "name"}
    if seed is not None:
        kwargs["seed"] = seed
    cls = {"tpe": optuna.samplers.TPESampler, "random": optuna.samplers.RandomSampler}
    return cls[spec["name"]](**kwargs)


def _pruner(spec: dict[str, Any]):
    import optuna

    kwargs = {k: v for k, v in spec.items() if k != "name"}
    cls = {
        "median": optuna.pruners.MedianPruner,
        "percentile": optuna.pruners.PercentilePruner,
        "hyperband": optuna.pruners.HyperbandPruner,
        "none": optuna.pruners.NopPruner,
    }
    return cls[spec["name"]](**kwargs)


def trial_overrides(space: Space, params: dict[str, Any], extra: Sequence[str] = ()) -> list[str]:
    """A trial's train overrides: the space's, the command line's, then its parameters (floats
    written exactly: `repr`, the shortest text that reads back as the same number)."""
    return [*space.overrides, *extra, *(f"{k}={_value(v)}" for k, v in params.items())]


def _value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    return repr(v) if isinstance(v, float) else str(v)


def train_command(overrides: Sequence[str]) -> str:
    """The `hybridq-train` command line of these overrides, quoted for the shell; of a key set
    twice (the space's value, then the command line's) only the last, the one that applies."""
    last = {o.split("=", 1)[0]: k for k, o in enumerate(overrides)}
    kept = [o for k, o in enumerate(overrides) if last[o.split("=", 1)[0]] == k]
    return " ".join(["hybridq-train", *(shlex.quote(o) for o in kept)])


def check_space(space: Space, extra: Sequence[str]) -> str:
    """Compose and validate a trial's config (each parameter at its low end or first choice)
    before the study starts: an unknown key or a bad value is reported here, not by every
    trial. Returns the config's `objective`."""
    from hybridq.config.schema import compose_config, validate

    params = {p.key: p.example() for p in space.params}
    cfg = compose_config([*trial_overrides(space, params, extra), *TRIAL_OVERRIDES])
    validate(cfg)
    if not int(cfg.get("eval_every", 0)) and space.pruner["name"] != "none":
        log.warning("eval_every=0: no periodic evaluation, so no trial is pruned")
    return str(cfg.objective)


class _TrialLog:
    """The trial's `train.log` in its run folder, as a `hybridq-train` run has (hybridq's
    INFO lines; warnings also on stderr)."""

    def __init__(self, run_dir: Path) -> None:
        run_dir.mkdir(parents=True, exist_ok=True)
        self.handler = logging.FileHandler(run_dir / "train.log")
        self.handler.setFormatter(
            logging.Formatter("[%(asctime)s][%(name)s][%(levelname)s] %(message)s")
        )

    def __enter__(self) -> None:
        logging.getLogger("hybridq").addHandler(self.handler)

    def __exit__(self, *exc: object) -> None:
        logging.getLogger("hybridq").removeHandler(self.handler)
        self.handler.close()


class Objective:
    """Optuna's objective: one `train()` run per trial, reporting its periodic evaluations."""

    def __init__(self, space: Space, extra: Sequence[str], root: Path, objective: str) -> None:
        self.space, self.extra, self.root, self.objective = space, list(extra), root, objective

    def run_dir(self, trial: Any) -> Path:
        """The trial's run folder: its own, or that of the run it continues (a trial queued
        again after its run was interrupted or killed carries the folder in its user attrs)."""
        kept = trial.user_attrs.get("run_dir")
        return Path(kept) if kept else self.root / f"trial-{trial.number:04d}"

    def __call__(self, trial: Any) -> float:
        import optuna

        from hybridq.config.schema import compose_config
        from hybridq.records.run_folder import CHECKPOINT
        from hybridq.train import Interrupted, StopTraining, objective, train

        params = {p.key: p.suggest(trial) for p in self.space.params}
        overrides = trial_overrides(self.space, params, self.extra)
        run_dir = self.run_dir(trial)
        resume = (run_dir / CHECKPOINT).is_file()
        trial.set_user_attr("run_dir", str(run_dir))
        trial.set_user_attr("worker", f"{socket.gethostname()}:{os.getpid()}")
        trial.set_user_attr("train_command", train_command(overrides))
        cfg = compose_config(
            [*overrides, *TRIAL_OVERRIDES, *([f"resume={run_dir}"] if resume else [])]
        )

        def on_eval(episodes: int, env_steps: int, result: dict) -> None:
            trial.report(objective(result, self.objective), episodes)
            if trial.should_prune():
                raise StopTraining(f"pruned at episode {episodes}")

        try:
            with _TrialLog(run_dir):
                if resume:
                    log.info("trial %d continues %s from its checkpoint", trial.number, run_dir)
                result = train(cfg, run_dir, on_eval=on_eval)
        except StopTraining:
            raise optuna.TrialPruned() from None
        except Interrupted:
            trial.set_user_attr("interrupted", True)  # queued again by the next start
            raise
        for key in ("success_rate", "collision_rate", "mean_steps", "train_seconds"):
            trial.set_user_attr(key, result.get(key))
        return objective(result, self.objective)


def requeue_interrupted(study: Any) -> list[int]:
    """Queue again, with the same parameters and run folder, each trial stopped by a signal
    that no later trial continues; their numbers."""
    from optuna.trial import TrialState

    trials = study.get_trials(deepcopy=False)
    continued = {t.user_attrs.get("continues") for t in trials}
    out = []
    for t in trials:
        if (
            t.state == TrialState.FAIL
            and t.user_attrs.get("interrupted")
            and t.number not in continued
        ):
            study.enqueue_trial(
                t.params, user_attrs={"run_dir": t.user_attrs["run_dir"], "continues": t.number}
            )
            out.append(t.number)
    return out


def open_study(space: Space, storage_url: str, heartbeat: int, seed: int | None, direction: str):
    """The space's study in `storage_url` (created on first use), with Optuna's heartbeat:
    a trial whose process died is failed after 3 x `heartbeat` s and queued again."""
    import optuna
    from optuna.storages import RDBStorage, RetryHeartbeatStaleTrialCallback

    # the heartbeat and the retry callback are marked experimental (since Optuna 2.8)
    warnings.filterwarnings("ignore", category=optuna.exceptions.ExperimentalWarning)
    storage = RDBStorage(
        storage_url,
        engine_kwargs={"connect_args": {"timeout": 60}},  # SQLite: wait for the other writers
        heartbeat_interval=heartbeat,
        grace_period=3 * heartbeat,
        heartbeat_stale_trial_callback=RetryHeartbeatStaleTrialCallback(),
    )
    return optuna.create_study(
        storage=storage,
        study_name=space.study,
        sampler=_sampler(space.sampler, seed),
        pruner=_pruner(space.pruner),
        direction=direction,
        load_if_exists=True,
    )


def finished_trials(study: Any) -> int:
    from optuna.trial import TrialState

    return len(study.get_trials(deepcopy=False, states=(TrialState.COMPLETE, TrialState.PRUNED)))


def summary_lines(study: Any, root: Path) -> list[str]:
    """The best trial, its train command and the parameter importances (also drawn into
    `root/importance.png`)."""
    from optuna.trial import TrialState

    complete = study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,))
    pruned = study.get_trials(deepcopy=False, states=(TrialState.PRUNED,))
    lines = [f"study {study.study_name}: {len(complete)} complete, {len(pruned)} pruned trials"]
    if not complete:
        return [*lines, "no trial has completed yet"]
    best = study.best_trial
    attrs = best.user_attrs
    lines += [
        f"best trial {best.number}: objective {best.value:.6g} (success "
        f"{attrs.get('success_rate', float('nan')):.1%}, mean steps {attrs.get('mean_steps')})",
        *(f"  {k} = {_value(v)}" for k, v in best.params.items()),
        f"its run: {attrs.get('run_dir')}",
        f"train it again: {attrs.get('train_command')}",
    ]
    lines += _importance_lines(study, root, len(complete))
    return lines


def _importance_lines(study: Any, root: Path, complete: int) -> list[str]:
    if complete < 2 or len(study.best_trial.params) < 2:
        return ["parameter importance: needs 2 complete trials and 2 parameters"]
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import optuna
    from optuna.visualization.matplotlib import plot_param_importances

    try:
        importances = optuna.importance.get_param_importances(study)
        ax = plot_param_importances(study)
    except (RuntimeError, ValueError) as exc:  # e.g. every complete trial had the same value
        return [f"parameter importance: not computed ({exc})"]
    figure = ax.figure
    figure.tight_layout()
    figure.savefig(root / IMPORTANCE_PNG, dpi=100)
    plt.close(figure)
    return [
        "parameter importance: "
        + ", ".join(f"{k} {v:.2f}" for k, v in importances.items())
        + f" ({root / IMPORTANCE_PNG})"
    ]


def parse_args(argv: Sequence[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="hybridq-tune",
        description="Search train's hyperparameters with Optuna (a study in SQLite under "
        "outputs/tune/STUDY/; run the command again to continue it, or in several processes "
        "to share it).",
        epilog="Live view: optuna-dashboard sqlite:///outputs/tune/STUDY/study.db",
    )
    p.add_argument("space", type=Path, help="search space file, or a shipped one's name (hybrid)")
    p.add_argument("overrides", nargs="*", help="more train overrides (key=value) for every trial")
    p.add_argument("--trials", type=int, default=20, help="finished trials the study should hold")
    p.add_argument("--study", help="study name (default: the space's `study`)")
    p.add_argument(
        "--storage", help="Optuna storage URL (default: sqlite:///outputs/tune/STUDY/study.db)"
    )
    p.add_argument("--seed", type=int, help="sampler seed (give each sharing process its own)")
    p.add_argument(
        "--heartbeat", type=int, default=10, help="seconds between heartbeats (default 10)"
    )
    args = p.parse_intermixed_args(list(argv))  # overrides before or after the options
    if args.trials < 1:
        p.error("--trials must be >= 1")
    if args.heartbeat < 1:
        p.error("--heartbeat must be >= 1")
    return args


def tune(args: argparse.Namespace) -> list[str]:
    """Run (or continue) the study to `args.trials` finished trials; the summary lines."""
    import optuna
    from optuna.study import MaxTrialsCallback
    from optuna.trial import TrialState

    space = load_space(args.space)
    if args.study:
        space.study = args.study
    root = (OUTPUT_ROOT / space.study).absolute()
    objective_name = check_space(space, args.overrides)
    direction = "minimize" if objective_name in MINIMIZED else "maximize"
    root.mkdir(parents=True, exist_ok=True)
    storage = args.storage or f"sqlite:///{root / STUDY_DB}"
    with open(root / f"{STUDY_DB}.lock", "w") as lock:
        # processes started together would race to create the tables (SQLite's
        # `UNIQUE constraint failed: alembic_version`): one at a time, until the study exists
        fcntl.flock(lock, fcntl.LOCK_EX)
        study = open_study(space, storage, args.heartbeat, args.seed, direction)
    for number in requeue_interrupted(study):
        log.warning(
            "trial %d was interrupted: queued again, to continue from its checkpoint", number
        )
    todo = args.trials - finished_trials(study)
    if todo > 0:
        study.optimize(
            Objective(space, args.overrides, root, objective_name),
            n_trials=todo,
            callbacks=[
                MaxTrialsCallback(args.trials, states=(TrialState.COMPLETE, TrialState.PRUNED))
            ],
            catch=(),
        )
    else:
        optuna.logging.get_logger("optuna").info(
            "the study holds %d finished trials already", args.trials
        )
    lines = summary_lines(study, root)
    (root / SUMMARY).write_text("\n".join(lines) + "\n")
    return lines


def main(argv: Sequence[str] | None = None) -> None:
    args = parse_args(sys.argv[1:] if argv is None else argv)
    try:
        import optuna  # noqa: F401
    except ImportError:
        print("error: hybridq-tune needs Optuna: pip install 'hybridq[tune]'", file=sys.stderr)
        sys.exit(2)
    handler = logging.StreamHandler()
    handler.setLevel(logging.WARNING)
    logging.getLogger("hybridq").addHandler(handler)
    logging.getLogger("hybridq").setLevel(logging.INFO)  # INFO goes to each trial's train.log
    from hydra.errors import HydraException
    from omegaconf.errors import OmegaConfBaseException

    from hybridq.records.error_lines import hydra_error_line, one_line
    from hybridq.train import Interrupted, user_errors

    def stop(signum: int, frame: object) -> None:  # SIGTERM as Ctrl-C (train installs its own)
        raise Interrupted(signum)

    signal.signal(signal.SIGTERM, stop)
    try:
        lines = tune(args)
    except (HydraException, OmegaConfBaseException) as exc:
        print(f"error: {args.space}: {hydra_error_line(exc)}", file=sys.stderr)
        sys.exit(2)
    except (SpaceError, ConfigError, *user_errors()) as exc:
        print(f"error: {one_line(exc)}", file=sys.stderr)
        sys.exit(2)
    except KeyboardInterrupt as exc:
        signum = getattr(exc, "signum", signal.SIGINT)
        print(
            f"interrupted ({signal.Signals(signum).name}); run the same command to continue "
            "(the stopped trial continues from its checkpoint)",
            file=sys.stderr,
        )
        sys.exit(128 + signum)
    for line in lines:
        print(line)


if __name__ == "__main__":
    main()
