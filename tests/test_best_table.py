"""The kept table and the settled stop (learning/best_table.py, train.py: keep_best,
settle_evals)."""

from __future__ import annotations

import json

import pytest
import torch

from hybridq.config.schema import PERIODIC_EVAL_SEED_OFFSET, ConfigError, compose_config, validate
from hybridq.evaluate import evaluate
from hybridq.learning.best_table import BestTable, eval_score
from hybridq.learning.qtable import QTable
from hybridq.records.run_files import load_checkpoint
from hybridq.train import train


def _result(success: float, collision: float = 0.0, steps: float | None = 10.0) -> dict:
    return {"success_rate": success, "collision_rate": collision, "mean_steps": steps}


def test_the_order_of_evaluations():
    assert eval_score(_result(0.9)) > eval_score(_result(0.8))
    assert eval_score(_result(0.9, 0.0)) > eval_score(_result(0.9, 0.05))
    assert eval_score(_result(0.9, 0.0, 10)) > eval_score(_result(0.9, 0.0, 11))
    assert eval_score(_result(0.0, 0.0, 10)) > eval_score(_result(0.0, 0.0, None))


def test_best_table_keeps_the_first_of_the_best_and_counts_since():
    best, table = BestTable(), torch.zeros(3, 2)
    assert best.offer(_result(0.5), table + 1, 100)
    assert not best.offer(_result(0.5), table + 2, 200)  # equal: the earlier one stays
    assert best.offer(_result(0.7), table + 3, 300)
    assert not best.offer(_result(0.6), table + 4, 400)
    assert best.episode == 300 and best.since == 1 and torch.equal(best.values, table + 3)
    # the copy is the table then, not a view of the live one
    live = table + 5
    best.offer(_result(0.8), live, 500)
    live += 1
    assert torch.equal(best.values, table + 5)


def test_settled_only_after_a_perfect_evaluation():
    best, table = BestTable(), torch.zeros(2, 2)
    best.offer(_result(0.9), table, 1)
    for k in range(5):
        best.offer(_result(0.5), table, 2 + k)
    assert best.since == 5 and not best.settled(3)  # never perfect: goes on
    best.offer(_result(1.0), table, 10)
    best.offer(_result(1.0, 0.0, 12.0), table, 11)
    best.offer(_result(0.9), table, 12)
    assert not best.settled(3) and best.settled(2) and not best.settled(0)


def test_best_table_state_round_trip():
    best, table = BestTable(), torch.zeros(4, 3)
    table[1, 2] = -1.5
    best.offer(_result(0.75, 0.05, 20.0), table, 700)
    best.offer(_result(0.5), table, 800)
    state = best.state_dict()
    state["best_table"]["values"] = torch.zeros(4, 3).index_put_(
        (torch.tensor([1]), torch.tensor([2])), torch.tensor([-1.5])
    )  # as load_checkpoint gives it back: whole
    again = BestTable()
    again.load_state_dict(state, torch.zeros(4, 3))
    assert (again.score, again.episode, again.since) == (best.score, 700, 1)
    assert torch.equal(again.values, table)
    with pytest.raises(ValueError, match="does not fit"):
        again.load_state_dict(state, torch.zeros(5, 3))
    again.load_state_dict({"best_table": None}, table)
    assert again.values is None and again.score is None


def test_a_run_keeps_its_best_periodic_table(tmp_path):
    """The kept table is the one of the best periodic evaluation (by `eval_score`), and
    evaluated again on the periodic episodes it gives that evaluation's numbers."""
    overrides = [
        "env=crowd_maze4", "agent=hybrid", "agent.episodes=1200", "num_envs=32",
        "eval_every=100", "periodic_eval_episodes=16", "eval_episodes=16", "settle_evals=0",
        "plots=false", "progress_bar=false",
    ]  # fmt: skip
    seen: list[tuple[int, dict]] = []
    cfg = compose_config(overrides)
    result = train(cfg, tmp_path, on_eval=lambda episodes, _s, r: seen.append((episodes, r)))
    assert len(seen) == 12
    want_episode, want = max(seen, key=lambda e: eval_score(e[1]))  # (the first of equals)
    assert result["kept_episode"] == want_episode
    assert want_episode not in (seen[0][0], seen[-1][0])  # (neither the first nor the last)
    saved = json.loads((tmp_path / "eval.json").read_text())
    assert saved["kept_episode"] == want_episode and saved["episodes_planned"] == 1200
    assert saved["stopped"].startswith("planned")
    table = QTable(*load_checkpoint(tmp_path)["q_table"].shape)
    table.values.copy_(load_checkpoint(tmp_path)["q_table"])
    again = evaluate(cfg, table, episodes=16, seed=int(cfg.seed) + PERIODIC_EVAL_SEED_OFFSET)
    for key in ("success_rate", "collision_rate", "mean_steps"):
        assert again[key] == want[key], key


def test_a_run_stops_once_settled_and_says_why(tmp_path, caplog):
    overrides = [
        "env=dynamic35", "agent=hybrid", "num_envs=64", "eval_every=500",
        "periodic_eval_episodes=20", "eval_episodes=20", "plots=false", "progress_bar=false",
    ]  # fmt: skip
    seen: list[tuple[int, dict]] = []
    caplog.set_level("INFO", logger="hybridq.train")
    result = train(
        compose_config(overrides), tmp_path, on_eval=lambda e, _s, r: seen.append((e, r))
    )
    assert result["episodes"] < result["episodes_planned"] == 10000
    kept = [r for e, r in seen if e == result["kept_episode"]]
    assert kept and kept[0]["success_rate"] == 1.0
    after = [r for e, r in seen if e > result["kept_episode"]]
    assert len(after) == 3 and all(eval_score(r) <= eval_score(kept[0]) for r in after)
    assert result["stopped"].startswith("settled: 3 periodic evaluations")
    said = [r.getMessage() for r in caplog.records if r.name == "hybridq.train"]
    assert any(
        f"trained {result['episodes']} episodes (settled" in m
        and f"kept the table of episode {result['kept_episode']}" in m
        for m in said
    ), said


def test_settle_evals_is_checked():
    validate(compose_config(["settle_evals=0", "keep_best=false"]))
    with pytest.raises(ConfigError, match="settle_evals"):
        validate(compose_config(["settle_evals=-1"]))
