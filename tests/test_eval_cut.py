"""Greedy evaluation cuts the episodes that loop (`greedy.LoopCut`) without changing a result:
every eval.json field (steps, outcomes, returns, collisions, the recorded route) is the same as
running them to `max_steps`, and `cut_episodes` says how many were cut.
"""

from __future__ import annotations

import pytest
import torch

from hybridq.config.build import build
from hybridq.config.schema import compose_config
from hybridq.evaluate import evaluate
from hybridq.learning.greedy import loop_cut_applies, run_greedy


def _biased_table(overrides: list[str], action: int, bias: float):
    """A random table that prefers `action`: some episodes reach the goal, some loop."""
    cfg = compose_config(overrides)
    parts = build(cfg)
    g = torch.Generator().manual_seed(1)
    v = torch.rand(parts.table.values.shape, generator=g) - 0.5
    v[:, action] += bias
    parts.table.values.copy_(v)
    return cfg, parts.table


@pytest.mark.parametrize(
    ("overrides", "action", "bias", "all_cut"),
    [
        # hybrid on movers (no shield): some episodes succeed, the ones stepping back loop
        (
            ["env=dynamic5x16", "agent=hybrid", "eval_episodes=60", "agent.blind_moves=avoid"],
            1,
            0.2,
            False,
        ),  # fmt: skip
        # q waiting for ever among movers: the loop is the movers' common period
        (["env=dynamic35", "agent=q", "eval_episodes=20"], 4, 0.9, True),
    ],
)
def test_cut_gives_the_results_of_running_to_max_steps(overrides, action, bias, all_cut) -> None:
    cfg, table = _biased_table(overrides, action, bias)
    full = evaluate(cfg, table, record_env=0, cut_loops=False)
    cut = evaluate(cfg, table, record_env=0, cut_loops=True)
    assert full["cut_episodes"] == 0 and full["cut_rule"] == "off"
    assert cut["cut_episodes"] > 0 and "max_steps" in cut["cut_rule"]
    if all_cut:
        assert cut["cut_episodes"] == cut["eval_episodes"]
    else:
        assert 0 < full["success_rate"] < 1
    timeouts = full["outcome_per_episode"].count("timeout")
    assert cut["cut_episodes"] <= timeouts
    assert {k: v for k, v in cut.items() if not k.startswith("cut_")} == {
        k: v for k, v in full.items() if not k.startswith("cut_")
    }


def test_cut_needs_a_policy_of_the_world_state_alone() -> None:
    cfg = compose_config(["env=static8", "agent=q"])
    parts = build(cfg)
    assert loop_cut_applies(parts.agent)

    class Stateful(type(parts.agent)):
        pass

    parts.agent.__class__ = Stateful  # a subclass may keep state of its own: no cut
    assert not loop_cut_applies(parts.agent)


def test_evaluate_is_the_library_run_on_the_parts_a_config_builds() -> None:
    cfg, table = _biased_table(["env=dynamic5x16", "agent=hybrid", "eval_episodes=30"], 0, 0.3)
    parts = build(cfg, num_envs=30, seed=7, table=table)
    direct = run_greedy(parts.world, parts.agent, parts.rewards, parts.scenarios, seed=7,
                        record_env=3)  # fmt: skip
    assert evaluate(cfg, table, seed=7, record_env=3) == {
        "eval_episodes": 30, "eval_seed": 7, **direct
    }  # fmt: skip


def test_evaluating_again_reuses_the_parts_and_their_optimal_steps(monkeypatch) -> None:
    """Training's periodic evaluations: the second one reuses the built parts and the optimal
    steps searched for the same starts, and gives what a fresh build gives."""
    from hybridq import evaluate as evaluate_module
    from hybridq.learning import greedy

    searches = []
    search = greedy.start_optima
    monkeypatch.setattr(greedy, "start_optima", lambda *a: searches.append(1) or search(*a))
    cfg, table = _biased_table(["env=dynamic35", "agent=hybrid", "eval_episodes=12"], 0, 0.3)
    evaluate_module.forget_eval_parts()
    first = evaluate(cfg, table, record_env=0)
    table.values[:, 0] -= 0.6  # training went on: another policy, the same starts
    again = evaluate(cfg, table, record_env=0)
    assert len(searches) == 1
    evaluate_module.forget_eval_parts()
    fresh = evaluate(cfg, table, record_env=0)
    assert len(searches) == 2
    assert again == fresh and again != first
    assert max(again["optimal_steps_per_episode"]) > 0
