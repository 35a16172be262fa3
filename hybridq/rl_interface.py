"""What the deep-RL interfaces share, so they observe, pay and seed alike: the Gymnasium envs
(`hybridq.gym`) and the Stable-Baselines3 `VecEnv` (`hybridq.sb3`) over the batched world.

- `OBS_FIELDS`: row, column, heading (0 east, 1 north, 2 west, 3 south), the three proximity
  readings (forward, forward-left, forward-right; 4 - distance of the first blocked cell within
  3, 0 if none), the previous tick's readings, the goal direction (8 sectors).
- `OBS_FEATURES`: the state features the hybrid's table reads, observed on request after them
  (`guide_move`: the hybrid's A* guidance under the agent config's rules; `lane_ahead`,
  `lane_here`, `mover_ahead`, `progress`, `path_heading`).
- `SPACES`: `multidiscrete` (int64), `box` (the same integers as float32, for `VecNormalize`) or
  `one_hot` (their one-hot concatenation, float32).
- `TrainingRewards`: what a training tick pays (the composed config's `Rewards`: the scheme,
  shaping and `max_steps` included), with no tick guided.
- `seed_world`: the world's generator seeded from one seed per env (a
  `numpy.random.SeedSequence` of the list), or from fresh entropy.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np
import torch
from gymnasium import spaces
from omegaconf import DictConfig, open_dict

from hybridq.config.build import build_encoder
from hybridq.learning.agents import HybridAgent
from hybridq.learning.qtable import QTable
from hybridq.learning.rewards import Rewards, build_rewards
from hybridq.maps.scenario import Scenario
from hybridq.world.batched import World
from hybridq.world.outcomes import COLLISION, OUTCOME_NAMES
from hybridq.world.state import Observation, StepResult

OBS_FIELDS = (
    "row",
    "col",
    "heading",
    "sensor_forward",
    "sensor_left",
    "sensor_right",
    "prev_sensor_forward",
    "prev_sensor_left",
    "prev_sensor_right",
    "goal_direction",
)
OBS_FEATURES = ("guide_move", "lane_ahead", "lane_here", "mover_ahead", "progress", "path_heading")
SPACES = ("multidiscrete", "box", "one_hot")


def checked_options(obs_features: Sequence[str], space: str) -> tuple[str, ...]:
    """`obs_features` as a tuple of names; `ValueError` for an unknown feature or space."""
    if isinstance(obs_features, str):  # one feature given as a string: its characters
        raise ValueError(f"obs_features must be a list of feature names, not {obs_features!r}")
    features = tuple(str(f) for f in obs_features)
    unknown = [f for f in features if f not in OBS_FEATURES]
    if unknown:
        raise ValueError(f"obs_features: unknown {unknown}; choose from {', '.join(OBS_FEATURES)}")
    if space not in SPACES:
        raise ValueError(f"space must be one of {', '.join(SPACES)}, not {space!r}")
    return features


def predict_observed_movers(cfg: DictConfig, obs_features: Sequence[str]) -> None:
    """Add `mover_ahead` to `cfg.agent.features` when it is observed: the world predicts the
    movers ahead only when a feature asks for it (call before building the world)."""
    if "mover_ahead" in obs_features and "mover_ahead" not in cfg.agent.features:
        with open_dict(cfg):
            cfg.agent.features = [*cfg.agent.features, "mover_ahead"]


def observation_rows(world: World, obs: Observation) -> np.ndarray:
    """int64 `[B, 10]`: `OBS_FIELDS` of a world observation (`World.row_col` of the cell,
    heading, readings, previous readings, the cell's `goal_direction` sector)."""
    cell = obs.cell.numpy()
    out = np.empty((cell.shape[0], len(OBS_FIELDS)), dtype=np.int64)
    out[:, 0], out[:, 1] = world.row_col(cell)
    out[:, 2] = obs.heading.numpy()
    out[:, 3:6] = obs.sensors.numpy()
    out[:, 6:9] = obs.prev_sensors.numpy()
    out[:, 9] = world.goal_direction.numpy()[world.frame_offset.numpy() + cell]
    return out


def guidance_moves(cfg: DictConfig, world: World) -> torch.Tensor:
    """`guide_move` per key (frame cell * 4 + heading): the hybrid's guidance built with the
    agent config's rules (its Q-table is never read: a one-entry table stands in)."""
    a = cfg.agent
    guide = HybridAgent(
        world,
        build_encoder(cfg, world),
        QTable(1, world.num_actions),
        danger_threshold=a.danger_threshold,
        danger_source=a.get("danger_source", "any"),
        learn_guided=a.learn_guided,
        blind_moves=a.get("blind_moves", "take"),
    )
    return guide.key_features()["guide_move"]


class Observer:
    """A world's observations in one space: `OBS_FIELDS`, then `obs_features`, each row as
    `space` gives it (`SPACES`). `nvec` holds each entry's number of values."""

    def __init__(
        self,
        cfg: DictConfig,
        world: World,
        obs_features: Sequence[str] = (),
        space: str = "multidiscrete",
    ) -> None:
        self.world = world
        self.obs_features = checked_options(obs_features, space)
        self.space_name = space
        self.guide_move = guidance_moves(cfg, world) if "guide_move" in self.obs_features else None
        radices = world.feature_radices()
        self.nvec = np.array(
            [world.height, world.width, 4, 4, 4, 4, 4, 4, 4, 8]
            + [radices[f] for f in self.obs_features],
            dtype=np.int64,
        )
        self.one_hot_base = np.concatenate(([0], np.cumsum(self.nvec)[:-1]))
        if space == "multidiscrete":
            self.space: spaces.Space = spaces.MultiDiscrete(self.nvec, dtype=np.int64)
        elif space == "box":
            high = (self.nvec - 1).astype(np.float32)
            self.space = spaces.Box(np.zeros_like(high), high, dtype=np.float32)
        else:
            self.space = spaces.Box(0.0, 1.0, (int(self.nvec.sum()),), dtype=np.float32)

    def __call__(self, obs: Observation) -> np.ndarray:
        """The observations `[B, ...]` of a world observation, in this space."""
        rows = observation_rows(self.world, obs)
        if self.obs_features:
            world = self.world
            values = world.features(obs, [f for f in self.obs_features if f != "guide_move"])
            if self.guide_move is not None:
                key = (world.frame_offset + obs.cell) * 4 + obs.heading
                values["guide_move"] = self.guide_move.index_select(0, key)
            extra = np.stack([values[f].numpy() for f in self.obs_features], axis=1)
            rows = np.concatenate((rows, extra), axis=1)
        if self.space_name == "multidiscrete":
            return rows
        if self.space_name == "box":
            return rows.astype(np.float32)
        out = np.zeros((rows.shape[0], int(self.nvec.sum())), dtype=np.float32)
        np.put_along_axis(out, rows + self.one_hot_base, 1.0, axis=1)
        return out


class TrainingRewards:
    """The rewards a training tick pays on `world` (built from `cfg` for `scenarios`), as
    `config.build.build` bakes them (`rewards`), for ticks none of which is guided.

    Read in numpy: `Rewards.__call__`'s table rewards per (scenario, outcome, collided), made by
    it, then its shaping term in float32 in its order (tests hold the two equal under every
    scheme). Against `Rewards.__call__`: +24 % gym vector env steps/s (1024 envs, shaped).
    """

    def __init__(self, cfg: DictConfig, scenarios: Sequence[Scenario], world: World) -> None:
        shapes = [(s.height, s.width, s.occupied) for s in scenarios]
        self.rewards: Rewards = build_rewards(
            cfg.agent.reward, shapes, world.max_steps.tolist(), world.goal_distance,
            cfg.agent.gamma,
        )  # fmt: skip
        self._outcomes = len(OUTCOME_NAMES)
        self._key_base = world.scenario_of_env.numpy() * (2 * self._outcomes)
        self._table = self._table_rewards(len(scenarios))
        self._at = world.frame_offset.numpy()  # cells -> frame indices
        potential = self.rewards.potential
        self._potential = None if potential is None else potential.numpy()
        self._gamma = np.float32(self.rewards.gamma)

    def _table_rewards(self, num_scenarios: int) -> np.ndarray:
        """float32 `[S * outcomes * 2]`: `Rewards.__call__` of an unshaped, unguided tick per
        (scenario, outcome code, collided), so its precedence rules live in one place."""
        O = self._outcomes
        key = torch.arange(num_scenarios * O * 2)
        unshaped = dataclasses.replace(self.rewards, potential=None)
        same = torch.zeros_like(key)
        return unshaped(
            key // (2 * O), key // 2 % O, key % 2 == 1, torch.zeros_like(key, dtype=torch.bool),
            same, same,
        ).numpy()  # fmt: skip

    def __call__(self, before: Observation, res: StepResult) -> np.ndarray:
        """float32 `[B]`: the rewards of the tick from `before` that gave `res`."""
        outcome, collided = res.outcome.numpy(), res.collided.numpy()
        reward = self._table[self._key_base + outcome * 2 + collided]
        if self._potential is None:
            return reward
        p, at = self._potential, self._at
        shaping = p[at + before.cell.numpy()] - self._gamma * p[at + res.next_obs.cell.numpy()]
        shaping[collided | (outcome == COLLISION)] = 0.0  # a collision earns no shaping term
        return reward + shaping


def seed_world(world: World, seeds: Sequence[int | None] | None) -> int:
    """Seed the world's generator from the per-env `seeds` (a `numpy.random.SeedSequence` of
    the ones not None: same seeds, same episodes), or from fresh entropy when there are none
    (None, or all None); the 64-bit seed it took."""
    given = [int(s) for s in seeds or () if s is not None]
    state = np.random.SeedSequence(given or None).generate_state(2, dtype=np.uint32)
    seed = int(state[0]) << 32 | int(state[1])
    world.seed(seed)  # its MT19937 takes the low 32 bits (state[1]: distinct per seed list)
    return seed
