"""Builds a run's parts from its config: scenarios, world, encoder, Q-table, agent, rewards."""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

from omegaconf import DictConfig

from hybridq.config.schema import resolved_eps_start
from hybridq.learning.agents import Agent, make_agent
from hybridq.learning.encoding import StateEncoder
from hybridq.learning.qtable import (
    GIB,
    QTable,
    TableTooLarge,
    check_table_fits,
    footprint_bytes,
    physical_memory_bytes,
)
from hybridq.learning.rewards import Rewards, build_rewards
from hybridq.maps.scenario import Scenario
from hybridq.planning.direction_field import DirectionField
from hybridq.world.batched import World
from hybridq.world.choices import DEFAULT_BACKEND
from hybridq.world.env_configs import scenario_from_env_config
from hybridq.world.frame import PAD

log = logging.getLogger("hybridq.config.build")

# Peak bytes a world takes, measured (peak RSS of build + a few ticks) with ~15% margin: per
# frame cell of every scenario (direction fields, baked sensing/mover tables and the temporaries
# that bake them) and per env (state, per-env tables, tick buffers; more with each mover).
BYTES_PER_FRAME_CELL = 1792
BYTES_PER_ENV = 512
BYTES_PER_ENV_MOVER = 192
# Setup (planning, baking) above this many frame cells takes seconds: say so before it starts.
LARGE_SETUP_CELLS = 250_000
# Generating this many worlds (env=generated) takes seconds: say so before it starts.
LARGE_GENERATION = 2_000


class RunTooLarge(TableTooLarge):
    """The config's world (maps, envs) and Q-table would not fit in the available memory."""


def available_memory_bytes() -> int:
    """Memory the run may use: the kernel's MemAvailable (free + reclaimable), else half the
    physical memory (no /proc/meminfo)."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return physical_memory_bytes() // 2


def world_bytes(scenarios: list[Scenario], num_envs: int) -> tuple[int, int]:
    """Estimated peak bytes of a `World` over `scenarios`: (map tables, envs)."""
    height = max(s.height for s in scenarios)
    width = max(s.width for s in scenarios)
    cells = len(scenarios) * (height + 2 * PAD) * (width + 2 * PAD)
    movers = max((len(s.movers) for s in scenarios), default=0)
    return cells * BYTES_PER_FRAME_CELL, num_envs * (BYTES_PER_ENV + BYTES_PER_ENV_MOVER * movers)


def _check_fits(
    maps: int, envs: int, table_bytes: int, num_envs: int, maps_text: str, envs_key: str,
    maps_advice: str,
) -> None:  # fmt: skip
    need, budget = maps + envs + table_bytes, available_memory_bytes()
    if need <= budget:
        return
    parts = [f"{num_envs} envs {envs / GIB:.2f} GiB", f"{maps_text} {maps / GIB:.2f} GiB"]
    if table_bytes:
        parts.append(f"Q-table {table_bytes / GIB:.2f} GiB")
    advice = max(
        (envs, f"lower {envs_key}"),
        (maps, maps_advice),
        (table_bytes, "use fewer or smaller state features"),
    )[1]  # what to cut: the largest part
    raise RunTooLarge(
        f"this run needs about {need / GIB:.2f} GiB ({', '.join(parts)}), over the "
        f"{budget / GIB:.2f} GiB of memory available; {advice}"
    )


def check_memory(
    scenarios: list[Scenario], num_envs: int, table_bytes: int = 0, envs_key: str = "num_envs"
) -> None:
    """Raise `RunTooLarge` (one line, with the breakdown) unless the world of `num_envs` envs
    over `scenarios` plus `table_bytes` fits in `available_memory_bytes()`. Allocates nothing.
    `envs_key` names what sets `num_envs` (the advice when the envs take the most)."""
    maps, envs = world_bytes(scenarios, num_envs)
    biggest = max(scenarios, key=lambda s: s.height * s.width)
    _check_fits(
        maps, envs, table_bytes, num_envs,
        f"{len(scenarios)} map(s) up to {biggest.height}x{biggest.width}", envs_key,
        "use a smaller map or fewer scenarios (env.scen_lines)",
    )  # fmt: skip


def check_generated_memory(env: DictConfig, num_envs: int, envs_key: str = "num_envs") -> None:
    """`check_memory` for env=generated before any world is generated, with every world at
    its smallest (`env.size[0]` rows and columns, no movers): a run refused here would not fit
    whatever the worlds drawn."""
    if env.get("map") != "generated":
        return
    side = int(env.size[0]) + 2 * PAD
    maps = int(env.num_maps) * side * side * BYTES_PER_FRAME_CELL
    _check_fits(
        maps, num_envs * BYTES_PER_ENV, 0, num_envs,
        f"{int(env.num_maps)} generated worlds of at least {int(env.size[0])}x{int(env.size[0])}",
        envs_key, "lower env.num_maps or env.size",
    )  # fmt: skip


def build_scenarios(cfg: DictConfig, num_envs: int, envs_key: str = "num_envs") -> list[Scenario]:
    """The config's scenarios (`scenario_from_env_config`), generated worlds checked against
    the memory first and their generation announced when it takes a while."""
    check_generated_memory(cfg.env, num_envs, envs_key)
    if cfg.env.get("map") == "generated" and int(cfg.env.num_maps) >= LARGE_GENERATION:
        log.info("generating %d worlds (about 2 s per 1,000)...", int(cfg.env.num_maps))
    return scenario_from_env_config(cfg.env)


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
    cfg: DictConfig,
    scenarios: list[Scenario],
    num_envs: int,
    seed: int,
    mover_phase: str | None,
    fields: list[DirectionField] | None = None,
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
        backend=cfg.get("backend", DEFAULT_BACKEND),
        predict_ahead="mover_ahead" in [str(f) for f in agent.features],
        fields=fields,
    )


def build_encoder(cfg: DictConfig, world: World, table: QTable | None = None) -> StateEncoder:
    """The config's state encoder on `world`. Given a trained `table`, `mover_ahead` takes
    the table's radix: 4 ("may collide" too) from worlds whose movers draw, 3 from the others;
    a table trained with either reads any world (the value 3 never comes up without draws)."""
    # str: the feature names go into checkpoints, which hold plain types only
    features = [str(f) for f in cfg.agent.features]
    radices = world.feature_radices()
    encoder = StateEncoder(features, radices)
    if table is not None and "mover_ahead" in features and encoder.num_states != table.num_states:
        other = StateEncoder(features, {**radices, "mover_ahead": 7 - radices["mover_ahead"]})
        if other.num_states == table.num_states:
            return other
    return encoder


def build(
    cfg: DictConfig,
    *,
    num_envs: int | None = None,
    seed: int | None = None,
    table: QTable | None = None,
    mover_phase: str | None = None,
    planned: Components | None = None,
    envs_key: str = "num_envs",
) -> Components:
    """Everything a training or evaluation run needs; the table is new unless given.

    `planned`: parts built from the same env config (training's, for its evaluations), whose
    scenarios and direction fields are taken as they are instead of loaded and planned again.
    `envs_key` names what sets `num_envs` in a memory error."""
    num_envs = num_envs or cfg.num_envs
    if planned is None:
        scenarios, fields = build_scenarios(cfg, num_envs, envs_key), None
    else:
        scenarios, fields = planned.scenarios, planned.world.fields
    check_memory(scenarios, num_envs, envs_key=envs_key)  # before planning and baking
    cells = sum(s.height * s.width for s in scenarios)
    started = time.perf_counter()
    if cells > LARGE_SETUP_CELLS:
        log.info(
            "planning and baking %d scenario(s), %s cells: large maps take a while "
            "(roughly 1 s per 100,000 cells)...", len(scenarios), f"{cells:,}",
        )  # fmt: skip
    seed = cfg.seed if seed is None else seed
    world = build_world(cfg, scenarios, num_envs, seed, mover_phase, fields)
    if cells > LARGE_SETUP_CELLS:
        log.info("planned and baked in %.1f s", time.perf_counter() - started)
    encoder = build_encoder(cfg, world, table)
    if table is None:
        check_table_fits(encoder.num_states, world.num_actions)
        table_bytes = footprint_bytes(encoder.num_states, world.num_actions)
        check_memory(scenarios, num_envs, table_bytes, envs_key)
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
