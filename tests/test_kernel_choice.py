"""`kernels.KernelChoice`: the kernel variant of each tick, by measured time (the variants give the
same results: tests/test_kernels.py). Here with made-up timings: it settles on the fastest variant,
keeps the tries of a slow one near 1 % of the ticks, and moves off a variant that gets slow.
"""

from __future__ import annotations

import os
import subprocess
import sys

import pytest
import torch

from hybridq.world import kernels

pytestmark = pytest.mark.skipif(kernels.numba is None, reason="needs numba")


@pytest.fixture
def two_threads(monkeypatch):
    monkeypatch.setattr(kernels, "PARALLEL_MIN_ENVS", 1)
    monkeypatch.setattr(kernels.numba.config, "NUMBA_NUM_THREADS", 2)
    monkeypatch.setattr(kernels, "set_numba_threads", lambda n: None)
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    yield
    torch.set_num_threads(before)


def run(choice: kernels.KernelChoice, cost, ticks: int, start: int = 0) -> dict:
    """`ticks` ticks where variant v takes cost(v, tick) seconds; the ticks each variant ran."""
    ran: dict = {}
    for t in range(start, start + ticks):
        choice.pick(4096)
        v = choice.current
        ran[v] = ran.get(v, 0) + 1
        choice.record(cost(v, t))
    return ran


def test_settles_on_the_fastest_and_rarely_tries_a_slow_one(two_threads) -> None:
    times = {(False, 1): 2.0, (True, 1): 1.0, (True, 2): 20.0}  # another process holds a core
    choice = kernels.KernelChoice()
    ran = run(choice, lambda v, t: times[v], 20000)
    assert choice.best == (True, 1)
    assert ran[(True, 1)] > 0.98 * 20000
    slow_seconds = ran.get((True, 2), 0) * 20.0 + ran.get((False, 1), 0) * 2.0
    assert slow_seconds < 0.03 * 20000 * 1.0  # the tries cost about 1-2 % of the time


def test_moves_to_threads_when_cores_free_up_and_back_when_one_is_taken(two_threads) -> None:
    def cost(v, t):
        busy = t < 3000 or t >= 20000  # a core is busy, free, then busy again
        return {(False, 1): 2.0, (True, 1): 1.0, (True, 2): 20.0 if busy else 0.6}[v]

    choice = kernels.KernelChoice()
    run(choice, cost, 3000)
    assert choice.best == (True, 1)
    # tried again at most MAX_PERIOD ticks later
    ran = run(choice, cost, 17000, start=3000)
    assert choice.best == (True, 2)
    assert ran[(True, 2)] > 17000 - kernels.KernelChoice.MAX_PERIOD - 100
    ran = run(choice, cost, 400, start=20000)
    assert choice.best == (True, 1)  # left the slow variant within a few ticks
    assert ran[(True, 2)] < 20


def test_a_clear_loser_is_tried_for_one_tick_a_close_one_for_three(two_threads) -> None:
    """A variant over `CLEAR_LOSS` times the best's median on its first tick has lost there;
    one within it gets its `PROBE` ticks (and may win)."""
    for slow, tries in ((5.0, 1), (3.0, kernels.KernelChoice.PROBE)):
        times = {(False, 1): slow, (True, 1): 1.0, (True, 2): 0.5}
        choice = kernels.KernelChoice()
        ran = run(choice, lambda v, t, times=times: times[v], 40)
        assert ran[(False, 1)] == tries, slow
        assert choice.best == (True, 2)


def test_one_thread_allowed_never_runs_the_threaded_variant() -> None:
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        choice = kernels.KernelChoice()
        ran = run(choice, lambda v, t: 1.0 if v == (False, 1) else 0.5, 500)
        assert torch.get_num_threads() == 1  # numba's thread layer left torch's count alone
        world_choice = kernels.KernelChoice(one_thread_parallel=False)
        world_ran = run(world_choice, lambda v, t: 1.0, 500)
    finally:
        torch.set_num_threads(before)
    assert set(ran) == {(False, 1), (True, 1)} and choice.best == (True, 1)
    assert set(world_ran) == {(False, 1)}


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


def test_direct_calls_take_the_entry_point_of_the_arguments_types():
    """`DirectCalls` calls the compiled entry point after a first call through the dispatcher:
    the only overload, or with several the one of the arguments' types (a wrong one would read
    the int64 array as floats)."""
    import numpy as np

    @kernels.numba.njit
    def total(a, scale):
        s = 0.0
        for x in a:
            s += x * scale
        return s

    ints, floats = np.arange(5, dtype=np.int64), np.arange(5, dtype=np.float64) / 2
    only = kernels.DirectCalls()
    assert [only(total, (floats, 2.0)) for _ in range(3)] == [10.0] * 3
    assert len(total.overloads) == 1
    total(ints, 2.0)  # a second overload, compiled outside `calls`
    calls = kernels.DirectCalls()
    assert [calls(total, (ints, 3.0)) for _ in range(3)] == [30.0] * 3
    assert [only(total, (floats, 2.0)) for _ in range(2)] == [10.0] * 2
