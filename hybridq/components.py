"""Builds a run's parts from its config: scenarios, world, encoder, Q-table, agent, rewards."""

from __future__ import annotations

from dataclasses import dataclass

from omegaconf import DictConfig

from hybridq.agents import Agent, make_agent
from hybridq.config import resolved_eps_start
from hybridq.encoding import StateEncoder
from hybridq.envs import scenario_from_env_config
from hybridq.qtable import QTable, check_table_fits
from hybridq.rewards import Rewards, build_rewards
from hybridq.scenario import Scenario
from hybridq.world import World


@dataclass
class Components:
    scenarios: list[Scenario]
    world: World
    encoder: StateEncoder
    table: QTable
    agent: Agent
    rewards: Rewards  # the reward scheme baked for these scenarios
    eps_start: float


def build_world(
    cfg: DictConfig, scenarios: list[Scenario], num_envs: int, seed: int, mover_phase: str | None
) -> World:
    env, agent = cfg.env, cfg.agent
    return World(
        scenarios,
        num_envs,
        actions=agent.actions,
        turn_moves=agent.turn_moves,
        max_steps=env.max_steps,
        collision_ends_episode=env.collision_ends_episode,
        mover_phase=mover_phase or env.mover_phase,
        progress_bins=agent.progress_bins,
        free_space=agent.free_space,
        seed=seed,
        backend=cfg.get("backend", "torch"),
    )


def build_encoder(cfg: DictConfig, world: World) -> StateEncoder:
    # str: the feature names go into checkpoints, which hold plain types only
    return StateEncoder([str(f) for f in cfg.agent.features], world.feature_radices())


def build(
    cfg: DictConfig,
    *,
    num_envs: int | None = None,
    seed: int | None = None,
    table: QTable | None = None,
    mover_phase: str | None = None,
) -> Components:
    """Everything a training or evaluation run needs; the table is new unless given."""
    scenarios = scenario_from_env_config(cfg.env)
    world = build_world(
        cfg,
        scenarios,
        num_envs or cfg.num_envs,
        cfg.seed if seed is None else seed,
        mover_phase,
    )
    encoder = build_encoder(cfg, world)
    if table is None:
        check_table_fits(encoder.num_states, world.num_actions)
        table = QTable(encoder.num_states, world.num_actions)
    agent = make_agent(
        cfg.agent.name,
        world,
        encoder,
        table,
        danger_threshold=cfg.agent.danger_threshold,
        danger_source=cfg.agent.get("danger_source", "any"),
        learn_guided=cfg.agent.learn_guided,
        blind_moves=cfg.agent.get("blind_moves", "take"),
    )
    shapes = [(s.height, s.width, s.occupied) for s in scenarios]
    rewards = build_rewards(
        cfg.agent.reward, shapes, world.max_steps.tolist(), world.goal_distance, cfg.agent.gamma
    )
    has_movers = any(s.movers for s in scenarios)
    eps_start = resolved_eps_start(cfg.agent, has_movers)
    return Components(scenarios, world, encoder, table, agent, rewards, eps_start)
