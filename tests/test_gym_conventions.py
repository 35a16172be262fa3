"""The Gymnasium envs' conventions (hybridq.gym): training's rewards under every scheme against
the independent plain-Python reference of the training tick, `is_success`, seeds (per sub-env,
fresh entropy when unseeded; tests/test_sb3.py: the same episodes as hybridq.sb3's),
`render_fps`, and the observed guidance features and Box / one-hot spaces."""

from __future__ import annotations

import numpy as np
import pytest

gym = pytest.importorskip("gymnasium")

from gymnasium.utils.env_checker import check_env  # noqa: E402

import hybridq.gym as hg  # noqa: E402
from hybridq.config.schema import compose_config  # noqa: E402
from hybridq.learning.choices import REWARD_SCHEMES  # noqa: E402
from hybridq.learning.reference import RefBatch, ref_config  # noqa: E402
from hybridq.world.env_configs import scenario_from_env_config  # noqa: E402
from hybridq.world.outcomes import COLLISION, SUCCESS, TIMEOUT  # noqa: E402

# a hand-picked sequence per env: forward runs, turns both ways, waits, a step back
ACTIONS = [0, 0, 4, 2, 0, 0, 3, 0, 1, 4, 0, 3, 3, 0, 2, 0, 0, 4, 4, 0]
FEATURES = ["guide_move", "lane_ahead", "lane_here", "mover_ahead", "progress", "path_heading"]


def _reference(env: str, overrides: list[str], n: int, agent: str = "q") -> RefBatch:
    cfg = compose_config([f"env={env}", f"agent={agent}", *overrides])
    ref = RefBatch.build(scenario_from_env_config(cfg.env), n, ref_config(cfg))
    ref.reset()
    return ref


def _guided_or_wait(ref_env) -> int:
    """The A* guidance's move, or wait when there is none or a mover is ahead: reaches goals."""
    guide, ahead = ref_env.guide(), ref_env.mover_ahead()
    return 4 if guide is None or ahead == 1 else guide


@pytest.mark.parametrize("scheme", REWARD_SCHEMES)
def test_vector_env_pays_the_training_ticks_rewards(scheme):
    """Rewards (shaping and the max_steps collision cost included), observations, ends and
    `is_success` equal the reference tick's (tests/test_reference.py holds it to training's)."""
    # gamma < 1: a collision's missing shaping term shows (it is 0 at gamma 1, the q default)
    overrides = [f"agent.reward={scheme}", "agent.gamma=0.9", "env.mover_phase=fixed",
                 "env.max_steps=30"]  # fmt: skip
    n = 4
    envs = hg.HybridQVectorEnv("dynamic5x16", n, overrides=overrides)
    ref = _reference("dynamic5x16", overrides, n)
    obs, _ = envs.reset(seed=0)
    ends = {SUCCESS: 0, TIMEOUT: 0, COLLISION: 0}
    for t in range(150):
        # env 0 waits (timeouts), env 1 follows the guidance (successes), the others the
        # hand-picked sequence (collisions)
        actions = np.array([ACTIONS[(t + 3 * i) % len(ACTIONS)] for i in range(n)])
        actions[:2] = 4, _guided_or_wait(ref.envs[1])
        want = ref.tick(1.0, [(0.0, int(a)) for a in actions])  # epsilon 1: these actions
        obs, reward, terminated, truncated, info = envs.step(actions)
        assert reward.dtype == np.float64 and reward.tolist() == [w.reward for w in want], t
        assert terminated.tolist() == [w.terminated for w in want]
        assert truncated.tolist() == [w.truncated for w in want]
        for i, w in enumerate(want):
            last = info["final_obs"][i] if w.done else obs[i]
            assert tuple(last[:9]) == (*w.cell, w.heading, *w.sensors, *w.prev_sensors)
            if w.done:
                assert info["final_info"]["is_success"][i] == (w.outcome == SUCCESS)
                assert info["final_info"]["outcome"][i] == w.outcome
                ends[w.outcome] += 1
    assert min(ends.values()) > 0, ends  # every kind of end was compared


@pytest.mark.parametrize("scheme", ["shaped", "unit_safe"])
def test_single_env_pays_the_training_ticks_rewards(scheme):
    """`HybridQEnv` with `agent.reward` and `env.max_steps` overrides: the reference's rewards,
    and `is_success` / `outcome` in the ending step's info."""
    overrides = [f"agent.reward={scheme}", "env.mover_phase=fixed", "env.max_steps=40"]
    env = hg.HybridQEnv("dynamic5x16", overrides=overrides)
    ref = _reference("dynamic5x16", overrides, 1)
    env.reset(seed=0)
    outcomes = set()
    for t in range(200):
        action = _guided_or_wait(ref.envs[0]) if t < 100 else ACTIONS[t % len(ACTIONS)]
        (want,) = ref.tick(1.0, [(0.0, action)])
        _, reward, terminated, truncated, info = env.step(action)
        assert reward == want.reward and (terminated, truncated) == (
            want.terminated,
            want.truncated,
        )
        if terminated or truncated:
            assert info["is_success"] is (want.outcome == SUCCESS)
            assert info["outcome"] == {SUCCESS: "success", COLLISION: "collision"}.get(
                want.outcome, "timeout"
            )
            outcomes.add(want.outcome)
            env.reset()
        else:
            assert info == {}
    assert {SUCCESS, COLLISION} <= outcomes


def _movers(envs, seed) -> np.ndarray:
    """The movers' random phases the reset with `seed` drew."""
    envs.reset(seed=seed)
    return envs.world.state.mover_at.numpy().copy()


def test_vector_env_seeds_one_per_sub_env_and_unseeded_instances_differ():
    n = 8
    a, b = hg.HybridQVectorEnv("dynamic35", n), hg.HybridQVectorEnv("dynamic35", n)
    # an int seed s gives sub-env i the seed s + i, as SyncVectorEnv does
    assert np.array_equal(_movers(a, 3), _movers(b, list(range(3, 3 + n))))
    assert a.np_random_seed == b.np_random_seed  # the world's seed: the same for the same seeds
    assert not np.array_equal(_movers(a, 3), _movers(b, [3] * n))  # each seed counts
    assert not np.array_equal(_movers(a, [3, 4, 5, 6, 7, 8, 9, 11]), _movers(b, 3))
    # unseeded: fresh entropy, not cfg.seed (8 envs x 6 movers equal by chance: never)
    fresh = [_movers(hg.HybridQVectorEnv("dynamic35", n), None) for _ in range(2)]
    assert not np.array_equal(*fresh)
    # a later unseeded reset goes on from the generator: the same as the seeded env's next one
    _movers(a, 3), _movers(b, 3)
    assert np.array_equal(_movers(a, None), _movers(b, None))
    with pytest.raises(gym.error.Error, match=r"a list of num_envs=8 of them"):
        a.reset(seed=[1, 2])


def test_single_env_seeds_and_unseeded_instances_differ():
    def phases(env, seed) -> np.ndarray:
        env.reset(seed=seed)
        return env.vector.world.state.mover_at.numpy().copy()

    a, b = hg.HybridQEnv("dynamic35"), hg.HybridQEnv("dynamic35")
    assert np.array_equal(phases(a, 5), phases(b, 5)) and a.np_random_seed == 5
    assert not np.array_equal(phases(a, 5), phases(b, 6))
    # the vector env's sub-env 0 with the same seed: HybridQEnv is a vector env of one
    assert np.array_equal(phases(a, 5), _movers(hg.HybridQVectorEnv("dynamic35", 1), 5))
    assert not np.array_equal(
        phases(hg.HybridQEnv("dynamic35"), None), phases(hg.HybridQEnv("dynamic35"), None)
    )


def test_metadata_has_render_fps():
    assert hg.HybridQEnv.metadata["render_fps"] == hg.RENDER_FPS > 0
    assert hg.HybridQVectorEnv.metadata["render_fps"] == hg.RENDER_FPS


@pytest.mark.parametrize("space", ["multidiscrete", "box", "one_hot"])
def test_observed_features_and_spaces_pass_the_checker(space):
    env = gym.make(
        "hybridq/Dynamic35-v0", agent="hybrid", obs_features=FEATURES, space=space
    ).unwrapped
    check_env(env)
    obs, _ = env.reset(seed=0)
    assert obs in env.observation_space
    if space == "one_hot":
        assert obs.dtype == np.float32 and obs.sum() == 10 + len(FEATURES)
    else:
        assert obs.shape == (10 + len(FEATURES),)
        assert env.observation_space.dtype == (np.int64 if space == "multidiscrete" else np.float32)


@pytest.mark.parametrize("agent", ["hybrid", "q"])
def test_observed_guidance_features_are_the_reference_envs(agent):
    overrides = ["env.mover_phase=fixed"]
    n = 4
    envs = hg.HybridQVectorEnv(
        "dynamic35", n, agent=agent, overrides=overrides, obs_features=FEATURES
    )
    ref = _reference("dynamic35", overrides, n, agent)
    assert envs.single_observation_space.nvec.tolist()[10:] == [4, 3, 3, 3, 4, 4]
    obs, _ = envs.reset(seed=0)
    rng = np.random.default_rng(5)
    seen = set()
    for _ in range(120):
        want = [[e.feature(f) for f in FEATURES] for e in ref.envs]
        assert obs[:, 10:].tolist() == want
        seen.update(map(tuple, want))
        a = rng.integers(0, 5, n)
        ref.step([int(x) for x in a])  # the world alone: the hybrid would act on its own
        obs, *_ = envs.step(a)
    assert len(seen) > 10  # the features took many values


def test_box_and_one_hot_observe_the_multidiscrete_rows():
    kinds = {
        s: hg.HybridQVectorEnv("dynamic35", 4, obs_features=["mover_ahead"], space=s)
        for s in ("multidiscrete", "box", "one_hot")
    }
    rows = kinds["multidiscrete"].reset(seed=0)[0]
    box = kinds["box"].reset(seed=0)[0]
    hot = kinds["one_hot"].reset(seed=0)[0]
    space = kinds["box"].single_observation_space
    assert box.dtype == np.float32 and np.array_equal(box, rows.astype(np.float32))
    assert (
        space.high.tolist() == (kinds["multidiscrete"].single_observation_space.nvec - 1).tolist()
    )
    base = kinds["one_hot"].observer.one_hot_base
    assert [np.flatnonzero(h).tolist() for h in hot] == (rows + base).tolist()


def test_bad_observation_options_are_one_line_errors():
    with pytest.raises(ValueError, match=r"obs_features: unknown \['sensors'\]"):
        hg.HybridQVectorEnv("static8", 2, obs_features=["sensors"])
    with pytest.raises(ValueError, match=r"obs_features must be a list"):
        hg.HybridQEnv("static8", obs_features="guide_move")
    with pytest.raises(ValueError, match=r"space must be one of multidiscrete, box, one_hot"):
        hg.HybridQEnv("static8", space="image")
