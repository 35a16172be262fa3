"""`world/kernels.py`: the thread rule, numba's threads started without changing torch's count,
and the first-run compile notice."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest
import torch

from hybridq.world import kernels

pytestmark = pytest.mark.skipif(kernels.numba is None, reason="needs numba")


@pytest.mark.parametrize(
    ("torch_threads", "num_envs", "expected"),
    [(1, 4096, 1), (2, kernels.PARALLEL_MIN_ENVS - 1, 1), (2, kernels.PARALLEL_MIN_ENVS, 2)],
)
def test_kernels_run_on_torchs_threads_only_for_large_batches(
    torch_threads, num_envs, expected, monkeypatch
) -> None:
    monkeypatch.setattr(kernels.numba.config, "NUMBA_NUM_THREADS", 2)
    before = torch.get_num_threads()
    torch.set_num_threads(torch_threads)
    try:
        assert kernels.max_threads(num_envs) == expected
    finally:
        torch.set_num_threads(before)


def test_compile_notice_speaks_only_when_loading_is_slow() -> None:
    import time

    said: list[str] = []

    def compiling(seconds: float = 10.0) -> None:  # a compile, as the timer sees it
        end = time.monotonic() + seconds
        while not said and time.monotonic() < end:
            time.sleep(0.01)

    with kernels.compile_notice(said.append, after=0.05):
        compiling()
    assert said[0] == kernels.COMPILING and said[1].startswith("kernels ready after ")
    assert len(said) == 2
    said.clear()
    with kernels.compile_notice(said.append, after=5.0):
        pass  # the kernels came from numba's cache
    time.sleep(0.05)
    assert said == []
    with pytest.raises(ValueError), kernels.compile_notice(said.append, after=0.05):
        compiling()
        raise ValueError("a bad map")  # an error is reported as itself, not as a ready line
    assert said == [kernels.COMPILING]


_THREADS_AFTER_LOADING = """
import torch
torch.set_num_threads(1)
from hybridq.config.build import build
from hybridq.config.schema import compose_config
from hybridq.evaluate import evaluate
from hybridq.learning.fused_greedy import load_kernel
from hybridq.learning.loop import TrainLoop
cfg = compose_config(["env=dynamic5x16", "agent=hybrid", "num_envs=8"])
parts = build(cfg)
loop = TrainLoop(cfg, parts, track_writes=True)  # loads the parallel training kernels
load_kernel(parts.world, parts.agent, parts.rewards)
for _ in range(20):
    loop.tick(0.2)
evaluate(cfg, parts.table, episodes=2)
print(torch.get_num_threads())
"""


def test_loading_the_kernels_keeps_torchs_thread_count() -> None:
    """Starting numba's threading layer sets the OpenMP thread count torch shares to
    NUMBA_NUM_THREADS: a run's `num_threads=1` must survive it (a fresh process: the layer
    starts once per process)."""
    env = {**os.environ, "NUMBA_NUM_THREADS": "2"}
    out = subprocess.run(
        [sys.executable, "-c", _THREADS_AFTER_LOADING], capture_output=True, text=True, env=env,
        timeout=600, check=True,
    )  # fmt: skip
    assert out.stdout.split()[-1] == "1", out.stderr[-2000:]


def test_cached_kernels_are_dropped_when_a_kernel_module_changes(tmp_path):
    """numba checks a cached kernel against its own file only: a rule it inlines from another
    module would stay the old one after an edit, unless the caches go."""
    from hybridq.world.kernels import drop_stale_kernels

    package = tmp_path / "pkg"
    (package / "__pycache__").mkdir(parents=True)
    rule, other = package / "rule.py", package / "other.py"
    rule.write_text("@jit_inline\ndef step(a):\n    return a + 1\n")
    other.write_text("def plain():\n    return 1\n")
    cached = package / "__pycache__" / "kernel.step-1.py311.nbi"
    cached.write_text("old kernel")
    assert drop_stale_kernels(package) and not cached.exists()  # no stamp yet
    cached.write_text("kernel")
    assert not drop_stale_kernels(package) and cached.exists()  # nothing changed
    other.write_text("def plain():\n    return 2\n")  # no kernel in it
    assert not drop_stale_kernels(package) and cached.exists()
    rule.write_text("@jit_inline\ndef step(a):\n    return a + 2\n")
    assert drop_stale_kernels(package) and not cached.exists()
