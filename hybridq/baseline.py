"""Deep-RL baselines beside the hybrid: `hybridq-baseline` (also `hybridq-compare --deep ppo,dqn`).

    hybridq-baseline --algos ppo,dqn --maps dynamic5x16,dynamic35 --seeds 0,1,2 \
        --budget-seconds 120 [--json PATH]

For every map x seed, the hybrid trains with its defaults (`hybridq.train.train`, as
`hybridq-compare` runs it); then for every algorithm x map x seed x observation, an SB3
`MlpPolicy` (PPO or DQN) trains on `hybridq.sb3.make_vec_env` with the hybrid's rewards
(`agent=hybrid`: `shaped`, its gamma and max_steps) and seed, once on the plain observation and
once with the guidance: the state features the hybrid's table reads (`GUIDANCE`, from
`conf/agent/hybrid.yaml`) added to it.

- Budget: training stops at `--budget-seconds` of training wall time (periodic evaluations not
  counted) or at `--budget-steps` env steps, whichever comes first. The step budget is also the
  schedules' horizon (DQN's exploration: 10 % of it, linear); without one, DQN's exploration
  runs over `DQN_EXPLORATION_STEPS`.
- Greedy evaluation, as the hybrid's: one deterministic episode in each of `--eval-episodes`
  envs (200) whose mover phases are drawn with seed `seed + EVAL_SEED_OFFSET` from a fresh
  reset, exactly the episodes `hybridq.evaluate` plays for the hybrid (same starts); an episode
  back in a world state it was in loops until it times out (the policy is a function of the
  world state) and is cut there (`learning.greedy.LoopCut`). Steps / optimal: over the
  successful episodes, each one's steps over its start's (cell, time) optimum
  (`planning.baselines`, the search `learning/greedy.py` runs for `optimality_ratio`).
- Periodic greedy evaluations (the same 200 episodes) every `--eval-every` env steps and at the
  end. *Best*: the highest greedy success of any of them; *to best*: env steps and training
  seconds at the first evaluation that reached it ("not within budget" when the best is 0);
  *to hybrid*: the same for the first evaluation at or above the hybrid's final greedy success
  on that map and seed ("not within budget" when none is). For the hybrid itself: its periodic
  evaluations (every 500 episodes, 200 episodes each), its seconds there pro rata of its
  training seconds by env steps (`train` reports no clock at an evaluation).

stdout: the table (mean ± std over seeds) and the per-run table in Markdown; `--json PATH`: the
rows. Progress on stderr.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from hybridq.config.schema import EVAL_SEED_OFFSET, compose_config
from hybridq.rl_interface import OBS_FEATURES

ALGOS = ("ppo", "dqn")
DEFAULT_MAPS = ("dynamic5x16", "dynamic35")
DEFAULT_SEEDS = (0, 1, 2)
DEFAULT_BUDGET_SECONDS = 100.0
DEFAULT_EVAL_EVERY = 25_000  # env steps between periodic greedy evaluations
DEFAULT_EVAL_EPISODES = 200  # the hybrid's eval_episodes
# DQN's epsilon 1 -> 0.05 without a step budget: ~10 % of what a 100 s run reached here
DQN_EXPLORATION_STEPS = 25_000
N_ENVS = {"ppo": 64, "dqn": 16}
HYBRID_EVAL_EVERY = 500  # episodes (hybridq.compare's COMPARE_EVAL_EVERY)
NOT_REACHED = "not within budget"
MAX_SEED = 2**32 - 1  # numpy.random.seed's limit (SB3's set_random_seed)


def hybrid_features() -> tuple[str, ...]:
    """The state features the hybrid's table reads that the plain observation lacks."""
    features = compose_config(["agent=hybrid"]).agent.features
    return tuple(f for f in features if f in OBS_FEATURES)


GUIDANCE = hybrid_features()


class BaselineError(ValueError):
    """Bad arguments: an unknown algorithm or map, a budget that is not positive."""


def make_model(algo: str, venv: Any, seed: int, budget_steps: int | None) -> Any:
    """An SB3 `MlpPolicy` model on `venv`. PPO: 128 steps a rollout per env (8192 at 64 envs),
    minibatches of 1024, else SB3's defaults. DQN: SB3's defaults (one gradient step per 4
    transitions: `train_freq=1` with `gradient_steps=4` at 16 envs), a 200k buffer, exploration
    over 10 % of the step budget."""
    if algo == "ppo":
        from stable_baselines3 import PPO

        return PPO("MlpPolicy", venv, n_steps=128, batch_size=1024, seed=seed, device="cpu")
    if algo == "dqn":
        from stable_baselines3 import DQN

        explore = 0.1 * budget_steps if budget_steps else DQN_EXPLORATION_STEPS
        return DQN(
            "MlpPolicy", venv, buffer_size=200_000, train_freq=1,
            gradient_steps=max(1, venv.num_envs // 4), seed=seed, device="cpu",
            exploration_fraction=min(1.0, explore / learn_steps(budget_steps)),
        )  # fmt: skip
    raise BaselineError(f"unknown algorithm {algo!r} (known: {', '.join(ALGOS)})")


def learn_steps(budget_steps: int | None) -> int:
    """`model.learn`'s total_timesteps: the step budget, or a bound the time budget ends first."""
    return int(budget_steps) if budget_steps else 10**10


class GreedyEvaluator:
    """The greedy evaluation of a policy on `episodes` envs of `env` (observed as in training),
    the episodes `hybridq.evaluate` plays for seed `seed`: the env is built once and its
    world seeded again (`World.seed`) before each evaluation."""

    def __init__(self, env: str, episodes: int, seed: int, **kw: Any) -> None:
        from hybridq.sb3 import HybridQVecEnv

        self.venv = HybridQVecEnv(env, episodes, **kw)
        self.venv.reset()  # its first reset seeds from fresh entropy; the evaluations' do not
        self.seed = int(seed)
        self.optimal: np.ndarray | None = None  # per env: its start's optimum (-1: none)

    def __call__(self, model: Any) -> dict[str, Any]:
        """One deterministic episode per env: rates, mean steps and steps / optimal."""
        import torch

        from hybridq.learning.greedy import LoopCut
        from hybridq.world.outcomes import COLLISION, OUTCOME_NAMES, SUCCESS, TIMEOUT

        venv, world = self.venv, self.venv.world
        world.seed(self.seed)
        obs = venv.reset()
        if self.optimal is None:
            self.optimal = start_optimum(venv)
        n = venv.num_envs
        outcome = np.full(n, -1, dtype=np.int64)  # -1: still running its first episode
        steps = np.zeros(n, dtype=np.int64)
        cut = LoopCut(world, n)
        max_steps = world.env_max_steps.numpy()
        for t in range(int(max_steps.max())):
            actions, _ = model.predict(obs, deterministic=True)
            obs, reward, done, infos = venv.step(actions)
            for i in np.flatnonzero(done & (outcome < 0)).tolist():
                outcome[i] = OUTCOME_NAMES.index(infos[i]["outcome"])
                steps[i] = infos[i]["episode"]["l"]
            running = torch.from_numpy(outcome < 0)
            closed = cut.tick(t, torch.from_numpy(reward), running).numpy()
            outcome[closed], steps[closed] = TIMEOUT, max_steps[closed]  # loops until timeout
            if (outcome >= 0).all():
                break
        won = outcome == SUCCESS
        ok = won & (self.optimal > 0)
        return {
            "success_rate": float(won.mean()),
            "collision_rate": float((outcome == COLLISION).mean()),
            "timeout_rate": float((outcome == TIMEOUT).mean()),
            "mean_steps": float(steps[ok].mean()) if ok.any() else None,
            "optimal_steps": float(self.optimal[ok].mean()) if ok.any() else None,
            "optimality_ratio": float((steps[ok] / self.optimal[ok]).mean()) if ok.any() else None,
            "cut_episodes": int(len(cut.loops)),
        }


def start_optimum(venv: Any) -> np.ndarray:
    """Per env of a freshly reset `HybridQVecEnv`: the fewest steps from its start with its
    movers' first phases (-1: none), the search `learning/greedy.py` runs for the hybrid."""
    from hybridq.learning.greedy import start_optima

    world = venv.world
    return start_optima(world, venv.scenarios, world.state.mover_at, world.state.mover_dir)


def greedy_eval(model: Any, env: str, episodes: int, seed: int, **kw: Any) -> dict[str, Any]:
    """`GreedyEvaluator(env, episodes, seed, **kw)(model)`: one greedy evaluation."""
    return GreedyEvaluator(env, episodes, seed, **kw)(model)


def _budget_callback(
    evaluate: GreedyEvaluator,
    eval_every: int,
    budget_seconds: float | None,
    points: list[dict],
    clock: dict,
) -> Any:
    """An SB3 callback: a greedy evaluation every `eval_every` env steps (its time kept off
    the training clock), and a stop once training took `budget_seconds`."""
    from stable_baselines3.common.callbacks import BaseCallback

    class Budget(BaseCallback):
        def _on_training_start(self) -> None:
            clock["start"], clock["eval"] = time.perf_counter(), 0.0
            self.next_eval = eval_every

        def _on_step(self) -> bool:
            if self.num_timesteps >= self.next_eval:
                self.next_eval += eval_every
                seconds = train_seconds(clock)
                started = time.perf_counter()
                result = evaluate(self.model)
                clock["eval"] += time.perf_counter() - started
                points.append(
                    {"env_steps": int(self.num_timesteps), "train_seconds": seconds,
                     "success_rate": result["success_rate"]}
                )  # fmt: skip
            return budget_seconds is None or train_seconds(clock) < budget_seconds

    return Budget()


def train_seconds(clock: dict) -> float:
    """Seconds since training started, periodic evaluations not counted."""
    return time.perf_counter() - clock["start"] - clock["eval"]


def first_reaching(points: Sequence[dict], level: float) -> dict | None:
    """The first evaluation point with success at or above `level` (None: none is, or the
    level is 0: nothing reached)."""
    if level <= 0:
        return None
    return next((p for p in points if p["success_rate"] >= level - 1e-12), None)


def reach_fields(points: Sequence[dict], hybrid_success: float | None) -> dict[str, Any]:
    """best / to best / to hybrid of a run's evaluation points (module docstring)."""
    best = max((p["success_rate"] for p in points), default=0.0)
    to_best = first_reaching(points, best)
    to_hybrid = None if hybrid_success is None else first_reaching(points, hybrid_success)
    return {
        "best_success": best,
        "steps_to_best": None if to_best is None else to_best["env_steps"],
        "seconds_to_best": None if to_best is None else to_best["train_seconds"],
        "steps_to_hybrid": None if to_hybrid is None else to_hybrid["env_steps"],
        "seconds_to_hybrid": None if to_hybrid is None else to_hybrid["train_seconds"],
    }


def run_deep(
    algo: str,
    env: str,
    seed: int,
    *,
    guidance: bool = False,
    budget_seconds: float | None = DEFAULT_BUDGET_SECONDS,
    budget_steps: int | None = None,
    eval_every: int = DEFAULT_EVAL_EVERY,
    eval_episodes: int = DEFAULT_EVAL_EPISODES,
    n_envs: int | None = None,
    hybrid_success: float | None = None,
) -> dict[str, Any]:
    """Train one baseline within its budget and evaluate it greedily: one row."""
    from hybridq.sb3 import make_vec_env

    if algo not in ALGOS:
        raise BaselineError(f"unknown algorithm {algo!r} (known: {', '.join(ALGOS)})")
    kw = {"agent": "hybrid", "obs_features": GUIDANCE if guidance else ()}
    venv = make_vec_env(env, n_envs or N_ENVS[algo], seed=seed, **kw)
    model = make_model(algo, venv, seed, budget_steps)
    evaluate = GreedyEvaluator(env, eval_episodes, seed + EVAL_SEED_OFFSET, **kw)
    points: list[dict] = []
    clock: dict = {}
    callback = _budget_callback(evaluate, eval_every, budget_seconds, points, clock)
    model.learn(learn_steps(budget_steps), callback=callback)
    seconds = train_seconds(clock)
    final = evaluate(model)
    steps = int(model.num_timesteps)
    if not points or points[-1]["env_steps"] != steps:
        points.append({"env_steps": steps, "train_seconds": seconds, **final})
    return {
        "env": env, "agent": algo, "guidance": guidance, "seed": seed,
        "features": list(kw["obs_features"]), "n_envs": venv.num_envs, "env_steps": steps,
        "train_seconds": seconds, "stopped_by": stop_reason(steps, seconds, budget_steps,
                                                              budget_seconds),
        **final, **reach_fields(points, hybrid_success),
        "evaluations": [{k: p[k] for k in ("env_steps", "train_seconds", "success_rate")}
                        for p in points],
    }  # fmt: skip


def stop_reason(
    steps: int, seconds: float, budget_steps: int | None, budget_seconds: float | None
) -> str:
    if budget_steps and steps >= budget_steps:
        return "steps"
    return "seconds" if budget_seconds is not None and seconds >= budget_seconds else "other"


def run_hybrid(env: str, seed: int, out: Path, eval_episodes: int = DEFAULT_EVAL_EPISODES) -> dict:
    """The hybrid trained with its defaults (as `hybridq-compare` runs it, into
    `out/ENV/hybrid/seedS`): its eval.json's numbers and its periodic evaluations."""
    from hybridq.train import train

    cfg = compose_config(
        [f"env={env}", "agent=hybrid", f"seed={seed}", "progress_bar=false",
         f"eval_every={HYBRID_EVAL_EVERY}", f"periodic_eval_episodes={eval_episodes}",
         f"eval_episodes={eval_episodes}", "keep_best=false", "settle_evals=0"]
    )  # fmt: skip
    points: list[dict] = []

    def on_eval(episodes: int, env_steps: int, result: dict) -> None:
        points.append({"env_steps": int(env_steps), "success_rate": result["success_rate"]})

    result = train(cfg, Path(out) / env / "hybrid" / f"seed{seed}", on_eval=on_eval)
    per_step = float(result["train_seconds"]) / max(int(result["env_steps"]), 1)
    for p in points:
        p["train_seconds"] = p["env_steps"] * per_step
    points.append(
        {"env_steps": int(result["env_steps"]), "train_seconds": float(result["train_seconds"]),
         "success_rate": float(result["success_rate"])}
    )  # fmt: skip
    return {
        "env": env, "agent": "hybrid", "guidance": True, "seed": seed,
        "features": list(cfg.agent.features), "n_envs": int(cfg.num_envs),
        "env_steps": int(result["env_steps"]), "train_seconds": float(result["train_seconds"]),
        "stopped_by": "episodes",
        **{k: result.get(k) for k in ("success_rate", "collision_rate", "timeout_rate",
                                       "mean_steps", "optimal_steps", "optimality_ratio",
                                       "cut_episodes")},
        **reach_fields(points, float(result["success_rate"])),
        "evaluations": points,
    }  # fmt: skip


# ---------------------------------------------------------------------------------------------
# The tables


def _mean_std(values: Sequence[Any]) -> tuple[float | None, float | None, int]:
    v = [float(x) for x in values if x is not None]
    if not v:
        return None, None, 0
    return float(np.mean(v)), float(np.std(v, ddof=1)) if len(v) > 1 else None, len(v)


def _cell(values: Sequence[Any], spec: str, runs: int) -> str:
    """mean ± std of the values given; with some missing, `(k/n)`; none: NOT_REACHED/n/a."""
    mean, std, k = _mean_std(values)
    if mean is None:
        return "n/a"
    text = format(mean, spec) + (f" ± {format(std, spec)}" if std is not None else "")
    return text + (f" ({k}/{runs})" if k < runs else "")


def _reach_cell(steps: Sequence[Any], seconds: Sequence[Any], runs: int) -> str:
    if all(s is None for s in steps):
        return NOT_REACHED
    return f"{_cell(steps, ',.0f', runs)} steps, {_cell(seconds, '.2f', runs)} s"


def label(row: dict) -> str:
    if row["agent"] == "hybrid":
        return "hybrid (defaults)"
    return f"{row['agent'].upper()} {'+ guidance' if row['guidance'] else 'plain obs'}"


HEAD = (
    "env", "agent", "seeds", "greedy success", "collisions", "steps / optimal", "env steps",
    "train s", "best greedy success", "to best", "to hybrid's success",
)  # fmt: skip


def summary_table(rows: Sequence[dict]) -> str:
    """One row per (env, agent, observation): mean ± std over seeds."""
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        groups.setdefault((r["env"], label(r)), []).append(r)
    lines = ["| " + " | ".join(HEAD) + " |", "|" + "---|" * len(HEAD)]
    for (env, name), rs in groups.items():
        n = len(rs)
        ratio = _cell([r["optimality_ratio"] for r in rs], ".3f", n)
        cells = [
            env, name, ",".join(str(r["seed"]) for r in rs),
            _cell([r["success_rate"] for r in rs], ".1%", n),
            _cell([r["collision_rate"] for r in rs], ".1%", n), ratio,
            _cell([r["env_steps"] for r in rs], ",.0f", n),
            _cell([r["train_seconds"] for r in rs], ".2f", n),
            _cell([r["best_success"] for r in rs], ".1%", n),
            _reach_cell([r["steps_to_best"] for r in rs], [r["seconds_to_best"] for r in rs], n),
            _reach_cell(
                [r["steps_to_hybrid"] for r in rs], [r["seconds_to_hybrid"] for r in rs], n
            ),
        ]  # fmt: skip
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def runs_table(rows: Sequence[dict]) -> str:
    """One row per run."""
    head = (
        "env", "agent", "seed", "greedy success", "collisions", "steps / optimal", "env steps",
        "train s", "stopped by", "best", "to best", "to hybrid's success",
    )  # fmt: skip
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        cells = [
            r["env"], label(r), str(r["seed"]), f"{r['success_rate']:.1%}",
            f"{r['collision_rate']:.1%}", _cell([r["optimality_ratio"]], ".3f", 1),
            f"{r['env_steps']:,}", f"{r['train_seconds']:.2f}", r["stopped_by"],
            f"{r['best_success']:.1%}",
            _reach_cell([r["steps_to_best"]], [r["seconds_to_best"]], 1),
            _reach_cell([r["steps_to_hybrid"]], [r["seconds_to_hybrid"]], 1),
        ]  # fmt: skip
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------
# The command


def check_args(algos: Sequence[str], maps: Sequence[str], seeds: Sequence[int]) -> None:
    """`BaselineError` (one line) for an unknown algorithm or map, or a bad seed."""
    from hybridq.conf import CONF_DIR  # the configs installed with the package

    if not algos:
        raise BaselineError("no algorithm given (--algos ppo,dqn)")
    for algo in algos:
        if algo not in ALGOS:
            raise BaselineError(f"unknown algorithm {algo!r} (known: {', '.join(ALGOS)})")
    if not maps:
        raise BaselineError("no env given (--maps dynamic5x16,dynamic35)")
    known = sorted(p.stem for p in (CONF_DIR / "env").glob("*.yaml"))
    for env in maps:
        if env not in known:
            raise BaselineError(f"unknown env {env!r} (known: {', '.join(known)})")
    if not seeds:
        raise BaselineError("no seeds given")
    for s in seeds:
        if not 0 <= s <= MAX_SEED:
            raise BaselineError(
                f"--seeds: {s} is not allowed; must be in [0, {MAX_SEED}] (SB3 seeds numpy with "
                "it, the hybrid's evaluation with it + EVAL_SEED_OFFSET)"
            )


def run_table(
    algos: Sequence[str],
    maps: Sequence[str],
    seeds: Sequence[int],
    *,
    observations: Sequence[bool] = (False, True),
    out: Path,
    log: Callable[[str], None] = lambda _msg: None,
    on_row: Callable[[list[dict]], None] = lambda _rows: None,
    **budget: Any,
) -> list[dict]:
    """The hybrid per map x seed, then per seed every algorithm x map x observation (plain,
    guidance); the rows in that order. `on_row(rows so far)` after each deep run."""
    check_args(algos, maps, seeds)
    rows, hybrid = [], {}
    t0 = time.perf_counter()
    for env in maps:
        for seed in seeds:
            r = run_hybrid(env, seed, out, budget.get("eval_episodes", DEFAULT_EVAL_EPISODES))
            hybrid[env, seed] = r["success_rate"]
            rows.append(r)
            log(f"hybrid {env} seed {seed}: {_progress(r)} [{time.perf_counter() - t0:.0f} s]")
    # seed by seed: an interrupted table has whole seeds
    grid = [(a, e, s, g) for s in seeds for a in algos for e in maps for g in observations]
    for k, (algo, env, seed, guided) in enumerate(grid, start=1):
        r = run_deep(algo, env, seed, guidance=guided, hybrid_success=hybrid[env, seed], **budget)
        rows.append(r)
        on_row(rows)
        log(
            f"[{k}/{len(grid)}] {label(r)} {env} seed {seed}: {_progress(r)} "
            f"[{time.perf_counter() - t0:.0f} s]"
        )
    return rows


def _progress(r: dict) -> str:
    return (
        f"{r['env_steps']:,} env steps in {r['train_seconds']:.1f} s, greedy success "
        f"{r['success_rate']:.1%} (best {r['best_success']:.1%}), collisions "
        f"{r['collision_rate']:.1%}"
    )


def _list(text: str, kind: Callable = str) -> list:
    try:
        return [kind(t.strip()) for t in text.split(",") if t.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a comma-separated list: {text!r}") from None


def _positive(kind: Callable) -> Callable:
    def parse(text: str):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
        if not (value > 0 and math.isfinite(value)):
            raise argparse.ArgumentTypeError(f"{text!r} is not allowed; must be > 0")
        return value

    return parse


def parser(prog: str = "hybridq-baseline") -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=prog,
        description="PPO and DQN (SB3 MlpPolicy through hybridq.sb3, the hybrid's rewards, "
        "plain observation and with the hybrid's guidance features) beside the hybrid, per "
        "map and seed, within a budget, evaluated greedily as the hybrid is; Markdown tables "
        "on stdout, progress on stderr.",
    )
    p.add_argument("--algos", type=_list, default=list(ALGOS), help="ppo,dqn (default both)")
    p.add_argument("--maps", type=_list, default=list(DEFAULT_MAPS), help="env configs")
    p.add_argument("--seeds", type=lambda t: _list(t, int), default=list(DEFAULT_SEEDS))
    p.add_argument(
        "--budget-seconds", type=_positive(float), default=DEFAULT_BUDGET_SECONDS,
        help=f"training wall seconds per run (default {DEFAULT_BUDGET_SECONDS:g}; periodic "
        "evaluations not counted)",
    )  # fmt: skip
    p.add_argument(
        "--budget-steps", type=_positive(int), default=None,
        help="env steps per run (default: none, the time budget ends it)",
    )  # fmt: skip
    p.add_argument(
        "--eval-every", type=_positive(int), default=DEFAULT_EVAL_EVERY,
        help=f"env steps between periodic greedy evaluations (default {DEFAULT_EVAL_EVERY:,})",
    )  # fmt: skip
    p.add_argument("--eval-episodes", type=_positive(int), default=DEFAULT_EVAL_EPISODES)
    p.add_argument(
        "--observations", type=_list, default=["plain", "guidance"],
        help="plain,guidance (default both)",
    )  # fmt: skip
    p.add_argument("--threads", type=_positive(int), default=1, help="torch threads (default 1)")
    p.add_argument("--json", type=Path, default=None, help="write the rows here")
    p.add_argument(
        "--out", type=Path, default=None,
        help="folder for the hybrid's runs (default: a temporary one, removed)",
    )  # fmt: skip
    return p


def main(argv: Sequence[str] | None = None, prog: str = "hybridq-baseline") -> int:
    args = parser(prog).parse_args(argv)
    bad = [o for o in args.observations if o not in ("plain", "guidance")]
    try:
        if bad or not args.observations:
            raise BaselineError(f"--observations: unknown {bad} (known: plain, guidance)")
        check_args(args.algos, args.maps, args.seeds)
        if args.json is not None and not args.json.parent.is_dir():
            raise BaselineError(f"--json: folder {str(args.json.parent)!r} does not exist")
    except BaselineError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    import torch

    torch.set_num_threads(args.threads)
    meta = {
        "budget_seconds": args.budget_seconds, "budget_steps": args.budget_steps,
        "eval_every": args.eval_every, "eval_episodes": args.eval_episodes,
        "threads": args.threads, "guidance_features": list(GUIDANCE),
    }  # fmt: skip

    def write_json(rows: list[dict], complete: bool = False) -> None:
        if args.json is not None:  # rewritten after each run: an interrupted table is kept
            args.json.write_text(json.dumps({**meta, "complete": complete, "rows": rows}) + "\n")

    with tempfile.TemporaryDirectory(prefix="hybridq-baseline-") as tmp:
        rows = run_table(
            args.algos, args.maps, args.seeds,
            observations=[o == "guidance" for o in args.observations],
            out=args.out or Path(tmp), log=lambda msg: print(msg, file=sys.stderr, flush=True),
            on_row=write_json, budget_seconds=args.budget_seconds,
            budget_steps=args.budget_steps, eval_every=args.eval_every,
            eval_episodes=args.eval_episodes,
        )  # fmt: skip
    budget = f"{args.budget_seconds:g} s of training" + (
        f" or {args.budget_steps:,} env steps" if args.budget_steps else ""
    )
    print(f"## Deep-RL baselines beside the hybrid (budget per run: {budget})\n")
    print(summary_table(rows))
    print("\n### Per run\n")
    print(runs_table(rows))
    if args.json is not None:
        write_json(rows, complete=True)
        print(f"wrote {args.json}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
