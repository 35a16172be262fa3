"""`world/torch_draws.py` draws torch's own numbers: the same floats and ints as `torch.rand`
and `torch.randint`, and the generator left in the same state, across MT19937's twists."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from hybridq.world.torch_draws import (
    MAX_RANGE,
    GeneratorDraws,
    TorchDraws,
    fill_below,
    fill_uniform,
    remainder,
)


@pytest.mark.parametrize("seed", [0, 7, 2**40 + 3])
def test_draws_equal_torch_rand_and_randint(seed):
    ours, theirs = torch.Generator().manual_seed(seed), torch.Generator().manual_seed(seed)
    draws = TorchDraws(ours)
    # sizes across the 624-word blocks (twists mid-call, at a call's end, right after one)
    for n, k in [(1, 5), (7, 3), (616, 6), (1, 7), (1024, 5), (623, 3), (625, 2), (5000, 3)]:
        u, r = torch.rand(n, generator=theirs), torch.randint(0, k, (n,), generator=theirs)
        mine_u, mine_r = np.empty(n, np.float32), np.empty(n, np.int64)
        draws.pull()
        fill_uniform(*draws.arrays, mine_u)
        fill_below(*draws.arrays, k, mine_r)
        draws.push()
        assert np.array_equal(mine_u, u.numpy()), (n, k)
        assert np.array_equal(mine_r, r.numpy()), (n, k)
        assert torch.equal(ours.get_state(), theirs.get_state()), (n, k)
    # a draw elsewhere between two (torch's own, on the same generator): pull takes it in
    torch.rand(100, generator=ours), torch.rand(100, generator=theirs)
    draws.pull()
    mine = np.empty(3, np.float32)
    fill_uniform(*draws.arrays, mine)
    assert np.array_equal(mine, torch.rand(3, generator=theirs).numpy())


def test_generator_draws_copy_the_state_in_only_after_it_was_handed_out(monkeypatch):
    pulls = []
    real_pull = TorchDraws.pull
    monkeypatch.setattr(TorchDraws, "pull", lambda self: (pulls.append(1), real_pull(self)))
    held, theirs = GeneratorDraws(torch.Generator().manual_seed(3)), torch.Generator()
    theirs.manual_seed(3)

    def kernel_draw(n: int) -> np.ndarray:
        draws, out = held.draws(), np.empty(n, np.float32)
        fill_uniform(*draws.arrays, out)
        draws.push()
        return out

    for n in (5, 700, 1):  # the kernel's draws alone: its copy stays current, no pull
        assert np.array_equal(kernel_draw(n), torch.rand(n, generator=theirs).numpy())
    assert len(pulls) == 1  # the first draws() only
    # handed out: torch draws from it (and its state reads as the kernel left it) ...
    assert torch.equal(held.generator.get_state(), theirs.get_state())
    torch.rand(10, generator=held.generator), torch.rand(10, generator=theirs)
    # ... so the next draws() takes the state in again
    assert np.array_equal(kernel_draw(4), torch.rand(4, generator=theirs).numpy())
    assert len(pulls) == 2
    held.generator.manual_seed(9)
    theirs.manual_seed(9)
    assert np.array_equal(kernel_draw(6), torch.rand(6, generator=theirs).numpy())
    assert len(pulls) == 3


def test_ranges_up_to_the_largest_are_exact():
    """`word % k` through a float quotient stays exact up to `MAX_RANGE`, where torch's own
    rule changes (k = 2**28 draws differently: the bound is measured, not assumed)."""
    g, ref = torch.Generator().manual_seed(5), torch.Generator().manual_seed(5)
    draws = TorchDraws(g)
    for k in (1, 2, 3, 9, 1000, 2**20 + 7, 2**27 + 1, MAX_RANGE):
        mine = np.empty(4000, np.int64)
        fill_below(*draws.arrays, k, mine)
        assert np.array_equal(mine, torch.randint(0, k, (4000,), generator=ref).numpy()), k
    mine = np.empty(4000, np.int64)
    fill_below(*draws.arrays, MAX_RANGE + 1, mine)
    assert not np.array_equal(mine, torch.randint(0, MAX_RANGE + 1, (4000,), generator=ref).numpy())


def test_remainder_is_exact_next_to_the_multiples():
    """The float quotient's corrections, on the words where it is off: next to multiples of
    large k, and at the top of the 32-bit range."""
    from numba import njit

    @njit
    def remainders(ws, k):
        out = np.empty_like(ws)
        for i in range(ws.shape[0]):
            out[i] = remainder(ws[i], k, 1.0 / k)
        return out

    for k in (3, 7, 2**21 + 1, 2**27 - 1, MAX_RANGE):
        m = np.arange(1, (2**32 - 1) // k + 1, max(1, (2**32 // k) // 2000), dtype=np.int64)
        ws = np.concatenate([m * k - 1, m * k, m * k + 1, [2**32 - 1, 2**32 - 2, 0]])
        ws = ws[(ws >= 0) & (ws < 2**32)]
        assert np.array_equal(remainders(ws, k), ws % k), k


def test_a_generator_that_draws_otherwise_leaves_the_fused_tick_for_torchs(monkeypatch, caplog):
    """Were torch's generator layout to change, the fused backends must not draw other numbers:
    the check refuses, and the training loop takes the torch tick (same numbers, slower)."""
    from hybridq.config.build import build
    from hybridq.config.schema import compose_config
    from hybridq.learning.loop import TrainLoop
    from hybridq.world import torch_draws
    from hybridq.world.kernels import FusedUnavailable

    torch_draws.check_torch_generator()  # this torch: passes
    monkeypatch.setattr(torch_draws, "_checked", False)
    monkeypatch.setattr(torch_draws, "WORDS_AT", torch_draws.WORDS_AT + 8)  # another layout
    with pytest.raises(FusedUnavailable, match="does not draw as the fused backend's kernels"):
        torch_draws.check_torch_generator()
    cfg = compose_config(["env=static8", "agent=hybrid", "num_envs=4"])
    with caplog.at_level("WARNING"):
        loop = TrainLoop(cfg, build(cfg))
        loop.tick(0.5)  # and it trains, World.step as tensor ops too
    assert loop.fused is None and loop.world.backend == "torch"
    assert "using the torch tick" in caplog.text and "World.step runs as tensor ops" in caplog.text
