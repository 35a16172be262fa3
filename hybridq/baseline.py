"""DRAFT (issue 37, not yet run at full budget): deep-RL baselines through `hybridq.sb3`.

    python -m hybridq.baseline --algos ppo,dqn --maps dynamic5x16,dynamic35 --seeds 0,1,2 \
        --budget-steps 1000000 [--guidance]

Each (algorithm, map, seed) trains an SB3 `MlpPolicy` on `hybridq.sb3.make_vec_env` with the
hybrid's rewards (`agent=hybrid`: `shaped`, its gamma and max_steps) for an env-step budget,
then plays one greedy (deterministic) episode in each of `--eval-episodes` envs of a world
seeded apart from training, as `hybridq.evaluate` does for the table. `--guidance` adds the
features the hybrid's table reads (`guide_move`, `lane_ahead`, `lane_here`, `mover_ahead`) to
the observation: the second row of the comparison. A row: success and collision rates, mean
steps of the successful episodes, env steps and wall seconds of training.

Left for the full version: steps / optimal (the (cell, time) optimum `learning/greedy.py`
computes per mover phase), the env steps at which greedy success first reaches 90 % (periodic
evaluations), and the rows in `hybridq-compare`'s table.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from hybridq.config.schema import EVAL_SEED_OFFSET
from hybridq.world.outcomes import COLLISION, OUTCOME_NAMES, SUCCESS

GUIDANCE = ("guide_move", "lane_ahead", "lane_here", "mover_ahead")
ALGOS = ("ppo", "dqn")


def make_model(algo: str, venv: Any, seed: int) -> Any:
    """An SB3 model with settings that fit a batched world of 64 envs (PPO: 128 steps a
    rollout per env; DQN: SB3's defaults but a buffer of 200k transitions)."""
    if algo == "ppo":
        from stable_baselines3 import PPO

        return PPO("MlpPolicy", venv, n_steps=128, batch_size=1024, seed=seed, device="cpu")
    if algo == "dqn":
        from stable_baselines3 import DQN

        return DQN("MlpPolicy", venv, buffer_size=200_000, seed=seed, device="cpu")
    raise ValueError(f"unknown algorithm {algo!r}; choose from {', '.join(ALGOS)}")


def greedy_eval(model: Any, env: str, episodes: int, seed: int, **kw: Any) -> dict[str, float]:
    """One deterministic episode in each of `episodes` envs from a fresh reset: the rates and
    the mean steps of the successful ones."""
    from hybridq.sb3 import HybridQVecEnv

    venv = HybridQVecEnv(env, episodes, seed=seed, **kw)
    obs = venv.reset()
    outcome = np.zeros(episodes, dtype=np.int64)  # 0: still running its first episode
    steps = np.zeros(episodes, dtype=np.int64)
    limit = int(venv.world.max_steps.max())
    for _ in range(limit):
        actions, _ = model.predict(obs, deterministic=True)
        obs, _, done, infos = venv.step(actions)
        for i in np.flatnonzero(done & (outcome == 0)).tolist():
            outcome[i] = OUTCOME_NAMES.index(infos[i]["outcome"])
            steps[i] = infos[i]["episode"]["l"]
        if (outcome != 0).all():
            break
    won = outcome == SUCCESS
    return {
        "success_rate": float(won.mean()),
        "collision_rate": float((outcome == COLLISION).mean()),
        "mean_steps": float(steps[won].mean()) if won.any() else None,
    }


def run_one(
    algo: str, env: str, seed: int, budget_steps: int, *, guidance: bool = False,
    n_envs: int = 64, eval_episodes: int = 200,
) -> dict[str, Any]:  # fmt: skip
    """Train one baseline and evaluate it greedily: one row of the comparison."""
    from hybridq.sb3 import make_vec_env

    kw = {"agent": "hybrid", "obs_features": GUIDANCE if guidance else ()}
    model = make_model(algo, make_vec_env(env, n_envs, seed=seed, **kw), seed)
    started = time.perf_counter()
    model.learn(budget_steps)
    seconds = time.perf_counter() - started
    row = greedy_eval(model, env, eval_episodes, seed + EVAL_SEED_OFFSET, **kw)
    return {
        "algo": algo, "env": env, "seed": seed, "guidance": guidance,
        "env_steps": int(model.num_timesteps), "train_seconds": seconds, **row,
    }  # fmt: skip


def main(argv: Sequence[str] | None = None) -> None:
    p = argparse.ArgumentParser(prog="python -m hybridq.baseline", description=__doc__)
    p.add_argument("--algos", default="ppo")
    p.add_argument("--maps", default="dynamic35")
    p.add_argument("--seeds", default="0")
    p.add_argument("--budget-steps", type=int, default=1_000_000)
    p.add_argument("--guidance", action="store_true")
    p.add_argument("--eval-episodes", type=int, default=200)
    args = p.parse_args(argv)
    print("| algo | env | seed | guidance | greedy success | collisions | mean steps | env steps "
          "| train s |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|---|")
    for algo in args.algos.split(","):
        for env in args.maps.split(","):
            for seed in (int(s) for s in args.seeds.split(",")):
                r = run_one(
                    algo, env, seed, args.budget_steps, guidance=args.guidance,
                    eval_episodes=args.eval_episodes,
                )  # fmt: skip
                steps = "n/a" if r["mean_steps"] is None else f"{r['mean_steps']:.1f}"
                print(
                    f"| {algo} | {env} | {seed} | {'yes' if args.guidance else 'no'} | "
                    f"{r['success_rate']:.1%} | {r['collision_rate']:.1%} | {steps} | "
                    f"{r['env_steps']:,} | {r['train_seconds']:.1f} |"
                )


if __name__ == "__main__":
    main()
