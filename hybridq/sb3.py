"""Stable-Baselines3 interface (extra `sb3`: `pip install 'hybridq[sb3]'`): the batched world as
an SB3 `VecEnv`, so SB3 algorithms step all envs in one `World.step` (no Python loop over envs).

    from stable_baselines3 import PPO
    import hybridq.sb3

    venv = hybridq.sb3.make_vec_env("dynamic35", n_envs=64, seed=0)
    PPO("MlpPolicy", venv).learn(100_000)

- Observations: the Gymnasium env's (`hybridq.rl_interface.OBS_FIELDS`: row, column, heading,
  the three readings, the previous ones, the goal direction), then the `obs_features` asked for
  (the state features the hybrid reads: `guide_move`, `lane_ahead`, `lane_here`, `mover_ahead`,
  or `progress`, `path_heading`), as `MultiDiscrete` (`space="multidiscrete"`, what SB3's
  `MlpPolicy` one-hot encodes itself), `Box` of the same integers as float32 (`space="box"`,
  for `VecNormalize`) or their one-hot concatenation (`space="one_hot"`).
- Rewards: training's, exactly (`hybridq.rl_interface.TrainingRewards`: the composed config's
  `Rewards`, the scheme, shaping and `max_steps` included), with no tick guided.
- Episodes: an env that finishes is reset in the same step (SB3's convention); its last
  observation is `infos[i]["terminal_observation"]`, with `is_success`, `outcome` and
  `TimeLimit.truncated` (a timeout: SB3 bootstraps it).
- Seeds: the envs share the world's one generator (mover phases at each reset). `seed=s` (or
  `VecEnv.seed(s)`: seeds s, s+1, ... per env, as SB3 makes them) seeds that generator from the
  list of per-env seeds at the next reset (`hybridq.rl_interface.seed_world`: same seeds, same
  episodes, the same as `hybridq.gym`'s vector env gives them). Unseeded, the first reset draws
  fresh entropy.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import Any

import numpy as np
from gymnasium import spaces
from stable_baselines3.common.vec_env import VecEnv

from hybridq.config.build import build_world
from hybridq.config.schema import compose_config, validate
from hybridq.rl_interface import (
    Observer,
    TrainingRewards,
    checked_options,
    predict_observed_movers,
    seed_world,
)
from hybridq.world.env_configs import scenario_from_env_config
from hybridq.world.outcomes import OUTCOME_NAMES, SUCCESS
from hybridq.world.state import Observation


class HybridQVecEnv(VecEnv):
    """`n_envs` robots on the env config `env`, composed as for training (`env=ENV agent=AGENT`
    plus `overrides`: the agent config sets the actions, rewards and world options), stepped
    together by `World.step`. Module docstring: observations, rewards, episodes, seeds."""

    def __init__(
        self,
        env: str = "dynamic35",
        n_envs: int = 64,
        *,
        agent: str = "q",
        overrides: Sequence[str] = (),
        seed: int | None = None,
        obs_features: Sequence[str] = (),
        space: str = "multidiscrete",
    ) -> None:
        obs_features = checked_options(obs_features, space)
        if int(n_envs) < 1:
            raise ValueError(f"n_envs must be >= 1, not {n_envs}")
        cfg = compose_config([f"env={env}", f"agent={agent}", *overrides])
        validate(cfg)
        predict_observed_movers(cfg, obs_features)
        self.cfg = cfg
        self.scenarios = scenario_from_env_config(cfg.env)
        self.world = world = build_world(cfg, self.scenarios, int(n_envs), int(cfg.seed), None)
        self.training_rewards = TrainingRewards(cfg, self.scenarios, world)
        self.rewards = self.training_rewards.rewards
        self.observer = Observer(cfg, world, obs_features, space)
        self.obs_features, self.space, self.nvec = obs_features, space, self.observer.nvec
        self.render_mode = None
        super().__init__(int(n_envs), self.observer.space, spaces.Discrete(world.num_actions))
        self._actions: np.ndarray | None = None
        self._obs: Observation | None = None  # the observation the next actions answer
        # the running episodes' returns, for the ended ones' `episode` info (what SB3's
        # VecMonitor adds: it halved this env's steps/s at 1024 envs with its loop over them)
        self._returns = np.zeros(self.num_envs, dtype=np.float64)
        self._started = time.perf_counter()
        self._fresh_seed = seed is None
        if seed is not None:
            self.seed(int(seed))

    def _observe(self, obs: Observation) -> np.ndarray:
        """The observations `[B, ...]` of a world observation, in this env's space."""
        return self.observer(obs)

    # -- VecEnv ----------------------------------------------------------------------------------

    def reset(self) -> np.ndarray:
        seeds = [s for s in self._seeds if s is not None]
        if seeds or self._fresh_seed:  # unseeded: fresh entropy at the first reset only
            seed_world(self.world, seeds)
            self._fresh_seed = False
        self._reset_seeds()
        self._reset_options()
        self._obs = self.world.reset()
        self._returns[:] = 0.0
        self.reset_infos = [{} for _ in range(self.num_envs)]
        return self._observe(self._obs)

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions, dtype=np.int64).reshape(self.num_envs)

    def step_wait(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[dict[str, Any]]]:
        if self._obs is None:
            raise RuntimeError("call reset() before step()")
        world, before = self.world, self._obs
        res = world.step(self._actions)
        reward = self.training_rewards(before, res)
        self._obs = res.obs
        obs = self._observe(res.obs)
        done = res.done.numpy().copy()
        returns, started = self._returns, self._started
        returns += reward
        infos: list[dict[str, Any]] = [{} for _ in range(self.num_envs)]
        ended = np.flatnonzero(done)
        if ended.size:  # the ended envs' infos, their values read in bulk
            last = self._observe(res.next_obs)[ended]
            outcome = res.outcome.numpy()[ended]
            timeout = res.truncated.numpy()[ended] & ~res.terminated.numpy()[ended]
            now = round(time.perf_counter() - started, 6)
            for i, obs_i, code, cut, ret, length in zip(
                ended.tolist(), last, outcome.tolist(), timeout.tolist(),
                returns[ended].tolist(), res.episode_steps.numpy()[ended].tolist(), strict=True,
            ):  # fmt: skip
                infos[i] = {
                    "terminal_observation": obs_i,
                    "is_success": code == SUCCESS,
                    "outcome": OUTCOME_NAMES[code],
                    "TimeLimit.truncated": cut,
                    "episode": {"r": ret, "l": length, "t": now},
                }
            returns[ended] = 0.0
        return obs, reward.astype(np.float32), done, infos

    def close(self) -> None:
        self._obs = None

    def _indices(self, indices) -> list[int]:
        return list(self._get_indices(indices))

    def get_attr(self, attr_name: str, indices=None) -> list[Any]:
        """The attribute of this (one) env, once per index: the envs share one world."""
        return [getattr(self, attr_name)] * len(self._indices(indices))

    def set_attr(self, attr_name: str, value: Any, indices=None) -> None:
        setattr(self, attr_name, value)

    def env_method(self, method_name: str, *method_args, indices=None, **method_kwargs) -> list:
        result = getattr(self, method_name)(*method_args, **method_kwargs)
        return [result] * len(self._indices(indices))

    def env_is_wrapped(self, wrapper_class: type, indices=None) -> list[bool]:
        return [False] * len(self._indices(indices))


def make_vec_env(
    env: str = "dynamic35",
    n_envs: int = 64,
    *,
    agent: str = "q",
    overrides: Sequence[str] = (),
    seed: int | None = None,
    obs_features: Sequence[str] = (),
    space: str = "multidiscrete",
) -> HybridQVecEnv:
    """`HybridQVecEnv(env, n_envs, ...)` (its docstring), named as SB3's `make_vec_env`. It
    reports each ended episode's `episode` info (return `r`, length `l`, time `t`) itself, so it
    needs no `VecMonitor` for `rollout/ep_rew_mean` and `ep_len_mean`."""
    return HybridQVecEnv(
        env, n_envs, agent=agent, overrides=overrides, seed=seed, obs_features=obs_features,
        space=space,
    )  # fmt: skip


def measure_rate(
    env: str = "dynamic35", n_envs: int = 1024, steps: int = 2000, **kwargs: Any,
) -> dict[str, float]:  # fmt: skip
    """Env steps per second through SB3's `VecEnv.step` with random actions (drawn before the
    clock starts): `{"n_envs", "steps", "seconds", "env_steps_per_s"}`; the first 50 steps
    (kernel loading) are not timed."""
    venv = make_vec_env(env, n_envs, seed=0, **kwargs)
    venv.reset()
    rng = np.random.default_rng(0)
    actions = rng.integers(0, venv.action_space.n, (steps + 50, n_envs))
    for a in actions[:50]:
        venv.step(a)
    started = time.perf_counter()
    for a in actions[50:]:
        venv.step(a)
    seconds = time.perf_counter() - started
    venv.close()
    return {
        "n_envs": n_envs, "steps": steps, "seconds": seconds,
        "env_steps_per_s": steps * n_envs / seconds,
    }  # fmt: skip


def main(argv: Sequence[str] | None = None) -> None:
    """`python -m hybridq.sb3 [ENV] [N_ENVS] [STEPS]`: print `measure_rate`."""
    import sys

    args = list(sys.argv[1:] if argv is None else argv)
    env = args[0] if args else "dynamic35"
    n_envs = int(args[1]) if len(args) > 1 else 1024
    steps = int(args[2]) if len(args) > 2 else 2000
    r = measure_rate(env, n_envs, steps)
    print(
        f"HybridQVecEnv {env} n_envs={n_envs}, random actions: {r['env_steps_per_s']:,.0f} env "
        f"steps/s through VecEnv.step ({steps} steps in {r['seconds']:.2f} s)"
    )


if __name__ == "__main__":
    main()
