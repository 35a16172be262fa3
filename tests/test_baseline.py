"""The deep-RL baseline draft (hybridq.baseline): its greedy evaluation and a tiny PPO run."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

from hybridq.baseline import greedy_eval, run_one  # noqa: E402


class _Fixed:
    """A policy that always takes one action."""

    def __init__(self, action: int) -> None:
        self.action = action

    def predict(self, obs, deterministic=True):
        return np.full(len(obs), self.action), None


def test_greedy_eval_counts_each_envs_first_episode():
    waiting = greedy_eval(_Fixed(4), "static8", 6, seed=0, overrides=["env.max_steps=9"])
    assert waiting == {"success_rate": 0.0, "collision_rate": 0.0, "mean_steps": None}


@pytest.mark.slow
def test_a_tiny_ppo_baseline_gives_a_row():
    row = run_one("ppo", "static8", 0, 256, n_envs=8, eval_episodes=8)
    assert row["env_steps"] >= 256 and row["algo"] == "ppo" and row["guidance"] is False
    assert 0.0 <= row["success_rate"] <= 1.0 and 0.0 <= row["collision_rate"] <= 1.0
