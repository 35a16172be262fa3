"""Gymnasium interface (extra `gym`: `pip install 'hybridq[gym]'`): the world as a
`gymnasium.Env` (one robot) and a `gymnasium.vector.VectorEnv` (a batch of robots stepped by the
batched world's `World.step`, the compiled fused backend by default).

    import gymnasium as gym
    import hybridq.gym  # registers hybridq/Static8-v0, hybridq/Dynamic35-v0, ...

    env = gym.make("hybridq/Static8-v0", render_mode="rgb_array")
    envs = gym.make_vec("hybridq/Dynamic35-v0", num_envs=1024,
                        vectorization_mode="vector_entry_point")

Each shipped env config (`conf/env/NAME.yaml`) is registered as `hybridq/<Name>-v0`. The config
is composed as for training (`env=NAME agent=AGENT` plus `overrides`; `agent="q"` by default), so
the agent config sets the action set (`agent.actions`), the reward scheme (`agent.reward`: the
agent's by default, e.g. `overrides=["agent.reward=shaped"]`) and the world options.

Rewards: training's, exactly (`hybridq.rl_interface.TrainingRewards`: the composed config's
`Rewards`, the scheme, its shaping and the `env.max_steps` its collision cost reads included);
no tick is guided, so guided rewards never apply.

Observation (`hybridq.rl_interface`): `OBS_FIELDS`, 10 entries: row, column, heading (0 east,
1 north, 2 west, 3 south), the three proximity readings (forward, forward-left, forward-right;
4 - distance of the first blocked cell within 3, 0 if none), the previous tick's readings, and
the goal direction (8 sectors); then the state features the hybrid's table reads, on request
(`obs_features=["guide_move", "lane_ahead", "lane_here", "mover_ahead"]`, or `progress`,
`path_heading`; `guide_move` under the agent config's guidance rules, e.g. `agent="hybrid"`).
`space="multidiscrete"` (int64, the default), `"box"` (the same integers as float32, for
`VecNormalize`) or `"one_hot"` (their one-hot concatenation). The same rows as
`hybridq.sb3`'s `VecEnv`. Action: `Discrete(num_actions)` (relative5: forward, backward,
turn_left, turn_right, wait). Episodes end by collision or success (terminated) or at the env's
`max_steps` (truncated; no TimeLimit wrapper is needed); the ending step's info holds its
`outcome` and `is_success`.

The vector env follows Gymnasium 1.x `AutoresetMode.SAME_STEP`: an env that finishes is reset in
the same `step`, whose observation is then the new episode's first one; the last observation of
the finished episode is `info["final_obs"][i]` (and `info["final_info"]` holds its `outcome`,
`outcome_name`, `is_success` and `episode_steps`), with the masks `info["_final_obs"]`,
`info["_final_info"]`. `render()` draws env 0's `World.snapshot` as an RGB array with the GIF's
drawing (`hybridq.records.animation.SceneView`), `metadata["render_fps"]` frames a second.

Seeds, as Gymnasium's own envs take them: the envs share the world's one generator (movers'
random phases at each reset), seeded from one seed per env (`rl_interface.seed_world`, the
`numpy.random.SeedSequence` of the list: same seeds, same episodes, as `hybridq.sb3` gives
them). The vector env's `reset(seed=s)` gives env i the seed s + i (as `SyncVectorEnv` does),
`reset(seed=[s0, s1, ...])` takes one seed per env; `HybridQEnv.reset(seed=s)` is a vector env of
one reset with `[s]`. Unseeded, the first reset draws fresh entropy (not `cfg.seed`: unseeded
instances differ) and later ones go on from the generator's state.

Input is checked as Gymnasium's own envs check it: an action outside `action_space` (a float, a
bool, a string, out of range or of the wrong shape; Gymnasium's `contains` alone would take a
bool or an integral float array) is a `ValueError`, a seed outside [0, 2**64 - 1] (or a seed
list not of `num_envs` entries) a `gymnasium.error.Error`, `num_envs` not an integer >= 1, an
unknown `obs_features` entry or `space` a `ValueError` and a world too large for the memory
`RunTooLarge`. `step()` before the first `reset()`, or on `HybridQEnv` after the
episode ended without `reset()`, raises `gymnasium.error.ResetNeeded` (what `OrderEnforcing`
raises before the first reset): raising, not warning, because the world has already started the
next episode, which the step would silently play.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from hybridq.config.build import build_scenarios, build_world, check_memory
from hybridq.config.schema import compose_config, validate
from hybridq.rl_interface import (
    OBS_FIELDS,
    Observer,
    TrainingRewards,
    checked_options,
    predict_observed_movers,
    seed_world,
)
from hybridq.world.env_configs import env_names
from hybridq.world.outcomes import OUTCOME_NAMES, SUCCESS
from hybridq.world.state import Observation

__all__ = ["ENV_IDS", "OBS_FIELDS", "HybridQEnv", "HybridQVectorEnv", "env_id", "register_envs"]

RENDER_FPS = 4
_OUTCOME_NAMES = np.array(OUTCOME_NAMES)


_MAX_SEED = 2**64 - 1  # Gymnasium takes seeds >= 0; World.seed takes up to 2**64 - 1


def _is_int(value: Any) -> bool:
    """A Python or numpy integer (not a bool, which Gymnasium's spaces would take as 0 or 1)."""
    return isinstance(value, int | np.integer) and not isinstance(value, bool | np.bool_)


def _is_int_scalar_array(value: Any) -> bool:
    return (
        isinstance(value, np.ndarray) and value.shape == () and value.dtype.kind in "iu"
    )  # fmt: skip


def _checked_actions(actions: Any, space: spaces.MultiDiscrete) -> np.ndarray:
    """`actions` as int64 `[num_envs]`; `ValueError` unless they are integers of `space` (its
    shape, each in 0..n-1), as `space.contains` checks, floats and bools refused."""
    try:
        array = np.asarray(actions)
    except (TypeError, ValueError, OverflowError):
        array = np.asarray(None)
    if array.dtype.kind not in "iu" or not space.contains(array):
        raise ValueError(
            f"actions must be integers in 0..{int(space.nvec[0]) - 1} of shape {space.shape}, "
            f"not {actions!r}"
        )
    return array.astype(np.int64)


def env_id(name: str) -> str:
    """The Gymnasium id of a shipped env config: `static8` -> `hybridq/Static8-v0`,
    `movingai_room32` -> `hybridq/MovingAIRoom32-v0`."""
    parts = name.split("_")  # movingai_room32 -> MovingAIRoom32
    title = "".join("MovingAI" if p == "movingai" else p[:1].upper() + p[1:] for p in parts)
    return f"hybridq/{title}-v0"


class HybridQVectorEnv(VectorEnv):
    """`num_envs` robots on the env config `env`, stepped together by `World.step` (module
    docstring: config, observations, rewards, episodes, seeds)."""

    metadata = {
        "autoreset_mode": AutoresetMode.SAME_STEP,
        "render_modes": ["rgb_array"],
        "render_fps": RENDER_FPS,
    }

    def __init__(
        self,
        env: str = "static8",
        num_envs: int = 1,
        *,
        agent: str = "q",
        overrides: Sequence[str] = (),
        obs_features: Sequence[str] = (),
        space: str = "multidiscrete",
        render_mode: str | None = None,
    ) -> None:
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', not {render_mode!r}")
        if not _is_int(num_envs) or num_envs < 1:
            raise ValueError(f"num_envs must be an integer >= 1, not {num_envs!r}")
        if isinstance(overrides, str):  # one override given as a string: its characters
            raise ValueError(f"overrides must be a list of 'key=value' strings, not {overrides!r}")
        obs_features = checked_options(obs_features, space)
        cfg = compose_config([f"env={env}", f"agent={agent}", *overrides])
        validate(cfg)
        predict_observed_movers(cfg, obs_features)
        self.cfg = cfg
        self.scenarios = build_scenarios(cfg, int(num_envs))
        check_memory(self.scenarios, int(num_envs))  # before the world allocates anything
        self.world = build_world(cfg, self.scenarios, int(num_envs), int(cfg.seed), None)
        self.training_rewards = TrainingRewards(cfg, self.scenarios, self.world)
        self.rewards = self.training_rewards.rewards
        self.observer = Observer(cfg, self.world, obs_features, space)
        self.num_envs = int(num_envs)
        self.render_mode = render_mode
        self.single_observation_space = self.observer.space
        self.single_action_space = spaces.Discrete(self.world.num_actions)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self._obs: Observation | None = None  # what the next actions answer (None: no reset yet)
        self._seeded = False  # the world's generator seeded (by a seed, or fresh entropy)
        self._renderer: _Renderer | None = None

    def _seeds(self, seed: Any) -> list[int | None] | None:
        """One seed per env from `reset`'s `seed`: None, an int s (env i: s + i, as
        `SyncVectorEnv` gives its envs) or a list of `num_envs` ints or Nones."""
        if seed is None:
            return None
        n = self.num_envs
        if _is_int(seed):
            seeds: list[Any] = [int(seed) + i for i in range(n)]
            given = [int(seed)]
        elif isinstance(seed, Sequence) and not isinstance(seed, str) and len(seed) == n:
            seeds = given = list(seed)
        else:
            raise gymnasium.error.Error(
                f"seed must be an integer, None or a list of num_envs={n} of them, not {seed!r}"
            )
        for s in given:
            if s is not None and (not _is_int(s) or not 0 <= int(s) <= _MAX_SEED):
                raise gymnasium.error.Error(
                    f"seed must be an integer in [0, 2**64 - 1] or None, not {s!r} in {seed!r}"
                )
        return [None if s is None else int(s) for s in seeds]

    def reset(
        self,
        *,
        seed: int | Sequence[int | None] | None = None,
        options: dict[str, Any] | None = None,
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Reset every env. `seed`: None (the first reset draws fresh entropy, later ones go on
        from the generator's state), an int s (env i gets s + i) or a list of one seed per env;
        the seeds seed the world's one generator (`rl_interface.seed_world`). A seed outside
        [0, 2**64 - 1] or a list of another length is a `gymnasium.error.Error`, as
        Gymnasium's seeding gives for a negative seed."""
        seeds = self._seeds(seed)
        if not self._seeded or any(s is not None for s in seeds or ()):
            # the world's seed is the envs' np_random seed too
            super().reset(seed=seed_world(self.world, seeds))
            self._seeded = True
        self._obs = self.world.reset()
        return self.observer(self._obs), {}

    def step(
        self, actions: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        if self._obs is None:
            raise gymnasium.error.ResetNeeded("call reset() before step()")
        before = self._obs
        res = self.world.step(_checked_actions(actions, self.action_space))
        reward = self.training_rewards(before, res).astype(np.float64)
        self._obs = res.obs
        terminated = res.terminated.numpy().copy()
        truncated = res.truncated.numpy().copy()
        obs = self.observer(res.obs)
        info: dict[str, Any] = {}
        done = terminated | truncated
        if done.any():
            ended = np.flatnonzero(done)
            last = self.observer(res.next_obs)[ended]
            final_obs = np.full(self.num_envs, None, dtype=object)
            for j, i in enumerate(ended.tolist()):
                final_obs[i] = last[j]
            outcome = res.outcome.numpy().copy()
            info = {
                "final_obs": final_obs,
                "_final_obs": done,
                "final_info": {
                    "outcome": outcome,
                    "_outcome": done,
                    "outcome_name": _OUTCOME_NAMES[outcome],
                    "_outcome_name": done,
                    "is_success": outcome == SUCCESS,
                    "_is_success": done,
                    "episode_steps": res.episode_steps.numpy().copy(),
                    "_episode_steps": done,
                },
                "_final_info": done,
            }
        return obs, reward, terminated, truncated, info

    def render(self) -> tuple[np.ndarray, ...] | None:
        """Env 0 as an RGB array (a 1-tuple, as `VectorEnv.render` returns one frame per env
        drawn); None without `render_mode="rgb_array"`."""
        if self.render_mode is None:
            return None
        return (self.render_env(0),)

    def render_env(self, env: int) -> np.ndarray:
        """One env's map, robot, sensor rays and movers as an `[H, W, 3]` uint8 array."""
        if self._renderer is None:
            self._renderer = _Renderer(self)
        return self._renderer.draw(env)

    def close(self, **kwargs: Any) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None


class HybridQEnv(gymnasium.Env):
    """One robot on the env config `env` (a `HybridQVectorEnv` of one env underneath).

    On the step that ends an episode it returns that episode's last observation; the world has
    already started the next one, which `reset()` (without a seed) hands out.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": RENDER_FPS}

    def __init__(
        self,
        env: str = "static8",
        *,
        agent: str = "q",
        overrides: Sequence[str] = (),
        obs_features: Sequence[str] = (),
        space: str = "multidiscrete",
        render_mode: str | None = None,
    ) -> None:
        self.vector = HybridQVectorEnv(
            env, 1, agent=agent, overrides=overrides, obs_features=obs_features, space=space,
            render_mode=render_mode,
        )  # fmt: skip
        self.observation_space = self.vector.single_observation_space
        self.action_space = self.vector.single_action_space
        self.render_mode = render_mode
        self._next_obs: np.ndarray | None = None  # the auto-reset's first observation
        self._ended = False  # the last step ended the episode: step() needs a reset() first

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        if seed is not None and (not _is_int(seed) or not 0 <= int(seed) <= _MAX_SEED):
            raise gymnasium.error.Error(f"seed must be an integer in [0, 2**64 - 1], not {seed!r}")
        super().reset(seed=None if seed is None else int(seed))
        self._ended = False
        if seed is None and self._next_obs is not None:
            obs, self._next_obs = self._next_obs, None
            return obs, {}
        self._next_obs = None
        obs, info = self.vector.reset(seed=None if seed is None else [int(seed)])
        return obs[0], info

    def step(self, action: int) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """One tick. An action outside `action_space` is a `ValueError`; a step after the
        episode ended (terminated or truncated) without `reset()` is a
        `gymnasium.error.ResetNeeded`, as `OrderEnforcing` gives before the first reset."""
        if self._ended:
            raise gymnasium.error.ResetNeeded(
                "step() after the episode ended (terminated or truncated): call reset() first"
            )
        space = self.action_space
        if not (_is_int(action) or _is_int_scalar_array(action)) or not (
            int(space.start) <= int(action) < int(space.start) + int(space.n)
        ):
            raise ValueError(f"action {action!r} is not in the action space {self.action_space}")
        obs, reward, terminated, truncated, info = self.vector.step(np.array([action]))
        self._ended = bool(terminated[0] or truncated[0])
        info_out: dict[str, Any] = {}
        if terminated[0] or truncated[0]:
            self._next_obs = obs[0]
            obs = info["final_obs"]
            final = info["final_info"]
            info_out = {
                "outcome": str(final["outcome_name"][0]),
                "is_success": bool(final["is_success"][0]),
            }
        else:
            self._next_obs = None
        return obs[0], float(reward[0]), bool(terminated[0]), bool(truncated[0]), info_out

    def render(self) -> np.ndarray | None:
        if self.render_mode is None:
            return None
        return self.vector.render_env(0)

    def close(self) -> None:
        self.vector.close()


class _Renderer:
    """The GIF's `SceneView` of one scenario, showing an env's `World.snapshot` per frame."""

    def __init__(self, vec: HybridQVectorEnv) -> None:
        self.vec = vec
        self.scenario_index: int | None = None

    def _setup(self, scenario_index: int) -> None:
        from hybridq.records.animation import GIF_DPI, SceneView

        self.view = SceneView(
            self.vec.scenarios[scenario_index], self.vec.world.fields[scenario_index].path
        )
        self.view.fig.set_dpi(GIF_DPI)
        self.view.fig.tight_layout()
        self.scenario_index = scenario_index

    def draw(self, env: int) -> np.ndarray:
        scenario_index = int(self.vec.world.scenario_of_env[env])
        if scenario_index != self.scenario_index:
            self.close()
            self._setup(scenario_index)
        snap = self.vec.world.snapshot(env)
        self.view.show(snap, f"step {int(snap['steps'])}")
        fig = self.view.fig
        fig.canvas.draw()
        return np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()

    def close(self) -> None:
        if self.scenario_index is not None:
            self.view.fig.clear()
            self.scenario_index = None


def register_envs() -> list[str]:
    """Register every shipped env config as `hybridq/<Name>-v0` (idempotent); the ids."""
    ids = []
    for name in env_names():
        gid = env_id(name)
        if gid not in gymnasium.registry:
            gymnasium.register(
                id=gid,
                entry_point="hybridq.gym:HybridQEnv",
                vector_entry_point="hybridq.gym:HybridQVectorEnv",
                kwargs={"env": name},
            )
        ids.append(gid)
    return ids


ENV_IDS = register_envs()
