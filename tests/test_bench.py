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
