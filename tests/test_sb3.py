"""The Stable-Baselines3 VecEnv (hybridq.sb3): spaces, dtypes, SB3's terminal conventions,
rewards and observations against the independent plain-Python reference of the training tick,
the gym env's observations, seeding, the observed guidance features, and a short PPO run."""

from __future__ import annotations

import csv

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

from stable_baselines3.common.vec_env import VecNormalize  # noqa: E402

import hybridq.sb3 as hs  # noqa: E402
from hybridq.config.schema import compose_config  # noqa: E402
from hybridq.learning.reference import RefBatch, ref_config  # noqa: E402
from hybridq.world.env_configs import scenario_from_env_config  # noqa: E402
from hybridq.world.outcomes import SUCCESS, TIMEOUT  # noqa: E402

# a hand-picked sequence per env: forward runs, turns both ways, waits, a step back
ACTIONS = [0, 0, 4, 2, 0, 0, 3, 0, 1, 4, 0, 3, 3, 0, 2, 0, 0, 4, 4, 0]


def _reference(env: str, agent: str, overrides: list[str], n: int) -> RefBatch:
    cfg = compose_config([f"env={env}", f"agent={agent}", *overrides])
    ref = RefBatch.build(scenario_from_env_config(cfg.env), n, ref_config(cfg))
    ref.reset()
    return ref


@pytest.mark.parametrize("scheme", ["unit", "area", "unit_guided", "unit_safe", "shaped"])
def test_rewards_and_observations_are_the_training_ticks(scheme):
    """Rewards (shaping and the max_steps collision cost included) and observations equal the
    reference tick's, which tests/test_reference.py holds equal to training's."""
    overrides = [f"agent.reward={scheme}", "env.mover_phase=fixed", "env.max_steps=30"]
    n = 4
    venv = hs.HybridQVecEnv("dynamic5x16", n, overrides=overrides, seed=0)
    ref = _reference("dynamic5x16", "q", overrides, n)
    obs = venv.reset()
    ends = {SUCCESS: 0, TIMEOUT: 0, "collision": 0}
    for t in range(150):
        # env 0 waits (timeouts), env 1 follows the A* guidance and waits for a mover ahead
        # (successes), the others the hand-picked sequence
        actions = np.array([ACTIONS[(t + 3 * i) % len(ACTIONS)] for i in range(n)])
        guide, ahead = ref.envs[1].guide(), ref.envs[1].mover_ahead()
        actions[:2] = 4, 4 if guide is None or ahead == 1 else guide
        # the reference's q agent takes the draw's action when u < epsilon = 1
        want = ref.tick(1.0, [(0.0, int(a)) for a in actions])
        obs_next, reward, done, infos = venv.step(actions)
        assert reward.dtype == np.float32
        assert reward.tolist() == [w.reward for w in want]
        for i, w in enumerate(want):
            assert done[i] == w.done
            last = infos[i]["terminal_observation"] if w.done else obs_next[i]
            assert tuple(last[:9]) == (*w.cell, w.heading, *w.sensors, *w.prev_sensors)
            if w.done:
                assert infos[i]["is_success"] == (w.outcome == SUCCESS)
                assert infos[i]["TimeLimit.truncated"] == (w.outcome == TIMEOUT)
                ends[w.outcome if w.outcome in ends else "collision"] += 1
            else:
                assert "terminal_observation" not in infos[i]
        obs = obs_next
    assert obs.shape == (n, 10)
    assert min(ends.values()) > 0  # every kind of end was compared


def test_observations_rewards_and_seeds_are_the_gym_envs():
    """The same seeds give the same episodes (random mover phases), observations (with state
    features, in the one-hot space) and rewards as the gym vector env's."""
    gym_mod = pytest.importorskip("hybridq.gym")
    options = {"overrides": ["agent.reward=shaped"], "obs_features": ["mover_ahead"]}
    n = 8
    venv = hs.HybridQVecEnv("dynamic35", n, seed=4, space="one_hot", **options)
    genv = gym_mod.HybridQVectorEnv("dynamic35", n, space="one_hot", **options)
    assert np.array_equal(venv.reset(), genv.reset(seed=4)[0])
    assert np.array_equal(venv.world.state.mover_at, genv.world.state.mover_at)
    rng = np.random.default_rng(2)
    for _ in range(200):
        a = rng.integers(0, 5, n)
        obs, reward, done, infos = venv.step(a)
        gobs, greward, terminated, truncated, ginfo = genv.step(a)
        assert np.array_equal(obs, gobs) and np.array_equal(reward, greward.astype(np.float32))
        assert np.array_equal(done, terminated | truncated)
        for i in np.flatnonzero(done):
            assert np.array_equal(infos[i]["terminal_observation"], ginfo["final_obs"][i])
            assert infos[i]["is_success"] == ginfo["final_info"]["is_success"][i]


def test_vec_env_spaces_dtypes_and_terminal_infos():
    venv = hs.make_vec_env("dynamic35", 16, seed=1)
    assert venv.num_envs == 16 and venv.action_space.n == 5
    obs = venv.reset()
    assert obs.dtype == np.int64 and obs.shape == (16, 10)
    assert all(o in venv.observation_space for o in obs)
    rng = np.random.default_rng(0)
    ended = 0
    for _ in range(100):
        obs, reward, done, infos = venv.step(rng.integers(0, 5, 16))
        assert reward.shape == (16,) and done.dtype == np.bool_ and len(infos) == 16
        assert all(o in venv.observation_space for o in obs)
        for i in np.flatnonzero(done):
            info = infos[i]
            assert info["terminal_observation"] in venv.observation_space
            assert isinstance(info["is_success"], bool)
            assert info["episode"]["l"] >= 1 and isinstance(info["episode"]["r"], float)
            ended += 1
    assert ended > 0
    assert venv.get_attr("render_mode") == [None] * 16
    assert venv.env_is_wrapped(object, indices=[0, 1]) == [False, False]


def test_episode_info_sums_the_rewards_of_the_episode():
    venv = hs.HybridQVecEnv("static8", 2, overrides=["env.max_steps=7"], seed=0)
    venv.reset()
    total = np.zeros(2)
    for t in range(7):
        _, reward, done, infos = venv.step(np.array([4, 4]))  # wait until the time limit
        total += reward
        assert done.tolist() == [t == 6] * 2
    assert [i["episode"] for i in infos] == [
        {"r": pytest.approx(total[0]), "l": 7, "t": infos[0]["episode"]["t"]},
        {"r": pytest.approx(total[1]), "l": 7, "t": infos[1]["episode"]["t"]},
    ]
    assert all(i["TimeLimit.truncated"] and not i["is_success"] for i in infos)


def _rollout(venv, steps: int = 30) -> np.ndarray:
    out = [venv.reset()]
    for _ in range(steps):
        out.append(venv.step(np.full(venv.num_envs, 4))[0])  # wait: the movers move on
    return np.stack(out)


def test_seeds_per_env_reproduce_and_unseeded_envs_differ():
    def movers(venv) -> np.ndarray:
        _rollout(venv, 1)
        return venv.world.state.mover_at.numpy().copy()

    a, b = hs.HybridQVecEnv("dynamic35", 8, seed=3), hs.HybridQVecEnv("dynamic35", 8, seed=3)
    assert np.array_equal(_rollout(a), _rollout(b))
    assert not np.array_equal(movers(hs.HybridQVecEnv("dynamic35", 8, seed=4)), movers(a))
    # SB3's VecEnv.seed(s): seeds s, s+1, ... for the next reset
    c = hs.HybridQVecEnv("dynamic35", 8)
    assert c.seed(3) == list(range(3, 11))
    assert np.array_equal(movers(c), movers(hs.HybridQVecEnv("dynamic35", 8, seed=3)))
    # unseeded: fresh entropy, not cfg.seed (8 envs x 6 movers all equal by chance: never)
    assert not np.array_equal(
        movers(hs.HybridQVecEnv("dynamic35", 8)), movers(hs.HybridQVecEnv("dynamic35", 8))
    )


@pytest.mark.parametrize("agent", ["hybrid", "q"])
def test_observed_guidance_features_are_the_reference_envs(agent):
    features = ["guide_move", "lane_ahead", "lane_here", "mover_ahead", "progress", "path_heading"]
    overrides = ["env.mover_phase=fixed"]
    n = 4
    venv = hs.HybridQVecEnv("dynamic35", n, agent=agent, overrides=overrides, obs_features=features)
    ref = _reference("dynamic35", agent, overrides, n)
    assert venv.observation_space.nvec.tolist()[10:] == [4, 3, 3, 3, 4, 4]
    obs = venv.reset()
    rng = np.random.default_rng(5)
    seen = set()
    for _ in range(120):
        want = [[env.feature(f) for f in features] for env in ref.envs]
        assert obs[:, 10:].tolist() == want
        seen.update(map(tuple, want))
        a = rng.integers(0, 5, n)
        ref.step([int(x) for x in a])  # the world alone: the hybrid would act on its own
        obs, _, _, _ = venv.step(a)
    assert len(seen) > 10  # the features took many values


def test_box_and_one_hot_spaces_feed_vec_normalize():
    box = hs.HybridQVecEnv("dynamic35", 4, space="box", seed=0, obs_features=["mover_ahead"])
    raw = hs.HybridQVecEnv("dynamic35", 4, seed=0, obs_features=["mover_ahead"])
    assert np.array_equal(box.reset(), raw.reset().astype(np.float32))
    assert box.observation_space.high.tolist() == (raw.observation_space.nvec - 1).tolist()
    hot = hs.HybridQVecEnv("dynamic35", 4, space="one_hot", seed=0)
    one = hot.reset()
    assert one.shape == (4, int(hot.nvec.sum())) and one.dtype == np.float32
    assert one.sum(axis=1).tolist() == [10.0] * 4  # one 1 per field
    first = hs.HybridQVecEnv("dynamic35", 4, seed=0).reset()
    assert np.flatnonzero(one[0]).tolist() == (first[0] + hot.observer.one_hot_base).tolist()
    norm = VecNormalize(box)
    norm.reset()
    obs, reward, _, _ = norm.step(np.zeros(4, dtype=np.int64))
    assert obs.shape == (4, 11) and np.isfinite(obs).all() and np.isfinite(reward).all()


def test_bad_options_are_one_line_errors():
    with pytest.raises(ValueError, match="obs_features: unknown"):
        hs.HybridQVecEnv("static8", 2, obs_features=["sensors"])
    with pytest.raises(ValueError, match="space must be one of"):
        hs.HybridQVecEnv("static8", 2, space="image")


def test_measure_rate_counts_env_steps():
    r = hs.measure_rate("static8", 32, steps=20)
    assert r["n_envs"] == 32 and r["steps"] == 20 and r["env_steps_per_s"] > 0


@pytest.mark.slow
def test_ppo_logs_success_rate(tmp_path):
    from stable_baselines3 import PPO
    from stable_baselines3.common.logger import configure

    venv = hs.make_vec_env("static8", 32, seed=0, overrides=["agent.reward=shaped"])
    model = PPO("MlpPolicy", venv, n_steps=32, batch_size=256, n_epochs=1, seed=0, device="cpu")
    model.set_logger(configure(str(tmp_path), ["csv"]))
    model.learn(1024)
    with open(tmp_path / "progress.csv") as f:
        rows = list(csv.DictReader(f))
    assert "rollout/success_rate" in rows[0] and "rollout/ep_rew_mean" in rows[0]
    assert all(0.0 <= float(r["rollout/success_rate"]) <= 1.0 for r in rows)
