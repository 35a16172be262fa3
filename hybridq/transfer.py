"""One table on unseen worlds: `python -m hybridq.transfer`.

Trains the hybrid on generated worlds only (`env=generated`), then evaluates that table greedily
on each target env (worlds it never saw), beside the same agent trained on the target itself and
beside the all-zero table (the guidance and rules alone). Writes `OUT/transfer.md` and
`OUT/transfer.csv`; every run's folder is under OUT (`generated/seedS`, `TARGET/seedS`), and each
cross-map evaluation is `generated/seedS/eval-TARGET.json`.
"""

from __future__ import annotations

import argparse
import csv
import sys
import time
from collections.abc import Sequence
from datetime import datetime
from pathlib import Path

DEFAULT_TARGETS = (
    "dynamic35",
    "dynamic35_walkers",
    "hospital",
    "dynamic5x16",
    "movingai_empty8",
    "movingai_maze32",
    "movingai_room32",
    "movingai_arena",
    # the held-out crowd cases (hybridq/crowds.py: formations on maps no training contains)
    "crowd_maze32",
    "crowd_maze4",
    "crowd_room32",
    "crowd_rooms64",
    "crowd_arena",
    "crowd_maze128",
    "crowd_city256",
)
# the training on generated worlds (overrides come after, so they win): 3M episodes over the
# 512 worlds, 1-2 minutes here (1M: seed 1 circled in maze32, 59%; 2M: the hospital 94.5-97.5%,
# 3M: 95-98%, every other map the same 100%); no periodic evaluation
GENERATED_TRAINING = ("agent.episodes=3000000", "num_envs=2048", "eval_every=0")
COLUMNS = ("generated", "own", "zero")  # the table trained on generated worlds, on the map, none
TITLES = {
    "generated": "trained on generated worlds only",
    "own": "trained on this map",
    "zero": "all-zero table (guidance alone)",
}


def _cell(result: dict) -> str:
    ratio = result["optimality_ratio"]
    steps = "" if ratio is None else f", {ratio:.3f}x optimal"
    return f"{result['success_rate']:.1%} ({result['collision_rate']:.1%} coll.{steps})"


def transfer(
    targets: Sequence[str] = DEFAULT_TARGETS,
    seeds: Sequence[int] = (0,),
    *,
    out: Path,
    overrides: Sequence[str] = (),
    log=print,
) -> list[dict]:
    """Train on generated worlds per seed, evaluate on every target; returns one row per
    (target, seed) with the three evaluations (eval.json metrics). `overrides` apply to every
    run, except env=generated's own keys (`env.num_maps`, `env.size` ...): to its training."""
    from hybridq.config.schema import GENERATED_KEYS, compose_config, validate
    from hybridq.evaluate import evaluate, load_run, on_other_worlds
    from hybridq.learning.qtable import QTable
    from hybridq.train import train

    generated_only = tuple(f"env.{k}=" for k in GENERATED_KEYS)
    shared = [o for o in overrides if not o.lstrip("+~").startswith(generated_only)]
    quiet = ["progress_bar=false", "plots=false", *shared]
    generated = ["env=generated", *GENERATED_TRAINING, "progress_bar=false", "plots=false"]
    validate(compose_config([*generated, *overrides]))  # a wrong override fails now, not later
    for target in targets:  # and a wrong target
        validate(compose_config([f"env={target}", *quiet]))
    rows = []
    for seed in seeds:
        gen_dir = Path(out) / "generated" / f"seed{seed}"
        t = time.perf_counter()
        gen_cfg = compose_config([*generated, f"seed={seed}", *overrides])
        own = train(gen_cfg, gen_dir)
        log(
            f"seed {seed}: trained on {own['episodes']} episodes of generated worlds in "
            f"{own['train_seconds']:.1f} s ({time.perf_counter() - t:.0f} s with evaluation)"
        )
        cfg, table = load_run(gen_dir)
        for target in targets:
            other = on_other_worlds(cfg, [f"env={target}"], gen_dir)
            row = {"target": target, "seed": seed, "generated": evaluate(other, table)}
            tcfg = compose_config([f"env={target}", f"seed={seed}", *quiet])
            row["own"] = train(tcfg, Path(out) / target / f"seed{seed}")
            row["zero"] = evaluate(other, QTable(table.num_states, table.num_actions))
            log(f"  {target}: " + "; ".join(f"{c} {_cell(row[c])}" for c in COLUMNS))
            rows.append(row)
    return rows


def write_transfer(rows: list[dict], out: Path, info: str) -> Path:
    """`transfer.md` (the table) and `transfer.csv` (every number) in `out`."""
    out = Path(out)
    lines = [
        "# One table on unseen worlds",
        "",
        info,
        "",
        "Greedy success (collisions, steps against the optimum that knows the movers' phases) "
        "over each target's evaluation episodes:",
        "",
        "| target | seed | " + " | ".join(TITLES[c] for c in COLUMNS) + " |",
        "|---|---|" + "---|" * len(COLUMNS),
    ]
    for r in rows:
        lines.append(
            f"| {r['target']} | {r['seed']} | " + " | ".join(_cell(r[c]) for c in COLUMNS) + " |"
        )
    (out / "transfer.md").write_text("\n".join(lines) + "\n")
    keys = ("success_rate", "collision_rate", "timeout_rate", "mean_steps", "optimality_ratio")
    with (out / "transfer.csv").open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["target", "seed", *(f"{c}_{k}" for c in COLUMNS for k in keys)])
        for r in rows:
            w.writerow([r["target"], r["seed"], *(r[c][k] for c in COLUMNS for k in keys)])
    return out / "transfer.md"


def _seeds(text: str) -> list[int]:
    """`--seeds` as integers (`0,1,2`); `ValueError` naming the option for anything else."""
    from hybridq.config.schema import TRAIN_SEED_RANGE, check_seed

    parts = [part for part in text.split(",") if part.strip()]
    if not parts:
        raise ValueError(f"--seeds {text!r}: list at least one seed, e.g. 0,1,2")
    seeds = []
    for part in parts:
        try:
            seeds.append(int(part))
        except ValueError:
            raise ValueError(
                f"--seeds {text!r}: {part.strip()!r} is not an integer (give seeds as 0,1,2)"
            ) from None
        check_seed("--seeds", seeds[-1], TRAIN_SEED_RANGE)
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"--seeds {text!r}: a seed is listed twice (each seed trains one run)")
    return seeds


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m hybridq.transfer",
        description="Train the hybrid on generated worlds only; evaluate that table on each "
        "target env, beside the agent trained on the target and the all-zero table.",
    )
    parser.add_argument("--targets", default=",".join(DEFAULT_TARGETS), help="env configs")
    parser.add_argument("--seeds", default="0", help="seeds, e.g. 0,1,2")
    parser.add_argument("--out", type=Path, default=None, help="default outputs/transfer/DATE/TIME")
    parser.add_argument(
        "overrides", nargs="*", help="Hydra overrides for every run, e.g. agent.episodes=30000 "
        "(env=generated's keys, e.g. env.num_maps=64: for the training on generated worlds)",
    )  # fmt: skip
    args = parser.parse_args(argv)
    from hydra.errors import HydraException

    from hybridq.config.schema import ConfigError
    from hybridq.maps.scenario import MapError
    from hybridq.records.error_lines import hydra_error_line
    from hybridq.records.run_folder import CheckpointError

    out = args.out or Path("outputs/transfer") / datetime.now().strftime("%Y-%m-%d/%H-%M-%S")
    try:
        seeds = _seeds(args.seeds)
        targets = [t.strip() for t in args.targets.split(",") if t.strip()]
        if not targets:
            raise ConfigError(f"--targets {args.targets!r}: name at least one env config")
        t = time.perf_counter()
        rows = transfer(targets, seeds, out=out, overrides=args.overrides)
    except HydraException as exc:
        print(f"error: {hydra_error_line(exc)}", file=sys.stderr)
        return 2
    except (ValueError, ConfigError, MapError, CheckpointError) as exc:
        print(f"error: {' '.join(str(exc).split())}", file=sys.stderr)
        return 2
    info = (
        f"Hybrid (defaults{', ' + ' '.join(args.overrides) if args.overrides else ''}) trained "
        f"on env=generated only; seeds {', '.join(map(str, seeds))}; "
        f"{time.perf_counter() - t:.0f} s in all."
    )
    out.mkdir(parents=True, exist_ok=True)
    print(f"wrote {write_transfer(rows, out, info)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
