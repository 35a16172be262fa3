"""Train a Q-table: `python -m hybridq.train env=dynamic35 agent=hybrid [key=value ...]`.

`num_envs` worlds step together until `agent.episodes` episodes have completed across them.
Records go to the Hydra run folder: TensorBoard events under `tb/`, `episodes.csv`, the
checkpoint `q_table.pt` and, after a greedy evaluation, `eval.json`. `resume=RUN_DIR`
continues a run from its last checkpoint. See `--help` for the config groups.
"""

from __future__ import annotations

import logging
import math
import sys
import time
from pathlib import Path

import hydra
import torch
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf
from tqdm import tqdm

from hybridq.components import build
from hybridq.config import ConfigError, validate
from hybridq.encoding import StateEncoder
from hybridq.evaluate import evaluate
from hybridq.outcomes import COLLISION, SUCCESS
from hybridq.planning import GoalUnreachable
from hybridq.qtable import TableTooLarge, epsilon_at
from hybridq.records import (
    CHECKPOINT,
    CURVES_CSV,
    EPISODES_CSV,
    EVAL_JSON,
    ROUTE_JSON,
    CheckpointError,
    CurveLog,
    EpisodeLog,
    TensorBoardLog,
    load_checkpoint,
    save_checkpoint,
    scenario_fingerprint,
    write_json,
)
from hybridq.rewards import compute_rewards
from hybridq.scenario import MapError

log = logging.getLogger("hybridq.train")
USER_ERRORS = (MapError, ConfigError, GoalUnreachable, CheckpointError, TableTooLarge)


def train(cfg: DictConfig, run_dir: Path) -> dict:
    """Train per `cfg`, write the run's records into `run_dir`, return the eval metrics."""
    validate(cfg)
    torch.set_num_threads(int(cfg.num_threads))
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    parts = build(cfg)
    world, agent, table = parts.world, parts.agent, parts.table
    a = cfg.agent
    total, B = int(a.episodes), world.num_envs
    generator = torch.Generator().manual_seed(int(cfg.seed))
    fingerprint = scenario_fingerprint(parts.scenarios)
    log.info(
        "%s on %s: %d envs, %d states x %d actions, Q-table %.1f MiB",
        a.name, cfg.env.name, B, parts.encoder.num_states, world.num_actions,
        table.nbytes / 2**20,
    )  # fmt: skip

    obs = world.reset()
    episode_return = torch.zeros(B)
    done_count, env_steps, train_seconds = 0, 0, 0.0
    q_before = table.values.clone()
    if cfg.resume:
        ckpt = load_checkpoint(Path(cfg.resume))
        if StateEncoder.from_description(ckpt["encoder"]) != parts.encoder:
            raise CheckpointError(f"{cfg.resume}: checkpoint has another state encoder")
        if ckpt["fingerprint"] != fingerprint:
            raise CheckpointError(f"{cfg.resume}: checkpoint was trained on another map")
        table.values.copy_(ckpt["q_table"])
        q_before = ckpt["q_before"]
        world.state = type(world.state)(**ckpt["world_state"])
        world.generator.set_state(ckpt["world_rng"])
        generator.set_state(ckpt["agent_rng"])
        episode_return = ckpt["episode_return"]
        done_count, env_steps = ckpt["episodes_done"], ckpt["env_steps"]
        train_seconds = ckpt["train_seconds"]
        obs = world.observation()
        log.info("resumed from %s at episode %d", cfg.resume, done_count)

    def checkpoint() -> None:
        save_checkpoint(
            run_dir / CHECKPOINT,
            {
                "q_table": table.values.clone(),
                "encoder": parts.encoder.describe(),
                "config": OmegaConf.to_container(cfg, resolve=True),
                "fingerprint": fingerprint,
                "episodes_done": done_count,
                "env_steps": env_steps,
                "train_seconds": train_seconds + time.perf_counter() - t_start,
                "world_state": world.state.clone().__dict__,
                "world_rng": world.generator.get_state(),
                "agent_rng": generator.get_state(),
                "episode_return": episode_return.clone(),
                "q_before": q_before.clone(),
            },
        )

    episodes = EpisodeLog(run_dir / EPISODES_CSV, keep_rows=done_count if cfg.resume else None)
    curves = CurveLog(run_dir / CURVES_CSV, resume_at=done_count if cfg.resume else None)
    tb = TensorBoardLog(run_dir, purge_step=done_count if cfg.resume else None)
    window = {"return": 0.0, "steps": 0, "n": 0, "success": 0, "collision": 0}
    bar = tqdm(
        total=total, initial=done_count, unit="ep", disable=not cfg.progress_bar, dynamic_ncols=True
    )
    states = agent.encode(obs)
    t_start = t_log = time.perf_counter()
    steps_at_log = env_steps
    try:
        while done_count < total:
            epsilon = epsilon_at(done_count, parts.eps_start, a.eps_end, total)
            decision = agent.act(obs, states, epsilon, generator)
            res = world.step(decision.actions)
            reward = compute_rewards(
                parts.rewards, world.scenario_of_env, res.outcome, res.collided,
                decision.guided_reward,
            )  # fmt: skip
            next_states = agent.encode(res.next_obs)
            table.update(
                states, decision.actions, reward, next_states, res.terminated, decision.learn,
                a.alpha, a.gamma,
            )  # fmt: skip
            episode_return += reward
            env_steps += B
            obs = res.obs
            done = res.done
            if not bool(done.any()):
                states = next_states
                continue
            states = agent.encode(obs)
            ended = done.nonzero().squeeze(1)[: total - done_count]
            rets, lens = episode_return[ended].tolist(), res.episode_steps[ended].tolist()
            outs = res.outcome[ended].tolist()
            episode_return[done] = 0.0
            episodes.write(done_count, rets, lens, outs)
            window["return"] += sum(rets)
            window["steps"] += sum(lens)
            window["n"] += len(rets)
            window["success"] += outs.count(SUCCESS)
            window["collision"] += outs.count(COLLISION)
            previous, done_count = done_count, done_count + len(rets)
            bar.update(len(rets))

            if done_count // cfg.log_every > previous // cfg.log_every or done_count >= total:
                now = time.perf_counter()
                n = window["n"]
                sps = (env_steps - steps_at_log) / max(now - t_log, 1e-9)
                q_delta = (table.values - q_before).abs().mean().item()
                q_before = table.values.clone()
                point = {
                    "train/episode_return": window["return"] / n,
                    "train/episode_length": window["steps"] / n,
                    "train/success_rate": window["success"] / n,
                    "train/collision_rate": window["collision"] / n,
                    "train/q_delta": q_delta,
                    "train/epsilon": float(epsilon),
                    "perf/env_steps_per_s": sps,
                }
                tb.scalars(done_count, point)
                curves.write(done_count, point)
                bar.set_postfix(success=f"{window['success'] / n:.0%}", sps=f"{sps:,.0f}")
                window = dict.fromkeys(window, 0)
                t_log, steps_at_log = now, env_steps
            if done_count // cfg.checkpoint_every > previous // cfg.checkpoint_every:
                episodes.flush()
                curves.flush()
                checkpoint()
    except KeyboardInterrupt:
        episodes.flush()
        curves.flush()
        checkpoint()
        tb.close()
        bar.close()
        log.warning("interrupted at episode %d; checkpoint written to %s", done_count, run_dir)
        raise
    bar.close()
    train_seconds += time.perf_counter() - t_start
    t_start = time.perf_counter()  # checkpoint() adds the time since t_start
    episodes.close()
    curves.close()
    checkpoint()

    result = evaluate(cfg, table, record_env=0)
    write_json(run_dir / ROUTE_JSON, result.pop("route"))
    result.update(
        {
            "train_seconds": train_seconds,
            "env_steps": env_steps,
            "episodes": done_count,
            "agent": a.name,
            "env": cfg.env.name,
            "seed": int(cfg.seed),
        }
    )
    write_json(run_dir / EVAL_JSON, result)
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
        },
        {
            k: result[k] if result[k] is not None else math.nan
            for k in ("success_rate", "collision_rate", "mean_steps", "optimality_ratio")
        },
    )
    tb.close()
    return result


def summary_lines(result: dict, run_dir: Path) -> list[str]:
    def fmt(v, spec):
        return "n/a" if v is None else format(v, spec)

    return [
        f"trained {result['agent']} on {result['env']}: {result['episodes']} episodes, "
        f"{result['env_steps']:,} env steps in {result['train_seconds']:.1f} s "
        f"({result['env_steps'] / max(result['train_seconds'], 1e-9):,.0f} steps/s)",
        f"greedy eval over {result['eval_episodes']} episodes: success {result['success_rate']:.1%}"
        f", collision {result['collision_rate']:.1%}, timeout {result['timeout_rate']:.1%}",
        f"mean steps {fmt(result['mean_steps'], '.1f')} vs optimal "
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


@hydra.main(version_base="1.3", config_path="../conf", config_name="config")
def main(cfg: DictConfig) -> float:
    run_dir = Path(cfg.resume) if cfg.resume else Path(HydraConfig.get().runtime.output_dir)
    try:
        result = train(cfg, run_dir)
    except USER_ERRORS as exc:
        print(f"error: {exc}", file=sys.stderr)
        sys.exit(2)
    except KeyboardInterrupt:
        print(
            f"interrupted; resume with: python -m hybridq.train resume={run_dir}", file=sys.stderr
        )
        sys.exit(130)
    for line in summary_lines(result, run_dir):
        print(line)
    return objective(result, cfg.objective)


if __name__ == "__main__":
    main()
