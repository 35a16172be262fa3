"""The compiled greedy evaluation (`learning/fused_greedy.py`, `backend=fused`) against the
torch loop (`backend=torch`), bit for bit: every eval.json field, the recorded route included.

The tables are random (seeded), some biased towards one action, so that the cases cover what an
evaluation meets: episodes that succeed, collide, time out, loop (and are cut), hits that do not
end the episode, several scenarios, each agent's guidance, and the shield.
"""

from __future__ import annotations

import pytest
import torch

from hybridq.config.build import build
from hybridq.config.schema import compose_config
from hybridq.evaluate import evaluate
from hybridq.learning import greedy
from tests.test_fused import ROOM32_FOUR_STARTS

# (overrides, (action, bias) added to the random table or None, what the case must show)
CASES = {
    "static8-q-shaped-loops": (["env=static8", "agent=q", "agent.reward=shaped"], None, "cut"),
    "static35-hybrid": (["env=static35", "agent=hybrid"], None, "success"),
    "dynamic5x16-hybrid-avoid": (
        ["env=dynamic5x16", "agent=hybrid", "agent.blind_moves=avoid"],
        (1, 0.2),
        "cut",
    ),  # fmt: skip
    "dynamic35-q-waits": (["env=dynamic35", "agent=q"], (4, 0.9), "cut"),
    "dynamic35-hybrid-shaped": (
        ["env=dynamic35", "agent=hybrid", "agent.reward=shaped"],
        None,
        "success",
    ),  # fmt: skip
    "dynamic5x16-q-hits-go-on": (
        ["env=dynamic5x16", "agent=q", "env.collision_ends_episode=false", "env.max_steps=40"],
        None,
        "hits",
    ),  # fmt: skip
    "dynamic5x16-hybrid-absolute6-fixed": (
        ["env=dynamic5x16", "agent=hybrid", "agent.actions=absolute6", "env.mover_phase=fixed"],
        None,
        "cut",
    ),  # fmt: skip
    "corridor20-regions": (["env=corridor20", "agent=regions"], None, "collision"),
    "room32-hybrid-avoid-movers-ahead": (
        [
            *ROOM32_FOUR_STARTS,
            "agent=hybrid",
            "agent.blind_moves=avoid",
            "agent.danger_source=movers",
            "agent.features=[heading,sensors,prev_sensors,goal_direction,progress,mover_ahead]",
        ],
        None,
        "scenarios",
    ),  # fmt: skip
}
EPISODES = 40


def _table(overrides: list[str], bias: tuple[int, float] | None):
    parts = build(compose_config([*overrides, "num_envs=2"]))
    g = torch.Generator().manual_seed(1)
    v = torch.rand(parts.table.values.shape, generator=g) - 0.5
    if bias is not None:
        v[:, bias[0]] += bias[1]
    parts.table.values.copy_(v)
    return parts.table


def _both(overrides: list[str], table, **kwargs) -> tuple[dict, dict]:
    run = {
        backend: evaluate(
            compose_config([*overrides, f"eval_episodes={EPISODES}", f"backend={backend}"]),
            table,
            **kwargs,
        )  # fmt: skip
        for backend in ("torch", "fused")
    }
    return run["torch"], run["fused"]


@pytest.mark.parametrize("case", list(CASES))
def test_fused_evaluation_is_the_torch_one(case):
    overrides, bias, shows = CASES[case]
    table = _table(overrides, bias)
    for record_env in (0, EPISODES - 1):
        slow, fast = _both(overrides, table, record_env=record_env)
        assert fast == slow
    outcomes = fast["outcome_per_episode"]
    shown = {
        "cut": fast["cut_episodes"] > 0,
        "success": "success" in outcomes,
        "collision": "collision" in outcomes,
        "hits": fast["collision_rate"] > 0 and "collision" not in outcomes,
        "scenarios": len(fast.get("per_scenario", [])) > 1,
    }
    assert shown[shows], (shows, fast["outcome_per_episode"], fast["cut_episodes"])
    assert len(fast["route"]) == fast["steps_per_episode"][-1] + 1  # a tick each, and the end


def test_fused_evaluation_without_the_cut():
    overrides, bias, _ = CASES["dynamic35-q-waits"]
    table = _table(overrides, bias)
    slow, fast = _both(overrides, table, record_env=0, cut_loops=False)
    assert fast == slow and fast["cut_episodes"] == 0 and fast["timeout_rate"] == 1.0


@pytest.mark.parametrize("case", ["dynamic5x16-hybrid-avoid", "corridor20-regions"])
def test_fused_evaluation_on_two_threads_is_the_torch_one(case, two_threads):
    from hybridq.world import kernels

    assert (kernels.max_threads(EPISODES) > 1) == (kernels.numba.config.NUMBA_NUM_THREADS > 1)
    overrides, bias, _ = CASES[case]
    slow, fast = _both(overrides, _table(overrides, bias), record_env=3)
    assert fast == slow


def test_fused_backend_runs_no_torch_tick(monkeypatch):
    def no_torch_loop(*args, **kwargs):
        raise AssertionError("the torch loop ran")

    monkeypatch.setattr(greedy, "_torch_episodes", no_torch_loop)
    overrides, bias, _ = CASES["static8-q-shaped-loops"]
    cfg = compose_config([*overrides, "eval_episodes=8"])
    assert evaluate(cfg, _table(overrides, bias), record_env=0)["cut_episodes"] == 8


def test_an_agent_the_kernel_does_not_know_is_evaluated_by_torch():
    from hybridq.learning.agents import HybridAgent

    class MyHybrid(HybridAgent):  # a user's extension: its act() must be the one that runs
        def act(self, obs, states, epsilon, generator):
            self.acted = getattr(self, "acted", 0) + 1
            return super().act(obs, states, epsilon, generator)

    cfg = compose_config(["env=static8", "agent=hybrid", "num_envs=4"])
    parts = build(cfg)
    agent = MyHybrid(parts.world, parts.encoder, parts.table)
    mine = greedy.run_greedy(parts.world, agent, parts.rewards, parts.scenarios, seed=0)
    assert agent.acted == max(mine["steps_per_episode"])  # its act() ran every tick
    plain = HybridAgent(parts.world, parts.encoder, parts.table)  # compiled, the same policy
    fused = greedy.run_greedy(parts.world, plain, parts.rewards, parts.scenarios, seed=0)
    assert mine["cut_rule"] == "off"  # a subclass may keep a state of its own: no cut
    assert {k: v for k, v in mine.items() if not k.startswith("cut_")} == {
        k: v for k, v in fused.items() if not k.startswith("cut_")
    }


def test_a_run_loads_the_kernel_its_evaluations_call(monkeypatch):
    """`train` compiles (or loads) the evaluation kernel before training for the training
    world; the evaluations' worlds (other sizes) must call that same compilation."""
    from hybridq.learning import fused_greedy as fg

    signatures = []
    make_args = fg._kernel_args

    def kernel_args(*args):
        out = make_args(*args)
        signatures.append(tuple(fg.numba.typeof(a) for a in out))
        return out

    monkeypatch.setattr(fg, "_kernel_args", kernel_args)
    cfg = compose_config(["env=dynamic35", "agent=hybrid", "num_envs=16", "eval_episodes=8"])
    parts = build(cfg)
    parts.world.reset()  # as TrainLoop does
    fg.load_kernel(parts.world, parts.agent, parts.rewards)
    evaluate(cfg, parts.table, record_env=0)
    evaluate(cfg, parts.table, episodes=5)
    assert len(signatures) == 3 and len(set(signatures)) == 1
