"""The bench's report lines (the measurements themselves are the bench's job, not the tests')."""

from __future__ import annotations

from hybridq import bench
from hybridq.world.kernels import PARALLEL_MIN_ENVS


def _row(num_envs: int, threads: int, rate: float) -> dict:
    return {"env": "e", "agent": "hybrid", "num_envs": num_envs, "threads": threads,
            "train_steps_per_s": rate}  # fmt: skip


def test_thread_ratios_split_where_both_settings_run_the_same_kernels() -> None:
    small, large = PARALLEL_MIN_ENVS // 4, PARALLEL_MIN_ENVS
    doc = {
        "results": [_row(small, 1, 100.0), _row(small, 2, 85.0), _row(large, 1, 100.0),
                    _row(large, 2, 140.0), _row(4 * large, 1, 50.0), _row(4 * large, 2, 60.0)],
    }  # fmt: skip
    lines = bench._threads_lines(doc)
    assert lines[1].startswith("2 threads / 1 thread (full tick), same run: 3 pairs, lowest 0.85x")
    assert lines[2].startswith(f"  B >= {large} ") and "lowest 1.20x, highest 1.40x" in lines[2]
    assert lines[3].startswith(f"  B < {large} ") and lines[3].endswith(": 0.85x to 0.85x")
    summary = bench._summary_lines(doc)
    assert summary[-1] == (
        f"  2 threads / 1 thread lowest: 0.85x (B >= {large}: 1.20x; same-kernel rows (noise) "
        "0.85-0.85x)"
    )


def test_summary_gives_world_step_with_and_without_reading_its_tensors() -> None:
    row = {"env": "dynamic35", "agent": "hybrid", "num_envs": 1, "threads": 1,
           "train_steps_per_s": 25000.0, "train_vs_reference": 2.5, "env_vs_reference": 0.7,
           "env_read_vs_reference": 0.41}  # fmt: skip
    assert bench._summary_lines({"results": [row]})[-1] == (
        "  dynamic35 hybrid B=1: full tick 2.5x the reference (40000 ns/env-step), World.step "
        "0.7x (0.41x reading obs.cell, obs.sensors and done as tensors)"
    )
    del row["env_read_vs_reference"]  # a document without it (an older bench's JSON)
    assert bench._summary_lines({"results": [row]})[-1].endswith("World.step 0.7x")


def test_floor_tick_does_the_work_it_names() -> None:
    """The floor kernel against a plain-Python tick: both rows' maxima, the update of the
    state's first maximum (a repeated state sees its earlier write), and SPEC 2's mover rule
    (`advance_mover`), including a one-cell patrol."""
    import numpy as np

    from hybridq.maps.scenario import advance_mover
    from hybridq.tick_floor import floor_tick

    rng = np.random.default_rng(3)
    q = rng.standard_normal((7, 5)).astype(np.float32)
    q[2, 1] = q[2, 3] = q[2].max() + 1  # a tie: the first maximum is updated
    states, next_states = np.array([2, 4, 2, 0]), np.array([6, 2, 5, 0])  # (2, 1) falls
    lo = np.array([[0, 3, 2]] * 4)
    hi = np.array([[4, 3, 5]] * 4)
    along = np.array([[4, 3, 2], [0, 3, 5], [2, 3, 3], [1, 3, 4]])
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
                int(want_along[b, m]), int(want_dir[b, m]), int(lo[b, m]), int(hi[b, m])
            )
    floor_tick(q, states, next_states, lo, hi, along, direction, alpha, gamma)
    assert np.array_equal(q, want_q) and (q != q0).sum() == 4  # 2, 1 then 2, 3; 4; 0
    assert np.array_equal(along, want_along) and np.array_equal(direction, want_dir)


def test_floor_lines_and_summary_give_the_tick_over_its_floor() -> None:
    rows = [
        {"env": "dynamic35", "agent": "hybrid", "num_envs": b, "threads": t,
         "train_steps_per_s": 4e6, "floor_steps_per_s": 8e6, "train_vs_floor": 2.0,
         "train_vs_reference": 300.0, "env_vs_reference": 60.0}
        for b in (1024, 4096) for t in (1, 2)
    ]  # fmt: skip
    rows.append({"env": "static8", "agent": "hybrid", "num_envs": 64, "threads": 1,
                 "train_steps_per_s": 1e6})  # fmt: skip
    lines = bench._floor_lines({"results": rows})
    assert len(lines) == 4  # a blank, the heading, the two 1-thread rows with a floor
    assert lines[2] == (
        "  dynamic35   hybrid   B=1024  tick 250 ns/env-step, floor 125 ns: 2.00x the floor"
    )
    assert (
        "  dynamic35 full tick / its floor (1 thread): B=1024 2.00x (250 vs 125 ns), "
        "B=4096 2.00x (250 vs 125 ns)"
    ) in bench._summary_lines({"results": rows})
    assert bench._floor_lines({"results": rows[-1:]}) == []


def test_one_thread_fns_are_timed_once_a_round_whatever_the_thread_counts() -> None:
    """The floor runs one thread: one window a round under `(name, 1)`, also in a run of
    `--threads 2` alone (where it used to be looked up under a thread count never timed)."""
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
