"""Greedy evaluation of a saved run: config and Q-table to the library's greedy episodes; eval.json.

`evaluate(cfg, table, ...)` builds the world, agent and rewards a config gives (kept between
training's periodic evaluations) and plays one greedy episode per env with
`hybridq.learning.greedy.run_greedy` (all at once, looping episodes cut; its docstring).

`python -m hybridq.evaluate RUN_DIR [--episodes N] [--seed S]` re-evaluates a saved run and
rewrites its `eval.json` (keeping the training fields); with env overrides it evaluates the
table on other worlds into `eval-NAME.json`.
"""

from __future__ import annotations

import argparse
import json
import shlex
import signal
import sys
from pathlib import Path

import torch
from hydra.errors import HydraException
from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

from hybridq.config.build import Components, build
from hybridq.config.schema import EVAL_SEED_OFFSET, ConfigError, check_seed, plain_config, validate
from hybridq.learning.greedy import run_greedy
from hybridq.learning.qtable import QTable, TableTooLarge
from hybridq.maps.scenario import MapError
from hybridq.planning.astar import GoalUnreachable
from hybridq.records.error_lines import hydra_error_line
from hybridq.records.run_files import (
    check_checkpoint_fits,
    load_checkpoint,
    scenario_fingerprint,
    write_json,
)
from hybridq.records.run_folder import (
    EVAL_JSON,
    CheckpointError,
    RunFolderBusy,
    finished_run,
    run_folder_of,
    write_error,
)

# EVAL_SEED_OFFSET (hybridq.config.schema): evaluation draws mover phases from its own stream
# eval.json fields that describe the run the checkpoint came from (kept from the old eval.json
# only when its labels match the checkpoint's: a checkpoint copied from another run gets its own)
RUN_LABELS = ("agent", "env", "seed")
TRAINING_FIELDS = ("train_seconds", "env_steps", "episodes")


# the last evaluations' built parts, each with its run_greedy optimal_memo (see _eval_parts)
_PARTS: dict[tuple, tuple[Components, dict]] = {}


def _eval_parts(
    cfg: DictConfig,
    n: int,
    seed: int,
    table: QTable,
    planned: Components | None = None,
    envs_key: str = "eval_episodes",
) -> tuple[Components, dict]:
    """`build(cfg, num_envs=n, seed=seed, table=table, planned=planned)`, reused for the same
    config, size, seed and table (training's periodic evaluations): the world's generator is
    seeded again, so the evaluation is the one a fresh build gives. The last two builds are kept
    (planning and baking are the slow part), each with its `run_greedy` optimal-steps memo."""
    key = (json.dumps(plain_config(cfg), sort_keys=True, default=str), n, seed, id(table))
    kept = _PARTS.get(key)
    if kept is None or kept[0].table is not table:
        parts = build(cfg, num_envs=n, seed=seed, table=table, planned=planned, envs_key=envs_key)
        while len(_PARTS) >= 2:
            _PARTS.pop(next(iter(_PARTS)))
        kept = _PARTS[key] = (parts, {})
    else:
        kept[0].world.seed(int(seed))
    return kept


def forget_eval_parts() -> None:
    """Drop the kept parts (and the tables they hold)."""
    _PARTS.clear()


def evaluate(
    cfg: DictConfig,
    table: QTable,
    *,
    episodes: int | None = None,
    seed: int | None = None,
    record_env: int | None = None,
    cut_loops: bool = True,
    planned: Components | None = None,
    envs_key: str = "eval_episodes",
) -> dict:
    """Run one greedy episode in each of `episodes` envs (default `cfg.eval_episodes`) built
    from `cfg` with `table`; returns the eval.json metrics (`hybridq.learning.greedy`).

    `seed` (default `cfg.seed + EVAL_SEED_OFFSET`) seeds the world's mover phases and the
    policy. With `record_env`, the result also holds that env's `route` (for the pictures).
    `cut_loops`: stop the episodes that loop (same results). `planned`: parts built from the
    same env config (training's), whose scenarios and plans are reused. `envs_key`: what sets
    the episodes, for a memory error.
    """
    n = int(episodes or cfg.eval_episodes)
    seed = cfg.seed + EVAL_SEED_OFFSET if seed is None else seed
    parts, optimal_memo = _eval_parts(cfg, n, seed, table, planned, envs_key)
    metrics = run_greedy(
        parts.world, parts.agent, parts.rewards, parts.scenarios,
        seed=seed, record_env=record_env, cut_loops=cut_loops, optimal_memo=optimal_memo,
    )  # fmt: skip
    return {"eval_episodes": n, "eval_seed": seed, **metrics}


def evaluation_route(
    run_dir: Path, *, episodes: int | None = None, seed: int | None = None
) -> list[dict]:
    """The route (`hybridq.learning.greedy`) of env 0 of a greedy evaluation of a saved run:
    with the defaults, the episode of the run's route.json (the evaluation after training)."""
    cfg, table = load_run(run_dir)
    return evaluate(cfg, table, episodes=episodes, seed=seed, record_env=0)["route"]


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"{value} is not allowed; must be >= 1")
    return value


def _seed(text: str) -> int:
    try:
        value = int(text)
        check_seed("--seed", value)
    except ValueError as exc:  # ConfigError is a ValueError
        raise argparse.ArgumentTypeError(
            str(exc) if isinstance(exc, ConfigError) else f"{text!r} is not an integer"
        ) from None
    return value


def load_run(run_dir: Path) -> tuple[DictConfig, QTable]:
    """The config and Q-table of a run folder, checked against what the config builds now.

    Raises `CheckpointError` for a missing, corrupt or mismatched checkpoint (another encoder,
    action set or map than its config now gives), and the config/map errors of `build`.
    """
    ckpt = load_checkpoint(run_dir)
    try:
        cfg = OmegaConf.create(ckpt["config"])
        validate(cfg)
    except (ValueError, KeyError, TypeError, OmegaConfBaseException) as exc:
        raise CheckpointError(f"{run_dir}: checkpoint's config is unusable ({exc})") from None
    values = ckpt["q_table"]
    table = QTable(*values.shape)
    table.values.copy_(values)
    parts = build(cfg, num_envs=1, table=table)
    check_checkpoint_fits(
        ckpt,
        parts.encoder,
        scenario_fingerprint(parts.scenarios),
        parts.world.num_actions,
        run_dir,
    )
    if not bool(torch.isfinite(table.values).all()):
        raise CheckpointError(f"{run_dir}: checkpoint's Q-table holds inf or NaN values")
    return cfg, table


def _raise_interrupt(signum: int, frame: object) -> None:
    raise KeyboardInterrupt(signum)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m hybridq.evaluate",
        description="Greedy evaluation of a saved run; rewrites RUN_DIR/eval.json.",
    )
    parser.add_argument(
        "run_dir", type=Path, help="a run folder containing q_table.pt, or that file"
    )
    parser.add_argument(
        "--episodes", type=_positive_int, default=None, help="greedy episodes (default: config)"
    )
    parser.add_argument("--seed", type=_seed, default=None, help="mover-phase seed for evaluation")
    parser.add_argument(
        "env_overrides",
        nargs="*",
        metavar="ENV_OVERRIDE",
        help="other worlds to evaluate the run's table on, as Hydra env overrides (env=dynamic35, "
        "or env=movingai env.map=PATH env.scen=PATH 'env.scen_lines=[0]' 'env.movers=[...]'); "
        "the result goes to RUN_DIR/eval-NAME.json, never over eval.json. Needs a "
        "position-free state (no `position` feature).",
    )
    args = parser.parse_intermixed_args(argv)  # options may follow the overrides
    # SIGTERM (a scheduler) as Ctrl-C: one line, exit 143, eval.json left as it was
    previous = signal.signal(signal.SIGTERM, _raise_interrupt)
    try:
        return _evaluate_run(args)
    except KeyboardInterrupt as exc:
        signum = exc.args[0] if exc.args and isinstance(exc.args[0], int) else signal.SIGINT
        print(
            f"interrupted ({signal.Signals(signum).name}); eval.json was not rewritten",
            file=sys.stderr,
        )
        return 128 + signum
    finally:
        signal.signal(signal.SIGTERM, previous)


def on_other_worlds(cfg: DictConfig, env_overrides: list[str], where: Path) -> DictConfig:
    """The run's config with its env replaced by the one `env_overrides` compose (`env=NAME`
    first, then `env.KEY=VALUE`s; without `env=`, the run's own env config is the base).
    Refuses (`ConfigError`) overrides of other keys and a state that depends on the map."""
    from hybridq.config.schema import compose_config, plain_config

    bad = [o for o in env_overrides if not o.lstrip("+~").startswith("env")]
    if bad:
        raise ConfigError(f"{bad[0]}: only env overrides (env=..., env.KEY=...) choose the worlds")
    if "position" in [str(f) for f in cfg.agent.features]:
        raise ConfigError(
            f"{where}: the table's state has the `position` feature, whose values mean cells of "
            "the training map: it cannot be used on other worlds (a position-free agent can)"
        )
    base = (
        [] if any(o.split("=", 1)[0] == "env" for o in env_overrides) else [f"env={cfg.env.name}"]
    )
    env = compose_config([*base, *env_overrides]).env
    other = OmegaConf.create(plain_config(cfg))
    other.env = OmegaConf.to_container(env, resolve=True, enum_to_str=True)
    validate(other)
    return other


def _world_name(env: DictConfig) -> str:
    """`eval-NAME.json`'s NAME: the env's name, with the Moving AI map's for env=movingai."""
    name = str(env.name)
    if name == "movingai" and env.get("map"):
        name += "-" + Path(str(env.map)).stem
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in name)


def _evaluate_run(args: argparse.Namespace) -> int:
    try:
        run_dir = run_folder_of(args.run_dir)
    except CheckpointError as exc:
        print(f"error: {' '.join(str(exc).split())}", file=sys.stderr)
        return 2
    what = "eval-NAME.json" if args.env_overrides else EVAL_JSON
    try:
        with finished_run(run_dir, what):
            return _evaluate_locked(args, run_dir)
    except RunFolderBusy as exc:
        print(f"error: {' '.join(str(exc).split())}", file=sys.stderr)
        return 2


def _evaluate_locked(args: argparse.Namespace, run_dir: Path) -> int:
    try:
        cfg, table = load_run(run_dir)
        if args.env_overrides:
            cfg = on_other_worlds(cfg, list(args.env_overrides), run_dir)
            check_same_encoding(cfg, table, run_dir)
        envs_key = "--episodes" if args.episodes else "eval_episodes"
        result = evaluate(cfg, table, episodes=args.episodes, seed=args.seed, envs_key=envs_key)
    except (CheckpointError, MapError, ConfigError, GoalUnreachable, TableTooLarge) as exc:
        print(f"error: {' '.join(str(exc).split())}", file=sys.stderr)
        return 2
    except (HydraException, OmegaConfBaseException) as exc:
        print(f"error: {hydra_error_line(exc)}", file=sys.stderr)
        return 2
    if args.env_overrides:
        return _write_other_worlds(run_dir, cfg, result)
    path = run_dir / EVAL_JSON
    try:
        previous = json.loads(path.read_text()) if path.exists() else {}
    except (OSError, ValueError):
        previous = {}  # unreadable: rewritten whole below
    if not isinstance(previous, dict):
        previous = {}
    labels = {"agent": cfg.agent.name, "env": cfg.env.name, "seed": int(cfg.seed)}
    if any(k in previous and previous[k] != v for k, v in labels.items()):
        # the old eval.json is of another run (the checkpoint was copied in): drop its fields
        previous = {k: v for k, v in previous.items() if k not in TRAINING_FIELDS}
    keep = {k: v for k, v in previous.items() if k not in result}  # the training fields
    try:
        write_json(path, {**keep, **result, **labels})
    except OSError as exc:
        err = write_error(exc, run_dir)
        print(f"error: {err}", file=sys.stderr)
        return 2
    _print_summary(result)
    print(f"wrote {shlex.quote(str(path))}")
    return 0


def check_same_encoding(cfg: DictConfig, table: QTable, where: Path) -> None:
    """Refuse a table whose state encoding the other worlds would read differently."""
    parts = build(cfg, num_envs=1, table=table)
    if parts.encoder.num_states != table.num_states:
        raise CheckpointError(
            f"{where}: the table has {table.num_states} states, these worlds' encoding "
            f"{parts.encoder.num_states} ({parts.encoder.describe()})"
        )


def _write_other_worlds(run_dir: Path, cfg: DictConfig, result: dict) -> int:
    path = run_dir / f"eval-{_world_name(cfg.env)}.json"
    record = {
        **result,
        "agent": str(cfg.agent.name),
        "env": str(cfg.env.name),
        "trained_on": json.loads((run_dir / EVAL_JSON).read_text()).get("env")
        if (run_dir / EVAL_JSON).is_file()
        else None,
        "env_config": OmegaConf.to_container(cfg.env, resolve=True, enum_to_str=True),
    }
    try:
        write_json(path, record)
    except OSError as exc:
        print(f"error: {write_error(exc, run_dir)}", file=sys.stderr)
        return 2
    _print_summary(result)
    print(f"wrote {shlex.quote(str(path))}")
    return 0


def _print_summary(result: dict) -> None:
    print(
        f"success {result['success_rate']:.1%}  collision {result['collision_rate']:.1%}  "
        f"timeout {result['timeout_rate']:.1%}  mean steps {result['mean_steps']}  "
        f"optimal {result['optimal_steps']}  ratio {result['optimality_ratio']}"
    )


if __name__ == "__main__":
    sys.exit(main())
