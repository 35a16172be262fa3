"""The deep-RL baselines (hybridq.baseline): the greedy evaluation plays the hybrid's evaluation
episodes and counts them as `run_greedy` does; a tiny budgeted run gives the same row twice; the
reach columns; bad arguments."""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

from hybridq import baseline, compare  # noqa: E402
from hybridq.baseline import GUIDANCE, GreedyEvaluator, greedy_eval, reach_fields  # noqa: E402
from hybridq.config.build import build  # noqa: E402
from hybridq.config.schema import EVAL_SEED_OFFSET, compose_config  # noqa: E402
from hybridq.evaluate import evaluate  # noqa: E402
from hybridq.rl_interface import OBS_FIELDS  # noqa: E402

# relative5's action for each guide_move value (the guided direction relative to the heading:
# forward, left, back, right)
GUIDED_ACTION = np.array([0, 2, 1, 3])


@pytest.fixture(autouse=True)
def one_torch_thread():
    """SB3's small networks on one thread, as `hybridq-baseline --threads` defaults to (two
    threads on a busy machine: docs/performance.md)."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


class Fixed:
    """A policy that always takes one action."""

    def __init__(self, action: int) -> None:
        self.action = action

    def predict(self, obs, deterministic=True):
        return np.full(len(obs), self.action), None


class Guided:
    """A policy that takes the hybrid's guided move (observed as `guide_move`)."""

    def predict(self, obs, deterministic=True):
        return GUIDED_ACTION[obs[:, len(OBS_FIELDS)]], None


def test_a_waiting_policy_times_out_cut_as_a_loop():
    waiting = greedy_eval(Fixed(4), "static8", 6, seed=0, overrides=["env.max_steps=9"])
    assert waiting["success_rate"] == 0.0 and waiting["collision_rate"] == 0.0
    assert waiting["timeout_rate"] == 1.0 and waiting["mean_steps"] is None
    assert waiting["cut_episodes"] == 6  # the same state each tick: cut, not played to 9


def test_the_guidance_alone_on_static8_is_optimal():
    r = greedy_eval(Guided(), "static8", 5, seed=3, agent="hybrid", obs_features=GUIDANCE)
    assert r["success_rate"] == 1.0 and r["collision_rate"] == 0.0
    assert r["mean_steps"] == r["optimal_steps"] == 18.0  # BFS: 18 steps start to goal
    assert r["optimality_ratio"] == 1.0


def test_the_evaluation_plays_the_hybrids_evaluation_episodes():
    """Same eval seed: the same mover phases at the start as hybridq.evaluate's world, so the
    same optimum per episode; evaluating twice gives the same numbers."""
    seed = 2 + EVAL_SEED_OFFSET
    ev = GreedyEvaluator("dynamic5x16", 40, seed, agent="hybrid", obs_features=GUIDANCE)
    first = ev(Guided())
    ev.venv.world.seed(seed)
    ev.venv.reset()
    cfg = compose_config(["env=dynamic5x16", "agent=hybrid", "seed=2", "eval_episodes=40"])
    parts = build(cfg, num_envs=40, seed=seed)
    parts.world.reset()
    assert np.array_equal(ev.venv.world.state.mover_at, parts.world.state.mover_at)
    assert np.array_equal(ev.venv.world.state.mover_dir, parts.world.state.mover_dir)
    hybrid = evaluate(cfg, parts.table)
    assert ev.optimal.tolist() == hybrid["optimal_steps_per_episode"]
    assert len(set(ev.optimal.tolist())) > 1  # the phases differ between envs
    assert 0.0 < first["success_rate"] < 1.0  # guidance alone meets the movers sometimes
    assert ev(Guided()) == first


def test_reach_fields():
    points = [
        {"env_steps": 10, "train_seconds": 1.0, "success_rate": 0.2},
        {"env_steps": 20, "train_seconds": 2.0, "success_rate": 0.5},
        {"env_steps": 30, "train_seconds": 3.0, "success_rate": 0.4},
    ]
    r = reach_fields(points, hybrid_success=0.45)
    assert r == {
        "best_success": 0.5, "steps_to_best": 20, "seconds_to_best": 2.0,
        "steps_to_hybrid": 20, "seconds_to_hybrid": 2.0,
    }  # fmt: skip
    never = reach_fields([{**p, "success_rate": 0.0} for p in points], hybrid_success=1.0)
    assert never["best_success"] == 0.0
    assert never["steps_to_best"] is None and never["steps_to_hybrid"] is None
    assert "not within budget" in baseline.summary_table(
        [{"env": "e", "agent": "ppo", "guidance": False, "seed": 0, "success_rate": 0.0,
          "collision_rate": 0.0, "optimality_ratio": None, "env_steps": 30,
          "train_seconds": 3.0, **never}]
    )  # fmt: skip


def test_a_tiny_step_budget_gives_the_same_row_twice():
    kw = dict(
        budget_seconds=None, budget_steps=1024, eval_every=512, eval_episodes=8, n_envs=8,
        guidance=True, hybrid_success=1.0,
    )  # fmt: skip
    a = baseline.run_deep("ppo", "static8", 0, **kw)
    b = baseline.run_deep("ppo", "static8", 0, **kw)
    assert a["env_steps"] == 1024 and a["stopped_by"] == "steps" and a["agent"] == "ppo"
    assert a["features"] == list(GUIDANCE) == ["guide_move", "lane_ahead", "lane_here",
                                               "mover_ahead"]  # fmt: skip
    assert [p["env_steps"] for p in a["evaluations"]] == [512, 1024]
    timed = ("train_seconds", "seconds_to_best", "seconds_to_hybrid", "evaluations")
    assert {k: v for k, v in a.items() if k not in timed} == {
        k: v for k, v in b.items() if k not in timed
    }
    rates = [p["success_rate"] for p in a["evaluations"]]
    assert rates == [p["success_rate"] for p in b["evaluations"]]
    assert a["success_rate"] == rates[-1] and a["best_success"] == max(rates)


def one_error_line(text: str) -> str:
    lines = [ln for ln in text.strip().splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), text
    return lines[0]


@pytest.mark.parametrize(
    ("argv", "named"),
    [
        (["--algos", "a2c"], "unknown algorithm 'a2c'"),
        (["--maps", "static8,nowhere"], "unknown env 'nowhere'"),
        (["--seeds", "-1"], "--seeds: -1 is not allowed"),
        (["--seeds", str(2**32)], "--seeds"),
        (["--observations", "images"], "--observations"),
        (["--json", "/nonexistent/rows.json"], "--json"),
    ],
)
def test_bad_arguments_are_one_error_line(argv, named, capsys):
    assert baseline.main(argv) == 2
    captured = capsys.readouterr()
    assert named in one_error_line(captured.err) and captured.out == ""


def test_compare_deep_is_the_baseline_command(tmp_path, capsys):
    assert compare.main(["--deep", "a2c"]) == 2
    assert "unknown algorithm 'a2c'" in one_error_line(capsys.readouterr().err)
    out = tmp_path / "rows.json"
    argv = [
        "--deep=ppo", "--maps", "static8", "--seeds", "0", "--observations", "plain",
        "--budget-steps", "512", "--eval-every", "8192", "--eval-episodes", "4", "--json",
        str(out),
    ]  # fmt: skip
    assert compare.main(argv) == 0
    text = capsys.readouterr().out
    rows = json.loads(out.read_text())["rows"]
    assert [(r["agent"], r["guidance"]) for r in rows] == [("hybrid", True), ("ppo", False)]
    assert rows[0]["success_rate"] == 1.0 and rows[1]["env_steps"] == 64 * 128  # one rollout
    assert "| static8 | hybrid (defaults) | 0 | 100.0% |" in text
    assert "| static8 | PPO plain obs | 0 |" in text
