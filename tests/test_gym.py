"""The Gymnasium interface (hybridq.gym): env checker, spaces, SAME_STEP autoreset, seeding,
rewards of the config, rendering, registered ids, and a tabular Q-learning loop that learns."""

from __future__ import annotations

import numpy as np
import pytest

gym = pytest.importorskip("gymnasium")

from gymnasium.utils.env_checker import check_env  # noqa: E402
from gymnasium.vector import AutoresetMode  # noqa: E402

import hybridq.gym as hg  # noqa: E402
from hybridq.maps.scenario import load_scenario  # noqa: E402


@pytest.mark.parametrize("env_id", ["hybridq/Static8-v0", "hybridq/Dynamic35-v0"])
def test_env_passes_the_checker(env_id):
    env = gym.make(env_id, render_mode="rgb_array")
    check_env(env.unwrapped)
    env.close()


def test_every_shipped_env_is_registered():
    for name in ("static8", "static35", "dynamic5x16", "dynamic35", "corridor20"):
        assert hg.env_id(name) in gym.registry
    assert "hybridq/Dynamic35-v0" in hg.ENV_IDS


def test_vector_env_from_make_vec_steps_1024_robots():
    envs = gym.make_vec(
        "hybridq/Dynamic35-v0", num_envs=1024, vectorization_mode="vector_entry_point"
    )
    assert envs.metadata["autoreset_mode"] == AutoresetMode.SAME_STEP
    obs, _ = envs.reset(seed=3)
    assert obs.shape == (1024, len(hg.OBS_FIELDS)) and obs in envs.observation_space
    rng = np.random.default_rng(0)
    for _ in range(5):
        obs, reward, terminated, truncated, _ = envs.step(rng.integers(0, 5, 1024))
    assert obs in envs.observation_space and reward.shape == terminated.shape == (1024,)
    envs.close()


def test_same_step_autoreset_gives_final_obs_and_start_obs():
    envs = hg.HybridQVectorEnv("static8", 16)
    start = load_scenario("static8").start
    obs, _ = envs.reset(seed=0)
    rng = np.random.default_rng(1)
    seen_done = 0
    for _ in range(300):
        obs, reward, terminated, truncated, info = envs.step(rng.integers(0, 5, 16))
        done = terminated | truncated
        if not done.any():
            assert info == {}
            continue
        assert (info["_final_obs"] == done).all()
        for i in np.flatnonzero(done):
            # this step's observation starts the next episode; final_obs ended the last one
            assert tuple(obs[i, :2]) == start
            assert info["final_obs"][i] in envs.single_observation_space
            assert info["final_info"]["outcome"][i] != 0  # not RUNNING
            assert info["final_info"]["episode_steps"][i] >= 1
        for i in np.flatnonzero(~done):
            assert info["final_obs"][i] is None
        seen_done += int(done.sum())
    assert seen_done > 16


def test_reset_seed_makes_movers_reproducible():
    def rollout(seed: int) -> np.ndarray:
        envs = hg.HybridQVectorEnv("dynamic35", 8)
        first, _ = envs.reset(seed=seed)
        out = [envs.world.state.mover_at.numpy().copy()]  # random phases drawn at reset
        for _ in range(20):
            envs.step(np.full(8, 4))  # wait
            out.append(envs.world.state.mover_at.numpy().copy())
        return np.stack(out)

    assert np.array_equal(rollout(5), rollout(5))
    assert not np.array_equal(rollout(5), rollout(6))


def test_rewards_follow_the_config_scheme():
    """unit: step -1, collision -10, goal +20; area: the map's size; both via overrides."""
    path = [0] * 3  # facing east from (0, 0) on static8: the wall in column 3 after 2 steps
    env = hg.HybridQEnv("static8", overrides=["agent.reward=unit"])
    env.reset(seed=0)
    rewards = [env.step(a)[1] for a in path]
    assert rewards == [-1.0, -1.0, -10.0]

    area = hg.HybridQEnv("static8", overrides=["agent.reward=area"])
    area.reset(seed=0)
    scen = load_scenario("static8")
    assert area.step(0)[1] == -(scen.height * scen.width) + scen.occupied


def test_single_env_returns_last_obs_then_reset_hands_out_the_next_episode():
    env = hg.HybridQEnv("static8")
    env.reset(seed=0)
    for _ in range(2):
        env.step(0)
    obs, reward, terminated, truncated, info = env.step(0)  # into the wall
    assert terminated and not truncated and info["outcome"] == "collision"
    assert tuple(obs[:2]) == (0, 2)  # where it stood, not the start
    first, _ = env.reset()
    assert tuple(first[:2]) == load_scenario("static8").start


def test_render_draws_the_robot_where_it_is():
    env = hg.HybridQEnv("static8", render_mode="rgb_array")
    env.reset(seed=0)
    before = env.render()
    assert before.dtype == np.uint8 and before.ndim == 3 and before.shape[2] == 3
    env.step(0)
    after = env.render()
    assert after.shape == before.shape and not np.array_equal(before, after)
    assert hg.HybridQEnv("static8").render() is None


def test_tabular_q_learning_through_the_vector_env_learns_static8():
    """Plain Q-learning on (row, col, heading), bootstrapping from `final_obs` on truncation:
    afterwards the greedy policy walks static8's 18-step shortest route."""
    n, ticks, alpha, gamma = 32, 3000, 0.5, 0.95
    envs = hg.HybridQVectorEnv("static8", n)
    width = envs.single_observation_space.nvec[1]
    actions = envs.single_action_space.n
    q = np.zeros((int(envs.single_observation_space.nvec[0] * width * 4), actions))
    rng = np.random.default_rng(0)

    def state(o: np.ndarray) -> np.ndarray:
        return (o[..., 0] * width + o[..., 1]) * 4 + o[..., 2]

    obs, _ = envs.reset(seed=0)
    for t in range(ticks):
        epsilon = max(0.05, 1.0 - t / (0.6 * ticks))
        s = state(obs)
        explore = rng.random(n) < epsilon
        a = np.where(explore, rng.integers(0, actions, n), q[s].argmax(1))
        obs, reward, terminated, truncated, info = envs.step(a)
        successor = obs.copy()
        for i in np.flatnonzero(info.get("_final_obs", np.zeros(n, bool))):
            successor[i] = info["final_obs"][i]
        target = reward + gamma * q[state(successor)].max(1) * ~terminated
        q[s, a] += alpha * (target - q[s, a])

    env = hg.HybridQEnv("static8")
    o, _ = env.reset(seed=0)
    steps, terminated, truncated = 0, False, False
    while not (terminated or truncated):
        o, _, terminated, truncated, info = env.step(int(q[state(o)].argmax()))
        steps += 1
    assert info["outcome"] == "success" and steps == 18


@pytest.mark.parametrize(
    ("env", "overrides"),
    [
        ("multi", ["agent.reward=area"]),
        ("dynamic35", []),
        ("generated", ["env.num_maps=3"]),
        ("multi", ["agent.reward=shaped", "agent.gamma=0.9", "env.collision_ends_episode=false"]),
    ],
)
def test_vector_env_obs_and_rewards_are_the_worlds_own(env, overrides):
    """The numpy observations equal the world's torch ones (`World.row_col`, the
    `goal_direction` feature) and the rewards what the `Rewards` training builds for the same
    config (`config.build.build`) pays, step by step, resets and collisions included."""
    import torch

    from hybridq.config.build import build

    envs = hg.HybridQVectorEnv(env, 48, overrides=overrides)
    obs, _ = envs.reset(seed=3)
    world, rng = envs.world, np.random.default_rng(3)
    trained = build(envs.cfg, num_envs=48).rewards
    at = torch.from_numpy(world.frame_offset.numpy())
    scenarios = set(world.scenario_of_env.tolist())
    outcomes, step = set(), world.step

    def checked(actions):
        before = world.observation()
        res = step(actions)
        want = trained(world.scenario_of_env, res.outcome, res.collided,
                       torch.zeros(48, dtype=torch.bool), at + before.cell,
                       at + res.next_obs.cell)  # fmt: skip
        checked.want = want.numpy().astype(np.float64)
        outcomes.update(res.outcome.tolist())
        if res.collided.any():  # a collision, ended or not (collision_ends_episode=false)
            outcomes.add(2)
        return res

    world.step = checked
    for _ in range(600):  # until both were seen (a few hundred steps at most)
        if {1, 2} <= outcomes:
            break
        state = world.observation()
        row, col = world.row_col(state.cell)
        goal = world.features(state, ["goal_direction"])["goal_direction"]
        assert (obs[:, 0] == row.numpy()).all() and (obs[:, 1] == col.numpy()).all()
        assert (obs[:, 9] == goal.numpy()).all()
        assert (obs[:, 3:6] == state.sensors.numpy()).all()
        actions = rng.integers(0, envs.single_action_space.n, 48)
        turn = world.features(state, ["path_heading"])["path_heading"].numpy()[:24]
        actions[:24] = np.array([0, 2, 2, 3])[turn]  # half the envs follow their A* path
        obs, reward, *_ = envs.step(actions)
        assert reward.dtype == np.float64 and (reward == checked.want).all()
    assert {1, 2} <= outcomes  # successes and collisions were among the rewards compared
    if env != "dynamic35":
        assert len(scenarios) > 1  # envs on several maps: each its own reward row and tables


@pytest.mark.parametrize("env", ["dynamic35", "multi"])
def test_vector_env_reads_a_fused_step_as_it_reads_a_torch_one(env):
    """The compiled read of a fused step's buffers (observations, rewards, flags) and the numpy
    read of a torch step's fields give the same outputs, `final_obs` and `final_info` too."""
    fused = hg.HybridQVectorEnv(env, 16)
    plain = hg.HybridQVectorEnv(env, 16, overrides=["backend=torch"])
    assert fused.world.backend == "fused" and plain.world.backend == "torch"
    a, _ = fused.reset(seed=5)
    b, _ = plain.reset(seed=5)
    assert (a == b).all()
    rng, ended = np.random.default_rng(5), 0
    for t in range(300):
        actions = rng.integers(0, fused.single_action_space.n, 16)
        out_a, out_b = fused.step(actions), plain.step(actions)
        for x, y in zip(out_a[:4], out_b[:4], strict=True):
            assert x.dtype == y.dtype and (x == y).all(), t
        info_a, info_b = out_a[4], out_b[4]
        assert info_a.keys() == info_b.keys(), t
        if info_a:
            ended += int(info_a["_final_obs"].sum())
            assert (info_a["_final_obs"] == info_b["_final_obs"]).all()
            for i in np.flatnonzero(info_a["_final_obs"]):
                assert (info_a["final_obs"][i] == info_b["final_obs"][i]).all(), (t, i)
            for k, v in info_a["final_info"].items():
                assert (v == info_b["final_info"][k]).all(), (t, k)
    assert ended > 20  # episodes ended (successes, collisions, timeouts) along the way
