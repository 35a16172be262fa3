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
