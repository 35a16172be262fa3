"""The bench's harness and report lines (the measurements themselves are the bench's job)."""

from __future__ import annotations

import json
import math
import sys
from collections.abc import Sequence

import pytest

from hybridq import bench


def _row(num_envs: int, threads: int, rate: float) -> dict:
    return {"env": "e", "agent": "hybrid", "num_envs": num_envs, "threads": threads,
            "train_steps_per_s": rate}  # fmt: skip


def test_thread_ratios_name_the_lowest_and_highest_pair() -> None:
    doc = {
        "results": [_row(64, 1, 100.0), _row(64, 2, 85.0), _row(1024, 1, 100.0),
                    _row(1024, 2, 140.0), _row(4096, 1, 50.0), _row(4096, 2, 60.0)],
    }  # fmt: skip
    lines = bench._threads_lines(doc)
    assert lines[1] == (
        "2 threads / 1 thread (full tick), same run: 3 pairs, lowest 0.85x (e B=64), "
        "highest 1.40x (e B=1024)"
    )


def test_floor_tick_does_the_work_it_names() -> None:
    """The floor kernel against a plain-Python tick: both rows' maxima, the update of the
    state's first maximum (a repeated state sees its earlier write), and SPEC 2's mover rule
    (`advance_mover` on the cell indices), including a one-cell patrol."""
    import numpy as np

    from hybridq.maps.movers import advance_mover
    from hybridq.tick_floor import floor_tick

    rng = np.random.default_rng(3)
    q = rng.standard_normal((7, 5)).astype(np.float32)
    q[2, 1] = q[2, 3] = q[2].max() + 1  # a tie: the first maximum is updated
    states, next_states = np.array([2, 4, 2, 0]), np.array([6, 2, 5, 0])  # (2, 1) falls
    length = np.array([[5, 1, 4]] * 4)
    along = np.array([[4, 0, 0], [0, 0, 3], [2, 0, 1], [1, 0, 2]])
    direction = np.array([[1, 1, -1], [-1, -1, 1], [1, 1, -1], [-1, 1, 1]])
    q0, want_q, want_along, want_dir = q.copy(), q.copy(), along.copy(), direction.copy()
    alpha, gamma = np.float32(0.1), np.float32(0.99)
    for b in range(4):
        s, s2 = states[b], next_states[b]
        a = int(np.argmax(want_q[s]))
        best, boot = want_q[s, a], want_q[s2].max()
        want_q[s, a] = best + alpha * (gamma * boot - best)
        for m in range(3):
            want_along[b, m], want_dir[b, m] = advance_mover(
                int(want_along[b, m]), int(want_dir[b, m]), 0, int(length[b, m]) - 1
            )
    floor_tick(q, states, next_states, length, along, direction, alpha, gamma)
    assert np.array_equal(q, want_q) and (q != q0).sum() == 4  # 2, 1 then 2, 3; 4; 0
    assert np.array_equal(along, want_along) and np.array_equal(direction, want_dir)


def test_floor_lines_give_the_tick_over_its_floor() -> None:
    rows = [
        {"env": "dynamic35", "agent": "hybrid", "num_envs": b, "threads": t,
         "train_steps_per_s": 4e6, "floor_steps_per_s": 8e6, "train_vs_floor": 2.0}
        for b in (1024, 4096) for t in (1, 2)
    ]  # fmt: skip
    rows.append({"env": "static8", "agent": "hybrid", "num_envs": 64, "threads": 1,
                 "train_steps_per_s": 1e6})  # fmt: skip
    lines = bench._floor_lines({"results": rows})
    assert len(lines) == 4  # a blank, the heading, the two 1-thread rows with a floor
    assert lines[2] == (
        "  dynamic35   hybrid   B=1024  tick 250 ns/env-step, floor 125 ns: 2.00x the floor"
    )
    assert bench._floor_lines({"results": rows[-1:]}) == []


def test_one_thread_fns_are_timed_once_a_round_whatever_the_thread_counts() -> None:
    """The floor runs one thread: one window a round under `(name, 1)`, also in a run of
    `--threads 2` alone."""
    import torch

    calls = {"tick": 0, "floor": 0}

    def counting(name):
        def run() -> int:
            calls[name] += 1
            return 1

        return run

    threads = torch.get_num_threads()
    try:
        rates = bench.interleaved_rates(
            {k: counting(k) for k in calls}, [2], 0.001, 3, one_thread=("floor",)
        )
    finally:
        torch.set_num_threads(threads)
    assert set(rates) == {("tick", 2), ("floor", 1)}
    assert all(r["best"] > 0 for r in rates.values())


def test_train_figures_alternate_the_interpreters_and_take_median_ratios() -> None:
    """A fake runner: the order of the runs (a warm-up each, then each figure with both
    interpreters, the order reversed every other round), the compile time as the cold run
    minus the same round's warm run, and each ratio the median of the rounds' new/baseline."""
    calls: list[tuple[str, str, bool]] = []
    # per round (base, new): default wall, cold wall, long env-steps/s
    walls = {"base": [10.0, 10.0, 12.0], "new": [10.0, 11.0, 6.0]}
    colds = {"base": [70.0, 60.0, 62.0], "new": [40.0, 41.0, 36.0]}
    rates = {"base": [100.0, 100.0, 100.0], "new": [90.0, 120.0, 110.0]}

    def fake_run(python: str, overrides: Sequence[str], cold: bool) -> dict:
        kind = "warm" if tuple(overrides) == bench.WARM_RUN else overrides[0]
        calls.append((python, kind, cold))
        r = sum(1 for c in calls if c[:2] == (python, kind) and c[2] == cold) - 1
        if kind == "env=static35":
            wall = (colds if cold else walls)[python][r]
            return {"wall_seconds": wall}
        if kind == "env=static8":
            return {"wall_seconds": 1.0, "env_steps_per_s": rates[python][r],
                    "episodes_per_s": rates[python][r] / 10}  # fmt: skip
        return {"wall_seconds": 0.5}

    plan = bench.run_plan(None, ["env=static8"], 50, cold=True)
    out = bench.train_figures({"baseline": "base", "new": "new"}, plan, 3, run=fake_run)
    assert calls[:2] == [("base", "warm", False), ("new", "warm", False)]
    round_kinds = [("env=static35", False), ("env=static35", True), ("env=static8", False)]
    order = [[("base",), ("new",)], [("new",), ("base",)], [("base",), ("new",)]]
    want = [(py, kind, cold) for r in range(3) for kind, cold in round_kinds
            for (py,) in order[r]]  # fmt: skip
    assert calls[2:] == want
    assert out["samples"]["new"][1]["first_run_compile_seconds"] == 30.0  # 41 - 11
    ratios = out["ratios"]
    assert ratios["default_run_seconds"] == 1.0  # median of 1.0, 1.1, 0.5
    assert ratios["first_run_compile_seconds"] == pytest.approx(0.6)  # 30/60, 30/50, 30/50
    assert ratios["long_run_env_steps_per_s"] == pytest.approx(1.1)  # 0.9, 1.2, 1.1
    assert out["median"]["baseline"]["default_run_seconds"] == 10.0
    best = out["best_ratios"]  # the best rounds: shortest times, highest rates
    assert best["default_run_seconds"] == 0.6 and best["first_run_compile_seconds"] == 0.6
    assert best["long_run_env_steps_per_s"] == pytest.approx(1.2)
    lines = bench._train_run_lines({"train_runs": {**out, "load_average": {
        "start": [1.0], "end": [2.0]}}})  # fmt: skip
    compile_line = next(x for x in lines if x.startswith("  first run's compile time"))
    assert compile_line.endswith("0.600x  0.600x  <= 0.6: met")
    long_line = next(x for x in lines if x.startswith("  long run, env-steps/s"))
    assert "100/s" in long_line and "110/s" in long_line and long_line.endswith(": met")


def test_bench_compares_this_python_with_itself(capsys: pytest.CaptureFixture[str]) -> None:
    """End to end, cheaply: this interpreter as its own baseline, one round of a short long run
    (no static35 runs; no cold-kernel run, which compiles for a minute): the figures read from
    the runs' eval.json, and ratios positive and finite."""
    argv = ["--runs-only", "--json", "--baseline-python", sys.executable, "--repeats", "1",
            "--episodes", "0", "--long-run", "env=static8 num_envs=64 eval_every=0 plots=false",
            "--long-episodes", "400"]  # fmt: skip
    assert bench.main(argv) == 0
    doc = json.loads(capsys.readouterr().out)
    runs = doc["train_runs"]
    assert runs["pythons"] == {"baseline": sys.executable, "new": sys.executable}
    assert runs["plan"] == {"long": ["env=static8", "num_envs=64", "eval_every=0", "plots=false",
                                     "agent.episodes=400"]}  # fmt: skip
    figures = {"long_run_env_steps_per_s", "long_run_episodes_per_s", "long_run_seconds"}
    assert set(runs["ratios"]) == figures
    assert all(math.isfinite(v) and v > 0 for v in runs["ratios"].values())
    for name in ("baseline", "new"):
        (sample,) = runs["samples"][name]
        assert set(sample) == figures and all(v > 0 for v in sample.values())
        # static8: 400 episodes of at most 4*8*8 steps each
        steps_per_episode = sample["long_run_env_steps_per_s"] / sample["long_run_episodes_per_s"]
        assert 1 <= steps_per_episode <= 256
    assert doc["results"] == []


def test_a_failing_run_is_one_error_line(capsys: pytest.CaptureFixture[str]) -> None:
    argv = ["--runs-only", "--episodes", "0", "--long-run", "env=nosuchenv",
            "--long-episodes", "10"]  # fmt: skip
    assert bench.main(argv) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and "nosuchenv" in err[0]


def test_sb3_figures_time_the_adapter_and_ppo_on_both_vec_envs(monkeypatch) -> None:
    pytest.importorskip("stable_baselines3")
    monkeypatch.setattr(bench, "SB3_ENVS", 64)
    monkeypatch.setattr(bench, "PPO_ENVS", 8)
    monkeypatch.setattr(bench, "PPO_STEPS", 1024)  # one rollout of 8 x 128 steps each
    sb = bench.sb3_figures(0.05, 1)
    assert sb["num_envs"] == 64 and sb["ppo_envs"] == 8
    rates = ("adapter_steps_per_s", "world_steps_per_s", "ppo_fps_adapter", "ppo_fps_dummy_vec_env")
    assert all(math.isfinite(sb[k]) and sb[k] > 0 for k in rates)
    # 1024 random-action steps on dynamic35 end episodes, whose is_success SB3 collects
    assert sb["ppo_logged_success_rate"] is True
    assert "on a DummyVecEnv; rollout/success_rate logged: yes" in bench.format_report(
        {"machine": {"cpu": "x", "cores": 2, "logical_cpus": 2, "python": "3", "torch": "t",
                     "numpy": "n", "load_average": [0.0]},
         "results": [], "sb3": sb, "memory": {"q_table_bytes": {}, "peak_rss_bytes": 0},
         "seconds": 1.0}
    )  # fmt: skip
